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


def run_threads(threads: int, n: int, arch: str = "cpu") -> int:
    """The CPU threads a run of ``n`` UAVs asks :func:`init_backend` for: ``threads``
    where given (>= 1); else (0) every core (0) for more than ``SERIAL_MAX_UAVS`` UAVs, and
    for at most that many 1 on the CPU, unless this process already runs a CPU backend
    of several threads, which is kept (a small run does not reset the backend, and
    the fields on it, that a script or a test set up). The results do not depend on
    it."""
    if threads or arch != "cpu" or n > SERIAL_MAX_UAVS:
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
    before are invalid afterwards.
    """
    global _current
    check_arch(arch)
    if precision not in ("f32", "f64"):
        raise ValueError(f"precision: must be 'f32' or 'f64', got {precision!r}")
    threads = int(threads) if threads else (os.cpu_count() or 1)
    want = Backend(arch, threads, precision, debug)
    if _current == want:
        return _current
    import taichi as ti

    from taichi_swarm.kernels.fields import FieldPool

    lighter_taichi_frontend(not debug)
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
