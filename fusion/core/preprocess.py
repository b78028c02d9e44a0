"""Pre-processing (seed, "Pre-processing"): IMU filtering and compensation, frames, GNSS to NED.

IMU:  ``a_preproc = LPF[a_IMU] - beta_0,a - lambda_a dt - L_a(T)`` and the same for the gyroscope, then
rotation from the body frame to NED given an attitude. GNSS: latitude/longitude(/altitude) to NED about a
datum. Each step is a pure function of arrays; :func:`preprocess_imu` and :func:`gnss_to_ned` chain them
for a stream and return what they did (the filter delay, the datum) so it can be reported.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from calibration.imu_model import ImuCalibration
from fusion.config import GnssPreprocessConfig, LowPassConfig
from fusion.core.geodesy import Datum, geodetic_to_ned
from fusion.core.measurements import GnssStream, ImuStream


# ---------------------------------------------------------------------------------------------- filters
def iir_lowpass(x: np.ndarray, alpha: float, *, init_with_first_sample: bool = True) -> np.ndarray:
    """First-order IIR ``y_k = alpha y_{k-1} + (1 - alpha) x_k`` along axis 0 (seed eq. LPF).

    With ``init_with_first_sample`` the state starts at ``y_{-1} = x_0`` (no start-up transient), otherwise
    at 0, which gives the textbook step response ``y_k = 1 - alpha^(k+1)``.
    """
    from scipy.signal import lfilter, lfilter_zi  # (here: scipy.signal costs a second to import)

    if not 0.0 <= alpha < 1.0:
        raise ValueError("alpha must lie in [0, 1)")
    x = np.asarray(x, float)
    if alpha == 0.0 or len(x) == 0:
        return x.copy()
    b, a = [1.0 - alpha], [1.0, -alpha]
    if init_with_first_sample:
        zi = lfilter_zi(b, a)[:, None] * x[:1]  # steady state for a constant input x_0
        y, _ = lfilter(b, a, x, axis=0, zi=zi)
        return y
    return lfilter(b, a, x, axis=0)


def lowpass_group_delay_s(alpha: float, dt_s: float) -> float:
    """DC group delay of the first-order IIR: ``alpha / (1 - alpha)`` samples, in seconds.

    From ``H(z) = (1 - a) / (1 - a z^-1)``: ``tau(w) = -d arg H / dw = (a cos w - a^2) / (1 - 2 a cos w + a^2)``,
    which at ``w = 0`` is ``a / (1 - a)``. A ramp input lags by exactly this much in steady state.
    """
    return alpha / (1.0 - alpha) * dt_s


# ---------------------------------------------------------------------------------------------- frames
def rotate_to_ned(ned_R_body: np.ndarray, body_v: np.ndarray) -> np.ndarray:
    """``ned_v = ned_R_body @ body_v`` per sample; ``ned_R_body`` is (3, 3) or (N, 3, 3)."""
    return np.einsum("...ij,...j->...i", ned_R_body, body_v)


def body_rates_to_euler_rates(euler_ypr_rad: np.ndarray, body_omega_radps: np.ndarray) -> np.ndarray:
    """ZYX Euler-angle rates ``(psi_dot, theta_dot, phi_dot)`` from body rates ``(p, q, r)``.

    This is the correct form of the document's ``R^gyro_B->NED [r, q, p]``: Euler rates are not a rotated
    vector, they follow the kinematic equation
    ``phi_dot = p + (q sin phi + r cos phi) tan theta``, ``theta_dot = q cos phi - r sin phi``,
    ``psi_dot = (q sin phi + r cos phi) / cos theta``. Singular at pitch = +-90 deg.
    """
    e = np.asarray(euler_ypr_rad, float)
    w = np.asarray(body_omega_radps, float)
    _, th, ph = np.moveaxis(e, -1, 0)
    p, q, r = np.moveaxis(w, -1, 0)
    sp, cp, ct, tt = np.sin(ph), np.cos(ph), np.cos(th), np.tan(th)
    psi_dot = (q * sp + r * cp) / ct
    theta_dot = q * cp - r * sp
    phi_dot = p + (q * sp + r * cp) * tt
    return np.stack([psi_dot, theta_dot, phi_dot], axis=-1)


# ------------------------------------------------------------------------------------------------- IMU
@dataclass(frozen=True, slots=True)
class ImuPreprocessReport:
    lowpass_enabled: bool
    lowpass_alpha: float
    lowpass_delay_s: float  # group delay the filter adds [s]
    calibration_applied: bool
    mean_accel_correction_mps2: tuple[float, float, float]
    mean_gyro_correction_radps: tuple[float, float, float]


def preprocess_imu(stream: ImuStream, lowpass: LowPassConfig,
                   calibration: ImuCalibration | None) -> tuple[ImuStream, ImuPreprocessReport]:
    """LPF, then subtract ``beta_0 + lambda dt + L(T)`` for accel and gyro (seed eq. a_preproc, w_preproc)."""
    acc, gyr = stream.accel_mps2, stream.gyro_radps
    if lowpass.enabled:
        acc = iir_lowpass(acc, lowpass.alpha, init_with_first_sample=lowpass.init_with_first_sample)
        gyr = iir_lowpass(gyr, lowpass.alpha, init_with_first_sample=lowpass.init_with_first_sample)
    ca = np.zeros((len(stream), 3))
    cg = np.zeros((len(stream), 3))
    if calibration is not None:
        ca = calibration.accelerometer.bias(stream.stamp_s, calibration.calibration_time_s, stream.temperature_c)
        cg = calibration.gyroscope.bias(stream.stamp_s, calibration.calibration_time_s, stream.temperature_c)
    out = replace(stream, accel_mps2=acc - ca, gyro_radps=gyr - cg)
    dt = 1.0 / stream.rate_hz if len(stream) > 1 else 0.0
    report = ImuPreprocessReport(
        lowpass.enabled, lowpass.alpha, lowpass_group_delay_s(lowpass.alpha, dt) if lowpass.enabled else 0.0,
        calibration is not None, tuple(ca.mean(0)) if len(ca) else (0.0,) * 3,
        tuple(cg.mean(0)) if len(cg) else (0.0,) * 3)
    return out, report


# ------------------------------------------------------------------------------------------------ GNSS
@dataclass(frozen=True)
class NedFixes:
    """GNSS fixes in NED about ``datum``: ``ned_p`` (N, 3) [m]; ``down`` is NaN unless altitude is used."""

    datum: Datum
    stamp_s: np.ndarray
    ned_p: np.ndarray
    index: np.ndarray  # rows of the source stream that were kept


def choose_datum(gnss: GnssStream, cfg: GnssPreprocessConfig) -> Datum:
    """Configured datum, else the first fix of at least ``min_fix_quality``."""
    if cfg.datum_lat_deg is not None and cfg.datum_lon_deg is not None:
        alt = cfg.datum_alt_m
        if alt is None:
            ok = np.flatnonzero(gnss.fix_quality >= max(cfg.min_fix_quality, 1))
            alt = float(gnss.alt_m[ok[0]]) if len(ok) else 0.0
        return Datum(cfg.datum_lat_deg, cfg.datum_lon_deg, alt)
    ok = np.flatnonzero(gnss.fix_quality >= max(cfg.min_fix_quality, 1))
    if not len(ok):
        raise ValueError("no valid GNSS fix to take the datum from")
    i = ok[0]
    return Datum(float(gnss.lat_deg[i]), float(gnss.lon_deg[i]), float(gnss.alt_m[i]))


def gnss_to_ned(gnss: GnssStream, cfg: GnssPreprocessConfig, datum: Datum | None = None) -> NedFixes:
    """Convert fixes of sufficient quality to NED (seed: ``[P_E, P_N] = C(c_lat, c_long)``)."""
    datum = datum or choose_datum(gnss, cfg)
    keep = np.flatnonzero(gnss.fix_quality >= max(cfg.min_fix_quality, 1))
    ned = geodetic_to_ned(gnss.lat_deg[keep], gnss.lon_deg[keep], gnss.alt_m[keep], datum)
    if not cfg.use_altitude:
        ned = ned.copy()
        ned[:, 2] = np.nan
    return NedFixes(datum, gnss.stamp_s[keep], ned, keep)
