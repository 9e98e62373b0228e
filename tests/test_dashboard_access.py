"""The dashboard's controls: on loopback for every client; beyond loopback view-only unless
--allow-remote-control, and then only for a client whose websocket path carries the token."""
from __future__ import annotations

import asyncio
import time
from types import SimpleNamespace

import pytest

from common.dashboard.app import control_allowed, is_loopback_host


def test_control_policy():
    assert is_loopback_host("127.0.0.1") and is_loopback_host("localhost") and is_loopback_host("::1")
    assert not is_loopback_host("0.0.0.0") and not is_loopback_host("10.0.0.2") and not is_loopback_host("")
    assert control_allowed(True, None, None)
    assert not control_allowed(False, None, "/anything")          # view-only
    assert not control_allowed(False, "tok", None)                # path unknown: fail closed
    assert not control_allowed(False, "tok", "/")
    assert not control_allowed(False, "tok", "/tok2")
    assert control_allowed(False, "tok", "/tok") and control_allowed(False, "tok", "/tok/")


@pytest.fixture
def peers():
    pytest.importorskip("zenoh")
    pytest.importorskip("viser")
    from tests.proc_util import loopback_session_pair

    a, b, keys = loopback_session_pair("dacc")
    yield a, b, keys
    b.close()
    a.close()


def _event(client_id):
    return SimpleNamespace(client=SimpleNamespace(client_id=client_id))


@pytest.mark.parametrize("host,remote,allowed", [("127.0.0.1", False, True), ("0.0.0.0", False, False)])
def test_reset_posts_only_where_allowed(peers, host, remote, allowed):
    from common.dashboard.app import Dashboard
    from common.runtime.transport import free_tcp_port

    a, _, keys = peers
    dash = Dashboard(a, keys, host=host, port=free_tcp_port(), allow_remote_control=remote)
    try:
        assert dash.view_only is (not allowed)
        dash._on_reset(_event(0))
        dash._on_mode(_event(0))
        assert dash.posted["control"] == int(allowed) and dash.posted["operator"] == int(allowed)
        assert dash.refused_controls == (0 if allowed else 2)
    finally:
        dash.close()


def test_remote_control_needs_the_urls_token(peers):
    import viser
    import websockets

    from common.dashboard.app import Dashboard
    from common.runtime.transport import free_tcp_port

    a, _, keys = peers
    port = free_tcp_port()
    dash = Dashboard(a, keys, host="0.0.0.0", port=port, allow_remote_control=True)
    try:
        assert not dash.view_only and dash.token and f"/{dash.token}" in dash.url

        async def connect(path):
            async with websockets.connect(f"ws://127.0.0.1:{port}{path}",
                                          subprotocols=[f"viser-v{viser.__version__}"]):
                await asyncio.sleep(0.5)

        for path in ("/wrong", f"/{dash.token}"):
            asyncio.run(connect(path))
        t_end = time.monotonic() + 5
        while len(dash._ws_paths) < 2 and time.monotonic() < t_end:
            time.sleep(0.05)
        ids = {p: c for c, p in dash._ws_paths.items()}
        assert set(ids) == {"/wrong", f"/{dash.token}"}
        dash._on_reset(_event(ids["/wrong"]))
        assert dash.posted["control"] == 0 and dash.refused_controls == 1
        dash._on_reset(_event(ids[f"/{dash.token}"]))
        assert dash.posted["control"] == 1
        dash._on_reset(_event(12345))  # a client we never saw connect
        assert dash.posted["control"] == 1 and dash.refused_controls == 2
    finally:
        dash.close()
