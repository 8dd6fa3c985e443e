"""Nothing lost, even when runs collide; no traceback on any input (one line, exit code)."""

import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import LONG, PAPER, QUICK, SHORT, cli, one_line, popen, wait_for_rows


# -- a run owns its directory ------------------------------------------------

@pytest.mark.slow     # 9 s
def test_two_runs_never_share_a_directory(tmp_path):
    # no --out: two runs started together get their own directories
    procs = [popen("run", PAPER, *SHORT, "--seed", s, cwd=tmp_path) for s in (0, 1)]
    for p in procs:
        p.communicate(timeout=300)
        assert p.returncode == 0
    dirs = sorted((tmp_path / "runs").iterdir())
    assert len(dirs) == 2
    seeds = sorted(json.loads((d / "manifest.json").read_text())["seed"] for d in dirs)
    assert seeds == [0, 1]
    # the same --out: one run, the other refused with one line
    out = tmp_path / "same"
    procs = [popen("run", PAPER, "--out", out, *SHORT, "--seed", s) for s in (0, 1)]
    res = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
    assert sorted(r[0] for r in res) == [0, 2], res
    err = next(e for c, e in res if c == 2)
    assert "--out" in err and len(err.strip().splitlines()) == 1
    rows = (out / "metrics.csv").read_text().splitlines()
    assert len(rows) == len(set(rows))                      # no row written twice


def test_resume_refuses_a_live_run(tmp_path):
    out = tmp_path / "live"
    proc = popen("run", PAPER, "--out", out, *LONG)
    try:
        assert wait_for_rows(out / "metrics.csv", 200, proc)
        p = cli("resume", out)
        line = one_line(p)
        assert "in use" in line and f"pid {proc.pid}" in line
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=120)


# -- sweeps never delete -----------------------------------------------------

SWEEP = """base = "{base}"
threads_per_worker = 1
[set]
"formation.max_steps" = 30
"consensus.enabled" = false
"migration.enabled" = false
"output.log_every" = {every}
[grid]
{grid}
"""


@pytest.mark.slow     # 7 s; a sweep's own rows: test_a_sweep_never_writes_over_another_sweeps_rows
def test_a_second_sweep_never_replaces_the_first(tmp_path):
    sf, out = tmp_path / "s.toml", tmp_path / "sw"
    sf.write_text(SWEEP.format(base=PAPER, every=10, grid="seed = [0, 1]"))
    assert cli("sweep", sf, "--out", out).returncode == 0
    head, *rows = (out / "sweep.csv").read_text().splitlines()
    assert head.split(",").count("seed") == 1 and len(rows) == 2
    seeds = sorted(json.loads((d / "manifest.json").read_text())["seed"]
                   for d in out.iterdir() if d.is_dir())
    assert seeds == [0, 1]                                   # the grid over seed works
    before = {d.name: (d / "metrics.csv").read_bytes() for d in out.iterdir() if d.is_dir()}
    sf.write_text(SWEEP.format(base=PAPER, every=5, grid="seed = [0, 1]"))   # another [set]
    line = one_line(cli("sweep", sf, "--out", out))
    assert "another config" in line
    assert before == {d.name: (d / "metrics.csv").read_bytes() for d in out.iterdir()
                      if d.is_dir()}


def test_sweep_checks_init_files_before_anything_starts(tmp_path):
    np.savez(tmp_path / "bad.npz", x=np.zeros((5, 3)))
    sf = tmp_path / "s.toml"
    sf.write_text(SWEEP.format(base=PAPER, every=10, grid='n = [27, 5]\ninit = ["", "bad.npz"]'))
    line = one_line(cli("sweep", sf, "--out", tmp_path / "sw"))
    assert "init" in line and "shape" in line
    assert not (tmp_path / "sw").exists()


# -- paths are values, never TOML text ---------------------------------------

@pytest.mark.parametrize("name", ["a\\tb.npz", 'quote"d.npz', "sp ace's.npz"])
def test_init_paths_with_odd_characters(tmp_path, name):
    x = np.random.default_rng(1).uniform(0, 25, (27, 2))
    np.savez(tmp_path / name, x=x)
    out = tmp_path / "r"
    p = cli("run", PAPER, "--out", out, "--init", tmp_path / name, *SHORT)
    assert p.returncode == 0, p.stderr
    with np.load(out / "state_initial.npz") as z:
        np.testing.assert_array_equal(z["x"], x.astype(np.float32))   # the run is float32


# -- checkpoints and resume --------------------------------------------------


# -- starts ------------------------------------------------------------------

def test_bad_starts_are_refused(tmp_path):
    x = np.random.default_rng(3).uniform(0, 25, (27, 2))
    x[4] = [5.0, 5.0]
    np.savez(tmp_path / "in_disc.npz", x=x)
    line = one_line(cli("run", PAPER, "--out", tmp_path / "a", "--init", tmp_path / "in_disc.npz",
                        "--set", "obstacles.discs=[[5.0, 5.0, 1.0]]", *SHORT))
    assert "init" in line and "UAV 4" in line and "discs[0]" in line
    line = one_line(cli("run", PAPER, "--out", tmp_path / "b", "--set", "side=1e300", *SHORT))
    assert line.startswith("taichi-swarm: error: side:")
    np.savez(tmp_path / "complex.npz", x=x.astype(complex))
    line = one_line(cli("run", PAPER, "--out", tmp_path / "c", "--init", tmp_path / "complex.npz",
                        *SHORT))
    assert "init" in line and "x must be an array of real numbers" in line
    np.savez(tmp_path / "text.npz", x=np.array([["a", "b"]] * 27))
    line = one_line(cli("run", PAPER, "--out", tmp_path / "d", "--init", tmp_path / "text.npz",
                        *SHORT))
    assert "init" in line and "x must be" in line
    for d in "abcd":
        assert not (tmp_path / d).exists()


# -- disk full ---------------------------------------------------------------


# -- no tracebacks -----------------------------------------------------------

@pytest.mark.parametrize("args,field", [
    (["--set", f"N0={2 ** 63 - 1}"], "N0"),
    (["--set", "migration.enabled=true", "--set", "migration.duration=1e308", "--set",
      "model.dt=1e-6"], "migration.duration"),
    (["--threads", "100000"], "--threads"),
    (["--arch", "gpu"], "--arch gpu"),
    (["--set", "consensus.max_steps=1e12"], "consensus.max_steps"),
])
def test_bounded_inputs_fail_in_one_line(tmp_path, args, field):
    line = one_line(cli("run", PAPER, "--out", tmp_path / "r", *SHORT, *args))
    assert field in line
    assert not (tmp_path / "r").exists()


def test_n_beyond_the_memory_limit(tmp_path):
    import resource

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (2 * 2**30, 2 * 2**30))

    p = subprocess.run([sys.executable, "-m", "taichi_swarm", "run", str(PAPER), "--out",
                        str(tmp_path / "r"), "--set", "n=100000000", *SHORT],
                       capture_output=True, text=True, preexec_fn=limit, timeout=300)
    errors = [ln for ln in p.stderr.strip().splitlines() if "warning:" not in ln]
    assert p.returncode == 2 and len(errors) == 1 and "Traceback" not in p.stderr
    assert "n:" in errors[0] and "GiB" in errors[0]
    # validate: the config is valid (exit 0), with a warning that this machine is too small
    p = subprocess.run([sys.executable, "-m", "taichi_swarm", "validate", str(PAPER), "--set",
                        "n=100000000"], capture_output=True, text=True, preexec_fn=limit,
                       timeout=300)
    assert p.returncode == 0 and "warning: n: 100000000 UAVs need about" in p.stderr
    assert "run would refuse it on this machine" in p.stderr


def test_video_fps_and_damaged_files(tmp_path):
    out = tmp_path / "r"
    assert cli("run", PAPER, "--out", out, *SHORT).returncode == 0
    for fps in ("inf", "nan", "0", "1e-7"):
        assert "--fps" in one_line(cli("video", out, "--fps", fps))
    assert not list(out.glob(".*.tmp.mp4"))
    (out / "manifest.json").write_text('{"status": "interr')
    line = one_line(cli("resume", out))
    assert "manifest.json" in line


@pytest.mark.slow     # 5 s
def test_plot_of_a_run_that_removed_uavs(tmp_path):
    cfgf = tmp_path / "c.toml"
    cfgf.write_text(PAPER.read_text() + "\n[[faults]]\nstep = 20\ncount = 3\n")
    out = tmp_path / "r"
    assert cli("run", cfgf, "--out", out, *QUICK).returncode == 0
    p = cli("plot", out)
    assert p.returncode == 0, p.stderr


@pytest.mark.slow     # 13 s
def test_sigint_at_once_and_to_a_sweep(tmp_path):
    proc = popen("run", PAPER, "--out", tmp_path / "r", *LONG)
    time.sleep(0.6)         # past the interpreter's own start-up (site import), into ours
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "Traceback" not in err, err
    man = tmp_path / "r" / "manifest.json"
    if man.is_file():
        assert json.loads(man.read_text())["status"] in ("interrupted", "failed")
    sf = tmp_path / "s.toml"
    sf.write_text(SWEEP.format(base=PAPER, every=10, grid="seed = [0, 1, 2, 3]").replace(
        '"formation.max_steps" = 30',
        '"formation.max_steps" = 20000\n"formation.min_steps" = 20000'))
    # to the sweep's own process (not the group: the workers hear it from the sweep), also
    # where SIGINT came in ignored (a background job of a script): the running run stops
    # with a checkpoint, no other run starts
    # and to the whole group, as a terminal's Ctrl-C: the worker hears it twice (from the
    # terminal and from the sweep), and still stops once, with a checkpoint
    for k, (ignored, group) in enumerate(((False, False), (True, False), (False, True))):
        out = tmp_path / f"sw{k}"
        proc = subprocess.Popen(
            [sys.executable, "-m", "taichi_swarm", "sweep", str(sf), "--out", str(out),
             "--workers", "1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            start_new_session=group, preexec_fn=lambda ign=ignored: signal.signal(
                signal.SIGINT, signal.SIG_IGN if ign else signal.SIG_DFL))
        assert wait_for_rows(out / "run0000_seed=0" / "metrics.csv", 50, proc)
        if group:
            os.killpg(proc.pid, signal.SIGINT)
        else:
            proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 130 and "Traceback" not in err, err
        assert len(err.strip().splitlines()) == 1, err
        runs = sorted(p.name for p in out.iterdir() if p.is_dir())
        assert runs == ["run0000_seed=0"], runs
        man = json.loads((out / runs[0] / "manifest.json").read_text())
        assert man["status"] == "interrupted", man["status"]
        assert (out / runs[0] / "checkpoint.npz").is_file()


def test_files_follow_the_umask(tmp_path):
    out = tmp_path / "r"
    assert cli("run", PAPER, "--out", out, *QUICK, "--set", "output.checkpoint_every=10",
               "--set", "output.trajectory_every=10").returncode == 0    # (gsd's own: 0640)
    assert (out / "trajectory.gsd").is_file()
    old = os.umask(0o022)
    os.umask(old)
    want = 0o666 & ~old
    for p in out.iterdir():
        if p.is_file():
            assert stat.S_IMODE(p.stat().st_mode) == want, p.name


@pytest.mark.slow     # 7 s
def test_debug_mode_has_no_false_overflow_reports(tmp_path):
    # the grid hash wraps on purpose; debug mode must not report it
    p = cli("run", PAPER, "--out", tmp_path / "r", "--set", "n=300", "--debug", *SHORT)
    assert p.returncode == 0, p.stderr
    assert "overflow" not in (p.stdout + p.stderr).lower()


def test_video_never_overwrites(tmp_path):
    out = tmp_path / "r"
    assert cli("run", PAPER, "--out", out, *SHORT).returncode == 0
    before = (out / "metrics.csv").read_bytes()
    line = one_line(cli("video", out, "--out", out / "metrics.csv"))
    assert "--out" in line and (out / "metrics.csv").read_bytes() == before


def test_odd_inputs_found_by_attacking_the_cli(tmp_path):
    # a seed beyond 32 bits runs; a line break in --set, an empty --out are refused
    assert cli("run", PAPER, "--out", tmp_path / "s", "--seed", 2**40, *SHORT).returncode == 0
    assert "line break" in one_line(cli("validate", PAPER, "--set", "n=27\nseed=5"))
    assert "--out" in one_line(cli("run", PAPER, "--out", "", *SHORT))
    # far from the origin, float32 is coarse: a warning, not a silent error
    x = np.random.default_rng(4).uniform(0, 25, (27, 2)) + 5e6
    np.savez(tmp_path / "far.npz", x=x)
    p = cli("run", PAPER, "--out", tmp_path / "f", "--init", tmp_path / "far.npz", *SHORT)
    assert p.returncode == 0 and "warning: precision" in p.stderr
    # a sweep with a diverging run says so in its exit status
    sf = tmp_path / "s.toml"
    sf.write_text(SWEEP.format(base=PAPER, every=10, grid='"model.dt" = [0.02, 50.0]'))
    p = cli("sweep", sf, "--out", tmp_path / "sw", "--workers", 1)
    assert p.returncode == 3 and "1 diverged" in p.stderr


def test_sweep_paths_are_relative_to_the_sweep_file(tmp_path):
    from taichi_swarm.sweep import load_sweep

    d = tmp_path / "studies"
    d.mkdir()
    (d / "s.toml").write_text(f'base = "{PAPER}"\nout = "results/a"\n[grid]\nN0 = [2]\n')
    assert load_sweep(d / "s.toml").out == d / "results" / "a"
    assert load_sweep(d / "s.toml", "elsewhere").out == Path("elsewhere")   # --out: the cwd's


# -- found by a second attack on the CLI -------------------------------------------

def test_a_lock_that_is_not_a_file_is_refused_and_never_written_through(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me\n")
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / ".lock").symlink_to(victim)
    line = one_line(cli("run", PAPER, "--out", tmp_path / "d", *SHORT))
    assert "not a plain file" in line and ".lock" in line
    assert victim.read_text() == "keep me\n"                     # not truncated to a pid
    os.mkfifo(tmp_path / "fifo")
    (tmp_path / "e").mkdir()
    (tmp_path / "e" / ".lock").symlink_to(tmp_path / "fifo")
    assert "not a plain file" in one_line(cli("run", PAPER, "--out", tmp_path / "e", *SHORT))
    (tmp_path / "h").mkdir()
    os.link(victim, tmp_path / "h" / ".lock")               # a hard link: the same file
    assert "not a plain file" in one_line(cli("run", PAPER, "--out", tmp_path / "h", *SHORT))
    assert victim.read_text() == "keep me\n"


def test_a_sweep_never_writes_over_another_sweeps_rows(tmp_path):
    a, b, out = tmp_path / "a.toml", tmp_path / "b.toml", tmp_path / "sw"
    a.write_text(SWEEP.format(base=PAPER, every=10, grid="N0 = [2]"))
    b.write_text(SWEEP.format(base=PAPER, every=10, grid="N0 = [1]"))
    assert cli("sweep", a, "--out", out).returncode == 0
    rows = (out / "sweep.csv").read_text()
    line = one_line(cli("sweep", b, "--out", out))
    assert "lists 1 runs this sweep does not have" in line and "N0=2" in line
    assert (out / "sweep.csv").read_text() == rows
    assert cli("sweep", a, "--out", out).returncode == 0          # the same sweep resumes
    assert (out / "sweep.csv").read_text() == rows


def test_sweep_bounds_and_entries_it_would_ignore(tmp_path):
    sf = tmp_path / "s.toml"
    sf.write_text(SWEEP.format(base=PAPER, every=10, grid="N0 = [2]")
                  .replace("threads_per_worker = 1", "threads_per_worker = 100000"))
    assert "sweep.threads_per_worker: must be an integer in [1," in one_line(cli("sweep", sf))
    sf.write_text(SWEEP.format(base=PAPER, every=10, grid="N0 = [2]"))
    for args, words in ((["--threads-per-worker", 10 ** 5], "--threads-per-worker: must be in"),
                        (["--workers", 10 ** 5], "--workers: must be in"),
                        (["--address", "tcp://nowhere:1"], "--address: only with")):
        assert words in one_line(cli("sweep", sf, "--out", tmp_path / "o", *args))
        assert not (tmp_path / "o").exists()
    sf.write_text(SWEEP.format(base=PAPER, every=10, grid="N0 = [2]")
                  .replace("[set]\n", "[set]\nseed = 5\n"))
    assert "sweep.set.seed" in one_line(cli("sweep", sf))
    p = cli("run", PAPER, *SHORT, "--threads", 2, env={"TAICHI_SWARM_MAX_THREADS": "abc"})
    assert "TAICHI_SWARM_MAX_THREADS: must be a whole number" in one_line(p)


@pytest.mark.slow     # 12 s
def test_resume_keeps_the_provenance_and_refuses_a_diverged_run(tmp_path):
    out = tmp_path / "int"
    proc = popen("run", PAPER, "--out", out, *LONG)
    assert wait_for_rows(out / "metrics.csv", 300, proc)
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=120)
    before = json.loads((out / "manifest.json").read_text())
    assert before["status"] == "interrupted" and before["overrides"]
    assert cli("resume", out, "--quiet").returncode == 0
    after = json.loads((out / "manifest.json").read_text())
    assert after["status"] == "completed" and after["resumed_at"]
    for key in ("command_line", "config_file", "overrides"):
        assert after[key] == before[key], key
    div = tmp_path / "div"
    p = cli("run", PAPER, "--out", div, "--set", "model.dt=3.0", "--set",
            "output.checkpoint_every=1", "--quiet")
    assert p.returncode == 3 and (div / "checkpoint.npz").exists()
    man = (div / "manifest.json").read_bytes()
    line = one_line(cli("resume", div))
    assert "diverged" in line and "would diverge again" in line
    assert (div / "manifest.json").read_bytes() == man


def test_video_refuses_what_it_cannot_write(tmp_path):
    pytest.importorskip("imageio_ffmpeg")
    run = tmp_path / "r"
    assert cli("run", PAPER, "--out", run, *SHORT, "--set", "output.frame_every=20"
               ).returncode == 0
    assert "not a directory" in one_line(cli("video", tmp_path / "nowhere"))
    assert "--out: must be a file name" in one_line(cli("video", run, "--out", ""))
    assert "cannot be written" in one_line(cli("video", run, "--out", tmp_path / "no" / "v.mp4"))
    assert not (run / "video.mp4").exists()
    first = sorted((run / "frames").iterdir())[0]
    first.write_bytes(first.read_bytes()[:200])           # a damaged frame is named as such
    line = one_line(cli("video", run, "--out", tmp_path / "v.mp4"))
    assert f"frame {first} cannot be read" in line and not (tmp_path / "v.mp4").exists()


@pytest.mark.slow     # 8 s
def test_no_run_or_sweep_inside_a_run_directory(tmp_path):
    done = tmp_path / "done"
    assert cli("run", PAPER, "--out", done, *SHORT).returncode == 0
    before = sorted(p.name for p in done.iterdir())
    assert "inside the run directory" in one_line(cli("run", PAPER, "--out", done / "sub",
                                                      *SHORT))
    assert "inside the run directory" in one_line(cli("run", PAPER, *SHORT, cwd=done))
    sf = tmp_path / "s.toml"
    sf.write_text(SWEEP.format(base=PAPER, every=10, grid="N0 = [2]"))
    assert "sweep.out" in one_line(cli("sweep", sf, "--out", done / "sw"))
    assert sorted(p.name for p in done.iterdir()) == before
    # a path through the run's folder that ends outside it is not inside it
    assert cli("run", PAPER, "--out", done / ".." / "next", *SHORT).returncode == 0
    assert cli("run", PAPER, "--out", "../next2", *SHORT, cwd=done).returncode == 0
    assert (tmp_path / "next2" / "manifest.json").is_file()


def test_path_failures_name_the_option(tmp_path):
    (tmp_path / "runs").write_text("a file where the default run folder goes")
    assert "--out (the default run directories' folder): runs exists and is not a directory" \
        in one_line(cli("run", PAPER, *SHORT, cwd=tmp_path))
    assert one_line(cli("run", PAPER, *SHORT, "--out", tmp_path / "runs" / "x")).startswith(
        "taichi-swarm: error: --out: ")
    sf = tmp_path / "s.toml"
    sf.write_text(SWEEP.format(base=PAPER, every=10, grid="N0 = [2]"))
    assert "sweep.out: " in one_line(cli("sweep", sf, "--out", tmp_path / "runs"))
    (tmp_path / "d.toml").mkdir()
    assert "'" + str(tmp_path / "d.toml") + "' is a directory" in one_line(
        cli("validate", tmp_path / "d.toml"))
    assert "must be false with dim = 2" in one_line(
        cli("validate", PAPER, "--set", "obstacles.floor=true"))


def test_a_folder_that_only_looks_like_a_run_is_not_one(tmp_path):
    (tmp_path / "manifest.json").write_text('{"name": "a web app"}')
    (tmp_path / "config.toml").write_text("[tool]\n")
    assert cli("run", PAPER, *SHORT, "--out", tmp_path / "r").returncode == 0


# -- found by a third attack on the CLI ----------------------------------------------

def _refused(argv, capsys):
    """The CLI's exit status and its one stderr line for ``argv``, in this process."""
    from taichi_swarm.cli import main

    code = main([str(a) for a in argv])
    err = [ln for ln in capsys.readouterr().err.strip().splitlines()
           if "DeprecationWarning" not in ln and "getdefaultlocale" not in ln]  # (Taichi's own)
    assert code == 2 and len(err) == 1, (code, err)
    return err[0]


def test_conflicting_or_empty_options_are_refused(tmp_path, capsys):
    out = tmp_path / "never"
    assert "--seed: also given as --set 'seed=7'" in _refused(
        ["run", PAPER, "--out", out, "--seed", 3, "--set", "seed=7"], capsys)
    assert "--init: also given as --set" in _refused(
        ["run", PAPER, "--out", out, "--init", "a.npz", "--set", 'init="b.npz"'], capsys)
    for empty in ("", " "):
        assert "--init: must name a state file" in _refused(
            ["run", PAPER, "--out", out, "--init", empty], capsys)
    assert not out.exists()


def test_an_init_file_with_arrays_it_does_not_use_is_refused(tmp_path, capsys):
    x = np.random.default_rng(0).uniform(0, 25, (27, 2))
    np.savez(tmp_path / "typo.npz", x=x, vel=x, yaw=x[:, 0])
    np.savez(tmp_path / "frozen.npz", x=x, frozen=np.arange(27) < 3)
    np.savez(tmp_path / "final.npz", x=x, v=x * 0, psi=x[:, 0], step=np.int64(7),
             id=np.arange(27), frozen=np.zeros(27, bool))     # a state_final.npz: used
    line = _refused(["validate", PAPER, "--set", f'init="{tmp_path / "typo.npz"}"'], capsys)
    assert "unknown array(s) vel, yaw" in line
    line = _refused(["validate", PAPER, "--set", f'init="{tmp_path / "frozen.npz"}"'], capsys)
    assert "3 UAVs are marked frozen" in line
    from taichi_swarm.cli import main

    assert main(["validate", str(PAPER), "--set", f'init="{tmp_path / "final.npz"}"']) == 0


@pytest.mark.parametrize("body,field", [
    ("[grid]\nn = [27, 27]\n", "sweep.grid.n: must list each value once"),
    ("seeds = [0, 0]\n", "sweep.seeds: must list each seed once"),
    ("[set]\nn = 50\n[grid]\nn = [27]\n", "sweep.set.n: also a grid key"),
])
def test_a_sweep_of_repeated_points_is_refused(tmp_path, capsys, body, field):
    sf = tmp_path / "s.toml"
    sf.write_text(f'base = "{PAPER}"\n' + body)
    assert field in _refused(["sweep", sf, "--out", tmp_path / "sw"], capsys)
    assert not (tmp_path / "sw").exists()


def test_a_refused_command_writes_nothing_into_a_finished_run(tmp_path, capsys):
    """run --out and resume refuse a completed run without touching it (its lock file
    kept its pid, byte for byte)."""
    out = tmp_path / "r"
    assert cli("run", PAPER, "--out", out, *SHORT).returncode == 0
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    assert "not empty" in _refused(["run", PAPER, "--out", out, *SHORT], capsys)
    assert "already completed" in _refused(["resume", out], capsys)
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before


def test_plot_refuses_a_damaged_metrics_csv(tmp_path, capsys):
    """A short row before the last, or a word in a column of numbers, was dropped or
    read as text; a cut last row (a run stopped while writing it) is still left out."""
    out = tmp_path / "r"
    assert cli("run", PAPER, "--out", out, *SHORT).returncode == 0
    good = (out / "metrics.csv").read_text()
    from taichi_swarm.io import read_csv

    (out / "metrics.csv").write_text(good + "1,2,3")          # cut while being written
    assert len(read_csv(out / "metrics.csv")["step"]) == good.count("\n") - 1
    (out / "metrics.csv").write_text(good + "1,2,3\n" + good.splitlines()[-1] + "\n")
    assert "has 3 fields, the header" in _refused(["plot", out], capsys)
    lines = good.splitlines()
    lines[3] = "x" + lines[3][lines[3].index(","):]
    (out / "metrics.csv").write_text("\n".join(lines) + "\n")
    assert "line 4: step = 'x' is not a number" in _refused(["plot", out], capsys)
