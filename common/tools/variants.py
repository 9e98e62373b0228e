"""The comparison variants, by key: the rows of ``bilateral sim --compare`` and the controllers of
``bilateral stress`` are one list.

The variants that ablate the method as a whole (the observer's form, the link, the operator's
force) are here; each controller and architecture kind brings its own (``common.kinds``). A
table lists the general variants, then the kinds' in registry order with the scenario's default
kind first.
"""
from __future__ import annotations

from common.control.architecture import ArchitectureConfig
from common.control.config import ControllerConfig
from common.errors import ConfigError
from common.kinds import ARCHITECTURES, CONTROLLERS, ENVIRONMENTS, Table, Variant

GENERAL: tuple[Variant, ...] = (
    Variant("printed", "as printed (observer, gains, lumped F_h)", scenario="printed"),
    Variant("default", "default (sound)"),
    Variant("printed-observer", "observer form (I+theta)P, printed",
            ("observer.form=printed", "observer.allow_unstable=true")),
    Variant("symmetric", "observer form symmetric", ("observer.form=symmetric", "observer.allow_unstable=true")),
    Variant("constant", "observer constant theta = 2.5", ("observer.form=constant",)),
    Variant("kalman", "observer plain Kalman ESO (theta = 0)", ("observer.form=kalman",)),
    Variant("link-latest", "link mode latest (newest wins)", ("link.mode=latest",)),
    Variant("fh-lumped", "F_h lumped into Theta (paper-literal)", ("operator.force_input=lumped",)),
)


def _ordered(registry, default: str) -> list:
    kinds = registry.all()
    return sorted(kinds, key=lambda k: (k.name != default, k.name))


def all_variants() -> list[Variant]:
    """Every variant: the general ones, then the architectures', controllers' and environments'."""
    out = list(GENERAL)
    for kind in _ordered(ARCHITECTURES, ArchitectureConfig().kind):
        out += kind.variants
    for kind in _ordered(CONTROLLERS, ControllerConfig().kind):
        out += kind.variants
    for kind in ENVIRONMENTS.all():
        out += kind.variants
    return out


def table(name: Table) -> list[Variant]:
    """The variants of one comparison table: ``"free"`` (the ablation) or ``"contact"``."""
    return [v for v in all_variants() if v.table == name]


def variant(key: str, field: str = "controllers") -> Variant:
    """The variant called ``key``; an unknown key is a ``ConfigError`` on ``field`` naming the known ones."""
    found = {v.key: v for v in all_variants()}
    if key not in found:
        raise ConfigError(field, f"unknown variant {key!r} (known: {', '.join(found)})")
    return found[key]
