"""Shared pieces of the scenario schema: size limits, physical ranges and strict field types.

Units are SI (m, s, kg, rad); world frame x, y horizontal, z up. Every number has a physically
generous range so that no accepted value overflows the stages (1e308 is an error, not a run of NaNs).
"""

from __future__ import annotations

import math
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

# --- size limits (hostile or broken files must fail fast with a clear message) -------------------
MAX_FILE_BYTES = 64 * 1024 * 1024  # a 100,000-building city in one-line form is ~11 MB
MAX_DEPTH = 16                     # the schema nests at most 5 levels (obstacles[i].polygon[j][k])
MAX_NODES = 8_000_000              # YAML values after alias expansion (a box building ~ 17-19)
MAX_ALIAS_NODES = 1_000_000        # of those, values reached through aliases (YAML bombs fail fast)
MAX_ITEMS = 250_000                # entries of any one list or mapping (above the schema's caps)
MAX_INT_DIGITS = 400               # longest integer literal decoded (floats overflow at ~309 digits)
MAX_WAYPOINTS = 10_000
MAX_OBSTACLES = 200_000
MAX_POLYGON_VERTICES = 100
# --- physical ranges -----------------------------------------------------------------------------
MAX_COORD = 1e7          # |x|, |y|, |z| of any point [m] (10,000 km)
MAX_TIME = 1e7           # |plan.times| [s]
MAX_DURATION = 7200.0    # flight duration [s]
MAX_SPEED = 300.0        # any leg's ground speed [m/s]
MAX_STEPS = 2e7          # integration steps of the flight (duration / dt)


class Strict(BaseModel):
    """Base of every schema model: unknown fields, coercion, NaN and infinity are errors."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)


def num(ge=None, gt=None, le=None, lt=None):
    """A float field with bounds."""
    return Annotated[float, Field(ge=ge, gt=gt, le=le, lt=lt)]


MAX_VEHICLE_RADIUS = 50.0  # [m]: larger than any small UAS (a 25 m wingspan is 12.5 m)


class VehicleBase(Strict):
    """Fields every vehicle schema has."""

    radius: num(ge=0, le=MAX_VEHICLE_RADIUS) = Field(
        0.0, description="radius of a sphere about the position reference that holds the whole airframe, "
        "propellers and wing tips included [m]. Every obstacle is grown by it (faces pushed out, as the "
        "planner's buffers are) and the ground is at z = radius, so the tube, the Monte Carlo and the "
        "planner keep the airframe, not just its centre, clear. 0: a point vehicle, as in the paper")


Coord = num(ge=-MAX_COORD, le=MAX_COORD)
Length = num(gt=0, le=MAX_COORD)
Vec2 = Annotated[list[Coord], Field(min_length=2, max_length=2)]
Gain = num(gt=0, le=1e3)
Speed = num(gt=0, le=MAX_SPEED)
WindComponent = num(ge=-100.0, le=100.0)
Mass = num(gt=0, le=1e4)
AirDensity = num(gt=0, le=10.0)


def vec3(v, lo: float, hi: float, lo_open: bool, name: str):
    """Accept a scalar (broadcast to 3) or a list of 3 numbers, each in [lo, hi] ((lo, hi] if lo_open)."""
    if isinstance(v, bool) or not isinstance(v, (int, float, list, tuple)):
        raise ValueError(f"expected a number or a list of 3 numbers for {name}")
    if isinstance(v, (int, float)):
        v = [v, v, v]
    if len(v) != 3 or not all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in v):
        raise ValueError(f"expected a number or a list of 3 numbers for {name}")
    try:
        v = [float(a) for a in v]
    except OverflowError:
        raise ValueError(f"expected finite numbers for {name}") from None
    if not all(math.isfinite(a) for a in v):
        raise ValueError(f"expected finite numbers for {name}")
    if lo_open and not all(a > lo for a in v):
        raise ValueError(f"expected every {name} > {lo:g}")
    if not lo_open and not all(a >= lo for a in v):
        raise ValueError(f"expected every {name} >= {lo:g}")
    if not all(a <= hi for a in v):
        raise ValueError(f"expected every {name} <= {hi:g}")
    return v
