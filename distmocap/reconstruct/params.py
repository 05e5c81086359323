"""Reconstruction parameters: the ``[reconstruction]`` table of a config file.

One knob fits a camera system: `camera_error_px`, the standard deviation of a camera's centroid
error in pixels. The pixel thresholds default to multiples of it (the thesis sets them to about
three times the camera's image error), the 3D merge radius grows with it. Any threshold can be set
explicitly instead.

By default it is ``"auto"``: measured from the data before the run
(`reconstruct.camera_error.resolve_camera_error`), so that the reconstructors, which take
numbers only, all receive the same resolved parameters (`resolved`).
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from ..config import StrictModel, load_toml, parse_model

__all__ = ["ReconstructionParams", "load_reconstruction_params", "AUTO"]

AUTO = "auto"

SAMPSON_FACTOR = 3.0
DISTANCE2D3D_FACTOR = 3.0


class ReconstructionParams(StrictModel):
    """Thresholds and switches of the reconstructor (all modes share them)."""

    camera_error_px: Literal["auto"] | Annotated[float, Field(gt=0)] = Field(
        AUTO, description="Standard deviation of a camera's centroid error, pixels, or \"auto\": "
        "measured from the reprojection residuals of well-supported points over the first "
        "frames. Derives the defaults of sampson_px, distance2d3d_px and distance3d_m.")
    sampson_px: float | None = Field(
        None, gt=0, description="Largest Sampson (epipolar) error of a centroid pair, pixels. "
        "Default 3 x camera_error_px.")
    distance2d3d_px: float | None = Field(
        None, gt=0, description="Largest distance between a back-projected hypothesis and a "
        "centroid that joins it, pixels; also the outlier limit of a ray's reprojection error. "
        "Default 3 x camera_error_px.")
    distance3d_m: float | None = Field(
        None, gt=0, description="Hypotheses closer than this merge (3D+3D), metres. "
        "Default max(0.01, 0.025 x camera_error_px).")
    min_rays: int = Field(
        3, ge=2, description="Rays that make a hypothesis BIG: it claims its centroids "
        "(thesis: 3, raised to 5-6 above about 60 cameras).")
    min_rays_out: int | None = Field(
        None, ge=2, description="Fewest rays of an output point. Default min_rays.")
    pair_budget: int = Field(
        75_000, ge=1, description="Centroid combinations tested per round of camera pairs "
        "(centralized): larger rounds mean fewer passes, smaller ones earlier claims.")
    voxel_m: float = Field(
        0.25, gt=0, description="Voxel edge of the visibility grid that orders camera pairs and "
        "selects the cameras a hypothesis is back-projected into, metres.")
    volume: list[float] | None = Field(
        None, min_length=6, max_length=6, description="Capture volume [xmin, ymin, zmin, xmax, "
        "ymax, zmax] in metres. Default: the horizontal extent of the cameras, floor to the "
        "highest camera.")
    max_outlier_drops: int = Field(
        4, ge=0, description="Most outlier rays dropped from one hypothesis when re-triangulating.")
    measured_error_px: float | None = Field(
        None, gt=0, description="The camera error measured from the data (set when the run "
        "resolves camera_error_px; None: not measured). The final settling of a frame tests "
        "with the larger of it and camera_error_px, so that an underestimated camera error "
        "does not split markers.")
    merge_duplicates: bool = Field(
        True, description="Merge final points closer than distance3d_m whose rays agree "
        "(one marker split into two hypotheses).")

    @model_validator(mode="after")
    def _check(self):
        if self.volume is not None:
            lo, hi = self.volume[:3], self.volume[3:]
            if any(h <= l for l, h in zip(lo, hi)):
                raise ValueError(f"volume must have min < max on every axis, got {self.volume}")
        return self

    @property
    def is_auto(self) -> bool:
        """The camera error is still to be measured (``"auto"``)."""
        return self.camera_error_px == AUTO

    @property
    def sigma_px(self) -> float:
        """The camera error in pixels (resolved parameters only)."""
        if self.is_auto:
            raise ValueError("camera_error_px is \"auto\": measure it first "
                             "(reconstruct.camera_error.resolve_camera_error)")
        return float(self.camera_error_px)

    def resolved(self, camera_error_px: float) -> "ReconstructionParams":
        """These parameters with the camera error set to `camera_error_px` (pixels)."""
        return self.model_copy(update={"camera_error_px": float(camera_error_px)})

    def settling(self) -> "ReconstructionParams":
        """The parameters of the final settling: the camera error raised to the measured one
        where that is larger (`measured_error_px`)."""
        m = self.measured_error_px
        if m is None or self.is_auto or m <= self.sigma_px:
            return self
        return self.model_copy(update={"camera_error_px": float(m)})

    def require_resolved(self) -> "ReconstructionParams":
        """These parameters, checked to hold a camera error in pixels (not ``"auto"``)."""
        self.sigma_px
        return self

    @property
    def sampson_tol_px(self) -> float:
        """The Sampson gate in use, pixels: `sampson_px`, else 3 camera errors."""
        return self.sampson_px if self.sampson_px is not None else \
            SAMPSON_FACTOR * self.sigma_px

    @property
    def distance2d3d_tol_px(self) -> float:
        """The back-projection radius and ray outlier limit in use, pixels: `distance2d3d_px`,
        else 3 camera errors."""
        return self.distance2d3d_px if self.distance2d3d_px is not None else \
            DISTANCE2D3D_FACTOR * self.sigma_px

    @property
    def distance3d_tol_m(self) -> float:
        """The merge radius in use, metres: `distance3d_m`, else max(0.01, 0.025 camera errors)."""
        return self.distance3d_m if self.distance3d_m is not None else \
            max(0.01, 0.025 * self.sigma_px)

    @property
    def rays_out(self) -> int:
        """Fewest rays of an output point in use: `min_rays_out`, else `min_rays`."""
        return self.min_rays_out if self.min_rays_out is not None else self.min_rays


def load_reconstruction_params(path=None, overrides: dict | None = None) -> ReconstructionParams:
    """Parameters from the ``[reconstruction]`` table of a TOML file (other tables ignored)."""
    data = {}
    source = "defaults"
    if path is not None:
        doc = load_toml(path)
        source = str(path)
        data = doc.get("reconstruction", {})
        if not isinstance(data, dict):
            from ..errors import ConfigError
            raise ConfigError(f"{path}: reconstruction must be a table")
    data = {**data, **(overrides or {})}
    return parse_model(data, ReconstructionParams, source=source, prefix="reconstruction.")
