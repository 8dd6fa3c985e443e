"""The one place that initialises Taichi.

Nothing in the package calls ``ti.init`` at import time; the CLI, the Python
API and the test fixture call :func:`init_backend` once per process.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field
from typing import Any

ARCHES = ("cpu", "gpu", "cuda", "vulkan", "metal", "opengl")
#: Taichi's offline kernel cache (``~/.cache/taichi``, or ``TI_OFFLINE_CACHE_FILE_PATH``) may
#: grow to this size before it drops its least recently used kernels. Under Taichi's
#: default, 100 MB, the kernels of a few sizes, group sizes and dimensions filled it, and
#: the largest (groups of four, about 18 s to compile) were compiled again at every run.
OFFLINE_CACHE_BYTES = 1 << 30
#: Backends (as Taichi names the one it runs on) where Taichi's own control-flow-graph
#: optimisation pass (store-to-load forwarding and dead-store elimination over each
#: kernel's CFG) is switched off. On Taichi's LLVM backends LLVM's own passes run after
#: it; on the CPU the pass took about 60% of a cold compile of the step's kernels at
#: N0 = 2 and 70% at N0 = 3 (Taichi's compile calls from 7.4 to 3.2 s and from 25 to
#: 8.1 s at 10^4 UAVs), and the kernels compiled without it ran as fast (kernel
#: profiler minima at 10^6) and gave the same bytes in every comparison run. CUDA, the
#: other LLVM backend, follows the CPU untimed (no GPU was at hand); the SPIR-V backends
#: keep Taichi's default. The engine uses neither autodiff nor block-local storage, the
#: features known to lean on the pass.
NO_CFG_OPTIMIZATION = ("cpu", "cuda")


@dataclass(frozen=True)
class Backend:
    """What :func:`init_backend` set up, and the pool of fields that live on it
    (:class:`kernels.fields.FieldPool`: fields belong to one ``ti.init``)."""

    arch: str
    threads: int
    precision: str
    debug: bool
    pool: Any = field(default=None, compare=False, repr=False)


_current: Backend | None = None
_frontend_originals: dict[tuple[Any, str], Any] = {}
_probed: dict[str, str | None] = {}
_probed_arch: dict[str, str] = {}      # arch asked for -> the backend Taichi chose

_PROBE = """
import sys, taichi as ti
arch = getattr(ti, sys.argv[1])
ti.init(arch=arch, log_level=ti.ERROR, offline_cache=False)
print(ti.lang.impl.current_cfg().arch.name)
"""


def check_arch(arch: str, timeout: float = 120.0) -> None:
    """ValueError (one line) unless ``arch`` names a backend this machine has.

    A GPU backend is tried first in a short child process: Taichi can crash the
    whole process (a segfault) when a GPU backend is asked for where there is
    no such device, and a child's crash is only a failed probe.
    """
    import subprocess
    import sys

    if arch not in ARCHES:
        raise ValueError(f"--arch: must be one of {', '.join(ARCHES)}, got {arch!r}")
    if arch == "cpu":
        return
    if arch not in _probed:
        try:
            p = subprocess.run([sys.executable, "-c", _PROBE, arch], capture_output=True,
                               text=True, timeout=timeout)
            got = p.stdout.strip().splitlines()[-1] if p.returncode == 0 and p.stdout.strip() \
                else ""
            if p.returncode != 0:
                _probed[arch] = (f"the probe process failed (exit {p.returncode}"
                                 f"{', a crash' if p.returncode < 0 else ''})")
            elif got in ("x64", "arm64", "cpu"):
                _probed[arch] = "Taichi fell back to the CPU"
            else:
                _probed[arch] = None
                _probed_arch[arch] = got
        except subprocess.TimeoutExpired:
            _probed[arch] = f"the probe did not finish in {timeout:g} s"
    if _probed[arch] is not None:
        raise ValueError(f"--arch {arch}: no such device on this machine ({_probed[arch]}); "
                         "use --arch cpu")


#: The Taichi release (major, minor) whose frontend :func:`lighter_taichi_frontend` and
#: :func:`serial_cpu_loops` patch.
FRONTEND_TAICHI = (1, 7)
#: With ``threads`` 0 (the default), a run of at most this many UAVs takes one CPU thread
#: (:func:`run_threads`), whose kernels then run without Taichi's thread pool
#: (:func:`serial_cpu_loops`). Each parallel loop hands its work to the pool's threads
#: and waits for them; on a 2-vCPU virtual machine that hand-over cost 55-110 us per
#: loop, against a few microseconds of work per loop at n = 27. There
#: (``experiments/benchmark.py --threads 2`` and ``1``, docs/performance-history.md) a step
#: took 1.6-1.7 ms on two threads and 0.5-0.7 ms on one at n = 27, 2.3-2.9 and 0.8 ms
#: at 4096, 3.0-3.1 and 1.1-1.7 ms at 10^4, and one thread was at least as fast up to
#: 3 x 10^5. The bound leaves larger swarms to every core on machines with more cores
#: and a pool that starts faster.
SERIAL_MAX_UAVS = 4096


def _short_source_position(self: Any, node: Any) -> str:
    """Where a Taichi statement comes from, as the first line of Taichi's own message."""
    return (f'File "{self.file}", line {node.lineno + self.lineno_offset}, '
            f"in {self.func.func.__name__}:\n")


def lighter_taichi_frontend(on: bool) -> None:
    """Take two costs off the Python half of every kernel compile, or put them back.

    Taichi turns each kernel into its IR in Python on every process start (the offline
    cache is keyed by that IR), and on the way (1) reads and tokenizes the source of a
    ``ti.func`` again at every call site and unrolled iteration (716 times for the step's
    kernels at N0 = 2), and (2) renders a source excerpt with a caret under it for every
    statement, kept for error messages. With ``on``, the source of a function is read once
    per process and a statement keeps only its file, line and function: a warm first step
    and second step at 10^4 UAVs took 1.2 + 0.25 s instead of 1.8 + 0.47 s, and the
    compiled kernels are the same (Taichi's offline-cache key leaves positions out). Off
    (``debug=True``) restores Taichi's own functions. It acts for the whole process, on
    a user's own kernels too. Only the three attributes below are touched, and only on
    the Taichi versions it was written against (``FRONTEND_TAICHI``); on others, nothing.
    """
    import functools

    import taichi as ti
    from taichi.lang import kernel_impl
    from taichi.lang.ast import ast_transformer_utils

    ctx = getattr(ast_transformer_utils, "ASTTransformerContext", None)
    targets = [(kernel_impl, "getsourcelines"), (kernel_impl, "getsourcefile"),
               (ctx, "get_pos_info")]
    if tuple(ti.__version__[:2]) != FRONTEND_TAICHI or ctx is None \
            or not all(hasattr(o, a) for o, a in targets):
        return
    for o, a in targets:
        _frontend_originals.setdefault((o, a), getattr(o, a))
    if not on:
        for (o, a), f in _frontend_originals.items():
            setattr(o, a, f)
        return
    for o, a in targets[:2]:
        setattr(o, a, functools.cache(_frontend_originals[(o, a)]))
    setattr(ctx, "get_pos_info", _short_source_position)


_launch_taichi: dict[str, Any] = {}   # Taichi's own Kernel.__call__ and what the plans call
_TEMPLATE, _FLOAT, _INT, _UINT, _ARRAY = range(5)
_PRIMITIVE_TYPES = (bool, int, float, str, type(None))
_MAX_PLANS = 256       # plans per kernel at most (dead ones are dropped when it is reached)


class _LaunchPlan:
    """How one compiled instance of a kernel is launched: Taichi's key and compiled
    kernel, weak references to the objects its template arguments were, for each other
    argument its slot in the launch context and how it is set, and the program's
    compile config and device capabilities (fixed for a program; a reset program
    makes every plan stale, see :func:`_live`)."""

    __slots__ = ("key", "t_kernel", "refs", "setters", "config", "caps")

    def __init__(self, key: Any, t_kernel: Any, refs: list, setters: list, prog: Any):
        self.key, self.t_kernel, self.refs, self.setters = key, t_kernel, refs, setters
        self.config, self.caps = prog.config(), prog.get_device_caps()


class _LaunchSpec:
    """What a kernel's signature says about each argument, read once per kernel: its
    kind (a template, a float, a signed or unsigned int, or an external array, with the
    number of its element dimensions), names to positions (Taichi 1.7 kernels take no
    defaults), and the plans by key.
    ``None`` from :meth:`of` where an argument is of a kind the fast path leaves to
    Taichi (matrices, structs, argument packs, textures, SoA arrays)."""

    __slots__ = ("kinds", "extra", "index", "plans")

    @staticmethod
    def of(kernel: Any) -> "_LaunchSpec | None":
        from taichi.lang.enums import Layout
        from taichi.lang.matrix import MatrixType
        from taichi.types import ndarray_type, primitive_types, template
        from taichi.lang.util import cook_dtype
        from taichi.types.utils import is_signed

        kinds, extra = [], []
        for a in kernel.arguments:
            anno = a.annotation
            if isinstance(anno, template):
                kinds.append(_TEMPLATE)
                extra.append(0)
            elif id(anno) in primitive_types.real_type_ids:
                kinds.append(_FLOAT)
                extra.append(0)
            elif id(anno) in primitive_types.integer_type_ids:
                kinds.append(_INT if is_signed(cook_dtype(anno)) else _UINT)
                extra.append(0)
            elif isinstance(anno, ndarray_type.NdarrayType) and anno.layout != Layout.SOA:
                el = anno.dtype
                if el is None or id(el) in primitive_types.type_ids:
                    extra.append(0)
                elif isinstance(el, MatrixType):
                    extra.append(el.ndim)
                else:                               # (an array of structs)
                    return None
                kinds.append(_ARRAY)
            else:
                return None
        spec = _LaunchSpec()
        spec.kinds, spec.extra = tuple(kinds), tuple(extra)
        spec.index = {a.name: i for i, a in enumerate(kernel.arguments)}
        spec.plans = {}
        return spec


_EMPTY = object()      # (an argument not given)
_NO_PLAN = object()    # (a key whose calls go through Taichi's path: see _new_plan)


def _launch_key(spec: _LaunchSpec, vals: Any) -> tuple | None:
    """The fast path's key of one call, or None where it leaves the call to Taichi: per
    template argument its value if it is a plain Python value, else the object's id (a
    plan also holds a weak reference, so a new object at a freed object's address never
    takes the old one's plan); per array its dtype, dimensions and element shape (a
    C-contiguous numpy array of fewer than 2^31 elements); per scalar its Python type."""
    ndarray = _launch_taichi["ndarray"]
    key = []
    for kind, el, v in zip(spec.kinds, spec.extra, vals):
        if kind == _TEMPLATE:
            t = type(v)
            key.append((t, v) if t in _PRIMITIVE_TYPES else id(v))
        elif kind == _ARRAY:
            if type(v) is not ndarray or not v.flags.c_contiguous or v.size >= 2**31:
                return None
            key.append((v.dtype, v.ndim, v.shape[-el:] if el else ()))
        else:
            key.append(type(v))
    return tuple(key)


def _new_plan(kernel: Any, spec: _LaunchSpec, vals: Any) -> _LaunchPlan | None:
    """The plan of the call just launched through Taichi's own path with ``vals`` (its
    instance is compiled now), or None where a template argument takes no weak
    reference (its key is then filed as ``_NO_PLAN``: such calls take Taichi's path)."""
    import weakref

    instance_id, _ = kernel.mapper.lookup(tuple(vals))
    key = (kernel.func, instance_id, kernel.autodiff_mode)
    t_kernel = kernel.compiled_kernels.get(key)
    if t_kernel is None:
        return None
    refs, setters, slot = [], [], 0
    for pos, (kind, v) in enumerate(zip(spec.kinds, vals)):
        if kind == _TEMPLATE:
            if type(v) not in _PRIMITIVE_TYPES:
                try:
                    refs.append((pos, weakref.ref(v)))
                except TypeError:
                    return None
            continue
        setters.append((pos, (slot,), kind, spec.extra[pos]))
        slot += 1
    return _LaunchPlan(key, t_kernel, refs, setters, kernel.runtime.prog)


def _fast_kernel_call(self: Any, *args: Any, **kwargs: Any) -> Any:
    """``Kernel.__call__`` with a shorter path for a call like one seen before (see
    :func:`faster_kernel_launch`); any other call goes through Taichi's own."""
    slow = _launch_taichi["__call__"]
    spec = self.__dict__.get("_ts_launch")
    if spec is None:
        spec = _LaunchSpec.of(self) or False
        self._ts_launch = spec
    rt = self.runtime
    if (spec is False or self.autodiff_mode != _launch_taichi["no_autodiff"]
            or rt.fwd_mode_manager or rt.target_tape):
        return slow(self, *args, **kwargs)
    vals = args
    if kwargs or len(args) != len(spec.kinds):
        if len(args) > len(spec.kinds):
            return slow(self, *args, **kwargs)
        vals = list(args) + [_EMPTY] * (len(spec.kinds) - len(args))
        for name, v in kwargs.items():
            i = spec.index.get(name, -1)
            if i < len(args):
                return slow(self, *args, **kwargs)
            vals[i] = v
        if any(v is _EMPTY for v in vals):
            return slow(self, *args, **kwargs)
    key = _launch_key(spec, vals)
    plan = None if key is None else spec.plans.get(key)
    if plan is _NO_PLAN:
        return slow(self, *args, **kwargs)
    if plan is not None and not _live(self, plan, vals):
        plan = None
        del spec.plans[key]
    if plan is None:
        ret = slow(self, *args, **kwargs)
        if key is not None:
            if len(spec.plans) >= _MAX_PLANS:      # (objects passed once: keep it bounded)
                spec.plans = {k: q for k, q in spec.plans.items()
                              if q is not _NO_PLAN and _live(self, q, None)}
            if len(spec.plans) < _MAX_PLANS:
                spec.plans[key] = _new_plan(self, spec, vals) or _NO_PLAN
        return ret
    return _launch(self, plan, vals)


def _live(kernel: Any, plan: _LaunchPlan, vals: Any) -> bool:
    """Whether a plan still holds: its compiled kernel is the kernel's (not after a
    reset), and its template objects are alive and, given ``vals``, the ones passed (not
    a new object at a freed object's address)."""
    if plan.t_kernel is not kernel.compiled_kernels.get(plan.key):
        return False
    for p, r in plan.refs:
        o = r()
        if o is None or (vals is not None and o is not vals[p]):
            return False
    return True


def _launch(kernel: Any, plan: _LaunchPlan, vals: Any) -> Any:
    """What Taichi's ``Kernel.launch_kernel`` does for the arguments a plan covers."""
    rt = kernel.runtime
    if (rt.global_vars or rt.matrix_fields or not rt.materialized
            or not _launch_taichi["impl"]._root_fb.empty
            or len(rt.unfinalized_fields_builder) > 1):
        rt.materialize()    # fields or builders since the last launch: Taichi's checks
    ctx = plan.t_kernel.make_launch_context()
    for pos, slot, kind, extra in plan.setters:
        v = vals[pos]
        if kind == _FLOAT:
            ctx.set_arg_float(slot, float(v))
        elif kind == _INT:
            ctx.set_arg_int(slot, int(v))
        elif kind == _UINT:
            ctx.set_arg_uint(slot, int(v))
        else:
            shape = v.shape[:-extra] if extra else v.shape
            ctx.set_arg_external_array_with_shape(slot, v.ctypes.data, v.nbytes, shape, 0)
    prog = rt.prog
    try:
        prog.launch_kernel(prog.compile_kernel(plan.config, plan.caps, plan.t_kernel), ctx)
    except Exception as e:            # as Taichi's own path reports it
        from taichi.lang.exception import handle_exception_from_cpp

        e = handle_exception_from_cpp(e)
        if rt.print_full_traceback:
            raise e
        raise e from None
    ret_dt = kernel.return_type
    ret = None
    if ret_dt is not None or kernel.has_print:
        _launch_taichi["sync"]()
    if ret_dt is not None:
        ret = [kernel.construct_kernel_ret(ctx, t, (i,)) for i, t in enumerate(ret_dt)]
        ret = ret[0] if len(ret_dt) == 1 else ret
    if _launch_taichi["pybuf"]:     # a wrapped stdout: kernel prints go to Python's
        print(_launch_taichi["pop_print"](), end="")
    return ret


def faster_kernel_launch(on: bool) -> None:
    """Take most of Taichi's Python work off every kernel launch, or put it back.

    On every launch, compiled or not, Taichi 1.7 works out in Python the call's template
    instance from every argument, checks for new fields and sets each argument through a
    chain of type tests: a launch of a one-loop kernel took 49-61 us on a 2-vCPU
    machine, 15-17 us from a plan (docs/performance-history.md). A step launches 8-16
    kernels, so for small swarms that was a large part of a step. With ``on``, a
    kernel's first call with given template arguments (the same objects, or the same
    plain values), scalar types and array dtypes, dimensions and element shapes goes
    through Taichi's own path, which compiles it; later calls like it set their arguments
    from a plan made then and launch the same compiled kernel. Any other call goes
    through Taichi's own path, errors included: keywords Taichi would refuse, other
    types, arrays that are not C-contiguous numpy arrays or hold 2^31 elements or more,
    template objects that take no weak reference, autodiff, a tape or forward mode, and
    kernels with matrix, struct or argument-pack arguments. Off (``debug=True``)
    restores Taichi's path. It acts for the whole process, on a user's own kernels too,
    and only on the Taichi versions it was written against (``FRONTEND_TAICHI``). Where
    Python's stdout is wrapped (Jupyter, pytest's capture), a launch hands on what the
    kernel printed, as Taichi's does."""
    import numpy as np
    import taichi as ti
    from taichi._lib import core
    from taichi.lang import impl, kernel_impl, runtime_ops, shell
    from taichi.lang.enums import AutodiffMode

    kernel = getattr(kernel_impl, "Kernel", None)
    if tuple(ti.__version__[:2]) != FRONTEND_TAICHI or kernel is None \
            or not hasattr(core, "pop_python_print_buffer") \
            or not all(hasattr(kernel, a) for a in ("__call__", "launch_kernel", "ensure_compiled",
                                                     "construct_kernel_ret")):
        return
    orig = _launch_taichi.setdefault("__call__", kernel.__call__)
    _launch_taichi["pybuf"] = bool(getattr(shell, "pybuf_enabled", False))
    _launch_taichi["pop_print"] = core.pop_python_print_buffer
    _launch_taichi.update(impl=impl, ndarray=np.ndarray, sync=runtime_ops.sync,
                             no_autodiff=AutodiffMode.NONE)
    kernel.__call__ = _fast_kernel_call if on else orig


_serial_originals: dict[str, Any] = {}
_SERIAL_BUILDERS = ("build_range_for", "build_ndrange_for", "build_grouped_ndrange_for")


def serial_cpu_loops(on: bool) -> None:
    """Compile every range loop of the kernels compiled from now on as a serial loop
    (``on``), or restore Taichi's own choice (a range loop at a kernel's top level runs in
    parallel). :func:`init_backend` turns it on exactly for a CPU backend of one thread
    (in debug mode too): there Taichi still hands every parallel loop to its thread pool
    and waits for the pool's one thread, at the cost of two thread wake-ups per loop
    (``SERIAL_MAX_UAVS``); a serial loop runs in the calling thread. The loops do the same work in the same
    order as on one pool thread, so the results are the same bytes (the runs of
    ``tests/test_runner.py`` compare one thread with two). Loops over a field's cells
    (``for i in f``) keep Taichi's choice: it cannot serialise them. Taichi's offline
    cache keys kernels by the thread count too, so the two forms never mix. Like
    :func:`lighter_taichi_frontend`, it acts on the whole process and only on the Taichi
    versions it was written against. (The directive is given before Taichi builds the
    loop's bounds: a bound that called a function with a range loop of its own would
    hand the directive to that loop; no kernel's bound does, and
    ``tests/test_backend.py`` checks the engine's kernels on one thread.)"""
    import taichi as ti
    from taichi.lang.ast.ast_transformer import ASTTransformer

    if tuple(ti.__version__[:2]) != FRONTEND_TAICHI \
            or not all(hasattr(ASTTransformer, b) for b in _SERIAL_BUILDERS):
        return
    for b in _SERIAL_BUILDERS:
        orig = _serial_originals.setdefault(b, getattr(ASTTransformer, b))
        if on:
            def build(ctx: Any, node: Any, _orig: Any = orig) -> Any:
                ti.loop_config(serialize=True)       # applies to the loop built next
                return _orig(ctx, node)
            setattr(ASTTransformer, b, staticmethod(build))
        else:
            setattr(ASTTransformer, b, staticmethod(orig))


#: CPU threads above this many per core are refused (the system may not create them);
#: the environment variable TAICHI_SWARM_MAX_THREADS sets the bound instead
THREADS_PER_CORE = 8
MAX_THREADS_ENV = "TAICHI_SWARM_MAX_THREADS"
THREAD_LIMIT_NOTE = f"{MAX_THREADS_ENV} raises the bound"


def checked_threads(threads: Any, name: str = "threads", low: int = 0,
                    none_ok: bool = False) -> int | None:
    """``threads`` as an int if it is a whole number in [low, :func:`thread_limit`]
    (0 = automatic where ``low`` is 0; None where ``none_ok``); else ValueError, one
    line, naming ``name``. Numpy integers are whole numbers; bools, floats and strings
    are not."""
    import numbers

    if threads is None and none_ok:
        return None
    if isinstance(threads, bool) or not isinstance(threads, numbers.Integral):
        raise ValueError(f"{name}: must be a whole number >= {low}, got {threads!r}")
    threads, limit = int(threads), thread_limit()
    if not low <= threads <= limit:
        auto = "0 = automatic; " if low == 0 else ""
        raise ValueError(f"{name}: must be in [{low}, {limit}] ({auto}{THREAD_LIMIT_NOTE}), "
                         f"got {threads}")
    return threads


def thread_limit() -> int:
    """The most CPU threads a run (or a sweep's worker) may ask for: THREADS_PER_CORE per
    core, or TAICHI_SWARM_MAX_THREADS where set (a whole number >= 1; ValueError, one
    line, otherwise)."""
    text = os.environ.get(MAX_THREADS_ENV, "").strip()
    if not text:
        return THREADS_PER_CORE * (os.cpu_count() or 1)
    try:
        limit = int(text)
    except ValueError:
        limit = 0
    if limit < 1:
        raise ValueError(f"{MAX_THREADS_ENV}: must be a whole number >= 1, got {text!r}")
    return limit


def run_threads(threads: int, n: int, arch: str = "cpu") -> int:
    """The CPU threads a run of ``n`` UAVs asks :func:`init_backend` for: ``threads``
    where given (>= 1); else (0) every core (0) for more than ``SERIAL_MAX_UAVS`` UAVs, and
    for at most that many 1 on the CPU, unless this process already runs a CPU backend
    of several threads, which is kept (a small run does not reset the backend, and
    the fields on it, that a script or a test set up). With 0, a backend of the same
    arch that an open run holds fields on is kept at any size (a second Simulation in
    a process does not reset the first's). The results do not depend on it."""
    if threads:
        return threads
    if _current is not None and _current.arch == arch and _current.pool is not None \
            and _current.pool.in_use():
        return _current.threads       # another run is open on it: keep it (same results)
    if arch != "cpu" or n > SERIAL_MAX_UAVS:
        return threads
    if _current is not None and _current.arch == "cpu" and _current.threads > 1:
        return _current.threads
    return 1


def init_backend(arch: str = "cpu", threads: int = 0, precision: str = "f32",
                 debug: bool = False, seed: int = 0) -> Backend:
    """Initialise Taichi (idempotent for identical arguments).

    arch: 'cpu' (default), 'gpu', 'cuda', 'vulkan', 'metal' or 'opengl'.
    threads: CPU threads; 0 = all cores. With one (on the CPU), kernels compile to serial
        loops (:func:`serial_cpu_loops`).
    precision: 'f32' or 'f64' default float type of kernels.
    seed: Taichi's own RNG seed, for ``ti.random`` in a user's own kernels. The engine
        draws its random numbers from a counter-based hash and never passes a run's
        seed here: Taichi's offline cache keys every kernel by this seed, so runs of
        other seeds would compile every kernel again.
    Re-initialising with other arguments resets Taichi: fields allocated
    before are invalid afterwards, so it is refused (ValueError, one line) while a run
    holds fields of the current backend's pool (an open Simulation or Runner).
    """
    global _current
    check_arch(arch)
    if precision not in ("f32", "f64"):
        raise ValueError(f"precision: must be 'f32' or 'f64', got {precision!r}")
    if int(threads) > thread_limit():
        raise ValueError(f"threads: must be at most {thread_limit()} ({THREAD_LIMIT_NOTE}), "
                         f"got {threads}")
    threads = int(threads) if threads else (os.cpu_count() or 1)
    want = Backend(arch, threads, precision, debug)
    if _current == want:
        return _current
    held = _current.pool.in_use() if _current is not None and _current.pool is not None else 0
    if held:
        def says(b: Backend) -> str:
            return (f"{b.arch}, {b.threads} thread{'s' if b.threads != 1 else ''}, "
                    f"{b.precision}{', debug' if b.debug else ''}")
        raise ValueError(
            f"backend: {held} open run(s) hold fields on the backend ({says(_current)}); "
            f"close them before one on ({says(want)}), or give both the same arch, threads "
            f"and precision (re-initialising Taichi would invalidate their fields)")
    import taichi as ti

    from taichi_swarm.kernels.fields import FieldPool

    lighter_taichi_frontend(not debug)
    faster_kernel_launch(not debug)
    serial_cpu_loops(threads == 1 and arch == "cpu")
    runs_on = arch if arch != "gpu" else _probed_arch.get(arch, "")
    ti_arch = {"cpu": ti.cpu, "gpu": ti.gpu, "cuda": ti.cuda, "vulkan": ti.vulkan,
               "metal": ti.metal, "opengl": ti.opengl}[arch]
    if _current is not None:
        _current = None               # (a failed init below leaves no backend behind)
        ti.reset()                    # the old backend's fields (and its pool) are gone
    ti.init(arch=ti_arch, default_fp=ti.f32 if precision == "f32" else ti.f64,
            default_ip=ti.i32, cpu_max_num_threads=threads, random_seed=seed % 2**31,
            debug=debug, log_level=ti.WARN, offline_cache=True,
            offline_cache_max_size_of_files=OFFLINE_CACHE_BYTES,
            **({"cfg_optimization": False} if runs_on in NO_CFG_OPTIMIZATION else {}))
    actual = ti.lang.impl.current_cfg().arch
    if arch in ("cuda", "vulkan", "metal", "opengl") and actual == ti.cpu:
        raise RuntimeError(f"--arch {arch}: backend not available on this machine")
    _current = Backend(arch, threads, precision, debug, pool=FieldPool())
    return _current


def current_backend() -> Backend | None:
    return _current


def release_free_memory() -> None:
    """Hand the heap's free pages back to the operating system (glibc's ``malloc_trim``),
    after a phase that freed large temporary arrays (the layer graph's build), so they do
    not add to the peak memory of what is allocated next. A no-op where the C library
    has no such call."""
    global _libc
    if _libc is None:
        _libc = False
        if sys.platform.startswith("linux"):
            try:
                import ctypes

                lib = ctypes.CDLL(None)
                lib.malloc_trim.argtypes = [ctypes.c_size_t]
                _libc = lib
            except (OSError, AttributeError):
                _libc = False
    if _libc:
        _libc.malloc_trim(0)


_libc: Any = None
