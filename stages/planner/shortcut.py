"""Optional post-processing: greedy shortcutting of a planner path (not used by the core)."""

from __future__ import annotations

import numpy as np

from .geometry2d import ObstacleField


def shortcut_path(path, checker) -> np.ndarray:
    """Greedy shortcut: from each kept vertex jump to the farthest later vertex it sees.

    checker: an `ObstacleField` (its conservative `segments_collide` is used), anything with a
    `.field` ObstacleField (e.g. `InformedRRTStar`), or a callable (P (M,2), Q (M,2)) -> (M,) bool
    "collides". The result is never longer than the input and keeps its end points.
    """
    p = np.asarray(path, dtype=float)
    if len(p) <= 2:
        return p.copy()
    if isinstance(checker, ObstacleField):
        collide = checker.segments_collide
    elif isinstance(getattr(checker, "field", None), ObstacleField):
        collide = checker.field.segments_collide
    else:
        collide = checker
    out = [0]
    i = 0
    last = len(p) - 1
    while i < last:
        js = np.arange(last, i, -1)
        blocked = np.asarray(collide(np.repeat(p[i][None], len(js), axis=0), p[js]), dtype=bool)
        free = js[~blocked]
        # the original edge i -> i+1 is assumed valid; fall back to it
        j = int(free[0]) if len(free) else i + 1
        out.append(j)
        i = j
    return p[out]
