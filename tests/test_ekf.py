"""EKF baseline: each correction of the document, linear-case equality, Jacobians, gating, consistency."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from fusion.config import Config, EkfConfig
from fusion.core.metrics import nees
from fusion.estimation import ekf as E
from fusion.estimation.ekf import EkfSensorFusion
from fusion.tools.pipeline import run_dataset
from fusion.sim.config import load_scenario
from fusion.sim.simulate import simulate

G = 9.80665
LEVEL_REST = np.array([0.0, 0.0, -G])  # specific force of a level body at rest (FRD)

# a clean simulation: no deterministic IMU biases, no wheel (its scale error is not in the 7-state model)
CLEAN = {"duration_s": 60.0, "wheel": {"enabled": False},
         "imu": {"accel_static_bias": [0, 0, 0], "gyro_static_bias": [0, 0, 0],
                 "accelerometer_random_walk": 1e-9, "gyroscope_random_walk": 1e-12}}
EXACT = Config(ekf=EkfConfig(residual_gyro_bias_radps=0, residual_accel_bias_mps2=0))


def _ekf(x0=None, p0=1.0):
    f = EkfSensorFusion(1.7e-4, 2e-3)
    f.initialization(np.zeros(7) if x0 is None else np.asarray(x0, float), np.full(7, p0))
    return f


# ------------------------------------------------------------------ the document's errors, one test each
def test_correction_delta_t_is_a_float_cycle_time():
    """Listing: ``static constexpr int DELTA_T = 0.01`` is 0, so nothing would ever move."""
    f = _ekf([0, 0, 0, 0, 0, 10.0, 0])
    f.predict(np.zeros(3), LEVEL_REST, 0.01)
    assert f.x[E.IDX_PE] == pytest.approx(0.1, abs=1e-12)
    assert int(0.01) == 0  # what the listing computes


def test_correction_vertical_acceleration_is_not_added_to_horizontal_velocity():
    """Document: ``V_E += (a_E + a_D) dt``, ``V_N += (a_N + a_D) dt``. A 2 m/s^2 climb must not move V_E, V_N."""
    f = _ekf()
    f.predict(np.zeros(3), LEVEL_REST + np.array([0, 0, -2.0]), 0.01)
    assert f.x[E.IDX_VE] == pytest.approx(0.0, abs=1e-12) and f.x[E.IDX_VN] == pytest.approx(0.0, abs=1e-12)


def test_correction_one_discretisation_of_the_covariance():
    """``P = F P F^T + Q_d`` with ``F = I + A dt``; the document's ``P + dt (F P + P F^T + Q)`` with the
    discrete F differs (it even doubles P at dt -> 0: ``P + dt (2P)`` is not P)."""
    x = np.array([1.0, 2.0, 0.3, 0.05, -0.02, 5.0, 3.0])
    f = _ekf(x, 0.1)
    P0 = f.P.copy()
    gyro, acc, dt = np.array([0.01, -0.02, 0.2]), np.array([0.5, 0.3, -9.7]), 0.01
    _, A = E.process(x, gyro, acc, dt)
    F = np.eye(7) + A * dt
    expected = F @ P0 @ F.T + E.process_noise(x, dt, f.gyro_nd, f.accel_nd)
    f.predict(gyro, acc, dt)
    assert np.allclose(f.P, expected, atol=1e-15)
    document = P0 + dt * (F @ P0 + P0 @ F.T + E.process_noise(x, dt, f.gyro_nd, f.accel_nd))
    assert np.abs(document - expected).max() > 1e-3


def test_correction_h_maps_the_state_to_each_sensor():
    """Document: ``H = I(7x7)`` against ``[P_E^GNSS, P_N^GNSS, P_E^CAM, ...]``. The GNSS model is 2x7, with the
    lever arm's attitude terms."""
    x = np.array([1.0, 2.0, 0.5, 0.0, 0.0, 0.0, 0.0])
    h, H = E.h_gnss(x, np.array([1.0, 0.0, -1.5]))
    assert H.shape == (2, 7)
    assert np.allclose(H[:, :2], np.eye(2)) and np.abs(H[:, 2]).max() > 0.1  # yaw moves the antenna
    assert h == pytest.approx([1.0 + np.sin(0.5), 2.0 + np.cos(0.5)])


def test_correction_each_sensor_updates_alone_when_it_arrives():
    """GNSS at 10 Hz and VO at 30 fps never coincide: a GNSS update needs no VO measurement."""
    f = _ekf()
    rec = f.update_gnss(np.array([0.5, -0.5]), 1.0, np.zeros(3), np.inf)
    assert rec.accepted and f.x[0] > 0 and f.x[1] < 0 and f.x[2] == 0.0


def test_correction_mono_vo_is_scale_free():
    """Metric use of mono VO positions is wrong; the update uses only rotation and direction, so scaling the
    VO translation by 100 changes nothing."""
    outs = []
    for scale in (1.0, 100.0):
        f = _ekf([0, 0, 0.1, 0, 0, 10.0, 0.0], 0.01)
        f.clone()
        for _ in range(10):
            f.predict(np.array([0, 0, 0.05]), LEVEL_REST, 0.01)
        dR = E.euler_zyx_to_rot(0.004, 0.0, 0.0)
        t = scale * np.array([0.0, 1.0, 0.0])  # body frame: the vehicle moved east relative to its heading
        rec = f.update_vo(dR, t / np.linalg.norm(t), np.radians(0.2), np.radians(3), 0.5, np.inf)
        assert rec.accepted and rec.dof == 4
        outs.append(f.x.copy())
    assert np.allclose(outs[0], outs[1], atol=1e-12)


def test_correction_all_seven_states_are_initialised():
    """Listing: ``x_ = {0,0,0,0,0,0}`` sets 6 of 7 states."""
    f = EkfSensorFusion(1e-4, 1e-3)
    with pytest.raises(ValueError, match="7 elements"):
        f.initialization(np.zeros(6), np.ones(7))
    f.initialization(np.arange(7.0) * 0.1, np.ones(7))
    assert f.x[6] == pytest.approx(0.6)


# ---------------------------------------------------------------------------------- linear case
def test_linear_case_equals_a_textbook_kalman_filter():
    """With zero specific force and rate the model is linear (constant velocity, attitude decoupled): the EKF
    must equal a textbook KF (standard form, explicit inverse) to 1e-9."""
    rng = np.random.default_rng(4)
    dt, sg, sa = 0.01, 1.7e-4, 2e-3
    x0 = np.array([0.0, 0.0, 0.3, 0.0, 0.0, 3.0, -1.0])
    f = EkfSensorFusion(sg, sa)
    f.initialization(x0, np.array([4.0, 4.0, 0.01, 0.01, 0.01, 1.0, 1.0]))
    x, P = x0.copy(), f.P.copy()
    F = np.eye(7)
    F[0, 5] = F[1, 6] = dt
    Q = E.process_noise(x0, dt, sg, sa)
    for k in range(300):
        f.predict(np.zeros(3), np.zeros(3), dt)
        x, P = F @ x, F @ P @ F.T + Q
        if k % 10 == 9:
            z = np.array([3.0 * k * dt, -1.0 * k * dt]) + rng.normal(0, 0.5, 2)
            H = np.zeros((2, 7))
            H[0, 0] = H[1, 1] = 1.0
            R = np.eye(2) * 0.25
            f.update_gnss(z, 0.5, np.zeros(3), np.inf)
            K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
            x = x + K @ (z - H @ x)
            P = (np.eye(7) - K @ H) @ P
    assert np.abs(f.x - x).max() < 1e-9
    assert np.abs(f.P - P).max() < 1e-9


# ------------------------------------------------------------------------------------ Jacobians
def _fd(fun, x, eps=1e-6):
    return np.column_stack([(fun(x + e) - fun(x - e)) / (2 * eps) for e in np.eye(len(x)) * eps])


@pytest.mark.parametrize("seed", range(5))
def test_jacobians_match_finite_differences(seed):
    rng = np.random.default_rng(seed)
    x = np.concatenate([rng.normal(0, 50, 2), [rng.uniform(-3, 3), rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3)],
                        rng.normal(0, 10, 2)])
    gyro, acc, dt = rng.normal(0, 0.3, 3), rng.normal(0, 2, 3) + LEVEL_REST, 0.01
    _, A = E.process(x, gyro, acc, dt)
    assert np.allclose(_fd(lambda s: E.process(s, gyro, acc, dt)[0], x), np.eye(7) + A * dt, atol=1e-6)
    lever = rng.normal(0, 1, 3)
    for fun in (lambda s: E.h_gnss(s, lever), E.h_speed, E.h_lateral, E.h_position):
        assert np.allclose(_fd(lambda s: fun(s)[0], x), fun(x)[1], atol=1e-6)
    xa = np.concatenate([x, x[:5] + rng.normal(0, 3, 5)])
    for fun in (E.h_vo_rotation, E.h_vo_direction):
        assert np.allclose(_fd(lambda s: fun(s)[0], xa), fun(xa)[1], atol=1e-6)


# ----------------------------------------------------------------------------- simulation runs
def _run(over, seed=0, cfg=EXACT):
    ds, _ = simulate(load_scenario("urban-loop", over), seed)
    r = run_dataset(ds, "ekf", cfg)
    tr = r.trajectories["ekf"]
    gt = ds.recording.ground_truth
    j = np.searchsorted(gt.stamp_s, tr.t - 1e-9)
    return r, tr, gt, j


def test_noiseless_simulation_error_is_small():
    """Noiseless sensors, exact model: horizontal error stays below 0.15 m (measured 0.069 m; the rest is the
    first-order discretisation and the initial tilt estimate)."""
    r, tr, gt, j = _run({**CLEAN, "noiseless": True})
    err = np.abs(tr.p_ned[:, :2] - gt.ned_p_body[j, :2]).max()
    assert err < 0.15, err
    assert all(u.accepted for u in r.updates)


def test_nees_over_20_seeds_is_inside_the_95_percent_interval():
    """Position NEES (2 dof) averaged over 20 seeds and over time: measured 1.76, interval [1.22, 2.97]."""
    vals = []
    for seed in range(20):
        _, tr, gt, j = _run(CLEAN, seed)
        e = np.column_stack([tr.p_ned[:, 1] - gt.ned_p_body[j, 1], tr.p_ned[:, 0] - gt.ned_p_body[j, 0]])
        n = nees(e, tr.doc_cov[:, :2, :2])
        vals.append(n[::100])
    m = min(map(len, vals))
    mean = float(np.mean([v[:m] for v in vals]))
    lo, hi = chi2.ppf(0.025, 40) / 20, chi2.ppf(0.975, 40) / 20
    print(f"EKF position NEES over 20 seeds: {mean:.3f} (95% interval {lo:.2f}..{hi:.2f})")
    assert lo <= mean <= hi


def test_gnss_outlier_of_50_m_is_rejected_by_the_nis_gate():
    over = {**CLEAN, "faults": [{"kind": "gnss_jump", "t0_s": 30.0, "t1_s": 30.05, "offset_ned_m": [50, 0, 0]}]}
    r, tr, gt, j = _run(over)
    at = [u for u in r.updates if u.sensor == "gnss" and abs(u.t - 30.0) < 1e-6]
    assert len(at) == 1 and not at[0].accepted and at[0].reason == "nis" and at[0].nis > 100
    assert np.abs(tr.p_ned[:, :2] - gt.ned_p_body[j, :2]).max() < 5.0


def test_gnss_with_bad_status_is_refused_by_the_condition_evaluator():
    over = {**CLEAN, "gnss": {"multipath": [{"t0_s": 20, "t1_s": 25, "hdop": 9.0, "num_sats": 3,
                                             "outlier_probability": 0.0, "bias_sigma_m": 0.0}]}}
    r, *_ = _run(over)
    bad = [u for u in r.updates if u.sensor == "gnss" and 20 <= u.t < 25]
    assert len(bad) == 50 and all(not u.accepted and u.reason in ("hdop", "satellites") for u in bad)
    assert {u.reason for u in bad} == {"hdop"}  # hdop is checked after satellites and wins


@pytest.mark.realdata
def test_kitti00_full_length(kitti00_dataset):
    """KITTI 00 (gtsam IMU + GPS) end to end; the ATE goes to the test log (-s) and docs/accuracy.md."""
    from conftest import ROOT

    from fusion.config import load_config
    from fusion.core.metrics import evaluate
    from fusion.estimation.inputs import Ablation
    from fusion.tools.dataset import read_dataset

    cfg = load_config(None)  # the default config (no value tuned on this truth)
    ds = read_dataset(kitti00_dataset)
    r = run_dataset(ds, "ekf", cfg)
    tr, gt = r.trajectories["ekf"], ds.recording.ground_truth
    m = evaluate(tr.t, tr.p_ned, tr.q_wxyz, gt.stamp_s, gt.ned_p_body, gt.ned_q_body, align="se3")
    print(f"KITTI 00 EKF: ATE {m['ate']['rmse']:.3f} m (horizontal {m['ate']['horizontal']['rmse']:.3f}) over "
          f"{m['duration_s']:.0f} s, {sum(u.accepted for u in r.updates if u.sensor == 'gnss')} fixes used")
    assert m["duration_s"] > 460
    # default config: measured 0.57 m (0.39 m with the oracle config tuned on this truth); the GPS itself is
    # 0.67 m from the truth
    assert m["ate"]["horizontal"]["rmse"] < 1.0
    assert m["ate"]["rmse"] < 1.0  # the reported down is the fixes' altitude (measured 0.57 m 3-D)
    # 1 fix in 10: the course from two fixes 10 s apart, corrected by the gyro, starts it within one fix
    # interval of the first (the car drives from the start); before, it waited for a straight 10 s (92 s in)
    r10 = run_dataset(ds, "ekf", cfg, ablation=Ablation(gnss_decimate=10))
    t_fix = ds.recording.first("gnss").stamp_s[::10]
    print(f"KITTI 00 EKF, 1 fix in 10: start {r10.init_t - t_fix[0]:.1f} s after the first fix ({r10.init_how})")
    assert r10.init_t == pytest.approx(t_fix[1], abs=1e-6)


def test_wheel_speed_with_a_scale_error_keeps_the_ekf_consistent():
    """CAN speed 1 % too fast, 180 s urban loop: used at 2 Hz with the scale in its sigma, the EKF stays
    consistent (mean NEES < 3) and no worse than without the wheel speed; at the CAN rate with no inflation it
    is overconfident (NEES > 8)."""
    from fusion.config import Config
    from fusion.estimation.inputs import Ablation

    ds, _ = simulate(load_scenario("urban-loop", {"duration_s": 180.0, "wheel": {"scale_error": 0.01}}), 2)
    gt = ds.recording.ground_truth

    def run(cfg, ablation=Ablation()):
        tr = run_dataset(ds, "ekf", cfg, ablation=ablation).trajectories["ekf"]
        j = np.searchsorted(gt.stamp_s, tr.t)
        e = np.column_stack([tr.p_ned[:, 1] - gt.ned_p_body[j, 1], tr.p_ned[:, 0] - gt.ned_p_body[j, 0]])
        return float(np.sqrt(np.mean(np.sum(e**2, 1)))), float(nees(e, tr.doc_cov[:, :2, :2]).mean())

    cfg = Config()
    err, n = run(cfg)
    err_nw, _ = run(cfg, Ablation(no_wheel=True))
    naive = cfg.model_copy(update={
        "ekf": cfg.ekf.model_copy(update={"wheel_rate_hz": 1000.0}),
        "sensors": cfg.sensors.model_copy(update={"wheel": cfg.sensors.wheel.model_copy(update={"scale_sigma": 0.0})})})
    _, n_naive = run(naive)
    print(f"\nEKF with a 1 % wheel scale error: error {err:.3f} m (no wheel {err_nw:.3f}), NEES {n:.2f} (naive {n_naive:.2f})")
    assert n < 3.0 and err <= 1.1 * err_nw
    assert n_naive > 8.0


def test_metric_odometry_constrains_the_displacement_not_the_position():
    """A displacement since the clone (VO positions, relative mode): a consistent one leaves the state where
    it is and shrinks the variance of ``P - P_clone`` below its own sigma squared; the absolute position
    returns to the clone's uncertainty, not below (odometry has no anchor)."""
    f = _ekf([0, 0, 0.0, 0, 0, 0.0, 1.0], 4.0)  # moving north at 1 m/s, 2 m position sigma
    f.clone()
    for _ in range(100):
        f.predict(np.zeros(3), LEVEL_REST, 0.01)
    d_en = f.x[:2] - f.x[7:9]
    x_before, var_before = f.x.copy(), np.diag(f.P)[:2].copy()
    rec = f.update_displacement(d_en, np.array([0.05, 0.05]), np.inf)
    assert rec.accepted and rec.dof == 2 and rec.nis == pytest.approx(0.0, abs=1e-12)
    assert np.allclose(f.x, x_before, atol=1e-12)
    J = np.zeros(len(f.x))
    J[[0, 7]] = 1.0, -1.0  # east: P_E - P_E,clone
    assert J @ f.P @ J < 0.05**2
    # the position comes back to the clone's uncertainty (4 m^2), not below: odometry has no anchor
    assert var_before[0] > 50 and 4.0 <= np.diag(f.P)[0] < 4.1
    assert E.EkfSensorFusion(1e-4, 1e-3).update_displacement(d_en, np.ones(2), np.inf).reason == "no_clone"


def test_vo_displacements_chain_and_break_at_gaps():
    """Samples 0.2 s apart, a 5 s gap: displacements 1 s apart, end to start, none across the gap."""
    from fusion.estimation.inputs import VoPositionObs, vo_displacements

    t = np.concatenate([np.arange(0, 3.01, 0.2), np.arange(8.0, 10.01, 0.2)])
    ned = np.column_stack([t, 2 * t, np.zeros(len(t))])
    d = vo_displacements(VoPositionObs(t, ned, np.full((len(t), 3), 0.03)), 1.0, 3.0)
    assert [(round(x.t0, 1), round(x.t1, 1)) for x in d] == [(0.0, 1.0), (1.0, 2.0), (2.0, 3.0), (8.0, 9.0), (9.0, 10.0)]
    assert np.allclose(d[0].d_ne, [1.0, 2.0]) and np.allclose(d[0].sigma_ne, 0.03 * np.sqrt(2))
