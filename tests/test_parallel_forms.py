"""The parallel forms of the CPU's serial or fused kernel parts (level sweeps, the grid's
box, count and scan, the layer metrics gathered by the force kernels), which the GPU
backends compile: forced on the CPU, they give the same bytes (metrics included);
and the spread loops that share short loops of heavy items evenly among the CPU's
loop pieces (kernels/pieces.py)."""

import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT

STEPS = r"""
import sys
import numpy as np
from taichi_swarm.backend import init_backend
from taichi_swarm.config import config_from_dict
from taichi_swarm.initial import initial_state
from taichi_swarm.simulation import Engine
from taichi_swarm.state import InitialState
init_backend("cpu", 2)
n, N0, far = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
cfg = config_from_dict({"n": n, "N0": N0})
st = initial_state(cfg)
x = st.x.copy()
x[: n // 100] += far
eng = Engine(cfg, InitialState(x, st.v, st.psi, 0))
rows = []
for k in range(40):
    eng.compute_forces(with_metrics=(k % 10 == 0))
    if k % 10 == 0:
        rows.append(eng.metrics())
    eng.integrate()
    eng.heading_step(1 + k % eng.L)
s = eng.state()
from taichi_swarm.kernels.levels import parallel_forms
np.savez(sys.argv[4], x=s.x, v=s.v, psi=s.psi, forms=np.asarray(parallel_forms()),
         rows=np.asarray([repr(sorted(r.items())) for r in rows]))
"""


def run_steps(tmp_path, name, parallel, *args):
    env = {"TAICHI_SWARM_PARALLEL_FORMS": "1"} if parallel else {}
    import os

    out = tmp_path / f"{name}.npz"
    p = subprocess.run([sys.executable, "-c", STEPS, *map(str, args), str(out)],
                       capture_output=True, text=True, cwd=ROOT, timeout=600,
                       env={**os.environ, **env})
    assert p.returncode == 0, p.stderr[-3000:]
    with np.load(out) as z:
        return {k: z[k].tobytes() for k in z.files}


@pytest.mark.slow     # 30 s; the GPU backends' forms, which a CPU run never takes
def test_parallel_forms_give_the_same_bytes(tmp_path):
    # 20000 UAVs: levels above and below PAR_MIN nodes, more than PAR_LEVELS levels, a
    # scan over more than one chunk; 1% far away: a folded grid
    for args in ((20000, 2, 0.0), (20000, 3, 5e4)):
        serial = run_steps(tmp_path, "serial", False, *args)
        parallel = run_steps(tmp_path, "parallel", True, *args)
        assert serial.pop("forms") != parallel.pop("forms")      # the two forms ran
        assert serial == parallel, args


def test_a_spread_loop_does_every_item_once_and_gives_each_cpu_piece_an_even_share(backend):
    """kernels/pieces.py: iteration t of a spread loop over n items does item
    spread_item(t, n) (none if >= n); every item exactly once, and the CPU_PIECE
    iterations of each piece hold n / pieces consecutive items in order, give or take
    one."""
    import taichi as ti

    from taichi_swarm.kernels.pieces import CPU_PIECE, min_pieces, spread_count, spread_item

    item = ti.field(ti.i32, (64 + min_pieces()) * CPU_PIECE)

    @ti.kernel
    def spread(n: ti.i32) -> ti.i32:
        for t in range(spread_count(n)):
            item[t] = spread_item(t, n)
        return spread_count(n)

    for n in (0, 1, 137, 650, 1302, 4095, 4096, 4097, 20000):
        count = spread(n)
        pieces = max(min_pieces(), -(-n // CPU_PIECE))
        assert count == pieces * CPU_PIECE
        got = item.to_numpy()[:count].reshape(pieces, CPU_PIECE)
        assert np.all(got[got >= n] == n)                                # idle: n
        done = got[got < n]
        assert np.array_equal(done, np.arange(n))      # each item once, piece after piece
        per_piece = (got < n).sum(axis=1)
        assert per_piece.max() - per_piece.min() <= 1, (n, per_piece)    # an even share
        runs = [row[row < n] for row in got]                             # in order, each a run
        assert all(np.array_equal(r, np.arange(r[0], r[0] + r.size)) for r in runs if r.size)
