"""Each reader on its real recording: counts, rates, first/last times, spot values against the raw files."""

import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT, shared
from fusion.core.frames import quat_wxyz_to_rot, rot_to_euler_zyx
from fusion.errors import DataError
from fusion.tools.dataset import read_dataset, write_dataset


def test_kitti_gtsam(kitti00_dataset):
    import gtsam

    ds = read_dataset(kitti00_dataset)
    imu, gnss, gt = ds.recording.streams["imu0"], ds.recording.streams["gnss0"], ds.recording.ground_truth
    assert len(imu) == 46968 and len(gnss) == 470 and len(gt) == 4541
    assert imu.rate_hz == pytest.approx(100.0, rel=0.01) and gnss.rate_hz == pytest.approx(1.0, rel=0.01)
    raw = np.loadtxt(gtsam.findExampleDataFile("KittiEquivBiasedImu.txt"), skiprows=1)
    assert imu.stamp_s[0] == pytest.approx(raw[0, 0]) and imu.stamp_s[-1] == pytest.approx(raw[-1, 0])
    # FLU -> FRD: y and z flip sign
    assert np.allclose(imu.accel_mps2[1], raw[1, 2:5] * [1, -1, -1], atol=1e-9)
    assert np.allclose(imu.gyro_radps[1], raw[1, 5:8] * [1, -1, -1], atol=1e-9)
    # the ground-truth fit: GNSS within 0.5 m RMS of the truth (0.67 m without the lever arm, see docs)
    fit = ds.meta.notes["ground_truth_fit_rms_m"]
    assert float(fit.split()[0]) < 0.5
    assert float(ds.meta.notes["ground_truth_time_offset_s"].split()[0]) == pytest.approx(46535.0, abs=0.2)
    # a car: gravity down in FRD, ground-truth roll/pitch within a few degrees
    assert imu.accel_mps2[:, 2].mean() == pytest.approx(-9.8, abs=0.3)
    e = rot_to_euler_zyx(quat_wxyz_to_rot(gt.ned_q_body))
    assert np.all(np.abs(np.degrees(e[:, 1:])) < 8)


def test_comma2k19(tmp_path):
    src = shared("comma2k19_example1")
    from fusion.tools.readers import comma2k19

    ds = read_dataset(write_dataset(comma2k19.convert(src), tmp_path / "c"))
    imu, gnss, wheel = (ds.recording.streams[k] for k in ("imu0", "gnss0", "wheel0"))
    gt = ds.recording.ground_truth
    assert (len(imu), len(gnss), len(wheel), len(gt)) == (6256, 579, 4974, 1200)
    assert imu.rate_hz == pytest.approx(104, abs=3) and gnss.rate_hz == pytest.approx(10, abs=0.5)
    raw = np.load(src / "processed_log/GNSS/live_gnss_ublox/value")
    assert gnss.lat_deg[0] == pytest.approx(raw[0, 0], abs=1e-9) and gnss.speed_mps[7] == pytest.approx(raw[7, 2], abs=1e-6)
    t_raw = np.load(src / "processed_log/IMU/accelerometer/t")
    assert imu.stamp_s[0] == pytest.approx(t_raw[0], abs=1e-9) and imu.stamp_s[-1] == pytest.approx(t_raw[-1], abs=1e-9)
    # frames: ground-truth yaw agrees with the GNSS bearing (deg) and gyro z with the truth's yaw rate
    e = rot_to_euler_zyx(quat_wxyz_to_rot(gt.ned_q_body))
    bearing = np.interp(gt.stamp_s, gnss.stamp_s, np.unwrap(gnss.course_rad))
    assert np.degrees(np.median(np.abs(np.angle(np.exp(1j * (e[:, 0] - bearing)))))) < 3
    yaw_rate = np.gradient(np.unwrap(e[:, 0]), gt.stamp_s)
    assert np.corrcoef(yaw_rate, np.interp(gt.stamp_s, imu.stamp_s, imu.gyro_radps[:, 2]))[0, 1] > 0.7
    # ground truth starts at the first GNSS fix datum: within 5 m of the origin
    assert np.linalg.norm(gt.ned_p_body[0, :2]) < 5


def test_euroc(tmp_path):
    src = shared("euroc_v1_01_micro")
    from fusion.tools.readers import euroc

    ds = read_dataset(write_dataset(euroc.convert(src), tmp_path / "e"))
    imu, cam, gt = ds.recording.streams["imu0"], ds.recording.streams["cam0"], ds.recording.ground_truth
    assert (len(imu), len(cam), len(gt)) == (29120, 95, 2895)
    assert imu.rate_hz == pytest.approx(200, rel=0.01) and cam.rate_hz == pytest.approx(20, rel=0.01)
    assert imu.stamp_s[0] == pytest.approx(1403715273.262142976, abs=1e-6)
    assert np.allclose(imu.gyro_radps[0], [-0.0020943951023931952, 0.017453292519943295, 0.07749261878854824])
    from calibration.camera_model import read_camera_yaml

    cam_model = read_camera_yaml(ds.root / "cam0_calibration.yaml")
    assert (cam_model.fx, cam_model.cy, cam_model.width) == (pytest.approx(458.654), pytest.approx(248.375), 752)
    assert cam_model.dist[0] == pytest.approx(-0.28340811)
    assert (ds.root / cam.image_path[0]).is_file()
    # world turned z-down: first GT position (0.878895, 2.1834, 0.948427) -> (x, -y, -z)
    assert np.allclose(gt.ned_p_body[0], [0.878895, -2.1834, -0.948427])


def test_kitti_odometry(tmp_path):
    src = shared("kitti06_clip")
    from fusion.tools.readers import kitti_odometry

    ds = read_dataset(write_dataset(kitti_odometry.convert(src), tmp_path / "k"))
    cam, gt = ds.recording.streams["cam0"], ds.recording.ground_truth
    assert len(cam) == 51 and len(gt) == 51 and cam.rate_hz == pytest.approx(10, rel=0.05)
    assert cam.stamp_s[1] == pytest.approx(1.044989e-01)
    # last pose: KITTI camera z (forward) 59.8 m -> body/world x (north)
    raw = np.loadtxt(src / "poses.txt")[-1].reshape(3, 4)
    assert np.allclose(gt.ned_p_body[-1], [raw[2, 3], raw[0, 3], raw[1, 3]], atol=1e-6)
    assert np.linalg.norm(gt.ned_p_body[-1]) == pytest.approx(59.85, abs=0.1)


def test_planetary_rover(tmp_path):
    src = shared("planetary_rover")
    from fusion.tools.readers import planetary_rover

    ds = read_dataset(write_dataset(planetary_rover.convert(src), tmp_path / "p"))
    imu, gnss, vo = (ds.recording.streams[k] for k in ("imu0", "gnss0", "vo0"))
    gt = ds.recording.ground_truth
    assert (len(imu), len(gnss), len(vo), len(gt)) == (73453, 7238, 1774, 800)
    assert imu.rate_hz == pytest.approx(200, rel=0.01) and gnss.rate_hz == pytest.approx(20, rel=0.01)
    # the fixes are NaveGo's reference track plus white noise (gnss_structure.m): no lever arm. The truth, used
    # only here, confirms it: the arm that best maps the truth onto the fixes (least squares, body axes) is
    # within 0.15 m of zero, against the file's 0.54 m `larm`
    assert ds.sensor("gnss0").lever_arm_m == pytest.approx((0.0, 0.0, 0.0))
    assert "-0.156" in ds.meta.notes["gnss_lever_arm"]
    from fusion.core.geodesy import Datum as _D
    from fusion.core.geodesy import geodetic_to_ned as _g2n

    dd = _D(ds.meta.datum.lat_deg, ds.meta.datum.lon_deg, ds.meta.datum.alt_m)
    g_ned = _g2n(gnss.lat_deg, gnss.lon_deg, gnss.alt_m, dd)
    inside = (gnss.stamp_s >= gt.stamp_s[0]) & (gnss.stamp_s <= gt.stamp_s[-1])
    ref = np.column_stack([np.interp(gnss.stamp_s[inside], gt.stamp_s, gt.ned_p_body[:, k]) for k in range(3)])
    j = np.minimum(np.searchsorted(gt.stamp_s, gnss.stamp_s[inside]), len(gt) - 1)
    Rs = np.stack([quat_wxyz_to_rot(q) for q in gt.ned_q_body[j]])
    arm = np.linalg.lstsq(Rs.reshape(-1, 3), (g_ned[inside] - ref).reshape(-1), rcond=None)[0]
    assert np.linalg.norm(arm) < 0.15, arm
    # the first VO position coincides with the first ground-truth pose (2 cm)
    from fusion.core.geodesy import Datum, geodetic_to_ned

    d = Datum(ds.meta.datum.lat_deg, ds.meta.datum.lon_deg, ds.meta.datum.alt_m)
    vo_ned = geodetic_to_ned(vo.lat_deg, vo.lon_deg, vo.alt_m, d)
    assert np.linalg.norm(vo_ned[0] - gt.ned_p_body[0]) < 0.05
    # clocks: the converter estimates the IMU's and the VO's offsets from the data alone (yaw-rate
    # correlation against the GNSS course); the truth, used only here, confirms both
    imu_off, vo_off = ds.sensor("imu0").clock_offset_s, ds.sensor("vo0").clock_offset_s
    assert imu_off == pytest.approx(-4.25, abs=0.3) and vo_off == pytest.approx(8.0, abs=0.5)
    yaw = np.unwrap(rot_to_euler_zyx(quat_wxyz_to_rot(gt.ned_q_body))[:, 0])
    truth_rate = np.diff(yaw) / np.diff(gt.stamp_s)
    cs = np.concatenate([[0.0], np.cumsum(imu.gyro_radps[:, 2])])

    def gyro_corr(shift):  # gyro z averaged over each truth interval, the IMU moved by `shift` more
        i = np.searchsorted(imu.stamp_s + shift, gt.stamp_s)
        ok = (i[:-1] > 0) & (i[1:] < len(imu)) & (i[1:] > i[:-1])
        gz = (cs[i[1:]] - cs[i[:-1]])[ok] / (i[1:] - i[:-1])[ok]
        return np.corrcoef(gz, truth_rate[ok])[0, 1]

    assert gyro_corr(0.0) > 0.8 and gyro_corr(0.0) > max(gyro_corr(-1.5), gyro_corr(1.5))

    def vo_increment_error(shift):  # 5 s VO displacements against the truth's, the VO moved by `shift` more
        ref = np.column_stack([np.interp(vo.stamp_s + shift, gt.stamp_s, gt.ned_p_body[:, k]) for k in range(2)])
        return np.median(np.linalg.norm((vo_ned[30:, :2] - vo_ned[:-30, :2]) - (ref[30:] - ref[:-30]), axis=1))

    assert vo_increment_error(0.0) < 0.45 and vo_increment_error(0.0) < min(vo_increment_error(-3), vo_increment_error(3))
    assert vo_increment_error(-vo_off) > 2 * vo_increment_error(0.0)  # without the offset
    # `fusion info --estimate-clock-offset` on the converted dataset, with the converter's own settings (the
    # config file's): what remains to add is ~0
    from fusion.config import load_config

    assert load_config(ROOT / "data" / "configs" / "planetary-rover.yaml").sync == planetary_rover.ROVER_SYNC
    r = subprocess.run([sys.executable, "-m", "fusion.cli", "info", str(tmp_path / "p"), "--estimate-clock-offset",
                        "--config", str(ROOT / "data" / "configs" / "planetary-rover.yaml"), "--json",
                        str(tmp_path / "info.json")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    import json

    est = json.loads((tmp_path / "info.json").read_text())["clock_offset_estimate"]
    for sid in ("imu0", "vo0"):
        assert est[sid]["status"] == "ok" and abs(est[sid]["offset_s"]) < 0.1, est
    # orientation: truth yaw follows the course of its own track (UTM convergence handled)
    e = rot_to_euler_zyx(quat_wxyz_to_rot(gt.ned_q_body))
    v = gt.ned_v_body
    moving = np.hypot(v[:, 0], v[:, 1]) > 0.2
    diff = np.angle(np.exp(1j * (e[moving, 0] - np.arctan2(v[moving, 1], v[moving, 0]))))
    assert abs(np.degrees(np.median(diff))) < 0.5


def test_nmea_reports_the_truncated_first_line(tmp_path):
    src = shared("4seasons_nmea", "septentrio.nmea")
    from fusion.tools.readers import nmea

    ds, report = nmea.convert(src)
    g = ds.recording.streams["gnss0"]
    assert len(g) == 3414 and g.rate_hz == pytest.approx(10, rel=1e-3)
    assert report.skipped[0][0] == 1 and len(report.skipped) == 1  # ",D*1C": the log starts mid-sentence
    # spot values of the first full epoch: GGA 124637.60 4811.7614623 N, 01137.1671785 E, quality 5, 5 sats
    assert g.lat_deg[0] == pytest.approx(48 + 11.7614623 / 60, abs=1e-9)
    assert g.lon_deg[0] == pytest.approx(11 + 37.1671785 / 60, abs=1e-9)
    assert (g.fix_quality[0], g.num_sats[0], g.hdop[0]) == (5, 5, 2.6)
    assert g.alt_m[0] == pytest.approx(494.6573 + 47.5367)  # MSL + geoid separation = ellipsoidal
    assert np.allclose(g.sigma_ned_m[0], [0.192, 0.124, 0.320])
    assert int(g.stamp_s[0]) == 1602074797  # 2020-10-07 12:46:37 UTC
    with pytest.raises(DataError, match=r"septentrio.nmea:1: malformed NMEA sentence"):
        nmea.convert(src, strict=True)


def test_4seasons_gnss_poses_are_the_nmea_ground_truth(tmp_path):
    """GNSSPoses.txt through Transformations.txt into the NMEA dataset's NED frame: the RTK-fixed fixes (quality
    4, an independent measurement at cm level) lie on it. Measured: 0.179 m horizontal RMS, all of it a constant
    offset across the track (the antenna 0.18 m left of cam0, sd 7 mm), 0.16 m vertical; along the track
    -0.009 m (the clocks agree to ~1 ms at 17 m/s; the 18 s GPS-UTC offset would give ~100 m)."""
    src = shared("4seasons_nmea", "septentrio.nmea")
    from fusion.core.geodesy import Datum, geodetic_to_ned
    from fusion.tools.readers import nmea

    ds, _ = nmea.convert(src)
    out = write_dataset(ds, tmp_path / "4s")
    assert (out / "ground_truth.tum").is_file()
    back = read_dataset(out)
    gt, g = back.recording.ground_truth, back.recording.streams["gnss0"]
    assert len(gt) == 2874 and gt.stamp_s[0] == pytest.approx(1602074877.390449, abs=1e-5)
    d = back.meta.datum
    fix = (g.fix_quality == 4) & (g.stamp_s > gt.stamp_s[0]) & (g.stamp_s < gt.stamp_s[-1])
    assert fix.sum() > 2500
    t = g.stamp_s[fix]
    p_fix = geodetic_to_ned(g.lat_deg[fix], g.lon_deg[fix], g.alt_m[fix], Datum(d.lat_deg, d.lon_deg, d.alt_m))
    ref = np.column_stack([np.interp(t, gt.stamp_s, gt.ned_p_body[:, k]) for k in range(3)])
    e = p_fix - ref
    h = np.linalg.norm(e[:, :2], axis=1)
    assert np.sqrt(np.mean(h**2)) < 0.25 and np.percentile(np.linalg.norm(e, axis=1), 95) < 0.35
    v = np.gradient(ref, t, axis=0)
    moving = np.linalg.norm(v[:, :2], axis=1) > 2.0
    u = v[moving, :2] / np.linalg.norm(v[moving, :2], axis=1)[:, None]
    along = np.sum(e[moving, :2] * u, axis=1)
    across = e[moving, 1] * u[:, 0] - e[moving, 0] * u[:, 1]  # positive to the right of the track
    assert abs(along.mean()) < 0.05 and along.std() < 0.03
    assert across.std() < 0.03  # the rest is a constant lever arm, not noise or a wrong rotation
    # the body axes: FRD, x along the direction of travel, level
    eul = rot_to_euler_zyx(quat_wxyz_to_rot(gt.ned_q_body))
    vg = gt.ned_v_body
    mv = np.linalg.norm(vg[:, :2], axis=1) > 2.0
    dyaw = np.angle(np.exp(1j * (eul[mv, 0] - np.arctan2(vg[mv, 1], vg[mv, 0]))))
    assert abs(np.degrees(np.median(dyaw))) < 2.0
    assert np.all(np.abs(np.degrees(eul[:, 1:])) < 10)


def test_corrupted_source_files_name_line_and_field(tmp_path):
    import gtsam

    from fusion.tools.readers import kitti_gtsam

    src = tmp_path / "gtsam"
    src.mkdir()
    for n in ("KittiEquivBiasedImu.txt", "KittiGps_converted.txt", "KittiEquivBiasedImu_metadata.txt"):
        (src / n).write_text(open(gtsam.findExampleDataFile(n)).read())
    lines = (src / "KittiGps_converted.txt").read_text().splitlines()
    lines[3] = lines[3].replace(lines[3].split(",")[2], "nan")
    (src / "KittiGps_converted.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"KittiGps_converted.txt:4: field 'Y': non-finite"):
        kitti_gtsam.convert(src)


def test_cli_convert_validate_info_end_to_end(tmp_path):
    out = tmp_path / "ds"
    run = lambda *a: subprocess.run([sys.executable, "-m", "fusion.cli", *a], capture_output=True, text=True, cwd=ROOT)
    r = run("convert", "kitti-gtsam", "default", str(out), "--ground-truth", str(ROOT / "data" / "kitti00_groundtruth"))
    assert r.returncode == 0, r.stderr
    assert "imu0 46968, gnss0 470, ground truth 4541" in r.stdout
    r = run("validate", str(out))
    assert r.returncode == 0 and "valid (2 streams, 47438 samples, ground truth)" in r.stdout
    r = run("info", str(out), "--json", str(tmp_path / "s.json"))
    assert r.returncode == 0
    import json

    s = json.loads((tmp_path / "s.json").read_text())
    assert s["streams"][1]["used_fixes"] == 470 and s["ground_truth"]["path_length_m"] == pytest.approx(3720, abs=20)
    r = run("convert", "kitti-gtsam", "default", str(out))  # exists: refused, nothing changed
    assert r.returncode == 1 and "exists" in r.stderr
    r = run("validate", str(tmp_path / "nope"))
    assert r.returncode == 1 and "dataset folder not found" in r.stderr


def test_info_applies_preprocessing_config(kitti00_dataset, tmp_path):
    """`info` runs the configured pre-processing: calibration subtracts beta_0, the filter reports its delay."""
    import json

    calib = tmp_path / "imu_cal.yaml"
    calib.write_text("accelerometer: {static_bias: [0.0, 0.0, -0.2]}\n")
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(f"preprocess:\n  imu:\n    calibration_file: {calib}\n    lowpass: {{enabled: true, alpha: 0.75}}\n")
    r = subprocess.run([sys.executable, "-m", "fusion.cli", "info", str(kitti00_dataset), "--config", str(cfg),
                        "--json", str(tmp_path / "s.json")], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    imu = json.loads((tmp_path / "s.json").read_text())["streams"][0]
    assert imu["calibration_applied"] and imu["mean_accel_correction_mps2"] == pytest.approx([0.0, 0.0, -0.2], abs=1e-12)
    assert imu["lowpass_delay_s"] == pytest.approx(0.75 / 0.25 / 100.02, rel=1e-3)  # a/(1-a) samples at 100 Hz
    # z is about -9.8 in FRD: removing a -0.2 bias makes |a| about 0.2 smaller (low-pass keeps the mean)
    assert imu["mean_accel_norm_mps2"] - imu["preprocessed_mean_accel_norm_mps2"] == pytest.approx(0.2, abs=0.02)


def test_info_preprocesses_first_camera_image(tmp_path):
    src = shared("kitti06_clip")
    import json

    out = tmp_path / "k"
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("preprocess:\n  camera: {downsample: 2}\n")
    run = lambda *a: subprocess.run([sys.executable, "-m", "fusion.cli", *a], capture_output=True, text=True, cwd=ROOT)
    assert run("convert", "kitti-odometry", str(src), str(out)).returncode == 0
    r = run("info", str(out), "--config", str(cfg), "--json", str(tmp_path / "s.json"))
    assert r.returncode == 0, r.stderr
    im = json.loads((tmp_path / "s.json").read_text())["streams"][0]["image"]
    assert im["input_size"] == [1226, 370] and im["output_size"] == [613, 185]
    fx, fy, cx, cy = im["fx_fy_cx_cy"]
    assert fx == pytest.approx(707.0912 / 2) and cx == pytest.approx((601.8873 + 0.5) / 2 - 0.5)


def test_imu_rda_static_adis16405(tmp_path):
    src = shared("imu_static_adis16405", "adis_16405_imu1.rda")
    from fusion.tools.readers import imu_rda

    ds = read_dataset(write_dataset(imu_rda.convert(src), tmp_path / "a"))
    imu = ds.recording.streams["imu0"]
    assert len(imu) == 1_000_000 and imu.rate_hz == pytest.approx(100.0)
    assert imu.duration_s == pytest.approx(9999.99)
    # first row of the raw frame: gyro -0.05, -0.30, 0.70 deg/s; accel -0.00666, 0, -1.01565 g (kept in file units)
    assert np.allclose(imu.gyro_radps[0], np.radians([-0.05, -0.30, 0.70]), atol=1e-12)
    assert np.allclose(imu.accel_mps2[0], np.array([-0.00666, 0.0, -1.01565]) * 9.80665, atol=1e-9)
    assert (ds.root / "imu.csv").read_text().splitlines()[1].split(",")[3] == "-1.01565"  # t,ax,ay,az: az in g
    assert np.linalg.norm(imu.accel_mps2.mean(0)) == pytest.approx(9.97, abs=0.05)  # static: |a| ~ 1.016 g


def test_planetary_rover_accuracy(tmp_path):
    """The rover with the estimated clock offsets and the VO positions as displacements (the defaults): the
    EKF's horizontal ATE under 1.2 m and a mean position NEES under 10 (before: 3.7 m and NEES 1,950, with
    the clocks seconds apart and the drifting VO positions used as 8 cm fixes)."""
    src = shared("planetary_rover")
    from fusion.config import load_config
    from fusion.tools.compare import run_comparison
    from fusion.tools.pipeline import prepare
    from fusion.tools.readers import planetary_rover

    ds = read_dataset(write_dataset(planetary_rover.convert(src), tmp_path / "p"))
    cfg = load_config(ROOT / "data" / "configs" / "planetary-rover.yaml")
    p = prepare(ds, cfg)
    inputs = p.inputs()
    assert inputs.vo_position is None and len(inputs.vo_displacement) > 300
    m = run_comparison(p, ["ekf"], []).metrics["ekf"]  # as fusion compare
    c = m["consistency"]["position_horizontal"]
    print(f"\nrover EKF: horizontal ATE {m['ate']['horizontal']['rmse']:.2f} m, NEES {c['mean']:.1f}")
    assert m["ate"]["horizontal"]["rmse"] < 1.2
    assert c["mean"] < 10
