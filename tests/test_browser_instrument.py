"""Issue 20: the dashboard as an instrument for studying delay, in headless Chromium.

Each test is one defect found in use, and fails on the dashboard before the fix: plots stuck
after another tab (2), the mode out of step after a reset (3), target inputs at 0, 0, 0 (4),
no stale/safe cue (5), link health jargon and cumulative figures (6), netem text failing
silently (7), a pause shared without saying so (8; since issue 28 each browser's own), nothing
telling a newcomer the script has ended (9), unlabelled plot axes (10), the panel hiding the
slave in a narrow window (11), a scene washed out for seconds after each load and no key for
the 3D view (12), and the delay timeline. Pixel checks look at the 3D view only, never at the panel. Fixtures
and helpers are those of tests/test_browser.py (fake peers in this process).
"""
from __future__ import annotations

import time

import numpy as np
import pytest

from common.dashboard import model as dm
from tests import test_browser as _browser
from tests.test_browser import (
    _choose,
    _colour_count,
    _open,
    _open_tab,
    _row_input,
    _scene_canvas,
    _scene_view,
    _set_input,
    _shot,
    _wait,
)

# tests/test_browser.py's module fixtures, made this module's by name (imported, the test
# parameters of the same name re-defined the imports: ruff F811)
chromium = _browser.chromium
fake_system = _browser.fake_system

pytestmark = pytest.mark.browser

BLUE, ORANGE = (31, 119, 180), (230, 110, 20)


def _dismiss_notifications(page) -> None:
    """Close viser's "Software WebGL rendering detected" notice: its orange bar lies over the
    3D view and would count as the slave's colour."""
    page.get_by_text("Software WebGL rendering detected").first.wait_for(timeout=10_000)
    page.locator(".mantine-Notification-closeButton").first.click()
    page.get_by_text("Software WebGL rendering detected").first.wait_for(state="hidden", timeout=10_000)


@pytest.fixture(scope="module")
def page(chromium, fake_system):
    pg = _open(chromium, fake_system[0].url)
    _dismiss_notifications(pg)
    _wait(lambda: len(_charts(pg)) == len(dm.PLOTS) and all(c["n"] > 5 for c in _charts(pg)), 30.0)
    yield pg
    pg.close()


def _charts(page) -> list[dict]:
    """Each uPlot chart: title, points, x scale range, width and its last series' newest value."""
    return page.evaluate("""() => Object.values((window.__viserTestpoints || {}).uplots || {}).map(tp => {
        const c = tp.chart, d = c.data, n = d[0].length, last = d[d.length - 1];
        return {title: (c.root.querySelector('.u-title') || {}).textContent || '', n: n,
                xmin: c.scales.x.min, xmax: c.scales.x.max, width: c.width,
                last: n ? last[n - 1] : null, lastmax: n ? Math.max(...last) : null,
                series: d.length}; })""")


def _chart(page, title_start: str) -> dict:
    found = [c for c in _charts(page) if c["title"].startswith(title_start)]
    assert found, [c["title"] for c in _charts(page)]
    return found[0]


def _colour_pixels(px: np.ndarray, rgb) -> int:
    return int((np.abs(px - rgb).sum(axis=2) < 60).sum())


def _select_value(page, label: str) -> str:
    return page.get_by_label(label).first.input_value()


# ---------------------------------------------------------------------------- 2, 10, delay timeline


def test_plots_keep_their_time_axis_after_another_tab(page):
    """Issue 20, 2: back on Plots after ~35 s on another tab, every time axis was stuck at 0...1.
    The cause: viser keeps an auto x range relative to the data, and a range taken while the
    chart is 0 px wide (0...1) stays. Here that race did not always happen in 40 s, so the test
    also checks the cause: no chart's x scale is auto-ranged (x is a fixed -window...0)."""
    autos = page.evaluate("""() => Object.values(window.__viserTestpoints.uplots).map(tp => {
        const a = tp.chart.scales.x.auto; return typeof a === 'function' ? a(tp.chart, false) : a; })""")
    assert autos and not any(autos), autos
    _open_tab(page, "Link health")
    # the charts are 0 px wide meanwhile and still get data: viser kept the x range relative to
    # the data, and uPlot's range at 0 px (0...1) stayed once it was kept
    ranges = []
    for _ in range(8):
        page.wait_for_timeout(5000)
        ranges.append([(c["xmin"], c["xmax"]) for c in _charts(page)])
    assert all(lo is not None and lo < -5 and abs(hi) < 0.5 for r in ranges for lo, hi in r), ranges
    _open_tab(page, "Plots")
    ok = lambda: all(c["width"] > 0 and c["xmin"] is not None and c["xmin"] < -5 and abs(c["xmax"]) < 0.5
                     for c in _charts(page))
    assert _wait(ok, 10.0), [(c["title"][:20], c["xmin"], c["xmax"], c["width"]) for c in _charts(page)]


def test_plot_axes_legends_and_units(page):
    """Issue 20, 10: an x-axis label, dash styles named in the legend, phi on its own axis,
    errors in mm."""
    _open_tab(page, "Plots")
    labels = page.evaluate("""() => Object.values(window.__viserTestpoints.uplots).map(
        tp => tp.chart.axes.map(a => a.label || ''))""")  # drawn on the canvas, not in the DOM
    assert len(labels) == len(dm.PLOTS) and all(a[0] == "seconds before now (s)" for a in labels), labels
    assert sum("rad" in a for a in labels) == 1 and sum("mm" in a for a in labels) == 2, labels
    assert page.get_by_text("y_m (dashed)").count() == 1
    assert page.get_by_text("phi (rad, right)").count() == 1
    assert page.get_by_text("sync error and delayed tracking error (mm)").count() == 1


def test_delay_timeline_shows_configured_measured_and_playout(page, fake_system):
    """Issue 20, beyond: per direction the relay's configured delay, the measured p50 and D."""
    _, fake, stats, _ = fake_system
    _open_tab(page, "Network")
    _set_input(_row_input(page, "m2s delay ms"), 140)
    assert _wait(lambda: fake.impairment["m2s"]["delay_ms"] == 140.0, 10.0)
    _open_tab(page, "Plots")
    # the last series of the m2s timeline before its shading is playout D: fake D = delay + 2.6
    page_d = lambda: page.evaluate("""() => { for (const tp of Object.values(window.__viserTestpoints.uplots)) {
        const c = tp.chart; const t = (c.root.querySelector('.u-title') || {}).textContent || '';
        if (t.startsWith('delay master')) { const d = c.data, n = d[0].length;
            return [d[1][n - 1], d[2][n - 1], d[3][n - 1]]; } } return null; }""")
    assert _wait(lambda: page_d() is not None and np.allclose(page_d(), [140.0, 140.2, 142.6]), 10.0), page_d()
    _open_tab(page, "Network")
    _set_input(_row_input(page, "m2s delay ms"), 0)
    assert _wait(lambda: fake.impairment["m2s"]["delay_ms"] == 0.0, 10.0)


# ---------------------------------------------------------------------------- 3, 4, 9


def test_mode_follows_the_master_after_a_reset(page, fake_system):
    """Issue 20, 3: after Reset the master is back in script mode; the panel said drag."""
    dash, fake, _, _ = fake_system
    _open_tab(page, "Operator")
    _choose(page, "operator mode", "drag")
    assert _wait(lambda: fake.mode == "drag", 10.0)
    assert _wait(lambda: dash.gizmo.visible, 5.0)
    page.get_by_role("button", name="Reset run").click()
    assert _wait(lambda: fake.mode == "script", 10.0)
    assert _wait(lambda: _select_value(page, "operator mode") == "script", 10.0), _select_value(page, "operator mode")
    assert _wait(lambda: not dash.gizmo.visible, 5.0)


def test_target_inputs_prefilled_from_the_master_and_follow_the_gizmo(page, fake_system):
    """Issue 20, 4: the inputs sat at 0, 0, 0 (sending them folds the arm onto its base),
    did not follow the gizmo and had no units."""
    dash, fake, _, master = fake_system

    _open_tab(page, "Operator")
    _choose(page, "operator mode", "pause")
    assert _wait(lambda: fake.mode == "pause", 10.0)
    chi = np.array(master.get()["chi"])
    values = lambda: np.array([float(page.get_by_label(f"target {a}").first.input_value() or "nan")
                               for a in ("x", "y", "phi")])
    assert _wait(lambda: np.allclose(values(), chi, atol=0.01), 10.0), (values(), chi)
    for a, unit in (("x", "m"), ("y", "m"), ("phi", "rad")):
        assert page.get_by_text(f"target {a} ({unit})", exact=True).count() == 1
    # a gizmo drag posts drag targets; the inputs follow what the master took
    target = [1.25, -2.5, 0.2]
    for _ in range(3):
        dash._post("operator", dash.keys.master_operator, dm.operator_message("drag", target))
        time.sleep(0.05)
    assert _wait(lambda: np.allclose(values(), target, atol=1e-3), 10.0), values()
    _choose(page, "operator mode", "script")
    assert _wait(lambda: fake.mode == "script", 10.0), (fake.mode_log[-6:], time.monotonic(), dash.gui_mode.value,
                                                        _select_value(page, "operator mode"))


def test_script_timeline_and_its_end_are_shown(page, fake_system):
    """Issue 20, 9: the script's force ends at 20 s, before a newcomer's page is open, and
    nothing said so."""
    _, fake, _, _ = fake_system
    fake.script_t0 = time.monotonic() - 5.0
    page.get_by_text("script at ").first.wait_for(timeout=10_000)
    fake.script_t0 = time.monotonic() - 30.0
    page.get_by_text("script ended at 20.0 s").first.wait_for(timeout=10_000)
    assert "Reset replays it" in page.get_by_text("script ended at 20.0 s").first.inner_text()


# ---------------------------------------------------------------------------- 5, 6, 7, 8


def test_stale_or_safe_arm_is_grey_in_the_3d_view_and_shaded_in_plots(page, fake_system):
    """Issue 20, 5: a frozen side looked normal; the safe state was one table cell."""
    _, fake, _, _ = fake_system
    _open_tab(page, "Plots")
    canvas = _scene_canvas(page)
    px = _shot(page, canvas)
    assert _colour_pixels(px, BLUE) > 200 and _colour_pixels(px, ORANGE) > 200
    fake.frozen["master"] = True
    try:
        assert _wait(lambda: _colour_pixels(_shot(page, canvas), BLUE) < 20, 10.0), "master not greyed"
        assert _colour_pixels(_shot(page, canvas), ORANGE) > 200
        assert _wait(lambda: _chart(page, "sync error")["lastmax"] == 1.0, 10.0)   # shaded
    finally:
        fake.frozen["master"] = False
    assert _wait(lambda: _colour_pixels(_shot(page, canvas), BLUE) > 200, 10.0), "master not back"
    fake.safe["slave"] = True
    try:
        assert _wait(lambda: _colour_pixels(_shot(page, canvas), ORANGE) < 20, 10.0), "safe slave not greyed"
        assert _wait(lambda: _chart(page, "delay master")["last"] == 1.0, 10.0)   # the slave receives m2s
    finally:
        fake.safe["slave"] = False
    assert _wait(lambda: _colour_pixels(_shot(page, canvas), ORANGE) > 200, 10.0)


def test_link_health_shows_recent_windows_without_jargon(page):
    """Issue 20, 6: figures since the run's start, "(relay 0)", "not measured (own stalls)"."""
    _open_tab(page, "Link health")
    page.get_by_text("dropped by the relay, last 5 s").first.wait_for(timeout=10_000)
    text = page.get_by_text("configured (relay)").first.locator("xpath=ancestor::table[1]").inner_text()
    assert "lost at the receiver, last 5 s" in text and "own stalls" not in text and "(relay " not in text


def test_netem_text_says_applied_or_rejected_where_typed(page, fake_system):
    """Issue 20, 7: invalid netem text failed silently on the Network tab."""
    _, fake, _, _ = fake_system
    _open_tab(page, "Network")
    _set_input(_row_input(page, "m2s netem text"), "bogus 5")
    page.get_by_role("button", name="apply m2s netem text").click()
    page.get_by_text("m2s netem text: rejected").first.wait_for(timeout=10_000)
    assert "unknown netem keyword" in page.get_by_text("m2s netem text: rejected").first.inner_text()
    _set_input(_row_input(page, "m2s netem text"), "delay 0ms")
    page.get_by_role("button", name="apply m2s netem text").click()
    page.get_by_text("m2s netem text: applied").first.wait_for(timeout=10_000)


def test_pause_is_this_browsers_own(page, chromium, fake_system):
    """Issue 20, 8 said a pause held every viewer's plots; issue 28, 6: so a viewer's pause
    paused the others'. Now each browser has its own: one pauses, its plots hold while the
    other's keep moving, and the other's page shows no pause; resumed, the first moves again."""
    other = _open(chromium, fake_system[0].url)
    try:
        assert _wait(lambda: len(_charts(other)) == len(dm.PLOTS) and all(c["n"] > 5 for c in _charts(other)), 30.0)
        page.get_by_role("button", name="Pause plots").click()
        page.get_by_text("paused in this browser").first.wait_for(timeout=10_000)
        page.wait_for_timeout(500)
        frozen = _charts(page)
        assert len(frozen) == len(dm.PLOTS), frozen      # the frozen copies only, not the hidden shared ones
        moving = _charts(other)
        page.wait_for_timeout(1500)
        assert _charts(page) == frozen
        assert _charts(other) != moving, "the other browser's plots stopped too"
        other.get_by_text("plots: live").first.wait_for(timeout=5_000)
        assert other.get_by_role("button", name="Pause plots").count() == 1
        assert other.get_by_text("paused in this browser").count() == 0
    finally:
        other.close()
        page.get_by_role("button", name="Resume plots").click()
    page.get_by_text("plots: live").first.wait_for(timeout=10_000)
    assert _wait(lambda: _charts(page) != frozen and len(_charts(page)) == len(dm.PLOTS), 5.0)


# ---------------------------------------------------------------------------- 11


def test_narrow_window_shows_both_arms_beside_the_panel(chromium, fake_system, tmp_path):
    """Issue 20, 11: in a window narrower than ~1,200 px the floating panel hid the slave."""
    pg = chromium.new_page(viewport={"width": 1000, "height": 760})
    try:
        pg.goto(fake_system[0].url)
        pg.get_by_text("Connected").wait_for(timeout=30_000)
        _dismiss_notifications(pg)
        canvas = _scene_canvas(pg)
        assert _wait(lambda: _colour_pixels(_shot(pg, canvas), ORANGE) > 200
                     and _colour_pixels(_shot(pg, canvas), BLUE) > 200, 20.0), "an arm is not in view"
        # the scene is the free area beside the panel, not under it (the arms above are in it)
        box = canvas.bounding_box()
        in_panel = pg.get_by_text("Connected").first.bounding_box()["x"]
        assert box["x"] + box["width"] < in_panel - 10, (box, in_panel)
        pg.screenshot(path=str(tmp_path / "narrow.png"))
    finally:
        pg.close()


# ---------------------------------------------------------------------------- 12


def _view_stats(page) -> tuple[float, float]:
    """Mean and standard deviation of the 3D view's pixels (the view alone, no panel)."""
    px, view = _scene_view(page)
    v = px[view].astype(float)
    return float(v.mean()), float(v.std())


def test_scene_is_not_washed_out_after_load(chromium, fake_system):
    """Issue 20, 12: for seconds after each load the scene was washed out. The cause: viser
    shows its canvas at 5 % opacity until its environment map has loaded (seconds in a
    software-rendered tab); the dashboard lights the scene itself and sets no map. Measured
    on the old code: the view's pixel spread (std) 1.1-4.0 just after load, 15 later; now 19
    and 18."""
    pg = _open(chromium, fake_system[0].url)
    try:
        early = _view_stats(pg)      # as soon as the page is connected
        pg.wait_for_timeout(8000)
        late = _view_stats(pg)
        print("VIEW early", early, "late", late)
        assert late[1] > 8.0, late                          # the later view has contrast (arms, grid)
        assert early[1] > 0.7 * late[1], (early, late)      # and so had the first one
        assert abs(early[0] - late[0]) < 4.0, (early, late)
    finally:
        pg.close()


def test_3d_view_has_a_key_for_the_sphere_trails_and_grey_arms(page):
    """Issue 20, 12: the 3D view's key (a panel note stood in for it): labels in the scene,
    under the arms, say what the reference sphere, each trail colour and a grey arm mean,
    beside glyphs drawn like them; they are in the page's scene and in the view's pixels."""
    texts = page.evaluate("""() => { const s = window.__viserSceneTree.getState(); const out = {};
        for (const [k, n] of Object.entries(s)) if (k.startsWith('/key/') && n.message.type === 'LabelMessage')
            out[k] = [n.message.props.text, n.effectiveVisibility !== false];
        return out; }""")
    shown = " | ".join(t for t, visible in texts.values() if visible)
    for words in ("reference X_d", "sphere", "left master, right slave", "last 3 s", "grey arm", "stale",
                  "safe state"):
        assert words in shown, (words, texts)
    nodes = page.evaluate("() => Object.keys(window.__viserSceneTree.getState()).filter(k => k.startsWith('/key/'))")
    assert {"/key/ref/sphere0", "/key/ref/sphere1", "/key/trail/lines", "/key/grey/link"} <= set(nodes), nodes
    # in the view: the key's text (dark pixels) and its grey arm under the grid, where nothing
    # else is drawn (viser's axes widget in the corner left out); 0 and 0 without the key
    px, view = _scene_view(page)
    rows, cols = np.flatnonzero(view.any(axis=1)), np.flatnonzero(view.any(axis=0))
    lower = view.copy()
    lower[: rows[0] + int(0.75 * (rows[-1] - rows[0]))] = False
    lower[:, : cols[0] + 80] = False
    dark = int(((px.max(axis=2) < 120) & lower).sum())
    grey = _colour_count(px, lower, (160, 160, 160))
    print("KEY dark px", dark, "grey px", grey, "of", int(lower.sum()))
    assert dark > 150, dark
    assert grey > 100, grey
