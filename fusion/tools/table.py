"""Strict CSV tables: every problem is reported with file, line and field.

The dataset format stores each stream as a comma-separated file whose first line is a header. This module
parses such a file into numpy columns and checks, in one pass:

- the header holds every required column and no unknown one;
- every row has as many fields as the header (a truncated last line is caught here);
- every value parses; ``nan`` and ``inf`` are rejected (an *empty* cell means "not available" and is
  allowed only in columns declared optional);
- values lie inside their declared bounds (latitude within +-90 deg, HDOP >= 0, ...);
- the time column is strictly increasing (duplicates and reversals are named separately).

Line numbers are 1-based and count the header as line 1, as an editor shows them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from fusion.errors import DataError, Issue

ColumnKind = Literal["float", "int", "str"]


@dataclass(frozen=True, slots=True)
class Column:
    """Declaration of one column of a table.

    ``present``: the header must contain it. ``nullable``: a cell may be empty (read as NaN, or "" for
    strings). ``lo``/``hi``: inclusive bounds on the value; violating them is an "impossible value".
    """

    name: str
    kind: ColumnKind = "float"
    present: bool = True
    nullable: bool = False
    lo: float | None = None
    hi: float | None = None
    unit: str = ""
    doc: str = ""


@dataclass(frozen=True, slots=True)
class Table:
    """Parsed columns. Absent optional columns are filled with NaN (or "")."""

    path: Path
    columns: dict[str, np.ndarray]
    header: tuple[str, ...]

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def __len__(self) -> int:
        return len(next(iter(self.columns.values()))) if self.columns else 0

    def has(self, name: str) -> bool:
        """True when the file itself had this column."""
        return name in self.header


class _Collector:
    def __init__(self, path: Path, limit: int):
        self.path, self.limit, self.issues = str(path), limit, []

    def add(self, line: int | None, field: str | None, message: str) -> None:
        if len(self.issues) < self.limit:
            self.issues.append(Issue(self.path, line, field, message))

    @property
    def full(self) -> bool:
        return len(self.issues) >= self.limit


def read_table(
    path: str | Path,
    columns: list[Column] | tuple[Column, ...],
    *,
    time_column: str | None = "t",
    max_issues: int = 20,
) -> Table:
    """Read and validate ``path``. Raises :class:`DataError` listing up to ``max_issues`` problems."""
    path = Path(path)
    issues = _Collector(path, max_issues)
    try:
        text = path.read_text(encoding="utf-8-sig")  # a leading UTF-8 BOM (spreadsheet exports) is dropped
    except FileNotFoundError:
        raise DataError.at(path, None, None, "file not found") from None
    except IsADirectoryError:
        raise DataError.at(path, None, None, "is a folder, expected a CSV file") from None
    except UnicodeDecodeError as exc:
        line = text_line_of(path, exc.start)
        raise DataError.at(path, line, None, f"not UTF-8 text (byte 0x{exc.object[exc.start]:02x}: {exc.reason}); "
                           "binary file or another encoding?") from None
    lines = text.splitlines()
    if not lines or not lines[0].strip():
        raise DataError.at(path, 1, None, "empty file: expected a header line")

    header = tuple(h.strip() for h in lines[0].split(","))
    declared = {c.name: c for c in columns}
    for name in header:
        if name not in declared:
            issues.add(1, name, f"unknown column (known: {', '.join(declared)})")
    if len(set(header)) != len(header):
        dup = sorted({h for h in header if header.count(h) > 1})
        issues.add(1, dup[0], "column appears more than once in the header")
    for col in columns:
        if col.present and col.name not in header:
            issues.add(1, col.name, "missing column")
    if issues.issues:
        raise DataError(issues.issues)

    body = lines[1:]
    rows = [line.split(",") for line in body]
    width = len(header)
    counts = np.fromiter((len(r) for r in rows), dtype=np.int64, count=len(rows))
    bad_rows = np.flatnonzero(counts != width)
    for i in bad_rows:
        if not body[i].strip():
            issues.add(i + 2, None, "empty line")
        else:
            issues.add(i + 2, None, f"expected {width} fields, found {counts[i]} (truncated or malformed line)")
        if issues.full:
            break
    if issues.issues:
        raise DataError(issues.issues)

    n = len(rows)
    out: dict[str, np.ndarray] = {}
    for col in columns:
        if col.name not in header:
            out[col.name] = np.full(n, "", dtype=object) if col.kind == "str" else np.full(n, np.nan)
            continue
        j = header.index(col.name)
        raw = np.array([r[j].strip() for r in rows], dtype=str) if n else np.array([], dtype=str)
        out[col.name] = _parse_column(raw, col, issues)
        if issues.full:
            break
    if issues.issues:
        raise DataError(issues.issues)

    if time_column is not None and n:
        _check_time(out[time_column], time_column, issues)
    if issues.issues:
        raise DataError(issues.issues)
    return Table(path, out, header)


def text_line_of(path: Path, byte_offset: int) -> int | None:
    """1-based line holding ``byte_offset`` of ``path`` (for an encoding error), or None."""
    try:
        return path.read_bytes()[:byte_offset].count(b"\n") + 1
    except OSError:
        return None


def _parse_column(raw: np.ndarray, col: Column, issues: _Collector) -> np.ndarray:
    empty = raw == ""
    if col.kind == "str":
        if not col.nullable:
            for i in np.flatnonzero(empty)[:5]:
                issues.add(i + 2, col.name, "empty value in a required column")
        return raw.astype(object)
    if empty.any() and not col.nullable:
        for i in np.flatnonzero(empty)[:5]:
            issues.add(i + 2, col.name, "empty value in a required column")
        return np.full(len(raw), np.nan)
    unparsed = np.zeros(len(raw), dtype=bool)
    try:
        values = np.where(empty, "nan", raw).astype(np.float64)
    except ValueError:
        values = np.full(len(raw), np.nan)
        for i, s in enumerate(raw):
            if empty[i]:
                continue
            try:
                values[i] = float(s)
            except ValueError:
                unparsed[i] = True
                issues.add(i + 2, col.name, f"not a number: {str(s)!r}")
                if issues.full:
                    return values
    nonfinite = ~np.isfinite(values) & ~empty & ~unparsed
    for i in np.flatnonzero(nonfinite)[:5]:
        issues.add(i + 2, col.name, f"non-finite value {str(raw[i])!r} (leave the cell empty for 'not available')")
    ok = np.isfinite(values)
    if col.kind == "int":
        for i in np.flatnonzero(ok & (values != np.round(values)))[:5]:
            issues.add(i + 2, col.name, f"expected an integer, found {str(raw[i])!r}")
    if col.lo is not None:
        for i in np.flatnonzero(ok & (values < col.lo))[:5]:
            issues.add(i + 2, col.name, f"impossible value {raw[i]} (must be >= {col.lo:g}{_u(col)})")
    if col.hi is not None:
        for i in np.flatnonzero(ok & (values > col.hi))[:5]:
            issues.add(i + 2, col.name, f"impossible value {raw[i]} (must be <= {col.hi:g}{_u(col)})")
    return values


def _u(col: Column) -> str:
    return f" {col.unit}" if col.unit else ""


def _check_time(t: np.ndarray, name: str, issues: _Collector) -> None:
    """Strictly increasing: duplicates and reversals are different mistakes and are named so."""
    d = np.diff(t)
    for i in np.flatnonzero(d == 0)[:5]:
        issues.add(i + 3, name, f"duplicate timestamp {float(t[i + 1])!r} (same as line {i + 2})")
    for i in np.flatnonzero(d < 0)[:5]:
        issues.add(i + 3, name, f"non-monotonic timestamp {float(t[i + 1])!r} < {float(t[i])!r} on line {i + 2}")


def format_table(columns: dict[str, np.ndarray], order: list[str], formats: dict[str, str]) -> str:
    """Render columns as CSV text. NaN (or "") becomes an empty cell. ``formats`` maps name to a format spec."""
    n = len(columns[order[0]]) if order else 0
    cells: list[list[str]] = []
    for name in order:
        values = columns[name]
        fmt = formats.get(name, ".9g")
        if fmt == "s":
            cells.append([str(v) for v in values])
        else:
            arr = np.asarray(values, dtype=np.float64)
            cells.append(["" if not np.isfinite(v) else format(v, fmt) for v in arr.tolist()])
    lines = [",".join(order)]
    lines.extend(",".join(row) for row in zip(*cells, strict=True)) if n else None
    return "\n".join(lines) + "\n"
