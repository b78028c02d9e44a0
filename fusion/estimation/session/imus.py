"""Several IMUs as one (no IO): the virtual IMU, its fault detection and isolation, and the wheel-speed
fallback when no IMU is left. Part of the streaming pre-processor, so every estimator gets the same stream.

Design (``docs/faults.md``, "Redundant IMU"):

- **One virtual IMU at the primary's position** (the body origin of the estimators). Each other unit is
  rotated into the primary's axes and moved there by the rigid-body relation
  ``f_0 = f_r - dw/dt x r - w x (w x r)`` (``r`` its position relative to the primary, ``dw/dt`` from its
  gyro over the last ~0.1 s), interpolated to the primary's stamps, and averaged with inverse-variance weights
  from each unit's declared noise density. The estimators keep one IMU model and one bias state; the units'
  bias difference ``d = E[f_1 - f_0]`` is learnt while they agree, so the stream stays continuous when a unit
  drops out (the other alone is shifted by its weight times ``d``).
- **Consistency test**: on windows of ``window_s``, the window mean of ``f_1 - f_0 - d`` (and of the gyro
  difference) against chi-square with 3 dof, its sigma the white noise of both units (``density^2 x rate``
  each, over the window's samples) plus ``*_floor``.
- **Isolation**: a unit repeating the same six values ``stuck_samples`` times is stuck; one silent for
  ``dropout_s`` is lost. After a disagreement the unit whose horizontal specific force moved away from the
  wheel-speed kinematics (``[dv/dt, v w_z]`` against its own trend before the disagreement) is excluded,
  decided ``isolate_after_s`` after the first failed window. Without wheel speed the disagreement cannot be
  attributed: both units become SUSPECT and the virtual IMU goes on.
- **Spike screening** (:class:`SpikeScreen`), per unit and before anything else: a sample whose jump from
  the last good one is beyond ``k_sigma`` robust sigmas of the recent sample-to-sample changes (their median
  absolute deviation, floored by the unit's declared white noise) is replaced by the last good sample and the
  unit is SUSPECT for ``hold_s``; a run of flagged samples longer than ``max_spike_s`` is a level change and
  is taken. Samples that are not flagged pass unchanged (bit for bit).
- **Fallback**: with no unit usable for ``dropout_s``, IMU samples are synthesised from the wheel speed
  (``dv/dt``), the yaw rate from the per-wheel speeds (their difference's factor learnt against the gyro
  while an IMU was healthy), and the gravity direction and biases seen last. Without a yaw rate the heading
  is held.
"""

from __future__ import annotations

import math
from bisect import bisect_left, insort
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from fusion.config import ImuRedundancyConfig, ImuScreenConfig
from fusion.estimation.models import chi2_gate

OK, SUSPECT, EXCLUDED = "OK", "SUSPECT", "EXCLUDED"


def sample_floats(accel, gyro) -> list[float]:
    """An IMU sample's six numbers (accel, gyro) as Python floats: ``tolist`` of numpy arrays (the same floats
    as ``float(a[i])``, without a numpy scalar each), else ``float`` of each element."""
    if type(accel) is np.ndarray and type(gyro) is np.ndarray:
        return accel.tolist() + gyro.tolist()
    return [*map(float, accel), *map(float, gyro)]


@dataclass
class ImuUnitSpec:
    """One IMU as the dataset declares it: its pose relative to the primary and its white-noise densities."""

    sensor_id: str
    R: np.ndarray = field(default_factory=lambda: np.eye(3))  # primary_R_unit
    r_m: np.ndarray = field(default_factory=lambda: np.zeros(3))  # unit position relative to the primary [m]
    accel_nd: float = 2.0e-3  # [m/s^2/sqrt(Hz)]
    gyro_nd: float = 1.7e-4  # [rad/s/sqrt(Hz)]


@dataclass
class ImuStatus:
    """What the health monitor reports for one unit."""

    sensor_id: str
    state: str = OK
    reason: str = ""
    since_t: float = math.nan


class SpikeScreen:
    """Causal spike screening of one IMU unit's raw samples (accelerometer and gyroscope, six axes).

    The scale of each axis is robust and from the data: ``1.4826 x`` the median absolute sample-to-sample
    change over the last ``window_s`` (vehicle dynamics, vibration and noise as they are now), combined with
    the change the declared white noise alone gives (``sqrt(2) x density x sqrt(rate)``, a floor when the
    recent changes are quantised to zero). A sample further than ``k_sigma`` of it from the last good sample
    on any axis is flagged and replaced by that sample (zero-order hold). Only unflagged changes enter the
    scale, so a spike does not widen its own test. A run of flagged samples longer than ``max_spike_s`` is no
    spike but a level change: the sample is taken and the scale is learnt again from there. After a gap in
    the samples (more than 5 mean intervals) the last good sample is stale: the test is armed again."""

    def __init__(self, cfg: ImuScreenConfig, accel_nd: float, gyro_nd: float) -> None:
        self.cfg = cfg
        self.nd = np.array([accel_nd] * 3 + [gyro_nd] * 3, float)
        self._floor2 = [2.0 * (float(v) * float(v)) for v in self.nd]  # 2 nd^2 per axis (times the rate)
        self.good = None  # the last good sample (six numbers, as given)
        self._good_f: tuple | None = None  # ... as floats
        self.last_t = -math.inf  # the newest sample's time (flagged or not)
        self.hist: deque = deque()  # (t, |change| (six floats)) of the unflagged samples in the window
        self._sorted: list[list[float]] = [[] for _ in range(6)]  # the window's |changes| per axis, sorted
        self._sorted_ok = True  # _sorted holds the window (kept only while the medians are in use: see check)
        self._quiet_n = 0  # samples in a row the test passed without the medians
        # k_sigma x sqrt(2 nd^2) per axis, less a margin for the rounding: times sqrt(rate), the change below
        # which a jump is no spike whatever the medians are
        self._quiet_k = [cfg.k_sigma * math.sqrt(f2) * (1.0 - 1e-9) for f2 in self._floor2]
        self.run_t0 = math.nan  # the first flagged sample of the current run
        self.flagged = 0  # samples replaced, in total
        self.last_flag_t = -math.inf
        self.reason = ""  # why the newest sample was flagged ("" = not flagged)

    def _clear(self) -> None:
        self.hist.clear()
        self._sorted = [[] for _ in range(6)]
        self._sorted_ok = True
        self._quiet_n = 0

    def _median(self) -> list[float]:
        """Per axis, the median of the window's |changes| (what ``np.median(axis=0)`` gives, bit for bit: the
        middle value, or the mean ``(a + b) / 2`` of the middle two), from the sorted lists kept as the window
        moves instead of a sort of the whole window at every sample. Most samples pass the test without the
        medians: after a window of those the lists are dropped, and sorted again from the window when next
        needed."""
        if not self._sorted_ok:  # (built again from the window when the medians are needed after a quiet run)
            self._sorted = [sorted(v[i] for _, v in self.hist) for i in range(6)]
            self._sorted_ok = True
        n = len(self.hist)
        m = n // 2
        if n % 2:
            return [s[m] for s in self._sorted]
        return [(s[m - 1] + s[m]) / 2.0 for s in self._sorted]

    def check(self, t: float, x):
        """The sample to use at ``t`` (six numbers: accel, gyro): ``x`` itself, or the last good sample when
        ``x`` is a spike. Per sample in Python floats, numerically what the numpy form of the test gives."""
        self.reason = ""
        c = self.cfg
        if not c.enabled:
            return x
        h = self.hist
        last_t, self.last_t = self.last_t, t
        if len(h) >= 2 and t - last_t > 5.0 * (h[-1][0] - h[0][0]) / (len(h) - 1):
            self._clear()  # after a gap the last good sample is stale: armed again from here
            self.good = None
            self.run_t0 = math.nan
        xf = x if type(x) is tuple else tuple(map(float, x))  # (the IMU set's unit gives floats already)
        isf = math.isfinite
        finite = isf(xf[0]) and isf(xf[1]) and isf(xf[2]) and isf(xf[3]) and isf(xf[4]) and isf(xf[5])
        if self.good is None or not finite:
            if finite:
                self.good, self._good_f = x, xf
            return x
        g = self._good_f
        d = (abs(xf[0] - g[0]), abs(xf[1] - g[1]), abs(xf[2] - g[2]), abs(xf[3] - g[3]), abs(xf[4] - g[4]),
             abs(xf[5] - g[5]))
        lo = t - c.window_s
        if self._sorted_ok:
            srt = self._sorted
            while h and h[0][0] < lo:
                _, old = h.popleft()
                for s, v in zip(srt, old):
                    del s[bisect_left(s, v)]
        else:
            while h and h[0][0] < lo:
                h.popleft()
        k = c.k_sigma
        if len(h) >= 10 and h[-1][0] - h[0][0] >= 0.5 * c.window_s:
            rate = (len(h) - 1) / (h[-1][0] - h[0][0])
            # the scale is never below the declared white noise's share sqrt(f2 x rate): a jump within k_sigma of
            # that on every axis is no spike whatever the median is (the margin covers the rounding), so the
            # median and the ratios are skipped for it (the same decisions as without the shortcut)
            sr = math.sqrt(rate)
            q = self._quiet_k
            if d[0] < q[0] * sr and d[1] < q[1] * sr and d[2] < q[2] * sr and d[3] < q[3] * sr \
                    and d[4] < q[4] * sr and d[5] < q[5] * sr:
                ratio = ()
                self._quiet_n += 1
                if self._quiet_n > len(h) and self._sorted_ok:  # the medians unused for a whole window: the
                    self._sorted_ok = False  # sorted lists are no longer kept (built again when needed)
                    self._sorted = []
            else:
                self._quiet_n = 0
                ratio = [di / si if si else (math.nan if di == 0.0 else math.inf) for di, si in
                         zip(d, [math.sqrt((1.4826 * m) * (1.4826 * m) + f2 * rate)
                                 for m, f2 in zip(self._median(), self._floor2)])]
            if ratio and (ratio[0] > k or ratio[1] > k or ratio[2] > k or ratio[3] > k or ratio[4] > k
                          or ratio[5] > k):
                if not math.isfinite(self.run_t0):
                    self.run_t0 = t
                if t - self.run_t0 <= c.max_spike_s:
                    nan = [j for j, r in enumerate(ratio) if r != r]  # (numpy's argmax: the first NaN)
                    i = nan[0] if nan else ratio.index(max(ratio))
                    axis = ("accel x", "accel y", "accel z", "gyro x", "gyro y", "gyro z")[i]
                    unit = "m/s^2" if i < 3 else "rad/s"
                    self.reason = (f"spike: {axis} jumped {d[i]:.3g} {unit} = {ratio[i]:.0f} robust sigmas "
                                   f"(k_sigma {c.k_sigma:g}); held")
                    self.flagged += 1
                    self.last_flag_t = t
                    return self.good
                self._clear()  # a level change, not a spike: taken, and the scale learnt again from here
                self.run_t0 = math.nan
                self.good, self._good_f = x, xf
                return x
        self.run_t0 = math.nan
        h.append((t, d))
        if self._sorted_ok:
            for s, v in zip(self._sorted, d):
                insort(s, v)
        self.good, self._good_f = x, xf
        return x


class _Unit:
    def __init__(self, spec: ImuUnitSpec, screen: ImuScreenConfig | None = None) -> None:
        self.spec = spec
        self.screen = SpikeScreen(screen or ImuScreenConfig(), spec.accel_nd, spec.gyro_nd)
        self.spike_reported = False  # the unit is SUSPECT for a spike (until screen.hold_s after the last)
        self.hist: deque = deque(maxlen=64)  # (t, f at the primary's position, gyro), primary axes
        self.queue: deque = deque()  # samples not yet emitted (the reference unit's timeline)
        self.last_t = -math.inf
        self.last_raw: tuple | None = None
        self.repeats = 0
        self.status = ImuStatus(spec.sensor_id)
        self.consistent_since = math.nan
        self.dt = math.nan  # median-ish sample interval [s]
        self._plain = bool(np.array_equal(spec.R, np.eye(3)) and not np.any(spec.r_m))  # the primary's own axes

    @property
    def usable(self) -> bool:
        return self.status.state != EXCLUDED

    def add(self, t: float, acc, gyr) -> tuple[float, np.ndarray, np.ndarray] | None:
        raw = (*acc, *gyr)
        self.repeats = self.repeats + 1 if raw == self.last_raw else 0
        self.last_raw = raw
        if t <= self.last_t:
            return None
        if math.isfinite(self.last_t):
            d = t - self.last_t
            self.dt = d if not math.isfinite(self.dt) else 0.95 * self.dt + 0.05 * d
        self.last_t = t
        y = self.screen.check(t, tuple(map(float, raw)))  # (a spike: the last good sample instead)
        s = self.spec
        if self._plain and all(map(math.isfinite, y)):
            # the primary itself (R = I, r = 0): R @ v is v, with -0.0 as +0.0 (the product's sum starts at
            # +0.0); taken without the two matrix products (a non-finite value spreads through them: below)
            aw = np.array((y[0] + 0.0, y[1] + 0.0, y[2] + 0.0, y[3] + 0.0, y[4] + 0.0, y[5] + 0.0))
            a, w = aw[:3], aw[3:]  # (views of one array: nothing downstream writes into a sample)
            x = (t, a, w)
            self.hist.append(x)
            return x
        a = s.R @ np.array(y[:3], float)
        w = s.R @ np.array(y[3:], float)
        if np.any(s.r_m):
            dw = np.zeros(3)
            for tk, _, wk in reversed(self.hist):  # the gyro about 0.1 s back: dw/dt with little noise
                if t - tk >= 0.1 - 1e-9:
                    dw = (w - wk) / (t - tk)
                    break
            r = s.r_m
            a = a - np.cross(dw, r) - np.cross(w, np.cross(w, r))
        x = (t, a, w)
        self.hist.append(x)
        return x

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray] | None:
        """Linear interpolation of (f, w) at ``t`` between two samples of the history (or the one at t)."""
        h = self.hist
        if not h or h[-1][0] < t - 1e-9:
            return None
        for k in range(len(h) - 1, -1, -1):
            if h[k][0] <= t + 1e-9:
                t0, a0, w0 = h[k]
                if abs(t0 - t) <= 1e-9 or k == len(h) - 1:
                    return a0, w0
                t1, a1, w1 = h[k + 1]
                u = (t - t0) / (t1 - t0)
                return a0 + u * (a1 - a0), w0 + u * (w1 - w0)
        return None


class _Window:
    """Sums over one consistency window."""

    def __init__(self, t0: float) -> None:
        self.t0 = t0
        self.n = 0
        self.da = np.zeros(3)
        self.dg = np.zeros(3)
        self.a = {}  # unit id -> sum of f
        self.g = {}
        self.v0 = math.nan  # wheel speed at the window start

    def add(self, vals: dict, ref: str, other: str) -> None:
        a0, g0 = vals[ref]
        a1, g1 = vals[other]
        self.n += 1
        self.da += a1 - a0
        self.dg += g1 - g0
        for k, (a, g) in vals.items():
            self.a[k] = self.a.get(k, 0.0) + a
            self.g[k] = self.g.get(k, 0.0) + g


class ImuSet:
    """The IMUs of a session: push their samples (and the wheel speeds, and a clock tick for every other
    record); get the virtual IMU's samples ``(t, accel, gyro, synthetic)``, in time order."""

    def __init__(self, units: list[ImuUnitSpec], cfg: ImuRedundancyConfig,
                 screen: ImuScreenConfig | None = None) -> None:
        self.cfg = cfg
        self.screen_cfg = screen or ImuScreenConfig()
        self.units = [_Unit(u, self.screen_cfg) for u in units]
        self.by_id = {u.spec.sensor_id: u for u in self.units}
        self.gate = chi2_gate(cfg.probability, 3)
        self.now = -math.inf
        self.last_out_t = -math.inf
        self.first_out_t = math.inf  # the first sample emitted: the fallback bridges gaps only after the IMU ran
        self.events: list[tuple[float, str, str, str]] = []  # (t, sensor, state, reason): the log
        self.notes: list[str] = []
        w = np.array([1.0 / max(u.spec.accel_nd, 1e-12) ** 2 for u in self.units])
        wg = np.array([1.0 / max(u.spec.gyro_nd, 1e-12) ** 2 for u in self.units])
        self.wa, self.wg = w / w.sum(), wg / wg.sum()
        self._one = len(self.units) == 1 and self.wa[0] == 1.0 and self.wg[0] == 1.0  # one unit, weight 1
        # learnt difference of unit k against unit 0 (primary): bias differences
        self.d_acc = [np.zeros(3) for _ in self.units]
        self.d_gyr = [np.zeros(3) for _ in self.units]
        self.n_learn = 0
        self.t_first = math.nan
        self.win: _Window | None = None
        self.win_hist: deque = deque(maxlen=40)  # (t0, t1, {id: horizontal residual against the wheel}) per window
        self.alarm_t = math.nan  # first failed window's start
        self.alarm_windows: list = []
        # wheel state
        self.wheel: deque = deque(maxlen=200)  # (t, speed, yaw-rate difference dw or nan)
        self._wheel_sorted = True  # the wheel samples came in time order (the slope scans back from the newest)
        self.k_sums = np.zeros(3)  # sum w*dw, dw^2, w^2 (yaw rate against the wheel speed difference)
        self.g_body = None  # EMA of f - kinematics: gravity (and the bias) in body axes
        self.b_gyr = np.zeros(3)  # EMA of gyro - [0, 0, wheel yaw rate]
        self.fallback_since = math.nan
        self.fallback_reason = ""
        self.expected_drift = "the wheel scale error (sensors.wheel.scale_sigma) of the distance plus the heading error"
        self._last_out: tuple | None = None

    # ------------------------------------------------------------------------------------------ input
    def push(self, sensor_id: str, t: float, acc, gyr) -> list[tuple[float, np.ndarray, np.ndarray]]:
        u = self.by_id.get(sensor_id)
        if u is None:
            return []
        out = self._tick(t)
        x = u.add(t, acc, gyr)
        if u.screen.reason and u.status.state == OK and not u.spike_reported:
            u.spike_reported = True  # the monitor's state only: the unit stays in the fusion, its spike held
            self.events.append((t, u.spec.sensor_id, SUSPECT, u.screen.reason))
        if len(self.units) > 1 and u.repeats + 1 >= self.cfg.stuck_samples and u.status.state != EXCLUDED:
            self._set(u, EXCLUDED, f"stuck: {u.repeats + 1} identical samples", t)
        elif u.status.state == EXCLUDED and u.status.reason.startswith("no samples") and x is not None:
            self._set(u, OK, "samples again", t)  # a lost unit is back
        if x is not None and u.usable:
            u.queue.append(x)
        elif x is not None and u.status.reason.startswith("stuck") and u.repeats == 0:
            u.consistent_since = math.nan  # moving again: it must agree for readmit_s before it returns
            self._set(u, SUSPECT, "not stuck any more, on trial", t)
            u.queue.append(x)
        return out + self._emit() if out else self._emit()

    def wheel_speed(self, t: float, speed: float, wheels=None) -> list[tuple[float, np.ndarray, np.ndarray]]:
        dw = math.nan
        if wheels is not None:
            w = np.asarray(wheels, float)
            if w.shape == (4,) and np.all(np.isfinite(w)):
                dw = 0.5 * ((w[1] - w[0]) + (w[3] - w[2]))  # right minus left, front and rear axles
        if self.wheel and t < self.wheel[-1][0]:
            self._wheel_sorted = False
        self.wheel.append((t, float(speed), dw))
        return self._tick(t)

    def tick(self, t: float) -> list[tuple[float, np.ndarray, np.ndarray]]:
        """Another record at ``t``: time has moved on (a silent IMU is found out, the fallback runs)."""
        return self._tick(t)

    # ------------------------------------------------------------------------------------------ status
    def statuses(self) -> list[ImuStatus]:
        return [u.status for u in self.units]

    @property
    def dead_reckoning(self) -> bool:
        return math.isfinite(self.fallback_since)

    def mode(self) -> str:
        use = [u.spec.sensor_id for u in self.units if u.status.state != EXCLUDED]
        if self.dead_reckoning:
            return "dead_reckoning"
        return "+".join(use) if use else "none"

    # ------------------------------------------------------------------------------------------ internals
    def _set(self, u: _Unit, state: str, reason: str, t: float) -> None:
        if u.status.state == state and u.status.reason == reason:
            return
        u.status = ImuStatus(u.spec.sensor_id, state, reason, t)
        self.events.append((t, u.spec.sensor_id, state, reason))
        if state == EXCLUDED:
            u.queue.clear()
            u.consistent_since = math.nan

    def _tick(self, t: float) -> list:
        if t > self.now:
            self.now = t
        c = self.cfg
        lost = c.dropout_s if len(self.units) > 1 else c.fallback_after_s
        for u in self.units:
            if u.spike_reported and self.now - u.screen.last_flag_t > self.screen_cfg.hold_s:
                u.spike_reported = False
                if u.status.state == OK:
                    self.events.append((self.now, u.spec.sensor_id, OK,
                                        f"no spike for {self.screen_cfg.hold_s:g} s ({u.screen.flagged} samples held)"))
            if u.status.state != EXCLUDED and math.isfinite(u.last_t) and self.now - u.last_t > lost:
                self._set(u, EXCLUDED, f"no samples for more than {lost:g} s", self.now)
        out = self._emit()
        if c.fallback and self._last_out is not None \
                and (self.dead_reckoning or self.now - self.last_out_t > c.fallback_after_s) \
                and self.last_out_t - self.first_out_t >= c.fallback_after_s \
                and not any(u.usable and u.queue for u in self.units):
            out += self._synthesise(self.now)
        return out

    def _reference(self) -> _Unit | None:
        for u in self.units:
            if u.status.state == OK:
                return u
        for u in self.units:
            if u.usable:
                return u
        return None

    def _emit(self) -> list:
        if len(self.units) == 1:
            return self._emit_one()
        out = []
        c = self.cfg
        while True:
            ref = self._reference()
            if ref is None or not ref.queue:
                return out
            t, a_ref, g_ref = ref.queue[0]
            if t <= self.last_out_t + 1e-9:
                ref.queue.popleft()
                continue
            others = [u for u in self.units if u is not ref]
            vals = {ref.spec.sensor_id: (a_ref, g_ref)}
            waiting = False
            for o in others:  # excluded units too: they are compared (to be re-admitted), not fused
                v = o.at(t)
                if v is None:
                    if o.usable and self.now - t < c.wait_s and self.now - o.last_t <= c.dropout_s:
                        waiting = True
                    continue
                vals[o.spec.sensor_id] = v
            if waiting:
                return out
            ref.queue.popleft()
            for o in others:  # the other units' queued samples up to t are covered by the interpolation
                while o.queue and o.queue[0][0] <= t + 1e-9:
                    o.queue.popleft()
            self._consistency(t, vals)
            out.append(self._fuse(t, vals))

    def _emit_one(self) -> list:
        """:meth:`_emit` with one unit (nothing to wait for or compare): its queued samples, in order."""
        u = self.units[0]
        q = u.queue
        if not q or not u.usable:
            return []
        out = []
        while q:
            t, a, g = q.popleft()
            if t <= self.last_out_t + 1e-9:
                continue
            out.append(self._fuse(t, {u.spec.sensor_id: (a, g)}))
        return out

    def _fuse(self, t: float, vals: dict):
        if self._one and self.units[0].status.state == OK:
            # one unit: the weighted sum below is 0 + 1 (a - 0), / 1, + 1 x 0, i.e. a with -0.0 as +0.0 (which
            # the primary's own axes already are: _Unit.add)
            u = self.units[0]
            a, g = vals[u.spec.sensor_id]
            return self._fused(t, a, g) if u._plain else self._fused(t, a + 0.0, g + 0.0)
        acc, gyr = np.zeros(3), np.zeros(3)
        wa = wg = 0.0
        for k, u in enumerate(self.units):
            sid = u.spec.sensor_id
            if sid not in vals or u.status.state != OK and not (u.status.state == SUSPECT and
                                                                   u.status.reason.startswith("disagree")):
                continue
            a, g = vals[sid]
            # on the primary's bias: f_k - d_k
            acc += self.wa[k] * (a - self.d_acc[k])
            gyr += self.wg[k] * (g - self.d_gyr[k])
            wa += self.wa[k]
            wg += self.wg[k]
        if wa == 0.0:  # only a unit on trial: use it rather than nothing
            sid, (a, g) = next(iter(vals.items()))
            k = [u.spec.sensor_id for u in self.units].index(sid)
            acc, gyr, wa, wg = a - self.d_acc[k], g - self.d_gyr[k], 1.0, 1.0
        acc, gyr = acc / wa, gyr / wg
        # back onto the weighted mean bias: the fused stream is continuous whichever units are in it
        acc = acc + sum(self.wa[k] * self.d_acc[k] for k in range(len(self.units)))
        gyr = gyr + sum(self.wg[k] * self.d_gyr[k] for k in range(len(self.units)))
        return self._fused(t, acc, gyr)

    def _fused(self, t: float, acc: np.ndarray, gyr: np.ndarray):
        self._learn_fallback(t, acc, gyr)
        self.first_out_t = min(self.first_out_t, t)
        self.last_out_t = t
        self._last_out = (t, acc, gyr)
        if self.dead_reckoning:
            self.notes.append(f"t={t:.2f}: IMU back after {t - self.fallback_since:.3g} s of wheel-speed dead reckoning")
            self.fallback_since = math.nan
        return t, acc, gyr, False

    # ---------------------------------------------------------------------------------- consistency
    def _consistency(self, t: float, vals: dict) -> None:
        if len(self.units) < 2:
            return
        c = self.cfg
        p = self.units[0]
        if not math.isfinite(self.t_first):
            self.t_first = t
        for k, u in enumerate(self.units[1:2], start=1):  # the test compares two units
            if p.spec.sensor_id not in vals or u.spec.sensor_id not in vals:
                continue
            if self.win is None:
                self.win = _Window(t)
                self.win.v0 = self._speed_at(t)
            w = self.win
            w.add(vals, p.spec.sensor_id, u.spec.sensor_id)
            if t - w.t0 < c.window_s - 1e-9:
                return
            self.win = None
            n = w.n
            ma, mg = w.da / n, w.dg / n
            learning = t - self.t_first < c.learn_s
            rate = 1.0 / p.dt if math.isfinite(p.dt) and p.dt > 0 else 100.0
            sa2 = (p.spec.accel_nd ** 2 + u.spec.accel_nd ** 2) * rate / n + c.accel_floor_mps2 ** 2
            sg2 = (p.spec.gyro_nd ** 2 + u.spec.gyro_nd ** 2) * rate / n + c.gyro_floor_radps ** 2
            ra, rg = ma - self.d_acc[k], mg - self.d_gyr[k]
            chi_a, chi_g = float(ra @ ra / sa2), float(rg @ rg / sg2)
            resid = self._wheel_residuals(w, t)
            self.win_hist.append((w.t0, t, resid))
            if learning:
                self.n_learn += 1
                f = 1.0 / self.n_learn
                self.d_acc[k] = self.d_acc[k] + f * (ma - self.d_acc[k])
                self.d_gyr[k] = self.d_gyr[k] + f * (mg - self.d_gyr[k])
                return
            ok = chi_a <= self.gate and chi_g <= self.gate
            if ok:
                f = min(1.0, (t - w.t0) / c.difference_tau_s)
                if all(x.status.state == OK for x in (p, u)):
                    self.d_acc[k] = self.d_acc[k] + f * (ma - self.d_acc[k])
                    self.d_gyr[k] = self.d_gyr[k] + f * (mg - self.d_gyr[k])
                self.alarm_t = math.nan
                self.alarm_windows = []
                for x in (p, u):
                    if x.status.state in (SUSPECT, EXCLUDED) and not x.status.reason.startswith("no samples"):
                        if not math.isfinite(x.consistent_since):
                            x.consistent_since = w.t0
                        elif t - x.consistent_since >= c.readmit_s and x.repeats == 0:
                            self._set(x, OK, f"consistent again for {c.readmit_s:g} s", t)
                continue
            what = (f"accelerometer chi2 {chi_a:.3g}" if chi_a > self.gate else "") + \
                   (" " if chi_a > self.gate and chi_g > self.gate else "") + \
                   (f"gyroscope chi2 {chi_g:.3g}" if chi_g > self.gate else "")
            for x in (p, u):
                x.consistent_since = math.nan
            if p.status.state == EXCLUDED or u.status.state == EXCLUDED:
                continue  # already isolated: the excluded one stays out
            if not math.isfinite(self.alarm_t):
                self.alarm_t = w.t0
                for x in (p, u):
                    self._set(x, SUSPECT, f"disagree: {p.spec.sensor_id} vs {u.spec.sensor_id} {what}", t)
            self.alarm_windows.append(resid)
            if t - self.alarm_t >= c.isolate_after_s:
                self._isolate(p, u, t, what)

    def _speed_at(self, t: float, span: float = 0.2) -> float:
        """Wheel speed at ``t``: the least-squares line through the samples of the last ``span`` before t,
        evaluated at t (causal; about 0.6x the noise of one sample)."""
        wh = self.wheel
        if not wh or t - wh[-1][0] > 0.5:
            return math.nan
        pts = [(tt, v) for (tt, v, _) in wh if t - span <= tt <= t + 1e-9]
        if len(pts) < 3:
            return float(wh[-1][1]) if len(pts) else math.nan
        a = np.array(pts)
        tm = a[:, 0].mean()
        dt = a[:, 0] - tm
        d = float(dt @ dt)
        slope = float(dt @ (a[:, 1] - a[:, 1].mean()) / d) if d > 0 else 0.0
        return float(a[:, 1].mean() + slope * (t - tm))

    def _wheel_residuals(self, w: _Window, t1: float) -> dict:
        """Each unit's window-mean horizontal specific force minus the wheel kinematics ``[dv/dt, v w_z]``."""
        v1 = self._speed_at(t1)
        if not (math.isfinite(w.v0) and math.isfinite(v1)) or t1 <= w.t0:
            return {}
        dvdt = (v1 - w.v0) / (t1 - w.t0)
        vm = 0.5 * (w.v0 + v1)
        out = {}
        for sid, a in w.a.items():
            am, gm = a / w.n, w.g[sid] / w.n
            out[sid] = np.array([am[0] - dvdt, am[1] - vm * gm[2]])
        return out

    def _isolate(self, p: _Unit, u: _Unit, t: float, what: str) -> None:
        """Which unit moved away from the wheel kinematics: its residual after the alarm against before."""
        before = [r for (t0, t1, r) in self.win_hist if t1 <= self.alarm_t + 1e-9 and t1 > self.alarm_t - 1.5 and r]
        after = [r for r in self.alarm_windows if r]
        ids = (p.spec.sensor_id, u.spec.sensor_id)
        if len(before) < 3 or not after or not all(i in r for r in before + after for i in ids):
            if "not isolated" not in p.status.reason:
                for x in (p, u):
                    self._set(x, SUSPECT, f"disagree: {ids[0]} vs {ids[1]} {what}; not isolated (no wheel speed)", t)
            return
        move = {}
        for i in ids:
            b = np.mean([r[i] for r in before], axis=0)
            a = np.mean([r[i] for r in after], axis=0)
            move[i] = float(np.linalg.norm(a - b))
        bad, good = (ids[0], ids[1]) if move[ids[0]] > move[ids[1]] else (ids[1], ids[0])
        if move[bad] < 2.0 * move[good]:
            if "not isolated" not in p.status.reason:
                for x in (p, u):
                    self._set(x, SUSPECT, f"disagree: {ids[0]} vs {ids[1]} {what}; not isolated "
                              f"(wheel evidence {move[ids[0]]:.3g} vs {move[ids[1]]:.3g} m/s^2)", t)
            return
        self._set(self.by_id[bad], EXCLUDED, f"disagrees with {good} and the wheel speed ({what}; moved "
                  f"{move[bad]:.3g} m/s^2 from the wheel kinematics)", t)
        self._set(self.by_id[good], OK, "", t)
        self.alarm_t = math.nan
        self.alarm_windows = []

    # ------------------------------------------------------------------------------------------ fallback
    def _yaw_factor(self) -> float:
        """Yaw rate per m/s of right-minus-left wheel speed, learnt against the gyro (NaN: not learnt)."""
        swd, sdd, sww = self.k_sums
        if sdd <= 0 or sww <= 0:
            return math.nan
        rho = swd / math.sqrt(sdd * sww)
        if abs(rho) < 0.9 or sww < 0.05 ** 2 * 500:  # some turning seen, and the wheels explain it
            return math.nan
        return sww / swd  # d on w (the gyro's noise is far below the wheels': no errors-in-variables bias)

    def _learn_fallback(self, t: float, acc: np.ndarray, gyr: np.ndarray) -> None:
        if self.dead_reckoning or not self.wheel or t - self.wheel[-1][0] > 0.2:
            return
        _, v, dw = self.wheel[-1]
        dvdt = self._wheel_slope(t)
        k = self._yaw_factor()
        yaw = k * dw if math.isfinite(k) and math.isfinite(dw) else gyr[2]
        kin = np.array([dvdt if math.isfinite(dvdt) else 0.0, v * gyr[2], 0.0])
        g = acc - kin
        f = 0.01  # ~1 s at 100 Hz
        self.g_body = g if self.g_body is None else self.g_body + f * (g - self.g_body)
        self.b_gyr = self.b_gyr + f * (gyr - np.array([0.0, 0.0, yaw]) - self.b_gyr)
        if math.isfinite(dw) and abs(v) > 1.0:
            self.k_sums += np.array([gyr[2] * dw, dw * dw, gyr[2] ** 2])

    def _wheel_slope(self, t: float, span: float = 0.5) -> float:
        """Least-squares slope of the wheel speed over the last ``span`` seconds up to ``t`` (NaN: < 3 samples)."""
        lo, hi = t - span, t + 1e-9
        if self._wheel_sorted:  # (the same points in the same order as the scan of them all, below)
            ts, vs = [], []
            for tt, v, _ in reversed(self.wheel):
                if tt < lo:
                    break
                if tt <= hi:
                    ts.append(tt)
                    vs.append(v)
            ts.reverse()
            vs.reverse()
        else:
            ts = [tt for (tt, _, _) in self.wheel if lo <= tt <= hi]
            vs = [v for (tt, v, _) in self.wheel if lo <= tt <= hi]
        if len(ts) < 3:
            return math.nan
        ta, va = np.array(ts), np.array(vs)  # (two arrays, not one of pairs: the same sums, bit for bit)
        tt = ta - ta.mean()
        d = float(tt @ tt)
        return float(tt @ (va - va.mean()) / d) if d > 0 else math.nan

    def _synthesise(self, t_to: float) -> list:
        c = self.cfg
        dt = 1.0 / c.fallback_rate_hz
        if not self.dead_reckoning:
            self.fallback_since = self.last_out_t
            k = self._yaw_factor()
            has_wheel = bool(self.wheel) and self.now - self.wheel[-1][0] <= 0.5
            if not has_wheel:
                self.fallback_reason = "no IMU and no wheel speed: velocity and heading held"
            elif math.isfinite(k) and math.isfinite(self.wheel[-1][2]):
                self.fallback_reason = "no IMU: wheel speed and the yaw rate of the per-wheel speeds"
            else:
                self.fallback_reason = "no IMU: wheel speed without a yaw rate: heading held"
            self.notes.append(f"t={self.last_out_t:.2f}: {self.fallback_reason}")
        out = []
        t = self.last_out_t + dt
        g = self.g_body if self.g_body is not None else self._last_out[1]
        while t <= t_to + 1e-9:
            v = self._speed_at(t)
            dvdt = self._wheel_slope(t)
            k = self._yaw_factor()
            dw = self.wheel[-1][2] if self.wheel else math.nan
            yaw = k * dw if math.isfinite(k) and math.isfinite(dw) else 0.0
            if not math.isfinite(v):
                v, dvdt = 0.0, 0.0
            kin = np.array([dvdt if math.isfinite(dvdt) else 0.0, v * yaw, 0.0])
            acc = g + kin
            gyr = self.b_gyr + np.array([0.0, 0.0, yaw])
            out.append((t, acc, gyr, True))
            self.last_out_t = t
            t += dt
        return out


def health_reasons(imus: ImuSet) -> tuple[list[str], bool]:
    """The health reasons of an IMU set (the fallback with its expected drift; the units' states go to the
    monitor's per-sensor states) and whether the estimate is dead reckoning on the wheels."""
    out = []
    if imus.dead_reckoning:
        out.append(f"imu fallback: {imus.fallback_reason}; expected drift {imus.expected_drift}")
    return out, imus.dead_reckoning
