"""Sizes every kernel container is built for (Taichi-free, so the config can check them)."""

MAX_DISCS = 256          # static disc obstacles
MAX_LEVELS = 64          # levels of the layer graph
HIST_BINS = 272          # 4 bins per octave from 2^-40 to 2^28 (see kernels/metrics.py)
SCAN_CHUNK = 128         # blocks per chunk of the neighbour grid's parallel scan
