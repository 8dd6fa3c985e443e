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

import math
import signal
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .backend import checked_threads, init_backend, run_threads
from .checkpoint import FILE_NAME as CHECKPOINT, config_digest, guard_finding, write_checkpoint
from .config import Config, config_to_toml
from .faults import apply_due_faults, plan_faults, track_recovery
from .initial import initial_state, start_facts, starting_state
from .io import atomic_write_text, write_json
from .outputs import PhaseBar, RunOutputs, load_run, manifest_base, one_line, small_logs
from .phases import LoopState, PhaseMachine
from .resuming import reopen, restore
from .rundir import RunLock, abandon, claim_run_dir
from .signals import driving, install_signal_handlers, restore_signal_handlers, stop_only
from .simulation import Engine
from .state import RunResult, SwarmState

EXIT_OK, EXIT_FAILED, EXIT_INPUT, EXIT_DIVERGED, EXIT_INTERRUPTED = 0, 1, 2, 3, 130

__all__ = ["RunResult", "Runner", "run", "resume", "load_run", "initial_state", "plan_faults"]


#: the manifest's fields of how a run was started (the CLI's), kept when it is resumed
PROVENANCE = ("command_line", "config_file", "overrides")


class Runner:
    """Runs one simulation through its phases; see :func:`run` and :func:`resume`.

    The steppable API (:class:`api.Simulation`) calls :meth:`setup`, then
    :meth:`drive` as often as it likes, then :meth:`finish`.
    """

    def __init__(self, cfg: Config, out_dir: Path | None, arch: str = "cpu", threads: int = 0,
                 progress: bool | None = None, debug: bool = False,
                 provenance: dict[str, Any] | None = None,
                 given_state: SwarmState | None = None):
        if not isinstance(cfg, Config):
            raise TypeError(f"cfg: must be a taichi_swarm.Config (ts.load_config, "
                            f"ts.config_from_dict), got {type(cfg).__name__}")
        threads = checked_threads(threads)
        if out_dir is not None and not str(out_dir).strip():
            raise ValueError(f"out_dir: must name a directory (None: no files), got {out_dir!r}")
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
        self._old_handlers: Any = None           # the signal registration's token
        self._finishing = False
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
        try:                                  # input errors surface before any file exists
            state0 = starting_state(cfg, self.given_state)
            self.fault_plan = plan_faults(cfg)
            self.backend = init_backend(self.arch, run_threads(self.threads, cfg.n, self.arch),
                                        cfg.precision, self.debug)
            if self.out is not None:
                self.lock = claim_run_dir(self.out)
        except BaseException:
            restore_signal_handlers(self._old_handlers)
            raise
        try:
            self.start_iso = datetime.now(timezone.utc).isoformat(timespec="seconds")
            eng = self.engine = Engine(cfg, state0)
            del state0                        # uploaded: its arrays are not needed again
            self.n_layers0, self.r_layer0 = eng.L, list(eng.r_layer)
            if self.out is not None:
                atomic_write_text(self.out / "config.toml", config_to_toml(cfg))
                write_json(self.out / "manifest.json", self._manifest("running", {}))
                self.outputs.save_state("state_initial.npz", eng)
                self.outputs.save_topology(eng)
            self.outputs.open(eng, eng.columns(), small_logs(cfg))
            self._begin(PhaseMachine.new_state(cfg, eng.headings), wall0=0.0)
        except BaseException as exc:
            restore_signal_handlers(self._old_handlers)
            self._drop_engine()
            abandon(self.out, self.lock, exc)
            raise

    # -- resuming -----------------------------------------------------------------
    @classmethod
    def resume(cls, run_dir: str | Path, arch: str | None = None, threads: int | None = None,
               progress: bool | None = None) -> RunResult:
        """Continue a stopped run from its checkpoint (same arch/threads unless given)."""
        threads = checked_threads(threads, none_ok=True)
        r = reopen(run_dir, arch, threads)                  # checked and locked
        self = None
        try:
            self = cls(r.cfg, r.run_dir, r.arch, r.threads, progress)
            self.lock, self.config_sha = r.lock, r.config_sha
            self.start_iso = r.manifest.get("start", "")
            self.provenance = {k: r.manifest[k] for k in PROVENANCE if k in r.manifest}
            self._old_handlers = install_signal_handlers(self._on_signal)
            self.fault_plan = plan_faults(r.cfg)
            self.backend = init_backend(self.arch, run_threads(self.threads, r.cfg.n, self.arch),
                                        r.cfg.precision, False)
        except BaseException:
            if self is not None:
                restore_signal_handlers(self._old_handlers)
            r.lock.release()
            raise
        try:
            rs = restore(r)
            self.engine, self.n_layers0, self.r_layer0 = rs.engine, rs.n_layers0, rs.r_layer0
            self.outputs.open(rs.engine, rs.header, rs.with_yaws, rs.trajectory_frames)
            if rs.loop.faults_applied:
                self.outputs.stop_pairs()
            self._begin(rs.loop, rs.wall0)
        except BaseException as exc:
            restore_signal_handlers(self._old_handlers)
            self._drop_engine()
            abandon(self.out, self.lock, exc)
            raise
        self.drive()
        return self.finish()

    def _drop_engine(self) -> None:
        """Give a run's fields back when it fails before its loop (a later run in this
        process may need the backend)."""
        if self.engine is not None:
            self.engine.release()
            self.engine = None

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
            with driving(self._old_handlers):
                self._loop(until, callback, every)
        except KeyboardInterrupt:
            self.status = "interrupted"
            self.message = f"hard interrupt at step {self.engine.step_count}"
            self.stop_signal = self.stop_signal or "KeyboardInterrupt"
        except Exception as exc:          # disk full, out of memory, a bug: named, never lost
            import traceback

            self.traceback = traceback.format_exc()
            self.status = "failed"
            self.message = f"step {self.engine.step_count}: {one_line(exc)}"

    def _loop(self, until: Callable[[], bool] | None,
              callback: Callable[["Runner"], Any] | None, every: int) -> None:
        while self.status == "running":
            if not self._iterate():
                break
            if callback is not None and self.engine.step_count % every == 0 \
                    and self.stop_signal is None:       # (a run that took one is stopping)
                try:
                    stop = callback(self)
                except Exception as exc:
                    self.callback_error = exc
                    raise
                except (PassedOnInterrupt, PassedOnExit) as exc:
                    # a run the callback stepped took the signal and passed it on: this
                    # run stops at its next step too (its own second signal stops it at once)
                    self.stop_signal = self.stop_signal or passed_on_signal(exc)
                    continue
                if stop is True or stop is np.True_:
                    self.status = "stopped"
                    self.message = f"stopped by the callback at step {self.engine.step_count}"
                    break
            if until is not None and until():
                break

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
        eng = self.engine = apply_due_faults(self.engine, cfg, self.fault_plan, ls, self.outputs)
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
        bad = self.outputs.write_step(eng, ls.phase, k, final, self.state_by_id)
        if bad is not None:
            self.status, self.message = "diverged", f"step {k}: {bad}"
            return False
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
        return guard_finding(self.engine, self.cfg.output.guard_speed)

    def _checkpoint(self) -> str | None:
        """Write the checkpoint after the divergence guard; returns the guard's finding
        (and writes nothing) when the state is bad, so the last good checkpoint stays."""
        bad = self._guard() if self.out is not None else None
        if self.out is not None and bad is None:
            o = self.outputs
            o.flush()
            write_checkpoint(self.out / CHECKPOINT, self.engine, self.ls, self.config_sha,
                             o.log_sizes(), o.trajectory.frames if o.trajectory else 0,
                             self.n_layers0)
        return bad

    def finish(self, reason: str = "") -> RunResult:
        """Close the loop: logs, final state, manifest, lock; the run's result. ``reason``:
        why a run still running is closed (the API's close: 'stopped')."""
        cfg, ls, eng = self.cfg, self.ls, self.engine
        status, message = self.status, self.message
        if status == "running":                     # ended from outside (the API's close)
            status, message = "stopped", f"closed at step {eng.step_count}{reason}"
        self._finishing = True          # a signal now is recorded, never raised mid-write
        try:
            if self._bar is not None:
                self._bar.close()
                self._bar = None
            close_err = self.outputs.close()            # the logs first: nothing written is lost
            wall = self._wall0 + time.perf_counter() - self._t0
            final_state = self.state_by_id()
            summary = self.machine.summary(self.last_row, eng.step_count)
            skipped = [f.step for f in cfg.faults[ls.faults_applied:]]
            if skipped and status == "completed":
                summary["faults_not_applied"] = skipped
                message = (message + "; " if message else "") + (
                    f"faults at steps {skipped} not applied: the run ended at step {eng.step_count}")
            status, message = self.outputs.finish(eng, status, message, close_err, lambda st, msg: self._manifest(
                st, {"end": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                     "wall_time_s": round(wall, 3), "steps": eng.step_count, "start_state": ls.start,
                     "message": msg, "resumed_at": ls.resumed_at, "summary": summary}),
                state=final_state)
            if self.lock is not None:
                self.lock.release()
        finally:
            restore_signal_handlers(self._old_handlers)
        ids = eng.ids.copy()
        eng.release()
        self.status = status
        cols = self.outputs.logs["metrics"].columns if "metrics" in self.outputs.logs \
            else eng.columns()
        metrics = {c: np.asarray([r.get(c, np.nan) for r in self.rows]) for c in cols}
        return RunResult(status, metrics, final_state, summary, self.out, message, ids,
                         self.traceback, self.stop_signal or "")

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
        passed_on = stop_only(signum)            # a sweep's interrupt: never "at once"
        if passed_on is not None or self._finishing:    # (or its files being closed)
            self.stop_signal = self.stop_signal or passed_on or signal.Signals(signum).name
            return
        if self.stop_signal is not None:                   # a second signal: stop now
            raise KeyboardInterrupt
        self.stop_signal = signal.Signals(signum).name


class PassedOnInterrupt(KeyboardInterrupt):
    """A SIGINT a run took and, once stopped, passes on to its caller."""


class PassedOnExit(SystemExit):
    """A SIGTERM or SIGHUP a run took and, once stopped, passes on (code 128 + signal)."""


def passed_on_signal(exc: BaseException) -> str:
    """The signal :func:`raise_signal_of` raised ``exc`` for."""
    if isinstance(exc, PassedOnExit):
        return signal.Signals(exc.code - 128).name
    return "SIGINT"


def raise_signal_of(res: RunResult) -> RunResult:
    """``res``, unless a signal stopped its run: then the signal goes on to the caller,
    as it would without a run (its run directory is closed by now, with a checkpoint if
    the run could write one): SIGINT (or a KeyboardInterrupt) as KeyboardInterrupt,
    SIGTERM and SIGHUP as SystemExit(128 + the signal's number)."""
    sig = res.interrupted_by
    if not sig:
        return res
    where = f" ({res.run_dir})" if res.run_dir is not None else ""
    if sig in ("SIGINT", "KeyboardInterrupt"):
        raise PassedOnInterrupt(f"{res.status}: {res.message}{where}")
    raise PassedOnExit(128 + int(signal.Signals[sig]))


def run(cfg: Config, out_dir: str | Path | None = None, *, arch: str = "cpu", threads: int = 0,
        progress: bool | None = False, debug: bool = False,
        provenance: dict[str, Any] | None = None, raise_signals: bool = True) -> RunResult:
    """Run ``cfg`` through its phases; write a run directory if ``out_dir`` is given.

    provenance: extra manifest fields (the CLI gives its command line and overrides).
    A signal (Ctrl-C, SIGTERM, SIGHUP) stops the run at the end of its step, with a
    checkpoint (a second one at once); then, with ``raise_signals`` (the default), it
    reaches the caller (:func:`raise_signal_of`), else the result says so (status
    'interrupted', ``interrupted_by``).
    """
    res = Runner(cfg, Path(out_dir) if out_dir is not None else None, arch, threads,
                 progress, debug, provenance).start()
    return raise_signal_of(res) if raise_signals else res


def resume(run_dir: str | Path, *, arch: str | None = None, threads: int | None = None,
           progress: bool | None = False, raise_signals: bool = True) -> RunResult:
    """Continue an interrupted run from its ``checkpoint.npz`` (signals as :func:`run`)."""
    res = Runner.resume(run_dir, arch, threads, progress)
    return raise_signal_of(res) if raise_signals else res
