"""What every estimator returns (no IO): trajectories in one format, per-update records, timings."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from fusion.core.frames import euler_zyx_to_rot, rot_to_euler_zyx, rot_to_quat_wxyz, quat_wxyz_to_rot

DOC_STATE = ("P_E", "P_N", "psi", "theta", "phi", "V_E", "V_N")


@dataclass(frozen=True, slots=True)
class UpdateRecord:
    """One measurement an estimator used or refused: innovation, NIS and its degrees of freedom."""

    t: float
    sensor: str
    innovation: tuple[float, ...]
    nis: float
    dof: int
    accepted: bool
    reason: str  # "" when accepted; "nis", "fix_quality", "hdop", "late", ...


class HealthState(StrEnum):
    """What the newest estimate can be trusted for (docs/architecture.md, "Health")."""

    INITIALISING = "INITIALISING"  # no estimate yet (waiting for gravity, a course, motion)
    OK = "OK"  # absolute aiding (GNSS) current, every declared sensor current
    DEGRADED = "DEGRADED"  # absolute aiding current, but a sensor is stale or mostly refused
    DEAD_RECKONING = "DEAD_RECKONING"  # no accepted absolute fix within the stale limit (or no GNSS at all)
    LOST = "LOST"  # the position sigma passed health.lost_sigma_m, or the estimator could not go on


class SensorState(StrEnum):
    """What one sensor's measurements are trusted for (docs/architecture.md, "Health")."""

    OK = "OK"  # applied
    SUSPECT = "SUSPECT"  # applied, but a check fails (stale, mostly refused, NIS high, ...)
    EXCLUDED = "EXCLUDED"  # not applied by any estimator until re-admitted


@dataclass(frozen=True, slots=True)
class SensorStatus:
    """One sensor's state, why, and since when."""

    name: str  # the sensor id (gnss0, wheel0, imu0, vo, ...)
    state: SensorState = SensorState.OK
    reason: str = ""  # e.g. "position frozen 1.0 s while moving 12 m/s"
    since: float = float("nan")  # time of the change to this state [s]


@dataclass(frozen=True, slots=True)
class Health:
    """The health of one estimate: a state and why."""

    t: float
    state: HealthState
    reasons: tuple[str, ...] = ()  # e.g. "gnss stale 4.2 s", "wheel0 stale", "gnss 6/10 refused"
    since_gnss_s: float = float("nan")  # time since the last accepted GNSS fix [s]
    sigma_h_m: float = float("nan")  # horizontal position 1-sigma (larger axis) [m], NaN when not estimated
    sensors: tuple[SensorStatus, ...] = ()  # the sensors not OK (SUSPECT or EXCLUDED)
    events: tuple[str, ...] = ()  # sensor exclusions and re-admissions since the previous record
    warnings: tuple[str, ...] = ()  # observability warnings current at t (e.g. "heading unobservable: standstill")


class EstimateKind(StrEnum):
    FILTERED = "filtered"  # causal: uses measurements up to its own time
    SMOOTHED = "smoothed"  # uses later measurements too (a fixed-lag keyframe leaving the window)


@dataclass(frozen=True)
class Estimate:
    """One estimate a session returns: the pose, velocity and the document's state with its covariance.
    The quaternion is computed when first asked for (the EKF returns an estimate at every IMU step)."""

    t: float
    kind: EstimateKind
    ned_p_body: np.ndarray  # (3,) [m]
    ned_v_body: np.ndarray  # (3,) [m/s]
    doc_state: np.ndarray  # (7,) [P_E, P_N, psi, theta, phi, V_E, V_N]
    doc_cov: np.ndarray | None  # (7, 7) or None
    health: Health
    ned_R_body: np.ndarray | None = None  # (3, 3), when the estimator has it (else from the Euler angles)

    @cached_property
    def ned_q_body(self) -> np.ndarray:
        """(4,) w, x, y, z: rotates body to NED."""
        R = self.ned_R_body
        if R is None:
            R = euler_zyx_to_rot(self.doc_state[2], self.doc_state[3], self.doc_state[4])
        return rot_to_quat_wxyz(R)


@dataclass(frozen=True)
class Trajectory:
    """Body pose and velocity in NED over time, and the same in the document's state format.

    ``doc_cov`` is the covariance of the document's state (N, 7, 7) when the estimator provides it.
    ``causal`` tells whether each estimate used only measurements up to its own time (filtered).
    """

    name: str
    t: np.ndarray
    p_ned: np.ndarray
    q_wxyz: np.ndarray
    v_ned: np.ndarray
    doc_cov: np.ndarray | None = None
    causal: bool = True

    def __len__(self) -> int:
        return len(self.t)

    @property
    def doc_state(self) -> np.ndarray:
        e = rot_to_euler_zyx(quat_wxyz_to_rot(self.q_wxyz))
        return np.column_stack([self.p_ned[:, 1], self.p_ned[:, 0], e, self.v_ned[:, 1], self.v_ned[:, 0]])

    @classmethod
    def from_doc_state(cls, name: str, t: np.ndarray, x: np.ndarray, down_m: np.ndarray, cov=None,
                       causal: bool = True) -> "Trajectory":
        """From ``[P_E, P_N, psi, theta, phi, V_E, V_N]`` rows; down position and velocity are not in it."""
        q = rot_to_quat_wxyz(euler_zyx_to_rot(x[:, 2], x[:, 3], x[:, 4]))
        p = np.column_stack([x[:, 1], x[:, 0], down_m])
        v = np.column_stack([x[:, 6], x[:, 5], np.zeros(len(x))])
        return cls(name, t, p, q, v, cov, causal)


@dataclass
class RunResult:
    """What a session's :meth:`finish` returns; :meth:`write` writes exactly what ``fusion run`` writes."""

    estimator: str
    trajectories: dict[str, Trajectory]
    updates: list[UpdateRecord] = field(default_factory=list)
    timing: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    init_how: str = ""
    health: list[Health] = field(default_factory=list)  # one record per change of state, and at least 1 Hz
    init_t: float = float("nan")  # time of the first estimate [s]
    config: Any = None  # the resolved fusion.config.Config the run used
    metrics: dict | None = None  # against ground truth, when the pipeline had it (fusion.core.metrics)
    info: dict = field(default_factory=dict)  # dataset name, inputs, modelling differences (for run.json)

    def write(self, out_dir: str | Path, *, force: bool = False) -> list[Path]:
        """Write the run into ``out_dir`` as ``fusion run`` does (one atomic folder swap)."""
        from fusion.tools.outputs import write_run

        return write_run(self, Path(out_dir), force=force)

    def named_trajectories(self) -> dict[str, "Trajectory"]:
        """Trajectories under their report names: the main one as the estimator (``isam2``), the others as
        ``estimator-key`` (``isam2-filtered``)."""
        return {self.estimator if key in ("ekf", "smoothed", "batch") else f"{self.estimator}-{key}": tr
                for key, tr in self.trajectories.items()}
