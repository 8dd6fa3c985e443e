"""taichi_swarm/realism.py and kernels/realism.py: sensing noise, broadcast loss and delay,
wind, against their definitions; zero conditions change nothing; runs stay exact."""

import json
import re

import numpy as np
import pytest

import taichi_swarm as ts
from taichi_swarm import realism as R
from taichi_swarm.config import ConfigError

from conftest import (PAPER, cli, final_arrays, make_sim, resume_as_if_interrupted, scatter, slots,
                      small_config)

QUICK = dict(formation__max_steps=150, consensus__max_steps=60, migration__duration=0.6,
             output__checkpoint_every=0)


def set_positions(sim, x_slots):
    buf = np.zeros((sim.fields.cap, 2), sim._np_float)
    buf[: sim.n] = x_slots
    sim.fields.swarm.x.from_numpy(buf)


def view(sim):
    return slots(sim, sim.conditions.rf.x_hat)


def test_zero_conditions_are_the_ideal_model_bit_for_bit(backend, tmp_path):
    base = small_config(n=81, seed=2, **QUICK)
    zero = small_config(n=81, seed=2, realism__sensing_sigma=0.0, realism__p_loss=0.0,
                        realism__delay=0.0, realism__wind=[0.0, 0.0], realism__gust_tau=3.0,
                        realism__drag=2.0, **QUICK)
    assert not zero.realism.active
    a, b = tmp_path / "a", tmp_path / "b"
    assert ts.run(base, a).status == ts.run(zero, b).status == "completed"
    assert (a / "metrics.csv").read_bytes() == (b / "metrics.csv").read_bytes()
    assert final_arrays(a) == final_arrays(b)


def test_white_noise_is_the_seeded_normal_of_each_uav(backend):
    n, sigma = 4000, 0.3
    sim = make_sim(scatter(n, 400.0, 3), realism__sensing_sigma=sigma, seed=5)
    try:
        x = slots(sim, sim.fields.swarm.x)
        for step in (0, 1, 7):
            sim.step_count = step
            sim.conditions.broadcast()
            err = view(sim) - x
            want = sigma * R.normal_pair(5, R.STREAM_SENSE_X, step, sim.slot_ids)
            np.testing.assert_allclose(err, want, atol=2e-4)   # float32 positions ~ 400 m
            e = err.ravel()
            assert abs(e.mean()) < 4 * sigma / np.sqrt(e.size)
            assert abs(e.var() / sigma ** 2 - 1) < 0.05
        # successive steps are independent
        sim.step_count = 8
        sim.conditions.broadcast()
        e8 = (view(sim) - x).ravel()
        assert abs(np.corrcoef(e, e8)[0, 1]) < 0.05
    finally:
        sim.release()


def test_correlated_noise_has_its_time_constant_and_variance(backend):
    n, sigma, tau, dt = 2000, 0.2, 0.4, 0.02
    sim = make_sim(scatter(n, 400.0, 4), realism__sensing_sigma=sigma, realism__sensing_tau=tau)
    try:
        x = slots(sim, sim.fields.swarm.x)
        series = []
        for step in range(300):
            sim.step_count = step
            sim.conditions.broadcast()
            series.append(view(sim)[:, 0] - x[:, 0])
        e = np.array(series)[100:]                     # after 5 tau: stationary
        assert abs(e.var() / sigma ** 2 - 1) < 0.08
        lag = int(round(tau / dt))
        rho = np.mean(e[:-lag] * e[lag:]) / e.var()
        assert abs(rho - np.exp(-1)) < 0.05
        rho1 = np.mean(e[:-1] * e[1:]) / e.var()
        assert abs(rho1 - np.exp(-dt / tau)) < 0.02
    finally:
        sim.release()


def test_a_lost_broadcast_leaves_the_view_unchanged(backend):
    n, p = 3000, 0.4
    sim = make_sim(scatter(n, 300.0, 6), realism__p_loss=p, seed=9)
    try:
        x = slots(sim, sim.fields.swarm.x)
        prev = view(sim)
        for step in range(1, 6):
            x = x + np.array([0.5, -0.25])             # the UAVs move between broadcasts
            set_positions(sim, x)
            sim.step_count = step
            sim.conditions.broadcast()
            now = view(sim)
            lost = R.loss_draw(9, step, sim.slot_ids) < p
            assert 0.3 < lost.mean() < 0.5
            np.testing.assert_array_equal(now[lost], prev[lost])
            np.testing.assert_allclose(now[~lost], x[~lost], atol=1e-4)
            ages = slots(sim, sim.conditions.rf.age)
            assert np.all(ages[~lost] == 0) and np.all(ages[lost] >= 1)
            prev = now
    finally:
        sim.release()


def test_a_delayed_view_is_the_state_delay_seconds_earlier(backend):
    n, lag, dt = 500, 5, 0.02
    sim = make_sim(scatter(n, 100.0, 7), realism__delay=lag * dt)
    try:
        x0 = slots(sim, sim.fields.swarm.x)
        for step in range(15):
            set_positions(sim, x0 + 0.1 * step)
            sim.step_count = step
            sim.conditions.broadcast()
            want = x0 + 0.1 * max(step - lag, 0)       # before the first: the start
            np.testing.assert_allclose(view(sim), want, atol=1e-4)
            assert np.all(slots(sim, sim.conditions.rf.age) == lag)
        row = sim.metrics()
        assert row["info_age"] == pytest.approx(lag * dt)
    finally:
        sim.release()


def test_relayed_centroids_are_older_by_level(backend):
    """With delay_per_level the level-m centroids the upper layers use are those of
    m * delay_per_level seconds before (the UAVs translated by a known amount each step)."""
    n, lpl, dt = 243, 2, 0.02
    sim = make_sim(scatter(n, 80.0, 8), realism__delay_per_level=lpl * dt)
    try:
        ctl, gr = sim.controller, sim.fields.graph
        off = ctl.level_off
        x0 = slots(sim, sim.fields.swarm.x)
        X = []
        for step in range(8):
            set_positions(sim, x0 + np.array([0.3 * step, 0.0]))
            sim.step_count = step
            sim.compute_forces()
            X.append(gr.X.to_numpy()[: off[ctl.n_layers + 1]].astype(np.float64))
        assert ctl.n_layers >= 4
        last = X[-1]
        for m in range(1, ctl.n_layers):
            age = min(m * lpl, 7)                       # before the start: the start's
            # translated by 0.3 m per step: the level-m centroid lags m * lpl steps
            shift = last[off[m]: off[m + 1]] - X[0][off[m]: off[m + 1]]
            np.testing.assert_allclose(shift[:, 0], 0.3 * (7 - age), atol=1e-3)
            np.testing.assert_allclose(shift[:, 1], 0.0, atol=1e-3)

    finally:
        sim.release()


def test_wind_moves_an_uncontrolled_uav_at_the_wind_speed(backend):
    """No force, no damping (k1 = 0): the drag alone takes a UAV to the air's velocity."""
    wind = np.array([3.0, -1.5])
    sim = make_sim(np.zeros((1, 2)), model__k1=0.0, realism__wind=list(wind),
                   realism__drag=2.0)
    try:
        for _ in range(1000):                          # 20 s, 40 drag time constants
            sim.compute_forces()
            sim.integrate()
        v = slots(sim, sim.fields.swarm.v)[0]
        np.testing.assert_allclose(v, wind, rtol=1e-5)
        x = slots(sim, sim.fields.swarm.x)[0]
        # x(t) = w (t - (1 - exp(-c t)) / c) from rest
        t, c = 1000 * 0.02, 2.0
        np.testing.assert_allclose(x, wind * (t - (1 - np.exp(-c * t)) / c), rtol=2e-3)
    finally:
        sim.release()


def test_gusts_have_their_variance_and_time_constant(backend):
    n, gs, gt, dt = 3000, 0.8, 0.5, 0.02
    sim = make_sim(scatter(n, 600.0, 10), model__k1=0.0, realism__gust_sigma=gs,
                   realism__gust_tau=gt)
    try:
        g = []
        for step in range(260):
            sim.step_count = step
            sim.fields.swarm.f.fill(0)
            sim.conditions.wind()
            g.append(slots(sim, sim.conditions.rf.gust)[:, 1])
        g = np.array(g)[60:]
        assert abs(g.var() / gs ** 2 - 1) < 0.08
        lag = int(round(gt / dt))
        assert abs(np.mean(g[:-lag] * g[lag:]) / g.var() - np.exp(-1)) < 0.05
    finally:
        sim.release()


ALL_ON = ["--set", "realism.sensing_sigma=0.05", "--set", "realism.sensing_sigma_v=0.05",
          "--set", "realism.sensing_tau=0.2", "--set", "realism.p_loss=0.2", "--set",
          "realism.delay=0.06", "--set", "realism.delay_per_level=0.04", "--set",
          "realism.wind=[1.0,0.5]", "--set", "realism.gust_sigma=0.3"]


def test_every_condition_on_is_deterministic_across_thread_counts(tmp_path):
    args = ["--set", "n=2000", "--set", "formation.max_steps=100", "--set",
            "consensus.max_steps=40", "--set", "migration.duration=0.4", "--set",
            "output.log_every=5", "--quiet", *ALL_ON]
    outs = []
    for name, threads in (("a", 2), ("b", 1)):
        p = cli("run", PAPER, "--out", tmp_path / name, "--threads", threads, *args)
        assert p.returncode == 0, p.stderr
        outs.append(tmp_path / name)
    a, b = ((o / "metrics.csv").read_bytes() for o in outs)
    assert a == b
    assert final_arrays(outs[0]) == final_arrays(outs[1])
    header = a.splitlines()[0].decode().split(",")
    assert header[-3:] == ["info_age", "centroid_age", "view_error"]


def test_resume_with_every_condition_on_is_exact(backend, tmp_path):
    over = {k.replace("realism.", "realism__").split("=")[0]: json.loads(k.split("=")[1])
            for k in ALL_ON[1::2]}
    cfg = small_config(n=81, seed=4, formation__min_steps=300, formation__max_steps=300,
                       consensus__enabled=False, migration__enabled=False,
                       output__checkpoint_every=200, **over)
    out = tmp_path / "run"
    assert ts.run(cfg, out).status == "completed"
    ref_csv = (out / "metrics.csv").read_bytes()
    ref = final_arrays(out)
    res = resume_as_if_interrupted(out)
    assert res.status == "completed"
    assert (out / "metrics.csv").read_bytes() == ref_csv
    assert final_arrays(out) == ref


@pytest.mark.parametrize("key,value,msg", [
    ("p_loss", 1.0, "realism.p_loss: must be in [0, 1)"),
    ("sensing_sigma", -0.1, "realism.sensing_sigma: must be in [0"),
    ("wind", [1.0], "realism.wind: must be [vx, vy]"),
    ("gust_tau", 0.0, "realism.gust_tau: must be in (0"),
    ("delay", 1e3, "realism.delay: must be at most 4096 steps"),
])
def test_bad_realism_values_are_named(key, value, msg):
    with pytest.raises(ConfigError, match=re.escape(msg)):
        small_config(**{f"realism__{key}": value})


def test_evaluating_the_forces_twice_in_a_step_changes_nothing(backend):
    """The API's metrics() evaluates the forces again at the same step: the noise, the
    losses and the gusts must not move on (they belong to the step)."""
    over = {k.replace("realism.", "realism__").split("=")[0]: json.loads(k.split("=")[1])
            for k in ALL_ON[1::2]}
    x = scatter(300, 80.0, 11)
    sims = [make_sim(x, seed=3, **over), make_sim(x, seed=3, **over)]
    try:
        for _ in range(25):
            for k, sim in enumerate(sims):
                sim.compute_forces(with_metrics=True)
                if k == 1:
                    sim.metrics()
                    sim.compute_forces(with_metrics=True)
                sim.integrate()
        a, b = (s.state() for s in sims)
        assert a.x.tobytes() == b.x.tobytes() and a.v.tobytes() == b.v.tobytes()
    finally:
        for s in sims:
            s.release()
