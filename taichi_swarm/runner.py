"""The runner: one run from its config to its result, composed of the pieces.

``run(cfg)`` is the Python API behind ``taichi-swarm run``: it initialises
the backend, builds the swarm (:class:`simulation.Engine`), drives it through
the phases (:mod:`.phases`), applies faults (:mod:`.faults`), logs rows
(:class:`metrics.MetricsRecorder`, :class:`outputs.RunOutputs`), checkpoints
(:mod:`.checkpoint`) and returns a :class:`RunResult`. With ``out_dir`` it
writes the run directory (layout: the README); ``resume(run_dir)`` continues
an interrupted run from its checkpoint, bit for bit.
"""

from __future__ import annotations

import csv
import json
import math
import signal
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .backend import init_backend
from .checkpoint import FILE_NAME as CHECKPOINT, config_digest, file_digest, load_checkpoint, \
    write_checkpoint
from .config import Config, ConfigError, config_to_toml, load_config
from .faults import apply_fault, plan_faults, track_recovery
from .initial import check_memory, initial_state, start_facts
from .io import atomic_write_text, read_json, write_json
from .metrics import PROXIMITY_COLUMNS, columns
from .outputs import PhaseBar, RunOutputs, load_run, manifest_base, one_line
from .phases import LoopState, PhaseMachine
from .rundir import RunLock, abandon, claim_run_dir
from .signals import install_signal_handlers, restore_signal_handlers
from .simulation import Engine
from .state import InitialState, SwarmState
from .topology import Topology

EXIT_OK, EXIT_FAILED, EXIT_INPUT, EXIT_DIVERGED, EXIT_INTERRUPTED = 0, 1, 2, 3, 130

__all__ = ["RunResult", "Runner", "run", "resume", "load_run", "initial_state", "plan_faults"]


@dataclass
class RunResult:
    """What a run returns: status, metrics columns, final state, summary, run dir."""

    status: str
    metrics: dict[str, np.ndarray]
    final_state: InitialState
    summary: dict[str, Any]
    run_dir: Path | None = None
    message: str = ""
    ids: np.ndarray | None = None
    traceback: str = ""
    """for status 'failed': the traceback of what failed"""


class Runner:
    """Runs one simulation through its phases; see :func:`run` and :func:`resume`.

    The steppable API (:class:`api.Simulation`) calls :meth:`setup`, then
    :meth:`drive` as often as it likes, then :meth:`finish`.
    """

    def __init__(self, cfg: Config, out_dir: Path | None, arch: str = "cpu", threads: int = 0,
                 progress: bool | None = None, debug: bool = False,
                 provenance: dict[str, Any] | None = None,
                 given_state: SwarmState | None = None):
        self.cfg, self.out = cfg, (Path(out_dir) if out_dir is not None else None)
        self.arch, self.threads, self.debug, self.progress = arch, threads, debug, progress
        self.provenance = dict(provenance or {})
        self.given_state = given_state
        self.outputs = RunOutputs(self.out, cfg)
        self.config_sha = config_digest(cfg)
        self.lock: RunLock | None = None
        self.stop_signal: str | None = None
        self.callback_error: BaseException | None = None
        self.status, self.message, self.traceback = "new", "", ""
        self.rows: list[dict[str, Any]] = []
        self.last_row: dict[str, Any] | None = None
        self.engine: Engine | None = None
        self.machine: PhaseMachine | None = None
        self.fault_plan: list[np.ndarray] = []
        self.n_layers0, self.r_layer0, self.start_iso = 0, [], ""
        self._bar: Any = None
        self._old_handlers: dict[int, Any] = {}
        self._t0 = self._wall0 = 0.0

    # -- a new run --------------------------------------------------------------
    def start(self) -> RunResult:
        """A new run from the config's start (or the given state), to its end."""
        self.setup()
        self.drive()
        return self.finish()

    def setup(self) -> None:
        """Check the input, claim the directory, build the swarm, write the first files."""
        cfg = self.cfg
        self._old_handlers = install_signal_handlers(self._on_signal)
        try:
            # input errors surface before any file exists
            check_memory(cfg.n, cfg.precision)
            if cfg.output.trajectory_every:
                from .trajectory import require_gsd

                require_gsd()
            state0 = self.given_state if self.given_state is not None else initial_state(cfg)
            if (cfg.init or self.given_state is not None) and cfg.precision == "f32":
                import warnings

                from .config import precision_warnings

                for w in precision_warnings(float(np.abs(state0.x).max()), cfg.model.r0):
                    warnings.warn(w, RuntimeWarning, stacklevel=2)
            self.fault_plan = plan_faults(cfg)
            self.backend = init_backend(self.arch, self.threads, cfg.precision, self.debug,
                                        cfg.seed)
            if self.out is not None:
                self.lock = claim_run_dir(self.out)
        except BaseException:
            restore_signal_handlers(self._old_handlers)
            raise
        try:
            self.start_iso = datetime.now(timezone.utc).isoformat(timespec="seconds")
            eng = self.engine = Engine(cfg, state0)
            self.n_layers0, self.r_layer0 = eng.L, list(eng.r_layer)
            if self.out is not None:
                atomic_write_text(self.out / "config.toml", config_to_toml(cfg))
                write_json(self.out / "manifest.json", self._manifest("running", {}))
                self.outputs.save_state("state_initial.npz", eng)
                self.outputs.save_topology(eng)
            self.outputs.open(eng, eng.columns(), self._small())
            self._begin(PhaseMachine.new_state(cfg, eng.headings), wall0=0.0)
        except BaseException as exc:
            restore_signal_handlers(self._old_handlers)
            abandon(self.out, self.lock, exc)
            raise

    def _small(self) -> bool:
        lp = self.cfg.output.log_pairs
        return lp == "yes" or (lp == "auto" and self.cfg.n <= 200)

    # -- resuming -----------------------------------------------------------------
    @classmethod
    def resume(cls, run_dir: str | Path, arch: str | None = None, threads: int | None = None,
               progress: bool | None = None) -> RunResult:
        """Continue a stopped run from its checkpoint (same arch/threads unless given)."""
        run_dir = Path(run_dir)
        man_path, ck_path = run_dir / "manifest.json", run_dir / CHECKPOINT
        if not man_path.is_file():
            raise ValueError(f"resume: {run_dir} is not a run directory (no manifest.json)")
        lock = RunLock(run_dir, "resume")
        try:
            man = read_json(man_path, "resume")
            if man.get("status") == "completed":
                raise ValueError(f"resume: {run_dir} is already completed")
            if not ck_path.is_file():
                raise ValueError(f"resume: {run_dir} has no {CHECKPOINT} to resume from")
            # the state comes from the checkpoint: the init file need not exist any more
            cfg = load_config(run_dir / "config.toml", check_files=False)
            if threads is not None and threads < 0:
                raise ConfigError(f"--threads: must be >= 0, got {threads}")
            from .backend import ARCHES

            m_arch, m_threads = man.get("arch", "cpu"), man.get("threads", 0)
            if arch is None and (not isinstance(m_arch, str) or m_arch not in ARCHES):
                raise ValueError(f"resume: {man_path} is damaged (arch {m_arch!r})")
            if threads is None and _int_or(m_threads, -1) < 0:
                raise ValueError(f"resume: {man_path} is damaged (threads {m_threads!r}); "
                                 "give --threads")
            self = cls(cfg, run_dir, arch or m_arch,
                       threads if threads is not None else m_threads, progress)
            self.lock = lock
            self.config_sha = file_digest(run_dir / "config.toml")
            self._old_handlers = install_signal_handlers(self._on_signal)
        except BaseException:
            lock.release()
            raise
        try:
            ck = load_checkpoint(ck_path, cfg, run_dir)
            self.fault_plan = plan_faults(cfg)
            self.backend = init_backend(self.arch, self.threads, cfg.precision, False, cfg.seed)
        except BaseException:
            restore_signal_handlers(self._old_handlers)
            lock.release()
            raise
        try:
            self._resume(man, ck)
        except BaseException as exc:
            restore_signal_handlers(self._old_handlers)
            abandon(self.out, self.lock, exc)
            raise
        self.drive()
        return self.finish()

    def _resume(self, man: dict[str, Any], ck: dict[str, Any]) -> None:
        cfg, run_dir = self.cfg, self.out
        assert run_dir is not None
        self.start_iso = man.get("start", "")
        self.n_layers0 = int(ck["n_layers_start"]) if "n_layers_start" in ck else \
            _int_or(man.get("n_layers"), -1)
        self.r_layer0 = cfg.layer_distances(self.n_layers0) if self.n_layers0 >= 0 else []
        with open(run_dir / "metrics.csv", newline="") as fh:      # the header it appends to
            header = next(csv.reader(fh), [])
        want = columns(max(self.n_layers0, 0))
        if self.n_layers0 >= 0 and header == [c for c in want if c not in PROXIMITY_COLUMNS]:
            raise ValueError(f"resume: {run_dir}: metrics.csv was written by an earlier version "
                             "(no proximity columns); resume it with that version, or run it "
                             "again")
        if self.n_layers0 < 0 or header != want:
            raise ValueError(f"resume: {run_dir}: metrics.csv's header does not match the "
                             f"run's {self.n_layers0} layers (manifest.json edited?)")
        topo = Topology(order=ck["order"], child_ptr=tuple(ck["child_ptr"]), g=cfg.g)
        state = InitialState(ck["x"], ck["v"], ck["psi"], int(ck["step"]))
        eng = self.engine = Engine(cfg, state, ids=ck["id"], topology=topo, frozen=ck["frozen"])
        if "controller_state" in ck:
            eng.controller.load_state_dict(json.loads(str(ck["controller_state"])))
        ls = LoopState.from_json(str(ck["loop"]))
        ls.resumed_at.append(int(ck["step"]))
        for name, size in json.loads(str(ck["log_sizes"])).items():   # rows after the
            p = run_dir / f"{name}.csv"                                 # checkpoint go
            if p.is_file():
                with open(p, "r+b") as fh:
                    fh.truncate(size)
        self.outputs.open(eng, header, (run_dir / "yaws.csv").is_file(),
                          int(ck.get("trajectory_frames", 0)))
        if ls.faults_applied:
            self.outputs.stop_pairs()
        wall0 = man.get("wall_time_s", 0.0)
        self._begin(ls, float(wall0) if isinstance(wall0, (int, float)) else 0.0)

    # -- the loop -----------------------------------------------------------------
    def _begin(self, ls: LoopState, wall0: float) -> None:
        self.machine = PhaseMachine(self.cfg, ls, on_enter=lambda phase, step, limit: (
            self._bar.enter(phase, step + limit) if self._bar is not None else None))
        self.ls = ls
        self._t0, self._wall0 = time.perf_counter(), wall0
        self.status = "running"
        self._bar = None if self.progress is False else PhaseBar(
            self.cfg.n, ls.phase, ls.phase_start.get(ls.phase, 0) + self.machine.limit(ls.phase),
            self.engine.step_count, self.progress)

    def drive(self, until: Callable[[], bool] | None = None,
              callback: Callable[["Runner"], Any] | None = None, every: int = 1) -> None:
        """Iterate until the run ends, or ``until()`` is true after an iteration.

        callback(every K steps, after the step's integration): returning True stops
        the run (status 'stopped'); an exception it raises fails the run and is
        raised again after the run directory is closed.
        """
        try:
            while self.status == "running":
                if not self._iterate():
                    break
                if callback is not None and self.engine.step_count % every == 0:
                    try:
                        stop = callback(self)
                    except Exception as exc:
                        self.callback_error = exc
                        raise
                    if stop is True:
                        self.status = "stopped"
                        self.message = f"stopped by the callback at step {self.engine.step_count}"
                        break
                if until is not None and until():
                    break
        except KeyboardInterrupt:
            self.status = "interrupted"
            self.message = f"hard interrupt at step {self.engine.step_count}"
        except Exception as exc:          # disk full, out of memory, a bug: named, never lost
            import traceback

            self.traceback = traceback.format_exc()
            self.status = "failed"
            self.message = f"step {self.engine.step_count}: {one_line(exc)}"

    def _iterate(self) -> bool:
        """One pass: faults, phase limits, forces (and the logged row), then the
        integration and the heading step. False when the run has ended."""
        cfg, ls, pm = self.cfg, self.ls, self.machine
        k = self.engine.step_count
        if self.stop_signal is not None:
            bad = self._checkpoint()
            self.status, self.message = (("diverged", f"step {k}: {bad} (at {self.stop_signal})")
                                         if bad else ("interrupted", f"{self.stop_signal} at step {k}"))
            return False
        while ls.faults_applied < len(cfg.faults) and cfg.faults[ls.faults_applied].step == k:
            i = ls.faults_applied
            self.engine = apply_fault(self.engine, i, cfg.faults[i], self.fault_plan[i], ls)
            self.outputs.stop_pairs()                  # the sibling pairs changed
            self.outputs.save_topology(self.engine)
        eng = self.engine
        pm.apply_limits(k, eng)
        final = ls.phase == "done"
        with_metrics = k % cfg.output.log_every == 0 or final
        eng.compute_forces(with_metrics=with_metrics)
        if with_metrics:
            row = self.current_row()
            pm.after_row(row, k, eng)
            final = ls.phase == "done"
            bad = next((c for c, v in row.items() if isinstance(v, float) and not math.isfinite(v)),
                       None)
            if bad is not None:
                self.status, self.message = "diverged", f"step {k}: {bad} is not finite"
                return False
            self._record(row)
        o = self.outputs
        if o.frames is not None and (k % cfg.output.frame_every == 0 or final):
            o.frames.write(eng, ls.phase, k * cfg.model.dt)
        if o.trajectory is not None and (k % cfg.output.trajectory_every == 0 or final):
            o.trajectory.append(self.state_by_id(), eng.group_by_row())
        if final:
            self.status = "completed"
            return False
        eng.integrate(cfg.migration.speed if ls.phase == "migration" else 0.0)
        pm.after_heading_step(k, eng)
        if self._bar is not None:
            self._bar.update(1)
        step = eng.step_count
        if cfg.output.checkpoint_every and step % cfg.output.checkpoint_every == 0:
            bad = self._checkpoint()              # guarded before it is written
        else:
            bad = self._guard() if step % cfg.output.guard_every == 0 else None
        if bad is not None:
            self.status, self.message = "diverged", f"step {step}: {bad}"
            return False
        return True

    def current_row(self) -> dict[str, Any]:
        """The metrics row of the last ``compute_forces(with_metrics=True)``."""
        eng, ls = self.engine, self.ls
        row: dict[str, Any] = {"step": eng.step_count, "time": eng.step_count * self.cfg.model.dt,
                               "phase": ls.phase,
                               "consensus_layer": ls.layer if ls.phase == "consensus" else 0}
        row.update(eng.metrics())
        return row

    def _record(self, row: dict[str, Any]) -> None:
        """Criteria, recovery and the log rows of one logged step."""
        ls, eng = self.ls, self.engine
        if not ls.start:
            ls.start = start_facts(self.cfg, row, eng.state().x, self.given_state is not None)
        self.machine.record(row, eng)
        track_recovery(self.cfg, ls, row, eng.r_layer)
        self.outputs.write_row(row, eng)
        self.rows.append(row)
        self.last_row = row
        if self._bar is not None:
            self._bar.row(ls.phase, row, eng.n)

    def _guard(self) -> str | None:
        """The divergence guard: what is wrong with the state, or None."""
        vmax, nonfinite = self.engine.guard()
        if nonfinite or vmax > self.cfg.output.guard_speed:
            return (f"{nonfinite} UAVs with non-finite state" if nonfinite
                    else f"max speed {vmax:.3g} m/s > output.guard_speed")
        return None

    def _checkpoint(self) -> str | None:
        """Write the checkpoint after the divergence guard; returns the guard's finding
        (and writes nothing) when the state is bad, so the last good checkpoint stays."""
        if self.out is None:
            return None
        bad = self._guard()
        if bad is not None:
            return bad
        o = self.outputs
        o.flush()
        write_checkpoint(self.out / CHECKPOINT, self.engine, self.ls, self.config_sha,
                         o.log_sizes(), o.trajectory.frames if o.trajectory else 0,
                         self.n_layers0)
        return None

    def finish(self) -> RunResult:
        """Close the loop: logs, final state, manifest, lock; the run's result."""
        cfg, ls, eng = self.cfg, self.ls, self.engine
        status, message = self.status, self.message
        if status == "running":                     # ended from outside (the API's close)
            status, message = "stopped", f"closed at step {eng.step_count}"
        restore_signal_handlers(self._old_handlers)
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        err = self.outputs.close()
        if err:
            status, message = "failed", err
        wall = self._wall0 + time.perf_counter() - self._t0
        final_state = eng.state()
        summary = self.machine.summary(self.last_row, eng.step_count)
        skipped = [f.step for f in cfg.faults[ls.faults_applied:]]
        if skipped and status == "completed":
            summary["faults_not_applied"] = skipped
            message = (message + "; " if message else "") + (
                f"faults at steps {skipped} not applied: the run ended at step {eng.step_count}")
        if (self.out is not None and status == "interrupted"
                and not (self.out / CHECKPOINT).is_file()):
            status = "failed"                 # nothing to resume from: say so
            message += "; no checkpoint was written before it (start the run again)"
        if self.out is not None:
            if status in ("completed", "stopped"):
                try:
                    self.outputs.save_state("state_final.npz", eng)
                except (OSError, FloatingPointError) as exc:
                    status, message = "failed", one_line(exc)
            extra = {"end": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                     "wall_time_s": round(wall, 3), "steps": eng.step_count,
                     "start_state": ls.start, "message": message, "resumed_at": ls.resumed_at,
                     "summary": summary}
            err = self.outputs.write_manifest(self._manifest(status, extra))
            if err:
                status, message = "failed", f"{message}; {err}"
        if self.lock is not None:
            self.lock.release()
        ids = eng.ids.copy()
        eng.release()
        self.status = status
        cols = self.outputs.logs["metrics"].columns if "metrics" in self.outputs.logs \
            else eng.columns()
        metrics = {c: np.asarray([r.get(c, np.nan) for r in self.rows]) for c in cols}
        return RunResult(status, metrics, final_state, summary, self.out, message, ids,
                         self.traceback)

    # -- helpers ------------------------------------------------------------------
    def state_by_id(self) -> SwarmState:
        """The current state, rows in UAV-id order, with ids and frozen flags."""
        st = self.engine.state()
        st.ids, st.frozen = self.engine.ids.copy(), self.engine.frozen.copy()
        return st

    def _manifest(self, status: str, extra: dict[str, Any]) -> dict[str, Any]:
        man = manifest_base(self.cfg, self.backend, self.arch, self.start_iso, status,
                            self.config_sha, {"controller": self.cfg.controller,
                                              "n_layers": self.n_layers0,
                                              "layer_distances": self.r_layer0})
        man.update(self.provenance)
        man.update(extra)
        return man

    def _on_signal(self, signum: int, frame: Any) -> None:
        if self.stop_signal is not None:                   # a second signal: stop now
            raise KeyboardInterrupt
        self.stop_signal = signal.Signals(signum).name

def _int_or(value: Any, default: int) -> int:
    return value if isinstance(value, int) and not isinstance(value, bool) else default


def run(cfg: Config, out_dir: str | Path | None = None, *, arch: str = "cpu", threads: int = 0,
        progress: bool | None = False, debug: bool = False,
        provenance: dict[str, Any] | None = None) -> RunResult:
    """Run ``cfg`` through its phases; write a run directory if ``out_dir`` is given.

    provenance: extra manifest fields (the CLI gives its command line and overrides).
    """
    return Runner(cfg, Path(out_dir) if out_dir is not None else None, arch, threads,
                  progress, debug, provenance).start()


def resume(run_dir: str | Path, *, arch: str | None = None, threads: int | None = None,
           progress: bool | None = False) -> RunResult:
    """Continue an interrupted run from its ``checkpoint.npz``."""
    return Runner.resume(run_dir, arch, threads, progress)
