"""Tests of the pure-numpy Olfati-Saber / Vicsek / metrics reference (taichi_swarm.reference_flocking)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from taichi_swarm import reference_flocking as rf

D = 7.0                       # desired distance [m]
D_A = float(rf.sigma_norm_scalar(D))
R_A = float(rf.sigma_norm_scalar(1.2 * D))


def lattice(rows: int, cols: int, spacing: float) -> np.ndarray:
    """Regular triangular lattice, nearest neighbours exactly `spacing` apart."""
    pts = [((c + 0.5 * (r % 2)) * spacing, r * spacing * math.sqrt(3) / 2)
           for r in range(rows) for c in range(cols)]
    return np.array(pts, dtype=np.float64)


def scattered(n: int, side: float, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0.0, side, (n, 2))


# ------------------------------------------------------------------ kernels
def test_bump_plateau_support_and_continuity():
    h = 0.2
    assert np.all(rf.bump(np.linspace(0, h, 50, endpoint=False), h) == 1.0)
    assert np.all(rf.bump(np.array([1.0 + 1e-9, 1.5, 10.0, -0.1]), h) == 0.0)
    tiny = 1e-9
    assert rf.bump(h - tiny, h) == pytest.approx(rf.bump(h + tiny, h), abs=1e-12)
    assert rf.bump(1.0 - tiny, h) == pytest.approx(0.0, abs=1e-12)
    assert rf.bump(1.0, h) == pytest.approx(0.0, abs=1e-15)
    mid = rf.bump(np.linspace(h, 1.0, 101), h)
    assert np.all(np.diff(mid) <= 0) and 0.0 < rf.bump(0.6, h) < 1.0


def test_sigma_norm_and_gradient():
    z = np.random.default_rng(0).normal(size=(20, 2)) * 5
    eps = 0.1
    expected = (np.sqrt(1 + eps * np.sum(z * z, 1)) - 1) / eps
    np.testing.assert_allclose(rf.sigma_norm(z, eps), expected, rtol=1e-14)
    h = 1e-6
    for k in range(2):
        dz = np.zeros(2)
        dz[k] = h
        fd = (rf.sigma_norm(z + dz, eps) - rf.sigma_norm(z - dz, eps)) / (2 * h)
        np.testing.assert_allclose(rf.sigma_grad(z, eps)[:, k], fd, rtol=1e-7, atol=1e-9)


def test_phi_alpha_signs_and_support():
    assert rf.phi_alpha(D_A, D) == pytest.approx(0.0, abs=1e-14)
    below = rf.phi_alpha(np.linspace(0.01, D_A - 1e-3, 200), D)
    between = rf.phi_alpha(np.linspace(D_A + 1e-3, R_A - 1e-3, 200), D)
    beyond = rf.phi_alpha(np.linspace(R_A, 3 * R_A, 200), D)
    assert np.all(below < 0), "repulsive below d"
    assert np.all(between > 0), "attractive between d and r"
    assert np.all(beyond == 0.0)


def test_phi_zero_at_zero_and_beta_action_repulsive():
    for a, b in [(5, 5), (1, 5), (2, 3)]:
        assert rf.phi(0.0, a, b) == pytest.approx(0.0, abs=1e-14)
    d_bs = float(rf.sigma_norm_scalar(0.6 * D))
    assert np.all(rf.phi_beta(np.linspace(0, d_bs * 0.999, 100), 0.6 * D) < 0)
    assert np.all(rf.phi_beta(np.linspace(d_bs * 1.001, 5 * d_bs, 100), 0.6 * D) == 0)


# ---------------------------------------------------------- alpha / gradient
def test_alpha_force_antisymmetric():
    q = scattered(60, 40.0, 1)
    u0 = rf.olfati_saber_accel(q, np.zeros_like(q), D)
    assert np.abs(u0).max() > 0.1
    np.testing.assert_allclose(u0.sum(0), 0.0, atol=1e-10)
    p = np.random.default_rng(2).normal(size=q.shape)
    np.testing.assert_allclose(rf.olfati_saber_accel(q, p, D).sum(0), 0.0, atol=1e-10)


def test_alpha_force_is_minus_potential_gradient():
    rng = np.random.default_rng(3)
    r = 1.2 * D
    for _ in range(100):   # six UAVs, several interacting pairs, none near the range edge
        q = rng.uniform(0.0, 12.0, (6, 2))
        dist = np.linalg.norm(q[:, None] - q[None], axis=-1)[np.triu_indices(6, 1)]
        if np.min(np.abs(dist - r)) > 0.05 and np.sum(dist < r) >= 5 and dist.min() > 1:
            break
    else:
        pytest.fail("no configuration found")
    u = rf.olfati_saber_accel(q, np.zeros_like(q), D)
    h = 1e-5
    grad = np.zeros_like(q)
    for i in range(6):
        for k in range(2):
            qp, qm = q.copy(), q.copy()
            qp[i, k] += h
            qm[i, k] -= h
            grad[i, k] = (rf.alpha_potential(qp, D) - rf.alpha_potential(qm, D)) / (2 * h)
    rel = np.linalg.norm(u + grad) / np.linalg.norm(u)
    assert rel < 1e-5, rel


def naive_accel(q, p, d, discs, q_r, p_r, c1, c2):
    """Per-pair python loops straight from the formulas (defaults eps=0.1, a=b=5, ...)."""
    eps, r, db = 0.1, 1.2 * d, 0.6 * d
    sn = lambda x: (math.sqrt(1 + eps * x) - 1) / eps          # argument: squared length
    d_a, r_a, d_bs = sn(d * d), sn(r * r), sn(db * db)
    u = np.zeros_like(q)
    for i in range(len(q)):
        for j in range(len(q)):
            z = q[j] - q[i]
            if j == i or z @ z >= r * r:
                continue
            s = sn(z @ z)
            nij = z / math.sqrt(1 + eps * (z @ z))
            u[i] += float(rf.bump(s / r_a, 0.2)) * 5 * rf.sigma_1(s - d_a) * nij
            u[i] += float(rf.bump(s / r_a, 0.2)) * (p[j] - p[i])
        for cx, cy, R in discs:
            y = np.array([cx, cy])
            dist = np.linalg.norm(q[i] - y)
            if dist <= R:
                continue
            mu, ak = R / dist, (q[i] - y) / dist
            qh = mu * q[i] + (1 - mu) * y
            ph = mu * (np.eye(2) - np.outer(ak, ak)) @ p[i]
            z = qh - q[i]
            if np.linalg.norm(z) >= 1.2 * db:
                continue
            s = sn(z @ z)
            rho = float(rf.bump(s / d_bs, 0.9))
            u[i] += rho * (rf.sigma_1(s - d_bs) - 1) * z / math.sqrt(1 + eps * (z @ z))
            u[i] += rho * (ph - p[i])
        zr = q[i] - q_r
        u[i] += -c1 * zr / math.sqrt(1 + zr @ zr) - c2 * (p[i] - p_r)
    return u


def test_accel_matches_naive_loops():
    rng = np.random.default_rng(4)
    q = rng.uniform(0, 30, (25, 2))
    p = rng.normal(size=(25, 2))
    discs = np.array([[10.0, 10.0, 3.0], [22.0, 18.0, 2.0]])
    q_r, p_r = np.array([15.0, 5.0]), np.array([0.5, -0.2])
    got = rf.olfati_saber_accel(q, p, D, discs=discs, q_r=q_r, p_r=p_r, c1=0.7, c2=1.3)
    np.testing.assert_allclose(got, naive_accel(q, p, D, discs, q_r, p_r, 0.7, 1.3),
                               rtol=1e-12, atol=1e-12)


# ------------------------------------------------------------- beta / gamma
def test_beta_pushes_away_from_disc():
    y, R = np.array([3.0, -2.0]), 2.0
    db = 0.6 * D
    direction = np.array([0.6, 0.8])
    q = (y + (R + 0.5 * db) * direction)[None, :]
    u = rf.olfati_saber_accel(q, np.zeros_like(q), D, discs=[[*y, R]])
    assert u[0] @ direction > 0.1
    assert abs(u[0, 0] * direction[1] - u[0, 1] * direction[0]) < 1e-12   # radial
    far = (y + (R + 1.3 * db) * direction)[None, :]
    assert np.all(rf.olfati_saber_accel(far, np.zeros_like(far), D, discs=[[*y, R]]) == 0)


def test_gamma_pulls_toward_reference():
    q = np.array([[0.0, 0.0], [20.0, -3.0]])
    q_r = np.array([10.0, 5.0])
    u = rf.olfati_saber_accel(q, np.zeros_like(q), D, q_r=q_r)   # too far apart to interact
    for i in range(2):
        to_ref = q_r - q[i]
        assert u[i] @ to_ref / (np.linalg.norm(u[i]) * np.linalg.norm(to_ref)) > 1 - 1e-12
    at = rf.olfati_saber_accel(q_r[None, :], np.ones((1, 2)), D, q_r=q_r, p_r=np.ones(2))
    np.testing.assert_allclose(at, 0.0, atol=1e-15)


# ------------------------------------------------------------------ metrics
def test_lattice_deviation_energy_and_components():
    q = lattice(7, 7, D)
    r = 1.2 * D
    assert rf.deviation_energy(q, D, r) == pytest.approx(0.0, abs=1e-20)
    assert rf.connected_components(q, r) == 1
    counts = rf.neighbour_counts(q, r)
    assert counts.dtype == np.int64 and counts.max() == 6 and counts.min() == 2
    split = q.copy()
    split[q[:, 0] > 3.2 * D] += np.array([1000.0, 0.0])
    assert rf.connected_components(split, r) == 2
    assert rf.deviation_energy(q * 1.1, D, r) == pytest.approx(0.01, rel=1e-9)


def test_components_of_isolated_points_and_chain():
    assert rf.connected_components(np.arange(10.0)[:, None] * [5.0, 0.0], 1.0) == 10
    chain = np.arange(50.0)[::-1, None] * [1.0, 0.0]          # long path, reversed order
    assert rf.connected_components(chain, 1.01, chunk=3) == 1
    assert rf.deviation_energy(np.zeros((0, 2)), 1.0, 1.0) == 0.0


def test_velocity_mismatch():
    p = np.tile([[1.5, -2.0]], (30, 1))
    assert rf.velocity_mismatch(p) == pytest.approx(0.0, abs=1e-28)
    assert rf.velocity_mismatch(np.array([[1.0, 0.0], [-1.0, 0.0]])) == pytest.approx(1.0)


# ------------------------------------------------------------------- Vicsek
def two_groups():
    rng = np.random.default_rng(5)
    qa = rng.uniform(0, 3, (8, 2))
    qb = rng.uniform(0, 3, (8, 2)) + [500.0, 0.0]
    ma, mb = 0.4, -2.5
    dev = np.array([0.1, 0.3, 0.5, 0.9])
    pa = ma + np.concatenate([dev, -dev])     # symmetric about the group mean
    pb = mb + np.concatenate([dev, -dev])
    return np.vstack([qa, qb]), np.concatenate([pa, pb]), ma, mb


def circ_mean(x):
    return math.atan2(np.sin(x).sum(), np.cos(x).sum())


def test_vicsek_groups_keep_their_means_and_do_not_mix():
    q, psi, ma, mb = two_groups()
    new, err = rf.vicsek_step(q, psi, radius=10.0, kappa=0.3, max_turn=0.0)
    assert err == pytest.approx(0.9)
    assert circ_mean(new[:8]) == pytest.approx(ma, abs=1e-12)
    assert circ_mean(new[8:]) == pytest.approx(mb, abs=1e-12)
    np.testing.assert_allclose(new[:8] - ma, 0.7 * (psi[:8] - ma), atol=1e-12)
    full, _ = rf.vicsek_step(q, psi, radius=10.0, kappa=1.0, max_turn=-1.0)
    np.testing.assert_allclose(full, np.r_[[ma] * 8, [mb] * 8], atol=1e-12)
    other = psi.copy()
    other[8:] += np.random.default_rng(6).normal(size=8)
    np.testing.assert_array_equal(rf.vicsek_step(q, other, 10.0, 0.3, 0.0)[0][:8], new[:8])


def test_vicsek_wraps_and_clips():
    q = np.array([[0.0, 0.0], [1.0, 0.0]])
    psi = np.array([math.pi - 0.1, -math.pi + 0.1])       # mean is pi, not 0
    new, err = rf.vicsek_step(q, psi, radius=5.0, kappa=1.0, max_turn=0.0)
    assert err == pytest.approx(0.1)
    np.testing.assert_allclose(np.abs(new), math.pi, atol=1e-12)
    assert np.all((new > -math.pi) & (new <= math.pi))
    clipped, _ = rf.vicsek_step(q, np.array([0.0, 2.0]), 5.0, 1.0, 0.25)
    np.testing.assert_allclose(clipped, [0.25, 1.75], atol=1e-12)
    alone, _ = rf.vicsek_step(q, np.array([0.0, 2.0]), 0.5, 1.0, 0.0)
    np.testing.assert_allclose(alone, [0.0, 2.0], atol=1e-15)


# ----------------------------------------------------------------- chunking
def test_chunked_equals_unchunked_n2000():
    n = 2000
    rng = np.random.default_rng(7)
    q = rng.uniform(0, 200, (n, 2))
    p = rng.normal(size=(n, 2))
    psi = rng.uniform(-math.pi, math.pi, n)
    discs = np.array([[50.0, 50.0, 5.0], [150.0, 120.0, 8.0]])
    kw = dict(discs=discs, q_r=np.array([100.0, 100.0]))
    full = rf.olfati_saber_accel(q, p, D, chunk=n, **kw)
    small = rf.olfati_saber_accel(q, p, D, chunk=7, **kw)
    assert np.abs(full).max() > 0.1
    np.testing.assert_allclose(small, full, rtol=1e-13, atol=1e-13)
    np.testing.assert_array_equal(rf.neighbour_counts(q, 8.4, chunk=7),
                                  rf.neighbour_counts(q, 8.4, chunk=n))
    assert rf.neighbour_counts(q, 8.4).sum() > n
    assert rf.connected_components(q, 8.4, chunk=7) == rf.connected_components(q, 8.4, chunk=n)
    assert rf.deviation_energy(q, D, 8.4, chunk=7) == pytest.approx(
        rf.deviation_energy(q, D, 8.4, chunk=n), rel=1e-12)
    assert rf.alpha_potential(q, D, chunk=7) == pytest.approx(
        rf.alpha_potential(q, D, chunk=n), rel=1e-12)
    a, ea = rf.vicsek_step(q, psi, 8.4, 0.5, 0.3, chunk=7)
    b, eb = rf.vicsek_step(q, psi, 8.4, 0.5, 0.3, chunk=n)
    np.testing.assert_allclose(a, b, atol=1e-13)
    assert ea == pytest.approx(eb, abs=1e-13)


def test_bad_shapes_rejected():
    with pytest.raises(ValueError):
        rf.olfati_saber_accel(np.zeros((3, 4)), np.zeros((3, 4)), D)
    with pytest.raises(ValueError):
        rf.neighbour_counts(np.zeros((3, 2)), 1.0, chunk=0)


def test_within_is_strict_and_wrap_range():
    q = np.array([[0.0, 0.0], [3.0, 4.0]])                 # exactly 5 m apart
    np.testing.assert_array_equal(rf.neighbour_counts(q, 5.0), [0, 0])
    np.testing.assert_array_equal(rf.neighbour_counts(q, 5.0 + 1e-9), [1, 1])
    assert rf.connected_components(q, 5.0) == 2
    assert np.all(rf.olfati_saber_accel(q, np.ones_like(q) * [[1], [-1]], 5.0 / 1.2) == 0)
    x = np.array([-math.pi, math.pi, 3 * math.pi, -3 * math.pi, 0.0, 7.0, -7.0])
    w = rf.wrap_angle(x)
    assert np.all((w > -math.pi) & (w <= math.pi))
    np.testing.assert_allclose(np.cos(w), np.cos(x), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(x), atol=1e-12)
