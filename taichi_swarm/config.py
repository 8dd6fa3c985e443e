"""Run configuration: frozen, validated dataclasses loaded from TOML.

A config is a tree of sections. Top-level keys describe the swarm (``n``,
``N0``, ``seed``, ...); sections hold the model gains, the phases and the
output options. Every key is checked for type and range when the config is
built; an unknown key is an error. Errors are :class:`ConfigError` with a
one-line message that names the field (``model.dt: must be > 0, got -1``).

Units: metres, seconds, radians inside the model; angles given by the user
in a config are in degrees where the key says so (``*_deg``).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

#: density of the paper's case: 27 UAVs over a 25 m square
PAPER_SIDE = 25.0
PAPER_N = 27
MAX_DISCS = 256


class ConfigError(ValueError):
    """A config value is invalid. ``str(err)`` is one line naming the field."""


def _check(ok: bool, name: str, allowed: str, value: Any) -> None:
    if not ok:
        raise ConfigError(f"{name}: must be {allowed}, got {value!r}")


@dataclass(frozen=True)
class ModelConfig:
    """Gains and distances of the controller (MODEL.md sections 1 and 3)."""

    r: tuple[float, ...] = (2.0, 4.0)
    """desired distance per layer [m]; missing layers continue geometrically"""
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
            _check(rk > 0 and math.isfinite(rk), f"model.r[{k}]", "> 0", rk)
        for name in ("zeta", "eta", "dt"):
            val = getattr(self, name)
            _check(val > 0 and math.isfinite(val), f"model.{name}", "> 0", val)
        _check(self.k1 >= 0 and math.isfinite(self.k1), "model.k1", ">= 0", self.k1)
        for name in ("d_min", "a_max", "v_max"):
            val = getattr(self, name)
            _check(val >= 0 and math.isfinite(val), f"model.{name}", ">= 0 (0 = default/off)", val)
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

    def layer_distances(self, n_layers: int) -> list[float]:
        """Desired distance r_m for m = 1..n_layers [m] (MODEL.md section 3)."""
        r = list(self.r[:n_layers])
        while len(r) < n_layers:
            ratio = r[-1] / r[-2] if len(r) >= 2 else 2.0
            r.append(r[-1] * ratio)
        return r


@dataclass(frozen=True)
class FormationConfig:
    """Phase 1: the formation settles from the initial scatter."""

    max_steps: int = 1000
    min_steps: int = 0
    """the phase never ends before this many steps"""
    tol: float = 1e-3
    """phase ends when every layer's max distance error is below this [m] ..."""
    speed_tol: float = 1e-3
    """... and every UAV is slower than this [m/s]"""

    def validate(self) -> None:
        _check(self.max_steps >= 0, "formation.max_steps", ">= 0", self.max_steps)
        _check(0 <= self.min_steps, "formation.min_steps", ">= 0", self.min_steps)
        _check(self.tol > 0, "formation.tol", "> 0", self.tol)
        _check(self.speed_tol > 0, "formation.speed_tol", "> 0", self.speed_tol)


@dataclass(frozen=True)
class ConsensusConfig:
    """Phase 2: yaw consensus (MODEL.md section 4)."""

    enabled: bool = True
    schedule: str = "sequential"
    """'sequential' (the paper: layer by layer) or 'concurrent' (baseline)"""
    kappa: float = 0.1
    """fraction of the yaw error corrected per step (1 = the paper's eq. 23)"""
    omega_max_deg: float = 180.0
    """yaw-rate limit [deg/s]; 0 = no limit"""
    tol_deg: float = 0.5
    """a layer is done when every UAV is within this of its group's mean [deg];
    after the last layer the UAVs keep tracking it (also during migration)"""
    max_steps: int = 2000

    def validate(self) -> None:
        _check(self.schedule in ("sequential", "concurrent"), "consensus.schedule",
               "'sequential' or 'concurrent'", self.schedule)
        _check(0 < self.kappa <= 1, "consensus.kappa", "in (0, 1]", self.kappa)
        _check(self.omega_max_deg >= 0, "consensus.omega_max_deg", ">= 0 (0 = no limit)",
               self.omega_max_deg)
        _check(0 < self.tol_deg < 180, "consensus.tol_deg", "in (0, 180)", self.tol_deg)
        _check(self.max_steps >= 0, "consensus.max_steps", ">= 0", self.max_steps)


@dataclass(frozen=True)
class MigrationConfig:
    """Phase 3: every UAV flies along its yaw at the cruise speed."""

    enabled: bool = True
    speed: float = 2.0
    """cruise speed v_c [m/s]"""
    duration: float = 20.0
    """[s]"""

    def validate(self) -> None:
        _check(self.speed >= 0, "migration.speed", ">= 0", self.speed)
        _check(self.duration >= 0, "migration.duration", ">= 0", self.duration)


@dataclass(frozen=True)
class ObstacleConfig:
    """Static disc obstacles."""

    discs: tuple[tuple[float, float, float], ...] = ()
    """each disc is [x, y, radius] in metres"""

    def validate(self) -> None:
        for k, d in enumerate(self.discs):
            _check(len(d) == 3, f"obstacles.discs[{k}]", "[x, y, radius]", list(d))
            _check(all(math.isfinite(c) for c in d), f"obstacles.discs[{k}]",
                   "finite numbers", list(d))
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

    def validate(self) -> None:
        _check(self.log_every >= 1, "output.log_every", ">= 1", self.log_every)
        _check(self.safety_distance >= 0, "output.safety_distance", ">= 0", self.safety_distance)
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


@dataclass(frozen=True)
class Config:
    """A whole run. ``Config()`` is the paper's 27-UAV case."""

    n: int = PAPER_N
    """number of UAVs"""
    N0: int = 2
    """neighbours per UAV in its subgroup (group size g = N0 + 1)"""
    seed: int = 0
    side: float = 0.0
    """side of the initial scatter square [m]; 0 = 25 m * sqrt(n / 27)"""
    init: str = ""
    """state file (.npz with x, v, psi) to start from instead of a random scatter"""
    precision: str = "f32"
    """'f32' or 'f64' for the kernels"""
    model: ModelConfig = field(default_factory=ModelConfig)
    formation: FormationConfig = field(default_factory=FormationConfig)
    consensus: ConsensusConfig = field(default_factory=ConsensusConfig)
    migration: MigrationConfig = field(default_factory=MigrationConfig)
    obstacles: ObstacleConfig = field(default_factory=ObstacleConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    faults: tuple[FaultConfig, ...] = ()
    """[[faults]] tables, in step order"""

    def validate(self) -> None:
        _check(1 <= self.n <= 100_000_000, "n", "an integer in [1, 1e8]", self.n)
        _check(self.N0 >= 1, "N0", "an integer >= 1", self.N0)
        _check(0 <= self.seed < 2**63, "seed", "an integer in [0, 2^63)", self.seed)
        _check(self.side >= 0 and math.isfinite(self.side), "side", ">= 0 (0 = paper density)",
               self.side)
        _check(self.precision in ("f32", "f64"), "precision", "'f32' or 'f64'", self.precision)
        if self.init:
            _check(Path(self.init).is_file(), "init", "an existing state file", self.init)
        for sec in ("model", "formation", "consensus", "migration", "obstacles", "output"):
            getattr(self, sec).validate()
        _check(self.formation.min_steps <= self.formation.max_steps, "formation.min_steps",
               f"<= formation.max_steps = {self.formation.max_steps}", self.formation.min_steps)
        _check(len(self.obstacles.discs) <= MAX_DISCS, "obstacles.discs",
               f"at most {MAX_DISCS} discs", len(self.obstacles.discs))
        if self.output.safety_distance:
            _check(self.output.safety_distance <= self.model.r0, "output.safety_distance",
                   f"<= r[0] = {self.model.r0} (the grid's reach)", self.output.safety_distance)
        if not self.init:
            side = self.scatter_side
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
        tot = self.formation.max_steps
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
        return self.side if self.side > 0 else PAPER_SIDE * math.sqrt(self.n / PAPER_N)

    @property
    def safety(self) -> float:
        return self.output.safety_distance or 0.25 * self.model.r0

    def replace(self, **changes: Any) -> "Config":
        """A copy with top-level fields replaced (sections as dataclasses)."""
        cfg = dataclasses.replace(self, **changes)
        cfg.validate()
        return cfg

    def to_dict(self) -> dict[str, Any]:
        return _to_plain(dataclasses.asdict(self))


# ---------------------------------------------------------------------------
# building from plain data (TOML) with strict checking

_SECTIONS: dict[str, type] = {
    k: v for k, v in typing.get_type_hints(Config).items() if dataclasses.is_dataclass(v)}


def _to_plain(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_to_plain(v) for v in obj]
    return obj


def _coerce(name: str, tp: Any, value: Any) -> Any:
    """Check ``value`` against the annotation ``tp``; return it in canonical form."""
    origin = typing.get_origin(tp)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{name}: must be a list, got {value!r}")
        return tuple(_coerce(f"{name}[{k}]", args[0], v) for k, v in enumerate(value))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{name}: must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer() and abs(value) < 2**63:
                return int(value)
            raise ConfigError(f"{name}: must be an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{name}: must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{name}: must be a finite number, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{name}: must be a string, got {value!r}")
        return value
    raise TypeError(f"unsupported config type {tp!r}")  # pragma: no cover


def _build(cls: type, data: dict[str, Any], prefix: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        full = f"{prefix}{key}"
        if key not in names:
            raise ConfigError(f"{full}: unknown key (allowed: {', '.join(names)})")
        tp = hints[key]
        if key == "faults" and cls is Config:
            if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
                raise ConfigError(f"{full}: must be a list of [[faults]] tables, got {value!r}")
            kwargs[key] = tuple(_build(FaultConfig, v, f"faults[{i}].") for i, v in enumerate(value))
        elif key in _SECTIONS and cls is Config:
            if not isinstance(value, dict):
                raise ConfigError(f"{full}: must be a table/section, got {value!r}")
            kwargs[key] = _build(tp, value, f"{full}.")
        else:
            kwargs[key] = _coerce(full, tp, value)
    return cls(**kwargs)


def config_from_dict(data: dict[str, Any]) -> Config:
    """Build and validate a :class:`Config` from nested plain data (as TOML gives)."""
    cfg = _build(Config, data, "")
    cfg.validate()
    return cfg


def load_config(path: str | Path, overrides: list[str] | None = None) -> Config:
    """Read a TOML config and apply ``key=value`` overrides (dotted keys).

    Relative ``init`` paths are resolved against the config file's folder.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config: no such file {str(path)!r}")
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"config: {path} is not valid TOML ({exc})") from None
    apply_overrides(data, overrides or [])
    if data.get("init") and not Path(data["init"]).is_absolute():
        candidate = path.parent / data["init"]
        if candidate.is_file():
            data["init"] = str(candidate)
    return config_from_dict(data)


def parse_value(text: str) -> Any:
    """A ``--set`` value: TOML syntax (numbers, booleans, lists, quoted strings), else a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> None:
    """Apply ``section.key=value`` strings to nested plain data, in place."""
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected key=value")
        key, text = item.split("=", 1)
        parts = key.strip().split(".")
        node = data
        for part in parts[:-1]:
            if part not in _SECTIONS:
                raise ConfigError(f"{key}: unknown section {part!r} "
                                  f"(allowed: {', '.join(_SECTIONS)})")
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"{part}: must be a table/section, got {node!r}")
        if parts[-1] in _SECTIONS and len(parts) == 1:
            raise ConfigError(f"{key}: is a section; set its fields as {key}.<field>=value")
        node[parts[-1]] = parse_value(text.strip())


def config_to_toml(cfg: Config) -> str:
    """The resolved config as TOML text (every field written)."""
    plain = cfg.to_dict()
    lines: list[str] = []
    tables: list[tuple[str, dict[str, Any]]] = []
    faults = plain.pop("faults", [])
    for key, value in plain.items():
        if isinstance(value, dict):
            tables.append((key, value))
        else:
            lines.append(f"{key} = {_toml_value(value)}")
    for name, table in tables:
        lines.append("")
        lines.append(f"[{name}]")
        for key, value in table.items():
            lines.append(f"{key} = {_toml_value(value)}")
    for fault in faults:
        lines.append("")
        lines.append("[[faults]]")
        for key, value in fault.items():
            lines.append(f"{key} = {_toml_value(value)}")
    return "\n".join(lines) + "\n"


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(value)  # pragma: no cover


def config_fields() -> list[str]:
    """Every settable dotted key, for docs and error messages."""
    out = []
    for f in dataclasses.fields(Config):
        if f.name in _SECTIONS:
            out += [f"{f.name}.{g.name}" for g in dataclasses.fields(_SECTIONS[f.name])]
        else:
            out.append(f.name)
    return out

