"""Redundant IMU (docs/faults.md): the simulator's IMU faults and imu1's lever arm, the virtual IMU, the
isolation of a faulty unit within 1 s, and the wheel-speed fallback when no IMU is left (both estimators)."""

from __future__ import annotations

import numpy as np
import pytest

from fusion.config import Config, ImuScreenConfig
from fusion.errors import ConfigError
from fusion.estimation.models import SensorModels
from fusion.estimation.session.imus import EXCLUDED, SpikeScreen
from fusion.estimation.session.preprocess import ImuReady, Preprocessor
from fusion.estimation.session.setup import SensorSetup
from fusion.sim.config import load_scenario
from fusion.sim.sensors import specific_force_at
from fusion.sim.simulate import simulate
from fusion.tools.pipeline import dataset_records, run_dataset


def _scenario(duration: float, faults=(), **over):
    return load_scenario("urban-loop", {"duration_s": duration, "imu": {"second_imu": True, **over.pop("imu", {})},
                                        "faults": list(faults), **over})


def _pre(ds, cfg: Config | None = None):
    """The streaming pre-processor over the whole dataset: the IMU items and the pre-processor."""
    cfg = cfg or Config()
    setup = SensorSetup.from_dataset(ds)
    pre = Preprocessor(cfg, setup, SensorModels.resolve(cfg.sensors, setup.imu_noise, setup.gnss_lever_arm_m))
    imu = [x for r in dataset_records(ds) for x in pre.push(r) if isinstance(x, ImuReady)]
    return imu, pre


def _truth(motion, t0: float, items):
    """The true specific force and body rate at the items' times (the body origin = imu0)."""
    t = np.array([x.t for x in items]) - t0
    f = np.column_stack([np.interp(t, motion.t, motion.specific_force[:, i]) for i in range(3)])
    w = np.column_stack([np.interp(t, motion.t, motion.gyro[:, i]) for i in range(3)])
    return t, f, w


def test_simulated_imu_faults_and_second_imu_lever_arm():
    """imu1 measures the rigid-body specific force at its position (noiseless, no bias: to 1e-9); stuck
    repeats the last sample, dropout removes samples, the bias step adds `magnitude` on x."""
    faults = [{"kind": "imu_dropout", "sensor": "imu1", "t0_s": 5, "t1_s": 6},
              {"kind": "imu_stuck", "sensor": "imu0", "t0_s": 8, "t1_s": 9},
              {"kind": "imu_bias_step", "sensor": "imu0", "t0_s": 10, "t1_s": 12, "magnitude": 0.5}]
    zero = {"accel_static_bias": [0, 0, 0], "gyro_static_bias": [0, 0, 0]}
    scen = _scenario(40.0, faults, noiseless=True, imu=zero)
    ds, m = simulate(scen, 0)
    s0, s1 = ds.recording.streams["imu0"], ds.recording.streams["imu1"]
    r = np.asarray(scen.imu.second_imu_position_m)
    meta = {s.id: s for s in ds.meta.sensors}
    assert tuple(meta["imu1"].body_T_sensor.translation_m) == tuple(r)
    t1 = s1.stamp_s - scen.start_time_s
    assert not np.any((t1 >= 5) & (t1 < 6)) and len(t1) == len(m.t) - 100
    k1 = np.searchsorted(m.t, t1 - 1e-9)
    assert np.abs(s1.accel_mps2 - specific_force_at(m, r)[k1]).max() < 1e-9
    assert np.abs(s1.accel_mps2 - m.specific_force[k1]).max() > 0.02  # the lever arm shows (w^2 r in the turn)
    t0 = s0.stamp_s - scen.start_time_s
    stuck = (t0 >= 8) & (t0 < 9)
    k = np.flatnonzero(stuck)[0] - 1
    assert np.all(s0.accel_mps2[stuck] == s0.accel_mps2[k]) and np.all(s0.gyro_radps[stuck] == s0.gyro_radps[k])
    step = (t0 >= 10) & (t0 < 12)
    assert np.allclose(s0.accel_mps2[step, 0] - m.specific_force[step, 0], 0.5, atol=1e-9)
    assert np.allclose(s0.accel_mps2[~step & ~stuck] - m.specific_force[~step & ~stuck], 0, atol=1e-9)
    with pytest.raises(ConfigError, match="sensor must be imu0 or imu1"):
        load_scenario("urban-loop", {"faults": [{"kind": "imu_stuck", "t0_s": 1, "t1_s": 2}]})
    with pytest.raises(ConfigError, match="no second IMU"):
        load_scenario("urban-loop", {"faults": [{"kind": "imu_stuck", "sensor": "imu1", "t0_s": 1, "t1_s": 2}]})


def test_virtual_imu_is_quieter_than_one_unit_and_raises_no_alarm():
    """Clean two-IMU drive: no unit changes state; the virtual IMU's specific-force error (about its mean,
    the bias) is below imu0's alone (the average of two; imu1's lever-arm compensation adds dw/dt noise);
    with use_all_imus false the pre-processor passes imu0 through and ignores imu1."""
    ds, m = simulate(_scenario(40.0), 3)
    t0 = float(ds.recording.ground_truth.stamp_s[0])
    fused, pre = _pre(ds)
    assert pre.imus.events == []
    _, f, _ = _truth(m, t0, fused)
    e_fused = np.array([x.accel for x in fused]) - f
    single, pre1 = _pre(ds, Config.model_validate({"preprocess": {"imu": {"redundancy": {"use_all_imus": False}}}}))
    assert pre1.ignored == {"imu1": len(ds.recording.streams["imu1"])}
    raw = ds.recording.streams["imu0"]
    assert np.array_equal(np.array([x.accel for x in single]), raw.accel_mps2)
    e_one = raw.accel_mps2 - f
    ratio = e_fused.std(axis=0) / e_one.std(axis=0)
    print("virtual / one IMU error std per axis", ratio)
    assert np.all(ratio < 0.9) and np.all(ratio > 0.6)


@pytest.mark.parametrize("kind,unit", [("imu_bias_step", "imu0"), ("imu_bias_step", "imu1"),
                                       ("imu_stuck", "imu0"), ("imu_dropout", "imu0")])
def test_faulty_unit_is_isolated_within_one_second(kind, unit):
    """The faulty unit (and only it) is EXCLUDED within 1 s; afterwards the virtual IMU carries none of the
    fault: its x specific-force error stays within 0.05 m/s^2 of the clean bias, and its stream has no gap."""
    t_f = 25.0
    fault = {"kind": kind, "sensor": unit, "t0_s": t_f, "t1_s": 32.0, "magnitude": 0.5}
    ds, m = simulate(_scenario(32.0, [fault]), 1)
    t0 = float(ds.recording.ground_truth.stamp_s[0])
    items, pre = _pre(ds)
    ex = [(t - t0, sid) for t, sid, state, _ in pre.imus.events if state == EXCLUDED]
    print(kind, unit, pre.imus.events)
    assert ex and ex[0][1] == unit and t_f <= ex[0][0] <= t_f + 1.0
    assert all(sid == unit for _, sid in ex)
    t, f, _ = _truth(m, t0, items)
    err = np.array([x.accel[0] for x in items]) - f[:, 0]
    before, after = (t > 15) & (t < t_f), (t > t_f + 1.0)
    assert abs(err[after].mean() - err[before].mean()) < 0.05
    assert np.diff(t[t > 10]).max() < 0.0105


def test_both_imus_lost_10s_without_gnss_drift_within_2_percent():
    """Both IMUs lost for 10 s (with a turn) while GNSS is out too: the synthesised IMU follows the true yaw
    rate (per-wheel speeds, factor learnt against the gyro before); both estimators run to the end, report
    DEAD_RECKONING with the expected drift, and drift at most 2 % of the distance driven in the gap."""
    gap = (36.0, 46.0)  # from 3 s into the first turn (the wheels' yaw factor is learnt in its first second)
    faults = [{"kind": "imu_dropout", "sensor": u, "t0_s": gap[0], "t1_s": gap[1]} for u in ("imu0", "imu1")]
    ds, m = simulate(_scenario(52.0, faults, gnss={"outages": [{"t0_s": gap[0], "t1_s": gap[1]}]}), 0)
    gt = ds.recording.ground_truth
    t0 = float(gt.stamp_s[0])
    items, pre = _pre(ds)
    syn = [x for x in items if x.synthetic]
    t, f, w = _truth(m, t0, syn)
    assert gap[0] <= t[0] <= gap[0] + 0.6 and t[-1] >= gap[1] - 0.02 and np.diff(t).max() < 0.0105
    yaw_err = np.array([x.gyro[2] for x in syn]) - w[:, 2]
    assert np.abs(w[:, 2]).max() > 0.1  # the gap has a turn
    assert np.sqrt(np.mean(yaw_err**2)) < 0.02
    driven = float(np.diff(np.interp(gap, m.t, m.distance))[0])
    drifts = {}
    for est, key in (("ekf", "ekf"), ("isam2", "filtered")):
        r = run_dataset(ds, est, Config())
        tr = r.trajectories[key]
        assert tr.t[-1] > t0 + 51.0

        def err(tt):
            i = int(np.argmin(np.abs(tr.t - tt)))
            return float(np.linalg.norm(tr.p_ned[i, :2] - gt.ned_p_body[np.argmin(np.abs(gt.stamp_s - tr.t[i])), :2]))

        drift = err(t0 + gap[1]) - err(t0 + gap[0])
        print(f"{est}: drift {drift:.2f} m over {driven:.0f} m = {100 * drift / driven:.2f} %")
        drifts[est] = drift / driven
        dr = [h for h in r.health if t0 + gap[0] + 1 <= h.t <= t0 + gap[1] - 0.1]
        assert dr and all(h.state == "DEAD_RECKONING" for h in dr)
        assert any("imu fallback" in x and "expected drift" in x for x in dr[0].reasons)
    assert drifts["isam2"] <= 0.02 and drifts["ekf"] <= 0.02, drifts


def test_bias_step_on_the_primary_ekf_within_25_percent():
    """0.5 m/s^2 accelerometer bias step on imu0 for the last 17 s of a 45 s drive: the EKF's ATE stays within
    25 % of the clean two-IMU run, and health.csv names imu0 within 1 s of the step."""
    from fusion.core.metrics import evaluate

    def ate(r, gt):
        tr = r.trajectories["ekf"]
        return evaluate(tr.t, tr.p_ned, tr.q_wxyz, gt.stamp_s, gt.ned_p_body, gt.ned_q_body,
                        align="se3")["ate"]["horizontal"]["rmse"]

    step = {"kind": "imu_bias_step", "sensor": "imu0", "t0_s": 28.0, "t1_s": 45.0, "magnitude": 0.5}
    clean_ds, _ = simulate(_scenario(45.0), 2)
    fault_ds, _ = simulate(_scenario(45.0, [step]), 2)
    gt = clean_ds.recording.ground_truth
    t0 = float(gt.stamp_s[0])
    clean, fault = run_dataset(clean_ds, "ekf", Config()), run_dataset(fault_ds, "ekf", Config())
    a_c, a_f = ate(clean, gt), ate(fault, gt)
    print(f"EKF ATE clean {a_c:.3f} m, imu0 bias step {a_f:.3f} m")
    assert a_f <= 1.25 * a_c
    named = [h.t - t0 for h in fault.health if h.t >= t0 + 28.0 and any(x.startswith("imu0 ") for x in h.reasons)]
    assert named and named[0] <= 29.0
    assert any("imu0 EXCLUDED" in n for n in fault.notes)


def test_spike_screening_passes_a_clean_drive_bit_for_bit_and_holds_a_spike():
    """The screening (preprocess.imu.screen) changes nothing on a clean drive: with it on and off the virtual
    IMU's stream is identical and no unit changes state. On a synthetic stream (white noise at the declared
    density) a 5-sample jump of 50 m/s^2 is held at the last good sample; a level change (a step
    lasting longer than max_spike_s) is held only for max_spike_s and then taken."""
    ds, _ = simulate(_scenario(20.0), 2)
    on, pre_on = _pre(ds)
    off, _ = _pre(ds, Config.model_validate({"preprocess": {"imu": {"screen": {"enabled": False}}}}))
    assert pre_on.imus.events == [] and len(on) == len(off)
    assert np.array_equal(np.array([x.accel for x in on]), np.array([x.accel for x in off]))
    assert np.array_equal(np.array([x.gyro for x in on]), np.array([x.gyro for x in off]))
    assert all(u.screen.flagged == 0 for u in pre_on.imus.units)

    rng = np.random.default_rng(0)
    cfg = ImuScreenConfig()
    nd_a, nd_g, rate = 2e-3, 1.7e-4, 100.0
    t = np.arange(300) / rate
    x = np.column_stack([rng.normal(0, nd_a * np.sqrt(rate), (300, 3)), rng.normal(0, nd_g * np.sqrt(rate), (300, 3))])
    x[:, 2] -= 9.81
    spiked = x.copy()
    spiked[100:105, 0] += 50.0  # a spike: 0.05 s
    spiked[200:, 1] += 10.0  # a level change: lasts
    sc = SpikeScreen(cfg, nd_a, nd_g)
    out = np.array([sc.check(ti, xi) for ti, xi in zip(t, spiked)])
    assert np.array_equal(out[100:105], np.repeat(x[99:100], 5, axis=0))  # held at the last good sample
    assert np.array_equal(out[:100], x[:100]) and np.array_equal(out[105:200], x[105:200])
    n_held = int(np.argmax(out[200:, 1] != out[199, 1]))  # held for max_spike_s (one sample either way: stamps)
    assert abs(n_held - cfg.max_spike_s * rate) <= 1 and np.all(out[200:200 + n_held] == out[199])
    assert np.array_equal(out[200 + n_held:], spiked[200 + n_held:])
    assert sc.flagged == 5 + n_held
    sc2 = SpikeScreen(cfg, nd_a, nd_g)  # after a 2 s gap the vehicle has moved on: no spike, armed again
    out2 = [sc2.check(ti, xi) for ti, xi in zip(np.r_[t[:100], t[100:] + 2.0], np.r_[x[:100], x[100:] + 10.0])]
    assert sc2.flagged == 0 and np.array_equal(out2[100], x[100] + 10.0)


@pytest.mark.parametrize("t0", [324.0, 1.0e5, 1.4e9])
def test_graph_keyframe_grid_is_kept_when_the_stamps_are_float_sums(t0):
    """Without GNSS the graph's keyframes come from its grid (graph.keyframe_rate_hz, 10 Hz) alone. Sample
    stamps made as the fallback makes them (``t += 1 / rate``) drift from the grid's own float sums by more
    than 1e-12 s; compared exactly, every grid keyframe after ~1 s at t0 = 324 s was dropped (10 of 31 in 3 s,
    the 10-minute loop's 7.5 % fallback drift). Now a grid time is dropped only when it lies more than 1 us
    behind the integration: one keyframe every 0.1 s."""
    from fusion.estimation.graph.smoother import GraphSmoother
    from fusion.estimation.init import InitialState

    cfg = Config()
    init = InitialState(t0, np.zeros(3), np.array([10.0, 0, 0]), np.eye(3), np.ones(3), np.ones(3), np.full(3, 0.01), "test")
    sm = GraphSmoother(SensorModels.resolve(cfg.sensors), cfg, init, "isam2")
    t = t0
    for _ in range(300):
        t += 0.01
        sm.add_wheel(t, 10.0)
        sm.add_imu(t, np.array([0.0, 0.0, -9.80665]), np.zeros(3))
    dt = np.diff(np.array(sm.kf_t) - t0)
    # 31 grid times in [t0, t0 + 3 s]; the last may wait for the next sample (it lies 1e-12 s after this one)
    assert len(sm.kf_t) >= 30 and np.allclose(dt, 0.1, atol=2e-6), (len(sm.kf_t), dt.max())


def _screen_by_numpy(cfg: ImuScreenConfig, nd_a: float, nd_g: float, t: np.ndarray, x: np.ndarray):
    """The spike screen's test as the numpy formulation (the window's changes as an array, ``np.median`` at
    every sample): an independent implementation of the same rule, for the one that keeps sorted lists."""
    import math
    nd = np.array([nd_a] * 3 + [nd_g] * 3)
    good, last_t, hist, run_t0, out, flagged = None, -math.inf, [], math.nan, [], 0
    for ti, xi in zip(t, x):
        prev_t, last_t = last_t, ti
        if len(hist) >= 2 and ti - prev_t > 5.0 * (hist[-1][0] - hist[0][0]) / (len(hist) - 1):
            hist, good, run_t0 = [], None, math.nan
        if good is None or not np.all(np.isfinite(xi)):
            if np.all(np.isfinite(xi)):
                good = xi
            out.append(xi)
            continue
        d = np.abs(xi - good)
        hist = [h for h in hist if h[0] >= ti - cfg.window_s]
        if len(hist) >= 10 and hist[-1][0] - hist[0][0] >= 0.5 * cfg.window_s:
            rate = (len(hist) - 1) / (hist[-1][0] - hist[0][0])
            mad = 1.4826 * np.median(np.array([h[1] for h in hist]), axis=0)
            if np.any(d / np.sqrt(mad ** 2 + 2.0 * nd ** 2 * rate) > cfg.k_sigma):
                if not math.isfinite(run_t0):
                    run_t0 = ti
                if ti - run_t0 <= cfg.max_spike_s:
                    flagged += 1
                    out.append(good)
                    continue
                hist, run_t0, good = [], math.nan, xi
                out.append(xi)
                continue
        run_t0 = math.nan
        hist.append((ti, d))
        good = xi
        out.append(xi)
    return np.array(out), flagged


def test_spike_screen_equals_the_numpy_formulation_bit_for_bit():
    """The screen keeps the window's changes sorted per axis (no median of the whole window per sample), and
    only while the medians are in use (dropped after a window of samples that pass without them, sorted again
    from the window when next needed): on streams with spikes, level changes, a gap, quantised values (ties,
    zeros) and non-finite samples it returns the same samples, bit for bit, and flags the same number as the
    numpy formulation."""
    rng = np.random.default_rng(11)
    total = rebuilt = 0
    for trial in range(12):
        cfg = ImuScreenConfig(k_sigma=[6.0, 60.0][trial % 2], window_s=[0.2, 0.5][trial // 2 % 2])
        n, rate = 400, 100.0
        t = np.arange(n) / rate + 1.0e5
        t[250:] += 0.5 * (trial % 3 == 0)  # a gap: the screen is armed again
        x = rng.normal(0.0, [0.02, 0.02, 0.02, 0.002, 0.002, 0.002], (n, 6))
        if trial % 4 == 1:
            x = np.round(x, 2)  # quantised: equal changes and zeros
        for _ in range(4):
            i = int(rng.integers(20, n - 30))
            x[i:i + int(rng.integers(1, 30)), int(rng.integers(0, 6))] += rng.normal(0.0, 5.0)
        if trial % 4 == 2:
            x[rng.random((n, 6)) < 0.01] = np.nan
        ref, flagged = _screen_by_numpy(cfg, 2e-3, 1.7e-4, t, x)
        sc = SpikeScreen(cfg, 2e-3, 1.7e-4)
        median = sc._median

        def counted(sc=sc, median=median):
            nonlocal rebuilt
            rebuilt += not sc._sorted_ok  # (the lists were dropped: sorted again from the window here)
            return median()

        sc._median = counted
        out = np.array([sc.check(ti, xi) for ti, xi in zip(t, x)])
        assert np.array_equal(out, ref, equal_nan=True), trial
        assert sc.flagged == flagged
        total += flagged
    assert total > 20  # (the spikes were there to flag)
    assert rebuilt >= 10, rebuilt  # (and the medians were taken after quiet stretches)
