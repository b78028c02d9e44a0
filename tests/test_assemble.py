"""``fusion assemble``: a simulated drive taken apart into the files a user has (an NMEA log, an IMU text file
in g and deg/s with nanosecond times and FLU axes, a folder of frames with a times file in ms, a wheel-speed
CSV in km/h, an ENU TUM ground truth) and put back together: every stream equals the simulator's within the
precision of the files, the EKF on the assembled dataset gives the same trajectory, and bad input is a
one-line error naming the file, line and column, with nothing written."""

from __future__ import annotations

import cv2
import numpy as np
import pynmea2
import pytest
from typer.testing import CliRunner

from calibration.camera_model import CameraModel, format_camera_yaml
from fusion.cli import app
from fusion.core.frames import FRD_R_FLU, NED_R_ENU, quat_wxyz_to_rot, rot_to_quat_wxyz
from fusion.tools.dataset import read_dataset, write_dataset

G = 9.80665
FLU = "0 0 0 0 0 3.141592653589793"  # body_T_imu of an IMU with FLU axes (roll 180 deg)


def _nmea(g) -> str:
    """GGA + RMC + GST sentences of each fix (1970-01-01, so UTC seconds = the simulator's times)."""

    def dm(v, width):
        d = int(abs(v))
        return f"{d:0{width}d}{(abs(v) - d) * 60:010.7f}"

    out = []
    for i in range(len(g)):
        t = g.stamp_s[i]
        hh, mm, ss = int(t // 3600), int(t % 3600 // 60), t % 60
        hms = f"{hh:02d}{mm:02d}{ss:05.2f}"
        lat, lon = dm(g.lat_deg[i], 2), dm(g.lon_deg[i], 3)
        out.append(str(pynmea2.GGA("GP", "GGA", (hms, lat, "N", lon, "E", str(int(g.fix_quality[i])),
                                                 f"{int(g.num_sats[i]):02d}", f"{g.hdop[i]:.1f}",
                                                 f"{g.alt_m[i]:.4f}", "M", "0.0", "M", "", ""))))
        course = "" if not np.isfinite(g.course_rad[i]) else f"{np.degrees(g.course_rad[i]) % 360:.3f}"
        out.append(str(pynmea2.RMC("GP", "RMC", (hms, "A", lat, "N", lon, "E", f"{g.speed_mps[i] / 0.514444:.6f}",
                                                 course, "010170", "", ""))))
        s = g.sigma_ned_m[i]
        out.append(str(pynmea2.GST("GP", "GST", (hms, "1.0", "1.0", "1.0", "0.0", f"{s[0]:.3f}", f"{s[1]:.3f}",
                                                 f"{s[2]:.3f}"))))
    return "\n".join(out) + "\n"


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    """The simulated dataset and its pieces as separate files."""
    from fusion.sim.config import load_scenario
    from fusion.sim.simulate import simulate

    root = tmp_path_factory.mktemp("assemble")
    sim = read_dataset(write_dataset(simulate(load_scenario("urban-loop", {"duration_s": 20.0}), seed=4)[0],
                                     root / "sim"))
    imu, gnss, wheel = (sim.recording.streams[k] for k in ("imu0", "gnss0", "wheel0"))
    src = root / "src"
    src.mkdir()
    (src / "drive.nmea").write_text(_nmea(gnss))
    a_flu, g_flu = imu.accel_mps2 @ FRD_R_FLU.T / G, np.degrees(imu.gyro_radps @ FRD_R_FLU.T)
    lines = [f"{round(t * 1e9)} 21.5 {g[0]:.9e} {g[1]:.9e} {g[2]:.9e} {a[0]:.9e} {a[1]:.9e} {a[2]:.9e}"
             for t, a, g in zip(imu.stamp_s, a_flu, g_flu)]
    (src / "imu.txt").write_text("\n".join(lines) + "\n")
    (src / "speed.csv").write_text("time,speed_kmh\n" + "".join(f"{t:.6f},{v * 3.6:.9f}\n" for t, v in
                                                                zip(wheel.stamp_s, wheel.speed_mps)))
    frames = src / "frames"
    frames.mkdir()
    rng = np.random.default_rng(0)
    for k in range(5):
        cv2.imwrite(str(frames / f"frame_{k:03d}.png"), rng.integers(0, 255, (48, 64), dtype=np.uint8))
    (src / "frames.txt").write_text("".join(f"{1000 + 100 * k} 0.004\n" for k in range(7)))  # ms, exposure
    K = np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])
    (src / "cam.yml").write_text(format_camera_yaml(CameraModel(K, np.zeros(5), 64, 48)))
    gt = sim.recording.ground_truth
    p_enu = gt.ned_p_body @ NED_R_ENU  # NED_R_ENU is symmetric: its own inverse
    q_enu = rot_to_quat_wxyz(NED_R_ENU @ quat_wxyz_to_rot(gt.ned_q_body) @ FRD_R_FLU)
    (src / "gt.tum").write_text("".join(f"{t:.9f} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f} "
                                        f"{q[0]:.9f}\n" for t, p, q in zip(gt.stamp_s, p_enu, q_enu)))
    return sim, src


def _assemble(src, out, *extra):
    args = ["assemble", str(out), "--gnss", str(src / "drive.nmea"), "--gnss-lever-arm", "0 0 -1.5",
            "--imu", str(src / "imu.txt"), "--imu-columns", "t,-,gx,gy,gz,ax,ay,az", "--imu-units", "g,deg/s",
            "--imu-time-unit", "ns", "--imu-extrinsic", FLU,
            "--camera", str(src / "frames"), "--camera-calib", str(src / "cam.yml"),
            "--camera-times", str(src / "frames.txt"), "--camera-time-unit", "ms",
            "--wheel", str(src / "speed.csv"), "--wheel-speed-unit", "km/h",
            "--ground-truth", str(src / "gt.tum"), "--ground-truth-frame", "enu", "--datum", "48.1372 11.5756 520.0", *extra]
    return CliRunner().invoke(app, args)


def test_assembled_streams_equal_the_simulated_ones(parts, tmp_path):
    sim, src = parts
    r = _assemble(src, tmp_path / "ds")
    assert r.exit_code == 0, r.output
    assert "(valid)" in r.output and "fusion run" in r.output  # the next steps
    ds = read_dataset(tmp_path / "ds")
    rec, ref = ds.recording, sim.recording
    assert ds.meta.datum == sim.meta.datum and ds.meta.master_clock == "gnss" and ds.sensor("gnss0").lever_arm_m == (0.0, 0.0, -1.5)
    # IMU: 9 significant digits in the file, FLU turned back into FRD, g and deg/s into SI
    imu, imu0 = rec.streams["imu0"], ref.streams["imu0"]
    assert np.allclose(imu.stamp_s, imu0.stamp_s, atol=1e-9)
    assert np.allclose(imu.accel_mps2, imu0.accel_mps2, rtol=1e-8, atol=1e-12)
    assert np.allclose(imu.gyro_radps, imu0.gyro_radps, rtol=1e-8, atol=1e-12)
    # GNSS through NMEA: 1e-7 arc minutes (0.2 mm), 0.1 mm of height, the GST sigmas
    g, g0 = rec.streams["gnss0"], ref.streams["gnss0"]
    assert np.allclose(g.stamp_s, g0.stamp_s, atol=1e-6)
    assert np.allclose(g.lat_deg, g0.lat_deg, atol=2e-9) and np.allclose(g.lon_deg, g0.lon_deg, atol=2e-9)
    assert np.allclose(g.alt_m, g0.alt_m, atol=6e-5)
    assert np.allclose(g.sigma_ned_m, g0.sigma_ned_m, atol=6e-4)
    assert np.array_equal(g.fix_quality, g0.fix_quality)
    w, w0 = rec.streams["wheel0"], ref.streams["wheel0"]
    assert np.allclose(w.speed_mps, w0.speed_mps, atol=1e-8)
    # the camera: 5 frames copied, the first 5 of 7 times in ms, the default forward-looking mount
    cam = rec.streams["cam0"]
    assert np.allclose(cam.stamp_s, [1.0, 1.1, 1.2, 1.3, 1.4]) and all((ds.root / p).is_file() for p in cam.image_path)
    assert "first 5 of the 7 times" in r.output
    R = quat_wxyz_to_rot(np.array(ds.sensor("cam0").body_T_sensor.quat_wxyz))
    assert np.allclose(R @ [0, 0, 1], [1, 0, 0])  # optical z = body x
    # the ENU/FLU ground truth back in NED/FRD
    gt, gt0 = rec.ground_truth, ref.ground_truth
    assert np.allclose(gt.ned_p_body, gt0.ned_p_body, atol=1e-6)
    assert np.allclose(np.abs(np.sum(gt.ned_q_body * gt0.ned_q_body, axis=1)), 1.0, atol=1e-8)


def test_the_ekf_runs_the_same_on_the_assembled_dataset(parts, tmp_path):
    from fusion.estimation.inputs import Ablation
    from fusion.tools.pipeline import run_dataset

    sim, src = parts
    assert _assemble(src, tmp_path / "ds").exit_code == 0
    no_vo = Ablation(no_vo=True)
    a = run_dataset(tmp_path / "ds", "ekf", ablation=no_vo)
    b = run_dataset(sim.root, "ekf", ablation=no_vo)
    ta, tb = a.named_trajectories()["ekf"], b.named_trajectories()["ekf"]
    assert len(ta.t) == len(tb.t) and np.max(np.abs(ta.p_ned - tb.p_ned)) < 0.01
    assert a.metrics["ekf"]["ate"]["horizontal"]["rmse"] == pytest.approx(b.metrics["ekf"]["ate"]["horizontal"]["rmse"],
                                                                          abs=0.005)


def test_bad_input_names_file_line_and_column_and_writes_nothing(parts, tmp_path):
    sim, src = parts
    bad = tmp_path / "imu.txt"
    rows = (src / "imu.txt").read_text().splitlines()
    rows[9] = rows[9].replace(" 21.5 ", " 21.5x ")
    bad.write_text("\n".join(rows) + "\n")
    out = tmp_path / "ds"
    r = CliRunner().invoke(app, ["assemble", str(out), "--gnss", str(src / "drive.nmea"), "--imu", str(bad),
                                 "--imu-columns", "t,-,gx,gy,gz,ax,ay,az", "--imu-time-unit", "ns"])
    assert r.exit_code == 1 and f"{bad}:10: field 'column 2': not a number: '21.5x'" in r.output
    assert not out.exists()
    r = CliRunner().invoke(app, ["assemble", str(out), "--imu", str(src / "imu.txt"), "--imu-columns", "t,ax,ay"])
    assert r.exit_code == 1 and "names no az, gx, gy, gz column" in r.output
    r = CliRunner().invoke(app, ["assemble", str(out), "--imu", str(src / "imu.txt")])  # 8 fields, 7 default names
    assert r.exit_code == 1 and "8 fields a line" in r.output
    # valid files that do not make a valid dataset: the IMU seconds given as ns land far off the GNSS clock
    r = CliRunner().invoke(app, ["assemble", str(out), "--gnss", str(src / "drive.nmea"), "--imu", str(src / "imu.txt"),
                                 "--imu-columns", "t,-,gx,gy,gz,ax,ay,az", "--imu-time-unit", "s"])
    assert r.exit_code == 1 and f"{out}/imu.csv" in r.output and "see --imu-time-unit" in r.output, r.output
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".ds")]
    r = CliRunner().invoke(app, ["assemble", str(out), "--gnss", str(src / "drive.nmea"), "--camera", str(src / "frames"),
                                 "--camera-calib", str(src / "cam.yml")])
    assert r.exit_code == 1 and "frame_000.png: the image name is not a time" in r.output
