"""Write a day of delivery plans across the bundled city as JSON lines for `sutm batch`.

    python scripts/make_day.py N OUT.jsonl [--seed S] [--date 2026-12-15]

Each plan flies the street grid of scenarios/city.yaml (streets on x, y ∈ {−180, −120, …, 180} m):
from a random intersection along one street, turning once onto the crossing street to a random
other intersection, at 30–50 m altitude and 4–8 m/s, starting at a random time between 08:00 and
20:00 UTC. Positions in the city's local frame (x east, y north, z up) [m]. Deterministic for a seed.
Use it with: sutm batch OUT.jsonl --base scenarios/city.yaml --out runs/day
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
from pathlib import Path

import numpy as np

STREETS = np.arange(-180.0, 180.1, 60.0)


def day_plans(n: int, seed: int = 0, date: str = "2026-12-15") -> list[dict]:
    rng = np.random.default_rng(seed)
    day0 = dt.datetime.fromisoformat(date).replace(tzinfo=dt.timezone.utc)
    plans = []
    for k in range(n):
        while True:
            xs, ys, xg, yg = rng.choice(STREETS, 4)
            if (xs, ys) != (xg, yg):
                break
        route = [[float(xs), float(ys)]]
        corner = [float(xg), float(ys)] if rng.random() < 0.5 else [float(xs), float(yg)]
        if corner != route[0] and corner != [float(xg), float(yg)]:
            route.append(corner)
        route.append([float(xg), float(yg)])
        start = day0 + dt.timedelta(seconds=float(rng.uniform(8 * 3600, 20 * 3600)))
        plans.append({"id": f"d{k:05d}", "waypoints": route, "speed": round(float(rng.uniform(4.0, 8.0)), 2),
                      "altitude": round(float(rng.uniform(30.0, 50.0)), 1),
                      "start_time": start.strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"})
    return plans


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("n", type=int)
    ap.add_argument("out", type=Path)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--date", default="2026-12-15")
    a = ap.parse_args()
    a.out.write_text("".join(json.dumps(p) + "\n" for p in day_plans(a.n, a.seed, a.date)))
    print(f"wrote {a.n} plans to {a.out}")


if __name__ == "__main__":
    main()
