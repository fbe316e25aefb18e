"""The sutm viewer: a viser web app replaying one run from its MCAP file.

`serve(mcap_path, host, port, block)` loads the run once (`mcap_reader.load_run`) and gives every
browser tab its own `ViewerApp` (its own layers, plan shown, camera and playback; stopped when the
tab leaves). Per-frame work during playback is two node updates (vehicle marker, its ellipsoid);
the slider, time read-out and seek box follow at 4 Hz (SLOW_HZ), the σ(t) cursor at 2 Hz (PLOT_HZ).

It opens on the story (`story.py`): when the declared plan is unsafe, the camera frames the
critical building and the violating part of the declared tube, that building is tinted, the
violating ellipsoids are vermillion, a marker sits at the first violation, and the panel lists
each violation with its times, the missing clearance and the Monte Carlo fraction of runs that
entered the building. The "Plan shown" switch (declared / each planner iteration / final)
changes scene, tint and panel together. Click a building for its figures. Colours: Okabe–Ito
(colour-blind safe), with a legend under the layer toggles.

Scene (z up): ground grid, buildings, per outer planner iteration the buffered footprints, the
RRT tree (off by default) and the best path; desired and nominal trajectories of the plan shown;
kept Monte Carlo samples (off by default); the β-ellipsoid tube (its clear stretches as translucent
swept envelopes, its violating ellipsoids as one opaque batched mesh of a low-poly icosphere); start and goal; the vehicle, kept at a
constant size on screen, with its current ellipsoid.
"""

from __future__ import annotations

import errno
import html
import ipaddress
import math
import os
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

from .glb import flat_lit_glb
from .story import (BUFFER, BUILDING, BUILDING_HIT, CURRENT, DESIRED, GOAL, NOMINAL, PLANNER_PATH, REPAIRED,
                    SAMPLES, START, TREE, TUBE, VEHICLE, VIOLATING, PlanView, _aabbs, hex_color, near_buildings,
                    plan_views, ray_pick, scene_bounds, story_box, verification)

# "toon3" compiles faster in software WebGL but bands badly on large flat building faces.
MATERIAL = "standard"
CAMERA_FOV = math.radians(50.0)  # vertical; viser's 75 deg default distorts the scene edges
TABLE_ROWS = 8  # obstacles listed in the panel, closest first
SPEEDS = ("0.25x", "0.5x", "1x", "2x", "4x", "8x", "16x")
# Software WebGL (SwiftShader: headless CI, machines without a GPU) falls off a cliff above ~150k
# triangles (measured: 3 batched meshes of 900 80-face icospheres ~2 fps, 20-face ones ~30 fps):
# tubes are swept envelopes strided to MAX_TUBE_RINGS rings, never one mesh per ellipsoid.
TUBE_OPACITY = 0.25  # the clear stretches' envelope
TUBE_SIDES = 12  # ring vertices of the tube's swept envelope
MAX_TUBE_RINGS = 400  # rings per tube envelope (strided beyond: a 9,901-sample tube is 237k triangles)
# Fat-line segments are the costliest primitive in software WebGL (27k segments: ~2 fps); long
# polylines are strided to these budgets (endpoints kept).
MAX_LINE_SEGMENTS = 3000
# Lighting: viser's default is an HDRI environment map (PMREM-filtered on the client) plus a
# directional light with three shadow cascades, i.e. three extra scene passes per frame. Neither
# adds anything to flat-shaded prisms, and in software WebGL they dominate the frame; "light" is
# viser's two directional lights without shadows plus an ambient term. Every light is evaluated
# for every shaded pixel, and viser's second light shines from below (on bottom faces nobody
# sees), so "sun" keeps only viser's main light (same direction and intensity, SUN_DIRECTION
# in the z-up world) plus the ambient term: the same look for half the per-pixel lighting.
# SUTM_VIEWER_LIGHTING=light (viser's two lights) or viser (its default) for comparisons.
LIGHTING = os.environ.get("SUTM_VIEWER_LIGHTING", "sun")
SUN_DIRECTION = (-0.2, 0.2, 1.0)  # towards the light; viser's default key light, z up
# Buildings and tube envelopes are drawn unlit with their flat lighting evaluated per face
# (`_flat_lit`, `viewer/glb.py`): in the browser test's software WebGL the buildings cost a lit
# page 18.6 -> 23.6 fps (no buildings at all: 25.6; medians of 3, same page). The bake's key light
# has more horizontal reach than the scene's sun, so walls of different orientation differ; roofs
# show about the legend's colour. SUTM_VIEWER_BAKED=0 draws them lit, as before (comparisons).
BAKED_LIGHT = os.environ.get("SUTM_VIEWER_BAKED", "1") != "0"
BAKE_LIGHT_DIRECTION = (-0.5, 0.35, 1.0)  # towards the light, z up
BAKE_AMBIENT, BAKE_DIFFUSE = 0.40, 0.50
# The ground grid as unlit quads 1/GRID_LINE_FRACTION of the grid's size wide (1-px screen-space
# lines cost 3-5 ms of a frame there, about 1/5 of the remaining frame), at the lines' old colours
# (unlit colours show ~1.25x brighter through three.js's output transform, hence the level).
GRID_LINE_FRACTION = 1500.0
GRID_LEVEL = 0.8
SLOW_HZ = 4.0  # time read-out, slider and marker size during playback (full rate when paused)
PLOT_HZ = 2.0  # the σ(t) cursor during playback: each move re-sends and redraws the whole plot
MAX_SAMPLE_SEGMENTS = 6000
# Polylines (desired, nominal, planner paths) are drawn Douglas–Peucker-simplified: a fat-line
# segment is a screen-space quad with a heavy vertex shader, and a 631-sample street flight
# is a handful of straight pieces. Tolerance: LINE_TOLERANCE of the scene's size, at least 1 cm.
LINE_TOLERANCE = 1e-4
# Level of detail for large cities: buildings within NEAR_DISTANCE [m] of a drawn path (or named
# by a scan, a violation or a buffer) are drawn per plan view (tinted, labelled); with more than
# LOD_MIN_BUILDINGS buildings the others go into one static mesh, without bottom faces, walls for
# the nearest FAR_WALL_TRIANGLES triangles' worth and roofs only beyond, at most FAR_TRIANGLES.
NEAR_DISTANCE = 60.0
LOD_MIN_BUILDINGS = 200
FAR_WALL_TRIANGLES = 120_000
FAR_TRIANGLES = 240_000
MAX_LABELS = 200  # building name labels (the ones that matter first, then the nearest)
PLOT_POINTS = 240  # the σ(t) plot's samples (its data go over the wire whole at each cursor move)


@dataclass
class Layer:
    """A toggleable group of scene nodes. `nodes` always follow the checkbox; `per_plan` nodes show
    only for the plan view shown (keyed by PlanView.key), `per_iteration` ones only for the planner
    iteration that view belongs to."""

    label: str
    checkbox: viser.GuiCheckboxHandle | None = None
    nodes: list = field(default_factory=list)
    per_plan: dict[str, list] = field(default_factory=dict)
    per_iteration: dict[int, list] = field(default_factory=dict)
    default: bool = True
    color: tuple | None = None  # legend swatch

    @property
    def on(self) -> bool:
        return self.checkbox.value if self.checkbox is not None else self.default

    @property
    def empty(self) -> bool:
        return not self.nodes and not self.per_plan and not self.per_iteration

    def apply(self, plan: str, iteration: int | None) -> None:
        for n in self.nodes:
            n.visible = self.on
        for key, nodes in self.per_plan.items():
            for n in nodes:
                n.visible = self.on and key == plan
        for m, nodes in self.per_iteration.items():
            for n in nodes:
                n.visible = self.on and m == iteration


def _fmt(x, unit: str = "", digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "—"
    return f"{x:.{digits}f}{unit}"


class ViewerApp:
    """Scene, GUI and playback of one run for one viewer target.

    The target is a viser `ClientHandle` (what `serve` uses: every browser tab gets its own
    ViewerApp — its own layers, plan, camera and playback, stopped when the tab leaves) or a
    `ViserServer` (one shared view, for scripts and tests). Thread-safe playback.
    """

    def __init__(self, target, run: RunData, fps: float = 20.0):
        self.target = target
        self.scene, self.gui = target.scene, target.gui
        self.is_client = isinstance(target, viser.ClientHandle)
        self.server = target if isinstance(target, viser.ViserServer) else None
        self.run = run
        self.fps = fps
        self.layers: dict[str, Layer] = {}
        self.views: list[PlanView] = plan_views(run)
        self.verification = verification(run)
        self.view_by_key = {v.key: v for v in self.views}
        # open on the story: the declared plan when it violates something, else the final plan
        declared = self.views[0]
        final = self.view_by_key.get("final")
        self.view = declared if (declared.violated or final is None) else final
        self.playing = False
        self._play_time = 0.0
        self._stop = threading.Event()
        self._lock = threading.RLock()
        self.step = 0
        self.selected: str | None = None
        self._last_cursor = 0.0
        self._last_plot = 0.0
        self.seek = None
        self._seeking = False  # set while set_step writes the seek box / slider (not a request)

        self.triangles: dict[str, int] = {}  # triangles per flat-lit node (`_flat_lit`)
        self.near = near_buildings(run, self.views, NEAR_DISTANCE, min_count=LOD_MIN_BUILDINGS)
        self.far_drawn = self.far_roofs = self.far_dropped = 0
        self._aabbs = _aabbs(run.obstacles)
        lo, hi = scene_bounds(run, self.near)
        self.lo, self.hi = lo, hi
        span = float(np.linalg.norm(hi - lo))
        # markers (start, goal, first violation) ~1 % of what the camera frames: the story's box
        # when there is one (a long flight's span would make them tens of metres wide there)
        box = story_box(run, self.views[0])
        framed = span if box is None else min(span, 2.0 * float(np.linalg.norm(box[1] - box[0])))
        self.marker_radius = max(0.4, 0.01 * framed)

        t0 = time.perf_counter()
        self.scene.set_up_direction("+z")
        if LIGHTING != "viser":
            self.scene.configure_environment_map(None)
            self.scene.configure_default_lights(enabled=LIGHTING == "light", cast_shadow=False)
            self.scene.add_light_ambient("/light/ambient", intensity=1.2)
            if LIGHTING == "sun":
                self.scene.add_light_directional("/light/sun", intensity=3.0,
                                                 position=tuple(1000.0 * np.asarray(SUN_DIRECTION)))
        self.gui.configure_theme(control_width="medium", show_logo=False, show_share_button=False,
                                 brand_color=(0, 114, 178))
        self.gui.main_panel.dock_right()
        self._frame_camera()
        with target.atomic():
            self._build_scene()
            self._build_gui()
            self.set_plan(self.view.key)
        self.build_seconds = time.perf_counter() - t0
        if self.is_client and os.environ.get("SUTM_VIEWER_NO_MARKER_SCALE") is None:
            target.camera.on_update(lambda _cam: self._scale_marker())
        self._thread = threading.Thread(target=self._playback_loop, name="sutm-viewer-playback", daemon=True)
        self._thread.start()

    # ---------------------------------------------------------------- camera
    def _frame_camera(self) -> None:
        """Frame the story — the critical building and the violating part of the declared tube —
        when there is one; else everything."""
        story = story_camera(self.run, self.views)
        if story is not None:
            pos, look = story
        else:
            direction = (-0.3, -0.8, 1.5) if self.run.obstacles else (-0.8, -1.0, 0.45)
            pos, look = geo.camera_pose(self.lo, self.hi, CAMERA_FOV, direction=direction)
        self.camera_position, self.camera_look_at = pos, look
        server = self.target._viser_server if self.is_client else self.target
        cams = [server.initial_camera] + ([self.target.camera] if self.is_client else [])
        for cam in cams:
            _aim(cam, pos, look)
        server.initial_camera.up = (0.0, 0.0, 1.0)
        if self.is_client:
            self.target.camera.up_direction = (0.0, 0.0, 1.0)

    def _scale_marker(self) -> None:
        """Keep the vehicle marker a constant size on screen (~1.5 % of the view's depth)."""
        try:
            cam = np.asarray(self.target.camera.position, float)
            p = np.asarray(self.vehicle.position, float)
            r = max(0.2, 0.012 * float(np.linalg.norm(cam - p)))
            self.vehicle.scale = (r, r, r)
        except Exception:  # noqa: BLE001 - the client may be leaving
            pass

    def _layer(self, key: str, label: str, default: bool = True, color=None) -> Layer:
        if key not in self.layers:
            self.layers[key] = Layer(label=label, default=default, color=color)
        return self.layers[key]

    # ---------------------------------------------------------------- scene
    def _build_scene(self) -> None:
        run, scene = self.run, self.scene
        lo, hi = self.lo, self.hi

        extent = float(np.max(hi[:2] - lo[:2]))
        size = np.full(2, extent * 1.3 + 10.0)
        cell = geo.nice_step(float(max(size)), 20)
        center = 0.5 * (lo[:2] + hi[:2])
        # The ground grid as thin lines, not viser's grid: that is a transparent plane whose fragment
        # shader (lights, derivatives) runs on every ground pixel, a large part of each frame in
        # software WebGL. Lines as unlit ground quads (GRID_LINE_FRACTION) cost only their pixels.
        z0 = float(min(0.0, lo[2]))
        seg, col = geo.grid_segments(center, size, cell, 5, z0, (225, 228, 232), (190, 195, 205))
        if BAKED_LIGHT:  # thin unlit quads on the ground: as cheap as nothing in the browser test's page
            gv, gf, gc = geo.ground_quads(seg, col, max(0.05, float(max(size)) / GRID_LINE_FRACTION))
            grid = self.scene.add_glb("/ground", flat_lit_glb(gv, gf, gc, (0.0, 0.0, 1.0), ambient=GRID_LEVEL,
                                                              diffuse=0.0), cast_shadow=False, receive_shadow=False)
        else:
            grid = self._segments("/ground", seg, col, thickness=1.0)
        self._layer("grid", "Ground grid").nodes.append(grid)

        # Buildings, with a level of detail: those near a plan (within NEAR_DISTANCE of any plan's
        # path or planner path in plan view, or named by a scan, a violation or a buffer) per plan
        # view, the ones that view's tube violates tinted; all the others in one static mesh
        # shared by every view, without bottom faces and, beyond FAR_TRIANGLE_BUDGET, roofs only.
        buildings = self._layer("buildings", "Buildings", color=BUILDING)
        self._layer("buildings_hit", "Violated building", color=BUILDING_HIT)  # legend entry only
        near = self.near
        if run.obstacles:
            near_idx = np.flatnonzero(near)
            for view in self.views:
                hit = {o["name"] for o in view.violated}
                for is_hit in (False, True):
                    sel = [i for i in near_idx if (run.obstacles[i].name in hit) == is_hit]
                    if not sel:
                        continue
                    v, f = geo.extrude_many([run.obstacles[i].footprint for i in sel],
                                            [run.obstacles[i].z_min for i in sel], [run.obstacles[i].z_max for i in sel])
                    node = self._flat_lit(f"/buildings/{view.key.replace(' ', '_')}/{'violated' if is_hit else 'clear'}",
                                          v, f, BUILDING_HIT if is_hit else BUILDING)
                    node.on_click(self._on_building_click)
                    buildings.per_plan.setdefault(view.key, []).append(node)
            far = self._far_mesh()
            if far is not None:
                buildings.nodes.append(far)
            self._labels()

        # Trajectories, per plan view.
        paths = self._layer("paths", "Desired path", color=DESIRED)
        flown = self._layer("flown", "Nominal flight", color=NOMINAL)
        for view in self.views:
            if view.key.startswith("iteration") or view.trajectory is None:
                continue
            tr = view.trajectory
            color = REPAIRED if view.key == "final" else NOMINAL
            for layer, pts, rgb, th in ((paths, tr.desired, DESIRED, 2.0), (flown, tr.position, color, 3.5)):
                node = self._line_node(f"/paths/{view.key}/{'desired' if layer is paths else 'nominal'}", pts, rgb, th)
                if node is not None:
                    layer.per_plan.setdefault(view.key, []).append(node)
        if "final" in self.view_by_key:
            self.layers["flown"].label = "Nominal flight (replanned: purple)"

        if run.mc_samples is not None and run.mc_samples.size:
            S, K = run.mc_samples.shape[:2]
            stride = max(1, int(math.ceil(S * (K - 1) / MAX_SAMPLE_SEGMENTS)))
            seg = geo.many_polylines(run.mc_samples[:, geo.stride_index(K, stride)])
            if len(seg):
                self._layer("samples", "MC samples (declared plan)", default=False, color=SAMPLES).per_plan[
                    "declared"] = [self._segments("/mc_samples", seg, SAMPLES, thickness=1.0)]

        # beta-ellipsoid tube of each plan view; violating ellipsoids in their own colour.
        tube = self._layer("tube", "β-tube", color=TUBE)
        self._layer("tube_violating", "β-tube inside a building", color=VIOLATING)
        for view in self.views:
            if view.tube is not None and len(view.tube):
                nodes = self._tube_nodes(f"/tube/{view.key.replace(' ', '_')}", view.tube, TUBE)
                if nodes:
                    tube.per_plan[view.key] = nodes

        # First violation of each view: a marker and a label.
        fv = self._layer("first_violation", "First violation", color=VIOLATING)
        for view in self.views:
            p = view.first_violation_point()
            crit = view.critical
            if p is None or crit is None:
                continue
            t = view.tube.t[int(np.argmax(view.tube.violating))]
            name = view.key.replace(" ", "_")
            fv.per_plan[view.key] = [
                self._sphere(f"/first_violation/{name}/marker", self.marker_radius * 0.9, VIOLATING, p, subdivisions=1),
                scene.add_label(f"/first_violation/{name}/label",
                                f"tube enters {crit['name']} at t = {t:.1f} s", anchor="bottom-center",
                                position=(float(p[0]), float(p[1]), float(p[2]) + 2.5 * self.marker_radius)),
            ]

        # Planner evolution, per outer iteration.
        if run.replan:
            buf = self._layer("buffers", "Planner buffers", color=BUFFER)
            tree = self._layer("tree", "RRT tree", default=False, color=TREE)
            path = self._layer("planner_path", "Planner path", color=PLANNER_PATH)
            obst = {o.name: o for o in run.obstacles}
            for it in run.replan:
                meshes = []
                for i, fp in enumerate(it.buffered_footprints):
                    b = it.buffers[i] if i < len(it.buffers) else np.nan
                    if not len(fp) or (np.isfinite(b) and b <= 1e-3):
                        continue
                    o = obst.get(it.obstacle_names[i]) if i < len(it.obstacle_names) else None
                    z0 = o.z_min if o else 0.0
                    z1 = o.z_max if o else 2.0 * it.altitude
                    meshes.append(geo.extrude(fp, z0 - 0.02, z1 + max(0.05, 0.003 * (z1 - z0))))
                if meshes:
                    v, f = geo.merge(meshes)
                    buf.per_iteration.setdefault(it.m, []).append(
                        self._flat_lit(f"/replan/{it.m}/buffers", v, f, BUFFER, opacity=0.3))
                if len(it.tree_edges):
                    pts = geo.lift(it.tree_edges, it.altitude).astype(np.float32)
                    tree.per_iteration.setdefault(it.m, []).append(self._segments(
                        f"/replan/{it.m}/tree", pts, TREE, thickness=1.0))
                if len(it.path) >= 2:
                    p3 = geo.lift(it.path, it.altitude)
                    p3 = p3[np.all(np.isfinite(p3), axis=1)]
                    seg = geo.polyline_segments(p3[geo.simplify_polyline(p3, self._line_tolerance())])
                    path.per_iteration.setdefault(it.m, []).append(self._segments(
                        f"/replan/{it.m}/path", seg, PLANNER_PATH, thickness=3.0))

        # Start and goal.
        markers = self._layer("markers", "Start / goal", color=START)
        des = run.nominal.desired[np.all(np.isfinite(run.nominal.desired), axis=1)]
        if not len(des):
            des = run.nominal.position
        r = self.marker_radius
        for name, p, color in (("start", des[0], START), ("goal", des[-1], GOAL)):
            markers.nodes.append(self._sphere(f"/markers/{name}", r * 1.3, color, p, subdivisions=2))
            markers.nodes.append(scene.add_label(f"/markers/{name}_label", name, anchor="bottom-center",
                                                 position=(float(p[0]), float(p[1]), float(p[2]) + 2.2 * r)))

        # Vehicle (constant on-screen size, see _scale_marker) and its current ellipsoid.
        vehicle = self._layer("vehicle", "Vehicle", color=VEHICLE)
        v, f = geo.icosphere(2)
        self.vehicle = scene.add_mesh_simple("/vehicle/marker", v, f, color=VEHICLE, material=MATERIAL, flat_shading=True,
                                             scale=(0.6 * r, 0.6 * r, 0.6 * r), cast_shadow=False,
                                             receive_shadow=False)
        self.vehicle_label = scene.add_label("/vehicle/marker/label", "vehicle", anchor="bottom-center",
                                             position=(0.0, 0.0, 1.6), font_screen_scale=0.8)
        self.current_ellipsoid = scene.add_mesh_simple("/vehicle/ellipsoid", v, f, color=CURRENT, opacity=0.5,
                                                       material=MATERIAL, flat_shading=True, cast_shadow=False,
                                                       receive_shadow=False)
        self._layer("current", "Current ellipsoid", color=CURRENT).nodes.append(self.current_ellipsoid)
        vehicle.nodes += [self.vehicle, self.vehicle_label]

    def _far_mesh(self):
        """The buildings not near any plan as one static node (None if there are none): walls and
        roofs for the nearest up to FAR_WALL_TRIANGLES, roofs only beyond, none beyond
        FAR_TRIANGLES (counts in far_drawn, far_roofs, far_dropped)."""
        run = self.run
        far = np.flatnonzero(~self.near)
        if not len(far):
            return None
        lo, hi = self._aabbs
        c = 0.5 * (lo[far, :2] + hi[far, :2])
        focus = 0.5 * (self.lo[:2] + self.hi[:2])
        far = far[np.argsort(np.linalg.norm(c - focus, axis=1), kind="stable")]
        k = np.array([len(run.obstacles[i].footprint) for i in far])
        full = np.cumsum(3 * k - 2) <= FAR_WALL_TRIANGLES      # walls 2k + roof k-2
        roof_cum = np.cumsum(np.where(full, 3 * k - 2, k - 2))
        keep = roof_cum <= FAR_TRIANGLES
        walls, roofs = far[full & keep], far[~full & keep]
        self.far_drawn, self.far_roofs, self.far_dropped = int(len(walls)), int(len(roofs)), int(np.sum(~keep))
        obs = run.obstacles
        v1, f1 = geo.extrude_many([obs[i].footprint for i in walls], [obs[i].z_min for i in walls],
                                  [obs[i].z_max for i in walls], bottom=False)
        v2, f2 = geo.roofs([obs[i].footprint for i in roofs], [obs[i].z_max for i in roofs])
        v, f = geo.merge([(v1, f1), (v2, f2)])
        if not len(f):
            return None
        node = self._flat_lit("/buildings/far", v, f, BUILDING)
        node.on_click(self._on_building_click)
        return node

    def _labels(self) -> None:
        """Names of the buildings that matter (violated in any view, buffered, the closest) on by
        default; all the others in a layer of their own, off above 12 buildings."""
        run = self.run
        matter = set()
        for view in self.views:
            matter |= {o["name"] for o in view.violated}
            rows = sorted((o for o in view.obstacles if o.get("clearance") is not None), key=lambda o: o["clearance"])
            matter |= {o["name"] for o in rows[:3]}
        for it in run.replan[-1:]:
            matter |= {n for n, b in zip(it.obstacle_names, it.buffers) if np.isfinite(b) and b > 1e-3}
        key_layer = self._layer("labels", "Names: buildings that matter")
        near = np.flatnonzero(self.near)
        other = self._layer("labels_all", "Names: other buildings" + (" (near the flight)" if len(near) < len(run.obstacles)
                                                                      else ""), default=len(near) <= 12)
        lo, hi = self._aabbs
        focus = 0.5 * (self.lo[:2] + self.hi[:2])
        order = near[np.argsort(np.linalg.norm(0.5 * (lo[near, :2] + hi[near, :2]) - focus, axis=1), kind="stable")]
        first = [i for i in order if run.obstacles[i].name in matter]
        rest = [i for i in order if run.obstacles[i].name not in matter]
        for i in (first + rest)[:MAX_LABELS]:
            o = run.obstacles[i]
            c = np.nanmean(o.footprint, axis=0)
            node = self.scene.add_label(f"/labels/{o.name}", o.name, anchor="bottom-center",
                                        position=(float(c[0]), float(c[1]), o.z_max + 0.5), font_screen_scale=0.9)
            (key_layer if o.name in matter else other).nodes.append(node)

    def _flat_lit(self, name: str, vertices, faces, color, opacity: float = 1.0):
        """A flat-shaded mesh whose lighting (BAKED_LIGHT: one key light plus ambient) is evaluated
        once per face here and drawn unlit (`viewer/glb.py`): the buildings and the tube fill most of
        the frame, and in software WebGL an unlit pixel is several times cheaper than a lit one.
        Its triangle count is kept in `self.triangles[name]` (a GLB node does not expose its faces)."""
        if not BAKED_LIGHT:
            node = self.scene.add_mesh_simple(name, vertices, faces, color=color, opacity=None if opacity >= 1 else opacity,
                                              flat_shading=True, material=MATERIAL, side="front", cast_shadow=False,
                                              receive_shadow=False)
        else:
            data = flat_lit_glb(vertices, faces, color, BAKE_LIGHT_DIRECTION, ambient=BAKE_AMBIENT,
                                diffuse=BAKE_DIFFUSE, opacity=opacity)
            node = self.scene.add_glb(name, data, cast_shadow=False, receive_shadow=False)
        self.triangles[name] = int(len(faces))
        return node

    def _segments(self, name, seg, color, thickness: float):
        """Screen-space line segments (N, 2, 3) [m], always with per-point colours: every line
        node then shares one shader program (a plain-coloured LineMaterial is another program,
        compiled on first sight — slow in software WebGL)."""
        seg = np.asarray(seg, np.float32).reshape(-1, 2, 3)
        col = np.asarray(color, np.uint8)
        if col.shape != seg.shape:
            col = np.broadcast_to(col.reshape(-1)[:3], seg.shape)
        return self.scene.add_line_segments(name, seg, np.ascontiguousarray(col), thickness=thickness,
                                            thickness_units="screen")

    def _sphere(self, name, radius: float, color, position, subdivisions: int = 2):
        """An opaque flat-shaded icosphere: the buildings' shader program (viser's add_icosphere
        is smooth-shaded, one more program to compile)."""
        v, f = geo.icosphere(subdivisions)
        return self.scene.add_mesh_simple(name, v * float(radius), f, color=color, flat_shading=True,
                                          material=MATERIAL, position=tuple(map(float, position)),
                                          cast_shadow=False, receive_shadow=False)

    def _line_tolerance(self) -> float:
        return max(0.01, LINE_TOLERANCE * float(np.linalg.norm(self.hi - self.lo)))

    def _line_node(self, name, points, color, thickness):
        points = np.asarray(points, float)
        points = points[np.all(np.isfinite(points), axis=1)]
        n = len(points)
        if n < 2:
            return None
        points = points[geo.simplify_polyline(points, self._line_tolerance())]
        n = len(points)
        stride = max(1, int(math.ceil((n - 1) / MAX_LINE_SEGMENTS)))
        seg = geo.polyline_segments(points[geo.stride_index(n, stride)])
        return self._segments(name, seg, color, thickness)

    def _tube_nodes(self, name: str, tube: Tube, color) -> list:
        """The tube as swept envelopes (`geo.tube_envelope`): each clear stretch one translucent
        surface, each violating stretch (the ellipsoids inside a building) one opaque vermillion
        surface.

        Hundreds of overlapping translucent ellipsoids blend each pixel many times over: in
        software WebGL that overdraw was the largest share of a playback frame. The violating
        ellipsoids, drawn as opaque instances in path order, still shaded each pixel several times
        (consecutive ellipsoids overlap by most of their size): in the browser test's page they
        cost more than any other layer (12.6 -> 21.6 fps without them, medians of 3). An envelope is
        drawn front side only, so a pixel is shaded about once. Per-instance opacities are out too
        (three.js renders them at well under 1 fps in software WebGL). Each stretch reaches one
        sample into its neighbours (no gap); rings strided to MAX_TUBE_RINGS per tube.
        """
        ok = np.all(np.isfinite(tube.center), axis=1) & np.all(np.isfinite(tube.semi_axes), axis=1) \
            & np.all(np.isfinite(tube.quat_wxyz), axis=1) & np.all(tube.semi_axes > 0, axis=1)
        nodes = []
        count = {False: 0, True: 0}  # stretches drawn, per kind (their node names)
        n = len(tube)
        stride = max(1, int(math.ceil(n / MAX_TUBE_RINGS)))
        for violating in (False, True):
            for a, b in geo.runs(ok & (tube.violating if violating else ~tube.violating)):
                if not violating:
                    a, b = max(0, a - 1), min(n, b + 1)
                while a < b and not ok[a]:
                    a += 1
                while b > a and not ok[b - 1]:
                    b -= 1
                if b - a < 1:
                    continue
                k = a + geo.stride_index(b - a, stride)
                if violating and len(k) < 2:  # a single violating sample: its own ellipsoid, as a short envelope
                    k = np.array([k[0], k[0]])
                elif len(k) < 2:
                    continue
                v, f = geo.tube_envelope(tube.center[k], np.maximum(tube.semi_axes[k], 1e-3), tube.quat_wxyz[k],
                                         sides=TUBE_SIDES)
                kind = "violating" if violating else "clear"
                nodes.append(self._flat_lit(f"{name}/{kind}_{count[violating]}", v, f, VIOLATING if violating else color,
                                            opacity=1.0 if violating else TUBE_OPACITY))
                count[violating] += 1
        return nodes

    # ---------------------------------------------------------------- plans
    def plan(self) -> tuple[Trajectory, Tube | None]:
        """The trajectory and tube the vehicle replays: those of the plan view shown."""
        v = self.view
        if v.trajectory is None:
            return self.run.nominal, self.run.tube
        return v.trajectory, v.tube

    def set_plan(self, key: str) -> None:
        """Show plan view `key` ('declared', 'iteration m', 'final'): scene, tint, panel together."""
        with self._lock:
            self.view = self.view_by_key.get(key, self.views[0])
            it = self.view.iteration
            with self.target.atomic():
                for layer in self.layers.values():
                    layer.apply(self.view.key, it)
                if getattr(self, "plan_choice", None) is not None and self.plan_choice.value != self.view.key:
                    self.plan_choice.value = self.view.key
                if getattr(self, "story_md", None) is not None:
                    self.story_md.content = self._story_markdown()
                    self.table_md.content = self._table_markdown()
                if getattr(self, "time_slider", None) is not None:
                    n = len(self.plan()[0].t)
                    self.time_slider.max = max(n - 1, 1)
                    if self.seek is not None:
                        self.seek.max = max(float(self.plan()[0].t[-1]), 0.01)
                    self.set_step(min(self.step, n - 1))

    # back-compatibility with the iteration slider's API
    @property
    def iteration(self) -> int | None:
        return self.view.iteration

    def set_iteration(self, m: int | None) -> None:
        self.set_plan(f"iteration {m}")

    # ---------------------------------------------------------------- GUI
    def _build_gui(self) -> None:
        gui, run = self.gui, self.run
        gui.add_html(self._verdict_html())
        self.verification_md = None
        if self.verification is not None:
            self.verification_md = gui.add_markdown(self._verification_markdown())
        self.plan_choice = None
        if len(self.views) > 1:
            self.plan_choice = gui.add_dropdown("Plan shown", tuple(v.key for v in self.views),
                                                initial_value=self.view.key)
            self.plan_choice.on_update(lambda e: self.set_plan(str(e.target.value)))
        self.story_md = gui.add_markdown("")

        with gui.add_folder("Playback"):
            n = len(self.plan()[0].t)
            self.time_slider = gui.add_slider("Time step", min=0, max=max(n - 1, 1), step=1, initial_value=0)
            self.time_md = gui.add_markdown("")
            # viser's uPlot handle sends nothing back to Python (no click or cursor events), so
            # "click the σ plot to seek" is this box: type a time, the timeline jumps there.
            self.seek = gui.add_number("Go to t [s]", 0.0, min=0.0, max=max(float(self.plan()[0].t[-1]), 0.01),
                                       step=0.01, hint="jump the timeline (and the σ(t) cursor) to this time")
            self.seek.on_update(self._on_seek)
            self.play_button = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
            self.speed = gui.add_dropdown("Speed", SPEEDS, initial_value="1x")
            self.loop = gui.add_checkbox("Loop", True)
            self.time_slider.on_update(self._on_slider)
            self.play_button.on_click(lambda _e: self.toggle_play())

        with gui.add_folder("Buildings"):
            self.selected_md = gui.add_markdown("Click a building for its clearance and Monte Carlo fraction.")
            self.table_md = gui.add_markdown("")

        with gui.add_folder("Position σ(t)"):
            self.plots = self._sigma_plots()

        with gui.add_folder("Layers"):
            for key, layer in self.layers.items():
                if layer.empty:
                    continue
                layer.checkbox = gui.add_checkbox(layer.label, layer.default)
                layer.checkbox.on_update(lambda _e, lay=layer: lay.apply(self.view.key, self.view.iteration))
            self.legend = gui.add_html(self._legend_html())

        with gui.add_folder("Run", expand_by_default=False):
            gui.add_markdown(self._info_markdown())

    def _legend_html(self) -> str:
        items = []
        for layer in self.layers.values():
            if layer.color is None:
                continue
            items.append(f'<div style="display:flex;align-items:center;gap:6px;font-size:0.85em">'
                         f'<span style="display:inline-block;width:14px;height:14px;border-radius:3px;'
                         f'background:{hex_color(layer.color)}"></span>{html.escape(layer.label)}</div>')
        return '<div class="sutm-legend" style="display:grid;grid-template-columns:1fr 1fr;gap:3px 10px">' \
            + "".join(items) + "</div>"

    def _verdict_html(self) -> str:
        v = self.run.verdict
        color = {"SAFE": "#138a3a", "UNSAFE": "#c62020", "ERROR": "#b35c00", "UNVERIFIED": "#8a6d00"}.get(
            v.upper(), "#666")
        name = html.escape(self.run.name)
        plan = (self.verification or {}).get("plan")
        about = f"the {plan} plan" if plan else (
            "the replanned plan" if "final" in self.view_by_key else "the declared plan")
        err = ""
        if self.run.error:
            err = (f'<div style="color:#b35c00;font-size:0.85em">{html.escape(str(self.run.error.get("message", "")))}'
                   f"</div>")
        return (f'<div style="padding:4px 2px"><div style="font-size:0.95em;color:#444">{name}</div>'
                f'<div style="font-size:1.5em;font-weight:700;color:{color}">{html.escape(v)}'
                f' <span style="font-size:0.55em;color:#666;font-weight:400">verdict on {about}</span></div>{err}</div>')

    def _verification_markdown(self) -> str:
        """Why the verdict is what it is: its reasons, and the Monte Carlo of the plan it is about
        (collision probability with its 95 % upper bound against the budget, per building)."""
        ver = self.verification
        if ver is None:
            return ""
        pct = lambda p: "—" if p is None else f"{100 * p:.3g} %"  # noqa: E731
        lines = [f"- {html.escape(msg)}" for _code, msg in ver["reasons"]]
        if ver["runs"]:
            head = (f"**Monte Carlo of the {html.escape(ver['plan'] or 'verified')} plan**: {ver['runs']:,} runs, "
                    f"collision probability {pct(ver['collision_probability'])} "
                    f"(95 % upper bound {pct(ver['upper95'])}")
            head += f"; budget {pct(ver['budget'])})" if ver["budget"] is not None else ")"
            if ver["diverged_runs"]:
                head += f", {ver['diverged_runs']} diverged"
            lines += ["", head, ""]
            per = list(ver["per_obstacle"].items())
            if per:
                lines.append("- entered: " + ", ".join(
                    f"**{html.escape(n)}** {pct(r['fraction'])}"
                    + (f" (≤ {pct(r['upper95'])})" if r["upper95"] is not None else "") for n, r in per[:6])
                    + (f", {len(per) - 6} more" if len(per) > 6 else ""))
            else:
                lines.append("- no run entered a building")
        return "\n".join(lines).strip()

    def _story_markdown(self) -> str:
        """What the plan shown does: its violations (times, clearance, MC fraction) or its margin."""
        v = self.view
        lines = [f"**{v.label}**: " + ("tube clear" if v.safe else "UNSAFE" if v.safe is False else "—")]
        for o in sorted(v.violated, key=lambda o: o.get("clearance") or 0.0):
            when = ""
            if o.get("first_violation_t") is not None:
                when = f" from t = {_fmt(o['first_violation_t'], '', 1)} to {_fmt(o.get('last_violation_t'), ' s', 1)}"
            short = o.get("clearance")
            mc = v.mc.get(o["name"])
            mc_txt = f"; Monte Carlo: {100 * mc:.2f} % of runs entered it" if mc is not None else ""
            lines.append(f"- tube inside **{o['name']}**{when}, "
                         f"{_fmt(-short if short is not None else None, ' m')} short{mc_txt}")
        if not v.violated:
            crit = v.critical
            if crit is not None:
                lines.append(f"- closest: **{crit['name']}**, clearance {_fmt(crit.get('clearance'), ' m')}")
        return "  \n".join(lines)

    def _table_markdown(self) -> str:
        v = self.view
        obst = [o for o in v.obstacles if o.get("clearance") is not None]
        if not obst:
            return "No obstacles near this plan." if v.obstacles is not None else ""
        ordered = sorted(obst, key=lambda o: o["clearance"])
        rows = ["| building | clearance | c\\*²/c² | tube inside | MC |", "|:--|--:|--:|:--|--:|"]
        for o in ordered[:TABLE_ROWS]:
            fv, lv = o.get("first_violation_t"), o.get("last_violation_t")
            when = f"{_fmt(fv, '', 1)}–{_fmt(lv, ' s', 1)}" if fv is not None else ("yes" if o.get("violated") else "never")
            mc = v.mc.get(o["name"])
            rows.append(f"| {html.escape(o['name'])} | {_fmt(o.get('clearance'), ' m')} | {_fmt(o.get('min_ratio'))} "
                        f"| {when} | {'—' if mc is None else f'{100 * mc:.2f} %'} |")
        if len(ordered) > TABLE_ROWS:
            rows.append(f"| … {len(ordered) - TABLE_ROWS} more | | | | |")
        return ("c\\*²/c² < 1: the β-ellipsoid reaches into the building (1 = just touching).  \n\n"
                + "\n".join(rows))

    def _info_markdown(self) -> str:
        run = self.run
        s = run.scenario
        head = f"**{s.get('vehicle', '?')}**, β = {s.get('beta', '?')}"
        if run.summary and run.summary.get("duration_s") is not None:
            head += f", {_fmt(float(run.summary['duration_s']), ' s', 1)} flight"
        radius = (run.summary or {}).get("vehicle_radius_m")
        if isinstance(radius, (int, float)) and radius > 0:
            head += f", vehicle radius {_fmt(float(radius), ' m', 2)} (buildings shown grown by it)"
        if run.mc_summary:
            head += f", {run.mc_summary.get('runs', '?')} MC runs"
        lines = [head]
        if run.replan_result:
            rr = run.replan_result
            lines.append(f"**Replanned**: {rr.get('iterations', '?')} outer iterations, "
                         f"length {_fmt(rr.get('length'), ' m', 1)}, {rr.get('verdict', '')}"
                         + (f" ({rr['reason']})" if rr.get("reason") else ""))
        n_far = int((~self.near).sum())
        if n_far:
            lines.append(f"**Level of detail**: {len(run.obstacles):,} buildings, {len(run.obstacles) - n_far:,} near the "
                         f"flight drawn in full; {n_far:,} distant ones merged ({self.far_drawn:,} with walls, "
                         f"{self.far_roofs:,} roofs only" + (f", {self.far_dropped:,} farthest not drawn" if self.far_dropped
                                                             else "") + ")")
        stages = (run.summary or {}).get("stage_seconds") or {}
        if stages:
            lines.append("**Stages**: " + ", ".join(f"{k} {_duration(v)}" for k, v in stages.items()))
        return "  \n".join(lines)

    def _on_building_click(self, event) -> None:
        hit = ray_pick(self.run.obstacles, event.ray_origin, event.ray_direction, aabbs=self._aabbs)
        if hit is None:
            return
        self.select(self.run.obstacles[hit[0]].name)

    def select(self, name: str) -> None:
        """Show a building's clearance, violation window and MC fraction in the panel."""
        self.selected = name
        parts = [f"**{html.escape(name)}**"]
        for v in self.views:
            if v.key.startswith("iteration"):
                continue
            row = next((o for o in v.obstacles if o.get("name") == name), None)
            if row is None:
                continue
            txt = f"{v.label}: clearance {_fmt(row.get('clearance'), ' m')}"
            if row.get("first_violation_t") is not None:
                txt += f", tube inside {_fmt(row['first_violation_t'], '', 1)}–{_fmt(row.get('last_violation_t'), ' s', 1)}"
            if name in v.mc:
                txt += f", MC {100 * v.mc[name]:.2f} % of runs"
            parts.append(txt)
        self.selected_md.content = "  \n".join(parts)

    def _sigma_plots(self) -> list:
        """LC (solid) and MC (dashed) position σ per axis, the MC's 95 % band (Gaussian: σ·(1 ±
        1.96/√(2(n−1)))), and a marker at the replayed time (`_update_cursor`)."""
        run, gui = self.run, self.gui
        if run.lc is None and run.mc is None:
            gui.add_markdown("No covariance data in this run.")
            return []
        base = run.lc if run.lc is not None else run.mc
        t_all = np.asarray(base.t, float)
        sel = geo.stride_index(len(t_all), int(math.ceil(len(t_all) / PLOT_POINTS)))
        t = t_all[sel]
        data, series, bands = [t], [{"label": "t [s]"}], []
        runs = int((run.mc_summary or {}).get("runs") or 0)
        half = 1.96 / math.sqrt(2 * (runs - 1)) if runs > 1 else None
        for axis, name, color in ((0, "x", "#d55e00"), (1, "y", "#009e73"), (2, "z", "#0072b2")):
            if run.lc is not None:
                data.append(np.interp(t, np.asarray(run.lc.t, float), np.nan_to_num(run.lc.sigma[:, axis])))
                series.append({"label": f"LC {name}", "stroke": color, "width": 2})
            if run.mc is not None:
                mc = np.interp(t, run.mc.t, np.nan_to_num(run.mc.sigma[:, axis]))
                data.append(mc)
                series.append({"label": f"MC {name}", "stroke": color, "width": 1.5, "dash": (5, 4)})
                if half is not None:
                    data += [mc * (1 + half), mc * max(1 - half, 0.0)]
                    series += [{"label": f"MC {name} 95%", "stroke": color + "40", "width": 0.5},
                               {"label": f"MC {name} 95% lo", "stroke": color + "40", "width": 0.5}]
                    bands.append({"series": (len(series) - 2, len(series) - 1), "fill": color + "22"})
        data.append(np.full_like(t, np.nan))
        series.append({"label": "now", "stroke": "#000000", "width": 0, "points": {"show": True, "size": 9}})
        self._plot_t = t
        self._plot_data = [np.asarray(d, float) for d in data]
        plot = gui.add_uplot(tuple(self._plot_data), tuple(series), bands=tuple(bands) or None,
                             title="position σ [m] vs t [s] — LC solid, MC dashed (band: MC 95 %)", height=240,
                             scales={"x": {"time": False}})
        return [plot]

    def _update_cursor(self, t: float) -> None:
        """Move the σ plot's "now" point to time t (the plot's data go over the wire whole: the
        caller rate-limits this during playback)."""
        if not getattr(self, "plots", None):
            return
        tt = self._plot_t
        k = int(np.clip(np.searchsorted(tt, t), 0, len(tt) - 1))
        cur = np.full_like(tt, np.nan)
        cur[k] = 0.0
        self._plot_data[-1] = cur
        self.plots[0].data = tuple(self._plot_data)

    # ---------------------------------------------------------------- state updates
    def set_step(self, k: int) -> None:
        """Move the vehicle marker and its ellipsoid to time step k of the replayed plan.

        These two nodes are the only per-step updates (transforms and scale of existing nodes,
        one atomic batch). The slider, the time read-out, the seek box and the marker's on-screen
        size follow at SLOW_HZ during playback, the σ cursor at PLOT_HZ (each is a GUI message and
        a React re-render in the page), all at once when paused."""
        traj, tube = self.plan()
        n = len(traj.t)
        if n == 0:
            return
        k = int(min(max(k, 0), n - 1))
        with self._lock:
            self.step = k
            t = float(traj.t[k])
            p = traj.position[k]
            now = time.monotonic()
            slow = not self.playing or now - self._last_cursor >= 1.0 / SLOW_HZ
            with self.target.atomic():
                if np.all(np.isfinite(p)):
                    self.vehicle.position = tuple(map(float, p))
                if tube is not None and len(tube):
                    j = int(np.clip(np.searchsorted(tube.t, t + 1e-9, side="right") - 1, 0, len(tube) - 1))
                    if np.all(np.isfinite(tube.center[j])) and np.all(np.isfinite(tube.semi_axes[j])):
                        q = tube.quat_wxyz[j]
                        self.current_ellipsoid.position = tuple(map(float, tube.center[j]))
                        self.current_ellipsoid.wxyz = tuple(map(float, q / np.linalg.norm(q)))
                        self.current_ellipsoid.scale = tuple(float(max(s, 1e-3)) for s in tube.semi_axes[j])
                        color = VIOLATING if tube.violating[j] else CURRENT
                        if getattr(self, "_ell_color", None) != color:
                            self.current_ellipsoid.color = self._ell_color = color
                else:
                    self.current_ellipsoid.scale = (1e-6, 1e-6, 1e-6)
                if slow:
                    self._last_cursor = now
                    if hasattr(self, "time_md"):
                        self.time_md.content = f"**t = {t:.2f} s** of {float(traj.t[-1]):.2f} s · step {k} of {n - 1}"
                    if not self._seeking:
                        self._seeking = True
                        try:
                            if getattr(self, "time_slider", None) is not None and self.time_slider.value != k:
                                self.time_slider.value = k
                            if self.seek is not None:
                                self.seek.value = round(t, 2)
                        finally:
                            self._seeking = False
                    if self.is_client:
                        self._scale_marker()
                    if not self.playing or now - self._last_plot >= 1.0 / PLOT_HZ:
                        self._last_plot = now
                        self._update_cursor(t)

    @property
    def time_text(self):  # the time read-out (markdown); `.value` kept for scripts and tests
        return _TextShim(self.time_md)

    def _on_slider(self, event) -> None:
        if self._seeking:  # set_step catching the slider up with playback
            return
        k = int(event.target.value)
        if event.client is not None or not self.playing:
            traj, _ = self.plan()
            self._play_time = float(traj.t[min(k, len(traj.t) - 1)])
        self.set_step(k)

    def seek_time(self, t: float) -> int:
        """Jump the timeline to the last step at or before time t [s]; the step."""
        traj, _ = self.plan()
        k = int(np.clip(np.searchsorted(traj.t, float(t) + 1e-9, side="right") - 1, 0, len(traj.t) - 1))
        self._play_time = float(traj.t[k])
        if self.time_slider.value != k:
            self.time_slider.value = k
        else:
            self.set_step(k)
        return k

    def _on_seek(self, event) -> None:
        if self._seeking:  # our own read-out update, not a request
            return
        try:
            t = float(event.target.value)
        except (TypeError, ValueError):
            return
        if math.isfinite(t):
            self.seek_time(t)

    def toggle_play(self, playing: bool | None = None) -> None:
        self.playing = (not self.playing) if playing is None else bool(playing)
        traj, _ = self.plan()
        if self.playing and self.step >= len(traj.t) - 1:
            self.time_slider.value = 0
        self._play_time = float(traj.t[self.step])
        self.play_button.label = "Pause" if self.playing else "Play"
        self.play_button.icon = viser.Icon.PLAYER_PAUSE if self.playing else viser.Icon.PLAYER_PLAY
        if not self.playing:
            self.set_step(self.step)  # the read-outs rate-limited during playback catch up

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
                if k != self.step:
                    self.set_step(k)  # the slider follows at SLOW_HZ (set_step)
                if at_end:
                    self.toggle_play(False)
            except Exception:  # noqa: BLE001 - keep the loop alive; the client may be leaving
                if self._stop.is_set():
                    return

    def close(self) -> None:
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)


class _TextShim:
    def __init__(self, md):
        self._md = md

    @property
    def value(self) -> str:
        return self._md.content


def _duration(seconds) -> str:
    """Adaptive units: 850 µs, 12.3 ms, 4.21 s, 2 min 5 s."""
    if seconds is None or not math.isfinite(float(seconds)):
        return "—"
    s = float(seconds)
    if s < 1e-3:
        return f"{s * 1e6:.0f} µs"
    if s < 1:
        return f"{s * 1e3:.1f} ms"
    if s < 120:
        return f"{s:.2f} s"
    return f"{int(s // 60)} min {s % 60:.0f} s"


def _aim(cam, position, look_at) -> None:
    """Point a viser camera (a client's or the server's initial one) at look_at from position [m]."""
    cam.fov = CAMERA_FOV
    cam.look_at = tuple(map(float, look_at))
    cam.position = tuple(map(float, position))


def story_camera(run: RunData, views: list[PlanView]):
    """(position, look_at) [m] framing the story of the first view (the critical building and the
    violating part of its tube), or None when it has none."""
    box = story_box(run, views[0]) if views else None
    if box is None:
        return None
    return geo.camera_pose(box[0], box[1], CAMERA_FOV, direction=(-0.3, -0.7, 1.8))  # steep: streets stay in view


class ViewerService:
    """A viser server that gives every browser tab its own ViewerApp of one run.

    `views` maps client ids to their apps; a tab that closes has its playback stopped and its
    app dropped.
    """

    def __init__(self, server: viser.ViserServer, run: RunData):
        self.server = server
        self.run = run
        self.views: dict[int, ViewerApp] = {}
        self._lock = threading.Lock()
        # a new tab opens on the story at once (its ViewerApp sets the same pose once built; a large
        # city's app takes seconds, during which the page would show viser's default view)
        story = story_camera(run, plan_views(run))
        if story is not None:
            _aim(server.initial_camera, *story)
            server.initial_camera.up = (0.0, 0.0, 1.0)
        server.on_client_connect(self._connect)
        server.on_client_disconnect(self._disconnect)

    def _connect(self, client) -> None:
        try:
            app = ViewerApp(client, self.run)
        except Exception as exc:  # noqa: BLE001 - viser swallows callback errors: say it
            import sys
            import traceback

            print(f"sutm view: could not build the view for a client: {type(exc).__name__}: {exc}", file=sys.stderr)
            if os.environ.get("SUTM_DEBUG"):
                traceback.print_exc()
            raise
        with self._lock:
            self.views[client.client_id] = app

    def _disconnect(self, client) -> None:
        with self._lock:
            app = self.views.pop(client.client_id, None)
        if app is not None:
            app.close()

    def view_for(self, client, timeout: float = 20.0) -> ViewerApp:
        """The app of a connected client (waits for its scene to be built)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self._lock:
                app = self.views.get(client.client_id)
            if app is not None:
                return app
            time.sleep(0.05)
        raise TimeoutError("the viewer did not build a view for this client")

    def close(self) -> None:
        with self._lock:
            apps = list(self.views.values())
            self.views.clear()
        for app in apps:
            app.close()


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
              verbose: bool = True) -> ViewerService:
    """Load the run, start a ViserServer and serve a per-tab viewer on it (non-blocking)."""
    run = load_run(mcap_path)
    address, port = check_address(host, port)
    if not is_loopback(address):
        sys.stderr.write(f"sutm view: warning: listening on {address} ({_one_line(host)}), beyond this "
                         f"machine: anyone who can reach port {port} can see the run\n")
    server = viser.ViserServer(host=host, port=port, label=f"sutm · {run.name}", verbose=verbose)
    if LIGHTING != "viser":  # in the state every tab receives first, before its own view's messages
        server.scene.configure_environment_map(None)
        server.scene.configure_default_lights(enabled=LIGHTING == "light", cast_shadow=False)
    try:
        service = ViewerService(server, run)
    except BaseException:
        server.stop()
        raise
    server._sutm_viewer = service  # so callers holding only the server can reach it
    return service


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
