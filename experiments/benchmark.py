"""Benchmark: time per controller step against n, and against a numpy + cKDTree step.

    python experiments/benchmark.py                       # n = 1e4, 1e5, 1e6 on the CPU
    python experiments/benchmark.py --n 1e4 1e5 --threads 2 --out runs/bench-2t
    python experiments/benchmark.py --arch cuda --n 1e6 1e7 --no-reference --out runs/bench-gpu
    python experiments/benchmark.py --n 262144 --N0 1 2 3 4 --start paper dense far
        --no-reference --out runs/bench-starts                 # (one command)
    python experiments/benchmark.py --dim 2 3 --n 1e6 --N0 2 3 --out runs/bench-3d
    python experiments/benchmark.py --topology-only --n 1e6 1e7 --N0 2 3 4 5 --out runs/bench-topo

(each with its own ``--out``: a folder that holds a benchmark already is refused)

Each row (an n, N0, start and dim) is measured in its own process, after a
process of its own has compiled its kernels into an empty cache and timed the
first step; the numpy reference runs in a third. A row reports:

- ``ms_step``: one full step (grid rebuild, every layer, obstacles,
  integration, yaw consensus at the top layer) plus the metrics of a logged
  step amortised over ``--log-every`` steps, after warm-up (without the
  proximity-graph columns, ``output.proximity = "no"``): the mean of ``--reps``
  steps rounded up to whole logging periods, so that one in ``--log-every`` of
  them is logged (``--reps 5`` times 10 steps);
- ``grid_builds``: the share of those steps that built the neighbour grid (with
  ``--grid-slack`` > 0 the others kept the last one: the config's ``grid_slack``);
- ``ms_plain_step`` and ``ms_metrics``: a step without metrics, and what a
  logged step's metrics add to it: medians over ``--reps`` more steps, each of
  which computes its forces twice on the same state, alone and with the metrics,
  each building the grid (a sync after each part, so on a GPU these include the
  waits ``ms_step`` hides); with ``--grid-slack`` > 0, ``ms_kept_grid_step``: the
  plain step when the grid is kept (forces a third time on the same state: the
  check that the grid still serves instead of a build), what a step costs once
  the swarm moves slowly;
- ``ref_ms_step``: the same step in vectorised numpy + scipy cKDTree
  (``taichi_swarm.reference.NumpyStepper`` and ``reference.yaw_step``);
- ``topology_s``: building the multi-layer graph; ``tightness`` and
  ``greedy_tightness``: mean distance to the subgroup centroid of our grouping
  and of greedy nearest-neighbour grouping (n <= 1e5);
- ``first_step_cold_s`` and ``first_step_warm_s``: the first step (a logged one)
  including kernel compilation, with Taichi's offline cache empty (a new cache folder
  per row, in a process that stops after that step) and then holding that row's
  kernels (the process that measures the rest);
- ``peak_rss_mb``: peak resident memory of the measuring process (its first step's
  kernels come from the cache; it compiles those of a step without metrics);
- ``compiled_while_timed``: kernel instances compiled (or loaded from the cache)
  during the timed steps, after the warm-up; 0 unless the run reached a kernel
  variant its first steps did not use, whose compile the step figures then include
  (the printed row says so).

``--topology-only`` builds the layer graph alone (no kernels, no reference step):
``layers``, ``topology_s``, ``tightness`` (and ``greedy_tightness``, as above) and
``peak_rss_mb`` (the process's peak: imports, the initial state and the build) per n, N0
and start.

``--N0`` takes several values (groups of N0 + 1 UAVs, or of 2 and 3 for N0 = 1), ``--start``
several starts, each measured at every n: ``paper`` (the paper's density, the
default), ``dense`` (``--dense-factor`` times the paper's density, 100 by
default: about 54 UAVs within r_1 of each; its first steps fling UAVs apart, so
it is timed after ``--dense-warmup`` steps) and ``far`` (the paper's start with
1% of the UAVs moved ten swarm sides away along each axis). A step's cost
should depend on n and the local density only: ``far`` should cost what
``paper`` costs, ``dense`` what its density costs. ``--dim`` takes 2 (the plane)
and/or 3 (space: the paper's density in volume terms, a cube; the reference
step is the same numpy + cKDTree code in 3-D).

Writes ``benchmark.csv`` into ``--out`` (``runs/benchmark`` by default), a row as soon
as it is measured, so an interrupted or failed benchmark keeps its rows, and at the
end ``benchmark.png`` (log-log; not for ``--topology-only``). A folder that already
holds a ``benchmark.csv`` is refused: give each benchmark its own ``--out``.
"""

from __future__ import annotations

import argparse
import csv
import io
import itertools
import json
import math
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from taichi_swarm.backend import ARCHES
from taichi_swarm.config import MAX_N0
from taichi_swarm.io import atomic_write_bytes

FIELDS = ["n", "dim", "N0", "start", "layers", "ms_step", "grid_builds", "ms_plain_step",
          "ms_metrics", "ms_kept_grid_step",
          "uav_steps_per_s", "ref_ms_step", "speedup", "topology_s",
          "tightness", "greedy_tightness", "first_step_cold_s", "first_step_warm_s",
          "peak_rss_mb", "compiled_while_timed", "arch", "threads", "grid_slack"]


PAPER_DENSITY = 27 / 25.0 ** 2          # UAVs per m^2


def start_state(cfg, start: str):
    """The initial state of a benchmark start (see the module docstring)."""
    from taichi_swarm.runner import initial_state
    from taichi_swarm.state import InitialState

    st = initial_state(cfg)
    if start == "far":
        x = st.x.copy()
        x[: max(1, cfg.n // 100)] += 10.0 * cfg.scatter_side
        st = InitialState(x, st.v, st.psi, 0)
    return st


def timed_steps(reps: int, log_every: int) -> int:
    """Steps the main figure times: ``reps`` rounded up to whole logging periods, so
    that exactly one in ``log_every`` of them is a logged step."""
    return -(-reps // log_every) * log_every


def worker(n: int, arch: str, threads: int, log_every: int, reps: int, greedy: bool,
           N0: int = 2, start: str = "paper", dense_factor: float = 100.0,
           dense_warmup: int = 10, dim: int = 2, topology_only: bool = False,
           grid_slack: float = 0.0, first_step_only: bool = False) -> dict:
    """Measure one n in this process; returns a row of FIELDS (``first_step_only``: up
    to the first step's time, ``first_step_s``)."""
    import taichi as ti

    from taichi_swarm import reference as ref
    from taichi_swarm.backend import init_backend
    from taichi_swarm.config import config_from_dict
    from taichi_swarm.simulation import Engine
    from taichi_swarm.topology import build_topology, subgroup_tightness

    be = None if topology_only else init_backend(arch, threads)
    d: dict = {"n": n, "N0": N0, "dim": dim, "grid_slack": grid_slack,
               "output": {"proximity": "no"}}   # as before the proximity columns
    if start == "dense":
        d["density"] = dense_factor * (PAPER_DENSITY if dim == 2 else PAPER_DENSITY ** 1.5)
    cfg = config_from_dict(d)
    st = start_state(cfg, start)
    t = time.perf_counter()
    topo = build_topology(st.x, cfg.N0)
    topo_s = time.perf_counter() - t
    row: dict = {"n": n, "dim": dim, "N0": N0, "start": start, "layers": topo.n_layers, "topology_s": round(topo_s, 3),
                 "arch": "-" if be is None else arch, "threads": "-" if be is None else be.threads,
                 "grid_slack": grid_slack}
    if not first_step_only:
        row["tightness"] = round(subgroup_tightness(st.x, topo.subgroup_of_ids()), 4)
    if greedy and n <= 100_000 and not first_step_only:
        row["greedy_tightness"] = round(subgroup_tightness(
            st.x, ref.greedy_nn_grouping(st.x, cfg.N0 + 1)), 4)
    if topology_only:
        row["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
        return row
    sim = Engine(cfg, st, topology=topo)
    L = sim.L

    def step(with_metrics: bool) -> None:
        sim.compute_forces(with_metrics=with_metrics)
        if with_metrics:
            sim.metrics()
        sim.integrate()
        sim.heading_step(L)

    t = time.perf_counter()
    step(True)
    ti.sync()
    row["first_step_s"] = round(time.perf_counter() - t, 3)
    if first_step_only:
        sim.release()
        return row
    for _ in range(dense_warmup if start == "dense" else 3):
        step(False)
    ti.sync()

    def compiled() -> int:        # kernel instances this process has compiled or loaded
        return sum(len(k.compiled_kernels) for k in ti.lang.impl.get_runtime().kernels)

    before = compiled()
    builds = sim.grid_builds
    steps = timed_steps(reps, log_every)
    t = time.perf_counter()
    for k in range(steps):
        step(k % log_every == 0)
    ti.sync()
    ms = (time.perf_counter() - t) / steps * 1e3
    row["ms_step"] = round(ms, 3)
    row["grid_builds"] = round((sim.grid_builds - builds) / steps, 3)
    row["uav_steps_per_s"] = round(n / ms * 1e3)
    plain, metrics, kept = [], [], []   # per step, on the same state: the forces alone,
    grid = sim.fields.grid              # again with the metrics (their cost: the
    for _ in range(reps):               # difference), both building the grid, and (with a
        grid.kept_for = None            # slack) a third time alone with the grid kept
        t0 = time.perf_counter()
        sim.compute_forces(with_metrics=False)
        ti.sync()
        t1 = time.perf_counter()
        grid.kept_for = None
        sim.compute_forces(with_metrics=True)
        sim.metrics()
        ti.sync()
        t2 = time.perf_counter()
        built = sim.grid_builds
        if grid_slack > 0:
            sim.compute_forces(with_metrics=False)
            ti.sync()
        t3 = time.perf_counter()
        sim.integrate()
        sim.heading_step(L)
        ti.sync()
        t4 = time.perf_counter()
        plain.append((t1 - t0) + (t4 - t3))
        metrics.append((t2 - t1) - (t1 - t0))
        if grid_slack > 0 and sim.grid_builds == built:   # (kept: the grid has room)
            kept.append((t3 - t2) + (t4 - t3))
    row["ms_plain_step"] = round(float(np.median(plain)) * 1e3, 3)
    row["ms_metrics"] = round(float(np.median(metrics)) * 1e3, 3)
    if kept:
        row["ms_kept_grid_step"] = round(float(np.median(kept)) * 1e3, 3)
    row["compiled_while_timed"] = compiled() - before
    sim.release()
    row["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    return row


def reference_worker(n: int, log_every: int, N0: int = 2, dim: int = 2) -> dict:
    """The same step in numpy + cKDTree (its own process, so the engine's memory is its own)."""
    from taichi_swarm import reference as ref
    from taichi_swarm.config import config_from_dict
    from taichi_swarm.metrics import level_centroids
    from taichi_swarm.runner import initial_state
    from taichi_swarm.topology import build_topology

    cfg = config_from_dict({"n": n, "N0": N0, "dim": dim})
    st = initial_state(cfg)
    topo = build_topology(st.x, cfg.N0)
    L = topo.n_layers
    m = cfg.model
    r = cfg.layer_distances(L)
    stp = ref.NumpyStepper(topo, r, m.zeta, m.eta, m.r0, m.k1, m.dt, m.d_clamp)
    x = st.x[topo.order].copy()
    v = np.zeros_like(x)
    psi = st.psi[topo.order].copy()
    reps = 3 if n <= 100_000 else 1
    x, v = stp.step(x, v)
    t = time.perf_counter()
    for _ in range(reps):
        x, v = stp.step(x, v)
        psi, _ = ref.yaw_step(topo, psi, L, cfg.consensus.kappa, np.radians(3.6))
    step_s = (time.perf_counter() - t) / reps
    # the metrics of a logged step, amortised: centroids, errors, speeds, yaw statistics
    t = time.perf_counter()
    level_centroids(topo, x)
    np.linalg.norm(v - v.mean(0), axis=1).max()
    np.arctan2(np.sin(psi).sum(), np.cos(psi).sum())
    metrics_s = time.perf_counter() - t
    return {"ref_ms_step": round((step_s + metrics_s / log_every) * 1e3, 3)}


def run_worker(n: int, args: argparse.Namespace, cache: str | None, mode: str = "engine",
               N0: int = 2, start: str = "paper", dim: int = 2,
               first_step_only: bool = False) -> dict:
    env = dict(os.environ)
    if cache is not None:
        env["TI_OFFLINE_CACHE_FILE_PATH"] = cache
    cmd = [sys.executable, __file__, "--worker", str(n), "--arch", args.arch, "--threads",
           str(args.threads), "--log-every", str(args.log_every), "--reps", str(args.reps),
           "--mode", mode, "--N0", str(N0), "--start", start, "--dense-factor",
           str(args.dense_factor), "--dense-warmup", str(args.dense_warmup), "--dim", str(dim),
           "--grid-slack", str(args.grid_slack)]
    if args.no_greedy:
        cmd.append("--no-greedy")
    if args.topology_only:
        cmd.append("--topology-only")
    if first_step_only:                  # (the layer graph's tightness is not wanted)
        cmd += ["--first-step-only", "--no-greedy"]
    p = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if p.returncode != 0:
        how = (f"killed by signal {-p.returncode}" if p.returncode < 0
               else f"exit status {p.returncode}")
        last = [ln.strip() for ln in p.stderr.splitlines() if ln.strip()][-1:]
        raise BenchmarkFailed(f"the {mode} measurement of n={n}, N0={N0}, {start} start, "
                              f"{dim}-D failed ({how})" + (f": {last[0]}" if last else ""))
    return json.loads(p.stdout.strip().splitlines()[-1])


def argument_problem(args: argparse.Namespace) -> str | None:
    """A one-line description of the first bad command-line value, or None."""
    for nf in args.n:
        if not (math.isfinite(nf) and nf == int(nf) and 1 <= nf <= 1e8):
            return f"--n: every size must be an integer in [1, 1e8], got {nf:g}"
    for N0 in args.N0:
        if not 1 <= N0 <= MAX_N0:
            return f"--N0: every value must be an integer in [1, {MAX_N0}], got {N0}"
    if args.threads < 0:
        return f"--threads: must be >= 0 (0: every core), got {args.threads}"
    if args.log_every < 1:
        return f"--log-every: must be >= 1, got {args.log_every}"
    if args.reps < 1:
        return f"--reps: must be >= 1, got {args.reps}"
    if not (math.isfinite(args.dense_factor) and args.dense_factor > 0):
        return f"--dense-factor: must be > 0, got {args.dense_factor:g}"
    if args.dense_warmup < 0:
        return f"--dense-warmup: must be >= 0, got {args.dense_warmup}"
    if not 0.0 <= args.grid_slack <= 1.0:
        return f"--grid-slack: must be in [0, 1] (the config's grid_slack), got {args.grid_slack:g}"
    if args.worker is None:
        out = Path(args.out)
        if out.exists() and not out.is_dir():
            return f"--out: {out} exists and is not a folder"
        if (out / "benchmark.csv").exists():
            return (f"--out: {out} already holds a benchmark.csv (a benchmark, finished or "
                    "not, is never written over: choose a new --out)")
        try:                                   # a folder this benchmark can write into
            out.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryFile(dir=out):
                pass
        except OSError as e:
            return f"--out: cannot write into {out} ({e.strerror or e})"
    return None


def write_rows(path: Path, rows: list[dict]) -> None:
    """benchmark.csv with the rows so far, replaced atomically (after every row, so an
    interrupted benchmark keeps what it measured)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=FIELDS, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: r.get(k, "") for k in FIELDS})
    try:
        atomic_write_bytes(path, buf.getvalue().encode())
    except OSError as e:
        raise BenchmarkFailed(f"cannot write {path}: {e.strerror or e}") from e


def rows_written(path: Path) -> int:
    """The rows a benchmark.csv holds (0 if there is none)."""
    try:
        with open(path, newline="") as fh:
            return sum(1 for _ in csv.DictReader(fh))
    except OSError:
        return 0


class BenchmarkFailed(Exception):
    """A measurement process failed, or benchmark.csv could not be written; the message
    says which and why, in one line."""


def main(argv: list[str] | None = None) -> int:
    from taichi_swarm.cli import real_number, script_parser, thread_count, whole_number

    ap = script_parser(description="taichi_swarm benchmark: time per controller step "
                                 "against n, next to a numpy + cKDTree step")
    ap.add_argument("--n", nargs="+", type=whole_number(1), default=[1e4, 1e5, 1e6],
                    help="swarm sizes, integers in [1, 1e8] (1e6 is read as 1000000; "
                         "default: 1e4 1e5 1e6)")
    ap.add_argument("--arch", default="cpu", choices=list(ARCHES),
                    help="Taichi backend (default: cpu; gpu picks any GPU backend)")
    ap.add_argument("--threads", type=thread_count, default=0,
                    help="CPU threads, >= 0 (0, the default: every core)")
    ap.add_argument("--log-every", type=whole_number(1), default=10,
                    help="a logged step (metrics) every this many steps, >= 1 (default: 10)")
    ap.add_argument("--reps", type=whole_number(1), default=20,
                    help="timed steps per figure, >= 1 (default: 20; the main figure's "
                         "rounded up to a multiple of --log-every)")
    ap.add_argument("--no-reference", action="store_true",
                    help="skip the numpy + cKDTree step (it takes about a second per step "
                         "at 10^6 UAVs)")
    ap.add_argument("--no-greedy", action="store_true",
                    help="skip the greedy nearest-neighbour grouping that the tightness "
                         "column is compared with (n <= 1e5)")
    ap.add_argument("--N0", nargs="+", type=whole_number(1), default=[2],
                    help=f"N0 values, integers in [1, {MAX_N0}]: groups of N0 + 1 UAVs "
                         "(default: 2)")
    ap.add_argument("--start", nargs="+", default=["paper"], choices=["paper", "dense", "far"],
                    help="starts: the paper's density, --dense-factor times it, or 1%% of "
                         "the UAVs ten swarm sides away (default: paper)")
    ap.add_argument("--dense-factor", type=real_number(0, above=True), default=100.0,
                    help="the dense start's density over the paper's, > 0 (default: 100)")
    ap.add_argument("--dense-warmup", type=whole_number(0), default=10,
                    help="steps before a dense start is timed, >= 0 (default: 10)")
    ap.add_argument("--dim", nargs="+", type=int, default=[2], choices=[2, 3],
                    help="dimensions: 2 (the plane), 3 (space)")
    ap.add_argument("--grid-slack", type=real_number(0), default=0.0,
                    help="the config's grid_slack (0, the default: the grid built every step)")
    ap.add_argument("--topology-only", action="store_true",
                    help="time the layer-graph build alone")
    ap.add_argument("--out", default="runs/benchmark",
                    help="folder for benchmark.csv and benchmark.png; one that already holds "
                         "a benchmark.csv is refused (default: runs/benchmark)")
    ap.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--mode", default="engine", help=argparse.SUPPRESS)
    ap.add_argument("--first-step-only", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    problem = argument_problem(args)
    if problem:
        ap.error(problem)
    if args.worker is not None:
        if args.mode == "reference":
            row = reference_worker(args.worker, args.log_every, args.N0[0], args.dim[0])
        else:
            row = worker(args.worker, args.arch, args.threads, args.log_every, args.reps,
                         not args.no_greedy, args.N0[0], args.start[0], args.dense_factor,
                         args.dense_warmup, args.dim[0], args.topology_only, args.grid_slack,
                         args.first_step_only)
        print(json.dumps(row))
        return 0
    out = Path(args.out)
    rows: list[dict] = []
    try:
        measure(args, out, rows)
    except (BenchmarkFailed, KeyboardInterrupt) as e:
        why = "interrupted" if isinstance(e, KeyboardInterrupt) else str(e)
        done = rows_written(out / "benchmark.csv")
        kept = (f"; {out / 'benchmark.csv'} keeps the {done} "
                f"row{'s' if done != 1 else ''} measured before it" if done else "")
        print(f"benchmark.py: {why}{kept}", file=sys.stderr)
        return 130 if isinstance(e, KeyboardInterrupt) else 1
    if args.topology_only:
        print(f"machine: {platform.machine()}, {os.cpu_count()} cpus; wrote {out}/benchmark.csv")
        return 0
    for a, b in zip(rows[:-1], rows[1:]):
        if (a["dim"], a["N0"], a["start"]) == (b["dim"], b["N0"], b["start"]):
            ratio = (b["ms_step"] / b["n"]) / (a["ms_step"] / a["n"])
            print(f"N0={a['N0']} {a['start']}: time per UAV, n={b['n']:.0e} vs "
                  f"n={a['n']:.0e}: x{ratio:.2f}")
    for r in rows:
        base = next((p for p in rows if p["start"] == "paper" and p["n"] == r["n"]
                     and p["N0"] == r["N0"] and p["dim"] == r["dim"]), None)
        if r["start"] != "paper" and base is not None:
            print(f"N0={r['N0']} n={r['n']:.0e}: {r['start']} start x{r['ms_step'] / base['ms_step']:.2f}"
                  " the paper start's step")
    _plot(rows, out / "benchmark.png")
    print(f"machine: {platform.machine()}, {os.cpu_count()} cpus; wrote {out}/benchmark.csv, .png")
    return 0


def measure(args: argparse.Namespace, out: Path, rows: list[dict]) -> None:
    """Every (dim, N0, start, n) of the command line, each in its own process; each row
    goes into ``rows`` and ``out``/benchmark.csv as soon as it is measured."""
    for dim, N0, start in itertools.product(args.dim, args.N0, args.start):
        for nf in args.n:
            n = int(nf)
            if args.topology_only:
                row = run_worker(n, args, None, N0=N0, start=start, dim=dim)
                rows.append(row)
                write_rows(out / "benchmark.csv", rows)
                print(f"n={n:>9} dim={dim} N0={N0} {start}: {row['layers']} layers, "
                      f"topology {row['topology_s']:.2f} s, tightness {row['tightness']} m, "
                      f"peak RSS {row['peak_rss_mb']:.0f} MB", flush=True)
                continue
            with tempfile.TemporaryDirectory() as cache:   # this row's kernels alone
                cold = run_worker(n, args, cache, N0=N0, start=start, dim=dim,
                                  first_step_only=True)      # compiles them into it
                row = run_worker(n, args, cache, N0=N0, start=start, dim=dim)  # warm
            row["first_step_cold_s"] = cold["first_step_s"]
            row["first_step_warm_s"] = row.pop("first_step_s")
            rows.append(row)                 # kept, should the reference step fail
            write_rows(out / "benchmark.csv", rows)
            if not args.no_reference and start == "paper":
                row.update(run_worker(n, args, None, mode="reference", N0=N0, dim=dim))
                row["speedup"] = round(row["ref_ms_step"] / row["ms_step"], 2)
                write_rows(out / "benchmark.csv", rows)
            print(_fmt_row(row), flush=True)


def _fmt_row(r: dict) -> str:
    ref = f"{r['ref_ms_step']:.1f} ms (x{r['speedup']:.1f})" if "ref_ms_step" in r else "-"
    return (f"n={r['n']:>9} dim={r['dim']} N0={r['N0']} {r['start']:<5} L={r['layers']:>2} {r['ms_step']:8.2f} ms/step "
            f"(plain {r['ms_plain_step']:.2f}, metrics +{r['ms_metrics']:.2f}, kept grid "
            f"{r.get('ms_kept_grid_step', '-')} ms; builds {r['grid_builds']}) "
            f"{r['uav_steps_per_s'] / 1e6:7.2f} M UAV-steps/s  ref {ref}  topo {r['topology_s']:.2f} s"
            f"  tight {r['tightness']}/{r.get('greedy_tightness', '-')}  rss {r['peak_rss_mb']} MB"
            f"  first step {r.get('first_step_cold_s', '')}/{r.get('first_step_warm_s', '')} s"
            + (f"  ({r['compiled_while_timed']} kernels compiled while timed: the step"
               " figures include their compile)" if r.get("compiled_while_timed") else ""))


def _plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for key in dict.fromkeys((r["N0"], r["start"], r["dim"]) for r in rows):
        sel = [r for r in rows if (r["N0"], r["start"], r["dim"]) == key]
        n = np.array([r["n"] for r in sel], float)
        ax.loglog(n, [r["ms_step"] for r in sel], "o-",
                  label=f"taichi_swarm {key[2]}-D N0={key[0]} {key[1]}")
        if all("ref_ms_step" in r for r in sel):
            ax.loglog(n, [r["ref_ms_step"] for r in sel], "s--",
                      label=f"numpy + cKDTree {key[2]}-D N0={key[0]}")
    n = np.array([r["n"] for r in rows], float)
    ax.loglog(np.sort(n), rows[0]["ms_step"] * np.sort(n) / rows[0]["n"], ":", color="0.6",
              label="linear in n")
    ax.set_xlabel("n (UAVs)")
    ax.set_ylabel("ms per step")
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    from taichi_swarm.cli import script_main

    raise SystemExit(script_main(main))
