"""Frames, video, progress output and sweeps."""

import csv
import json

import numpy as np
import pytest

import taichi_swarm as ts
from taichi_swarm.sweep import load_sweep, summary_row

from conftest import PAPER, cli, small_config


def five_frames(tmp_path):
    cfg = small_config(formation__max_steps=40, consensus__enabled=False,
                       migration__enabled=False, output__frame_every=10, output__frame_size=320,
                       obstacles__discs=[[12.0, 12.0, 1.5]])
    out = tmp_path / "frames_run"
    assert ts.run(cfg, out).status == "completed"
    return out


def test_five_frames_decode_and_differ(backend, tmp_path):
    import matplotlib.image as mpimg

    out = five_frames(tmp_path)
    frames = sorted((out / "frames").glob("frame_*.png"))
    assert [f.name for f in frames] == [f"frame_{k:08d}.png" for k in (0, 10, 20, 30, 40)]
    imgs = [mpimg.imread(f) for f in frames]
    assert all(i.shape[:2] == (320, 320) for i in imgs)
    for a, b in zip(imgs[:-1], imgs[1:]):
        assert np.abs(a - b).mean() > 1e-4          # the swarm moved between frames
    assert imgs[0][..., :3].std() > 0.01


def test_video_has_every_frame(backend, tmp_path):
    pytest.importorskip("imageio_ffmpeg", reason="the 'video' extra is not installed")
    import imageio.v2 as imageio

    out = five_frames(tmp_path)
    p = cli("video", out, "--fps", 5)
    assert p.returncode == 0, p.stderr
    with imageio.get_reader(out / "video.mp4") as r:
        n = sum(1 for _ in r)
    assert n == 5


def test_video_without_frames_is_a_clear_error(tmp_path):
    out = tmp_path / "run"
    assert cli("run", PAPER, "--out", out, "--set", "formation.max_steps=5", "--set",
               "consensus.enabled=false", "--set", "migration.enabled=false", "--quiet").returncode == 0
    p = cli("video", out)
    assert p.returncode == 2 and "no frames" in p.stderr


def test_no_progress_bar_when_not_a_terminal(tmp_path):
    p = cli("run", PAPER, "--out", tmp_path / "r", "--set", "formation.max_steps=30", "--set",
            "consensus.enabled=false", "--set", "migration.enabled=false")
    assert p.returncode == 0
    assert "step/s" not in p.stderr and "%|" not in p.stderr
    assert "status: completed" in p.stdout


SWEEP = """
base = "{base}"
seeds = [0, 1]
[set]
"formation.max_steps" = 60
"consensus.max_steps" = 30
"migration.duration" = 0.2
"output.log_every" = 10
[grid]
N0 = [2, 3]
"""


def rows_of(path):
    with open(path, newline="") as fh:
        return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in csv.DictReader(fh)]


@pytest.fixture
def sweep_file(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text(SWEEP.format(base=PAPER))
    return p


def test_local_sweep_rows_equal_single_runs_and_resume_skips(tmp_path, sweep_file):
    out = tmp_path / "sweep"
    p = cli("sweep", sweep_file, "--out", out, "--workers", 2, "--threads-per-worker", 1)
    assert p.returncode == 0, p.stderr
    rows = rows_of(out / "sweep.csv")
    assert len(rows) == 4
    assert sorted((r["N0"], r["seed"]) for r in rows) == [("2", "0"), ("2", "1"), ("3", "0"),
                                                          ("3", "1")]
    # a single run of the same config gives the same row
    sw = load_sweep(sweep_file, out)
    name, params, cfg = sw.runs[3]
    single = tmp_path / "single"
    assert cli("run", PAPER, "--out", single, "--quiet", "--set", f"N0={params['N0']}",
               "--seed", params["seed"], "--set", "formation.max_steps=60", "--set",
               "consensus.max_steps=30", "--set", "migration.duration=0.2", "--set",
               "output.log_every=10").returncode == 0
    want = summary_row(json.loads((single / "manifest.json").read_text()))
    got = next(r for r in rows if r["run"] == name)
    for k, v in want.items():
        if k != "wall_time_s":
            assert got[k] == ("" if v is None else str(v)), k
    assert (out / name / "metrics.csv").read_bytes() == (single / "metrics.csv").read_bytes()
    # resume: nothing is run again
    stamps = {d.name: (d / "manifest.json").stat().st_mtime_ns for d in out.iterdir() if d.is_dir()}
    p = cli("sweep", sweep_file, "--out", out)
    assert p.returncode == 0
    assert p.stdout.count("skipped (done)") == 4
    assert stamps == {d.name: (d / "manifest.json").stat().st_mtime_ns
                      for d in out.iterdir() if d.is_dir()}
    assert rows_of(out / "sweep.csv") == rows


@pytest.mark.slow     # 20 s; the local executor's rows: test_local_sweep_rows_equal_single_runs...
@pytest.mark.parametrize("executor,module", [("dask", "distributed"), ("ray", "ray")])
def test_cluster_sweep_gives_the_same_rows(tmp_path, sweep_file, executor, module):
    pytest.importorskip(module, reason=f"the '{executor}' extra is not installed")
    a, b = tmp_path / "local", tmp_path / executor
    assert cli("sweep", sweep_file, "--out", a).returncode == 0
    p = cli("sweep", sweep_file, "--out", b, "--executor", executor, "--workers", 2)
    assert p.returncode == 0, p.stderr
    assert rows_of(a / "sweep.csv") == rows_of(b / "sweep.csv")


def test_bad_sweeps(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(f'base = "{PAPER}"\n[grid]\nN0 = [2, 0]\n')
    p = cli("sweep", bad, "--out", tmp_path / "o")
    assert p.returncode == 2 and "N0" in p.stderr and len(p.stderr.strip().splitlines()) == 1
    bad.write_text(f'base = "{PAPER}"\nseedz = [1]\n')
    p = cli("sweep", bad)
    assert p.returncode == 2 and "sweep.seedz" in p.stderr
    bad.write_text(f'base = "{PAPER}"\n[grid]\nn = []\n')
    p = cli("sweep", bad)
    assert p.returncode == 2 and "sweep.grid.n" in p.stderr


def test_csv_line_writes_what_the_csv_module_writes():
    # the fast join must agree with csv.writer on every kind of cell, quoting included
    import io

    from taichi_swarm.io import csv_line

    rng = np.random.default_rng(5)
    alphabet = ["a", "1", ".", "-", ",", '"', "\n", "\r", " ", "e", "\t", "\0", "\u2028"]
    cases = [[], [""], ["x"], ["", ""], ['"'], [","], ["a,b", "c"], ["1.5", "nan", ""]]
    for _ in range(3000):
        width = int(rng.integers(1, 6))
        cases.append(["".join(rng.choice(alphabet, int(rng.integers(0, 4))))
                      for _ in range(width)])
    for cells in cases:
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow(cells)
        assert csv_line(cells) == buf.getvalue(), cells


def test_write_numbers_formats_floats_and_missing_cells(tmp_path):
    from taichi_swarm.io import CsvLog

    log = CsvLog(tmp_path / "t.csv", ["step", "a", "b", "c"])
    log.write_numbers([3], np.array([0.1, np.nan, -0.0]))
    log.write_numbers([4], np.array([0.1, np.inf, 2.0], np.float32), missing="nan")
    log.write_numbers([5], np.array([np.nan, 1e-300, 7.0]), missing="nan")
    log.close()
    rows = list(csv.reader((tmp_path / "t.csv").open()))
    assert rows[1] == ["3", "0.1", "", "-0.0"]
    assert rows[2] == ["4", repr(float(np.float32(0.1))), "inf", "2.0"]
    assert rows[3] == ["5", "nan", "1e-300", "7.0"]
