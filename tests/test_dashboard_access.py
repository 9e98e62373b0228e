"""Who may do what on the dashboard (issue 28, 1 and 6): a websocket from another site's page
is refused; only a client that opened the printed URL (its websocket path carries the token)
controls, on loopback too; a client without control cannot change any shared state; what a
viewer does for itself (pause, its target inputs) stays in its browser.

The raw-websocket tests speak viser's protocol as its page does (msgpack messages: a camera
message, then GUI and transform-control updates), so they can forge the Origin a browser
could not. Each checks the forged client's effect at the source: what went out on the Zenoh
keys the controls post on (a test-side subscriber), the dashboard's counters, the shared GUI
values; and each has a control client (the token, the dashboard's own origin) whose same
messages do act, so a message that does nothing for another reason cannot pass the test.
"""
from __future__ import annotations

import asyncio
import threading
import time
from types import SimpleNamespace

import pytest

from common.dashboard.app import control_allowed, is_loopback_host, origin_allowed
from tests.proc_util import wait_until


def test_loopback_hosts():
    assert is_loopback_host("127.0.0.1") and is_loopback_host("localhost") and is_loopback_host("::1")
    assert not is_loopback_host("0.0.0.0") and not is_loopback_host("10.0.0.2") and not is_loopback_host("")


def test_control_needs_the_token_in_the_websocket_path():
    assert not control_allowed(None, "/anything")               # view-only dashboard: no token
    assert not control_allowed("tok", None)                     # path unknown: fail closed
    assert not control_allowed("tok", "/")                      # loopback without the token: views
    assert not control_allowed("tok", "/tok2") and not control_allowed("tok", "/to")
    assert control_allowed("tok", "/tok") and control_allowed("tok", "/tok/")
    assert control_allowed("tok", "/tok?x=1")


def test_origin_policy():
    ok = lambda origin, host="127.0.0.1", bind="127.0.0.1", host_header=None: origin_allowed(
        origin, host_header or f"{host}:8080", bind, 8080)
    # the dashboard's own page, under any loopback name, on a loopback bind
    for o in ("http://127.0.0.1:8080", "http://localhost:8080", "http://[::1]:8080", "https://localhost:8080"):
        assert ok(o), o
    assert ok(None)                                             # not a browser: the token decides
    for o in ("http://evil.example", "http://evil.example:8080", "http://127.0.0.1:8081",
              "http://localhost", "null", "file://", "chrome-extension://abc", "http://127.0.0.1:8080/x",
              "http://user@127.0.0.1:8080", "http://10.0.0.2:8080", ""):
        assert not ok(o), o
    # beyond loopback: the address the websocket reached, or loopback on a wildcard bind
    assert ok("http://10.0.0.2:8080", bind="0.0.0.0", host_header="10.0.0.2:8080")
    assert ok("http://localhost:8080", bind="0.0.0.0", host_header="10.0.0.2:8080")
    assert not ok("http://localhost:8080", bind="10.0.0.2", host_header="10.0.0.2:8080")
    assert not ok("http://10.0.0.3:8080", bind="0.0.0.0", host_header="10.0.0.2:8080")
    # DNS rebinding: the attacker's name in both headers
    assert not ok("http://evil.example:8080", bind="0.0.0.0", host_header="evil.example:8080")
    import socket

    name = socket.gethostname().lower()
    assert ok(f"http://{name}:8080", bind="0.0.0.0", host_header=f"{name}:8080")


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


@pytest.mark.parametrize("host,remote,can_control", [("127.0.0.1", False, True), ("0.0.0.0", False, False),
                                                     ("0.0.0.0", True, True)])
def test_a_token_exists_unless_view_only_and_the_url_carries_it(peers, host, remote, can_control):
    from common.dashboard.app import Dashboard
    from common.runtime.transport import free_tcp_port

    a, _, keys = peers
    dash = Dashboard(a, keys, host=host, port=free_tcp_port(), allow_remote_control=remote)
    try:
        assert dash.view_only is (not can_control)
        if can_control:
            assert dash.token and len(dash.token) >= 16 and dash.url.endswith(f"/{dash.token}")
        else:
            assert dash.token is None and "websocket=" not in dash.url
        # a client the dashboard never saw connect (or without the token) is refused
        dash._on_reset(_event(0))
        dash._on_mode(_event(0))
        assert dash.posted["control"] == 0 and dash.posted["operator"] == 0
        assert dash.refused_controls == 2
    finally:
        dash.close()


def test_tokens_differ_per_start_and_a_handed_down_one_is_checked(peers):
    from common.dashboard.app import Dashboard
    from common.errors import UserError
    from common.runtime.transport import free_tcp_port

    a, _, keys = peers
    tokens = []
    for _ in range(2):
        dash = Dashboard(a, keys, port=free_tcp_port())
        tokens.append(dash.token)
        dash.close()
    assert tokens[0] != tokens[1]
    dash = Dashboard(a, keys, port=free_tcp_port(), token="A" * 22)
    assert dash.token == "A" * 22
    dash.close()
    with pytest.raises(UserError):
        Dashboard(a, keys, port=free_tcp_port(), token="short")


# ---------------------------------------------------------------------------- a forged client


class Posts:
    """What goes out on the keys the controls post on (a test-side subscriber)."""

    def __init__(self, session, keys):
        self.n = {"control": 0, "netem": 0, "operator": 0}
        self.payloads: list[bytes] = []
        self._lock = threading.Lock()
        control = getattr(keys, "control", f"bilateral/{keys.session}/control")
        self._subs = [session.declare_subscriber(k, self._on(name)) for name, k in
                      (("control", control), ("netem", keys.netem_config), ("operator", keys.master_operator))]

    def _on(self, name):
        def cb(sample):
            with self._lock:
                self.n[name] += 1
                self.payloads.append(sample.payload.to_bytes())
        return cb

    def total(self) -> int:
        with self._lock:
            return sum(self.n.values())

    def close(self):
        for s in self._subs:
            s.undeclare()


def _msg(type_name: str, **fields) -> bytes:
    import msgspec

    return msgspec.msgpack.encode({"type": type_name, **fields})


CAMERA = dict(wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, 0.0, 16.0), fov=1.0, near=0.01, far=100.0,
              image_height=600, image_width=800, look_at=(0.0, 0.0, 0.0), up_direction=(0.0, 1.0, 0.0))


def _attack(dash) -> list[bytes]:
    """The tester's controls: reset the run, m2s text `loss 100%` applied, the m2s loss slider
    at 100, the operator mode to drag and the gizmo (the master's target) to x = 50 m."""
    from common.dashboard import app

    gui = dash.server.gui._gui_input_handle_from_uuid
    text = next(u for u, h in gui.items() if getattr(h, "label", None) == "m2s netem text")
    apply = next(u for u, h in gui.items() if getattr(h, "label", None) == "apply m2s netem text")
    upd = lambda handle_or_uuid, value: _msg("GuiUpdateMessage", uuid=getattr(
        getattr(handle_or_uuid, "_impl", None), "uuid", handle_or_uuid), updates={"value": value})
    x, y, _ = app.BASE_OFFSET["master"]
    return [upd(dash.gui_reset, True), upd(text, "loss 100%"), upd(apply, True),
            upd(dash.gui_netem[("m2s", "loss_pct")], 100.0), upd(dash.gui_mode, "drag"),
            _msg("TransformControlsUpdateMessage", name="/operator_target", wxyz=(1.0, 0.0, 0.0, 0.0),
                 position=(x + 50.0, y, 0.0), owner="")]


async def _client(port: int, path: str, origin: str | None, messages: list[bytes], hold_s: float = 1.0) -> bool:
    """Connect as viser's page does (with this Origin), send a camera message and then
    ``messages``, keep the socket open ``hold_s``. True if the server kept it open."""
    import viser
    import websockets

    async with websockets.connect(f"ws://127.0.0.1:{port}{path}", origin=origin, proxy=None, max_size=None,
                                  subprotocols=[f"viser-v{viser.__version__}"]) as ws:
        async def drain():
            async for _ in ws:
                pass

        reader = asyncio.create_task(drain())
        try:
            await ws.send(_msg("ViewerCameraMessage", **CAMERA))
            await asyncio.sleep(0.3)
            for m in messages:
                await ws.send(m)
                await asyncio.sleep(0.05)
            await asyncio.sleep(hold_s)
            return ws.close_code is None
        except websockets.ConnectionClosed:
            return False
        finally:
            reader.cancel()


_wait = wait_until  # tests.proc_util


@pytest.fixture
def dashboard(peers):
    from common.dashboard.app import Dashboard
    from common.runtime.transport import free_tcp_port

    a, b, keys = peers
    port = free_tcp_port()
    dash = Dashboard(a, keys, port=port)
    posts = Posts(b, keys)
    time.sleep(0.3)  # the subscriber is declared on the dashboard's peer
    try:
        yield dash, port, posts
    finally:
        posts.close()
        dash.close()


def _shared_values(dash) -> dict:
    gui = dash.server.gui._gui_input_handle_from_uuid
    return {u: h.value for u, h in gui.items() if not h._impl.is_button}


def test_a_page_of_another_site_is_refused_and_drives_nothing(dashboard):
    """The tester's websocket with ``Origin: http://evil.example`` (and the right token, as if
    it had leaked: the Origin alone refuses it) is closed at connect; none of its controls
    post anything. The same messages from the dashboard's own page with the token do."""
    dash, port, posts = dashboard
    before = _shared_values(dash)
    for origin in ("http://evil.example", f"http://evil.example:{port}", "null"):
        kept = asyncio.run(_client(port, f"/{dash.token}", origin, _attack(dash)))
        assert not kept, origin
    assert dash.refused_origins == 3
    time.sleep(0.5)
    assert posts.total() == 0 and sum(dash.posted.values()) == 0, (posts.n, dash.posted)
    assert _shared_values(dash) == before
    assert not dash._controllers and not dash._viewers
    # the control: the dashboard's own origin with the token acts on the same messages
    assert asyncio.run(_client(port, f"/{dash.token}", f"http://localhost:{port}", _attack(dash)))
    assert _wait(lambda: posts.n["control"] >= 1 and posts.n["netem"] >= 2 and posts.n["operator"] >= 2), posts.n
    assert any(b'"loss 100%"' in p for p in posts.payloads)
    assert dash.refused_origins == 3


def test_a_loopback_client_without_the_token_is_view_only(dashboard):
    """On loopback, with the dashboard's own origin (a local process of another user can send
    any): without the token its controls have no effect, counted, and the shared inputs it
    set are not changed (so they cannot stick for the next authorised send)."""
    dash, port, posts = dashboard
    before = _shared_values(dash)
    for path in ("/", "/wrong-token"):
        assert asyncio.run(_client(port, path, f"http://127.0.0.1:{port}", _attack(dash)))
        assert asyncio.run(_client(port, path, None, _attack(dash)))  # no Origin: not a browser
    time.sleep(0.5)
    assert posts.total() == 0 and sum(dash.posted.values()) == 0, (posts.n, dash.posted)
    assert dash.refused_controls == 4 * len(_attack(dash)), dash.refused_controls
    assert dash.refused_origins == 0
    assert _shared_values(dash) == before    # the text box, the slider, the mode: as they were
    # the control: with the token the same messages act
    assert asyncio.run(_client(port, f"/{dash.token}", None, _attack(dash)))
    assert _wait(lambda: posts.n["control"] >= 1 and posts.n["netem"] >= 2 and posts.n["operator"] >= 2), posts.n


def test_the_gizmo_of_a_client_without_the_token_stays_where_it_is(dashboard):
    from common.dashboard import app

    dash, port, posts = dashboard
    before = tuple(dash.gizmo.position)
    x, y, _ = app.BASE_OFFSET["master"]
    drag = _msg("TransformControlsUpdateMessage", name="/operator_target", wxyz=(1.0, 0.0, 0.0, 0.0),
                position=(x + 50.0, y, 0.0), owner="")
    assert asyncio.run(_client(port, "/", f"http://localhost:{port}", [drag]))
    assert tuple(dash.gizmo.position) == pytest.approx(before) and dash.refused_controls == 1
    assert posts.total() == 0
    assert asyncio.run(_client(port, f"/{dash.token}", f"http://localhost:{port}", [drag]))
    assert _wait(lambda: posts.n["operator"] == 1) and dash.gizmo.position[0] == pytest.approx(x + 50.0)


def test_each_viewer_has_its_own_pause_and_target_inputs(dashboard):
    """Two clients (a controller and a viewer without the token): each gets its own pause
    button and target inputs; the viewer's pause and what it types there reach neither the
    controller's plots and inputs nor what the controller sends (issue 28, 6: a view-only
    browser's target stuck in the shared inputs and went out with the next authorised send)."""
    import json

    dash, port, posts = dashboard
    seen = {}

    async def both():
        import viser
        import websockets

        url = f"ws://127.0.0.1:{port}"
        sp = [f"viser-v{viser.__version__}"]
        async with websockets.connect(f"{url}/{dash.token}", proxy=None, max_size=None, subprotocols=sp) as ctl, \
                websockets.connect(f"{url}/", proxy=None, max_size=None, subprotocols=sp) as view:
            readers = []
            for ws in (ctl, view):
                async def drain(ws=ws):
                    async for _ in ws:
                        pass
                readers.append(asyncio.create_task(drain()))
                await ws.send(_msg("ViewerCameraMessage", **CAMERA))
            for _ in range(1200):  # both browsers registered (a loaded host takes seconds)
                if len(dash._viewers) == 2:
                    break
                await asyncio.sleep(0.05)
            assert len(dash._viewers) == 2, f"{len(dash._viewers)} viewer(s) registered in 60 s"
            ctl_id, view_id = sorted(dash._viewers, key=lambda c: not dash.controls(c))
            vc, vv = dash._viewers[ctl_id], dash._viewers[view_id]
            seen["control"] = (vc.control, vv.control)
            # the viewer pauses and types a target of its own
            await view.send(_msg("GuiUpdateMessage", uuid=vv.pause._impl.uuid, updates={"value": True}))
            for h, v in zip(vv.targets, (50.0, 0.0, 0.0)):
                await view.send(_msg("GuiUpdateMessage", uuid=h._impl.uuid, updates={"value": v}))
            await asyncio.sleep(0.5)
            seen["paused"] = (vc.paused, vv.paused)
            seen["frozen"] = (len(vc.frozen), len(vv.frozen))
            seen["targets"] = ([h.value for h in vc.targets], [h.value for h in vv.targets])
            # the controller sends what its own inputs show (the viewer's 50 m did not stick),
            # then types a target of its own and sends that
            send = next(h for h in dash.server.gui._gui_input_handle_from_uuid.values()
                        if getattr(h, "label", None) == "send target (drag)")
            await ctl.send(_msg("GuiUpdateMessage", uuid=send._impl.uuid, updates={"value": True}))
            await asyncio.sleep(0.5)
            for h, v in zip(vc.targets, (1.5, -2.0, 0.25)):
                await ctl.send(_msg("GuiUpdateMessage", uuid=h._impl.uuid, updates={"value": v}))
            await ctl.send(_msg("GuiUpdateMessage", uuid=send._impl.uuid, updates={"value": True}))
            await asyncio.sleep(0.5)
            # the viewer resumes: its frozen copies go
            await view.send(_msg("GuiUpdateMessage", uuid=vv.pause._impl.uuid, updates={"value": True}))
            await asyncio.sleep(0.5)
            seen["resumed"] = (vv.paused, len(vv.frozen))
            for r in readers:
                r.cancel()

    asyncio.run(both())
    assert seen["control"] == (True, False)
    assert seen["paused"] == (False, True) and seen["frozen"] == (0, len(dash.plots)), seen
    assert seen["targets"][0] == [0.0, 0.0, 0.0] and seen["targets"][1] == [50.0, 0.0, 0.0], seen
    assert _wait(lambda: posts.n["operator"] == 2), posts.n
    first, second = (json.loads(p) for p in posts.payloads[-2:])
    assert first["mode"] == "drag" and first["target"] == [0.0, 0.0, 0.0], first
    assert second["mode"] == "drag" and second["target"] == [1.5, -2.0, 0.25], second
    assert seen["resumed"] == (False, 0)
    assert dash.refused_controls == 0   # the viewer's own widgets are its own: nothing refused


def test_cli_prints_the_url_with_a_handed_down_token_once():
    """`bilateral demo` hands the dashboard its token in the environment: the dashboard's URL
    line carries it, and no other line of its output does."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    pytest.importorskip("zenoh")
    pytest.importorskip("viser")
    from common.runtime.transport import free_tcp_port, loopback_endpoint

    root = Path(__file__).resolve().parents[1]
    port, token = free_tcp_port(), "T0ken-handed-down_by-demo"
    env = dict(os.environ, PYTHONPATH=str(root), BILATERAL_DASHBOARD_TOKEN=token)
    r = subprocess.run([sys.executable, "-m", "common.cli", "dashboard", "--port", str(port),
                        "--listen", loopback_endpoint(), "--connect", loopback_endpoint(),
                        "--session", "tokcli", "--duration-s", "1"],
                       cwd=root, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    with_token = [line for line in (r.stdout + r.stderr).splitlines() if token in line]
    assert with_token == [line for line in r.stdout.splitlines() if line.startswith("bilateral dashboard: http")]
    assert len(with_token) == 1 and f"ws://127.0.0.1:{port}/{token}" in with_token[0], with_token
