"""Time synchronisation (seed, "Time-synchronization").

Each sensor stamps its data with its own clock; one sensor is the time master (GNSS, which carries a global
time) and every other stream is shifted onto its clock: ``t_master = t_sensor + clock_offset_s``. Offsets come
from the dataset metadata (applied by the reader) or are estimated here by correlating the yaw rate seen by
the gyroscope with the yaw rate of the GNSS course (:func:`estimate_clock_offset`).

After the shift all streams merge into one time-ordered iterator (:func:`merge`). For live input, where
messages arrive late and out of order, :class:`ReorderBuffer` holds them for a bounded window and releases
them in time order; what arrives later than the window, and exact duplicates, are reported as
:class:`SyncEvent` records, never dropped silently.
"""

from __future__ import annotations

import collections
import heapq
import itertools
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

from fusion.core.frames import wrap_angle
from fusion.core.measurements import RECORD_RANK, Recording, Stream, record_rank


def _sensor_of(record: Any) -> str:
    return getattr(record, "sensor_id", None) or getattr(record, "camera_id", "?")


def merge(recording: Recording | Iterable[Iterable[Any] | Stream]) -> Iterator[Any]:
    """All records of all streams (a recording's, or any record iterables each in time order, or columnar
    streams) in non-decreasing time. Equal times follow :data:`fusion.core.measurements.RECORD_RANK`
    (measurements before the IMU sample), then the order of the streams."""
    sources = list(recording.streams.values()) if isinstance(recording, Recording) else list(recording)
    if sources and all(isinstance(s, Stream) for s in sources):
        yield from _merge_streams(sources)
        return
    sources = [s.records() if isinstance(s, Stream) else s for s in sources]

    def keyed(k: int, records: Iterable[Any]):
        for j, r in enumerate(records):
            yield (float(r.stamp_s), record_rank(r), k, j, r)

    # (the tuples compare by time, rank, stream and index, which are unique: the record itself never is)
    for item in heapq.merge(*(keyed(k, s) for k, s in enumerate(sources))):
        yield item[4]


def _merge_streams(streams: list[Stream]) -> Iterator[Any]:
    """:func:`merge` of columnar streams: the order sorted at once from their stamps (time, rank, stream,
    index: what the heap merge of their records gives, each stream's stamps increasing and its records of one
    kind), then each stream's records taken in it."""
    t = np.concatenate([np.asarray(s.stamp_s, float) for s in streams])
    rank = np.concatenate([np.full(len(s), RECORD_RANK.get(s.record, 8)) for s in streams])
    src = np.concatenate([np.full(len(s), k) for k, s in enumerate(streams)])
    idx = np.concatenate([np.arange(len(s)) for s in streams])
    gens = [s.records() for s in streams]
    for k in src[np.lexsort((idx, src, rank, t))].tolist():
        yield next(gens[k])


# (sensor, stamp) keys are remembered for duplicate detection while they are at most this much older than the
# release time. An older record is late anyway, a duplicate or not, and handed on as late (an estimator that
# inserts late measurements, the factor graph, may then weigh a duplicate that old again; the service drops
# resent frames by sequence number before this). Forgotten as the stream moves on, oldest arrival first (so
# the memory is about a minute of records, and no pass over all of them ever runs)
_SEEN_KEEP_S = 60.0


class SyncEventKind(StrEnum):
    LATE = "late"  # arrived after later-stamped data had already been released
    DUPLICATE = "duplicate"  # same sensor and timestamp as a record already seen


@dataclass(frozen=True, slots=True)
class SyncEvent:
    kind: SyncEventKind
    sensor_id: str
    stamp_s: float
    lateness_s: float
    record: Any = None


@dataclass
class ReorderBuffer:
    """Release records in time order once no earlier record can still arrive within ``window_s``.

    ``push`` takes records in *arrival* order and returns those now safe to release, in stamp order. A record
    stamped earlier than the last released one is late: it is returned through ``late`` (so an estimator
    that can insert at the true time, such as the factor graph, still can) and recorded as an event.
    """

    window_s: float
    events: list[SyncEvent] = field(default_factory=list)
    late: list[Any] = field(default_factory=list)
    _heap: list = field(default_factory=list)
    _seen: set = field(default_factory=set)
    _seen_fifo: collections.deque = field(default_factory=collections.deque)  # the same keys, in arrival order
    _released_until: float = -np.inf
    _newest: float = -np.inf
    _seq: Iterator[int] = field(default_factory=itertools.count)

    def push(self, record: Any) -> list[Any]:
        t = float(record.stamp_s)
        key = (_sensor_of(record), t, type(record).__name__)  # (a camera's frame and its VO share a stamp)
        if key in self._seen:
            self.events.append(SyncEvent(SyncEventKind.DUPLICATE, key[0], t, 0.0, record))
            return []
        self._seen.add(key)
        fifo = self._seen_fifo
        fifo.append(key)
        lo = self._released_until - _SEEN_KEEP_S
        while fifo and not fifo[0][1] >= lo:  # (a NaN stamp too: never kept)
            self._seen.discard(fifo.popleft())
        if t < self._released_until:
            self.events.append(SyncEvent(SyncEventKind.LATE, key[0], t, self._released_until - t, record))
            self.late.append(record)
            return []
        if self.window_s <= 0.0 and not self._heap:  # nothing to wait for: released at once
            self._released_until = t
            self._newest = max(self._newest, t)
            return [record]
        heap = self._heap
        heapq.heappush(heap, (t, record_rank(record), next(self._seq), record))
        if t > self._newest:
            self._newest = t
        until = self._newest - self.window_s
        if heap[0][0] > until:
            return []  # (nothing to release: what _release finds, without the call)
        return self._release(until)

    def flush(self) -> list[Any]:
        """Release everything still held (end of stream)."""
        return self._release(np.inf)

    def _release(self, until: float) -> list[Any]:
        out = []
        while self._heap and self._heap[0][0] <= until:
            t, _, _, rec = heapq.heappop(self._heap)
            out.append(rec)
            self._released_until = t
        return out


def reorder(records: Iterable[Any], window_s: float) -> tuple[list[Any], ReorderBuffer]:
    """Run a whole arrival-ordered sequence through a :class:`ReorderBuffer`."""
    buf = ReorderBuffer(window_s)
    out: list[Any] = []
    for r in records:
        out.extend(buf.push(r))
    out.extend(buf.flush())
    return out, buf


# ------------------------------------------------------------------------------ clock-offset estimation
@dataclass(frozen=True, slots=True)
class OffsetEstimate:
    offset_s: float  # add to the sensor's times to put them on the reference clock
    correlation: float  # normalised correlation at the optimum [-1, 1]
    samples: int


def estimate_clock_offset(t_ref: np.ndarray, x_ref: np.ndarray, t: np.ndarray, x: np.ndarray, *,
                          max_offset_s: float = 1.0, grid_dt_s: float = 0.01) -> OffsetEstimate:
    """Offset ``d`` that best aligns ``x(t + d)`` with ``x_ref`` (normalised cross-correlation).

    Both signals are resampled on a common grid of ``grid_dt_s``; the correlation is evaluated for every
    integer lag within ``+-max_offset_s`` and the peak refined by a parabola through its neighbours, so the
    resolution is much finer than the grid.
    """
    lo = max(t_ref[0], t[0] + max_offset_s)
    hi = min(t_ref[-1], t[-1] - max_offset_s)
    if hi - lo < 10 * max_offset_s:
        raise ValueError("the two signals overlap too little to estimate an offset")
    grid = np.arange(lo, hi, grid_dt_s)
    a = np.interp(grid, t_ref, x_ref)
    a = (a - a.mean()) / (a.std() + 1e-12)
    n_lag = int(round(max_offset_s / grid_dt_s))
    lags = np.arange(-n_lag, n_lag + 1)
    corr = np.empty(len(lags))
    for k, lag in enumerate(lags):
        b = np.interp(grid - lag * grid_dt_s, t, x)  # signal at sensor time (t_ref - offset)
        b = (b - b.mean()) / (b.std() + 1e-12)
        corr[k] = float(np.mean(a * b))
    k = int(np.argmax(corr))
    frac = 0.0
    if 0 < k < len(lags) - 1:
        c0, c1, c2 = corr[k - 1], corr[k], corr[k + 1]
        denom = c0 - 2 * c1 + c2
        frac = 0.5 * (c0 - c2) / denom if denom != 0 else 0.0
    return OffsetEstimate(float((lags[k] + frac) * grid_dt_s), float(corr[k]), len(grid))


def moving_average(stamp_s: np.ndarray, x: np.ndarray, window_s: float) -> np.ndarray:
    """Centred moving average over ``window_s`` (in samples of the median interval; no delay)."""
    x = np.asarray(x, float)
    if window_s <= 0 or len(x) < 3:
        return x
    from scipy.ndimage import uniform_filter1d

    n = max(1, int(round(window_s / float(np.median(np.diff(stamp_s))))))
    return uniform_filter1d(x, n, mode="nearest") if n >= 2 else x


def course_rate(stamp_s: np.ndarray, course_rad: np.ndarray, speed_mps: np.ndarray,
                min_speed_mps: float = 3.0, smooth_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Yaw rate [rad/s] from a course series (central differences, unwrapped), at moving samples only.
    ``smooth_s`` > 0 first averages the velocity components over that window (a slow vehicle, whose course
    from a noisy velocity is too noisy to differentiate)."""
    course_rad, speed_mps = np.asarray(course_rad, float), np.nan_to_num(np.asarray(speed_mps, float))
    if smooth_s > 0:
        ok = np.isfinite(course_rad)
        vn = moving_average(stamp_s[ok], speed_mps[ok] * np.cos(course_rad[ok]), smooth_s)
        ve = moving_average(stamp_s[ok], speed_mps[ok] * np.sin(course_rad[ok]), smooth_s)
        stamp_s, course_rad, speed_mps = stamp_s[ok], np.arctan2(ve, vn), np.hypot(vn, ve)
    ok = np.isfinite(course_rad) & (speed_mps >= min_speed_mps)
    t, c = stamp_s[ok], np.unwrap(course_rad[ok])
    if len(t) < 3:
        return np.array([]), np.array([])
    rate = np.gradient(c, t)
    dt = np.gradient(t)
    good = dt < 3 * np.median(dt)  # drop derivatives across gaps
    return t[good], np.asarray(wrap_angle(rate[good] * dt[good]) / dt[good])


def track_course(stamp_s: np.ndarray, ned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Speed [m/s] and course [rad] of a position track (north, east; central differences)."""
    v = np.gradient(np.asarray(ned, float)[:, :2], stamp_s, axis=0)
    return np.hypot(v[:, 0], v[:, 1]), np.arctan2(v[:, 1], v[:, 0])


def estimate_stream_offsets(imu_t: np.ndarray, gyro_z: np.ndarray, gnss_t: np.ndarray, gnss_course: np.ndarray,
                            gnss_speed: np.ndarray, tracks: dict[str, tuple[np.ndarray, np.ndarray]] | None = None, *,
                            max_offset_s: float = 1.0, min_speed_mps: float = 3.0,
                            smooth_s: float = 0.0) -> dict[str, OffsetEstimate | str]:
    """Clock offsets onto the GNSS clock by yaw-rate correlation: the IMU's (gyro z against the GNSS course
    rate, key ``"imu"``), then each position track's (its course rate against the gyro, already moved onto
    the GNSS clock: the better-sampled reference). Both sides are smoothed over the same ``smooth_s``, so no
    delay enters. A value is the reason instead when a signal is missing or too short."""
    out: dict[str, OffsetEstimate | str] = {}
    grid = max(0.01, max_offset_s / 400)  # at most ~800 lags (the peak is refined below the grid anyway)
    gz = moving_average(imu_t, gyro_z, smooth_s)
    tc, rc = course_rate(gnss_t, gnss_course, gnss_speed, min_speed_mps, smooth_s)
    if len(tc) < 20:
        out["imu"] = "GNSS has no course/speed above the minimum speed"
        return out
    try:
        imu = estimate_clock_offset(tc, rc, imu_t, gz, max_offset_s=max_offset_s, grid_dt_s=grid)
    except ValueError as exc:
        out["imu"] = str(exc)
        return out
    out["imu"] = imu
    for sid, (t, ned) in (tracks or {}).items():
        speed, course = track_course(t, ned)
        tv, rv = course_rate(t, course, speed, min_speed_mps, smooth_s)
        if len(tv) < 20:
            out[sid] = "the track hardly moves above the minimum speed"
            continue
        try:
            out[sid] = estimate_clock_offset(imu_t + imu.offset_s, gz, tv, rv, max_offset_s=max_offset_s, grid_dt_s=grid)
        except ValueError as exc:
            out[sid] = str(exc)
    return out
