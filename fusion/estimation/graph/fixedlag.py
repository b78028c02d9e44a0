"""A fixed-lag smoother on iSAM2 whose elimination follows time (``graph.fixed_lag_solver: ordered``; no IO).

GTSAM's ``IncrementalFixedLagSmoother`` constrains iSAM2's ordering to two groups (the keys about to leave
first, every other key after them) and re-eliminates the subtrees under the leaving keys at each update. The
newest keyframe is then not kept at the root of the Bayes tree: each update re-eliminates a larger part of
the window than unbounded iSAM2 does, and the marginal covariance of the newest state (the filtered
estimate's) needs the shortcuts from its clique to the root, rebuilt after every update. Measured on
comma2k19 (fixed-lag, 5 s window): update plus filtered marginal 4.4 s of CPU against 0.8 s for isam2 over
the same 59 s.

:class:`OrderedFixedLag` keeps the same window (a key leaves when its timestamp is older than the newest one
minus the lag, as GTSAM's) and the same marginalisation (``ISAM2.marginalizeLeaves``: a linear marginal factor
on the keys the leaving ones touched), but leaves iSAM2 its own ordering (the keys of the new factors last, so
the newest keyframe is at the root and its marginal is a root marginal, as in unbounded iSAM2). The keys to
marginalise must be leaves of the Bayes tree. After an *ordered pass* (the whole window re-eliminated with a
constrained ordering by time: each key in the group of its timestamp's rank, every key affected, so the ranks
are a valid constraint) the oldest keys are the leaves, and they stay so while no update re-eliminates them:
an update re-eliminates the cliques of its marked keys (new factors, relinearised variables) up to the root,
so the oldest marked key since the last ordered pass (``t_dirty``) bounds what may have moved. A leaving key
at or after it triggers the next ordered pass (one update in 40-50 on comma2k19, docs/benchmarks.md). A
marginalisation can leave a calibration chain's variable in the tree with no factor; the ordered pass gives
it a vacuous prior so that it can be re-eliminated. It offers the subset of GTSAM's smoother interface that
:class:`GraphSmoother` uses.
"""

from __future__ import annotations

import gtsam


class OrderedFixedLag:
    """Fixed-lag smoothing on one :class:`gtsam.ISAM2` with a time-ordered elimination (module docstring)."""

    def __init__(self, lag_s: float, params: gtsam.ISAM2Params) -> None:
        self.lag_s = float(lag_s)
        self.isam = gtsam.ISAM2(params)
        self.stamps: dict[int, float] = {}  # every key in the window -> its timestamp (insertion order = time)
        # the oldest timestamp of a key re-eliminated out of time order since the last ordered pass (keys older
        # than it are still where the ordered pass put them: leaves once every older key has left)
        self.t_dirty = float("inf")
        self.ordered_passes = 0

    def getISAM2(self) -> gtsam.ISAM2:  # noqa: N802 (GTSAM's interface)
        return self.isam

    def update(self, factors: gtsam.NonlinearFactorGraph, values: gtsam.Values,
               stamps: gtsam.FixedLagSmootherKeyTimestampMap | dict) -> None:
        new = dict(stamps.items()) if not isinstance(stamps, dict) else stamps
        self.stamps.update(new)
        now = max(self.stamps.values(), default=float("-inf"))
        cut = now - self.lag_s
        leaving = [k for k, t in self.stamps.items() if t < cut]
        if leaving and max(self.stamps[k] for k in leaving) >= self.t_dirty:
            # a leaving key may have been re-eliminated out of time order since the last ordered pass: the
            # whole window again, in time order (every key affected, so the ranks are a valid constraint)
            window = list(self.stamps.items())
            factors = self._with_orphans_held(factors, new)
            rank = {t: i for i, t in enumerate(sorted(set(t for _, t in window)))}
            groups, extra = gtsam.KeyGroupMap(), gtsam.KeyList()
            for k, t in window:
                groups.insert2(k, rank[t])
                if k not in new:
                    extra.push_back(k)
            self.isam.update(factors, values, [], groups, None, extra)
            self.t_dirty = float("inf")
            self.ordered_passes += 1
        else:
            res = self.isam.update(factors, values)
            if res.getBatchReorderTriggered():
                self.t_dirty = float("-inf")
            else:
                for k in list(res.getMarkedKeys()) + list(res.getObservedKeys()):
                    t = self.stamps.get(k)
                    if t is None:  # (a key the window does not hold: be safe)
                        self.t_dirty = float("-inf")
                    elif t < self.t_dirty:
                        self.t_dirty = t
        if leaving and max(self.stamps[k] for k in leaving) >= self.t_dirty:
            return  # (this update re-eliminated them out of time order: they leave at the next, ordered, one)
        if leaving:  # (as GTSAM's smoother: every key older than the window, marginalised as leaves)
            keys = gtsam.KeyList()
            for k in leaving:
                keys.push_back(k)
                del self.stamps[k]
            try:
                self.isam.marginalizeLeaves(keys)
            except (ValueError, IndexError) as exc:  # (not expected: the smoother re-anchors on a RuntimeError)
                raise RuntimeError(f"fixed-lag marginalisation failed: {exc}") from None

    def _with_orphans_held(self, factors: gtsam.NonlinearFactorGraph, new: dict) -> gtsam.NonlinearFactorGraph:
        """``factors`` plus a vacuous prior (1e6 sigma) on each window variable no factor involves any more (a
        marginalisation can leave one in the Bayes tree with none; it cannot be re-eliminated without one)."""
        lp, vi = self.isam.getLinearizationPoint(), self.isam.getVariableIndex()  # (copies: once per pass)
        out = None
        for k in self.stamps:
            if k in new or _in_factors(vi, k) or not lp.exists(k):
                continue
            try:
                value = lp.atVector(k)  # (the calibration chains' variables: the only ones seen orphaned)
            except RuntimeError:
                continue
            if out is None:
                out = gtsam.NonlinearFactorGraph()
                out.push_back(factors)
            out.add(gtsam.PriorFactorVector(k, value, gtsam.noiseModel.Isotropic.Sigma(len(value), 1e6)))
        return factors if out is None else out

    # the estimates and marginals, as GTSAM's smoother gives them
    def calculateEstimate(self, *key):  # noqa: N802
        return self.isam.calculateEstimate(*key)

    def calculateEstimatePose3(self, key):  # noqa: N802
        return self.isam.calculateEstimatePose3(key)

    def calculateEstimateVector(self, key):  # noqa: N802
        return self.isam.calculateEstimateVector(key)

    def calculateEstimateConstantBias(self, key):  # noqa: N802
        return self.isam.calculateEstimateConstantBias(key)

    def marginalCovariance(self, key):  # noqa: N802
        return self.isam.marginalCovariance(key)

    def getLinearizationPoint(self) -> gtsam.Values:  # noqa: N802
        return self.isam.getLinearizationPoint()


def _in_factors(vi: gtsam.VariableIndex, k: int) -> bool:
    """Whether a factor of the solver (its variable index ``vi``) still involves key k."""
    try:
        return len(vi.at(k)) > 0
    except (IndexError, RuntimeError, KeyError):
        return False


def fixed_lag_solver(gc, params: gtsam.ISAM2Params):
    """The fixed-lag solver ``graph.fixed_lag_solver`` names: GTSAM's smoother or :class:`OrderedFixedLag`."""
    if getattr(gc, "fixed_lag_solver", "ordered") == "ordered":
        return OrderedFixedLag(gc.lag_s, params)
    return gtsam.IncrementalFixedLagSmoother(gc.lag_s, params)
