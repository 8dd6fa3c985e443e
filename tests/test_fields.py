"""kernels/fields.py: capacity classes. Fine classes above 2^20 slots change memory only:
the neighbour grid's bucket count and the metric blocks stay those of the power of two."""

import pytest

from taichi_swarm.kernels.fields import (FINE_CLASSES_ABOVE, GridFields, capacity_for, metric_block,
                                         power_of_two_for)

SIZES = [1, 27, 1023, 1024, 1025, 30000, 2**20 - 1, 2**20, 2**20 + 1, 1_300_000, 1_572_864,
         1_572_865, 2**21, 3_000_000, 10**7, 2**24, 2**24 + 1, 10**8]


@pytest.mark.parametrize("n", SIZES)
def test_capacity_classes(n):
    cap, p2 = capacity_for(n), power_of_two_for(n)
    assert p2 >= max(n, 1024) and p2 & (p2 - 1) == 0 and (p2 == 1024 or p2 // 2 < n)
    assert cap >= n and power_of_two_for(cap) == p2       # the same octave as before
    if p2 <= FINE_CLASSES_ABOVE:
        assert cap == p2
    else:                                                  # a quarter of the octave at most
        assert (cap - p2 // 2) % (p2 // 8) == 0 and cap - n < p2 // 8
    assert capacity_for(cap) == cap                        # a class is its own class


def test_ten_million_in_quarter_octaves():
    assert capacity_for(10**7) == 10_485_760 and power_of_two_for(10**7) == 2**24
    assert capacity_for(2**20) == 2**20 and capacity_for(2**20 + 1) == 1_310_720


def test_metric_blocks_and_buckets_follow_the_power_of_two(backend):
    # what a fine class must not change: the metric sums' block size (their order) and
    # the grid's bucket count (a mask)
    for n in SIZES:
        assert metric_block(capacity_for(n)) == metric_block(power_of_two_for(n))
    gd = GridFields(3072)                                  # not a power of two itself
    assert gd.T == 4096 * GridFields.BUCKETS_PER_UAV and gd.T & (gd.T - 1) == 0
