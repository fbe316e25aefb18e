"""2D path planning core (paper sec. 3.3): informed RRT* with buffered convex obstacles.

Public API:
    plan(...) -> PlanResult                  one-shot informed RRT*
    InformedRRTStar                          stateful planner for Algorithm 3 (run / set_buffers /
                                             regrow / best_path / tree_edges)
    visibility_graph_shortest_path(...)      exact 2D optimum (reference)
    ObstacleField, buffered_polygon          the validity checker (buffered convex polygons)
    sample_informed(...)                     the planner's informed (ellipse) sampler
    shortcut_path(path, checker)             optional greedy shortcutting (not used by the core)
    warmup()                                 load/compile every numba kernel once
"""

from .geometry2d import ObstacleField, buffered_polygon, polygon_halfspaces
from .rrtstar import (
    CleanupReport,
    InformedRRTStar,
    PathLengthObjective,
    PlanResult,
    RegrowReport,
    RunReport,
    SamplingSpace,
    ellipse_axes,
    plan,
    sample_informed,
)
from .shortcut import shortcut_path
from .visgraph import visibility_graph_shortest_path


def warmup() -> None:
    """Call every numba kernel once on a tiny problem (first calls load the on-disk cache, ~0.5 s)."""
    sq = [[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]
    p = InformedRRTStar((-5.0, 0.0), (5.0, 0.0), ((-10.0, -10.0), (10.0, 10.0)), [sq], 0.5, step=2.0)
    p.run(200)
    p.set_buffers([1.0])
    p.regrow(max_iter=1)
    p.field.segments_collide([[0.0, 5.0]], [[0.0, -5.0]])
    sample_informed((-5.0, 0.0), (5.0, 0.0), 12.0, 4)


__all__ = [
    "CleanupReport", "InformedRRTStar", "ObstacleField", "PathLengthObjective", "PlanResult",
    "RegrowReport", "RunReport", "SamplingSpace", "buffered_polygon", "ellipse_axes", "plan",
    "polygon_halfspaces", "sample_informed", "shortcut_path", "visibility_graph_shortest_path",
    "warmup",
]
