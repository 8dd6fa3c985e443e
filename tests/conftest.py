"""Shared fixtures and helpers: the Taichi CPU backend, small swarms, the CLI in a child
process, and the tolerances of kernels against float64 references."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from taichi_swarm.config import Config, config_from_dict

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "experiments" / "paper_n27.toml"

#: Tolerances of a kernel's result against a float64 reference (taichi_swarm.reference,
#: numpy), by the precision the kernels run in (``Config.precision``). "rel" are relative
#: tolerances, "abs" absolute ones in the quantity's unit; where a test gives one number
#: for both, it is used as both rtol and atol (forces: atol scaled by the largest force).
TOL = {
    "f32": {
        "positions": 1e-6,        # rel: x after one integration step, x stored and read back
        "positions_abs": 1e-5,    # abs [m]: x after one integration step
        "velocities": 1e-5,       # rel and abs [m/s]: v after one integration step
        "distances": 1e-6,        # rel and abs [m]: each UAV's nearest distance
        "min_distance": 1e-5,     # rel: the swarm's minimum pair distance (a metrics row)
        "forces": 3e-4,           # rel, and abs times max |f|: formation forces
        "energies": 2e-5,         # rel: kinetic, potential, total energy
        "angles": 2e-5,           # abs [rad]: yaws after a consensus step, its deviation
        "trig": 3e-7,             # abs: the fast sin, cos (unitless) and atan2 [rad]
        "run_metrics": 2e-3,      # rel and abs: a whole run's metrics against the f64 run's
    },
    "f64": {
        "positions": 1e-12,
        "positions_abs": 1e-11,
        "velocities": 1e-11,
        "distances": 1e-12,
        "min_distance": 1e-11,
        "forces": 1e-9,           # the collision sums are 64-bit fixed point (units 1 / fx)
        "energies": 1e-10,
        "angles": 1e-12,
        "trig": 1e-14,            # the library sin, cos, atan2
        "run_metrics": 0.0,       # the f64 run is its own reference
    },
}


@pytest.fixture
def backend():
    """The float32 CPU backend (idempotent: initialised once per process, and again only
    after a test switched to float64)."""
    from taichi_swarm.backend import init_backend

    return init_backend("cpu", precision="f32")


@pytest.fixture(scope="module", params=["f32", "f64"])
def precision(request):
    """The kernel precision of a test that runs at both (items are grouped by it, so the
    backend switches precision twice per module)."""
    return request.param


@pytest.fixture
def precise_backend(precision):
    """The CPU backend at ``precision``; build the test's config with
    ``precision=precise_backend.precision``."""
    from taichi_swarm.backend import init_backend

    return init_backend("cpu", precision=precision)


def scatter(n: int, side: float, seed: int, dim: int = 2) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0.0, side, (n, dim))


def small_config(**over) -> Config:
    """A config for quick runs: defaults with the given top-level/section overrides."""
    data: dict = {}
    for k, v in over.items():
        if "__" in k:
            sec, key = k.split("__")
            data.setdefault(sec, {})[key] = v
        else:
            data[k] = v
    return config_from_dict(data)


# -- engines on the backend ----------------------------------------------------

def make_sim(x, N0=2, v=None, psi=None, **over):
    """An engine over positions x (rows in UAV-id order), at rest and heading 0 unless given."""
    from taichi_swarm.simulation import Engine, InitialState

    n, dim = np.shape(x)
    if dim == 3:
        over.setdefault("dim", 3)
    cfg = small_config(n=n, N0=N0, **over)
    st = InitialState(np.asarray(x, float), np.zeros((n, dim)) if v is None else v,
                      np.zeros(n) if psi is None else psi)
    return Engine(cfg, st)


def brute_neighbours(x, radius):
    """All-pairs reference of the grid: per UAV the count of others within ``radius``, the
    sum of their (id + 1)^2, and the distance matrix (inf on the diagonal)."""
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    near = d < radius
    ids = (np.arange(x.shape[0]) + 1) ** 2
    return near.sum(1), (near * ids[None]).sum(1), d


def energy_trace(sim, steps: int) -> np.ndarray:
    """The engine's total energy [m^2/s^2] before each of ``steps`` integration steps."""
    E = []
    for _ in range(steps):
        sim.compute_forces(with_metrics=True)
        E.append(sim.metrics()["energy"])
        sim.integrate()
    return np.asarray(E)


def slots(sim, fld):
    """A per-UAV field of the engine in slot order, float64."""
    return fld.to_numpy()[: sim.n].astype(np.float64)


# -- the command line in a child process -------------------------------------------

QUICK = ["--set", "formation.max_steps=60", "--set", "consensus.max_steps=40",
         "--set", "migration.duration=0.4", "--quiet"]
SHORT = ["--set", "formation.max_steps=40", "--set", "consensus.enabled=false",
         "--set", "migration.enabled=false", "--quiet"]
LONG = ["--set", "migration.duration=40", "--set", "output.checkpoint_every=100", "--quiet"]


def cli(*args, cwd=None, env=None):
    """``taichi-swarm ARGS`` in a child process (``env``: variables added to this one's)."""
    return subprocess.run([sys.executable, "-m", "taichi_swarm", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd, timeout=600,
                          env=None if env is None else {**os.environ, **env})


def _default_sigint():
    signal.signal(signal.SIGINT, signal.SIG_DFL)   # as from a terminal (a background shell
                                                    # job would start with SIGINT ignored)


def popen(*args, cwd=None):
    return subprocess.Popen([sys.executable, "-m", "taichi_swarm", *map(str, args)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=cwd,
                            preexec_fn=_default_sigint)


def one_line(p, code=2):
    lines = p.stderr.strip().splitlines()
    assert p.returncode == code, p.stderr
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    return lines[0]


def wait_for_rows(path, rows, proc, timeout=120):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if proc.poll() is not None:
            return False
        if path.is_file() and path.read_bytes().count(b"\n") > rows:
            return True
        time.sleep(0.05)
    return False


def final_arrays(run_dir):
    with np.load(Path(run_dir) / "state_final.npz") as z:
        return {k: z[k].tobytes() for k in ("x", "v", "psi", "id", "step")}


def resume_as_if_interrupted(out):
    """Make a completed run directory look stopped after its last checkpoint (manifest
    status 'interrupted', no final state) and resume it; the run's result."""
    import json

    import taichi_swarm as ts

    man = json.loads((Path(out) / "manifest.json").read_text())
    man["status"] = "interrupted"
    (Path(out) / "manifest.json").write_text(json.dumps(man))
    (Path(out) / "state_final.npz").unlink()
    return ts.resume(out)


def interrupted_run(out, *extra):
    """A paper run under ``out`` stopped by SIGINT after 300 rows (it has a checkpoint)."""
    proc = popen("run", PAPER, "--out", out, *LONG, *extra)
    assert wait_for_rows(out / "metrics.csv", 300, proc)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=120) == 130
