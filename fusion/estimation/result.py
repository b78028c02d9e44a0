"""What every estimator returns (no IO): trajectories in one format, per-update records, timings."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fusion.core.frames import euler_zyx_to_rot, rot_to_euler_zyx, rot_to_quat_wxyz, quat_wxyz_to_rot

DOC_STATE = ("P_E", "P_N", "psi", "theta", "phi", "V_E", "V_N")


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
    estimator: str
    trajectories: dict[str, Trajectory]
    updates: list = field(default_factory=list)  # fusion.estimation.ekf.UpdateRecord-like records
    timing: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    init_how: str = ""

    def named_trajectories(self) -> dict[str, "Trajectory"]:
        """Trajectories under their report names: the main one as the estimator (``isam2``), the others as
        ``estimator-key`` (``isam2-filtered``)."""
        return {self.estimator if key in ("ekf", "smoothed", "batch") else f"{self.estimator}-{key}": tr
                for key, tr in self.trajectories.items()}
