"""The streaming session core: `fusion run` equals pushing records one at a time, the reorder window, late
records, the equal-timestamp rule, streaming = vectorised pre-processing, health in an outage, and the
estimators' numerical hardening (no recursion, no crash on extreme sigmas, fuzzed streams)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

import fusion
from fusion.cli import app
from fusion.config import Config
from fusion.core.measurements import GnssFix, ImuSample, RECORD_RANK, VoMeasurement, VoStart, WheelSpeed
from fusion.core.sync import merge
from fusion.errors import FusionError
from fusion.estimation.inputs import Ablation, prepare_inputs
from fusion.estimation.result import HealthState
from fusion.estimation.session import open_session
from fusion.sim.config import load_scenario
from fusion.sim.simulate import simulate
from fusion.tools.dataset import read_dataset, write_dataset
from fusion.tools.pipeline import Transport, dataset_datum, prepare, replay, run_dataset, vo_records


def _cfg(**sections) -> Config:
    """The defaults with these (nested) sections, validated as a config file would be."""
    return Config.model_validate(sections)


def _with_gnss(cfg: Config, **gnss) -> Config:
    return cfg.model_copy(update={"sensors": cfg.sensors.model_copy(update={
        "gnss": cfg.sensors.gnss.model_copy(update=gnss)})})


@pytest.fixture(scope="module")
def sim30(tmp_path_factory):
    """A 30 s urban loop with wheel speed, as a dataset folder."""
    ds, _ = simulate(load_scenario("urban-loop", {"duration_s": 30.0}), 3)
    return write_dataset(ds, tmp_path_factory.mktemp("sess") / "sim30")


def _push_all(ds, estimator: str, cfg: Config, records=None):
    session = open_session(estimator, cfg, ds, datum=dataset_datum(ds, cfg))
    n_est = 0
    for r in (records if records is not None else ds.records()):
        n_est += len(session.push(r))
    return session.finish(), n_est


@pytest.mark.parametrize("estimator", ["ekf", "isam2", "fixed-lag"])
def test_fusion_run_equals_pushing_records_one_at_a_time(sim30, tmp_path, estimator):
    """The files of `fusion run` equal those written from a session fed record by record from a test: the
    trajectories in memory to 1e-9, and trajectory, filtered, updates and health files byte for byte."""
    out = tmp_path / "run"
    r = CliRunner().invoke(app, ["run", str(sim30), "--estimator", estimator, "--out", str(out)])
    assert r.exit_code == 0, r.output
    ds = fusion.read_dataset(sim30)
    pushed, n_est = _push_all(ds, estimator, Config())
    assert n_est > 100
    ref = run_dataset(ds, estimator, Config())
    for key, tr in ref.trajectories.items():
        p = pushed.trajectories[key]
        assert len(p) == len(tr) > 100
        assert np.abs(p.t - tr.t).max() <= 1e-9 and np.abs(p.p_ned - tr.p_ned).max() <= 1e-9
        assert np.abs(p.q_wxyz - tr.q_wxyz).max() <= 1e-9 and np.abs(p.v_ned - tr.v_ned).max() <= 1e-9
    pushed.write(tmp_path / "pushed")
    for name in ("trajectory.tum", "trajectory.csv", "updates.csv", "health.csv") + (
            ("filtered.tum", "filtered.csv") if estimator != "ekf" else ()):
        assert (tmp_path / "pushed" / name).read_bytes() == (out / name).read_bytes(), name


def test_records_shuffled_inside_the_reorder_window_give_the_in_order_result(sim30):
    """GNSS fixes up to 0.5 s late at random and camera VO measurements swapped pairwise, with a 0.6 s reorder
    window: isam2 and fixed-lag smoothed trajectories equal the in-order run's to 1e-6."""
    from fusion.sim.vo import synthetic_vo

    ds = read_dataset(sim30)
    gt = ds.recording.ground_truth
    vo = tuple(synthetic_vo(gt, 10.0, 0.1, 2.0, np.random.default_rng(0)))
    cfg = _cfg(sync={"reorder_window_s": 0.6})
    records = list(merge([ds.records(), vo_records(vo)]))
    rng = np.random.default_rng(1)
    arrival = []
    for i, r in enumerate(records):
        t = r.stamp_s
        if isinstance(r, GnssFix):
            t += rng.uniform(0.0, 0.5)
        arrival.append((t, i, r))
    shuffled = [r for *_, r in sorted(arrival)]
    vo_idx = [i for i, r in enumerate(shuffled) if isinstance(r, VoMeasurement)]
    for a, b in zip(vo_idx[::2], vo_idx[1::2]):  # consecutive VO measurements arrive swapped
        shuffled[a], shuffled[b] = shuffled[b], shuffled[a]
    assert shuffled != records
    for mode in ("isam2", "fixed-lag"):
        ref, _ = _push_all(ds, mode, cfg, records)
        got, _ = _push_all(ds, mode, cfg, shuffled)
        a, b = ref.trajectories["smoothed"], got.trajectories["smoothed"]
        assert len(a) == len(b) > 100
        assert np.abs(a.p_ned - b.p_ned).max() <= 1e-6 and np.abs(a.q_wxyz - b.q_wxyz).max() <= 1e-6


def test_the_ekf_refuses_late_fixes_and_a_reorder_window_restores_them(sim30):
    """A filter cannot apply a measurement older than its state (docs/architecture.md, "Late records"):
    with GNSS delayed 0.3 s and no reorder window every fix after the start is refused as ``late``; with a
    0.5 s window none is, and the result equals the undelayed run exactly."""
    ds = read_dataset(sim30)
    p = prepare(ds, Config())
    delayed = Transport({"gnss": 0.3})
    r = replay(p.records(), open_session("ekf", p.cfg, setup=p.setup(), datum=p.datum), transport=delayed)
    g = [u for u in r.updates if u.sensor == "gnss"]
    late = [u for u in g if u.reason == "late"]
    assert len(late) >= 0.9 * len(g) and len(g) > 150
    assert not any(u.accepted for u in late)
    cfg = _cfg(sync={"reorder_window_s": 0.5})
    p2 = prepare(ds, cfg)
    held = replay(p2.records(), open_session("ekf", cfg, setup=p2.setup(), datum=p2.datum), transport=delayed)
    ref = replay(p2.records(), open_session("ekf", cfg, setup=p2.setup(), datum=p2.datum))
    assert not any(u.reason == "late" for u in held.updates)
    a, b = ref.trajectories["ekf"], held.trajectories["ekf"]
    assert len(a) == len(b) and np.abs(a.p_ned - b.p_ned).max() == 0.0


def test_equal_timestamps_follow_one_rule():
    """At one time: GNSS, wheel speed, VO positions, VO, a VO chain start, camera, then the IMU sample (the
    measurements stamped t are applied at t before the IMU sample stamped t opens the next interval)."""
    t = 5.0
    imu = [ImuSample(t, (0, 0, -9.8), (0, 0, 0))]
    gnss = [GnssFix(t, 48.0, 11.0, 500.0)]
    wheel = [WheelSpeed(t, 3.0)]
    start, vo = [VoStart(t)], [VoMeasurement(t - 0.1, t, (1, 0, 0, 0), (0, 0, 1))]
    out = list(merge([imu, start, wheel, vo, gnss]))
    assert [type(r).__name__ for r in out] == ["GnssFix", "WheelSpeed", "VoMeasurement", "VoStart", "ImuSample"]
    assert RECORD_RANK[ImuSample] == max(RECORD_RANK.values())


def test_streaming_preprocessing_equals_the_vectorised_one(sim30, tmp_path):
    """The pre-processor that sessions run record by record gives the arrays of prepare_inputs (the reports'
    vectorised path): IMU with the low-pass filter and a calibration applied, GNSS NED, sigmas, verdicts."""
    from fusion.estimation.session.preprocess import GnssReady, ImuReady, Preprocessor

    calib = tmp_path / "imu_cal.yaml"
    calib.write_text("calibration_time_s: 0.0\naccelerometer:\n  static_bias: [0.01, -0.02, 0.03]\n"
                     "  aging_rate: [1.0e-5, 0.0, 0.0]\ngyroscope:\n  static_bias: [1.0e-4, 0.0, -2.0e-4]\n")
    cfg = _cfg(preprocess={"imu": {"lowpass": {"enabled": True, "alpha": 0.6}, "calibration_file": calib}})
    ds = read_dataset(sim30)
    inp = prepare_inputs(ds, cfg)
    p = prepare(ds, cfg)
    s = open_session("ekf", cfg, setup=p.setup(), datum=p.datum)
    pre = Preprocessor(cfg, s.setup, s.models, p.datum)
    items = [i for r in p.records() for i in pre.push(r)]
    imu = [i for i in items if isinstance(i, ImuReady)]
    gn = [i for i in items if isinstance(i, GnssReady)]
    assert len(imu) == len(inp.imu) and len(gn) == len(inp.gnss)
    assert np.abs(np.array([i.accel for i in imu]) - inp.imu.accel_mps2).max() < 1e-12
    assert np.abs(np.array([i.gyro for i in imu]) - inp.imu.gyro_radps).max() < 1e-12
    assert np.abs(np.array([g.ned for g in gn]) - inp.gnss.ned).max() < 1e-9
    assert np.array_equal(np.array([g.sigma_h for g in gn]), inp.gnss.sigma_h)
    assert [g.reason for g in gn] == list(inp.gnss.reason)


@pytest.mark.parametrize("estimator", ["ekf", "isam2"])
def test_health_follows_a_30_s_gnss_outage(estimator):
    """DEAD_RECKONING within 1 s of the outage's start, OK again within 2 s of its end."""
    ds, _ = simulate(load_scenario("urban-loop", {"duration_s": 60.0}), 4)
    t0 = float(ds.recording.first("imu").stamp_s[0])
    a, b = 15.0, 45.0
    r = run_dataset(ds, estimator, Config(), ablation=Ablation(gnss_outages=((a, b),)))
    rows = [(h.t - t0, h.state) for h in r.health]
    dead = [t for t, s in rows if s == HealthState.DEAD_RECKONING]
    assert dead and a <= dead[0] <= a + 1.0, rows[:40]
    after = [t for t, s in rows if t > b and s == HealthState.OK]
    assert after and after[0] <= b + 2.0
    assert all(s == HealthState.DEAD_RECKONING for t, s in rows if a + 1.0 <= t <= b - 0.5)
    assert all(s == HealthState.OK for t, s in rows if t < a - 0.1)


# ------------------------------------------------------------------------------ numerical hardening
def test_batch_with_wheel_speed_and_20_m_gnss_sigmas_recovers_without_error():
    """Issue 21: batch with wheel speed and 20 m GNSS sigmas re-anchors; merging the kept graph's values read
    the wheel-scale keys (s) as biases and threw. Now the run ends with an accurate trajectory."""
    ds, _ = simulate(load_scenario("urban-loop", {"duration_s": 60.0}), 1)
    r = run_dataset(ds, "batch", _with_gnss(Config(), sigma_horizontal_m=20.0))
    assert r.timing["recoveries"] >= 1 and any("re-anchored" in n for n in r.notes)
    assert r.metrics["batch"]["ate"]["horizontal"]["rmse"] < 1.0


def test_merge_values_reads_each_key_family_as_its_type():
    import gtsam
    from gtsam.symbol_shorthand import B, V, X

    from fusion.estimation.graph import S, merge_values

    init = gtsam.Values()
    init.insert(X(0), gtsam.Pose3())
    init.insert(V(0), np.ones(3))
    init.insert(B(0), gtsam.imuBias.ConstantBias())
    init.insert(S(0), np.array([0.97]))
    est = gtsam.Values()
    est.insert(X(1), gtsam.Pose3())
    out = merge_values(init, est)
    assert out.size() == 5 and out.atVector(S(0))[0] == 0.97 and np.allclose(out.atVector(V(0)), 1.0)


@pytest.mark.parametrize("anchors_fail", [True, False])
def test_a_failing_smoother_never_recurses(monkeypatch, anchors_fail):
    """Every solve after the first few fails. If the anchors fail too, the re-anchor and then the reset fail
    and the session stops with both reasons; if only the updates after each anchor fail, the smoother gives
    up after MAX_CONSECUTIVE_FAILURES keyframes. Either way: no RecursionError, a one-line reason naming the
    key as GTSAM prints it (x1), the health LOST, and the trajectory up to the failure."""
    import gtsam

    from fusion.estimation.graph.smoother import MAX_CONSECUTIVE_FAILURES, GraphSmoother

    real = GraphSmoother._solve
    calls = {"n": 0}

    def failing(self):
        calls["n"] += 1
        if calls["n"] > 5 and (anchors_fail or not self._recovering):
            self.new_factors = gtsam.NonlinearFactorGraph()
            raise RuntimeError("Indeterminant linear system detected while working near variable "
                               f"{gtsam.symbol('x', 1)}")
        return real(self)

    monkeypatch.setattr(GraphSmoother, "_solve", failing)
    ds, _ = simulate(load_scenario("urban-loop", {"duration_s": 20.0}), 0)
    r = run_dataset(ds, "isam2", Config())
    stopped = [n for n in r.notes if "stopped" in n]
    assert len(stopped) == 1 and "\n" not in stopped[0] and "near variable x1" in stopped[0]
    if anchors_fail:
        assert "could not recover" in stopped[0]
    else:
        assert f"{MAX_CONSECUTIVE_FAILURES + 1} keyframes in a row" in stopped[0]
        assert any("reset on the last estimate" in n for n in r.notes)
    assert r.health[-1].state == HealthState.LOST
    assert len(r.trajectories["smoothed"]) >= 4


@pytest.fixture(scope="module")
def short_drive():
    ds, _ = simulate(load_scenario("urban-loop", {"duration_s": 20.0}), 6)
    return ds


# (the explicit examples are failures a sweep over random seeds found, conftest.py: a stiff wheel factor
# diverged the wheel-speed scale to 4e153 and left NaN in the last keyframe; batch then raised from
# calculateEstimate)
@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@example(estimator="fixed-lag", gnss_sigma=0.125, wheel_sigma=1e-6, imu_scale=0.125, keep="all")
@example(estimator="batch", gnss_sigma=0.125, wheel_sigma=1e-6, imu_scale=0.125, keep="all")
@given(estimator=st.sampled_from(["ekf", "isam2", "fixed-lag", "batch"]),
       gnss_sigma=st.floats(1e-6, 1e12), wheel_sigma=st.floats(1e-6, 1e12), imu_scale=st.floats(1e-3, 1e3),
       keep=st.sampled_from(["all", "empty", "one", "two", "gap"]))
def test_fuzzed_sigmas_and_streams_end_with_a_trajectory_or_a_one_line_reason(
        short_drive, estimator, gnss_sigma, wheel_sigma, imu_scale, keep):
    """Issue 21: sigmas from 1e-6 to 1e12, empty, one- and two-sample streams, and a 5 s gap in every
    stream: each run ends without an exception other than a one-line FusionError, and with a finite
    trajectory when it ends."""
    cfg = _with_gnss(Config(), sigma_horizontal_m=gnss_sigma)
    cfg = cfg.model_copy(update={"sensors": cfg.sensors.model_copy(update={
        "wheel": cfg.sensors.wheel.model_copy(update={"sigma_mps": wheel_sigma}),
        "imu": cfg.sensors.imu.model_copy(update={"noise_scale": imu_scale})})})
    records = list(short_drive.records())
    if keep == "empty":
        records = []
    elif keep == "one":
        records = records[:1]
    elif keep == "two":
        records = records[:2]
    elif keep == "gap":
        t0 = records[0].stamp_s
        records = [r for r in records if not (8.0 <= r.stamp_s - t0 < 13.0)]
    session = open_session(estimator, cfg, short_drive, datum=dataset_datum(short_drive, cfg))
    try:
        for r in records:
            session.push(r)
        res = session.finish()
    except FusionError as exc:
        msg = str(exc)
        assert msg and "\n" not in msg and "Traceback" not in msg
        return
    for tr in res.trajectories.values():
        assert len(tr) >= 1 and np.all(np.isfinite(tr.p_ned)) and np.all(np.isfinite(tr.q_wxyz))
    assert all(math.isfinite(h.t) for h in res.health)


@pytest.mark.parametrize("backend", ["python", "cpp"])
def test_the_vectorised_ekf_path_equals_the_session(backend, kitti00_dataset):
    """ekf_runner.run_ekf (whole arrays; with the C++ backend one batch call, docs/realtime-ekf.md) is a
    fast path of the session's EKF: on KITTI 00 (1 fix in 10) and a simulated drive with wheel speed its
    trajectory, covariances and update records equal the session's to 1e-9."""
    from fusion.estimation import ekf_cpp
    from fusion.estimation.ekf_runner import run_ekf

    if backend == "cpp" and not ekf_cpp.available():
        pytest.skip(f"C++ EKF not built: {ekf_cpp.unavailable_reason()}")
    cfg = _cfg(ekf={"backend": backend})
    sim, _ = simulate(load_scenario("urban-loop", {"duration_s": 40.0}), 2)
    for ds, ablation in ((read_dataset(kitti00_dataset), Ablation(gnss_decimate=10)), (sim, Ablation())):
        a = run_ekf(prepare_inputs(ds, cfg, ablation), cfg.ekf)
        b = run_dataset(ds, "ekf", cfg, ablation=ablation)
        ta, tb = a.trajectories["ekf"], b.trajectories["ekf"]
        assert len(ta) == len(tb) > 1000
        assert np.abs(ta.t - tb.t).max() <= 1e-9 and np.abs(ta.doc_state - tb.doc_state).max() <= 1e-9
        assert np.abs(ta.doc_cov - tb.doc_cov).max() <= 1e-9
        assert [(u.t, u.sensor, u.accepted, u.reason) for u in a.updates] == \
               [(u.t, u.sensor, u.accepted, u.reason) for u in b.updates]


def test_the_readme_api_example_runs(tmp_path, monkeypatch):
    """The README's Python example, run as written (in a folder holding a simulated `out/sim`): it prints an
    estimate and writes the files `fusion run` writes, with a smoothed trajectory against the truth."""
    import re

    from conftest import ROOT

    text = (ROOT / "README.md").read_text()
    code = re.search(r"## Python API.*?```python\n(.*?)```", text, re.S).group(1)
    ds, _ = simulate(load_scenario("urban-loop", {"duration_s": 30.0}), 1)
    write_dataset(ds, tmp_path / "out" / "sim")
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "README.md", "exec"), {})
    out = tmp_path / "out" / "sim-api"
    assert {"trajectory.tum", "filtered.tum", "health.csv", "run.json"} <= {p.name for p in out.iterdir()}
    from fusion.tools.tum import read_tum

    t, p, _ = read_tum(out / "trajectory.tum")
    gt = ds.recording.ground_truth
    j = np.searchsorted(gt.stamp_s, t - 1e-9)
    assert len(t) > 100 and np.sqrt(np.mean(np.sum((p[:, :2] - gt.ned_p_body[j, :2]) ** 2, 1))) < 1.0


@pytest.mark.parametrize("estimator", ["ekf", "isam2"])
def test_start_at_a_given_state_instead_of_from_the_data(sim30, estimator):
    """`start_at` (the service's set_pose) starts at the state it is given: the first estimate lies where
    the truth is (within the 0.1 m sigma given and 1 s of driving), the drive ends close to the truth, and a
    second start is refused with a one-line reason."""
    from fusion.core.frames import quat_wxyz_to_rot
    from fusion.errors import EstimatorError
    from fusion.estimation.init import InitialState

    ds = fusion.read_dataset(sim30)
    gt = ds.recording.ground_truth
    k = int(np.searchsorted(gt.stamp_s, gt.stamp_s[0] + 5.0))
    t0 = float(gt.stamp_s[k])
    init = InitialState(t0, gt.ned_p_body[k].copy(), gt.ned_v_body[k].copy(), quat_wxyz_to_rot(gt.ned_q_body[k]),
                        np.full(3, 0.1), np.full(3, 0.05), np.full(3, math.radians(0.5)), "test")
    session = open_session(estimator, Config(), ds, datum=dataset_datum(ds, Config()))
    first = session.start_at(init)
    with pytest.raises(EstimatorError, match="already started"):
        session.start_at(init)
    for r in ds.records():
        if r.stamp_s > t0:
            first += session.push(r)
    filtered = [e for e in first if str(e.kind) == "filtered"]
    assert filtered and filtered[0].t - t0 < 0.05
    j = int(np.searchsorted(gt.stamp_s, filtered[0].t))
    assert np.linalg.norm(filtered[0].ned_p_body[:2] - gt.ned_p_body[j, :2]) < 0.3
    res = session.finish()
    tr = res.trajectories["smoothed" if estimator == "isam2" else "ekf"] if len(res.trajectories) > 1 else \
        next(iter(res.trajectories.values()))
    assert tr.t[0] >= t0 - 1e-9
    idx = np.clip(np.searchsorted(gt.stamp_s, tr.t), 0, len(gt.stamp_s) - 1)
    err = np.linalg.norm(tr.p_ned[:, :2] - gt.ned_p_body[idx, :2], axis=1)
    assert np.sqrt(np.mean(err**2)) < 3.0
