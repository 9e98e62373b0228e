"""A rogue publisher on the state keys, end to end with real processes.

(a) shared HMAC key: the rogue's untagged and wrongly tagged packets reach the master,
    are dropped and counted (missing_tag / bad_tag), and never become its reference;
(b) router with user/password and the sample ACL (common/runtime/acl_example.json5): a client
    with a wrong password cannot join, and an authenticated client without publish
    rights cannot get a single sample onto the state keys;
(c) the same ACL gives master and slave subjects of their own: each may publish only its
    own state and telemetry, not the other side's.
"""
from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest
import zenoh

from common.errors import UserError
from common.runtime.transport import Keys, ZenohConfig, free_tcp_port, open_session
from common.wire.packet import Codec, Side, StatePacket
from tests.proc_util import ROOT, Procs, endpoints
from tests.test_faults import Watch

pytestmark = pytest.mark.integration

KEY = "hmac-key-for-the-acl-test-0123456789"
ROGUE_X = (9.0, -9.0, 3.0, 0.0, 0.0, 0.0)   # far from anything the slave publishes


def _rogue_packets(n: int, start_ns: int):
    """Untagged, tagged with a wrong key and garbage-tagged slave packets, stamped now."""
    plain, wrong = Codec(None), Codec(b"W" * 32)
    out = []
    for i in range(n):
        pkt = StatePacket(Side.SLAVE, 10**6 + i, 10**6 + i, start_ns, ROGUE_X, 0, 77)
        out.append((plain, wrong)[i % 2].encode(pkt))
    return out


def test_hmac_rogue_publisher_dropped_counted_arm_not_moved(tmp_path):
    ports = {n: free_tcp_port() for n in ("master", "slave", "rogue")}
    procs = Procs(tmp_path)
    common = ["--duration-s", "25", "--set", "realtime.use_netem=false"]
    keyed = {"BILATERAL_KEY": KEY}  # never on a command line (refused there)
    watch = None
    rogue = None
    try:
        procs.start("slave", ["-m", "slave", *endpoints(ports, "slave"), *common], env=keyed)
        procs.start("master", ["-m", "master", *endpoints(ports, "master"), *common], env=keyed)
        watch = Watch(ZenohConfig(listen=(f"tcp/127.0.0.1:{ports['rogue']}",),
                                  connect=(f"tcp/127.0.0.1:{ports['master']}", f"tcp/127.0.0.1:{ports['slave']}")))
        assert watch.wait_for("master", lambda m: m["link"].get("accepted", 0) > 500 and not m["safe"], 20), \
            procs.log("master")
        # BLOCK: under a loaded host the default DROP sheds the rogue's puts before they leave
        # (a CI run got 4,190 of 5,280 to the master); the test is about what reaches it
        rogue = watch.session.declare_publisher(Keys().slave_state,
                                                congestion_control=zenoh.CongestionControl.BLOCK)
        t_end = time.monotonic() + 3.0
        sent = 0
        t0 = time.monotonic()
        while time.monotonic() < t_end:
            for data in _rogue_packets(10, time.monotonic_ns()):
                rogue.put(data)
                sent += 1
            time.sleep(0.005)
        # not all of them reach the master on a loaded host, even with BLOCK (70-79 % did in two
        # clean-clone CI runs); what reaches it is dropped and counted
        hit = watch.wait_for("master", lambda m: m["link"]["dropped"]["missing_tag"]
                             + m["link"]["dropped"]["bad_tag"] >= 0.5 * sent, 5)
        assert hit is not None, (sent, watch.since("master", t0)[-1][1]["link"])
        link = hit[1]["link"]
        assert link["dropped"]["missing_tag"] > 0 and link["dropped"]["bad_tag"] > 0, link
        msgs = watch.since("master", t0)
        first = msgs[0][1]
        chi0, t_first = first["chi"], first["t_s"]
        for _, m in msgs:
            assert not m["safe"], "the rogue must not starve the link"
            assert abs(m["x_d"][1] - ROGUE_X[1]) > 5, m["x_d"]            # never the rogue's reference
            # no further than the operator script moves the master (it peaks at 0.2 m/s; since the
            # plant keeps wall time a 5 s window moved it 0.32 m once), never towards the rogue.
            # Over the master's simulated time, not the watcher's arrival times: a clean-clone CI
            # run delivered two messages 38 ms apart whose arm had moved 59 mm between them
            moved = max(abs(a - b) for a, b in zip(m["chi"][:2], chi0[:2]))
            assert moved < 0.05 + 0.2 * (m["t_s"] - t_first), (m["chi"], chi0, m["t_s"] - t_first,
                                                                procs.log("master")[-2000:])
    finally:
        if watch is not None:
            watch.close()
        procs.stop_all()


def _teardown(sessions, procs: Procs) -> None:
    for s in sessions:
        try:
            s.close()
        except Exception:
            pass
    procs.stop_all()
    assert "Traceback" not in procs.log("router"), procs.log("router")


def _write_users(tmp: Path) -> Path:
    p = tmp / "users.txt"
    p.write_text("master:pw-master\nslave:pw-slave\nviewer:pw-viewer\n")
    return p


def _router_client(ep: str, user: str, sessions: list):
    """A client session of ``user`` (password ``pw-<user>``) to the router at ``ep``, retried
    until the router listens (15 s); kept in ``sessions`` for the test to close."""
    deadline = time.monotonic() + 15
    while True:
        try:
            s = open_session(ZenohConfig(mode="client", connect=(ep,), user=user, password=f"pw-{user}"))
            sessions.append(s)
            return s
        except UserError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def test_router_acl_unauthorised_client_cannot_publish_state(tmp_path):
    port = free_tcp_port()
    procs = Procs(tmp_path)
    users = _write_users(tmp_path)
    ep = f"tcp/127.0.0.1:{port}"
    common = ["--duration-s", "30", "--mode", "client", "--connect", ep, "--set", "realtime.use_netem=false"]
    sessions = []
    try:
        procs.start("router", ["-m", "common.cli", "router", "--listen", ep, "--users-file", str(users),
                               "--user", "master", "--password", "pw-master",
                               "--acl", str(ROOT / "common" / "runtime" / "acl_example.json5"), "--duration-s", "40"])
        time.sleep(1.5)
        procs.start("slave", ["-m", "slave", *common, "--user", "slave", "--password", "pw-slave"])
        procs.start("master", ["-m", "master", *common, "--user", "master", "--password", "pw-master"])
        # a viewer: authenticated, may subscribe, may not publish state
        viewer = Watch(ZenohConfig(mode="client", connect=(ep,), user="viewer", password="pw-viewer"))
        sessions.append(viewer)
        assert viewer.wait_for("master", lambda m: m["link"].get("accepted", 0) > 500 and not m["safe"], 25), \
            procs.log("master") + procs.log("router")
        # the viewer also watches the raw state key for anything that is not a slave packet
        seen_rogue = []
        lock = threading.Lock()

        seen_legit = []

        def on_state(sample):
            with lock:
                (seen_rogue if sample.payload.to_bytes().startswith(b"ROGUE") else seen_legit).append(1)

        # a second session: a session delivers its own puts to its own subscribers locally
        monitor = open_session(ZenohConfig(mode="client", connect=(ep,), user="viewer", password="pw-viewer"))
        sessions.append(monitor)
        subs = [monitor.declare_subscriber(k, on_state) for k in (Keys().slave_state, Keys().master_state)]  # noqa
        time.sleep(0.5)
        pub_s = viewer.session.declare_publisher(Keys().slave_state)
        pub_m = viewer.session.declare_publisher(Keys().master_state)
        t0 = time.monotonic()
        for i in range(500):
            pub_s.put(b"ROGUE" + bytes(90))
            pub_m.put(b"ROGUE" + bytes(90))
            time.sleep(0.002)
        time.sleep(1.0)
        with lock:
            assert not seen_rogue, f"{len(seen_rogue)} rogue samples got through the router"
            assert len(seen_legit) > 1000, len(seen_legit)  # the monitor does see the arms' packets
        last = viewer.since("master", t0)[-1][1]
        assert last["link"]["dropped"].get("bad_magic", 0) == 0 and not last["safe"], last["link"]
        last_s = viewer.since("slave", t0)[-1][1]
        assert last_s["link"]["dropped"].get("bad_magic", 0) == 0, last_s["link"]
        # a stranger with a wrong password is refused outright (client: an exception)
        with pytest.raises(UserError, match="refused the Zenoh session"):
            s = open_session(ZenohConfig(mode="client", connect=(ep,), user="viewer", password="nope"))
            sessions.append(s)
        with pytest.raises(UserError, match="refused the Zenoh session"):
            s = open_session(ZenohConfig(mode="client", connect=(ep,), user="mallory", password="x"))
            sessions.append(s)
    finally:
        _teardown(sessions, procs)


def test_router_acl_each_arm_publishes_only_its_own_keys(tmp_path):
    """Logged in as `master`, a client's samples on the slave's state and telemetry keys are
    refused at the router, and the other way round; each side's own keys still get through."""
    from common.errors import UserError

    port = free_tcp_port()
    procs = Procs(tmp_path)
    users = _write_users(tmp_path)
    ep = f"tcp/127.0.0.1:{port}"
    keys = Keys()
    own = {"master": (keys.master_state, keys.master_telemetry), "slave": (keys.slave_state, keys.slave_telemetry)}
    sessions = []

    def client(user):
        return _router_client(ep, user, sessions)

    try:
        procs.start("router", ["-m", "common.cli", "router", "--listen", ep, "--users-file", str(users),
                               "--user", "master", "--password", "pw-master",
                               "--acl", str(ROOT / "common" / "runtime" / "acl_example.json5"), "--duration-s", "40"])
        seen: dict[str, list[bytes]] = {k: [] for ks in own.values() for k in ks}
        lock = threading.Lock()

        def on_sample(sample):
            with lock:
                seen[str(sample.key_expr)].append(sample.payload.to_bytes())

        monitor = client("viewer")
        subs = [monitor.declare_subscriber(k, on_sample) for k in seen]  # noqa: F841 (kept alive)
        pubs = {user: {k: client(user).declare_publisher(k) for ks in own.values() for k in ks}
                for user in own}
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:  # until the subscriptions have reached the router
            for user, ks in own.items():
                for k in ks:
                    pubs[user][k].put(f"{user}-own".encode())
            with lock:
                if all(seen.values()):
                    break
            time.sleep(0.05)
        with lock:
            assert all(seen.values()), {k: len(v) for k, v in seen.items()}
        for _ in range(50):
            for user, other in (("master", "slave"), ("slave", "master")):
                for k in own[other]:
                    pubs[user][k].put(f"{user}-forged".encode())
                for k in own[user]:
                    pubs[user][k].put(f"{user}-own".encode())
            time.sleep(0.01)
        time.sleep(1.0)
        with lock:
            got = {k: sorted(set(v)) for k, v in seen.items()}
            counts = {k: len(v) for k, v in seen.items()}
        assert got == {keys.master_state: [b"master-own"], keys.master_telemetry: [b"master-own"],
                       keys.slave_state: [b"slave-own"], keys.slave_telemetry: [b"slave-own"]}, got
        assert min(counts.values()) >= 50, counts  # the own samples after the forged ones arrived
    finally:
        _teardown(sessions, procs)


def test_router_acl_each_process_declares_only_its_own_liveliness_token(tmp_path):
    """A `viewer` (or the slave) declaring the master's liveliness token is refused at the
    router: the monitor never sees `alive/master` until the `master` user declares it (the
    reference, same run: the path works)."""
    port = free_tcp_port()
    procs = Procs(tmp_path)
    users = _write_users(tmp_path)
    ep = f"tcp/127.0.0.1:{port}"
    keys = Keys()
    sessions = []

    def client(user):
        return _router_client(ep, user, sessions)

    try:
        procs.start("router", ["-m", "common.cli", "router", "--listen", ep, "--users-file", str(users),
                               "--user", "master", "--password", "pw-master",
                               "--acl", str(ROOT / "common" / "runtime" / "acl_example.json5"), "--duration-s", "40"])
        seen, lock = [], threading.Lock()

        def on_alive(sample):
            with lock:
                seen.append((str(sample.key_expr), str(sample.kind)))

        monitor = client("viewer")
        sub = monitor.liveliness().declare_subscriber(keys.alive_all, on_alive, history=True)  # noqa: F841
        fake = [client("viewer").liveliness().declare_token(keys.alive("master")),
                client("slave").liveliness().declare_token(keys.alive("master"))]
        own_slave = client("slave").liveliness().declare_token(keys.alive("slave"))
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:   # the slave's own token: the monitor is subscribed
            with lock:
                if any(k == keys.alive("slave") for k, _ in seen):
                    break
            time.sleep(0.05)
        time.sleep(1.0)
        with lock:
            before = list(seen)
        assert (keys.alive("slave"), "SampleKind.PUT") in before, before
        assert not any(k == keys.alive("master") for k, _ in before), before
        real = client("master").liveliness().declare_token(keys.alive("master"))
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            with lock:
                if any(k == keys.alive("master") for k, _ in seen):
                    break
            time.sleep(0.05)
        with lock:
            assert any(k == keys.alive("master") for k, _ in seen), seen
        del fake, own_slave, real
    finally:
        _teardown(sessions, procs)
