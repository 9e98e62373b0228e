"""The ``[network]`` section of a scenario: one impairment (and optional timeline) per direction."""
from __future__ import annotations

from dataclasses import dataclass, field

from common.errors import ConfigError
from netem.core import Impairment


@dataclass
class NetworkConfig:
    """Per-direction impairment: a table of Impairment fields or tc-netem text,
    e.g. m2s = "delay 300ms 20ms loss 1%".

    Parameters
    ----------
    m2s, s2m : Impairment
        Master -> slave and slave -> master impairment (default: 300 ms delay each).
    seed : int
        Seed of the emulator's randomness; each direction derives its own stream.
    m2s_timeline, s2m_timeline : str or dict
        Optional scripted timeline per direction (see :mod:`netem.timeline`).

    Raises
    ------
    ConfigError
        For a timeline that does not load, naming ``<direction>_timeline.<field>``.
    """
    # master -> slave (what the slave receives)
    m2s: Impairment = field(default_factory=lambda: Impairment(delay_ms=300.0))
    # slave -> master
    s2m: Impairment = field(default_factory=lambda: Impairment(delay_ms=300.0))
    # seed of the emulator's randomness (each direction derives its own stream)
    seed: int = 1
    # optional scripted timeline per direction (netem/timeline.py): a timeline TOML
    # path, inline TOML text, or a table; without its own `base` it starts from m2s/s2m
    m2s_timeline: str | dict = ""
    s2m_timeline: str | dict = ""

    def __post_init__(self):
        for d in ("m2s", "s2m"):  # a bad timeline fails at load, naming the field
            try:
                self.timeline(d)
            except ConfigError as exc:
                raise ConfigError(f"{d}_timeline.{exc.field}", exc.reason) from None

    def timeline(self, direction: str):
        """The direction's ``netem.timeline.Timeline``, or None when none is set.

        Parameters
        ----------
        direction : {'m2s', 's2m'}
            Which direction.

        Returns
        -------
        Timeline or None
            The timeline from ``<direction>_timeline`` (a TOML path, inline TOML or a
            table), based on the direction's impairment unless it has its own ``base``.
        """
        import tomllib
        from pathlib import Path

        from common.dataclass_io import load_toml
        from netem.timeline import Timeline

        spec = getattr(self, f"{direction}_timeline")
        if not spec:
            return None
        if isinstance(spec, str):
            try:
                spec = tomllib.loads(spec) if "\n" in spec or "=" in spec else load_toml(Path(spec))
            except tomllib.TOMLDecodeError as exc:
                raise ConfigError("toml", f"not valid TOML: {exc}") from None
        return Timeline.from_dict(spec, None if "base" in spec else getattr(self, direction))


# --------------------------------------------------------------------------- #
# The network flags every command that runs a network takes (sim, demo, netem, stress)
# --------------------------------------------------------------------------- #
DIRECTIONS = ("m2s", "s2m")


@dataclass(frozen=True)
class NetworkFlags:
    """``--m2s``/``--s2m`` (tc-netem text, replaces that direction whole) and ``--delay-ms``
    (sets both directions' delay_ms, keeps the rest), applied on top of the scenario and
    its ``--set`` overrides. A flag and a ``--set`` that both give the same setting are an
    error, not an order to remember.

    Parameters
    ----------
    m2s, s2m : str or None
        tc-netem text for that direction (None: not given).
    delay_ms : float or None
        One-way delay of both directions (ms; None: not given).
    """
    m2s: str | None = None
    s2m: str | None = None
    delay_ms: float | None = None

    def __bool__(self) -> bool:
        """Whether any flag was given."""
        return self.m2s is not None or self.s2m is not None or self.delay_ms is not None

    @classmethod
    def from_args(cls, args, overrides=None) -> "NetworkFlags":
        """The flags of ``args`` (``add_network_arguments``), checked: bad text or delay, and
        conflicts with the ``--set`` overrides (``args.overrides`` unless given), raise
        ConfigError naming the flag.

        Parameters
        ----------
        args : argparse.Namespace
            Parsed arguments; missing flags count as not given.
        overrides : list of str, optional
            The ``--set SECTION.KEY=VALUE`` overrides (default: ``args.overrides``).

        Returns
        -------
        NetworkFlags
            The flags.
        """
        import math

        flags = cls(getattr(args, "m2s", None), getattr(args, "s2m", None), getattr(args, "delay_ms", None))
        texts = {}
        for d in DIRECTIONS:
            text = getattr(flags, d)
            if text is not None:
                try:
                    texts[d] = Impairment.from_netem(text)
                except ConfigError as exc:
                    raise ConfigError(f"--{d} {exc.field}", exc.reason) from None
        if flags.delay_ms is not None:
            if not (math.isfinite(flags.delay_ms) and flags.delay_ms >= 0):
                raise ConfigError("--delay-ms", f"must be >= 0 (ms), got {flags.delay_ms}")
            for d, imp in texts.items():
                if imp.delay_ms or imp.jitter_ms:
                    raise ConfigError("--delay-ms", f"--{d} {flags_text(getattr(flags, d))} has its own delay: "
                                                    f"give the delay in one place")
        if overrides is None:
            overrides = getattr(args, "overrides", None) or []
        for item in overrides:
            key, _, value = item.partition("=")
            parts = key.strip().split(".")
            if len(parts) < 2 or parts[0] != "network" or parts[1] not in DIRECTIONS:
                continue
            d = parts[1]
            if d in texts:
                raise ConfigError(f"--{d}", f"--set {item} sets network.{d} too: use one of them")
            if flags.delay_ms is not None and _override_sets_delay(parts, value):
                raise ConfigError("--delay-ms", f"--set {item} sets network.{d}'s delay too: use one of them")
        return flags

    def apply(self, network: NetworkConfig) -> NetworkConfig:
        """``network`` with the flags applied (texts first, then the delay).

        Parameters
        ----------
        network : NetworkConfig
            The scenario's network section.

        Returns
        -------
        NetworkConfig
            A copy with the flags applied (``network`` itself when no flag was given).

        Raises
        ------
        ConfigError
            When the result is invalid (e.g. a timeline that no longer fits its direction).
        """
        import dataclasses

        changes = {d: Impairment.from_netem(getattr(self, d)) for d in DIRECTIONS if getattr(self, d) is not None}
        if self.delay_ms is not None:
            for d in DIRECTIONS:
                changes[d] = dataclasses.replace(changes.get(d, getattr(network, d)), delay_ms=float(self.delay_ms))
        if not changes:
            return network
        try:
            return dataclasses.replace(network, **changes)
        except ConfigError as exc:  # e.g. a timeline that no longer fits its direction
            raise ConfigError(f"network.{exc.field}", f"{exc.reason} (after {self.describe()})") from None

    def describe(self) -> str:
        """The flags as typed (for messages).

        Returns
        -------
        str
            E.g. ``--m2s "delay 100ms" --delay-ms 50``.
        """
        out = [f"--{d} {flags_text(getattr(self, d))}" for d in DIRECTIONS if getattr(self, d) is not None]
        if self.delay_ms is not None:
            out.append(f"--delay-ms {self.delay_ms:g}")
        return " ".join(out)

    def argv(self) -> list[str]:
        """The flags as arguments for a child command.

        Returns
        -------
        list of str
            ``argv`` items, e.g. ``["--m2s", "delay 100ms", "--delay-ms", "50.0"]``.
        """
        out = []
        for d in DIRECTIONS:
            if getattr(self, d) is not None:
                out += [f"--{d}", getattr(self, d)]
        if self.delay_ms is not None:
            out += ["--delay-ms", repr(float(self.delay_ms))]
        return out


def flags_text(text: str) -> str:
    """A flag's text as typed on a command line.

    Parameters
    ----------
    text : str
        The flag's value.

    Returns
    -------
    str
        ``text`` in double quotes.
    """
    return '"' + text + '"'


def _override_sets_delay(parts: list[str], value: str) -> bool:
    """Whether ``--set network.<d>[.key]=value`` gives that direction a delay."""
    from common.dataclass_io import _parse_scalar

    if len(parts) >= 3:
        return parts[2] in ("delay_ms", "jitter_ms")
    v = _parse_scalar(value.strip())
    if isinstance(v, str):
        try:
            imp = Impairment.from_netem(v)
        except ConfigError:
            return False  # the scenario's loader names that mistake
        return bool(imp.delay_ms or imp.jitter_ms)
    return isinstance(v, dict) and ("delay_ms" in v or "jitter_ms" in v)


def add_network_arguments(parser) -> None:
    """``--m2s``, ``--s2m`` and ``--delay-ms`` (see ``NetworkFlags``).

    Parameters
    ----------
    parser : argparse.ArgumentParser
        The command's parser; the flags go in a ``network`` argument group.
    """
    g = parser.add_argument_group("network", "on top of the scenario; the same as --set network.m2s=\"TEXT\", "
                                  "--set network.m2s.delay_ms=MS (a flag and a --set of the same setting are "
                                  "an error)")
    g.add_argument("--m2s", default=None, metavar="TEXT", help='master->slave impairment as tc-netem text, e.g. '
                   '"delay 100ms 10ms loss 1%%" (replaces network.m2s whole)')
    g.add_argument("--s2m", default=None, metavar="TEXT", help="slave->master impairment (as --m2s)")
    g.add_argument("--delay-ms", type=float, default=None, metavar="MS",
                   help="one-way delay of both directions (sets their delay_ms, keeps the rest)")
