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
on the keys the leaving ones touched), but keeps the elimination in time order, so that the newest keyframe
is at the root (its marginal is a root marginal, as in unbounded iSAM2) and the oldest keys are leaves, as
marginalisation needs:
- An update re-eliminates the cliques of its marked keys (new factors, relinearised variables) up to the
  root. Each update orders the keys of the window's ``RECENT_STAMPS`` newest timestamps by time (a group per
  timestamp), which covers what an update re-eliminates when nothing older is relinearised (4 timestamps on
  comma2k19: the new keyframe, its predecessor's clique, the path to the root). The tree stays in time order,
  and no whole-window pass is needed.
- A key re-eliminated out of that order (a relinearised older key, an iSAM2 batch step, or more re-eliminated
  variables than the ordered ones) may leave the keys after it out of time order: the oldest such timestamp
  (``t_dirty``) bounds what may have moved. A leaving key at or after it triggers an *ordered pass*: the whole
  window re-eliminated with a constrained ordering by time (each key in the group of its timestamp's rank,
  every key affected, so the ranks are a valid constraint). On comma2k19 that is 4 in a minute (the start's
  batch steps, one relinearisation), against 13 (one every lag, 5 s) when only the new keys were ordered.
A marginalisation can leave a calibration chain's variable in the tree with no factor; the ordered pass gives
it a vacuous prior so that it can be re-eliminated. It offers the subset of GTSAM's smoother interface that
:class:`GraphSmoother` uses.
"""

from __future__ import annotations

import gtsam

# the newest timestamps whose keys every plain update eliminates in time order (module docstring): more than
# the 4 that an update re-eliminates on comma2k19 (the new keyframe, its predecessor's clique and the path to
# the root)
RECENT_STAMPS = 6


class OrderedFixedLag:
    """Fixed-lag smoothing on one :class:`gtsam.ISAM2` with a time-ordered elimination (module docstring)."""

    def __init__(self, lag_s: float, params: gtsam.ISAM2Params) -> None:
        self.lag_s = float(lag_s)
        self.isam = gtsam.ISAM2(params)
        self.stamps: dict[int, float] = {}  # every key in the window -> its timestamp (insertion order = time)
        self._by_stamp: dict[float, list[int]] = {}  # the same, by timestamp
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
        by = self._by_stamp
        for k, t in new.items():
            if t not in by and by and t < next(reversed(by)):  # (an older timestamp: kept in time order)
                by[t] = []
                self._by_stamp = by = dict(sorted(by.items()))
            by.setdefault(t, []).append(k)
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
            groups, ordered = self._recent_groups(factors, values)
            res = self.isam.update(factors, values, [], groups) if groups is not None else self.isam.update(factors, values)
            if res.getBatchReorderTriggered() or (groups is not None and res.getVariablesReeliminated() > len(ordered)):
                # (a batch, or keys older than the ordered ones re-eliminated too: in no known order)
                self.t_dirty = float("-inf")
            else:
                for k in list(res.getMarkedKeys()) + list(res.getObservedKeys()):
                    if k in ordered:
                        continue  # (re-eliminated in time order)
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
                t = self.stamps.pop(k)
                same = self._by_stamp[t]
                same.remove(k)
                if not same:
                    del self._by_stamp[t]
            try:
                self.isam.marginalizeLeaves(keys)
            except (ValueError, IndexError) as exc:  # (not expected: the smoother re-anchors on a RuntimeError)
                raise RuntimeError(f"fixed-lag marginalisation failed: {exc}") from None

    def _recent_groups(self, factors: gtsam.NonlinearFactorGraph,
                       values: gtsam.Values) -> tuple[gtsam.KeyGroupMap | None, frozenset]:
        """A plain update's ordering constraint: the keys of the window's ``RECENT_STAMPS`` newest timestamps,
        each in the group of its timestamp's rank among them (1 = the oldest), every other key in group 0
        (first), and the keys so ordered. None (GTSAM's default: the new factors' keys last) when the update
        involves too few variables for that many groups (CCOLAMD takes a group number only below the number of
        variables it orders)."""
        by = self._by_stamp
        recent = list(by)[-RECENT_STAMPS:]  # (insertion order is time order: checked in update)
        if len(recent) >= max(values.size(), factors.keys().size()):  # (a lower bound of the variables ordered)
            return None, frozenset()
        groups, ordered = gtsam.KeyGroupMap(), []
        for rank, t in enumerate(recent, 1):
            for k in by[t]:
                groups.insert2(k, rank)
            ordered += by[t]
        return groups, frozenset(ordered)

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
