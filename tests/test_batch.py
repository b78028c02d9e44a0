"""fusion batch: 4 simulated drives plus one corrupt recording on both backends; results identical to
sequential `fusion run`; a rerun skips what is done; a worker killed mid-batch is retried or reported."""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from fusion.cli import app
from fusion.tools import batch as B

ROOT = Path(__file__).resolve().parents[1]
DRIVES = [f"drive{k}" for k in range(1, 5)]
# byte-identical between any two runs of the same recording (run.json and batch.json hold wall times)
SAME_BYTES = ("trajectory.tum", "trajectory.csv", "filtered.tum", "filtered.csv", "updates.csv", "metrics.json",
              "config.yaml")


def _simulate(out: Path, seed: int, duration: float) -> None:
    r = CliRunner().invoke(app, ["simulate", "urban-loop", str(out), "--duration", str(duration), "--seed", str(seed)])
    assert r.exit_code == 0, r.output


@pytest.fixture(scope="module")
def fleet(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("fleet")
    for k, name in enumerate(DRIVES, start=1):
        _simulate(root / name, k, 20)
    shutil.copytree(root / "drive1", root / "broken")
    imu = root / "broken" / "imu0.csv"
    lines = imu.read_text().splitlines()
    lines[49] = "1.0,abc,0,0,0,0,0,20"  # line 50: a non-numeric ax
    imu.write_text("\n".join(lines) + "\n")
    return root


def _batch(*args: str):
    return CliRunner().invoke(app, ["batch", *args])


def _summary(out: Path) -> list[dict]:
    with (out / "summary.csv").open(newline="") as fh:
        return list(csv.DictReader(fh))


def _check_batch(out: Path, result) -> None:
    assert result.exit_code == 1, result.output  # one recording failed
    assert result.output.strip().splitlines()[-1] == "done 4 / failed 1 / skipped 0"
    rows = _summary(out)
    assert [r["name"] for r in rows][0] == "broken"  # the worst first: the failure
    assert rows[0]["status"] == "failed"
    assert "broken/imu0.csv:50: field 'ax'" in rows[0]["error"] and "\n" not in rows[0]["error"]
    done = rows[1:]
    assert sorted(r["name"] for r in done) == DRIVES and {r["status"] for r in done} == {"done"}
    ates = [float(r["ate_isam2_m"]) for r in done]
    assert ates == sorted(ates, reverse=True)  # worst first
    for r in done:
        assert 0.0 < float(r["ate_isam2_m"]) < 1.5  # 1.5 m GNSS noise, 20 s
        assert float(r["duration_s"]) == pytest.approx(20.0, abs=0.02)
        assert 80 < float(r["distance_m"]) < 160  # 50 km/h legs with a stop, over the estimated ~10 s
        assert float(r["wall_s"]) > 0 and float(r["cpu_s"]) > 0
        shares = [float(r[k]) for k in r if k.startswith("health_")]  # the run's health.csv, time shares
        assert shares and sum(shares) == pytest.approx(1.0, abs=1e-9)
    html = (out / "summary.html").read_text()
    assert "Error against distance" in html and "data:image/png;base64," in html and "broken" in html
    assert not (out / "broken").exists()  # a failed recording leaves no folder
    assert not list((out / B.STATE_DIR).glob("*.running")) and not list(out.glob(".*.tmp"))


def _same_outputs(a: Path, b: Path, marker: bool = True) -> None:
    names_a = {p.name for p in a.iterdir()} - {B.MARKER}
    assert names_a == {p.name for p in b.iterdir()} - {B.MARKER}
    for f in SAME_BYTES:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f"{a / f} differs from {b / f}"
    ra, rb = (json.loads((d / "run.json").read_text()) for d in (a, b))
    ra.pop("timing"), rb.pop("timing")
    assert ra == rb
    if marker:
        ma, mb = (json.loads((d / B.MARKER).read_text()) for d in (a, b))
        for m in (ma, mb):
            for k in ("wall_s", "cpu_s", "worker_max_rss_mb", "host", "pid", "backend", "attempt", "finished"):
                m.pop(k)
        assert ma == mb


@pytest.fixture(scope="module")
def local_out(fleet, tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "out"
    return out, _batch(str(fleet / "*"), "--out", str(out), "--workers", "2")


@pytest.fixture(scope="module")
def ray_session():
    pytest.importorskip("ray", reason="the ray extra is not installed (pip install '.[ray]')")
    import ray

    B.start_ray(None, 2)  # one instance for the module: run_batch reuses it and leaves it running
    yield
    ray.shutdown()


def test_local_batch(local_out):
    out, result = local_out
    _check_batch(out, result)


def test_ray_batch_identical_to_local(fleet, local_out, ray_session, tmp_path):
    out = tmp_path / "out"
    result = _batch(str(fleet / "*"), "--out", str(out), "--backend", "ray")
    _check_batch(out, result)
    for name in DRIVES:
        _same_outputs(out / name, local_out[0] / name)
    assert json.loads((out / "drive1" / B.MARKER).read_text())["backend"] == "ray"
    # a rerun on Ray skips the 4 (the broken one is tried again and fails again)
    before = {n: (out / n / B.MARKER).stat().st_mtime_ns for n in DRIVES}
    again = _batch(str(fleet / "*"), "--out", str(out), "--backend", "ray")
    assert again.output.strip().splitlines()[-1] == "done 0 / failed 1 / skipped 4"
    assert before == {n: (out / n / B.MARKER).stat().st_mtime_ns for n in DRIVES}
    assert len(_summary(out)) == 5


def test_batch_identical_to_sequential_fusion_run(fleet, local_out, tmp_path):
    for name in DRIVES:
        r = CliRunner().invoke(app, ["run", str(fleet / name), "--out", str(tmp_path / name)])
        assert r.exit_code == 0, r.output
        _same_outputs(local_out[0] / name, tmp_path / name, marker=False)


def test_local_rerun_skips_done(fleet, local_out):
    out, _ = local_out
    before = {n: (out / n / B.MARKER).stat().st_mtime_ns for n in DRIVES}
    result = _batch(str(fleet / "*"), "--out", str(out), "--workers", "2")
    assert result.exit_code == 1
    assert result.output.strip().splitlines()[-1] == "done 0 / failed 1 / skipped 4"
    assert before == {n: (out / n / B.MARKER).stat().st_mtime_ns for n in DRIVES}
    rows = _summary(out)
    assert [r["status"] for r in rows] == ["failed"] + ["skipped"] * 4
    assert all(float(r["ate_isam2_m"]) > 0 for r in rows[1:])  # read back from the markers
    # another estimator set into the same folder is refused, nothing is touched
    other = _batch(str(fleet / "*"), "--out", str(out), "--estimator", "ekf")
    assert other.exit_code == 1 and "made with --estimator isam2, not ekf" in other.output


def test_several_estimators_write_what_compare_writes(fleet, tmp_path):
    out = tmp_path / "out"
    result = _batch(str(fleet / "drive2"), "--out", str(out), "--estimator", "ekf,isam2")
    assert result.exit_code == 0, result.output
    r = CliRunner().invoke(app, ["compare", str(fleet / "drive2"), "--out", str(tmp_path / "cmp"),
                                 "--estimators", "ekf,isam2"])
    assert r.exit_code == 0, r.output
    got, ref = out / "drive2", tmp_path / "cmp"
    assert {p.name for p in got.iterdir()} - {B.MARKER} == {p.name for p in ref.iterdir()}
    for f in ("ekf.tum", "isam2.tum", "isam2-filtered.csv", "ekf-updates.csv"):
        assert (got / f).read_bytes() == (ref / f).read_bytes()
    mg, mr = (json.loads((d / "metrics.json").read_text()) for d in (got, ref))
    for m in (mg, mr):
        m.pop("summary")  # the verdict: it quotes the wall times
        for v in m.values():
            v.pop("timing")
    assert mg == mr
    row = _summary(out)[0]
    assert float(row["ate_ekf_m"]) == pytest.approx(mr["ekf"]["ate"]["rmse"], rel=1e-5)
    assert float(row["ate_isam2_m"]) == pytest.approx(mr["isam2"]["ate"]["rmse"], rel=1e-5)


def test_killed_worker_is_retried_or_reported(fleet, tmp_path):
    """SIGKILL the worker of `long1` once (retried, then done) and of `long2` on both attempts (reported)."""
    src = tmp_path / "src"
    for k, name in enumerate(("long1", "long2"), start=11):
        _simulate(src / name, k, 60)
    for name in DRIVES[:2]:
        shutil.copytree(fleet / name, src / name)
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "fusion.cli", "batch", str(src / "*"), "--out", str(out),
                             "--workers", "2"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    kill = {("long1", 1), ("long2", 1), ("long2", 2)}
    killed = set()
    deadline = time.monotonic() + 120
    while proc.poll() is None and time.monotonic() < deadline:
        for name, attempt in kill - killed:
            marker = out / B.STATE_DIR / f"{name}.running"
            try:
                info = json.loads(marker.read_text())
            except (OSError, ValueError):
                continue
            if info["attempt"] == attempt:
                os.kill(info["pid"], signal.SIGKILL)
                killed.add((name, attempt))
        time.sleep(0.005)
    output, _ = proc.communicate(timeout=120)
    assert killed == kill, output
    assert proc.returncode == 1, output
    assert output.strip().splitlines()[-1] == "done 3 / failed 1 / skipped 0", output
    rows = {r["name"]: r for r in _summary(out)}
    assert rows["long2"]["status"] == "failed"
    assert "worker process died" in rows["long2"]["error"] and "attempt 2 of 2" in rows["long2"]["error"]
    assert rows["long1"]["status"] == "done" and json.loads((out / "long1" / B.MARKER).read_text())["attempt"] == 2
    assert float(rows["long1"]["ate_isam2_m"]) < 1.5
    assert not (out / "long2").exists() and not list(out.glob(".long*.tmp"))
    assert not list((out / B.STATE_DIR).glob("*.running"))


def test_health_share_and_excluded_sensors(tmp_path):
    (tmp_path / "health.csv").write_text("t,state,sensor\n0.0,ok,\n1.0,degraded,gnss0\n1.5,ok,\n3.5,lost,wheel0\n"
                                         "4.0,ok,\n")
    h = B.health_facts(tmp_path, "isam2")
    # intervals 1, 0.5, 2, 0.5 (median 0.75 for the last row): ok 1 + 2 + 0.75, degraded 0.5, lost 0.5
    assert h["health"] == pytest.approx({"ok": 3.75 / 4.75, "degraded": 0.5 / 4.75, "lost": 0.5 / 4.75}, abs=1e-12)
    assert h["sensors_excluded"] == ["gnss0", "wheel0"]
    assert B.health_facts(tmp_path / "nothing", "isam2") == {}


def test_summary_order_worst_first():
    def o(name, status, ate=None, health=None):
        rec = {"ate_m": {"isam2": ate}} if ate is not None else {}
        if health:
            rec["health"] = health
        return B.Outcome(name, f"/d/{name}", status, error="x" if status == "failed" else "", record=rec)

    outs = [o("a", "done", 0.5), o("b", "failed"), o("c", "skipped", 2.0),
            o("d", "done", None, {"ok": 0.9, "lost": 0.1}), o("e", "done", None, {"ok": 0.5, "lost": 0.5})]
    header, rows = B.summary_rows(outs, ["isam2"])
    assert [r["name"] for r in rows] == ["b", "c", "a", "e", "d"]
    assert {"health_ok", "health_lost"} <= set(header)
    assert rows[1]["health_ok"] is None and math.isclose(rows[3]["health_lost"], 0.5)


def test_inputs(tmp_path, fleet):
    (tmp_path / "day1").mkdir()
    (tmp_path / "day2").mkdir()
    for d in ("day1", "day2"):
        shutil.copytree(fleet / "drive1", tmp_path / d / "drive")
    lst = tmp_path / "list.txt"
    lst.write_text("# fleet\nday1/drive\n\nday2/drive  # the second day\n")
    recs, _ = B.resolve_inputs([str(lst), str(tmp_path / "day1" / "drive")])  # the duplicate path counts once
    assert [r.name for r in recs] == ["day1__drive", "day2__drive"]
    (tmp_path / "run.bag").write_bytes(b"")
    r = _batch(str(tmp_path / "run.bag"), "--out", str(tmp_path / "o"))
    assert r.exit_code == 1 and "bag files are not supported by fusion batch yet" in r.output
    lst.write_text("day1/drive\nday3/drive\n")
    r = _batch(str(lst), "--out", str(tmp_path / "o"))
    assert r.exit_code == 1 and "list.txt:2: 'day3/drive': no such dataset folder" in r.output
    assert not (tmp_path / "o" / "day1__drive").exists()
