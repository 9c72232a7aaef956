"""Zones and zone detection (eq 27, Table 1, erratum 11): where the formation is.

A zone is the half-open rectangle ``[x, x + width) x [y, y + height)``, so a shared edge belongs
to exactly one zone.  The formation is in the zone that contains its centre (the centroid of the
robots' reference points, eq 27 with the sum from 1 to ``a``).  Who leads there, and which slot
each robot takes, is :mod:`formation_env.core.leadership`'s.
"""

from __future__ import annotations

import numpy as np

from formation_env.core.ops import elementwise, sequential_sum

NO_ZONE = -1


def formation_centre(points):
    """``p_center = (1/a) sum_{i=1}^{a} p_i`` (eq 27, erratum 11); ``points (..., N, 2)``, summed
    in robot order (:func:`ops.sequential_sum`, as the kernels do)."""
    n = points.shape[-2]
    centre = np.empty(points.shape[:-2] + (2,))
    centre[..., 0] = sequential_sum(points[..., 0]) / n  # per coordinate: faster than (N, 2)
    centre[..., 1] = sequential_sum(points[..., 1]) / n
    return centre


def zone_of(points, rects, margin=0.0):
    """Index of the zone containing each point ``(..., 2)``, or ``NO_ZONE``.

    ``rects (Z, 4)`` rows are ``(x, y, width, height)``; zones do not overlap (the scenario
    checks), so the first match is the only one.  ``margin > 0`` shrinks every zone by that much
    on each side: the hysteresis that keeps a re-formation, which moves the centre, from
    switching straight back (the paper has none; its default is 0).
    """
    return zone_index(points, *zone_bounds(rects, margin))


def zone_bounds(rects, margin=0.0):
    """Edges ``(x_low, y_low, x_high, y_high)`` of the zones ``rects`` shrunk by ``margin``, each
    ``(Z, 1)``, to broadcast against a row of points."""
    rects = np.asarray(rects, dtype=float).reshape(-1, 4)
    x, y, w, h = (rects[:, k:k + 1] for k in range(4))
    return x + margin, y + margin, x + w - margin, y + h - margin


@elementwise
def contains(x, y, x_low, y_low, x_high, y_high):
    """Whether ``(x, y)`` is in the zone ``[x_low, x_high) x [y_low, y_high)``."""
    return (x >= x_low) & (x < x_high) & (y >= y_low) & (y < y_high)


def zone_index(points, x_low, y_low, x_high, y_high):
    """:func:`zone_of` given :func:`zone_bounds`: the first zone that :func:`contains` a point.

    Zones lead the ``(Z, points)`` comparisons, so each runs along all the points at once."""
    flat = points.reshape(-1, 2)
    inside = contains(flat[:, 0], flat[:, 1], x_low, y_low, x_high, y_high)
    return np.where(inside.any(0), inside.argmax(0), NO_ZONE).reshape(points.shape[:-1])
