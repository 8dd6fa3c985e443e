"""A run's start: the initial state from the config, the checks before it, the memory it
will need and the facts about it that the manifest records."""

from __future__ import annotations

from typing import Any

import numpy as np

from . import rng
from .config import Config, ConfigError
from .io import load_state
from .state import InitialState


def initial_state(cfg: Config) -> InitialState:
    """The run's start: the ``init`` file, or a seeded scatter over [0, side]^2 (in 3-D
    the box [0, side]^2 x [altitude, altitude + height]).

    side = ``cfg.scatter_side`` (the paper's density unless ``side`` or
    ``density`` is set; in 3-D the same spacing, a cube unless ``height`` is set).
    Uniform scatter (the paper's): x uniform over the square (box). With
    ``init_min_separation = s > 0``: a jittered lattice, the square cut into m x m
    cells (m = ceil(sqrt(n)), side a; in 3-D the box into ``cfg.lattice_points``
    cells), n of them chosen at random, each UAV uniform in the central part of its
    cell, a - s wide per axis, so no two UAVs are closer than s. v = 0, psi uniform on
    (-pi, pi]. Every draw is the counter-based hash of (seed, stream, index).
    """
    if cfg.init:
        from .config import MAX_COORD

        st = load_state(cfg.init, cfg.n, max_abs=MAX_COORD, dim=cfg.dim)
        check_outside_obstacles(cfg, st.x)
        return st
    i = np.arange(cfg.n, dtype=np.int64)
    side = cfg.scatter_side
    u = [rng.uniform(cfg.seed, rng.STREAM_X, i), rng.uniform(cfg.seed, rng.STREAM_Y, i)]
    ext = [side, side]
    if cfg.dim == 3:
        u.append(rng.uniform(cfg.seed, rng.STREAM_Z, i))
        ext.append(cfg.scatter_height)
    s = cfg.init_min_separation
    if s > 0:
        pts = cfg.lattice_points
        total = int(np.prod(pts))
        cells = np.argsort(rng.hash64(cfg.seed, rng.STREAM_CELL, np.arange(total)),
                           kind="stable")[: cfg.n]
        idx = [cells % pts[0], (cells // pts[0]) % pts[1]]       # (col, row[, layer])
        if cfg.dim == 3:
            idx.append(cells // (pts[0] * pts[1]))
        cols = []
        for d in range(cfg.dim):
            a = ext[d] / pts[d]
            cols.append((idx[d] + 0.5) * a + (u[d] - 0.5) * (a - s))
        x = np.stack(cols, axis=1)
    elif cfg.dim == 2:
        x = np.stack(u, axis=1) * side
    else:
        x = np.stack(u, axis=1) * np.asarray(ext)
    if cfg.dim == 3:
        x[:, 2] += cfg.altitude
    psi = np.pi - 2 * np.pi * rng.uniform(cfg.seed, rng.STREAM_YAW, i)
    return InitialState(x, np.zeros_like(x), psi, 0)


def check_outside_obstacles(cfg: Config, x: np.ndarray, what: str = "init",
                            ids: np.ndarray | None = None) -> None:
    """ConfigError naming the obstacle when a UAV of the start ``x`` (n, dim) lies inside a
    disc (a vertical cylinder in 3-D), a sphere, or below the floor (``what``: the input
    named in the message; ``ids``: the UAV ids of x's rows, default 0..n-1)."""
    def fail(inside: np.ndarray, obstacle: str) -> None:
        i0 = int(inside[0])
        at = ", ".join(f"{c:.4g}" for c in x[i0])
        uav = int(ids[i0]) if ids is not None else i0
        raise ConfigError(f"{what}: UAV {uav} at ({at}) {'starts' if what == 'init' else 'is'} "
                          f"inside {obstacle} ({inside.size} UAVs {'do' if what == 'init' else 'are'})")

    for k, (cx, cy, rad) in enumerate(cfg.obstacles.discs):
        inside = np.nonzero(np.hypot(x[:, 0] - cx, x[:, 1] - cy) < rad)[0]
        if inside.size:
            fail(inside, f"obstacles.discs[{k}]")
    for k, (cx, cy, cz, rad) in enumerate(cfg.obstacles.spheres):
        inside = np.nonzero(np.linalg.norm(x - np.array([cx, cy, cz]), axis=1) < rad)[0]
        if inside.size:
            fail(inside, f"obstacles.spheres[{k}]")
    if cfg.obstacles.floor:
        below = np.nonzero(x[:, 2] < cfg.obstacles.floor_z)[0]
        if below.size:
            fail(below, f"the floor (below obstacles.floor_z = {cfg.obstacles.floor_z:g} m)")


def starting_state(cfg: Config, given: InitialState | None = None) -> InitialState:
    """The state a new run starts from (``given``, or :func:`initial_state`), after the
    checks that must fail before any file exists: memory, the trajectory writer's
    library; a start far from the origin in float32 warns about the precision lost."""
    check_run_memory(cfg)
    if cfg.output.trajectory_every:
        from .trajectory import require_gsd

        require_gsd()
    if given is not None:
        check_outside_obstacles(cfg, given.x)         # as of an init file
    state0 = given if given is not None else initial_state(cfg)
    if (cfg.init or given is not None) and cfg.precision == "f32":
        import warnings

        from .config import precision_warnings

        for w in precision_warnings(float(np.abs(state0.x).max()), cfg.model.r0):
            warnings.warn(w, RuntimeWarning, stacklevel=3)
    return state0


def check_run_memory(cfg: Config) -> None:
    """:func:`check_memory` for a run of ``cfg`` (its precision, 3-D and [realism] state)."""
    check_memory(cfg.n, cfg.precision,
                 (cfg.realism.bytes_per_slot(cfg.model.dt) if cfg.realism.active else 0)
                 + (DIM3_BYTES_PER_SLOT if cfg.dim == 3 else 0))


def check_memory(n: int, precision: str, extra_per_slot: int = 0) -> None:
    """ConfigError (naming n) when the fields for n UAVs cannot fit in the memory
    this process may use (available memory, and the address-space limit if set).

    The fields are allocated for the capacity class of n
    (:func:`taichi_swarm.kernels.limits.capacity_for`), about BYTES_PER_SLOT +
    extra_per_slot bytes per slot in float32 (twice that in float64; extra: the
    [realism] state, ``RealismConfig.bytes_per_slot``).
    """
    import resource

    from .kernels.limits import capacity_for

    cap = capacity_for(n)
    need = BASE_BYTES + cap * (BYTES_PER_SLOT + extra_per_slot) * (2 if precision == "f64" else 1)
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft != resource.RLIM_INFINITY:
        need += TAICHI_RESERVE_BYTES          # address space Taichi's CPU backend reserves
    have = []
    try:
        with open("/proc/meminfo") as fh:
            info = dict(line.split(":", 1) for line in fh)
        have.append(int(info["MemAvailable"].split()[0]) * 1024)
    except (OSError, KeyError, ValueError):
        pass
    if soft != resource.RLIM_INFINITY:
        have.append(soft)
    if have and need > min(have):
        raise ConfigError(f"n: {n} UAVs need about {need / 2**30:.2g} GiB of memory, "
                          f"{min(have) / 2**30:.2g} GiB are available")


#: memory model of check_memory: 410 MB at 10^6 and 2.9 GB at 10^7 UAVs in float32 (peak RSS
#: measured by experiments/benchmark.py, N0 = 2: 460 MB, a first compile included, and 2.45 GB)
BASE_BYTES = 150 * 2**20
BYTES_PER_SLOT = 260
TAICHI_RESERVE_BYTES = 2**30
DIM3_BYTES_PER_SLOT = 24      # the third component of x, v, f and of the nodes' X, F, Facc


def start_facts(cfg: Config, row: dict[str, Any], x: np.ndarray, given: bool) -> dict[str, Any]:
    """The initial configuration, from the first logged row (step 0): the kind of start,
    its side or extent, density, minimum distance and near misses; x (n, dim) [m] the start
    positions; given: the state came from the API's arrays. The density is per m^2 in
    2-D and per m^3 in 3-D (``density_per_m3``)."""
    facts: dict[str, Any] = {"step": int(row["step"])}
    unit = "density_per_m2" if cfg.dim == 2 else "density_per_m3"
    if cfg.init or given:
        ext = np.ptp(x, axis=0)
        vol = float(np.prod(ext))
        facts.update(kind="init file" if cfg.init and not given else "arrays",
                     init=cfg.init if not given else "",
                     extent_m=[float(e) for e in ext])
        facts[unit] = float(cfg.n / vol) if vol > 0 else None
    else:
        facts.update(kind="lattice" if cfg.init_min_separation else "uniform",
                     side_m=cfg.scatter_side)
        if cfg.dim == 3:
            facts.update(height_m=cfg.scatter_height, altitude_m=cfg.altitude)
        facts[unit] = cfg.scatter_density
        if cfg.init_min_separation:
            facts["min_separation_m"] = cfg.init_min_separation
    facts["min_dist_m"] = row["min_dist"]          # capped at r_1
    facts["near_miss"] = int(row["near_miss"])
    return facts
