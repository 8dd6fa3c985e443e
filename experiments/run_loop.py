"""What the run loop adds to a step: the same steps through the CLI's loop and as bare
Engine calls.

    python experiments/run_loop.py [--n 1048576] [--steps 400] [--pairs 4] [--threads 2]
                                   [--out runs/run_loop]

Both time steps 10 .. 10 + ``--steps`` of ``experiments/paper_n27.toml`` with ``n`` set
(the paper's density), formation only (consensus and migration off), a metrics row
every 10 steps and no checkpoints:

- ``runner``: :class:`taichi_swarm.runner.Runner`, the loop ``taichi-swarm run`` drives
  (phases, settling checks, the divergence guard, the logged rows and their CSV files),
  writing a run directory under ``--out``;
- ``engine``: bare :class:`taichi_swarm.simulation.Engine` calls, ``compute_forces``,
  ``metrics`` at every 10th step and ``integrate``.

Each measurement runs in a process of its own, the two kinds alternating ``--pairs``
times. Prints ms per step of each and writes ``run_loop.csv`` under ``--out`` (a row as
soon as it is measured; an ``--out`` that already holds one, or run directories, is
refused). The runner is timed as ``taichi-swarm run --quiet`` runs (no progress bar).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
COLUMNS = ["pair", "mode", "n", "steps", "threads", "ms_step"]
WARMUP = 10                    # steps before the timed ones (the first compiles)
LOG_EVERY = 10


def config(n: int, steps: int):
    import taichi_swarm as ts

    last = WARMUP + steps
    return ts.load_config(HERE / "paper_n27.toml", [
        f"n={n}", f"output.log_every={LOG_EVERY}", "output.checkpoint_every=0",
        "consensus.enabled=false", "migration.enabled=false",
        f"formation.min_steps={last}", f"formation.max_steps={last}"])


def measure(mode: str, n: int, steps: int, threads: int, run_dir: Path) -> float:
    """ms per step of steps WARMUP .. WARMUP + steps, in this process."""
    import taichi as ti

    cfg = config(n, steps)
    last = WARMUP + steps
    if mode == "runner":
        from taichi_swarm.runner import Runner

        r = Runner(cfg, run_dir, "cpu", threads, progress=False)
        r.setup()
        r.drive(until=lambda: r.engine.step_count >= WARMUP)
        ti.sync()
        t = time.perf_counter()
        r.drive(until=lambda: r.engine.step_count >= last)
        ti.sync()
        dt = time.perf_counter() - t
        r.drive()
        res = r.finish()
        if res.status != "completed":
            raise RuntimeError(f"the run ended {res.status}: {res.message}")
        return dt / steps * 1e3
    from taichi_swarm.backend import init_backend, run_threads
    from taichi_swarm.initial import starting_state
    from taichi_swarm.simulation import Engine

    init_backend("cpu", run_threads(threads, n))        # the threads the Runner takes
    eng = Engine(cfg, starting_state(cfg))

    def step(k: int) -> None:
        logged = k % LOG_EVERY == 0
        eng.compute_forces(with_metrics=logged)
        if logged:
            eng.metrics()
        eng.integrate(0.0)

    for k in range(WARMUP):
        step(k)
    ti.sync()
    t = time.perf_counter()
    for k in range(WARMUP, last):
        step(k)
    ti.sync()
    dt = time.perf_counter() - t
    eng.release()
    return dt / steps * 1e3


def swarm_size(text: str) -> int:
    """--n: a whole number of UAVs, '1e6' read as 1000000."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
    if not (v == v and abs(v) < 1e18) or v != int(v):
        raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}")
    return int(v)


def bad_arguments(args: argparse.Namespace) -> str | None:
    for name, low in (("n", 1), ("steps", 1), ("pairs", 1), ("threads", 0)):
        v = getattr(args, name)
        if v < low:
            return f"--{name}: must be >= {low}, got {v}"
    if args.n > 10 ** 8:
        return f"--n: must be <= 1e8, got {args.n}"
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        return f"--out: {out} is a file, not a folder"
    if (out / "run_loop.csv").exists():
        return f"--out: {out} already holds a run_loop.csv (choose another folder)"
    used = sorted(p.name for p in out.glob("run-*")) if out.is_dir() else []
    if used:
        return f"--out: {out} already holds run directories ({used[0]}; choose another folder)"
    return None


def main(argv: list[str] | None = None) -> int:
    from taichi_swarm.cli import script_parser, thread_count, whole_number

    ap = script_parser(description="what taichi-swarm's run loop adds to a step")
    ap.add_argument("--n", type=swarm_size, default=1048576,
                    help="swarm size (1e6 is read as 1000000; default 1048576)")
    ap.add_argument("--steps", type=whole_number(1), default=400, help="timed steps, >= 1 (default 400)")
    ap.add_argument("--pairs", type=whole_number(1), default=4,
                    help="runner/engine pairs of processes, >= 1 (default 4)")
    ap.add_argument("--threads", type=thread_count, default=2,
                    help="CPU threads, >= 0 (0: the Runner's choice; the csv keeps the value given)")
    ap.add_argument("--out", default="runs/run_loop", help="folder for run_loop.csv")
    ap.add_argument("--worker", choices=["runner", "engine"], help=argparse.SUPPRESS)
    ap.add_argument("--run-dir", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        ms = measure(args.worker, args.n, args.steps, args.threads, Path(args.run_dir))
        print(json.dumps({"ms_step": ms}))
        return 0
    bad = bad_arguments(args)
    if bad:
        print(f"run_loop.py: {bad}", file=sys.stderr)
        return 2
    from taichi_swarm.io import CsvLog

    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        log = CsvLog(out / "run_loop.csv", COLUMNS)
    except OSError as exc:
        print(f"run_loop.py: --out: cannot write into {out}: {exc.strerror or exc}",
              file=sys.stderr)
        return 2
    got: dict[str, list[float]] = {"runner": [], "engine": []}
    try:
        for pair in range(args.pairs):
            order = ("runner", "engine") if pair % 2 == 0 else ("engine", "runner")
            for mode in order:
                cmd = [sys.executable, __file__, "--worker", mode, "--n", str(args.n),
                       "--steps", str(args.steps), "--threads", str(args.threads),
                       "--run-dir", str(out / f"run-{pair}")]
                p = subprocess.run(cmd, capture_output=True, text=True)
                if p.returncode != 0:
                    tail = (p.stderr.strip().splitlines() or ["no output"])[-1]
                    print(f"run_loop.py: the {mode} measurement {pair} failed (the rows "
                          f"before it are kept): {tail}", file=sys.stderr)
                    return 1
                ms = json.loads(p.stdout.strip().splitlines()[-1])["ms_step"]
                got[mode].append(ms)
                log.write({"pair": pair, "mode": mode, "n": args.n, "steps": args.steps,
                           "threads": args.threads, "ms_step": round(ms, 3)})
                print(f"pair {pair}: {mode:6s} {ms:8.3f} ms/step", flush=True)
    except KeyboardInterrupt:
        print("run_loop.py: interrupted (the rows measured so far are kept)", file=sys.stderr)
        return 130
    finally:
        log.close()
    for mode, v in got.items():
        print(f"{mode}: {min(v):.3f}-{max(v):.3f} ms/step, median {statistics.median(v):.3f}")
    print(f"wrote {out / 'run_loop.csv'}")
    return 0


if __name__ == "__main__":
    from taichi_swarm.cli import script_main

    raise SystemExit(script_main(main))
