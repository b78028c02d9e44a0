"""The time-ordered fixed-lag solver (``graph.fixed_lag_solver: ordered``, fusion/estimation/graph/fixedlag.py)
against GTSAM's IncrementalFixedLagSmoother: the same estimates on a linear chain, the same accuracy on a
simulated drive (wheel speed and its calibration chains, late fixes)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from fusion.config import Config
from fusion.estimation.graph.fixedlag import OrderedFixedLag
from fusion.sim.config import load_scenario
from fusion.sim.simulate import simulate
from fusion.tools.pipeline import dataset_datum, dataset_records, replay
from fusion.estimation.session import open_session
from fusion.core.metrics import evaluate


def _with_graph(cfg: Config, **update) -> Config:
    return cfg.model_copy(update={"graph": cfg.graph.model_copy(update=update)})


def _solver(cfg: Config, name: str) -> Config:
    return _with_graph(cfg, fixed_lag_solver=name)


def _ordered(cfg: Config) -> Config:
    return _solver(cfg, "ordered")


def test_ordered_fixed_lag_equals_gtsam_smoother_on_a_linear_chain():
    """A constant-velocity chain (position, velocity per step) with noisy positions, a 2 s window at 10 Hz:
    linear and Gaussian, so both marginalise exactly and the newest state's estimate and marginal covariance
    after every update agree to 1e-9 (the window's other states too), with keys leaving at every step."""
    rng = np.random.default_rng(3)
    dt, lag = 0.1, 2.0
    params = gtsam.ISAM2Params()
    a, b = OrderedFixedLag(lag, params), gtsam.IncrementalFixedLagSmoother(lag, gtsam.ISAM2Params())
    prior = gtsam.noiseModel.Isotropic.Sigma(2, 10.0)
    meas = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.5, 1e3]))
    proc = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.05, 0.3]))
    F = np.array([[1.0, dt], [0.0, 1.0]])
    x = np.zeros(2)
    for k in range(80):
        x = F @ x + rng.normal(0.0, [0.05, 0.3])
        g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if k == 0:
            g.add(gtsam.PriorFactorVector(X(0), np.zeros(2), prior))
        else:  # x_k - F x_{k-1} = 0, as a linear factor (exact whatever the linearisation point)
            g.add(gtsam.LinearContainerFactor(gtsam.JacobianFactor(X(k - 1), -F / [[0.05], [0.3]], X(k),
                                                                   np.diag([1 / 0.05, 1 / 0.3]), np.zeros(2),
                                                                   gtsam.noiseModel.Unit.Create(2)),
                                              _zeros(k)))
        g.add(gtsam.PriorFactorVector(X(k), np.array([x[0] + rng.normal(0.0, 0.5), 0.0]), meas))
        v.insert(X(k), np.zeros(2))
        stamps = {X(k): k * dt}
        a.update(g, v, stamps)
        ts = gtsam.FixedLagSmootherKeyTimestampMap()
        ts.insert((X(k), k * dt))
        b.update(g, v, ts)
        assert np.allclose(a.calculateEstimateVector(X(k)), b.calculateEstimateVector(X(k)), atol=1e-9)
        assert np.allclose(a.marginalCovariance(X(k)), b.marginalCovariance(X(k)), atol=1e-9)
        if k >= 25:  # the window's oldest state (about to leave) too
            j = k - 19
            assert np.allclose(a.calculateEstimateVector(X(j)), b.calculateEstimateVector(X(j)), atol=1e-9)
    assert len(a.stamps) <= round(lag / dt) + 2  # bounded: the older keys have left (one may wait an update)
    assert a.ordered_passes > 0  # (the path that re-orders the window ran too)


def _zeros(k: int) -> gtsam.Values:
    v = gtsam.Values()
    v.insert(X(k - 1), np.zeros(2))
    v.insert(X(k), np.zeros(2))
    return v


def _ate(tr, gt) -> float:
    return evaluate(tr.t, tr.p_ned, tr.q_wxyz, gt.stamp_s, gt.ned_p_body, gt.ned_q_body,
                    align="se3")["ate"]["horizontal"]["rmse"]


@pytest.mark.parametrize("late", [False, True])
def test_ordered_fixed_lag_is_as_accurate_as_gtsam_smoother_on_a_drive(late):
    """60 s urban loop with wheel speed (its scale and the mount: calibration chains whose variables the
    window marginalises too) and, in one case, every second fix 300 ms late: no recovery, every keyframe
    smoothed, and the smoothed and filtered ATE within 3 % of GTSAM's smoother."""
    ds, _ = simulate(load_scenario("urban-loop", {"duration_s": 60.0}), 4)
    gt = ds.recording.ground_truth
    recs = list(dataset_records(ds))
    if late:
        n, keyed = 0, []
        for i, r in enumerate(recs):
            t = r.stamp_s
            if type(r).__name__ == "GnssFix":
                t += 0.3 if n % 2 == 0 else 0.0
                n += 1
            keyed.append((t, i, r))
        recs = [r for _, _, r in sorted(keyed)]
    out = {}
    for name, cfg in (("gtsam", _solver(Config(), "gtsam")), ("ordered", _ordered(Config()))):
        r = replay(recs, open_session("fixed-lag", cfg, ds, datum=dataset_datum(ds, cfg)))
        assert r.timing["recoveries"] == 0, r.notes
        out[name] = r
    a, b = out["ordered"], out["gtsam"]
    assert len(a.trajectories["smoothed"].t) == len(b.trajectories["smoothed"].t)
    for key in ("smoothed", "filtered"):
        ea, eb = _ate(a.trajectories[key], gt), _ate(b.trajectories[key], gt)
        assert ea <= 1.03 * eb, (key, ea, eb)


def test_ordered_fixed_lag_keeps_time_order_without_whole_window_passes():
    """A linear chain with four variables a step (as a keyframe's pose, velocity, bias and mount), a 2 s window
    at 10 Hz, nothing relinearised: each plain update orders the newest timestamps' keys by time, so the oldest
    keys stay leaves and no ordered pass is needed after the start (2 in the 50 updates after it with GTSAM's
    default order, the new keys last); the estimates and marginals equal GTSAM's smoother's to 1e-9."""
    rng = np.random.default_rng(5)
    dt, lag, n = 0.1, 2.0, 4
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(1e9)  # (linear: nothing older is ever relinearised)
    a, b = OrderedFixedLag(lag, params), gtsam.IncrementalFixedLagSmoother(lag, params)
    unit = gtsam.noiseModel.Unit.Create(1)
    keys = [gtsam.symbol(c, 0) for c in "pvbm"]
    passes_at_start = None
    for k in range(80):
        g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        now = [gtsam.symbol(c, k) for c in "pvbm"]
        for i, key in enumerate(now):
            v.insert(key, np.zeros(1))
            # each variable: a random walk from the previous step's (and a weak tie to its neighbour), and a
            # noisy observation: linear and Gaussian, so both smoothers marginalise exactly
            if k == 0:
                g.add(gtsam.PriorFactorVector(key, np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, 10.0)))
            else:
                g.add(gtsam.LinearContainerFactor(
                    gtsam.JacobianFactor(keys[i], -np.eye(1) / 0.1, key, np.eye(1) / 0.1, np.zeros(1), unit),
                    _zeros_at([keys[i], key])))
            if i:
                g.add(gtsam.LinearContainerFactor(
                    gtsam.JacobianFactor(now[i - 1], -np.eye(1), key, np.eye(1), np.zeros(1), unit),
                    _zeros_at([now[i - 1], key])))
            g.add(gtsam.PriorFactorVector(key, np.array([rng.normal(0.0, 0.5)]), gtsam.noiseModel.Isotropic.Sigma(1, 0.5)))
        stamps = {key: k * dt for key in now}
        a.update(g, v, stamps)
        ts = gtsam.FixedLagSmootherKeyTimestampMap()
        for key in now:
            ts.insert((key, k * dt))
        b.update(g, v, ts)
        for key in now:
            assert np.allclose(a.calculateEstimateVector(key), b.calculateEstimateVector(key), atol=1e-9)
            assert np.allclose(a.marginalCovariance(key), b.marginalCovariance(key), atol=1e-9)
        keys = now
        if k == 30:
            passes_at_start = a.ordered_passes
    assert len(a.stamps) <= n * (round(lag / dt) + 2)  # bounded: the older keys have left
    assert a.ordered_passes == passes_at_start  # (none after the start: the tree stayed in time order)


def _zeros_at(keys) -> gtsam.Values:
    v = gtsam.Values()
    for key in keys:
        v.insert(key, np.zeros(1))
    return v


def test_fixed_lag_smoothed_estimates_are_the_full_back_substitution():
    """A keyframe's smoothed estimate as it leaves the window is the window's full back-substitution: the same
    whatever ``graph.wildfire_threshold`` truncates iSAM2's own to (1 against 1e-9 on a 60 s simulated drive:
    equal to 1e-9 m; they differed by up to 0.88 m when each keyframe's estimate was iSAM2's)."""
    ds, _ = simulate(load_scenario("urban-loop", {"duration_s": 60.0}), 4)
    recs = list(dataset_records(ds))
    out = {}
    for wf in (1.0, 1e-9):
        cfg = _with_graph(Config(), wildfire_threshold=wf)
        out[wf] = replay(recs, open_session("fixed-lag", cfg, ds, datum=dataset_datum(ds, cfg))).trajectories
    for key in ("smoothed", "filtered"):
        a, b = out[1.0][key], out[1e-9][key]
        assert len(a.t) == len(b.t) > 500
        assert np.abs(a.p_ned - b.p_ned).max() <= 1e-9, key


def test_work_ahead_leaves_every_output_as_it_is():
    """A fixed-lag session asked to work ahead after every record (what the service does between frames)
    gives the same estimates, covariances included, bit for bit; each smoothed covariance was taken ahead."""
    ds, _ = simulate(load_scenario("urban-loop", {"duration_s": 30.0}), 4)
    recs = list(dataset_records(ds))
    cfg = Config()
    runs, took = [], 0
    for ahead in (False, True):
        s = open_session("fixed-lag", cfg, ds, datum=dataset_datum(ds, cfg))
        ests = []
        for r in recs:
            ests += s.push(r)
            if ahead:
                took += s.work_ahead()
        runs.append([(e.t, str(e.kind), e.doc_state.tobytes(), None if e.doc_cov is None else e.doc_cov.tobytes())
                      for e in ests])
    assert runs[0] == runs[1]
    smoothed_cov = sum(1 for e in runs[0] if e[1] != "filtered" and e[3] is not None)
    assert smoothed_cov >= 10
    assert took == smoothed_cov  # (pushed a record at a time, every one was taken ahead, and used)


@pytest.mark.parametrize("mode", ["fixed-lag", "online"])
def test_a_fix_older_than_the_window_is_refused_not_a_failure(mode):
    """A fix that arrives when its keyframe has left the window (10 s late with a 5 s lag, beyond the reorder
    window): refused as ``late_beyond_window``, one at a keyframe's time and one between keyframes. It used to
    put a factor on a marginalised variable, fail the update and re-anchor the smoother (QR from then on)."""
    from dataclasses import replace

    ds, _ = simulate(load_scenario("urban-loop", {"duration_s": 30.0}), 4)
    recs = list(dataset_records(ds))
    cfg = Config()
    s = open_session(mode, cfg, ds, datum=dataset_datum(ds, cfg))
    for r in recs:
        s.push(r)
    sm = s.smoother
    t_end = recs[-1].stamp_s
    k = max(j for j, t in enumerate(sm.kf_t) if t < t_end - 10.0 and j in sm.kf_est)
    fixes = [r for r in recs if type(r).__name__ == "GnssFix"]
    # (at a keyframe within its 1 ms match, not at its own fix's time: the reorder buffer drops a duplicate;
    # each a fix of about that time, and two different ones: a repeated position is refused as frozen)
    for t, near in ((sm.kf_t[k] + 5e-4, sm.kf_t[k]), (0.5 * (sm.kf_t[k] + sm.kf_t[k + 1]), sm.kf_t[k + 1])):
        s.push(replace(min(fixes, key=lambda f: abs(f.stamp_s - near)), stamp_s=t))
    res = s.finish()
    assert res.timing["recoveries"] == 0, res.notes
    late = [u for u in res.updates if u.reason == "late_beyond_window"]
    assert len(late) == 2 and sm.stats.late == 2
