"""Sweep N0 in {2, 3, 4} and n up to 10^4; plot formation convergence steps against n.

    python experiments/sweep_n0.py [--executor local|dask|ray] [--workers 2] [--out DIR]
                                   [--sweep FILE]

Runs ``experiments/sweep_n0.toml`` (resumable: finished runs are skipped) and
writes ``sweep_n0.png`` next to its ``sweep.csv``: steps until the swarm is at
rest (every UAV slower than formation.speed_tol_rel * r_L per second) and,
where the layer distances can all be met, until every layer is within 2% of
its r (settling steps: below the threshold from then on), and the final
largest error relative to its layer's r.
"""

from __future__ import annotations

import csv
from pathlib import Path

from taichi_swarm.sweep import run_sweep

HERE = Path(__file__).resolve().parent


def plot(csv_path: Path) -> Path:
    """Two panels: settling steps (open markers at the step budget: not at rest) and
    the final max layer error relative to its r, against n, one colour per N0."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(csv_path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4))
    for k, n0 in enumerate(sorted({r["N0"] for r in rows}, key=int)):
        sel = sorted((r for r in rows if r["N0"] == n0), key=lambda r: int(r["n"]))
        n = [int(r["n"]) for r in sel]
        for key, style, what in (("at_rest", "o-", "at rest"),
                                 ("all_layers_err_2pct", "s--", "all layers < 2%")):
            done = [(a, int(r[key])) for a, r in zip(n, sel) if r[key]]
            if done:
                ax.semilogx(*zip(*done), style, color=f"C{k}", label=f"N0={n0}: {what}")
        stuck = [(a, int(r["steps"])) for a, r in zip(n, sel) if not r["at_rest"]]
        if stuck:
            ax.semilogx(*zip(*stuck), "^", mfc="none", color=f"C{k}",
                        label=f"N0={n0}: not at rest by the step budget")
        bx.loglog(n, [max(float(r["final_err_max_rel"]), 1e-7) for r in sel], "o-",
                  color=f"C{k}", label=f"N0={n0}")
    ax.set_xlabel("n (UAVs)")
    ax.set_ylabel("settling step (dt = 0.02 s)")
    ax.set_yscale("log")
    ax.set_title("Settling steps (paper density)")
    ax.legend(fontsize=7)
    bx.set_xlabel("n (UAVs)")
    bx.set_ylabel("max over layers of max |D - r_m| / r_m at the end")
    bx.set_title("Final distance error")
    bx.legend(fontsize=8)
    for a in (ax, bx):
        a.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    path = csv_path.with_name("sweep_n0.png")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    from taichi_swarm.cli import script_parser, whole_number

    ap = script_parser(description=__doc__.splitlines()[0])
    ap.add_argument("--executor", default="local")
    ap.add_argument("--address", default=None)
    ap.add_argument("--workers", type=whole_number(0), default=0)
    ap.add_argument("--out", default=None)
    ap.add_argument("--sweep", default=str(HERE / "sweep_n0.toml"),
                    help="the sweep file (default: experiments/sweep_n0.toml; a smaller grid "
                         "for a quick check)")
    args = ap.parse_args(argv)
    csv_path = run_sweep(args.sweep, args.executor, args.address, args.workers,
                         out=args.out, on_row=lambda r: print(r["name"], r["status"], flush=True))
    print(csv_path, plot(csv_path))
    return 0


if __name__ == "__main__":
    from taichi_swarm.cli import script_main

    raise SystemExit(script_main(main))
