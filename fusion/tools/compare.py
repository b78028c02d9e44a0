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
from fusion.tools.report import HtmlReport, figure

@dataclass
class Comparison:
    runs: dict[str, RunResult] = field(default_factory=dict)  # estimator -> result
    wall_s: dict[str, float] = field(default_factory=dict)
    metrics: dict[str, dict] = field(default_factory=dict)  # trajectory name -> metrics
    outages: list[tuple[float, float]] = field(default_factory=list)  # absolute times

    def trajectories(self) -> dict[str, Trajectory]:
        return {name: tr for r in self.runs.values() for name, tr in r.named_trajectories().items()}


def run_comparison(prepared, estimators: list[str], outages: list[tuple[float, float]], align: str = "se3",
                   progress: Callable[[str, float], None] | None = None, transport=None) -> Comparison:
    """Every estimator on the same records (:class:`fusion.tools.pipeline.Prepared`), each through its own
    session; metrics, consistency and outage drift against the ground truth when there is one."""
    from fusion.tools.pipeline import Transport, run_prepared

    gt = prepared.ds.recording.ground_truth
    comp = Comparison(outages=outages)
    for est in estimators:
        t0 = time.perf_counter()
        comp.runs[est] = run_prepared(prepared, est, align=align, transport=transport or Transport(),
                                      progress=(lambda f, e=est: progress(e, f)) if progress else None)
        comp.wall_s[est] = time.perf_counter() - t0
    if gt is not None:
        for r in comp.runs.values():
            comp.metrics.update(r.metrics or {})
        for name, tr in comp.trajectories().items():
            m = comp.metrics[name]
            s = error_series(tr, gt, m["alignment"])
            if s is not None and s["cov"] is not None:
                m["consistency"] = {"position_horizontal": consistency(s["err"], s["cov"])}
            m["outages"] = outage_drift(tr.t, tr.p_ned, gt.stamp_s, gt.ned_p_body, outages)
    for est, r in comp.runs.items():
        for name in r.named_trajectories():
            if name in comp.metrics:
                comp.metrics[name]["timing"] = {**r.timing, "wall_s": comp.wall_s[est]}
        nis = nis_summary(r)  # only estimators that record their updates (the EKF)
        if nis and est in comp.metrics:
            comp.metrics[est]["nis"] = nis
    return comp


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
                     title: str, vo_quality=None, command: str = "", force: bool = False) -> list[Path]:
    """The comparison's folder, built in a temporary sibling and swapped in at once (``force`` replaces an
    existing non-empty folder): each estimate, each run's updates and health, metrics.json, report.html."""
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
            names.append(write_json(tmp / "metrics.json", comp.metrics).name)
        names.append(_report(comp, inputs, cfg, gt, title, vo_quality, command).write(tmp / "report.html").name)
    return [out / n for n in names]


_PLOT_SCRIPT = """<script>
window.addEventListener('load', function () {
  var imgs = document.querySelectorAll('figure img'), ok = 0;
  imgs.forEach(function (im) { if (im.complete && im.naturalWidth > 0) { ok++; }
                               else { console.error('plot failed to load: ' + im.alt); } });
  document.body.setAttribute('data-plots', imgs.length);
  document.body.setAttribute('data-plots-loaded', ok);
});
</script>"""


def _bands(ax, outages):
    for k, (a, b) in enumerate(outages):
        ax.axvspan(a, b, color="0.85", zorder=0, label="GNSS outage" if k == 0 else None)


def _report(comp: Comparison, inputs: Inputs, cfg: Config, gt: GroundTruth | None, title: str, vo_quality,
            command: str) -> HtmlReport:
    subplots = figure()
    rep = HtmlReport(title)
    if command:
        rep.code(command)
    trajs = comp.trajectories()
    t0 = inputs.t_start
    rel = lambda t: np.asarray(t) - t0  # noqa: E731  (plots in seconds from the start)
    outages = [(a - t0, b - t0) for a, b in comp.outages]
    aligns = {m["align"] for m in comp.metrics.values()}
    align_word = "unaligned" if aligns <= {"none"} else f"after the {'/'.join(sorted(aligns))} alignment of the tables"

    # 1 trajectories on the NED plane
    fig, ax = subplots(figsize=(9, 7))
    if gt is not None:
        ax.plot(gt.ned_p_body[:, 1], gt.ned_p_body[:, 0], "k-", lw=2.5, alpha=0.35, label="ground truth")
    for k, (name, tr) in enumerate(trajs.items()):
        ax.plot(tr.p_ned[:, 1], tr.p_ned[:, 0], "-", lw=1, color=f"C{k}", label=name)
    if inputs.gnss is not None and len(inputs.gnss):
        g = inputs.gnss
        ok = g.reason == ""
        ax.plot(g.ned[ok, 1], g.ned[ok, 0], ".", ms=3, color="0.4", label="GNSS fixes used")
        rejected = _gated_fixes(comp, inputs)
        if (~ok).any():
            ax.plot(g.ned[~ok, 1], g.ned[~ok, 0], "x", ms=5, color="r", label="GNSS refused (status)")
        if len(rejected):
            ax.plot(rejected[:, 1], rejected[:, 0], "x", ms=5, color="m", label="GNSS refused by the EKF gate")
    ax.set(xlabel="east [m]", ylabel="north [m]", aspect="equal", title="trajectories (NED plane)")
    ax.legend(fontsize=7)
    rep.heading("Trajectories")
    rep.figure(fig, "trajectory overlay on the NED plane")

    if gt is not None:
        # 2 metric tables
        rep.heading("Accuracy against the ground truth")
        rows = []
        for name, m in comp.metrics.items():
            a = m["ate"]
            rows.append([name, m["align"], a["rmse"], a["mean"], a["median"], a["max"], a["horizontal"]["rmse"],
                         a["vertical"]["rmse"], a["rotation_deg"]["rmse"], m["rpe"]["translation"]["rmse"], m["t_rel_percent"], m["r_rel_deg_per_100m"]])
        rep.table(["trajectory", "align", "ATE rmse m", "mean", "median", "max", "horizontal", "vertical",
                   "rotation deg", "RPE 100 m", "t_rel %", "r_rel deg/100m"], rows)
        series = {name: error_series(tr, gt, comp.metrics[name]["alignment"]) for name, tr in trajs.items()}
        # 3 error against time
        fig, ax = subplots(figsize=(11, 4))
        _bands(ax, outages)
        for k, (name, s) in enumerate(series.items()):
            if s is not None:
                ax.plot(rel(s["t"]), np.linalg.norm(s["err"], axis=1), lw=0.8, color=f"C{k}", label=name)
        ax.set(xlabel="time [s]", ylabel=f"horizontal error [m] ({align_word})", yscale="log", title="error against time")
        ax.legend(fontsize=7)
        rep.heading("Where each estimator fails")
        rep.figure(fig, "horizontal error against time, GNSS outages shaded")
        if comp.outages:
            rows = [[name, f"{o['t0_s'] - t0:.1f}-{o['t1_s'] - t0:.1f}", o["distance_m"], o["end_m"], o["max_m"],
                     o["end_percent"]] for name, m in comp.metrics.items() for o in m.get("outages", [])]
            rep.table(["trajectory", "outage s", "driven m", "error at end m", "max m", "end % of distance"], rows)
        # 4 3-sigma bounds and NEES
        with_cov = {n: s for n, s in series.items() if s is not None and s["cov"] is not None}
        if with_cov:
            fig, axes = subplots(len(with_cov), 1, figsize=(11, 2.2 * len(with_cov)), sharex=True, squeeze=False)
            for ax, (name, s) in zip(axes[:, 0], with_cov.items()):
                _bands(ax, outages)
                sd = np.sqrt(s["cov"][:, 0, 0])
                ax.fill_between(rel(s["t"]), -3 * sd, 3 * sd, color="C0", alpha=0.25, label="north +-3 sigma")
                ax.plot(rel(s["t"]), s["err"][:, 0], "k-", lw=0.6, label="north error")
                ax.set_ylabel(f"{name} [m]", fontsize=8)
                ax.legend(fontsize=6, loc="upper right")
            axes[-1, 0].set_xlabel("time [s]")
            rep.heading("Can the covariances be trusted?")
            rep.figure(fig, f"north error against the estimator's own 3-sigma bound ({align_word})")
            fig, ax = subplots(figsize=(11, 3.8))
            _bands(ax, outages)
            from fusion.core.metrics import nees

            for k, (name, s) in enumerate(with_cov.items()):
                ax.plot(rel(s["t"]), nees(s["err"], s["cov"]), lw=0.6, color=f"C{k}", label=name)
            from scipy.stats import chi2

            ax.axhline(chi2.ppf(0.95, 2), color="k", ls="--", label="chi-square(2) 95 %")
            ax.set(xlabel="time [s]", ylabel="horizontal position NEES", yscale="log")
            ax.legend(fontsize=7)
            rep.figure(fig, "NEES over time (2-D horizontal position), the 95 % single-sample bound dashed")
            rows = []
            for name, m in comp.metrics.items():
                c = m.get("consistency", {}).get("position_horizontal")
                if c:
                    rows.append([name, c["n"], c["mean"], "%.2f-%.2f" % tuple(c["interval_of_mean"]),
                                 c["share_above_bound"], c["expected_share_above"]])
            rep.table(["trajectory", "samples", "mean NEES (2 ideal)", "95 % interval of the mean", "share above "
                       "the 95 % bound", "expected"], rows)
            rep.paragraph("Samples are correlated in time, so the interval of the mean is optimistic as a test; the "
                          "share above the per-sample bound is the more robust reading.")
        nis = [(est, s, v) for est in comp.runs for s, v in comp.metrics.get(est, {}).get("nis", {}).items()]
        if nis:
            rep.table(["estimator", "sensor", "updates", "accepted", "dof", "mean NIS of accepted", "share above 95 %"],
                      [[e, s, v["updates"], v["accepted_share"], v.get("dof", ""), v.get("mean_nis", float("nan")),
                        v.get("share_above_95", float("nan"))] for e, s, v in nis])

    # 5 sensor timelines
    fig, axes = subplots(2, 1, figsize=(11, 4.5), sharex=True)
    if inputs.gnss is not None and len(inputs.gnss):
        g = inputs.gnss
        ok = g.reason == ""
        axes[0].plot(rel(g.t[ok]), g.sigma_h[ok], ".", ms=2, label="fix used (model sigma)")
        if (~ok).any():
            axes[0].plot(rel(g.t[~ok]), g.sigma_h[~ok], "rx", ms=4, label="refused by status")
        _bands(axes[0], outages)
        axes[0].set(ylabel="GNSS sigma_h [m]", title="GNSS status")
        axes[0].legend(fontsize=7)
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
        axes[1].legend(fontsize=7)
    else:
        axes[1].text(0.5, 0.5, "no VO in this run", ha="center", transform=axes[1].transAxes)
    axes[1].set_xlabel("time [s]")
    rep.heading("Sensor status")
    rep.figure(fig, "GNSS and VO status timelines")

    health = {e: r.health for e, r in comp.runs.items() if r.health}
    if health:
        fig, ax = subplots(figsize=(11, 0.5 + 0.45 * len(health)))
        _bands(ax, outages)
        colours = {"OK": "#2ca02c", "DEGRADED": "#ff7f0e", "DEAD_RECKONING": "#9467bd", "LOST": "#d62728",
                   "INITIALISING": "#7f7f7f"}
        end = max((r.init_t + r.timing.get("data_s", 0.0)) for r in comp.runs.values())
        seen = set()
        for row, (e, rows) in enumerate(health.items()):
            for h, nxt in zip(rows, rows[1:] + [None]):
                t1 = nxt.t if nxt is not None else end
                lab = h.state.value if h.state.value not in seen else None
                seen.add(h.state.value)
                ax.broken_barh([(rel(h.t), max(t1 - h.t, 1e-3))], (row - 0.4, 0.8), color=colours[h.state.value],
                               label=lab)
        ax.set_yticks(range(len(health)), list(health))
        ax.set(xlabel="time [s]", title="health state of each estimate")
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
        rep.heading("Health")
        rep.figure(fig, "health state over time (each row holds until the next; docs/architecture.md)")
        from fusion.tools.outputs import unaided_s

        unaided = {e: unaided_s(r) for e, r in comp.runs.items() if r.health}
        if any(v > 0 for v in unaided.values()):
            rep.paragraph("Unaided (DEAD_RECKONING, no absolute position): " + ", ".join(
                f"{e} {v:.1f} s of {comp.runs[e].timing.get('data_s', float('nan')):.1f} s" for e, v in unaided.items()))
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
    notes = [f"{e}: {n}" for e, r in comp.runs.items() for n in r.notes] + list(inputs.notes)
    if notes:
        rep.heading("Notes")
        for n in notes:
            rep.paragraph(n)
    rep.heading("Resolved configuration")
    rep.code(dump_config(cfg))
    rep.parts.append(_PLOT_SCRIPT)
    return rep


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
