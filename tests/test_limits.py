"""Bounded by construction: actuator limits (arm.max_task_force_n, arm.max_joint_torque_nm)
and the received-reference limiter (link.max_speed_mps, ...): properties of the limiter, the
saturated step with its observer input, a 1 m step in the master's position in lockstep, and
the paper scenario, where no limit acts."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.control.side import S_J, S_JD, S_V, SideCore
from common.errors import ConfigError
from common.scenario import load_scenario
from common.tools.sim import Lockstep, simulate
from common.wire.limiter import ReferenceLimiter
from common.wire.packet import Side

H_S = 1e-3
H_NS = 1_000_000
VMAX = (3.0, 2.0, 4.0)
AMAX = (300.0, 200.0, 400.0)


def _limiter():
    return ReferenceLimiter(VMAX, AMAX, H_S)


def _tol(x):
    return 1e-9 * max(1.0, abs(x))


finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)
states = st.tuples(*[finite] * 6)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(states, states, st.integers(1, 5_000_000)), min_size=2, max_size=40))
def test_limiter_output_never_exceeds_the_limits(steps):
    lim = _limiter()
    t = 0
    outs = []
    for x, xn, dt in steps:
        t += dt
        out, nxt = lim.step(x, xn, t)
        outs.append((t, out, nxt))
        assert all(math.isfinite(v) for v in out + nxt)
        for k in range(3):
            assert abs(out[3 + k]) <= VMAX[k] and abs(nxt[3 + k]) <= VMAX[k]
    for (t0, a, an), (t1, b, _) in zip(outs, outs[1:]):
        dt = (t1 - t0) * 1e-9
        for k in range(3):
            assert abs(b[k] - a[k]) <= VMAX[k] * dt + _tol(b[k]), "position rate"
            assert abs(b[3 + k] - a[3 + k]) <= AMAX[k] * dt + _tol(b[3 + k]), "velocity change"
            assert abs(an[k] - a[k]) <= VMAX[k] * H_S + _tol(an[k]), "X_d(j+1)"


def _smooth(draw_values, n):
    """A stream sampled at h inside the limits (with a margin for rounding): positions that
    move at most 0.9 max_speed per step, noise-like, and a velocity whose steps stay within
    0.9 max_accel h."""
    p0, v0, steps, dv = draw_values
    xs = []
    p, v = list(p0), list(v0)
    for j in range(n):
        xs.append(tuple(p) + tuple(v))
        for k in range(3):
            p[k] += steps[j % len(steps)][k] * VMAX[k] * H_S
            v[k] = max(-0.9 * VMAX[k], min(0.9 * VMAX[k], v[k] + dv[j % len(dv)][k] * AMAX[k] * H_S))
    return xs


unit = st.floats(-0.9, 0.9)
starts = st.tuples(st.tuples(*[st.floats(-10, 10)] * 3),
                   st.tuples(*[st.floats(-0.9 * v, 0.9 * v) for v in VMAX]),
                   st.lists(st.tuples(unit, unit, unit), min_size=1, max_size=20),
                   st.lists(st.tuples(unit, unit, unit), min_size=1, max_size=20))


@settings(max_examples=200, deadline=None)
@given(starts, st.integers(2, 200))
def test_limiter_is_the_identity_inside_the_limits(start, n):
    xs = _smooth(start, n + 1)
    lim = _limiter()
    for j in range(n):
        out, nxt = lim.step(xs[j], xs[j + 1], (j + 1) * H_NS)
        assert out == xs[j] and nxt == xs[j + 1]  # bit for bit
    assert lim.limited == 0 and lim.implausible == 0


def test_limiter_next_is_what_the_next_step_returns_and_a_step_is_implausible_once():
    lim = _limiter()
    x = (0.0,) * 6
    jump = (0.5, 0.0, 0.0, 0.0, 0.0, 0.0)
    lim.step(x, x, H_NS)
    prev_next = None
    for j in range(2, 400):
        out, nxt = lim.step(jump, jump, j * H_NS)
        if prev_next is not None:
            assert out == prev_next
        prev_next = nxt
    assert lim.implausible == 1
    assert out == jump  # reached it: 0.5 m at 3 m/s
    assert lim.step((9.0,) * 6, (9.0,) * 6, 399 * H_NS) == (out, nxt)  # same time: unchanged


def test_limit_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="link.max_speed_mps"):
        load_scenario("paper", ["link.max_speed_mps=0"])
    with pytest.raises(ConfigError, match=r"max_task_force_n\[2\]"):
        load_scenario("paper", ["arm.max_task_force_n=[150,150,-1]"])
    with pytest.raises(ConfigError, match=r"max_joint_torque_nm\[0\]"):
        load_scenario("paper", ["arm.max_joint_torque_nm=[0,1,1]"])


@pytest.mark.parametrize("kind", ["dsmc", "pd"])
def test_saturated_step_and_the_observer_gets_the_applied_torque(kind):
    """A reference 0.5 m away with low limits: u and tau at their limits, and the observer's
    input v = J M^-1 (tau - C q') + J' q' is the saturated torque's (no windup)."""
    sc = load_scenario("paper", ["sim.noise_std_m=0", f"controller.kind={kind}", "arm.max_task_force_n=[8,8,1]",
                                 "arm.max_joint_torque_nm=[60,20,1]", "operator.profile=none"])
    core = SideCore(sc, "slave", np.random.default_rng(0))
    x0 = core.own_state_estimate_tuple()
    far = (x0[0] - 0.5, x0[1] + 0.2, x0[2] + 0.5, 0.0, 0.0, 0.0)
    u_lim, tau_lim = np.array(sc.arm.max_task_force_n), np.array(sc.arm.max_joint_torque_nm)
    hit_u = hit_tau = False
    for j in range(300):
        sk = core.arm.skel
        k = core.arm.nominal_k
        M, C, dq = k * sk.getMassMatrix(), k * sk.getCoriolisForces(), sk.getVelocities()
        rec = core.step(far, far, np.zeros(3))
        assert np.all(np.abs(rec.u) <= u_lim) and np.all(np.abs(rec.tau) <= tau_lim)
        hit_u |= bool(np.any(np.abs(rec.u) == u_lim))
        hit_tau |= bool(np.any(np.abs(rec.tau) == tau_lim))
        J = core.state[S_J:S_J + 9].reshape(3, 3)
        v = J @ np.linalg.solve(M, rec.tau - C) + core.state[S_JD:S_JD + 3]
        np.testing.assert_allclose(core.state[S_V:S_V + 3], v, rtol=1e-9, atol=1e-9)
    assert hit_u and hit_tau
    assert rec.data[39] > u_lim.max()  # the law asked for more than it got


def _step_run(sets, controller="dsmc"):
    """Lockstep, paper scenario at rest; from t = 1 s the master's position, as the slave
    receives it, is 1 m further in -x (and the slave's, as the master receives it, shifted
    back from when its reference moves): the pair must carry the slave 1 m."""
    sc = load_scenario("paper", ["sim.duration_s=6", "operator.profile=none", f"controller.kind={controller}"]
                       + sets)
    ls = Lockstep(sc)
    send = ls._send
    t_step, d = 1.0, sc.network.m2s.delay_ms / 1e3

    def shifted(side, em, x_hat, safe, now_ns):
        t = now_ns / 1e9
        if (side == Side.MASTER and t >= t_step) or (side == Side.SLAVE and t >= t_step + d):
            x_hat = (x_hat[0] + (-1.0 if side == Side.MASTER else 1.0),) + tuple(x_hat[1:])
        send(side, em, x_hat, safe, now_ns)

    ls._send = shifted
    return sc, ls.run()


def _settled(tr, tol_m=0.005, speed_mps=0.05):
    off = tr["chi_s"][-500:] - tr["chi_m"][-500:]
    return (np.abs(off[:, 0] + 1.0).max() < tol_m and np.abs(off[:, 1:]).max() < tol_m
            and np.abs(tr["chi_dot_s"][-500:]).max() < speed_mps)


def test_one_metre_step_is_limited_and_the_pair_settles():
    sc, r = _step_run([])
    tr = r.trace
    assert r.metrics["status"] == "ok" and len(tr["t_s"]) == sc.steps
    assert r.link_stats["slave"]["implausible"] == 1 and r.link_stats["slave"]["limited"] > 0
    assert np.abs(tr["x_d_s"][:, 3]).max() <= sc.link.max_speed_mps
    assert np.abs(tr["chi_dot_s"][:, :2]).max() <= sc.link.max_speed_mps
    assert _settled(tr)


@pytest.mark.parametrize("controller", ["dsmc", "pd"])
def test_one_metre_step_unlimited_reference_saturates_and_settles(controller):
    """With the reference limiter off the slave's law meets the whole step: |u| reaches its
    limit and never passes it, nothing diverges, and the pair settles (PD, the baseline, slowly
    and with its usual offset in phi)."""
    sc, r = _step_run(["link.max_speed_mps=1e6", "link.max_accel_mps2=1e12", "link.max_rate_radps=1e6",
                       "link.max_angular_accel_radps2=1e12", "link.max_mean_speed_mps=1e6",
                       "link.max_mean_rate_radps=1e6", "link.jitter_m=1e6", "link.jitter_rad=1e6"] + (["sim.duration_s=9"] if controller == "pd" else []),
                      controller)
    tr = r.trace
    lim = np.array(sc.arm.max_task_force_n)
    assert r.metrics["status"] == "ok" and len(tr["t_s"]) == sc.steps
    peak = np.abs(tr["u_s"]).max(axis=0)
    assert np.all(peak <= lim) and np.any(peak == lim)
    assert np.all(np.abs(tr["tau_s"]).max(axis=0) <= np.array(sc.arm.max_joint_torque_nm))
    assert _settled(tr) if controller == "dsmc" else _settled(tr, 0.03, 0.1)


def test_paper_scenario_no_limit_acts():
    """The limits are a few times the paper scenario's peaks: they never act in it (so its
    trajectories are those without limits, bit for bit)."""
    sc = load_scenario("paper", ["sim.duration_s=10"])
    r = simulate(sc)
    for side in ("master", "slave"):
        assert r.link_stats[side]["limited"] == 0 and r.link_stats[side]["implausible"] == 0
    for s in "ms":
        assert np.all(np.abs(r.trace[f"u_{s}"]).max(axis=0) < 0.5 * np.array(sc.arm.max_task_force_n))
        assert np.all(np.abs(r.trace[f"tau_{s}"]).max(axis=0) < 0.5 * np.array(sc.arm.max_joint_torque_nm))


# ---------------------------------------------------------------- a session's first sample, the anchor

def test_first_sample_is_limited_from_the_origin_not_taken_as_it_is():
    """A stream's first sample (a new link, after a reset) is approached from what the
    receiver tracked before it, as if that had been the output one period before; it is not
    implausible (nothing to compare it with). Without an origin the old rule stays."""
    origin = (1.0, 2.0, 0.5, 0.0, 0.0, 0.0)
    edge = (1e6, -1e6, 1e6, -1e6, 1e6, -1e6)
    lim = _limiter()
    out, nxt = lim.step(edge, edge, H_NS, origin)
    for k in range(3):
        assert abs(out[k] - origin[k]) <= VMAX[k] * H_S + _tol(out[k])
        assert abs(out[3 + k]) <= AMAX[k] * H_S + 1e-12  # from the origin's velocity (0)
        assert abs(nxt[k] - out[k]) <= VMAX[k] * H_S + _tol(nxt[k])
    assert lim.implausible == 0 and lim.limited == 1
    inside = (1.0001, 2.0, 0.5, 0.01, 0.0, 0.0)
    lim = _limiter()
    assert lim.step(inside, inside, H_NS, origin) == (inside, inside)  # inside: as it is
    lim = _limiter()
    assert lim.step(edge, edge, H_NS)[0][:3] == edge[:3]  # no origin: as before


def test_a_new_link_approaches_its_first_packet_from_the_start_pose():
    """Link.hold gives the start pose to the limiter: a first packet at the edge of the
    valid range moves the reference one step's worth, not 10^6 m."""
    from common.wire.link import Link, LinkConfig
    from common.wire.packet import Codec
    from common.wire.sender import StateSender

    cfg = LinkConfig(mode="latest")
    key = bytes(range(32))
    link = Link(cfg, H_S, Side.MASTER, key)
    sender = StateSender(Side.MASTER, Codec(key), 7)
    x0 = (2.7, 3.3, 1.5, 0.0, 0.0, 0.0)
    t = 10 ** 9
    link.receive(sender.encode(0, t, (1e6, -1e6, 1e6, 1e6, -1e6, 1e6), False), t)
    x_d, x_next, _ = link.hold(x0, t)
    assert max(abs(a - b) for a, b in zip(x_d[:3], x0[:3])) <= cfg.max_speed_mps * H_S + 1e-12
    assert max(abs(v) for v in x_d[3:]) <= cfg.max_accel_mps2 * H_S + 1e-12


VM = (0.5, 0.4, 0.6)
JIT = (0.005, 0.004, 0.01)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(states, st.integers(1, 5_000_000)), min_size=2, max_size=60))
def test_anchored_limiter_bounds_the_sustained_speed(steps):
    """With the anchor, over any window the position moves at most max_mean_speed times its
    length plus twice the jitter band, and the velocity stays within max_mean_speed."""
    lim = ReferenceLimiter(VMAX, AMAX, H_S, max_mean_speed=VM, jitter=JIT)
    origin = (0.0,) * 6
    t, outs = 0, []
    for x, dt in steps:
        t += dt
        out, nxt = lim.step(x, x, t, origin)
        assert all(math.isfinite(v) for v in out + nxt)
        outs.append((t, out))
        for k in range(3):
            assert abs(out[3 + k]) <= VM[k] and abs(nxt[3 + k]) <= VM[k]
    for i, (t0, a) in enumerate(outs):
        for t1, b in outs[i + 1:]:
            for k in range(3):
                assert abs(b[k] - a[k]) <= VM[k] * (t1 - t0) * 1e-9 + 2 * JIT[k] + _tol(b[k])


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2 ** 32 - 1), st.integers(2, 300))
def test_anchored_limiter_is_the_identity_for_a_stream_it_can_follow(seed, n):
    """A stream moving at 0.8 max_mean_speed with noise within 0.4 jitter (and small enough
    for the per-step limits), its velocity constant, comes out bit for bit."""
    rng = np.random.default_rng(seed)
    lim = ReferenceLimiter(VMAX, AMAX, H_S, max_mean_speed=VM, jitter=JIT)
    base = rng.uniform(-1, 1, 3)
    speed = rng.uniform(-0.8, 0.8, 3) * np.array(VM)
    xs = []
    for j in range(n + 1):
        noise = np.minimum(0.4 * np.array(JIT), 0.04 * np.array(VMAX) * H_S)
        p = base + speed * j * H_S + rng.uniform(-1, 1, 3) * noise
        xs.append(tuple(float(v) for v in p) + tuple(float(v) for v in speed))
    origin = xs[0]
    for j in range(n):
        assert lim.step(xs[j], xs[j + 1], (j + 1) * H_NS, origin) == (xs[j], xs[j + 1])
    assert lim.limited == 0 and lim.implausible == 0


# ---------------------------------------------------------------- a key holder's stream

def _forged_stream_run(seed, stream, keyed=True, steps=3000, reset_at=None):
    """The slave (SideLoop on a FakeClock) fed only by a forger that may hold the key: its
    packets are tagged and well-formed, stamped now, with the values ``stream(rng, k, x0)``
    gives. Returns (divergences, the slave's peak |chi_dot| per axis, the scenario)."""
    from common.parts import side_parts
    from common.runtime.loop import FakeClock
    from common.runtime.side_loop import SideLoop
    from common.wire.packet import Codec
    from common.wire.sender import StateSender

    sets = ["operator.profile=none"] + (["realtime.key=hex:" + bytes(range(32)).hex()] if keyed else [])
    sc = load_scenario("paper", sets)
    clock = FakeClock(10 ** 9)
    node = SideLoop(sc, side_parts("slave"), clock=clock)
    assert (node.key is not None) == keyed
    forger = StateSender(Side.MASTER, Codec(node.key), 0x5EED)
    rng = np.random.default_rng(seed)
    x0 = np.array(node.x0)
    peak = np.zeros(3)
    for k in range(steps):
        now = clock.now_ns()
        node.inbox.append((now, forger.encode(k, now, stream(rng, k, x0), False)))
        if reset_at is not None and k == reset_at:  # a run-level reset: new links, first samples again
            node.commands.append(("control", b'{"command": "reset"}'))
        rec = node.step()
        peak = np.maximum(peak, np.abs(np.asarray(rec.chi_dot)))
    return node.divergences, peak, sc


def _edge_values(rng, k, x0):
    """Each value at the edge of the valid range (max_abs_state), with random signs."""
    return tuple(float(v) for v in rng.choice([-1.0, 1.0], 6) * 1e6)


@pytest.mark.parametrize("keyed", [True, False], ids=["keyed", "keyless"])
@pytest.mark.parametrize("seed", [0, 1])
def test_edge_values_with_random_signs_do_not_destabilise_the_slave(seed, keyed):
    """Issue 28: a key holder's tagged edge values with random signs kept the reference
    within 3 m/s, yet the slave reached 22 m/s with its torque saturated and diverged 10
    times; without a key, a reset plus edge values (a session's first sample taken as it
    was) diverged it 20 ms later. Now: no divergence, and the slave's own speed within the
    reference's sustained-speed limits, through a run-level reset too."""
    div, peak, sc = _forged_stream_run(seed, _edge_values, keyed, reset_at=1500)
    print(f"seed {seed} keyed {keyed}: divergences {div}, slave peak speed {np.round(peak, 3)}")
    assert div == 0
    lk = sc.link
    assert peak[0] <= lk.max_mean_speed_mps and peak[1] <= lk.max_mean_speed_mps
    assert peak[2] <= lk.max_mean_rate_radps


def _walk(rng, k, x0, state={}):
    """A stream inside the per-step limits, self-consistent: the velocity a random walk at
    max_accel (random signs), saturated below max_speed, the position its integral."""
    if k == 0:
        state["p"], state["v"] = x0[:3].copy(), np.zeros(3)
    state["v"] = np.clip(state["v"] + rng.choice([-1.0, 1.0], 3) * 300.0 * H_S, -2.97, 2.97)
    state["p"] = state["p"] + state["v"] * H_S
    return tuple(float(v) for v in state["p"]) + tuple(float(v) for v in state["v"])


def test_a_consistent_stream_at_the_per_step_limits_does_not_destabilise_the_slave():
    """A key holder's stream that the per-step limits let through as it is: it walked the
    reference to the workspace boundary and the slave diverged; now the anchor holds it to
    the sustained speed and the boundary takes the velocity through it off."""
    div, peak, sc = _forged_stream_run(0, _walk, True, steps=5000)
    print(f"consistent walk: divergences {div}, slave peak speed {np.round(peak, 3)}")
    assert div == 0
    assert peak[0] <= sc.link.max_speed_mps and peak[1] <= sc.link.max_speed_mps
    assert peak[2] <= sc.link.max_rate_radps
