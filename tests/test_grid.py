"""kernels/grid.py: the neighbour grid (dense or folded) and its one loop, gather,
against brute force."""

import numpy as np
import pytest

from conftest import TOL, brute_neighbours, make_sim, scatter, slots


def border_outlier_cloud():
    r0 = 2.0
    lattice = np.stack(np.meshgrid(np.arange(6), np.arange(6)), -1).reshape(-1, 2) * (r0 / 2)
    x = np.concatenate([lattice, scatter(60, 12.0, 9), [[1e5, -3e4], [-7e4, 2e4]],
                        [[3.0, 3.0]] * 3, [[-0.0, 4.0], [4.0, -1e-7]]])
    return x


def clumps(k, spread, step, seed):
    """k clumps of 9 UAVs (a 3 x 3 patch of spacing ``step``) scattered over ``spread``."""
    rng = np.random.default_rng(seed)
    patch = np.stack(np.meshgrid(np.arange(3), np.arange(3)), -1).reshape(-1, 2) * step
    return (rng.uniform(0, spread, (k, 1, 2)) + patch[None] * rng.uniform(0.8, 1.2)).reshape(-1, 2)


GRID_CASES = {   # name: (positions, config overrides, grid mode: 1 dense, 2 folded)
    "borders_outliers_coincident": (border_outlier_cloud, {}, 2),
    "random": (lambda: scatter(400, 30.0, 21), {}, 1),
    "clumps_over_40_km": (lambda: clumps(60, 4e4, 1.5, 5), {}, 2),
    "clumps_clamped_cells": (lambda: clumps(40, 5e6, 1.5e-3, 6),   # cell indices clamped
                             {"model__r": [2e-3, 4e-3], "output__safety_distance": 5e-4}, 2),
}


@pytest.mark.parametrize("case", list(GRID_CASES))
def test_grid_neighbour_sets_equal_brute_force(backend, case):
    from taichi_swarm.kernels import grid as G

    make_x, over, mode = GRID_CASES[case]
    x = make_x()
    sim = make_sim(x, **over)
    try:
        r0 = sim.cfg.model.r0
        tol = TOL[sim.cfg.precision]["distances"]
        sides = []
        for build in range(2):      # a folded grid's second build takes the side the first measured
            sim.compute_forces(with_metrics=True)
            assert int(sim.fields.grid.meta[0]) == mode
            sides.append(1.0 / float(sim.fields.grid.fmeta[0]))
            xs = slots(sim, sim.fields.swarm.x)
            for radius in (r0, 0.7 * r0):
                cnt = np.zeros(sim.n, np.int32)
                ids = np.zeros(sim.n, np.int64)
                G.grid_neighbours(sim.fields.swarm, sim.fields.grid, sim.n, radius, cnt, ids)
                want_cnt, want_ids, d = brute_neighbours(xs, radius)
                np.testing.assert_array_equal(cnt, want_cnt)
                np.testing.assert_array_equal(ids, want_ids)
        assert min(sides) >= r0 * (1 - 1e-6)
        # the metrics pass: nearest UAV within r0 and near-miss pairs
        dmin = slots(sim, sim.fields.swarm.dmin)
        np.testing.assert_allclose(dmin, np.minimum(d.min(1), r0), rtol=tol, atol=tol)
        safety = sim.cfg.safety
        assert int(sim.fields.swarm.near.to_numpy()[: sim.n].sum()) == int(np.triu(d < safety).sum())
    finally:
        sim.release()


def test_huge_sparse_area_uses_folded_grid(backend):
    n = 2000
    x = scatter(n, 5e5, 4)                       # ~1 UAV per 10^8 m^2: cells would be too coarse
    sim = make_sim(x)
    try:
        sim.compute_forces(with_metrics=True)
        assert int(sim.fields.grid.meta[0]) == 2     # folded (cells of r_1, modulo T)
        assert np.all(np.isfinite(sim.fields.swarm.f.to_numpy()[:n]))
    finally:
        sim.release()


def test_dense_swarm_uses_dense_grid(backend):
    n = 2000
    x = scatter(n, 60.0, 4)
    sim = make_sim(x)
    try:
        sim.compute_forces()
        assert int(sim.fields.grid.meta[0]) == 1
    finally:
        sim.release()


def mean_candidates(sim, builds=3):
    """Mean candidates per UAV a query of r0 visits, after ``builds`` grid builds."""
    from taichi_swarm.kernels import grid as G

    for _ in range(builds):
        sim.compute_forces()
    cnt = np.zeros(sim.n, np.int32)
    G.grid_candidates(sim.fields.swarm, sim.fields.grid, sim.n, sim.cfg.model.r0, cnt)
    return float(cnt.mean())


def test_far_outliers_cost_what_the_swarm_costs(backend):
    """1% of the UAVs ten swarm sides away (a folded grid): a query visits about as many
    candidates as in the same swarm without them, not what the bounding box implies."""
    n = 20000
    side = 25.0 * np.sqrt(n / 27)                    # the paper's density
    x = scatter(n, side, 12)
    far = x.copy()
    far[: n // 100] += 10 * side
    sims = [make_sim(x), make_sim(far)]
    try:
        base, out = (mean_candidates(s) for s in sims)
        assert int(sims[0].fields.grid.meta[0]) == 1 and int(sims[1].fields.grid.meta[0]) == 2
        assert out <= 2.0 * base, (base, out)
        # the first folded build (cells of r_1) visits more than the adapted one
        assert 1.0 / float(sims[1].fields.grid.fmeta[0]) > sims[1].cfg.model.r0
    finally:
        for s in sims:
            s.release()


def test_dense_start_costs_its_neighbours(backend):
    """A start 100x denser than the paper's: a query visits a bounded multiple of the UAVs
    that really lie within r0 (the work the neighbour sum cannot avoid)."""
    n = 20000
    x = scatter(n, 25.0 * np.sqrt(n / 27 / 100), 13)
    sim = make_sim(x)
    try:
        visits = mean_candidates(sim, builds=1)
        r0 = sim.cfg.model.r0
        cnt = np.zeros(n, np.int32)
        ids = np.zeros(n, np.int64)
        from taichi_swarm.kernels import grid as G

        G.grid_neighbours(sim.fields.swarm, sim.fields.grid, n, r0, cnt, ids)
        within = float(cnt.mean()) + 1.0
        assert within > 30                              # the case is dense
        assert visits <= 4.0 * within, (visits, within)  # a 3 x 3 reach of cells >= r0 wide
    finally:
        sim.release()


@pytest.mark.parametrize("N0", [1, 3, 4])
def test_metrics_pass_of_every_group_size_equals_brute_force(backend, N0):
    """Groups of 2..5 (one cell walk for a compact group): nearest UAV and near misses."""
    x = scatter(600, 30.0, 30 + N0)
    sim = make_sim(x, N0)
    try:
        sim.compute_forces(with_metrics=True)
        r0 = sim.cfg.model.r0
        xs = slots(sim, sim.fields.swarm.x)
        _, _, d = brute_neighbours(xs, r0)
        tol = TOL[sim.cfg.precision]["distances"]
        np.testing.assert_allclose(slots(sim, sim.fields.swarm.dmin), np.minimum(d.min(1), r0),
                                   rtol=tol, atol=tol)
        near = int(sim.fields.swarm.near.to_numpy()[: sim.n].sum())
        assert near == int(np.triu(d < sim.cfg.safety).sum()) > 0
    finally:
        sim.release()
