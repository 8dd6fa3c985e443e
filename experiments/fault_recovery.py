"""Robustness of the layer graph: remove 10%, 30% and 50% of a 729-UAV formation.

    python experiments/fault_recovery.py [--n 729] [--fractions 0.1 0.3 0.5] [--out runs/faults]

For each fraction: the formation settles for ``--fault-step`` steps, the given
fraction of UAVs (chosen at random from the seed) is removed, the driver
rebuilds the layers from the current positions, and the swarm re-forms. The
table gives the steps to recover (the settling step after the fault: every
layer's error under 2% of its r, or the swarm at rest, from then on to the
end), the minimum UAV distance until then and the final errors; it is written
as ``fault_recovery.csv``. The start keeps the paper's density. Completed runs
under ``--out`` are reused, never deleted.
"""

from __future__ import annotations

import csv
from pathlib import Path

import taichi_swarm as ts
from taichi_swarm.experiment import ensure_run

HERE = Path(__file__).resolve().parent


def run(n: int, fraction: float, fault_step: int, steps: int, out: Path, seed: int = 0) -> dict:
    """One fault run; returns its table row."""
    count = int(round(fraction * n))
    cfg = ts.load_config(HERE / "paper_n27.toml", [
        f"n={n}", f"seed={seed}", "consensus.enabled=false", "migration.enabled=false",
        f"formation.min_steps={steps}", f"formation.max_steps={steps}", "output.log_every=10"])
    cfg = ts.config_from_dict({**cfg.to_dict(), "faults": [{"step": fault_step, "count": count}]})
    ensure_run(cfg, out)                 # a completed run of this config is reused
    man = ts.load_run(out)["manifest"]
    rec = man["summary"]["faults"][0]
    fin = man["summary"]["final"]
    L = rec["layers_after"]
    return {"fraction": fraction, "removed": rec["uavs"], "left": rec["active_after"],
            "layers_after": L, "steps_to_recover": rec["steps_to_recover"],
            "min_dist_during_recovery_m": round(rec["min_dist_during_recovery"], 4),
            "final_err_max_l1_m": fin["err_max_l1"],
            "final_err_max_all_m": max(fin[f"err_max_l{m}"] for m in range(1, L + 1)),
            "status": man["status"]}


def main(argv: list[str] | None = None) -> int:
    from taichi_swarm.cli import real_number, script_parser, whole_number

    ap = script_parser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=whole_number(2), default=729)
    ap.add_argument("--fractions", type=real_number(0, above=True), nargs="+", default=[0.1, 0.3, 0.5])
    ap.add_argument("--fault-step", type=whole_number(1), default=1500)
    ap.add_argument("--steps", type=whole_number(1), default=4000)
    ap.add_argument("--out", default="runs/faults")
    args = ap.parse_args(argv)
    out = Path(args.out)
    rows = [run(args.n, f, args.fault_step, args.steps, out / f"remove{int(f * 100)}")
            for f in args.fractions]
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "fault_recovery.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print("| removed | left | layers | steps to recover | min distance during recovery [m] "
          "| final max error, layer 1 / all [m] |")
    print("|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['removed']} ({r['fraction']:.0%}) | {r['left']} | {r['layers_after']} | "
              f"{r['steps_to_recover']} | {r['min_dist_during_recovery_m']} | "
              f"{r['final_err_max_l1_m']:.2g} / {r['final_err_max_all_m']:.2g} |")
    print(f"\nwrote {out / 'fault_recovery.csv'}")
    return 0


if __name__ == "__main__":
    from taichi_swarm.cli import script_main

    raise SystemExit(script_main(main))
