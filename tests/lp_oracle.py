"""Test oracle: the minimum move time from a linear program over piecewise-constant snap.

Time is cut into ``n`` equal steps with constant snap each; the chain of four integrators
is discretised exactly, the velocity, acceleration and jerk bounds hold at every grid
point, and the end state is the target at rest. For a candidate duration T the LP
maximises the distance reachable (rescaled so that every candidate uses the same
matrices); the smallest T whose maximum reaches the move's length is the bound, found by
bisection-safeguarded secant on T. HiGHS solves the LPs.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np
from scipy.optimize import linprog


@cache
def _matrices(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Lower-triangular Toeplitz maps from unit-horizon snap steps to x, v, a, j at grid points."""
    h = 1.0 / n
    k = np.arange(1, n + 1)[:, None]  # grid point index 1..n
    i = np.arange(n)[None, :]  # step index 0..n-1
    m = (k - i).astype(float)
    on = m >= 1.0
    mp = np.where(on, m, 1.0)
    x = np.where(on, h**4 * (mp**4 - (mp - 1.0) ** 4) / 24.0, 0.0)
    v = np.where(on, h**3 * (mp**3 - (mp - 1.0) ** 3) / 6.0, 0.0)
    a = np.where(on, h**2 * (mp**2 - (mp - 1.0) ** 2) / 2.0, 0.0)
    j = np.where(on, h, 0.0)
    return x, v, a, j


def max_distance(
    duration: float, length: float, limits: tuple[float, float, float, float], n: int
) -> float:
    """Largest distance (in units of ``length``) a rest-to-rest move of ``duration`` can cover."""
    vmax, amax, jmax, smax = limits
    x, v, a, j = _matrices(n)
    t = duration
    vb, ab = vmax * t / length, amax * t**2 / length
    jb, sb = jmax * t**3 / length, smax * t**4 / length
    inner = slice(0, n - 1)
    a_ub = np.vstack([v[inner], -v[inner], a[inner], -a[inner], j[inner], -j[inner]])
    b_ub = np.concatenate(
        [np.full(n - 1, vb)] * 2 + [np.full(n - 1, ab)] * 2 + [np.full(n - 1, jb)] * 2
    )
    a_eq = np.vstack([v[-1], a[-1], j[-1]])
    b_eq = np.zeros(3)
    res = linprog(
        -x[-1], A_ub=a_ub, b_ub=b_ub, A_eq=a_eq, b_eq=b_eq, bounds=[(-sb, sb)] * n, method="highs"
    )
    if res.status != 0:
        raise RuntimeError(f"LP failed at T={duration}: {res.message}")
    return float(-res.fun)


@dataclass(frozen=True)
class LpBound:
    duration: float
    evaluations: int


def lp_min_time(
    length: float,
    limits: tuple[float, float, float, float],
    t_hi: float,
    n: int = 400,
    rel_tol: float = 2e-5,
) -> LpBound:
    """Smallest T (s) at which the LP reaches ``length`` (m); ``t_hi`` must be feasible-ish."""
    evals = 0
    hi = t_hi
    d_hi = max_distance(hi, length, limits, n)
    evals += 1
    while d_hi < 1.0:
        hi *= 1.2
        d_hi = max_distance(hi, length, limits, n)
        evals += 1
    lo, d_lo = 0.0, 0.0
    while hi - lo > rel_tol * hi:
        # secant on the smooth distance curve, kept inside the bracket's middle 80 %
        guess = lo + (1.0 - d_lo) * (hi - lo) / (d_hi - d_lo)
        width = hi - lo
        mid = min(max(guess, lo + 0.1 * width), hi - 0.1 * width)
        d = max_distance(mid, length, limits, n)
        evals += 1
        if d >= 1.0:
            hi, d_hi = mid, d
        else:
            lo, d_lo = mid, d
    return LpBound(hi, evals)
