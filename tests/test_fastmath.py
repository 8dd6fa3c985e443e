"""kernels/fastmath.py: the kernels' sin, cos and atan2 against numpy (float64), over the
whole circle and at its edges."""

import numpy as np

from conftest import TOL


def test_fast_trig_matches_numpy(precise_backend):
    # float32: the polynomials; float64: the library functions
    import taichi as ti

    from taichi_swarm.kernels.fastmath import atan2_f, sincos_f

    @ti.kernel
    def trig(a: ti.types.ndarray(), sc: ti.types.ndarray(), yx: ti.types.ndarray(),
             at: ti.types.ndarray()):
        for i in range(a.shape[0]):
            s, c = sincos_f(a[i])
            sc[i, 0] = s
            sc[i, 1] = c
            at[i] = atan2_f(yx[i, 0], yx[i, 1])

    prec = precise_backend.precision
    ft = np.float32 if prec == "f32" else np.float64
    tol = TOL[prec]["trig"]
    rng = np.random.default_rng(0)
    a = np.concatenate([rng.uniform(-np.pi, np.pi, 20000),
                        [np.pi, -np.pi, 0.0, np.pi / 2, -np.pi / 2]]).astype(ft)
    ang = rng.uniform(-np.pi, np.pi, a.size)
    rad = 10.0 ** rng.uniform(-6, 6, a.size)
    yx = np.stack([rad * np.sin(ang), rad * np.cos(ang)], 1)
    yx[:8] = [[0, 1], [0, -1], [1, 0], [-1, 0], [0, 0], [1, 1], [-1, -1], [3, -3]]
    yx = yx.astype(ft)
    sc = np.zeros((a.size, 2), ft)
    at = np.zeros(a.size, ft)
    trig(a, sc, yx, at)
    a64 = a.astype(np.float64)
    assert np.abs(sc[:, 0] - np.sin(a64)).max() < tol
    assert np.abs(sc[:, 1] - np.cos(a64)).max() < tol
    want = np.arctan2(yx[:, 0].astype(np.float64), yx[:, 1].astype(np.float64))
    assert np.abs(at - want).max() < tol
    assert at[1] == ft(np.pi) and at[4] == 0.0     # the (-pi, pi] convention
    assert np.all((at > -np.pi - 1e-6) & (at <= ft(np.pi)))
