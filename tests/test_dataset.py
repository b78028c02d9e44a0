"""Dataset format: round trip, atomic writing, and the documented error for each kind of bad input."""

import shutil
import subprocess
import sys

import numpy as np
import pytest

from fusion.errors import DataError
from fusion.tools.dataset import read_dataset, write_dataset
from fusion.tools.tum import read_tum


def test_round_trip_is_exact_to_file_precision(kitti00_dataset, tmp_path):
    ds = read_dataset(kitti00_dataset)
    out = write_dataset(ds, tmp_path / "copy")
    again = read_dataset(out)
    for k, s in ds.recording.streams.items():
        s2 = again.recording.streams[k]
        assert np.allclose(s.stamp_s, s2.stamp_s, atol=1e-9)
    imu, imu2 = ds.recording.streams["imu0"], again.recording.streams["imu0"]
    assert np.allclose(imu.accel_mps2, imu2.accel_mps2, rtol=1e-8, atol=0)
    g, g2 = ds.recording.streams["gnss0"], again.recording.streams["gnss0"]
    assert np.allclose(g.lat_deg, g2.lat_deg, atol=1e-10)
    gt = again.recording.ground_truth
    t, p, q = read_tum(out / "ground_truth.tum")  # the TUM copy matches the CSV ground truth
    assert np.allclose(t, gt.stamp_s, atol=1e-9) and np.allclose(p, gt.ned_p_body, atol=1e-6)
    assert np.allclose(np.abs(np.sum(q * gt.ned_q_body, axis=1)), 1.0, atol=1e-8)


def test_writer_is_atomic(kitti00_dataset, tmp_path):
    ds = read_dataset(kitti00_dataset)
    ds.files["broken/missing.png"] = tmp_path / "does-not-exist.png"  # fails half-way through the write
    with pytest.raises(FileNotFoundError):
        write_dataset(ds, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    assert [p.name for p in tmp_path.iterdir()] == []  # no temporary folder left behind


def _corrupt(src, tmp_path, filename, edit):
    dst = tmp_path / "bad"
    shutil.copytree(src, dst)
    lines = (dst / filename).read_text().splitlines()
    lines = edit(lines)
    (dst / filename).write_text("\n".join(lines) + "\n")
    return dst


def _set_field(line: str, k: int, value: str) -> str:
    parts = line.split(",")
    parts[k] = value
    return ",".join(parts)


CASES = {
    "nan": ("imu.csv", lambda L: L[:100] + [_set_field(L[100], 2, "nan")] + L[101:], "imu.csv:101: field 'ay': non-finite"),
    "reversed": ("imu.csv", lambda L: L[:200] + [L[201], L[200]] + L[202:], "imu.csv:202: field 't': non-monotonic"),
    "duplicate": ("gnss.csv", lambda L: L[:11] + [L[10]] + L[11:], "gnss.csv:12: field 't': duplicate timestamp"),
    "dropped_column": ("imu.csv", lambda L: [",".join(x.split(",")[:6]) for x in L], "imu.csv:1: field 'gz': missing column"),
    "truncated": ("imu.csv", lambda L: L[:-1] + [L[-1][: len(L[-1]) // 2]], "expected 7 fields, found"),
    "latitude": ("gnss.csv", lambda L: L[:5] + [_set_field(L[5], 1, "91.5")] + L[6:], "gnss.csv:6: field 'lat_deg': impossible value 91.5"),
    "accel": ("imu.csv", lambda L: L[:7] + [_set_field(L[7], 1, "500")] + L[8:], "imu.csv:8: field 'ax': impossible value 500"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_names_file_line_field(kitti00_dataset, tmp_path, case):
    filename, edit, expected = CASES[case]
    bad = _corrupt(kitti00_dataset, tmp_path, filename, edit)
    with pytest.raises(DataError) as err:
        read_dataset(bad)
    assert expected in str(err.value).replace(str(bad) + "/", "")


def test_negative_hdop_rejected(kitti00_dataset, tmp_path):
    def add_hdop(L):
        out = [L[0] + ",hdop"] + [x + ",1.2" for x in L[1:]]
        out[4] = out[4][: out[4].rindex(",")] + ",-0.5"
        return out

    bad = _corrupt(kitti00_dataset, tmp_path, "gnss.csv", add_hdop)
    with pytest.raises(DataError, match=r"gnss.csv:5: field 'hdop': impossible value -0.5"):
        read_dataset(bad)


@pytest.mark.parametrize("case", ["nan", "truncated", "dropped_column", "reversed"])
def test_validate_cli_exit_code_and_message(kitti00_dataset, tmp_path, case):
    filename, edit, expected = CASES[case]
    bad = _corrupt(kitti00_dataset, tmp_path, filename, edit)
    r = subprocess.run([sys.executable, "-m", "fusion.cli", "validate", str(bad)], capture_output=True, text=True)
    assert r.returncode == 1
    assert expected in r.stderr.replace(str(bad) + "/", "").replace("\n", " ")
    assert "Traceback" not in r.stderr
