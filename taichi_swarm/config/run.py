"""The whole run's config, :class:`Config`: top-level keys, sections, cross-checks."""

from __future__ import annotations

import dataclasses
import math
import os
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .flocking import FlockingConfig
from .realism import MAX_DELAY_STEPS, RealismConfig
from .sections import (CLOSING_FACTOR, CONTROLLERS, MAX_COORD, MAX_DISCS, MAX_N0, MAX_STEPS,
                       MIN_LENGTH, PAPER_N, PAPER_SIDE, ConfigError, ConsensusConfig, FaultConfig, FormationConfig,
                       MigrationConfig, ModelConfig, ObstacleConfig, OutputConfig, _check,
                       _coerce, _to_plain, expected_layers, overlapping_layers,
                       precision_warnings, toml_text)


def _auto_schedule(controller: Any) -> str:
    """What ``consensus.schedule = "auto"`` resolves to for ``controller``."""
    return "sequential" if controller == "multilayer" else "vicsek"


def _canonical_section(name: str, sec: Any) -> Any:
    """``sec`` (a section's dataclass) with its values canonical (:func:`_coerce`)."""
    hints = typing.get_type_hints(type(sec))
    return dataclasses.replace(sec, **{
        f.name: _coerce(f"{name}.{f.name}", hints[f.name], getattr(sec, f.name))
        for f in dataclasses.fields(sec)})


SECTIONS = ("model", "formation", "consensus", "flocking", "migration", "obstacles", "output",
            "realism")


@dataclass(frozen=True)
class Config:
    """A whole run. ``Config()`` is the paper's 27-UAV case."""

    n: int = PAPER_N
    """number of UAVs"""
    N0: int = 2
    """neighbours per UAV in its subgroup (group size g = N0 + 1)"""
    seed: int = 0
    dim: int = 2
    """2 (the plane, the paper's) or 3 (space: positions and velocities in R^3)"""
    side: float = 0.0
    """side of the initial scatter square [m] (with dim = 3: the box's horizontal side);
    0 = from ``density``"""
    density: float = 0.0
    """UAVs per m^2 of the scatter square (with dim = 3: per m^3 of the box) when
    ``side`` is 0; 0 = the paper's 27 UAVs over 25 m x 25 m (0.0432 per m^2), so any n
    keeps the paper's density; in 3-D its spacing, 0.0432^1.5 = 0.00898 per m^3"""
    height: float = 0.0
    """dim = 3: the scatter box's height [m]; 0 = a cube (height = side)"""
    altitude: float = 10.0
    """dim = 3: the scatter box's floor [m]: it spans z in [altitude, altitude + height]"""
    init_min_separation: float = 0.0
    """> 0: scatter on a jittered lattice whose points are at least this far apart
    [m] (a launch pad); 0 = the paper's uniform scatter"""
    init: str = ""
    """state file (.npz with x, v, psi) to start from instead of a random scatter"""
    precision: str = "f32"
    """'f32' or 'f64' for the kernels"""
    controller: str = "multilayer"
    """the force law: 'multilayer' (the paper's) or 'olfati_saber' (flat flocking,
    section [flocking])"""
    grid_slack: float = 0.0
    """how much further than their radius the neighbour grid's queries reach, as a
    fraction of the grid's smallest cell side (r0 for the paper's controller), at most
    the room its cells have (cells wider than that side: a dense grid sized by the
    swarm's box); a grid is then kept for the next step while every UAV lies within
    3/4 of that of the cell it was sorted into. 0 (the default) builds it every step. The same
    neighbours either way; it changes which subgroups walk their cells once (the same
    sums, with the last bits of some forces changed), so a run's trajectory is not the
    same bytes as with 0. For large swarms in slow phases (0.25: a plain step at 10^6
    with the grid kept 15-21% faster, docs/performance-history.md, "`eef4672` against
    `d973f65`")"""
    model: ModelConfig = field(default_factory=ModelConfig)
    formation: FormationConfig = field(default_factory=FormationConfig)
    consensus: ConsensusConfig = field(default_factory=ConsensusConfig)
    flocking: FlockingConfig = field(default_factory=FlockingConfig)
    migration: MigrationConfig = field(default_factory=MigrationConfig)
    obstacles: ObstacleConfig = field(default_factory=ObstacleConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    realism: RealismConfig = field(default_factory=RealismConfig)
    faults: tuple[FaultConfig, ...] = ()
    """[[faults]] tables, in step order"""

    def __post_init__(self) -> None:
        self._canonicalise()
        # consensus.schedule = "auto": the controller's own (resolved here, so config.toml
        # says what ran)
        if isinstance(self.consensus, ConsensusConfig) and self.consensus.schedule == "auto":
            object.__setattr__(self, "consensus", dataclasses.replace(
                self.consensus, schedule=_auto_schedule(self.controller)))
        # built in Python, a config is checked like one read from TOML (the init file's
        # existence is checked where it is read)
        self.validate(check_files=False)

    def _canonicalise(self) -> None:
        """Every value in the form a TOML config gives it (checked as there: ConfigError
        naming the field): lists as tuples, whole floats of integer fields as ints, numpy
        scalars as Python's, a relative ``init`` path made absolute (against the working
        directory), so that equal configs compare and hash equal and write the same
        config.toml."""
        hints = typing.get_type_hints(Config)
        for f in dataclasses.fields(Config):
            val, tp = getattr(self, f.name), hints[f.name]
            if f.name in SECTIONS:
                if isinstance(val, tp):
                    object.__setattr__(self, f.name, _canonical_section(f.name, val))
            elif f.name == "faults":
                _check(isinstance(val, (list, tuple))
                       and all(isinstance(x, FaultConfig) for x in val), "faults",
                       "a list of FaultConfig", type(val).__name__)
                object.__setattr__(self, f.name, tuple(_canonical_section(f"faults[{k}]", x)
                                                       for k, x in enumerate(val)))
            else:
                if f.name == "init" and isinstance(val, os.PathLike):
                    val = os.fspath(val)
                if f.name == "init" and not isinstance(val, str):
                    continue                      # refused below, with what to do instead
                val = _coerce(f.name, tp, val)
                if f.name == "init" and val and not Path(val).is_absolute():
                    val = str(Path(val).absolute())
                object.__setattr__(self, f.name, val)

    def validate(self, check_files: bool = True) -> None:
        """Raise ConfigError (one line naming the field) unless every value is allowed.

        check_files: also require the ``init`` file to exist (``resume`` does not:
        its state comes from the checkpoint).
        """
        for name, tp in (("n", int), ("N0", int), ("seed", int), ("dim", int), ("init", str),
                         ("precision", str), ("controller", str)):
            val = getattr(self, name)
            _check(isinstance(val, tp) and not isinstance(val, bool), name,
                   f"{'an integer' if tp is int else 'a string'}"
                   + (" (a file name; pass arrays as Simulation(cfg, init=...))"
                      if name == "init" else ""), type(val).__name__ if name == "init" else val)
        for name in SECTIONS:
            want = typing.get_type_hints(Config)[name]
            sec = getattr(self, name)
            _check(isinstance(sec, want), name, f"a {want.__name__}", type(sec).__name__)
            hints = typing.get_type_hints(want)
            for f in dataclasses.fields(want):        # types, as for a TOML config
                _coerce(f"{name}.{f.name}", hints[f.name], getattr(sec, f.name))
        _check(1 <= self.n <= 100_000_000, "n", "an integer in [1, 1e8]", self.n)
        _check(1 <= self.N0 <= MAX_N0, "N0", f"an integer in [1, {MAX_N0}]", self.N0)
        _check(isinstance(self.grid_slack, (int, float)) and not isinstance(self.grid_slack, bool)
               and 0.0 <= self.grid_slack <= 1.0, "grid_slack",
               "a number in [0, 1] (a fraction of the grid's cell side; 0 = build it every step)",
               self.grid_slack)
        _check(0 <= self.seed < 2**63, "seed", "an integer in [0, 2^63)", self.seed)
        _check(self.dim in (2, 3), "dim", "2 or 3", self.dim)
        _check(self.height == 0 or MIN_LENGTH <= self.height <= MAX_COORD, "height",
               f"0 (a cube) or in [{MIN_LENGTH:g}, {MAX_COORD:g}] m", self.height)
        _check(math.isfinite(self.altitude) and abs(self.altitude) <= MAX_COORD, "altitude",
               f"a number within +-{MAX_COORD:g} m", self.altitude)
        ref = self.flocking.reference
        _check(len(ref) in (0, self.dim), "flocking.reference",
               "[] or " + ("[x, y]" if self.dim == 2 else "[x, y, z]") + f" in m with dim = {self.dim}",
               list(ref))
        ob = self.obstacles
        if self.dim == 2:
            for name, val, off in (("height", self.height, 0.0), ("altitude", self.altitude, 10.0),
                                   ("obstacles.floor", ob.floor, False),
                                   ("obstacles.floor_z", ob.floor_z, 0.0),
                                   ("output.frame_color", self.output.frame_color, "group"),
                                   ("output.frame_view", self.output.frame_view, "top")):
                _check(val == off, name, f"{toml_text(off)} with dim = 2 (it is a 3-D setting)", val)
            _check(not ob.spheres, "obstacles.spheres",
                   "empty with dim = 2 (use obstacles.discs)", [list(b) for b in ob.spheres])
        else:
            on = self.realism.changed_fields()
            _check(not on, f"realism.{on[0] if on else ''}",
                   "its default with dim = 3 (sensing, broadcast and wind conditions are 2-D "
                   "only)", getattr(self.realism, on[0]) if on else None)
            _check(ob.floor or ob.floor_z == 0.0, "obstacles.floor_z",
                   "0 unless obstacles.floor = true (the plane is off)", ob.floor_z)
            if ob.floor and not self.init:
                _check(self.altitude >= ob.floor_z, "altitude",
                       f">= obstacles.floor_z = {ob.floor_z:g} m (the starting box above the "
                       "floor)", self.altitude)
        _check(self.side == 0 or MIN_LENGTH <= self.side <= MAX_COORD, "side",
               f"0 (from the density) or in [{MIN_LENGTH:g}, {MAX_COORD:g}] m", self.side)
        unit = "m^2" if self.dim == 2 else "m^3"
        _check(self.density >= 0 and math.isfinite(self.density), "density",
               f">= 0 UAVs per {unit} (0 = the paper's)", self.density)
        _check(not (self.side > 0 and self.density > 0), "density",
               f"0 when side is set (side = {self.side:g} m fixes the density)", self.density)
        _check(self.density == 0 or self.scatter_side >= MIN_LENGTH, "density",
               f"at most what puts the n UAVs in a square or cube of side {MIN_LENGTH:g} m",
               self.density)
        _check(self.scatter_side <= MAX_COORD, "density",
               f">= n / {MAX_COORD:g}^{self.dim} = {self.n / MAX_COORD ** self.dim:.3g} per {unit} "
               f"(the scatter's side at most {MAX_COORD:g} m)", self.density)
        _check(self.init_min_separation >= 0 and math.isfinite(self.init_min_separation),
               "init_min_separation", ">= 0 [m] (0 = uniform scatter)", self.init_min_separation)
        if self.init_min_separation > 0:
            _check(not self.init, "init_min_separation",
                   "0 when the start comes from an init file", self.init_min_separation)
            cell = self.lattice_spacing
            root = "ceil(sqrt(n))" if self.dim == 2 else "the lattice's points per axis"
            _check(self.init_min_separation <= cell, "init_min_separation",
                   f"<= the lattice spacing side / {root} = {cell:.4g} m at this density",
                   self.init_min_separation)
        _check(self.precision in ("f32", "f64"), "precision", "'f32' or 'f64'", self.precision)
        _check(self.controller in CONTROLLERS, "controller",
               " or ".join(repr(c) for c in CONTROLLERS), self.controller)
        if self.controller != "multilayer":
            _check(self.consensus.schedule == "vicsek", "consensus.schedule",
                   f"'vicsek' with controller = {self.controller!r} (the layered schedules "
                   "need the layer graph)", self.consensus.schedule)
        try:
            self.init.encode("utf-8")
        except UnicodeEncodeError:
            raise ConfigError(f"init: must be a file name that is valid UTF-8 text (a run's "
                              f"config.toml holds it), got {self.init!r}") from None
        if self.init and check_files:
            _check(Path(self.init).is_file(), "init", "an existing state file", self.init)
        for sec in SECTIONS:
            getattr(self, sec).validate()
        _check(self.formation.min_steps <= self.formation_max_steps, "formation.min_steps",
               f"<= formation.max_steps = {self.formation_max_steps}", self.formation.min_steps)
        _check(self.formation_max_steps <= MAX_STEPS, "formation.max_steps",
               f"(auto: {self.closing_times} closing times of {self.closing_steps} steps + 1000) at most "
               f"{MAX_STEPS:g}; set it, or a larger model.dt or model.zeta", self.formation_max_steps)
        # migration runs for round(duration / dt) steps: at least one unless 0
        _check(not self.migration.enabled or self.migration.duration == 0
               or self.migration.duration / self.model.dt > 0.5, "migration.duration",
               f"0 or at least one step of model.dt = {self.model.dt:g} s once rounded to "
               "whole steps", self.migration.duration)
        _check(not self.migration.enabled or self.migration.duration / self.model.dt
               <= MAX_STEPS, "migration.duration",
               f"<= {MAX_STEPS:g} steps of model.dt = {self.model.dt:g} s "
               f"({MAX_STEPS * self.model.dt:.3g} s)", self.migration.duration)
        rz = self.realism
        for name, sec in (("delay", rz.delay), ("delay_per_level", rz.delay_per_level)):
            _check(sec == 0 or sec >= 0.5 * self.model.dt, f"realism.{name}",
                   f"0 or at least half a step of model.dt = {self.model.dt:g} s (it is rounded "
                   "to whole steps)", sec)
            _check(rz.steps(sec, self.model.dt) <= MAX_DELAY_STEPS, f"realism.{name}",
                   f"at most {MAX_DELAY_STEPS} steps of model.dt = {self.model.dt:g} s", sec)
        deepest = rz.steps(rz.delay_per_level, self.model.dt) * max(
            expected_layers(self.n, self.N0) - 1, 0) if self.controller == "multilayer" else 0
        _check(deepest <= MAX_DELAY_STEPS, "realism.delay_per_level",
               f"such that the top relayed centroid is at most {MAX_DELAY_STEPS} steps old "
               f"({deepest} with {expected_layers(self.n, self.N0)} layers)", rz.delay_per_level)
        _check(self.obstacles.count <= MAX_DISCS, "obstacles",
               f"at most {MAX_DISCS} discs and spheres together", self.obstacles.count)
        if self.output.safety_distance:
            _check(self.output.safety_distance <= self.model.r0, "output.safety_distance",
                   f"<= r[0] = {self.model.r0} (the grid's reach)", self.output.safety_distance)
        if not self.init:
            side = self.scatter_side
            if self.dim == 3:
                z0, z1 = self.altitude, self.altitude + self.scatter_height
                for k, (cx, cy, cz, rad) in enumerate(ob.spheres):
                    far = max(math.dist((px, py, pz), (cx, cy, cz)) for px in (0.0, side)
                              for py in (0.0, side) for pz in (z0, z1))
                    _check(far > rad, f"obstacles.spheres[{k}]",
                           "a sphere that does not cover the whole initial box", [cx, cy, cz, rad])
            for k, (cx, cy, rad) in enumerate(self.obstacles.discs):
                far = max(math.hypot(px - cx, py - cy) for px in (0.0, side) for py in (0.0, side))
                _check(far > rad, f"obstacles.discs[{k}]",
                       f"a disc that does not cover the whole initial square of side {side:g} m",
                       [cx, cy, rad])
        last = 0
        removed = 0
        for k, f in enumerate(self.faults):
            f.validate(k, self.n)
            _check(f.step >= last, f"faults[{k}].step", f">= the previous fault's step {last}",
                   f.step)
            _check(f.step <= self.max_total_steps, f"faults[{k}].step",
                   f"<= the run's last step {self.max_total_steps}", f.step)
            last = f.step
            removed += f.count or len(f.ids)
            _check(removed < self.n, f"faults[{k}]",
                   f"leaving at least one active UAV of n = {self.n} (faults so far take {removed})",
                   f.count or list(f.ids))
    # -- derived values ---------------------------------------------------
    @property
    def max_total_steps(self) -> int:
        """Upper bound on the run's length in steps (every phase at its limit)."""
        tot = self.formation_max_steps
        if self.consensus.enabled:
            tot += self.consensus.max_steps
        if self.migration.enabled:
            tot += int(round(self.migration.duration / self.model.dt))
        return tot

    @property
    def g(self) -> int:
        return self.N0 + 1

    @property
    def scatter_side(self) -> float:
        """Side of the initial scatter square [m] (3-D: the box's horizontal side):
        ``side``, else from the density (sqrt(n / density); in 3-D the cube's
        (n / density)^(1/3), or sqrt(n / (density height)) for a set height)."""
        if self.side > 0:
            return self.side
        if self.dim == 3:
            if self.height > 0:
                return math.sqrt(self.n / (self.scatter_density * self.height))
            return (self.n / self.scatter_density) ** (1.0 / 3.0)
        return math.sqrt(self.n / self.scatter_density)

    @property
    def scatter_height(self) -> float:
        """dim = 3: the scatter box's height [m] (``height``, else the side: a cube)."""
        return self.height if self.height > 0 else self.scatter_side

    @property
    def scatter_density(self) -> float:
        """UAVs per m^2 of the initial scatter (3-D: per m^3)."""
        paper = PAPER_N / PAPER_SIDE ** 2
        if self.dim == 3:
            if self.side > 0:
                return self.n / (self.side ** 2 * (self.height if self.height > 0 else self.side))
            return self.density if self.density > 0 else paper ** 1.5
        if self.side > 0:
            return self.n / self.side ** 2
        return self.density if self.density > 0 else paper

    @property
    def lattice_points(self) -> tuple[int, ...]:
        """Points per axis of the launch-pad lattice (``init_min_separation``): ceil(sqrt(n))
        per side in 2-D; in 3-D as many layers as the box's shape asks, at least n points."""
        if self.dim == 2:
            k = math.ceil(math.sqrt(self.n))
            return (k, k)
        ratio = self.scatter_height / self.scatter_side
        nz = max(1, round((self.n * ratio ** 2) ** (1.0 / 3.0)))
        k = math.ceil(math.sqrt(self.n / nz))
        while k * k * nz < self.n:
            k += 1
        return (k, k, nz)

    @property
    def lattice_spacing(self) -> float:
        """The launch-pad lattice's smallest spacing [m]."""
        pts = self.lattice_points
        ext = [self.scatter_side] * 2 + ([self.scatter_height] if self.dim == 3 else [])
        return min(e / p for e, p in zip(ext, pts))

    @property
    def group_size(self) -> int:
        """Largest group the topology builder makes: g = N0 + 1 (3 for N0 = 1)."""
        return max(self.g, 3) if self.N0 == 1 else self.g

    @property
    def n_layers(self) -> int:
        """L for this n and N0 (the builder's count)."""
        return expected_layers(self.n, self.N0)

    def layer_distances(self, n_layers: int | None = None) -> list[float]:
        """r_m [m] for m = 1..L (L of this n unless given), by ``model.r_rule``."""
        L = self.n_layers if n_layers is None else n_layers
        return self.model.layer_distances(L, self.group_size, self.dim)

    @property
    def closing_steps(self) -> int:
        """Predicted steps for the top layer to close from a scatter:
        CLOSING_FACTOR k1 r_L / (zeta dt) (about 6.9 steps per metre of r_L at the
        default gains). For the Olfati-Saber controller: the time to cross half the
        scatter's diagonal at the gamma agent's terminal speed c1_gamma / c2_gamma."""
        m = self.model
        if self.controller == "olfati_saber":    # the gamma agent's pull at terminal speed
            f = self.flocking                   # from the scatter's corner to its centre
            speed = f.c1_gamma / f.c2_gamma if f.c1_gamma > 0 and f.c2_gamma > 0 else 0.0
            if speed <= 0:
                return 0
            return int(math.ceil(self.scatter_side / math.sqrt(2) / (speed * m.dt)))
        r = self.layer_distances()
        if not r:
            return 0
        return int(math.ceil(CLOSING_FACTOR * m.k1 * r[-1] / (m.zeta * m.dt)))

    @property
    def closing_times(self) -> int:
        """Closing times in the auto formation budget: 2; 12 for groups of four in 3-D
        (dim = 3, N0 = 3, multi-layer). Four groups can settle there (a tetrahedron), but
        the top layer's four nodes, centroids of symmetric parts of the box, start nearly
        coplanar and first settle as a square, a saddle in space; leaving it takes
        several closing times (measured at n = 4096, seeds 0-2: every layer under 2% at
        steps 2203-4582, at rest at 3091-6336, with a closing time of 746 steps)."""
        if self.dim == 3 and self.group_size == 4 and self.controller == "multilayer":
            return 12
        return 2

    @property
    def formation_max_steps(self) -> int:
        """``formation.max_steps``, or when 0 the auto budget ``closing_times`` closing_steps
        + 1000 (the phase ends earlier once settled)."""
        fm = self.formation.max_steps
        return fm if fm > 0 else self.closing_times * self.closing_steps + 1000

    @property
    def safety(self) -> float:
        return self.output.safety_distance or 0.25 * self.model.r0

    def warnings(self) -> list[str]:
        """One-line warnings about a valid but doubtful config (``validate`` prints them)."""
        return self.layer_warnings() + self.start_warnings()

    def layer_warnings(self) -> list[str]:
        """Layer distances in force that break the no-overlap bound (none for a flat
        controller: it has no layers)."""
        out: list[str] = []
        if self.controller != "multilayer":
            return out
        r = self.layer_distances()
        bad = overlapping_layers(r, self.group_size, self.dim)
        if bad:
            which = ", ".join(f"r_{m} = {rm:.4g} m < {b:.4g} m" for m, rm, b in bad[:4])
            more = f" (and {len(bad) - 4} more)" if len(bad) > 4 else ""
            out.append(f"model.r: {which}{more}, below the no-overlap bound 2 R_(m-1) + r_1: "
                       "neighbouring settled groups can overlap and fight collision avoidance")
        return out + self.unused_warnings()

    def unused_warnings(self) -> list[str]:
        """Values given that the run cannot use: model.r entries beyond the graph's layers,
        a frame colour level above them (both printed by ``run`` too)."""
        out: list[str] = []
        if self.controller != "multilayer":
            return out
        L = len(self.layer_distances())
        if len(self.model.r) > L:
            out.append(f"model.r: {len(self.model.r)} distances given, the graph of n = "
                       f"{self.n} with N0 = {self.N0} has {L} layers: "
                       f"{', '.join(f'{v:g}' for v in self.model.r[L:][:4])}"
                       f"{' ...' if len(self.model.r) > L + 4 else ''} unused")
        if self.output.frame_every > 0 and self.output.frame_color_level > L >= 1:
            out.append(f"output.frame_color_level: {self.output.frame_color_level} is above the "
                       f"graph's {L} layers: frames are coloured by layer {L}")
        return out

    def start_warnings(self) -> list[str]:
        """A scatter so dense that collision forces fling UAVs, or positions too far
        from the origin for float32 (``run`` prints them)."""
        out = []
        if not self.init and self.precision == "f32":
            reach = self.scatter_side if self.dim == 2 else max(
                self.scatter_side, abs(self.altitude), abs(self.altitude + self.scatter_height))
            out += precision_warnings(reach, self.model.r0)
        if not self.init and not self.init_min_separation and self.n > 1:
            rho = self.scatter_density               # mean nearest-neighbour distance, Poisson
            nn = 0.5 / math.sqrt(rho) if self.dim == 2 else 0.554 * rho ** (-1.0 / 3.0)
            if nn < 0.1 * self.model.r0:
                m = self.model
                acc = m.eta * m.r0 / max(nn, m.d_clamp)
                unit = "m^2" if self.dim == 2 else "m^3"
                out.append(f"side/density: {rho:.3g} UAVs per {unit} puts the mean nearest neighbour "
                           f"at {nn:.3g} m, under 0.1 r_1: collision forces eta r0 / d of about "
                           f"{acc:.3g} m/s^2 will fling UAVs at up to {acc / max(m.k1, 1e-9):.3g} "
                           "m/s (set side = 0 for the paper's density, or init_min_separation)")
        return out

    def replace(self, **changes: Any) -> "Config":
        """A copy with top-level fields replaced (sections as dataclasses). A new
        ``controller`` whose consensus section is not given takes its own schedule where
        the old one had the old controller's ("auto" resolves again)."""
        if "controller" in changes and "consensus" not in changes \
                and self.consensus.schedule == _auto_schedule(self.controller):
            changes["consensus"] = dataclasses.replace(self.consensus, schedule="auto")
        cfg = dataclasses.replace(self, **changes)
        cfg.validate()
        return cfg

    def to_dict(self) -> dict[str, Any]:
        return _to_plain(dataclasses.asdict(self))
