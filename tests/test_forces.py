"""kernels/forces.py (and the level sweeps it uses): the formation forces against float64
numpy brute force (taichi_swarm.reference)."""

import numpy as np
import pytest

from taichi_swarm import reference as ref

from conftest import TOL, brute_neighbours, make_sim, scatter, slots


def check_forces(sim, discs=None):
    """The engine's formation forces against the brute-force reference (layers plus
    collision avoidance and discs), at the tolerance of its precision; returns the
    positions the kernels saw."""
    cfg = sim.cfg
    m = cfg.model
    tol = TOL[cfg.precision]["forces"]
    sim.compute_forces(with_metrics=True)
    x = slots(sim, sim.fields.swarm.x)           # the positions the kernels saw
    got = slots(sim, sim.fields.swarm.f)
    want = ref.layer_forces(sim.topology, x, sim.r_layer, m.zeta, m.d_clamp)
    want += ref.obstacle_repulsion(sim.topology, x, m.eta, m.r0, m.d_clamp, discs,
                                   law=m.collision)
    scale = max(1.0, np.abs(want).max())
    np.testing.assert_allclose(got, want, rtol=tol, atol=tol * scale)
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


@pytest.mark.parametrize("n,N0", [(27, 2), (82, 2), (200, 4)])
def test_total_force_matches_reference_at_both_precisions(precise_backend, n, N0):
    x = scatter(n, 25.0 * np.sqrt(n / 27), seed=100 + n)
    sim = make_sim(x, N0, precision=precise_backend.precision)
    try:
        check_forces(sim)
    finally:
        sim.release()


@pytest.mark.parametrize("sizes,paths", [
    ([3] * 9, (0, True, False)),                # the paper case: triangles only
    ([2] * 130 + [3], (2, False, False)),       # N0 = 1 (its odd UAV in a triangle)
    ([4] * 299 + [3] * 3, (4, False, False)),   # N0 = 3: its triangles take the 4-slot path
    ([5] * 239 + [4] * 3, (5, False, False)),   # N0 = 4
    ([6] * 300 + [5] * 2, (0, False, True)),    # N0 = 5: groups of six walk in chunks
    ([8] * 100 + [7] * 3, (0, False, True)),    # N0 = 7
    ([6] * 50, (0, False, False)),              # too few groups to repay a compile
    ([4] * 50, (0, False, False)),
    ([3] * 66 + [2], (0, True, False)),         # a few pairs among triangles
    ([2] * 100 + [5] * 100 + [3] * 3, (5, True, False)),
    ([], (0, False, False)),
])
def test_formation_paths_follow_the_common_group_sizes(sizes, paths):
    from taichi_swarm.controllers.multilayer import formation_paths

    assert formation_paths(np.asarray(sizes, np.int64)) == paths


@pytest.mark.parametrize("sizes,paths", [
    ([3] * 300 + [2], (True, False)),           # N0 = 2
    ([4] * 300 + [3] * 5, (True, True)),        # N0 = 3 with a few triangles (> 1%)
    ([4] * 300 + [3] * 2, (False, True)),
    ([6] * 300 + [5] * 2, (False, False)),      # N0 = 5
    ([], (False, False)),                       # fewer than two levels
])
def test_upper_paths_follow_the_common_group_sizes(sizes, paths):
    from taichi_swarm.controllers.multilayer import upper_paths

    assert upper_paths(np.asarray(sizes, np.int64)) == paths


@pytest.mark.parametrize("N0", [2, pytest.param(3, marks=pytest.mark.slow)])     # 3: 8 s
def test_every_upper_path_choice_gives_the_reference_forces(backend, N0):
    # groups of three and four above level 1 in registers or through the general loop
    n = 1001
    x = scatter(n, 25.0 * np.sqrt(n / 27), 90 + N0)
    sim = make_sim(x, N0)
    try:
        ctl = sim.controller
        assert sim.L >= 3
        upper = np.concatenate([np.diff(sim.topology.child_ptr[m - 1])
                                for m in range(2, sim.L + 1)])
        assert np.count_nonzero(upper == N0 + 1) > upper.size // 2
        forces = []
        for tri, fours in ((False, False), (True, False), (False, True), (True, True)):
            ctl.upper_triangles, ctl.upper_fours = tri, fours
            if tri == fours:                  # the reference, brute force, twice
                check_forces(sim)
            else:
                sim.compute_forces(with_metrics=True)
            forces.append(sim.fields.graph.F.to_numpy()[: ctl.level_off[-1]])
        tol = TOL[sim.cfg.precision]["forces"]
        for F in forces[1:]:
            np.testing.assert_allclose(F, forces[0], rtol=tol, atol=tol * np.abs(forces[0]).max())
    finally:
        sim.release()


@pytest.mark.parametrize("N0,n,paths", [(1, 263, (2, False, False)),      # N0 = 3, 4: 6 s each
                                        pytest.param(3, 1205, (4, False, False),
                                                     marks=pytest.mark.slow),
                                        pytest.param(4, 1207, (5, False, False),
                                                     marks=pytest.mark.slow)])
def test_compact_paths_match_reference(backend, N0, n, paths):
    # graphs large enough for the one-walk paths of groups other than triangles, with
    # groups of other sizes: a triangle walking each member's cells (N0 = 1) or taking
    # the 4-slot path (N0 = 3), groups of four in the 5-slot path (N0 = 4)
    x = scatter(n, 25.0 * np.sqrt(n / 27), seed=100 + n)
    sim = make_sim(x, N0)
    try:
        ctl = sim.controller
        assert (ctl.compact_groups, ctl.triangle_groups, ctl.chunked_groups) == paths
        check_forces(sim)
    finally:
        sim.release()


def compact_reach_groups(sim) -> int:
    """Level-1 groups whose reach (their bounding box grown by r0) spans at most
    COMPACT_EXTENT + 1 cells per axis of the grid the last force pass used: the groups
    a one-walk path takes (clipping to a dense grid only shrinks a reach)."""
    from taichi_swarm.kernels.forces import COMPACT_EXTENT

    x = sim.fields.swarm.x.to_numpy()[: sim.n_active].astype(np.float64)
    inv, r0 = float(sim.fields.grid.fmeta[0]), sim.cfg.model.r0
    cp = sim.topology.child_ptr[0]
    lo = np.minimum.reduceat(x, cp[:-1], axis=0)
    hi = np.maximum.reduceat(x, cp[:-1], axis=0)
    span = np.floor((hi + r0) * inv) - np.floor((lo - r0) * inv)
    return int(np.count_nonzero(np.all(span <= COMPACT_EXTENT, axis=1)))


@pytest.mark.parametrize("dim", [2, pytest.param(3, marks=pytest.mark.slow)])    # 3: 25 s
@pytest.mark.parametrize("N0,choices", [
    (1, [(0, False, False), (2, False, False), (2, True, False)]),
    (3, [(0, False, False), (4, False, False), (4, True, False), (5, False, False),
         (0, False, True), (2, True, True)]),
    (4, [(0, False, False), (5, False, False), (5, True, False), (0, True, True)]),
    (5, [(0, False, True), (5, True, True)]),
])
def test_every_path_choice_gives_the_reference_forces_and_metrics(backend, N0, choices, dim):
    # whatever one-walk paths the kernel is compiled with (formation_paths picks them),
    # every group gets the reference forces, nearest-UAV distances and near misses: the
    # paths with fewer member slots than a group (it walks each member's cells, or its
    # chunks of three), with more (unused slots), and triangles through a 4- or 5-slot
    # path
    n = 403                             # not a multiple of a group's size: other sizes
    x = scatter(n, 15.0, 60 + N0)       # dense: most groups lie within a few cells
    if dim == 3:
        x = np.column_stack([x, np.random.default_rng(N0).uniform(0.0, 1.0, n)])
    sim = make_sim(x, N0)
    try:
        ctl = sim.controller
        sizes = set(np.diff(sim.topology.child_ptr[0]).tolist())
        assert len(sizes) >= 2, sizes                    # groups of two sizes at least
        r0, tol = sim.cfg.model.r0, TOL[sim.cfg.precision]["distances"]
        for compact, triangles, chunks in choices:
            ctl.compact_groups, ctl.triangle_groups, ctl.chunked_groups = (compact, triangles,
                                                                            chunks)
            xs = check_forces(sim)
            assert compact_reach_groups(sim) > n // (N0 + 1) // 2   # most take the path
            _, _, d = brute_neighbours(xs, r0)
            np.testing.assert_allclose(slots(sim, sim.fields.swarm.dmin),
                                       np.minimum(d.min(1), r0), rtol=tol, atol=tol)
            assert int(sim.fields.swarm.near.to_numpy()[: n].sum()) == int(
                np.triu(d < sim.cfg.safety).sum())
    finally:
        sim.release()


def test_the_chunked_path_takes_most_groups_of_six_and_gives_their_forces(backend):
    # the chunked path's own acceptance, called from a kernel of the test, and its
    # forces against the per-member path's: the paths give the same forces, so were the
    # path never taken (every group falling back to walking each member's cells) no
    # comparison of the kernel's forces would tell
    import taichi as ti

    from taichi_swarm.controllers.multilayer import CollisionParams
    from taichi_swarm.kernels import forces as K
    from taichi_swarm.kernels.collision import params
    from taichi_swarm.kernels.grid import grid_view

    @ti.kernel
    def chunked(sw: ti.template(), gr: ti.template(), gd: ti.template(), od: ti.template(),
                mp: ti.template(), n_sub: ti.i32, zeta: float, n_active: ti.i32,
                n_discs: ti.i32, eta: float, eta_lin: float, r0: float, dmin: float,
                safety: float, fx: float, wx: float, taken: ti.types.ndarray()):
        for k in range(n_sub):
            gm, inv = grid_view(gd)
            c = params(n_active, n_discs, eta, eta_lin, r0, dmin, safety, fx, wx)
            lo, hi = gr.clo[k], gr.chi[k]
            ok = 0
            if hi - lo > K.CHUNK:
                ok, _ = K.chunked_group(sw, od, gd, gm, inv, lo, hi, gr.r[k], zeta,
                                        gr.Facc[k], c, False, mp, 0,
                                        ti.Vector([0.0, 0.0, 0.0], ti.f64), False, True)
            taken[k] = ok

    n = 601
    sim = make_sim(scatter(n, 18.0, 65), 5)        # dense: most groups within a few cells
    try:
        ctl, m = sim.controller, sim.cfg.model
        assert sim.L >= 2 and ctl.chunked_groups
        ctl.chunked_groups = False                 # every member walking its own cells
        sim.compute_forces()                       # (and the grid the test's kernel reads)
        want = sim.fields.swarm.f.to_numpy()[: n]
        sizes = np.diff(sim.topology.child_ptr[0])
        taken = np.zeros(ctl.n_sub, np.int32)
        c = CollisionParams.of(sim.cfg, sim.n_active, ctl.n_discs).kwargs()
        chunked(sim.fields.swarm, sim.fields.graph, sim.fields.grid, sim.fields.obstacles,
                sim.fields.metrics, ctl.n_sub, m.zeta, taken=taken, **c)
        assert np.count_nonzero(taken[sizes == 6]) > np.count_nonzero(sizes == 6) // 2
        got = sim.fields.swarm.f.to_numpy()[: n]    # rewritten for the groups it took
        tol = TOL[sim.cfg.precision]["forces"]
        np.testing.assert_allclose(got, want, rtol=tol, atol=tol * np.abs(want).max())
    finally:
        sim.release()


@pytest.mark.parametrize("N0,slots", [(1, 2), (2, 3), (3, 4), (4, 5)])
def test_the_one_walk_paths_take_the_compact_groups_and_give_their_forces(backend, N0, slots):
    # as the chunked path's test above, for the triangle path (N0 = 2) and the compact
    # path with 2, 4 and 5 member slots: their acceptance, called from a kernel of the
    # test for every group of the path's sizes, against the groups whose reach spans at
    # most COMPACT_EXTENT + 1 cells (computed here in float64), and their forces against
    # the per-member path's
    import taichi as ti

    from taichi_swarm.controllers.multilayer import CollisionParams
    from taichi_swarm.kernels import forces as K
    from taichi_swarm.kernels.collision import params
    from taichi_swarm.kernels.grid import grid_view

    @ti.kernel
    def one_walk(sw: ti.template(), gr: ti.template(), gd: ti.template(), od: ti.template(),
                 mp: ti.template(), n_sub: ti.i32, zeta: float, n_active: ti.i32,
                 n_discs: ti.i32, eta: float, eta_lin: float, r0: float, dmin: float,
                 safety: float, fx: float, wx: float, taken: ti.types.ndarray(),
                 slots: ti.template()):
        for k in range(n_sub):
            gm, inv = grid_view(gd)
            c = params(n_active, n_discs, eta, eta_lin, r0, dmin, safety, fx, wx)
            lo, hi = gr.clo[k], gr.chi[k]
            ok = -1                                  # not a size of this path
            lacc = ti.Vector([0.0, 0.0, 0.0], ti.f64)
            if ti.static(slots == 3):
                if hi - lo == 3:
                    ok, _ = K.compact_triangle(sw, od, gd, gm, inv, lo, gr.r[k], zeta, r0,
                                               dmin, gr.Facc[k], c, False, mp, 0, lacc,
                                               False, True)
            else:
                if 2 <= hi - lo and hi - lo <= slots:
                    ok, _ = K.compact_group(sw, od, gd, gm, inv, lo, hi, gr.r[k], zeta,
                                            gr.Facc[k], c, False, mp, 0, lacc, False, slots,
                                            True)
            taken[k] = ok

    n = 601
    sim = make_sim(scatter(n, 16.0, 70 + N0), N0)  # dense: most groups within a few cells
    try:
        ctl, m = sim.controller, sim.cfg.model
        assert sim.L >= 2
        ctl.compact_groups, ctl.triangle_groups, ctl.chunked_groups = 0, False, False
        sim.compute_forces()                         # every member walking its own cells
        want = sim.fields.swarm.f.to_numpy()[: n]
        x = sim.fields.swarm.x.to_numpy()[: n].astype(np.float64)
        cp = sim.topology.child_ptr[0]
        sizes = np.diff(cp)
        inv = float(sim.fields.grid.fmeta[0])
        span = (np.floor((np.maximum.reduceat(x, cp[:-1], axis=0) + m.r0) * inv)
                - np.floor((np.minimum.reduceat(x, cp[:-1], axis=0) - m.r0) * inv))
        compact = np.all(span <= K.COMPACT_EXTENT, axis=1)
        taken = np.zeros(ctl.n_sub, np.int32)
        c = CollisionParams.of(sim.cfg, sim.n_active, ctl.n_discs).kwargs()
        one_walk(sim.fields.swarm, sim.fields.graph, sim.fields.grid, sim.fields.obstacles,
                 sim.fields.metrics, ctl.n_sub, m.zeta, taken=taken, slots=slots, **c)
        sized = (sizes == 3) if slots == 3 else (sizes >= 2) & (sizes <= slots)
        assert np.all(taken[~sized] == -1) and np.all(taken[sized] >= 0)
        assert np.count_nonzero(taken[sized] == 1) > sized.sum() // 2       # most of them
        np.testing.assert_array_equal(taken[sized] == 1, compact[sized])     # these ones
        got = sim.fields.swarm.f.to_numpy()[: n]     # rewritten for the groups it took
        tol = TOL[sim.cfg.precision]["forces"]
        np.testing.assert_allclose(got, want, rtol=tol, atol=tol * np.abs(want).max())
    finally:
        sim.release()


def test_the_four_slot_path_matches_reference_at_both_precisions(precise_backend):
    n = 403
    sim = make_sim(scatter(n, 15.0, 63), 3, precision=precise_backend.precision)
    try:
        ctl = sim.controller
        assert (ctl.compact_groups, ctl.triangle_groups, ctl.chunked_groups) == (4, False, False)
        check_forces(sim)
        assert compact_reach_groups(sim) > n // 8
    finally:
        sim.release()


@pytest.mark.parametrize("N0,dim", [(1, 2), (2, 2), (3, 2), (3, 3), (4, 2), (5, 2)])
def test_a_logged_step_moves_the_swarm_as_a_plain_step(backend, N0, dim):
    # the force kernels' metric variants are compiled apart from the plain ones (and
    # gather the layer metrics): their forces must be the same bits, or a run would
    # depend on output.log_every
    n = 3000
    x = scatter(n, 25.0 * np.sqrt(n / 27), 7)
    if dim == 3:
        x = np.column_stack([x, np.random.default_rng(1).uniform(0.0, 10.0, n)])
    sim = make_sim(x, N0, v=np.random.default_rng(2).normal(0.0, 1.0, (n, dim)))
    try:
        assert sim.L >= 3
        sim.compute_forces(with_metrics=True)
        logged = (sim.fields.swarm.f.to_numpy(), sim.fields.graph.F.to_numpy())
        sim.compute_forces(with_metrics=False)
        np.testing.assert_array_equal(sim.fields.swarm.f.to_numpy(), logged[0])
        np.testing.assert_array_equal(sim.fields.graph.F.to_numpy(), logged[1])
    finally:
        sim.release()


def test_numpy_stepper_agrees_with_kernels(backend):
    n = 243
    x = scatter(n, 25.0 * np.sqrt(n / 27), 12)
    sim = make_sim(x)
    try:
        m = sim.cfg.model
        tol = TOL[sim.cfg.precision]["forces"]
        st = ref.NumpyStepper(sim.topology, sim.r_layer, m.zeta, m.eta, m.r0, m.k1, m.dt, m.d_clamp)
        xs = slots(sim, sim.fields.swarm.x)
        sim.compute_forces()
        got = slots(sim, sim.fields.swarm.f)
        want = st.forces(xs)
        np.testing.assert_allclose(got, want, rtol=tol, atol=tol * np.abs(want).max())
    finally:
        sim.release()


def test_forces_do_not_depend_on_the_order_within_grid_cells(backend):
    # the grid's count uses atomics, so members of a cell come in any order: the
    # gathers must give the same bits whatever that order is
    from taichi_swarm.controllers.multilayer import CollisionParams
    from taichi_swarm.kernels import forces as K

    n = 400
    x = scatter(n, 12.0, 8)                       # dense: many candidates per cell
    v = np.random.default_rng(1).normal(0, 1, (n, 2))
    sim = make_sim(x, v=v)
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
        ctl, m = sim.controller, sim.cfg.model
        c = CollisionParams.of(sim.cfg, sim.n_active, ctl.n_discs).kwargs()
        K.formation_forces(sim.fields.swarm, sim.fields.graph, gd, sim.fields.obstacles,
                           sim.fields.metrics, n_sub=ctl.n_sub, n_layers=sim.L, zeta=m.zeta,
                           with_metrics=True, compact=ctl.compact_groups,
                           triangles=ctl.triangle_groups, chunks=ctl.chunked_groups,
                           fused=ctl.fused_metrics, folded=gd.may_fold, **c)
        np.testing.assert_array_equal(sim.fields.swarm.f.to_numpy(), f_a)
        np.testing.assert_array_equal(sim.fields.swarm.w_obs.to_numpy(), w_a)
    finally:
        sim.release()


@pytest.mark.parametrize("N0,dim", [(1, 2), (2, 2), (3, 2), (5, 2), (2, 3), (3, 3)])
def test_dense_grid_walk_compiled_alone_gives_the_same_bits(backend, N0, dim):
    """The formation kernel compiles the folded grid's walk only where the builds so far
    ask for it (``gd.may_fold``, recorded by every build): on a dense grid both
    compilations must give the same bits, metrics included, or a run's bytes would
    depend on whether its grid had ever been folded or full."""
    from taichi_swarm.controllers.multilayer import CollisionParams
    from taichi_swarm.kernels import forces as K
    from taichi_swarm.kernels import grid as G

    n = 3000
    if dim == 2:
        x = scatter(n, 25.0 * np.sqrt(n / 27), 60 + N0)
    else:                                  # the paper's spacing in a cube
        x = np.random.default_rng(60 + N0).uniform(0.0, (n / 0.00898) ** (1 / 3), (n, 3))
    sim = make_sim(x, N0)
    try:
        sw, gd, ctl, m = sim.fields.swarm, sim.fields.grid, sim.controller, sim.cfg.model
        sim.compute_forces(with_metrics=True)
        assert gd.folded is False and int(gd.meta[0]) == G.DENSE
        c = CollisionParams.of(sim.cfg, sim.n_active, ctl.n_discs).kwargs()
        got = []
        for folded in (False, True):
            K.formation_forces(sw, sim.fields.graph, gd, sim.fields.obstacles,
                               sim.fields.metrics, n_sub=ctl.n_sub, n_layers=sim.L,
                               zeta=m.zeta, with_metrics=True, compact=ctl.compact_groups,
                               triangles=ctl.triangle_groups, chunks=ctl.chunked_groups,
                               fused=ctl.fused_metrics, folded=folded, **c)
            got.append([fld.to_numpy() for fld in (sw.f, sw.w_obs, sw.dmin, sw.near)]
                       + [sim.fields.metrics.node.to_numpy(),
                          sim.fields.metrics.node_hist.to_numpy()])
        for a, b in zip(*got):
            np.testing.assert_array_equal(a, b)
        xs = sw.x.to_numpy()
        far = xs.copy()
        far[: n // 100] += 5e4                      # far outliers: a folded grid
        sw.x.from_numpy(far)
        G.grid_build(sw, gd, sim.n, ctl.grid_cell(), 0.0)
        assert gd.folded is True and int(gd.meta[0]) == G.FOLDED
        sw.x.from_numpy(xs)
        G.grid_build(sw, gd, sim.n, ctl.grid_cell(), 0.0)
        assert gd.folded is False
    finally:
        sim.release()


def test_large_graph_forces_and_energy_match_numpy(backend):
    # enough UAVs that the level sweeps run their parallel loops (levels of >= 2048 nodes)
    from taichi_swarm.kernels.levels import PAR_MIN

    n = 30000
    x = scatter(n, 25.0 * np.sqrt(n / 27), 77)
    sim = make_sim(x)
    try:
        ctl = sim.controller
        assert ctl.n_parallel(2, sim.L) >= 1 and ctl.level_off[3] - ctl.level_off[2] >= PAR_MIN
        m = sim.cfg.model
        tol = TOL[sim.cfg.precision]
        st = ref.NumpyStepper(sim.topology, sim.r_layer, m.zeta, m.eta, m.r0, m.k1, m.dt, m.d_clamp)
        xs = slots(sim, sim.fields.swarm.x)
        sim.compute_forces(with_metrics=True)
        got = slots(sim, sim.fields.swarm.f)
        want = st.forces(xs)
        np.testing.assert_allclose(got, want, rtol=tol["forces"],
                                   atol=tol["forces"] * np.abs(want).max())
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
        assert sim.metrics()["potential"] == pytest.approx(pot, rel=tol["energies"])
    finally:
        sim.release()


@pytest.mark.parametrize("N0", [1, 3, 4])
def test_forces_do_not_depend_on_the_folded_cell_side(backend, N0):
    """A folded grid's cell side decides which groups walk their cells once (the compact
    path) and which walk each member's: both sum the same terms in the same order, so the
    forces agree to float rounding (the compiler may fuse a multiply-add in one path and
    not in the other). The side is deterministic and part of a checkpoint, so runs still
    repeat and resume bit for bit (tests/test_checkpoint.py)."""
    from taichi_swarm.kernels import grid as G

    n = 1500
    x = scatter(n, 25.0 * np.sqrt(n / 27), 40 + N0)
    x[: n // 100] += 5e4                              # far outliers: a folded grid
    sim = make_sim(x, N0)
    ctl = sim.controller
    try:
        got = []
        for side in (2.0, 3.0, 5.0, 8.0, 16.0):
            sim.fields.grid.fmeta[1] = side
            G.grid_build(sim.fields.swarm, sim.fields.grid, sim.n, ctl.grid_cell(), 0.0)
            assert int(sim.fields.grid.meta[0]) == 2
            assert 1.0 / float(sim.fields.grid.fmeta[0]) == pytest.approx(side)
            ctl.forces(sim.n, sim.n_active, True)
            got.append((slots(sim, sim.fields.swarm.f), slots(sim, sim.fields.swarm.w_obs)))
        tf, tw = TOL[sim.cfg.precision]["forces"], TOL[sim.cfg.precision]["energies"]
        for f, w in got[1:]:
            np.testing.assert_allclose(f, got[0][0], rtol=tf, atol=tf * np.abs(got[0][0]).max())
            np.testing.assert_allclose(w, got[0][1], rtol=tw, atol=tw * np.abs(got[0][1]).max())
    finally:
        sim.release()
