"""The received reference, limited to what the peer's arm could physically do.

``ReferenceLimiter.step(x_d, x_d_next, now_ns)`` takes the reference X_d = (chi, chi_dot)
the link delivers at ``now_ns`` and returns it limited, per axis (x, y, phi):
- the position moves at most ``max_speed`` times the elapsed time;
- the velocity (chi_dot, the peer's own estimate) is saturated to ``max_speed`` and
  changes by at most ``max_accel`` times the elapsed time.
- with ``max_mean_speed`` and ``jitter`` (the Link gives them): the position stays within
  ``jitter`` of an anchor point that follows it at most ``max_mean_speed`` (the anchor moves
  towards each output, by at most ``max_mean_speed`` times the elapsed time), and the
  velocity is saturated to ``max_mean_speed``. The per-step bounds alone let a stream move
  the reference at 3 m/s in any direction every step: a key holder sending edge values with
  random signs walked the slave's reference up to its workspace boundary with a velocity
  field that disagreed with its position, and the slave, its torques saturated near the
  elbow's singularity, reached 41 m/s and diverged. What the arm is asked to follow is now
  what it can follow: a point moving at most ``max_mean_speed``, plus a noise band.
The position's second difference is not limited otherwise: in a received stream it is the
peer's sensor noise through its observer (1350 m/s^2 in the paper scenario, against 68 m/s^2
for the velocity estimate); the band takes that noise (the paper scenario's received position
stays within 1.3 mm of its anchor). Inside the limits the limiter is the identity, bit for
bit.

The first sample of a stream is limited too, from ``origin`` (``step``): what the receiver
tracked before it (its start pose), as if that had been the output one period before. A new input position further from the previous input than ``max_speed`` allows
in the time between them is counted (``implausible``): a step the peer's arm could not
have made (a forged or corrupted stream, a restarted peer). ``limited`` counts the calls
whose output differs from their input.

X_d(j+1) is limited as the step after this one would limit it (one period ``h_s``
later), without changing the state: the next call, given that value, returns it.

Pure: no I/O, no clock reads (time is passed in, integer ns).
"""
from __future__ import annotations

import math

import numpy as np

from common.errors import ConfigError
from common.jit import kernel


def _pos(name: str, v: float) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise ConfigError(name, f"must be a finite number > 0, got {v!r}")
    return float(v)


# ReferenceLimiter.state: last output position (3), velocity (3), the last input position (3),
# the anchor (3)
S_P, S_VF, S_IN, S_A = 0, 3, 6, 9
S_SIZE = 12
# the limits array: speed (3), acceleration (3), mean speed (3), jitter (3), anchored (1)
L_V, L_A, L_VM, L_J, L_ON = 0, 3, 6, 9, 12
L_SIZE = 13


class ReferenceLimiter:
    """Per-axis speed and acceleration limits on a stream of references (see the module
    docstring).

    Parameters
    ----------
    max_speed : sequence of 3 float
        Speed limits on x, y, phi: m/s, m/s, rad/s (> 0).
    max_accel : sequence of 3 float
        Limits on the change of the velocity: m/s^2, m/s^2, rad/s^2 (> 0).
    h_s : float
        The control period, s: the step X_d(j+1) is limited over.
    names : tuple of 2 str
        The config names of ``max_speed`` and ``max_accel``, for the errors.
    max_mean_speed : sequence of 3 float or None
        The anchor's speed and the velocity's saturation on x, y, phi: m/s, m/s, rad/s
        (> 0); None: no anchor.
    jitter : sequence of 3 float or None
        How far the position may be from its anchor: m, m, rad (> 0); with
        ``max_mean_speed``.
    anchor_names : tuple of 2 str
        Their config names, for the errors.

    Attributes
    ----------
    implausible : int
        Input steps the peer's arm could not have made.
    limited : int
        Calls whose X_d differs from their input.

    Raises
    ------
    ConfigError
        Not 3 values, or a value not finite and > 0.
    """

    def __init__(self, max_speed, max_accel, h_s: float, names=("max_speed", "max_accel"),
                 max_mean_speed=None, jitter=None, anchor_names=("max_mean_speed", "jitter")):
        max_speed, max_accel = tuple(max_speed), tuple(max_accel)
        if len(max_speed) != 3 or len(max_accel) != 3:
            raise ConfigError(names[0], "needs 3 values (x, y, phi)")
        self.max_speed = tuple(_pos(f"{names[0]}[{i}]", v) for i, v in enumerate(max_speed))
        self.max_accel = tuple(_pos(f"{names[1]}[{i}]", v) for i, v in enumerate(max_accel))
        self.h_s = _pos("h_s", h_s)
        if (max_mean_speed is None) != (jitter is None):
            raise ConfigError(anchor_names[0], f"goes with {anchor_names[1]}")
        self.max_mean_speed = self.jitter = None
        anchor = (0.0,) * 6 + (0.0,)
        if max_mean_speed is not None:
            vm, jt = tuple(max_mean_speed), tuple(jitter)
            if len(vm) != 3 or len(jt) != 3:
                raise ConfigError(anchor_names[0], "needs 3 values (x, y, phi)")
            self.max_mean_speed = tuple(_pos(f"{anchor_names[0]}[{i}]", v) for i, v in enumerate(vm))
            self.jitter = tuple(_pos(f"{anchor_names[1]}[{i}]", v) for i, v in enumerate(jt))
            anchor = self.max_mean_speed + self.jitter + (1.0,)
        self._limits = np.array(self.max_speed + self.max_accel + anchor)
        self.state = np.zeros(S_SIZE)
        self._out = np.zeros(12)
        self.implausible = 0
        self.limited = 0
        self.reset()

    def reset(self) -> None:
        """Forget the stream: the next sample is taken as a first one (counters kept)."""
        self.state[:] = 0.0
        self._have = False
        self._last_ns = 0
        self._in_ns = 0
        self._result = None

    def step(self, x_d: tuple, x_d_next: tuple, now_ns: int, origin=None) -> tuple[tuple, tuple]:
        """The reference limited at ``now_ns``.

        A second call at the same (or an earlier) time returns the first one's result and
        changes nothing.

        The first sample of a stream (after construction or ``reset``) is limited from
        ``origin``, what the receiver tracked until then (its start pose, its own state), as
        if ``origin`` had been the output one period ``h_s`` earlier: its position moves at
        most ``max_speed`` h_s from it and its velocity at most ``max_accel`` h_s from the
        origin's (saturated). It is not counted ``implausible`` (there is no earlier input
        to compare with). Without ``origin`` the first sample's position is taken as it is.

        Parameters
        ----------
        x_d, x_d_next : sequence of 6 float
            X_d(j) and X_d(j+1) as received, (chi, chi_dot): m, m, rad, m/s, m/s, rad/s.
        now_ns : int
            The step time, ns.
        origin : sequence of 6 float or None
            The receiver's reference before the stream's first sample (chi, chi_dot); used
            only for that sample.

        Returns
        -------
        x_d, x_d_next : tuple of 6 float
            The limited X_d(j) and X_d(j+1); the inputs themselves inside the limits.
        """
        have = self._have
        since_input_s = (now_ns - self._in_ns) * 1e-9
        if have:
            if now_ns <= self._last_ns:
                return self._result
            dt_s = (now_ns - self._last_ns) * 1e-9
        elif origin is not None:
            # the first sample, from the receiver's own reference one period before
            self._seed(origin)
            have, dt_s, since_input_s = True, self.h_s, math.inf
        else:
            dt_s = 0.0  # the first sample: its position as it is, its velocity field saturated
        if type(x_d) is not tuple:
            x_d = tuple(x_d)
        if type(x_d_next) is not tuple:
            x_d_next = tuple(x_d_next)
        flags = limit_step(self._limits, self.state, x_d, x_d_next, dt_s, since_input_s,
                           have, self.h_s, self._out)
        if flags & F_INPUT_MOVED:
            self._in_ns = now_ns
        if flags & F_IMPLAUSIBLE:
            self.implausible += 1
        if flags & (F_CHANGED | F_NEXT_CHANGED):
            out = self._out.tolist()
            if flags & F_CHANGED:
                self.limited += 1
                x_d = tuple(out[:6])
            if flags & F_NEXT_CHANGED:
                x_d_next = tuple(out[6:])
        self._have = True
        self._last_ns = now_ns
        self._result = (x_d, x_d_next)
        return self._result

    def _seed(self, origin) -> None:
        """The state as if ``origin`` (6 floats; non-finite values as 0) had been the last
        output, input and anchor, its velocity saturated to the speed limits."""
        o = [float(v) if math.isfinite(v) else 0.0 for v in tuple(origin)[:6]]
        for k in range(3):
            v = self.max_speed[k] if self.max_mean_speed is None else min(self.max_speed[k],
                                                                          self.max_mean_speed[k])
            self.state[S_P + k] = o[k]
            self.state[S_IN + k] = o[k]
            self.state[S_A + k] = o[k]
            self.state[S_VF + k] = min(v, max(-v, o[3 + k]))

    def stats(self) -> dict:
        """The counters.

        Returns
        -------
        dict
            ``{"implausible": int, "limited": int}``.
        """
        return {"implausible": self.implausible, "limited": self.limited}


F_CHANGED, F_NEXT_CHANGED, F_IMPLAUSIBLE, F_INPUT_MOVED = 1, 2, 4, 8

_compiled = False


def compile_limiter(h_s: float) -> float:
    """Compile ``limit_step`` (or load it from numba's disk cache) by stepping a throwaway
    limiter.

    The real-time sides call it before their loops, with
    ``common.control.side.compile_kernels``: otherwise the kernel compiles on the first packet
    received, inside the loop, which stalls for as long as the compile takes (without the
    disk cache, long enough for the drives to brake and the arm to jump on resuming; see
    common/tools/bench/BENCHMARKS.md, "Wire: link, packets, sender, limiter").

    Parameters
    ----------
    h_s : float
        The control period, s.

    Returns
    -------
    float
        The seconds it took; 0.0 once done in this process.
    """
    global _compiled
    if _compiled:
        return 0.0
    import time

    t0 = time.perf_counter()
    lim = ReferenceLimiter((3.0, 3.0, 3.0), (300.0, 300.0, 300.0), h_s)
    x = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    for t_ns in (0, 1_000_000):
        lim.step(x, x, t_ns)
    _compiled = True
    return time.perf_counter() - t0


@kernel
def _axes(L, p0, p1, p2, vf0, vf1, vf2, a0, a1, a2, x, dt_s, out, o):
    """One step of the three axes from the last output (positions p, velocities vf, anchors
    a) towards the input ``x`` over ``dt_s`` (0: the first sample): the limited x into
    out[o:o + 6]; returns whether it differs from x."""
    changed = False
    ps = (p0, p1, p2)
    vfs = (vf0, vf1, vf2)
    anchors = (a0, a1, a2)
    anchored = L[L_ON] > 0.0
    for k in range(3):
        v, a = L[k], L[3 + k]
        target = x[k]
        if dt_s > 0.0 and abs(target - ps[k]) > v * dt_s:
            target = ps[k] + (v * dt_s if target > ps[k] else -v * dt_s)
            changed = True
        if anchored and dt_s > 0.0:
            # within the jitter band of the anchor, which moves at most the mean speed
            reach = L[L_J + k] + L[L_VM + k] * dt_s
            if target > anchors[k] + reach:
                target = anchors[k] + reach
                changed = True
            elif target < anchors[k] - reach:
                target = anchors[k] - reach
                changed = True
        out[o + k] = target
        w = x[3 + k]
        lo, hi = -v, v
        if anchored:
            lo, hi = max(lo, -L[L_VM + k]), min(hi, L[L_VM + k])
        if dt_s > 0.0:
            lo, hi = max(lo, vfs[k] - a * dt_s), min(hi, vfs[k] + a * dt_s)
        if w > hi:
            w = hi
            changed = True
        elif w < lo:
            w = lo
            changed = True
        out[o + 3 + k] = w
    return changed


@kernel
def limit_step(L, S, x, xn, dt_s, since_input_s, have, h_s, out):
    """The limiter's step (``ReferenceLimiter.step``), compiled.

    Parameters
    ----------
    L : ndarray of ``L_SIZE`` float
        The speed limits (3), the acceleration limits (3), the mean speeds (3), the jitter
        bands (3), 1.0 with an anchor (else 0.0).
    S : ndarray of ``S_SIZE`` float
        The limiter's state, updated.
    x, xn : tuple of 6 float
        X_d(j) and X_d(j+1) as received.
    dt_s : float
        Time since the previous step, s (0.0: the first sample).
    since_input_s : float
        Time since the input position last moved, s.
    have : bool
        A previous step exists.
    h_s : float
        The control period, s.
    out : ndarray of 12 float
        Receives the limited X_d(j) (out[0:6]) and X_d(j+1) (out[6:12]).

    Returns
    -------
    int
        The ``F_*`` flags: changed, next changed, implausible, input moved.
    """
    flags = 0
    if not have:
        flags |= F_INPUT_MOVED
    elif x[0] != S[S_IN] or x[1] != S[S_IN + 1] or x[2] != S[S_IN + 2]:
        flags |= F_INPUT_MOVED
        for k in range(3):
            if abs(x[k] - S[S_IN + k]) > L[k] * since_input_s:
                flags |= F_IMPLAUSIBLE
                break
    if _axes(L, S[S_P], S[S_P + 1], S[S_P + 2], S[S_VF], S[S_VF + 1], S[S_VF + 2],
             S[S_A], S[S_A + 1], S[S_A + 2], x, dt_s, out, 0):
        flags |= F_CHANGED
    for k in range(3):
        S[S_IN + k] = x[k]
        S[S_P + k] = out[k]
        S[S_VF + k] = out[3 + k]
        if dt_s > 0.0:  # the anchor towards the output, at most the mean speed
            step = L[L_VM + k] * dt_s
            d = out[k] - S[S_A + k]
            S[S_A + k] += step if d > step else (-step if d < -step else d)
        else:  # the first sample (no origin): the anchor starts on it
            S[S_A + k] = out[k]
    if _axes(L, S[S_P], S[S_P + 1], S[S_P + 2], S[S_VF], S[S_VF + 1], S[S_VF + 2],
             S[S_A], S[S_A + 1], S[S_A + 2], xn, h_s, out, 6):
        flags |= F_NEXT_CHANGED
    return flags
