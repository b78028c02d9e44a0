"""The estimator processes' garbage collection (fusion.service.worker, module docstring): full collections
between frames of what is not frozen yet, which is safe only because a session let go is freed by
reference counting. Both halves are checked here, in process."""

from __future__ import annotations

import gc
import weakref

import pytest

from fusion.config import Config
from fusion.estimation.session import open_session
from fusion.service.worker import _Collector
from fusion.sim.config import load_scenario
from fusion.sim.simulate import simulate
from fusion.tools.pipeline import dataset_datum, dataset_records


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
    s = open_session(estimator, cfg, ds, datum=dataset_datum(ds, cfg))
    out = []
    for r in recs:
        out += s.push(r)
    assert len(out) > 50  # (it did estimate)
    gc.collect()  # (what the run let go already: the imports' first use, ...)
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
