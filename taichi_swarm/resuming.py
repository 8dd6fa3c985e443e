"""Resuming a run: reopen a stopped run directory and rebuild its engine from the checkpoint.

:func:`reopen` checks the directory (manifest, checkpoint, config, the arch and
thread count to resume on) and takes its lock; :func:`restore` rebuilds the
engine, the loop state and the logs as they were at the checkpoint (every CSV
cut back to its size then, so the rows after it are written again). The
runner (:meth:`runner.Runner.resume`) does the rest exactly as for a new run,
which is why a resumed run is byte-identical to an uninterrupted one.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .checkpoint import FILE_NAME as CHECKPOINT, file_digest, load_checkpoint
from .config import Config, load_config
from .io import read_json
from .metrics import PROXIMITY_COLUMNS, columns
from .phases import LoopState
from .rundir import RunLock
from .simulation import Engine
from .state import InitialState
from .topology import Topology


@dataclass
class Reopened:
    """A stopped run directory, checked and locked: its config, manifest and checkpoint,
    and the arch and thread count it resumes on."""

    run_dir: Path
    cfg: Config
    manifest: dict[str, Any]
    checkpoint: dict[str, Any]
    lock: RunLock
    arch: str
    threads: int
    config_sha: str


@dataclass
class Restored:
    """What :func:`restore` rebuilt: the engine and loop state at the checkpoint, the
    metrics header the run appends to, the layer graph the run started with, the wall
    time so far, whether yaws.csv exists and how many trajectory frames were written."""

    engine: Engine
    loop: LoopState
    header: list[str]
    n_layers0: int
    r_layer0: list[float]
    wall0: float
    with_yaws: bool
    trajectory_frames: int


def _int_or(value: Any, default: int) -> int:
    return value if isinstance(value, int) and not isinstance(value, bool) else default


def reopen(run_dir: str | Path, arch: str | None, threads: int | None) -> Reopened:
    """Check and lock a stopped run directory (same arch and threads as its manifest unless
    given); ValueError or ConfigError (one line) when it cannot be resumed."""
    run_dir = Path(run_dir)
    man_path, ck_path = run_dir / "manifest.json", run_dir / CHECKPOINT
    if not man_path.is_file():
        raise ValueError(f"resume: {run_dir} is not a run directory (no manifest.json)")
    lock = RunLock(run_dir, "resume", write_pid=False)     # (its pid once it resumes)
    try:
        man = read_json(man_path, "resume")
        if man.get("status") == "completed":
            raise ValueError(f"resume: {run_dir} is already completed")
        if man.get("status") == "diverged":     # its last checkpoint leads there again
            why = str(man.get("message") or "see its manifest.json").splitlines()[0]
            raise ValueError(f"resume: {run_dir} diverged ({why}); resumed, it would diverge "
                             "again the same way")
        if not ck_path.is_file():
            raise ValueError(f"resume: {run_dir} has no {CHECKPOINT} to resume from")
        # the state comes from the checkpoint: the init file need not exist any more
        cfg = load_config(run_dir / "config.toml", check_files=False)
        from .backend import ARCHES

        m_arch, m_threads = man.get("arch", "cpu"), man.get("threads", 0)
        if arch is None and (not isinstance(m_arch, str) or m_arch not in ARCHES):
            raise ValueError(f"resume: {man_path} is damaged (arch {m_arch!r})")
        if threads is None and _int_or(m_threads, -1) < 0:
            raise ValueError(f"resume: {man_path} is damaged (threads {m_threads!r}); "
                             "give --threads")
        if threads is None:         # the count the run had, where this machine allows it
            from .backend import thread_limit   # (the results do not depend on it)

            m_threads = min(int(m_threads), thread_limit())
        ck = load_checkpoint(ck_path, cfg, run_dir)
        frames_written = int(ck.get("trajectory_frames", 0))
        if frames_written and not (run_dir / "trajectory.gsd").is_file():
            raise ValueError(f"resume: {run_dir}: trajectory.gsd is missing (the run had "
                             f"written {frames_written} frames into it); put it back")
        if cfg.output.frame_every and not (run_dir / "frames").is_dir():
            raise ValueError(f"resume: {run_dir}: frames/ is missing (the run draws a frame "
                             f"every {cfg.output.frame_every} steps); put it back")
        lock.write_pid()
        return Reopened(run_dir, cfg, man, ck, lock, arch or m_arch,
                        threads if threads is not None else m_threads,
                        file_digest(run_dir / "config.toml"))
    except BaseException:
        lock.release()
        raise


def restore(r: Reopened) -> Restored:
    """Rebuild the engine and loop state at the checkpoint and cut the logs back to it."""
    cfg, run_dir, man, ck = r.cfg, r.run_dir, r.manifest, r.checkpoint
    n_layers0 = int(ck["n_layers_start"]) if "n_layers_start" in ck else \
        _int_or(man.get("n_layers"), -1)
    with open(run_dir / "metrics.csv", newline="") as fh:      # the header it appends to
        header = next(csv.reader(fh), [])
    want = columns(max(n_layers0, 0), cfg.realism.active)
    if n_layers0 >= 0 and header == [c for c in want if c not in PROXIMITY_COLUMNS]:
        raise ValueError(f"resume: {run_dir}: metrics.csv was written by an earlier version "
                         "(no proximity columns); resume it with that version, or run it again")
    if n_layers0 < 0 or header != want:
        raise ValueError(f"resume: {run_dir}: metrics.csv's header does not match the "
                         f"run's {n_layers0} layers (manifest.json edited?)")
    topo = Topology(order=ck["order"], child_ptr=tuple(ck["child_ptr"]), g=cfg.g)
    state = InitialState(ck["x"], ck["v"], ck["psi"], int(ck["step"]))
    eng = Engine(cfg, state, ids=ck["id"], topology=topo, frozen=ck["frozen"])
    try:
        if "controller_state" in ck:
            eng.controller.load_state_dict(json.loads(str(ck["controller_state"])))
        if "grid_folded_side" in ck:
            eng.fields.grid.fmeta[1] = float(ck["grid_folded_side"])
        eng.load_grid_state(ck)
        if eng.conditions is not None:
            if "realism_ring_x" not in ck:
                raise ValueError(f"resume: {run_dir / CHECKPOINT} holds no [realism] state")
            eng.conditions.load_state_arrays(ck)
    except BaseException:
        eng.release()                    # (a failed resume holds no fields)
        raise
    ls = LoopState.from_json(str(ck["loop"]))
    ls.resumed_at.append(int(ck["step"]))
    for name, size in json.loads(str(ck["log_sizes"])).items():   # rows after the
        p = run_dir / f"{name}.csv"                                 # checkpoint go
        if p.is_file():
            with open(p, "r+b") as fh:
                fh.truncate(size)
    wall0 = man.get("wall_time_s", 0.0)
    return Restored(eng, ls, header, n_layers0, cfg.layer_distances(n_layers0),
                    float(wall0) if isinstance(wall0, (int, float)) else 0.0,
                    (run_dir / "yaws.csv").is_file(), int(ck.get("trajectory_frames", 0)))
