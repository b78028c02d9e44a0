"""The streaming smoother (:class:`GraphSmoother`): keyframes, measurement attachment, iSAM2 or fixed-lag
updates, numerical recovery (no IO)."""

from __future__ import annotations

import time
from bisect import bisect_right
from collections.abc import Callable
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from fusion.config import Config
from fusion.errors import EstimatorError
from fusion.estimation.graph.fixedlag import fixed_lag_solver
from fusion.estimation.graph.factors import (DOWN_SIGMA_UNUSED_M, M, S, _robust, body_displacement_factor,
                                             body_velocity_factor,
                                             displacement_factor, imu_params, late_position_factor,
                                             measured_body_velocity_factor, position_measurement, vo_factors)
from fusion.estimation.init import GyroBias, InitialState, StandstillGyro
from fusion.estimation.inputs import BodyVo, VoDisplacement
from fusion.estimation.models import (SensorModels, integrate_body_velocity, interpolate_pose,
                                     odometry_pose_displacement)


def _estimate_in(values: gtsam.Values, k: int, t: float) -> "Estimate":
    return Estimate(t, k, values.atPose3(X(k)), np.asarray(values.atVector(V(k))), values.atConstantBias(B(k)))


def _finite(e: "Estimate") -> bool:
    """Every number of the estimate's pose, velocity and bias is finite (a diverged solve gives NaN/inf)."""
    return bool(np.isfinite(e.pose.matrix()).all() and np.isfinite(e.velocity).all()
                and np.isfinite(e.bias.vector()).all())  # (the array methods: np.all's dispatch costs more)


@dataclass
class _Chain:
    """A calibration state estimated as a random walk over the keyframes (:meth:`Smoother._chain_var`)."""

    key: Callable[[int], int]  # keyframe -> gtsam key
    est: np.ndarray  # the newest estimate (the prior's mean at the chain's start)
    sigma: np.ndarray  # the prior's 1-sigma of each component at the chain's start
    walk: float  # random walk [unit/sqrt(s)]
    lo: np.ndarray  # the plausible range of each component: an estimate outside it is a diverged solve
    hi: np.ndarray
    k: int | None = None  # keyframe of the newest variable in the solver
    t: float = -np.inf

    def plausible(self, v: np.ndarray) -> bool:
        return bool(np.isfinite(v).all() and (v >= self.lo).all() and (v <= self.hi).all())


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


# A grid keyframe time counts as already passed only when it lies more than this behind the integration. The
# keyframe grid (``next_grid += 1 / rate``) and the sample stamps (the fallback's ``t += 1 / rate``, a
# simulator's ``t0 + k dt``) are sums of floats that drift apart by more than 1e-12 s within minutes: a grid
# time a few 1e-12 s after a sample waits for the next sample and was then taken for passed ("<= t_last +
# 1e-9") and dropped, every time, so with no GNSS keyframes (an outage) no keyframe, and no wheel-speed
# factor, was made at all.
SAME_TIME_S = 1e-6

MAX_CONSECUTIVE_FAILURES = 20  # numerical failures at consecutive keyframes before the smoother gives up


def _key_names(message: str) -> str:
    """GTSAM's messages name keys as integers ("near variable 8646911284551352321"): as ``x1``."""
    import re

    def name(m):
        try:
            return gtsam.DefaultKeyFormatter(int(m.group(0)))
        except (OverflowError, ValueError):
            return m.group(0)

    return re.sub(r"\b\d{12,}\b", name, message)


class _AnchorFailed(RuntimeError):
    """The anchor of a recovery failed to solve (caught by :meth:`GraphSmoother._recover`)."""


_SENSOR = {"gnss": "gnss", "vo_position": "vo_position", "vo_displacement": "vo_position", "vo": "vo"}


@dataclass
class _Pending:
    t: float
    kind: str  # "gnss" | "vo_position" | "vo_displacement" | "vo" | "keyframe"
    data: object


@dataclass
class SmootherStats:
    keyframes: int = 0
    updates: int = 0
    update_s: list[float] = field(default_factory=list)
    recoveries: list[str] = field(default_factory=list)
    late: int = 0
    gnss_used: int = 0
    standstills: int = 0  # gyro bias priors from standstills after the start
    standstill_s: float = 0.0  # their total length [s]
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
        self._imu_nd: tuple[float | None, float | None] = (None, None)  # set_imu_noise's densities (None: the model's)
        self.params = imu_params(models, self.gc.integration_sigma)
        self.keep_graph = keep_graph
        self.full_graph = gtsam.NonlinearFactorGraph()
        self.full_values = gtsam.Values()
        nh = self.sc.nonholonomic
        # slowly varying calibration states, one variable per keyframe tied by a random walk: the wheel-speed
        # scale and the vehicle's mount (pitch, yaw) in the body frame
        # (the plausible ranges: a wheel-speed scale of 1/4 to 4; the mount within 60 deg of the configured one)
        self.scale = _Chain(S, np.array([1.0]), np.array([self.sc.wheel.scale_sigma]), self.sc.wheel.scale_random_walk,
                            np.array([0.25]), np.array([4.0]))
        self.mount0 = np.radians([nh.mount_pitch_deg, nh.mount_yaw_deg])  # (pitch, yaw) as configured
        mount_sigma = np.radians([nh.mount_sigma_deg, nh.mount_yaw_sigma_deg])
        self.mount_free = tuple(int(i) for i in np.flatnonzero(mount_sigma > 0))  # the estimated components
        m0 = self.mount0[list(self.mount_free)]
        self.mount = _Chain(M, m0, mount_sigma[list(self.mount_free)], np.radians(nh.mount_random_walk_deg),
                            m0 - np.pi / 3, m0 + np.pi / 3)
        self._make_solver()
        # keyframe bookkeeping
        self.kf_t: list[float] = []
        self.kf_est: dict[int, Estimate] = {}  # latest (filtered) estimate of each key at insertion time
        self.left_window: dict[int, Estimate] = {}
        self.left_order: list[int] = []  # keys of left_window in the order they were added
        self._kf_keys: list[int] = []  # the keys of kf_est in insertion order
        self._leave_i = 0  # fixed-lag: _kf_keys before this index have left the window
        self._newest_key = -1  # the largest key of kf_est
        self._cov_t = -np.inf  # fixed-lag: time of the last leaving keyframe given a covariance
        self.imu_t: list[float] = []
        self.imu_a: list[np.ndarray] = []
        self.imu_w: list[np.ndarray] = []
        self.pending: list[_Pending] = []
        self.deferred: list[_Pending] = []  # GNSS without keyframes of its own (graph.keyframe_at_gnss false)
        self.wheel_t: list[float] = []
        self.wheel_v: list[float] = []
        self.ori: tuple[list[float], list] = ([], [])  # orientation samples (t, (R, sigma_rpy))
        self.bvel: tuple[list[float], list] = ([], [])  # body-velocity samples (t, (v, sigma))
        self.opose: tuple[list[float], list, list] = ([], [], [])  # odometry poses (t, p, q) (use_pose)
        # the standstills after the start, each a gyro bias prior at the next keyframe (a zero angular rate update)
        ic = self.sc.init
        self.zaru = StandstillGyro(models.imu.gyro_noise_density, models.imu.gyro_random_walk, ic) \
            if ic.standstill_bias and ic.standstill_bias_in_run else None
        self._zaru_due: list[GyroBias] = []
        self._zaru_after = max(init.t, init.gyro_bias_t1)  # the start's standstill is the start prior's
        self.next_grid = init.t
        self.pim = gtsam.PreintegratedCombinedMeasurements(self.params, gtsam.imuBias.ConstantBias())
        self.t_last = init.t
        self._recovering = False
        self._failures = 0  # numerical failures since the last good update
        # every measurement the graph added as a factor or refused, once: (t, sensor, accepted, reason)
        self.factor_log: list[tuple[float, str, bool, str]] = []
        self._solved_log = 0  # factor_log entries up to here are in the solver (later: in new_factors)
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
        if self.mount_free:  # the vehicle's mount (pitch, yaw or both) [rad]
            th.insert(("m", np.full(len(self.mount_free), g.relinearize_rotation_rad)))
        p.setRelinearizeThreshold(th)
        gn = gtsam.ISAM2GaussNewtonParams()
        gn.setWildfireThreshold(g.wildfire_threshold)
        p.setOptimizationParams(gn)
        p.relinearizeSkip = self.gc.relinearize_skip
        p.setFactorization(self.gc.factorization)
        return p

    def _make_solver(self) -> None:
        if self.mode in ("fixed-lag", "online"):
            self.solver = fixed_lag_solver(self.gc, self._isam_params())
        else:
            self.solver = gtsam.ISAM2(self._isam_params())
        self.new_factors = gtsam.NonlinearFactorGraph()
        self.new_values = gtsam.Values()
        self.new_stamps: dict[int, float] = {}
        # fixed-lag: the window's full back-substitution, taken once between two updates (:meth:`_best_estimate`),
        # and (key, joint covariance) of a keyframe the next update marginalises, taken by work_ahead; both
        # from the Bayes tree as it stands (dropped when it changes)
        self._best: gtsam.Values | None = None
        self._solved = False  # an update has been made (fixed-lag: the window has a Bayes tree)
        self._ahead_cov: tuple[int, tuple | None] | None = None

    def _start(self, init: InitialState, bias: gtsam.imuBias.ConstantBias | None = None,
               cov_pose: np.ndarray | None = None, cov_vel: np.ndarray | None = None,
               cov_bias: np.ndarray | None = None, anchor: bool = False) -> None:
        """The first state's priors; ``anchor``: a re-anchoring after a failure (the kept full graph for
        batch mode already links this keyframe to the earlier ones, so the anchor priors stay out of it)."""
        c = self.sc.init
        k = len(self.kf_t)
        self.first_kf = k  # keyframes before it belong to an earlier solver (a re-anchor)
        pose = gtsam.Pose3(gtsam.Rot3(init.ned_R_body), init.p_ned)
        gyro_prior = bias is None and init.gyro_bias is not None  # from a standstill before the start
        if bias is None:
            bias = gtsam.imuBias.ConstantBias(np.zeros(3), init.gyro_bias) if gyro_prior else gtsam.imuBias.ConstantBias()
        if cov_pose is None:
            R = init.ned_R_body
            sp = R.T @ np.diag(init.sigma_p**2) @ R  # position sigma is NED; Pose3 tangent is body
            cov_pose = np.zeros((6, 6))
            cov_pose[:3, :3] = np.diag(init.sigma_att**2)
            cov_pose[3:, 3:] = sp
        if cov_vel is None:
            cov_vel = np.diag(init.sigma_v**2)
        if cov_bias is None:
            sg = init.sigma_gyro_bias if gyro_prior else np.full(3, c.sigma_gyro_bias_radps)
            cov_bias = np.diag(np.r_[np.full(3, c.sigma_accel_bias_mps2**2), np.asarray(sg, float) ** 2])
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

    def _log(self, t: float, sensor: str, accepted: bool, reason: str = "") -> None:
        self.factor_log.append((float(t), sensor, accepted, reason))

    def _add(self, f, keep: bool = True) -> None:
        self.new_factors.add(f)
        if self.keep_graph and keep:
            self.full_graph.add(f)

    def _insert_values(self, k: int, t: float, pose, vel, bias) -> None:
        # (the pose and the bias by keyword: Values.insert tries its 46 overloads in turn, and a ConstantBias
        # passed by position costs ~50 us in the failed conversions before its own; by name, ~15)
        kf = gtsam.Values()  # (inserted whole below, into the full graph's values too)
        kf.insert(X(k), pose3=pose)
        kf.insert(V(k), np.asarray(vel, float))
        kf.insert(B(k), constant_bias=bias)
        self.new_values.insert(kf)
        for key in (X(k), V(k), B(k)):
            self.new_stamps[key] = t
        if self.keep_graph and not self.full_values.exists(X(k)):
            self.full_values.insert(kf)

    def _solve(self) -> None:
        if self.mode in ("fixed-lag", "online"):
            stamps = gtsam.FixedLagSmootherKeyTimestampMap()
            for key, t in self.new_stamps.items():
                stamps.insert((key, t))
            if self._solved:
                self._best_estimate()  # (before the update, whether or not a keyframe leaves: see there)
            if self.new_stamps:
                self._record_leaving(max(self.new_stamps.values()) - self.gc.lag_s)
            self._best = self._ahead_cov = None  # (taken from the Bayes tree this update changes)
            self.solver.update(self.new_factors, self.new_values, stamps)
            self._solved = True
        else:
            self.solver.update(self.new_factors, self.new_values)
        self.new_factors = gtsam.NonlinearFactorGraph()
        self.new_values = gtsam.Values()
        self.new_stamps = {}

    def _record_leaving(self, threshold: float) -> None:
        """Fixed-lag: keep the smoothed estimate of each keyframe about to be marginalised (older than the
        window), as it stands with all the data up to now, and (``graph.smoothed_covariance``) its marginal
        covariance, which is gone once it has left. The estimate is the window's full back-substitution
        (:meth:`_best_estimate`): where iSAM2's own stops, the oldest keyframe, the farthest from the Bayes
        tree's root, is the one it leaves the most behind."""
        keys = self._kf_keys  # kf_est's keys in insertion order: keyframe order, so their times increase
        while self._leave_i < len(keys):
            k = keys[self._leave_i]
            if k not in self.left_window and k in self.kf_est:  # (else: gone at a re-anchor, or forgotten)
                if self.kf_t[k] >= threshold:
                    break  # (this one and every later one stay in the window)
                self._leave(k, self._leaving_estimate(k, self._best_estimate()))  # (taken once: kept)
            self._leave_i += 1

    def _leaving_estimate(self, k: int, best: gtsam.Values) -> "Estimate":
        """Keyframe k's smoothed estimate as it leaves the window, from the full back-substitution ``best``
        (and its marginal, see above)."""
        e = Estimate(self.kf_t[k], k, best.atPose3(X(k)), np.asarray(best.atVector(V(k))), best.atConstantBias(B(k)))
        if self.gc.smoothed_covariance and self.mode == "fixed-lag" \
                and self.kf_t[k] - self._cov_t >= self.gc.fixed_lag_covariance_interval_s:  # (online: none)
            try:
                ahead = self._ahead_cov  # (taken ahead from this same Bayes tree, the same numbers: work_ahead)
                cov = ahead[1] if ahead is not None and ahead[0] == k and ahead[1] is not None \
                    else self._joint_covariance(k)
                e.cov_pose, e.cov_vel, e.cov_pose_vel = cov
                self._cov_t = self.kf_t[k]
            except (RuntimeError, IndexError):  # a near-singular marginal: the estimate without one
                pass
        return e

    def _best_estimate(self) -> gtsam.Values:
        """Every variable's estimate by a full back-substitution (iSAM2's own stops where the change is below
        ``graph.wildfire_threshold``), taken once per Bayes tree (fixed-lag: kept until the next update).

        Fixed-lag takes it before every update (:meth:`_solve`), after the last one's filtered estimate is out
        (or ahead, :meth:`work_ahead`): the keyframes that leave at the update need it, and it also makes
        iSAM2's delta the full solution (GTSAM's ``calculateBestEstimate`` updates it), so that the update's
        relinearisation starts from it and the outputs do not depend on the threshold. The filtered estimate
        does not wait for it: the newest keyframe's variables are new, so they are in the part of the Bayes
        tree the update re-eliminated, which iSAM2's own back-substitution always solves (the same numbers,
        bit for bit: the service's messages on comma2k19 with and without wheel speed, and the reference runs
        of KITTI 00 and the simulator)."""
        if self._best is None:
            isam = self.solver if isinstance(self.solver, gtsam.ISAM2) else self.solver.getISAM2()
            best = isam.calculateBestEstimate()
            if self.mode not in ("fixed-lag", "online"):
                return best
            self._best = best
        return self._best

    def work_ahead(self) -> bool:
        """Fixed-lag: what the next update needs, taken now from the Bayes tree that update starts from (the one
        it would be taken from then; kept while no update comes in between), so that a caller with nothing to
        do meanwhile takes it off the next update's path: the full back-substitution (:meth:`_best_estimate`),
        and the smoothed covariance of a keyframe the next update marginalises. The covariance only when the
        next keyframe surely puts that keyframe out of the window: the next keyframe comes after the newest
        IMU sample (``t_last``), so a keyframe older than that minus the lag leaves at its update. The outputs
        are the same with or without this call. True when a covariance was taken."""
        if self.mode not in ("fixed-lag", "online") or not self._solved:
            return False
        self._best_estimate()  # (the next update takes it first in any case)
        if not (self.gc.smoothed_covariance and self.mode == "fixed-lag") or self._ahead_cov is not None:
            return False
        keys = self._kf_keys
        for i in range(self._leave_i, len(keys)):
            k = keys[i]
            if k in self.left_window or k not in self.kf_est:
                continue
            if self.kf_t[k] >= self.t_last - self.gc.lag_s:
                return False  # (it stays in the window at the next update, and every later one too)
            if self.kf_t[k] - self._cov_t >= self.gc.fixed_lag_covariance_interval_s:
                try:
                    self._ahead_cov = (k, self._joint_covariance(k))
                except (RuntimeError, IndexError):  # (taken again when it leaves, and refused there as well)
                    self._ahead_cov = (k, None)
                return self._ahead_cov[1] is not None
        return False

    def forget_left(self) -> None:
        """Forget every keyframe that has left the solver (its smoothed estimate handed on, :attr:`left_order`),
        so that the smoother holds the window's keyframes only: what a live session keeps (its memory does not
        grow with the drive). :meth:`smoothed` then gives the window's estimates alone; the outputs are the
        same (a keyframe that has left is not used again, :meth:`_held`)."""
        for k in self.left_order:
            self.left_window.pop(k, None)
            self.kf_est.pop(k, None)
        self.left_order.clear()
        del self._kf_keys[:self._leave_i]  # (each has left the window: forgotten above)
        self._leave_i = 0

    def forget_factor_log(self, read: int) -> int:
        """Drop the first ``read`` entries of :attr:`factor_log` (a live session has read them) as far as they
        are in the solver (a recovery rewrites the later ones); how many were dropped."""
        n = min(read, self._solved_log)
        del self.factor_log[:n]
        self._solved_log -= n
        return n

    def _leave(self, k: int, e: "Estimate") -> None:
        """Keyframe k's final estimate: it left the window (fixed-lag) or the solver (a re-anchor); from a
        diverged solve (non-finite), the keyframe's filtered estimate instead."""
        if not _finite(e):
            e = self.kf_est.get(k, e)
        if k not in self.left_window:
            self.left_order.append(k)
        self.left_window[k] = e

    def _chain_estimate(self, c: "_Chain", k: int) -> np.ndarray:
        """The newest variable of chain c after the update of keyframe k: the solver's own when it is keyframe
        k's (new, so solved exactly, as :meth:`_estimate`); fixed-lag, an older one (keyframe k had no factor of
        the chain) from the full back-substitution, since the update need not have re-eliminated it."""
        if c.k == k or self.mode not in ("fixed-lag", "online"):
            return self.solver.calculateEstimateVector(c.key(c.k))
        return self._best_estimate().atVector(c.key(c.k))

    def _estimate(self, key: str, k: int):
        """The solver's estimate of the newest keyframe's variables (see :meth:`_best_estimate`)."""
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
            if not _finite(est):
                raise RuntimeError("non-finite estimate")
            chains = [(c, np.asarray(self._chain_estimate(c, k), float))
                      for c in (self.scale, self.mount) if c.k is not None]
            for chain, v in chains:
                if not chain.plausible(v):
                    raise RuntimeError(f"implausible estimate {np.round(v, 4).tolist()} of "
                                       f"{gtsam.DefaultKeyFormatter(chain.key(chain.k))}")
            for chain, v in chains:
                chain.est = v
            if self.gc.filtered_covariance:
                est.cov_pose, est.cov_vel, est.cov_pose_vel = self._joint_covariance(k)
        except RuntimeError as exc:  # gtsam: IndeterminantLinearSystemException and friends
            reason = _key_names(" ".join(str(exc).split())[:160])
            if self._recovering:  # the anchor itself failed: the caller tries the next way (never recursive)
                raise _AnchorFailed(reason) from None
            self._recover(k, t, reason)
            return
        dt = time.perf_counter() - t0
        self.stats.update_s.append(dt)
        self.stats.updates += 1
        est.latency_s = time.perf_counter() - wall_in
        if k not in self.kf_est:
            self._kf_keys.append(k)
            self._newest_key = max(self._newest_key, k)  # (= max(self.kf_est): keys are only ever added)
        self.kf_est[k] = est
        self._solved_log = len(self.factor_log)
        if not self._recovering:
            self._failures = 0
        if self.on_estimate is not None:
            self.on_estimate(est)

    def _recover(self, k: int, t: float, reason: str) -> None:
        """Re-anchor after a numerical failure, never recursively: a new solver (QR from now on) whose priors
        are the last good estimate and its covariance; if that fails too (or failures repeat at consecutive
        keyframes), a reset: the same estimate with the initial sigmas, which an anchor alone cannot make
        singular. A reset that fails raises :class:`EstimatorError` with both reasons."""
        self._failures += 1
        if self._failures > MAX_CONSECUTIVE_FAILURES:
            raise EstimatorError(f"t={t:.3f}: the smoother failed at {self._failures} keyframes in a row ({reason})")
        last = max((j for j in self.kf_est), default=None)
        if last is None:
            raise EstimatorError(f"the smoother failed at its first state: {reason}")
        # keep the smoothed estimates of the old graph: the new one starts at the anchor, keyframe k (made again
        # at t: when the failed update was of a keyframe already estimated, by a late fix, k does not leave)
        try:
            old = self.solver.calculateEstimate()
            for j in self.kf_est:
                if j not in self.left_window and j != k and old.exists(X(j)):
                    self._leave(j, _estimate_in(old, j, self.kf_t[j]))
        except RuntimeError:
            for j, e in self.kf_est.items():
                if j not in self.left_window and j != k:
                    self._leave(j, e)
        e = self.kf_est[last]
        pose, vel = e.pose, e.velocity
        if last != k and self.new_values.exists(X(k)):  # the failed keyframe's prediction from the last good one
            pose, vel = self.new_values.atPose3(X(k)), self.new_values.atVector(V(k))
        if not (np.all(np.isfinite(pose.translation())) and np.all(np.isfinite(vel))):
            pose, vel = e.pose, e.velocity
        self.gc = self.gc.model_copy(update={"factorization": "QR"})
        init = InitialState(t, pose.translation(), vel, pose.rotation().matrix(), np.ones(3), np.ones(3),
                            np.ones(3), "re-anchor")
        # the last covariance, inflated for the prediction step and floored (a marginal can be near singular)
        cp = (e.cov_pose if e.cov_pose is not None else np.diag([1e-2] * 3 + [1.0] * 3)) + np.diag([1e-6] * 3 + [1e-2] * 3)
        cv = (e.cov_vel if e.cov_vel is not None else np.eye(3) * 0.25) + np.eye(3) * 1e-2
        c = self.sc.init
        reset_p = np.diag([np.radians(c.sigma_tilt_deg) ** 2] * 2 + [np.radians(c.sigma_yaw_deg) ** 2]
                          + [max(c.sigma_position_m, 1.0) ** 2] * 3)
        ways = [("re-anchored on the last estimate", cp, cv, e.bias),
                ("reset on the last estimate with the initial sigmas", reset_p,
                 np.eye(3) * max(c.sigma_velocity_mps, 0.5) ** 2, gtsam.imuBias.ConstantBias())]
        if self._failures >= 2:  # failed again right after a re-anchor: the marginal is not to be trusted
            ways = ways[1:]
        del self.kf_t[k:]
        for p in self.pending:
            if p.t <= t and p.kind in _SENSOR and p.data is not None:
                self._log(p.t, _SENSOR[p.kind], False, "dropped_in_recovery")
        self.pending = [p for p in self.pending if p.t > t]
        # the factors added since the last solve are in the failed update: the new solver starts without them
        self.factor_log[self._solved_log:] = [(ti, s, False, "dropped_in_recovery") if ok else (ti, s, ok, r)
                                              for ti, s, ok, r in self.factor_log[self._solved_log:]]
        self._solved_log = len(self.factor_log)
        for how, cov_pose, cov_vel, bias in ways:
            self._make_solver()
            self.scale.k = self.mount.k = None  # new chains at the next wheel factor, around their last estimates
            self._recovering = True
            try:
                self._start(init, bias, cov_pose, cov_vel, None, anchor=True)
            except _AnchorFailed as exc:
                del self.kf_t[k:]
                reason = f"{reason}; then {exc}"
                continue
            finally:
                self._recovering = False
            self.stats.recoveries.append(f"t={t:.3f} keyframe {k}: {reason}; {how}, QR factorisation from here on")
            return
        raise EstimatorError(f"t={t:.3f}: the smoother could not recover ({reason})")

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
        self._forget_samples()
        return k

    def _forget_samples(self) -> None:
        """Forget the wheel, orientation and odometry samples no keyframe asks for any more, so that their
        memory does not grow with the drive: those more than a second before the keyframe two back (the
        odometry displacement's interval starts there; a keyframe's own factors take the samples at its time)
        and before ``graph.imu_history_s``. Amortised: when over 1000 samples of a sensor are that old."""
        if len(self.kf_t) < 3:
            return
        horizon = min(self.kf_t[-3], self.kf_t[-1] - self.gc.imu_history_s) - 1.0
        for ts, *values in ((self.wheel_t, self.wheel_v), self.ori, self.bvel, self.opose):
            if len(ts) > 1000 and ts[1000] < horizon:
                cut = bisect_right(ts, horizon) - 2  # (two more before it: the interpolations' lower end)
                del ts[:cut]
                for v in values:
                    del v[:cut]

    @property
    def _nominal_dt(self) -> float:
        """The interval below half of which a keyframe counts as short (re-integrated with this interval's bias
        random walk, a floor for Cholesky): the grid's, at most 0.1 s, so a sparse grid does not inflate the
        random walk of the keyframes that dense measurements (10 Hz fixes) make between its points."""
        return min(1.0 / self.gc.keyframe_rate_hz, 0.1) if self.gc.keyframe_rate_hz > 0 else 0.1

    def _short_params(self, dt: float) -> gtsam.PreintegrationCombinedParams:
        scale = self._nominal_dt / max(dt, 1e-6)
        p = imu_params(self.m, self.gc.integration_sigma, *self._imu_nd)  # (the fallback's noise while it runs)
        p.setBiasAccCovariance(p.getBiasAccCovariance() * scale)
        p.setBiasOmegaCovariance(p.getBiasOmegaCovariance() * scale)
        return p

    @staticmethod
    def _nearest(series: tuple[list[float], list], t: float, tol: float = 0.1):
        ts, vals = series
        i = bisect_right(ts, t)
        best = min((j for j in (i - 1, i) if 0 <= j < len(ts)), key=lambda j: abs(ts[j] - t), default=None)
        return vals[best] if best is not None and abs(ts[best] - t) <= tol else None

    def _orientation_factor(self, k: int, t: float) -> None:
        """Orientation prior at keyframe k (the sample nearest within 0.1 s)."""
        o = self._nearest(self.ori, t)
        if o is not None:
            pose = self.new_values.atPose3(X(k))
            R, sig = o
            c = self.sc.orientation
            rot_sig = sig if c.use_tilt else np.array([1e3, 1e3, sig[2]])
            model = _robust(c.robust, c.robust_k, gtsam.noiseModel.Diagonal.Sigmas(np.r_[rot_sig, [1e4] * 3]))
            self._add(gtsam.PriorFactorPose3(X(k), gtsam.Pose3(gtsam.Rot3(R), pose.translation()), model))

    def _state_of(self, k: int):
        """Pose, velocity and bias of keyframe k as last estimated (or as inserted, before its update); None
        when k is not in the solver (:meth:`_held`: a factor on it would fail the update)."""
        if self._held(k):
            # the solver's linearisation point: a LinearContainerFactor linearised anywhere else is re-based by
            # iSAM2 with the Pose3 chart's first-order error, which the tight odometry factors do not forgive
            try:
                lp = self.solver.getLinearizationPoint()
                if lp.exists(X(k)):
                    return lp.atPose3(X(k)), lp.atVector(V(k)), self.kf_est[k].bias
            except RuntimeError:
                pass
            e = self.kf_est[k]
            return e.pose, e.velocity, e.bias
        if self.new_values.exists(X(k)):
            return self.new_values.atPose3(X(k)), self.new_values.atVector(V(k)), self.new_values.atConstantBias(B(k))
        return None

    def _odometry_displacement(self, k: int) -> None:
        """``sensors.body_velocity.graph_mode: displacement``: when keyframe k is made, the odometry twist
        samples of the interval before the previous keyframe (k-2 -> k-1, so that samples beyond both ends
        exist) become one body-frame displacement factor (:func:`integrate_body_velocity`,
        :func:`body_displacement`), instead of the sample nearest each keyframe as a velocity factor."""
        i, j = k - 2, k - 1
        if i < 0:
            return
        si, sj = self._state_of(i), self._state_of(j)
        if si is None or sj is None:
            return
        t0, t1 = self.kf_t[i], self.kf_t[j]
        if self.opose[0]:  # the odometry's pose: inv(T(t0)) T(t1), interpolated at the keyframes
            ts, ps, qs = self.opose
            lo = max(bisect_right(ts, t0) - 2, 0)
            a, b = (interpolate_pose(ts[lo:], ps[lo:], qs[lo:], tt) for tt in (t0, t1))
            if a is None or b is None:
                return
            d = odometry_pose_displacement(a[1], a[0], b[0])
            self._add(body_displacement_factor(X(i), X(j), si[0], sj[0], d,
                                               np.diag(self.m.pose_displacement_sigma(d) ** 2)))
            self._log(t1, "body_velocity", True)
            return
        ts, vals = self.bvel
        lo = max(bisect_right(ts, t0) - 2, 0)
        hi = bisect_right(ts, t1) + 1
        if hi - lo < 2:
            return
        a = max(bisect_right(self.imu_t, t0) - 1, 0)
        b = bisect_right(self.imu_t, t1)
        gyro = np.asarray(self.imu_w[a:b + 1]) - np.asarray(si[2].gyroscope())
        out = integrate_body_velocity(np.asarray(ts[lo:hi]), np.array([q[0] for q in vals[lo:hi]]),
                                      np.array([q[1] for q in vals[lo:hi]]), t0, t1, np.asarray(self.imu_t[a:b + 1]),
                                      gyro)
        if out is None:
            return
        d, cov = out
        self._add(body_displacement_factor(X(i), X(j), si[0], sj[0], d, cov))
        self._log(t1, "body_velocity", True)

    def _absolute_factors(self, k: int, t: float) -> bool:
        """Orientation prior and measured body velocity at keyframe k (True when the body velocity replaced
        the wheel-speed and non-holonomic factors)."""
        pose = self.new_values.atPose3(X(k))
        self._orientation_factor(k, t)
        b = self._nearest(self.bvel, t)
        if b is None:
            return False
        v, sig = b
        self._add(measured_body_velocity_factor(X(k), V(k), pose, self.new_values.atVector(V(k)), v, sig))
        return True

    def _vehicle_factors(self, k: int, t: float) -> None:
        if self.opose[0] or self.bvel[0] and self.sc.body_velocity.graph_mode == "displacement":
            self._orientation_factor(k, t)
            self._odometry_displacement(k)
            return
        if (self.ori[0] or self.bvel[0]) and self._absolute_factors(k, t):
            return
        nh = self.sc.nonholonomic
        speed = self._wheel_at(t)
        if speed is None and not nh.enabled:
            return
        pose, vel = self.new_values.atPose3(X(k)), self.new_values.atVector(V(k))
        lat, vert = (nh.sigma_lateral_mps, nh.sigma_vertical_mps) if nh.enabled else (1e3, 1e3)
        ks = self._chain_var(self.scale, k, t) if speed is not None and self.scale.sigma[0] > 0 else None
        km = self._chain_var(self.mount, k, t) if nh.enabled and self.mount_free else None
        for f in body_velocity_factor(X(k), V(k), pose, vel, speed, self.sc.wheel.sigma_mps, lat, vert, ks,
                                      float(self.scale.est[0]), km, self.mount_now(), self.mount_free):
            self._add(f)

    def mount_now(self) -> np.ndarray:
        """The vehicle's mount (pitch, yaw) [rad]: the newest estimate of its free components, the rest as
        configured."""
        m = self.mount0.copy()
        m[list(self.mount_free)] = self.mount.est
        return m

    def _chain_var(self, c: "_Chain", k: int, t: float) -> int:
        """The variable of chain ``c`` (the wheel-speed scale, the mount) at keyframe k: tied to the previous
        one by a random walk, or, at the chain's first factor, after a re-anchor or after a gap the fixed-lag
        window has forgotten, a new chain with its prior (``sigma``) around the newest estimate. Every
        variable is local in time, so an iSAM2 update stays bounded and the fixed-lag window marginalises
        them like any other state (one variable for the whole drive would make every update grow with it)."""
        key = c.key(k)
        self.new_values.insert(key, c.est.copy())
        self.new_stamps[key] = t
        if self.keep_graph and not self.full_values.exists(key):  # (a re-anchor re-makes keyframe k)
            self.full_values.insert(key, c.est.copy())
        forgotten = self.mode in ("fixed-lag", "online") and t - c.t > 0.5 * self.gc.lag_s
        n = len(c.est)
        if c.k is None or forgotten:
            self._add(gtsam.PriorFactorVector(key, c.est.copy(), gtsam.noiseModel.Diagonal.Sigmas(c.sigma)))
        else:
            sigma = max(c.walk * np.sqrt(max(t - c.t, 0.0)), 1e-9)
            self._add(gtsam.BetweenFactorVector(c.key(c.k), key, np.zeros(n), gtsam.noiseModel.Isotropic.Sigma(n, sigma)))
        c.k, c.t = k, t
        return key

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
        """The down guess of a position factor at keyframe k without altitude: the previous keyframe's, else
        (it has left the solver: a late fix at the window's oldest keyframe) k's own, else 0."""
        for j in (k - 1, k):
            if self._held(j):
                return self.kf_est[j].pose.translation()[2]
        return 0.0

    def _gnss_factor(self, k: int, z: np.ndarray, sigma_h: float, sigma_v: float, t: float | None = None) -> None:
        g = self.sc.gnss
        self._log(self.kf_t[k] if t is None else t, "gnss", True)
        zz, sig = position_measurement(z, (sigma_h, sigma_h), sigma_v, g.use_altitude, self._down_before(k))
        model = _robust(g.robust, g.robust_k, gtsam.noiseModel.Diagonal.Sigmas(sig))
        self._add(gtsam.GPSFactorArm(X(k), zz, self.m.lever_arm_m, model))
        self.stats.gnss_used += 1

    def _attach(self, k: int, p: _Pending) -> None:
        if p.kind == "gnss":
            z, sh, sv = p.data
            self._gnss_factor(k, z, sh, sv, p.t)
        elif p.kind == "vo_position":
            z, sig = p.data
            self._log(p.t, "vo_position", True)
            zz, sigmas = position_measurement(z, sig, DOWN_SIGMA_UNUSED_M, False, self._down_before(k))
            model = _robust(self.sc.gnss.robust, self.sc.gnss.robust_k, gtsam.noiseModel.Diagonal.Sigmas(sigmas))
            self._add(gtsam.GPSFactor(X(k), zz, model))
        elif p.kind == "vo_displacement":
            d: VoDisplacement | None = p.data
            if d is None:  # the start of the chain: the keyframe only
                return
            i = self._keyframe_at(d.t0, self.gc.keyframe_merge_s)  # (its start may have been merged, above)
            if i is None or not (self._held(i) or self.new_values.exists(X(i))):
                self.stats.notes.append(f"t={d.t1:.2f}: VO displacement without a keyframe at its start in this "
                                        "solver, skipped")
                self._log(p.t, "vo_position", False, "no_keyframe_at_start")
                return
            self._log(p.t, "vo_position", True)
            c = self.sc.vo_position
            model = _robust(c.robust, c.robust_k, gtsam.noiseModel.Diagonal.Sigmas(np.asarray(d.sigma_ne, float)))
            self._add(displacement_factor(X(i), X(k), d.d_ne, model))
        elif p.kind == "keyframe":
            return
        elif p.kind == "vo":
            vo: BodyVo = p.data
            i = self._keyframe_at(vo.t0)
            # its start is not in this solver (before a re-anchor, or out of the fixed-lag window)
            if i is None or not (self._held(i) or self.new_values.exists(X(i))):
                self._log(p.t, "vo", False, "no_keyframe_at_start")
                return
            self._log(p.t, "vo", True)
            c = self.sc.vo
            pose_i = self.kf_est[i].pose if i in self.kf_est else self.new_values.atPose3(X(i))
            pose_k = self.new_values.atPose3(X(k)) if self.new_values.exists(X(k)) else self.kf_est[k].pose
            use_dir = np.linalg.norm(pose_k.translation() - pose_i.translation()) >= c.min_baseline_m
            for f in vo_factors(X(i), X(k), vo, pose_i, pose_k, np.radians(c.sigma_rotation_deg),
                                np.radians(c.sigma_direction_deg), use_dir, (c.robust, c.robust_k)):
                self._add(f)

    def _held(self, k: int) -> bool:
        """Whether keyframe k's variables are in the solver: estimated, in this solver (not before a
        re-anchor's), and not out of the fixed-lag window (a live session forgets those, :meth:`forget_left`).
        A factor on a keyframe that is not would fail the next update."""
        return k >= self.first_kf and k in self.kf_est and k not in self.left_window

    def _keyframe_at(self, t: float, tol: float = 1e-6) -> int | None:
        """The keyframe nearest to ``t`` within ``tol``, or None."""
        i = bisect_right(self.kf_t, t + tol) - 1
        if i > 0 and abs(self.kf_t[i - 1] - t) < abs(self.kf_t[i] - t):
            i -= 1
        if i >= 0 and abs(self.kf_t[i] - t) <= tol:
            return i
        return None

    # ------------------------------------------------------------------------------------- input
    def add_orientation(self, t: float, R: np.ndarray, sigma_rpy: np.ndarray) -> None:
        self.ori[0].append(t)
        self.ori[1].append((np.asarray(R, float), np.asarray(sigma_rpy, float)))

    def add_body_velocity(self, t: float, v: np.ndarray, sigma: np.ndarray, odom_p: np.ndarray | None = None,
                          odom_q: np.ndarray | None = None) -> None:
        """An odometry sample: its twist, and (``sensors.body_velocity.use_pose``) its pose, which is then used
        instead of the twist."""
        if odom_p is not None and odom_q is not None:
            self.opose[0].append(t)
            self.opose[1].append(np.asarray(odom_p, float))
            self.opose[2].append(np.asarray(odom_q, float))
            return
        self.bvel[0].append(t)
        self.bvel[1].append((np.asarray(v, float), np.asarray(sigma, float)))
        self._speed_sample(t, float(np.linalg.norm(v)))

    def add_wheel(self, t: float, speed: float) -> None:
        self.wheel_t.append(t)
        self.wheel_v.append(speed)
        self._speed_sample(t, float(speed))

    def _speed_sample(self, t: float, speed: float) -> None:
        if self.zaru is not None and np.isfinite(speed) and t > self._zaru_after:
            b = self.zaru.speed(t, speed, t)
            if b is not None:
                self._zaru_due.append(b)

    def _standstill_factors(self, k: int, t: float) -> None:
        """The gyro bias of each standstill that has ended (:class:`StandstillGyro`) as a prior on keyframe k's
        bias (its accelerometer part free)."""
        due = [b for b in self._zaru_due if b.t1 <= t + 1e-9]
        if not due:
            return
        self._zaru_due = [b for b in self._zaru_due if b.t1 > t + 1e-9]
        for b in due:
            noise = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, 1e3), b.sigma])
            self._add(gtsam.PriorFactorConstantBias(B(k), gtsam.imuBias.ConstantBias(np.zeros(3), b.mean), noise))
            self.stats.standstills += 1
            self.stats.standstill_s += b.t1 - b.t0

    def add_gnss(self, t: float, ned: np.ndarray, sigma_h: float, sigma_v: float, wall_in: float | None = None) -> None:
        self._add_measurement(_Pending(t, "gnss", (np.asarray(ned, float), sigma_h, sigma_v)), wall_in)

    def add_vo_position(self, t: float, ned: np.ndarray, sigma_ne: np.ndarray) -> None:
        self._add_measurement(_Pending(t, "vo_position", (np.asarray(ned, float), np.asarray(sigma_ne, float))), None)

    def add_vo_displacement(self, t: float, d: VoDisplacement | None) -> None:
        """Metric odometry ending at ``t`` (``d.t1``); ``None`` marks the start of a chain (a keyframe only)."""
        self._add_measurement(_Pending(t, "vo_displacement", d), None)

    def add_vo(self, vo: BodyVo) -> None:
        self._add_measurement(_Pending(vo.t1, "vo", vo), None)

    def add_keyframe(self, t: float) -> None:
        """A keyframe at ``t`` with no measurement of its own: where a camera VO chain starts, so that its
        first measurement has a keyframe at its start."""
        self._add_measurement(_Pending(t, "keyframe", None), None)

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
        if k is not None and self._held(k):
            if p.kind == "gnss":
                z, sh, sv = p.data
                self._gnss_factor(k, z, sh, sv, p.t)
                newest = self._newest_key
                self._update(newest, self.kf_t[newest], wall_in or time.perf_counter())
            elif p.kind != "keyframe":
                self._log(p.t, _SENSOR[p.kind], False, "late")
            return
        if p.kind != "gnss":
            if p.kind != "keyframe" and p.data is not None:
                self._log(p.t, _SENSOR[p.kind], False, "late")
            return  # late VO is dropped (the clone interval has passed)
        i = bisect_right(self.kf_t, p.t) - 1
        if i >= 0 and not self._held(i):
            self._log(p.t, "gnss", False, "late_beyond_window")
            return
        if i < 0 or p.t - self.kf_t[i] > self.gc.imu_history_s:
            self._log(p.t, "gnss", False, "late_beyond_imu_history")
            return
        self._attach_preintegrated(i, p)
        newest = self._newest_key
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
        self._log(p.t, "gnss", True)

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

    def set_imu_noise(self, accel_nd: float | None = None, gyro_nd: float | None = None) -> None:
        """White-noise densities of the IMU samples from now on (None: the model's); the running
        preintegration is redone with them (the wheel-speed fallback's synthesised IMU is far noisier)."""
        self._imu_nd = (accel_nd, gyro_nd)
        self.params = imu_params(self.m, self.gc.integration_sigma, accel_nd, gyro_nd)
        if self.kf_t:
            pim = gtsam.PreintegratedCombinedMeasurements(self.params, self.pim.biasHat())
            self._integrate_range(pim, self.kf_t[-1], self.t_last)
            self.pim = pim

    def add_imu(self, t: float, accel: np.ndarray, gyro: np.ndarray, wall_in: float | None = None) -> None:
        """One IMU sample (specific force, body rate) at ``t``: integrates from the previous sample's time to
        ``t`` with the previous sample (zero-order hold), creating every keyframe passed on the way."""
        if self.imu_t and t <= self.imu_t[-1]:
            return
        if self.imu_t:
            a_prev, w_prev = self.imu_a[-1], self.imu_w[-1]
            # (no keyframe due by t: what _next_keyframe_time finds at once, without the call)
            quiet = self.next_grid > t + 1e-12 and (not self.pending or self.pending[0].t > t + 1e-12)
            while not quiet:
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
        if self.zaru is not None:
            self.zaru.gyro(t, self.imu_w[-1])
        cut = bisect_right(self.imu_t, t - self.gc.imu_history_s)
        if cut > 1000:
            del self.imu_t[:cut], self.imu_a[:cut], self.imu_w[:cut]
        if self.deferred and self.deferred[0].t <= t:
            self.deferred.sort(key=lambda q: q.t)
            while self.deferred and self.deferred[0].t <= t:
                p = self.deferred.pop(0)
                i = bisect_right(self.kf_t, p.t) - 1
                if i >= 0 and self._held(i):
                    self._attach_preintegrated(i, p)
                else:
                    self._log(p.t, "gnss", False, "no_keyframe_before")
            newest = self._newest_key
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
            if not (self.pending and self.pending[0].t <= cand + 1e-9) and self._grid_keyframe_skipped(cand):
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
        if cand < self.t_last - SAME_TIME_S and not due:  # a grid time already integrated past
            return None, []
        return cand, due

    def _grid_keyframe_skipped(self, t: float) -> bool:
        """A grid keyframe at ``t`` with no measurement at it is skipped (``graph.keyframe_max_interval_s``)
        while the rotation preintegrated since the last keyframe, times the newest speed estimate, is below the
        lateral sigma of the non-holonomic constraint: the constraint is linearised at each keyframe, and
        between two keyframes the velocity's direction in the body turns by that rotation, so the lateral
        velocity left unconstrained stays within the constraint's own sigma (on a straight road the keyframes
        every ``keyframe_max_interval_s`` carry the same information; through a turn every grid point is kept).
        The IMU factor between the keyframes is exact whatever their interval (preintegration)."""
        gc = self.gc
        if gc.keyframe_max_interval_s <= 0 or t - self.kf_t[-1] >= gc.keyframe_max_interval_s - 1e-9:
            return False
        est = self.kf_est.get(self._newest_key)
        if est is None:
            return False
        nh = self.sc.nonholonomic
        sigma = nh.sigma_lateral_mps if nh.enabled else self.sc.wheel.sigma_mps
        speed = float(np.linalg.norm(np.asarray(est.velocity)))
        turn = float(np.linalg.norm(gtsam.Rot3.Logmap(self.pim.deltaRij())))  # [rad] since the last keyframe
        return speed * turn < sigma

    def _close_keyframe(self, t: float, due: list[_Pending], wall_in: float) -> None:
        if t - self.kf_t[-1] < 1e-6:  # measurement at the newest keyframe's time
            k = len(self.kf_t) - 1
            for p in due:
                self._attach(k, p)
            self._update(k, t, wall_in)
            return
        k = self._make_keyframe(t, wall_in)
        self._vehicle_factors(k, t)
        self._standstill_factors(k, t)
        for p in due:
            self._attach(k, p)
        self._update(k, t, wall_in)

    # ----------------------------------------------------------------------------------- results
    def smoothed(self) -> dict[int, Estimate]:
        """Final estimate of every keyframe (fixed-lag: the window's, else the last before it left). When the
        solver cannot give it (a smoother stopped by repeated numerical failures), each keyframe's estimate as
        it was added, with a note."""
        try:
            est = self._best_estimate()
        except RuntimeError as exc:  # gtsam: IndeterminantLinearSystemException and friends
            self.stats.notes.append("the final smoothing failed (" + _key_names(" ".join(str(exc).split())[:160])
                                    + "): the smoothed trajectory is each keyframe's filtered estimate")
            return dict(sorted({**self.kf_est, **self.left_window}.items()))
        out = dict(self.left_window)
        ests, bad = self.or_filtered([_estimate_in(est, k, e.t) for k, e in self.kf_est.items() if est.exists(X(k))])
        out.update((e.key, e) for e in ests)
        if bad:
            self.stats.notes.append(f"the final smoothing gave non-finite values at {bad} keyframe(s): their "
                                    "smoothed estimate is the filtered one")
        return dict(sorted(out.items()))

    def or_filtered(self, ests: list["Estimate"]) -> tuple[list["Estimate"], int]:
        """``ests`` with each non-finite one (a diverged solve) replaced by its keyframe's filtered estimate,
        and how many were."""
        out = [e if _finite(e) else self.kf_est[e.key] for e in ests]
        return out, sum(a is not b for a, b in zip(out, ests))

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
