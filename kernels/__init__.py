"""Taichi kernels of taichi_swarm (installed as ``taichi_swarm.kernels``).

Kernels are module-level functions that receive their fields explicitly as
``ti.template()`` containers (:mod:`.fields`); run-time values (gains, dt,
counts) are kernel arguments. Importing this package does not initialise
Taichi; fields exist only after :func:`taichi_swarm.backend.init_backend`.
"""
