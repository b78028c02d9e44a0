"""The fault table (docs/faults.md): each fault's bound, on a shared 45 s simulated urban loop, for the EKF
and isam2 (smoothed and filtered), against the simulator's truth; the per-sensor health API; the gate
re-open rule; the unit checks at load; comma2k19 with GNSS cut for 20 s."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from fusion.config import Config
from fusion.estimation.inputs import Ablation
from fusion.estimation.reopen import GnssReopen
from fusion.estimation.result import SensorState
from fusion.estimation.session.health import HealthMonitor
from fusion.sim.config import load_scenario
from fusion.sim.simulate import simulate
from fusion.tools.pipeline import run_dataset

DUR, T0 = 45.0, 18.0  # drive length; every fault starts at T0 (the estimators start at about 9.5 s)
ESTIMATORS = ("ekf", "isam2")
_CACHE: dict = {}


def _drive(name: str, faults: list, ablation: Ablation = Ablation()):
    """(dataset, {estimator: RunResult}) of the shared drive with ``faults`` (cached per name)."""
    if name not in _CACHE:
        ds, _ = simulate(load_scenario("urban-loop", {"duration_s": DUR, "faults": faults}), 1)
        _CACHE[name] = ds, {e: run_dataset(ds, e, Config(), ablation=ablation) for e in ESTIMATORS}
    return _CACHE[name]


def _ate(runs) -> dict[str, float]:
    return {k: v["ate"]["rmse"] for r in runs.values() for k, v in r.metrics.items()}


def _max_z(r, gt, t_from: float) -> dict[str, float]:
    """Largest horizontal error (against the truth, no alignment) in 1-sigmas (larger axis) from ``t_from``."""
    out = {}
    for k, tr in r.trajectories.items():
        if tr.doc_cov is None:
            continue
        m = tr.t >= t_from
        e = np.hypot(*[tr.p_ned[m, i] - np.interp(tr.t[m], gt.stamp_s, gt.ned_p_body[:, i]) for i in (0, 1)])
        s = np.sqrt(np.maximum(tr.doc_cov[m, 0, 0], tr.doc_cov[m, 1, 1]))
        out[k] = float(np.max(e / s))
    return out


def _excluded_at(r, sensor: str, t_from: float) -> float:
    ev = [h.t for h in r.health if h.t >= t_from and any(x.startswith(f"{sensor} EXCLUDED") for x in h.events)]
    return ev[0] if ev else math.inf


def test_gnss_jump_of_1_km_for_5_s_is_refused_by_every_estimator():
    _, clean = _drive("clean", [])
    ds, runs = _drive("jump", [{"kind": "gnss_jump", "t0_s": T0, "t1_s": T0 + 5, "offset_ned_m": [1000, 0, 0]}])
    gt = ds.recording.ground_truth
    t_data0 = float(ds.recording.first("imu").stamp_s[0])
    # the best any estimator can do with the jumped fixes is to drop them: the same drive with those 5 s cut
    _, cut = _drive("cut", [], Ablation(gnss_outages=((T0 - t_data0, T0 - t_data0 + 5.0),)))
    a_cut, a1 = _ate(cut), _ate(runs)
    for k in a1:  # the refused fixes cost no more than a 5 s GNSS outage (docs/faults.md)
        assert a1[k] <= 1.10 * a_cut[k], (k, a1[k], a_cut[k], _ate(clean)[k])
    for e, r in runs.items():  # no further from the truth, in sigmas, than 3 or the clean run (its own spread)
        z0 = _max_z(clean[e], gt, T0 - 5)
        for k, z in _max_z(r, gt, T0 - 5).items():
            assert z <= max(3.0, 1.05 * z0[k]), (e, k, z, z0[k])
        refused = [u for u in r.updates if u.sensor == "gnss" and T0 <= u.t < T0 + 5 and not u.accepted]
        assert len(refused) >= 45, e  # every jumped fix (10 Hz) refused, none re-opened to


def test_gnss_freeze_is_excluded_within_3_s_and_readmitted():
    _, clean = _drive("clean", [])
    ds, runs = _drive("freeze", [{"kind": "gnss_freeze", "t0_s": T0, "t1_s": T0 + 15}])
    a0, a1 = _ate(clean), _ate(runs)
    for e, r in runs.items():
        t_ex = _excluded_at(r, "gnss0", T0)
        assert t_ex - T0 <= 3.0, (e, t_ex)
        back = [h.t for h in r.health if any(x.startswith("gnss0 re-admitted") for x in h.events)]
        assert back and T0 + 15 <= back[0] <= T0 + 16, (e, back)
        assert not [u for u in r.updates if u.sensor == "gnss" and t_ex <= u.t < T0 + 15 and u.accepted]
    for k in a1:  # a 15 s outage in effect: bounded, not within 20 % of clean (docs/faults.md)
        assert a1[k] <= 2.5 * a0[k], (k, a1[k], a0[k])


def test_gnss_static_hold_is_applied_at_rest_and_frozen_once_the_wheel_has_moved():
    """A receiver's static hold repeats its position at a standstill: applied. Once the wheel speeds integrate
    more than ``health.gnss_hold_distance_m`` (0.2 m) since that position was first reported, a repeat is
    frozen though the speed (1 m/s here) is far below ``health.moving_speed_mps`` (2 m/s)."""
    cfg = Config().health
    rng = np.random.default_rng(0)
    mon = HealthMonitor(cfg, True, ("wheel0",))
    ne = (12.5, -3.25)
    refused, t_go = [], 20.0
    for k in range(int(23.0 / 0.02)):
        t = 0.02 * k
        v = max(t - t_go, 0.0) * 1.0  # at rest, then 1 m/s^2
        mon.wheel_odometer(t, round((v + 0.02 * rng.standard_normal()) / 0.01) * 0.01)  # noise and CAN steps
        if k % 5 == 0 and t > 0:  # 10 Hz: the same position from t = 0.1 s on
            if mon.check_gnss(t, ne, math.nan, v):
                refused.append(t)
    moved_at = t_go + math.sqrt(2 * cfg.gnss_hold_distance_m / 1.0)  # 0.2 m at 1 m/s^2: 0.63 s after the start
    assert refused and moved_at - 0.05 <= refused[0] <= moved_at + 0.15, (refused[:1], moved_at)
    assert np.allclose(refused, np.arange(refused[0], 22.95, 0.1))  # every repeat from then
    ex = [t for t, name, state, _ in mon.event_log if name == "gnss0" and state == SensorState.EXCLUDED]
    assert len(ex) == 1 and abs(ex[0] - (refused[0] + cfg.gnss_frozen_s)) <= 0.11, (ex, refused[0])
    assert "after the wheel moved" in mon.sensor_status("gnss0").reason
    assert mon.check_gnss(23.0, (14.0, -3.0), math.nan, 3.0) == "" and not mon.excluded("gnss0")  # a new position
    # without a current wheel speed only the speed counts: the same repeats at 1 m/s are applied
    mon = HealthMonitor(cfg, True, ())
    assert all(mon.check_gnss(0.1 * k, ne, math.nan, 1.0) == "" for k in range(1, 50))


def test_gnss_freeze_from_a_standstill_refuses_the_repeats_once_the_car_moves():
    """The freeze begins at a traffic-light stop (urban loop, seed 1: standing 65.8-79.5 s): the repeats at rest
    are applied, none after the car has moved 0.3 m (the speed is then about 1 m/s, below
    ``health.moving_speed_mps``); EXCLUDED within 3 s of the car moving 0.1 m (detectable: a freeze at rest
    is a static hold until the car moves). EKF session (the screening is the sessions' shared base)."""
    t_f0, t_f1 = 70.0, 92.0
    ds, _ = simulate(load_scenario("urban-loop", {"duration_s": 95.0, "faults": [
        {"kind": "gnss_freeze", "t0_s": t_f0, "t1_s": t_f1}]}), 1)
    gt = ds.recording.ground_truth
    r = run_dataset(ds, "ekf", Config())
    k0 = int(np.searchsorted(gt.stamp_s, t_f0))
    moved = np.hypot(*(gt.ned_p_body[k0:, :2] - gt.ned_p_body[k0, :2]).T)
    t_01, t_03 = (float(gt.stamp_s[k0 + int(np.argmax(moved > d))]) for d in (0.1, 0.3))
    assert 78.0 < t_01 < t_03 < 82.0, (t_01, t_03)  # the car leaves the stop
    fixes = [u for u in r.updates if u.sensor == "gnss" and t_f0 <= u.t < t_f1]
    assert sum(u.accepted for u in fixes if u.t < t_01 - 0.5) >= 50  # the static hold at rest: applied
    assert not [u.t for u in fixes if u.accepted and u.t >= t_03]
    t_ex = _excluded_at(r, "gnss0", t_f0)
    assert t_ex - t_01 <= 3.0, (t_ex, t_01)


def test_wheel_stuck_at_a_stop_is_excluded_as_the_gnss_speed_rises_above_half_a_metre_per_second():
    """A wheel speed stuck at zero through a stop: applied at rest (the GNSS's Doppler speed is its noise,
    0.05 m/s), refused once the Doppler speed exceeds ``health.wheel_stuck_gnss_mps`` (0.5 m/s: the car at
    1 m/s^2 pulls away, far below ``health.moving_speed_mps``) and EXCLUDED ``health.wheel_exclude_s`` later."""
    cfg = Config().health
    rng = np.random.default_rng(1)
    mon = HealthMonitor(cfg, True, ("wheel0",))
    refused, t_go = [], 10.0
    for k in range(1, int(13.0 / 0.02)):
        t = 0.02 * k
        v = max(t - t_go, 0.0)
        if k % 5 == 0:  # 10 Hz fixes, their Doppler speed, a changing position
            mon.gnss_verdict(t, True)
            mon.check_gnss(t, (v * v / 2 + 0.3 * rng.standard_normal(), 0.0), abs(v + 0.05 * rng.standard_normal()), v)
        if mon.check_wheel("wheel0", t, 0.0, mon.reference_speed(t, v)):
            refused.append(t)
    assert refused and t_go + 0.35 <= refused[0] <= t_go + 0.75, refused[:1]  # 0.5 m/s +- 3 x its noise, + 0.1 s
    ex = [t for t, name, state, _ in mon.event_log if name == "wheel0" and state == SensorState.EXCLUDED]
    assert len(ex) == 1 and abs(ex[0] - refused[0] - cfg.wheel_exclude_s) <= 0.03, (ex, refused[0])
    assert "stuck at 0" in mon.sensor_status("wheel0").reason


def test_wheel_stuck_at_zero_is_excluded_within_2_s():
    _, nowheel = _drive("no wheel", [], Ablation(no_wheel=True))
    ds, runs = _drive("stuck", [{"kind": "wheel_stuck", "t0_s": T0, "t1_s": T0 + 20}])
    a0, a1 = _ate(nowheel), _ate(runs)
    for k in a1:
        assert a1[k] <= 1.10 * a0[k], (k, a1[k], a0[k])
    for e, r in runs.items():
        assert _excluded_at(r, "wheel0", T0) - T0 <= 2.0, e
        applied = [u for u in r.updates if u.sensor == "wheel" and T0 <= u.t < T0 + 20 and u.accepted]
        assert not applied, e  # a zero while moving is never applied, not even before the exclusion
        rows = [h for h in r.health if T0 + 2 <= h.t < T0 + 20]
        assert rows and all("wheel0" in [s.name for s in h.sensors if s.state == SensorState.EXCLUDED] for h in rows)


def _max_err(r, gt, t_from: float) -> dict[str, float]:
    out = {}
    for k, tr in r.trajectories.items():
        m = tr.t >= t_from
        out[k] = float(np.max(np.hypot(*[tr.p_ned[m, i] - np.interp(tr.t[m], gt.stamp_s, gt.ned_p_body[:, i])
                                         for i in (0, 1)])))
    return out


def test_wheel_slip_and_a_gnss_clock_jump_stay_bounded():
    """A +30 % wheel slip for 6 s is excluded within 2 s; a 0.2 s forward jump of the GNSS clock (an
    along-track offset no estimator can see) moves no estimate further from the truth than the clean run's
    largest error plus 0.2 s at the largest speed plus 1 m (about one GNSS sigma: the offset's transient)."""
    ds0, clean = _drive("clean", [])
    ds, runs = _drive("slip+clock", [{"kind": "wheel_slip", "t0_s": T0, "t1_s": T0 + 6, "slip_ratio": 0.3},
                                     {"kind": "clock_jump", "t0_s": T0 + 10, "t1_s": DUR, "sensor": "gnss0",
                                      "clock_s": 0.2}])
    gt = ds.recording.ground_truth
    vmax = float(np.max(np.hypot(gt.ned_v_body[:, 0], gt.ned_v_body[:, 1])))
    for e, r in runs.items():
        assert _excluded_at(r, "wheel0", T0) - T0 <= 2.0, e
        assert [h for h in r.health if any(x.startswith("wheel0 re-admitted") for x in h.events)], e
        e0 = _max_err(clean[e], gt, T0)
        for k, err in _max_err(r, gt, T0).items():
            assert err <= e0[k] + 0.2 * vmax + 1.0, (e, k, err, e0[k])


def test_a_wheel_clock_offset_of_0_1_s_stays_bounded():
    """The wheel speed 0.1 s late for the whole drive (a CAN latency no check sees: the speed stays consistent
    with the GNSS within its tolerance): no estimate's horizontal ATE above 2x the clean run's, none further
    from the truth than the clean run's largest error plus 0.1 s at the largest acceleration over the drive
    (the along-track error the offset makes) plus 1 m."""
    ds0, clean = _drive("clean", [])
    ds, runs = _drive("wheel clock", [{"kind": "clock_offset", "t0_s": 0, "t1_s": DUR, "sensor": "wheel0",
                                       "clock_s": 0.1}])
    gt = ds.recording.ground_truth
    dv = np.diff(np.hypot(gt.ned_v_body[:, 0], gt.ned_v_body[:, 1])) / np.diff(gt.stamp_s)
    amax = float(np.max(np.abs(dv)))
    a0, a1 = _ate(clean), _ate(runs)
    print("wheel clock offset 0.1 s, ATE:", {k: f"{a1[k]:.3f} ({a1[k] / a0[k]:.2f}x)" for k in a1})
    for e, r in runs.items():
        e0 = _max_err(clean[e], gt, T0)
        for k, err in _max_err(r, gt, T0).items():
            assert err <= e0[k] + 0.1 * amax + 1.0, (e, k, err, e0[k])
    for k in a1:
        assert a1[k] <= 2.0 * a0[k], (k, a1[k], a0[k])


def test_vo_loss_leaves_no_frames_and_the_vo_gap_shows_in_the_health():
    """vo_loss: the simulated camera has no frame inside the fault (before and after it, the usual rate); the
    health monitor shows the VO SUSPECT with the gap for health.gap_hold_s after it."""
    scen = load_scenario("urban-loop", {"duration_s": 20.0, "camera": {"enabled": True},
                                        "faults": [{"kind": "vo_loss", "t0_s": 8.0, "t1_s": 11.0}]})
    ds, _ = simulate(scen, 0)
    t = ds.recording.streams["cam0"].stamp_s
    assert not np.any((t >= 8.0) & (t < 11.0)) and np.any(t < 8.0) and np.any(t >= 11.0)
    assert any(lab.kind == "fault:vo_loss" for lab in ds.meta.labels)
    cfg = Config().health
    mon = HealthMonitor(cfg, True, ("vo",))
    for x in t:
        mon.sensor_seen("vo", float(x))
        if 11.0 <= x < 11.0 + cfg.gap_hold_s:
            st = {s.name: s for s in mon.sensors_now(float(x))}
            assert st["vo"].state == SensorState.SUSPECT and "gap 3" in st["vo"].reason
    assert "vo" not in {s.name for s in mon.sensors_now(float(t[-1]))}


def test_imu_spike_is_held_and_costs_at_most_25_percent():
    """A 50 m/s^2 accelerometer spike for 0.05 s: the pre-processor's screening holds the five spiked samples
    (the IMU set's SpikeScreen), imu0 is SUSPECT with the spike as reason from the spike on for
    preprocess.imu.screen.hold_s (1 s), and every estimate's ATE stays within 1.25x the clean run's
    (docs/faults.md; without the screening isam2's smoothed ATE is 6.3x clean on this drive)."""
    _, clean = _drive("clean", [])
    ds, runs = _drive("spike", [{"kind": "imu_spike", "t0_s": T0, "t1_s": T0 + 0.05, "magnitude": 50}])
    a0, a1 = _ate(clean), _ate(runs)
    for k in a1:
        assert a1[k] <= 1.25 * a0[k], (k, a1[k], a0[k])
    for e, r in runs.items():
        def spike(h):
            return any(s.name == "imu0" and s.state == SensorState.SUSPECT and s.reason.startswith("spike")
                       for s in h.sensors)
        rows = [h for h in r.health if T0 - 0.02 <= h.t <= T0 + 0.9]  # (a row at the spike's sample: 18 s - 1e-9)
        assert rows and all(spike(h) for h in rows), e
        assert not any(spike(h) for h in r.health if h.t < T0 - 0.02 or h.t > T0 + 1.3), e
        assert any("imu0 SUSPECT: spike: accel x" in n and "held" in n for n in r.notes), e
        assert any("imu0 OK: no spike for 1 s (5 samples held)" in n for n in r.notes), e


def test_health_api_set_sensor_events_and_rows():
    mon = HealthMonitor(Config().health, True, ("wheel0",))
    assert mon.sensor_state("imu1") == SensorState.OK and not mon.excluded("imu1")
    assert mon.set_sensor("imu1", SensorState.EXCLUDED, "chi-square 41", 3.0)
    assert not mon.set_sensor("imu1", SensorState.EXCLUDED, "chi-square 41", 3.1)  # no change, no event
    h = mon.assess(3.2)
    assert h.events == ("imu1 EXCLUDED: chi-square 41",) and mon.excluded("imu1")
    assert [(s.name, s.state) for s in h.sensors] == [("imu1", SensorState.EXCLUDED)] and "imu1 excluded" in h.reasons
    mon.set_sensor("imu1", SensorState.OK, "consistent again", 5.0)
    h = mon.assess(5.1)
    assert h.events == ("imu1 re-admitted: consistent again",) and not h.sensors
    assert mon.assess(5.2).events == ()  # an event is in one record only
    for i in range(5):  # an accelerometer axis clipped: SUSPECT for 1 s, not excluded
        mon.check_imu("imu0", 6.0 + 0.01 * i, [25.0, 0.0, -9.8], [0.0, 0.0, 0.0])
    st = {s.name: s for s in mon.sensors_now(6.05)}
    assert st["imu0"].state == SensorState.SUSPECT and "clipped at 25" in st["imu0"].reason
    assert not mon.excluded("imu0") and "imu0" not in {s.name for s in mon.sensors_now(7.5)}


def test_gate_reopen_rule_refuses_a_jump_and_reopens_on_a_consistent_drift():
    ro = GnssReopen(max_rejections=3, consistent=3, k_sigma=3.0, v_err=2.0, a_err=0.5, t0=0.0)
    for k in range(3):  # a 1 km jump: consistent with itself, implausible for the dead-reckoned track
        assert not ro.decide(1.0 + 0.1 * k, 1000.0, 0.0, 1.0, 1.0, 1.0)
        ro.result(1.0 + 0.1 * k, False, 1000.0, 0.0, 1.0)
    assert not ro.decide(1.3, 1000.0, 0.0, 1.0, 1.0, 1.0)
    ro = GnssReopen(3, 3, 3.0, 2.0, 0.5, 0.0)
    for k in range(3):  # a filter 20 m off after a 20 s outage: plausible and consistent
        ro.result(20.0 + 0.1 * k, False, 20.0 + 0.05 * k, 0.0, 1.0)
    assert ro.decide(20.3, 20.2, 0.0, 1.0, 1.0, 1.0)
    assert not ro.decide(20.3, 35.0, 0.0, 1.0, 1.0, 1.0)  # inconsistent with the previous refused ones


def test_validate_names_an_accelerometer_declared_in_g_but_logged_in_m_s2(tmp_path):
    from fusion.tools.dataset import write_dataset

    ds, _ = _drive("clean", [])
    root = write_dataset(ds, tmp_path / "ds")
    meta = root / "dataset.yaml"
    text = meta.read_text()
    assert "accel_unit: m/s^2" in text
    meta.write_text(text.replace("accel_unit: m/s^2", "accel_unit: g", 1))  # the numbers stay m/s^2
    p = subprocess.run([sys.executable, "-m", "fusion.cli", "validate", str(root)], capture_output=True, text=True)
    assert p.returncode == 1
    assert "imu0.csv" in p.stderr and "declared in g" in p.stderr and "set accel_unit: m/s^2" in p.stderr


@pytest.mark.realdata
def test_comma2k19_with_gnss_cut_for_20_s():
    """comma2k19 Example_1 with GNSS cut 20-40 s: the causal estimates' horizontal drift over the cut (the error
    at its end minus at its start, against comma's reference): isam2-filtered and the EKF within 2 m, the issue's
    goal (docs/faults.md; measured 0.61 m and 1.53 m, the EKF with its learnt wheel-speed scale and gyro z bias,
    4.15 m without)."""
    from fusion.tools.convert import convert

    from conftest import shared

    ds, _ = convert("comma2k19", shared("comma2k19_example1"))
    gt = ds.recording.ground_truth
    t_imu = float(ds.recording.first("imu").stamp_s[0])
    bounds = {"ekf": 2.0, "filtered": 2.0}
    for est in ESTIMATORS:
        r = run_dataset(ds, est, Config(), ablation=Ablation(gnss_outages=((20.0, 40.0),)))
        for key, tr in r.trajectories.items():
            if key not in bounds:
                continue
            e = np.column_stack([tr.p_ned[:, i] - np.interp(tr.t, gt.stamp_s, gt.ned_p_body[:, i]) for i in (0, 1)])
            i0, i1 = np.searchsorted(tr.t, t_imu + 20.0), np.searchsorted(tr.t, t_imu + 40.0) - 1
            drift = float(np.hypot(*(e[i1] - e[i0])))
            assert drift <= bounds[key], (est, key, drift)
