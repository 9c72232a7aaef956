"""The barrier filter of ``safety.py`` compiled (numba): one loop over environments and robots.

:func:`formation_env.core.safety.filter_torque` defines the numbers; this is its accelerator, used
when numba is installed (the ``fast`` extra) and the batch is large enough to pay for it.  The
same equations in the same order, per robot: the pair barriers, the ``K`` most critical
neighbours, the closed-form 2-D QP by its KKT candidates, the least-violation fallback by
bisection.  Not bit for bit (numpy sums and ``argpartition`` order differ); ``tests/
test_safety.py`` checks the two agree to 1e-9.  At B = 1024 of the paper's three robots numpy
spends ~60 ms per call, this ~1 ms.
"""

from __future__ import annotations

import math

import numba
import numpy as np

_jit = numba.njit(cache=True, nogil=True)
ITERATIONS = 16  # bisection steps of the least-violation fallback (safety.py: the same)


@_jit
def _pair(dpx, dpy, dvx, dvy, distance, braking, gain):
    """``h`` and ``b`` of :func:`formation_env.core.safety.pair_barrier` for one pair."""
    r = math.sqrt(dpx * dpx + dpy * dpy)
    safe_r = max(r, 1e-9)
    rdot = (dpx * dvx + dpy * dvy) / safe_r
    A = 2.0 * braking
    root = math.sqrt(2.0 * A * max(r - distance, 1e-6))
    if r > distance:
        h = root + rdot
    else:
        h = -math.sqrt(2.0 * A * max(distance - r, 0.0)) + rdot
    b = gain * h * h * h * r + A * rdot * r / root + (dvx * dvx + dvy * dvy) - rdot * rdot
    return h, b


@_jit
def _inside(G, g, m, x, y):
    for k in range(m):
        if G[k, 0] * x + G[k, 1] * y > g[k] + 1e-9 * (1.0 + abs(g[k])):
            return False
    return True


@_jit
def _qp(ax, ay, G, g, m, violated):
    """:func:`formation_env.core.safety.solve_qp_2d` for one robot: rows ``G[:m]``, bounds
    ``g[:m]``, scratch ``violated (>= m,)``; returns ``(x, y, feasible)``.  Only candidates on
    a line the nominal point violates are tried: at the minimiser ``a - x`` lies in the cone of
    the active rows, so if ``a`` kept all of them it would be ``x`` itself."""
    any_violated = False
    for k in range(m):
        violated[k] = G[k, 0] * ax + G[k, 1] * ay > g[k] + 1e-9 * (1.0 + abs(g[k]))
        any_violated |= violated[k]
    if not any_violated:  # the nominal point itself: nothing is nearer
        return ax, ay, True
    best, bx, by = np.inf, ax, ay
    for k in range(m):  # projections on each violated line
        if not violated[k]:
            continue
        n2 = max(G[k, 0] * G[k, 0] + G[k, 1] * G[k, 1], 1e-30)
        sl = (G[k, 0] * ax + G[k, 1] * ay - g[k]) / n2
        x, y = ax - sl * G[k, 0], ay - sl * G[k, 1]
        cost = (x - ax) ** 2 + (y - ay) ** 2
        if cost < best and _inside(G, g, m, x, y):
            best, bx, by = cost, x, y
    for k in range(m):  # vertices of each pair of lines, one of them violated
        nk = max(G[k, 0] * G[k, 0] + G[k, 1] * G[k, 1], 1e-30)
        for l_ in range(k + 1, m):
            if not (violated[k] or violated[l_]):
                continue
            det = G[k, 0] * G[l_, 1] - G[k, 1] * G[l_, 0]
            nl = max(G[l_, 0] * G[l_, 0] + G[l_, 1] * G[l_, 1], 1e-30)
            if not abs(det) > 1e-12 * math.sqrt(nk * nl):
                continue
            x = (g[k] * G[l_, 1] - g[l_] * G[k, 1]) / det
            y = (G[k, 0] * g[l_] - G[l_, 0] * g[k]) / det
            cost = (x - ax) ** 2 + (y - ay) ** 2
            if cost < best and _inside(G, g, m, x, y):
                best, bx, by = cost, x, y
    return bx, by, best < np.inf


@_jit
def filter_torque(state, torque, mbar_v, mbar_w, coriolis, wheel_radius, half_axle,
                  torque_limit, d, lookahead, distance, braking, gain, neighbours,
                  max_speed, max_turn_rate, limit_gain, disturbance, has_disturbance):
    """Compiled :func:`formation_env.core.safety.filter_torque`: returns the safe torques
    ``(B, N, 2)``, ``correction (B, N)``, ``infeasible (B, N)`` and ``h_min (B,)``."""
    B, N = state.shape[0], state.shape[1]
    out = np.empty((B, N, 2))
    correction = np.empty((B, N))
    infeasible = np.zeros((B, N), np.bool_)
    h_min = np.full(B, np.inf)
    qx, qy = np.empty(N), np.empty(N)
    wx, wy = np.empty(N), np.empty(N)
    cs, sn = np.empty(N), np.empty(N)
    K = min(neighbours, N - 1)
    G = np.empty((K + 6, 2))
    g = np.empty(K + 6)
    hs, bs = np.empty(max(N - 1, 1)), np.empty(max(N - 1, 1))
    js = np.empty(max(N - 1, 1), np.int64)
    H, Bp = np.empty((N, N)), np.empty((N, N))
    g0 = np.empty(K + 6)
    violated = np.empty(K + 6, np.bool_)
    half_r = 0.5 * wheel_radius
    back = d - lookahead
    l = lookahead
    for e in range(B):
        for i in range(N):
            c, s = math.cos(state[e, i, 2]), math.sin(state[e, i, 2])
            cs[i], sn[i] = c, s
            v, w = state[e, i, 3], state[e, i, 4]
            qx[i], qy[i] = state[e, i, 0] - back * c, state[e, i, 1] - back * s
            dw = l * w
            wx[i], wy[i] = v * c - dw * s, v * s + dw * c
        for i in range(N):  # h and b are symmetric in the pair: computed once
            for j in range(i + 1, N):
                h, b = _pair(qx[i] - qx[j], qy[i] - qy[j], wx[i] - wx[j], wy[i] - wy[j],
                             distance, braking, gain)
                H[i, j] = H[j, i] = h
                Bp[i, j] = Bp[j, i] = b
                h_min[e] = min(h_min[e], h)
        for i in range(N):
            c, s = cs[i], sn[i]
            v, w = state[e, i, 3], state[e, i, 4]
            # tau = M a + tau0: eq (19) of u_v = a_h + l w^2, u_w = (a_n - v w) / l
            f_v0 = mbar_v * (l * w * w) + coriolis * w * w
            f_w0 = mbar_w * (-v * w / l)
            t0r, t0l = half_r * (f_v0 + f_w0 / half_axle), half_r * (f_v0 - f_w0 / half_axle)
            kv, kw = half_r * mbar_v, half_r * mbar_w / (l * half_axle)
            # columns: d tau / d a_x, d tau / d a_y (a_h = c ax + s ay, a_n = -s ax + c ay)
            m00, m01 = kv * c - kw * s, kv * s + kw * c  # right wheel
            m10, m11 = kv * c + kw * s, kv * s - kw * c  # left wheel
            tr = min(max(torque[e, i, 0], -torque_limit), torque_limit)
            tl = min(max(torque[e, i, 1], -torque_limit), torque_limit)
            # the nominal acceleration of Q (eq 14 of the torque)
            u_v = ((tr + tl) / wheel_radius - coriolis * w * w) / mbar_v
            u_w = (half_axle * (tr - tl) / wheel_radius) / mbar_w
            a_h, a_n = u_v - l * w * w, v * w + l * u_w
            ax, ay = c * a_h - s * a_n, s * a_h + c * a_n
            ex, ey = 0.0, 0.0
            if has_disturbance:
                eh, en = disturbance[e, i, 0], l * disturbance[e, i, 1]
                ex, ey = c * eh - s * en, s * eh + c * en
            n = 0
            for j in range(N):
                if j == i:
                    continue
                hs[n], bs[n], js[n] = H[i, j], Bp[i, j], j
                n += 1
            # the K smallest h (selection; ties in index order)
            m = 0
            for _ in range(K):
                best = 0
                for q in range(1, n):
                    if hs[q] < hs[best]:
                        best = q
                j = js[best]
                dpx, dpy = qx[i] - qx[j], qy[i] - qy[j]
                G[m, 0], G[m, 1] = -dpx, -dpy
                g[m] = 0.5 * bs[best] + (dpx * ex + dpy * ey)
                hs[best] = np.inf
                m += 1
            # speed and spin limits (first-order barriers, relaxed with the pairs)
            G[m, 0], G[m, 1] = 2.0 * v * c, 2.0 * v * s
            g[m] = limit_gain * (max_speed * max_speed - v * v) - 2.0 * v * l * w * w
            G[m + 1, 0], G[m + 1, 1] = (2.0 * w / l) * -s, (2.0 * w / l) * c
            g[m + 1] = limit_gain * (max_turn_rate * max_turn_rate - w * w) + 2.0 * w * v * w / l
            m += 2
            pairs = m
            for sign in (1.0, -1.0):
                G[m, 0], G[m, 1] = sign * m00, sign * m01
                g[m] = torque_limit - sign * t0r
                G[m + 1, 0], G[m + 1, 1] = sign * m10, sign * m11
                g[m + 1] = torque_limit - sign * t0l
                m += 2
            if _inside(G, g, m, ax, ay):  # safe as it is: the torque passes exactly
                out[e, i, 0], out[e, i, 1] = tr, tl
                correction[e, i] = 0.0
                continue
            x, y, ok = _qp(ax, ay, G, g, m, violated)
            if not ok:  # least violation: relax the pair rows by a common t |dp|
                infeasible[e, i] = True
                det = m00 * m11 - m01 * m10
                x0 = (-t0r * m11 + t0l * m01) / det  # zero torque
                y0 = (-m00 * t0l + m10 * t0r) / det
                hi = 0.0
                for k in range(pairs):
                    nk = max(math.sqrt(G[k, 0] ** 2 + G[k, 1] ** 2), 1e-30)
                    hi = max(hi, (G[k, 0] * x0 + G[k, 1] * y0 - g[k]) / nk)
                hi += 1e-9
                lo = 0.0
                x, y = x0, y0
                g0[:m] = g[:m]
                for _ in range(ITERATIONS):
                    t = 0.5 * (lo + hi)
                    for k in range(pairs):
                        g[k] = g0[k] + t * max(math.sqrt(G[k, 0] ** 2 + G[k, 1] ** 2), 1e-30)
                    xt, yt, okt = _qp(ax, ay, G, g, m, violated)
                    if okt:
                        x, y, hi = xt, yt, t
                    else:
                        lo = t
            ur = min(max(m00 * x + m01 * y + t0r, -torque_limit), torque_limit)
            ul = min(max(m10 * x + m11 * y + t0l, -torque_limit), torque_limit)
            out[e, i, 0], out[e, i, 1] = ur, ul
            correction[e, i] = math.sqrt((ur - tr) ** 2 + (ul - tl) ** 2) / torque_limit
    return out, correction, infeasible, h_min
