"""The phase machine: formation -> consensus -> migration -> done, and its criteria.

The one place that decides when a phase ends and when the consensus layer
advances, read top to bottom:

1. Before a step's forces, :meth:`PhaseMachine.apply_limits`: a phase that has
   used its step budget ends (formation: ``formation_max_steps``, consensus:
   ``consensus.max_steps``, migration: ``migration.duration / dt``).
2. At a logged step, :meth:`PhaseMachine.after_row`: the formation ends when
   every layer's error is under ``formation.tol_rel`` of its r and every UAV is
   at rest (slower than ``formation.speed_tol_rel * r_L`` per second), after at
   least ``formation.min_steps``.
3. After the integration, :meth:`PhaseMachine.after_heading_step`: in the
   consensus phase the heading schedule takes one step of its current stage;
   when the largest deviation from the stage's target is under
   ``consensus.tol_deg``, the stage advances (sequential: layer m -> m + 1),
   and after the last stage consensus ends. During migration the schedule keeps
   tracking its last stage.

A phase that is disabled (consensus without ``consensus.enabled`` or with
nothing to agree over, migration without ``migration.enabled``) is skipped.
For a flat controller (no layers) the formation ends when the swarm is at
rest. Settling steps of every criterion (:data:`CRITERIA`) are recorded here too
(:meth:`PhaseMachine.record`; the rule: :mod:`.settling`).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Callable

from . import settling
from .metrics import layer_column

ORDER = ("formation", "consensus", "migration", "done")
CRITERIA = ("layer1_err_2pct", "all_layers_err_2pct", "lattice_1e-2", "at_rest",
            "yaw_spread_3deg", "yaw_spread_0.1deg")


@dataclass
class LoopState:
    """Everything the loop carries from step to step besides the swarm (checkpointed)."""

    phase: str = "formation"
    layer: int = 1
    """the consensus stage (sequential: the active layer; 0: a single stage)"""
    in_phase: int = 0
    phase_start: dict[str, int] = field(default_factory=dict)
    settled: dict[str, int | None] = field(default_factory=dict)
    """settling step of every criterion so far (see taichi_swarm.settling)"""
    settled_layers: list[int | None] = field(default_factory=list)
    """settling step of each layer's error < 2% of its r (formation window)"""
    start: dict[str, Any] = field(default_factory=dict)
    """the initial configuration: side, density, min distance, near misses"""
    min_dist: float | None = None
    faults_applied: int = 0
    recovery: list[dict[str, Any]] = field(default_factory=list)
    resumed_at: list[int] = field(default_factory=list)

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> "LoopState":
        """Parse and check a checkpoint's loop state (ValueError when it is not one)."""
        data = json.loads(text)
        if not isinstance(data, dict):
            raise ValueError("loop state is not a JSON object")
        names = {f.name for f in fields(cls)}
        if set(data) != names:      # a missing entry would silently take its default
            raise ValueError("loop state lacks or adds entries: "
                             + ", ".join(sorted(names ^ set(data))))
        ls = cls(**data)
        ints = (ls.layer, ls.in_phase, ls.faults_applied)
        if ls.phase not in ORDER or not all(
                isinstance(v, int) and not isinstance(v, bool) and v >= -1 for v in ints) \
                or not isinstance(ls.phase_start, dict) or not isinstance(ls.settled, dict):
            raise ValueError("loop state holds values of the wrong kind")
        return ls

    def problem(self, step: int, max_layer: int, n_faults: int) -> str | None:
        """What is inconsistent in a checkpoint's loop state at ``step`` (the checkpoint's;
        ``max_layer``: the most layers the run's graph has, ``n_faults`` its planned
        faults), or None: every step it records within [0, step], the consensus stage
        within [0, max_layer], the criteria and phases among the known ones."""
        def a_step(v: Any, none: bool = False) -> bool:
            return (none and v is None) or (isinstance(v, int) and not isinstance(v, bool)
                                            and 0 <= v <= step)

        if not 0 <= self.layer <= max_layer:
            return f"consensus stage {self.layer} outside [0, {max_layer}]"
        if not a_step(self.in_phase):
            return f"steps in its phase {self.in_phase} outside [0, {step}]"
        if not set(self.phase_start) <= set(ORDER) or not all(
                a_step(v) for v in self.phase_start.values()):
            return "phase starts of unknown phases or outside the steps run"
        if not set(self.settled) <= set(CRITERIA) or not all(
                a_step(v, True) for v in self.settled.values()):
            return "settling steps of unknown criteria or outside the steps run"
        if not isinstance(self.settled_layers, list) or not all(
                a_step(v, True) for v in self.settled_layers):
            return "layer settling steps outside the steps run"
        if not isinstance(self.resumed_at, list) or not all(a_step(v) for v in self.resumed_at):
            return "resume steps outside the steps run"
        if not 0 <= self.faults_applied <= n_faults:
            return f"{self.faults_applied} faults applied of the {n_faults} planned"
        md = self.min_dist
        if md is not None and not (isinstance(md, (int, float)) and not isinstance(md, bool)
                                   and math.isfinite(md) and md >= 0):
            return f"closest approach {md!r}"
        if not isinstance(self.start, dict) or not isinstance(self.recovery, list):
            return "start or recovery records of the wrong kind"
        return None


def layers_ok(row: dict[str, Any], r: list[float], frac: float = 0.02) -> list[bool]:
    """Whether each layer's max error is under frac of its r."""
    return [row[layer_column("max", m)] < frac * rm for m, rm in enumerate(r, start=1)]


def formation_ok(row: dict[str, Any], r: list[float], frac: float = 0.02) -> tuple[bool, bool]:
    """(layer-1 error under frac r_1, every layer under frac of its r)."""
    ok = layers_ok(row, r, frac)
    return (ok[0] if ok else True), all(ok)


def lattice_ok(row: dict[str, Any]) -> bool:
    """A flat controller's shape: a connected lattice (deviation energy < 0.01, one
    component); False where the proximity columns were not computed."""
    dev = row.get("deviation_energy")
    return isinstance(dev, float) and dev < 0.01 and row.get("components") == 1


def shape_ok(row: dict[str, Any], r: list[float]) -> bool:
    """The formation's shape: every layer under 2% of its r, or for a flat controller
    (no layers) a connected lattice."""
    return all(layers_ok(row, r)) if r else lattice_ok(row)


def at_rest(cfg: Any, row: dict[str, Any], r: list[float]) -> bool:
    """Every UAV slower than formation.speed_tol_rel * r_L per second."""
    scale = r[-1] if r else cfg.model.r0
    return row["max_speed"] < cfg.formation.speed_tol_rel * scale


class PhaseMachine:
    """The phases of one run over its :class:`LoopState` (see the module).

    on_enter(phase, step, limit): told of every phase entered (the progress bar).
    """

    def __init__(self, cfg: Any, ls: LoopState,
                 on_enter: Callable[[str, int, int], None] | None = None):
        self.cfg, self.ls = cfg, ls
        self.on_enter = on_enter

    @staticmethod
    def new_state(cfg: Any, headings: Any) -> LoopState:
        ls = LoopState(layer=headings.first_stage)
        ls.phase_start["formation"] = 0
        return ls

    # -- transitions ----------------------------------------------------------
    def enabled(self, phase: str, engine: Any) -> bool:
        c = self.cfg
        return {"consensus": c.consensus.enabled and engine.headings.available,
                "migration": c.migration.enabled}.get(phase, True)

    def next_phase(self, phase: str, engine: Any) -> str:
        i = ORDER.index(phase) + 1
        while not self.enabled(ORDER[i], engine):
            i += 1
        return ORDER[i]

    def limit(self, phase: str) -> int:
        """The step budget of a phase."""
        c = self.cfg
        if phase == "formation":
            return c.formation_max_steps
        if phase == "consensus":
            return c.consensus.max_steps
        if phase == "migration":        # (bounded by the config only where migration runs)
            return int(round(c.migration.duration / c.model.dt))
        return 0

    def enter(self, phase: str, step: int) -> None:
        ls = self.ls
        ls.phase, ls.in_phase = phase, 0
        ls.phase_start[phase] = step
        if self.on_enter is not None:
            self.on_enter(phase, step, self.limit(phase))

    def apply_limits(self, step: int, engine: Any) -> None:
        """1. Step-budget transitions, checked before the step's forces."""
        ls = self.ls
        while ls.phase != "done" and ls.in_phase >= self.limit(ls.phase):
            self.enter(self.next_phase(ls.phase, engine), step)

    def formation_settled(self, row: dict[str, Any], r: list[float]) -> bool:
        """The formation's end criterion (2. in the module docstring)."""
        f = self.cfg.formation
        if self.ls.in_phase < max(f.min_steps, 1):   # at step 0 the UAVs are at rest, not settled
            return False
        return all(layers_ok(row, r, f.tol_rel)) and at_rest(self.cfg, row, r)

    def after_row(self, row: dict[str, Any], step: int, engine: Any) -> None:
        """2. At a logged step: end the formation when it has settled (the row then
        carries the phase it enters)."""
        ls = self.ls
        if ls.phase == "formation" and self.formation_settled(row, engine.r_layer):
            self.enter(self.next_phase("formation", engine), step)
            row["phase"] = ls.phase
            row["consensus_layer"] = ls.layer if ls.phase == "consensus" else 0

    def after_heading_step(self, step: int, engine: Any) -> None:
        """3. After the integration of ``step``: the heading update, and the consensus
        stage's advance."""
        ls, h = self.ls, engine.headings
        if ls.phase == "migration" and self.cfg.consensus.enabled:
            engine.heading_step(ls.layer)          # keep tracking the last stage
        elif ls.phase == "consensus":
            dev = engine.heading_step(ls.layer)
            if dev < math.radians(self.cfg.consensus.tol_deg):
                if ls.layer >= h.last_stage:
                    self.enter(self.next_phase("consensus", engine), step + 1)
                    ls.in_phase = -1
                else:
                    ls.layer += 1
        ls.in_phase += 1

    # -- criteria -------------------------------------------------------------
    def record(self, row: dict[str, Any], engine: Any) -> None:
        """Settling steps of every criterion after one logged row."""
        ls, k = self.ls, int(row["step"])
        ls.min_dist = row["min_dist"] if ls.min_dist is None else min(ls.min_dist, row["min_dist"])
        tests: dict[str, bool] = {}
        ends = [ls.phase_start[p] for p in ("consensus", "migration", "done")
                if p in ls.phase_start]
        if not ends or k <= min(ends):                 # the formation window
            per_layer = layers_ok(row, engine.r_layer)
            if len(ls.settled_layers) != len(per_layer):   # the start, or a fault changed L
                ls.settled_layers = [None] * len(per_layer)
            ls.settled_layers = [settling.update(s0, k, ok)
                                 for s0, ok in zip(ls.settled_layers, per_layer)]
            tests = {"layer1_err_2pct": per_layer[0] if per_layer else True,
                     "all_layers_err_2pct": all(per_layer),
                     "lattice_1e-2": lattice_ok(row),
                     "at_rest": k > 0 and at_rest(self.cfg, row, engine.r_layer)}
        if "consensus" in ls.phase_start and k >= ls.phase_start["consensus"]:
            tests["yaw_spread_3deg"] = row["yaw_spread_deg"] < 3.0
            tests["yaw_spread_0.1deg"] = row["yaw_spread_deg"] < 0.1
        for name, ok in tests.items():
            ls.settled[name] = settling.update(ls.settled.get(name), k, ok)

    def summary(self, last: dict[str, Any] | None, steps: int) -> dict[str, Any]:
        ls = self.ls
        out: dict[str, Any] = {"start": dict(ls.start),
                               "settling_step": {k: ls.settled.get(k) for k in CRITERIA},
                               "settling_step_layer": list(ls.settled_layers)}
        c0 = ls.phase_start.get("consensus")
        out["consensus_steps"] = {k: (ls.settled[k] - c0 if ls.settled.get(k) is not None
                                      and c0 is not None else None)
                                  for k in ("yaw_spread_3deg", "yaw_spread_0.1deg")}
        out["phase_start"] = dict(ls.phase_start)
        out["min_dist_over_run"] = ls.min_dist
        if ls.recovery:             # without the tracker's own bookkeeping
            out["faults"] = [{k: v for k, v in rec.items() if k != "min_dist_since_settled"}
                             for rec in ls.recovery]
        out["steps"] = steps
        if last:
            out["final"] = {k: v for k, v in last.items() if k != "phase"}
        return out
