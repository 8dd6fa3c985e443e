"""Configs to and from TOML and plain data, with strict checking of every key."""

from __future__ import annotations

import dataclasses
import tomllib
import typing
from pathlib import Path
from typing import Any

from .run import Config
from .sections import ConfigError, FaultConfig, _coerce

_SECTIONS: dict[str, type] = {
    k: v for k, v in typing.get_type_hints(Config).items() if dataclasses.is_dataclass(v)}


RENAMED = {
    "formation.tol": "formation.tol_rel (a fraction of each layer's r_m; 5e-4 is 1 mm at "
                     "r_1 = 2 m)",
    "formation.speed_tol": "formation.speed_tol_rel (a fraction of r_L per second)",
}


def _build(cls: type, data: dict[str, Any], prefix: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        full = f"{prefix}{key}"
        if full in RENAMED:
            raise ConfigError(f"{full}: no longer exists; use {RENAMED[full]}")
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


def config_from_dict(data: dict[str, Any], check_files: bool = True) -> Config:
    """Build and validate a :class:`Config` from nested plain data (as TOML gives)."""
    if not isinstance(data, dict):
        raise ConfigError(f"config: must be a dict of keys and sections (as a TOML file "
                          f"gives), got {type(data).__name__}")
    cfg = _build(Config, data, "")
    cfg.validate(check_files)
    return cfg


def load_config(path: str | Path, overrides: list[str] | None = None,
                values: dict[str, Any] | None = None, check_files: bool = True) -> Config:
    """Read a TOML config and apply ``key=value`` overrides (dotted keys, TOML values),
    then ``values`` (dotted key -> Python value, never parsed: file names go here).

    A relative ``init`` path is resolved against the config file's folder when
    the file is there, else against the working directory, and stored absolute.
    """
    path = Path(path)
    if not path.is_file():
        if not path.exists():
            raise ConfigError(f"config: no such file {str(path)!r}")
        what = "a directory" if path.is_dir() else "not a regular file"
        raise ConfigError(f"config: {str(path)!r} is {what}")
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"config: {path} is not valid TOML ({exc})") from None
    apply_overrides(data, overrides or [])
    for key, value in (values or {}).items():
        set_value(data, key, value)
    init = data.get("init")
    if isinstance(init, str) and init and not Path(init).is_absolute():
        candidate = path.parent / init
        data["init"] = str((candidate if candidate.is_file() else Path(init)).absolute())
    return config_from_dict(data, check_files)


def parse_value(text: str) -> Any:
    """A ``--set`` value: TOML syntax (numbers, booleans, lists, quoted strings), else a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> None:
    """Apply ``section.key=value`` strings (TOML values) to nested plain data, in place."""
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected key=value")
        key, text = item.split("=", 1)
        if "\n" in item or "\r" in item:
            raise ConfigError(f"--set {key.strip()[:40]!r}: the value holds a line break "
                              "(one key=value per --set)")
        set_value(data, key, parse_value(text.strip()))


def set_value(data: dict[str, Any], key: str, value: Any) -> None:
    """Set the dotted ``key`` (``n``, ``model.k1``) of nested plain data to ``value``."""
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
    node[parts[-1]] = value


def auto_values(cfg: Config) -> dict[str, str]:
    """What the fields left at 0 ("automatic") resolve to, by dotted key: the values a
    run uses (the start's square from the density, the distance clamp, the safety
    distance, the formation's step budget). Written as comments beside those fields in
    config.toml, so the file says what ran and still reads back to the same config."""
    out: dict[str, str] = {}
    if not cfg.init:
        if cfg.side == 0:
            out["side"] = f"auto: {cfg.scatter_side:.6g} m (from the density)"
        if cfg.density == 0:
            unit = "m^3" if cfg.dim == 3 else "m^2"
            out["density"] = (f"auto: the paper's, {cfg.scatter_density:.6g} UAVs per {unit}"
                              if cfg.side == 0 else "unused: side is set")
        if cfg.dim == 3 and cfg.height == 0:
            out["height"] = f"auto: {cfg.scatter_height:.6g} m (a cube)"
    if cfg.consensus.radius == 0 and cfg.consensus.schedule == "vicsek":
        out["consensus.radius"] = f"auto: {1.2 * cfg.model.r0:.6g} m (1.2 r_1)"
    if cfg.controller == "olfati_saber" and cfg.flocking.d == 0:
        out["flocking.d"] = f"auto: {cfg.model.r0:.6g} m (r_1)"
    if cfg.model.d_min == 0:
        out["model.d_min"] = f"auto: {cfg.model.d_clamp:.6g} m (1e-3 r_1)"
    if cfg.output.safety_distance == 0:
        out["output.safety_distance"] = f"auto: {cfg.safety:.6g} m (r_1 / 4)"
    if cfg.formation.max_steps == 0:
        out["formation.max_steps"] = f"auto: {cfg.formation_max_steps} steps"
    return out


def config_to_toml(cfg: Config) -> str:
    """The resolved config as TOML text (every field written; the automatic ones with
    what they resolve to as a comment, :func:`auto_values`)."""
    plain = cfg.to_dict()
    notes = auto_values(cfg)
    lines: list[str] = []
    tables: list[tuple[str, dict[str, Any]]] = []
    faults = plain.pop("faults", [])

    def line(key: str, value: Any, dotted: str) -> str:
        text = f"{key} = {_toml_value(value)}"
        return f"{text}    # {notes[dotted]}" if dotted in notes else text

    for key, value in plain.items():
        if isinstance(value, dict):
            tables.append((key, value))
        else:
            lines.append(line(key, value, key))
    for name, table in tables:
        lines.append("")
        lines.append(f"[{name}]")
        for key, value in table.items():
            lines.append(line(key, value, f"{name}.{key}"))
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
    if isinstance(value, str):    # a TOML basic string: \\, \" and control characters escaped
        return '"' + "".join(
            "\\\\" if c == "\\" else '\\"' if c == '"' else
            f"\\u{ord(c):04x}" if ord(c) < 0x20 or ord(c) == 0x7F else c for c in value) + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(value)  # pragma: no cover


def same_config(path: str | Path, cfg: Config) -> bool:
    """Whether the config file at ``path`` (a run's config.toml) resolves to ``cfg``:
    fields added since it was written take their defaults; a file this version
    cannot read is not the same."""
    try:
        return load_config(path, check_files=False) == cfg
    except ConfigError:
        return False


def config_fields() -> list[str]:
    """Every settable dotted key, for docs and error messages."""
    out = []
    for f in dataclasses.fields(Config):
        if f.name in _SECTIONS:
            out += [f"{f.name}.{g.name}" for g in dataclasses.fields(_SECTIONS[f.name])]
        else:
            out.append(f.name)
    return out
