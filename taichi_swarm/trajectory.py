"""Trajectories in GSD, the HOOMD-blue trajectory format (``pip install gsd``).

With ``output.trajectory_every = K`` a run appends a frame every K steps (and
at its last step) to ``RUN_DIR/trajectory.gsd``, flushed as it goes, so an
interrupted run keeps every frame it wrote and ``resume`` continues the same
file without duplicates. OVITO, MDAnalysis and ``gsd.hoomd.open`` read it.

A frame (``configuration.step`` = the step; a 2-D box that holds the swarm):

- ``particles.position`` (N, 3) float32 [m], z = 0; ``particles.velocity``
  (N, 3) float32 [m/s];
- ``particles.orientation`` (N, 4) float32: the yaw psi as the unit quaternion
  (cos psi/2, 0, 0, sin psi/2) about z;
- ``particles.typeid``: 0 ``uav``, 1 ``frozen``;
- ``log['particles/uav_id']`` (N,) int64 and ``log['particles/subgroup']``
  (N,) int64, the level-1 subgroup (-1 for frozen UAVs).

Rows are UAVs in id order; after a fault removed UAVs, N shrinks.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from .io import file_mode
from .state import SwarmState

FILE_NAME = "trajectory.gsd"


def _gsd() -> Any:
    try:
        import gsd.hoomd
    except ImportError:
        raise ValueError("output.trajectory_every: needs the gsd package: "
                         "pip install 'taichi_swarm[trajectory]'") from None
    return gsd.hoomd


def require_gsd() -> None:
    """ValueError (one line) unless gsd can be imported."""
    _gsd()


class TrajectoryWriter:
    """Appends frames to a GSD file; ``keep_frames`` cuts a resumed file back first."""

    def __init__(self, path: Path, keep_frames: int | None = None):
        hoomd = _gsd()
        self.path = Path(path)
        if keep_frames is not None and self.path.is_file():
            with hoomd.open(self.path, mode="r") as old:
                have = len(old)
                if have > keep_frames:            # frames written after the checkpoint
                    tmp = self.path.with_name(f".{self.path.name}.tmp")
                    with hoomd.open(tmp, mode="w") as new:
                        for k in range(keep_frames):
                            new.append(old[k])
                    os.chmod(tmp, file_mode())
                    os.replace(tmp, self.path)
        new_file = not self.path.exists()
        self._f = hoomd.open(self.path, mode="a")
        if new_file:                  # gsd creates its files 0640, whatever the umask
            os.chmod(self.path, file_mode())
        self.frames = len(self._f)

    def append(self, state: SwarmState, subgroup: np.ndarray) -> None:
        """One frame of ``state`` (rows in id order) with each row's level-1 subgroup."""
        hoomd = _gsd()
        n = state.n
        fr = hoomd.Frame()
        fr.configuration.step = int(state.step)
        dim = state.x.shape[1]
        fr.configuration.dimensions = dim
        reach = float(np.abs(state.x).max()) if n else 1.0
        side = 2.0 * reach + 2.0
        fr.configuration.box = [side, side, side if dim == 3 else 0.0, 0.0, 0.0, 0.0]
        fr.particles.N = n
        fr.particles.types = ["uav", "frozen"]
        pos = np.zeros((n, 3), np.float32)
        pos[:, :dim] = state.x
        vel = np.zeros((n, 3), np.float32)
        vel[:, :dim] = state.v
        half = 0.5 * np.asarray(state.psi, np.float64)
        quat = np.zeros((n, 4), np.float32)
        quat[:, 0] = np.cos(half)
        quat[:, 3] = np.sin(half)
        frozen = np.zeros(n, bool) if state.frozen is None else np.asarray(state.frozen, bool)
        fr.particles.position = pos
        fr.particles.velocity = vel
        fr.particles.orientation = quat
        fr.particles.typeid = frozen.astype(np.uint32)
        ids = np.arange(n) if state.ids is None else state.ids
        fr.log["particles/uav_id"] = np.asarray(ids, np.int64)
        fr.log["particles/subgroup"] = np.asarray(subgroup, np.int64)
        self._f.append(fr)
        self._f.flush()
        self.frames += 1

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None


def read_trajectory(run_dir: str | Path) -> dict[str, Any]:
    """A run's ``trajectory.gsd`` as arrays, one entry per frame.

    Returns ``step`` (F,) int64 and lists (one array per frame, since N may
    change after faults) ``x`` (N, D) float32 [m], ``v`` (N, D) [m/s] (D = the file's
    dimensions, 2 or 3),
    ``psi`` (N,) [rad], ``uav_id`` (N,), ``subgroup`` (N,), ``frozen`` (N,) bool.
    """
    hoomd = _gsd()
    path = Path(run_dir) / FILE_NAME
    if not path.is_file():
        raise ValueError(f"trajectory: {run_dir} has no {FILE_NAME} "
                         "(run with output.trajectory_every > 0)")
    out: dict[str, Any] = {k: [] for k in ("x", "v", "psi", "uav_id", "subgroup", "frozen")}
    steps = []
    with hoomd.open(path, mode="r") as f:
        for fr in f:
            steps.append(int(fr.configuration.step))
            dim = int(fr.configuration.dimensions)
            out["x"].append(fr.particles.position[:, :dim].copy())
            out["v"].append(fr.particles.velocity[:, :dim].copy())
            q = fr.particles.orientation
            out["psi"].append(2.0 * np.arctan2(q[:, 3].astype(np.float64), q[:, 0]))
            out["uav_id"].append(np.asarray(fr.log["particles/uav_id"]))
            out["subgroup"].append(np.asarray(fr.log["particles/subgroup"]))
            out["frozen"].append(fr.particles.typeid == 1)
    out["step"] = np.asarray(steps, np.int64)
    return out
