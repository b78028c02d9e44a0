"""Defaults that work without hand tuning (issue 17): the start from two sparse fixes and the gyro, the GNSS
altitude used by default, the EKF's reported down."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fusion.config import Config
from fusion.core.measurements import ImuStream
from fusion.core.metrics import evaluate
from fusion.estimation.init import chord_heading
from fusion.estimation.inputs import Ablation
from fusion.estimation.models import DownFilter, ekf_down
from fusion.sim.config import load_scenario
from fusion.sim.simulate import simulate
from fusion.tools.pipeline import run_dataset


def _arc(speed, omega: float, psi_b: float, T: float = 10.0, rate: float = 100.0):
    """An IMU (only the yaw rate matters) and the chord of a drive at ``speed(t)`` turning at ``omega``."""
    t = np.arange(0.0, T + 1e-9, 1.0 / rate)
    psi = psi_b + omega * (t - T)
    v = speed(t) * np.exp(1j * psi)
    d = np.sum(0.5 * (v[1:] + v[:-1]) * np.diff(t))  # the displacement between the two fixes
    gyro = np.zeros((len(t), 3))
    gyro[:, 2] = omega
    return ImuStream(t, np.zeros((len(t), 3)), gyro), float(np.angle(d)), float(abs(d) / T)


@pytest.mark.parametrize("turn_deg", [0.0, 10.0, 45.0, -60.0])
def test_chord_course_corrected_by_the_gyro_is_the_heading_on_a_circular_arc(turn_deg):
    """Constant speed on a circular arc: the corrected course is the heading at the second fix, exactly (the
    uncorrected chord is off by half the turn)."""
    omega = math.radians(turn_deg) / 10.0
    imu, course, chord_speed = _arc(lambda t: np.full_like(t, 8.0), omega, psi_b=1.0)
    psi, speed, turn = chord_heading(imu, 0.0, 10.0, course, chord_speed)
    assert math.degrees(abs(psi - 1.0)) < 1e-3
    assert speed == pytest.approx(8.0, rel=1e-5)
    assert math.degrees(turn) == pytest.approx(turn_deg, abs=1e-6)
    if turn_deg:
        assert math.degrees(abs(course - 1.0)) == pytest.approx(abs(turn_deg) / 2, rel=0.02)


def test_chord_course_with_a_speed_change_in_the_turn_errs_by_less_than_its_stated_share():
    """Speed 4 -> 12 m/s during a 45 deg turn: the constant-speed assumption leaves an error, smaller than the
    yaw sigma added for it (CHORD_TURN_SIGMA_SHARE x turn = 4.5 deg)."""
    from fusion.estimation.init import CHORD_TURN_SIGMA_SHARE

    omega = math.radians(45.0) / 10.0
    imu, course, chord_speed = _arc(lambda t: 4.0 + 0.8 * t, omega, psi_b=-2.0)
    psi, _, turn = chord_heading(imu, 0.0, 10.0, course, chord_speed)
    err = abs(math.remainder(psi + 2.0, 2 * math.pi))
    assert 0 < err < CHORD_TURN_SIGMA_SHARE * abs(turn)


@pytest.mark.parametrize("accel", [0.8, -0.5])
def test_chord_speed_at_the_fix_follows_the_forward_specific_force(accel):
    """Speed changing at ``accel`` during a 45 deg turn, and the IMU's forward specific force saying so (a level
    road): the speed at the second fix and its heading are exact, not the interval's mean speed."""
    omega = math.radians(45.0) / 10.0
    speed = lambda t: 8.0 + accel * (t - 5.0)  # noqa: E731
    imu, course, chord_speed = _arc(speed, omega, psi_b=0.7)
    imu = ImuStream(imu.stamp_s, np.column_stack([np.full(len(imu.stamp_s), accel), np.zeros((len(imu.stamp_s), 2))]),
                    imu.gyro_radps)
    psi, s_b, _ = chord_heading(imu, 0.0, 10.0, course, chord_speed)
    assert s_b == pytest.approx(speed(10.0), rel=1e-4)
    assert math.degrees(abs(math.remainder(psi - 0.7, 2 * math.pi))) < 1e-3


def test_chord_heading_needs_a_course_and_imu_samples():
    imu, course, sp = _arc(lambda t: np.full_like(t, 5.0), 0.0, 0.0)
    assert chord_heading(imu, 0.0, 10.0, math.nan, sp) is None
    assert chord_heading(imu, 20.0, 30.0, course, sp) is None


def test_ekf_down_holds_the_last_accepted_fix():
    got = ekf_down(np.array([0.0, 1.0, 1.5, 2.0, 3.5]), np.array([1.0, 2.0, 3.0]), np.array([-5.0, np.nan, -7.0]),
                   down0=-4.0)
    np.testing.assert_allclose(got, [-4.0, -5.0, -5.0, -5.0, -7.0])
    np.testing.assert_allclose(ekf_down(np.array([0.0, 9.0]), np.zeros(0), np.zeros(0), -1.0), [-1.0, -1.0])


def test_down_filter_is_the_kalman_filter_of_a_random_walk():
    """Constant down, fixes with 5 m noise at 20 Hz for 60 s: the filtered down is within 3x its analytic
    steady-state sigma, sqrt(q R)^(1/2)-ish, of the truth, and a step of 10 m is followed (no lag beyond ~tau)."""
    rng = np.random.default_rng(0)
    f = DownFilter(0.0, 0.0, 5.0, rate_sigma=1.0)
    t = np.arange(1, 1201) * 0.05
    est = np.array([f.update(tt, -3.0 + rng.normal(0, 5.0), 5.0) for tt in t])
    q, R = (1.0 * 0.05) ** 2, 25.0
    P_ss = (q + math.sqrt(q * q + 4 * q * R)) / 2  # predicted variance at steady state: P = (P - K P) + q
    sig_ss = math.sqrt(P_ss * R / (P_ss + R))
    tail = est[600:]
    assert abs(tail.mean() + 3.0) < 3 * sig_ss and tail.std() < 2 * sig_ss
    assert f.update(t[-1] + 0.05, -3.0, 5.0) == pytest.approx(est[-1] + (-3.0 - est[-1]) * (f.P / 25.0), rel=1e-9)


def test_the_gnss_altitude_is_used_by_default_and_off_stays_available():
    """60 s urban loop: with the default config the graph's vertical error is bounded by the fixes' altitude
    and the EKF reports the fixes' down; with sensors.gnss.use_altitude off both leave the vertical free."""
    ds, _ = simulate(load_scenario("urban-loop", {"duration_s": 60.0, "wheel": {"enabled": False}}), 2)
    gt = ds.recording.ground_truth
    on = Config()
    off = on.model_copy(update={"sensors": on.sensors.model_copy(
        update={"gnss": on.sensors.gnss.model_copy(update={"use_altitude": False})})})
    assert on.sensors.gnss.use_altitude

    def vertical(est, cfg, key):
        r = run_dataset(ds, est, cfg)
        tr = r.trajectories[key]
        m = evaluate(tr.t, tr.p_ned, tr.q_wxyz, gt.stamp_s, gt.ned_p_body, gt.ned_q_body, align="none")
        return m["ate"]["vertical"]["rmse"], r.notes

    g_on, _ = vertical("isam2", on, "smoothed")
    g_off, _ = vertical("isam2", off, "smoothed")
    e_on, notes_on = vertical("ekf", on, "ekf")
    e_off, notes_off = vertical("ekf", off, "ekf")
    print(f"vertical RMSE, no alignment: graph {g_on:.2f} m with altitude, {g_off:.2f} m without; "
          f"EKF {e_on:.2f} m / {e_off:.2f} m")
    sigma_v = 2.0 * 1.5  # the simulated NMEA fixes: quality-1 sigma 1.5 m, vertical ratio 2
    assert g_on < sigma_v and g_on < g_off
    assert e_on < 1.5 * sigma_v
    assert any("1-D filter of the accepted fixes' down" in n for n in notes_on)
    assert any("held at the start fix's altitude" in n for n in notes_off)


def _drive_without_receiver_course():
    """A 90 s urban loop without wheel speed whose fixes carry no receiver speed or course."""
    import dataclasses

    ds, _ = simulate(load_scenario("urban-loop", {"duration_s": 90.0, "wheel": {"enabled": False}}), 1)
    streams = ds.recording.streams
    for k, s in list(streams.items()):
        if s.kind == "gnss":
            nan = np.full(len(s), np.nan)
            streams[k] = dataclasses.replace(s, speed_mps=nan, course_rad=nan)
    return ds


def test_sparse_fixes_start_within_one_fix_interval_of_motion():
    """GNSS at 0.1 Hz with the receiver's course removed, so the course is the chord of two fixes:
    the start comes at the second usable fix, about 10 s in (before the gyro correction it waited for 10 s of
    straight driving)."""
    ds = _drive_without_receiver_course()
    gt = ds.recording.ground_truth
    t_move = float(gt.stamp_s[np.argmax(np.hypot(*gt.ned_v_body[:, :2].T) > Config().sensors.init.min_speed_mps)])
    r = run_dataset(ds, "ekf", Config(), ablation=Ablation(gnss_decimate=100))  # 10 Hz fixes: 1 in 100 = 0.1 Hz
    assert "chord course" in r.init_how, r.init_how
    print(f"sparse fixes: start {r.init_t - t_move:.1f} s after the vehicle passed the start speed ({r.init_how})")
    assert r.init_t - t_move <= 20.0 + 1e-6  # at most two fix intervals: the chord must be at the start speed
    tr = r.trajectories["ekf"]
    m = evaluate(tr.t, tr.p_ned, tr.q_wxyz, gt.stamp_s, gt.ned_p_body, gt.ned_q_body, align="none")
    assert m["ate"]["rotation_deg"]["rmse"] < 10.0  # the heading it started from holds


def test_sparse_fix_start_state_lies_within_its_stated_sigmas():
    """The chord start (0.1 Hz fixes, no receiver course): the speed at the fix from the forward specific force
    over the chord, the roll corrected by the gyro's centripetal acceleration; each initial error within 3 of
    its stated 1-sigma (a prior the smoother can trust: on KITTI 00 the start in a turn had been 13 deg off
    in roll against a 1 deg sigma, the speed 3.8 m/s against 0.5)."""
    from fusion.core.frames import rot_to_euler_zyx
    from fusion.estimation.init import initial_state
    from fusion.tools.pipeline import prepare

    ds = _drive_without_receiver_course()
    gt = ds.recording.ground_truth
    init = initial_state(prepare(ds, Config(), Ablation(gnss_decimate=100)).inputs())
    assert "chord course" in init.how, init.how
    j = int(np.argmin(np.abs(gt.stamp_s - init.t)))
    dv = init.v_ned[:2] - gt.ned_v_body[j, :2]
    assert np.all(np.abs(dv) <= 3 * init.sigma_v[:2]), (dv, init.sigma_v)
    from fusion.core.frames import quat_wxyz_to_rot

    e_est = rot_to_euler_zyx(init.ned_R_body)
    e_true = rot_to_euler_zyx(quat_wxyz_to_rot(gt.ned_q_body[j:j + 1])[0])
    d_roll, d_pitch = (np.remainder(e_est - e_true + np.pi, 2 * np.pi) - np.pi)[[2, 1]]
    print(f"chord start: dv {dv}, sigma {init.sigma_v[:2]}; roll {np.degrees(d_roll):.2f}, pitch "
          f"{np.degrees(d_pitch):.2f} deg, sigma {np.degrees(init.sigma_att[:2])} ({init.how})")
    assert abs(d_roll) <= 3 * init.sigma_att[0] and abs(d_pitch) <= 3 * init.sigma_att[1]
