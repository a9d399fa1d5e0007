"""Browser viewer (viser): the bed, the fiber and its local forces, with live plots.

`serve_live(buffer)` shows a running simulation through a FrameBuffer; `serve_replay(path)` plays a
recorded HDF5 run. Both build a ViewerApp, whose own thread redraws at FPS frames per second.
"""

from __future__ import annotations

import math
import threading
import time
import traceback
from collections import deque

import numpy as np
import viser
import viser.uplot as uplot

from .frames import Frame, FrameBuffer

FPS = 20
PANEL_HZ = 4  # rate of the heavier panels (profile, shapes, info)
HISTORY_SPACING = 0.05  # d of displacement between kept fiber shapes (live)
HISTORY_MAX = 20.0  # d of displacement kept (live)

FIBER_RGB = (20, 20, 20)
DRIVEN_RGB = (0, 170, 80)
DRAG_RGB = (31, 100, 220)
LIFT_RGB = (190, 40, 170)
UNIFORM_RGB = (200, 190, 175)
# grain colour map, from rest to the top of the scale: light grey, orange, dark red
CMAP = np.array([[225, 225, 225], [253, 204, 138], [252, 141, 89], [215, 48, 31], [127, 0, 0]], float)
COLOR_MODES = ("speed", "contact force", "uniform")
N_SIZE_CLASSES = 5
RHO_DEFAULT = 0.81 * 6 / math.pi  # bed density phi rho_g when the run does not give it
# depth of each layer (the camera looks down -z from +z)
Z_BOX, Z_GRAINS, Z_ARROWS, Z_FIBER, Z_NODES = -0.2, 0.0, 0.3, 0.6, 0.65


_LUT = np.stack(
    [np.interp(np.linspace(0, len(CMAP) - 1, 256), np.arange(len(CMAP)), CMAP[:, c]) for c in range(3)], axis=1
).astype(np.uint8)


def colormap(values: np.ndarray, vmax: float) -> np.ndarray:
    """(N,) values -> (N, 3) uint8 colours, 0 .. vmax over CMAP."""
    return _LUT[(np.clip(values / max(vmax, 1e-12), 0.0, 1.0) * 255).astype(np.intp)]


def _xyz(points2: np.ndarray, z: float) -> np.ndarray:
    """(..., 2) -> (..., 3) float32 at height z."""
    out = np.empty(points2.shape[:-1] + (3,), np.float32)
    out[..., :2] = points2
    out[..., 2] = z
    return out


def _fmt(value, unit: str = "") -> str:
    if value is None:
        return "–"
    if isinstance(value, (int, np.integer)):
        return f"{value:,}{unit}"
    return f"{value:.4g}{unit}"


class ViewerApp:
    """Scene and panels on a viser server, redrawn by a thread from a source (live or replay)."""

    def __init__(self, source, host: str = "127.0.0.1", port: int = 8080):
        self.source = source
        self.info = source.info
        self.server = viser.ViserServer(host=host, port=port, label="warpfiber", verbose=False)
        shown_host = "localhost" if host in ("0.0.0.0", "", "::") else host
        self.url = f"http://{shown_host}:{self.server.get_port()}"
        self._frame: Frame | None = None
        self._dirty = True
        self._last_panels = 0.0
        self._n_series = -1
        self._vmax = {m: 0.0 for m in COLOR_MODES}
        self._colorbar_key = None
        self._grain_classes: list = []
        self._build_scene()
        self._build_gui()
        self.server.on_client_connect(lambda client: self._frame_camera(client, "fiber"))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="warpfiber-viewer", daemon=True)
        self._thread.start()

    # ----------------------------------------------------------------- build
    def _build_scene(self) -> None:
        info, scene = self.info, self.server.scene
        Lx, Ly, d_f = info["L_x"], info["L_y"], info["d_f"]
        n_seg = info["n_nodes"] - 1
        scene.set_up_direction("+y")
        cam = self.server.initial_camera  # "reset view": the whole bed, seen along -z
        cam.up = (0.0, 1.0, 0.0)
        cam.position = (Lx / 2, Ly / 2, 0.55 * Lx / 1.6 / math.tan(cam.fov / 2))
        cam.look_at = (Lx / 2, Ly / 2, 0.0)
        corners = np.array([[0, 0], [Lx, 0], [Lx, Ly], [0, Ly], [0, 0]], float)
        box = np.stack([corners[:-1], corners[1:]], axis=1)
        scene.add_line_segments("/box", _xyz(box, Z_BOX), (150, 150, 150), thickness=0.15)
        wall = np.array([[[-1.0, -0.4], [Lx + 1.0, -0.4]]])
        scene.add_line_segments("/bottom_wall", _xyz(wall, Z_BOX), (60, 60, 60), thickness=0.8)
        self._top_wall = scene.add_line_segments(
            "/top_wall", _xyz(wall, Z_BOX), (120, 95, 70), thickness=0.8, visible=False
        )
        self._outline = scene.add_line_segments(
            "/fiber/outline", np.zeros((n_seg, 2, 3), np.float32), (255, 255, 255), thickness=1.4 * d_f
        )
        self._fiber = scene.add_line_segments(
            "/fiber/body", np.zeros((n_seg, 2, 3), np.float32), FIBER_RGB, thickness=d_f
        )
        self._joints = scene.add_point_cloud(
            "/fiber/joints", np.zeros((n_seg + 1, 3), np.float32), FIBER_RGB, point_size=d_f / 2,
            point_shape="circle", precision="float32", point_shading="flat",
        )
        self._driven = scene.add_point_cloud(
            "/fiber/driven", np.zeros((1, 3), np.float32), DRIVEN_RGB, point_size=0.8 * d_f,
            point_shape="circle", precision="float32", point_shading="flat",
        )
        arrow = dict(shaft_radius=0.07, head_radius=0.18, head_length=0.4)
        self._drag_arrows = scene.add_arrows(
            "/forces/drag", np.zeros((n_seg, 2, 3), np.float32), DRAG_RGB, **arrow
        )
        self._lift_arrows = scene.add_arrows(
            "/forces/lift", np.zeros((n_seg, 2, 3), np.float32), LIFT_RGB, **arrow
        )

    def _build_gui(self) -> None:
        gui, info = self.server.gui, self.info
        self.server.gui.main_panel.dock_left()
        self.server.gui.main_panel.set_width(300)
        with gui.add_folder("Run"):
            self._info_md = gui.add_markdown(self._info_text(None))
        self.source.attach(self)
        with gui.add_folder("Display"):
            self._color_by = gui.add_dropdown("Colour grains by", COLOR_MODES, initial_value="speed")
            self._colorbar = gui.add_html("")
            self._arrow_scale = gui.add_slider("Arrow scale", 0.0, 5.0, 0.1, 1.0)
            self._show_arrows = gui.add_checkbox("Show force arrows", True)
            self._follow = gui.add_checkbox("Follow fiber (co-moving)", True)
            self._window = gui.add_slider("History (d)", 0.0, HISTORY_MAX, 0.5, 2.0)
            view_fiber = gui.add_button("Frame fiber")
            view_bed = gui.add_button("Frame whole bed")
        for handle in (self._color_by, self._arrow_scale, self._show_arrows, self._follow, self._window):
            handle.on_update(self._mark_dirty)
        view_fiber.on_click(lambda event: self._frame_camera(event.client, "fiber"))
        view_bed.on_click(lambda event: self._frame_camera(event.client, "bed"))

        plots = gui.add_panel()
        with plots.add_tab("Plots"):
            x_axis = {"label": "Δx / d", "size": 36}
            y_axis = {"label": "force / mg", "size": 50}
            # F_d, F_l are NaN where the x axis is padded out to the steady window, so they are left
            # out of the autorange (NaN spoils it); an invisible series carries their range instead.
            gui.add_html("<style>.wf-hidden { display: none !important; }</style>")
            self._force_plot = gui.add_uplot(
                data=tuple(np.zeros(2) for _ in range(5)),
                series=(
                    uplot.Series(label="Δx"),
                    uplot.Series(label=f"steady {info['steady_from']:g}–{info['steady_to']:g} d",
                                 scale="window", stroke="rgba(0,0,0,0)", fill="rgba(90,90,90,0.13)",
                                 points={"show": False}),
                    uplot.Series(label="range", stroke="rgba(0,0,0,0)", points={"show": False},
                                 **{"class": "wf-hidden"}),
                    uplot.Series(label="F_d", stroke=_css(DRAG_RGB), width=1.5, auto=False,
                                 points={"show": False}),
                    uplot.Series(label="F_l", stroke=_css(LIFT_RGB), width=1.5, auto=False,
                                 points={"show": False}),
                ),
                scales={"x": {"time": False}, "window": {"range": (0.0, 1.0)}},
                axes=(x_axis, y_axis),
                title="Drag and lift",
                aspect=2.0,
                padding=(12, 16, 0, 0),
            )
            self._profile_plot = gui.add_uplot(
                data=(np.zeros(2), np.zeros(2), np.zeros(2)),
                series=(
                    uplot.Series(label="s"),
                    uplot.Series(label="f_d", stroke=_css(DRAG_RGB), width=1.5),
                    uplot.Series(label="f_l", stroke=_css(LIFT_RGB), width=1.5),
                ),
                scales={"x": {"time": False}},
                axes=({"label": "arc length s / d", "size": 36}, y_axis),
                title="Local force along the fiber",
                aspect=2.0,
                padding=(12, 16, 0, 0),
            )
            self._shapes_html = gui.add_html("")
        plots.dock_right()
        plots.set_width(430)

    def _mark_dirty(self, _event=None) -> None:
        self._dirty = True

    def _frame_camera(self, client, what: str) -> None:
        """Point the client's camera down -z at the fiber region (full bed height) or the whole bed."""
        if client is None:
            return
        Lx, Ly = self.info["L_x"], self.info["L_y"]
        cam = client.camera
        aspect = cam.image_width / cam.image_height if cam.image_height > 0 else 1.5
        if what == "bed":
            cx, width, height = Lx / 2, Lx * 1.04, Ly * 1.1
        else:  # the full bed height around the fiber
            cx, width, height = self._fiber_center_x(), 0.0, Ly * 1.12
        cy = Ly / 2
        fov = cam.fov if cam.fov > 0 else math.radians(75)
        dist = max(height / 2, width / (2 * aspect)) / math.tan(fov / 2)
        with client.atomic():
            cam.up_direction = (0.0, 1.0, 0.0)
            cam.position = (cx, cy, dist)  # then look_at: setting position moves look_at along
            cam.look_at = (cx, cy, 0.0)

    # ------------------------------------------------------------------ loop
    def _loop(self) -> None:
        while not self._stop.is_set():
            start = time.perf_counter()
            try:
                self._tick()
            except Exception:  # keep the viewer alive through a bad frame
                traceback.print_exc()
            self._stop.wait(max(0.0, 1.0 / FPS - (time.perf_counter() - start)))

    def _tick(self) -> None:
        frame, history = self.source.poll(self._window.value)
        now = time.perf_counter()
        panels_due = now - self._last_panels >= 1.0 / PANEL_HZ
        if frame is not None and (frame is not self._frame or self._dirty):
            forced = self._dirty or not self.source.running
            self._frame, self._dirty = frame, False
            with self.server.atomic():
                self._draw_scene(frame)
                if forced or panels_due:
                    self._draw_panels(frame, history)
            self.server.flush()
            if forced or panels_due:
                self._last_panels = now
        if panels_due:
            self._info_md.content = self._info_text(self._frame)
            series = self.source.series()
            if len(series[0]) != self._n_series:
                self._n_series = len(series[0])
                self._plot_series(*series)

    # ------------------------------------------------------------------ draw
    def _shift_x(self, frame: Frame) -> float:
        """x offset applied to everything drawn: the driven node at the box centre when following,
        else whole periods so that the fiber lies over the box."""
        Lx = self.info["L_x"]
        x_driven = frame.nodes[frame.driven_node, 0]
        if self._follow.value:
            return x_driven - Lx / 2
        return math.floor(x_driven / Lx) * Lx

    def _fiber_center_x(self) -> float:
        if self._frame is None or self._follow.value:
            return self.info["L_x"] / 2
        return float(self._frame.nodes[self._frame.driven_node, 0] - self._shift_x(self._frame))

    def _draw_scene(self, frame: Frame) -> None:
        Lx = self.info["L_x"]
        shift = self._shift_x(frame)
        grains = np.array(frame.grain_pos, np.float64)
        grains[:, 0] = np.mod(grains[:, 0] - shift, Lx)
        self._draw_grains(frame, grains)
        nodes = np.array(frame.nodes, np.float64)
        nodes[:, 0] -= shift
        segments = np.stack([nodes[:-1], nodes[1:]], axis=1)
        self._outline.points = _xyz(segments, Z_FIBER - 0.02)
        self._fiber.points = _xyz(segments, Z_FIBER)
        self._joints.points = _xyz(nodes, Z_NODES)
        self._driven.points = _xyz(nodes[frame.driven_node][None], Z_NODES + 0.01)
        self._draw_arrows(frame, nodes)
        if frame.top_wall is not None:
            self._top_wall.position = (0.0, frame.top_wall + 0.8, 0.0)
        self._top_wall.visible = frame.top_wall is not None

    def _draw_grains(self, frame: Frame, grains: np.ndarray) -> None:
        radius = np.asarray(frame.grain_radius, np.float64)
        if sum(len(idx) for idx, _ in self._grain_classes) != len(radius):
            self._make_grain_classes(radius)
        mode = self._color_by.value
        values = {"speed": frame.grain_speed, "contact force": frame.grain_force}.get(mode)
        if values is None:
            colors = None
            self._set_colorbar(mode, None)
        else:
            values = np.asarray(values, np.float64)
            top = float(np.percentile(values, 99)) if len(values) else 0.0
            vmax = self._vmax[mode]
            self._vmax[mode] = vmax = top if vmax == 0 else 0.8 * vmax + 0.2 * top
            colors = colormap(values, vmax)
            self._set_colorbar(mode, vmax)
        for idx, cloud in self._grain_classes:
            cloud.points = _xyz(grains[idx], Z_GRAINS)
            cloud.colors = np.broadcast_to(UNIFORM_RGB, (len(idx), 3)) if colors is None else colors[idx]

    def _make_grain_classes(self, radius: np.ndarray) -> None:
        """One point cloud per size class (viser has one point size per cloud)."""
        for _, cloud in self._grain_classes:
            cloud.remove()
        edges = np.quantile(radius, np.linspace(0, 1, N_SIZE_CLASSES + 1))
        cls = np.clip(np.searchsorted(edges, radius, side="right") - 1, 0, N_SIZE_CLASSES - 1)
        self._grain_classes = []
        for k in range(N_SIZE_CLASSES):
            idx = np.flatnonzero(cls == k)
            if len(idx) == 0:
                continue
            cloud = self.server.scene.add_point_cloud(
                f"/grains/size{k}", np.zeros((len(idx), 3), np.float32), UNIFORM_RGB,
                point_size=float(radius[idx].mean()), point_shape="circle", precision="float32",
            )
            self._grain_classes.append((idx, cloud))

    def _set_colorbar(self, mode: str, vmax: float | None) -> None:
        key = (mode, None if vmax is None else float(f"{vmax:.2g}"))
        if key == self._colorbar_key:
            return
        self._colorbar_key = key
        if vmax is None:
            text = "uniform colour" if mode == "uniform" else f"{mode}: not available for this run"
            self._colorbar.content = f'<div style="font-size:12px;opacity:.7">{text}</div>'
            return
        unit = "√(gd)" if mode == "speed" else "mg"
        stops = ", ".join(_css(c) for c in CMAP.astype(int))
        self._colorbar.content = (
            '<div style="font-size:12px;display:flex;align-items:center;gap:6px">'
            f'<span>0</span><div style="flex:1;height:10px;border-radius:3px;'
            f'background:linear-gradient(to right,{stops})"></div><span>{key[1]:g}</span></div>'
            f'<div style="font-size:11px;opacity:.7;text-align:center">grain {mode} / {unit}</div>'
        )

    def _draw_arrows(self, frame: Frame, nodes: np.ndarray) -> None:
        force = np.asarray(frame.segment_force, np.float64)
        # at scale 1, the hydrostatic force on a segment, rho g h d_f (per unit thickness d), is 2 d long
        info = self.info
        scale = 2.0 / (info.get("rho", RHO_DEFAULT) * info["h"] * info["d_f"]) * self._arrow_scale.value
        mid = 0.5 * (nodes[:-1] + nodes[1:])
        # segment_force holds (f_d, f_l): f_d opposes the drag (+x), so its arrow points along -x
        for handle, axis, sign in ((self._drag_arrows, 0, -1.0), (self._lift_arrows, 1, 1.0)):
            end = mid.copy()
            end[:, axis] += sign * force[:, axis] * scale
            points = _xyz(np.stack([mid, end], axis=1), Z_ARROWS)
            points[np.abs(force[:, axis] * scale) < 1e-6] = (0.0, 0.0, -5e3)  # no force: out of sight
            handle.points = points
            handle.visible = self._show_arrows.value

    def _draw_panels(self, frame: Frame, history: list) -> None:
        nodes = np.asarray(frame.nodes, np.float64)
        seg = np.linalg.norm(np.diff(nodes, axis=0), axis=1)
        s = np.cumsum(seg) - 0.5 * seg
        force = np.mean([h[2] for h in history], axis=0) if history else np.asarray(frame.segment_force)
        self._profile_plot.data = (s, force[:, 0].astype(float), force[:, 1].astype(float))
        self._shapes_html.content = self._shapes_svg(history, frame)

    def _plot_series(self, x: np.ndarray, drag: np.ndarray, lift: np.ndarray) -> None:
        """F_d, F_l against displacement, the steady window shaded (padded so that it always shows)."""
        lo, hi = self.info["steady_from"], self.info["steady_to"]
        end = max(hi, self.source.x_end, x[-1] if len(x) else 0.0)
        eps = 1e-6 * max(end, 1.0)
        xs = np.unique(np.concatenate([x, [0.0, lo - eps, lo, hi, hi + eps, end]]))
        if len(x) >= 1:
            fd = np.interp(xs, x, drag, left=np.nan, right=np.nan)
            fl = np.interp(xs, x, lift, left=np.nan, right=np.nan)
        else:
            fd = fl = np.full(len(xs), np.nan)
        window = ((xs >= lo) & (xs <= hi)).astype(float)
        values = np.concatenate([[0.0], drag, lift])
        extent = np.full(len(xs), values.min())
        extent[-1] = values.max()
        self._force_plot.data = (xs, window, extent, fd, fl)

    def _shapes_svg(self, history: list, frame: Frame) -> str:
        """Fiber shapes of the history window, each relative to its driven node (paper Fig. 1b)."""
        L_f, d_f = self.info["L_f"], self.info["d_f"]
        half = 0.5 * L_f + d_f
        k = frame.driven_node
        shapes = [np.asarray(h[1], float) for h in history] or [np.asarray(frame.nodes, float)]
        lines = []
        for i, nodes in enumerate(shapes):
            rel = nodes - nodes[k]
            age = (len(shapes) - 1 - i) / max(len(shapes) - 1, 1)
            gray = int(40 + 170 * age)
            pts = " ".join(f"{x:.3f},{-y:.3f}" for x, y in rel)
            lines.append(f'<polyline points="{pts}" stroke="rgb({gray},{gray},{gray})" stroke-opacity=".6"/>')
        span = history[-1][0] - history[0][0] if len(history) > 1 else 0.0
        count = f"{len(shapes)} shape" + "s" * (len(shapes) > 1)
        return (
            '<div style="font-size:13px;font-weight:600;text-align:center">Fiber shapes '
            f'<span style="font-weight:400;opacity:.7">(last {span:.1f} d, {count}, '
            'relative to the driven node)</span></div>'
            f'<svg viewBox="{-half:.3f} {-half:.3f} {2 * half:.3f} {2 * half:.3f}" style="display:block;'
            'margin:auto;height:280px;max-width:100%;aspect-ratio:1;background:#fafafa;border:1px solid #ddd">'
            f'<line x1="{-half}" y1="0" x2="{half}" y2="0" stroke="#ccc" stroke-width="{d_f / 8}"/>'
            f'<line x1="0" y1="{-half}" x2="0" y2="{half}" stroke="#ccc" stroke-width="{d_f / 8}"/>'
            f'<g fill="none" stroke-width="{0.6 * d_f}" stroke-linecap="round" stroke-linejoin="round">'
            + "".join(lines)
            + f'</g><circle cx="0" cy="0" r="{0.6 * d_f}" fill="{_css(DRIVEN_RGB)}"/></svg>'
        )

    def _info_text(self, frame: Frame | None) -> str:
        info = self.info
        step = frame.step if frame is not None else info.get("step")
        disp = frame.displacement if frame is not None else info.get("displacement")
        rows = [
            ("config", f"**{info.get('name', '?')}**"),
            ("L_f", _fmt(info.get("L_f"), " d")),
            ("η", _fmt(info.get("eta"))),
            ("χ", _fmt(info.get("chi"))),
            ("h", _fmt(info.get("h"), " d")),
            ("bed", f"{_fmt(info.get('L_x'))} × {_fmt(info.get('L_y'))} d, "
                    f"{_fmt(info.get('n_grains'))} grains"),
            ("step", _fmt(step)),
            ("displacement", _fmt(disp, " d")),
            ("steps/s", _fmt(None if info.get("steps_per_s") is None else round(info["steps_per_s"]))),
        ]
        return "| | |\n|---|---|\n" + "\n".join(f"| {k} | {v} |" for k, v in rows)

    # ------------------------------------------------------------- lifecycle
    def stop(self) -> None:
        """Stop the redraw thread, the server and the source."""
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=5)
        self.server.stop()
        self.source.close()


def _css(rgb) -> str:
    return f"rgb({int(rgb[0])},{int(rgb[1])},{int(rgb[2])})"


class LiveSource:
    """Frames of a running simulation through its FrameBuffer; keeps recent fiber shapes."""

    running = True

    def __init__(self, buffer: FrameBuffer):
        self.buffer = buffer
        self.info = buffer.info
        self.x_end = float(max(buffer.info.get("steady_to", 0.0), buffer.info.get("distance", 0.0)))
        self._history: deque = deque()
        self._last: Frame | None = None

    def attach(self, app: ViewerApp) -> None:
        self._server = app.server

    def poll(self, window: float):
        if self._server.get_clients():  # nobody watching: the simulation builds no frames
            self.buffer.request()
        frame = self.buffer.latest()
        if frame is not None and frame is not self._last:
            self._last = frame
            h = self._history
            if h and frame.displacement < h[-1][0]:  # a new run or a rewind
                h.clear()
            if not h or frame.displacement - h[-1][0] >= HISTORY_SPACING:
                h.append((frame.displacement, np.array(frame.nodes), np.array(frame.segment_force)))
            while h and h[0][0] < frame.displacement - HISTORY_MAX:
                h.popleft()
        if frame is None:
            return None, []
        return frame, [e for e in self._history if e[0] >= frame.displacement - window]

    def series(self):
        return self.buffer.series()

    def close(self) -> None:
        pass


def serve_live(buffer: FrameBuffer, host: str = "127.0.0.1", port: int = 8080) -> ViewerApp:
    """Serve a viewer of the run behind `buffer`; returns at once (the viewer runs in a daemon thread).

    buffer.info must already hold L_x, L_y, d_f, h, n_nodes, steady_from and steady_to.
    port=0 takes a free port (see ViewerApp.url).
    """
    app = ViewerApp(LiveSource(buffer), host=host, port=port)
    print(f"warpfiber viewer: {app.url}", flush=True)
    return app


def serve_replay(path: str, host: str = "127.0.0.1", port: int = 8080, block: bool = True) -> ViewerApp:
    """Serve a replay of the HDF5 run at `path` (also while another process still writes it).

    With block=True, waits until Ctrl-C and then stops the server.
    """
    from .replay import ReplaySource

    app = ViewerApp(ReplaySource(path), host=host, port=port)
    print(f"warpfiber viewer: {app.url}  (replay of {path})", flush=True)
    if block:
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            app.stop()
    return app
