"""``fusion compare``: every estimator on the same inputs and sensor models; metrics, consistency and a
self-contained HTML report.

The plots and the consistency figures use the same alignment as the ATE/RPE tables (``--align``, default
``se3``); ``--align none`` compares in the dataset's frame as is (what a covariance strictly claims to bound,
when the truth is in that frame).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fusion.config import Config, dump_config
from fusion.core.measurements import GroundTruth
from fusion.core.metrics import consistency, outage_drift
from fusion.estimation.inputs import Inputs
from fusion.estimation.result import RunResult, Trajectory
from fusion.fileio.atomic import write_text_atomic
from fusion.tools.outputs import updates_table, write_json, write_trajectory
from fusion.tools.report import HtmlReport, figure, sig3

@dataclass
class Comparison:
    runs: dict[str, RunResult] = field(default_factory=dict)  # estimator -> result
    wall_s: dict[str, float] = field(default_factory=dict)
    metrics: dict[str, dict] = field(default_factory=dict)  # trajectory name -> metrics
    outages: list[tuple[float, float]] = field(default_factory=list)  # absolute times
    summary: dict = field(default_factory=dict)  # the verdict (metrics.json "summary"; :func:`summarise`)
    t_start: float = float("nan")  # the first IMU sample [s]
    t_end: float = float("nan")  # the last IMU sample [s]

    def trajectories(self) -> dict[str, Trajectory]:
        return {name: tr for r in self.runs.values() for name, tr in r.named_trajectories().items()}


def run_comparison(prepared, estimators: list[str], outages: list[tuple[float, float]], align: str = "se3",
                   progress: Callable[[str, float], None] | None = None, transport=None) -> Comparison:
    """Every estimator on the same records (:class:`fusion.tools.pipeline.Prepared`), each through its own
    session; metrics, consistency and outage drift against the ground truth when there is one."""
    from fusion.tools.pipeline import Transport, run_prepared

    gt = prepared.ds.recording.ground_truth
    imu = prepared.ds.recording.first("imu")
    comp = Comparison(outages=outages, t_start=float(imu.stamp_s[0]), t_end=float(imu.stamp_s[-1]))
    for est in estimators:
        t0 = time.perf_counter()
        comp.runs[est] = run_prepared(prepared, est, align=align, transport=transport or Transport(),
                                      progress=(lambda f, e=est: progress(e, f)) if progress else None)
        comp.wall_s[est] = time.perf_counter() - t0
    worst = {}
    if gt is not None:
        for r in comp.runs.values():
            comp.metrics.update(r.metrics or {})
        for name, tr in comp.trajectories().items():
            m = comp.metrics[name]
            s = error_series(tr, gt, m["alignment"])
            if s is not None and s["cov"] is not None:
                m["consistency"] = {"position_horizontal": consistency(s["err"], s["cov"])}
            if s is not None:
                worst[name] = worst_interval(s["t"], np.linalg.norm(s["err"], axis=1))
            m["outages"] = outage_drift(tr.t, tr.p_ned, gt.stamp_s, gt.ned_p_body, outages)
    for est, r in comp.runs.items():
        for name in r.named_trajectories():
            if name in comp.metrics:
                comp.metrics[name]["timing"] = {**r.timing, "wall_s": comp.wall_s[est]}
        nis = nis_summary(r)  # only estimators that record their updates (the EKF)
        if nis and est in comp.metrics:
            comp.metrics[est]["nis"] = nis
    if gt is not None:
        comp.summary = summarise(comp, gt, worst)
    return comp


def worst_interval(t: np.ndarray, err: np.ndarray, window_s: float | None = None) -> dict | None:
    """The window of ``window_s`` (default: a tenth of the span, 5 to 30 s) with the largest mean horizontal
    error: its start and end [s, absolute], the mean and the max error in it [m]."""
    if len(t) < 2:
        return None
    span = float(t[-1] - t[0])
    w = window_s if window_s is not None else float(np.clip(span / 10, 5.0, 30.0))
    w = min(w, span)
    c = np.concatenate([[0.0], np.cumsum(err)])
    j = np.searchsorted(t, t + w, side="right")  # window [t_i, t_i + w] holds samples i..j-1
    valid = t + w <= t[-1] + 1e-9
    if not valid.any():
        valid[0] = True
    n = np.maximum(j - np.arange(len(t)), 1)
    mean = np.where(valid, (c[j] - c[:-1]) / n, -np.inf)
    i = int(np.argmax(mean))
    jj = max(int(j[i]), i + 1)
    return {"t0_s": float(t[i]), "t1_s": float(t[i] + w), "mean_m": float(mean[i]), "max_m": float(err[i:jj].max())}


_ALIGN_WHY = {
    "se3": "rigid (rotation + translation) fit of the whole trajectory onto the truth: removes the frame offset "
           "between the estimate and the truth, not the drift",
    "posyaw": "translation + rotation about the vertical only: right for a level GNSS/INS estimate (NED)",
    "sim3": "rigid + scale: for an estimate with an unknown scale (monocular VO)",
    "none": "no alignment: the absolute error in the dataset's NED frame (what the covariance claims to bound)",
}


def _alignment_why(requested: str, used: str) -> str:
    if used == requested:
        return f"{used}: {_ALIGN_WHY.get(used, used)}"
    return (f"{used} ({requested} requested): the reference is nearly straight, so the roll about the path is "
            f"undetermined; {_ALIGN_WHY.get(used.split('-')[0], used)}")


def summarise(comp: Comparison, gt: GroundTruth, worst: dict[str, dict | None]) -> dict:
    """The verdict of a comparison (``metrics.json`` ``summary``): the best trajectory by the horizontal ATE
    RMSE (the figure that counts for a vehicle; the vertical of a single-antenna GNSS is poorly observed),
    its ratio to the EKF's, the span each covers and each estimator's initialisation delay, the alignment and
    why, whether the vertical dominates the 3-D figure, and the worst interval of each trajectory."""
    m = comp.metrics
    horiz = {n: float(v["ate"]["horizontal"]["rmse"]) for n, v in m.items()}
    finite = {n: v for n, v in horiz.items() if np.isfinite(v)}
    if not finite:
        return {}
    best = min(finite, key=finite.get)
    best_3d = min((n for n in m if np.isfinite(m[n]["ate"]["rmse"])), key=lambda n: m[n]["ate"]["rmse"], default=best)
    owner = {name: est for est, r in comp.runs.items() for name in r.named_trajectories()}
    ekf = finite.get("ekf")
    ratio = ekf / finite[best] if ekf is not None and finite[best] > 0 else None
    t0 = comp.t_start
    truth_span = float(min(gt.stamp_s[-1], comp.t_end) - max(gt.stamp_s[0], t0))
    per = {}
    for name, v in m.items():
        r = comp.runs[owner[name]]
        w = worst.get(name)
        per[name] = {"estimator": owner[name], "horizontal_m": horiz[name], "ate_3d_m": float(v["ate"]["rmse"]),
                     "vertical_m": float(v["ate"]["vertical"]["rmse"]), "covered_s": float(v.get("duration_s", np.nan)),
                     "init_delay_s": float(r.init_t - t0),
                     "worst_interval": None if w is None else {**w, "t0_s": w["t0_s"] - t0, "t1_s": w["t1_s"] - t0,
                                                               "after_start": bool(w["t0_s"] - r.init_t < 1.0)}}
    dominated = [n for n, v in per.items() if v["vertical_m"] > v["horizontal_m"]]
    warnings = []
    if dominated and (best_3d != best or len(dominated) * 2 >= len(per)):
        worst_v = max(dominated, key=lambda n: per[n]["vertical_m"] / max(per[n]["horizontal_m"], 1e-9))
        warnings.append(f"the vertical error dominates the 3-D ATE ({worst_v}: vertical {sig3(per[worst_v]['vertical_m'])} m "
                        f"against horizontal {sig3(per[worst_v]['horizontal_m'])} m)"
                        + (f"; by the 3-D ATE {best_3d} would look best, horizontally {best} is" if best_3d != best
                           else "") + "; this verdict ranks by the horizontal ATE")
    aligns = {(v["align_requested"], v["align"]) for v in m.values()}
    req, used = (m[best]["align_requested"], m[best]["align"])
    return {"best": best, "figure": "ate.horizontal.rmse", "best_m": finite[best],
            "ratio_to_ekf": ratio, "best_3d": best_3d,
            "covered_s": per[best]["covered_s"], "data_s": float(comp.t_end - t0), "truth_s": truth_span,
            "init_delay_s": per[best]["init_delay_s"],
            "alignment": {"requested": req, "used": used, "why": _alignment_why(req, used),
                          "per_trajectory": {n: v["align"] for n, v in m.items()} if len(aligns) > 1 else None},
            "vertical_dominates": dominated, "warnings": warnings, "trajectories": per}


def error_series(tr: Trajectory, gt: GroundTruth, alignment: dict | None = None) -> dict | None:
    """North/east error at the estimate times inside the truth's span, and the north/east position
    covariance (the document state's P_E, P_N block) when the estimator gives one.

    ``alignment`` (``metrics["alignment"]``: R, t, scale) is applied to the estimate first, and its rotation
    to the covariance, so a truth given in a slightly different frame (comma2k19, the rover's UTM) does not
    count as estimator error; ``None`` or ``--align none`` compares in the dataset's frame as is."""
    m = (tr.t >= gt.stamp_s[0]) & (tr.t <= gt.stamp_s[-1])
    if m.sum() < 2:
        return None
    p = tr.p_ned[m]
    R2 = np.eye(2)
    if alignment is not None:
        R, t, c = np.asarray(alignment["R"]), np.asarray(alignment["t"]), float(alignment["scale"])
        p = c * p @ R.T + t
        R2 = c * R[:2, :2]
    ref = np.column_stack([np.interp(tr.t[m], gt.stamp_s, gt.ned_p_body[:, k]) for k in range(3)])
    err = p[:, :2] - ref[:, :2]  # north, east
    t = tr.t[m]
    cov = None
    if tr.doc_cov is not None:
        c = tr.doc_cov[m][:, :2, :2][:, ::-1, ::-1]  # document order (E, N) -> (N, E)
        c = np.einsum("ij,njk,lk->nil", R2, c, R2)
        ok = np.all(np.isfinite(c.reshape(len(c), -1)), 1)
        ok[ok] &= np.linalg.det(c[ok]) > 0
        if ok.sum() >= 2:
            err, cov, t, ref = err[ok], c[ok], t[ok], ref[ok]
    return {"t": t, "err": err, "cov": cov, "ref": ref}


def nis_summary(r: RunResult) -> dict:
    """Per sensor: number of updates, accepted share, mean NIS of the accepted ones and its chi-square bound."""
    from scipy.stats import chi2

    out = {}
    sensors = sorted({u.sensor for u in r.updates})
    for s in sensors:
        ups = [u for u in r.updates if u.sensor == s]
        acc = [u for u in ups if u.accepted and np.isfinite(u.nis) and u.dof > 0]
        if not ups:
            continue
        entry = {"updates": len(ups), "accepted_share": float(np.mean([u.accepted for u in ups]))}
        if acc:
            dof = int(np.median([u.dof for u in acc]))
            entry.update({"dof": dof, "mean_nis": float(np.mean([u.nis for u in acc])),
                          "share_above_95": float(np.mean([u.nis > chi2.ppf(0.95, u.dof) for u in acc]))})
        out[s] = entry
    return out


# ------------------------------------------------------------------------------------------------ writing
def write_comparison(out: Path, comp: Comparison, inputs: Inputs, cfg: Config, gt: GroundTruth | None,
                     title: str, vo_quality=None, command: str = "", force: bool = False,
                     plot: list[str] | None = None) -> list[Path]:
    """The comparison's folder, built in a temporary sibling and swapped in at once (``force`` replaces an
    existing non-empty folder): each estimate, each run's updates and health, metrics.json (its ``summary``
    first), report.html. ``plot``: the trajectories or estimators the figures draw (default: all)."""
    from fusion.fileio.atomic import atomic_directory
    from fusion.tools.outputs import health_table

    names = []
    with atomic_directory(out, overwrite=force) as tmp:
        for name, tr in comp.trajectories().items():
            names += [p.name for p in write_trajectory(tmp, name, tr)]
        for est, r in comp.runs.items():
            if r.updates:
                names.append(write_text_atomic(tmp / f"{est}-updates.csv", updates_table(r)).name)
            if r.health:
                names.append(write_text_atomic(tmp / f"{est}-health.csv", health_table(r)).name)
        if comp.metrics:
            doc = ({"summary": comp.summary} if comp.summary else {}) | comp.metrics
            names.append(write_json(tmp / "metrics.json", doc).name)
        rep = _report(comp, inputs, cfg, gt, title, vo_quality, command, plot)
        names.append(rep.write(tmp / "report.html").name)
    return [out / n for n in names]


def plot_selection(comp: Comparison, plot: list[str] | None) -> list[str]:
    """The trajectory names ``--plot`` selects: a trajectory's name, or an estimator's (all its trajectories);
    the CLI checks the names first."""
    names = list(comp.trajectories())
    if not plot:
        return names
    owner = {name: est for est, r in comp.runs.items() for name in r.named_trajectories()}
    return [n for n in names if n in plot or owner[n] in plot]


_PLOT_SCRIPT = """<script>
window.addEventListener('load', function () {
  var imgs = document.querySelectorAll('figure img'), ok = 0;
  imgs.forEach(function (im) { if (im.complete && im.naturalWidth > 0) { ok++; }
                               else { console.error('plot failed to load: ' + im.alt); } });
  document.body.setAttribute('data-plots', imgs.length);
  document.body.setAttribute('data-plots-loaded', ok);
  var v = document.getElementById('verdict'), r = v ? v.getBoundingClientRect() : null;
  document.body.setAttribute('data-verdict-visible',
    r && r.height > 0 && r.width > 0 && r.top < window.innerHeight && getComputedStyle(v).visibility === 'visible'
      ? 'yes' : 'no');
});
</script>"""

_HEALTH_COLOURS = {"OK": "#2ca02c", "DEGRADED": "#ff7f0e", "DEAD_RECKONING": "#9467bd", "LOST": "#d62728",
                   "INITIALISING": "#7f7f7f"}


def _bands(ax, outages, label: bool = True):
    for k, (a, b) in enumerate(outages):
        ax.axvspan(a, b, color="0.85", zorder=0, label="GNSS outage" if k == 0 and label else None)


def _legend_outside(ax, **kw) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, **kw)


class _Style:
    """One colour per estimator across every figure; its filtered estimate dashed, the smoothed one solid."""

    def __init__(self, comp: Comparison):
        self.owner = {name: est for est, r in comp.runs.items() for name in r.named_trajectories()}
        self.colour = {est: f"C{k}" for k, est in enumerate(comp.runs)}

    def __call__(self, name: str) -> dict:
        filtered = name.endswith("-filtered")
        return {"color": self.colour[self.owner[name]], "ls": "--" if filtered else "-", "lw": 0.9 if filtered else 1.2}


def _verdict(rep: HtmlReport, comp: Comparison) -> None:
    s = comp.summary
    if not s:
        rep.verdict("Verdict", ["no ground truth: the report shows the estimates, the sensors and the health, "
                                "not their accuracy"])
        return
    best, per = s["best"], s["trajectories"]
    b = per[best]
    head = f"{best}: {sig3(s['best_m'])} m horizontal ATE RMSE"
    if s["ratio_to_ekf"] is not None and best != "ekf":
        head += f", {sig3(s['ratio_to_ekf'])}x better than the EKF ({sig3(per['ekf']['horizontal_m'])} m)"
    elif best == "ekf" and len(per) > 1:
        head += " (the EKF is the best here)"
    lines = [head]
    others = sorted((n for n in per if n != best), key=lambda n: per[n]["horizontal_m"])
    if others:
        lines.append("others: " + ", ".join(f"{n} {sig3(per[n]['horizontal_m'])} m" for n in others))
    lines.append(f"covered: {sig3(b['covered_s'])} s of the {sig3(s['truth_s'])} s with ground truth "
                 f"({sig3(s['data_s'])} s of data); initialisation after {sig3(b['init_delay_s'])} s"
                 + (" (smoothed back over the stretch before it)"
                    if b["covered_s"] > s["data_s"] - b["init_delay_s"] + 0.5 else "")
                 + "".join(f"; {e} after {sig3(per[e]['init_delay_s'])} s" for e in comp.runs
                           if e in per and e != best and abs(per[e]['init_delay_s'] - b['init_delay_s']) > 0.05))
    a = s["alignment"]
    lines.append(f"alignment: {a['why']}")
    if a.get("per_trajectory"):
        lines.append("alignment per trajectory: " + ", ".join(f"{n} {v}" for n, v in a["per_trajectory"].items()))
    worst = [f"{n} {sig3(w['t0_s'])}-{sig3(w['t1_s'])} s (mean {sig3(w['mean_m'])} m, max {sig3(w['max_m'])} m"
             + (", just after the start)" if w["after_start"] else ")")
             for n, v in per.items() if (w := v["worst_interval"])]
    if worst:
        lines.append("worst interval (largest mean horizontal error): " + "; ".join(worst))
    rep.verdict("Verdict", lines, [f"warning: {w}" for w in s["warnings"]])


def _report(comp: Comparison, inputs: Inputs, cfg: Config, gt: GroundTruth | None, title: str, vo_quality,
            command: str, plot: list[str] | None = None) -> HtmlReport:
    subplots = figure()
    rep = HtmlReport(title)
    _verdict(rep, comp)
    if command:
        rep.code(command)
    style = _Style(comp)
    shown = plot_selection(comp, plot)
    trajs = {n: tr for n, tr in comp.trajectories().items() if n in shown}
    t0 = inputs.t_start
    rel = lambda t: np.asarray(t) - t0  # noqa: E731  (plots in seconds from the start)
    outages = [(a - t0, b - t0) for a, b in comp.outages]
    aligns = {m["align"] for m in comp.metrics.values()}
    align_word = "unaligned" if aligns <= {"none"} else f"after the {'/'.join(sorted(aligns))} alignment of the tables"
    shaded = ", GNSS outages shaded" if outages else ""

    # 1 trajectories on the NED plane: equal scales, the legend outside the axes
    from matplotlib.ticker import MaxNLocator

    fig, ax = subplots(figsize=(10, 7))
    if gt is not None:
        ax.plot(gt.ned_p_body[:, 1], gt.ned_p_body[:, 0], "k-", lw=2.5, alpha=0.35, label="ground truth")
    for name, tr in trajs.items():
        ax.plot(tr.p_ned[:, 1], tr.p_ned[:, 0], label=name, **style(name))
    if inputs.gnss is not None and len(inputs.gnss):
        g = inputs.gnss
        ok = g.reason == ""
        ax.plot(g.ned[ok, 1], g.ned[ok, 0], ".", ms=3, color="0.4", label="GNSS fixes used")
        rejected = _gated_fixes(comp, inputs)
        if (~ok).any():
            ax.plot(g.ned[~ok, 1], g.ned[~ok, 0], "x", ms=5, color="r", label="GNSS refused (status)")
        if len(rejected):
            ax.plot(rejected[:, 1], rejected[:, 0], "x", ms=5, color="m", label="GNSS refused by the EKF gate")
    ax.set(xlabel="east [m]", ylabel="north [m]", title="trajectories (NED plane)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.xaxis.set_major_locator(MaxNLocator(7))
    ax.yaxis.set_major_locator(MaxNLocator(7))
    ax.ticklabel_format(useOffset=False, style="plain")
    _legend_outside(ax)
    rep.heading("Trajectories")
    rep.figure(fig, "trajectory overlay on the NED plane (equal scales; filtered dashed, smoothed solid)")

    health = {e: r.health for e, r in comp.runs.items() if r.health}
    if gt is not None:
        # 2 metric tables
        rep.heading("Accuracy against the ground truth")
        rows = []
        for name, m in comp.metrics.items():
            a = m["ate"]
            rows.append([name, m["align"], a["horizontal"]["rmse"], a["rmse"], a["mean"], a["median"], a["max"],
                         a["vertical"]["rmse"], a["rotation_deg"]["rmse"], m["rpe"]["translation"]["rmse"],
                         m["t_rel_percent"], m["r_rel_deg_per_100m"]])
        rep.table(["trajectory", "align", "ATE horizontal rmse m", "3-D rmse m", "mean m", "median m", "max m",
                   "vertical rmse m", "rotation rmse deg", "RPE 100 m rmse m", "t_rel %", "r_rel deg/100m"], rows)
        series = {name: error_series(tr, gt, comp.metrics[name]["alignment"]) for name, tr in trajs.items()}
        # 3 error against time: one panel per estimator (shared scales), the health band under them
        by_est: dict[str, list[str]] = {}
        for name, s in series.items():
            if s is not None:
                by_est.setdefault(style.owner[name], []).append(name)
        if by_est:
            n = len(by_est) + (1 if health else 0)
            ratios = [2.0] * len(by_est) + ([0.25 + 0.2 * len(health)] if health else [])
            fig, axes = subplots(n, 1, figsize=(11, 1.9 * len(by_est) + (0.5 + 0.3 * len(health) if health else 0)),
                                 sharex=True, squeeze=False, gridspec_kw={"height_ratios": ratios})
            axes = axes[:, 0]
            err_axes = axes[:len(by_est)]
            for ax in err_axes[1:]:
                ax.sharey(err_axes[0])
            for ax, (est, names) in zip(err_axes, by_est.items()):
                _bands(ax, outages, ax is err_axes[0])
                for name in names:
                    e = np.linalg.norm(series[name]["err"], axis=1)
                    ax.plot(rel(series[name]["t"]), np.maximum(e, 1e-3), label=name, **style(name))
                ax.set_yscale("log")
                ax.set_ylabel("[m]", fontsize=8)
                ax.grid(True, which="major", alpha=0.3)
                _legend_outside(ax)
            err_axes[0].set_title(f"horizontal error against time ({align_word})")
            if health:
                _health_band(axes[-1], health, comp, rel, outages)
            axes[-1].set_xlabel("time [s]")
            rep.heading("Where each estimator fails")
            rep.figure(fig, "horizontal error against time, one panel per estimator (filtered dashed, smoothed "
                       f"solid){shaded}" + ("; under it the health state of each estimate (each row holds until "
                                            "the next; docs/architecture.md)" if health else ""))
        if comp.outages:
            rows = [[name, f"{sig3(o['t0_s'] - t0)}-{sig3(o['t1_s'] - t0)}", o["distance_m"], o["end_m"], o["max_m"],
                     o["end_percent"]] for name, m in comp.metrics.items() for o in m.get("outages", [])]
            rep.table(["trajectory", "outage s", "driven m", "error at end m", "max m", "end % of distance"], rows)
        # 4 3-sigma bounds and NEES
        with_cov = {n: s for n, s in series.items() if s is not None and s["cov"] is not None}
        if with_cov:
            fig, axes = subplots(len(with_cov), 1, figsize=(11, 2.2 * len(with_cov)), sharex=True, sharey=True,
                                 squeeze=False)
            for ax, (name, s) in zip(axes[:, 0], with_cov.items()):
                _bands(ax, outages, ax is axes[0, 0])
                sd = np.sqrt(s["cov"][:, 0, 0])
                ax.fill_between(rel(s["t"]), -3 * sd, 3 * sd, color=style(name)["color"], alpha=0.25,
                                label="north +-3 sigma")
                ax.plot(rel(s["t"]), s["err"][:, 0], "k-", lw=0.6, label="north error")
                ax.set_ylabel(f"{name} [m]", fontsize=8)
                _legend_outside(ax)
            axes[-1, 0].set_xlabel("time [s]")
            rep.heading("Can the covariances be trusted?")
            rep.figure(fig, f"north error against the estimator's own 3-sigma bound ({align_word}; one y-scale)")
            fig, ax = subplots(figsize=(11, 3.8))
            _bands(ax, outages)
            from fusion.core.metrics import nees

            for name, s in with_cov.items():
                ax.plot(rel(s["t"]), nees(s["err"], s["cov"]), label=name, **{**style(name), "lw": 0.6})
            from scipy.stats import chi2

            ax.axhline(chi2.ppf(0.95, 2), color="k", ls=":", label="chi-square(2) 95 %")
            ax.set(xlabel="time [s]", ylabel="horizontal position NEES", yscale="log")
            _legend_outside(ax)
            rep.figure(fig, "NEES over time (2-D horizontal position), the 95 % single-sample bound dotted")
            rows = []
            for name, m in comp.metrics.items():
                c = m.get("consistency", {}).get("position_horizontal")
                if c:
                    rows.append([name, c["n"], c["mean"], "-".join(sig3(x) for x in c["interval_of_mean"]),
                                 c["share_above_bound"], c["expected_share_above"]])
            rep.table(["trajectory", "samples", "mean NEES (2 ideal)", "95 % interval of the mean", "share above "
                       "the 95 % bound", "expected"], rows)
            rep.paragraph("Samples are correlated in time, so the interval of the mean is optimistic as a test; the "
                          "share above the per-sample bound is the more robust reading.")
    elif health:
        fig, ax = subplots(figsize=(11, 0.6 + 0.45 * len(health)))
        _health_band(ax, health, comp, rel, outages)
        ax.set_xlabel("time [s]")
        rep.heading("Health")
        rep.figure(fig, "health state of each estimate over time (each row holds until the next)")
    _update_table(rep, comp)

    # 5 sensor timelines
    vo_updates = {e: [u for u in r.updates if u.sensor in ("vo", "vo_position")] for e, r in comp.runs.items()}
    vo_updates = {e: u for e, u in vo_updates.items() if u}
    fig, axes = subplots(3 if vo_updates else 2, 1, figsize=(11, 6.5 if vo_updates else 4.5), sharex=True)
    if inputs.gnss is not None and len(inputs.gnss):
        g = inputs.gnss
        ok = g.reason == ""
        axes[0].plot(rel(g.t[ok]), g.sigma_h[ok], ".", ms=2, label="fix used (model sigma)")
        if (~ok).any():
            axes[0].plot(rel(g.t[~ok]), g.sigma_h[~ok], "rx", ms=4, label="refused by status")
        _bands(axes[0], outages)
        axes[0].set(ylabel="GNSS sigma_h [m]", title="GNSS status")
        _legend_outside(axes[0])
    else:
        axes[0].text(0.5, 0.5, "no GNSS", ha="center", transform=axes[0].transAxes)
    if vo_quality:
        tq = rel([q.t for q in vo_quality])
        axes[1].plot(tq, [q.tracked for q in vo_quality], "-", lw=0.7, label="tracked features")
        kf = [q for q in vo_quality if q.keyframe and q.inliers]
        axes[1].plot(rel([q.t for q in kf]), [q.inliers for q in kf], ".", ms=2, label="inliers at keyframes")
        bad = [q for q in vo_quality if q.status not in ("ok", "tracking", "first")]
        if bad:
            axes[1].plot(rel([q.t for q in bad]), [0] * len(bad), "rx", ms=5, label="degenerate / failed")
        axes[1].set(ylabel="VO", title="VO quality")
        _legend_outside(axes[1])
    elif vo_updates:
        axes[1].text(0.5, 0.5, "VO measurements in this run, no per-frame quality (vo_quality.csv) with them",
                     ha="center", transform=axes[1].transAxes)
    else:
        axes[1].text(0.5, 0.5, "no VO in this run", ha="center", transform=axes[1].transAxes)
    if vo_updates:
        ax = axes[2]
        for row, (e, ups) in enumerate(vo_updates.items()):
            acc = [u.t for u in ups if u.accepted]
            ref = [u.t for u in ups if not u.accepted]
            ax.plot(rel(acc), [row] * len(acc), "|", ms=6, color=style.colour[e], label=f"{e} used" if acc else None)
            if ref:
                ax.plot(rel(ref), [row] * len(ref), "x", ms=5, color="r", label="refused" if row == 0 else None)
        ax.set_yticks(range(len(vo_updates)), list(vo_updates))
        ax.set_ylim(len(vo_updates) - 0.4, -0.6)
        ax.set(title="VO measurements each estimator used or refused")
        _legend_outside(ax)
    axes[-1].set_xlabel("time [s]")
    rep.heading("Sensor status")
    rep.figure(fig, "GNSS and VO status timelines")

    from fusion.tools.outputs import unaided_s

    unaided = {e: unaided_s(r) for e, r in comp.runs.items() if r.health}
    if any(v > 0 for v in unaided.values()):
        rep.paragraph("Unaided (DEAD_RECKONING, no absolute position): " + ", ".join(
            f"{e} {v:.1f} s of {comp.runs[e].timing.get('data_s', float('nan')):.1f} s" for e, v in unaided.items()))
    events = [[e, float(rel(h.t)), ev] for e, r in comp.runs.items() for h in r.health for ev in h.events]
    if events:
        rep.heading("Sensor exclusions and re-admissions")
        rep.paragraph("The health monitor excludes a sensor whose measurements fail a check (a position repeated "
                      "while moving, a wheel speed stuck at zero or inconsistent with the GNSS speed, ...); no "
                      "estimator applies it until it is re-admitted (health.csv, columns sensor and events).")
        rep.table(["estimator", "t [s]", "event"], events)
    warn: dict[str, dict[str, float]] = {}
    for e, r in comp.runs.items():  # each observability warning: the time it was current (rows hold until the next)
        rows = r.health
        for h, nxt in zip(rows, rows[1:] + rows[-1:]):
            for w in h.warnings:
                key = w.split(":")[0]
                warn.setdefault(e, {})[key] = warn.get(e, {}).get(key, 0.0) + max(nxt.t - h.t, 0.0)
    if warn:
        rep.heading("Observability warnings")
        rep.paragraph("What the data leaves unobservable, and for how long (health.csv, column warnings).")
        rep.table(["estimator", "warning", "time s"], [[e, k, v] for e, d in warn.items() for k, v in d.items()])
    modelling = next((r.info.get("modelling") for r in comp.runs.values() if r.info.get("modelling")), None)
    if modelling:
        rep.heading("How each estimator models the sensors")
        rep.paragraph("Every estimator got the same records; these are the remaining differences in how a sensor "
                      "is modelled.")
        rep.table(["sensor", "EKF", "graph"], [[m["sensor"], m["ekf"], m["graph"]] for m in modelling])

    rep.heading("Run times")
    rep.table(["estimator", "wall s", "data s", "x real time", "update p50 ms", "update p99 ms"],
              [[e, comp.wall_s[e], r.timing.get("data_s", float("nan")), r.timing.get("realtime_factor", float("nan")),
                r.timing.get("update_ms_p50", float("nan")), r.timing.get("update_ms_p99", float("nan"))]
               for e, r in comp.runs.items()])
    notes = notes_by_estimator(comp)
    if notes or inputs.notes:
        rep.heading("Notes")
        for e, ns in notes.items():
            rep.heading(e, 3)
            rep.items(ns)
        if inputs.notes:
            rep.heading("inputs", 3)
            rep.items(list(dict.fromkeys(inputs.notes)))
    rep.heading("Resolved configuration")
    rep.code(dump_config(cfg))
    rep.parts.append(_PLOT_SCRIPT)
    return rep


def notes_by_estimator(comp: Comparison) -> dict[str, list[str]]:
    """Each estimator's notes, once each, without a repeated ``estimator:`` prefix."""
    out = {}
    for e, r in comp.runs.items():
        seen = []
        for n in r.notes:
            while n.startswith(f"{e}: "):
                n = n[len(e) + 2:]
            if n not in seen:
                seen.append(n)
        if seen:
            out[e] = seen
    return out


def _health_band(ax, health: dict, comp: Comparison, rel, outages) -> None:
    end = max((r.init_t + r.timing.get("data_s", 0.0)) for r in comp.runs.values())
    seen = set()
    _bands(ax, outages, False)
    for row, (e, rows) in enumerate(health.items()):
        for h, nxt in zip(rows, rows[1:] + [None]):
            t1 = nxt.t if nxt is not None else end
            lab = h.state.value if h.state.value not in seen else None
            seen.add(h.state.value)
            ax.broken_barh([(float(rel(h.t)), max(t1 - h.t, 1e-3))], (row - 0.4, 0.8),
                           color=_HEALTH_COLOURS[h.state.value], label=lab)
    ax.set_yticks(range(len(health)), list(health), fontsize=7)
    ax.set_ylim(len(health) - 0.5, -0.5)  # the first estimator on top
    ax.set_title("health", fontsize=8, loc="left")
    _legend_outside(ax)


def _update_table(rep: HtmlReport, comp: Comparison) -> None:
    """Per estimator and sensor: the measurements used and refused (the graph's robust kernel weighs a factor
    instead of gating it, so it has no NIS)."""
    rows = []
    for e, r in comp.runs.items():
        nis = comp.metrics.get(e, {}).get("nis", {}) if comp.metrics else nis_summary(r)
        for sensor in sorted({u.sensor for u in r.updates}):
            ups = [u for u in r.updates if u.sensor == sensor]
            acc = sum(u.accepted for u in ups)
            reasons = {}
            for u in ups:
                if not u.accepted:
                    reasons[u.reason] = reasons.get(u.reason, 0) + 1
            v = nis.get(sensor, {})
            gated = "mean_nis" in v
            rows.append([e, sensor, len(ups), acc, ", ".join(f"{k} {n}" for k, n in sorted(reasons.items())) or "none",
                         v.get("dof", "") if gated else "", v["mean_nis"] if gated else "no gate (robust kernel)"
                         if e != "ekf" else "", v.get("share_above_95", float("nan")) if gated else ""])
    if rows:
        rep.heading("Measurements used and refused")
        rep.table(["estimator", "sensor", "measurements", "used", "refused (reason count)", "dof",
                   "mean NIS of the used", "share above 95 %"], rows)


def _gated_fixes(comp: Comparison, inputs: Inputs) -> np.ndarray:
    """North/east of the usable fixes that an estimator's NIS gate refused (the EKF records its updates)."""
    g = inputs.gnss
    times = sorted({u.t for r in comp.runs.values() for u in r.updates
                    if u.sensor == "gnss" and not u.accepted and u.reason == "nis"})
    if not times or g is None:
        return np.zeros((0, 2))
    idx = np.clip(np.searchsorted(g.t, times), 0, len(g.t) - 1)
    idx = idx[np.isclose(g.t[idx], times, atol=1e-6)]
    return g.ned[idx, :2]
