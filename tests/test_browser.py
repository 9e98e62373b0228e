"""The dashboard in headless Debian Chromium (Playwright): it loads and connects, draws the
arms and the plots, keeps them moving, and its controls reach the relay and the master.

Fake peers (``common.dashboard.fake``) stand in for the relay and the master in most
tests; ``test_end_to_end_with_real_relay_and_master`` runs the real ``bilateral netem``
and ``bilateral master`` processes. Screenshots go to the pytest tmp dir and are copied
to ``$BILATERAL_ARTIFACTS`` (default ``out/artifacts/``).

Without /usr/bin/chromium the tests skip, except under CI (``CI=true``), where they fail.
Measured here: ``get_by_label`` finds viser number inputs but not text inputs or the number
box beside a slider, so those are found through their label's row; the 3D canvas is
not in the DOM, so it is compared as element screenshots over time.
"""
from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from common.dashboard import model as dm

pytestmark = pytest.mark.browser

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
IN_CI = os.environ.get("CI", "").lower() == "true"


def _require(ok: bool, reason: str) -> None:
    if ok:
        return
    if IN_CI:
        pytest.fail(f"{reason} (CI=true: browser tests must run in CI)")
    pytest.skip(reason)


def _artifact(src: Path) -> Path:
    dest_dir = Path(os.environ.get("BILATERAL_ARTIFACTS") or ROOT / "out" / "artifacts")
    dest_dir.mkdir(parents=True, exist_ok=True)
    dest = dest_dir / src.name
    shutil.copyfile(src, dest)
    return dest


def _wait(cond, timeout_s: float = 10.0, step_s: float = 0.1):
    end = time.monotonic() + timeout_s
    while True:
        value = cond()
        if value or time.monotonic() > end:
            return value
        time.sleep(step_s)


def _pixels(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)


def _changed(a: np.ndarray, b: np.ndarray) -> bool:
    """Do two screenshots of an element differ? (layout may shift its size by a pixel)"""
    h, w = min(a.shape[0], b.shape[0]), min(a.shape[1], b.shape[1])
    return bool(np.abs(a[:h, :w] - b[:h, :w]).max() > 0)


def _shot(page, locator) -> np.ndarray:
    """Pixels of an element's box (a clip of the page: no waiting for the element to settle)."""
    box = locator.bounding_box()
    return _pixels(page.screenshot(clip=box))


VIEW_CELL = 8  # px: the 3D view's mask is found on this grid


def _scene_view(page) -> tuple[np.ndarray, np.ndarray]:
    """The page's pixels and a mask of the 3D view alone: where a canvas as wide as the
    scene's is the topmost element (the canvas spans the page; the GUI panel, whose plots
    use the arms' colours, and notifications lie over it). Found on a VIEW_CELL grid and
    shrunk by a cell, so no overlay's edge is counted."""
    _scene_canvas(page)
    cells = page.evaluate("""(step) => {
        const cw = document.querySelector('canvas[data-test=scene]').getBoundingClientRect().width;
        const w = Math.floor(window.innerWidth / step), h = Math.floor(window.innerHeight / step);
        const rows = [];
        for (let j = 0; j < h; j++) { let row = '';
            for (let i = 0; i < w; i++) {  // the scene's canvas or the label canvas as wide above it
                const e = document.elementFromPoint(i * step + step / 2, j * step + step / 2);
                row += e && e.tagName === 'CANVAS' && e.getBoundingClientRect().width >= cw ? '1' : '0'; }
            rows.push(row); }
        return rows; }""", VIEW_CELL)
    px = _pixels(page.screenshot())
    grid = np.array([[ch == "1" for ch in row] for row in cells], dtype=bool)
    inner = grid.copy()  # shrink by one cell in each direction
    inner[1:, :] &= grid[:-1, :]
    inner[:-1, :] &= grid[1:, :]
    inner[:, 1:] &= grid[:, :-1]
    inner[:, :-1] &= grid[:, 1:]
    mask = np.zeros(px.shape[:2], dtype=bool)
    big = np.kron(inner, np.ones((VIEW_CELL, VIEW_CELL), dtype=bool))
    h, w = min(mask.shape[0], big.shape[0]), min(mask.shape[1], big.shape[1])
    mask[:h, :w] = big[:h, :w]
    return px, mask


def _colour_count(px: np.ndarray, mask: np.ndarray, rgb) -> int:
    return int(((np.abs(px - rgb).sum(axis=2) < 60) & mask).sum())


# ---------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def chromium():
    _require(Path(CHROMIUM).exists(), f"{CHROMIUM} is missing (apt-get install chromium)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _require(False, "playwright (python) is not installed")
    pytest.importorskip("PIL")
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            yield browser
        finally:
            browser.close()


class Recorder:
    """Keeps the newest decoded JSON of a key (a test-side subscriber)."""

    def __init__(self, session, key):
        self.latest = None
        self.n = 0
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample):
        try:
            msg = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        with self._lock:
            self.latest = msg
            self.n += 1

    def get(self):
        with self._lock:
            return self.latest


@pytest.fixture(scope="module")
def fake_system():
    """Dashboard (in this process, on its own Zenoh peer) + fake relay/master/slave peer."""
    pytest.importorskip("viser")
    pytest.importorskip("zenoh")
    from common.dashboard.app import Dashboard
    from common.dashboard.fake import FakePeers
    from common.runtime.transport import free_tcp_port
    from tests.proc_util import loopback_session_pair

    a, b, keys = loopback_session_pair("browser")
    dash = Dashboard(a, keys, port=free_tcp_port())
    fake = FakePeers(b, keys)
    dash.start()
    fake.start()
    stats = Recorder(b, keys.netem_stats)
    master = Recorder(b, keys.master_telemetry)
    try:
        yield dash, fake, stats, master
    finally:
        fake.close()
        dash.close()
        b.close()
        a.close()


def _open(chromium, url: str):
    page = chromium.new_page(viewport={"width": 1280, "height": 860})
    page.goto(url)
    # 60 s: beside a real relay and master under CI load the page once took longer than 30 s
    page.get_by_text("Connected").wait_for(timeout=60_000)
    return page


@pytest.fixture(scope="module")
def page(chromium, fake_system):
    dash = fake_system[0]
    pg = _open(chromium, dash.url)
    # plots have data and the arms were drawn at least once
    _wait(lambda: _uplot_state(pg) and all(n > 5 for n, *_ in _uplot_state(pg)), 30.0)
    yield pg
    pg.close()


def _uplot_state(page) -> list:
    """[(points, last x, last y of series 1)] of each uPlot chart (viser's testpoints)."""
    return page.evaluate("""() => Object.values((window.__viserTestpoints || {}).uplots || {}).map(
        tp => { const d = tp.chart.data; const n = d[0].length;
                return [n, n ? d[0][n - 1] : null, n ? d[1][n - 1] : null]; })""")


def _scene_canvas(page):
    """The three.js canvas: the largest <canvas> (uPlot charts are canvases too).
    Found in one page call (each Playwright round trip is slow while WebGL renders)."""
    found = page.evaluate("""() => { let best = null, area = 0;
        for (const c of document.querySelectorAll('canvas')) {
            const r = c.getBoundingClientRect();
            if (r.width * r.height > area) { best = c; area = r.width * r.height; } }
        if (best) best.setAttribute('data-test', 'scene'); return !!best; }""")
    assert found, "no canvas on the page"
    return page.locator("canvas[data-test=scene]")


def _row_input(page, label: str):
    """The text box of the GUI row labelled ``label`` (slider number box, text input)."""
    row = page.locator(f'label:text-is("{label}")').locator(
        "xpath=ancestor::div[contains(@class, 'mantine-Flex-root')][1]")
    return row.locator("input:not([type=hidden])").first


def _set_input(loc, value, tries: int = 3) -> None:
    """Type a value into a text or number box (viser sends it as it changes) and check the
    box shows it. On a loaded host a fill now and then lands before the box is ready and
    the box keeps its old value: type it again, as a user would."""
    want = str(value)
    for _ in range(tries):
        loc.fill(want)
        loc.press("Enter")
        if _wait(lambda: _same_text(loc.input_value(), want), 2.0):
            return
    raise AssertionError(f"the box shows {loc.input_value()!r} after {tries} fills of {want!r}")


def _same_text(shown: str, want: str) -> bool:
    try:
        return float(shown) == float(want)
    except ValueError:
        return shown == want


def _open_tab(page, name: str) -> None:
    """Select a dock tab and check that it is selected. A tab opens no page: the click does
    not wait for navigations (in a clean-clone CI run, beside a real master compiling its
    kernels, Playwright's wait for "scheduled navigations" after a click that had landed
    timed out at 30 s)."""
    from playwright.sync_api import expect

    tab = page.get_by_role("tab", name=name, exact=True).first
    tab.click(no_wait_after=True, timeout=60_000)
    expect(tab).to_have_attribute("aria-selected", "true", timeout=30_000)
    page.wait_for_timeout(300)


def _gizmo_shown(page):
    """Whether the page shows the operator gizmo (viser's client scene tree; None: no node)."""
    return page.evaluate("""() => { const n = window.__viserSceneTree.getState()['/operator_target'];
        return n ? n.effectiveVisibility : null; }""")


def _choose(page, label: str, option: str, tries: int = 3) -> None:
    """Pick an option of a viser dropdown (a Mantine Select) and check the page shows it.
    On a loaded host the open list can move between Playwright's check and its click, and
    the click lands on the option next to it (seen: "drag" posted instead of "pause"):
    pick it again, as a user would."""
    box = page.get_by_label(label).first
    for _ in range(tries):
        box.click()
        page.get_by_role("option", name=option, exact=True).click()
        if _wait(lambda: box.input_value() == option, 2.0):
            return
        page.keyboard.press("Escape")
    raise AssertionError(f"{label!r} shows {box.input_value()!r} after {tries} picks of {option!r}")


# ---------------------------------------------------------------------------- tests


def test_page_loads_connects_and_draws_arms_and_plots(page, fake_system, tmp_path):
    dash = fake_system[0]
    assert _wait(lambda: len(dash.server.get_clients()) >= 1)
    canvas = _scene_canvas(page)
    box = canvas.bounding_box()
    assert box["width"] > 600 and box["height"] > 400
    px, view = _scene_view(page)
    assert view.sum() > 0.5 * view.size, view.sum()  # measured 64 % of the page
    assert px[view].std(axis=0).max() > 10, "3D view looks blank (uniform pixels)"
    # the arms, in the 3D view alone: pixels near the master's blue and the slave's orange
    # link colours (measured 670 and 631 with the batched arms, 1,102 and 1,020 before; 0 and 0
    # with the arms hidden)
    blue = _colour_count(px, view, (31, 119, 180))
    orange = _colour_count(px, view, (230, 110, 20))
    print("COLOURS", blue, orange, int(view.sum()))
    assert blue > 500 and orange > 500, (blue, orange)
    state = _uplot_state(page)
    assert len(state) == len(dm.PLOTS) and all(n > 5 for n, *_ in state), state
    shot = tmp_path / "dashboard.png"
    page.screenshot(path=str(shot))
    dest = _artifact(shot)
    print(f"screenshot: {shot} (copied to {dest})")


def test_plots_status_and_scene_change_over_time(page):
    _open_tab(page, "Plots")
    status = page.get_by_text("controllers").first
    before_text = status.inner_text()
    before_plots = _uplot_state(page)
    plot_el = page.locator(".uplot").first
    before_plot_px = _shot(page, plot_el)
    before_scene_px, view = _scene_view(page)
    page.wait_for_timeout(1500)
    after_plots = _uplot_state(page)
    assert after_plots != before_plots, "plot data did not change"
    # the newest sample is always at x = 0 s; the values behind it moved
    assert any(b[2] != a[2] for b, a in zip(before_plots, after_plots))
    assert status.inner_text() != before_text, "status text did not change"
    assert _changed(_shot(page, plot_el), before_plot_px), "plot pixels did not change"
    after_scene_px, view_after = _scene_view(page)
    both = view & view_after
    moved = int(((np.abs(after_scene_px - before_scene_px).max(axis=2) > 0) & both).sum())
    print("SCENE_CHANGED", moved, int(both.sum()))
    # measured 9,937 of 699,392 px in 1.5 s; 0 with the scene updates switched off
    assert moved > 2500, f"scene did not move: {moved} px of the 3D view changed"


def test_pause_freezes_the_plots_and_resume_restarts_them(page):
    _open_tab(page, "Plots")
    page.get_by_role("button", name="Pause plots").click()
    page.get_by_text("plots: paused").wait_for(timeout=5000)
    page.wait_for_timeout(300)
    frozen = _uplot_state(page)
    page.wait_for_timeout(800)
    assert _uplot_state(page) == frozen
    page.get_by_role("button", name="Resume plots").click()
    page.get_by_text("plots: live").wait_for(timeout=5000)
    assert _wait(lambda: _uplot_state(page) != frozen, 5.0)


def test_delay_control_in_the_page_changes_the_relays_reported_delay(page, fake_system):
    dash, fake, stats, _ = fake_system
    _open_tab(page, "Network")
    _set_input(_row_input(page, "m2s delay ms"), 150)
    delay = lambda: ((stats.get() or {}).get("m2s") or {}).get("impairment", {}).get("delay_ms")
    assert _wait(lambda: delay() == 150.0), f"relay reports delay {delay()}"
    assert fake.impairment["s2m"]["delay_ms"] == 0.0                  # only that direction
    _open_tab(page, "Link health")
    page.get_by_text("delay 150ms").first.wait_for(timeout=5000)      # the page shows the relay's view
    _open_tab(page, "Network")
    _set_input(_row_input(page, "s2m loss pct"), 2.5)
    assert _wait(lambda: ((stats.get() or {}).get("s2m") or {}).get("impairment", {}).get("loss_pct") == 2.5)


def test_operator_target_and_mode_move_the_master(page, fake_system):
    dash, fake, _, master = fake_system
    _open_tab(page, "Operator")
    target = (1.5, -2.8, -0.3)
    for axis, v in zip(("x", "y", "phi"), target):
        _set_input(page.get_by_label(f"target {axis}"), v)
    page.get_by_role("button", name="send target (drag)").click()
    chi = lambda: np.array((master.get() or {}).get("chi") or [np.nan] * 3)
    assert _wait(lambda: np.linalg.norm(chi() - target) < 0.05, 10.0), f"master at {chi()}, target {target}"
    assert fake.mode == "drag"
    # the gizmo shows in drag mode, in the page's own scene tree (not the server's flag)
    assert _wait(lambda: _gizmo_shown(page) is True), _gizmo_shown(page)
    _choose(page, "operator mode", "pause")
    assert _wait(lambda: fake.mode == "pause"), (fake.mode_log[-5:], time.monotonic(), dash.gui_mode.value,
                                                 page.get_by_label("operator mode").first.input_value())
    assert _wait(lambda: _gizmo_shown(page) is False), _gizmo_shown(page)
    _choose(page, "operator mode", "script")
    assert _wait(lambda: fake.mode == "script")
    assert _wait(lambda: np.linalg.norm(chi() - target) > 0.2, 5.0)   # the script moves it away


def test_reset_button_posts_reset(page, fake_system):
    _, fake, _, _ = fake_system
    n = fake.control_msgs
    page.get_by_role("button", name="Reset run").click()
    assert _wait(lambda: fake.control_msgs == n + 1)


def test_a_page_without_the_token_is_view_only(chromium, fake_system):
    """Issue 28, 1: every loopback browser controlled. Opened without the printed URL's
    token, the page says it is view-only; its Reset, its delay box and its target send reach
    nothing (the fake relay and master see no message) and the box it typed into goes back
    to the relay's value; the same server still obeys the page with the token."""
    dash, fake, stats, _ = fake_system
    base = dash.url.split("/?", 1)[0]
    assert dash.token and base != dash.url
    pg = _open(chromium, base)
    try:
        pg.get_by_text("View only in this browser").first.wait_for(timeout=10_000)
        n_control, n_modes, refused = fake.control_msgs, len(fake.mode_log), dash.refused_controls
        delay = lambda: ((stats.get() or {}).get("m2s") or {}).get("impairment", {}).get("delay_ms")
        start_delay = delay()
        pg.get_by_role("button", name="Reset run").click()
        _open_tab(pg, "Network")
        box = _row_input(pg, "m2s delay ms")
        box.fill("333")
        box.press("Enter")
        _open_tab(pg, "Operator")
        pg.get_by_role("button", name="send target (drag)").click()
        assert _wait(lambda: dash.refused_controls >= refused + 3, 10.0), dash.refused_controls - refused
        time.sleep(1.0)
        assert fake.control_msgs == n_control and len(fake.mode_log) == n_modes
        assert delay() == start_delay and dash.gui_netem[("m2s", "delay_ms")].value != 333.0
        _open_tab(pg, "Network")
        assert _wait(lambda: _same_text(box.input_value(), str(start_delay)), 5.0), box.input_value()
    finally:
        pg.close()
    assert fake.control_msgs == n_control


# ---------------------------------------------------------------------------- real processes


def _importable(name: str) -> bool:
    import importlib.util

    try:
        return importlib.util.find_spec(name) is not None
    except ModuleNotFoundError:
        return False


def test_end_to_end_with_real_relay_and_master(chromium, tmp_path):
    """`bilateral netem` + `bilateral master` as subprocesses, the dashboard on the same
    default endpoint scheme (--base-port): the page's delay control changes the real
    relay's stats, and the operator target drags the real master."""
    if not (_importable("netem.relay") and _importable("master.process")):
        pytest.skip("netem.relay or master.process is not importable yet (the real processes are not built)")
    pytest.importorskip("viser")
    import argparse

    from common.dashboard.app import Dashboard
    from common.runtime.endpoints import zenoh_config_for
    from common.runtime.transport import Keys, free_port_block, free_tcp_port, open_session

    base = free_port_block(4)  # the four processes' default ports, base .. base + 3
    session = f"e2e{os.getpid()}"
    from common.runtime import commands
    from common.runtime.auth import default_key_path, read_key_file
    from tests.proc_util import key_home

    # the processes find a default key as a user's do; the dashboard here signs its commands with it
    env = dict(key_home(tmp_path), PYTHONPATH=str(ROOT))
    signer_before = commands._default
    commands.set_default_key(read_key_file(default_key_path(env)))
    # long enough for a slow browser: the processes are stopped at the end of the test anyway
    # (a clean-clone CI run took the page past 60 s before the drag, and the master had ended)
    common_args = ["--base-port", str(base), "--session", session, "--duration-s", "240"]
    procs = [subprocess.Popen([sys.executable, "-m", "common.cli", name, *common_args],
                              cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for name in ("netem", "master")]
    args = argparse.Namespace(base_port=base, session=session, mode=None, connect=None, listen=None,
                              zenoh_config=None, multicast_scouting=None, user=None, password=None,
                              users_file=None)
    zs = open_session(zenoh_config_for("dashboard", args, None))
    keys = Keys(session)
    dash = Dashboard(zs, keys, port=free_tcp_port())
    stats = Recorder(zs, keys.netem_stats)
    master = Recorder(zs, keys.master_telemetry)
    sent_ops = []
    ops_sub = zs.declare_subscriber(keys.master_operator, lambda smp: sent_ops.append(smp.payload.to_bytes()))
    dash.start()
    pg = None
    try:
        assert _wait(lambda: stats.get() is not None and master.get() is not None, 30.0), \
            "no stats/telemetry from the real processes"
        pg = _open(chromium, dash.url)
        _open_tab(pg, "Network")
        delay = lambda: ((stats.get() or {}).get("m2s") or {}).get("impairment", {}).get("delay_ms")
        new_delay = 120.0 if delay() != 120.0 else 80.0
        _set_input(_row_input(pg, "m2s delay ms"), new_delay)
        assert _wait(lambda: delay() == new_delay, 10.0), f"relay reports {delay()}, wanted {new_delay}"
        _open_tab(pg, "Operator")
        start = np.array(master.get()["chi"])
        target = start + (0.4, 0.3, 0.0)
        for axis, v in zip(("x", "y", "phi"), target):
            _set_input(pg.get_by_label(f"target {axis}"), round(float(v), 2))  # step 0.01
        pg.get_by_role("button", name="send target (drag)").click()
        op = lambda: master.get().get("operator") or {}
        # the real master took the command (its telemetry echoes the operator state) ...
        assert _wait(lambda: op().get("mode") == "drag" and op().get("target") is not None
                     and np.allclose(op()["target"], np.round(target, 2), atol=1e-6), 10.0), (op(), sent_ops)
        assert op().get("stiffness_npm") == 200.0
        # ... and the spring pulls its end effector toward the target. With no slave running the
        # master holds its start pose (the link's hold state), so it moves part of the way only:
        # ask for 10 cm of progress toward the target.
        chi = lambda: np.array(master.get()["chi"])
        d0 = np.linalg.norm(target[:2] - start[:2])
        assert _wait(lambda: d0 - np.linalg.norm(chi()[:2] - target[:2]) > 0.10, 15.0), \
            f"master {chi()} did not move toward {target} from {start}"
        shot = tmp_path / "dashboard_e2e.png"
        pg.screenshot(path=str(shot))
        _artifact(shot)
    finally:
        commands._default = signer_before
        if pg is not None:
            pg.close()
        ops_sub.undeclare()
        dash.close()
        zs.close()
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                out, _ = p.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                out, _ = p.communicate()
            print(out[-2000:])
