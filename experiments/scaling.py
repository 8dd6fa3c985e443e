"""Formation convergence against n = 3^3 ... 3^12 within a time budget.

    python experiments/scaling.py [--budget-min 60] [--max-power 12] [--steps 10000]

For each n = 3^k (N0 = 2, the paper's gains and density) the formation phase
runs until every UAV is at rest or ``--steps``; the table (and
``scaling.csv``, ``scaling.png`` under ``--out``) gives the steps until every
layer is within 2% of its r, until rest, the final max error, the minimum
distance and the wall time. Sizes are run in increasing order while the
predicted time of the next one (linear in n * steps) fits the budget.
"""

from __future__ import annotations

import argparse
import csv
import shutil
import time
from pathlib import Path

import taichi_swarm as ts

HERE = Path(__file__).resolve().parent
FIELDS = ["n", "layers", "steps", "all_layers_2pct", "at_rest", "final_err_max",
          "min_dist", "wall_s", "ms_per_step"]


def run(n: int, steps: int, out: Path) -> dict:
    log_every = 10 if n < 100_000 else 50
    cfg = ts.load_config(HERE / "paper_n27.toml", [
        f"n={n}", "consensus.enabled=false", "migration.enabled=false", "formation.tol=1000.0",
        f"formation.max_steps={steps}", f"output.log_every={log_every}",
        "output.checkpoint_every=0", 'output.log_pairs="no"'])
    if out.exists():
        shutil.rmtree(out)
    t = time.perf_counter()
    res = ts.run(cfg, out)
    wall = time.perf_counter() - t
    s = res.summary
    fin = s["final"]
    L = len([k for k in fin if k.startswith("err_max_l")])
    return {"n": n, "layers": L, "steps": s["steps"],
            "all_layers_2pct": s["first_step"]["all_layers_err_2pct"],
            "at_rest": s["first_step"]["at_rest"],
            "final_err_max": max(fin[f"err_max_l{m}"] for m in range(1, L + 1)),
            "min_dist": s["min_dist_over_run"], "wall_s": round(wall, 2),
            "ms_per_step": round(wall / max(s["steps"], 1) * 1e3, 3)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--budget-min", type=float, default=60.0)
    ap.add_argument("--min-power", type=int, default=3)
    ap.add_argument("--max-power", type=int, default=12)
    ap.add_argument("--steps", type=int, default=10000)
    ap.add_argument("--out", default="runs/scaling")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    budget = args.budget_min * 60
    t0 = time.perf_counter()
    rows: list[dict] = []
    for k in range(args.min_power, args.max_power + 1):
        n = 3 ** k
        if rows:
            last = rows[-1]
            predicted = last["ms_per_step"] * 1e-3 * (n / last["n"]) * args.steps
            if time.perf_counter() - t0 + predicted > budget:
                print(f"n = 3^{k} = {n}: predicted {predicted:.0f} s, over the budget; stopping")
                break
        rows.append(run(n, args.steps, out / f"n{n}"))
        r = rows[-1]
        print(f"n={n:>7} L={r['layers']:>2} steps={r['steps']:>6} 2%={r['all_layers_2pct']} "
              f"rest={r['at_rest']} err={r['final_err_max']:.3g} m min_dist={r['min_dist']:.3g} m "
              f"wall={r['wall_s']} s", flush=True)
        with open(out / "scaling.csv", "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=FIELDS)
            w.writeheader()
            w.writerows(rows)
    _plot(rows, out / "scaling.png")
    print(f"wrote {out / 'scaling.csv'}, {out / 'scaling.png'}")
    return 0


def _plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 4))
    n = [r["n"] for r in rows]
    for key, style in (("all_layers_2pct", "s--"), ("at_rest", "o-")):
        pts = [(r["n"], r[key]) for r in rows if r[key] is not None]
        if pts:
            ax.semilogx(*zip(*pts), style, label=key)
    ax.set_xlabel("n")
    ax.set_ylabel("steps")
    ax.legend()
    bx.loglog(n, [max(r["final_err_max"], 1e-6) for r in rows], "o-")
    bx.set_xlabel("n")
    bx.set_ylabel("final max error [m]")
    for a in (ax, bx):
        a.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
