"""The EKF's learnt wheel-speed scale and gyro z bias (fusion/estimation/ekf_learn.py): against the simulator's
truth on a highway drive with a GNSS outage, and the scalar filter's rules on hand-made input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fusion.config import Config, EkfConfig, WheelModelConfig
from fusion.estimation.ekf_learn import PAIR_MAX_S, EkfLearning
from fusion.estimation.inputs import Ablation
from fusion.sim.config import load_scenario
from fusion.sim.simulate import simulate
from fusion.tools.pipeline import run_dataset

GYRO_Z_BIAS = 1e-3  # [rad/s], the simulated gyro's static z bias (the default is 3e-4)
OUTAGE = (75.0, 95.0)  # GNSS cut [s from the first IMU sample]


@pytest.fixture(scope="module")
def highway():
    sc = load_scenario("highway", {"duration_s": 100.0, "imu": {"gyro_static_bias": [2e-4, -1e-4, GYRO_Z_BIAS]}})
    ds, _ = simulate(sc, 1)
    return ds, sc


def _drift(ds, cfg: Config):
    """The EKF's horizontal drift over the outage (error at its end minus at its start) and its run notes."""
    r = run_dataset(ds, "ekf", cfg, ablation=Ablation(gnss_outages=(OUTAGE,)))
    gt, tr = ds.recording.ground_truth, r.trajectories["ekf"]
    t0 = float(ds.recording.first("imu").stamp_s[0])
    e = np.column_stack([tr.p_ned[:, i] - np.interp(tr.t, gt.stamp_s, gt.ned_p_body[:, i]) for i in (0, 1)])
    i0, i1 = np.searchsorted(tr.t, t0 + OUTAGE[0]), np.searchsorted(tr.t, t0 + OUTAGE[1]) - 1
    return float(np.hypot(*(e[i1] - e[i0]))), r.notes


def test_the_learnt_scale_and_bias_match_the_simulation_and_cut_the_outage_drift(highway):
    """Highway, 30 m/s, wheel scale error +1 %, gyro z bias 1 mrad/s, GNSS cut for 20 s (600 m) after 75 s: the
    scale within 0.002 of 1/1.01 and the bias within 0.3 mrad/s of the truth (measured 0.9902 and 1.00 mrad/s);
    the drift over the cut at most 0.5x that without learning and at most 1.2 m (measured 0.88 against 2.37 m)."""
    ds, sc = highway
    off, _ = _drift(ds, Config.model_validate({"ekf": {"learn_wheel_scale": False, "learn_gyro_bias": False}}))
    on, notes = _drift(ds, Config())
    note = next(n for n in notes if n.startswith("EKF learnt"))
    scale = float(note.split("scale ")[1].split()[0])
    bias = float(note.split("gyro z bias ")[1].split()[0]) * 1e-3
    assert abs(scale - 1.0 / (1.0 + sc.wheel.scale_error)) <= 0.002, note
    assert abs(bias - GYRO_Z_BIAS) <= 3e-4, note
    assert on <= 0.5 * off and on <= 1.2, (on, off)


def _learner(**ekf) -> EkfLearning:
    return EkfLearning(EkfConfig(**ekf), WheelModelConfig())


def test_the_scale_filter_pairs_steady_fixes_once_and_skips_accelerations():
    """At steady 10 m/s with the wheel reading 2 % low, the scale converges to 1.02 and its sigma shrinks; each
    fix is paired once; a fix whose speed changed faster than wheel_scale_max_accel_mps2, a pair older than
    PAIR_MAX_S and a refused fix teach nothing; the speed used is scale x wheel, its sigma the unchanged inflation."""
    lr = _learner(learn_gyro_bias=False)
    lr.gnss(0.0, True, 10.0)
    for k in range(1, 41):
        t = 0.5 * k
        lr.gnss(t, True, 10.0)
        v, sigma = lr.wheel(t + 0.05, 9.8, 0.3)
        lr.wheel(t + 0.1, 9.8, 0.3)  # the same fix: not paired again
    assert lr.scale_updates == 40
    assert lr.scale == pytest.approx(10.0 / 9.8, abs=1e-3)
    assert math.sqrt(lr.var) < 0.005 and v == pytest.approx(lr.scale * 9.8)
    assert sigma == pytest.approx(math.hypot(0.1, 0.02 * lr.scale * 9.8))  # the inflation kept
    n = lr.scale_updates
    lr.gnss(20.5, True, 11.0)  # +1 m/s in 0.5 s: accelerating
    lr.wheel(20.55, 9.8, 0.3)
    lr.gnss(21.0, True, 11.0)  # steady again, but paired too late
    lr.wheel(21.0 + PAIR_MAX_S + 0.01, 9.8, 0.3)
    lr.gnss(21.5, False, 11.0)  # refused by the EKF
    lr.wheel(21.55, 9.8, 0.3)
    assert lr.scale_updates == n


def test_the_gyro_bias_is_a_running_mean_of_the_heading_corrections_while_aided_straight_and_moving():
    """Once the fixes have held the heading for gyro_bias_tau_s, each accepted correction moves the bias by
    -dpsi / (the time held, at most residual_bias_tau_s), within 3 x residual_gyro_bias_radps; nothing before,
    after the aiding lapses, below 2 m/s or in a turn; a gap between fixes starts the settling again."""
    lr = _learner(gyro_bias_tau_s=10.0, gyro_bias_aided_s=2.0, residual_gyro_bias_radps=1e-3, residual_bias_tau_s=100.0)
    for k in range(13):
        lr.gnss(float(k), True, math.nan)
    lr.correction(9.5, -0.001, 10.0, 0.0)  # held 9.5 s: still settling
    assert lr.bias == 0.0
    lr.correction(12.5, -0.001, 10.0, 0.0)  # held 12.5 s since the fix at 0
    assert lr.bias == pytest.approx(0.001 / 12.5)
    b = lr.bias
    lr.correction(12.6, -0.001, 1.0, 0.0)  # too slow
    lr.correction(12.7, -0.001, 10.0, 0.05)  # turning
    lr.correction(14.5, -0.001, 10.0, 0.0)  # 2.5 s after the last fix
    assert lr.bias == b
    for k in range(15, 200):
        lr.gnss(float(k), True, math.nan)
    lr.correction(199.5, -0.001, 10.0, 0.0)  # held 184.5 s since the fix at 15: the window is capped at 100 s
    assert lr.bias == pytest.approx(b + 0.001 / 100.0)
    lr.correction(199.6, -1.0, 10.0, 0.0)
    assert lr.bias == pytest.approx(3e-3)  # clamped
    g = lr.gyro(np.array([0.1, 0.2, 0.3]))
    assert g[2] == pytest.approx(0.3 - 3e-3) and g[0] == 0.1
