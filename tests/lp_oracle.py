"""Test oracle: the minimum move time from a linear program over piecewise-constant snap.

Time is cut into ``n`` equal steps with constant snap each; the chain of four integrators
is discretised exactly, the velocity, acceleration and jerk bounds hold at every grid
point, and the end state is the target at rest. For a candidate duration T the LP
maximises the distance reachable (rescaled so that every candidate uses the same
matrices); the smallest T whose maximum reaches the move's length is the bound, found by
bisection-safeguarded secant on T. HiGHS solves the LPs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache

import numpy as np
from scipy.optimize import linprog

from dmcd.trajectory import Limits, Trajectory, plan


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


def max_distance_dense(
    duration: float, length: float, limits: tuple[float, float, float, float], n: int
) -> float:
    """Largest distance (in units of ``length``) a rest-to-rest move of ``duration`` can cover.

    The dense form: the snap steps are the only variables, the grid points' v, a, j their
    Toeplitz images (n^2 nonzeros). ``max_distance`` solves the same LP sparsely.
    """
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


def max_distance(
    duration: float, length: float, limits: tuple[float, float, float, float], n: int
) -> float:
    """Largest distance (in units of ``length``) a rest-to-rest move of ``duration`` can cover.

    The LP of ``max_distance_dense`` (n equal steps, the bounds at grid points 1..n-1, rest
    at n) in the sparse form of ``extreme_rest_position``: the states at grid points are
    variables too, tied by the one-step maps, so the matrix has ~10 n nonzeros, not n^2.
    """
    ext = extreme_rest_position(duration, (0.0, 0.0, 0.0, 0.0), limits, n, 1.0, uniform=True)
    if ext is None:  # cannot happen: zero snap throughout is feasible
        raise RuntimeError(f"LP infeasible at rest at T={duration}")
    return ext / length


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
    dense: bool = False,
) -> LpBound:
    """Smallest T (s) at which the LP reaches ``length`` (m); ``t_hi`` must be feasible-ish.

    ``dense``: solve each LP in the dense form (``max_distance_dense``), the reference the
    sparse form is checked against (tests/test_from_state_lp.py).
    """
    reach = max_distance_dense if dense else max_distance
    evals = 0
    hi = t_hi
    d_hi = reach(hi, length, limits, n)
    evals += 1
    while d_hi < 1.0:
        hi *= 1.2
        d_hi = reach(hi, length, limits, n)
        evals += 1
    lo, d_lo = 0.0, 0.0
    while hi - lo > rel_tol * hi:
        # secant on the smooth distance curve, kept inside the bracket's middle 80 %
        guess = lo + (1.0 - d_lo) * (hi - lo) / (d_hi - d_lo)
        width = hi - lo
        mid = min(max(guess, lo + 0.1 * width), hi - 0.1 * width)
        d = reach(mid, length, limits, n)
        evals += 1
        if d >= 1.0:
            hi, d_hi = mid, d
        else:
            lo, d_lo = mid, d
    return LpBound(hi, evals)


# -- from a moving state ----------------------------------------------------------------
#
# The state is (x0, v0, a0, j0) instead of rest, so the free response of the initial state
# enters every grid point. A sparse formulation keeps this fast: the snap u_k of each step
# (in units of smax) and the states (v, a, j) at grid points 1..n, each in units of its own
# bound, are the variables, tied by the exact one-step maps of the chain; the bounds at grid
# points are variable bounds, rest at the end fixes the last state, and the end position is
# a linear objective.
#
# The grid is not uniform. A uniform grid rounds every snap switch to a step of T / n, and
# a move that cruises for long (T >> its transients) then loses up to a step per switch:
# 0.25 % at n = 300 on a reversal from a cruise. So when T is long against the transient
# time scale tau = vmax/amax + amax/jmax + jmax/smax (+ the state's own stop), 40 % of the
# steps go to each end zone of length 2.5 tau (plus the state's) and 20 % to the middle,
# where the optimum cruises (at |v| = vmax, or coasting between switches far apart).
#
# Feasibility in T. For fixed T the LP's feasible set is convex, so the positions reachable
# at rest at time T form an interval [x_min(T), x_max(T)] (two LPs). In continuous time the
# intervals are nested (a move at rest at T can wait there), so "x1 reachable by T" is
# monotone in T and the bound is the smallest T with x_min(T) <= x1 <= x_max(T); below the
# minimum time to reach rest at all the LP is infeasible. On a grid the nesting holds only
# up to the grid's own small effect, so the search keeps a bracket [lo, hi] whose hi is
# verified feasible on both sides and whose lo is infeasible: the result is a feasible T of
# the LP with an infeasible one within rel_tol below it.
#
# Conditioning. When x1 is where the state's own optimal continuation comes to rest (the old
# target, late on the old move), the interval opens very slowly above the minimum time to
# rest: x_max(T) - x1 ~ (T - T*)^k with k large, so a 1e-8 m error of the grid moves the
# bound by percent (the remainder of Figure 3's move from 80 % of it: +2.9 % at n = 300).
# Targets a finite distance from that natural stop are well conditioned: on the test cases
# the bound at n = 300 is within 0.05 % of n = 600.

Limits4 = tuple[float, float, float, float]
_TIGHT: dict[str, object] = {
    "primal_feasibility_tolerance": 1e-10,
    "dual_feasibility_tolerance": 1e-10,
}
_SOLVERS: tuple[tuple[str, dict[str, object]], ...] = (
    ("highs", _TIGHT),
    ("highs", {**_TIGHT, "presolve": False}),
    ("highs-ipm", {}),
)
X_NOISE = 1e-8
"""Relative position error (of vmax T + |x1 - x0|) below which a gap counts as closed."""
State4 = tuple[float, float, float, float]


def step_ratios(duration: float, state: State4, limits: Limits4, n: int) -> np.ndarray:
    """Step lengths of the grid over ``duration`` in units of T / n (they sum to n)."""
    vmax, amax, jmax, smax = limits
    _x0, v0, a0, j0 = state
    tau = vmax / amax + amax / jmax + jmax / smax
    lead = 2.5 * tau + abs(v0) / amax + abs(a0) / jmax + abs(j0) / smax
    tail = 2.5 * tau
    n_end = (2 * n) // 5
    n_mid = n - 2 * n_end
    if lead + tail >= 0.8 * duration or n_mid < 1:
        return np.ones(n)
    scale = n / duration
    return np.concatenate(
        [
            np.full(n_end, lead * scale / n_end),
            np.full(n_mid, (duration - lead - tail) * scale / n_mid),
            np.full(n_end, tail * scale / n_end),
        ]
    )


class _SolverTrouble(RuntimeError):
    """HiGHS ended without a verdict (status "unknown") on an LP."""


def extreme_rest_position(
    duration: float, state: State4, limits: Limits4, n: int, sign: float, uniform: bool = False
) -> float | None:
    """``sign`` * the largest ``sign`` * x at which the LP is at rest at ``duration``, or None.

    None: no grid move of that duration from ``state`` reaches rest within the bounds.
    ``uniform``: ``n`` equal steps (the rest-to-rest oracle's grid) instead of ``step_ratios``.
    HiGHS now and then ends "unknown" on a well-posed instance (one in a few hundred, seen at
    n = 600); then its other solvers, then T nudged by 1e-7 relative (far below the search's
    rel_tol), are tried before giving up.
    """
    for nudge in (0.0, -1e-7, 1e-7, -1e-6):
        for method, options in _SOLVERS:
            try:
                return _extreme_at(
                    duration * (1.0 + nudge), state, limits, n, sign, method, options, uniform
                )
            except _SolverTrouble:
                continue
    raise RuntimeError(f"LP failed at T={duration} with every HiGHS solver, n={n}")


def _extreme_at(
    duration: float,
    state: State4,
    limits: Limits4,
    n: int,
    sign: float,
    method: str,
    options: dict[str, object],
    uniform: bool = False,
) -> float | None:
    """One solve of ``extreme_rest_position`` with one HiGHS solver."""
    from scipy.sparse import coo_matrix

    vmax, amax, jmax, smax = limits
    x0, v0, a0, j0 = state
    r = np.ones(n) if uniform else step_ratios(duration, state, limits, n)
    h = duration / n  # the unit of the ratios r
    # bounds in units where a full-snap step of length h changes j by sj, a by sa, ...
    sj, sa, sv, sx = smax * h, smax * h**2, smax * h**3, smax * h**4
    jb, ab, vb = jmax / sj, amax / sa, vmax / sv  # the bounds in those units
    # variables: u_k (|u| <= 1), then (v, a, j)_k / bound for k = 1..n
    k = np.arange(n)
    cu = k
    cv, ca, cj = n + 3 * k, n + 3 * k + 1, n + 3 * k + 2  # columns of state k + 1
    r2, r3 = r * r / 2.0, r**3 / 6.0
    rows: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    vals: list[np.ndarray] = []

    def put(row: np.ndarray, col: np.ndarray, val: np.ndarray | float) -> None:
        rows.append(row)
        cols.append(col)
        vals.append(np.broadcast_to(np.asarray(val, dtype=float), row.shape))

    rj, ra, rv = 3 * k, 3 * k + 1, 3 * k + 2
    # j_{k+1} - j_k - r u_k = 0, divided by jb;  a likewise by ab;  v by vb
    put(rj, cj, 1.0)
    put(rj, cu, -r / jb)
    put(ra, ca, 1.0)
    put(ra, cu, -r2 / ab)
    put(rv, cv, 1.0)
    put(rv, cu, -r3 / vb)
    p = k[1:]  # the previous state's columns exist from step 1 on
    put(rj[1:], cj[p - 1], -1.0)
    put(ra[1:], ca[p - 1], -1.0)
    put(ra[1:], cj[p - 1], -r[1:] * jb / ab)
    put(rv[1:], cv[p - 1], -1.0)
    put(rv[1:], ca[p - 1], -r[1:] * ab / vb)
    put(rv[1:], cj[p - 1], -r2[1:] * jb / vb)
    a_eq = coo_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
        shape=(3 * n, 4 * n),
    ).tocsr()
    jz, az, vz = j0 / sj, a0 / sa, v0 / sv
    b_eq = np.zeros(3 * n)
    b_eq[0] = jz / jb
    b_eq[1] = (az + r[0] * jz) / ab
    b_eq[2] = (vz + r[0] * az + r2[0] * jz) / vb
    # x_n = x_0 + sum_k (r v_k + r^2/2 a_k + r^3/6 j_k + r^4/24 u_k), v_k = vb * variable
    obj = np.zeros(4 * n)
    obj[cu] = r**4 / 24.0
    obj[cv[:-1]] = r[1:] * vb
    obj[ca[:-1]] = r2[1:] * ab
    obj[cj[:-1]] = r3[1:] * jb
    free = r[0] * vz + r2[0] * az + r3[0] * jz  # the k = 0 terms
    bounds = [(-1.0, 1.0)] * n + [(-1.0, 1.0)] * (3 * (n - 1)) + [(0.0, 0.0)] * 3
    res = linprog(-sign * obj, A_eq=a_eq, b_eq=b_eq, bounds=bounds, method=method, options=options)
    if res.status == 2:
        return None
    if res.status != 0:
        raise _SolverTrouble(f"LP failed at T={duration}: {res.message}")
    return float(x0 + sx * (free + float(obj @ res.x)))


def _gap(duration: float, state: State4, x1: float, limits: Limits4, n: int, sign: float) -> float:
    """sign * (x1 - extreme position at rest at T): <= 0 when that side admits x1; inf if none."""
    ext = extreme_rest_position(duration, state, limits, n, sign)
    if ext is None:
        return math.inf
    # HiGHS solves to ~1e-9 of the bounds: a gap below the position that error makes is 0,
    # or the search would chase noise where x_max(T) is flat (x1 at the natural stop)
    noise = X_NOISE * (limits[0] * duration + abs(x1 - state[0]))
    gap = sign * (x1 - ext)
    return 0.0 if abs(gap) <= noise else gap


def lp_min_time_from(
    state: State4,
    x1: float,
    limits: Limits4,
    t_hi: float,
    n: int = 300,
    rel_tol: float = 2e-5,
) -> LpBound:
    """Smallest T (s) at which the LP from ``state`` is at rest at ``x1``; ``t_hi`` a guess above.

    Bisection-safeguarded regula falsi on the gap of one side of the interval (the side x1
    is nearer to at ``hi``, the side that binds at the bound in all cases seen), then a check
    of the other side at the result; if that side does not admit x1 there, the search goes
    on between the result and the last T verified on both sides. ``hi`` grows by 1.3x until
    it is feasible, so a low ``t_hi`` costs evaluations, not correctness.
    """
    evals = 0
    hi = t_hi
    while True:
        lo_side = _gap(hi, state, x1, limits, n, -1.0)
        up_side = _gap(hi, state, x1, limits, n, 1.0)
        evals += 2
        if lo_side <= 0.0 and up_side <= 0.0:
            break
        hi *= 1.3
    # the side that binds is the one x1 sits nearer the end of at hi (a guess; checked after)
    sign = 1.0 if up_side >= lo_side else -1.0
    verified = hi  # feasible on both sides
    g_hi = up_side if sign > 0.0 else lo_side
    lo, g_lo = 0.0, math.inf
    while True:
        while hi - lo > rel_tol * hi:
            width = hi - lo
            if math.isfinite(g_lo) and g_lo > g_hi:
                guess = lo + g_lo * width / (g_lo - g_hi)
            else:
                guess = 0.5 * (lo + hi)
            mid = min(max(guess, lo + 0.1 * width), hi - 0.1 * width)
            g = _gap(mid, state, x1, limits, n, sign)
            evals += 1
            if g <= 0.0:
                hi, g_hi = mid, g
            else:
                lo, g_lo = mid, g
        other = _gap(hi, state, x1, limits, n, -sign)
        evals += 1
        if other <= 0.0:
            return LpBound(hi, evals)
        # the guessed side was wrong at this T: the other side binds between hi and verified
        sign, lo, g_lo = -sign, hi, other
        hi = verified
        g_hi = _gap(hi, state, x1, limits, n, sign)
        evals += 1


def finish_then_go(old: Trajectory, t: float, x1: float, limits: Limits) -> float:
    """Duration (s) of the baseline from the state at ``t`` (s) on ``old``: finish, then go.

    The rest of the old move, ``old.duration - t``, plus the rest-to-rest move from its
    target ``old.end[0]`` to ``x1`` (m).
    """
    return max(old.duration - t, 0.0) + plan(old.end[0], x1, limits).duration
