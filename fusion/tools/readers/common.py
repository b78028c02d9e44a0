"""Helpers shared by the source-format readers: strict numeric text parsing and npy loading."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fusion.errors import DataError


def read_text_lines(path: Path) -> list[str]:
    """The lines of a UTF-8 text file (a BOM dropped); a missing file, a folder or binary data is a DataError."""
    try:
        return Path(path).read_text(encoding="utf-8-sig").splitlines()
    except FileNotFoundError:
        raise DataError.at(path, None, None, "file not found") from None
    except IsADirectoryError:
        raise DataError.at(path, None, None, "is a folder, expected a text file") from None
    except UnicodeDecodeError as exc:
        raise DataError.at(path, None, None, f"not UTF-8 text (byte 0x{exc.object[exc.start]:02x} at offset "
                           f"{exc.start}): binary file or another encoding?") from None


def read_numeric_rows(path: Path, names: tuple[str, ...], *, sep: str | None, header: bool,
                      strictly_increasing: int | None = None, comment: str = "#") -> np.ndarray:
    """Parse a whitespace- or ``sep``-separated numeric text file into an (N, len(names)) array.

    Errors name the file, the 1-based line and the column (by ``names``): wrong field count, not a number,
    non-finite, and (for column ``strictly_increasing``) duplicate or decreasing values.
    """
    path = Path(path)
    lines = read_text_lines(path)
    rows: list[list[float]] = []
    line_no: list[int] = []
    start = 1 if header else 0
    for i in range(start, len(lines)):
        s = lines[i].strip()
        if not s or s.startswith(comment):
            continue
        parts = s.split(sep) if sep else s.split()
        if len(parts) != len(names):
            raise DataError.at(path, i + 1, None, f"expected {len(names)} fields ({' '.join(names)}), found {len(parts)}")
        vals = []
        for k, p in enumerate(parts):
            try:
                v = float(p)
            except ValueError:
                raise DataError.at(path, i + 1, names[k], f"not a number: {p.strip()!r}") from None
            if not np.isfinite(v):
                raise DataError.at(path, i + 1, names[k], f"non-finite value {p.strip()!r}")
            vals.append(v)
        rows.append(vals)
        line_no.append(i + 1)
    if not rows:
        raise DataError.at(path, None, None, "no data rows")
    a = np.array(rows)
    if strictly_increasing is not None:
        d = np.diff(a[:, strictly_increasing])
        bad = np.flatnonzero(d <= 0)
        if len(bad):
            j = bad[0] + 1
            what = "duplicate" if d[bad[0]] == 0 else "non-monotonic"
            raise DataError.at(path, line_no[j], names[strictly_increasing],
                               f"{what} timestamp {a[j, strictly_increasing]!r} after {a[j - 1, strictly_increasing]!r}")
    return a


def load_npy(path: Path, *, ndim: int | None = None, cols: int | None = None) -> np.ndarray:
    """Load a NumPy array file (comma2k19 stores them without the .npy extension) and check its shape."""
    path = Path(path)
    try:
        a = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise DataError.at(path, None, None, "file not found") from None
    except ValueError as exc:
        raise DataError.at(path, None, None, f"not a NumPy array file ({exc})") from None
    if ndim is not None and a.ndim != ndim:
        raise DataError.at(path, None, None, f"expected {ndim}-D array, found shape {a.shape}")
    if cols is not None and (a.ndim != 2 or a.shape[1] != cols):
        raise DataError.at(path, None, None, f"expected {cols} columns, found shape {a.shape}")
    return a


def check_times(path: Path, t: np.ndarray, field: str = "t") -> None:
    """Finite and strictly increasing, reported with the 1-based row (as line) of the first offender."""
    bad = np.flatnonzero(~np.isfinite(t))
    if len(bad):
        raise DataError.at(path, int(bad[0]) + 1, field, f"non-finite timestamp {t[bad[0]]!r} (row {bad[0] + 1})")
    d = np.diff(t)
    bad = np.flatnonzero(d <= 0)
    if len(bad):
        j = int(bad[0]) + 1
        what = "duplicate" if d[bad[0]] == 0 else "non-monotonic"
        raise DataError.at(path, j + 1, field, f"{what} timestamp {t[j]!r} after {t[j - 1]!r} (row {j + 1})")
