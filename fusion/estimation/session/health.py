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
"""

from __future__ import annotations

import math
import re
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from fusion.config import HealthConfig
from fusion.estimation.result import Health, HealthState


@dataclass
class _Rate:
    """Arrival times of one sensor: the last one and a running median interval (last 50)."""

    last_t: float = -math.inf
    intervals: deque = field(default_factory=lambda: deque(maxlen=50))
    _median: float = math.nan
    _n: int = 0

    def seen(self, t: float) -> None:
        if math.isfinite(self.last_t) and t > self.last_t:
            self.intervals.append(t - self.last_t)
            self._n += 1
            if self._n <= 10 or self._n % 10 == 0:
                self._median = float(np.median(self.intervals))
        self.last_t = max(self.last_t, t)

    @property
    def interval_s(self) -> float:
        return self._median


class HealthMonitor:
    def __init__(self, cfg: HealthConfig, has_gnss: bool, other_sensors: tuple[str, ...] = ()) -> None:
        self.cfg = cfg
        self.has_gnss = has_gnss
        self.rates: dict[str, _Rate] = {s: _Rate() for s in other_sensors}
        self.gnss_rate = _Rate()
        self.last_gnss_ok = -math.inf
        self.gnss_verdicts: deque = deque(maxlen=cfg.gnss_refused_window)
        self.stopped: str = ""  # why the estimator cannot go on (LOST from then)
        self.imus = None  # the pre-processor's IMU set (session.imus.ImuSet): its units' states and mode
        self.drift_note = ""  # the expected drift of the aiding left when GNSS is lost (set by the session)

    # ------------------------------------------------------------------------------------------ inputs
    def sensor_seen(self, name: str, t: float) -> None:
        r = self.rates.get(name)
        if r is not None:
            r.seen(t)

    def gnss_seen(self, t: float) -> None:
        self.gnss_rate.seen(t)

    def gnss_verdict(self, t: float, accepted: bool) -> None:
        self.gnss_verdicts.append(accepted)
        if accepted:
            self.last_gnss_ok = max(self.last_gnss_ok, t)

    def start(self, t: float) -> None:
        """The estimator started at ``t`` from a fix: count it as the last accepted one."""
        if self.has_gnss:
            self.last_gnss_ok = max(self.last_gnss_ok, t)

    # ------------------------------------------------------------------------------------------ verdict
    def _stale_after(self, rate: _Rate, factor: float, minimum: float) -> float:
        iv = rate.interval_s
        return max(minimum, factor * iv) if math.isfinite(iv) else math.inf

    def assess(self, t: float, sigma_h_m: float = math.nan) -> Health:
        c = self.cfg
        reasons: list[str] = []
        since = t - self.last_gnss_ok if self.has_gnss else math.nan
        if self.stopped:
            return Health(t, HealthState.LOST, (self.stopped,), since, sigma_h_m)
        if math.isfinite(sigma_h_m) and sigma_h_m > c.lost_sigma_m:
            return Health(t, HealthState.LOST, (f"position sigma {sigma_h_m:.3g} m",), since, sigma_h_m)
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
            from fusion.estimation.session.imus import health_reasons

            imu_r, imu_dead = health_reasons(self.imus)
            reasons += imu_r
            dead = dead or imu_dead
        refused = sum(1 for ok in self.gnss_verdicts if not ok)
        if self.has_gnss and len(self.gnss_verdicts) >= 3 and refused > c.gnss_refused_share * len(self.gnss_verdicts):
            reasons.append(f"gnss {refused}/{len(self.gnss_verdicts)} refused")
        if dead:
            state = HealthState.DEAD_RECKONING
        elif reasons:
            state = HealthState.DEGRADED
        else:
            state = HealthState.OK
        return Health(t, state, tuple(reasons), since, sigma_h_m)


_NUMBER = re.compile(r"\d[\d./e+-]*")


class HealthLog:
    """The rows of ``health.csv``: one at every change of state or reasons, and at least every
    ``health.row_interval_s``."""

    def __init__(self, row_interval_s: float) -> None:
        self.rows: list[Health] = []
        self.every = row_interval_s
        self._key: tuple | None = None

    def add(self, h: Health) -> None:
        key = (h.state, tuple(_NUMBER.sub("#", r) for r in h.reasons))  # "gnss stale 4.2 s" stays one row
        if key != self._key or h.t - self.rows[-1].t >= self.every:
            self.rows.append(h)
            self._key = key
