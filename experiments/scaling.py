"""The scaling law: settling steps against n, from 27 UAVs to a million.

    python experiments/scaling.py [--n 27 81 ... 1000000] [--seeds 0 1 2] [--N0 2]
                                  [--max-formation-steps K] [--threads T] [--out runs/scaling]
    python experiments/scaling.py --table-only [--out runs/scaling]
    python experiments/scaling.py --dim 3 --N0 3 --n 64 256 1024 4096   # in space: tetrahedra

Every run starts from ``experiments/paper_n27.toml`` at the paper's density
(its side is not set, so the square grows as sqrt(n)) with the default
layer-distance rule, and goes through formation, yaw consensus and migration.
The formation phase gets ``1.3 * closing_steps + 1000`` steps (the closing
law: about 6.9 steps per metre of the top layer's distance r_L), capped by
``--max-formation-steps``; it ends earlier once every layer is within
``formation.tol_rel`` of its r and the swarm is at rest.

With ``--dim 3`` the runs are in space (``dim = 3``: the paper's spacing in a
cube) and go to ``runs/scaling_3d`` unless ``--out`` is given; groups of four
(N0 = 3) get ``Config.closing_times`` (12) closing times instead of 1.3, since
their top layer first settles as a square, a saddle it takes several closing
times to leave (``--budget-factor`` sets the factor).

Each run has its own directory ``OUT/N0=<N0>/n=<n>/seed=<s>/``; a completed
one is reused (an experiment that was stopped continues where it was), never
deleted. ``scaling.csv`` gets one row per run (see
:func:`taichi_swarm.experiment.run_facts`), ``scaling_fit.csv`` the fitted
power law steps = c n^slope of each settling criterion over the runs that
settled, and ``scaling.png`` the log-log plot.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import taichi_swarm as ts
from taichi_swarm.experiment import ensure_run, fit_power_law, run_facts, write_csv

HERE = Path(__file__).resolve().parent
DEFAULT_N = [3 ** k for k in range(3, 13)] + [1_000_000]
#: settling criteria of the table and the fit: (column, label)
CRITERIA = [("settle_l1_2pct", "layer 1 < 2%"), ("settle_all_2pct", "every layer < 2%"),
            ("settle_at_rest", "at rest"), ("consensus_steps_3deg", "yaw spread < 3 deg"),
            ("consensus_steps_0.1deg", "yaw spread < 0.1 deg")]


def config(n: int, seed: int, N0: int, cap: int, log_every: int | None = None,
           extra: list[str] | None = None, factor: float = 0.0) -> ts.Config:
    """The run of one (n, seed): the paper's config at the paper's density; the formation
    budget is ``factor`` closing times + 1000 steps (0: 1.3, or the config's own
    ``closing_times`` where that is more than 2)."""
    base = ts.load_config(HERE / "paper_n27.toml", [f"n={n}", f"N0={N0}"] + (extra or []))
    if factor <= 0:
        factor = 1.3 if base.closing_times <= 2 else base.closing_times
    budget = int(math.ceil(factor * base.closing_steps)) + 1000
    if cap:
        budget = min(budget, cap)
    every = log_every or (1 if n <= 200 else 10 if n < 100_000 else 50)
    return ts.load_config(HERE / "paper_n27.toml", [
        f"n={n}", f"N0={N0}", f"seed={seed}", f"formation.max_steps={budget}",
        f"output.log_every={every}", "output.checkpoint_every=5000",
        'output.log_pairs="no"'] + (extra or []))


def collect(out: Path) -> list[dict]:
    """The facts of every completed run under ``out``, sorted by (N0, n, seed)."""
    rows = []
    for man in sorted(out.glob("N0=*/n=*/seed=*/manifest.json")):
        try:
            rows.append(run_facts(man.parent))
        except (OSError, ValueError, KeyError) as exc:
            print(f"skipping {man.parent}: {exc}", file=sys.stderr)
    rows = [r for r in rows if r["status"] == "completed"]
    return sorted(rows, key=lambda r: (r["N0"], r["n"], r["seed"]))


def fits(rows: list[dict]) -> list[dict]:
    """Power-law fit of every criterion per N0, over runs that settled."""
    out = []
    for N0 in sorted({r["N0"] for r in rows}):
        sel = [r for r in rows if r["N0"] == N0]
        for col, label in CRITERIA:
            pts = [(r["n"], r[col]) for r in sel if r[col]]
            f = fit_power_law([p[0] for p in pts], [p[1] for p in pts])
            out.append({"N0": N0, "criterion": col, "label": label, "runs": len(pts),
                        "n_min": min((p[0] for p in pts), default=None),
                        "n_max": max((p[0] for p in pts), default=None),
                        "slope": None if f is None else round(f[0], 3),
                        "prefactor": None if f is None else round(f[1], 4)})
    return out


def main(argv: list[str] | None = None) -> int:
    from taichi_swarm.cli import real_number, script_parser, thread_count, whole_number

    ap = script_parser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=whole_number(1), nargs="+", default=DEFAULT_N, help="swarm sizes")
    ap.add_argument("--seeds", type=whole_number(0), nargs="+", default=[0, 1, 2])
    ap.add_argument("--N0", type=whole_number(1), default=2, help="neighbours per UAV in its subgroup")
    ap.add_argument("--max-formation-steps", type=whole_number(0), default=0,
                    help="cap on the formation phase (0: 1.3 closing steps + 1000)")
    ap.add_argument("--log-every", type=whole_number(1), default=None, help="steps between metric rows")
    ap.add_argument("--threads", type=thread_count, default=1, help="CPU threads per run")
    ap.add_argument("--dim", type=int, default=2, choices=[2, 3], help="2: the plane, 3: space")
    ap.add_argument("--budget-factor", type=real_number(0), default=0.0,
                    help="formation budget in closing times (0: 1.3, or 12 for groups of four in 3-D)")
    ap.add_argument("--out", default=None,
                    help="folder of the runs and tables (runs/scaling, runs/scaling_3d)")
    ap.add_argument("--table-only", action="store_true", help="only rebuild the tables")
    ap.add_argument("--markdown", action="store_true",
                    help="print the tables as markdown (seed medians), as in the README")
    args = ap.parse_args(argv)
    out = Path(args.out or ("runs/scaling" if args.dim == 2 else "runs/scaling_3d"))
    extra = [] if args.dim == 2 else ["dim=3"]
    out.mkdir(parents=True, exist_ok=True)
    if not args.table_only:
        for n in (int(v) for v in args.n):
            for seed in args.seeds:
                cfg = config(n, seed, args.N0, args.max_formation_steps, args.log_every, extra,
                             args.budget_factor)
                d = ensure_run(cfg, out / f"N0={args.N0}" / f"n={n}" / f"seed={seed}",
                               args.threads)
                f = run_facts(d)
                print(f"N0={args.N0} n={n} seed={seed} L={f['layers']} "
                      f"every layer<2%: {f['settle_all_2pct']} at rest: {f['settle_at_rest']} "
                      f"yaw<3deg: {f['consensus_steps_3deg']} wall {f['wall_s']} s", flush=True)
                write_tables(out)
    write_tables(out)
    if args.markdown:
        print(markdown(collect(out)))
    return 0


def _med(vals: list) -> str:
    import numpy as np

    vals = [v for v in vals if v is not None]
    if not vals:
        return "-"
    m = float(np.median(vals))
    if all(isinstance(v, int) for v in vals) or (m >= 100 and m.is_integer()):
        return f"{int(round(m))}"
    return f"{m:.3g}"


def markdown(rows: list[dict]) -> str:
    """The README's scaling tables: per (N0, n) the median over seeds (and how many)."""
    lines = []
    for N0 in sorted({r["N0"] for r in rows}):
        space = " (3-D)" if any(r.get("dim") == 3 for r in rows if r["N0"] == N0) else ""
        lines += [f"N0 = {N0}{space}:", "",
                  "| n | seeds | layers | r_L [m] | formation steps (budget) | every layer < 2% "
                  "| layer 1 < 2% | at rest | top layer error at formation end / r_L "
                  "| yaw < 3 deg (consensus steps) | < 0.1 deg | migration max error / r_m "
                  "| min distance [m] | peak speed [m/s] | ms/step | wall [s] |",
                  "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for n in sorted({r["n"] for r in rows if r["N0"] == N0}):
            sel = [r for r in rows if r["N0"] == N0 and r["n"] == n]

            def col(key, fmt=None):
                return _med([r[key] for r in sel])

            settled = sum(r["settle_all_2pct"] is not None for r in sel)
            lines.append(
                f"| {n} | {len(sel)} | {sel[0]['layers']} | {sel[0]['r_top_m']:.4g} | "
                f"{col('formation_steps')} | {col('settle_all_2pct')} ({settled}/{len(sel)}) | "
                f"{col('settle_l1_2pct')} | {col('settle_at_rest')} | "
                f"{col('formation_end_err_top_rel')} | {col('consensus_steps_3deg')} | "
                f"{col('consensus_steps_0.1deg')} | {col('migration_err_max_rel')} | "
                f"{col('min_dist_m')} | {col('peak_speed_m_s')} | {col('ms_per_step')} | "
                f"{col('wall_s')} |")
        lines.append("")
    return "\n".join(lines)


def write_tables(out: Path) -> None:
    rows = collect(out)
    if not rows:
        return
    write_csv(out / "scaling.csv", rows)
    fit = fits(rows)
    write_csv(out / "scaling_fit.csv", fit)
    _plot(rows, fit, out / "scaling.png")


def _plot(rows: list[dict], fit: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = sorted({r["N0"] for r in rows})
    fig, axes = plt.subplots(1, len(groups), figsize=(6.5 * len(groups), 4.5), squeeze=False)
    for ax, N0 in zip(axes[0], groups):
        sel = [r for r in rows if r["N0"] == N0]
        for (col, label), mk in zip(CRITERIA, "os^vD"):
            pts = [(r["n"], r[col]) for r in sel if r[col]]
            if not pts:
                continue
            f = next(x for x in fit if x["N0"] == N0 and x["criterion"] == col)
            lab = label + (f", slope {f['slope']:.2f}" if f["slope"] is not None else "")
            line = ax.loglog(*zip(*pts), mk, label=lab, alpha=0.8)[0]
            if f["slope"] is not None:
                xs = [f["n_min"], f["n_max"]]
                ax.loglog(xs, [f["prefactor"] * x ** f["slope"] for x in xs], "-",
                          color=line.get_color(), lw=1)
        ax.set_xlabel("n (UAVs)")
        ax.set_ylabel("settling step (yaw: steps of the consensus phase)")
        space = " in 3-D" if any(r.get("dim") == 3 for r in sel) else ""
        ax.set_title(f"N0 = {N0}, the paper's density{space}")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    from taichi_swarm.cli import script_main

    raise SystemExit(script_main(main))
