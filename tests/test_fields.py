"""kernels/fields.py: capacity classes. Fine classes above 2^20 slots change memory only:
the neighbour grid's bucket count and the metric blocks stay those of the power of two."""

import numpy as np
import pytest

from taichi_swarm.kernels.fields import (FINE_CLASSES_ABOVE, GridFields, capacity_for, metric_block,
                                         power_of_two_for)

SIZES = [1, 27, 1023, 1024, 1025, 30000, 2**20 - 1, 2**20, 2**20 + 1, 1_300_000, 1_572_864,
         1_572_865, 2**21, 3_000_000, 10**7, 2**24, 2**24 + 1, 10**8]


@pytest.mark.parametrize("n", SIZES)
def test_capacity_classes(n):
    cap, p2 = capacity_for(n), power_of_two_for(n)
    assert p2 >= max(n, 1024) and p2 & (p2 - 1) == 0 and (p2 == 1024 or p2 // 2 < n)
    assert cap >= n and power_of_two_for(cap) == p2       # the same octave as before
    if p2 <= FINE_CLASSES_ABOVE:
        assert cap == p2
    else:                                                  # a quarter of the octave at most
        assert (cap - p2 // 2) % (p2 // 8) == 0 and cap - n < p2 // 8
    assert capacity_for(cap) == cap                        # a class is its own class


def test_ten_million_in_quarter_octaves():
    assert capacity_for(10**7) == 10_485_760 and power_of_two_for(10**7) == 2**24
    assert capacity_for(2**20) == 2**20 and capacity_for(2**20 + 1) == 1_310_720


def test_metric_blocks_and_buckets_follow_the_power_of_two(backend):
    # what a fine class must not change: the metric sums' block size (their order) and
    # the grid's bucket count (a mask)
    for n in SIZES:
        assert metric_block(capacity_for(n)) == metric_block(power_of_two_for(n))
    gd = GridFields(3072)                                  # not a power of two itself
    assert gd.T == 4096 * GridFields.BUCKETS_PER_UAV and gd.T & (gd.T - 1) == 0


FINE_CASES = {     # name: (positions, the dense grid's cells)
    "sparse": (lambda rng: rng.uniform(0, 60.0, (1500, 2)), 30 * 30),     # 1 block of 2
    "one_block_exactly": (lambda rng: np.concatenate(                      # start[1024]
        [[[0.0, 0.0], [62.0, 62.0]], rng.uniform(0, 62.0, (1498, 2))]), 32 * 32),
    "space": (lambda rng: rng.uniform(0, 10.0, (1500, 3)), 5 * 5 * 5),
}


@pytest.mark.parametrize("case", [pytest.param(c, marks=pytest.mark.slow) if c == "space" else c
                                  for c in FINE_CASES])      # space: 13 s
def test_a_fine_class_grid_and_forces(backend, monkeypatch, case):
    # fine classes from 1024 slots on, so that a small swarm gets one: 1500 UAVs in 1536
    # slots, 2048 buckets (2 blocks), a dense grid sized for 1536 cells and a layer graph
    # in 1024 rows. The dense grids here use one block: its passes leave the other alone,
    # which holds garbage, then a folded grid's counts. Over dense -> folded -> dense
    # builds every query finds what brute force finds, and forces and metrics equal
    # those of the power-of-two class to float32 rounding (a different cell side can
    # change which subgroups take the one-walk path: the same sums, compiled apart).
    import taichi_swarm.kernels.fields as F
    import taichi_swarm.kernels.limits as L
    from taichi_swarm.kernels import grid as G
    from conftest import brute_neighbours, make_sim, slots

    make_x, cells = FINE_CASES[case]
    x = make_x(np.random.default_rng(4))
    ref = make_sim(x)
    try:
        assert ref.fields.cap == 2048 and ref.fields.grid.T == 2048
        ref.compute_forces(with_metrics=True)
        f_ref, m_ref = slots(ref, ref.fields.swarm.f), ref.metrics()
    finally:
        ref.release()
    monkeypatch.setattr(L, "FINE_CLASSES_ABOVE", 1024)
    monkeypatch.setattr(F, "GRAPH_CLASSES_ABOVE", 1024)
    sim = make_sim(x)
    try:
        gd = sim.fields.grid
        assert (sim.fields.cap, gd.T, gd.TD, sim.fields.graph.cap) == (1536, 2048, 1536, 1024)
        gd.count.from_numpy(np.full(gd.T, 7777, np.int32))       # garbage everywhere
        gd.start.from_numpy(np.full(gd.T + 1, 99999, np.int32))
        far = x.copy()
        far[7] = 1e6
        r0 = sim.cfg.model.r0
        for pos, mode in ((x, G.DENSE), (far, G.FOLDED), (x, G.DENSE)):
            sim.set_state(pos, np.zeros_like(pos), np.zeros(len(pos)))
            sim.compute_forces(with_metrics=True)
            assert int(gd.meta[0]) == mode
            if mode == G.DENSE:
                nz = int(gd.meta[6]) if x.shape[1] == 3 else 1
                assert int(gd.meta[3]) * int(gd.meta[4]) * nz == cells
            assert int(gd.meta[7]) == (1 if mode == G.DENSE else 2)
            cnt = np.zeros(sim.n, np.int32)
            ids = np.zeros(sim.n, np.int64)
            G.grid_neighbours(sim.fields.swarm, gd, sim.n, r0, cnt, ids)
            want_cnt, want_ids, _ = brute_neighbours(slots(sim, sim.fields.swarm.x), r0)
            np.testing.assert_array_equal(cnt, want_cnt)
            np.testing.assert_array_equal(ids, want_ids)
        f = slots(sim, sim.fields.swarm.f)
        np.testing.assert_allclose(f, f_ref, rtol=1e-5, atol=1e-5 * np.abs(f_ref).max())
        m = sim.metrics()
        assert m.keys() == m_ref.keys()
        for k in m:
            if isinstance(m[k], float) and m[k] == m[k]:
                assert m[k] == pytest.approx(m_ref[k], rel=1e-5, abs=1e-9), k
            else:
                assert m[k] == m_ref[k], k
    finally:
        sim.release()


def test_a_reused_set_keeps_one_graph_container_per_size(backend, monkeypatch):
    # above the fine-class threshold the graph's container follows the node count; a
    # set reused for a smaller graph takes the container it has, not a new one
    import taichi_swarm.kernels.fields as F
    import taichi_swarm.kernels.limits as L

    monkeypatch.setattr(L, "FINE_CLASSES_ABOVE", 1024)
    monkeypatch.setattr(F, "GRAPH_CLASSES_ABOVE", 1024)
    fs = F.FieldSet(1536)
    caps = []
    for nodes in (700, 300, 1200, 700, 1535):
        fs.size_graph(nodes)
        caps.append(fs.graph.cap)
        assert fs.graph.cap >= nodes
    assert caps == [1024, 1024, 1280, 1024, 1536] and sorted(fs._graphs) == [1024, 1280, 1536]
    small = F.FieldSet(1024)                 # at or below the threshold: the set's own
    small.size_graph(100)
    assert small.graph.cap == 1024


def test_graph_classes_below_the_fine_classes(backend, monkeypatch):
    # a set of 4096 slots (a power of two: no fine UAV class) above the graph threshold
    # keeps its graph in the quarter-octave class of the node count
    import taichi_swarm.kernels.fields as F

    monkeypatch.setattr(F, "GRAPH_CLASSES_ABOVE", 2048)
    fs = F.FieldSet(4096)
    fs.size_graph(2049)                        # just over half: 2560 rows, not 4096
    assert fs.graph.cap == 2560 and fs.cap == 4096
    assert F.quarter_octave_for(524294) == 655360 and F.quarter_octave_for(700) == 1024


@pytest.mark.parametrize("dim", [2, 3])
def test_uploads_copy_every_array_bit_for_bit(precise_backend, dim):
    # kernels/upload.py fills the containers with one kernel each: every value arrives
    # exactly, in both precisions and dimensions
    from conftest import make_sim, scatter

    n = 300
    x = scatter(n, 30.0, 3)
    if dim == 3:
        x = np.column_stack([x, np.linspace(0.0, 5.0, n)])
    discs = [[10.0, 20.0, 3.0], [-5.0, 7.5, 1.25]]
    sim = make_sim(x, 2, precision=precise_backend.precision,
                   obstacles={"discs": discs, **({"floor": True, "floor_z": -2.5}
                                                 if dim == 3 else {})})
    try:
        ft = np.float32 if sim.cfg.precision == "f32" else np.float64
        rng = np.random.default_rng(0)
        xs, vs = (rng.normal(0.0, s, (n, dim)).astype(ft).astype(np.float64) for s in (50, 3))
        ps = rng.uniform(-3.0, 3.0, n).astype(ft).astype(np.float64)
        sim.set_state(xs, vs, ps)
        st = sim.state()
        assert np.array_equal(st.x, xs) and np.array_equal(st.v, vs)
        assert np.array_equal(st.psi, ps)
        ctl, topo = sim.controller, sim.topology
        g, mp = sim.fields.graph, sim.fields.metrics
        off = ctl.level_off
        for m in range(1, sim.L + 1):
            base = off[m - 1] if m >= 2 else 0
            sl = slice(off[m], off[m + 1])
            assert np.array_equal(g.clo.to_numpy()[sl], base + topo.child_ptr[m - 1][:-1])
            assert np.array_equal(g.chi.to_numpy()[sl], base + topo.child_ptr[m - 1][1:])
            assert np.all(g.level.to_numpy()[sl] == m)
            assert np.all(g.r.to_numpy()[sl] == ft(sim.r_layer[m - 1]))
            assert np.array_equal(g.size.to_numpy()[sl], np.diff(topo.uav_ptr(m)).astype(ft))
            parent = g.parent.to_numpy()[sl]
            if m < sim.L:
                assert np.array_equal(parent, off[m + 1] + topo.parent(m + 1))
            else:
                assert np.all(parent == -1)
        assert list(g.level_off.to_numpy()[: sim.L + 2]) == list(off)
        B, first = mp.BLOCK, ctl.level_blocks
        assert list(mp.level_blk.to_numpy()[: len(first)]) == list(first)
        lo, hi, lev = (f.to_numpy() for f in (mp.blk_lo, mp.blk_hi, mp.blk_level))
        for m in range(1, sim.L + 1):
            blocks = slice(first[m], first[m + 1])
            starts = np.arange(off[m], off[m + 1], B)
            assert np.array_equal(lo[blocks], starts)
            assert np.array_equal(hi[blocks], np.minimum(starts + B, off[m + 1]))
            assert np.all(lev[blocks] == m)
        assert np.array_equal(sim.fields.swarm.sub.to_numpy()[:n], ctl.group_of_slots())
        rows = sim.fields.obstacles.disc.to_numpy()
        cols = [0, 1, 2] if dim == 2 else [0, 1, 3]
        assert np.array_equal(rows[:2][:, cols], np.asarray(discs, ft))
        floor = list(sim.fields.obstacles.floor.to_numpy())
        assert floor == ([1.0, -2.5] if dim == 3 else [0.0, 0.0])
        from taichi_swarm.kernels.upload import swarm_state

        with pytest.raises(ValueError, match="shape"):      # as from_numpy, never silent
            swarm_state(sim.fields.swarm, np.zeros((n, dim), ft), np.zeros((n, dim), ft),
                        np.zeros(n, ft))
    finally:
        sim.release()
