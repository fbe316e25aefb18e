"""The obstacle protocol and the one packing (issue 11 item 3), checked against direct computations."""

import numpy as np
import pytest

from sutm.stages.geometry import (
    OBSTACLE_TYPES,
    Obstacle,
    ObstacleSet,
    Prism,
    convexity_problem,
    offset_polygon,
    pack_halfspaces,
)
from sutm.stages.mc import _obstacle_arrays
from sutm.stages.planner import ObstacleField, buffered_polygon
from sutm.stages.scan import pack_obstacles

PRISMS = (
    Prism.box("box", (0.0, 0.0), (4.0, 6.0), 0.0, 10.0),
    Prism.box("rot", (30.0, -2.0), (8.0, 3.0), 2.0, 7.0, yaw=0.7),
    Prism.polygon("penta", [[0, 20], [10, 20], [12, 25], [5, 29], [-1, 24]], 0.0, 20.0),
    Prism.polygon("tri", [[50, 0], [56, 1], [52, 5]], 1.0, 4.0),
)
OBS = ObstacleSet(prisms=PRISMS)


def test_every_registered_type_implements_the_protocol():
    assert Prism in OBSTACLE_TYPES
    for p in PRISMS:
        assert isinstance(p, Obstacle)
        assert p.kind == ("box" if p.is_box else "polygon")


@pytest.mark.parametrize("p", PRISMS, ids=lambda p: p.name)
def test_contains_bounding_sphere_and_growth(p):
    rng = np.random.default_rng(0)
    c, r = p.bounding_sphere()
    pts = c + rng.uniform(-1.5 * r, 1.5 * r, (4000, 3))
    inside = p.contains(pts)
    assert inside.any() and not inside.all()
    assert np.all(np.linalg.norm(pts[inside] - c, axis=1) <= r * (1 + 1e-12))  # the sphere contains the solid
    A, b = p.halfspaces()
    np.testing.assert_allclose(np.linalg.norm(A, axis=1), 1.0, rtol=1e-14)
    for d in (1.5, -0.3 * p.chebyshev_radius()):
        g = p.grown(d)
        # growth is A z <= b + d: membership agrees for every point not within 1e-6 m of a face
        far = np.abs(np.max(pts @ A.T - b, axis=1) - d) > 1e-6
        np.testing.assert_array_equal(g.contains(pts)[far], np.all(pts @ A.T <= b + d, axis=1)[far])


@pytest.mark.parametrize("p", PRISMS, ids=lambda p: p.name)
def test_footprint_at_altitude_with_buffer(p):
    assert p.footprint_at(p.z_max + 2.0, buffer=1.0) is None
    assert p.footprint_at(p.z_max + 0.5, buffer=1.0) is not None
    fp = p.footprint_at(0.5 * (p.z_min + p.z_max), buffer=2.0)
    np.testing.assert_allclose(fp, offset_polygon(p.footprint, 2.0))
    np.testing.assert_allclose(fp, buffered_polygon(p.footprint, 2.0), atol=1e-12)
    A, b = p.halfspaces()
    K = len(p.footprint)
    # every vertex of the buffered footprint lies on two edges moved out by exactly 2 m
    dist = fp @ A[:K, :2].T - b[:K]
    np.testing.assert_allclose(np.sort(dist, axis=1)[:, -2:], 2.0, atol=1e-9)


def test_one_packing_shared_by_scan_mc_and_planner():
    hs = pack_halfspaces(OBS)
    pk = pack_obstacles(OBS)
    np.testing.assert_array_equal(pk.A, hs.A)
    np.testing.assert_array_equal(pk.foff, hs.offsets)
    np.testing.assert_array_equal(pk.ref, hs.center)
    for i, p in enumerate(PRISMS):
        A, b = p.halfspaces()
        np.testing.assert_array_equal(hs.A[hs.offsets[i]:hs.offsets[i + 1]], A)
        np.testing.assert_allclose(pk.b[pk.foff[i]:pk.foff[i + 1]], b - A @ hs.center[i], rtol=1e-15, atol=1e-12)
    pos = np.random.default_rng(1).uniform(-10, 60, (120, 3))
    face_A, face_b, off, lb, _ = _obstacle_arrays(OBS, pos)
    np.testing.assert_array_equal(face_A, hs.A)
    np.testing.assert_array_equal(face_b, hs.b)
    np.testing.assert_array_equal(off, hs.offsets)
    np.testing.assert_array_equal(hs.contains(pos), np.stack([p.contains(pos) for p in PRISMS], axis=1))
    field = ObstacleField(PRISMS)
    for i, p in enumerate(PRISMS):
        K = len(p.footprint)
        rows = hs.A[hs.offsets[i]:hs.offsets[i] + K]
        e = field.edge_start
        np.testing.assert_array_equal(field.normals[e[i]:e[i + 1]], rows[:, :2])
        np.testing.assert_array_equal(field.base_offsets[e[i]:e[i + 1]], hs.b[hs.offsets[i]:hs.offsets[i] + K])


def test_one_convexity_validator_names_the_crossing_edges():
    bowtie = np.array([[0, 0], [2, 2], [2, 0], [0, 2]], float)
    assert convexity_problem(bowtie).startswith("is self-intersecting (edges")
    with pytest.raises(ValueError, match="self-intersecting"):
        ObstacleField([bowtie])
    with pytest.raises(ValueError, match="self-intersecting"):
        Prism.polygon("x", bowtie, 0, 1)
    assert convexity_problem(np.array([[0, 0], [1, 0], [2, 0]], float)) == "has zero area"
    assert convexity_problem(np.array([[0, 0], [1, 0], [1, 1], [0.5, 0.2], [0, 1]], float)).startswith("is not strictly")
