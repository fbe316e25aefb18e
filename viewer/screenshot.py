"""Save a screenshot of the viewer on a run: `python -m sutm.viewer.screenshot RUN.mcap OUT.png`.

Starts the viewer in-process on a free local port, opens it in headless Chromium (Playwright with
Debian's /usr/bin/chromium), waits until the scene has streamed in and settled, optionally moves
the timeline, and saves the whole page (3D view and control panel) as a PNG.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from . import browser
from .app import serve_app
from .mcap_reader import RunFileError


def screenshot(mcap_path: str | Path, out_png: str | Path, width: int = 1600, height: int = 1000,
               step_fraction: float = 0.55, zoom: float = 1.0, timeout: float = 90.0,
               plan: str | None = None) -> Path:
    """Render the viewer on `mcap_path` and write the page to `out_png`; returns the path.

    step_fraction places the vehicle along the flight; zoom < 1 moves the camera towards the
    vehicle along the initial viewing direction (1: the initial camera, framing the whole run).
    plan: the plan view to show ('declared', 'final', 'iteration m'; None: the one it opens on).
    """
    from playwright.sync_api import sync_playwright

    out_png = Path(out_png)
    service = serve_app(mcap_path, host="127.0.0.1", port=0, verbose=False)
    server = service.server
    try:
        with sync_playwright() as p:
            b = browser.launch(p)
            try:
                page = b.new_page(viewport={"width": width, "height": height}, device_scale_factor=1)
                page.goto(f"http://127.0.0.1:{server.get_port()}/", wait_until="domcontentloaded")
                client = browser.wait_for_client(server, timeout=timeout)
                app = service.view_for(client, timeout=timeout)
                if plan is not None:
                    if plan not in app.view_by_key:
                        raise ValueError(f"no plan view {plan!r} in this run (has: {', '.join(app.view_by_key)})")
                    app.set_plan(plan)
                # Show the vehicle part-way along the flight so its ellipsoid is visible.
                n = len(app.plan()[0].t)
                app.time_slider.value = int(round(step_fraction * (n - 1)))
                browser.wait_for_scene(client, width=min(width, 800), height=min(height, 500),
                                       timeout=timeout)
                if zoom != 1.0:
                    look = np.asarray(app.vehicle.position, float)
                    offset = np.asarray(app.camera_position) - np.asarray(app.camera_look_at)
                    with client.atomic():
                        client.camera.position = tuple(look + zoom * offset)
                        client.camera.look_at = tuple(look)
                    time.sleep(0.5)
                    browser.wait_for_scene(client, width=min(width, 800), height=min(height, 500),
                                           timeout=timeout)
                _dismiss_notifications(page)
                time.sleep(1.0)  # let the GUI panel's plots lay out
                out_png.parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(out_png))
            finally:
                b.close()
    finally:
        service.close()
        server.stop()
    return out_png


def _dismiss_notifications(page) -> None:
    """Hide viser's toasts (e.g. "Software WebGL rendering detected" under SwiftShader)."""
    page.add_style_tag(content=".mantine-Notification-root, .mantine-Notifications-root "
                               "{display: none !important;}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sutm.viewer.screenshot", description=__doc__.splitlines()[0])
    ap.add_argument("mcap", help="run file (RUN.mcap)")
    ap.add_argument("out", help="output PNG")
    ap.add_argument("--width", type=int, default=1600)
    ap.add_argument("--height", type=int, default=1000)
    ap.add_argument("--at", type=float, default=0.55, help="timeline position as a fraction of the flight")
    ap.add_argument("--zoom", type=float, default=1.0,
                    help="camera distance factor towards the vehicle (1: frame the whole run)")
    ap.add_argument("--plan", default=None, help="plan view: declared, final or 'iteration M' (default: the story's)")
    args = ap.parse_args(argv)
    try:
        path = screenshot(args.mcap, args.out, args.width, args.height, args.at, args.zoom, plan=args.plan)
    except (RunFileError, ValueError) as exc:
        print(f"sutm screenshot: error: {exc}", file=sys.stderr)
        return 2
    except ImportError:
        print("sutm screenshot: error: playwright is not installed (pip install playwright; "
              "Chromium from apt)", file=sys.stderr)
        return 2
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
