"""The paper's controller: layer forces over the multi-layer graph (docs/model.md 2-3).

It builds the layer graph from the active UAVs' positions (or reuses one),
stores the UAVs in hierarchy order (every group of every level owns a
contiguous range of slots), uploads the graph into its own container
(:class:`kernels.fields.GraphFields`), and computes each step: centroids up
the levels, the layer forces of every level pushed down to the subgroups, and
per subgroup the layer-1 forces fused with collision avoidance and the discs
(:func:`kernels.forces.formation_forces`). Its metrics are the per-layer
distance errors (``err_*_l<m>``) and the layer energy.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..metrics import LAYER_STATS, hist_percentiles, layer_column, level_spans, pair_distances, \
    pair_names, sibling_pairs
from ..topology import Topology, build_topology


COMMON_SHARE = 0.01    # a group size is common in a graph when more than this share of the
COMMON_MIN = 64        # layer-1 groups have it and, for the paths other than triangles, at
                       # least this many (a smaller graph would not repay their compile)


def formation_paths(sizes: np.ndarray) -> tuple[int, bool, bool]:
    """The formation kernel's compile-time choice of one-walk paths (kernels/forces.py,
    ``formation_forces``' ``compact``, ``triangles`` and ``chunks``) from the
    (n_subgroups,) int sizes of the layer-1 groups.

    Returns (slots, triangles, chunks): ``slots`` is the largest size of 2..COMPACT_MAX
    other than 3 that is common (N0 = 1, 3, 4 give 2, 4, 5), 0 where none is (N0 = 2,
    5, small graphs); ``triangles`` whether groups of three are common (N0 = 2);
    ``chunks`` whether groups of more than COMPACT_MAX are (N0 >= 5: they walk CHUNK
    members at a time). Each path makes the kernel larger to compile, and each member
    slot costs registers in the work of every candidate, so a graph compiles only the
    paths its common groups take; the other groups walk each member's cells (the same
    sums in the same order; with ``chunks``, those of more than three members walk in
    chunks of three)."""
    from taichi_swarm.kernels.forces import COMPACT_MAX

    if sizes.size == 0:
        return 0, False, False
    count = {s: int(np.count_nonzero(sizes == s)) for s in range(2, COMPACT_MAX + 1)}
    share = COMMON_SHARE * sizes.size
    slots = max((s for s, c in count.items() if s != 3 and c > share and c >= COMMON_MIN),
                default=0)
    large = int(np.count_nonzero(sizes > COMPACT_MAX))
    return slots, count[3] > share, large > share and large >= COMMON_MIN


def upper_paths(sizes: np.ndarray) -> tuple[bool, bool]:
    """The upper-layer force kernel's compile-time paths in registers
    (kernels/forces.py, ``upper_layer_forces``' ``triangles`` and ``fours``) from the
    int sizes of the groups of levels 2 and up: whether groups of three, and of four,
    are common (more than COMMON_SHARE of them). The other groups take the kernel's
    general loop."""
    share = COMMON_SHARE * sizes.size
    return (bool(np.count_nonzero(sizes == 3) > share),
            bool(np.count_nonzero(sizes == 4) > share))


@dataclass(frozen=True)
class CollisionParams:
    """The collision block of the force kernels (:func:`kernels.collision.params`)."""

    n_active: int
    n_discs: int
    eta: float
    eta_lin: float
    r0: float
    dmin: float
    safety: float
    fx: float
    wx: float

    @classmethod
    def of(cls, cfg: Any, n_active: int, n_discs: int) -> "CollisionParams":
        from taichi_swarm.kernels.collision import fixed_point_scales

        m = cfg.model
        fx, wx = fixed_point_scales(m.eta, m.r0, m.d_clamp)
        return cls(n_active=n_active, n_discs=n_discs, eta=m.eta,
                   eta_lin=m.eta if m.collision == "continuous" else 0.0, r0=m.r0,
                   dmin=m.d_clamp, safety=cfg.safety, fx=fx, wx=wx)

    def kwargs(self) -> dict[str, Any]:
        return dict(self.__dict__)


class MultiLayerController:
    """Layer forces of the multi-layer graph plus collision avoidance (see the module).

    cfg: the run's config; fields: the engine's FieldSet; x_active (n_active, 2)
    [m]: positions of the active UAVs; topology: a graph over them to reuse (a
    resume); keep_subgroups (n_active,) int: level-1 groups to keep (-1: regroup).
    """

    name = "multilayer"

    @staticmethod
    def topology_for(cfg: Any, x_active: np.ndarray,
                     keep_subgroups: np.ndarray | None = None) -> Topology:
        """The layer graph over the active UAVs at ``x_active`` (n_active, dim) [m]."""
        return build_topology(x_active, cfg.N0, keep_subgroups=keep_subgroups)

    def __init__(self, cfg: Any, fields: Any, x_active: np.ndarray,
                 topology: Topology | None = None, keep_subgroups: np.ndarray | None = None):
        self.cfg = cfg
        self.fields = fields
        if topology is None:
            topology = self.topology_for(cfg, x_active, keep_subgroups)
        if topology.n != x_active.shape[0]:
            raise ValueError(f"topology: covers {topology.n} UAVs, the swarm has "
                             f"{x_active.shape[0]} active")
        self.topology = topology
        self.n_layers = L = topology.n_layers
        self.r_layer = cfg.layer_distances(L)
        self.sizes = [topology.level_size(m) for m in range(L + 1)]   # index 0: UAVs
        off = [0, 0]
        for m in range(1, L + 1):
            off.append(off[-1] + self.sizes[m])
        self.level_off = off            # level m nodes: off[m]:off[m+1]
        self.n_sub = off[2] if L >= 1 else 0
        self.pairs_per_level = [int((np.diff(cp) * (np.diff(cp) - 1) // 2).sum())
                                for cp in topology.child_ptr]
        self._upload_graph()
        self._pair_lists: list[np.ndarray] | None = None
        self._level_spans: list[tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None
        self._comm_counts: np.ndarray | None = None
        sizes1 = np.diff(topology.child_ptr[0]) if L else np.zeros(0, np.int64)
        self.compact_groups, self.triangle_groups, self.chunked_groups = formation_paths(
            sizes1)
        upper = [np.diff(topology.child_ptr[m - 1]) for m in range(2, L + 1)]
        self.upper_triangles, self.upper_fours = upper_paths(
            np.concatenate(upper) if upper else np.zeros(0, np.int64))
        from taichi_swarm.kernels.forces import fused_layer_metrics

        self.fused_metrics = fused_layer_metrics()   # decided once: compiled into the kernel
        self._host_partials: tuple[np.ndarray, np.ndarray] | None = None

    # -- the interface ----------------------------------------------------------
    def slot_order(self) -> np.ndarray:
        return self.topology.order

    def group_of_slots(self) -> np.ndarray:
        if self.n_layers == 0:
            return np.zeros(self.topology.n, np.int64)
        return self.topology.ancestor_of_slots(1)

    def damping(self) -> float:
        return self.cfg.model.k1

    def grid_cell(self) -> float:
        """The grid's smallest cell side: the collision range r0."""
        return self.cfg.model.r0

    def advance(self, dt: float, v_cruise: float, engine: Any) -> None:
        """Nothing moves but the UAVs (migration is the cruise term of the integration)."""

    def comm_counts(self) -> np.ndarray:
        """(n_active,) values each slot receives per step: at every level, one per sibling
        (a UAV's at layer 1, a sibling group's centroid above). The graph's alone: worked
        out once (read-only)."""
        if self._comm_counts is None:
            topo = self.topology
            out = np.zeros(topo.n, np.int64)
            for m in range(1, self.n_layers + 1):
                kids = np.diff(topo.child_ptr[m - 1])
                out += kids[topo.ancestor_of_slots(m)] - 1
            out.flags.writeable = False
            self._comm_counts = out
        return self._comm_counts

    def proximity(self) -> tuple[float, float]:
        """(d, r) of the proximity-graph metrics: the flocking lattice's (d = r_1 unless
        flocking.d is set), so every controller is measured alike."""
        from .olfati_saber import flocking_distance

        d = flocking_distance(self.cfg)
        return d, self.cfg.flocking.range_ratio * d

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, d: dict[str, Any]) -> None:
        pass

    def n_parallel(self, lev_lo: int, lev_hi: int) -> int:
        """Levels lev_lo:lev_hi that get parallel loops of their own (kernels/levels.py)."""
        from taichi_swarm.kernels.levels import n_parallel

        return n_parallel(self.sizes[lev_lo: lev_hi])

    def forces(self, n: int, n_active: int, with_metrics: bool, swarm: Any = None,
               conditions: Any = None) -> None:
        from taichi_swarm.kernels import forces as K
        from taichi_swarm.kernels import levels as S

        f = self.fields
        sw, gr, gd, od = (swarm if swarm is not None else f.swarm), f.graph, f.grid, f.obstacles
        m = self.cfg.model
        L, off = self.n_layers, self.level_off
        if L >= 1:
            K.centroids_level1(sw, gr, self.n_sub)
            if L >= 2:
                if L >= 3:                       # levels 2..L-1
                    S.sweep_up(gr, S.CENTROID, 2, L, self.n_parallel(2, L), 0, 0)
                if conditions is not None:       # [realism]: relayed centroids are older
                    conditions.delay_centroids(gr, off[1], off[L])
                K.upper_layer_forces(gr, f.metrics, off[2], off[L + 1], m.zeta, m.d_clamp,
                                     first=self.level_blocks[2], n_blocks=self.n_node_blocks,
                                     with_metrics=with_metrics and self.fused_metrics,
                                     triangles=self.upper_triangles, fours=self.upper_fours)
                S.sweep_down(gr, S.PUSH, 1, L, self.n_parallel(1, L), L - 1, 0)
        c = CollisionParams.of(self.cfg, n_active, self.n_discs).kwargs()
        K.formation_forces(sw, gr, gd, od, f.metrics, n_sub=self.n_sub, n_layers=L,
                           zeta=m.zeta, with_metrics=with_metrics,
                           compact=self.compact_groups, triangles=self.triangle_groups,
                           chunks=self.chunked_groups, fused=self.fused_metrics,
                           folded=gd.may_fold, **c)
        first = n_active if self.n_sub > 0 else 0
        if first < n:
            K.loose_uav_forces(sw, gd, od, first=first, n=n, with_metrics=with_metrics, **c)
        if with_metrics and L >= 1:
            from taichi_swarm.kernels import metrics as KM

            # fused: formation_forces gathered level 1's blocks, upper_layer_forces the rest
            if not self.fused_metrics:
                KM.layer_metrics(sw, gr, f.metrics, 0, self.n_node_blocks, m.zeta, m.d_clamp)

    def metric_columns(self) -> list[str]:
        return [layer_column(s, m) for m in range(1, self.n_layers + 1) for s in LAYER_STATS]

    def metric_values(self) -> dict[str, Any]:
        from taichi_swarm.kernels import metrics as KM

        mp, L = self.fields.metrics, self.n_layers
        row: dict[str, Any] = {"potential": 0.0}
        if not L:
            return row
        if self._host_partials is None or self._host_partials[0].shape != mp.node.shape:
            self._host_partials = (np.zeros(mp.node.shape, np.float64),   # read into
                                   np.zeros(mp.node_hist.shape, np.int32))
        nb = self.n_node_blocks               # (only these rows: a GPU copies what it is
        node, node_hist = (a[:nb] for a in self._host_partials)   # handed, both ways)
        KM.read_layer_partials(mp, node, node_hist, nb)   # what forces(with_metrics) left
        first = self.level_blocks
        pot = 0.0
        for m in range(1, L + 1):
            blk = node[first[m]: first[m + 1]]
            hist = node_hist[first[m]: first[m + 1]].sum(0)    # integer counts
            row[layer_column("max", m)] = float(blk[:, KM.EMAX].max())
            row[layer_column("mean", m)] = float(blk[:, KM.ESUM].sum()
                                                 / max(self.pairs_per_level[m - 1], 1))
            row[layer_column("p50", m)], row[layer_column("p95", m)] = hist_percentiles(
                hist, (0.5, 0.95))
            pot += float(blk[:, KM.ENERGY].sum())
        row["potential"] = pot
        return row

    def describe(self) -> dict[str, Any]:
        return {"n_layers": self.n_layers, "layer_distances": list(self.r_layer)}

    # -- small-run logs (pairs.csv) ---------------------------------------------
    def pair_distances(self, x_slots: np.ndarray) -> np.ndarray:
        """Distance of every sibling pair of every layer [m], in :meth:`pair_names` order;
        x_slots (n_active, 2) [m] in slot order."""
        if self._level_spans is None:
            self._level_spans = level_spans(self.topology)
        return pair_distances(self.topology, x_slots, self._pairs(), self._level_spans)

    def pair_names(self) -> list[str]:
        return pair_names(self.topology, self._pairs())

    def _pairs(self) -> list[np.ndarray]:
        if self._pair_lists is None:
            self._pair_lists = sibling_pairs(self.topology)
        return self._pair_lists

    # -- set-up -----------------------------------------------------------------
    @property
    def n_discs(self) -> int:
        return self.cfg.obstacles.count

    def _upload_graph(self) -> None:
        topo, L, off = self.topology, self.n_layers, self.level_off
        self.fields.size_graph(off[-1])
        cap = self.fields.graph.cap
        if off[-1] > cap:
            raise RuntimeError(f"layer graph: {off[-1]} nodes, its container holds {cap}")
        ft = np.float32 if self.cfg.precision == "f32" else np.float64
        clo = np.zeros(cap, np.int32)
        chi = np.zeros(cap, np.int32)
        parent = np.full(cap, -1, np.int32)
        size = np.ones(cap, np.float64)
        r = np.ones(cap, np.float64)
        level = np.zeros(cap, np.int32)
        for m in range(1, L + 1):
            cp = topo.child_ptr[m - 1]
            base = off[m - 1] if m >= 2 else 0
            sl = slice(off[m], off[m + 1])
            clo[sl] = base + cp[:-1]
            chi[sl] = base + cp[1:]
            r[sl] = self.r_layer[m - 1]
            level[sl] = m
            size[sl] = np.diff(topo.uav_ptr(m))
            if m < L:
                parent[sl] = off[m + 1] + topo.parent(m + 1)
        from taichi_swarm.kernels.upload import graph_rows

        g = self.fields.graph
        lo = np.zeros(g.level_off.shape[0], np.int32)
        lo[: L + 2] = off
        lo[L + 2:] = off[-1]
        graph_rows(g, lo, clo, chi, parent, level, size.astype(ft), r.astype(ft))
        self._upload_metric_blocks()

    def _upload_metric_blocks(self) -> None:
        """The node blocks of the layer metrics: BLOCK nodes of one level each."""
        mp, off, L = self.fields.metrics, self.level_off, self.n_layers
        B = mp.BLOCK
        lo, hi, lev, first = [], [], [], [0, 0]
        for m in range(1, L + 1):
            starts = np.arange(off[m], off[m + 1], B)
            lo.append(starts)
            hi.append(np.minimum(starts + B, off[m + 1]))
            lev.append(np.full(starts.size, m))
            first.append(first[-1] + starts.size)
        from taichi_swarm.kernels.upload import metric_blocks

        self.n_node_blocks = first[-1]
        nbn = mp.max_node_blocks
        bufs = []
        for parts in (lo, hi, lev):
            buf = np.zeros(nbn, np.int32)
            if parts:
                buf[: self.n_node_blocks] = np.concatenate(parts)
            bufs.append(buf)
        lb = np.zeros(mp.level_blk.shape[0], np.int32)
        lb[: len(first)] = first
        lb[len(first):] = first[-1]
        metric_blocks(mp, *bufs, lb)
        self.level_blocks = first            # level m: blocks first[m]:first[m+1]
