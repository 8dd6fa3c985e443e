"""kernels/dynamics.py: the integration step, actuator limits and the divergence guard;
energy (Lyapunov) monotonicity and the paper's formation figures."""

import numpy as np
import pytest

import taichi_swarm as ts
from taichi_swarm.runner import initial_state
from taichi_swarm.simulation import Engine, InitialState

from conftest import TOL, energy_trace, make_sim, scatter, slots, small_config


def check_integration(sim):
    """One step against semi-implicit Euler in float64 from the state the kernels saw."""
    m = sim.cfg.model
    tol = TOL[sim.cfg.precision]
    xs, vs = slots(sim, sim.fields.swarm.x), slots(sim, sim.fields.swarm.v)
    psi = slots(sim, sim.fields.swarm.psi)
    sim.compute_forces()
    f = slots(sim, sim.fields.swarm.f)
    vc = 1.5
    sim.integrate(v_cruise=vc)
    head = np.stack([np.cos(psi), np.sin(psi)], 1)
    v1 = vs + m.dt * (f - m.k1 * (vs - vc * head))
    x1 = xs + m.dt * v1
    np.testing.assert_allclose(slots(sim, sim.fields.swarm.v), v1, rtol=tol["velocities"],
                               atol=tol["velocities"])
    np.testing.assert_allclose(slots(sim, sim.fields.swarm.x), x1, rtol=tol["positions"],
                               atol=tol["positions_abs"])


def test_integrator_matches_semi_implicit_euler(precise_backend):
    n = 27
    x = scatter(n, 25.0, 3)
    v = np.random.default_rng(1).normal(0, 1, (n, 2))
    sim = make_sim(x, v=v, psi=np.random.default_rng(2).uniform(-3, 3, n),
                   precision=precise_backend.precision)
    try:
        check_integration(sim)
    finally:
        sim.release()


def _clip(w, limit):
    """Rows of w scaled down to norm <= limit (limit 0: off), float64."""
    if limit <= 0:
        return w
    norm = np.linalg.norm(w, axis=1, keepdims=True)
    return np.where(norm > limit, w * (limit / np.maximum(norm, 1e-300)), w)


@pytest.mark.parametrize("which", ["a_max", "v_max", "both"])
def test_actuator_limits_against_the_float64_step(backend, which):
    """The kernel's |u| <= a_max and |v| <= v_max (kernels/dynamics.py) against a float64
    step with the same clips, at limits that bind for about half the UAVs, so a clip
    that is skipped, scales wrongly or binds for all would each fail."""
    n = 27
    x = scatter(n, 25.0, 4)
    v = np.random.default_rng(5).normal(0, 1, (n, 2))
    psi = np.random.default_rng(6).uniform(-3, 3, n)
    free = make_sim(x, v=v, psi=psi)                  # no limits: |u| and |v| to set them
    try:
        m = free.cfg.model
        free.compute_forces()
        f = slots(free, free.fields.swarm.f)
        vs = slots(free, free.fields.swarm.v)
    finally:
        free.release()
    u = f - m.k1 * vs
    a_max = float(np.median(np.linalg.norm(u, axis=1))) if which != "v_max" else 0.0
    v_max = float(np.median(np.linalg.norm(vs + m.dt * _clip(u, a_max), axis=1))) \
        if which != "a_max" else 0.0
    sim = make_sim(x, v=v, psi=psi, model__a_max=a_max, model__v_max=v_max)
    try:
        xs = slots(sim, sim.fields.swarm.x)
        sim.compute_forces()
        np.testing.assert_array_equal(slots(sim, sim.fields.swarm.f), f)   # the same forces
        sim.integrate()
        v1 = _clip(vs + m.dt * _clip(u, a_max), v_max)
        x1 = xs + m.dt * v1
        tol = TOL[sim.cfg.precision]
        got_v = slots(sim, sim.fields.swarm.v)
        np.testing.assert_allclose(got_v, v1, rtol=tol["velocities"], atol=tol["velocities"])
        np.testing.assert_allclose(slots(sim, sim.fields.swarm.x), x1, rtol=tol["positions"],
                                   atol=tol["positions_abs"])
        unclipped = vs + m.dt * u
        for limit, w in ((a_max, u), (v_max, vs + m.dt * _clip(u, a_max))):
            if limit > 0:                             # the clip binds for some, not all
                binds = np.linalg.norm(w, axis=1) > limit
                assert 5 <= binds.sum() <= n - 5
        if which == "both":
            assert not np.allclose(got_v, unclipped, rtol=1e-3)
        speed = np.linalg.norm(got_v, axis=1)
        if v_max > 0:
            assert speed.max() <= v_max * (1 + 1e-5)
    finally:
        sim.release()


def test_frozen_uavs_stay_in_place(backend):
    n = 40
    x = scatter(n, 12.0, 5)
    frozen = np.zeros(n, bool)
    frozen[[3, 17, 30]] = True
    sim = Engine(small_config(n=n), InitialState(x, np.zeros((n, 2)), np.zeros(n)), frozen=frozen)
    try:
        x0 = sim.state().x
        for _ in range(10):
            sim.compute_forces()
            sim.integrate(v_cruise=2.0)
        st = sim.state()
        np.testing.assert_array_equal(st.x[frozen], x0[frozen])
        assert np.all(st.v[frozen] == 0) and np.all(np.any(st.x[~frozen] != x0[~frozen], axis=1))
    finally:
        sim.release()


def test_guard_counts_non_finite_and_huge_states(backend):
    n = 30
    v = np.zeros((n, 2))
    v[4] = [3.0, 4.0]                                 # the fastest: 5 m/s
    sim = make_sim(scatter(n, 20.0, 6), v=v)
    try:
        assert sim.guard() == (pytest.approx(5.0), 0)
        sw = sim.fields.swarm
        sw.x[2] = [float("nan"), 0.0]
        sw.v[7] = [0.0, float("-inf")]
        sw.x[9] = [2e30, 1.0]                         # beyond 1e30 counts as diverged
        vmax, bad = sim.guard()
        assert bad == 3 and vmax == pytest.approx(5.0)
    finally:
        sim.release()


@pytest.mark.parametrize("n,seed,law", [(27, 0, "paper"), (27, 3, "paper"), (81, 1, "paper"),
                                        (81, 5, "paper"), (81, 5, "continuous"),
                                        (243, 2, "continuous")])
def test_energy_never_increases_for_full_trees(backend, n, seed, law):
    cfg = small_config(n=n, seed=seed, model__collision=law)
    sim = Engine(cfg, initial_state(cfg))
    try:
        E = energy_trace(sim, 600)
        assert np.all(np.diff(E) <= 1e-5 * E[0]), np.diff(E).max() / E[0]
        assert E[-1] < 1e-2 * E[0]                    # and it really decays
    finally:
        sim.release()


def formation_only(seed, steps=800, log_every=50, **over):
    return small_config(seed=seed, formation__min_steps=steps, formation__max_steps=steps,
                        consensus__enabled=False, migration__enabled=False,
                        output__log_every=log_every, **over)


@pytest.mark.parametrize("seed", range(8))
def test_paper_case_formation(backend, seed):
    res = ts.run(formation_only(seed))
    assert res.status == "completed"
    met = res.metrics
    at = {int(s): i for i, s in enumerate(met["step"])}
    assert met["err_max_l1"][at[150]] < 0.5
    for m in (1, 2, 3):                         # the paper: within 2 m by about step 150
        assert met[f"err_max_l{m}"][at[150]] < 2.0
    assert met["err_max_l1"][at[800]] < 1e-3
    for m in (1, 2, 3):
        assert met[f"err_max_l{m}"][at[800]] < 1e-3
    assert met["min_dist"][at[800]] > 1.9       # nobody collides in the final formation
