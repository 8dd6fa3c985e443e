"""Yaw consensus: circular statistics, the kernels against numpy, schedules, the paper's figure 3."""

import math

import numpy as np
import pytest

import taichi_swarm as ts
from taichi_swarm import metrics as M
from taichi_swarm import reference as ref
from taichi_swarm.runner import initial_state
from taichi_swarm.simulation import Engine

from conftest import TOL, small_config


def test_circular_mean_across_the_cut():
    a = np.radians([179.0, -179.0])
    assert abs(abs(M.circular_mean(a)) - math.pi) < 1e-12          # 180, not 0
    assert M.yaw_spread_deg(a) == pytest.approx(1.0)
    assert M.polarization(a) == pytest.approx(math.cos(math.radians(1.0)))
    assert M.wrap_angle(np.array([math.pi, -math.pi, 3 * math.pi]))[0] == pytest.approx(math.pi)
    assert np.all(M.wrap_angle(np.array([-math.pi, 3 * math.pi])) == pytest.approx(math.pi))


def test_circular_stats_against_complex_reference():
    rng = np.random.default_rng(0)
    for _ in range(50):
        a = rng.normal(rng.uniform(-4, 4), rng.uniform(0.01, 1.5), rng.integers(1, 40))
        z = np.exp(1j * a).mean()
        assert M.circular_mean(a) == pytest.approx(np.angle(z), abs=1e-9)
        assert M.polarization(a) == pytest.approx(abs(z), abs=1e-12)
        d = np.degrees(np.abs(np.angle(np.exp(1j * (a - np.angle(z))))))
        assert M.yaw_spread_deg(a) == pytest.approx(d.max(), abs=1e-9)


def make(n, seed, **over):
    cfg = small_config(n=n, seed=seed, **over)
    st = initial_state(cfg)
    return Engine(cfg, st)


def check_heading_step(sim, layer):
    """One heading step of stage ``layer`` against ref.yaw_step (kappa 0.3, 4 deg per step)."""
    n, tol = sim.n, TOL[sim.cfg.precision]["angles"]
    psi = sim.fields.swarm.psi.to_numpy()[:n].astype(np.float64)
    want, want_dev = ref.yaw_step(sim.topology, psi, layer, 0.3, math.radians(4))
    dev = sim.heading_step(layer)
    got = sim.fields.swarm.psi.to_numpy()[:n].astype(np.float64)
    assert np.abs(M.wrap_angle(got - want)).max() < tol
    assert dev == pytest.approx(want_dev, abs=tol)


@pytest.mark.parametrize("n", [9, 27, 28, 100])
@pytest.mark.parametrize("layer", [0, 1, 2, 3])
def test_heading_step_matches_reference(backend, n, layer):
    sim = make(n, 1, consensus__kappa=0.3, consensus__omega_max_deg=200.0)   # 4 deg per step
    try:
        if layer > sim.L:
            pytest.skip("fewer layers")
        check_heading_step(sim, layer)
    finally:
        sim.release()


@pytest.mark.parametrize("layer", [0, 1, 3])
def test_heading_step_matches_reference_at_both_precisions(precise_backend, layer):
    sim = make(28, 1, consensus__kappa=0.3, consensus__omega_max_deg=200.0,
               precision=precise_backend.precision)
    try:
        check_heading_step(sim, layer)
    finally:
        sim.release()


def test_gain_one_agrees_in_one_step(backend):
    """The paper's eq. 23: with kappa = 1 and no rate limit, layer 1 agrees at once."""
    sim = make(27, 2, consensus__kappa=1.0, consensus__omega_max_deg=0.0)
    try:
        sim.heading_step(1)
        psi = sim.fields.swarm.psi.to_numpy()[:27].astype(np.float64)
        sub = sim.topology.ancestor_of_slots(1)
        for k in range(sim.topology.level_size(1)):
            assert M.yaw_spread_deg(psi[sub == k]) < 1e-4
        assert M.yaw_spread_deg(psi) > 10              # but not the whole swarm yet
    finally:
        sim.release()


def consensus_run(seed, tmp_path=None, **over):
    cfg = small_config(seed=seed, **over)
    return ts.run(cfg, tmp_path)


def test_sequential_schedule_order_and_monotone_spread(backend, tmp_path):
    res = consensus_run(0, tmp_path / "run", migration__enabled=False)
    assert res.status == "completed"
    data = ts.load_run(tmp_path / "run")
    met, yaws = data["metrics"], data["yaws"]
    topo = np.load(tmp_path / "run" / "topology.npz")
    steps = met["step"].astype(int)
    phase = met["phase"]
    layer = met["consensus_layer"].astype(int)
    cons = phase == "consensus"
    assert cons.any()
    # layers are visited in order 1, 2, 3
    seq = [layer[i] for i in np.nonzero(cons)[0]]
    assert seq == sorted(seq) and seq[0] == 1 and seq[-1] == 3
    # layer m + 1 starts only once every level-m group agrees within tol
    tol = math.radians(0.5)
    psi_by_step = {int(s): np.array([yaws[f"yaw_{i}"][j] for i in range(27)])
                   for j, s in enumerate(yaws["step"])}
    group_of = {1: topo["parent_1"]}
    group_of[2] = topo["parent_2"][topo["parent_1"]]
    for i in np.nonzero(cons)[0][1:]:
        if layer[i] != layer[i - 1]:
            m = layer[i - 1]
            psi = psi_by_step[int(steps[i])]
            g = group_of[m]
            for k in np.unique(g):
                a = psi[g == k]
                assert np.abs(M.wrap_angle(a - M.circular_mean(a))).max() < tol * 1.01
    # the spread never grows once the yaws lie within a half circle
    spread = met["yaw_spread_deg"][cons]
    for a, b in zip(spread[:-1], spread[1:]):
        if a < 90:
            assert b <= a + 1e-4


@pytest.mark.parametrize("seed", range(8))
def test_paper_case_consensus_and_migration(backend, seed):
    res = consensus_run(seed, output__log_every=5)
    assert res.status == "completed"
    cs = res.summary["consensus_steps"]
    assert 100 <= cs["yaw_spread_3deg"] <= 250, cs
    assert cs["yaw_spread_0.1deg"] <= 500, cs
    met = res.metrics
    mig = met["phase"] == "migration"
    assert mig.sum() * 5 >= 20.0 / 0.02 - 5
    r = [2.0, 4.0, 8.0]
    for m in (1, 2, 3):
        assert met[f"err_max_l{m}"][mig].max() < 0.01 * r[m - 1]
    assert met["vel_disagreement"][-1] < 0.01 * 2.0
    # the swarm really flies: the final speed is the cruise speed
    assert met["max_speed"][-1] == pytest.approx(2.0, rel=0.01)


def test_concurrent_schedule_converges(backend):
    res = consensus_run(1, consensus__schedule="concurrent", migration__duration=2.0)
    assert res.status == "completed"
    assert res.summary["settling_step"]["yaw_spread_3deg"] is not None
    assert res.summary["settling_step"]["yaw_spread_0.1deg"] is not None
    assert set(res.metrics["consensus_layer"][res.metrics["phase"] == "consensus"]) == {0}


@pytest.mark.parametrize("seed", [0, 3])
def test_deviation_from_the_group_target_never_grows_within_a_layer(backend, seed):
    sim = make(27, seed)
    try:
        layer, prev, seen = 1, None, set()
        for _ in range(600):
            dev = sim.heading_step(layer)
            if prev is not None:
                assert dev <= prev + 1e-5, (layer, prev, dev)
            prev = dev
            if dev < math.radians(0.5):
                seen.add(layer)
                if layer == sim.L:
                    break
                layer, prev = layer + 1, None
        assert seen == {1, 2, 3}
    finally:
        sim.release()


@pytest.mark.parametrize("layer", [0, 1, 3, 6])
def test_heading_step_matches_reference_on_a_large_graph(backend, layer):
    # levels of >= 2048 nodes: the sweeps' parallel loops, then their serial tail
    n = 30000
    sim = make(n, 2, consensus__kappa=0.3, consensus__omega_max_deg=200.0)
    try:
        assert sim.controller.n_parallel(1, sim.L) >= 2 and layer <= sim.L
        check_heading_step(sim, layer)
    finally:
        sim.release()


def test_settled_subgroups_keep_sums_equal_to_a_recomputation(backend):
    # yaw_update refreshes a subgroup's (sum sin, sum cos) only where a yaw moved; run
    # until the yaws stop moving (their steps round away), nudge a few, step once: the
    # kept and the refreshed sums must equal, bit for bit, the sums recomputed from the
    # yaws
    from taichi_swarm.kernels import consensus as C

    sim = make(3001, 4, consensus__kappa=0.5, consensus__omega_max_deg=200.0)   # (a
    try:                                  # last lane block of one UAV: 3001 = 8 * 375 + 1)
        sw, gr, n_sub = sim.fields.swarm, sim.fields.graph, sim.controller.n_sub
        settled = []
        for it in range(200):
            before = sw.psi.to_numpy()[: sim.n].copy()
            sim.heading_step(1)
            if it % 50 == 49:
                after = sw.psi.to_numpy()[: sim.n]
                settled.append(np.mean(after.view(np.int32) == before.view(np.int32)))
        assert max(settled) > 0.9                  # most yaws settled at some point
        psi = sw.psi.to_numpy()
        psi[: sim.n: 97] += np.float32(1e-3)       # then one step with a few moving,
        psi[sim.n - 1] += np.float32(1e-3)         # the last (partial) lane block's too
        sw.psi.from_numpy(psi)
        sim.headings.invalidate()
        before = psi[: sim.n].copy()
        sim.heading_step(1)
        moved = sw.psi.to_numpy()[: sim.n].view(np.int32) != before.view(np.int32)
        assert 0 < moved.mean() < 0.2
        kept = gr.S.to_numpy()[:n_sub].copy(), gr.MMu.to_numpy()[:n_sub].copy()
        C.yaw_sums_level1(sw, gr, n_sub)
        np.testing.assert_array_equal(kept[0], gr.S.to_numpy()[:n_sub])
        np.testing.assert_array_equal(kept[1], gr.MMu.to_numpy()[:n_sub])
    finally:
        sim.release()


def test_yaw_lanes_give_the_bits_of_the_scalar_sin_cos(precise_backend):
    # yaw_update sums the new yaws' sin and cos from lane blocks computed as vectors
    # (sincos_lanes: the range reduction as selects) where the level-1 sums of
    # yaw_sums_level1 call sincos_f one yaw at a time: every lane, the last partial block
    # too, must have sincos_f's bits (random yaws, the edges of the reduction and their
    # neighbours, zeros, tiny values)
    import taichi as ti

    from taichi_swarm.kernels.consensus import yaw_lanes
    from taichi_swarm.kernels.fastmath import sincos_f
    from taichi_swarm.kernels.fields import SwarmFields, YawLaneFields

    rng = np.random.default_rng(5)
    f32 = np.float32
    edges = [f32(np.pi), -f32(np.pi), f32(np.pi / 2), -f32(np.pi / 2), f32(0.0), -f32(0.0),
             f32(1e-30), -f32(1e-30), f32(3.0), -f32(3.0)]
    near = [np.nextafter(e, d) for e in edges for d in (f32(-4.0), f32(4.0))]
    psi = np.concatenate([np.array(edges + near, f32),
                          rng.uniform(-np.pi, np.pi, 20000).astype(f32)])
    psi = np.clip(psi, -f32(np.pi), f32(np.pi))
    n = psi.size - 3                        # a last block of fewer than LANES yaws
    assert n % YawLaneFields.LANES != 0
    sw, yl = SwarmFields(psi.size), YawLaneFields(psi.size)
    sw.psi.from_numpy(psi)
    want_s = ti.field(float, psi.size)
    want_c = ti.field(float, psi.size)

    @ti.kernel
    def both(n: ti.i32):
        for blk in range((n + yl.LANES - 1) // yl.LANES):
            yaw_lanes(sw, yl, blk, n)
        for i in range(n):
            want_s[i], want_c[i] = sincos_f(sw.psi[i])

    both(n)
    got_s = yl.sin.to_numpy().reshape(-1)[:n]
    got_c = yl.cos.to_numpy().reshape(-1)[:n]
    np.testing.assert_array_equal(got_s.view(np.int32), want_s.to_numpy()[:n].view(np.int32))
    np.testing.assert_array_equal(got_c.view(np.int32), want_c.to_numpy()[:n].view(np.int32))
    assert np.abs(got_s - np.sin(psi[:n].astype(np.float64))).max() < 1e-6   # and they are sines
    assert got_s.dtype == (np.float32 if precise_backend.precision == "f32" else np.float64)


def test_one_comparison_wrap_gives_the_bits_of_the_floor_wrap(backend):
    # the deviation metrics wrap a float32 yaw minus the float64 mean yaw (both in
    # [-pi, pi]) with wrap_near, one comparison, where wrap takes a division and a
    # floor: the same float64 bits for every such difference (random pairs, the edges,
    # their neighbours, equal pairs)
    import taichi as ti

    from taichi_swarm.kernels.consensus import wrap, wrap_near

    @ti.kernel
    def both(psi: ti.types.ndarray(), mean: ti.types.ndarray(), far: ti.types.ndarray(),
             near: ti.types.ndarray()):
        for i in range(psi.shape[0]):
            a = ti.cast(psi[i], ti.f64) - mean[i]
            far[i] = wrap(a)
            near[i] = wrap_near(a)

    rng = np.random.default_rng(3)
    pi32 = np.float32(np.pi)                         # above pi: a float32 yaw can be it
    e32 = np.array([pi32, np.nextafter(pi32, np.float32(0)), 0, 1e-30], np.float32)
    e32 = np.concatenate([e32, -e32])
    e64 = np.array([np.pi, np.nextafter(np.pi, 0), float(pi32), 0.0, 1e-300])
    e64 = np.concatenate([e64, -e64])
    m = 200_000
    psi = np.concatenate([np.repeat(e32, e64.size), rng.uniform(-np.pi, np.pi, m),
                          rng.uniform(-np.pi, np.pi, m), rng.uniform(3.0, np.pi, m)]
                         ).astype(np.float32)
    mean = np.concatenate([np.tile(e64, e32.size), rng.uniform(-np.pi, np.pi, m),
                           psi[-2 * m: -m].astype(np.float64),        # equal pairs
                           rng.uniform(-np.pi, -3.0, m)])
    far, near = np.zeros_like(mean), np.zeros_like(mean)
    both(psi, mean, far, near)
    assert np.array_equal(far.view(np.int64), near.view(np.int64))
    assert np.all(np.abs(far) <= float(pi32))
