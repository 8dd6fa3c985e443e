"""The multi-layer graph: coverage, sizes, determinism, contiguity, tightness."""

import numpy as np
import pytest

from taichi_swarm.topology import build_topology, hilbert_keys, subgroup_tightness

from conftest import scatter


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 7, 10, 26, 27, 28, 81, 100, 1000])
@pytest.mark.parametrize("N0", [1, 2, 3])
def test_every_uav_in_exactly_one_group_per_level(n, N0):
    x = scatter(n, 25.0 * np.sqrt(n / 27), seed=n)
    topo = build_topology(x, N0)
    topo.check()
    g = N0 + 1
    assert np.array_equal(np.sort(topo.order), np.arange(n))
    below = n
    for m in range(1, topo.n_layers + 1):
        sizes = np.diff(topo.child_ptr[m - 1])
        assert sizes.sum() == below
        if below < g:
            assert sizes.tolist() == [below]
        elif g == 2:
            assert sizes.min() >= 2 and sizes.max() <= 3
        else:
            assert sizes.min() >= 2 and sizes.max() <= g
            if g == 3:
                assert sizes.min() >= 2          # pairs and triangles: all realizable
        assert sizes.max() - sizes.min() <= 1
        below = sizes.size
    assert below == 1
    # each level-m node's UAVs are a contiguous range of slots
    for m in range(topo.n_layers + 1):
        anc = topo.ancestor_of_slots(m)
        assert np.all(np.diff(anc) >= 0)


@pytest.mark.parametrize("n,L", [(27, 3), (28, 4), (57, 4), (81, 4), (82, 5), (1000, 7)])
def test_layer_count_is_ceil_log_g(n, L):
    assert build_topology(scatter(n, 30.0, 2), 2).n_layers == L


def test_power_of_g_gives_full_tree():
    topo = build_topology(scatter(81, 40.0, 1), 2)
    assert topo.n_layers == 4
    for m in range(1, 5):
        assert np.all(np.diff(topo.child_ptr[m - 1]) == 3)


def test_deterministic():
    x = scatter(500, 100.0, 3)
    a, b = build_topology(x, 2), build_topology(x.copy(), 2)
    assert np.array_equal(a.order, b.order)
    assert all(np.array_equal(p, q) for p, q in zip(a.child_ptr, b.child_ptr))


def test_groups_are_local():
    # four well separated clusters of three: each cluster is one subgroup
    centres = np.array([[0, 0], [100, 0], [0, 100], [100, 100]], float)
    x = np.concatenate([c + np.random.default_rng(0).normal(0, 0.5, (3, 2)) for c in centres])
    sub = build_topology(x, 2).subgroup_of_ids()
    for c in range(4):
        assert len(set(sub[3 * c: 3 * c + 3])) == 1


def test_far_outlier_and_coincident_points():
    x = scatter(300, 30.0, 5)
    x[7] = [1e7, -1e7]
    x[10:20] = x[10]
    topo = build_topology(x, 2)
    topo.check()


def test_tighter_than_greedy_nearest_neighbour():
    from taichi_swarm.reference import greedy_nn_grouping

    x = scatter(3000, 25.0 * np.sqrt(3000 / 27), 11)
    ours = subgroup_tightness(x, build_topology(x, 2).subgroup_of_ids())
    greedy = subgroup_tightness(x, greedy_nn_grouping(x, 3))
    assert ours <= 1.10 * greedy, (ours, greedy)


def test_hilbert_keys_are_a_curve():
    # consecutive keys on a full 8x8 lattice are unit steps apart
    g = np.stack(np.meshgrid(np.arange(8), np.arange(8)), -1).reshape(-1, 2).astype(float)
    k = hilbert_keys(g, bits=3)
    assert sorted(k.tolist()) == list(range(64))
    path = g[np.argsort(k)]
    assert np.all(np.abs(np.diff(path, axis=0)).sum(1) == 1)


@pytest.mark.parametrize("lost", [1, 2, 7])
def test_repair_keeps_intact_subgroups(lost):
    x = scatter(243, 60.0, 8)
    topo = build_topology(x, 2)
    sub = topo.subgroup_of_ids()
    rng = np.random.default_rng(lost)
    gone = rng.choice(243, lost, replace=False)
    alive = np.setdiff1d(np.arange(243), gone)
    damaged = np.unique(sub[gone])
    keep = np.where(np.isin(sub[alive], damaged), -1, sub[alive])
    new = build_topology(x[alive], 2, keep_subgroups=keep)
    new.check()
    new_sub = new.subgroup_of_ids()
    kept = np.unique(keep[keep >= 0])
    preserved = 0
    for k in kept:
        members = np.nonzero(keep == k)[0]
        g = new_sub[members[0]]
        if np.all(new_sub[members] == g) and np.sum(new_sub == g) == members.size:
            preserved += 1
    n_free = int(np.sum(keep < 0))
    # every intact subgroup survives, except the one a single leftover UAV is regrouped with
    assert preserved >= kept.size - (1 if n_free == 1 else 0)
    assert preserved < kept.size + 1
    sizes = np.bincount(new_sub)
    assert sizes.min() >= 2 and sizes.max() <= 3
