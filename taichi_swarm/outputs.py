"""The run directory's contents while a run writes them (layout: the README).

:class:`RunOutputs` opens the CSV logs (``metrics.csv``; for small runs
``pairs.csv`` and ``yaws.csv``), the frame and trajectory writers, and writes
the state, topology and manifest files; :func:`load_run` reads a run back.
The directory itself (exclusive creation, the lock) is :mod:`.rundir`'s.
Every whole file is written atomically (:mod:`.io`); CSVs grow by whole rows.
"""

from __future__ import annotations

import functools
import json
import platform
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__
from .io import (CsvLog, finite_array, overwrite_in_place, read_csv, read_json, save_npz,
                 write_json)
from .metrics import layer_column, layer_of_column


def small_logs(cfg: Any) -> bool:
    """Whether a new run writes the per-pair and per-UAV logs (pairs.csv, yaws.csv):
    ``output.log_pairs`` yes, or auto and n <= 200."""
    lp = cfg.output.log_pairs
    return lp == "yes" or (lp == "auto" and cfg.n <= 200)


class RunOutputs:
    """The files of one run in ``out`` (None: a run without files; every method is then
    a no-op)."""

    def __init__(self, out: Path | None, cfg: Any):
        self.out, self.cfg = out, cfg
        self.logs: dict[str, CsvLog] = {}
        self.frames: Any = None
        self.trajectory: Any = None

    def open(self, engine: Any, columns: list[str], small: bool,
             trajectory_frames: int | None = None) -> None:
        """Open (or, resuming, append to) the logs and writers the config asks for.

        small: the per-pair and per-UAV logs (pairs.csv for a layer graph, yaws.csv);
        trajectory_frames: None for a new run, the frames written so far when resuming
        (then pairs.csv is appended to only if it exists)."""
        if self.out is None:
            return
        o = self.cfg.output
        if o.trajectory_every:
            from .trajectory import FILE_NAME, TrajectoryWriter

            self.trajectory = TrajectoryWriter(self.out / FILE_NAME, trajectory_frames)
        if o.frame_every:
            from .frames import FrameWriter

            self.frames = FrameWriter(self.out, o.frame_size, o.frame_color_level,
                                      self.cfg.obstacles.discs, view=o.frame_view,
                                      color=o.frame_color, spheres=self.cfg.obstacles.spheres,
                                      floor_z=(self.cfg.obstacles.floor_z
                                               if self.cfg.obstacles.floor else None))
        self.logs["metrics"] = CsvLog(self.out / "metrics.csv", columns)
        if small:
            resuming = trajectory_frames is not None
            if hasattr(engine.controller, "pair_names") and (
                    not resuming or (self.out / "pairs.csv").is_file()):
                self.logs["pairs"] = CsvLog(self.out / "pairs.csv",
                                            ["step"] + engine.controller.pair_names())
            self.logs["yaws"] = CsvLog(self.out / "yaws.csv",
                                       ["step"] + [f"yaw_{i}" for i in range(self.cfg.n)])

    def stop_pairs(self) -> None:
        """The sibling pairs changed (a fault): pairs.csv ends here."""
        if "pairs" in self.logs:
            self.logs.pop("pairs").close()

    def write_row(self, row: dict[str, Any], engine: Any) -> None:
        """One logged step: the metrics row (exactly the declared columns), the sibling
        distances and the yaws by UAV id."""
        k = int(row["step"])
        if "metrics" in self.logs:
            lg = self.logs["metrics"]
            # a fault can leave fewer layers than the header's: those columns are empty
            gone = {c: "" for c in lg.columns if c not in row and layer_of_column(c)
                    and layer_of_column(c)[1] > engine.L}
            lg.write({**row, **gone})
        if "pairs" in self.logs:
            self.logs["pairs"].write_numbers(
                [k], engine.controller.pair_distances(engine.slot_positions()), missing="nan")
        if "yaws" in self.logs:
            psi = np.full(self.cfg.n, np.nan)
            psi[engine.ids] = engine.state_array("psi")
            self.logs["yaws"].write_numbers([k], psi)       # a removed UAV's cell: empty

    def write_step(self, engine: Any, phase: str, k: int, final: bool,
                   state_by_id: Any) -> str | None:
        """The frame (``frames/frame_<step>.png``) and trajectory frame of step k when due (every
        ``frame_every`` / ``trajectory_every`` steps, and the final step); state_by_id()
        gives the trajectory's state in UAV-id order. Only a finite state is drawn or
        written: else nothing is, and the finding is returned (the run has diverged)."""
        o = self.cfg.output
        frame = self.frames is not None and (k % o.frame_every == 0 or final)
        traj = self.trajectory is not None and (k % o.trajectory_every == 0 or final)
        if frame or traj:
            nonfinite = engine.guard()[1]
            if nonfinite:
                return f"{nonfinite} UAVs with non-finite state"
        if frame:
            self.frames.write(engine, phase, k * self.cfg.model.dt)
        if traj:
            self.trajectory.append(state_by_id(), engine.group_by_row())
        return None

    def flush(self) -> None:
        for lg in self.logs.values():
            lg.flush()

    def log_sizes(self) -> dict[str, int]:
        return {k: lg.size() for k, lg in self.logs.items()}

    def close(self) -> str:
        """Close every log and writer; the first error as one line ('' if none)."""
        err = ""
        for obj in list(self.logs.values()) + ([self.trajectory] if self.trajectory else []):
            try:
                obj.close()
            except OSError as exc:
                err = err or one_line(exc)
        return err

    def finish(self, engine: Any, status: str, message: str, close_err: str,
               manifest: Any, state: Any = None) -> tuple[str, str]:
        """Finish the run's files after :meth:`close` (``close_err``: what it reported):
        the final state of a completed or stopped run (``state``: the engine's, already
        read back, or None to read it); the final manifest,
        ``manifest(status, message)``. An interrupted run with no checkpoint to resume
        from becomes 'failed'. Returns the (status, message) the manifest records."""
        err = close_err
        if err:
            status, message = "failed", err
        if self.out is None:
            return status, message
        from .checkpoint import FILE_NAME as CHECKPOINT

        if status == "interrupted" and not (self.out / CHECKPOINT).is_file():
            status = "failed"                 # nothing to resume from: say so
            message += "; no checkpoint was written before it (start the run again)"
        if status in ("completed", "stopped"):
            try:
                self.save_state("state_final.npz", engine, state)
            except (OSError, FloatingPointError) as exc:
                status, message = "failed", one_line(exc)
        err = self.write_manifest(manifest(status, message))
        if err:
            status, message = "failed", f"{message}; {err}"
        return status, message

    # -- whole files ----------------------------------------------------------
    def save_state(self, name: str, engine: Any, state: Any = None) -> None:
        """A state file of ``state`` (None: the engine's, read back), only of a finite state
        (a diverged state is never written)."""
        if self.out is None:
            return
        # the engine's state is read back and written one array at a time (peak memory)
        get = engine.state_array if state is None else functools.partial(getattr, state)
        arrays = {k: finite_array(name, functools.partial(get, k)) for k in ("x", "v", "psi")}
        step = engine.step_count if state is None else state.step
        save_npz(self.out / name, **arrays, step=np.int64(step), id=engine.ids,
                 frozen=engine.frozen)

    def save_topology(self, engine: Any) -> None:
        """topology.npz: the layer graph in force, by UAV id (none for a flat controller)."""
        if self.out is None or engine.topology is None:
            return
        d = engine.topology.to_npz_dict()
        active_ids = engine.ids[~engine.frozen]
        d["order"] = active_ids[d["order"]]             # slot -> UAV id
        if "parent_1" in d:                             # by UAV id, -1 for removed/frozen
            p1 = np.full(self.cfg.n, -1, np.int64)
            p1[active_ids] = d["parent_1"]
            d["parent_1"] = p1
        save_npz(self.out / "topology.npz", **d)

    def write_manifest(self, man: dict[str, Any]) -> str:
        """manifest.json; when the disk is full, a short one written in place. Returns
        '' or what went wrong (one line)."""
        if self.out is None:
            return ""
        try:
            write_json(self.out / "manifest.json", man)
            return ""
        except OSError as exc:
            msg = f"manifest.json cut short ({one_line(exc)})"
            try:
                overwrite_in_place(self.out / "manifest.json", json.dumps(
                    {"package": "taichi_swarm", "status": "failed",
                     "message": (man.get("message", "") + "; " + msg)[:300],
                     "steps": man.get("steps")}))
            except OSError:
                msg += "; manifest.json could not be written at all"
            return msg


class PhaseBar:
    """A tqdm progress bar whose total is the end of the phase now running.

    progress: None (shown on a terminal only) or True (always)."""

    def __init__(self, n: int, phase: str, total: int, initial: int, progress: bool | None):
        from tqdm import tqdm

        self.n = n
        self.bar = tqdm(total=total, unit="step", disable=None if progress is None else False,
                        desc=f"n={n} {phase}", leave=False, initial=initial)

    def enter(self, phase: str, total: int) -> None:
        self.bar.total = total
        self.bar.set_description(f"n={self.n} {phase}", refresh=False)
        self.bar.refresh()

    def row(self, phase: str, row: dict[str, Any], n: int) -> None:
        rate = (self.bar.format_dict.get("rate") or 0.0) * n
        self.bar.set_postfix_str(f"{phase} err1={row.get(layer_column('max', 1)) or 0:.3g} "
                                 f"spread={row['yaw_spread_deg']:.3g}deg "
                                 f"{rate:.3g} UAV-steps/s", refresh=False)

    def update(self, k: int) -> None:
        self.bar.update(k)

    def close(self) -> None:
        self.bar.close()


def manifest_base(cfg: Any, backend: Any, arch: str, start_iso: str, status: str,
                  config_sha: str, describe: dict[str, Any]) -> dict[str, Any]:
    """The manifest's fixed fields: versions, backend, run, provenance."""
    import taichi as ti

    man = {
        "package": "taichi_swarm", "version": __version__,
        "taichi": ".".join(map(str, ti.__version__)), "python": platform.python_version(),
        "numpy": np.__version__, "arch": arch, "threads": backend.threads,
        "precision": cfg.precision, "seed": cfg.seed, "n": cfg.n,
    }
    man.update(describe)
    man.update({"host": platform.node(), "start": start_iso, "status": status,
                "config_sha256": config_sha, "source_revision": source_revision()})
    return man


def one_line(exc: BaseException) -> str:
    """An exception as one line: its type and the first line of its message."""
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


@functools.lru_cache(maxsize=1)
def source_revision() -> str | None:
    """The git revision of the code when it runs from a git checkout (``+dirty`` when
    tracked files differ from it), else None."""
    import subprocess

    root = Path(__file__).resolve().parent.parent
    if not (root / ".git").exists():
        return None
    try:
        rev = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain",
                                "--untracked-files=no"], capture_output=True, text=True,
                               timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return (rev + ("+dirty" if dirty else "")) if rev else None


def load_run(run_dir: str | Path) -> dict[str, Any]:
    """A run directory: manifest, metrics columns, and the small-run logs if present."""
    run_dir = Path(run_dir)
    man_path = run_dir / "manifest.json"
    if not man_path.is_file():
        raise ValueError(f"run: {run_dir} is not a run directory (no manifest.json)")
    out: dict[str, Any] = {"manifest": read_json(man_path, "run"),
                           "metrics": read_csv(run_dir / "metrics.csv")}
    for name in ("pairs", "yaws"):
        p = run_dir / f"{name}.csv"
        if p.is_file():
            out[name] = read_csv(p)
    return out
