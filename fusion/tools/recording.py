"""What ``fusion run`` and ``fusion compare`` do to one recording, as library functions (moved out of the CLI
so that ``fusion batch`` runs the very same code): read the config and the dataset, get the VO, pre-process
the inputs, write a run's outputs.

No progress bars or printing here: the CLI passes a progress callback, a batch worker passes none.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from fusion.config import Config
from fusion.estimation.result import RunResult


def parse_outages(values: list[str]) -> tuple[tuple[float, float], ...]:
    """``--gnss-outage T0:T1`` values as ``(t0, t1)`` seconds from the start of the data."""
    from fusion.errors import ConfigError

    out = []
    for v in values:
        try:
            a, b = (float(x) for x in v.split(":"))
        except ValueError:
            raise ConfigError(f"--gnss-outage '{v}': expected T0:T1 in seconds from the start") from None
        if not b > a:
            raise ConfigError(f"--gnss-outage '{v}': T1 must be after T0")
        out.append((a, b))
    return tuple(out)


def vo_for_run(ds, cfg: Config, vo_path: Path | None, no_vo: bool,
               progress: Callable[[float], None] | None = None):
    """``(measurements, body_R_cam, quality)`` for ``run`` and ``compare``: from a file, else computed when the
    dataset has a camera (quality only then)."""
    from fusion.tools.dataset import SensorKind

    cams = [s for s in ds.meta.sensors if s.kind == SensorKind.CAMERA]
    if no_vo or (vo_path is None and not cams):
        return (), None, None
    from fusion.tools.vo_run import body_R_cam, read_vo_measurements, run_vo

    b_R_c = body_R_cam(cams[0]) if cams else None
    if vo_path is not None:
        return tuple(read_vo_measurements(vo_path)), b_R_c, None
    res, _ = run_vo(ds, cfg.vo, progress=progress)
    return tuple(res.measurements), b_R_c, res.quality


def prepare(dataset: Path, config: Path | None, gnss_decimate: int = 1, gnss_outage: list[str] | None = None,
            no_vo: bool = False, vo: Path | None = None, no_wheel: bool = False,
            vo_progress: Callable[[float], None] | None = None):
    """What ``run`` and ``compare`` share: the config, the dataset, the VO and the pre-processed inputs.
    Returns ``(cfg, dataset, inputs, vo_quality, outages)``."""
    from fusion.config import load_config
    from fusion.estimation.inputs import Ablation, prepare_inputs
    from fusion.tools.dataset import read_dataset

    cfg = load_config(config)
    ds = read_dataset(dataset, cfg.validation)
    outages = parse_outages(gnss_outage or [])
    vo_meas, b_R_c, vo_quality = vo_for_run(ds, cfg, vo, no_vo, vo_progress)
    inputs = prepare_inputs(ds, cfg, Ablation(gnss_decimate, outages, no_vo, no_wheel), vo=vo_meas, body_R_cam=b_R_c)
    return cfg, ds, inputs, vo_quality, outages


def outage_windows(ds, inputs, outages) -> list[tuple[float, float]]:
    """GNSS outage windows in absolute time for ``compare``: the dataset's labels plus ``--gnss-outage``."""
    labelled = [(lab.t0_s, lab.t1_s) for lab in ds.meta.labels if lab.kind == "gnss_outage"]
    return labelled + [(inputs.t_start + a, inputs.t_start + b) for a, b in outages]


def write_run(out: Path, estimator: str, result: RunResult, cfg: Config, ds, align: str = "se3"):
    """The files of ``fusion run``: trajectory (and filtered) .tum/.csv, updates.csv, config.yaml, run.json,
    metrics.json when the dataset has ground truth. Each file is written atomically. Returns
    ``(written paths, metrics)``."""
    from fusion.config import dump_config
    from fusion.fileio.atomic import write_text_atomic
    from fusion.tools.outputs import evaluate_result, updates_table, write_json, write_trajectory

    out.mkdir(parents=True, exist_ok=True)
    written = []
    for key, tr in result.trajectories.items():
        stem = "filtered" if key == "filtered" else "trajectory"
        written += write_trajectory(out, stem, tr)
    written.append(write_text_atomic(out / "updates.csv", updates_table(result)))
    written.append(write_text_atomic(out / "config.yaml", dump_config(cfg)))
    summary = {"estimator": estimator, "init": result.init_how, "timing": result.timing, "notes": result.notes}
    metrics = {}
    if ds.recording.ground_truth is not None:
        metrics = evaluate_result(result, ds.recording.ground_truth, align)
        written.append(write_json(out / "metrics.json", metrics))
    written.append(write_json(out / "run.json", summary))
    return written, metrics
