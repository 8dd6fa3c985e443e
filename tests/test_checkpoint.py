"""taichi_swarm/checkpoint.py: what a checkpoint holds, load_checkpoint's checks before
anything is touched, and resume continuing bit for bit."""

import json
import shutil
import signal
import subprocess
import sys

import numpy as np
import pytest

import taichi_swarm as ts
from taichi_swarm import simulation as simmod
from taichi_swarm.checkpoint import FILE_NAME, file_digest, load_checkpoint, write_checkpoint
from taichi_swarm.config import config_to_toml, load_config
from taichi_swarm.phases import LoopState

from conftest import (LONG, PAPER, cli, final_arrays, interrupted_run, one_line, popen,
                      resume_as_if_interrupted, small_config, wait_for_rows)


# -- write_checkpoint / load_checkpoint ----------------------------------------------

def test_a_checkpoint_holds_the_state_graph_and_loop(backend, tmp_path):
    from taichi_swarm.initial import initial_state

    cfg = small_config(n=40, seed=5)
    frozen = np.zeros(40, bool)
    frozen[[2, 11, 30]] = True
    eng = simmod.Engine(cfg, initial_state(cfg), ids=np.arange(40), frozen=frozen)
    try:
        eng.step_count = 40                # (the loop state's steps are among those run)
        (tmp_path / "config.toml").write_text(config_to_toml(cfg))
        ls = LoopState(phase="consensus", layer=2, in_phase=9,
                       phase_start={"formation": 0, "consensus": 31}, faults_applied=0)
        path = tmp_path / FILE_NAME
        write_checkpoint(path, eng, ls, file_digest(tmp_path / "config.toml"),
                         {"metrics": 0}, 0, eng.L)
        ck = load_checkpoint(path, cfg)
        st = eng.state()
        for k in ("x", "v", "psi"):
            np.testing.assert_array_equal(ck[k], getattr(st, k))
        assert int(ck["step"]) == st.step
        np.testing.assert_array_equal(ck["id"], np.arange(40))
        assert ck["frozen"].dtype == bool and np.array_equal(ck["frozen"], frozen)
        np.testing.assert_array_equal(ck["order"], eng.topology.order)
        assert len(ck["child_ptr"]) == eng.L
        for a, b in zip(ck["child_ptr"], eng.topology.child_ptr):
            np.testing.assert_array_equal(a, b)
        assert LoopState.from_json(str(ck["loop"])) == ls
    finally:
        eng.release()


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A 20-step run with checkpoints every 10 steps: (run directory, its config)."""
    out = tmp_path_factory.mktemp("ck") / "base"
    cfg = small_config(formation__max_steps=20, consensus__enabled=False,
                       migration__enabled=False, output__checkpoint_every=10,
                       output__log_every=5)
    assert ts.run(cfg, out).status == "completed"
    return out, load_config(out / "config.toml")


def _set(key, value):
    return lambda a: a.update({key: value(a) if callable(value) else value})


def _loop_with(**fields):
    return _set("loop", lambda a: np.asarray(json.dumps({**json.loads(str(a["loop"])), **fields})))


def _loop_without(name):
    return _set("loop", lambda a: np.asarray(json.dumps(
        {k: v for k, v in json.loads(str(a["loop"])).items() if k != name})))


def _log_size(name, size):
    return _set("log_sizes", lambda a: np.asarray(
        json.dumps({**json.loads(str(a["log_sizes"])), name: size})))


def _edit_array(key, edit):
    def f(a):
        a[key] = a[key].copy()
        edit(a[key])
    return f


def _bytes(change):
    change.on_bytes = True
    return change


DAMAGE = {   # name: (change of the arrays (or bytes), words of the one-line message)
    "garbage": (_bytes(lambda b: b"garbage"), "not a readable checkpoint"),
    "truncated": (_bytes(lambda b: b[: len(b) // 2]), "not a readable checkpoint"),
    "pickled_object": (_set("x", np.array([None] * 27, dtype=object)), "not a readable"),
    "missing_loop": (lambda a: a.pop("loop"), "is missing loop"),
    "old_version": (_set("version", np.int64(1)), "checkpoint version 1"),
    "other_n": (_set("n_uavs", np.int64(30)), "n=30"),
    "other_config": (_set("config_sha256", np.asarray("0" * 64)), "another config"),
    "unknown_loop_field": (_loop_with(altitude=3), "damaged"),
    # a loop state with entries missing would resume with their defaults (the settling
    # steps, the steps in the phase), one with steps the run has not reached is invented
    "empty_loop": (_set("loop", np.asarray("{}")), "lacks or adds entries"),
    "loop_without_in_phase": (_loop_without("in_phase"), "lacks or adds entries: in_phase"),
    "loop_without_settled": (_loop_without("settled"), "lacks or adds entries: settled"),
    "negative_settling_step": (_loop_with(settled={"at_rest": -5}), "settling steps"),
    "future_settling_step": (_loop_with(settled={"at_rest": 10 ** 5}), "settling steps"),
    "unknown_criterion": (_loop_with(settled={"at_peace": 3}), "unknown criteria"),
    "stage_beyond_the_layers": (_loop_with(layer=99), "consensus stage 99"),
    "in_phase_beyond_the_step": (_loop_with(in_phase=10 ** 5), "steps in its phase"),
    "faults_never_planned": (_loop_with(faults_applied=2), "faults applied"),
    "text_closest_approach": (_loop_with(min_dist="0.5"), "closest approach"),
    "nan_closest_approach": (_loop_with(min_dist=float("nan")), "closest approach nan"),
    "x_shape": (_set("x", lambda a: a["x"][:, :1]), "inconsistent array shapes"),
    "frozen_shape": (_set("frozen", lambda a: a["frozen"][:5]), "inconsistent array shapes"),
    "nan_psi": (_edit_array("psi", lambda v: v.__setitem__(3, np.nan)), "non-finite"),
    "text_x": (_set("x", lambda a: a["x"].astype(str)), "non-numeric x"),
    "duplicate_id": (_edit_array("id", lambda v: v.__setitem__(1, v[0])), "invalid UAV ids"),
    "id_beyond_n": (_edit_array("id", lambda v: v.__setitem__(0, 27)), "invalid UAV ids"),
    "negative_step": (_set("step", np.int64(-1)), "step -1"),
    "step_beyond_the_run": (_set("step", np.int64(10 ** 6)), "outside this run's"),
    "duplicate_slot": (_edit_array("order", lambda v: v.__setitem__(1, v[0])), "topology"),
    "reversed_levels": (_set("child_ptr_1", lambda a: a["child_ptr_1"][::-1].copy()),
                        "invalid topology"),
    "missing_level": (lambda a: a.pop("child_ptr_2"), "damaged"),
    "log_beyond_the_file": (_log_size("metrics", 10 ** 9), "says metrics.csv had"),
    "log_inside_a_row": (_log_size("metrics", 100), "whole row"),
    "negative_log_size": (_log_size("yaws", -5), "invalid log size"),
}


@pytest.mark.parametrize("case", list(DAMAGE))
def test_load_checkpoint_refuses_a_damaged_file(finished_run, tmp_path, case):
    base, cfg = finished_run
    run = tmp_path / "run"
    shutil.copytree(base, run)
    path = run / FILE_NAME
    change, words = DAMAGE[case]
    if getattr(change, "on_bytes", False):
        path.write_bytes(change(path.read_bytes()))
    else:
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
        change(arrays)
        np.savez(path, **arrays)
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    with pytest.raises(ValueError) as exc:
        load_checkpoint(path, cfg, run)
    msg = str(exc.value)
    assert words in msg and str(path) in msg and "\n" not in msg, msg
    assert before == {p.name: p.read_bytes() for p in run.iterdir()}     # nothing touched
    load_checkpoint(base / FILE_NAME, cfg, base)                        # the original loads


@pytest.mark.parametrize("sig", [signal.SIGINT,
                                 pytest.param(signal.SIGTERM, marks=pytest.mark.slow)])
def test_signal_then_resume_equals_uninterrupted(tmp_path, sig):
    ref = tmp_path / "ref"
    assert cli("run", PAPER, "--out", ref, *LONG).returncode == 0
    out = tmp_path / "int"
    proc = subprocess.Popen([sys.executable, "-m", "taichi_swarm", "run", str(PAPER), "--out",
                             str(out), *LONG], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    assert wait_for_rows(out / "metrics.csv", 700, proc), "run ended before the signal"
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    man = json.loads((out / "manifest.json").read_text())
    assert man["status"] == "interrupted" and "step" in man["message"]
    text = (out / "metrics.csv").read_text()
    assert text.endswith("\n")
    lines = text.splitlines()
    width = len(lines[0].split(","))
    assert all(len(line.split(",")) == width for line in lines)
    assert (out / "checkpoint.npz").is_file() and not (out / "state_final.npz").exists()
    p = cli("resume", out, "--quiet")
    assert p.returncode == 0, p.stderr
    assert (out / "metrics.csv").read_bytes() == (ref / "metrics.csv").read_bytes()
    assert (out / "yaws.csv").read_bytes() == (ref / "yaws.csv").read_bytes()
    assert final_arrays(out) == final_arrays(ref)
    man = json.loads((out / "manifest.json").read_text())
    assert man["status"] == "completed" and len(man["resumed_at"]) == 1


def test_resume_refuses_bad_checkpoints(tmp_path):
    a = tmp_path / "a"
    assert cli("run", PAPER, "--out", a, "--set", "formation.max_steps=50", "--set",
               "consensus.enabled=false", "--set", "migration.enabled=false", "--set",
               "output.checkpoint_every=10", "--quiet").returncode == 0
    p = cli("resume", a)
    assert p.returncode == 2 and "already completed" in p.stderr
    man = json.loads((a / "manifest.json").read_text())
    man["status"] = "interrupted"
    (a / "manifest.json").write_text(json.dumps(man))
    (a / "checkpoint.npz").write_bytes(b"garbage")
    p = cli("resume", a)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1
    assert "not a readable checkpoint" in p.stderr
    b = tmp_path / "b"
    assert cli("run", PAPER, "--out", b, "--set", "n=30", "--set", "formation.max_steps=20",
               "--set", "output.checkpoint_every=10", "--set", "consensus.enabled=false",
               "--set", "migration.enabled=false", "--quiet").returncode == 0
    (a / "checkpoint.npz").write_bytes((b / "checkpoint.npz").read_bytes())
    p = cli("resume", a)
    assert p.returncode == 2 and "n=30" in p.stderr
    p = cli("resume", tmp_path / "nothing")
    assert p.returncode == 2 and "not a run directory" in p.stderr


def test_resume_after_faults_from_a_periodic_checkpoint(backend, tmp_path):
    """Faults before the checkpoint: the restored layer graph continues bit for bit."""
    cfg = small_config(n=81, seed=3, formation__min_steps=700, formation__max_steps=700,
                       consensus__enabled=False, migration__enabled=False,
                       output__checkpoint_every=500,
                       faults=[{"step": 200, "count": 20},
                               {"step": 400, "action": "freeze", "count": 10}])
    out = tmp_path / "run"
    assert ts.run(cfg, out).status == "completed"
    ref_csv = (out / "metrics.csv").read_bytes()
    ref = final_arrays(out)
    res = resume_as_if_interrupted(out)          # as if stopped after its step-500 checkpoint
    assert res.status == "completed" and res.summary["steps"] == 700
    assert (out / "metrics.csv").read_bytes() == ref_csv
    assert final_arrays(out) == ref
    assert json.loads((out / "manifest.json").read_text())["resumed_at"] == [500]


def test_interrupt_checkpoint_is_guarded(backend, tmp_path, monkeypatch):
    orig = simmod.Engine.integrate

    def poisoned(self, v_cruise=0.0):
        orig(self, v_cruise)
        if self.step_count == 23:
            self.fields.swarm.v[2] = [float("inf"), 0.0]
            runner.stop_signal = "SIGINT"            # a signal arrives between two guards

    monkeypatch.setattr(simmod.Engine, "integrate", poisoned)
    from taichi_swarm.runner import Runner

    cfg = small_config(output__guard_every=1000, output__checkpoint_every=10)
    runner = Runner(cfg, tmp_path / "r")
    res = runner.start()
    assert res.status == "diverged" and "SIGINT" in res.message
    with np.load(tmp_path / "r" / "checkpoint.npz") as z:   # the last good one stays
        assert int(z["step"]) == 20 and np.all(np.isfinite(z["v"]))


def _edit_checkpoint(path, **changes):
    with np.load(path) as z:
        d = {k: z[k] for k in z.files}
    d.update(changes)
    np.savez(path, **d)


@pytest.mark.parametrize("edit,word", [
    ({"psi": None}, "psi"), ({"log_sizes": None}, "metrics.csv"), ({"step": 10**9}, "step"),
    ({"id": None}, "ids")])
def test_resume_validates_the_checkpoint_before_touching_files(tmp_path, edit, word):
    out = tmp_path / "r"
    interrupted_run(out)
    ck = out / "checkpoint.npz"
    with np.load(ck) as z:
        d = {k: z[k] for k in z.files}
    key = next(iter(edit))
    if key == "psi":
        value = d["psi"].copy()
        value[0] = np.nan
    elif key == "log_sizes":
        sizes = json.loads(str(d["log_sizes"]))
        sizes["metrics"] += 76519
        value = np.asarray(json.dumps(sizes))
    elif key == "id":
        value = d["id"].copy()
        value[1] = value[0]
    else:
        value = np.int64(edit[key])
    _edit_checkpoint(ck, **{key: value})
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.suffix == ".csv"}
    line = one_line(cli("resume", out))
    assert word in line
    assert before == {p.name: p.read_bytes() for p in out.iterdir() if p.suffix == ".csv"}


def test_resume_refuses_a_log_size_inside_a_row(tmp_path):
    out = tmp_path / "r"
    interrupted_run(out)
    ck = out / "checkpoint.npz"
    with np.load(ck) as z:
        sizes = json.loads(str(z["log_sizes"]))
    sizes["metrics"] -= 3                       # inside the last whole row
    _edit_checkpoint(ck, log_sizes=np.asarray(json.dumps(sizes)))
    assert "whole row" in one_line(cli("resume", out))


def test_resume_needs_no_init_file(tmp_path):
    x = np.random.default_rng(2).uniform(0, 25, (27, 2))
    init = tmp_path / "start.npz"
    np.savez(init, x=x)
    out = tmp_path / "r"
    interrupted_run(out, "--init", init)
    init.unlink()                                            # gone since
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    p = cli("resume", out, "--quiet", cwd=elsewhere)
    assert p.returncode == 0, p.stderr
    assert json.loads((out / "manifest.json").read_text())["status"] == "completed"


@pytest.mark.slow     # 8 s; SIGINT's path in the main pass
def test_sighup_checkpoints_like_sigint(tmp_path):
    out = tmp_path / "r"
    proc = popen("run", PAPER, "--out", out, *LONG)
    assert wait_for_rows(out / "metrics.csv", 300, proc)
    proc.send_signal(signal.SIGHUP)
    assert proc.wait(timeout=120) == 130
    assert json.loads((out / "manifest.json").read_text())["status"] == "interrupted"
    assert cli("resume", out, "--quiet").returncode == 0


@pytest.mark.parametrize("slack", [0.0, 0.25])
def test_resume_with_groups_of_four_in_a_folded_grid_is_exact(backend, tmp_path, slack):
    """N0 = 3 (groups of 3 and 4) and 1% far outliers: a folded grid, whose cell side
    follows the last build and decides which groups take the one-walk path; it is in the
    checkpoint, so the resumed run continues bit for bit (without it, this run differs).
    With a grid_slack the folded grid is not kept, and nothing of it is saved."""
    from taichi_swarm.io import save_state
    from taichi_swarm.state import InitialState

    from conftest import scatter

    n = 1500
    x = scatter(n, 25.0 * np.sqrt(n / 27), 21)
    x[: n // 100] += 5e4
    init = tmp_path / "start.npz"
    save_state(init, InitialState(x, np.zeros_like(x), np.zeros(n), 0))
    cfg = small_config(n=n, N0=3, init=str(init), grid_slack=slack, formation__min_steps=260,
                       formation__max_steps=260, consensus__enabled=False,
                       migration__enabled=False, output__checkpoint_every=150,
                       output__log_every=5)
    out = tmp_path / "run"
    assert ts.run(cfg, out).status == "completed"
    with np.load(out / FILE_NAME) as ck:
        assert "grid_key" not in ck
    ref_csv = (out / "metrics.csv").read_bytes()
    ref = final_arrays(out)
    assert resume_as_if_interrupted(out).status == "completed"
    assert (out / "metrics.csv").read_bytes() == ref_csv
    assert final_arrays(out) == ref


def test_a_state_file_of_a_non_finite_state_is_not_written(backend, tmp_path):
    """A state file is written one array at a time (taichi_swarm.io.save_npz): a NaN in
    the second array (v) still leaves no file and no temporary behind, while a finite
    state gives the arrays np.load reads back."""
    from taichi_swarm.outputs import RunOutputs

    from conftest import make_sim, scatter

    n = 40
    x = scatter(n, 30.0, 3)
    sim = make_sim(x)
    try:
        outs = RunOutputs(tmp_path, sim.cfg)
        outs.save_state("good.npz", sim)
        with np.load(tmp_path / "good.npz") as z:
            assert z.files == ["x", "v", "psi", "step", "id", "frozen"]
            assert np.array_equal(z["x"], sim.state().x) and z["x"].dtype == np.float64
        v = np.zeros((n, 2))
        v[5, 1] = np.nan
        sim.set_state(x, v, np.zeros(n))
        with pytest.raises(FloatingPointError, match="bad.npz"):
            outs.save_state("bad.npz", sim)
        assert sorted(p.name for p in tmp_path.iterdir()) == ["good.npz"]
    finally:
        sim.release()


def test_resume_with_a_kept_grid_is_exact(backend, tmp_path):
    """A grid kept over steps (grid_slack: cells with room, slow UAVs) is in the
    checkpoint, buckets and all, so the resumed run keeps and builds it at the same
    steps and continues bit for bit."""
    cfg = small_config(n=10000, seed=2, grid_slack=0.25, model__dt=0.002,
                       formation__min_steps=250,
                       formation__max_steps=250, consensus__enabled=False,
                       migration__enabled=False, output__checkpoint_every=100,
                       output__log_every=10)
    out = tmp_path / "run"
    assert ts.run(cfg, out).status == "completed"
    with np.load(out / FILE_NAME) as ck:       # a grid kept at the last checkpoint
        assert int(ck["step"]) == 200 and ck["grid_meta"][0] == 1 and ck["grid_fmeta"][2] > 0
    ref_csv = (out / "metrics.csv").read_bytes()
    ref = final_arrays(out)
    res = resume_as_if_interrupted(out)                    # from that checkpoint
    assert res.status == "completed"
    assert (out / "metrics.csv").read_bytes() == ref_csv
    assert final_arrays(out) == ref


def _stopped_at(out, step, *sets):
    """A run of the paper config stopped as by a SIGINT arriving at ``step``."""
    from taichi_swarm.runner import Runner

    r = Runner(load_config(PAPER, list(sets)), out, progress=False)
    r.setup()

    def at(run):
        if run.engine.step_count == step:
            run.stop_signal = "SIGINT"
    r.drive(callback=at)
    assert r.finish().status == "interrupted"


def test_borderline_runs_resume(backend, tmp_path):
    """A run of one UAV (no layer, consensus stage 1) and a run whose manifest names more
    threads than this machine allows (resumed on the most it allows) resume to the end."""
    from taichi_swarm.backend import thread_limit
    from taichi_swarm.runner import resume

    _stopped_at(tmp_path / "one", 100, "n=1")
    assert resume(tmp_path / "one").status == "completed"
    _stopped_at(tmp_path / "big", 60, "formation.max_steps=100", "migration.duration=1")
    man = json.loads((tmp_path / "big" / "manifest.json").read_text())
    man["threads"] = 10 * thread_limit()                  # a larger machine's count
    (tmp_path / "big" / "manifest.json").write_text(json.dumps(man))
    res = resume(tmp_path / "big")
    assert res.status == "completed"
    assert json.loads((tmp_path / "big" / "manifest.json").read_text())["threads"] \
        == thread_limit()
