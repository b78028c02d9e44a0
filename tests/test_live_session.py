"""Live sessions (``open_session(..., live=True)``, the service's): the same estimates and the same written
result as an offline session, bit for bit and byte for byte, with state that does not grow with the drive."""

from __future__ import annotations

import filecmp
import json
from dataclasses import replace

import gtsam
import numpy as np
import pytest

import fusion.estimation.graph.smoother as G
from fusion.config import Config
from fusion.estimation.session import open_session
from fusion.sim.config import load_scenario
from fusion.sim.simulate import simulate
from fusion.tools.pipeline import dataset_datum, dataset_records


@pytest.fixture(scope="module")
def drive():
    """40 s of the urban loop with wheel speed (its calibration chains), every fifth fix 300 ms late, and one
    fix resent 10 s late (beyond the fixed-lag window, refused)."""
    ds, _ = simulate(load_scenario("urban-loop", {"duration_s": 40.0}), 5)
    recs, n = [], 0
    for r in dataset_records(ds):
        t = r.stamp_s
        if type(r).__name__ == "GnssFix":
            t += 0.3 if n % 5 == 0 else 0.0
            n += 1
        recs.append((t, len(recs), r))
    recs = [r for _, _, r in sorted(recs)]
    fixes = [r for r in recs if type(r).__name__ == "GnssFix"]
    late = replace(fixes[len(fixes) // 2], stamp_s=fixes[len(fixes) // 2].stamp_s + 0.05)
    recs.insert(next(i for i, r in enumerate(recs) if r.stamp_s > late.stamp_s + 10.0), late)
    return ds, recs


def _run(ds, recs, mode, live, cfg=None):
    cfg = cfg or Config()
    s = open_session(mode, cfg, ds, datum=dataset_datum(ds, cfg), live=live)
    ests = []
    for r in recs:
        ests += [(e.t, str(e.kind), e.doc_state.tobytes(), None if e.doc_cov is None else e.doc_cov.tobytes(),
                  e.health.state) for e in s.push(r)]
        s.work_ahead()
    return s, ests, s.finish()


def _without_timings(path):
    j = json.loads(path.read_text())
    j["timing"] = {k: v for k, v in j.get("timing", {}).items()
                   if not (k.endswith("_s") or "_ms_" in k or k == "realtime_factor")}
    return j


@pytest.mark.parametrize("mode", ["fixed-lag", "online", "ekf"])
def test_a_live_session_gives_the_same_estimates_and_result_files(drive, mode, tmp_path):
    ds, recs = drive
    runs = {live: _run(ds, recs, mode, live) for live in (False, True)}
    assert runs[True][1] == runs[False][1]  # every estimate, its covariance and health
    for live, (_, _, res) in runs.items():
        res.write(tmp_path / str(live), force=True)
    files = sorted(p.name for p in (tmp_path / "False").iterdir())
    assert files == sorted(p.name for p in (tmp_path / "True").iterdir())
    assert {"filtered.csv", "updates.csv", "health.csv"} <= set(files) or mode == "ekf"
    for name in files:
        a, b = tmp_path / "False" / name, tmp_path / "True" / name
        if name == "run.json":
            assert _without_timings(a) == _without_timings(b)
        else:
            assert filecmp.cmp(a, b, shallow=False), name
    for key, a in runs[False][2].trajectories.items():  # what the comparison reads of the covariance too
        b = runs[True][2].trajectories[key]
        assert (a.doc_cov is None) == (b.doc_cov is None), key
        if a.doc_cov is not None:
            i = np.arange(7)
            for part in (lambda c: c[:, i, i], lambda c: c[:, :2, :2]):
                assert np.array_equal(part(a.doc_cov), part(b.doc_cov), equal_nan=True), key
    if mode != "ekf":
        res = runs[True][2]
        assert res.timing["latency_ms_p99"] > 0 and res.timing["keyframes"] == runs[False][2].timing["keyframes"]
        assert any(u.reason == "late_beyond_window" for u in res.updates) == (mode in ("fixed-lag", "online"))


def test_a_live_fixed_lag_session_holds_the_window_only(drive):
    """After 40 s (a 5 s window, keyframes at 10 Hz): the smoother holds no more keyframe estimates than the
    window has keyframes, none that have left, and at most the factor records not yet solved; the session keeps
    the newest filtered estimate. Offline, the same session holds every keyframe."""
    ds, recs = drive
    live, _, res = _run(ds, recs, "fixed-lag", True)
    off, _, _ = _run(ds, recs, "fixed-lag", False)
    lag, n = Config().graph.lag_s, res.timing["keyframes"]
    sm = live.smoother
    assert n > 300 and len(off.smoother.kf_est) >= n - 1
    assert 0 < len(sm.kf_est) <= lag * 10 + 5 and not sm.left_window and not sm.left_order
    assert len(sm._kf_keys) == len(sm.kf_est) and len(sm.factor_log) <= 5 and len(live.filtered) == 1
    assert not live.gnss_predictions and len(res.trajectories["smoothed"].t) == len(res.trajectories["filtered"].t)
    # the wheel-speed samples (50 Hz) too, in every session: at most 1000 older than the last seconds
    n_wheel = len([r for r in recs if type(r).__name__ == "WheelSpeed"])
    assert len(sm.wheel_t) <= 1000 + 50 * (Config().graph.imu_history_s + 2) < n_wheel


def test_a_live_ekf_session_keeps_rows(drive):
    ds, recs = drive
    s, _, res = _run(ds, recs, "ekf", True)
    assert not s.rec_t and not s.rec_P and len(s._rows) == len(res.trajectories["ekf"].t) > 3000


def _fail_the_150th_update(monkeypatch) -> None:
    """Every smoother's 150th update raises GTSAM's error (a numerical failure: the smoother re-anchors)."""
    real = G.GraphSmoother._solve

    def flaky(self):
        self._calls = getattr(self, "_calls", 0) + 1
        if self._calls == 150:
            self.new_factors = gtsam.NonlinearFactorGraph()
            raise RuntimeError("Indeterminant linear system detected while working near variable x149")
        return real(self)

    monkeypatch.setattr(G.GraphSmoother, "_solve", flaky)


def test_a_live_session_after_a_re_anchor_gives_the_same_result(drive, monkeypatch):
    """A numerical failure at the 150th update re-anchors the smoother: the keyframes of the old window leave
    at once (the live session forgets them) and the new solver's leave later; the same estimates and
    trajectories as offline."""
    ds, recs = drive
    _fail_the_150th_update(monkeypatch)
    runs = {live: _run(ds, recs, "fixed-lag", live) for live in (False, True)}
    assert runs[True][2].timing["recoveries"] == runs[False][2].timing["recoveries"] == 1
    assert runs[True][1] == runs[False][1]
    for key in ("filtered", "smoothed"):
        a, b = runs[False][2].trajectories[key], runs[True][2].trajectories[key]
        assert a.t.tobytes() == b.t.tobytes() and a.p_ned.tobytes() == b.p_ned.tobytes()
        assert a.q_wxyz.tobytes() == b.q_wxyz.tobytes()


def _same(runs):
    """Live and offline: the same estimates, recoveries, update records and trajectories (bit for bit)."""
    (_, ea, ra), (_, eb, rb) = runs[False], runs[True]
    assert ea == eb
    assert ra.timing["recoveries"] == rb.timing["recoveries"] and ra.updates == rb.updates
    for key, a in ra.trajectories.items():
        b = rb.trajectories[key]
        for f in ("t", "p_ned", "q_wxyz", "v_ned"):
            assert getattr(a, f).tobytes() == getattr(b, f).tobytes(), (key, f)


def test_a_re_anchor_at_a_keyframe_already_estimated(drive, monkeypatch):
    """The update of a late fix (no new keyframe) fails: the smoother re-anchors at that keyframe, which the
    new solver makes again. It stays in the solver (a later fix attaches to it; it used to leave with the old
    window's, and a live session then forgot the new solver's first estimate: "no estimate for the previous
    keyframe"); live and offline agree."""
    ds, recs = drive
    real = G.GraphSmoother._solve

    def flaky(self):
        self._calls = getattr(self, "_calls", 0) + 1
        if self._calls > 150 and not self.new_stamps and not getattr(self, "_failed", False):
            self._failed = True
            self.new_factors = gtsam.NonlinearFactorGraph()
            raise RuntimeError("Indeterminant linear system detected (the update of a late fix)")
        return real(self)

    monkeypatch.setattr(G.GraphSmoother, "_solve", flaky)
    runs = {live: _run(ds, recs, "fixed-lag", live) for live in (False, True)}
    assert runs[False][2].timing["recoveries"] == 1 and not runs[True][0].stopped
    _same(runs)


def test_a_session_stopped_in_a_push_keeps_what_the_smoother_made(drive, monkeypatch):
    """An IMU gap makes one push close several keyframes, and from 20.15 s every update fails: the session
    stops inside that push, after the smoother made a filtered estimate that no push handed on. The live
    result has it, as the offline one does."""
    ds, recs = drive
    recs = [r for r in recs if not (type(r).__name__ == "ImuSample" and 20.0 < r.stamp_s < 20.35)]
    real = G.GraphSmoother._solve

    def failing(self):
        if self.t_last > 20.15 and self.new_stamps:
            self.new_factors = gtsam.NonlinearFactorGraph()
            raise RuntimeError("Indeterminant linear system detected")
        return real(self)

    monkeypatch.setattr(G.GraphSmoother, "_solve", failing)
    runs = {live: _run(ds, recs, "fixed-lag", live) for live in (False, True)}
    assert runs[False][0].stopped and runs[True][0].stopped
    _same(runs)
    assert runs[True][2].trajectories["filtered"].t[-1] > 20.05


def test_odometry_displacement_after_a_re_anchor_skips_the_old_solver(monkeypatch):
    """Twist displacements between keyframes k-2 and k-1 (skid-steer, no orientation): after a re-anchor the
    first ones would span the old solver's keyframes. They are skipped, so one failure makes one recovery (it
    used to put a factor on the old solver's variable at every keyframe: 20 recoveries, then the session
    stopped); live and offline agree."""
    ds, _ = simulate(load_scenario("skid-steer", {"duration_s": 40.0}), 2)
    recs = list(dataset_records(ds))
    _fail_the_150th_update(monkeypatch)
    cfg = Config.model_validate({"sensors": {"orientation": {"enabled": False}, "init": {"heading_deg": 60.0}}})
    runs = {live: _run(ds, recs, "fixed-lag", live, cfg) for live in (False, True)}
    assert runs[False][2].timing["recoveries"] == 1 and not runs[False][0].stopped
    assert runs[False][2].timing["keyframes"] > 350
    _same(runs)

