"""Free space: nothing touches the slave (``environment.kind = "free"``, the paper's)."""
from __future__ import annotations

import numpy as np

from common.kinds import EnvironmentKind


class FreeSpace:
    """F_e = 0, without reading the arm's state (``common.parts.ForceSource``)."""

    def __init__(self, env):
        self.env = env
        self._zero = np.zeros(3)

    def force(self, arm) -> np.ndarray:
        return self._zero

    def reset(self) -> None:
        pass

    def handle(self, data: bytes) -> bool:
        return False  # free space takes no live commands

    def telemetry(self) -> dict:
        return {"environment": self.env.kind}


KIND = EnvironmentKind(name="free", force_source=FreeSpace)
