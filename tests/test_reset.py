"""Integration: a run-level reset mid-motion through a 300 ms relay (issue 20 item 12).

Real master, slave and relay processes on loopback (``tests.proc_util``), a viewer (``Watch``)
that sends ``{"command": "reset"}`` on the control key while the master is far from its start.
The packets each side sent in the last 300 ms before the reset are still in the relay; before
the session nonce rule the reset links took them as the new stream and the slave's reference
jumped to the master's pre-reset position (15 cm). Now each side takes a new nonce at the reset
and its link drops the remembered one's packets as ``pre_reset`` (``common.wire.link``)."""
from __future__ import annotations

import json
import math
import time

import pytest

from common.runtime.commands import CommandSigner, put_command
from common.runtime.transport import Keys, ZenohConfig, free_tcp_port
from tests.proc_util import Procs, endpoints
from tests.test_faults import Watch

pytestmark = pytest.mark.integration

DELAY = ["--set", 'network.m2s="delay 300ms"', "--set", 'network.s2m="delay 300ms"']
KEY = "hmac-key-for-the-reset-test-0123456789"
MOVED_M = 0.08      # reset once the master is this far from its start (mid-motion)
WINDOW_STEPS = 600  # a side's first 0.6 s after its reset: what was in flight (0.3 s), then the new stream
# off the peer's post-reset start: its first observer estimates and its motion in the window,
# more when the two resets are further apart on a loaded host (7.4 mm seen, 15.4 once)
START_TOL_M = 0.025
PATH_STEPS = 1500   # the first 1.5 s after a side's reset ...
PATH_TOL_M = 0.004  # ... x_d is on the peer's post-reset path (0.8-2.6 mm seen; a pre-reset sample: 50-80 mm)


def _dist(a, b) -> float:
    return math.hypot(a[0] - b[0], a[1] - b[1])


def _dist_to_path(a, path) -> float:
    """From a to the polyline through the points of path (x, y): the peer's path between two
    telemetry samples (50 Hz) is a segment, not two points 4 mm apart at 0.2 m/s."""
    if len(path) == 1:
        return _dist(a, path[0])
    best = math.inf
    for p, q in zip(path, path[1:]):
        dx, dy = q[0] - p[0], q[1] - p[1]
        n2 = dx * dx + dy * dy
        u = 0.0 if n2 == 0 else min(1.0, max(0.0, ((a[0] - p[0]) * dx + (a[1] - p[1]) * dy) / n2))
        best = min(best, math.hypot(a[0] - p[0] - u * dx, a[1] - p[1] - u * dy))
    return best


@pytest.mark.parametrize("keyed", [False, True], ids=["keyless", "keyed"])
def test_reset_mid_motion_through_300ms_delay_no_jump_to_pre_reset_position(tmp_path, keyed):
    ports = {n: free_tcp_port() for n in ("master", "slave", "netem", "watch")}
    procs = Procs(tmp_path)
    common = ["--duration-s", "40", *DELAY] + ([] if keyed else ["--insecure"])
    env = {"BILATERAL_KEY": KEY} if keyed else None  # a key never on a command line (refused there)
    watch = None
    try:
        for name in ("netem", "slave", "master"):
            procs.start(name, ["-m", name, *endpoints(ports, name), *common], env=env)
        watch = Watch(ZenohConfig(listen=(f"tcp/127.0.0.1:{ports['watch']}",),
                                  connect=tuple(f"tcp/127.0.0.1:{ports[n]}" for n in ("master", "slave", "netem"))))
        first = watch.wait_for("master", lambda m: True, 30)
        assert first is not None, procs.log("master")
        start_m = first[1]["chi"]
        assert watch.wait_for("slave", lambda m: not m["safe"] and m["link"].get("accepted", 0) > 500, 25), \
            procs.log("slave")
        hit = watch.wait_for("master", lambda m: _dist(m["chi"], start_m) > MOVED_M, 20)
        assert hit is not None, "the master never moved away from its start"
        t_reset = time.monotonic()
        # tagged with the run's key, as the dashboard does (keyless: untagged)
        put_command(watch.session, Keys().control, json.dumps({"command": "reset"}).encode(),
                    CommandSigner(KEY.encode() if keyed else None))
        # both sides reset and run the new session for a while
        for s in ("master", "slave"):
            assert watch.wait_for(s, lambda m: m["resets"] >= 1 and m["j"] > PATH_STEPS + 100, 15, t0=t_reset), \
                procs.log(s)
        report = {}
        for side, peer in (("slave", "master"), ("master", "slave")):
            before = [m for _, m in watch.since(peer, t_reset - 1.0) if m["resets"] == 0]
            after = [m for _, m in watch.since(side, t_reset) if m["resets"] >= 1]
            peer_after = [m for _, m in watch.since(peer, t_reset) if m["resets"] >= 1]
            assert before and after and peer_after
            peer_start = min(peer_after, key=lambda m: m["j"])["chi_hat"]  # the peer's post-reset start
            window = [m for m in after if m["j"] <= WINDOW_STEPS]
            off = max(_dist(m["x_d"], peer_start) for m in window)
            # and later: x_d is a sample the peer sent after its reset (telemetry at 50 Hz samples
            # that path), or this side's own start pose held before the first one
            hold = min(after, key=lambda m: m["j"])["x_d"]
            peer_path = sorted(peer_after, key=lambda p: p["j"])
            # the peer's path up to this side's step (the script comes back near its pre-reset
            # positions later), and the next sample, so that the last segment is whole
            path_off = max(min(_dist_to_path(m["x_d"], [p["chi_hat"] for p in peer_path if p["j"] <= m["j"] + 20]),
                               _dist(m["x_d"], hold))
                           for m in after if m["j"] <= PATH_STEPS)
            pre_reset_gap = _dist(before[-1]["chi"], peer_start)  # where the peer was at the reset
            dropped = after[-1]["link"]["dropped"]
            report[side] = {"x_d_off_peer_start_max_mm": round(off * 1e3, 2), "messages": len(window),
                            "x_d_off_peer_post_reset_path_max_mm": round(path_off * 1e3, 2),
                            "peer_pre_reset_gap_mm": round(pre_reset_gap * 1e3, 1),
                            "pre_reset_dropped": dropped.get("pre_reset"), "resets": after[-1]["resets"],
                            "divergences": after[-1]["divergences"]}
        print("RESET", "keyed" if keyed else "keyless", json.dumps(report))
        dump = {w: [m for _, m in watch.since(w, t_reset - 1.0)] for w in ("master", "slave")}
        (tmp_path / "telemetry.json").write_text(json.dumps(dump))
        for side, r in report.items():
            assert r["peer_pre_reset_gap_mm"] > 2 * START_TOL_M * 1e3, (side, r)  # the test can tell a jump
            assert r["messages"] >= 10, (side, r)
            assert r["x_d_off_peer_start_max_mm"] < START_TOL_M * 1e3, (side, r)
            assert r["x_d_off_peer_post_reset_path_max_mm"] < PATH_TOL_M * 1e3, (side, r)
            assert r["resets"] == 1 and r["divergences"] == 0, (side, r)
            assert r["pre_reset_dropped"] >= 100, (side, r)  # ~300 in flight at 1 kHz
    finally:
        if watch is not None:
            watch.close()
        procs.stop_all()
