"""Run the EKF baseline over prepared inputs: multi-rate, each sensor updated at its own time (no IO)."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from fusion.config import EkfConfig
from fusion.core.frames import wrap_angle
from fusion.estimation.ekf import N_STATE, UpdateRecord
from fusion.estimation.ekf_learn import EkfLearning
from fusion.estimation.init import initial_state
from fusion.estimation.inputs import Inputs
from fusion.estimation.models import EKF_DOWN_NOTE, EKF_DOWN_NOTE_OFF, DownFilter, chi2_gate, ekf_down
from fusion.estimation.reopen import GnssReopen, lockout_note, update_gnss
from fusion.estimation.result import RunResult, Trajectory

NHC_GATE_PROBABILITY = 0.9999
# event kinds in processing order at equal times: measurements first, then a new VO clone
_GNSS, _WHEEL, _NHC, _VOPOS, _VO, _CLONE, _DISP, _DCLONE = range(8)  # at one time: an update before a clone


def _every(t: np.ndarray, rate_hz: float) -> list[int]:
    """Indices of samples at least ``1 / rate_hz`` apart (the first one kept)."""
    keep, last = [], -np.inf
    for i, ti in enumerate(t):
        if ti - last >= 1.0 / rate_hz - 1e-9:
            keep.append(i)
            last = ti
    return keep


def _events(inputs: Inputs, t_init: float, wheel_rate_hz: float) -> list[tuple[float, int, int]]:
    ev = []
    if inputs.gnss is not None:
        ev += [(float(t), _GNSS, i) for i, t in enumerate(inputs.gnss.t) if t > t_init]
    if inputs.wheel is not None:
        tw = inputs.wheel.stamp_s
        ev += [(float(tw[i]), _WHEEL, i) for i in _every(tw, wheel_rate_hz) if tw[i] > t_init]
    nhc = inputs.models.cfg.nonholonomic
    if nhc.enabled:
        t_end = float(inputs.imu.stamp_s[-1])
        # the session's grid: start + k (start + dt - start), every point up to the last IMU sample
        start = t_init + 1.0 / nhc.rate_hz
        step = (start + 1.0 / nhc.rate_hz) - start
        grid = start + np.arange(int(np.floor((t_end - start) / step)) + 2) * step
        ev += [(float(t), _NHC, 0) for t in grid[grid <= t_end]]
    if inputs.vo_position is not None:
        ev += [(float(t), _VOPOS, i) for i, t in enumerate(inputs.vo_position.t) if t > t_init]
    for i, m in enumerate(inputs.vo):
        if m.t0 >= t_init:
            ev.append((m.t0, _CLONE, i))
            ev.append((m.t1, _VO, i))
    if not inputs.vo:  # the state has one clone: the camera VO's, when there is one
        for i, d in enumerate(inputs.vo_displacement):
            if d.t0 >= t_init:
                ev.append((d.t0, _DCLONE, i))
                ev.append((d.t1, _DISP, i))
    ev.sort()
    return ev


def noise_densities(models, cfg: EkfConfig) -> tuple[float, float]:
    """White noise plus the residual bias as Gauss-Markov-equivalent white noise (density^2 = 2 sigma^2 tau)."""
    gyro_nd = float(np.hypot(models.imu.gyro_noise_density,
                             cfg.residual_gyro_bias_radps * np.sqrt(2 * cfg.residual_bias_tau_s)))
    accel_nd = float(np.hypot(models.imu.accel_noise_density,
                              cfg.residual_accel_bias_mps2 * np.sqrt(2 * cfg.residual_bias_tau_s)))
    return gyro_nd, accel_nd


def initial_doc_state(init) -> tuple[np.ndarray, np.ndarray]:
    """The shared initial state (fusion.estimation.init) as the document's x0 and P0 diagonal."""
    yaw, pitch, roll = init.euler
    x0 = np.array([init.p_ned[1], init.p_ned[0], yaw, pitch, roll, init.v_ned[1], init.v_ned[0]])
    sp, sv, sa = init.sigma_p, init.sigma_v, init.sigma_att
    return x0, np.array([sp[1], sp[0], sa[2], sa[1], sa[0], sv[1], sv[0]]) ** 2


def run_ekf(inputs: Inputs, cfg: EkfConfig, progress: Callable[[float], None] | None = None, *,
            batch: bool = True, dtype=np.float64) -> RunResult:
    """``cfg.backend`` picks the filter (fusion.estimation.ekf_cpp); with the C++ one, ``batch`` runs the whole
    loop below in C++ (fusion/rt/runner.hpp), else this loop drives the C++ filter step by step; ``dtype``
    float32 runs the C++ filter in float (its accuracy cost: scripts/bench.py ekf_cpp)."""
    from fusion.estimation.ekf_cpp import filter_class, resolve_backend, run_events

    wall0 = time.perf_counter()
    backend = resolve_backend(cfg.backend)
    models = inputs.models
    sc = models.cfg
    init = initial_state(inputs)
    gyro_nd, accel_nd = noise_densities(models, cfg)
    ekf = filter_class(backend, dtype)(gyro_nd, accel_nd)
    x0, p0_diag = initial_doc_state(init)
    ekf.initialization(x0, p0_diag)
    down = float(init.p_ned[2])

    imu = inputs.imu
    ts, gyr, acc = imu.stamp_s, imu.gyro_radps, imu.accel_mps2
    k0 = int(np.searchsorted(ts, init.t, side="right")) - 1
    events = _events(inputs, init.t, cfg.wheel_rate_hz)
    gates = {"gnss": chi2_gate(sc.gnss.gate_probability, 2), "wheel": chi2_gate(sc.wheel.gate_probability, 1),
             "nhc": chi2_gate(NHC_GATE_PROBABILITY, 1),
             "vo_position": chi2_gate(sc.vo_position.gate_probability, 2)}
    updates: list[UpdateRecord] = []
    notes = list(inputs.notes)
    if inputs.vo and inputs.vo_displacement:
        notes.append("EKF: the VO-position displacements are not used (its one clone serves the camera VO)")
    out_dt = 1.0 / cfg.output_rate_hz if cfg.output_rate_hz else 0.0
    rec_t, rec_x, rec_P = [], [], []
    t_now = init.t
    last_out = -np.inf
    clone_t = None
    e = 0
    n_ev = len(events)
    sigma_rot, sigma_dir = np.radians(sc.vo.sigma_rotation_deg), np.radians(sc.vo.sigma_direction_deg)

    def advance(t_to: float, k: int) -> None:
        nonlocal t_now
        while t_now < t_to - 1e-12:
            dt = min(t_to - t_now, cfg.max_dt_s)
            ekf.predict(learn.gyro(gyr[k]), acc[k], dt)
            t_now += dt

    reopen = GnssReopen.from_config(cfg, init.t)
    learn = EkfLearning(cfg, sc.wheel)

    def apply(kind: int, i: int, t: float, k: int) -> None:
        """One event; an accepted update's heading correction feeds the gyro z bias estimate (``ekf_learn``)."""
        n = len(updates)
        psi0 = float(ekf.state()[2]) if learn.bias_on else 0.0
        if apply_one(kind, i, t) is not False and learn.bias_on and len(updates) > n and updates[-1].accepted:
            x = ekf.state()
            learn.correction(t, wrap_angle(float(x[2]) - psi0), float(np.hypot(x[5], x[6])), float(gyr[k][2]))

    def apply_one(kind: int, i: int, t: float) -> bool:
        """Apply one event; False when it was the update that re-opened the gate (not a bias correction)."""
        nonlocal clone_t
        if kind == _GNSS:
            g = inputs.gnss
            if g.reason[i]:
                updates.append(UpdateRecord(t, "gnss", (), float("nan"), 2, False, str(g.reason[i])))
                return
            z = np.array([g.ned[i, 1], g.ned[i, 0]])
            rec, note = update_gnss(ekf, reopen, z, float(g.sigma_h[i]), models.lever_arm_m, gates["gnss"], t)
            learn.gnss(t, rec.accepted, float(g.speed_mps[i]))
            updates.append(rec)
            if note:
                notes.append(note)
                return False
        elif kind == _WHEEL:
            w = inputs.wheel
            v = float(w.speed_mps[i])
            v, sigma = learn.wheel(t, v, models.wheel_sigma(v))
            updates.append(ekf.update_speed(v, sigma, gates["wheel"], t))
        elif kind == _NHC:
            updates.append(ekf.update_lateral(sc.nonholonomic.sigma_lateral_mps, gates["nhc"], t))
        elif kind == _VOPOS:
            v = inputs.vo_position
            updates.append(ekf.update_position(np.array([v.ned[i, 1], v.ned[i, 0]]), v.sigma[i, [1, 0]],
                                               gates["vo_position"], t))
        elif kind in (_CLONE, _DCLONE):
            ekf.clone()
            clone_t = t
        elif kind == _DISP:
            d = inputs.vo_displacement[i]
            if clone_t is None or abs(clone_t - d.t0) > 1e-6:
                updates.append(UpdateRecord(t, "vo_position", (), float("nan"), 0, False, "no_clone"))
            else:
                updates.append(ekf.update_displacement(np.array([d.d_ne[1], d.d_ne[0]]), d.sigma_ne[[1, 0]],
                                                       gates["vo_position"], t))
        elif kind == _VO:
            m = inputs.vo[i]
            if m.reason:
                updates.append(UpdateRecord(t, "vo", (), float("nan"), 0, False, m.reason))
            elif clone_t is None or abs(clone_t - m.t0) > 1e-6:
                updates.append(UpdateRecord(t, "vo", (), float("nan"), 0, False, "no_clone"))
            else:
                dof = 4 if m.direction is not None else 3
                updates.append(ekf.update_vo(m.dR, m.direction, sigma_rot, sigma_dir, sc.vo.min_baseline_m,
                                             chi2_gate(sc.vo.gate_probability, dof), t))

    n_imu = len(ts)
    report_every = max(1, (n_imu - k0) // 200)
    if backend == "cpp" and batch:  # the same loop in C++, one call per progress step
        rec_t, rec_x, rec_P, cpp_updates, lockouts, learnt_cpp = run_events(inputs, events, dict(
            gyro_nd=gyro_nd, accel_nd=accel_nd, x0=x0, p0_diag=p0_diag, t_init=init.t, k0=k0,
            max_dt=cfg.max_dt_s, out_dt=out_dt, max_consecutive_rejections=cfg.max_consecutive_rejections,
            reopen_consistent_fixes=cfg.reopen_consistent_fixes, reopen_sigma=cfg.reopen_sigma,
            reopen_velocity_error=cfg.reopen_velocity_error_mps, reopen_accel_error=cfg.reopen_accel_error_mps2,
            gate_gnss=gates["gnss"], gate_wheel=gates["wheel"], gate_nhc=gates["nhc"], gate_vopos=gates["vo_position"],
            lever=models.lever_arm_m, sigma_lateral=sc.nonholonomic.sigma_lateral_mps, sigma_rot=sigma_rot,
            sigma_dir=sigma_dir, min_baseline=sc.vo.min_baseline_m,
            vo_gate=lambda dof: chi2_gate(sc.vo.gate_probability, dof), **learn.cpp_params()), progress, dtype)
        updates += cpp_updates
        notes += [lockout_note(t, c) for t, c in lockouts]
        learn.set_learnt(*learnt_cpp)
        n_imu = 0  # the loop below has nothing left to do
    for k in range(max(k0, 0), n_imu - 1):
        t_next = ts[k + 1]
        while e < n_ev and events[e][0] <= t_next:
            t_ev, kind, i = events[e]
            advance(t_ev, k)
            apply(kind, i, t_ev, k)
            e += 1
        advance(t_next, k)
        if t_now - last_out >= out_dt - 1e-9:
            rec_t.append(t_now)
            rec_x.append(ekf.state())
            rec_P.append(ekf.covariance())
            last_out = t_now
        if progress is not None and (k - k0) % report_every == 0:
            progress((k - k0) / max(n_imu - 1 - k0, 1))
    t_arr = np.asarray(rec_t)
    X = np.asarray(rec_x).reshape(-1, N_STATE)
    n_imu = len(ts)
    fix_t, fix_down = np.zeros(0), np.zeros(0)
    if sc.gnss.use_altitude and inputs.gnss is not None and len(inputs.gnss):
        acc_t = np.array([u.t for u in updates if u.sensor == "gnss" and u.accepted])
        i = np.searchsorted(inputs.gnss.t, acc_t) if len(acc_t) else np.zeros(0, int)
        order = np.argsort(acc_t, kind="stable")
        fix_t, i = acc_t[order], i[order]
        filt = DownFilter(init.t, down, float(init.sigma_p[2]), cfg.down_rate_sigma_mps)
        fix_down = np.array([filt.update(float(t), float(inputs.gnss.ned[j, 2] - models.lever_arm_m[2]),
                                         float(inputs.gnss.sigma_v[j])) if np.isfinite(inputs.gnss.ned[j, 2])
                             else np.nan for t, j in zip(fix_t, i)])
    traj = Trajectory.from_doc_state("ekf", t_arr, X, ekf_down(t_arr, fix_t, fix_down, down), np.asarray(rec_P),
                                     causal=True)
    learnt = [learn.note()] if learn.note() else []
    wall = time.perf_counter() - wall0
    span = float(ts[-1] - init.t)
    return RunResult("ekf", {"ekf": traj}, updates,
                     {"wall_s": wall, "data_s": span, "realtime_factor": span / wall if wall > 0 else float("inf"),
                      "imu_steps": n_imu - 1 - max(k0, 0)},
                     notes + [EKF_DOWN_NOTE if sc.gnss.use_altitude else EKF_DOWN_NOTE_OFF] + learnt, init.how)
