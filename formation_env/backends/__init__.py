"""The backends that run a simulation's step: numpy arrays (:mod:`.numpy`) or numba's compiled
loops (:mod:`.numba`), the same numbers bit for bit (the barrier filter: to 1e-9).

A backend is an object built for one :class:`formation_env.Simulation`; the simulation calls
its entry points on its state (:class:`formation_env.core.state.SimState`, ``sim.s``) and has
no branch of its own on the backend:

* ``advance(sim, torque)``: one ``dt`` of the plant and the zone tests, ``(now, entered)``;
* ``evaluate(sim, action)``: observations, measurements and rewards of the state;
* ``transition(sim, action, max_cycles, name)``: a whole batched step with autoreset, where
  ``fuses`` (numba only);
* ``filter_torque(...)``: the barrier filter (:func:`formation_env.core.safety.filter_torque`);
* ``plan(...)``: the re-formation planner (:func:`formation_env.planning.reform.plan`);
* ``uniforms(sim, ids, count)``: the reset's draws, or None (then one call per generator).

``backend="numpy"`` runs no numba code at all.
"""

from __future__ import annotations

import os

from formation_env.planning import reform

try:
    from formation_env.backends.numba import planner
    from formation_env.backends.numba import step as kernels
except ModuleNotFoundError as exc:  # numba is optional (the ``fast`` extra)
    if exc.name.partition(".")[0] not in ("numba", "llvmlite"):
        raise
    kernels = planner = None
reform.use_compiled_loops(planner)  # the planner's loops compiled, where numba is installed

BACKENDS = ("auto", "numpy", "numba")
BACKEND_VARIABLE = "FORMATION_ENV_BACKEND"  # the default backend, "auto" when unset


def choose_backend(backend: str | None = None) -> str:
    """``"numba"`` or ``"numpy"`` for a requested ``backend`` (``None``: the environment
    variable ``FORMATION_ENV_BACKEND``, else ``"auto"``: numba when it is installed)."""
    name = "backend"
    if backend is None:
        name, backend = BACKEND_VARIABLE, os.environ.get(BACKEND_VARIABLE) or "auto"
    if backend not in BACKENDS:
        raise ValueError(f"{name}: expected one of {BACKENDS}, got {backend!r}")
    if backend == "numba" and kernels is None:
        raise ValueError(f"{name}: 'numba' needs the numba package "
                         f"(pip install 'formation-env[fast]')")
    return "numba" if backend != "numpy" and kernels is not None else "numpy"


def make_backend(name: str, sim):
    """The backend object ``name`` (:func:`choose_backend`'s) for simulation ``sim``."""
    if name == "numba":
        from formation_env.backends.numba.backend import NumbaBackend

        return NumbaBackend(sim)
    from formation_env.backends.numpy import NumpyBackend

    return NumpyBackend(sim)
