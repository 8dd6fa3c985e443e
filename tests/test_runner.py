"""taichi_swarm/runner.py: a run's loop and its result: determinism for any thread count,
the divergence guard, failures named and never lost, the steppable Runner API."""

import errno
import json

import numpy as np

import taichi_swarm as ts
from taichi_swarm import io as tio
from taichi_swarm import simulation as simmod
from taichi_swarm.runner import Runner

from conftest import PAPER, cli, final_arrays, small_config


def test_same_seed_same_bytes_and_threads_do_not_matter(tmp_path):
    args = ["--set", "n=3000", "--set", "formation.max_steps=120", "--set",
            "consensus.max_steps=60", "--set", "migration.duration=0.6", "--set",
            "output.log_every=5", "--seed", "7", "--quiet"]
    outs = []
    for name, threads in (("a", 2), ("b", 2), ("c", 1)):
        p = cli("run", PAPER, "--out", tmp_path / name, "--threads", threads, *args)
        assert p.returncode == 0, p.stderr
        outs.append(tmp_path / name)
    csvs = [(o / "metrics.csv").read_bytes() for o in outs]
    assert csvs[0] == csvs[1] == csvs[2]
    assert final_arrays(outs[0]) == final_arrays(outs[1]) == final_arrays(outs[2])
    assert len(csvs[0].splitlines()) > 30


def test_injected_nan_is_caught_within_guard_interval(backend, tmp_path, monkeypatch):
    orig = simmod.Engine.integrate

    def poisoned(self, v_cruise=0.0):
        orig(self, v_cruise)
        if self.step_count == 37:
            x = self.fields.swarm.x
            x[3] = [float("nan"), 0.0]

    monkeypatch.setattr(simmod.Engine, "integrate", poisoned)
    cfg = small_config(output__log_every=7, output__guard_every=10)
    res = ts.run(cfg, tmp_path / "nan")
    assert res.status == "diverged"
    step = int(res.message.split()[1].rstrip(":"))
    assert 37 <= step <= 47
    body = (tmp_path / "nan" / "metrics.csv").read_text().lower()
    assert "nan" not in body
    assert json.loads((tmp_path / "nan" / "manifest.json").read_text())["status"] == "diverged"


def test_huge_dt_is_caught(backend):
    res = ts.run(small_config(model__dt=50.0, output__log_every=1000, output__guard_every=5,
                              migration__enabled=False))    # (20 s: not one step of 50 s)
    assert res.status == "diverged"
    assert int(res.message.split()[1].rstrip(":")) <= 5


def test_disk_full_ends_as_failed_on_whole_rows(backend, tmp_path, monkeypatch):
    real_open = open
    writes = {"n": 0}

    class FillingDisk:                  # the 26th write to any log writes half of it, then fails
        def __init__(self, fh):
            self.fh = fh

        def write(self, data):
            writes["n"] += 1
            if writes["n"] == 26:
                self.fh.write(data[: len(data) // 2])
                self.fh.flush()
                raise OSError(errno.ENOSPC, "No space left on device")
            return self.fh.write(data)

        def __getattr__(self, name):
            return getattr(self.fh, name)

    def opener(file, mode="r", *args, **kwargs):     # the CSV logs append ("ab")
        fh = real_open(file, mode, *args, **kwargs)
        return FillingDisk(fh) if mode == "ab" else fh

    monkeypatch.setattr(tio, "open", opener, raising=False)
    res = ts.run(small_config(output__log_pairs="no", formation__max_steps=200), tmp_path / "r")
    assert writes["n"] >= 26
    assert res.status == "failed" and "No space left" in res.message
    text = (tmp_path / "r" / "metrics.csv").read_text()
    assert text.endswith("\n") and all(len(r.split(",")) == len(text.split("\n")[0].split(","))
                                       for r in text.strip().split("\n"))
    assert json.loads((tmp_path / "r" / "manifest.json").read_text())["status"] == "failed"


SMALL = dict(formation__max_steps=30, consensus__max_steps=10, migration__duration=0.2,
             output__log_every=5, output__checkpoint_every=10)


def test_setup_drive_finish_in_pieces_equals_start(backend, tmp_path):
    cfg = small_config(**SMALL)
    ref = Runner(cfg, tmp_path / "ref").start()
    assert ref.status == "completed" and ref.summary["steps"] == 50
    r = Runner(cfg, tmp_path / "pieces")
    r.setup()
    assert r.status == "running" and r.engine.step_count == 0
    r.drive(until=lambda: r.engine.step_count >= 12)
    assert r.engine.step_count == 12
    st = r.state_by_id()
    assert np.array_equal(st.ids, np.arange(27)) and st.x.shape == (27, 2)
    assert not st.frozen.any()
    r.engine.compute_forces(with_metrics=True)
    row = r.current_row()
    assert row["step"] == 12 and row["phase"] == "formation" and row["consensus_layer"] == 0
    assert sorted(row) == sorted(r.engine.columns())
    r.drive()
    res = r.finish()
    assert res.status == "completed" and res.summary == ref.summary
    for name in ("metrics.csv", "yaws.csv"):
        assert (tmp_path / "pieces" / name).read_bytes() == (tmp_path / "ref" / name).read_bytes()
    assert final_arrays(tmp_path / "pieces") == final_arrays(tmp_path / "ref")


def test_stop_signal_checkpoints_and_resume_continues(backend, tmp_path):
    cfg = small_config(**SMALL)
    assert ts.run(cfg, tmp_path / "ref").status == "completed"
    out = tmp_path / "r"
    r = Runner(cfg, out)
    r.setup()
    r.drive(until=lambda: r.engine.step_count >= 17)
    r.stop_signal = "SIGTERM"                        # as the signal handler sets it
    r.drive()
    res = r.finish()
    assert res.status == "interrupted" and res.message == "SIGTERM at step 17"
    with np.load(out / "checkpoint.npz") as z:          # written at the stop, not step 10
        assert int(z["step"]) == 17
    assert json.loads((out / "manifest.json").read_text())["status"] == "interrupted"
    assert ts.resume(out).status == "completed"
    assert (out / "metrics.csv").read_bytes() == (tmp_path / "ref" / "metrics.csv").read_bytes()
    assert final_arrays(out) == final_arrays(tmp_path / "ref")
