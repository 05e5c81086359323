"""``[tracking]``: the tracker's settings (docs/tracking.md)."""

from __future__ import annotations

from typing import Optional

from pydantic import Field

from ..config import StrictModel

__all__ = ["TrackingParams"]


class TrackingParams(StrictModel):
    """``[tracking]`` of a run config; ``distmocap reconstruct --track`` uses the defaults."""

    enabled: Optional[bool] = Field(None, description="Link the points into trajectories. "
                                    "distmocap run: by default (unset) on when the capture has "
                                    "a frame rate (a scene's rate_hz, or rate_hz in "
                                    "[capture]); true: on; false: off. distmocap reconstruct: "
                                    "--track.")
    max_gap_frames: int = Field(2, ge=0, le=100, description="Longest gap a trajectory "
                                "survives; its missed frames get bridged samples, frames.")
    min_track_frames: int = Field(3, ge=1, le=100, description="Samples a trajectory needs by "
                                  "the time a frame is final for its points to be kept; "
                                  "shorter-lived points go to OUT.rejected.csv.")
    point_error_mm: float = Field(2.0, gt=0, description="Point error the filter starts from "
                                  "(then measured from the data), millimetres.")
    accel_m_s2: float = Field(50.0, gt=0, description="Unmodelled acceleration of a marker "
                              "(one standard deviation), m/s^2.")
    birth_speed_m_s: float = Field(2.0, gt=0, description="How fast a new trajectory may move "
                                   "(one standard deviation), m/s.")
    fragment_mm: float = Field(10.0, ge=0, description="A point this close to a point of an "
                               "established trajectory is a fragment of that marker (rejected, "
                               "no new trajectory), millimetres: the markers' diameter.")

    rescue_mm: float = Field(30.0, ge=0, description="An established trajectory whose gate "
                             "holds no point takes a point left over at most this far from its "
                             "prediction and nearer to it than to any other trajectory, "
                             "millimetres; 0: never.")

    def resolved(self, rate_known: bool) -> "TrackingParams":
        """These settings with ``enabled`` decided: unset, on exactly when the capture's frame
        rate is known (`rate_known`)."""
        if self.enabled is not None:
            return self
        return self.model_copy(update={"enabled": bool(rate_known)})

    def tracker(self, rate_hz: float):
        """A `Tracker` with these settings for a capture at `rate_hz`."""
        from .tracker import Tracker
        return Tracker(rate_hz, self.max_gap_frames, self.min_track_frames,
                       self.point_error_mm, self.accel_m_s2, self.birth_speed_m_s,
                       self.fragment_mm, self.rescue_mm)
