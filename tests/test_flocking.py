"""The flat baselines against their float64 numpy references (taichi_swarm.reference_flocking):
the Olfati-Saber forces, one Vicsek step, and the proximity-graph metrics."""

from __future__ import annotations

import numpy as np
import pytest

from taichi_swarm import reference_flocking as rf
from taichi_swarm.config import ConfigError, config_from_dict
from taichi_swarm.simulation import Engine
from taichi_swarm.state import SwarmState

from conftest import TOL

DISCS = [[60.0, 80.0, 3.0], [200.0, 150.0, 5.0]]


def _swarm(n: int, seed: int = 1):
    side = np.sqrt(n) * 1.7                       # about 2 neighbours within r = 2.4 m
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, side, (n, 2))
    for cx, cy, rad in DISCS:                      # nobody starts inside a disc
        inside = np.hypot(x[:, 0] - cx, x[:, 1] - cy) < rad + 0.2
        x[inside, 0] += 2 * rad + 1.0
    return x, rng.normal(0, 0.5, (n, 2)), rng.uniform(-np.pi, np.pi, n)


def _engine(n: int, **over):
    x, v, psi = _swarm(n)
    data = {"n": n, "controller": "olfati_saber", "consensus": {"schedule": "vicsek"},
            "obstacles": {"discs": DISCS}}
    data.update(over)
    return Engine(config_from_dict(data), SwarmState(x, v, psi, 0)), x, v, psi


def _by_row(eng, field) -> np.ndarray:
    a = field.to_numpy()[: eng.n].astype(np.float64)
    out = np.empty_like(a)
    out[eng.slot_rows] = a
    return out


def test_olfati_saber_forces_match_the_float64_reference(backend):
    eng, x, v, _ = _engine(30000)
    try:
        eng.compute_forces(with_metrics=True)
        got = _by_row(eng, eng.fields.swarm.f)
        f = eng.cfg.flocking
        want = rf.olfati_saber_accel(x, v, 2.0, c_alpha=f.c1_alpha, c_alpha_v=f.c2_alpha,
                                     c_beta=f.c1_beta, c_beta_v=f.c2_beta,
                                     discs=np.asarray(DISCS), q_r=x.mean(axis=0),
                                     c1=f.c1_gamma, c2=f.c2_gamma, chunk=4000)
        scale = np.abs(want).max()
        assert np.abs(got - want).max() < TOL[eng.cfg.precision]["forces"] * scale
        near_disc = np.hypot(x[:, 0] - 60.0, x[:, 1] - 80.0) < 3.0 + 1.44
        assert near_disc.any()                     # the beta term was exercised
    finally:
        eng.release()


def test_olfati_saber_forces_need_no_folded_walk_on_a_dense_grid(backend):
    """The force kernel leaves the folded grid's walk out while the builds allow it
    (``gd.may_fold``): on a dense grid the variant with both walks gives the same bits."""
    eng, _, _, _ = _engine(5000)
    try:
        sw, gd = eng.fields.swarm, eng.fields.grid
        eng.compute_forces(with_metrics=True)
        assert gd.folded is False
        got = []
        for folded in (False, True):
            gd.may_fold = folded               # (True: both walks; the grid is dense)
            eng.controller.forces(eng.n, eng.n_active, True)
            got.append([fld.to_numpy() for fld in (sw.f, sw.dmin, sw.near)])
        for a, b in zip(*got):
            np.testing.assert_array_equal(a, b)
    finally:
        eng.release()


def test_the_flocking_and_vicsek_kernels_get_the_grids_may_fold(backend, monkeypatch):
    """The Olfati-Saber force kernel and the Vicsek step are handed ``gd.may_fold`` (not
    the last build's mode alone): False for a dense grid with buckets to spare, True once
    a build asked for the folded walk."""
    from taichi_swarm.kernels import flocking as KF

    seen = []
    forces, vicsek = KF.flocking_forces, KF.vicsek_step
    monkeypatch.setattr(KF, "flocking_forces",
                        lambda *a, **k: seen.append(("forces", k["folded"])) or forces(*a, **k))
    monkeypatch.setattr(KF, "vicsek_step",
                        lambda *a: seen.append(("vicsek", a[-1])) or vicsek(*a))
    eng, _, _, _ = _engine(300)
    try:
        eng.compute_forces(with_metrics=False)
        eng.heading_step(0)
        assert eng.fields.grid.may_fold is False            # (buckets to spare)
        eng.fields.grid.may_fold = True                     # as after a folded build
        eng.compute_forces(with_metrics=False)              # (sticky: the builds keep it)
        eng.heading_step(0)
    finally:
        eng.release()
    assert seen == [("forces", False), ("vicsek", False), ("forces", True),
                    ("vicsek", True)], seen


def test_proximity_metrics_match_brute_force(backend):
    eng, x, v, _ = _engine(20000)
    try:
        eng.compute_forces(with_metrics=True)
        row = eng.metrics()
        assert row["components"] == rf.connected_components(x, 2.4, chunk=4000)
        nc = rf.neighbour_counts(x, 2.4, chunk=4000)
        assert row["comm_max"] == nc.max()
        assert row["comm_mean"] == pytest.approx(nc.mean(), rel=1e-12)
        assert row["proximity_pairs"] == nc.sum() // 2
        assert row["deviation_energy"] == pytest.approx(rf.deviation_energy(x, 2.0, 2.4, chunk=4000),
                                                        rel=1e-5)
        assert row["vel_mismatch"] == pytest.approx(rf.velocity_mismatch(v), rel=1e-5)
    finally:
        eng.release()


def test_vicsek_step_matches_the_float64_reference(backend):
    eng, x, _, psi = _engine(20000)
    try:
        dev = eng.heading_step(0)
        want, want_dev = rf.vicsek_step(x, psi, 2.4, 0.1, np.radians(180.0) * 0.02)
        got = eng.state().psi
        assert np.abs(rf.wrap_angle(got - want)).max() < TOL[eng.cfg.precision]["angles"]
        mean = np.arctan2(np.sin(psi).sum(), np.cos(psi).sum())      # the global test
        # (uniform random yaws: their mean direction is ill-conditioned, hence 1e-3)
        assert dev == pytest.approx(np.abs(rf.wrap_angle(psi - mean)).max(), abs=1e-3)
        assert want_dev > 0.5                                        # the local errors are large too
    finally:
        eng.release()


def test_multilayer_comm_counts_siblings_at_every_level(backend):
    from taichi_swarm.initial import initial_state

    cfg = config_from_dict({"n": 81, "N0": 2})
    eng = Engine(cfg, initial_state(cfg))
    try:
        eng.compute_forces(with_metrics=True)
        row = eng.metrics()
        assert row["comm_mean"] == 2 * eng.L and row["comm_max"] == 2 * eng.L   # 81 = 3^4
    finally:
        eng.release()


@pytest.mark.parametrize("schedule", ["sequential", "concurrent"])
def test_a_flat_controller_refuses_the_layered_schedules(schedule):
    with pytest.raises(ConfigError, match="consensus.schedule: must be 'vicsek'"):
        config_from_dict({"controller": "olfati_saber", "consensus": {"schedule": schedule}})


def _final(out):
    with np.load(out / "state_final.npz") as z:
        return {k: z[k].tobytes() for k in z.files}


def test_an_olfati_saber_run_resumes_bit_for_bit_through_faults_and_migration(backend, tmp_path):
    """A flat run with a fault, resumed from a checkpoint taken during migration (the
    moving reference point is in the checkpoint), equals the uninterrupted run, yaws.csv
    included; the fault does not reset the reference point."""
    import json

    import taichi_swarm as ts

    cfg = config_from_dict({"n": 27, "controller": "olfati_saber", "seed": 4,
                            "consensus": {"schedule": "vicsek", "max_steps": 300},
                            "formation": {"max_steps": 400},
                            "migration": {"duration": 8.0},
                            "output": {"checkpoint_every": 800},
                            "faults": [{"step": 850, "count": 3}]})
    out = tmp_path / "run"
    assert ts.run(cfg, out).status == "completed"
    ref_csv, ref_yaws = (out / "metrics.csv").read_bytes(), (out / "yaws.csv").read_bytes()
    ref = _final(out)
    man = json.loads((out / "manifest.json").read_text())
    assert man["summary"]["phase_start"]["migration"] < 800
    man["status"] = "interrupted"
    (out / "manifest.json").write_text(json.dumps(man))
    (out / "state_final.npz").unlink()
    res = ts.resume(out)
    assert res.status == "completed"
    assert (out / "metrics.csv").read_bytes() == ref_csv
    assert (out / "yaws.csv").read_bytes() == ref_yaws
    assert _final(out) == ref


def test_a_fault_keeps_the_reference_point(backend):
    from taichi_swarm.faults import apply_fault
    from taichi_swarm.phases import LoopState

    eng, x, _, _ = _engine(200, flocking={"reference": [5.0, 7.0]})
    eng.controller.q_r = np.array([1.5, 2.5])
    eng.controller.p_r = np.array([0.3, -0.4])
    from taichi_swarm.config import FaultConfig

    new = apply_fault(eng, 0, FaultConfig(step=0, count=5), np.arange(5), LoopState())
    try:
        assert new.controller.q_r.tolist() == [1.5, 2.5]
        assert new.controller.p_r.tolist() == [0.3, -0.4]
    finally:
        new.release()
