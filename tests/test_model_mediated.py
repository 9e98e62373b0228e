"""Model-mediated teleoperation (``common.control.model_mediated``): the slave's surface estimate
against closed forms, the master's rendering bounded by the operator's energy whatever the model
does, the model carried by the packet, and the contact scenario's hand metrics in lockstep."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.control.architecture import NO_MODEL, ArchitectureConfig
from common.control.model_mediated import ModelMaster, SurfaceEstimator
from common.scenario import load_scenario

H = 0.001


def _press(est, n, c, k, depths):
    """Feed the estimator a spring surface F = -K (n . p - c) n at the given depths (m)."""
    model = NO_MODEL
    for d in depths:
        p = (c + d) * np.asarray(n)
        f = -k * d * np.asarray(n)
        model = est.step(tuple(p), tuple(f))
    return model


def test_estimator_recovers_a_spring_surface_exactly():
    n = (0.6, 0.8)
    est = SurfaceEstimator(H, memory_s=0.2, contact_force_n=0.5)
    assert est.step((0.0, 0.0), (0.0, 0.0)) == NO_MODEL  # nothing touched yet
    depths = 0.002 * (1 - np.cos(np.linspace(0, 3 * np.pi, 600)))  # in and out, 0 to 4 mm
    model = _press(est, n, 1.5, 8000.0, depths[1:])
    np.testing.assert_allclose(model[:2], n, atol=1e-12)
    assert model[2] == pytest.approx(1.5, abs=1e-9) and model[3] == pytest.approx(8000.0, rel=1e-6)


def test_estimator_follows_a_softer_surface_within_its_memory_and_a_moved_one_at_its_onset():
    est = SurfaceEstimator(H, memory_s=0.2, contact_force_n=0.5)
    entry = np.concatenate([np.linspace(0.00005, 0.002, 200), np.full(400, 0.002)])  # in from the surface
    assert _press(est, (1.0, 0.0), 2.8, 10000.0, entry)[3] == pytest.approx(10000.0, rel=0.01)
    # the stiffness drops to 2 kN/m under a steady press: after 5 memory time constants what is
    # left of the old one is its weight, e^-5 of the 8 kN/m difference (closed form, + 10 N/m)
    model = _press(est, (1.0, 0.0), 2.8, 2000.0, np.full(1000, 0.002))
    assert abs(model[3] - 2000.0) <= 8000.0 * math.exp(-5.0) + 10.0
    # the slave leaves; the surface is 20 mm further on at the next touch
    est.step((2.79, 0.0), (0.0, 0.0))
    model = _press(est, (1.0, 0.0), 2.82, 2000.0, np.linspace(0.0001, 0.002, 300))
    assert model[2] == pytest.approx(2.82, abs=5e-4)  # re-anchored: 20 mm moved, 0.3 mm left


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(-0.05, 0.05), st.floats(0.0, 2e4), st.floats(-0.02, 0.02),
                          st.floats(-5.0, 20.0)), min_size=5, max_size=60))
def test_a_model_update_never_adds_energy_beyond_what_the_operator_gave(steps):
    """Whatever models arrive and however the master moves: a step that changes the rendered
    model leaves its spring holding no more than before the change or than the reserve plus what
    the operator has put in, whichever is more. So an update never hands the hand energy it did
    not give (the spring itself is conservative and its damper dissipative)."""
    cfg = ArchitectureConfig(kind="model-mediated", model_tank_j=0.02, port_velocity_cutoff_hz=0.0)
    m = ModelMaster(cfg, H)
    x = 0.0
    for offset, k, dx, f_h in steps:
        v = dx / H
        x += dx
        before = m.rendered
        x_hat = (x, 0.0, 0.0, v, 0.0, 0.0)
        m.step(x_hat, x_hat, (0.0,) * 3, (0.0, 0.0), 0.0, False, peer_model=(1.0, 0.0, offset, k, 0.0),
               operator_force=(f_h, 0.0, 0.0))
        if m.rendered != before:
            budget = max(cfg.model_tank_j + m.operator_energy_j, 0.0)
            assert m.stored_j(m.rendered, (x, 0.0)) <= max(m.stored_j(before, (x, 0.0)), budget) + 1e-9


def test_a_model_arriving_under_the_hand_is_placed_where_the_operator_energy_allows():
    cfg = ArchitectureConfig(kind="model-mediated", model_tank_j=0.02, port_velocity_cutoff_hz=0.0)
    m = ModelMaster(cfg, H)
    x_hat = (2.81, 0.0, 0.0, 0.0, 0.0, 0.0)  # 10 mm past a wall at 2.80 it does not know yet
    _, f = m.step(x_hat, x_hat, (0.0,) * 3, (0.0, 0.0), 0.0, False, peer_model=(1.0, 0.0, 2.8, 1e4, 0.0),
                  operator_force=(0.0, 0.0, 0.0))
    # 1/2 K d^2 = 0.02 J at d = 2 mm: the surface is put 2 mm behind the hand, not 10
    assert m.rendered[2] == pytest.approx(2.81 - math.sqrt(2 * 0.02 / 1e4))
    assert f[0] == pytest.approx(-1e4 * math.sqrt(2 * 0.02 / 1e4))
    # out of it, the true model is taken at once
    x_hat = (2.79, 0.0, 0.0, 0.0, 0.0, 0.0)
    m.step(x_hat, x_hat, (0.0,) * 3, (0.0, 0.0), 0.0, False, peer_model=(1.0, 0.0, 2.8, 1e4, 0.0))
    assert m.rendered == (1.0, 0.0, 2.8, 1e4, 0.0)


@pytest.fixture(scope="module")
def mmt_run():
    from common.tools.sim import Lockstep

    sc = load_scenario("contact", ["architecture.kind=model-mediated", "architecture.passivity=off"])
    ls = Lockstep(sc)
    return ls, ls.run()


def test_the_model_crosses_the_channel(mmt_run):
    ls, _ = mmt_run
    slave_model, master_has = ls.channel_s.coupling.model, ls.link_m.peer_model
    assert slave_model[3] > 1000.0 and master_has[3] > 1000.0  # both sides hold a surface model
    assert master_has[:3] == pytest.approx(slave_model[:3], abs=1e-3)


def test_contact_hand_metrics_of_model_mediation(mmt_run):
    """The contact scenario (T = 300 ms, the 500 N/m hand): passive at the hand, still while the
    hand holds, a wall felt while pressing in; position-force + TDPA gives the hand 2.3 J and a
    loading stiffness of about 0 on the same run (README 'Contact')."""
    _, r = mmt_run
    m = r.metrics
    assert m["status"] == "ok"
    assert m["operator_energy_min_j"] >= -0.1
    assert m["hold_motion_pp_m"] <= 0.005
    assert m["loading_stiffness_npm"] >= 2000.0
    assert m["contact_losses"] == 0
