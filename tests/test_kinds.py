"""Kinds as plug-ins (``common.kinds``): a toy controller and a toy environment, registered here,
run through ``sim``, ``sim --compare`` and ``stress`` with no other change; unknown kinds are
clear errors; the built-in kinds are what the entry points declare."""
from __future__ import annotations

import argparse
import csv

import numpy as np
import pytest

from common.control.law import C_GRAVITY, C_S, C_U, C_X_D, C_X_HAT
from common.errors import ConfigError
from common.jit import kernel
from common.kinds import ARCHITECTURES, CONTROLLERS, ENVIRONMENTS, ControllerKind, EnvironmentKind, Variant
from common.scenario import load_scenario


@kernel
def spring_law(P, S, ctx):
    """u = -K (x - x_d) - B x_dot + g (per axis); s = x - x_d."""
    for k in range(3):
        e = ctx[C_X_HAT + k] - ctx[C_X_D + k]
        ctx[C_U + k] = -P[k] * e - P[3 + k] * ctx[C_X_HAT + 3 + k] + ctx[C_GRAVITY + k]
        ctx[C_S + k] = e


class SpringLaw:
    def __init__(self, params: dict, h_s: float):
        self.h_s = h_s
        self.params = np.array([*params.get("k", (150.0, 150.0, 15.0)), *params.get("b", (30.0, 30.0, 1.5))])
        self.state = np.zeros(1)

    @property
    def kernel(self):
        return spring_law

    def reset(self) -> None:
        pass


SPRING = ControllerKind(
    name="spring",
    build=lambda ctrl, side, h_s: SpringLaw(ctrl.params, h_s),
    needs_gravity=True,
    variants=(Variant("spring", "toy spring law", ("controller.kind=spring",)),),
)


class SoftWall:
    """F_e = -K max(x - x0, 0) along +x, K and x0 from ``[environment.params]``."""

    def __init__(self, env):
        self.k = float(env.params.get("k_npm", 500.0))
        self.x0 = float(env.params.get("x_m", 2.9))
        self.env = env

    def force(self, arm):
        d = arm.kinematics()[2][0] - self.x0
        return np.array([-self.k * d, 0.0, 0.0]) if d > 0 else np.zeros(3)

    def reset(self):
        pass

    def handle(self, data):
        return False

    def telemetry(self):
        return {"environment": self.env.kind, "surface": {"normal": [1.0, 0.0], "point_m": [self.x0, 0.0]}}


SOFT_WALL = EnvironmentKind(name="soft-wall", force_source=SoftWall,
                            surface=lambda env: (1.0, 0.0, float(env.params.get("x_m", 2.9)), 0.0))


@pytest.fixture
def toy_kinds():
    CONTROLLERS.register(SPRING)
    ENVIRONMENTS.register(SOFT_WALL)
    yield
    CONTROLLERS.unregister("spring")
    ENVIRONMENTS.unregister("soft-wall")


def test_builtin_kinds_are_the_entry_points():
    assert set(CONTROLLERS.names()) >= {"dsmc", "pd"}
    assert set(ARCHITECTURES.names()) >= {"position-position", "position-force", "wave"}
    assert set(ENVIRONMENTS.names()) >= {"free", "wall"}
    assert [k for k in ARCHITECTURES.all() if k.supports_tdpa] == [ARCHITECTURES.get("position-force")]


@pytest.mark.parametrize("override, field", [
    ("controller.kind=nope", "controller.kind"), ("architecture.kind=nope", "architecture.kind"),
    ("environment.kind=nope", "environment.kind")])
def test_an_unknown_kind_names_the_field_and_the_known_ones(override, field):
    with pytest.raises(ConfigError) as exc:
        load_scenario("paper", [override])
    assert exc.value.field == field
    assert "unknown" in exc.value.reason and "entry-points" in exc.value.reason


def test_tdpa_is_refused_where_the_kind_does_not_support_it():
    with pytest.raises(ConfigError) as exc:
        load_scenario("contact", ["architecture.kind=wave", "architecture.passivity=tdpa"])
    assert exc.value.field == "architecture.passivity" and "'position-force'" in exc.value.reason


def test_a_toy_controller_and_environment_run_in_the_lockstep(toy_kinds):
    from common.tools.sim import simulate

    sc = load_scenario("paper", ["controller.kind=spring", "environment.kind=soft-wall", "environment.params.x_m=2.77",
                                 "sim.duration_s=3"])
    r = simulate(sc)
    t = r.trace
    assert r.metrics["status"] == "ok"
    # the toy law's kernel ran on both sides: s is exactly its x^ - x_d
    for side in ("m", "s"):
        np.testing.assert_array_equal(t[f"s_{side}"], t[f"chi_hat_{side}"] - t[f"x_d_{side}"][:, :3])
    # the toy environment pushed the slave back where it passed x = 2.77, and nowhere else
    inside = t["chi_s"][:, 0] > 2.77
    assert inside.any() and (t["force_ext_s"][inside, 0] < 0).all() and not t["force_ext_s"][~inside].any()
    # its surface gave the contact metrics (common.metrics.surface_metrics)
    assert r.metrics["slave_penetration_max_m"] == pytest.approx(t["chi_s"][:, 0].max() - 2.77)
    assert "band_m" not in t  # the toy law has no switching band


def test_a_toy_controller_is_a_compare_row_and_a_stress_controller(toy_kinds, tmp_path, capsys):
    from common.tools import sim_cli
    from common.tools.stress import cli as stress_cli

    p = argparse.ArgumentParser()
    sim_cli.add_arguments(p)
    assert sim_cli.run(p.parse_args(["--compare", "--variants", "default,spring", "--compare-delays-ms", "100",
                                     "--duration-s", "1", "--jobs", "1"])) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| ") and "---" not in line]
    assert [r.split(" | ")[0] for r in rows[1:]] == ["| default (sound)", "| toy spring law"]
    assert all("| ok |" in r for r in rows[1:])

    grid = tmp_path / "toy.toml"
    grid.write_text('duration_s = 1.0\nrelease_s = 0.5\ncontrollers = ["spring"]\n[network]\ndelay_ms = [50.0]\n')
    p = argparse.ArgumentParser()
    stress_cli.add_arguments(p)
    out = tmp_path / "out"
    assert stress_cli.run(p.parse_args(["--grid", str(grid), "--out", str(out), "--jobs", "1"])) == 0
    with (out / "results.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["controller"], r["controller_label"], r["status"]) for r in rows] == [("spring", "toy spring law", "ok")]
