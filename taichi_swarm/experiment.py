"""Helpers of the experiment scripts: runs that are kept, and the facts of a run.

``ensure_run(cfg, run_dir)`` runs a config into its own run directory, or
reuses that directory when it already holds a completed run of the same
resolved config (so a stopped experiment continues where it was, and never
deletes or overwrites a completed run); an interrupted run there is resumed.
A directory that holds a run of another config is an error. A run stopped by a
signal (Ctrl-C, SIGTERM) stops the experiment (``SystemExit`` with a one-line
message) rather than going on to the next run.

``run_facts(run_dir)`` reads a finished run directory and returns the numbers
the experiments tabulate: settling steps (see :mod:`taichi_swarm.settling`),
errors relative to each layer's distance, minimum distance, peak speed, wall
time.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from .config import Config, load_config, same_config
from .io import atomic_write_text, read_csv
from .metrics import layer_column


def ensure_run(cfg: Config, run_dir: str | Path, threads: int = 0) -> Path:
    """Run ``cfg`` into ``run_dir`` unless it already holds this config's completed run."""
    from .runner import resume, run

    run_dir = Path(run_dir)
    man = run_dir / "manifest.json"
    if man.is_file():
        if not same_config(run_dir / "config.toml", cfg):
            raise ValueError(f"{run_dir}: holds a run of another config; choose another --out")
        status = json.loads(man.read_text()).get("status")
        if status == "completed":
            return run_dir
        if (run_dir / "checkpoint.npz").is_file() and status == "interrupted":
            _stop_if_interrupted(resume(run_dir, threads=threads, raise_signals=False), run_dir)
            return run_dir
        raise ValueError(f"{run_dir}: holds a {status} run; move it away to run it again")
    _stop_if_interrupted(run(cfg, run_dir, threads=threads, raise_signals=False), run_dir)
    return run_dir


def _stop_if_interrupted(result: Any, run_dir: Path) -> None:
    """A run stopped by a signal (Ctrl-C, SIGTERM) stops the whole experiment: exit with a
    one-line message, the run kept for resuming."""
    if result.status == "interrupted" or result.interrupted_by:
        raise SystemExit(f"{run_dir}: {result.message}; the experiment stopped (run the same "
                         "command again to resume it)")


def run_facts(run_dir: str | Path) -> dict[str, Any]:
    """The tabulated numbers of one finished run (see the module docstring)."""
    run_dir = Path(run_dir)
    man = json.loads((run_dir / "manifest.json").read_text())
    cfg = load_config(run_dir / "config.toml")
    met = read_csv(run_dir / "metrics.csv")
    s = man.get("summary", {})
    r = list(man.get("layer_distances") or cfg.layer_distances(int(man.get("n_layers", 0))))
    L = len(r)
    phase = met.get("phase", np.zeros(0, str))
    ps = s.get("phase_start", {})
    end_form = min([ps[p] for p in ("consensus", "migration", "done") if p in ps],
                   default=man.get("steps"))
    step = met.get("step", np.zeros(0))

    def rel_err(mask: np.ndarray) -> tuple[float | None, float | None]:
        if L == 0 or not mask.any():
            return None, None
        per = [float(met[layer_column("max", m)][mask].max() / r[m - 1])
               for m in range(1, L + 1)]
        return per[0], max(per)

    in_form = step <= (end_form if end_form is not None else np.inf)
    at_end = np.zeros(step.shape, bool)          # the last logged row of the formation phase
    if in_form.any():
        at_end[np.nonzero(in_form)[0][-1]] = True
    top_err_end = (float(met[layer_column("max", L)][at_end][0] / r[-1])
                   if L and at_end.any() else None)
    mig = phase == "migration"
    mig_l1, mig_all = rel_err(mig)
    settle = s.get("settling_step", {})
    cons = s.get("consensus_steps", {})
    start = s.get("start", {})
    steps = int(man.get("steps") or 0)
    wall = float(man.get("wall_time_s") or 0.0)
    return {
        "n": cfg.n, "N0": cfg.N0, "seed": cfg.seed, "status": man.get("status"),
        "layers": L, "r_top_m": r[-1] if r else None, "r_rule": cfg.model.r_rule,
        "collision": cfg.model.collision,
        "side_m": start.get("side_m"), "density_per_m2": start.get("density_per_m2"),
        **({"dim": 3, "density_per_m3": start.get("density_per_m3")} if cfg.dim == 3 else {}),
        "start_min_dist_m": start.get("min_dist_m"), "start_near_miss": start.get("near_miss"),
        "formation_steps": end_form, "closing_steps_predicted": cfg.closing_steps,
        "settle_layers": ";".join("" if v is None else str(v)
                                  for v in s.get("settling_step_layer", [])),
        "settle_l1_2pct": settle.get("layer1_err_2pct"),
        "settle_all_2pct": settle.get("all_layers_err_2pct"),
        "settle_at_rest": settle.get("at_rest"),
        "consensus_steps_3deg": cons.get("yaw_spread_3deg"),
        "consensus_steps_0.1deg": cons.get("yaw_spread_0.1deg"),
        "formation_end_err_l1_rel": (float(met[layer_column("max", 1)][at_end][0] / r[0])
                                     if L and at_end.any() else None),
        "formation_end_err_top_rel": top_err_end,
        "migration_err_l1_rel": mig_l1, "migration_err_max_rel": mig_all,
        "min_dist_m": s.get("min_dist_over_run"),
        "peak_speed_m_s": float(met["max_speed"].max()) if "max_speed" in met else None,
        "steps": steps, "wall_s": round(wall, 1),
        "ms_per_step": round(wall / max(steps, 1) * 1e3, 3),
    }


def fit_power_law(n: list[float], y: list[float]) -> tuple[float, float] | None:
    """Least-squares fit of log y = log c + slope log n: (slope, c), None with < 2 points."""
    pts = [(a, b) for a, b in zip(n, y) if a and b and a > 0 and b > 0]
    if len(set(a for a, _ in pts)) < 2:
        return None
    lx = np.log([a for a, _ in pts])
    ly = np.log([b for _, b in pts])
    slope, icpt = np.polyfit(lx, ly, 1)
    return float(slope), float(math.exp(icpt))


def write_csv(path: str | Path, rows: list[dict[str, Any]]) -> None:
    """Rows as CSV (the union of their keys, in first-seen order), written atomically."""
    import csv
    import io

    keys: list[str] = []
    for row in rows:
        keys += [k for k in row if k not in keys]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys, restval="")
    w.writeheader()
    for row in rows:
        w.writerow({k: ("" if v is None else v) for k, v in row.items()})
    atomic_write_text(Path(path), buf.getvalue())
