"""Two hosts in two network namespaces joined by a veth pair (10.213.77.0/24, addresses
only inside the namespaces created here): `bilateral router` and the master in one, the
slave in the other, the relay beside the router; all Zenoh clients of the router.
Skipped where namespaces cannot be created (needs root / CAP_SYS_ADMIN)."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import uuid

import pytest

from tests.proc_util import Procs

pytestmark = pytest.mark.integration

A_IP, B_IP = "10.213.77.1", "10.213.77.2"


def _ip(*args, check=True):
    return subprocess.run(["ip", *args], check=check, capture_output=True, text=True, timeout=10)


@pytest.fixture
def two_hosts():
    if shutil.which("ip") is None:
        pytest.skip("iproute2 ('ip') is not installed")
    tag = uuid.uuid4().hex[:6]
    a, b = f"blt-a-{tag}", f"blt-b-{tag}"
    va, vb = f"vba{tag}", f"vbb{tag}"
    created = []
    try:
        r = _ip("netns", "add", a, check=False)
        if r.returncode != 0:
            pytest.skip(f"needs root (CAP_SYS_ADMIN) to create network namespaces: 'ip netns add' "
                        f"said: {r.stderr.strip()}")
        created.append(a)
        _ip("netns", "add", b)
        created.append(b)
        _ip("link", "add", va, "netns", a, "type", "veth", "peer", "name", vb, "netns", b)
        _ip("-n", a, "addr", "add", f"{A_IP}/24", "dev", va)
        _ip("-n", b, "addr", "add", f"{B_IP}/24", "dev", vb)
        for ns, dev in ((a, va), (b, vb)):
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        yield a, b
    finally:
        for ns in created:
            _ip("netns", "del", ns, check=False)   # deletes the veth pair with it


def test_master_and_slave_on_two_hosts_through_a_router(two_hosts, tmp_path):
    a, b = two_hosts
    port = 7447
    router = f"tcp/{A_IP}:{port}"
    from common.runtime.auth import write_key_file

    # beyond loopback a side refuses to start without a key (or --insecure)
    client = ["--mode", "client", "--connect", router, "--key-file", str(write_key_file(tmp_path / "key"))]
    delay = ["--set", 'network.m2s="delay 50ms"', "--set", 'network.s2m="delay 50ms"']
    procs = Procs(tmp_path / "logs")
    out = tmp_path / "out"
    try:
        procs.start("router", ["-m", "common.cli", "router", "--listen", router, "--duration-s", "40"],
                    prefix=["ip", "netns", "exec", a])
        procs.start("netem", ["-m", "netem", *client, "--duration-s", "9", *delay, "--out", str(out)],
                    prefix=["ip", "netns", "exec", a])
        procs.start("master", ["-m", "master", *client, "--duration-s", "9", *delay, "--out", str(out)],
                    prefix=["ip", "netns", "exec", a])
        procs.start("slave", ["-m", "slave", *client, "--duration-s", "9", *delay, "--out", str(out)],
                    prefix=["ip", "netns", "exec", b])
        for name in ("master", "slave", "netem"):
            assert procs.wait(name, 40) == 0, procs.log(name)
    finally:
        procs.stop_all()
    for side in ("master", "slave"):
        part = json.loads((out / f"{side}.json").read_text())
        link = part["link"]
        assert link["received"] > 4000, (side, link, procs.log(side))
        # four Zenoh hops through the router (side->router->netem->router->side), normal scheduling
        assert 50.0 <= link["delay_p50_ms"] < 56.0, link
        # (the side that stops last ends in its safe state: its peer is gone)
        assert link["safe_state_entries"] <= 1 and link["lost"] == 0, link
