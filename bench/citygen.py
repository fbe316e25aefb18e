"""Grid cities of 60 m blocks with one straight street flight, written as scenario YAML quickly.

Frame: x east, y north, z up [m]; SI units. Block (i, j) is centred at (i * 60, j * 60); streets
run along x = (i + 0.5) * 60 and y = (j + 0.5) * 60, 24 m between faces: every footprint stays
within 18 m of its block centre (boxes up to 36 m, rotated squares of half-diagonal <= 18 m,
convex 5/6/8-gons of circumradius <= 17 m), so every face is >= 12 m from a street centreline.
Heights 18-120 m, base 0.

The declared plan flies one east-west street, y = (ny // 2 - 0.5) * 60, at 40 m altitude and
6 m/s, from the city's west edge street (x = -30 m) for `flight_length` metres (default: across
the city, at most 10 km), into a 4 m/s headwind with MIL-F-8785C turbulence (W20 = 12 m/s). With
`pushed=True` one building, south of the street halfway along the flight, is a 40 x 40.5 m box
reaching to 1.5 m from the street centreline (like b23 of scenarios/city.yaml), so the declared
plan is UNSAFE and must be replanned. The issue's sizes: 40 x 40 (1,600 buildings, 2.4 km),
100 x 100 (10,000, 6 km), 316 x 316 (99,856, 10 km).

`city_arrays` draws the buildings (vectorized, deterministic for a seed); `city_yaml` writes the
whole scenario text (one flow mapping per building, written by hand: yaml.safe_dump of 100,000
buildings takes minutes); `write_city` writes it to a file.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import yaml

PITCH = 60.0          # block spacing [m]
ALTITUDE = 40.0       # flight altitude [m]
SPEED = 6.0           # ground speed [m/s]
MAX_FLIGHT = 10_000.0  # default flight length cap [m]
HEIGHTS = np.array([18.0, 25.0, 45.0, 60.0, 80.0, 120.0])
HEIGHT_P = np.array([0.15, 0.15, 0.2, 0.2, 0.2, 0.1])


def street_y(ny: int) -> float:
    """y of the east-west street the plan flies [m]."""
    return (ny // 2 - 0.5) * PITCH


def city_arrays(nx: int, ny: int, seed: int = 20240601) -> dict[str, np.ndarray]:
    """Per building (index i * ny + j): kind (0 box, 1 rotated square, 2 polygon), centre cx, cy,
    box size sx, sy, yaw, polygon circumradius r, vertex count k, phase ph, top [m, rad]."""
    rng = np.random.default_rng(seed)
    n = nx * ny
    ii, jj = np.divmod(np.arange(n), ny)
    kind = rng.choice(3, size=n, p=[0.6, 0.25, 0.15])
    out = {
        "i": ii, "j": jj, "kind": kind,
        "cx": ii * PITCH, "cy": jj * PITCH,
        "top": rng.choice(HEIGHTS, size=n, p=HEIGHT_P),
        "sx": rng.uniform(24.0, 36.0, n).round(1), "sy": rng.uniform(24.0, 36.0, n).round(1),
        "side": rng.uniform(16.0, 25.0, n).round(1), "yaw": rng.uniform(0.1, 1.4, n).round(3),
        "r": rng.uniform(10.0, 17.0, n), "k": rng.choice(np.array([5, 6, 8]), size=n),
    }
    out["ph"] = rng.uniform(0.0, 1.0, n) * 2.0 * np.pi / out["k"]
    return out


def _f(x: float) -> str:
    """A float as YAML 1.1 reads it back as the same float (always with a '.', never an exponent)."""
    s = f"{x:.3f}".rstrip("0")
    return s + "0" if s.endswith(".") else s


def _buildings_text(b: dict[str, np.ndarray], pushed_index: int | None, sy_street: float) -> list[str]:
    lines = []
    kind, cx, cy, top = b["kind"].tolist(), b["cx"].tolist(), b["cy"].tolist(), b["top"].tolist()
    sx, sy, side, yaw = b["sx"].tolist(), b["sy"].tolist(), b["side"].tolist(), b["yaw"].tolist()
    r, k, ph, ii, jj = b["r"].tolist(), b["k"].tolist(), b["ph"].tolist(), b["i"].tolist(), b["j"].tolist()
    tail = [f", base: 0.0, top: {_f(t)}}}" for t in top]
    for q in range(len(kind)):
        name = f"  - {{name: b{ii[q]:03d}_{jj[q]:03d}, "
        if q == pushed_index:   # reaches to 1.5 m from the street centreline
            c = sy_street - 1.5 - 20.25
            lines.append(f"{name}box: {{center: [{_f(cx[q])}, {_f(c)}], size: [40.0, 40.5]}}{tail[q]}")
        elif kind[q] == 0:
            lines.append(f"{name}box: {{center: [{_f(cx[q])}, {_f(cy[q])}], size: [{_f(sx[q])}, {_f(sy[q])}]}}"
                         f"{tail[q]}")
        elif kind[q] == 1:
            lines.append(f"{name}box: {{center: [{_f(cx[q])}, {_f(cy[q])}], size: [{_f(side[q])}, {_f(side[q])}], "
                         f"yaw: {_f(yaw[q])}}}{tail[q]}")
        else:
            kk = k[q]
            pts = ", ".join(f"[{_f(cx[q] + r[q] * math.cos(ph[q] + 2 * math.pi * m / kk))}, "
                            f"{_f(cy[q] + r[q] * math.sin(ph[q] + 2 * math.pi * m / kk))}]" for m in range(kk))
            lines.append(f"{name}polygon: [{pts}]{tail[q]}")
    return lines


def city_scenario_head(nx: int, ny: int, flight_length: float, runs: int, replan: bool) -> dict:
    """The scenario mapping without its obstacles."""
    y = street_y(ny)
    west = -0.5 * PITCH
    east = west + flight_length
    return {
        "name": f"grid_city_{nx}x{ny}",
        "description": f"{nx * ny} buildings on a {nx} x {ny} grid of 60 m blocks, a straight "
                       f"{flight_length / 1000:.1f} km street flight (generated by bench/citygen.py)",
        "vehicle": {"type": "quadrotor", "mass": 1.5, "air_density": 1.225, "reference_area": 0.1,
                    "drag_coefficient": 1.0, "gains": {"k_q": 1.0, "k_a": 1.0, "lambda_q": 1.0}},
        "wind": {"mean": [-4.0, 0.0, 0.0], "gusts": {"mil_f_8785c": {"altitude": 40.0, "w20": 12.0}}},
        "initial": {"std": {"x": 0.3, "y": 0.3, "z": 0.3}},
        "plan": {"altitude": ALTITUDE, "waypoints": [[west, y], [east, y]], "speed": SPEED, "blend_time": 3.0},
        "beta": 0.999,
        "time": {"dt": 0.01, "lc_dt": 0.1},
        "monte_carlo": {"runs": runs, "keep_samples": 20},
        "planner": {"enabled": replan, "bounds": [[west - 100.0, (nx - 0.5) * PITCH + 100.0],
                                                  [-0.5 * PITCH - 100.0, (ny - 0.5) * PITCH + 100.0]]},
        "seed": 11,
    }


def city_yaml(nx: int, ny: int, flight_length: float | None = None, pushed: bool = True, runs: int = 1000,
              replan: bool = True, seed: int = 20240601) -> str:
    """The whole scenario as YAML text: nx * ny buildings and one straight street flight."""
    if nx < 2 or ny < 2:
        raise ValueError("a grid city needs at least 2 x 2 blocks")
    if flight_length is None:
        flight_length = min(nx * PITCH, MAX_FLIGHT)
    b = city_arrays(nx, ny, seed)
    pushed_index = None
    if pushed:   # south of the street, halfway along the flight
        i_mid = min(int(round((0.5 * flight_length - 0.5 * PITCH) / PITCH)), nx - 1)
        pushed_index = i_mid * ny + (ny // 2 - 1)
    head = yaml.safe_dump(city_scenario_head(nx, ny, flight_length, runs, replan), sort_keys=False, width=10_000)
    body = _buildings_text(b, pushed_index, street_y(ny))
    return f"# generated by bench/citygen.py: x east, y north, z up [m]\n{head}obstacles:\n" + "\n".join(body) + "\n"


def write_city(path: str | Path, nx: int, ny: int, **kw) -> Path:
    """Write `city_yaml(nx, ny, **kw)` to `path`; returns the path."""
    p = Path(path)
    p.write_text(city_yaml(nx, ny, **kw), encoding="utf-8")
    return p
