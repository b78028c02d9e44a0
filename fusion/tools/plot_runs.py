"""``fusion plot``: the trajectories of runs, their errors against a reference and their speeds, on screen or
to a PNG (in the manner of ``evo_traj``).

Each argument is a ``fusion run`` folder (``trajectory.tum``, and ``filtered.tum`` for the graph modes), a
``fusion compare`` folder (every ``<trajectory>.tum`` in it) or a TUM file. Speeds come from the
``trajectory.csv`` velocities when there are any, else from the positions' time differences. The errors are
horizontal, after the ``--align`` alignment of each trajectory onto the reference (``fusion evaluate``'s).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fusion.errors import DataError

_SKIP = {"ground_truth", "ground_truth_cam0", "vo_trajectory", "vo_body"}


@dataclass
class Curve:
    label: str
    t: np.ndarray
    p: np.ndarray  # (N, 3) north, east, down [m]
    q: np.ndarray  # (N, 4) wxyz
    speed: np.ndarray  # (N,) horizontal speed [m/s]
    filtered: bool = False


def _speed(t: np.ndarray, p: np.ndarray, csv: Path | None) -> np.ndarray:
    if csv is not None and csv.is_file():
        head = csv.read_text(encoding="utf-8").split("\n", 1)[0].split(",")
        if "vn_mps" in head and "ve_mps" in head:
            data = np.loadtxt(csv, delimiter=",", skiprows=1, usecols=(head.index("vn_mps"), head.index("ve_mps")),
                              ndmin=2)
            if len(data) == len(t):
                return np.hypot(data[:, 0], data[:, 1])
    if len(t) < 2:
        return np.full(len(t), np.nan)
    v = np.gradient(p[:, :2], t, axis=0)
    return np.hypot(v[:, 0], v[:, 1])


def _curve(tum: Path, label: str) -> Curve:
    from fusion.tools.tum import read_tum

    t, p, q = read_tum(tum)
    if len(t) == 0:
        raise DataError.at(tum, None, None, "no pose in this file")
    return Curve(label, t, p, q, _speed(t, p, tum.with_suffix(".csv")), label.endswith("-filtered"))


def collect(paths: list[Path]) -> list[Curve]:
    """The trajectories of each run folder, comparison folder or TUM file, labelled by where they came from."""
    curves = []
    for path in paths:
        if path.is_file():
            curves.append(_curve(path, path.stem))
            continue
        if not path.is_dir():
            raise DataError.at(path, None, None, "not found (expected a run folder, a compare folder or a .tum file)")
        if (path / "trajectory.tum").is_file():  # a `fusion run` folder
            name = path.name
            try:
                est = json.loads((path / "run.json").read_text()).get("estimator", "")
                name = f"{path.name} ({est})" if est and est not in path.name else path.name
            except (OSError, ValueError):
                pass
            curves.append(_curve(path / "trajectory.tum", name))
            if (path / "filtered.tum").is_file():
                curves.append(_curve(path / "filtered.tum", f"{name}-filtered"))
            continue
        tums = sorted(p for p in path.glob("*.tum") if p.stem not in _SKIP)
        if not tums:
            raise DataError.at(path, None, None, "no trajectory here (trajectory.tum, or <name>.tum of fusion compare)")
        curves += [_curve(p, p.stem) for p in tums]
    return curves


def errors(curves: list[Curve], ref: tuple[np.ndarray, np.ndarray, np.ndarray], align: str) -> dict[str, tuple]:
    """Per curve: times and horizontal errors [m] after aligning it onto the reference (``align``)."""
    from fusion.core.metrics import evaluate

    tr, pr, qr = ref
    out = {}
    for c in curves:
        try:
            m = evaluate(c.t, c.p, c.q, tr, pr, qr, align=align)
        except ValueError:
            continue  # (no overlap with the reference: no error curve)
        a = m["alignment"]
        R, tt, s = np.asarray(a["R"]), np.asarray(a["t"]), float(a["scale"])
        inside = (c.t >= tr[0]) & (c.t <= tr[-1])
        p = s * c.p[inside] @ R.T + tt
        rp = np.column_stack([np.interp(c.t[inside], tr, pr[:, k]) for k in range(2)])
        out[c.label] = (c.t[inside], np.linalg.norm(p[:, :2] - rp, axis=1), m["align"], m["ate"]["horizontal"]["rmse"])
    return out


def plot(curves: list[Curve], ref: tuple | None = None, align: str = "se3", ref_label: str = "reference"):
    """One figure: the NED plane (equal scales), the horizontal error against time (with a reference) and the
    horizontal speed; one colour per run, filtered dashed. Times are seconds from the earliest start."""
    import matplotlib.pyplot as plt

    t0 = min([c.t[0] for c in curves] + ([ref[0][0]] if ref is not None else []))
    errs = errors(curves, ref, align) if ref is not None else {}
    fig = plt.figure(figsize=(14, 8), layout="constrained")
    grid = fig.add_gridspec(2 if errs else 1, 2, width_ratios=[1.1, 1.0])
    ax_map = fig.add_subplot(grid[:, 0])
    ax_speed = fig.add_subplot(grid[1 if errs else 0, 1])
    ax_err = fig.add_subplot(grid[0, 1], sharex=ax_speed) if errs else None
    colour, k = {}, 0
    for c in curves:
        base = c.label.removesuffix("-filtered")
        if base not in colour:
            colour[base], k = f"C{k % 10}", k + 1
    if ref is not None:
        ax_map.plot(ref[1][:, 1], ref[1][:, 0], "k-", lw=2.5, alpha=0.35, label=ref_label)
        ax_speed.plot(ref[0] - t0, _speed(ref[0], ref[1], None), "k-", lw=1.5, alpha=0.35, label=ref_label)
    for c in curves:
        st = {"color": colour[c.label.removesuffix("-filtered")], "ls": "--" if c.filtered else "-",
              "lw": 0.9 if c.filtered else 1.2}
        ax_map.plot(c.p[:, 1], c.p[:, 0], label=c.label, **st)
        ax_speed.plot(c.t - t0, c.speed, **st)
        if c.label in errs:
            te, e, used, rmse = errs[c.label]
            ax_err.plot(te - t0, np.maximum(e, 1e-3), label=f"{c.label}: {rmse:.3g} m rmse ({used})", **st)
    ax_map.set(xlabel="east [m]", ylabel="north [m]", title="trajectories (NED plane, unaligned)")
    ax_map.set_aspect("equal", adjustable="datalim")
    ax_map.ticklabel_format(useOffset=False, style="plain")
    ax_map.legend(fontsize=7, loc="upper left", bbox_to_anchor=(0.0, -0.08), ncol=2)
    ax_speed.set(xlabel="time [s]", ylabel="horizontal speed [m/s]", title="speed")
    if ax_err is not None:
        ax_err.set(ylabel="horizontal error [m]", yscale="log", title=f"error against {ref_label} (aligned)")
        ax_err.grid(True, alpha=0.3)
        ax_err.legend(fontsize=7)
    return fig
