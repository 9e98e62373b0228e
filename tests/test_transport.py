"""Zenoh transport on loopback: real sessions on free ports, bounded time, always closed."""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from common.dataclass_io import from_dict
from common.errors import ConfigError, UserError
from common.runtime.router import load_acl, open_router
from common.runtime.transport import (
    PASSWORD_ENV,
    Keys,
    ZenohConfig,
    add_zenoh_arguments,
    declare_alive,
    ensure_peer,
    free_port_block,
    loopback_endpoint,
    open_session,
    wait_for_peer,
    zenoh_config_from_args,
)

pytestmark = pytest.mark.integration
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def opened():
    """open(cfg) -> session, closed at teardown whatever happens."""
    sessions = []

    def _open(cfg, **kw):
        s = open_router(cfg, **kw) if cfg.mode == "router" else open_session(cfg)
        sessions.append(s)
        return s

    yield _open
    for s in reversed(sessions):
        s.close()


class Inbox:
    """Collects payloads from a subscriber callback; wait_for(n) with a deadline."""

    def __init__(self):
        self.items: list[bytes] = []
        self._cv = threading.Condition()

    def __call__(self, sample):
        with self._cv:
            self.items.append(sample.payload.to_bytes())
            self._cv.notify_all()

    def wait_for(self, n: int, timeout_s: float = 5.0) -> bool:
        with self._cv:
            return self._cv.wait_for(lambda: len(self.items) >= n, timeout_s)


def put_until_received(pub_session, key, inbox, payload=b"x", timeout_s=5.0) -> bool:
    """Publish until the subscriber sees one (declarations take a moment to propagate)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        pub_session.put(key, payload)
        if inbox.wait_for(1, 0.05):
            return True
    return False


def peers(ep, **kw):
    return ZenohConfig(listen=(ep,), **kw), ZenohConfig(connect=(ep,), **kw)


# ---------------------------------------------------------------- config and flags


def test_keys_use_session_prefix():
    k = Keys("exp1")
    assert k.master_state == "bilateral/exp1/master/state"
    assert k.net_slave_state == "bilateral/exp1/net/slave/state"
    assert k.netem_config == "bilateral/exp1/netem/config"
    assert k.master_operator == "bilateral/exp1/master/operator"
    assert k.alive("slave") == "bilateral/exp1/alive/slave"
    assert Keys().slave_telemetry == "bilateral/default/slave/telemetry"
    with pytest.raises(ConfigError):
        Keys("a/b")
    with pytest.raises(ConfigError):
        k.alive("*")


def test_config_validation_names_the_field():
    with pytest.raises(ConfigError) as e:
        ZenohConfig(mode="server")
    assert e.value.field == "mode"
    with pytest.raises(ConfigError) as e:
        ZenohConfig(connect=("127.0.0.1:7447",))
    assert e.value.field == "connect"
    with pytest.raises(ConfigError) as e:
        ZenohConfig(user="alice")
    assert e.value.field == "password"
    with pytest.raises(ConfigError) as e:
        ZenohConfig(mode="client")
    assert e.value.field == "connect"
    with pytest.raises(ConfigError) as e:
        ZenohConfig(session="has space")
    assert e.value.field == "session"
    assert "s3cret" not in repr(ZenohConfig(user="u", password="s3cret"))


def test_config_from_toml_dict():
    cfg = from_dict(ZenohConfig, {"mode": "client", "connect": ["tcp/10.0.0.1:7447"], "session": "x"})
    assert cfg.connect == ("tcp/10.0.0.1:7447",) and cfg.mode == "client"
    with pytest.raises(ConfigError) as e:
        from_dict(ZenohConfig, {"listen": ["nope"]}, "zenoh.")
    assert e.value.field == "zenoh.listen"


def test_flags_override_only_what_is_given(monkeypatch):
    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser)
    base = ZenohConfig(listen=("tcp/127.0.0.1:7448",), session="fromfile")
    monkeypatch.delenv(PASSWORD_ENV, raising=False)
    args = parser.parse_args(["-e", "tcp/127.0.0.1:1", "--connect", "tcp/127.0.0.1:2"])
    cfg = zenoh_config_from_args(args, base)
    assert cfg.connect == ("tcp/127.0.0.1:1", "tcp/127.0.0.1:2")
    assert cfg.listen == base.listen and cfg.session == "fromfile" and cfg.mode == "peer"
    monkeypatch.setenv(PASSWORD_ENV, "fromenv")
    cfg = zenoh_config_from_args(parser.parse_args(["--user", "bob", "--mode", "client", "-e",
                                                    "tcp/127.0.0.1:1"]), base)
    assert (cfg.user, cfg.password, cfg.mode) == ("bob", "fromenv", "client")
    cfg = zenoh_config_from_args(parser.parse_args(["--user", "bob", "--password", "flag"]), base)
    assert cfg.password == "flag"
    with pytest.raises(ConfigError):  # --mode client without -e
        zenoh_config_from_args(parser.parse_args(["--mode", "client"]), ZenohConfig())


# ---------------------------------------------------------------- peers


def test_two_peers_exchange_a_message(opened):
    ep = loopback_endpoint()
    a_cfg, b_cfg = peers(ep)
    a, b = opened(a_cfg), opened(b_cfg)
    keys = Keys("t")
    inbox = Inbox()
    a.declare_subscriber(keys.master_state, inbox)
    assert put_until_received(b, keys.master_state, inbox, b"hello")
    assert inbox.items[0] == b"hello"


def test_wait_for_peer_true_when_up_false_when_not(opened):
    ep = loopback_endpoint()
    a_cfg, b_cfg = peers(ep)
    a, b = opened(a_cfg), opened(b_cfg)
    keys = Keys("t")
    token = declare_alive(a, keys, "slave")
    t0 = time.monotonic()
    assert wait_for_peer(b, keys, "slave", timeout_s=5.0)
    assert time.monotonic() - t0 < 3.0
    t0 = time.monotonic()
    assert not wait_for_peer(b, keys, "netem", timeout_s=0.5)
    assert 0.45 <= time.monotonic() - t0 < 2.0
    assert not wait_for_peer(b, Keys("other"), "slave", timeout_s=0.3)  # other session name
    token.undeclare()


def test_peer_started_before_its_listener_connects_later(opened):
    ep = loopback_endpoint()
    a_cfg, b_cfg = peers(ep)
    b = opened(b_cfg)  # dials an endpoint nobody listens on yet: retries in the background
    keys = Keys("t")
    time.sleep(2.5)  # past zenoh's default backoff, which would next retry ~4 s later
    a = opened(a_cfg)
    token = declare_alive(a, keys, "master")
    t0 = time.monotonic()
    assert wait_for_peer(b, keys, "master", timeout_s=4.0)  # retry period capped at 1 s
    assert time.monotonic() - t0 < 4.0
    token.undeclare()


def test_ensure_peer_raises_clear_error_when_nobody_is_there(opened):
    s = opened(ZenohConfig(connect=(loopback_endpoint(),)))
    t0 = time.monotonic()
    with pytest.raises(UserError) as e:
        ensure_peer(s, Keys("t"), ["master", "netem"], 0.5, what="the master")
    assert time.monotonic() - t0 < 2.0
    msg = str(e.value)
    assert "could not reach the master within 0.5 s" in msg
    assert "--connect/--listen" in msg and "password" in msg and "netem" in msg


def test_peers_with_same_password_talk(opened):
    ep = loopback_endpoint()
    a_cfg, b_cfg = peers(ep, user="arm", password="pw1")
    a, b = opened(a_cfg), opened(b_cfg)
    keys = Keys("t")
    token = declare_alive(a, keys, "slave")
    ensure_peer(b, keys, "slave", 5.0)  # does not raise


def test_peer_with_wrong_password_detected_by_ensure_peer(opened):
    ep = loopback_endpoint()
    a = opened(ZenohConfig(listen=(ep,), user="arm", password="right"))
    b = opened(ZenohConfig(connect=(ep,), user="arm", password="wrong"))  # opens silently
    keys = Keys("t")
    token = declare_alive(a, keys, "slave")
    t0 = time.monotonic()
    with pytest.raises(UserError) as e:
        ensure_peer(b, keys, ["slave"], 2.0, what="the slave")
    assert time.monotonic() - t0 < 4.0
    assert "could not reach the slave within 2 s" in str(e.value)


def test_listen_on_a_busy_port_is_a_user_error(opened):
    ep = loopback_endpoint()
    opened(ZenohConfig(listen=(ep,)))
    with pytest.raises(UserError) as e:
        opened(ZenohConfig(listen=(ep,)))
    assert f"cannot listen on {ep}" in str(e.value) and "in use" in str(e.value)


# ---------------------------------------------------------------- router, auth, ACL


def test_client_without_router_is_a_user_error():
    ep = loopback_endpoint()
    with pytest.raises(UserError) as e:
        open_session(ZenohConfig(mode="client", connect=(ep,)))
    assert f"nothing accepts connections at {ep}" in str(e.value)


def test_router_with_password_admits_right_client_and_refuses_wrong(opened):
    ep = loopback_endpoint()
    opened(ZenohConfig(mode="router", listen=(ep,), user="alice", password="s3cret"))
    client = dict(mode="client", connect=(ep,))
    sub_side = opened(ZenohConfig(**client, user="alice", password="s3cret"))
    pub_side = opened(ZenohConfig(**client, user="alice", password="s3cret"))
    keys = Keys("t")
    inbox = Inbox()
    sub_side.declare_subscriber(keys.slave_state, inbox)
    assert put_until_received(pub_side, keys.slave_state, inbox, b"through the router")
    token = declare_alive(pub_side, keys, "master")
    assert wait_for_peer(sub_side, keys, "master", 5.0)

    with pytest.raises(UserError) as e:
        opened(ZenohConfig(**client, user="alice", password="wrong"))
    assert "refused the Zenoh session" in str(e.value) and "password" in str(e.value)
    assert "wrong" not in str(e.value).replace("wrong user or password", "")  # no secret echoed
    with pytest.raises(UserError) as e:
        opened(ZenohConfig(**client))  # no credentials at all
    assert "requires --user/--password" in str(e.value)


def _acl_text() -> str:
    # viewer may watch everything but not publish commands; default allow
    return """{
      enabled: true,
      default_permission: "allow",
      rules: [{ id: "no-commands", permission: "deny", flows: ["ingress"],
                messages: ["put"], key_exprs: ["bilateral/*/netem/config"] }],
      subjects: [{ id: "viewers", usernames: ["viewer"] }],
      policies: [{ rules: ["no-commands"], subjects: ["viewers"] }],
    }"""


def test_router_acl_blocks_a_user_from_a_command_key(opened, tmp_path):
    users = tmp_path / "users.txt"
    users.write_text("operator:op-pw\nviewer:view-pw\n")
    acl = tmp_path / "acl.json5"
    acl.write_text(_acl_text())
    ep = loopback_endpoint()
    opened(ZenohConfig(mode="router", listen=(ep,), users_file=str(users)), acl_file=acl)
    client = dict(mode="client", connect=(ep,))
    netem = opened(ZenohConfig(**client, user="operator", password="op-pw"))
    viewer = opened(ZenohConfig(**client, user="viewer", password="view-pw"))
    keys = Keys("t")
    inbox = Inbox()
    netem.declare_subscriber(keys.netem_config, inbox)
    stats_inbox = Inbox()
    netem.declare_subscriber(keys.netem_stats, stats_inbox)
    # Allowed key first: proves the viewer's route to the subscriber works.
    assert put_until_received(viewer, keys.netem_stats, stats_inbox, b"ok")
    for _ in range(20):
        viewer.put(keys.netem_config, b"from viewer")
    time.sleep(0.5)
    assert inbox.items == []
    operator = opened(ZenohConfig(**client, user="operator", password="op-pw"))
    assert put_until_received(operator, keys.netem_config, inbox, b"from operator")
    assert set(inbox.items) == {b"from operator"}


def test_bad_acl_file_is_a_clear_user_error(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text('{ enabled: true, default_permission: "maybe" }')
    with pytest.raises(UserError) as e:
        load_acl(bad)
    assert str(bad) in str(e.value) and "maybe" in str(e.value)
    with pytest.raises(UserError) as e:
        load_acl(tmp_path / "missing.json5")
    assert "cannot read" in str(e.value)
    wrapped = tmp_path / "wrapped.json5"
    wrapped.write_text("{ access_control: " + _acl_text() + " }")
    assert '"enabled":true' in load_acl(wrapped).replace(" ", "")


def test_router_command_runs_for_duration_and_prints_endpoint():
    ep = loopback_endpoint()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    t0 = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "common.cli", "router", "--listen", ep, "--duration-s", "1"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=30,
    )
    assert proc.returncode == 0, proc.stderr
    assert f"listening on {ep}" in proc.stdout
    assert time.monotonic() - t0 >= 1.0


def test_router_command_stops_on_sigterm_and_serves_clients(opened):
    ep = loopback_endpoint()
    env = {**os.environ, "PYTHONPATH": str(ROOT), PASSWORD_ENV: "pw"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "common.cli", "router", "--listen", ep, "--user", "u"],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        assert "listening on" in proc.stdout.readline()
        a = opened(ZenohConfig(mode="client", connect=(ep,), user="u", password="pw"))
        b = opened(ZenohConfig(mode="client", connect=(ep,), user="u", password="pw"))
        inbox = Inbox()
        a.declare_subscriber("bilateral/t/routed", inbox)
        assert put_until_received(b, "bilateral/t/routed", inbox)  # client to client via the router
        proc.terminate()
        out, err = proc.communicate(timeout=10)
        assert proc.returncode == 0, err
        assert "stopped" in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_router_command_bad_acl_exits_2_with_message(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text("{ enabled: true, bogus: 1 }")
    proc = subprocess.run(
        [sys.executable, "-m", "common.cli", "router", "--listen", loopback_endpoint(),
         "--acl", str(bad), "--duration-s", "0"],
        cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True,
        timeout=30,
    )
    assert proc.returncode == 2
    assert "bilateral router: error: --acl" in proc.stderr and "bogus" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_zenoh_config_file_is_the_base(opened, tmp_path):
    ep = loopback_endpoint()
    f = tmp_path / "zenoh.json5"
    f.write_text('{ listen: { endpoints: ["%s"] }, scouting: { multicast: { enabled: false } } }' % ep)
    a = opened(ZenohConfig(zenoh_config_file=str(f)))  # listens where the file says
    b = opened(ZenohConfig(connect=(ep,)))
    keys = Keys("t")
    token = declare_alive(a, keys, "dashboard")
    assert wait_for_peer(b, keys, "dashboard", 5.0)
    bad = tmp_path / "bad.json5"
    bad.write_text("{ not_a_zenoh_key: 1 }")
    with pytest.raises(UserError) as e:
        open_session(ZenohConfig(zenoh_config_file=str(bad)))
    assert str(bad) in str(e.value)
    token.undeclare()


def test_timestamping_sets_sample_timestamp(opened):
    ep = loopback_endpoint()
    a_cfg, b_cfg = peers(ep, timestamping=True)
    a, b = opened(a_cfg), opened(b_cfg)
    stamps = []
    got = threading.Event()

    def on_sample(sample):
        stamps.append(sample.timestamp)
        got.set()

    a.declare_subscriber("bilateral/t/ts", on_sample)
    t_end = time.monotonic() + 5.0
    while not got.is_set() and time.monotonic() < t_end:
        b.put("bilateral/t/ts", b"x")
        got.wait(0.05)
    assert stamps and stamps[0] is not None


def test_free_port_blocks_stay_out_of_the_ephemeral_range_and_bind(monkeypatch):
    """A listener's port must not come from the range connections take their source ports from
    (a CI run lost a dashboard's listen on base + 3 that way); every port of a block binds."""
    import socket

    from common.runtime import transport

    eph_lo, eph_hi = transport._ephemeral_port_range()
    for _ in range(50):
        base = free_port_block(4)
        assert not any(eph_lo <= p <= eph_hi for p in range(base, base + 4)), (base, eph_lo, eph_hi)
        socks = [socket.socket() for _ in range(4)]
        try:
            for i, s in enumerate(socks):
                s.bind(("127.0.0.1", base + i))
        finally:
            for s in socks:
                s.close()
    # a kernel whose ephemeral range starts low: blocks come from above it
    monkeypatch.setattr(transport, "_ephemeral_port_range", lambda: (1024, 40000))
    assert all(free_port_block(4) > 40000 for _ in range(20))


_THREADS_CHILD = """
import glob, json, os, sys, time
from common.runtime.transport import ZenohConfig, free_port_block, open_session
s = open_session(ZenohConfig(mode="peer", listen=(f"tcp/127.0.0.1:{free_port_block(1)}",)))
s.declare_subscriber("bilateral/t/threads", lambda sample: None)
s.declare_publisher("bilateral/t/threads").put(b"x")
time.sleep(0.3)
print(json.dumps(sorted(open(t + "/comm").read().strip() for t in glob.glob("/proc/self/task/*"))), flush=True)
s.close()
os._exit(0)   # zenoh's teardown at interpreter exit can hang with a subscriber left declared
"""


def _zenoh_threads(env_runtime: str | None) -> list[str]:
    """The zenoh worker threads of a process that opened one session (``rx-0``, ``tx-0`` ...)."""
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    if env_runtime is not None:
        env["ZENOH_RUNTIME"] = env_runtime
    env["PYTHONPATH"] = str(ROOT)
    out = subprocess.run([sys.executable, "-c", _THREADS_CHILD], cwd=str(ROOT), env=env, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    names = json.loads(out.stdout.strip().splitlines()[-1])
    return sorted(n for n in names if re.match(r"^(rx|tx|net|acc|app)-\d+$", n))


def test_sessions_run_zenoh_on_one_worker_thread_unless_the_user_sets_zenoh_runtime():
    """Five runtimes' threads woke each other for every paced message; the project's default
    hands them all to one. A user's ZENOH_RUNTIME is left alone."""
    assert _zenoh_threads(None) == ["rx-0"]
    # zenoh's own layout (a listener with no link yet starts no rx or tx thread)
    assert {"acc-0", "app-0", "net-0"} <= set(_zenoh_threads("(rx: (worker_threads: 2))"))


def test_a_bad_zenoh_runtime_is_a_clear_error_naming_the_variable():
    """zenoh panics on a ZENOH_RUNTIME it cannot parse; the user gets the variable and the
    reason, exit 2, no traceback."""
    proc = subprocess.run(
        [sys.executable, "-m", "common.cli", "router", "--listen", loopback_endpoint(), "--duration-s", "0"],
        cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT), "ZENOH_RUNTIME": "(rx: (worker_threadz: 1))"},
        capture_output=True, text=True, timeout=30,
    )
    assert proc.returncode == 2, proc.stderr
    assert "ZENOH_RUNTIME='(rx: (worker_threadz: 1))' is not a zenoh runtime setting" in proc.stderr
    assert "worker_threadz" in proc.stderr and "Traceback" not in proc.stderr
