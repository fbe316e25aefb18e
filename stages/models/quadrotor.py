"""Quadrotor of the paper's appendix A: double integrator, quadratic drag, dynamic-extension
controller and a first-order Dryden-like gust filter on each inertial axis.

World frame x, y horizontal, z up; SI units.
State X (9): r = [x, y, z] [m], V0 = [vx, vy, vz] [m/s] (inertial velocity), eta = [eta_x, eta_y,
eta_z] [s^0.5] (gust filter states). Noise n (3): unit-intensity white noise, one per axis.
Reference (9): r_des [m], r_des' [m/s], r_des'' [m/s^2].

    Vq  = V0 - w,  w = w_mean + C(V) eta,  C_i = sigma_i sqrt(2 V_eff / L_i)       (A1, A9 w/o 1/sqrt(pi))
    V0' = u - k_D Vq |Vq|,  k_D = rho S C_D / (2 m)                                (A2)
    e = r - r_des,  S_c = e' + K_q e,  u = r_des'' - K_a e' - Lambda_q S_c          (A3-A5)
    eta_i' = -(V_eff / L_i) eta_i + n_i                                            (A10)

V_eff = sqrt(|V0 - w_mean|^2 + V_floor^2): the speed of the vehicle through the (frozen) gust field,
i.e. relative to the mean wind (equal to the paper's |V0| in still air), floored smoothly.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from .base import VehicleModel

MODEL_ID = 0  # the branch of models.model_eval
N_STATE = 9
N_NOISE = 3
STATE_NAMES = ("x", "y", "z", "vx", "vy", "vz", "eta_x", "eta_y", "eta_z")
STATE_UNITS = ("m", "m", "m", "m/s", "m/s", "m/s", "s^0.5", "s^0.5", "s^0.5")
NOISE_NAMES = ("n_x", "n_y", "n_z")
POSITION = (0, 1, 2)
VELOCITY = (3, 4, 5)
GUSTS = (6, 7, 8)

# parameter vector layout
P_KD = 0  # drag factor rho S C_D / (2 m) [1/m]
P_KQ = 1  # 3 gains K_q [1/s]
P_KA = 4  # 3 gains K_a [1/s]
P_LAM = 7  # 3 gains Lambda_q [1/s]
P_SIG = 10  # 3 gust RMS per inertial axis [m/s]
P_LEN = 13  # 3 gust lengths [m]
P_WM = 16  # mean wind [m/s]
P_VFLOOR = 19  # Dryden airspeed floor [m/s]
N_PARAM = 20


def pack_params(mass, air_density, reference_area, drag_coefficient, k_q, k_a, lambda_q,
                sigma, length, mean_wind, airspeed_floor) -> np.ndarray:
    """Flat float64 parameter vector for the compiled kernels (SI units)."""
    p = np.zeros(N_PARAM)
    p[P_KD] = air_density * reference_area * drag_coefficient / (2.0 * mass)
    p[P_KQ:P_KQ + 3] = k_q
    p[P_KA:P_KA + 3] = k_a
    p[P_LAM:P_LAM + 3] = lambda_q
    p[P_SIG:P_SIG + 3] = sigma
    p[P_LEN:P_LEN + 3] = length
    p[P_WM:P_WM + 3] = mean_wind
    p[P_VFLOOR] = airspeed_floor
    return p


def initial_state(ref0: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Nominal initial state: on the desired trajectory, gust filters at rest."""
    x0 = np.zeros(N_STATE)
    x0[0:3] = ref0[0:3]
    x0[3:6] = ref0[3:6]
    return x0


@nb.njit(cache=True, inline="always")
def evaluate(x, ref, n, p, xdot, want_jac, A, B, G):
    """xdot = f(x, ref, n); if want_jac also A = df/dx and B = df/dn (f is affine in n); want_jac
    None: no Jacobian, and the caller integrates the noise-free nominal (see the gust gains below).
    G (scratch, any shape) is unused: the quadrotor Jacobian is closed-form.

    Allocation-free (tuples, not arrays) because Monte Carlo calls it ~1e8 times per run.
    """
    kd = p[P_KD]
    vf = p[P_VFLOOR]
    va = (x[3] - p[P_WM], x[4] - p[P_WM + 1], x[5] - p[P_WM + 2])
    vt = math.sqrt(va[0] * va[0] + va[1] * va[1] + va[2] * va[2] + vf * vf)
    if want_jac is None and x[6] == 0.0 and x[7] == 0.0 and x[8] == 0.0:
        # the noise-free nominal (it passes want_jac=None; a compile-time branch, pruned from every
        # other caller, the Monte Carlo included) with no gust state: c_i eta_i = +-0 whatever c_i,
        # so vq = va bit for bit without the three square roots and divisions of the gust gains
        c0 = c1 = c2 = 0.0
    else:
        c0 = p[P_SIG] * math.sqrt(2.0 * vt / p[P_LEN])
        c1 = p[P_SIG + 1] * math.sqrt(2.0 * vt / p[P_LEN + 1])
        c2 = p[P_SIG + 2] * math.sqrt(2.0 * vt / p[P_LEN + 2])
    c = (c0, c1, c2)
    vq = (x[3] - p[P_WM] - c0 * x[6],
          x[4] - p[P_WM + 1] - c1 * x[7],
          x[5] - p[P_WM + 2] - c2 * x[8])
    nq = math.sqrt(vq[0] * vq[0] + vq[1] * vq[1] + vq[2] * vq[2])
    for i in range(3):
        e = x[i] - ref[i]
        ed = x[3 + i] - ref[3 + i]
        s = ed + p[P_KQ + i] * e
        u = ref[6 + i] - p[P_KA + i] * ed - p[P_LAM + i] * s
        xdot[i] = x[3 + i]
        xdot[3 + i] = u - kd * vq[i] * nq
        xdot[6 + i] = -(vt / p[P_LEN + i]) * x[6 + i] + n[i]
    if not want_jac:
        return
    A[:, :] = 0.0
    B[:, :] = 0.0
    inv_nq = 1.0 / nq if nq > 1e-300 else 0.0
    for i in range(3):
        A[i, 3 + i] = 1.0
        A[3 + i, i] = -p[P_LAM + i] * p[P_KQ + i]
        for j in range(3):
            # D = d(vq |vq|)/d vq = |vq| I + vq vq^T / |vq|
            d_ij = vq[i] * vq[j] * inv_nq + (nq if i == j else 0.0)
            # d vq_j / d eta_j = -C_j  ->  d V0'_i / d eta_j = kd D_ij C_j
            A[3 + i, 6 + j] = kd * d_ij * c[j]
            # d vq_k / d V0_j = delta_kj - eta_k C_k / (2 vt^2) va_j
            acc = 0.0
            for k in range(3):
                d_ik = vq[i] * vq[k] * inv_nq + (nq if i == k else 0.0)
                dvq = (1.0 if k == j else 0.0) - x[6 + k] * c[k] / (2.0 * vt * vt) * va[j]
                acc += d_ik * dvq
            A[3 + i, 3 + j] = -kd * acc
            A[6 + i, 3 + j] = -(x[6 + i] / p[P_LEN + i]) * va[j] / vt
        A[3 + i, 3 + i] += -p[P_KA + i] - p[P_LAM + i]
        A[6 + i, 6 + i] = -vt / p[P_LEN + i]
        B[6 + i, i] = 1.0


def gust_output(x: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(C, sigma): gust velocity w_i = C_ii eta_i [m/s] at state x, and the channels' RMS [m/s]."""
    va = x[3:6] - p[P_WM:P_WM + 3]
    vt = math.sqrt(float(va @ va) + p[P_VFLOOR] ** 2)
    sig = p[P_SIG:P_SIG + 3]
    return np.diag(sig * np.sqrt(2.0 * vt / p[P_LEN:P_LEN + 3])), sig.copy()


def example(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A random (x, ref, p) in the envelope: gains 0.5-1.5 /s, drag, gusts and wind of a small drone."""
    p = pack_params(rng.uniform(0.5, 3.0), 1.225, rng.uniform(0.03, 0.2), rng.uniform(0.5, 1.5),
                    rng.uniform(0.5, 1.5, 3), rng.uniform(0.5, 1.5, 3), rng.uniform(0.5, 1.5, 3),
                    rng.uniform(0.3, 2.0, 3), rng.uniform(20.0, 200.0, 3), rng.normal(0, 2, 3), 1.0)
    x = np.concatenate([rng.normal(0, 20, 3), rng.normal(0, 4, 3), rng.normal(0, 0.5, 3)])
    ref = rng.normal(0, 3, 9)
    return x, ref, p


MODEL = VehicleModel(
    model_id=MODEL_ID, name="quadrotor", n_state=N_STATE, n_noise=N_NOISE, n_param=N_PARAM,
    state_names=STATE_NAMES, state_units=STATE_UNITS, noise_names=NOISE_NAMES, position_index=POSITION,
    velocity_index=VELOCITY, gust_index=GUSTS, compare_channels=("x", "y", "z", "vx", "vy", "vz"),
    rest_default=True, jac_work_shape=(1, 1), initial_state=initial_state, gust_output=gust_output,
    example=example, typical_speed=5.0)
