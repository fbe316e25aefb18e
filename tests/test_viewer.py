"""Viewer: MCAP reader on real runs, error cases, scene building on a ViserServer (no browser)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sutm.pipeline.mcap_io import RunWriter
from sutm.viewer import geometry as geo
from sutm.viewer.mcap_reader import RunFileError, ViewerError, load_run

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"


# ------------------------------------------------------------------ run files
def run_bundled(name: str, out_dir: Path, **opts) -> tuple[Path, dict]:
    """Run a bundled scenario through the pipeline into out_dir; (mcap path, summary)."""
    from sutm.pipeline.run import RunOptions, prepare, run
    from sutm.pipeline.scenario import load_scenario

    path = SCENARIOS / name
    s, text = load_scenario(path)
    prep = prepare(s, text, str(path))
    summary = run(prep, RunOptions(out_dir=out_dir, **opts))
    return out_dir / f"{s.name}.mcap", summary


@pytest.fixture(scope="session")
def quad_run(tmp_path_factory):
    return run_bundled("paper_quadrotor.yaml", tmp_path_factory.mktemp("quad"), mc_runs=200)


@pytest.fixture(scope="session")
def replan_run(tmp_path_factory):
    return run_bundled("paper_three_obstacles.yaml", tmp_path_factory.mktemp("three"), mc_runs=200)


def write_synthetic_run(path: Path, *, replan: bool = True, final: bool = True, nulls: bool = True,
                        summary_extra: dict | None = None) -> Path:
    """A small sutm run written with the pipeline's RunWriter, incl. the replanning topics.

    Exercises what real runs rarely contain: null (non-finite) values, an iteration without a
    tube, an empty path, a planner buffering only a subset of the obstacles, and log times out of
    order across topics.
    """
    rng = np.random.default_rng(0)
    t = np.round(np.linspace(0.0, 10.0, 51), 6)
    pos = np.column_stack([10.0 * t, np.zeros_like(t), np.full_like(t, 20.0)])
    state = np.hstack([pos, np.zeros((len(t), 6))])
    sigma = np.column_stack([0.1 + 0.05 * t, 0.1 + 0.03 * t, 0.05 + 0.01 * t])
    obstacles = [
        {"name": "tower", "footprint": [[40.0, 2.0], [60.0, 2.0], [60.0, 12.0], [40.0, 12.0]],
         "z_min": 0.0, "z_max": 30.0, "is_box": True},
        {"name": "shed", "footprint": [[70.0, -10.0], [78.0, -4.0], [80.0, -10.0]],  # clockwise
         "z_min": 0.0, "z_max": 8.0, "is_box": False},
    ]
    c = 4.0
    yaw = 0.3
    quat = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
    violating = (t >= 4.0) & (t <= 6.0)
    with RunWriter(path) as w:
        w.write("/sutm/summary", 10.0, {"scenario": "synthetic", "verdict": "SAFE" if (replan and final) else "UNSAFE",
                                        "duration_s": 10.0,
                                        "stage_seconds": {"nominal": 0.01, "lc": 0.002, "tube+scan": 0.003},
                                        **(summary_extra or {})})
        w.write("/sutm/scenario", 0.0, {"name": "synthetic", "vehicle": "quadrotor", "yaml": "name: synthetic\n",
                                        "state_names": [f"x{i}" for i in range(9)], "position_index": [0, 1, 2],
                                        "beta": 0.999, "obstacles": obstacles})
        for k in range(len(t)):
            desired = np.concatenate([pos[k] + [0.0, 0.2, 0.0], [10.0, 0, 0], [0, 0, 0]])
            w.write("/sutm/nominal", t[k], {"t": t[k], "state": state[k], "desired": desired})
            w.write("/sutm/lc", t[k], {"t": t[k], "P": np.zeros(81), "position_sigma": sigma[k]})
            mc_sig = sigma[k] * 1.1
            if nulls and k == 3:
                mc_sig = np.array([np.nan, mc_sig[1], mc_sig[2]])
            w.write("/sutm/mc/stats", t[k], {"t": t[k], "mean": state[k], "cov": np.zeros(81),
                                             "position_sigma": mc_sig, "var_se": np.zeros(9)})
            semi = c * sigma[k]
            w.write("/sutm/tube", t[k], {"t": t[k], "center": pos[k], "semi_axes": semi, "quat_wxyz": quat,
                                         "cov": np.zeros(9), "violating": bool(violating[k])})
        samples = pos[None] + np.cumsum(rng.normal(0, 0.1, (5, len(t), 3)), axis=1)
        w.write("/sutm/mc/samples", 0.0, {"t": t, "positions": samples})
        w.write("/sutm/scan", 10.0, {"c2": 16.27, "safe": False, "obstacles": [
            {"name": "tower", "min_ratio": 0.5, "clearance": -1.2, "clearance_t": 5.0,
             "first_violation_t": 4.0, "last_violation_t": 6.0},
            {"name": "shed", "min_ratio": math.inf, "clearance": 9.0, "clearance_t": 8.0,
             "first_violation_t": math.nan, "last_violation_t": math.nan}]})
        if replan:
            tower = np.array(obstacles[0]["footprint"])
            for m, buf in ((3, 1.5), (1, 6.0), (2, 3.0)):  # written out of order on purpose
                grown = tower + np.sign(tower - tower.mean(axis=0)) * buf
                path2 = np.array([[0.0, 0.0], [35.0, -buf - 2.0], [65.0, -buf - 2.0], [100.0, 0.0]])
                tree = rng.uniform([0, -20], [100, 20], (40, 2, 2))
                msg = {"m": m, "altitude": 20.0, "obstacle_names": ["tower"], "buffers": [buf],
                       "buffered_footprints": [grown], "path": path2 if m != 2 or not nulls else np.zeros((0, 2)),
                       "cost": math.nan if (nulls and m == 1) else 100.0 + buf,
                       "tree_edges": tree, "clearance": [math.nan if (nulls and m == 1) else buf - 1.0]}
                if m != 2:
                    msg["tube"] = {"t": t, "center": np.column_stack([pos[:, 0], np.full(len(t), -buf), pos[:, 2]]),
                                   "semi_axes": c * sigma, "quat_wxyz": np.tile(quat, (len(t), 1)),
                                   "violating": np.zeros(len(t), bool)}
                w.write("/sutm/replan/iteration", float(m), msg)
            res = {"reason": "converged", "safe": final, "length": 104.0, "iterations": 3,
                   "planner_obstacles": ["tower"]}
            if final:
                res["waypoints"] = [[0.0, 0.0, 20.0], [35.0, -3.5, 20.0], [65.0, -3.5, 20.0], [100.0, 0.0, 20.0]]
                res["verdict"] = "SAFE"
                fpos = pos + np.column_stack([np.zeros_like(t), -3.5 * np.sin(np.pi * t / 10.0), np.zeros_like(t)])
                for k in range(len(t)):
                    w.write("/sutm/nominal_final", t[k], {"t": t[k], "state": np.concatenate([fpos[k], np.zeros(6)]),
                                                          "desired": np.concatenate([fpos[k], np.zeros(6)])})
                    w.write("/sutm/tube_final", t[k], {"t": t[k], "center": fpos[k], "semi_axes": c * sigma[k],
                                                       "quat_wxyz": quat, "cov": np.zeros(9), "violating": False})
            w.write("/sutm/replan/result", 3.0, res)
    return path


@pytest.fixture()
def synthetic(tmp_path):
    return write_synthetic_run(tmp_path / "synthetic.mcap")


# ------------------------------------------------------------------ reader
def test_reader_on_real_run(quad_run):
    path, summary = quad_run
    t0 = time.perf_counter()
    run = load_run(path)
    assert time.perf_counter() - t0 < 3.0
    # 200 Monte Carlo runs cannot bound the risk below 1e-3: an honest UNVERIFIED
    assert run.name == "paper_quadrotor" and run.verdict == summary["verdict"] == "UNVERIFIED"
    K = len(run.nominal.t)
    assert run.nominal.position.shape == (K, 3) and run.nominal.desired.shape == (K, 3)
    assert run.lc.sigma.shape == (K, 3) and run.mc.sigma.shape == (len(run.mc.t), 3)
    # the desired path starts and ends on the declared waypoints
    assert np.allclose(run.nominal.desired[0], [0, 0, 0]) and np.allclose(run.nominal.desired[-1], [120, 0, 0])
    fig = summary["figures"]["max_position_sigma_m"]
    assert np.allclose(run.lc.sigma.max(axis=0), [fig["x"], fig["y"], fig["z"]], rtol=1e-9)
    S = run.mc_samples.shape[0]
    assert run.mc_samples.shape == (S, len(run.mc_samples[0]), 3) and S > 0
    assert len(run.tube) > 0 and run.tube.quat_wxyz.shape == (len(run.tube), 4)
    assert np.allclose(np.linalg.norm(run.tube.quat_wxyz, axis=1), 1.0)
    assert not run.tube.violating.any() and run.obstacles == []
    assert run.replan == [] and run.tube_final is None and run.nominal_final is None
    assert set(run.summary["stage_seconds"]) >= {"nominal", "lc"}


def test_reader_on_replanned_run(replan_run):
    path, summary = replan_run
    run = load_run(path)
    assert [o.name for o in run.obstacles] == ["west", "middle", "east"]
    assert run.tube.violating.any()  # the declared plan flies through the buildings
    assert run.replan and run.replan_result["iterations"] == len(run.replan)
    assert [it.m for it in run.replan] == sorted(it.m for it in run.replan)
    for it in run.replan:
        assert len(it.buffered_footprints) == len(it.obstacle_names) == len(it.buffers)
        assert it.tree_edges.ndim == 3 and it.tree_edges.shape[1:] == (2, 2)
        assert it.path.shape[1] == 2 and it.altitude == 30.0
    assert run.verdict == summary["verdict"]
    assert run.nominal_final is not None and run.tube_final is not None
    if run.replan_result.get("safe"):
        assert not run.tube_final.violating.any()
    wp = np.array(run.replan_result["waypoints"])
    assert np.allclose(run.nominal_final.desired[0], wp[0], atol=1e-6)


def test_reader_synthetic_nulls_and_partial_iterations(synthetic):
    run = load_run(synthetic)
    assert [it.m for it in run.replan] == [1, 2, 3]
    it1, it2, it3 = run.replan
    assert math.isnan(it1.cost) and np.isnan(it1.clearance).all()
    assert it2.tube is None and it2.path.shape == (0, 2)
    assert it3.tube is not None and len(it3.tube) == 51
    assert it1.obstacle_names == ["tower"] and it1.buffered_footprints[0].shape == (4, 2)
    assert np.isnan(run.mc.sigma[3, 0]) and np.isfinite(run.mc.sigma[4]).all()
    shed = run.scan["obstacles"][1]
    assert shed["min_ratio"] is None and shed["first_violation_t"] is None  # inf/nan stored as null
    assert run.verdict == "SAFE" and run.tube_final is not None and len(run.nominal_final.t) == 51


def test_reader_handles_absent_optional_topics(tmp_path):
    path = write_synthetic_run(tmp_path / "plain.mcap", replan=False, nulls=False)
    run = load_run(path)
    assert run.replan == [] and run.replan_result is None and run.tube_final is None
    assert run.verdict == "UNSAFE"


# ------------------------------------------------------------------ error cases
def _mcap_with_profile(path: Path, profile: str) -> Path:
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile=profile, library="test")
        sid = w.register_schema(name="x", encoding="jsonschema", data=b"{}")
        cid = w.register_channel(topic="/chatter", message_encoding="json", schema_id=sid)
        w.add_message(channel_id=cid, log_time=0, publish_time=0, data=json.dumps({"a": 1}).encode())
        w.finish()
    return path


def test_missing_file(tmp_path):
    with pytest.raises(RunFileError, match="no such file") as e:
        load_run(tmp_path / "nope.mcap")
    assert "\n" not in str(e.value) and "nope.mcap" in str(e.value)


@pytest.mark.parametrize("keep", [0.0, 0.5, 0.999])
def test_truncated_file(quad_run, tmp_path, keep):
    data = Path(quad_run[0]).read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:max(9, int(len(data) * keep))])
    with pytest.raises(RunFileError, match="truncated") as e:
        load_run(cut)
    assert "\n" not in str(e.value) and "cut.mcap" in str(e.value)


def test_foreign_files(tmp_path):
    text = tmp_path / "notes.mcap"
    text.write_text("hello\n")
    with pytest.raises(RunFileError, match="not an MCAP file"):
        load_run(text)
    ros = _mcap_with_profile(tmp_path / "ros.mcap", "ros2")
    with pytest.raises(RunFileError, match="not an? sutm run .*'ros2'"):
        load_run(ros)
    # right profile, but no scenario: not a run either
    with RunWriter(tmp_path / "empty.mcap") as w:
        w.write("/sutm/summary", 0.0, {"verdict": "SAFE"})
    with pytest.raises(RunFileError, match="not an? sutm run"):
        load_run(tmp_path / "empty.mcap")
    with pytest.raises(RunFileError, match="is a directory"):
        load_run(tmp_path)


def _cli(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "sutm.pipeline.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_cli_view_errors_are_one_line_exit_2(quad_run, tmp_path):
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(Path(quad_run[0]).read_bytes()[:5000])
    foreign = _mcap_with_profile(tmp_path / "ros.mcap", "ros2")
    for path, needle in ((tmp_path / "missing.mcap", "no such file"), (cut, "truncated"),
                         (foreign, "not a sutm run")):
        r = _cli("view", str(path), "--port", "0")
        assert r.returncode == 2, (path, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0] and lines[0].startswith("sutm: error: "), r.stderr
    r = _cli("view", str(quad_run[0]), "--host", "203.0.113.7")  # TEST-NET-3: not a local address
    assert r.returncode == 2 and "cannot listen" in r.stderr
    # `run --view` checks the address before the run: nothing is simulated or written
    out = tmp_path / "never"
    r = _cli("run", str(SCENARIOS / "paper_quadrotor.yaml"), "--out", str(out), "--view", "--host", "bad host!!", "-q")
    assert r.returncode == 2 and "cannot resolve host" in r.stderr and r.stderr.count("\n") == 1, r.stderr
    assert not out.exists()


def test_viewer_never_imports_stages(quad_run):
    code = ("import sys; import sutm.pipeline.cli; from sutm.viewer import app, screenshot, browser;"
            "from sutm.viewer.mcap_reader import load_run; import viser;"
            f"r = load_run({str(quad_run[0])!r});"
            "s = viser.ViserServer(host='127.0.0.1', port=0, verbose=False); a = app.ViewerApp(s, r);"
            "a.close(); s.stop();"
            "bad = [m for m in sys.modules if m.startswith('sutm.stages')]; print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


# ------------------------------------------------------------------ geometry
def test_extrude_closed_outward_prism():
    for fp in ([[0, 0], [4, 0], [4, 3], [0, 3]], [[0, 0], [0, 3], [4, 3], [4, 0]], [[0, 0], [2, -1], [3, 1], [1, 2]]):
        v, f = geo.extrude(np.array(fp, float), 1.0, 6.0)
        tri = v[f].astype(float)
        # divergence theorem: signed volume > 0 iff faces wind outward
        vol = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
        x, y = np.array(fp, float).T
        area = 0.5 * abs(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
        assert vol == pytest.approx(area * 5.0)
        edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        _, counts = np.unique(edges, axis=0, return_counts=True)
        assert np.all(counts == 2)  # watertight


def test_icosphere_and_lines():
    for sub, nv, nf in ((0, 12, 20), (1, 42, 80), (2, 162, 320)):
        v, f = geo.icosphere(sub)
        assert v.shape == (nv, 3) and f.shape == (nf, 3)
        assert np.allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-6)
    seg = geo.polyline_segments(np.array([[0, 0, 0], [1, 0, 0], [np.nan, 0, 0], [3, 0, 0], [4, 0, 0]]))
    assert seg.shape == (1 + 1, 2, 3)
    assert list(geo.stride_index(10, 4)) == [0, 4, 8, 9] and list(geo.stride_index(9, 4)) == [0, 4, 8]


def _in_view(points, cam, look, fov, aspect):
    d = (look - cam) / np.linalg.norm(look - cam)
    right = np.cross(d, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, d)
    rel = points - cam
    depth = rel @ d
    return np.all(depth > 0) and np.all(np.abs(rel @ up) / depth <= math.tan(fov / 2) + 1e-9) and \
        np.all(np.abs(rel @ right) / depth <= math.tan(fov / 2) * aspect + 1e-9)


def test_camera_frames_the_box():
    lo, hi = np.array([-200.0, -80, 0]), np.array([200.0, 100, 100])
    fov = math.radians(75)
    for direction in ((-0.3, -1, 0.55), (-0.35, -1, 1.05), (1, 0.2, 0.3)):
        cam, look = geo.camera_pose(lo, hi, fov, direction=direction, aspect=1.3)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        assert _in_view(corners, cam, look, fov, 1.3)
        assert not _in_view(corners, look + (cam - look) * 0.7, look, fov, 1.3)  # and not far too distant


# ------------------------------------------------------------------ scene on a server (no browser)
@pytest.fixture()
def server():
    import viser

    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()


def test_the_service_points_the_initial_camera_at_the_story_before_any_tab(replan_run, server):
    """ViewerService sets viser's initial camera (what a new tab renders before its own view is
    built) to the story's pose: the critical building in view, the same pose the tab's app sets."""
    from sutm.viewer.app import ViewerService, story_camera
    from sutm.viewer.story import plan_views

    run = load_run(replan_run[0])
    views = plan_views(run)
    crit = views[0].critical
    assert crit is not None
    svc = ViewerService(server, run)
    try:
        cam = np.array(server.initial_camera.position)
        look = np.array(server.initial_camera.look_at)
        pos, want = story_camera(run, views)
        assert np.allclose(cam, pos) and np.allclose(look, want)
        o = next(o for o in run.obstacles if o.name == crit["name"])
        corners = np.column_stack([o.footprint, np.full(len(o.footprint), min(o.z_max, 50.0))])
        assert _in_view(corners, cam, look, server.initial_camera.fov, 1.3)
    finally:
        svc.close()


def test_scene_of_real_replanned_run(replan_run, server):
    from sutm.viewer.app import VIOLATING, ViewerApp

    run = load_run(replan_run[0])
    t0 = time.perf_counter()
    app = ViewerApp(server, run)
    try:
        assert time.perf_counter() - t0 < 3.0 and app.build_seconds < 3.0
        for key in ("grid", "buildings", "labels", "paths", "flown", "tube", "buffers", "tree", "planner_path",
                    "markers", "vehicle", "current", "first_violation"):
            assert key in app.layers, key
            assert app.layers[key].checkbox is not None, key
        assert not app.layers["tree"].on and not app.layers["samples"].on  # heavy layers off by default
        keys = [v.key for v in app.views]
        assert keys[0] == "declared" and keys[-1] == "final" and all(k.startswith("iteration") for k in keys[1:-1])
        # opens on the story: the declared plan violates a building, so it is shown first, tinted
        assert app.view.key == "declared" and app.plan_choice.value == "declared"
        crit = app.view.critical
        assert crit is not None and crit["clearance"] < 0
        assert "UNSAFE" in app.story_md.content and crit["name"] in app.story_md.content
        # the declared tube: its clear stretches as translucent envelopes (one per run of clear
        # samples), each run of violating samples as an opaque vermillion envelope; all drawn unlit
        # with their flat lighting baked per face (GLB, KHR_materials_unlit)
        tube_nodes = app.layers["tube"].per_plan["declared"]
        red = [n for n in tube_nodes if "/violating_" in n.name]
        assert len(red) == len(geo.runs(run.tube.violating)) >= 1
        clear = [n for n in tube_nodes if "/clear_" in n.name]
        assert len(clear) == len(geo.runs(~run.tube.violating)) >= 1
        assert len(tube_nodes) == len(clear) + len(red)
        from sutm.viewer.glb import read_glb, srgb_to_linear

        for n in clear + red:
            gltf, binary = read_glb(bytes(n.glb_data))
            mat = gltf["materials"][0]
            assert "KHR_materials_unlit" in mat["extensions"] and mat["doubleSided"] is False
            if n in clear:
                assert mat["alphaMode"] == "BLEND" and mat["pbrMetallicRoughness"]["baseColorFactor"][3] == 0.25
            else:
                assert mat["alphaMode"] == "OPAQUE"
                acc = gltf["accessors"][1]
                view = gltf["bufferViews"][acc["bufferView"]]
                col = np.frombuffer(binary, np.uint8, view["byteLength"], view["byteOffset"]).reshape(-1, 4)[:, :3] / 255.0
                base = srgb_to_linear(VIOLATING)
                ratio = col[:, base > 0] / base[base > 0]  # every face: vermillion times its light factor
                assert np.allclose(ratio, ratio[:, :1], atol=0.05) and ratio.min() > 0.3
                assert np.all(col[:, base == 0] == 0)
        assert app.triangles[red[0].name] > 0
        assert all(n.visible for n in tube_nodes)
        assert not any(n.visible for n in app.layers["tube"].per_plan["final"])
        hit = [n for n in app.layers["buildings"].per_plan["declared"] if n.name.endswith("/violated")]
        assert hit and hit[0].visible
        # the camera frames the story: the critical building is in view
        cam = np.array(server.initial_camera.position)
        look = np.array(server.initial_camera.look_at)
        o = next(o for o in run.obstacles if o.name == crit["name"])
        corners = np.column_stack([o.footprint, np.full(len(o.footprint), min(o.z_max, 50.0))])
        assert _in_view(corners, cam, look, server.initial_camera.fov, 1.3)
        # the slider drives the vehicle along the plan shown
        k = len(run.nominal.t) // 2
        app.time_slider.value = k
        assert app.step == k and np.allclose(app.vehicle.position, run.nominal.position[k])
        assert f"{run.nominal.t[k]:.2f} s" in app.time_text.value
        # switching to the final plan changes scene, tint and panel together
        app.plan_choice.value = "final"
        assert app.view.key == "final"
        assert np.allclose(app.vehicle.position, run.nominal_final.position[app.step])
        j = np.searchsorted(run.tube_final.t, run.nominal_final.t[app.step] + 1e-9, side="right") - 1
        assert np.allclose(app.current_ellipsoid.position, run.tube_final.center[j])
        assert all(n.visible for n in app.layers["tube"].per_plan["final"])
        assert not any(n.visible for n in app.layers["tube"].per_plan["declared"])
        assert "replanned plan" in app.story_md.content
        ms = [it.m for it in run.replan]
        assert app.iteration == ms[-1]
        # a planner iteration: only its planner state is visible
        app.layers["tree"].checkbox.value = True
        app.plan_choice.value = f"iteration {ms[0]}"
        for key in ("tree", "planner_path"):
            vis = {m: all(n.visible for n in nodes) for m, nodes in app.layers[key].per_iteration.items()}
            assert vis[ms[0]] and not any(v for m, v in vis.items() if m != ms[0]), key
        assert f"planner iteration {ms[0]}" in app.story_md.content
        # layer toggles
        app.layers["buildings"].checkbox.value = False
        assert not any(n.visible for nodes in app.layers["buildings"].per_plan.values() for n in nodes)
        app.layers["tree"].checkbox.value = False
        assert not any(n.visible for nodes in app.layers["tree"].per_iteration.values() for n in nodes)
        assert len(app.plots) == 1
        # legend: a swatch per coloured layer
        assert app.legend.content.count("border-radius:3px") >= 8
        # picking: a ray straight down onto the critical building selects it
        c = np.nanmean(o.footprint, axis=0)

        class _Ev:
            ray_origin = (float(c[0]), float(c[1]), o.z_max + 100.0)
            ray_direction = (0.0, 0.0, -1.0)

        app._on_building_click(_Ev())
        assert app.selected == crit["name"] and "clearance" in app.selected_md.content
    finally:
        app.close()


def test_ray_pick_against_brute_force():
    import matplotlib.path as mp

    from sutm.viewer.mcap_reader import Obstacle
    from sutm.viewer.story import ray_pick

    rng = np.random.default_rng(3)
    obst = []
    for k in range(15):
        c = rng.uniform(-100, 100, 2)
        ang = np.sort(rng.uniform(0, 2 * np.pi, 6))
        fp = c + 10 * np.stack([np.cos(ang), np.sin(ang)], 1)
        obst.append(Obstacle(f"o{k}", fp, 0.0, float(rng.uniform(10, 60))))
    for _ in range(200):
        o = rng.uniform(-150, 150, 3) + np.array([0, 0, 80])
        d = rng.normal(size=3)
        d[2] = -abs(d[2]) - 0.2
        hit = ray_pick(obst, o, d)
        # brute force: march along the ray in 1 cm steps; the first step inside any obstacle (lowest
        # index among those containing it), each obstacle's containment by matplotlib's point-in-polygon
        ts = np.linspace(0, 600, 60001)
        pts = o + ts[:, None] * (d / np.linalg.norm(d))
        inside = np.stack([(ob.z_min <= pts[:, 2]) & (pts[:, 2] <= ob.z_max)
                           & mp.Path(ob.footprint).contains_points(pts[:, :2]) for ob in obst], axis=1)
        rows = np.flatnonzero(inside.any(axis=1))
        first = (int(np.argmax(inside[rows[0]])), float(ts[rows[0]])) if len(rows) else None
        if first is None:
            assert hit is None or hit[1] > 599
        else:
            assert hit is not None and hit[0] == first[0] and abs(hit[1] - first[1]) < 0.02


def test_playback_advances_and_loops(synthetic, server):
    from sutm.viewer.app import ViewerApp

    run = load_run(synthetic)
    app = ViewerApp(server, run, fps=50.0)
    try:
        app.plan_choice.value = "final"
        app.speed.value = "4x"
        app.toggle_play()
        assert app.playing and app.play_button.label == "Pause"
        time.sleep(0.6)
        # 0.6 s wall at 4x = 2.4 s of flight = ~12 steps of 0.2 s
        assert 6 <= app.step <= 18, app.step
        app.toggle_play()
        k = app.step
        time.sleep(0.2)
        assert app.step == k and app.play_button.label == "Play"
        app.speed.value = "16x"
        app.loop.value = False
        app.toggle_play()
        time.sleep(1.2)  # 10 s flight at 16x: the end is reached and playback stops
        assert not app.playing and app.step == len(app.plan()[0].t) - 1
    finally:
        app.close()


def test_scene_of_synthetic_run(synthetic, server):
    from sutm.viewer.app import ViewerApp

    run = load_run(synthetic)
    app = ViewerApp(server, run)
    try:
        assert set(app.layers["buffers"].per_iteration) == {1, 2, 3}
        assert set(app.layers["planner_path"].per_iteration) == {1, 3}    # iteration 2 has an empty path
        # the clockwise shed footprint is reoriented; both buildings drawn, the violated one tinted
        names = sorted(n.name.rsplit("/", 1)[1] for n in app.layers["buildings"].per_plan["declared"])
        assert names == ["clear", "violated"]
        app.plan_choice.value = "iteration 1"
        app.set_step(10 ** 6)  # clamped
        assert app.step == len(app.plan()[0].t) - 1
    finally:
        app.close()


VERIFIED = {
    "verdict": "SAFE",
    "verdict_reasons": [{"code": "tube_clear", "message": "the beta-tube of the replanned plan is clear"},
                        {"code": "mc_upper_bound_within_budget", "message": "1 of 2,000 runs collided (tower: 1)"},
                        "a plain-string reason", {"code": "junk"}],
    "verification": {"plan": "replanned", "runs": 2000, "collision_probability": 0.0005, "upper95": 0.00237,
                     "lower95": 2.6e-5, "budget": 0.01, "diverged_runs": 0,
                     "per_obstacle": {"tower": {"count": 1, "fraction": 0.0005, "upper95": 0.00237, "lower95": 2.6e-5},
                                      "shed": "not a number", "ghost": {"fraction": None}}},
}


def test_verification_of_the_final_plan_in_the_panel(tmp_path, server):
    from sutm.viewer.app import ViewerApp

    run = load_run(write_synthetic_run(tmp_path / "v.mcap", summary_extra=VERIFIED))
    app = ViewerApp(server, run)
    try:
        md = app.verification_md.content
        assert "the beta-tube of the replanned plan is clear" in md and "1 of 2,000 runs collided" in md
        assert "a plain-string reason" in md
        assert "Monte Carlo of the replanned plan" in md and "2,000 runs" in md
        assert "0.05 %" in md and "0.237 %" in md and "budget 1 %" in md and "**tower** 0.05 %" in md
        assert "shed" not in md and "ghost" not in md  # malformed entries dropped, not shown as 0
        final = app.view_by_key["final"]
        assert final.mc == {"tower": 0.0005}
        assert "tower" not in app.views[0].mc  # the replanned plan's MC is not the declared plan's
    finally:
        app.close()


def test_verification_shapes_read_defensively(tmp_path):
    from sutm.viewer.story import plan_views, verification

    run = load_run(write_synthetic_run(tmp_path / "a.mcap"))
    assert verification(run) is None
    run.summary = {"verification": {"plan": "declared", "runs": "many", "per_obstacle": {"tower": 0.25, "x": True}},
                   "verdict_reasons": "not a list"}
    ver = verification(run)
    assert ver["runs"] is None and ver["reasons"] == [] and list(ver["per_obstacle"]) == ["tower"]
    views = plan_views(run)
    assert views[0].mc["tower"] == 0.25 and views[-1].key == "final" and views[-1].mc == {}
    run.summary = {"verification": [1, 2], "verdict_reasons": [{"message": "why"}]}
    assert verification(run)["reasons"] == [("", "why")] and verification(run)["per_obstacle"] == {}


def test_seek_box_and_rate_limited_readouts(synthetic, server):
    from sutm.viewer.app import ViewerApp

    run = load_run(synthetic)
    app = ViewerApp(server, run)
    app._stop.set()
    app._thread.join()  # drive the steps by hand
    try:
        traj, _ = app.plan()
        app.seek.value = 4.3  # what the browser's "Go to t" box sends
        k = int(np.searchsorted(traj.t, 4.3, side="right") - 1)
        assert app.step == k and app.time_slider.value == k and f"t = {traj.t[k]:.2f} s" in app.time_text.value
        cursor = np.asarray(app.plots[0].data[-1])
        assert np.flatnonzero(np.isfinite(cursor)).tolist() == [int(np.searchsorted(app._plot_t, traj.t[k]))]
        # while playing, only the marker and its ellipsoid follow every step; the read-outs at SLOW_HZ
        app.playing = True
        app._last_cursor = 0.0
        app.set_step(10)
        app.set_step(11)
        assert np.allclose(app.vehicle.position, traj.position[11])
        assert "step 10 of" in app.time_text.value and app.seek.value == pytest.approx(traj.t[10])
        assert app.time_slider.value == 10
        app.toggle_play(False)  # pausing brings them up to date
        assert "step 11 of" in app.time_text.value and app.seek.value == pytest.approx(traj.t[11])
        assert app.time_slider.value == 11 and app.step == 11
    finally:
        app.close()


def test_open_field_run_has_no_planner_controls(quad_run, server):
    from sutm.viewer.app import ViewerApp

    app = ViewerApp(server, load_run(quad_run[0]))
    try:
        assert app.plan_choice is None and app.view.key == "declared"
        assert "buildings" not in app.layers or app.layers["buildings"].checkbox is None
        assert "tube" in app.layers and "samples" in app.layers
    finally:
        app.close()


def test_serve_binds_localhost_by_default(quad_run):
    import inspect

    from sutm.viewer.app import check_address, serve

    assert inspect.signature(serve).parameters["host"].default == "127.0.0.1"
    s = serve(quad_run[0], port=0, block=False)
    try:
        assert s.get_host() == "127.0.0.1" and s.get_port() > 0
        assert s._sutm_viewer.run.name == "paper_quadrotor"
    finally:
        s._sutm_viewer.close()
        s.stop()
    with pytest.raises(ViewerError, match="cannot listen"):
        check_address("203.0.113.7", 8080)


def test_cli_view_serves_and_stops_on_signal(quad_run):
    import re
    import signal
    import urllib.request

    for sig in (signal.SIGINT, signal.SIGTERM):
        p = subprocess.Popen([sys.executable, "-m", "sutm.pipeline.cli", "view", str(quad_run[0]), "--port", "0"],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        try:
            port = None
            for line in p.stdout:
                m = re.search(r"sutm view: paper_quadrotor \(UNVERIFIED\) at http://127\.0\.0\.1:(\d+)", line)
                if m:
                    port = int(m.group(1))
                    break
            assert port, "no URL line"
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as r:
                assert r.status == 200
            p.send_signal(sig)
            assert p.wait(timeout=15) == 0
        finally:
            if p.poll() is None:
                p.kill()
            p.stdout.close()


# ------------------------------------------------------------------ large cities (level of detail)
def big_city_run(nx: int, ny: int, seed: int = 7):
    """A RunData (no file) of an nx x ny grid city: 60 m blocks, one box per block (24-36 m a
    side, 18-120 m tall), a straight street flight at 40 m along y = 30 m (between block rows 0
    and 1) with a β-tube of 1-3 m semi-axes; the scan names the two buildings beside the street
    nearest the middle of the flight, one of them violated."""
    from pathlib import Path as _P

    from sutm.viewer.mcap_reader import Obstacle, RunData, Trajectory, Tube

    rng = np.random.default_rng(seed)
    ii, jj = np.divmod(np.arange(nx * ny), ny)
    cx, cy = ii * 60.0, (jj - ny // 2) * 60.0
    sx, sy = rng.uniform(24, 36, nx * ny), rng.uniform(24, 36, nx * ny)
    top = rng.choice([18.0, 25.0, 45.0, 60.0, 80.0, 120.0], nx * ny)
    obstacles = [Obstacle(f"b{k}", np.array([[x - a / 2, y - b / 2], [x + a / 2, y - b / 2], [x + a / 2, y + b / 2],
                                             [x - a / 2, y + b / 2]]), 0.0, float(h), True)
                 for k, (x, y, a, b, h) in enumerate(zip(cx, cy, sx, sy, top))]
    length = (nx - 1) * 60.0
    t = np.linspace(0.0, length / 6.0, max(int(length / 6.0 / 0.1), 2) + 1)
    pos = np.column_stack([6.0 * t, np.full_like(t, 30.0), np.full_like(t, 40.0)])
    traj = Trajectory(t=t, position=pos, desired=pos.copy())
    semi = np.column_stack([1 + 2 * t / t[-1]] * 3)
    mid = (nx // 2) * ny + ny // 2
    viol = np.abs(pos[:, 0] - cx[mid]) < 10.0
    tube = Tube(t=t, center=pos, semi_axes=semi, quat_wxyz=np.tile([1.0, 0, 0, 0], (len(t), 1)), violating=viol)
    scan = {"safe": False, "obstacles": [
        {"name": f"b{mid}", "clearance": -1.0, "min_ratio": 0.5, "first_violation_t": float(t[viol][0]),
         "last_violation_t": float(t[viol][-1]), "violated": True},
        {"name": f"b{mid + 1}", "clearance": 3.0, "min_ratio": 2.0, "first_violation_t": None,
         "last_violation_t": None}]}
    return RunData(path=_P("big.mcap"), scenario={"name": "big", "vehicle": "quadrotor", "beta": 0.999},
                   obstacles=obstacles, nominal=traj, tube=tube, scan=scan, summary={"verdict": "UNSAFE"})


def test_near_buildings_is_a_superset_of_the_exact_neighbourhood():
    """Every building whose footprint comes within NEAR_DISTANCE of the flight (shapely's exact
    polygon-to-polyline distance) is drawn in full; none much farther is."""
    import shapely

    from sutm.viewer.app import NEAR_DISTANCE
    from sutm.viewer.story import near_buildings, plan_views

    run = big_city_run(30, 12)
    run.nominal.position[:, 1] += 8.0 * np.sin(run.nominal.t / 7.0)  # a wavy path, not grid-aligned
    views = plan_views(run)
    near = near_buildings(run, views, NEAR_DISTANCE)
    line = shapely.LineString(run.nominal.position[:, :2])
    exact = np.array([shapely.Polygon(o.footprint).distance(line) for o in run.obstacles])
    named = {r["name"] for r in run.scan["obstacles"]}
    assert np.all(near[exact <= NEAR_DISTANCE]), "a building within the near distance was merged away"
    assert not np.any(near[(exact > NEAR_DISTANCE + 40.0) & ~np.isin([o.name for o in run.obstacles], list(named))])
    assert 0.1 < near.mean() < 0.6
    assert all(near[i] for i, o in enumerate(run.obstacles) if o.name in named)


def test_arc_samples_cover_the_polyline_within_half_a_step():
    """Equal arc-length samples, both ends kept, spacing <= step; every point of the polyline
    (brute force: 200 points per segment) within step / 2 of a sample; dense input (a flown
    trajectory) thinned to ~one point a step; degenerate inputs (one point, repeated points)."""
    from scipy.spatial import cKDTree

    from sutm.viewer.story import arc_samples

    rng = np.random.default_rng(3)
    poly = np.cumsum(rng.normal(0.0, 20.0, (40, 2)), axis=0)
    poly[5] = poly[4]  # a zero-length segment
    step = 15.0
    pts = arc_samples(poly, step)
    np.testing.assert_allclose(pts[[0, -1]], poly[[0, -1]], atol=1e-9)
    assert np.all(np.linalg.norm(np.diff(pts, axis=0), axis=1) <= step + 1e-9)
    s = np.linspace(0.0, 1.0, 200)[:, None, None]
    dense = (poly[:-1] + s * np.diff(poly, axis=0)[None]).reshape(-1, 2)
    assert cKDTree(pts).query(dense)[0].max() <= step / 2 + 1e-9
    t = np.linspace(0.0, 100.0, 10_001)  # 6 m/s, 100 samples a second: 600 m
    fine = np.column_stack([6.0 * t, np.zeros_like(t)])
    assert len(arc_samples(fine, step)) == 41
    assert arc_samples(poly[:1], step).shape == (1, 2)
    assert len(arc_samples(np.repeat(poly[:1], 3, axis=0), step)) == 1


def test_large_city_level_of_detail(tmp_path):
    """10,000 buildings: the distant ones in one static node, the scene's node count independent
    of the city's size (name labels aside, at most MAX_LABELS), every building drawn, picking
    still exact."""
    import viser

    from sutm.viewer import app as A

    counts = {}
    for side in (20, 100):
        run = big_city_run(side, side)
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
        try:
            app = A.ViewerApp(server, run)
            try:
                nodes = len(server.scene._handle_from_node_name)
                far = [n for n in app.layers["buildings"].nodes]
                assert len(far) == 1, "the distant buildings are not one node"
                assert app.near.sum() <= 4 * side + 2  # the rows beside the street
                assert app.far_drawn + app.far_roofs == (~app.near).sum() and app.far_dropped == 0
                labels = sum(len(app.layers[k].nodes) for k in ("labels", "labels_all"))
                assert labels <= A.MAX_LABELS
                counts[side] = nodes - labels
                # the camera and marker sizes follow the flight, not the whole city
                assert app.marker_radius < 15.0
                # the tube envelopes stay within their ring budget however long the flight
                env = [n for ns in app.layers["tube"].per_plan.values() for n in ns if "/clear_" in n.name]
                assert env and all(app.triangles[n.name] <= 2 * A.TUBE_SIDES * (A.MAX_TUBE_RINGS + 2) for n in env)
                # a click on a far building's roof picks it
                k = len(run.obstacles) - 1
                o = run.obstacles[k]
                assert not app.near[k]
                c = o.footprint.mean(axis=0)

                class _Ev:
                    ray_origin = (float(c[0]), float(c[1]), o.z_max + 50.0)
                    ray_direction = (0.0, 0.0, -1.0)

                app._on_building_click(_Ev())
                assert app.selected == o.name
            finally:
                app.close()
        finally:
            server.stop()
    assert counts[100] == counts[20] < 100, f"scene nodes (names aside) grow with the city: {counts}"


def test_far_mesh_triangle_budget():
    """Beyond FAR_WALL_TRIANGLES the farthest buildings are roofs only, beyond FAR_TRIANGLES none."""
    import viser

    from sutm.viewer import app as A

    run = big_city_run(60, 60)
    old = A.FAR_WALL_TRIANGLES, A.FAR_TRIANGLES
    A.FAR_WALL_TRIANGLES, A.FAR_TRIANGLES = 10_000, 14_000
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        app = A.ViewerApp(server, run)
        try:
            far = app.layers["buildings"].nodes[0]
            assert app.triangles[far.name] == 14_000  # boxes: 10 triangles with walls (no bottom), 2 as a roof
            assert app.far_drawn == 10_000 // 10 and app.far_roofs == 4_000 // 2 and app.far_dropped > 0
            assert app.far_drawn + app.far_roofs + app.far_dropped == (~app.near).sum()
        finally:
            app.close()
    finally:
        A.FAR_WALL_TRIANGLES, A.FAR_TRIANGLES = old
        server.stop()


def test_tube_envelope():
    """The swept envelope is a closed, outward-facing surface whose ring at each centre is the
    ellipsoid's outline seen along the path (support function checked against scipy's rotation)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    n, sides = 40, 12
    t = np.linspace(0.0, 6.0, n)
    c = np.column_stack([5.0 * t, 3.0 * np.sin(t), 40.0 + 0.5 * t])
    axes = 0.3 + np.abs(rng.normal(1.0, 0.3, (n, 3)))
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    v, f = geo.tube_envelope(c, axes, q, sides=sides)
    assert v.shape == (n * sides + 2, 3) and f.shape == (2 * (n - 1) * sides + 2 * sides, 3)
    edges = {tuple(e) for e in np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])}
    assert len(edges) == 3 * len(f) and all((b, a) in edges for a, b in edges)  # closed, consistent
    tri = v[f].astype(float)
    assert np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() > 0  # outward
    R = Rotation.from_quat(q, scalar_first=True).as_matrix()
    tan = np.gradient(c, axis=0)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    rings = v[: n * sides].reshape(n, sides, 3).astype(float) - c[:, None, :]
    for k in range(n):
        assert np.allclose(rings[k] @ tan[k], 0.0, atol=1e-4)  # in the plane normal to the path
        cov = R[k] @ np.diag(axes[k] ** 2) @ R[k].T
        for _ in range(5):
            w = rng.normal(size=3)
            w -= tan[k] * (w @ tan[k])
            w /= np.linalg.norm(w)
            h = math.sqrt(w @ cov @ w)  # the ellipsoid's extent along w
            reach = np.max(rings[k] @ w)
            assert h * math.cos(math.pi / sides) - 1e-4 <= reach <= h + 1e-4
    assert geo.tube_envelope(c[:1], axes[:1], q[:1])[1].shape == (0, 3)
    assert geo.runs(np.array([1, 1, 0, 1, 0, 0, 1], bool)) == [(0, 2), (3, 4), (6, 7)]
    assert geo.runs(np.zeros(3, bool)) == []


def test_mesh_and_line_helpers():
    """extrude_many = extrude prism by prism (clockwise input too), outward faces; roofs face +z;
    Douglas–Peucker keeps every dropped point within the tolerance; the grid's lines."""
    rng = np.random.default_rng(5)
    fps, z0, z1 = [], [], []
    for k in (3, 4, 4, 5, 8, 4):
        ang = np.sort(rng.uniform(0, 2 * np.pi, k))
        fp = rng.uniform(-50, 50, 2) + rng.uniform(3, 9) * np.stack([np.cos(ang), np.sin(ang)], 1)
        fps.append(fp[::-1] if k == 4 else fp)  # some clockwise
        z0.append(float(rng.uniform(0, 2)))
        z1.append(float(rng.uniform(10, 40)))

    def tris(v, f):
        return sorted(tuple(np.round(v[t], 4).ravel()) for t in f)

    v, f = geo.extrude_many(fps, z0, z1)
    assert tris(v, f) == tris(*geo.merge([geo.extrude(fp, a, b) for fp, a, b in zip(fps, z0, z1)]))
    for i, fp in enumerate(fps):  # outward: each face normal points away from its prism's axis
        c = np.array([*np.mean(fp, axis=0), 0.5 * (z0[i] + z1[i])])
        vi, fi = geo.extrude(fp, z0[i], z1[i])
        a, b, cc = vi[fi[:, 0]], vi[fi[:, 1]], vi[fi[:, 2]]
        nrm = np.cross(b - a, cc - a)
        assert np.all(np.sum(nrm * ((a + b + cc) / 3 - c), axis=1) > 0)
    vb, fb = geo.extrude_many(fps, z0, z1, bottom=False)
    assert len(fb) == len(f) - sum(len(fp) - 2 for fp in fps)
    vr, fr = geo.roofs(fps, z1)
    assert len(fr) == sum(len(fp) - 2 for fp in fps)
    a, b, cc = vr[fr[:, 0]], vr[fr[:, 1]], vr[fr[:, 2]]
    assert np.all(np.cross(b - a, cc - a)[:, 2] > 0)

    t = np.linspace(0, 20, 2001)
    p = np.column_stack([t, 3 * np.sin(t / 3), 0.1 * t])
    for tol in (0.001, 0.05, 0.5):
        keep = geo.simplify_polyline(p, tol)
        assert keep[0] == 0 and keep[-1] == len(p) - 1 and np.all(np.diff(keep) > 0)
        for a_, b_ in zip(keep[:-1], keep[1:]):  # every dropped point within tol of its chord
            seg = p[b_] - p[a_]
            rel = p[a_:b_ + 1] - p[a_]
            s = np.clip(rel @ seg / (seg @ seg), 0, 1)
            assert np.max(np.linalg.norm(rel - s[:, None] * seg, axis=1)) <= tol * (1 + 1e-9)
    assert len(geo.simplify_polyline(p, 0.5)) < len(geo.simplify_polyline(p, 0.05)) < 200
    line = np.column_stack([np.linspace(0, 1, 50), np.zeros(50), np.zeros(50)])
    assert list(geo.simplify_polyline(line, 1e-6)) == [0, 49]

    seg, col = geo.grid_segments((5.0, -3.0), (40.0, 20.0), 5.0, 5, 0.0, (1, 1, 1), (9, 9, 9))
    xs = sorted(set(np.round(seg[seg[:, 0, 0] == seg[:, 1, 0]][:, 0, 0], 6)))
    assert xs == list(np.arange(-15.0, 25.1, 5.0))
    assert np.all(col[np.isclose(seg[:, 0, 0] % 25.0, 0) & (seg[:, 0, 0] == seg[:, 1, 0])] == 9)


def test_flat_lit_glb_is_a_valid_glb_with_the_baked_face_colours():
    """viewer/glb.py against an independent reader (trimesh's glTF loader) and by hand: positions
    are the faces' vertices in order, every face's colour is its linear base colour times
    ambient + diffuse max(0, n.l), the unlit extension is declared, chunks are 4-byte aligned."""
    import io

    import trimesh

    from sutm.viewer.glb import face_shade, flat_lit_glb, read_glb, srgb_to_linear

    v, f = geo.extrude_many([np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [0.0, 3.0]])], [0.0], [10.0])
    light = (-0.5, 0.35, 1.0)
    data = flat_lit_glb(v, f, (150, 158, 172), light, ambient=0.4, diffuse=0.5, opacity=1.0)
    assert len(data) % 4 == 0
    gltf, binary = read_glb(data)
    assert gltf["extensionsUsed"] == ["KHR_materials_unlit"] and gltf["materials"][0]["alphaMode"] == "OPAQUE"
    assert gltf["buffers"][0]["byteLength"] <= len(binary)
    mesh = trimesh.load(io.BytesIO(data), file_type="glb", force="mesh", process=False)
    np.testing.assert_allclose(mesh.vertices, np.asarray(v, np.float32)[np.asarray(f).reshape(-1)], atol=1e-6)
    # shade by hand: a roof (normal +z) and the four walls of the box
    l = np.asarray(light) / np.linalg.norm(light)
    want = {(0, 0, 1): 0.4 + 0.5 * l[2], (-1, 0, 0): 0.4 + 0.5 * max(-l[0], 0), (1, 0, 0): 0.4 + 0.5 * max(l[0], 0),
            (0, 1, 0): 0.4 + 0.5 * max(l[1], 0), (0, -1, 0): 0.4 + 0.5 * max(-l[1], 0), (0, 0, -1): 0.4}
    shade = face_shade(v, f, light, 0.4, 0.5)
    tri = np.asarray(v)[np.asarray(f)]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n = np.round(n / np.linalg.norm(n, axis=1, keepdims=True)).astype(int)
    for k in range(len(f)):
        assert shade[k] == pytest.approx(want[tuple(n[k])]), tuple(n[k])
    acc = gltf["accessors"][gltf["meshes"][0]["primitives"][0]["attributes"]["COLOR_0"]]
    view = gltf["bufferViews"][acc["bufferView"]]
    assert acc["componentType"] == 5121 and acc["normalized"] and acc["type"] == "VEC4"
    col = np.frombuffer(binary, np.uint8, view["byteLength"], view["byteOffset"]).reshape(-1, 4)[:, :3].reshape(-1, 3, 3)
    assert np.all(col == col[:, :1])  # flat: one colour per face
    expect = np.round(255 * np.clip(srgb_to_linear((150, 158, 172)) * shade[:, None], 0, 1))
    np.testing.assert_array_equal(col[:, 0], expect)
    # translucent: alpha-blended; bad faces refused
    gltf, _ = read_glb(flat_lit_glb(v, f, (0, 114, 178), light, opacity=0.25))
    assert gltf["materials"][0]["alphaMode"] == "BLEND"
    assert gltf["materials"][0]["pbrMetallicRoughness"]["baseColorFactor"][3] == 0.25
    with pytest.raises(ValueError):
        flat_lit_glb(v, np.array([[0, 1, len(v)]]), (1, 2, 3), light)
