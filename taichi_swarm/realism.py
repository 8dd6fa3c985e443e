"""Real-world conditions for one engine: what each UAV knows, and the wind (``[realism]``).

:class:`Conditions` owns the broadcast, noise and gust state of the engine's
slots and runs the kernels of :mod:`taichi_swarm.kernels.realism` around the
controller's force evaluation (docs/model.md section 9):

1. :meth:`broadcast`: sense, broadcast, lose, delay; the result is the
   *view*, the positions and velocities the controller acts on, for every UAV
   (its own included: the uniform-delay model).
2. The controller runs on the view (:attr:`view`; the grid is built from it),
   with each level-m centroid ``m * delay_per_level`` older still
   (:meth:`delay_centroids`), and damps the velocity it knows.
3. :meth:`wind`: the drag toward the air velocity, on the true state.

The metrics stay those of the true state. State by slot; a fault builds a new
engine, whose conditions start again from the current state (noise and gusts
at zero, every ring filled with the true state). Memory per slot in float32:
20 (delay_steps + 1) + 76 bytes, plus 8 (2 relay_steps + 1) bytes for the
rings of the relayed centroids when ``delay_per_level`` is set.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from . import rng

STREAM_SENSE_X = 11
STREAM_SENSE_V = 12
STREAM_LOSS = 13
STREAM_GUST = 14



def normal_pair(seed: int, stream: int, step: int, uid: np.ndarray) -> np.ndarray:
    """(k, 2) float64: the standard normals the kernels draw for (step, UAV id)."""
    base = np.int64(step) * np.int64(2**33) + 2 * np.asarray(uid, np.int64)
    u1 = rng.uniform(seed, stream, base)
    u2 = rng.uniform(seed, stream, base + 1)
    rad = np.sqrt(-2.0 * np.log(1.0 - u1))
    return np.stack([rad * np.cos(2 * np.pi * u2), rad * np.sin(2 * np.pi * u2)], axis=1)


def loss_draw(seed: int, step: int, uid: np.ndarray) -> np.ndarray:
    """(k,) float64: the uniform that decides whether a broadcast is lost."""
    return rng.uniform(seed, STREAM_LOSS, np.int64(step) * np.int64(2**32)
                       + np.asarray(uid, np.int64))


class Conditions:
    """The ``[realism]`` state of one engine (see the module)."""

    def __init__(self, engine: Any):
        from taichi_swarm.kernels import realism as KR
        from taichi_swarm.kernels.fields import RealismFields, SwarmView

        cfg = engine.cfg
        self.engine, self.cfg, self.rc = engine, cfg, cfg.realism
        dt = cfg.model.dt
        self.lag = self.rc.steps(self.rc.delay, dt)
        self.lag_per_level = self.rc.steps(self.rc.delay_per_level, dt)
        self.depth = self.lag + 1
        ctl = engine.controller
        L = getattr(ctl, "n_layers", 0)
        off = getattr(ctl, "level_off", [0, 0])
        base, depth, first, size = [0] * (L + 2), [1] * (L + 2), [0] * (L + 2), 0
        if self.lag_per_level and L >= 2:
            for m in range(1, L):                    # centroids of levels 1..L-1 are used
                base[m], depth[m], first[m] = size, m * self.lag_per_level + 1, off[m]
                size += (off[m + 1] - off[m]) * depth[m]
        self.c_size = size
        fs = engine.fields
        relay_cap = fs.cap * (2 * self.lag_per_level + 1) if self.lag_per_level else 0
        assert size <= relay_cap or not size, "centroid rings beyond their bound"
        # one container (and view) per field set, delay and relay: reused by every engine
        # of the pool, so kernels compile once
        self.rf = fs.extra(f"realism_{self.depth}_{self.lag_per_level}",
                           lambda cap: RealismFields(cap, self.depth, relay_cap))
        rf = self.rf
        if not hasattr(rf, "view"):
            rf.view = SwarmView(fs.swarm, rf.x_hat, rf.v_hat)
        cap = fs.cap
        ids = np.zeros(cap, np.int32)
        ids[: engine.n] = engine.slot_ids
        rf.ids.from_numpy(ids)
        for fld, vals in ((rf.c_base, base), (rf.c_depth, depth), (rf.c_first, first)):
            buf = np.zeros(fld.shape[0], np.int32)
            buf[: len(vals)] = vals
            fld.from_numpy(buf)
        self.view = rf.view
        self.centroids_filled = False
        self.sensed_at: int | None = None       # the step of the last broadcast / gust update
        self.gusts_at: int | None = None
        KR.fill_rings(fs.swarm, rf, engine.n, self.depth)
        seed = cfg.seed
        self.keys = {s: rng.stream_key(seed, s) for s in (STREAM_SENSE_X, STREAM_SENSE_V,
                                                       STREAM_LOSS, STREAM_GUST)}

    def refill(self) -> None:
        """The state was replaced from outside: every ring holds it again, noise and gusts
        start from zero."""
        from taichi_swarm.kernels import realism as KR

        KR.fill_rings(self.engine.fields.swarm, self.rf, self.engine.n, self.depth)
        self.centroids_filled = False
        self.sensed_at = self.gusts_at = None

    @property
    def informs(self) -> bool:
        return self.rc.informs

    @property
    def windy(self) -> bool:
        return self.rc.windy

    def _decay(self, tau: float) -> float:
        return math.exp(-self.cfg.model.dt / tau) if tau > 0 else 0.0

    def broadcast(self) -> None:
        """This step's view (:mod:`taichi_swarm.kernels.realism` ``broadcast``), once per
        step: evaluating the forces again at the same step (the API's ``metrics()``)
        sees the same view."""
        from taichi_swarm.kernels import realism as KR

        rc, eng = self.rc, self.engine
        if self.sensed_at == eng.step_count:
            return
        self.sensed_at = eng.step_count
        KR.broadcast(eng.fields.swarm, self.rf, eng.n, eng.step_count,
                     self.keys[STREAM_SENSE_X], self.keys[STREAM_SENSE_V],
                     self.keys[STREAM_LOSS], rc.sensing_sigma, rc.sensing_sigma_v,
                     self._decay(rc.sensing_tau), rc.p_loss, self.depth)

    def delay_centroids(self, gr: Any, lo: int, hi: int) -> None:
        """The controller's hook between its centroid sweep and its upper-layer forces."""
        from taichi_swarm.kernels import realism as KR

        if self.c_size == 0:
            return
        KR.delay_centroids(gr, self.rf, lo, hi, self.engine.step_count,
                           0 if self.centroids_filled else 1)
        self.centroids_filled = True
        # (again at the same step it stores and reads the same ring entries: idempotent)

    def damp_estimate(self) -> None:
        from taichi_swarm.kernels import realism as KR

        k1 = self.engine.controller.damping()
        if k1 > 0:
            KR.damp_estimate(self.engine.fields.swarm, self.rf, self.engine.n, k1)

    def keep_forces(self, restore: bool) -> None:
        from taichi_swarm.kernels import realism as KR

        KR.keep_forces(self.engine.fields.swarm, self.rf, self.engine.n, 1 if restore else 0)

    def wind(self) -> None:
        """Add the drag toward the air velocity (wind + this slot's gust) to the force."""
        from taichi_swarm.kernels import realism as KR

        rc, eng = self.rc, self.engine
        if rc.gust_sigma > 0 and self.gusts_at != eng.step_count:
            self.gusts_at = eng.step_count
            KR.gust_update(self.rf, eng.n, eng.step_count, self.keys[STREAM_GUST], rc.gust_sigma,
                           self._decay(rc.gust_tau))
        KR.wind_drag(eng.fields.swarm, self.rf, eng.n, float(rc.wind[0]), float(rc.wind[1]),
                     rc.drag)

    def metric_values(self) -> dict[str, float]:
        """``metrics.REALISM_COLUMNS`` of the current view (from the last
        :meth:`broadcast`): the mean age of the broadcasts in use [s], of the centroids a
        UAV uses over its layers 2..L [s], and the mean |x_hat - x| [m]."""
        from taichi_swarm.kernels import realism as KR

        eng = self.engine
        na = eng.n_active
        out = np.zeros(2, np.float64)
        if self.informs and na:
            KR.view_stats(eng.fields.swarm, self.rf, na, out)
        dt = self.cfg.model.dt
        info = out[0] / max(na, 1) * dt
        L = getattr(eng.controller, "n_layers", 0)
        lpl = self.lag_per_level * dt
        cent = info + (lpl * sum(range(1, L)) / (L - 1) if L >= 2 else 0.0)
        return {"info_age": float(info), "centroid_age": float(cent),
                "view_error": float(out[1] / max(na, 1))}

    # -- checkpoints ----------------------------------------------------------------
    ARRAYS = ("ex", "ev", "held_x", "held_v", "held_age", "ring_x", "ring_v", "ring_age",
              "gust", "c_ring")

    def state_arrays(self) -> dict[str, np.ndarray]:
        d = {f"realism_{k}": getattr(self.rf, k).to_numpy() for k in self.ARRAYS}
        d["realism_c_ring"] = d["realism_c_ring"][: self.c_size]      # the part in use
        d["realism_centroids_filled"] = np.int64(self.centroids_filled)
        return d

    def load_state_arrays(self, d: dict[str, Any]) -> None:
        for k in self.ARRAYS:
            arr = np.asarray(d[f"realism_{k}"])
            fld = getattr(self.rf, k)
            full = fld.to_numpy()
            want = (self.c_size,) + full.shape[1:] if k == "c_ring" else full.shape
            if tuple(arr.shape) != tuple(want):
                raise ValueError(f"resume: the checkpoint's realism_{k} has shape "
                                 f"{arr.shape}, this run needs {want}")
            if k == "c_ring":
                full[: self.c_size] = arr
                arr = full
            fld.from_numpy(arr)
        self.centroids_filled = bool(int(d["realism_centroids_filled"]))
