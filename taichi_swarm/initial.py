"""A run's start: the initial state from the config, the checks before it, the memory it
will need and the facts about it that the manifest records."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from . import rng
from .config import Config, ConfigError
from .io import load_state
from .state import InitialState


def initial_state(cfg: Config) -> InitialState:
    """The run's start: the ``init`` file, or a seeded scatter over [0, side]^2.

    side = ``cfg.scatter_side`` (the paper's density unless ``side`` or
    ``density`` is set). Uniform scatter (the paper's): x uniform over the
    square. With ``init_min_separation = s > 0``: a jittered lattice, the
    square cut into m x m cells (m = ceil(sqrt(n)), side a), n of them chosen
    at random, each UAV uniform in the central (a - s) x (a - s) part of its
    cell, so no two UAVs are closer than s. v = 0, psi uniform on (-pi, pi].
    Every draw is the counter-based hash of (seed, stream, index).
    """
    if cfg.init:
        from .config import MAX_COORD

        st = load_state(cfg.init, cfg.n, max_abs=MAX_COORD)
        for k, (cx, cy, rad) in enumerate(cfg.obstacles.discs):
            inside = np.nonzero(np.hypot(st.x[:, 0] - cx, st.x[:, 1] - cy) < rad)[0]
            if inside.size:
                i0 = int(inside[0])
                raise ConfigError(f"init: UAV {i0} at ({st.x[i0, 0]:.4g}, {st.x[i0, 1]:.4g}) "
                                  f"starts inside obstacles.discs[{k}] ({inside.size} UAVs do)")
        return st
    i = np.arange(cfg.n, dtype=np.int64)
    side = cfg.scatter_side
    ux = rng.uniform(cfg.seed, rng.STREAM_X, i)
    uy = rng.uniform(cfg.seed, rng.STREAM_Y, i)
    s = cfg.init_min_separation
    if s > 0:
        m = math.ceil(math.sqrt(cfg.n))
        a = side / m
        cells = np.argsort(rng.hash64(cfg.seed, rng.STREAM_CELL, np.arange(m * m)),
                           kind="stable")[: cfg.n]
        col, row = cells % m, cells // m
        x = np.stack([(col + 0.5) * a + (ux - 0.5) * (a - s),
                      (row + 0.5) * a + (uy - 0.5) * (a - s)], axis=1)
    else:
        x = np.stack([ux, uy], axis=1) * side
    psi = np.pi - 2 * np.pi * rng.uniform(cfg.seed, rng.STREAM_YAW, i)
    return InitialState(x, np.zeros_like(x), psi, 0)


def starting_state(cfg: Config, given: InitialState | None = None) -> InitialState:
    """The state a new run starts from (``given``, or :func:`initial_state`), after the
    checks that must fail before any file exists: memory, the trajectory writer's
    library; a start far from the origin in float32 warns about the precision lost."""
    check_memory(cfg.n, cfg.precision,
                 cfg.realism.bytes_per_slot(cfg.model.dt) if cfg.realism.active else 0)
    if cfg.output.trajectory_every:
        from .trajectory import require_gsd

        require_gsd()
    state0 = given if given is not None else initial_state(cfg)
    if (cfg.init or given is not None) and cfg.precision == "f32":
        import warnings

        from .config import precision_warnings

        for w in precision_warnings(float(np.abs(state0.x).max()), cfg.model.r0):
            warnings.warn(w, RuntimeWarning, stacklevel=3)
    return state0


def check_memory(n: int, precision: str, extra_per_slot: int = 0) -> None:
    """ConfigError (naming n) when the fields for n UAVs cannot fit in the memory
    this process may use (available memory, and the address-space limit if set).

    The fields are allocated for the capacity class of n (the next power of two),
    about BYTES_PER_SLOT + extra_per_slot bytes per slot in float32 (twice that in
    float64; extra: the [realism] state, ``RealismConfig.bytes_per_slot``).
    """
    import resource

    cap = 1 << max(int(n - 1).bit_length(), 10)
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


#: memory model of check_memory (measured: 430 MB at 10^6 and 3.8 GB at 10^7 UAVs, float32)
BASE_BYTES = 150 * 2**20
BYTES_PER_SLOT = 260
TAICHI_RESERVE_BYTES = 2**30


def start_facts(cfg: Config, row: dict[str, Any], x: np.ndarray, given: bool) -> dict[str, Any]:
    """The initial configuration, from the first logged row (step 0): the kind of start,
    its side or extent, density, minimum distance and near misses; x (n, 2) [m] the start
    positions; given: the state came from the API's arrays."""
    facts: dict[str, Any] = {"step": int(row["step"])}
    if cfg.init or given:
        w, h = np.ptp(x[:, 0]), np.ptp(x[:, 1])
        facts.update(kind="init file" if cfg.init and not given else "arrays",
                     init=cfg.init if not given else "",
                     extent_m=[float(w), float(h)],
                     density_per_m2=float(cfg.n / (w * h)) if w * h > 0 else None)
    else:
        facts.update(kind="lattice" if cfg.init_min_separation else "uniform",
                     side_m=cfg.scatter_side, density_per_m2=cfg.scatter_density)
        if cfg.init_min_separation:
            facts["min_separation_m"] = cfg.init_min_separation
    facts["min_dist_m"] = row["min_dist"]          # capped at r_1
    facts["near_miss"] = int(row["near_miss"])
    return facts
