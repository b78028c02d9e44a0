"""Calibration against simulated truth, real reference data and the CLI."""

from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np
import pytest
import yaml

from calibration.allan import overlapping_adev, fit_noise
from calibration.camera_model import read_camera_yaml
from calibration.imu_bias import aging_rate, log_stats, static_bias, temperature_tables
from calibration.imu_model import load_imu_calibration
from fusion.config import load_config
from fusion.sim.captures import capture_imu, static_imu_logs
from fusion.sim.config import load_scenario
from fusion.sim.sensors import error_models

from conftest import SHARED as DATA  # noqa: E402  (../shared/data, or $FUSION_SHARED_DATA)
CHESS = DATA / "opencv_chessboard"
ADIS = DATA / "imu_static_adis16405" / "adis_16405_imu1.rda"


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "fusion.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=300)


@pytest.fixture(scope="module")
def captures():
    scen = load_scenario("urban-loop")
    logs = {log.name: log for log in static_imu_logs(scen, np.random.default_rng(0))}
    stats = {k: log_stats(k, v.t, v.accel, v.gyro, v.temperature_c) for k, v in logs.items()}
    return scen, logs, stats


def _session(stats, suffix=""):
    return [stats[f"heading_{h:03d}{suffix}"] for h in (0, 90, 180, 270)]


def test_static_bias_recovers_the_logs_true_bias(captures):
    """4 headings on a floor tilted (0.4, -0.25) deg: the estimate equals the logs' mean true bias
    (deterministic + random walk) within 4 standard errors per axis; the floor tilt is recovered."""
    scen, logs, stats = captures
    est = static_bias(_session(stats))
    names = [f"heading_{h:03d}" for h in (0, 90, 180, 270)]
    true_a = np.mean([logs[n].accel_bias.mean(0) for n in names], axis=0)
    true_g = np.mean([logs[n].gyro_bias.mean(0) for n in names], axis=0)
    assert np.all(np.abs(est.accel - true_a) < 4 * est.accel_se + 2e-5), (est.accel - true_a, est.accel_se)
    assert np.all(np.abs(est.gyro - true_g) < 4 * est.gyro_se), (est.gyro - true_g, est.gyro_se)
    tilt = np.hypot(*scen.static_imu.floor_tilt_deg)
    np.testing.assert_allclose(est.tilt_deg, tilt, atol=0.03)


def test_static_bias_without_the_gravity_handling_would_be_wrong(captures):
    """The document's plain mean of z is off by -g: the handling is what makes z right; the tilt cancels in x."""
    _, logs, stats = captures
    s = _session(stats)
    plain_z = np.mean([x.accel_mean[2] for x in s])
    est = static_bias(s)
    assert est.accel[2] - plain_z == pytest.approx(9.80665, abs=1e-3)
    single = s[0].accel_mean[0]  # one heading alone carries g sin(tilt) ~ 0.04 m/s^2 of floor tilt
    assert abs(single - est.accel[0]) > 0.03


def test_temperature_table_and_aging_rate_recover_the_truth(captures):
    scen, logs, stats = captures
    acc_true, gyr_true = error_models(capture_imu(scen))
    cap = scen.static_imu
    tab_a, tab_g = temperature_tables([v for k, v in stats.items() if k.startswith("temp_")],
                                      cap.calibration_temperature_c)
    for T, off in zip(tab_a.temperature_c, tab_a.offset):
        expect = np.array(cap.accel_per_c) * (T - cap.calibration_temperature_c)
        # tolerance: the random walk of the accelerometer bias over one 60 s log (~1.3e-3 m/s^2 rms)
        np.testing.assert_allclose(off, expect, atol=4e-3)
    slope = np.polyfit(tab_a.temperature_c, np.array(tab_a.offset)[:, 2], 1)[0]
    assert slope == pytest.approx(cap.accel_per_c[2], rel=0.15)
    assert tab_g(np.array([200.0]))[0] == pytest.approx(tab_g.offset[-1])  # held, not extrapolated
    sessions = [static_bias(_session(stats, "" if d == cap.session_days[0] else f"_day{d:g}")) for d in cap.session_days]
    fit = aging_rate([s.t_mean_s for s in sessions], [s.accel for s in sessions], [s.accel_se for s in sessions])
    truth = np.array(cap.accel_aging_rate)
    print(f"\naccel aging {fit.rate} +- {fit.rate_se} (true {truth})")
    assert np.all(np.abs(fit.rate - truth) < np.maximum(4 * fit.rate_se, 0.25 * np.abs(truth)))


def test_allan_recovers_noise_density_and_random_walk_within_10_percent():
    """White noise + bias random walk with known densities, 1e6 samples at 100 Hz, 3 seeds x 3 axes."""
    rate, n = 100.0, 1_000_000
    N = np.array([1e-3, 2e-3, 1.7e-4])
    K = np.array([1.5e-3, 3e-3, 2e-4])
    worst_n = worst_k = 0.0
    for seed in range(3):
        rng = np.random.default_rng(seed)
        x = rng.standard_normal((n, 3)) * N * np.sqrt(rate) + np.cumsum(rng.standard_normal((n, 3)) * K / np.sqrt(rate), 0)
        tau, adev = overlapping_adev(x, rate)
        for k in range(3):
            f = fit_noise(tau, adev[:, k])
            assert not f.random_walk_is_bound
            worst_n = max(worst_n, abs(f.white / N[k] - 1))
            worst_k = max(worst_k, abs(f.random_walk / K[k] - 1))
    print(f"\nworst relative error: white {worst_n:.3f}, random walk {worst_k:.3f}")
    assert worst_n < 0.10 and worst_k < 0.10


def test_overlapping_adev_matches_the_textbook_loop():
    """Against a direct implementation of IEEE 952 eq. C.5 on a short series."""
    rng = np.random.default_rng(4)
    x = rng.standard_normal(500) + 0.01 * np.arange(500)
    tau, adev = overlapping_adev(x, 10.0, m=np.array([1, 3, 7, 20]))
    theta = np.concatenate([[0.0], np.cumsum(x)]) / 10.0
    for mi, a in zip((1, 3, 7, 20), adev):
        t = mi / 10.0
        s = sum((theta[k + 2 * mi] - 2 * theta[k + mi] + theta[k]) ** 2 for k in range(len(theta) - 2 * mi))
        assert a == pytest.approx(np.sqrt(s / (2 * t * t * (len(theta) - 2 * mi))), rel=1e-10)


@pytest.mark.skipif(not ADIS.is_file(), reason="../shared/data/imu_static_adis16405 not present")
def test_real_adis16405_noise_matches_the_plain_numpy_reference():
    """Gyro sigma(1 s) ~ 0.041 deg/s and bias instability 0.008-0.013 deg/s (plain numpy OADEV, per issue)."""
    from fusion.tools.readers.imu_rda import convert

    imu = convert(ADIS).recording.streams["imu0"]
    tau, adev = overlapping_adev(imu.gyro_radps, 100.0)
    for k in range(3):
        f = fit_noise(tau, adev[:, k])
        assert np.degrees(f.white) == pytest.approx(0.041, rel=0.1)
        assert 0.0075 < np.degrees(f.bias_instability) < 0.0135


# ---------------------------------------------------------------------------------------------- camera
@pytest.mark.skipif(not CHESS.is_dir(), reason="../shared/data/opencv_chessboard not present")
def test_real_chessboard_calibration(tmp_path):
    """OpenCV's sample: with OpenCV's own 11 px refinement window the result equals cv2.calibrateCamera's
    (fx 536.07, RMS 0.409); with the default adaptive window fx is within 0.5 % of the reference file's
    535.92 and the RMS is less than half of OpenCV's."""
    out = tmp_path / "cam.yml"
    r = _cli("calibrate", "camera", str(CHESS / "left*.jpg"), "--pattern", "9x6", "--square", "0.025", "--out", out,
             "--subpix-window", "11")
    assert r.returncode == 0, r.stderr
    cam = read_camera_yaml(out)
    assert cam.fx == pytest.approx(536.07, abs=0.01) and cam.fy == pytest.approx(536.02, abs=0.01)
    assert cam.cx == pytest.approx(342.37, abs=0.01) and cam.cy == pytest.approx(235.54, abs=0.01)
    assert cam.rms_px == pytest.approx(0.409, abs=0.001)
    r = _cli("calibrate", "camera", str(CHESS / "left*.jpg"), "--pattern", "9x6", "--square", "0.025", "--out", out)
    assert r.returncode == 0, r.stderr
    cam = read_camera_yaml(out)
    for v in (cam.fx, cam.fy):
        assert v == pytest.approx(535.92, rel=0.005)
    assert cam.rms_px < 0.5 * 0.409
    fs = cv2.FileStorage(str(out), cv2.FILE_STORAGE_READ)
    assert fs.getNode("per_view_reprojection_errors").mat().shape == (13, 1)
    assert fs.getNode("colmap_camera").string().startswith("OPENCV 640 480 ")
    fs.release()
    html = out.with_suffix(".report.html").read_text()
    assert html.count("<img") == 1 and "corner coverage" in html


def test_simulated_captures_round_trip_through_the_cli(tmp_path):
    """simulate-calibration -> calibrate camera / imu-bias (with L(T) and history) -> truth."""
    cap = tmp_path / "cap"
    r = _cli("simulate-calibration", cap, "--seed", "2")
    assert r.returncode == 0, r.stderr
    out = tmp_path / "cam.yml"
    r = _cli("calibrate", "camera", str(cap / "camera" / "*.png"), "--pattern", "9x6", "--square", "0.025", "--out", out)
    assert r.returncode == 0, r.stderr
    cam, true = read_camera_yaml(out), read_camera_yaml(cap / "camera_truth.yaml")
    for a, b in ((cam.fx, true.fx), (cam.fy, true.fy), (cam.cx, true.cx), (cam.cy, true.cy)):
        assert abs(a - b) / b < 0.005
    imu = cap / "imu"
    day0 = [imu / f"heading_{h:03d}.csv" for h in (0, 90, 180, 270)]
    temps = sum((["--temperature-log", str(p)] for p in sorted(imu.glob("temp_*.csv"))), [])
    r = _cli("calibrate", "imu-bias", *day0, "--out", tmp_path / "d0.yaml", *temps)
    assert r.returncode == 0, r.stderr
    r = _cli("calibrate", "imu-bias", *[imu / f"heading_{h:03d}_day90.csv" for h in (0, 90, 180, 270)],
             "--out", tmp_path / "d90.yaml", "--history", tmp_path / "d0.yaml")
    assert r.returncode == 0, r.stderr
    cal0, cal90 = load_imu_calibration(tmp_path / "d0.yaml"), load_imu_calibration(tmp_path / "d90.yaml")
    truth = yaml.safe_load((cap / "imu_truth.yaml").read_text())
    logs = truth["logs"]
    true0 = np.mean([logs[f"heading_{h:03d}"]["mean_accel_bias"] for h in (0, 90, 180, 270)], axis=0)
    np.testing.assert_allclose(cal0.accelerometer.static_bias, true0, atol=1e-3)
    assert cal0.accelerometer.temperature_table is not None and cal0.calibration_temperature_c == pytest.approx(20.0)
    rate = np.array(cal90.accelerometer.aging_rate)
    np.testing.assert_allclose(rate, truth["accelerometer"]["aging_rate"], rtol=0.3)
    assert (tmp_path / "d0.report.html").read_text().count("<img") == 2


def test_imu_noise_cli_writes_a_kalibr_file_the_config_loads(tmp_path):
    rng = np.random.default_rng(1)
    n, rate = 200_000, 100.0
    t = np.arange(n) / rate
    g = rng.standard_normal((n, 3)) * 1e-3 * np.sqrt(rate)
    a = rng.standard_normal((n, 3)) * 2e-2 * np.sqrt(rate) + np.array([0, 0, -1.0])  # in g
    body = np.column_stack([t, np.degrees(g), a])
    csv = tmp_path / "static.csv"
    np.savetxt(csv, body, delimiter=",", header="t,gx,gy,gz,ax,ay,az", comments="", fmt="%.9g")
    out = tmp_path / "imu.yaml"
    r = _cli("calibrate", "imu-noise", csv, "--out", out, "--gyro-unit", "deg/s", "--accel-unit", "g")
    assert r.returncode == 0, r.stderr
    noise = yaml.safe_load(out.read_text())
    assert noise["gyroscope_noise_density"] == pytest.approx(1e-3, rel=0.1)
    assert noise["accelerometer_noise_density"] == pytest.approx(2e-2 * 9.80665, rel=0.1)
    assert noise["update_rate"] == pytest.approx(100.0)
    assert "upper bound" in r.stdout  # no random walk in this log: flagged, not invented
    (tmp_path / "cfg.yaml").write_text("sensors:\n  imu:\n    noise_file: imu.yaml\n")
    cfg = load_config(tmp_path / "cfg.yaml")
    assert cfg.sensors.imu.gyroscope_noise_density == pytest.approx(noise["gyroscope_noise_density"])


@pytest.mark.parametrize("content, needle", [
    ("t,gx,gy,gz,ax,ay\n0,0,0,0,0,0\n", "az"),
    ("t,gx,gy,gz,ax,ay,az\n0,0,0,0,0,0,nan\n1,0,0,0,0,0,0\n", "bad.csv:2: field 'az'"),
    ("t,gx,gy,gz,ax,ay,az\n1,0,0,0,0,0,0\n1,0,0,0,0,0,0\n", "duplicate"),
])
def test_bad_imu_logs_fail_with_file_line_field(tmp_path, content, needle):
    p = tmp_path / "bad.csv"
    p.write_text(content)
    r = _cli("calibrate", "imu-bias", p, "--out", tmp_path / "o.yaml")
    assert r.returncode == 1
    assert "Traceback" not in r.stderr and "bad.csv" in r.stderr and needle in r.stderr
    assert not (tmp_path / "o.yaml").exists()


def test_camera_cli_errors(tmp_path):
    r = _cli("calibrate", "camera", str(tmp_path / "*.png"), "--pattern", "9x6", "--square", "0.025", "--out", tmp_path / "c.yml")
    assert r.returncode == 1 and "no image matches" in r.stderr and "Traceback" not in r.stderr
    cv2.imwrite(str(tmp_path / "blank.png"), np.full((480, 640), 128, np.uint8))
    r = _cli("calibrate", "camera", str(tmp_path / "*.png"), "--pattern", "9x6", "--square", "0.025", "--out", tmp_path / "c.yml")
    assert r.returncode == 1 and "usable chessboard views" in r.stderr and "no 9x6 chessboard found" in r.stderr
    r = _cli("calibrate", "camera", str(tmp_path / "*.png"), "--pattern", "9by6", "--square", "0.025", "--out", tmp_path / "c.yml")
    assert r.returncode == 1 and "COLSxROWS" in r.stderr
