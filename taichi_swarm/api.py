"""The steppable Python API: a run you can advance, read, change and stop.

    sim = taichi_swarm.Simulation(cfg)             # or init=SwarmState / dict of arrays
    sim.step(100)                                  # 100 steps (through the phases)
    sim.run_phase("formation")                     # until the formation phase ends
    st = sim.state()                               # SwarmState by UAV id
    sim.set_state(x=st.x + [5.0, 0.0])             # move UAVs (by UAV id)
    sim.metrics()                                  # the current metrics row (a dict)
    res = sim.run(callback=f, every=50)            # to the end; f(sim) -> True stops it

It drives the same loop as ``taichi_swarm.run`` (which is this, run to the
end), so stepping a run gives the same bytes as running it in one call.
With ``out_dir`` it writes the run directory as the CLI does. Simulations open at
once share the process's one Taichi backend (one that needs another is refused:
:func:`taichi_swarm.backend.init_backend`); ``close()`` (or the end of the run, or a
``with`` block) releases a Simulation's fields.
"""

from __future__ import annotations

import math
import numbers
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .config import Config
from .runner import RunResult, Runner, raise_signal_of
from .state import SwarmState, state_from_arrays
from .topology import Topology

PHASES = ("formation", "consensus", "migration")


class Simulation:
    """One run of ``cfg``, advanced by the caller.

    cfg: the run's config (validated). init: None (the config's start: its
    ``init`` file or scatter), a :class:`SwarmState` or a dict with ``x``
    (n, dim) [m] and optionally ``v`` (n, dim) [m/s], ``psi`` (n,) [rad].
    out_dir: write a run directory there (None: no files). arch, threads:
    the Taichi backend (threads 0: one CPU thread for at most 4096 UAVs, else every
    core; :func:`taichi_swarm.backend.run_threads`).
    """

    def __init__(self, cfg: Config, init: SwarmState | dict | None = None,
                 out_dir: str | Path | None = None, *, arch: str = "cpu", threads: int = 0):
        if not isinstance(cfg, Config):
            raise TypeError(f"cfg: must be a taichi_swarm.Config, got {type(cfg).__name__}")
        given = state_from_arrays(init, cfg.n, dim=cfg.dim) if init is not None else None
        self._r = Runner(cfg, Path(out_dir) if out_dir is not None else None, arch, threads,
                         progress=False, given_state=given)
        self._result: RunResult | None = None
        self._signal_passed = False
        self._r.setup()

    # -- reading --------------------------------------------------------------
    @property
    def cfg(self) -> Config:
        return self._r.cfg

    @property
    def step_count(self) -> int:
        """Steps integrated so far."""
        return self._r.engine.step_count

    @property
    def phase(self) -> str:
        """'formation', 'consensus', 'migration' or 'done'."""
        return self._r.ls.phase

    @property
    def done(self) -> bool:
        """Whether the run has ended (completed, stopped, diverged, failed)."""
        return self._result is not None or self._r.status != "running"

    @property
    def topology(self) -> Topology:
        """The layer graph in force (a flat controller: its slot order, no level);
        ``order`` maps slots to UAV ids."""
        import dataclasses

        eng = self._r.engine
        if eng.topology is None:
            return None
        active = eng.ids[~eng.frozen]
        return dataclasses.replace(eng.topology, order=active[eng.topology.order])

    @property
    def result(self) -> RunResult | None:
        """The run's result once it has ended (else None)."""
        return self._result

    def state(self) -> SwarmState:
        """The current state by UAV id (x, v, psi, step, ids, frozen); after the end,
        the final state."""
        if self._result is not None:
            import copy

            return copy.deepcopy(self._result.final_state)   # (the result's own stays as it is)
        return self._r.state_by_id()

    def metrics(self) -> dict[str, Any]:
        """The metrics row of the current state (as in metrics.csv; at a phase's end the
        ``phase`` is the one that ends: the row metrics.csv logs for the step names the
        phase the step's own checks switch to)."""
        self._alive()
        r = self._r
        if r.last_row is not None and r.last_row["step"] == r.engine.step_count:
            return dict(r.last_row)
        with r.engine.grid_as_before():              # (no later step changes)
            r.engine.compute_forces(with_metrics=True)   # recomputed before the next step anyway
        return r.current_row()

    # -- changing -------------------------------------------------------------
    def set_state(self, x: np.ndarray | None = None, v: np.ndarray | None = None,
                  psi: np.ndarray | None = None) -> None:
        """Replace positions, velocities and/or yaws, given by UAV id as :meth:`state`
        returns them (rows in ``state().ids`` order), checked: finite, the arrays given
        within the coordinate bound, the UAVs it moves outside the obstacles (UAVs a
        scatter started inside a disc may stay there). The layer graph is kept. Under
        ``[realism]`` the delayed and broadcast views start again from the new state
        (even for the same values: the run is then not the same bytes). A run that writes
        checkpoints writes one now, so that a resume starts from the changed state."""
        self._alive()
        cur = self.state()
        new = state_from_arrays({"x": cur.x if x is None else x, "v": cur.v if v is None else v,
                                 "psi": cur.psi if psi is None else psi}, cur.n, "set_state",
                                self._r.cfg.dim, max_abs=math.inf)
        from .config import MAX_COORD
        from .initial import check_outside_obstacles

        for name, given, arr in (("x", x, new.x), ("v", v, new.v)):   # what the call gives
            if given is not None and np.abs(arr).max() > MAX_COORD:
                raise ValueError(f"set_state: {name} has values beyond {MAX_COORD:.3g} "
                                 "(the run's float precision)")
        if x is not None:          # only the UAVs it moves (a scatter may start some inside)
            moved = np.nonzero(np.any(new.x != cur.x, axis=1))[0]
            check_outside_obstacles(self._r.cfg, new.x[moved], "set_state", cur.ids[moved])
        self._r.engine.set_state(new.x, new.v, new.psi)
        self._r.last_row = None
        if self._r.out is not None and self._r.cfg.output.checkpoint_every:
            self._r._checkpoint()     # (none of a state the guard fails: the run diverges)

    # -- advancing ------------------------------------------------------------
    def step(self, k: int = 1) -> dict[str, Any] | None:
        """Advance ``k`` steps (through phase changes); returns the metrics row of the
        state reached (the final row once the run has ended)."""
        self._alive()
        if isinstance(k, bool) or not isinstance(k, numbers.Integral) or k < 0:
            raise ValueError(f"step: k must be a whole number >= 0, got {k!r}")
        target = self.step_count + int(k)
        if k:
            self._r.drive(until=lambda: self._r.engine.step_count >= target)
        self._close_if_ended()
        return self._reached()

    def run_phase(self, name: str) -> dict[str, Any] | None:
        """Advance until the phase ``name`` has ended (it must be now or later)."""
        self._alive()
        if name not in PHASES:
            raise ValueError(f"run_phase: name must be one of {', '.join(PHASES)}, got {name!r}")
        order = PHASES + ("done",)
        if order.index(self.phase) > order.index(name):
            raise ValueError(f"run_phase: the run is past {name!r} (now {self.phase!r})")
        self._r.drive(until=lambda: order.index(self._r.ls.phase) > order.index(name))
        self._close_if_ended()
        return self._reached()

    def run(self, callback: Callable[["Simulation"], Any] | None = None,
            every: int = 1) -> RunResult:
        """Run to the end; ``callback(sim)`` every ``every`` steps, True stops the run."""
        self._alive()
        if isinstance(every, bool) or not isinstance(every, numbers.Integral) or every < 1:
            raise ValueError(f"run: every must be a whole number >= 1, got {every!r}")
        cb = None if callback is None else (lambda _runner: callback(self))
        self._r.drive(callback=cb, every=int(every))
        return self.close()

    def close(self) -> RunResult:
        """End the run here (status 'stopped' unless it had ended) and release the backend.
        A signal the run has taken and not yet acted on stops it as in its loop (a
        checkpoint, 'interrupted'); a signal that stopped the run then goes on to the
        caller, once (:func:`taichi_swarm.runner.raise_signal_of`)."""
        res = self._close()
        if res.interrupted_by and not self._signal_passed:
            self._signal_passed = True
            raise_signal_of(res)
        return res

    def __enter__(self) -> "Simulation":
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc is None:
            self.close()                        # (a signal it took goes on from here)
            return
        reason = ""
        if self._result is None and self._r.status == "running":
            from .outputs import one_line

            reason = f" by {one_line(exc)}"                             # in the manifest
        self._signal_passed = True    # (the exception in flight goes on, in a signal's stead)
        self._close(reason)

    # -- internals ------------------------------------------------------------
    def _close(self, reason: str = "") -> RunResult:
        if self._result is None:
            if self._r.status == "running" and self._r.stop_signal is not None:
                self._r.drive(until=lambda: True)    # the signal's stop: its checkpoint
            self._result = self._r.finish(reason)
            self._raise_if_callback_failed()
        return self._result

    def _close_if_ended(self) -> None:
        """Close a run that has ended (completed, diverged, failed, interrupted), or that
        has taken a signal it has not acted on yet (at the last of the steps asked for);
        a signal that stopped it goes on to the caller."""
        if self._r.status != "running" or self._r.stop_signal is not None:
            self.close()

    def _reached(self) -> dict[str, Any] | None:
        """The row of the state reached: the final row once the run has ended; else the
        current metrics (a signal taken while they are computed stops the run now)."""
        if self._result is not None:
            return self._r.last_row
        row = self.metrics()
        self._close_if_ended()
        return row

    def _alive(self) -> None:
        if self._result is not None:
            raise RuntimeError("simulation: this run has ended (close() was called)")

    def _raise_if_callback_failed(self) -> None:
        err = self._r.callback_error
        if err is not None:
            self._r.callback_error = None
            self._signal_passed = True        # (the callback's error goes on instead)
            if self._result is None:
                self._result = self._r.finish()
            raise err


__all__ = ["Simulation", "SwarmState"]
