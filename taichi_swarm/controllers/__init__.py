"""Controllers: what computes each UAV's formation force (see :mod:`.base`).

``controller = "multilayer"`` (the paper's, :mod:`.multilayer`) is the
default; ``"olfati_saber"`` (:mod:`.olfati_saber`) is the flat flocking baseline. A new controller is one module with a class that follows
:class:`.base.Controller`, registered in :data:`CONTROLLERS`; the engine, the
runner and the phase machine do not change.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..config import CONTROLLERS
from .base import Controller



def controller_class(cfg: Any) -> type:
    """The class of the controller ``cfg.controller`` names."""
    name = getattr(cfg, "controller", "multilayer")
    if name == "multilayer":
        from .multilayer import MultiLayerController

        return MultiLayerController
    if name == "olfati_saber":
        from .olfati_saber import OlfatiSaberController

        return OlfatiSaberController
    raise ValueError(f"controller: must be one of {', '.join(CONTROLLERS)}, got {name!r}")


def make_controller(cfg: Any, fields: Any, x_active: np.ndarray, **kwargs: Any) -> Controller:
    """The controller ``cfg.controller`` names, built over the active UAVs' positions.

    kwargs: ``topology`` (its graph or slot order, to reuse: a resume, or one built by
    :func:`topology_for` before the fields were taken) and ``keep_subgroups``
    ((n_active,) int, subgroups to keep after a fault, -1: regroup).
    """
    return controller_class(cfg)(cfg, fields, x_active, **kwargs)


def topology_for(cfg: Any, x_active: np.ndarray,
                 keep_subgroups: np.ndarray | None = None) -> Any:
    """What the controller ``cfg.controller`` would build over ``x_active`` (n_active, dim)
    [m] on its own (its Topology), without fields: the engine builds it first, so that
    the build's temporary arrays are gone before the fields are allocated."""
    return controller_class(cfg).topology_for(cfg, x_active, keep_subgroups)


__all__ = ["CONTROLLERS", "Controller", "controller_class", "make_controller", "topology_for"]
