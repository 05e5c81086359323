"""Machinery shared by every frame-keyed CSV table of distmocap (inside `distmocap.io`).

Centroids (`distmocap.io.centroids`), ground truth (`distmocap.io.truth`) and reconstructions
(`distmocap.io.recon`) are CSV tables whose rows are grouped by frame. `_FrameTable` reads such a
table block by block, checks its header, splits rows into fields in bulk, and groups rows into
frames, naming the line of the first bad row; `_FrameWriter` writes one through an `AtomicFile`
(`distmocap.io.files`, the public utilities: atomic files, temporary files, JSON).
"""

from __future__ import annotations

import functools
import operator
from pathlib import Path
from typing import Callable, Iterator, NamedTuple

import numpy as np

from distmocap.errors import FormatError
from distmocap.io.files import AtomicFile as _AtomicFile
from distmocap.io.files import _open_read  # noqa: F401 (the readers of this package)
from distmocap.io.files import read_bytes as _read_bytes  # noqa: F401 (io.calibration)

_BLOCK_BYTES = 1 << 21                 # CSV read size: rows are parsed a block at a time
_MAX_LINE_BYTES = 1 << 20              # a longer line is not a distmocap table
_FAST_FIELD_BYTES = 40                 # frame fields up to this long are compared in bulk
_FORBIDDEN_NAME_CHARS = ',;"'


# ------------------------------------------------------------------------------------------------
# Shared: names, opening, field conversion

def _name_problem(name) -> str | None:
    """Why `name` cannot be a camera or marker id in distmocap's files (None if it can).

    Ids appear as bare CSV fields and in semicolon-separated lists, so they must be non-empty
    text without surrounding whitespace, commas, semicolons, double quotes or control characters.
    Writers check every id of every row: the answer for a string is remembered (a capture has
    few distinct ids).
    """
    if not isinstance(name, str):
        return f"must be a string, got {type(name).__name__}"
    return _str_name_problem(name)


@functools.lru_cache(maxsize=65536)
def _str_name_problem(name: str) -> str | None:
    if not name:
        return "must not be empty"
    if name != name.strip():
        return f"{name!r} has leading or trailing whitespace"
    bad = sorted({c for c in name if c in _FORBIDDEN_NAME_CHARS or ord(c) < 32 or ord(c) == 127})
    if bad:
        return (f"{name!r} contains {''.join(bad)!r} (ids must not contain , ; \" or control "
                "characters)")
    return None


def _show(raw: bytes) -> str:
    """A field's text for an error message: quoted, escaped, at most 40 characters."""
    text = raw.decode("utf-8", "replace").strip()
    return repr(text if len(text) <= 40 else text[:37] + "...")


def _nonneg_int(raw: bytes) -> int | None:
    try:
        value = int(raw)
    except ValueError:
        return None
    return value if 0 <= value < 2**63 else None


class _Bad(NamedTuple):
    """The first row of a block that a check rejects (index into the block's rows)."""

    row: int
    reason: str


def _first_bad(*bads):
    found = [b for b in bads if b is not None]
    return min(found, key=lambda b: b.row) if found else None


def _float_column(col: list, name: str):
    """Parse a column of finite floats.

    Returns
    -------
    values : (n,) float64 ndarray (may be shorter than `col` after a bad row)
    bad : _Bad or None, the first field that is not a finite number
    """
    n = len(col)
    try:
        values = np.array(col, dtype=np.float64)
    except ValueError:
        values = None
    if values is None:
        values = np.empty(n)
        for i, raw in enumerate(col):
            try:
                values[i] = float(raw)
            except ValueError:
                return values[:i], _Bad(i, f"{name} is not a number: {_show(raw)}")
    nonfinite = np.flatnonzero(~np.isfinite(values))
    if nonfinite.size:
        i = int(nonfinite[0])
        return values, _Bad(i, f"{name} must be finite, got {_show(col[i])}")
    return values, None


def _count_column(col: list, name: str):
    """Parse a column of non-negative integers: (n,) int64 ndarray and the first bad row."""
    n = len(col)
    try:
        values = np.array(col, dtype=np.int64)
    except (ValueError, OverflowError):
        values = None
    if values is None:
        values = np.empty(n, np.int64)
        for i, raw in enumerate(col):
            v = _nonneg_int(raw)
            if v is None:
                return values[:i], _Bad(i, f"{name} must be a non-negative integer, "
                                           f"got {_show(raw)}")
            values[i] = v
    negative = np.flatnonzero(values < 0)
    if negative.size:
        i = int(negative[0])
        return values, _Bad(i, f"{name} must be a non-negative integer, got {_show(col[i])}")
    return values, None


def _text_column(col: list, name: str):
    """Parse a column of ids (marker names): (n,) str ndarray and the first bad row."""
    out = []
    for i, raw in enumerate(col):
        try:
            text = raw.decode("utf-8").strip()
        except UnicodeDecodeError:
            return np.array(out, dtype=str), _Bad(i, f"{name} is not UTF-8 text")
        if not text:
            return np.array(out, dtype=str), _Bad(i, f"{name} is empty")
        out.append(text)
    return np.array(out, dtype=str), None


def _frame_column(col: list):
    """Frame numbers of a block's rows.

    Only the first field of each run of identical texts is converted (rows of a frame are
    contiguous, so a block holds few runs); that is exact because equal texts give equal numbers.

    Returns
    -------
    frames : (n,) int64 ndarray, possibly shorter than `col` after a bad row
    bad : _Bad or None
    """
    n = len(col)
    if n == 0:
        return np.empty(0, np.int64), None
    if max(map(len, col)) <= _FAST_FIELD_BYTES:
        text = np.array(col)
        heads = np.flatnonzero(np.concatenate([[True], text[1:] != text[:-1]]))
    else:
        heads = np.array([0] + [i for i in range(1, n) if col[i] != col[i - 1]], dtype=np.intp)
    values = np.empty(len(heads), np.int64)
    for j, h in enumerate(heads.tolist()):
        v = _nonneg_int(col[h])
        if v is None:
            frames = np.repeat(values[:j], np.diff(heads[: j + 1]))
            return frames, _Bad(h, f"frame must be a non-negative integer, got {_show(col[h])}")
        values[j] = v
    return np.repeat(values, np.diff(np.append(heads, n))), None


def _line_bounds(block: bytes):
    """Start and end offsets (n,) of the lines of `block` (which has no trailing newline)."""
    b = np.frombuffer(block, np.uint8)
    nl = np.flatnonzero(b == 0x0A)
    starts = np.concatenate([[0], nl + 1])
    ends = np.concatenate([nl, [len(b)]])
    return b, starts, ends


# ------------------------------------------------------------------------------------------------
# Shared: the frame-keyed CSV table reader

class _FrameTable:
    """Reader of one of distmocap's frame-keyed CSV tables, block by block.

    The first line is the header; it must start with `required` (extra trailing columns are
    allowed; those named in `optional` are recognised). Every row has as many fields as the
    header. Rows of one frame are contiguous. Blank lines are skipped; ``\\r\\n`` line ends and a
    UTF-8 byte-order mark are accepted. Fields are not quoted.

    Parameters
    ----------
    path : str or Path, for messages
    f : binary file positioned at the start
    required : tuple of str, the first header columns, "frame" first
    optional : tuple of str, further columns used when the header has them
    camera_column : str or None, column whose text names the camera of a row in error messages
    """

    def __init__(self, path, f, required, optional=(), camera_column=None):
        self.path = str(path)
        self._f = f
        raw = f.readline(_MAX_LINE_BYTES + 1)
        expected = ",".join(required)
        if not raw.strip():
            raise FormatError(path, f"empty file: expected the header {expected!r}", line=1)
        if len(raw) > _MAX_LINE_BYTES:
            raise FormatError(path, "header line longer than 1 MiB", line=1)
        try:
            text = raw.decode("utf-8-sig").rstrip("\r\n")
        except UnicodeDecodeError:
            raise FormatError(path, "header is not UTF-8 text", line=1) from None
        columns = tuple(s.strip() for s in text.split(","))
        if columns[: len(required)] != tuple(required):
            raise FormatError(path, f"expected the header {expected!r} (extra trailing columns "
                                    f"allowed), got {text[:80]!r}", line=1)
        self.columns = columns
        self.n_fields = len(columns)
        self.position = {name: i for i, name in enumerate(required)}
        for name in optional:
            if name in columns[len(required):]:
                self.position[name] = columns.index(name, len(required))
        self._camera_pos = self.position.get(camera_column)

    def _blocks(self):
        """Yield (number of the first line, bytes) of consecutive whole lines."""
        line = 2
        carry = b""
        while True:
            chunk = self._f.read(_BLOCK_BYTES)
            if not chunk:
                if carry:
                    yield line, carry
                return
            buf = carry + chunk if carry else chunk
            cut = buf.rfind(b"\n")
            if cut < 0:
                carry = buf
            else:
                block, carry = buf[:cut], buf[cut + 1:]
                yield line, block
                line += block.count(b"\n") + 1
            if len(carry) > _MAX_LINE_BYTES:
                raise FormatError(self.path, "line longer than 1 MiB", line=line)

    def _split(self, first_line: int, block: bytes):
        """Split a block into rows of fields.

        Returns
        -------
        fields : list of bytes, n * n_fields, row-major
        n : int, rows before the first structurally bad one
        lines : (rows,) int64, file line of each non-blank row
        raw_row : callable row -> bytes, the text of a row
        bad : _Bad or None
        """
        if b"\r" in block:
            block = block.replace(b"\r\n", b"\n")
        b, starts, ends = _line_bounds(block)
        lines = first_line + np.arange(len(starts))
        blank = ends == starts
        if blank.any():
            keep = ~blank
            lines = lines[keep]
            spans = zip(starts[keep].tolist(), ends[keep].tolist())
            block = b"\n".join(block[s:e] for s, e in spans)
            if not block:
                return [], 0, lines, None, None
            b, starts, ends = _line_bounds(block)
        commas = np.flatnonzero(b == 0x2C)
        counts = np.searchsorted(commas, ends) - np.searchsorted(commas, starts)
        bad = None
        wrong = np.flatnonzero(counts != self.n_fields - 1)
        if wrong.size:
            i = int(wrong[0])
            bad = _Bad(i, f"expected {self.n_fields} fields ({','.join(self.columns)}), "
                          f"got {counts[i] + 1}")
        nul = block.find(b"\x00")
        if nul >= 0:
            bad = _first_bad(bad, _Bad(int(np.searchsorted(ends, nul)), "NUL byte in line"))
        n = len(starts) if bad is None else bad.row
        fields = block[: ends[n - 1]].replace(b"\n", b",").split(b",") if n else []

        def raw_row(i):
            return block[starts[i]:ends[i]]

        return fields, n, lines, raw_row, bad

    def _error(self, reason, line, raw):
        """FormatError for a row, naming its frame and camera when its text shows them."""
        fields = raw.split(b",") if raw is not None else [b""]
        frame = _nonneg_int(fields[0])
        camera = None
        if self._camera_pos is not None and len(fields) > self._camera_pos:
            camera = fields[self._camera_pos].decode("utf-8", "replace").strip()[:40] or None
        return FormatError(self.path, reason, line=int(line), frame=frame, camera=camera)

    def frames(self, convert: Callable) -> Iterator[tuple[int, dict, np.ndarray]]:
        """Yield ``(frame, columns, lines)`` for every frame, in file order.

        Parameters
        ----------
        convert : callable ``cols -> (arrays, bad)``
            `cols` maps each used column name except "frame" to its list of raw fields (one per
            row of the block); it returns arrays whose entry i belongs to row i (they may stop
            early at a bad row) and the first row it rejects (`_Bad` or None).

        Yields
        ------
        frame : int
        columns : dict of str -> ndarray, the frame's rows of each converted array
        lines : (rows,) int64 ndarray, file line of each row

        Raises
        ------
        FormatError
            At the first bad row, after yielding every frame that ended before it.
        """
        nf = self.n_fields
        seen = {}        # frame -> line where it began
        pending = None   # (frame, [(arrays, lines), ...]) of the frame not yet known complete
        try:
            for first_line, block in self._blocks():
                fields, n, lines, raw_row, bad = self._split(first_line, block)
                frames, bad_frame = _frame_column(fields[0::nf])
                cols = {name: fields[pos::nf] for name, pos in self.position.items()
                        if name != "frame"}
                arrays, bad_value = convert(cols)
                bad = _first_bad(bad, bad_frame, bad_value)
                valid = n if bad is None else bad.row
                if valid:
                    fr = frames[:valid]
                    heads = np.flatnonzero(np.concatenate([[True], fr[1:] != fr[:-1]]))
                    bounds = np.append(heads, valid).tolist()
                    for a, z in zip(bounds[:-1], bounds[1:]):
                        frame = int(fr[a])
                        piece = ({k: v[a:z] for k, v in arrays.items()}, lines[a:z])
                        if pending is not None and pending[0] == frame:
                            pending[1].append(piece)
                            continue
                        if pending is not None:
                            yield _join(pending)
                            pending = None
                        if frame in seen:
                            raise self._error(
                                f"rows of frame {frame} are not contiguous (the frame began at "
                                f"line {seen[frame]} and other frames came in between)",
                                lines[a], raw_row(a))
                        seen[frame] = int(lines[a])
                        pending = (frame, [piece])
                if bad is not None:
                    error = self._error(bad.reason, lines[bad.row], raw_row(bad.row))
                    if pending is not None and error.frame not in (None, pending[0]):
                        yield _join(pending)   # the bad row begins another frame
                    raise error
            if pending is not None:
                yield _join(pending)
        finally:
            self._f.close()

    def count_frames(self) -> int:
        """Number of runs of equal frame numbers in the rest of the file (no other checks)."""
        count = 0
        previous = None
        try:
            for _, block in self._blocks():
                first = [row.split(b",", 1)[0].strip() for row in block.split(b"\n")]
                first = [s for s in first if s]
                if not first:
                    continue
                text = np.array(first, dtype=object)
                heads = np.flatnonzero(np.concatenate([[True], text[1:] != text[:-1]]))
                for h in heads.tolist():
                    raw = first[h]
                    value = _nonneg_int(raw)
                    key = raw if value is None else value
                    if key != previous:
                        count += 1
                        previous = key
        finally:
            self._f.close()
        return count


def _join(pending):
    """(frame, columns, lines) of a frame from its pieces (several when it spans blocks)."""
    frame, pieces = pending
    if len(pieces) == 1:
        arrays, lines = pieces[0]
    else:
        arrays = {k: np.concatenate([p[0][k] for p in pieces]) for k in pieces[0][0]}
        lines = np.concatenate([p[1] for p in pieces])
    return frame, arrays, lines


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


class _FrameWriter:
    """Base of the frame-keyed writers: atomic file, context manager, one write per frame."""

    def __init__(self, path):
        self.path = Path(path)
        self._out = _AtomicFile(path)
        self._frames = set()

    def _begin_frame(self, frame) -> int:
        frame = operator.index(frame)
        if frame < 0:
            raise ValueError(f"frame must be >= 0, got {frame}")
        if frame in self._frames:
            raise ValueError(f"frame {frame} was already written (a frame's rows are contiguous)")
        self._frames.add(frame)
        return frame

    def _finish(self):
        """Hook: write what ends the file (before the rename)."""

    def close(self):
        """Finish the file and give it its final name."""
        if not self._out._done:
            try:
                self._finish()
            except BaseException:
                self._out.abort()
                raise
        self._out.commit()

    def abort(self):
        """Discard everything written; no file with the final name is created."""
        self._out.abort()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.abort()
        return False


def _csv_rows(columns) -> bytes:
    """CSV text of rows given as columns of str."""
    return ("".join(",".join(row) + "\n" for row in zip(*columns))).encode("utf-8")


def _float_texts(values: np.ndarray) -> list:
    """Shortest text that reads back as the same float64 (Python's repr)."""
    return list(map(repr, np.asarray(values, dtype=np.float64).tolist()))

