"""TUM trajectory files: one line ``t x y z qx qy qz qw`` per pose (evo, rpg_trajectory_evaluation, ...).

In this project x, y, z are north, east, down of the body origin and the quaternion rotates body to NED.
The TUM order puts ``qw`` last; inside the package quaternions are ``wxyz``. This module is the one place
where the two orders meet.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fusion.errors import DataError
from fusion.fileio.atomic import write_text_atomic
from fusion.tools.readers.common import read_text_lines


def format_tum(stamp_s: np.ndarray, ned_p_body: np.ndarray, ned_q_body_wxyz: np.ndarray) -> str:
    q = np.asarray(ned_q_body_wxyz, float)
    data = np.column_stack([stamp_s, ned_p_body, q[:, 1:4], q[:, 0]])
    return "".join(
        f"{r[0]:.9f} {r[1]:.6f} {r[2]:.6f} {r[3]:.6f} {r[4]:.9f} {r[5]:.9f} {r[6]:.9f} {r[7]:.9f}\n"
        for r in data.tolist())


def write_tum(path: str | Path, stamp_s, ned_p_body, ned_q_body_wxyz) -> Path:
    return write_text_atomic(path, format_tum(stamp_s, ned_p_body, ned_q_body_wxyz))


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return ``(stamp_s, positions (N,3), quat_wxyz (N,4))``. Lines starting with '#' are comments."""
    path = Path(path)
    lines = read_text_lines(path)
    rows = []
    names = ("t", "x", "y", "z", "qx", "qy", "qz", "qw")
    for i, line in enumerate(lines, start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        if len(parts) != 8:
            raise DataError.at(path, i, None, f"expected 8 values 't x y z qx qy qz qw', found {len(parts)}")
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            bad = next(k for k, p in enumerate(parts) if not _is_float(p))
            raise DataError.at(path, i, names[bad], f"not a number: {parts[bad]!r}") from None
        for k, v in enumerate(vals):
            if not np.isfinite(v):
                raise DataError.at(path, i, names[k], f"non-finite value {parts[k]!r}")
        if rows and vals[0] <= rows[-1][0]:
            what = "duplicate" if vals[0] == rows[-1][0] else "non-monotonic"
            raise DataError.at(path, i, "t", f"{what} timestamp {parts[0]}")
        norm = np.linalg.norm(vals[4:])
        if abs(norm - 1.0) > 1e-3:
            raise DataError.at(path, i, "qw", f"quaternion norm {norm:.6f} is not 1")
        rows.append(vals)
    if not rows:
        raise DataError.at(path, None, None, "no poses")
    a = np.array(rows)
    q = np.column_stack([a[:, 7], a[:, 4:7]])
    return a[:, 0], a[:, 1:4], q / np.linalg.norm(q, axis=1, keepdims=True)


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False
