"""The estimator processes' garbage collection (fusion.service.worker, module docstring): full collections
between frames of what is not frozen yet, which is safe only because a session let go is freed by
reference counting. Both halves are checked here, in process."""

from __future__ import annotations

import gc
import multiprocessing as mp
import weakref
from dataclasses import replace

import pytest

from fusion.config import Config
from fusion.estimation.session import open_session
from fusion.client import frames_of, setup_json
from fusion.service.log import pack_record
from fusion.service.records import decode
from fusion.service.worker import _Collector, serve
from fusion.sim.config import load_scenario
from fusion.sim.simulate import simulate
from fusion.tools.pipeline import Prepared, dataset_datum, dataset_records


@pytest.fixture(scope="module")
def drive():
    """20 s of a simulated urban loop (IMU, GNSS, wheel speed, VO), as records."""
    ds, _ = simulate(load_scenario("urban-loop", {"duration_s": 20.0}), 5)
    return ds, list(dataset_records(ds))


@pytest.fixture()
def no_automatic_gc():
    was = gc.isenabled()
    gc.collect()
    gc.disable()
    yield
    if was:
        gc.enable()


@pytest.mark.parametrize("estimator", ["fixed-lag", "online", "isam2", "batch", "ekf"])
def test_a_session_let_go_is_freed_by_reference_counting(drive, estimator, no_automatic_gc):
    """Every estimator's session, having estimated (filtered and, for fixed-lag, smoothed estimates out), is
    freed as soon as the last reference to it goes: no reference cycle keeps it for a collection. (A graph
    session's smoother used to call back a bound method of the session: a cycle through every estimate.)"""
    ds, recs = drive
    cfg = Config()
    for _ in range(2):  # (the first run's garbage includes the imports' first use)
        s = open_session(estimator, cfg, ds, datum=dataset_datum(ds, cfg))
        out = []
        for r in recs:
            out += s.push(r)
        made = gc.collect()  # the cyclic garbage made while it ran: a cycle live at a freeze would leak
    assert len(out) > 50  # (it did estimate)
    assert made == 0
    ref = weakref.ref(s)
    del s
    assert ref() is None
    assert gc.collect() == 0  # (nothing else it made was left as cyclic garbage either)


def test_the_collector_freezes_what_survives_and_collects_a_released_cycle(no_automatic_gc):
    """:class:`_Collector`: automatic full collections off; a run leaves the survivors frozen (the next run does
    not walk them); a released object that is still alive (a cycle) is collected with everything else, and
    one freed by reference counting costs no such collection."""
    c = _Collector()
    before = gc.get_threshold()
    try:
        c.install()
        assert gc.get_threshold()[:2] == before[:2] and gc.get_threshold()[2] >= 2**31 - 1

        class Node:
            pass

        kept = [Node() for _ in range(1000)]
        frozen0 = gc.get_freeze_count()
        c.run()
        assert gc.get_freeze_count() >= frozen0 + len(kept)
        assert not any(o is kept[0] for o in gc.get_objects())  # (frozen: out of the collector's walk)

        plain = Node()
        c.release(plain)
        del plain
        c.check()
        assert c.full == 0

        cyc = Node()
        cyc.me = cyc  # a reference cycle: only a collection frees it
        ref = weakref.ref(cyc)
        c.run()  # (now frozen: no later run would ever collect it)
        c.release(cyc)
        del cyc
        assert ref() is not None
        c.check()
        assert c.full == 1 and ref() is None
    finally:
        gc.unfreeze()
        gc.set_threshold(*before)


def test_the_estimator_process_frees_what_drop_and_reset_let_go(drive, monkeypatch):
    """The estimator process's own loop (:func:`serve`, in a process of its own, over a pipe): sessions opened,
    pushed, reset, finished and dropped are each freed by reference counting (nothing of the loop keeps
    one), so the collector never falls back to unfreezing and collecting everything."""
    ds, _ = drive
    cfg = Config()
    p = Prepared(cfg, ds, (), None, datum=dataset_datum(ds, cfg))
    setup = replace(p.setup(), vo_position_id=None, camera_id=None)
    su = setup_json(setup)
    sensors = {"imu": su["imu_id"], "gnss": su["gnss_id"], "wheel_speed": su["wheel_id"], "vo_position": None,
               "camera": None, "orientation": None, "body_velocity": None}
    recs = [r for r in p.records() if type(r).__name__ in ("ImuSample", "GnssFix", "WheelSpeed")]
    frames = [(i + 1, [pack_record(decode(r, cfg.validation, sensors)) for r in f])
              for i, (_, f) in enumerate(frames_of(recs, 0.1))]
    monkeypatch.setattr("fusion.service.worker._NICE", 0)  # (at +15 each reply waits behind this process: 4x slower)
    ctx = mp.get_context("fork")
    ours, theirs = ctx.Pipe()
    proc = ctx.Process(target=serve, args=(theirs,), daemon=True)
    proc.start()
    try:
        def call(sid, cmd, args=None):
            ours.send((sid, cmd, args))
            status, val = ours.recv()
            assert status == "ok", val
            return val

        assert ours.recv() == ("ok", None)
        for sid in ("a", "b"):
            call(sid, "open", ("fixed-lag", cfg.model_dump_json(), su, 10.0))
        for i, f in enumerate(frames):
            call("b", "push", [f])
            if i == 3 * len(frames) // 4:  # (the session starts about 10 s in)
                assert call("a", "status")["filtered"] > 20
                call("a", "reset", None)  # (a's first segment let go)
            call("a", "push", [f])
        assert call("b", "status")["filtered"] > 50
        call("b", "drop")
        call("a", "drop")
        assert call(None, "stats") == {"gc_full": 0}
        call(None, "stop")
    finally:
        proc.join(10)
        if proc.is_alive():
            proc.kill()
