"""The command line as a user runs it: outputs, bad input, divergence, import hygiene."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import PAPER, QUICK, SHORT, TOL, cli


def test_run_writes_a_complete_run_directory(tmp_path):
    out = tmp_path / "run"
    p = cli("run", PAPER, "--out", out, "--set", "n=30", "--seed", "4", *QUICK)
    assert p.returncode == 0, p.stderr
    for f in ("config.toml", "manifest.json", "metrics.csv", "state_initial.npz",
              "state_final.npz", "topology.npz", "pairs.csv", "yaws.csv"):
        assert (out / f).is_file(), f
    man = json.loads((out / "manifest.json").read_text())
    for key in ("version", "taichi", "arch", "threads", "seed", "start", "end", "wall_time_s",
                "status"):
        assert key in man
    assert man["status"] == "completed" and man["seed"] == 4 and man["n"] == 30
    assert man["threads"] == 1                 # --threads 0 (default): one for a small swarm
    import tomllib
    cfg = tomllib.loads((out / "config.toml").read_text())
    assert cfg["n"] == 30 and cfg["seed"] == 4 and cfg["formation"]["max_steps"] == 60
    header = (out / "metrics.csv").read_text().splitlines()[0].split(",")
    for col in ("step", "time", "phase", "consensus_layer", "err_max_l1", "err_mean_l1",
                "min_dist", "near_miss", "kinetic", "potential", "energy", "max_speed",
                "vel_disagreement", "yaw_spread_deg", "polarization"):
        assert col in header
    with np.load(out / "state_final.npz") as z:
        assert z["x"].shape == (30, 2) and z["v"].shape == (30, 2) and z["psi"].shape == (30,)
        assert int(z["step"]) == man["steps"]
    with np.load(out / "topology.npz") as z:
        assert z["parent_1"].shape == (30,)
        L = int(z["n_layers"])
        for m in range(2, L + 1):
            assert z[f"parent_{m}"].shape[0] == int(z[f"parent_{m - 1}"].max()) + 1

    # a run can start from that state
    out2 = tmp_path / "run2"
    p = cli("run", PAPER, "--out", out2, "--set", "n=30", "--init", out / "state_final.npz",
            *QUICK)
    assert p.returncode == 0, p.stderr
    with np.load(out / "state_final.npz") as a, np.load(out2 / "state_initial.npz") as b:
        np.testing.assert_array_equal(a["x"], b["x"])
        np.testing.assert_array_equal(a["psi"], b["psi"])


BAD = [
    (["--set", "model.zta=3"], "model.zta"),
    (["--set", "bogus=1"], "bogus"),
    (["--set", "model.dt=\"fast\""], "model.dt"),
    (["--set", "n=0"], "n:"),
    (["--set", "n=2.5"], "n:"),
    (["--set", "N0=0"], "N0"),
    (["--set", "model.dt=0"], "model.dt"),
    (["--set", "model.dt=-0.1"], "model.dt"),
    (["--set", "model.r=[2.0, -4.0]"], "model.r[1]"),
    (["--set", "model.r=[0]"], "model.r[0]"),
    (["--set", "consensus.schedule=\"random\""], "consensus.schedule"),
    (["--init", "/nonexistent/state.npz"], "init"),
    (["--set", "formation.tol_rel=0"], "formation.tol_rel"),
    (["--set", "formation.tol=1e-3"], "formation.tol"),
    (["--set", "model.r_rule=doubling"], "model.r_rule"),
    (["--set", "model.collision=soft"], "model.collision"),
    (["--set", "density=-1"], "density"),
    (["--set", "side=10", "--set", "density=1"], "density"),
    (["--set", "init_min_separation=10"], "init_min_separation"),
    (["--set", "model.d_min=1e-9"], "model.d_min"),
    (["--set", "obstacles.discs=[[1, 2]]"], "obstacles.discs[0]"),
    (["--set", "model=3"], "model"),
    (["--set", "model=3", "--set", "model.k1=3"], "model"),
    (["--arch", "abacus"], "--arch"),
    (["--threads", "-2"], "--threads"),
]


@pytest.mark.parametrize("args,field", BAD)
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, field):
    out = tmp_path / "never"
    p = cli("run", PAPER, "--out", out, *args)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    assert field in lines[0] and "Traceback" not in p.stderr
    assert not out.exists()


def test_missing_config_and_corrupt_state(tmp_path):
    p = cli("run", tmp_path / "nope.toml", "--out", tmp_path / "x")
    assert p.returncode == 2 and "nope.toml" in p.stderr and len(p.stderr.splitlines()) == 1
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip file")
    p = cli("run", PAPER, "--out", tmp_path / "y", "--init", bad)
    assert p.returncode == 2 and "init" in p.stderr and len(p.stderr.splitlines()) == 1
    np.savez(tmp_path / "wrong_n.npz", x=np.zeros((5, 2)))
    p = cli("run", PAPER, "--out", tmp_path / "z", "--init", tmp_path / "wrong_n.npz")
    assert p.returncode == 2 and "n = 27" in p.stderr
    assert not (tmp_path / "y").exists() and not (tmp_path / "z").exists()
    toml = tmp_path / "broken.toml"
    toml.write_text("n = [1,\n")
    p = cli("validate", toml)
    assert p.returncode == 2 and "not valid TOML" in p.stderr


def test_faults_planned_before_the_run(tmp_path):
    cfg = tmp_path / "f.toml"
    # seed 0 removes UAVs 12, 13, 21 at step 10; a later fault naming 12 is refused up front
    cfg.write_text(PAPER.read_text() + "\n[[faults]]\nstep = 10\ncount = 3\n"
                   "\n[[faults]]\nstep = 20\nids = [12]\n")
    for cmd in (["validate", cfg], ["run", cfg, "--out", tmp_path / "o", "--quiet"]):
        p = cli(*cmd)
        assert p.returncode == 2 and "faults[1].ids" in p.stderr, p.stderr
    assert not (tmp_path / "o").exists()


def test_out_is_a_file_and_init_starts_at_step_zero(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    p = cli("run", PAPER, "--out", f / "run")
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1
    np.savez(tmp_path / "s.npz", x=np.random.default_rng(0).uniform(0, 25, (27, 2)), step=500)
    out = tmp_path / "r"
    assert cli("run", PAPER, "--out", out, "--init", tmp_path / "s.npz", *QUICK).returncode == 0
    with np.load(out / "state_initial.npz") as z:
        assert int(z["step"]) == 0
    np.savez(tmp_path / "big.npz", x=np.full((27, 2), 1e35))
    p = cli("run", PAPER, "--out", tmp_path / "b", "--init", tmp_path / "big.npz")
    assert p.returncode == 2 and "precision" in p.stderr


def test_validate(tmp_path):
    p = cli("validate", PAPER)
    assert p.returncode == 0 and "ok" in p.stdout
    p = cli("validate", PAPER, "--set", "model.eta=-1")
    assert p.returncode == 2 and "model.eta" in p.stderr


def test_divergence_is_detected_and_never_written_as_nan(tmp_path):
    out = tmp_path / "div"
    p = cli("run", PAPER, "--out", out, "--set", "model.dt=3.0", "--set", "output.log_every=1",
            "--quiet")
    assert p.returncode == 3, p.stderr
    assert "diverged" in p.stderr
    man = json.loads((out / "manifest.json").read_text())
    assert man["status"] == "diverged" and "step" in man["message"]
    body = (out / "metrics.csv").read_text().lower()
    assert "nan" not in body and "inf" not in body
    assert not (out / "state_final.npz").exists()


def test_import_does_not_initialise_taichi():
    code = ("import sys, taichi_swarm, taichi_swarm.config, taichi_swarm.topology, "
            "taichi_swarm.runner, taichi_swarm.cli\n"
            "assert 'taichi' not in sys.modules, 'taichi imported'\n"
            "import taichi_swarm.kernels.forces, taichi_swarm.kernels.consensus\n"
            "import taichi as ti\n"
            "assert ti.lang.impl.get_runtime().prog is None, 'initialised'\n"
            "print('ok')")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert p.returncode == 0 and "ok" in p.stdout, p.stderr


def test_kernels_are_inside_the_package():
    import taichi_swarm.kernels as k

    assert Path(k.__file__).parent.name == "kernels"
    p = subprocess.run([sys.executable, "-c", "import kernels"], capture_output=True,
                       text=True, cwd="/")
    assert p.returncode != 0                     # no top-level module named 'kernels'


def test_plot_writes_figures(tmp_path):
    out = tmp_path / "run"
    assert cli("run", PAPER, "--out", out, *QUICK).returncode == 0
    p = cli("plot", out)
    assert p.returncode == 0, p.stderr
    import matplotlib.image as mpimg

    for name in ("fig2_distances.png", "fig3_yaw.png", "energy.png", "formation.png"):
        img = mpimg.imread(out / name)
        assert img.shape[0] > 200 and img.shape[1] > 200
        assert img[..., :3].std() > 0.02             # not a blank canvas


def test_float64_run_agrees_with_float32(tmp_path):
    # the float64 path (library trig, float64 fixed-point inputs) against the default
    runs = {}
    for prec in ("f32", "f64"):
        out = tmp_path / prec
        p = cli("run", PAPER, "--out", out, "--set", f'precision="{prec}"',
                "--set", "formation.max_steps=300", "--set", "consensus.max_steps=200",
                "--set", "migration.enabled=false", "--quiet")
        assert p.returncode == 0, p.stderr
        runs[prec] = np.genfromtxt(out / "metrics.csv", delimiter=",", names=True,
                                   dtype=None, encoding="utf-8")
    a, b = runs["f32"], runs["f64"]
    assert a.shape == b.shape
    for col in ("err_max_l1", "err_max_l2", "err_max_l3", "energy", "yaw_spread_deg"):
        tol = TOL["f32"]["run_metrics"]            # the f32 run against the f64 one
        np.testing.assert_allclose(b[col], a[col], rtol=tol, atol=tol)
    assert b["yaw_spread_deg"][-1] < 3.0 < b["yaw_spread_deg"][0]


def test_summary_says_when_there_was_no_consensus_phase(tmp_path):
    # the yaw criteria count from the consensus phase on: a run without one printed
    # "not reached", as if its yaws had stayed apart
    def settling_line(*args):
        p = cli("run", PAPER, "--out", tmp_path / str(len(list(tmp_path.iterdir()))), *args)
        assert p.returncode == 0, p.stderr
        return next(ln for ln in p.stdout.splitlines() if ln.startswith("settling step"))

    off = [a for a in SHORT if a != "--quiet"]
    assert settling_line(*off).endswith(", yaw spread: no consensus phase")
    on = settling_line("--set", "formation.max_steps=60", "--set", "consensus.max_steps=40",
                       "--set", "migration.enabled=false")
    assert "yaw spread < 3 deg: " in on and "(consensus step " in on
