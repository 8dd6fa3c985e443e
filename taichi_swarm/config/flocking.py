"""The ``[flocking]`` section: the Olfati-Saber baseline's gains."""

from __future__ import annotations

from dataclasses import dataclass

from .sections import MAX_COORD, MAX_GAIN, _check


@dataclass(frozen=True)
class FlockingConfig:
    """The Olfati-Saber flocking controller (``controller = "olfati_saber"``): R.
    Olfati-Saber, IEEE TAC 51(3), 2006, algorithm 2 (docs/model.md section 8)."""

    d: float = 0.0
    """desired distance of the alpha-lattice [m]; 0 = r_1 (model.r[0])"""
    range_ratio: float = 1.2
    """interaction range r = range_ratio * d"""
    epsilon: float = 0.1
    """of the sigma-norm"""
    a: float = 5.0
    b: float = 5.0
    """of the action function phi (0 < a <= b)"""
    h_alpha: float = 0.2
    h_beta: float = 0.9
    """of the bump functions of the lattice and of the obstacles"""
    c1_alpha: float = 3.0
    c2_alpha: float = 3.4641016151377544
    """gains of the lattice term (gradient, velocity consensus) [1/s^2 scale]"""
    c1_beta: float = 20.0
    c2_beta: float = 8.94427190999916
    """gains of the obstacle term"""
    c1_gamma: float = 0.3
    c2_gamma: float = 0.3
    """gains of the navigational feedback toward the reference point: a terminal speed
    c1/c2 = 1 m/s; at n = 2000 c1_gamma = 1 crushed the flock's centre (the pull of every
    UAV adds up toward the reference point, the lattice's push is bounded)"""
    d_beta_ratio: float = 0.6
    """obstacle distance d' = d_beta_ratio * d; its range is 1.2 d'"""
    reference: tuple[float, ...] = ()
    """(x, y), or (x, y, z) with dim = 3, of the reference point [m]; () = the centroid of the start. It is
    at rest until migration, then moves at migration.speed along the circular
    mean yaw of the swarm at the migration's start"""

    def validate(self) -> None:
        for k in ("d", "range_ratio", "a", "b", "h_alpha", "h_beta", "c1_alpha",
                  "c2_alpha", "c1_beta", "c2_beta", "c1_gamma", "c2_gamma", "d_beta_ratio"):
            v = getattr(self, k)
            _check(v == 0 or 1e-6 <= v <= MAX_GAIN, f"flocking.{k}",
                   f"0 or in [1e-6, {MAX_GAIN:g}]", v)
        _check(1 < self.range_ratio <= 10, "flocking.range_ratio", "in (1, 10]",
               self.range_ratio)
        _check(1e-6 <= self.epsilon <= MAX_GAIN, "flocking.epsilon", f"in [1e-6, {MAX_GAIN:g}]",
               self.epsilon)
        _check(self.b > 0, "flocking.b", f"> 0 (in [1e-6, {MAX_GAIN:g}])", self.b)
        _check(0 < self.a <= self.b, "flocking.a", f"in (0, b = {self.b:g}]", self.a)
        for k in ("h_alpha", "h_beta"):
            _check(0 < getattr(self, k) < 1, f"flocking.{k}", "in (0, 1)", getattr(self, k))
        _check(self.d_beta_ratio > 0, "flocking.d_beta_ratio", "> 0", self.d_beta_ratio)
        _check(len(self.reference) in (0, 2, 3), "flocking.reference", "[], [x, y] or [x, y, z] in m",
               list(self.reference))
        _check(all(abs(c) <= MAX_COORD for c in self.reference), "flocking.reference",
               f"coordinates within +-{MAX_COORD:g} m", list(self.reference))
