"""One entry point for every estimator (no IO): ``run_estimator(name, inputs, cfg)``."""

from __future__ import annotations

from collections.abc import Callable
from enum import StrEnum

from fusion.config import Config
from fusion.estimation.inputs import Inputs
from fusion.estimation.result import RunResult


class Estimator(StrEnum):
    EKF = "ekf"
    ISAM2 = "isam2"
    FIXED_LAG = "fixed-lag"
    BATCH = "batch"
    ONLINE = "online"


def run_estimator(name: Estimator | str, inputs: Inputs, cfg: Config,
                  progress: Callable[[float], None] | None = None) -> RunResult:
    name = Estimator(name)
    if name == Estimator.EKF:
        from fusion.estimation.ekf_runner import run_ekf

        return run_ekf(inputs, cfg.ekf, progress)
    from fusion.estimation.graph import run_graph

    return run_graph(inputs, cfg, name.value, progress)
