"""vehicle.radius: the airframe's size. Every obstacle is grown by it and the ground is at
z = radius, so the tube, the Monte Carlo and the planner keep the whole airframe clear, not just
its position reference. Checked against Prism.grown, a brute-force Minkowski test, and runs that
a point vehicle passes and a sized one must not."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from sutm.pipeline.run import RunOptions, prepare, run
from sutm.pipeline.scenario import ScenarioError, load_scenario
from sutm.pipeline.scenario.build import ground_level, obstacle_set
from sutm.stages.geometry import offset_polygon, offset_polygons

CASE = {
    "name": "sized",
    "vehicle": {"type": "quadrotor", "mass": 1.5, "air_density": 1.225, "reference_area": 0.1,
                "drag_coefficient": 1.0, "gains": {"k_q": 1.0, "k_a": 1.0, "lambda_q": 1.0}},
    "wind": {"mean": [0.0, 0.0, 0.0], "gusts": {"sigma": [0.02, 0.02, 0.02], "length": [50.0, 50.0, 50.0]}},
    "initial": {"std": {"x": 0.01, "y": 0.01, "z": 0.01}},
    # a straight level flight along y = 0 at 10 m; a box whose near face is 0.45 m from the path
    "plan": {"altitude": 10.0, "waypoints": [[-60.0, 0.0], [60.0, 0.0]], "speed": 5.0, "blend_time": 3.0},
    "obstacles": [{"name": "wall", "box": {"center": [0.0, 5.45], "size": [10.0, 10.0]}, "base": 0.0, "top": 30.0},
                  {"name": "kiosk", "polygon": [[20.0, -0.75], [26.0, -0.75], [23.0, -6.0]], "base": 0.0, "top": 14.0}],
    "beta": 0.999,
    "monte_carlo": {"runs": 0, "keep_samples": 0},
    "planner": {"enabled": False},
    "seed": 0,
}


def _write(tmp_path: Path, data: dict, name: str = "sized") -> Path:
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump(data, sort_keys=False))
    return p


def _with(radius=None, **changes) -> dict:
    d = yaml.safe_load(yaml.safe_dump(CASE))
    if radius is not None:
        d["vehicle"]["radius"] = radius
    for k, v in changes.items():
        d[k] = v
    return d


def test_offset_polygons_is_offset_polygon_in_bulk():
    rng = np.random.default_rng(1)
    for K in (3, 4, 7):
        ang = np.sort(rng.uniform(0, 2 * np.pi, (40, K)), axis=1)
        r = rng.uniform(1.0, 30.0, (40, 1))
        V = np.stack([r * np.cos(ang), r * np.sin(ang)], 2) + rng.uniform(-500, 500, (40, 1, 2))
        W = offset_polygons(V, 0.8)
        for g in range(40):
            assert np.allclose(W[g], offset_polygon(V[g], 0.8), rtol=0, atol=1e-9)
    with pytest.raises(ValueError):
        offset_polygons(V, -0.1)


def test_obstacles_are_grown_by_the_vehicle_radius(tmp_path):
    """Each prism is Prism.grown(radius) of the point vehicle's, and holds every point within the
    radius of the building (a brute-force Minkowski-sum test on random points near it)."""
    s0, _ = load_scenario(_write(tmp_path, _with()))
    s1, _ = load_scenario(_write(tmp_path, _with(0.5), "r05"))
    assert ground_level(s0) == 0.0 and ground_level(s1) == 0.5
    point, sized = obstacle_set(s0), obstacle_set(s1)
    rng = np.random.default_rng(2)
    for p0, p1 in zip(point.prisms, sized.prisms):
        g = p0.grown(0.5)
        assert p1.is_box == p0.is_box and p1.name == p0.name
        assert np.allclose(p1.footprint, g.footprint, atol=1e-12) and (p1.z_min, p1.z_max) == (g.z_min, g.z_max)
        A, b = p0.halfspaces()
        c, rad = p0.bounding_sphere()
        pts = c + rng.uniform(-1, 1, (6000, 3)) * (rad + 1.0)
        # brute-force distance to the building (its sampled surface overestimates it by < 0.1 m
        # here): every point within 0.5 m of it must be inside the grown prism
        dist = _distance_to_prism(pts, p0)
        near = dist <= 0.5
        assert near.sum() > 100
        assert np.all(p1.contains(pts[near]))
        if p0.is_box:  # and no more than a box's mitred corner (sqrt(3) r; an acute polygon corner reaches farther)
            assert not np.any(p1.contains(pts[dist > 0.5 * np.sqrt(3) + 1e-9]))


def _distance_to_prism(pts, prism):
    """Euclidean distance from points to a convex prism, by dense sampling of its surface (brute force)."""
    fp = prism.footprint
    # sample the closed prism densely: boundary of the footprint x z range, and the caps
    edges = [fp[i] + np.linspace(0, 1, 50)[:, None] * (fp[(i + 1) % len(fp)] - fp[i]) for i in range(len(fp))]
    ring = np.concatenate(edges)
    z = np.linspace(prism.z_min, prism.z_max, 40)
    walls = np.column_stack([np.repeat(ring, len(z), 0), np.tile(z, len(ring))])
    lo, hi = fp.min(0), fp.max(0)
    g = np.stack(np.meshgrid(np.linspace(lo[0], hi[0], 40), np.linspace(lo[1], hi[1], 40)), -1).reshape(-1, 2)
    from sutm.stages.geometry import Prism
    inside2 = Prism.polygon("f", fp, -1.0, 1.0).contains(np.column_stack([g, np.zeros(len(g))]))
    g = g[inside2]
    caps = np.concatenate([np.column_stack([g, np.full(len(g), prism.z_min)]), np.column_stack([g, np.full(len(g), prism.z_max)])])
    surf = np.concatenate([walls, caps])
    d = np.empty(len(pts))
    for a in range(0, len(pts), 2000):
        q = pts[a:a + 2000]
        d[a:a + 2000] = np.sqrt(((q[:, None, :] - surf[None]) ** 2).sum(-1)).min(1)
    d[prism.contains(pts)] = 0.0
    return d


def test_a_point_vehicle_clears_a_wall_a_sized_one_does_not(tmp_path):
    """The same flight 0.45 m beside a wall, in near-calm air: a point vehicle's tube is clear; a
    vehicle of radius 0.5 m would strike it, and the verdict is UNSAFE naming the wall. The
    polygon kiosk 0.75 m off the path is hit at radius 0.8 m as well."""
    runs = {}
    for r in (None, 0.5, 0.8):
        d = _with(r)
        out = tmp_path / f"out_{r}"
        s0, text = load_scenario(_write(tmp_path, d, f"case_{r}"))
        runs[r] = run(prepare(s0, text, "case"), RunOptions(out_dir=out, figures=False, no_mc=True))
    assert runs[None]["scan"]["safe"] and runs[None]["verdict"] == "UNVERIFIED"  # no Monte Carlo: never SAFE
    assert not runs[0.5]["scan"]["safe"] and runs[0.5]["verdict"] == "UNSAFE"
    msg = dict((x["code"], x["message"]) for x in runs[0.5]["verdict_reasons"])["tube_violated"]
    assert "wall" in msg and "kiosk" not in msg
    msg = dict((x["code"], x["message"]) for x in runs[0.8]["verdict_reasons"])["tube_violated"]
    assert "wall" in msg and "kiosk" in msg


def test_the_ground_is_at_the_vehicle_radius(tmp_path):
    """A level flight 0.8 m up: a point vehicle's tube and every Monte Carlo run stay above z = 0;
    with a 1 m radius the airframe is below ground level all along: the tube violates the ground
    and every run counts as a ground contact."""
    out = {}
    for r in (None, 1.0):
        d = _with(r, obstacles=[], monte_carlo={"runs": 64, "keep_samples": 0})
        d["plan"] = dict(d["plan"], altitude=0.8)
        s0, text = load_scenario(_write(tmp_path, d, f"low_{r}"))
        out[r] = run(prepare(s0, text, "low"), RunOptions(out_dir=tmp_path / f"o{r}", figures=False))
    assert out[None]["scan"]["safe"] and "ground" not in out[None]["verification"]["per_obstacle"]
    assert "ground_violation_s" in out[1.0]["scan"] and out[1.0]["verdict"] == "UNSAFE"
    assert out[1.0]["verification"]["per_obstacle"]["ground"]["count"] == 64
    assert out[None]["vehicle_radius_m"] == 0.0 and out[1.0]["vehicle_radius_m"] == 1.0
    # the viewer (MCAP only) says the vehicle has a size and that the buildings are drawn grown
    import viser

    from sutm.viewer.app import ViewerApp
    from sutm.viewer.mcap_reader import load_run

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        for r, said in ((None, False), (1.0, True)):
            app = ViewerApp(server, load_run(Path(out[r]["mcap"])))
            try:
                assert ("vehicle radius 1.00 m" in app._info_markdown()) == said
            finally:
                app.close()
    finally:
        server.stop()


def test_the_radius_is_validated(tmp_path):
    for bad in (-0.1, 1e3, "big"):
        with pytest.raises(ScenarioError, match="vehicle.radius"):
            load_scenario(_write(tmp_path, _with(bad), "bad"))


def test_a_start_within_the_radius_of_a_building_is_rejected(tmp_path):
    """The consistency check 'start inside a building' uses the grown buildings: a start 0.3 m
    from a wall is fine for a point vehicle and inside the wall for a 0.5 m one."""
    plan = dict(CASE["plan"], waypoints=[[0.0, 0.15], [60.0, 0.15]])
    load_scenario(_write(tmp_path, _with(0.0, plan=plan), "ok"))
    with pytest.raises(ScenarioError, match="wall"):
        load_scenario(_write(tmp_path, _with(0.5, plan=plan), "inside"))


def test_intent_margin_follows_a_large_airframe():
    """Operational-intent volumes pad by max(1 m, radius + 0.5 m): the default 1 m assumes a 0.5 m
    half-size; a 2 m airframe gets 2.5 m, and a small one keeps 1 m."""
    from sutm.pipeline.utm.intent import IntentConfig, intent_config_for

    assert intent_config_for(2.0).margin_m == 2.5
    assert intent_config_for(0.0) == IntentConfig() and intent_config_for(0.3).margin_m == 1.0
    assert intent_config_for(2.0).volume_config().margin_m == 2.5
