"""The factor-graph smoother (GTSAM): IMU preintegration, GNSS, VO, wheel speed, non-holonomic (no IO).

One streaming core, :class:`GraphSmoother`, serves the four modes:

- ``isam2``: incremental smoothing (iSAM2), unbounded graph; after each keyframe the newest state is the
  causal **filtered** estimate; at the end every keyframe has its **smoothed** estimate.
- ``fixed-lag``: the same factors in GTSAM's ``IncrementalFixedLagSmoother`` (bounded window ``lag_s``); a
  keyframe's smoothed estimate is the one it had when it left the window.
- ``batch``: Levenberg-Marquardt on the whole graph, started from the iSAM2 estimate.
- ``online``: fixed-lag fed through a reorder buffer by a (real-time or faster) replay; reports the latency
  of each estimate (:mod:`fusion.estimation.online`).

States per keyframe ``k``: ``X(k)`` Pose3 (body to NED), ``V(k)`` velocity in NED, ``B(k)`` IMU bias.
Keyframes lie on a fixed grid (``keyframe_rate_hz``) and at each GNSS / VO time, so those measurements attach
exactly; a measurement older than the newest keyframe (late) attaches to the keyframe before it through the
IMU preintegrated from that keyframe to the measurement time.

Factors: ``CombinedImuFactor`` (NED, ``MakeSharedD``); GNSS as ``GPSFactorArm`` with the lever arm and a
down sigma of 1 km unless altitude is used (the document's north/east-only measurement); VO scale-free
(relative rotation as a ``BetweenFactorPose3`` with a free translation, plus the translation direction,
:func:`vo_factors`); absolute VO positions as ``GPSFactor``;
wheel speed and the non-holonomic constraint on the body velocity ``R^T v``; priors on the first state.
GNSS and VO carry a robust kernel (Huber or Cauchy). Numerical failures of GTSAM (indeterminant systems)
are caught: the smoother re-anchors on the last good estimate with marginal priors and goes on.
"""

from __future__ import annotations

import time
from bisect import bisect_right
from collections.abc import Callable
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

def S(k: int) -> int:
    """The wheel-speed scale at keyframe k (a random walk from keyframe to keyframe)."""
    return gtsam.symbol("s", k)

from fusion.config import Config
from fusion.core.frames import GRAVITY_MPS2, rot_to_euler_zyx, rot_to_quat_wxyz
from fusion.errors import EstimatorError
from fusion.estimation.init import InitialState, initial_state
from fusion.estimation.inputs import BodyVo, Inputs, VoDisplacement
from fusion.estimation.models import SensorModels
from fusion.estimation.result import RunResult, Trajectory

DOWN_SIGMA_UNUSED_M = 1000.0  # "no altitude information" on the down axis of a 3-D position factor


def position_measurement(z: np.ndarray, sigma_ne, sigma_down: float, use_altitude: bool,
                         down_guess: float) -> tuple[np.ndarray, np.ndarray]:
    """A north/east position as a 3-D factor measurement: the measured down and its sigma when altitude is
    used (and finite), else the current down estimate with DOWN_SIGMA_UNUSED_M (no information)."""
    zz = np.array(z, float)
    if use_altitude and np.isfinite(zz[2]):
        sd = sigma_down
    else:
        zz[2], sd = down_guess, DOWN_SIGMA_UNUSED_M
    return zz, np.array([sigma_ne[0], sigma_ne[1], sd])


def _estimate_in(values: gtsam.Values, k: int, t: float) -> "Estimate":
    return Estimate(t, k, values.atPose3(X(k)), np.asarray(values.atVector(V(k))), values.atConstantBias(B(k)))


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _robust(kind: str, k: float, base):
    if kind == "huber":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(k), base)
    if kind == "cauchy":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(k), base)
    return base


def imu_params(models: SensorModels, integration_sigma: float) -> gtsam.PreintegrationCombinedParams:
    """NED preintegration parameters. ``integration_sigma`` decorrelates the preintegrated position from the
    velocity: below ~3e-3 iSAM2's Cholesky declares even a two-keyframe IMU graph indeterminate (measured on
    the simulator; ``graph.integration_sigma``)."""
    n = models.imu
    p = gtsam.PreintegrationCombinedParams.MakeSharedD(GRAVITY_MPS2)
    I3 = np.eye(3)
    p.setAccelerometerCovariance(I3 * n.accel_noise_density**2)
    p.setGyroscopeCovariance(I3 * n.gyro_noise_density**2)
    p.setIntegrationCovariance(I3 * integration_sigma**2)
    p.setBiasAccCovariance(I3 * n.accel_random_walk**2)
    p.setBiasOmegaCovariance(I3 * n.gyro_random_walk**2)
    return p


# ----------------------------------------------------------------------------------- custom factors
def body_velocity_factor(kx: int, kv: int, pose: gtsam.Pose3, vel: np.ndarray, speed: float | None,
                         sig_speed: float, sig_lat: float, sig_vert: float, ks: int | None = None,
                         scale: float = 1.0) -> gtsam.LinearContainerFactor:
    """``R^T v = [s * speed, 0, 0]`` (wheel speed + non-holonomic), or rows y, z only without a speed. With
    ``ks`` the speed scale ``s`` is a variable (a 1-vector, linearised at ``scale``), else ``s = 1``.

    Linearised once, at the keyframe's predicted state (``LinearContainerFactor``, evaluated in C++): a
    Python ``CustomFactor`` here is re-evaluated by iSAM2 at every update and makes each update O(n).
    The linearisation error is second order in the attitude error of the prediction.
    """
    rows = [0, 1, 2] if speed is not None else [1, 2]
    sig = np.array([sig_speed, sig_lat, sig_vert])[rows]
    use_scale = ks is not None and speed is not None
    s0 = scale if use_scale else 1.0
    target = np.array([s0 * speed if speed is not None else 0.0, 0.0, 0.0])[rows]
    R = pose.rotation().matrix()
    vb = R.T @ np.asarray(vel, float)
    Hp = np.zeros((3, 6))
    Hp[:, :3] = _skew(vb)  # right perturbation: d(R Exp(w))^T v / dw = [R^T v]x
    r0 = vb[rows] - target
    noise = gtsam.noiseModel.Diagonal.Sigmas(sig)
    point = gtsam.Values()
    point.insert(kx, pose)
    point.insert(kv, np.asarray(vel, float))
    if use_scale:
        Hs = np.array([[-speed], [0.0], [0.0]])[rows]
        lin = gtsam.JacobianFactor(kx, Hp[rows], kv, R.T[rows], ks, Hs, -r0, noise)
        point.insert(ks, np.array([s0]))
    else:
        lin = gtsam.JacobianFactor(kx, Hp[rows], kv, R.T[rows], -r0, noise)
    return gtsam.LinearContainerFactor(lin, point)


def displacement_factor(ki: int, kj: int, d_ne: np.ndarray, model) -> gtsam.CustomFactor:
    """North/east displacement ``p_j - p_i`` (world frame) between two keyframe positions, with analytic
    Jacobians (Pose3 perturbs its translation in body axes: ``d t / d v = R``). A Python factor, so iSAM2
    re-evaluates it whenever it relinearises one of its poses; metric odometry comes at ~1 Hz, so that is cheap."""
    d_ne = np.asarray(d_ne, float)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        pi, pj = values.atPose3(this.keys()[0]), values.atPose3(this.keys()[1])
        if jacobians is not None:
            Hi, Hj = np.zeros((2, 6)), np.zeros((2, 6))
            Hi[:, 3:] = -pi.rotation().matrix()[:2]
            Hj[:, 3:] = pj.rotation().matrix()[:2]
            jacobians[0], jacobians[1] = Hi, Hj
        return (pj.translation() - pi.translation())[:2] - d_ne

    return gtsam.CustomFactor(model, [ki, kj], error)


def _numeric_jacobians(fn, values: gtsam.Values, keys, eps: float = 1e-6):
    """Central differences of ``fn(values)`` over each key (Pose3 by retract, vectors by addition)."""
    out = []
    for key in keys:
        try:
            base = values.atPose3(key)
            dim, is_pose = 6, True
        except RuntimeError:
            base = values.atVector(key)
            dim, is_pose = len(base), False
        cols = []
        for i in range(dim):
            d = np.zeros(dim)
            d[i] = eps
            vp, vm = gtsam.Values(values), gtsam.Values(values)
            if is_pose:
                vp.update(key, base.retract(d))
                vm.update(key, base.retract(-d))
            else:
                vp.update(key, base + d)
                vm.update(key, base - d)
            cols.append((fn(vp) - fn(vm)) / (2 * eps))
        out.append(np.column_stack(cols))
    return out


def vo_factors(ki: int, kj: int, vo: BodyVo, pose_i: gtsam.Pose3, pose_j: gtsam.Pose3, sigma_rot: float,
               sigma_dir: float, use_direction: bool, robust: tuple[str, float] = ("none", 1.0)) -> list:
    """Scale-free monocular VO between two keyframe poses.

    - Relative rotation: a ``BetweenFactorPose3`` whose translation sigma is 1 km, so only
      ``Log(dR^-1 R_i^T R_j)`` counts (C++, exact).
    - Translation direction (when the baseline allows): ``R_i^T (p_j - p_i) / |.|`` against the measured
      unit vector, in the 2-D tangent plane of the measurement; linearised at the keyframes' predicted
      poses (``LinearContainerFactor``, C++; a Python factor is re-evaluated at every iSAM2 update).
    """
    rel_t = pose_i.rotation().unrotate(pose_j.translation() - pose_i.translation())
    model = _robust(robust[0], robust[1], gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_rot] * 3 + [1e3] * 3)))
    between = gtsam.BetweenFactorPose3(ki, kj, gtsam.Pose3(gtsam.Rot3(vo.dR), rel_t), model)
    out = [between]
    u = vo.direction
    if not use_direction or u is None:
        return out
    a = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    b1 = np.cross(u, a)
    b1 /= np.linalg.norm(b1)
    b2 = np.cross(u, b1)

    def residual(values: gtsam.Values) -> np.ndarray:
        pi, pj = values.atPose3(ki), values.atPose3(kj)
        d = pi.rotation().unrotate(pj.translation() - pi.translation())
        dd = d / max(np.linalg.norm(d), 1e-9)
        return np.array([b1 @ dd, b2 @ dd])

    point = gtsam.Values()
    point.insert(ki, pose_i)
    point.insert(kj, pose_j)
    Ji, Jj = _numeric_jacobians(residual, point, [ki, kj])
    w = 1.0 / sigma_dir
    lin = gtsam.JacobianFactor(ki, w * Ji, kj, w * Jj, -w * residual(point), gtsam.noiseModel.Unit.Create(2))
    out.append(gtsam.LinearContainerFactor(lin, point))
    return out


def late_position_factor(kx: int, kv: int, pim: gtsam.PreintegratedCombinedMeasurements, bias,
                         z: np.ndarray, lever: np.ndarray, sigmas: np.ndarray, pose: gtsam.Pose3,
                         vel: np.ndarray) -> gtsam.LinearContainerFactor:
    """A position measured between keyframes: the state at its time is the keyframe's propagated by the IMU
    preintegrated up to that time (bias held at its estimate when the measurement came).

    Linearised once at the keyframe's current estimate (``LinearContainerFactor``, evaluated in C++; a Python
    factor would be re-evaluated at every iSAM2 update). No robust kernel: the measurement is weighted as a
    Gaussian at the linearisation point."""

    def residual(values: gtsam.Values) -> np.ndarray:
        nav = pim.predict(gtsam.NavState(values.atPose3(kx), values.atVector(kv)), bias)
        p = nav.pose()
        return p.translation() + p.rotation().rotate(lever) - z

    point = gtsam.Values()
    point.insert(kx, pose)
    point.insert(kv, np.asarray(vel, float))
    r0 = residual(point)
    Jx, Jv = _numeric_jacobians(residual, point, [kx, kv])
    w = 1.0 / np.asarray(sigmas, float)
    lin = gtsam.JacobianFactor(kx, w[:, None] * Jx, kv, w[:, None] * Jv, -w * r0, gtsam.noiseModel.Unit.Create(3))
    return gtsam.LinearContainerFactor(lin, point)


# --------------------------------------------------------------------------------------- smoother
@dataclass
class Estimate:
    t: float
    key: int
    pose: gtsam.Pose3
    velocity: np.ndarray
    bias: gtsam.imuBias.ConstantBias
    cov_pose: np.ndarray | None = None  # 6x6, tangent [rot, trans] (body)
    cov_vel: np.ndarray | None = None  # 3x3, NED
    cov_pose_vel: np.ndarray | None = None  # 6x3 cross covariance
    latency_s: float = float("nan")


@dataclass
class _Pending:
    t: float
    kind: str  # "gnss" | "vo_position" | "vo_displacement" | "vo"
    data: object


@dataclass
class SmootherStats:
    keyframes: int = 0
    updates: int = 0
    update_s: list[float] = field(default_factory=list)
    recoveries: list[str] = field(default_factory=list)
    late: int = 0
    gnss_used: int = 0
    notes: list[str] = field(default_factory=list)


class GraphSmoother:
    """Streaming factor-graph estimator. Feed measurements in time order (late ones are handled) with
    :meth:`add_imu`, :meth:`add_gnss`, :meth:`add_vo`, :meth:`add_vo_position`, :meth:`add_wheel`; each new
    keyframe yields an :class:`Estimate` (the filtered one) through ``on_estimate``."""

    def __init__(self, models: SensorModels, cfg: Config, init: InitialState, mode: str = "isam2",
                 on_estimate: Callable[[Estimate], None] | None = None, keep_graph: bool = False) -> None:
        self.m = models
        self.gc = cfg.graph
        self.sc = cfg.sensors
        self.mode = mode
        self.on_estimate = on_estimate
        self.stats = SmootherStats()
        self.params = imu_params(models, self.gc.integration_sigma)
        self.keep_graph = keep_graph
        self.full_graph = gtsam.NonlinearFactorGraph()
        self.full_values = gtsam.Values()
        self._make_solver()
        # keyframe bookkeeping
        self.kf_t: list[float] = []
        self.kf_est: dict[int, Estimate] = {}  # latest (filtered) estimate of each key at insertion time
        self.left_window: dict[int, Estimate] = {}
        self._cov_t = -np.inf  # fixed-lag: time of the last leaving keyframe given a covariance
        self.imu_t: list[float] = []
        self.imu_a: list[np.ndarray] = []
        self.imu_w: list[np.ndarray] = []
        self.pending: list[_Pending] = []
        self.deferred: list[_Pending] = []  # GNSS without keyframes of its own (graph.keyframe_at_gnss false)
        self.wheel_t: list[float] = []
        self.wheel_v: list[float] = []
        self.scale_est = 1.0  # wheel-speed scale, the newest estimate
        self._scale_k: int | None = None  # keyframe of the newest scale variable in the solver
        self._scale_t = -np.inf
        self.next_grid = init.t
        self.pim = gtsam.PreintegratedCombinedMeasurements(self.params, gtsam.imuBias.ConstantBias())
        self.t_last = init.t
        self._start(init)

    # ------------------------------------------------------------------------------------ solver
    def _isam_params(self) -> gtsam.ISAM2Params:
        p = gtsam.ISAM2Params()
        g = self.gc
        th = gtsam.ISAM2ThresholdMap()  # per variable type, in each tangent space's units
        th.insert(("x", np.array([g.relinearize_rotation_rad] * 3 + [g.relinearize_position_m] * 3)))
        th.insert(("v", np.full(3, g.relinearize_velocity_mps)))
        th.insert(("b", np.array([g.relinearize_accel_bias_mps2] * 3 + [g.relinearize_gyro_bias_radps] * 3)))
        th.insert(("s", np.array([1e-2])))  # wheel-speed scale [-]: its factors are linear in it
        p.setRelinearizeThreshold(th)
        gn = gtsam.ISAM2GaussNewtonParams()
        gn.setWildfireThreshold(g.wildfire_threshold)
        p.setOptimizationParams(gn)
        p.relinearizeSkip = self.gc.relinearize_skip
        p.setFactorization(self.gc.factorization)
        return p

    def _make_solver(self) -> None:
        if self.mode in ("fixed-lag", "online"):
            self.solver = gtsam.IncrementalFixedLagSmoother(self.gc.lag_s, self._isam_params())
        else:
            self.solver = gtsam.ISAM2(self._isam_params())
        self.new_factors = gtsam.NonlinearFactorGraph()
        self.new_values = gtsam.Values()
        self.new_stamps: dict[int, float] = {}

    def _start(self, init: InitialState, bias: gtsam.imuBias.ConstantBias | None = None,
               cov_pose: np.ndarray | None = None, cov_vel: np.ndarray | None = None,
               cov_bias: np.ndarray | None = None, anchor: bool = False) -> None:
        """The first state's priors; ``anchor``: a re-anchoring after a failure (the kept full graph for
        batch mode already links this keyframe to the earlier ones, so the anchor priors stay out of it)."""
        c = self.sc.init
        k = len(self.kf_t)
        self.first_kf = k  # keyframes before it belong to an earlier solver (a re-anchor)
        pose = gtsam.Pose3(gtsam.Rot3(init.ned_R_body), init.p_ned)
        bias = bias or gtsam.imuBias.ConstantBias()
        if cov_pose is None:
            R = init.ned_R_body
            sp = R.T @ np.diag(init.sigma_p**2) @ R  # position sigma is NED; Pose3 tangent is body
            cov_pose = np.zeros((6, 6))
            cov_pose[:3, :3] = np.diag(init.sigma_att**2)
            cov_pose[3:, 3:] = sp
        if cov_vel is None:
            cov_vel = np.diag(init.sigma_v**2)
        if cov_bias is None:
            cov_bias = np.diag([c.sigma_accel_bias_mps2**2] * 3 + [c.sigma_gyro_bias_radps**2] * 3)
        keep = not anchor
        self._add(gtsam.PriorFactorPose3(X(k), pose, gtsam.noiseModel.Gaussian.Covariance(cov_pose)), keep)
        self._add(gtsam.PriorFactorVector(V(k), init.v_ned, gtsam.noiseModel.Gaussian.Covariance(cov_vel)), keep)
        self._add(gtsam.PriorFactorConstantBias(B(k), bias, gtsam.noiseModel.Gaussian.Covariance(cov_bias)), keep)
        self._insert_values(k, init.t, pose, init.v_ned, bias)
        self.kf_t.append(init.t)
        self.t_last = init.t
        self.pim.resetIntegrationAndSetBias(bias)
        self.next_grid = init.t + (1.0 / self.gc.keyframe_rate_hz if self.gc.keyframe_rate_hz > 0 else np.inf)
        self._update(k, init.t, time.perf_counter())

    def _add(self, f, keep: bool = True) -> None:
        self.new_factors.add(f)
        if self.keep_graph and keep:
            self.full_graph.add(f)

    def _insert_values(self, k: int, t: float, pose, vel, bias) -> None:
        self.new_values.insert(X(k), pose)
        self.new_values.insert(V(k), np.asarray(vel, float))
        self.new_values.insert(B(k), bias)
        for key in (X(k), V(k), B(k)):
            self.new_stamps[key] = t
        if self.keep_graph and not self.full_values.exists(X(k)):
            self.full_values.insert(X(k), pose)
            self.full_values.insert(V(k), np.asarray(vel, float))
            self.full_values.insert(B(k), bias)

    def _solve(self) -> None:
        if self.mode in ("fixed-lag", "online"):
            stamps = gtsam.FixedLagSmootherKeyTimestampMap()
            for key, t in self.new_stamps.items():
                stamps.insert((key, t))
            if self.new_stamps:
                self._record_leaving(max(self.new_stamps.values()) - self.gc.lag_s)
            self.solver.update(self.new_factors, self.new_values, stamps)
        else:
            self.solver.update(self.new_factors, self.new_values)
        self.new_factors = gtsam.NonlinearFactorGraph()
        self.new_values = gtsam.Values()
        self.new_stamps = {}

    def _record_leaving(self, threshold: float) -> None:
        """Fixed-lag: keep the smoothed estimate of each keyframe about to be marginalised (older than the
        window), as it stands with all the data up to now, and (``graph.smoothed_covariance``) its marginal
        covariance, which is gone once it has left."""
        for k in list(self.kf_est):
            if k in self.left_window or self.kf_t[k] >= threshold:
                continue
            e = Estimate(self.kf_t[k], k, self._estimate("X", k), np.asarray(self._estimate("V", k)),
                         self._estimate("B", k))
            if self.gc.smoothed_covariance and self.mode == "fixed-lag" \
                    and self.kf_t[k] - self._cov_t >= self.gc.fixed_lag_covariance_interval_s:  # (online: none)
                try:
                    e.cov_pose, e.cov_vel, e.cov_pose_vel = self._joint_covariance(k)
                    self._cov_t = self.kf_t[k]
                except (RuntimeError, IndexError):  # a near-singular marginal: the estimate without one
                    pass
            self.left_window[k] = e

    def _estimate(self, key: str, k: int):
        if key == "X":
            return self.solver.calculateEstimatePose3(X(k))
        if key == "V":
            return self.solver.calculateEstimateVector(V(k))
        return self.solver.calculateEstimateConstantBias(B(k))

    def _update(self, k: int, t: float, wall_in: float) -> None:
        t0 = time.perf_counter()
        try:
            self._solve()
            est = Estimate(t, k, self._estimate("X", k), np.asarray(self._estimate("V", k)), self._estimate("B", k))
            if self._scale_k is not None:
                self.scale_est = float(self.solver.calculateEstimateVector(S(self._scale_k))[0])
            if self.gc.filtered_covariance:
                est.cov_pose, est.cov_vel, est.cov_pose_vel = self._joint_covariance(k)
        except RuntimeError as exc:  # gtsam: IndeterminantLinearSystemException and friends
            self._recover(k, t, " ".join(str(exc).split())[:160])
            return
        dt = time.perf_counter() - t0
        self.stats.update_s.append(dt)
        self.stats.updates += 1
        est.latency_s = time.perf_counter() - wall_in
        self.kf_est[k] = est
        if self.on_estimate is not None:
            self.on_estimate(est)

    def _recover(self, k: int, t: float, reason: str) -> None:
        """Re-anchor: a new solver (QR from now on) whose priors are the last good estimate and covariance."""
        self.stats.recoveries.append(f"t={t:.3f} keyframe {k}: {reason}; re-anchored on the last estimate, "
                                     "QR factorisation from here on")
        last = max((j for j in self.kf_est), default=None)
        try:  # keep the smoothed estimates of the old graph: the new one starts at the anchor
            old = self.solver.calculateEstimate()
            for j in self.kf_est:
                if j not in self.left_window and old.exists(X(j)):
                    self.left_window[j] = _estimate_in(old, j, self.kf_t[j])
        except RuntimeError:
            self.left_window.update({j: e for j, e in self.kf_est.items() if j not in self.left_window})
        if last is None:
            raise EstimatorError(f"the smoother failed at its first state: {reason}")
        e = self.kf_est[last]
        pose, vel = e.pose, e.velocity
        if last != k and self.new_values.exists(X(k)):  # the failed keyframe's prediction from the last good one
            pose, vel = self.new_values.atPose3(X(k)), self.new_values.atVector(V(k))
        self.gc = self.gc.model_copy(update={"factorization": "QR"})
        self._make_solver()
        self._scale_k = None  # a new chain at the next wheel factor, around its last estimate
        # the last covariance, inflated for the prediction step and floored (a marginal can be near singular)
        cp = (e.cov_pose if e.cov_pose is not None else np.diag([1e-2] * 3 + [1.0] * 3)) + np.diag([1e-6] * 3 + [1e-2] * 3)
        cv = (e.cov_vel if e.cov_vel is not None else np.eye(3) * 0.25) + np.eye(3) * 1e-2
        init = InitialState(t, pose.translation(), vel, pose.rotation().matrix(), np.ones(3), np.ones(3),
                            np.ones(3), "re-anchor")
        # the new anchor is keyframe k (its values predicted from the last good one)
        del self.kf_t[k:]
        self.pending = [p for p in self.pending if p.t > t]
        self._start(init, e.bias, cp, cv, None, anchor=True)

    # --------------------------------------------------------------------------------- keyframes
    def _make_keyframe(self, t: float, wall_in: float) -> int:
        """Close the preintegration at ``t`` and add keyframe k with its IMU factor and initial values."""
        k = len(self.kf_t)
        prev = self.kf_est.get(k - 1)
        if prev is None:
            raise RuntimeError("no estimate for the previous keyframe")
        pim = self.pim
        dt = t - self.kf_t[-1]
        if dt < 0.5 * self._nominal_dt:
            # A short interval makes the bias random-walk step so certain that Cholesky declares the system
            # indeterminate: re-integrate it with the bias random walk of a nominal keyframe interval.
            pim = gtsam.PreintegratedCombinedMeasurements(self._short_params(dt), prev.bias)
            self._integrate_range(pim, self.kf_t[-1], t)
        nav = pim.predict(gtsam.NavState(prev.pose, prev.velocity), prev.bias)
        self._add(gtsam.CombinedImuFactor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k), pim))
        self._insert_values(k, t, nav.pose(), nav.velocity(), prev.bias)
        self.kf_t.append(t)
        self.pim = gtsam.PreintegratedCombinedMeasurements(self.params, prev.bias)
        self.stats.keyframes += 1
        return k

    @property
    def _nominal_dt(self) -> float:
        return 1.0 / self.gc.keyframe_rate_hz if self.gc.keyframe_rate_hz > 0 else 0.1

    def _short_params(self, dt: float) -> gtsam.PreintegrationCombinedParams:
        scale = self._nominal_dt / max(dt, 1e-6)
        p = imu_params(self.m, self.gc.integration_sigma)
        p.setBiasAccCovariance(p.getBiasAccCovariance() * scale)
        p.setBiasOmegaCovariance(p.getBiasOmegaCovariance() * scale)
        return p

    def _vehicle_factors(self, k: int, t: float) -> None:
        nh = self.sc.nonholonomic
        speed = self._wheel_at(t)
        if speed is None and not nh.enabled:
            return
        pose, vel = self.new_values.atPose3(X(k)), self.new_values.atVector(V(k))
        lat, vert = (nh.sigma_lateral_mps, nh.sigma_vertical_mps) if nh.enabled else (1e3, 1e3)
        ks = None
        if speed is not None and self.sc.wheel.scale_sigma > 0:
            ks = self._scale_var(k, t)
        self._add(body_velocity_factor(X(k), V(k), pose, vel, speed, self.sc.wheel.sigma_mps, lat, vert, ks,
                                       self.scale_est))

    def _scale_var(self, k: int, t: float) -> int:
        """The wheel-speed scale of keyframe k: tied to the previous one by a random walk
        (``sensors.wheel.scale_random_walk``), or, at the first wheel factor, after a re-anchor or after a gap
        the fixed-lag window has forgotten, a new chain with the prior ``1 +- scale_sigma`` around the newest
        estimate. Every variable is local in time, so an iSAM2 update stays bounded and the fixed-lag window
        marginalises the scale like any other state."""
        w = self.sc.wheel
        self.new_values.insert(S(k), np.array([self.scale_est]))
        self.new_stamps[S(k)] = t
        if self.keep_graph and not self.full_values.exists(S(k)):  # (a re-anchor re-makes keyframe k)
            self.full_values.insert(S(k), np.array([self.scale_est]))
        forgotten = self.mode in ("fixed-lag", "online") and t - self._scale_t > 0.5 * self.gc.lag_s
        if self._scale_k is None or forgotten:
            noise = gtsam.noiseModel.Isotropic.Sigma(1, w.scale_sigma)
            self._add(gtsam.PriorFactorVector(S(k), np.array([self.scale_est]), noise))
        else:
            sigma = max(w.scale_random_walk * np.sqrt(max(t - self._scale_t, 0.0)), 1e-9)
            self._add(gtsam.BetweenFactorVector(S(self._scale_k), S(k), np.zeros(1),
                                                gtsam.noiseModel.Isotropic.Sigma(1, sigma)))
        self._scale_k, self._scale_t = k, t
        return S(k)

    def _wheel_at(self, t: float) -> float | None:
        """Wheel speed at ``t`` interpolated between the two samples around it (None if none within 0.1 s)."""
        i = bisect_right(self.wheel_t, t)
        if 0 < i < len(self.wheel_t) and self.wheel_t[i] - self.wheel_t[i - 1] <= 0.2:
            t0, t1 = self.wheel_t[i - 1], self.wheel_t[i]
            u = (t - t0) / (t1 - t0)
            return (1 - u) * self.wheel_v[i - 1] + u * self.wheel_v[i]
        if i > 0 and abs(t - self.wheel_t[i - 1]) <= 0.1:
            return self.wheel_v[i - 1]
        return None

    def _down_before(self, k: int) -> float:
        return self.kf_est[k - 1].pose.translation()[2] if (k - 1) in self.kf_est else 0.0

    def _gnss_factor(self, k: int, z: np.ndarray, sigma_h: float, sigma_v: float) -> None:
        g = self.sc.gnss
        zz, sig = position_measurement(z, (sigma_h, sigma_h), sigma_v, g.use_altitude, self._down_before(k))
        model = _robust(g.robust, g.robust_k, gtsam.noiseModel.Diagonal.Sigmas(sig))
        self._add(gtsam.GPSFactorArm(X(k), zz, self.m.lever_arm_m, model))
        self.stats.gnss_used += 1

    def _attach(self, k: int, p: _Pending) -> None:
        if p.kind == "gnss":
            z, sh, sv = p.data
            self._gnss_factor(k, z, sh, sv)
        elif p.kind == "vo_position":
            z, sig = p.data
            zz, sigmas = position_measurement(z, sig, DOWN_SIGMA_UNUSED_M, False, self._down_before(k))
            model = _robust(self.sc.gnss.robust, self.sc.gnss.robust_k, gtsam.noiseModel.Diagonal.Sigmas(sigmas))
            self._add(gtsam.GPSFactor(X(k), zz, model))
        elif p.kind == "vo_displacement":
            d: VoDisplacement | None = p.data
            if d is None:  # the start of the chain: the keyframe only
                return
            i = self._keyframe_at(d.t0, self.gc.keyframe_merge_s)  # (its start may have been merged, above)
            if i is None or i < self.first_kf:
                self.stats.notes.append(f"t={d.t1:.2f}: VO displacement without a keyframe at its start in this "
                                        "solver, skipped")
                return
            c = self.sc.vo_position
            model = _robust(c.robust, c.robust_k, gtsam.noiseModel.Diagonal.Sigmas(np.asarray(d.sigma_ne, float)))
            self._add(displacement_factor(X(i), X(k), d.d_ne, model))
        elif p.kind == "vo":
            vo: BodyVo = p.data
            i = self._keyframe_at(vo.t0)
            if i is None or i < self.first_kf:  # its start is not in this solver (before a re-anchor)
                return
            c = self.sc.vo
            pose_i = self.kf_est[i].pose if i in self.kf_est else self.new_values.atPose3(X(i))
            pose_k = self.new_values.atPose3(X(k)) if self.new_values.exists(X(k)) else self.kf_est[k].pose
            use_dir = np.linalg.norm(pose_k.translation() - pose_i.translation()) >= c.min_baseline_m
            for f in vo_factors(X(i), X(k), vo, pose_i, pose_k, np.radians(c.sigma_rotation_deg),
                                np.radians(c.sigma_direction_deg), use_dir, (c.robust, c.robust_k)):
                self._add(f)

    def _keyframe_at(self, t: float, tol: float = 1e-6) -> int | None:
        """The keyframe nearest to ``t`` within ``tol``, or None."""
        i = bisect_right(self.kf_t, t + tol) - 1
        if i > 0 and abs(self.kf_t[i - 1] - t) < abs(self.kf_t[i] - t):
            i -= 1
        if i >= 0 and abs(self.kf_t[i] - t) <= tol:
            return i
        return None

    # ------------------------------------------------------------------------------------- input
    def add_wheel(self, t: float, speed: float) -> None:
        self.wheel_t.append(t)
        self.wheel_v.append(speed)

    def add_gnss(self, t: float, ned: np.ndarray, sigma_h: float, sigma_v: float, wall_in: float | None = None) -> None:
        self._add_measurement(_Pending(t, "gnss", (np.asarray(ned, float), sigma_h, sigma_v)), wall_in)

    def add_vo_position(self, t: float, ned: np.ndarray, sigma_ne: np.ndarray) -> None:
        self._add_measurement(_Pending(t, "vo_position", (np.asarray(ned, float), np.asarray(sigma_ne, float))), None)

    def add_vo_displacement(self, t: float, d: VoDisplacement | None) -> None:
        """Metric odometry ending at ``t`` (``d.t1``); ``None`` marks the start of a chain (a keyframe only)."""
        self._add_measurement(_Pending(t, "vo_displacement", d), None)

    def add_vo(self, vo: BodyVo) -> None:
        self._add_measurement(_Pending(vo.t1, "vo", vo), None)

    def _add_measurement(self, p: _Pending, wall_in: float | None) -> None:
        if p.kind == "gnss" and not self.gc.keyframe_at_gnss and p.t > self.t_last + 1e-9:
            self.deferred.append(p)  # attached by preintegration once the IMU has reached its time
            return
        if p.t > self.t_last + 1e-9:
            self.pending.append(p)
            self.pending.sort(key=lambda q: q.t)
            return
        # late: it belongs before the newest keyframe
        self.stats.late += 1
        k = self._keyframe_at(p.t, 1e-3)
        if k is not None and k in self.kf_est:
            if p.kind == "gnss":
                z, sh, sv = p.data
                self._gnss_factor(k, z, sh, sv)
                self._update(max(self.kf_est), self.kf_t[max(self.kf_est)], wall_in or time.perf_counter())
            return
        if p.kind != "gnss":
            return  # late VO is dropped (the clone interval has passed)
        i = bisect_right(self.kf_t, p.t) - 1
        if i < 0 or i not in self.kf_est or p.t - self.kf_t[i] > self.gc.imu_history_s:
            return
        self._attach_preintegrated(i, p)
        newest = max(self.kf_est)
        self._update(newest, self.kf_t[newest], wall_in or time.perf_counter())

    def _attach_preintegrated(self, i: int, p: _Pending) -> None:
        """A GNSS fix between keyframes: attach it to keyframe ``i`` before it through the IMU preintegrated
        from the keyframe to the fix's time (exact up to the bias held at its current estimate)."""
        base = self.kf_est.get(i)
        bias = base.bias if base is not None else self.new_values.atConstantBias(B(i))
        pose = base.pose if base is not None else self.new_values.atPose3(X(i))
        vel = base.velocity if base is not None else self.new_values.atVector(V(i))
        pim = gtsam.PreintegratedCombinedMeasurements(self.params, bias)
        self._integrate_range(pim, self.kf_t[i], p.t)
        z, sh, sv = p.data
        zz, sig = position_measurement(z, (sh, sh), sv, self.sc.gnss.use_altitude, pose.translation()[2])
        self._add(late_position_factor(X(i), V(i), pim, bias, zz, self.m.lever_arm_m, sig, pose, vel))
        self.stats.gnss_used += 1

    def _integrate_range(self, pim, t0: float, t1: float) -> None:
        """Integrate the stored IMU samples over [t0, t1] (zero-order hold, partial first/last steps)."""
        ts = self.imu_t
        i = max(bisect_right(ts, t0) - 1, 0)
        t = t0
        while t < t1 - 1e-12 and i < len(ts):
            t_next = ts[i + 1] if i + 1 < len(ts) else t1
            step = min(t_next, t1) - t
            if step > 0:
                pim.integrateMeasurement(self.imu_a[i], self.imu_w[i], step)
                t += step
            i += 1

    def add_imu(self, t: float, accel: np.ndarray, gyro: np.ndarray, wall_in: float | None = None) -> None:
        """One IMU sample (specific force, body rate) at ``t``: integrates from the previous sample's time to
        ``t`` with the previous sample (zero-order hold), creating every keyframe passed on the way."""
        if self.imu_t and t <= self.imu_t[-1]:
            return
        if self.imu_t:
            a_prev, w_prev = self.imu_a[-1], self.imu_w[-1]
            while True:
                t_kf, due = self._next_keyframe_time(t)
                if t_kf is None:
                    break
                step = t_kf - self.t_last
                if step > 0:
                    self.pim.integrateMeasurement(a_prev, w_prev, step)
                self.t_last = t_kf
                self._close_keyframe(t_kf, due, wall_in or time.perf_counter())
            step = t - self.t_last
            if step > 0:
                self.pim.integrateMeasurement(a_prev, w_prev, step)
                self.t_last = t
        else:
            self.t_last = max(self.t_last, t) if t >= self.t_last else self.t_last
        self.imu_t.append(t)
        self.imu_a.append(np.asarray(accel, float))
        self.imu_w.append(np.asarray(gyro, float))
        cut = bisect_right(self.imu_t, t - self.gc.imu_history_s)
        if cut > 1000:
            del self.imu_t[:cut], self.imu_a[:cut], self.imu_w[:cut]
        if self.deferred and self.deferred[0].t <= t:
            self.deferred.sort(key=lambda q: q.t)
            while self.deferred and self.deferred[0].t <= t:
                p = self.deferred.pop(0)
                i = bisect_right(self.kf_t, p.t) - 1
                if i >= 0 and i in self.kf_est:
                    self._attach_preintegrated(i, p)
            newest = max(self.kf_est)
            self._update(newest, self.kf_t[newest], wall_in or time.perf_counter())

    def _next_keyframe_time(self, t: float) -> tuple[float | None, list[_Pending]]:
        """The next keyframe time in (t_last, t] and the pending measurements due at it."""
        cand = self.next_grid
        if self.pending and self.pending[0].t <= min(cand, t) + 1e-12:
            cand = self.pending[0].t
            if self.next_grid - cand < self.gc.keyframe_merge_s:  # the grid keyframe is too close: skip it
                self.next_grid += 1.0 / self.gc.keyframe_rate_hz
        if cand > t + 1e-12:
            return None, []
        if abs(cand - self.next_grid) < 1e-12:
            self.next_grid += 1.0 / self.gc.keyframe_rate_hz if self.gc.keyframe_rate_hz > 0 else np.inf
            if cand - self.kf_t[-1] < self.gc.keyframe_merge_s:  # a grid keyframe right after another one
                return self._next_keyframe_time(t)
        due = []
        while self.pending and self.pending[0].t <= cand + 1e-9:
            due.append(self.pending.pop(0))
        if due and 0 <= cand - self.kf_t[-1] < self.gc.keyframe_merge_s and all(p.kind == "vo_displacement" for p in due):
            # metric odometry a few ms after the newest keyframe: attached to it (a keyframe microseconds long
            # makes a near-singular IMU factor; the displacement's time error is speed x < keyframe_merge_s)
            for p in due:
                self._attach(len(self.kf_t) - 1, p)
            return self._next_keyframe_time(t)
        if due and due[0].kind == "gnss" and 1e-6 < cand - self.kf_t[-1] < self.gc.keyframe_merge_s \
                and all(p.kind == "gnss" for p in due):
            # just after the newest keyframe: attach by preintegration instead of a keyframe a few ms long
            for p in due:
                self._attach_preintegrated(len(self.kf_t) - 1, p)
            return self._next_keyframe_time(t)
        if cand <= self.t_last + 1e-9 and not due:
            return None, []
        return cand, due

    def _close_keyframe(self, t: float, due: list[_Pending], wall_in: float) -> None:
        if t - self.kf_t[-1] < 1e-6:  # measurement at the newest keyframe's time
            k = len(self.kf_t) - 1
            for p in due:
                self._attach(k, p)
            self._update(k, t, wall_in)
            return
        k = self._make_keyframe(t, wall_in)
        self._vehicle_factors(k, t)
        for p in due:
            self._attach(k, p)
        self._update(k, t, wall_in)

    # ----------------------------------------------------------------------------------- results
    def smoothed(self) -> dict[int, Estimate]:
        """Final estimate of every keyframe (fixed-lag: the window's, else the last before it left)."""
        est = self.solver.calculateBestEstimate() if self.mode == "isam2" else self.solver.calculateEstimate()
        out = dict(self.left_window)
        for k, e in self.kf_est.items():
            if est.exists(X(k)):
                out[k] = _estimate_in(est, k, e.t)
        return dict(sorted(out.items()))

    def _joint_covariance(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Joint marginal of pose and velocity of keyframe k: pose (6x6), velocity (3x3), cross (6x3)."""
        isam = self.solver if isinstance(self.solver, gtsam.ISAM2) else self.solver.getISAM2()
        full = isam.jointMarginalCovariance([X(k), V(k)]).fullMatrix()
        return full[:6, :6], full[6:, 6:], full[:6, 6:]

    def smoothed_covariances(self, keys) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        out = {}
        for k in keys:
            try:  # separate marginals: over thousands of keys the joint one costs 3x more (measured)
                out[k] = (self.solver.marginalCovariance(X(k)), self.solver.marginalCovariance(V(k)), None)
            except (RuntimeError, IndexError):  # keys of an earlier (re-anchored) graph
                continue
        return out


# ----------------------------------------------------------------------------------- conversion
def doc_covariance(R: np.ndarray, cov_pose: np.ndarray | None, cov_vel: np.ndarray | None,
                   cov_cross: np.ndarray | None = None) -> np.ndarray | None:
    """Covariance of ``[P_E, P_N, psi, theta, phi, V_E, V_N]`` from the joint marginal of a Pose3 ([rot,
    trans] in body axes) and a velocity (NED). Position: ``R S_t R^T``; Euler angles: ``E S_rot E^T`` with E
    the body-rate to Euler-rate map (a right perturbation acts like a body rate); ``cov_cross`` (6x3) carries
    the pose-velocity terms (zero when absent, as from batch ``Marginals``)."""
    if cov_pose is None or cov_vel is None:
        return None
    yaw, th, ph = rot_to_euler_zyx(R)
    ct, st, cp, sp = np.cos(th), np.sin(th), np.cos(ph), np.sin(ph)
    E = np.array([[0.0, sp / ct, cp / ct], [0.0, cp, -sp], [1.0, sp * st / ct, cp * st / ct]])  # (psi, theta, phi)
    J = np.zeros((9, 9))
    Rp = R[[1, 0], :]  # E, N rows
    J[0:2, 3:6] = Rp
    J[2:5, 0:3] = E
    J[5:7, 6:9] = np.eye(3)[[1, 0]]
    full = np.zeros((9, 9))
    full[:6, :6] = cov_pose
    full[6:, 6:] = cov_vel
    if cov_cross is not None:
        full[:6, 6:] = cov_cross
        full[6:, :6] = cov_cross.T
    return (J @ full @ J.T)[:7, :7]


def _trajectory(name: str, ests: list[Estimate], causal: bool, covs: dict | None = None) -> Trajectory:
    t = np.array([e.t for e in ests])
    R = np.array([e.pose.rotation().matrix() for e in ests]).reshape(-1, 3, 3)
    p = np.array([e.pose.translation() for e in ests]).reshape(-1, 3)
    v = np.array([e.velocity for e in ests]).reshape(-1, 3)
    cov = None
    if ests and (covs is not None or ests[0].cov_pose is not None):
        cs = []
        for e, Ri in zip(ests, R):
            cp, cv, cx = (covs.get(e.key, (None, None, None)) if covs is not None
                          else (e.cov_pose, e.cov_vel, e.cov_pose_vel))
            c = doc_covariance(Ri, cp, cv, cx)
            cs.append(c if c is not None else np.full((7, 7), np.nan))
        cov = np.array(cs)
    return Trajectory(name, t, p, rot_to_quat_wxyz(R) if len(R) else np.zeros((0, 4)), v, cov, causal)


def feed(smoother: GraphSmoother, inputs: Inputs, t_init: float, progress: Callable[[float], None] | None,
         late: dict[int, float] | None = None, speed: float = 0.0) -> list:
    """Replay the inputs into the smoother in arrival order. ``late`` maps a GNSS row to a delivery delay [s]
    (out-of-order input). ``speed`` > 0 paces the replay at that multiple of real time (online mode), else
    as fast as possible. Returns the condition-evaluator refusals as update records."""
    from fusion.estimation.ekf import UpdateRecord

    events: list[tuple[float, int, int]] = []
    g = inputs.gnss
    refused = []
    if g is not None:
        for i, t in enumerate(g.t):
            if t <= t_init:
                continue
            if g.reason[i]:
                refused.append(UpdateRecord(float(t), "gnss", (), float("nan"), 2, False, str(g.reason[i])))
                continue
            events.append((float(t) + (late or {}).get(i, 0.0), 1, i))
    if inputs.vo_position is not None:
        events += [(float(t), 2, i) for i, t in enumerate(inputs.vo_position.t) if t > t_init]
    prev_end = None
    for i, d in enumerate(inputs.vo_displacement):
        if d.t0 <= t_init:
            continue
        if prev_end is None or abs(d.t0 - prev_end) > 1e-9:
            events.append((d.t0, 5, -1))  # the start of a chain: a keyframe there
        events.append((d.t1, 5, i))
        prev_end = d.t1
    for i, m in enumerate(inputs.vo):
        if m.t0 < t_init:
            continue
        if m.reason:
            refused.append(UpdateRecord(m.t1, "vo", (), float("nan"), 0, False, m.reason))
            continue
        events.append((m.t1, 3, i))
    if inputs.wheel is not None:
        events += [(float(t), 0, i) for i, t in enumerate(inputs.wheel.stamp_s)]
    imu = inputs.imu
    k0 = max(int(np.searchsorted(imu.stamp_s, t_init, side="right")) - 1, 0)
    events += [(float(imu.stamp_s[k]), 9, k) for k in range(k0, len(imu.stamp_s))]  # after the rest at one time
    events.sort()
    n = len(events)
    every = max(n // 200, 1)
    wall0 = time.perf_counter()
    t0 = events[0][0] if events else 0.0
    for c, (t, kind, i) in enumerate(events):
        if speed > 0:  # real-time replay: wait until this record's arrival time
            wait = wall0 + (t - t0) / speed - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
        if kind == 9:
            smoother.add_imu(t, imu.accel_mps2[i], imu.gyro_radps[i], time.perf_counter())
        elif kind == 0:
            smoother.add_wheel(t, float(inputs.wheel.speed_mps[i]))
        elif kind == 1:
            smoother.add_gnss(float(g.t[i]), g.ned[i], float(g.sigma_h[i]), float(g.sigma_v[i]))
        elif kind == 2:
            vp = inputs.vo_position
            smoother.add_vo_position(float(vp.t[i]), vp.ned[i], vp.sigma[i, :2])
        elif kind == 3:
            smoother.add_vo(inputs.vo[i])
        elif kind == 5:
            smoother.add_vo_displacement(t, inputs.vo_displacement[i] if i >= 0 else None)
        if progress is not None and c % every == 0:
            progress(c / n)
    return refused


def run_graph(inputs: Inputs, cfg: Config, mode: str = "isam2", progress: Callable[[float], None] | None = None,
              late: dict[int, float] | None = None) -> RunResult:
    wall0 = time.perf_counter()
    init = initial_state(inputs)
    filtered: list[Estimate] = []
    smoother = GraphSmoother(inputs.models, cfg, init, "isam2" if mode == "batch" else mode, filtered.append,
                             keep_graph=mode == "batch")
    refused = feed(smoother, inputs, init.t, progress, late, cfg.graph.online_speed if mode == "online" else 0.0)
    wall_filter = time.perf_counter() - wall0
    notes = list(inputs.notes) + smoother.stats.notes + smoother.stats.recoveries
    if smoother._scale_k is not None:
        notes.append(f"wheel-speed scale estimated {smoother.scale_est:.4f} (prior 1 +- {cfg.sensors.wheel.scale_sigma:g}"
                     " on top of sensors.wheel.scale)")
    trajectories: dict[str, Trajectory] = {}
    timing: dict[str, float] = {}
    t_sm = time.perf_counter()
    if mode == "batch":
        values = _merge_values(smoother.full_values, smoother.solver.calculateEstimate())
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(cfg.graph.batch_max_iterations)
        try:
            optimizer = gtsam.LevenbergMarquardtOptimizer(smoother.full_graph, values, params)
            result = optimizer.optimize()
            notes.append(f"batch: {optimizer.iterations()} LM iterations, error {smoother.full_graph.error(values):.1f}"
                         f" -> {smoother.full_graph.error(result):.1f}")
        except RuntimeError as exc:
            notes.append(f"batch: LM failed ({' '.join(str(exc).split())[:160]}); the iSAM2 estimate is returned")
            result = values
        ests = [_estimate_in(result, k, smoother.kf_t[k]) for k in sorted(smoother.kf_est) if result.exists(X(k))]
        covs = None
        if cfg.graph.smoothed_covariance:
            try:
                marg = gtsam.Marginals(smoother.full_graph, result)
                covs = {e.key: (marg.marginalCovariance(X(e.key)), marg.marginalCovariance(V(e.key)), None) for e in ests}
            except RuntimeError as exc:
                notes.append(f"batch: marginals failed ({' '.join(str(exc).split())[:160]})")
        trajectories["smoothed"] = _trajectory("batch", ests, False, covs)
    else:
        sm = smoother.smoothed()
        ests = list(sm.values())
        covs = None
        if cfg.graph.smoothed_covariance:
            if mode == "isam2":
                covs = smoother.smoothed_covariances(sm.keys())
            elif mode == "fixed-lag":  # kept as each keyframe left the window, from the solver for those in it
                covs = {k: (e.cov_pose, e.cov_vel, e.cov_pose_vel) for k, e in smoother.left_window.items()
                        if e.cov_pose is not None}
                covs.update(smoother.smoothed_covariances([k for k in sm if k not in smoother.left_window]))
        filt = sorted(_unique(filtered), key=lambda e: e.t)
        if cfg.graph.export_imu_rate:  # covariances stay at keyframes: the propagated rows carry none
            ests, filt, covs = at_imu_rate(ests, inputs.imu, smoother.params), at_imu_rate(filt, inputs.imu, smoother.params), None
        trajectories["smoothed"] = _trajectory(f"{mode}-smoothed", ests, False, covs)
        trajectories["filtered"] = _trajectory(f"{mode}-filtered", filt, True)
    wall = time.perf_counter() - wall0
    span = float(inputs.imu.stamp_s[-1] - init.t)
    upd = np.array(smoother.stats.update_s) * 1e3
    timing.update({"wall_s": wall, "filter_wall_s": wall_filter, "smoothing_wall_s": time.perf_counter() - t_sm,
                   "data_s": span, "realtime_factor": span / wall if wall > 0 else float("inf"),
                   "keyframes": smoother.stats.keyframes,
                   "update_ms_p50": float(np.percentile(upd, 50)) if len(upd) else float("nan"),
                   "update_ms_p99": float(np.percentile(upd, 99)) if len(upd) else float("nan"),
                   "late_measurements": smoother.stats.late, "recoveries": len(smoother.stats.recoveries)})
    lat = np.array([e.latency_s for e in filtered if np.isfinite(e.latency_s)]) * 1e3
    if len(lat):  # from the IMU sample that closed a keyframe to its estimate
        timing.update({"latency_ms_p50": float(np.percentile(lat, 50)), "latency_ms_p99": float(np.percentile(lat, 99))})
    return RunResult(mode, trajectories, refused, timing, notes, init.how)


def at_imu_rate(ests: list[Estimate], imu, params: gtsam.PreintegrationCombinedParams) -> list[Estimate]:
    """Estimates at every IMU sample: each keyframe's state propagated by the IMU preintegrated from it with
    its own bias, up to the next keyframe (so the export is continuous at keyframes up to the correction)."""
    ts, acc, gyr = imu.stamp_s, imu.accel_mps2, imu.gyro_radps
    out: list[Estimate] = []
    for n, e in enumerate(ests):
        t_end = ests[n + 1].t if n + 1 < len(ests) else float(ts[-1]) + 1e-9
        out.append(e)
        pim = gtsam.PreintegratedCombinedMeasurements(params, e.bias)
        nav0 = gtsam.NavState(e.pose, e.velocity)
        j = int(np.searchsorted(ts, e.t, side="right"))
        t_prev = e.t
        while j < len(ts) and ts[j] < t_end - 1e-9:
            pim.integrateMeasurement(acc[j - 1], gyr[j - 1], ts[j] - t_prev)
            nav = pim.predict(nav0, e.bias)
            out.append(Estimate(float(ts[j]), e.key, nav.pose(), np.asarray(nav.velocity()), e.bias))
            t_prev = ts[j]
            j += 1
    return out


def _unique(ests: list[Estimate]) -> list[Estimate]:
    """The last filtered estimate of each keyframe (a late measurement re-estimates the newest one)."""
    last: dict[int, Estimate] = {}
    for e in ests:
        if e.key not in last:
            last[e.key] = e
    return list(last.values())


def _merge_values(initial: gtsam.Values, est: gtsam.Values) -> gtsam.Values:
    """``initial`` with every key that ``est`` has replaced by its estimate."""
    out = gtsam.Values(est)
    for key in initial.keys():
        if not out.exists(key):
            ch = chr(gtsam.Symbol(key).chr())
            if ch == "x":
                out.insert(key, initial.atPose3(key))
            elif ch == "v":
                out.insert(key, initial.atVector(key))
            else:
                out.insert(key, initial.atConstantBias(key))
    return out
