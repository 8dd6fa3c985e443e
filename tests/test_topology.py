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
    assert preserved == kept.size - (1 if n_free == 1 else 0)
    sizes = np.bincount(new_sub)
    assert sizes.min() >= 2 and sizes.max() <= 3


def hilbert_per_level(p, bits):
    """Reference: the Hilbert index one curve level at a time (rotating the quadrant)."""
    lo = p.min(axis=0)
    span = float(np.max(p.max(axis=0) - lo))
    side = 1 << bits
    q = np.floor((p - lo) / span * (side - 1)).astype(np.int64)
    out = []
    for x, y in q.tolist():
        d, s = 0, side >> 1
        while s > 0:
            rx, ry = int(x & s > 0), int(y & s > 0)
            d += s * s * ((3 * rx) ^ ry)
            if ry == 0:
                if rx == 1:
                    x, y = s - 1 - x, s - 1 - y
                x, y = y, x
            s >>= 1
        out.append(d)
    return np.asarray(out, np.int64)


@pytest.mark.parametrize("bits", [1, 3, 4, 5, 6, 8, 9, 14, 16, 17, 30, 31])
def test_hilbert_keys_equal_the_per_level_walk(bits):
    rng = np.random.default_rng(bits)
    p = np.concatenate([rng.random((3000, 2)) * 40.0,
                        [[0, 0], [40, 40], [0, 40], [40, 0], [20, 20]]])
    np.testing.assert_array_equal(hilbert_keys(p, bits), hilbert_per_level(p, bits))


@pytest.mark.parametrize("dim,bits", [(2, 0), (2, 32), (3, 0)])
def test_hilbert_keys_refuse_bits_they_cannot_hold(dim, bits):
    from taichi_swarm.topology import hilbert_keys_3d

    p = np.random.default_rng(0).random((10, dim))
    with pytest.raises(ValueError, match="bits must be 1.."):
        hilbert_keys(p, bits) if dim == 2 else hilbert_keys_3d(p, bits)


def refine_by_enumeration(pos, w, seq, sizes, start):
    """Reference for the pair refinement: every split of a run pair costed one by one
    (sum of weighted squared distances to the weighted centroids), the first cheapest
    taken; a split must beat the identity by more than rounding."""
    from itertools import combinations

    ptr = np.concatenate([[0], np.cumsum(sizes)])
    for r in range(start, sizes.shape[0] - 1, 2):
        s1, s2 = int(sizes[r]), int(sizes[r + 1])
        if s1 + s2 > 10:
            continue
        members = seq[ptr[r]: ptr[r] + s1 + s2].copy()

        def cost(idx):
            q, ww = pos[members[list(idx)]], w[members[list(idx)]]
            c = (ww[:, None] * q).sum(0) / ww.sum()
            return float((ww * ((q - c) ** 2).sum(1)).sum())

        rest = lambda c: [i for i in range(s1 + s2) if i not in c]      # noqa: E731
        costs = [cost(c) + cost(rest(c)) for c in combinations(range(s1 + s2), s1)]
        best = int(np.argmin(costs))
        if best and costs[best] < costs[0] * (1 - 1e-9):
            c = list(combinations(range(s1 + s2), s1))[best]
            seq[ptr[r]: ptr[r] + s1 + s2] = np.concatenate([members[list(c)],
                                                            members[rest(c)]])


@pytest.mark.parametrize("n,N0,dim", [(201, 1, 2), (301, 2, 2), (402, 3, 2), (503, 4, 2),
                                       (301, 2, 3), (503, 4, 3)])      # runs of two sizes
@pytest.mark.parametrize("weights", ["equal", "equal_3", "unequal"])
def test_refinement_takes_the_cheapest_split(n, N0, dim, weights):
    """The batched split costs pick the same partitions as costing each split alone, with
    the weights of level 1 (all equal, its own form of the costs) and of the levels above."""
    from taichi_swarm import topology as T

    x = scatter(n, 25.0 * np.sqrt(n / 27), n + N0, dim) + 1e4      # far from the origin
    w = {"equal": np.full(n, 1.0), "equal_3": np.full(n, 3.0),      # level 1; a level of g^m
         "unequal": np.random.default_rng(n).uniform(1, 4, n)}[weights]    # the levels above
    sizes = T._group_sizes(n, N0 + 1)
    resplit = 0
    for start in (0, 1):
        seq = np.argsort(hilbert_keys(x), kind="stable")
        want = seq.copy()
        refine_by_enumeration(x, w, want, sizes, start)
        T._refine_pairs(tuple(x[:, d].copy() for d in range(x.shape[1])), w, seq, sizes, start)
        ptr = np.concatenate([[0], np.cumsum(sizes)])
        got_groups = [frozenset(seq[a:b].tolist()) for a, b in zip(ptr[:-1], ptr[1:])]
        want_groups = [frozenset(want[a:b].tolist()) for a, b in zip(ptr[:-1], ptr[1:])]
        assert got_groups == want_groups
        unsplit = np.argsort(hilbert_keys(x), kind="stable")
        resplit += sum(g != frozenset(unsplit[a:b].tolist())
                       for g, a, b in zip(got_groups, ptr[:-1], ptr[1:]))
    assert resplit > n // (10 * (N0 + 1))          # the re-splits were exercised


@pytest.mark.parametrize("weights", ["equal", "unequal"])
def test_refinement_leaves_members_at_one_point_as_they_are(weights):
    # every split of such a pair costs the same (0): rounding must not re-split it
    from taichi_swarm import topology as T

    n, N0 = 500, 4                                   # runs of five, two at each point
    x = np.full((n, 2), 0.1) + np.repeat(np.arange(n // 10), 10)[:, None] * 7.3
    w = np.full(n, 1.0) if weights == "equal" else np.random.default_rng(1).uniform(1, 4, n)
    sizes = T._group_sizes(n, N0 + 1)
    for start in (0, 1):
        seq = np.arange(n)
        T._refine_pairs(tuple(x[:, d].copy() for d in range(2)), w, seq, sizes, start)
        np.testing.assert_array_equal(seq, np.arange(n))      # ten UAVs at each point


@pytest.mark.parametrize("ties", [False, True])
def test_curve_order_is_the_stable_argsort(ties):
    # the unstable sort is taken only where it cannot differ from the stable one
    from taichi_swarm.topology import curve_order

    rng = np.random.default_rng(3)
    keys = rng.integers(0, 50 if ties else 2**62, 20000)
    assert np.array_equal(curve_order(keys), np.argsort(keys, kind="stable"))


def reference_topology(x, N0, keep=None):
    """The layer graph built the plain way (stable argsorts, np.lexsort, the re-splits on
    the nodes' own arrays): what build_topology's faster bookkeeping must reproduce."""
    from taichi_swarm import topology as T

    def level(pos, w):
        if keep is not None and not parents:
            return T._group_keeping(pos, keep, N0 + 1, True)
        k = pos.shape[0]
        seq = np.argsort(hilbert_keys(pos), kind="stable")
        sizes = T._group_sizes(k, N0 + 1)
        cols = tuple(pos[:, d].copy() for d in range(pos.shape[1]))
        for start in (0, 1, 0, 1):
            T._refine_pairs(cols, w, seq, sizes, start)
        parent = np.empty(k, np.int64)
        parent[seq] = np.repeat(np.arange(sizes.shape[0]), sizes)
        rank = np.empty(k, np.int64)
        rank[seq] = np.arange(k)
        return parent, rank

    pos, w, parents, ranks = np.asarray(x, float), np.ones(len(x)), [], []
    while pos.shape[0] > 1:
        parent, rank = level(pos, w)
        parents.append(parent)
        ranks.append(rank)
        q = parent.max() + 1
        nw = np.bincount(parent, weights=w, minlength=q)
        pos = np.stack([np.bincount(parent, weights=w * pos[:, d], minlength=q)
                        for d in range(pos.shape[1])], 1) / nw[:, None]
        w = nw
    label, ptrs = np.zeros(1, np.int64), []
    for m in range(len(parents), 0, -1):
        par = label[parents[m - 1]]
        seq = np.lexsort((ranks[m - 1], par))
        label = np.empty_like(seq)
        label[seq] = np.arange(seq.shape[0])
        ptrs.append(np.concatenate([[0], np.cumsum(np.bincount(par, minlength=par.max() + 1))]))
    return np.argsort(label, kind="stable"), ptrs[::-1]


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("N0", [1, 2, 3, 4])
@pytest.mark.parametrize("case", ["scatter", "ties", "keep"])
def test_build_equals_the_plain_reference(dim, N0, case, monkeypatch):
    # small re-split batches, so that a level spans several of them
    from taichi_swarm import topology as T

    monkeypatch.setattr(T, "REFINE_CHUNK", 7)
    rng = np.random.default_rng(10 * N0 + dim)
    n = 700
    x = rng.uniform(0, 60.0, (n, dim))
    keep = None
    if case == "ties":                      # repeated points: equal Hilbert keys
        x = rng.integers(0, 6, (n, dim)).astype(float)
    elif case == "keep":                    # a repair: 10% of the UAVs regrouped
        keep = np.arange(n) // (N0 + 1)
        keep[rng.choice(n, n // 10, replace=False)] = -1
    got = build_topology(x, N0, keep_subgroups=keep)
    order, ptrs = reference_topology(x, N0, keep)
    np.testing.assert_array_equal(got.order, order)
    assert len(got.child_ptr) == len(ptrs)
    for a, b in zip(got.child_ptr, ptrs):
        np.testing.assert_array_equal(a, b)
