"""A lab's field log (CSV) read with a column map and units, interpolated to the frame times.

The log is whatever the coil controller wrote: any column order, with or without a header,
comma / semicolon / tab / whitespace separated, lines starting with ``#`` ignored. The
columns are named by ``t,bx,by,bz`` (optionally ``,fx,fy,fz``, the gradient force on the
magnet in N), each a header name or a 0-based index. Times are exact integers in ns after
the unit conversion (``decimal``), so a log in ns or in s with many digits loses nothing;
an ISO 8601 time (``2024-05-01T10:00:00.25Z``, no zone = UTC) is read as Unix time.

Interpolation is linear between the two samples around a frame's time (the field is a
commanded, smooth signal; the thesis' PRBM takes the field b of each frame in its joint
torques, eq. 2.32). A frame before the
first sample, after the last one, or between two samples further apart than ``max_gap_ns``
gets a NaN field: vision runs on it, the model-based estimators skip it.
"""

from __future__ import annotations

import csv
import datetime as _dt
import decimal
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

FIELD_UNITS_T = {"T": 1.0, "mT": 1e-3, "uT": 1e-6, "G": 1e-4}  # tesla per unit
TIME_UNITS_NS = {"s": 10**9, "ms": 10**6, "us": 10**3, "ns": 1}  # ns per unit
COLUMN_ROLES = ("t", "bx", "by", "bz")
FORCE_ROLES = ("fx", "fy", "fz")


def time_unit_ns(unit: str, what: str = "time unit") -> int:
    if unit not in TIME_UNITS_NS:
        raise ValueError(f"{what} must be one of {', '.join(TIME_UNITS_NS)}, got {unit!r}")
    return TIME_UNITS_NS[unit]


_ISO = re.compile(
    r"(\d{4}-\d{2}-\d{2}[T ]\d{2}:\d{2}:\d{2})(\.\d+)?(Z|[+-]\d{2}:?\d{2})?", re.ASCII
)
_EPOCH = _dt.datetime(1970, 1, 1, tzinfo=_dt.UTC)


def iso_to_ns(text: str) -> int | None:
    """An ISO 8601 date and time (``2024-05-01T10:00:00.123456789Z``; no zone = UTC) as Unix
    time in exact integer ns, or None if ``text`` is not one."""
    m = _ISO.fullmatch(text.strip())
    if m is None:
        return None
    zone = m.group(3) or "+00:00"
    when = _dt.datetime.fromisoformat(m.group(1).replace(" ", "T") + zone.replace("Z", "+00:00"))
    whole = (when - _EPOCH) // _dt.timedelta(seconds=1)
    frac = decimal.Decimal(m.group(2) or "0") * 10**9
    return whole * 10**9 + int(frac.to_integral_value(rounding=decimal.ROUND_HALF_EVEN))


def to_ns(text: str, unit_ns: int) -> int:
    """A time given as text, in a unit of ``unit_ns`` ns or as an ISO 8601 date and time
    (then Unix time, whatever the unit), as exact integer ns (ValueError if neither)."""
    text = text.strip()
    try:
        return int(text) * unit_ns
    except ValueError:
        pass
    iso = iso_to_ns(text)
    if iso is not None:
        return iso
    try:
        d = decimal.Decimal(text)
    except decimal.InvalidOperation:
        raise ValueError(f"not a number: {text!r}") from None
    if not d.is_finite():
        raise ValueError(f"not a finite time: {text!r}")
    return int((d * unit_ns).to_integral_value(rounding=decimal.ROUND_HALF_EVEN))


def read_table(
    path: Path, header_test=None
) -> tuple[list[str] | None, list[tuple[int, list[str]]]]:
    """(header or None, [(line number, cells)]) of a CSV-like text file. The first row is
    the header when ``header_test(cells)`` is true (default: some cell is not a number)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise FileNotFoundError(f"file not found: {path}") from None
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    lines = [
        (n, ln)
        for n, ln in enumerate(text.splitlines(), 1)
        if ln.strip() and not ln.lstrip().startswith("#")
    ]
    if not lines:
        raise ValueError(f"{path}: no rows")
    first = lines[0][1]
    counts = {d: first.count(d) for d in (",", ";", "\t")}
    delim = max(counts, key=counts.get) if max(counts.values()) > 0 else None
    rows = []
    for n, ln in lines:
        cells = next(csv.reader([ln], delimiter=delim)) if delim else ln.split()
        rows.append((n, [c.strip() for c in cells]))
    header = None
    if header_test is None:

        def header_test(cells):
            return any(not is_value(c) for c in cells if c != "")

    if header_test(rows[0][1]):
        header = rows[0][1]
        rows = rows[1:]
        if len(set(header)) != len(header):
            raise ValueError(f"{path}: duplicate column names in the header {header}")
    if not rows:
        raise ValueError(f"{path}: a header and no rows")
    return header, rows


def is_value(text: str) -> bool:
    """A number or an ISO 8601 time (a data cell, not a column name)."""
    try:
        float(text)
        return True
    except ValueError:
        return iso_to_ns(text) is not None


def parse_columns(spec: str, header: list[str] | None, path: Path) -> dict[str, int]:
    """``t,bx,by,bz[,fx,fy,fz]`` -> role -> 0-based column index."""
    parts = [p.strip() for p in spec.split(",")]
    if len(parts) not in (4, 7) or any(p == "" for p in parts):
        raise ValueError(
            f"--field-columns needs 4 entries (t,bx,by,bz) or 7 (t,bx,by,bz,fx,fy,fz), "
            f"names or 0-based indices, got {spec!r}"
        )
    roles = (*COLUMN_ROLES, *FORCE_ROLES)[: len(parts)]
    out = {}
    for role, p in zip(roles, parts, strict=True):
        if p.isdigit():
            out[role] = int(p)
        elif header is None:
            raise ValueError(
                f"{path}: --field-columns names column {p!r}, but the file has no header "
                f"(give 0-based indices)"
            )
        elif p not in header:
            raise ValueError(f"{path}: no column {p!r}; the header has {header}")
        else:
            out[role] = header.index(p)
    if len(set(out.values())) != len(out):
        raise ValueError(f"--field-columns {spec!r} names one column twice")
    return out


@dataclass
class FieldLog:
    """Samples of the field (T, world frame) and optionally the gradient force (N)."""

    path: Path
    t_ns: np.ndarray  # (n,) int64, strictly increasing, on the image clock (offset applied)
    B_T: np.ndarray  # (n, 3)
    F_N: np.ndarray | None  # (n, 3)
    columns: dict[str, str]
    skipped_rows: list[int] = field(default_factory=list)  # line numbers with an empty value

    @property
    def median_interval_ns(self) -> float:
        return float(np.median(np.diff(self.t_ns))) if self.t_ns.size >= 2 else math.nan

    def at(
        self, t_ns: np.ndarray, max_gap_ns: int
    ) -> tuple[np.ndarray, np.ndarray | None, list[str | None]]:
        """Field (m, 3) and force (m, 3) at the times ``t_ns``; NaN rows where the log does not
        cover a time, with the reason per time (None where covered)."""
        t = np.asarray(t_ns, np.int64)
        ts = self.t_ns
        j = np.searchsorted(ts, t, side="right")  # ts[j-1] <= t < ts[j]
        reasons: list[str | None] = []
        w = np.full(t.shape, np.nan)
        lo = np.clip(j - 1, 0, ts.size - 1)
        hi = np.clip(j, 0, ts.size - 1)
        for k in range(t.size):
            if t[k] < ts[0]:
                reasons.append("before the field log starts")
            elif t[k] > ts[-1]:
                reasons.append("after the field log ends")
            elif t[k] == ts[lo[k]]:
                w[k] = 0.0
                hi[k] = lo[k]
                reasons.append(None)
            elif int(ts[hi[k]] - ts[lo[k]]) > max_gap_ns:
                gap = (ts[hi[k]] - ts[lo[k]]) / 1e9
                reasons.append(f"in a {gap:.6g} s gap of the field log (> --max-gap)")
            else:
                w[k] = float(t[k] - ts[lo[k]]) / float(ts[hi[k]] - ts[lo[k]])
                reasons.append(None)
        ok = np.isfinite(w)

        def interp(v: np.ndarray) -> np.ndarray:
            out = np.full((t.size, 3), np.nan)
            out[ok] = (1.0 - w[ok, None]) * v[lo[ok]] + w[ok, None] * v[hi[ok]]
            return out

        return interp(self.B_T), (None if self.F_N is None else interp(self.F_N)), reasons


def read_field_log(
    path, columns: str, *, field_unit: str = "T", time_unit: str = "s", time_offset_ns: int = 0
) -> FieldLog:
    """Read a field CSV. ``columns``: ``"t,bx,by,bz"`` as names or 0-based indices (in that
    order), optionally with ``fx,fy,fz``; ``time_offset_ns`` is added to the log's times to
    put them on the image clock. Rows with an empty value are skipped (a gap), text that is
    not a number is an error naming line and column."""
    path = Path(path)
    if field_unit not in FIELD_UNITS_T:
        raise ValueError(
            f"--field-unit must be one of {', '.join(FIELD_UNITS_T)}, got {field_unit!r}"
        )
    unit_ns = time_unit_ns(time_unit, "--time-unit")
    scale = FIELD_UNITS_T[field_unit]
    header, rows = read_table(path)
    cols = parse_columns(columns, header, path)
    width = max(cols.values()) + 1
    t_list, v_list, skipped = [], [], []
    for line, cells in rows:
        if len(cells) < width:
            raise ValueError(f"{path}:{line}: {len(cells)} columns, --field-columns needs {width}")
        if any(cells[i] == "" or cells[i].lower() == "nan" for i in cols.values()):
            skipped.append(line)
            continue
        try:
            t = to_ns(cells[cols["t"]], unit_ns)
        except ValueError as e:
            raise ValueError(f"{path}:{line}: time column {cols['t']}: {e}") from None
        vals = []
        for role in list(cols)[1:]:
            try:
                x = float(cells[cols[role]])
            except ValueError:
                raise ValueError(
                    f"{path}:{line}: column {cols[role]} ({role}) is not a number: "
                    f"{cells[cols[role]]!r}"
                ) from None
            if not math.isfinite(x):
                raise ValueError(f"{path}:{line}: column {cols[role]} ({role}) is {x}")
            vals.append(x)
        t_list.append(t + int(time_offset_ns))
        v_list.append(vals)
    if not t_list:
        raise ValueError(f"{path}: no row with all of the columns {columns!r} filled")
    t_ns = np.asarray(t_list, np.int64)
    if np.any(np.diff(t_ns) <= 0):
        k = int(np.flatnonzero(np.diff(t_ns) <= 0)[0])
        lines = [ln for ln, _ in rows if ln not in skipped]
        raise ValueError(
            f"{path}:{lines[k + 1]}: the time does not increase "
            f"({(t_ns[k + 1] - time_offset_ns) / unit_ns} {time_unit} after "
            f"{(t_ns[k] - time_offset_ns) / unit_ns} {time_unit})"
        )
    v = np.asarray(v_list, np.float64)
    names = {role: (header[i] if header else f"column {i}") for role, i in cols.items()}
    return FieldLog(
        path=path,
        t_ns=t_ns,
        B_T=v[:, 0:3] * scale,
        F_N=v[:, 3:6] if v.shape[1] == 6 else None,
        columns=names,
        skipped_rows=skipped,
    )
