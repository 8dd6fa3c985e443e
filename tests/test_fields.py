"""kernels/fields.py: capacity classes. Fine classes above 2^20 slots change memory only:
the neighbour grid's bucket count and the metric blocks stay those of the power of two."""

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


def test_a_fine_class_grid_and_forces(backend, monkeypatch):
    # fine classes from 1024 slots on, so that a small swarm gets one: 1500 UAVs in 1536
    # slots, 2048 buckets, a dense grid sized for 1536 cells and a layer graph in 1024
    # rows. Over dense -> folded -> dense builds (the blocks a dense grid leaves alone keep
    # the folded grid's counts) every query finds what brute force finds, and forces and
    # metrics equal those of the power-of-two class to float32 rounding (the larger cells
    # change which subgroups take the one-walk path: the same sums, compiled apart).
    import numpy as np

    import taichi_swarm.kernels.fields as F
    from taichi_swarm.kernels import grid as G
    from conftest import brute_neighbours, make_sim, scatter, slots

    x = scatter(1500, 180.0, 4)
    ref = make_sim(x)
    try:
        assert ref.fields.cap == 2048 and ref.fields.grid.T == 2048
        ref.compute_forces(with_metrics=True)
        f_ref, m_ref = slots(ref, ref.fields.swarm.f), ref.metrics()
    finally:
        ref.release()
    monkeypatch.setattr(F, "FINE_CLASSES_ABOVE", 1024)
    sim = make_sim(x)
    try:
        gd = sim.fields.grid
        assert (sim.fields.cap, gd.T, gd.TD, sim.fields.graph.cap) == (1536, 2048, 1536, 1024)
        far = x.copy()
        far[7] = [1e6, -3e5]
        r0 = sim.cfg.model.r0
        for pos, mode in ((x, G.DENSE), (far, G.FOLDED), (x, G.DENSE)):
            sim.set_state(pos, np.zeros_like(pos), np.zeros(len(pos)))
            sim.compute_forces(with_metrics=True)
            assert int(gd.meta[0]) == mode
            assert int(gd.meta[7]) == (2 if mode == G.FOLDED else -(-int(gd.meta[3]) * int(gd.meta[4]) // 1024))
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
