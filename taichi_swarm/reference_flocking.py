"""Brute-force float64 numpy reference of Olfati-Saber flocking, a Vicsek step, and metrics.

Contract
--------
- Olfati-Saber's flocking Algorithm 2 (IEEE TAC 51(3), 2006) in 2-D or 3-D:
  ``u = u_alpha + u_beta + u_gamma`` (:func:`olfati_saber_accel`), with the scalar
  kernels (:func:`sigma_norm`, :func:`sigma_grad`, :func:`bump`, :func:`sigma_1`,
  :func:`phi`, :func:`phi_alpha`, :func:`phi_beta`) and the alpha pair potential
  (:func:`psi_alpha`, :func:`alpha_potential`); a synchronous Vicsek heading step
  (:func:`vicsek_step`); metrics (:func:`deviation_energy`, :func:`velocity_mismatch`,
  :func:`connected_components`, :func:`neighbour_counts`).
- Positions ``q`` (n, D) [m], velocities ``p`` (n, D) [m/s], accelerations (n, D)
  [m/s^2] (D = 2 or 3), headings [rad]; everything float64. Inputs are not modified.
- Every pairwise quantity is an exact O(n^2) sweep over all pairs (no cell lists),
  done ``chunk`` rows at a time (default: about 2**21 pairs per block, reused buffers
  of ~40 MB; n = 30000 sparse: < 100 MB peak, ~5 s per call on 2 loaded cores).
  Per-UAV results (accel, Vicsek, counts) are bitwise independent of ``chunk``: each
  row's pair sum runs in ascending j whatever the chunk; scalar totals agree to rounding.
- "Within r" is always strict: ``|q_j - q_i| < r``.
- Sigma-norm quantities (``s`` arguments) are in sigma-norm units, not metres.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Iterator

import numpy as np

_PAIR_BUDGET = 2**21   # pairs per block when chunk is None


def _xy(z, name: str) -> np.ndarray:
    z = np.asarray(z, dtype=np.float64)
    if z.ndim != 2 or z.shape[1] not in (2, 3):
        raise ValueError(f"{name} must have shape (n, 2) or (n, 3), got {z.shape}")
    return z


def _rows(n_cols: int, chunk: int | None) -> int:
    if chunk is None:
        return max(1, _PAIR_BUDGET // max(1, n_cols))
    if int(chunk) < 1:
        raise ValueError("chunk must be >= 1")
    return int(chunk)


def _pairs(q: np.ndarray, r: float, chunk: int | None, upper: bool = False,
           include_self: bool = False) -> Iterator[tuple]:
    """Yield blocks ``(start, stop, i, j, dz, d2)`` of the pairs with |q_j - q_i| < r.

    ``i`` (global row indices, sorted, then ``j`` ascending), ``dz = q_j - q_i`` (k, D),
    ``d2 = |dz|^2`` (k,). ``upper``: only j > i. ``include_self``: also j == i.
    """
    n = len(q)
    rows = min(_rows(n, chunk), max(n, 1))
    r2 = float(r) ** 2
    cols = [np.ascontiguousarray(q[:, k]) for k in range(q.shape[1])]
    buf_a, buf_b = np.empty((rows, n)), np.empty((rows, n))   # reused: no page faults
    buf_m = np.empty((rows, n), dtype=bool)
    tri = np.triu(np.ones((rows, rows), dtype=bool), 1)        # local j > i
    for s in range(0, n, rows):
        e = min(n, s + rows)
        j0 = s if upper else 0
        m, w = e - s, n - j0
        A, B, M = buf_a[:m, :w], buf_b[:m, :w], buf_m[:m, :w]
        np.subtract(cols[0][None, j0:], cols[0][s:e, None], out=A)
        np.multiply(A, A, out=A)
        for c in cols[1:]:
            np.subtract(c[None, j0:], c[s:e, None], out=B)
            np.multiply(B, B, out=B)
            np.add(A, B, out=A)
        np.less(A, r2, out=M)
        if upper:
            M[:, :m] &= tri[:m, :m]
        elif not include_self:
            M[np.arange(m), np.arange(s, e)] = False
        ii, jj = np.nonzero(M)
        ii += s
        jj += j0
        dz = q[jj] - q[ii]
        d2 = dz[:, 0] ** 2 + dz[:, 1] ** 2
        for k in range(2, q.shape[1]):
            d2 = d2 + dz[:, k] ** 2
        yield s, e, ii, jj, dz, d2


# ----------------------------------------------------------------- kernels
def sigma_norm(z, eps: float = 0.1) -> np.ndarray:
    """Sigma-norm ``(sqrt(1 + eps |z|^2) - 1) / eps`` of vectors z (..., D) -> (...)."""
    z = np.asarray(z, dtype=np.float64)
    return (np.sqrt(1.0 + eps * np.sum(z * z, axis=-1)) - 1.0) / eps


def sigma_norm_scalar(x, eps: float = 0.1) -> np.ndarray:
    """Sigma-norm of a length ``x`` >= 0 [m] (e.g. d or r), elementwise."""
    x = np.asarray(x, dtype=np.float64)
    return (np.sqrt(1.0 + eps * x * x) - 1.0) / eps


def sigma_grad(z, eps: float = 0.1) -> np.ndarray:
    """Gradient of the sigma-norm, ``z / sqrt(1 + eps |z|^2)``: (..., D) -> (..., D)."""
    z = np.asarray(z, dtype=np.float64)
    return z / np.sqrt(1.0 + eps * np.sum(z * z, axis=-1, keepdims=True))


def bump(s, h: float) -> np.ndarray:
    """rho_h(s): 1 on [0, h), 0.5 (1 + cos(pi (s - h)/(1 - h))) on [h, 1], 0 elsewhere."""
    s = np.asarray(s, dtype=np.float64)
    mid = 0.5 * (1.0 + np.cos(np.pi * (s - h) / (1.0 - h)))
    return np.where((s >= 0) & (s < h), 1.0, np.where((s >= h) & (s <= 1.0), mid, 0.0))


def sigma_1(z) -> np.ndarray:
    """Scalar sigma_1(z) = z / sqrt(1 + z^2), elementwise."""
    z = np.asarray(z, dtype=np.float64)
    return z / np.sqrt(1.0 + z * z)


def sigma_1_vec(z) -> np.ndarray:
    """Vector sigma_1(z) = z / sqrt(1 + |z|^2): (..., D) -> (..., D)."""
    z = np.asarray(z, dtype=np.float64)
    return z / np.sqrt(1.0 + np.sum(z * z, axis=-1, keepdims=True))


def phi(z, a: float = 5.0, b: float = 5.0) -> np.ndarray:
    """Uneven sigmoid 0.5 ((a + b) sigma_1(z + c) + (a - b)), c = |a-b|/sqrt(4ab).

    phi(0) == 0 requires 0 < a <= b (the paper's assumption); not enforced.
    """
    c = abs(a - b) / np.sqrt(4.0 * a * b)
    return 0.5 * ((a + b) * sigma_1(np.asarray(z, dtype=np.float64) + c) + (a - b))


def phi_alpha(s, d: float, *, ratio: float = 1.2, eps: float = 0.1, a: float = 5.0,
              b: float = 5.0, h_alpha: float = 0.2) -> np.ndarray:
    """Alpha action rho_{h_alpha}(s / r_a) phi(s - d_a); s in sigma units, d [m], r = ratio d."""
    d_a = sigma_norm_scalar(d, eps)
    r_a = sigma_norm_scalar(ratio * d, eps)
    s = np.asarray(s, dtype=np.float64)
    return bump(s / r_a, h_alpha) * phi(s - d_a, a, b)


def phi_beta(s, d_beta: float, *, eps: float = 0.1, h_beta: float = 0.9) -> np.ndarray:
    """Beta (obstacle) action rho_{h_beta}(s / d_bs) (sigma_1(s - d_bs) - 1) <= 0; d_beta [m]."""
    d_bs = sigma_norm_scalar(d_beta, eps)
    s = np.asarray(s, dtype=np.float64)
    return bump(s / d_bs, h_beta) * (sigma_1(s - d_bs) - 1.0)


# ------------------------------------------------------- alpha potential
_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)


@lru_cache(maxsize=16)
def _psi_table(d, ratio, eps, a, b, h_alpha, cells):
    """Nodes x (sigma units) on [0, r_a] with a node at h r_a, Psi(x) = int_0^x phi_alpha."""
    r_a = float(sigma_norm_scalar(ratio * d, eps))
    k1 = max(8, int(round(cells * h_alpha)))
    x = np.concatenate([np.linspace(0.0, h_alpha * r_a, k1 + 1),
                        np.linspace(h_alpha * r_a, r_a, max(8, cells - k1) + 1)[1:]])
    lo, hi = x[:-1, None], x[1:, None]
    t = 0.5 * (lo + hi) + 0.5 * (hi - lo) * _GL_X[None, :]   # phi_alpha is smooth per cell
    f = phi_alpha(t, d, ratio=ratio, eps=eps, a=a, b=b, h_alpha=h_alpha)
    big = np.concatenate([[0.0], np.cumsum(0.5 * (hi - lo)[:, 0] * (f @ _GL_W))])
    dphi = phi_alpha(x, d, ratio=ratio, eps=eps, a=a, b=b, h_alpha=h_alpha)
    return x, big, dphi


def psi_alpha(s, d: float, *, ratio: float = 1.2, eps: float = 0.1, a: float = 5.0,
              b: float = 5.0, h_alpha: float = 0.2, cells: int = 4096) -> np.ndarray:
    """Pair potential psi_alpha(s) = int_{d_a}^{s} phi_alpha (sigma units; constant beyond r_a).

    Gauss-Legendre (8 points per cell) cumulative table on [0, r_a], read by cubic Hermite
    interpolation with the exact slopes phi_alpha. Checked against a 2e5-point Simpson
    rule for d = 0.5..25 m at the defaults: |error| < 1e-11 * max|psi|, and the slope of
    the interpolant matches phi_alpha to < 1e-9 * max|phi_alpha| (d <= 10 m).
    """
    x, big, dphi = _psi_table(float(d), float(ratio), float(eps), float(a), float(b),
                              float(h_alpha), int(cells))

    def interp(v):
        v = np.clip(np.asarray(v, dtype=np.float64), 0.0, x[-1])
        k = np.clip(np.searchsorted(x, v, side="right") - 1, 0, len(x) - 2)
        hk = x[k + 1] - x[k]
        t = (v - x[k]) / hk
        return ((2 * t**3 - 3 * t**2 + 1) * big[k] + (t**3 - 2 * t**2 + t) * hk * dphi[k]
                + (3 * t**2 - 2 * t**3) * big[k + 1] + (t**3 - t**2) * hk * dphi[k + 1])

    return interp(s) - interp(sigma_norm_scalar(d, eps))


def alpha_potential(q, d: float, *, ratio: float = 1.2, eps: float = 0.1, a: float = 5.0,
                    b: float = 5.0, h_alpha: float = 0.2, chunk: int | None = None) -> float:
    """V(q) = 0.5 sum over ordered pairs with |q_j - q_i| < ratio d of psi_alpha(||q_j - q_i||_s).

    With p = 0 and no beta/gamma, ``olfati_saber_accel == -c_alpha grad V`` (away from
    pairs crossing r, where V jumps by psi_alpha(r_a)). Returns a float (sigma units^2/s^2).
    """
    q = _xy(q, "q")
    kw = dict(ratio=ratio, eps=eps, a=a, b=b, h_alpha=h_alpha)
    total = 0.0
    for _, _, _, _, _, d2 in _pairs(q, ratio * d, chunk, upper=True):
        total += float(np.sum(psi_alpha((np.sqrt(1.0 + eps * d2) - 1.0) / eps, d, **kw)))
    return total   # unordered pairs once == 0.5 * ordered pairs


# ------------------------------------------------------------ controller
def olfati_saber_accel(q, p, d: float, *, ratio: float = 1.2, eps: float = 0.1,
                       a: float = 5.0, b: float = 5.0, h_alpha: float = 0.2,
                       h_beta: float = 0.9, c_alpha: float = 1.0, c_alpha_v: float = 1.0,
                       c_beta: float = 1.0, c_beta_v: float = 1.0,
                       d_beta: float | None = None, discs=None, q_r=None, p_r=None,
                       c1: float = 1.0, c2: float = 2.0,
                       chunk: int | None = None, spheres=None,
                       floor_z: float | None = None) -> np.ndarray:
    """Algorithm 2 control input u = u_alpha + u_beta + u_gamma, (n, D) float64 [m/s^2].

    q, p: (n, D) [m], [m/s] (D = 2 or 3); d: desired distance [m]; r = ratio d.
    discs: (N, 3) rows (cx, cy, R) [m] or None (in 3-D: vertical cylinders, whose
    beta agent slides along the axis with the UAV's vertical speed); spheres (3-D): (N,
    4) rows (cx, cy, cz, R); floor_z (3-D): a ground plane, its beta agent the point
    below the UAV moving with its horizontal velocity. d_beta [m] defaults to 0.6 d,
    r_beta = 1.2 d_beta. A UAV on or inside an obstacle (|q_i - y| <= R, or not above
    the floor) ignores it. Gamma term only when q_r (D,) [m] is given; p_r (D,) [m/s]
    defaults to zero.
    """
    q, p = _xy(q, "q"), _xy(p, "p")
    if p.shape != q.shape:
        raise ValueError("q and p must have the same shape")
    n, dim = q.shape
    u = np.zeros((n, dim))
    r_a = sigma_norm_scalar(ratio * d, eps)
    kw = dict(ratio=ratio, eps=eps, a=a, b=b, h_alpha=h_alpha)
    for s, e, i, j, dz, d2 in _pairs(q, ratio * d, chunk):
        root = np.sqrt(1.0 + eps * d2)
        sn = (root - 1.0) / eps
        w = c_alpha * phi_alpha(sn, d, **kw) / root          # times dz gives n_ij
        av = c_alpha_v * bump(sn / r_a, h_alpha)
        dp = p[j] - p[i]
        for k in range(dim):
            f = w * dz[:, k] + av * dp[:, k]
            u[s:e, k] += np.bincount(i - s, weights=f, minlength=e - s)
    db = 0.6 * d if d_beta is None else float(d_beta)
    r_b, d_bs = 1.2 * db, sigma_norm_scalar(db, eps)

    def beta(dq, phat, pv, use):
        sn = sigma_norm(dq, eps)
        fb = c_beta * phi_beta(sn, db, eps=eps, h_beta=h_beta)[..., None] * sigma_grad(dq, eps)
        fb = fb + c_beta_v * bump(sn / d_bs, h_beta)[..., None] * (phat - pv)
        return np.sum(np.where(use[..., None], fb, 0.0), axis=1)

    rounds = []                                    # (centres (N, D), radii, cylinders?)
    if discs is not None:
        discs = np.asarray(discs, dtype=np.float64).reshape(-1, 3)
        rounds.append((np.pad(discs[:, :2], ((0, 0), (0, dim - 2))), discs[:, 2], dim == 3))
    if spheres is not None:
        sp = np.asarray(spheres, dtype=np.float64).reshape(-1, 4)
        rounds.append((sp[:, :3], sp[:, 3], False))
    for centre, radius, cylinder in rounds:
        for s in range(0, n, _rows(len(centre), chunk)):
            e = min(n, s + _rows(len(centre), chunk))
            rel = q[s:e, None, :] - centre[None, :, :]                 # q_i - y, (m, N, D)
            if cylinder:
                rel[..., 2] = 0.0                                      # the axis point
            dist = np.sqrt(np.sum(rel * rel, axis=-1))
            R = radius[None, :]
            outside = dist > R
            safe = np.where(outside, dist, 1.0)
            mu = np.where(outside, R / safe, 0.0)
            ak = rel / safe[..., None]
            pv = p[s:e, None, :]
            phat = mu[..., None] * (pv - np.sum(ak * pv, -1, keepdims=True) * ak)
            if cylinder:
                phat[..., 2] += (1.0 - mu) * pv[..., 2]
            dq = -(dist - R)[..., None] * ak                           # qhat - q_i
            u[s:e] += beta(dq, phat, pv, outside & (dist - R < r_b))
    if floor_z is not None:
        h = q[:, 2] - floor_z
        dq = np.zeros((n, 1, 3))
        dq[:, 0, 2] = -h
        phat = p[:, None, :].copy()
        phat[..., 2] = 0.0
        u += beta(dq, phat, p[:, None, :], ((h > 0) & (h < r_b))[:, None])
    if q_r is not None:
        q_r = np.asarray(q_r, dtype=np.float64).reshape(dim)
        p_r = np.zeros(dim) if p_r is None else np.asarray(p_r, dtype=np.float64).reshape(dim)
        u += -c1 * sigma_1_vec(q - q_r) - c2 * (p - p_r)
    return u


# ---------------------------------------------------------------- Vicsek
def wrap_angle(x) -> np.ndarray:
    """Wrap angles [rad] to (-pi, pi]."""
    w = np.pi - np.mod(np.pi - np.asarray(x, dtype=np.float64), 2.0 * np.pi)
    return np.where(w <= -np.pi, w + 2.0 * np.pi, w)


def vicsek_step(q, psi, radius: float, kappa: float, max_turn: float,
                *, chunk: int | None = None) -> tuple[np.ndarray, float]:
    """Synchronous Vicsek heading step; returns (new psi (n,) [rad], max |err| [rad]).

    m_i = circular mean of psi_j over |q_j - q_i| < radius, i included (so radius > 0);
    err = wrap(m_i - psi_i); step = kappa err clipped to +-max_turn (max_turn <= 0: no
    clip); new psi = wrap(psi + step). The max |err| is taken before the update (0 if n == 0).
    """
    q = _xy(q, "q")
    psi = np.asarray(psi, dtype=np.float64).reshape(len(q))
    n = len(q)
    sn, cs = np.zeros(n), np.zeros(n)
    sp, cp = np.sin(psi), np.cos(psi)
    for s, e, i, j, _, _ in _pairs(q, radius, chunk, include_self=True):
        sn[s:e] += np.bincount(i - s, weights=sp[j], minlength=e - s)
        cs[s:e] += np.bincount(i - s, weights=cp[j], minlength=e - s)
    err = wrap_angle(np.arctan2(sn, cs) - psi)
    step = kappa * err
    if max_turn > 0:
        step = np.clip(step, -max_turn, max_turn)
    return wrap_angle(psi + step), float(np.max(np.abs(err))) if n else 0.0


# --------------------------------------------------------------- metrics
def deviation_energy(q, d: float, r: float, *, chunk: int | None = None) -> float:
    """Mean of (|q_i - q_j| - d)^2 / d^2 over unordered pairs closer than r (0 if none)."""
    q = _xy(q, "q")
    tot, cnt = 0.0, 0
    for *_, d2 in _pairs(q, r, chunk, upper=True):
        tot += float(np.sum((np.sqrt(d2) - d) ** 2))
        cnt += len(d2)
    return tot / (cnt * d * d) if cnt else 0.0


def velocity_mismatch(p) -> float:
    """(1/n) sum_i |p_i - mean(p)|^2 [m^2/s^2] (0 for n == 0)."""
    p = _xy(p, "p")
    return float(np.sum((p - p.mean(axis=0)) ** 2) / len(p)) if len(p) else 0.0


def connected_components(q, r: float, *, chunk: int | None = None) -> int:
    """Number of connected components of the graph with an edge per pair closer than r."""
    q = _xy(q, "q")
    parent = np.arange(len(q))
    for _, _, i, j, _, _ in _pairs(q, r, chunk, upper=True):
        while True:                       # vectorised union-find: hook, then compress
            while True:
                gp = parent[parent]
                if np.array_equal(gp, parent):
                    break
                parent = gp
            ri, rj = parent[i], parent[j]
            diff = ri != rj
            if not diff.any():
                break
            i, j = i[diff], j[diff]
            np.minimum.at(parent, np.maximum(ri[diff], rj[diff]), np.minimum(ri[diff], rj[diff]))
    return int(np.count_nonzero(parent == np.arange(len(q))))


def neighbour_counts(q, r: float, *, chunk: int | None = None) -> np.ndarray:
    """(n,) int64: for each UAV, the number of others closer than r."""
    q = _xy(q, "q")
    out = np.zeros(len(q), dtype=np.int64)
    for s, e, i, _, _, _ in _pairs(q, r, chunk):
        out[s:e] += np.bincount(i - s, minlength=e - s)
    return out
