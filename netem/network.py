"""The ``[network]`` section of a scenario: one impairment (and optional timeline) per direction."""
from __future__ import annotations

from dataclasses import dataclass, field

from common.errors import ConfigError
from netem.core import Impairment


@dataclass
class NetworkConfig:
    """Per-direction impairment: a table of Impairment fields or tc-netem text,
    e.g. m2s = "delay 300ms 20ms loss 1%"."""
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
        """The direction's ``netem.timeline.Timeline``, or None when none is set."""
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
