"""The CLI as a robotics user meets it: --help with examples and units, piped output, next steps, fusion plot."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from fusion.cli import app
from fusion.sim.config import load_scenario
from fusion.sim.simulate import simulate
from fusion.tools.dataset import write_dataset

runner = CliRunner()


def _commands() -> list[list[str]]:
    import typer.main

    group = typer.main.get_command(app)
    out = []
    for name, cmd in group.commands.items():
        if hasattr(cmd, "commands"):
            out += [[name, sub] for sub in cmd.commands]
        else:
            out.append([name])
    return out


def test_every_command_has_examples_and_units():
    cmds = _commands()
    assert len(cmds) >= 14
    for cmd in cmds:
        r = runner.invoke(app, [*cmd, "--help"], terminal_width=120)
        assert r.exit_code == 0, (cmd, r.output)
        assert "Examples:" in r.output, cmd
        examples = r.output.split("Examples:", 1)[1]
        assert f"fusion {' '.join(cmd)}" in examples or cmd == ["calibrate", "imu-noise"], (cmd, examples)
        assert "--no-no-" not in r.output
    square = runner.invoke(app, ["calibrate", "camera", "--help"], terminal_width=120).output
    assert re.search(r"--square\s+<float>\s+square size \[m\]", square), square
    run = runner.invoke(app, ["run", "--help"], terminal_width=120).output
    for unit in ("[s from start]", "more [s]", "[count]"):
        assert unit in run, unit
    top = runner.invoke(app, ["--help"], terminal_width=120).output
    assert "factor-graph" in top and "fusion compare DATASET --out DIR" in top and "fusion plot" in top


def test_piped_output_is_not_cut_to_80_columns(tmp_path):
    scen = load_scenario("urban-loop", {"duration_s": 20.0})
    write_dataset(simulate(scen, seed=2)[0], tmp_path / "ds")
    r = subprocess.run([sys.executable, "-m", "fusion.cli", "info", str(tmp_path / "ds")], capture_output=True,
                       text=True, timeout=120, env={"PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stderr
    assert "\u2026" not in r.stdout, r.stdout  # no cell cut to "46408..."
    assert "samples" in r.stdout and "duration s" in r.stdout and "longest gap s" in r.stdout
    r = subprocess.run([sys.executable, "-m", "fusion.cli", "run", str(tmp_path / "ds"), "--out", str(tmp_path / "o"),
                        "--estimator", "ekf"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("ekf: ")]
    assert lines and all(re.fullmatch(r"ekf: \d+ % \(\d+\.\d s\)", ln) for ln in lines), r.stderr
    assert "\x1b[" not in r.stderr and "\r" not in r.stderr  # plain lines, no terminal control codes


def test_validate_gives_the_next_steps(tmp_path):
    scen = load_scenario("urban-loop", {"duration_s": 10.0})
    ds = simulate(scen, seed=1)[0]
    write_dataset(ds, tmp_path / "full")
    r = runner.invoke(app, ["validate", str(tmp_path / "full")])
    assert r.exit_code == 0 and "next:" in r.output
    assert f"fusion run {tmp_path / 'full'} --out" in r.output and f"fusion compare {tmp_path / 'full'}" in r.output
    # a GNSS-only dataset (an NMEA log converted): run cannot use it, and validate says so and what to do
    (tmp_path / "gnss").mkdir()
    nmea = tmp_path / "log.nmea"
    nmea.write_text("".join(_nmea(f"GPGGA,12000{k}.00,4807.{38 + k:03d},N,01131.{k:03d},E,1,08,0.9,545.4,M,46.9,M,,")
                            for k in range(5)))
    r = runner.invoke(app, ["convert", "nmea", str(nmea), str(tmp_path / "gnss-only"), "--force"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["validate", str(tmp_path / "gnss-only")])
    assert r.exit_code == 0
    assert "no IMU stream: fusion run and fusion compare need one" in r.output
    assert f"fusion info {tmp_path / 'gnss-only'}" in r.output and "fusion run" not in r.output.split("next:")[1]


def test_calibrate_camera_warns_when_the_pattern_does_not_match(tmp_path):
    r = runner.invoke(app, ["simulate-calibration", str(tmp_path / "cal"), "--seed", "0"])
    assert r.exit_code == 0, r.output
    nxt = r.output.split("next:", 1)[1].splitlines()
    cam = next(ln.strip() for ln in nxt if "calibrate camera" in ln)
    assert "--pattern 9x6" in cam and "--square 0.025" in cam
    assert any("calibrate imu-bias" in ln and "heading_090.csv" in ln for ln in nxt)
    ok = runner.invoke(app, ["calibrate", "camera", str(tmp_path / "cal" / "camera" / "*.png"), "--pattern", "9x6",
                             "--square", "0.025", "--out", str(tmp_path / "ok.yml")])
    assert ok.exit_code == 0 and "warning" not in ok.output, ok.output
    # 8x6 on a 9x6 board: OpenCV finds it in a few views only (a part of the board); warned, not quiet
    bad = runner.invoke(app, ["calibrate", "camera", str(tmp_path / "cal" / "camera" / "*.png"), "--pattern", "8x6",
                              "--square", "0.025", "--out", str(tmp_path / "bad.yml")])
    assert bad.exit_code == 0 and re.search(r"warning: the 8x6 pattern was not found in \d+ of 20 views", bad.output), \
        bad.output
    # a pattern found nowhere is an error naming it
    none = runner.invoke(app, ["calibrate", "camera", str(tmp_path / "cal" / "camera" / "*.png"), "--pattern", "7x5",
                               "--square", "0.025", "--out", str(tmp_path / "none.yml")])
    assert none.exit_code == 1 and "no 7x5 chessboard found" in none.output


def _nmea(body: str) -> str:
    c = 0
    for ch in body:
        c ^= ord(ch)
    return f"${body}*{c:02X}\n"


def test_fusion_plot_writes_the_figure(tmp_path):
    scen = load_scenario("urban-loop", {"duration_s": 20.0, "wheel": {"enabled": False}})
    write_dataset(simulate(scen, seed=5)[0], tmp_path / "ds")
    for est in ("ekf", "isam2"):
        r = runner.invoke(app, ["run", str(tmp_path / "ds"), "--out", str(tmp_path / est), "--estimator", est])
        assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["plot", str(tmp_path / "ekf"), str(tmp_path / "isam2"), "--ref",
                            str(tmp_path / "ds" / "ground_truth.tum"), "--save", str(tmp_path / "p.png")])
    assert r.exit_code == 0, r.output
    assert "3 trajectories" in r.output  # ekf, isam2 smoothed, isam2 filtered
    from PIL import Image

    im = Image.open(tmp_path / "p.png")
    assert im.size[0] > 1000 and im.size[1] > 600
    # the error curves are the metrics' own: the legend's RMSE equals fusion run's
    from fusion.tools.plot_runs import collect, errors
    from fusion.tools.tum import read_tum

    curves = collect([tmp_path / "isam2"])
    errs = errors(curves, read_tum(tmp_path / "ds" / "ground_truth.tum"), "se3")
    m = json.loads((tmp_path / "isam2" / "metrics.json").read_text())["isam2"]
    label = next(c.label for c in curves if not c.filtered)
    assert errs[label][3] == pytest.approx(m["ate"]["horizontal"]["rmse"], rel=1e-5)  # (TUM: 1 um)
    t, e = errs[label][0], errs[label][1]
    assert np.sqrt(np.mean(e**2)) == pytest.approx(m["ate"]["horizontal"]["rmse"], rel=0.05)
    r = runner.invoke(app, ["plot", str(tmp_path / "nowhere")], env={"DISPLAY": ""})
    assert r.exit_code == 1
