"""Kinds as plug-ins: a controller, an architecture or an environment is one module, found by name.

A kind's module exports one object (a :class:`ControllerKind`, :class:`ArchitectureKind` or
:class:`EnvironmentKind`) that carries everything the rest of the code asks of the kind: how to
build it, what it draws and measures, and its ``--compare`` variants. Nothing outside the kind's
module branches on its name: the tools, the side loop and the dashboard ask the registry.

The built-in kinds are entry points of ``pyproject.toml``, one line each::

    [project.entry-points."bilateral.controllers"]
    dsmc = "common.control.sliding_mode:KIND"

so a package of its own can add kinds the same way. ``CONTROLLERS.register(kind)`` (or ``ARCHITECTURES``, ``ENVIRONMENTS``) adds one at
run time (a test, a notebook); the processes a sweep forks inherit it.

This is a base module: it imports nothing of the project but the errors.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Any, Callable, Generic, Literal, TypeVar

from common.errors import ConfigError, UserError

Table = Literal["free", "contact"]


@dataclass(frozen=True)
class Variant:
    """One row of ``bilateral sim --compare`` and one controller of ``bilateral stress``, by key.

    Parameters
    ----------
    key : str
        The short name grids and the command line use (``controllers = ["default", "pd"]``).
    label : str
        The row's label in the comparison tables.
    overrides : tuple of str
        ``section.key=value`` overrides applied on top of the chosen scenario.
    scenario : str or None
        A scenario that replaces the chosen one (``"printed"``), or None to keep it.
    table : {"free", "contact"}
        The table the variant belongs to: free space (the ablation) or contact (the architectures).
    """
    key: str
    label: str
    overrides: tuple[str, ...] = ()
    scenario: str | None = None
    table: Table = "free"


@dataclass(frozen=True)
class ControllerKind:
    """A control law: what a side needs to run it in its compiled step.

    Parameters
    ----------
    name : str
        ``controller.kind`` in a scenario.
    build : callable
        ``build(controller_config, side, h_s) -> law`` with ``side`` ``"master"`` or ``"slave"``.
        The law object holds ``h_s`` (s), ``params`` and ``state`` (float64 arrays the kernel reads
        and updates in place), ``reset()`` and ``kernel``: a compiled
        ``kernel(params, state, ctx)`` that reads the step's context and writes the task force u
        (N, N, N m) and the reported sliding variable s into it (``common.control.law``).
    needs_gravity : bool
        Whether the context's task-space gravity is filled (the joint gravity is read from DART).
    switching_band : callable
        ``switching_band(controller_config, side) -> 3 floats or None``: the band |s| reaches, drawn
        on the dashboard's sliding-variable plot and stored with the lockstep trace.
    local_damping_nspm : callable
        ``local_damping_nspm(controller_config, side) -> 3 floats``: the damping (N s/m, N s/m,
        N m s/rad) the law injects; the passivity layer credits what it dissipates.
    variants : tuple of Variant
        The kind's rows of ``sim --compare`` and controllers of ``stress``.
    """
    name: str
    build: Callable[[Any, str, float], Any]
    needs_gravity: bool = False
    switching_band: Callable[[Any, str], Any] = lambda cfg, side: None
    local_damping_nspm: Callable[[Any, str], Any] = lambda cfg, side: (0.0, 0.0, 0.0)
    variants: tuple[Variant, ...] = ()


@dataclass(frozen=True)
class ArchitectureKind:
    """What crosses the channel and what each side does with it (``common.control.architecture``).

    Parameters
    ----------
    name : str
        ``architecture.kind`` in a scenario.
    master_coupling : callable or None
        ``master_coupling(architecture_config, h_s, damping_nspm) -> coupling``: the master's port
        (its reference and the force it renders); None: the master tracks the slave's state as the
        paper's position-position does.
    slave_coupling : callable or None
        ``slave_coupling(architecture_config, h_s, x0) -> coupling``: the slave's port; None as above.
    supports_tdpa : bool
        Whether ``architecture.passivity = "tdpa"`` applies to it.
    variants : tuple of Variant
        The kind's rows of the contact comparison.
    """
    name: str
    master_coupling: Callable[..., Any] | None = None
    slave_coupling: Callable[..., Any] | None = None
    supports_tdpa: bool = False
    variants: tuple[Variant, ...] = ()


@dataclass(frozen=True)
class EnvironmentKind:
    """What the slave touches: its force, its geometry and what is measured of contact with it.

    Parameters
    ----------
    name : str
        ``environment.kind`` in a scenario.
    force_source : callable
        ``force_source(environment_config) -> ForceSource`` (``common.parts.ForceSource``): F_e on
        the slave's end effector (N, N, N m) at each step.
    surface : callable
        ``surface(environment_config) -> (n_x, n_y, p_x, p_y) or None``: the contact surface as a
        unit normal into the environment and a point of it (m); None in free space. The contact
        metrics, the contact plot and the dashboard's drawing all read it from here.
    variants : tuple of Variant
        The kind's own comparison rows (besides the architectures').
    """
    name: str
    force_source: Callable[[Any], Any]
    surface: Callable[[Any], "tuple[float, float, float, float] | None"] = lambda env: None
    variants: tuple[Variant, ...] = ()


K = TypeVar("K")


@dataclass
class Registry(Generic[K]):
    """The kinds of one sort, by name: the entry points of ``group``, then those registered.

    Parameters
    ----------
    what : str
        The sort's name in messages (``"controller"``).
    group : str
        The entry-point group the built-in kinds are loaded from (``"bilateral.controllers"``).
    field_name : str
        The scenario field an unknown name is reported on (a ``ConfigError``).
    """
    what: str
    group: str
    field_name: str
    _kinds: dict[str, K] | None = field(default=None, repr=False)

    def _load(self) -> dict[str, K]:
        if self._kinds is None:
            kinds: dict[str, K] = {}
            for ep in entry_points(group=self.group):
                kind = ep.load()
                if getattr(kind, "name", None) != ep.name:
                    raise UserError(f"entry point {self.group}:{ep.name} is not a {self.what} kind named "
                                    f"{ep.name!r} (got {kind!r})")
                kinds[ep.name] = kind
            if not kinds:
                raise UserError(f"no {self.what} kind is registered under the entry points {self.group!r}: "
                                "install the project with `pip install -e .`")
            self._kinds = kinds
        return self._kinds

    def register(self, kind: K) -> K:
        """Add ``kind`` (or replace the one of its name); returns it.

        Parameters
        ----------
        kind : ControllerKind, ArchitectureKind or EnvironmentKind
            The kind, registered under ``kind.name``.

        Returns
        -------
        same as ``kind``
            ``kind`` itself (so that it can be used as ``KIND = CONTROLLERS.register(...)``).
        """
        self._load()[kind.name] = kind
        return kind

    def unregister(self, name: str) -> None:
        """Remove the kind called ``name``; an unknown name is ignored.

        Parameters
        ----------
        name : str
            The kind's name.
        """
        self._load().pop(name, None)

    def get(self, name: str) -> K:
        """The kind called ``name``; an unknown name is a ``ConfigError`` on ``field_name``.

        Parameters
        ----------
        name : str
            The kind's name (``controller.kind``, ``architecture.kind``, ``environment.kind``).

        Returns
        -------
        ControllerKind, ArchitectureKind or EnvironmentKind
            The registered kind.

        Raises
        ------
        ConfigError
            When no kind of this sort is called ``name`` (the message lists the known ones).
        UserError
            When no kind at all is registered under ``group`` (the project is not installed).
        """
        kinds = self._load()
        if name not in kinds:
            raise ConfigError(self.field_name, f"unknown {self.what} kind {name!r} (known: {', '.join(kinds)}; "
                              f"a new kind is a module and one line under [project.entry-points.\"{self.group}\"] "
                              "in pyproject.toml, then `pip install -e .`)")
        return kinds[name]

    def names(self) -> list[str]:
        """The registered kinds' names.

        Returns
        -------
        list of str
            The names, the entry points' first, in registration order.
        """
        return list(self._load())

    def all(self) -> list[K]:
        """The registered kinds.

        Returns
        -------
        list of ControllerKind, ArchitectureKind or EnvironmentKind
            The kinds, in the order of ``names``.
        """
        return list(self._load().values())


CONTROLLERS: Registry[ControllerKind] = Registry("controller", "bilateral.controllers", "kind")
ARCHITECTURES: Registry[ArchitectureKind] = Registry("architecture", "bilateral.architectures", "kind")
ENVIRONMENTS: Registry[EnvironmentKind] = Registry("environment", "bilateral.environments", "kind")


def controller(name: str) -> ControllerKind:
    """The controller kind called ``name`` (``CONTROLLERS.get``).

    Parameters
    ----------
    name : str
        ``controller.kind`` (``"dsmc"``, ``"pd"``).

    Returns
    -------
    ControllerKind
        The registered kind.
    """
    return CONTROLLERS.get(name)


def architecture(name: str) -> ArchitectureKind:
    """The architecture kind called ``name`` (``ARCHITECTURES.get``).

    Parameters
    ----------
    name : str
        ``architecture.kind`` (``"position-position"``, ``"position-force"``, ``"wave"``).

    Returns
    -------
    ArchitectureKind
        The registered kind.
    """
    return ARCHITECTURES.get(name)


def environment(name: str) -> EnvironmentKind:
    """The environment kind called ``name`` (``ENVIRONMENTS.get``).

    Parameters
    ----------
    name : str
        ``environment.kind`` (``"free"``, ``"wall"``).

    Returns
    -------
    EnvironmentKind
        The registered kind.
    """
    return ENVIRONMENTS.get(name)
