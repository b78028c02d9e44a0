"""Factors of the graph (GTSAM), built from the shared sensor models (no IO).

Keys: ``X(k)`` Pose3 (body to NED), ``V(k)`` velocity in NED, ``B(k)`` IMU bias, ``S(k)`` the wheel-speed
scale (a 1-vector) at keyframe ``k``, ``M(k)`` the vehicle's mount in the body frame (pitch, yaw; a 2-vector).
"""

from __future__ import annotations

import math

import gtsam
import numpy as np

from fusion.core.frames import GRAVITY_MPS2
from fusion.estimation.inputs import BodyVo
from fusion.estimation.models import SensorModels, body_displacement


def S(k: int) -> int:
    """The wheel-speed scale at keyframe k (a random walk from keyframe to keyframe)."""
    return gtsam.symbol("s", k)


def M(k: int) -> int:
    """The vehicle's mount at keyframe k, (pitch, yaw) [rad] of :func:`vehicle_rotation` (a random walk)."""
    return gtsam.symbol("m", k)


def vehicle_rotation(mount) -> np.ndarray:
    """``body_R_vehicle`` for ``mount = (pitch, yaw)`` [rad]: the vehicle's axes in the body (IMU) frame,
    ``Rz(yaw) Ry(pitch)``. The vehicle frame is the one the non-holonomic rows hold in (x along the motion);
    an IMU mounted tilted or turned in the car has a body frame that is not it (no roll: a turn about x
    leaves "no lateral and no vertical velocity" as it is)."""
    p, y = float(mount[0]), float(mount[1])
    cp, sp, cy, sy = math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]]) @ np.array(
        [[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])


DOWN_SIGMA_UNUSED_M = 1000.0  # "no altitude information" on the down axis of a 3-D position factor


def position_measurement(z: np.ndarray, sigma_ne, sigma_down: float, use_altitude: bool,
                         down_guess: float) -> tuple[np.ndarray, np.ndarray]:
    """A north/east position as a 3-D factor measurement: the measured down and its sigma when altitude is
    used (and finite), else the current down estimate with DOWN_SIGMA_UNUSED_M (no information)."""
    zz = np.array(z, float)
    if use_altitude and np.isfinite(zz[2]):
        sd = sigma_down
    else:
        zz[2], sd = down_guess, DOWN_SIGMA_UNUSED_M
    return zz, np.array([sigma_ne[0], sigma_ne[1], sd])



def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _robust(kind: str, k: float, base):
    if kind == "huber":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(k), base)
    if kind == "cauchy":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(k), base)
    return base


def imu_params(models: SensorModels, integration_sigma: float, accel_nd: float | None = None,
               gyro_nd: float | None = None) -> gtsam.PreintegrationCombinedParams:
    """NED preintegration parameters. ``integration_sigma`` decorrelates the preintegrated position from the
    velocity: below ~3e-3 iSAM2's Cholesky declares even a two-keyframe IMU graph indeterminate (measured on
    the simulator; ``graph.integration_sigma``). ``accel_nd``/``gyro_nd`` replace the white-noise densities
    (the synthesised IMU of the wheel-speed fallback)."""
    n = models.imu
    p = gtsam.PreintegrationCombinedParams.MakeSharedD(GRAVITY_MPS2)
    I3 = np.eye(3)
    p.setAccelerometerCovariance(I3 * (accel_nd or n.accel_noise_density)**2)
    p.setGyroscopeCovariance(I3 * (gyro_nd or n.gyro_noise_density)**2)
    p.setIntegrationCovariance(I3 * integration_sigma**2)
    p.setBiasAccCovariance(I3 * n.accel_random_walk**2)
    p.setBiasOmegaCovariance(I3 * n.gyro_random_walk**2)
    return p


# ----------------------------------------------------------------------------------- custom factors
def body_velocity_factor(kx: int, kv: int, pose: gtsam.Pose3, vel: np.ndarray, speed: float | None,
                         sig_speed: float, sig_lat: float, sig_vert: float, ks: int | None = None,
                         scale: float = 1.0, km: int | None = None, mount=(0.0, 0.0),
                         free: tuple[int, ...] = (0, 1)) -> list[gtsam.LinearContainerFactor]:
    """``Rv^T R^T v = [s * speed, 0, 0]`` (wheel speed + non-holonomic), or rows y, z only without a speed.
    ``Rv = vehicle_rotation(mount)``: the vehicle's axes in the body frame. With ``ks`` the speed scale ``s``
    is a variable (a 1-vector, linearised at ``scale``), else ``s = 1``; with ``km`` the mount is a variable
    (its components ``free`` of (pitch, yaw), linearised at ``mount``; the others fixed), else fixed at
    ``mount``. The speed row and the two non-holonomic rows are separate factors when the mount is a variable
    (a JacobianFactor takes at most three keys; their noise is diagonal: the same information).

    Linearised once, at the keyframe's predicted state (``LinearContainerFactor``, evaluated in C++): a
    Python ``CustomFactor`` here is re-evaluated by iSAM2 at every update and makes each update O(n).
    The linearisation error is second order in the attitude error of the prediction.
    """
    use_scale = ks is not None and speed is not None
    s0 = scale if use_scale else 1.0
    target = np.array([s0 * speed if speed is not None else 0.0, 0.0, 0.0])
    sig = np.array([sig_speed, sig_lat, sig_vert])
    R = pose.rotation().matrix()
    Rvt = vehicle_rotation(mount).T
    vb = R.T @ np.asarray(vel, float)
    vv = Rvt @ vb
    Hp = np.zeros((3, 6))
    Hp[:, :3] = Rvt @ _skew(vb)  # right perturbation: d(R Exp(w))^T v / dw = [R^T v]x
    Hv = Rvt @ R.T
    r0 = vv - target
    point = gtsam.Values()
    point.insert(kx, pose3=pose)  # (by keyword: Values.insert's overloads skipped by name)
    point.insert(kv, np.asarray(vel, float))

    def factor(rows, extra=None):
        noise = gtsam.noiseModel.Diagonal.Sigmas(sig[rows])
        if extra is None:
            return gtsam.LinearContainerFactor(gtsam.JacobianFactor(kx, Hp[rows], kv, Hv[rows], -r0[rows], noise),
                                               point)
        key, H, value = extra
        pt = gtsam.Values(point)
        pt.insert(key, np.asarray(value, float))
        return gtsam.LinearContainerFactor(gtsam.JacobianFactor(kx, Hp[rows], kv, Hv[rows], key, H[rows], -r0[rows],
                                                                noise), pt)

    lateral = [1, 2]
    speed_scale = (ks, np.array([[-speed], [0.0], [0.0]]), [s0]) if use_scale else None
    if km is None:
        return [factor([0, 1, 2] if speed is not None else lateral, speed_scale)]
    out = [factor([0], speed_scale)] if speed is not None else []
    Hm = vehicle_rotation_jacobian(mount, vb)[:, list(free)]
    out.append(factor(lateral, (km, Hm, np.asarray(mount, float)[list(free)])))
    return out


def vehicle_rotation_jacobian(mount, vb: np.ndarray) -> np.ndarray:
    """``d(Rv(mount)^T vb) / d(pitch, yaw)`` (3 x 2), analytic: ``Rv = Rz(yaw) Ry(pitch)``, so
    ``Rv^T vb = Ry^T Rz^T vb`` and each angle's column is its rotation's derivative in that product."""
    p, y = float(mount[0]), float(mount[1])
    cp, sp, cy, sy = math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    ryt = np.array([[cp, 0.0, -sp], [0.0, 1.0, 0.0], [sp, 0.0, cp]])  # Ry(p)^T
    rzt = np.array([[cy, sy, 0.0], [-sy, cy, 0.0], [0.0, 0.0, 1.0]])  # Rz(y)^T
    d_ryt = np.array([[-sp, 0.0, -cp], [0.0, 0.0, 0.0], [cp, 0.0, -sp]])  # d Ry(p)^T / dp
    d_rzt = np.array([[-sy, cy, 0.0], [-cy, -sy, 0.0], [0.0, 0.0, 0.0]])  # d Rz(y)^T / dy
    u = rzt @ vb
    return np.column_stack([d_ryt @ u, ryt @ (d_rzt @ vb)])


def measured_body_velocity_factor(kx: int, kv: int, pose: gtsam.Pose3, vel: np.ndarray, v_body: np.ndarray,
                                  sigma: np.ndarray) -> gtsam.LinearContainerFactor:
    """``R^T v = v_body`` (wheel odometry's body velocity, all three axes), linearised once at the keyframe's
    predicted state like :func:`body_velocity_factor`."""
    R = pose.rotation().matrix()
    vb = R.T @ np.asarray(vel, float)
    Hp = np.zeros((3, 6))
    Hp[:, :3] = _skew(vb)
    r0 = vb - np.asarray(v_body, float)
    point = gtsam.Values()
    point.insert(kx, pose3=pose)
    point.insert(kv, np.asarray(vel, float))
    lin = gtsam.JacobianFactor(kx, Hp, kv, R.T, -r0, gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigma, float)))
    return gtsam.LinearContainerFactor(lin, point)


def body_displacement_factor(ki: int, kj: int, pose_i: gtsam.Pose3, pose_j: gtsam.Pose3, d_body: np.ndarray,
                             cov: np.ndarray) -> gtsam.LinearContainerFactor:
    """Odometry displacement ``R_i^T (p_j - p_i) = d_body`` (:func:`fusion.estimation.models.body_displacement`,
    the model the EKF's clone update shares) between keyframes i and j, with covariance ``cov`` (3 x 3, body
    frame of i). Linearised once at the given (filtered) poses like :func:`body_velocity_factor`. Pose3
    tangents ``[w, v]`` (``R Exp(w)``, ``t + R v``): ``dh/dw_i = [h]x``, ``dh/dv_i = -R_i^T R_i = -I``,
    ``dh/dv_j = R_i^T R_j``."""
    Ri, Rj = pose_i.rotation().matrix(), pose_j.rotation().matrix()
    h, J_rot, J_pi, J_pj = body_displacement(Ri, pose_i.translation(), pose_j.translation())
    Hi = np.hstack([J_rot, J_pi @ Ri])
    Hj = np.hstack([np.zeros((3, 3)), J_pj @ Rj])
    r0 = h - np.asarray(d_body, float)
    W = np.linalg.inv(np.linalg.cholesky(np.asarray(cov, float) + 1e-12 * np.eye(3)))  # whitened by hand
    point = gtsam.Values()
    point.insert(ki, pose3=pose_i)
    point.insert(kj, pose3=pose_j)
    return gtsam.LinearContainerFactor(gtsam.JacobianFactor(ki, W @ Hi, kj, W @ Hj, -W @ r0,
                                                            gtsam.noiseModel.Unit.Create(3)), point)


def displacement_factor(ki: int, kj: int, d_ne: np.ndarray, model) -> gtsam.CustomFactor:
    """North/east displacement ``p_j - p_i`` (world frame) between two keyframe positions, with analytic
    Jacobians (Pose3 perturbs its translation in body axes: ``d t / d v = R``). A Python factor, so iSAM2
    re-evaluates it whenever it relinearises one of its poses; metric odometry comes at ~1 Hz, so that is cheap."""
    d_ne = np.asarray(d_ne, float)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        pi, pj = values.atPose3(this.keys()[0]), values.atPose3(this.keys()[1])
        if jacobians is not None:
            Hi, Hj = np.zeros((2, 6)), np.zeros((2, 6))
            Hi[:, 3:] = -pi.rotation().matrix()[:2]
            Hj[:, 3:] = pj.rotation().matrix()[:2]
            jacobians[0], jacobians[1] = Hi, Hj
        return (pj.translation() - pi.translation())[:2] - d_ne

    return gtsam.CustomFactor(model, [ki, kj], error)


def _numeric_jacobians(fn, values: gtsam.Values, keys, eps: float = 1e-6):
    """Central differences of ``fn(values)`` over each key (Pose3 by retract, vectors by addition)."""
    out = []
    for key in keys:
        try:
            base = values.atPose3(key)
            dim, is_pose = 6, True
        except RuntimeError:
            base = values.atVector(key)
            dim, is_pose = len(base), False
        cols = []
        for i in range(dim):
            d = np.zeros(dim)
            d[i] = eps
            vp, vm = gtsam.Values(values), gtsam.Values(values)
            if is_pose:
                vp.update(key, base.retract(d))
                vm.update(key, base.retract(-d))
            else:
                vp.update(key, base + d)
                vm.update(key, base - d)
            cols.append((fn(vp) - fn(vm)) / (2 * eps))
        out.append(np.column_stack(cols))
    return out


def _central_differences(fn, args: list, eps: float = 1e-6) -> list[np.ndarray]:
    """:func:`_numeric_jacobians` of ``fn(*args)`` over each argument (a ``Pose3`` by retract, a vector by
    addition): the same perturbations and quotients, without copying a ``gtsam.Values`` per evaluation."""
    out = []
    for a, base in enumerate(args):
        is_pose = isinstance(base, gtsam.Pose3)
        dim = 6 if is_pose else len(base)
        cols = []
        for i in range(dim):
            d = np.zeros(dim)
            d[i] = eps
            plus, minus = list(args), list(args)
            if is_pose:
                plus[a], minus[a] = base.retract(d), base.retract(-d)
            else:
                plus[a], minus[a] = base + d, base - d
            cols.append((fn(*plus) - fn(*minus)) / (2 * eps))
        out.append(np.column_stack(cols))
    return out


def vo_factors(ki: int, kj: int, vo: BodyVo, pose_i: gtsam.Pose3, pose_j: gtsam.Pose3, sigma_rot: float,
               sigma_dir: float, use_direction: bool, robust: tuple[str, float] = ("none", 1.0)) -> list:
    """Scale-free monocular VO between two keyframe poses.

    - Relative rotation: a ``BetweenFactorPose3`` whose translation sigma is 1 km, so only
      ``Log(dR^-1 R_i^T R_j)`` counts (C++, exact).
    - Translation direction (when the baseline allows): ``R_i^T (p_j - p_i) / |.|`` against the measured
      unit vector, in the 2-D tangent plane of the measurement; linearised at the keyframes' predicted
      poses (``LinearContainerFactor``, C++; a Python factor is re-evaluated at every iSAM2 update).
    """
    rel_t = pose_i.rotation().unrotate(pose_j.translation() - pose_i.translation())
    model = _robust(robust[0], robust[1], gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_rot] * 3 + [1e3] * 3)))
    between = gtsam.BetweenFactorPose3(ki, kj, gtsam.Pose3(gtsam.Rot3(vo.dR), rel_t), model)
    out = [between]
    u = vo.direction
    if not use_direction or u is None:
        return out
    a = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    b1 = np.cross(u, a)
    b1 /= np.linalg.norm(b1)
    b2 = np.cross(u, b1)

    def residual(pi: gtsam.Pose3, pj: gtsam.Pose3) -> np.ndarray:
        d = pi.rotation().unrotate(pj.translation() - pi.translation())
        dd = d / max(np.linalg.norm(d), 1e-9)
        return np.array([b1 @ dd, b2 @ dd])

    point = gtsam.Values()
    point.insert(ki, pose3=pose_i)
    point.insert(kj, pose3=pose_j)
    pi0, pj0 = point.atPose3(ki), point.atPose3(kj)
    Ji, Jj = _central_differences(residual, [pi0, pj0])
    w = 1.0 / sigma_dir
    lin = gtsam.JacobianFactor(ki, w * Ji, kj, w * Jj, -w * residual(pi0, pj0), gtsam.noiseModel.Unit.Create(2))
    out.append(gtsam.LinearContainerFactor(lin, point))
    return out


def late_position_jacobians(pim: gtsam.PreintegratedCombinedMeasurements, x: gtsam.Pose3,
                            lever: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians (3 x 6, 3 x 3) of the lever arm's position predicted from state ``(x, v)`` through ``pim``
    (GTSAM's ``predict`` with the preintegration's own bias and no Coriolis term):
    ``p + R dP + v dt + g dt^2 / 2 + R dR lever``. With the pose's right perturbation
    ``(R Exp(w), p + R rho)`` that is ``-R [dP + dR lever]x`` in ``w``, ``R`` in ``rho`` and ``dt I`` in ``v``."""
    R = x.rotation().matrix()
    u = pim.deltaPij() + pim.deltaRij().rotate(np.asarray(lever, float))
    return np.hstack([-R @ _skew(u), R]), pim.deltaTij() * np.eye(3)


def late_position_factor(kx: int, kv: int, pim: gtsam.PreintegratedCombinedMeasurements, bias,
                         z: np.ndarray, lever: np.ndarray, sigmas: np.ndarray, pose: gtsam.Pose3,
                         vel: np.ndarray) -> gtsam.LinearContainerFactor:
    """A position measured between keyframes: the state at its time is the keyframe's propagated by the IMU
    preintegrated up to that time (bias held at its estimate when the measurement came).

    Linearised once at the keyframe's current estimate (``LinearContainerFactor``, evaluated in C++; a Python
    factor would be re-evaluated at every iSAM2 update), with :func:`late_position_jacobians` (so ``bias`` is
    the one ``pim`` was integrated with). No robust kernel: the measurement is weighted as a Gaussian at the
    linearisation point."""

    def residual(x: gtsam.Pose3, v: np.ndarray) -> np.ndarray:
        nav = pim.predict(gtsam.NavState(x, v), bias)
        p = nav.pose()
        return p.translation() + p.rotation().rotate(lever) - z

    point = gtsam.Values()
    point.insert(kx, pose3=pose)
    point.insert(kv, np.asarray(vel, float))
    x0, v0 = point.atPose3(kx), point.atVector(kv)
    r0 = residual(x0, v0)
    Jx, Jv = late_position_jacobians(pim, x0, lever)
    w = 1.0 / np.asarray(sigmas, float)
    lin = gtsam.JacobianFactor(kx, w[:, None] * Jx, kv, w[:, None] * Jv, -w * r0, gtsam.noiseModel.Unit.Create(3))
    return gtsam.LinearContainerFactor(lin, point)
