"""kernels/metrics.py and the recorder's columns (taichi_swarm/metrics.py): energies,
percentiles, minimum distance and near misses against float64 numpy."""

import numpy as np
import pytest

from taichi_swarm import reference as ref
from taichi_swarm.simulation import Engine, InitialState

from conftest import TOL, make_sim, scatter, slots, small_config


@pytest.mark.parametrize("law", ["paper", "continuous"])
def test_energy_terms_match_reference(backend, law):
    x = scatter(81, 10.0, 6)           # dense: obstacle pairs present
    n = x.shape[0]
    v = np.random.default_rng(3).normal(0, 0.5, (n, 2))
    sim = make_sim(x, v=v, model__collision=law)
    try:
        check_energy(sim, law)
    finally:
        sim.release()


def test_energy_terms_match_reference_at_both_precisions(precise_backend):
    x = scatter(81, 10.0, 6)
    v = np.random.default_rng(3).normal(0, 0.5, x.shape)
    sim = make_sim(x, v=v, precision=precise_backend.precision)
    try:
        check_energy(sim, "paper")
    finally:
        sim.release()


def check_energy(sim, law):
    sim.compute_forces(with_metrics=True)
    row = sim.metrics()
    m = sim.cfg.model
    e = ref.energy(sim.topology, slots(sim, sim.fields.swarm.x), slots(sim, sim.fields.swarm.v),
                   sim.r_layer, m.zeta, m.eta, m.r0, m.d_clamp, law)
    for k in ("kinetic", "potential", "energy"):
        assert row[k] == pytest.approx(e[k], rel=TOL[sim.cfg.precision]["energies"])


def test_percentile_columns_match_numpy(backend):
    from taichi_swarm import metrics as M

    n = 3000
    x = scatter(n, 25.0 * np.sqrt(n / 27), 31)
    psi = np.random.default_rng(4).normal(0.3, 0.2, n)
    sim = make_sim(x, psi=psi)
    try:
        mp = sim.fields.metrics              # the passes reset the histogram rows they count
        mp.node_hist.from_numpy(np.full(mp.node_hist.shape, 7, np.int32))
        mp.uav_hist.from_numpy(np.full(mp.uav_hist.shape, 7, np.int32))
        sim.compute_forces(with_metrics=True)
        row = sim.metrics()
        xs = slots(sim, sim.fields.swarm.x)
        pairs = M.sibling_pairs(sim.topology)
        d = M.pair_distances(sim.topology, xs, pairs)
        start = 0
        for m, p in enumerate(pairs, start=1):
            err = np.abs(d[start:start + len(p)] - sim.r_layer[m - 1])
            start += len(p)
            for q, col in ((50, f"err_p50_l{m}"), (95, f"err_p95_l{m}")):
                # the sample quantile (no interpolation) lies in the reported bin: 4 per octave
                want = np.percentile(err, q, method="inverted_cdf")
                assert want / 1.1181 <= row[col] <= want * 1.1181, (col, row[col], want)
        dev = np.degrees(np.abs(M.wrap_angle(psi - M.circular_mean(psi))))
        for q, col in ((50, "yaw_dev_p50_deg"), (95, "yaw_dev_p95_deg")):
            want = np.percentile(dev, q, method="inverted_cdf")
            assert want / 1.1181 <= row[col] <= want * 1.1181, (col, row[col], want)
    finally:
        sim.release()


@pytest.mark.parametrize("n_frozen", [0, 7])
def test_min_distance_and_near_misses_match_brute_force(backend, n_frozen):
    # every pair counts (siblings too), each once; pairs of two frozen UAVs do not
    n = 120
    x = scatter(n, 9.0, 21)
    frozen = np.zeros(n, bool)
    frozen[np.random.default_rng(2).choice(n, n_frozen, replace=False)] = True
    cfg = small_config(n=n, output__safety_distance=0.8)
    sim = Engine(cfg, InitialState(x, np.zeros((n, 2)), np.zeros(n)), frozen=frozen)
    try:
        sim.compute_forces(with_metrics=True)
        row = sim.metrics()
        xs = sim.state().x
        d = np.linalg.norm(xs[:, None] - xs[None], axis=2)
        iu = np.triu_indices(n, 1)
        keep = ~(frozen[iu[0]] & frozen[iu[1]])
        dp = d[iu][keep]
        r0 = cfg.model.r0
        assert row["min_dist"] == pytest.approx(min(dp.min(), r0),
                                                rel=TOL[cfg.precision]["min_distance"])
        assert row["near_miss"] == int((dp < 0.8).sum()) > 0
    finally:
        sim.release()


def test_recorder_row_has_exactly_the_declared_columns(backend):
    # MetricsRecorder owns the columns: the run's own first, the controller's, the swarm's
    from taichi_swarm.metrics import LAYER_STATS, RUN_COLUMNS, SWARM_COLUMNS, columns, layer_column

    x = scatter(81, 20.0, 3)
    sim = make_sim(x)
    try:
        sim.compute_forces(with_metrics=True)
        cols = sim.columns()
        assert sim.L == 4 and cols == columns(sim.L) and len(set(cols)) == len(cols)
        assert cols[: len(RUN_COLUMNS)] == RUN_COLUMNS
        assert set(sim.controller.metric_columns()) == {
            layer_column(s, m) for m in range(1, 5) for s in LAYER_STATS}
        assert set(SWARM_COLUMNS) <= set(cols)
        row = sim.metrics()
        assert sorted(row) == sorted(c for c in cols if c not in RUN_COLUMNS)
    finally:
        sim.release()


@pytest.mark.parametrize("block", [1, 64])
def test_yaw_histogram_and_deviation_partials_match_numpy(backend, block):
    """The second metric pass against numpy: each block's largest |v - mean v|, largest
    yaw deviation and sum of |v - mean v|^2, and the yaw-deviation histogram, with several
    blocks per histogram row (block 1: HIST_GROUP > 1 on the CPU, the last row holding
    one block) and with one."""
    from taichi_swarm.kernels import metrics as KM
    from taichi_swarm.kernels.fields import MetricFields, SwarmFields
    from taichi_swarm.kernels.histogram import BIN_OFFSET, BIN_SHIFT
    from taichi_swarm.kernels.limits import HIST_BINS
    from taichi_swarm.metrics import wrap_angle

    cap = 4096
    sw, mp = SwarmFields(cap), MetricFields(cap, block)
    G = mp.HIST_GROUP                   # block 1: a last histogram row of one block
    n = 3001 if G == 1 else G * (3000 // G) + 1
    mp.uav_hist.from_numpy(np.full(mp.uav_hist.shape, 7, np.int32))   # rows are reset
    rng = np.random.default_rng(5)
    v = rng.normal(size=(cap, 2)).astype(np.float32)
    psi = rng.uniform(-np.pi, np.pi, cap).astype(np.float32)
    sub = np.zeros(cap, np.int32)
    sub[rng.choice(n, 40, replace=False)] = -1                  # frozen: not counted
    sw.v.from_numpy(v)
    sw.psi.from_numpy(psi)
    sw.sub.from_numpy(sub)
    vm, mean_yaw = (0.1, -0.2), 0.4
    nb = -(-n // block)
    part = np.full((nb + 3, KM.N_UAV_COLS), -1.0)     # (the pass writes rows 0..nb-1)
    yaw_hist = np.full(HIST_BINS, -5, np.int32)
    KM.uav_deviation_partials(sw, mp, part, yaw_hist, n, block, G, vm[0], vm[1], 0.0,
                              mean_yaw)

    act = sub[:n] >= 0
    d2 = ((v[:n].astype(np.float64) - vm) ** 2).sum(1)
    yd = np.abs(wrap_angle(psi[:n].astype(np.float64) - mean_yaw))
    deg = (yd[act] * 57.29577951308232).astype(np.float32)
    bins = np.clip((deg.view(np.int32) >> BIN_SHIFT) - BIN_OFFSET, 0, HIST_BINS - 1)
    assert np.array_equal(yaw_hist, np.bincount(bins, minlength=HIST_BINS))
    assert np.all(part[nb:] == -1.0)
    for b in range(nb):
        sl = slice(b * block, min(n, (b + 1) * block))
        a = act[sl]
        vdev = np.sqrt(d2[sl][a]).max() if a.any() else 0.0
        ydev = yd[sl][a].max() if a.any() else 0.0
        assert part[b, KM.VDEV] == pytest.approx(vdev, rel=1e-12, abs=1e-300), b
        # the kernel wraps angles with the default float's pi: 1e-7 relative
        assert part[b, KM.YDEV] == pytest.approx(ydev, rel=1e-6), b
        assert part[b, KM.VDEV2] == pytest.approx(d2[sl][a].sum(), rel=1e-12, abs=1e-300), b


@pytest.mark.parametrize("block", [1, 64])
def test_first_pass_partials_match_numpy(backend, block):
    """The first metric pass against float64 numpy, block by block: the kinetic energy
    (sum and largest), the force kernel's per-UAV terms, and the velocity sums, yaw
    (sin, cos) sums and count of the UAVs in a subgroup (frozen ones left out of those),
    written to rows 0..nb-1 of the host array and nowhere else."""
    from taichi_swarm.kernels import metrics as KM
    from taichi_swarm.kernels.fields import SwarmFields

    cap = 4096
    sw = SwarmFields(cap)
    n = 3001
    rng = np.random.default_rng(11)
    v = rng.normal(size=(cap, 2)).astype(np.float32)
    psi = rng.uniform(-np.pi, np.pi, cap).astype(np.float32)
    w_obs = rng.uniform(0.0, 3.0, cap).astype(np.float32)
    dmin = rng.uniform(0.1, 2.0, cap).astype(np.float32)
    near = rng.integers(0, 4, cap).astype(np.int32)
    sub = np.zeros(cap, np.int32)
    sub[rng.choice(n, 40, replace=False)] = -1                  # frozen
    sub[:block] = -1                        # a block with no UAV in a subgroup
    for name, a in (("v", v), ("psi", psi), ("w_obs", w_obs), ("dmin", dmin),
                    ("near", near), ("sub", sub)):
        getattr(sw, name).from_numpy(a)
    nb = -(-n // block)
    part = np.full((nb + 3, KM.N_UAV_COLS), -1.0)
    KM.uav_partials(sw, part, n, block)

    act = sub[:n] >= 0
    v64 = v[:n].astype(np.float64)
    ke = 0.5 * (v[:n] ** 2).sum(1).astype(np.float64)
    assert np.all(part[nb:] == -1.0)
    for b in range(nb):
        sl = slice(b * block, min(n, (b + 1) * block))
        a = act[sl]
        assert part[b, KM.KE] == pytest.approx(ke[sl].sum(), rel=1e-6), b
        assert part[b, KM.KEMAX] == pytest.approx(ke[sl].max(), rel=1e-6), b
        assert part[b, KM.W] == pytest.approx(w_obs[sl].astype(np.float64).sum(), rel=1e-12), b
        assert part[b, KM.DMIN] == dmin[sl].min(), b
        assert part[b, KM.NEAR] == near[sl].sum(), b
        assert part[b, KM.ACTIVE] == a.sum(), b
        assert part[b, KM.VX] == pytest.approx(v64[sl][a, 0].sum(), rel=1e-12, abs=1e-12), b
        assert part[b, KM.VY] == pytest.approx(v64[sl][a, 1].sum(), rel=1e-12, abs=1e-12), b
        assert part[b, KM.VZ] == 0.0, b
        ps = psi[:n][sl][a].astype(np.float64)     # the polynomials: error < 1e-6 each
        assert part[b, KM.SIN] == pytest.approx(np.sin(ps).sum(), abs=1e-6 * (a.sum() + 1)), b
        assert part[b, KM.COS] == pytest.approx(np.cos(ps).sum(), abs=1e-6 * (a.sum() + 1)), b


def test_hist_percentiles_match_an_independent_count():
    # bin b (b >= 1) holds values in [lo_b, hi_b) of the kernels' float32 bit pattern;
    # the q-quantile is the first bin whose running count reaches q * total
    from taichi_swarm import metrics as M
    from taichi_swarm.kernels.metrics import BIN_OFFSET, BIN_SHIFT

    rng = np.random.default_rng(8)
    for nbins in (16, 272):
        for _ in range(300):
            counts = rng.integers(0, 4, nbins) * (rng.random(nbins) < 0.2)
            qs = (0.5, 0.95, float(rng.random()))
            got = M.hist_percentiles(counts, qs)
            total = int(counts.sum())
            for q, g in zip(qs, got):
                if total == 0:
                    assert g == 0.0
                    continue
                run, b = 0, 0
                while run + counts[b] < q * total:
                    run += counts[b]
                    b += 1
                if b == 0:
                    assert g == 0.0
                    continue
                lo, hi = (np.array([b, b + 1], np.uint32) + BIN_OFFSET) << BIN_SHIFT
                lo, hi = (float(np.array([v], np.uint32).view(np.float32)[0]) for v in (lo, hi))
                assert g == np.sqrt(lo * hi) and lo < g < hi


def test_level_centroids_with_kept_spans_are_the_same_bits():
    from taichi_swarm import metrics as M
    from taichi_swarm.topology import build_topology

    x = scatter(300, 60.0, 2)
    topo = build_topology(x, 3)
    xs = x[topo.order]                 # slot order
    spans = M.level_spans(topo)
    again = M.level_centroids(topo, xs, spans)
    for m, c in enumerate(M.level_centroids(topo, xs)):
        assert np.array_equal(c, again[m])
        if m:                        # each node's centroid is the mean of its UAVs' slots
            first, end, size = spans[m - 1]
            assert np.array_equal(end - first, size[:, 0]) and (size > 0).all()
            ptr = topo.uav_ptr(m)
            want = np.array([xs[a:b].mean(axis=0) for a, b in zip(ptr[:-1], ptr[1:])])
            assert np.allclose(c, want, rtol=0, atol=1e-12)
    pairs = M.sibling_pairs(topo)
    assert np.array_equal(M.pair_distances(topo, xs, pairs),
                          M.pair_distances(topo, xs, pairs, spans))
