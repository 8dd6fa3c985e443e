"""Parameter sweeps: a base config, a grid of values and seeds, many runs.

A sweep file (TOML)::

    base = "paper_n27.toml"        # config the runs start from (relative to this file)
    out = "runs/my_sweep"          # relative to this file too; default: runs/<sweep file stem>
    seeds = [0, 1, 2]              # default: the base config's seed
    threads_per_worker = 1         # Taichi CPU threads in each worker process
    [set]                          # fixed overrides for every run
    "consensus.enabled" = false
    [grid]                         # every combination of these values
    N0 = [2, 3, 4]
    n = [27, 243, 2187]

Each run gets its own run directory under ``out`` and one row in
``out/sweep.csv`` (its parameters and summary), rewritten atomically after
every finished run. A sweep never deletes a run: a directory that holds a
completed (or diverged) run of the same config is skipped, so a stopped sweep
resumes where it was; an interrupted one is resumed from its checkpoint; an
unfinished one without a checkpoint is moved aside (``<name>.stale-<k>``) and
run again; a directory that holds a run of *another* config (the base or the
``[set]`` changed) stops the sweep before anything starts. ``seed`` may be a
grid key instead of ``seeds``. Runs execute in
separate processes: locally (a spawn-based process pool, the default), or on
an existing Dask or Ray cluster (optional extras) with the same worker
function. Taichi is initialised inside each worker, never forked.
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import os
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

from .backend import THREAD_LIMIT_NOTE, thread_limit
from .config import ConfigError, config_from_dict, load_config, set_value
from .io import atomic_write_text
from .metrics import layer_column, layer_of_column

SWEEP_KEYS = ("base", "out", "seeds", "threads_per_worker", "set", "grid")
SUMMARY_FIELDS = ["status", "steps", "layer1_err_2pct", "all_layers_err_2pct", "at_rest",
                  "yaw_spread_3deg", "yaw_spread_0.1deg", "consensus_steps_3deg",
                  "consensus_steps_0.1deg", "final_err_max_l1", "final_err_max",
                  "final_err_max_rel", "min_dist_over_run", "wall_time_s"]


@dataclass
class Sweep:
    """A parsed sweep: the runs' configs (plain dicts) and where they go."""

    out: Path
    params: list[str]
    runs: list[tuple[str, dict[str, Any], dict[str, Any]]]   # (name, params, config dict)
    threads_per_worker: int


def _safe(v: Any) -> str:
    return re.sub(r"[^A-Za-z0-9._-]", "", str(v).replace(" ", ""))[:40]


def load_sweep(path: str | Path, out: str | Path | None = None) -> Sweep:
    """Read and validate a sweep file; every run's config is validated here."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"sweep: no such file {str(path)!r}")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"sweep: {path} is not valid TOML ({exc})") from None
    for k in data:
        if k not in SWEEP_KEYS:
            raise ConfigError(f"sweep.{k}: unknown key (allowed: {', '.join(SWEEP_KEYS)})")
    if "base" not in data or not isinstance(data["base"], str):
        raise ConfigError("sweep.base: must be the path of a config file")
    base_path = (path.parent / data["base"]) if not Path(data["base"]).is_absolute() \
        else Path(data["base"])
    base = load_config(base_path).to_dict()
    fixed = data.get("set", {})
    if not isinstance(fixed, dict):
        raise ConfigError("sweep.set: must be a table of key = value overrides")
    grid = data.get("grid", {})
    if not isinstance(grid, dict):
        raise ConfigError("sweep.grid: must be a table of key = [values]")
    for k, vals in grid.items():
        if not isinstance(vals, list) or not vals:
            raise ConfigError(f"sweep.grid.{k}: must be a non-empty list of values")
        twice = next((v for i, v in enumerate(vals) if v in vals[:i]), None)
        if twice is not None:        # (two runs of one config)
            raise ConfigError(f"sweep.grid.{k}: must list each value once, got {twice!r} twice")
        if k in fixed:
            raise ConfigError(f"sweep.set.{k}: also a grid key (the grid's values would "
                              "replace it); give it in one place")
    if "seed" in fixed:          # the seeds list (or the base's seed) would replace it
        raise ConfigError("sweep.set.seed: a sweep's seeds are seeds = [...] (or a grid key "
                          "seed = [...]), not a [set] entry")
    if "seed" in grid and "seeds" in data:
        raise ConfigError("sweep.grid.seed: give the seeds either as seeds = [...] or in the "
                          "grid, not both")
    seeds = grid.pop("seed") if "seed" in grid else data.get("seeds", [base["seed"]])
    if not isinstance(seeds, list) or not seeds or not all(
            isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds):
        raise ConfigError(f"sweep.seeds: must be a non-empty list of integers >= 0, got {seeds!r}")
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"sweep.seeds: must list each seed once, got {seeds!r}")
    tpw = data.get("threads_per_worker", 1)
    if not isinstance(tpw, int) or isinstance(tpw, bool) or not 1 <= tpw <= thread_limit():
        raise ConfigError(f"sweep.threads_per_worker: must be an integer in [1, "
                          f"{thread_limit()}] ({THREAD_LIMIT_NOTE}), got {tpw!r}")
    out_text = out if out is not None else data.get("out", f"runs/{path.stem}")
    if not isinstance(out_text, (str, Path)) or not str(out_text).strip():
        raise ConfigError(f"sweep.out: must be a folder name, got {out_text!r}")
    # one rule: paths in a sweep file are relative to the file (base, init and out);
    # --out on the command line is relative to the working directory
    out_dir = Path(out_text) if out is not None or Path(out_text).is_absolute() \
        else path.parent / out_text
    keys = list(grid)
    runs = []
    for i, combo in enumerate(itertools.product(*(grid[k] for k in keys), seeds)):
        params = dict(zip(keys + ["seed"], combo))
        cfg = json.loads(json.dumps(base))
        try:
            for k, v in list(fixed.items()) + list(params.items()):   # values, never TOML text
                set_value(cfg, k, v)
            if isinstance(cfg.get("init"), str) and cfg["init"] \
                    and not Path(cfg["init"]).is_absolute():
                cfg["init"] = str((path.parent / cfg["init"]).absolute())
            conf = config_from_dict(cfg)
            if conf.init:                      # the file is read and checked now, too
                from .runner import initial_state

                initial_state(conf)
        except ConfigError as exc:
            raise ConfigError(f"sweep run {params}: {exc}") from None
        except ValueError as exc:
            raise ConfigError(f"sweep run {params}: {str(exc).splitlines()[0]}") from None
        name = f"run{i:04d}_" + "_".join(f"{_safe(k)}={_safe(v)}" for k, v in params.items())
        runs.append((name, params, cfg))
    return Sweep(out_dir, keys + ["seed"], runs, tpw)


def summary_row(manifest: dict[str, Any]) -> dict[str, Any]:
    """The sweep.csv fields of one finished run, from its manifest."""
    s = manifest.get("summary", {})
    first = s.get("settling_step", {})
    cons = s.get("consensus_steps", {})
    fin = s.get("final", {})
    errs = [v for k, v in fin.items()
            if (layer_of_column(k) or ("",))[0] == "max" and isinstance(v, float)]
    r = manifest.get("layer_distances") or []
    rel = [fin[layer_column("max", m)] / rm for m, rm in enumerate(r, start=1)
           if isinstance(fin.get(layer_column("max", m)), float)]
    return {"status": manifest.get("status"), "steps": manifest.get("steps"),
            "layer1_err_2pct": first.get("layer1_err_2pct"),
            "all_layers_err_2pct": first.get("all_layers_err_2pct"),
            "at_rest": first.get("at_rest"),
            "yaw_spread_3deg": first.get("yaw_spread_3deg"),
            "yaw_spread_0.1deg": first.get("yaw_spread_0.1deg"),
            "consensus_steps_3deg": cons.get("yaw_spread_3deg"),
            "consensus_steps_0.1deg": cons.get("yaw_spread_0.1deg"),
            "final_err_max_l1": fin.get(layer_column("max", 1)),
            "final_err_max": max(errs) if errs else None,
            "final_err_max_rel": max(rel) if rel else None,
            "min_dist_over_run": s.get("min_dist_over_run"),
            "wall_time_s": manifest.get("wall_time_s")}


FINISHED = ("completed", "diverged")


def existing_run(out: Path, cfg: Any) -> str | None:
    """What a planned run directory holds: None (nothing), 'same' (this config's run),
    or raises ConfigError when it holds a run of another config."""
    from .config import same_config

    if not out.exists() or not any(out.iterdir()):
        return None
    cfg_path = out / "config.toml"
    if cfg_path.is_file() and not same_config(cfg_path, cfg):
        raise ConfigError(f"sweep: {out} holds a run of another config (the base or [set] "
                          "changed since); choose another out, or move that run away")
    return "same"


def run_one(task: dict[str, Any]) -> dict[str, Any]:
    """Worker: run one config in this process (initialising Taichi here); returns its row.

    Never deletes a run (see the module docstring): a finished run of the same
    config is skipped, an interrupted one resumed, an unfinished one without a
    checkpoint moved aside and run again.
    """
    from .io import read_json

    out = Path(task["out"])
    man_path = out / "manifest.json"
    want = config_from_dict(task["config"])
    from .backend import init_backend
    from .runner import resume, run

    if existing_run(out, want) is not None:
        man = read_json(man_path) if man_path.is_file() else {}
        if man.get("status") in FINISHED:
            return {"name": task["name"], "skipped": True, **summary_row(man)}
        init_backend(task.get("arch", "cpu"), task["threads"])
        if man.get("status") == "interrupted" and (out / "checkpoint.npz").is_file():
            resume(out, threads=task["threads"], raise_signals=False)
            return {"name": task["name"], "skipped": False, **summary_row(read_json(man_path))}
        from .rundir import RunLock

        lock = RunLock(out, "sweep", write_pid=False)     # refuses one a live run holds
        k = 0
        while out.with_name(f"{out.name}.stale-{k}").exists():
            k += 1
        out.rename(out.with_name(f"{out.name}.stale-{k}"))   # kept, not deleted
        lock.release()
    init_backend(task.get("arch", "cpu"), task["threads"])
    run(config_from_dict(task["config"]), out, arch=task.get("arch", "cpu"),
        threads=task["threads"], raise_signals=False)
    return {"name": task["name"], "skipped": False, **summary_row(read_json(man_path))}


def _write_csv(path: Path, sweep: Sweep, rows: dict[str, dict[str, Any]]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["run"] + sweep.params + SUMMARY_FIELDS)
    for name, params, _ in sweep.runs:
        if name in rows:
            r = rows[name]
            w.writerow([name] + [params[p] for p in sweep.params]
                       + ["" if r.get(f) is None else r.get(f) for f in SUMMARY_FIELDS])
    atomic_write_text(path, buf.getvalue())


#: the signals a local sweep passes its SIGINT / SIGTERM on as, to its workers: they only
#: ask a run to stop (:func:`taichi_swarm.signals.stop_only_signals`), so that a worker a
#: terminal's Ctrl-C has reached too still counts one interrupt, not two ("at once")
PASSED_ON = {"SIGINT": "SIGUSR1", "SIGTERM": "SIGUSR2"}


def _ignore_sigint() -> None:
    """Pool workers ignore SIGINT between runs (a run installs its own handler and
    stops cleanly, resumable); the parent decides what an interrupt means, and passes
    it on as :data:`PASSED_ON`'s signals."""
    import signal

    from .signals import stop_only_signals

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    stop_only_signals({getattr(signal, v): k for k, v in PASSED_ON.items()})


def _local(tasks: list[dict], workers: int) -> Iterable[dict]:
    import multiprocessing as mp
    import signal
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    passed_on = [getattr(signal, v) for v in PASSED_ON.values()]
    # the workers inherit these ignored from their start on (one still starting up is not
    # ended by them); in a worker a run's relay takes them
    old = {s: signal.signal(s, signal.SIG_IGN) for s in passed_on}
    ex = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                             initializer=_ignore_sigint)
    signalled: list[int] = []

    def on_signal(signum: int, frame: Any) -> None:
        """The first SIGINT or SIGTERM to the sweep stops it (no new run starts) and is
        passed on to every worker (:data:`PASSED_ON`): its run stops at the end of its
        step with a checkpoint, also where the signal reached the worker itself (a
        terminal's Ctrl-C); a worker between runs ignores it. Each later one is passed
        on again (a worker that was starting a run stops it then; passed on, a signal
        never stops a run at once: a terminal's second Ctrl-C, which reaches the workers
        themselves, does)."""
        first = not signalled
        signalled.append(signum)
        passed = getattr(signal, PASSED_ON[signal.Signals(signum).name])
        procs = getattr(ex, "_processes", None) or {}     # (pid -> Process)
        for proc in list(procs.values()):
            try:
                os.kill(proc.pid, passed)
            except (OSError, AttributeError):
                pass
        if first:
            raise KeyboardInterrupt

    # (installed even where SIGINT came in ignored, as a run installs its own)
    old.update({s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)})
    pending = list(tasks)
    running: set = set()
    try:
        # at most one task per worker in flight: an interrupt leaves nothing queued
        while pending or running:
            while pending and len(running) < workers:
                running.add(ex.submit(run_one, pending.pop(0)))
            done, running = wait(running, return_when=FIRST_COMPLETED)
            for f in done:
                yield f.result()
    finally:   # on an interrupt no new run starts; the running ones write their checkpoints
        signalled.append(0)                   # (a signal now is passed on, not raised)
        ex.shutdown(wait=True, cancel_futures=True)     # (the stopping runs checkpoint)
        for s, h in old.items():
            signal.signal(s, h)


def _dask(tasks: list[dict], workers: int, address: str | None) -> Iterable[dict]:
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise ValueError("--executor dask: needs dask[distributed]: "
                         "pip install 'taichi_swarm[dask]'") from None
    cluster = None
    if address:
        client = Client(address)
    else:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=None)
        client = Client(cluster)
    try:
        futs = client.map(run_one, tasks, pure=False)
        for f in as_completed(futs):
            yield f.result()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _ray(tasks: list[dict], workers: int, address: str | None, threads: int) -> Iterable[dict]:
    try:
        import ray
    except ImportError:
        raise ValueError("--executor ray: needs ray: pip install 'taichi_swarm[ray]'") from None
    ray.init(address=address, ignore_reinit_error=True,
             **({} if address else {"num_cpus": workers * threads}))
    remote = ray.remote(num_cpus=threads)(run_one)
    pending = [remote.remote(t) for t in tasks]
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        yield ray.get(done[0])


def foreign_rows(csv_path: Path, names: list[str]) -> None:
    """ConfigError when ``csv_path`` (an out folder's sweep.csv) lists runs that are not
    among ``names`` (another sweep's, or a wider grid's): this sweep would write its own
    rows over them."""
    if not csv_path.is_file():
        return
    try:
        with open(csv_path, newline="") as fh:
            listed = [r.get("run") for r in csv.DictReader(fh)]
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ConfigError(f"sweep: {csv_path} cannot be read ({exc}); choose another out, "
                          "or move it away") from None
    ours = set(names)
    other = [r for r in listed if r not in ours]
    if other:
        raise ConfigError(f"sweep: {csv_path} lists {len(other)} runs this sweep does not have "
                          f"(first: {other[0]}), another sweep's or a wider grid's: it would "
                          "be written over; choose another out, or move it away")


def check_executor(executor: str, address: str | None) -> None:
    """ValueError (one line) unless ``executor`` can run here: its library is installed, and
    ``address`` (a cluster's) is given only to dask or ray."""
    import importlib.util

    if executor not in ("local", "dask", "ray"):
        raise ValueError(f"--executor: must be local, dask or ray, got {executor!r}")
    if executor == "local" and address:
        raise ValueError(f"--address: only with --executor dask or ray, got {address!r} "
                         "with the local executor")
    if executor == "dask" and (importlib.util.find_spec("dask") is None
                               or importlib.util.find_spec("distributed") is None):
        raise ValueError("--executor dask: needs dask[distributed]: "
                         "pip install 'taichi_swarm[dask]'")
    if executor == "ray" and importlib.util.find_spec("ray") is None:
        raise ValueError("--executor ray: needs ray: pip install 'taichi_swarm[ray]'")


def run_sweep(path: str | Path, executor: str = "local", address: str | None = None,
              workers: int = 0, threads_per_worker: int | None = None,
              out: str | Path | None = None, arch: str = "cpu",
              on_row: Callable[[dict], None] | None = None) -> Path:
    """Run (or resume) a sweep; returns the path of its sweep.csv."""
    from .backend import checked_threads

    if threads_per_worker == 0 and not isinstance(threads_per_worker, bool):
        threads_per_worker = None                  # (0: the sweep file's value)
    checked_threads(threads_per_worker, "threads_per_worker", low=1, none_ok=True)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
        raise ValueError(f"workers: must be a whole number >= 0 (0 = one per "
                         f"threads_per_worker cores), got {workers!r}")
    sweep = load_sweep(path, out)
    check_executor(executor, address)
    threads = threads_per_worker or sweep.threads_per_worker
    workers = workers or max(1, (os.cpu_count() or 1) // threads)
    for name, _, cfg in sweep.runs:          # a conflict stops the sweep before any run
        if (sweep.out / name).exists() and not (sweep.out / name).is_dir():
            raise ConfigError(f"sweep.out: {sweep.out / name} exists and is not a directory "
                              "(the folder of one of the sweep's runs)")
        existing_run(sweep.out / name, config_from_dict(cfg))
    if (sweep.out / "sweep.csv").exists() and not (sweep.out / "sweep.csv").is_file():
        raise ConfigError(f"sweep.out: {sweep.out / 'sweep.csv'} exists and is not a file")
    foreign_rows(sweep.out / "sweep.csv", [name for name, _, _ in sweep.runs])
    from .rundir import enclosing_run, make_dir

    enclosing_run(sweep.out / "sweep.csv", "sweep.out")
    make_dir(sweep.out, "sweep.out")
    tasks = [{"name": name, "out": str((sweep.out / name).resolve()), "config": cfg,
              "threads": threads, "arch": arch} for name, _, cfg in sweep.runs]
    csv_path = sweep.out / "sweep.csv"
    rows: dict[str, dict[str, Any]] = {}
    if executor == "local":
        results = _local(tasks, workers)
    elif executor == "dask":
        results = _dask(tasks, workers, address)
    else:
        results = _ray(tasks, workers, address, threads)
    for row in results:
        rows[row["name"]] = row
        _write_csv(csv_path, sweep, rows)
        if on_row is not None:
            on_row(row)
    return csv_path
