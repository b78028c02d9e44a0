"""Issue 21, input side: every defect found by feeding bad input on purpose, reproduced here first.

CLI cases run through typer's CliRunner and assert the exit code, that the one-line message names the
file, line and field, and that no traceback is printed. A fast subset of the fuzz harness
(``scripts/bench.py fuzz``) runs at the end.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import stat
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import ROOT
from fusion.cli import app
from fusion.errors import ConfigError, DataError
from fusion.fileio import atomic
from fusion.fileio.atomic import MARKER, atomic_directory, clean_stale, write_text_atomic

sys.path.insert(0, str(ROOT / "scripts"))


def cli(*args) -> tuple[int, str]:
    r = CliRunner().invoke(app, [str(a) for a in args])
    out = r.output
    assert "Traceback" not in out, out
    if r.exception is not None and not isinstance(r.exception, SystemExit):
        raise AssertionError(f"uncaught {r.exception!r}: {out}")
    return r.exit_code, out


def one_error(*args) -> str:
    """Run a command that must fail: exit 1, an ``error:`` line, no traceback; returns the output."""
    code, out = cli(*args)
    assert code == 1, out
    assert out.startswith("error: ") or "\nerror: " in out, out
    return out


@pytest.fixture(scope="module")
def sim(tmp_path_factory) -> Path:
    """A 20 s simulated drive (IMU, GNSS, wheel speed, ground truth), written by the tool."""
    from fusion.sim.config import load_scenario
    from fusion.sim.simulate import simulate
    from fusion.tools.dataset import write_dataset

    out = tmp_path_factory.mktemp("hard") / "sim"
    write_dataset(simulate(load_scenario("urban-loop", {"duration_s": 20.0}), 3)[0], out)
    return out


@pytest.fixture
def copy(sim, tmp_path) -> Path:
    """A copy of ``sim`` to corrupt (the copy has no marker: it is the user's folder now)."""
    dst = tmp_path / "ds"
    shutil.copytree(sim, dst)
    (dst / MARKER).unlink()
    return dst


def _edit(path: Path, old: str, new: str, count: int = 1) -> None:
    text = path.read_text()
    assert old in text, (old, path)
    path.write_text(text.replace(old, new, count))


def _nmea_log(path: Path) -> Path:
    """A small valid NMEA log (five GGA fixes, 1 Hz)."""
    from functools import reduce

    lines = []
    for k in range(5):
        body = f"GPGGA,1235{10 + k}.00,4807.{38 + k:03d},N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"
        lines.append(f"${body}*{reduce(lambda a, c: a ^ ord(c), body, 0):02X}")
    path.write_text("\n".join(lines) + "\n")
    return path


def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


# ---------------------------------------------------------------------------------- 1. atomic.py
@pytest.mark.parametrize("mask,file_mode,dir_mode", [(0o022, 0o644, 0o755), (0o077, 0o600, 0o700), (0o002, 0o664, 0o775)])
def test_outputs_follow_the_umask(tmp_path, mask, file_mode, dir_mode):
    old = os.umask(mask)
    try:
        f = write_text_atomic(tmp_path / "a.txt", "x\n")
        with atomic_directory(tmp_path / "d") as tmp:
            write_text_atomic(tmp / "b.txt", "y\n")
    finally:
        os.umask(old)
    assert stat.S_IMODE(f.stat().st_mode) == file_mode
    assert stat.S_IMODE((tmp_path / "d").stat().st_mode) == dir_mode
    assert stat.S_IMODE((tmp_path / "d" / "b.txt").stat().st_mode) == file_mode


def _dead_pid() -> int:
    pid = 4_000_000  # above the default pid_max (4194304 is the 64-bit limit); check it is unused
    while True:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return pid
        except PermissionError:
            pass
        pid += 1


def test_leftovers_after_sigkill_are_cleaned_and_reported(tmp_path):
    dead = _dead_pid()
    (tmp_path / f".trajectory.tum.{dead}.abc123.tmp").write_text("half")
    (tmp_path / ".trajectory.tum.k2j3h4.tmp").write_text("half, earlier version")  # no PID: always stale
    live = tmp_path / f".trajectory.tum.{os.getpid()}.zzz.tmp"  # a write in progress (this process): kept
    live.write_text("in progress")
    (tmp_path / f".out.{dead}.q1w2e3.tmp").mkdir()
    (tmp_path / f".out.{dead}.q1w2e3.tmp" / "x.csv").write_text("1")
    notes = clean_stale(tmp_path / "trajectory.tum")
    assert len(notes) == 2 and all("removed" in n for n in notes)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([live.name, f".out.{dead}.q1w2e3.tmp"])
    # the next write of a folder cleans its own leftovers
    with atomic_directory(tmp_path / "out") as tmp:
        write_text_atomic(tmp / "run.json", "{}")
    assert not (tmp_path / f".out.{dead}.q1w2e3.tmp").exists()
    assert (tmp_path / "out" / "run.json").read_text() == "{}"


def test_killed_between_the_two_renames_restores_the_old_folder(tmp_path):
    dead = _dead_pid()
    old = tmp_path / f".out.old-{dead}"
    old.mkdir()
    (old / "metrics.json").write_text("{}")
    notes = clean_stale(tmp_path / "out")
    assert notes and notes[0].startswith("restored")
    assert (tmp_path / "out" / "metrics.json").read_text() == "{}" and not old.exists()


def test_cli_prints_the_cleanup_as_a_note(sim, tmp_path):
    dead = _dead_pid()
    (tmp_path / f".ds.{dead}.aaaaaa.tmp").mkdir()
    code, out = cli("simulate", "standstill", tmp_path / "ds", "--duration", "3")
    assert code == 0, out
    assert f"note: removed {tmp_path / f'.ds.{dead}.aaaaaa.tmp'}" in out
    assert not (tmp_path / f".ds.{dead}.aaaaaa.tmp").exists()


# ---------------------------------------------------------------------------------- 2. data loss
def test_convert_force_never_deletes_the_source_folder(tmp_path):
    """The reported case: ``fusion convert nmea logs/drive.nmea logs --force`` deleted the log and a README."""
    logs = tmp_path / "logs"
    logs.mkdir()
    _nmea_log(logs / "drive.nmea")
    (logs / "README").write_text("my notes\n")
    before = _digest(logs)
    out = one_error("convert", "nmea", logs / "drive.nmea", logs, "--force")
    assert "contains the input" in out and "drive.nmea" in out
    assert _digest(logs) == before


def test_force_refuses_a_folder_not_written_by_the_tool(tmp_path):
    """No marker: not ours (a README, a source log ...); a marker but an added file: that file is not ours."""
    src = _nmea_log(tmp_path / "drive.nmea")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "README.md").write_text("keep me\n")
    out = one_error("convert", "nmea", src, mine, "--force")
    assert "not written by fusion" in out and (mine / "README.md").read_text() == "keep me\n"
    ds = tmp_path / "ds"
    assert cli("convert", "nmea", src, ds)[0] == 0
    assert (ds / MARKER).is_file()
    (ds / "notes.txt").write_text("added by the user\n")
    out = one_error("convert", "nmea", src, ds, "--force")
    assert "notes.txt" in out and (ds / "notes.txt").is_file()
    (ds / "notes.txt").unlink()
    assert cli("convert", "nmea", src, ds, "--force")[0] == 0  # its own output: replaced


def test_force_replaces_a_dataset_written_before_markers(copy):
    """Decision for existing datasets without the marker: dataset.yaml of this format and only the writer's
    kinds of files (.csv/.tum/.yaml, a camera's image folder) -> replaceable; anything else -> refused."""
    from fusion.tools.dataset import is_legacy_dataset

    assert is_legacy_dataset(copy)
    code, out = cli("simulate", "standstill", copy, "--duration", "3", "--force")
    assert code == 0, out
    assert (copy / MARKER).is_file()
    (copy / MARKER).unlink()
    (copy / "README.md").write_text("x")
    assert not is_legacy_dataset(copy)
    one_error("simulate", "standstill", copy, "--duration", "3", "--force")
    assert (copy / "README.md").read_text() == "x"


def test_a_dataset_is_never_written_over_itself(sim, tmp_path):
    from fusion.tools.dataset import read_dataset, write_dataset

    ds = tmp_path / "ds"
    shutil.copytree(sim, ds)
    before = _digest(ds)
    with pytest.raises(FileExistsError, match="is the input"):
        write_dataset(read_dataset(ds), ds, overwrite=True)
    assert _digest(ds) == before


def test_atomic_directory_rule_applies_to_every_output_folder(tmp_path):
    """run/compare folders get the same rule through atomic_directory: unmarked folders are not replaced."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "run.json").write_text("{}")
    with pytest.raises(FileExistsError, match="not written by fusion"):
        with atomic_directory(out, overwrite=True, kind="run"):
            pass
    with pytest.raises(FileExistsError, match="contains the input"):
        with atomic_directory(tmp_path, overwrite=True, protect=[out / "run.json"]):
            pass
    assert (out / "run.json").read_text() == "{}"
    shutil.rmtree(out)
    with atomic_directory(out, kind="run") as tmp:
        write_text_atomic(tmp / "run.json", '{"a": 1}')
    assert atomic.read_marker(out)["kind"] == "run" and atomic.read_marker(out)["files"] == ["run.json"]
    with atomic_directory(out, overwrite=True, kind="run") as tmp:  # ours: replaced, nothing stale stays
        write_text_atomic(tmp / "trajectory.tum", "")
    assert sorted(p.name for p in out.iterdir()) == sorted([MARKER, "trajectory.tum"])


def test_run_force_never_replaces_a_dataset(sim, tmp_path):
    """A dataset is a fusion folder too, but of another kind: ``run --out DATASET --force`` keeps it."""
    other = tmp_path / "other"
    shutil.copytree(sim, other)
    before = _digest(other)
    out = one_error("run", other, "--estimator", "ekf", "--out", other, "--force")
    assert "is the input" in out
    out = one_error("run", sim, "--estimator", "ekf", "--out", other, "--force")
    assert "it holds fusion output of kind 'dataset' and this command writes kind 'output'" in out
    assert _digest(other) == before


def test_a_failed_write_leaves_nothing(tmp_path):
    with pytest.raises(RuntimeError):
        with atomic_directory(tmp_path / "o") as tmp:
            write_text_atomic(tmp / "a.csv", "1")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------------- 3. tracebacks
def _deny(monkeypatch):
    """PermissionError from every atomic write (root ignores chmod 0555, so the folder is made 'read-only'
    for the test by the same error the OS raises)."""
    def refuse(*a, dir=None, **k):
        raise PermissionError(13, "Permission denied", str(dir))

    monkeypatch.setattr(atomic.tempfile, "mkstemp", refuse)
    monkeypatch.setattr(atomic.tempfile, "mkdtemp", refuse)


def test_read_only_output_is_one_line(sim, tmp_path, monkeypatch):
    ro = tmp_path / "ro"
    ro.mkdir()
    _deny(monkeypatch)
    out = one_error("evaluate", sim / "ground_truth.tum", sim / "ground_truth.tum", "--json", ro / "m.json")
    assert f"{ro / 'm.json'}: permission denied" in out  # the file asked for, not the temporary sibling
    out = one_error("simulate", "standstill", ro / "ds", "--duration", "3")
    assert f"{ro / 'ds'}: permission denied" in out
    out = one_error("convert", "nmea", _nmea_log(tmp_path / "d.nmea"), ro / "n")
    assert "permission denied" in out
    out = one_error("run", sim, "--estimator", "ekf", "--out", ro / "run")
    assert "permission denied" in out


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores folder permissions")
def test_read_only_folder_really(sim, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        assert "permission denied" in one_error("evaluate", sim / "ground_truth.tum", sim / "ground_truth.tum",
                                                "--json", ro / "m.json")
    finally:
        ro.chmod(0o755)


def test_not_utf8_yaml_is_one_line(copy, tmp_path):
    with open(copy / "dataset.yaml", "ab") as fh:
        fh.write("description2: caf\xe9\n".encode("latin-1"))
    out = one_error("validate", copy)
    assert f"{copy / 'dataset.yaml'}:" in out and "not UTF-8" in out
    cfg = tmp_path / "bin.yaml"
    cfg.write_bytes(bytes(range(256)))
    out = one_error("validate", copy, "--config", cfg)
    assert f"{cfg}: not UTF-8" in out


def test_folder_where_a_file_is_expected(sim, tmp_path):
    assert f"{tmp_path}: is a folder, expected a config file" in one_error("validate", sim, "--config", tmp_path)
    assert f"{tmp_path}: is a folder, expected an NMEA log" in one_error("convert", "nmea", tmp_path, tmp_path / "o")


def test_info_on_a_header_only_imu_file(copy):
    (copy / "imu0.csv").write_text("t,ax,ay,az,gx,gy,gz\n")
    out = one_error("info", copy)
    assert f"{copy / 'imu0.csv'}:2: no samples" in out


def test_guard_turns_any_exception_into_one_line_and_debug_shows_it(sim, monkeypatch):
    import fusion.tools.summary as summary

    def broken(*a, **k):
        raise RuntimeError("an internal bug")

    monkeypatch.setattr(summary, "summarise", broken)
    out = one_error("info", sim)
    assert "RuntimeError: an internal bug" in out and "--debug" in out
    r = CliRunner().invoke(app, ["--debug", "info", str(sim)])
    assert r.exit_code == 1 and "Traceback" in r.output and "an internal bug" in r.output


def test_version():
    from fusion import __version__

    code, out = cli("--version")
    assert code == 0 and out.strip() == f"fusion {__version__}"


# ---------------------------------------------------------------------------------- 4. refused
@pytest.mark.parametrize("stream,header", [("imu0.csv", "t,ax,ay,az,gx,gy,gz,temp_c"),
                                           ("gnss0.csv", "t,lat_deg,lon_deg,alt_m")])
def test_header_only_stream_fails_validate(copy, stream, header):
    (copy / stream).write_text(header + "\n")
    assert f"{copy / stream}:2: no samples" in one_error("validate", copy)


@pytest.mark.parametrize("old,new,expect", [
    ("master_clock: gnss0", "master_clock: gps", ":6: field 'master_clock': master_clock 'gps' names no sensor"),
    ("labels: []", "labels:\n- {kind: fault, t0_s: 10.0, t1_s: 5.0}", "field 'labels.0': t1_s (5) is before t0_s (10)"),
    ("name: ", "name: a\nname: ", ":3: not valid YAML: duplicate key 'name' (first on line 2)"),
    ("  file: gnss0.csv", "  file: ../../other/gnss0.csv",
     "field 'sensors.1.file': '../../other/gnss0.csv' points outside the dataset folder"),
    ("  file: gnss0.csv", "  file: /etc/gnss0.csv", "field 'sensors.1.file': '/etc/gnss0.csv' must be a path relative"),
    ("  clock_offset_s: 0.0", "  clock_offset_s: 1e9",
     ":15: field 'sensors.imu0.clock_offset_s': clock_offset_s 1e+09 s puts imu0 at 1000000000 .. 1000000020 s"),
])
def test_metadata_refused(copy, old, new, expect):
    _edit(copy / "dataset.yaml", old, new)
    out = one_error("validate", copy)
    assert f"{copy / 'dataset.yaml'}" in out and expect in out, out


def test_no_sensors_refused(copy):
    text = (copy / "dataset.yaml").read_text()
    text = text[:text.index("sensors:")] + "sensors: []\n" + text[text.index("ground_truth:"):]
    (copy / "dataset.yaml").write_text(text.replace("master_clock: gnss0", "master_clock: gnss"))
    assert "field 'sensors': sensors is empty" in one_error("validate", copy)


def test_duplicate_key_in_a_config(sim, tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("validation:\n  max_issues: 3\n  max_issues: 4\n")
    assert f"{cfg}:3: not valid YAML (duplicate key 'max_issues' (first on line 2))" in one_error(
        "validate", sim, "--config", cfg)


def _rescale_times(path: Path, scale: float, offset: float = 0.0) -> None:
    lines = path.read_text().splitlines()
    out = [lines[0]]
    for line in lines[1:]:
        t, rest = line.split(",", 1)
        out.append(f"{float(t) * scale + offset:.0f},{rest}")
    path.write_text("\n".join(out) + "\n")


def test_milliseconds_and_nanoseconds_are_named(copy):
    _rescale_times(copy / "imu0.csv", 1e3)
    out = one_error("validate", copy)
    assert f"{copy / 'imu0.csv'}:3: field 't': median sample interval 10 s" in out and "milliseconds" in out


def test_epoch_nanoseconds_are_named(copy):
    _rescale_times(copy / "gnss0.csv", 1e9, 1.6e18)
    out = one_error("validate", copy)
    assert f"{copy / 'gnss0.csv'}:2: field 't': time 1.6e+18 is not seconds" in out and "nanoseconds" in out


@pytest.mark.parametrize("value,expect", [("-10:-5", "T0 must be >= 0"), ("5", "expected T0:T1"),
                                          ("a:b", "expected T0:T1"), ("1:2:3", "expected T0:T1"),
                                          ("nan:5", "finite"), ("8:3", "T1 must be after T0")])
def test_gnss_outage_refused(value, expect):
    from fusion.cli import _parse_outages

    with pytest.raises(ConfigError, match=expect):
        _parse_outages([value])
    assert _parse_outages(["0:5", "10.5:20"]) == ((0.0, 5.0), (10.5, 20.0))


def test_gnss_outage_refused_on_the_cli(sim, tmp_path):
    out = one_error("run", sim, "--estimator", "ekf", "--out", tmp_path / "o", "--gnss-outage=-10:-5")
    assert "--gnss-outage '-10:-5': T0 must be >= 0" in out and not (tmp_path / "o").exists()


def test_evaluate_rpe_delta_zero(sim):
    assert "--rpe-delta 0: must be a positive length" in one_error(
        "evaluate", sim / "ground_truth.tum", sim / "ground_truth.tum", "--rpe-delta", "0")
    assert "--max-gap -1: must be a positive" in one_error(
        "evaluate", sim / "ground_truth.tum", sim / "ground_truth.tum", "--max-gap", "-1")


def test_corrupt_and_wrong_size_images_are_skipped_and_counted(tmp_path):
    import cv2

    from fusion.sim.config import load_scenario
    from fusion.sim.simulate import simulate
    from fusion.tools.dataset import read_dataset, write_dataset
    from fusion.tools.vo_run import run_vo, skipped_frame_notes
    from vo.config import VoConfig

    ds = write_dataset(simulate(load_scenario("urban-loop", {"duration_s": 3.0, "camera": {"enabled": True}}), 1)[0],
                       tmp_path / "cam")
    png = sorted((ds / "cam0").glob("*.png"))
    png[5].write_bytes(png[5].read_bytes()[:200])  # truncated
    png[6].write_bytes(b"\x00garbage" * 50)  # not an image
    cv2.imwrite(str(png[7]), np.zeros((40, 60), np.uint8) + 100)  # wrong size
    res, _ = run_vo(read_dataset(ds), VoConfig())
    status = [q.status for q in res.quality]
    assert status[5] == status[6] == "unreadable" and status[7] == "wrong_size"
    notes = skipped_frame_notes(res.quality, [f"cam0/{p.name}" for p in png])
    assert notes == [f"VO skipped 2 of {len(png)} frames as unreadable (image file missing or not decodable): "
                     f"cam0/{png[5].name}, cam0/{png[6].name}",
                     f"VO skipped 1 of {len(png)} frames as wrong_size (image size differs from the calibration): "
                     f"cam0/{png[7].name}"]
    code, out = cli("vo", ds, "--out", tmp_path / "vo")
    assert code == 0 and "note: VO skipped 2 of" in out and "unreadable 2" in out and "wrong_size 1" in out


# ---------------------------------------------------------------------------------- 5. messages
def test_utf8_bom_is_stripped(copy):
    for name in ("imu0.csv", "dataset.yaml"):
        data = (copy / name).read_bytes()
        (copy / name).write_bytes(b"\xef\xbb\xbf" + data)
    code, out = cli("validate", copy)
    assert code == 0, out


def test_non_numeric_cell_is_one_plain_message(copy):
    lines = (copy / "imu0.csv").read_text().splitlines()
    cells = lines[4].split(",")
    cells[1] = "abc"
    lines[4] = ",".join(cells)
    (copy / "imu0.csv").write_text("\n".join(lines) + "\n")
    out = one_error("validate", copy)
    assert out.strip() == f"error: {copy / 'imu0.csv'}:5: field 'ax': not a number: 'abc'"


def test_duplicate_timestamp_prints_a_plain_number(copy):
    lines = (copy / "imu0.csv").read_text().splitlines()
    lines[5] = lines[4].split(",")[0] + "," + lines[5].split(",", 1)[1]
    (copy / "imu0.csv").write_text("\n".join(lines) + "\n")
    out = one_error("validate", copy)
    assert out.strip() == f"error: {copy / 'imu0.csv'}:6: field 't': duplicate timestamp 0.03 (same as line 5)"
    assert "np." not in out


# ---------------------------------------------------------------------------------- 7. fuzz (fast subset)
def test_fuzz_fast_subset(sim, tmp_path):
    """The bench's fuzz harness on the simulated drive: every named case and a few random corruptions through
    validate, info and a short EKF run, in-process: no traceback, no half-written output, no input changed."""
    import fuzz

    counts = fuzz.run_all([("sim", sim)], tmp_path, n_random=6, seed=1, subprocess_mode=False, run_every=4)
    assert counts["cases"] >= 30
    assert counts["tracebacks"] == 0 and counts["half_written"] == 0 and counts["inputs_changed"] == 0, counts
    assert counts["refused"] >= 20  # the named bad inputs are refused, not accepted
