"""Units a sensor file may declare, and their factor to SI (no dependencies: the CLI uses these at import)."""

from __future__ import annotations

import math
from enum import StrEnum

STANDARD_GRAVITY_MPS2 = 9.80665  # the unit "g" (g_n, exact by definition)


class AccelUnit(StrEnum):
    MPS2 = "m/s^2"
    G = "g"

    @property
    def si(self) -> float:
        """m/s^2 per unit."""
        return STANDARD_GRAVITY_MPS2 if self is AccelUnit.G else 1.0


class GyroUnit(StrEnum):
    RADPS = "rad/s"
    DEGPS = "deg/s"

    @property
    def si(self) -> float:
        """rad/s per unit."""
        return math.pi / 180.0 if self is GyroUnit.DEGPS else 1.0
