"""The sutm viewer: a viser web app replaying one run from its MCAP file.

`serve(mcap_path, host, port, block)` loads the run once (`mcap_reader.load_run`), builds the
whole scene with numpy (`ViewerApp`), and serves it. Per-frame work during playback is three
node updates (vehicle marker, its ellipsoid, the time read-out).

Scene (z up): ground grid, buildings (true footprints, solid; buildings the tube violates are
tinted), per outer planner iteration the buffered footprints (translucent), the RRT tree and
the best path; desired, nominal and repaired trajectories; kept Monte Carlo samples; the
beta-ellipsoid tube (batched meshes of a low-poly unit icosphere with per-instance positions,
quaternions and scales; violating ellipsoids in a red one); start and goal markers; the vehicle
with its current ellipsoid.
"""

from __future__ import annotations

import errno
import html
import ipaddress
import math
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import viser

from . import geometry as geo
from .mcap_reader import RunData, Trajectory, Tube, ViewerError, _one_line, load_run

# Colours (RGB 0-255).
BUILDING = (148, 156, 170)
BUILDING_HIT = (196, 120, 110)
BUFFER = (255, 150, 40)
DESIRED = (40, 100, 235)
NOMINAL = (20, 150, 70)
REPAIRED = (150, 50, 200)
SAMPLES = (130, 140, 185)
TUBE = (245, 150, 20)
TUBE_FINAL = (90, 170, 240)
VIOLATING = (225, 30, 30)
TREE = (178, 182, 192)
PLANNER_PATH = (220, 40, 150)
START = (30, 170, 70)
GOAL = (215, 60, 40)
VEHICLE = (25, 25, 35)
CURRENT = (0, 190, 230)

# "toon3" compiles faster in software WebGL but bands badly on large flat building faces.
MATERIAL = "standard"
CAMERA_FOV = math.radians(50.0)  # vertical; viser's 75 deg default distorts the scene edges
TABLE_ROWS = 8  # obstacles listed in the panel, closest first
SPEEDS = ("0.25x", "0.5x", "1x", "2x", "4x", "8x", "16x")
# Software WebGL (SwiftShader: headless CI, machines without a GPU) falls off a cliff above ~150k
# triangles (measured: 3 batched meshes of 900 80-face icospheres ~2 fps, 20-face ones ~30 fps), so
# each tube is strided to MAX_TUBE_INSTANCES (violating ellipsoids kept) and the unit sphere is an
# icosahedron when the default-visible tubes would exceed TUBE_TRIANGLE_BUDGET.
MAX_TUBE_INSTANCES = 600
TUBE_TRIANGLE_BUDGET = 60_000
# Fat-line segments are the costliest primitive in software WebGL (27k segments: ~2 fps); long
# polylines are strided to these budgets (endpoints kept).
MAX_LINE_SEGMENTS = 3000
MAX_SAMPLE_SEGMENTS = 6000


@dataclass
class Layer:
    """A toggleable group of scene nodes; per-iteration nodes show only for the selected iteration."""

    label: str
    checkbox: viser.GuiCheckboxHandle | None = None
    nodes: list = field(default_factory=list)
    per_iteration: dict[int, list] = field(default_factory=dict)
    default: bool = True

    @property
    def on(self) -> bool:
        return self.checkbox.value if self.checkbox is not None else self.default

    def apply(self, iteration: int | None) -> None:
        for n in self.nodes:
            n.visible = self.on
        for m, nodes in self.per_iteration.items():
            for n in nodes:
                n.visible = self.on and m == iteration


def _fmt(x, unit: str = "", digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "—"
    return f"{x:.{digits}f}{unit}"


def _tube_instances(tube: Tube, min_scale: float, limit: int = MAX_TUBE_INSTANCES):
    """Indices of the ellipsoids to draw (strided to `limit`, violating ones always kept)."""
    n = len(tube)
    idx = np.arange(n)
    if n > limit:
        stride = int(math.ceil(n / limit))
        keep = np.zeros(n, bool)
        keep[::stride] = True
        keep |= tube.violating
        idx = idx[keep]
    ok = np.all(np.isfinite(tube.center[idx]), axis=1) & np.all(np.isfinite(tube.semi_axes[idx]), axis=1)
    idx = idx[ok]
    scales = np.maximum(tube.semi_axes[idx], min_scale)
    quats = tube.quat_wxyz[idx].copy()
    bad = ~np.all(np.isfinite(quats), axis=1) | (np.linalg.norm(quats, axis=1) < 1e-9)
    quats[bad] = (1.0, 0.0, 0.0, 0.0)
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    return idx, scales, quats


class ViewerApp:
    """Scene and GUI for one run on a ViserServer; thread-safe playback."""

    def __init__(self, server: viser.ViserServer, run: RunData, fps: float = 20.0):
        self.server = server
        self.run = run
        self.fps = fps
        self.layers: dict[str, Layer] = {}
        self.iteration: int | None = run.replan[-1].m if run.replan else None
        self.playing = False
        self._play_time = 0.0
        self._stop = threading.Event()
        self._lock = threading.RLock()
        self.step = 0

        lo, hi = run.bounds()
        self.lo, self.hi = lo, hi
        span = float(np.linalg.norm(hi - lo))
        self.marker_radius = max(0.4, 0.01 * span)
        n_inst = sum(min(len(tb), MAX_TUBE_INSTANCES) for tb in (run.tube, run.tube_final) if tb is not None)
        self._unit_sphere = geo.icosphere(1 if n_inst * 80 <= TUBE_TRIANGLE_BUDGET else 0)

        t0 = time.perf_counter()
        server.scene.set_up_direction("+z")
        server.gui.configure_theme(control_width="medium", show_logo=False, show_share_button=False,
                                   brand_color=(40, 100, 235))
        server.gui.main_panel.dock_right()
        self._frame_camera()
        with server.atomic():
            self._build_scene()
            self._build_gui()
            self.set_step(0)
        self.build_seconds = time.perf_counter() - t0
        self._thread = threading.Thread(target=self._playback_loop, name="sutm-viewer-playback", daemon=True)
        self._thread.start()

    # ---------------------------------------------------------------- scene
    def _frame_camera(self) -> None:
        cam = self.server.initial_camera
        cam.fov = fov = CAMERA_FOV
        # Side view for open-field flights; a steeper one over buildings, which would hide the paths.
        direction = (-0.3, -0.8, 1.5) if self.run.obstacles else (-0.8, -1.0, 0.45)
        pos, look = geo.camera_pose(self.lo, self.hi, fov, direction=direction)
        self.camera_position, self.camera_look_at = pos, look
        cam.look_at = tuple(look)
        cam.position = tuple(pos)
        cam.up = (0.0, 0.0, 1.0)

    def _layer(self, key: str, label: str, default: bool = True) -> Layer:
        if key not in self.layers:
            self.layers[key] = Layer(label=label, default=default)
        return self.layers[key]

    def _build_scene(self) -> None:
        run, scene = self.run, self.server.scene
        lo, hi = self.lo, self.hi

        # Ground grid around everything, on z = 0 (or below the lowest point).
        extent = float(np.max(hi[:2] - lo[:2]))
        size = np.full(2, extent * 1.3 + 10.0)
        cell = geo.nice_step(float(max(size)), 20)
        center = 0.5 * (lo[:2] + hi[:2])
        grid = scene.add_grid("/ground", width=float(size[0]), height=float(size[1]), plane="xy",
                              cell_size=cell, section_size=cell * 5, cell_color=(225, 228, 232),
                              section_color=(190, 195, 205), position=(float(center[0]), float(center[1]),
                                                                       float(min(0.0, lo[2]))),
                              fade_distance=float(max(size)) * 4, shadow_opacity=0.0)
        self._layer("grid", "Ground grid").nodes.append(grid)

        # Buildings: true footprints, solid; the ones the beta-tube touches tinted.
        hit = set()
        for scan in (run.scan_final or run.scan,):
            for o in (scan or {}).get("obstacles", []):
                if o.get("first_violation_t") is not None:
                    hit.add(o["name"])
        groups = {False: [], True: []}
        for o in run.obstacles:
            groups[o.name in hit].append(geo.extrude(o.footprint, o.z_min, o.z_max))
        buildings = self._layer("buildings", "Buildings")
        for is_hit, meshes in groups.items():
            if meshes:
                v, f = geo.merge(meshes)
                buildings.nodes.append(scene.add_mesh_simple(
                    f"/buildings/{'violated' if is_hit else 'clear'}", v, f,
                    color=BUILDING_HIT if is_hit else BUILDING, flat_shading=True, material=MATERIAL,
                    side="double", cast_shadow=False, receive_shadow=False))
        if run.obstacles:
            labels = self._layer("labels", "Building names", default=len(run.obstacles) <= 12)
            for o in run.obstacles:
                c = np.nanmean(o.footprint, axis=0)
                labels.nodes.append(scene.add_label(f"/labels/{o.name}", o.name, anchor="bottom-center",
                                                    position=(float(c[0]), float(c[1]), o.z_max + 0.5),
                                                    font_screen_scale=0.8))

        # Trajectories.
        nom = run.nominal
        self._line("desired", "Desired", nom.desired, DESIRED, 2.0)
        self._line("nominal", "Nominal", nom.position, NOMINAL, 3.0)
        if run.nominal_final is not None:
            self._line("repaired", "Repaired", run.nominal_final.position, REPAIRED, 3.5)
            self._line("repaired_desired", "Repaired desired", run.nominal_final.desired, REPAIRED, 1.5,
                       default=False)
        elif run.replan_result and run.replan_result.get("waypoints"):
            wp = np.array(run.replan_result["waypoints"], dtype=float).reshape(-1, 3)
            self._line("repaired", "Repaired plan", wp, REPAIRED, 3.5)

        if run.mc_samples is not None and run.mc_samples.size:
            S, K = run.mc_samples.shape[:2]
            stride = max(1, int(math.ceil(S * (K - 1) / MAX_SAMPLE_SEGMENTS)))
            seg = geo.many_polylines(run.mc_samples[:, geo.stride_index(K, stride)])
            if len(seg):
                self._layer("samples", "MC samples").nodes.append(scene.add_line_segments(
                    "/mc_samples", seg, SAMPLES, thickness=1.0, thickness_units="screen"))

        # beta-ellipsoid tubes.
        if run.tube is not None and len(run.tube):
            self._tube("tube", "β-tube" + (" (original)" if run.tube_final is not None else ""),
                       "/tube/original", run.tube, TUBE)
        if run.tube_final is not None and len(run.tube_final):
            self._tube("tube_final", "β-tube (repaired)", "/tube/final", run.tube_final, TUBE_FINAL)

        # Planner evolution, per outer iteration.
        if run.replan:
            buf = self._layer("buffers", "Buffers")
            tree = self._layer("tree", "RRT tree")
            path = self._layer("planner_path", "Planner path")
            itube = self._layer("iteration_tube", "Iteration tube", default=False)
            obst = {o.name: o for o in run.obstacles}
            for it in run.replan:
                meshes = []
                for i, fp in enumerate(it.buffered_footprints):
                    b = it.buffers[i] if i < len(it.buffers) else np.nan
                    if not len(fp) or (np.isfinite(b) and b <= 1e-3):
                        continue  # no buffer: the footprint itself
                    o = obst.get(it.obstacle_names[i]) if i < len(it.obstacle_names) else None
                    # The planner buffers footprints only (2D at its altitude): same heights as the
                    # building, a hair taller so the tops do not z-fight.
                    z0 = o.z_min if o else 0.0
                    z1 = o.z_max if o else 2.0 * it.altitude
                    meshes.append(geo.extrude(fp, z0 - 0.02, z1 + max(0.05, 0.003 * (z1 - z0))))
                if meshes:
                    v, f = geo.merge(meshes)
                    buf.per_iteration.setdefault(it.m, []).append(scene.add_mesh_simple(
                        f"/replan/{it.m}/buffers", v, f, color=BUFFER, opacity=0.22, flat_shading=True,
                        material=MATERIAL, side="double", cast_shadow=False, receive_shadow=False))
                if len(it.tree_edges):
                    pts = geo.lift(it.tree_edges, it.altitude).astype(np.float32)
                    tree.per_iteration.setdefault(it.m, []).append(scene.add_line_segments(
                        f"/replan/{it.m}/tree", pts, TREE, thickness=1.0, thickness_units="screen"))
                if len(it.path) >= 2:
                    seg = geo.polyline_segments(geo.lift(it.path, it.altitude))
                    path.per_iteration.setdefault(it.m, []).append(scene.add_line_segments(
                        f"/replan/{it.m}/path", seg, PLANNER_PATH, thickness=4.0, thickness_units="screen"))
                if it.tube is not None and len(it.tube):
                    nodes = self._tube_nodes(f"/replan/{it.m}/tube", it.tube, TUBE_FINAL)
                    if nodes:
                        itube.per_iteration.setdefault(it.m, []).extend(nodes)

        # Start and goal of the (original) desired path.
        markers = self._layer("markers", "Start / goal")
        des = nom.desired[np.all(np.isfinite(nom.desired), axis=1)]
        if not len(des):
            des = nom.position
        goal = des[-1]
        if run.replan_result and run.replan_result.get("waypoints"):
            wp = np.array(run.replan_result["waypoints"], dtype=float).reshape(-1, 3)
            if len(wp) and np.all(np.isfinite(wp[-1])):
                goal = wp[-1]
        r = self.marker_radius
        for name, p, color in (("start", des[0], START), ("goal", goal, GOAL)):
            markers.nodes.append(scene.add_icosphere(f"/markers/{name}", radius=r * 1.3, color=color,
                                                     subdivisions=2, material=MATERIAL,
                                                     position=tuple(map(float, p))))
            markers.nodes.append(scene.add_label(f"/markers/{name}_label", name, anchor="bottom-center",
                                                 position=(float(p[0]), float(p[1]), float(p[2]) + 2.2 * r)))

        # Vehicle and its current ellipsoid.
        vehicle = self._layer("vehicle", "Vehicle")
        self.vehicle = scene.add_icosphere("/vehicle/marker", radius=0.35 * r, color=VEHICLE, subdivisions=2,
                                           material=MATERIAL)
        v, f = geo.icosphere(2)
        self.current_ellipsoid = scene.add_mesh_simple("/vehicle/ellipsoid", v, f, color=CURRENT, opacity=0.45,
                                                       material=MATERIAL, cast_shadow=False, receive_shadow=False)
        vehicle.nodes += [self.vehicle, self.current_ellipsoid]

    def _line(self, key, label, points, color, thickness, default=True) -> None:
        n = len(points)
        stride = max(1, int(math.ceil((n - 1) / MAX_LINE_SEGMENTS)))
        seg = geo.polyline_segments(np.asarray(points)[geo.stride_index(n, stride)])
        if len(seg):
            self._layer(key, label, default).nodes.append(self.server.scene.add_line_segments(
                f"/paths/{key}", seg, color, thickness=thickness, thickness_units="screen"))

    def _tube_nodes(self, name: str, tube: Tube, color) -> list:
        """The tube as two batched meshes (clear, violating), one colour and opacity each.

        Per-instance opacities make three.js render batched meshes at well under 1 fps in
        software WebGL (measured: 900 instances 0.3 fps vs 24 fps with one opacity), so
        violating ellipsoids go into their own mesh instead.
        """
        idx, scales, quats = _tube_instances(tube, min_scale=1e-3)
        v, f = self._unit_sphere
        nodes = []
        for kind, sel, rgb, opacity in (("clear", ~tube.violating[idx], color, 0.18),
                                        ("violating", tube.violating[idx], VIOLATING, 0.5)):
            if not np.any(sel):
                continue
            nodes.append(self.server.scene.add_batched_meshes_simple(
                f"{name}/{kind}", v, f, batched_wxyzs=quats[sel].astype(np.float32),
                batched_positions=tube.center[idx][sel].astype(np.float32),
                batched_scales=scales[sel].astype(np.float32), batched_colors=rgb, opacity=opacity, lod="off",
                material=MATERIAL, cast_shadow=False, receive_shadow=False))
        return nodes

    def _tube(self, key, label, name, tube, color) -> None:
        nodes = self._tube_nodes(name, tube, color)
        if nodes:
            self._layer(key, label).nodes.extend(nodes)

    # ---------------------------------------------------------------- plans
    def plan(self) -> tuple[Trajectory, Tube | None]:
        """The trajectory and tube the vehicle replays (repaired if chosen and present)."""
        if self.run.nominal_final is not None and getattr(self, "plan_choice", None) is not None \
                and self.plan_choice.value == "repaired":
            return self.run.nominal_final, self.run.tube_final
        return self.run.nominal, self.run.tube

    # ---------------------------------------------------------------- GUI
    def _build_gui(self) -> None:
        gui, run = self.server.gui, self.run

        with gui.add_folder("Playback"):
            self.plan_choice = None
            if run.nominal_final is not None:
                self.plan_choice = gui.add_dropdown("Replay", ("repaired", "original"), initial_value="repaired")
                self.plan_choice.on_update(lambda _e: self._on_plan_change())
            n = len(self.plan()[0].t)
            self.time_slider = gui.add_slider("Time step", min=0, max=max(n - 1, 1), step=1, initial_value=0)
            self.time_text = gui.add_text("Time", "", disabled=True)
            self.play_button = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
            self.speed = gui.add_dropdown("Speed", SPEEDS, initial_value="1x")
            self.loop = gui.add_checkbox("Loop", True)
            self.time_slider.on_update(self._on_slider)
            self.play_button.on_click(lambda _e: self.toggle_play())

            self.iteration_slider = None
            if run.replan:
                ms = [it.m for it in run.replan]
                self.iteration_slider = gui.add_slider("Outer iteration", min=min(ms), max=max(max(ms), min(ms) + 1),
                                                       step=1, initial_value=self.iteration)
                self.iteration_text = gui.add_markdown("")
                self.iteration_slider.on_update(lambda e: self.set_iteration(int(e.target.value)))

        with gui.add_folder("Run"):
            gui.add_html(self._verdict_html())
            gui.add_markdown(self._info_markdown())

        with gui.add_folder("Position σ(t): LC (solid) vs MC (dashed)"):
            self.plots = self._sigma_plots()

        with gui.add_folder("Layers"):
            for key, layer in self.layers.items():
                if not layer.nodes and not layer.per_iteration:
                    continue
                layer.checkbox = gui.add_checkbox(layer.label, layer.default)
                layer.checkbox.on_update(lambda _e, lay=layer: lay.apply(self.iteration))
                layer.apply(self.iteration)

        if run.replan:
            self.set_iteration(self.iteration)

    def _verdict_html(self) -> str:
        v = self.run.verdict
        color = {"SAFE": "#138a3a", "UNSAFE": "#c62020", "ERROR": "#b35c00"}.get(v.upper(), "#666")
        name = html.escape(self.run.name)
        note = ""
        if self.run.replan_result is not None and self.run.scan is not None and not self.run.scan.get("safe", True):
            note = " <span style='font-size:0.6em;color:#666;font-weight:400'>after replanning</span>"
        err = ""
        if self.run.error:
            err = (f'<div style="color:#b35c00;font-size:0.85em">{html.escape(str(self.run.error.get("message", "")))}'
                   f"</div>")
        return (f'<div style="padding:4px 2px"><div style="font-size:0.95em;color:#444">{name}</div>'
                f'<div style="font-size:1.5em;font-weight:700;color:{color}">{html.escape(v)}{note}</div>{err}</div>')

    def _info_markdown(self) -> str:
        run = self.run
        s = run.scenario
        head = f"**{s.get('vehicle', '?')}**, β = {s.get('beta', '?')}"
        if run.summary and run.summary.get("duration_s") is not None:
            head += f", {_fmt(float(run.summary['duration_s']), ' s', 1)} flight"
        if run.mc_summary:
            head += f", {run.mc_summary.get('runs', '?')} MC runs"
        lines = [head]
        if run.replan_result:
            rr = run.replan_result
            lines.append(f"**Replanned**: {rr.get('iterations', '?')} outer iterations, "
                         f"length {_fmt(rr.get('length'), ' m', 1)}, {rr.get('verdict', '')}"
                         + (f" ({rr['reason']})" if rr.get("reason") else ""))
        stages = (run.summary or {}).get("stage_seconds") or {}
        if stages:
            lines.append("**Stages**: " + ", ".join(
                f"{k} {_fmt(float(v) * 1e3 if v is not None else None, ' ms', 0)}" for k, v in stages.items()))
        out = "  \n".join(lines)
        scan = run.scan_final or run.scan
        obst = (scan or {}).get("obstacles") or []
        if obst:
            ordered = sorted(obst, key=lambda o: (o.get("clearance") is None, o.get("clearance") or 0.0))
            rows = ["", "", "| obstacle | clearance | c\\*²/c² | tube inside |", "|:--|--:|--:|:--|"]
            for o in ordered[:TABLE_ROWS]:
                fv, lv = o.get("first_violation_t"), o.get("last_violation_t")
                when = f"{_fmt(fv, '', 1)}–{_fmt(lv, ' s', 1)}" if fv is not None else "never"
                rows.append(f"| {o['name']} | {_fmt(o.get('clearance'), ' m')} | {_fmt(o.get('min_ratio'))} "
                            f"| {when} |")
            if len(ordered) > TABLE_ROWS:
                rows.append(f"| … {len(ordered) - TABLE_ROWS} more | | | |")
            out += "\n".join(rows)
        elif scan is not None:
            out += "  \nNo obstacles."
        return out

    def _sigma_plots(self) -> list:
        run, gui = self.run, self.server.gui
        if run.lc is None and run.mc is None:
            gui.add_markdown("No covariance data in this run.")
            return []
        base = run.lc if run.lc is not None else run.mc
        t = np.asarray(base.t, float)
        data, series = [t], [{"label": "t [s]"}]
        for axis, name, color in ((0, "x", "#d62728"), (1, "y", "#2ca02c"), (2, "z", "#1f77b4")):
            if run.lc is not None:
                data.append(np.nan_to_num(run.lc.sigma[:, axis]))
                series.append({"label": f"LC {name}", "stroke": color, "width": 2})
            if run.mc is not None:
                data.append(np.interp(t, run.mc.t, np.nan_to_num(run.mc.sigma[:, axis])))
                series.append({"label": f"MC {name}", "stroke": color, "width": 1.5, "dash": (5, 4)})
        plot = gui.add_uplot(tuple(np.asarray(d, float) for d in data), tuple(series),
                             title="position σ [m] vs t [s]", height=230, scales={"x": {"time": False}})
        return [plot]

    # ---------------------------------------------------------------- state updates
    def set_step(self, k: int) -> None:
        """Move the vehicle marker and its ellipsoid to time step k of the replayed plan."""
        traj, tube = self.plan()
        n = len(traj.t)
        if n == 0:
            return
        k = int(min(max(k, 0), n - 1))
        with self._lock:
            self.step = k
            t = float(traj.t[k])
            p = traj.position[k]
            with self.server.atomic():
                if np.all(np.isfinite(p)):
                    self.vehicle.position = tuple(map(float, p))
                if tube is not None and len(tube):
                    j = int(np.clip(np.searchsorted(tube.t, t + 1e-9, side="right") - 1, 0, len(tube) - 1))
                    if np.all(np.isfinite(tube.center[j])) and np.all(np.isfinite(tube.semi_axes[j])):
                        q = tube.quat_wxyz[j]
                        self.current_ellipsoid.position = tuple(map(float, tube.center[j]))
                        self.current_ellipsoid.wxyz = tuple(map(float, q / np.linalg.norm(q)))
                        self.current_ellipsoid.scale = tuple(float(max(s, 1e-3)) for s in tube.semi_axes[j])
                        self.current_ellipsoid.color = VIOLATING if tube.violating[j] else CURRENT
                else:  # no tube for this plan: shrink rather than hide (the layer toggle owns visibility)
                    self.current_ellipsoid.scale = (1e-6, 1e-6, 1e-6)
                if hasattr(self, "time_text"):
                    self.time_text.value = f"{t:.2f} s of {float(traj.t[-1]):.2f} s (step {k}/{n - 1})"

    def _on_slider(self, event) -> None:
        k = int(event.target.value)
        if event.client is not None or not self.playing:
            traj, _ = self.plan()
            self._play_time = float(traj.t[min(k, len(traj.t) - 1)])
        self.set_step(k)

    def _on_plan_change(self) -> None:
        n = len(self.plan()[0].t)
        self.time_slider.max = max(n - 1, 1)
        self.set_step(min(self.step, n - 1))

    def set_iteration(self, m: int | None) -> None:
        """Show the planner state (buffers, tree, path, tube) of outer iteration m."""
        self.iteration = m
        for layer in self.layers.values():
            if layer.per_iteration:
                layer.apply(m)
        it = next((i for i in self.run.replan if i.m == m), None)
        if it is not None and getattr(self, "iteration_text", None) is not None:
            nonzero = [(n, float(b)) for n, b in zip(it.obstacle_names, it.buffers) if not (b <= 1e-3)]
            buf = ", ".join(f"{n} {_fmt(b, '', 1)}" for n, b in nonzero[:6]) + (" …" if len(nonzero) > 6 else "")
            if not nonzero:
                buf = f"none (all {len(it.buffers)} at 0)"
            cl = np.asarray(it.clearance, float)
            mincl = _fmt(float(np.nanmin(cl)), " m") if cl.size and np.any(np.isfinite(cl)) else "—"
            self.iteration_text.content = (f"iteration {it.m}: cost {_fmt(it.cost, ' m', 1)}, "
                                           f"min clearance {mincl}  \nbuffers [m]: {buf}")

    def toggle_play(self, playing: bool | None = None) -> None:
        self.playing = (not self.playing) if playing is None else bool(playing)
        traj, _ = self.plan()
        if self.playing and self.step >= len(traj.t) - 1:
            self.time_slider.value = 0
        self._play_time = float(traj.t[self.step])
        self.play_button.label = "Pause" if self.playing else "Play"
        self.play_button.icon = viser.Icon.PLAYER_PAUSE if self.playing else viser.Icon.PLAYER_PLAY

    def _playback_loop(self) -> None:
        last = time.monotonic()
        while not self._stop.wait(1.0 / self.fps):
            now = time.monotonic()
            dt, last = now - last, now
            if not self.playing:
                continue
            try:
                traj, _ = self.plan()
                speed = float(self.speed.value.rstrip("x"))
                self._play_time += dt * speed
                at_end = False
                if self._play_time > traj.t[-1]:
                    if self.loop.value:
                        self._play_time = float(traj.t[0])
                    else:
                        self._play_time = float(traj.t[-1])
                        at_end = True
                k = int(np.clip(np.searchsorted(traj.t, self._play_time, side="right") - 1, 0, len(traj.t) - 1))
                if k != self.time_slider.value:
                    self.time_slider.value = k
                if at_end:
                    self.toggle_play(False)
            except Exception:  # noqa: BLE001 - keep the loop alive; the server may be stopping
                if self._stop.is_set():
                    return

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)


def check_address(host: str, port: int) -> tuple[str, int]:
    """The (address, port) the viewer will listen on; ViewerError (one line) if it cannot.

    A taken port is an error (viser would silently move to the next one); port 0 picks a free one."""
    if not 0 <= int(port) <= 65535:
        raise ViewerError(f"port {port} is outside 0..65535")
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as exc:
        raise ViewerError(f"cannot resolve host {_one_line(repr(host))}: {_one_line(getattr(exc, 'strerror', None) or exc)}") from None
    family, _, _, _, addr = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as s:
        try:
            s.bind((addr[0], int(port)))
        except OSError as exc:
            if port and exc.errno == errno.EADDRINUSE:
                raise ViewerError(f"port {port} on {_one_line(host)} is taken (--port 0 picks a free one)") from None
            raise ViewerError(f"cannot listen on {_one_line(repr(host))}: {_one_line(exc.strerror or exc)}") from None
        return addr[0], s.getsockname()[1]


def is_loopback(address: str) -> bool:
    try:
        return ipaddress.ip_address(address.split("%")[0]).is_loopback
    except ValueError:
        return False


def listen_url(address: str, port: int) -> str:
    return f"http://[{address}]:{port}" if ":" in address else f"http://{address}:{port}"


def serve_app(mcap_path: str | Path, host: str = "127.0.0.1", port: int = 8080,
              verbose: bool = True) -> ViewerApp:
    """Load the run, start a ViserServer and build the viewer on it (non-blocking)."""
    run = load_run(mcap_path)
    address, port = check_address(host, port)
    if not is_loopback(address):
        sys.stderr.write(f"sutm view: warning: listening on {address} ({_one_line(host)}), beyond this "
                         f"machine: anyone who can reach port {port} can see the run\n")
    server = viser.ViserServer(host=host, port=port, label=f"sutm · {run.name}", verbose=verbose)
    try:
        app = ViewerApp(server, run)
    except BaseException:
        server.stop()
        raise
    server._sutm_viewer = app  # so callers holding only the server can reach the app
    return app


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


def serve(mcap_path: str | Path, host: str = "127.0.0.1", port: int = 8080, block: bool = True):
    """Serve the viewer for one run file; returns the ViserServer (after Ctrl-C if block=True).

    Raises mcap_reader.RunFileError (a ViewerError; one-line message) for a missing, truncated or
    foreign file, ViewerError for an address nothing can listen on. If the port is taken, viser
    is an error; port 0 takes a free one. Prints the address it really listens on.
    """
    app = serve_app(mcap_path, host, port)
    server = app.server
    if block:
        address, _ = check_address(host, 0)
        print(f"sutm view: {_one_line(app.run.name)} ({app.run.verdict}) at "
              f"{listen_url(address, server.get_port())} - Ctrl-C to stop", flush=True)
        previous = None
        if threading.current_thread() is threading.main_thread():
            previous = signal.signal(signal.SIGTERM, _raise_interrupt)  # stop cleanly on SIGTERM too
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            pass
        finally:
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)
            app.close()
            server.stop()
    return server
