"""Faults: UAVs removed or frozen at given steps, and the recovery that follows.

:func:`plan_faults` picks the UAVs each fault hits from the config alone (so
a resumed run hits the same ones); :func:`apply_fault` builds the engine of
the swarm after a fault (subgroups that lost no member are kept, the rest
regrouped, and the levels above rebuilt); :func:`track_recovery` measures the
recovery (docs/model.md section 5).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from . import rng, settling
from .config import Config, ConfigError, FaultConfig
from .phases import LoopState, at_rest, shape_ok
from .simulation import Engine
from .state import InitialState


def plan_faults(cfg: Config) -> list[np.ndarray]:
    """The UAV ids each fault hits, in order (they depend only on the config).

    Raises ConfigError (one line) for a fault that names a UAV an earlier
    fault already removed or froze, or that asks for too many.
    """
    ids = np.arange(cfg.n, dtype=np.int64)
    frozen = np.zeros(cfg.n, bool)
    plans = []
    for k, f in enumerate(cfg.faults):
        active = ids[~frozen]
        if f.ids:
            alive = set(active.tolist())
            for u in f.ids:
                if u not in alive:
                    raise ConfigError(f"faults[{k}].ids: UAV {u} is no longer active at step "
                                      f"{f.step} (an earlier fault removed or froze it)")
            hit = np.asarray(f.ids, np.int64)
        else:
            if f.count >= active.size:
                raise ConfigError(f"faults[{k}].count: must be < the {active.size} UAVs still "
                                  f"active at step {f.step}, got {f.count}")
            keys = rng.hash64(cfg.seed, rng.STREAM_FAULT + 16 * k, active)
            hit = active[np.argsort(keys, kind="stable")[: f.count]]
        gone = np.isin(ids, hit)
        if f.action == "remove":
            ids, frozen = ids[~gone], frozen[~gone]
        else:
            frozen |= gone
        plans.append(hit)
    return plans


def apply_fault(engine: Engine, k: int, f: FaultConfig, hit_ids: np.ndarray,
                ls: LoopState) -> Engine:
    """The engine after fault ``k`` (``hit_ids``: the UAVs it hits); releases the old one
    and appends the fault's recovery record to ``ls.recovery``."""
    st = engine.state()
    hit = np.nonzero(np.isin(engine.ids, hit_ids))[0]      # rows
    keep = np.ones(engine.n, bool)
    frozen = engine.frozen.copy()
    v = st.v.copy()
    if f.action == "remove":
        keep[hit] = False
    else:
        frozen[hit] = True
        v[hit] = 0.0
    # keep the subgroups that lost no member; regroup the rest (and the levels above)
    sub_of_row = engine.group_by_row()
    damaged = np.unique(sub_of_row[hit])
    keep_sub = np.where(np.isin(sub_of_row, damaged), -1, sub_of_row)
    new_state = InitialState(st.x[keep], v[keep], st.psi[keep], st.step)
    ids = engine.ids[keep]
    cfg = engine.cfg
    carried = engine.controller.state_dict()      # a reference point keeps moving
    engine.release()
    new = Engine(cfg, new_state, ids=ids, frozen=frozen[keep], keep_subgroups=keep_sub[keep])
    new.controller.load_state_dict(carried)
    ls.recovery.append({"step": f.step, "action": f.action, "uavs": int(hit.size),
                        "active_after": new.n_active, "layers_after": new.L,
                        "recovered_step": None, "steps_to_recover": None,
                        "min_dist_during_recovery": None})
    ls.faults_applied = k + 1
    return new


def apply_due_faults(engine: Engine, cfg: Config, plan: list[np.ndarray], ls: LoopState,
                     outputs: Any) -> Engine:
    """Apply every fault due at the engine's step (``plan``: :func:`plan_faults`); returns
    the engine after them. The run's pairs.csv ends at the first (the sibling pairs
    change) and topology.npz is written again after each."""
    k = engine.step_count
    while ls.faults_applied < len(cfg.faults) and cfg.faults[ls.faults_applied].step == k:
        i = ls.faults_applied
        engine = apply_fault(engine, i, cfg.faults[i], plan[i], ls)
        outputs.stop_pairs()
        outputs.save_topology(engine)
    return engine


def track_recovery(cfg: Config, ls: LoopState, row: dict[str, Any], r_layer: list[float]) -> None:
    """Settling step of the last fault's recovery (every layer under 2% of its r,
    or the swarm at rest, from then on) and the minimum distance until then."""
    if not ls.recovery:
        return
    rec = ls.recovery[-1]
    k = int(row["step"])
    if k < rec["step"]:
        return
    ok = k > rec["step"] and (shape_ok(row, r_layer) or at_rest(cfg, row, r_layer))
    since = settling.update(rec["recovered_step"], k, ok)
    md, tail = rec["min_dist_during_recovery"], rec.get("min_dist_since_settled")
    if since is None:                  # still recovering: the rows since count too
        for d in (tail, row["min_dist"]):
            if d is not None:
                md = d if md is None else min(md, d)
        tail = None
    elif rec["recovered_step"] is None:  # settles at this row
        md = row["min_dist"] if md is None else min(md, row["min_dist"])
    else:
        tail = row["min_dist"] if tail is None else min(tail, row["min_dist"])
    rec["recovered_step"] = since
    rec["steps_to_recover"] = None if since is None else since - rec["step"]
    rec["min_dist_during_recovery"] = md
    rec["min_dist_since_settled"] = tail
