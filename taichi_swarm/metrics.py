"""What a run measures (docs/model.md section 6): pure reductions of the state.

The kernels leave per-UAV and per-group terms in fields; this module reduces
them in float64 numpy (a fixed order, so rows are bitwise repeatable) into one
CSV row. :class:`MetricsRecorder` owns them: it declares the columns (names
built by :func:`layer_column` and the lists below) and returns the rows, which
the CSV writer checks against the declared columns.

Angles: circular statistics throughout; a spread is the largest circular
distance from the circular mean, in degrees.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, Any

import numpy as np

from .topology import Topology

if TYPE_CHECKING:  # pragma: no cover
    from .simulation import Engine

PHASES = ("formation", "consensus", "migration", "done")


#: the run's own columns, first in every row
RUN_COLUMNS = ["step", "time", "phase", "consensus_layer"]
#: statistics of each layer's distance errors |D - r| [m]
LAYER_STATS = ("max", "mean", "p50", "p95")
#: the swarm's columns, last in every row
SWARM_COLUMNS = ["min_dist", "near_miss", "kinetic", "potential", "energy", "max_speed",
                 "vel_disagreement", "yaw_spread_deg", "yaw_dev_p50_deg", "yaw_dev_p95_deg",
                 "polarization"]
#: the proximity graph's columns (pairs closer than r = range_ratio d), for every controller
PROXIMITY_COLUMNS = ["vel_mismatch", "deviation_energy", "proximity_pairs", "components",
                     "comm_mean", "comm_max"]


#: the [realism] columns, last in the rows of a run with a condition on (taichi_swarm.realism)
REALISM_COLUMNS = ["info_age", "centroid_age", "view_error"]


def layer_column(stat: str, m: int) -> str:
    """The column of statistic ``stat`` (one of LAYER_STATS) of layer m: ``err_<stat>_l<m>``."""
    return f"err_{stat}_l{m}"


def layer_of_column(name: str) -> tuple[str, int] | None:
    """(stat, m) of a layer column, None for any other column."""
    if not name.startswith("err_") or "_l" not in name:
        return None
    stat, _, m = name[4:].rpartition("_l")
    return (stat, int(m)) if stat in LAYER_STATS and m.isdigit() else None


def columns(n_layers: int, realism: bool = False) -> list[str]:
    """The metrics.csv header of a multi-layer run with ``n_layers`` layers."""
    return (RUN_COLUMNS + [layer_column(s, m) for m in range(1, n_layers + 1) for s in LAYER_STATS]
            + SWARM_COLUMNS + PROXIMITY_COLUMNS + (REALISM_COLUMNS if realism else []))


def hist_percentile(counts: np.ndarray, q: float) -> float:
    """q-quantile of a histogram of the kernels (kernels/metrics.py: 4 bins per
    octave): the geometric centre of the bin holding it (within a factor 1.12),
    0 for the lowest bin."""
    return hist_percentiles(counts, (q,))[0]


def hist_percentiles(counts: np.ndarray, qs: tuple[float, ...]) -> list[float]:
    """:func:`hist_percentile` of ``counts`` (a histogram's integer counts) for each
    quantile of ``qs``, from one running sum."""
    total = int(counts.sum())
    if total == 0:
        return [0.0 for _ in qs]
    cum = np.cumsum(counts)
    centre = _bin_centres(counts.shape[0])
    return [centre[int(np.searchsorted(cum, q * total))] for q in qs]


@functools.lru_cache(maxsize=None)
def _bin_centres(nbins: int) -> tuple[float, ...]:
    """The value :func:`hist_percentile` gives for each of the bins 0..nbins - 1: 0 for
    bin 0, else sqrt(lower * upper) of the bin's float32 edges, in float64."""
    from taichi_swarm.kernels.metrics import BIN_OFFSET, BIN_SHIFT

    b = np.arange(nbins + 1, dtype=np.uint32)
    edges = ((b + BIN_OFFSET) << BIN_SHIFT).view(np.float32).astype(np.float64)
    centres = np.sqrt(edges[:-1] * edges[1:])
    centres[0] = 0.0
    return tuple(float(c) for c in centres)


# -- circular statistics -----------------------------------------------------

def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to (-pi, pi]."""
    w = np.mod(np.asarray(a, np.float64) + np.pi, 2 * np.pi) - np.pi
    return np.where(w <= -np.pi, w + 2 * np.pi, w)


def circular_mean(a: np.ndarray) -> float:
    """atan2 of the summed sines and cosines [rad]."""
    a = np.asarray(a, np.float64)
    return float(np.arctan2(np.sin(a).sum(), np.cos(a).sum()))


def yaw_spread_deg(a: np.ndarray) -> float:
    """Largest circular distance of a yaw from the circular mean [deg]."""
    a = np.asarray(a, np.float64)
    if a.size == 0:
        return 0.0
    return float(np.degrees(np.abs(wrap_angle(a - circular_mean(a))).max()))


def polarization(a: np.ndarray) -> float:
    """|mean of exp(i psi)| in [0, 1]."""
    a = np.asarray(a, np.float64)
    if a.size == 0:
        return 1.0
    return float(np.hypot(np.cos(a).mean(), np.sin(a).mean()))


# -- the recorder ------------------------------------------------------------

class MetricsRecorder:
    """The one owner of a run's metrics: declares the columns, launches the reduction
    kernels, returns the rows (see docs/architecture.md).

    engine: the :class:`taichi_swarm.simulation.Engine` whose last
    ``compute_forces(with_metrics=True)`` left the per-UAV terms in its fields.
    Columns: :data:`RUN_COLUMNS`, the controller's own, :data:`SWARM_COLUMNS`,
    :data:`PROXIMITY_COLUMNS`.
    """

    def __init__(self, engine: "Engine"):
        self.engine = engine
        self._host: tuple[np.ndarray, np.ndarray] | None = None

    def _host_partials(self, nb: int) -> tuple[np.ndarray, np.ndarray]:
        """The host arrays the metric passes write: the per-UAV partials ((>= nb,
        N_UAV_COLS) float64, one row per UAV block) and the yaw histogram ((HIST_BINS,)
        int32), allocated once per capacity."""
        from taichi_swarm.kernels import metrics as KM
        from taichi_swarm.kernels.limits import HIST_BINS

        if self._host is None or self._host[0].shape[0] < nb:
            rows = self.engine.fields.metrics.uav_rows
            self._host = (np.zeros((max(rows, nb), KM.N_UAV_COLS), np.float64),
                          np.zeros(HIST_BINS, np.int32))
        return self._host

    def columns(self) -> list[str]:
        return (RUN_COLUMNS + self.engine.controller.metric_columns() + SWARM_COLUMNS
                + PROXIMITY_COLUMNS
                + (REALISM_COLUMNS if self.engine.conditions is not None else []))

    def values(self) -> dict[str, Any]:
        """Every column but the run's own (step, time, phase, consensus_layer).

        The kernels reduce fixed blocks in float64 (kernels/metrics.py); the few
        block rows are combined here in order, so rows repeat bitwise.
        """
        from taichi_swarm.kernels import metrics as KM

        eng = self.engine
        sw, mp = eng.fields.swarm, eng.fields.metrics
        n = eng.n
        B = mp.BLOCK
        nb = (n + B - 1) // B
        host, yh = self._host_partials(nb)
        part = host[:nb]           # the passes write these rows (a GPU copies just them)
        KM.uav_partials(sw, part, n, B)
        act = part[:, KM.ACTIVE].sum()
        vm = part[:, [KM.VX, KM.VY, KM.VZ]].sum(0) / max(act, 1.0)
        mean_yaw = float(np.arctan2(part[:, KM.SIN].sum(), part[:, KM.COS].sum()))
        KM.uav_deviation_partials(sw, mp, part, yh, n, B, mp.HIST_GROUP, float(vm[0]),
                                  float(vm[1]), float(vm[2]), mean_yaw)
        row: dict[str, Any] = eng.controller.metric_values()
        kin = float(part[:, KM.KE].sum())
        pot = row.pop("potential") + float(part[:, KM.W].sum())
        row["min_dist"] = float(part[:, KM.DMIN].min())
        row["near_miss"] = int(part[:, KM.NEAR].sum())
        row["kinetic"] = kin
        row["potential"] = pot
        row["energy"] = kin + pot
        row["max_speed"] = float(np.sqrt(2.0 * part[:, KM.KEMAX].max()))
        row["vel_disagreement"] = float(part[:, KM.VDEV].max()) if act else 0.0
        row["yaw_spread_deg"] = float(np.degrees(part[:, KM.YDEV].max())) if act else 0.0
        row["yaw_dev_p50_deg"], row["yaw_dev_p95_deg"] = hist_percentiles(yh, (0.5, 0.95))
        row["polarization"] = (float(np.hypot(part[:, KM.SIN].sum(), part[:, KM.COS].sum()) / act)
                               if act else 1.0)
        row["vel_mismatch"] = float(part[:, KM.VDEV2].sum() / max(act, 1.0))
        row.update(self.proximity() if self.with_proximity else
                   {c: "" for c in PROXIMITY_COLUMNS[1:]})     # declared, not computed
        if eng.conditions is not None:
            row.update(eng.conditions.metric_values())
        return row

    @property
    def with_proximity(self) -> bool:
        cfg = self.engine.cfg
        mode = cfg.output.proximity
        return mode == "yes" or (mode == "auto" and (cfg.n <= 131072
                                                     or cfg.controller != "multilayer"))

    def proximity(self) -> dict[str, Any]:
        """The proximity graph's columns (docs/model.md section 6): the deviation energy
        (mean of (D - d)^2 / d^2 over the pairs closer than r), their number, the graph's
        connected components, and the values each UAV receives per step (mean, max):
        the controller's fixed count, or one per neighbour within r."""
        from taichi_swarm.kernels import proximity as KP
        from taichi_swarm.kernels.fields import ProximityFields
        from taichi_swarm.kernels.readback import rows

        eng = self.engine
        pf = eng.fields.extra("proximity", ProximityFields)
        d, r = eng.controller.proximity()
        na, B = eng.n_active, pf.BLOCK
        nb = (na + B - 1) // B
        KP.proximity_partials(eng.fields.swarm, eng.fields.grid, pf.part, na, B, d, r)
        part = rows(pf.part, nb)
        pairs = float(part[:, 1].sum())
        KP.components_init(pf.labels, na)
        while KP.components_hook(eng.fields.swarm, eng.fields.grid, pf.labels, na, r):
            pass
        comm = eng.controller.comm_counts()
        if comm is None:
            c_mean, c_max = float(part[:, 2].sum() / max(na, 1)), int(part[:, 3].max())
        else:
            c_mean, c_max = float(comm.mean()), int(comm.max())
        return {"deviation_energy": float(part[:, 0].sum() / pairs) if pairs else 0.0,
                "proximity_pairs": int(pairs),
                "components": int(KP.components_count(pf.labels, na)),
                "comm_mean": c_mean, "comm_max": c_max}


# -- per-pair data for small runs (figure 2) ---------------------------------

def sibling_pairs(topo: Topology) -> list[np.ndarray]:
    """For each layer m, an (P_m, 2) array of sibling pairs (level-(m-1) labels)."""
    out = []
    for m in range(1, topo.n_layers + 1):
        cp = topo.child_ptr[m - 1]
        pairs = []
        for k in range(cp.shape[0] - 1):
            kids = np.arange(cp[k], cp[k + 1])
            for a in range(kids.size):
                for b in range(a + 1, kids.size):
                    pairs.append((kids[a], kids[b]))
        out.append(np.asarray(pairs, np.int64).reshape(-1, 2))
    return out


def level_spans(topo: Topology) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per level m = 1..L: (first, end, size) of every node's UAV slots, ``first``
    and ``end`` (n_m,) int64, ``size`` (n_m, 1) int64: what :func:`level_centroids`
    reads (a caller that asks often keeps them: they depend on the graph alone)."""
    spans = []
    for m in range(1, topo.n_layers + 1):
        ptr = topo.uav_ptr(m)
        spans.append((ptr[:-1], ptr[1:], np.diff(ptr)[:, None]))
    return spans


def level_centroids(topo: Topology, x_slots: np.ndarray,
                    spans: list[tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None
                    ) -> list[np.ndarray]:
    """Centroid of every node per level (level 0 = the UAVs), from slot-ordered x
    (n, dim) [m]: the mean of its UAVs, from one running sum (float64). ``spans``:
    :func:`level_spans` of ``topo``, if the caller has them."""
    if spans is None:
        spans = level_spans(topo)
    cents = [x_slots]
    if spans:
        csum = np.concatenate([np.zeros((1, x_slots.shape[1])), np.cumsum(x_slots, axis=0)])
        for first, end, size in spans:
            cents.append((csum[end] - csum[first]) / size)
    return cents


def pair_distances(topo: Topology, x_slots: np.ndarray, pairs: list[np.ndarray],
                   spans: list[tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None
                   ) -> np.ndarray:
    """(P,) float64: the distance of every sibling pair of :func:`sibling_pairs`, layer
    after layer [m] (``spans``: as :func:`level_centroids`)."""
    cents = level_centroids(topo, x_slots, spans)
    out = [np.linalg.norm(cents[m][p[:, 1]] - cents[m][p[:, 0]], axis=1)
           for m, p in enumerate(pairs)]
    return np.concatenate(out) if out else np.zeros(0)


def pair_names(topo: Topology, pairs: list[np.ndarray]) -> list[str]:
    """Column names ``l<m>:<a>-<b>``: UAV ids for layer 1, node labels above."""
    names = []
    for m, p in enumerate(pairs, start=1):
        for a, b in p:
            if m == 1:
                a, b = sorted((int(topo.order[a]), int(topo.order[b])))
            names.append(f"l{m}:{a}-{b}")
    return names
