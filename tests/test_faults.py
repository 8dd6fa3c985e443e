"""taichi_swarm/faults.py: UAVs removed or frozen at given steps, the layer graph rebuilt,
the recovery measured; the plan of which UAVs a fault hits."""

import numpy as np
import pytest

import taichi_swarm as ts
from taichi_swarm.faults import plan_faults

from conftest import PAPER, cli, small_config


@pytest.mark.parametrize("action", ["remove", "freeze"])
def test_faults_rebuild_topology_and_swarm_recovers(backend, tmp_path, action):
    cfg = small_config(n=81, seed=2, formation__min_steps=1200, formation__max_steps=1200,
                       consensus__enabled=False, migration__enabled=False, output__log_every=10,
                       output__checkpoint_every=1000,
                       faults=[{"step": 400, "action": action, "count": 24}])
    out = tmp_path / action
    res = ts.run(cfg, out)
    assert res.status == "completed"
    rec = res.summary["faults"][0]
    assert rec["uavs"] == 24 and rec["active_after"] == 57
    assert rec["min_dist_during_recovery"] > 0.1
    if action == "remove":                 # the 57 left re-form their layers
        assert rec["recovered_step"] is not None and rec["steps_to_recover"] > 0
    with np.load(out / "topology.npz") as z:
        p1 = z["parent_1"]
        order = z["order"]
    with np.load(out / "state_final.npz") as z:
        ids, frozen, x, v = z["id"], z["frozen"], z["x"], z["v"]
    active = ids[~frozen]
    assert np.array_equal(np.sort(order), np.sort(active))     # every active UAV, once
    assert np.all(p1[active] >= 0)
    gone = np.setdiff1d(np.arange(81), active)
    assert gone.size == 24 and np.all(p1[gone] == -1)
    if action == "freeze":                 # dead UAVs stay where they were, as obstacles
        assert ids.size == 81 and frozen.sum() == 24
        assert np.all(v[frozen] == 0)
        with np.load(out / "checkpoint.npz") as z:     # the state at step 1000
            np.testing.assert_array_equal(z["x"][z["frozen"]], x[frozen])
    else:
        assert ids.size == 57
        met = ts.load_run(out)["metrics"]
        assert met["err_max_l1"][-1] < 0.02 * 2.0


def test_fault_after_an_early_end_is_reported(backend):
    # the formation settles near step 400, long before its 2000-step limit
    cfg = small_config(formation__max_steps=2000, consensus__enabled=False,
                       migration__enabled=False, output__log_every=10,
                       faults=[{"step": 1500, "count": 2}])
    res = ts.run(cfg)
    assert res.status == "completed" and res.summary["steps"] < 1500
    assert res.summary["faults_not_applied"] == [1500] and "not applied" in res.message


def test_fault_by_ids_and_bad_ids(backend, tmp_path):
    cfg = small_config(formation__max_steps=30, consensus__enabled=False,
                       migration__enabled=False, faults=[{"step": 10, "ids": [0, 5, 26]}])
    res = ts.run(cfg)
    assert res.status == "completed" and set(res.ids) == set(range(27)) - {0, 5, 26}
    bad = tmp_path / "bad.toml"
    bad.write_text(PAPER.read_text() + "\n[[faults]]\nstep = 10\nids = [3, 3]\n")
    p = cli("validate", bad)
    assert p.returncode == 2 and "faults[0].ids" in p.stderr


def test_plan_faults_depends_on_the_config_alone():
    faults = [{"step": 10, "count": 5}, {"step": 20, "action": "freeze", "count": 7}]
    cfg = small_config(n=81, seed=4, faults=faults)
    plans = plan_faults(cfg)
    assert [p.size for p in plans] == [5, 7]
    assert all(np.array_equal(a, b) for a, b in zip(plans, plan_faults(cfg)))   # a resume
    assert len(set(np.concatenate(plans).tolist())) == 12           # each UAV hit once
    assert not np.array_equal(plan_faults(cfg.replace(seed=5))[0], plans[0])   # the seed
    # a fault by ids hits those; one naming a UAV already hit is refused up front
    free = [u for u in range(81) if u not in set(np.concatenate(plans).tolist())][:2]
    named = small_config(n=81, seed=4, faults=faults + [{"step": 30, "ids": free}])
    np.testing.assert_array_equal(plan_faults(named)[2], free)
    with pytest.raises(ts.ConfigError, match=r"faults\[2\].ids"):
        plan_faults(small_config(n=81, seed=4,
                                 faults=faults + [{"step": 30, "ids": [int(plans[0][0])]}]))
    with pytest.raises(ts.ConfigError, match=r"faults\[1\]"):         # none would be left
        small_config(n=27, faults=[{"step": 5, "count": 20}, {"step": 6, "count": 7}])
