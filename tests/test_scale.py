"""Scale-related behaviour that fits in CI: far outliers, n = 1e5 (the grid modes of
huge sparse and dense swarms: test_grid.py)."""

import numpy as np
import pytest

import taichi_swarm as ts
from taichi_swarm.simulation import InitialState, Engine

from conftest import scatter, small_config
from test_forces import check_forces


@pytest.mark.parametrize("far", [1e3, 1e6])
def test_far_outlier_runs_and_matches_reference(backend, far):
    n = 300
    x = scatter(n, 25.0 * np.sqrt(n / 27), 3)
    x[17] = [far, -far]
    cfg = small_config(n=n)
    sim = Engine(cfg, InitialState(x, np.zeros((n, 2)), np.zeros(n)))
    try:
        check_forces(sim)
        for _ in range(20):
            sim.compute_forces()
            sim.integrate()
        st = sim.state()
        assert np.all(np.isfinite(st.x)) and np.all(np.isfinite(st.v))
    finally:
        sim.release()


def test_hundred_thousand_uavs_a_few_steps(backend):
    cfg = small_config(n=100_000, formation__max_steps=5, consensus__max_steps=3,
                       migration__duration=0.04, output__log_every=2)
    res = ts.run(cfg)
    assert res.status == "completed"
    assert res.final_state.x.shape == (100_000, 2)
    assert np.all(np.isfinite(res.final_state.x))
    assert res.metrics["step"][-1] == 10
