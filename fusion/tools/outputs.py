"""Writers of estimator results: TUM, CSV (document state + standard deviations), updates, health, metrics.

Every file is written atomically (temporary file, then rename); a run's whole folder is built in a
temporary sibling and swapped in with one rename (:func:`write_run`), so an interrupted write leaves either
the old folder or the new one, never a mix.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from fusion.estimation.result import DOC_STATE, RunResult, Trajectory
from fusion.fileio.atomic import atomic_directory, write_text_atomic
from fusion.tools.table import format_table
from fusion.tools.tum import format_tum


def trajectory_table(tr: Trajectory) -> str:
    x = tr.doc_state
    cols: dict[str, np.ndarray] = {"t": tr.t}
    for i, n in enumerate(DOC_STATE):
        cols[n] = x[:, i]
    if tr.doc_cov is not None and len(tr.doc_cov):
        sd = np.sqrt(np.maximum(np.diagonal(tr.doc_cov, axis1=1, axis2=2), 0.0))
        for i, n in enumerate(DOC_STATE):
            cols[f"sd_{n}"] = sd[:, i]
    for i, n in enumerate(("north_m", "east_m", "down_m")):
        cols[n] = tr.p_ned[:, i]
    for i, n in enumerate("wxyz"):
        cols[f"q{n}"] = tr.q_wxyz[:, i]
    for i, n in enumerate("ned"):
        cols[f"v{n}_mps"] = tr.v_ned[:, i]
    return format_table(cols, list(cols), {"t": ".9f", **{f"q{c}": ".9f" for c in "wxyz"}})


def updates_table(result: RunResult) -> str:
    ups = result.updates
    width = max((len(u.innovation) for u in ups), default=0)
    cols = {"t": np.array([u.t for u in ups]), "sensor": np.array([u.sensor for u in ups], dtype=object),
            "accepted": np.array([1.0 if u.accepted else 0.0 for u in ups]),
            "reason": np.array([u.reason for u in ups], dtype=object),
            "nis": np.array([u.nis for u in ups]), "dof": np.array([float(u.dof) for u in ups])}
    for k in range(width):
        cols[f"innovation_{k}"] = np.array([u.innovation[k] if k < len(u.innovation) else np.nan for u in ups])
    return format_table(cols, list(cols), {"t": ".9f", "sensor": "s", "reason": "s", "accepted": ".0f", "dof": ".0f"})


def health_table(result: RunResult) -> str:
    """``health.csv``: one row per change of state (and at least every ``health.row_interval_s``); each row
    holds until the next one."""
    rows = result.health
    cols = {"t": np.array([h.t for h in rows]), "state": np.array([h.state.value for h in rows], dtype=object),
            "since_gnss_s": np.array([h.since_gnss_s for h in rows]),
            "sigma_h_m": np.array([h.sigma_h_m for h in rows]),
            "reasons": np.array(["; ".join(h.reasons) for h in rows], dtype=object),
            # the sensors EXCLUDED at the row (names), every sensor not OK with its state and why, the exclusions
            # and re-admissions since the previous row, the observability warnings
            "sensor": np.array(["+".join(s.name for s in h.sensors if s.state == "EXCLUDED") for h in rows], dtype=object),
            "sensors": np.array(["; ".join(f"{s.name} {s.state.value}: {s.reason}" for s in h.sensors) for h in rows],
                                dtype=object),
            "events": np.array(["; ".join(h.events) for h in rows], dtype=object),
            "warnings": np.array(["; ".join(h.warnings) for h in rows], dtype=object)}
    return format_table(cols, list(cols), {"t": ".9f", "state": "s", "reasons": "s", "since_gnss_s": ".4g",
                                           "sigma_h_m": ".4g", "sensor": "s", "sensors": "s", "events": "s",
                                           "warnings": "s"})


def health_share(result: RunResult) -> dict[str, float]:
    """Share of the covered time in each health state (each row holds until the next)."""
    rows = result.health
    if not rows:
        return {}
    t = np.array([h.t for h in rows] + [rows[-1].t])
    end = result.init_t + result.timing.get("data_s", 0.0)
    if np.isfinite(end) and end > t[-1]:
        t[-1] = end
    dur = np.diff(t)
    total = float(dur.sum())
    out: dict[str, float] = {}
    for h, d in zip(rows, dur):
        out[h.state.value] = out.get(h.state.value, 0.0) + float(d)
    return {k: v / total for k, v in out.items()} if total > 0 else {}


def unaided_s(result: RunResult) -> float:
    """Seconds the run spent in DEAD_RECKONING (no absolute position: no GNSS, or GNSS lost)."""
    share = health_share(result).get("DEAD_RECKONING", 0.0)
    rows = result.health
    if not rows:
        return 0.0
    end = max(result.init_t + result.timing.get("data_s", 0.0), rows[-1].t)
    return float(share * (end - rows[0].t))


def run_summary(result: RunResult) -> dict:
    """``run.json``: initialisation, timing, notes, health share, the unaided time, the run's inputs and
    modelling."""
    return {"estimator": result.estimator, "init": result.init_how, "init_t": result.init_t,
            "timing": result.timing, "notes": result.notes, "health_share": health_share(result),
            "unaided_s": unaided_s(result), **result.info}


def write_run(result: RunResult, out: Path, *, force: bool = False) -> list[Path]:
    """Everything ``fusion run`` writes, built in a temporary sibling of ``out`` and swapped in at once:
    ``trajectory.tum/.csv`` (smoothed, or the EKF's), ``filtered.tum/.csv`` (graph modes), ``updates.csv``,
    ``health.csv``, ``config.yaml``, ``run.json`` and ``metrics.json`` (with ground truth). An existing
    non-empty ``out`` is replaced only with ``force``."""
    from fusion.config import dump_config

    names = []
    with atomic_directory(out, overwrite=force) as tmp:
        for key, tr in result.trajectories.items():
            stem = "filtered" if key == "filtered" else "trajectory"
            names += [p.name for p in write_trajectory(tmp, stem, tr)]
        names.append(write_text_atomic(tmp / "updates.csv", updates_table(result)).name)
        names.append(write_text_atomic(tmp / "health.csv", health_table(result)).name)
        if result.config is not None:
            names.append(write_text_atomic(tmp / "config.yaml", dump_config(result.config)).name)
        if result.metrics is not None:
            names.append(write_json(tmp / "metrics.json", result.metrics).name)
        names.append(write_json(tmp / "run.json", run_summary(result)).name)
    return [out / n for n in names]


def write_trajectory(out: Path, stem: str, tr: Trajectory) -> list[Path]:
    return [write_text_atomic(out / f"{stem}.tum", format_tum(tr.t, tr.p_ned, tr.q_wxyz)),
            write_text_atomic(out / f"{stem}.csv", trajectory_table(tr))]


def write_json(path: Path, data) -> Path:
    return write_text_atomic(path, json.dumps(data, indent=2, allow_nan=True) + "\n")


def evaluate_result(result: RunResult, gt, align: str = "se3") -> dict:
    """Metrics of each trajectory of a run against ground truth, keyed ``estimator`` / ``estimator-filtered``."""
    from fusion.core.metrics import evaluate

    from fusion.errors import EstimatorError

    out = {}
    for name, tr in result.named_trajectories().items():
        try:
            out[name] = evaluate(tr.t, tr.p_ned, tr.q_wxyz, gt.stamp_s, gt.ned_p_body, gt.ned_q_body, align=align)
        except ValueError as exc:
            raise EstimatorError(f"{name}: cannot evaluate against the ground truth: {exc}") from None
    return out
