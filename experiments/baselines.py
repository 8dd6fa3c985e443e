"""Does the multi-layer graph pay off? The flat baselines head to head, at the paper's density.

    python experiments/baselines.py                          # n = 27 .. 10^6, seed 0
    python experiments/baselines.py --n 27 243 2187 --seeds 0 1 2
    python experiments/baselines.py --table-only --markdown  # the README table from the runs

Three controllers on the same start (experiments/paper_n27.toml, the paper's
density for every n, seeded): the multi-layer graph with the sequential and
with the concurrent consensus schedule, and Olfati-Saber flocking with Vicsek
headings. Migration is off (it is not part of the comparison); consensus runs
until every yaw is within 0.05 deg (``consensus.tol_deg``), so the 0.1 deg
settling step exists; the proximity columns are on. Step budgets per n (``CAPS``) keep the whole experiment within
a few hours on two cores: a run that does not settle within its budget says
so ("-" in the table), which is a result, not a failure.

Each run keeps its own directory ``OUT/<controller>_n<N>_s<seed>`` (reused if
it holds the same config's completed run: a stopped experiment continues);
``baselines.csv`` and ``baselines.png`` are written into ``OUT`` after every
run. ``--budget-s`` stops starting new runs once that much wall time is used.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np


HERE = Path(__file__).resolve().parent
PAPER = HERE / "paper_n27.toml"
CONTROLLERS = {
    "multilayer_sequential": {"controller": "multilayer", "consensus.schedule": "sequential"},
    "multilayer_concurrent": {"controller": "multilayer", "consensus.schedule": "concurrent"},
    "olfati_saber_vicsek": {"controller": "olfati_saber", "consensus.schedule": "vicsek"},
}
FINISHED = ("completed", "diverged", "stopped")
#: n -> (output.log_every, formation.max_steps cap, consensus.max_steps)
CAPS = {27: (1, 0, 20000), 243: (1, 0, 20000), 2187: (10, 0, 20000), 19683: (10, 30000, 20000),
        177147: (50, 20000, 10000), 1000000: (100, 3000, 2000)}


def caps(n: int) -> tuple[int, int, int]:
    return CAPS.get(n) or CAPS[min(CAPS, key=lambda k: abs(math.log(k / n)))]


def config_for(name: str, n: int, seed: int):
    from taichi_swarm.config import load_config

    log_every, form_cap, cons = caps(n)
    sets = {"n": n, "seed": seed, "migration.enabled": False, "output.proximity": '"yes"',
            "output.log_every": log_every, "output.checkpoint_every": 0,
            "consensus.max_steps": cons, "consensus.tol_deg": 0.05, **CONTROLLERS[name]}
    cfg0 = load_config(PAPER, [f"{k}={_toml(v)}" for k, v in sets.items()])
    if form_cap and cfg0.formation_max_steps > form_cap:
        sets["formation.max_steps"] = form_cap
    return load_config(PAPER, [f"{k}={_toml(v)}" for k, v in sets.items()])


def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str) and not v.startswith('"'):
        return f'"{v}"'
    return str(v)


def facts(name: str, run_dir: Path) -> dict:
    """The compared numbers of one finished run, read from its files."""
    from taichi_swarm.experiment import run_facts
    from taichi_swarm.io import read_csv, read_json

    f = run_facts(run_dir)
    man = read_json(run_dir / "manifest.json")
    s = man.get("summary", {})
    met = read_csv(run_dir / "metrics.csv")
    settle = s.get("settling_step", {})
    form_rows = met["phase"] == "formation"
    if name.startswith("olfati"):       # a connected lattice: deviation energy < 0.01, one component
        from taichi_swarm.settling import settling_step

        ok = (met["deviation_energy"] < 0.01) & (met["components"] == 1)
        keep = form_rows | (np.arange(form_rows.size) == int(form_rows.sum()))
        shape = settling_step(met["step"][keep], ok[keep])
    else:
        shape = settle.get("all_layers_err_2pct")
    rest = settle.get("at_rest")
    both = None if shape is None or rest is None else max(shape, rest)
    last = {k: (met[k][form_rows][-1] if form_rows.any() else met[k][0])
            for k in ("components", "deviation_energy", "comm_mean", "comm_max", "min_dist")}
    return {"controller": name, "n": f["n"], "seed": f["seed"], "status": f["status"],
            "layers": f["layers"], "formation_steps": f["formation_steps"],
            "settle_shape": shape, "settle_at_rest": rest, "settle_formation": both,
            "consensus_steps_3deg": f["consensus_steps_3deg"],
            "consensus_steps_0.1deg": f["consensus_steps_0.1deg"],
            "components_end_formation": int(last["components"]),
            "deviation_energy_end_formation": float(last["deviation_energy"]),
            "min_dist_over_run_m": f["min_dist_m"],
            "min_dist_end_formation_m": float(last["min_dist"]),
            "comm_mean": float(last["comm_mean"]), "comm_max": int(last["comm_max"]),
            "max_speed_end_formation": float(met["max_speed"][form_rows][-1]) if form_rows.any()
            else None,
            "steps": f["steps"], "ms_per_step": f["ms_per_step"], "wall_s": f["wall_s"]}


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [("settle_shape", "shape reached: layers < 2% r / lattice dev. < 0.01 [step]"),
            ("consensus_steps_3deg", "consensus to 3 deg [steps]"),
            ("components_end_formation", "components (end of formation)"),
            ("min_dist_end_formation_m", "min distance, end of formation [m] (cap r_1)"),
            ("comm_mean", "values received per UAV per step"),
            ("ms_per_step", "wall time per step [ms]")]
    fig, axes = plt.subplots(2, 3, figsize=(13, 7.5))
    for ax, (k, label) in zip(axes.ravel(), keys):
        for i, name in enumerate(CONTROLLERS):
            pts = sorted((r["n"], r[k]) for r in rows if r["controller"] == name
                         and r.get(k) not in (None, ""))
            if pts:
                ax.plot(*zip(*pts), "o-", color=f"C{i}", label=name)
        ax.set_xscale("log")
        if k not in ("min_dist_end_formation_m",):
            ax.set_yscale("log")
        ax.set_xlabel("n")
        ax.set_title(label, fontsize=10)
        ax.grid(alpha=0.3)
    handles = [plt.Line2D([], [], color=f"C{i}", marker="o", label=name)
               for i, name in enumerate(CONTROLLERS)]
    fig.legend(handles=handles, loc="lower center", ncol=3, fontsize=9)
    fig.suptitle("multi-layer graph vs flat baselines, the paper's density (missing: not "
                 "reached within the step budget)", fontsize=10)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    tmp.replace(path)
    plt.close(fig)


def markdown(rows: list[dict]) -> str:
    def v(x, fmt="{}"):
        return "-" if x in (None, "") else fmt.format(x)

    out = ["| controller | n | shape reached / at rest / formation steps | consensus to 3 / 0.1 deg "
           "| components | min dist [m] | dev. energy | comm mean / max | ms/step |",
           "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in sorted(rows, key=lambda r: (r["n"], list(CONTROLLERS).index(r["controller"]))):
        out.append(f"| {r['controller']} | {r['n']} | {v(r['settle_shape'])} / "
                   f"{v(r['settle_at_rest'])} / {v(r['formation_steps'])} | "
                   f"{v(r['consensus_steps_3deg'])} / "
                   f"{v(r['consensus_steps_0.1deg'])} | {r['components_end_formation']} | "
                   f"{v(r['min_dist_end_formation_m'], '{:.3g}')} | "
                   f"{r['deviation_energy_end_formation']:.3g} | {r['comm_mean']:.3g} / "
                   f"{r['comm_max']} | {v(r['ms_per_step'], '{:.3g}')} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    from taichi_swarm.cli import real_number, script_parser, thread_count, whole_number

    ap = script_parser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", nargs="+", type=whole_number(1), default=sorted(CAPS))
    ap.add_argument("--seeds", nargs="+", type=whole_number(0), default=[0])
    ap.add_argument("--controllers", nargs="+", default=list(CONTROLLERS),
                    choices=list(CONTROLLERS))
    ap.add_argument("--out", default="runs/baselines")
    ap.add_argument("--threads", type=thread_count, default=0)
    ap.add_argument("--budget-s", type=real_number(0, above=True), default=6 * 3600.0,
                    help="start no new run after this much wall time [s]")
    ap.add_argument("--table-only", action="store_true", help="only read the runs there are")
    ap.add_argument("--markdown", action="store_true", help="print the README table")
    a = ap.parse_args(argv)
    from taichi_swarm.experiment import ensure_run, write_csv

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows: list[dict] = []
    for n in a.n:
        for seed in a.seeds:
            for name in a.controllers:
                run_dir = out / f"{name}_n{n}_s{seed}"
                if not a.table_only and time.perf_counter() - t0 < a.budget_s:
                    print(f"{name} n={n} seed={seed} ...", flush=True)
                    ensure_run(config_for(name, n, seed), run_dir, threads=a.threads)
                man = run_dir / "manifest.json"
                if man.is_file() and json.loads(man.read_text()).get("status") in FINISHED:
                    try:
                        rows.append(facts(name, run_dir))
                    except (KeyError, ValueError, IndexError) as exc:
                        print(f"  {run_dir}: not tabulated ({exc})", file=sys.stderr)
                if rows:
                    write_csv(out / "baselines.csv", rows)
                    plot(rows, out / "baselines.png")
    if a.markdown:
        print(markdown(rows))
    print(f"wrote {out / 'baselines.csv'}, {out / 'baselines.png'} ({len(rows)} runs)")
    return 0


if __name__ == "__main__":
    from taichi_swarm.cli import script_main

    raise SystemExit(script_main(main))
