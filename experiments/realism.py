"""How much sensing noise, delay, loss and wind does the formation survive?

    python experiments/realism.py                        # n = 2187, seeds 0-2, both controllers
    python experiments/realism.py --n 100000 --seeds 0 --controllers multilayer --levels 3
    python experiments/realism.py --table-only --markdown

One condition of ``[realism]`` at a time, from zero up to where the formation
breaks, on the start of experiments/paper_n27.toml (the paper's density for
every n, seeded), for the multi-layer graph and the Olfati-Saber baseline:

- ``sensing_sigma`` (white position noise per axis [m]), ``delay`` [s],
  ``p_loss``, ``gust_sigma`` (gusts of 1 s correlation time [m/s]): the
  formation phase only, run for its whole budget (``formation.min_steps =
  max_steps``), measured over its last quarter;
- ``wind`` (a uniform wind along +y [m/s]; the course is the agreed yaw, not
  known in advance): the whole run, measured in migration.

Per run: the layer-1 error (the window's mean of each row's p95, and its max) and the
worst layer's p95 error relative to its r_m (for the flat lattice, which has
no layers, both are the RMS relative distance error sqrt(deviation energy),
so 10% is its lattice criterion, deviation energy 0.01); the minimum distance and the most
pairs closer than the safety distance (0.25 r_1) at once in the window
("collisions"); the proximity graph's components at the end; for the wind, the
formation's velocity off its course at the end of migration: across the mean
yaw, and the shortfall along it. A condition breaks the formation at the first
level where, in any seed, the run diverges or the layer-1 p95 error exceeds 10% of r_1 (for
the flat lattice, whose error only covers the links that still exist, also
when it falls into more than one component); the first collision is reported
separately.

Runs are kept in ``OUT/<controller>_n<N>_<condition>_<level>_s<seed>`` (reused
when complete: a stopped experiment continues); ``realism.csv``, one plot per
condition (``realism_<condition>.png``) and ``breaks.csv`` are rewritten after
every run.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
PAPER = HERE / "paper_n27.toml"
CONTROLLERS = {"multilayer": {"controller": '"multilayer"'},
               "olfati_saber": {"controller": '"olfati_saber"'}}
#: condition -> (config key, levels from zero to failure, unit)
CONDITIONS = {
    "sensing_sigma": ("realism.sensing_sigma", [0.0, 0.01, 0.02, 0.05, 0.1, 0.2, 0.3, 0.5], "m"),
    "delay": ("realism.delay", [0.0, 0.02, 0.04, 0.06, 0.08, 0.1, 0.2, 0.4, 0.8], "s"),
    "p_loss": ("realism.p_loss", [0.0, 0.2, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.98], ""),
    "gust_sigma": ("realism.gust_sigma", [0.0, 0.1, 0.3, 1.0, 2.0, 3.0], "m/s"),
    "wind": ("realism.wind", [0.0, 1.0, 2.0, 4.0, 8.0], "m/s"),
}
FINISHED = ("completed", "diverged", "stopped")
ERR_LIMIT = 0.10               # of r_1: the formation is broken above it


def sets_for(controller: str, n: int, seed: int, condition: str, level: float) -> dict:
    key = CONDITIONS[condition][0]
    sets = {"n": n, "seed": seed, "output.log_every": 10, "output.checkpoint_every": 0,
            "output.proximity": '"yes"', **CONTROLLERS[controller]}
    if condition == "wind":
        sets.update({"consensus.max_steps": 2000, "migration.duration": 20.0})
        if level:
            sets[key] = f"[0.0, {level}]"
    else:
        sets.update({"consensus.enabled": "false", "migration.enabled": "false"})
        if level:
            sets[key] = level
    return sets


def config_for(controller: str, n: int, seed: int, condition: str, level: float):
    from taichi_swarm.config import load_config

    sets = sets_for(controller, n, seed, condition, level)
    cfg0 = load_config(PAPER, [f"{k}={v}" for k, v in sets.items()])
    if condition != "wind":          # the whole budget: a steady window to measure
        sets["formation.min_steps"] = cfg0.formation_max_steps
    return load_config(PAPER, [f"{k}={v}" for k, v in sets.items()])


def run_name(controller: str, n: int, condition: str, level: float, seed: int) -> str:
    if level == 0:                   # the ideal runs are shared by the conditions
        condition = "wind" if condition == "wind" else "ideal"
    return f"{controller}_n{n}_{condition}_{level:g}_s{seed}"


def facts(run_dir: Path, condition: str) -> dict:
    """The measured numbers of one finished run (see the module docstring)."""
    from taichi_swarm.io import read_csv, read_json

    man = read_json(run_dir / "manifest.json")
    met = read_csv(run_dir / "metrics.csv")
    r = man.get("layer_distances") or []
    phase = met["phase"]
    if condition == "wind":
        sel = np.nonzero(phase == "migration")[0]
    else:
        form = np.nonzero(phase == "formation")[0]
        sel = form[int(0.75 * form.size):]
    row = {"status": man.get("status"), "rows": int(sel.size)}
    if not sel.size:
        return row
    r1 = float(r[0]) if r else 2.0
    if "err_p95_l1" in met:
        p95 = met["err_p95_l1"][sel].astype(float)
        row.update(err_l1_p95=float(np.mean(p95)), err_l1_max=float(np.max(
            met["err_max_l1"][sel].astype(float))), err_l1_rel=float(np.mean(p95)) / r1)
        worst = 0.0
        for m, rm in enumerate(r, start=1):
            col = f"err_p95_l{m}"
            if col in met:
                worst = max(worst, float(np.mean(met[col][sel].astype(float))) / float(rm))
        row["err_worst_rel"] = worst
    dev = met.get("deviation_energy")
    if dev is not None and dev[sel[-1]] != "":
        row["deviation_energy"] = float(dev[sel].astype(float).mean())
        if "err_l1_rel" not in row:      # a flat lattice: the RMS of (D - d) / d over its pairs
            row["err_l1_rel"] = row["err_worst_rel"] = float(np.sqrt(row["deviation_energy"]))
    row["min_dist"] = float(np.min(met["min_dist"][sel].astype(float)))
    row["collisions"] = int(np.max(met["near_miss"][sel].astype(float)))
    comp = met.get("components")
    row["components"] = int(float(comp[sel[-1]])) if comp is not None and comp[sel[-1]] != "" \
        else ""
    for c in ("info_age", "view_error"):
        if c in met:
            row[c] = float(met[c][sel].astype(float).mean())
    return row


def drift(run_dir: Path, cfg) -> dict:
    """The formation's velocity off its course at the end of migration [m/s], from the
    final state: across the course (the mean yaw) and the shortfall along it."""
    try:
        with np.load(run_dir / "state_final.npz") as z:
            v, psi = z["v"], z["psi"]
    except (OSError, KeyError):
        return {}
    yaw = np.arctan2(np.sin(psi).mean(), np.cos(psi).mean())
    along, across = np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])
    vm = v.mean(axis=0)
    return {"drift_across": float(abs(vm @ across)),
            "slowdown_along": float(cfg.migration.speed - vm @ along)}


def breaks(rows: list[dict]) -> list[dict]:
    """Per controller, n and condition: the first level at which any seed breaks."""
    out = []
    keys = sorted({(r["controller"], r["n"], r["condition"]) for r in rows if r["condition"] != "wind"})
    for ctl, n, cond in keys:
        sel = [r for r in rows if (r["controller"], r["n"], r["condition"]) == (ctl, n, cond)]
        first_err = first_col = ""
        for lev in sorted({r["level"] for r in sel}):
            at = [r for r in sel if r["level"] == lev]
            if first_err == "" and any(r.get("err_l1_rel", 0) > ERR_LIMIT
                                       or r.get("status") == "diverged"
                                       or (ctl != "multilayer" and r.get("components", 1) != ""
                                           and int(r.get("components", 1)) > 1)
                                       for r in at):
                first_err = lev
            if first_col == "" and any(r.get("collisions", 0) > 0 for r in at):
                first_col = lev
        out.append({"controller": ctl, "n": n, "condition": cond,
                    "error_over_10pct_r1_at": first_err, "first_collision_at": first_col,
                    "levels": " ".join(f"{lev:g}" for lev in sorted({r["level"] for r in sel}))})
    return out


def plot(rows: list[dict], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for cond, (_, levels, unit) in CONDITIONS.items():
        sel = [r for r in rows if r["condition"] == cond]
        if not sel:
            continue
        fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
        for ctl in sorted({r["controller"] for r in sel}):
            for n in sorted({r["n"] for r in sel}):
                pts = sorted(((r["level"], r) for r in sel if r["controller"] == ctl and r["n"] == n),
                             key=lambda p: p[0])
                lv = sorted({p[0] for p in pts})
                xs = np.array(lv) + (1e-3 if cond != "wind" else 0.0)

                def med(key, pts=pts):
                    return [np.median([r.get(key, np.nan) if r.get(key, "") != "" else np.nan
                                       for q, r in pts if q == v]) for v in lv]

                lab = f"{ctl} n={n}"
                axes[0].plot(xs, med("err_l1_rel"), "o-", label=lab)
                axes[1].plot(xs, med("min_dist"), "o-", label=lab)
                axes[2].plot(xs, med("collisions"), "o-", label=lab)
        axes[0].axhline(ERR_LIMIT, color="r", ls=":", label="10% of r_1")
        for ax, t in zip(axes, ("layer-1 error p95 / r_1 (flat: RMS lattice error)",
                                "minimum distance [m]",
                                "pairs closer than the safety distance")):
            ax.set_xlabel(f"{cond} [{unit}]" if unit else cond)
            ax.set_title(t)
            if cond != "wind":
                ax.set_xscale("symlog", linthresh=min(v for v in levels if v > 0))
                ax.set_xlim(left=0.0)
            ax.grid(alpha=0.3)
        axes[0].set_yscale("log")
        axes[0].legend(fontsize=7)
        fig.suptitle(f"{cond}: median of the seeds ({'migration' if cond == 'wind' else 'last quarter of the formation'})")
        fig.tight_layout()
        fig.savefig(out / f"realism_{cond}.png", dpi=110)
        plt.close(fig)


def markdown(rows: list[dict], brk: list[dict]) -> str:
    lines = ["| controller | n | condition | level | seeds | layer-1 p95 / r_1 (median) | "
             "worst layer p95 / r_m | min distance [m] | collisions | components |",
             "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
    keys = sorted({(r["controller"], r["n"], r["condition"], r["level"]) for r in rows})
    for ctl, n, cond, lev in keys:
        at = [r for r in rows if (r["controller"], r["n"], r["condition"], r["level"])
              == (ctl, n, cond, lev)]

        def med(k, at=at):
            v = [r[k] for r in at if r.get(k, "") != ""]
            return f"{np.median(v):.3g}" if v else "-"

        mind = min((r["min_dist"] for r in at if "min_dist" in r), default=float("nan"))
        col = max((r.get("collisions", 0) for r in at), default=0)
        lines.append(f"| {ctl} | {n} | {cond} | {lev:g} | {len(at)} | {med('err_l1_rel')} | "
                     f"{med('err_worst_rel')} | {mind:.3g} | {col} | {med('components')} |")
    lines += ["", "| controller | n | condition | error > 10% r_1 from | first collision at |",
              "|---|---:|---|---:|---:|"]
    for b in brk:
        top = b["levels"].split()[-1]
        lines.append(f"| {b['controller']} | {b['n']} | {b['condition']} | "
                     f"{b['error_over_10pct_r1_at'] if b['error_over_10pct_r1_at'] != '' else f'not up to {top}'} | "
                     f"{b['first_collision_at'] if b['first_collision_at'] != '' else f'not up to {top}'} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from taichi_swarm.cli import real_number, script_parser, thread_count, whole_number

    ap = script_parser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", nargs="+", type=whole_number(1), default=[2187])
    ap.add_argument("--seeds", nargs="+", type=whole_number(0), default=[0, 1, 2])
    ap.add_argument("--controllers", nargs="+", default=list(CONTROLLERS),
                    choices=list(CONTROLLERS))
    ap.add_argument("--conditions", nargs="+", default=list(CONDITIONS), choices=list(CONDITIONS))
    ap.add_argument("--levels", type=whole_number(0), default=0,
                    help="use only this many levels of each condition (0: all), spread over its list")
    ap.add_argument("--out", default="runs/realism")
    ap.add_argument("--threads", type=thread_count, default=0)
    ap.add_argument("--budget-s", type=real_number(0, above=True), default=6 * 3600.0,
                    help="start no new run after this much wall time [s]")
    ap.add_argument("--table-only", action="store_true", help="only read the runs there are")
    ap.add_argument("--markdown", action="store_true", help="print the README tables")
    a = ap.parse_args(argv)
    from taichi_swarm.experiment import ensure_run, write_csv

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows: list[dict] = []
    for n in a.n:
        for cond in a.conditions:
            levels = CONDITIONS[cond][1]
            if a.levels and a.levels < len(levels):
                idx = np.unique(np.round(np.linspace(0, len(levels) - 1, a.levels)).astype(int))
                levels = [levels[i] for i in idx]
            for ctl in a.controllers:
                for lev in levels:
                    for seed in a.seeds:
                        run_dir = out / run_name(ctl, n, cond, lev, seed)
                        cfg = config_for(ctl, n, seed, cond, lev)
                        man = run_dir / "manifest.json"
                        done = man.is_file() and json.loads(man.read_text()).get(
                            "status") in FINISHED      # a diverged run is a result too
                        if not done and not a.table_only and \
                                time.perf_counter() - t0 < a.budget_s:
                            print(f"{ctl} n={n} {cond}={lev:g} seed={seed} ...", flush=True)
                            ensure_run(cfg, run_dir, threads=a.threads)
                        if not (man.is_file() and
                                json.loads(man.read_text()).get("status") in FINISHED):
                            continue
                        row = {"controller": ctl, "n": n, "condition": cond, "level": lev,
                               "seed": seed, **facts(run_dir, cond)}
                        if cond == "wind":
                            row.update(drift(run_dir, cfg))
                        rows.append(row)
                        write_csv(out / "realism.csv", rows)
                        write_csv(out / "breaks.csv", breaks(rows))
                        plot(rows, out)
    if a.markdown:
        print(markdown(rows, breaks(rows)))
    print(f"wrote {out / 'realism.csv'}, {out / 'breaks.csv'}, plots ({len(rows)} runs)")
    return 0


if __name__ == "__main__":
    from taichi_swarm.cli import script_main

    raise SystemExit(script_main(main))
