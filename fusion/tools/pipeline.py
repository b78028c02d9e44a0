"""The pipeline every interface runs (in the style of kiss-icp's ``OdometryPipeline``):

    dataset -> VO (when there is a camera) -> records in arrival order -> session -> RunResult

``fusion run``, ``fusion compare``, the benchmark harness and the service call it. :func:`replay` is the one
driver that feeds records to a session: as fast as possible, or paced at a multiple of real time, with
simulated transport delay and jitter per sensor (``fusion run --delay SENSOR=S --jitter S``).
"""

from __future__ import annotations

import heapq
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from fusion.config import Config
from fusion.core.geodesy import Datum
from fusion.core.measurements import VoMeasurement, VoStart
from fusion.core.preprocess import choose_datum
from fusion.core.sync import merge
from fusion.errors import ConfigError
from fusion.choices import Estimator
from fusion.estimation.inputs import Ablation
from fusion.estimation.result import Estimate, RunResult
from fusion.estimation.session import Session, open_session
from fusion.estimation.session.setup import SensorSetup


@dataclass(frozen=True)
class Transport:
    """Simulated transport: a fixed delay per sensor (id or kind) and a uniform jitter [0, jitter_s)."""

    delays_s: dict[str, float] = field(default_factory=dict)
    jitter_s: float = 0.0
    seed: int = 0


def _sensor_key(record) -> tuple[str, str]:
    sid = getattr(record, "sensor_id", None) or getattr(record, "camera_id", "")
    kind = {"ImuSample": "imu", "GnssFix": "gnss", "WheelSpeed": "wheel_speed", "VoPosition": "vo_position",
            "VoMeasurement": "vo", "VoStart": "vo", "CameraFrame": "camera"}.get(type(record).__name__, "")
    return sid, kind


def vo_records(measurements: Iterable[VoMeasurement]) -> Iterator:
    """Camera VO measurements with a :class:`VoStart` before each one that does not start where the
    previous one ended (the VO's first frame, or its first after a reset)."""
    prev_end = None
    for m in measurements:
        if prev_end is None or abs(m.stamp_from_s - prev_end) > 1e-9:
            yield VoStart(float(m.stamp_from_s), m.camera_id)
        yield m
        prev_end = m.stamp_s


def dataset_records(ds, vo: Iterable[VoMeasurement] = (), ablation: Ablation = Ablation()) -> Iterator:
    """Every record of a dataset (and the VO measurements) in arrival order, the ablation applied."""
    rec = ds.recording
    imu = rec.first("imu")
    t_start = float(imu.stamp_s[0]) if imu is not None and len(imu) else 0.0
    sources = []
    for stream in rec.streams.values():
        kind = stream.kind
        if kind == "gnss":
            if ablation.no_gnss:
                continue
            keep = np.arange(len(stream))[:: max(ablation.gnss_decimate, 1)]
            for a, b in ablation.gnss_outages:
                tt = stream.stamp_s[keep] - t_start
                keep = keep[(tt < a) | (tt >= b)]
            stream = stream.select(keep)
        elif kind in ("wheel_speed", "body_velocity") and ablation.no_wheel:
            continue
        elif kind == "vo_position" and ablation.no_vo:
            continue
        sources.append(stream)
    vo = tuple(vo)
    if vo and not ablation.no_vo:
        sources.append(vo_records(vo))
    return merge(sources)


def dataset_datum(ds, cfg: Config) -> Datum | None:
    """The NED datum of a run: the dataset's, else the config's, else the first fix of sufficient quality of
    the whole GNSS stream (before any ablation, so decimated runs share one frame)."""
    if ds.meta.datum is not None and cfg.preprocess.gnss.datum_lat_deg is None:
        d = ds.meta.datum
        return Datum(d.lat_deg, d.lon_deg, d.alt_m)
    g = ds.recording.first("gnss")
    if g is not None and len(g):
        try:
            return choose_datum(g, cfg.preprocess.gnss)
        except ValueError:
            return None
    c = cfg.preprocess.gnss
    if c.datum_lat_deg is not None and c.datum_lon_deg is not None:
        return Datum(c.datum_lat_deg, c.datum_lon_deg, c.datum_alt_m or 0.0)
    return None


def replay(records: Iterable, session: Session, *, speed: float | None = None, transport: Transport = Transport(),
           progress: Callable[[float], None] | None = None, total: int | None = None,
           on_estimates: Callable[[list[Estimate]], None] | None = None) -> RunResult:
    """Push ``records`` (in time order) into ``session`` as they would arrive, and finish it.

    ``transport`` delays each record (and jitters it) before it arrives: the session gets them in arrival
    order, so a delayed sensor's records come late (``sync.reorder_window_s`` restores their order, else the
    estimators handle them as late). ``speed``: pace the arrivals at this multiple of real time (None or 0:
    as fast as possible)."""
    if transport.delays_s or transport.jitter_s > 0:
        timed = _arrival_order(records, transport)
    else:
        timed = ((float(r.stamp_s), r) for r in records)
    wall0 = time.perf_counter()
    t0 = None
    every = max((total or 0) // 200, 1)
    for n, (arrival, r) in enumerate(timed):
        if speed:  # wait until this record's arrival time
            if t0 is None:
                t0 = arrival
            wait = wall0 + (arrival - t0) / speed - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
        est = session.push(r)
        if on_estimates is not None and est:
            on_estimates(est)
        if progress is not None and total and n % every == 0:
            progress(n / total)
    return session.finish()


def _arrival_order(records: Iterable, transport: Transport) -> Iterator[tuple[float, object]]:
    """``(arrival, record)`` sorted by arrival time ``stamp + delay + U[0, jitter)`` (ties: stamp order)."""
    rng = np.random.default_rng(transport.seed)
    keyed = []
    for n, r in enumerate(records):
        sid, kind = _sensor_key(r)
        d = transport.delays_s.get(sid, transport.delays_s.get(kind, 0.0))
        j = float(rng.uniform(0.0, transport.jitter_s)) if transport.jitter_s > 0 else 0.0
        keyed.append((float(r.stamp_s) + d + j, n, r))
    heapq.heapify(keyed)
    while keyed:
        arrival, _, r = heapq.heappop(keyed)
        yield arrival, r


def parse_delays(values: Iterable[str]) -> dict[str, float]:
    """``SENSOR=SECONDS`` options (sensor id such as ``gnss0``, or kind such as ``gnss``)."""
    out = {}
    for v in values:
        name, sep, sec = v.partition("=")
        try:
            d = float(sec)
        except ValueError:
            d = float("nan")
        if not sep or not name or not np.isfinite(d) or d < 0:
            raise ConfigError(f"--delay '{v}': expected SENSOR=SECONDS with SECONDS >= 0 (e.g. gnss=0.3)")
        out[name] = d
    return out


# --------------------------------------------------------------------------------------------- pipeline
@dataclass
class Prepared:
    """A dataset ready to run: the config, the dataset, its VO measurements and what the report needs."""

    cfg: Config
    ds: object
    vo: tuple[VoMeasurement, ...] = ()
    vo_quality: list | None = None
    ablation: Ablation = Ablation()
    datum: Datum | None = None
    vo_how: str = ""  # where the VO measurements came from (``--vo``, a reused ``fusion vo`` output, computed)

    def inputs(self):
        """The same pre-processing as whole arrays (:func:`fusion.estimation.inputs.prepare_inputs`), for
        reports and plots."""
        from fusion.estimation.inputs import prepare_inputs

        return prepare_inputs(self.ds, self.cfg, self.ablation, vo=self.vo, body_R_cam=self.setup().body_R_cam)

    def setup(self) -> SensorSetup:
        a = self.ablation
        s = SensorSetup.from_dataset(self.ds, no_gnss=a.no_gnss, no_wheel=a.no_wheel, no_vo=a.no_vo, datum=self.datum)
        if not self.vo:  # a camera without VO measurements is no VO source
            s = replace(s, camera_id=None)
        elif s.camera_id is None and not self.ablation.no_vo:  # VO measurements without a camera in the dataset
            s = replace(s, camera_id=self.vo[0].camera_id)  # (--vo, or a service session's own vo/ folder)
        return s

    def records(self) -> Iterator:
        return dataset_records(self.ds, self.vo, self.ablation)

    def count(self) -> int:
        n = sum(len(s) for s in self.ds.recording.streams.values())
        return n + 2 * len(self.vo)

    @property
    def t_start(self) -> float:
        imu = self.ds.recording.first("imu")
        return float(imu.stamp_s[0]) if imu is not None and len(imu) else 0.0


OWN_VO_DIR = "vo"
"""A dataset folder's own relative VO measurements (``vo/vo_measurements.csv``, the format ``fusion vo``
writes), used when the dataset has no camera and no ``--vo`` is given: a ``fusion serve`` session's folder."""


def own_vo_dir(ds) -> Path | None:
    """The dataset's own ``vo/`` folder (:data:`OWN_VO_DIR`), or None."""
    root = getattr(ds, "root", None)
    if root is None or not (Path(root) / OWN_VO_DIR / "vo_measurements.csv").is_file():
        return None
    return Path(root) / OWN_VO_DIR


def prepare(dataset: str | Path | object, cfg: Config, ablation: Ablation = Ablation(), vo_path: Path | None = None,
            progress: Callable[[float], None] | None = None, on_frame=None) -> Prepared:
    """Read the dataset (when given a path) and get its VO: from ``vo_path`` (``fusion vo``'s folder or
    file), else from a ``fusion vo`` output of this dataset in ``<dataset>-vo`` computed from the same frames
    and ``vo`` config (:func:`fusion.tools.vo_run.find_vo_output`), else computed when the dataset has a
    camera; a dataset without a camera uses its own ``vo/`` folder when it has one (:func:`own_vo_dir`).
    ``Prepared.vo_how`` says which. ``on_frame``: passed to :func:`fusion.tools.vo_run.run_vo` when the VO runs
    here (a Rerun recording's camera frames and tracks; nothing is collected without it)."""
    from fusion.tools.dataset import SensorKind, read_dataset

    ds = read_dataset(dataset, cfg.validation) if isinstance(dataset, (str, Path)) else dataset
    if ds.recording.first("imu") is None or len(ds.recording.first("imu")) < 10:
        from fusion.errors import DataError

        raise DataError.at(ds.root or ds.meta.name, None, "sensors", "an IMU stream is required (10 samples or more)")
    vo, quality, how = (), None, ""
    cams = [s for s in ds.meta.sensors if s.kind == SensorKind.CAMERA]
    own = own_vo_dir(ds)
    if vo_path is None and own is not None and not cams:
        vo_path = own
    if not ablation.no_vo and (vo_path is not None or cams) and cfg.sensors.vo.enabled:
        from fusion.tools.vo_run import default_vo_dir, find_vo_output, read_vo_measurements, read_vo_quality, run_vo

        cam = cams[0].id if cams else "cam0"
        found, why = (None, "") if vo_path is not None or ds.root is None else find_vo_output(ds, cfg.vo)
        if vo_path is not None or found is not None:
            src = vo_path if vo_path is not None else found
            vo, quality = tuple(read_vo_measurements(src, cam)), read_vo_quality(src)
            how = (f"VO: {len(vo)} measurements from {src}" if vo_path is not None else
                   f"VO: reusing {src} ({len(vo)} measurements; fusion vo output of these frames, same vo config)")
        else:
            res, _ = run_vo(ds, cfg.vo, progress=progress, on_frame=on_frame)
            vo, quality = tuple(res.measurements), res.quality
            how = (f"VO: computed on {cam} ({len(quality)} frames, {len(vo)} measurements); {why}"
                   + (f"; `fusion vo {ds.root} --out {default_vo_dir(ds.root)}` once and later runs reuse it"
                      if ds.root is not None else ""))
    elif cams and ablation.no_vo:
        how = "VO: off (--no-vo)"
    return Prepared(cfg, ds, vo, quality, ablation, dataset_datum(ds, cfg), how)


def run_prepared(p: Prepared, estimator: Estimator | str, *, transport: Transport = Transport(),
                 speed: float | None = None, align: str = "se3", progress: Callable[[float], None] | None = None,
                 backend=None, on_estimates=None) -> RunResult:
    """One estimator over a prepared dataset: records -> session -> RunResult (+ metrics with ground truth)."""
    from fusion.estimation.models import modelling_differences

    est = Estimator(estimator)
    session = open_session(est, p.cfg, setup=p.setup(), datum=p.datum, backend=backend)
    if est == Estimator.ONLINE and speed is None:
        speed = p.cfg.graph.online_speed
    result = replay(p.records(), session, speed=speed, transport=transport, progress=progress, total=p.count(),
                    on_estimates=on_estimates)
    result.notes += [f"plausibility: {w}" for w in getattr(p.ds, "warnings", ())]
    result.info.update({"dataset": p.ds.meta.name, "ablation": vars(p.ablation) | {"gnss_outages": list(p.ablation.gnss_outages)},
                        "vo_measurements": len(p.vo), "transport": {"delays_s": transport.delays_s,
                                                                     "jitter_s": transport.jitter_s},
                        "modelling": modelling_differences(p.cfg.sensors, session.setup, p.cfg.ekf.wheel_rate_hz,
                                                           p.cfg.graph.gnss_gate)})
    gt = p.ds.recording.ground_truth
    if gt is not None:
        from fusion.tools.outputs import evaluate_result

        result.metrics = evaluate_result(result, gt, align)
    return result


def run_dataset(dataset, estimator: Estimator | str = Estimator.ISAM2, cfg: Config | None = None, *,
                ablation: Ablation = Ablation(), vo_path: Path | None = None, vo: tuple | None = None,
                align: str = "se3", transport: Transport = Transport(), backend=None) -> RunResult:
    """``fusion run`` as a function: read, VO (``vo``: the measurements themselves), run, evaluate."""
    cfg = cfg or Config()
    if vo is not None:
        from fusion.tools.dataset import read_dataset

        ds = read_dataset(dataset, cfg.validation) if isinstance(dataset, (str, Path)) else dataset
        p = Prepared(cfg, ds, tuple(vo), None, ablation, dataset_datum(ds, cfg))
    else:
        p = prepare(dataset, cfg, ablation, vo_path)
    return run_prepared(p, estimator, transport=transport, align=align, backend=backend)
