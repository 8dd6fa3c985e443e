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



def make_controller(cfg: Any, fields: Any, x_active: np.ndarray, **kwargs: Any) -> Controller:
    """The controller ``cfg.controller`` names, built over the active UAVs' positions.

    kwargs: ``topology`` (a layer graph to reuse, multilayer only) and
    ``keep_subgroups`` ((n_active,) int, subgroups to keep after a fault, -1: regroup).
    """
    name = getattr(cfg, "controller", "multilayer")
    if name == "multilayer":
        from .multilayer import MultiLayerController

        return MultiLayerController(cfg, fields, x_active, **kwargs)
    if name == "olfati_saber":
        from .olfati_saber import OlfatiSaberController

        return OlfatiSaberController(cfg, fields, x_active, **kwargs)
    raise ValueError(f"controller: must be one of {', '.join(CONTROLLERS)}, got {name!r}")


__all__ = ["CONTROLLERS", "Controller", "make_controller"]
