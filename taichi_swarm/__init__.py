"""taichi_swarm: large UAV swarms under multi-layer graph consensus control.

Importing the package does not import or initialise Taichi; :func:`run`
(and :func:`taichi_swarm.backend.init_backend`) do.

    >>> import taichi_swarm as ts
    >>> res = ts.run(ts.Config(n=27, seed=0))          # doctest: +SKIP
    >>> res.summary["first_step"]                      # doctest: +SKIP
"""

__version__ = "0.1.0"

from .config import Config, ConfigError, config_from_dict, load_config  # noqa: E402

__all__ = ["Config", "ConfigError", "config_from_dict", "load_config", "run", "load_run",
           "RunResult", "__version__"]


def __getattr__(name: str):
    if name in ("run", "load_run", "RunResult", "initial_state"):
        from . import runner

        return getattr(runner, name)
    raise AttributeError(name)
