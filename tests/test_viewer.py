"""Viewer tests: the viser server serves its page, and headless Chromium renders the live and replay views.

Screenshots go to test-artifacts/; with WARPFIBER_UPDATE_DOCS=1 they also replace docs/viewer-*.png.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import h5py
import numpy as np
import pytest

from warpfiber.viewer.app import serve_live, serve_replay
from warpfiber.viewer.frames import Frame, FrameBuffer
from warpfiber.viewer.replay import ReplaySource
from warpfiber.viewer.screenshot import CHROMIUM, screenshot, viewer_client

ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS = ROOT / "test-artifacts"

# a small synthetic run: bed L_x x L_y, a 41-node fiber (L_f = 20.5) at depth H
L_X, L_Y, H, D_F, N_NODES, V = 40.0, 26.0, 12.0, 0.5, 41, 0.5
L_F = (N_NODES - 1) * D_F * 1.001 + D_F
INFO = dict(name="synthetic-bent", L_f=L_F, eta=0.1, chi=0.21, h=H, L_x=L_X, L_y=L_Y, d_f=D_F,
            steady_from=4.0, steady_to=8.0, n_nodes=N_NODES)


def fiber_shape(disp: float) -> np.ndarray:
    """A fiber bending back into a C (more below the driven node) as it is dragged along +x."""
    s = (np.arange(N_NODES) - N_NODES // 2) * D_F * 1.001
    kappa = (0.12 * min(disp / 4.0, 1.0) + 0.005 * np.sin(3 * disp)) * np.where(s < 0, 1.4, 1.0) + 1e-9
    x = (np.cos(kappa * s) - 1) / kappa  # a circular arc on each side, ends trailing behind
    y = np.sin(kappa * s) / kappa
    return np.stack([x + 10.0 + disp, y + L_Y - H], axis=1)


def make_bed(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Grains on a jittered triangular lattice filling the bed, radii 0.45..0.55."""
    rng = np.random.default_rng(seed)
    rows = int(L_Y / 0.87)
    pos = np.array([[(i + 0.5 * (j % 2)) * 1.0, 0.5 + j * 0.87] for j in range(rows) for i in range(int(L_X))])
    pos += rng.uniform(-0.03, 0.03, pos.shape)
    pos[:, 0] %= L_X
    return pos, rng.uniform(0.45, 0.55, len(pos))


def push_out_of_fiber(pos: np.ndarray, radius: np.ndarray, nodes: np.ndarray):
    """Grains moved just outside the fiber where they would overlap it; also their distance to it."""
    a, b = nodes[:-1], nodes[1:]
    ab = b - a
    t = np.clip(np.einsum("gsk,sk->gs", pos[:, None] - a, ab) / np.einsum("sk,sk->s", ab, ab), 0, 1)
    closest = a + t[..., None] * ab
    gap = pos[:, None] - closest
    dist = np.linalg.norm(gap, axis=2)
    seg = dist.argmin(axis=1)
    g = np.arange(len(pos))
    dist, gap, closest = dist[g, seg], gap[g, seg], closest[g, seg]
    inside = dist < radius + D_F / 2
    unit = gap[inside] / np.maximum(dist[inside], 1e-9)[:, None]
    pos = pos.copy()
    pos[inside] = closest[inside] + unit * (radius[inside] + D_F / 2)[:, None]
    return pos, dist


def make_frame(step: int, disp: float, bed: tuple[np.ndarray, np.ndarray]) -> Frame:
    pos0, r = bed
    nodes = fiber_shape(disp)
    wrapped = nodes - np.floor(nodes[N_NODES // 2, 0] / L_X) * L_X
    pos = pos0.copy()
    left = wrapped[N_NODES // 2, 0] - L_X / 2
    pos[:, 0] = left + (pos[:, 0] - left) % L_X  # the periodic images nearest to the fiber
    pos, dist = push_out_of_fiber(pos, r, wrapped)
    pos[:, 0] %= L_X
    speed = V * np.exp(-dist / 3.0)
    depth = L_Y - pos[:, 1]
    force = 1.5 * depth * (0.5 + np.abs(np.sin(1.7 * pos[:, 0] + 0.9 * pos[:, 1] + disp)))
    mid = 0.5 * (nodes[:-1] + nodes[1:])
    depth_mid = L_Y - mid[:, 1]
    u = np.linspace(-1, 1, N_NODES - 1)
    segment_force = np.stack([-0.8 * depth_mid * (1 + 0.2 * u), 6.0 * u * np.abs(u) + 2.0], axis=1)
    return Frame(step=step, time=disp / V, displacement=disp, grain_pos=pos, grain_radius=r,
                 grain_speed=speed, grain_force=force, nodes=nodes, segment_force=segment_force,
                 driven_node=N_NODES // 2, top_wall=None)


def drag_lift(disp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rise = 1 - np.exp(-disp / 1.5)
    return 250 * rise + 15 * np.sin(7 * disp), 60 * rise + 10 * np.cos(5 * disp)


def feed(buffer: FrameBuffer, stop: threading.Event, rate: float = 40.0, until: float = 7.0) -> None:
    """A stand-in simulation: drags up to `until` d, publishing frames whenever the viewer wants one."""
    bed = make_bed()
    disp, step = 0.0, 0
    while not stop.is_set():
        if disp < until:
            disp += 0.05
            step += 12_500
            d, l = drag_lift(np.array([disp]))
            buffer.append_series(disp, d[0], l[0])
            buffer.info.update(step=step, displacement=disp, steps_per_s=5.0e5)
        if buffer.wanted():
            buffer.publish(make_frame(step, disp, bed))
        stop.wait(1.0 / rate)


def run_data(samples: int = 160, snapshot_every: int = 10) -> tuple[dict, dict]:
    """Root attrs and datasets of a synthetic recorded run with the SPEC §4 layout."""
    bed = make_bed()
    disp = np.arange(1, samples + 1) * 0.05
    frames = [make_frame(int(d / V / 2e-5), float(d), bed) for d in disp]
    drag, lift = drag_lift(disp)
    snaps = list(range(0, samples, snapshot_every))
    attrs = dict(config='[run]\nname = "synthetic-replay"\n[fiber]\neta = 0.1\ndepth = 12.0\n',
                 dt=2e-5, phi=0.81, rho=1.55, chi=0.21, n_grains=len(bed[0]), n_nodes=N_NODES,
                 fiber_length=L_F, fiber_diameter=D_F, depth_effective=H, steady_from=4.0, steady_to=8.0,
                 bed_length=L_X, bed_height=L_Y, driven_node=N_NODES // 2)
    data = {
        "series/time": disp / V, "series/displacement": disp, "series/drag": drag, "series/lift": lift,
        "fiber/nodes": np.array([fr.nodes for fr in frames]),
        "fiber/segment_force": np.array([fr.segment_force for fr in frames]),
        "bed/radii": bed[1],
        "bed/positions": np.array([frames[i].grain_pos for i in snaps]),
        "bed/snapshot_time": disp[snaps] / V,
    }
    return attrs, data


def write_run(path: Path, libver: str = "latest") -> None:
    attrs, data = run_data()
    with h5py.File(path, "w", libver=libver) as f:
        f.attrs.update(attrs)
        for name, values in data.items():
            f[name] = values


def browser_available() -> None:
    """Fail in CI, skip elsewhere, when the headless browser is missing."""
    reason = None
    if not Path(CHROMIUM).exists():
        reason = f"Chromium missing at {CHROMIUM} (apt-get install -y chromium)"
    elif importlib.util.find_spec("playwright") is None:
        reason = "playwright (python) is not installed"
    if reason:
        if os.environ.get("CI"):
            pytest.fail(f"browser test cannot run in CI: {reason}")
        pytest.skip(reason)


def check_picture(png: Path, canvas: tuple, text: str, expected: list[str]) -> None:
    from PIL import Image

    x, y, w, h = (int(v) for v in canvas)
    img = np.asarray(Image.open(png).convert("RGB"))[y:y + h, x:x + w]
    colours = {tuple(c) for c in (img[::4, ::4] // 16).reshape(-1, 3)}
    assert len(colours) >= 12, f"the scene canvas looks blank ({len(colours)} colours)"
    # grains: the default colour map starts at light grey (225) and shades to red
    grey = np.all(np.abs(img.astype(int) - 225) < 12, axis=2).mean()
    assert grey > 0.02, f"no resting grains visible ({grey:.3f} of the canvas)"
    for word in expected:
        assert word in text, f"{word!r} not shown in the page"


def keep_for_docs(png: Path, name: str) -> None:
    if os.environ.get("WARPFIBER_UPDATE_DOCS"):
        shutil.copy(png, ROOT / "docs" / name)


def test_frame_buffer():
    buffer = FrameBuffer(dict(INFO, n_grains=1))
    assert buffer.wanted() and buffer.latest() is None
    frame = make_frame(1, 0.05, make_bed())
    buffer.publish(frame)
    assert buffer.latest() is frame and not buffer.wanted()
    buffer.request()
    assert buffer.wanted()
    for k in range(3):
        buffer.append_series(0.05 * k, 10.0 * k, -1.0 * k)
    x, drag, lift = buffer.series()
    assert x.tolist() == [0.0, 0.05, 0.1] and drag.tolist() == [0.0, 10.0, 20.0] and lift[-1] == -2.0


def test_server_serves_page():
    buffer = FrameBuffer(dict(INFO, n_grains=1))
    app = serve_live(buffer, port=0)
    try:
        html = urllib.request.urlopen(app.url, timeout=10).read().decode()
        assert "<html" in html.lower() and "<script" in html.lower()
    finally:
        app.stop()


def test_socket_client_makes_the_run_publish_frames():
    """Without a client the run is never asked for frames; a websocket client (no browser) gets the
    scene streamed like a browser would, so the viewer asks for and draws frames."""
    bed = make_bed()
    buffer = FrameBuffer(dict(INFO, n_grains=len(bed[0])))
    stop = threading.Event()
    app = serve_live(buffer, port=0)
    published = []
    try:
        time.sleep(0.5)
        buffer.publish(make_frame(1, 0.05, bed))  # as the run does once at its start
        time.sleep(0.5)
        assert not buffer.wanted()  # nobody is watching
        sim = threading.Thread(target=feed, args=(buffer, stop), daemon=True)
        with viewer_client(app.url, "socket"):
            sim.start()
            time.sleep(2.0)
            published.append(app._frame.step)
            time.sleep(1.0)
            published.append(app._frame.step)
    finally:
        stop.set()
        app.stop()
    assert published[1] > published[0] > 1  # new frames drawn while the client is connected


def test_live_in_browser():
    browser_available()
    bed = make_bed()
    buffer = FrameBuffer(dict(INFO, n_grains=len(bed[0])))
    stop = threading.Event()
    sim = threading.Thread(target=feed, args=(buffer, stop), daemon=True)
    sim.start()
    app = serve_live(buffer, port=0)
    try:
        time.sleep(1.0)
        png = ARTIFACTS / "viewer-live.png"
        shot = screenshot(app.url, str(png), wait_s=6.0)
    finally:
        stop.set()
        app.stop()
    check_picture(png, shot["canvas"], shot["text"], ["synthetic-bent", "L_f", "20.52", "Drag and lift",
                                                       "Local force along the fiber", "Fiber shapes"])
    keep_for_docs(png, "viewer-live.png")


def test_replay_in_browser(tmp_path):
    browser_available()
    path = tmp_path / "run.h5"
    write_run(path)
    app = serve_replay(str(path), port=0, block=False)
    try:
        app.source._seek(120)  # a sample inside the steady window
        png = ARTIFACTS / "viewer-replay.png"
        shot = screenshot(app.url, str(png), wait_s=5.0)
        assert abs(app.source.disp[app.source._index] - 6.05) < 1e-9
        app.source.running = True  # what the Play button does; 1 d/s by default
        time.sleep(1.0)
        assert 6.5 < app._frame.displacement < 7.7
    finally:
        app.stop()
    check_picture(png, shot["canvas"], shot["text"], ["synthetic-replay", "L_f", "20.52", "Play",
                                                       "Displacement (d)"])
    keep_for_docs(png, "viewer-replay.png")


def test_replay_follows_a_file_being_written(tmp_path):
    """A run written in SWMR mode is read while it grows; a plain file is read through the fallback."""
    path = tmp_path / "growing.h5"
    attrs, data = run_data()
    with h5py.File(path, "w", libver="latest") as f:
        f.attrs.update(attrs)
        for name, values in data.items():
            rows = values[:1] if name.startswith("bed/") else values[:40]  # 1 snapshot, 40 samples so far
            f.create_dataset(name, data=rows if name != "bed/radii" else values,
                             maxshape=(None,) + values.shape[1:], chunks=True)
        f.swmr_mode = True
        source = ReplaySource(str(path))
        assert source._swmr and len(source.disp) == 40
        for name, values in data.items():
            if name != "bed/radii":
                f[name].resize(len(values), axis=0)
                f[name][:] = values
        f.flush()
        source._refresh()
        assert len(source.disp) == len(data["series/displacement"])
        assert len(source.snap_time) == len(data["bed/snapshot_time"])
        source._seek(len(source.disp) - 1)
        source.running = False
        source._slider = type("Slider", (), {"value": 0.0, "max": 1.0})()  # no GUI here
        frame, history = source.poll(window=2.0)
        assert frame.displacement == data["series/displacement"][-1] and len(history) == 41
        assert frame.grain_speed is not None and frame.grain_pos.shape == (attrs["n_grains"], 2)
        source.close()

    # another process holds a plain (non-SWMR) file open for writing: SWMR reading is refused, the
    # fallback opens it without file locking
    plain = tmp_path / "plain.h5"
    write_run(plain, libver="earliest")
    writer = subprocess.Popen(
        [sys.executable, "-c", f"import h5py, time; f = h5py.File({str(plain)!r}, 'a'); print('open', flush=True); "
         "time.sleep(30)"], stdout=subprocess.PIPE, text=True)
    try:
        assert writer.stdout.readline().strip() == "open"
        source = ReplaySource(str(plain))
        assert not source._swmr and len(source.disp) == 160
        source.close()
    finally:
        writer.kill()
        writer.wait()
