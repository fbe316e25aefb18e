"""Fixed-wing aircraft of the paper's appendix B: point-mass 3D flight in a moving atmosphere,
inner loops (bank, lift coefficient, thrust lag), outer loops (altitude via gamma_des, lateral
dynamic-extension loop via V_des, psi_des) and 3-channel Dryden gusts.

World frame x, y horizontal, z up (z is the paper's h); SI units, radians. psi is the heading of
the air-relative velocity measured from +x towards +y; gamma > 0 climbs; mu > 0 banks towards
increasing psi. (The paper's appendix mixes an h-down inertial axis into B31-B36 and a mu sign that
would make mu = kappa_mu (psi_des - psi) destabilizing; these equations are re-derived in the z-up
frame from m dv/dt = T + D + L + m g, v = V i_D + w.)

State X (14): x, y, z [m], V [m/s] airspeed, psi [rad], gamma [rad], T [N] thrust, V_des [m/s],
psi_des [rad], eta_u [s^0.5], eta_v1, eta_v2, eta_w1, eta_w2 (second-order channels; the paper's
12 named states with eta_w, eta_v two scalars each). Noise n (3): unit white noise of the u
(longitudinal), v (lateral) and w (vertical) channels (MIL-F-8785C naming; the paper swaps the
v/w labels). Reference (9): r_des, r_des', r_des'' (only x, y of velocity/acceleration, z and z').

Frames: i_D = (cg cp, cg sp, sg) along the air velocity; e_l0 = (-sp, cp, 0); e_n0 = (-sg cp, -sg sp, cg);
the bank rotates them: e_lat = cm e_l0 - sm e_n0, e_nrm = sm e_l0 + cm e_n0 (lift direction).
Gust w_g = w_u i_D + w_v e_lat + w_w e_nrm, and (the paper's assumption |w_dot| >> frame rates)
w_g' = w_u' i_D + w_v' e_lat + w_w' e_nrm.

    [x, y, z]' = V i_D + w_mean + w_g
    V'     = (T - D)/m - g sg - w_g'.i_D
    gamma' = (L cm - m g cg)/(m V) - w_g'.e_n0 / V
    psi'   = L sm/(m V cg) - w_g'.e_l0/(V cg)
    mu = sat(k_mu (psi_des - psi)), a smooth saturation at +-max_bank (`bank_saturation`);  gamma_des = asin((z_des' - k_h (z - z_des)) / V)  (argument clipped to +-0.95)
    C_L = m g cg / q + k_CL (gamma_des - gamma),  q = rho S V^2 / 2,  L = q C_L,  D = q (C_D0 + K C_L^2)
    T' = k_T1 (T_bar + k_T2 (V_des - V) - T),  T_bar = m g sg + q C_D0 + K (m g cg)^2 / q
    e = (x, y) - (x, y)_des, e' = (x', y') - (x', y')_des (ground velocity incl. wind), S = e' + k_eta e
    [V_des', psi_des'] = A^-1 ((x, y)_des'' - k_eta e' - Lambda S),  A = cg [[cpd, -V_des spd], [spd, V_des cpd]]

Anti-windup of that dynamic-extension loop (without it a saturated bank lets psi_des and V_des
integrate without bound: V -> 1,273 m/s after one sharp corner). With a = (x, y)_des'' - k_eta e' -
Lambda S rotated into the psi_des frame (a_along, a_across):

    V_des'   = sat(a_along, a_max) / cg - k_V (dV - sat(dV, b V_ref)),   dV = V_des - V_ref
    psi_des' = sat(a_across, a_max) / (V_des cg) - k_aw (mu_cmd - mu) / kappa_mu

a_max = g tan(mu_max) (the horizontal acceleration of a coordinated turn at the bank limit), sat the
smooth saturation of the bank (identity below half its limit), V_ref = |r_des' - w_mean| the desired
airspeed, b = AIRSPEED_BAND, k_aw = ANTIWINDUP_GAIN and k_V = AIRSPEED_GAIN [1/s] (back-calculation:
psi_des is pulled back by the heading the saturated bank cannot follow, V_des into the band). On
small signals every term is exactly the unlimited loop's.

The Jacobian is analytic: the chain rule is hand-coded alongside f in one function (one source of
truth), each intermediate carrying its gradient with respect to [X, n] (17 columns).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from .base import VehicleModel

MODEL_ID = 1  # the branch of models.model_eval
N_STATE = 14
N_NOISE = 3
STATE_NAMES = ("x", "y", "z", "V", "psi", "gamma", "T", "V_des", "psi_des",
               "eta_u", "eta_v1", "eta_v2", "eta_w1", "eta_w2")
STATE_UNITS = ("m", "m", "m", "m/s", "rad", "rad", "N", "m/s", "rad",
               "s^0.5", "s^0.5", "s^1.5", "s^0.5", "s^1.5")
NOISE_NAMES = ("n_u", "n_v", "n_w")
POSITION = (0, 1, 2)
VELOCITY = None  # ground velocity is not a state; derived from V, psi, gamma and wind
GUSTS = (9, 10, 11, 12, 13)
GAMMA_ARG_LIMIT = 0.95

# parameter vector layout: the scenario's parameters, then quantities derived from them once in
# `pack_params` (gust-filter coefficients, 1/m, the outer loop's limits) so that f, evaluated
# 10^8 times by a Monte Carlo, spends no square root or division on constants
(P_M, P_G, P_RHO, P_S, P_CD0, P_K, P_KMU, P_KCL, P_KT1, P_KT2, P_KH, P_KETA, P_LAM1, P_LAM2,
 P_SU, P_SV, P_SW, P_LU, P_LV, P_LW, P_WMX, P_WMY, P_WMZ, P_VFLOOR, P_MUMAX,
 P_CU, P_CV1, P_CV2, P_CW1, P_CW2, P_ILU, P_ILV, P_ILW, P_IM, P_ALAT, P_ALON, P_KAW, P_KAWV,
 P_VBAND) = range(39)
N_PARAM = 39
DEFAULT_MAX_BANK = math.radians(30.0)  # [rad]
# Anti-windup of the lateral dynamic-extension loop (see `evaluate`): back-calculation gains [1/s] of
# psi_des on the bank saturation's excess and of V_des on the airspeed band's excess, and the band's
# half-width as a fraction of the desired airspeed
ANTIWINDUP_GAIN = 1.0
AIRSPEED_GAIN = 4.0
AIRSPEED_BAND = 0.3

# gradient slots: 0..16 are the inputs (14 states, 3 noises); intermediates follow
(I_X, I_Y, I_Z, I_V, I_PSI, I_GAM, I_T, I_VD, I_PSID, I_EU, I_EV1, I_EV2, I_EW1, I_EW2,
 I_N0, I_N1, I_N2) = range(17)
(S_VT, S_AU, S_CU, S_EUD, S_WU, S_WUD, S_AV, S_CV1, S_CV2, S_EV1D, S_WV, S_WVD, S_AW, S_CW1,
 S_CW2, S_EW1D, S_WW, S_WWD, S_MU, S_CM, S_SM, S_CG, S_SG, S_CP, S_SP, S_ID0, S_ID1, S_ID2,
 S_EL0, S_EL1, S_EN0, S_EN1, S_EN2, S_LAT0, S_LAT1, S_LAT2, S_NRM0, S_NRM1, S_NRM2,
 S_WG0, S_WG1, S_WG2, S_WGD0, S_WGD1, S_WGD2, S_VEL0, S_VEL1, S_VEL2, S_Q, S_ARG, S_GAMD,
 S_CLB, S_CL, S_L, S_D, S_TB, S_TD, S_WDI, S_WDN, S_WDL, S_NUMG, S_NUMP, S_DEN,
 S_R0, S_R1, S_CPD, S_SPD, S_NV, S_NP, S_DEN2) = range(17, 17 + 70)
N_SLOT = 17 + 70
# Column band [lo, hi) of each intermediate's gradient (its structural nonzeros in [X, n] lie inside;
# e.g. the Dryden rates depend on V and their own channel only). Forward mode runs each slot's
# update over its band instead of all 17 columns (the fixed-wing Jacobian 1.07 -> 0.71 us, measured
# in one process; bit-identical A, B): the gradients average 6 of 17 columns. G is zeroed per call,
# so a wider consumer reads exact zeros outside a source's band. tests/test_models.py checks every
# band against the sampled structure of the gradients over states that reach every branch.
_BANDS = {  # slot: (first column, last column + 1)
    S_VT: (I_V, I_V + 1), S_AU: (I_V, I_V + 1), S_CU: (I_V, I_V + 1),
    S_EUD: (I_V, I_N0 + 1), S_WU: (I_V, I_EU + 1), S_WUD: (I_V, I_N0 + 1),
    S_AV: (I_V, I_V + 1), S_CV1: (I_V, I_V + 1), S_CV2: (I_V, I_V + 1),
    S_EV1D: (I_V, I_N1 + 1), S_WV: (I_V, I_EV2 + 1), S_WVD: (I_V, I_N1 + 1),
    S_AW: (I_V, I_V + 1), S_CW1: (I_V, I_V + 1), S_CW2: (I_V, I_V + 1),
    S_EW1D: (I_V, I_N2 + 1), S_WW: (I_V, I_EW2 + 1), S_WWD: (I_V, I_N2 + 1),
    S_MU: (I_PSI, I_PSID + 1), S_CM: (I_PSI, I_PSID + 1), S_SM: (I_PSI, I_PSID + 1),
    S_CG: (I_GAM, I_GAM + 1), S_SG: (I_GAM, I_GAM + 1), S_CP: (I_PSI, I_PSI + 1),
    S_SP: (I_PSI, I_PSI + 1), S_ID0: (I_PSI, I_GAM + 1), S_ID1: (I_PSI, I_GAM + 1),
    S_ID2: (I_GAM, I_GAM + 1), S_EL0: (I_PSI, I_PSI + 1), S_EL1: (I_PSI, I_PSI + 1),
    S_EN0: (I_PSI, I_GAM + 1), S_EN1: (I_PSI, I_GAM + 1), S_EN2: (I_GAM, I_GAM + 1),
    S_LAT0: (I_PSI, I_PSID + 1), S_LAT1: (I_PSI, I_PSID + 1), S_LAT2: (I_PSI, I_PSID + 1),
    S_NRM0: (I_PSI, I_PSID + 1), S_NRM1: (I_PSI, I_PSID + 1), S_NRM2: (I_PSI, I_PSID + 1),
    S_WG0: (I_V, I_EW2 + 1), S_WG1: (I_V, I_EW2 + 1), S_WG2: (I_V, I_EW2 + 1),
    S_WGD0: (I_V, I_N2 + 1), S_WGD1: (I_V, I_N2 + 1), S_WGD2: (I_V, I_N2 + 1),
    S_VEL0: (I_V, I_EW2 + 1), S_VEL1: (I_V, I_EW2 + 1), S_VEL2: (I_V, I_EW2 + 1),
    S_Q: (I_V, I_V + 1), S_ARG: (I_Z, I_V + 1), S_GAMD: (I_Z, I_V + 1),
    S_CLB: (I_V, I_GAM + 1), S_CL: (I_Z, I_GAM + 1), S_L: (I_Z, I_GAM + 1),
    S_D: (I_Z, I_GAM + 1), S_TB: (I_V, I_GAM + 1), S_TD: (I_V, I_VD + 1),
    S_WDI: (I_V, I_N2 + 1), S_WDN: (I_V, I_N2 + 1), S_WDL: (I_V, I_N2 + 1),
    S_NUMG: (I_Z, I_PSID + 1), S_NUMP: (I_Z, I_N2 + 1), S_DEN: (I_V, I_GAM + 1),
    S_R0: (I_X, I_EW2 + 1), S_R1: (I_Y, I_EW2 + 1), S_CPD: (I_PSID, I_PSID + 1),
    S_SPD: (I_PSID, I_PSID + 1), S_NV: (I_X, I_EW2 + 1), S_NP: (I_X, I_EW2 + 1),
    S_DEN2: (I_GAM, I_VD + 1),
}
GRAD_LO = tuple([k for k in range(17)] + [_BANDS[s][0] for s in range(17, N_SLOT)])
GRAD_HI = tuple([k + 1 for k in range(17)] + [_BANDS[s][1] for s in range(17, N_SLOT)])


def pack_params(mass, air_density, wing_area, cd0, k_induced, kappa_mu, kappa_cl, kappa_t1,
                kappa_t2, kappa_h, kappa_eta, lambda_f, sigma_uvw, length_uvw, mean_wind,
                airspeed_floor, gravity=9.80665, max_bank=DEFAULT_MAX_BANK) -> np.ndarray:
    """Flat float64 parameter vector for the compiled kernels (SI units; max_bank [rad])."""
    if not 0.0 < max_bank < 0.5 * math.pi:
        raise ValueError(f"max_bank must be in (0, pi/2) rad (got {max_bank})")
    p = np.zeros(N_PARAM)
    p[[P_M, P_G, P_RHO, P_S, P_CD0, P_K]] = [mass, gravity, air_density, wing_area, cd0, k_induced]
    p[[P_KMU, P_KCL, P_KT1, P_KT2, P_KH, P_KETA]] = [kappa_mu, kappa_cl, kappa_t1, kappa_t2, kappa_h, kappa_eta]
    p[[P_LAM1, P_LAM2]] = lambda_f
    p[P_SU:P_SW + 1] = sigma_uvw
    p[P_LU:P_LW + 1] = length_uvw
    p[P_WMX:P_WMZ + 1] = mean_wind
    p[P_VFLOOR] = airspeed_floor
    p[P_MUMAX] = max_bank
    # derived: w_u = sigma_u sqrt(2 V/L_u) eta_u etc. as coefficient * sqrt(V_eff) (* V_eff)
    su, sv, sw = p[P_SU], p[P_SV], p[P_SW]
    lu, lv, lw = p[P_LU], p[P_LV], p[P_LW]
    p[P_CU] = su * math.sqrt(2.0 / lu)
    p[P_CV1] = sv * math.sqrt(3.0 / lv)
    p[P_CV2] = sv / (lv * math.sqrt(lv))
    p[P_CW1] = sw * math.sqrt(3.0 / lw)
    p[P_CW2] = sw / (lw * math.sqrt(lw))
    p[P_ILU], p[P_ILV], p[P_ILW] = 1.0 / lu, 1.0 / lv, 1.0 / lw
    p[P_IM] = 1.0 / mass
    # the horizontal acceleration the outer loop may command: what a coordinated turn at mu_max gives
    p[P_ALAT] = p[P_ALON] = gravity * math.tan(max_bank)
    p[P_KAW] = ANTIWINDUP_GAIN
    p[P_KAWV] = AIRSPEED_GAIN
    p[P_VBAND] = AIRSPEED_BAND
    return p


@nb.njit(cache=True, inline="always")
def smooth_saturation(u, limit):
    """(sat(u), dsat/du): identity for |u| <= limit/2, then a tanh tail that approaches +-limit
    (value, slope and curvature continuous at the knee; |sat(u)| < limit always)."""
    knee = 0.5 * limit
    au = abs(u)
    if au <= knee:
        return u, 1.0
    th = math.tanh((au - knee) / knee)
    return math.copysign(knee * (1.0 + th), u), 1.0 - th * th


@nb.njit(cache=True, inline="always")
def bank_saturation(mu_cmd, mu_max):
    """(mu, dmu/dmu_cmd): the bank command through a smooth (C2) saturation at +-mu_max [rad].

    Identity for |mu_cmd| <= mu_max/2 (the small-signal loop keeps its designed gain kappa_mu),
    then mu = sign(mu_cmd) (k + k tanh((|mu_cmd| - k)/k)), k = mu_max/2: value, slope and curvature
    continuous at the knee, |mu| < mu_max always.
    """
    return smooth_saturation(mu_cmd, mu_max)


def bank_angle(x: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Bank angle mu [rad] of states x (..., N_STATE) (vectorized; for reports and tests)."""
    x = np.asarray(x, float)
    cmd = p[P_KMU] * (x[..., I_PSID] - x[..., I_PSI])
    k = 0.5 * p[P_MUMAX]
    a = np.abs(cmd)
    return np.where(a <= k, cmd, np.sign(cmd) * k * (1.0 + np.tanh((a - k) / k)))


def trim_thrust(V: float, gamma: float, p: np.ndarray) -> float:
    """T_bar of (B10) [N] for airspeed V [m/s] and flight-path angle gamma [rad]."""
    W = p[P_M] * p[P_G]
    q = 0.5 * p[P_RHO] * p[P_S] * V * V
    return W * math.sin(gamma) + q * p[P_CD0] + p[P_K] * (W * math.cos(gamma)) ** 2 / q


def initial_state(ref0: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Nominal initial state: flying the desired ground velocity at trim, gust filters at rest."""
    vair = ref0[3:6] - p[P_WMX:P_WMZ + 1]
    V = float(np.linalg.norm(vair))
    if V <= 0.0:
        raise ValueError("the fixed-wing's initial desired airspeed is zero")
    psi = math.atan2(vair[1], vair[0])
    gamma = math.asin(vair[2] / V)
    x0 = np.zeros(N_STATE)
    x0[0:3] = ref0[0:3]
    x0[3], x0[4], x0[5] = V, psi, gamma
    x0[6] = trim_thrust(V, gamma, p)
    x0[7], x0[8] = V, psi
    return x0


@nb.njit(cache=True, inline="always")
def _s1(G, d, a, i):
    for k in range(GRAD_LO[d], GRAD_HI[d]):
        G[d * 17 + k] = a * G[i * 17 + k]


@nb.njit(cache=True, inline="always")
def _s2(G, d, a, i, b, j):
    for k in range(GRAD_LO[d], GRAD_HI[d]):
        G[d * 17 + k] = a * G[i * 17 + k] + b * G[j * 17 + k]


@nb.njit(cache=True, inline="always")
def _s3(G, d, a, i, b, j, c, l):
    for k in range(GRAD_LO[d], GRAD_HI[d]):
        G[d * 17 + k] = a * G[i * 17 + k] + b * G[j * 17 + k] + c * G[l * 17 + k]


@nb.njit(cache=True, inline="always")
def _a3(G, d, a, i, b, j, c, l):
    for k in range(GRAD_LO[d], GRAD_HI[d]):
        G[d * 17 + k] += a * G[i * 17 + k] + b * G[j * 17 + k] + c * G[l * 17 + k]


# error_model="numpy": a division by zero gives inf/NaN (caught by the stages' finiteness checks and
# the Monte Carlo's divergence test) instead of raising; without the exception paths the Monte
# Carlo's f is ~1/3 cheaper (issue 18)
@nb.njit(cache=True, error_model="numpy")
def evaluate(x, ref, n, p, xdot, want_jac, A, B, work):
    """xdot = f(x, ref, n); if want_jac also A = df/dx and B = df/dn (f is affine in n).

    `work` is caller-provided scratch of shape (N_SLOT, 17) for the gradients of the intermediates
    (row s: d(slot s)/d[X, n]; the first 17 rows are the identity). It is zeroed here and used as
    one flat row-major block G[s * 17 + k], so every offset is a compile-time constant (rows provably
    apart: the updates vectorize; 7 % of the Jacobian, bit-identical).
    """
    m = p[P_M]
    im = p[P_IM]
    g = p[P_G]
    W = m * g
    V = x[3]
    psi = x[4]
    gam = x[5]
    T = x[6]
    Vd = x[7]
    psid = x[8]
    cg = math.cos(gam)
    sg = math.sin(gam)
    cp = math.cos(psi)
    sp = math.sin(psi)
    vf = p[P_VFLOOR]
    vt = math.sqrt(V * V + vf * vf)
    sv = math.sqrt(vt)
    # Dryden channels (unit-intensity noise, RMS = sigma); sigma sqrt(2 a) = P_CU sqrt(V_eff) etc.
    au = vt * p[P_ILU]
    cu = p[P_CU] * sv
    eud = -au * x[9] + n[0]
    wu = cu * x[9]
    wud = cu * eud
    av = vt * p[P_ILV]
    cv1 = p[P_CV1] * sv
    cv2 = p[P_CV2] * vt * sv
    ev1d = -2.0 * av * x[10] - av * av * x[11] + n[1]
    wv = cv1 * x[10] + cv2 * x[11]
    wvd = cv1 * ev1d + cv2 * x[10]
    aw = vt * p[P_ILW]
    cw1 = p[P_CW1] * sv
    cw2 = p[P_CW2] * vt * sv
    ew1d = -2.0 * aw * x[12] - aw * aw * x[13] + n[2]
    ww = cw1 * x[12] + cw2 * x[13]
    wwd = cw1 * ew1d + cw2 * x[12]
    # frames
    mu_cmd = p[P_KMU] * (psid - psi)
    mu, dmu = bank_saturation(mu_cmd, p[P_MUMAX])
    cm = math.cos(mu)
    sm = math.sin(mu)
    iD = (cg * cp, cg * sp, sg)
    el0 = (-sp, cp, 0.0)
    en0 = (-sg * cp, -sg * sp, cg)
    lat = (cm * el0[0] - sm * en0[0], cm * el0[1] - sm * en0[1], cm * el0[2] - sm * en0[2])
    nrm = (sm * el0[0] + cm * en0[0], sm * el0[1] + cm * en0[1], sm * el0[2] + cm * en0[2])
    wg = (wu * iD[0] + wv * lat[0] + ww * nrm[0],
          wu * iD[1] + wv * lat[1] + ww * nrm[1],
          wu * iD[2] + wv * lat[2] + ww * nrm[2])
    wgd = (wud * iD[0] + wvd * lat[0] + wwd * nrm[0],
           wud * iD[1] + wvd * lat[1] + wwd * nrm[1],
           wud * iD[2] + wvd * lat[2] + wwd * nrm[2])
    vel = (V * iD[0] + p[P_WMX] + wg[0], V * iD[1] + p[P_WMY] + wg[1], V * iD[2] + p[P_WMZ] + wg[2])
    # inner loops
    q = 0.5 * p[P_RHO] * p[P_S] * V * V
    iq = 1.0 / q
    num = ref[5] - p[P_KH] * (x[2] - ref[2])
    arg = num / V
    clipped = False
    if arg > GAMMA_ARG_LIMIT:
        arg = GAMMA_ARG_LIMIT
        clipped = True
    elif arg < -GAMMA_ARG_LIMIT:
        arg = -GAMMA_ARG_LIMIT
        clipped = True
    gamd = math.asin(arg)
    clb = W * cg * iq
    cl = clb + p[P_KCL] * (gamd - gam)
    L = q * cl
    D = q * (p[P_CD0] + p[P_K] * cl * cl)
    tb = W * sg + q * p[P_CD0] + p[P_K] * (W * cg) * (W * cg) * iq
    td = tb + p[P_KT2] * (Vd - V)
    wdi = wgd[0] * iD[0] + wgd[1] * iD[1] + wgd[2] * iD[2]
    wdn = wgd[0] * en0[0] + wgd[1] * en0[1] + wgd[2] * en0[2]
    wdl = wgd[0] * el0[0] + wgd[1] * el0[1]
    numg = L * cm - W * cg
    nump = L * sm * im - wdl
    den = V * cg
    # lateral outer loop
    kq = p[P_KETA]
    e0 = x[0] - ref[0]
    e1 = x[1] - ref[1]
    ed0 = vel[0] - ref[3]
    ed1 = vel[1] - ref[4]
    r0 = ref[6] - kq * ed0 - p[P_LAM1] * (ed0 + kq * e0)
    r1 = ref[7] - kq * ed1 - p[P_LAM2] * (ed1 + kq * e1)
    cpd = math.cos(psid)
    spd = math.sin(psid)
    nv = cpd * r0 + spd * r1
    npd = -spd * r0 + cpd * r1
    den2 = Vd * cg
    # anti-windup: the commanded acceleration (along / across psi_des) is limited to g tan(mu_max)
    # (what a coordinated turn at the bank limit gives); psi_des is pulled back by the bank
    # saturation's excess (mu_cmd - mu) / kappa_mu, and V_des into a band of +-P_VBAND of the desired
    # airspeed, both with gain P_KAW (back-calculation). All exactly inactive on small signals.
    nvs, dnv = smooth_saturation(nv, p[P_ALON])
    nps, dnp = smooth_saturation(npd, p[P_ALAT])
    vr0 = ref[3] - p[P_WMX]
    vr1 = ref[4] - p[P_WMY]
    vr2 = ref[5] - p[P_WMZ]
    vref = math.sqrt(vr0 * vr0 + vr1 * vr1 + vr2 * vr2)
    dev = Vd - vref
    devs, ddev = smooth_saturation(dev, max(p[P_VBAND] * vref, 0.1))
    kaw = p[P_KAW]
    kmu = p[P_KMU]
    ex_psi = (mu_cmd - mu) / kmu if kmu > 0.0 else 0.0

    xdot[0] = vel[0]
    xdot[1] = vel[1]
    xdot[2] = vel[2]
    iV = 1.0 / V
    xdot[3] = (T - D) * im - g * sg - wdi
    xdot[4] = nump / den
    xdot[5] = (numg * im - wdn) * iV
    xdot[6] = p[P_KT1] * (td - T)
    xdot[7] = nvs / cg - p[P_KAWV] * (dev - devs)
    xdot[8] = nps / den2 - kaw * ex_psi
    xdot[9] = eud
    xdot[10] = ev1d
    xdot[11] = x[10]
    xdot[12] = ew1d
    xdot[13] = x[12]
    if not want_jac:
        return

    G = work.reshape(work.size)
    for i in range(N_SLOT * 17):
        G[i] = 0.0
    for i in range(17):
        G[i * 17 + i] = 1.0
    _s1(G, S_VT, V / vt, I_V)
    _s1(G, S_AU, p[P_ILU], S_VT)
    _s1(G, S_CU, cu / (2.0 * au), S_AU)
    _s3(G, S_EUD, -x[9], S_AU, -au, I_EU, 1.0, I_N0)
    _s2(G, S_WU, x[9], S_CU, cu, I_EU)
    _s2(G, S_WUD, eud, S_CU, cu, S_EUD)
    _s1(G, S_AV, p[P_ILV], S_VT)
    _s1(G, S_CV1, cv1 / (2.0 * av), S_AV)
    _s1(G, S_CV2, 1.5 * cv2 / av, S_AV)
    _s3(G, S_EV1D, -2.0 * x[10] - 2.0 * av * x[11], S_AV, -2.0 * av, I_EV1, -av * av, I_EV2)
    _a3(G, S_EV1D, 1.0, I_N1, 0.0, I_N1, 0.0, I_N1)
    _s2(G, S_WV, x[10], S_CV1, cv1, I_EV1)
    _a3(G, S_WV, x[11], S_CV2, cv2, I_EV2, 0.0, I_EV2)
    _s2(G, S_WVD, ev1d, S_CV1, cv1, S_EV1D)
    _a3(G, S_WVD, x[10], S_CV2, cv2, I_EV1, 0.0, I_EV1)
    _s1(G, S_AW, p[P_ILW], S_VT)
    _s1(G, S_CW1, cw1 / (2.0 * aw), S_AW)
    _s1(G, S_CW2, 1.5 * cw2 / aw, S_AW)
    _s3(G, S_EW1D, -2.0 * x[12] - 2.0 * aw * x[13], S_AW, -2.0 * aw, I_EW1, -aw * aw, I_EW2)
    _a3(G, S_EW1D, 1.0, I_N2, 0.0, I_N2, 0.0, I_N2)
    _s2(G, S_WW, x[12], S_CW1, cw1, I_EW1)
    _a3(G, S_WW, x[13], S_CW2, cw2, I_EW2, 0.0, I_EW2)
    _s2(G, S_WWD, ew1d, S_CW1, cw1, S_EW1D)
    _a3(G, S_WWD, x[12], S_CW2, cw2, I_EW1, 0.0, I_EW1)
    # trig and frames
    _s2(G, S_MU, p[P_KMU] * dmu, I_PSID, -p[P_KMU] * dmu, I_PSI)
    _s1(G, S_CM, -sm, S_MU)
    _s1(G, S_SM, cm, S_MU)
    _s1(G, S_CG, -sg, I_GAM)
    _s1(G, S_SG, cg, I_GAM)
    _s1(G, S_CP, -sp, I_PSI)
    _s1(G, S_SP, cp, I_PSI)
    _s2(G, S_ID0, cp, S_CG, cg, S_CP)
    _s2(G, S_ID1, sp, S_CG, cg, S_SP)
    _s1(G, S_ID2, 1.0, S_SG)
    _s1(G, S_EL0, -1.0, S_SP)
    _s1(G, S_EL1, 1.0, S_CP)
    _s2(G, S_EN0, -cp, S_SG, -sg, S_CP)
    _s2(G, S_EN1, -sp, S_SG, -sg, S_SP)
    _s1(G, S_EN2, 1.0, S_CG)
    el0_s = (S_EL0, S_EL1, -1)
    en0_s = (S_EN0, S_EN1, S_EN2)
    lat_s = (S_LAT0, S_LAT1, S_LAT2)
    nrm_s = (S_NRM0, S_NRM1, S_NRM2)
    id_s = (S_ID0, S_ID1, S_ID2)
    wg_s = (S_WG0, S_WG1, S_WG2)
    wgd_s = (S_WGD0, S_WGD1, S_WGD2)
    vel_s = (S_VEL0, S_VEL1, S_VEL2)
    for c in range(3):
        # el0[2] == 0 with zero gradient: use slot S_CM with weight 0 there
        el_slot = el0_s[c] if c < 2 else S_CM
        el_w = 1.0 if c < 2 else 0.0
        _s3(G, lat_s[c], el0[c], S_CM, cm * el_w, el_slot, -en0[c], S_SM)
        _a3(G, lat_s[c], -sm, en0_s[c], 0.0, S_SM, 0.0, S_SM)
        _s3(G, nrm_s[c], el0[c], S_SM, sm * el_w, el_slot, en0[c], S_CM)
        _a3(G, nrm_s[c], cm, en0_s[c], 0.0, S_CM, 0.0, S_CM)
        _s3(G, wg_s[c], iD[c], S_WU, wu, id_s[c], lat[c], S_WV)
        _a3(G, wg_s[c], wv, lat_s[c], nrm[c], S_WW, ww, nrm_s[c])
        _s3(G, wgd_s[c], iD[c], S_WUD, wud, id_s[c], lat[c], S_WVD)
        _a3(G, wgd_s[c], wvd, lat_s[c], nrm[c], S_WWD, wwd, nrm_s[c])
        _s3(G, vel_s[c], iD[c], I_V, V, id_s[c], 1.0, wg_s[c])
    # inner loops
    _s1(G, S_Q, p[P_RHO] * p[P_S] * V, I_V)
    if clipped:
        _s1(G, S_ARG, 0.0, I_V)
    else:
        _s2(G, S_ARG, -p[P_KH] / V, I_Z, -arg / V, I_V)
    _s1(G, S_GAMD, 1.0 / math.sqrt(1.0 - arg * arg), S_ARG)
    _s2(G, S_CLB, W / q, S_CG, -clb / q, S_Q)
    _s3(G, S_CL, 1.0, S_CLB, p[P_KCL], S_GAMD, -p[P_KCL], I_GAM)
    _s2(G, S_L, cl, S_Q, q, S_CL)
    _s2(G, S_D, p[P_CD0] + p[P_K] * cl * cl, S_Q, 2.0 * q * p[P_K] * cl, S_CL)
    _s3(G, S_TB, W, S_SG, p[P_CD0] - p[P_K] * W * W * cg * cg / (q * q), S_Q,
        2.0 * p[P_K] * W * W * cg / q, S_CG)
    _s3(G, S_TD, 1.0, S_TB, p[P_KT2], I_VD, -p[P_KT2], I_V)
    _s3(G, S_WDI, iD[0], S_WGD0, iD[1], S_WGD1, iD[2], S_WGD2)
    _a3(G, S_WDI, wgd[0], S_ID0, wgd[1], S_ID1, wgd[2], S_ID2)
    _s3(G, S_WDN, en0[0], S_WGD0, en0[1], S_WGD1, en0[2], S_WGD2)
    _a3(G, S_WDN, wgd[0], S_EN0, wgd[1], S_EN1, wgd[2], S_EN2)
    _s2(G, S_WDL, el0[0], S_WGD0, el0[1], S_WGD1)
    _a3(G, S_WDL, wgd[0], S_EL0, wgd[1], S_EL1, 0.0, S_EL1)
    _s3(G, S_NUMG, cm, S_L, L, S_CM, -W, S_CG)
    _s3(G, S_NUMP, sm / m, S_L, L / m, S_SM, -1.0, S_WDL)
    _s2(G, S_DEN, cg, I_V, V, S_CG)
    # lateral outer loop: r = a_des - k e' - lam (e' + k e)
    _s2(G, S_R0, -kq - p[P_LAM1], S_VEL0, -p[P_LAM1] * kq, I_X)
    _s2(G, S_R1, -kq - p[P_LAM2], S_VEL1, -p[P_LAM2] * kq, I_Y)
    _s1(G, S_CPD, -spd, I_PSID)
    _s1(G, S_SPD, cpd, I_PSID)
    _s3(G, S_NV, r0, S_CPD, cpd, S_R0, r1, S_SPD)
    _a3(G, S_NV, spd, S_R1, 0.0, S_R1, 0.0, S_R1)
    _s3(G, S_NP, -r0, S_SPD, -spd, S_R0, r1, S_CPD)
    _a3(G, S_NP, cpd, S_R1, 0.0, S_R1, 0.0, S_R1)
    _s2(G, S_DEN2, cg, I_VD, Vd, S_CG)

    # rows of [A B]
    for k in range(17):
        r0 = G[S_VEL0 * 17 + k]
        r1 = G[S_VEL1 * 17 + k]
        r2 = G[S_VEL2 * 17 + k]
        r3 = (G[I_T * 17 + k] - G[S_D * 17 + k]) / m - g * G[S_SG * 17 + k] - G[S_WDI * 17 + k]
        r4 = G[S_NUMP * 17 + k] / den - nump / (den * den) * G[S_DEN * 17 + k]
        r5 = (G[S_NUMG * 17 + k] / (m * V) - numg / (m * V * V) * G[I_V * 17 + k]
              - G[S_WDN * 17 + k] / V + wdn / (V * V) * G[I_V * 17 + k])
        r6 = p[P_KT1] * (G[S_TD * 17 + k] - G[I_T * 17 + k])
        r7 = dnv * G[S_NV * 17 + k] / cg - nvs / (cg * cg) * G[S_CG * 17 + k] - p[P_KAWV] * (1.0 - ddev) * G[I_VD * 17 + k]
        r8 = dnp * G[S_NP * 17 + k] / den2 - nps / (den2 * den2) * G[S_DEN2 * 17 + k]
        if kmu > 0.0:
            r8 -= kaw * (1.0 - dmu) * (G[I_PSID * 17 + k] - G[I_PSI * 17 + k])
        M = A if k < 14 else B
        c = k if k < 14 else k - 14
        M[0, c] = r0
        M[1, c] = r1
        M[2, c] = r2
        M[3, c] = r3
        M[4, c] = r4
        M[5, c] = r5
        M[6, c] = r6
        M[7, c] = r7
        M[8, c] = r8
        M[9, c] = G[S_EUD * 17 + k]
        M[10, c] = G[S_EV1D * 17 + k]
        M[11, c] = G[I_EV1 * 17 + k]
        M[12, c] = G[S_EW1D * 17 + k]
        M[13, c] = G[I_EW1 * 17 + k]


def gust_output(x: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(C, sigma): the u, v, w gust velocities [m/s] as C @ X[GUSTS] at state x, and their RMS."""
    vt = math.sqrt(x[I_V] ** 2 + p[P_VFLOOR] ** 2)
    C = np.zeros((3, 5))
    a = vt / p[P_LU]
    C[0, 0] = p[P_SU] * math.sqrt(2.0 * a)
    for row, (ps, pl) in ((1, (P_SV, P_LV)), (2, (P_SW, P_LW))):
        a = vt / p[pl]
        c = 1 + 2 * (row - 1)
        C[row, c] = p[ps] * math.sqrt(3.0 * a)
        C[row, c + 1] = p[ps] * a ** 1.5
    return C, p[P_SU:P_SW + 1].copy()


def example(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A random (x, ref, p) in the envelope: a 1-3 kg airframe at 12-25 m/s, gusts and wind,
    bank limit 15-60 deg (commands up to about twice the limit, so the saturation is exercised)."""
    p = pack_params(rng.uniform(1.0, 3.0), 1.225, rng.uniform(0.3, 0.8), rng.uniform(0.02, 0.05),
                    rng.uniform(0.03, 0.08), rng.uniform(1.0, 3.0), rng.uniform(1.0, 3.0), 5.0,
                    rng.uniform(1.0, 3.0), rng.uniform(0.2, 0.6), rng.uniform(0.2, 0.5),
                    rng.uniform(0.4, 0.9, 2), rng.uniform(0.5, 2.0, 3), rng.uniform(50.0, 250.0, 3),
                    rng.normal(0, 2, 3) * [1, 1, 0.1], 1.0, max_bank=math.radians(rng.uniform(15, 60)))
    V = rng.uniform(12, 25)
    psi = rng.uniform(-3, 3)
    x = np.concatenate([rng.normal(0, 50, 3), [V, psi, rng.uniform(-0.3, 0.3), rng.uniform(1, 6),
                                              V + rng.normal(0, 1), psi + rng.normal(0, 0.3)],
                        rng.normal(0, 0.3, 5)])
    ref = rng.normal(0, 1, 9)
    ref[0:3] = x[0:3] + rng.normal(0, 3, 3)
    ref[3:5] = V * np.array([math.cos(psi), math.sin(psi)]) + rng.normal(0, 1, 2)
    return x, ref, p


MODEL = VehicleModel(
    model_id=MODEL_ID, name="fixed_wing", n_state=N_STATE, n_noise=N_NOISE, n_param=N_PARAM,
    state_names=STATE_NAMES, state_units=STATE_UNITS, noise_names=NOISE_NAMES, position_index=POSITION,
    velocity_index=VELOCITY, gust_index=GUSTS, compare_channels=("x", "y", "z", "V", "psi", "gamma"),
    rest_default=False, jac_work_shape=(N_SLOT, 17), initial_state=initial_state, gust_output=gust_output,
    example=example, typical_speed=18.0)
