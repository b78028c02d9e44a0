"""The factor-graph smoother as a streaming session (no IO): isam2, fixed-lag, and batch (isam2 while
streaming, then Levenberg-Marquardt over the whole graph at :meth:`finish`).

Each keyframe gives the **filtered** estimate of the newest state (causal). A fixed-lag session also
returns each keyframe's **smoothed** estimate as it leaves the window. :meth:`finish` returns the smoothed
trajectory of the whole drive (the window's and the departed keyframes' for fixed-lag; every keyframe's
for isam2; LM's for batch) and the filtered one.
"""

from __future__ import annotations

import math
import time

import numpy as np

from fusion.config import Config
from fusion.core.frames import rot_to_euler_zyx, rot_to_quat_wxyz
from fusion.core.geodesy import Datum
from fusion.core.measurements import ImuStream
from fusion.core.rows import GrowingRows
from fusion.estimation.graph.backfill import Before, smooth_before
from fusion.estimation.graph.batch import optimize_batch
from fusion.estimation.graph.export import at_imu_rate, doc_covariance, first_per_keyframe, trajectory_of
from fusion.estimation.graph.smoother import Estimate as KeyframeEstimate
from fusion.estimation.graph.smoother import GraphSmoother
from fusion.estimation.init import InitialState
from fusion.estimation.inputs import BodyVo, VoDisplacement
from fusion.estimation.models import chi2_gate
from fusion.estimation.reopen import GnssReopen
from fusion.estimation.result import Estimate, EstimateKind, RunResult, Trajectory, UpdateRecord
from fusion.estimation.session.base import (COV_ROW, SessionBase, _Growing, cov_row, covs_of_rows, doc_sigma_h,
                                             estimate_of)
from fusion.estimation.session.preprocess import (BodyVelReady, ChainStart, GnssReady, ImuReady, OrientationReady, Ready,
                                                  VoFixReady, WheelReady)
from fusion.estimation.session.setup import SensorSetup


class GraphSession(SessionBase):
    gyro_bias_prior = True
    def __init__(self, cfg: Config, setup: SensorSetup, mode: str = "isam2", datum: Datum | None = None,
                 live: bool = False) -> None:
        super().__init__(cfg, setup, datum, live)
        self.mode = mode
        self.estimator = mode
        self._imu_all = _Growing() if cfg.graph.export_imu_rate else None  # the IMU-rate export needs them all
        self._synthetic = False  # the IMU samples are the wheel-speed fallback's
        self.keeps_before_start = mode in ("isam2", "batch") and cfg.graph.smooth_before_start

    def _begin(self, init: InitialState) -> None:
        self.filtered: list[KeyframeEstimate] = []
        self._emitted = 0  # filtered estimates already returned by push
        self._left_seen = 0
        self._logged = 0  # entries of the smoother's factor_log already in self.updates
        self._last_kf = None  # (t, p, v, R, doc covariance, velocity covariance) of the newest filtered estimate
        self._inn_memo = None  # (fix, _last_kf, _innovation's answer) of the newest fix asked about
        # every usable fix's causal prediction by the graph (t, innovation east/north, its covariance S): the
        # graph's own likelihood of its noise (fusion tune --imu-noise graph, docs/tuning.md)
        self.gnss_predictions: list[tuple[float, np.ndarray, np.ndarray]] = []
        self.reopen = GnssReopen.from_config(self.cfg.ekf, init.t)
        self._gate = chi2_gate(self.cfg.sensors.gnss.gate_probability, 2)
        # (the smoother appends each filtered estimate to the list: a callback that holds no reference back to
        # the session, so that a session let go is freed by reference counting, without a cyclic collection;
        # the service's estimator processes rely on that, docs/service.md)
        self.smoother = GraphSmoother(self.models, self.cfg, init, "isam2" if self.mode == "batch" else self.mode,
                                      self.filtered.append, keep_graph=self.mode == "batch")
        # live fixed-lag and online (open_session): the result's trajectories as rows of what was handed on
        # (t, position, quaternion, velocity, covariance row), the filtered one first per keyframe (as
        # first_per_keyframe) with every filtered estimate's latency; the smoother forgets each keyframe that
        # has left the window, and the session keeps only the newest filtered estimate
        self._rows: dict[str, GrowingRows] | None = None
        if self.live and self.mode in ("fixed-lag", "online") and self._imu_all is None:
            self._rows = {"filtered": GrowingRows(_ROW), "smoothed": GrowingRows(_ROW)}
            self._latency = GrowingRows((1,))
            self._row_key = -1  # the newest keyframe with a filtered row

    def work_ahead(self) -> bool:
        """Fixed-lag and online: the next update's full back-substitution and (fixed-lag) the smoothed
        covariance of a keyframe it marginalises (:meth:`GraphSmoother.work_ahead`)."""
        return self.init is not None and not self.stopped and self.smoother.work_ahead()

    def _innovation(self, item: GnssReady):
        """The fix's east/north innovation against the newest filtered estimate predicted to the fix with its
        velocity, with that estimate's (doc) covariance, velocity covariance and the interval; ``None`` without
        an estimate or for a late fix (the newest estimate is not its prediction)."""
        last = self._last_kf
        if last is None or item.t < last[0]:
            return None
        memo = self._inn_memo  # (the tuning prediction and the gate ask for the same fix in a row)
        if memo is not None and memo[0] is item and memo[1] is last:
            return memo[2]
        t0, p, v, R, cov, cov_v = last
        dt = item.t - t0
        ant = p + v * dt + R @ self.models.lever_arm_m
        out = np.array([item.ned[1] - ant[1], item.ned[0] - ant[0]]), cov, cov_v, dt  # east, north
        self._inn_memo = (item, last, out)
        return out

    def _predict_gnss(self, item: GnssReady) -> None:
        """One entry of :attr:`gnss_predictions`: the innovation (:meth:`_innovation`) and ``S`` = the
        horizontal position covariance (full 2x2), the velocity's times dt^2 and the fix's sigma."""
        inn = self._innovation(item)
        if inn is None:
            return
        y, cov, cov_v, dt = inn
        S = (np.asarray(cov, float)[:2, :2] + float(item.sigma_h) ** 2 * np.eye(2)
             + np.diag([cov_v[1, 1], cov_v[0, 0]]) * dt * dt)
        self.gnss_predictions.append((float(item.t), y, S))

    def _gnss_gate(self, item: GnssReady) -> bool:
        """``graph.gnss_gate``: whether the fix passes the NIS gate against the newest filtered estimate,
        predicted to the fix with its velocity (and the EKF's re-open rule after a lock-out). The refused ones
        become update records (reason ``nis``)."""
        inn = self._innovation(item) if self.cfg.graph.gnss_gate else None
        if inn is None:
            return True  # (a late fix: the robust kernel weighs it)
        y, cov, cov_v, dt = inn
        sig = float(item.sigma_h)
        var = np.array([cov[0, 0], cov[1, 1]]) + sig ** 2 + (np.array([cov_v[1, 1], cov_v[0, 0]]) + 1.0) * dt * dt
        with np.errstate(over="ignore", invalid="ignore"):  # (a diverged state: inf, which the gate refuses)
            nis = float(y[0] ** 2 / var[0] + y[1] ** 2 / var[1])
        ro = self.reopen
        ok = nis <= self._gate
        if not ok and ro.locked_out() and ro.decide(item.t, float(y[0]), float(y[1]), sig, float(cov[0, 0]),
                                                      float(cov[1, 1])):
            ok = True
            self.notes.append(f"t={item.t:.2f}: {ro.rejected} GNSS fixes refused in a row, gate re-opened")
        elif not ok and item.t - ro.last_accepted >= self.cfg.graph.gnss_gate_max_lockout_s:
            ok = True  # no fix taken for this long (sparse fixes, an outage, a drift): the robust kernel weighs it
            if ro.rejected:
                self.notes.append(f"t={item.t:.2f}: {ro.rejected} GNSS fixes refused over "
                                  f"{item.t - ro.last_accepted:.1f} s, taken again (graph.gnss_gate_max_lockout_s)")
        ro.result(item.t, ok, float(y[0]), float(y[1]), sig)
        if not ok:
            self.updates.append(UpdateRecord(item.t, "gnss", (float(y[0]), float(y[1])), nis, 2, False, "nis"))
            self.monitor.gnss_verdict(item.t, False)
        return ok

    def _speed_mps(self) -> float:
        if not self.filtered:
            return math.nan
        v = np.asarray(self.filtered[-1].velocity)
        return float(math.hypot(v[0], v[1]))

    # ------------------------------------------------------------------------------------------- input
    def _apply(self, item: Ready) -> list[Estimate]:
        sm, t_init = self.smoother, self.init.t
        if isinstance(item, ImuReady):
            if self._imu_all is not None:
                self._imu_all.append(item.t, item.accel, item.gyro)
            if item.synthetic != self._synthetic:  # the wheel-speed fallback starts or ends
                self._synthetic = item.synthetic
                rc = self.cfg.preprocess.imu.redundancy
                sm.set_imu_noise(*((rc.fallback_accel_noise_density, rc.fallback_gyro_noise_density)
                                   if item.synthetic else (None, None)))
            sm.add_imu(item.t, item.accel, item.gyro, time.perf_counter())
        elif isinstance(item, WheelReady):
            sm.add_wheel(item.t, item.speed_mps)
        elif isinstance(item, OrientationReady):
            sm.add_orientation(item.t, item.R, item.sigma_rpy)
        elif isinstance(item, BodyVelReady):
            sm.add_body_velocity(item.t, item.v, item.sigma, item.odom_p, item.odom_q)
        elif isinstance(item, GnssReady):
            if item.t <= t_init:  # (a fix from before the start, arriving late: for the stretch before it)
                if self.keeps_before_start:
                    self.before_start.append(item)
                return []
            if item.reason:
                self.updates.append(UpdateRecord(item.t, "gnss", (), math.nan, 2, False, item.reason))
                self.monitor.gnss_verdict(item.t, False)
                return []
            if self._rows is None:  # (a live session does not keep them: only fusion tune needs them)
                self._predict_gnss(item)
            if not self._gnss_gate(item):
                return self._estimates()
            sm.add_gnss(item.t, item.ned, item.sigma_h, item.sigma_v, time.perf_counter())
            self.monitor.gnss_verdict(item.t, True)  # a robust kernel weighs it
        elif isinstance(item, VoFixReady):
            if item.t > t_init:
                sm.add_vo_position(item.t, item.ned, item.sigma[:2])
        elif isinstance(item, VoDisplacement):
            if item.t0 > t_init:
                sm.add_vo_displacement(item.t1, item)
        elif isinstance(item, ChainStart):
            if item.t > t_init:
                if item.source == "vo_position":
                    sm.add_vo_displacement(item.t, None)
                else:
                    sm.add_keyframe(item.t)
        elif isinstance(item, BodyVo):
            if item.t0 < t_init:
                return []
            if item.reason:
                self.updates.append(UpdateRecord(item.t1, "vo", (), math.nan, 0, False, item.reason))
                return []
            sm.add_vo(item)
        return self._estimates()

    def _drain_factor_log(self) -> None:
        """Each measurement the smoother added as a factor or refused becomes one update record (no NIS: the
        graph weighs a factor with its robust kernel instead of gating it)."""
        log = self.smoother.factor_log
        if len(log) > self._logged:
            dof = {"gnss": 3 if self.cfg.sensors.gnss.use_altitude else 2, "vo_position": 2, "vo": 0}
            for t, sensor, ok, reason in log[self._logged:]:
                self.updates.append(UpdateRecord(t, sensor, (), math.nan, dof.get(sensor, 0), ok, reason))
            self._logged = len(log)
            if self._rows is not None:  # live: the entries read are not needed any more
                self._logged -= self.smoother.forget_factor_log(self._logged)

    def _estimates(self) -> list[Estimate]:
        self._drain_factor_log()
        out: list[Estimate] = []
        rows = self._rows
        if len(self.filtered) > self._emitted:
            new = self.filtered[self._emitted:]
            self._emitted = len(self.filtered)
            for e in new:
                out.append(self._public(e, EstimateKind.FILTERED))
                if rows is not None:
                    self._keep_filtered(e, out[-1])
            if rows is not None:  # (the newest is kept: _speed_mps)
                del self.filtered[:-1]
                self._emitted = len(self.filtered)
        order = self.smoother.left_order
        if self.mode in ("fixed-lag", "online") and len(order) > self._left_seen:
            for k in order[self._left_seen:]:
                e = self.smoother.left_window[k]
                out.append(self._public(e, EstimateKind.SMOOTHED, assess=False))
                if rows is not None:
                    _keep_row(rows["smoothed"], e, out[-1])
            self._left_seen = len(order)
            if rows is not None:
                self.smoother.forget_left()
                self._left_seen = 0
        return out

    def _keep_filtered(self, e: KeyframeEstimate, public: Estimate | None = None) -> None:
        """Live: filtered estimate ``e`` into the rows (the first of its keyframe: keys only grow) and its
        latency."""
        self._latency.append(e.latency_s)
        if e.key > self._row_key:
            self._row_key = e.key
            _keep_row(self._rows["filtered"], e, public)

    def _keep_unsent(self) -> None:
        """Live, at the end: the filtered estimates the smoother made and no push handed on (the session
        stopped in that push), as the offline result has them."""
        for e in self.filtered[self._emitted:]:
            self._keep_filtered(e)
        self._emitted = len(self.filtered)

    def _public(self, e: KeyframeEstimate, kind: EstimateKind, assess: bool = True) -> Estimate:
        R = e.pose.rotation().matrix()
        euler = rot_to_euler_zyx(R)  # (once: the document's state and its covariance both need it)
        cov = doc_covariance(R, e.cov_pose, e.cov_vel, e.cov_pose_vel, euler)
        h = self._assess(e.t, doc_sigma_h(cov)) if assess else self._health
        if kind == EstimateKind.FILTERED and cov is not None and e.cov_vel is not None:
            self._last_kf = (e.t, np.asarray(e.pose.translation(), float), np.asarray(e.velocity, float), R, cov,
                             np.asarray(e.cov_vel, float))
        return estimate_of(e.t, kind, R, np.asarray(e.pose.translation()), np.asarray(e.velocity), cov, h, euler)

    # ------------------------------------------------------------------------------------------ result
    def _with_before_start(self, ests: list[KeyframeEstimate], covs: dict | None,
                           notes: list[str]) -> tuple[list[KeyframeEstimate], dict | None, Before | None]:
        """``ests`` (smoothed, from the start on) preceded by the stretch before the start, smoothed back
        from the first of them (:func:`fusion.estimation.graph.backfill.smooth_before`), their covariances,
        and the IMU and fixes of that stretch (None when nothing was added)."""
        if not self.keeps_before_start or not ests or not self.before_start:
            return ests, covs, None
        items, self.before_start = self.before_start, []
        imu = [b for b in items if isinstance(b, ImuReady) and b.t < ests[0].t]
        fixes = [b for b in items if isinstance(b, GnssReady) and not b.reason and b.t < ests[0].t]
        if not imu:
            return ests, covs, None
        before = Before(np.array([b.t for b in imu]), np.array([b.accel for b in imu]), np.array([b.gyro for b in imu]),
                        np.array([b.t for b in fixes]), np.array([b.ned for b in fixes]).reshape(-1, 3),
                        np.array([b.sigma_h for b in fixes]), np.array([b.sigma_v for b in fixes]))
        first = ests[0]
        cov = covs.get(first.key) if covs is not None else None
        if cov is None and first.cov_pose is None:  # (smoothed_covariances skips a key it cannot give)
            cov = self.smoother.smoothed_covariances([first.key]).get(first.key)
        elif cov is None:
            cov = (first.cov_pose, first.cov_vel, first.cov_pose_vel)
        back, back_covs, back_notes = smooth_before(self.models, self.cfg, self.smoother.params, first, cov, before)
        notes += back_notes
        if not back:
            return ests, covs, None
        if covs is not None:
            covs = {**back_covs, **covs}
        return back + ests, covs, before

    def _result(self) -> RunResult:
        sm, cfg, mode = self.smoother, self.cfg, self.mode
        self._drain_factor_log()
        self.updates.sort(key=lambda u: u.t)  # (a late measurement is logged when it arrives)
        notes = list(sm.stats.notes) + list(sm.stats.recoveries)
        if sm.stats.standstills:
            notes.append(f"{sm.stats.standstills} standstills after the start ({sm.stats.standstill_s:.1f} s) gave gyro "
                         "bias priors (sensors.init.standstill_bias_in_run)")
        calibration = {}  # the calibration states the graph estimated (run.json)
        if sm.scale.k is not None:
            calibration["wheel_scale"] = float(sm.scale.est[0])
            notes.append(f"wheel-speed scale estimated {sm.scale.est[0]:.4f} (prior 1 +- {cfg.sensors.wheel.scale_sigma:g}"
                         " on top of sensors.wheel.scale)")
        if sm.mount.k is not None:
            nh = cfg.sensors.nonholonomic
            pitch, yaw = np.degrees(sm.mount_now())
            calibration.update(mount_pitch_deg=float(pitch), mount_yaw_deg=float(yaw))
            notes.append(f"vehicle mount in the body frame: pitch {pitch:.2f} deg (prior {nh.mount_pitch_deg:g} +- "
                         f"{nh.mount_sigma_deg:g}), yaw {yaw:.2f} deg (prior {nh.mount_yaw_deg:g} +- "
                         f"{nh.mount_yaw_sigma_deg:g}; 0: as given); sensors.nonholonomic.mount_*")
        t_sm = time.perf_counter()
        trajectories = {}
        if mode == "batch":
            ests, covs, batch_notes = optimize_batch(sm, cfg)
            notes += [f"batch: {n}" for n in batch_notes]
            ests, covs, _ = self._with_before_start(ests, covs, notes)
            trajectories["smoothed"] = trajectory_of("batch", ests, False, covs)
        else:
            n_notes = len(sm.stats.notes)
            smoothed = sm.smoothed()
            notes += sm.stats.notes[n_notes:]  # (a failed final smoothing says so)
            ests = list(smoothed.values())
            covs = None
            if cfg.graph.smoothed_covariance:
                if mode == "isam2":
                    covs = sm.smoothed_covariances(smoothed.keys())
                else:  # kept as each keyframe left the window, from the solver for those in it
                    covs = {k: (e.cov_pose, e.cov_vel, e.cov_pose_vel) for k, e in sm.left_window.items()
                            if e.cov_pose is not None}
                    covs.update(sm.smoothed_covariances([k for k in smoothed if k not in sm.left_window]))
            if self._rows is not None:  # live: the rows handed on, then the window's estimates
                rows = self._rows
                self._keep_unsent()
                # (a covariance as trajectory_of gives the whole list one: covs, or its first estimate's own)
                first = _first_has_cov(rows["smoothed"])
                first = bool(ests) and ests[0].cov_pose is not None if first is None else first
                own = {e.key: (e.cov_pose, e.cov_vel, e.cov_pose_vel) for e in ests} if covs is None and first else covs
                trajectories["smoothed"] = _joined(f"{mode}-smoothed", rows["smoothed"], False,
                                                   trajectory_of(f"{mode}-smoothed", ests, False, own),
                                                   covs is not None or first)
                trajectories["filtered"] = _joined(f"{mode}-filtered", rows["filtered"], True)
            else:
                filt = first_per_keyframe(self.filtered)
                ests, covs, before = self._with_before_start(ests, covs, notes)
                if self._imu_all is not None:  # covariances stay at keyframes: the propagated rows carry none
                    imu = self._imu_all.stream()
                    if before is not None:  # the stretch before the start too
                        imu = ImuStream(np.r_[before.imu_t, imu.stamp_s], np.r_[before.imu_a, imu.accel_mps2],
                                        np.r_[before.imu_w, imu.gyro_radps])
                    ests, filt, covs = at_imu_rate(ests, imu, sm.params), at_imu_rate(filt, imu, sm.params), None
                trajectories["smoothed"] = trajectory_of(f"{mode}-smoothed", ests, False, covs)
                trajectories["filtered"] = trajectory_of(f"{mode}-filtered", filt, True)
        upd = np.array(sm.stats.update_s) * 1e3
        timing = {"smoothing_wall_s": time.perf_counter() - t_sm, "keyframes": sm.stats.keyframes,
                  "update_ms_p50": float(np.percentile(upd, 50)) if len(upd) else math.nan,
                  "update_ms_p99": float(np.percentile(upd, 99)) if len(upd) else math.nan,
                  "late_measurements": sm.stats.late, "recoveries": len(sm.stats.recoveries)}
        if hasattr(sm.solver, "ordered_passes"):  # (the ordered fixed-lag solver: its whole-window passes, since
            timing["ordered_passes"] = sm.solver.ordered_passes  # the last re-anchor; docs/graph.md)
        lat = self._latency.columns()[0] if self._rows is not None else np.array([e.latency_s for e in self.filtered])
        lat = lat[np.isfinite(lat)] * 1e3
        if len(lat):  # from the IMU sample that closed a keyframe to its estimate
            timing.update({"latency_ms_p50": float(np.percentile(lat, 50)),
                           "latency_ms_p99": float(np.percentile(lat, 99))})
        return RunResult(mode, trajectories, self.updates, timing, notes,
                         info={"calibration": calibration} if calibration else {})


_ROW = (1, 3, 4, 3, COV_ROW)  # a live session's trajectory row: t, position, quaternion (wxyz), velocity, cov_row


def _keep_row(rows: GrowingRows, e: KeyframeEstimate, public: Estimate | None = None) -> None:
    """Keyframe estimate ``e`` as a row of a live session's trajectory: its quaternion and document covariance
    as :meth:`GraphSession._public` makes them (taken from ``public``, the estimate handed on, when there is
    one)."""
    if public is None:
        R = e.pose.rotation().matrix()
        q, cov = rot_to_quat_wxyz(R), doc_covariance(R, e.cov_pose, e.cov_vel, e.cov_pose_vel, rot_to_euler_zyx(R))
    else:
        q, cov = public.ned_q_body, public.doc_cov
    rows.append(e.t, e.pose.translation(), q, e.velocity, cov_row(cov))


def _first_has_cov(rows: GrowingRows) -> bool | None:
    """Whether the first row has a covariance (None without rows)."""
    return not np.isnan(rows.a[0, -COV_ROW:]).all() if len(rows) else None


def _joined(name: str, rows: GrowingRows, causal: bool, rest: Trajectory | None = None,
            with_cov: bool | None = None) -> Trajectory:
    """A live session's trajectory: its rows, then ``rest`` (the window's estimates at the end). It has a
    covariance when :func:`trajectory_of` would give one: ``with_cov`` (the smoothed one's rule), or by
    default when the first row has one (the filtered one's)."""
    t, p, q, v, c = rows.columns()
    cov = covs_of_rows(c)
    if rest is not None and len(rest):
        rest_cov = rest.doc_cov if rest.doc_cov is not None else np.full((len(rest), 7, 7), np.nan)
        t, p, q, v = np.r_[t, rest.t], np.r_[p, rest.p_ned], np.r_[q, rest.q_wxyz], np.r_[v, rest.v_ned]
        cov = np.concatenate([cov, rest_cov])
    keep = (with_cov if with_cov is not None else bool(_first_has_cov(rows))) and len(t) > 0
    return Trajectory(name, t, p.reshape(-1, 3), q.reshape(-1, 4), v.reshape(-1, 3), cov if keep else None, causal)
