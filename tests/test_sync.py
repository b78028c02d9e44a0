"""Time synchronisation: merge order, reorder buffer with injected late/duplicate messages, offsets."""

import numpy as np
import pytest

from fusion.core.measurements import GnssStream, ImuStream, Recording
from fusion.core.sync import ReorderBuffer, SyncEventKind, estimate_clock_offset, merge, reorder


def _recording():
    t_imu = np.arange(0, 2, 0.01)
    t_gnss = np.arange(0.005, 2, 0.1)
    imu = ImuStream(t_imu, np.zeros((len(t_imu), 3)), np.zeros((len(t_imu), 3)))
    gnss = GnssStream(t_gnss, np.full(len(t_gnss), 48.0), np.full(len(t_gnss), 11.0), np.zeros(len(t_gnss)))
    return Recording({"imu0": imu, "gnss0": gnss})


def test_merge_is_time_ordered_and_complete():
    rec = _recording()
    out = list(merge(rec))
    t = np.array([r.stamp_s for r in out])
    assert len(out) == 200 + 20
    assert np.all(np.diff(t) >= 0)
    assert sum(type(r).__name__ == "GnssFix" for r in out) == 20


def test_merge_of_streams_equals_the_heap_merge_of_their_records():
    """Columnar streams are merged by one sort of their stamps; the order is the heap merge's of their records
    (time, then the record kind's rank: the fix before the IMU sample at the same stamp, then the stream's
    place), shared stamps and two streams of one kind included, and any record iterable among them takes the
    heap merge itself."""
    t_imu = np.round(np.arange(0, 1, 0.01), 9)
    t_gnss = np.round(np.arange(0, 1, 0.1), 9)  # every fix at an IMU sample's stamp
    imu0 = ImuStream(t_imu, np.zeros((len(t_imu), 3)), np.zeros((len(t_imu), 3)))
    imu1 = ImuStream(t_imu[::3], np.ones((len(t_imu[::3]), 3)), np.ones((len(t_imu[::3]), 3)), sensor_id="imu1")
    gnss = GnssStream(t_gnss, np.full(len(t_gnss), 48.0), np.full(len(t_gnss), 11.0), np.zeros(len(t_gnss)))
    streams = [imu0, gnss, imu1]
    key = lambda r: (type(r).__name__, r.stamp_s, r.sensor_id)
    fast = [key(r) for r in merge(streams)]
    heap = [key(r) for r in merge([s.records() for s in streams])]  # (iterables: the heap merge)
    assert fast == heap and len(fast) == len(t_imu) + len(t_imu[::3]) + len(t_gnss)
    at0 = [k for k in fast if k[1] == 0.0]
    assert at0 == [("GnssFix", 0.0, "gnss0"), ("ImuSample", 0.0, "imu0"), ("ImuSample", 0.0, "imu1")]


def test_reorder_buffer_releases_in_order_and_reports_late_and_duplicates():
    rec = _recording()
    records = list(merge(rec))
    arrival = list(records)
    # a GNSS fix arriving 300 ms late (within the 0.5 s window) and one 800 ms late (outside)
    g1 = next(r for r in records if type(r).__name__ == "GnssFix" and r.stamp_s > 0.5)
    g2 = next(r for r in records if type(r).__name__ == "GnssFix" and r.stamp_s > 1.0)
    for g, delay in ((g1, 0.3), (g2, 0.8)):
        arrival.remove(g)
        k = next(i for i, r in enumerate(arrival) if r.stamp_s > g.stamp_s + delay)
        arrival.insert(k, g)
    dup = records[50]
    arrival.insert(120, dup)  # an exact duplicate
    out, buf = reorder(arrival, window_s=0.5)
    t = np.array([r.stamp_s for r in out])
    assert np.all(np.diff(t) >= 0)
    assert g1 in out  # 300 ms late: merged at its true time
    assert g2 not in out and buf.late == [g2]  # 800 ms late: reported, handed on separately
    kinds = sorted(e.kind for e in buf.events)
    assert kinds == [SyncEventKind.DUPLICATE, SyncEventKind.LATE]
    late = next(e for e in buf.events if e.kind == SyncEventKind.LATE)
    assert late.lateness_s == pytest.approx(0.8 - 0.5, abs=0.02)
    assert len(out) + len(buf.late) == len(records)  # nothing silently lost


def test_reorder_buffer_remembers_about_a_minute_of_keys_for_duplicates():
    """A live session runs for hours: the keys kept for duplicate detection are those of the last minute
    before the release time (forgotten oldest first as the stream moves on), so the memory stays bounded;
    a duplicate within that minute is still reported as one, an older one is late."""
    from types import SimpleNamespace

    def rec(t):
        return SimpleNamespace(stamp_s=t, sensor_id="imu0")

    buf = ReorderBuffer(window_s=0.0)
    for i in range(60_000):  # 10 minutes at 100 Hz
        assert buf.push(rec(i * 0.01)) != []
    assert len(buf._seen) == len(buf._seen_fifo) <= 60.0 / 0.01 + 2
    buf.push(rec(599.0))  # 1 s old: a duplicate
    assert buf.events[-1].kind == SyncEventKind.DUPLICATE
    buf.push(rec(500.0))  # 100 s old: forgotten, so late (and late anyway)
    assert buf.events[-1].kind == SyncEventKind.LATE


def test_clock_offset_estimate_recovers_known_offset():
    rng = np.random.default_rng(1)
    t_ref = np.arange(0, 120, 0.1)  # 10 Hz "GNSS course rate"
    signal = lambda t: 0.2 * np.sin(0.3 * t) + 0.1 * np.sin(1.1 * t + 1) + 0.05 * np.sin(2.3 * t)
    true_offset = 0.137
    t_imu = np.arange(0, 120, 0.01)  # IMU clock runs 0.137 s behind: t_master = t_imu + 0.137
    x_imu = signal(t_imu + true_offset) + 0.01 * rng.standard_normal(len(t_imu))
    est = estimate_clock_offset(t_ref, signal(t_ref), t_imu, x_imu, max_offset_s=0.5)
    assert est.offset_s == pytest.approx(true_offset, abs=0.002)
    assert est.correlation > 0.95


def test_stream_offsets_of_a_slow_vehicle():
    """A rover at 0.4 m/s: GNSS velocity with 0.1 m/s noise at 20 Hz, a gyro at 200 Hz whose clock is 4 s
    ahead, a position track (6 Hz, 4 cm noise) whose clock is 8 s behind. With 4 s averaging both offsets
    come back within 0.15 s; without it (the car settings) the GNSS course is too noisy to be used."""
    from fusion.core.sync import estimate_stream_offsets

    rng = np.random.default_rng(4)
    yaw = lambda t: 0.6 * np.sin(0.05 * t) + 0.4 * np.sin(0.13 * t + 1.0) + 0.2 * np.sin(0.31 * t)
    rate = lambda t: 0.03 * np.cos(0.05 * t) + 0.052 * np.cos(0.13 * t + 1.0) + 0.062 * np.cos(0.31 * t)
    speed = 0.4
    t_g = np.arange(0, 400, 0.05)
    vn = speed * np.cos(yaw(t_g)) + rng.normal(0, 0.1, len(t_g))
    ve = speed * np.sin(yaw(t_g)) + rng.normal(0, 0.1, len(t_g))
    t_i = np.arange(-10, 410, 0.005)  # gyro stamps: t_master = t_imu - 4
    gz = rate(t_i - 4.0) + rng.normal(0, 0.01, len(t_i))
    t_fine = np.arange(-20, 420, 0.01)
    path = np.cumsum(np.column_stack([np.cos(yaw(t_fine)), np.sin(yaw(t_fine))]) * speed * 0.01, axis=0)
    t_v = np.arange(0, 390, 1 / 6)  # track stamps: t_master = t_track + 8
    track = np.column_stack([np.interp(t_v + 8.0, t_fine, path[:, k]) for k in range(2)]) + rng.normal(0, 0.04, (len(t_v), 2))
    ned = np.column_stack([track, np.zeros(len(t_v))])
    est = estimate_stream_offsets(t_i, gz, t_g, np.arctan2(ve, vn), np.hypot(vn, ve), {"vo0": (t_v, ned)},
                                  max_offset_s=20.0, min_speed_mps=0.2, smooth_s=4.0)
    assert est["imu"].offset_s == pytest.approx(-4.0, abs=0.15) and est["imu"].correlation > 0.5
    assert est["vo0"].offset_s == pytest.approx(8.0, abs=0.15) and est["vo0"].correlation > 0.5
    car = estimate_stream_offsets(t_i, gz, t_g, np.arctan2(ve, vn), np.hypot(vn, ve), max_offset_s=20.0)
    assert isinstance(car["imu"], str)  # no course above the car's 3 m/s
