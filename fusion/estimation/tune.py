"""Noise parameters estimated from the data alone (no IO, no ground truth): ``fusion tune`` (docs/tuning.md).

Three estimators, each on what identifies its parameters:

- **IMU white noise** (``sensors.imu.*_noise_density``): from the IMU samples themselves. The second
  difference ``x[k+1] - 2 x[k] + x[k-1]`` of white noise of standard deviation ``s`` has variance ``6 s^2``;
  a vehicle's motion contributes ``(x'' dt^2)^2``, negligible at IMU rates. ``s`` is taken robustly (median
  absolute deviation) per axis and the density is ``s / sqrt(rate)``. The random walks cannot be told apart
  from the motion on a drive: they keep their ratio to the density (they are scaled with it).
- **Measurement and process noise of the EKF** (GNSS horizontal sigma, wheel-speed sigma, VO and VO-position
  sigma scales, the EKF's residual accelerometer and gyro bias): maximum marginal likelihood of the EKF's
  innovations, the prediction-error decomposition (Schweppe 1965, Mehra 1970; Harvey 1989, ch. 3.4):
  ``-ln L = 1/2 sum_k (ln det S_k + y_k' S_k^-1 y_k)`` over every update of the run, minimised over the
  logarithms of the parameters by Nelder-Mead (scipy), each evaluation one run of the C++ batch EKF. The
  gates are widened during tuning and a large NIS enters through Huber's rho (quadratic to 3 sigma, then
  linear in the Mahalanobis distance): a refused update would otherwise leave the sum and bias it towards
  small sigmas. The uncertainty of each estimate is that of the curvature of ``-ln L`` at the optimum
  (the inverse Hessian in log-parameters, by central differences).
- **IMU noise for the graph** (``imu_noise="graph"``): one scale of the IMU densities and random walks
  together, by the graph's own maximum marginal likelihood: the same prediction-error decomposition over the
  graph's *filtered* (causal) prediction of each GNSS fix (its newest filtered estimate, predicted to the fix
  as its GNSS gate does: ``y = z - h(x_pred)``, ``S = H P_pred H' + R``), minimised over the log of the scale
  by a coarse scan and a bounded Brent search, each evaluation one graph run (:func:`graph_imu_scale`);
  where the runs covered a span of the drive, the scale is then refined over the whole drive about the
  span's optimum (:func:`_graph_refine`).
- **The keyframe grid's rate** (``imu_noise="graph"``): by the same likelihood among the configured rate and
  a half and a fifth of it, the lowest within the likelihood-ratio bound of the most likely
  (:func:`_graph_keyframe_rate`).
- **GNSS vertical sigma**: the EKF has no vertical channel. When the second differences of the fixes see
  their noise (their horizontal value agrees with the maximum-likelihood one within 25 %: the motion between
  fixes is negligible), the vertical is the horizontal ML value times their down/horizontal ratio; else the
  model's vertical sigma (the receiver's, or twice the horizontal) times the horizontal ML factor.

The values written are physical noise values in the shared sensor models (``fusion.estimation.models``), so
the EKF and the graph read the same ones.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.optimize import minimize, minimize_scalar

from fusion.config import Config
from fusion.estimation.inputs import GnssObs, Inputs
from fusion.estimation.models import ImuNoiseModel, SensorModels

HUBER_K = 3.0  # [sigma] Huber rho on the Mahalanobis distance sqrt(NIS)
TUNE_GATE_PROBABILITY = 1.0 - 1e-9  # gates during tuning (chi-square 2 dof: 41)
MAD_TO_SIGMA = 1.4826  # sigma of a normal per median absolute deviation
MAD_EFFICIENCY = 1.36  # asymptotic variance of the MAD sigma estimate, per sigma^2 / n (normal data)
BOUNDS_LN = 6.0  # each parameter within exp(+-6) of its starting value
MAX_REL_SIGMA = 1.0  # a likelihood estimate less certain than a factor e (1-sigma of its log) is not identified
PROCESS_NOISE = ("accel_res", "gyro_res")
LR_KEEP = 1.92  # ... and then the configured value is kept unless -ln L is worse there by this (chi2(1) 95 % / 2)


@dataclass(frozen=True)
class Estimate:
    key: str  # dotted config key
    before: float
    value: float
    rel_sigma: float  # 1-sigma of ln(value): the relative uncertainty [-]
    method: str

    def as_dict(self) -> dict:
        return {"key": self.key, "before": self.before, "value": self.value, "rel_sigma": self.rel_sigma,
                "sigma": self.value * self.rel_sigma, "method": self.method}


@dataclass
class TuneResult:
    config: Config
    estimates: list[Estimate]
    nis_before: dict[str, dict]
    nis_after: dict[str, dict]
    neg_log_likelihood: dict[str, float]  # before, after
    evaluations: int
    wall_s: float
    notes: list[str] = field(default_factory=list)
    graph_evaluations: int = 0  # graph runs (imu_noise="graph")
    graph_curve: list = field(default_factory=list)  # (what, ln scale, -ln L, fixes) of each graph run

    def as_dict(self) -> dict:
        d = {"estimates": [e.as_dict() for e in self.estimates], "nis_before": self.nis_before,
             "nis_after": self.nis_after, "neg_log_likelihood": self.neg_log_likelihood,
             "likelihood_evaluations": self.evaluations, "wall_s": self.wall_s, "notes": self.notes,
             "method": "docs/tuning.md"}
        if self.graph_evaluations:
            d["graph_runs"] = self.graph_evaluations
            d["graph_curve"] = [{"parameter": w, "scale": math.exp(x), "neg_log_likelihood": v, "fixes": n}
                                for w, x, v, n in self.graph_curve]
        return d


# ------------------------------------------------------------------------------------ second differences
def second_difference_sigma(t: np.ndarray, x: np.ndarray, max_gap_ratio: float = 0.1) -> tuple[float, int]:
    """White-noise 1-sigma of the samples ``x`` (N or N x axes) from their second differences over evenly
    spaced triples (intervals within ``max_gap_ratio`` of each other): ``(sigma, triples used)``; the RMS over
    the axes. NaN with fewer than 10 triples."""
    t = np.asarray(t, float)
    x = np.asarray(x, float).reshape(len(t), -1)
    if len(t) < 12:
        return math.nan, 0
    d1, d2 = np.diff(t)[:-1], np.diff(t)[1:]
    even = (d1 > 0) & (np.abs(d1 - d2) <= max_gap_ratio * np.maximum(d1, d2))
    dd = x[2:] - 2.0 * x[1:-1] + x[:-2]
    dd = dd[even]
    dd = dd[np.isfinite(dd).all(axis=1)]
    if len(dd) < 10:
        return math.nan, 0
    mad = np.median(np.abs(dd - np.median(dd, axis=0)), axis=0)
    var = (MAD_TO_SIGMA * mad) ** 2 / 6.0
    return float(np.sqrt(var.mean())), len(dd)


def _rel_sigma_mad(n: int, axes: int) -> float:
    """Relative 1-sigma of a MAD-based sigma from ``n`` second differences per axis (consecutive ones are
    correlated: about n / 3 independent)."""
    return math.sqrt(MAD_EFFICIENCY / 4.0 * 3.0 / max(n * axes, 1)) if n else math.inf


def imu_white_noise(inputs: Inputs) -> dict[str, tuple[float, float, int]]:
    """``{"accel"|"gyro": (density, rel_sigma, triples)}`` from the (pre-processed) IMU samples."""
    imu = inputs.imu
    rate = 1.0 / float(np.median(np.diff(imu.stamp_s)))
    out = {}
    for name, x in (("accel", imu.accel_mps2), ("gyro", imu.gyro_radps)):
        s, n = second_difference_sigma(imu.stamp_s, x)
        out[name] = (s / math.sqrt(rate), _rel_sigma_mad(n, 3), n)
    return out


def gnss_difference_sigmas(g: GnssObs) -> tuple[float, float, float]:
    """Horizontal (per axis) and down white-noise sigma of the usable fixes by second differences, and the
    relative 1-sigma of their ratio; NaN when altitude is missing or there are too few fixes."""
    ok = (g.reason == "") & np.isfinite(g.ned).all(axis=1)
    if ok.sum() < 12:
        return math.nan, math.nan, math.inf
    t, ned = g.t[ok], g.ned[ok]
    sh, nh = second_difference_sigma(t, ned[:, :2])
    sv, nv = second_difference_sigma(t, ned[:, 2])
    return sh, sv, math.hypot(_rel_sigma_mad(nh, 2), _rel_sigma_mad(nv, 1))


# ------------------------------------------------------------------------- the graph's own likelihood
GRAPH_SCALE_GRID = (-2.0, 0.0, 2.0, 4.0, 6.0)  # ln of a noise scale, the coarse scan (x 0.14 .. 400)
GRAPH_SCALE_BOUND = 8.0  # the scan extends past its end (a step at a time) up to exp(+-8)
GRAPH_SCALE_XTOL = 0.1  # the search stops at this width in ln(scale) (10 %; its 1-sigma is wider)
# the whole-drive refinement of the span's IMU scale (_graph_refine): ln k = 0 (the span's optimum) and 1, extended
# a step at a time towards the better end, to exp(-2) below it (smaller scales make the graph diverge, and
# slowly) and exp(+4) above it, then the bounded search to 0.2 in ln k (each run is a whole drive)
GRAPH_REFINE_GRID = (0.0, 1.0)
GRAPH_REFINE_BOUNDS = (-2.0, 4.0)
GRAPH_REFINE_XTOL = 0.2
GRAPH_REFINE_FLAT = 0.5  # the scan extends only while its end improves -ln L by more than this (else flat: stop)
# the keyframe rate (_graph_keyframe_rate): the configured grid rate times these, the most likely taken, the
# cheapest (lowest) within LR_KEEP of it preferred (grid periods 1, 2, 3, 4 and 5 times the configured one)
GRAPH_KEYFRAME_FACTORS = (1.0, 1.0 / 2.0, 1.0 / 3.0, 1.0 / 4.0, 1.0 / 5.0)


def graph_nll(predictions) -> tuple[float, int]:
    """``1/2 sum (ln det S + rho(y' S^-1 y))`` over the graph's GNSS predictions ``(t, y, S)`` (Huber's rho on
    the Mahalanobis distance, as for the EKF) and their number."""
    total, n = 0.0, 0
    for _, y, S in predictions:
        y, S = np.asarray(y, float), np.asarray(S, float)
        sign, ld = np.linalg.slogdet(S)
        if sign <= 0 or not np.isfinite(y).all():
            continue
        nis = float(y @ np.linalg.solve(S, y))
        r = HUBER_K * (2.0 * math.sqrt(max(nis, 0.0)) - HUBER_K) if nis > HUBER_K**2 else nis
        total += 0.5 * (float(ld) + r)
        n += 1
    return total, n


@dataclass
class GraphScale:
    scale: float  # the scale found, on top of the configured values [-]
    rel_sigma: float  # 1-sigma of ln(scale), from the curvature of -ln L [-]
    evaluations: int  # graph runs
    curve: list[tuple[float, float, int]]  # (ln scale, -ln L, fixes) of every run
    notes: list[str]
    wall_s: float = 0.0  # in the graph runs


def scale_imu(cfg: Config, k: float) -> Config:
    """Every IMU density and random walk of ``cfg`` times ``k`` (``sensors.imu.noise_scale``)."""
    return _update(cfg, "sensors", "imu", noise_scale=cfg.sensors.imu.noise_scale * k)


def scale_gyro(cfg: Config, k: float) -> Config:
    """The gyroscope's density and random walk of ``cfg`` times ``k`` (the accelerometer's as they are)."""
    imu = cfg.sensors.imu
    return _update(cfg, "sensors", "imu", gyroscope_noise_density=imu.gyroscope_noise_density * k,
                   gyroscope_random_walk=imu.gyroscope_random_walk * k)


def scale_accel(cfg: Config, k: float) -> Config:
    """The accelerometer's density and random walk of ``cfg`` times ``k`` (the gyroscope's as they are)."""
    imu = cfg.sensors.imu
    return _update(cfg, "sensors", "imu", accelerometer_noise_density=imu.accelerometer_noise_density * k,
                   accelerometer_random_walk=imu.accelerometer_random_walk * k)


def scale_gnss(cfg: Config, k: float) -> Config:
    """The GNSS sigmas of ``cfg``, horizontal (the configured one or the receiver's, ``sigma_scale``) and
    vertical, times ``k``."""
    g = cfg.sensors.gnss
    upd = {"sigma_horizontal_m": g.sigma_horizontal_m * k} if g.sigma_horizontal_m is not None \
        else {"sigma_scale": g.sigma_scale * k}
    if g.sigma_vertical_m is not None:
        upd["sigma_vertical_m"] = g.sigma_vertical_m * k
    return _update(cfg, "sensors", "gnss", **upd)


def graph_scale(run_graph, cfg: Config, apply=scale_imu, grid=GRAPH_SCALE_GRID, xtol: float = GRAPH_SCALE_XTOL,
                progress=None, what: str = "IMU noise", one_sided: bool = False,
                bounds: tuple[float, float] = (-GRAPH_SCALE_BOUND, GRAPH_SCALE_BOUND),
                flat_tol: float | None = None) -> GraphScale:
    """The scale ``k`` (``apply(cfg, k)``: the IMU noise by default) of maximum marginal likelihood of the
    graph's filtered GNSS predictions. ``run_graph(cfg)`` runs the graph with a config and returns its
    predictions ``(t, y, S)`` (``GraphSession.gnss_predictions``). A coarse scan of ``ln k`` over ``grid``
    (extended a step at a time while the best point is at its end, to ``GRAPH_SCALE_BOUND``), then a bounded
    Brent search between the best point's neighbours to ``xtol``. ``k`` = 1 (``cfg`` as it is) is kept unless
    another is more likely by the 95 % likelihood-ratio bound. The uncertainty from a parabola fitted to the
    runs within 1.5 of the optimum. ``one_sided`` (a measurement sigma): when ``-ln L`` falls all the way to
    the lower end of the scan, the largest ``k`` within the likelihood-ratio bound of the minimum (uncertainty
    ``inf``). ``bounds``: of the scan's extension in ``ln k``; ``flat_tol``: the scan extends only while its end
    point is better than its neighbour by more than this (None: while it is the best), and a bracket whose ends
    are within ``LR_KEEP`` of its best point gets one run at its parabola's vertex, no search. ``progress(runs, k, -ln L, fixes)`` after each
    run. ``k`` = 1 is run first (a runner may cap the cost of the others by its cost)."""
    cache: dict[float, tuple[float, int]] = {}
    notes: list[str] = []
    walls: list[float] = []

    def f(x: float) -> float:
        x = round(float(x), 6)
        if x not in cache:
            w0 = time.perf_counter()
            pred = run_graph(apply(cfg, math.exp(x)))
            cache[x] = graph_nll(pred) if pred is not None else (math.inf, 0)
            if cache[x][1] == 0:
                cache[x] = (math.inf, 0)  # the graph did not run or predicted no fix: not a candidate
            n_max[0] = max(n_max[0], cache[x][1])
            walls.append(time.perf_counter() - w0)
            if progress is not None:
                progress(len(cache), math.exp(x), *cache[x])
        v, n = cache[x]
        if n == 0:
            return math.inf
        return v if n >= n_max[0] else v * n_max[0] / n  # a run with fewer fixes: its mean per fix counts

    n_max = [0]
    grid = list(grid)
    if 0.0 in grid:
        f(0.0)
    vals = [f(x) for x in grid]
    i = int(np.argmin(vals))
    step = grid[1] - grid[0]
    while i == 0 and grid[0] - step >= bounds[0] - 1e-9 and (flat_tol is None or vals[0] < vals[1] - flat_tol):
        grid.insert(0, grid[0] - step)
        vals = [f(x) for x in grid]
        i = int(np.argmin(vals))
    while i == len(grid) - 1 and grid[-1] + step <= bounds[1] + 1e-9 and (
            flat_tol is None or vals[-1] < vals[-2] - flat_tol):
        grid.append(grid[-1] + step)
        vals = [f(x) for x in grid]
        i = int(np.argmin(vals))
    vals = [f(x) for x in grid]  # (against the largest number of fixes)
    i = int(np.argmin(vals))
    if not np.isfinite(vals[i]):
        raise ValueError(f"graph tune ({what}): the graph ran with none of the scales tried")
    if any(n < n_max[0] for _, n in cache.values()):
        notes.append(f"graph tune ({what}): some runs predicted fewer fixes than others (" +
                     ", ".join(f"x {math.exp(x):.3g}: {n}" for x, (_, n) in sorted(cache.items())) + ")")
    flat = grid[i] == 0.0 and all(vals[j] - vals[i] < LR_KEEP for j in (i - 1, i + 1) if 0 <= j < len(grid))
    if flat:
        x_best = 0.0  # the configured value is best and its neighbours as likely: no search (kept below)
    elif i == 0 and one_sided:
        # flat towards 0 (a measurement sigma below what the predictions resolve): the data bound it from above
        # only; the largest value the 95 % likelihood-ratio test does not reject (bisection to xtol), since a
        # measurement trusted more than the data show is the dangerous error
        f_min = vals[0]
        j = max(k for k in range(len(grid)) if vals[k] - f_min <= LR_KEEP and all(
            vals[m] - f_min <= LR_KEEP for m in range(k + 1)))
        lo, hi = grid[j], grid[j + 1] if j + 1 < len(grid) else grid[j]
        while hi - lo > 2 * xtol:
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if f(mid) - f_min <= LR_KEEP else (lo, mid)
        x_best = lo
        notes.append(f"graph tune ({what}): -ln L is flat towards 0 (a one-sided bound): the largest value within "
                     f"{LR_KEEP} of its minimum is used (x {math.exp(x_best):.3g})")
    elif i in (0, len(grid) - 1):
        x_best = grid[i]
        notes.append(f"graph tune ({what}): the optimum is at the bound of the scan (x {math.exp(x_best):.3g})")
    elif flat_tol is not None and max(vals[i - 1], vals[i + 1]) - vals[i] < LR_KEEP:
        # a flat bracket (both neighbours within the 95 % bound of the best): a search gains less than 1/8 of
        # that (< 0.25, below the 1-sigma 0.5 of -ln L); one run at the vertex of the parabola through the three
        a, b, c = grid[i - 1], grid[i], grid[i + 1]
        fa, fb, fc = vals[i - 1], vals[i], vals[i + 1]
        den = (b - a) * (fb - fc) - (b - c) * (fb - fa)
        xv = b - 0.5 * ((b - a) ** 2 * (fb - fc) - (b - c) ** 2 * (fb - fa)) / den if den != 0 else b
        xv = min(max(xv, a), c)
        x_best = xv if f(xv) <= vals[i] else b
        notes.append(f"graph tune ({what}): the bracket is flat (its ends within {LR_KEEP} of the best): no search, "
                     f"the parabola's vertex x {math.exp(xv):.3g}")
    else:
        res = minimize_scalar(f, bounds=(grid[i - 1], grid[i + 1]), method="bounded", options={"xatol": xtol})
        x_best = float(res.x) if f(res.x) <= vals[i] else grid[i]
    if 0.0 in grid and f(0.0) - f(x_best) < LR_KEEP:  # the configured value is as likely: keep it
        if abs(x_best) > 1e-3:
            notes.append(f"graph tune ({what}): -ln L at x {math.exp(x_best):.3g} is better than at x 1 by "
                         f"{f(0.0) - f(x_best):.2f} < {LR_KEEP} (the 95 % likelihood-ratio bound): kept at 1")
        elif flat:
            notes.append(f"graph tune ({what}): the scan is flat about x 1 (its neighbours within {LR_KEEP} in "
                         "-ln L): kept at 1")
        x_best = 0.0
    pts = np.array([(x, v) for x, (v, _) in cache.items() if abs(x - x_best) <= 1.5])
    rel = math.inf
    if len(pts) >= 3 and not (one_sided and i == 0 and not flat):
        a = np.polyfit(pts[:, 0], pts[:, 1], 2)[0]
        if a > 0:
            rel = 1.0 / math.sqrt(2.0 * a)
    curve = [(x, v, n) for x, (v, n) in sorted(cache.items())]
    return GraphScale(math.exp(x_best), rel, len(cache), curve, notes, float(np.sum(walls)))


def graph_imu_scale(run_graph, cfg: Config, **kw) -> GraphScale:
    """:func:`graph_scale` of the IMU noise (densities and random walks together)."""
    return graph_scale(run_graph, cfg, scale_imu, **kw)


def _graph_stage(result: "TuneResult", run_graph, progress=None, gnss: bool = True,
                 separate: bool = False) -> "TuneResult":
    """Scale the IMU densities and random walks of ``result`` (the samples' values) by the graph's
    maximum-likelihood scale, then (``separate``) the gyroscope's and the accelerometer's each by its own
    scale on top of it, then (``gnss``) the GNSS sigmas (the EKF's maximum-likelihood values) by theirs with
    the IMU noise found: one pass of coordinate descent."""
    t0 = time.perf_counter()
    cfg = result.config
    imu_keys = ("accelerometer_noise_density", "gyroscope_noise_density", "accelerometer_random_walk",
                "gyroscope_random_walk")
    stages = [("IMU noise", scale_imu, False)] \
        + ([("gyroscope noise", scale_gyro, False), ("accelerometer noise", scale_accel, False)] if separate else []) \
        + ([("GNSS sigma", scale_gnss, True)] if gnss else [])
    found: dict[str, GraphScale] = {}
    notes = list(result.notes)
    for what, apply, one_sided in stages:
        gs = graph_scale(run_graph, cfg, apply, progress=progress, what=what, one_sided=one_sided)
        found[what] = gs
        cfg = apply(cfg, gs.scale)
        notes += gs.notes + [f"graph tune ({what}): -ln L by scale: " + ", ".join(
            f"{math.exp(x):.3g}: {v:.1f} ({n} fixes)" for x, v, n in gs.curve)
            + f"; {gs.evaluations} graph runs, {gs.wall_s:.0f} s"]
    imu = cfg.sensors.imu  # the scale into the densities themselves
    cfg = _update(cfg, "sensors", "imu", noise_scale=1.0, **{k: getattr(imu, k) * imu.noise_scale for k in imu_keys})
    ests = []
    for e in result.estimates:
        field_ = e.key.split(".")[-1]
        if e.key.startswith("sensors.imu.") and field_ in imu_keys:
            gs = found["IMU noise"]
            own = found.get("gyroscope noise" if field_.startswith("gyroscope") else "accelerometer noise")
            k_own = own.scale if own is not None else 1.0
            rel = math.hypot(gs.rel_sigma, own.rel_sigma) if own is not None else gs.rel_sigma
            e = replace(e, value=getattr(cfg.sensors.imu, field_), rel_sigma=rel,
                        method=f"the IMU samples' value x {gs.scale * k_own:.3g}: the graph's maximum marginal "
                               f"likelihood of its filtered GNSS predictions (x {gs.scale:.3g} for the IMU, "
                               f"{gs.evaluations} graph runs" + (f"; then x {k_own:.3g} for this sensor, "
                                                                 f"{own.evaluations} runs" if own else "")
                               + "; the density and the random walk together)")
        elif e.key.startswith("sensors.gnss.") and "GNSS sigma" in found and found["GNSS sigma"].scale != 1.0:
            gs = found["GNSS sigma"]
            e = replace(e, value=float(getattr(cfg.sensors.gnss, field_)), rel_sigma=gs.rel_sigma,
                        method=e.method + f", x {gs.scale:.3g} by the graph's maximum marginal likelihood "
                                          f"({gs.evaluations} graph runs)")
        ests.append(e)
    runs = sum(g.evaluations for g in found.values())
    curve = [(what, x, v, n) for what, g in found.items() for x, v, n in g.curve]
    return replace(result, config=cfg, estimates=ests, notes=notes, graph_evaluations=runs,
                   graph_curve=curve, wall_s=result.wall_s + time.perf_counter() - t0)


def _graph_refine(result: "TuneResult", run_graph, progress=None) -> "TuneResult":
    """Refine the IMU scale of ``result`` (a graph stage's output, its IMU densities and random walks already
    scaled) with ``run_graph`` over more of the drive (the whole drive, where the stage ran over a span): one
    scale ``k`` of all four on top of them, ``k`` = 1 (the stage's optimum, run first) and ``e``, the scan
    extended a step at a time towards the better end within ``GRAPH_REFINE_BOUNDS`` (not far below: the graph
    diverges there, and slowly) until the best point is inside, then the bounded search to
    ``GRAPH_REFINE_XTOL``; ``k`` = 1 kept unless another is more likely by ``LR_KEEP``; the scan stops when its
    end improves by no more than ``GRAPH_REFINE_FLAT`` (flat: 2 runs when it is flat about ``k`` = 1), and a
    bracket whose ends are within ``LR_KEEP`` of its best gets one run at the parabola's vertex, no search. The uncertainty (the parabola's) replaces the stage's."""
    t0 = time.perf_counter()
    what = "IMU noise, refined"
    try:
        gs = graph_scale(run_graph, result.config, scale_imu, grid=GRAPH_REFINE_GRID, xtol=GRAPH_REFINE_XTOL,
                         progress=progress, what=what, bounds=GRAPH_REFINE_BOUNDS, flat_tol=GRAPH_REFINE_FLAT)
    except ValueError as exc:  # no whole-drive run completed: the span's result stands
        return replace(result, notes=list(result.notes) + [f"{exc}: not refined, the span's optimum is kept"],
                       wall_s=result.wall_s + time.perf_counter() - t0)
    imu_keys = ("accelerometer_noise_density", "gyroscope_noise_density", "accelerometer_random_walk",
                "gyroscope_random_walk")
    imu = result.config.sensors.imu
    cfg = _update(result.config, "sensors", "imu", noise_scale=1.0,
                  **{k: getattr(imu, k) * imu.noise_scale * gs.scale for k in imu_keys})
    ests = []
    for e in result.estimates:
        if e.key.startswith("sensors.imu.") and e.key.split(".")[-1] in imu_keys:
            e = replace(e, value=getattr(cfg.sensors.imu, e.key.split(".")[-1]), rel_sigma=gs.rel_sigma,
                        method=e.method + f"; then x {gs.scale:.3g} by the same likelihood over the whole drive "
                                          f"({gs.evaluations} graph runs)")
        ests.append(e)
    notes = list(result.notes) + gs.notes + [f"graph tune ({what}): -ln L by scale of the span's optimum: " + ", ".join(
        f"{math.exp(x):.3g}: {v:.1f} ({n} fixes)" for x, v, n in gs.curve)
        + f"; {gs.evaluations} graph runs, {gs.wall_s:.0f} s"]
    curve = list(result.graph_curve) + [(what, x, v, n) for x, v, n in gs.curve]
    return replace(result, config=cfg, estimates=ests, notes=notes,
                   graph_evaluations=result.graph_evaluations + gs.evaluations, graph_curve=curve,
                   wall_s=result.wall_s + time.perf_counter() - t0)


def _graph_keyframe_rate(result: "TuneResult", run_graph, progress=None) -> "TuneResult":
    """The keyframe grid's rate (``graph.keyframe_rate_hz``) by the graph's own likelihood: one run at the
    configured rate times each of ``GRAPH_KEYFRAME_FACTORS`` (10, 5, 3.3, 2.5 and 2 Hz by default; the noise as tuned);
    of those that predicted every fix the most likely's, except that a lower rate within ``LR_KEEP`` of it is
    taken instead (the data cannot tell them apart, and fewer keyframes cost less). Keyframes at measurements
    (``graph.keyframe_at_gnss``) are unchanged; a grid rate of 0 (no grid) is left as it is."""
    t0 = time.perf_counter()
    rate0 = result.config.graph.keyframe_rate_hz
    if rate0 <= 0:
        return result
    rates = [rate0 * f for f in GRAPH_KEYFRAME_FACTORS]
    runs = []
    for i, r in enumerate(rates):
        pred = run_graph(_update(result.config, "graph", None, keyframe_rate_hz=r))
        v, n = graph_nll(pred) if pred is not None else (math.inf, 0)
        runs.append((r, v, n))
        if progress is not None:
            progress(i + 1, r, v, n)
    n_max = max(n for _, _, n in runs)
    ok = [(r, v) for r, v, n in runs if n == n_max and n > 0 and math.isfinite(v)]
    what = "keyframe rate"
    curve = list(result.graph_curve) + [(what, math.log(r / rate0), v, n) for r, v, n in runs]
    listing = ", ".join(f"{r:g} Hz: {v:.1f} ({n} fixes)" for r, v, n in runs)
    if not ok:
        return replace(result, notes=list(result.notes) + [f"graph tune ({what}): no run predicted the fixes "
                                                           f"({listing}); {rate0:g} Hz kept"],
                       graph_evaluations=result.graph_evaluations + len(runs), graph_curve=curve,
                       wall_s=result.wall_s + time.perf_counter() - t0)
    best = min(v for _, v in ok)
    chosen = min(r for r, v in ok if v <= best + LR_KEEP)
    cfg = _update(result.config, "graph", None, keyframe_rate_hz=chosen)
    est = Estimate("graph.keyframe_rate_hz", rate0, chosen, math.inf,
                   f"the graph's maximum marginal likelihood of its filtered GNSS predictions among "
                   f"{', '.join(f'{r:g}' for r in rates)} Hz, the lowest within {LR_KEEP} of the most likely "
                   f"({len(runs)} graph runs)")
    notes = list(result.notes) + [f"graph tune ({what}): -ln L by grid rate: {listing}; {chosen:g} Hz taken"]
    return replace(result, config=cfg, estimates=list(result.estimates) + [est], notes=notes,
                   graph_evaluations=result.graph_evaluations + len(runs), graph_curve=curve,
                   wall_s=result.wall_s + time.perf_counter() - t0)


def _graph_after_stage(result: "TuneResult", run_graph, run_graph_refine=None, keyframes: bool = False) -> "TuneResult":
    """After the graph stage: the whole-drive refinement (with ``run_graph_refine``), then the keyframe rate
    (``keyframes``) over the runner the last scale came from: the refinement's when it ran, else the stage's
    (a refinement over its budget, or with no run completed, ran nothing)."""
    runner = run_graph
    if run_graph_refine is not None:
        runs = result.graph_evaluations
        result = _graph_refine(result, run_graph_refine)
        if result.graph_evaluations > runs:
            runner = run_graph_refine
    return _graph_keyframe_rate(result, runner) if keyframes else result


# --------------------------------------------------------------------------------------- the likelihood
@dataclass(frozen=True)
class _Param:
    key: str  # dotted config key written
    kind: str  # "gnss", "wheel", "vo", "vo_position", "accel_res", "gyro_res"
    start: float  # physical value at theta = 0


def _robust_nll(updates, skip_wheel: frozenset = frozenset()) -> float:
    """1/2 sum (ln det S + rho(NIS)) over every update with an innovation (Huber's rho on sqrt(NIS)); the
    wheel updates at ``skip_wheel`` times are left out."""
    total = 0.0
    for u in updates:
        nis, ld = u.nis, u.log_det_s
        if not (math.isfinite(nis) and math.isfinite(ld)) or (u.sensor == "wheel" and u.t in skip_wheel):
            continue
        r = HUBER_K * (2.0 * math.sqrt(max(nis, 0.0)) - HUBER_K) if nis > HUBER_K**2 else nis
        total += 0.5 * (ld + r)
    return total


def nis_statistics(updates) -> dict[str, dict]:
    """Per sensor: mean NIS of the accepted updates, their degrees of freedom, counts and refused share."""
    by: dict[str, list] = {}
    for u in updates:
        if math.isfinite(u.nis):
            by.setdefault(u.sensor, []).append(u)
    out = {}
    for s, us in sorted(by.items()):
        acc = [u for u in us if u.accepted]
        out[s] = {"mean_nis": float(np.mean([u.nis for u in acc])) if acc else math.nan,
                  "dof": float(np.mean([u.dof for u in acc])) if acc else math.nan,
                  "accepted": len(acc), "refused_by_gate": len(us) - len(acc)}
    return out


class _Problem:
    """The EKF's negative log-likelihood as a function of the log-parameters (one C++ batch run each)."""

    def __init__(self, inputs: Inputs, cfg: Config, params: list[_Param]):
        self.inputs, self.cfg, self.params = inputs, cfg, params
        wide = TUNE_GATE_PROBABILITY
        s = cfg.sensors
        self.wide_sensors = s.model_copy(update={
            "gnss": s.gnss.model_copy(update={"gate_probability": wide}),
            "wheel": s.wheel.model_copy(update={"gate_probability": wide}),
            "vo": s.vo.model_copy(update={"gate_probability": wide}),
            "vo_position": s.vo_position.model_copy(update={"gate_probability": wide})})
        self.ekf_cfg = cfg.ekf.model_copy(update={"output_rate_hz": 1.0})
        self.evaluations = 0
        self.cache: dict[tuple, float] = {}
        # a wheel speed of exactly 0 (standstill) is a discrete reading, not a Gaussian one: it would drive the
        # wheel sigma to 0 (the graph then trusts the wheel absolutely)
        w = inputs.wheel
        self.skip_wheel = frozenset(float(t) for t, v in zip(w.stamp_s, w.speed_mps) if v == 0.0) \
            if w is not None else frozenset()

    def nll(self, updates) -> float:
        return _robust_nll(updates, self.skip_wheel)

    def values(self, theta: np.ndarray) -> dict[str, float]:
        return {p.kind: p.start * math.exp(float(th)) for p, th in zip(self.params, theta)}

    def run(self, theta: np.ndarray, wide: bool = True, imu: ImuNoiseModel | None = None):
        """One EKF run at ``theta``; ``imu``: other IMU densities, with the residual-bias terms 0."""
        from fusion.estimation.ekf_runner import run_ekf

        v = self.values(theta)
        inp = self.inputs
        if imu is not None:
            inp = replace(inp, models=replace(inp.models, imu=imu))
            v.update(accel_res=0.0, gyro_res=0.0)
        sens = self.wide_sensors if wide else self.cfg.sensors
        upd = {}
        if "wheel" in v:
            upd["wheel"] = sens.wheel.model_copy(update={"sigma_mps": v["wheel"]})
        if "vo" in v:
            k = v["vo"]
            upd["vo"] = sens.vo.model_copy(update={"sigma_rotation_deg": self.cfg.sensors.vo.sigma_rotation_deg * k,
                                                   "sigma_direction_deg": self.cfg.sensors.vo.sigma_direction_deg * k})
        sens = sens.model_copy(update=upd)
        models = replace(inp.models, cfg=sens)
        changes = {"models": models}
        if "gnss" in v and inp.gnss is not None:
            changes["gnss"] = replace(inp.gnss, sigma_h=inp.gnss.sigma_h * v["gnss"])
        if "vo_position" in v:
            k = v["vo_position"]
            if inp.vo_position is not None:
                changes["vo_position"] = replace(inp.vo_position, sigma=inp.vo_position.sigma * k)
            changes["vo_displacement"] = tuple(replace(d, sigma_ne=d.sigma_ne * k) for d in inp.vo_displacement)
        ekf = self.ekf_cfg.model_copy(update={
            "residual_accel_bias_mps2": v.get("accel_res", self.cfg.ekf.residual_accel_bias_mps2),
            "residual_gyro_bias_radps": v.get("gyro_res", self.cfg.ekf.residual_gyro_bias_radps)})
        return run_ekf(replace(inp, **changes), ekf)

    def __call__(self, theta: np.ndarray) -> float:
        key = tuple(np.round(theta, 10))
        if key not in self.cache:
            theta = np.clip(theta, -BOUNDS_LN, BOUNDS_LN)
            self.evaluations += 1
            self.cache[key] = self.nll(self.run(theta).updates)
        return self.cache[key]


VO_GNSS_WINDOW_S = 5.0  # GNSS fixes averaged per window of the VO-against-GNSS comparison [s]
VO_GNSS_BASELINES_S = (10.0, 20.0, 40.0)  # the time scales the smoother bridges with the VO chain [s]


def vo_scale_from_gnss(inputs: Inputs, window_s: float = VO_GNSS_WINDOW_S,
                       baselines_s: tuple[float, ...] = VO_GNSS_BASELINES_S) -> tuple[float, float, float, dict] | None:
    """The factor on the VO displacements' sigmas that makes their chain's error over a baseline what the GNSS
    shows, or None without GNSS or VO displacements.

    The innovations' likelihood sees only the white part of the VO's error: an error correlated over seconds
    (a scale or heading error of the VO) moves the filter's velocity along with it, and consecutive innovations
    stay small. Over a baseline ``T`` the chain's error is instead compared with the GNSS: for windows
    ``window_s`` long ``T`` apart (one every ``window_s``, within a chain), ``r = (VO displacement between
    the windows) - (difference of the windows' mean fixes)``, the VO track interpolated at the fixes' times;
    ``E[r^2] = k^2 sum(sigma^2 of the chain's displacements between them) + sum(sigma_fix^2) / n^2 per window``
    (per axis), so ``k^2 = (sum r^2 - GNSS part) / (chain model part)`` (a variance component estimate,
    method of moments). Returns ``(k, rel_sigma, T, {T: k})`` for the baseline whose ``k`` is largest (the
    white model must cover the VO's error on every time scale it bridges); ``rel_sigma`` from the
    chi-square spread of ``sum r^2`` over about ``2 span / T`` independent terms."""
    g, vod = inputs.gnss, inputs.vo_displacement
    if g is None or len(vod) < 10:
        return None
    ok = g.reason == ""
    gt, gp, gs = g.t[ok], g.ned[ok, :2], g.sigma_h[ok]
    # the chain as segments of a cumulative track (position and model variance per axis at each node)
    segs, cur = [], None
    for d in vod:
        if cur is None or abs(d.t0 - cur[0][-1]) > 1e-9:
            cur = ([d.t0], [np.zeros(2)], [np.zeros(2)])
            segs.append(cur)
        cur[0].append(d.t1)
        cur[1].append(cur[1][-1] + d.d_ne)
        cur[2].append(cur[2][-1] + np.asarray(d.sigma_ne, float) ** 2)
    per_t = {}
    for T in baselines_s:
        res2 = gnss = model = 0.0
        n_pairs, span = 0, 0.0
        for ts, ps, vs in segs:
            ts, ps, vs = np.array(ts), np.array(ps), np.array(vs)
            if ts[-1] - ts[0] < T + window_s:
                continue
            span += ts[-1] - ts[0]

            def window(c):
                k = (gt >= c - 0.5 * window_s) & (gt < c + 0.5 * window_s)
                if k.sum() < 5:
                    return None
                vo = np.column_stack([np.interp(gt[k], ts, ps[:, i]) for i in range(2)])
                var = np.array([np.interp(c, ts, vs[:, i]) for i in range(2)])
                return gp[k].mean(0), vo.mean(0), float(np.sum(gs[k] ** 2)) / k.sum() ** 2, var

            for a in np.arange(ts[0] + 0.5 * window_s, ts[-1] - T - 0.5 * window_s, window_s):
                wa, wb = window(a), window(a + T)
                if wa is None or wb is None:
                    continue
                r = (wb[1] - wa[1]) - (wb[0] - wa[0])
                res2 += float(r @ r)
                gnss += 2.0 * (wa[2] + wb[2])
                model += float(np.sum(wb[3] - wa[3]))
                n_pairs += 1
        n_eff = 2.0 * span / T
        if n_pairs < 8 or model <= 0 or n_eff < 4:
            continue
        k2 = max(res2 - gnss, 0.0) / model
        rel = 0.5 * math.sqrt(2.0 / n_eff) * res2 / max(res2 - gnss, 1e-12 * res2)
        per_t[T] = (math.sqrt(k2), rel)
    if not per_t:
        return None
    T = max(per_t, key=lambda x: per_t[x][0])
    return per_t[T][0], per_t[T][1], T, {t: v[0] for t, v in per_t.items()}


def _hessian(f, x: np.ndarray, h: float = 0.1) -> np.ndarray:
    n = len(x)
    H = np.zeros((n, n))
    f0 = f(x)
    e = np.eye(n) * h
    fp = [f(x + e[i]) for i in range(n)]
    fm = [f(x - e[i]) for i in range(n)]
    for i in range(n):
        H[i, i] = (fp[i] - 2 * f0 + fm[i]) / h**2
        for j in range(i + 1, n):
            H[i, j] = H[j, i] = (f(x + e[i] + e[j]) - f(x + e[i] - e[j]) - f(x - e[i] + e[j])
                                 + f(x - e[i] - e[j])) / (4 * h**2)
    return H


def _param_set(inputs: Inputs, cfg: Config) -> list[_Param]:
    s = cfg.sensors
    out = []
    g = inputs.gnss
    if g is not None and int((g.reason == "").sum()) >= 10:
        out.append(_Param("sensors.gnss.sigma_horizontal_m", "gnss", 1.0))
    if inputs.wheel is not None and s.wheel.enabled and len(inputs.wheel.stamp_s) >= 10:
        out.append(_Param("sensors.wheel.sigma_mps", "wheel", s.wheel.sigma_mps))
    if inputs.vo and s.vo.enabled and sum(1 for m in inputs.vo if not m.reason) >= 10:
        out.append(_Param("sensors.vo.sigma_*_deg", "vo", 1.0))
    elif (inputs.vo_position is not None or len(inputs.vo_displacement) >= 10) and s.vo_position.enabled:
        out.append(_Param("sensors.vo_position.sigma_scale", "vo_position", 1.0))
    if g is not None or out:
        out.append(_Param("ekf.residual_accel_bias_mps2", "accel_res", max(cfg.ekf.residual_accel_bias_mps2, 1e-4)))
        out.append(_Param("ekf.residual_gyro_bias_radps", "gyro_res", max(cfg.ekf.residual_gyro_bias_radps, 1e-6)))
    return out


def _with_imu(cfg: Config, inputs: Inputs, imu: dict) -> tuple[Config, Inputs, list[Estimate], list[str]]:
    """The config with the IMU densities measured from the samples (random walks scaled alike)."""
    m = inputs.models.imu
    notes = []
    vals = {"accelerometer_noise_density": m.accel_noise_density, "gyroscope_noise_density": m.gyro_noise_density,
            "accelerometer_random_walk": m.accel_random_walk, "gyroscope_random_walk": m.gyro_random_walk}
    new = dict(vals)
    ests = []
    for name, nd_key, rw_key in (("accel", "accelerometer_noise_density", "accelerometer_random_walk"),
                                 ("gyro", "gyroscope_noise_density", "gyroscope_random_walk")):
        density, rel, n = imu[name]
        if not (density > 0 and math.isfinite(density)):
            notes.append(f"IMU {name}: too few evenly spaced samples to measure the noise; kept")
            continue
        k = density / vals[nd_key]
        new[nd_key], new[rw_key] = density, vals[rw_key] * k
        ests.append(Estimate(f"sensors.imu.{nd_key}", vals[nd_key], density, rel,
                             f"second differences of {n} IMU samples per axis (MAD)"))
        ests.append(Estimate(f"sensors.imu.{rw_key}", vals[rw_key], new[rw_key], rel,
                             "scaled with the density (not identifiable on a drive)"))
    cfg = _update(cfg, "sensors", "imu", **{**new, "noise_scale": 1.0})
    model = ImuNoiseModel(new["accelerometer_noise_density"], new["gyroscope_noise_density"],
                          new["accelerometer_random_walk"], new["gyroscope_random_walk"], "config")
    inputs = replace(inputs, models=SensorModels(cfg.sensors, model, inputs.models.lever_arm_m))
    return cfg, inputs, ests, notes


def tune(inputs: Inputs, cfg: Config, *, imu_noise: str = "samples", max_evaluations: int = 300,
         progress=None, run_graph=None, graph_per_sensor: bool = False, run_graph_refine=None,
         graph_keyframes: bool = False) -> TuneResult:
    """Estimate the noise parameters of ``cfg`` from ``inputs`` (prepared with ``cfg``); returns the tuned
    config (every other value as in ``cfg``), each estimate with its uncertainty and the NIS statistics.

    ``imu_noise``: ``samples`` (the IMU densities are the sensor's white noise, from its samples) or
    ``likelihood`` (they are the EKF's maximum-likelihood process noise: white noise and residual biases
    folded into one density, which then also carries the model errors the EKF cannot represent; the EKF's
    residual-bias terms are set to 0, so the EKF runs as tuned and the graph reads the same densities) or
    ``graph`` (the samples' values scaled by the graph's maximum-likelihood scale, :func:`graph_imu_scale`;
    ``run_graph(cfg)`` runs the graph and returns its GNSS predictions; ``graph_per_sensor``: then the
    gyroscope's and the accelerometer's scale each on top of it; ``run_graph_refine``: a runner over more of
    the drive, e.g. all of it where ``run_graph`` runs over a span, with which the IMU scale is then refined
    about the stage's optimum, :func:`_graph_refine`; ``graph_keyframes``: then the keyframe grid's rate by
    the same likelihood, over the refinement's runner where there is one, :func:`_graph_keyframe_rate`)."""
    if imu_noise not in ("samples", "likelihood", "graph"):
        raise ValueError(f"imu_noise: {imu_noise!r} (samples, likelihood or graph)")
    if imu_noise == "graph":
        if run_graph is None:
            raise ValueError("imu_noise='graph' needs run_graph")
        res = tune(inputs, cfg, imu_noise="samples", max_evaluations=max_evaluations,
                   progress=None if progress is None else (lambda f: progress(0.3 * f)))
        res = _graph_stage(res, run_graph, separate=graph_per_sensor)
        res = _graph_after_stage(res, run_graph, run_graph_refine, graph_keyframes)
        if progress is not None:
            progress(1.0)
        return res
    wall0 = time.perf_counter()
    base_cfg = cfg
    before_prob = _Problem(inputs, cfg, [])
    base_run = before_prob.run(np.zeros(0), wide=False)
    nis_before = nis_statistics(base_run.updates)
    nll_before = before_prob.nll(base_run.updates)

    cfg, inputs, estimates, notes = _with_imu(cfg, inputs, imu_white_noise(inputs))
    params = _param_set(inputs, cfg)
    prob = _Problem(inputs, cfg, params)
    theta = np.zeros(len(params))
    cov = np.zeros((0, 0))
    if params:
        # a coarse look along each axis first (the start can be off by 50x), then Nelder-Mead
        for i in range(len(params)):
            grid = np.array([-4.0, -2.0, 0.0, 2.0, 4.0])
            vals = []
            for gval in grid:
                th = theta.copy()
                th[i] = gval
                vals.append(prob(th))
            theta[i] = grid[int(np.argmin(vals))]
            if progress is not None:
                progress(0.3 * (i + 1) / len(params))
        simplex = np.vstack([theta] + [theta + 0.7 * e for e in np.eye(len(params))])
        res = minimize(prob, theta, method="Nelder-Mead",  # -ln L to 0.05 (its 1-sigma change is 0.5)
                       options={"initial_simplex": simplex, "xatol": 0.02, "fatol": 0.05,
                                "maxfev": max_evaluations})
        theta = np.clip(res.x, -BOUNDS_LN, BOUNDS_LN)
        if not res.success:
            notes.append(f"Nelder-Mead: {res.message}")
        if progress is not None:
            progress(0.8)
        H = _hessian(prob, theta)
        try:
            cov = np.linalg.inv(H)
            if not (np.diag(cov) > 0).all():
                raise np.linalg.LinAlgError
        except np.linalg.LinAlgError:
            cov = np.diag([1.0 / h if h > 0 else np.inf for h in np.diag(H)])
            notes.append("the log-likelihood's Hessian is not positive definite: uncertainties from its diagonal")
    rel = {p.kind: float(math.sqrt(cov[i, i])) if np.isfinite(cov[i, i]) else math.inf
           for i, p in enumerate(params)}
    bounded = set()
    for i, p in enumerate(params):  # a flat likelihood does not determine the value
        if not rel[p.kind] <= MAX_REL_SIGMA:
            back = theta.copy()
            back[i] = 0.0
            if p.kind not in PROCESS_NOISE or prob(back) - prob(theta) < LR_KEEP:
                # the configured value is as likely, or a measurement sigma sits on a plateau (a measurement
                # trusted more than the data show is the dangerous error, for the graph above all): keep it
                notes.append(f"{p.key}: not identified by the data (1-sigma of its log {rel[p.kind]:.1f} > "
                             f"{MAX_REL_SIGMA:g}): kept at {p.start:.4g}"
                             + (" x the configured sigma" if p.start == 1.0 else ""))
                theta = back
            else:  # a plateau away from the configured value: the data bound it on one side only
                bounded.add(p.kind)
                notes.append(f"{p.key}: the likelihood is flat about its optimum (a one-sided bound: the "
                             "data say only that it is this small or large); the optimum is used")
    vo_gnss = None
    for i, p in enumerate(params):  # the VO's error over the baselines the smoother bridges (vo_scale_from_gnss)
        if p.kind == "vo_position" and (est := vo_scale_from_gnss(inputs)) is not None:
            k, rel_k, T, per_t = est
            curve = ", ".join(f"{t:g} s: x {v:.2f}" for t, v in per_t.items())
            if k > math.exp(theta[i]):
                notes.append(f"{p.key}: the VO chain's error against the GNSS over {T:g} s needs x {k:.3g} the "
                             f"sigmas (the innovations' likelihood, x {math.exp(theta[i]):.3g}, sees only its white "
                             f"part): x {k:.3g} used ({curve})")
                theta[i] = math.log(k)
                rel[p.kind] = rel_k
                vo_gnss = T
            else:
                notes.append(f"{p.key}: the VO chain against the GNSS ({curve}) needs no more than the likelihood's "
                             f"x {math.exp(theta[i]):.3g}")
    values = prob.values(theta)
    cfg, more = _write_values(cfg, base_cfg, inputs, values, {k: (0.0 if k in bounded else r) for k, r in rel.items()})
    if vo_gnss is not None:
        more = [replace(e, method=f"the VO chain's error against the GNSS over {vo_gnss:g} s (variance components; "
                        "larger than the innovations' maximum likelihood)") if e.key == "sensors.vo_position.sigma_scale"
                else e for e in more]
    more = [replace(e, rel_sigma=math.inf) if any(e.key == p.key for p in params if p.kind in bounded) else e
            for e in more]
    estimates += more
    if imu_noise == "likelihood":
        cfg, estimates = _imu_from_likelihood(cfg, base_cfg, estimates)
    after = prob.run(theta, wide=False, imu=SensorModels.resolve(cfg.sensors).imu if imu_noise == "likelihood" else None)
    result = TuneResult(cfg, estimates, nis_before, nis_statistics(after.updates),
                        {"before": nll_before, "after": prob.nll(after.updates)},
                        prob.evaluations, time.perf_counter() - wall0, notes)
    if progress is not None:
        progress(1.0)
    return result


def _imu_from_likelihood(cfg: Config, base: Config, estimates: list[Estimate]) -> tuple[Config, list[Estimate]]:
    """The EKF's effective white noise (``ekf_runner.noise_densities``) as the IMU densities of both
    estimators, the random walks scaled alike, the residual-bias terms 0."""
    from fusion.estimation.ekf_runner import noise_densities

    models = SensorModels.resolve(cfg.sensors)
    gyro, accel = noise_densities(models, cfg.ekf)
    imu = cfg.sensors.imu
    rel = {e.key: e.rel_sigma for e in estimates}
    new = {"accelerometer_noise_density": accel, "gyroscope_noise_density": gyro,
           "accelerometer_random_walk": imu.accelerometer_random_walk * accel / imu.accelerometer_noise_density,
           "gyroscope_random_walk": imu.gyroscope_random_walk * gyro / imu.gyroscope_noise_density}
    how = "the EKF's maximum-likelihood process noise (white noise and residual bias in one density)"
    out = [e for e in estimates if not e.key.startswith(("sensors.imu.", "ekf.residual_"))]
    was = {e.key: e.before for e in estimates}  # the samples' estimates know the dataset's values
    fallback = SensorModels.resolve(base.sensors).imu
    for key, val in new.items():
        src = "ekf.residual_accel_bias_mps2" if key.startswith("acc") else "ekf.residual_gyro_bias_radps"
        before = was.get(f"sensors.imu.{key}", getattr(fallback, {
            "accelerometer_noise_density": "accel_noise_density", "gyroscope_noise_density": "gyro_noise_density",
            "accelerometer_random_walk": "accel_random_walk", "gyroscope_random_walk": "gyro_random_walk"}[key]))
        out.append(Estimate(f"sensors.imu.{key}", before, val, rel.get(src, math.inf), how))
    cfg = _update(cfg, "sensors", "imu", **new)
    cfg = _update(cfg, "ekf", None, residual_accel_bias_mps2=0.0, residual_gyro_bias_radps=0.0)
    return cfg, out


def _update(cfg: Config, section: str, sub: str | None, **values) -> Config:
    """``cfg`` with ``values`` set in ``cfg.<section>`` (``sub`` None) or in ``cfg.<section>.<sub>``."""
    sec = getattr(cfg, section)
    if sub is None:
        return cfg.model_copy(update={section: sec.model_copy(update=values)})
    return cfg.model_copy(update={section: sec.model_copy(update={sub: getattr(sec, sub).model_copy(update=values)})})


def _write_values(cfg: Config, base: Config, inputs: Inputs, v: dict, rel: dict) -> tuple[Config, list[Estimate]]:
    """Put the likelihood's values into the config as physical values (and the GNSS vertical sigma)."""
    ests = []
    ml = "maximum likelihood of the EKF innovations"
    v = {k: x for k, x in v.items() if rel.get(k, 0.0) <= MAX_REL_SIGMA}  # the others: left as configured
    g = inputs.gnss
    if "gnss" in v and g is not None:
        usable = g.sigma_h[g.reason == ""]
        k = v["gnss"]
        gc = cfg.sensors.gnss
        if np.ptp(usable) <= 1e-9 * max(float(usable[0]), 1e-12):  # one sigma for every fix: write it
            h = float(usable[0]) * k
            cfg = _update(cfg, "sensors", "gnss", sigma_horizontal_m=h, sigma_scale=1.0)
            ests.append(Estimate("sensors.gnss.sigma_horizontal_m", float(usable[0]), h, rel["gnss"], ml))
        else:  # the receiver's per-fix sigmas: scale them
            h = float(np.median(usable)) * k
            cfg = _update(cfg, "sensors", "gnss", sigma_scale=gc.sigma_scale * k)
            ests.append(Estimate("sensors.gnss.sigma_scale", gc.sigma_scale, gc.sigma_scale * k, rel["gnss"], ml))
        # the vertical: from the fixes' second differences when those see the noise (their horizontal value
        # agrees with the ML one: the motion between fixes is negligible), else the model's vertical (the
        # receiver's or 2x horizontal) scaled by the horizontal factor
        sh_d, sv_d, rel_d = gnss_difference_sigmas(g)
        before = float(np.median(g.sigma_v[g.reason == ""]))
        if math.isfinite(sh_d) and math.isfinite(sv_d) and sv_d > 0 and abs(math.log(sh_d / h)) < math.log(1.25):
            vert, rel_v = h * sv_d / sh_d, math.hypot(rel["gnss"], rel_d)
            how = "horizontal ML value x the down/horizontal ratio of the fixes' second differences"
        else:
            vert, rel_v = before * k, rel["gnss"]
            how = ("the model's vertical sigma x the horizontal ML factor (the fixes' second differences see the "
                   "motion, not the noise)")
        cfg = _update(cfg, "sensors", "gnss", sigma_vertical_m=vert)
        ests.append(Estimate("sensors.gnss.sigma_vertical_m", before, vert, rel_v, how))
    if "wheel" in v:
        cfg = _update(cfg, "sensors", "wheel", sigma_mps=v["wheel"])
        ests.append(Estimate("sensors.wheel.sigma_mps", base.sensors.wheel.sigma_mps, v["wheel"], rel["wheel"], ml))
    if "vo" in v:
        b = base.sensors.vo
        cfg = _update(cfg, "sensors", "vo", sigma_rotation_deg=b.sigma_rotation_deg * v["vo"],
                      sigma_direction_deg=b.sigma_direction_deg * v["vo"])
        ests.append(Estimate("sensors.vo.sigma_rotation_deg", b.sigma_rotation_deg, b.sigma_rotation_deg * v["vo"],
                             rel["vo"], ml + " (one scale for rotation and direction)"))
        ests.append(Estimate("sensors.vo.sigma_direction_deg", b.sigma_direction_deg,
                             b.sigma_direction_deg * v["vo"], rel["vo"], ml + " (one scale for rotation and direction)"))
    if "vo_position" in v:
        b = base.sensors.vo_position.sigma_scale
        cfg = _update(cfg, "sensors", "vo_position", sigma_scale=b * v["vo_position"])
        ests.append(Estimate("sensors.vo_position.sigma_scale", b, b * v["vo_position"], rel["vo_position"], ml))
    for kind, key, field_ in (("accel_res", "ekf.residual_accel_bias_mps2", "residual_accel_bias_mps2"),
                              ("gyro_res", "ekf.residual_gyro_bias_radps", "residual_gyro_bias_radps")):
        if kind in v:
            cfg = _update(cfg, "ekf", None, **{field_: v[kind]})
            ests.append(Estimate(key, getattr(base.ekf, field_), v[kind], rel[kind], ml + " (EKF process noise)"))
    return cfg, ests
