"""`fusion compare`: metrics.json, the HTML report in headless Chromium, the Rerun recording read back."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fusion.core.metrics import consistency, nees_interval, outage_drift
from fusion.sim.config import load_scenario
from fusion.sim.simulate import simulate
from fusion.tools.dataset import write_dataset
from fusion.tools.rerun_log import count_rows

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _cli(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "fusion.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def compared(tmp_path_factory):
    """A 45 s simulated drive with a 10 s GNSS outage and camera images at 5 fps, compared by 3 estimators.
    No wheel speed here (its scale handling is tested in tests/test_graph.py and tests/test_ekf.py)."""
    root = tmp_path_factory.mktemp("cmp")
    scen = load_scenario("urban-loop", {"duration_s": 45.0, "camera": {"enabled": True, "rate_hz": 5.0},
                                        "gnss": {"outages": [{"t0_s": 25.0, "t1_s": 35.0}]},
                                        "wheel": {"enabled": False}})
    write_dataset(simulate(scen, seed=4)[0], root / "ds")
    out = root / "out"
    r = _cli("compare", root / "ds", "--out", out, "--estimators", "ekf,isam2,batch", "--rerun", out / "rec.rrd")
    assert r.returncode == 0, r.stderr
    return out, r.stdout


def test_metrics_json_is_keyed_by_estimator(compared):
    out, stdout = compared
    m = json.loads((out / "metrics.json").read_text())
    summary = m.pop("summary")
    assert set(m) == {"ekf", "isam2", "isam2-filtered", "batch"}
    for v in m.values():
        assert set(v["ate"]) >= {"rmse", "mean", "median", "max", "horizontal", "vertical", "rotation_deg"}
        assert {"t_rel_percent", "r_rel_deg_per_100m", "rpe", "timing"} <= set(v)
        assert len(v["outages"]) == 1 and v["outages"][0]["distance_m"] > 50
        assert v["ate"]["rmse"] < 3.0
    assert m["isam2"]["ate"]["rmse"] < 0.5 * m["ekf"]["ate"]["rmse"]
    assert m["ekf"]["nis"]["gnss"]["updates"] > 100
    for name in ("ekf", "isam2-filtered"):  # a consistent filter: mean NEES of order 2, not 50
        assert 0.3 < m[name]["consistency"]["position_horizontal"]["mean"] < 6
    for f in ("ekf.tum", "isam2.tum", "isam2-filtered.csv", "batch.tum", "report.html"):
        assert (out / f).is_file()
    assert "report:" in stdout
    # the verdict: the best by the horizontal ATE, its ratio to the EKF, the span covered, the start delay
    horiz = {n: v["ate"]["horizontal"]["rmse"] for n, v in m.items()}
    assert summary["best"] == min(horiz, key=horiz.get)
    assert summary["ratio_to_ekf"] == pytest.approx(horiz["ekf"] / horiz[summary["best"]], rel=1e-9)
    assert summary["covered_s"] == pytest.approx(m[summary["best"]]["duration_s"])
    assert summary["data_s"] == pytest.approx(45.0, abs=0.02)
    assert 0 < summary["init_delay_s"] < 20
    per = summary["trajectories"]
    # the causal estimates begin at the start; the offline smoothers smooth back over the stretch before it
    for name in ("ekf", "isam2-filtered"):
        assert per[name]["covered_s"] + per[name]["init_delay_s"] == pytest.approx(45.0, abs=0.2)
    for name in ("isam2", "batch"):
        assert per[name]["covered_s"] == pytest.approx(45.0, abs=0.2) and per[name]["init_delay_s"] > 1.0
    assert summary["alignment"]["used"] == "se3" and summary["alignment"]["why"]
    for name, v in summary["trajectories"].items():
        w = v["worst_interval"]
        assert 0 <= w["t0_s"] < w["t1_s"] <= 45.0 + 1e-6 and 0 < w["mean_m"] <= w["max_m"]
        assert w["mean_m"] >= horiz[name] * 0.5  # the worst window is no better than the run's typical error


def test_graph_updates_log_every_factor_once(compared):
    """isam2's updates.csv: one row per GNSS fix after the start (each became a factor, or a refusal says
    why), one per VO measurement, no row twice, and no camera frame taken for a duplicate."""
    out, _ = compared
    rows = (out / "isam2-updates.csv").read_text().splitlines()
    header, body = rows[0].split(","), [r.split(",") for r in rows[1:]]
    assert header[:4] == ["t", "sensor", "accepted", "reason"]
    keys = [(r[0], r[1]) for r in body]
    assert len(keys) == len(set(keys)), "a measurement logged twice"
    assert not [r for r in body if r[3] == "duplicate"]
    gnss = np.loadtxt(out.parent / "ds" / "gnss0.csv", delimiter=",", skiprows=1, usecols=0)
    init_t = json.loads((out / "metrics.json").read_text())["summary"]["trajectories"]["isam2"]["init_delay_s"]
    after = int(np.sum(gnss > init_t + 1e-9))
    g = [r for r in body if r[1] == "gnss"]
    assert len(g) == after and sum(r[2] == "1" for r in g) == after  # no gate: every good fix is a factor
    vo = [r for r in body if r[1] == "vo"]
    ekf_vo = [r for r in (out / "ekf-updates.csv").read_text().splitlines()[1:] if r.split(",")[1] == "vo"]
    assert abs(len(vo) - len(ekf_vo)) <= 2 and sum(r[2] == "1" for r in vo) > 100


@pytest.mark.skipif(CHROMIUM is None, reason="Chromium not installed (Debian package 'chromium'; `make test` "
                                             "installs it when it can)")
def test_report_renders_in_headless_chromium(compared, tmp_path):
    out, _ = compared
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           f"--user-data-dir={tmp_path / 'profile'}", "--enable-logging=stderr", "--v=0",
           "--virtual-time-budget=5000", "--dump-dom", (out / "report.html").as_uri()]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    body = re.search(r"<body[^>]*>", r.stdout)
    assert body, "no body in the rendered DOM"
    plots = re.search(r'data-plots="(\d+)"', body.group(0))
    loaded = re.search(r'data-plots-loaded="(\d+)"', body.group(0))
    assert plots and loaded, "the page's load script did not run"
    assert int(plots.group(1)) == 5  # trajectories, error against time + health, 3-sigma bounds, NEES, sensors
    assert loaded.group(1) == plots.group(1)
    assert 'data-verdict-visible="yes"' in body.group(0), "the verdict box is not visible at the top of the page"
    verdict = re.search(r'<div class="verdict" id="verdict">(.*?)</div>', r.stdout, re.S)
    assert verdict and "better than the EKF" in verdict.group(1) and "covered:" in verdict.group(1)
    assert "no VO in this run" not in r.stdout  # (the VO runs here: its quality and its updates are shown)
    decimals = re.findall(r"<td>-?([0-9]*\.[0-9]+)</td>", r.stdout)
    assert len(decimals) > 50
    for cell in decimals:  # 3 significant figures in every table (counts are integers, not rounded)
        assert len(cell.replace(".", "").lstrip("0")) <= 3, cell
    console = [ln for ln in r.stderr.splitlines() if "CONSOLE" in ln or "Uncaught" in ln]
    assert not console, console


def test_rerun_recording_reads_back(compared):
    out, _ = compared
    rows = count_rows(out / "rec.rrd")
    n_gt = len(np.loadtxt(out.parent / "ds" / "ground_truth.tum"))
    assert rows["/world/ground_truth/position"] == n_gt
    n_ekf = len(np.loadtxt(out / "ekf.tum"))
    assert rows["/world/ekf/position"] == n_ekf
    for e in ("/world/isam2/position", "/world/batch/position", "/world/gnss/used", "/plots/ekf/nees",
              "/plots/isam2-filtered/sigma3_north_m", "/plots/vo/tracked", "/world/isam2-filtered/sigma3"):
        assert rows.get(e, 0) > 10, (e, rows.get(e))
    assert rows["/plots/vo/tracked"] == 226  # 45 s at 5 fps + the first frame
    # the camera (the VO ran in this command): every frame at 1/4 size with its features and their tracks
    assert rows["/camera/image"] == 226 and rows["/camera/image/keypoints"] >= 220
    assert rows["/camera/image/tracks"] >= 220
    assert set(_image_sizes(out / "rec.rrd")) == {(160, 120)}  # 640x480 / 4
    assert max(len(s) for s in _column(out / "rec.rrd", "/camera/image/tracks", "LineStrips2D:strips")) > 0
    from rerun.chunk import RrdReader

    assert len(list(RrdReader(str(out / "rec.rrd")).blueprints())) == 1


def _column(path, entity: str, name: str) -> list:
    """Every row's value of one component column of one entity in a recording."""
    from rerun.chunk import RrdReader

    out = []
    for ch in RrdReader(str(path)).stream():
        if ch.entity_path == entity:
            out += ch.to_record_batch().column(name).to_pylist()
    return out


def _image_sizes(path, entity: str = "/camera/image") -> list[tuple[int, int]]:
    import cv2

    sizes = []
    for blob in _column(path, entity, "EncodedImage:blob"):
        img = cv2.imdecode(np.array(blob[0], dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        sizes.append((img.shape[1], img.shape[0]))
    return sizes


def test_rerun_logger_draws_tracks_at_the_reduced_size(tmp_path):
    """Without a file or a viewer the logger records to memory: a 640x480 frame at 1/4 with 3 features
    tracked over 12 frames, one lost after 5: keypoints at a quarter of their pixel coordinates, each track
    line the last TRACK_LENGTH positions, the lost one dropped."""
    from fusion.tools.rerun_log import TRACK_LENGTH, RerunLogger

    log = RerunLogger(None)
    img = np.zeros((480, 640), np.uint8)
    for k in range(12):
        ids = np.array([1, 2, 3]) if k < 5 else np.array([1, 2])
        pts = np.array([[100.0 + 4 * k, 200.0], [300.0, 40.0 + 8 * k], [500.0, 400.0]])[: len(ids)]
        log.frame(0.1 * k, img, pts, ids)
    rrd = tmp_path / "mem.rrd"
    rrd.write_bytes(log.memory().drain_as_bytes())
    rows = count_rows(rrd)
    assert rows["/camera/image"] == 12 and rows["/camera/image/keypoints"] == 12 and rows["/camera/image/tracks"] == 11
    assert set(_image_sizes(rrd)) == {(160, 120)}
    last = _column(rrd, "/camera/image/keypoints", "Points2D:positions")[-1]
    assert np.allclose(last, [[(100 + 44) / 4, 50], [75, (40 + 88) / 4]])
    strips = _column(rrd, "/camera/image/tracks", "LineStrips2D:strips")
    assert [len(s) for s in strips[3]] == [5, 5, 5] and [len(s) for s in strips[-1]] == [TRACK_LENGTH] * 2
    assert np.allclose(strips[-1][0][-1], [(100 + 44) / 4, 50])


def test_vo_rerun_logs_images_with_tracks(tmp_path):
    scen = load_scenario("urban-loop", {"duration_s": 14.0, "camera": {"enabled": True, "rate_hz": 5.0}})
    write_dataset(simulate(scen, seed=2)[0], tmp_path / "ds")
    r = _cli("vo", tmp_path / "ds", "--out", tmp_path / "vo", "--rerun", tmp_path / "vo.rrd")
    assert r.returncode == 0, r.stderr
    rows = count_rows(tmp_path / "vo.rrd")
    assert rows["/camera/image"] == 71 and rows["/camera/image/tracks"] >= 69
    from rerun.chunk import RrdReader

    assert len(list(RrdReader(str(tmp_path / "vo.rrd")).blueprints())) == 1  # map, time series, camera
    # run reusing that VO: the frames without tracks at half size, and the estimates as they came
    r = _cli("run", tmp_path / "ds", "--vo", tmp_path / "vo", "--estimator", "ekf", "--out", tmp_path / "ekf",
             "--rerun", tmp_path / "run.rrd", "--rerun-image-scale", "0.5")
    assert r.returncode == 0, r.stderr
    assert "71 camera frames without tracks" in r.stdout
    rows = count_rows(tmp_path / "run.rrd")
    assert rows["/camera/image"] == 71 and "/camera/image/tracks" not in rows
    assert set(_image_sizes(tmp_path / "run.rrd")) == {(320, 240)}
    from fusion.tools.rerun_log import live_filter

    keep = live_filter()  # the EKF's estimates (trajectory.tum), one every 0.1 s of data
    n_live = sum(keep(t) for t in np.loadtxt(tmp_path / "ekf" / "trajectory.tum")[:, 0])
    assert rows["/world/ekf/live"] == n_live and n_live > 10


def test_compare_errors(tmp_path):
    r = _cli("compare", tmp_path / "missing", "--out", tmp_path / "o")
    assert r.returncode == 1 and "Traceback" not in r.stderr
    r = _cli("compare", tmp_path, "--out", tmp_path / "o", "--estimators", "ekf,kalman")
    assert r.returncode == 1 and "kalman" in r.stderr


def test_consistency_helpers_against_analytic_values():
    rng = np.random.default_rng(0)
    n = 20000
    cov = np.tile(np.diag([4.0, 1.0]), (n, 1, 1))
    err = rng.standard_normal((n, 2)) * [2.0, 1.0]
    c = consistency(err, cov)
    assert c["mean"] == pytest.approx(2.0, abs=0.05)
    assert c["share_above_bound"] == pytest.approx(0.05, abs=0.005)
    lo, hi = nees_interval(100, 2)
    assert lo < 2 < hi and hi - lo == pytest.approx(0.78, abs=0.02)
    t = np.linspace(0, 10, 101)
    ref = np.column_stack([t * 10, np.zeros_like(t), np.zeros_like(t)])
    est = ref + np.column_stack([t * 0.1, np.zeros_like(t), np.zeros_like(t)])
    d = outage_drift(t, est, t, ref, [(5.0, 10.0)])[0]
    assert d["distance_m"] == pytest.approx(50.0) and d["end_m"] == pytest.approx(1.0)
    assert d["end_percent"] == pytest.approx(2.0)


def test_demo_runs_end_to_end_on_reduced_settings(tmp_path):
    """The README's first command, reduced (`--quick`: two estimators, a 25 s drive; on KITTI 00 the EKF only):
    both reports exist; the graph beats the EKF on the simulated drive (true noise models). KITTI 00 runs on
    the default config: with its metadata IMU noise the graph is far worse and far slower than the EKF there
    (docs/accuracy.md; with the oracle config, tuned on the truth, it was 8x better, which this test asserted
    before that config was moved to data/configs/oracle/)."""
    root = Path(__file__).resolve().parents[1]
    r = subprocess.run([sys.executable, str(root / "scripts" / "demo.py"), "--quick", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    for sub in ("kitti00-compare", "sim-drive-compare"):
        assert (tmp_path / sub / "report.html").is_file()
    m = json.loads((tmp_path / "kitti00-compare" / "metrics.json").read_text())
    assert m["ekf"]["ate"]["horizontal"]["rmse"] < 6.0  # default config: measured 4.7 m
    assert m["summary"]["covered_s"] > 0.95 * m["summary"]["truth_s"]  # the start 12 s in (was 92 s)
    s = json.loads((tmp_path / "sim-drive-compare" / "metrics.json").read_text())
    assert s["isam2"]["ate"]["horizontal"]["rmse"] < s["ekf"]["ate"]["horizontal"]["rmse"]
    assert "reports:" in r.stdout and (tmp_path / "sim-drive.rrd").is_file()


def test_rerun_spawn_without_a_display_is_a_clear_error(tmp_path):
    import os

    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    scen = load_scenario("urban-loop", {"duration_s": 20.0, "wheel": {"enabled": False}})
    write_dataset(simulate(scen, seed=1)[0], tmp_path / "ds")
    r = subprocess.run([sys.executable, "-m", "fusion.cli", "run", str(tmp_path / "ds"), "--out", str(tmp_path / "o"),
                        "--estimator", "ekf", "--rerun-spawn"], capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 1 and "no display" in r.stderr and "Traceback" not in r.stderr


def test_three_significant_figures():
    from fusion.tools.report import sig3

    cases = {0.968418: "0.968", 7.969: "7.97", 9.999: "10.0", 123.4: "123", 1234.5: "1230", 0.0012345: "0.00123",
             -2.5e-5: "-2.50e-05", 0.0: "0", 45.0: "45.0", 123456.0: "1.23e+05"}
    for v, want in cases.items():
        assert sig3(v) == want, (v, sig3(v), want)
    assert sig3(float("nan")) == "\u2013"


def test_worst_interval_finds_the_bump():
    from fusion.tools.compare import worst_interval

    t = np.arange(0.0, 100.0, 0.1)
    err = np.full_like(t, 0.5)
    err[(t >= 60) & (t < 70)] = 3.0  # a 10 s bump
    w = worst_interval(t, err, 10.0)
    assert w["t0_s"] == pytest.approx(60.0, abs=0.11) and w["mean_m"] == pytest.approx(3.0, abs=0.05)
    assert w["max_m"] == 3.0
    w = worst_interval(t, err)  # default window: a tenth of the span (10 s here)
    assert w["t1_s"] - w["t0_s"] == pytest.approx(9.99, abs=0.02)


def test_run_reuses_the_vo_output_of_fusion_vo(tmp_path):
    """`fusion vo DS --out DS-vo` then `fusion run DS`: the run says it reuses that output and uses exactly its
    measurements; another vo config (or --no-vo) does not reuse it, and says why."""
    scen = load_scenario("urban-loop", {"duration_s": 12.0, "camera": {"enabled": True, "rate_hz": 5.0},
                                        "wheel": {"enabled": False}})
    write_dataset(simulate(scen, seed=3)[0], tmp_path / "ds")
    r = _cli("vo", tmp_path / "ds", "--out", tmp_path / "ds-vo")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "ds-vo" / "vo_source.json").is_file()
    n_meas = len((tmp_path / "ds-vo" / "vo_measurements.csv").read_text().splitlines()) - 1
    r = _cli("run", tmp_path / "ds", "--out", tmp_path / "o1", "--estimator", "ekf")
    assert r.returncode == 0, r.stderr
    assert f"VO: reusing {tmp_path / 'ds-vo'} ({n_meas} measurements" in r.stdout, r.stdout
    assert json.loads((tmp_path / "o1" / "run.json").read_text())["vo_measurements"] == n_meas
    (tmp_path / "c.yaml").write_text("vo:\n  max_features: 250\n")
    r = _cli("run", tmp_path / "ds", "--out", tmp_path / "o2", "--estimator", "ekf", "--config", tmp_path / "c.yaml")
    assert r.returncode == 0, r.stderr
    assert "VO: computed on cam0" in r.stdout and "another vo config" in r.stdout, r.stdout
    r = _cli("run", tmp_path / "ds", "--out", tmp_path / "o3", "--estimator", "ekf", "--no-vo")
    assert r.returncode == 0 and "VO: off (--no-vo)" in r.stdout, r.stdout
    assert json.loads((tmp_path / "o3" / "run.json").read_text())["vo_measurements"] == 0
