"""Fake peers for the dashboard: telemetry of a master and a slave, and a relay.

For tests and for looking at the dashboard without the real processes. Not a
simulation of the method: the fake master's tip moves along a script, holds (pause)
or follows a first-order spring toward the operator's drag target; the fake slave
follows the master's tip delayed by the fake relay's m2s delay. The fake relay keeps
an impairment per direction, merges ``netem/config`` onto it and publishes
``netem/stats`` in the relay's format. Messages use ``common.runtime.telemetry``.
"""
from __future__ import annotations

import collections
import json
import math
import threading
import time

import numpy as np

from common.dashboard.model import DEFAULT_LINK_LENGTHS_M, IMPAIRMENT_FIELDS
from common.runtime import telemetry
from common.runtime.transport import Keys


def inverse_kinematics(chi, link_lengths_m=DEFAULT_LINK_LENGTHS_M, elbow: float = 1.0) -> np.ndarray:
    """Joint angles of the planar 3R arm for tip pose (x, y, phi) (reach clamped)."""
    l1, l2, l3 = link_lengths_m
    x, y, phi = (float(v) for v in chi)
    wx, wy = x - l3 * math.cos(phi), y - l3 * math.sin(phi)
    r2 = wx * wx + wy * wy
    c2 = max(-1.0, min(1.0, (r2 - l1 * l1 - l2 * l2) / (2 * l1 * l2)))
    q2 = elbow * math.acos(c2)
    q1 = math.atan2(wy, wx) - math.atan2(l2 * math.sin(q2), l1 + l2 * math.cos(q2))
    return np.array([q1, q2, phi - q1 - q2])


def netem_text(imp: dict) -> str:
    parts = [f"delay {imp['delay_ms']:g}ms"]
    if imp["jitter_ms"]:
        parts[-1] += f" {imp['jitter_ms']:g}ms"
    for name, key in (("loss", "loss_pct"), ("reorder", "reorder_pct"), ("duplicate", "duplicate_pct"),
                      ("corrupt", "corrupt_pct")):
        if imp[key]:
            parts.append(f"{name} {imp[key]:g}%")
    return " ".join(parts)


class FakePeers:
    """Publishes fake master/slave telemetry (50 Hz) and relay stats (10 Hz) on ``session``."""

    HOME = (2.5, -1.5, -0.6)

    def __init__(self, session, keys: Keys, *, telemetry_hz: float = 50.0, stats_hz: float = 10.0,
                 master: bool = True, slave: bool = True, relay: bool = True):
        self.session = session
        self.keys = keys
        self.period_s = 1.0 / telemetry_hz
        self.stats_every = max(1, round(telemetry_hz / stats_hz))
        self.enable = {"master": master, "slave": slave, "relay": relay}
        self.lock = threading.Lock()
        self.impairment = {d: {k: 0.0 for k in IMPAIRMENT_FIELDS} for d in ("m2s", "s2m")}
        # the relay's drop counters (netem.core's names), grown by the loss and corrupt percentages
        self.drops = {d: {"dropped_loss": 0.0, "dropped_limit": 0.0, "dropped_outage": 0.0, "dropped_corrupt": 0.0}
                      for d in ("m2s", "s2m")}
        self.mode = "script"
        self.mode_log: list[tuple[float, str]] = []  # (monotonic s, mode) of each operator message
        self.target = list(self.HOME)
        self.stiffness = 200.0
        self.chi_m = np.array(self.HOME)
        self.config_msgs = 0
        self.operator_msgs = 0
        self.control_msgs = 0
        self.config_errors = 0
        self.config_applied = 0
        self.last_config_error: str | None = None
        self.release_s = 20.0          # the operator script's length (master.operator)
        self.script_t0 = time.monotonic()
        self.frozen = {"master": False, "slave": False}  # True: that side publishes nothing
        self.safe = {"master": False, "slave": False}
        self.published = 0
        self._hist: collections.deque = collections.deque(maxlen=4000)
        self._stop = threading.Event()
        self._subs = []
        if relay:
            self._subs.append(session.declare_subscriber(keys.netem_config, self._on_config))
        if master:
            self._subs.append(session.declare_subscriber(keys.master_operator, self._on_operator))
        control = getattr(keys, "control", f"bilateral/{keys.session}/control")
        self._subs.append(session.declare_subscriber(control, self._on_control))
        self._thread = threading.Thread(target=self._run, name="fake-peers", daemon=True)

    # -- inputs (zenoh callback threads)

    def _on_config(self, sample) -> None:
        try:
            msg = json.loads(sample.payload.to_bytes())
            with self.lock:
                for d, v in msg.items():
                    if d not in self.impairment:
                        raise ValueError(d)
                    if isinstance(v, dict):
                        for k, x in v.items():
                            if k not in IMPAIRMENT_FIELDS:
                                raise ValueError(k)
                            self.impairment[d][k] = float(x)
                    elif isinstance(v, str):  # "delay 100ms ..." (delay only, enough for tests)
                        tok = v.split()
                        if not tok or tok[0] != "delay":
                            raise ValueError(f"{d}: unknown netem keyword {tok[0] if tok else ''!r}")
                        self.impairment[d]["delay_ms"] = float(tok[1].rstrip("ms"))
                self.config_msgs += 1
                self.config_applied += 1
        except (ValueError, TypeError, AttributeError, IndexError) as exc:
            with self.lock:
                self.config_errors += 1
                self.last_config_error = str(exc)

    def _on_operator(self, sample) -> None:
        try:
            msg = json.loads(sample.payload.to_bytes())
            with self.lock:
                self.mode = msg["mode"]
                self.mode_log.append((time.monotonic(), self.mode))
                if "target" in msg:
                    self.target = [float(v) for v in msg["target"]]
                if "stiffness_npm" in msg:
                    self.stiffness = float(msg["stiffness_npm"])
                self.operator_msgs += 1
        except (ValueError, TypeError, KeyError):
            pass

    def _on_control(self, sample) -> None:
        with self.lock:  # a reset: the master back to the start and to its script
            self.control_msgs += 1
            self.chi_m = np.array(self.HOME)
            self.mode = "script"
            self.script_t0 = time.monotonic()

    # -- loop

    def start(self) -> "FakePeers":
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        for s in self._subs:
            s.undeclare()

    def _msg(self, side: str, j: int, t: float, chi, x_d) -> dict:
        chi = np.asarray(chi, dtype=float)
        q = inverse_kinematics(chi)
        theta_true = np.array([0.3 * math.sin(1.3 * t), -0.5 + 0.1 * math.cos(0.7 * t), 0.05])
        from common.control.side import StepRecord

        # StepRecord fields: chi, chi_dot, y, x_hat, x_d, theta_hat, theta_true, s, u, tau, force_ext
        rec = StepRecord.from_fields(
            chi, np.zeros(3), chi, np.concatenate([chi + 0.002 * math.sin(5 * t), np.zeros(3)]),
            np.asarray(x_d, dtype=float), theta_true + 0.05 * math.sin(3 * t), theta_true,
            0.01 * np.array([math.sin(2 * t), math.cos(2 * t), 0.5 * math.sin(t)]),
            20.0 * np.array([math.sin(t), math.cos(t), 0.1]), np.zeros(3), np.zeros(3))
        delay = self.impairment["m2s" if side == "slave" else "s2m"]["delay_ms"]
        link = {"received": j, "accepted": j, "dropped": {"bad_crc": j // 500}, "lost": j // 100,
                "reordered": 0, "duplicates": 0, "safe_state_entries": 0, "delay_p50_ms": delay + 0.2,
                "delay_p99_ms": delay + 0.6}
        loop = {"period_error_p50_us": 3.0, "period_error_p99_us": 40.0, "missed_deadlines": 0,
                "steps": j * 20}
        link["playout_delay_ms"] = delay + 2.6
        msg = telemetry.build(side, j * 20, t, time.monotonic_ns(), rec, q, DEFAULT_LINK_LENGTHS_M,
                              [0.02, 0.02, 0.01], self.safe[side], "dsmc", "aeso", link, loop)
        if side == "master":  # as master.operator's telemetry
            msg["operator"] = {"mode": self.mode, "target": list(self.target) if self.mode == "drag" else None,
                               "script_time_s": min(time.monotonic() - self.script_t0, self.release_s + 60.0),
                               "release_s": self.release_s}
        return msg

    def _stats(self) -> dict:
        out = {}
        for d in ("m2s", "s2m"):
            imp = dict(self.impairment[d])
            drops = self.drops[d]
            out[d] = {"sent": self.published, "delivered": self.published - sum(drops.values()),
                      **{k: int(v) for k, v in drops.items()},
                      "duplicated": 0, "corrupted": int(drops["dropped_corrupt"]), "reordered": 0,
                      "loss_rate": drops["dropped_loss"] / self.published if self.published else 0.0,
                      "delay_ms_p50": imp["delay_ms"], "delay_ms_p99": imp["delay_ms"] + imp["jitter_ms"],
                      "netem": netem_text(imp), "impairment": imp}
        out["release_error_us"] = {"p50": 20.0, "p99": 80.0, "max": 300.0}
        out["config_errors"] = self.config_errors
        out["config_applied"] = self.config_applied
        out["last_config_error"] = self.last_config_error
        return out

    def _run(self) -> None:
        t0 = time.monotonic()
        j = 0
        next_t = t0
        while not self._stop.is_set():
            t = time.monotonic() - t0
            with self.lock:
                mode, target, k = self.mode, list(self.target), self.stiffness
                if mode == "script":
                    goal = np.array(self.HOME) + np.array([0.6 * math.sin(0.8 * t), 0.4 * math.sin(1.1 * t), 0.0])
                    self.chi_m = goal
                elif mode == "drag":
                    alpha = min(1.0, self.period_s * max(k, 1.0) / 40.0)  # a stiffer spring pulls faster
                    self.chi_m = self.chi_m + alpha * (np.asarray(target) - self.chi_m)
                chi_m = self.chi_m.copy()
                delay_s = self.impairment["m2s"]["delay_ms"] / 1e3
                for d, imp in self.impairment.items():
                    self.drops[d]["dropped_loss"] += imp["loss_pct"] / 100.0
                    self.drops[d]["dropped_corrupt"] += imp["corrupt_pct"] / 100.0
                stats = self._stats() if j % self.stats_every == 0 else None
            self._hist.append((t, chi_m))
            chi_s = chi_m
            for th, c in reversed(self._hist):
                if th <= t - delay_s:
                    chi_s = c
                    break
            else:
                chi_s = self._hist[0][1]
            try:
                if self.enable["master"] and not self.frozen["master"]:
                    self.session.put(self.keys.master_telemetry, telemetry.encode(
                        self._msg("master", j, t, chi_m, np.concatenate([chi_s, np.zeros(3)]))))
                if self.enable["slave"] and not self.frozen["slave"]:
                    self.session.put(self.keys.slave_telemetry, telemetry.encode(
                        self._msg("slave", j, t, chi_s, np.concatenate([chi_s + 0.01, np.zeros(3)]))))
                if stats is not None and self.enable["relay"]:
                    self.session.put(self.keys.netem_stats, json.dumps(stats).encode())
                self.published += 1
            except Exception:
                if self._stop.is_set():
                    break
                raise
            j += 1
            next_t = max(next_t + self.period_s, time.monotonic() - self.period_s)  # no catch-up bursts
            self._stop.wait(max(0.0, next_t - time.monotonic()))


def main() -> None:  # python -m common.dashboard.fake: fake peers on the default session
    import argparse

    from common.runtime.transport import (
        add_zenoh_arguments,
        open_session,
        zenoh_config_from_args,
    )

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_zenoh_arguments(p)
    args = p.parse_args()
    cfg = zenoh_config_from_args(args)
    with open_session(cfg) as session:
        peers = FakePeers(session, Keys.for_config(cfg)).start()
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            peers.close()


if __name__ == "__main__":
    main()
