"""What the EKF learns while GNSS is accepted, without new states (no IO): a wheel-speed scale and a gyro z bias.

The document's state has 7 elements and no bias or scale; dead reckoning through a GNSS outage then drifts
with the wheel's scale error (along track) and the gyro's yaw-rate bias (across track). comma2k19 Example_1
with GNSS cut 20-40 s: 3.0 m along and 2.8 m across at the end of the cut (330 m driven) before this
(``docs/faults.md``). Two causal estimates, shared by the session (``session/ekf.py``) and the batch path
(``ekf_runner.py``); ``fusion/rt/learn.hpp`` is the C++ twin (a test keeps them equal):

- **Wheel-speed scale** (``ekf.learn_wheel_scale``): a scalar Kalman filter on the scale ``s`` (true speed
  = ``s`` x the wheel speed after ``sensors.wheel.scale``), prior ``1 +- sensors.wheel.scale_sigma``, a random
  walk of ``sensors.wheel.scale_random_walk`` (the graph's numbers). At each wheel sample the EKF uses, the
  speed of the last GNSS fix the EKF accepted (Doppler, or the chord) is a measurement ``z = v_gnss / v_wheel``
  with variance ``(ekf.wheel_scale_gnss_speed_sigma_mps^2 + sensors.wheel.sigma_mps^2) / v_wheel^2``, taken only
  when the pair is trustworthy: the fix at most ``PAIR_MAX_S`` older than the wheel sample, both speeds at
  least ``LEARN_MIN_SPEED_MPS``, the GNSS speed steady (changed by at most ``ekf.wheel_scale_max_accel_mps2`` x
  the interval since the fix before, itself at most ``STEADY_MAX_GAP_S`` earlier: the two sensors' latencies
  are unknown, so a pair taken while accelerating is biased) and inside the wheel's chi-square gate. Each fix
  is paired once. The EKF then uses ``s`` x the wheel speed with the same 1-sigma as without learning,
  ``hypot(sigma_mps, scale_sigma x speed)`` (``SensorModels.wheel_sigma``): the filter's variance treats the
  pairs as independent, which at 2 Hz they are not, and the inflation also covers the wheel's other correlated
  errors (latency, slip). With ``sqrt(P_s)`` in its place (0.002 after 20 s) comma2k19's clean horizontal ATE
  rose from 0.29 to 0.46 m; with the inflation kept, 0.37 m.
- **Gyro z bias** (``ekf.learn_gyro_bias``): the heading the updates have to add, while GNSS holds the
  heading, is what the gyro's bias took away. Each accepted update (GNSS, wheel, non-holonomic, ...) within
  ``ekf.gyro_bias_aided_s`` of an accepted fix that itself came within ``ekf.gyro_bias_aided_s`` of the one before
  (the heading held continuously: after a longer gap the correction at a fix mixes the bias with everything
  else that drifted over the gap; KITTI 00 with 1 fix in 10 s learns nothing), once that stretch of fixes
  has lasted ``ekf.gyro_bias_tau_s`` (its first corrections are the heading converging from its prior, or from
  an outage's drift, not the bias: on a simulated urban loop they swung the estimate to the 3 mrad/s limit),
  at a speed of at least ``LEARN_MIN_SPEED_MPS`` (the heading is
  observable from GNSS only when moving) and a body z rate of at most ``BIAS_MAX_YAW_RATE_RADPS`` (in a turn
  the corrections carry other model errors: the non-holonomic constraint at an IMU off the rear axle, the
  gyro's scale factor; on a simulated urban loop, learning in the turns too gave -2.0 mrad/s for a 0.3 mrad/s
  bias), moves the estimate by ``-dpsi / T`` with ``T`` the time the fixes have held the heading, at most
  ``ekf.residual_bias_tau_s`` (a running mean of the corrections' rate, a Robbins-Monro step: the heading's
  noise averages out as ``T`` grows, and corrections older than the bias's correlation time are forgotten;
  with ``T`` fixed at 10 s the estimate swung by +-1 mrad/s on a simulated highway), kept within ``3 x
  ekf.residual_gyro_bias_radps`` (the EKF's own model of the bias). The update that re-opens the gate after a
  lock-out is not counted (its correction is the lock-out's, not the bias's). The estimate is subtracted from
  the body z rate before every prediction; it is frozen when the fixes stop (the outage is what it is for).
"""

from __future__ import annotations

import math

import numpy as np

from fusion.config import EkfConfig, WheelModelConfig
from fusion.estimation.models import chi2_gate

PAIR_MAX_S = 0.2  # the GNSS fix paired with a wheel sample is at most this much older [s]
STEADY_MAX_GAP_S = 1.0  # the steadiness of the GNSS speed is judged from fixes at most this far apart [s]
LEARN_MIN_SPEED_MPS = 2.0  # neither estimate learns below this speed [m/s]
BIAS_MAX_YAW_RATE_RADPS = 0.02  # the gyro z bias learns only when turning slower than this (1.1 deg/s) [rad/s]


class EkfLearning:
    """The wheel-speed scale and the gyro z bias of the EKF (see the module docstring)."""

    def __init__(self, ec: EkfConfig, wheel: WheelModelConfig) -> None:
        self.scale_on = bool(ec.learn_wheel_scale) and wheel.scale_sigma > 0
        self.bias_on = bool(ec.learn_gyro_bias)
        self.sigma_w, self.sigma_g = wheel.sigma_mps, ec.wheel_scale_gnss_speed_sigma_mps
        self.q = wheel.scale_random_walk ** 2
        self.max_accel = ec.wheel_scale_max_accel_mps2
        self.gate = chi2_gate(wheel.gate_probability, 1)
        self.tau, self.aided_s = ec.gyro_bias_tau_s, ec.gyro_bias_aided_s
        self.tau_max = max(ec.residual_bias_tau_s, ec.gyro_bias_tau_s)
        self.bias_max = 3.0 * ec.residual_gyro_bias_radps
        self.scale, self.var = 1.0, wheel.scale_sigma ** 2
        self.scale_sigma = wheel.scale_sigma
        self.t_var = math.nan  # time of the scale variance
        self.bias = 0.0
        self.aided_until = -math.inf
        self._last_fix = -math.inf  # the last accepted fix
        self._aided_since = math.inf  # the first fix of the current stretch of continuous fixes
        self._prev = (math.nan, math.nan)  # (t, speed) of the last accepted fix with a speed
        self._pair = (math.nan, math.nan)  # (t, speed) of a steady fix not yet paired
        self.scale_updates = 0

    # ------------------------------------------------------------------------------------------ GNSS
    def gnss(self, t: float, accepted: bool, speed: float) -> None:
        """A GNSS fix was accepted (or refused) by the EKF; ``speed`` its horizontal speed (NaN = none)."""
        if not accepted:
            return
        if t - self._last_fix <= self.aided_s:  # fixes held the heading continuously since the last one
            self.aided_until = t + self.aided_s
        else:
            self._aided_since = t  # a new stretch of fixes: the heading converges first
        self._last_fix = t
        if not math.isfinite(speed):
            return
        tp, vp = self._prev
        dt = t - tp
        steady = 0.0 < dt <= STEADY_MAX_GAP_S and abs(speed - vp) <= self.max_accel * dt
        self._pair = (t, speed) if steady else (math.nan, math.nan)
        self._prev = (t, speed)

    # ----------------------------------------------------------------------------------------- wheel
    def wheel(self, t: float, v: float, sigma: float) -> tuple[float, float]:
        """The speed and 1-sigma the EKF uses for the wheel sample ``v`` at ``t`` (``sigma``: the model's,
        used as is when the scale is not learnt)."""
        if not self.scale_on:
            return v, sigma
        if math.isfinite(self.t_var) and t > self.t_var:
            self.var += self.q * (t - self.t_var)
        self.t_var = t
        tg, g = self._pair
        av = abs(v)
        if 0.0 <= t - tg <= PAIR_MAX_S and av >= LEARN_MIN_SPEED_MPS and g >= LEARN_MIN_SPEED_MPS:
            self._pair = (math.nan, math.nan)
            z = g / av
            r = (self.sigma_g * self.sigma_g + self.sigma_w * self.sigma_w) / (av * av)
            s = self.var + r
            y = z - self.scale
            if y * y <= self.gate * s:
                k = self.var / s
                self.scale += k * y
                self.var *= 1.0 - k
                self.scale_updates += 1
        return self.scale * v, math.hypot(self.sigma_w, self.scale_sigma * self.scale * av)

    # ----------------------------------------------------------------------------------- gyro z bias
    def correction(self, t: float, dpsi: float, speed: float, yaw_rate: float) -> None:
        """An accepted update moved the heading by ``dpsi`` [rad] at ``t``; ``speed`` the filter's horizontal speed,
        ``yaw_rate`` the body z rate measured [rad/s]."""
        held = t - self._aided_since
        if self.bias_on and t <= self.aided_until and held >= self.tau and speed >= LEARN_MIN_SPEED_MPS \
                and abs(yaw_rate) <= BIAS_MAX_YAW_RATE_RADPS:
            b = self.bias - dpsi / min(held, self.tau_max)
            self.bias = min(max(b, -self.bias_max), self.bias_max)

    def gyro(self, gyro: np.ndarray) -> np.ndarray:
        """The body rates with the learnt z bias removed."""
        if self.bias == 0.0:
            return gyro
        g = np.array(gyro, dtype=float)
        g[2] -= self.bias
        return g

    def cpp_params(self) -> dict[str, float]:
        """The parameters of ``fusion/rt/learn.hpp`` (``LearnParams``), as the C++ runner reads them."""
        return {"learn_scale_on": float(self.scale_on), "learn_bias_on": float(self.bias_on),
                "learn_sigma_w": self.sigma_w, "learn_sigma_g": self.sigma_g, "learn_q": self.q,
                "learn_scale_sigma": math.sqrt(self.var), "learn_max_accel": self.max_accel, "learn_gate": self.gate,
                "learn_tau": self.tau, "learn_tau_max": self.tau_max, "learn_aided_s": self.aided_s, "learn_bias_max": self.bias_max}

    def set_learnt(self, scale: float, var: float, updates: int, bias: float) -> None:
        """Take the state the C++ runner learnt (for the run note)."""
        self.scale, self.var, self.scale_updates, self.bias = float(scale), float(var), int(updates), float(bias)

    def note(self) -> str:
        parts = []
        if self.scale_on:
            parts.append(f"wheel-speed scale {self.scale:.4f} +- {math.sqrt(self.var):.4f} "
                         f"({self.scale_updates} GNSS speed pairs)")
        if self.bias_on:
            parts.append(f"gyro z bias {self.bias * 1e3:+.3f} mrad/s")
        return "EKF learnt: " + ", ".join(parts) if parts else ""
