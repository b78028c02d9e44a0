"""Trajectory error metrics (no IO): association, alignment, ATE, RPE, consistency.

- Association: each estimate time is matched to the reference interpolated at that time (linear position,
  slerp attitude); estimates farther than ``max_gap_s`` from a reference sample on either side are dropped.
- Alignment: ``none``, ``se3``, ``posyaw`` (translation + yaw, 4-DOF) or ``sim3``, by Umeyama
  (:mod:`fusion.core.alignment`) on the associated positions.
- ATE: statistics of ``|p_ref - align(p_est)|``; also horizontal and vertical parts and the attitude error.
- RPE: over consecutive segments ``delta`` long (distance travelled or time; evo's default pairing), the
  translation error of the relative motion (evo's definition, ``|trans((Q_i^-1 Q_j)^-1 (P_i^-1 P_j))|``)
  and its rotation angle. KITTI drift uses every start instead (the devkit's pairing).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusion.choices import Align
from fusion.core.alignment import Similarity, umeyama
from fusion.core.frames import quat_wxyz_to_rot, rotation_angle, slerp_wxyz


@dataclass(frozen=True)
class Associated:
    t: np.ndarray
    est_p: np.ndarray
    est_R: np.ndarray
    ref_p: np.ndarray
    ref_R: np.ndarray
    index: np.ndarray  # rows of the estimate kept


def associate(t_est, p_est, q_est, t_ref, p_ref, q_ref, max_gap_s: float = 0.1) -> Associated:
    """Reference interpolated at the estimate times inside the reference span and within ``max_gap_s``."""
    t_est, t_ref = np.asarray(t_est, float), np.asarray(t_ref, float)
    j = np.searchsorted(t_ref, t_est)
    inside = (j > 0) & (j < len(t_ref)) | (np.isin(t_est, t_ref))
    jj = np.clip(j, 1, len(t_ref) - 1)
    gap = np.maximum(np.abs(t_est - t_ref[jj - 1]), np.abs(t_ref[jj] - t_est))
    exact = np.abs(t_ref[np.clip(j, 0, len(t_ref) - 1)] - t_est) < 1e-9
    keep = np.flatnonzero((inside & (gap <= max_gap_s)) | exact)
    te = t_est[keep]
    rp = np.column_stack([np.interp(te, t_ref, p_ref[:, k]) for k in range(3)])
    rq = slerp_wxyz(te, t_ref, np.asarray(q_ref, float))
    return Associated(te, np.asarray(p_est, float)[keep], quat_wxyz_to_rot(np.asarray(q_est, float)[keep]),
                      rp, quat_wxyz_to_rot(rq), keep)


def degenerate_for_3d(p: np.ndarray, ratio: float = 0.05) -> bool:
    """True when the points are nearly on a line: a full 3-D rotation about that line is then undetermined
    (a straight drive), and SE(3)/Sim(3) alignment would pick an arbitrary roll of the whole trajectory."""
    s = np.linalg.svd(p - p.mean(0), compute_uv=False)
    return bool(s[0] == 0 or s[1] / s[0] < ratio)


def alignment(a: Associated, mode: Align | str, level: bool = True) -> Similarity:
    """The alignment of the estimate onto the reference. ``level``: the estimate's world frame is level (NED,
    like every fused estimate), so on a straight path, where the roll about the path is undetermined, only
    the yaw is fitted. With ``level=False`` (a frame of its own, e.g. a VO trajectory in its first camera's
    frame, tilted by the camera's mounting and calibration) the full rotation is always fitted, as evo does."""
    mode = Align(mode)
    if mode == Align.NONE or len(a.t) < 3:
        return Similarity(np.eye(3), np.zeros(3), 1.0)
    yaw_only = mode == Align.POSYAW or (level and degenerate_for_3d(a.ref_p))
    return umeyama(a.est_p, a.ref_p, with_scale=mode == Align.SIM3, yaw_only=yaw_only)


def _stats(e: np.ndarray) -> dict[str, float]:
    if not len(e):
        return {k: float("nan") for k in ("rmse", "mean", "median", "max", "std")}
    return {"rmse": float(np.sqrt(np.mean(e**2))), "mean": float(np.mean(e)), "median": float(np.median(e)),
            "max": float(np.max(e)), "std": float(np.std(e))}


def ate(a: Associated, S: Similarity) -> dict:
    p = S.apply(a.est_p)
    d = a.ref_p - p
    R = S.R @ a.est_R
    ang = np.degrees(rotation_angle(np.einsum("nji,njk->nik", a.ref_R, R)))
    return {**_stats(np.linalg.norm(d, axis=1)), "horizontal": _stats(np.linalg.norm(d[:, :2], axis=1)),
            "vertical": _stats(np.abs(d[:, 2])), "rotation_deg": _stats(ang), "n": int(len(d))}


def ate_windows(a: Associated, S: Similarity, window_s: float, t0: float | None = None) -> list[dict]:
    """The ATE of :func:`ate` per window of ``window_s`` seconds from ``t0`` (default: the first associated
    time), under the one alignment of the whole trajectory: where along the drive the error is. Each window:
    ``t0_s``, ``t1_s`` (the trajectory's times), ``n``, and the 3-D, horizontal and vertical RMSE [m]."""
    if not (window_s > 0) or not len(a.t):
        return []
    d = a.ref_p - S.apply(a.est_p)
    start = float(a.t[0]) if t0 is None else float(t0)
    k = np.floor((a.t - start) / window_s).astype(int)

    def rms(x: np.ndarray) -> float:
        return float(np.sqrt(np.mean(x**2)))

    out = []
    for w in np.unique(k[k >= 0]):
        e = d[k == w]
        out.append({"t0_s": start + w * window_s, "t1_s": start + (w + 1) * window_s, "n": int(len(e)),
                    "rmse": rms(np.linalg.norm(e, axis=1)), "horizontal": rms(np.linalg.norm(e[:, :2], axis=1)),
                    "vertical": rms(e[:, 2])})
    return out


def rotation_from_start(a: Associated) -> dict:
    """Orientation error relative to the first pose (``(R_ref0^T R_refk)^T R_est0^T R_estk``) [deg]: free of any
    alignment, so meaningful also where the alignment's rotation is loosely determined (a straight path)."""
    rel_ref = np.einsum("ji,njk->nik", a.ref_R[0], a.ref_R)
    rel_est = np.einsum("ji,njk->nik", a.est_R[0], a.est_R)
    return _stats(np.degrees(rotation_angle(np.einsum("nji,njk->nik", rel_ref, rel_est))))


def _poses(p: np.ndarray, R: np.ndarray) -> np.ndarray:
    T = np.tile(np.eye(4), (len(p), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = p
    return T


def _steps(a: Associated, unit: str) -> np.ndarray:
    """Progress between consecutive samples: metres travelled on the reference, or seconds."""
    if unit == "m":
        d = np.linalg.norm(np.diff(a.ref_p, axis=0), axis=1)
    elif unit == "s":
        d = np.diff(a.t)
    else:
        raise ValueError(f"unit must be 's' or 'm', not {unit}")
    return np.concatenate([[0.0], d])


def rpe_pairs(a: Associated, delta: float, unit: str) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j) from every start i: j the first sample at least ``delta`` after i, in seconds or
    metres travelled (the KITTI devkit's pairing, used by :func:`kitti_drift`)."""
    key = np.cumsum(_steps(a, unit))
    j = np.searchsorted(key, key + delta - 1e-12)
    i = np.flatnonzero(j < len(key))
    return i, j[i]


def consecutive_pairs(a: Associated, delta: float, unit: str) -> tuple[np.ndarray, np.ndarray]:
    """evo's default pairs: walk the reference, start a new segment each time ``delta`` (path length in
    metres, or time in seconds) has accumulated since the last one; pairs are consecutive segment ends."""
    step = _steps(a, unit)
    ids, acc = [0], 0.0
    for k in range(1, len(step)):
        acc += step[k]
        if acc >= delta:
            ids.append(k)
            acc = 0.0
    ids = np.asarray(ids)
    return ids[:-1], ids[1:]


def _relative_errors(a: Associated, S: Similarity, pairs: list[tuple[np.ndarray, np.ndarray]]):
    """For each (i, j) index set: translation [m] and rotation [deg] of ``(Q_i^-1 Q_j)^-1 (P_i^-1 P_j)``."""
    E = _poses(S.apply(a.est_p), S.R @ a.est_R)
    Q = _poses(a.ref_p, a.ref_R)
    out = []
    for i, j in pairs:
        err = np.linalg.inv(np.linalg.inv(Q[i]) @ Q[j]) @ (np.linalg.inv(E[i]) @ E[j])
        out.append((np.linalg.norm(err[:, :3, 3], axis=1), np.degrees(rotation_angle(err[:, :3, :3]))))
    return out


def rpe(a: Associated, S: Similarity, delta: float, unit: str = "m") -> dict:
    """Relative pose error over consecutive segments of ``delta`` (evo's default pairing)."""
    i, j = consecutive_pairs(a, delta, unit)
    if not len(i):
        return {"delta": delta, "unit": unit, "translation": _stats(np.zeros(0)), "rotation_deg": _stats(np.zeros(0)),
                "n": 0}
    (trans, rot), = _relative_errors(a, S, [(i, j)])
    return {"delta": delta, "unit": unit, "translation": _stats(trans), "rotation_deg": _stats(rot), "n": int(len(i))}


def kitti_drift(a: Associated, S: Similarity, lengths=(100, 200, 300, 400, 500, 600, 700, 800)) -> dict:
    """KITTI odometry style: mean translation error in % of the segment length and rotation in deg/100 m."""
    pairs = [(float(L), rpe_pairs(a, float(L), "m")) for L in lengths]
    pairs = [(L, p) for L, p in pairs if len(p[0])]
    if not pairs:
        return {"t_rel_percent": float("nan"), "r_rel_deg_per_100m": float("nan")}
    errs = _relative_errors(a, S, [p for _, p in pairs])
    t_rel = np.concatenate([t / L * 100 for (L, _), (t, _) in zip(pairs, errs)])
    r_rel = np.concatenate([r / L * 100 for (L, _), (_, r) in zip(pairs, errs)])
    return {"t_rel_percent": float(np.mean(t_rel)), "r_rel_deg_per_100m": float(np.mean(r_rel))}


def evaluate(t_est, p_est, q_est, t_ref, p_ref, q_ref, *, align: Align | str = Align.SE3, max_gap_s: float | None = None,
             rpe_delta_m: float = 100.0, rpe_delta_s: float = 1.0, level: bool = True,
             window_s: float = 60.0) -> dict:
    """The metrics dictionary written to ``metrics.json`` (metres, degrees). ``max_gap_s`` defaults to 1.5
    reference intervals (at least 0.1 s), so a sparse reference is interpolated between neighbours only.
    ``level``: see :func:`alignment` (False for an estimate whose world frame is not level, e.g. VO).
    ``ate_windows``: the ATE per ``window_s`` seconds under the same alignment (:func:`ate_windows`)."""
    if max_gap_s is None:
        max_gap_s = max(0.1, 1.5 * float(np.median(np.diff(t_ref)))) if len(t_ref) > 1 else 0.1
    a = associate(t_est, p_est, q_est, t_ref, p_ref, q_ref, max_gap_s)
    if len(a.t) < 3:
        raise ValueError(f"only {len(a.t)} estimate times overlap the reference (max gap {max_gap_s} s)")
    S = alignment(a, align, level)
    used = Align(align)
    if level and used in (Align.SE3, Align.SIM3) and degenerate_for_3d(a.ref_p):
        used = Align.POSYAW if used == Align.SE3 else "sim3-yaw"  # a straight drive: rotation about it is free
    return {"align": str(used), "align_requested": str(Align(align)), "ate": ate(a, S),
            "ate_windows": ate_windows(a, S, window_s), "rpe": rpe(a, S, rpe_delta_m, "m"),
            "rpe_time": rpe(a, S, rpe_delta_s, "s"), "rotation_from_start_deg": rotation_from_start(a),
            **kitti_drift(a, S),
            "alignment": {"R": S.R.tolist(), "t": S.t.tolist(), "scale": S.scale},
            "duration_s": float(a.t[-1] - a.t[0])}


def nees(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """``e^T P^-1 e`` per sample: err (N, k), cov (N, k, k)."""
    return np.einsum("ni,ni->n", err, np.linalg.solve(cov, err[..., None])[..., 0])


def nees_interval(n: int, dof: int, probability: float = 0.95) -> tuple[float, float]:
    """Two-sided ``probability`` interval of the mean of ``n`` independent chi-square(``dof``) NEES values:
    ``chi2.ppf((1 -+ p) / 2, n dof) / n`` (Bar-Shalom, Li, Kirubarajan 2001, sec. 5.4.2)."""
    from scipy.stats import chi2

    lo, hi = chi2.ppf([(1 - probability) / 2, (1 + probability) / 2], n * dof)
    return float(lo / n), float(hi / n)


def consistency(err: np.ndarray, cov: np.ndarray, probability: float = 0.95) -> dict:
    """Per-sample NEES of ``err`` (N, k) under ``cov`` (N, k, k): mean, the interval of the mean, and the share
    of samples above the single-sample ``probability`` quantile (ideally ``1 - probability``).

    Samples of a smoother or a filter are correlated in time, so the interval of the mean is optimistic as a
    test; the share above the per-sample bound is the more robust reading."""
    from scipy.stats import chi2

    e = nees(err, cov)
    k = err.shape[1]
    lo, hi = nees_interval(len(e), k, probability)
    bound = float(chi2.ppf(probability, k))
    return {"dof": k, "n": int(len(e)), "mean": float(np.mean(e)), "interval_of_mean": [lo, hi],
            "sample_bound": bound, "share_above_bound": float(np.mean(e > bound)),
            "expected_share_above": 1 - probability}


def outage_drift(t_est: np.ndarray, p_est: np.ndarray, t_ref: np.ndarray, p_ref: np.ndarray,
                 intervals: list[tuple[float, float]]) -> list[dict]:
    """Horizontal error inside each labelled interval (GNSS outage), unaligned: error at the end, maximum, and
    as % of the distance driven inside it."""
    out = []
    for t0, t1 in intervals:
        m = (t_est >= t0) & (t_est <= t1)
        if m.sum() < 2:
            continue
        ref = np.column_stack([np.interp(t_est[m], t_ref, p_ref[:, k]) for k in range(2)])
        e = np.linalg.norm(p_est[m, :2] - ref, axis=1)
        driven = float(np.linalg.norm(np.diff(ref, axis=0), axis=1).sum())
        out.append({"t0_s": float(t0), "t1_s": float(t1), "distance_m": driven, "end_m": float(e[-1]),
                    "max_m": float(e.max()), "end_percent": float(100 * e[-1] / driven) if driven > 0 else float("nan")})
    return out
