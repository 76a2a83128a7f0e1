"""Compiled dense linear algebra of the controllers' QP layer.

Kept in one file, and calling nothing compiled elsewhere, because numba's on-disk cache is
invalidated per source file (a caller could otherwise keep a stale copy of its callee).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy")
def kkt_solve(H, g, C, d, kkt, sol):
    """Solve [[H, C^T], [C, 0]] [x; lam] = [-g; d] by LU with partial pivoting, in place.

    ``kkt`` is an (n + m, n + m) workspace, ``sol`` (n + m,) receives (x, lam). Returns the
    smallest pivot relative to the largest entry of the KKT matrix, a cheap singularity
    indicator: it is ~1e-16 or 0 when C is row-rank deficient (an exactly dependent row
    eliminates to round-off), and it is returned before the back substitution when a pivot
    is exactly zero (sol is then undefined).
    """
    n = H.shape[0]
    m = C.shape[0]
    size = n + m
    for i in range(n):
        for j in range(n):
            kkt[i, j] = H[i, j]
        for j in range(m):
            kkt[i, n + j] = C[j, i]
        sol[i] = -g[i]
    for i in range(m):
        for j in range(n):
            kkt[n + i, j] = C[i, j]
        for j in range(m):
            kkt[n + i, n + j] = 0.0
        sol[n + i] = d[i]
    return _lu_solve(kkt, sol, size)


@njit(cache=True, error_model="numpy")
def _lu_solve(kkt, sol, size):
    """Solve kkt[:size, :size] z = sol[:size] in place by LU with partial pivoting.

    Returns the smallest pivot relative to the largest entry (0 on an exactly zero pivot).
    """
    scale = 0.0
    for i in range(size):
        for j in range(size):
            a = abs(kkt[i, j])
            if a > scale:
                scale = a
    if scale == 0.0:
        return 0.0
    min_ratio = np.inf
    for k in range(size):
        p = k
        best = abs(kkt[k, k])
        for i in range(k + 1, size):
            a = abs(kkt[i, k])
            if a > best:
                best = a
                p = i
        ratio = best / scale
        if ratio < min_ratio:
            min_ratio = ratio
        if best == 0.0:
            return 0.0
        if p != k:
            for j in range(size):
                tmp = kkt[k, j]
                kkt[k, j] = kkt[p, j]
                kkt[p, j] = tmp
            tmp = sol[k]
            sol[k] = sol[p]
            sol[p] = tmp
        pivot = kkt[k, k]
        for i in range(k + 1, size):
            factor = kkt[i, k] / pivot
            if factor != 0.0:
                for j in range(k + 1, size):
                    kkt[i, j] -= factor * kkt[k, j]
                sol[i] -= factor * sol[k]
    for i in range(size - 1, -1, -1):
        acc = sol[i]
        for j in range(i + 1, size):
            acc -= kkt[i, j] * sol[j]
        sol[i] = acc / kkt[i, i]
    return min_ratio


@njit(cache=True, error_model="numpy")
def working_set_solve(H, g, C, d, G, lo, up, side, tol, kkt, sol, x, y, info):
    """KKT point of a working set of min 1/2 x'Hx + g'x s.t. C x = d, lo <= G x <= up.

    The rows of G with ``side`` != 0 are held at their bound (+1 upper, -1 lower).
    Fills x (n,) and y (n_eq + n_in,) with H x + g + C'y_eq + G'y_in = 0 (y_in = 0 off the
    working set). ``info`` receives: [0] the smallest relative LU pivot, [1] the inactive row
    violating its bounds the most beyond tol (1 + max|G x|), or -1, [2] the working-set row
    whose multiplier has the wrong sign the most beyond tol (1 + max|y|), or -1.
    """
    n = H.shape[0]
    n_eq = C.shape[0]
    n_in = G.shape[0]
    k = 0
    for i in range(n_in):
        if side[i] != 0:
            k += 1
    m = n_eq + k
    size = n + m
    for i in range(size):
        for j in range(size):
            kkt[i, j] = 0.0
    for i in range(n):
        for j in range(n):
            kkt[i, j] = H[i, j]
        sol[i] = -g[i]
    for r in range(n_eq):
        for j in range(n):
            kkt[n + r, j] = C[r, j]
            kkt[j, n + r] = C[r, j]
        sol[n + r] = d[r]
    r = n_eq
    for i in range(n_in):
        if side[i] != 0:
            for j in range(n):
                kkt[n + r, j] = G[i, j]
                kkt[j, n + r] = G[i, j]
            sol[n + r] = up[i] if side[i] > 0 else lo[i]
            r += 1
    info[0] = _lu_solve(kkt, sol, size)
    info[1] = -1.0
    info[2] = -1.0
    for j in range(n):
        x[j] = sol[j]
    y_scale = 0.0
    for r in range(n_eq):
        y[r] = sol[n + r]
        y_scale = max(y_scale, abs(y[r]))
    r = n_eq
    for i in range(n_in):
        if side[i] != 0:
            y[n_eq + i] = sol[n + r]
            r += 1
        else:
            y[n_eq + i] = 0.0
        y_scale = max(y_scale, abs(y[n_eq + i]))
    gx_scale = 0.0
    worst = -np.inf
    worst_row = -1
    for i in range(n_in):
        gx = 0.0
        for j in range(n):
            gx += G[i, j] * x[j]
        gx_scale = max(gx_scale, abs(gx))
        if side[i] == 0:
            violation = max(gx - up[i], lo[i] - gx)
            if violation > worst:
                worst = violation
                worst_row = i
    if worst_row >= 0 and worst > tol * (1.0 + gx_scale):
        info[1] = worst_row
    worst = -np.inf
    worst_row = -1
    for i in range(n_in):
        if side[i] != 0:
            wrong = -y[n_eq + i] * side[i]
            if wrong > worst:
                worst = wrong
                worst_row = i
    if worst_row >= 0 and worst > tol * (1.0 + y_scale):
        info[2] = worst_row
