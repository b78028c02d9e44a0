"""Time synchronisation: merge order, reorder buffer with injected late/duplicate messages, offsets."""

import numpy as np
import pytest

from fusion.core.measurements import GnssStream, ImuStream, Recording
from fusion.core.sync import SyncEventKind, estimate_clock_offset, merge, reorder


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
