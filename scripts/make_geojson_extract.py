"""Write scenarios/data/downtown.geojson: a small, realistic OSM-style building extract in lon/lat.

Deterministic (no download): a 4 x 4 grid of 60 m city blocks split by 20 m streets around the
origin of scenarios/geodetic_city.yaml, 2-3 buildings per block with the OSM tagging mix one
meets in practice (`height` as a number or "24 m", `building:levels`, no height at all, a raised
part with `min_height`), including an L-shaped footprint, a MultiPolygon building and one with
a courtyard (a hole). Usage: python scripts/make_geojson_extract.py [OUT]
"""

import json
import sys
from pathlib import Path

import numpy as np

from sutm.pipeline.utm.geodesy import LocalFrame

ORIGIN = LocalFrame(lat=47.6097, lon=-122.3331, alt=-4.0)  # Seattle downtown; WGS84 ellipsoidal height
OUT = Path(__file__).resolve().parents[1] / "scenarios" / "data" / "downtown.geojson"


def ring(xy):
    xy = np.asarray(xy, float)
    lat, lon, _ = ORIGIN.to_geodetic(np.column_stack([xy, np.zeros(len(xy))]))
    pts = [[round(float(a), 8), round(float(b), 8)] for a, b in zip(lon, lat)]
    return pts + [pts[0]]


def rect(x0, y0, w, h):
    return [(x0, y0), (x0 + w, y0), (x0 + w, y0 + h), (x0, y0 + h)]


def main(out: Path) -> None:
    rng = np.random.default_rng(16)
    feats = []

    def add(coords, props, kind="Polygon"):
        feats.append({"type": "Feature", "properties": {"building": "yes", **props},
                      "geometry": {"type": kind, "coordinates": coords}})

    block, street = 60.0, 20.0
    for bi in range(4):
        for bj in range(4):
            x0 = -160.0 + bi * (block + street)
            y0 = -160.0 + bj * (block + street)
            if (bi, bj) == (1, 1):   # L-shaped tower
                add([ring([(x0, y0), (x0 + 55, y0), (x0 + 55, y0 + 20), (x0 + 20, y0 + 20),
                           (x0 + 20, y0 + 55), (x0, y0 + 55)])], {"height": 48.0, "name": "L tower"})
                continue
            if (bi, bj) == (2, 2):   # one building in two parts (MultiPolygon)
                add([[ring(rect(x0 + 2, y0 + 2, 25, 56))], [ring(rect(x0 + 33, y0 + 2, 25, 56))]],
                    {"height": "36 m", "name": "twin halls"}, "MultiPolygon")
                continue
            if (bi, bj) == (0, 3):   # courtyard block (a hole)
                add([ring(rect(x0, y0, 58, 58)), ring(rect(x0 + 15, y0 + 15, 28, 28))[::-1]],
                    {"building:levels": 6})
                continue
            if (bi, bj) == (3, 0):   # raised part over a plaza
                add([ring(rect(x0 + 5, y0 + 5, 50, 50))], {"height": 40.0, "min_height": 12.0})
                continue
            split = rng.uniform(0.35, 0.65) * block
            for k, (sx, w) in enumerate([(0.0, split - 3.0), (split + 3.0, block - split - 3.0)]):
                h = float(np.round(rng.uniform(12, 60), 1))
                tag = [{"height": h}, {"building:levels": int(h // 3)}, {}, {"height": f"{h:g}"}][(bi + bj + k) % 4]
                add([ring(rect(x0 + sx, y0 + 2, w, block - 4))], tag)
    doc = {"type": "FeatureCollection",
           "name": "sutm synthetic downtown extract (scripts/make_geojson_extract.py)",
           "features": feats}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {out}: {len(feats)} buildings")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else OUT)
