"""Drive the viewer in a headless Chromium (Playwright + Debian's /usr/bin/chromium).

Used by `python -m sutm.viewer.screenshot` and the browser tests. Playwright is imported lazily
(it is a test/extra dependency); never run `playwright install` — the system Chromium is used.
"""

from __future__ import annotations

import os
import shutil
import time

import numpy as np

CHROMIUM = os.environ.get("SUTM_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = ["--no-sandbox", "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
                 "--ignore-gpu-blocklist"]


def chromium_path() -> str | None:
    """The Chromium executable if present (env SUTM_CHROMIUM overrides /usr/bin/chromium)."""
    if os.path.exists(CHROMIUM):
        return CHROMIUM
    return shutil.which("chromium")


def launch(playwright, headless: bool = True):
    exe = chromium_path()
    if exe is None:
        raise RuntimeError("Chromium not found (apt-get install chromium, or set SUTM_CHROMIUM)")
    return playwright.chromium.launch(executable_path=exe, headless=headless, args=CHROMIUM_ARGS)


def wait_for_client(server, timeout: float = 20.0):
    """The first connected viser client (waits for the browser's websocket)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        clients = server.get_clients()
        if clients:
            return next(iter(clients.values()))
        time.sleep(0.05)
    raise TimeoutError("no browser connected to the viewer")


def color_fraction(img: np.ndarray, rgb, tol: float = 30.0) -> float:
    """Fraction of pixels within `tol` (max abs per channel) of colour rgb."""
    d = np.abs(img[..., :3].astype(int) - np.asarray(rgb, int)[None, None, :]).max(axis=-1)
    return float(np.mean(d <= tol))


def non_background_fraction(img: np.ndarray, tol: float = 12.0) -> float:
    """Fraction of pixels that differ from the most common colour (the background)."""
    flat = img[..., :3].reshape(-1, 3).astype(int)
    keys, counts = np.unique(flat // 4, axis=0, return_counts=True)
    bg = keys[np.argmax(counts)] * 4 + 2
    return float(np.mean(np.abs(flat - bg).max(axis=1) > tol))


def render(client, width: int, height: int, timeout: float = 20.0) -> np.ndarray:
    return client.get_render(height=height, width=width, transport_format="png", timeout=timeout)


def wait_for_scene(client, width: int, height: int, timeout: float = 30.0, settle: float = 0.02,
                   min_content: float = 0.01) -> np.ndarray:
    """Poll renders until the frame has content and two consecutive frames agree (nodes fade in)."""
    end = time.monotonic() + timeout
    prev = None
    img = None
    while time.monotonic() < end:
        img = render(client, width, height, timeout=max(1.0, end - time.monotonic()))
        if non_background_fraction(img) >= min_content and prev is not None:
            diff = np.mean(np.abs(img[..., :3].astype(int) - prev[..., :3].astype(int)).max(axis=-1) > 16)
            if diff <= settle:
                return img
        prev = img
        time.sleep(0.3)
    raise TimeoutError("the viewer's scene did not appear / settle in the browser")


def render_until(client, predicate, width: int, height: int, timeout: float = 20.0,
                 what: str = "the expected frame") -> np.ndarray:
    """Poll renders until predicate(img) holds (updates stream in asynchronously); the last frame."""
    end = time.monotonic() + timeout
    while True:
        img = render(client, width, height, timeout=max(1.0, end - time.monotonic()))
        if predicate(img):
            return img
        if time.monotonic() > end:
            raise TimeoutError(f"no rendered frame showed {what} within {timeout:.0f} s")
        time.sleep(0.2)
