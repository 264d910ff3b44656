"""Small, allocation-free root finders for the planner (pure floats)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence


def poly_root_increasing(coeffs: Sequence[float], target: float) -> float:
    """The root t >= 0 of sum(c_k t^k) = target for non-negative coefficients.

    Such a polynomial is convex and increasing on t >= 0, so Newton's method started
    above the root descends monotonically onto it; stop when it no longer moves.
    """
    rest = target - coeffs[0]
    if rest <= 0.0:
        return 0.0
    hi = math.inf
    for k in range(1, len(coeffs)):
        if coeffs[k] > 0.0:
            hi = min(hi, (rest / coeffs[k]) ** (1.0 / k))
    t = hi
    n = len(coeffs)
    for _ in range(200):
        p = coeffs[n - 1]
        dp = 0.0
        for k in range(n - 2, -1, -1):
            dp = dp * t + p
            p = p * t + coeffs[k]
        if dp <= 0.0:
            break
        step = (p - target) / dp
        if not step > 0.0:
            break
        t_new = t - step
        if t_new >= t or t_new < 0.0:
            t = max(t_new, 0.0)
            break
        t = t_new
    return t


def solve_increasing(
    f: Callable[[float], float], target: float, lo: float, hi: float, f_lo: float, f_hi: float
) -> float:
    """x in [lo, hi] with f(x) = target for increasing f, given f(lo) <= target <= f(hi).

    Illinois false position with a bisection guard: superlinear on smooth pieces, never
    leaves the bracket, and stops at float resolution.
    """
    if target <= f_lo:
        return lo
    if target >= f_hi:
        return hi
    g_lo = f_lo - target
    g_hi = f_hi - target
    side = 0
    for _ in range(200):
        if hi - lo <= 4e-16 * max(abs(hi), abs(lo)):
            break
        x = hi - g_hi * (hi - lo) / (g_hi - g_lo)
        if not lo < x < hi:
            x = 0.5 * (lo + hi)
        g = f(x) - target
        if g == 0.0:
            return x
        if g < 0.0:
            lo, g_lo = x, g
            if side == -1:
                g_hi *= 0.5
            side = -1
        else:
            hi, g_hi = x, g
            if side == 1:
                g_lo *= 0.5
            side = 1
    return lo if -g_lo < g_hi else hi
