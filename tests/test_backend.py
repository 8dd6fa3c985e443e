"""The backend: the lighter Taichi frontend (errors still say where, debug restores
Taichi's), the faster kernel launch (the same results and errors as Taichi's own),
serial loops on one CPU thread, the threads a run asks for."""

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

    from taichi_swarm.backend import _fast_kernel_call, _short_source_position, init_backend

    ctx = ast_transformer_utils.ASTTransformerContext
    try:
        init_backend("cpu", precision="f32", debug=True)
        assert ctx.get_pos_info is not _short_source_position
        assert not hasattr(kernel_impl.getsourcelines, "cache_info")
        broken, _ = _broken_kernel()        # Taichi's own message: the excerpt, a caret
        with pytest.raises(Exception) as err:
            broken()
        assert "^" in str(err.value)
        assert kernel_impl.Kernel.__call__ is not _fast_kernel_call     # Taichi's launch
    finally:
        init_backend("cpu", precision="f32")             # the suite's backend
    assert ctx.get_pos_info is _short_source_position
    assert hasattr(kernel_impl.getsourcelines, "cache_info")
    assert kernel_impl.Kernel.__call__ is _fast_kernel_call


def _fill_kernel():
    import taichi as ti

    @ti.kernel
    def fill(f: ti.template(), n: ti.i32, a: float, src: ti.types.ndarray(dtype=ti.f32, ndim=1),
             offset: ti.template(), dst: ti.types.ndarray(dtype=ti.f32, ndim=2),
             scale: ti.u32) -> ti.i32:
        """f[i] = a src[i] + offset and dst[i, 1] = scale f[i] for i < n; returns 2 n."""
        for i in range(n):
            f[i] = a * src[i] + offset
            dst[i, 1] = f[i] * scale
        return 2 * n

    return fill


@pytest.fixture
def taichi_calls(monkeypatch):
    """The kernels launched through Taichi's own path (by name) while a test runs."""
    from taichi_swarm import backend as BK

    calls: list[str] = []
    slow = BK._launch_taichi["__call__"]

    def counted(self, *args, **kwargs):
        calls.append(self.func.__name__)
        return slow(self, *args, **kwargs)

    monkeypatch.setitem(BK._launch_taichi, "__call__", counted)
    return calls


def test_a_repeated_launch_takes_its_plan_and_does_what_taichi_does(backend, taichi_calls):
    """A call like an earlier one (the same template objects and values, argument types,
    array dtypes and dimensions; positional or by keyword) skips
    Taichi's own path and does what it does: the same field and array writes, the same
    value returned. Another field or template value, or scalars of other types, go
    through Taichi's path once (it compiles that instance), then take a plan of their own."""
    import numpy as np
    import taichi as ti

    fill = _fill_kernel()
    f, g = ti.field(ti.f32, 8), ti.field(ti.f32, 8)
    src = np.arange(8, dtype=np.float32)
    dst = np.zeros((8, 3), np.float32)
    assert fill(f, 8, 2.0, src, 0, dst, 1) == 16
    assert taichi_calls.count("fill") == 1
    for k in range(3):             # positional, by keyword, both
        src2 = src + k
        assert fill(f, 5, float(k), src2, 0, dst, 1) == 10
        assert fill(f, a=3.0, n=4, src=src2, dst=dst, scale=2, offset=0) == 8
        assert fill(f, 4, 1.5, src2, dst=dst, scale=1, offset=0) == 8
    assert taichi_calls.count("fill") == 1
    assert np.array_equal(f.to_numpy()[:5], np.r_[1.5 * (src + 2)[:4], 2.0 * (src + 2)[4]])
    assert np.array_equal(dst[:5, 1], f.to_numpy()[:5])
    fill(g, 8, 1.0, src, 0, dst, 1)          # another field: its own instance
    fill(f, 8, 1.0, src, 0.5, dst, 1)        # another template value: its own instance
    assert taichi_calls.count("fill") == 3
    assert np.array_equal(g.to_numpy(), src) and np.array_equal(f.to_numpy(), src + 0.5)
    f.fill(0.0)
    g.fill(0.0)
    fill(g, 8, 2.0, src, 0, dst, 1)          # each from its own plan
    fill(f, 8, 3.0, src, 0.5, dst, 3)
    assert taichi_calls.count("fill") == 3
    assert np.array_equal(g.to_numpy(), 2.0 * src)
    assert np.array_equal(f.to_numpy(), 3.0 * src + 0.5)
    assert np.array_equal(dst[:, 1], 3 * (3.0 * src + 0.5))     # the unsigned scale
    fill(f, np.int64(3), np.float32(2.0), src, 0.5, dst, 1)   # numpy scalars: other types
    assert taichi_calls.count("fill") == 4
    assert np.array_equal(f.to_numpy()[:4], np.r_[2.0 * src[:3] + 0.5, 3.0 * src[3] + 0.5])


def test_a_launch_the_plans_do_not_cover_gets_taichis_error(backend, taichi_calls):
    """Arrays of another dtype, not C-contiguous or of other dimensions, a float for an
    int, an unknown keyword, a missing, doubled or extra argument: each goes through Taichi's
    own path and gets its error, although the kernel has a plan."""
    import numpy as np
    import taichi as ti

    fill = _fill_kernel()
    f = ti.field(ti.f32, 8)
    src, dst = np.arange(8, dtype=np.float32), np.zeros((8, 3), np.float32)
    fill(f, 8, 1.0, src, 0, dst, 1)
    fill(f, 8, 1.0, src, 0, dst, 1)
    bad = [((f, 8, 1.0, src.astype(np.float64), 0, dst, 1), {}, ValueError),
           ((f, 4, 1.0, np.arange(16, dtype=np.float32)[::2], 0, dst, 1), {}, ValueError),
           ((f, 8, 1.0, src.reshape(2, 4), 0, dst, 1), {}, ValueError),
           ((f, 2.5, 1.0, src, 0, dst, 1), {}, ti.TaichiRuntimeTypeError),
           ((f, 8, 1.0, src, 0, dst), {"sacle": 1}, ti.TaichiSyntaxError),
           ((f, 8, 1.0, src, 0), {"scale": 1}, ti.TaichiSyntaxError),
           ((f, 8, 1.0, src, 0, dst), {"n": 8, "scale": 1}, ti.TaichiSyntaxError),
           ((f, 8, 1.0, src, 0, dst, 1, 1), {}, ti.TaichiSyntaxError)]
    for args, kwargs, err in bad:
        with pytest.raises(err):
            fill(*args, **kwargs)
    assert taichi_calls.count("fill") == 1 + len(bad)


def test_an_array_of_vectors_keeps_taichis_element_shape_check(backend, taichi_calls):
    """An array argument of vectors: the plan's launch reads it as Taichi's does, and an
    array of another element length still gets Taichi's error."""
    import numpy as np
    import taichi as ti

    @ti.kernel
    def norms(v: ti.types.ndarray(dtype=ti.math.vec3, ndim=1), out: ti.types.ndarray()):
        for i in range(v.shape[0]):
            out[i] = v[i].norm_sqr()

    v = np.arange(12, dtype=np.float32).reshape(4, 3)
    out = np.zeros(4, np.float32)
    norms(v, out)
    norms(v + 1, out)
    assert taichi_calls.count("norms") == 1
    assert np.array_equal(out, ((v + 1) ** 2).sum(1))
    with pytest.raises(ValueError, match="element_shape"):
        norms(np.zeros((4, 4), np.float32), out)


def test_a_plan_is_not_taken_for_another_object_nor_after_a_reset(taichi_calls):
    """A plan is keyed by its template objects' ids: a new object that took a freed
    object's id (forced here by filing the first object's plan under the second's key)
    does not take it, and a backend reset (another precision) discards every plan, also
    of a kernel without template arguments; the kernels then write the new fields."""
    import numpy as np
    import taichi as ti

    from taichi_swarm import backend as BK

    class Holder:
        def __init__(self):
            self.f = ti.field(ti.f32, 4)

    @ti.kernel
    def put(h: ti.template(), a: float):
        for i in range(4):
            h.f[i] = a

    @ti.kernel
    def twice(a: ti.types.ndarray(), b: ti.types.ndarray()):
        for i in range(a.shape[0]):
            b[i] = 2 * a[i]

    try:
        BK.init_backend("cpu", precision="f32")
        h1, h2 = Holder(), Holder()
        put(h1, 1.0)
        put(h1, 2.0)
        spec = put._primal._ts_launch
        (key, plan), = spec.plans.items()
        spec.plans[(id(h2),) + key[1:]] = plan      # as if h2 sat at h1's old address
        put(h2, 3.0)
        assert taichi_calls.count("put") == 2
        assert np.all(h2.f.to_numpy() == 3.0) and np.all(h1.f.to_numpy() == 2.0)
        a, b = np.arange(4.0), np.zeros(4)
        twice(a, b)
        twice(a + 1, b)
        assert taichi_calls.count("twice") == 1
        BK.init_backend("cpu", precision="f64")              # a reset: fields are new
        h3 = Holder()
        put(h3, 4.0)
        put(h3, 5.0)
        assert taichi_calls.count("put") == 3 and np.all(h3.f.to_numpy() == 5.0)
        twice(a + 2, b)                                   # (the same key as before)
        assert taichi_calls.count("twice") == 2 and np.array_equal(b, 2 * (a + 2))
    finally:
        BK.init_backend("cpu", precision="f32")              # the suite's backend


def test_a_run_gives_the_same_bytes_through_taichis_own_launch(backend, taichi_calls,
                                                             monkeypatch):
    """The engine's kernels launched from plans (nearly all of its launches) and through
    Taichi's own path: a run's metrics and final state are the same bytes."""
    import numpy as np

    import taichi_swarm as ts
    from conftest import PAPER
    from taichi_swarm import backend as BK
    from taichi_swarm.backend import faster_kernel_launch

    planned = []
    launch = BK._launch
    monkeypatch.setattr(BK, "_launch", lambda *a: planned.append(1) or launch(*a))
    cfg = ts.load_config(PAPER, ["n=300", "N0=3", "formation.max_steps=60",
                                 "formation.min_steps=60", "output.log_every=5",
                                 "migration.duration=0.4"])
    res = []
    try:
        for on in (True, False):
            faster_kernel_launch(on)
            res.append(ts.run(cfg, out_dir=None))
            if on:
                assert len(planned) > 20 * len(taichi_calls) > 0, (len(planned), taichi_calls)
    finally:
        faster_kernel_launch(True)
    a, b = res
    assert set(a.metrics["phase"]) >= {"formation", "consensus", "migration"}
    assert a.metrics.keys() == b.metrics.keys()
    for c in a.metrics:
        assert np.array_equal(np.asarray(a.metrics[c]), np.asarray(b.metrics[c])), c
    assert np.array_equal(a.final_state.x, b.final_state.x)
    assert np.array_equal(a.final_state.psi, b.final_state.psi)


_LOOP_FORMS = """
import sys
import taichi as ti
from taichi_swarm.backend import serial_cpu_loops
for on in sys.argv[1:]:
    serial_cpu_loops(on == "1")
ti.init(arch=ti.cpu, kernel_profiler=True, offline_cache=False, log_level=ti.ERROR)
x = ti.field(ti.f32, 65536)      # (enough work that the profiler's total is not 0)
@ti.kernel
def k(n: ti.i32):
    for i in range(n):
        x[i] += 1.0
    for i, j in ti.ndrange(4, 4):
        x[i * 4 + j] += 1.0
k(65536)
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
    assert "sum 65552.0" in p.stdout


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


@pytest.mark.parametrize("threads", [1, pytest.param(2, marks=pytest.mark.slow)])   # 2: 6 s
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
