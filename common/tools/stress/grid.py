"""Grid files: the spec of a TOML grid, its expansion into network conditions, the controllers
(built-in names or the grid's ``[variant.NAME]`` tables), and loading a built-in grid or a file."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from itertools import product
from pathlib import Path
from typing import Any, Literal

from common.errors import ConfigError, UserError
from common.tools.variants import all_variants, variant

GRID_DIR = Path(__file__).with_name("grids")

def _impairment_fields() -> dict:
    from netem.core import Impairment

    return {f.name: f for f in dataclasses.fields(Impairment)}


@dataclass
class VariantSpec:
    """A controller defined in a grid: a scenario and overrides on top."""
    label: str = ""
    scenario: str = ""  # "" = the grid's scenario
    set: list[str] = field(default_factory=list)


@dataclass
class RealtimeSpec:
    """What ``--realtime`` runs: constant delays with the default controller."""
    delays_ms: list[float] = field(default_factory=lambda: [300.0])
    controllers: list[str] = field(default_factory=lambda: ["default"])
    duration_s: float = 0.0  # 0 = the grid's duration


@dataclass
class GridSpec:
    description: str = ""
    # base scenario (built-in name or TOML path) of every run
    scenario: str = "paper"
    duration_s: float = 10.0
    # the operator force F_h stops here (metrics "after release" start here)
    release_s: float = 6.0
    seeds: list[int] = field(default_factory=lambda: [0])
    controllers: list[str] = field(default_factory=lambda: ["default"])
    # Impairment field -> list of values (cartesian product)
    network: dict[str, Any] = field(default_factory=dict)
    # extra single conditions (with optional scripted timelines)
    condition: list[dict[str, Any]] = field(default_factory=list)
    variant: dict[str, VariantSpec] = field(default_factory=dict)
    realtime: RealtimeSpec = field(default_factory=RealtimeSpec)

    def __post_init__(self):
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ConfigError("duration_s", f"must be > 0, got {self.duration_s}")
        if not (math.isfinite(self.release_s) and self.release_s >= 0):
            raise ConfigError("release_s", f"must be >= 0, got {self.release_s}")
        if not self.seeds:
            raise ConfigError("seeds", "must list at least one seed")
        if not self.controllers:
            raise ConfigError("controllers", "must list at least one controller")


@dataclass
class Condition:
    """One network condition: the impairment of both directions, plus a timeline."""
    name: str
    impairment: dict[str, Any]
    steps: list[dict[str, Any]] = field(default_factory=list)
    directions: Literal["both", "m2s", "s2m"] = "both"
    scripted: bool = False  # from [[condition]] rather than the product

    @property
    def outage_s(self) -> float:
        return float(sum(s.get("outage_s", 0.0) for s in self.steps))


@dataclass
class Controller:
    name: str
    label: str
    scenario: str | None  # None = the grid's scenario
    overrides: list[str]


@dataclass
class Grid:
    name: str
    spec: GridSpec
    conditions: list[Condition]
    controllers: list[Controller]
    axes: dict[str, list]  # the swept fields and their values (product order)

    @property
    def runs(self) -> int:
        return len(self.conditions) * len(self.controllers) * len(self.spec.seeds)


def fmt_value(v) -> str:
    """A grid value as the names and labels show it: 300.0 -> "300"."""
    if isinstance(v, float) and v.is_integer():
        return str(int(v))
    return str(v)


_SHORT = {"delay_ms": ("delay", "ms"), "jitter_ms": ("jitter", "ms"), "loss_pct": ("loss", "%"),
          "reorder_pct": ("reorder", "%"), "reorder_gap": ("gap", ""), "duplicate_pct": ("dup", "%"),
          "corrupt_pct": ("corrupt", "%")}


def condition_name(imp: dict[str, Any]) -> str:
    """e.g. "delay 300 ms, jitter 20 ms, loss 5 %" (zero-valued fields left out, delay always)."""
    parts = []
    for k, v in imp.items():
        if k != "delay_ms" and (v in (0, 0.0, None, False) or (k == "reorder_gap" and v == 1)):
            continue
        word, unit = _SHORT.get(k, (k, ""))
        parts.append(f"{word} {fmt_value(v)}{' ' + unit if unit else ''}")
    return ", ".join(parts)


def _check_impairment(imp: dict[str, Any], where: str) -> dict[str, Any]:
    from common.dataclass_io import from_dict
    from netem.core import Impairment

    try:
        conv = from_dict(Impairment, imp)
    except ConfigError as exc:
        raise ConfigError(f"{where}.{exc.field}", exc.reason) from None
    return {k: getattr(conv, k) for k in imp}


def resolve_controller(name: str, spec: GridSpec) -> Controller:
    """A grid's controller: its own ``[variant.NAME]`` table, or a variant of ``bilateral sim
    --compare`` by key (``common.tools.variants``)."""
    if name in spec.variant:
        v = spec.variant[name]
        return Controller(name, v.label or name, v.scenario or None, list(v.set))
    keys = [v.key for v in all_variants()]
    if name not in keys:
        raise ConfigError("controllers", f"unknown controller '{name}' (known: "
                          f"{', '.join([*keys, *spec.variant])}; define others in [variant.NAME])")
    v = variant(name)
    return Controller(name, v.label, v.scenario, list(v.overrides))


def parse_grid(data: dict, name: str = "grid") -> Grid:
    """Expand a grid table (parsed TOML) into conditions and controllers."""
    from common.dataclass_io import from_dict

    spec = from_dict(GridSpec, data)
    fields = _impairment_fields()
    axes: dict[str, list] = {}
    for key, values in spec.network.items():
        if key not in fields:
            raise ConfigError(f"network.{key}", f"unknown impairment field (known: {', '.join(fields)})")
        values = values if isinstance(values, list) else [values]
        if not values:
            raise ConfigError(f"network.{key}", "must list at least one value")
        axes[key] = values
    conditions: list[Condition] = []
    keys = list(axes)
    for combo in product(*(axes[k] for k in keys)):
        imp = _check_impairment(dict(zip(keys, combo)), "network")
        conditions.append(Condition(condition_name(imp), imp))
    known = {"name", "step", "directions"}
    for i, cond in enumerate(spec.condition):
        where = f"condition[{i}]"
        for key in cond:
            if key not in known and key not in fields:
                raise ConfigError(f"{where}.{key}", f"unknown key (known: {', '.join(sorted(known))}, "
                                  "or an impairment field)")
        imp = _check_impairment({k: v for k, v in cond.items() if k in fields}, where)
        steps = cond.get("step", [])
        if not isinstance(steps, list) or not all(isinstance(s, dict) for s in steps):
            raise ConfigError(f"{where}.step", "must be a list of [[condition.step]] tables")
        directions = cond.get("directions", "both")
        if directions not in ("both", "m2s", "s2m"):
            raise ConfigError(f"{where}.directions", f"must be one of both, m2s, s2m, got {directions!r}")
        if steps:  # validate the timeline now, naming the step
            from netem.core import Impairment
            from netem.timeline import Timeline

            base = Impairment(**{**{"delay_ms": 300.0}, **imp})
            try:
                Timeline.from_dict({"step": steps}, base)
            except ConfigError as exc:
                raise ConfigError(f"{where}.{exc.field}", exc.reason) from None
        label = cond.get("name") or condition_name(imp) + (" + timeline" if steps else "")
        conditions.append(Condition(str(label), imp, [dict(s) for s in steps], directions, scripted=True))
    if not conditions:
        raise ConfigError("network", "the grid has no conditions ([network] axes or [[condition]] tables)")
    names = [c.name for c in conditions]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError("condition", f"two conditions share the name '{dup[0]}' (give each a 'name')")
    controllers = [resolve_controller(c, spec) for c in spec.controllers]
    return Grid(name, spec, conditions, controllers, axes)


def load_grid_data(name_or_path: str) -> tuple[str, dict]:
    """(the grid's name, its parsed TOML table) of a built-in grid or a grid file."""
    from common.dataclass_io import load_toml

    path = Path(name_or_path)
    if not path.suffix and (GRID_DIR / f"{name_or_path}.toml").exists():
        path = GRID_DIR / f"{name_or_path}.toml"
    elif not path.exists():
        builtin = ", ".join(sorted(p.stem for p in GRID_DIR.glob("*.toml")))
        raise UserError(f"--grid: '{name_or_path}' is neither a file nor a built-in grid ({builtin})")
    return path.stem, load_toml(path)


def load_grid(name_or_path: str) -> Grid:
    name, data = load_grid_data(name_or_path)
    try:
        return parse_grid(data, name)
    except ConfigError as exc:
        raise ConfigError(f"{name}.toml: {exc.field}", exc.reason) from None
