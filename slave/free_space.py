"""Free space: nothing touches the slave (``environment.kind = "free"``, the paper's)."""
from __future__ import annotations

import numpy as np

from common.kinds import EnvironmentKind
from common.parts import CommandlessSource


class FreeSpace(CommandlessSource):
    """F_e = 0, without reading the arm's state (``common.parts.ForceSource``).

    Parameters
    ----------
    env : EnvironmentConfig
        The ``[environment]`` section (only its ``kind`` is read).
    """

    def __init__(self, env):
        self.env = env
        self._zero = np.zeros(3)

    def force(self, arm) -> np.ndarray:
        """This step's F_e: zero.

        Parameters
        ----------
        arm : Arm
            The slave's arm; not read.

        Returns
        -------
        ndarray, shape (3,)
            Zeros (N, N, N m): the same array every call, not to be modified.
        """
        return self._zero

    def telemetry(self) -> dict:
        """What free space adds to the slave's telemetry and summary.

        Returns
        -------
        dict
            ``{"environment": kind}``.
        """
        return {"environment": self.env.kind}


KIND = EnvironmentKind(name="free", force_source=FreeSpace)
