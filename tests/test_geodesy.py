"""WGS84 <-> ENU: round trip and an independent ECEF implementation."""

import numpy as np
import pytest

from sutm.pipeline.utm.geodesy import LocalFrame

A = 6378137.0
F = 1 / 298.257223563
E2 = F * (2 - F)


def ecef(lat, lon, h):
    la, lo = np.radians(lat), np.radians(lon)
    n = A / np.sqrt(1 - E2 * np.sin(la) ** 2)
    return np.stack([(n + h) * np.cos(la) * np.cos(lo), (n + h) * np.cos(la) * np.sin(lo),
                     (n * (1 - E2) + h) * np.sin(la)], axis=-1)


def enu_reference(lat0, lon0, h0, lat, lon, h):
    """Textbook ECEF difference rotated into east/north/up at the origin."""
    d = ecef(lat, lon, h) - ecef(lat0, lon0, h0)
    la, lo = np.radians(lat0), np.radians(lon0)
    R = np.array([[-np.sin(lo), np.cos(lo), 0.0],
                  [-np.sin(la) * np.cos(lo), -np.sin(la) * np.sin(lo), np.cos(la)],
                  [np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)]])
    return d @ R.T


@pytest.mark.parametrize("origin", [(47.6, -122.33, 10.0), (-33.9, 151.2, 40.0), (0.0, 0.0, 0.0),
                                    (69.6, 18.9, -20.0), (35.0, 179.99, 100.0)])
def test_round_trip_within_1cm_over_20km(origin):
    f = LocalFrame(*origin)
    rng = np.random.default_rng(1)
    p = np.column_stack([rng.uniform(-20e3, 20e3, 2000), rng.uniform(-20e3, 20e3, 2000),
                         rng.uniform(-100, 3000, 2000)])
    lat, lon, alt = f.to_geodetic(p)
    assert np.abs(f.to_enu(lat, lon, alt) - p).max() < 0.01
    # and against the independent textbook conversion
    ref = enu_reference(*origin, lat, lon, alt)
    assert np.abs(ref - p).max() < 0.01


def test_axes_east_north_up():
    f = LocalFrame(45.0, 7.0, 200.0)
    e = f.to_enu(45.0, 7.001, 200.0)
    n = f.to_enu(45.001, 7.0, 200.0)
    u = f.to_enu(45.0, 7.0, 300.0)
    assert e[0] > 70 and abs(e[1]) < 0.01           # 0.001 deg lon ~ 78.8 m east at 45 deg
    assert n[1] > 110 and abs(n[0]) < 1e-6          # 0.001 deg lat ~ 111.1 m north
    np.testing.assert_allclose(u, [0, 0, 100.0], atol=1e-6)
    assert f.to_enu(np.zeros((4, 5)) + 45.0, np.zeros((4, 5)) + 7.0).shape == (4, 5, 3)
