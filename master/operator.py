"""Operator force sources F_h on the master's end effector.

- ``script``: the scenario's profile (``[operator] profile``: ``sine`` and ``push`` are force
  profiles ``scripted_force(cfg, t)``; ``hand`` is a human-arm impedance around the scripted
  hand path ``hand_target(cfg, t)``, ``HandArm``) on the script's
  own clock (t = n h over the steps spent in script mode, so it matches the lockstep
  run exactly when nothing else is commanded);
- ``pause``: F_h = 0 and the script's clock frozen (``script`` resumes where it was);
- ``drag``: a virtual spring to a target pose (the dashboard's drag handle):
  F_h = K (target - chi) - D chi_dot, with K/100 and D/100 on the phi component
  (N m/rad against N/m: a 1 rad error weighs like a 1 cm one).

Live commands arrive on ``bilateral/<session>/master/operator`` as JSON
``{"mode": "script"|"pause"|"drag", "target": [x, y, phi], "stiffness_npm": 200,
"damping_nspm": 20}``; ``target`` is required for drag, the gains are optional and
persist. An invalid message is counted (``invalid``) and ignored. With a key, a message whose
tag (``common.runtime.commands``) is missing, wrong or replayed never reaches ``handle``: the
side's loop drops it first and counts it (telemetry ``commands_dropped``).
"""
from __future__ import annotations

import json
import math

import numpy as np

MODES = ("script", "pause", "drag")
# phi rows of the spring and damper: K/100, D/100
PHI_SCALE = 0.01


def eased(points, t_s: float) -> tuple[float, float]:
    """(value, rate) at t of waypoints [[t, value], ...]: a cosine ease between consecutive
    points (C1: zero rate at every waypoint), the first value before, the last after."""
    if t_s <= points[0][0]:
        return float(points[0][1]), 0.0
    for (t0, v0), (t1, v1) in zip(points, points[1:]):
        if t_s < t1:
            a = math.pi * (t_s - t0) / (t1 - t0)
            return v0 + (v1 - v0) * 0.5 * (1.0 - math.cos(a)), (v1 - v0) * 0.5 * math.sin(a) * math.pi / (t1 - t0)
    return float(points[-1][1]), 0.0


def _unit(d) -> tuple[float, float]:
    n = math.hypot(d[0], d[1])
    return d[0] / n, d[1] / n


def hand_target(cfg, t_s: float, start) -> tuple[np.ndarray, np.ndarray]:
    """The scripted hand's (position, velocity) in (x, y): start + offset(t) direction."""
    off, rate = eased(cfg.hand_path_m, t_s)
    nx, ny = _unit(cfg.direction)
    return (np.array([start[0] + off * nx, start[1] + off * ny]), np.array([rate * nx, rate * ny]))


class HandArm:
    """Human-arm impedance around the scripted hand path (Hogan; Kuchenbecker et al.):
    F_h = K_h (x_hand - x_m) + B_h (v_hand - v_m) in (x, y), no torque on phi; 0 from
    release_s on. Pure: ``force(t, chi, chi_dot)``; ``start`` is x_m(0)."""

    def __init__(self, cfg, start):
        self.cfg = cfg
        self.start = (float(start[0]), float(start[1]))

    def force(self, t_s: float, chi, chi_dot) -> np.ndarray:
        cfg = self.cfg
        if t_s >= cfg.release_s:
            return np.zeros(3)
        x, v = hand_target(cfg, t_s, self.start)
        k, b = cfg.hand_stiffness_npm, cfg.hand_damping_nspm
        return np.array([k * (x[0] - chi[0]) + b * (v[0] - chi_dot[0]),
                         k * (x[1] - chi[1]) + b * (v[1] - chi_dot[1]), 0.0])


def scripted_force(cfg, t_s: float) -> np.ndarray:
    """F_h(t) of a force profile (``[operator]``) for 0 <= t < release_s, then 0: ``sine``,
    a sin(w t); ``push``, ``push_profile_n`` along ``direction``. 0 for ``none`` and ``hand``
    (the hand's force depends on the arm: ``HandArm``)."""
    if cfg.profile in ("none", "hand") or t_s >= cfg.release_s:
        return np.zeros(3)
    if cfg.profile == "push":
        f, _ = eased(cfg.push_profile_n, t_s)
        nx, ny = _unit(cfg.direction)
        return np.array([f * nx, f * ny, 0.0])
    # math.sin on the 3 components (numpy's per-call overhead dominates at size 3;
    # same values as np.sin)
    a, w = cfg.amplitude_n, cfg.freq_radps
    return np.array([a[0] * math.sin(w[0] * t_s), a[1] * math.sin(w[1] * t_s), a[2] * math.sin(w[2] * t_s)])


def operator_holding(cfg, t_s: float) -> bool:
    """Whether the scripted operator's own input is still at t: the hand path or the push
    profile between two equal waypoints (or after the last), before release_s; a sine never is.

    Parameters
    ----------
    cfg : OperatorConfig
        The ``[operator]`` section.
    t_s : float
        The script's time (s).

    Returns
    -------
    bool
        True while the hand holds its position (``hand``) or the push its force (``push``).
    """
    if t_s >= cfg.release_s or cfg.profile in ("sine", "none"):
        return False
    points = cfg.hand_path_m if cfg.profile == "hand" else cfg.push_profile_n
    return eased(points, t_s)[1] == 0.0 and t_s > points[0][0]


class OperatorSource:
    """The master's F_h: the scripted profile, paused, or a drag spring."""

    def __init__(self, cfg, h_s: float, stiffness_npm: float = 200.0, damping_nspm: float = 20.0):
        self.cfg = cfg
        self.h_s = h_s
        self.mode = "script"
        self.script_steps = 0      # periods of h spent in script mode: the script's clock
        self._last_periods: int | None = None
        self.target = None
        self.stiffness_npm = stiffness_npm
        self.damping_nspm = damping_nspm
        self.invalid = 0
        self.accepted = 0
        self.last_error: str | None = None
        self._hand: HandArm | None = None  # built at the first script step (x_m(0))

    @property
    def script_time_s(self) -> float:
        return self.script_steps * self.h_s

    def holding(self, t_s: float) -> bool:
        """Whether the script's operator holds still at t (``operator_holding``): the hold
        motion metric's windows."""
        return operator_holding(self.cfg, t_s)

    def reset(self) -> None:
        self.mode = "script"
        self.script_steps = 0
        self._last_periods = None
        self.target = None
        self._hand = None

    def force(self, arm) -> np.ndarray:
        """F_h for this step (advances the script clock in script mode)."""
        # the script runs on the arm's simulated time: periods a late loop integrated with its
        # torque held (SideCore.catch_up) count, periods in another mode do not
        periods = arm.periods
        elapsed = 0 if self._last_periods is None else periods - self._last_periods
        self._last_periods = periods
        if self.mode == "script":
            self.script_steps += elapsed
            t = self.script_steps * self.h_s
            if self.cfg.profile == "hand":
                st = arm.state()
                if self._hand is None:
                    self._hand = HandArm(self.cfg, st.chi)
                return self._hand.force(t, st.chi, st.chi_dot)
            return scripted_force(self.cfg, t)
        if self.mode == "pause":
            return np.zeros(3)
        st = arm.state()
        scale = np.array([1.0, 1.0, PHI_SCALE])
        f = scale * (self.stiffness_npm * (self.target - st.chi) - self.damping_nspm * st.chi_dot)
        # a command from the network: bounded (and finite) whatever gains and target it names
        lim = np.asarray(getattr(self.cfg, "max_force_n", (np.inf,) * 3), dtype=float)
        return np.clip(np.nan_to_num(f, nan=0.0, posinf=np.inf, neginf=-np.inf), -lim, lim)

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
