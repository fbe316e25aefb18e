"""The viewer in a real browser: Playwright driving Debian's Chromium (software WebGL).

On a city run (the declared plan enters b23; replanned), checks what a user sees:
the critical building and the declared violation are in the first frame (pixels of their colours
inside their projected boxes), the legend is there, the vehicle marker moves measurably across
the timeline, playback sustains the frame rate measured in the page, and two browser contexts
keep independent layer states.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from sutm.viewer import browser

pytestmark = [pytest.mark.browser, pytest.mark.slow]

W, H = 480, 300
VIEWPORT = {"width": 960, "height": 600}
# The target is 20 fps in software WebGL; measured so far (SwiftShader on this 2-core kind of
# machine, shared with other jobs): 6.4 fps at load 4-5, 4.8 fps at load 11. The test asserts a floor
# that still catches the regressions that matter (per-instance opacities: 0.3 fps; shadow cascades
# and the environment map: 0.7 fps at load 13); SUTM_MIN_FPS=20 checks the target on a quiet machine.
import os as _os  # noqa: E402

MIN_FPS = float(_os.environ.get("SUTM_MIN_FPS", "3.0"))
# First render (page load to a settled frame): the target is 8 s; the default ceiling is
# loose for loaded CI machines, SUTM_MAX_FIRST_RENDER=8 checks the target.
MAX_FIRST_RENDER = float(_os.environ.get("SUTM_MAX_FIRST_RENDER", "30.0"))
FPS_JS = """() => new Promise(res => { let n = 0; const t0 = performance.now();
  function f() { n++; if (performance.now() - t0 < 3000) requestAnimationFrame(f);
                 else res(n * 1000 / (performance.now() - t0)); }
  requestAnimationFrame(f); })"""


def _requirements() -> str | None:
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "playwright is not installed (pip install playwright; never `playwright install`)"
    if browser.chromium_path() is None:
        return f"Chromium not found ({browser.CHROMIUM} or chromium on PATH; apt-get install chromium)"
    return None


_SKIP = _requirements()


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    if _SKIP:
        pytest.skip(_SKIP)
    from sutm.viewer.app import serve_app

    from .test_viewer import run_bundled

    mcap, _ = run_bundled("city.yaml", tmp_path_factory.mktemp("browser"), mc_runs=300, figures=False)
    svc = serve_app(mcap, host="127.0.0.1", port=0, verbose=False)
    yield svc
    svc.close()
    svc.server.stop()


def _until(cond, timeout=20.0, what="condition"):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def project(points: np.ndarray, cam: np.ndarray, look: np.ndarray, fov: float, w: int, h: int) -> np.ndarray:
    """Pinhole projection (z-up world, vertical fov [rad]) of (N,3) points to (N,2) pixel (col, row)."""
    f = (look - cam) / np.linalg.norm(look - cam)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    d = points - cam
    zc = d @ f
    k = (h / 2) / math.tan(fov / 2)
    return np.stack([w / 2 + k * (d @ r) / zc, h / 2 - k * (d @ u) / zc], axis=1)


def _box_mask(px: np.ndarray, w: int, h: int, shrink: float = 0.25) -> np.ndarray:
    lo, hi = px.min(axis=0), px.max(axis=0)
    c, half = 0.5 * (lo + hi), 0.5 * (hi - lo) * (1 - shrink)
    cols, rows = np.meshgrid(np.arange(w), np.arange(h))
    return (np.abs(cols - c[0]) <= half[0]) & (np.abs(rows - c[1]) <= half[1])


def _orange(img: np.ndarray) -> np.ndarray:
    """Pixels of the warm tints sutm uses for danger (violated building, violating ellipsoids)."""
    rgb = img[..., :3].astype(int)
    return (rgb[..., 0] > 150) & (rgb[..., 0] - rgb[..., 2] > 60) & (rgb[..., 0] >= rgb[..., 1])


def test_viewer_tells_the_story_in_chromium(service):
    from playwright.sync_api import sync_playwright

    run = service.run
    with sync_playwright() as p:
        b = browser.launch(p)
        try:
            ctx1, ctx2 = b.new_context(viewport=VIEWPORT), b.new_context(viewport=VIEWPORT)
            page = ctx1.new_page()
            t0 = time.monotonic()
            page.goto(f"http://127.0.0.1:{service.server.get_port()}/", wait_until="domcontentloaded")
            client = browser.wait_for_client(service.server)
            app = service.view_for(client)
            first = browser.wait_for_scene(client, W, H, timeout=90.0)
            first_render_s = time.monotonic() - t0

            # 1. The story is in the first frame: the critical building and the declared violation.
            crit = app.view.critical
            assert app.view.key == "declared" and crit is not None and crit["clearance"] < 0
            cam = np.asarray(client.camera.position, float)
            look = np.asarray(client.camera.look_at, float)
            fov = float(client.camera.fov)
            o = next(o for o in run.obstacles if o.name == crit["name"])
            corners = np.array([[x, y, z] for x, y in o.footprint for z in (o.z_min, o.z_max)])
            in_building = _box_mask(project(corners, cam, look, fov, W, H), W, H)
            assert _orange(first)[in_building].mean() > 0.2, "the critical building is not tinted in view"
            viol = run.tube.center[run.tube.violating]
            in_tube = _box_mask(project(viol, cam, look, fov, W, H), W, H, shrink=-0.5)
            assert _orange(first)[in_tube].sum() > 30, "the violating ellipsoids are not visible"
            assert page.get_by_text(crit["name"]).count() >= 1 and page.get_by_text("UNSAFE").count() >= 1

            # 2. The legend is there.
            assert page.locator(".sutm-legend").count() == 1
            assert page.get_by_text("β-tube inside a building").count() >= 1

            # 3. The vehicle marker moves measurably across the timeline.
            traj, _ = app.plan()
            app.time_slider.value = len(traj.t) // 5
            a = browser.render_until(client, lambda img: True, W, H)
            time.sleep(0.5)
            a = browser.render(client, W, H)
            app.time_slider.value = (4 * len(traj.t)) // 5
            moved = browser.render_until(
                client, lambda img: (np.abs(img[..., :3].astype(int) - a[..., :3].astype(int)).max(-1) > 40).sum()
                >= 200, W, H, what="the vehicle marker move")
            assert moved is not None

            # 4. Playback frame rate, measured in the page.
            app.toggle_play(True)
            time.sleep(1.0)
            fps = page.evaluate(FPS_JS)
            app.toggle_play(False)
            print(f"first render {first_render_s:.1f} s, playback {fps:.1f} fps, load {_os.getloadavg()[0]:.1f}")
            assert fps >= MIN_FPS, f"playback at {fps:.1f} fps"
            assert first_render_s <= MAX_FIRST_RENDER, f"first render after {first_render_s:.1f} s"

            # 5. A second browser context has its own view state.
            page2 = ctx2.new_page()
            page2.goto(f"http://127.0.0.1:{service.server.get_port()}/", wait_until="domcontentloaded")
            _until(lambda: len(service.server.get_clients()) == 2, what="the second client")
            other = next(c for c in service.server.get_clients().values() if c.client_id != client.client_id)
            app2 = service.view_for(other)
            page.get_by_label("Buildings", exact=True).click()
            _until(lambda: app.layers["buildings"].checkbox.value is False, what="Buildings unchecked in tab 1")
            assert app2.layers["buildings"].checkbox.value is True
            assert any(n.visible for nodes in app2.layers["buildings"].per_plan.values() for n in nodes)
            page2.close()
            _until(lambda: other.client_id not in service.views, what="tab 2's view to be dropped")
            assert app2._stop.is_set()
        finally:
            b.close()


def test_large_city_opens_and_plays(tmp_path):
    """A 10,000-building city (distant buildings in one mesh): the page renders the city and the
    flight, and playback keeps the same frame-rate floor as the bundled city."""
    if _SKIP:
        pytest.skip(_SKIP)
    import viser
    from playwright.sync_api import sync_playwright

    from sutm.viewer.app import ViewerService

    from .test_viewer import big_city_run

    run = big_city_run(100, 100)
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    svc = ViewerService(server, run)
    try:
        with sync_playwright() as p:
            b = browser.launch(p)
            try:
                page = b.new_context(viewport=VIEWPORT).new_page()
                t0 = time.monotonic()
                page.goto(f"http://127.0.0.1:{server.get_port()}/", wait_until="domcontentloaded")
                client = browser.wait_for_client(server)
                app = svc.view_for(client)
                img = browser.wait_for_scene(client, W, H, timeout=90.0)
                first_render_s = time.monotonic() - t0
                assert len(app.layers["buildings"].nodes) == 1 and app.far_dropped == 0
                assert browser.color_fraction(img, (150, 158, 172), tol=60) > 0.05, "no buildings in view"
                assert _orange(img).sum() > 30, "the violated building / violating tube is not in view"
                app.toggle_play(True)
                time.sleep(1.0)
                fps = page.evaluate(FPS_JS)
                app.toggle_play(False)
                print(f"10,000 buildings: first render {first_render_s:.1f} s, playback {fps:.1f} fps, "
                      f"load {_os.getloadavg()[0]:.1f}")
                assert fps >= MIN_FPS, f"playback at {fps:.1f} fps"
            finally:
                b.close()
    finally:
        svc.close()
        server.stop()
