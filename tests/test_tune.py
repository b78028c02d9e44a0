"""`fusion tune`: noise estimated from the data alone recovers the simulator's true noise from a config 50x
too small (IMU) and 0.3x (GNSS), and from one 20x too large; the tuned run is as good as the run with the true
noise; the tuning reads no ground truth (docs/tuning.md)."""

from __future__ import annotations

import math
import shutil
import types

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from fusion.cli import app
from fusion.config import Config, load_config
from fusion.estimation.models import SensorModels
from fusion.estimation.tune import gnss_difference_sigmas, second_difference_sigma
from fusion.sim.config import load_scenario
from fusion.tools.pipeline import prepare, run_prepared
from fusion.tools.tune import tune_prepared

SEED, DURATION_S = 3, 60.0


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    out = tmp_path_factory.mktemp("tune") / "sim"
    r = CliRunner().invoke(app, ["simulate", "urban-loop", str(out), "--duration", str(DURATION_S), "--seed", str(SEED)])
    assert r.exit_code == 0, r.output
    return out


@pytest.fixture(scope="module")
def truth():
    """The simulator's true noise (its scenario config): IMU densities, GNSS 1-sigma of the fix quality used,
    the wheel speed's white noise and CAN quantisation."""
    s = load_scenario("urban-loop", {"duration_s": DURATION_S})
    q = s.gnss.quality_noise[s.gnss.fix_quality]
    return {"accel": s.imu.accelerometer_noise_density, "gyro": s.imu.gyroscope_noise_density,
            "accel_rw": s.imu.accelerometer_random_walk, "gyro_rw": s.imu.gyroscope_random_walk,
            "gnss_h": q.sigma_horizontal_m, "gnss_v": q.sigma_vertical_m,
            "wheel": math.hypot(s.wheel.sigma_mps, s.wheel.resolution_mps / math.sqrt(12))}


def _cfg(d: dict) -> Config:
    return Config.model_validate(d)


def _tuned(sim, cfg: Config):
    p = prepare(sim, cfg)
    return p, tune_prepared(p)


def _resolved_imu(sim, cfg: Config):
    p = prepare(sim, cfg)
    return p.inputs().models.imu


def _wrong(truth, imu_factor: float, gnss_factor: float) -> Config:
    return _cfg({"sensors": {"imu": {"noise_scale": imu_factor},
                             "gnss": {"sigma_horizontal_m": truth["gnss_h"] * gnss_factor}}})


@pytest.fixture(scope="module")
def tuned_small(sim, truth):
    """Tuned from a config with the IMU noise 50x too small and the GNSS sigma 0.3x the truth."""
    return _tuned(sim, _wrong(truth, 0.02, 0.3))[1]


@pytest.mark.parametrize("imu_factor, gnss_factor", [(0.02, 0.3), (20.0, 3.0)])
def test_tuned_noise_recovers_the_truth(sim, truth, tuned_small, imu_factor, gnss_factor):
    res = tuned_small if imu_factor < 1 else _tuned(sim, _wrong(truth, imu_factor, gnss_factor))[1]
    imu = _resolved_imu(sim, res.config)
    assert imu.accel_noise_density == pytest.approx(truth["accel"], rel=0.25)
    assert imu.gyro_noise_density == pytest.approx(truth["gyro"], rel=0.25)
    assert imu.accel_random_walk == pytest.approx(truth["accel_rw"], rel=0.25)
    assert imu.gyro_random_walk == pytest.approx(truth["gyro_rw"], rel=0.25)
    g = res.config.sensors.gnss
    assert g.sigma_horizontal_m == pytest.approx(truth["gnss_h"], rel=0.25)
    assert g.sigma_vertical_m == pytest.approx(truth["gnss_v"], rel=0.25)
    # every estimate carries a finite uncertainty; the truth is within 4 of them for the ML values
    est = {e.key: e for e in res.estimates}
    h = est["sensors.gnss.sigma_horizontal_m"]
    assert 0 < h.rel_sigma < 0.2 and abs(math.log(h.value / truth["gnss_h"])) < 4 * h.rel_sigma + 0.02
    # the innovations are consistent after tuning: GNSS NIS mean near its 2 dof (it was far before)
    before, after = res.nis_before["gnss"]["mean_nis"], res.nis_after["gnss"]["mean_nis"]
    assert after == pytest.approx(2.0, rel=0.2)
    assert abs(math.log(before / 2.0)) > abs(math.log(after / 2.0)) + 0.5
    assert res.neg_log_likelihood["after"] < res.neg_log_likelihood["before"]


def test_tuned_run_is_as_good_as_the_true_noise(sim, truth, tuned_small):
    """Smoothed (isam2) ATE of the tuned config within 10 % of the config holding the true noise; the EKF's
    too (its process noise is tuned, the true-noise config keeps the default), and better than untuned."""
    true_cfg = _cfg({"sensors": {"wheel": {"sigma_mps": truth["wheel"]}}})  # IMU, GNSS: the dataset's (true)
    ate = {}
    for name, cfg, ests in (("true", true_cfg, ("isam2", "ekf")), ("tuned", tuned_small.config, ("isam2", "ekf")),
                            ("wrong", _wrong(truth, 0.02, 0.3), ("ekf",))):
        p = prepare(sim, cfg)
        for est in ests:
            ate[name, est] = run_prepared(p, est).metrics[est]["ate"]["rmse"]
    assert ate["tuned", "isam2"] <= 1.10 * ate["true", "isam2"], ate
    assert ate["tuned", "ekf"] <= 1.10 * ate["true", "ekf"], ate
    assert ate["tuned", "ekf"] < ate["wrong", "ekf"], ate


@pytest.fixture(scope="module")
def short_sim(tmp_path_factory):
    out = tmp_path_factory.mktemp("tune-short") / "sim"
    r = CliRunner().invoke(app, ["simulate", "urban-loop", str(out), "--duration", "30", "--seed", "4"])
    assert r.exit_code == 0, r.output
    return out


def _without_ground_truth(src, dst):
    """A copy of the dataset ``src`` at ``dst`` with its ground truth removed (files and dataset.yaml entry)."""
    shutil.copytree(src, dst)
    for f in dst.glob("ground_truth*"):
        f.unlink()
    meta = yaml.safe_load((dst / "dataset.yaml").read_text())
    del meta["ground_truth"]
    (dst / "dataset.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    return dst


def test_tuning_reads_no_ground_truth(short_sim, tmp_path):
    """The same tuned.yaml with the ground truth removed; `fusion run --auto-tune` writes the same one into its
    run folder and runs with it."""
    sim = short_sim
    bare = _without_ground_truth(sim, tmp_path / "bare")
    outs = []
    for ds, name in ((sim, "a.yaml"), (bare, "b.yaml")):
        r = CliRunner().invoke(app, ["tune", str(ds), "--gnss-decimate", "5", "--out", str(tmp_path / name)])
        assert r.exit_code == 0, r.output
        outs.append((tmp_path / name).read_bytes())
    assert outs[0] == outs[1]
    report = yaml.safe_load((tmp_path / "tune_report.json").read_text())
    assert {"estimates", "nis_before", "nis_after"} <= set(report)
    cfg = load_config(tmp_path / "a.yaml")  # a complete config
    assert cfg.sensors.gnss.sigma_horizontal_m is not None and cfg.sensors.imu.noise_scale == 1.0
    r = CliRunner().invoke(app, ["run", str(sim), "--auto-tune", "--estimator", "ekf", "--gnss-decimate", "5",
                                 "--out", str(tmp_path / "run")])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "run" / "tuned.yaml").read_bytes() == outs[0]
    assert load_config(tmp_path / "run" / "config.yaml") == cfg  # the run used it
    assert (tmp_path / "run" / "tune_report.json").is_file()
    r = CliRunner().invoke(app, ["tune", str(sim), "--out", str(tmp_path / "a.yaml")])
    assert r.exit_code == 1 and "exists" in r.output


def test_second_difference_sigma_of_white_noise():
    """Analytic: white noise of sigma s on a smooth signal gives s back (MAD of the second difference / sqrt 6);
    an uneven sample (a gap) is left out."""
    rng = np.random.default_rng(0)
    t = np.arange(20000) * 0.01
    t[5000:] += 0.5  # one gap
    x = np.column_stack([np.sin(0.3 * t), 0.2 * t**2 / 100]) + 0.03 * rng.standard_normal((len(t), 2))
    s, n = second_difference_sigma(t, x)
    assert s == pytest.approx(0.03, rel=0.03) and n == len(t) - 2 - 2


def test_vertical_ratio_of_gnss(sim):
    p = prepare(sim, Config())
    sh, sv, rel = gnss_difference_sigmas(p.inputs().gnss)  # urban-loop: horizontal 1.5 m, vertical 3.0 m
    assert sh == pytest.approx(1.5, rel=0.15) and sv == pytest.approx(3.0, rel=0.15) and rel < 0.1


def test_models_vertical_sigma_field():
    m = SensorModels.resolve(Config.model_validate({"sensors": {"gnss": {"sigma_vertical_m": 0.8}}}).sensors)
    assert m.gnss_sigma_v(np.array([np.nan, 5.0]), np.array([1.0, 1.0])).tolist() == [0.8, 0.8]
    m = SensorModels.resolve(Config().sensors)
    assert m.gnss_sigma_v(np.array([np.nan, 5.0]), np.array([1.0, 1.0])).tolist() == [2.0, 5.0]


def test_imu_noise_from_the_likelihood_keeps_the_ekf_as_tuned():
    """--imu-noise likelihood: the IMU densities become the EKF's effective process noise (white noise and
    residual bias in one), the residual terms 0, the random walks scaled alike: the EKF's noise is unchanged."""
    from fusion.estimation.ekf_runner import noise_densities
    from fusion.estimation.tune import Estimate, _imu_from_likelihood

    cfg = _cfg({"sensors": {"imu": {"accelerometer_noise_density": 2e-3, "gyroscope_noise_density": 1e-4,
                                    "accelerometer_random_walk": 4e-4, "gyroscope_random_walk": 2e-6}},
                "ekf": {"residual_accel_bias_mps2": 0.01, "residual_gyro_bias_radps": 2e-4}})
    before = noise_densities(SensorModels.resolve(cfg.sensors), cfg.ekf)
    new, ests = _imu_from_likelihood(cfg, cfg, [Estimate("ekf.residual_gyro_bias_radps", 1e-3, 2e-4, 0.1, "")])
    assert noise_densities(SensorModels.resolve(new.sensors), new.ekf) == pytest.approx(before, rel=1e-12)
    assert new.ekf.residual_accel_bias_mps2 == 0.0 and new.ekf.residual_gyro_bias_radps == 0.0
    imu = new.sensors.imu
    assert imu.accelerometer_noise_density == pytest.approx(math.hypot(2e-3, 0.01 * math.sqrt(200)))
    assert imu.accelerometer_random_walk / imu.accelerometer_noise_density == pytest.approx(4e-4 / 2e-3)
    assert imu.gyroscope_random_walk / imu.gyroscope_noise_density == pytest.approx(2e-6 / 1e-4)
    assert {e.key for e in ests} >= {"sensors.imu.gyroscope_noise_density"}


# ------------------------------------------------------------------------------ --imu-noise graph
def test_graph_nll_is_the_gaussian_prediction_error_decomposition():
    """Analytic: -ln L of one 2-D innovation is 1/2 (ln det S + y' S^-1 y) below 3 sigma; Huber's rho above."""
    from fusion.estimation.tune import HUBER_K, graph_nll

    S = np.array([[2.0, 0.5], [0.5, 1.0]])
    y = np.array([0.3, -0.2])
    nis = float(y @ np.linalg.solve(S, y))
    assert graph_nll([(0.0, y, S)]) == (pytest.approx(0.5 * (math.log(1.75) + nis)), 1)
    big = 10 * y / math.sqrt(nis)  # NIS 100: linear in the Mahalanobis distance 10
    assert graph_nll([(0.0, big, S)])[0] == pytest.approx(0.5 * (math.log(1.75) + HUBER_K * (20 - HUBER_K)))


def test_graph_scale_finds_the_optimum_of_a_known_likelihood():
    """The scan and Brent search find the minimum of a likelihood whose optimum is known (innovations of
    variance s^2 = 30^2 x the base: the ML scale is 30), with the curvature's uncertainty; a flat one keeps 1."""
    from fusion.estimation.tune import graph_imu_scale

    rng = np.random.default_rng(1)
    y = rng.standard_normal((400, 2)) * 0.3  # 1-sigma 0.3 = 0.01 x the scale 30
    true_k = float(np.sqrt(np.mean(y**2)) / 0.01)

    def run(cfg):
        k = cfg.sensors.imu.noise_scale
        return [(float(i), yi, np.eye(2) * (0.01 * k) ** 2) for i, yi in enumerate(y)]

    gs = graph_imu_scale(run, Config())
    assert gs.scale == pytest.approx(true_k, rel=0.1) and 0 < gs.rel_sigma < 0.1 and gs.evaluations <= 15
    flat = graph_imu_scale(lambda cfg: [(0.0, np.zeros(2), np.eye(2))], Config())
    assert flat.scale == 1.0 and any("kept at 1" in n for n in flat.notes)


def test_graph_stage_finds_separate_gyroscope_and_accelerometer_scales():
    """The graph stage's coordinate descent (the joint IMU scale, then the gyroscope's and the accelerometer's
    each on top of it): on a likelihood whose optimum is known per sensor (the innovations' variance grows with
    the gyro's and the accelerometer's distance from x 3 and x 0.5 of the samples' values, independently) it
    writes the gyro density and random walk x 3 and the accelerometer's x 0.5 within 10 %."""
    from fusion.estimation.tune import Estimate, TuneResult, _graph_stage, _update

    dens = {"accelerometer_noise_density": 2e-3, "gyroscope_noise_density": 1.7e-4,
            "accelerometer_random_walk": 3e-4, "gyroscope_random_walk": 2e-5}
    cfg = _update(Config(), "sensors", "imu", **dens)
    y = np.random.default_rng(2).standard_normal((200, 2))

    def run(c):
        imu = c.sensors.imu
        kg = imu.gyroscope_noise_density * imu.noise_scale / dens["gyroscope_noise_density"]
        ka = imu.accelerometer_noise_density * imu.noise_scale / dens["accelerometer_noise_density"]
        var = math.exp(0.5 * math.log(kg / 3.0) ** 2 + 0.5 * math.log(ka / 0.5) ** 2)  # smallest at x 3, x 0.5
        return [(float(i), yi * math.sqrt(var), np.eye(2)) for i, yi in enumerate(y)]

    ests = [Estimate(f"sensors.imu.{k}", v, v, 0.01, "samples") for k, v in dens.items()]
    out = _graph_stage(TuneResult(cfg, ests, {}, {}, {}, 0, 0.0), run, gnss=False, separate=True)
    imu = out.config.sensors.imu
    assert imu.noise_scale == 1.0
    for k, want in (("gyroscope_noise_density", 3.0), ("gyroscope_random_walk", 3.0),
                    ("accelerometer_noise_density", 0.5), ("accelerometer_random_walk", 0.5)):
        assert getattr(imu, k) / dens[k] == pytest.approx(want, rel=0.1), k
    assert {e.key.split(".")[-1]: e.value for e in out.estimates} == pytest.approx(
        {k: getattr(imu, k) for k in dens})


def test_graph_refine_moves_the_span_scale_to_the_whole_drive_optimum():
    """The whole-drive refinement (_graph_refine): on a likelihood whose optimum is x 5 the stage's IMU noise
    it writes every density and random walk x 5 (within 10 %, from a few runs: the scan about x 1, then the
    bounded search); it never runs below exp(-2) of the stage's value (the graph diverges there); on a flat
    likelihood it keeps the stage's values after 2 runs (x 1 and x e: the scan stops when flat)."""
    from fusion.estimation.tune import GRAPH_REFINE_BOUNDS, Estimate, TuneResult, _graph_refine, _update

    dens = {"accelerometer_noise_density": 2e-3, "gyroscope_noise_density": 1.7e-4,
            "accelerometer_random_walk": 3e-4, "gyroscope_random_walk": 2e-5}
    cfg = _update(Config(), "sensors", "imu", **dens)
    y = np.random.default_rng(4).standard_normal((100, 2))
    scales = []

    def run(c):
        k = c.sensors.imu.noise_scale * c.sensors.imu.gyroscope_noise_density / dens["gyroscope_noise_density"]
        scales.append(k)
        var = math.exp(0.5 * math.log(k / 5.0) ** 2)  # smallest at x 5
        return [(float(i), yi * math.sqrt(var), np.eye(2)) for i, yi in enumerate(y)]

    ests = [Estimate(f"sensors.imu.{k}", v, v, 0.2, "span") for k, v in dens.items()]
    res = TuneResult(cfg, ests, {}, {}, {}, 0, 0.0, graph_evaluations=7, graph_curve=[("IMU noise", 0.0, 1.0, 100)])
    out = _graph_refine(res, run)
    imu = out.config.sensors.imu
    assert imu.noise_scale == 1.0
    for k, v in dens.items():
        assert getattr(imu, k) / v == pytest.approx(5.0, rel=0.1), k
    assert {e.key.split(".")[-1]: e.value for e in out.estimates} == pytest.approx({k: getattr(imu, k) for k in dens})
    assert all(0 < e.rel_sigma < 0.5 and "whole drive" in e.method for e in out.estimates)
    assert 5 <= out.graph_evaluations - 7 <= 12 and len(out.graph_curve) == out.graph_evaluations - 6
    assert scales[0] == 1.0 and min(scales) >= math.exp(GRAPH_REFINE_BOUNDS[0]) - 1e-9
    flat = _graph_refine(res, lambda c: [(0.0, np.zeros(2), np.eye(2))])
    assert flat.graph_evaluations - 7 == 2 and flat.config.sensors.imu.gyroscope_noise_density == dens[
        "gyroscope_noise_density"]

    # over its budget (projected: the span runs' median CPU x the drive over the span x GRAPH_REFINE_RUNS) the
    # refinement runs nothing and the span's optimum is kept, with a note that names the projection
    from fusion.tools.tune import GRAPH_REFINE_RUNS, budgeted_refine

    whole = []
    span = types.SimpleNamespace(cpu_s=[9.0, 10.0, 11.0])
    over = _graph_refine(res, budgeted_refine(span, lambda c: whole.append(c) or run(c), 4.0,
                                              budget_s=10.0 * 4.0 * GRAPH_REFINE_RUNS - 1.0))
    assert whole == [] and over.config == cfg and over.graph_evaluations == 7
    assert any("not refined" in n and f"{GRAPH_REFINE_RUNS} runs of about 40 s" in n for n in over.notes), over.notes
    within = _graph_refine(res, budgeted_refine(span, lambda c: whole.append(c) or run(c), 4.0,
                                                budget_s=10.0 * 4.0 * GRAPH_REFINE_RUNS + 1.0))
    assert len(whole) == within.graph_evaluations - 7 >= 5
    assert within.config.sensors.imu.gyroscope_noise_density == out.config.sensors.imu.gyroscope_noise_density
    # the keyframe rate after a refinement over its budget runs on the span's runner (no whole-drive run)
    from fusion.estimation.tune import _graph_after_stage

    span_runs = []
    after = _graph_after_stage(res, lambda c: span_runs.append(c.graph.keyframe_rate_hz) or run(c),
                               budgeted_refine(span, lambda c: whole.append(c) or run(c), 4.0, budget_s=1.0),
                               keyframes=True)
    assert len(whole) == within.graph_evaluations - 7
    assert span_runs == pytest.approx([10.0, 5.0, 10.0 / 3.0, 2.5, 2.0], rel=1e-12)
    assert after.graph_evaluations == 7 + 5 and any("not refined" in n for n in after.notes)


def test_graph_keyframe_rate_takes_the_lowest_rate_the_likelihood_cannot_tell_from_the_best():
    """_graph_keyframe_rate: one run per candidate rate (10, 5, 3.3, 2.5 and 2 Hz from the configured 10: grid
    periods 1 to 5 times the configured one); the most likely rate, or a lower one within LR_KEEP of it; a run
    that predicted fewer fixes is no candidate; a grid rate of 0 is left alone (no run)."""
    from fusion.estimation.tune import LR_KEEP, TuneResult, _graph_keyframe_rate

    def runner(nll_by_period, fewer=()):  # -ln L by grid period in tenths of a second (1 = 10 Hz), 99 if absent
        seen = []

        def run(c):
            r = c.graph.keyframe_rate_hz
            seen.append(r)
            period = round(10.0 / r)
            n = 30 if period in fewer else 50
            # zero innovations, S = s I (2-D): -ln L = 1/2 sum ln det S = n ln s, so s = exp(target / n)
            return [(float(i), np.zeros(2), np.eye(2) * math.exp(nll_by_period.get(period, 99.0) / n))
                    for i in range(n)]

        return run, seen

    res = TuneResult(Config(), [], {}, {}, {}, 0, 0.0)
    run, seen = runner({1: 0.0, 2: -5.0, 5: -5.0 + LR_KEEP * 0.9})  # 2 Hz within the bound of 5 Hz's
    out = _graph_keyframe_rate(res, run)
    assert seen == pytest.approx([10.0, 5.0, 10.0 / 3.0, 2.5, 2.0], rel=1e-12)
    assert out.config.graph.keyframe_rate_hz == 2.0 and out.graph_evaluations == 5
    assert out.estimates[-1].key == "graph.keyframe_rate_hz" and out.estimates[-1].before == 10.0
    run, _ = runner({1: 0.0, 2: -5.0, 5: -5.0 + LR_KEEP * 1.5})  # 2 Hz worse than the bound: 5 Hz
    assert _graph_keyframe_rate(res, run).config.graph.keyframe_rate_hz == 5.0
    run, _ = runner({1: 0.0, 2: -5.0, 3: -5.0 + LR_KEEP * 0.8, 4: -5.0 + LR_KEEP * 1.1})  # 3.3 Hz within, 2.5 not
    assert _graph_keyframe_rate(res, run).config.graph.keyframe_rate_hz == pytest.approx(10.0 / 3.0)
    run, _ = runner({1: 0.0, 2: 1.5, 5: -10.0}, fewer=(5,))  # 2 Hz predicted fewer fixes; 5 Hz within
    assert _graph_keyframe_rate(res, run).config.graph.keyframe_rate_hz == 5.0
    run, _ = runner({1: 0.0, 2: 3.0, 5: 3.0})  # the configured rate stays when the others are worse
    assert _graph_keyframe_rate(res, run).config.graph.keyframe_rate_hz == 10.0
    no_grid = TuneResult(Config().model_copy(update={"graph": Config().graph.model_copy(
        update={"keyframe_rate_hz": 0.0})}), [], {}, {}, {}, 0, 0.0)
    run, seen = runner({})
    assert _graph_keyframe_rate(no_grid, run) is no_grid and seen == []


def test_graph_scale_of_a_sigma_the_predictions_do_not_resolve_is_bounded_above():
    """One-sided (a GNSS sigma r below the prediction's own spread P, S = P + r^2): -ln L falls to a plateau
    towards r = 0; the largest r within the 95 % likelihood-ratio bound of that plateau is taken (analytic:
    10 fixes, 1/2 sum (ln S + y'y / S))."""
    from fusion.estimation.tune import LR_KEEP, graph_scale, scale_gnss

    y = np.random.default_rng(0).standard_normal((10, 2)) * 5.0  # P = 25 m^2

    def nll(r):
        S = 25.0 + r * r
        return 0.5 * sum(2 * math.log(S) + float(yi @ yi) / S for yi in y)

    cfg = _cfg({"sensors": {"gnss": {"sigma_horizontal_m": 10.0}}})
    gs = graph_scale(lambda c: [(0.0, yi, np.eye(2) * (25.0 + c.sensors.gnss.sigma_horizontal_m ** 2)) for yi in y],
                     cfg, scale_gnss, one_sided=True)
    r = 10.0 * gs.scale
    plateau = nll(0.0)
    assert nll(r) - plateau <= LR_KEEP + 1e-9 and nll(r * math.exp(0.25)) - plateau > LR_KEEP
    assert gs.rel_sigma == math.inf and "one-sided" in gs.notes[-1]


def test_graph_tune_keeps_the_true_imu_noise(sim, truth, tuned_small):
    """--imu-noise graph from the 50x-too-small config: the graph's likelihood (over the first 15 s) does not
    move the samples' IMU densities and random walks, nor the EKF's GNSS sigmas, off the simulator's truth
    (within 25 %): on the
    simulation the IMU noise barely changes the predictions of 1 Hz fixes, the likelihood is flat about the
    samples' value (the scan's neighbours within the likelihood-ratio bound) and it is kept."""
    from fusion.estimation.tune import _graph_stage
    from fusion.tools.tune import graph_runner

    p = prepare(sim, tuned_small.config)
    res = _graph_stage(tuned_small, graph_runner(p, span_s=15.0))
    imu = _resolved_imu(sim, res.config)
    assert imu.accel_noise_density == pytest.approx(truth["accel"], rel=0.25)
    assert imu.gyro_noise_density == pytest.approx(truth["gyro"], rel=0.25)
    assert imu.accel_random_walk == pytest.approx(truth["accel_rw"], rel=0.25)
    assert imu.gyro_random_walk == pytest.approx(truth["gyro_rw"], rel=0.25)
    g = res.config.sensors.gnss  # the GNSS stage (after the IMU's) keeps them within 25 % as well
    assert g.sigma_horizontal_m == pytest.approx(truth["gnss_h"], rel=0.25)
    assert g.sigma_vertical_m == pytest.approx(truth["gnss_v"], rel=0.25)
    assert res.graph_evaluations >= len(res.graph_curve) > 0
    assert all(n > 10 for _, _, _, n in res.graph_curve)  # each run predicted the fixes of the 15 s


def test_graph_tuning_reads_no_ground_truth(short_sim, tmp_path):
    """--imu-noise graph: the same tuned.yaml with the ground truth removed (files and dataset.yaml entry)."""
    bare = _without_ground_truth(short_sim, tmp_path / "bare")
    outs = []
    for ds, name in ((short_sim, "a.yaml"), (bare, "b.yaml")):
        r = CliRunner().invoke(app, ["tune", str(ds), "--gnss-decimate", "5", "--imu-noise", "graph",
                                     "--graph-span", "10", "--out", str(tmp_path / name)])
        assert r.exit_code == 0, r.output
        outs.append((tmp_path / name).read_bytes())
    assert outs[0] == outs[1]
    report = yaml.safe_load((tmp_path / "tune_report.json").read_text())
    assert report["graph_runs"] >= 5 and len(report["graph_curve"]) == report["graph_runs"]


def test_graph_runner_stops_a_run_past_its_cost_cap(short_sim):
    """graph_runner(cost_cap): the first run sets the reference; a later run over its cap (here any: a tiny
    cap) is stopped and is no candidate (None), not an error."""
    from fusion.tools.tune import graph_runner

    p = prepare(short_sim, Config())
    run = graph_runner(p, span_s=10.0, cost_cap=1e-9)
    assert run(p.cfg)  # the first run: its predictions
    assert run(p.cfg) is None


def test_vo_scale_from_gnss_sees_the_correlated_error_of_the_vo_chain():
    """vo_scale_from_gnss (variance components of the VO chain against the GNSS over baselines): a 0.5 m/s
    track with 2 m white GNSS at 10 Hz, VO displacements 1 s apart with white error 0.04 m per axis declared as
    0.02 m (k = 2 on every baseline, within 25 %); then the same VO with a 3 % scale error and a 2 deg heading
    error, as real VO drifts: invisible to 1 s innovations (0.02 m per step), it needs k >> 2 on the longest
    baseline, and k grows with the baseline."""
    from types import SimpleNamespace

    from fusion.estimation.inputs import VoDisplacement
    from fusion.estimation.tune import vo_scale_from_gnss

    rng = np.random.default_rng(3)
    t = np.arange(0.0, 600.0, 0.1)
    heading = 0.3 * np.sin(2 * np.pi * t / 120.0) + t / 60.0
    p = np.cumsum(np.c_[np.cos(heading), np.sin(heading)] * 0.5 * 0.1, axis=0)
    gnss = SimpleNamespace(t=t, ned=np.c_[p + rng.normal(0, 2.0, p.shape), np.zeros(len(t))],
                           sigma_h=np.full(len(t), 2.0), reason=np.array([""] * len(t), dtype=object))
    idx = np.arange(0, len(t), 10)

    def chain(scale, rot_deg):
        c, s = math.cos(math.radians(rot_deg)), math.sin(math.radians(rot_deg))
        R = np.array([[c, -s], [s, c]])
        out = []
        for i, j in zip(idx[:-1], idx[1:]):
            d = scale * R @ (p[j] - p[i]) + rng.normal(0, 0.04, 2)
            out.append(VoDisplacement(float(t[i]), float(t[j]), d, np.array([0.02, 0.02])))
        return tuple(out)

    k, rel, T, per_t = vo_scale_from_gnss(SimpleNamespace(gnss=gnss, vo_displacement=chain(1.0, 0.0)))
    assert all(abs(v / 2.0 - 1) < 0.25 for v in per_t.values()), per_t
    assert 0 < rel < 1.0  # (the GNSS noise dominates r: the estimate is uncertain, and says so)
    k, rel, T, per_t = vo_scale_from_gnss(SimpleNamespace(gnss=gnss, vo_displacement=chain(1.03, 2.0)))
    assert T == 40.0 and k > 4.0 and per_t[40.0] > per_t[20.0] > per_t[10.0], per_t
    assert vo_scale_from_gnss(SimpleNamespace(gnss=None, vo_displacement=chain(1.0, 0.0))) is None
