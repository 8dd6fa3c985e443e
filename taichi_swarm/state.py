"""The swarm's state as plain numpy arrays (no Taichi), shared by io, runner and API, and
the result of a run (:class:`RunResult`).

Rows are UAVs, in the order of ``ids`` (UAV ids; 0..n-1 unless faults removed
some). Units: metres, m/s, radians.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np


@dataclass
class SwarmState:
    """x, v: (n, dim) float64 [m, m/s] (dim 2 or 3); psi: (n,) float64 [rad]; step: the step count;
    ids: (n,) int64 UAV ids of the rows (None: 0..n-1); frozen: (n,) bool (None: none)."""

    x: np.ndarray
    v: np.ndarray
    psi: np.ndarray
    step: int = 0
    ids: np.ndarray | None = None
    frozen: np.ndarray | None = None

    @property
    def n(self) -> int:
        return int(self.x.shape[0])


#: the name this type had before; kept for existing scripts
InitialState = SwarmState


def check_state_arrays(x: np.ndarray, v: np.ndarray, psi: np.ndarray, what: str,
                       dim: int = 2) -> None:
    """Raise ValueError (one line) unless shapes match ((n, dim) positions) and values are
    finite."""
    n = x.shape[0] if x.ndim == 2 else -1
    if x.ndim != 2 or x.shape[1] != dim or n < 1:
        hint = f" (the run has dim = {dim})" if x.ndim == 2 and x.shape[1] in (2, 3) else ""
        raise ValueError(f"{what}: x must have shape (n, {dim}), got {x.shape}{hint}")
    if v.shape != x.shape:
        raise ValueError(f"{what}: v must have shape {x.shape}, got {v.shape}")
    if psi.shape != (n,):
        raise ValueError(f"{what}: psi must have shape ({n},), got {psi.shape}")
    for name, arr in (("x", x), ("v", v), ("psi", psi)):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{what}: {name} has non-finite values")


STATE_KEYS = ("x", "v", "psi")
#: what else a state file (and a dict of its arrays) may hold: its step and ids are not
#: used (the rows become UAVs 0..n-1), and no UAV of a start may be frozen
STATE_FILE_EXTRAS = ("step", "id", "frozen")


def state_from_arrays(data: "SwarmState | dict", n: int, what: str = "init",
                      dim: int = 2, max_abs: float | None = None) -> SwarmState:
    """A SwarmState from a SwarmState or a dict of arrays (x (n, dim) required; v, psi
    default 0), checked: only the keys x, v, psi and a state file's step, id, frozen
    (unused; no UAV frozen); real numbers, shapes, finite, n rows,
    and |x|, |v| at most ``max_abs`` (default: the config's bound on coordinates, that of
    an init file)."""
    if max_abs is None:
        from .config import MAX_COORD

        max_abs = MAX_COORD
    if isinstance(data, SwarmState):
        data = {"x": data.x, "v": data.v, "psi": data.psi,
                **({"frozen": data.frozen} if data.frozen is not None else {})}
    if not isinstance(data, dict) or "x" not in data:
        raise ValueError(f"{what}: must be a SwarmState or a dict with an array 'x' (n, {dim})")
    unknown = [k for k in data if k not in STATE_KEYS + STATE_FILE_EXTRAS]
    if unknown:
        raise ValueError(f"{what}: unknown array(s) {', '.join(map(str, unknown))} (a state "
                         f"holds {', '.join(STATE_KEYS + STATE_FILE_EXTRAS)}; "
                         f"{', '.join(STATE_KEYS)} are used)")
    if data.get("frozen") is not None and np.asarray(data["frozen"]).any():
        raise ValueError(f"{what}: {int(np.count_nonzero(data['frozen']))} UAVs are marked "
                         "frozen; a run starts with every UAV flying (freeze them with a "
                         "[[faults]] table of action = 'freeze')")
    arrays = {}
    for name in ("x", "v", "psi"):
        if name in data and data[name] is not None:
            a = np.asarray(data[name])
            if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
                raise ValueError(f"{what}: {name} must be an array of real numbers, "
                                 f"got dtype {a.dtype}")
            arrays[name] = a.astype(np.float64)
    x = arrays["x"]
    v = arrays.get("v", np.zeros_like(x))
    psi = arrays.get("psi", np.zeros(x.shape[0] if x.ndim else 0))
    if x.ndim >= 1 and x.shape[0] != n:
        raise ValueError(f"{what}: x has {x.shape[0]} rows (UAVs) but n = {n}")
    check_state_arrays(x, v, psi, what, dim)
    for name, arr in (("x", x), ("v", v)):
        if np.abs(arr).max() > max_abs:
            raise ValueError(f"{what}: {name} has values beyond {max_abs:.3g} "
                             f"(the run's float precision)")
    return SwarmState(x, v, psi, 0)


@dataclass
class RunResult:
    """What a run returns: status, metrics columns, final state, summary, run dir."""

    status: str
    metrics: dict[str, np.ndarray]
    final_state: SwarmState
    summary: dict[str, Any]
    run_dir: Path | None = None
    message: str = ""
    ids: np.ndarray | None = None
    traceback: str = ""
    """for status 'failed': the traceback of what failed"""
    interrupted_by: str = ""
    """the signal that stopped the run ('SIGINT', 'SIGTERM', 'KeyboardInterrupt'), if one
    did, whatever the status says (an interrupt before any checkpoint is 'failed')"""
