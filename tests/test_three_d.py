"""dim = 3: the grid, forces, obstacles, energy, topology, start, outputs and the paper's
claims in space, each against an independent reference (brute force, float64 numpy)."""

import math

import numpy as np
import pytest

import taichi_swarm as ts
from taichi_swarm import reference as ref
from taichi_swarm.config import ConfigError, group_circumradius
from taichi_swarm.topology import (build_topology, hilbert_keys, hilbert_keys_3d,
                                   subgroup_tightness)

from conftest import TOL, brute_neighbours, energy_trace, make_sim, scatter, slots, small_config

RHO3 = (27 / 625) ** 1.5          # the paper's spacing in volume terms [UAVs per m^3]


def cube(n):
    return (n / RHO3) ** (1 / 3)


def faces_corners_outliers():
    """UAVs on cell faces, edges and corners (a lattice of spacing r0 / 2 = 1 m from the
    origin: every other point lies on a cell boundary), coincident ones, far outliers."""
    lat = np.stack(np.meshgrid(*[np.arange(5)] * 3), -1).reshape(-1, 3) * 1.0
    return np.concatenate([lat, scatter(60, 8.0, 9, dim=3), [[3.0, 3.0, 3.0]] * 3,
                           [[-0.0, 4.0, 2.0], [4.0, -1e-7, 2.0], [2.0, 2.0, -1e-7]],
                           [[1e5, -3e4, 5e3], [-7e4, 2e4, -1e4]]])


GRID_CASES = {   # name: (positions, grid mode: 1 dense, 2 folded)
    "lattice_on_faces_and_corners": (
        lambda: np.stack(np.meshgrid(*[np.arange(6)] * 3), -1).reshape(-1, 3) * 1.0, 1),
    "faces_corners_coincident_outliers": (faces_corners_outliers, 2),
    "random": (lambda: scatter(600, cube(600), 21, dim=3), 1),
    "clumps_over_40_km": (lambda: (np.random.default_rng(5).uniform(0, 4e4, (50, 1, 3))
                                   + np.random.default_rng(6).uniform(0, 3, (1, 8, 3))
                                   ).reshape(-1, 3), 2),
}


@pytest.mark.parametrize("case", list(GRID_CASES))
def test_grid_3d_neighbour_sets_equal_brute_force(backend, case):
    from taichi_swarm.kernels import grid as G

    make_x, mode = GRID_CASES[case]
    x = make_x()
    sim = make_sim(x)
    try:
        assert sim.cfg.dim == 3 and sim.fields.swarm.x.n == 3
        r0 = sim.cfg.model.r0
        tol = TOL[sim.cfg.precision]["distances"]
        for _ in range(2):           # a folded grid's second build takes the side the first measured
            sim.compute_forces(with_metrics=True)
            assert int(sim.fields.grid.meta[0]) == mode
            xs = slots(sim, sim.fields.swarm.x)
            for radius in (r0, 0.7 * r0, 0.5 * r0 + 1e-6):
                cnt = np.zeros(sim.n, np.int32)
                ids = np.zeros(sim.n, np.int64)
                G.grid_neighbours(sim.fields.swarm, sim.fields.grid, sim.n, radius, cnt, ids)
                want_cnt, want_ids, d = brute_neighbours(xs, radius)
                np.testing.assert_array_equal(cnt, want_cnt)
                np.testing.assert_array_equal(ids, want_ids)
        dmin = slots(sim, sim.fields.swarm.dmin)
        np.testing.assert_allclose(dmin, np.minimum(d.min(1), r0), rtol=tol, atol=tol)
        near = int(sim.fields.swarm.near.to_numpy()[: sim.n].sum())
        assert near == int(np.triu(d < sim.cfg.safety).sum())
    finally:
        sim.release()


def check_forces_3d(sim, **obstacles):
    m = sim.cfg.model
    tol = TOL[sim.cfg.precision]["forces"]
    sim.compute_forces(with_metrics=True)
    x = slots(sim, sim.fields.swarm.x)
    got = slots(sim, sim.fields.swarm.f)
    want = ref.layer_forces(sim.topology, x, sim.r_layer, m.zeta, m.d_clamp)
    want += ref.obstacle_repulsion(sim.topology, x, m.eta, m.r0, m.d_clamp, law=m.collision,
                                   **obstacles)
    assert got.shape[1] == 3 and np.abs(want[:, 2]).max() > 0
    np.testing.assert_allclose(got, want, rtol=tol, atol=tol * max(1.0, np.abs(want).max()))


@pytest.mark.parametrize("n,N0", [(2, 1), (27, 2), (64, 3), (125, 4), (200, 2), (82, 3)])
def test_forces_3d_match_brute_force(backend, n, N0):
    x = scatter(n, cube(n), 100 + n, dim=3)
    sim = make_sim(x, N0)
    try:
        check_forces_3d(sim)
    finally:
        sim.release()


def test_obstacles_3d_match_brute_force(backend):
    # a cylinder (a disc extruded), a sphere and the floor, each within r0 of some UAVs;
    # the continuous law, so the reference's force is checked at every distance
    n = 300
    side = cube(n)
    x = scatter(n, side, 3, dim=3)
    x[:, 2] += 0.5                                     # some UAVs within r0 of the floor
    cyl, sph = [0.4 * side, 0.5 * side, 1.5], [0.7 * side, 0.3 * side, 0.6 * side, 2.0]
    keep = (np.hypot(x[:, 0] - cyl[0], x[:, 1] - cyl[1]) > cyl[2]) \
        & (np.linalg.norm(x - sph[:3], axis=1) > sph[3])
    x = x[keep]
    sim = make_sim(x, 2, obstacles__discs=[cyl], obstacles__spheres=[sph], obstacles__floor=True,
                   obstacles__floor_z=0.0, model__collision="continuous")
    try:
        check_forces_3d(sim, discs=np.array([cyl]), spheres=np.array([sph]), floor_z=0.0)
        # each obstacle acts on someone
        xs = slots(sim, sim.fields.swarm.x)
        r0 = sim.cfg.model.r0
        assert (np.hypot(xs[:, 0] - cyl[0], xs[:, 1] - cyl[1]) - cyl[2] < r0).any()
        assert (np.linalg.norm(xs - sph[:3], axis=1) - sph[3] < r0).any()
        assert (xs[:, 2] < r0).any()
    finally:
        sim.release()


def test_large_3d_forces_match_numpy(backend):
    # n = 30000: the level sweeps run their parallel loops; the vectorised float64 reference
    n = 30000
    x = scatter(n, cube(n), 77, dim=3)
    for N0 in (2, 3):
        sim = make_sim(x, N0)
        try:
            m = sim.cfg.model
            tol = TOL[sim.cfg.precision]["forces"]
            st = ref.NumpyStepper(sim.topology, sim.r_layer, m.zeta, m.eta, m.r0, m.k1, m.dt,
                                  m.d_clamp)
            xs = slots(sim, sim.fields.swarm.x)
            sim.compute_forces(with_metrics=True)
            got = slots(sim, sim.fields.swarm.f)
            want = st.forces(xs)
            np.testing.assert_allclose(got, want, rtol=tol, atol=tol * np.abs(want).max())
        finally:
            sim.release()


@pytest.mark.parametrize("n,N0,law", [(64, 3, "paper"), (256, 2, "continuous")])
def test_energy_3d_never_increases(backend, n, N0, law):
    from taichi_swarm.initial import initial_state
    from taichi_swarm.simulation import Engine

    cfg = small_config(n=n, N0=N0, dim=3, seed=n + N0, model__collision=law)
    sim = Engine(cfg, initial_state(cfg))
    try:
        # the energy function (kinetic plus layer and obstacle potentials) against float64
        # numpy, at the start (near the end it is a difference of float32 rounding)
        m = cfg.model
        x = slots(sim, sim.fields.swarm.x)
        want = ref.energy(sim.topology, x, 0 * x, sim.r_layer, m.zeta, m.eta, m.r0, m.d_clamp,
                          law)
        E = energy_trace(sim, 600)
        assert E[0] == pytest.approx(want["energy"], rel=TOL[cfg.precision]["energies"])
        assert np.all(np.diff(E) <= 1e-5 * E[0]), np.diff(E).max() / E[0]
        assert E[-1] < 1e-2 * E[0]
    finally:
        sim.release()


def test_groups_of_four_settle_as_regular_tetrahedra(backend):
    cfg = small_config(n=64, N0=3, dim=3, seed=1, consensus__enabled=False,
                       migration__enabled=False)
    res = ts.run(cfg)
    assert res.status == "completed"
    final = res.summary["final"]
    r = cfg.layer_distances()
    for m in (1, 2, 3):
        assert final[f"err_max_l{m}"] < 0.02 * r[m - 1]
    # every subgroup: its 6 pair distances equal r_1, so its reach is the tetrahedron's
    from taichi_swarm.initial import initial_state

    st = res.final_state
    sub = build_topology(initial_state(cfg).x, 3).subgroup_of_ids()
    for k in range(sub.max() + 1):
        p = st.x[sub == k]
        assert p.shape[0] == 4
        d = np.linalg.norm(p[:, None] - p[None], axis=-1)[np.triu_indices(4, 1)]
        np.testing.assert_allclose(d, r[0], rtol=0.02)
        reach = np.linalg.norm(p - p.mean(0), axis=1).max()
        assert reach == pytest.approx(group_circumradius(4, 3) * r[0], rel=0.03)


def test_layer_rule_uses_the_tetrahedron():
    c2, c3 = group_circumradius(4, 2), group_circumradius(4, 3)
    assert c2 == pytest.approx(1 / math.sqrt(2)) and c3 == pytest.approx(math.sqrt(6) / 4)
    r2 = small_config(n=4 ** 4, N0=3, model__r=[2.0]).layer_distances()
    r3 = small_config(n=4 ** 4, N0=3, dim=3, model__r=[2.0]).layer_distances()
    assert r3[1] == pytest.approx(2 * c3 * 2.0 + 2.0 * 1.25) and r3[1] < r2[1]
    # triangles and pairs are the same in space
    assert small_config(n=81, dim=3).layer_distances() == small_config(n=81).layer_distances()


def skilling_bit_by_bit(p, bits):
    """Skilling's transform written plainly: one bit of one axis at a time, then the
    index's bits collected one by one (the reference of the batched, branch-free form)."""
    lo = p.min(axis=0)
    span = float(np.max(p.max(axis=0) - lo))
    out = []
    for row in np.floor((p - lo) / span * ((1 << bits) - 1)).astype(np.int64):
        X = [int(v) for v in row]
        q = 1 << (bits - 1)
        while q > 1:
            for i in range(3):
                if X[i] & q:
                    X[0] ^= q - 1
                else:
                    t = (X[0] ^ X[i]) & (q - 1)
                    X[0] ^= t
                    X[i] ^= t
            q >>= 1
        X[1] ^= X[0]
        X[2] ^= X[1]
        t, q = 0, 1 << (bits - 1)
        while q > 1:
            if X[2] & q:
                t ^= q - 1
            q >>= 1
        d = 0
        for b in range(bits - 1, -1, -1):
            for i in range(3):
                d = (d << 1) | (((X[i] ^ t) >> b) & 1)
        out.append(d)
    return np.array(out, np.int64)


@pytest.mark.parametrize("bits", [1, 2, 3, 7, 21])
def test_hilbert_3d_keys_equal_skilling_bit_by_bit(bits):
    rng = np.random.default_rng(bits)
    p = np.concatenate([rng.uniform(-5.0, 30.0, (1500, 3)),
                        [[-5, -5, -5], [30, 30, 30], [-5, 30, -5], [30, -5, 30]]])
    np.testing.assert_array_equal(hilbert_keys_3d(p, bits), skilling_bit_by_bit(p, bits))


def test_hilbert_3d_is_a_curve_and_groups_as_tight_as_greedy():
    g = np.stack(np.meshgrid(*[np.arange(8)] * 3), -1).reshape(-1, 3).astype(float)
    k = hilbert_keys_3d(g, bits=3)
    assert sorted(k.tolist()) == list(range(512))
    assert np.all(np.abs(np.diff(g[np.argsort(k)], axis=0)).sum(1) == 1)
    # at the full 21 bits the lattice's points fall in distinct top-level cells, in order:
    # their keys are distinct and sort them along the same curve
    k21 = hilbert_keys(g * 1.7 + 3.0)
    assert np.unique(k21).size == 512 and k21.max() < 2 ** 63
    assert np.array_equal(np.argsort(k21), np.argsort(k))
    x = scatter(3000, cube(3000), 11, dim=3)
    for N0 in (2, 3):
        topo = build_topology(x, N0)
        topo.check()
        ours = subgroup_tightness(x, topo.subgroup_of_ids())
        greedy = subgroup_tightness(x, ref.greedy_nn_grouping(x, N0 + 1))
        assert ours <= 1.10 * greedy, (N0, ours, greedy)


def test_scatter_3d_box_density_and_lattice():
    from taichi_swarm.initial import initial_state

    cfg = small_config(n=1000, dim=3, seed=4)
    x = initial_state(cfg).x
    side = cube(1000)
    assert x.shape == (1000, 3) and cfg.scatter_side == pytest.approx(side)
    assert np.all(x[:, :2] >= 0) and np.all(x[:, :2] <= side)
    assert np.all(x[:, 2] >= cfg.altitude) and np.all(x[:, 2] <= cfg.altitude + side)
    assert np.array_equal(x, initial_state(cfg).x)                     # seeded
    assert not np.array_equal(x, initial_state(cfg.replace(seed=5)).x)
    band = small_config(n=1000, dim=3, height=5.0, altitude=30.0)
    xb = initial_state(band).x
    assert xb[:, 2].min() >= 30.0 and xb[:, 2].max() <= 35.0
    assert band.scatter_side ** 2 * 5.0 * RHO3 == pytest.approx(1000)
    pad = small_config(n=500, dim=3, init_min_separation=1.5, seed=2)
    xp = initial_state(pad).x
    d = np.linalg.norm(xp[:, None] - xp[None], axis=-1) + np.eye(500) * 1e9
    assert d.min() >= 1.5


@pytest.mark.parametrize("over,field", [
    ({"dim": 4}, "dim"),
    ({"height": 5.0}, "height"),
    ({"obstacles__spheres": [[1.0, 2.0, 3.0, 1.0]]}, "obstacles.spheres"),
    ({"obstacles__floor": True}, "obstacles.floor"),
    ({"output__frame_view": "side"}, "output.frame_view"),
    ({"dim": 3, "obstacles__spheres": [[1.0, 2.0, 3.0]]}, "obstacles.spheres[0]"),
    ({"dim": 3, "obstacles__spheres": [[1.0, 2.0, 3.0, -1.0]]}, "obstacles.spheres[0] radius"),
    ({"dim": 3, "realism__p_loss": 0.1}, "realism.p_loss"),
    ({"dim": 3, "realism__wind": [1.0, 0.0]}, "realism.wind"),
    ({"obstacles__floor_z": 5.0}, "obstacles.floor_z"),
    ({"output__frame_color": "altitude"}, "output.frame_color"),
    ({"dim": 3, "obstacles__floor_z": 5.0}, "obstacles.floor_z"),
    ({"dim": 3, "obstacles__floor": True, "altitude": -5.0}, "altitude"),
    ({"dim": 3, "obstacles__spheres": [[7.0, 7.0, 17.0, 30.0]]}, "obstacles.spheres[0]"),
    ({"dim": 3, "controller": "olfati_saber", "flocking__reference": [1.0, 2.0]},
     "flocking.reference"),
    ({"dim": 3, "output__frame_view": "front"}, "output.frame_view"),
])
def test_bad_3d_settings_name_their_field(over, field):
    with pytest.raises(ConfigError) as e:
        small_config(**over)
    msg = str(e.value)
    assert msg.startswith(field + ":") and "\n" not in msg, msg


def test_init_arrays_3d_and_shape_errors(backend, tmp_path):
    x = scatter(27, cube(27), 3, dim=3) + [0, 0, 10]
    sim = ts.Simulation(small_config(n=27, dim=3), init={"x": x})
    try:
        np.testing.assert_allclose(sim.state().x, x, rtol=1e-6)
        sim.step(5)
        assert sim.state().x.shape == (27, 3)
    finally:
        sim.close()
    with pytest.raises(ValueError, match=r"x must have shape \(n, 3\).*dim = 3"):
        ts.Simulation(small_config(n=27, dim=3), init={"x": x[:, :2]})
    with pytest.raises(ConfigError, match="inside obstacles.spheres"):
        np.savez(tmp_path / "s.npz", x=x)
        ts.Simulation(small_config(n=27, dim=3, init=str(tmp_path / "s.npz"),
                                   obstacles__spheres=[list(x[0]) + [0.5]]))


def test_floor_keeps_uavs_above_it(backend):
    # a swarm scattered just above the floor, with the paper's (discontinuous) law
    cfg = small_config(n=243, dim=3, seed=3, height=3.0, altitude=0.2, obstacles__floor=True,
                       formation__max_steps=400, consensus__enabled=False,
                       migration__enabled=False, output__log_every=10)
    res = ts.run(cfg)
    assert res.status == "completed"
    assert res.final_state.x[:, 2].min() > 0.0
    free = ts.run(cfg.replace(obstacles=cfg.obstacles.__class__()))
    assert free.final_state.x[:, 2].min() < 0.0      # without it some sink below z = 0


def test_run_3d_outputs_resume_and_frames(backend, tmp_path):
    from taichi_swarm.frames import list_frames

    cfg = small_config(n=81, dim=3, seed=2, formation__max_steps=120, consensus__max_steps=60,
                       migration__duration=0.6, output__checkpoint_every=50,
                       output__frame_every=100, output__frame_color="altitude")
    full = ts.run(cfg, out_dir=tmp_path / "full")
    assert full.status == "completed"
    st = np.load(tmp_path / "full" / "state_final.npz")
    assert st["x"].shape == (81, 3) and st["v"].shape == (81, 3)
    frames = list_frames(tmp_path / "full")
    assert len(frames) >= 2
    side = ts.run(cfg.replace(output=cfg.output.__class__(
        **{**cfg.output.__dict__, "frame_view": "side", "checkpoint_every": 0})),
        out_dir=tmp_path / "side")
    assert side.status == "completed"
    assert frames[0].read_bytes() != list_frames(tmp_path / "side")[0].read_bytes()
    assert np.isfinite(full.metrics["energy"]).all()
    # resume from the last checkpoint gives the same bytes (3-D state and checkpoint)
    from conftest import final_arrays, resume_as_if_interrupted

    out = tmp_path / "full"
    ref_csv, ref = (out / "metrics.csv").read_bytes(), final_arrays(out)
    res = resume_as_if_interrupted(out)
    assert res.status == "completed"
    assert (out / "metrics.csv").read_bytes() == ref_csv and final_arrays(out) == ref


def test_trajectory_3d_and_horizontal_migration(backend, tmp_path):
    pytest.importorskip("gsd")
    cfg = small_config(n=27, dim=3, seed=1, output__trajectory_every=50,
                       formation__max_steps=300, consensus__max_steps=250,
                       migration__duration=6.0)
    res = ts.run(cfg, out_dir=tmp_path / "run")
    assert res.status == "completed"
    tr = ts.read_trajectory(tmp_path / "run")
    assert all(x.shape == (27, 3) for x in tr["x"])
    np.testing.assert_allclose(tr["x"][-1], res.final_state.x, atol=1e-4)
    # migration flies horizontally: between two of its frames the centroid's height stays
    # while its ground track moves (2 m/s for 1 s; the last frame is the final step)
    before, last = tr["x"][-3], tr["x"][-2]
    assert tr["step"][-2] - tr["step"][-3] == 50
    assert abs(last[:, 2].mean() - before[:, 2].mean()) < 1e-2
    assert np.linalg.norm(last[:, :2].mean(0) - before[:, :2].mean(0)) == pytest.approx(2.0, rel=0.05)


def test_paper_claims_in_3d(backend):
    # the paper's 27-UAV case in space, seeds 0-7: every layer within 2 m by step 150 and
    # under 1e-3 m by step 800, nobody closer than 1.9 m at the end
    for seed in range(8):
        cfg = small_config(seed=seed, dim=3, formation__min_steps=800, formation__max_steps=800,
                           consensus__enabled=False, migration__enabled=False,
                           output__log_every=50)
        res = ts.run(cfg)
        met = res.metrics
        at = {int(s): i for i, s in enumerate(met["step"])}
        for m in (1, 2, 3):
            assert met[f"err_max_l{m}"][at[150]] < 2.0, (seed, m)
            assert met[f"err_max_l{m}"][at[800]] < 1e-3, (seed, m)
        assert met["min_dist"][at[800]] > 1.9


def test_olfati_saber_3d_matches_the_float64_reference(backend):
    # the flat baseline in space: lattice, velocity consensus, a cylinder, a sphere and the
    # floor as beta agents, and the gamma agent, against the brute-force reference
    from taichi_swarm import reference_flocking as rf
    from taichi_swarm.config import config_from_dict
    from taichi_swarm.simulation import Engine
    from taichi_swarm.state import SwarmState

    n = 4000
    side = (n * 2.0 ** 3) ** (1 / 3)               # about 2 m spacing: neighbours within r
    rng = np.random.default_rng(4)
    x = rng.uniform(0, side, (n, 3))
    cyl, sph = [0.3 * side, 0.4 * side, 2.0], [0.7 * side, 0.6 * side, 0.5 * side, 2.5]
    ok = (np.hypot(x[:, 0] - cyl[0], x[:, 1] - cyl[1]) > cyl[2] + 0.1) \
        & (np.linalg.norm(x - sph[:3], axis=1) > sph[3] + 0.1)
    x = x[ok]
    n = x.shape[0]
    v = rng.normal(0, 0.5, (n, 3))
    cfg = config_from_dict({"n": n, "dim": 3, "controller": "olfati_saber",
                            "consensus": {"schedule": "vicsek"},
                            "obstacles": {"discs": [cyl], "spheres": [sph], "floor": True,
                                          "floor_z": 0.0}})
    eng = Engine(cfg, SwarmState(x, v, rng.uniform(-np.pi, np.pi, n), 0))
    try:
        eng.compute_forces(with_metrics=True)
        a = eng.fields.swarm.f.to_numpy()[:n].astype(np.float64)
        got = np.empty_like(a)
        got[eng.slot_rows] = a
        f = cfg.flocking
        want = rf.olfati_saber_accel(x, v, 2.0, c_alpha=f.c1_alpha, c_alpha_v=f.c2_alpha,
                                     c_beta=f.c1_beta, c_beta_v=f.c2_beta,
                                     discs=np.array([cyl]), spheres=np.array([sph]), floor_z=0.0,
                                     q_r=x.mean(axis=0), c1=f.c1_gamma, c2=f.c2_gamma,
                                     chunk=2000)
        assert np.abs(got - want).max() < TOL[cfg.precision]["forces"] * np.abs(want).max()
        r_b = 1.2 * 0.6 * 2.0
        assert (np.hypot(x[:, 0] - cyl[0], x[:, 1] - cyl[1]) - cyl[2] < r_b).any()
        assert (np.linalg.norm(x - sph[:3], axis=1) - sph[3] < r_b).any()
        assert (x[:, 2] < r_b).any()
        # without the obstacles the beta terms are gone: they were exercised
        bare = rf.olfati_saber_accel(x, v, 2.0, c_alpha=f.c1_alpha, c_alpha_v=f.c2_alpha,
                                     q_r=x.mean(axis=0), c1=f.c1_gamma, c2=f.c2_gamma,
                                     chunk=2000)
        assert np.abs(bare - want).max() > 0.1
    finally:
        eng.release()


def test_a_flat_3d_swarm_is_the_2d_swarm(backend):
    # UAVs at one height, the same layer graph: the 3-D engine gives the 2-D engine's forces
    # (no vertical part) and metrics, and stays in the plane
    from taichi_swarm.simulation import Engine
    from taichi_swarm.state import SwarmState

    n = 500
    x2 = scatter(n, 25.0 * np.sqrt(n / 27), 31)
    v2 = np.random.default_rng(2).normal(0, 0.3, (n, 2))
    topo = build_topology(x2, 2)
    x3 = np.concatenate([x2, np.full((n, 1), 12.5)], axis=1)
    v3 = np.concatenate([v2, np.zeros((n, 1))], axis=1)
    psi = np.zeros(n)
    flat = Engine(small_config(n=n), SwarmState(x2, v2, psi, 0), topology=topo)
    space = Engine(small_config(n=n, dim=3), SwarmState(x3, v3, psi, 0), topology=topo)
    try:
        tol = TOL[flat.cfg.precision]
        for _ in range(3):
            flat.compute_forces(with_metrics=True)
            space.compute_forces(with_metrics=True)
            f2, f3 = slots(flat, flat.fields.swarm.f), slots(space, space.fields.swarm.f)
            assert np.all(f3[:, 2] == 0.0)
            np.testing.assert_allclose(f3[:, :2], f2, rtol=tol["forces"],
                                       atol=tol["forces"] * np.abs(f2).max())
            m2, m3 = flat.metrics(), space.metrics()
            for key in ("energy", "err_max_l1", "err_max_l2", "min_dist", "vel_disagreement"):
                assert m3[key] == pytest.approx(m2[key], rel=tol["energies"] * 10, abs=1e-6), key
            flat.integrate()
            space.integrate()
        assert np.all(slots(space, space.fields.swarm.x)[:, 2] == np.float32(12.5))
    finally:
        flat.release()
        space.release()


def test_olfati_saber_3d_resumes_exactly(backend, tmp_path):
    # its checkpoint holds the reference point as a 3-vector
    from conftest import final_arrays, resume_as_if_interrupted

    cfg = small_config(n=200, dim=3, seed=3, controller="olfati_saber",
                       obstacles__floor=True, altitude=1.0, formation__max_steps=150,
                       consensus__max_steps=60, migration__duration=0.6,
                       output__checkpoint_every=100)
    out = tmp_path / "run"
    assert ts.run(cfg, out_dir=out).status == "completed"
    ref_csv, ref = (out / "metrics.csv").read_bytes(), final_arrays(out)
    assert resume_as_if_interrupted(out).status == "completed"
    assert (out / "metrics.csv").read_bytes() == ref_csv and final_arrays(out) == ref


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_issue_command_n4096_settles_as_tetrahedra(seed, tmp_path):
    # `taichi-swarm run experiments/paper_n27.toml --set dim=3 --set N0=3 --set n=4096`:
    # every layer under 2% of its r_m and the swarm at rest within the automatic budget,
    # and the final row (after consensus and migration) still in formation (-m slow:
    # about a minute per seed)
    from conftest import PAPER, cli

    out = tmp_path / "run"
    p = cli("run", PAPER, "--set", "dim=3", "--set", "N0=3", "--set", "n=4096", "--seed", seed,
            "--set", "output.log_every=10", "--quiet", "--out", out)
    assert p.returncode == 0, p.stderr
    man = ts.load_run(out)["manifest"]
    settle, fin, r = man["summary"]["settling_step"], man["summary"]["final"], man["layer_distances"]
    assert settle["all_layers_err_2pct"] is not None and settle["at_rest"] is not None
    assert all(fin[f"err_max_l{m + 1}"] < 1e-3 * r[m] for m in range(len(r)))
