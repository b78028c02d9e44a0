"""Simulator checks against closed forms: strapdown, GNSS mapping, determinism, fault labels."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusion.core.frames import GRAVITY_MPS2, quat_wxyz_to_rot
from fusion.core.geodesy import Datum, geodetic_to_ned
from fusion.sim.config import BUILTIN, load_scenario
from fusion.sim.motion import simulate_motion
from fusion.sim.simulate import simulate


def _strapdown(t, gyro, accel, p0, v0, R0):
    """Independent integrator: rotation by the exponential of the trapezoidal rate (scipy), velocity and
    position by the trapezoid rule on ``R f + g``."""
    g = np.array([0.0, 0.0, GRAVITY_MPS2])
    R = R0.copy()
    p, v = p0.copy(), v0.copy()
    P = [p.copy()]
    Rs = [R.copy()]
    for k in range(len(t) - 1):
        dt = t[k + 1] - t[k]
        R1 = R @ Rotation.from_rotvec(0.5 * (gyro[k] + gyro[k + 1]) * dt).as_matrix()
        a0, a1 = R @ accel[k] + g, R1 @ accel[k + 1] + g
        p = p + v * dt + (a0 / 3 + a1 / 6) * dt * dt
        v = v + 0.5 * (a0 + a1) * dt
        R = R1
        P.append(p.copy())
        Rs.append(R.copy())
    return np.array(P), np.array(Rs)


def test_strapdown_reproduces_truth():
    """Noiseless IMU from the true initial state: 60 s of urban-loop (turns, stops, grade) at 100 Hz.
    Trapezoidal integration error is O(dt^2); measured 0.26 mm / 2.3e-5 deg, bound 2 mm / 2e-4 deg."""
    scen = load_scenario("urban-loop", {"duration_s": 60.0, "noiseless": True})
    m = simulate_motion(scen.motion, scen.duration_s, 100.0)
    P, Rs = _strapdown(m.t, m.gyro, m.specific_force, m.position[0], m.velocity[0], m.ned_R_body[0])
    assert m.distance[-1] > 300  # it really drove
    err = np.linalg.norm(P - m.position, axis=1).max()
    ang = max(Rotation.from_matrix(a.T @ b).magnitude() for a, b in zip(Rs[::50], m.ned_R_body[::50]))
    assert err < 0.002, err
    assert np.degrees(ang) < 2e-4


def test_noiseless_gnss_is_antenna_through_lever_arm():
    scen = load_scenario("urban-loop", {"duration_s": 30.0, "noiseless": True})
    ds, m = simulate(scen, seed=3)
    gnss = ds.recording.streams["gnss0"]
    datum = Datum(scen.datum_lat_deg, scen.datum_lon_deg, scen.datum_alt_m)
    ned = geodetic_to_ned(gnss.lat_deg, gnss.lon_deg, gnss.alt_m, datum)
    gt = ds.recording.ground_truth
    idx = np.searchsorted(gt.stamp_s, gnss.stamp_s)
    assert np.allclose(gt.stamp_s[idx], gnss.stamp_s)
    R = quat_wxyz_to_rot(gt.ned_q_body[idx])
    expected = gt.ned_p_body[idx] + R @ np.array(scen.gnss.lever_arm_m)
    assert np.abs(ned - expected).max() < 1e-6


def test_imu_errors_follow_the_documents_model():
    """Noiseless: measured - true = beta_0 + lambda t + L(T(t)) exactly."""
    over = {"duration_s": 20.0, "noiseless": True,
            "imu": {"accel_aging_rate": [1e-4, 0, 0], "temperature_coefficients": {"accel_per_c": [0, 2e-3, 0]}}}
    scen = load_scenario("urban-loop", over)
    ds, m = simulate(scen, seed=0)
    imu = ds.recording.streams["imu0"]
    t = imu.stamp_s
    temp = imu.temperature_c
    expected = np.asarray(scen.imu.accel_static_bias) + np.outer(t, [1e-4, 0, 0]) + \
        np.outer(temp - 25.0, [0, 2e-3, 0])
    assert np.abs(imu.accel_mps2 - m.specific_force - expected).max() < 1e-9


def test_motion_respects_limits():
    scen = load_scenario("urban-loop", {"duration_s": 300.0})
    m = simulate_motion(scen.motion, scen.duration_s, 100.0)
    c = scen.motion
    dv = np.gradient(m.speed, m.t)
    assert np.abs(dv).max() <= c.max_accel_mps2 * 1.01
    assert np.abs(np.gradient(dv, m.t)).max() <= c.max_jerk_mps3 * 1.05
    assert np.abs(m.speed * m.yaw_rate).max() <= c.max_lateral_accel_mps2 * 1.01
    assert (m.speed < 1e-6).sum() > 500  # standstill at lights
    assert m.speed.min() >= 0


def test_same_seed_same_bytes_different_seed_different_noise(tmp_path):
    from fusion.tools.dataset import write_dataset

    scen = load_scenario("urban-canyon", {"duration_s": 20.0})
    a = write_dataset(simulate(scen, 7)[0], tmp_path / "a")
    b = write_dataset(simulate(scen, 7)[0], tmp_path / "b")
    c = write_dataset(simulate(scen, 8)[0], tmp_path / "c")
    for f in ("imu0.csv", "gnss0.csv", "wheel0.csv", "dataset.yaml", "ground_truth.csv"):
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    assert (a / "imu0.csv").read_bytes() != (c / "imu0.csv").read_bytes()
    assert (a / "ground_truth.csv").read_bytes() == (c / "ground_truth.csv").read_bytes()


def test_fault_labels_match_injected_intervals():
    faults = [{"kind": "gnss_jump", "t0_s": 10, "t1_s": 15, "offset_ned_m": [20, 0, 0]},
              {"kind": "gnss_freeze", "t0_s": 20, "t1_s": 22},
              {"kind": "imu_spike", "t0_s": 5.0, "t1_s": 5.02, "magnitude": 80},
              {"kind": "clock_offset", "t0_s": 0, "t1_s": 30, "sensor": "wheel0", "clock_s": 0.04}]
    scen = load_scenario("urban-loop", {"duration_s": 30.0, "noiseless": True, "start_time_s": 100.0,
                                        "faults": faults})
    ds, m = simulate(scen, seed=0)
    labels = {(l.kind, l.t0_s, l.t1_s) for l in ds.meta.labels}
    assert labels == {("fault:gnss_jump", 110, 115), ("fault:gnss_freeze", 120, 122),
                      ("fault:imu_spike", 105.0, 105.02), ("fault:clock_offset", 100, 130)}
    g = ds.recording.streams["gnss0"]
    datum = Datum(scen.datum_lat_deg, scen.datum_lon_deg, scen.datum_alt_m)
    ned = geodetic_to_ned(g.lat_deg, g.lon_deg, g.alt_m, datum)
    gt = ds.recording.ground_truth
    idx = np.searchsorted(gt.stamp_s, g.stamp_s)
    ant = gt.ned_p_body[idx] + quat_wxyz_to_rot(gt.ned_q_body[idx]) @ np.array(scen.gnss.lever_arm_m)
    err = ned - ant
    jump = (g.stamp_s >= 110) & (g.stamp_s < 115)
    assert np.allclose(err[jump], [20, 0, 0], atol=1e-6) and np.abs(err[~jump & (g.stamp_s < 120)]).max() < 1e-6
    frozen = (g.stamp_s >= 120) & (g.stamp_s < 122)
    assert np.ptp(ned[frozen], axis=0).max() < 1e-9 and frozen.sum() == 20
    imu = ds.recording.streams["imu0"]
    spike = np.abs(imu.accel_mps2[:, 0] - m.specific_force[:, 0] - scen.imu.accel_static_bias[0]) > 1
    assert np.allclose(imu.stamp_s[spike], [105.0, 105.01])
    w = ds.recording.streams["wheel0"]
    assert w.stamp_s[0] == pytest.approx(100.04)


@pytest.mark.parametrize("name", BUILTIN)
def test_every_scenario_generates_and_validates(name, tmp_path):
    from fusion.tools.dataset import read_dataset, write_dataset

    scen = load_scenario(name, {"duration_s": 40.0})
    out = write_dataset(simulate(scen, 1)[0], tmp_path / name)
    ds = read_dataset(out)
    assert len(ds.recording.streams["imu0"]) == 4001
    assert ds.recording.ground_truth is not None


def test_tunnel_outage_and_canyon_status():
    ds, _ = simulate(load_scenario("tunnel"), 0)
    g = ds.recording.streams["gnss0"]
    assert not ((g.stamp_s >= 60) & (g.stamp_s < 120)).any()
    assert np.diff(g.stamp_s).max() == pytest.approx(60.0, abs=0.11)
    ds, _ = simulate(load_scenario("urban-canyon"), 0)
    g = ds.recording.streams["gnss0"]
    inside = (g.stamp_s >= 40) & (g.stamp_s < 100)
    assert (g.hdop[inside] == 4.0).all() and (g.hdop[~inside & (g.stamp_s < 170)] == 1.0).all()


def test_cli_simulate_bad_scenario_is_a_clear_error(tmp_path):
    from typer.testing import CliRunner

    from fusion.cli import app

    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nmotion:\n  plan:\n    - {kind: turn, angle_deg: 90}\n")
    r = CliRunner().invoke(app, ["simulate", str(bad), str(tmp_path / "out")])
    assert r.exit_code == 1 and "turn needs the vehicle moving" in r.output
    bad.write_text("name: x\nimu:\n  rate: 5\n")
    r = CliRunner().invoke(app, ["simulate", str(bad), str(tmp_path / "out")])
    assert r.exit_code == 1 and "imu.rate" in r.output and "unknown key" in r.output
    assert not (tmp_path / "out").exists()
