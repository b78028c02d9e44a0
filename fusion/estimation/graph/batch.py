"""Batch mode: Levenberg-Marquardt over the whole graph the streaming smoother kept (no IO)."""

from __future__ import annotations

import math

import gtsam
from gtsam.symbol_shorthand import V, X

from fusion.config import Config
from fusion.estimation.graph.smoother import Estimate, GraphSmoother, _estimate_in

# the value type of each key family of the graph (factors.S: the wheel-speed scale, a 1-vector; factors.M: the
# vehicle's mount, a 2-vector)
_VALUE_TYPE = {"x": "Pose3", "v": "Vector", "b": "ConstantBias", "s": "Vector", "m": "Vector"}


def merge_values(initial: gtsam.Values, est: gtsam.Values) -> gtsam.Values:
    """``initial`` with every key that ``est`` has replaced by its estimate (keys of an earlier, re-anchored
    solver keep their initial values). Each key is read as its family's type (:data:`_VALUE_TYPE`)."""
    out = gtsam.Values(est)
    for key in initial.keys():
        if out.exists(key):
            continue
        family = chr(gtsam.Symbol(key).chr())
        kind = _VALUE_TYPE.get(family)
        if kind is None:
            raise KeyError(f"graph key {gtsam.DefaultKeyFormatter(key)}: unknown variable family '{family}'")
        out.insert(key, getattr(initial, f"at{kind}")(key))
    return out


def optimize_batch(smoother: GraphSmoother, cfg: Config) -> tuple[list[Estimate], dict | None, list[str]]:
    """LM on the full graph from the smoother's estimate; returns the keyframe estimates, their marginal
    covariances (``graph.smoothed_covariance``) and notes. A failure of LM returns the iSAM2 estimate (or,
    when that failed too, each keyframe's filtered estimate), a failure of the marginals no covariances;
    each says why."""
    notes = []
    fallback = False
    try:
        values = merge_values(smoother.full_values, smoother.solver.calculateEstimate())
    except RuntimeError as exc:  # a solver stopped by numerical failures: LM starts from the values as added
        notes.append(f"the iSAM2 estimate failed ({' '.join(str(exc).split())[:160]}); LM starts from the "
                     "keyframes' initial values")
        values, fallback = smoother.full_values, True
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(cfg.graph.batch_max_iterations)
    try:
        optimizer = gtsam.LevenbergMarquardtOptimizer(smoother.full_graph, values, params)
        result = optimizer.optimize()
        if not math.isfinite(smoother.full_graph.error(result)):
            raise RuntimeError("non-finite LM result")
        notes.append(f"{optimizer.iterations()} LM iterations, error {smoother.full_graph.error(values):.1f}"
                     f" -> {smoother.full_graph.error(result):.1f}")
    except RuntimeError as exc:
        if fallback:
            notes.append(f"LM failed ({' '.join(str(exc).split())[:160]}); each keyframe's filtered estimate is "
                         "returned")
            return [smoother.kf_est[k] for k in sorted(smoother.kf_est)], None, notes
        notes.append(f"LM failed ({' '.join(str(exc).split())[:160]}); the iSAM2 estimate is returned")
        result = values
    ests = [_estimate_in(result, k, smoother.kf_t[k]) for k in sorted(smoother.kf_est) if result.exists(X(k))]
    ests, bad = smoother.or_filtered(ests)
    if bad:
        notes.append(f"non-finite values at {bad} keyframe(s): their estimate is the filtered one")
    covs = None
    if cfg.graph.smoothed_covariance:
        try:
            marg = gtsam.Marginals(smoother.full_graph, result)
            covs = {e.key: (marg.marginalCovariance(X(e.key)), marg.marginalCovariance(V(e.key)), None) for e in ests}
        except RuntimeError as exc:
            notes.append(f"marginals failed ({' '.join(str(exc).split())[:160]})")
    return ests, covs, notes
