"""Which layer distances let a large formation settle: geometric against separated.

    python experiments/layer_rules.py [--n 729 2187 6561 19683 59049] [--seeds 0 1 2]
                                      [--variants geometric separated ...] [--starts paper dense]
                                      [--threads T] [--out runs/layer_rules]
    python experiments/layer_rules.py --table-only [--out runs/layer_rules]

Each run is the formation phase of ``experiments/paper_n27.toml`` (N0 = 2) for
one layer-distance variant and one start: ``paper`` keeps the paper's density
(the square grows as sqrt(n)), ``dense`` puts every n into the paper's 25 m
square. The phase gets ``1.3 * closing_steps + 1000`` steps and ends earlier
once settled. A run is *jammed* when its layer-1 error at the end of the phase
is over 5% of r_1 (UAVs pressed against non-siblings, where collision
avoidance balances the layer force).

Variants: ``geometric`` (r_m = 2^(m-1) r_1, the earlier default),
``separated`` (the default, margin 0.25), ``separated-m0`` and
``separated-m0.5`` (margins 0 and 0.5), ``continuous`` (separated with the
continuous collision law). ``layer_rules.csv`` has one row per run,
``layer_rules_summary.csv`` one per (variant, start, n).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

import taichi_swarm as ts
from taichi_swarm.experiment import ensure_run, run_facts, write_csv

HERE = Path(__file__).resolve().parent
VARIANTS = {
    "geometric": ['model.r_rule="geometric"'],
    "separated": ['model.r_rule="separated"', "model.r_margin=0.25"],
    "separated-m0": ['model.r_rule="separated"', "model.r_margin=0.0"],
    "separated-m0.5": ['model.r_rule="separated"', "model.r_margin=0.5"],
    "continuous": ['model.r_rule="separated"', "model.r_margin=0.25",
                   'model.collision="continuous"'],
}
STARTS = {"paper": [], "dense": ["side=25.0"]}
JAM_FRACTION = 0.05


def config(n: int, seed: int, variant: str, start: str) -> ts.Config:
    sets = [f"n={n}", f"seed={seed}", "consensus.enabled=false", "migration.enabled=false",
            "output.log_every=10", "output.checkpoint_every=5000", 'output.log_pairs="no"']
    sets += VARIANTS[variant] + STARTS[start]
    base = ts.load_config(HERE / "paper_n27.toml", sets)
    budget = int(math.ceil(1.3 * base.closing_steps)) + 1000
    return ts.load_config(HERE / "paper_n27.toml", sets + [f"formation.max_steps={budget}"])


def collect(out: Path) -> list[dict]:
    rows = []
    for man in sorted(out.glob("*/*/n=*/seed=*/manifest.json")):
        d = man.parent
        try:
            f = run_facts(d)
        except (OSError, ValueError, KeyError) as exc:
            print(f"skipping {d}: {exc}", file=sys.stderr)
            continue
        if f["status"] != "completed":
            continue
        f["variant"], f["start"] = d.parent.parent.parent.name, d.parent.parent.name
        err = f["formation_end_err_l1_rel"]
        f["jammed"] = bool(err is not None and err > JAM_FRACTION)
        rows.append(f)
    return rows


def summarise(rows: list[dict]) -> list[dict]:
    out = []
    keys = sorted({(r["variant"], r["start"], r["n"]) for r in rows},
                  key=lambda k: (list(VARIANTS).index(k[0]), k[1], k[2]))
    for v, s, n in keys:
        sel = [r for r in rows if (r["variant"], r["start"], r["n"]) == (v, s, n)]
        settled = [r["settle_all_2pct"] for r in sel if r["settle_all_2pct"] is not None]
        rest = [r["settle_at_rest"] for r in sel if r["settle_at_rest"] is not None]
        out.append({"variant": v, "start": s, "n": n, "runs": len(sel),
                    "jammed": sum(r["jammed"] for r in sel),
                    "every_layer_2pct_runs": len(settled),
                    "settle_all_2pct_median": int(np.median(settled)) if settled else None,
                    "at_rest_runs": len(rest),
                    "settle_at_rest_median": int(np.median(rest)) if rest else None,
                    "end_err_l1_rel_max": max(r["formation_end_err_l1_rel"] for r in sel),
                    "end_err_top_rel_max": max(r["formation_end_err_top_rel"] for r in sel),
                    "min_dist_m": min(r["min_dist_m"] for r in sel),
                    "r_top_m": sel[0]["r_top_m"], "steps_budget_max": max(r["steps"] for r in sel),
                    "wall_s": round(sum(r["wall_s"] for r in sel), 1)})
    return out


def write_tables(out: Path) -> None:
    rows = collect(out)
    if rows:
        write_csv(out / "layer_rules.csv", rows)
        write_csv(out / "layer_rules_summary.csv", summarise(rows))


def main(argv: list[str] | None = None) -> int:
    from taichi_swarm.cli import script_parser, thread_count, whole_number

    ap = script_parser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=whole_number(1), nargs="+", default=[729, 2187, 6561, 19683, 59049])
    ap.add_argument("--seeds", type=whole_number(0), nargs="+", default=[0, 1, 2])
    ap.add_argument("--variants", nargs="+", default=["geometric", "separated"],
                    choices=list(VARIANTS))
    ap.add_argument("--starts", nargs="+", default=["paper", "dense"], choices=list(STARTS))
    ap.add_argument("--threads", type=thread_count, default=1)
    ap.add_argument("--out", default="runs/layer_rules")
    ap.add_argument("--table-only", action="store_true")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if not args.table_only:
        for n in args.n:
            for start in args.starts:
                for variant in args.variants:
                    for seed in args.seeds:
                        d = ensure_run(config(n, seed, variant, start),
                                       out / variant / start / f"n={n}" / f"seed={seed}",
                                       args.threads)
                        f = run_facts(d)
                        print(f"{variant} {start} n={n} seed={seed}: end err l1 "
                              f"{f['formation_end_err_l1_rel']:.3g} r1, every layer<2% at "
                              f"{f['settle_all_2pct']}, rest {f['settle_at_rest']}, "
                              f"{f['wall_s']} s", flush=True)
                        write_tables(out)
    write_tables(out)
    return 0


if __name__ == "__main__":
    from taichi_swarm.cli import script_main

    raise SystemExit(script_main(main))
