"""The runner: phases, logging, run directory, summary.

``run(cfg)`` is the Python API behind ``taichi-swarm run``: it initialises
the backend, builds the swarm, runs formation -> consensus -> migration and
returns a :class:`RunResult` (metrics as columns, final state, summary). With
``out_dir`` it also writes the run directory:

- ``config.toml``: the resolved config; ``manifest.json``: versions, backend,
  times, status, summary;
- ``metrics.csv``: one row per logged step (columns: :func:`metrics.columns`);
- ``pairs.csv`` / ``yaws.csv`` for small runs: every sibling-pair distance
  and every UAV's yaw per logged step;
- ``state_initial.npz``, ``state_final.npz``: x (n,2), v (n,2), psi (n,), step;
- ``topology.npz``: order and ``parent_m`` per level.
"""

from __future__ import annotations

import math
import platform
import signal
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__, rng
from .backend import init_backend
from .config import Config, ConfigError, config_to_toml
from .io import CsvLog, load_state, read_csv, save_npz, save_state, write_json
from .metrics import columns
from .simulation import InitialState, Simulation

EXIT_OK = 0
EXIT_INPUT = 2
EXIT_DIVERGED = 3
EXIT_INTERRUPTED = 130


class Interrupted(Exception):
    """SIGINT or SIGTERM arrived during a run."""


def initial_state(cfg: Config) -> InitialState:
    """The run's start: the ``init`` file, or a seeded uniform scatter.

    Scatter: x uniform over [0, side]^2 (side = ``cfg.scatter_side``), v = 0,
    psi uniform on (-pi, pi], all drawn from the counter-based hash of
    (seed, stream, UAV id).
    """
    if cfg.init:
        return load_state(cfg.init, cfg.n)
    i = np.arange(cfg.n, dtype=np.int64)
    side = cfg.scatter_side
    x = np.stack([rng.uniform(cfg.seed, rng.STREAM_X, i),
                  rng.uniform(cfg.seed, rng.STREAM_Y, i)], axis=1) * side
    psi = np.pi - 2 * np.pi * rng.uniform(cfg.seed, rng.STREAM_YAW, i)
    return InitialState(x, np.zeros_like(x), psi, 0)


@dataclass
class RunResult:
    """What a run returns: status, metrics columns, final state, summary, run dir."""

    status: str
    metrics: dict[str, np.ndarray]
    final_state: InitialState
    summary: dict[str, Any]
    run_dir: Path | None = None
    message: str = ""


@dataclass
class _Summary:
    """First steps at which the paper's criteria held (on logged steps)."""

    r: list[float]
    phase_start: dict[str, int] = field(default_factory=dict)
    first: dict[str, int | None] = field(default_factory=dict)
    min_dist: float = math.inf

    def update(self, row: dict[str, Any], phase: str) -> None:
        step = int(row["step"])
        self.min_dist = min(self.min_dist, float(row["min_dist"]))
        L = len(self.r)
        tests = {}
        if L:
            tests["layer1_err_2pct"] = row["err_max_l1"] < 0.02 * self.r[0]
            tests["all_layers_err_2pct"] = all(
                row[f"err_max_l{m}"] < 0.02 * self.r[m - 1] for m in range(1, L + 1))
        if phase in ("consensus", "migration", "done") and "consensus" in self.phase_start:
            tests["yaw_spread_3deg"] = row["yaw_spread_deg"] < 3.0
            tests["yaw_spread_0.1deg"] = row["yaw_spread_deg"] < 0.1
        for k, ok in tests.items():
            if ok and self.first.get(k) is None:
                self.first[k] = step

    def as_dict(self, last: dict[str, Any] | None) -> dict[str, Any]:
        out: dict[str, Any] = {"first_step": {k: self.first.get(k) for k in (
            "layer1_err_2pct", "all_layers_err_2pct", "yaw_spread_3deg", "yaw_spread_0.1deg")}}
        c0 = self.phase_start.get("consensus")
        out["consensus_steps"] = {k: (self.first[k] - c0 if self.first.get(k) is not None
                                      and c0 is not None else None)
                                  for k in ("yaw_spread_3deg", "yaw_spread_0.1deg")}
        out["phase_start"] = dict(self.phase_start)
        out["min_dist_over_run"] = None if math.isinf(self.min_dist) else self.min_dist
        if last:
            out["final"] = {k: v for k, v in last.items() if k not in ("phase",)}
        return out


def _row_finite(row: dict[str, Any]) -> str | None:
    for k, v in row.items():
        if isinstance(v, float) and not math.isfinite(v):
            return k
    return None


class Runner:
    """Runs one simulation through its phases; see :func:`run`."""

    def __init__(self, cfg: Config, out_dir: Path | None, arch: str = "cpu", threads: int = 0,
                 progress: bool | None = None, debug: bool = False):
        self.cfg = cfg
        self.out = Path(out_dir) if out_dir is not None else None
        self.arch, self.threads, self.debug = arch, threads, debug
        self.progress = progress

    # -- files --------------------------------------------------------------
    def _prepare_dir(self) -> None:
        out = self.out
        assert out is not None
        if out.exists() and any(out.iterdir()):
            raise ConfigError(f"--out: {out} exists and is not empty (choose a new run directory)")
        out.mkdir(parents=True, exist_ok=True)

    def _manifest(self, status: str, extra: dict[str, Any]) -> dict[str, Any]:
        import taichi as ti

        man = {
            "package": "taichi_swarm", "version": __version__,
            "taichi": ".".join(map(str, ti.__version__)), "python": platform.python_version(),
            "numpy": np.__version__, "arch": self.arch, "threads": self.backend.threads,
            "precision": self.cfg.precision, "seed": self.cfg.seed, "n": self.cfg.n,
            "n_layers": self.sim.L if hasattr(self, "sim") else None,
            "host": platform.node(), "start": self.t_start_iso, "status": status,
        }
        man.update(extra)
        return man

    # -- the loop -----------------------------------------------------------
    def run(self) -> RunResult:
        cfg = self.cfg
        state0 = initial_state(cfg)              # input errors surface before any file exists
        if self.out is not None:
            self._prepare_dir()
        self.backend = init_backend(self.arch, self.threads, cfg.precision, self.debug, cfg.seed)
        self.t_start_iso = datetime.now(timezone.utc).isoformat(timespec="seconds")
        t0 = time.perf_counter()
        sim = self.sim = Simulation(cfg, state0)
        L = sim.L
        cols = columns(L)
        log = pairs_log = yaws_log = None
        small = cfg.output.log_pairs == "yes" or (cfg.output.log_pairs == "auto" and cfg.n <= 200)
        if self.out is not None:
            (self.out / "config.toml").write_text(config_to_toml(cfg))
            write_json(self.out / "manifest.json", self._manifest("running", {}))
            save_state(self.out / "state_initial.npz", state0)
            save_npz(self.out / "topology.npz", **sim.topology.to_npz_dict())
            log = CsvLog(self.out / "metrics.csv", cols)
            if small:
                pairs_log = CsvLog(self.out / "pairs.csv", ["step"] + sim.pair_names())
                yaws_log = CsvLog(self.out / "yaws.csv", ["step"] + [f"yaw_{i}" for i in range(cfg.n)])
        rows: list[dict[str, Any]] = []
        summ = _Summary(sim.r_layer)
        status, message = "completed", ""
        phase = "formation"
        layer = 1 if cfg.consensus.schedule == "sequential" else 0
        summ.phase_start["formation"] = sim.step_count
        in_phase = 0
        dt = cfg.model.dt
        mig_steps = int(round(cfg.migration.duration / dt))
        log_every = cfg.output.log_every
        guard_every = cfg.output.guard_every
        bar = self._progress_bar()
        old_handlers = _install_signal_handlers()
        last_row: dict[str, Any] | None = None
        try:
            while True:
                k = sim.step_count
                want_log = k % log_every == 0
                # phase transitions that need no metrics
                phase, layer, in_phase = self._advance(phase, layer, in_phase, mig_steps, summ, k)
                final = phase == "done"
                with_metrics = want_log or final
                sim.compute_forces(with_metrics=with_metrics)
                if with_metrics:
                    row = self._row(sim, phase, layer)
                    if phase == "formation" and self._formation_settled(row, in_phase):
                        phase, in_phase = self._next_phase("formation"), 0
                        summ.phase_start[phase] = k
                        row["phase"] = phase
                        row["consensus_layer"] = layer if phase == "consensus" else 0
                        final = phase == "done"
                    bad = _row_finite(row)
                    if bad is not None:
                        status, message = "diverged", f"step {k}: {bad} is not finite"
                        break
                    summ.update(row, phase)
                    rows.append(row)
                    last_row = row
                    if log is not None:
                        log.write(row)
                        if pairs_log is not None:
                            pairs_log.write_values([k] + list(sim.pair_distances()))
                            yaws_log.write_values([k] + list(sim.state().psi))
                    if bar is not None:
                        bar.set_postfix_str(f"{phase} err1={row.get('err_max_l1', 0):.3g} "
                                            f"spread={row['yaw_spread_deg']:.3g}deg", refresh=False)
                if final:
                    break
                sim.integrate(cfg.migration.speed if phase == "migration" else 0.0)
                if phase == "migration" and cfg.consensus.enabled:
                    sim.yaw_step(layer)          # keep tracking the last consensus layer
                if phase == "consensus":
                    dev = sim.yaw_step(layer)
                    if dev < math.radians(cfg.consensus.tol_deg):
                        if layer == 0 or layer >= L:
                            phase, in_phase = self._next_phase("consensus"), -1
                            summ.phase_start[phase] = k + 1
                        else:
                            layer += 1
                in_phase += 1
                if bar is not None:
                    bar.update(1)
                if sim.step_count % guard_every == 0:
                    vmax, nonfinite = sim.guard()
                    if nonfinite or vmax > cfg.output.guard_speed:
                        what = (f"{nonfinite} UAVs with non-finite state" if nonfinite
                                else f"max speed {vmax:.3g} m/s > guard_speed")
                        status, message = "diverged", f"step {sim.step_count}: {what}"
                        break
        except Interrupted as exc:
            status, message = "interrupted", f"step {sim.step_count}: {exc}"
        finally:
            _restore_signal_handlers(old_handlers)
            if bar is not None:
                bar.close()
            for lg in (log, pairs_log, yaws_log):
                if lg is not None:
                    lg.close()
        wall = time.perf_counter() - t0
        final_state = sim.state()
        summary = summ.as_dict(last_row)
        summary["steps"] = sim.step_count
        if self.out is not None:
            if status == "completed":
                save_state(self.out / "state_final.npz", final_state)
            elif status == "interrupted":
                save_state(self.out / "state_interrupted.npz", final_state)
            write_json(self.out / "manifest.json", self._manifest(status, {
                "end": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                "wall_time_s": round(wall, 3), "steps": sim.step_count,
                "message": message, "summary": summary}))
        sim.release()
        metrics = {c: np.asarray([r[c] for r in rows]) for c in cols}
        return RunResult(status, metrics, final_state, summary, self.out, message)

    # -- helpers ------------------------------------------------------------
    def _row(self, sim: Simulation, phase: str, layer: int) -> dict[str, Any]:
        row: dict[str, Any] = {"step": sim.step_count, "time": sim.step_count * self.cfg.model.dt,
                               "phase": phase,
                               "consensus_layer": layer if phase == "consensus" else 0}
        row.update(sim.metrics())
        return row

    def _formation_settled(self, row: dict[str, Any], in_phase: int) -> bool:
        f = self.cfg.formation
        if in_phase < f.min_steps:
            return False
        errs = [row[c] for c in row if c.startswith("err_max_l")]
        return all(e < f.tol for e in errs) and row["max_speed"] < f.speed_tol

    def _next_phase(self, phase: str) -> str:
        cfg = self.cfg
        order = ["formation", "consensus", "migration", "done"]
        enabled = {"formation": True, "consensus": cfg.consensus.enabled,
                   "migration": cfg.migration.enabled, "done": True}
        i = order.index(phase) + 1
        while not enabled[order[i]]:
            i += 1
        return order[i]

    def _advance(self, phase: str, layer: int, in_phase: int, mig_steps: int,
                 summ: _Summary, k: int) -> tuple[str, int, int]:
        """Step-limit transitions, checked before the step's forces."""
        cfg = self.cfg
        while True:
            limit = {"formation": cfg.formation.max_steps, "consensus": cfg.consensus.max_steps,
                     "migration": mig_steps}.get(phase)
            if phase == "consensus" and self.sim.L == 0:
                limit = 0
            if limit is None or in_phase < limit:
                return phase, layer, in_phase
            phase, in_phase = self._next_phase(phase), 0
            summ.phase_start[phase] = k

    def _progress_bar(self) -> Any:
        if self.progress is False:
            return None
        from tqdm import tqdm

        c = self.cfg
        total = (c.formation.max_steps + (c.consensus.max_steps if c.consensus.enabled else 0)
                 + (int(round(c.migration.duration / c.model.dt)) if c.migration.enabled else 0))
        return tqdm(total=total, unit="step", disable=None if self.progress is None else False,
                    desc=f"n={c.n}", leave=False)


def _raise_interrupted(signum: int, frame: Any) -> None:
    raise Interrupted(signal.Signals(signum).name)


def _install_signal_handlers() -> dict[int, Any]:
    old = {}
    try:
        for s in (signal.SIGINT, signal.SIGTERM):
            old[s] = signal.signal(s, _raise_interrupted)
    except ValueError:  # not in the main thread
        pass
    return old


def _restore_signal_handlers(old: dict[int, Any]) -> None:
    for s, h in old.items():
        signal.signal(s, h)


def run(cfg: Config, out_dir: str | Path | None = None, *, arch: str = "cpu", threads: int = 0,
        progress: bool | None = False, debug: bool = False) -> RunResult:
    """Run ``cfg`` through its phases; write a run directory if ``out_dir`` is given."""
    return Runner(cfg, Path(out_dir) if out_dir is not None else None, arch, threads,
                  progress, debug).run()


def load_run(run_dir: str | Path) -> dict[str, Any]:
    """A finished run directory: manifest, metrics columns, and the small-run logs if present."""
    import json

    run_dir = Path(run_dir)
    man_path = run_dir / "manifest.json"
    if not man_path.is_file():
        raise ValueError(f"run: {run_dir} is not a run directory (no manifest.json)")
    out: dict[str, Any] = {"manifest": json.loads(man_path.read_text()),
                           "metrics": read_csv(run_dir / "metrics.csv")}
    for name in ("pairs", "yaws"):
        p = run_dir / f"{name}.csv"
        if p.is_file():
            out[name] = read_csv(p)
    return out
