"""Telemetry for viewers: one JSON object per message, decimated (~50 Hz).

Published by each side on ``bilateral/<session>/<side>/telemetry``; read by the
dashboard, recorded to MCAP, and turned back into traces for the metrics.
Self-describing on purpose (viewers and other languages need no layout).

Fields (SI units; vectors are lists of 3 floats, task order x, y, phi):
  v                  schema version (1)
  side               "master" | "slave"
  j, t_s             sample index and simulated time of the step (j h in lockstep; a real-time
                     side also counts the periods it integrated for late steps)
  wall_ns            sender's monotonic clock at publication
  q                  joint angles (rad)
  link_lengths_m     for drawing the arm
  chi, chi_dot       true task position / velocity (simulation ground truth)
  chi_hat, chi_dot_hat  observer estimates
  x_d                reference tracked at j (6: position then velocity)
  theta_hat, theta_true  lumped disturbance estimate and ground truth (m/s^2)
  s                  sliding variable (54) (PD: position error)
  band               Theorem 3 switching band per axis
  u, tau, force_ext  task force (N, N, N m), joint torque, external force
  safe               side is in its safe state (watchdog)
  controller, observer  kinds
  link               link counters and delay stats (common.wire.link.Link.stats())
  loop               loop timing (common.runtime.loop.RateLoop.stats())
Added by the real-time sides (common.runtime.side_loop.SideLoop), beyond ``build``:
  sample_time_ns     monotonic sample time of step j (what the state packet carries)
  peer_alive         the peer's liveliness token is visible
  resets, divergences, invalid_control   run-level counters
  commands_dropped   commands refused for their tag, by reason: missing_tag, unexpected_tag,
                     bad_tag, replayed (common.runtime.commands)
  sim_time_s, wall_time_s   simulated and wall time at the end of the last step done
                     (equal to within a step: late steps integrate the periods they missed)
  late_steps, caught_up_steps, max_late_ms   steps that started after their deadline, the
                     held-torque periods integrated for them, the largest lateness
  braked_steps       of caught_up_steps, those past the drives' watchdog (brakes holding)
  operator           master: {mode, script_time_s, target, stiffness_npm, damping_nspm,
                     accepted, invalid, last_error}
  environment        slave: the environment kind; wall: slave, with a wall, its geometry
                     {normal: [nx, ny] (unit, into the wall), point_m: [x, y]}
  force_channel      {architecture, passivity, force_sent: the packet's force (master F_h,
                     slave F_e as sensed), force_rendered: master F_r (3), energy_j: W of the
                     flow this side observes (null under position-position)}
"""
from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

SCHEMA_VERSION = 1

# JSON schema for MCAP (loose: viewers need the names, not the constraints)
JSON_SCHEMA = {
    "type": "object",
    "properties": {
        "v": {"type": "integer"}, "side": {"type": "string"}, "j": {"type": "integer"},
        "t_s": {"type": "number"}, "wall_ns": {"type": "integer"},
        **{k: {"type": "array", "items": {"type": "number"}} for k in (
            "q", "link_lengths_m", "chi", "chi_dot", "chi_hat", "chi_dot_hat", "x_d", "theta_hat",
            "theta_true", "s", "band", "u", "tau", "force_ext")},
        "safe": {"type": "boolean"}, "controller": {"type": "string"}, "observer": {"type": "string"},
        "link": {"type": "object"}, "loop": {"type": "object"},
    },
}

VECTOR_FIELDS = ("q", "chi", "chi_dot", "chi_hat", "chi_dot_hat", "x_d", "theta_hat", "theta_true",
                 "s", "band", "u", "tau", "force_ext")


_isfinite = math.isfinite


def _clean(v: Any) -> Any:
    """JSON-safe: arrays to lists, non-finite floats to None."""
    t = type(v)
    if t is float:
        return v if _isfinite(v) else None
    if t is np.ndarray:
        v, t = v.tolist(), list
    if t is list or t is tuple:
        return [_clean(x) for x in v]
    if t is dict:
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, (float, np.floating)):
        v = float(v)
        return v if _isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    return v


def _plain(v):
    """A record field as plain Python (lists or tuples of floats)."""
    return v.tolist() if isinstance(v, np.ndarray) else v


def build(side: str, j: int, t_s: float, wall_ns: int, record, q, link_lengths_m, band,
          safe: bool, controller: str, observer: str, link: dict | None = None,
          loop: dict | None = None) -> dict:
    """A telemetry message from a ``common.control.side.StepRecord``."""
    chi, chi_dot, _, x_hat, x_d, theta_hat, theta_true, s, u, tau, force_ext = map(_plain, record.values)
    return {
        "v": SCHEMA_VERSION, "side": side, "j": int(j), "t_s": float(t_s), "wall_ns": int(wall_ns),
        "q": _plain(q), "link_lengths_m": list(link_lengths_m),
        "chi": chi, "chi_dot": chi_dot,
        "chi_hat": x_hat[:3], "chi_dot_hat": x_hat[3:], "x_d": x_d,
        "theta_hat": theta_hat, "theta_true": theta_true,
        "s": s, "band": band, "u": u, "tau": tau, "force_ext": force_ext,
        "safe": bool(safe), "controller": controller, "observer": observer,
        "link": link or {}, "loop": loop or {},
    }


_dumps = json.JSONEncoder(separators=(",", ":"), check_circular=False).encode


def encode(msg: dict) -> bytes:
    """Compact JSON with non-finite floats as null. Straight to ``json`` when it can take
    the message as is (the common case, and cheaper than cleaning every message first)."""
    try:
        text = _dumps(msg)
    except TypeError:  # numpy scalars or arrays somewhere
        text = None
    if text is None or "NaN" in text or "Infinity" in text:
        text = _dumps(_clean(msg))
    return text.encode()


def decode(data: bytes) -> dict | None:
    """A telemetry dict, or None when the bytes are not one (never raises)."""
    try:
        msg = json.loads(bytes(data))
    except (ValueError, TypeError, UnicodeDecodeError):
        return None
    if not isinstance(msg, dict) or msg.get("v") != SCHEMA_VERSION or msg.get("side") not in ("master", "slave"):
        return None
    return msg
