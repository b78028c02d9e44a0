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
    assert int(plots.group(1)) == 6  # trajectories, error against time, 3-sigma bounds, NEES, sensor timelines, health
    assert loaded.group(1) == plots.group(1)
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


def test_vo_rerun_logs_images_with_tracks(tmp_path):
    scen = load_scenario("urban-loop", {"duration_s": 8.0, "camera": {"enabled": True, "rate_hz": 5.0}})
    write_dataset(simulate(scen, seed=2)[0], tmp_path / "ds")
    r = _cli("vo", tmp_path / "ds", "--out", tmp_path / "vo", "--rerun", tmp_path / "vo.rrd")
    assert r.returncode == 0, r.stderr
    rows = count_rows(tmp_path / "vo.rrd")
    assert rows["/camera/image"] == 41 and rows["/camera/image/tracks"] >= 40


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
    """The README's first command, reduced (`--quick`: two estimators, a 25 s drive): both reports exist and
    the graph beats the EKF on KITTI 00 with 1 fix in 10."""
    root = Path(__file__).resolve().parents[1]
    r = subprocess.run([sys.executable, str(root / "scripts" / "demo.py"), "--quick", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    for sub in ("kitti00-compare", "sim-drive-compare"):
        assert (tmp_path / sub / "report.html").is_file()
    m = json.loads((tmp_path / "kitti00-compare" / "metrics.json").read_text())
    assert m["isam2"]["ate"]["rmse"] < 0.3 * m["ekf"]["ate"]["rmse"]
    assert "reports:" in r.stdout and (tmp_path / "sim-drive.rrd").is_file()


def test_rerun_spawn_without_a_display_is_a_clear_error(tmp_path):
    import os

    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    scen = load_scenario("urban-loop", {"duration_s": 20.0, "wheel": {"enabled": False}})
    write_dataset(simulate(scen, seed=1)[0], tmp_path / "ds")
    r = subprocess.run([sys.executable, "-m", "fusion.cli", "run", str(tmp_path / "ds"), "--out", str(tmp_path / "o"),
                        "--estimator", "ekf", "--rerun-spawn"], capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 1 and "no display" in r.stderr and "Traceback" not in r.stderr
