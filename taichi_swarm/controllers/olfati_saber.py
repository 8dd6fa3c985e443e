"""Olfati-Saber flocking (``controller = "olfati_saber"``): a flat baseline.

R. Olfati-Saber, "Flocking for multi-agent dynamic systems: algorithms and
theory", IEEE TAC 51(3), 2006, algorithm 2 (docs/model.md section 8): every
UAV reacts to the UAVs within the interaction range r = range_ratio * d
(alpha-lattice: the gradient of a pair potential with its minimum at d, and
velocity consensus), to the disc obstacles (beta agents) and to a reference
point (the gamma agent: the start's centroid, or ``flocking.reference``; at
rest until migration, then moving at ``migration.speed`` along the swarm's
circular mean yaw at the migration's start). There is no layer graph: the
UAVs are stored along a Hilbert curve through their start positions (for
memory locality) and the topology is that order alone. The force is the
acceleration (no k1 damping: the controller damps through its own terms).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..topology import Topology, curve_order, hilbert_keys


def sigma_norm(z: float, eps: float) -> float:
    """||z||_sigma = (sqrt(1 + eps z^2) - 1) / eps."""
    return (math.sqrt(1.0 + eps * z * z) - 1.0) / eps


@dataclass(frozen=True)
class FlockingParams:
    """The kernel's parameter block (:func:`kernels.flocking.params`) of a config."""

    eps: float
    a: float
    b: float
    c: float
    h_a: float
    h_b: float
    d_a: float
    r_a: float
    r: float
    c1a: float
    c2a: float
    c1b: float
    c2b: float
    d_b: float
    r_b: float
    c1g: float
    c2g: float
    fx: float
    r0: float
    safety: float

    @classmethod
    def of(cls, cfg: Any) -> "FlockingParams":
        f = cfg.flocking
        d = flocking_distance(cfg)
        r = f.range_ratio * d
        db = f.d_beta_ratio * d
        eps = f.epsilon
        # fixed point: 2^20 terms of the largest size fit in 62 bits
        biggest = f.c1_alpha * max(f.a, f.b) / math.sqrt(eps) \
            + f.c2_alpha * 2.0 * cfg.output.guard_speed
        fx = 2.0 ** min(32, math.floor(62 - 20 - math.log2(max(biggest, 1e-30))))
        return cls(eps=eps, a=f.a, b=f.b, c=abs(f.a - f.b) / math.sqrt(4 * f.a * f.b),
                   h_a=f.h_alpha, h_b=f.h_beta, d_a=sigma_norm(d, eps), r_a=sigma_norm(r, eps),
                   r=r, c1a=f.c1_alpha, c2a=f.c2_alpha, c1b=f.c1_beta, c2b=f.c2_beta,
                   d_b=sigma_norm(db, eps), r_b=1.2 * db, c1g=f.c1_gamma, c2g=f.c2_gamma,
                   fx=fx, r0=cfg.model.r0, safety=cfg.safety)


def flocking_distance(cfg: Any) -> float:
    """d: the lattice's desired distance [m] (``flocking.d``, or r_1)."""
    return cfg.flocking.d if cfg.flocking.d > 0 else cfg.model.r0


class OlfatiSaberController:
    """See the module. Same constructor as every controller (controllers/base.py);
    ``topology``, when given, supplies the slot order (a resume)."""

    name = "olfati_saber"
    n_layers = 0
    r_layer: list[float] = []

    @staticmethod
    def topology_for(cfg: Any, x_active: np.ndarray,
                     keep_subgroups: np.ndarray | None = None) -> Topology:
        """The slot order along the Hilbert curve of ``x_active`` (n_active, dim) [m], no
        layers."""
        n_active = x_active.shape[0]
        order = curve_order(hilbert_keys(x_active)).astype(np.int64) \
            if n_active > 1 else np.zeros(n_active, np.int64)
        return Topology(order=order, child_ptr=(), g=cfg.g)

    def __init__(self, cfg: Any, fields: Any, x_active: np.ndarray,
                 topology: Topology | None = None, keep_subgroups: np.ndarray | None = None):
        self.cfg, self.fields = cfg, fields
        n_active = x_active.shape[0]
        if topology is None:
            topology = self.topology_for(cfg, x_active, keep_subgroups)
        if topology.n != n_active or topology.n_layers:
            raise ValueError(f"topology: a flat controller needs an order of the {n_active} "
                             "active UAVs and no layers")
        self.topology = topology
        self.params = FlockingParams.of(cfg)
        ref = cfg.flocking.reference
        dim = cfg.dim
        self.q_r = (np.asarray(ref, np.float64) if len(ref) else
                    np.asarray(x_active, np.float64).mean(axis=0) if n_active else np.zeros(dim))
        self.p_r = np.zeros(dim)

    # -- the interface ------------------------------------------------------------
    def slot_order(self) -> np.ndarray:
        return self.topology.order

    def group_of_slots(self) -> np.ndarray:
        return np.zeros(self.topology.n, np.int64)

    def damping(self) -> float:
        return 0.0

    def grid_cell(self) -> float:
        """The grid's smallest cell side: the interaction range (and at least r0)."""
        return max(self.params.r, self.cfg.model.r0)

    def forces(self, n: int, n_active: int, with_metrics: bool, swarm: Any = None,
               conditions: Any = None) -> None:
        from taichi_swarm.kernels import flocking as KF

        f, p = self.fields, self.params
        kw = dict(p.__dict__)
        q, pr = np.zeros(3), np.zeros(3)
        q[:self.q_r.shape[0]], pr[:self.p_r.shape[0]] = self.q_r, self.p_r
        KF.flocking_forces(swarm if swarm is not None else f.swarm, f.grid, f.obstacles, n=n,
                           qx=float(q[0]), qy=float(q[1]), qz=float(q[2]), px=float(pr[0]),
                           py=float(pr[1]), pz=float(pr[2]), with_gamma=1, n_active=n_active,
                           n_discs=self.cfg.obstacles.count, with_metrics=with_metrics,
                           folded=f.grid.may_fold, **kw)

    def advance(self, dt: float, v_cruise: float, engine: Any) -> None:
        """After an integration step: the reference point moves during migration."""
        if v_cruise and not self.p_r.any():
            psi = engine.state().psi[~engine.frozen]
            mean = math.atan2(float(np.sin(psi).sum()), float(np.cos(psi).sum()))
            self.p_r = v_cruise * np.array([math.cos(mean), math.sin(mean), 0.0][:self.cfg.dim])
        if v_cruise:
            self.q_r = self.q_r + dt * self.p_r

    def metric_columns(self) -> list[str]:
        return []

    def metric_values(self) -> dict[str, Any]:
        return {"potential": 0.0}

    def comm_counts(self) -> np.ndarray | None:
        return None                 # the neighbours in range, counted each logged step

    def proximity(self) -> tuple[float, float]:
        """(d, r) of the proximity-graph metrics."""
        return flocking_distance(self.cfg), self.params.r

    def describe(self) -> dict[str, Any]:
        return {"lattice_distance": flocking_distance(self.cfg),
                "interaction_range": self.params.r}

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint must hold to resume bit for bit: the reference point."""
        return {"q_r": [float(v) for v in self.q_r], "p_r": [float(v) for v in self.p_r]}

    def load_state_dict(self, d: dict[str, Any]) -> None:
        self.q_r = np.asarray(d["q_r"], np.float64)
        self.p_r = np.asarray(d["p_r"], np.float64)
