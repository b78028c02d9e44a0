"""The factor-graph smoother (GTSAM): IMU preintegration, GNSS, VO, wheel speed, non-holonomic (no IO).

One streaming core, :class:`GraphSmoother` (:mod:`.smoother`), serves the four modes, each driven by a
session (:mod:`fusion.estimation.session.graph`):

- ``isam2``: incremental smoothing (iSAM2), unbounded graph; after each keyframe the newest state is the
  causal **filtered** estimate; at the end every keyframe has its **smoothed** estimate.
- ``fixed-lag``: the same factors in GTSAM's ``IncrementalFixedLagSmoother`` (bounded window ``lag_s``), or
  (``graph.fixed_lag_solver: ordered``) iSAM2 with the window eliminated in time order (:mod:`.fixedlag`); a
  keyframe's smoothed estimate is the one it had when it left the window.
- ``batch``: Levenberg-Marquardt on the whole graph, started from the iSAM2 estimate.
- ``online``: a fixed-lag session fed by the replay driver at real time or faster
  (:func:`fusion.tools.pipeline.replay`); reports the latency of each estimate.

States per keyframe ``k``: ``X(k)`` Pose3 (body to NED), ``V(k)`` velocity in NED, ``B(k)`` IMU bias.
Keyframes lie on a fixed grid (``keyframe_rate_hz``) and at each GNSS / VO time, so those measurements attach
exactly; a measurement older than the newest keyframe (late) attaches to the keyframe before it through the
IMU preintegrated from that keyframe to the measurement time.

Factors: ``CombinedImuFactor`` (NED, ``MakeSharedD``); GNSS as ``GPSFactorArm`` with the lever arm and a
down sigma of 1 km unless altitude is used (the document's north/east-only measurement); VO scale-free
(relative rotation as a ``BetweenFactorPose3`` with a free translation, plus the translation direction,
:func:`vo_factors`); absolute VO positions as ``GPSFactor``;
wheel speed and the non-holonomic constraint on the body velocity ``R^T v``; priors on the first state.
GNSS and VO carry a robust kernel (Huber or Cauchy). Numerical failures of GTSAM (indeterminant systems)
are caught: the smoother re-anchors on the last good estimate with marginal priors and goes on (a reset
with the initial sigmas if that fails too; never recursively).

Modules: :mod:`.factors` (the factors), :mod:`.smoother` (keyframes, updates, recovery), :mod:`.batch` (LM
over the kept graph), :mod:`.export` (trajectories, document-state covariance, IMU-rate export).
"""

from fusion.estimation.graph.batch import merge_values, optimize_batch
from fusion.estimation.graph.export import at_imu_rate, doc_covariance, first_per_keyframe, trajectory_of
from fusion.estimation.graph.factors import (DOWN_SIGMA_UNUSED_M, S, _numeric_jacobians, body_velocity_factor,
                                             displacement_factor, imu_params, late_position_factor,
                                             position_measurement, vo_factors)
from fusion.estimation.graph.smoother import Estimate, GraphSmoother, SmootherStats

__all__ = ["DOWN_SIGMA_UNUSED_M", "Estimate", "GraphSmoother", "S", "SmootherStats", "_numeric_jacobians",
           "at_imu_rate", "body_velocity_factor", "displacement_factor", "doc_covariance", "first_per_keyframe",
           "imu_params", "late_position_factor", "merge_values", "optimize_batch", "position_measurement",
           "trajectory_of", "vo_factors"]
