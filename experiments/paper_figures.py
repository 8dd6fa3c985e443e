"""Reproduce the paper's section 4 (n = 27): figures 2 and 3 and the error table.

    python experiments/paper_figures.py            # seeds 0-7, figures of seed 0
    python experiments/paper_figures.py --seeds 1  # only seed 0
    python experiments/paper_figures.py --dim 3    # the same case in space

Runs ``experiments/paper_n27.toml`` for each seed into ``runs/paper/seed<k>``,
plots seed 0 into ``docs/figures/`` and prints a markdown table of the
layer distance errors at steps 0, 150, 300, 800 (formation phase alone, as
the paper's figure 2) and, from the whole runs, the steps to each criterion.
With ``--dim 3`` the case runs in space (``dim = 3``: 27 UAVs in a 14.4 m cube of
the paper's spacing) into ``runs/paper_3d``, its figures into ``docs/figures/3d``.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

import taichi_swarm as ts
from taichi_swarm.experiment import ensure_run
from taichi_swarm.plot import plot_run

HERE = Path(__file__).resolve().parent
CONFIG = HERE / "paper_n27.toml"
STEPS = (0, 150, 300, 800)


FORMATION_ONLY = ["consensus.enabled=false", "migration.enabled=false",
                  "formation.min_steps=800", "formation.max_steps=800"]


def run(seed: int, out_root: Path, formation_only: bool = False, dim: int = 2) -> Path:
    """Run the paper case for one seed; returns its run directory.

    formation_only: 800 steps of the formation phase alone (the error table),
    else the whole run formation -> consensus -> migration.
    """
    out = out_root / (f"formation-seed{seed}" if formation_only else f"seed{seed}")
    cfg = ts.load_config(CONFIG, [f"seed={seed}"] + (["dim=3"] if dim == 3 else [])
                         + (FORMATION_ONLY if formation_only else []))
    return ensure_run(cfg, out)          # a completed run of this config is reused


def table(run_dirs: list[Path]) -> str:
    rows = []
    for d in run_dirs:
        met = ts.load_run(d)["metrics"]
        at = {int(s): i for i, s in enumerate(met["step"])}
        rows.append([[met[f"err_max_l{m}"][at[s]] for m in (1, 2, 3)] for s in STEPS])
    arr = np.asarray(rows)                               # (seeds, steps, layers)
    lines = ["| step | layer 1 max error [m] | layer 2 | layer 3 |" if len(run_dirs) == 1 else
             "| step | layer 1 max error [m], seed 0 (worst of seeds) | layer 2 | layer 3 |",
             "|---:|---:|---:|---:|"]
    for j, s in enumerate(STEPS):
        cells = []
        for m in range(3):
            c = f"{arr[0, j, m]:.3g}"
            if len(run_dirs) > 1:
                c += f" ({arr[:, j, m].max():.3g})"
            cells.append(c)
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from taichi_swarm.cli import script_parser, whole_number

    ap = script_parser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=whole_number(1), default=8, help="number of seeds (0..N-1)")
    ap.add_argument("--dim", type=int, default=2, choices=[2, 3], help="2: the plane, 3: space")
    ap.add_argument("--out", default=None,
                    help="folder for the run directories (runs/paper, runs/paper_3d)")
    ap.add_argument("--figures", default=None,
                    help="folder for seed 0's figures (docs/figures, docs/figures/3d)")
    args = ap.parse_args(argv)
    out_root = Path(args.out or ("runs/paper" if args.dim == 2 else "runs/paper_3d"))
    dirs = [run(s, out_root, dim=args.dim) for s in range(args.seeds)]
    form = [run(s, out_root, formation_only=True, dim=args.dim) for s in range(args.seeds)]
    figs = Path(args.figures or (HERE.parent / "docs" / "figures" / ("" if args.dim == 2 else "3d")))
    figs.mkdir(parents=True, exist_ok=True)
    for p in plot_run(dirs[0]):
        shutil.copy(p, figs / p.name)
    print("Formation phase alone (--set " + " --set ".join(FORMATION_ONLY) + "):\n")
    print(table(form))
    print()
    print("Settling steps of the whole runs (below the threshold from then on):\n")
    print("| seed | layer-1 error < 2% r1 | all layers < 2% | at rest | consensus steps to 3 deg "
          "| to 0.1 deg |")
    print("|---:|---:|---:|---:|---:|---:|")
    for s, d in enumerate(dirs):
        summ = ts.load_run(d)["manifest"]["summary"]
        f, c = summ["settling_step"], summ["consensus_steps"]
        print(f"| {s} | {f['layer1_err_2pct']} | {f['all_layers_err_2pct']} | {f['at_rest']} | "
              f"{c['yaw_spread_3deg']} | {c['yaw_spread_0.1deg']} |")
    print(f"\nfigures of seed 0 in {figs}")
    return 0


if __name__ == "__main__":
    from taichi_swarm.cli import script_main

    raise SystemExit(script_main(main))
