"""One streaming session core for every estimator (no IO): typed records in, estimates and health out.

    session = open_session("fixed-lag", cfg, setup)     # or dataset=...: the sensor metadata from it
    for record in records:                              # ImuSample, GnssFix, WheelSpeed, VoMeasurement, ...
        for estimate in session.push(record):           # filtered (and, fixed-lag, smoothed) estimates
            ...
    result = session.finish()                           # the RunResult of the whole drive

Every interface drives this: ``fusion run`` and ``fusion compare`` (through :mod:`fusion.tools.pipeline`),
the benchmark harness and the service. See ``docs/architecture.md``.
"""

from __future__ import annotations

from typing import Protocol

from fusion.config import Config
from fusion.core.geodesy import Datum
from fusion.choices import Estimator
from fusion.estimation.init import InitialState
from fusion.estimation.result import Estimate, Health, RunResult
from fusion.estimation.session.setup import ImuNoiseMeta, SensorSetup


class Session(Protocol):
    """What every estimator's session offers."""

    estimator: str

    def push(self, record) -> list[Estimate]:
        """One raw record (:mod:`fusion.core.measurements`); the estimates it produced, oldest first."""
        ...

    def finish(self) -> RunResult:
        """End of the stream: the final smoothing and the result of the whole session."""
        ...

    def health(self) -> Health:
        """The health of the newest estimate (``INITIALISING`` before the first)."""
        ...

    def start_at(self, init: InitialState) -> list[Estimate]:
        """Start from ``init`` instead of initialising from the data (before the first estimate only)."""
        ...


def open_session(estimator: Estimator | str, config: Config | None = None, dataset=None, *,
                 setup: SensorSetup | None = None, datum: Datum | None = None, backend=None,
                 live: bool = False) -> Session:
    """A new session of ``estimator`` (``ekf``, ``isam2``, ``fixed-lag``, ``batch``; ``online`` is a
    fixed-lag session). The sensor metadata comes from ``setup``, else from ``dataset`` (lever arms,
    extrinsics, the IMU noise it declares, its datum). ``backend``: the EKF class (default the numpy one).

    ``live`` (the service's sessions): the session's memory does not hold the drive's estimator state. The
    EKF, fixed-lag and online sessions then keep what their result needs as rows of numbers (the
    trajectories, with the document covariance's diagonal and its east-north term: what the result's files
    and the comparison use) and forget each keyframe once it has left the window; the estimates and the
    written result are the same. (isam2 and batch hold the whole graph by design; ``graph.export_imu_rate``
    needs every IMU sample: those keep everything.)"""
    from fusion.estimation.session.ekf import EkfSession
    from fusion.estimation.session.graph import GraphSession

    cfg = config or Config()
    est = Estimator(estimator)
    if setup is None:
        setup = SensorSetup.from_dataset(dataset) if dataset is not None else SensorSetup()
    if est == Estimator.EKF:
        return EkfSession(cfg, setup, datum, backend, live=live)
    return GraphSession(cfg, setup, est.value, datum, live=live)


__all__ = ["ImuNoiseMeta", "SensorSetup", "Session", "open_session"]
