"""taichi_swarm/phases.py: the phase machine (formation -> consensus -> migration -> done),
its criteria (layers_ok, at_rest) and the settling steps it records.

The unit tests drive :class:`PhaseMachine` with a stand-in engine (the only engine parts
it uses: ``headings``, ``heading_step`` and ``r_layer``); no Taichi."""

import math
from types import SimpleNamespace

import numpy as np
import pytest

import taichi_swarm as ts
from taichi_swarm.metrics import layer_column
from taichi_swarm.phases import ORDER, LoopState, PhaseMachine, at_rest, formation_ok, layers_ok
from taichi_swarm.settling import settling_step

from conftest import small_config

R = [2.0, 4.0, 9.43]                       # the paper's three layers (r_3 by the rule)


class FakeEngine:
    """The engine as the phase machine sees it: a heading schedule of stages 1..L that
    reports the deviations it is given, one per heading step."""

    def __init__(self, n_layers=3, devs=(), available=True):
        self.r_layer = R[:n_layers]
        self.headings = SimpleNamespace(available=available and n_layers > 0,
                                        first_stage=1, last_stage=n_layers)
        self.devs = list(devs)
        self.stepped = []                  # the stage of every heading step

    def heading_step(self, stage):
        self.stepped.append(stage)
        return self.devs.pop(0) if self.devs else 1.0      # 1 rad: far from agreed


def machine(cfg, eng):
    entered = []
    ls = PhaseMachine.new_state(cfg, eng.headings)
    pm = PhaseMachine(cfg, ls, on_enter=lambda p, k, lim: entered.append((p, k, lim)))
    return pm, entered


def drive(pm, eng, steps):
    """The loop's order of calls, without forces or rows; the phase of every step."""
    phases = []
    for k in range(steps):
        pm.apply_limits(k, eng)
        phases.append(pm.ls.phase)
        if pm.ls.phase == "done":
            break
        pm.after_heading_step(k, eng)
    return phases


def row(errs, max_speed, **extra):
    r = {layer_column("max", m): e for m, e in enumerate(errs, start=1)}
    r.update(max_speed=max_speed, **extra)
    return r


# -- transitions -----------------------------------------------------------------

def test_step_budgets_lead_through_every_phase_in_order():
    cfg = small_config(formation__max_steps=3, consensus__max_steps=2,
                       migration__duration=0.04)                    # 2 steps of dt = 0.02
    eng = FakeEngine()
    pm, entered = machine(cfg, eng)
    phases = drive(pm, eng, 20)
    assert phases == ["formation"] * 3 + ["consensus"] * 2 + ["migration"] * 2 + ["done"]
    assert pm.ls.phase_start == {"formation": 0, "consensus": 3, "migration": 5, "done": 7}
    assert entered == [("consensus", 3, 2), ("migration", 5, 2), ("done", 7, 0)]
    assert [pm.limit(p) for p in ORDER] == [3, 2, 2, 0]
    # consensus steps its first stage; migration keeps tracking the stage it reached
    assert eng.stepped == [1, 1, 1, 1]


@pytest.mark.parametrize("over,available,want", [
    ({"consensus__enabled": False}, True, ["formation", "migration", "done"]),
    ({}, False, ["formation", "migration", "done"]),           # nothing to agree over
    ({"migration__enabled": False}, True, ["formation", "consensus", "done"]),
    ({"consensus__enabled": False, "migration__enabled": False}, True, ["formation", "done"]),
])
def test_disabled_phases_are_skipped(over, available, want):
    cfg = small_config(formation__max_steps=2, consensus__max_steps=2, migration__duration=0.04,
                       **over)
    eng = FakeEngine(available=available)
    pm, _ = machine(cfg, eng)
    seen = []
    for p in drive(pm, eng, 20):
        if not seen or seen[-1] != p:
            seen.append(p)
    assert seen == want
    if not cfg.consensus.enabled:                 # no heading steps at all
        assert eng.stepped == []


def test_consensus_advances_a_stage_below_tol_and_ends_after_the_last():
    cfg = small_config(formation__max_steps=1, consensus__max_steps=100,
                       consensus__tol_deg=0.5, migration__duration=0.06)
    tol = math.radians(0.5)
    # stage 1 agrees at its 3rd step, stage 2 at once, stage 3 at its 2nd step
    eng = FakeEngine(devs=[1.0, 0.5, 0.9 * tol, 0.1 * tol, 2 * tol, 0.99 * tol])
    pm, entered = machine(cfg, eng)
    phases = drive(pm, eng, 50)
    assert eng.stepped[:6] == [1, 1, 1, 2, 3, 3]
    # consensus: steps 1..6; the stage that agrees after step 6 ends it, at step 7
    assert phases[1:7] == ["consensus"] * 6 and phases[7:10] == ["migration"] * 3
    assert pm.ls.phase_start["migration"] == 7 and pm.ls.phase_start["done"] == 10
    assert eng.stepped[6:] == [3, 3, 3]           # migration tracks the last stage
    assert [e[0] for e in entered] == ["consensus", "migration", "done"]


def test_a_deviation_at_tol_does_not_advance():
    cfg = small_config(formation__max_steps=1, consensus__max_steps=3, consensus__tol_deg=0.5,
                       migration__enabled=False)
    eng = FakeEngine(devs=[math.radians(0.5)] * 10)
    pm, _ = machine(cfg, eng)
    drive(pm, eng, 10)
    assert eng.stepped == [1, 1, 1] and pm.ls.layer == 1
    assert pm.ls.phase_start["done"] == 4             # by the consensus budget


def test_formation_ends_when_settled_and_at_rest_after_min_steps():
    cfg = small_config(formation__min_steps=5, formation__max_steps=100,
                       formation__tol_rel=1e-3, formation__speed_tol_rel=1e-4)
    eng = FakeEngine()
    pm, entered = machine(cfg, eng)
    settled = row([1.9e-3, 3.9e-3, 9.4e-3], 9e-4)     # under 1e-3 r_m; under 1e-4 r_3 m/s
    for k in range(5):
        pm.apply_limits(k, eng)
        r = dict(settled)
        pm.after_row(r, k, eng)
        assert pm.ls.phase == "formation" and "phase" not in r   # before formation.min_steps
        pm.after_heading_step(k, eng)
    pm.apply_limits(5, eng)
    for bad in (row([1.9e-3, 4.1e-3, 9.4e-3], 9e-4),      # layer 2 over 1e-3 r_2
                row([1.9e-3, 3.9e-3, 9.4e-3], 9.5e-4)):   # moving: 1e-4 r_3 = 9.43e-4 m/s
        pm.after_row(bad, 5, eng)
        assert pm.ls.phase == "formation"
    r = dict(settled, phase="formation", consensus_layer=0)
    pm.after_row(r, 5, eng)
    assert pm.ls.phase == "consensus" and pm.ls.phase_start["consensus"] == 5
    assert r["phase"] == "consensus" and r["consensus_layer"] == 1   # the row says so
    assert entered == [("consensus", 5, cfg.consensus.max_steps)]


# -- criteria ---------------------------------------------------------------------

def test_layers_ok_is_strict_per_layer():
    r = row([0.039, 0.08, 0.1886 - 1e-9], 0.0)
    assert layers_ok(r, R) == [True, False, True]     # 0.08 is not under 2% of 4 m
    assert layers_ok(r, R, frac=0.03) == [True, True, True]
    assert formation_ok(r, R) == (True, False)
    assert formation_ok(row([0.05], 0.0), R[:1]) == (False, False)
    assert formation_ok({}, []) == (True, True)       # no layer: nothing to settle


def test_at_rest_uses_the_top_layer_distance_or_r0():
    cfg = small_config(formation__speed_tol_rel=1e-3)
    lim = 1e-3 * R[-1]                                     # per second, of r_L = 9.43 m
    assert at_rest(cfg, {"max_speed": 0.999 * lim}, R)
    assert not at_rest(cfg, {"max_speed": lim}, R)          # strict
    assert not at_rest(cfg, {"max_speed": 2.5e-3}, R[:1] + [2.4])   # r_L = 2.4 m
    # a flat controller (no layers): r0 = model.r[0] = 2 m
    assert at_rest(cfg, {"max_speed": 1.9e-3}, []) and not at_rest(cfg, {"max_speed": 2e-3}, [])


def test_record_settling_steps_of_a_crossing_that_is_undone():
    cfg = small_config()
    eng = FakeEngine()
    pm, _ = machine(cfg, eng)
    good, bad = [0.01, 0.01, 0.01], [0.01, 0.5, 0.01]
    for k, errs in ((0, bad), (10, good), (20, bad), (30, good), (40, good)):
        pm.record(dict(row(errs, 0.0, step=k, min_dist=2.0 - k / 100, yaw_spread_deg=90.0,
                           deviation_energy="")), eng)
    assert pm.ls.settled["layer1_err_2pct"] == 0
    assert pm.ls.settled["all_layers_err_2pct"] == 30          # the crossing at 10 undone
    assert pm.ls.settled_layers == [0, 30, 0]
    assert pm.ls.settled["at_rest"] == 10                      # step 0 does not count
    assert pm.ls.min_dist == pytest.approx(1.6)
    assert "yaw_spread_3deg" not in pm.ls.settled               # no consensus yet


def test_loop_state_round_trips_and_refuses_wrong_kinds():
    ls = LoopState(phase="consensus", layer=2, in_phase=7, phase_start={"formation": 0,
                                                                         "consensus": 40})
    again = LoopState.from_json(ls.to_json())
    assert again == ls
    for bad in ('["formation"]', '{"phase": "landing"}', '{"layer": true}',
                '{"in_phase": -2}', '{"settled": []}'):
        with pytest.raises(ValueError):
            LoopState.from_json(bad)
    with pytest.raises((TypeError, ValueError)):             # an unknown field
        LoopState.from_json('{"phase": "formation", "altitude": 3}')


def test_settling_step_semantics():
    steps = [0, 10, 20, 30, 40, 50]
    assert settling_step(steps, [False, True, False, True, True, True]) == 30
    assert settling_step(steps, [True] * 6) == 0
    assert settling_step(steps, [True] * 5 + [False]) is None
    assert settling_step([], []) is None


# -- in a run ---------------------------------------------------------------------

def _formation(n, log_every, steps=700, **over):
    return small_config(n=n, seed=0, formation__min_steps=steps, formation__max_steps=steps,
                        consensus__enabled=False, migration__enabled=False,
                        output__log_every=log_every, **over)


def test_settling_times_do_not_depend_on_the_logging_interval(backend):
    every = {k: ts.run(_formation(243, k)) for k in (1, 10)}
    for crit in ("layer1_err_2pct", "all_layers_err_2pct"):
        a = every[1].summary["settling_step"][crit]
        b = every[10].summary["settling_step"][crit]
        assert a is not None and b is not None
        assert a <= b < a + 10, (crit, a, b)
        # and it is a settling time: the per-step series stays below from then on
        met = every[1].metrics
        col = "err_max_l1" if crit == "layer1_err_2pct" else None
        if col:
            assert np.all(met[col][met["step"] >= a] < 0.02 * 2.0)
            assert met[col][met["step"] == a - 1][0] >= 0.02 * 2.0
    per_layer = every[1].summary["settling_step_layer"]
    assert len(per_layer) == 5 and max(per_layer) == every[1].summary["settling_step"][
        "all_layers_err_2pct"]
