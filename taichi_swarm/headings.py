"""Heading (yaw) consensus schedules (docs/model.md section 4).

A schedule advances every UAV's yaw one step toward its target and returns
the largest deviation from that target before the update [rad]; the phase
machine (:mod:`.phases`) decides when a stage is done. Stages: the sequential
schedule runs layer 1, 2, ..., L in turn (stage = the active layer); the
concurrent one has a single stage 0 (every level at once, toward the mean of
means); the Vicsek schedule (flat, any controller) has a single stage 0: every
UAV turns toward the circular mean of the yaws within ``consensus.radius``.

A new schedule is a class with ``first_stage``, ``last_stage``, ``available``
and ``step(stage)``, registered in :func:`make_headings`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .config import SCHEDULES


class LayeredHeadings:
    """The paper's schedules over the multi-layer graph (sequential or concurrent)."""

    def __init__(self, cfg: Any, fields: Any, controller: Any):
        self.cfg, self.fields, self.ctl = cfg, fields, controller
        self.concurrent_schedule = cfg.consensus.schedule == "concurrent"
        self.sums_valid = False

    @property
    def available(self) -> bool:
        """Whether there is anything to agree over (a graph with at least one layer)."""
        return self.ctl.n_layers > 0

    @property
    def first_stage(self) -> int:
        return 0 if self.concurrent_schedule else 1

    @property
    def last_stage(self) -> int:
        return 0 if self.concurrent_schedule else self.ctl.n_layers

    def invalidate(self) -> None:
        """The yaws changed from outside: recompute the group sums at the next step."""
        self.sums_valid = False

    def step(self, stage: int) -> float:
        """One consensus update; ``stage`` >= 1 sequential (the active layer), 0 concurrent."""
        from taichi_swarm.kernels import consensus as C
        from taichi_swarm.kernels import levels as S
        from taichi_swarm.kernels.fields import YawLaneFields

        L = self.ctl.n_layers
        if L == 0:
            return 0.0
        sw, gr = self.fields.swarm, self.fields.graph
        off = self.ctl.level_off
        layer = min(stage, L)
        concurrent = layer == 0 and L >= 2    # one level: the same as layer 1
        if layer == 0 and L == 1:
            layer = 1
        top = L if concurrent else layer
        n_par = self.ctl.n_parallel
        if not self.sums_valid:
            C.yaw_sums_level1(sw, gr, off[2])
        if top >= 2:
            S.sweep_up(gr, S.YAW_SUM_MM if concurrent else S.YAW_SUM, 2, top + 1,
                       n_par(2, top + 1), top, 0)
        if not concurrent:
            S.sweep_down(gr, S.TARGET, 1, layer + 1, n_par(1, layer + 1), layer,
                         1 if layer == 1 else 0)
        c = self.cfg.consensus
        max_turn = math.radians(c.omega_max_deg) * self.cfg.model.dt
        C.yaw_update(sw, gr, self.fields.extra("yaw_lanes", YawLaneFields), self.ctl.topology.n,
                     off[2], 1 if concurrent else 0, off[L], c.kappa, max_turn)
        self.sums_valid = True         # the update refreshed the level-1 sums
        return float(sw.max_yaw_dev[None])


class VicsekHeadings:
    """The flat baseline: a synchronous Vicsek step over the UAVs within the radius
    (``consensus.radius``, default 1.2 r_1), the same gain and rate limit as the
    layered schedules. Its neighbours come from a grid built on the current positions."""

    available = True
    first_stage = 0
    last_stage = 0

    def __init__(self, cfg: Any, fields: Any, controller: Any):
        from taichi_swarm.kernels.fields import HeadingFields

        self.cfg, self.fields, self.ctl = cfg, fields, controller
        self.buf = fields.extra("headings", HeadingFields)
        self.radius = cfg.consensus.radius or 1.2 * cfg.model.r0
        self.n_active = 0

    def invalidate(self) -> None:
        pass

    def step(self, stage: int) -> float:
        """One step; returns the largest distance of a yaw from the swarm's circular mean
        before it [rad] (a global test: local agreement alone can hold while the yaws
        wind slowly across the swarm)."""
        from taichi_swarm.kernels import flocking as KF
        from taichi_swarm.kernels import grid as G
        from taichi_swarm.kernels.fields import ProximityFields
        from taichi_swarm.kernels.readback import rows

        f, c = self.fields, self.cfg.consensus
        pf = f.extra("proximity", ProximityFields)
        B = pf.BLOCK
        KF.yaw_sum_partials(f.swarm, pf.part, self.n_active, B)
        part = rows(pf.part, (self.n_active + B - 1) // B)
        spread = KF.yaw_max_deviation(f.swarm, self.n_active,
                                      float(np.arctan2(part[:, 0].sum(), part[:, 1].sum())))
        G.grid_build(f.swarm, f.grid, self.n_active, max(self.radius, self.ctl.grid_cell()), 0.0)
        f.grid.kept_for = None                # (the swarm's grid is rebuilt after this one)
        max_turn = math.radians(c.omega_max_deg) * self.cfg.model.dt
        KF.vicsek_step(f.swarm, f.grid, self.buf.psi_next, self.n_active, self.radius, c.kappa,
                       max_turn, f.grid.may_fold)
        return float(spread)


def make_headings(cfg: Any, fields: Any, controller: Any, n_active: int) -> Any:
    """The schedule ``cfg.consensus.schedule`` names, for this controller."""
    name = cfg.consensus.schedule
    if name == "vicsek":
        h = VicsekHeadings(cfg, fields, controller)
        h.n_active = n_active
        return h
    if name in ("sequential", "concurrent"):
        return LayeredHeadings(cfg, fields, controller)
    raise ValueError(f"consensus.schedule: must be one of {', '.join(SCHEDULES)}, got {name!r}")
