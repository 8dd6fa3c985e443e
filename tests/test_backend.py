"""The backend: the lighter Taichi frontend (errors still say where, debug restores
Taichi's), serial loops on one CPU thread, the threads a run asks for."""

import inspect

import pytest


def _broken_kernel():
    import taichi as ti

    @ti.func
    def uses_an_undefined_name(i: ti.i32) -> ti.i32:
        return i + undefined_in_this_module      # noqa: F821  (the error under test)

    @ti.kernel
    def broken() -> ti.i32:
        return uses_an_undefined_name(1)

    src, first = inspect.getsourcelines(_broken_kernel)
    line = first + next(k for k, t in enumerate(src) if "return i + undefined" in t)
    return broken, line


def test_a_kernel_error_still_names_its_file_line_and_function(backend):
    import taichi as ti

    from taichi_swarm.backend import _short_source_position
    from taichi.lang.ast import ast_transformer_utils

    assert ast_transformer_utils.ASTTransformerContext.get_pos_info is _short_source_position
    broken, line = _broken_kernel()
    with pytest.raises(ti.TaichiCompilationError) as err:
        broken()
    msg = str(err.value)
    assert f'{__file__}", line {line}, in uses_an_undefined_name' in msg
    assert "undefined_in_this_module" in msg


def _twice_kernel():
    import taichi as ti

    @ti.func
    def plus_one(i: ti.i32) -> ti.i32:
        return i + 1

    @ti.kernel
    def twice() -> ti.i32:
        return plus_one(plus_one(1))

    return twice


def test_the_lighter_frontend_reads_a_source_once(backend):
    from taichi.lang import kernel_impl

    before = kernel_impl.getsourcelines.cache_info()
    assert _twice_kernel()() == 3
    after = kernel_impl.getsourcelines.cache_info()
    assert after.misses - before.misses == 2          # the kernel and its ti.func, once each
    assert after.hits - before.hits >= 1               # the ti.func's second call site


def test_debug_mode_restores_taichis_frontend_and_leaving_it_lightens_it_again():
    from taichi.lang import kernel_impl
    from taichi.lang.ast import ast_transformer_utils

    from taichi_swarm.backend import _short_source_position, init_backend

    ctx = ast_transformer_utils.ASTTransformerContext
    try:
        init_backend("cpu", precision="f32", debug=True)
        assert ctx.get_pos_info is not _short_source_position
        assert not hasattr(kernel_impl.getsourcelines, "cache_info")
        broken, _ = _broken_kernel()        # Taichi's own message: the excerpt, a caret
        with pytest.raises(Exception) as err:
            broken()
        assert "^" in str(err.value)
    finally:
        init_backend("cpu", precision="f32")             # the suite's backend
    assert ctx.get_pos_info is _short_source_position
    assert hasattr(kernel_impl.getsourcelines, "cache_info")


_LOOP_FORMS = """
import sys
import taichi as ti
from taichi_swarm.backend import serial_cpu_loops
for on in sys.argv[1:]:
    serial_cpu_loops(on == "1")
ti.init(arch=ti.cpu, kernel_profiler=True, offline_cache=False, log_level=ti.ERROR)
x = ti.field(ti.f32, 64)
@ti.kernel
def k(n: ti.i32):
    for i in range(n):
        x[i] += 1.0
    for i, j in ti.ndrange(4, 4):
        x[i * 4 + j] += 1.0
k(64)
ti.sync()
ti.profiler.print_kernel_profiler_info("count")
print("sum", x.to_numpy().sum())
"""


@pytest.mark.parametrize("switches, serial", [(["1"], True), (["0"], False),
                                              (["1", "0"], False)])
def test_serial_cpu_loops_compiles_range_loops_serially_and_turns_off(tmp_path, switches,
                                                                     serial):
    """With the switch on, a kernel's top-level range and ndrange loops compile to a
    serial task (Taichi's kernel profiler names a task after its kind); off, and
    after on then off, they are two parallel range loops again. The sums are the same."""
    import subprocess
    import sys

    script = tmp_path / "loops.py"          # (Taichi reads a kernel's source from its file)
    script.write_text(_LOOP_FORMS)
    p = subprocess.run([sys.executable, str(script), *switches], capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    tasks = [w for w in p.stdout.split() if w.startswith("k_c")]
    parallel = [t for t in tasks if t.endswith("_range_for")]
    if serial:            # (Taichi merges consecutive serial loops into one task)
        assert tasks and not parallel and all(t.endswith("_serial") for t in tasks), tasks
    else:
        assert len(parallel) == 2, tasks
    assert "sum 80.0" in p.stdout


def test_run_threads_takes_one_thread_for_small_swarms_only_when_not_given(monkeypatch):
    """The automatic choice: one thread up to SERIAL_MAX_UAVS, every core above; a given
    count is kept; a CPU backend of several threads that the process runs is kept for a
    small run (no reset), one of a single thread is not kept for a large one."""
    from taichi_swarm import backend as BK
    from taichi_swarm.backend import SERIAL_MAX_UAVS, Backend, run_threads

    monkeypatch.setattr(BK, "_current", None)
    assert run_threads(0, 27) == 1
    assert run_threads(0, SERIAL_MAX_UAVS) == 1
    assert run_threads(0, SERIAL_MAX_UAVS + 1) == 0          # every core
    assert run_threads(2, 27) == 2 and run_threads(1, 10**6) == 1     # given: kept
    assert run_threads(0, 27, "cuda") == 0
    monkeypatch.setattr(BK, "_current", Backend("cpu", 3, "f32", False))
    assert run_threads(0, 27) == 3 and run_threads(0, 10**6) == 0
    monkeypatch.setattr(BK, "_current", Backend("cpu", 1, "f32", False))
    assert run_threads(0, 27) == 1 and run_threads(0, 10**6) == 0


_ENGINE_TASKS = """
import sys
import taichi as ti
_init = ti.init
def _profiled(*a, **k):
    k["kernel_profiler"] = True
    return _init(*a, **k)
ti.init = _profiled
from taichi_swarm.backend import init_backend
from taichi_swarm.config import load_config
from taichi_swarm.runner import initial_state
from taichi_swarm.simulation import Engine
init_backend("cpu", int(sys.argv[1]))
cfg = load_config(sys.argv[2])
sim = Engine(cfg, initial_state(cfg))
for _ in range(3):
    sim.compute_forces(with_metrics=True)
    sim.metrics()
    sim.integrate()
    sim.heading_step(1)
sim.state()
ti.sync()
ti.profiler.print_kernel_profiler_info("count")
"""


@pytest.mark.parametrize("threads", [1, 2])
def test_the_engines_kernels_run_no_parallel_loop_on_one_thread(tmp_path, threads):
    """Through init_backend: on one thread, no task of a logged step's kernels (forces,
    metrics with the proximity columns, integration, the yaw update, a state read-back)
    is a parallel loop; on two, some are."""
    import subprocess
    import sys

    from conftest import PAPER

    script = tmp_path / "engine.py"
    script.write_text(_ENGINE_TASKS)
    p = subprocess.run([sys.executable, str(script), str(threads), str(PAPER)],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    tasks = [w for w in p.stdout.split() if "_kernel_" in w]
    parallel = [t for t in tasks if t.endswith("_range_for") or t.endswith("_struct_for")]
    assert len(tasks) > 10, p.stdout
    assert bool(parallel) == (threads > 1), parallel


def test_rows_match_to_numpy(backend):
    """kernels.readback.rows: the first n rows of vector and scalar fields as float64,
    the same values as to_numpy; n = 0 gives an empty array; n out of range is refused."""
    import numpy as np
    import taichi as ti

    from taichi_swarm.kernels.readback import rows

    rng = np.random.default_rng(2)
    for dim in (2, 3):
        f = ti.Vector.field(dim, ti.f32, 50)
        f.from_numpy(rng.normal(size=(50, dim)).astype(np.float32))
        got = rows(f, 37)
        assert got.dtype == np.float64 and got.shape == (37, dim)
        assert np.array_equal(got, f.to_numpy()[:37].astype(np.float64))
        assert rows(f, 0).shape == (0, dim)
    s = ti.field(ti.f32, 50)
    s.from_numpy(rng.normal(size=50).astype(np.float32))
    assert np.array_equal(rows(s, 50), s.to_numpy().astype(np.float64))
    with pytest.raises(ValueError, match="rows: n must be in"):
        rows(s, 51)
