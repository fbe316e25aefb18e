"""The viewer in a real browser: Playwright driving Debian's Chromium (software WebGL).

Starts the viewer in-process on a free port on a run of the bundled three-obstacle scenario,
waits for the scene, and checks the rendered frames (via viser's client.get_render()): content is
drawn, the buildings are there in their colour, toggling a layer changes the pixels, and the
timeline slider moves the vehicle marker both ways (browser -> server and server -> browser).
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from sutm.viewer import browser

pytestmark = pytest.mark.browser

W, H = 480, 300
VIEWPORT = {"width": 960, "height": 600}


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
def viewer(tmp_path_factory):
    if _SKIP:
        pytest.skip(_SKIP)
    from sutm.viewer.app import serve_app

    from .test_viewer import run_bundled

    mcap, _ = run_bundled("paper_three_obstacles.yaml", tmp_path_factory.mktemp("browser"), mc_runs=100)
    app = serve_app(mcap, host="127.0.0.1", port=0, verbose=False)
    yield app
    app.close()
    app.server.stop()


def _until(cond, timeout=10.0, what="condition"):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def _row_input(page, label: str, selector: str = "input"):
    """The input of the GUI row labelled `label` (viser: <label for=uuid> next to the control)."""
    return page.locator(f"xpath=//label[normalize-space(text())='{label}']/ancestor::div[.//{selector}][1]"
                        f"//{selector}").first


def _drawn(img: np.ndarray) -> np.ndarray:
    """Mask of drawn pixels (the PNG background is transparent)."""
    return img[..., 3] > 0 if img.shape[-1] == 4 else browser.non_background_fraction(img) > 0


def test_viewer_in_chromium(viewer):
    from playwright.sync_api import sync_playwright

    app, run = viewer, viewer.run
    with sync_playwright() as p:
        b = browser.launch(p)
        try:
            page = b.new_page(viewport=VIEWPORT)
            page.goto(f"http://127.0.0.1:{app.server.get_port()}/", wait_until="domcontentloaded")
            client = browser.wait_for_client(app.server)

            # 1. The scene appears: not blank, buildings in their colour.
            full = browser.wait_for_scene(client, W, H, timeout=45.0)
            assert _drawn(full).mean() > 0.15, "frame nearly empty"
            assert page.get_by_text(run.verdict).count() >= 1

            # 2. Toggle a layer in the browser: the Buildings checkbox.
            page.get_by_label("Buildings", exact=True).click()
            _until(lambda: app.layers["buildings"].checkbox.value is False, what="Buildings unchecked on the server")
            assert not any(n.visible for n in app.layers["buildings"].nodes)

            def changed_mask(img):
                diff = np.abs(full[..., :3].astype(int) - img[..., :3].astype(int)).max(axis=-1) > 24
                return diff & _drawn(full)

            no_buildings = browser.render_until(client, lambda img: changed_mask(img).mean() > 0.03, W, H,
                                                what="the buildings disappear")
            rgb = full[changed_mask(no_buildings)][:, :3].astype(float)
            # BUILDING is a light blue-grey (148, 156, 170); shading scales it, so: blue >= red, low saturation
            bluish_grey = (rgb[:, 2] >= rgb[:, 0] - 4) & (rgb.max(axis=1) - rgb.min(axis=1) < 60)
            assert bluish_grey.mean() > 0.6, f"building pixels not blue-grey: mean colour {rgb.mean(axis=0)}"

            # 3. Timeline: only the vehicle layer on, so its pixels can be followed.
            for key, layer in app.layers.items():
                if layer.checkbox is not None:
                    layer.checkbox.value = key == "vehicle"
            traj, _ = app.plan()
            k0 = len(traj.t) // 4
            app.time_slider.value = k0  # server -> browser
            step_box = _row_input(page, "Time step", "input[@inputmode='decimal']")
            _until(lambda: step_box.input_value() == str(k0), what="the browser's slider input to follow")
            _until(lambda: f"{traj.t[k0]:.2f} s" in _row_input(page, "Time").input_value(),
                   what="the displayed time to follow")
            img0 = browser.render_until(client, lambda img: 0 < _drawn(img).mean() < 0.02, W, H,
                                        what="only the vehicle and its ellipsoid")
            c0 = np.argwhere(_drawn(img0)).mean(axis=0)

            k1 = (3 * len(traj.t)) // 4  # browser -> server: type into the slider's number input
            step_box.fill(str(k1))
            step_box.press("Enter")
            _until(lambda: app.step == k1, what="the server to receive the new time step")
            assert np.allclose(app.vehicle.position, traj.position[k1])
            _until(lambda: f"{traj.t[k1]:.2f} s" in _row_input(page, "Time").input_value(),
                   what="the displayed time to follow")

            def moved(img):
                d = _drawn(img)
                return d.any() and np.linalg.norm(np.argwhere(d).mean(axis=0) - c0) > 5.0

            browser.render_until(client, moved, W, H, what="the vehicle marker move on screen")
        finally:
            b.close()
