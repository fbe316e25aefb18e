"""Random numbers for the Monte Carlo: splitmix64 seeding, xoshiro256++ streams, ziggurat normals.

Every Monte Carlo run r has its own xoshiro256++ stream whose 256-bit state is four splitmix64
outputs started from a 64-bit key mixed from (seed, r) (Vigna's recommended seeding), so a run's
trajectory depends only on (seed, r). Normals come from the 256-layer ziggurat of Marsaglia and
Tsang (2000) with Doornik's (2005) fix (the magnitude that places the point in its layer uses bits
disjoint from the layer index and the sign), the method of numpy's Generator (tables built here by
the Marsaglia-Tsang recursion; they agree with numpy's to ~1e-15). One 64-bit draw gives one normal
in 99.3 % of the cases (~3 ns in a compiled kernel).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_SM_M1 = np.uint64(0xBF58476D1CE4E5B9)
_SM_M2 = np.uint64(0x94D049BB133111EB)
_U30 = np.uint64(30)
_U27 = np.uint64(27)
_U31 = np.uint64(31)
_U17 = np.uint64(17)
_U23 = np.uint64(23)
_U41 = np.uint64(41)
_U45 = np.uint64(45)
_U19 = np.uint64(19)
_U8 = np.uint64(8)
_U9 = np.uint64(9)
_U11 = np.uint64(11)
_U1 = np.uint64(1)
_MASK8 = np.uint64(0xFF)
_MASK52 = np.uint64(0x000FFFFFFFFFFFFF)
_INV53 = 1.0 / 9007199254740992.0
ZIG_R = 3.6541528853610087963519472518  # right edge of the base layer
_ZIG_V = 0.00492867323397465524494  # area of each layer (so that the top layer closes at x = 0)


def _ziggurat_tables() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ki (uint64), wi, fi (float64) for 256 layers and 52-bit magnitudes (Marsaglia-Tsang zigset)."""
    m1 = 2.0 ** 52
    dn = tn = ZIG_R
    q = _ZIG_V / math.exp(-0.5 * dn * dn)
    ki = np.zeros(256, np.uint64)
    wi = np.zeros(256)
    fi = np.zeros(256)
    ki[0] = np.uint64(int((dn / q) * m1))
    ki[1] = np.uint64(0)
    wi[0] = q / m1
    wi[255] = dn / m1
    fi[0] = 1.0
    fi[255] = math.exp(-0.5 * dn * dn)
    for i in range(254, 0, -1):
        dn = math.sqrt(-2.0 * math.log(_ZIG_V / dn + math.exp(-0.5 * dn * dn)))
        ki[i + 1] = np.uint64(int((dn / tn) * m1))
        tn = dn
        fi[i] = math.exp(-0.5 * dn * dn)
        wi[i] = dn / m1
    return ki, wi, fi


ZIG_KI, ZIG_WI, ZIG_FI = _ziggurat_tables()


@nb.njit(cache=True, inline="always")
def _mix64(z):
    """splitmix64 output function (a bijection of uint64)."""
    z = (z ^ (z >> _U30)) * _SM_M1
    z = (z ^ (z >> _U27)) * _SM_M2
    return z ^ (z >> _U31)


@nb.njit(cache=True)
def stream_key(seed, index):
    """64-bit key of stream `index` under `seed` (both non-negative integers)."""
    return _mix64(_mix64(np.uint64(seed) + _GOLDEN) ^ _mix64(np.uint64(index) * _GOLDEN + _SM_M2))


@nb.njit(cache=True)
def seed_state(key, state):
    """Fill the xoshiro256++ state (4,) uint64 with four splitmix64 outputs started at `key`."""
    x = key
    for i in range(4):
        x = x + _GOLDEN
        state[i] = _mix64(x)
    if state[0] == 0 and state[1] == 0 and state[2] == 0 and state[3] == 0:
        state[0] = _GOLDEN  # the all-zero state is the one fixed point of xoshiro


@nb.njit(cache=True, inline="always")
def _rotl(x, k, k64):
    return (x << k) | (x >> k64)


@nb.njit(cache=True, inline="always")
def _xoshiro(s0, s1, s2, s3):
    """One xoshiro256++ step: (output, new state)."""
    result = _rotl(s0 + s3, _U23, _U41) + s0
    t = s1 << _U17
    s2 ^= s0
    s3 ^= s1
    s1 ^= s2
    s0 ^= s3
    s2 ^= t
    s3 = _rotl(s3, _U45, _U19)
    return result, s0, s1, s2, s3


@nb.njit(cache=True)
def fill_uint64(state, out):
    """out[:] = the next len(out) outputs of the xoshiro256++ stream `state` (updated)."""
    s0, s1, s2, s3 = state[0], state[1], state[2], state[3]
    for i in range(out.shape[0]):
        r, s0, s1, s2, s3 = _xoshiro(s0, s1, s2, s3)
        out[i] = r
    state[0], state[1], state[2], state[3] = s0, s1, s2, s3


@nb.njit(cache=True)
def fill_normals(state, out, start, count, ki, wi, fi):
    """out[start:start+count] = standard normals from the stream `state` (updated), ziggurat."""
    s0, s1, s2, s3 = state[0], state[1], state[2], state[3]
    for i in range(start, start + count):
        while True:
            r, s0, s1, s2, s3 = _xoshiro(s0, s1, s2, s3)
            idx = np.intp(r & _MASK8)
            r = r >> _U8
            rabs = (r >> _U1) & _MASK52
            x = float(rabs) * wi[idx]
            if r & _U1:
                x = -x
            if rabs < ki[idx]:
                out[i] = x  # 99.3 % of the draws end here
                break
            if idx == 0:
                # tail beyond ZIG_R (Marsaglia 1964): exponential proposals
                while True:
                    u1, s0, s1, s2, s3 = _xoshiro(s0, s1, s2, s3)
                    u2, s0, s1, s2, s3 = _xoshiro(s0, s1, s2, s3)
                    xx = -math.log1p(-float(u1 >> _U11) * _INV53) / ZIG_R
                    yy = -math.log1p(-float(u2 >> _U11) * _INV53)
                    if yy + yy > xx * xx:
                        break
                out[i] = -(ZIG_R + xx) if (rabs >> _U8) & _U1 else ZIG_R + xx
                break
            u, s0, s1, s2, s3 = _xoshiro(s0, s1, s2, s3)
            if (fi[idx - 1] - fi[idx]) * (float(u >> _U11) * _INV53) + fi[idx] < math.exp(-0.5 * x * x):
                out[i] = x
                break
    state[0], state[1], state[2], state[3] = s0, s1, s2, s3


def normals(seed: int, index: int, count: int) -> np.ndarray:
    """`count` standard normals of stream (seed, index) -- the stream the Monte Carlo run `index` uses."""
    st = np.empty(4, np.uint64)
    seed_state(np.uint64(stream_key(np.uint64(seed), np.uint64(index))), st)
    out = np.empty(count)
    fill_normals(st, out, 0, count, ZIG_KI, ZIG_WI, ZIG_FI)
    return out
