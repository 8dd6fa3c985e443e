"""The steppable API, trajectories and provenance."""

import dataclasses
import json
import signal
import subprocess
import sys

import numpy as np
import pytest

import taichi_swarm as ts

from conftest import LONG, PAPER, TOL, cli, wait_for_rows


def paper(*sets):
    return ts.load_config(PAPER, ["migration.duration=2", *sets])


def test_public_names():
    for name in ("run", "Simulation", "SwarmState", "load_config", "read_trajectory", "resume"):
        assert name in dir(ts)


def test_stepping_reproduces_run_byte_for_byte(backend, tmp_path):
    cfg = paper()
    ref = ts.run(cfg, tmp_path / "a")
    sim = ts.Simulation(cfg, out_dir=tmp_path / "b")
    assert sim.phase == "formation" and sim.step_count == 0
    row = sim.step(100)
    assert sim.step_count == 100 and row["step"] == 100
    sim.run_phase("formation")
    assert sim.phase == "consensus"
    with pytest.raises(ValueError, match="past 'formation'"):
        sim.run_phase("formation")
    res = sim.run()
    assert res.status == ref.status == "completed"
    for name in ("metrics.csv", "state_final.npz"):
        a, b = (tmp_path / d / name for d in "ab")
        if name.endswith(".csv"):
            assert a.read_bytes() == b.read_bytes()
        else:
            with np.load(a) as za, np.load(b) as zb:
                for k in ("x", "v", "psi", "id", "step"):
                    assert za[k].tobytes() == zb[k].tobytes()
    with pytest.raises(RuntimeError, match="ended"):
        sim.step(1)


def test_state_set_state_metrics_callback(backend):
    cfg = ts.load_config(PAPER, ["n=10000", "consensus.enabled=false", "migration.enabled=false",
                                 "output.log_every=100"])
    with ts.Simulation(cfg) as sim:
        for _ in range(3):
            sim.step(100)
        st = sim.state()
        assert st.x.shape == (10000, 2) and np.array_equal(st.ids, np.arange(10000))
        x = st.x.copy()
        x[7] += [50.0, 0.0]                          # move one UAV 50 m
        sim.set_state(x=x)
        np.testing.assert_allclose(sim.state().x[7], x[7], rtol=TOL[cfg.precision]["positions"])
        row = sim.metrics()
        assert row["step"] == 300 and row["max_speed"] >= 0
        seen = []

        def stop_at_500(s):
            seen.append(s.step_count)
            return s.step_count >= 500

        res = sim.run(callback=stop_at_500, every=50)
    assert seen == [350, 400, 450, 500]
    assert res.status == "stopped" and res.summary["steps"] == 500


def test_two_open_simulations_share_the_backend(backend):
    """A second Simulation while one is open keeps the backend its fields live on (with
    threads=0, whatever its size asks for), so the first runs on unchanged; one that needs
    another backend is refused in one line instead of invalidating the first's fields."""
    from taichi_swarm.backend import current_backend, init_backend

    cfg = paper("formation.max_steps=40", "consensus.enabled=false", "migration.enabled=false")
    alone = ts.Simulation(cfg, threads=1)
    alone.step(30)
    want = alone.state().x
    alone.close()
    first = ts.Simulation(cfg, threads=1)
    first.step(10)
    second = ts.Simulation(paper("n=5000", "formation.max_steps=5"))   # would take every core
    assert current_backend().threads == 1
    second.step(2)
    with pytest.raises(ValueError, match=r"2 open run\(s\) hold fields .*2 threads"):
        ts.Simulation(cfg, threads=2)
    second.close()
    first.step(20)
    assert np.array_equal(first.state().x, want)
    with pytest.raises(ValueError, match="1 open run.*hold fields .*f64"):
        init_backend("cpu", 1, precision="f64")
    first.close()
    assert current_backend().pool.in_use() == 0


def test_a_dropped_or_failed_simulation_holds_no_backend(backend, monkeypatch):
    """Fields held by a Simulation a script dropped without closing it, or by a run whose
    setup failed after its engine was built, do not keep another backend from starting."""
    from taichi_swarm.backend import current_backend
    from taichi_swarm.outputs import RunOutputs

    cfg = paper("formation.max_steps=5", "consensus.enabled=false", "migration.enabled=false")
    sim = ts.Simulation(cfg, threads=1)
    sim.step(2)
    sim = ts.Simulation(cfg, threads=1)          # the first one is unreachable now
    sim.close()
    assert current_backend().pool.in_use() == 0

    def fail(*a, **k):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(RunOutputs, "open", fail)
    with pytest.raises(OSError):
        ts.Simulation(cfg, threads=1)
    monkeypatch.undo()
    assert current_backend().pool.in_use() == 0
    assert ts.run(cfg, threads=2).status == "completed"


def test_init_from_arrays(backend):
    x = np.random.default_rng(0).uniform(0, 25, (27, 2))
    cfg = paper("formation.max_steps=5", "consensus.enabled=false", "migration.enabled=false")
    sim = ts.Simulation(cfg, init={"x": x})
    np.testing.assert_allclose(sim.state().x, x, rtol=TOL[cfg.precision]["positions"])
    sim.close()
    with pytest.raises(ValueError, match="init: x has 5 rows"):
        ts.Simulation(cfg, init={"x": x[:5]})
    # the checks an init file gets: the bound on coordinates, the obstacles, the keys
    with pytest.raises(ValueError, match="init: x has values beyond 1e"):
        ts.Simulation(cfg, init={"x": x + 1e9})
    with pytest.raises(ValueError, match="init: v has values beyond 1e"):
        ts.Simulation(cfg, init={"x": x, "v": np.full_like(x, 1e30)})
    with pytest.raises(ValueError, match=r"unknown array\(s\) vel \(a state holds x, v, psi"):
        ts.Simulation(cfg, init={"x": x, "vel": x})
    disc = cfg.replace(obstacles=dataclasses.replace(cfg.obstacles,
                                                    discs=((x[3, 0], x[3, 1], 0.5),)))
    with pytest.raises(ts.ConfigError, match=r"init: UAV 3 at .* inside obstacles.discs\[0\]"):
        ts.Simulation(disc, init={"x": x})
    with ts.Simulation(disc, init={"x": x + [100.0, 0.0]}) as sim:
        with pytest.raises(ts.ConfigError, match=r"set_state: UAV 3 at .* is inside"):
            sim.set_state(x=x)
        with pytest.raises(ValueError, match="set_state: x has values beyond"):
            sim.set_state(x=x + 1e9)
        with pytest.raises(ValueError, match="set_state: x has 26 rows"):
            sim.set_state(x=x[1:])
        for bad in (True, 2.0, -1):
            with pytest.raises(ValueError, match="step: k must be a whole number"):
                sim.step(bad)
        sim.step(np.int64(2))
        assert sim.step_count == 2
    # UAVs a scatter started inside a disc: a change of v or psi, or a move of others,
    # is not refused for them (only the UAVs a call moves are checked)
    inside = cfg.replace(obstacles=dataclasses.replace(cfg.obstacles,
                                                      discs=((x[3, 0], x[3, 1], 0.5),)))
    with ts.Simulation(inside, init={"x": x + [100.0, 0.0]}) as sim:
        sim._r.engine.set_state(x, np.zeros_like(x), np.zeros(27))  # (UAV 3 in the disc)
        sim.set_state(psi=np.full(27, 0.5))
        moved = sim.state().x
        moved[7] += [1.0, 0.0]
        sim.set_state(x=moved)
    # a run's state file as a dict of its arrays (step, id, frozen: not used)
    final = {"x": x, "v": np.zeros_like(x), "psi": np.zeros(27), "step": np.int64(9),
             "id": np.arange(27), "frozen": np.zeros(27, bool)}
    ts.Simulation(cfg, init=final).close()
    with pytest.raises(ValueError, match="2 UAVs are marked frozen"):
        ts.Simulation(cfg, init={**final, "frozen": np.arange(27) < 2})
    with pytest.raises(ts.ConfigError, match="init"):
        ts.Config(init=x)                            # arrays go to Simulation(init=...)


def test_trajectory_frames_and_last_frame(backend, tmp_path):
    pytest.importorskip("gsd")
    import gsd.hoomd

    out = tmp_path / "r"
    res = ts.run(paper("output.trajectory_every=10"), out)
    steps = res.summary["steps"]
    with gsd.hoomd.open(out / "trajectory.gsd", mode="r") as f:
        assert len(f) == steps // 10 + 1 + (steps % 10 != 0)
        assert f[0].particles.position.shape == (27, 3)
    tr = ts.read_trajectory(out)
    assert tr["step"][0] == 0 and tr["step"][-1] == steps
    assert list(tr["step"][:-1]) == list(range(0, steps, 10))
    with np.load(out / "state_final.npz") as z:
        np.testing.assert_array_equal(tr["x"][-1], z["x"].astype(np.float32))
        np.testing.assert_allclose(tr["psi"][-1], z["psi"], atol=1e-6)
    assert set(np.unique(tr["subgroup"][0])) == set(range(9))


@pytest.mark.slow     # 9 s
def test_trajectory_after_interrupt_and_resume_has_each_step_once(tmp_path):
    pytest.importorskip("gsd")
    out = tmp_path / "r"
    proc = subprocess.Popen([sys.executable, "-m", "taichi_swarm", "run", str(PAPER), "--out",
                             str(out), *LONG, "--set", "output.trajectory_every=10"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert wait_for_rows(out / "metrics.csv", 450, proc)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=120) == 130
    assert cli("resume", out, "--quiet").returncode == 0
    tr = ts.read_trajectory(out)
    steps = list(tr["step"])
    assert steps == sorted(set(steps)) and steps[:-1] == list(range(0, steps[-1], 10))


def test_manifest_provenance(tmp_path):
    out = tmp_path / "r"
    assert cli("run", PAPER, "--out", out, "--set", "formation.max_steps=5", "--set",
               "consensus.enabled=false", "--set", "migration.enabled=false", "--quiet"
               ).returncode == 0
    man = json.loads((out / "manifest.json").read_text())
    assert man["overrides"] == ["formation.max_steps=5", "consensus.enabled=false",
                                "migration.enabled=false"]
    assert "run" in man["command_line"] and len(man["config_sha256"]) == 64
    assert man["config_file"] == str(PAPER)
    assert man["source_revision"] is None or len(man["source_revision"].split("+")[0]) == 40


SIGNAL_SCRIPT = r'''
import json, os, signal, sys
from pathlib import Path
import taichi_swarm as ts

out = Path(sys.argv[2])
cfg = ts.load_config(sys.argv[1], ["formation.max_steps=200", "consensus.enabled=false",
                                   "migration.enabled=false", "output.checkpoint_every=0"])
# closed in the order they were opened: the handlers found before are back
s1, s2 = ts.Simulation(cfg), ts.Simulation(cfg.replace(seed=1))
s1.close(); s2.close()
print("restored", signal.getsignal(signal.SIGINT) is signal.default_int_handler,
      signal.getsignal(signal.SIGTERM) is signal.SIG_DFL)

def kill_at(step, sig):
    return lambda s: os.kill(os.getpid(), sig) if s.step_count == step else None

# one closed while the other runs on: a signal still stops the other one gracefully,
# and then reaches the script
for sig, name in ((signal.SIGINT, "a"), (signal.SIGTERM, "b")):
    s1 = ts.Simulation(cfg)
    s2 = ts.Simulation(cfg.replace(seed=2), out_dir=out / name)
    s2.step(5)
    s1.close()
    try:
        s2.run(callback=kill_at(20, sig))
        print("not raised")
    except KeyboardInterrupt as exc:
        print("KeyboardInterrupt", str(exc).split(":")[0])
    except SystemExit as exc:
        print("SystemExit", exc.code)
    man = json.loads((out / name / "manifest.json").read_text())
    print(man["status"], (out / name / "checkpoint.npz").is_file(), s2.result.interrupted_by)
res = ts.resume(out / "a")
print("resumed", res.status)

def status(name):
    man = json.loads((out / name / "manifest.json").read_text())
    return man["status"], (out / name / "checkpoint.npz").is_file()

# nested: a run stepped from another's callback takes the signal; both stop gracefully
outer = ts.Simulation(cfg, out_dir=out / "outer")
def step_inner(s):
    if s.step_count == 20:
        ts.Simulation(cfg.replace(seed=3), out_dir=out / "inner").run(callback=kill_at(5, signal.SIGINT))
try:
    outer.run(callback=step_inner)
    print("not raised")
except KeyboardInterrupt:
    print("nested", status("outer"), status("inner"))
# a signal between steps: the block's end stops the run and passes the signal on
try:
    with ts.Simulation(cfg, out_dir=out / "between") as sim:
        sim.step(3)
        os.kill(os.getpid(), signal.SIGTERM)
    print("not raised")
except SystemExit as exc:
    print("between", exc.code, status("between"))
# a handler set by someone else while a run is open: the next run takes its signals again
s1 = ts.Simulation(cfg)
signal.signal(signal.SIGINT, signal.default_int_handler)
try:
    ts.Simulation(cfg, out_dir=out / "replaced").run(callback=kill_at(10, signal.SIGINT))
    print("not raised")
except KeyboardInterrupt:
    print("replaced", status("replaced"))
s1.close()
print("handler", signal.getsignal(signal.SIGINT) is signal.default_int_handler)
# two open, a signal between steps: both stop, each passes it on once
a = ts.Simulation(cfg, out_dir=out / "two_a")
b = ts.Simulation(cfg, out_dir=out / "two_b")
a.step(2); b.step(2)
os.kill(os.getpid(), signal.SIGINT)
for sim in (a, b):
    try:
        sim.run()
        print("not raised")
    except KeyboardInterrupt:
        pass
print("two", status("two_a"), status("two_b"), a.close().status)
# a with block whose body raised after a signal: the body's error goes on, nothing later
try:
    with ts.Simulation(cfg, out_dir=out / "body") as sim:
        sim.step(2)
        os.kill(os.getpid(), signal.SIGTERM)
        raise ValueError("the body's own")
except ValueError:
    print("body", status("body"), sim.close().status)
'''


def test_signals_reach_the_run_then_the_script_whatever_order_runs_close(tmp_path):
    """Simulations closed in any order leave the signal handlers as they were; a signal
    stops the run that is stepping (with a checkpoint) and then reaches the script:
    SIGINT as KeyboardInterrupt, SIGTERM as SystemExit(143)."""
    p = subprocess.run([sys.executable, "-c", SIGNAL_SCRIPT, str(PAPER), str(tmp_path)],
                       capture_output=True, text=True, timeout=600,
                       preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert p.returncode == 0, p.stderr
    assert [ln for ln in p.stdout.splitlines() if not ln.startswith("[Taichi]")] == [
        "restored True True",
        "KeyboardInterrupt interrupted", "interrupted True SIGINT",
        "SystemExit 143", "interrupted True SIGTERM",
        "resumed completed",
        "nested ('interrupted', True) ('interrupted', True)",
        "between 143 ('interrupted', True)",
        "replaced ('interrupted', True)",
        "handler True",
        "two ('interrupted', True) ('interrupted', True) interrupted",
        "body ('interrupted', True) interrupted"], p.stdout + p.stderr


def test_reading_the_metrics_between_steps_changes_no_later_step(backend):
    """``sim.metrics()`` between logged steps evaluates the forces once more (it builds a
    neighbour grid); the run's later steps are the same bytes as without it (with a
    remove fault, whose grids come out folded: the build carries its side on)."""
    from taichi_swarm.config import FaultConfig

    cfg = paper("n=200", "formation.max_steps=100", "consensus.enabled=false",
                "migration.enabled=false", "output.log_every=10").replace(
        faults=(FaultConfig(step=50, count=20),))
    a = ts.Simulation(cfg).run()
    b = ts.Simulation(cfg).run(callback=lambda s: s.metrics() and False)
    assert a.status == b.status == "completed"
    for c in a.metrics:
        assert list(map(str, a.metrics[c])) == list(map(str, b.metrics[c])), c
    np.testing.assert_array_equal(a.final_state.v, b.final_state.v)


def test_a_non_finite_state_is_never_written_as_a_trajectory_frame(backend, tmp_path):
    """Frames are due more often than the divergence guard runs: a state that has gone
    non-finite between two guards is reported (diverged), not written."""
    pytest.importorskip("gsd")
    cfg = paper("formation.max_steps=300", "consensus.enabled=false", "migration.enabled=false",
                "output.log_every=100", "output.guard_every=100", "output.trajectory_every=1")
    out = tmp_path / "r"
    sim = ts.Simulation(cfg, out_dir=out)
    sim.step(5)
    st = sim.state()
    v = st.v.copy()
    v[4] = np.nan                                  # (past the API's checks, as a kernel might)
    sim._r.engine.set_state(st.x, v, st.psi)
    sim.step(1)
    res = sim.result
    assert res is not None and res.status == "diverged" and "non-finite" in res.message
    tr = ts.read_trajectory(out)
    assert np.isfinite(tr["x"]).all() and tr["step"][-1] <= 5


@pytest.mark.parametrize("threads", [-1, "2", 2.5, True, 10 ** 6])
def test_the_api_checks_threads_as_the_cli_does(threads):
    with pytest.raises(ValueError, match="^threads: must be"):
        ts.run(paper(), threads=threads)
    with pytest.raises(TypeError, match="^cfg: must be a taichi_swarm.Config"):
        ts.run({"n": 27})


def test_a_resume_after_set_state_continues_the_changed_run(backend, tmp_path):
    """set_state() in a run that writes checkpoints writes one: a run stopped after it
    and resumed ends where the same run without the stop ends."""
    cfg = paper("output.checkpoint_every=20")
    with pytest.raises(ValueError, match="^out_dir: must name a directory"):
        ts.Simulation(cfg, out_dir=" ")
    out = tmp_path / "a"
    sim = ts.Simulation(cfg, out_dir=out)
    sim.step(25)
    x = sim.state().x
    x[7] += [3.0, 0.0]
    sim.set_state(x=x)
    sim.step(12)                                   # past the change, short of a checkpoint
    assert sim.close().status == "stopped"
    resumed = ts.resume(out)
    ref = ts.Simulation(cfg)
    ref.step(25)
    ref.set_state(x=x)
    done = ref.run()
    assert resumed.status == done.status == "completed"
    np.testing.assert_array_equal(resumed.final_state.x, done.final_state.x)


@pytest.mark.slow     # 10 s (the frame writer's kernels)
def test_resume_refuses_a_run_whose_frames_or_trajectory_were_moved_away(backend, tmp_path):
    """Deleted CSVs were refused, deleted frame outputs were started again from the
    checkpoint (the earlier frames silently gone); now both are refused."""
    pytest.importorskip("gsd")
    import shutil

    out = tmp_path / "r"
    sim = ts.Simulation(paper("output.checkpoint_every=20", "output.trajectory_every=5",
                              "output.frame_every=10", "output.frame_size=160"), out_dir=out)
    sim.step(25)
    assert sim.close().status == "stopped"
    (out / "trajectory.gsd").rename(tmp_path / "t.gsd")
    with pytest.raises(ValueError, match="trajectory.gsd is missing"):
        ts.resume(out)
    (tmp_path / "t.gsd").rename(out / "trajectory.gsd")
    shutil.move(out / "frames", tmp_path / "frames")
    with pytest.raises(ValueError, match="frames/ is missing"):
        ts.resume(out)
    shutil.move(tmp_path / "frames", out / "frames")
    assert ts.resume(out).status == "completed"
