"""The fixed sets of option values, as enums (no dependencies: the CLI builds its choices from these at
import, and the library takes the same enums)."""

from __future__ import annotations

from enum import StrEnum


class Estimator(StrEnum):
    EKF = "ekf"  # the document's EKF, corrected (the baseline)
    ISAM2 = "isam2"  # incremental smoothing, the whole graph
    FIXED_LAG = "fixed-lag"  # iSAM2 over a window of graph.lag_s
    BATCH = "batch"  # Levenberg-Marquardt over the whole graph at the end
    ONLINE = "online"  # a fixed-lag session replayed at real time or faster


class Align(StrEnum):
    """How an estimate is aligned to the ground truth before its errors are taken."""

    NONE = "none"
    SE3 = "se3"
    POSYAW = "posyaw"  # translation + yaw (4 DOF)
    SIM3 = "sim3"


class EkfBackend(StrEnum):
    """Which implementation runs the EKF (``docs/realtime-ekf.md``): the C++ core when built (auto), or numpy."""

    AUTO = "auto"
    CPP = "cpp"
    PYTHON = "python"


class BatchBackend(StrEnum):
    """Where ``fusion batch`` runs its recordings."""

    LOCAL = "local"  # a process pool on this machine
    RAY = "ray"  # one Ray task per recording


class Durability(StrEnum):
    """What an acknowledgement of ``fusion serve`` promises (``docs/service.md``)."""

    PROCESS = "process"  # the bytes reached the kernel: survives kill -9
    POWER = "power"  # fdatasync before the ack: survives power loss
