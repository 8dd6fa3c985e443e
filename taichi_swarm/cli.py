"""Command line: ``taichi-swarm run|resume|validate|plot|video|sweep ...``
(also ``python -m taichi_swarm``).

Exit status: 0 done, 2 bad input (one line on stderr naming the field),
3 the simulation diverged, 130 interrupted.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .config import ConfigError, load_config

PROG = "taichi-swarm"


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2
        print(f"{PROG}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def _fail(msg: str, code: int = 2) -> int:
    print(f"{PROG}: error: {msg}", file=sys.stderr)
    return code


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description="Multi-layer consensus control of large UAV swarms.")
    sub = p.add_subparsers(dest="cmd", required=True, parser_class=_Parser)
    r = sub.add_parser("run", help="run a config and write a run directory")
    r.add_argument("config", help="TOML config file")
    r.add_argument("--arch", default="cpu", help="Taichi backend: cpu (default), gpu, cuda, vulkan")
    r.add_argument("--threads", type=int, default=0, help="CPU threads (default: all cores)")
    r.add_argument("--seed", type=int, default=None, help="overrides the config's seed")
    r.add_argument("--out", default=None, help="run directory (default: runs/<config>-<time>)")
    r.add_argument("--init", default=None, help="start from this state file (.npz)")
    r.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field, e.g. --set n=1000 --set model.k1=3")
    r.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    r.add_argument("--debug", action="store_true", help="Taichi debug mode (bounds checks)")
    rs = sub.add_parser("resume", help="continue an interrupted run from its checkpoint")
    rs.add_argument("run_dir")
    rs.add_argument("--threads", type=int, default=None, help="CPU threads (default: the run's)")
    rs.add_argument("--quiet", action="store_true")
    v = sub.add_parser("validate", help="check a config without running it")
    v.add_argument("config")
    v.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    pl = sub.add_parser("plot", help="write PNG figures of a finished run")
    pl.add_argument("run_dir")
    sw = sub.add_parser("sweep", help="run a parameter sweep (resumes: finished runs are skipped)")
    sw.add_argument("sweep_file")
    sw.add_argument("--executor", default="local", choices=["local", "dask", "ray"])
    sw.add_argument("--address", default=None, help="scheduler address of a Dask or Ray cluster")
    sw.add_argument("--workers", type=int, default=0, help="parallel runs (default: cores/threads)")
    sw.add_argument("--threads-per-worker", type=int, default=None)
    sw.add_argument("--out", default=None, help="sweep folder (default: the file's 'out')")
    sw.add_argument("--arch", default="cpu")
    vd = sub.add_parser("video", help="turn a run's frames/ into an MP4 (needs the video extra)")
    vd.add_argument("run_dir")
    vd.add_argument("--fps", type=float, default=30.0)
    vd.add_argument("--out", default=None, help="MP4 path (default: RUN_DIR/video.mp4)")
    return p


def _load(args: argparse.Namespace):
    overrides = list(args.overrides)
    if getattr(args, "seed", None) is not None:
        overrides.append(f"seed={args.seed}")
    if getattr(args, "init", None):
        overrides.append(f'init="{Path(args.init).resolve()}"')
    return load_config(args.config, overrides)


def cmd_run(args: argparse.Namespace) -> int:
    from datetime import datetime

    from .runner import run

    cfg = _load(args)
    if args.threads < 0:
        raise ConfigError(f"--threads: must be >= 0, got {args.threads}")
    out = Path(args.out) if args.out else Path("runs") / (
        f"{Path(args.config).stem}-{datetime.now().strftime('%Y%m%d-%H%M%S')}")
    res = run(cfg, out, arch=args.arch, threads=args.threads,
              progress=False if args.quiet else None, debug=args.debug)
    return _finish(res, args.quiet)


def cmd_resume(args: argparse.Namespace) -> int:
    from .runner import resume

    res = resume(args.run_dir, threads=args.threads, progress=False if args.quiet else None)
    return _finish(res, args.quiet)


def _finish(res, quiet: bool) -> int:
    from .runner import EXIT_DIVERGED, EXIT_INTERRUPTED

    if not quiet:
        _print_summary(res)
    if res.status == "diverged":
        print(f"{PROG}: diverged: {res.message}", file=sys.stderr)
        return EXIT_DIVERGED
    if res.status == "interrupted":
        print(f"{PROG}: interrupted: {res.message}", file=sys.stderr)
        return EXIT_INTERRUPTED
    return 0


def _print_summary(res) -> None:
    s = res.summary
    print(f"run: {res.run_dir}  status: {res.status}  steps: {s.get('steps')}")
    fs = s["first_step"]
    cs = s["consensus_steps"]
    print("first step with: layer-1 error < 2% r1: {}, every layer < 2%: {}, "
          "yaw spread < 3 deg: {} (consensus step {}), < 0.1 deg: {} (consensus step {})".format(
              fs["layer1_err_2pct"], fs["all_layers_err_2pct"], fs["yaw_spread_3deg"],
              cs["yaw_spread_3deg"], fs["yaw_spread_0.1deg"], cs["yaw_spread_0.1deg"]))
    for f in s.get("faults", []):
        print(f"fault at step {f['step']}: {f['action']} {f['uavs']} UAVs -> recovered after "
              f"{f['steps_to_recover']} steps, min distance {f['min_dist_during_recovery']}")
    fin = s.get("final", {})
    errs = ", ".join(f"{k}={v:.3g}" for k, v in fin.items()
                     if k.startswith("err_max_l") and isinstance(v, float))
    if fin:
        print(f"final: {errs}, min_dist={fin['min_dist']:.3g} m, "
              f"yaw_spread={fin['yaw_spread_deg']:.3g} deg")


def cmd_validate(args: argparse.Namespace) -> int:
    from .runner import initial_state, plan_faults

    cfg = _load(args)
    plan_faults(cfg)
    if cfg.init:
        initial_state(cfg)
    print(f"{args.config}: ok (n={cfg.n}, N0={cfg.N0}, seed={cfg.seed})")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from .plot import plot_run

    for path in plot_run(args.run_dir):
        print(path)
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from .sweep import run_sweep

    if args.workers < 0:
        raise ConfigError(f"--workers: must be >= 0, got {args.workers}")
    if args.threads_per_worker is not None and args.threads_per_worker < 1:
        raise ConfigError(f"--threads-per-worker: must be >= 1, got {args.threads_per_worker}")

    def show(row: dict) -> None:
        what = "skipped (done)" if row.get("skipped") else row.get("status")
        print(f"{row['name']}: {what}", flush=True)

    path = run_sweep(args.sweep_file, args.executor, args.address, args.workers,
                     args.threads_per_worker, args.out, args.arch, on_row=show)
    print(path)
    return 0


def cmd_video(args: argparse.Namespace) -> int:
    from .frames import make_video

    print(make_video(args.run_dir, args.fps, args.out))
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        cmds = {"run": cmd_run, "resume": cmd_resume, "validate": cmd_validate, "plot": cmd_plot,
                "video": cmd_video, "sweep": cmd_sweep}
        return cmds[args.cmd](args)
    except (ConfigError, ValueError) as exc:
        return _fail(str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
    except (RuntimeError, OSError) as exc:
        return _fail(str(exc).splitlines()[0] if str(exc) else type(exc).__name__)


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
