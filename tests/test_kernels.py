"""Kernels against float64 numpy brute force (taichi_swarm.reference)."""

import numpy as np
import pytest

from taichi_swarm import reference as ref
from taichi_swarm.simulation import InitialState, Engine

from conftest import scatter, small_config

F32_RTOL = 3e-4


def make_sim(x, N0=2, **over):
    n = x.shape[0]
    cfg = small_config(n=n, N0=N0, **over)
    st = InitialState(np.asarray(x, float), np.zeros((n, 2)), np.zeros(n))
    return Engine(cfg, st)


def slots(sim, fld):
    return fld.to_numpy()[: sim.n].astype(np.float64)


def check_forces(sim, discs=None):
    cfg = sim.cfg
    m = cfg.model
    sim.compute_forces(with_metrics=True)
    x = slots(sim, sim.fields.swarm.x)           # the f32 positions the kernels saw
    got = slots(sim, sim.fields.swarm.f)
    want = ref.layer_forces(sim.topology, x, sim.r_layer, m.zeta, m.d_clamp)
    want += ref.obstacle_repulsion(sim.topology, x, m.eta, m.r0, m.d_clamp, discs,
                                   law=m.collision)
    scale = max(1.0, np.abs(want).max())
    np.testing.assert_allclose(got, want, rtol=F32_RTOL, atol=F32_RTOL * scale)
    return x


@pytest.mark.parametrize("n", [2, 5, 10, 27, 28, 50, 82, 200])
@pytest.mark.parametrize("N0", [1, 2, 4])
def test_total_force_matches_reference(backend, n, N0):
    x = scatter(n, 25.0 * np.sqrt(n / 27), seed=100 + n)
    sim = make_sim(x, N0)
    try:
        check_forces(sim)
    finally:
        sim.release()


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


def border_outlier_cloud():
    r0 = 2.0
    lattice = np.stack(np.meshgrid(np.arange(6), np.arange(6)), -1).reshape(-1, 2) * (r0 / 2)
    x = np.concatenate([lattice, scatter(60, 12.0, 9), [[1e5, -3e4], [-7e4, 2e4]],
                        [[3.0, 3.0]] * 3, [[-0.0, 4.0], [4.0, -1e-7]]])
    return x


def brute_neighbours(x, radius):
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    near = d < radius
    ids = (np.arange(x.shape[0]) + 1) ** 2
    return near.sum(1), (near * ids[None]).sum(1), d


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
        sim.compute_forces(with_metrics=True)
        assert int(sim.fields.grid.meta[0]) == mode
        r0 = sim.cfg.model.r0
        xs = slots(sim, sim.fields.swarm.x)
        for radius in (r0, 0.7 * r0):
            cnt = np.zeros(sim.n, np.int32)
            ids = np.zeros(sim.n, np.int64)
            G.grid_neighbours(sim.fields.swarm, sim.fields.grid, sim.n, radius, cnt, ids)
            want_cnt, want_ids, d = brute_neighbours(xs, radius)
            np.testing.assert_array_equal(cnt, want_cnt)
            np.testing.assert_array_equal(ids, want_ids)
        # the metrics pass: nearest UAV within r0 and near-miss pairs
        dmin = slots(sim, sim.fields.swarm.dmin)
        np.testing.assert_allclose(dmin, np.minimum(d.min(1), r0), rtol=1e-6, atol=1e-6)
        safety = sim.cfg.safety
        assert int(sim.fields.swarm.near.to_numpy()[: sim.n].sum()) == int(np.triu(d < safety).sum())
    finally:
        sim.release()


def test_integrator_matches_semi_implicit_euler(backend):
    n = 27
    x = scatter(n, 25.0, 3)
    v = np.random.default_rng(1).normal(0, 1, (n, 2))
    cfg = small_config(n=n)
    sim = Engine(cfg, InitialState(x, v, np.random.default_rng(2).uniform(-3, 3, n)))
    try:
        m = cfg.model
        xs, vs = slots(sim, sim.fields.swarm.x), slots(sim, sim.fields.swarm.v)
        psi = slots(sim, sim.fields.swarm.psi)
        sim.compute_forces()
        f = slots(sim, sim.fields.swarm.f)
        vc = 1.5
        sim.integrate(v_cruise=vc)
        head = np.stack([np.cos(psi), np.sin(psi)], 1)
        v1 = vs + m.dt * (f - m.k1 * (vs - vc * head))
        x1 = xs + m.dt * v1
        np.testing.assert_allclose(slots(sim, sim.fields.swarm.v), v1, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(slots(sim, sim.fields.swarm.x), x1, rtol=1e-6, atol=1e-5)
    finally:
        sim.release()


def test_actuator_limits(backend):
    n = 27
    x = scatter(n, 25.0, 4)
    cfg = small_config(n=n, model__a_max=1.0, model__v_max=0.01)
    sim = Engine(cfg, InitialState(x, np.zeros((n, 2)), np.zeros(n)))
    try:
        for _ in range(5):
            sim.compute_forces()
            sim.integrate()
        speed = np.linalg.norm(slots(sim, sim.fields.swarm.v), axis=1)
        assert speed.max() <= 0.01 * (1 + 1e-5)
    finally:
        sim.release()


@pytest.mark.parametrize("law", ["paper", "continuous"])
def test_energy_terms_match_reference(backend, law):
    x = scatter(81, 10.0, 6)           # dense: obstacle pairs present
    n = x.shape[0]
    v = np.random.default_rng(3).normal(0, 0.5, (n, 2))
    cfg = small_config(n=n, model__collision=law)
    sim = Engine(cfg, InitialState(x, v, np.zeros(n)))
    try:
        sim.compute_forces(with_metrics=True)
        row = sim.metrics()
        m = cfg.model
        e = ref.energy(sim.topology, slots(sim, sim.fields.swarm.x), slots(sim, sim.fields.swarm.v),
                       sim.r_layer, m.zeta, m.eta, m.r0, m.d_clamp, law)
        for k in ("kinetic", "potential", "energy"):
            assert row[k] == pytest.approx(e[k], rel=2e-5)
    finally:
        sim.release()


def test_numpy_stepper_agrees_with_kernels(backend):
    n = 243
    x = scatter(n, 25.0 * np.sqrt(n / 27), 12)
    sim = make_sim(x)
    try:
        m = sim.cfg.model
        st = ref.NumpyStepper(sim.topology, sim.r_layer, m.zeta, m.eta, m.r0, m.k1, m.dt, m.d_clamp)
        xs = slots(sim, sim.fields.swarm.x)
        sim.compute_forces()
        got = slots(sim, sim.fields.swarm.f)
        want = st.forces(xs)
        np.testing.assert_allclose(got, want, rtol=F32_RTOL, atol=F32_RTOL * np.abs(want).max())
    finally:
        sim.release()


def test_percentile_columns_match_numpy(backend):
    from taichi_swarm import metrics as M

    n = 3000
    x = scatter(n, 25.0 * np.sqrt(n / 27), 31)
    psi = np.random.default_rng(4).normal(0.3, 0.2, n)
    sim = Engine(small_config(n=n), InitialState(x, np.zeros((n, 2)), psi))
    try:
        sim.compute_forces(with_metrics=True)
        row = sim.metrics()
        xs = slots(sim, sim.fields.swarm.x)
        pairs = M.sibling_pairs(sim.topology)
        d = M.pair_distances(sim.topology, xs, pairs)
        start = 0
        for m, p in enumerate(pairs, start=1):
            err = np.abs(d[start:start + len(p)] - sim.r_layer[m - 1])
            start += len(p)
            for q, col in ((50, f"err_p50_l{m}"), (95, f"err_p95_l{m}")):
                # the sample quantile (no interpolation) lies in the reported bin: 4 per octave
                want = np.percentile(err, q, method="inverted_cdf")
                assert want / 1.1181 <= row[col] <= want * 1.1181, (col, row[col], want)
        dev = np.degrees(np.abs(M.wrap_angle(psi - M.circular_mean(psi))))
        for q, col in ((50, "yaw_dev_p50_deg"), (95, "yaw_dev_p95_deg")):
            want = np.percentile(dev, q, method="inverted_cdf")
            assert want / 1.1181 <= row[col] <= want * 1.1181, (col, row[col], want)
    finally:
        sim.release()


def test_fast_trig_matches_numpy(backend):
    # the float32 polynomials of the kernels, over the whole circle and at its edges
    import taichi as ti

    from taichi_swarm.kernels.fastmath import atan2_f, sincos_f

    @ti.kernel
    def trig(a: ti.types.ndarray(), sc: ti.types.ndarray(), yx: ti.types.ndarray(),
             at: ti.types.ndarray()):
        for i in range(a.shape[0]):
            s, c = sincos_f(a[i])
            sc[i, 0] = s
            sc[i, 1] = c
            at[i] = atan2_f(yx[i, 0], yx[i, 1])

    rng = np.random.default_rng(0)
    a = np.concatenate([rng.uniform(-np.pi, np.pi, 20000),
                        [np.pi, -np.pi, 0.0, np.pi / 2, -np.pi / 2]]).astype(np.float32)
    ang = rng.uniform(-np.pi, np.pi, a.size)
    rad = 10.0 ** rng.uniform(-6, 6, a.size)
    yx = np.stack([rad * np.sin(ang), rad * np.cos(ang)], 1)
    yx[:8] = [[0, 1], [0, -1], [1, 0], [-1, 0], [0, 0], [1, 1], [-1, -1], [3, -3]]
    yx = yx.astype(np.float32)
    sc = np.zeros((a.size, 2), np.float32)
    at = np.zeros(a.size, np.float32)
    trig(a, sc, yx, at)
    a64 = a.astype(np.float64)
    assert np.abs(sc[:, 0] - np.sin(a64)).max() < 3e-7
    assert np.abs(sc[:, 1] - np.cos(a64)).max() < 3e-7
    want = np.arctan2(yx[:, 0].astype(np.float64), yx[:, 1].astype(np.float64))
    assert np.abs(at - want).max() < 3e-7
    assert at[1] == np.float32(np.pi) and at[4] == 0.0     # the (-pi, pi] convention
    assert np.all((at > -np.pi - 1e-6) & (at <= np.float32(np.pi)))


@pytest.mark.parametrize("n_frozen", [0, 7])
def test_min_distance_and_near_misses_match_brute_force(backend, n_frozen):
    # every pair counts (siblings too), each once; pairs of two frozen UAVs do not
    n = 120
    x = scatter(n, 9.0, 21)
    frozen = np.zeros(n, bool)
    frozen[np.random.default_rng(2).choice(n, n_frozen, replace=False)] = True
    cfg = small_config(n=n, output__safety_distance=0.8)
    sim = Engine(cfg, InitialState(x, np.zeros((n, 2)), np.zeros(n)), frozen=frozen)
    try:
        sim.compute_forces(with_metrics=True)
        row = sim.metrics()
        xs = sim.state().x
        d = np.linalg.norm(xs[:, None] - xs[None], axis=2)
        iu = np.triu_indices(n, 1)
        keep = ~(frozen[iu[0]] & frozen[iu[1]])
        dp = d[iu][keep]
        r0 = cfg.model.r0
        assert row["min_dist"] == pytest.approx(min(dp.min(), r0), rel=1e-5)
        assert row["near_miss"] == int((dp < 0.8).sum()) > 0
    finally:
        sim.release()


def test_forces_do_not_depend_on_the_order_within_grid_cells(backend):
    # the grid's count uses atomics, so members of a cell come in any order: the
    # gathers must give the same bits whatever that order is
    from taichi_swarm.kernels import forces as K

    n = 400
    x = scatter(n, 12.0, 8)                       # dense: many candidates per cell
    v = np.random.default_rng(1).normal(0, 1, (n, 2))
    sim = Engine(small_config(n=n), InitialState(x, v, np.zeros(n)))
    try:
        sim.compute_forces(with_metrics=True)
        f_a = sim.fields.swarm.f.to_numpy()
        w_a = sim.fields.swarm.w_obs.to_numpy()
        gd = sim.fields.grid
        start, srt = gd.start.to_numpy(), gd.sorted.to_numpy()
        rng = np.random.default_rng(5)
        moved = 0
        for c in np.nonzero(np.diff(start) >= 2)[0]:
            lo, hi = start[c], start[c + 1]
            perm = srt[lo:hi][::-1] if rng.random() < 0.5 else rng.permutation(srt[lo:hi])
            moved += int(np.any(perm != srt[lo:hi]))
            srt[lo:hi] = perm
        assert moved > 10
        gd.sorted.from_numpy(srt)
        from taichi_swarm.controllers.multilayer import CollisionParams

        m, ctl = sim.cfg.model, sim.controller
        c = CollisionParams.of(sim.cfg, sim.n_active, ctl.n_discs).kwargs()
        K.formation_forces(sim.fields.swarm, sim.fields.graph, gd, sim.fields.obstacles,
                           n_sub=ctl.n_sub, n_layers=sim.L, zeta=m.zeta, with_metrics=True, **c)
        np.testing.assert_array_equal(sim.fields.swarm.f.to_numpy(), f_a)
        np.testing.assert_array_equal(sim.fields.swarm.w_obs.to_numpy(), w_a)
    finally:
        sim.release()


def test_large_graph_forces_and_energy_match_numpy(backend):
    # enough UAVs that the level sweeps run their parallel loops (levels of >= 2048 nodes)
    from taichi_swarm.kernels.levels import PAR_MIN

    n = 30000
    x = scatter(n, 25.0 * np.sqrt(n / 27), 77)
    sim = make_sim(x)
    try:
        assert sim.controller.n_parallel(2, sim.L) >= 1 and sim.controller.level_off[3] - sim.controller.level_off[2] >= PAR_MIN
        m = sim.cfg.model
        st = ref.NumpyStepper(sim.topology, sim.r_layer, m.zeta, m.eta, m.r0, m.k1, m.dt, m.d_clamp)
        xs = slots(sim, sim.fields.swarm.x)
        sim.compute_forces(with_metrics=True)
        got = slots(sim, sim.fields.swarm.f)
        want = st.forces(xs)
        np.testing.assert_allclose(got, want, rtol=F32_RTOL, atol=F32_RTOL * np.abs(want).max())
        # the potential, vectorised (ref.energy is brute force): layers, then obstacles
        from scipy.spatial import cKDTree

        from taichi_swarm import metrics as M

        topo, pot = sim.topology, 0.0
        cents = M.level_centroids(topo, xs)
        for lev, p in enumerate(M.sibling_pairs(topo), start=1):
            size = np.diff(topo.uav_ptr(lev - 1)).astype(float)
            D = np.maximum(np.linalg.norm(cents[lev - 1][p[:, 1]] - cents[lev - 1][p[:, 0]], axis=1),
                           m.d_clamp)
            rm = sim.r_layer[lev - 1]
            pot += (0.5 * (size[p[:, 0]] + size[p[:, 1]]) * m.zeta * (D * np.log(D / rm) - D + rm)).sum()
        pr = cKDTree(xs).query_pairs(m.r0, output_type="ndarray")
        sub = topo.ancestor_of_slots(1)
        pr = pr[sub[pr[:, 0]] != sub[pr[:, 1]]]
        d = np.maximum(np.linalg.norm(xs[pr[:, 1]] - xs[pr[:, 0]], axis=1), m.d_clamp)
        pot += (-m.eta * m.r0 * np.log(d / m.r0)).sum()
        assert sim.metrics()["potential"] == pytest.approx(pot, rel=2e-5)
    finally:
        sim.release()
