"""Checkpoints: ``checkpoint.npz``, from which a run resumes bit for bit.

A checkpoint holds the state by row (x, v, psi, UAV ids, frozen flags), the
layer graph in force, the loop state (:class:`phases.LoopState`), the byte
size of every CSV log at that moment (resume cuts them back to it) and the
sha256 of the run's ``config.toml``. :func:`write_checkpoint` writes one
only of a good state (the caller runs the divergence guard first);
:func:`load_checkpoint` checks every array and count before anything is
touched.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from .config import Config, config_to_toml
from .io import save_npz
from .phases import LoopState
from .topology import Topology

CHECKPOINT_VERSION = 2
FILE_NAME = "checkpoint.npz"


def config_digest(cfg: Config) -> str:
    """sha256 of the resolved config as config.toml holds it (ties a checkpoint to its run)."""
    return hashlib.sha256(config_to_toml(cfg).encode()).hexdigest()


def file_digest(path: Path) -> str:
    """sha256 of a file's bytes: a run's config.toml, as its checkpoints record it (the
    file, not its re-serialisation, so a newer version that adds config fields still
    recognises the run)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def guard_finding(engine: Any, guard_speed: float) -> str | None:
    """The divergence guard: what is wrong with the engine's state (non-finite values, a
    speed over ``guard_speed`` [m/s]), or None. A checkpoint is written only of a state
    it passes."""
    vmax, nonfinite = engine.guard()
    if nonfinite or vmax > guard_speed:
        return (f"{nonfinite} UAVs with non-finite state" if nonfinite
                else f"max speed {vmax:.3g} m/s > output.guard_speed")
    return None


def write_checkpoint(path: Path, engine: Any, ls: LoopState, config_sha: str,
                     log_sizes: dict[str, int], trajectory_frames: int,
                     n_layers_start: int) -> None:
    """Write ``path`` (atomically) from the engine's current state."""
    cfg = engine.cfg
    st = engine.state()
    topo = engine.topology
    arrays: dict[str, Any] = {
        "version": np.int64(CHECKPOINT_VERSION), "n_uavs": np.int64(cfg.n),
        "config_sha256": np.asarray(config_sha),
        "seed": np.int64(cfg.seed), "x": st.x, "v": st.v, "psi": st.psi,
        "step": np.int64(st.step), "id": engine.ids, "frozen": engine.frozen,
        "order": topo.order, "n_levels": np.int64(topo.n_layers),
        "loop": np.asarray(ls.to_json()),
        "log_sizes": np.asarray(json.dumps(log_sizes)),
        "trajectory_frames": np.int64(trajectory_frames),
        "n_layers_start": np.int64(n_layers_start),
        "controller_state": np.asarray(json.dumps(engine.controller.state_dict())),
    }
    for m, cp in enumerate(topo.child_ptr, start=1):
        arrays[f"child_ptr_{m}"] = cp
    # the folded grid's cell side follows the last build: the next build's side (speed, and
    # which groups take the one-walk path)
    arrays["grid_folded_side"] = np.float64(engine.fields.grid.fmeta[1])
    arrays.update(engine.grid_state())          # a kept grid: resumed, it is kept alike
    if engine.conditions is not None:           # [realism]: noise, rings, gusts
        arrays.update(engine.conditions.state_arrays())
    save_npz(path, **arrays)


def load_checkpoint(path: Path, cfg: Config, run_dir: Path | None = None) -> dict[str, Any]:
    """Read and check a checkpoint; ValueError (one line) if corrupt or not this run's.

    Every array and count is checked before anything is touched: shapes, finite
    x, v and psi, UAV ids, the step, the loop state and the log sizes (each at
    most the size of the CSV it will truncate and append to). The result's
    ``child_ptr`` is the list of the graph's levels, ``frozen`` a bool array."""
    try:
        return _read_checkpoint(path, cfg, run_dir)
    except ValueError as exc:
        if str(exc).startswith("resume:"):
            raise
        raise ValueError(f"resume: {path} is damaged ({type(exc).__name__}: {exc})"
                         .splitlines()[0]) from None
    except Exception as exc:   # a damaged file: missing arrays, wrong types or shapes
        raise ValueError(f"resume: {path} is damaged ({type(exc).__name__}: {exc})"
                         .splitlines()[0]) from None


def _read_checkpoint(path: Path, cfg: Config, run_dir: Path | None) -> dict[str, Any]:
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except Exception as exc:
        raise ValueError(f"resume: {path} is not a readable checkpoint ({type(exc).__name__})") from None
    need = ("version", "n_uavs", "seed", "config_sha256", "x", "v", "psi", "step", "id",
            "frozen", "order", "n_levels", "loop", "log_sizes")
    missing = [k for k in need if k not in d]
    if missing:
        raise ValueError(f"resume: {path} is missing {', '.join(missing)}")
    if int(d["version"]) != CHECKPOINT_VERSION:
        raise ValueError(f"resume: {path} has checkpoint version {int(d['version'])}, "
                         f"this taichi_swarm reads {CHECKPOINT_VERSION}")
    if int(d["n_uavs"]) != cfg.n or int(d["seed"]) != cfg.seed:
        raise ValueError(f"resume: {path} belongs to a run with n={int(d['n_uavs'])}, "
                         f"seed={int(d['seed'])}, not this config's n={cfg.n}, seed={cfg.seed}")
    cfg_file = path.parent / "config.toml"
    if str(d["config_sha256"]) != file_digest(cfg_file):
        raise ValueError(f"resume: {path} was written by a run with another config "
                         f"than {path.parent / 'config.toml'} (the file's bytes differ from "
                         "the run's: edited since, even by a comment?)")
    n = d["x"].shape[0] if d["x"].ndim == 2 else -1
    if n < 1 or n > cfg.n or d["x"].shape != (n, cfg.dim) or d["v"].shape != (n, cfg.dim) \
            or d["psi"].shape != (n,) or d["id"].shape != (n,) or d["frozen"].shape != (n,):
        raise ValueError(f"resume: {path} has inconsistent array shapes")
    for name in ("x", "v", "psi"):
        if not np.issubdtype(d[name].dtype, np.floating) or not np.all(np.isfinite(d[name])):
            raise ValueError(f"resume: {path} holds a non-finite or non-numeric {name}")
    ids = d["id"]
    if (not np.issubdtype(ids.dtype, np.integer) or ids.min() < 0 or ids.max() >= cfg.n
            or np.unique(ids).size != n):
        raise ValueError(f"resume: {path} holds invalid UAV ids")
    step = int(d["step"])
    if not 0 <= step <= cfg.max_total_steps:
        raise ValueError(f"resume: {path} holds step {step}, outside this run's "
                         f"[0, {cfg.max_total_steps}]")
    loop = LoopState.from_json(str(d["loop"]))   # parses, or raises
    bad = loop.problem(step, max(1, cfg.n_layers, int(d["n_levels"])), len(cfg.faults))
    if bad:
        raise ValueError(f"resume: {path} holds a damaged loop state ({bad})")
    _check_log_sizes(path, d, run_dir)
    if "controller_state" in d:
        state = json.loads(str(d["controller_state"]))
        if not isinstance(state, dict) or not all(
                isinstance(v, list) and len(v) == cfg.dim
                and all(isinstance(c, float) and np.isfinite(c) for c in v)
                for v in state.values()) or (cfg.controller == "olfati_saber"
                                             and set(state) != {"q_r", "p_r"}):
            raise ValueError(f"resume: {path} holds an invalid controller state")
    if any(k in d for k in ("grid_key", "grid_meta", "grid_fmeta")):   # a kept grid
        from taichi_swarm.kernels.grid import kept_grid_problem
        from taichi_swarm.kernels.limits import capacity_for

        n_now = d["x"].shape[0]
        problem = kept_grid_problem(d, n_now, cfg.dim, capacity_for(n_now), 0.0)
        if problem is not None:
            raise ValueError(f"resume: {path} holds an invalid kept grid ({problem})")
    d["child_ptr"] = [d[f"child_ptr_{m}"] for m in range(1, int(d["n_levels"]) + 1)]
    topo = Topology(order=d["order"], child_ptr=tuple(d["child_ptr"]), g=cfg.g)
    try:
        topo.check()
    except AssertionError as exc:
        raise ValueError(f"resume: {path} holds an invalid topology ({exc})") from None
    if topo.n != int((~d["frozen"].astype(bool)).sum()):
        raise ValueError(f"resume: {path}: topology and active UAVs disagree")
    d["frozen"] = d["frozen"].astype(bool)
    return d


def _check_log_sizes(path: Path, d: dict[str, Any], run_dir: Path | None) -> None:
    sizes = json.loads(str(d["log_sizes"]))
    if not isinstance(sizes, dict):
        raise ValueError(f"resume: {path} holds invalid log sizes")
    for name, size in sizes.items():
        if name not in ("metrics", "pairs", "yaws") or not isinstance(size, int) or size < 0:
            raise ValueError(f"resume: {path} holds an invalid log size {name!r}: {size!r}")
        if run_dir is not None:
            csv_path = run_dir / f"{name}.csv"
            have = csv_path.stat().st_size if csv_path.is_file() else -1
            if size > have:
                raise ValueError(f"resume: {path} says {name}.csv had {size} bytes, "
                                 f"the file has {max(have, 0)}")
            with open(csv_path, "rb") as fh:
                head = fh.readline()
                fh.seek(max(size - 1, 0))
                last = fh.read(1)
            if size < len(head) or last != b"\n":
                raise ValueError(f"resume: {path} says {name}.csv had {size} bytes, which is "
                                 "not the end of a whole row after the header")
