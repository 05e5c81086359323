"""Files written whole or not at all, and small files read with one-line errors.

`AtomicFile` writes under a temporary name next to the final one and renames it only once
complete; `create_temp`, `open_spool` and `remove_stale_temps` manage the temporary files of
writers that stream (C3D, TRC); `write_json` writes one JSON document atomically;
`read_bytes` reads a small file, every failure a one-line `FormatError`.
"""

from __future__ import annotations

import fcntl
import os
import re
import secrets
import weakref
from pathlib import Path

from distmocap.errors import DistmocapError, FormatError

__all__ = ["TEMP_KINDS", "AtomicFile", "create_temp", "open_spool", "read_bytes",
           "remove_stale_temps", "write_json"]


def _open_read(path):
    """Open `path` for binary reading; every failure becomes a one-line `FormatError`."""
    try:
        return open(path, "rb")
    except FileNotFoundError:
        raise FormatError(path, "file not found") from None
    except IsADirectoryError:
        raise FormatError(path, "is a directory, not a file") from None
    except OSError as e:
        raise FormatError(path, f"cannot read: {e.strerror}") from None


def read_bytes(path) -> bytes:
    """The whole content of a (small) file; failures as in `_open_read`."""
    with _open_read(path) as f:
        return f.read()




TEMP_KINDS = ("tmp", "spool", "frames")
"""Suffixes of the temporary files a writer of ``path`` makes next to it, named
``.NAME.TOKEN.KIND``: one TOKEN per writer."""


def create_temp(path: Path, token: str, kind: str, lock: bool = True) -> int:
    """Create ``.NAME.TOKEN.KIND`` next to `path` (mode 0666 less the umask, like the final
    file) and return its descriptor, write-only; with `lock`, an exclusive ``flock`` held while
    the descriptor is open marks the writer alive (`remove_stale_temps`)."""
    tmp = path.with_name(f".{path.name}.{token}.{kind}")
    fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o666)
    if lock:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    return fd


def open_spool(owner, path: Path, token: str) -> tuple:
    """The spool ``.NAME.TOKEN.spool`` of a writer of `path`, created after removing what
    killed writers left (`remove_stale_temps`), with an exclusive ``flock`` on it held until the
    returned finalizer runs (then the spool is closed and removed): while it holds, a later run
    takes the writer's temporary files for a live writer's. The lock has a descriptor of its
    own, so the writer may close the spool early (to read it back) and stay alive.

    Returns
    -------
    handle : the spool opened for binary writing
    spool_path : str
    finalizer : `weakref.finalize` tied to `owner`: call it when done (abort or close)

    Raises OSError (the caller names the output).
    """
    remove_stale_temps(path)
    fd = create_temp(path, token, "spool", lock=False)
    spool = str(path.with_name(f".{path.name}.{token}.spool"))
    lock_fd = os.open(spool, os.O_RDONLY)
    fcntl.flock(lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    handle = os.fdopen(fd, "wb")
    return handle, spool, weakref.finalize(owner, _release_spool, handle, spool, lock_fd)


def _release_spool(handle, spool_path, lock_fd) -> None:
    try:
        handle.close()
    finally:
        try:
            os.unlink(spool_path)
        except FileNotFoundError:
            pass
        os.close(lock_fd)


def remove_stale_temps(path) -> list:
    """Remove the temporary files that killed writers of `path` left (a SIGKILL leaves them
    for good): every ``.NAME.TOKEN.KIND`` of a TOKEN none of whose files is locked by a live
    writer. Returns the paths removed."""
    path = Path(path)
    pattern = re.compile(rf"\.{re.escape(path.name)}\.([0-9a-f]+)\.({'|'.join(TEMP_KINDS)})")
    groups: dict = {}
    try:
        names = os.listdir(path.parent if str(path.parent) else ".")
    except OSError:
        return []
    for name in names:
        m = pattern.fullmatch(name)
        if m:
            groups.setdefault(m[1], []).append(path.with_name(name))
    removed = []
    for files in groups.values():
        if any(_locked(f) for f in files):
            continue
        for f in files:
            try:
                os.unlink(f)
                removed.append(f)
            except OSError:
                pass
    return removed


def _locked(path) -> bool:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return False
    except OSError:
        return True
    finally:
        os.close(fd)


class AtomicFile:
    """A binary file written under a temporary name next to `path`, renamed onto `path` by
    `commit` and removed by `abort`: no half-written file ever carries the final name.

    Opening fails at once (a pre-flight check) when the directory is missing or not writable.
    Every OS failure becomes a one-line `DistmocapError` naming `path`.
    """

    def __init__(self, path):
        self.path = Path(path)
        self._f = None
        self._done = True
        if self.path.is_dir():
            raise DistmocapError(f"{self.path}: cannot write: is a directory")
        token = secrets.token_hex(6)
        self._tmp = self.path.with_name(f".{self.path.name}.{token}.tmp")
        try:
            remove_stale_temps(self.path)
            fd = create_temp(self.path, token, "tmp")
        except OSError as e:
            raise DistmocapError(f"{self.path}: cannot write: {e.strerror}") from None
        self._f = os.fdopen(fd, "wb", buffering=1 << 20)
        self._done = False

    def write(self, data: bytes):
        if self._done:
            raise ValueError(f"{self.path}: writer is closed")
        try:
            self._f.write(data)
        except OSError as e:
            self.abort()
            raise DistmocapError(f"{self.path}: cannot write: {e.strerror}") from None

    def commit(self):
        """Flush, sync and rename onto the final name."""
        if self._done:
            return
        try:
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()
            os.replace(self._tmp, self.path)
        except OSError as e:
            self.abort()
            raise DistmocapError(f"{self.path}: cannot write: {e.strerror}") from None
        self._done = True

    def abort(self):
        """Close and remove the temporary file; the final name is left untouched."""
        if self._done:
            return
        self._done = True
        try:
            self._f.close()
        except OSError:
            pass
        try:
            os.unlink(self._tmp)
        except FileNotFoundError:
            pass

    def __del__(self):
        if not getattr(self, "_done", True):
            self.abort()


def write_json(path, obj, indent=1) -> None:
    """Write `obj` as JSON, atomically (no half file with the final name, ever)."""
    import json
    out = AtomicFile(Path(path))
    try:
        out.write((json.dumps(obj, indent=indent, default=float) + "\n").encode())
        out.commit()
    except BaseException:
        out.abort()
        raise

