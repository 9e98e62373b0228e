"""Operator force sources F_h on the master's end effector.

- ``script``: the scenario's profile ``scripted_force(scenario.operator, t)`` on the script's
  own clock (t = n h over the steps spent in script mode, so it matches the lockstep
  run exactly when nothing else is commanded);
- ``pause``: F_h = 0 and the script's clock frozen (``script`` resumes where it was);
- ``drag``: a virtual spring to a target pose (the dashboard's drag handle):
  F_h = K (target - chi) - D chi_dot, with K/100 and D/100 on the phi component
  (N m/rad against N/m: a 1 rad error weighs like a 1 cm one).

Live commands arrive on ``bilateral/<session>/master/operator`` as JSON
``{"mode": "script"|"pause"|"drag", "target": [x, y, phi], "stiffness_npm": 200,
"damping_nspm": 20}``; ``target`` is required for drag, the gains are optional and
persist. An invalid message is counted (``invalid``) and ignored.
"""
from __future__ import annotations

import json
import math

import numpy as np

MODES = ("script", "pause", "drag")
# phi rows of the spring and damper: K/100, D/100
PHI_SCALE = 0.01


def scripted_force(cfg, t_s: float) -> np.ndarray:
    """F_h(t) of the scenario's profile (``[operator]``): a sin(w t) for 0 <= t < release_s, then 0."""
    if cfg.profile == "none" or t_s >= cfg.release_s:
        return np.zeros(3)
    # math.sin on the 3 components (numpy's per-call overhead dominates at size 3;
    # same values as np.sin)
    a, w = cfg.amplitude_n, cfg.freq_radps
    return np.array([a[0] * math.sin(w[0] * t_s), a[1] * math.sin(w[1] * t_s), a[2] * math.sin(w[2] * t_s)])


class OperatorSource:
    """The master's F_h: the scripted profile, paused, or a drag spring."""

    def __init__(self, cfg, h_s: float, stiffness_npm: float = 200.0, damping_nspm: float = 20.0):
        self.cfg = cfg
        self.h_s = h_s
        self.mode = "script"
        self.script_steps = 0
        self.target = None
        self.stiffness_npm = stiffness_npm
        self.damping_nspm = damping_nspm
        self.invalid = 0
        self.accepted = 0
        self.last_error: str | None = None

    @property
    def script_time_s(self) -> float:
        return self.script_steps * self.h_s

    def reset(self) -> None:
        self.mode = "script"
        self.script_steps = 0
        self.target = None

    def force(self, arm) -> np.ndarray:
        """F_h for this step (advances the script clock in script mode)."""
        if self.mode == "script":
            f = scripted_force(self.cfg, self.script_steps * self.h_s)
            self.script_steps += 1
            return f
        if self.mode == "pause":
            return np.zeros(3)
        st = arm.state()
        scale = np.array([1.0, 1.0, PHI_SCALE])
        return scale * (self.stiffness_npm * (self.target - st.chi) - self.damping_nspm * st.chi_dot)

    def handle(self, data: bytes) -> bool:
        """Apply one JSON command; False (counted in ``invalid``) if it is not valid."""
        try:
            self._apply(json.loads(bytes(data)))
        except (ValueError, TypeError, UnicodeDecodeError) as exc:
            self.invalid += 1
            self.last_error = str(exc)[:200]
            return False
        self.accepted += 1
        return True

    def _apply(self, msg) -> None:
        if not isinstance(msg, dict):
            raise ValueError("operator command must be a JSON object")
        unknown = set(msg) - {"mode", "target", "stiffness_npm", "damping_nspm"}
        if unknown:
            raise ValueError(f"unknown keys {sorted(unknown)}")
        mode = msg.get("mode")
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        gains = {}
        for name in ("stiffness_npm", "damping_nspm"):
            if name in msg:
                v = msg[name]
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                    raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
                gains[name] = float(v)
        target = None
        if mode == "drag" or "target" in msg:
            t = msg.get("target")
            if (not isinstance(t, (list, tuple)) or len(t) != 3
                    or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                               for x in t)):
                raise ValueError(f"target must be [x, y, phi] (3 finite numbers), got {t!r}")
            target = np.array(t, dtype=float)
        # valid: apply all at once
        for name, v in gains.items():
            setattr(self, name, v)
        if target is not None:
            self.target = target
        self.mode = mode

    def telemetry(self) -> dict:
        return {"operator": {"mode": self.mode, "script_time_s": self.script_time_s,
                             "release_s": float(self.cfg.release_s),  # the script's force ends here
                             "target": None if self.target is None else self.target.tolist(),
                             "stiffness_npm": self.stiffness_npm, "damping_nspm": self.damping_nspm,
                             "accepted": self.accepted, "invalid": self.invalid,
                             "last_error": self.last_error}}
