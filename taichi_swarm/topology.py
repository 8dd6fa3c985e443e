"""The multi-layer graph (docs/model.md section 2), built by proximity in O(n log n).

Level 0 nodes are the UAVs. Each level-m node groups ``g = N0 + 1`` (up to
``2g - 1``) level-(m-1) nodes that are close together: the nodes of a level
are sorted along a Hilbert curve through their centroids and cut into runs,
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

def hilbert_keys(p: np.ndarray, bits: int = HILBERT_BITS) -> np.ndarray:
    """Hilbert-curve index of points (k, 2) f64 in their bounding square, (k,) int64."""
    lo = p.min(axis=0)
    span = float(np.max(p.max(axis=0) - lo))
    side = 1 << bits
    if span <= 0:
        return np.zeros(p.shape[0], dtype=np.int64)
    q = np.floor((p - lo) / span * (side - 1)).astype(np.int64)
    x, y = q[:, 0].copy(), q[:, 1].copy()
    d = np.zeros(p.shape[0], dtype=np.int64)
    s = side >> 1
    while s > 0:
        rx = (x & s) > 0
        ry = (y & s) > 0
        d += s * s * ((3 * rx) ^ ry)
        # rotate the quadrant
        flip = ~ry
        swap_x = np.where(flip & rx, s - 1 - x, x)
        swap_y = np.where(flip & rx, s - 1 - y, y)
        x = np.where(flip, swap_y, swap_x)
        y = np.where(flip, swap_x, swap_y)
        s >>= 1
    return d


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


def _refine_pairs(pos: np.ndarray, w: np.ndarray, seq: np.ndarray, sizes: np.ndarray,
                  start: int) -> None:
    """Re-split neighbouring runs (2j+start, 2j+start+1) along the curve if it helps.

    Works in place on ``seq`` (node ids along the curve); run sizes are kept.
    The cost of a run is the weighted sum of squared distances to its weighted
    centroid; the best of all splits of the two runs' members is taken.
    """
    ptr = np.concatenate([[0], np.cumsum(sizes)])
    runs = np.arange(start, sizes.shape[0] - 1, 2)
    for s1 in np.unique(sizes[runs]) if runs.size else []:
        for s2 in np.unique(sizes[runs + 1]):
            sel = runs[(sizes[runs] == s1) & (sizes[runs + 1] == s2)]
            if sel.size == 0 or s1 + s2 > 10:
                continue
            _refine_runs(pos, w, seq, ptr[sel], int(s1), int(s2))


def _refine_runs(pos: np.ndarray, w: np.ndarray, seq: np.ndarray, first: np.ndarray,
                 s1: int, s2: int) -> None:
    tot = s1 + s2
    idx = first[:, None] + np.arange(tot)[None, :]                 # (R, tot) positions in seq
    members = seq[idx]
    P = pos[members]                                                # (R, tot, 2)
    W = w[members]
    splits = list(combinations(range(tot), s1))                    # splits[0] is the identity
    masks = np.zeros((len(splits), tot), dtype=bool)
    for k, c in enumerate(splits):
        masks[k, list(c)] = True

    def cost(mask: np.ndarray) -> np.ndarray:
        Wm = W[:, mask]
        Pm = P[:, mask]
        c = (Wm[..., None] * Pm).sum(1) / Wm.sum(1)[:, None]
        return (Wm * ((Pm - c[:, None, :]) ** 2).sum(-1)).sum(1)

    costs = np.stack([cost(m) + cost(~m) for m in masks], axis=1)  # (R, S)
    best = np.argmin(costs, axis=1)          # first minimum, so the identity wins ties
    for r in np.nonzero(best != 0)[0]:
        m = masks[best[r]]
        seq[idx[r]] = np.concatenate([members[r][m], members[r][~m]])


def _group_level(pos: np.ndarray, weight: np.ndarray, g: int,
                 refine: bool) -> tuple[np.ndarray, np.ndarray]:
    """(parent, rank) of the k nodes at ``pos``: their group and place along the curve."""
    k = pos.shape[0]
    seq = np.argsort(hilbert_keys(pos), kind="stable")
    sizes = _group_sizes(k, g)
    if refine:
        for start in (0, 1, 0, 1):
            _refine_pairs(pos, weight, seq, sizes, start)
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
        cx = np.stack([np.bincount(lab[lab >= 0], weights=x[lab >= 0, d]) for d in range(2)], 1)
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
    rank[np.argsort(hilbert_keys(x), kind="stable")] = np.arange(n, dtype=np.int64)
    return parent.astype(np.int64), rank


def build_topology(x: np.ndarray, N0: int, refine: bool = True,
                   keep_subgroups: np.ndarray | None = None) -> Topology:
    """Group UAVs at positions ``x`` (n, 2) [m] into the multi-layer graph.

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
                            for d in range(2)], axis=1) / new_w[:, None]
        pos, weight, k = new_pos, new_w, q

    # relabel top-down so that children of a node are contiguous
    L = len(parents)
    label = np.zeros(1, dtype=np.int64)          # labels of the current (upper) level's nodes
    child_ptr: list[np.ndarray] = []
    for m in range(L, 0, -1):
        par = label[parents[m - 1]]              # new label of each level-(m-1) node's parent
        seq = np.lexsort((ranks[m - 1], par))    # by parent, then along the curve
        new_label = np.empty_like(seq)
        new_label[seq] = np.arange(seq.shape[0], dtype=np.int64)
        counts = np.bincount(par, minlength=label.shape[0])
        child_ptr.append(np.concatenate([[0], np.cumsum(counts)]).astype(np.int64))
        label = new_label
    child_ptr.reverse()
    order = np.argsort(label, kind="stable") if L else np.arange(n, dtype=np.int64)
    return Topology(order=order.astype(np.int64), child_ptr=tuple(child_ptr), g=g)


def subgroup_tightness(x: np.ndarray, groups: np.ndarray) -> float:
    """Mean distance of a UAV to its subgroup centroid [m]; ``groups`` (n,) int labels."""
    x = np.asarray(x, dtype=np.float64)
    q = int(groups.max()) + 1
    cnt = np.bincount(groups, minlength=q)
    c = np.stack([np.bincount(groups, weights=x[:, d], minlength=q) for d in range(2)], 1)
    c /= cnt[:, None]
    return float(np.linalg.norm(x - c[groups], axis=1).mean())
