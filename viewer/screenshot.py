"""Screenshot of a running viewer in headless Chromium (Playwright), for tests and docs."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import time
from pathlib import Path

CHROMIUM = os.environ.get("WARPFIBER_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]
# software WebGL makes viser show a notice; keep it out of the pictures
HIDE_NOTICES = ".mantine-Notifications-root { display: none !important; }"


def screenshot(url: str, out_png: str, wait_s: float = 5.0, width: int = 1600, height: int = 900,
               click: str | None = None) -> dict:
    """Open `url`, wait for the 3D canvas (then click the button labelled `click`, if given) and
    `wait_s` seconds, save a PNG of the page.

    Returns {"text": visible page text, "canvas": (x, y, w, h) of the 3D canvas in the PNG}.
    Raises RuntimeError when Chromium or Playwright is missing.
    """
    try:
        from playwright.sync_api import sync_playwright
    except ImportError as e:
        raise RuntimeError("screenshot needs Playwright: pip install playwright") from e
    if not Path(CHROMIUM).exists():
        raise RuntimeError(f"no Chromium at {CHROMIUM}: apt-get install -y chromium (or set WARPFIBER_CHROMIUM)")
    Path(out_png).parent.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            page.goto(url)
            canvas = page.wait_for_selector("canvas[data-engine]", timeout=30_000)
            page.add_style_tag(content=HIDE_NOTICES)
            if click:
                page.get_by_role("button", name=click, exact=True).click()
            time.sleep(wait_s)
            box = canvas.bounding_box()
            page.screenshot(path=str(out_png))
            text = page.inner_text("body")
        finally:
            browser.close()
    return {"text": text, "canvas": (box["x"], box["y"], box["width"], box["height"])}


def hold(url: str, width: int = 1600, height: int = 900) -> None:
    """Keep a headless Chromium tab on `url` until stdin closes; print "ready" once the scene
    is up (used by `viewer_client` in a child process)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            page.goto(url)
            page.wait_for_selector("canvas[data-engine]", timeout=30_000)
            time.sleep(2.0)  # first frames and scene set-up
            print("ready", flush=True)
            sys.stdin.read()
        finally:
            browser.close()


def drain(url: str) -> None:
    """Connect to the viser server at `url` as a websocket client that receives and discards every
    message (what a browser costs the server: encoding, compressing, sending) until stdin closes;
    print "ready" after the first message. For machines without a browser (the GPU box)."""
    import threading

    import msgspec
    import viser
    from websockets.sync.client import connect

    # viser counts a client as connected once it has reported its camera, as the browser does first
    camera = dict(type="ViewerCameraMessage", wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, 0.0, 10.0), fov=1.0,
                  near=0.01, far=1000.0, image_height=900, image_width=1600, look_at=(0.0, 0.0, 0.0),
                  up_direction=(0.0, 1.0, 0.0))
    with connect(url.replace("http", "ws", 1), subprotocols=[f"viser-v{viser.__version__}"], max_size=None) as ws:
        ws.send(msgspec.msgpack.encode(camera))
        ws.recv()
        print("ready", flush=True)

        def receive():
            try:
                while True:
                    ws.recv()
            except Exception:  # the connection closed
                pass

        threading.Thread(target=receive, daemon=True).start()
        sys.stdin.read()


@contextlib.contextmanager
def viewer_client(url: str, kind: str = "browser"):
    """A viewer client of `url` for the duration of the block, e.g. to measure what serving frames
    costs the run: kind "browser" is a headless Chromium tab, "socket" a websocket client that
    drains the messages (`drain`). It runs in a child process, pinned to the CPUs listed in
    $WARPFIBER_CLIENT_CPUS (e.g. "1") if set, so that a measurement can keep it off the
    simulation's cores."""
    cpus = os.environ.get("WARPFIBER_CLIENT_CPUS")
    pin = (lambda: os.sched_setaffinity(0, {int(c) for c in cpus.split(",")})) if cpus else None
    # -P as the parent when it has it: the source tree's warpfiber/ must not shadow the installed package
    python = [sys.executable, "-P"] if sys.flags.safe_path else [sys.executable]
    child = subprocess.Popen([*python, "-m", "warpfiber.viewer.screenshot", kind, url], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True, preexec_fn=pin)
    try:
        if child.stdout.readline().strip() != "ready":
            raise RuntimeError(f"the {kind} client for {url} did not start (exit {child.poll()})")
        yield child
    finally:
        child.stdin.close()
        try:
            child.wait(timeout=20)
        except subprocess.TimeoutExpired:
            child.kill()


if __name__ == "__main__":
    {"browser": hold, "socket": drain}[sys.argv[1]](sys.argv[2])
