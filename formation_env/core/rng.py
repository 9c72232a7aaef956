"""A simulation's randomness: one ``numpy.random.Generator`` per environment
(``gymnasium.utils.seeding``), used only at reset to draw that episode's disturbances, so a
batch equals separate runs bit for bit; and the table of their states' addresses through which
the compiled backend draws the very same numbers (``backends/numba/step.py``: ``uniforms``).
"""

from __future__ import annotations

import ctypes

import numpy as np
from gymnasium.utils import seeding

DISTURBANCE_DRAWS = 12  # uniforms per robot and episode (Simulation.draw_disturbance)


class Generators(list):
    """:attr:`Simulation.np_random`: a list of one generator per environment that counts its
    item assignments, so the compiled draws (:class:`PointerTable`) see a change at once."""

    version = 0

    def __setitem__(self, key, value):
        super().__setitem__(key, value)
        self.version += 1


def generators(gens: Generators, ids, seeds=None):
    """The generators of environments ``ids``, (re)seeded with ``seeds`` (one int or None per
    env; None keeps the env's generator, seeding it from OS entropy the first time)."""
    ids = ids.tolist() if isinstance(ids, np.ndarray) else list(ids)
    rngs = [gens[b] for b in ids]
    if seeds is not None or any(r is None for r in rngs):
        for k, b in enumerate(ids):
            seed = None if seeds is None else seeds[k]
            if seed is not None or rngs[k] is None:
                gens[b] = rngs[k] = seeding.np_random(seed)[0]
    return rngs


def draw(rngs, count):
    """``(len(rngs), count)``: ``rng.random(count)`` of each generator, one call each."""
    return np.stack([rng.random(count) for rng in rngs]) if rngs else np.empty((0, count))


def next_double_address(bit_generator) -> int:
    """The address of ``bit_generator.ctypes.next_double`` (what the compiled draws call)."""
    return ctypes.cast(bit_generator.ctypes.next_double, ctypes.c_void_p).value


class PointerTable:
    """The state addresses ``(B,)`` of a list of generators (0: none, not a PCG64, or shared
    by two environments: drawn one by one), the address of their ``next_double`` and whether
    every address is set, as ``(addresses, next_double, all)``, or None without a PCG64;
    rebuilt when the list changed (:class:`Generators` counts).  The list and its generators
    are kept, so their states stay where the addresses point; a pickled table is empty (the
    addresses are this process's)."""

    def __init__(self):
        self._cached = {}

    def __getstate__(self):
        return {"_cached": {}}  # (a true value: pickle then calls __setstate__)

    def __setstate__(self, state):
        self._cached = {}

    def __call__(self, gens: Generators, num_envs: int):
        cached = self._cached
        if cached.get("key") != (id(gens), gens.version):
            cached.clear()
            addresses = np.zeros(num_envs, dtype=np.uintp)
            count, pcg = {}, None
            for g in gens:
                count[id(g)] = count.get(id(g), 0) + 1
            for b, g in enumerate(gens):
                bits = getattr(g, "bit_generator", None)
                if type(bits) is np.random.PCG64 and count[id(g)] == 1:
                    addresses[b], pcg = bits.ctypes.state_address, bits
            table = (None if pcg is None else
                     (addresses, next_double_address(pcg), bool(addresses.all())))
            cached.update(key=(id(gens), gens.version), gens=gens, seen=list(gens), table=table)
        return cached["table"]
