"""Dryden gust shaping filters and the MIL-F-8785C low-altitude turbulence parameters.

Convention (documented in the README): every filter is driven by unit-intensity white noise
n(t), E[n(t) n(t+tau)] = delta(tau), and its output gust has RMS exactly sigma. The paper's
realizations (A9, B54) carry an extra 1/sqrt(pi) and so give a variance of sigma^2/pi; here the
output gains drop that factor:

* first order (paper A6-A11, B46):  d(eta)/dt = -a eta + n,  w = sigma sqrt(2 a) eta,  a = V/L
* second order (B47/B48): H(s) = sigma sqrt(L/V) (1 + sqrt(3) (L/V) s) / (1 + (L/V) s)^2, realized as
  d(eta1)/dt = -2 a eta1 - a^2 eta2 + n,  d(eta2)/dt = eta1,  w = sigma (sqrt(3 a) eta1 + a^1.5 eta2).

Stationary variances (unit noise): eta ~ 1/(2a) for the first order -> w variance sigma^2; for the
second order Lyapunov gives var(w) = sigma^2 as well (tests check both).

Airspeed guard: the filter pole a = V/L vanishes as V -> 0 (hover), the state then random-walks
and the gain sqrt(2a) -> 0 is not differentiable. Models use the smooth floored airspeed
V_eff = sqrt(V^2 + V_floor^2) (V_floor from the scenario, default 1 m/s), which is C-infinity,
equals V to within V_floor^2/(2V) at cruise and keeps a >= V_floor / L.
"""

from __future__ import annotations

import math

import numpy as np

FT = 0.3048  # metres per foot
KNOT = 0.514444  # metres per second per knot


def first_order_stationary_variance(sigma: float, length: float, airspeed: float) -> float:
    """Variance of the first-order channel's output from its Lyapunov equation [m^2/s^2]."""
    a = airspeed / length
    var_eta = 1.0 / (2.0 * a)
    c = sigma * math.sqrt(2.0 * a)
    return c * c * var_eta


def second_order_matrices(sigma: float, length: float, airspeed: float):
    """(A, B, C) of the second-order channel for a given airspeed [m/s]."""
    a = airspeed / length
    A = np.array([[-2.0 * a, -a * a], [1.0, 0.0]])
    B = np.array([[1.0], [0.0]])
    C = np.array([[sigma * math.sqrt(3.0 * a), sigma * a**1.5]])
    return A, B, C


def mil_f_8785c_low_altitude(altitude_m: float, w20_mps: float) -> dict:
    """MIL-F-8785C low-altitude Dryden parameters, converted to SI.

    altitude_m: height above ground [m], valid 10 ft .. 1000 ft (3.048 m .. 304.8 m); w20_mps: mean
    wind speed at 20 ft [m/s]. The specification's formulas are in feet (and knots for W20 levels);
    this converts to feet, evaluates, and converts back:
        L_w = h,  L_u = L_v = h / (0.177 + 0.000823 h)^1.2            [ft]
        sigma_w = 0.1 W20,  sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4
    Returns sigma_u/v/w [m/s] and L_u/v/w [m] (u longitudinal, v lateral, w vertical).
    """
    h_ft = altitude_m / FT
    if not (10.0 <= h_ft <= 1000.0):
        raise ValueError(
            f"MIL-F-8785C low-altitude model needs 10 ft <= h <= 1000 ft (3.05 m .. 304.8 m), got {altitude_m} m"
        )
    k = 0.177 + 0.000823 * h_ft
    L_u_ft = h_ft / k**1.2
    sigma_w = 0.1 * w20_mps  # the ratio is unit-free: sigma_w / W20 = 0.1
    sigma_u = sigma_w / k**0.4
    return {
        "sigma_u": sigma_u,
        "sigma_v": sigma_u,
        "sigma_w": sigma_w,
        "L_u": L_u_ft * FT,
        "L_v": L_u_ft * FT,
        "L_w": h_ft * FT,
    }
