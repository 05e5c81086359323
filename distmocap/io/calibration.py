"""Calibration files: anipose-compatible TOML, one table per camera (see docs/formats.md).

Cameras keep the order of their tables in the file; they are identified by their ``name`` key,
never by the table name or its sort order (``aniposelib`` sorts table names, which puts
``cam_10`` before ``cam_2``). Every value is checked when the file is read, so that a bad
calibration fails at load time with the file, the line of the camera's table and the camera's
name, not later as a singular matrix or NaN deep inside the reconstruction.
"""

from __future__ import annotations

import logging
import re
import tomllib

import numpy as np
import tomli_w

from distmocap.errors import FormatError
from distmocap.geometry.camera import Rig
from distmocap.io._tables import _AtomicFile, _name_problem, _read_bytes

__all__ = ["read_calibration", "write_calibration", "write_any_calibration", "calibration_kind"]

logger = logging.getLogger(__name__)

_REQUIRED = ("name", "size", "matrix", "distortions", "rotation", "translation")
_OPTIONAL = ("d_min", "d_max", "image_error_px")
_SKIPPED_TABLES = ("metadata",)
_TOML_POSITION = re.compile(r"\s*\(at (?:line (\d+), column (\d+)|end of document)\)\s*$")


class _Bad(Exception):
    """A camera table's value is invalid (message = reason)."""


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _numbers(value, key, length):
    """A list of `length` numbers as a float array."""
    if not isinstance(value, list) or len(value) != length or not all(map(_is_number, value)):
        raise _Bad(f"{key} must be a list of {length} numbers, got {_short(value)}")
    a = np.array(value, dtype=float)
    if not np.isfinite(a).all():
        raise _Bad(f"{key} must be finite, got {_short(value)}")
    return a


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _camera(key, table):
    """Validated arrays of one camera table (raises _Bad)."""
    missing = [k for k in _REQUIRED if k not in table]
    if missing:
        raise _Bad(f"missing key{'s' if len(missing) > 1 else ''} {', '.join(missing)}")
    name = table["name"]
    problem = _name_problem(name)
    if problem:
        raise _Bad(f"name {problem}")
    size = table["size"]
    if (not isinstance(size, list) or len(size) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)):
        raise _Bad(f"size must be [width, height], two positive integers, got {_short(size)}")
    matrix = table["matrix"]
    if not isinstance(matrix, list) or len(matrix) != 3:
        raise _Bad(f"matrix must be 3 rows of 3 numbers, got {_short(matrix)}")
    K = np.stack([_numbers(row, "matrix rows", 3) for row in matrix])
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise _Bad(f"matrix focal lengths fx, fy must be > 0, got {float(K[0, 0])!r}, "
                   f"{float(K[1, 1])!r}")
    if K[1, 0] != 0 or tuple(K[2]) != (0.0, 0.0, 1.0):
        raise _Bad("matrix must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got "
                   f"{_short(matrix)}")
    if not np.linalg.det(K) != 0:
        raise _Bad("matrix is singular")
    distortions = table["distortions"]
    if not isinstance(distortions, list) or len(distortions) not in (4, 5):
        raise _Bad("distortions must be 4 or 5 numbers (OpenCV k1 k2 p1 p2 [k3]), got "
                   f"{_short(distortions)}")
    dist = np.zeros(5)
    dist[: len(distortions)] = _numbers(distortions, "distortions", len(distortions))
    rvec = _numbers(table["rotation"], "rotation (Rodrigues vector)", 3)
    t = _numbers(table["translation"], "translation", 3)
    d = {}
    for k in _OPTIONAL:
        if k in table:
            v = table[k]
            if not _is_number(v) or not np.isfinite(v) or v < 0:
                unit = "pixels" if k == "image_error_px" else "metres"
                raise _Bad(f"{k} must be a finite number >= 0 ({unit}), got {_short(v)}")
            d[k] = float(v)
    d_min, d_max = d.get("d_min", 0.0), d.get("d_max", np.inf)
    if d_min >= d_max:
        raise _Bad(f"d_min must be < d_max, got d_min={d_min!r}, d_max={d_max!r}")
    if d.get("image_error_px", 1.0) == 0:
        raise _Bad("image_error_px must be > 0 (pixels); leave it out when it is not known")
    return (name, np.array(size), K, dist, rvec, t, d_min, d_max,
            d.get("image_error_px", np.nan))


def _table_lines(text: str) -> dict:
    """Line number of the header ``[table]`` (or ``table = {...}``) of each top-level key.

    Top-level ``key = value`` lines can only come before the first table header.
    """
    found = {}
    dotted = {}
    in_tables = False
    for number, raw in enumerate(text.split("\n"), 1):
        stripped = raw.strip()
        if stripped.startswith("["):
            in_tables = True
            try:
                doc = tomllib.loads(stripped)
            except tomllib.TOMLDecodeError:
                continue
            if len(doc) == 1:
                key, value = next(iter(doc.items()))
                (found if value in ({}, [{}]) else dotted).setdefault(key, number)
        elif "=" in stripped and not stripped.startswith("#") and not in_tables:
            try:
                doc = tomllib.loads(stripped.split("=", 1)[0] + "= 0")
            except tomllib.TOMLDecodeError:
                continue
            if len(doc) == 1:
                dotted.setdefault(next(iter(doc)), number)
    return {**dotted, **found}


def _rig_from_text(text: str, path) -> Rig:
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        message = str(e)
        m = _TOML_POSITION.search(message)
        reason = message[: m.start()] if m else message
        if m and m.group(1):
            raise FormatError(path, f"TOML syntax error: {reason} (column {m.group(2)})",
                              line=int(m.group(1))) from None
        raise FormatError(path, f"TOML syntax error: {reason} (at the end of the file)",
                          line=text.rstrip("\n").count("\n") + 1) from None
    lines = _table_lines(text)
    cameras = []
    for key, table in doc.items():
        line = lines.get(key)
        if key in _SKIPPED_TABLES:
            continue
        if isinstance(table, list) and table and all(isinstance(v, dict) for v in table):
            raise FormatError(path, f"[[{key}]] is an array of tables; write one [table] per "
                                    "camera", line=line)
        if not isinstance(table, dict):
            logger.warning("%s, line %s: top-level key %r is not a camera table; ignored",
                           path, line, key)
            continue
        name = table.get("name") if isinstance(table.get("name"), str) else None
        try:
            camera = _camera(key, table)
        except _Bad as e:
            raise FormatError(path, f"[{key}] {e}", line=line, camera=name) from None
        for unknown in sorted(set(table) - set(_REQUIRED) - set(_OPTIONAL)):
            logger.warning("%s, line %s: [%s] camera %r: unknown key %r ignored",
                           path, line, key, name, unknown)
        cameras.append((key, line, camera))
    if not cameras:
        raise FormatError(path, "no camera tables")
    tables_of = {}
    for key, line, camera in cameras:
        tables_of.setdefault(camera[0], []).append((key, line))
    duplicates = {n: ts for n, ts in tables_of.items() if len(ts) > 1}
    if duplicates:
        listed = "; ".join(f"{n!r} in " + ", ".join(f"[{k}]" for k, _ in ts)
                           for n, ts in duplicates.items())
        first = next(iter(duplicates))
        raise FormatError(path, f"duplicate camera names: {listed}",
                          line=duplicates[first][1][1], camera=first)
    names, size, K, dist, rvec, t, d_min, d_max, image_error = zip(*(c for _, _, c in cameras))
    rvec = np.array(rvec)
    rig = Rig.from_poses(names, np.array(size), np.array(K), np.array(dist), rvec, np.array(t),
                         np.array(d_min), np.array(d_max), np.array(image_error))
    # Keep the file's Rodrigues vectors (rather than recomputing them from R, which differs in
    # the last bit) so that read -> write reproduces the file's numbers exactly.
    rvec.setflags(write=False)
    rig.__dict__["rvec"] = rvec
    return rig


def read_calibration(path) -> Rig:
    """Read a calibration: anipose-compatible TOML, or by its extension a Vicon ``.xcp``
    (`io.vicon.read_xcp`) or a Qualisys ``.qca.txt`` / ``.qca`` (`io.qualisys.read_qca`).

    Cameras keep the order of their tables in the file. A ``[metadata]`` table is skipped; every
    other table is a camera with the keys ``name``, ``size``, ``matrix``, ``distortions`` (4 or 5
    OpenCV coefficients; 4 are padded with k3 = 0), ``rotation`` (Rodrigues, world -> camera),
    ``translation`` (metres) and optionally ``d_min``, ``d_max`` (metres) and
    ``image_error_px`` (the camera's centroid error, pixels, > 0). Unknown keys are logged as
    warnings and ignored.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    Rig

    Raises
    ------
    FormatError
        One line naming the file, the line of the camera's table header and the camera:
        missing file, TOML syntax error, missing key, wrong type or shape, non-finite value,
        invalid intrinsics (fx, fy <= 0, bottom row not 0 0 1, singular), bad distortion count,
        bad size, d_min >= d_max or negative, duplicate camera names, no cameras.
    """
    kind = calibration_kind(path)
    if kind == "vicon":
        from distmocap.io.vicon import read_xcp
        return read_xcp(path)
    if kind == "qualisys":
        from distmocap.io.qualisys import read_qca
        return read_qca(path)
    data = _read_bytes(path)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise FormatError(path, "not UTF-8 text", line=data[: e.start].count(b"\n") + 1) from None
    return _rig_from_text(text, path)


def calibration_kind(path) -> str:
    """``"vicon"`` (``.xcp``), ``"qualisys"`` (``.qca.txt``, ``.qca``) or ``"toml"`` (any other
    name), from the file name's extension (case-insensitive)."""
    name = str(path).lower()
    if name.endswith(".xcp"):
        return "vicon"
    if name.endswith(".qca.txt") or name.endswith(".qca"):
        return "qualisys"
    return "toml"


def write_calibration(path, rig: Rig) -> None:
    """Write `rig` as an anipose-compatible calibration TOML file (atomically).

    Tables are named ``cam_0``, ``cam_1``, ... in rig order. ``d_min`` is written when it is
    not 0, ``d_max`` when it is finite, ``image_error_px`` when it is known. Floats are written
    exactly (shortest round-trip text), so reading the file back gives the same arrays (``R``
    through its Rodrigues vector, to within 1e-15).

    Raises
    ------
    ValueError
        The rig holds values the reader would reject (e.g. NaN, fx <= 0, a name with a comma).
    DistmocapError
        The file cannot be written.
    """
    doc = {}
    for i, name in enumerate(rig.names):
        camera = {
            "name": name,
            "size": [int(v) for v in rig.size[i]],
            "matrix": rig.K[i].tolist(),
            "distortions": rig.dist[i].tolist(),
            "rotation": np.asarray(rig.rvec[i], dtype=float).tolist(),
            "translation": rig.t[i].tolist(),
        }
        if rig.d_min[i] != 0 and np.isfinite(rig.d_min[i]):
            camera["d_min"] = float(rig.d_min[i])
        if np.isfinite(rig.d_max[i]):
            camera["d_max"] = float(rig.d_max[i])
        if np.isfinite(rig.image_error[i]):
            camera["image_error_px"] = float(rig.image_error[i])
        doc[f"cam_{i}"] = camera
    text = tomli_w.dumps(doc)
    try:
        _rig_from_text(text, path)
    except FormatError as e:
        raise ValueError(f"rig cannot be written as a calibration: {e}") from None
    out = _AtomicFile(path)
    try:
        out.write(text.encode("utf-8"))
    except BaseException:
        out.abort()
        raise
    out.commit()


def write_any_calibration(path, rig: Rig) -> float:
    """Write `rig` in the format that `path`'s extension names (see `calibration_kind`).

    Returns the worst disagreement, in pixels over the images, between the rig's lens model and
    the one written (0 for TOML and Qualisys, whose model is OpenCV's; see
    `io.vicon.write_xcp`).
    """
    kind = calibration_kind(path)
    if kind == "vicon":
        from distmocap.io.vicon import MAX_CONVERSION_ERROR_PX, write_xcp
        errors = write_xcp(path, rig)
        for name, e in zip(rig.names, errors):
            if not e <= MAX_CONVERSION_ERROR_PX:
                logger.warning("%s: camera %r: OpenCV's lens model becomes Vicon's within %.3g px "
                               "only (worst point of the image)", path, name, e)
        return float(errors.max()) if len(errors) else 0.0
    if kind == "qualisys":
        from distmocap.io.qualisys import write_qca
        write_qca(path, rig)
        return 0.0
    write_calibration(path, rig)
    return 0.0
