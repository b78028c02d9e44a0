"""Factor-graph smoother: filtered = Kalman in the linear case, simulation accuracy, modes, late input."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from fusion.config import Config, load_config
from fusion.core.metrics import evaluate, nees
from fusion.estimation import graph as G
from fusion.estimation.inputs import Ablation
from fusion.estimation.session import open_session
from fusion.sim.config import load_scenario
from fusion.sim.simulate import simulate
from fusion.tools.pipeline import dataset_datum, dataset_records, replay, run_dataset

from conftest import ROOT

NO_WHEEL = {"wheel": {"enabled": False}}


@pytest.fixture(scope="module")
def urban60():
    ds, _ = simulate(load_scenario("urban-loop", {"duration_s": 60.0, **NO_WHEEL}), 2)
    return ds


def _late(ds, every: int, delay_s: float, cfg: Config):
    """The dataset's records in arrival order with every ``every``-th GNSS fix ``delay_s`` late, and the
    indices of the late ones among the fixes."""
    recs = list(dataset_records(ds))
    n, late = 0, []
    keyed = []
    for i, r in enumerate(recs):
        t = r.stamp_s
        if type(r).__name__ == "GnssFix":
            if n % every == 0:
                t += delay_s
                late.append(n)
            n += 1
        keyed.append((t, i, r))
    return [r for _, _, r in sorted(keyed)], late


def _run_records(ds, records, cfg: Config, mode: str):
    return replay(records, open_session(mode, cfg, ds, datum=dataset_datum(ds, cfg)))


def _ate_h(tr, gt, align="se3"):
    return evaluate(tr.t, tr.p_ned, tr.q_wxyz, gt.stamp_s, gt.ned_p_body, gt.ned_q_body, align=align)["ate"]["horizontal"]["rmse"]


def test_filtered_estimate_equals_kalman_filter_in_the_linear_gaussian_case():
    """A constant-velocity chain with position measurements in iSAM2 (the smoother's factorisation): the
    newest state after each update (what GraphSmoother reports as filtered) and its marginal covariance
    equal a Kalman filter's to 1e-9."""
    rng = np.random.default_rng(0)
    dt, q, r = 0.1, 0.3, 0.5
    F = np.array([[1.0, dt], [0.0, 1.0]])
    Qd = q**2 * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    H = np.array([[1.0, 0.0]])
    x, P = np.array([0.0, 1.0]), np.diag([4.0, 1.0])
    params = gtsam.ISAM2Params()
    params.setFactorization(Config().graph.factorization)
    gn = gtsam.ISAM2GaussNewtonParams()
    gn.setWildfireThreshold(0.0)  # exact back-substitution for a 1e-9 comparison
    params.setOptimizationParams(gn)
    isam = gtsam.ISAM2(params)
    lin_point = lambda key, val: (lambda v: (v.insert(key, val), v)[1])(gtsam.Values())  # noqa: E731
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorVector(0, x, gtsam.noiseModel.Gaussian.Covariance(P)))
    isam.update(g, lin_point(0, x))
    truth = np.array([0.0, 1.0])
    for k in range(1, 60):
        truth = F @ truth + rng.multivariate_normal(np.zeros(2), Qd)
        x, P = F @ x, F @ P @ F.T + Qd
        g = gtsam.NonlinearFactorGraph()
        point = gtsam.Values()
        point.insert(k - 1, isam.calculateEstimateVector(k - 1))
        point.insert(k, x)
        # a linear factor linearised at its own point stays exact: J (x - x0) - b with b = -J x0 + 0
        b = -(F @ point.atVector(k - 1) - point.atVector(k))
        W = np.linalg.inv(np.linalg.cholesky(Qd))  # whiten: the factor wants a diagonal (unit) model
        motion = gtsam.JacobianFactor(k - 1, W @ F, k, -W, W @ b, gtsam.noiseModel.Unit.Create(2))
        g.add(gtsam.LinearContainerFactor(motion, point))
        values = gtsam.Values()
        values.insert(k, x)
        if k % 2 == 0:
            z = H @ truth + rng.normal(0, r, 1)
            S = H @ P @ H.T + r**2
            K = P @ H.T / S
            x = x + (K @ (z - H @ x)).ravel()
            P = (np.eye(2) - K @ H) @ P
            meas = gtsam.JacobianFactor(k, H, z - H @ point.atVector(k), gtsam.noiseModel.Isotropic.Sigma(1, r))
            g.add(gtsam.LinearContainerFactor(meas, point))
        isam.update(g, values)
        est = isam.calculateEstimateVector(k)
        assert np.abs(est - x).max() < 1e-9, (k, est, x)
        assert np.abs(isam.marginalCovariance(k) - P).max() < 1e-9


def test_noiseless_simulation_error_is_small():
    """Noiseless sensors: smoothed horizontal ATE below 0.05 m (no alignment)."""
    over = {"duration_s": 60.0, "noiseless": True, **NO_WHEEL,
            "imu": {"accel_static_bias": [0, 0, 0], "gyro_static_bias": [0, 0, 0]}}
    ds, _ = simulate(load_scenario("urban-loop", over), 0)
    r = run_dataset(ds, "isam2", Config())
    gt = ds.recording.ground_truth
    assert _ate_h(r.trajectories["smoothed"], gt, "none") < 0.05
    assert _ate_h(r.trajectories["filtered"], gt, "none") < 0.10


def test_isam2_matches_batch_and_filtered_beats_ekf(urban60):
    cfg = Config()
    gt = urban60.recording.ground_truth
    isam = run_dataset(urban60, "isam2", cfg)
    batch = run_dataset(urban60, "batch", cfg)
    ekf = run_dataset(urban60, "ekf", cfg)
    a_i, a_b = _ate_h(isam.trajectories["smoothed"], gt), _ate_h(batch.trajectories["smoothed"], gt)
    a_f, a_e = _ate_h(isam.trajectories["filtered"], gt), _ate_h(ekf.trajectories["ekf"], gt)
    print(f"urban-loop 60 s horizontal ATE: isam2 {a_i:.3f}, batch {a_b:.3f}, filtered {a_f:.3f}, EKF {a_e:.3f} m")
    assert abs(a_i - a_b) <= 0.03 * a_b
    assert a_i < 0.35 and a_f <= a_e


def test_late_gnss_is_inserted_at_its_true_time(urban60):
    """Every third fix arrives 300 ms late: the smoothed trajectory equals the in-order one within 4 cm from
    the start on; before it (smoothed back from the first keyframe, graph.smooth_before_start) within 6 cm,
    the first keyframe's difference carried back over 9.5 s. (3 cm before the vehicle's mount was estimated:
    its factors are linearised at the mount's estimate when each keyframe is added, which the late fixes
    change; the largest difference, 3.5 cm, is 2 s after the start, when the mount is least known.)"""
    cfg = Config()
    ref = run_dataset(urban60, "isam2", cfg)
    records, _ = _late(urban60, 3, 0.3, cfg)
    r = _run_records(urban60, records, cfg, "isam2")
    assert r.timing["late_measurements"] >= 150  # the fixes after the start (t > 9.5 s)
    a, b = ref.trajectories["smoothed"], r.trajectories["smoothed"]
    assert len(a) == len(b)
    d = np.abs(a.p_ned[:, :2] - b.p_ned[:, :2]).max(axis=1)
    after = a.t >= ref.init_t - 1e-9
    assert after.sum() < len(a) and d[after].max() < 0.04 and d[~after].max() < 0.06


def test_fixed_lag_takes_out_of_order_input_and_stays_bounded(urban60):
    cfg = Config()
    records, _ = _late(urban60, 2, 0.3, cfg)
    r = _run_records(urban60, records, cfg, "fixed-lag")
    gt = urban60.recording.ground_truth
    assert r.timing["recoveries"] == 0
    assert _ate_h(r.trajectories["smoothed"], gt) < 0.5 and _ate_h(r.trajectories["filtered"], gt) < 1.0


def test_a_gtsam_failure_is_recovered_and_reported(urban60, monkeypatch):
    cfg = Config()
    calls = {"n": 0}
    real = G.GraphSmoother._solve

    def flaky(self):
        calls["n"] += 1
        if calls["n"] == 100:
            self.new_factors = gtsam.NonlinearFactorGraph()
            raise RuntimeError("Indeterminant linear system detected while working near variable x99")
        return real(self)

    monkeypatch.setattr(G.GraphSmoother, "_solve", flaky)
    r = run_dataset(urban60, "isam2", cfg)
    assert r.timing["recoveries"] == 1 and any("re-anchored" in n for n in r.notes)
    assert _ate_h(r.trajectories["smoothed"], urban60.recording.ground_truth) < 1.0


@pytest.mark.realdata
@pytest.mark.slow
def test_kitti00_full_length_with_decimated_gnss(kitti00_dataset):
    from fusion.tools.dataset import read_dataset

    cfg = load_config(ROOT / "data" / "configs" / "oracle" / "kitti00.yaml")  # the upper-bound row's config
    ds = read_dataset(kitti00_dataset)
    r = run_dataset(ds, "isam2", cfg, ablation=Ablation(gnss_decimate=10))
    gt = ds.recording.ground_truth
    sm = evaluate(*(getattr(r.trajectories["smoothed"], k) for k in ("t", "p_ned", "q_wxyz")),
                  gt.stamp_s, gt.ned_p_body, gt.ned_q_body, align="se3")
    print(f"KITTI 00 --gnss-decimate 10 isam2: smoothed ATE {sm['ate']['rmse']:.3f} m "
          f"(horizontal {sm['ate']['horizontal']['rmse']:.3f}), {sm['duration_s']:.0f} s")
    assert sm["duration_s"] > 370
    assert sm["ate"]["rmse"] < 1.5  # measured 1.18 m (0.97 m when the start was 92 s in: docs/accuracy.md)


def test_smoothed_and_filtered_nees_over_seeds_are_inside_the_95_percent_interval():
    """Horizontal position NEES (2 dof), time-averaged per seed, mean over 6 seeds of a 60 s urban loop
    (measured over 8 seeds: smoothed 1.79, filtered 1.90), for iSAM2 and for the fixed-lag smoothed estimate
    (its covariance kept as a keyframe leaves the window, one a second). Interval: the 95 % chi-square interval of
    the mean of 6 runs, [chi2(0.025, 12) / 6, chi2(0.975, 12) / 6] = [0.73, 3.88]."""
    from scipy.stats import chi2

    cfg = Config()
    vals = {"smoothed": [], "filtered": [], "fixed-lag smoothed": []}
    for seed in range(6):
        ds, _ = simulate(load_scenario("urban-loop", {"duration_s": 60.0, **NO_WHEEL}), seed)
        r = run_dataset(ds, "isam2", cfg)
        fl = run_dataset(ds, "fixed-lag", cfg)
        gt = ds.recording.ground_truth
        for key in vals:
            tr = fl.trajectories["smoothed"] if key.startswith("fixed-lag") else r.trajectories[key]
            ok = np.isfinite(tr.doc_cov[:, :2, :2]).all(axis=(1, 2))
            if key.startswith("fixed-lag"):  # one covariance per graph.fixed_lag_covariance_interval_s (1 s)
                assert ok.sum() >= 0.9 * (tr.t[-1] - tr.t[0]) and (tr.t[-1] - tr.t[0]) > 50
            else:
                assert ok.all()
            j = np.searchsorted(gt.stamp_s, tr.t[ok] - 1e-9)
            e = np.column_stack([tr.p_ned[ok, 1] - gt.ned_p_body[j, 1], tr.p_ned[ok, 0] - gt.ned_p_body[j, 0]])
            P = tr.doc_cov[ok, :2, :2]
            vals[key].append(float(nees(e, P).mean()))
    lo, hi = chi2.ppf(0.025, 12) / 6, chi2.ppf(0.975, 12) / 6
    for key, v in vals.items():
        print(f"graph {key} NEES over 6 seeds: {np.mean(v):.3f} (95% {lo:.2f}..{hi:.2f})")
        assert lo <= np.mean(v) <= hi


def test_tunnel_drift_with_and_without_vo():
    """60 s GNSS outage at 20 m/s (1200 m). VO here is synthetic (ground truth + 0.1 deg / 2 deg noise, 10 Hz,
    fusion/sim/vo.py) until the renderer and the VO module exist. Measured filtered drift at the end of the
    outage: 0.11 % without VO, 0.10 % with; the simulated IMU is good, the non-holonomic constraint helps."""
    from fusion.sim.vo import synthetic_vo

    ds, m = simulate(load_scenario("tunnel", NO_WHEEL), 0)
    gt = ds.recording.ground_truth
    vo = tuple(synthetic_vo(gt, 10.0, 0.1, 2.0, np.random.default_rng(0)))
    driven = float(np.diff(np.interp([60.0, 120.0], m.t, m.distance))[0])
    drift = {}
    for name, v in (("without", ()), ("with", vo)):
        r = run_dataset(ds, "isam2", Config(), vo=v)
        tr = r.trajectories["filtered"]
        k = np.searchsorted(tr.t, 119.9)
        j = np.searchsorted(gt.stamp_s, tr.t[k])
        drift[name] = 100 * float(np.linalg.norm(tr.p_ned[k, :2] - gt.ned_p_body[j, :2])) / driven
    print(f"tunnel 60 s outage, filtered drift: {drift['without']:.2f} % without VO, {drift['with']:.2f} % with")
    assert drift["without"] < 0.5 and drift["with"] < 0.5


def test_gnss_between_grid_keyframes_attached_by_preintegration(urban60):
    """keyframe_at_gnss false, 2 Hz grid: every fix lies between keyframes and is attached through the
    preintegrated IMU at its exact time; the smoothed error stays close to the keyframe-per-fix graph."""
    base = Config()
    cfg = base.model_copy(update={"graph": base.graph.model_copy(update={"keyframe_at_gnss": False,
                                                                          "keyframe_rate_hz": 2.0})})
    gt = urban60.recording.ground_truth
    ref = run_dataset(urban60, "isam2", base)
    r = run_dataset(urban60, "isam2", cfg)
    assert r.timing["keyframes"] < 0.25 * ref.timing["keyframes"]
    a, b = _ate_h(ref.trajectories["smoothed"], gt), _ate_h(r.trajectories["smoothed"], gt)
    print(f"keyframe per fix {a:.3f} m, 2 Hz keyframes + preintegrated fixes {b:.3f} m")
    assert b < 1.5 * a + 0.05


def test_export_at_imu_rate(urban60):
    """graph.export_imu_rate: every IMU sample after the start, propagated from its keyframe; as accurate."""
    base = Config()
    cfg = base.model_copy(update={"graph": base.graph.model_copy(update={"export_imu_rate": True})})
    r = run_dataset(urban60, "isam2", cfg)
    ref = run_dataset(urban60, "isam2", base)
    sm = r.trajectories["smoothed"]
    n_imu = int((urban60.recording.first("imu").stamp_s >= sm.t[0]).sum())
    assert abs(len(sm) - n_imu) <= 2 and np.all(np.diff(sm.t) > 0)
    gt = urban60.recording.ground_truth
    a, b = _ate_h(ref.trajectories["smoothed"], gt), _ate_h(sm, gt)
    assert b < 1.1 * a + 0.01


def test_late_fixes_inserted_beat_late_fixes_dropped(urban60):
    """The exact advantage over a filter: an EKF cannot apply a fix older than its state and must drop it.
    With every second fix 300 ms late, inserting them at their true time is measurably better than dropping
    them (what the EKF does)."""
    cfg = Config()
    records, late = _late(urban60, 2, 0.3, cfg)
    late_t = set(urban60.recording.first("gnss").stamp_s[late].tolist())
    dropped = [r for r in records if not (type(r).__name__ == "GnssFix" and r.stamp_s in late_t)]
    gt = urban60.recording.ground_truth
    a = _ate_h(_run_records(urban60, records, cfg, "isam2").trajectories["smoothed"], gt)
    b = _ate_h(_run_records(urban60, dropped, cfg, "isam2").trajectories["smoothed"], gt)
    print(f"every 2nd fix 300 ms late: inserted {a:.3f} m, dropped {b:.3f} m")
    assert a < b


@pytest.mark.parametrize("mode", ["isam2", "fixed-lag", "batch"])
def test_wheel_speed_scale_is_estimated(mode):
    """CAN speed with a 3 % scale error (180 s urban loop): the graph's scale variable recovers 1/1.03 to 0.2 %,
    the estimate is better with the wheel than without it, and the position NEES stays below 2 (with the
    scale fixed at 1 it is above 10: the bias, averaged as if it were white noise, makes it overconfident)."""
    ds, _ = simulate(load_scenario("urban-loop", {"duration_s": 180.0, "wheel": {"scale_error": 0.03}}), 5)
    gt = ds.recording.ground_truth
    cfg = Config()
    r = run_dataset(ds, mode, cfg)
    note = next(n for n in r.notes if n.startswith("wheel-speed scale estimated"))
    s = float(note.split()[3])
    assert s == pytest.approx(1 / 1.03, abs=0.002)
    key = "smoothed" if mode != "fixed-lag" else "filtered"
    tr = r.trajectories[key]
    a_wheel = _ate_h(tr, gt)
    cfg_nw = Config()
    r_nw = run_dataset(ds, mode, cfg_nw, ablation=Ablation(no_wheel=True))
    assert a_wheel < _ate_h(r_nw.trajectories[key], gt)
    if mode == "isam2":
        j = np.searchsorted(gt.stamp_s, r.trajectories["filtered"].t)
        f = r.trajectories["filtered"]
        e = np.column_stack([f.p_ned[:, 1] - gt.ned_p_body[j, 1], f.p_ned[:, 0] - gt.ned_p_body[j, 0]])
        assert float(nees(e, f.doc_cov[:, :2, :2]).mean()) < 2.0
        fixed = cfg.model_copy(update={"sensors": cfg.sensors.model_copy(update={
            "wheel": cfg.sensors.wheel.model_copy(update={"scale_sigma": 0.0})})})
        g = run_dataset(ds, "isam2", fixed).trajectories["filtered"]
        e = np.column_stack([g.p_ned[:, 1] - gt.ned_p_body[j, 1], g.p_ned[:, 0] - gt.ned_p_body[j, 0]])
        assert float(nees(e, g.doc_cov[:, :2, :2]).mean()) > 10.0


def test_displacement_factor_jacobians_match_numeric_ones():
    """The VO-position displacement factor (``p_j - p_i``, north/east): its analytic Jacobians equal central
    differences through the Pose3 retraction, at rotated poses (where the body-frame perturbation matters)."""
    import gtsam

    from fusion.estimation.graph import _numeric_jacobians, displacement_factor

    vals = gtsam.Values()
    vals.insert(1, gtsam.Pose3(gtsam.Rot3.Ypr(0.7, 0.1, -0.2), np.array([1.0, 2.0, 0.3])))
    vals.insert(2, gtsam.Pose3(gtsam.Rot3.Ypr(-1.2, 0.05, 0.3), np.array([1.5, 2.8, 0.2])))
    f = displacement_factor(1, 2, np.array([0.4, 0.9]), gtsam.noiseModel.Unit.Create(2))
    assert np.allclose(f.unwhitenedError(vals), [0.1, -0.1], atol=1e-12)
    A = f.linearize(vals).jacobian()[0]
    num = np.hstack(_numeric_jacobians(lambda v: f.unwhitenedError(v), vals, [1, 2]))
    assert np.allclose(A, num, atol=1e-7)


def test_late_fix_and_mount_jacobians_match_numeric_ones():
    """The late GNSS fix's factor (the lever arm's position predicted through GTSAM's ``predict`` of a
    preintegration) and the non-holonomic rows' mount columns: their analytic Jacobians equal central
    differences through the Pose3 retraction (``predict`` itself, the rotation products), at random rotated
    states, biases and IMU runs."""
    import gtsam

    from fusion.estimation.graph.factors import (_central_differences, late_position_jacobians, vehicle_rotation,
                                                 vehicle_rotation_jacobian)

    rng = np.random.default_rng(3)
    p = gtsam.PreintegrationCombinedParams.MakeSharedD(9.81)
    for f in (p.setAccelerometerCovariance, p.setGyroscopeCovariance, p.setIntegrationCovariance,
              p.setBiasAccCovariance, p.setBiasOmegaCovariance):
        f(np.eye(3) * 1e-6)
    for _ in range(20):
        bias = gtsam.imuBias.ConstantBias(rng.normal(0, 0.05, 3), rng.normal(0, 0.01, 3))
        pim = gtsam.PreintegratedCombinedMeasurements(p, bias)
        for _ in range(rng.integers(1, 30)):
            pim.integrateMeasurement(rng.normal(0, 2, 3) + [0, 0, -9.81], rng.normal(0, 0.3, 3), 0.01)
        x = gtsam.Pose3(gtsam.Rot3.RzRyRx(*rng.uniform(-3, 3, 3)), rng.normal(0, 100, 3))
        v, lever = rng.normal(0, 20, 3), rng.normal(0, 1, 3)

        def lever_position(x, v):
            q = pim.predict(gtsam.NavState(x, v), bias).pose()
            return q.translation() + q.rotation().rotate(lever)

        num = _central_differences(lever_position, [x, v])
        ana = late_position_jacobians(pim, x, lever)
        assert np.allclose(ana[0], num[0], atol=1e-6) and np.allclose(ana[1], num[1], atol=1e-6)
        mount, vb, eps = rng.uniform(-0.3, 0.3, 2), rng.normal(0, 20, 3), 1e-6
        num_m = np.column_stack([(vehicle_rotation(mount + d).T @ vb - vehicle_rotation(mount - d).T @ vb) / (2 * eps)
                                 for d in np.eye(2) * eps])
        assert np.allclose(vehicle_rotation_jacobian(mount, vb), num_m, atol=1e-6)


def test_document_state_covariance_matches_the_numeric_jacobian():
    """doc_covariance maps a Pose3 + velocity marginal to [P_E, P_N, psi, theta, phi, V_E, V_N]: equal to
    J S J^T with J by central differences through the Pose3 retraction (rotated pose, random SPD S)."""
    from fusion.core.frames import rot_to_euler_zyx

    rng = np.random.default_rng(3)
    pose = gtsam.Pose3(gtsam.Rot3.Ypr(0.8, -0.15, 0.25), np.array([3.0, -2.0, 0.5]))
    vel = np.array([4.0, -1.0, 0.2])
    A = rng.normal(size=(9, 9))
    S = A @ A.T + 0.1 * np.eye(9)

    def doc(xi):
        p = pose.retract(xi[:6])
        e = rot_to_euler_zyx(p.rotation().matrix())
        v = vel + xi[6:]
        t = p.translation()
        return np.array([t[1], t[0], e[0], e[1], e[2], v[1], v[0]])

    J = np.column_stack([(doc(d) - doc(-d)) / 2e-6 for d in np.eye(9) * 1e-6])
    got = G.doc_covariance(pose.rotation().matrix(), S[:6, :6], S[6:, 6:], S[:6, 6:])
    assert np.allclose(got, J @ S @ J.T, rtol=1e-6, atol=1e-8)
    # one estimate (math on its angles) and the same estimate among others (the array functions): bit for bit
    from fusion.estimation.graph.export import doc_covariances

    R2 = gtsam.Rot3.Ypr(-2.5, 1.2, -0.7).matrix()
    many = doc_covariances(np.array([R2, pose.rotation().matrix()]), np.array([S[:6, :6]] * 2),
                           np.array([S[6:, 6:]] * 2), np.array([S[:6, 6:]] * 2))
    assert np.array_equal(many[1], got)


def test_standstill_gyro_bias_is_the_mean_rate_over_the_last_standstill():
    """Analytic case: a gyro of bias b plus white noise of density d at 100 Hz; the wheel shows 5 s at rest,
    then driving. The estimate lies within 3 of its sigmas of b, its sigma is 2 d / sqrt(5 s) (white noise,
    doubled for correlation), and a turn on the spot, a too short stop or no speed sensor give none."""
    from fusion.config import InitConfig
    from fusion.estimation.init import standstill_gyro_bias

    rng = np.random.default_rng(4)
    d, rate, b = 1e-4, 100.0, np.array([3e-4, -2e-4, 5e-5])
    t = np.arange(0.0, 20.0, 1.0 / rate)
    gyro = b + rng.normal(0.0, d * np.sqrt(rate), (len(t), 3))
    st = np.arange(0.0, 20.0, 0.05)
    sp = np.where(st < 5.0, 0.0, 1.0)
    c = InitConfig()
    est = standstill_gyro_bias(t, gyro, st, sp, 12.0, d, 0.0, c)
    assert est is not None and est.t0 == 0.0 and abs(est.t1 - 4.95) < 1e-9
    np.testing.assert_allclose(est.sigma, 2 * d / np.sqrt(4.95), rtol=0.05)
    assert np.all(np.abs(est.mean - b) < 3 * est.sigma / 2)
    turning = gyro + np.array([0.0, 0.0, np.radians(2.0)])  # 2 deg/s on the spot: not a bias
    assert standstill_gyro_bias(t, turning, st, sp, 12.0, d, 0.0, c) is None
    assert standstill_gyro_bias(t, gyro, st, np.where(st < 0.5, 0.0, 1.0), 12.0, d, 0.0, c) is None
    assert standstill_gyro_bias(t, gyro, st[:0], sp[:0], 12.0, d, 0.0, c) is None


def test_gnss_free_graph_takes_its_gyro_bias_from_the_start_standstill():
    """The skid-steer robot without GNSS (IMU + odometry, the true start heading given): with the generic gyro
    bias prior (1e-3 rad/s) the smoother trades the gyro's z bias against the accelerometer's lateral bias and
    its heading drifts (2.0 m at the end of 180 s on seed 2, `scripts/bench.py skid_steer`); with the prior
    from the 5 s standstill at the start it ends within 0.5 % of the distance on this 120 s drive, and closer
    than without by a factor 1.4 at least (measured 0.25 m against 0.47 m with every odometry sample used as
    displacements, `sensors.body_velocity.graph_mode: displacement`; 2x with the nearest sample only)."""
    from fusion.estimation.inputs import Ablation
    from fusion.tools.pipeline import run_dataset

    ds, _ = simulate(load_scenario("skid-steer", {"duration_s": 120.0}), seed=2)
    gt = ds.recording.ground_truth
    errs = {}
    for on in (True, False):
        cfg = Config.model_validate({"sensors": {"orientation": {"enabled": False},
                                                 "init": {"heading_deg": 60.0, "standstill_bias": on}}})
        res = run_dataset(ds, "isam2", cfg, ablation=Ablation(no_gnss=True))
        tr = res.trajectories["smoothed"]
        i0, i1 = np.minimum(np.searchsorted(gt.stamp_s, [res.init_t, tr.t[-1]]), len(gt) - 1)
        dist = float(np.linalg.norm(np.diff(gt.ned_p_body[i0:i1 + 1, :2], axis=0), axis=1).sum())
        errs[on] = float(np.linalg.norm(tr.p_ned[-1, :2] - (gt.ned_p_body[i1, :2] - gt.ned_p_body[i0, :2])))
        assert ("gyro bias from the standstill" in res.init_how) == on
    print(f"GNSS-free isam2 over {dist:.0f} m: {errs[True]:.2f} m with the standstill bias, {errs[False]:.2f} m without")
    assert errs[True] < 0.005 * dist and errs[True] < 0.7 * errs[False], errs


def test_standstill_gyro_streams_each_standstill_as_the_batch_estimate_does():
    """StandstillGyro (running sums, fed in time order) returns for each standstill the bias that
    standstill_gyro_bias computes over the same samples (to 1e-12), once the next moving sample ends it; a long
    one every standstill_wait_s; none for a turn on the spot or a stop shorter than standstill_min_s."""
    from fusion.config import InitConfig
    from fusion.estimation.init import StandstillGyro, standstill_gyro_bias

    rng = np.random.default_rng(7)
    d, rate, b = 1e-4, 100.0, np.array([3e-4, -2e-4, 5e-5])
    t = np.arange(0.0, 60.0, 1.0 / rate)
    gyro = b + rng.normal(0.0, d * np.sqrt(rate), (len(t), 3))
    turn = (t >= 20.0) & (t < 24.0)
    gyro[turn, 2] += np.radians(2.0)  # 2 deg/s on the spot: its odometry speed is 0, yet it is no bias
    st = np.arange(0.0, 60.0, 0.05)
    # at rest 5-8 s (3 s), 12-12.5 s (too short), 20-24 s (the turn), 30-55 s (long: chunks of 10 s)
    still = ((st >= 5.0) & (st < 8.0)) | ((st >= 12.0) & (st < 12.5)) | ((st >= 20.0) & (st < 24.0)) \
        | ((st >= 30.0) & (st < 55.0))
    sp = np.where(still, 0.0, 0.6)
    c = InitConfig(standstill_wait_s=10.0)
    z = StandstillGyro(d, 1e-6, c)
    got, i = [], 0
    for ts, v in zip(st, sp):
        while i < len(t) and t[i] <= ts + 1e-12:  # the gyro samples up to the speed sample come first
            z.gyro(t[i], gyro[i])
            i += 1
        r = z.speed(ts, v, ts)
        if r is not None:
            got.append((ts, r))
    assert [round(r.t0, 6) for _, r in got] == [5.0, 30.0, 40.0, 50.0]
    assert [round(r.t1, 6) for _, r in got] == [7.95, 40.0, 50.0, 54.95]
    for ts, r in got:
        w = (t > r.t0) & (t <= r.t1)  # the speed samples bound the window; the gyro after the first one counts
        ref = standstill_gyro_bias(t[w], gyro[w], st[(st >= r.t0) & (st <= r.t1)], np.zeros(int(np.sum((st >= r.t0) & (st <= r.t1)))),
                                   ts, d, 1e-6, c)
        np.testing.assert_allclose(r.mean, gyro[w].mean(0), rtol=0, atol=1e-12)
        np.testing.assert_allclose(r.sigma, ref.sigma, rtol=1e-9)


def test_gnss_free_graph_takes_a_gyro_bias_prior_from_each_standstill_in_the_run():
    """sensors.init.standstill_bias_in_run: the skid-steer robot (IMU + odometry, no GNSS) stands 5.7 s at the
    start and 3.9 s at 84.6 s. The smoother's gyro z bias at the end is then the information-weighted mean of
    the two standstills' mean rates (the IMU between them says nothing about it), within 10 % of its sigma;
    without it, the start standstill's alone. The start standstill is not counted twice."""
    from fusion.estimation.init import standstill_gyro_bias
    from fusion.estimation.session.setup import SensorSetup

    ds, _ = simulate(load_scenario("skid-steer", {"duration_s": 95.0}), seed=2)
    imu, od = ds.recording.streams["imu0"], ds.recording.streams["odom0"]
    sp = np.linalg.norm(od.body_v_mps, axis=1)
    means = []
    for t_end in (10.0, 95.0):  # the last standstill before each: the start's, the one in the run
        b = standstill_gyro_bias(imu.stamp_s, imu.gyro_radps, od.stamp_s, sp, t_end, 1e-4, 0.0, Config().sensors.init)
        means.append((b.mean[2], b.sigma[2], b.t0, b.t1))
    (m0, s0, *_), (m1, s1, t0, t1) = means
    assert 84.0 < t0 < 85.0 and 88.0 < t1 < 89.0
    pooled = (m0 / s0**2 + m1 / s1**2) / (1 / s0**2 + 1 / s1**2)
    pooled_sigma = (1 / s0**2 + 1 / s1**2) ** -0.5
    assert abs(m0 - pooled) > 0.3 * pooled_sigma  # (the two differ enough to tell them apart)
    for on, want in ((True, pooled), (False, m0)):
        cfg = Config.model_validate({"sensors": {"orientation": {"enabled": False},
                                                 "init": {"heading_deg": 60.0, "standstill_bias_in_run": on}}})
        session = open_session("isam2", cfg, setup=SensorSetup.from_dataset(ds, no_gnss=True))
        res = replay(dataset_records(ds, ablation=Ablation(no_gnss=True)), session)
        assert "gyro bias from the standstill" in res.init_how
        bz = float(list(session.smoother.smoothed().values())[-1].bias.gyroscope()[2])
        assert any("1 standstills after the start" in n for n in res.notes) == on, res.notes
        assert abs(bz - want) < 0.1 * pooled_sigma, (on, bz, want, pooled_sigma)


@pytest.mark.parametrize("mode", ["isam2", "batch"])
def test_smoothed_trajectory_covers_the_stretch_before_the_start(urban60, mode):
    """graph.smooth_before_start: the offline modes smooth back from the first keyframe over the IMU and the
    fixes before the start, so the smoothed trajectory begins at the first IMU sample. The stretch is as
    accurate as the rest (no alignment, against the truth), carries covariances, and leaves the drive after
    the start unchanged; the filtered (causal) estimate still begins at the start."""
    base = Config()
    off = base.model_copy(update={"graph": base.graph.model_copy(update={"smooth_before_start": False})})
    r, r_off = run_dataset(urban60, mode, base), run_dataset(urban60, mode, off)
    sm, sm_off = r.trajectories["smoothed"], r_off.trajectories["smoothed"]
    t_imu0 = float(urban60.recording.first("imu").stamp_s[0])
    assert r.init_t - t_imu0 > 3.0  # the start comes seconds into the drive
    assert sm.t[0] - t_imu0 < 0.05 and abs(sm_off.t[0] - r.init_t) < 0.15
    assert any("smoothed back over" in n for n in r.notes)
    gt = urban60.recording.ground_truth
    before = sm.t < sm_off.t[0] - 1e-9
    p_gt = np.column_stack([np.interp(sm.t, gt.stamp_s, gt.ned_p_body[:, i]) for i in range(2)])
    e = np.linalg.norm(sm.p_ned[:, :2] - p_gt, axis=1)
    rms_before, rms_after = np.sqrt(np.mean(e[before] ** 2)), np.sqrt(np.mean(e[~before] ** 2))
    print(f"{mode}: {before.sum()} estimates before the start, horizontal error (no alignment) "
          f"{rms_before:.3f} m before, {rms_after:.3f} m after")
    assert rms_before <= max(1.5 * rms_after, 0.3)
    assert sm.doc_cov is not None and np.all(np.isfinite(sm.doc_cov[before][:, :2, :2]))
    assert np.all(np.diff(sm.t) > 0)
    after = sm.t >= sm_off.t[0] - 1e-9
    np.testing.assert_allclose(sm.p_ned[after], sm_off.p_ned, atol=1e-9)
    if "filtered" in r.trajectories:
        assert r.trajectories["filtered"].t[0] >= r.init_t - 1e-9


def test_grid_keyframes_skipped_on_straights_kept_in_turns(urban60):
    """graph.keyframe_max_interval_s 1 s, fixes at 1 Hz: a grid keyframe with no measurement is skipped while
    the turn since the last keyframe times the speed stays below the non-holonomic lateral sigma. Fewer
    keyframes; every interval longer than the grid's spans a turn (true heading change x speed) within twice
    that sigma (the rule reads the estimate, not the truth); the smoothed error stays close to the full grid's."""
    base = Config()
    cfg = base.model_copy(update={"graph": base.graph.model_copy(update={"keyframe_max_interval_s": 1.0})})
    ab = Ablation(gnss_decimate=10)
    gt = urban60.recording.ground_truth
    ref = run_dataset(urban60, "isam2", base, ablation=ab)
    r = run_dataset(urban60, "isam2", cfg, ablation=ab)
    sm = r.trajectories["smoothed"]
    assert r.timing["keyframes"] < 0.7 * ref.timing["keyframes"]
    dt = np.diff(sm.t)
    assert dt.max() <= 1.0 + 1e-6
    yaw = np.unwrap(np.array([gtsam.Rot3.Quaternion(*q).yaw() for q in gt.ned_q_body]))
    speed = np.linalg.norm(np.gradient(gt.ned_p_body, gt.stamp_s, axis=0)[:, :2], axis=1)
    sigma = base.sensors.nonholonomic.sigma_lateral_mps
    long_ = np.flatnonzero(dt > 0.1 + base.graph.keyframe_merge_s + 1e-6)
    assert len(long_) > 0
    turn = np.abs(np.interp(sm.t[long_ + 1], gt.stamp_s, yaw) - np.interp(sm.t[long_], gt.stamp_s, yaw))
    # (the rule's test runs one grid step before the keyframe it skips to: the turn of the last 0.1 s is added)
    v = np.interp(sm.t[long_], gt.stamp_s, speed)
    assert np.all(v * turn < 2 * sigma + v * np.abs(np.interp(sm.t[long_ + 1], gt.stamp_s, np.gradient(yaw, gt.stamp_s))) * 0.1)
    a, b = _ate_h(ref.trajectories["smoothed"], gt), _ate_h(sm, gt)
    print(f"1 Hz fixes: grid 10 Hz {ref.timing['keyframes']} keyframes {a:.3f} m, skipped on straights "
          f"{r.timing['keyframes']} keyframes {b:.3f} m")
    assert b < 1.25 * a + 0.02


def test_the_vehicle_mount_is_estimated_from_the_data(urban60):
    """The simulated IMU re-expressed in a frame pitched 3 deg and turned 1.5 deg in the car (an IMU mounted
    tilted: its body frame is not the one the non-holonomic rows hold in). The graph estimates the mount
    (``sensors.nonholonomic.mount_*``, the yaw too with ``mount_yaw_sigma_deg``) to within 0.5 deg; its smoothed
    ATE comes within 15 % of the aligned IMU's, where the rows taken in the IMU's frame are far worse."""
    from dataclasses import replace

    from fusion.estimation.graph.factors import vehicle_rotation

    gt = urban60.recording.ground_truth
    mount = np.radians([3.0, 1.5])
    R = vehicle_rotation(mount)  # the vehicle's axes in the tilted IMU frame: u_imu = R u_vehicle
    imu = urban60.recording.streams["imu0"]
    tilted = replace(urban60, recording=replace(urban60.recording, streams={
        **urban60.recording.streams,
        "imu0": replace(imu, accel_mps2=imu.accel_mps2 @ R.T, gyro_radps=imu.gyro_radps @ R.T)}))
    ref = run_dataset(urban60, "isam2", Config())
    est = run_dataset(tilted, "isam2", Config.model_validate({"sensors": {"nonholonomic": {"mount_yaw_sigma_deg": 5}}}))
    fixed = run_dataset(tilted, "isam2", Config.model_validate({"sensors": {"nonholonomic": {"mount_sigma_deg": 0}}}))
    cal = est.info["calibration"]
    a_ref, a_est, a_fix = (_ate_h(r.trajectories["smoothed"], gt) for r in (ref, est, fixed))
    print(f"mount pitch {cal['mount_pitch_deg']:.2f} yaw {cal['mount_yaw_deg']:.2f} deg (true 3, 1.5); smoothed "
          f"ATE h: aligned IMU {a_ref:.3f}, tilted + estimated {a_est:.3f}, tilted taken as aligned {a_fix:.3f} m")
    assert abs(cal["mount_pitch_deg"] - 3.0) < 0.5 and abs(cal["mount_yaw_deg"] - 1.5) < 0.5
    assert a_est <= 1.15 * a_ref and a_fix > 1.5 * a_est
