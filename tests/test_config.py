"""taichi_swarm/config/: validation on construction, TOML round trips, layer-distance rules,
the scatter square."""

import math

import numpy as np
import pytest

import taichi_swarm as ts
from taichi_swarm.config import (Config, ConfigError, ConsensusConfig, ModelConfig, config_fields,
                                 config_from_dict, config_to_toml, load_config,
                                 overlapping_layers, polygon_circumradius, same_config)

from conftest import PAPER, cli, one_line, small_config

# r = [2, 4] continued by the separated rule with margin 0.25 for triangles, by hand:
# R_1 = 2/sqrt(3), R_2 = 4/sqrt(3) + R_1, r_3 = 2 R_2 + 2.5, R_3 = r_3/sqrt(3) + R_2, ...
SEPARATED_2_4 = [2, 4, 9.43, 20.3, 43.8, 94.3, 203, 438, 944, 2033]


# -- validation and round trips ------------------------------------------------------

@pytest.mark.parametrize("build,field", [
    (lambda: Config(n=0), "n:"),
    (lambda: Config(N0=0), "N0"),
    (lambda: Config(model=ModelConfig(dt=-0.1)), "model.dt"),
    (lambda: Config(model=ModelConfig(r=(2.0, -4.0))), "model.r[1]"),
    (lambda: config_from_dict({"model": {"zta": 3}}), "model.zta"),
    (lambda: config_from_dict({"formation": {"tol": 1e-3}}), "formation.tol"),
    (lambda: config_from_dict({"model": 3}), "model"),
    (lambda: config_from_dict({"n": 10, "side": 5.0, "density": 1.0}), "density"),
    (lambda: config_from_dict({"migration": {"speed": 1e300}}), "migration.speed"),
    (lambda: config_from_dict({"migration": {"duration": 0.001}}), "migration.duration"),
    (lambda: config_from_dict({"controller": "olfati_saber", "flocking": {"b": 0.0}}),
     "flocking.b"),
])
def test_configs_are_validated_on_construction_in_one_line(build, field):
    with pytest.raises(ConfigError) as exc:
        build()
    msg = str(exc.value)
    assert msg.startswith(field) and "\n" not in msg


@pytest.mark.parametrize("over,field", [
    ({"side": "25"}, "side"), ({"side": True}, "side"), ({"density": None}, "density"),
    ({"height": "1"}, "height"), ({"init_min_separation": True}, "init_min_separation"),
    ({"n": 2.5}, "n"), ({"seed": True}, "seed"), ({"grid_slack": "0.1"}, "grid_slack"),
    ({"faults": ({"step": 10, "count": 2},)}, "faults"),
])
def test_python_values_of_the_wrong_type_are_named(over, field):
    with pytest.raises(ConfigError) as exc:
        Config(**over)
    assert str(exc.value).startswith(f"{field}:") and "\n" not in str(exc.value)


def test_configs_built_in_python_are_canonical(tmp_path, monkeypatch):
    """Lists, whole floats of integer fields, numpy scalars and a relative init path
    give the config TOML would: equal, hashable, the same config.toml."""
    from taichi_swarm.config import FaultConfig, FormationConfig

    monkeypatch.chdir(tmp_path)
    a = Config(n=np.int64(100), seed=np.int32(3), side=np.float32(50.0),
               model=ModelConfig(r=[2.0, 4.0]), formation=FormationConfig(max_steps=50.0),
               faults=[FaultConfig(step=5, ids=[1, 2])], init="start.npz")
    b = Config(n=100, seed=3, side=50.0, model=ModelConfig(r=(2.0, 4.0)),
               formation=FormationConfig(max_steps=50),
               faults=(FaultConfig(step=5, ids=(1, 2)),), init=str(tmp_path / "start.npz"))
    assert a == b and hash(a) == hash(b) and config_to_toml(a) == config_to_toml(b)
    assert type(a.n) is int and type(a.formation.max_steps) is int and a.model.r == (2.0, 4.0)
    assert "max_steps = 50\n" in config_to_toml(a)
    assert config_from_dict({"n": np.int64(30)}).n == 30
    from pathlib import Path

    assert Config(model=ModelConfig(r=np.array([2.0, 4.0]))).model.r == (2.0, 4.0)
    assert Config(init=Path("start.npz")).init == str(tmp_path / "start.npz")
    with pytest.raises(ConfigError, match="^model.k1: must be a finite number, got an integer"):
        Config(model=ModelConfig(k1=10 ** 400))


def test_toml_round_trip_gives_the_same_config(tmp_path):
    cfg = load_config(PAPER, ["n=100", "seed=3", "model.r=[2.0, 4.5]",
                              'consensus.schedule="concurrent"', "obstacles.discs=[[1, 2, 0.5]]"])
    cfg = ts.config_from_dict({**cfg.to_dict(), "faults": [{"step": 5, "count": 2}]})
    path = tmp_path / "config.toml"
    path.write_text(config_to_toml(cfg))
    again = load_config(path)
    assert again == cfg and same_config(path, cfg)
    assert not same_config(path, cfg.replace(seed=4))
    assert again.faults[0].count == 2 and again.obstacles.discs == cfg.obstacles.discs
    # every settable key is written, at its place ([[faults]] as tables)
    import tomllib

    doc = tomllib.loads(config_to_toml(cfg))
    for key in config_fields():
        node = doc
        for part in key.split("."):
            assert isinstance(node, dict) and part in node, key
            node = node[part]


def test_config_toml_says_what_the_automatic_fields_resolve_to(tmp_path):
    """config.toml keeps 0 for an automatic field (so the file reads back to the same
    config) and says beside it what the run used."""
    cfg = load_config(PAPER, ["n=2700"])
    text = config_to_toml(cfg)
    assert "side = 0.0    # auto: 250 m (from the density)" in text     # 25 m * sqrt(100)
    assert "d_min = 0.0    # auto: 0.002 m (1e-3 r_1)" in text
    assert "safety_distance = 0.0    # auto: 0.5 m (r_1 / 4)" in text
    assert f"max_steps = 0    # auto: {cfg.formation_max_steps} steps" in text
    path = tmp_path / "config.toml"
    path.write_text(text)
    assert load_config(path) == cfg
    set_ = config_to_toml(load_config(PAPER, ["side=30", "model.d_min=0.01",
                                              "formation.max_steps=50"]))
    assert "density = 0.0    # unused: side is set" in set_
    assert "d_min = 0.01\n" in set_ and "max_steps = 50\n" in set_ and "side = 30.0\n" in set_


def test_replace_validates_like_construction():
    cfg = small_config(n=81)
    assert cfg.replace(N0=3).N0 == 3 and cfg.N0 == 2          # frozen: a copy
    with pytest.raises(ConfigError, match="N0"):
        cfg.replace(N0=0)


def test_config_value_of_the_wrong_type(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("init = 5\n" + PAPER.read_text())
    assert "init" in one_line(cli("validate", cfg))


# -- layer distances -----------------------------------------------------------------

def test_separated_rule_matches_the_hand_computed_list():
    r = small_config(n=3 ** 10).layer_distances()
    assert len(r) == 10
    np.testing.assert_allclose(r, SEPARATED_2_4, rtol=2e-3)
    c = 1 / math.sqrt(3)
    R2 = 4 * c + 2 * c                          # R_1 = 2 c
    assert r[2] == pytest.approx(2 * R2 + 2 * 1.25, rel=1e-12)
    assert r[3] == pytest.approx(2 * (r[2] * c + R2) + 2.5, rel=1e-12)
    # every distance the rule adds leaves room between neighbouring groups
    assert [m for m, _, _ in overlapping_layers(r, 3)] == [2]     # only the paper's r_2


def test_rules_margins_and_group_sizes():
    geo = small_config(n=3 ** 6, model__r_rule="geometric").layer_distances()
    assert geo == [2, 4, 8, 16, 32, 64]
    m0 = small_config(n=3 ** 4, model__r_margin=0.0).layer_distances()
    assert m0[2] == pytest.approx(2 * 6 / math.sqrt(3) + 2, rel=1e-12)
    # one listed distance, squares (N0 = 3): r_2 = 2 * sqrt(2) + 2.5
    sq = small_config(n=4 ** 3, N0=3, model__r=[2.0]).layer_distances()
    assert sq[1] == pytest.approx(2 * math.sqrt(2) + 2.5, rel=1e-12)
    assert polygon_circumradius(2) == 0.5
    assert polygon_circumradius(3) == pytest.approx(1 / math.sqrt(3))
    assert polygon_circumradius(4) == pytest.approx(1 / math.sqrt(2))
    assert polygon_circumradius(5) == pytest.approx(0.85065, abs=1e-5)
    # the builder's layer count is what the config predicts
    from taichi_swarm.topology import build_topology

    for n, N0 in ((27, 2), (28, 2), (1000, 3), (999, 1), (5, 4)):
        x = np.random.default_rng(n).uniform(0, 30, (n, 2))
        assert build_topology(x, N0).n_layers == small_config(n=n, N0=N0).n_layers


def test_paper_r2_is_reported_as_overlapping(tmp_path):
    cfg = small_config()
    (w,) = cfg.layer_warnings()
    assert "r_2 = 4 m" in w and "4.309" in w
    assert small_config(model__r=[2.0, 4.5]).layer_warnings() == []


# -- the scatter square ----------------------------------------------------------------

def test_density_and_side_set_the_square():
    assert small_config(n=1000, density=0.1).scatter_side == pytest.approx(100.0)
    assert small_config(n=6561, side=25.0).scatter_density == pytest.approx(6561 / 625)
    with pytest.raises(ts.ConfigError, match="density"):
        small_config(n=10, side=5.0, density=1.0)
    # a dense start warns, the paper's density does not
    assert small_config(n=6561, side=25.0).start_warnings()
    assert small_config(n=6561).start_warnings() == []


def test_every_shipped_config_loads():
    from taichi_swarm.config import load_config

    from conftest import ROOT

    files = [f for f in sorted((ROOT / "experiments").glob("*.toml"))
             if not f.name.startswith("sweep_")]          # sweep files: tests/test_sweep.py
    assert any(f.name == "quadrotor_n27.toml" for f in files)
    for f in files:
        cfg = load_config(f)
        assert cfg.n >= 1
    q = load_config(ROOT / "experiments" / "quadrotor_n27.toml")
    assert q.model.a_max > 0 and q.model.v_max > 0 and not q.realism.active


@pytest.mark.parametrize("override,field", [
    # found by an attack on the CLI: these crashed (ZeroDivisionError, OverflowError) or
    # were read by float32 as 0 ("off") or as a step that moves nothing
    ("side=1e-200", "side"), ("side=1e-160", "side"), ("model.r=[1e308]", "model.r[0]"),
    ("model.r=[2, 1e308]", "model.r[1]"), ("model.r=[1e-300]", "model.r[0]"),
    ("model.zeta=5e-324", "model.zeta"), ("model.dt=1e-50", "model.dt"),
    ("model.v_max=1e-46", "model.v_max"), ("model.a_max=1e-300", "model.a_max"),
    ("density=1e30", "density"), ("dim=3;height=1e-200", "height"),
])
def test_values_beyond_what_the_kernels_resolve_are_refused(override, field):
    with pytest.raises(ConfigError) as exc:
        load_config(PAPER, override.split(";"))
    msg = str(exc.value)
    assert msg.startswith(field + ":") and "\n" not in msg, msg
    load_config(PAPER, ["side=0.001", "model.r=[0.001]", "model.v_max=1e-6", "model.dt=1e-6"])


def test_a_phase_that_is_off_is_not_held_to_its_length_bound():
    long_ = ["migration.duration=1e308", "model.dt=1e-6"]
    with pytest.raises(ConfigError, match="^migration.duration:"):
        load_config(PAPER, long_)
    cfg = load_config(PAPER, [*long_, "migration.enabled=false"])
    assert cfg.max_total_steps == cfg.formation_max_steps + cfg.consensus.max_steps


def test_a_run_without_migration_ignores_its_duration(tmp_path):
    # the phase budgets were computed all at once, the unbounded migration's too
    # (OverflowError at step 0)
    p = cli("run", PAPER, "--out", tmp_path / "r", "--set", "formation.max_steps=20", "--set",
            "consensus.enabled=false", "--set", "migration.enabled=false", "--set",
            "migration.duration=1e308", "--set", "model.dt=1e-6", "--quiet")
    assert p.returncode == 0, p.stderr


def test_values_the_run_cannot_use_are_named_in_a_warning():
    cfg = load_config(PAPER, ["model.r=[2, 5, 12, 30, 70]", "output.frame_every=5",
                              "output.frame_color_level=9"])
    ws = cfg.warnings()
    assert any(w.startswith("model.r: 5 distances given") and "3 layers: 30, 70 unused" in w
               for w in ws), ws
    assert any(w.startswith("output.frame_color_level: 9") for w in ws), ws
    assert not any("unused" in w or "frame_color" in w for w in load_config(PAPER).warnings())


def test_file_names_with_control_characters_survive_config_toml():
    """A run's config.toml is read back on resume: every character of an init path
    (newlines, escapes, quotes) is written so that TOML reads it back; a name that is
    not text (undecodable bytes) is refused."""
    import tomllib

    name = '/tmp/a\nb\x7f\x1b"q\\r\t.npz'
    cfg = Config(init=name)
    assert tomllib.loads(config_to_toml(cfg))["init"] == name
    with pytest.raises(ConfigError, match="^init: must be a file name that is valid UTF-8"):
        Config(init="/tmp/bad\udcffname.npz")


def test_replacing_the_controller_takes_its_own_schedule():
    flat = Config(controller="olfati_saber")
    assert flat.consensus.schedule == "vicsek"
    assert flat.replace(controller="multilayer").consensus.schedule == "sequential"
    assert Config().replace(controller="olfati_saber").consensus.schedule == "vicsek"
    chosen = Config(consensus=ConsensusConfig(schedule="concurrent"))
    assert chosen.replace(seed=3).consensus.schedule == "concurrent"     # a choice is kept
    with pytest.raises(ConfigError, match="^consensus.schedule"):
        chosen.replace(controller="olfati_saber")
