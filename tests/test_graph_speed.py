"""The speed cuts of the graph session (docs/benchmarks.md, graph_speed) keep their results: the wheel-speed
slope of the IMU fallback against an independent least-squares fit, in and out of order, and the fixed-lag
keyframes leaving the window (found from a cursor) against the window's definition."""

from __future__ import annotations

import math

import numpy as np

from fusion.config import Config, ImuRedundancyConfig
from fusion.estimation.graph.smoother import GraphSmoother
from fusion.estimation.session.imus import ImuSet, ImuUnitSpec
from fusion.sim.config import load_scenario
from fusion.sim.simulate import simulate
from fusion.tools.pipeline import run_dataset


def _fit(ts, vs) -> float:
    return float(np.polyfit(np.asarray(ts) - ts[0], vs, 1)[0])


def test_wheel_slope_is_the_least_squares_slope_of_the_last_half_second():
    rng = np.random.default_rng(3)
    imus = ImuSet([ImuUnitSpec("imu0")], ImuRedundancyConfig())
    ts = np.cumsum(rng.uniform(0.008, 0.016, 300))  # more than the 200 samples kept
    vs = 12.0 + 0.8 * ts + rng.normal(0, 0.05, len(ts))
    for t, v in zip(ts, vs):
        imus.wheel_speed(float(t), float(v))
    for t in (ts[-1], ts[-1] - 0.3, ts[-1] + 0.2):
        keep = (ts >= t - 0.5) & (ts <= t + 1e-9) & (np.arange(len(ts)) >= len(ts) - 200)
        assert math.isclose(imus._wheel_slope(float(t)), _fit(ts[keep], vs[keep]), rel_tol=1e-9)
    assert math.isnan(imus._wheel_slope(float(ts[-1]) + 0.49))  # fewer than 3 samples in the span
    # a sample out of order: the scan of every kept sample, the same answer
    imus.wheel_speed(float(ts[-1] - 0.25), 40.0)
    assert not imus._wheel_sorted
    t = float(ts[-1])
    keep = (ts >= t - 0.5) & (np.arange(len(ts)) >= len(ts) - 199)
    tt, vv = np.r_[ts[keep], t - 0.25], np.r_[vs[keep], 40.0]
    assert math.isclose(imus._wheel_slope(t), _fit(tt, vv), rel_tol=1e-9)


def test_fixed_lag_keyframes_leave_in_order_once_older_than_the_window():
    ds, _ = simulate(load_scenario("urban-loop", {"duration_s": 30.0}), 4)
    seen: list[GraphSmoother] = []
    orig = GraphSmoother.__init__

    def keep(self, *a, **k):
        orig(self, *a, **k)
        seen.append(self)

    GraphSmoother.__init__ = keep
    try:
        r = run_dataset(ds, "fixed-lag", Config())
    finally:
        GraphSmoother.__init__ = orig
    sm = seen[-1]
    lag = Config().graph.lag_s
    newest = sm.kf_t[-1]
    assert sm.left_order == sorted(sm.left_order) and len(set(sm.left_order)) == len(sm.left_order)
    left = set(sm.left_order)
    # every keyframe older than the window at the last update has left, none inside it
    assert {k for k in sm.kf_est if sm.kf_t[k] < newest - lag - 0.2} <= left
    assert all(sm.kf_t[k] < newest - lag + 1e-9 for k in left)
    assert len(left) > 100  # (about 15 s of the 30 s at ~10 keyframes a second after the start and the window)
    assert r.trajectories["smoothed"].t.size == len(sm.kf_est)
