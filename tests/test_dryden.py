"""Dryden gust filters: RMS = sigma convention, airspeed floor, MIL-F-8785C formulas."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from sutm.stages.models import FIXED_WING_MODEL, QUADROTOR_MODEL
from sutm.stages.models.dryden import (FT, first_order_stationary_variance, mil_f_8785c_low_altitude,
                                       second_order_matrices)
from tests.test_models import fw_params, quad_params


def stationary_gust_variance_from_model(model, p, x, ref, eta_idx, gust_row):
    """Lyapunov-stationary variance of the gust the model actually computes (w = C eta)."""
    A, B = model.jacobians(x, ref, p)
    Ag, Bg = A[np.ix_(eta_idx, eta_idx)], B[eta_idx]
    Pg = scipy.linalg.solve_continuous_lyapunov(Ag, -Bg @ Bg.T)
    return gust_row @ Pg @ gust_row


@pytest.mark.parametrize("V", [0.5, 5.0, 30.0])
def test_first_order_channel_variance_is_sigma_squared(V):
    assert first_order_stationary_variance(1.7, 120.0, V) == pytest.approx(1.7**2, rel=1e-14)


@pytest.mark.parametrize("V", [3.0, 18.0, 40.0])
def test_second_order_channel_variance_is_sigma_squared(V):
    A, B, C = second_order_matrices(1.3, 60.0, V)
    P = scipy.linalg.solve_continuous_lyapunov(A, -B @ B.T)
    assert (C @ P @ C.T).item() == pytest.approx(1.3**2, rel=1e-12)


def test_quadrotor_model_gust_variance_is_sigma_squared():
    """Through the model's own Jacobian: eta block Lyapunov, then w_i = C_i eta_i."""
    p = quad_params(mean_wind=(0, 0, 0))
    x = np.zeros(9)
    x[3:6] = [4.0, 3.0, 0.0]  # |V| = 5 m/s
    sigma = p[10:13]
    for axis in range(3):
        vt = np.sqrt(25.0 + 1.0)  # smooth airspeed floor of 1 m/s
        c = sigma[axis] * np.sqrt(2 * vt / p[13 + axis])
        row = np.zeros(3)
        row[axis] = c
        var = stationary_gust_variance_from_model(QUADROTOR_MODEL, p, x, np.zeros(9), [6, 7, 8], row)
        assert var == pytest.approx(sigma[axis] ** 2, rel=1e-12)


def test_fixed_wing_model_gust_variance_is_sigma_squared():
    """The fixed-wing's gust derivative row d(V')/d(eta) at gamma = psi = mu = 0 is -C A (the u
    channel); use the model's filters and the documented output gains."""
    p = fw_params(mean_wind=(0, 0, 0))
    V = 18.0
    vt = np.hypot(V, 1.0)
    sig_u, sig_v, sig_w = p[14:17]
    L_u, L_v, L_w = p[17:20]
    x = np.zeros(14)
    x[3], x[7] = V, V
    A, B = FIXED_WING_MODEL.jacobians(x, np.zeros(9), p)
    for idx, sig, L, gains in (([9], sig_u, L_u, [sig_u * np.sqrt(2 * vt / L_u)]),
                               ([10, 11], sig_v, L_v, [sig_v * np.sqrt(3 * vt / L_v), sig_v * (vt / L_v) ** 1.5]),
                               ([12, 13], sig_w, L_w, [sig_w * np.sqrt(3 * vt / L_w), sig_w * (vt / L_w) ** 1.5])):
        Ag, Bg = A[np.ix_(idx, idx)], B[idx]
        Pg = scipy.linalg.solve_continuous_lyapunov(Ag, -Bg @ Bg.T)
        c = np.array(gains)
        assert c @ Pg @ c == pytest.approx(sig**2, rel=1e-12)
    # and the model really uses these gains: dx/dt at gamma=psi=0 carries w_u along +x
    x2 = x.copy()
    x2[9] = 0.37
    xdot = FIXED_WING_MODEL.f(x2, np.zeros(9), np.zeros(3), p)
    assert xdot[0] - V == pytest.approx(sig_u * np.sqrt(2 * vt / L_u) * 0.37, rel=1e-12)


def test_long_simulation_of_first_order_channel_has_rms_sigma():
    """Exact discretization of the OU process over 2e5 correlation times; variance within 4 SE."""
    rng = np.random.default_rng(3)
    sigma, L, V = 1.5, 100.0, 5.0
    a = V / L
    dt = 1.0
    n = 400_000
    phi = np.exp(-a * dt)
    q = (1 - phi**2) / (2 * a)
    eta = np.empty(n)
    eta[0] = rng.normal(0, np.sqrt(1 / (2 * a)))
    xi = rng.normal(0, np.sqrt(q), n)
    for k in range(1, n):
        eta[k] = phi * eta[k - 1] + xi[k]
    w = sigma * np.sqrt(2 * a) * eta
    var = w.var()
    # effective sample size of an AR(1) series: n (1 - phi^2)/(1 + phi^2) for the variance estimate
    n_eff = n * (1 - phi**2) / (1 + phi**2)
    se = sigma**2 * np.sqrt(2 / n_eff)
    assert abs(var - sigma**2) < 4 * se


def test_airspeed_floor_keeps_the_filter_stable_at_hover():
    p = quad_params(mean_wind=(0, 0, 0))
    A, _ = QUADROTOR_MODEL.jacobians(np.zeros(9), np.zeros(9), p)
    eta_poles = np.diag(A)[6:9]
    assert np.all(eta_poles < 0)
    assert np.allclose(eta_poles, -1.0 / p[13:16])  # V_eff = floor = 1 m/s


def test_mil_f_8785c_against_hand_computed_values():
    # h = 50 m = 164.042 ft; 0.177 + 0.000823 h = 0.31200657; W20 = 15 kt = 7.71666 m/s
    h_ft = 50.0 / FT
    k = 0.177 + 0.000823 * h_ft
    assert k == pytest.approx(0.3120066, rel=1e-6)
    d = mil_f_8785c_low_altitude(50.0, 15 * 0.514444)
    # by hand: ln k = -1.164731, k^1.2 = exp(-1.397677) = 0.247170, L_u = 164.042 / 0.247170 = 663.68 ft = 202.29 m
    assert d["L_u"] == pytest.approx(202.29, rel=1e-4)
    assert d["L_v"] == d["L_u"]
    assert d["L_w"] == pytest.approx(50.0, rel=1e-12)
    # sigma_w = 0.1 * 7.71666 = 0.771666 m/s; k^0.4 = exp(-0.465892) = 0.627575, sigma_u = 1.22960 m/s
    assert d["sigma_w"] == pytest.approx(0.771666, rel=1e-5)
    assert d["sigma_u"] == pytest.approx(1.22960, rel=1e-4)
    # 1000 ft: 0.177 + 0.823 = 1.0 -> L_u = L_w = 1000 ft, sigma_u = sigma_w
    d = mil_f_8785c_low_altitude(1000 * FT, 10.0)
    assert d["L_u"] == pytest.approx(1000 * FT, rel=1e-12)
    assert d["sigma_u"] == pytest.approx(d["sigma_w"], rel=1e-12)


def test_mil_f_8785c_rejects_altitudes_outside_the_low_altitude_band():
    with pytest.raises(ValueError):
        mil_f_8785c_low_altitude(1.0, 5.0)
    with pytest.raises(ValueError):
        mil_f_8785c_low_altitude(400.0, 5.0)
