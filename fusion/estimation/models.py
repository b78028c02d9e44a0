"""The one sensor-model definition shared by the EKF and the factor graph (no IO).

It resolves the typed config (``Config.sensors``) against a dataset's metadata into plain numbers, and holds
the decisions both estimators must make the same way: the GNSS sigma of each fix, the GNSS condition
evaluator (seed, "Error handling"), the VO quality check and the chi-square gate thresholds.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.special import gammaincinv

from fusion.config import SensorsConfig
from fusion.core.measurements import VoMeasurement, VoStatus

DEFAULT_IMU_NOISE = {"accelerometer_noise_density": 2e-3, "accelerometer_random_walk": 3e-4,
                     "gyroscope_noise_density": 1.7e-4, "gyroscope_random_walk": 2e-6}
SPEED_FOR_SIGMA_SAMPLES = 10  # odometry samples whose mean forward speed sets the scale term of each one's sigma
# 1-sigma horizontal per axis by NMEA quality when the receiver reports none: GPS, DGPS, PPS, RTK, float RTK
SIGMA_BY_QUALITY_M = {1: 1.5, 2: 0.7, 3: 1.5, 4: 0.02, 5: 0.3, 6: 5.0}


@dataclass(frozen=True)
class ImuNoiseModel:
    accel_noise_density: float  # [m/s^2/sqrt(Hz)]
    gyro_noise_density: float  # [rad/s/sqrt(Hz)]
    accel_random_walk: float  # [m/s^3/sqrt(Hz)]
    gyro_random_walk: float  # [rad/s^2/sqrt(Hz)]
    source: str  # "config", "dataset" or "default"


@dataclass(frozen=True)
class SensorModels:
    cfg: SensorsConfig
    imu: ImuNoiseModel
    lever_arm_m: np.ndarray  # GNSS antenna in the body frame [m]

    @classmethod
    def resolve(cls, cfg: SensorsConfig, imu_noise_meta=None, lever_arm_meta=None) -> "SensorModels":
        """Config values win; then the dataset's (``imu_noise_meta``: Kalibr fields, ``lever_arm_meta``)."""
        vals, sources = {}, set()
        for k, fallback in DEFAULT_IMU_NOISE.items():
            v = getattr(cfg.imu, k)
            if v is not None:
                sources.add("config")
            elif imu_noise_meta is not None:
                v = getattr(imu_noise_meta, k)
                sources.add("dataset")
            else:
                v = fallback
                sources.add("default")
            vals[k] = v * cfg.imu.noise_scale
        imu = ImuNoiseModel(vals["accelerometer_noise_density"], vals["gyroscope_noise_density"],
                            vals["accelerometer_random_walk"], vals["gyroscope_random_walk"], "+".join(sorted(sources)))
        arm = cfg.gnss.lever_arm_m if cfg.gnss.lever_arm_m is not None else (lever_arm_meta or (0.0, 0.0, 0.0))
        return cls(cfg, imu, np.asarray(arm, float))

    # ------------------------------------------------------------------------------------------- GNSS
    def gnss_sigma_h(self, reported_sigma_ne: np.ndarray, quality: np.ndarray) -> np.ndarray:
        """Horizontal 1-sigma per axis of each fix [m]: config, else reported, else by fix quality."""
        g = self.cfg.gnss
        q = np.asarray(quality)
        if g.sigma_horizontal_m is not None:
            s = np.full(len(q), g.sigma_horizontal_m)
        else:
            rep = np.asarray(reported_sigma_ne, float)
            rep = np.nanmax(rep, axis=1) if rep.ndim == 2 and np.isfinite(rep).any() else np.full(len(q), np.nan)
            table = np.array([SIGMA_BY_QUALITY_M.get(int(v), 5.0) for v in q]) if len(q) else np.zeros(0)
            s = np.where(np.isfinite(rep) & (rep > 0), rep, table)
        return np.maximum(s * g.sigma_scale, g.sigma_floor_m)

    def gnss_sigma_v(self, reported_sigma_d: np.ndarray, sigma_h: np.ndarray) -> np.ndarray:
        """Down 1-sigma of each fix [m]: config (``sensors.gnss.sigma_vertical_m``), else reported, else
        ``sensors.gnss.vertical_sigma_ratio`` times the horizontal one; floored."""
        g = self.cfg.gnss
        h = np.asarray(sigma_h, float)
        if g.sigma_vertical_m is not None:
            s = np.full(len(h), g.sigma_vertical_m)
        else:
            rep = np.asarray(reported_sigma_d, float)
            s = np.where(np.isfinite(rep), rep, g.vertical_sigma_ratio * h)
        return np.maximum(s, g.sigma_floor_m)

    def vo_position_sigma(self, reported_ned: np.ndarray) -> np.ndarray:
        """1-sigma per axis of each metric VO position [m]: reported, else the default; scaled, floored."""
        c = self.cfg.vo_position
        rep = np.asarray(reported_ned, float)
        return np.maximum(np.where(np.isfinite(rep), rep, c.sigma_default_m) * c.sigma_scale, c.sigma_floor_m)

    def gnss_condition(self, quality: np.ndarray, hdop: np.ndarray, num_sats: np.ndarray,
                       sigma_h: np.ndarray | None = None) -> np.ndarray:
        """The document's condition evaluator: reason a fix is refused (``""`` = accepted). A fix whose model
        sigma exceeds ``sensors.gnss.max_sigma_m`` carries no position information: refused as ``sigma``."""
        g = self.cfg.gnss
        q, h, n = np.asarray(quality), np.asarray(hdop, float), np.asarray(num_sats, float)
        reason = np.full(len(q), "", dtype=object)
        if sigma_h is not None:
            reason[~(np.asarray(sigma_h, float) <= g.max_sigma_m)] = "sigma"
        reason[np.isfinite(n) & (n < g.min_satellites)] = "satellites"
        reason[np.isfinite(h) & (h > g.max_hdop)] = "hdop"
        reason[(q < max(g.min_fix_quality, 1))] = "fix_quality"
        return reason

    # --------------------------------------------------------------------------------------------- VO
    def wheel_sigma(self, speed_mps: float) -> float:
        """Speed 1-sigma for a filter without a scale state: the white noise and the unknown scale
        (``scale_sigma x speed``) in quadrature (a consider-style inflation; the graph estimates the scale)."""
        w = self.cfg.wheel
        return float(np.hypot(w.sigma_mps, w.scale_sigma * speed_mps))

    # ------------------------------------------------------------------------- orientation, body velocity
    def orientation_sigmas(self, reported_rpy: np.ndarray, magnetic: bool) -> np.ndarray:
        """Roll, pitch, yaw 1-sigma [rad]: reported, else configured; floored (and a magnetic yaw floored at
        ``magnetic_sigma_yaw_deg``). The same numbers weigh the EKF row and the graph factor."""
        c = self.cfg.orientation
        rep = np.asarray(reported_rpy, float)
        default = np.radians([c.sigma_tilt_deg, c.sigma_tilt_deg, c.sigma_yaw_deg])
        s = np.maximum(np.where(np.isfinite(rep) & (rep > 0), rep, default), np.radians(c.sigma_floor_deg))
        if magnetic:
            s[2] = max(s[2], np.radians(c.magnetic_sigma_yaw_deg))
        return s

    def body_velocity_sigmas(self, v: np.ndarray, reported: np.ndarray, speed: float | None = None) -> np.ndarray:
        """Body x, y, z velocity 1-sigma [m/s]: reported, else configured; floored; the forward one with the
        odometry's scale uncertainty (``scale_sigma x speed``) in quadrature. ``speed``: the forward speed the
        scale term is taken at, e.g. the mean of the last samples (:data:`SPEED_FOR_SIGMA_SAMPLES`); the
        sample's own ``|v_x|`` by default. A sigma grown with the sample's own scale error weighs the samples
        that read high less than those that read low, and biases the distance short (by about
        ``scale_sigma^2``, 0.25 % at 5 %)."""
        c = self.cfg.body_velocity
        rep = np.asarray(reported, float)
        s = np.maximum(np.where(np.isfinite(rep) & (rep > 0), rep, c.sigma_mps), c.sigma_floor_mps)
        sp = abs(float(v[0])) if speed is None else abs(float(speed))
        s[0] = float(np.hypot(s[0], c.scale_sigma * sp))
        return s

    def pose_displacement_sigma(self, d: np.ndarray) -> np.ndarray:
        """Per-axis 1-sigma of one odometry-pose displacement ``d`` [m]: a random walk in the distance it spans,
        ``pose_sigma_sqrt_m sqrt(|d|)``, floored at ``pose_sigma_floor_m`` (the same for the EKF and the graph,
        and independent of how finely the poses are differenced)."""
        c = self.cfg.body_velocity
        s = max(c.pose_sigma_sqrt_m * float(np.sqrt(np.linalg.norm(d))), c.pose_sigma_floor_m)
        return np.full(len(d), s)

    def vo_condition(self, m: VoMeasurement) -> str:
        v = self.cfg.vo
        if m.status != VoStatus.OK:
            return f"status:{m.status}"
        if m.num_tracked < v.min_tracked:
            return "tracked"
        if np.isfinite(m.inlier_ratio) and m.inlier_ratio < v.min_inlier_ratio:
            return "inlier_ratio"
        return ""


EKF_DOWN_NOTE = ("EKF: no vertical state (the document's filter): its down is a 1-D filter of the accepted fixes' "
                 "down (less the lever arm's; ekf.down_rate_sigma_mps), held between fixes")
EKF_DOWN_NOTE_OFF = ("EKF: no vertical state (the document's filter) and sensors.gnss.use_altitude is off: down is "
                     "held at the start fix's altitude, so its 3-D figures carry the whole vertical motion")


class DownFilter:
    """What the EKF reports for down (it has no vertical state): a 1-D Kalman filter of the accepted fixes' down
    with a random-walk model, ``P += (rate_sigma dt)^2`` between fixes, each fix with its vertical sigma. Starts
    at the initial state's down and sigma."""

    def __init__(self, t0: float, down0: float, sigma0: float, rate_sigma: float) -> None:
        self.t, self.d, self.P, self.q = t0, down0, sigma0**2, rate_sigma

    def update(self, t: float, z: float, sigma: float) -> float:
        dt = max(t - self.t, 0.0)
        P = self.P + (self.q * dt) ** 2
        K = P / (P + sigma**2)
        self.d += K * (z - self.d)
        self.P, self.t = (1.0 - K) * P, t
        return self.d


def ekf_down(t_out: np.ndarray, fix_t: np.ndarray, fix_down: np.ndarray, down0: float) -> np.ndarray:
    """The EKF's reported down at ``t_out``: the filtered down after the last accepted fix at or before each time
    (times ``fix_t``, sorted; values ``fix_down`` from :class:`DownFilter`), ``down0`` before the first."""
    t_out = np.asarray(t_out, float)
    ok = np.isfinite(fix_down)
    ft, fd = np.asarray(fix_t, float)[ok], np.asarray(fix_down, float)[ok]
    k = np.searchsorted(ft, t_out, side="right") - 1
    return np.where(k >= 0, fd[np.maximum(k, 0)] if len(fd) else down0, down0)


@lru_cache(maxsize=64)
def chi2_gate(probability: float, dof: int) -> float:
    """NIS threshold: the ``probability`` quantile of chi-square with ``dof`` degrees of freedom
    (``2 P^-1(dof/2, p)``, what ``scipy.stats.chi2.ppf`` computes, without importing ``scipy.stats``)."""
    return float(2.0 * gammaincinv(0.5 * dof, probability))


def modelling_differences(cfg: SensorsConfig, setup, ekf_wheel_rate_hz: float = 2.0,
                          graph_gnss_gate: bool = True) -> list[dict[str, str]]:
    """How each sensor the run has is modelled by the EKF and by the graph, where the two differ (rows of
    the measurement, gate or robust kernel, rate, clone). Every estimator gets the same records; this is
    what remains different (``fusion compare`` lists it in the report)."""
    out = []
    g = cfg.gnss
    if setup.gnss_id is not None:
        down = "down too (altitude)" if g.use_altitude else "north/east (down: 1 km sigma)"
        out.append({"sensor": "gnss", "ekf": f"east/north rows, chi-square gate p={g.gate_probability:g}, "
                    "covariance re-opened after refusals in a row",
                    "graph": f"{down}, robust kernel {g.robust} k={g.robust_k:g}, "
                    + (f"chi-square gate p={g.gate_probability:g} against the newest filtered estimate, re-opened "
                       "as the EKF's" if graph_gnss_gate else "no gate")})
    if setup.wheel_id is not None and cfg.wheel.enabled:
        out.append({"sensor": "wheel speed", "ekf": f"at most {ekf_wheel_rate_hz:g} Hz, scale as extra sigma "
                    f"({cfg.wheel.scale_sigma:g} x speed), gate p={cfg.wheel.gate_probability:g}",
                    "graph": "at every keyframe, scale estimated (random walk), no gate"})
    if cfg.nonholonomic.enabled:
        out.append({"sensor": "non-holonomic", "ekf": f"lateral row at {cfg.nonholonomic.rate_hz:g} Hz",
                    "graph": "lateral and vertical rows at every keyframe"})
    camera_vo = setup.camera_id is not None and cfg.vo.enabled
    if camera_vo:
        out.append({"sensor": "camera VO", "ekf": f"one clone; rotation + direction rows, gate p={cfg.vo.gate_probability:g}",
                    "graph": f"between-keyframe rotation + direction factors, robust kernel {cfg.vo.robust}"})
    if setup.vo_position_id is not None and cfg.vo_position.enabled:
        used = "not used (its one clone serves the camera VO)" if camera_vo and cfg.vo_position.mode == "relative" \
            else f"{cfg.vo_position.mode}, gate p={cfg.vo_position.gate_probability:g}"
        out.append({"sensor": "VO positions", "ekf": used,
                    "graph": f"{cfg.vo_position.mode}, robust kernel {cfg.vo_position.robust}"})
    if getattr(setup, "orientation_id", None) is not None and cfg.orientation.enabled:
        rows = "roll, pitch, yaw" if cfg.orientation.use_tilt else "yaw"
        out.append({"sensor": "orientation", "ekf": f"{rows} rows (Euler angles) at most {cfg.orientation.rate_hz:g} Hz, "
                    f"gate p={cfg.orientation.gate_probability:g}",
                    "graph": f"rotation prior at every keyframe (body-axis tangent), robust kernel {cfg.orientation.robust}"})
    if getattr(setup, "body_velocity_id", None) is not None and cfg.body_velocity.enabled:
        bv = cfg.body_velocity
        if bv.use_pose:
            ekf = f"odometry pose: forward/right displacement since the clone at most {bv.rate_hz:g} Hz (the twist when the clone serves VO)"
            graph = "odometry pose: body-frame displacement between keyframes (3-D between factor), no gate"
        else:
            ekf = f"forward + lateral rows at most {bv.rate_hz:g} Hz (no vertical velocity state), replaces the non-holonomic row"
            graph = ("every twist sample integrated into a body-frame displacement between keyframes" if bv.graph_mode == "displacement"
                     else "x, y, z rows with the sample nearest each keyframe") + " (replaces the non-holonomic factor), no gate"
        out.append({"sensor": "body velocity", "ekf": ekf, "graph": graph})
    return out


# ------------------------------------------------------------------- odometry as body-frame displacements
def _skew3(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def body_displacement(R_i: np.ndarray, p_i: np.ndarray, p_j: np.ndarray):
    """The odometry displacement model shared by the graph and the EKF: the position of pose j in the body
    frame of the earlier pose i, ``h = R_i^T (p_j - p_i)`` (the translation of ``inv(T_i) T_j``; it does not
    depend on the odometry's world frame, so an ``odom`` frame with an arbitrary origin and yaw needs no
    offset state: robot_localization's "differential" mode). Returns ``h`` and its Jacobians: by the right
    rotation perturbation of ``R_i`` (``R_i Exp(w)``: ``[h]x``), by ``p_i`` (``-R_i^T``) and by ``p_j``
    (``R_i^T``). The graph uses it in 3-D (Pose3), the EKF with ``R_i = Rz(psi_clone)`` (heading frame)."""
    R_i = np.asarray(R_i, float)
    h = R_i.T @ (np.asarray(p_j, float) - np.asarray(p_i, float))
    return h, _skew3(h), -R_i.T, R_i.T


def odometry_pose_displacement(q_a: np.ndarray, p_a: np.ndarray, p_b: np.ndarray, level: bool = False) -> np.ndarray:
    """The displacement between two odometry poses (odom frame, ``odom_R_body`` as w, x, y, z) in the body frame
    of the earlier one (:func:`body_displacement`); ``level``: in its heading frame (yaw only), as the EKF's
    state (no vertical position) wants it."""
    from fusion.core.frames import euler_zyx_to_rot, quat_wxyz_to_rot, rot_to_euler_zyx

    R = quat_wxyz_to_rot(np.asarray(q_a, float))
    if level:
        R = euler_zyx_to_rot(float(rot_to_euler_zyx(R)[0]), 0.0, 0.0)
    return body_displacement(R, p_a, p_b)[0]


def interpolate_pose(ts: np.ndarray, ps: np.ndarray, qs: np.ndarray, t: float):
    """Position (linear) and ``w, x, y, z`` quaternion (normalised linear, sign-aligned) at ``t`` between the
    two samples around it; None outside the samples or across a gap over 0.5 s."""
    ts = np.asarray(ts, float)
    if not len(ts) or t < ts[0] - 1e-9 or t > ts[-1] + 1e-9:
        return None
    j = int(np.clip(np.searchsorted(ts, t), 1, len(ts) - 1)) if len(ts) > 1 else 0
    if len(ts) == 1:
        return np.asarray(ps[0], float), np.asarray(qs[0], float)
    t0, t1 = ts[j - 1], ts[j]
    if t1 - t0 > 0.5:
        return None
    f = float(np.clip((t - t0) / (t1 - t0), 0.0, 1.0))
    q0, q1 = np.asarray(qs[j - 1], float), np.asarray(qs[j], float)
    if q0 @ q1 < 0:
        q1 = -q1
    q = (1 - f) * q0 + f * q1
    return (1 - f) * np.asarray(ps[j - 1], float) + f * np.asarray(ps[j], float), q / np.linalg.norm(q)


def _exp_so3(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    K = _skew3(w)
    if th < 1e-9:
        return np.eye(3) + K
    return np.eye(3) + np.sin(th) / th * K + (1.0 - np.cos(th)) / th**2 * K @ K


def integrate_body_velocity(ts: np.ndarray, v: np.ndarray, sigma: np.ndarray, t0: float, t1: float,
                            imu_t: np.ndarray, gyro: np.ndarray):
    """The odometry twist samples between two keyframes as one body-frame displacement (every sample used,
    not the one nearest a keyframe): ``d = int_{t0}^{t1} R_0^T R(t) v_b(t) dt`` with ``v_b`` linearly
    interpolated between samples (trapezoid; samples at or beyond both ends are needed) and ``R_0^T R(t)``
    from the bias-corrected ``gyro`` samples (``imu_t``, zero-order hold, as the preintegration). The
    samples' errors are taken as independent: ``cov = sum_s w_s^2 R_s diag(sigma_s^2) R_s^T`` (``w_s`` the
    sample's trapezoid weight inside [t0, t1]). Returns ``(d, cov)`` or ``None`` when the samples do not
    cover [t0, t1] or a gap between two samples exceeds 0.5 s."""
    ts = np.asarray(ts, float)
    if len(ts) < 2 or ts[0] > t0 + 1e-9 or ts[-1] < t1 - 1e-9 or t1 <= t0:
        return None
    i0 = max(int(np.searchsorted(ts, t0, side="right")) - 1, 0)
    i1 = min(int(np.searchsorted(ts, t1, side="left")), len(ts) - 1)
    seg_t = ts[i0:i1 + 1]
    if len(seg_t) < 2 or np.max(np.diff(seg_t)) > 0.5:
        return None
    # nodes: t0, the samples strictly inside, t1; the velocity at a node by linear interpolation; the weight
    # of each *sample* (for the covariance) from the hat functions' integral over each piece
    inner = seg_t[(seg_t > t0) & (seg_t < t1)]
    nodes = np.concatenate([[t0], inner, [t1]])
    imu_t = np.asarray(imu_t, float)

    def rot_at(t: float) -> np.ndarray:  # R_0^T R(t) from the gyro, zero-order hold
        R = np.eye(3)
        k = max(int(np.searchsorted(imu_t, t0, side="right")) - 1, 0)
        tt = t0
        while tt < t - 1e-12 and k < len(imu_t):
            t_next = imu_t[k + 1] if k + 1 < len(imu_t) else t
            step = min(t_next, t) - tt
            if step > 0:
                R = R @ _exp_so3(np.asarray(gyro[k], float) * step)
                tt += step
            k += 1
        return R

    rots = [rot_at(t) for t in nodes]
    d = np.zeros(3)
    w = np.zeros(i1 - i0 + 1)  # per sample, in the body frame of t0 (each sample's own rotation: its node's)
    cov = np.zeros((3, 3))
    wv = [np.zeros(3) for _ in range(i1 - i0 + 1)]
    for a in range(len(nodes) - 1):
        ta, tb = nodes[a], nodes[a + 1]
        dt = tb - ta
        for tn, Rn in ((ta, rots[a]), (tb, rots[a + 1])):  # trapezoid: half the piece at each end node
            s = min(max(int(np.searchsorted(seg_t, tn, side="right")) - 1, 0), len(seg_t) - 2)
            f = (tn - seg_t[s]) / (seg_t[s + 1] - seg_t[s])
            for idx, wt in ((s, 1.0 - f), (s + 1, f)):
                d += 0.5 * dt * wt * (Rn @ v[i0 + idx])
                w[idx] += 0.5 * dt * wt
                wv[idx] = Rn  # the sample's rotation (its nearest node's, to first order)
    for idx in range(len(w)):
        if w[idx] > 0:
            Rn = wv[idx]
            cov += w[idx] ** 2 * (Rn * np.asarray(sigma[i0 + idx], float) ** 2) @ Rn.T
    return d, cov
