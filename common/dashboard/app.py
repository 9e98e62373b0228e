"""`bilateral dashboard`: a Viser web dashboard of both sides, the link and the relay.

A viewer only: it subscribes to ``master/telemetry``, ``slave/telemetry`` and
``netem/stats`` and posts settings on ``netem/config``, ``master/operator`` and
``control``; it never runs inside a control loop.

Threads (the shape viser's and zenoh's docs suggest):
- Zenoh callbacks only store (payload, arrival time) in an ``Inbox``;
- one render thread at ``--rate-hz`` (30) drains the inbox into the pure
  ``DashboardModel`` and sends the frame's scene and GUI updates in one
  ``server.atomic()`` batch;
- GUI callbacks (viser's thread pool) only post messages or set flags the render
  thread reads; callbacks from server-side assignments (``event.client is None``)
  are ignored, so syncing a slider to the relay never echoes a config back.

Access (``origin_allowed``, ``control_allowed``, ``Dashboard._guard_connections``), the
way Jupyter guards its server:
- a websocket whose ``Origin`` is not this dashboard's own page (its host:port; on a loopback
  bind any of 127.0.0.1, localhost, [::1]) is closed before it gets or sends anything, and
  counted (``refused_origins``): a page of another site cannot drive or watch the arm;
- only a client whose websocket path is ``/<token>`` controls. The token is random per start
  (or handed down by ``bilateral demo`` in ``BILATERAL_DASHBOARD_TOKEN``), compared in
  constant time and shown only in the printed URL, on loopback too: a local process of
  another user, which can forge any Origin, gets a view. Served beyond loopback without
  ``--allow-remote-control`` there is no token and every client views;
- a client without control is view-only at viser's message layer: none of its messages
  reaches the shared GUI or scene (counted in ``refused_controls``; its own copy of a
  widget it moved is put back), so it cannot change a slider, an input or the gizmo that
  others see, let alone post;
- what is a viewer's own is per client (``Viewer``): its pause of the plots and its drag
  target inputs.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import signal
import threading
import time
from typing import Any

import numpy as np

from common.dashboard import model as dm
from common.errors import UserError
from common.runtime.transport import (
    Keys,
    add_zenoh_arguments,
    declare_alive,
    open_session,
)

# Scene: the arm plane is x-y (gravity -y); +y is up in the viewer.
BASE_OFFSET = {"master": (-3.5, 0.0, 0.0), "slave": (3.5, 0.0, 0.0)}
COLORS = {"master": (31, 119, 180), "slave": (230, 110, 20)}
GREY = (160, 160, 160)      # a stale or safe arm (DashboardModel.condition)
SHADE_CSS = "rgba(110, 110, 110, 0.22)"
CSS = {"master": "#1f77b4", "slave": "#e66e14", "master_alt": "#17becf", "slave_alt": "#d62728",
       "sync": "#2ca02c", "track": "#9467bd", None: "#555555"}
TRAIL_POINTS = 120          # fixed segment count: line-segment props keep their shape
STATUS_EVERY_S = 0.2        # status markdown (DOM) at 5 Hz; scene every tick, plots at --plot-hz
LINK_EVERY_S = 0.5          # the link health table (5 s windows) at 2 Hz, never on a status tick
POS_TOL_M = 5e-4            # a node moved less than this since it was sent is not sent (1 px ~ 2 cm)
QUAT_TOL = 5e-4             # likewise an orientation (quaternion components, ~1 mrad)
JOINT_RADII_M = (0.13, 0.13, 0.13, 0.09)
REF_RADIUS_M = 0.22
REF_OPACITY = 0.35
EE_AXES_M, REF_AXES_M = 0.7, 0.45
WALL_RGB = (200, 60, 60)
SLIDER_SYNC_HOLD_S = 2.0    # a slider the user touched is not overwritten from stats for this long
MODE_HOLD_S = 3.0           # nor the mode dropdown from the master's telemetry (it echoes within ~0.1 s)
TARGET_HOLD_S = 10.0        # nor the target inputs while the user is typing them
TARGET_UNITS = {"x": "m", "y": "m", "phi": "rad"}
TOKEN_ENV = "BILATERAL_DASHBOARD_TOKEN"   # a token handed down by `bilateral demo` (environment only)
REFUSALS_LOGGED = 10        # refused origins / controls printed one by one, then every 100th
SCENE_KEY = ("3D view: **blue** master, **orange** slave; the key under the arms says what the "
             "spheres, the thin lines and grey arms mean.")
# The key drawn in the scene under the arms (the grid ends at y = -6): (row, text); its glyphs
# are the scene's own (the faint reference sphere and trail in each side's light colour, a
# grey arm, the slave's wall once it is drawn).
KEY_X_M, KEY_Y_M, KEY_ROW_M = -8.2, -7.0, 0.95
KEY_ROWS = (
    ("ref", "reference X_d (faint sphere, small axes): the pose each side tracks, left master, right slave"),
    ("trail", "thin line: that side's end-effector tip over the last 3 s"),
    ("grey", "grey arm: that side is stale (no telemetry for 0.5 s) or in its safe state"),
    ("surface", "red line: the surface the slave touches"),
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from common.runtime.endpoints import add_endpoint_defaults_argument

    add_zenoh_arguments(parser)
    add_endpoint_defaults_argument(parser)
    from common.runtime.auth import add_key_arguments

    add_key_arguments(parser)  # the key its commands are tagged with, found as every process finds it
    g = parser.add_argument_group("dashboard")
    g.add_argument("--port", type=int, default=8080, help="HTTP/websocket port (default 8080)")
    g.add_argument("--host", default="127.0.0.1",
                   help="address to serve on (default 127.0.0.1; 0.0.0.0 for other machines)")
    g.add_argument("--rate-hz", type=float, default=30.0, help="render rate (default 30)")
    g.add_argument("--plot-hz", type=float, default=15.0,
                   help="plot refresh rate (default 15; the scene moves at --rate-hz)")
    g.add_argument("--window-s", type=float, default=10.0, help="plot window (default 10 s)")
    g.add_argument("--duration-s", type=float, default=None,
                   help="exit after this long (default: until Ctrl-C)")
    g.add_argument("--allow-remote-control", action="store_true",
                   help="served beyond loopback, let clients that open the printed URL (with its "
                        "token) use the controls (default: view-only beyond loopback)")


def is_loopback_host(host: str) -> bool:
    import ipaddress

    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def _local_names() -> set[str]:
    """This machine's own names, as a browser on the LAN may type them."""
    import socket

    names = set()
    for name in (socket.gethostname(), socket.getfqdn()):
        if name:
            names |= {name.lower(), name.lower().split(".")[0] + ".local"}
    return names


def _split_host_port(netloc: str | None, default_port: int | None) -> tuple[str, int | None] | None:
    """("host", port) of a Host header or an origin's netloc (brackets of IPv6 stripped,
    host lower case), None if it does not parse."""
    from urllib.parse import urlsplit

    if not netloc:
        return None
    try:
        u = urlsplit("//" + netloc)
        port = u.port if u.port is not None else default_port
    except ValueError:
        return None
    return (u.hostname or "").lower(), port


def origin_allowed(origin: str | None, host_header: str | None, bind_host: str, port: int) -> bool:
    """May a websocket with this ``Origin`` header connect at all? Only this dashboard's own
    page: http(s)://host:``port``, where host is a loopback name or address (127.0.0.1,
    localhost, [::1]) on a loopback or wildcard bind; beyond loopback also the name or
    address the websocket itself reached (``Host``), if that is an IP address or one of this
    machine's names (a DNS-rebinding page names its own domain in both headers). No Origin
    at all is not a browser (browsers always send one): such a client may connect, and the
    token alone decides whether it controls."""
    import ipaddress
    from urllib.parse import urlsplit

    if origin is None:
        return True
    try:
        u = urlsplit(origin.strip())
    except ValueError:
        return False
    if u.scheme not in ("http", "https") or u.path not in ("", "/") or u.query or u.username:
        return False  # "null" (a sandboxed frame, a file), other schemes
    got = _split_host_port(u.netloc, 443 if u.scheme == "https" else 80)
    if got is None or got[1] != port or not got[0]:
        return False
    name = got[0]
    wildcard = bind_host.strip("[]") in ("0.0.0.0", "::", "")
    if is_loopback_host(name):
        return is_loopback_host(bind_host) or wildcard
    if is_loopback_host(bind_host):
        return False
    reached = _split_host_port(host_header, port)
    if reached is None or reached != (name, port):
        return False
    try:
        ipaddress.ip_address(name)
        return True
    except ValueError:
        return name in _local_names() or name == bind_host.lower()


def control_allowed(token: str | None, ws_path: str | None) -> bool:
    """May a client use the controls? Only with a token (none: the dashboard is view-only)
    and the client's websocket path ``/<token>``, compared in constant time."""
    import hmac

    if not token or ws_path is None:
        return False
    return hmac.compare_digest(ws_path.split("?", 1)[0].rstrip("/").encode(), f"/{token}".encode())


@dataclasses.dataclass
class Viewer:
    """One connected browser's own GUI state: whether it controls, its pause of the plots
    (a frozen copy of them in its page, the shared ones hidden there) and its drag target
    inputs (typed, prefilled and sent per browser)."""

    client: Any
    control: bool
    targets: list
    pause: Any
    paused_text: Any
    paused: bool = False
    frozen: list = dataclasses.field(default_factory=list)
    touched_target: float = -1e9
    prefill_key: tuple | None = ()


def light_color(rgb) -> tuple[int, int, int]:
    """A side's light colour (its reference sphere and trail): 55 % toward white."""
    return tuple(int(c + (255 - c) * 0.55) for c in rgb)


def linear_u8(rgb) -> np.ndarray:
    """sRGB colours (0-255, any shape ending in 3) as linear-light uint8. Viser's client takes
    per-vertex line colours and batched-mesh colours as linear (three.js's working colour
    space) but a single colour as sRGB: sent as they are, the batched arms came out pale
    (blue (31, 119, 180) shown as (98, 182, 219))."""
    c = np.asarray(rgb, dtype=float) / 255.0
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return np.round(lin * 255.0).astype(np.uint8)


def icosphere(subdivisions: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) float32, faces (F, 3) uint32) of a unit icosphere, for batched spheres
    (trimesh, which viser depends on)."""
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    return np.asarray(mesh.vertices, dtype=np.float32), np.asarray(mesh.faces, dtype=np.uint32)


class ChangeSender:
    """Assigns a viser handle's property only when it changed since it was last sent (beyond
    ``tol``, by the largest component): an unchanged node costs neither an update message
    nor viser's cast and comparison. ``sent`` and ``skipped`` count the assignments."""

    def __init__(self) -> None:
        self._last: dict[tuple[int, str], np.ndarray] = {}
        self.sent = 0
        self.skipped = 0

    def set(self, handle, prop: str, value: np.ndarray, tol: float = 0.0) -> bool:
        key = (id(handle), prop)
        old = self._last.get(key)
        if old is not None and old.shape == value.shape and (
                np.array_equal(old, value) if tol == 0.0 else float(np.max(np.abs(old - value))) <= tol):
            self.skipped += 1
            return False
        setattr(handle, prop, value)
        self._last[key] = np.array(value, copy=True)
        self.sent += 1
        return True


class Dashboard:
    """The Viser server, its scene and GUI, the Zenoh subscriptions and the render thread."""

    def __init__(self, session, keys: Keys, *, host: str = "127.0.0.1", port: int = 8080,
                 rate_hz: float = 30.0, plot_hz: float = 15.0, window_s: float = 10.0,
                 verbose: bool = False, allow_remote_control: bool = False, token: str | None = None):
        import secrets

        import viser

        if rate_hz <= 0 or window_s <= 0 or plot_hz <= 0:
            raise UserError("--rate-hz, --plot-hz and --window-s must be positive")
        self.session = session
        # Plots redraw at plot_hz (a divisor of the tick): six uPlot charts redrawn at 30 Hz
        # saturate a software-rendered browser tab; samples are still taken every tick.
        self.plot_every = max(1, round(rate_hz / plot_hz))
        self.keys = keys
        self.period_s = 1.0 / rate_hz
        self.model = dm.DashboardModel(window_s=window_s, sample_hz=rate_hz)
        self.inbox = dm.Inbox()
        self.ticks = 0
        self.unwatched_ticks = 0   # ticks with no browser connected: sampled, nothing sent
        self.posted = {"netem_config": 0, "operator": 0, "control": 0}
        self.post_errors = 0
        self._tick_ms = dm.TimeRing(256, 2)   # wall and thread-CPU milliseconds per tick
        self.sender = ChangeSender()
        self._plot_sent: dict[str, tuple] = {}   # plot -> the window it last showed
        self._last_link = -1.0
        self._t0 = time.monotonic()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_status = -1.0
        self._lock = threading.Lock()          # guards the flags below (GUI thread pool vs render)
        self._pause_lock = threading.Lock()    # one browser's pause or resume at a time
        self._reset_pending = False
        self._gizmo_to_master = False
        self._gizmo_target: list[float] | None = None
        self._touched: dict[tuple[str, str], float] = {}
        self._master_mode: str | None = None          # the master's mode at the last tick
        self._mode_differs_since: float | None = None  # since when the dropdown shows another
        self.loopback = is_loopback_host(host)
        self.view_only = not self.loopback and not allow_remote_control
        if token is not None and (len(token) < 16 or not all(c.isalnum() or c in "-_" for c in token)):
            raise UserError("the dashboard token must be at least 16 URL-safe characters")
        self.token = None if self.view_only else (token or secrets.token_urlsafe(16))
        self._bind_host = host
        self._ws_paths: dict[int, str] = {}  # client id -> its websocket path (without the query)
        self._controllers: set[int] = set()  # client ids whose path carried the token
        self._conns: dict[int, Any] = {}      # client id -> viser's connection (per-client messages)
        self._viewers: dict[int, Viewer] = {}
        self.refused_controls = 0   # messages of clients without control that would have acted
        self.refused_origins = 0    # websockets closed for a foreign Origin
        self._texts_sent: list[tuple[str, str]] = []   # netem text posted (direction, text)
        self.netem_feedback = dm.NetemTextFeedback()
        self._look: dict[str, tuple[str, str]] = {}   # the arms' drawn condition
        self._gizmo_target_from_master: list[float] | None = None

        try:
            self.server = viser.ViserServer(host=host, port=port, verbose=verbose)
        except OSError as exc:
            raise UserError(f"cannot serve the dashboard on {host}:{port}: {exc}") from None
        self.server.gui.configure_theme(control_width="large", show_share_button=False,
                                        titlebar_content=None)
        self._guard_connections()
        # docked, the panel takes its own column and the scene the free area beside it (floating,
        # it covered the slave in windows narrower than ~1,200 px)
        self.server.gui.main_panel.dock_right()
        self._build_scene()
        self._build_gui()
        self._subs = []
        for topic, key in (("master", keys.master_telemetry), ("slave", keys.slave_telemetry),
                           ("netem", keys.netem_stats)):
            self._subs.append(session.declare_subscriber(key, self._store(topic)))
        self._alive = declare_alive(session, keys, "dashboard")
        self.server.on_client_connect(self._on_viewer_connect)
        self.server.on_client_disconnect(self._on_viewer_disconnect)

    @property
    def url(self) -> str:
        host = self.server.get_host()
        host = "127.0.0.1" if host in ("0.0.0.0", "") else host
        base = f"http://{host}:{self.server.get_port()}"
        if self.token is not None:  # the client opens its websocket on /<token>
            return f"{base}/?websocket=ws://{host}:{self.server.get_port()}/{self.token}"
        return base

    def _log_refusal(self, n: int, text: str) -> None:
        if n <= REFUSALS_LOGGED or n % 100 == 0:
            print(f"bilateral dashboard: {text} ({n} so far)", flush=True)

    def _guard_connections(self) -> None:
        """Check each websocket as it opens, at viser's connection layer (its ``process_request``
        is its HTTP server, so the check is its connect callback, awaited before the
        connection gets or sends a message): a foreign Origin is closed; a path with the token
        makes the client a controller. And let only controllers' messages reach the shared
        GUI and scene. Without these hooks (another viser) the dashboard refuses to start."""
        ws = getattr(self.server, "_websock_server", None)
        needed = ("on_client_connect", "on_client_disconnect", "_live_connections",
                  "_handle_incoming_message", "_incoming_handlers")
        if ws is None or not all(hasattr(ws, a) for a in needed):
            self.server.stop()
            raise UserError("this viser has no connection hooks the dashboard's access control needs")
        port = self.server.get_port()

        async def on_connect(conn) -> None:
            c = ws._live_connections.get(conn.client_id)
            request = getattr(c, "request", None)
            headers = getattr(request, "headers", None)
            origin = headers.get("Origin") if headers is not None else None
            host = headers.get("Host") if headers is not None else None
            if headers is None or not origin_allowed(origin, host, self._bind_host, port):
                self.refused_origins += 1
                self._log_refusal(self.refused_origins, f"refused a websocket from origin {origin!r} "
                                  f"(not this dashboard's page)")
                async def nothing(client_id, message) -> None:
                    return None

                # frames it sent before the close are still read: they reach nothing, not
                # even its own camera handler (viser would make it a client)
                conn._handle_incoming_message = nothing
                if c is not None:
                    await c.close(1008, "origin not allowed")
                return
            path = (getattr(request, "path", None) or "").split("?", 1)[0]
            self._ws_paths[conn.client_id] = path
            self._conns[conn.client_id] = conn
            if control_allowed(self.token, path):
                self._controllers.add(conn.client_id)

        def on_disconnect(conn) -> None:
            self._controllers.discard(conn.client_id)
            self._conns.pop(conn.client_id, None)
            self._ws_paths.pop(conn.client_id, None)

        ws.on_client_connect(on_connect)
        ws.on_client_disconnect(on_disconnect)
        deliver = ws._handle_incoming_message

        async def guarded(client_id, message) -> None:
            if client_id in self._controllers:
                await deliver(client_id, message)
            else:
                self._drop(ws, client_id, message)

        ws._handle_incoming_message = guarded

    def _drop(self, ws, client_id: int, message) -> None:
        """A message of a client without control, kept from the shared GUI and scene (its
        own widgets, its camera, are handled per client and never come here). Counted when
        it would have acted on something shared; a moved widget is put back in its page."""
        from viser import _messages

        if type(message) not in ws._incoming_handlers:
            return
        uuid = getattr(message, "uuid", None)
        shared = self.server.gui._gui_input_handle_from_uuid
        if uuid is not None and uuid not in shared:
            return  # one of the client's own widgets: its own GuiApi handles it
        if getattr(message, "owner", "") not in ("", None):
            return  # one of the client's own scene nodes
        self.refused_controls += 1
        self._log_refusal(self.refused_controls, "ignored a control from a client without the token")
        if isinstance(message, _messages.GuiUpdateMessage) and uuid in shared:
            impl = shared[uuid]._impl
            back = {k: getattr(impl, k) for k in message.updates if hasattr(impl, k)}
            conn = self._conns.get(client_id)
            if back and not impl.is_button and conn is not None:
                conn.queue_message(_messages.GuiUpdateMessage(uuid, back))

    def controls(self, client_id: int) -> bool:
        """Does this client control (it opened the URL with the token)?"""
        return client_id in self._controllers

    def _refuse(self, event) -> bool:
        """True for events this dashboard must not act on: its own server-side assignments,
        and controls from a client that may not control (counted). The message layer keeps
        those from the callbacks already; this is the second lock."""
        if event.client is None:
            return True
        if self.controls(event.client.client_id):
            return False
        self.refused_controls += 1
        return True

    # ------------------------------------------------------------------ zenoh side

    def _store(self, topic: str):
        inbox = self.inbox

        def on_sample(sample) -> None:  # zenoh thread: store only
            inbox.put(topic, sample.payload.to_bytes(), time.monotonic())

        return on_sample

    def _post(self, what: str, key: str, payload: bytes) -> None:
        from common.runtime.commands import put_command   # tagged with $BILATERAL_KEY, as every command

        try:
            put_command(self.session, key, payload)
            self.posted[what] += 1
        except Exception:  # a closed session while shutting down: count, never raise into viser
            self.post_errors += 1

    def post_netem(self, direction: str, settings: dict[str, float]) -> None:
        self._post("netem_config", self.keys.netem_config, dm.netem_config_message(direction, settings))

    def post_operator(self, mode: str, target=None) -> None:
        self._post("operator", self.keys.master_operator, dm.operator_message(
            mode, target, self.gui_stiffness.value, self.gui_damping.value))

    def post_reset(self) -> None:
        key = getattr(self.keys, "control", f"bilateral/{self.keys.session}/control")
        self._post("control", key, dm.reset_message())

    # ------------------------------------------------------------------ scene

    def _build_scene(self) -> None:
        """Both arms in five batched nodes (links, joints, end-effector and reference frames,
        reference spheres, trails), so a frame is a handful of update messages, not one per
        joint; the lights set before any client renders (no environment map: viser shows the
        canvas at 5 % opacity until one has loaded, seconds in a software-rendered tab)."""
        sc = self.server.scene
        sc.set_up_direction("+y")
        sc.configure_environment_map(hdri=None)
        sc.add_light_ambient("/lights/ambient", intensity=1.2)
        # both arms (bases at +-3.5 m, reach 4.6 m) in view in the free area beside the docked panel
        self.server.initial_camera.position = (0.0, -0.6, 16.0)
        self.server.initial_camera.look_at = (0.0, -0.6, 0.0)
        sc.add_grid("/grid", width=18.0, height=11.0, plane="xy", position=(0.0, -0.5, -0.3),
                    cell_size=0.5, section_size=1.0, shadow_opacity=0.0)
        self.arm_labels: dict[str, Any] = {}
        self._arm: dict[str, tuple | None] = {side: None for side in dm.SIDES}
        self._arms_drawn: tuple = (None,) * len(dm.SIDES)
        for side in dm.SIDES:
            off = np.asarray(BASE_OFFSET[side])
            sc.add_box(f"/{side}/base", dimensions=(0.5, 0.3, 0.3), color=(90, 90, 90), position=tuple(off))
            self.arm_labels[side] = sc.add_label(f"/{side}/label", side, position=tuple(off + (-0.3, 0.55, 0.0)))
        n_side = len(dm.SIDES)
        zero_pose = dm.joint_positions((0.0, 0.0, 0.0))
        bases = np.array([BASE_OFFSET[side] for side in dm.SIDES], dtype=float)
        self.links = sc.add_line_segments(
            "/arms/links", points=np.concatenate([self._link_points(zero_pose, b) for b in bases]),
            colors=self._side_rows(3, [COLORS[side] for side in dm.SIDES])[:, None, :].repeat(2, axis=1),
            thickness=0.14)
        verts, faces = icosphere()
        self.joints = sc.add_batched_meshes_simple(
            "/arms/joints", verts, faces, batched_wxyzs=np.tile((1.0, 0.0, 0.0, 0.0), (4 * n_side, 1)),
            batched_positions=np.repeat(bases, 4, axis=0), batched_scales=np.tile(JOINT_RADII_M, n_side),
            batched_colors=self._side_rows(4, [COLORS[side] for side in dm.SIDES]), lod="off", cast_shadow=False,
            receive_shadow=False)
        # rows 0..n-1: the end effectors, n..2n-1: the references (scale 0 until a side has one)
        self.frames = sc.add_batched_axes(
            "/arms/frames", batched_wxyzs=np.tile((1.0, 0.0, 0.0, 0.0), (2 * n_side, 1)),
            batched_positions=np.concatenate([bases, bases]), batched_scales=np.zeros(2 * n_side),
            axes_length=EE_AXES_M, axes_radius=0.04)
        self.ref_balls = sc.add_batched_meshes_simple(
            "/arms/ref_balls", verts, faces, batched_wxyzs=np.tile((1.0, 0.0, 0.0, 0.0), (n_side, 1)),
            batched_positions=bases.copy(), batched_scales=np.zeros(n_side),
            batched_colors=linear_u8([light_color(COLORS[side]) for side in dm.SIDES]),
            opacity=REF_OPACITY, lod="off", cast_shadow=False, receive_shadow=False)
        self.trails = sc.add_line_segments(
            "/arms/trails", points=np.concatenate([self._trail_points(b[None, :2] * 0, b) for b in bases]),
            colors=self._side_rows(TRAIL_POINTS - 1, [light_color(COLORS[side]) for side in dm.SIDES]
                                   )[:, None, :].repeat(2, axis=1),
            thickness=0.04, visible=False)
        self._build_key()
        self.gizmo = sc.add_transform_controls(
            "/operator_target", scale=1.2, active_axes=(True, True, False), depth_test=False,
            position=tuple(BASE_OFFSET["master"]), visible=False)
        self.gizmo.on_update(self._on_gizmo)

    def _build_key(self) -> None:
        """The legend of the 3D view, drawn in the scene under the arms with the scene's own
        glyphs: each side's reference sphere and trail colour, a grey arm, the slave's wall
        (shown once the wall is drawn). Static: it costs no update after this."""
        sc = self.server.scene
        x0, light = KEY_X_M, [light_color(COLORS[side]) for side in dm.SIDES]
        self.key_labels: dict[str, Any] = {}
        self.key_nodes: dict[str, list] = {"ref": [], "trail": [], "grey": [], "surface": []}
        for i, (what, text) in enumerate(KEY_ROWS):
            y = KEY_Y_M - i * KEY_ROW_M
            visible = what != "surface"  # shown once a surface is drawn
            self.key_labels[what] = sc.add_label(f"/key/{what}/label", text, position=(x0 + 1.9, y, 0.0),
                                                 anchor="center-left", visible=visible)
            if what == "ref":
                for j, c in enumerate(light):
                    self.key_nodes[what].append(sc.add_icosphere(
                        f"/key/ref/sphere{j}", radius=REF_RADIUS_M, color=c, opacity=REF_OPACITY,
                        cast_shadow=False, position=(x0 + 0.8 * j, y, 0.0)))
            elif what == "trail":
                pts = np.array([[[x0 - 0.3 + 0.8 * j, y, 0.0], [x0 + 0.3 + 0.8 * j, y, 0.0]] for j in range(2)])
                self.key_nodes[what].append(sc.add_line_segments(
                    "/key/trail/lines", points=pts.astype(np.float32),
                    colors=linear_u8(light)[:, None, :].repeat(2, axis=1), thickness=0.04))
            elif what == "grey":
                self.key_nodes[what].append(sc.add_line_segments(
                    "/key/grey/link", points=np.array([[[x0 - 0.3, y, 0.0], [x0 + 1.1, y, 0.0]]], dtype=np.float32),
                    colors=GREY, thickness=0.14))
            else:
                self.key_nodes[what].append(sc.add_line_segments(
                    "/key/surface/line", points=np.array([[[x0 - 0.3, y, 0.0], [x0 + 1.1, y, 0.0]]], dtype=np.float32),
                    colors=WALL_RGB, thickness=0.08, visible=visible))

    @staticmethod
    def _side_rows(per_side: int, values) -> np.ndarray:
        """(per_side * sides, 3) uint8, linear light (``linear_u8``): each side's sRGB colour
        repeated for its rows."""
        return np.repeat(linear_u8(values), per_side, axis=0)

    @staticmethod
    def _link_points(pts2: np.ndarray, off: np.ndarray) -> np.ndarray:
        p = np.column_stack([pts2, np.zeros(len(pts2))]) + off
        return np.stack([p[:-1], p[1:]], axis=1).astype(np.float32)

    @staticmethod
    def _trail_points(xy: np.ndarray, off: np.ndarray) -> np.ndarray:
        if len(xy) >= TRAIL_POINTS:
            xy = xy[-TRAIL_POINTS:]
        else:
            xy = np.vstack([np.repeat(xy[:1], TRAIL_POINTS - len(xy), axis=0), xy])
        p = np.column_stack([xy, np.zeros(len(xy))]) + off
        return np.stack([p[:-1], p[1:]], axis=1).astype(np.float32)

    # ------------------------------------------------------------------ GUI

    def _build_gui(self) -> None:
        import viser.uplot as up

        gui = self.server.gui
        # the elements each browser has of its own (``_on_viewer_connect``) go in at these
        # elements' orders plus a fraction: after them, before the next shared one
        self.gui_title = gui.add_markdown("**bilateral** — master and slave over the emulated network")
        if self.view_only:
            gui.add_markdown("**View only**: served beyond loopback. The controls do nothing here "
                             "(start with `--allow-remote-control` and open the URL it prints).")
        self.gui_status = gui.add_markdown("waiting for telemetry…")
        self.gui_script = gui.add_markdown(dm.script_status(None))
        self.gui_reset = gui.add_button("Reset run", color="red")
        self.gui_reset.on_click(self._on_reset)
        gui.add_markdown(SCENE_KEY)
        tabs = gui.add_tab_group()
        self._plot_args: dict[str, dict] = {}

        self.gui_plots_tab = tabs.add_tab("Plots")
        with self.gui_plots_tab:
            self.gui_axis = gui.add_dropdown("task axis", options=dm.AXES, initial_value="x",
                                             hint="axis of the s, disturbance and force plots")
            gui.add_markdown(f"x axis: {dm.X_LABEL} (s); {dm.SHADE_NOTE}.")
            self.plots = {}
            for spec in dm.PLOTS:
                series = [up.Series(label=f"{dm.X_LABEL} (s)")]
                for s in spec.series:
                    cfg = up.Series(label=s.legend, stroke=CSS.get(s.side, CSS[None]), width=1.5, scale=s.scale)
                    if s.dash:
                        cfg["dash"] = (6.0, 4.0)
                    series.append(cfg)
                # x is relative to now: a fixed range (auto-ranging on a hidden tab, where the
                # chart is 0 px wide, left the axis at 0...1 for good)
                scales = {"x": up.Scale(time=False, auto=False, range=(-self.model.window_s, 0.0)), "y": up.Scale(auto=True)}
                axes = [up.Axis(label=f"{dm.X_LABEL} (s)"), up.Axis(scale="y", label=spec.unit)]
                if spec.y2_label is not None:
                    scales["y2"] = up.Scale(auto=True)
                    axes.append(up.Axis(scale="y2", side=1, label=spec.y2_label, grid={"show": False}))
                if spec.shade is not None:
                    series.append(up.Series(label="stale/safe", scale="shade", stroke="rgba(0, 0, 0, 0)",
                                            fill=SHADE_CSS, width=0, points={"show": False}))
                    scales["shade"] = up.Scale(auto=False, range=(0.0, 1.0))
                empty = tuple(np.zeros(2) for _ in range(len(series)))
                self._plot_args[spec.name] = dict(
                    series=tuple(series), height=190, scales=scales, axes=tuple(axes),
                    legend=up.Legend(show=True, live=False), cursor=up.Cursor(show=False))
                self.plots[spec.name] = gui.add_uplot(
                    data=empty, title=spec.title.format(a="x"), **self._plot_args[spec.name])

        with tabs.add_tab("Link health"):
            self.gui_link = gui.add_markdown("waiting for telemetry…")

        with tabs.add_tab("Network"):
            gui.add_markdown("Emulator settings per direction, applied live through `netem/config` "
                             "(a field changed here is merged onto the relay's current impairment).")
            self.gui_netem: dict[tuple[str, str], Any] = {}
            self.gui_netem_feedback: dict[str, Any] = {}
            for d in dm.DIRECTIONS:
                title = "master → slave (m2s)" if d == "m2s" else "slave → master (s2m)"
                with gui.add_folder(title):
                    for f, (lo, hi, step) in dm.IMPAIRMENT_FIELDS.items():
                        h = gui.add_slider(f"{d} {f.replace('_', ' ')}", min=lo, max=hi, step=step,
                                           initial_value=lo)
                        h.on_update(self._on_netem_slider(d, f))
                        self.gui_netem[(d, f)] = h
                    txt = gui.add_text(f"{d} netem text", initial_value="",
                                       hint="tc-netem syntax, e.g. 'delay 100ms 10ms loss 1%'")
                    btn = gui.add_button(f"apply {d} netem text")
                    btn.on_click(self._on_netem_text(d, txt))
                    self.gui_netem_feedback[d] = gui.add_markdown(f"{d} netem text: nothing sent yet")
            self.gui_relay = gui.add_markdown("relay: waiting for stats…")

        self.gui_operator_tab = tabs.add_tab("Operator")
        with self.gui_operator_tab:
            gui.add_markdown("**script**: the master's scripted force profile; **pause**: no operator "
                             "force; **drag**: a virtual spring pulls the master's end effector toward "
                             "the gizmo (move it in the 3D view) or the target below.")
            self.gui_mode = gui.add_dropdown("operator mode", options=dm.OPERATOR_MODES, initial_value="script",
                                             hint="follows the master's mode (its telemetry), also after a reset")
            self.gui_mode.on_update(self._on_mode)
            self.gui_script_op = gui.add_markdown(dm.script_status(None))
            self.gui_stiffness = gui.add_number("stiffness N/m", initial_value=200.0, min=0.0, max=5000.0, step=10.0)
            self.gui_damping = gui.add_number("damping N s/m", initial_value=20.0, min=0.0, max=500.0, step=1.0)
            # the target inputs are each browser's own (``_on_viewer_connect``), after this note
            self.gui_target_note = gui.add_markdown(
                "Drag target in the master's frame (its base at the origin, x right, y up; phi "
                "the end effector's angle from +x), this browser's own. Filled from the master's "
                "pose, it follows the gizmo in drag mode.")
            send = gui.add_button("send target (drag)")
            send.on_click(self._on_send_target)
            self.gui_operator = gui.add_markdown("operator: nothing sent yet")

    # ------------------------------------------------------------------ GUI callbacks (post only)

    def _on_viewer_connect(self, client) -> None:
        """A browser's own elements: a note if it may not control, its pause button and
        text, its target inputs (prefilled by the render thread). Client-scoped in viser:
        they exist in that page only, and what it does with them reaches no other."""
        if client.client_id not in self._conns:
            return  # refused at connect (or already gone)
        gui = client.gui
        control = self.controls(client.client_id)
        if not control and not self.view_only:
            gui.add_markdown("**View only in this browser**: it did not open the dashboard's URL with "
                             "its token (the one `bilateral dashboard` or `bilateral demo` prints). "
                             "The controls do nothing here.", order=self.gui_title.order + 0.5)
        pause = gui.add_button("Pause plots (this browser)", order=self.gui_script.order + 0.5)
        paused_text = gui.add_markdown("plots: live (Pause holds them in this browser only)",
                                       order=self.gui_reset.order + 0.5)
        targets = []
        with self.gui_operator_tab:
            for i, a in enumerate(dm.AXES):
                targets.append(gui.add_number(f"target {a} ({TARGET_UNITS[a]})", initial_value=0.0, step=0.001,
                                              order=self.gui_target_note.order + 0.1 * (i + 1)))
        viewer = Viewer(client=client, control=control, targets=targets, pause=pause, paused_text=paused_text)
        pause.on_click(lambda _event: self._toggle_pause(viewer))
        for h in targets:
            h.on_update(lambda _event: self._on_target_input(viewer))
        with self._lock:
            if client.client_id in self._conns:  # not gone while its elements were made
                self._viewers[client.client_id] = viewer

    def _on_viewer_disconnect(self, client) -> None:
        with self._lock:
            self._viewers.pop(client.client_id, None)

    def viewer(self, client_id: int) -> Viewer | None:
        with self._lock:
            return self._viewers.get(client_id)

    def _toggle_pause(self, viewer: Viewer) -> None:
        """Pause or resume the plots in one browser: a frozen copy of each plot, in its page
        only, where the shared plot is hidden (the shared ones keep moving for the others)."""
        with self._pause_lock:  # two quick clicks (viser's thread pool): one after the other
            self._toggle_pause_locked(viewer)

    def _toggle_pause_locked(self, viewer: Viewer) -> None:
        from viser import _messages

        conn = viewer.client._websock_connection
        with self._lock:
            viewer.paused = not viewer.paused
            paused = viewer.paused
        if paused:
            with self.gui_plots_tab:
                for name, h in self.plots.items():
                    viewer.frozen.append(viewer.client.gui.add_uplot(
                        data=h.data, title=h.title, order=h.order + 0.5, **self._plot_args[name]))
            for h in self.plots.values():
                conn.queue_message(_messages.GuiUpdateMessage(h._impl.uuid, {"visible": False}))
            viewer.pause.label = "Resume plots (this browser)"
            viewer.paused_text.content = "plots: **paused in this browser** (other viewers' plots run on)"
        else:
            for h in self.plots.values():
                conn.queue_message(_messages.GuiUpdateMessage(h._impl.uuid, {"visible": True}))
            frozen, viewer.frozen = viewer.frozen, []
            for h in frozen:
                h.remove()
            viewer.pause.label = "Pause plots (this browser)"
            viewer.paused_text.content = "plots: live (Pause holds them in this browser only)"

    def _on_reset(self, event) -> None:
        if self._refuse(event):
            return
        with self._lock:
            self._reset_pending = True
        self.post_reset()

    def _on_netem_slider(self, direction: str, field: str):
        def cb(event) -> None:
            if self._refuse(event):  # our own sync from the relay's stats, or not allowed
                return
            with self._lock:
                self._touched[(direction, field)] = time.monotonic()
            self.post_netem(direction, {field: float(event.target.value)})
        return cb

    def _on_netem_text(self, direction: str, text_handle):
        def cb(event) -> None:
            if self._refuse(event):
                return
            text = text_handle.value.strip()
            if text:
                with self._lock:
                    self._texts_sent.append((direction, text))  # the render thread awaits the verdict
                self._post("netem_config", self.keys.netem_config, json.dumps({direction: text}).encode())
        return cb

    def _on_mode(self, event) -> None:
        if self._refuse(event):
            return
        with self._lock:
            self._touched[("operator", "mode")] = time.monotonic()
        mode = self.gui_mode.value
        if mode == "drag":
            with self._lock:
                self._gizmo_to_master = True  # the render thread puts the gizmo on the tip first
            m = self.model.arm("master")
            target = [float(v) for v in m[1]] if m is not None else self._target_from_inputs(event.client.client_id)
            if target is None:
                return
            self.post_operator("drag", target)
        else:
            self.post_operator(mode)

    def _on_target_input(self, viewer: Viewer) -> None:
        with self._lock:
            viewer.touched_target = time.monotonic()

    def _target_from_inputs(self, client_id: int) -> list[float] | None:
        """The target in this browser's own inputs (None: no such browser)."""
        viewer = self.viewer(client_id)
        return None if viewer is None else [float(h.value) for h in viewer.targets]

    def _on_send_target(self, event) -> None:
        if self._refuse(event):
            return
        target = self._target_from_inputs(event.client.client_id)
        if target is None:
            return
        with self._lock:
            self._gizmo_target = target  # the render thread shows "drag" and moves the gizmo there
        self.post_operator("drag", target)

    def _on_gizmo(self, event) -> None:
        if self._refuse(event):
            return
        target = dm.target_from_gizmo(self.gizmo.position, self.gizmo.wxyz, BASE_OFFSET["master"])
        self.post_operator("drag", target)

    # ------------------------------------------------------------------ render thread

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="dashboard-render", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                self.tick()
            except Exception as exc:  # keep serving; a viewer must not die of one bad frame
                print(f"bilateral dashboard: render error: {exc!r}", flush=True)
            next_t += self.period_s
            delay = next_t - time.monotonic()
            if delay < -self.period_s:  # fell behind: skip, do not burst
                next_t = time.monotonic()
                delay = 0.0
            self._stop.wait(max(0.0, delay))

    def tick_stats(self) -> dict:
        """Ticks so far; p50/p99/max of a tick's wall time and p50/p99 of its thread CPU time
        (ms, the last 256 ticks): wall minus CPU is time the thread waited for a core."""
        _, v = self._tick_ms.arrays()
        if not len(v):
            return {"ticks": self.ticks}
        wall, cpu = v[:, 0], v[:, 1]
        return {"ticks": self.ticks, "p50_ms": float(np.percentile(wall, 50)),
                "p99_ms": float(np.percentile(wall, 99)), "max_ms": float(wall.max()),
                "cpu_p50_ms": float(np.percentile(cpu, 50)), "cpu_p99_ms": float(np.percentile(cpu, 99))}

    def tick(self, now: float | None = None) -> None:
        """One frame: drain, sample, and send what changed in one atomic batch."""
        t_start, c_start = time.perf_counter(), time.thread_time()
        now = time.monotonic() if now is None else now
        with self._lock:
            texts, self._texts_sent = self._texts_sent, []
        for d, text in texts:  # before this tick's stats: the counters as they were when it was sent
            self.netem_feedback.sent(d, text, self.model.netem, now)
        self.model.ingest_all(self.inbox.drain())
        self.netem_feedback.update(self.model.netem, now)
        with self._lock:
            reset, self._reset_pending = self._reset_pending, False
            to_master, self._gizmo_to_master = self._gizmo_to_master, False
            gizmo_target, self._gizmo_target = self._gizmo_target, None
        if gizmo_target is not None and self.gui_mode.value != "drag":
            self.gui_mode.value = "drag"  # server-side: its callback sees client None and posts nothing
        if reset:
            self.model.clear()
        self._follow_master_mode(now)
        self.model.sample(now)
        # nobody looks: no scene and no plots (most of a tick's cost); the model keeps sampling,
        # so the first browser gets the plots' history, and its first tick sends what changed
        watched = self._watched()
        if not watched:
            self.unwatched_ticks += 1
        with self.server.atomic():
            if watched:  # a paused browser shows its frozen copy; the shared plots run on
                self._update_scene(now, to_master, gizmo_target)
                self._update_plots(now)
            # the markdown blocks on ticks of their own: no tick does both
            if now - self._last_status >= STATUS_EVERY_S:
                self._last_status = now
                self._update_text(now)
            elif now - self._last_link >= LINK_EVERY_S:
                self._last_link = now
                self._update_link(now)
        self.ticks += 1
        self._tick_ms.append(now, [(time.perf_counter() - t_start) * 1e3, (time.thread_time() - c_start) * 1e3])

    def _watched(self) -> bool:
        """A browser is connected (viser's client handles)."""
        return bool(self.server.get_clients())

    def _held(self, what: str, now: float, hold_s: float) -> bool:
        with self._lock:
            return now - self._touched.get(("operator", what), -1e9) < hold_s

    def _follow_master_mode(self, now: float) -> None:
        """The mode dropdown shows the master's real mode (its telemetry), e.g. script again
        after a reset; not while the user has just chosen one (the master has yet to echo it).

        It follows a change of the master's mode, or a difference that has lasted MODE_HOLD_S
        (a choice the master never took), not a difference just seen: viser sets a picked
        value before it calls ``_on_mode``, and following then would overwrite the user's pick
        before its hold starts, and ``_on_mode`` would post the master's old mode."""
        op = dm.operator_of(self.model.latest["master"])
        if op is None:
            return
        changed, self._master_mode = op["mode"] != self._master_mode, op["mode"]
        if op["mode"] == self.gui_mode.value:
            self._mode_differs_since = None
            return
        if self._mode_differs_since is None:
            self._mode_differs_since = now
        if self._held("mode", now, MODE_HOLD_S) or not (changed or now - self._mode_differs_since >= MODE_HOLD_S):
            return
        self._mode_differs_since = None
        if op["mode"] == "drag" and op["target"] is not None:
            self._gizmo_target_from_master = op["target"]
        self.gui_mode.value = op["mode"]  # server-side: its callback sees client None and posts nothing

    def _update_look(self, side: str, now: float) -> bool:
        """Grey a stale or safe arm; its label says which. True when the look changed."""
        cond = self.model.condition(side, now)
        look = "grey" if cond in ("stale", "safe") else "colour"
        if self._look.get(side) == (look, cond):
            return False
        self._look[side] = (look, cond)
        text = side if cond in ("ok", "waiting") else f"{side} ({'STALE' if cond == 'stale' else 'SAFE'})"
        if self.arm_labels[side].text != text:
            self.arm_labels[side].text = text
        return True

    def _arm_colors(self) -> list[tuple[int, int, int]]:
        return [GREY if self._look.get(side, ("colour",))[0] == "grey" else COLORS[side] for side in dm.SIDES]

    def _update_scene(self, now: float, gizmo_to_master: bool, gizmo_target) -> None:
        """The arms' batched nodes, each sent only when it moved (POS_TOL_M, QUAT_TOL) or its
        colour changed; the trails at every other tick."""
        send = self.sender
        if not getattr(self, "_wall_drawn", False):
            seg = dm.surface_segment(self.model.latest["slave"])
            if seg is not None:  # the slave's surface, drawn once in its frame, and its key row
                off = np.asarray(BASE_OFFSET["slave"])
                self.server.scene.add_line_segments(
                    "/slave/wall", points=self._link_points(seg, off), colors=WALL_RGB, thickness=0.08)
                self.key_labels["surface"].visible = True
                for h in self.key_nodes["surface"]:
                    h.visible = True
                self._wall_drawn = True
        looks = False
        for side in dm.SIDES:
            arm = self.model.arm(side)
            if arm is not None:
                self._arm[side] = arm
                looks |= self._update_look(side, now)
        if looks:
            colors = self._arm_colors()
            send.set(self.links, "colors", self._side_rows(3, colors)[:, None, :].repeat(2, axis=1))
            send.set(self.joints, "batched_colors", self._side_rows(4, colors))
        arms = tuple(self._arm[side] for side in dm.SIDES)
        moved = any(a is not b for a, b in zip(arms, self._arms_drawn))  # a new message
        self._arms_drawn = arms
        if moved:
            n = len(dm.SIDES)
            links = np.zeros((3 * n, 2, 3), dtype=np.float32)
            joints = np.zeros((4 * n, 3), dtype=np.float32)
            fpos, fwxyz = np.zeros((2 * n, 3), dtype=np.float32), np.zeros((2 * n, 4), dtype=np.float32)
            fscale, bscale = np.zeros(2 * n, dtype=np.float32), np.zeros(n, dtype=np.float32)
            for k, side in enumerate(dm.SIDES):
                off = BASE_OFFSET[side]
                arm = self._arm[side]
                j = joints[4 * k:4 * k + 4]
                j[:] = off                     # not heard from yet: folded at its base, no frames
                fpos[k] = fpos[n + k] = off
                fwxyz[k, 0] = fwxyz[n + k, 0] = 1.0
                if arm is not None:
                    pts, pose, x_d = arm
                    j[:, :2] += pts
                    fpos[k, :2] += pose[:2]
                    fwxyz[k, 0], fwxyz[k, 3] = math.cos(pose[2] / 2.0), math.sin(pose[2] / 2.0)
                    fscale[k] = 1.0
                    if x_d is not None:
                        fpos[n + k, :2] += x_d[:2]
                        fwxyz[n + k, 0], fwxyz[n + k, 3] = math.cos(x_d[2] / 2.0), math.sin(x_d[2] / 2.0)
                        fscale[n + k], bscale[k] = REF_AXES_M / EE_AXES_M, REF_RADIUS_M
                links[3 * k:3 * k + 3, 0], links[3 * k:3 * k + 3, 1] = j[:-1], j[1:]
            send.set(self.links, "points", links, POS_TOL_M)
            send.set(self.joints, "batched_positions", joints, POS_TOL_M)
            send.set(self.frames, "batched_positions", fpos, POS_TOL_M)
            send.set(self.frames, "batched_wxyzs", fwxyz, QUAT_TOL)
            send.set(self.frames, "batched_scales", fscale)
            send.set(self.ref_balls, "batched_positions", fpos[n:], POS_TOL_M)
            send.set(self.ref_balls, "batched_scales", bscale)
        if self.ticks % 2 == 0:  # trails at half the tick rate (they lag the tip by <= 1 tick)
            trails, any_trail = [], False
            for side in dm.SIDES:
                off = np.asarray(BASE_OFFSET[side])
                trail = self.model.trail(side, now)
                any_trail |= len(trail) >= 2
                trails.append(self._trail_points(trail if len(trail) else np.zeros((1, 2)), off))
            if any_trail:
                send.set(self.trails, "points", np.concatenate(trails), POS_TOL_M)
                if not self.trails.visible:
                    self.trails.visible = True
        drag = self.gui_mode.value == "drag"
        if gizmo_target is None and self._gizmo_target_from_master is not None:
            gizmo_target, self._gizmo_target_from_master = self._gizmo_target_from_master, None
        if drag and (gizmo_to_master or gizmo_target is not None):
            m = self.model.arm("master")
            target = gizmo_target if gizmo_target is not None else (m[1] if m is not None else None)
            if target is not None:
                pos, wxyz = dm.gizmo_from_target(target, BASE_OFFSET["master"])
                self.gizmo.position = pos
                self.gizmo.wxyz = wxyz
        if self.gizmo.visible != drag:
            self.gizmo.visible = drag

    def _plot_due(self, index: int, spec) -> bool:
        """Plots are spread over the ticks: each at --plot-hz (the delay timelines, which move
        slowly, at half that), a share of them each tick rather than all on one."""
        period = self.plot_every * (2 if spec.name.startswith("delay_") else 1)
        return (self.ticks - index) % period == 0

    def _update_plots(self, now: float) -> None:
        due = [spec for i, spec in enumerate(dm.PLOTS) if self._plot_due(i, spec)]
        if not due:
            return
        window = self.model.plot_window(now)
        t = window[0]
        if len(t) < 2:
            return
        axis = self.gui_axis.value
        shown = (len(t), float(t[0]), float(t[-1]), now, axis)  # what a plot drawn now would show
        for spec in due:
            if self._plot_sent.get(spec.name) == shown:  # nothing new since it was sent
                continue
            h = self.plots[spec.name]
            h.data = self.model.plot(spec, now, axis, window)
            self._plot_sent[spec.name] = shown
            title = spec.title.format(a=axis)
            if h.title != title:
                h.title = title

    def _update_text(self, now: float) -> None:
        st = self.tick_stats()
        self.gui_status.content = dm.status_markdown(self.model, now, st.get("p50_ms"))
        master = self.model.latest["master"]
        script = dm.script_status(master)
        for h in (self.gui_script, self.gui_script_op):
            if h.content != script:
                h.content = script
        operator = f"operator: mode **{self.gui_mode.value}**, {self.posted['operator']} messages sent"
        if self.gui_operator.content != operator:
            self.gui_operator.content = operator
        # each browser's target inputs, written when the master's (mode, target) changes (the
        # gizmo moves the target), not continuously: a user typing a target in script mode
        # keeps what they type, and what one browser types is in that browser only
        op = dm.operator_of(master)
        key = None if op is None else (op["mode"], None if op["target"] is None else tuple(op["target"]))
        with self._lock:
            due = [v for v in self._viewers.values()
                   if key != v.prefill_key and now - v.touched_target >= TARGET_HOLD_S]
        target = dm.target_prefill(master) if due else None
        if target is not None:
            for viewer in due:
                viewer.prefill_key = key
                for h, v in zip(viewer.targets, target):
                    v = round(float(v), 3)
                    if abs(h.value - v) > 5e-4:
                        h.value = v  # server-side: no callback
        for d, h in self.gui_netem_feedback.items():
            text = f"{d} netem text: " + self.netem_feedback.status.get(d, "nothing sent yet")
            if h.content != text:
                h.content = text

    def _update_link(self, now: float) -> None:
        """The link health table, the relay's settings line and the sliders synced to them."""
        link = dm.link_health_markdown(self.model, now)
        if self.gui_link.content != link:
            self.gui_link.content = link
        net = self.model.netem
        if net is not None:
            parts = []
            for d in dm.DIRECTIONS:
                parts.append(f"{d}: `{(net.get(d) or {}).get('netem') or '–'}`")
                current = dm.impairment_of(net, d)
                for f, v in current.items():
                    h = self.gui_netem[(d, f)]
                    held = now - self._touched.get((d, f), -1e9) < SLIDER_SYNC_HOLD_S
                    lo, hi, _ = dm.IMPAIRMENT_FIELDS[f]
                    v = min(max(v, lo), hi)
                    if not held and abs(h.value - v) > 1e-9:
                        h.value = v  # fires callbacks with client None: ignored
            relay = "relay now: " + " · ".join(parts)
            if self.gui_relay.content != relay:
                self.gui_relay.content = relay

    # ------------------------------------------------------------------ shutdown

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass
        self._subs = []
        try:
            self._alive.undeclare()
        except Exception:
            pass
        self.server.stop()


def run(args: argparse.Namespace) -> int:
    # The processes' default loopback scheme (common.runtime.endpoints): the dashboard listens on
    # base+3 and dials master, slave and netem, so all four find each other with no flags.
    from common.runtime.endpoints import zenoh_config_for

    cfg = zenoh_config_for("dashboard", args, None)
    keys = Keys.for_config(cfg)
    from common.runtime import commands
    from common.runtime.auth import find_key
    from common.runtime.loop import RealtimeConfig

    if getattr(args, "insecure", False):
        commands.set_default_key(None)
    else:  # --key-file, then $BILATERAL_KEY (bilateral demo's), then the default key file
        key, where = find_key(RealtimeConfig(key_file=getattr(args, "key_file", None) or ""))
        commands.set_default_key(key)
        print(f"bilateral dashboard: commands tagged with the key from {where}" if key else
              "bilateral dashboard: no key found: commands go untagged (sides with a key drop them; "
              "`bilateral keygen`, --key-file, or --insecure to say so)", flush=True)
    session = open_session(cfg)
    try:
        # a token `bilateral demo` chose (so it can print the URL), taken out of the
        # environment so nothing this process starts inherits it
        token = os.environ.pop(TOKEN_ENV, None) or None
        dash = Dashboard(session, keys, host=args.host, port=args.port, rate_hz=args.rate_hz,
                         plot_hz=args.plot_hz, window_s=args.window_s,
                         allow_remote_control=args.allow_remote_control, token=token)
        dash.start()
        # the one line that shows the token: whoever opens this URL controls
        print(f"bilateral dashboard: {dash.url}  (session {keys.session}; {cfg.describe()})", flush=True)
        if dash.view_only:
            print(f"bilateral dashboard: served on {args.host}, beyond loopback: view-only "
                  f"(--allow-remote-control to let the printed URL's holder control)", flush=True)
        else:
            print("bilateral dashboard: only a browser that opens the URL above (with its token) "
                  "controls; others view", flush=True)
        stop = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                signal.signal(sig, lambda *_: stop.set())
            except ValueError:  # not the main thread (tests)
                pass
        stop.wait(args.duration_s)
        st = dash.tick_stats()
        dash.close()
        if "p50_ms" in st:
            print(f"bilateral dashboard: {st['ticks']} ticks, tick p50 {st['p50_ms']:.2f} ms, "
                  f"p99 {st['p99_ms']:.2f} ms (its CPU time p50 {st['cpu_p50_ms']:.2f} ms, "
                  f"p99 {st['cpu_p99_ms']:.2f} ms)", flush=True)
    finally:
        session.close()
    return 0
