"""The log-binned histograms of the metrics (integer counts per bin: order-free sums).

4 bins per octave, read off a float32's exponent and top two mantissa bits (no
log): bin b > 0 holds [lower(b), lower(b + 1)) with lower(b) = the float32 whose
bits are (b + BIN_OFFSET) << 21, so 2^LOG2_MIN at b = 0; bin 0 also holds
everything below, the last bin everything above.
"""

import taichi as ti

BIN_SHIFT = 21
LOG2_MIN = -40                                  # 2^-40 = 9.1e-13
BIN_OFFSET = (127 + LOG2_MIN) << 2


@ti.func
def hist_bin(v, nbins: ti.template()) -> ti.i32:
    """Bin of a value >= 0 (see above); NaN lands in the last bin."""
    bits = ti.bit_cast(ti.cast(v, ti.f32), ti.i32)
    return ti.min(ti.max((bits >> BIN_SHIFT) - BIN_OFFSET, 0), nbins - 1)
