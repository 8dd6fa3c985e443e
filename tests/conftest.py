"""Shared fixtures: one Taichi CPU backend per test session, small swarms."""

from __future__ import annotations

import numpy as np
import pytest

from taichi_swarm.config import Config, config_from_dict


@pytest.fixture(scope="session")
def backend():
    from taichi_swarm.backend import init_backend

    return init_backend("cpu", precision="f32")


def scatter(n: int, side: float, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0.0, side, (n, 2))


def small_config(**over) -> Config:
    """A config for quick runs: defaults with the given top-level/section overrides."""
    data: dict = {}
    for k, v in over.items():
        if "__" in k:
            sec, key = k.split("__")
            data.setdefault(sec, {})[key] = v
        else:
            data[k] = v
    return config_from_dict(data)
