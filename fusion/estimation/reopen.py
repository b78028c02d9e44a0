"""The EKF's GNSS gate re-open rule (no IO), shared by the session (``session/ekf.py``) and the batch path
(``ekf_runner.py``); ``fusion/rt/reopen.hpp`` is its C++ twin (a test keeps them equal).

After ``ekf.max_consecutive_rejections`` fixes refused in a row the filter may have drifted away from every
fix with a covariance too small to admit them (a lock-out). It re-opens its position and velocity covariance
to the innovation ``y = z - p`` of a fix, and accepts it, only when both hold:

- **consistent**: ``y`` agrees with the innovations of the previous ``ekf.reopen_consistent_fixes - 1``
  refused fixes: ``|y - y_j| <= k sqrt(sigma^2 + sigma_j^2) + v_err |t - t_j|``;
- **plausible**: ``|y| <= k sqrt(P_EE + P_NN + 2 sigma^2) + v_err dt + a_err dt^2 / 2``, ``dt`` the time since
  the last accepted fix: the dead-reckoned track cannot be further off than its covariance and worst plausible
  velocity and acceleration errors allow. A fix further away is a jump of the GNSS, not a drift of the filter.

``k`` is ``ekf.reopen_sigma``, ``v_err``/``a_err`` ``ekf.reopen_velocity_error_mps``/``_accel_error_mps2``.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np


class GnssReopen:
    def __init__(self, max_rejections: int, consistent: int, k_sigma: float, v_err: float, a_err: float,
                 t0: float) -> None:
        self.max_rejections, self.k, self.v_err, self.a_err = max_rejections, k_sigma, v_err, a_err
        self.rejected = 0
        self.last_accepted = t0
        self.refused: deque = deque(maxlen=max(consistent - 1, 0))  # (t, y_e, y_n, sigma) of the last refused
        self.need = max(consistent - 1, 0)

    @classmethod
    def from_config(cls, ec, t0: float) -> "GnssReopen":
        return cls(ec.max_consecutive_rejections, ec.reopen_consistent_fixes, ec.reopen_sigma,
                   ec.reopen_velocity_error_mps, ec.reopen_accel_error_mps2, t0)

    def locked_out(self) -> bool:
        return self.rejected >= self.max_rejections

    def decide(self, t: float, y_e: float, y_n: float, sigma: float, p_ee: float, p_nn: float) -> bool:
        """Whether the fix at ``t`` (innovation ``y`` east/north, per-axis sigma; the filter's position
        variances) re-opens the gate."""
        if self.rejected < self.max_rejections or len(self.refused) < self.need:
            return False
        dt = t - self.last_accepted
        bound = self.k * math.sqrt(max(p_ee + p_nn, 0.0) + 2.0 * sigma * sigma) + self.v_err * dt \
            + 0.5 * self.a_err * dt * dt
        if math.hypot(y_e, y_n) > bound:
            return False
        for tj, ej, nj, sj in self.refused:
            if math.hypot(y_e - ej, y_n - nj) > self.k * math.sqrt(sigma * sigma + sj * sj) + self.v_err * abs(t - tj):
                return False
        return True

    def result(self, t: float, accepted: bool, y_e: float, y_n: float, sigma: float) -> None:
        """The fix at ``t`` was accepted or refused by the gate."""
        if accepted:
            self.rejected = 0
            self.last_accepted = t
            self.refused.clear()
        else:
            self.rejected += 1
            if self.need:
                self.refused.append((t, y_e, y_n, sigma))


def lockout_note(t: float, count: int) -> str:
    return f"t={t:.2f}: {count} GNSS fixes refused in a row, covariance re-opened"


def update_gnss(ekf, reopen: GnssReopen, z: np.ndarray, sigma: float, lever, gate: float, t: float):
    """One GNSS update of the EKF under the re-open rule: after a lock-out, a fix that :meth:`GnssReopen.decide`
    admits re-opens the position and velocity covariance to its innovation and is applied ungated.
    Returns the update record and the lock-out note ("" when the gate did not re-open)."""
    y = z - ekf.state()[:2]
    note = ""
    if reopen.locked_out():
        P = ekf.covariance()
        if reopen.decide(t, float(y[0]), float(y[1]), sigma, float(P[0, 0]), float(P[1, 1])):
            # gate lock-out: the filter drifted away from consistent fixes; re-open position and velocity
            ekf.inflate(slice(0, 2), y**2 + sigma**2)
            ekf.inflate(slice(5, 7), (y / max(t - reopen.last_accepted, 1.0)) ** 2 + 4.0)
            gate = np.inf
            note = lockout_note(t, reopen.rejected)
    rec = ekf.update_gnss(z, sigma, lever, gate, t)
    reopen.result(t, rec.accepted, float(y[0]), float(y[1]), sigma)
    return rec, note
