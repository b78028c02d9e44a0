"""``fusion tune``: run :func:`fusion.estimation.tune.tune` on a prepared dataset, write the tuned config and
its report (atomic), format the table (docs/tuning.md). Reads no ground truth."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

from fusion.config import dump_config
from fusion.errors import EstimatorError
from fusion.estimation.tune import TuneResult, tune
from fusion.fileio.atomic import write_text_atomic


GRAPH_TUNE_MODE = "fixed-lag"  # the cheapest graph mode with the filtered (causal) estimate
GRAPH_COST_CAP = 4.0  # a graph run of a search is stopped past this many times the CPU of its first run
GRAPH_REFINE_BUDGET_S = 1800.0  # the whole-drive refinement's projected CPU above which it is not run [s]
GRAPH_REFINE_RUNS = 8  # the whole-drive runs the projection counts (a refinement takes 2 to about 10)


class _CostCap(Exception):
    pass


def graph_runner(p, span_s: float | None = None, mode: str = GRAPH_TUNE_MODE, cost_cap: float | None = None):
    """``run_graph(cfg)`` for :func:`fusion.estimation.tune.graph_imu_scale`: one graph session over the
    records of ``p`` (the first ``span_s`` seconds after the first IMU sample, or all), without the smoothed
    covariances (not used), returning its GNSS predictions. No ground truth is read (no metrics).
    ``cost_cap``: a run that takes more than this many times the CPU time (user + sys of the process) of the
    first run is stopped and returns None (no candidate: a diverging graph runs slowly)."""
    from dataclasses import replace as dc_replace

    from fusion.estimation.session import open_session
    from fusion.tools.pipeline import replay

    t_end = p.t_start + span_s if span_s else math.inf
    completed: list[float] = []  # the CPU of each completed run [s] (run.cpu_s; the first: the cap's reference)

    def run(cfg):
        cfg = cfg.model_copy(update={"graph": cfg.graph.model_copy(update={
            "smoothed_covariance": False, "export_imu_rate": False})})
        q = dc_replace(p, cfg=cfg)
        c0 = time.process_time()
        limit = c0 + cost_cap * completed[0] if cost_cap and completed else math.inf

        def records():
            for n, r in enumerate(q.records()):
                if float(r.stamp_s) > t_end:
                    continue
                if n % 1000 == 0 and time.process_time() > limit:
                    raise _CostCap
                yield r

        session = open_session(mode, cfg, setup=q.setup(), datum=q.datum)
        try:
            replay(records(), session)
        except (EstimatorError, RuntimeError, _CostCap):  # e.g. no start with these sigmas, GTSAM failed past
            # the smoother's recovery, or over the cost cap: this value is not a candidate
            return None
        completed.append(time.process_time() - c0)  # (not a run that failed early: no reference for the cap)
        return session.gnss_predictions

    run.cpu_s = completed
    return run


class RefineOverBudget(ValueError):
    """The whole-drive refinement would cost more than its budget (``_graph_refine`` keeps the span's result)."""


def budgeted_refine(run_span, run_whole, ratio: float, budget_s: float):
    """``run_whole`` once the projected CPU of the whole-drive refinement is within ``budget_s``: the median CPU
    of ``run_span``'s completed runs x ``ratio`` (the drive's length over the span's) x ``GRAPH_REFINE_RUNS``,
    checked before its first run; over it, :class:`RefineOverBudget` (the span's optimum is kept, with a note)."""
    import statistics

    checked: list[bool] = []

    def run(cfg):
        if not checked:
            if run_span.cpu_s:
                per_run = statistics.median(run_span.cpu_s) * ratio
                if per_run * GRAPH_REFINE_RUNS > budget_s:
                    raise RefineOverBudget(
                        f"the whole-drive refinement would take about {per_run * GRAPH_REFINE_RUNS / 60:.0f} min of "
                        f"CPU ({GRAPH_REFINE_RUNS} runs of about {per_run:.0f} s, projected from the span's runs), "
                        f"over --graph-refine-budget {budget_s / 60:.0f} min")
            checked.append(True)
        return run_whole(cfg)

    return run


def drive_end(p) -> float:
    """The last stamp of any stream of ``p``'s recording [s]."""
    return max((float(s.stamp_s[-1]) for s in p.ds.recording.streams.values() if len(s)), default=p.t_start)


def tune_prepared(p, progress=None, imu_noise: str = "samples", graph_span_s: float | None = None,
                  per_sensor: bool = False, graph_refine: bool = True,
                  graph_refine_budget_s: float = GRAPH_REFINE_BUDGET_S, graph_keyframes: bool = True) -> TuneResult:
    """Tune the noise of a :class:`fusion.tools.pipeline.Prepared` (its config, ablation and VO);
    ``graph_span_s``: the graph's runs (``imu_noise="graph"``) over the first this many seconds only;
    ``per_sensor``: then a scale for the gyroscope and one for the accelerometer (``_graph_stage``);
    ``graph_refine`` (with a span shorter than the drive): then the IMU scale refined over the whole drive
    (``_graph_refine``; its runs capped at ``GRAPH_COST_CAP`` times the first one's CPU; not run when its
    projected CPU is over ``graph_refine_budget_s``, :func:`budgeted_refine`); ``graph_keyframes``: then the
    keyframe grid's rate by the same likelihood (``_graph_keyframe_rate``)."""
    run_graph = graph_runner(p, graph_span_s) if imu_noise == "graph" else None
    refine = None
    end = drive_end(p)
    if imu_noise == "graph" and graph_refine and graph_span_s and p.t_start + graph_span_s < end:
        refine = budgeted_refine(run_graph, graph_runner(p, None, cost_cap=GRAPH_COST_CAP),
                                 (end - p.t_start) / graph_span_s, graph_refine_budget_s)
    return tune(p.inputs(), p.cfg, imu_noise=imu_noise, progress=progress, run_graph=run_graph,
                graph_per_sensor=per_sensor, run_graph_refine=refine, graph_keyframes=graph_keyframes)


def report_json(result: TuneResult) -> str:
    return json.dumps(result.as_dict(), indent=2, allow_nan=True) + "\n"


def write_tuned(out: Path, result: TuneResult) -> list[Path]:
    """``out`` (the complete tuned config) and ``tune_report.json`` beside it, each written atomically."""
    out = Path(out)
    report = out.with_name("tune_report.json")
    return [write_text_atomic(out, header(result) + dump_config(result.config)),
            write_text_atomic(report, report_json(result))]


def header(result: TuneResult) -> str:
    return ("# written by `fusion tune` from the data alone (docs/tuning.md); estimates and their uncertainty:\n"
            + "".join(f"#   {e.key} = {e.value:.4g} (+-{100 * e.rel_sigma:.0f} %, was {e.before:.4g})\n"
                      for e in result.estimates))


def _pct(x: float) -> str:
    return f"{100 * x:.1f} %" if math.isfinite(x) else "inf"


def table(result: TuneResult) -> str:
    """The estimates and the NIS statistics before and after, as text."""
    lines = [f"{'parameter':40s} {'before':>10s} {'tuned':>10s} {'1-sigma':>8s}  method"]
    for e in result.estimates:
        lines.append(f"{e.key:40s} {e.before:10.4g} {e.value:10.4g} {_pct(e.rel_sigma):>8s}  {e.method}")
    lines.append("")
    lines.append(f"{'NIS (EKF, accepted)':22s} {'dof':>4s} {'before':>8s} {'after':>8s} {'n':>7s} {'gated before/after':>19s}")
    for s in sorted(set(result.nis_before) | set(result.nis_after)):
        b, a = result.nis_before.get(s, {}), result.nis_after.get(s, {})
        nan = float("nan")
        lines.append(f"{s:22s} {a.get('dof', b.get('dof', nan)):4.1f} {b.get('mean_nis', nan):8.3f} "
                     f"{a.get('mean_nis', nan):8.3f} {a.get('accepted', 0):7d} "
                     f"{b.get('refused_by_gate', 0):>9d}/{a.get('refused_by_gate', 0):<9d}")
    nll = result.neg_log_likelihood
    lines.append("")
    lines.append(f"-ln L (robust, up to a constant): {nll['before']:.1f} -> {nll['after']:.1f}; "
                 f"{result.evaluations} EKF runs" + (f" and {result.graph_evaluations} graph runs"
                                                     if result.graph_evaluations else "")
                 + f" in {result.wall_s:.1f} s")
    lines += [f"note: {n}" for n in result.notes]
    return "\n".join(lines)
