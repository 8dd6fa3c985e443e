"""Run configuration: frozen, validated dataclasses loaded from TOML.

A config is a tree of sections. Top-level keys describe the swarm (``n``,
``N0``, ``seed``, ...); sections hold the model gains, the phases and the
output options. Every key is checked for type and range when the config is
built; an unknown key is an error. Errors are :class:`ConfigError` with a
one-line message that names the field (``model.dt: must be > 0, got -1``).

Units: metres, seconds, radians inside the model; angles given by the user
in a config are in degrees where the key says so (``*_deg``).
"""

from .flocking import FlockingConfig
from .realism import RealismConfig
from .run import Config
from .sections import *  # noqa: F401,F403
from .sections import (CLOSING_FACTOR, COLLISION_LAWS, CONTROLLERS, MAX_COORD, MAX_DISCS, MAX_GAIN, MAX_N0,
                       MAX_STEPS, PAPER_N, PAPER_SIDE, R_RULES, ConfigError, ConsensusConfig,
                       FaultConfig, FormationConfig, MigrationConfig, ModelConfig, ObstacleConfig,
                       OutputConfig, SCHEDULES, expected_layers, group_circumradius, overlapping_layers, polygon_circumradius,
                       precision_warnings)
from .toml import (RENAMED, apply_overrides, config_fields, config_from_dict, config_to_toml,
                   load_config, parse_value, same_config, set_value)

__all__ = ["Config", "ConfigError", "ConsensusConfig", "FaultConfig", "FlockingConfig", "FormationConfig",
           "MigrationConfig", "ModelConfig", "ObstacleConfig", "OutputConfig", "RENAMED",
           "RealismConfig",
           "apply_overrides", "config_fields", "config_from_dict", "config_to_toml",
           "expected_layers", "load_config", "overlapping_layers", "parse_value",
           "group_circumradius", "polygon_circumradius", "precision_warnings", "same_config", "set_value",
           "CLOSING_FACTOR", "COLLISION_LAWS", "CONTROLLERS", "MAX_COORD", "MAX_DISCS", "MAX_GAIN", "MAX_N0",
           "MAX_STEPS", "PAPER_N", "PAPER_SIDE", "R_RULES", "SCHEDULES"]
