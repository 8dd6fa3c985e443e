"""taichi_swarm/initial.py: the initial state (uniform scatter at the paper's density,
jittered lattice) and how a run reports its start."""

import math

import numpy as np
import pytest

import taichi_swarm as ts
from taichi_swarm.initial import initial_state

from conftest import small_config


@pytest.mark.parametrize("n", [27, 6561, 100_000])
def test_scatter_keeps_the_paper_density(n):
    cfg = small_config(n=n)
    assert cfg.scatter_side == pytest.approx(25.0 * math.sqrt(n / 27))
    x = initial_state(cfg).x
    assert x.min() >= 0 and x.max() <= cfg.scatter_side
    # the UAVs fill the square: a quarter of them in each quadrant, within 4 sigma
    h = cfg.scatter_side / 2
    q = np.mean((x[:, 0] < h) & (x[:, 1] < h))
    assert abs(q - 0.25) < 4 * math.sqrt(0.25 * 0.75 / n) + 1e-9
    assert cfg.scatter_density == pytest.approx(27 / 625)


def test_jittered_lattice_keeps_its_minimum_separation():
    from scipy.spatial import cKDTree

    cfg = small_config(n=5000, init_min_separation=1.0, seed=4)
    x = initial_state(cfg).x
    d, _ = cKDTree(x).query(x, k=2)
    assert d[:, 1].min() >= 1.0 - 1e-9
    assert x.min() >= 0 and x.max() <= cfg.scatter_side
    np.testing.assert_array_equal(x, initial_state(cfg).x)           # deterministic
    assert not np.array_equal(x, initial_state(small_config(n=5000, init_min_separation=1.0,
                                                            seed=5)).x)
    with pytest.raises(ts.ConfigError, match="init_min_separation"):
        small_config(n=5000, side=25.0, init_min_separation=1.0)   # no room for 1 m


def _formation(n, log_every, steps=700, **over):
    return small_config(n=n, seed=0, formation__min_steps=steps, formation__max_steps=steps,
                        consensus__enabled=False, migration__enabled=False,
                        output__log_every=log_every, **over)


def test_summary_and_manifest_state_the_start(backend, tmp_path):
    import json

    out = tmp_path / "run"
    res = ts.run(_formation(100, 10, steps=20), out)
    st = res.summary["start"]
    assert st["kind"] == "uniform" and st["side_m"] == pytest.approx(25 * math.sqrt(100 / 27))
    assert st["density_per_m2"] == pytest.approx(27 / 625)
    with np.load(out / "state_initial.npz") as z:          # brute force, float64
        x0 = z["x"].astype(np.float64)
    d = np.linalg.norm(x0[:, None] - x0[None], axis=-1)[np.triu_indices(100, 1)]
    assert st["min_dist_m"] == pytest.approx(min(d.min(), 2.0), rel=1e-5)
    assert st["near_miss"] == int(np.count_nonzero(d < small_config(n=100).safety)) > 0
    man = json.loads((out / "manifest.json").read_text())
    assert man["start_state"] == st
    assert man["layer_distances"] == pytest.approx(small_config(n=100).layer_distances())
