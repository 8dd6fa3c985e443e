"""The engine: one swarm's fields on the initialised backend, and the step.

:class:`Engine` owns the fields of one swarm, the map from storage slots to
UAV ids, the controller (the force law, :mod:`.controllers`), the heading
schedule (:mod:`.headings`) and the metrics recorder (:mod:`.metrics`). It
offers the operations the runner composes into phases: ``compute_forces``
(optionally with metrics), ``integrate``, ``heading_step``, ``guard``. It does
no file I/O, printing or timing.
"""

from __future__ import annotations

import contextlib
from typing import Any, Iterator

import numpy as np

from .backend import release_free_memory
from .controllers import make_controller, topology_for
from .headings import make_headings
from .metrics import MetricsRecorder, wrap_angle
from .state import InitialState, SwarmState, check_state_arrays  # noqa: F401  (re-exported)
from .topology import Topology


class Engine:
    """One swarm on the initialised Taichi backend.

    cfg: the run's config; state: the initial state, one row per UAV, rows in
    ascending UAV id; ids (n,) int64: those ids (default 0..n-1). ``frozen``
    (n,) bool marks UAVs that stay in place as obstacles. ``topology`` (a layer
    graph to reuse) and ``keep_subgroups`` ((n,) int, level-1 groups to keep,
    -1: regroup) go to the controller. backend: the :class:`backend.Backend`
    whose field pool it draws from (default: the current one).

    Slots: the controller stores the active UAVs in its own order, frozen ones
    after them; ``slot_rows[s]`` is the row of slot s (the one map from UAV to slot;
    with nothing frozen, the controller's slot order itself, never written) and
    ``slot_ids[s]`` its UAV id (built from it on demand).
    """

    def __init__(self, cfg: Any, state: InitialState, *, ids: np.ndarray | None = None,
                 topology: Topology | None = None, frozen: np.ndarray | None = None,
                 keep_subgroups: np.ndarray | None = None, backend: Any = None):
        from .backend import current_backend

        self.cfg = cfg
        n = state.x.shape[0]
        self.n = n
        self.ids = np.arange(n, dtype=np.int64) if ids is None else np.asarray(ids, np.int64)
        self.frozen = np.zeros(n, bool) if frozen is None else np.asarray(frozen, bool)
        active = np.nonzero(~self.frozen)[0]
        if active.size == 0:
            raise ValueError("swarm: no active UAV left")
        self.n_active = int(active.size)
        be = backend if backend is not None else current_backend()
        if be is None:
            raise RuntimeError("engine: initialise the backend first (backend.init_backend)")
        self._pool = be.pool
        keep = None if keep_subgroups is None else np.asarray(keep_subgroups)[active]
        x_active = state.x[active]
        if topology is None:            # built before the fields: its temporaries go first
            topology = topology_for(cfg, x_active, keep)
            release_free_memory()
        self.fields = self._pool.acquire(n, cfg.dim, owner=self)
        try:
            self.controller = make_controller(cfg, self.fields, x_active, topology=topology,
                                              keep_subgroups=keep)
            del x_active
            order = np.asarray(self.controller.slot_order(), np.int64)
            if self.n_active == n:          # nothing frozen: the rows are the slot order itself
                self.slot_rows = order      # (shared, never written: 8 MB per 10^6 UAVs)
            else:
                self.slot_rows = np.concatenate([active[order], np.nonzero(self.frozen)[0]])
            del order
            self.headings = make_headings(cfg, self.fields, self.controller, self.n_active)
            self.recorder = MetricsRecorder(self)
            self._upload_slots()
            self.fields.grid.fmeta[1] = 0.0   # a folded grid's first side: r_1 (none measured yet)
            self.grid_builds = 0              # neighbour grids built (:meth:`neighbour_grid`)
            self.conditions: Any = None       # [realism]: set after the state is uploaded
            self.set_state(state.x, state.v, state.psi)
            self.step_count = state.step
            if cfg.realism.active:
                from .realism import Conditions

                self.conditions = Conditions(self)
        except BaseException:
            self._pool.release(self.fields)     # (a failed build holds no fields)
            raise

    @property
    def slot_ids(self) -> np.ndarray:
        """(n,) int64: the UAV id in each slot (built on demand, not kept)."""
        return self.ids[self.slot_rows]

    # -- what the controller built --------------------------------------------
    @property
    def L(self) -> int:
        """Layers of the controller's graph (0 for a flat one)."""
        return self.controller.n_layers

    @property
    def r_layer(self) -> list[float]:
        return self.controller.r_layer

    @property
    def topology(self) -> Topology | None:
        """The controller's topology: the layer graph, or for a flat controller its slot
        order with no level."""
        return getattr(self.controller, "topology", None)

    # -- setup ----------------------------------------------------------------
    @property
    def _np_float(self) -> type:
        return np.float32 if self.cfg.precision == "f32" else np.float64

    def _upload_slots(self) -> None:
        """Each slot's group (-1 for a frozen UAV, which integrate leaves in place) and
        the static obstacles (kernels.fields.ObstacleFields)."""
        from taichi_swarm.kernels.upload import slots_and_obstacles

        sub = np.zeros(self.fields.cap, np.int32)
        sub[: self.n_active] = self.controller.group_of_slots()
        sub[self.n_active: self.n] = -1
        od = self.fields.obstacles
        ob = self.cfg.obstacles
        d = np.asarray(ob.discs, np.float64).reshape(-1, 3)
        if self.cfg.dim == 2:
            rows = np.zeros(od.disc.shape + (3,), np.float64)
            rows[: d.shape[0]] = d
        else:                          # (x, y, z, radius, kind): cylinders, then spheres
            rows = np.zeros(od.disc.shape + (5,), np.float64)
            rows[: d.shape[0], [0, 1, 3]] = d
            rows[: d.shape[0], 4] = 1.0
            sp = np.asarray(ob.spheres, np.float64).reshape(-1, 4)
            rows[d.shape[0]: d.shape[0] + sp.shape[0], :4] = sp
        slots_and_obstacles(self.fields.swarm, od, sub, rows.astype(self._np_float),
                            np.array([1.0 if ob.floor else 0.0, ob.floor_z], self._np_float))

    def set_state(self, x: np.ndarray, v: np.ndarray, psi: np.ndarray) -> None:
        """Upload a state given by row (ascending UAV id); yaws outside (-pi, pi] are
        wrapped (values inside are kept bit for bit)."""
        order, cap, n = self.slot_rows, self.fields.cap, self.n
        ft = self._np_float
        psi = np.asarray(psi, np.float64)
        outside = (psi > np.pi) | (psi <= -np.pi)
        if np.any(outside):
            psi = np.where(outside, wrap_angle(psi), psi)
        from taichi_swarm.kernels.upload import swarm_state

        dim = self.cfg.dim
        bufs = []
        for arr, shape in ((x, (cap, dim)), (v, (cap, dim)), (psi, (cap,))):
            buf = np.zeros(shape, ft)
            buf[:n] = np.asarray(arr, np.float64)[order]
            bufs.append(buf)
        swarm_state(self.fields.swarm, *bufs)
        self.fields.grid.kept_for = None          # positions moved: no grid to keep
        self.headings.invalidate()
        if self.conditions is not None:
            self.conditions.refill()

    def release(self) -> None:
        """Give the fields back to the pool; the object is unusable afterwards."""
        self._pool.release(self.fields)

    # -- the step -------------------------------------------------------------
    def compute_forces(self, with_metrics: bool = False) -> None:
        """Formation force of the current state into the force buffer (and, with
        metrics, the per-UAV terms the recorder reduces)."""
        from taichi_swarm.kernels import grid as G

        cond, ctl, sw = self.conditions, self.controller, self.fields.swarm
        if cond is not None and cond.informs:     # the controller acts on the broadcast view
            cond.broadcast()                      # (a grid of other positions each time:
            gd = self.fields.grid                 # built every step)
            G.grid_build(cond.view, gd, self.n, ctl.grid_cell(), 0.0)
            gd.kept_for = None
            self.grid_builds += 1
            ctl.forces(self.n, self.n_active, False, swarm=cond.view, conditions=cond)
            cond.damp_estimate()
            if with_metrics:                       # the metrics are the true state's
                cond.keep_forces(restore=False)
                G.grid_build(sw, gd, self.n, ctl.grid_cell(), 0.0)
                self.grid_builds += 1
                ctl.forces(self.n, self.n_active, True)
                cond.keep_forces(restore=True)
        else:
            self.neighbour_grid()
            ctl.forces(self.n, self.n_active, with_metrics)
        if cond is not None and cond.windy:
            cond.wind()

    @contextlib.contextmanager
    def grid_as_before(self) -> Iterator[None]:
        """Forces computed inside leave the neighbour grid's carried state as it was (the
        folded side the next build takes, the grid kept, the build count), so that an
        extra evaluation between steps (the API's ``metrics()``) changes no later step:
        the step's own build then makes the grid the run would have made."""
        gd = self.fields.grid
        side, builds = float(gd.fmeta[1]), self.grid_builds
        try:
            yield
        finally:
            if self.grid_builds != builds:
                gd.fmeta[1] = side
                gd.kept_for = None        # none kept, or an outdated one: the step rebuilds
                self.grid_builds = builds

    def _grid_purpose(self) -> tuple[int, float, float]:
        """What the swarm's own grid is built for: (slots, smallest cell side [m], slack
        [m]); a kept grid serves only the same."""
        cell = self.controller.grid_cell()
        return self.n, cell, self.cfg.grid_slack * cell

    def neighbour_grid(self) -> None:
        """Sort the slots 0..n-1 into the neighbour grid, or keep the grid of an earlier
        step while it still serves the current positions (``cfg.grid_slack`` > 0: every
        UAV within 3/4 of the slack of the cell it was sorted into, see
        kernels/grid.py); ``grid_builds`` counts the builds."""
        from taichi_swarm.kernels import grid as G

        gd, sw = self.fields.grid, self.fields.swarm
        purpose = self._grid_purpose()
        n, cell, slack = purpose
        if slack > 0 and gd.kept_for == purpose and not G.grid_outdated(sw, gd, n):
            return
        G.grid_build(sw, gd, n, cell, slack)
        self.grid_builds += 1              # kept only if it has room for a slack (dense,
        keep = slack > 0 and not gd.folded and float(gd.fmeta[2]) > 0  # cells
        gd.kept_for = purpose if keep else None                                 # > cell)

    def grid_state(self) -> dict[str, np.ndarray]:
        """The kept neighbour grid as a checkpoint holds it (empty if none is kept: then
        the next step builds one, resumed or not): its parameters and every slot's
        bucket, from which :meth:`load_grid_state` rebuilds the same grid, so a resumed
        run keeps and builds grids at the same steps."""
        gd = self.fields.grid
        if gd.kept_for is None:
            return {}
        return {"grid_meta": gd.meta.to_numpy(), "grid_fmeta": gd.fmeta.to_numpy().astype(np.float64),
                "grid_key": gd.key.to_numpy()[: self.n]}

    def load_grid_state(self, arrays: Any) -> None:
        """Restore the grid :meth:`grid_state` saved (nothing if it saved none); a damaged
        one raises ValueError (one line) before anything is written
        (:func:`kernels.grid.kept_grid_problem`, which the checkpoint's reader also runs)."""
        from taichi_swarm.kernels import grid as G

        if "grid_key" not in arrays:
            return
        gd = self.fields.grid
        purpose = self._grid_purpose()
        problem = G.kept_grid_problem(arrays, self.n, self.cfg.dim, self.fields.cap, purpose[1])
        if problem is not None:
            raise ValueError(f"checkpoint: grid_key, grid_meta, grid_fmeta: not a kept grid of "
                             f"{self.n} UAVs ({problem})")
        fm = np.asarray(arrays["grid_fmeta"], np.float64)
        key = np.zeros(gd.key.shape, np.int32)
        key[: self.n] = arrays["grid_key"]
        gd.key.from_numpy(key)
        gd.meta.from_numpy(np.asarray(arrays["grid_meta"]).astype(np.int32))
        gd.fmeta.from_numpy(fm.astype(self._np_float))
        G.grid_from_keys(gd, self.n, purpose[1])
        gd.fmeta[1] = float(fm[1])                # what the build that made it set
        gd.kept_for = purpose

    def integrate(self, v_cruise: float = 0.0) -> None:
        """Advance x, v by one step using the last computed forces."""
        from taichi_swarm.kernels import dynamics as D

        m = self.cfg.model
        D.integrate(self.fields.swarm, self.n, self.controller.damping(), m.dt, v_cruise,
                    m.a_max, m.v_max)
        self.step_count += 1
        self.controller.advance(m.dt, v_cruise, self)

    def heading_step(self, stage: int) -> float:
        """One heading-consensus update of the schedule's ``stage``; the largest
        |yaw - target| before it [rad]."""
        return self.headings.step(stage)

    def guard(self) -> tuple[float, int]:
        """(max speed [m/s], number of UAVs with non-finite x or v)."""
        from taichi_swarm.kernels import dynamics as D

        sw = self.fields.swarm
        D.guard_check(sw, self.n)
        return float(sw.max_speed[None]), int(sw.n_nonfinite[None])

    # -- read-back ------------------------------------------------------------
    def state(self) -> InitialState:
        """Current state by row (ascending UAV id), float64 (exact copies of the kernels'
        values)."""
        return InitialState(self.state_array("x"), self.state_array("v"),
                            self.state_array("psi"), self.step_count)

    def state_array(self, name: str) -> np.ndarray:
        """One array of :meth:`state`: ``x`` (n, dim) [m], ``v`` (n, dim) [m/s] or ``psi``
        (n,) [rad], float64 by row (a state file is written one array at a time)."""
        from taichi_swarm.kernels.readback import rows

        a = rows(getattr(self.fields.swarm, name), self.n)   # float32 -> float64 exactly
        b = np.empty_like(a)
        b[self.slot_rows] = a                                 # by row
        return b

    def columns(self) -> list[str]:
        """The metrics.csv header of this engine."""
        return self.recorder.columns()

    def metrics(self) -> dict[str, Any]:
        """The metric values of the last ``compute_forces(with_metrics=True)`` (the kinetic
        energy of the current velocities: call it before ``integrate``)."""
        return self.recorder.values()

    def group_by_row(self) -> np.ndarray:
        """(n,) int64: the level-1 group of every row (-1: frozen, or no layer)."""
        sub = np.full(self.n, -1, np.int64)
        if self.L:
            sub[self.slot_rows[: self.n_active]] = self.controller.group_of_slots()
        return sub

    def slot_positions(self) -> np.ndarray:
        """(n_active, dim) float64 positions of the active UAVs in slot order [m]."""
        from taichi_swarm.kernels.readback import rows

        return rows(self.fields.swarm.x, self.n_active)
