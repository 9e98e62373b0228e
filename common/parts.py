"""A side's own pieces, injected into the one side loop (and the lockstep) both sides run.

``common`` imports no side. A side package builds a ``SideParts`` (``master.parts.PARTS``,
``slave.parts.PARTS``) and hands it to ``common.runtime.shell.run_side``; the tools that
run both sides at once (the lockstep simulator, the bench) find them through the
entry-point group ``bilateral.sides`` that ``pyproject.toml`` declares.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import TYPE_CHECKING, Callable, Protocol

from common.errors import UserError
from common.wire.packet import Side

if TYPE_CHECKING:
    import numpy as np

    from common.scenario import Scenario

ENTRY_POINT_GROUP = "bilateral.sides"


class ForceSource(Protocol):
    """The external force on one side's end effector: F_h on the master, F_e on the slave."""

    def force(self, arm) -> "np.ndarray":
        """This step's force (task space: N, N, N m) at the arm's current state."""

    def reset(self) -> None:
        """Back to the start (a run-level reset)."""

    def handle(self, data: bytes) -> bool:
        """Apply one live command message (``command_key``); False if it was invalid (counted)."""

    def telemetry(self) -> dict:
        """What the source adds to the side's telemetry and summary."""


class CommandlessSource:
    """A force source that takes no live commands and has nothing to reset (an environment):
    subclasses give ``force`` and ``telemetry``."""

    def reset(self) -> None:
        """Nothing to reset."""

    def handle(self, data: bytes) -> bool:
        """Refuse a live command: this source takes none.

        Parameters
        ----------
        data : bytes
            A command message.

        Returns
        -------
        bool
            False (counted as invalid).
        """
        return False


@dataclass(frozen=True)
class SideParts:
    side: Side
    # scenario -> this side's force source
    force_source: Callable[["Scenario"], ForceSource]
    # attribute of common.runtime.transport.Keys whose messages go to force_source.handle
    command_key: str | None = None

    @property
    def name(self) -> str:
        return self.side.name.lower()

    @property
    def peer(self) -> Side:
        return self.side.peer

    @property
    def peer_name(self) -> str:
        return self.peer.name.lower()


@functools.cache
def side_parts(name: str) -> SideParts:
    """The registered parts of side ``name`` ('master' or 'slave')."""
    found = {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}
    if name not in found:
        raise UserError(f"no side {name!r} is registered under the entry points {ENTRY_POINT_GROUP!r} "
                        f"(found {sorted(found)}): install the project with `pip install -e .`")
    parts = found[name].load()
    if not isinstance(parts, SideParts) or parts.name != name:
        raise UserError(f"entry point {ENTRY_POINT_GROUP}:{name} is not the SideParts of {name!r}")
    return parts
