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

from common.config import Scenario
from common.link import Link
from common.metrics import compute
from common.node import StateSender, derive_seeds as _seeds, hold_reference
from common.packet import Codec, Side, key_from_env_or_config
from common.side import SideCore
from common.sliding_mode import switching_band
from netem.core import Emulator
from netem.timeline import ScheduledEmulator

TRACE_VECTORS = ("chi", "chi_dot", "chi_hat", "chi_dot_hat", "theta_hat", "theta_true", "s", "u", "tau",
                 "force_ext", "x_d")


@dataclass
class SimResult:
    scenario: Scenario
    trace: dict
    metrics: dict
    link_stats: dict
    emulator_stats: dict


class Lockstep:
    def __init__(self, scenario: Scenario):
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
        # the real-time processes use the same helpers (common.node)
        self._senders = {Side.MASTER: StateSender(Side.MASTER, self.codec, nonce_m),
                         Side.SLAVE: StateSender(Side.SLAVE, self.codec, nonce_s)}
        self.initial = {side: core.own_state_estimate() for side, core in
                        ((Side.MASTER, self.master), (Side.SLAVE, self.slave))}
        self.j = 0

    def _reference(self, link: Link, own: Side, now_ns: int):
        return hold_reference(link, self.initial[own], now_ns)  # start pose until the first packet

    def _send(self, side: Side, em: Emulator, x_hat: np.ndarray, safe: bool, now_ns: int) -> None:
        em.send(self._senders[side].encode(self.j, now_ns, x_hat, safe), now_ns)

    def step(self):
        sc = self.scenario
        now = self.j * self.h_ns
        for data in self.m2s.poll(now):
            self.link_s.receive(data, now)
        for data in self.s2m.poll(now):
            self.link_m.receive(data, now)
        t_s = self.j * sc.h_s
        xd_m, xdn_m, safe_m = self._reference(self.link_m, Side.MASTER, now)
        xd_s, xdn_s, safe_s = self._reference(self.link_s, Side.SLAVE, now)
        f_h = sc.operator.force(t_s)
        rec_m = self.master.step(xd_m, xdn_m, f_h, safe_m)
        st_s = self.slave.arm.state()
        f_e = sc.environment.force(st_s.chi, st_s.chi_dot)
        rec_s = self.slave.step(xd_s, xdn_s, f_e, safe_s)
        self._send(Side.MASTER, self.m2s, rec_m.x_hat, safe_m, now)
        self._send(Side.SLAVE, self.s2m, rec_s.x_hat, safe_s, now)
        self.j += 1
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
        t0 = time.perf_counter()
        stopped = n
        for j in range(n):
            rec_m, rec_s, safe_m, safe_s = self.step()
            for side, rec, safe in (("m", rec_m, safe_m), ("s", rec_s, safe_s)):
                trace[f"chi_{side}"][j] = rec.chi
                trace[f"chi_dot_{side}"][j] = rec.chi_dot
                trace[f"chi_hat_{side}"][j] = rec.x_hat[:3]
                trace[f"chi_dot_hat_{side}"][j] = rec.x_hat[3:]
                trace[f"theta_hat_{side}"][j] = rec.theta_hat
                trace[f"theta_true_{side}"][j] = rec.theta_true
                trace[f"s_{side}"][j] = rec.s
                trace[f"u_{side}"][j] = rec.u
                trace[f"tau_{side}"][j] = rec.tau
                trace[f"force_ext_{side}"][j] = rec.force_ext
                trace[f"x_d_{side}"][j] = rec.x_d
                trace[f"safe_{side}"][j] = safe
            if not (np.all(np.isfinite(rec_m.u)) and np.all(np.isfinite(rec_s.u))
                    and np.abs(rec_m.u).max() <= bound and np.abs(rec_s.u).max() <= bound
                    and np.all(np.isfinite(rec_m.chi)) and np.all(np.isfinite(rec_s.chi))):
                stopped = j + 1
                break
            if progress is not None and j % 1000 == 0:
                progress(j, n)
        wall = time.perf_counter() - t0
        if stopped < n:
            trace = {k: v[:stopped] for k, v in trace.items()}
        release = sc.operator.release_s if sc.operator.profile != "none" else 0.0
        metrics = compute(trace, sc.h_s, sc.network.m2s.delay_ms / 1e3, release, bound)
        metrics["wall_time_s"] = wall
        metrics["realtime_factor"] = metrics["sim_time_s"] / wall if wall > 0 else float("nan")
        if sc.controller.kind == "dsmc":
            trace["band_m"] = np.asarray(switching_band(sc.controller.master, 0.0))
            trace["band_s"] = np.asarray(switching_band(sc.controller.slave, 0.0))
        links = {"master": self.link_m.stats(), "slave": self.link_s.stats()}
        ems = {"m2s": self.m2s.stats(), "s2m": self.s2m.stats()}
        return SimResult(sc, trace, metrics, links, ems)


def simulate(scenario: Scenario, progress=None) -> SimResult:
    return Lockstep(scenario).run(progress)
