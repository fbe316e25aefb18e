"""2D path planning core (paper sec. 3.3): informed RRT* with buffered convex obstacles.

Public API:
    Planner, Termination, SolveReport        the interface Algorithm 3 drives (`interface`)
    make_planner(algorithm, ...)             build "rrt_star" or "visibility_graph" (PLANNER_NAMES)
    plan(...) -> PlanResult                  one-shot informed RRT*
    InformedRRTStar                          stateful sampling planner for Algorithm 3 (solve/run,
                                             set_buffers, repair/regrow, best_path, tree_edges)
    VisibilityGraphPlanner                   exact planner for convex buffered footprints
    visibility_graph_shortest_path(...)      exact 2D optimum (reference)
    ObstacleField, buffered_polygon          the validity checker (buffered convex polygons)
    sample_informed(...)                     the planner's informed (ellipse) sampler
    shortcut_path(path, checker)             optional greedy shortcutting (not used by the core)
    warmup()                                 load/compile every numba kernel once
"""

from .geometry2d import ObstacleField, buffered_polygon, polygon_halfspaces
from .interface import PLANNER_NAMES, Planner, SolveReport, Termination, make_planner, path_length
from .informed import CleanupReport, PlanResult, RegrowReport, RunReport, SamplingSpace, ellipse_axes, sample_informed
from .rrtstar import InformedRRTStar, plan
from .shortcut import shortcut_path
from .visgraph import VisibilityGraphPlanner, visibility_graph_shortest_path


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
    "CleanupReport", "InformedRRTStar", "ObstacleField", "PLANNER_NAMES", "PlanResult", "Planner",
    "SolveReport", "Termination", "VisibilityGraphPlanner", "make_planner", "path_length",
    "RegrowReport", "RunReport", "SamplingSpace", "buffered_polygon", "ellipse_axes", "plan",
    "polygon_halfspaces", "sample_informed", "shortcut_path", "visibility_graph_shortest_path",
    "warmup",
]
