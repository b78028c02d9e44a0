"""Smoothing back over the stretch before the start (no IO): the offline modes cover the drive from its
first IMU sample.

The estimators start at the first state the data determine (two fixes and the IMU, a standstill, ...).
The IMU samples and GNSS fixes before that moment are not lost in the offline modes (isam2 smoothed,
batch): once the drive is smoothed, a second, small graph runs over them, backwards from the smoothed
first keyframe:

- keyframes on the graph's grid (``graph.keyframe_rate_hz``) from the start back to the first IMU sample,
  plus one at each usable fix (back to the first sample after the last IMU gap longer than
  ``preprocess.imu.redundancy.fallback_after_s``: a gap is not bridged), and IMU alone at most
  ``graph.before_start_unaided_s`` beyond the earliest fix of the stretch (with sparse fixes the start is
  the second fix, and dead reckoning backwards over the whole interval would be worse than no estimate);
- an IMU factor (``gtsam.ImuFactor``) between each pair, with the first keyframe's smoothed bias, held
  fixed (a few seconds do not identify a bias the rest of the drive did not);
- a GNSS factor at each fix (the same lever arm, sigmas, altitude rule and robust kernel as the main graph);
- a prior at the start equal to the smoothed first keyframe and its marginal covariance: the backward
  stretch is conditioned on the drive and does not change it.

The initial values invert the preintegration step by step (``R_i = R_j dR^T``, ``v_i = v_j - g dt - R_i dv``,
``p_i = p_j - v_i dt - g dt^2 / 2 - R_i dp``), so Levenberg-Marquardt starts at the IMU-only answer and the
fixes pull it. The result carries marginal covariances (batch ``Marginals``) when they can be computed.

Wheel speed, VO and the other streams before the start are not used here (IMU and GNSS only).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from fusion.config import Config
from fusion.core.frames import GRAVITY_MPS2
from fusion.estimation.graph.factors import _robust, position_measurement
from fusion.estimation.graph.smoother import Estimate
from fusion.estimation.models import SensorModels

MIN_STRETCH_S = 0.05  # a shorter stretch before the start is not worth a keyframe [s]


@dataclass(frozen=True)
class Before:
    """What arrived before the start: IMU samples (t, accel, gyro) and usable fixes (t, ned, sigma_h, sigma_v)."""

    imu_t: np.ndarray
    imu_a: np.ndarray
    imu_w: np.ndarray
    fix_t: np.ndarray
    fix_ned: np.ndarray
    fix_sigma_h: np.ndarray
    fix_sigma_v: np.ndarray


def _grid(t0: float, t_start: float, rate_hz: float, fix_t: np.ndarray, merge_s: float) -> np.ndarray:
    """Keyframe times from ``t0`` to ``t_start`` (both included): the grid backwards from the start plus the
    fixes, grid points within ``merge_s`` of a fix dropped."""
    step = 1.0 / rate_hz if rate_hz > 0 else max(t_start - t0, MIN_STRETCH_S)
    n = int(np.floor((t_start - t0) / step + 1e-9))
    grid = t_start - step * np.arange(1, n + 1)
    grid = grid[grid > t0 + MIN_STRETCH_S]
    fixes = fix_t[(fix_t > t0) & (fix_t < t_start - 1e-6)]
    if len(fixes):
        grid = grid[np.min(np.abs(grid[:, None] - fixes[None, :]), axis=1) > merge_s]
    return np.unique(np.r_[t0, grid, fixes, t_start])


def _integrate(pim, t: np.ndarray, a: np.ndarray, w: np.ndarray, t0: float, t1: float) -> None:
    """Preintegrate the samples over [t0, t1], each held until the next (zero-order hold, as the smoother)."""
    j = max(int(np.searchsorted(t, t0, side="right")) - 1, 0)
    tp = t0
    while tp < t1 - 1e-12:
        t_next = t[j + 1] if j + 1 < len(t) else np.inf
        te = min(t_next, t1)
        if te > tp:
            pim.integrateMeasurement(a[j], w[j], te - tp)
        tp = te
        if te >= t_next:
            j += 1


def smooth_before(models: SensorModels, cfg: Config, params: gtsam.PreintegrationCombinedParams,
                  anchor: Estimate, anchor_cov: tuple | None, before: Before) -> tuple[list[Estimate], dict, list[str]]:
    """The estimates before ``anchor`` (the smoothed first keyframe), their marginals by key (negative keys:
    -1 is the keyframe just before the start) and notes. Empty when there is nothing before the start or the
    small problem fails (the note says why)."""
    gap_s = cfg.preprocess.imu.redundancy.fallback_after_s
    gaps = np.flatnonzero(np.diff(before.imu_t) > gap_s)
    first = int(gaps[-1]) + 1 if len(gaps) else 0  # only the IMU's last uninterrupted run before the start
    cut = first > 0
    if cut:
        before = Before(before.imu_t[first:], before.imu_a[first:], before.imu_w[first:], before.fix_t,
                        before.fix_ned, before.fix_sigma_h, before.fix_sigma_v)
    if len(before.imu_t) == 0 or anchor.t - float(before.imu_t[0]) < MIN_STRETCH_S:
        return [], {}, ([f"not smoothed back before t={float(before.imu_t[0]) if len(before.imu_t) else anchor.t:.2f}:"
                         f" an IMU gap over {gap_s:g} s (preprocess.imu.redundancy.fallback_after_s)"] if cut else [])
    # IMU alone (no fix) is trusted only graph.before_start_unaided_s beyond the earliest fix of the stretch
    tol = cfg.graph.keyframe_merge_s
    t_imu0 = float(before.imu_t[0])
    in_stretch = before.fix_t[(before.fix_t >= t_imu0 - tol) & (before.fix_t < anchor.t - 1e-6)]
    t_aided = float(in_stretch.min()) if len(in_stretch) else anchor.t
    t_lo = max(t_imu0, t_aided - cfg.graph.before_start_unaided_s)
    unaided_cut = t_lo > t_imu0 + 1e-9
    if unaided_cut:
        keep = before.imu_t >= t_lo - 1e-9
        j = max(int(np.argmax(keep)) - 1, 0)  # (the sample before t_lo holds over it)
        before = Before(before.imu_t[j:], before.imu_a[j:], before.imu_w[j:], before.fix_t, before.fix_ned,
                        before.fix_sigma_h, before.fix_sigma_v)
    if anchor.t - t_lo < MIN_STRETCH_S:
        return [], {}, []
    g = cfg.sensors.gnss
    ts = _grid(t_lo, anchor.t, cfg.graph.keyframe_rate_hz, before.fix_t, cfg.graph.keyframe_merge_s)
    n = len(ts) - 1  # keyframe n is the anchor
    bias = anchor.bias
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    gvec = np.array([0.0, 0.0, GRAVITY_MPS2])
    pose_j, vel_j = anchor.pose, np.asarray(anchor.velocity, float)
    values.insert(X(n), pose_j)
    values.insert(V(n), vel_j)
    values.insert(B(0), bias)
    for i in range(n - 1, -1, -1):  # the IMU factors, and the initial values by inverting each step
        pim = gtsam.PreintegratedImuMeasurements(params, bias)
        _integrate(pim, before.imu_t, before.imu_a, before.imu_w, ts[i], ts[i + 1])
        dt = pim.deltaTij()
        graph.add(gtsam.ImuFactor(X(i), V(i), X(i + 1), V(i + 1), B(0), pim))
        Ri = pose_j.rotation().compose(pim.deltaRij().inverse())
        vi = vel_j - gvec * dt - Ri.matrix() @ pim.deltaVij()
        pi = pose_j.translation() - vi * dt - 0.5 * gvec * dt * dt - Ri.matrix() @ pim.deltaPij()
        pose_j, vel_j = gtsam.Pose3(Ri, pi), vi
        values.insert(X(i), pose_j)
        values.insert(V(i), vel_j)
    if anchor_cov is not None and anchor_cov[0] is not None and anchor_cov[1] is not None:
        cp, cv = anchor_cov[0], anchor_cov[1]
    else:  # no marginal: a tight prior (the stretch is conditioned on the start as estimated)
        cp, cv = np.diag(np.r_[np.full(3, 1e-3), np.full(3, 0.1)] ** 2), np.eye(3) * 0.05**2
    graph.add(gtsam.PriorFactorPose3(X(n), anchor.pose, gtsam.noiseModel.Gaussian.Covariance(cp)))
    graph.add(gtsam.PriorFactorVector(V(n), np.asarray(anchor.velocity, float), gtsam.noiseModel.Gaussian.Covariance(cv)))
    graph.add(gtsam.PriorFactorConstantBias(B(0), bias, gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    used = 0
    for t, z, sh, sv in zip(before.fix_t, before.fix_ned, before.fix_sigma_h, before.fix_sigma_v):
        if not ts[0] - tol <= t < anchor.t - 1e-6:
            continue
        k = int(np.argmin(np.abs(ts - t)))
        down = values.atPose3(X(k)).translation()[2]
        zz, sig = position_measurement(z, (sh, sh), sv, g.use_altitude, down)
        graph.add(gtsam.GPSFactorArm(X(k), zz, models.lever_arm_m,
                                     _robust(g.robust, g.robust_k, gtsam.noiseModel.Diagonal.Sigmas(sig))))
        used += 1
    try:
        lm = gtsam.LevenbergMarquardtParams()
        lm.setMaxIterations(cfg.graph.batch_max_iterations)
        result = gtsam.LevenbergMarquardtOptimizer(graph, values, lm).optimize()
    except RuntimeError as exc:
        return [], {}, [f"smoothing before the start failed ({' '.join(str(exc).split())[:160]}); the trajectory "
                        f"starts at the start, t={anchor.t:.2f}"]
    ests = [Estimate(float(ts[i]), i - n, result.atPose3(X(i)), np.asarray(result.atVector(V(i))), bias)
            for i in range(n)]
    covs: dict = {}
    if cfg.graph.smoothed_covariance:
        try:
            marg = gtsam.Marginals(graph, result)
            covs = {i - n: (marg.marginalCovariance(X(i)), marg.marginalCovariance(V(i)), None) for i in range(n)}
        except RuntimeError:
            covs = {}
    note = (f"smoothed back over the {anchor.t - ts[0]:.1f} s before the start (t={ts[0]:.2f} to {anchor.t:.2f}): "
            f"{n} keyframes, IMU with the first keyframe's bias, {used} GNSS fixes"
            + (f"; not before t={ts[0]:.2f}: an IMU gap over {gap_s:g} s" if cut and not unaided_cut else "")
            + (f"; not before t={ts[0]:.2f}: IMU alone is used at most {cfg.graph.before_start_unaided_s:g} s beyond "
               f"the earliest fix (graph.before_start_unaided_s)" if unaided_cut else ""))
    return ests, covs, [note]
