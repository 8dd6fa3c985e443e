"""The narrow interface every controller implements.

A controller owns what its force law needs beyond the shared per-UAV fields
(the multi-layer controller: the layer graph), chooses the order in which the
active UAVs are stored (its slots), and fills ``fields.swarm.f`` with every
UAV's force; the engine builds the neighbour grid before :meth:`forces` and
integrates afterwards (``u = f - damping (v - cruise velocity)``).

Its metric columns (declared by :meth:`metric_columns`, filled by
:meth:`metric_values`) join the swarm's in ``metrics.csv``.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np


class Controller(Protocol):
    name: str
    n_layers: int
    """layers of the graph (0 for a flat controller)"""
    r_layer: list[float]
    """desired distance of each layer [m] (a flat controller: its lattice spacing)"""

    @staticmethod
    def topology_for(cfg: Any, x_active: np.ndarray,
                     keep_subgroups: np.ndarray | None = None) -> Any:
        """The Topology (graph, or slot order alone) the constructor builds when it is
        given none, from the active UAVs' positions (n_active, dim) [m]; no fields."""
        ...

    def slot_order(self) -> np.ndarray:
        """(n_active,) int64: the active UAV (index into the positions it was built
        from) held in each slot."""
        ...

    def group_of_slots(self) -> np.ndarray:
        """(n_active,) int: each slot's level-1 group (0 for a flat controller)."""
        ...

    def damping(self) -> float:
        """k1 [1/s] of the integration: 0 when :meth:`forces` damps on its own."""
        ...

    def grid_cell(self) -> float:
        """The neighbour grid's smallest cell side [m]: the largest radius its kernels query."""
        ...

    def forces(self, n: int, n_active: int, with_metrics: bool, swarm: Any = None,
               conditions: Any = None) -> None:
        """The force of every slot ``0:n`` (frozen ones ``n_active:n`` too) into
        ``fields.swarm.f``; with metrics also the per-UAV terms (w_obs, dmin, near).
        swarm: a view to read positions and velocities from instead of the swarm's
        (``[realism]``: what the UAVs know; never with metrics); conditions: its
        :class:`realism.Conditions`, whose ``delay_centroids(graph, lo, hi)`` ages a
        hierarchy's relayed centroids."""
        ...

    def metric_columns(self) -> list[str]:
        """The controller's own metrics.csv columns."""
        ...

    def metric_values(self) -> dict[str, Any]:
        """Those columns' values after ``forces(with_metrics=True)``, and ``potential``:
        the controller's share of the potential energy."""
        ...

    def advance(self, dt: float, v_cruise: float, engine: Any) -> None:
        """After each integration step (``v_cruise`` > 0 during migration): move whatever
        the controller keeps besides the UAVs (a reference point)."""
        ...

    def comm_counts(self) -> np.ndarray | None:
        """(n_active,) values each slot receives per step when the graph fixes them; None:
        one per neighbour within the interaction range (counted each logged step)."""
        ...

    def proximity(self) -> tuple[float, float]:
        """(d, r) [m]: the lattice distance and the range of the proximity-graph metrics."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """JSON-able state a checkpoint must hold besides the UAVs (to resume bit for bit)."""
        ...

    def load_state_dict(self, d: dict[str, Any]) -> None:
        ...

    def describe(self) -> dict[str, Any]:
        """Facts for the manifest."""
        ...
