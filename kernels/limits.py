"""Sizes every kernel container is built for (Taichi-free, so the config can check them)."""

MAX_DISCS = 256          # static disc obstacles
MAX_LEVELS = 64          # levels of the layer graph
HIST_BINS = 272          # 4 bins per octave from 2^-40 to 2^28 (see kernels/metrics.py)
SCAN_CHUNK = 128         # blocks per chunk of the neighbour grid's parallel scan

#: Above this many slots, capacity classes come in quarter octaves, not octaves.
FINE_CLASSES_ABOVE = 1 << 20


def power_of_two_for(n: int) -> int:
    """The smallest power of two >= max(n, 1024)."""
    cap = 1024
    while cap < n:
        cap *= 2
    return cap


def capacity_for(n: int) -> int:
    """The capacity class of a swarm of n UAVs: the power of two >= max(n, 1024) up to
    2^20; above, the smallest 2^k * (5/4, 3/2, 7/4 or 2) >= n, so that fields waste at
    most a quarter of their rows where they are large (10^7 UAVs: 10485760 slots, not
    16777216). Kernels compile once per class. The neighbour grid's bucket count and the
    metric blocks follow the power of two (:func:`power_of_two_for`); a dense grid sizes
    its cells for the class (about one UAV per cell, as below 2^20), which can change
    which subgroups take the formation kernel's one-walk path, and with it the last
    float32 bits of a force (the same sums, compiled apart)."""
    p2 = power_of_two_for(n)
    return p2 if p2 <= FINE_CLASSES_ABOVE else quarter_octave_for(n)


def quarter_octave_for(n: int) -> int:
    """The smallest 2^k * (5/4, 3/2, 7/4 or 2) >= n, or 1024 if that is more."""
    p2 = power_of_two_for(n)
    if p2 <= 1024:
        return p2
    quarter = p2 // 8                       # p2 / 2 * (1 + j / 4), j = 1..4
    return p2 // 2 + quarter * -(-(n - p2 // 2) // quarter)
