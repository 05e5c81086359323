"""Exception hierarchy.

Every error a user can cause (bad file, bad config, bad value) is a `DistmocapError`; the CLI turns
it into a one-line message and a non-zero exit code, never a traceback.
"""

from __future__ import annotations


class DistmocapError(Exception):
    """Base of all errors distmocap reports to a user."""


class ConfigError(DistmocapError):
    """A configuration file or value is wrong (unknown key, bad value, missing key)."""


class FormatError(DistmocapError):
    """An input file is malformed. The message names the file, and the line, frame or camera."""

    def __init__(self, path, reason: str, *, line: int | None = None, frame: int | None = None,
                 camera: str | None = None):
        self.path = str(path)
        self.reason = reason
        self.line = line
        self.frame = frame
        self.camera = camera
        where = [self.path]
        if line is not None:
            where.append(f"line {line}")
        if frame is not None:
            where.append(f"frame {frame}")
        if camera is not None:
            where.append(f"camera {camera!r}")
        super().__init__(": ".join([", ".join(where), reason]))


class C3DFormatError(FormatError):
    """A C3D file cannot be read or is inconsistent (truncated, wrong frame count, garbage)."""


class WireError(DistmocapError):
    """A message on the wire is malformed or speaks another protocol version."""


class NodeFailed(DistmocapError):
    """A tree node process died, hung or raised."""
