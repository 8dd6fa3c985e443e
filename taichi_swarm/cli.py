"""Command line: ``taichi-swarm run|resume|validate|plot|video|sweep ...``
(also ``python -m taichi_swarm``).

Exit status: 0 done, 2 bad input (one line on stderr naming the field),
3 the simulation diverged, 130 interrupted.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Callable

from .config import ConfigError, load_config

PROG = "taichi-swarm"


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2
        print(f"{PROG}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def _warn(cfg, start_only: bool = False) -> None:
    for w in (cfg.start_warnings() + cfg.unused_warnings() if start_only else cfg.warnings()):
        print(f"{PROG}: warning: {w}", file=sys.stderr)


def _fail(msg: str, code: int = 2, prog: str = PROG) -> int:
    print(f"{prog}: error: {msg}", file=sys.stderr)
    return code


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    p = _Parser(prog=PROG, description="Multi-layer consensus control of large UAV swarms.")
    p.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = p.add_subparsers(dest="cmd", parser_class=_Parser, metavar="COMMAND")
    r = sub.add_parser("run", help="run a config and write a run directory")
    r.add_argument("config", help="TOML config file")
    r.add_argument("--arch", default="cpu", help="Taichi backend: cpu (default), gpu, cuda, vulkan")
    r.add_argument("--threads", type=int, default=0,
                   help="CPU threads (default: 1 for at most 4096 UAVs, else all cores)")
    r.add_argument("--seed", type=int, default=None, help="overrides the config's seed")
    r.add_argument("--out", default=None,
                   help="run directory (default: runs/<config>-<time>-<random suffix>)")
    r.add_argument("--init", default=None, help="start from this state file (.npz)")
    r.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field, e.g. --set n=1000 --set model.k1=3 (in order: a "
                        "later --set of a key wins)")
    r.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    r.add_argument("--debug", action="store_true",
                   help="Taichi debug mode (bounds checks; its results are not the same "
                        "bytes); print the traceback of a failure")
    rs = sub.add_parser("resume", help="continue an interrupted run from its checkpoint")
    rs.add_argument("run_dir", help="run directory with a checkpoint.npz")
    rs.add_argument("--threads", type=int, default=None, help="CPU threads (default: the run's)")
    rs.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    rs.add_argument("--debug", action="store_true", help="print the traceback of a failure")
    v = sub.add_parser("validate", help="check a config without running it")
    v.add_argument("config", help="TOML config file")
    v.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field, as for run")
    v.add_argument("--print", dest="print_config", action="store_true",
                   help="print the resolved config (every field) as TOML")
    v.add_argument("--debug", action="store_true", help="print the traceback of a failure")
    pl = sub.add_parser("plot", help="write PNG figures of a finished run")
    pl.add_argument("run_dir", help="run directory (PNGs are written into it)")
    pl.add_argument("--yaw", default="wrapped", choices=["wrapped", "unwrapped"],
                    help="yaw figure: wrapped around the final mean (default) or unwrapped "
                         "(the paper's view)")
    pl.add_argument("--debug", action="store_true", help="print the traceback of a failure")
    sw = sub.add_parser("sweep", help="run a parameter sweep (resumes: finished runs are skipped)")
    sw.add_argument("sweep_file", help="sweep TOML file (base, out, seeds, [set], [grid])")
    sw.add_argument("--executor", default="local", choices=["local", "dask", "ray"],
                    help="where the runs execute (default: local processes)")
    sw.add_argument("--address", default=None, help="scheduler address of a Dask or Ray cluster")
    sw.add_argument("--workers", type=int, default=0, help="parallel runs (default: cores/threads)")
    sw.add_argument("--threads-per-worker", type=int, default=None)
    sw.add_argument("--out", default=None, help="sweep folder (default: the file's 'out')")
    sw.add_argument("--arch", default="cpu", help="Taichi backend of every run (default: cpu)")
    sw.add_argument("--debug", action="store_true", help="print the traceback of a failure")
    vd = sub.add_parser("video", help="turn a run's frames/ into an MP4 (needs the video extra)")
    vd.add_argument("run_dir", help="run directory with frames/ (output.frame_every > 0)")
    vd.add_argument("--fps", type=float, default=30.0, help="frames per second (default 30)")
    vd.add_argument("--out", default=None, help="MP4 path (default: RUN_DIR/video.mp4)")
    vd.add_argument("--debug", action="store_true", help="print the traceback of a failure")
    return p


def _load(args: argparse.Namespace):
    """The config of a run or validate command: the file, its --set overrides in order
    (a later one of a key wins), --seed and --init (refused if also given as --set:
    which would win is not what the order says)."""
    given = {item.split("=", 1)[0].strip(): item for item in args.overrides}
    values = {}
    for opt, key in (("seed", "seed"), ("init", "init")):
        val = getattr(args, opt, None)
        if val is None:
            continue
        if key in given:
            raise ConfigError(f"--{opt}: also given as --set {given[key]!r}; give it once")
        if opt == "init":
            if not val.strip():
                raise ConfigError(f"--init: must name a state file (.npz), got {val!r}")
            val = str(Path(val).absolute())     # a file name is a value, never TOML text
        values[key] = val
    return load_config(args.config, list(args.overrides), values)


def check_threads(threads: int | None, name: str = "--threads", low: int = 0) -> None:
    """ConfigError unless ``threads`` is in [low, :func:`backend.thread_limit`]."""
    from .backend import checked_threads

    try:
        checked_threads(threads, name, low, none_ok=True)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def cmd_run(args: argparse.Namespace) -> int:
    from .backend import check_arch
    from .rundir import new_run_dir
    from .runner import run

    cfg = _load(args)
    check_threads(args.threads)
    check_arch(args.arch)
    _warn(cfg, start_only=True)
    if args.out is not None and not args.out.strip():
        raise ConfigError("--out: must name a directory, got ''")
    out = Path(args.out) if args.out else new_run_dir(Path("runs"), Path(args.config).stem)
    args._run_dir = out
    res = run(cfg, out, arch=args.arch, threads=args.threads,
              progress=False if args.quiet else None, debug=args.debug,
              provenance={"command_line": list(sys.argv), "config_file":
                          str(Path(args.config).absolute()), "overrides": list(args.overrides)},
              raise_signals=False)
    return _finish(res, args.quiet, args.debug)


def cmd_resume(args: argparse.Namespace) -> int:
    from .runner import resume

    check_threads(args.threads)
    args._run_dir = Path(args.run_dir)
    res = resume(args.run_dir, threads=args.threads, progress=False if args.quiet else None,
                 raise_signals=False)
    return _finish(res, args.quiet, args.debug)


def _finish(res, quiet: bool, debug: bool = False) -> int:
    from .runner import EXIT_DIVERGED, EXIT_FAILED, EXIT_INTERRUPTED

    if res.status == "failed":
        if debug and res.traceback:
            print(res.traceback, file=sys.stderr, end="")
        print(f"{PROG}: failed: {res.message} (the run directory keeps every whole row; "
              "--debug shows the traceback)", file=sys.stderr)
        return EXIT_FAILED
    if not quiet:
        _print_summary(res)
    skipped = res.summary.get("faults_not_applied")
    if skipped:
        print(f"{PROG}: warning: faults at steps {skipped} not applied: the run ended at step "
              f"{res.summary.get('steps')}", file=sys.stderr)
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
    st = s.get("start", {})
    if st:
        box = ("square" if "height_m" not in st else
               f"x {st['height_m']:.4g} m box from z = {st['altitude_m']:.4g} m")
        where = ("init file, extent " + " x ".join(f"{e:.4g}" for e in st["extent_m"]) + " m"
                 if st.get("kind") == "init file" else
                 f"{st['kind']} scatter over a {st['side_m']:.4g} m {box}")
        unit = "m^3" if "density_per_m3" in st else "m^2"
        dens = st.get("density_per_m3", st.get("density_per_m2"))
        print(f"start: {where}, {dens:.3g} UAVs per {unit}, min distance {st['min_dist_m']:.3g} m"
              f" (capped at r_1), {st['near_miss']} pairs closer than the safety distance"
              if dens is not None else f"start: {where}")
    fs = s["settling_step"]
    cs = s["consensus_steps"]

    def at(v):
        return "not reached" if v is None else v

    from .metrics import layer_of_column

    fin = s.get("final", {})
    flat = bool(fin) and not any(layer_of_column(k) for k in fin)     # no layer graph
    shape = (f"connected lattice (deviation energy < 0.01, one component): "
             f"{at(fs.get('lattice_1e-2'))}" if flat else
             f"layer-1 error < 2% r1: {at(fs['layer1_err_2pct'])}, every layer < 2%: "
             f"{at(fs['all_layers_err_2pct'])}")
    if "consensus" in s.get("phase_start", {}):
        yaws = "yaw spread < 3 deg: {} (consensus step {}), < 0.1 deg: {} (consensus step {})".format(
            at(fs["yaw_spread_3deg"]), at(cs["yaw_spread_3deg"]), at(fs["yaw_spread_0.1deg"]),
            at(cs["yaw_spread_0.1deg"]))
    else:        # (the yaw criteria count from the consensus phase on)
        yaws = "yaw spread: no consensus phase"
    print(f"settling step (below from then on): {shape}, at rest: {at(fs['at_rest'])}, {yaws}")
    for f in s.get("faults", []):
        rec = f.get("steps_to_recover")
        md = f.get("min_dist_during_recovery")
        print(f"fault at step {f['step']}: {f['action']} {f['uavs']} UAVs -> "
              + (f"recovered after {rec} steps" if rec is not None else "not recovered by the end")
              + (f", min distance {md:.3g} m" if isinstance(md, (int, float)) else ""))
    errs = ", ".join(f"{k}={v:.3g}" for k, v in fin.items()
                     if (layer_of_column(k) or ("",))[0] == "max" and isinstance(v, float))
    if fin and flat and isinstance(fin.get("deviation_energy"), float):
        errs = (f"deviation_energy={fin['deviation_energy']:.3g}, "
                f"components={fin['components']}")
    if fin:
        print("final: " + (f"{errs}, " if errs else "") + f"min_dist={fin['min_dist']:.3g} m, "
              f"yaw_spread={fin['yaw_spread_deg']:.3g} deg")


def cmd_validate(args: argparse.Namespace) -> int:
    from .initial import check_run_memory
    from .runner import initial_state, plan_faults

    cfg = _load(args)
    plan_faults(cfg)
    if cfg.init:
        initial_state(cfg)
    _warn(cfg)
    try:                       # the config is valid anywhere; this machine may be too small
        check_run_memory(cfg)
    except ConfigError as exc:
        print(f"{PROG}: warning: {exc} here: run would refuse it on this machine",
              file=sys.stderr)
    if args.print_config:
        from .config import config_to_toml

        print(config_to_toml(cfg), end="")
        return 0
    if cfg.controller == "multilayer":
        r = ", ".join(f"{x:.4g}" for x in cfg.layer_distances())
        what = f"N0={cfg.N0}, layers={cfg.n_layers}, r=[{r}] m"
    else:
        d = cfg.flocking.d or cfg.model.r0
        what = f"controller={cfg.controller}, d={d:.4g} m, r={cfg.flocking.range_ratio * d:.4g} m"
    space = ", dim=3" if cfg.dim == 3 else ""
    print(f"{args.config}: ok (n={cfg.n}{space}, seed={cfg.seed}, {what}, "
          f"formation.max_steps={cfg.formation_max_steps})")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from .plot import plot_run

    for path in plot_run(args.run_dir, yaw=args.yaw):
        print(path)
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from .backend import thread_limit
    from .sweep import run_sweep

    if not 0 <= args.workers <= thread_limit():     # each a process (a local cluster's too)
        raise ConfigError(f"--workers: must be in [0, {thread_limit()}] (0 = cores / threads "
                          f"per worker), got {args.workers}")
    check_threads(args.threads_per_worker, "--threads-per-worker", 1)

    def show(row: dict) -> None:
        what = "skipped (done)" if row.get("skipped") else row.get("status")
        print(f"{row['name']}: {what}", flush=True)

    from .backend import check_arch

    check_arch(args.arch)
    rows: list[dict] = []

    def keep(row: dict) -> None:
        rows.append(row)
        show(row)

    path = run_sweep(args.sweep_file, args.executor, args.address, args.workers,
                     args.threads_per_worker, args.out, args.arch, on_row=keep)
    print(path)
    bad = {st: [r["name"] for r in rows if r.get("status") == st] for st in ("failed", "diverged")}
    if bad["failed"] or bad["diverged"]:
        print(f"{PROG}: sweep: {len(bad['failed'])} runs failed, {len(bad['diverged'])} diverged "
              f"(first: {(bad['failed'] + bad['diverged'])[0]}); see {path}", file=sys.stderr)
        return 1 if bad["failed"] else 3
    return 0


def cmd_video(args: argparse.Namespace) -> int:
    import math

    from .frames import make_video

    if not (math.isfinite(args.fps) and 0.01 <= args.fps <= 1000):
        raise ConfigError(f"--fps: must be a number in [0.01, 1000], got {args.fps}")
    print(make_video(args.run_dir, args.fps, args.out))
    return 0


def main(argv: list[str] | None = None) -> int:
    """The CLI; returns the exit status. Every failure is one line on stderr:
    2 for bad input, 1 for anything else (``--debug`` adds the traceback), 130 on
    an interrupt; a run directory it leaves says ``failed`` or ``interrupted``."""
    debug = "--debug" in (sys.argv[1:] if argv is None else argv)
    import warnings

    def one_line_warning(message, category, filename, lineno, file=None, line=None):
        print(f"{PROG}: warning: {message}", file=sys.stderr)

    warnings.showwarning = one_line_warning

    def body() -> int:
        parser = build_parser()
        args = parser.parse_args(argv)
        if args.cmd is None:                    # a bare call: the usage, exit 2
            parser.print_help(sys.stderr)
            return 2
        cmds = {"run": cmd_run, "resume": cmd_resume, "validate": cmd_validate, "plot": cmd_plot,
                "video": cmd_video, "sweep": cmd_sweep}
        return cmds[args.cmd](args)

    return guarded(body, debug, PROG, "--debug shows the traceback")


def guarded(body: Callable[[], int], debug: bool, prog: str, hint: str) -> int:
    """``body()``'s exit status, every failure turned into one line on stderr: 2 for bad
    input (a config error, a bad value, a missing or unwritable path), 1 for anything
    else (with ``hint``: how to see the traceback, which ``debug`` prints), 130 on an
    interrupt."""
    try:
        return body()
    except SystemExit:
        raise
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except (ConfigError, ValueError, FileNotFoundError, NotADirectoryError, IsADirectoryError,
            PermissionError, FileExistsError) as exc:
        if debug:
            import traceback

            traceback.print_exc()
        return _fail(_line(exc), prog=prog)
    except MemoryError:
        return _fail("out of memory (a smaller n, or fewer parallel runs)", 1, prog)
    except Exception as exc:              # a bug or an environment failure: named, not hidden
        if debug:
            import traceback

            traceback.print_exc()
        return _fail(f"{_line(exc)} ({hint})", 1, prog)


#: set to 1 to have an experiment script print a failure's traceback after its line
SCRIPT_DEBUG_ENV = "TAICHI_SWARM_DEBUG"


def script_parser(description: str) -> argparse.ArgumentParser:
    """An experiment script's argument parser: a bad argument is one line and exit 2, as
    in the CLI (not argparse's usage text)."""
    class ScriptParser(argparse.ArgumentParser):
        def error(self, message: str) -> None:
            if message.startswith("argument "):       # the option first, as the CLI's
                message = message[len("argument "):]
            print(f"{self.prog}: error: {message}", file=sys.stderr)
            raise SystemExit(2)

    return ScriptParser(description=description)


def whole_number(low: int = 0) -> Callable[[str], int]:
    """An argparse type: a whole number >= ``low`` ('1e6' is read as 1000000)."""
    def parse(text: str) -> int:
        import decimal

        try:                                   # exact, however large (a 64-bit seed, 1e18)
            d = decimal.Decimal(text.strip())
            v = int(d) if d.is_finite() and d == d.to_integral_value() \
                and abs(d) < 2**63 else None
        except (decimal.InvalidOperation, ValueError):
            v = None
        if v is None or v < low:
            raise argparse.ArgumentTypeError(f"must be a whole number >= {low}, got {text!r}")
        return v

    return parse


def real_number(low: float = 0.0, above: bool = False) -> Callable[[str], float]:
    """An argparse type: a finite number >= ``low`` (> ``low`` with ``above``)."""
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            v = math.nan
        if not math.isfinite(v) or v < low or (above and v == low):
            raise argparse.ArgumentTypeError(
                f"must be a finite number {'>' if above else '>='} {low:g}, got {text!r}")
        return v

    return parse


def thread_count(text: str) -> int:
    """An argparse type: CPU threads, 0 (automatic) up to the machine's bound."""
    from .backend import checked_threads

    n = whole_number(0)(text)
    try:
        return checked_threads(n, "threads")
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).split(": ", 1)[1]) from None


def script_main(main: Callable[[list[str] | None], int], argv: list[str] | None = None) -> int:
    """An experiment script's entry point: ``main(argv)`` with its failures as one line
    named after the script (as the CLI's, :func:`guarded`); the traceback too where the
    environment sets TAICHI_SWARM_DEBUG=1."""
    import os

    prog = Path(sys.argv[0]).name or "script"
    debug = os.environ.get(SCRIPT_DEBUG_ENV, "") not in ("", "0")
    return guarded(lambda: main(argv), debug, prog,
                   f"{SCRIPT_DEBUG_ENV}=1 shows the traceback")


def _line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    if isinstance(exc, (ConfigError, ValueError)) and text:
        return text[0]
    if isinstance(exc, OSError) and exc.filename is not None:
        return f"{exc.filename}: {exc.strerror or type(exc).__name__}"
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
