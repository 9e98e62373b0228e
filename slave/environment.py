"""The slave's environment force F_e (free space or a wall), from ``scenario.environment``.

The model itself is ``common.config.EnvironmentConfig.force`` (shared with the lockstep
simulator); ``EnvironmentSource`` adapts it to the real-time loop.
"""
from common.node import EnvironmentSource

__all__ = ["EnvironmentSource"]
