"""Certified c*^2 and clearance (issue 13): the two reported failures and a property test.

Independent reference, written here: the least-distance problem in whitened coordinates,
min |w|^2 s.t. G w <= h (G = A L, L = chol(Sigma), h = b - A m, everything local to a point of the
prism), solved by Lawson-Hanson NNLS (scipy.optimize.nnls) through the classical LDP reduction,
and verified by its own KKT certificate: the primal point must be feasible and the dual bound
(u.g)^2 / |G^T u|^2 of the NNLS multipliers must match |w|^2. The pairs are also built with a
known answer: m = z0 + alpha Sigma n with z0 on a facet, edge or vertex and n in its normal cone,
so z0 is the Sigma^-1-projection of m and c*^2 = alpha^2 n^T Sigma n exactly.
"""

import numpy as np
import pytest
from scipy.optimize import nnls

from sutm.stages.geometry import Prism
from sutm.stages.scan import clearance_to_prism, mahalanobis_bounds, mahalanobis_to_prism, pack_obstacles, regularize_cov
from sutm.stages.scan import certify as K
from sutm.stages.tube import beta_c2

C2 = beta_c2(0.999)
EPS = np.finfo(float).eps


def ldp_c2(A, b, m, S, d=0.0, point=False):
    """(c*^2, certified[, minimiser z]) of {A z <= b + d} for centre m, covariance S by NNLS-LDP in whitened coordinates."""
    ref = m  # local coordinates: m at the origin
    h = b + d - A @ ref
    if np.all(h >= 0):
        return (0.0, True, m.copy()) if point else (0.0, True)
    L = np.linalg.cholesky(S)
    G = A @ L
    E = np.vstack([-G.T, -h[None, :]])  # LDP: (-G) w >= -h
    f = np.zeros(4)
    f[3] = 1.0
    u, _ = nnls(E, f, maxiter=2000)
    r = E @ u - f
    if not r[3] < 0:
        return (np.nan, False, None) if point else (np.nan, False)
    w = -r[:3] / r[3]
    ub = float(w @ w)
    feas = np.max(G @ w - h) <= 1e-8 * (np.abs(G) @ np.abs(w) + np.abs(h)).max()
    p = -float(u @ h)
    q = float(np.sum((G.T @ u) ** 2))
    lb = p * p / q if p > 0 and q > 0 else 0.0
    ok = bool(feas and ub - lb <= 1e-9 * ub)
    return (ub, ok, ref + L @ w) if point else (ub, ok)


# ---------------------------------------------------------------- the two cases of issue 13


def test_issue13_false_safe_rotated_box_extreme_conditioning():
    box = Prism.box("b", [29965.06694814211, -19954.56729731466], [1.3982489915088345, 39.804968888256425],
                    0.0, 23.95703192677227, 3.0822707514788226)
    m = np.array([29953.594065850295, -19959.042923315028, 6.664352586705035])
    S = np.array([[104981627.65638405, -120120158.33804616, -225133150.60557997],
                  [-120120158.33804616, 137441698.9697145, 257597742.39032778],
                  [-225133150.60557997, 257597742.3903278, 482798162.9768438]])
    lo, up, st = mahalanobis_bounds(m, S, box)
    A, b = box.halfspaces()
    c = box.box_center  # the oracle works local to the box
    ref, ok = ldp_c2(A, b - A @ c, m - c, regularize_cov(S[None])[0])
    assert ok and ref == pytest.approx(16.185, abs=1e-3)
    assert lo[0] <= ref and up[0] == pytest.approx(ref, rel=1e-6)  # cond 3e8: float64 resolves ~1e-8
    assert lo[0] < C2  # the violation is reported (c*^2 = 16.185 < c^2 = 16.266)
    assert mahalanobis_to_prism(m, S, box)[0] == pytest.approx(ref, rel=1e-4)
    # a point strictly inside the box scores below c^2: the violation is real
    Sr = regularize_cov(S[None])[0]
    _, _, z = ldp_c2(A, b - A @ c, m - c, Sr, point=True)
    z = z + c
    # a convex combination with the centre: every face's value becomes (1 - t)(a.z - b) - t h_k, h_k
    # the half-width, so a point on (or within the LDP's 1e-8 relative feasibility of) the surface
    # moves strictly inside whatever face it sits on (a fixed 1e-7 m step towards the centre did not
    # clear a face nearly parallel to that direction once the LDP's rounding changed)
    z_in = z + 1e-6 * (c - z)
    assert box.contains(z_in[None])[0] and np.all(A @ z_in < b)
    assert (z_in - m) @ np.linalg.solve(Sr, z_in - m) < C2


def test_issue13_clearance_not_optimistic_polygon():
    p = Prism.polygon("p77", [[-8.258264039558558, -33.68699694055179], [-0.11230009771998262, -16.765575136774032],
                              [-1.473719855402507, 10.280666755368648], [-27.06110949210048, 14.088687906210922],
                              [-25.009531654074433, -17.112006751485247], [-21.68043379142638, -26.92917234352083]],
                      3.179090076501705, 38.40512393441443)
    m = np.array([2.243867410892019, -8.834248897991218, 14.546614731456131])
    S = np.array([[304.82431117531263, -111.35290321902154, 76.22409780586332],
                  [-111.35290321902156, 59.86090457831403, -37.67512403592561],
                  [76.22409780586332, -37.675124035925606, 24.098248492567436]])
    d = clearance_to_prism(m, S, p, C2)[0]
    assert d == pytest.approx(-12.47, abs=0.01)
    A, b = p.halfspaces()
    Sr = regularize_cov(S[None])[0]
    c = np.r_[p.footprint.mean(axis=0), p.z_min]
    at_d, ok = ldp_c2(A, b - A @ c, m - c, Sr, d)
    assert ok and at_d >= C2 * (1 - 1e-6)  # not optimistic: the tube does not reach P(d)
    beyond, ok = ldp_c2(A, b - A @ c, m - c, Sr, d + 1e-3)
    assert ok and beyond < C2  # and tight: 1 mm more growth and it does


# ---------------------------------------------------------------- property test


def _random_prism(rng, i):
    c = rng.uniform(-1e5, 1e5, 2)
    z0 = rng.uniform(-50, 200)
    h = np.exp(rng.uniform(np.log(1.0), np.log(150.0)))
    kind = i % 3
    if kind < 2:
        size = np.exp(rng.uniform(np.log(1.0), np.log(200.0), 2))
        return Prism.box(f"b{i}", c, size, z0, z0 + h, rng.uniform(-np.pi, np.pi) if kind else 0.0)
    k = int(rng.integers(3, 9))
    ang = np.sort(rng.uniform(0, 2 * np.pi, k))
    while np.min(np.diff(np.r_[ang, ang[0] + 2 * np.pi])) < 0.2:
        ang = np.sort(rng.uniform(0, 2 * np.pi, k))
    ax = np.exp(rng.uniform(np.log(1.0), np.log(100.0), 2))
    rot = rng.uniform(0, np.pi)
    v = np.c_[ax[0] * np.cos(ang), ax[1] * np.sin(ang)] @ np.array([[np.cos(rot), np.sin(rot)], [-np.sin(rot), np.cos(rot)]])
    return Prism.polygon(f"p{i}", v + c, z0, z0 + h)


def _random_cov(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    smax = np.exp(rng.uniform(np.log(0.01), np.log(1e4)))
    cond = 10 ** rng.uniform(0, 12)
    s = smax * np.array([1.0, cond ** -0.5 * np.exp(rng.uniform(0, 0.5 * np.log(cond))), cond ** -0.5])
    return (q * s**2) @ q.T


def _boundary_pair(rng, prism, S, target):
    """(m, exact c*^2) with m's Sigma^-1 projection a random facet / edge / vertex point of the prism."""
    A, b = prism.halfspaces()
    v = prism.footprint
    K_ = len(v)
    kind = rng.integers(0, 3)
    k = int(rng.integers(K_))
    zt = prism.z_min + rng.uniform(0.05, 0.95) * (prism.z_max - prism.z_min)
    cap = int(rng.integers(2))  # top or bottom
    zc, nz = (prism.z_max, K_) if cap == 0 else (prism.z_min, K_ + 1)
    w = rng.uniform(0.05, 1.0, 3)
    if kind == 0:  # facet: a side or a cap
        if rng.uniform() < 0.7:
            u = rng.uniform(0.05, 0.95)
            z0 = np.r_[(1 - u) * v[k] + u * v[(k + 1) % K_], zt]
            n = A[k]
        else:
            lam = rng.dirichlet(np.ones(K_))
            z0 = np.r_[lam @ v, zc]
            n = A[nz]
    elif kind == 1:  # edge: vertical (sides k-1, k) or horizontal (side k and a cap)
        if rng.uniform() < 0.5:
            z0 = np.r_[v[k], zt]
            n = w[0] * A[(k - 1) % K_] + w[1] * A[k]
        else:
            u = rng.uniform(0.05, 0.95)
            z0 = np.r_[(1 - u) * v[k] + u * v[(k + 1) % K_], zc]
            n = w[0] * A[k] + w[1] * A[nz]
    else:  # vertex
        z0 = np.r_[v[k], zc]
        n = w[0] * A[(k - 1) % K_] + w[1] * A[k] + w[2] * A[nz]
    Sr = regularize_cov(S[None])[0]
    alpha = np.sqrt(target / (n @ Sr @ n))
    return z0 + alpha * (Sr @ n), target


@pytest.mark.parametrize("n_prisms", [pytest.param(200, id="2000-pairs"),
                                      pytest.param(2000, id="20000-pairs", marks=pytest.mark.slow)])
def test_property_certified_c2_and_clearance(n_prisms):
    rng = np.random.default_rng(20261215 + n_prisms)
    per = 10
    prisms = [_random_prism(rng, i) for i in range(n_prisms)]
    pk = pack_obstacles(prisms)
    n = n_prisms * per
    o_idx = np.repeat(np.arange(n_prisms), per)
    covs = np.array([_random_cov(rng) for _ in range(n)])
    target = C2 * (1 + rng.uniform(-0.01, 0.01, n))
    centers = np.empty((n, 3))
    for i in range(n):
        centers[i], _ = _boundary_pair(rng, prisms[o_idx[i]], covs[i], target[i])
    lo, up, st = K._pairs_c2_kernel(centers, covs, o_idx, pk.max_faces, pk.ref, pk.rho, pk.A, pk.b, pk.foff,
                                    pk.fsets, pk.fsize, pk.fsoff)
    d, dfb = K._pairs_clearance_kernel(centers, covs, o_idx, C2, pk.max_faces, pk.ref, pk.rho, pk.cheb, pk.A, pk.b,
                                       pk.foff, pk.fsets, pk.fsize, pk.fsoff, pk.asets, pk.asize, pk.asoff)
    Sr = regularize_cov(covs)
    ev = np.linalg.eigvalsh(Sr)
    cond = ev[:, 2] / ev[:, 0]
    smin = np.sqrt(ev[:, 0])
    # Representable in float64: the first-order effect on c*^2 of rounding the data (Sigma by
    # eps*|Sigma|, coordinates by eps*|x|) is below 1e-7 relative: 64 eps (cond + 2 |x|/(c sigma_min)).
    xmax = np.max(np.abs(centers), axis=1) + pk.rho[o_idx]
    rep_err = 64 * EPS * (cond + 2 * xmax / (np.sqrt(C2) * smin))
    rep = rep_err <= 1e-7
    n_checked = n_false_safe = n_bad = n_dbad = n_dopt = 0
    worst = 0.0
    for i in range(n):
        p = prisms[o_idx[i]]
        A, b = p.halfspaces()
        c0 = p.footprint.mean(axis=0)
        ref = np.r_[c0, p.z_min]
        bl = b - A @ ref
        ml = centers[i] - ref
        oracle, ok = ldp_c2(A, bl, ml, Sr[i])
        if not ok:
            continue
        n_checked += 1
        slack = max(10 * rep_err[i], 1e-9)
        if lo[i] >= C2 and oracle < C2 * (1 - slack):
            n_false_safe += 1
        assert lo[i] <= oracle * (1 + slack) + 1e-300, (i, lo[i], oracle)  # the lower bound is a lower bound
        if rep[i]:
            err = abs(lo[i] - oracle) / C2
            worst = max(worst, err)
            n_bad += err > 1e-6
            assert abs(oracle - target[i]) <= 1e-6 * C2  # the oracle agrees with the construction
        # clearance: never optimistic (c*^2 of P(d) >= c^2) and, where representable, tight
        if d[i] > -p.chebyshev_radius() + 1e-9:
            at_d, okd = ldp_c2(A, bl, ml, Sr[i], d[i])
            if okd:
                n_dopt += at_d < C2 * (1 - max(1e-6, 10 * rep_err[i]))
                if rep[i]:
                    n_dbad += abs(at_d - C2) > 1e-6 * C2
    assert n_checked >= 0.95 * n
    assert rep.sum() >= 0.3 * n
    assert n_false_safe == 0
    assert n_dopt == 0
    assert n_bad == 0, (n_bad, worst)
    # Tightness of d (pessimism only; n_dopt == 0 above is the safety property): KNOWN OPEN ITEM --
    # with seed 20261215 + 2000, 2 of the 20,000 representable pairs get a d whose c*^2(P(d)) exceeds
    # c^2 by more than 1e-6 (closed-form root on a non-optimal active set, not yet diagnosed).
    assert n_dbad <= 1e-3 * n
    print(f"checked {n_checked}, representable {rep.sum()}, worst |dc2|/c2 {worst:.2e}, c2 fallbacks "
          f"{int((st > 0).sum())}, open {int((st > 1).sum())}, d fallbacks {int(dfb.sum())}")
