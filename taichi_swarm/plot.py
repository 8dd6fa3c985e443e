"""Figures of a finished run (headless, matplotlib Agg): ``taichi-swarm plot RUN_DIR``.

- ``fig2_distances.png``: neighbour distance of every sibling pair over steps,
  one panel per layer with a dashed line at its r_m (the paper's figure 2);
  for large runs, the max, 95th and 50th percentile of the distance error per
  layer relative to its r_m instead;
- ``fig3_yaw.png``: every UAV's yaw over steps (the paper's figure 3), each
  wrapped into the half circle around the final circular mean, so agreeing
  yaws read as one line (``yaw="unwrapped"``: the paper's unwrapped view);
  for large runs, the yaw spread and the 95th and 50th percentile of the
  yaw deviation from the mean;
- ``energy.png``: kinetic, potential and total energy, log scale;
- ``formation.png``: the final positions coloured by subgroup (the frames'
  palette); above 2000 UAVs a density image coloured by the group of the
  level with at most 18 groups.
Phase changes are marked by vertical lines; the top axis gives time in s.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .metrics import layer_column
from .runner import load_run


DENSITY_ABOVE = 2000
PALETTE_SIZE = 18
IMAGE_BINS = 400


def _density_image(x: np.ndarray, group: np.ndarray, plt) -> np.ndarray:
    """(B, B, 4) RGBA: each pixel the mean colour of its UAVs' groups, its opacity
    growing with the log of their count (empty pixels transparent)."""
    from .frames import group_colour, palette_rgb

    lo, hi = x.min(axis=0), x.max(axis=0)
    span = np.maximum(hi - lo, 1e-9)
    ij = np.clip(((x - lo) / span * IMAGE_BINS).astype(np.int64), 0, IMAGE_BINS - 1)
    flat = ij[:, 1] * IMAGE_BINS + ij[:, 0]
    rgb = palette_rgb(group_colour(np.maximum(group, 0)))
    rgb[group < 0] = 0.33
    count = np.bincount(flat, minlength=IMAGE_BINS ** 2).astype(np.float64)
    img = np.zeros((IMAGE_BINS ** 2, 4))
    for c in range(3):
        img[:, c] = np.bincount(flat, rgb[:, c], minlength=IMAGE_BINS ** 2) / np.maximum(count, 1)
    img[:, 3] = np.log1p(count) / max(np.log1p(count.max()), 1e-9)
    img[:, 3] = np.where(count > 0, 0.25 + 0.75 * img[:, 3], 0.0)
    return img.reshape(IMAGE_BINS, IMAGE_BINS, 4)


def _save(fig, path: Path) -> None:
    """Write a figure via a temporary file and a rename (never a half-written PNG)."""
    import os

    tmp = path.with_name(f".{path.stem}.tmp.png")
    try:
        fig.savefig(tmp, dpi=120)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _phase_lines(ax, manifest: dict) -> None:
    starts = manifest.get("summary", {}).get("phase_start", {})
    for name, step in starts.items():
        if name == "formation":
            continue
        ax.axvline(step, color="0.5", lw=0.8, ls="--")
        ax.text(step, 1.0, f" {name}", transform=ax.get_xaxis_transform(), fontsize=7,
                va="top", color="0.3")


def _time_axis(ax, dt: float) -> None:
    """A secondary x axis in seconds over a step axis."""
    sec = ax.secondary_xaxis("top", functions=(lambda s: s * dt, lambda t: t / dt))
    sec.set_xlabel("time [s]", fontsize=8)
    sec.tick_params(labelsize=7)


def plot_run(run_dir: str | Path, yaw: str = "wrapped") -> list[Path]:
    """Write the figures into ``run_dir``; returns their paths.

    yaw: 'wrapped' (default) or 'unwrapped' (the paper's view) for small runs.
    """
    if yaw not in ("wrapped", "unwrapped"):
        raise ValueError(f"--yaw: must be 'wrapped' or 'unwrapped', got {yaw!r}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dir = Path(run_dir)
    data = load_run(run_dir)
    man, met = data["manifest"], data["metrics"]
    if "step" not in met or met["step"].size == 0:
        raise ValueError(f"plot: {run_dir}/metrics.csv has no rows")
    steps = met["step"]
    L = int(man.get("n_layers") or 0)
    r_layer = list(man.get("layer_distances") or [])
    cfg_path = run_dir / "config.toml"
    dt = 0.02
    if cfg_path.is_file():
        from .config import load_config

        dt = load_config(cfg_path, check_files=False).model.dt
    out: list[Path] = []

    # figure 2: neighbour distances
    if "pairs" in data and L:
        pr = data["pairs"]
        fig, axes = plt.subplots(L, 1, figsize=(7, 2.4 * L), sharex=True, squeeze=False)
        for m in range(1, L + 1):
            ax = axes[m - 1, 0]
            for name, col in pr.items():
                if name.startswith(f"l{m}:"):
                    ax.plot(pr["step"], col, lw=0.8)
            if m <= len(r_layer):
                ax.axhline(r_layer[m - 1], color="k", lw=0.8, ls="--")
                ax.text(1.0, r_layer[m - 1], f" r_{m} = {r_layer[m - 1]:.3g} m",
                        transform=ax.get_yaxis_transform(), fontsize=7, va="center")
            ax.set_ylabel(f"layer {m}\ndistance [m]")
            _phase_lines(ax, man)
        axes[-1, 0].set_xlabel("step")
        _time_axis(axes[0, 0], dt)
        axes[0, 0].set_title("Distance between neighbours (every sibling pair)", fontsize=10)
    else:
        from matplotlib.lines import Line2D

        fig, ax = plt.subplots(figsize=(9, 4))
        cmap = plt.get_cmap("viridis")
        for m in range(1, L + 1):
            c = cmap((m - 1) / max(L - 1, 1))
            rm = r_layer[m - 1] if m <= len(r_layer) else 1.0
            for col, ls in ((layer_column("max", m), "-"), (layer_column("p95", m), "--"),
                            (layer_column("p50", m), ":")):
                if col in met:
                    ax.semilogy(steps, np.maximum(met[col] / rm, 1e-9), lw=1, ls=ls, color=c)
        ax.axhline(0.02, color="k", lw=0.8, ls="-.")
        ax.set_xlabel("step")
        ax.set_ylabel("|D - r_m| / r_m")
        ax.set_title("Distance error per layer, relative to r_m (dash-dot: 2%)", fontsize=10)
        styles = [Line2D([], [], color="k", ls=ls, label=lab)
                  for ls, lab in (("-", "max"), ("--", "95th percentile"), (":", "median"))]
        layers = [Line2D([], [], color=cmap((m - 1) / max(L - 1, 1)),
                         label=f"layer {m}" + (f" (r = {r_layer[m - 1]:.3g} m)"
                                               if m <= len(r_layer) else ""))
                  for m in range(1, L + 1)]
        leg = ax.legend(handles=styles, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        ax.add_artist(leg)
        ax.legend(handles=layers, fontsize=7, loc="lower left", bbox_to_anchor=(1.01, 0.0))
        _phase_lines(ax, man)
        _time_axis(ax, dt)
    fig.tight_layout()
    out.append(run_dir / "fig2_distances.png")
    _save(fig, out[-1])
    plt.close(fig)

    # figure 3: yaw
    fig, ax = plt.subplots(figsize=(7, 3.5))
    if "yaws" in data:
        yw = data["yaws"]
        cols = [col for name, col in yw.items() if name.startswith("yaw_")]
        last = np.array([c[np.isfinite(c)][-1] if np.isfinite(c).any() else 0.0 for c in cols])
        mean = float(np.arctan2(np.sin(last).sum(), np.cos(last).sum()))
        for col in cols:
            if yaw == "unwrapped":
                shown = np.degrees(np.unwrap(col))
            else:            # into the half circle around the final mean: no false branches
                shown = np.degrees(mean + np.mod(col - mean + np.pi, 2 * np.pi) - np.pi)
            ax.plot(yw["step"], shown, lw=0.8)
        ax.set_ylabel("yaw [deg]" + (" (unwrapped)" if yaw == "unwrapped" else
                                     f"\nwithin 180 of {np.degrees(mean):.1f}"))
        ax.set_title("Yaw of every UAV")
    else:
        ax.semilogy(steps, np.maximum(met["yaw_spread_deg"], 1e-9), label="spread (max)")
        for col, ls, name in (("yaw_dev_p95_deg", "--", "95th percentile"),
                              ("yaw_dev_p50_deg", ":", "median")):
            if col in met:
                ax.semilogy(steps, np.maximum(met[col], 1e-9), ls=ls, label=name)
        ax.set_ylabel("yaw deviation from the mean [deg]")
        ax.set_title("Yaw spread and percentiles")
        ax.legend(fontsize=8)
    ax.set_xlabel("step")
    _phase_lines(ax, man)
    _time_axis(ax, dt)
    fig.tight_layout()
    out.append(run_dir / "fig3_yaw.png")
    _save(fig, out[-1])
    plt.close(fig)

    # energy
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for name in ("energy", "kinetic", "potential"):
        ax.semilogy(steps, np.maximum(met[name], 1e-12), label=name, lw=1)
    ax.set_xlabel("step")
    ax.set_ylabel("energy [m^2/s^2 per unit mass]")
    ax.legend(fontsize=8)
    _phase_lines(ax, man)
    fig.tight_layout()
    out.append(run_dir / "energy.png")
    _save(fig, out[-1])
    plt.close(fig)

    # final formation
    state_path = run_dir / "state_final.npz"
    if not state_path.is_file():
        state_path = run_dir / "state_initial.npz"
    with np.load(state_path) as z:
        x = z["x"]
        psi = z["psi"]
        ids = z["id"] if "id" in z.files else np.arange(x.shape[0])   # rows after faults
    from .frames import group_colour, palette_rgb

    with np.load(run_dir / "topology.npz") as z:
        parents = {k: z[k] for k in z.files if k.startswith("parent_")}
    n = x.shape[0]
    sub = parents["parent_1"][ids] if "parent_1" in parents else np.zeros(n, np.int64)
    space = x.shape[1] == 3 and n <= DENSITY_ABOVE       # a 3-D view; large swarms from above
    fig = plt.figure(figsize=(6.5, 6))
    ax = fig.add_subplot(projection="3d") if space else fig.add_subplot()
    if n <= DENSITY_ABOVE:
        rgb = palette_rgb(group_colour(sub))
        rgb[sub < 0] = 0.33                          # frozen or removed: grey
        size = float(np.clip(4000.0 / max(n, 1), 2.0, 30.0))
        ax.scatter(*x.T, c=rgb, s=size, linewidths=0)
        if n <= 500 and not space:
            ax.quiver(x[:, 0], x[:, 1], np.cos(psi), np.sin(psi), color=rgb, scale=30,
                      width=0.003)
        what = "subgroup"
    else:
        group, level = sub.copy(), 1
        while level + 1 <= L and f"parent_{level + 1}" in parents and \
                np.unique(group[group >= 0]).size > PALETTE_SIZE:
            level += 1
            ok = group >= 0
            group[ok] = parents[f"parent_{level}"][group[ok]]
        img = _density_image(x, group, plt)
        lo, hi = x.min(axis=0), x.max(axis=0)
        ax.imshow(img, origin="lower", extent=(lo[0], hi[0], lo[1], hi[1]),
                  interpolation="nearest")
        what = f"level-{level} group (density image)"
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    if space:
        ax.set_zlabel("z [m]")
    view = " (from above)" if x.shape[1] == 3 and not space else ""
    ax.set_title(f"{state_path.stem}: n = {n}, coloured by {what}{view}", fontsize=10)
    fig.tight_layout()
    out.append(run_dir / "formation.png")
    _save(fig, out[-1])
    plt.close(fig)
    return out
