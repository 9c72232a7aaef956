"""Compiled loops of the re-formation planner (numba): :func:`reform.stagger`,
the choice among :func:`formation_env.planning.reform.plan`'s candidates and the bisection's curve
(``reform._curve``) and bounds (``reform._feasible``), the same bits as their numpy forms
(``tests/test_reform.py`` replays the recorded plans through both).

Nothing here is a formula: a robot's reference point and axle midpoint are
:func:`formation_env.planning.reform.move_point` and the bisection's curve
``reform.axis_curve`` (the ``ops.elementwise`` formulas the numpy forms evaluate on arrays),
the points between them are ``c0 + f (point - c0)`` for ``f`` in :data:`reform.SEGMENT`,
distances are compared squared (``0 + dx^2 + dy^2``, the numpy forms' order) and the square
root comes after the least (sqrt being rounded correctly and monotone), so the loops give the
numpy forms' numbers in any order;
the bounds are ``formation.reference_rates`` and ``control.wheel_torques``.  What the loops add
is work left undone: a candidate's least distance is computed only until it is known to be
below the clearance where only that matters (the planner's choice is the clear candidate of
least total duration, else the first that keeps ``min_clearance`` by its score, tried in those
orders, else the one of least score by branch and bound; stagger's delays, tried from the
shortest; the most separated delay by branch and bound), and exactly where its value is used; a
move's bounds are checked until one fails.  The distances look first at the pair and instant
where the last least fell below its bound (so that the early exits come early), compute a
robot's points at an instant only when a distance needs them, and skip a pair of robots at an
instant where both stand still (after their moves, or in stagger before them) in states met
before: the same points, whose distances the least holds already.  The heading bound is the one
place that is not the numpy form's arithmetic: ``atan2`` of the cross and dot products, numpy's
``arctan2`` deciding within ``reform.HEADING_MARGIN`` of the bound.
Rows (environments, patterns, moves) are independent, so :func:`run` shares them over threads.
The inputs must be finite (``reform`` checks, else plans with numpy).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from formation_env.backends.numba import FORMULAS
from formation_env.backends.numba import step as kernels
from formation_env.core import control, formation
from formation_env.planning import reform

_point, _axis_curve = reform.move_point, reform.axis_curve


@numba.njit(nogil=True, inline="always")
def _nan_min(least, value):
    """``np.minimum(least, value)`` of numbers (NaN propagates)."""
    return value if (value < least or value != value) else least


@numba.njit(nogil=True, inline="always")
def _nearer(least, dx, dy):
    """``(min(least, dx^2 + dy^2), whether that fell)``: the squared distance in the numpy
    forms' order (``0 + dx^2 + dy^2``); a NaN wins, as in ``np.minimum``."""
    g2 = 0.0 + dx * dx
    g2 = g2 + dy * dy
    if g2 < least or g2 != g2:
        return g2, True
    return least, False


@numba.njit(nogil=True, inline="always")
def _below(least, bound):
    """Whether the least squared distance so far is a distance below ``bound`` (or NaN)."""
    return math.sqrt(least) < bound or least != least


@numba.njit(nogil=True)
def _separation(c, e, start, target, windows, duration, total, base, turn, turning, d,
                grid, segment, bound, order, cx, cy, ax, ay, visit, after, done, ends, seen,
                witness):
    """The least distance of candidate ``c`` of row ``e`` (``reform._separation`` of its
    points over the grid, its instants taken in ``order``), or, as soon as it is below
    ``bound``, a number below it, and then the instant and pair where it fell below in
    ``witness`` (looked at first where ``witness[0] >= 0``).  ``cx, cy, ax, ay, visit, after,
    done (N,)``, ``ends (N, 4)`` and ``seen (N, N)`` are room for the loop: a robot's point is
    computed when a pair needs it, once per instant (``visit``), and after its move
    (``after``) once (``done``, ``ends``); a pair of robots both after their moves is looked at
    once (``seen``: the same points, whose distances the least holds already)."""
    N = duration.shape[2]
    least = np.inf
    done[:] = False
    seen[:] = False
    visit[:] = -2
    for p in range(-1, order.shape[0]):
        if p < 0 and witness[0] < 0:
            continue
        g = witness[0] if p < 0 else order[p]
        tg = grid[g] * total[c, e]
        for i in range(N - 1 if p >= 0 else 1):
            for j in range(i + 1, N if p >= 0 else i + 2):
                a, b = (witness[1], witness[2]) if p < 0 else (i, j)
                for w in range(2):  # their points at this instant, if not yet there
                    h = a if w == 0 else b
                    if visit[h] == p:
                        continue
                    visit[h] = p
                    T = duration[c, e, h]
                    frac = tg / max(T, 1e-9) if T > 0.0 else 1.0
                    tau = frac if (frac < 1.0 or frac != frac) else 1.0  # np.minimum(frac, 1)
                    after[h] = tau == 1.0
                    if after[h] and done[h]:  # after its move: where it ended
                        px, py, x, y = ends[h, 0], ends[h, 1], ends[h, 2], ends[h, 3]
                    else:
                        px, py, x, y = _point(
                            start[e, h, 0], start[e, h, 1], target[e, h, 0], target[e, h, 1],
                            windows[c, e, h, 0, 0], windows[c, e, h, 0, 1],
                            windows[c, e, h, 1, 0], windows[c, e, h, 1, 1], T, base[e, h, 0],
                            base[e, h, 1], turn[e], turning, tau, d)
                        if after[h]:
                            done[h] = True
                            ends[h, 0], ends[h, 1], ends[h, 2], ends[h, 3] = px, py, x, y
                    cx[h], cy[h], ax[h], ay[h] = x, y, px - x, py - y
                if after[a] and after[b]:
                    if seen[a, b]:
                        continue
                    seen[a, b] = True
                for k in range(segment.shape[0]):
                    f = segment[k]
                    least, fell = _nearer(least, (cx[a] + f * ax[a]) - (cx[b] + f * ax[b]),
                                          (cy[a] + f * ay[a]) - (cy[b] + f * ay[b]))
                    if fell and _below(least, bound):
                        witness[0], witness[1], witness[2] = g, a, b
                        return math.sqrt(least)
    return math.sqrt(least)


def _make(digest):
    @numba.njit(cache=True, nogil=True)
    def bounds_held(rows, rigid, g1, g2, g3, Tn, Tn2, Tn3, v_min, v_max, max_turn_rate,
                    max_torque, mbar_v, mbar_w, coriolis, wheel_radius, half_axle, max_heading,
                    margin, order, status):
        """``reform._feasible`` of the moves ``rows`` into ``status[rows]``: 1 if every bound
        holds at every grid instant (taken in ``order``, each move until one fails), 0 if one
        fails, 2 if the speed, turn-rate and torque bounds hold but a heading is within
        ``margin`` of ``max_heading`` (numpy's ``arctan2`` then decides).  ``rigid, g1, g2, g3
        (G, U, 2)`` are the frame's velocity and the duration-free rates, ``Tn, Tn2, Tn3 (U,)``
        the duration and its powers (numpy's), the bounds per move ``(U,)``.  The heading
        against the frame, ``angle(exp(i (arctan2(c1) - arctan2(rigid))))``, is the signed
        angle from ``rigid`` to ``c1``, ``atan2(cross, dot)``, to some 1e-15 rad for vectors
        that are not near zero (those are left to numpy too): ``margin`` (1e-9) keeps every
        decision the one numpy's numbers make."""
        assert digest
        for u in rows:
            state = 1
            for g in order:
                rx, ry = rigid[g, u, 0], rigid[g, u, 1]
                x1 = rx + g1[g, u, 0] / Tn[u]
                y1 = ry + g1[g, u, 1] / Tn[u]
                v, w, dv, dw = formation.reference_rates(
                    x1, y1, g2[g, u, 0] / Tn2[u], g2[g, u, 1] / Tn2[u], g3[g, u, 0] / Tn3[u],
                    g3[g, u, 1] / Tn3[u])
                right, left = control.wheel_torques(dv, dw, w, mbar_v, mbar_w, coriolis,
                                                    wheel_radius, half_axle)
                if not (v >= v_min[u] and v <= v_max[u] and abs(w) <= max_turn_rate[u]
                        and abs(right) <= max_torque and abs(left) <= max_torque):
                    state = 0
                    break
                if rx * rx + ry * ry < 1e-12 or x1 * x1 + y1 * y1 < 1e-12:
                    state = 2
                    continue
                heading = abs(math.atan2(rx * y1 - ry * x1, rx * x1 + ry * y1))
                if heading > max_heading + margin:
                    state = 0
                    break
                if heading >= max_heading - margin:
                    state = 2
            status[u] = state

    @numba.njit(cache=True, nogil=True)
    def stagger(rows, start, target, windows, move, base, turn, turning, d, clearance, samples,
                delays, segment, order, delay):
        """:func:`reform.stagger` of rows ``rows`` into ``delay (R, N)`` (zeros
        given)."""
        assert digest  # the sources' digest: in the closure, so in numba's cache key
        R, n = move.shape
        K, S = delays.shape[0], segment.shape[0]
        t = np.empty(samples)
        cand = np.empty(K)
        # each robot's segment points at each delay and grid instant, computed when first
        # visited: those after an early exit are not (the loops are written out here: a call
        # per instant would cost its arrays' reference counts)
        pts_x, pts_y = np.empty((n, K, samples, S)), np.empty((n, K, samples, S))
        # -1: not yet computed, 0 or 1: standing still at progress 0 or 1, 2: moving
        state = np.empty((n, K, samples), np.int8)
        ends = np.empty((n, 2, 4))  # each robot's points at progress 0 and 1, once computed
        known = np.empty((n, 2), np.bool_)
        low = np.empty(K)
        chosen = np.empty(n, np.int64)
        for r in rows:
            if n < 2:
                continue
            longest = move[r, 0]
            for i in range(1, n):
                longest = max(longest, move[r, i])
            if not longest > 0.0:
                continue
            for k in range(K):
                cand[k] = delays[k] * longest
            stop = longest + cand[K - 1]
            step = stop / (samples - 1)
            for g in range(samples):
                t[g] = g * step
            t[samples - 1] = stop
            state[:] = -1
            known[:] = False
            for i in range(n):
                chosen[i] = 0 if move[r, i] <= 0.0 else -1
            rank = np.argsort(-move[r], kind="mergesort")  # stable: the longest move first
            for q in range(n):
                i = rank[q]
                if not move[r, i] > 0.0:
                    continue
                some = False
                for j in range(n):
                    some = some or chosen[j] >= 0
                if not some:
                    chosen[i] = 0
                    continue
                # the delays tried: from no delay up, until one keeps clear; if none does, the
                # one that keeps farthest (np.argmax: the first of equal ones), by branch and
                # bound: first the delay whose least fell below the clearance at the largest
                # distance (likely far apart: a high bound for the others), then the others
                # from the last
                pick, k, climbing, most, opening, opened = -1, 0, True, -np.inf, -1, False
                wj, wg = -1, 0  # where the last least fell below its bound
                while k >= 0:
                    if not climbing and (low[k] < most or (k == opening and opened)):
                        k -= 1  # its least is below already, or known
                        continue
                    bound = clearance if climbing else most
                    # the least distance between robot i at delay k and every robot placed
                    # (at its delay), or, as soon as it is below bound, a number below it
                    near = np.inf
                    for jj in range(-1, n):  # the last robot and instant found below first
                        j = wj if jj < 0 else jj
                        if j < 0 or (jj >= 0 and j == wj):
                            continue
                        c = chosen[j]
                        if c < 0:
                            continue
                        least = np.inf
                        seen = 0  # the pairs of still states met (bits): the same points
                        for p in range(-1, order.shape[0]):  # the instants, coarse to fine
                            if p < 0 and j != wj:
                                continue
                            g = wg if p < 0 else order[p]
                            for w in range(2):  # robot i's points there, robot j's
                                h, kh = (i, k) if w == 0 else (j, c)
                                if state[h, kh, g] >= 0:
                                    continue
                                m = move[r, h]
                                v = (t[g] - cand[kh]) / max(m, 1e-9)
                                v = v if v > 0.0 else 0.0  # np.clip(v, 0, 1)
                                v = v if v < 1.0 else 1.0
                                frac = v if m > 0.0 else 1.0
                                end = 0 if frac == 0.0 else (1 if frac == 1.0 else -1)
                                if end >= 0 and known[h, end]:  # standing still
                                    px, py = ends[h, end, 0], ends[h, end, 1]
                                    cx, cy = ends[h, end, 2], ends[h, end, 3]
                                else:
                                    px, py, cx, cy = _point(
                                        start[r, h, 0], start[r, h, 1], target[r, h, 0],
                                        target[r, h, 1], windows[r, h, 0, 0],
                                        windows[r, h, 0, 1], windows[r, h, 1, 0],
                                        windows[r, h, 1, 1], m, base[r, h, 0], base[r, h, 1],
                                        turn[r], turning, frac, d)
                                    if end >= 0:
                                        known[h, end] = True
                                        ends[h, end, 0], ends[h, end, 1] = px, py
                                        ends[h, end, 2], ends[h, end, 3] = cx, cy
                                ax, ay = px - cx, py - cy
                                for s in range(S):
                                    f = segment[s]
                                    pts_x[h, kh, g, s] = cx + f * ax
                                    pts_y[h, kh, g, s] = cy + f * ay
                                state[h, kh, g] = end if end >= 0 else 2
                            si, sj = state[i, k, g], state[j, c, g]
                            if si < 2 and sj < 2:  # both still: seen, their distances are
                                bit = 1 << (2 * si + sj)  # the least already (or NaN, gone)
                                if seen & bit:
                                    continue
                                seen |= bit
                            below = False
                            for s in range(S):
                                least, fell = _nearer(least, pts_x[i, k, g, s] - pts_x[j, c, g, s],
                                                      pts_y[i, k, g, s] - pts_y[j, c, g, s])
                                if fell and _below(least, bound):
                                    below = True
                                    break
                            if below:
                                wj, wg = j, g
                                break
                        near = _nan_min(near, math.sqrt(least))
                        if not near >= bound:
                            break
                    if climbing:
                        low[k] = near  # each delay's least distance, or a number above it
                        if near >= clearance:
                            pick = k
                            break
                        k += 1
                        if k == K:
                            climbing, opening = False, K - 1
                            for h in range(K - 2, -1, -1):
                                if low[h] > low[opening]:
                                    opening = h
                            k = opening
                    else:
                        # computed to the end: exact (equal ones: the first delay)
                        if near > most or (near == most and k < pick):
                            most, pick = near, k
                        if k == opening and not opened:
                            opened, k = True, K - 1
                        else:
                            k -= 1
                chosen[i] = pick
            for i in range(n):
                delay[r, i] = cand[chosen[i]]

    @numba.njit(cache=True, nogil=True)
    def choose(rows, start, target, windows, duration, total, base, turn, turning, d, grid, segment,
               order, clearance, min_clearance, best, sep):
        """For each row ``e`` of ``rows``, ``reform._best`` of the candidates' separations into
        ``best[e]`` and the chosen one's separation into ``sep[best[e], e]``: the clear
        candidate (``>= clearance[e]``) of least total duration (the first of equal ones),
        else the first of those that keep ``min_clearance[e]`` by their score ``1e4 + total``,
        else the first of least score ``1e6 - 1e3 separation + total / 1e3``; separations are
        computed only as far as that needs.  Where the totals are too long for those scores
        to order the tiers (or a separation is NaN), ``best[e] = -1`` and every candidate's
        separation is in ``sep[:, e]``."""
        assert digest
        C, E, N = duration.shape
        cx, cy, ax, ay = np.empty(N), np.empty(N), np.empty(N), np.empty(N)
        visit, after, done = np.empty(N, np.int64), np.empty(N, np.bool_), np.empty(N, np.bool_)
        ends, seen, witness = np.empty((N, 4)), np.empty((N, N), np.bool_), np.empty(3, np.int64)
        low = np.empty(C)  # each candidate's separation, or a number above it below clearance
        near_score = np.empty(C)
        for e in rows:
            best[e] = -1
            witness[0] = -1
            longest = total[0, e]
            for c in range(C):
                longest = max(longest, total[c, e])
                near_score[c] = 1e4 + total[c, e]
            # every clear score (total) is below every near one (1e4 + total), and those below
            # every other (1e6 - 1e3 separation + total / 1e3, separation < min_clearance)
            if longest < 1e4 and 1e4 + longest < 1e6 - 1e3 * min_clearance[e]:
                for c in np.argsort(total[:, e], kind="mergesort"):
                    low[c] = _separation(c, e, start, target, windows, duration, total, base,
                                         turn, turning, d, grid, segment, clearance[e], order, cx,
                                         cy, ax, ay, visit, after, done, ends, seen,
                                         witness)
                    if low[c] >= clearance[e]:
                        best[e], sep[c, e] = c, low[c]
                        break
                if best[e] >= 0:
                    continue
                for c in np.argsort(near_score, kind="mergesort"):
                    if low[c] < min_clearance[e]:  # below it already
                        continue
                    s = _separation(c, e, start, target, windows, duration, total, base,
                                    turn, turning, d, grid, segment, min_clearance[e], order, cx,
                                    cy, ax, ay, visit, after, done, ends, seen, witness)
                    if s >= min_clearance[e]:
                        best[e], sep[c, e] = c, s
                        break
                    low[c] = s  # (a number above its separation: below low[c])
                if best[e] >= 0:
                    continue
                # none keeps min_clearance: the least score 1e6 - 1e3 separation + total / 1e3
                # (np.argmin: the first of equal ones), by branch and bound from the largest
                # bound on the separation.  A candidate whose separation is below that of equal
                # score to the least so far, less 1e-6 m (1e-3 in the score, against rounding
                # errors of some 1e-10), scores above it: its separation is left undone.
                most, least_score, pick, nan = -np.inf, np.inf, -1, False
                for c in np.argsort(-low, kind="mergesort"):
                    if pick >= 0:
                        most = (1e6 + total[c, e] * 1e-3 - least_score) * 1e-3 - 1e-6
                        if low[c] < most:
                            continue
                    s = _separation(c, e, start, target, windows, duration, total, base,
                                    turn, turning, d, grid, segment, most, order, cx, cy, ax,
                                    ay, visit, after, done, ends, seen, witness)
                    if s != s:
                        nan = True
                        break
                    if s >= most:  # computed to the end: exact
                        score = 1e6 - s * 1e3 + total[c, e] * 1e-3
                        if score < least_score or (score == least_score and c < pick):
                            least_score, pick, sep[c, e] = score, c, s
                if not nan:
                    best[e] = pick
                    continue
            for c in range(C):
                sep[c, e] = _separation(c, e, start, target, windows, duration, total, base,
                                        turn, turning, d, grid, segment, -np.inf, order, cx, cy, ax,
                                        ay, visit, after, done, ends, seen, witness)

    @numba.njit(cache=True, nogil=True)
    def curve(rows, start, target, windows, base, turn, turning, grid, rigid, g1, g2, g3):
        """``reform._curve`` of the moves ``rows`` over ``grid`` (``start, target, base
        (U, 2)``, ``windows (U, 4)`` = ``[axis, (begin, end)]``, ``turn (U,)``): the frame's
        velocity ``rigid`` and the rates ``g1, g2, g3`` into ``(G, U, 1, 2)``
        (:func:`reform.axis_curve` per axis)."""
        assert digest
        for u in rows:
            for g in range(grid.shape[0]):
                cx, rx1, rx2, rx3 = _axis_curve(start[u, 0], target[u, 0], windows[u, 0],
                                                windows[u, 1], grid[g])
                cy, ry1, ry2, ry3 = _axis_curve(start[u, 1], target[u, 1], windows[u, 2],
                                                windows[u, 3], grid[g])
                if turning:
                    rigid[g, u, 0, 0] = base[u, 0] - turn[u] * cy
                    rigid[g, u, 0, 1] = base[u, 1] + turn[u] * cx
                else:
                    rigid[g, u, 0, 0] = base[u, 0] + 0.0 * cx
                    rigid[g, u, 0, 1] = base[u, 1] + 0.0 * cy
                g1[g, u, 0, 0], g1[g, u, 0, 1] = rx1, ry1
                g2[g, u, 0, 0], g2[g, u, 0, 1] = rx2, ry2
                g3[g, u, 0, 0], g3[g, u, 0, 1] = rx3, ry3

    return stagger, choose, bounds_held, curve


# closures over the formulas' one digest (backends/numba/__init__.py), as kernels' drivers are
stagger, choose, bounds_held, curve = _make(FORMULAS)


def run(kernel, count, *args):
    """``kernel(rows, *args)`` for rows ``0 .. count - 1``, in shares over threads
    (``kernels.run_shares``; each row is computed by one thread, so the bits are the same for
    any count), in one call for few rows."""
    threads = kernels.workers(count // 4)
    every = np.arange(count)
    kernels.run_shares(kernel, [every[k::threads] for k in range(threads)], *args)
