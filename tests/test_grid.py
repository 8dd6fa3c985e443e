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


def test_a_grid_records_whether_its_walkers_need_the_folded_walk(backend):
    """Every build records the mode (``gd.folded``) and whether the kernels that walk the
    grid compile the folded walk too (``gd.may_fold``): not for a dense grid with buckets
    to spare (cells r0 wide), from the first build on for a dense grid whose cells fill
    more than 9/10 of its buckets (the paper's density at n = 1000) or a folded one, and
    for good after either; the formation kernel gets the flag."""
    from taichi_swarm.kernels import grid as G

    for x, full in ((scatter(1000, 0.25 * 25.0 * np.sqrt(1000 / 27), 3), False),
                    (scatter(1000, 25.0 * np.sqrt(1000 / 27), 3), True)):
        sim = make_sim(x)
        try:
            sw, gd, r0 = sim.fields.swarm, sim.fields.grid, sim.controller.grid_cell()
            assert gd.may_fold is False                      # (no build yet)
            G.grid_build(sw, gd, sim.n, r0, 0.0)
            cells = int(gd.meta[3]) * int(gd.meta[4])
            assert gd.folded is False and (cells * 10 > 9 * gd.T) == full
            assert gd.may_fold is full
            gd.may_fold = False
            G.grid_from_keys(gd, sim.n, r0)                  # (as a resumed run does)
            assert gd.folded is False and gd.may_fold is full
            sw.x.from_numpy(np.concatenate([x[:-10], x[-10:] + 1e5]).astype(np.float32))
            G.grid_build(sw, gd, sim.n, r0, 0.0)             # far outliers: folded
            assert gd.folded is True and gd.may_fold is True
            sw.x.from_numpy(x.astype(np.float32))
            G.grid_build(sw, gd, sim.n, r0, 0.0)
            assert gd.folded is False and gd.may_fold is True    # for good
        finally:
            sim.release()
    from taichi_swarm.kernels import forces as K

    seen = []
    sim = make_sim(scatter(200, 25.0 * np.sqrt(200 / 27) / 2, 4))
    try:
        orig = K.formation_forces
        try:
            K.formation_forces = lambda *a, **k: seen.append(k["folded"]) or orig(*a, **k)
            sim.compute_forces(with_metrics=False)
            sim.fields.grid.may_fold = True
            sim.compute_forces(with_metrics=False)
        finally:
            K.formation_forces = orig
        assert seen == [False, True]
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


# -- a grid kept while the UAVs move (grid_slack) ------------------------------------

def roomy_swarm(dim):
    """9999 UAVs in 3 x 3 (x 1) patches of spacing 1.2 m: many pairs within r0, over a box
    whose cells (3.5-4 m: sized by the box, a dense grid) leave room for the slack."""
    rng = np.random.default_rng(17 + dim)
    patch = np.stack(np.meshgrid(np.arange(3), np.arange(3)), -1).reshape(-1, 2) * 1.2
    if dim == 3:
        patch = np.concatenate([patch, np.zeros((9, 1))], 1)
    spread = 450.0 if dim == 2 else 100.0
    return (rng.uniform(0, spread, (1111, 1, dim)) + patch[None]).reshape(-1, dim)


def tree_neighbours(x, radius):
    """:func:`conftest.brute_neighbours`'s count and fingerprint, from a k-d tree (the
    pairs it finds within ``radius``, kept where the float64 distance is below it)."""
    from scipy.spatial import cKDTree

    pr = cKDTree(x).query_pairs(radius * (1 + 1e-9), output_type="ndarray")
    pr = pr[np.linalg.norm(x[pr[:, 0]] - x[pr[:, 1]], axis=1) < radius]
    cnt = np.bincount(pr.ravel(), minlength=x.shape[0])
    ids = np.zeros(x.shape[0], np.int64)
    np.add.at(ids, pr[:, 0], (pr[:, 1] + 1) ** 2)
    np.add.at(ids, pr[:, 1], (pr[:, 0] + 1) ** 2)
    return cnt, ids


def neighbours_equal_brute_force(sim):
    from taichi_swarm.kernels import grid as G

    xs = slots(sim, sim.fields.swarm.x)
    for radius in (sim.cfg.model.r0, 0.7 * sim.cfg.model.r0):
        cnt = np.zeros(sim.n, np.int32)
        ids = np.zeros(sim.n, np.int64)
        G.grid_neighbours(sim.fields.swarm, sim.fields.grid, sim.n, radius, cnt, ids)
        want_cnt, want_ids = tree_neighbours(xs, radius)
        assert want_cnt.sum() > sim.n                  # (pairs enough to miss some)
        np.testing.assert_array_equal(cnt, want_cnt)
        np.testing.assert_array_equal(ids, want_ids)


def move_slots(sim, delta):
    """Move the UAVs by ``delta`` (n, dim) in slot order behind the engine's back (as its
    integration does: the engine is not told)."""
    x = sim.fields.swarm.x.to_numpy()
    x[: sim.n] += delta.astype(x.dtype)
    sim.fields.swarm.x.from_numpy(x)


@pytest.mark.parametrize("dim", [2, 3])
def test_kept_grid_finds_every_neighbour_while_the_uavs_move(backend, dim):
    """Built with a slack s, the grid serves moved UAVs while each lies within 3/4 s of
    the cell it was sorted into (its queries reach s further): the same neighbours as
    brute force after every UAV moved up to 0.7 s (the extreme ones out of the swarm's
    box too), and a build as soon as one is 0.8 s past its cell."""
    from taichi_swarm.kernels import grid as G

    sim = make_sim(roomy_swarm(dim), grid_slack=0.25)
    gd, sw = sim.fields.grid, sim.fields.swarm
    try:
        s = sim.cfg.grid_slack * sim.cfg.model.r0
        sim.neighbour_grid()
        assert int(gd.meta[0]) == 1 and float(gd.fmeta[2]) == pytest.approx(s)
        side = 1.0 / float(gd.fmeta[0])
        assert side > sim.cfg.model.r0 + s
        assert sim.grid_builds == 1
        rng = np.random.default_rng(3)
        for _ in range(3):                               # moves from the build's positions
            delta = rng.uniform(-0.7 * s, 0.7 * s, (sim.n, dim))
            xs = slots(sim, sw.x)
            for d in range(dim):                         # the extremes leave the box
                delta[np.argmin(xs[:, d]), d] = -0.7 * s
                delta[np.argmax(xs[:, d]), d] = 0.7 * s
            move_slots(sim, delta)
            assert G.grid_outdated(sw, gd, sim.n) == 0
            sim.neighbour_grid()
            assert sim.grid_builds == 1                  # kept
            neighbours_equal_brute_force(sim)
            move_slots(sim, -delta)
        xs = slots(sim, sw.x)                   # one UAV past a face of its cell, along
        inv = float(gd.fmeta[0])                # every axis, both ways; and the swarm's
        ext = [int(np.argmin(xs[:, 0])), int(np.argmax(xs[:, 0]))]   # extremes past the
        for i in [0] + ext:                                         # grid's outermost cells
            for d in range(dim):
                for face in (0, 1):
                    if i in ext and (d != 0 or face != ext.index(i)):
                        continue
                    border = (np.floor(xs[i, d] * inv) + face) / inv
                    for past, outdated in ((0.7, 0), (0.8, 1)):
                        delta = np.zeros((sim.n, dim))
                        delta[i, d] = border + (past if face else -past) * s - xs[i, d]
                        move_slots(sim, delta)
                        assert G.grid_outdated(sw, gd, sim.n) == outdated, (i, d, face, past)
                        move_slots(sim, -delta)
        move_slots(sim, np.full((sim.n, dim), 0.8 * s))   # all of them: built again
        sim.neighbour_grid()
        assert sim.grid_builds == 2
        neighbours_equal_brute_force(sim)
    finally:
        sim.release()


def test_grid_is_built_again_when_it_cannot_be_kept(backend):
    """Kept only for the same purpose: a new state, the Vicsek heading schedule's build
    on the same fields, or grid_slack = 0 build it again; so does a grid of cells
    without room for the slack (side r0: a dense start)."""
    x = roomy_swarm(2)
    for slack, want in ((0.25, [1, 1, 2, 3, 3]), (0.0, [1, 2, 3, 4, 5])):
        sim = make_sim(x, grid_slack=slack, consensus__schedule="vicsek")
        try:
            got = []
            sim.neighbour_grid()
            got.append(sim.grid_builds)
            sim.neighbour_grid()                         # nothing moved
            got.append(sim.grid_builds)
            st = sim.state()
            sim.set_state(st.x, st.v, st.psi)            # a new state (the same positions)
            sim.neighbour_grid()
            got.append(sim.grid_builds)
            sim.heading_step(0)                          # its own grid, on the same fields
            assert sim.fields.grid.kept_for is None
            sim.neighbour_grid()
            got.append(sim.grid_builds)
            sim.neighbour_grid()
            got.append(sim.grid_builds)
            assert got == want, slack
        finally:
            sim.release()
    sim = make_sim(scatter(400, 30.0, 21), grid_slack=0.25)   # cells of side r0: no room
    try:
        for _ in range(3):
            sim.neighbour_grid()
        assert float(sim.fields.grid.fmeta[2]) == 0.0 and sim.grid_builds == 3
    finally:
        sim.release()


def test_a_kept_grid_round_trips_through_its_state(backend):
    """Engine.grid_state / load_grid_state (a checkpoint's grid): the restored grid is
    kept and finds the same neighbours; a damaged one is refused in one line."""
    from taichi_swarm.kernels import grid as G

    sim = make_sim(roomy_swarm(2), grid_slack=0.25)
    try:
        sim.neighbour_grid()
        saved = sim.grid_state()
        assert set(saved) == {"grid_meta", "grid_fmeta", "grid_key"}
        G.grid_build(sim.fields.swarm, sim.fields.grid, sim.n, 7.0, 0.0)   # another grid
        sim.fields.grid.kept_for = None
        sim.load_grid_state(saved)
        np.testing.assert_array_equal(sim.fields.grid.meta.to_numpy(), saved["grid_meta"])
        sim.neighbour_grid()
        assert sim.grid_builds == 1                      # the restored grid is kept
        neighbours_equal_brute_force(sim)

        def beyond(d):
            d["grid_key"][0] = 10 ** 8

        def short(d):
            d["grid_key"] = d["grid_key"][:-1]

        def folded(d):
            d["grid_meta"][0] = 2

        for damage in (beyond, short, folded):
            bad = {k: v.copy() for k, v in saved.items()}
            damage(bad)
            with pytest.raises(ValueError, match="grid_key, grid_meta, grid_fmeta: not a kept"):
                sim.load_grid_state(bad)
    finally:
        sim.release()


@pytest.mark.parametrize("N0", [1, 2, 3, 4, 5])
def test_metrics_pass_on_a_kept_grid_equals_brute_force(backend, N0):
    """Every group path of the formation kernel (compact groups, triangles, chunks, the
    per-member walk) on a kept grid after moves of up to 0.7 s: each UAV's nearest
    distance within r0 and the near misses as brute force finds them."""
    from scipy.spatial import cKDTree

    sim = make_sim(roomy_swarm(2), N0, grid_slack=0.25)
    try:
        s = sim.cfg.grid_slack * sim.cfg.model.r0
        sim.neighbour_grid()
        move_slots(sim, np.random.default_rng(N0).uniform(-0.7 * s, 0.7 * s, (sim.n, 2)))
        sim.compute_forces(with_metrics=True)
        assert sim.grid_builds == 1                      # kept
        r0 = sim.cfg.model.r0
        xs = slots(sim, sim.fields.swarm.x)
        tree = cKDTree(xs)
        nearest = tree.query(xs, k=2)[0][:, 1]
        tol = TOL[sim.cfg.precision]["distances"]
        np.testing.assert_allclose(slots(sim, sim.fields.swarm.dmin), np.minimum(nearest, r0),
                                   rtol=tol, atol=tol)
        assert (nearest < r0).sum() > sim.n // 2
        pr = tree.query_pairs(sim.cfg.safety * (1 + 1e-9), output_type="ndarray")
        near = int((np.linalg.norm(xs[pr[:, 0]] - xs[pr[:, 1]], axis=1) < sim.cfg.safety).sum())
        assert int(sim.fields.swarm.near.to_numpy()[: sim.n].sum()) == near
    finally:
        sim.release()


def test_a_damaged_kept_grid_is_named(backend):
    """kernels.grid.kept_grid_problem, which a checkpoint's reader runs before anything
    is restored: each damage that would index outside the grid's fields is refused."""
    from taichi_swarm.kernels import grid as G

    sim = make_sim(roomy_swarm(2), grid_slack=0.25)
    try:
        sim.neighbour_grid()
        ok = sim.grid_state()
        args = (sim.n, 2, sim.fields.cap, sim.cfg.model.r0)
        assert G.kept_grid_problem(ok, *args) is None

        def damaged(name, index, value, dtype=None):
            d = {k: v.copy() for k, v in ok.items()}
            if dtype is not None:
                d[name] = d[name].astype(dtype)
            d[name][index] = value
            return G.kept_grid_problem(d, *args)

        assert damaged("grid_meta", 7, 2 ** 22 + 1) == "not a dense grid of its buckets"
        assert damaged("grid_meta", 3, 0) == "not a dense grid of its buckets"
        assert damaged("grid_meta", 4, 10 ** 6) == "not a dense grid of its buckets"
        assert damaged("grid_meta", 7, 1.5, np.float64) == "shapes or types"
        assert damaged("grid_meta", 1, 2 * 10 ** 9) == "cells beyond the clamp"
        assert damaged("grid_fmeta", 0, -1.0) == "cell side or slack"
        assert damaged("grid_fmeta", 2, 50.0) == "cell side or slack"
        assert damaged("grid_fmeta", 1, np.nan) == "shapes or types"
        assert damaged("grid_key", 5, -1) == "a key beyond its cells"
        assert damaged("grid_key", 5, int(np.prod(ok["grid_meta"][3:5]))) == "a key beyond its cells"
        assert G.kept_grid_problem(dict(ok, grid_key=ok["grid_key"][:-1]), *args) == "shapes or types"
        assert G.kept_grid_problem({"grid_key": ok["grid_key"]}, *args) == \
            "missing grid_meta, grid_fmeta"
    finally:
        sim.release()
