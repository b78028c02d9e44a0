"""The EKF baseline as a streaming session (no IO): multi-rate, each sensor updated at its own time.

The IMU drives time. A measurement stamped ``t`` waits until the IMU has reached ``t`` (the sample before
``t`` is held over the interval, zero-order hold), then the filter is predicted to ``t`` and updated. Held
measurements are applied in time order; at equal times GNSS, wheel speed, the non-holonomic pseudo
measurement, VO positions, camera VO, a new VO chain, VO displacements, a new displacement chain (an update
before a clone). A measurement stamped before the filter's time arrives too late for a filter: it is
refused with the reason ``late`` (``docs/architecture.md``, "Late records").

Stochastic cloning: the filter has one clone. Camera VO uses it when the run has a camera VO (cloned at
each chain start and after each VO update); otherwise the VO-position displacements use it. The run notes
say when displacements are left out for that reason.
"""

from __future__ import annotations

import heapq
import itertools
import math

import numpy as np

from fusion.config import Config
from fusion.core.frames import wrap_angle
from fusion.core.geodesy import Datum
from fusion.core.rows import GrowingRows
from fusion.estimation.ekf import N_STATE
from fusion.estimation.ekf_learn import EkfLearning
from fusion.estimation.init import InitialState
from fusion.estimation.inputs import BodyVo, VoDisplacement
from fusion.estimation.models import (EKF_DOWN_NOTE, EKF_DOWN_NOTE_OFF, DownFilter, chi2_gate, ekf_down,
                                     odometry_pose_displacement)
from fusion.estimation.reopen import GnssReopen, update_gnss
from fusion.estimation.result import Estimate, RunResult, Trajectory, UpdateRecord
from fusion.estimation.session.base import COV_ROW, SessionBase, cov_row, covs_of_rows, doc_sigma_h, euler_estimate
from fusion.estimation.session.preprocess import (BodyVelReady, ChainStart, GnssReady, ImuReady, OrientationReady,
                                                  Ready, VoFixReady, WheelReady, ready_time)
from fusion.estimation.session.setup import SensorSetup

_NHC = object()  # the non-holonomic pseudo measurement (generated, not received)
# processing order at equal times (see the module docstring)
_RANK = {GnssReady: 0, WheelReady: 1, "nhc": 2, VoFixReady: 3, BodyVo: 4, "vo_start": 5, VoDisplacement: 6,
         "disp_start": 7, OrientationReady: 8, BodyVelReady: 9}
_HEALTH_EVERY_S = 0.1  # the health of EKF estimates is re-assessed at most this often [s]


def _rank(item) -> int:
    if item is _NHC:
        return _RANK["nhc"]
    if isinstance(item, ChainStart):
        return _RANK["vo_start" if item.source == "vo" else "disp_start"]
    return _RANK[type(item)]


class EkfSession(SessionBase):
    estimator = "ekf"

    def __init__(self, cfg: Config, setup: SensorSetup, datum: Datum | None = None, backend=None,
                 live: bool = False) -> None:
        super().__init__(cfg, setup, datum, live)
        self.ec = cfg.ekf
        if backend is None:  # ekf.backend: the C++ core when built (auto), else numpy
            from fusion.estimation.ekf_cpp import filter_class, resolve_backend

            backend = filter_class(resolve_backend(cfg.ekf.backend))
        self._new_sensors = setup.orientation_id is not None or setup.body_velocity_id is not None
        if self._new_sensors and not hasattr(backend, "update_orientation"):
            from fusion.estimation.ekf import EkfSensorFusion

            backend = EkfSensorFusion
            self.notes.append("EKF: the numpy filter is used (the C++ port has no orientation or body-velocity update)")
        self._backend = backend
        self._last_by_kind = {OrientationReady: -math.inf, BodyVelReady: -math.inf}
        self._wheel_last = -math.inf  # wheel decimation (ekf.wheel_rate_hz), over every sample from the first
        self._camera_vo = setup.camera_id is not None and cfg.sensors.vo.enabled
        if self._camera_vo and setup.vo_position_id is not None and cfg.sensors.vo_position.enabled \
                and cfg.sensors.vo_position.mode == "relative":
            self.notes.append("EKF: the VO-position displacements are not used (its one clone serves the camera VO)")
        vo_rel = setup.vo_position_id is not None and cfg.sensors.vo_position.enabled \
            and cfg.sensors.vo_position.mode == "relative"
        # the odometry pose's displacements use the one clone when neither VO stream does
        self._pose_clone = not self._camera_vo and not vo_rel
        self._odom_prev = None
        if cfg.sensors.body_velocity.use_pose and setup.body_velocity_id is not None and not self._pose_clone:
            self.notes.append("EKF: the odometry pose is not used (its one clone serves the VO): the twist is")

    # ------------------------------------------------------------------------------------------ set-up
    def _arrive(self, item: Ready) -> Ready | None:
        if isinstance(item, (OrientationReady, BodyVelReady)):  # decimated: correlated errors counted once
            c = self.models.cfg.orientation if isinstance(item, OrientationReady) else self.models.cfg.body_velocity
            if item.t - self._last_by_kind[type(item)] >= 1.0 / c.rate_hz - 1e-9:
                self._last_by_kind[type(item)] = item.t
                return item
            return None
        if isinstance(item, WheelReady):  # at most ekf.wheel_rate_hz: correlated errors counted once
            if item.t - self._wheel_last >= 1.0 / self.ec.wheel_rate_hz - 1e-9:
                self._wheel_last = item.t
                return item
            return None
        return item

    def _begin(self, init: InitialState) -> None:
        ec, sc, m = self.ec, self.models.cfg, self.models
        # white noise plus the residual bias as Gauss-Markov-equivalent white noise (density^2 = 2 sigma^2 tau)
        gyro_nd = float(np.hypot(m.imu.gyro_noise_density, ec.residual_gyro_bias_radps * np.sqrt(2 * ec.residual_bias_tau_s)))
        accel_nd = float(np.hypot(m.imu.accel_noise_density, ec.residual_accel_bias_mps2 * np.sqrt(2 * ec.residual_bias_tau_s)))
        self.ekf = self._backend(gyro_nd, accel_nd)
        yaw, pitch, roll = init.euler
        x0 = np.array([init.p_ned[1], init.p_ned[0], yaw, pitch, roll, init.v_ned[1], init.v_ned[0]])
        sp, sv, sa = init.sigma_p, init.sigma_v, init.sigma_att
        self.ekf.initialization(x0, np.array([sp[1], sp[0], sa[2], sa[1], sa[0], sv[1], sv[0]]) ** 2)
        self.down = float(init.p_ned[2])
        self.down0 = self.down
        self.down_filter = DownFilter(init.t, self.down, float(init.sigma_p[2]), ec.down_rate_sigma_mps)
        self.fix_t: list[float] = []  # accepted fixes' times and downs (the reported down, models.ekf_down)
        self.fix_down: list[float] = []
        self.gates = {"gnss": chi2_gate(sc.gnss.gate_probability, 2), "wheel": chi2_gate(sc.wheel.gate_probability, 1),
                      "nhc": chi2_gate(0.9999, 1), "vo_position": chi2_gate(sc.vo_position.gate_probability, 2)}
        self.t_now = init.t
        self.cur: ImuReady | None = None
        self.held: list = []
        self._seq = itertools.count()
        nh = sc.nonholonomic
        dt = 1.0 / nh.rate_hz if nh.enabled else math.inf
        self._nhc_start = init.t + dt
        # the grid t_k = start + k (start + dt - start), as numpy's arange spaces it (the batch path's grid)
        self._nhc_dt = (self._nhc_start + dt) - self._nhc_start if nh.enabled else math.inf
        self._nhc_n = 0
        self.out_dt = 1.0 / ec.output_rate_hz if ec.output_rate_hz else 0.0
        self.last_out = -math.inf
        self.rec_t: list[float] = []
        self.rec_x: list[np.ndarray] = []
        self.rec_P: list[np.ndarray] = []
        # live (open_session): the outputs as rows (t, state, cov_row) instead (136 bytes an output, against
        # about 700 for the arrays)
        self._rows = GrowingRows((1, N_STATE, COV_ROW)) if self.live else None
        self.clone_t: float | None = None
        self.reopen = GnssReopen.from_config(ec, init.t)
        self.learn = EkfLearning(ec, sc.wheel)

    # ------------------------------------------------------------------------------------------- input
    def _apply(self, item: Ready) -> list[Estimate]:
        if isinstance(item, ImuReady):
            if self.cur is None:  # the sample at (or before) the start: held over the first interval
                self.cur = item
                return []
            if item.t <= self.cur.t:
                return []  # a repeated or late IMU sample: time has moved on
            self._drain(item.t)
            self._advance(item.t)
            self.cur = item
            return self._output()
        t = ready_time(item)
        start_like = isinstance(item, ChainStart)
        if (t < self.init.t - 1e-12) if start_like else (t <= self.init.t):
            return []  # before the start (as the batch path: measurements after the initial fix)
        if t < self.t_now - 1e-12:
            self.updates.append(UpdateRecord(t, _sensor(item), (), math.nan, 0, False, "late"))
            if isinstance(item, GnssReady):
                self.monitor.gnss_verdict(t, False)
            return []
        heapq.heappush(self.held, (t, _rank(item), next(self._seq), item))
        return []

    def _next_nhc(self) -> float:
        return self._nhc_start + self._nhc_n * self._nhc_dt

    def _drain(self, t_to: float) -> None:
        """Apply every held measurement (and the pseudo measurements due) up to ``t_to``, in order."""
        while True:
            t_n = self._next_nhc()
            if self.held and self.held[0][0] <= t_to and (self.held[0][0], self.held[0][1]) < (t_n, _RANK["nhc"]):
                t, _, _, item = heapq.heappop(self.held)
            elif t_n <= t_to:
                t, item = t_n, _NHC
                self._nhc_n += 1
            else:
                return
            self._advance(t)
            self._update(item, t)

    def _advance(self, t_to: float) -> None:
        k = self.cur
        while self.t_now < t_to - 1e-12:
            dt = min(t_to - self.t_now, self.ec.max_dt_s)
            self.ekf.predict(self.learn.gyro(k.gyro), k.accel, dt)
            self.t_now += dt

    def _output(self) -> list[Estimate]:
        if self.t_now - self.last_out < self.out_dt - 1e-9:
            return []
        x, P = self.ekf.state(), self.ekf.covariance()
        if self._rows is not None:
            self._rows.append(self.t_now, x, cov_row(P))
        else:
            self.rec_t.append(self.t_now)
            self.rec_x.append(x)
            self.rec_P.append(P)
        self.last_out = self.t_now
        if self.t_now - self._health_t >= _HEALTH_EVERY_S:
            self._health_t = self.t_now
            self._assess(self.t_now, doc_sigma_h(P))
        return [euler_estimate(self.t_now, x, P, self.down, self._health)]

    # ------------------------------------------------------------------------------------------ update
    def _update(self, item, t: float) -> None:
        """One update; its heading correction feeds the gyro z bias estimate (``ekf_learn``)."""
        n, learn = len(self.updates), self.learn
        psi0 = float(self.ekf.state()[2]) if learn.bias_on else 0.0
        self._reopened = False
        self._update_one(item, t)
        if learn.bias_on and len(self.updates) > n and self.updates[-1].accepted and not self._reopened:
            x = self.ekf.state()
            learn.correction(t, wrap_angle(float(x[2]) - psi0), math.hypot(x[5], x[6]), float(self.cur.gyro[2]))

    def _update_one(self, item, t: float) -> None:
        ekf, m, sc, up = self.ekf, self.models, self.models.cfg, self.updates
        if item is _NHC:
            if self.setup.body_velocity_id is None:  # the odometry's lateral row replaces it
                up.append(ekf.update_lateral(sc.nonholonomic.sigma_lateral_mps, self.gates["nhc"], t))
        elif isinstance(item, OrientationReady):
            c = sc.orientation
            up.append(ekf.update_orientation(item.euler, item.sigma_rpy, c.use_tilt,
                                             chi2_gate(c.gate_probability, 3 if c.use_tilt else 1), t))
        elif isinstance(item, BodyVelReady):
            gate = chi2_gate(sc.body_velocity.gate_probability, 2)
            if item.odom_p is None or not self._pose_clone:
                up.append(ekf.update_body_velocity(item.v, item.sigma, gate, t))
                return
            # the odometry's pose (sensors.body_velocity.use_pose): the displacement since the previous
            # (decimated) pose, in that pose's heading frame, through the clone, instead of the twist
            prev = self._odom_prev
            if prev is not None and self.clone_t is not None and abs(self.clone_t - prev[0]) <= 1e-9:
                d = odometry_pose_displacement(prev[2], prev[1], item.odom_p, level=True)
                up.append(ekf.update_odometry_displacement(d, m.pose_displacement_sigma(d[:2]), gate, t))
            ekf.clone()
            self.clone_t = t
            self._odom_prev = (t, item.odom_p, item.odom_q)
        elif isinstance(item, GnssReady):
            if item.reason:
                up.append(UpdateRecord(t, "gnss", (), math.nan, 2, False, item.reason))
                self.monitor.gnss_verdict(t, False)
                return
            z = np.array([item.ned[1], item.ned[0]])
            rec, note = update_gnss(ekf, self.reopen, z, float(item.sigma_h), m.lever_arm_m, self.gates["gnss"], t)
            if note:
                self.notes.append(note)
                self._reopened = True
            self.learn.gnss(t, rec.accepted, float(item.speed_mps))
            if rec.accepted and sc.gnss.use_altitude and math.isfinite(item.ned[2]):
                self.down = self.down_filter.update(t, float(item.ned[2] - m.lever_arm_m[2]), float(item.sigma_v))
                self.fix_t.append(t)
                self.fix_down.append(self.down)
            self.monitor.gnss_verdict(t, rec.accepted)
            up.append(rec)
        elif isinstance(item, WheelReady):
            v, sigma = self.learn.wheel(t, item.speed_mps, m.wheel_sigma(item.speed_mps))
            up.append(ekf.update_speed(v, sigma, self.gates["wheel"], t))
        elif isinstance(item, VoFixReady):
            up.append(ekf.update_position(np.array([item.ned[1], item.ned[0]]), item.sigma[[1, 0]],
                                          self.gates["vo_position"], t))
        elif isinstance(item, ChainStart):
            if (item.source == "vo") == self._camera_vo:
                ekf.clone()
                self.clone_t = t
        elif isinstance(item, VoDisplacement):
            if self._camera_vo:
                return
            if self.clone_t is None or abs(self.clone_t - item.t0) > 1e-6:
                up.append(UpdateRecord(t, "vo_position", (), math.nan, 0, False, "no_clone"))
            else:
                up.append(ekf.update_displacement(np.array([item.d_ne[1], item.d_ne[0]]), item.sigma_ne[[1, 0]],
                                                  self.gates["vo_position"], t))
            ekf.clone()  # the next displacement of the chain starts here
            self.clone_t = t
        elif isinstance(item, BodyVo):
            v = sc.vo
            if item.reason:
                up.append(UpdateRecord(t, "vo", (), math.nan, 0, False, item.reason))
            elif self.clone_t is None or abs(self.clone_t - item.t0) > 1e-6:
                up.append(UpdateRecord(t, "vo", (), math.nan, 0, False, "no_clone"))
            else:
                dof = 4 if item.direction is not None else 3
                up.append(ekf.update_vo(item.dR, item.direction, math.radians(v.sigma_rotation_deg),
                                        math.radians(v.sigma_direction_deg), v.min_baseline_m,
                                        chi2_gate(v.gate_probability, dof), t))
            ekf.clone()  # the next measurement of the chain starts here
            self.clone_t = t

    def _speed_mps(self) -> float:
        x = self.ekf.state()
        return float(math.hypot(x[5], x[6]))

    # ------------------------------------------------------------------------------------------ result
    def _result(self) -> RunResult:
        if self._rows is not None:
            t, X, c = self._rows.columns()
            P = covs_of_rows(c)
        else:
            t = np.asarray(self.rec_t)
            X = np.asarray(self.rec_x).reshape(-1, N_STATE)
            P = np.asarray(self.rec_P).reshape(-1, N_STATE, N_STATE)
        down = ekf_down(t, np.asarray(self.fix_t), np.asarray(self.fix_down), self.down0)
        traj = Trajectory.from_doc_state("ekf", t, X, down, P, causal=True)
        note = EKF_DOWN_NOTE if self.models.cfg.gnss.use_altitude else EKF_DOWN_NOTE_OFF
        learnt = self.learn.note()
        return RunResult("ekf", {"ekf": traj}, self.updates, {"imu_steps": len(t)}, [note] + ([learnt] if learnt else []))


def _sensor(item) -> str:
    if isinstance(item, OrientationReady):
        return "orientation"
    if isinstance(item, BodyVelReady):
        return "body_velocity"
    if isinstance(item, GnssReady):
        return "gnss"
    if isinstance(item, WheelReady):
        return "wheel"
    if isinstance(item, (VoFixReady, VoDisplacement)):
        return "vo_position"
    return "vo"
