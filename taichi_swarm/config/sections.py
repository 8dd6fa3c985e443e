"""The config's sections (model, formation, consensus, ...), its limits, and the
type checks every value goes through (docs: the package's :mod:`taichi_swarm.config`)."""

from __future__ import annotations

import math
import numbers
import sys
import typing
from dataclasses import dataclass
from typing import Any

from ..kernels.limits import MAX_DISCS  # noqa: F401  (the kernels' container size, re-exported)

#: density of the paper's case: 27 UAVs over a 25 m square
PAPER_SIDE = 25.0
PAPER_N = 27
MAX_STEPS = 10**9          # any phase's step count
MAX_COORD = 1e7            # |position| [m]: squared distances stay finite in float32
MAX_SPEED = 1e4            # migration.speed [m/s]: far beyond any UAV (the divergence
                           # guard's default speed bound), finite in every force
MAX_N0 = 1024
MAX_GAIN = 1e9             # gains and dt: a collision term eta r0 / d_min stays finite
MIN_LENGTH = 1e-3          # [m] the shortest distance, side or height a config may set
MIN_RATE = 1e-6            # the smallest positive gain, step [s] or limit (float32 keeps
                           # it, and step budgets from it stay countable)
R_RULES = ("separated", "geometric")
CONTROLLERS = ("multilayer", "olfati_saber")
SCHEDULES = ("sequential", "concurrent", "vicsek", "auto")
COLLISION_LAWS = ("paper", "continuous")
#: closing time of the top layer from a scatter, t = CLOSING_FACTOR k1 r_L / zeta
#: (measured on this engine: the log potential is weak near its target)
CLOSING_FACTOR = 1.1


class ConfigError(ValueError):
    """A config value is invalid. ``str(err)`` is one line naming the field."""


def toml_text(value: Any) -> str:
    """A value as a config file spells it (true / false for booleans), else its repr."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_text(v) for v in value) + "]"
    return repr(value)


def _check(ok: bool, name: str, allowed: str, value: Any) -> None:
    if not ok:
        shown = toml_text(value)
        if len(shown) > 80:
            shown = shown[:60] + f"... ({len(shown)} characters)"
        raise ConfigError(f"{name}: must be {allowed}, got {shown}")


def polygon_circumradius(group_size: int) -> float:
    """Circumradius of a regular polygon of unit side with ``group_size`` vertices:
    1/2 for a pair, 1/sqrt(3) for a triangle, 1/sqrt(2) for a square, 0.851 for a
    pentagon. (In the plane, groups of 4 or more cannot hold every pair at the
    same distance; the regular polygon is the reach used for them.)"""
    g = max(int(group_size), 2)
    return 0.5 if g == 2 else 1.0 / (2.0 * math.sin(math.pi / g))


def group_circumradius(group_size: int, dim: int = 2) -> float:
    """Reach of a settled group from its centroid per unit desired distance: the regular
    polygon's (:func:`polygon_circumradius`), except a group of four in 3-D, which settles
    as a regular tetrahedron (circumradius sqrt(6)/4 = 0.612). (No five points in space
    are all equidistant; groups of five keep the pentagon's 0.851, an upper bound.)"""
    if dim == 3 and int(group_size) == 4:
        return math.sqrt(6.0) / 4.0
    return polygon_circumradius(group_size)


def expected_layers(n: int, N0: int) -> int:
    """L, the number of layers the topology builder makes for n UAVs."""
    g, k, L = N0 + 1, n, 0
    while k > 1:
        k = max(k // 2, 1) if g == 2 else -(-k // g)
        L += 1
    return L


@dataclass(frozen=True)
class ModelConfig:
    """Gains and distances of the controller (docs/model.md sections 1 and 3)."""

    r: tuple[float, ...] = (2.0, 4.0)
    """desired distance per layer [m]; layers not listed follow ``r_rule``"""
    r_rule: str = "separated"
    """distances of unlisted layers: 'separated' (r_(m+1) = 2 R_m + r_1 (1 + r_margin),
    neighbouring settled groups never overlap) or 'geometric' (the last ratio of
    the list, 2 for a single distance)"""
    r_margin: float = 0.25
    """room left between neighbouring groups by the separated rule, as a fraction of r_1"""
    collision: str = "paper"
    """collision law: 'paper' (eta r0 / d below r0, a jump to 0 at r0) or 'continuous'
    (eta r0 (1/d - 1/r0), zero at r0)"""
    zeta: float = 20.0
    """layer potential gain"""
    eta: float = 5.0
    """collision-avoidance gain"""
    k1: float = 2.5
    """velocity damping [1/s] (2.5: the paper's case settles by step 150 for seeds 0-7)"""
    dt: float = 0.02
    """time step [s]"""
    d_min: float = 0.0
    """distance clamp in forces [m], at least 1e-6 * r[0]; 0 means 1e-3 * r[0]"""
    a_max: float = 0.0
    """acceleration limit [m/s^2]; 0 = off"""
    v_max: float = 0.0
    """speed limit [m/s]; 0 = off"""

    def validate(self) -> None:
        _check(len(self.r) >= 1, "model.r", "a non-empty list of distances", list(self.r))
        for k, rk in enumerate(self.r):
            _check(MIN_LENGTH <= rk <= MAX_COORD, f"model.r[{k}]",
                   f"in [{MIN_LENGTH:g}, {MAX_COORD:g}] m", rk)
        _check(self.r_rule in R_RULES, "model.r_rule", " or ".join(map(repr, R_RULES)),
               self.r_rule)
        _check(0 <= self.r_margin <= 100, "model.r_margin", "in [0, 100]", self.r_margin)
        _check(self.collision in COLLISION_LAWS, "model.collision",
               " or ".join(map(repr, COLLISION_LAWS)), self.collision)
        for name in ("zeta", "eta", "dt"):
            val = getattr(self, name)
            _check(MIN_RATE <= val <= MAX_GAIN, f"model.{name}",
                   f"in [{MIN_RATE:g}, {MAX_GAIN:g}]", val)
        _check(0 <= self.k1 <= MAX_GAIN, "model.k1", f"in [0, {MAX_GAIN:g}]", self.k1)
        for name in ("d_min", "a_max", "v_max"):
            val = getattr(self, name)
            _check(val >= 0 and math.isfinite(val), f"model.{name}", ">= 0 (0 = default/off)", val)
        for name in ("a_max", "v_max"):     # (a float32 would read a tinier one as 0: off)
            val = getattr(self, name)
            _check(val == 0 or MIN_RATE <= val <= MAX_GAIN, f"model.{name}",
                   f"0 (off) or in [{MIN_RATE:g}, {MAX_GAIN:g}]", val)
        if self.d_min:
            _check(1e-6 * self.r[0] <= self.d_min < self.r[0], "model.d_min",
                   f"in [1e-6 r[0], r[0]) = [{1e-6 * self.r[0]:g}, {self.r[0]:g}) (0: default)",
                   self.d_min)

    @property
    def r0(self) -> float:
        return self.r[0]

    @property
    def d_clamp(self) -> float:
        return self.d_min if self.d_min > 0 else 1e-3 * self.r[0]

    def layer_distances(self, n_layers: int, group_size: int, dim: int = 2) -> list[float]:
        """Desired distance r_m for m = 1..n_layers [m].

        The listed ``r`` first; further layers follow ``r_rule``. Separated: a
        settled level-m group reaches ``R_m`` from its centroid, ``R_1 = c r_1``,
        ``R_(m+1) = c r_(m+1) + R_m`` (``c`` = :func:`group_circumradius` of
        ``group_size`` in ``dim`` dimensions), and ``r_(m+1) = 2 R_m + r_1 (1 + r_margin)``.
        Geometric: each distance is the previous one times the list's last
        ratio (2 for a one-element list).
        """
        r = list(self.r[:n_layers])
        c = group_circumradius(group_size, dim)
        reach = 0.0
        for rm in r:
            reach = c * rm + reach
        while len(r) < n_layers:
            if self.r_rule == "separated":
                r.append(2.0 * reach + r[0] * (1.0 + self.r_margin))
            else:
                ratio = r[-1] / r[-2] if len(r) >= 2 else 2.0
                r.append(r[-1] * ratio)
            reach = c * r[-1] + reach
        return r


def precision_warnings(reach: float, r0: float) -> list[str]:
    """float32 resolves a coordinate of size ``reach`` [m] to about reach * 6e-8: a warning
    when that exceeds 1e-3 r_1 (the default distance clamp)."""
    res = reach * 2.0 ** -24
    if res <= 1e-3 * r0:
        return []
    return [f"precision: float32 resolves positions {reach:.3g} m from the origin only to "
            f"{res:.2g} m (r_1 = {r0:g} m): use precision = \"f64\", or positions closer "
            "to the origin"]


def overlapping_layers(r: list[float], group_size: int,
                       dim: int = 2) -> list[tuple[int, float, float]]:
    """Distances r_(m+1) below the no-overlap bound 2 R_m + r_1 (two settled
    level-m groups at distance r_(m+1) would overlap): [(m + 1, r_(m+1), bound)]."""
    c = group_circumradius(group_size, dim)
    out, reach = [], c * r[0] if r else 0.0
    for m in range(1, len(r)):
        bound = 2.0 * reach + r[0]
        if r[m] < bound * (1 - 1e-12):
            out.append((m + 1, r[m], bound))
        reach = c * r[m] + reach
    return out


@dataclass(frozen=True)
class FormationConfig:
    """Phase 1: the formation settles from the initial scatter."""

    max_steps: int = 0
    """step limit of the phase; 0 = auto: twice the top layer's closing time
    (``Config.closing_steps``) plus 1000 steps (with dim = 3 and groups of four: 12
    closing times, see ``Config.closing_times``)"""
    min_steps: int = 0
    """the phase never ends before this many steps"""
    tol_rel: float = 5e-4
    """phase ends when every layer's max distance error is below tol_rel * r_m ..."""
    speed_tol_rel: float = 1e-4
    """... and the swarm is at rest: every UAV slower than speed_tol_rel * r_L per
    second (r_L the top layer's distance; 1e-4 is 0.94 mm/s for the paper's 27 UAVs)"""

    def validate(self) -> None:
        _check(0 <= self.max_steps <= MAX_STEPS, "formation.max_steps",
               f"in [0, {MAX_STEPS:g}] (0 = auto)", self.max_steps)
        _check(0 <= self.min_steps <= MAX_STEPS, "formation.min_steps", f"in [0, {MAX_STEPS:g}]",
               self.min_steps)
        _check(self.tol_rel > 0, "formation.tol_rel", "> 0", self.tol_rel)
        _check(self.speed_tol_rel > 0, "formation.speed_tol_rel", "> 0", self.speed_tol_rel)


@dataclass(frozen=True)
class ConsensusConfig:
    """Phase 2: yaw consensus (docs/model.md section 4)."""

    enabled: bool = True
    schedule: str = "auto"
    """'sequential' (the paper: layer by layer), 'concurrent' (every layer at once),
    'vicsek' (flat: toward the mean yaw of the UAVs within ``radius``) or 'auto' (the
    controller's own: sequential for the multi-layer graph, vicsek for a flat one)"""
    radius: float = 0.0
    """the Vicsek schedule's neighbourhood radius [m]; 0 = 1.2 r_1"""
    kappa: float = 0.1
    """fraction of the yaw error corrected per step (1 = the paper's eq. 23)"""
    omega_max_deg: float = 180.0
    """yaw-rate limit [deg/s]; 0 = no limit"""
    tol_deg: float = 0.5
    """a layer is done when every UAV is within this of its group's mean [deg];
    after the last layer the UAVs keep tracking it (also during migration)"""
    max_steps: int = 2000

    def validate(self) -> None:
        _check(self.schedule in SCHEDULES, "consensus.schedule",
               ", ".join(repr(x) for x in SCHEDULES), self.schedule)
        _check(0 <= self.radius <= MAX_COORD, "consensus.radius",
               f"in [0, {MAX_COORD:g}] m (0 = 1.2 r_1)", self.radius)
        _check(0 < self.kappa <= 1, "consensus.kappa", "in (0, 1]", self.kappa)
        _check(self.omega_max_deg >= 0, "consensus.omega_max_deg", ">= 0 (0 = no limit)",
               self.omega_max_deg)
        _check(0 < self.tol_deg < 180, "consensus.tol_deg", "in (0, 180)", self.tol_deg)
        _check(0 <= self.max_steps <= MAX_STEPS, "consensus.max_steps", f"in [0, {MAX_STEPS:g}]",
               self.max_steps)


@dataclass(frozen=True)
class MigrationConfig:
    """Phase 3: every UAV flies along its yaw at the cruise speed."""

    enabled: bool = True
    speed: float = 2.0
    """cruise speed v_c [m/s]"""
    duration: float = 20.0
    """[s]"""

    def validate(self) -> None:
        _check(0 <= self.speed <= MAX_SPEED, "migration.speed", f"in [0, {MAX_SPEED:g}] m/s",
               self.speed)
        _check(self.duration >= 0, "migration.duration", ">= 0", self.duration)


@dataclass(frozen=True)
class ObstacleConfig:
    """Static obstacles: discs in 2-D; in 3-D the discs are vertical cylinders (the
    discs extruded), and spheres and a floor plane can be added."""

    discs: tuple[tuple[float, float, float], ...] = ()
    """each disc is [x, y, radius] in metres (with dim = 3: a vertical cylinder)"""
    spheres: tuple[tuple[float, float, float, float], ...] = ()
    """dim = 3 only: each sphere is [x, y, z, radius] in metres"""
    floor: bool = False
    """dim = 3 only: a ground plane at z = floor_z that repels UAVs like an obstacle"""
    floor_z: float = 0.0
    """height of the ground plane [m]"""

    @property
    def count(self) -> int:
        """Obstacle rows of the kernels (discs or cylinders, then spheres)."""
        return len(self.discs) + len(self.spheres)

    def validate(self) -> None:
        for k, d in enumerate(self.spheres):
            _check(len(d) == 4, f"obstacles.spheres[{k}]", "[x, y, z, radius]", list(d))
            _check(all(math.isfinite(c) and abs(c) <= MAX_COORD for c in d),
                   f"obstacles.spheres[{k}]", f"numbers within +-{MAX_COORD:g} m", list(d))
            _check(d[3] > 0, f"obstacles.spheres[{k}] radius", "> 0", d[3])
        _check(math.isfinite(self.floor_z) and abs(self.floor_z) <= MAX_COORD, "obstacles.floor_z",
               f"a number within +-{MAX_COORD:g} m", self.floor_z)
        for k, d in enumerate(self.discs):
            _check(len(d) == 3, f"obstacles.discs[{k}]", "[x, y, radius]", list(d))
            _check(all(math.isfinite(c) and abs(c) <= MAX_COORD for c in d),
                   f"obstacles.discs[{k}]", f"numbers within +-{MAX_COORD:g} m", list(d))
            _check(d[2] > 0, f"obstacles.discs[{k}] radius", "> 0", d[2])


@dataclass(frozen=True)
class FaultConfig:
    """One fault injected at a step: remove UAVs, or freeze them in place."""

    step: int = 1
    """the fault happens before this step's forces"""
    action: str = "remove"
    """'remove' (the UAVs vanish) or 'freeze' (they stop and stay as obstacles)"""
    count: int = 0
    """how many active UAVs, chosen at random from the seed ..."""
    ids: tuple[int, ...] = ()
    """... or exactly these UAV ids"""

    def validate(self, k: int, n: int) -> None:
        name = f"faults[{k}]"
        _check(self.step >= 1, f"{name}.step", ">= 1", self.step)
        _check(self.action in ("remove", "freeze"), f"{name}.action", "'remove' or 'freeze'",
               self.action)
        _check(self.count >= 0, f"{name}.count", ">= 0", self.count)
        _check((self.count > 0) != bool(self.ids), f"{name}",
               "given either count > 0 or a non-empty ids list", {"count": self.count,
                                                                    "ids": list(self.ids)})
        for i in self.ids:
            _check(0 <= i < n, f"{name}.ids", f"UAV ids in [0, {n})", i)
        _check(len(set(self.ids)) == len(self.ids), f"{name}.ids", "distinct ids", list(self.ids))


@dataclass(frozen=True)
class OutputConfig:
    """What is logged and how often."""

    log_every: int = 1
    """steps between metric rows"""
    safety_distance: float = 0.0
    """near-miss distance [m]; 0 means 0.25 * r[0]"""
    proximity: str = "auto"
    """proximity-graph columns (deviation energy, components, communication): 'yes',
    'no' (the columns stay empty) or 'auto' (yes up to 131072 UAVs or for a flat
    controller; at 10^6 they cost a few hundred ms per logged step)"""
    log_pairs: str = "auto"
    """log every neighbour-pair distance and yaw: 'auto' (n <= 200), 'yes', 'no'"""
    guard_every: int = 10
    """steps between divergence checks"""
    guard_speed: float = 1e4
    """a UAV faster than this [m/s] is a divergence"""
    checkpoint_every: int = 1000
    """steps between checkpoints (0 = only on interrupt)"""
    frame_every: int = 0
    """steps between PNG frames in frames/ (0 = no frames)"""
    frame_size: int = 800
    """frame side [px], a multiple of 16"""
    frame_color_level: int = 1
    """colour UAVs by their level-m group (1 = subgroup)"""
    frame_color: str = "group"
    """'group' (by frame_color_level) or, with dim = 3, 'altitude' (z, low to high)"""
    frame_view: str = "top"
    """with dim = 3: 'top' (x-y, looking down) or 'side' (x-z, looking along +y)"""
    trajectory_every: int = 0
    """steps between frames of trajectory.gsd (0 = none; needs the gsd package)"""

    def validate(self) -> None:
        _check(self.log_every >= 1, "output.log_every", ">= 1", self.log_every)
        _check(self.safety_distance >= 0, "output.safety_distance", ">= 0", self.safety_distance)
        _check(self.proximity in ("auto", "yes", "no"), "output.proximity",
               "'auto', 'yes' or 'no'", self.proximity)
        _check(self.log_pairs in ("auto", "yes", "no"), "output.log_pairs",
               "'auto', 'yes' or 'no'", self.log_pairs)
        _check(self.guard_every >= 1, "output.guard_every", ">= 1", self.guard_every)
        _check(self.guard_speed > 0, "output.guard_speed", "> 0", self.guard_speed)
        _check(self.checkpoint_every >= 0, "output.checkpoint_every", ">= 0 (0 = off)",
               self.checkpoint_every)
        _check(self.frame_every >= 0, "output.frame_every", ">= 0 (0 = off)", self.frame_every)
        _check(160 <= self.frame_size <= 4096 and self.frame_size % 16 == 0, "output.frame_size",
               "a multiple of 16 in [160, 4096]", self.frame_size)
        _check(self.frame_color_level >= 1, "output.frame_color_level", ">= 1",
               self.frame_color_level)
        _check(self.frame_color in ("group", "altitude"), "output.frame_color",
               "'group' or 'altitude'", self.frame_color)
        _check(self.frame_view in ("top", "side"), "output.frame_view", "'top' or 'side'",
               self.frame_view)
        _check(self.trajectory_every >= 0, "output.trajectory_every", ">= 0 (0 = off)",
               self.trajectory_every)


def _to_plain(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_to_plain(v) for v in obj]
    return obj


def _bool_types() -> tuple[type, ...]:
    """bool, and numpy's bool where numpy is loaded (a config module does not load it)."""
    np = sys.modules.get("numpy")
    return (bool, np.bool_) if np is not None else (bool,)


def _coerce(name: str, tp: Any, value: Any) -> Any:
    """Check ``value`` against the annotation ``tp``; return it in canonical form."""
    origin = typing.get_origin(tp)
    if origin is tuple:
        args = typing.get_args(tp)
        np = sys.modules.get("numpy")
        if np is not None and isinstance(value, np.ndarray):
            value = value.tolist()                 # (a numpy array: its values)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{name}: must be a list, got {toml_text(value)[:60]}")
        return tuple(_coerce(f"{name}[{k}]", args[0], v) for k, v in enumerate(value))
    if tp is bool:
        if not isinstance(value, _bool_types()):
            raise ConfigError(f"{name}: must be true or false, got {value!r}")
        return bool(value)
    if tp is int:
        if isinstance(value, _bool_types()) or not isinstance(value, numbers.Integral):
            if isinstance(value, numbers.Real) and not isinstance(value, _bool_types()) \
                    and float(value).is_integer() and abs(float(value)) < 2**63:
                return int(value)
            raise ConfigError(f"{name}: must be an integer, got {value!r}")
        return int(value)
    if tp is float:
        if isinstance(value, _bool_types()) or not isinstance(value, numbers.Real):
            raise ConfigError(f"{name}: must be a number, got {value!r}")
        try:
            value = float(value)
        except OverflowError:                      # (an integer beyond any float)
            raise ConfigError(f"{name}: must be a finite number, got an integer of "
                              f"{len(str(abs(int(value))))} digits") from None
        if not math.isfinite(value):
            raise ConfigError(f"{name}: must be a finite number, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{name}: must be a string, got {value!r}")
        return str(value)
    raise TypeError(f"unsupported config type {tp!r}")  # pragma: no cover


#: keys of earlier versions whose meaning changed: what to write instead
