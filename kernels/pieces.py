"""Spreading a short parallel loop of heavy items evenly over Taichi's CPU loop pieces.

Taichi 1.7's CPU backend hands a parallel loop whose range is known only at run time
to its threads in pieces of ``CPU_PIECE`` consecutive iterations (its adaptive piece
size also overrides a loop's own ``ti.loop_config(block_dim=...)``). A loop over a few
hundred to a few thousand heavy items, such as metric blocks, then splits badly: 650
items make a piece of 512 and one of 138, so one of two threads does four fifths of
the work. A spread loop runs over at least :func:`min_pieces` whole pieces (P) and gives
each a run of n / P consecutive items, give or take one: every piece gets an even
share, whatever the item count, and its items in order (an interleaved share, items
p, p + P, ..., made the first per-UAV metric pass twice as slow). Each item is still
done whole by one thread, so no result changes. On a GPU the spread only leaves some threads idle.

Use::

    for t in range(spread_count(n)):
        i = spread_item(t, n)
        if i < n:
            ...                      # item i
"""

import taichi as ti

CPU_PIECE = 512           # iterations per piece of a run-time-sized parallel loop (Taichi 1.7)
PIECES_PER_THREAD = 4     # pieces a spread loop has at least, per CPU thread (and >= 8)


def min_pieces() -> int:
    """The fewest pieces of a spread loop: PIECES_PER_THREAD per CPU thread of this
    backend, at least 8 (8 on two threads). Read when a kernel compiles."""
    return max(8, PIECES_PER_THREAD * int(ti.lang.impl.current_cfg().cpu_max_num_threads))


@ti.func
def spread_pieces(n: ti.i32) -> ti.i32:
    """The pieces P of a spread loop over n items: enough for n (<= CPU_PIECE items
    each), and at least :func:`min_pieces`."""
    return ti.max(ti.static(min_pieces()), (n + CPU_PIECE - 1) // CPU_PIECE)


@ti.func
def spread_count(n: ti.i32) -> ti.i32:
    """Iterations of the spread loop over n items (whole pieces, >= n)."""
    return spread_pieces(n) * CPU_PIECE


@ti.func
def spread_item(t: ti.i32, n: ti.i32) -> ti.i32:
    """The item of iteration t (n: none). Piece p holds the consecutive items
    ``p * q + min(p, r)`` onwards, q + 1 of them for p < r, else q (q, r = divmod(n, P)),
    so a thread still walks memory in order within a piece."""
    P = spread_pieces(n)
    p = t // CPU_PIECE
    j = t % CPU_PIECE
    q = n // P
    r = n % P
    item = n
    if j < q + (1 if p < r else 0):
        item = p * q + ti.min(p, r) + j
    return item
