"""Smoke tests of the experiment scripts (experiments/*.py): each runs at a tiny size in a
child process, exits 0 and writes what its docstring says (experiments/baselines.py has
its own owner and is not covered here)."""

import csv
import json
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from conftest import ROOT

EXPERIMENTS = ROOT / "experiments"
NOT_HERE: set[str] = set()


def script(name, *args, cwd):
    p = subprocess.run([sys.executable, str(EXPERIMENTS / name), *map(str, args)],
                       capture_output=True, text=True, cwd=cwd, timeout=600)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-4000:]
    return p


def rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def completed(run_dir):
    return json.loads((run_dir / "manifest.json").read_text())["status"] == "completed"


def toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return repr(v)


def check_fault_recovery(tmp_path):
    out = tmp_path / "faults"
    p = script("fault_recovery.py", "--n", 81, "--fractions", 0.1, "--fault-step", 50,
               "--steps", 150, "--out", out, cwd=tmp_path)
    (row,) = rows(out / "fault_recovery.csv")
    assert row["removed"] == "8" and row["left"] == "73" and row["status"] == "completed"
    assert completed(out / "remove10")
    assert "| 8 (10%) | 73 |" in p.stdout


def check_layer_rules(tmp_path):
    out = tmp_path / "lr"
    script("layer_rules.py", "--n", 27, "--seeds", 0, "--variants", "separated", "geometric",
           "--starts", "paper", "--out", out, cwd=tmp_path)
    for v in ("separated", "geometric"):
        assert completed(out / v / "paper" / "n=27" / "seed=0")
    assert {(r["variant"], r["n"]) for r in rows(out / "layer_rules.csv")} == {
        ("separated", "27"), ("geometric", "27")}
    (tmp_path / "lr" / "layer_rules_summary.csv").unlink()
    script("layer_rules.py", "--table-only", "--out", out, cwd=tmp_path)     # from the runs
    assert len(rows(out / "layer_rules_summary.csv")) == 2


def check_scaling(tmp_path):
    out = tmp_path / "sc"
    p = script("scaling.py", "--n", 27, "--seeds", 0, "--max-formation-steps", 100, "--out",
               out, "--markdown", cwd=tmp_path)
    assert completed(out / "N0=2" / "n=27" / "seed=0")
    (row,) = rows(out / "scaling.csv")
    assert row["n"] == "27" and row["N0"] == "2"
    assert rows(out / "scaling_fit.csv") and (out / "scaling.png").stat().st_size > 1000
    assert "| 27 | 1 |" in p.stdout                     # the markdown table


def check_paper_figures(tmp_path):
    out, figs = tmp_path / "paper", tmp_path / "figs"
    p = script("paper_figures.py", "--seeds", 1, "--out", out, "--figures", figs, cwd=tmp_path)
    assert completed(out / "seed0") and completed(out / "formation-seed0")
    for name in ("fig2_distances.png", "fig3_yaw.png", "energy.png", "formation.png"):
        assert (figs / name).stat().st_size > 1000, name
    assert "| 800 |" in p.stdout and "| 0 |" in p.stdout


def check_benchmark(tmp_path):
    out = tmp_path / "bench"
    script("benchmark.py", "--n", 81, "--reps", 2, "--no-reference", "--no-greedy", "--out",
           out, cwd=tmp_path)
    (row,) = rows(out / "benchmark.csv")
    assert row["n"] == "81" and float(row["ms_step"]) > 0
    assert float(row["first_step_cold_s"]) > 0 and float(row["first_step_warm_s"]) > 0
    assert float(row["ms_plain_step"]) > 0 and row["ms_metrics"]     # a logged step apart
    assert row["compiled_while_timed"] == "0"      # (the warm-up compiled every kernel)
    assert (out / "benchmark.png").stat().st_size > 1000


def check_sweep_n0(tmp_path):
    # the script's own sweep (its [set]), on a grid of tiny swarms
    sw = tomllib.loads((EXPERIMENTS / "sweep_n0.toml").read_text())
    lines = [f"base = {toml_value(str(EXPERIMENTS / sw['base']))}", "seeds = [0]",
             "threads_per_worker = 1", "", "[set]"]
    lines += [f"{toml_value(k)} = {toml_value(v)}" for k, v in sw["set"].items()]
    lines += ["", "[grid]", "N0 = [2, 3]", "n = [27]"]
    (tmp_path / "tiny.toml").write_text("\n".join(lines) + "\n")
    out = tmp_path / "sw"
    script("sweep_n0.py", "--sweep", tmp_path / "tiny.toml", "--out", out, "--workers", 1,
           cwd=tmp_path)
    got = rows(out / "sweep.csv")
    assert sorted((r["N0"], r["n"]) for r in got) == [("2", "27"), ("3", "27")]
    assert all(r["status"] == "completed" for r in got)
    assert (out / "sweep_n0.png").stat().st_size > 1000


def check_baselines(tmp_path):
    out = tmp_path / "bl"
    script("baselines.py", "--n", 27, "--controllers", "multilayer_concurrent", "--out", out,
           "--threads", 1, "--markdown", cwd=tmp_path)
    got = rows(out / "baselines.csv")
    assert [(r["controller"], r["n"], r["status"]) for r in got] == [
        ("multilayer_concurrent", "27", "completed")]
    assert int(got[0]["components_end_formation"]) >= 1 and got[0]["comm_max"] == "6"
    assert (out / "baselines.png").stat().st_size > 1000


def check_realism(tmp_path):
    out = tmp_path / "rz"
    script("realism.py", "--n", 27, "--seeds", 0, "--levels", 2, "--conditions", "p_loss",
           "wind", "--controllers", "multilayer", "--out", out, "--threads", 1, "--markdown",
           cwd=tmp_path)
    got = rows(out / "realism.csv")
    assert [(r["condition"], r["level"]) for r in got] == [
        ("p_loss", "0.0"), ("p_loss", "0.98"), ("wind", "0.0"), ("wind", "8.0")]
    ideal, lossy = got[0], got[1]
    assert float(ideal["err_l1_rel"]) < 1e-3 < float(lossy["err_l1_rel"])
    assert float(lossy["info_age"]) > 0.2                      # most broadcasts lost
    off = np.hypot(float(got[3]["drift_across"]), float(got[3]["slowdown_along"]))
    assert off > 1.0 and float(got[2]["drift_across"]) < 1e-3   # the wind pushes it off course
    cfg = tomllib.loads((out / "multilayer_n27_p_loss_0.98_s0" / "config.toml").read_text())
    assert cfg["realism"]["p_loss"] == 0.98 and cfg["n"] == 27
    assert [b["condition"] for b in rows(out / "breaks.csv")] == ["p_loss"]
    assert (out / "realism_p_loss.png").stat().st_size > 1000


def check_run_loop(tmp_path):
    # both loops timed, the runner's run directory kept, a used --out refused
    out = tmp_path / "rl"
    p = script("run_loop.py", "--n", 27, "--steps", 20, "--pairs", 1, "--threads", 1,
               "--out", out, cwd=tmp_path)
    got = rows(out / "run_loop.csv")
    assert [r["mode"] for r in got] == ["runner", "engine"]
    assert all(float(r["ms_step"]) > 0 and r["steps"] == "20" for r in got)
    assert completed(out / "run-0")                    # the runner's run directory
    cfg = tomllib.loads((out / "run-0" / "config.toml").read_text())
    assert cfg["n"] == 27 and cfg["formation"]["max_steps"] == 30
    assert "runner:" in p.stdout and "engine:" in p.stdout
    again = subprocess.run([sys.executable, str(EXPERIMENTS / "run_loop.py"), "--out", str(out)],
                           capture_output=True, text=True)
    assert again.returncode == 2 and "already holds a run_loop.csv" in again.stderr
    assert len(rows(out / "run_loop.csv")) == 2


SMOKE = {"realism.py": check_realism, "fault_recovery.py": check_fault_recovery, "baselines.py": check_baselines, "layer_rules.py": check_layer_rules,
         "scaling.py": check_scaling, "paper_figures.py": check_paper_figures,
         "benchmark.py": check_benchmark, "sweep_n0.py": check_sweep_n0,
         "run_loop.py": check_run_loop}


def test_every_experiment_script_has_a_smoke_test():
    scripts = {p.name for p in EXPERIMENTS.glob("*.py")} - NOT_HERE
    assert scripts == set(SMOKE)


SLOW = {"paper_figures.py",        # about 10-20 s: the whole paper case twice, and plots
        "realism.py", "benchmark.py",                      # 10-13 s each
        "run_loop.py", "scaling.py"}                       # 5 s each


@pytest.mark.parametrize("name", [pytest.param(k, marks=pytest.mark.slow) if k in SLOW else k
                                  for k in sorted(SMOKE)])
def test_experiment_runs_small_and_writes_its_outputs(tmp_path, name):
    SMOKE[name](tmp_path)


def test_benchmark_topology_only_times_the_layer_graph_alone(tmp_path):
    # a layer graph per n and N0, and no step: nothing compiled, no step columns
    out = tmp_path / "topo"
    script("benchmark.py", "--topology-only", "--n", 81, 100, "--N0", 2, 4, "--out", out,
           cwd=tmp_path)
    got = rows(out / "benchmark.csv")
    assert [(r["n"], r["N0"], r["layers"]) for r in got] == [
        ("81", "2", "4"), ("100", "2", "5"), ("81", "4", "3"), ("100", "4", "3")]
    assert all(float(r["topology_s"]) > 0 and float(r["tightness"]) > 0 and not r["ms_step"]
               for r in got)


def test_benchmark_reference_step_runs(tmp_path):
    # the numpy + cKDTree step that the default benchmark compares against (one worker)
    p = subprocess.run([sys.executable, str(EXPERIMENTS / "benchmark.py"), "--worker", "81",
                        "--mode", "reference", "--log-every", "10"],
                       capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert p.returncode == 0, p.stderr[-4000:]
    assert float(json.loads(p.stdout.strip().splitlines()[-1])["ref_ms_step"]) > 0


def load_benchmark():
    import importlib.util

    spec = importlib.util.spec_from_file_location("benchmark_script", EXPERIMENTS / "benchmark.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("args, field", [
    (["--n", "1.5"], "--n"), (["--n", "0"], "--n"), (["--n", "nan"], "--n"),
    (["--n", "inf"], "--n"), (["--n", "2e8"], "--n"), (["--N0", "0"], "--N0"),
    (["--N0", "1025"], "--N0"), (["--arch", "bogus"], "--arch"), (["--threads", "-1"], "--threads"), (["--reps", "0"], "--reps"),
    (["--log-every", "0"], "--log-every"), (["--dense-factor", "inf"], "--dense-factor"),
    (["--dense-warmup", "-1"], "--dense-warmup"), (["--grid-slack", "2"], "--grid-slack")])
def test_benchmark_refuses_bad_values_in_one_line(tmp_path, args, field):
    p = subprocess.run([sys.executable, str(EXPERIMENTS / "benchmark.py"), *args, "--out",
                        str(tmp_path / "b")], capture_output=True, text=True, cwd=tmp_path,
                       timeout=120)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.strip().splitlines()[-1].startswith(f"benchmark.py: error: {field}")
    assert not (tmp_path / "b").exists()                    # nothing measured, nothing made


@pytest.mark.parametrize("where", ["a file", "below a file"])
def test_benchmark_refuses_an_out_it_cannot_write_into(tmp_path, where):
    (tmp_path / "f").write_text("x")
    out = tmp_path / "f" if where == "a file" else tmp_path / "f" / "sub"
    p = subprocess.run([sys.executable, str(EXPERIMENTS / "benchmark.py"), "--topology-only",
                        "--n", "81", "--out", str(out)], capture_output=True, text=True,
                       cwd=tmp_path, timeout=120)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.strip().splitlines()[-1].startswith("benchmark.py: error: --out:")
    assert (tmp_path / "f").read_text() == "x"


def test_benchmark_never_writes_over_a_finished_benchmark(tmp_path):
    out = tmp_path / "b"
    out.mkdir()
    (out / "benchmark.csv").write_text("n,ms_step\n81,1.0\n")
    p = subprocess.run([sys.executable, str(EXPERIMENTS / "benchmark.py"), "--topology-only",
                        "--no-greedy", "--n", "81", "--out", str(out)], capture_output=True,
                       text=True, cwd=tmp_path, timeout=120)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert "already holds a benchmark.csv" in p.stderr
    assert (out / "benchmark.csv").read_text() == "n,ms_step\n81,1.0\n"


def test_benchmark_keeps_the_rows_measured_before_a_worker_fails(tmp_path, monkeypatch, capsys):
    # each row reaches benchmark.csv when it is measured; a failing measurement ends the
    # benchmark with a one-line message and exit status 1, the rows before it kept
    bench = load_benchmark()
    calls = []

    def fake_worker(n, args, cache, mode="engine", N0=2, start="paper", dim=2,
                    first_step_only=False):
        calls.append((n, first_step_only))
        if n == 100:
            raise bench.BenchmarkFailed(f"the {mode} measurement of n={n} failed: MemoryError")
        return {"n": n, "dim": dim, "N0": N0, "start": start, "layers": 4, "ms_step": 1.5,
                "grid_builds": 1.0, "ms_plain_step": 1.0, "ms_metrics": 0.5,
                "uav_steps_per_s": 54000, "topology_s": 0.01, "tightness": 2.7,
                "first_step_s": 0.9 if first_step_only else 0.2, "peak_rss_mb": 100.0,
                "arch": "cpu", "threads": 1,
                "grid_slack": 0.0}

    monkeypatch.setattr(bench, "run_worker", fake_worker)
    out = tmp_path / "b"
    assert bench.main(["--n", "81", "100", "--no-reference", "--out", str(out)]) == 1
    assert calls == [(81, True), (81, False), (100, True)]   # cold, warm, then n = 100 cold
    (row,) = rows(out / "benchmark.csv")
    assert row["n"] == "81" and row["ms_step"] == "1.5"
    assert row["first_step_cold_s"] == "0.9" and row["first_step_warm_s"] == "0.2"
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "n=100 failed: MemoryError" in err[0] and "keeps the 1 row measured" in err[0]


def test_benchmark_times_whole_logging_periods():
    # one in log_every timed steps is logged: a shorter --reps would weigh the metrics more
    timed_steps = load_benchmark().timed_steps
    for reps, log_every, want in ((5, 10, 10), (20, 10, 20), (21, 10, 30), (1, 1, 1),
                                  (7, 3, 9)):
        assert timed_steps(reps, log_every) == want


def test_benchmark_worker_commands_and_failures(monkeypatch):
    # the cold worker is told to stop after the first step (and to skip the greedy
    # grouping); a failed worker's message names the row, its exit status and its last
    # line of stderr
    bench = load_benchmark()
    seen = []

    def fake_run(cmd, **kw):
        seen.append(cmd)
        if "--N0" in cmd and cmd[cmd.index("--N0") + 1] == "3":
            return subprocess.CompletedProcess(cmd, -9, "", "Taichi warming up\n")
        return subprocess.CompletedProcess(cmd, 0, '{"first_step_s": 1.0}\n', "")

    monkeypatch.setattr(bench.subprocess, "run", fake_run)
    args = bench.argparse.Namespace(arch="cpu", threads=1, log_every=10, reps=2,
                                    dense_factor=100.0, dense_warmup=10, grid_slack=0.0,
                                    no_greedy=False, topology_only=False)
    assert bench.run_worker(81, args, "/tmp/c", N0=2, first_step_only=True) == {
        "first_step_s": 1.0}
    assert "--first-step-only" in seen[-1] and "--no-greedy" in seen[-1]
    bench.run_worker(81, args, "/tmp/c", N0=2)
    assert "--first-step-only" not in seen[-1] and "--no-greedy" not in seen[-1]
    with pytest.raises(bench.BenchmarkFailed) as e:
        bench.run_worker(81, args, None, N0=3, start="far")
    assert str(e.value) == ("the engine measurement of n=81, N0=3, far start, 2-D failed "
                            "(killed by signal 9): Taichi warming up")


def test_benchmark_stops_in_one_line_when_its_csv_cannot_be_written(tmp_path, monkeypatch,
                                                                    capsys):
    bench = load_benchmark()
    monkeypatch.setattr(bench, "run_worker", lambda n, *a, **k: {
        "n": n, "dim": 2, "N0": 2, "start": "paper", "layers": 4, "ms_step": 1.5,
        "grid_builds": 1.0, "ms_plain_step": 1.0, "ms_metrics": 0.5,
        "uav_steps_per_s": 54000, "topology_s": 0.01, "tightness": 2.7, "first_step_s": 0.2,
        "peak_rss_mb": 100.0, "arch": "cpu", "threads": 1, "grid_slack": 0.0})
    real, writes = bench.atomic_write_bytes, []

    def full_disk(path, data):
        writes.append(path)
        if len(writes) == 2:
            raise OSError(28, "No space left on device")
        real(path, data)

    monkeypatch.setattr(bench, "atomic_write_bytes", full_disk)
    out = tmp_path / "b"
    assert bench.main(["--n", "81", "100", "--no-reference", "--out", str(out)]) == 1
    (row,) = rows(out / "benchmark.csv")                  # the first row, written before
    assert row["n"] == "81"
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "No space left on device" in err[0]
    assert "keeps the 1 row measured" in err[0]



def test_a_script_names_a_failure_in_one_line(tmp_path):
    """A failure inside an experiment script (here a sweep whose out holds a run of another
    config) is one line named after the script, exit 2 for bad input, no traceback; with
    TAICHI_SWARM_DEBUG=1 the traceback follows."""
    import os

    sweep = tmp_path / "s.toml"
    body = ('base = "{}"\nout = "o"\nseeds = [0]\n[set]\n"formation.max_steps" = {}\n'
            '"consensus.enabled" = false\n"migration.enabled" = false\n[grid]\nN0 = [2]\nn = [27]\n')
    sweep.write_text(body.format((EXPERIMENTS / "paper_n27.toml").as_posix(), 5))
    script("sweep_n0.py", "--sweep", sweep, cwd=tmp_path)
    sweep.write_text(body.format((EXPERIMENTS / "paper_n27.toml").as_posix(), 6))
    for debug in ("", "1"):
        p = subprocess.run([sys.executable, str(EXPERIMENTS / "sweep_n0.py"), "--sweep",
                            str(sweep)], capture_output=True, text=True, cwd=tmp_path,
                           timeout=600, env={**os.environ, "TAICHI_SWARM_DEBUG": debug})
        assert p.returncode == 2
        err = [ln for ln in p.stderr.splitlines() if not ln.startswith("[Taichi]")]
        assert err[-1].startswith("sweep_n0.py: error: sweep: ") and "another config" in err[-1]
        assert ("Traceback" in p.stderr) == (debug == "1")


@pytest.mark.parametrize("script,args,field", [
    ("baselines.py", ["--n", "0"], "--n"), ("baselines.py", ["--threads", "-3"], "--threads"),
    ("baselines.py", ["--budget-s", "nan"], "--budget-s"),
    ("paper_figures.py", ["--seeds", "0"], "--seeds"),
    ("realism.py", ["--levels", "-1"], "--levels"),
    ("scaling.py", ["--log-every", "0"], "--log-every"),
    ("scaling.py", ["--budget-factor", "nan"], "--budget-factor"),
    ("fault_recovery.py", ["--steps", "0"], "--steps"),
    ("layer_rules.py", ["--seeds", "x"], "--seeds"),
    ("run_loop.py", ["--pairs", "0"], "--pairs"),
    ("sweep_n0.py", ["--workers", "-1"], "--workers"),
])
def test_every_script_refuses_a_bad_number_in_one_line(capsys, script, args, field):
    """Found by an attack on the scripts: a zero, negative or NaN count was taken (a
    default run, a ZeroDivisionError, a C++ message); now one line naming the option."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(script[:-3] + "_script", EXPERIMENTS / script)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    with pytest.raises(SystemExit) as exc:
        mod.main(args)
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2 and len(err) == 1 and f"error: {field}: must be" in err[0], err


def test_whole_numbers_are_read_exactly():
    from taichi_swarm.cli import whole_number

    parse = whole_number(0)
    assert parse("12345678901234567") == 12345678901234567          # (not through a float)
    assert parse(str(2 ** 63 - 1)) == 2 ** 63 - 1 and parse("1e6") == 1_000_000
    assert parse("1e18") == 10 ** 18 and parse("1.5e3") == 1500
    for bad in (str(2 ** 63), "1.5", "nan", "-1", "1e30", "x"):
        with pytest.raises(Exception, match="must be a whole number"):
            parse(bad)
