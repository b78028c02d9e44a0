"""End-to-end: fusion simulate -> fusion run (each estimator) -> files, metrics; bad input is a clear error."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from fusion.cli import app
from fusion.tools.tum import read_tum


@pytest.fixture(scope="module")
def sim_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "ds"
    r = CliRunner().invoke(app, ["simulate", "urban-loop", str(out), "--duration", "40", "--seed", "5"])
    assert r.exit_code == 0, r.output
    return out


@pytest.mark.parametrize("estimator", ["ekf", "isam2", "fixed-lag", "batch", "online"])
def test_run_writes_every_output(sim_dataset, tmp_path, estimator):
    out = tmp_path / estimator
    r = CliRunner().invoke(app, ["run", str(sim_dataset), "--estimator", estimator, "--out", str(out)])
    assert r.exit_code == 0, r.output
    names = {p.name for p in out.iterdir()}
    assert {"trajectory.tum", "trajectory.csv", "updates.csv", "config.yaml", "metrics.json", "run.json"} <= names
    if estimator in ("isam2", "fixed-lag", "online"):
        assert {"filtered.tum", "filtered.csv"} <= names
    t, p, q = read_tum(out / "trajectory.tum")
    assert len(t) > 100 and np.all(np.diff(t) > 0) and np.allclose(np.linalg.norm(q, axis=1), 1, atol=1e-6)
    metrics = json.loads((out / "metrics.json").read_text())
    m = metrics[estimator]
    assert {"ate", "rpe", "t_rel_percent", "r_rel_deg_per_100m"} <= set(m)
    assert m["ate"]["horizontal"]["rmse"] < 2.0  # 1.5 m GNSS noise at 10 Hz, 40 s
    header = (out / "trajectory.csv").read_text().splitlines()[0].split(",")
    assert header[:8] == ["t", "P_E", "P_N", "psi", "theta", "phi", "V_E", "V_N"]


def test_ablation_options(sim_dataset, tmp_path):
    out = tmp_path / "abl"
    r = CliRunner().invoke(app, ["run", str(sim_dataset), "--estimator", "ekf", "--out", str(out), "--gnss-decimate", "5",
                                 "--gnss-outage", "15:25", "--no-wheel"])
    assert r.exit_code == 0, r.output
    ups = (out / "updates.csv").read_text().splitlines()[1:]
    gnss_t = [float(line.split(",")[0]) for line in ups if line.split(",")[1] == "gnss"]
    assert gnss_t and not any(15 <= t < 25 for t in gnss_t)
    assert all(abs(b - a - 0.5) < 1e-6 for a, b in zip(gnss_t, gnss_t[1:]) if b - a < 5)
    assert not any(line.split(",")[1] == "wheel" for line in ups)


@pytest.mark.parametrize("args,needle", [(["--gnss-outage", "30"], "expected T0:T1"),
                                         (["--gnss-outage", "30:10"], "T1 must be after T0"),
                                         (["--estimator", "kalman"], "kalman")])
def test_bad_options_are_clear_errors(sim_dataset, tmp_path, args, needle):
    r = CliRunner().invoke(app, ["run", str(sim_dataset), "--out", str(tmp_path / "x"), *args])
    assert r.exit_code != 0 and needle in r.output
    assert "Traceback" not in r.output


def test_no_heading_is_a_clear_error(tmp_path):
    ds = tmp_path / "still"
    assert CliRunner().invoke(app, ["simulate", "standstill", str(ds), "--duration", "20"]).exit_code == 0
    r = CliRunner().invoke(app, ["run", str(ds), "--estimator", "ekf", "--out", str(tmp_path / "o")])
    assert r.exit_code == 1 and "heading cannot be initialised" in r.output


def test_evaluate_matches_run_metrics_and_rejects_bad_input(sim_dataset, tmp_path):
    out = tmp_path / "e"
    assert CliRunner().invoke(app, ["run", str(sim_dataset), "--estimator", "ekf", "--out", str(out)]).exit_code == 0
    js = tmp_path / "m.json"
    r = CliRunner().invoke(app, ["evaluate", str(out / "trajectory.tum"), str(sim_dataset / "ground_truth.tum"),
                                 "--align", "se3", "--json", str(js)])
    assert r.exit_code == 0, r.output
    ours = json.loads(js.read_text())["ate"]["rmse"]
    assert ours == pytest.approx(json.loads((out / "metrics.json").read_text())["ekf"]["ate"]["rmse"], abs=1e-4)
    r = CliRunner().invoke(app, ["evaluate", str(out / "trajectory.tum"), str(sim_dataset / "ground_truth.tum"),
                                 "--align", "affine"])
    # a choice checked by the option parser before any work: exit 2 (usage error), naming option and value
    assert r.exit_code == 2 and "'--align'" in r.output and "affine" in r.output
    bad = tmp_path / "bad.tum"
    bad.write_text("0 1 2 3 0 0 0 1\n0.1 1 2 nan 0 0 0 1\n")
    r = CliRunner().invoke(app, ["evaluate", str(bad), str(sim_dataset / "ground_truth.tum")])
    assert r.exit_code == 1 and "bad.tum:2" in r.output
