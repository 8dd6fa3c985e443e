"""Level sweeps: one launch runs a per-node operation over many levels in order.

A pass over the layer graph (centroids and yaw sums upwards, accumulated
forces and targets downwards) must finish level m before level m +- 1 starts.
One kernel per level would cost a launch per level (about 50 us each on the
CPU, most of a step at n = 10^4). A sweep runs the large levels as
consecutive parallel loops of one kernel (unrolled for up to ``PAR_LEVELS``
levels) and all small ones in one serial loop: Taichi's CPU backend hands a
loop out in pieces of 512 iterations, so a level of fewer than ~1024 nodes gains
little from a loop of its own. How many levels get a parallel loop is a
compile-time argument, so a kernel holds exactly the loops it runs: every parallel
loop costs its dispatch to the thread pool (20-60 us on the CPU) even when its range
is empty. Each count compiles a variant of its own; the consensus stages, whose
level ranges differ, may each add one (on the CPU at most PAR_LEVELS + 1 per
operation and graph). On a GPU, where a serial loop runs on one thread, every level
gets its parallel loop (:func:`parallel_forms`); a node's operation is the same in
both, so are the results.
"""

import taichi as ti

from .consensus import unit
from .fastmath import atan2_f

PAR_LEVELS = 5
PAR_MIN = 2048          # nodes a level needs for a parallel loop of its own
GPU_PAR_LEVELS = 32     # a GPU runs every level (up to this many) as a parallel loop


def parallel_forms() -> bool:
    """Whether kernels compile their parallel forms: on the GPU backends, where a serial
    loop runs on one GPU thread (and on the CPU when ``TAICHI_SWARM_PARALLEL_FORMS=1``,
    which the tests use to check that both forms give the same bytes)."""
    import os

    from .fields import _on_cpu

    return not _on_cpu() or os.environ.get("TAICHI_SWARM_PARALLEL_FORMS") == "1"

CENTROID, PUSH, YAW_SUM, YAW_SUM_MM, TARGET = range(5)


def n_parallel(level_sizes: list[int]) -> int:
    """How many of the given (consecutive, bottom-up) levels get a parallel loop: every one
    (up to GPU_PAR_LEVELS) in the parallel forms, else those of at least PAR_MIN nodes
    (up to PAR_LEVELS)."""
    if parallel_forms():
        return min(GPU_PAR_LEVELS, len(level_sizes))
    k = 0
    while k < min(PAR_LEVELS, len(level_sizes)) and level_sizes[k] >= PAR_MIN:
        k += 1
    return k


@ti.func
def node_op(gr: ti.template(), op: ti.template(), k: ti.i32, lev: ti.i32, a0: ti.i32,
            a1: ti.i32):
    """One node's part of a pass (see :func:`sweep_up`, :func:`sweep_down`)."""
    if ti.static(op == CENTROID):              # centroid from the children's
        acc = ti.Vector.zero(float, gr.dim)
        for c in range(gr.clo[k], gr.chi[k]):
            acc += gr.size[c] * gr.X[c]
        gr.X[k] = acc / gr.size[k]
    elif ti.static(op == PUSH):                # Facc = F + Facc(parent); a0 = top level
        acc = gr.F[k]
        if lev < a0:
            acc += gr.Facc[gr.parent[k]]
        gr.Facc[k] = acc
    elif ti.static(op == YAW_SUM):             # S; at level a0 also the group's target mu
        S = ti.Vector([0.0, 0.0])
        acc = ti.Vector([0.0, 0.0])
        for c in range(gr.clo[k], gr.chi[k]):
            Sc = gr.S[c]
            S += Sc
            acc += unit(Sc)
        gr.S[k] = S
        if lev == a0:
            gr.mu[k] = atan2_f(acc[0], acc[1])
    elif ti.static(op == YAW_SUM_MM):          # mean of means; at level a0 its angle
        acc = ti.Vector([0.0, 0.0])
        for c in range(gr.clo[k], gr.chi[k]):
            acc += gr.MMu[c]
        gr.MMu[k] = unit(acc)
        if lev == a0:
            gr.mu[k] = atan2_f(acc[0], acc[1])
    elif ti.static(op == TARGET):              # tgt: own mu at level a0, else the parent's
        if lev == a0:
            if a1 == 1:                        # active layer 1: the subgroup's own mean
                S = gr.S[k]
                gr.tgt[k] = atan2_f(S[0], S[1])
            else:
                gr.tgt[k] = gr.mu[k]
        else:
            gr.tgt[k] = gr.tgt[gr.parent[k]]


@ti.kernel
def sweep_up(gr: ti.template(), op: ti.template(), lev_lo: ti.i32, lev_hi: ti.i32,
             n_par: ti.template(), a0: ti.i32, a1: ti.i32):
    """``op`` on levels lev_lo, ..., lev_hi - 1 in this order; the first ``n_par``
    levels in parallel, the rest serially."""
    for s in ti.static(range(n_par)):
        for k in range(gr.level_off[lev_lo + s], gr.level_off[lev_lo + s + 1]):
            node_op(gr, op, k, lev_lo + s, a0, a1)
    ti.loop_config(serialize=True)
    for lev in range(lev_lo + n_par, lev_hi):
        for k in range(gr.level_off[lev], gr.level_off[lev + 1]):
            node_op(gr, op, k, lev, a0, a1)


@ti.kernel
def sweep_down(gr: ti.template(), op: ti.template(), lev_lo: ti.i32, lev_hi: ti.i32,
               n_par: ti.template(), a0: ti.i32, a1: ti.i32):
    """``op`` on levels lev_hi - 1, ..., lev_lo in this order; the bottom ``n_par``
    levels in parallel, the others (first) serially."""
    ti.loop_config(serialize=True)
    for t in range(lev_hi - 1 - (lev_lo + n_par) + 1):
        lev = lev_hi - 1 - t
        for k in range(gr.level_off[lev], gr.level_off[lev + 1]):
            node_op(gr, op, k, lev, a0, a1)
    for s in ti.static(range(n_par)):
        lev = lev_lo + n_par - 1 - s
        for k in range(gr.level_off[lev], gr.level_off[lev + 1]):
            node_op(gr, op, k, lev, a0, a1)
