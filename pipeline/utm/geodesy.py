"""WGS84 geodetic <-> local ENU (x east, y north, z up) about an origin, through PROJ (pyproj).

Exact (no flat-earth approximation): PROJ's `cart` (geodetic -> ECEF on the WGS84 ellipsoid)
followed by `topocentric` (ECEF -> ENU at the origin). Angles in degrees, lengths in metres,
heights above the WGS84 ellipsoid. Vectorized over any array shape.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from pyproj import Transformer


@lru_cache(maxsize=64)
def _transformer(lat0: float, lon0: float, h0: float) -> Transformer:
    pipeline = ("+proj=pipeline +step +proj=cart +ellps=WGS84 "
                f"+step +proj=topocentric +ellps=WGS84 +lat_0={lat0!r} +lon_0={lon0!r} +h_0={h0!r}")
    return Transformer.from_pipeline(pipeline)


@dataclass(frozen=True)
class LocalFrame:
    """ENU frame at the WGS84 point (lat, lon [deg], alt [m above the ellipsoid])."""

    lat: float
    lon: float
    alt: float

    def to_enu(self, lat, lon, alt=None) -> np.ndarray:
        """(..., 3) ENU [m] of geodetic points; alt defaults to the origin's altitude."""
        lat = np.asarray(lat, dtype=float)
        lon = np.asarray(lon, dtype=float)
        alt = np.full(np.broadcast(lat, lon).shape, self.alt) if alt is None else np.asarray(alt, float)
        lat, lon, alt = np.broadcast_arrays(lat, lon, alt)
        tr = _transformer(float(self.lat), float(self.lon), float(self.alt))
        x, y, z = tr.transform(lon.ravel(), lat.ravel(), alt.ravel())
        return np.stack([np.asarray(x), np.asarray(y), np.asarray(z)], axis=-1).reshape(lat.shape + (3,))

    def to_geodetic(self, enu) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(lat, lon, alt) of ENU points (..., 3) [deg, deg, m above the ellipsoid]."""
        enu = np.asarray(enu, dtype=float)
        tr = _transformer(float(self.lat), float(self.lon), float(self.alt))
        flat = enu.reshape(-1, 3)
        lon, lat, alt = tr.transform(flat[:, 0], flat[:, 1], flat[:, 2], direction="INVERSE")
        shape = enu.shape[:-1]
        return (np.asarray(lat).reshape(shape), np.asarray(lon).reshape(shape), np.asarray(alt).reshape(shape))
