"""What every estimator's session shares (no IO): the reorder buffer, the streaming pre-processor, the
initialisation from the data seen so far, the health monitor, and the conversion to :class:`Estimate`.

A subclass implements ``_begin(init)`` (build the estimator at the initial state), ``_apply(item)`` (one
model-ready item after initialisation; returns the new estimates) and ``_result()``.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np

from fusion.config import Config
from fusion.core.geodesy import Datum
from fusion.core.measurements import ImuStream
from fusion.core.rows import GrowingRows
from fusion.core.sync import ReorderBuffer
from fusion.errors import EstimatorError
from fusion.estimation.init import InitialState, initial_state_from, standstill_gyro_bias
from fusion.estimation.inputs import BodyVo, GnssObs, VoDisplacement
from fusion.estimation.models import SensorModels
from fusion.estimation.result import Estimate, EstimateKind, Health, HealthState, RunResult, UpdateRecord
from fusion.estimation.session.health import HealthLog, HealthMonitor, Observability
from fusion.estimation.session.preprocess import (BodyVelReady, ChainStart, GnssReady, ImuReady, OrientationReady,
                                                  Preprocessor, Ready, VoFixReady, WheelReady, ready_time)
from fusion.estimation.session.setup import SensorSetup

_KEEP_BEFORE_CANDIDATE_S = 10.0  # data kept before the newest untried fix while waiting to start [s]


class _Growing(GrowingRows):
    """A growing (N, 7) IMU buffer (t, accel, gyro), for the initialisation."""

    def __init__(self) -> None:
        super().__init__((1, 3, 3), capacity=1024)

    def stream(self) -> ImuStream:
        return ImuStream(*self.columns())


def estimate_of(t: float, kind: EstimateKind, ned_R_body: np.ndarray, ned_p: np.ndarray, ned_v: np.ndarray,
                doc_cov: np.ndarray | None, health: Health, euler: np.ndarray | None = None) -> Estimate:
    """An :class:`Estimate` from a pose and velocity (``euler``: ``rot_to_euler_zyx(ned_R_body)``, when the
    caller has it)."""
    from fusion.core.frames import rot_to_euler_zyx

    e = rot_to_euler_zyx(ned_R_body) if euler is None else euler
    doc = np.array([ned_p[1], ned_p[0], e[0], e[1], e[2], ned_v[1], ned_v[0]])
    return Estimate(t, kind, np.asarray(ned_p, float), np.asarray(ned_v, float), doc, doc_cov, health, ned_R_body)


COV_ROW = 9  # the width of cov_row


def cov_row(doc_cov: np.ndarray | None) -> np.ndarray:
    """What a live session keeps of a document-state covariance (7, 7): its diagonal and the two east-north
    terms (what the result's files and the comparison read), NaN without one (:func:`covs_of_rows`)."""
    if doc_cov is None:
        return np.full(COV_ROW, np.nan)
    return np.r_[np.diagonal(doc_cov), doc_cov[0, 1], doc_cov[1, 0]]


def covs_of_rows(rows: np.ndarray) -> np.ndarray:
    """(N, 7, 7) covariances from :func:`cov_row` rows (N, 9): the diagonal and the east-north terms, zero
    elsewhere; all NaN for a row without one (all NaN)."""
    out = np.zeros((len(rows), 7, 7))
    i = np.arange(7)
    out[:, i, i] = rows[:, :7]
    out[:, 0, 1], out[:, 1, 0] = rows[:, 7], rows[:, 8]
    out[np.isnan(rows).all(axis=1)] = np.nan
    return out


def doc_sigma_h(doc_cov: np.ndarray | None) -> float:
    """Horizontal 1-sigma (the larger of east and north) of a document-state covariance [m]."""
    if doc_cov is None:
        return math.nan
    d = max(doc_cov[0, 0], doc_cov[1, 1])
    return float(math.sqrt(d)) if d >= 0 else math.nan


class SessionBase:
    estimator: str = ""
    gyro_bias_prior = False  # the estimator takes a gyro bias prior from a standstill before the start
    keeps_before_start = False  # the IMU samples and fixes before the start are kept (the offline graph modes)

    def __init__(self, cfg: Config, setup: SensorSetup, datum: Datum | None = None, live: bool = False) -> None:
        self.cfg, self.setup = cfg, setup
        self.live = live  # keep rows of what the result needs, not the estimator's state (open_session)
        self.models = SensorModels.resolve(cfg.sensors, setup.imu_noise, setup.gnss_lever_arm_m)
        self.pre = Preprocessor(cfg, setup, self.models, datum)
        self.reorder = ReorderBuffer(cfg.sync.reorder_window_s)
        others = tuple(s for s in (setup.wheel_id, setup.vo_position_id, setup.camera_id and "vo",
                                   setup.orientation_id, setup.body_velocity_id) if s)
        self.monitor = HealthMonitor(cfg.health, setup.gnss_id is not None, others, setup.gnss_id or "gnss0")
        # the update records' sensor names -> the sensor ids the monitor knows
        self._sensor_ids = {"gnss": setup.gnss_id, "wheel": setup.wheel_id, "vo_position": setup.vo_position_id,
                            "vo": "vo" if setup.camera_id else None, "orientation": setup.orientation_id,
                            "body_velocity": setup.body_velocity_id}
        self._updates_seen = 0
        self.obs = Observability(self.monitor, has_vo=setup.camera_id is not None and cfg.sensors.vo.enabled,
                                 wheel_id=setup.wheel_id,
                                 has_orientation=setup.orientation_id is not None or setup.body_velocity_id is not None,
                                 use_altitude=cfg.sensors.gnss.use_altitude)
        self._wheel_mps = math.nan  # the last wheel speed applied
        self.monitor.imus = self.pre.imus
        self._imu_events = 0
        self.pre.imus.expected_drift = (f"about {100 * cfg.sensors.wheel.scale_sigma:.2g} % of the distance "
                                        "(sensors.wheel.scale_sigma) plus the heading error")
        self.monitor.drift_note = _gnss_lost_mode(cfg, setup)
        self.health_log = HealthLog(cfg.health.row_interval_s)
        self.updates: list[UpdateRecord] = []
        self.notes: list[str] = []
        self.init: InitialState | None = None
        self.stopped = ""
        self._health = Health(math.nan, HealthState.INITIALISING, ("waiting to start",))
        self._health_t = -math.inf
        self._buf: list[Ready] = []
        self._speed_item: Ready | None = None  # the newest wheel or body-velocity item in _buf (_still_at)
        self._imu = _Growing()
        self._fixes: list[GnssReady] = []
        self._tried = 0  # fixes already tried as the start (none of them could be)
        self._candidate = -math.inf  # the newest fix not yet tried
        self._wall0: float | None = None
        self._last_imu_t = -math.inf
        self.records_pushed = 0
        self.init_error = ""
        self._heading: float | None = None  # the first orientation sample's yaw (GNSS-free start)
        self.before_start: list[Ready] = []  # with keeps_before_start: the IMU and GNSS items before the start

    # ----------------------------------------------------------------------------------------- protocol
    def push(self, record) -> list[Estimate]:
        """One raw record (any order within ``sync.reorder_window_s``; later ones are handled as late)."""
        if self._wall0 is None:
            self._wall0 = time.perf_counter()
        self.records_pushed += 1
        out: list[Estimate] = []
        for r in self.reorder.push(record):
            out += self._record(r)
        if self.reorder.late:
            late, self.reorder.late = self.reorder.late, []
            for r in late:
                out += self._record(r)
        return out

    def health(self) -> Health:
        return self._health

    def work_ahead(self) -> bool:
        """Work the next :meth:`push` would do, done now by a caller that has nothing else to do (a live
        service between frames). The outputs are the same with or without it; True when it did some."""
        return False

    def start_at(self, init: InitialState) -> list[Estimate]:
        """Start from a given state (the service's ``set_pose``) instead of initialising from the data.
        Only before the start: a running session is reset by opening a new one."""
        if self.init is not None:
            raise EstimatorError(f"{self.estimator}: already started at t={self.init.t:.3f}; open a new session")
        return self._start(init)

    def finish(self) -> RunResult:
        """Flush what the reorder buffer holds and build the result of the whole session."""
        if self._wall0 is None:
            self._wall0 = time.perf_counter()
        for r in self.reorder.flush():
            self._record(r)
        for ev in self.reorder.events:
            if ev.kind == "duplicate":
                self.updates.append(UpdateRecord(ev.stamp_s, ev.sensor_id, (), math.nan, 0, False, "duplicate"))
        if self.init is None:
            why = self.init_error or "no IMU data"
            raise EstimatorError(f"{self.estimator}: no estimate: {why}")
        res = self._result()
        res.health = self.health_log.rows
        res.init_t = self.init.t
        res.init_how = self.init.how
        res.config = self.cfg
        wall = time.perf_counter() - self._wall0
        span = max(self._last_imu_t - self.init.t, 0.0)
        res.timing.update({"wall_s": wall, "data_s": span, "realtime_factor": span / wall if wall > 0 else math.inf,
                           "records": self.records_pushed})
        res.notes = self.notes + self.pre.imus.notes + res.notes
        for t, sid, state, why in self.pre.imus.events:
            res.notes.append(f"t={t:.2f}: {sid} {state}{': ' + why if why else ''}")
        if self.pre.ignored:
            res.notes.append("records of sensors this run does not use: "
                             + ", ".join(f"{k} {v}" for k, v in sorted(self.pre.ignored.items())))
        return res

    # ------------------------------------------------------------------------------------------ inputs
    def _record(self, r) -> list[Estimate]:
        out: list[Estimate] = []
        items = self.pre.push(r)
        ev = self.pre.imus.events
        while self._imu_events < len(ev):  # the IMU units' states, through the monitor's per-sensor states
            t, sid, state, why = ev[self._imu_events]
            self.monitor.set_sensor(sid, state, why, t)
            self._imu_events += 1
        for item in items:
            if isinstance(item, WheelReady) and not self.monitor.excluded(self.setup.wheel_id):
                self.monitor.wheel_odometer(item.t, item.speed_mps)  # every sample (the EKF uses 2 Hz of them)
            item = self._arrive(item)
            if item is None:
                continue
            self._observe(item)
            if self.stopped:
                continue
            if self.init is None:
                out += self._wait(item)
            else:
                item = self._screen(item)
                if item is None:
                    continue
                try:
                    out += self._apply(item)
                except EstimatorError as exc:
                    self._stop(str(exc))
        return out

    def _arrive(self, item: Ready) -> Ready | None:
        """Every item as it arrives, before and after the start (a subclass may drop or mark it)."""
        return item

    def _observe(self, item: Ready) -> None:
        m = self.monitor
        if isinstance(item, ImuReady):
            self._last_imu_t = max(self._last_imu_t, item.t)
            m.check_imu(self.setup.imu_id, item.t, item.accel, item.gyro)
            self.obs.imu(item.t, item.gyro, item.accel)
        elif isinstance(item, GnssReady):
            m.gnss_seen(item.t)
            self.obs.gnss(not item.course_is_chord and math.isfinite(item.course_rad))
        elif isinstance(item, WheelReady):
            m.sensor_seen(self.setup.wheel_id, item.t)
        elif isinstance(item, (VoDisplacement, VoFixReady)) or (isinstance(item, ChainStart) and item.source == "vo_position"):
            m.sensor_seen(self.setup.vo_position_id, ready_time(item))
        elif isinstance(item, OrientationReady):
            m.sensor_seen(self.setup.orientation_id, item.t)
        elif isinstance(item, BodyVelReady):
            m.sensor_seen(self.setup.body_velocity_id, item.t)
        elif isinstance(item, BodyVo) or isinstance(item, ChainStart):
            m.sensor_seen("vo", ready_time(item))

    def _screen(self, item: Ready) -> Ready | None:
        """After the start: the monitor's checks of what arrived; ``None`` when it must not be applied (its
        sensor EXCLUDED, a repeated GNSS position while moving, a wheel speed stuck at zero or inconsistent)."""
        m, su = self.monitor, self.setup
        if isinstance(item, GnssReady):
            if item.reason:
                return item
            moving = self._speed_mps()
            if math.isfinite(self._wheel_mps) and not m.excluded(su.wheel_id):
                moving = max(moving, abs(self._wheel_mps)) if math.isfinite(moving) else abs(self._wheel_mps)
            why = m.check_gnss(item.t, (float(item.ned[0]), float(item.ned[1])), item.speed_mps, moving,
                               not item.course_is_chord)
            if why or m.excluded(su.gnss_id):
                self.updates.append(UpdateRecord(item.t, "gnss", (), math.nan, 2, False, why or "excluded"))
                m.gnss_verdict(item.t, False)
                return None
            return item
        if isinstance(item, WheelReady):
            why = m.check_wheel(su.wheel_id, item.t, item.speed_mps, m.reference_speed(item.t, self._speed_mps()))
            if why:
                self.updates.append(UpdateRecord(item.t, "wheel", (), math.nan, 1, False, why))
                return None
            self._wheel_mps = item.speed_mps
            return item
        if isinstance(item, ImuReady):
            return item  # the IMU's exclusion is the redundant-IMU logic's (it replaces the stream)
        name = _item_sensor(item, su)
        if name is not None and m.excluded(name):
            t = ready_time(item)
            if not isinstance(item, ChainStart):
                self.updates.append(UpdateRecord(t, _UPDATE_NAME.get(type(item), "vo"), (), math.nan, 0, False, "excluded"))
            return None
        return item

    def _speed_mps(self) -> float:
        """The newest estimate's horizontal speed [m/s] (NaN before the first)."""
        return math.nan

    def _stop(self, why: str) -> None:
        self.stopped = why
        self.monitor.stopped = why
        self.notes.append(f"{self.estimator}: stopped: {why}")
        self._health = self.monitor.assess(self._last_imu_t)
        self.health_log.add(self._health)

    # ---------------------------------------------------------------------------------- initialisation
    def _wait(self, item: Ready) -> list[Estimate]:
        """Before the start: keep the item; try to start when the IMU has passed a new fix (or, without
        GNSS, the gravity window)."""
        self._buf.append(item)
        if isinstance(item, (WheelReady, BodyVelReady)):
            self._speed_item = item
        if isinstance(item, OrientationReady) and self._heading is None:
            self._heading = float(item.euler[0])  # without GNSS: the first absolute heading starts the run
            return []
        if isinstance(item, GnssReady):
            self._fixes.append(item)
            self._candidate = item.t
            return []
        if not isinstance(item, ImuReady):
            return []
        self._imu.append(item.t, item.accel, item.gyro)
        c = self.models.cfg.init
        if self.setup.gnss_id is None:
            if item.t - self._imu.a[0, 0] <= c.gravity_window_s:
                return []
            if self.gyro_bias_prior and c.standstill_bias and self._still_at(item.t) and item.t - self._imu.a[0, 0] <= c.standstill_wait_s:
                return []  # standing still at the start: the longer the wait, the better the gyro bias
            if self.init_error and not (self._heading is not None and "heading" in self.init_error):
                return []
        elif not item.t > self._candidate:
            return []
        try:
            init = initial_state_from(self._imu.stream(), self._gnss_obs(), self.models, first_candidate=self._tried,
                                      heading_rad=self._heading)
        except EstimatorError as exc:
            self.init_error = str(exc)
            self._tried = len(self._fixes)
            self._candidate = math.inf  # the next fix is the next candidate
            self._prune()
            return []
        return self._start(self._with_standstill_bias(init))

    def _speeds(self) -> tuple[np.ndarray, np.ndarray]:
        """(time, speed) of every speed sample held before the start: wheel, odometry, GNSS."""
        ts, vs = [], []
        for b in self._buf:
            if isinstance(b, WheelReady):
                ts.append(b.t), vs.append(b.speed_mps)
            elif isinstance(b, BodyVelReady):
                ts.append(b.t), vs.append(float(np.linalg.norm(b.v)))
            elif isinstance(b, GnssReady) and b.reason == "" and math.isfinite(b.speed_mps):
                ts.append(b.t), vs.append(b.speed_mps)
        return np.array(ts, float), np.array(vs, float)

    def _still_at(self, t: float) -> bool:
        """The newest speed sample held shows a standstill (kept as it arrives: a scan of the buffer at every
        IMU sample made a long wait without one quadratic, 3 minutes for EuRoC's 145 s)."""
        b = self._speed_item
        if isinstance(b, WheelReady):
            return abs(b.speed_mps) <= self.models.cfg.init.standstill_speed_mps
        if isinstance(b, BodyVelReady):
            return float(np.linalg.norm(b.v)) <= self.models.cfg.init.standstill_speed_mps
        return False

    def _with_standstill_bias(self, init: InitialState) -> InitialState:
        """``init`` with the gyro bias of the last standstill before it (:func:`standstill_gyro_bias`)."""
        c = self.models.cfg.init
        if not (self.gyro_bias_prior and c.standstill_bias and self._imu.n):
            return init
        st, sp = self._speeds()
        imu = self._imu.stream()
        # without GNSS the start is the first IMU sample: the standstill after it (held back) counts too
        t_end = max(init.t, float(imu.stamp_s[-1])) if self.setup.gnss_id is None else init.t
        b = standstill_gyro_bias(imu.stamp_s, imu.gyro_radps, st, sp, t_end, self.models.imu.gyro_noise_density,
                                 self.models.imu.gyro_random_walk, c)
        if b is None:
            return init
        return replace(init, gyro_bias=b.mean, sigma_gyro_bias=b.sigma, gyro_bias_t1=b.t1, how=f"{init.how}; {b.how}")

    def _gnss_obs(self) -> GnssObs | None:
        if self.setup.gnss_id is None:
            return None
        f = self._fixes
        return GnssObs(np.array([x.t for x in f]), np.array([x.ned for x in f]).reshape(-1, 3),
                       np.array([x.sigma_h for x in f]), np.array([x.sigma_v for x in f]),
                       np.array([x.reason for x in f], dtype=object), np.array([x.speed_mps for x in f]),
                       np.array([x.course_rad for x in f]), bool(f) and all(x.course_is_chord for x in f))

    def _prune(self) -> None:
        """While waiting: forget what no later start can need (more than a few seconds before the newest
        fix), so a long standstill costs bounded memory and time."""
        if not self._fixes:
            return
        horizon = self._fixes[-1].t - _KEEP_BEFORE_CANDIDATE_S
        if self._imu.n and self._imu.a[0, 0] < horizon - 5.0:
            self._imu.drop_before(horizon)
            keep = [i for i, f in enumerate(self._fixes) if f.t >= horizon]
            drop = len(self._fixes) - len(keep)
            self._fixes = self._fixes[drop:]
            self._tried = max(self._tried - drop, 0)
            if self.keeps_before_start:
                self.before_start += [b for b in self._buf if ready_time(b) < horizon and isinstance(b, (ImuReady, GnssReady))]
            self._buf = [b for b in self._buf if ready_time(b) >= horizon]
            if self._speed_item is not None and ready_time(self._speed_item) < horizon:
                self._speed_item = None  # (pruned with the rest)

    def _start(self, init: InitialState) -> list[Estimate]:
        self.init = init
        self.monitor.start(init.t)
        self._begin(init)
        buf, self._buf, self._fixes = self._buf, [], []
        self._imu = _Growing()
        if self.keeps_before_start:
            self.before_start += [b for b in buf if isinstance(b, (ImuReady, GnssReady)) and b.t <= init.t]
        # the IMU sample at or before the start holds over the first interval; the rest replays in order
        before = [b for b in buf if isinstance(b, ImuReady) and b.t <= init.t]
        out: list[Estimate] = []
        try:
            if before:
                out += self._apply(before[-1])
            for b in buf:
                if isinstance(b, ImuReady) and b.t <= init.t:
                    continue
                out += self._apply(b)
        except EstimatorError as exc:
            self._stop(str(exc))
        return out

    # ------------------------------------------------------------------------------------------ health
    def _assess(self, t: float, sigma_h: float) -> Health:
        ups, m, ids = self.updates, self.monitor, self._sensor_ids
        for u in ups[self._updates_seen:]:  # the refused share and NIS trend of each sensor
            name = ids.get(u.sensor)
            if name is not None and u.reason not in ("frozen", "stuck", "inconsistent", "excluded", "late", "duplicate"):
                m.sensor_update(name, u.accepted, u.nis, u.dof)
        self._updates_seen = len(ups)
        self.obs.estimates_height = self.estimator != "ekf"
        self.obs.update(t, self._speed_mps())
        h = m.assess(t, sigma_h)
        self._health = h
        self.health_log.add(h)
        return h

    # ----------------------------------------------------------------------------------- for subclasses
    def _begin(self, init: InitialState) -> None:
        raise NotImplementedError

    def _apply(self, item: Ready) -> list[Estimate]:
        raise NotImplementedError

    def _result(self) -> RunResult:
        raise NotImplementedError


def _gnss_lost_mode(cfg: Config, setup: SensorSetup) -> str:
    """The health reason of the GNSS-lost mode: the aiding left and its expected drift."""
    aids = ["imu"]
    if setup.wheel_id and cfg.sensors.wheel.enabled or setup.body_velocity_id and cfg.sensors.body_velocity.enabled:
        aids.append("wheel")
    if setup.camera_id and cfg.sensors.vo.enabled or setup.vo_position_id and cfg.sensors.vo_position.enabled:
        aids.append("vo")
    if "wheel" in aids:
        drift = f"about {100 * cfg.sensors.wheel.scale_sigma:.2g} % of the distance plus the heading error"
    elif "vo" in aids:
        drift = "the VO's scale and heading error (monocular: the scale is the IMU's)"
    else:
        drift = "growing with the square of the time (accelerometer bias)"
    return f"mode {'+'.join(aids)}: expected drift {drift}"


_UPDATE_NAME = {VoFixReady: "vo_position", VoDisplacement: "vo_position", OrientationReady: "orientation",
                BodyVelReady: "body_velocity", BodyVo: "vo"}


def _item_sensor(item: Ready, su: SensorSetup) -> str | None:
    """The sensor id of a non-IMU, non-GNSS, non-wheel item."""
    if isinstance(item, (VoFixReady, VoDisplacement)) or (isinstance(item, ChainStart) and item.source == "vo_position"):
        return su.vo_position_id
    if isinstance(item, OrientationReady):
        return su.orientation_id
    if isinstance(item, BodyVelReady):
        return su.body_velocity_id
    if isinstance(item, (BodyVo, ChainStart)):
        return "vo"
    return None


def euler_estimate(t: float, x: np.ndarray, P: np.ndarray | None, down_m: float, health: Health) -> Estimate:
    """An :class:`Estimate` from the document's state ``x`` (7,) and its covariance."""
    p = np.array([x[1], x[0], down_m])
    v = np.array([x[6], x[5], 0.0])
    return Estimate(t, EstimateKind.FILTERED, p, v, x[:7], None if P is None else P[:7, :7], health)

