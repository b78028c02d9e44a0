"""Writers of estimator results: TUM, CSV (document state + standard deviations), updates, metrics.

Every file is written atomically (temporary file, then rename).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from fusion.estimation.result import DOC_STATE, RunResult, Trajectory
from fusion.fileio.atomic import write_text_atomic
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
