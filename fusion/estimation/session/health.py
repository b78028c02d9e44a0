"""The health of each estimate (no IO): one monitor, shared by every estimator's session.

It watches what arrives (each sensor's last sample and its median interval) and what the estimator did
with it (the GNSS fixes accepted or refused), and gives each estimate a :class:`Health`:

- ``INITIALISING`` before the first estimate;
- ``LOST`` when the horizontal position sigma exceeds ``health.lost_sigma_m`` (or the estimator stopped);
- ``DEAD_RECKONING`` when the run has no GNSS, or no fix was accepted for ``health.gnss_stale_factor``
  median fix intervals (at least ``health.gnss_stale_min_s``);
- ``DEGRADED`` when GNSS is current but another declared sensor is stale, or more than
  ``health.gnss_refused_share`` of the last ``health.gnss_refused_window`` fixes were refused;
- ``OK`` otherwise.

Each sensor also has a :class:`~fusion.estimation.result.SensorStatus`: ``OK``, ``SUSPECT`` (applied, but a
check fails) or ``EXCLUDED`` (not applied by any estimator until re-admitted). The per-sensor interface:

    monitor.sensor_state("gnss0")                       # SensorState.OK / SUSPECT / EXCLUDED
    monitor.set_sensor("imu0", SensorState.EXCLUDED, "chi-square 41 on imu0-imu1", t)
    monitor.excluded("wheel0")                          # True while EXCLUDED
    monitor.set_warning("heading", "heading unobservable: standstill")   # None clears it

A state set with :meth:`HealthMonitor.set_sensor` holds until set again; the monitor's own checks run on top:
``SUSPECT`` when a sensor is stale, had a gap in the last ``health.gap_hold_s``, its rate dropped, most of
its last updates were refused, its NIS trend is high, or (IMU) it saturates. The checks of what arrives
(:meth:`HealthMonitor.check_gnss`, :meth:`HealthMonitor.check_wheel`) exclude and re-admit by themselves: a
GNSS position repeated while moving, a wheel speed stuck at zero or inconsistent with the reference speed.
Each exclusion and re-admission is an event: the next health record carries it (a row of ``health.csv``).
"""

from __future__ import annotations

import math
import re
from collections import deque
from dataclasses import dataclass, field
from itertools import islice

import numpy as np

from fusion.config import HealthConfig
from fusion.estimation.result import Health, HealthState, SensorState, SensorStatus
from fusion.estimation.session.imus import health_reasons, sample_floats


@dataclass
class _Rate:
    """Arrival times of one sensor: the last one and a running median interval (last 50)."""

    last_t: float = -math.inf
    intervals: deque = field(default_factory=lambda: deque(maxlen=50))
    _median: float = math.nan
    _n: int = 0
    gap_s: float = 0.0  # the last interval longer than the stale limit [s]
    gap_end: float = -math.inf  # when it ended [s]

    def seen(self, t: float, stale_after: float = math.inf) -> None:
        if math.isfinite(self.last_t) and t > self.last_t:
            dt = t - self.last_t
            if dt > stale_after:
                self.gap_s, self.gap_end = dt, t
            self.intervals.append(dt)
            self._n += 1
            if self._n <= 10 or self._n % 10 == 0:
                self._median = float(np.median(self.intervals))
        self.last_t = max(self.last_t, t)

    def recent_interval_s(self) -> float:
        """The median of the last 10 intervals [s]."""
        n = len(self.intervals)
        if n < 10:
            return math.nan
        s = sorted(self.intervals[i] for i in range(n - 10, n))
        return (s[4] + s[5]) / 2  # (np.median of 10 values, bit for bit, without the array)

    @property
    def interval_s(self) -> float:
        return self._median


@dataclass
class _Odometer:
    """The signed distance the applied wheel speeds integrate (trapezoids; an interval over 1 s is a gap and
    adds nothing), and the wheel's white noise at low speed from the data: ``1.4826 x`` the median absolute
    second difference of consecutive samples (a steady acceleration cancels in it) over ``sqrt(6)``, from the
    last 200 triples all below ``slow_mps`` (the speeds the frozen-GNSS check needs it at; in driving, the
    dynamics would dominate it); the distance's noise over ``n`` samples is that times the median interval
    times ``sqrt(n)``. Unknown (infinite) before 10 such triples."""

    distance_m: float = 0.0
    n: int = 0
    last_t: float = -math.inf
    last_v: float = math.nan
    prev_v: float = math.nan
    d2: deque = field(default_factory=lambda: deque(maxlen=200))
    dts: deque = field(default_factory=lambda: deque(maxlen=200))

    def add(self, t: float, speed_mps: float, slow_mps: float) -> None:
        if not (math.isfinite(speed_mps) and t > self.last_t):
            return
        dt = t - self.last_t
        if dt <= 1.0:
            self.distance_m += 0.5 * (speed_mps + self.last_v) * dt
            self.n += 1
            self.dts.append(dt)
            if math.isfinite(self.prev_v) and max(abs(speed_mps), abs(self.last_v), abs(self.prev_v)) < slow_mps:
                self.d2.append(abs(speed_mps - 2.0 * self.last_v + self.prev_v))
            self.prev_v = self.last_v
        else:
            self.prev_v = math.nan
        self.last_t, self.last_v = t, float(speed_mps)

    def at(self, t: float) -> float:
        """The distance at ``t`` (after the last sample: carried on at its speed) [m]."""
        return self.distance_m + self.last_v * max(t - self.last_t, 0.0)

    def noise_m(self, n: int) -> float:
        """The 1-sigma of a distance over ``n`` samples from the wheel's white noise [m]."""
        if len(self.d2) < 10:
            return math.inf
        sigma = 1.4826 * float(np.median(self.d2)) / math.sqrt(6.0)
        return sigma * float(np.median(self.dts)) * math.sqrt(max(n, 1))


@dataclass
class _Track:
    """One sensor's explicit state, its recent update verdicts and NIS, and its checks' counters."""

    status: SensorStatus
    verdicts: deque
    nis: deque
    bad_since: float = math.nan  # the first of the current run of failing samples (frozen, stuck, inconsistent)
    good_since: float = math.nan  # the first of the current run of consistent samples while excluded
    last_value: tuple | None = None  # the last sample's value (GNSS position)
    odo_at: tuple | None = None  # the odometer (distance, samples) when that value was first reported
    clip: dict = field(default_factory=dict)  # (axis) -> (value, repeats) (IMU clipping)
    saturated_t: float = -math.inf  # last saturated sample [s]
    saturated_why: str = ""


class HealthMonitor:
    def __init__(self, cfg: HealthConfig, has_gnss: bool, other_sensors: tuple[str, ...] = (),
                 gnss_id: str = "gnss0") -> None:
        self.cfg = cfg
        self.has_gnss = has_gnss
        self.gnss_id = gnss_id
        self.rates: dict[str, _Rate] = {s: _Rate() for s in other_sensors}
        self.gnss_rate = _Rate()
        self.last_gnss_ok = -math.inf
        self.gnss_verdicts: deque = deque(maxlen=cfg.gnss_refused_window)
        self.stopped: str = ""  # why the estimator cannot go on (LOST from then)
        self.tracks: dict[str, _Track] = {}
        self.events: list[str] = []  # exclusions and re-admissions not yet in a health record
        self.event_log: list[tuple[float, str, SensorState, str]] = []  # every change of state: (t, name, state, why)
        self.warnings: dict[str, str] = {}  # observability warnings by topic
        self.gnss_speed: tuple[float, float] = (-math.inf, math.nan)  # (t, speed) of the last fix reporting one
        self.gnss_doppler: tuple[float, float] = (-math.inf, math.nan)  # ... the receiver's own (not a chord)
        self.imus = None  # the pre-processor's IMU set (session.imus.ImuSet): its units' states and mode
        self.drift_note = ""  # the expected drift of the aiding left when GNSS is lost (set by the session)
        self.odo = _Odometer()  # the applied wheel speeds integrated: the frozen-GNSS check's moving evidence

    # ------------------------------------------------------------------------------------- per sensor
    def _track(self, name: str) -> _Track:
        tr = self.tracks.get(name)
        if tr is None:
            w = self.cfg.sensor_window
            tr = self.tracks[name] = _Track(SensorStatus(name), deque(maxlen=w), deque(maxlen=w))
        return tr

    def sensor_state(self, name: str) -> SensorState:
        """The state set for ``name`` (``OK`` when never set); the soft checks' ``SUSPECT`` is in :meth:`assess`."""
        tr = self.tracks.get(name)
        return tr.status.state if tr is not None else SensorState.OK

    def sensor_status(self, name: str) -> SensorStatus:
        tr = self.tracks.get(name)
        return tr.status if tr is not None else SensorStatus(name)

    def excluded(self, name: str | None) -> bool:
        """Whether ``name``'s measurements must not be applied."""
        return name is not None and self.sensor_state(name) == SensorState.EXCLUDED

    def set_sensor(self, name: str, state: SensorState | str, reason: str, t: float) -> bool:
        """Set ``name``'s state (held until set again); returns whether it changed. A change to or from
        ``EXCLUDED`` is an event (a row of ``health.csv``)."""
        state = SensorState(state)
        tr = self._track(name)
        old = tr.status.state
        if old == state and (state == SensorState.OK or tr.status.reason == reason):
            return False
        tr.status = SensorStatus(name, state, reason if state != SensorState.OK else "", t)
        self.event_log.append((t, name, state, reason))
        if state == SensorState.EXCLUDED or old == SensorState.EXCLUDED:
            what = "EXCLUDED" if state == SensorState.EXCLUDED else ("re-admitted" if state == SensorState.OK
                                                                     else "re-admitted as SUSPECT")
            self.events.append(f"{name} {what}: {reason}" if reason else f"{name} {what}")
        return True

    def sensor_update(self, name: str, accepted: bool, nis: float, dof: int) -> None:
        """An update the estimator made (or refused) with ``name``'s measurement: the refused share and NIS trend."""
        tr = self._track(name)
        tr.verdicts.append(bool(accepted))
        if accepted and dof > 0 and math.isfinite(nis):
            tr.nis.append(nis / dof)

    def set_warning(self, topic: str, text: str | None) -> None:
        """An observability warning under ``topic`` (``None`` clears it)."""
        if text:
            self.warnings[topic] = text
        else:
            self.warnings.pop(topic, None)

    # ------------------------------------------------------------------------------------------ inputs
    def sensor_seen(self, name: str, t: float) -> None:
        r = self.rates.get(name)
        if r is not None:
            r.seen(t, self._stale_after(r, self.cfg.sensor_stale_factor, self.cfg.sensor_stale_min_s))

    def gnss_seen(self, t: float) -> None:
        self.gnss_rate.seen(t, self._stale_after(self.gnss_rate, self.cfg.gnss_stale_factor, self.cfg.gnss_stale_min_s))

    def gnss_verdict(self, t: float, accepted: bool) -> None:
        self.gnss_verdicts.append(accepted)
        if accepted:
            self.last_gnss_ok = max(self.last_gnss_ok, t)

    def start(self, t: float) -> None:
        """The estimator started at ``t`` from a fix: count it as the last accepted one."""
        if self.has_gnss:
            self.last_gnss_ok = max(self.last_gnss_ok, t)

    # ------------------------------------------------------------------------------- value checks
    def reference_speed(self, t: float, estimate_mps: float) -> float:
        """The speed the checks compare against: the GNSS's reported speed when current (within 1 s and the
        GNSS not excluded), else the estimate's while a fix was accepted in the last 2 s, else NaN [m/s]."""
        vg = self.gnss_speed_now(t)
        if math.isfinite(vg):
            return vg
        if t - self.last_gnss_ok <= 2.0:  # the estimate's speed only while GNSS holds it
            return estimate_mps
        return math.nan  # no independent reference: the wheel is not checked

    def wheel_odometer(self, t: float, speed_mps: float) -> None:
        """A wheel speed as it arrives (every sample, while the wheel is not EXCLUDED): the odometer of the
        frozen-GNSS check."""
        self.odo.add(t, speed_mps, self.cfg.moving_speed_mps)

    def wheel_moved_m(self, t: float, since: tuple | None) -> tuple[float, float]:
        """(|distance| the odometer moved since ``since`` (distance, samples), the threshold it must pass to
        show motion: ``health.gnss_hold_distance_m`` or ``health.gnss_hold_sigmas`` of its noise, the larger);
        (NaN, NaN) when the wheel is not current (no sample in the last second)."""
        o = self.odo
        if since is None or not t - o.last_t <= 1.0:
            return math.nan, math.nan
        n = o.n - since[1]
        return abs(o.at(t) - since[0]), max(self.cfg.gnss_hold_distance_m, self.cfg.gnss_hold_sigmas * o.noise_m(n))

    def check_gnss(self, t: float, ne: tuple[float, float], speed_mps: float, moving_mps: float,
                   measured_speed: bool = True) -> str:
        """A fix arrived (position north/east [m], its reported speed, NaN when none; ``moving_mps``: the
        estimate's or the wheel's speed; ``measured_speed``: the speed is the receiver's, not a chord between
        fixes). Returns ``""`` to apply it, else why it must not be: a position
        repeated while moving is never applied, and after ``health.gnss_frozen_s`` the GNSS is EXCLUDED;
        the first different position re-admits it. Moving: ``moving_mps`` above ``health.moving_speed_mps``,
        or the wheel odometer moved more than its threshold (:meth:`wheel_moved_m`) since the position was
        first reported (a receiver's static hold repeats its position at a standstill, not after the wheels
        have turned that far)."""
        c, name = self.cfg, self.gnss_id
        tr = self._track(name)
        same = tr.last_value is not None and abs(ne[0] - tr.last_value[0]) < 1e-4 and abs(ne[1] - tr.last_value[1]) < 1e-4
        tr.last_value = ne
        if not same:
            tr.odo_at = (self.odo.at(t), self.odo.n) if t - self.odo.last_t <= 1.0 else None
            if math.isfinite(speed_mps):
                self.gnss_speed = (t, float(speed_mps))
                if measured_speed:
                    self.gnss_doppler = (t, float(speed_mps))
            tr.bad_since = math.nan
            if tr.status.state == SensorState.EXCLUDED and tr.status.reason.startswith("position frozen"):
                self.set_sensor(name, SensorState.OK, "position changes again", t)
            return ""
        moved, limit = self.wheel_moved_m(t, tr.odo_at)
        if not (moving_mps > c.moving_speed_mps or moved > limit):
            return ""  # a standstill can repeat a position
        if not math.isfinite(tr.bad_since):
            tr.bad_since = t
        held = t - tr.bad_since
        if held >= c.gnss_frozen_s and tr.status.state != SensorState.EXCLUDED:
            why = (f"while moving {moving_mps:.3g} m/s" if moving_mps > c.moving_speed_mps else
                   f"after the wheel moved {moved:.2g} m")
            self.set_sensor(name, SensorState.EXCLUDED, f"position frozen {held:.2g} s {why}", t)
        return "frozen"

    def gnss_speed_now(self, t: float, measured: bool = False) -> float:
        """The GNSS's reported speed when current (within 1 s, the GNSS not excluded), else NaN [m/s];
        ``measured``: the receiver's own speed only (not a chord between fixes)."""
        tg, vg = self.gnss_doppler if measured else self.gnss_speed
        return vg if t - tg <= 1.0 and math.isfinite(vg) and not self.excluded(self.gnss_id) else math.nan

    def check_wheel(self, name: str, t: float, speed_mps: float, ref_mps: float) -> str:
        """A wheel speed arrived; ``ref_mps``: :meth:`reference_speed`. Returns ``""`` to apply it, else why
        not: stuck at zero or inconsistent with the reference while moving; EXCLUDED after
        ``health.wheel_exclude_s`` of that, re-admitted after ``health.readmit_s`` consistent. Stuck: at most
        ``health.wheel_stuck_mps`` while the reference is above ``health.moving_speed_mps``, or while the
        GNSS's own reported speed is above ``health.wheel_stuck_gnss_mps`` (a measured speed: a car pulling
        away from a stop is seen well below 2 m/s)."""
        c = self.cfg
        tr = self._track(name)
        if not math.isfinite(ref_mps):
            return "excluded" if tr.status.state == SensorState.EXCLUDED else ""
        gnss_v = self.gnss_speed_now(t, measured=True)
        stuck = abs(speed_mps) <= c.wheel_stuck_mps and (ref_mps > c.moving_speed_mps or gnss_v > c.wheel_stuck_gnss_mps)
        off = abs(abs(speed_mps) - ref_mps) > max(c.wheel_inconsistent_mps, 0.2 * ref_mps)
        if stuck or off:
            tr.good_since = math.nan
            if not math.isfinite(tr.bad_since):
                tr.bad_since = t
            held = t - tr.bad_since
            if held >= c.wheel_exclude_s and tr.status.state != SensorState.EXCLUDED:
                why = (f"speed stuck at 0 for {held:.2g} s while moving {ref_mps:.3g} m/s" if stuck else
                       f"speed {speed_mps:.3g} m/s against {ref_mps:.3g} m/s for {held:.2g} s")
                self.set_sensor(name, SensorState.EXCLUDED, why, t)
            return "stuck" if stuck else "inconsistent"
        tr.bad_since = math.nan
        if tr.status.state == SensorState.EXCLUDED:
            if not math.isfinite(tr.good_since):
                tr.good_since = t
            if t - tr.good_since >= c.readmit_s:
                self.set_sensor(name, SensorState.OK, f"consistent with {ref_mps:.3g} m/s for {t - tr.good_since:.2g} s", t)
                return ""
            return "excluded"
        return ""

    def check_imu(self, name: str, t: float, accel, gyro) -> None:
        """An IMU sample: saturation (an axis at the declared range) and clipping (an axis above 2 g / 3 rad/s
        repeating the same value ``health.clip_repeats`` samples in a row) make it SUSPECT for 1 s."""
        c = self.cfg
        tr = self._track(name)
        a0, a1, a2, g0, g1, g2 = sample_floats(accel, gyro)
        if max(abs(a0), abs(a1), abs(a2)) <= 19.6 and max(abs(g0), abs(g1), abs(g2)) <= 3.0:
            if tr.clip:
                tr.clip.clear()  # nothing near a range: the common case, cheap
            return
        why = ""
        for k, (v, lim, big) in enumerate([(float(a), c.accel_saturation_mps2, 19.6) for a in accel]
                                          + [(float(w), c.gyro_saturation_radps, 3.0) for w in gyro]):
            av = abs(v)
            if av >= lim:
                why = f"{'accel' if k < 3 else 'gyro'} axis {k % 3} saturated ({v:.4g})"
            prev = tr.clip.get(k)
            if av > big and prev is not None and prev[0] == v:
                n = prev[1] + 1
                tr.clip[k] = (v, n)
                if n >= c.clip_repeats:
                    why = f"{'accel' if k < 3 else 'gyro'} axis {k % 3} clipped at {v:.4g} for {n} samples"
            else:
                tr.clip[k] = (v, 1)
        if why:
            tr.saturated_t, tr.saturated_why = t, why

    # ------------------------------------------------------------------------------------------ verdict
    def _stale_after(self, rate: _Rate, factor: float, minimum: float) -> float:
        iv = rate.interval_s
        return max(minimum, factor * iv) if math.isfinite(iv) else math.inf

    def _soft(self, t: float) -> dict[str, str]:
        """The soft checks' reasons by sensor (each makes an OK sensor SUSPECT)."""
        c = self.cfg
        out: dict[str, list[str]] = {}
        rates = dict(self.rates)
        if self.has_gnss:
            rates[self.gnss_id] = self.gnss_rate
        for name, r in rates.items():
            if not math.isfinite(r.last_t):
                continue
            fac, mn = ((c.gnss_stale_factor, c.gnss_stale_min_s) if r is self.gnss_rate
                       else (c.sensor_stale_factor, c.sensor_stale_min_s))
            if name != self.gnss_id and t - r.last_t > self._stale_after(r, fac, mn):
                out.setdefault(name, []).append(f"stale {t - r.last_t:.3g} s")
            elif t - r.gap_end <= c.gap_hold_s:
                out.setdefault(name, []).append(f"gap {r.gap_s:.3g} s")
            else:
                recent = r.recent_interval_s()
                if math.isfinite(recent) and r.interval_s > 0 and recent > c.rate_drop_factor * r.interval_s:
                    out.setdefault(name, []).append(f"rate {1 / recent:.3g} Hz of {1 / r.interval_s:.3g} Hz")
        for name, tr in self.tracks.items():
            n = len(tr.verdicts)
            refused = n - sum(tr.verdicts)
            if n >= 5 and refused > c.sensor_refused_share * n:
                out.setdefault(name, []).append(f"{refused}/{n} refused")
            if len(tr.nis) >= 5:
                m = float(np.mean(tr.nis))
                if m > c.sensor_nis_ratio:
                    out.setdefault(name, []).append(f"NIS/dof {m:.3g}")
            if t - tr.saturated_t <= 1.0:
                out.setdefault(name, []).append(tr.saturated_why)
        return {k: " + ".join(v) for k, v in out.items()}  # (no commas: health.csv is plain CSV)

    def sensors_now(self, t: float) -> tuple[SensorStatus, ...]:
        """Every sensor not OK at ``t``: its set state, or SUSPECT from the soft checks."""
        soft = self._soft(t)
        out = []
        for name in sorted(set(self.tracks) | set(soft)):
            st = self.sensor_status(name)
            if st.state == SensorState.EXCLUDED:
                out.append(st)
            elif st.state == SensorState.SUSPECT or name in soft:
                why = "; ".join(x for x in (st.reason, soft.get(name, "")) if x)
                out.append(SensorStatus(name, SensorState.SUSPECT, why, st.since))
        return tuple(out)

    def assess(self, t: float, sigma_h_m: float = math.nan) -> Health:
        c = self.cfg
        reasons: list[str] = []
        since = t - self.last_gnss_ok if self.has_gnss else math.nan
        sensors = self.sensors_now(t)
        events, self.events = tuple(self.events), []
        warnings = tuple(self.warnings[k] for k in sorted(self.warnings))
        extra = {"sensors": sensors, "events": events, "warnings": warnings}
        if self.stopped:
            return Health(t, HealthState.LOST, (self.stopped,), since, sigma_h_m, **extra)
        if math.isfinite(sigma_h_m) and sigma_h_m > c.lost_sigma_m:
            return Health(t, HealthState.LOST, (f"position sigma {sigma_h_m:.3g} m",), since, sigma_h_m, **extra)
        dead = False
        if not self.has_gnss:
            dead = True
            reasons.append("no gnss")
        elif since > self._stale_after(self.gnss_rate, c.gnss_stale_factor, c.gnss_stale_min_s):
            dead = True
            reasons.append(f"gnss stale {since:.3g} s")
        for name, r in self.rates.items():
            if math.isfinite(r.last_t) and t - r.last_t > self._stale_after(r, c.sensor_stale_factor, c.sensor_stale_min_s):
                reasons.append(f"{name} stale")
        if dead and self.drift_note:
            reasons.append(self.drift_note)
        if self.imus is not None:
            imu_r, imu_dead = health_reasons(self.imus)
            reasons += imu_r
            dead = dead or imu_dead
        refused = sum(1 for ok in self.gnss_verdicts if not ok)
        if self.has_gnss and len(self.gnss_verdicts) >= 3 and refused > c.gnss_refused_share * len(self.gnss_verdicts):
            reasons.append(f"gnss {refused}/{len(self.gnss_verdicts)} refused")
        for st in sensors:
            if st.state == SensorState.EXCLUDED:
                reasons.append(f"{st.name} excluded")
        if dead:
            state = HealthState.DEAD_RECKONING
        elif reasons:
            state = HealthState.DEGRADED
        else:
            state = HealthState.OK
        return Health(t, state, tuple(reasons), since, sigma_h_m, **extra)


_NUMBER = re.compile(r"\d[\d./e+-]*")


class HealthLog:
    """The rows of ``health.csv``: one at every change of state or reasons, and at least every
    ``health.row_interval_s``."""

    def __init__(self, row_interval_s: float) -> None:
        self.rows: list[Health] = []
        self.every = row_interval_s
        self._key: tuple | None = None

    def add(self, h: Health) -> None:
        key = (h.state, tuple(_NUMBER.sub("#", r) for r in h.reasons),  # "gnss stale 4.2 s" stays one row
               tuple((s.name, s.state, _NUMBER.sub("#", s.reason)) for s in h.sensors),
               tuple(_NUMBER.sub("#", w) for w in h.warnings))
        if key != self._key or h.events or h.t - self.rows[-1].t >= self.every:
            self.rows.append(h)
            self._key = key


class Observability:
    """Observability warnings (no IO), published through :meth:`HealthMonitor.set_warning`:

    - ``heading``: unobservable at standstill (speed below 0.5 m/s for 5 s), weak while driving straight
      (yaw under 5 deg over the last 20 s) when the GNSS reports no course, unobservable with neither GNSS nor
      an orientation sensor;
    - ``accel_bias``: the horizontal accelerometer bias is unobservable without attitude excitation (the
      heading changed less than 30 deg over the last 60 s: the bias cannot be told from a tilt);
    - ``scale``: a monocular VO's scale is unobservable with no metric aid current (GNSS, wheel speed,
      body velocity);
    - ``vertical``: the height is unobservable without altitude aiding (no GNSS altitude used).
    """

    _BIN_S = 1.0

    def __init__(self, monitor: HealthMonitor, *, has_vo: bool, wheel_id: str | None, has_orientation: bool,
                 use_altitude: bool, estimates_height: bool = True) -> None:
        self.m = monitor
        self.has_vo, self.wheel_id, self.has_orientation = has_vo, wheel_id, has_orientation
        self.use_altitude, self.estimates_height = use_altitude, estimates_height
        self.bins: deque = deque(maxlen=61)  # (bin start, yaw change in the bin [rad])
        self._bin_t = -math.inf
        self._yaw = 0.0
        self._last_imu = -math.inf
        self.still_since = math.nan
        self.gnss_course = False  # the GNSS reported a receiver course (not a chord)

    def imu(self, t: float, gyro, accel) -> None:
        if not math.isfinite(self._last_imu):
            self._last_imu = t
            self._bin_t = t
            return
        dt = t - self._last_imu
        self._last_imu = t
        if not 0 < dt < 1.0:
            return
        ax, ay, az, gx, gy, gz = sample_floats(accel, gyro)
        n = math.sqrt(ax * ax + ay * ay + az * az) or 1.0
        self._yaw += (gx * ax + gy * ay + gz * az) / n * dt  # about gravity
        if t - self._bin_t >= self._BIN_S:
            self.bins.append((self._bin_t, self._yaw))
            self._yaw = 0.0
            self._bin_t = t

    def gnss(self, has_receiver_course: bool) -> None:
        self.gnss_course = self.gnss_course or has_receiver_course

    def _turned(self, seconds: float) -> float | None:
        """|yaw change| over the last ``seconds`` [rad]; None before that much data."""
        if len(self.bins) * self._BIN_S < seconds:
            return None
        k = int(seconds / self._BIN_S)
        n = len(self.bins)  # (the last k bins, in order, without a copy of the deque)
        return abs(sum(y for _, y in islice(self.bins, max(n - k, 0) if k else 0, None)))

    def update(self, t: float, speed_mps: float) -> None:
        m = self.m
        gnss_ok = m.has_gnss and t - m.last_gnss_ok <= 2.0
        if math.isfinite(speed_mps) and speed_mps < 0.5:
            if not math.isfinite(self.still_since):
                self.still_since = t
        else:
            self.still_since = math.nan
        heading = None
        if not m.has_gnss and not self.has_orientation:
            heading = "heading unobservable: no GNSS and no orientation sensor (from the initial heading only)"
        elif math.isfinite(self.still_since) and t - self.still_since >= 5.0 and not self.has_orientation:
            heading = f"heading unobservable: standstill {t - self.still_since:.0f} s"
        else:
            turned = self._turned(20.0)
            if turned is not None and turned < math.radians(5) and not self.gnss_course and not self.has_orientation \
                    and math.isfinite(speed_mps) and speed_mps >= 0.5:
                heading = "heading weakly observable: straight driving without GNSS course"
        m.set_warning("heading", heading)
        turned = self._turned(60.0)
        m.set_warning("accel_bias", "accelerometer bias unobservable: heading changed "
                      f"{math.degrees(turned):.0f} deg in 60 s (no attitude excitation)"
                      if turned is not None and turned < math.radians(30) else None)
        metric = gnss_ok or (self.wheel_id is not None and not m.excluded(self.wheel_id))
        m.set_warning("scale", "monocular VO scale unobservable: no GNSS or wheel speed"
                      if self.has_vo and not metric else None)
        m.set_warning("vertical", None if self.use_altitude and gnss_ok else
                      ("vertical unobservable: no altitude aiding (height held)" if self.estimates_height else
                       "vertical not estimated: the EKF holds the initial height"))
