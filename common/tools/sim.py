"""Lockstep simulation: both sides and both emulator directions on one virtual clock.

Per step j (t = j h): deliver what each emulator direction releases by t into
the receiving side's link; each side takes its reference from its link and
steps (measure -> observe -> control -> actuate); each side encodes its state
packet X^(j) and sends it into its emulator direction. The same objects
(SideCore, Link, Codec, Emulator) run in the real-time processes.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from common.control.architecture import ForceChannel
from common.control.side import R_U_ABS_MAX, RECORD_SIZE, ROW_LAYOUT, SideCore, compile_kernels
from common.kinds import CONTROLLERS
from common.metrics import compute, surface_metrics
from common.parts import ForceSource, side_parts
from common.scenario import Scenario
from common.seeds import derive_seeds as _seeds
from common.wire.link import Link, hold_reference
from common.wire.packet import Codec, Side, key_from_env_or_config
from common.wire.sender import StateSender
from netem.core import Emulator
from netem.timeline import ScheduledEmulator

TRACE_VECTORS = ("chi", "chi_dot", "chi_hat", "chi_dot_hat", "theta_hat", "theta_true", "s", "u", "tau",
                 "force_ext", "x_d")
# the force channel's per-step trace (beyond the records): name, width
EXTRA_LAYOUT = (("f_h_m", 3), ("f_render_m", 3), ("f_e_sent_s", 3), ("energy_right_j", 1),
                ("energy_left_j", 1))


@dataclass
class SimResult:
    scenario: Scenario
    trace: dict
    metrics: dict
    link_stats: dict
    emulator_stats: dict


class Lockstep:
    """Both sides, their links and both emulator directions, stepped on one virtual clock.

    ``master_force``/``slave_force``: the sides' force sources (F_h, F_e); by default the
    registered sides' own (``common.parts.side_parts``), as the real-time processes use."""

    def __init__(self, scenario: Scenario, master_force: ForceSource | None = None,
                 slave_force: ForceSource | None = None):
        self.scenario = sc = scenario
        self.h_ns = sc.h_ns
        noise_m, noise_s, nonce_m, nonce_s = _seeds(sc.sim.seed, 4)
        em_m2s, em_s2m = _seeds(sc.network.seed, 2)
        self.master = SideCore(sc, "master", np.random.default_rng(noise_m))
        self.slave = SideCore(sc, "slave", np.random.default_rng(noise_s))
        key = key_from_env_or_config(sc.realtime.key or None)
        self.codec = Codec(key)
        tl_m2s, tl_s2m = sc.network.timeline("m2s"), sc.network.timeline("s2m")
        self.m2s = ScheduledEmulator(tl_m2s, em_m2s) if tl_m2s else Emulator(sc.network.m2s, em_m2s)
        self.s2m = ScheduledEmulator(tl_s2m, em_s2m) if tl_s2m else Emulator(sc.network.s2m, em_s2m)
        self.link_m = Link(sc.link, sc.h_s, Side.SLAVE, key)   # the master receives the slave
        self.link_s = Link(sc.link, sc.h_s, Side.MASTER, key)
        # the real-time processes use the same helpers (common.runtime.side_loop)
        self._senders = {Side.MASTER: StateSender(Side.MASTER, self.codec, nonce_m),
                         Side.SLAVE: StateSender(Side.SLAVE, self.codec, nonce_s)}
        self.initial = {side: core.own_state_estimate() for side, core in
                        ((Side.MASTER, self.master), (Side.SLAVE, self.slave))}
        # as 6-float tuples for Link.hold (hold_reference without the Reference object)
        self._initial_m = tuple(self.initial[Side.MASTER].tolist())
        self._initial_s = tuple(self.initial[Side.SLAVE].tolist())
        self.master_force = master_force or side_parts("master").force_source(sc)
        self.slave_force = slave_force or side_parts("slave").force_source(sc)
        self._master_arm = self.master.arm
        self._slave_arm = self.slave.arm
        # the force channel (common.control.architecture): the slave's sensed F_e (its own
        # noise stream), the couplings of the architectures beyond the paper's
        self.channel_m = ForceChannel(sc, "master", self._initial_m)
        self.channel_s = ForceChannel(sc, "slave", self._initial_s,
                                      np.random.default_rng(_seeds(sc.sim.seed, 5)[4]))
        self._channels = {Side.MASTER: self.channel_m, Side.SLAVE: self.channel_s}
        self._tau_s = None  # the slave's last joint torque (its sensorless force estimate)
        self.last_extra: tuple = ()
        self.j = 0
        compile_kernels(sc)  # not in the first step's (or the run's measured) time

    def _reference(self, link: Link, own: Side, now_ns: int):
        return hold_reference(link, self.initial[own], now_ns)  # start pose until the first packet

    def _send(self, side: Side, em: Emulator, x_hat, safe: bool, now_ns: int) -> None:
        extra = self._channels[side].extra  # the force channel of this step: force, wave, energy, model
        em.send(self._senders[side].encode(self.j, now_ns, x_hat, safe, *extra), now_ns)

    def step(self):
        j = self.j
        now = j * self.h_ns
        link_s, link_m = self.link_s, self.link_m
        for data in self.m2s.poll(now):
            link_s.receive(data, now)
        for data in self.s2m.poll(now):
            link_m.receive(data, now)
        xd_m, xdn_m, safe_m = link_m.hold(self._initial_m, now)
        xd_s, xdn_s, safe_s = link_s.hold(self._initial_s, now)
        f_h = self.master_force.force(self._master_arm)
        f_e = self.slave_force.force(self._slave_arm)
        cm, cs = self.channel_m, self.channel_s
        xd_m, xdn_m, f_m = cm.step(self.master.own_state_estimate_tuple(), xd_m, xdn_m, link_m, f_h, safe_m)
        cs.observe(self.slave, self._tau_s)
        own_s = self.slave.own_state_estimate_tuple() if cs.coupled else None
        xd_s, xdn_s, _ = cs.step(own_s, xd_s, xdn_s, link_s, f_e, safe_s)
        self.last_extra = (f_h, cm.record[0], cs.sent_force, cs.record[1], cm.record[1])
        rec_m = self.master.step(xd_m, xdn_m, f_m, safe_m)
        rec_s = self.slave.step(xd_s, xdn_s, f_e, safe_s)
        self._tau_s = rec_s.tau
        send = self._send  # an instance attribute may replace it (tests hook it)
        send(Side.MASTER, self.m2s, rec_m.x_hat_tuple, safe_m, now)
        send(Side.SLAVE, self.s2m, rec_s.x_hat_tuple, safe_s, now)
        self.j = j + 1
        return rec_m, rec_s, safe_m, safe_s

    def run(self, progress=None) -> SimResult:
        sc = self.scenario
        n = sc.steps
        trace = {"t_s": np.arange(n) * sc.h_s}
        for side in ("m", "s"):
            for k in TRACE_VECTORS:
                trace[f"{k}_{side}"] = np.full((n, 6 if k == "x_d" else 3), np.nan)
            trace[f"safe_{side}"] = np.zeros(n, dtype=bool)
        bound = sc.sim.divergence_force_n
        # each step's record data (ROW_LAYOUT first), turned into the trace arrays once at the end
        rows_m: list = []
        rows_s: list = []
        safes: list = []
        extras: list = []
        add_m, add_s, add_safe, add_extra = rows_m.append, rows_s.append, safes.append, extras.append
        step = self.step
        t0 = time.perf_counter()
        for j in range(n):
            rec_m, rec_s, safe_m, safe_s = step()
            add_extra(self.last_extra)
            add_m(rec_m.data)
            add_s(rec_s.data)
            add_safe((safe_m, safe_s))
            if not (rec_m.within(bound) and rec_s.within(bound)):
                break
            if progress is not None and j % 1000 == 0:
                progress(j, n)
        wall = time.perf_counter() - t0
        stopped = len(rows_m)
        safe_flags = np.array(safes, dtype=bool).reshape(-1, 2)
        for k, (side, rows) in enumerate((("m", rows_m), ("s", rows_s))):
            a = np.array(rows, dtype=float).reshape(-1, RECORD_SIZE)
            for name, c, w in ROW_LAYOUT:
                trace[f"{name}_{side}"][:stopped] = a[:, c:c + w]
            trace[f"u_demand_{side}"] = a[:, R_U_ABS_MAX]  # |u| asked for, before the actuator limits
            trace[f"safe_{side}"][:stopped] = safe_flags[:, k]
        for k, (name, w) in enumerate(EXTRA_LAYOUT):
            col = [e[k] for e in extras]
            trace[name] = np.array(col, dtype=float).reshape(stopped, w) if w > 1 else np.array(col, dtype=float)
        if stopped < n:
            trace = {k: v[:stopped] for k, v in trace.items()}
        release = sc.operator.release_s if sc.operator.profile != "none" else 0.0
        metrics = compute(trace, sc.h_s, sc.network.m2s.delay_ms / 1e3, release, bound)
        holding = getattr(self.master_force, "holding", None)  # the operator's still stretches
        if holding is not None:
            trace["operator_holding_m"] = np.array([holding(t) for t in trace["t_s"].tolist()], dtype=bool)
        metrics.update(surface_metrics(trace, sc.h_s, sc.environment, release))
        if metrics.get("limit_cycle") and metrics["status"] == "ok":
            metrics["status"] = "limit cycle"  # the master moves while the hand holds still
        metrics["wall_time_s"] = wall
        metrics["realtime_factor"] = metrics["sim_time_s"] / wall if wall > 0 else float("nan")
        kind = CONTROLLERS.get(sc.controller.kind)
        for side in ("master", "slave"):
            band = kind.switching_band(sc.controller, side)
            if band is not None:
                trace[f"band_{side[0]}"] = np.asarray(band)
        links = {"master": self.link_m.stats(), "slave": self.link_s.stats()}
        ems = {"m2s": self.m2s.stats(), "s2m": self.s2m.stats()}
        return SimResult(sc, trace, metrics, links, ems)


def simulate(scenario: Scenario, progress=None) -> SimResult:
    return Lockstep(scenario).run(progress)
