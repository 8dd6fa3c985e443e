"""kernels/collision.py: UAV-UAV avoidance within r0, the static discs, coincident UAVs
and the fixed-point sums, against float64 brute force."""

import math

import numpy as np
import pytest

from taichi_swarm import reference as ref

from conftest import make_sim, scatter, slots
from test_forces import check_forces


@pytest.mark.parametrize("law", ["paper", "continuous"])
def test_tight_cluster_has_obstacle_forces(backend, law):
    # many non-siblings within r0 of each other: the obstacle term dominates
    x = scatter(60, 3.0, seed=4)
    sim = make_sim(x, model__collision=law)
    try:
        check_forces(sim)
        m = sim.cfg.model
        obs = ref.obstacle_repulsion(sim.topology, slots(sim, sim.fields.swarm.x), m.eta,
                                     m.r0, m.d_clamp, law=law)
        assert np.abs(obs).max() > 10.0            # the case really exercises the grid
    finally:
        sim.release()


@pytest.mark.parametrize("law", ["paper", "continuous"])
def test_static_discs(backend, law):
    discs = [[5.0, 5.0, 2.0], [12.0, 3.0, 1.0]]
    x = scatter(40, 15.0, seed=8)
    sim = make_sim(x, obstacles__discs=discs, model__collision=law)
    try:
        check_forces(sim, np.array(discs))
    finally:
        sim.release()


def test_coincident_uavs_give_finite_antisymmetric_forces(backend):
    x = scatter(30, 8.0, seed=2)
    x[5:9] = x[5]                    # four UAVs on one spot
    x[20] = x[21]
    sim = make_sim(x)
    try:
        check_forces(sim)
        f = slots(sim, sim.fields.swarm.f)
        assert np.all(np.isfinite(f))
        sim.integrate()
        st = sim.state()
        assert np.all(np.isfinite(st.x)) and np.all(np.isfinite(st.v))
    finally:
        sim.release()
    # antisymmetric: with the layer forces all but off (zeta at its floor) only the
    # collision terms are left, each pair's two terms opposite (coincident pairs too,
    # along the pair's own direction), so the forces sum to zero
    sim = make_sim(x, model__zeta=1e-6, formation__max_steps=100)
    try:
        sim.compute_forces()
        f = slots(sim, sim.fields.swarm.f).astype(np.float64)
        big = np.abs(f).max()
        assert big > 1.0                                 # the collision terms are there
        np.testing.assert_allclose(f.sum(axis=0), 0.0, atol=1e-7 * big * len(f))   # (6e-4 here)
    finally:
        sim.release()


@pytest.mark.parametrize("eta,r0,dmin", [(5.0, 2.0, 2e-3), (3.0, 2.0, 2e-6), (0.5, 1e3, 1.0),
                                         (1e-3, 5e-3, 5e-9)])
def test_fixed_point_scales_keep_sums_exact(eta, r0, dmin):
    from taichi_swarm.kernels.collision import MAX_TERMS_LOG2, fixed_point_scales

    fx, wx = fixed_point_scales(eta, r0, dmin)
    for unit, biggest in ((fx, eta * r0 / dmin), (wx, eta * r0 * max(math.log(r0 / dmin), 1.0))):
        assert math.log2(unit).is_integer()              # a power of two: exact scaling
        assert biggest * unit * 2 ** MAX_TERMS_LOG2 < 2 ** 62   # 2^20 largest terms fit
        assert biggest * unit * 2 ** (MAX_TERMS_LOG2 + 1) >= 2 ** 62 or unit == 2.0 ** 32
    if (eta, r0, dmin) == (5.0, 2.0, 2e-3):             # the defaults: 2^-29 m/s^2
        assert fx == 2.0 ** 29
