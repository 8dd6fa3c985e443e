"""The multi-layer graph (docs/model.md section 2), built by proximity in O(n log n).

Level 0 nodes are the UAVs. Each level-m node groups ``g = N0 + 1`` (up to
``2g - 1``) level-(m-1) nodes that are close together: the nodes of a level
are sorted along a Hilbert curve (2-D or 3-D) through their centroids and cut into runs,
then each pair of neighbouring runs is re-split if that makes both tighter.
Levels are built until one node holds the whole swarm.

Sizes when ``n`` is not a power of ``g``: a level of ``k`` nodes gets
``ceil(k / g)`` groups whose sizes differ by at most one, so every group has
at least 2 and at most ``g`` members (for g = 3: pairs and triangles, which
can all sit at their desired distances; a level of ``k < g`` nodes is one
group) and no node is ever alone in a layer; hence ``L = ceil(log_g n)``. For
``N0 = 1`` (g = 2) that would leave lone nodes, so there a level gets
``k // 2`` groups of 2 or 3.

The result is stored in *hierarchy order*: UAVs are relabelled so that every
node at every level owns a contiguous range of UAV slots, and the children of
a node are a contiguous range of the level below. ``order[slot]`` is the
original UAV id (row of the input positions) held in that slot.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from itertools import combinations

import numpy as np

HILBERT_BITS = 31


@dataclass(frozen=True)
class Topology:
    """The layer graph in hierarchy order.

    order: (n,) int64, slot -> original UAV id.
    child_ptr: child_ptr[m - 1] for level m = 1..L is an (n_m + 1,) int64 array;
        the children of level-m node k are level-(m-1) nodes
        ``child_ptr[m-1][k] : child_ptr[m-1][k+1]`` (level 0 = UAV slots).
    g: nominal group size N0 + 1.
    """

    order: np.ndarray
    child_ptr: tuple[np.ndarray, ...]
    g: int

    @property
    def n(self) -> int:
        return int(self.order.shape[0])

    @property
    def n_layers(self) -> int:
        """L: number of layers (= number of levels above the UAVs)."""
        return len(self.child_ptr)

    def level_size(self, m: int) -> int:
        """Number of nodes at level m (level 0: n)."""
        return self.n if m == 0 else int(self.child_ptr[m - 1].shape[0] - 1)

    def uav_ptr(self, m: int) -> np.ndarray:
        """(n_m + 1,) int64: level-m node k owns UAV slots ``ptr[k]:ptr[k+1]``."""
        ptr = np.arange(self.n + 1, dtype=np.int64)
        for lev in range(1, m + 1):
            ptr = ptr[self.child_ptr[lev - 1]]
        return ptr

    def parent(self, m: int) -> np.ndarray:
        """(n_{m-1},) int64: index of the level-m parent of every level-(m-1) node."""
        cp = self.child_ptr[m - 1]
        return np.repeat(np.arange(cp.shape[0] - 1, dtype=np.int64), np.diff(cp))

    def ancestor_of_slots(self, m: int) -> np.ndarray:
        """(n,) int64: level-m ancestor of every UAV slot (m = 0: the slot itself)."""
        ptr = self.uav_ptr(m)
        return np.repeat(np.arange(ptr.shape[0] - 1, dtype=np.int64), np.diff(ptr))

    def subgroup_of_ids(self) -> np.ndarray:
        """(n,) int64: level-1 subgroup of every UAV by original id (-1 when L = 0)."""
        out = np.full(self.n, -1, dtype=np.int64)
        if self.n_layers:
            out[self.order] = self.ancestor_of_slots(1)
        return out

    def to_npz_dict(self) -> dict[str, np.ndarray]:
        """Arrays for the topology file: order, g, and parent_m for m = 1..L.

        ``parent_1`` is indexed by original UAV id; ``parent_m`` (m >= 2) by
        level-(m-1) node index (hierarchy labels).
        """
        d: dict[str, np.ndarray] = {"order": self.order, "g": np.int64(self.g),
                                    "n_layers": np.int64(self.n_layers)}
        for m in range(1, self.n_layers + 1):
            d[f"parent_{m}"] = self.subgroup_of_ids() if m == 1 else self.parent(m)
        return d

    def check(self) -> None:
        """Raise AssertionError unless every UAV is in exactly one node per level (a flat
        controller's topology, an order and no level, passes when the order is a permutation)."""
        assert np.array_equal(np.sort(self.order), np.arange(self.n))
        if not self.child_ptr:
            return
        below = self.n
        for m, cp in enumerate(self.child_ptr, start=1):
            assert cp[0] == 0 and cp[-1] == below, f"level {m} does not cover level {m - 1}"
            sizes = np.diff(cp)
            assert np.all(sizes >= 1), f"empty group at level {m}"
            if below >= 2:
                assert np.all(sizes >= 2), f"lone node at level {m}"
            below = cp.shape[0] - 1
        assert below == 1 or self.n <= 1


# ---------------------------------------------------------------------------

HILBERT_CHUNK = 8        # curve levels per table lookup in :func:`hilbert_keys` (a 1 MB table)


@functools.lru_cache(maxsize=None)
def _hilbert_table(k: int) -> np.ndarray:
    """The Hilbert curve k levels at a time: for a state (bit 1: x and y swapped, bit 0:
    both complemented) and k bits of x and of y, the curve's 2k bits d and the next state,
    as ``(d << 2) | state`` (int32); index ``(state << 2k) | (x_bits << k) | y_bits``.
    Up to 4 levels every entry walks its levels (all entries at once); more levels are
    the table of the top k - 4 levels followed by that of 4 levels."""
    idx = np.arange(4 << (2 * k), dtype=np.int32)
    swap, comp = (idx >> (2 * k + 1)) & 1, (idx >> (2 * k)) & 1
    xc, yc = (idx >> k) & ((1 << k) - 1), idx & ((1 << k) - 1)
    if k > 4:
        hi = k - 4
        top = _hilbert_table(hi)[(idx >> (2 * k) << (2 * hi)) | ((xc >> 4) << hi) | (yc >> 4)]
        low = _hilbert_table(4)[((top & 3) << 8) | ((xc & 15) << 4) | (yc & 15)]
        table = (((top >> 2) << 10) | low).astype(np.int32)   # d_top << 8, then d_low, state
    else:
        d = np.zeros_like(idx)
        for lev in range(k - 1, -1, -1):
            bx, by = (xc >> lev) & 1, (yc >> lev) & 1
            rx = np.where(swap == 1, by, bx) ^ comp
            ry = np.where(swap == 1, bx, by) ^ comp
            d = (d << 2) | ((3 * rx) ^ ry)
            turn = ry == 0                       # the quadrant's rotation
            comp = np.where(turn, comp ^ rx, comp)
            swap = np.where(turn, swap ^ 1, swap)
        table = ((d << 2) | (swap << 1) | comp).astype(np.int32)
    table.flags.writeable = False                                # cached: shared by every call
    return table


HILBERT_BITS_3D = 21     # 3 x 21 bits of the 3-D curve fit in an int64


def _spread3(v: np.ndarray) -> np.ndarray:
    """(k,) int64 with bit b of v (k,) int32 (below 2^21) moved to bit 3b."""
    v = v.astype(np.int64)
    for shift, keep in ((32, 0x1F00000000FFFF), (16, 0x1F0000FF0000FF), (8, 0x100F00F00F00F00F),
                        (4, 0x10C30C30C30C30C3), (2, 0x1249249249249249)):
        v = (v | (v << shift)) & keep
    return v


def hilbert_keys_3d(p: np.ndarray, bits: int = HILBERT_BITS_3D) -> np.ndarray:
    """Hilbert-curve index of points (k, 3) f64 in their bounding cube, (k,) int64.

    Skilling's transform (J. Skilling, "Programming the Hilbert curve", AIP Conf. Proc.
    707, 2004): the quantised coordinates are turned into the curve's transposed index
    one bit level at a time, for all points at once (branch-free, in place on int32),
    then their bits are interleaved (bit b of axis i to bit 3b + 2 - i). bits: 1..21."""
    if not 1 <= bits <= HILBERT_BITS_3D:
        raise ValueError(f"hilbert_keys_3d: bits must be 1..{HILBERT_BITS_3D}, got {bits}")
    lo = p.min(axis=0)
    span = float(np.max(p.max(axis=0) - lo))
    if span <= 0:
        return np.zeros(p.shape[0], dtype=np.int64)
    side = 1 << bits
    q3 = np.floor((p - lo) / span * (side - 1)).astype(np.int32)
    X = [np.ascontiguousarray(q3[:, i]) for i in range(3)]
    for lev in range(bits - 1, 0, -1):         # undo the excess work of the Gray code
        mask = np.int32((1 << lev) - 1)        # the bits below this level
        X[0] ^= ((X[0] >> lev) & 1) * mask     # axis 0's bit set: invert axis 0 below it
        for i in (1, 2):                       # axis i's bit set: invert axis 0 below it,
            bit = (X[i] >> lev) & 1            # else exchange the two axes' lower bits
            t = (X[0] ^ X[i]) & mask
            t *= 1 - bit
            X[0] ^= bit * mask
            X[0] ^= t
            X[i] ^= t
    X[1] ^= X[0]                               # Gray encode
    X[2] ^= X[1]
    t = np.zeros_like(X[0])
    for lev in range(bits - 1, 0, -1):
        t ^= ((X[2] >> lev) & 1) * np.int32((1 << lev) - 1)
    return (_spread3(X[0] ^ t) << 2) | (_spread3(X[1] ^ t) << 1) | _spread3(X[2] ^ t)


def hilbert_keys(p: np.ndarray, bits: int = HILBERT_BITS) -> np.ndarray:
    """Hilbert-curve index of points (k, 2) f64 in their bounding square, (k,) int64
    (points (k, 3): :func:`hilbert_keys_3d`).

    The points are quantised to a 2^bits grid over the square; the curve is walked
    HILBERT_CHUNK levels per step through :func:`_hilbert_table`."""
    if p.shape[1] == 3:
        return hilbert_keys_3d(p, min(bits, HILBERT_BITS_3D))
    if not 1 <= bits <= HILBERT_BITS:            # 2 bits per level in a non-negative int64
        raise ValueError(f"hilbert_keys: bits must be 1..{HILBERT_BITS}, got {bits}")
    lo = p.min(axis=0)
    span = float(np.max(p.max(axis=0) - lo))
    side = 1 << bits
    if span <= 0:
        return np.zeros(p.shape[0], dtype=np.int64)
    x, y = (np.floor((p[:, a] - lo[a]) / span * (side - 1)).astype(np.int32) for a in (0, 1))
    d = np.zeros(p.shape[0], dtype=np.int64)
    state = np.zeros(p.shape[0], dtype=np.int32)
    shift = bits
    while shift > 0:
        k = shift % HILBERT_CHUNK or HILBERT_CHUNK        # the top chunk may be shorter
        shift -= k
        mask = (1 << k) - 1
        step = _hilbert_table(k)[(state << (2 * k)) | (((x >> shift) & mask) << k)
                                 | ((y >> shift) & mask)]
        d = (d << (2 * k)) | (step >> 2)
        state = step & 3
    return d


def curve_order(keys: np.ndarray) -> np.ndarray:
    """The stable argsort of ``keys`` (k,) int64: an unstable sort (about twice as fast),
    and the stable one only where two keys are equal (points in one quantisation cell),
    the one case where the two can differ."""
    seq = np.argsort(keys)
    ks = keys[seq]
    if ks.shape[0] > 1 and np.any(ks[1:] == ks[:-1]):
        seq = np.argsort(keys, kind="stable")
    return seq


def _group_sizes(k: int, g: int) -> np.ndarray:
    """Sizes of the groups of a level of k nodes: as even as possible, never 1.

    ceil(k / g) groups of g - 1 or g members (for g >= 3: every group can sit at
    its desired distances, a pair or a triangle when g = 3); for g = 2, k // 2
    groups of 2 or 3 members, since ceil would leave lone nodes.
    """
    q = -(-k // g)
    if k // q < 2:
        q = max(1, k // g)
    sizes = np.full(q, k // q, dtype=np.int64)
    sizes[: k % q] += 1
    return sizes


def _refine_pairs(cols: tuple[np.ndarray, ...], w: np.ndarray, seq: np.ndarray,
                  sizes: np.ndarray, start: int) -> None:
    """Re-split neighbouring runs (2j+start, 2j+start+1) along the curve if it helps.

    Works in place on ``seq`` (node ids along the curve); run sizes are kept.
    The cost of a run is the weighted sum of squared distances to its weighted
    centroid; the best of all splits of the two runs' members is taken.
    """
    ptr = np.concatenate([[0], np.cumsum(sizes)])
    runs = np.arange(start, sizes.shape[0] - 1, 2)
    if runs.size == 0:
        return
    kinds = sorted({int(sizes.min()), int(sizes.max())})
    assert np.all((sizes == kinds[0]) | (sizes == kinds[-1])), "runs of more than two sizes"
    # equal weights: every weight 1 at level 1 (and g^m at level m + 1 where n is a power of g)
    equal_weights = bool(np.all(w == w[0]))
    for s1 in kinds:
        for s2 in kinds:
            sel = runs[(sizes[runs] == s1) & (sizes[runs + 1] == s2)]
            if sel.size == 0 or s1 + s2 > 10:
                continue
            _refine_runs(cols, w, seq, ptr[sel], s1, s2, equal_weights)


REFINE_CHUNK = 1024      # run pairs per batch of :func:`_refine_runs`: its arrays stay in the cache
REFINE_RTOL = 1e-12      # a re-split must lower the cost by more than this fraction


@functools.lru_cache(maxsize=None)
def _split_forms(s1: int, s2: int) -> tuple[np.ndarray, ...]:
    """The splits of s1 + s2 members into runs of s1 and s2, and their costs as linear forms
    in the members' pairwise products (see :func:`_refine_runs`).

    Every split is a 0/1 mask m over the members (the identity first); for s1 = s2 only
    the splits whose first run holds member 0 (the others are the same partitions with the
    runs swapped, which the earlier split of the pair wins). With E = tot (tot + 1) / 2 pairs
    i <= k and c_ik = 1 on the diagonal, 2 off it:

    - ``iu``, ``ku``: (E,) the pairs;
    - ``equal_form``: (E, S), the cost of every split when all weights are 1, the
      coefficient of p_i . p_k: sum_i |p_i|^2 - |P_1|^2 / s1 - |P_2|^2 / s2 with P_r the
      sum of run r's positions (with equal weights w, w times the weighted cost: the same
      order of splits and the same relative gains);
    - ``quad``: (E, 2 S), |P_1|^2 for every split, then |P_2|^2, the coefficient of
      w_i w_k p_i . p_k;
    - ``both``: (tot, 2 S) float, the masks of the first runs, then of the second ones;
    - ``perms``: (S, tot) int, the member order each split gives (first run first).
    """
    tot = s1 + s2
    splits = [c for c in combinations(range(tot), s1)            # splits[0] is the identity
              if s1 != s2 or c[0] == 0]
    masks = np.zeros((len(splits), tot))
    for k, c in enumerate(splits):
        masks[k, list(c)] = 1.0
    perms = np.array([np.concatenate([np.nonzero(m)[0], np.nonzero(m == 0)[0]]) for m in masks])
    iu, ku = np.triu_indices(tot)
    diag = iu == ku
    c_ik = np.where(diag, 1.0, 2.0)
    in1 = masks[:, iu] * masks[:, ku]                             # (S, E): i and k in run 1
    in2 = (1.0 - masks[:, iu]) * (1.0 - masks[:, ku])
    equal_form = diag - c_ik * in1 / s1 - c_ik * in2 / s2
    quad = np.concatenate([c_ik * in1, c_ik * in2])
    both = np.concatenate([masks, 1.0 - masks]).T
    forms = (iu, ku, np.ascontiguousarray(equal_form.T), np.ascontiguousarray(quad.T),
             np.ascontiguousarray(both), perms)
    for a in forms:
        a.flags.writeable = False                                 # cached: shared by every call
    return forms


def _refine_runs(cols: tuple[np.ndarray, ...], w: np.ndarray, seq: np.ndarray,
                 first: np.ndarray, s1: int, s2: int, equal_weights: bool) -> None:
    """Best split of the members of each run pair starting at ``first`` (positions in seq);
    ``cols``: the nodes' coordinates, one (k,) array per axis; ``equal_weights``: all of
    ``w`` equal.

    A run's cost is sum w |p|^2 - |sum w p|^2 / sum w (the weighted sum of squared
    distances to its weighted centroid). Both terms are sums over pairs of members of
    w_i w_k p_i . p_k, so every split's costs come from one matrix product of the
    pairs' products with the forms of :func:`_split_forms` (with equal weights the cost
    itself; else |sum w p|^2 of both runs, divided by their weights). Positions are
    taken relative to each pair's first member, so the products stay small (and members
    at one point give costs of exactly 0, which no split undercuts). A split replaces
    the identity only if it is cheaper by more than REFINE_RTOL of the identity's cost
    (rounding never re-splits a pair)."""
    tot = s1 + s2
    iu, ku, cost_form, quad, both, perms = _split_forms(s1, s2)
    S = perms.shape[0]
    for c0 in range(0, first.shape[0], REFINE_CHUNK):
        idx = first[c0:c0 + REFINE_CHUNK, None] + np.arange(tot)[None, :]  # (R, tot) in seq
        members = seq[idx]
        wm = None if equal_weights else w[members]
        prod, sq = None, None                                    # (R, E), (R,)
        for c in cols:
            cm = c[members]
            pd = cm - cm[:, :1]
            if wm is not None:
                sq = (wm * pd * pd).sum(axis=1) if sq is None else sq + (wm * pd * pd).sum(axis=1)
                pd = wm * pd
            t = pd[:, iu] * pd[:, ku]
            prod = t if prod is None else prod + t
        if equal_weights:
            costs = prod @ cost_form                              # (R, S)
        else:
            part = (prod @ quad) / (wm @ both)                    # |sum w p|^2 / sum w, each run
            costs = sq[:, None] - part[:, :S] - part[:, S:]
        best = np.argmin(costs, axis=1)
        gain = costs[:, 0] - costs[np.arange(best.shape[0]), best]
        better = np.nonzero((best != 0) & (gain > REFINE_RTOL * np.abs(costs[:, 0])))[0]
        if better.size:
            seq[idx[better]] = np.take_along_axis(members[better], perms[best[better]], axis=1)


def _group_level(pos: np.ndarray, weight: np.ndarray, g: int,
                 refine: bool) -> tuple[np.ndarray, np.ndarray]:
    """(parent, rank) of the k nodes at ``pos``: their group and place along the curve."""
    k = pos.shape[0]
    seq = curve_order(hilbert_keys(pos))
    sizes = _group_sizes(k, g)
    if refine:        # on copies in curve order: the re-splits read neighbouring memory
        local = np.arange(k, dtype=np.int64)
        cols = tuple(np.ascontiguousarray(pos[seq, d]) for d in range(pos.shape[1]))
        w_c = weight[seq]
        for start in (0, 1, 0, 1):
            _refine_pairs(cols, w_c, local, sizes, start)
        seq = seq[local]
    parent = np.empty(k, dtype=np.int64)
    parent[seq] = np.repeat(np.arange(sizes.shape[0], dtype=np.int64), sizes)
    rank = np.empty(k, dtype=np.int64)
    rank[seq] = np.arange(k, dtype=np.int64)
    return parent, rank


def _group_keeping(x: np.ndarray, keep: np.ndarray, g: int,
                   refine: bool) -> tuple[np.ndarray, np.ndarray]:
    """Level-1 grouping that keeps the given subgroups: ``keep`` (n,) int labels,
    -1 for UAVs to regroup. The UAVs to regroup are grouped among themselves by
    proximity; a single one is regrouped together with the nearest kept subgroup."""
    n = x.shape[0]
    lab = keep.astype(np.int64).copy()
    free = np.nonzero(lab < 0)[0]
    kept = np.unique(lab[lab >= 0])
    if free.size == 1 and kept.size:
        cnt = np.bincount(lab[lab >= 0])
        cx = np.stack([np.bincount(lab[lab >= 0], weights=x[lab >= 0, d])
                       for d in range(x.shape[1])], 1)
        cent = cx[kept] / cnt[kept][:, None]
        nearest = kept[np.argmin(np.linalg.norm(cent - x[free[0]], axis=1))]
        lab[lab == nearest] = -1
        free = np.nonzero(lab < 0)[0]
        kept = np.unique(lab[lab >= 0])
    if free.size:
        sub, _ = _group_level(x[free], np.ones(free.size), g, refine)
        lab[free] = (lab.max() + 1 if kept.size else 0) + sub
    _, parent = np.unique(lab, return_inverse=True)
    rank = np.empty(n, dtype=np.int64)
    rank[curve_order(hilbert_keys(x))] = np.arange(n, dtype=np.int64)
    return parent.astype(np.int64), rank


def _by_parent_along_curve(parent: np.ndarray, label: np.ndarray, par: np.ndarray,
                           rank: np.ndarray) -> np.ndarray:
    """The nodes of a level sorted by their parent's new label ``par`` = label[parent], then
    along the curve (``rank``, a permutation): (k,) int64.

    Where every group is a run of the curve (the groups of :func:`_group_level`), the
    result is the runs in the order of their new labels, gathered without a sort; else
    (a repair's kept subgroups) one sort of a unique key."""
    k = rank.shape[0]
    along = np.empty(k, dtype=np.int64)
    along[rank] = np.arange(k, dtype=np.int64)                    # the nodes along the curve
    groups = parent[along]
    if k > 1 and np.any(groups[1:] < groups[:-1]):
        return np.argsort(par * np.int64(k) + rank)
    sizes = np.bincount(groups, minlength=label.shape[0])          # by construction label
    start = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    by_new = np.empty_like(label)
    by_new[label] = np.arange(label.shape[0], dtype=np.int64)     # construction label of each
    new_start = np.concatenate([[0], np.cumsum(sizes[by_new])[:-1]])
    return along[np.repeat(start[by_new] - new_start, sizes[by_new]) + np.arange(k)]


def build_topology(x: np.ndarray, N0: int, refine: bool = True,
                   keep_subgroups: np.ndarray | None = None) -> Topology:
    """Group UAVs at positions ``x`` (n, 2) or (n, 3) [m] into the multi-layer graph.

    keep_subgroups: optional (n,) int labels of level-1 subgroups to keep as
    they are (-1 for UAVs to regroup): the repair after a fault, where only
    the subgroups that lost members are rebuilt; the levels above are
    rebuilt from the subgroups' centroids.
    Deterministic for a given input. O(n log n) time.
    """
    x = np.asarray(x, dtype=np.float64)
    n = x.shape[0]
    g = N0 + 1
    pos = x
    weight = np.ones(n, dtype=np.float64)
    parents: list[np.ndarray] = []      # per level m: parent (in construction labels) of level m-1 nodes
    ranks: list[np.ndarray] = []        # per level m-1: position of each node along its level's curve
    k = n
    while k > 1:
        if not parents and keep_subgroups is not None:
            parent, rank = _group_keeping(pos, keep_subgroups, g, refine)
        else:
            parent, rank = _group_level(pos, weight, g, refine)
        parents.append(parent)
        ranks.append(rank)
        q = int(parent.max()) + 1
        new_w = np.bincount(parent, weights=weight, minlength=q)
        new_pos = np.stack([np.bincount(parent, weights=weight * pos[:, d], minlength=q)
                            for d in range(pos.shape[1])], axis=1) / new_w[:, None]
        pos, weight, k = new_pos, new_w, q

    # relabel top-down so that children of a node are contiguous
    L = len(parents)
    label = np.zeros(1, dtype=np.int64)          # labels of the current (upper) level's nodes
    child_ptr: list[np.ndarray] = []
    for m in range(L, 0, -1):
        par = label[parents[m - 1]]              # new label of each level-(m-1) node's parent
        seq = _by_parent_along_curve(parents[m - 1], label, par, ranks[m - 1])
        new_label = np.empty_like(seq)
        new_label[seq] = np.arange(seq.shape[0], dtype=np.int64)
        counts = np.bincount(par, minlength=label.shape[0])
        child_ptr.append(np.concatenate([[0], np.cumsum(counts)]).astype(np.int64))
        label = new_label
    child_ptr.reverse()
    order = np.arange(n, dtype=np.int64)
    if L:                                        # label is a permutation: invert it
        order[label] = np.arange(n, dtype=np.int64)
    return Topology(order=order.astype(np.int64), child_ptr=tuple(child_ptr), g=g)


def subgroup_tightness(x: np.ndarray, groups: np.ndarray) -> float:
    """Mean distance of a UAV to its subgroup centroid [m]; ``groups`` (n,) int labels."""
    x = np.asarray(x, dtype=np.float64)
    q = int(groups.max()) + 1
    cnt = np.bincount(groups, minlength=q)
    c = np.stack([np.bincount(groups, weights=x[:, d], minlength=q) for d in range(x.shape[1])],
                 1)
    c /= cnt[:, None]
    return float(np.linalg.norm(x - c[groups], axis=1).mean())
