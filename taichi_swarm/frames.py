"""Headless frame dumps and MP4 videos of a run.

Frames are PNGs rendered with Taichi's offscreen GUI (no display, no GPU):
UAVs coloured by their level-m group, frozen UAVs grey, headings as arrows
for small swarms, disc obstacles, and the step, phase and time stamped in a
corner. A 3-D run is drawn from above (``output.frame_view = "top"``, the higher
UAVs over the lower) or from the side (``"side"``: x across, z up), coloured by
group or by altitude (``output.frame_color = "altitude"``, viridis, low to high,
with the range stamped); obstacles as their outlines in that view. The view follows the swarm (its bounding box, ignoring the 0.1% most
outlying UAVs for large swarms) and the point size adapts to n. Files are
``frames/frame_<step>.png``, each written to a temporary name and renamed.

``make_video`` turns them into an MP4 with imageio + imageio-ffmpeg (the
optional ``video`` extra, whose wheel carries the encoder).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from .simulation import Engine

# matplotlib's tab20 without its greys (grey is for frozen UAVs), as 0xRRGGBB; frames
# and formation.png colour group k with PALETTE[group_colour(k)]
PALETTE = np.array([0x1F77B4, 0xAEC7E8, 0xFF7F0E, 0xFFBB78, 0x2CA02C, 0x98DF8A, 0xD62728,
                    0xFF9896, 0x9467BD, 0xC5B0D5, 0x8C564B, 0xC49C94, 0xE377C2, 0xF7B6D2,
                    0xBCBD22, 0xDBDB8D, 0x17BECF, 0x9EDAE5], np.uint32)
FROZEN = 0x555555
HEADINGS_UP_TO = 300


def group_colour(group: np.ndarray) -> np.ndarray:
    """Palette index of each group id (neighbouring ids get distinct colours)."""
    return (np.asarray(group, np.int64) * 7) % PALETTE.size


def palette_rgb(index: np.ndarray) -> np.ndarray:
    """(k, 3) float RGB in [0, 1] of palette indices (for matplotlib)."""
    c = PALETTE[np.asarray(index)]
    return np.stack([(c >> 16) & 255, (c >> 8) & 255, c & 255], axis=-1) / 255.0


def scale_bar_length(view_m: float) -> float:
    """A round length (1, 2 or 5 x 10^k m) of about a fifth of ``view_m``."""
    target = max(view_m / 5.0, 1e-9)
    if not np.isfinite(target):
        return 1.0
    k = 10.0 ** np.floor(np.log10(target))       # (log10 may round up to the next power:
    return float(max(m * k for m in (0.5, 1, 2, 5) if m * k <= target))   # then 0.5 k)


class FrameWriter:
    """Writes one PNG per call of :meth:`write` into ``run_dir/frames``."""

    def __init__(self, run_dir: Path, size: int, color_level: int, discs: tuple,
                 view: str = "top", color: str = "group", spheres: tuple = (),
                 floor_z: float | None = None):
        import taichi as ti

        self.dir = Path(run_dir) / "frames"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.size = size
        self.color_level = color_level
        self.discs = np.asarray(discs, np.float64).reshape(-1, 3)
        self.spheres = np.asarray(spheres, np.float64).reshape(-1, 4)
        self.view, self.color, self.floor_z = view, color, floor_z
        self.gui = ti.GUI("taichi_swarm", res=(size, size), show_gui=False,
                          background_color=0xFFFFFF)

    def write(self, sim: "Engine", phase: str, time_s: float) -> Path:
        """Render the current state; returns the PNG's path."""
        x3 = sim.fields.swarm.x.to_numpy()[: sim.n].astype(np.float64)
        dim = x3.shape[1]
        axes = [0, 2] if (dim == 3 and self.view == "side") else [0, 1]
        x = x3[:, axes]
        na = sim.n_active
        act = x[:na]
        if na > 1000:
            lo = np.percentile(act, 0.05, axis=0)
            hi = np.percentile(act, 99.95, axis=0)
        else:
            lo, hi = act.min(axis=0), act.max(axis=0)
        centre = 0.5 * (lo + hi)
        r0 = sim.cfg.model.r0
        half = 0.5 * max(float(np.max(hi - lo)), 4.0 * r0) * 1.1 + 0.5 * r0
        scale = 0.5 / half                                  # world -> [0, 1]
        pos = ((x - centre) * scale + 0.5).astype(np.float32)
        level = min(self.color_level, sim.L)
        colors = np.full(sim.n, FROZEN, np.uint32)
        z_range = None
        if self.color == "altitude" and dim == 3:
            z = x3[:na, 2]
            z_range = (float(z.min()), float(z.max())) if na else (0.0, 0.0)
            colors[:na] = altitude_colours(z, *z_range)
        elif level >= 1:
            anc = sim.topology.ancestor_of_slots(level)
            colors[:na] = PALETTE[group_colour(anc)]
        else:
            colors[:na] = PALETTE[0]
        radius = float(np.clip(0.6 * self.size / np.sqrt(max(sim.n, 1)), 0.6, 6.0))
        gui = self.gui
        self._obstacles(gui, centre, scale, axes, dim)
        order = np.argsort(x3[:, 2], kind="stable") if dim == 3 and self.view == "top" \
            else np.arange(sim.n)                     # from above: the higher UAVs on top
        gui.circles(pos[order], radius=radius, color=colors[order])
        if sim.n <= HEADINGS_UP_TO and axes == [0, 1]:
            psi = sim.fields.swarm.psi.to_numpy()[:na].astype(np.float64)
            d = np.stack([np.cos(psi), np.sin(psi)], 1) * (0.4 * r0 * scale)
            gui.arrows(pos[:na], d.astype(np.float32), radius=1, color=0x333333)
        view = "" if dim == 2 else f"   {self.view} view"
        gui.text(f"step {sim.step_count}   {phase}   t = {time_s:.2f} s   n = {sim.n_active}{view}",
                 (0.02, 0.98), font_size=max(12, self.size // 40), color=0x000000)
        if z_range is not None:
            gui.text(f"altitude {z_range[0]:.4g} .. {z_range[1]:.4g} m (dark .. bright)",
                     (0.02, 0.94), font_size=max(12, self.size // 45), color=0x000000)
        bar = scale_bar_length(2.0 * half)                 # scale bar, bottom left
        gui.line((0.04, 0.04), (0.04 + bar * scale, 0.04), radius=2, color=0x000000)
        gui.text(f"{bar:g} m", (0.04, 0.085), font_size=max(12, self.size // 45), color=0x000000)
        path = self.dir / f"frame_{sim.step_count:08d}.png"
        tmp = self.dir / f".tmp_{sim.step_count:08d}.png"
        gui.show(str(tmp))
        os.replace(tmp, path)
        return path

    def _obstacles(self, gui, centre: np.ndarray, scale: float, axes: list[int], dim: int) -> None:
        """Discs (cylinders in 3-D), spheres and the floor, in the frame's view."""
        def to_px(p):
            return tuple((np.asarray(p, np.float64) - centre) * scale + 0.5)

        side = axes == [0, 2]
        for cx, cy, rad in self.discs:
            if side:                                   # a cylinder seen from the side: a band
                x0, x1 = (float(np.clip(to_px([c, 0.0])[0], -0.01, 1.01))
                          for c in (cx - rad, cx + rad))
                if x1 > x0:
                    for k in range(int(np.ceil((x1 - x0) * self.size)) + 1):
                        xk = min(x0 + k / self.size, x1)
                        gui.line((xk, 0.0), (xk, 1.0), radius=1, color=0xBBBBBB)
            else:
                gui.circle(to_px([cx, cy]), radius=max(rad * scale * self.size, 1.0),
                           color=0xBBBBBB)
        for cx, cy, cz, rad in self.spheres:
            c = [cx, cz] if side else [cx, cy]
            gui.circle(to_px(c), radius=max(rad * scale * self.size, 1.0), color=0xBBBBBB)
        if side and self.floor_z is not None:
            zf = float(np.clip(to_px([0.0, self.floor_z])[1], 0.0, 1.0))
            gui.line((0.0, zf), (1.0, zf), radius=2, color=0x886644)


def altitude_colours(z: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """0xRRGGBB of altitudes z [m] on matplotlib's viridis, lo dark to hi bright."""
    from matplotlib import colormaps

    t = (np.asarray(z, np.float64) - lo) / (hi - lo) if hi > lo else np.full(len(z), 0.5)
    rgb = (colormaps["viridis"](np.clip(t, 0.0, 1.0))[:, :3] * 255).round().astype(np.uint32)
    return (rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]


def list_frames(run_dir: str | Path) -> list[Path]:
    return sorted((Path(run_dir) / "frames").glob("frame_*.png"))


def make_video(run_dir: str | Path, fps: float = 30.0, out: str | Path | None = None) -> Path:
    """Encode ``run_dir/frames/*.png`` into an H.264 MP4; returns its path."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ValueError(f"video: {run_dir} is not a directory (a run directory with frames/)")
    if out is not None and not str(out).strip():
        raise ValueError("--out: must be a file name (empty: give none for RUN_DIR/video.mp4)")
    out = Path(out) if out else run_dir / "video.mp4"
    if out.exists():
        raise ValueError(f"--out: {out} exists (a video is never written over a file)")
    frames = list_frames(run_dir)
    if not frames:
        raise ValueError(f"video: {run_dir} has no frames (run with output.frame_every > 0)")
    if fps <= 0:
        raise ValueError(f"--fps: must be > 0, got {fps}")
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401  (the encoder binary)
    except ImportError:
        raise ValueError("video: needs imageio and imageio-ffmpeg: "
                         "pip install 'taichi_swarm[video]'") from None
    where = out.parent
    if not where.is_dir() or not os.access(where, os.W_OK | os.X_OK):
        raise ValueError(f"--out: {out} cannot be written (its folder {where} is not a "
                         "writable directory)")
    tmp = out.with_name(f".{out.stem}.tmp.mp4")

    def frame(f: Path) -> Any:
        try:
            return imageio.imread(f)
        except (OSError, ValueError, SyntaxError) as exc:
            why = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise ValueError(f"video: frame {f} cannot be read ({why})") from None

    try:
        try:
            with imageio.get_writer(tmp, fps=fps, codec="libx264", quality=8,
                                    macro_block_size=16, ffmpeg_log_level="quiet") as w:
                for f in frames:
                    w.append_data(frame(f))      # (a bad frame: its own ValueError)
        except (OSError, RuntimeError) as exc:  # the encoder could not write it
            why = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise ValueError(f"--out: {out} cannot be written (the encoder stopped: {why})"
                             ) from None
        os.replace(tmp, out)
    finally:                              # a failed encoding leaves nothing behind
        if tmp.exists():
            tmp.unlink()
    return out
