"""The ``[realism]`` section: sensing noise, broadcast delay and loss, wind (docs/model.md
section 9). Every condition is off at its default (0), and a run with all of them
off is the paper's model, bit for bit."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from .sections import MAX_GAIN, _check

MAX_DELAY_STEPS = 4096      # the broadcast ring's depth is the delay in steps + 1


@dataclass(frozen=True)
class RealismConfig:
    """What each UAV knows, and the air it flies in.

    Every UAV broadcasts its sensed state (true state + sensing noise) each step;
    a broadcast is lost with probability ``p_loss`` (receivers keep the last one
    they got); what the controller uses for any UAV, itself included, is that
    UAV's last received broadcast as it was ``delay`` seconds ago (the uniform
    delay model). The centroid of a level-m group is aggregated from those
    broadcasts and relayed ``m * delay_per_level`` seconds later still. Wind
    enters the dynamics as a drag ``drag * (air velocity - v)``.
    """

    sensing_sigma: float = 0.0
    """position noise per axis [m] (standard deviation)"""
    sensing_sigma_v: float = 0.0
    """velocity noise per axis [m/s] (standard deviation)"""
    sensing_tau: float = 0.0
    """correlation time of the noise [s]: 0 = white (independent every step), > 0 an
    Ornstein-Uhlenbeck process of that time constant (a drifting GPS fix)"""
    p_loss: float = 0.0
    """probability that a broadcast is lost, independently per UAV and step"""
    delay: float = 0.0
    """age of what a UAV receives [s]; rounded to whole steps of model.dt"""
    delay_per_level: float = 0.0
    """extra age of a level-m group's centroid, per level [s] (a hierarchy that relays
    centroids upward); rounded to whole steps"""
    wind: tuple[float, ...] = (0.0, 0.0)
    """uniform wind velocity [vx, vy] in m/s"""
    gust_sigma: float = 0.0
    """standard deviation of each UAV's gust per axis [m/s] (an Ornstein-Uhlenbeck
    process per UAV, added to the wind)"""
    gust_tau: float = 1.0
    """correlation time of the gusts [s]"""
    drag: float = 0.5
    """drag coefficient toward the air velocity [1/s] (used when there is wind or gusts)"""

    def validate(self) -> None:
        for name in ("sensing_sigma", "sensing_sigma_v", "sensing_tau", "delay",
                     "delay_per_level", "gust_sigma"):
            v = getattr(self, name)
            _check(math.isfinite(v) and 0 <= v <= MAX_GAIN, f"realism.{name}",
                   f"in [0, {MAX_GAIN:g}]", v)
        _check(0 <= self.p_loss < 1, "realism.p_loss", "in [0, 1)", self.p_loss)
        _check(len(self.wind) == 2 and all(math.isfinite(w) and abs(w) <= 1e3 for w in self.wind),
               "realism.wind", "[vx, vy] in m/s, each within +-1000", list(self.wind))
        _check(math.isfinite(self.gust_tau) and 0 < self.gust_tau <= MAX_GAIN, "realism.gust_tau",
               f"in (0, {MAX_GAIN:g}] s", self.gust_tau)
        _check(math.isfinite(self.drag) and 0 < self.drag <= MAX_GAIN, "realism.drag",
               f"in (0, {MAX_GAIN:g}] 1/s", self.drag)

    @property
    def sensing(self) -> bool:
        return self.sensing_sigma > 0 or self.sensing_sigma_v > 0

    @property
    def informs(self) -> bool:
        """Whether the controller acts on broadcasts rather than on the true state."""
        return (self.sensing or self.p_loss > 0 or self.delay > 0
                or self.delay_per_level > 0)

    @property
    def windy(self) -> bool:
        return self.gust_sigma > 0 or any(w != 0 for w in self.wind)

    def changed_fields(self) -> list[str]:
        """The names of the fields not at their defaults (the conditions that are on)."""
        base = type(self)()
        return [f.name for f in dataclasses.fields(self) if getattr(self, f.name) != getattr(base, f.name)]

    @property
    def active(self) -> bool:
        """Any condition on (off: the run is the ideal model, bit for bit)."""
        return self.informs or self.windy

    def bytes_per_slot(self, dt: float) -> int:
        """Memory of the conditions per UAV slot in float32 [bytes]: the broadcast ring
        (x, v, age per step of delay, plus one), the held broadcast, noise, gusts, the
        view and a force copy; the node centroids' rings, a level-m node's m * relay + 1
        entries, sum to at most (2 relay + 1) entries per UAV (groups of two)."""
        depth = self.steps(self.delay, dt) + 1
        relay = self.steps(self.delay_per_level, dt)
        return 20 * depth + 76 + (8 * (2 * relay + 1) if relay else 0)

    def steps(self, seconds: float, dt: float) -> int:
        """A delay in whole steps of ``dt``."""
        return int(round(seconds / dt))
