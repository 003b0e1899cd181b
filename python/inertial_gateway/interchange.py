"""Reader and writer of the drive interchange layout (shared/interchange.md beside the repository, docs: "Drive interchange layout").

A drive is a folder of CSV files: ``imu.csv``, ``gps.csv`` (or ``gps.nmea``), optional ``heading.csv``,
``vehicle.toml`` and, for simulated drives, ``truth.csv``. Headers are required, column order may vary, extra columns
are ignored, blank lines and ``#`` lines are skipped.

Parsing is vectorised with numpy over the raw bytes (no per-row Python) so that a one-hour, two-wheel drive at
1.66 kHz (12 million rows) reads in seconds: the file is cut into blocks at line ends, the field separators of a
block are located with one pass, and each wanted numeric column is converted by a digit-by-digit (Horner) pass over
the column's bytes, giving exactly the value ``float()`` gives for ordinary decimals (mantissa below 2**53 divided by
an exact power of ten is correctly rounded). A block with anything unusual (comments, blank lines, ``nan``, values
with 17+ digits, a malformed row) is parsed by a plain per-line reader instead, which is also the one that produces
the error messages: a malformed drive raises `DriveError` naming the file and the line.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
from numpy.lib.stride_tricks import sliding_window_view

from .config import WHEEL_NAMES, ConfigError, VehicleConfig, load_vehicle
from .gnss import NOT_MEASURED_QUALITIES

if TYPE_CHECKING:  # pragma: no cover
    from .pipeline import OdometryBatch, SpeedBatch

F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]

BLOCK_BYTES = 1 << 24  # 16 MiB per vectorised block (positions fit int32, temporaries stay small)
_MAX_DIGITS = 17  # more significant digits than this: per-line reader (int64 mantissa would overflow at 19)


class DriveError(ValueError):
    """A drive file is missing or malformed; the message names the file and the line (1-based)."""

    def __init__(self, path: str | Path, line: int | None, message: str) -> None:
        self.path = str(path)
        self.line = line
        self.reason = message
        where = f"{path}: line {line}" if line is not None else f"{path}"
        super().__init__(f"{where}: {message}")


# ---------------------------------------------------------------------------------------------------- data


@dataclass
class ImuData:
    """Rim-sensor samples of both wheels in file order. ``wheel`` is 0 (left) or 1 (right)."""

    t: F64
    wheel: U8
    gyro_rad_s: F64  # (N, 3)
    accel_m_s2: F64 | None = None  # (N, 3), NaN where empty; None when not read or absent

    def __len__(self) -> int:
        return int(self.t.size)

    def sample_rate_hz(self) -> dict[str, float]:
        """Median sample rate per wheel (from the timestamps), NaN for a wheel with fewer than 2 samples."""
        out: dict[str, float] = {}
        for i, name in enumerate(WHEEL_NAMES):
            tw = self.t[self.wheel == i]
            out[name] = float(1.0 / np.median(np.diff(tw))) if tw.size > 1 else math.nan
        return out


@dataclass
class GpsData:
    """Valid GNSS fixes (``fix`` 0 rows removed). ``alt_m`` and ``hdop`` are NaN where not given."""

    t: F64
    lat_deg: F64
    lon_deg: F64
    alt_m: F64
    fix: npt.NDArray[np.int64]
    hdop: F64
    source: str = "gps.csv"
    rows_no_fix: int = 0
    notes: list[str] = field(default_factory=list)
    east_m: F64 | None = None  # UTM easting of each fix (m), filled by the caller (the fusion needs it)
    north_m: F64 | None = None  # UTM northing (m), same zone
    # the receiver's Doppler velocity (interchange.md: optional columns): speed over ground (m/s) and course over
    # ground (degrees clockwise from true north); None when the file has no such column, NaN where empty
    speed_m_s: F64 | None = None
    course_deg: F64 | None = None

    def __len__(self) -> int:
        return int(self.t.size)


@dataclass
class HeadingData:
    """Compass / INS yaw, radians, ENU (0 = east, counter-clockwise positive), any wrap."""

    t: F64
    yaw_enu: F64
    source: str = "heading.csv"
    notes: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.t.size)


@dataclass
class TruthData:
    """Ground truth of a simulated (or RTK-referenced) drive, UTM metres and ENU yaw."""

    t: F64
    x_m: F64
    y_m: F64
    yaw_enu: F64
    v_left_m_s: F64
    v_right_m_s: F64

    def path_length_m(self) -> float:
        """Length of the truth track: the summed distances between successive points (m)."""
        return float(np.hypot(np.diff(self.x_m), np.diff(self.y_m)).sum())


@dataclass
class Drive:
    """A whole drive folder."""

    path: Path
    vehicle: VehicleConfig
    imu: ImuData
    gps: GpsData
    heading: HeadingData | None = None
    truth: TruthData | None = None
    parse_s: dict[str, float] = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------------- parsing

# byte classes for the vectorised number parser
_INVALID, _DIGIT, _DOT, _SIGN, _IGNORE, _EXP = 0, 1, 2, 3, 4, 5
_CLASS = np.zeros(256, dtype=np.uint8)
_CLASS[ord("0") : ord("9") + 1] = _DIGIT
_CLASS[ord(".")] = _DOT
_CLASS[ord("+")] = _SIGN
_CLASS[ord("-")] = _SIGN
for _c in b" \t\r,\n":
    _CLASS[_c] = _IGNORE
_CLASS[ord("e")] = _EXP
_CLASS[ord("E")] = _EXP
_POW10 = np.array([10.0**k for k in range(23)])
_PAD = bytes(24)
_FRONT = 16  # zero bytes before the file's first byte in the read buffer: 8-byte words before any field exist
_LEFT_U4 = int.from_bytes(b"left", "little")
_RIGH_U4 = int.from_bytes(b"righ", "little")
# SWAR (8 ASCII digits in one little-endian uint64, the first digit in the lowest byte)
_U64 = np.uint64
_ZEROS8 = _U64(0x3030303030303030)
_HI_NIBBLES = _U64(0xF0F0F0F0F0F0F0F0)
_PLUS6 = _U64(0x0606060606060606)
_ALL_ONES = _U64(0xFFFFFFFFFFFFFFFF)
_EXACT_LIMIT = _U64(1 << 53)


def _parse_numbers(a: U8, start: npt.NDArray[np.int64], end: npt.NDArray[np.int64]) -> F64 | None:
    """Decimal numbers in the fields ``a[start:end]`` (NaN for empty fields), or None when a field is not a plain
    decimal number (letters, ``nan``, several dots, a misplaced sign, too many digits): the caller then falls back to
    the per-line reader. Tries the fixed-width parser, then the general digit-by-digit one."""
    got = _parse_swar(a, start, end)
    if got is None:
        got = _parse_fixed_width(a, start, end)
    return got if got is not None else _parse_horner(a, start, end)


def _unaligned(a: U8, dtype: str) -> npt.NDArray[Any]:
    """A view of ``a`` as overlapping words of ``dtype`` starting at every byte (element i = bytes i..i+size-1)."""
    size = np.dtype(dtype).itemsize
    return np.ndarray(shape=(a.size - size + 1,), dtype=dtype, buffer=a, offset=0, strides=(1,))


def _swar_value(x: npt.NDArray[np.uint64]) -> npt.NDArray[np.uint64]:
    """8 ASCII digits (validated) in little-endian words -> their value (the lowest byte is the first digit)."""
    x = x - _ZEROS8
    x = (x * _U64(10) + (x >> _U64(8))) & _U64(0x00FF00FF00FF00FF)
    x = (x * _U64(100) + (x >> _U64(16))) & _U64(0x0000FFFF0000FFFF)
    return (x * _U64(10000) + (x >> _U64(32))) & _U64(0x00000000FFFFFFFF)


def _swar_digits_ok(x: npt.NDArray[np.uint64]) -> npt.NDArray[np.bool_]:
    return ((x & _HI_NIBBLES) == _ZEROS8) & (((x + _PLUS6) & _HI_NIBBLES) == _ZEROS8)


def _parse_swar(a: U8, start: npt.NDArray[np.int64], end: npt.NDArray[np.int64]) -> F64 | None:
    """Fastest path, for a column written with a fixed number of decimals (1..8) and 1..8 integer digits: per field,
    two 8-byte words (the integer digits ending at the point, the decimals ending at the separator) are read with
    one unaligned gather each and converted SWAR-style. ``a`` must have 8 addressable bytes before each field."""
    n = start.size
    if n == 0 or int(start.min()) < 8 or (end <= start).any():
        return None
    p0 = bytes(a[start[0] : end[0]]).find(b".")
    nd = int(end[0] - start[0]) - p0 - 1
    if p0 < 0 or not 1 <= nd <= 8:
        return None
    dot = end - (nd + 1)
    if not (a[dot] == 46).all():
        return None
    c0 = a[start]
    neg = c0 == 45
    nint = dot - start - (neg | (c0 == 43))
    if nint.min() < 1 or nint.max() > 8:
        return None
    words = _unaligned(a, "<u8")
    frac = words[end - 8]
    if nd < 8:
        keep = _ALL_ONES << _U64(8 * (8 - nd))  # the decimals are the top nd bytes; the rest become '0'
        frac = (frac & keep) | (_ZEROS8 & ~keep)
    integer = words[dot - 8]
    keep_i = _ALL_ONES << (_U64(8) * (_U64(8) - nint.astype(np.uint64)))
    integer = (integer & keep_i) | (_ZEROS8 & ~keep_i)
    if not (_swar_digits_ok(frac) & _swar_digits_ok(integer)).all():
        return None
    mant = _swar_value(integer) * _U64(10**nd) + _swar_value(frac)
    if (mant >= _EXACT_LIMIT).any():
        return None
    # an exact integer over an exact power of ten: the correctly rounded double, as float() gives
    val = mant.astype(np.float64) / _POW10[nd]
    return np.where(neg, -val, val) if neg.any() else val


def _parse_fixed_width(a: U8, start: npt.NDArray[np.int64], end: npt.NDArray[np.int64]) -> F64 | None:
    """Fast path for machine-written columns: fields grouped by width and decimal-point position, each group parsed
    as a (rows, width) byte matrix: digits times their place values (one matrix-vector product) give the integer
    mantissa exactly, one division by the exact power of ten gives the correctly rounded value."""
    n = start.size
    out = np.empty(n)
    if n == 0:
        return out
    width = end - start
    counts = np.bincount(width)
    for w_np in np.flatnonzero(counts):
        w = int(w_np)
        rows: Any = slice(None) if counts[w] == n else np.flatnonzero(width == w)
        if w == 0:
            out[rows] = np.nan
            continue
        if w > 16:
            return None
        m = sliding_window_view(a, w)[start[rows]]  # (k, w) copy of the fields' bytes
        p0 = bytes(m[0]).find(b".")
        if p0 >= 0 and (m[:, p0] == 46).all():
            groups: list[tuple[Any, int]] = [(slice(None), p0)]
        elif p0 < 0 and not (m == 46).any():
            groups = [(slice(None), -1)]
        else:
            is_dot = m == 46
            p = np.where(is_dot.any(axis=1), is_dot.argmax(axis=1), -1)
            groups = [(np.flatnonzero(p == q), int(q)) for q in np.unique(p)]
        vals = np.empty(m.shape[0])
        for sub, p_dot in groups:
            v = _parse_group(m[sub], p_dot)
            if v is None:
                return None
            vals[sub] = v
        out[rows] = vals
    return out


def _parse_group(m: U8, p_dot: int) -> F64 | None:
    """Fields of equal width with the decimal point at column ``p_dot`` (-1: none)."""
    w = m.shape[1]
    d = m - np.uint8(48)
    if p_dot >= 0:
        d[:, p_dot] = 0
    s0 = m[:, 0]
    neg = s0 == 45
    sign = neg | (s0 == 43)
    has_sign = bool(sign.any())
    if has_sign:
        if w - (p_dot >= 0) - 1 <= 0:
            return None  # "-", "+", "-." : no digits
        d[:, 0] = np.where(sign, 0, d[:, 0])
    elif w == 1 and p_dot == 0:
        return None  # "."
    if int(d.max()) > 9:
        return None
    n_digit_cols = w - (p_dot >= 0)
    if n_digit_cols > 15:
        return None
    # place value of column j: 10 ** (digit columns right of j)
    right = np.arange(w - 1, -1, -1)
    if p_dot >= 0:
        right = right - (np.arange(w) < p_dot)
    place = 10.0 ** right.astype(np.float64)
    mant = d.astype(np.float64) @ place
    nfrac = w - 1 - p_dot if p_dot >= 0 else 0
    val = mant / _POW10[nfrac] if nfrac else mant
    return np.where(neg, -val, val) if has_sign else val


def _parse_horner(a: U8, start: npt.NDArray[np.int64], end: npt.NDArray[np.int64]) -> F64 | None:
    """General vectorised decimal parser (spaces, exponents, any widths): one pass per character position."""
    n = start.size
    width = int((end - start).max())
    if width > 40:
        return None
    mant = np.zeros(n, dtype=np.int64)
    ndig = np.zeros(n, dtype=np.int16)
    nfrac = np.zeros(n, dtype=np.int16)
    ndot = np.zeros(n, dtype=np.int16)
    neg = np.zeros(n, dtype=bool)
    bad = np.zeros(n, dtype=bool)
    in_exp = np.zeros(n, dtype=bool)
    exp_val = np.zeros(n, dtype=np.int64)
    exp_neg = np.zeros(n, dtype=bool)
    exp_dig = np.zeros(n, dtype=np.int16)
    after_e = np.zeros(n, dtype=bool)
    any_exp = False
    idx = start.copy()
    for _ in range(width):
        c = a[idx]  # at idx == end this is the separator: class _IGNORE, harmless
        cls = _CLASS[c]
        is_dig = cls == _DIGIT
        is_sign = cls == _SIGN
        if any_exp or (cls == _EXP).any():
            any_exp = True
            is_e = cls == _EXP
            bad |= is_e & (in_exp | (ndig == 0))
            mant_dig = is_dig & ~in_exp
            exp_d = is_dig & in_exp
            exp_val = np.where(exp_d, exp_val * 10 + (c - 48), exp_val)
            exp_dig += exp_d
            exp_neg |= is_sign & after_e & (c == 45)
            bad |= is_sign & ~after_e & ((ndig > 0) | neg | (ndot > 0))
            bad |= is_sign & after_e & (exp_dig > 0)
            bad |= (cls == _DOT) & in_exp
            after_e = (after_e & ~is_dig & is_sign) | is_e
            in_exp |= is_e
        else:
            mant_dig = is_dig
            bad |= is_sign & ((ndig > 0) | neg | (ndot > 0))
        neg |= is_sign & (c == 45) & ~in_exp
        mant = np.where(mant_dig, mant * 10 + (c - 48), mant)
        ndig += mant_dig
        nfrac += mant_dig & (ndot > 0)
        ndot += cls == _DOT
        bad |= cls == _INVALID
        idx += 1
        np.minimum(idx, end, out=idx)
    bad |= ndot > 1
    bad |= (ndig == 0) & ((ndot > 0) | neg | in_exp)
    if any_exp:
        bad |= in_exp & (exp_dig == 0)
        bad |= exp_dig > 3
    if bad.any() or (ndig > _MAX_DIGITS).any():
        return None
    empty = ndig == 0
    scale = nfrac.astype(np.int64)
    if any_exp:
        scale = scale - np.where(exp_neg, -exp_val, exp_val)
    if (np.abs(scale) > 22).any():
        return None
    # mant / 10**k with both exact is correctly rounded: the same double as float() of the text
    values = np.where(scale >= 0, mant / _POW10[np.maximum(scale, 0)], mant * _POW10[np.maximum(-scale, 0)])
    values = np.where(neg, -values, values)
    if empty.any():
        values[empty] = np.nan
    return values


@dataclass
class _Column:
    name: str
    kind: str  # "f" float or "wheel"
    required: bool  # the header must have it, and (unless values_checked is False) every row a finite value
    values_checked: bool = True


class _Table:
    """The parsed columns of one CSV file, and a map from row index to file line number."""

    def __init__(self, path: Path, header_line: int, names: list[str]) -> None:
        self.path = path
        self.header_line = header_line
        self.names = names
        self.columns: dict[str, Any] = {}
        self._row_starts: list[int] = []  # first row index of each block
        self._line_maps: list[int | npt.NDArray[np.int64]] = []  # first line number, or one per row

    def add_block_lines(self, first_row: int, lines: int | npt.NDArray[np.int64]) -> None:
        self._row_starts.append(first_row)
        self._line_maps.append(lines)

    def line_of(self, row: int) -> int:
        """1-based file line number of data row ``row``."""
        b = int(np.searchsorted(np.asarray(self._row_starts), row, side="right")) - 1
        m = self._line_maps[b]
        off = row - self._row_starts[b]
        return int(m[off]) if isinstance(m, np.ndarray) else int(m + off)


def _split_header(line: bytes) -> list[str]:
    line = line.removeprefix(b"\xef\xbb\xbf")  # the UTF-8 byte order mark spreadsheet exports put first
    return [f.strip().decode("utf-8", "replace").strip('"') for f in line.rstrip(b"\r\n").split(b",")]


def _read_file(path: Path) -> tuple[U8, int]:
    """The file's bytes at offset `_FRONT` of a uint8 buffer, with `_FRONT` zero bytes before and a newline plus
    zeros after them (read straight into the buffer, no copy); returns (buffer, size of the file)."""
    try:
        with path.open("rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            arr = np.empty(_FRONT + size + len(_PAD), dtype=np.uint8)
            got = 0
            while got < size:  # readinto may return less (pipes, network file systems)
                more = fh.readinto(arr[_FRONT + got : _FRONT + size].data)
                if not more:
                    break
                got += more
    except FileNotFoundError:
        raise DriveError(path, None, "file not found") from None
    except IsADirectoryError:
        raise DriveError(path, None, "is a folder, not a file") from None
    arr[:_FRONT] = 0
    arr[_FRONT + got :] = 0
    arr[_FRONT + got] = 10  # a final newline (harmless if the file has one)
    return arr, got


def _last_newline(arr: U8, lo: int, hi: int) -> int:
    """Index of the last newline in arr[lo:hi], or -1."""
    step = 1 << 16
    while hi > lo:
        j = max(lo, hi - step)
        nl = np.flatnonzero(arr[j:hi] == 10)
        if nl.size:
            return j + int(nl[-1])
        hi = j
    return -1


def _read_table(path: Path, columns: Sequence[_Column]) -> _Table:
    """Parse a CSV with a header into the wanted columns (see the module docstring)."""
    arr, size = _read_file(path)
    end_all = _FRONT + size
    # header: first line that is neither blank nor a comment
    header: list[str] | None = None
    line_no = 0
    pos = _FRONT
    while pos < end_all:
        nl_rel = np.flatnonzero(arr[pos : min(end_all, pos + 65536)] == 10)
        nl = pos + int(nl_rel[0]) if nl_rel.size else min(end_all, pos + 65536)
        if not nl_rel.size and nl < end_all:
            nl = pos + int(np.flatnonzero(arr[pos : end_all + 1] == 10)[0])
        line_no += 1
        raw = arr[pos:nl].tobytes()
        pos = nl + 1
        stripped = raw.strip()
        if stripped and not stripped.startswith(b"#"):
            header = _split_header(raw)
            break
    if header is None:
        raise DriveError(path, None, "no header line (the file is empty)")
    header_line = line_no
    for i, name in enumerate(header):
        if not name:
            raise DriveError(path, header_line, f"empty column name in the header (column {i + 1})")
        if header.index(name) != i:
            raise DriveError(path, header_line, f"column '{name}' appears twice in the header")
    for col in columns:
        if col.required and col.name not in header:
            raise DriveError(
                path, header_line, f"missing column '{col.name}' (the header has: {', '.join(header)})"
                + (": columns are separated by commas" if len(header) == 1 and any(c in header[0] for c in ";\t")
                   else "")
            )
    table = _Table(path, header_line, header)
    wanted = [(c, header.index(c.name)) for c in columns if c.name in header]
    parts: dict[str, list[Any]] = {c.name: [] for c, _ in wanted}
    # the body ends after the last newline: the file's own, or the one `_read_file` put after it
    body_end = end_all if size > 0 and arr[end_all - 1] == 10 else end_all + 1
    n_rows = 0
    first_line = header_line + 1
    bpos = min(pos, body_end)
    while bpos < body_end:
        bend = min(bpos + BLOCK_BYTES, body_end)
        if bend < body_end:
            nl = _last_newline(arr, bpos, bend)
            if nl < 0:  # a single line longer than a block
                nl = bpos + int(np.flatnonzero(arr[bpos:body_end] == 10)[0])
            bend = nl + 1
        got = _fast_block(arr, bpos, bend, len(header), wanted)
        if got is None:
            block = arr[bpos:bend].tobytes()
            got_slow, lines = _slow_block(path, block, first_line, header, wanted)
            rows = len(lines)
            table.add_block_lines(n_rows, lines)
            for name, arr_col in got_slow.items():
                parts[name].append(arr_col)
            first_line += block.count(b"\n")
        else:
            rows = got[1]
            table.add_block_lines(n_rows, first_line)
            for name, arr_col in got[0].items():
                parts[name].append(arr_col)
            first_line += rows  # a fast block has one line per row
        n_rows += rows
        bpos = bend
    del arr
    for c, _ in wanted:
        dtype = np.uint8 if c.kind == "wheel" else np.float64
        if len(parts[c.name]) == 1:
            table.columns[c.name] = parts[c.name][0]
        else:
            table.columns[c.name] = np.concatenate(parts[c.name]) if parts[c.name] else np.empty(0, dtype=dtype)
    # required values must be present and finite
    for c, _ in wanted:
        if c.kind != "f" or not c.values_checked:
            continue
        col = table.columns[c.name]
        ok = np.isfinite(col)
        if not c.required:
            ok |= np.isnan(col)  # empty optional value
        if not ok.all():
            row = int(np.argmin(ok))
            what = "empty value" if np.isnan(col[row]) else f"non-finite value {col[row]!r}"
            raise DriveError(path, table.line_of(row), f"column '{c.name}': {what}")
    return table


def _fast_block(
    arr: U8, bpos: int, bend: int, ncols: int, wanted: Sequence[tuple[_Column, int]]
) -> tuple[dict[str, Any], int] | None:
    """Vectorised parse of the complete lines ``arr[bpos:bend]``; None when they need the per-line reader.
    Field positions are indices into ``a = arr[bpos - _FRONT : bend + len(_PAD)]`` (8+ bytes exist around)."""
    if arr[bpos] == 10:
        return None
    a = arr[bpos - _FRONT : bend + len(_PAD)]
    body = arr[bpos:bend]
    # ',' and '\n' are the separators, and usually the only bytes <= 44: one comparison finds them all
    sep_flat = np.flatnonzero(body <= 44)
    low = body[sep_flat]
    is_sep = (low == 44) | (low == 10)
    if not is_sep.all():
        if np.isin(low, (34, 35)).any():  # quotes or comments: the per-line reader
            return None
        sep_flat = sep_flat[is_sep]  # spaces, CR, '+' inside fields: the general number parser copes
        low = low[is_sep]
    if sep_flat.size == 0 or sep_flat.size % ncols:
        return None
    low = low.reshape(-1, ncols)
    if not (low[:, -1] == 10).all() or (ncols > 1 and not (low[:, :-1] == 44).all()):
        return None
    sep = (sep_flat + _FRONT).reshape(-1, ncols)
    nrows = sep.shape[0]
    line_start = np.empty(nrows, dtype=np.int64)
    line_start[0] = _FRONT
    line_start[1:] = sep[:-1, -1] + 1
    # a whitespace-only line (e.g. "\r\n" or "  ") would have to be skipped: leave those to the per-line reader
    if ncols == 1 and ((sep[:, 0] - line_start) <= 1).any():
        return None
    out: dict[str, Any] = {}
    for col, ci in wanted:
        start = line_start if ci == 0 else sep[:, ci - 1] + 1
        end = sep[:, ci]
        if col.kind == "wheel":
            wheel = _fast_wheel(a, start, end)
            if wheel is None:
                return None
            out[col.name] = wheel
        else:
            got = _parse_numbers(a, start, end)
            if got is None:
                return None
            out[col.name] = got
    return out, nrows


def _fast_wheel(a: U8, start: npt.NDArray[np.int64], end: npt.NDArray[np.int64]) -> U8 | None:
    """The ``wheel`` column: 0 for ``left``, 1 for ``right``; None if any other text (the per-line reader names it)."""
    length = end - start
    length -= (a[np.maximum(end - 1, start)] == 13) & (length > 0)  # CRLF line ends
    head4 = _unaligned(a, "<u4")[start]  # `a` is padded: 4 bytes always exist
    right = (length == 5) & (head4 == _RIGH_U4)
    right &= a[start + 4] == ord("t")
    if not (right | ((length == 4) & (head4 == _LEFT_U4))).all():
        return None
    return right.view(np.uint8)


def _slow_block(
    path: Path, block: bytes, first_line: int, header: list[str], wanted: Sequence[tuple[_Column, int]]
) -> tuple[dict[str, Any], npt.NDArray[np.int64]]:
    """Per-line reader: skips blank and comment lines, raises DriveError naming the line on anything malformed."""
    values: dict[str, list[Any]] = {c.name: [] for c, _ in wanted}
    lines: list[int] = []
    ncols = len(header)
    for k, raw in enumerate(block.split(b"\n")):
        s = raw.strip()
        if not s or s.startswith(b"#"):
            continue
        line = first_line + k
        fields = raw.rstrip(b"\r").split(b",")
        if len(fields) != ncols:
            raise DriveError(path, line, f"expected {ncols} fields as in the header, got {len(fields)}")
        for c, ci in wanted:
            text = fields[ci].strip().strip(b'"').decode("utf-8", "replace")
            if c.kind == "wheel":
                if text not in WHEEL_NAMES:
                    raise DriveError(path, line, f"unknown wheel name '{text}' (expected 'left' or 'right')")
                values[c.name].append(WHEEL_NAMES.index(text))
            elif not text:
                values[c.name].append(math.nan)
            else:
                try:
                    v = float(text)
                except ValueError:
                    raise DriveError(path, line, f"column '{c.name}': not a number: '{text}'") from None
                if c.required and c.values_checked and not math.isfinite(v):
                    raise DriveError(path, line, f"column '{c.name}': non-finite value '{text}'")
                values[c.name].append(v)
        lines.append(line)
    out: dict[str, Any] = {}
    for c, _ in wanted:
        dtype = np.uint8 if c.kind == "wheel" else np.float64
        out[c.name] = np.asarray(values[c.name], dtype=dtype)
    return out, np.asarray(lines, dtype=np.int64)


def _check_increasing(table: _Table, t: F64, what: str, rows: npt.NDArray[np.int64] | None = None) -> None:
    """Strictly increasing timestamps; ``rows`` maps positions of ``t`` to table rows (for per-wheel checks)."""
    if t.size < 2:
        return
    d = np.diff(t)
    if (d > 0).all():
        return
    k = int(np.argmin(d > 0)) + 1
    row = int(rows[k]) if rows is not None else k
    prev = int(rows[k - 1]) if rows is not None else k - 1
    raise DriveError(
        table.path,
        table.line_of(row),
        f"time {float(t[k])!r}{what} does not increase "
        f"(previous sample at line {table.line_of(prev)} has t = {float(t[k - 1])!r})",
    )


# ---------------------------------------------------------------------------------------------------- readers


def read_imu(path: str | Path, accel: bool = False) -> ImuData:
    """Read ``imu.csv``: columns t, wheel, gx, gy, gz (required) and ax, ay, az (optional, read when ``accel``).

    Each wheel's time must increase strictly.
    """
    path = Path(path)
    cols = [_Column("t", "f", True), _Column("wheel", "wheel", True)]
    cols += [_Column(n, "f", True) for n in ("gx", "gy", "gz")]
    if accel:
        cols += [_Column(n, "f", False) for n in ("ax", "ay", "az")]
    table = _read_table(path, cols)
    c = table.columns
    t = c["t"]
    wheel = c["wheel"]
    for i, name in enumerate(WHEEL_NAMES):
        rows = np.flatnonzero(wheel == i)
        _check_increasing(table, t[rows], f" of wheel '{name}'", rows)
    gyro = np.column_stack([c["gx"], c["gy"], c["gz"]]) if t.size else np.empty((0, 3))
    acc = None
    if accel and all(n in c for n in ("ax", "ay", "az")):
        acc = np.column_stack([c["ax"], c["ay"], c["az"]])
    return ImuData(t=t, wheel=wheel, gyro_rad_s=gyro, accel_m_s2=acc)


def _increasing_rows(table: _Table, t: F64, notes: list[str]) -> npt.NDArray[np.bool_]:
    """Rows whose time is later than every earlier row's (interchange.md asks increasing time only of imu.csv):
    repeated or earlier times are dropped, as the daemon drops out-of-order fixes, and noted."""
    if t.size < 2:
        return np.ones(t.size, dtype=bool)
    ok = np.ones(t.size, dtype=bool)
    ok[1:] = t[1:] > np.maximum.accumulate(t)[:-1]
    if not ok.all():
        first = int(np.flatnonzero(~ok)[0])
        notes.append(f"{int((~ok).sum())} rows dropped: their time does not increase (the first at line "
                     f"{table.line_of(first)}, t = {float(t[first])!r})")
    return ok


def read_gps_csv(path: str | Path) -> GpsData:
    """Read ``gps.csv`` (t, lat, lon required; alt, fix, hdop, speed_m_s, course_deg optional). Rows with ``fix`` 0
    are dropped; an empty ``fix`` counts as a fix."""
    path = Path(path)
    cols = [_Column("t", "f", True), _Column("lat", "f", True, False), _Column("lon", "f", True, False)]
    cols += [_Column(n, "f", False) for n in ("alt", "fix", "hdop", "speed_m_s", "course_deg")]
    table = _read_table(path, cols)
    c = table.columns
    t = c["t"]
    notes: list[str] = []
    in_order = _increasing_rows(table, t, notes)
    n = t.size
    nan = np.full(n, np.nan)
    fix = c.get("fix", np.full(n, 1.0))
    fix = np.where(np.isnan(fix), 1.0, fix)
    # fix 0 (no fix) and 6/7/8 (estimated, manual, simulator: not measurements) are not used
    keep = ~np.isin(fix, sorted(NOT_MEASURED_QUALITIES)) & in_order
    # lat/lon may be empty on no-fix rows; on the others they must be WGS84 angles
    for name, lim in (("lat", 90.0), ("lon", 360.0)):
        badrow = np.flatnonzero(keep & ~(np.abs(c[name]) <= lim))
        if badrow.size:
            row = int(badrow[0])
            what = "empty value" if np.isnan(c[name][row]) else f"{float(c[name][row])!r} is not a WGS84 angle"
            raise DriveError(path, table.line_of(row), f"column '{name}': {what}")
    return GpsData(
        t=t[keep],
        lat_deg=c["lat"][keep],
        lon_deg=c["lon"][keep],
        alt_m=c.get("alt", nan)[keep],
        fix=fix[keep].astype(np.int64),
        hdop=c.get("hdop", nan)[keep],
        source=path.name,
        rows_no_fix=int((in_order & (fix == 0)).sum()),
        notes=notes,
        speed_m_s=c["speed_m_s"][keep] if "speed_m_s" in c else None,
        course_deg=c["course_deg"][keep] if "course_deg" in c else None,
    )


def read_gps_nmea(path: str | Path) -> tuple[GpsData, HeadingData | None]:
    """Read ``gps.nmea`` (GGA/RMC positions, HDT/THS heading; lines optionally prefixed by ``t,``) with the
    gateway's own NMEA parser (`inertial_gateway.gnss`, built on pynmeagps). Lines without the ``t,`` prefix take
    the sentence's UTC time, which is only on the drive's clock if the drive's clock is UTC (noted in ``notes``).
    Fixes with quality 0 are dropped."""
    from .gnss import GnssFix, Heading, parse_log

    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise DriveError(path, None, "file not found") from None
    fixes: list[tuple[float, GnssFix]] = []
    headings: list[tuple[float, float]] = []
    no_prefix = 0
    no_fix = 0
    for t_prefix, rec in parse_log(data, "nmea"):
        t = t_prefix
        if t is None:
            t = rec.t_utc_s if isinstance(rec, GnssFix) else (fixes[-1][0] if fixes else None)
            no_prefix += 1
        if t is None:
            continue
        t = float(t)
        if isinstance(rec, GnssFix):
            if not rec.usable:  # no fix, or not a measurement (quality 6/7/8, RMC modes E/M/S/N)
                no_fix += 1
                continue
            fixes.append((float(t), rec))
        elif isinstance(rec, Heading):
            headings.append((float(t), rec.yaw_enu))
    notes = ["parsed with inertial_gateway.gnss.parse_log (pynmeagps)"]
    if no_prefix:
        notes.append(f"{no_prefix} records without a 't,' prefix were timed by their NMEA UTC time")
    t_fix = np.array([f[0] for f in fixes], dtype=np.float64)
    order = np.argsort(t_fix, kind="stable")

    def col(get: Any) -> F64:
        return np.array([math.nan if get(f[1]) is None else get(f[1]) for f in fixes], dtype=np.float64)[order]

    gps = GpsData(
        t=t_fix[order],
        lat_deg=col(lambda f: f.lat_deg),
        lon_deg=col(lambda f: f.lon_deg),
        alt_m=col(lambda f: f.alt_m),
        fix=np.array([f[1].fix_quality or 1 for f in fixes], dtype=np.int64)[order],
        hdop=col(lambda f: f.hdop),
        source=path.name,
        rows_no_fix=no_fix,
        notes=notes,
        speed_m_s=col(lambda f: f.speed_m_s),
        course_deg=col(lambda f: f.course_deg),
    )
    heading = None
    if headings:
        h = np.array(headings, dtype=np.float64)
        h = h[np.argsort(h[:, 0], kind="stable")]
        heading = HeadingData(t=h[:, 0].copy(), yaw_enu=h[:, 1].copy(), source=path.name)
    return gps, heading


def read_heading(path: str | Path) -> HeadingData:
    """Read ``heading.csv`` (t, yaw in radians ENU)."""
    path = Path(path)
    table = _read_table(path, [_Column("t", "f", True), _Column("yaw", "f", True)])
    notes: list[str] = []
    ok = _increasing_rows(table, table.columns["t"], notes)
    return HeadingData(t=table.columns["t"][ok], yaw_enu=table.columns["yaw"][ok], source=path.name, notes=notes)


def read_truth(path: str | Path) -> TruthData:
    """Read ``truth.csv`` (t, x, y, yaw, v_left, v_right)."""
    path = Path(path)
    names = ("t", "x", "y", "yaw", "v_left", "v_right")
    table = _read_table(path, [_Column(n, "f", True) for n in names])
    c = table.columns
    _check_increasing(table, c["t"], "")
    return TruthData(c["t"], c["x"], c["y"], c["yaw"], c["v_left"], c["v_right"])


def read_drive(path: str | Path, accel: bool = False) -> Drive:
    """Read a drive folder. ``gps.csv`` is preferred over ``gps.nmea``; a heading from ``heading.csv`` is preferred
    over HDT/THS sentences in ``gps.nmea``."""
    import time

    root = Path(path)
    if not root.is_dir():
        raise DriveError(root, None, "not a drive folder")
    timings: dict[str, float] = {}
    try:
        vehicle = load_vehicle(root / "vehicle.toml")
    except ConfigError as exc:
        raise DriveError(root / "vehicle.toml", None, str(exc).split(": ", 1)[-1]) from None
    t0 = time.perf_counter()
    imu = read_imu(root / "imu.csv", accel=accel)
    timings["imu_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    heading = None
    if (root / "gps.csv").exists():
        gps_path = root / "gps.csv"
        gps = read_gps_csv(gps_path)
    elif (root / "gps.nmea").exists():
        gps_path = root / "gps.nmea"
        gps, heading = read_gps_nmea(gps_path)
    else:
        raise DriveError(root / "gps.csv", None, "file not found (nor gps.nmea)")
    heading_path = gps_path
    if (root / "heading.csv").exists():
        heading_path = root / "heading.csv"
        heading = read_heading(heading_path)
    truth = read_truth(root / "truth.csv") if (root / "truth.csv").exists() else None
    timings["other_s"] = time.perf_counter() - t0
    _check_one_clock(root / "imu.csv", imu.t, gps_path, gps.t)
    if heading is not None:
        _check_one_clock(root / "imu.csv", imu.t, heading_path, heading.t)
    return Drive(root, vehicle, imu, gps, heading, truth, timings)


# a file's times must come within this of the IMU's time span (interchange.md: one clock for all files)
CLOCK_OVERLAP_MARGIN_S = 10.0


def _check_one_clock(imu_path: Path, imu_t: F64, path: Path, t: F64) -> None:
    """A file whose times all lie outside the IMU's span is on another clock (GPS UTC seconds beside host time,
    a logger's offset): processed anyway, no fix would ever meet the odometry."""
    if len(imu_t) == 0 or len(t) == 0:
        return
    lo, hi = float(np.min(imu_t)), float(np.max(imu_t))
    inside = (t >= lo - CLOCK_OVERLAP_MARGIN_S) & (t <= hi + CLOCK_OVERLAP_MARGIN_S)
    if not inside.any():
        raise DriveError(path, None, f"its times {float(t[0]):.3f} .. {float(t[-1]):.3f} s do not overlap "
                         f"{imu_path.name}'s {lo:.3f} .. {hi:.3f} s: all files of a drive share one clock "
                         "(interchange.md)")


# ---------------------------------------------------------------------------------------------------- writers


def _format_rows(fmt: str, columns: Sequence[Any], n: int, chunk: int = 200_000) -> Iterable[str]:
    """Yield text of ``n`` rows, formatting ``chunk`` rows per Python call (``%`` on one long tuple)."""
    for i in range(0, n, chunk):
        j = min(n, i + chunk)
        flat: list[Any] = []
        cols = [c[i:j] for c in columns]
        rows = list(zip(*[c.tolist() if isinstance(c, np.ndarray) else list(c) for c in cols], strict=True))
        for r in rows:
            flat.extend(r)
        yield (fmt * (j - i)) % tuple(flat)


def write_csv(path: str | Path, header: str, fmt: str, columns: Sequence[Any]) -> None:
    """Write ``columns`` (equal length) with the ``%``-format of one row (ending in a newline)."""
    n = len(columns[0]) if columns else 0
    with open(path, "w", encoding="utf-8", newline="\n") as fh:
        fh.write(header + "\n")
        fh.writelines(_format_rows(fmt, columns, n))


def write_speeds(path: str | Path, speeds: Mapping[str, SpeedBatch]) -> int:
    """``speeds.csv``: t, wheel, omega (rad/s), bias (rad/s), speed (m/s); the wheels' rows merged in time order.
    Returns the number of rows."""
    ts, names, om, bi, sp = [], [], [], [], []
    for name, b in speeds.items():
        ts.append(b.t)
        names.append(np.full(b.t.size, WHEEL_NAMES.index(name) if name in WHEEL_NAMES else 0, dtype=np.uint8))
        om.append(b.omega_rad_s)
        bi.append(b.bias_rad_s)
        sp.append(b.speed_m_s)
    if not ts:
        write_csv(path, "t,wheel,omega,bias,speed", "", [[]])
        return 0
    t = np.concatenate(ts)
    w = np.concatenate(names)
    order = np.lexsort((w, t))
    label = np.array(WHEEL_NAMES, dtype=object)[w[order]]
    cols = [t[order], label, np.concatenate(om)[order], np.concatenate(bi)[order], np.concatenate(sp)[order]]
    write_csv(path, "t,wheel,omega,bias,speed", "%.4f,%s,%.6f,%.7f,%.6f\n", cols)
    return int(t.size)


def write_odometry(path: str | Path, odom: OdometryBatch) -> int:
    """``odometry.csv``: t, x (UTM easting), y (UTM northing), yaw (ENU rad) of dead reckoning."""
    write_csv(path, "t,x,y,yaw", "%.4f,%.4f,%.4f,%.6f\n", [odom.t, odom.x_m, odom.y_m, odom.yaw_enu])
    return int(odom.t.size)


def write_trajectory(path: str | Path, t: F64, x_m: F64, y_m: F64, yaw_enu: F64) -> int:
    """``trajectory.csv``: t, x, y, yaw of the fused pose."""
    write_csv(path, "t,x,y,yaw", "%.4f,%.4f,%.4f,%.6f\n", [t, x_m, y_m, yaw_enu])
    return int(np.asarray(t).size)


def write_imu(path: str | Path, t: F64, wheel: U8, gyro_rad_s: F64, accel_m_s2: F64 | None = None) -> None:
    """``imu.csv`` of a drive (rows in the given order; ``wheel`` 0 left, 1 right)."""
    label = np.array(WHEEL_NAMES, dtype=object)[np.asarray(wheel, dtype=np.intp)]
    cols: list[Any] = [t, label, gyro_rad_s[:, 0], gyro_rad_s[:, 1], gyro_rad_s[:, 2]]
    if accel_m_s2 is None:
        write_csv(path, "t,wheel,gx,gy,gz", "%.6f,%s,%.6f,%.6f,%.6f\n", cols)
    else:
        cols += [accel_m_s2[:, 0], accel_m_s2[:, 1], accel_m_s2[:, 2]]
        write_csv(path, "t,wheel,gx,gy,gz,ax,ay,az", "%.6f,%s,%.6f,%.6f,%.6f,%.4f,%.4f,%.4f\n", cols)


def write_gps(path: str | Path, t: F64, lat_deg: F64, lon_deg: F64, alt_m: F64, fix: Any, hdop: F64) -> None:
    """``gps.csv`` of a drive."""
    write_csv(path, "t,lat,lon,alt,fix,hdop", "%.3f,%.9f,%.9f,%.2f,%d,%.1f\n", [t, lat_deg, lon_deg, alt_m, fix, hdop])


def write_heading(path: str | Path, t: F64, yaw_enu: F64) -> None:
    """``heading.csv`` of a drive."""
    write_csv(path, "t,yaw", "%.6f,%.6f\n", [t, yaw_enu])


def write_truth(path: str | Path, truth: TruthData) -> None:
    """``truth.csv`` of a drive."""
    cols = [truth.t, truth.x_m, truth.y_m, truth.yaw_enu, truth.v_left_m_s, truth.v_right_m_s]
    write_csv(path, "t,x,y,yaw,v_left,v_right", "%.3f,%.4f,%.4f,%.6f,%.5f,%.5f\n", cols)


def write_vehicle(path: str | Path, vehicle: VehicleConfig) -> None:
    """``vehicle.toml`` of a drive."""
    lines = ["[vehicle]", f"track_width_m = {vehicle.track_width_m!r}"]
    for name in WHEEL_NAMES:
        w = vehicle.wheel(name)
        lines += [f"[wheels.{name}]", f"radius_m = {w.radius_m!r}", f'axle_axis = "{w.axle_axis}"']
        if w.radius_scale != 1.0:
            lines.append(f"radius_scale = {w.radius_scale!r}")
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")
