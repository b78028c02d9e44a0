"""ROS bags in: a simulated drive written with rosbags' writers (ROS 1 bag, ROS 2 MCAP) with a rotated IMU
mount in ENU/FLU conventions, converted back and compared with the original dataset; bad bags."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from fusion.cli import app
from fusion.core.frames import FRD_R_FLU, NED_R_ENU, euler_zyx_to_rot, quat_wxyz_to_rot, rot_to_quat_wxyz
from fusion.errors import DataError
from fusion.sim.config import load_scenario
from fusion.sim.simulate import simulate
from fusion.tools.readers import rosbag
from fusion.tools.ros_write import Msgs, typestore, write_bag

# the IMU mount: yaw 90 deg, roll 90 deg (rotated about two axes), 10 cm forward, 5 cm up
MOUNT = "0.1 0.0 0.05 1.5707963267948966 0 1.5707963267948966"
ROS_STATUS = {0: -1, 1: 0, 2: 1, 4: 2}


@pytest.fixture(scope="module")
def drive():
    scen = load_scenario("urban-loop", {"duration_s": 12.0})
    ds, _ = simulate(scen, seed=4)
    return ds


def _bag_messages(ds, ros1: bool, tf: bool):
    m = Msgs(typestore(ros1))
    _, base_R_imu = rosbag.parse_transform(MOUNT, "mount")
    imu_R_frd = base_R_imu.T @ FRD_R_FLU
    rec = ds.recording
    imu, gnss, gt = rec.streams["imu0"], rec.streams["gnss0"], rec.ground_truth
    out = []
    if tf:
        q = rot_to_quat_wxyz(base_R_imu)
        out.append(("/tf_static", "tf2_msgs/msg/TFMessage", float(imu.stamp_s[0]),
                    m.tf_static(float(imu.stamp_s[0]), "base_link", "imu_link", (0.1, 0.0, 0.05), q)))
    for i in range(len(imu)):
        t = float(imu.stamp_s[i])
        ned_R_body = quat_wxyz_to_rot(gt.ned_q_body[min(np.searchsorted(gt.stamp_s, t), len(gt) - 1)])
        enu_R_imu = NED_R_ENU.T @ ned_R_body @ imu_R_frd.T
        cov = np.diag([1e-4, 1e-4, 4e-3])
        out.append(("/imu/data", "sensor_msgs/msg/Imu", t,
                    m.imu(t, "imu_link", imu_R_frd @ imu.accel_mps2[i], imu_R_frd @ imu.gyro_radps[i],
                          rot_to_quat_wxyz(enu_R_imu), cov)))
    for i in range(len(gnss)):
        t = float(gnss.stamp_s[i])
        s = gnss.sigma_ned_m[i]
        out.append(("/fix", "sensor_msgs/msg/NavSatFix", t,
                    m.navsatfix(t, "gps", gnss.lat_deg[i], gnss.lon_deg[i], gnss.alt_m[i],
                                ROS_STATUS[int(gnss.fix_quality[i])], (s[1] ** 2, s[0] ** 2, s[2] ** 2))))
    for i in range(0, len(gt), 5):
        t = float(gt.stamp_s[i])
        R = quat_wxyz_to_rot(gt.ned_q_body[i])
        v_flu = FRD_R_FLU @ (R.T @ gt.ned_v_body[i])
        out.append(("/odom", "nav_msgs/msg/Odometry", t,
                    m.odometry(t, "odom", "base_link", NED_R_ENU.T @ gt.ned_p_body[i],
                               rot_to_quat_wxyz(NED_R_ENU.T @ R @ FRD_R_FLU), v_flu,
                               twist_cov=np.diag([0.01, 0.02, 0.03, 1, 1, 1]))))
    out.append(("/diagnostics_text", "std_msgs/msg/String", float(imu.stamp_s[0]),
                m.store.types["std_msgs/msg/String"](data="hello")))
    out.sort(key=lambda r: r[2])
    return out


@pytest.mark.parametrize("ros1,tf", [(True, False), (False, True)], ids=["ros1-bag-option", "ros2-mcap-tf_static"])
def test_round_trip(drive, tmp_path, ros1, tf):
    path = tmp_path / ("drive.bag" if ros1 else "drive_mcap")
    write_bag(path, ros1, _bag_messages(drive, ros1, tf))
    opts = rosbag.RosbagOptions(imu_extrinsic=None if tf else MOUNT, gnss_lever_arm="0 0 0")
    if not ros1:  # the plain .mcap file inside the folder reads the same
        (mcap,) = path.glob("*.mcap")
        path = tmp_path / "plain.mcap"
        mcap.rename(path)
    ds, notes = rosbag.convert(path, opts)
    assert any("/diagnostics_text" in n for n in notes)  # unknown topics are listed
    a, b = drive.recording.streams, ds.recording.streams
    np.testing.assert_allclose(b["imu0"].stamp_s, a["imu0"].stamp_s, atol=1e-9, rtol=0)
    np.testing.assert_allclose(b["imu0"].accel_mps2, a["imu0"].accel_mps2, atol=1e-9, rtol=0)
    np.testing.assert_allclose(b["imu0"].gyro_radps, a["imu0"].gyro_radps, atol=1e-9, rtol=0)
    g0, g1 = a["gnss0"], b["gnss0"]
    np.testing.assert_allclose(g1.stamp_s, g0.stamp_s, atol=1e-9, rtol=0)
    np.testing.assert_allclose(np.c_[g1.lat_deg, g1.lon_deg, g1.alt_m], np.c_[g0.lat_deg, g0.lon_deg, g0.alt_m],
                               atol=1e-9, rtol=0)
    np.testing.assert_allclose(g1.sigma_ned_m, g0.sigma_ned_m, atol=1e-9, rtol=0)
    np.testing.assert_array_equal(g1.fix_quality, g0.fix_quality)
    # orientation: the body's attitude back in NED/FRD, to 1e-9 rad
    gt = drive.recording.ground_truth
    o = b["ahrs0"]
    idx = np.minimum(np.searchsorted(gt.stamp_s, o.stamp_s), len(gt) - 1)
    for k in range(0, len(o), 97):
        dR = quat_wxyz_to_rot(o.ned_q_body[k]).T @ quat_wxyz_to_rot(gt.ned_q_body[idx[k]])
        assert np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)) < 1e-7  # arccos near 1 loses half the digits
    np.testing.assert_allclose(o.sigma_rpy_rad[0], [1e-2, 1e-2, np.sqrt(4e-3)], rtol=1e-12)
    # odometry twist: body velocity in FRD
    v = b["odom0"]
    np.testing.assert_allclose(v.stamp_s, gt.stamp_s[::5], atol=1e-9, rtol=0)
    R = np.stack([quat_wxyz_to_rot(q) for q in gt.ned_q_body[::5]])
    np.testing.assert_allclose(v.body_v_mps, np.einsum("nji,nj->ni", R, gt.ned_v_body[::5]), atol=1e-9, rtol=0)
    np.testing.assert_allclose(v.sigma_mps[0], np.sqrt([0.01, 0.02, 0.03]), rtol=1e-12)
    # odometry pose (odom frame ENU/FLU -> NED/FRD): the body's pose back, for the displacement model
    np.testing.assert_allclose(v.odom_p_m, gt.ned_p_body[::5], atol=1e-9, rtol=0)
    for k in range(0, len(v), 13):
        dR = quat_wxyz_to_rot(v.odom_q_wxyz[k]).T @ R[k]
        assert np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)) < 1e-7


def test_stamp_record(tmp_path):
    """--stamp record takes the bag's receive time instead of the header stamp."""
    m = Msgs(typestore(True))
    msgs = [("/imu", "sensor_msgs/msg/Imu", 2.0 + 0.01 * k + 0.05, m.imu(2.0 + 0.01 * k, "base_link", (0, 0, 9.8), (0, 0, 0)))
            for k in range(10)]
    write_bag(tmp_path / "s.bag", True, msgs)
    h, _ = rosbag.convert(tmp_path / "s.bag")
    r, _ = rosbag.convert(tmp_path / "s.bag", rosbag.RosbagOptions(stamp="record"))
    np.testing.assert_allclose(h.recording.streams["imu0"].stamp_s, 2.0 + 0.01 * np.arange(10), atol=1e-9)
    np.testing.assert_allclose(r.recording.streams["imu0"].stamp_s, 2.05 + 0.01 * np.arange(10), atol=1e-9)


def test_no_fix_with_nan_position(tmp_path):
    """NavSatFix NO_FIX messages with NaN positions are dropped (noted); the rest become INVALID/GPS fixes."""
    m = Msgs(typestore(False))
    msgs = [("/imu", "sensor_msgs/msg/Imu", 1.0 + 0.1 * k, m.imu(1.0 + 0.1 * k, "base_link", (0, 0, 9.8), (0, 0, 0)))
            for k in range(5)]
    msgs += [("/fix", "sensor_msgs/msg/NavSatFix", 1.05, m.navsatfix(1.05, "gps", np.nan, np.nan, np.nan, -1)),
             ("/fix", "sensor_msgs/msg/NavSatFix", 1.15, m.navsatfix(1.15, "gps", 48.0, 11.0, 500.0, -1)),
             ("/fix", "sensor_msgs/msg/NavSatFix", 1.25, m.navsatfix(1.25, "gps", 48.0, 11.0, 500.0, 0))]
    msgs.sort(key=lambda r: r[2])
    write_bag(tmp_path / "f_mcap", False, msgs)
    ds, notes = rosbag.convert(tmp_path / "f_mcap")
    g = ds.recording.streams["gnss0"]
    assert g.fix_quality.tolist() == [0, 1] and any("1 fixes without a finite position" in n for n in notes)
    assert np.isnan(g.sigma_ned_m).all()  # position_covariance_type 0: unknown


def test_transform_parsing():
    t, R = rosbag.parse_transform("1 2 3 0.3 -0.2 0.1", "x")
    np.testing.assert_allclose(R, euler_zyx_to_rot(0.3, -0.2, 0.1))
    q = rot_to_quat_wxyz(R)
    _, R2 = rosbag.parse_transform(f"1 2 3 {q[1]} {q[2]} {q[3]} {q[0]}", "x")
    np.testing.assert_allclose(R2, R, atol=1e-12)
    with pytest.raises(DataError, match="expected"):
        rosbag.parse_transform("1 2 3", "--imu-extrinsic")


def test_errors(drive, tmp_path):
    m = Msgs(typestore(True))
    t0 = 1.0
    no_imu = tmp_path / "no_imu.bag"
    write_bag(no_imu, True, [("/fix", "sensor_msgs/msg/NavSatFix", t0, m.navsatfix(t0, "gps", 48.0, 11.0, 500.0, 0))])
    with pytest.raises(DataError, match="no sensor_msgs/Imu topic"):
        rosbag.convert(no_imu)
    corrupt = tmp_path / "corrupt.bag"
    corrupt.write_bytes(b"#ROSBAG V2.0\n" + b"\x13" * 300)
    with pytest.raises(DataError, match="not a readable ROS bag"):
        rosbag.convert(corrupt)
    good = tmp_path / "good.bag"
    write_bag(good, True, _bag_messages(drive, True, False)[:50])
    truncated = tmp_path / "truncated.bag"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(DataError, match="ROS bag|messages"):
        rosbag.convert(truncated)
    with pytest.raises(DataError, match="has type std_msgs/msg/String; imu needs"):
        rosbag.convert(good, rosbag.RosbagOptions(topics={"imu": "/diagnostics_text"}))
    # the CLI: one line, exit 1, no traceback
    r = CliRunner().invoke(app, ["convert", "rosbag", str(corrupt), str(tmp_path / "out")])
    assert r.exit_code == 1 and "Traceback" not in r.output and "corrupt.bag" in r.output
    r = CliRunner().invoke(app, ["convert", "rosbag", str(good), str(tmp_path / "out"), "--topic", "lidar=/x"])
    assert r.exit_code == 1 and "KIND=NAME" in r.output
    r = CliRunner().invoke(app, ["convert", "rosbag", str(good), str(tmp_path / "out"), "--topic", "camera=/x"])
    assert r.exit_code == 1 and "topic /x is not in the bag" in r.output and not (tmp_path / "out").exists()


def _converted(drive, tmp_path):
    path = tmp_path / "drive.bag"
    write_bag(path, True, _bag_messages(drive, True, False))
    ds, _ = rosbag.convert(path, rosbag.RosbagOptions(imu_extrinsic=MOUNT, gnss_lever_arm="0 0 0"))
    return ds


@pytest.mark.parametrize("estimator", ["ekf", "isam2"])
def test_equal_results_on_bag_and_dataset(drive, tmp_path, estimator):
    """An estimator on the bag (IMU + GNSS, its extra streams left out) equals it on the original dataset."""
    from fusion.config import Config
    from fusion.estimation.inputs import Ablation
    from fusion.tools.pipeline import run_dataset

    arm = np.asarray(drive.sensor("gnss0").lever_arm_m) * [1, -1, -1]  # FRD -> base_link FLU
    path = tmp_path / "drive.bag"
    write_bag(path, True, _bag_messages(drive, True, False))
    ds, _ = rosbag.convert(path, rosbag.RosbagOptions(imu_extrinsic=MOUNT, gnss_lever_arm=" ".join(map(str, arm))))
    np.testing.assert_allclose(ds.sensor("gnss0").lever_arm_m, drive.sensor("gnss0").lever_arm_m, atol=1e-12)
    ds.meta = ds.meta.model_copy(update={"datum": drive.meta.datum})  # a bag has no datum: the same frame
    from fusion.core.frames import rot_to_euler_zyx

    yaw0 = float(np.degrees(rot_to_euler_zyx(quat_wxyz_to_rot(drive.recording.ground_truth.ned_q_body[0]))[0]))
    cfg = Config.model_validate({"sensors": {"orientation": {"enabled": False}, "init": {"heading_deg": yaw0}}})
    ab = Ablation(no_wheel=True)
    a = run_dataset(drive, estimator, cfg, ablation=ab)
    b = run_dataset(ds, estimator, cfg, ablation=ab)
    key = "ekf" if estimator == "ekf" else "smoothed"
    ta, tb = a.trajectories[key], b.trajectories[key]
    np.testing.assert_allclose(tb.t, ta.t, atol=1e-9, rtol=0)
    np.testing.assert_allclose(tb.p_ned, ta.p_ned, atol=1e-6, rtol=0)
    np.testing.assert_allclose(tb.q_wxyz, ta.q_wxyz, atol=1e-8, rtol=0)


@pytest.mark.parametrize("estimator", ["ekf", "isam2"])
def test_gnss_free_imu_odometry_orientation(drive, tmp_path, estimator):
    """Without GNSS: the IMU, the odometry's body velocity and the orientation, from the origin, the
    heading from the orientation stream (no datum, no configured heading); DEAD_RECKONING health."""
    from fusion.config import Config
    from fusion.estimation.inputs import Ablation
    from fusion.estimation.result import HealthState
    from fusion.tools.pipeline import run_dataset

    ds = _converted(drive, tmp_path)
    res = run_dataset(ds, estimator, Config(), ablation=Ablation(no_gnss=True))
    traj = res.trajectories["ekf" if estimator == "ekf" else "smoothed"]
    gt = drive.recording.ground_truth
    p_true = gt.ned_p_body
    i0 = int(np.searchsorted(gt.stamp_s, res.init_t))
    i1 = int(np.searchsorted(gt.stamp_s, traj.t[-1]))
    dist = float(np.sum(np.linalg.norm(np.diff(gt.ned_p_body[i0:i1 + 1, :2], axis=0), axis=1)))
    true_end = p_true[i1, :2] - p_true[i0, :2]
    err = float(np.linalg.norm(traj.p_ned[-1, :2] - true_end))
    assert dist > 10.0
    assert err < 0.01 * dist, (err, dist)  # 1 % of the distance on a 12 s urban drive
    assert res.init_how.startswith("orientation heading, origin")
    assert {h.state for h in res.health} >= {HealthState.DEAD_RECKONING}


def test_export_enu(drive, tmp_path):
    """A run written, exported in ENU (TUM, KITTI, MCAP); the MCAP read back through AnyReader."""
    from fusion.config import Config
    from fusion.estimation.inputs import Ablation
    from fusion.tools.export import export_run
    from fusion.tools.pipeline import run_dataset

    ds = _converted(drive, tmp_path)
    res = run_dataset(ds, "ekf", Config(), ablation=Ablation(no_gnss=True))
    res.write(tmp_path / "run")
    run = __import__("json").loads((tmp_path / "run" / "run.json").read_text())
    assert run["unaided_s"] > 0.9 * res.timing["data_s"]
    tr = res.trajectories["ekf"]
    (tum,) = export_run(tmp_path / "run", tmp_path / "tum", "tum", "enu")
    a = np.loadtxt(tum)
    np.testing.assert_allclose(a[:, 1:4], tr.p_ned[:, [1, 0, 2]] * [1, 1, -1], atol=2e-6)
    i = len(a) // 2  # ENU/FLU attitude: the body's forward axis is the same vector in both frames
    R_enu = quat_wxyz_to_rot(np.r_[a[i, 7], a[i, 4:7]])
    R_ned = quat_wxyz_to_rot(tr.q_wxyz[i])
    np.testing.assert_allclose(NED_R_ENU @ R_enu[:, 0], R_ned[:, 0], atol=1e-6)
    kitti, _ = export_run(tmp_path / "run", tmp_path / "kitti", "kitti", "enu")
    np.testing.assert_allclose(np.loadtxt(kitti)[:, [3, 7, 11]], a[:, 1:4], atol=1e-6)
    (bag,) = export_run(tmp_path / "run", tmp_path / "bag", "mcap", "enu")
    with rosbag.open_bag(bag) as r:
        n = sum(1 for _ in r.messages())
        assert {c.msgtype for c in r.connections} == {"nav_msgs/msg/Odometry"}
    assert n == len(a)


def _skid_bag(ds, path):
    """The simulated skid-steer robot as a ROS 1 bag: the AHRS's orientation inside the IMU messages of the
    rotated IMU (MOUNT), the odometry's twist, in ROS conventions."""
    m = Msgs(typestore(True))
    _, base_R_imu = rosbag.parse_transform(MOUNT, "mount")
    imu_R_frd = base_R_imu.T @ FRD_R_FLU
    s = ds.recording.streams
    imu, ahrs, odom = s["imu0"], s["ahrs0"], s["odom0"]
    k = np.searchsorted(ahrs.stamp_s, imu.stamp_s)
    out = []
    for i in range(len(imu)):
        t = float(imu.stamp_s[i])
        j = k[i]
        q = cov = None
        if j < len(ahrs) and abs(ahrs.stamp_s[j] - t) < 1e-9:
            q = rot_to_quat_wxyz(NED_R_ENU.T @ quat_wxyz_to_rot(ahrs.ned_q_body[j]) @ imu_R_frd.T)
            cov = np.diag(ahrs.sigma_rpy_rad[j] ** 2)
        out.append(("/imu/data", "sensor_msgs/msg/Imu", t,
                    m.imu(t, "imu_link", imu_R_frd @ imu.accel_mps2[i], imu_R_frd @ imu.gyro_radps[i], q, cov)))
    for i in range(len(odom)):
        t = float(odom.stamp_s[i])
        var = np.r_[odom.sigma_mps[i] ** 2, 1.0, 1.0, 1.0]
        out.append(("/odom", "nav_msgs/msg/Odometry", t, m.odometry(t, "odom", "base_link", (0, 0, 0), (1, 0, 0, 0),
                                                                    FRD_R_FLU @ odom.body_v_mps[i], twist_cov=np.diag(var))))
    out.sort(key=lambda r: r[2])
    write_bag(path, True, out)


def test_skid_steer_robot_gnss_free(tmp_path):
    """The simulated skid-steer robot (0.2-1 m/s, IMU rotated 90 deg about two axes, AHRS with a magnetic
    heading, odometry with 5 % scale noise) through a ROS 1 bag, without GNSS: IMU + odometry + orientation.
    Final position 0.22 % of the distance driven on this 100 s drive (seed 1); the bound is 1 % (the error
    varies with the seed: `scripts/bench.py skid_steer`, docs/ros.md)."""
    from fusion.config import Config
    from fusion.estimation.inputs import Ablation
    from fusion.tools.pipeline import run_dataset

    ds0, _ = simulate(load_scenario("skid-steer", {"duration_s": 100.0}), seed=1)
    _skid_bag(ds0, tmp_path / "robot.bag")
    ds, _ = rosbag.convert(tmp_path / "robot.bag", rosbag.RosbagOptions(imu_extrinsic=MOUNT, heading_reference="magnetic",
                                                                        declination_deg=3.0))
    np.testing.assert_allclose(ds.recording.streams["imu0"].accel_mps2, ds0.recording.streams["imu0"].accel_mps2,
                               atol=1e-9, rtol=0)
    res = run_dataset(ds, "ekf", Config(), ablation=Ablation(no_gnss=True))
    tr, gt = res.trajectories["ekf"], ds0.recording.ground_truth
    i0, i1 = np.minimum(np.searchsorted(gt.stamp_s, [res.init_t, tr.t[-1]]), len(gt) - 1)
    dist = float(np.linalg.norm(np.diff(gt.ned_p_body[i0:i1 + 1, :2], axis=0), axis=1).sum())
    err = float(np.linalg.norm(tr.p_ned[-1, :2] - (gt.ned_p_body[i1, :2] - gt.ned_p_body[i0, :2])))
    assert dist > 50.0
    print(f"skid-steer GNSS-free EKF: {err:.3f} m over {dist:.1f} m = {100 * err / dist:.3f} %")
    assert err < 0.01 * dist, (err, dist)
    assert res.init_how == "orientation heading, origin"


def test_gps_common_gpsfix(tmp_path):
    """gps_common/GPSFix (its definition carried by the ROS 1 bag) reads like NavSatFix."""
    from rosbags.typesys import get_types_from_msg

    store = typestore(True)
    store.register(get_types_from_msg("int16 status\nuint16 position_source", "gps_common/msg/GPSStatus"))
    store.register(get_types_from_msg("std_msgs/Header header\ngps_common/GPSStatus status\nfloat64 latitude\n"
                                      "float64 longitude\nfloat64 altitude\nfloat64[9] position_covariance\n"
                                      "uint8 position_covariance_type", "gps_common/msg/GPSFix"))
    m = Msgs(store)
    T = store.types
    from rosbags.rosbag1 import Writer

    path = tmp_path / "gpsfix.bag"
    with Writer(path) as w:
        ci = w.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=store)
        cg = w.add_connection("/gps/fix", "gps_common/msg/GPSFix", typestore=store)
        for k in range(5):
            t = 1.0 + 0.1 * k
            w.write(ci, int(t * 1e9), store.serialize_ros1(m.imu(t, "base_link", (0, 0, 9.81), (0, 0, 0)),
                                                           "sensor_msgs/msg/Imu"))
            fix = T["gps_common/msg/GPSFix"](header=m.header(t, "gps"), status=T["gps_common/msg/GPSStatus"](
                status=np.int16(2), position_source=np.uint16(0)), latitude=48.0 + k * 1e-6, longitude=11.0,
                altitude=500.0, position_covariance=np.diag([4.0, 9.0, 16.0]).ravel(), position_covariance_type=np.uint8(2))
            w.write(cg, int(t * 1e9), store.serialize_ros1(fix, "gps_common/msg/GPSFix"))
    ds, _ = rosbag.convert(path)
    g = ds.recording.streams["gnss0"]
    assert len(g) == 5 and int(g.fix_quality[0]) == 4
    np.testing.assert_allclose(g.sigma_ned_m[0], [3.0, 2.0, 4.0])
    np.testing.assert_allclose(g.lat_deg, 48.0 + np.arange(5) * 1e-6)


@pytest.mark.parametrize("ros1", [True, False], ids=["ros1", "ros2-mcap"])
def test_camera_topics(tmp_path, ros1):
    """sensor_msgs/Image (rgb8) and CameraInfo become cam0: the same pixels (BGR PNG), K and distortion,
    the optical frame's mount from /tf_static (ROS 2) in FRD body axes."""
    import cv2

    from fusion.tools.dataset import read_dataset, write_dataset

    store = typestore(ros1)
    m = Msgs(store)
    T = store.types
    rng = np.random.default_rng(0)
    imgs = [rng.integers(0, 255, (6, 8, 3), dtype=np.uint8) for _ in range(3)]
    K = np.array([[400.0, 0, 4.0], [0, 410.0, 3.0], [0, 0, 1]])
    D = np.array([-0.1, 0.01, 0.001, -0.002, 0.0])
    kw = ({"D": D, "K": K.ravel(), "R": np.eye(3).ravel(), "P": np.c_[K, np.zeros(3)].ravel()} if ros1 else
          {"d": D, "k": K.ravel(), "r": np.eye(3).ravel(), "p": np.c_[K, np.zeros(3)].ravel()})
    roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    info = T["sensor_msgs/msg/CameraInfo"](header=m.header(1.0, "cam_optical"), height=6, width=8,
                                           distortion_model="plumb_bob", binning_x=0, binning_y=0, roi=roi, **kw)
    msgs = [("/cam/camera_info", "sensor_msgs/msg/CameraInfo", 1.0, info)]
    # optical frame: z forward, x right, y down  ->  base_link FLU: x = z_opt, y = -x_opt, z = -y_opt
    base_R_opt = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    if not ros1:
        msgs.append(("/tf_static", "tf2_msgs/msg/TFMessage", 1.0,
                     m.tf_static(1.0, "base_link", "cam_optical", (0.5, 0.0, 1.0), rot_to_quat_wxyz(base_R_opt))))
    for k, img in enumerate(imgs):
        t = 1.0 + 0.1 * k
        msgs.append(("/imu", "sensor_msgs/msg/Imu", t, m.imu(t, "base_link", (0, 0, 9.81), (0, 0, 0))))
        msgs.append(("/cam/image_raw", "sensor_msgs/msg/Image", t, T["sensor_msgs/msg/Image"](
            header=m.header(t, "cam_optical"), height=6, width=8, encoding="rgb8", is_bigendian=0, step=24,
            data=img.ravel())))
    msgs.sort(key=lambda r: r[2])
    path = tmp_path / ("c.bag" if ros1 else "c_mcap")
    write_bag(path, ros1, msgs)
    ds, notes = rosbag.convert(path)
    out = read_dataset(write_dataset(ds, tmp_path / "ds"))
    cam = out.recording.streams["cam0"]
    np.testing.assert_allclose(cam.stamp_s, [1.0, 1.1, 1.2], atol=1e-9)
    for rel, img in zip(cam.image_path, imgs):
        np.testing.assert_array_equal(cv2.imread(str(tmp_path / "ds" / rel), cv2.IMREAD_UNCHANGED), img[..., ::-1])
    fs = cv2.FileStorage(str(tmp_path / "ds" / "cam0_calibration.yaml"), cv2.FILE_STORAGE_READ)
    np.testing.assert_allclose(fs.getNode("camera_matrix").mat(), K)
    np.testing.assert_allclose(fs.getNode("distortion_coefficients").mat().ravel()[:5], D)
    s = out.sensor("cam0")
    if not ros1:  # FRD_R_opt = the forward optical camera's [[0,0,1],[1,0,0],[0,1,0]]
        np.testing.assert_allclose(quat_wxyz_to_rot(np.array(s.body_T_sensor.quat_wxyz)),
                                   [[0, 0, 1], [1, 0, 0], [0, 1, 0]], atol=1e-12)
        np.testing.assert_allclose(s.body_T_sensor.translation_m, [0.5, 0.0, -1.0], atol=1e-12)
