"""The document's EKF, corrected (no IO). State ``x = [P_E, P_N, psi, theta, phi, V_E, V_N]``.

``docs/ekf-baseline.md`` lists each correction of the document with the equation as written and as
implemented. In short:

- the cycle time is a float and the real sample interval is used (the listing's ``int DELTA_T = 0.01`` is 0);
- ``V_E += a_E dt``, ``V_N += a_N dt``: the vertical ``a_D`` belongs to neither;
- one discretisation, first order: ``F = I + A dt``, ``P = F P F^T + Q_d``, ``Q_d = G Qc G^T dt``;
- each sensor has its own model ``h`` and Jacobian ``H`` and its own update, applied when it arrives;
- monocular VO is used scale-free (relative rotation, translation direction) through a stochastic clone;
- all 7 states are initialised.

The process model takes body rates and body specific force (pre-processed, FRD): the Euler rates follow
the ZYX kinematics and ``a_NED = R(psi, theta, phi) f + g`` (the document's ``R_B->NED``), so F carries the
attitude terms the document hides in ``evaluateJacobianF()``. Updates use the Joseph form, symmetrise P,
solve instead of inverting, wrap yaw in one place (:func:`fusion.core.frames.wrap_angle`) and gate each
measurement with a chi-square test on its NIS.
"""

from __future__ import annotations

import math
import numpy as np

from fusion.core.frames import euler_zyx_to_rot, rot_to_euler_zyx, wrap_angle
from fusion.estimation.models import body_displacement
from fusion.estimation.result import UpdateRecord

N_STATE = 7
IDX_PE, IDX_PN, IDX_PSI, IDX_THETA, IDX_PHI, IDX_VE, IDX_VN = range(7)
N_CLONE = 5  # [P_E, P_N, psi, theta, phi] at the last VO keyframe
ANGLES = slice(2, 5)


# ----------------------------------------------------------------------------------- rotation pieces
def _rot_and_derivatives(psi: float, theta: float, phi: float):
    """``R = Rz(psi) Ry(theta) Rx(phi)`` and its partial derivatives by psi, theta, phi."""
    cs, ss = math.cos(psi), math.sin(psi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(phi), math.sin(phi)
    Rz = np.array([[cs, -ss, 0.0], [ss, cs, 0.0], [0.0, 0.0, 1.0]])
    Ry = np.array([[ct, 0.0, st], [0.0, 1.0, 0.0], [-st, 0.0, ct]])
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]])
    dRz = np.array([[-ss, -cs, 0.0], [cs, -ss, 0.0], [0.0, 0.0, 0.0]])
    dRy = np.array([[-st, 0.0, ct], [0.0, 0.0, 0.0], [-ct, 0.0, -st]])
    dRx = np.array([[0.0, 0.0, 0.0], [0.0, -sp, -cp], [0.0, cp, -sp]])
    RyRx = Ry @ Rx
    return Rz @ RyRx, dRz @ RyRx, Rz @ dRy @ Rx, Rz @ Ry @ dRx


# ------------------------------------------------------------------------------------- process model
def process(x: np.ndarray, gyro: np.ndarray, accel: np.ndarray, dt: float, with_rotation: bool = False):
    """``x_k = f(x_{k-1}, u)`` (Euler integration) and ``A = df/dx`` of the continuous model (F = I + A dt);
    also ``R(psi, theta, phi)`` when ``with_rotation``."""
    psi, theta, phi = x[2], x[3], x[4]
    p, q, r = gyro
    ct, st, cp, sp = math.cos(theta), math.sin(theta), math.cos(phi), math.sin(phi)
    tt = st / ct
    qs_rc = q * sp + r * cp
    qc_rs = q * cp - r * sp
    psi_dot, theta_dot, phi_dot = qs_rc / ct, qc_rs, p + qs_rc * tt
    R, dRpsi, dRth, dRph = _rot_and_derivatives(psi, theta, phi)
    a = R @ accel  # a_NED = R f + g; g is along down only, so it enters neither a_N nor a_E
    aN, aE = a[0], a[1]
    xn = np.array([x[0] + x[5] * dt, x[1] + x[6] * dt, psi + psi_dot * dt, theta + theta_dot * dt,
                   phi + phi_dot * dt, x[5] + aE * dt, x[6] + aN * dt])
    A = np.zeros((7, 7))
    A[0, 5] = A[1, 6] = 1.0
    A[2, 3] = qs_rc * st / (ct * ct)
    A[2, 4] = qc_rs / ct
    A[3, 4] = -qs_rc
    A[4, 3] = qs_rc / (ct * ct)
    A[4, 4] = qc_rs * tt
    da = np.column_stack([dRpsi @ accel, dRth @ accel, dRph @ accel])  # d a_NED / d (psi, theta, phi)
    A[5, 2:5] = da[1]
    A[6, 2:5] = da[0]
    return (xn, A, R) if with_rotation else (xn, A)


def process_noise(x: np.ndarray, dt: float, gyro_nd: float, accel_nd: float, R: np.ndarray | None = None) -> np.ndarray:
    """``Q_d = G Qc G^T dt``: gyro white noise through the Euler-rate map E, accel noise through R."""
    psi, theta, phi = x[2], x[3], x[4]
    ct, st, cp, sp = math.cos(theta), math.sin(theta), math.cos(phi), math.sin(phi)
    E = np.array([[0.0, sp / ct, cp / ct], [0.0, cp, -sp], [1.0, sp * st / ct, cp * st / ct]])
    if R is None:
        R = _rot_and_derivatives(psi, theta, phi)[0]
    Rh = R[[1, 0]]  # rows E, N in the state order
    Q = np.zeros((7, 7))
    Q[2:5, 2:5] = (gyro_nd * gyro_nd * dt) * (E @ E.T)
    Q[5:7, 5:7] = (accel_nd * accel_nd * dt) * (Rh @ Rh.T)
    return Q


# -------------------------------------------------------------------------------- measurement models
def h_gnss(x: np.ndarray, lever: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Antenna ``[P_E, P_N] + (R l)_{E,N}`` and its Jacobian (2 x 7)."""
    if not lever.any():
        return h_position(x)
    R, dRpsi, dRth, dRph = _rot_and_derivatives(x[2], x[3], x[4])
    arm = R @ lever
    H = np.zeros((2, 7))
    H[0, 0] = H[1, 1] = 1.0
    d = np.column_stack([dRpsi @ lever, dRth @ lever, dRph @ lever])
    H[0, 2:5], H[1, 2:5] = d[1], d[0]
    return np.array([x[0] + arm[1], x[1] + arm[0]]), H


def h_position(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    H = np.zeros((2, 7))
    H[0, 0] = H[1, 1] = 1.0
    return np.array([x[0], x[1]]), H


def h_speed(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Speed along body x, ``(cos psi V_N + sin psi V_E) / cos theta`` (the velocity follows the pitch)."""
    cs, ss, ct, st = math.cos(x[2]), math.sin(x[2]), math.cos(x[3]), math.sin(x[3])
    fwd = cs * x[6] + ss * x[5]
    H = np.zeros((1, 7))
    H[0, 2] = (-ss * x[6] + cs * x[5]) / ct
    H[0, 3] = fwd * st / (ct * ct)
    H[0, 5] = ss / ct
    H[0, 6] = cs / ct
    return np.array([fwd / ct]), H


def h_lateral(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal velocity across the heading, ``-sin psi V_N + cos psi V_E`` (non-holonomic: 0)."""
    cs, ss = math.cos(x[2]), math.sin(x[2])
    H = np.zeros((1, 7))
    H[0, 2] = -cs * x[6] - ss * x[5]
    H[0, 5] = cs
    H[0, 6] = -ss
    return np.array([-ss * x[6] + cs * x[5]]), H


def h_vo_rotation(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Euler-angle change since the clone: ``e_now - e_clone`` (3 x 12)."""
    H = np.zeros((3, N_STATE + N_CLONE))
    H[:, 2:5] = np.eye(3)
    H[:, 9:12] = -np.eye(3)
    return x[2:5] - x[9:12], H


def h_vo_direction(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bearing of the displacement since the clone, relative to the clone's heading (1 x 12)."""
    dE, dN = x[0] - x[7], x[1] - x[8]
    r2 = dE * dE + dN * dN
    H = np.zeros((1, N_STATE + N_CLONE))
    H[0, 0], H[0, 1] = dN / r2, -dE / r2
    H[0, 7], H[0, 8] = -dN / r2, dE / r2
    H[0, 9] = -1.0
    return np.array([math.atan2(dE, dN) - x[9]]), H


class EkfSensorFusion:
    """The document's ``EKFSensorFusion`` class: ``initialization``, ``predict``, one update per sensor."""

    def __init__(self, gyro_noise_density: float, accel_noise_density: float) -> None:
        """Densities of the white noise driving the attitude [rad/s/sqrt(Hz)] and velocity [m/s^2/sqrt(Hz)]."""
        self.gyro_nd = gyro_noise_density
        self.accel_nd = accel_noise_density
        self.x = np.zeros(N_STATE)
        self.P = np.eye(N_STATE)
        self.has_clone = False
        self._eye = {N_STATE: np.eye(N_STATE), N_STATE + N_CLONE: np.eye(N_STATE + N_CLONE)}

    # The document passes p0, q0, r0 diagonals; here Q and R come from the shared sensor models (densities
    # and per-measurement sigmas), so only the initial state and its covariance remain.
    def initialization(self, x0: np.ndarray, p0_diag: np.ndarray) -> None:
        x0 = np.asarray(x0, float)
        if x0.shape != (N_STATE,):
            raise ValueError(f"the state has {N_STATE} elements, got {x0.shape}")
        self.x = x0.copy()
        self.x[IDX_PSI] = wrap_angle(self.x[IDX_PSI])
        self.P = np.diag(np.asarray(p0_diag, float))
        self.has_clone = False

    @property
    def n(self) -> int:
        return len(self.x)

    def predict(self, gyro: np.ndarray, accel: np.ndarray, dt: float) -> None:
        """Propagate by ``dt`` seconds (a float) with body rates [rad/s] and specific force [m/s^2]."""
        if not dt > 0:
            return
        xs, A, R = process(self.x[:N_STATE], gyro, accel, dt, with_rotation=True)
        F = np.eye(N_STATE) + A * dt
        Q = process_noise(self.x, dt, self.gyro_nd, self.accel_nd, R)
        xs[IDX_PSI] = wrap_angle(xs[IDX_PSI])
        if self.has_clone:  # the clone is static: F = blockdiag(F, I), Q = blockdiag(Q, 0)
            P = self.P
            Pxx = F @ P[:7, :7] @ F.T + Q
            Pxc = F @ P[:7, 7:]
            self.P = np.block([[Pxx, Pxc], [Pxc.T, P[7:, 7:]]])
            self.x[:7] = xs
        else:
            self.P = F @ self.P @ F.T + Q
            self.x = xs
        self.P = 0.5 * (self.P + self.P.T)

    # -------------------------------------------------------------------------------------- updates
    def _update(self, z, h, H, R, gate: float, *, angle_rows=(), t=0.0, sensor="") -> UpdateRecord:
        n = self.n
        if H.shape[1] < n:
            H = np.hstack([H, np.zeros((H.shape[0], n - H.shape[1]))])
        y = np.asarray(z, float) - h
        for i in angle_rows:
            y[i] = wrap_angle(float(y[i]))
        PHt = self.P @ H.T
        S = H @ PHt + R
        S = 0.5 * (S + S.T)
        sol = np.linalg.solve(S, np.column_stack([y, PHt.T]))  # S^-1 [y, H P] in one factorisation
        nis = float(y @ sol[:, 0])
        log_det = float(np.linalg.slogdet(S)[1])
        if not np.isfinite(nis) or nis > gate:
            return UpdateRecord(t, sensor, tuple(y.tolist()), nis, len(y), False, "nis", log_det)
        K = sol[:, 1:].T  # K = P H^T S^-1 (S symmetric)
        self.x = self.x + K @ y
        self.x[IDX_PSI] = wrap_angle(self.x[IDX_PSI])
        if self.has_clone:
            self.x[9] = wrap_angle(self.x[9])
        IKH = self._eye[n] - K @ H
        self.P = IKH @ self.P @ IKH.T + K @ R @ K.T  # Joseph form
        self.P = 0.5 * (self.P + self.P.T)
        return UpdateRecord(t, sensor, tuple(y.tolist()), nis, len(y), True, "", log_det)

    def inflate(self, rows: slice, variance: np.ndarray) -> None:
        """Reset the covariance of some states to ``variance`` (decorrelated): recovery after gate lock-out."""
        idx = np.arange(self.n)[rows]
        self.P[idx, :] = 0.0
        self.P[:, idx] = 0.0
        self.P[idx, idx] = variance

    def update_gnss(self, z_en: np.ndarray, sigma_h: float, lever: np.ndarray, gate: float, t=0.0) -> UpdateRecord:
        h, H = h_gnss(self.x, lever)
        return self._update(z_en, h, H, np.eye(2) * sigma_h**2, gate, t=t, sensor="gnss")

    def update_position(self, z_en: np.ndarray, sigma_en: np.ndarray, gate: float, t=0.0,
                        sensor="vo_position") -> UpdateRecord:
        h, H = h_position(self.x)
        return self._update(z_en, h, H, np.diag(np.asarray(sigma_en) ** 2), gate, t=t, sensor=sensor)

    def update_speed(self, speed: float, sigma: float, gate: float, t=0.0) -> UpdateRecord:
        h, H = h_speed(self.x)
        return self._update([speed], h, H, np.array([[sigma * sigma]]), gate, t=t, sensor="wheel")

    def update_lateral(self, sigma: float, gate: float, t=0.0) -> UpdateRecord:
        h, H = h_lateral(self.x)
        return self._update([0.0], h, H, np.array([[sigma * sigma]]), gate, t=t, sensor="nonholonomic")

    def update_orientation(self, euler: np.ndarray, sigma_rpy: np.ndarray, use_tilt: bool, gate: float,
                           t=0.0) -> UpdateRecord:
        """Absolute attitude (AHRS): the Euler angles ``[psi, theta, phi]`` measured directly (H selects them),
        or the yaw only; ``sigma_rpy`` is roll, pitch, yaw [rad]."""
        rows = [0, 1, 2] if use_tilt else [0]
        H = np.zeros((3, N_STATE))
        H[:, 2:5] = np.eye(3)
        sig = np.asarray(sigma_rpy, float)[[2, 1, 0]]
        H, sig = H[rows], sig[rows]
        z = np.asarray(euler, float)[rows]
        return self._update(z, H @ self.x[:N_STATE], H, np.diag(sig**2), gate, angle_rows=range(len(rows)), t=t,
                            sensor="orientation")

    def update_body_velocity(self, v_body: np.ndarray, sigma: np.ndarray, gate: float, t=0.0) -> UpdateRecord:
        """Wheel odometry's body velocity: forward (:func:`h_speed`) and lateral (:func:`h_lateral`) rows
        (the state has no vertical velocity)."""
        hf, Hf = h_speed(self.x)
        hl, Hl = h_lateral(self.x)
        s = np.asarray(sigma, float)
        return self._update(np.asarray(v_body, float)[:2], np.concatenate([hf, hl]), np.vstack([Hf, Hl]),
                            np.diag(s[:2] ** 2), gate, t=t, sensor="body_velocity")

    # ---------------------------------------------------------------------------------- VO, cloned
    def clone(self) -> None:
        """Start a VO interval: append ``[P_E, P_N, psi, theta, phi]`` and its correlations to the state."""
        base = self.x[:N_STATE]
        J = np.zeros((N_CLONE, N_STATE))
        J[:, :5] = np.eye(5)
        P = self.P[:N_STATE, :N_STATE]
        self.x = np.concatenate([base, base[:5]])
        self.P = np.block([[P, P @ J.T], [J @ P, J @ P @ J.T]])
        self.has_clone = True

    def update_displacement(self, d_en: np.ndarray, sigma_en: np.ndarray, gate: float, t=0.0) -> UpdateRecord:
        """Metric odometry: the east/north displacement since the clone (``P - P_clone``), e.g. between two
        VO positions. Needs :meth:`clone` at the interval's start."""
        if not self.has_clone:
            return UpdateRecord(t, "vo_position", (), float("nan"), 0, False, "no_clone")
        H = np.zeros((2, len(self.x)))
        H[0, 0], H[0, N_STATE], H[1, 1], H[1, N_STATE + 1] = 1.0, -1.0, 1.0, -1.0
        return self._update(np.asarray(d_en, float), H @ self.x, H, np.diag(np.asarray(sigma_en, float) ** 2), gate,
                            t=t, sensor="vo_position")

    def update_odometry_displacement(self, d_fl: np.ndarray, sigma: np.ndarray, gate: float, t=0.0) -> UpdateRecord:
        """The odometry pose's displacement since the clone in the clone's heading frame (forward, right):
        :func:`fusion.estimation.models.body_displacement` with ``R = Rz(psi_clone)`` (the model the graph's
        between factor uses in 3-D). Needs :meth:`clone` at the interval's start."""
        if not self.has_clone:
            return UpdateRecord(t, "body_velocity", (), float("nan"), 0, False, "no_clone")
        x = self.x
        h, J_rot, J_pi, J_pj = body_displacement(euler_zyx_to_rot(x[9], 0.0, 0.0), np.array([x[8], x[7], 0.0]),
                                                 np.array([x[1], x[0], 0.0]))
        H = np.zeros((2, len(x)))
        H[:, IDX_PN], H[:, IDX_PE] = J_pj[:2, 0], J_pj[:2, 1]
        H[:, N_STATE + 1], H[:, N_STATE] = J_pi[:2, 0], J_pi[:2, 1]
        H[:, N_STATE + 2] = J_rot[:2, 2]  # d/dpsi_clone: the right perturbation of Rz(psi) about z
        return self._update(np.asarray(d_fl, float)[:2], h[:2], H, np.diag(np.asarray(sigma, float)[:2] ** 2), gate,
                            t=t, sensor="body_velocity")

    def update_vo(self, body_dR: np.ndarray, body_dir: np.ndarray | None, sigma_rot: float, sigma_dir: float,
                  min_baseline_m: float, gate: float, t=0.0) -> UpdateRecord:
        """Scale-free VO: the body rotation ``c_R_now`` between the clone and now, and the unit direction of
        the body translation (in the clone's body axes). Needs :meth:`clone` at the interval's start."""
        if not self.has_clone:
            return UpdateRecord(t, "vo", (), float("nan"), 0, False, "no_clone")
        e_c = self.x[9:12]
        Rc = euler_zyx_to_rot(*e_c)
        z_rot = wrap_angle(rot_to_euler_zyx(Rc @ body_dR) - e_c)
        h, H = h_vo_rotation(self.x)
        zs, hs, Hs, Rs, angle_rows = [z_rot], [h], [H], [np.full(3, sigma_rot**2)], [0, 1, 2]
        moved = math.hypot(self.x[0] - self.x[7], self.x[1] - self.x[8])
        if body_dir is not None and moved >= min_baseline_m:
            level = euler_zyx_to_rot(0.0, e_c[1], e_c[2]) @ np.asarray(body_dir, float)  # clone's level frame
            if math.hypot(level[0], level[1]) > 0.2:
                hd, Hd = h_vo_direction(self.x)
                zs.append([math.atan2(level[1], level[0])])
                hs.append(hd)
                Hs.append(Hd)
                Rs.append([sigma_dir**2])
                angle_rows.append(3)
        return self._update(np.concatenate(zs), np.concatenate(hs), np.vstack(Hs), np.diag(np.concatenate(Rs)),
                            gate, angle_rows=angle_rows, t=t, sensor="vo")

    # -------------------------------------------------------------------------------------- exports
    def state(self) -> np.ndarray:
        """The document's state ``[P_E, P_N, psi, theta, phi, V_E, V_N]``."""
        return self.x[:N_STATE].copy()

    def covariance(self) -> np.ndarray:
        return self.P[:N_STATE, :N_STATE].copy()

