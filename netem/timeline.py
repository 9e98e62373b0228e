"""Scripted network conditions: a timeline of impairment changes.

TOML form (times in seconds from the start of the run)::

    base = "delay 100ms 10ms"          # optional: tc-netem text or a table of fields

    [[step]]                           # from 10 s on: 500 ms delay
    at_s = 10
    set = { delay_ms = 500 }

    [[step]]                           # 20 s .. 22 s: the link is down
    at_s = 20
    outage_s = 2

    [[step]]                           # 5 s .. 10 s: delay goes linearly to 800 ms
    at_s = 5
    ramp_s = 5
    set = { delay_ms = 800 }

Semantics:

* Steps apply in order of ``at_s`` (ties: file order); each ``set`` changes
  the named :class:`~netem.core.Impairment` fields and keeps the others as
  they are at that moment.
* ``ramp_s`` > 0: numeric fields move linearly from the value in force at
  ``at_s`` to the target, reached at ``at_s + ramp_s`` (integer fields are
  rounded); non-numeric fields (distribution, loss_model, preserve_order)
  switch at ``at_s``.  A later step overrides the fields it names, also in the
  middle of an earlier ramp.
* ``outage_s`` > 0: the link is down during ``[at_s, at_s + outage_s)``:
  every packet sent in the window is dropped, and so is every packet whose
  release time falls in it (nothing is delivered during an outage); counted
  as ``dropped_outage``.
* :class:`ScheduledEmulator` applies the timeline to an
  :class:`~netem.core.Emulator` with ``reconfigure``: packets already queued
  keep their due times; during a ramp the impairment is re-evaluated at most
  every ``ramp_resolution_ns`` (1 ms by default), so a ramp is a staircase of
  1 ms steps.
"""
from __future__ import annotations

import dataclasses
import math
import typing
from bisect import bisect_right
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.errors import ConfigError
from netem.core import Emulator, Impairment, impairment_from_toml

_FIELDS = {f.name: f for f in dataclasses.fields(Impairment)}
_HINTS = typing.get_type_hints(Impairment)


def _kind(name: str) -> str:
    tp = _HINTS[name]
    if tp is bool:
        return "bool"
    if tp is int:
        return "int"
    if tp is float or tp == (float | None):
        return "float"
    return "other"


@dataclass
class Step:
    """One timeline step (see the module docstring).

    Parameters
    ----------
    at_s : float
        When the step starts (s from the start of the run), >= 0.
    set : dict
        Impairment fields and their targets.
    ramp_s : float
        Time to reach the numeric targets linearly (s); 0 switches at ``at_s``.
    outage_s : float
        Length of a link outage from ``at_s`` (s); 0 is none.

    Raises
    ------
    ConfigError
        For a negative or non-finite time, an unknown field, or a ramp without targets.
    """

    at_s: float
    set: dict[str, Any] = field(default_factory=dict)
    ramp_s: float = 0.0
    outage_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("at_s", "ramp_s", "outage_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ConfigError(name, f"must be a finite number >= 0, got {v!r}")
        if not isinstance(self.set, dict):
            raise ConfigError("set", f"must be a table of impairment fields, got {self.set!r}")
        for key in self.set:
            if key not in _FIELDS:
                raise ConfigError(f"set.{key}", f"unknown impairment field (known: {', '.join(_FIELDS)})")
        if self.ramp_s > 0 and not self.set:
            raise ConfigError("ramp_s", "a ramp needs a 'set' table with its target values")

    @property
    def at_ns(self) -> int:
        """``at_s`` in whole ns."""
        return int(round(self.at_s * 1e9))

    @property
    def ramp_ns(self) -> int:
        """``ramp_s`` in whole ns."""
        return int(round(self.ramp_s * 1e9))


@dataclass
class TimelineSpec:
    """The TOML shape: optional ``base`` and a list of ``[[step]]`` tables.

    Parameters
    ----------
    base : str or dict or None
        tc-netem text or a table of Impairment fields (see
        :func:`~netem.impairment.impairment_from_toml`).
    step : list of Step
        The steps, in file order.
    """

    base: Any = None
    step: list[Step] = field(default_factory=list)


class Timeline:
    """Impairment in force at any time, from a base and a list of steps.

    Parameters
    ----------
    base : Impairment, optional
        The impairment before the first step (default: a perfect link).
    steps : sequence of Step
        The steps, applied in order of ``at_s`` (ties: this order). Their ``set``
        values are converted to the fields' types in place.

    Raises
    ------
    ConfigError
        Naming ``step[i].set.<field>`` when a step gives an invalid impairment, right
        after it starts or after its ramp.
    """

    def __init__(self, base: Impairment | None = None, steps: "list[Step] | tuple[Step, ...]" = ()):
        self.base = base if base is not None else Impairment()
        order = sorted(range(len(steps)), key=lambda i: steps[i].at_s)
        self.steps: list[Step] = [steps[i] for i in order]
        self._base_values = {name: getattr(self.base, name) for name in _FIELDS}
        self._starts: list[dict[str, Any]] = []
        from common.dataclass_io import from_dict

        for i, step in enumerate(self.steps):
            # convert the TOML values to the field types (500 -> 500.0, ...)
            try:
                conv = from_dict(Impairment, {**self._base_values, **step.set})
            except ConfigError as exc:
                raise ConfigError(f"step[{order[i]}].set.{exc.field}", exc.reason) from None
            step.set = {k: getattr(conv, k) for k in step.set}
        for i, step in enumerate(self.steps):
            start = self._values(step.at_ns, i)
            self._starts.append(start)
            # validate the state right after the step starts and after its ramp ends
            for t in {step.at_ns, step.at_ns + step.ramp_ns}:
                try:
                    Impairment(**self._values(t, i + 1))
                except ConfigError as exc:
                    raise ConfigError(f"step[{order[i]}].set.{exc.field}", exc.reason) from None
                except TypeError as exc:  # pragma: no cover - defensive
                    raise ConfigError(f"step[{order[i]}].set", str(exc)) from None
        self._outages = [
            (s.at_ns, s.at_ns + int(round(s.outage_s * 1e9))) for s in self.steps if s.outage_s > 0
        ]
        bps = {0}
        for s in self.steps:
            bps.add(s.at_ns)
            bps.add(s.at_ns + s.ramp_ns)
        self._breakpoints = sorted(bps)
        self._ramps = [(s.at_ns, s.at_ns + s.ramp_ns) for s in self.steps if s.ramp_ns > 0]
        self._cache_key: tuple | None = None
        self._cache_imp: Impairment | None = None

    # ---- construction from TOML ---------------------------------------------
    @classmethod
    def from_dict(cls, data: dict, base: Impairment | None = None) -> "Timeline":
        """From a TOML table (``[[step]]`` list, optional ``base``); ``base``
        given here wins over the one in the table.

        Parameters
        ----------
        data : dict
            The parsed TOML table.
        base : Impairment, optional
            Overrides the table's ``base``.

        Returns
        -------
        Timeline
            The timeline.
        """
        from common.dataclass_io import from_dict

        spec = from_dict(TimelineSpec, data)
        if base is None and spec.base is not None:
            try:
                base = impairment_from_toml(spec.base)
            except ConfigError as exc:
                raise ConfigError(f"base.{exc.field}", exc.reason) from None
        return cls(base, spec.step)

    @classmethod
    def load(cls, path: "str | Path", base: Impairment | None = None) -> "Timeline":
        """From a timeline TOML file (see :meth:`from_dict`).

        Parameters
        ----------
        path : str or Path
            The TOML file.
        base : Impairment, optional
            Overrides the file's ``base``.

        Returns
        -------
        Timeline
            The timeline.
        """
        from common.dataclass_io import load_toml

        return cls.from_dict(load_toml(path), base)

    # ---- evaluation --------------------------------------------------------
    def _values(self, t: int, upto: int | None = None) -> dict[str, Any]:
        cur = dict(self._base_values)
        steps = self.steps if upto is None else self.steps[:upto]
        for i, step in enumerate(steps):
            at = step.at_ns
            if t < at:
                break
            ramp = step.ramp_ns
            in_ramp = ramp > 0 and t < at + ramp
            for key, target in step.set.items():
                if in_ramp:
                    start = self._starts[i][key]
                    kind = _kind(key)
                    if kind in ("float", "int") and start is not None and target is not None \
                            and not isinstance(target, bool) and isinstance(target, (int, float)):
                        v = start + (target - start) * (t - at) / ramp
                        cur[key] = int(round(v)) if kind == "int" else float(v)
                        continue
                cur[key] = target
        return cur

    def values_at(self, t_ns: int) -> dict[str, Any]:
        """Field values in force at ``t_ns`` (ns from the start of the run).

        Parameters
        ----------
        t_ns : int
            Time from the start of the run (ns).

        Returns
        -------
        dict
            Impairment field name -> value (ramped fields interpolated).
        """
        return self._values(int(t_ns))

    def impairment_at(self, t_ns: int) -> Impairment:
        """The :class:`Impairment` in force at ``t_ns``.

        Parameters
        ----------
        t_ns : int
            Time from the start of the run (ns).

        Returns
        -------
        Impairment
            The impairment (the same object as long as the values do not change).
        """
        values = self._values(int(t_ns))
        key = tuple(values.values())
        if key != self._cache_key:
            self._cache_imp = Impairment(**values)
            self._cache_key = key
        return self._cache_imp  # type: ignore[return-value]

    def outage_windows_ns(self) -> list[tuple[int, int]]:
        """Outage windows ``[start_ns, end_ns)``.

        Returns
        -------
        list of (int, int)
            (start_ns, end_ns) per outage, in order of start (ns from the start of the run).
        """
        return list(self._outages)

    def in_outage(self, t_ns: int) -> bool:
        """Whether the link is down at ``t_ns``.

        Parameters
        ----------
        t_ns : int
            Time from the start of the run (ns).

        Returns
        -------
        bool
            True inside an outage window.
        """
        return any(a <= t_ns < b for a, b in self._outages)

    def segment(self, t_ns: int) -> tuple[int, int | None, bool]:
        """(start, end, ramping) of the piece of the timeline containing ``t_ns``:
        between two breakpoints the impairment is constant unless ramping.

        Parameters
        ----------
        t_ns : int
            Time from the start of the run (ns).

        Returns
        -------
        start : int
            The breakpoint at or before ``t_ns`` (ns).
        end : int or None
            The next breakpoint (ns), None after the last.
        ramping : bool
            Whether a ramp is under way at ``t_ns``.
        """
        i = bisect_right(self._breakpoints, t_ns) - 1
        start = self._breakpoints[max(i, 0)]
        end = self._breakpoints[i + 1] if i + 1 < len(self._breakpoints) else None
        ramping = any(a <= t_ns < b for a, b in self._ramps)
        return start, end, ramping


class ScheduledEmulator:
    """An :class:`Emulator` driven by a :class:`Timeline` (same API as Emulator).

    Parameters
    ----------
    timeline : Timeline
        The impairment over time; its outages are set on the emulator.
    seed : int
        The emulator's seed.
    record_events : bool, optional
        The emulator's event log on.
    ramp_resolution_ns : int, optional
        During a ramp, re-evaluate the impairment at most this often (ns; 1 ms).
    """

    def __init__(self, timeline: Timeline, seed: int, record_events: bool = False,
                 ramp_resolution_ns: int = 1_000_000):
        self.timeline = timeline
        self.ramp_resolution_ns = int(ramp_resolution_ns)
        self.emulator = Emulator(timeline.impairment_at(0), seed, record_events=record_events)
        self.emulator.set_outages(timeline.outage_windows_ns())
        self._valid_from = 0
        self._valid_until: int | None = -1  # force evaluation on the first call

    def _update(self, now: int) -> None:
        until = self._valid_until
        if now >= self._valid_from and (until is None or now < until):
            return
        start, end, ramping = self.timeline.segment(now)
        if ramping:
            step_end = now + self.ramp_resolution_ns
            end = step_end if end is None else min(end, step_end)
        self._valid_from, self._valid_until = (now if ramping else start), end
        imp = self.timeline.impairment_at(now)
        if imp is not self.emulator.impairment and imp != self.emulator.impairment:
            self.emulator.reconfigure(imp, now)

    def send(self, payload: bytes, now_ns: int) -> None:
        """:meth:`Emulator.send` under the impairment in force at ``now_ns``.

        Parameters
        ----------
        payload : bytes
            The packet.
        now_ns : int
            Emulated send time (ns from the start of the run).
        """
        self._update(now_ns)
        self.emulator.send(payload, now_ns)

    def poll(self, now_ns: int) -> list[bytes]:
        """:meth:`Emulator.poll` under the impairment in force at ``now_ns``.

        Parameters
        ----------
        now_ns : int
            Emulated time (ns from the start of the run).

        Returns
        -------
        list of bytes
            The released payloads, in release order.
        """
        self._update(now_ns)
        return self.emulator.poll(now_ns)

    def poll_timed(self, now_ns: int) -> list[tuple[int, bytes]]:
        """:meth:`Emulator.poll_timed` under the impairment in force at ``now_ns``.

        Parameters
        ----------
        now_ns : int
            Emulated time (ns from the start of the run).

        Returns
        -------
        list of (int, bytes)
            (release time in ns, payload) per released packet.
        """
        self._update(now_ns)
        return self.emulator.poll_timed(now_ns)

    def next_due_ns(self) -> int | None:
        """:meth:`Emulator.next_due_ns`.

        Returns
        -------
        int or None
            The next time a poll may release something (ns), None when empty.
        """
        return self.emulator.next_due_ns()

    def stats(self) -> dict:
        """:meth:`Emulator.stats`.

        Returns
        -------
        dict
            The emulator's counters and measured delays.
        """
        return self.emulator.stats()

    @property
    def impairment(self) -> Impairment:
        """The impairment the emulator runs now."""
        return self.emulator.impairment

    @property
    def events(self):
        """The emulator's event log."""
        return self.emulator.events
