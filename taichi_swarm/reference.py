"""Independent float64 numpy references of the kernels, for tests and benchmarks.

Two implementations of the same controller step, written from docs/model.md and
not from the kernels:

- brute-force functions (``layer_forces``, ``obstacle_repulsion``,
  ``energy``, ``yaw_step``) that loop over all pairs: the tests' reference
  on small swarms;
- :class:`NumpyStepper`: the vectorised numpy + ``scipy.spatial.cKDTree``
  step a researcher would write by hand, the benchmark's baseline.

Arrays are in the topology's slot order (hierarchy order); x, v (n, D) f64, D = 2 or 3
(the dimension is the arrays').
"""

from __future__ import annotations

import numpy as np

from .metrics import level_centroids, wrap_angle
from .topology import Topology


def separating_dir(ia: np.ndarray, ib: np.ndarray, dim: int = 2) -> np.ndarray:
    """Deterministic antisymmetric unit vector (dim components) for coincident points
    (as the kernels)."""
    ia = np.asarray(ia, np.int64)
    ib = np.asarray(ib, np.int64)
    lo = np.minimum(ia, ib).astype(np.uint32)
    hi = np.maximum(ia, ib).astype(np.uint32)
    with np.errstate(over="ignore"):
        h = (lo * np.uint32(0x9E3779B1)) ^ (hi * np.uint32(0x85EBCA77))
        h ^= h >> np.uint32(15)
        h *= np.uint32(0x2C1B3C6D)
        h ^= h >> np.uint32(12)
        h2 = h * np.uint32(0x2C1B3C6D)
        h2 ^= h2 >> np.uint32(15)
    ang = (h >> np.uint32(8)).astype(np.float64) * (2 * np.pi / 16777216.0)
    s = np.where(ia < ib, 1.0, -1.0)
    if dim == 3:                          # uniform on the sphere
        z = (h2 >> np.uint32(8)).astype(np.float64) * (2.0 / 16777216.0) - 1.0
        rho = np.sqrt(np.maximum(1.0 - z * z, 0.0))
        return np.stack([rho * np.cos(ang), rho * np.sin(ang), z], -1) * s[..., None]
    return np.stack([np.cos(ang), np.sin(ang)], -1) * s[..., None]


def _unit(diff: np.ndarray, dist: np.ndarray, ia: np.ndarray, ib: np.ndarray) -> np.ndarray:
    safe = np.where(dist > 0, dist, 1.0)
    return np.where((dist > 0)[..., None], diff / safe[..., None],
                    separating_dir(ia, ib, diff.shape[-1]))


def layer_forces(topo: Topology, x: np.ndarray, r: list[float], zeta: float,
                 dmin: float) -> np.ndarray:
    """(n, D) sum over layers of zeta ln(D/r_m) (X_b - X_a)/D on every UAV, brute force."""
    n, dim = x.shape
    cents = level_centroids(topo, x)
    F = np.zeros((n, dim))
    for m in range(1, topo.n_layers + 1):
        anc = topo.ancestor_of_slots(m - 1)         # level-(m-1) node of each UAV
        par = topo.parent(m)                         # level-m parent of each level-(m-1) node
        Xc = cents[m - 1]
        k = Xc.shape[0]
        node_f = np.zeros((k, dim))
        for a in range(k):
            for b in range(k):
                if a == b or par[a] != par[b]:
                    continue
                diff = Xc[b] - Xc[a]
                D = np.linalg.norm(diff)
                u = _unit(diff[None], np.array([D]), np.array([a]), np.array([b]))[0]
                node_f[a] += zeta * np.log(max(D, dmin) / r[m - 1]) * u
        F += node_f[anc]
    return F


def collision_magnitude(d: np.ndarray, eta: float, r0: float, dmin: float,
                        law: str = "paper") -> np.ndarray:
    """|F| of one obstacle at distance d < r0 [m/s^2]: eta r0 / d ('paper') or
    eta r0 (1/d - 1/r0) ('continuous'), with d clamped to dmin."""
    dc = np.maximum(d, dmin)
    return eta * r0 / dc - (eta if law == "continuous" else 0.0)


def collision_energy(d: np.ndarray, eta: float, r0: float, dmin: float,
                     law: str = "paper") -> np.ndarray:
    """W(d) of one obstacle pair at d < r0: -eta r0 ln(d / r0), plus eta (d - r0)
    for the continuous law (both >= 0, zero at r0)."""
    dc = np.maximum(d, dmin)
    return -eta * r0 * np.log(dc / r0) + (eta * (dc - r0) if law == "continuous" else 0.0)


def obstacle_repulsion(topo: Topology, x: np.ndarray, eta: float, r0: float, dmin: float,
                       discs: np.ndarray | None = None,
                       sub: np.ndarray | None = None, law: str = "paper",
                       spheres: np.ndarray | None = None,
                       floor_z: float | None = None) -> np.ndarray:
    """(n, D) collision avoidance of all non-sibling UAVs within r0 and of the static
    obstacles (``law``: see :func:`collision_magnitude`): discs [x, y, R] (in 3-D vertical
    cylinders), spheres [x, y, z, R] and the floor plane z = floor_z (3-D)."""
    n, dim = x.shape
    if sub is None:
        sub = topo.ancestor_of_slots(1) if topo.n_layers else np.zeros(n, np.int64)
    F = np.zeros((n, dim))
    for i in range(n):
        for j in range(n):
            if i == j or (sub[i] >= 0 and sub[i] == sub[j]):
                continue
            diff = x[j] - x[i]
            d = np.linalg.norm(diff)
            if d < r0:
                u = _unit(diff[None], np.array([d]), np.array([i]), np.array([j]))[0]
                F[i] -= collision_magnitude(np.float64(d), eta, r0, dmin, law) * u
    axis_pts = []                                    # (centre, radius, horizontal only?)
    if discs is not None:
        axis_pts += [(np.array([cx, cy] + [0.0] * (dim - 2)), R, True)
                     for cx, cy, R in np.asarray(discs, np.float64).reshape(-1, 3)]
    if spheres is not None:
        axis_pts += [(np.array([cx, cy, cz]), R, False)
                     for cx, cy, cz, R in np.asarray(spheres, np.float64).reshape(-1, 4)]
    away = np.zeros(dim)
    away[0] = 1.0
    for c, R, flat in axis_pts:
        diff = x - c
        if flat and dim == 3:
            diff[:, 2] = 0.0
        dc = np.linalg.norm(diff, axis=1)
        surf = dc - R
        u = np.where((dc > 0)[:, None], diff / np.where(dc > 0, dc, 1)[:, None], away)
        hit = surf < r0
        F[hit] += collision_magnitude(surf[hit], eta, r0, dmin, law)[:, None] * u[hit]
    if floor_z is not None:
        surf = x[:, 2] - floor_z
        hit = surf < r0
        F[hit, 2] += collision_magnitude(surf[hit], eta, r0, dmin, law)
    return F


def energy(topo: Topology, x: np.ndarray, v: np.ndarray, r: list[float], zeta: float,
           eta: float, r0: float, dmin: float, law: str = "paper") -> dict[str, float]:
    """E = kinetic + sum_pairs s V_m(D) + sum_obstacle pairs W(d) (docs/model.md section 3)."""
    cents = level_centroids(topo, x)
    pot = 0.0
    for m in range(1, topo.n_layers + 1):
        cp = topo.child_ptr[m - 1]
        sizes = np.diff(topo.uav_ptr(m - 1))
        Xc = cents[m - 1]
        for g in range(cp.shape[0] - 1):
            for a in range(cp[g], cp[g + 1]):
                for b in range(a + 1, cp[g + 1]):
                    D = max(np.linalg.norm(Xc[b] - Xc[a]), dmin)
                    s = 0.5 * (sizes[a] + sizes[b])
                    pot += s * zeta * (D * np.log(D / r[m - 1]) - D + r[m - 1])
    sub = topo.ancestor_of_slots(1) if topo.n_layers else np.zeros(x.shape[0], np.int64)
    n = x.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            if sub[i] == sub[j]:
                continue
            d = np.linalg.norm(x[j] - x[i])
            if d < r0:
                pot += float(collision_energy(np.float64(d), eta, r0, dmin, law))
    kin = 0.5 * float((v ** 2).sum())
    return {"kinetic": kin, "potential": pot, "energy": kin + pot}


def yaw_step(topo: Topology, psi: np.ndarray, layer: int, kappa: float,
             max_turn: float) -> tuple[np.ndarray, float]:
    """One consensus update (docs/model.md section 4); layer 0 = concurrent schedule.

    Returns (new psi, largest |wrap(target - psi)| before the update).
    """
    L = topo.n_layers
    if layer == 0:
        mm = psi.copy()                                  # mean of means, level by level
        for m in range(1, L + 1):
            par = topo.parent(m)
            k = topo.level_size(m)
            mm = np.arctan2(np.bincount(par, np.sin(mm), k), np.bincount(par, np.cos(mm), k))
        target = np.full(psi.shape, mm[0])
    else:
        anc_prev = topo.ancestor_of_slots(layer - 1)
        k_prev = topo.level_size(layer - 1)
        node_yaw = np.arctan2(np.bincount(anc_prev, np.sin(psi), k_prev),
                              np.bincount(anc_prev, np.cos(psi), k_prev))
        par = topo.parent(layer)
        k = topo.level_size(layer)
        mu = np.arctan2(np.bincount(par, np.sin(node_yaw), k),
                        np.bincount(par, np.cos(node_yaw), k))
        target = mu[topo.ancestor_of_slots(layer)]
    err = wrap_angle(target - psi)
    step = kappa * err
    if max_turn > 0:
        step = np.clip(step, -max_turn, max_turn)
    return wrap_angle(psi + step), float(np.abs(err).max()) if psi.size else 0.0


class NumpyStepper:
    """The formation step in vectorised numpy + cKDTree (float64), for benchmarks.

    Same physics as the kernels: layer forces on centroids, collision
    avoidance among non-siblings within r0 found with a k-d tree, the
    semi-implicit Euler step, and yaw consensus when ``layer`` is given.
    """

    def __init__(self, topo: Topology, r: list[float], zeta: float, eta: float, r0: float,
                 k1: float, dt: float, dmin: float):
        self.topo, self.r, self.zeta, self.eta, self.r0 = topo, r, zeta, eta, r0
        self.k1, self.dt, self.dmin = k1, dt, dmin
        self.L = topo.n_layers
        self.sub = topo.ancestor_of_slots(1) if self.L else np.zeros(topo.n, np.int64)
        self.uav_ptr = [topo.uav_ptr(m) for m in range(self.L + 1)]
        self.anc = [topo.ancestor_of_slots(m) for m in range(self.L + 1)]
        # sibling pairs per layer as index arrays
        self.pairs = []
        for m in range(1, self.L + 1):
            cp = topo.child_ptr[m - 1]
            par = topo.parent(m)
            a_list, b_list = [], []
            sizes = np.diff(cp)
            for s in np.unique(sizes):
                groups = np.nonzero(sizes == s)[0]
                for i in range(s):
                    for j in range(i + 1, s):
                        a_list.append(cp[groups] + i)
                        b_list.append(cp[groups] + j)
            self.pairs.append((np.concatenate(a_list), np.concatenate(b_list)))
            del par

    def forces(self, x: np.ndarray) -> np.ndarray:
        from scipy.spatial import cKDTree

        F = np.zeros_like(x)
        csum = np.concatenate([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
        node_F = None
        for m in range(self.L, 0, -1):          # top-down accumulation of node forces
            ptr = self.uav_ptr[m - 1]
            X = (csum[ptr[1:]] - csum[ptr[:-1]]) / np.diff(ptr)[:, None]
            a, b = self.pairs[m - 1]
            diff = X[b] - X[a]
            D = np.linalg.norm(diff, axis=1)
            u = _unit(diff, D, a, b)
            f = (self.zeta * np.log(np.maximum(D, self.dmin) / self.r[m - 1]))[:, None] * u
            nf = np.zeros_like(X)
            np.add.at(nf, a, f)
            np.add.at(nf, b, -f)
            if node_F is not None:
                nf += node_F[self.topo.parent(m)]
            node_F = nf
        if node_F is not None:
            F += node_F
        tree = cKDTree(x)
        pr = tree.query_pairs(self.r0, output_type="ndarray")
        if pr.size:
            i, j = pr[:, 0], pr[:, 1]
            keep = self.sub[i] != self.sub[j]
            i, j = i[keep], j[keep]
            diff = x[j] - x[i]
            d = np.linalg.norm(diff, axis=1)
            u = _unit(diff, d, i, j)
            f = (self.eta * self.r0 / np.maximum(d, self.dmin))[:, None] * u
            np.add.at(F, i, -f)
            np.add.at(F, j, f)
        return F

    def step(self, x: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u = self.forces(x) - self.k1 * v
        v = v + self.dt * u
        return x + self.dt * v, v


def greedy_nn_grouping(x: np.ndarray, g: int) -> np.ndarray:
    """(n,) subgroup labels: each unassigned UAV in id order takes its g-1 nearest
    unassigned neighbours (the baseline the topology's tightness is compared with)."""
    from scipy.spatial import cKDTree

    n = x.shape[0]
    tree = cKDTree(x)
    label = np.full(n, -1, np.int64)
    q = 0
    for i in range(n):
        if label[i] >= 0:
            continue
        k = min(n, 4 * g)
        while True:
            _, idx = tree.query(x[i], k=k)
            free = [j for j in np.atleast_1d(idx) if label[j] < 0][:g]
            if len(free) == g or k >= n:
                break
            k = min(n, 4 * k)
        label[free] = q
        q += 1
    return label
