"""The Viser dashboard: a viewer of both sides' telemetry and the relay's stats.

``model`` holds the pure parts (ring buffers, kinematics, derived series, message
builders; no Viser or Zenoh imports, unit-tested); ``app`` is the Viser/Zenoh shell.
"""
