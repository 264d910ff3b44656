"""Planning from a moving state: (x0, v0, a0, j0) to rest at x1 within the four bounds.

The acceleration obeys ``a'' = s`` with ``|a'| <= ĵ``, ``|s| <= d̂``, ``|a| <= â``, and
every extremum of a has ``j = 0``. The families planned (docs/model.md §3), in the frame
where the target lies ahead of the planned stop:

* free: ``(a0, j0) -> (c1, 0)`` in minimum time, a hold at c1 when ``|c1| = â``, then the
  velocity-level stop of :mod:`dmcd.trajectory.stop` from there (a second level c2 fixed
  by "v ends at 0", in closed forms); c1 is fixed by "x ends at x1". x(c1) is not
  monotone (it dips sharply where c1 passes a_ext, the rise turning from a trough to a
  peak), so every root between the knots ±â, 0 and a_ext is solved;
* notch: with the jerk already taking a down, a notch ``+d̂ τ, -d̂ τ`` back to it delays
  the fall, then the stop (what the free family's saddle at c1 would do, faster);
* cruise: the velocity-level move to ``(v̂, 0, 0)``, a cruise, and the rest-to-rest
  deceleration from v̂ (optimal whenever the cruise exists);
* touching, when the free root passes v̂: the fall from c1 reaches ``a = 0`` exactly at
  ``v = v̂`` with a jerk ``-jm`` (a kink), then the stop from ``(v̂, 0, -jm)``; one root
  in jm (jm = 0 is the cruise family without cruise);
* the planned stop followed by the rest-to-rest move (always feasible), used only when
  no family verifies.

Candidates are ordered by the sum of their pieces' durations; fastest first, each is
integrated, its bounds checked at its analytic extrema and its end at rest on the target
checked, and the first that passes is returned. Held against the LP bound from the state
in tests/test_from_state_lp.py (within 0.5 %).

Cost: the root solves dominate (an evaluation of the free family is one closed-form
level stop with a warm-started Newton inside). Brackets steep at one end start with
secant steps in log-log scale, then Brent's method; the solves evaluate end positions
only, and the pieces are built for the roots alone.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from dmcd.errors import PlanningError
from dmcd.trajectory.limits import Limits, check_finite, check_state
from dmcd.trajectory.planner import END_TOLERANCE, plan
from dmcd.trajectory.seed_profile import accel_pieces, seed_times
from dmcd.trajectory.segments import Segment, State, Trajectory, advance
from dmcd.trajectory.stop import (
    _NOISE,
    _ROOT_TOL,
    Pieces,
    Plan,
    _phase2,
    _root,
    _stop_pieces,
    _to_target,
    plan_stop,
)

PROFILE = "optimal"
_BOUND_SLACK = 1e-9  # relative slack of the bound check (rounding of the integration)


def plan_from_state(state: State, x1: float, limits: Limits) -> Trajectory:
    """The move from ``state = (x, v, a, j)`` (m, m/s, m/s², m/s³) to rest at ``x1`` (m).

    Starts exactly at ``state``; x, v, a and j are continuous (snap jumps); the last
    polynomial ends at ``x1`` to 1e-9 relative (of max(1, |x1|)) and at rest to 1e-9 of
    the bounds, and ``(x1, 0, 0, 0)`` is held at and after the end. From rest it is
    ``plan(x0, x1, limits)``. Guarantees, with ``a_ext = a0 + j0|j0|/(2 smax)``:

    * ``|s| <= smax``; ``|j| <= max(jmax, |j0|)``: a jerk beyond jmax is first brought
      back at full snap;
    * ``|a| <= max(amax, |a0|, |a_ext|)``: an acceleration beyond amax is brought back by
      a minimum-time (a, j) -> (c, 0) with ``|c| <= amax`` (from beyond the bounds the
      notch family, which delays that, is not used);
    * ``|v| <= max(vmax, max |v| over stage 1)`` (stage 1: (a, j) to (0, 0) in minimum
      time, as for ``plan_stop``); a speed beyond vmax is brought back by the
      velocity-level minimum-time move to vmax when the target leaves room for a cruise,
      else within that bound;
    * so from any state within the bounds whose stage 1 stays within vmax (every state of
      a planned move, and every state of such a plan), the plan is within all four bounds
      (the limits are tried first; the wider bounds only when no family meets them);
    * duration (tested, not proved): never longer than ``plan_stop`` then ``plan``.

    Every returned family plan has been checked against these bounds at its analytic
    extrema; the stop-then-go fallback carries plan_stop's and plan's own guarantees.
    Cost: pure Python floats, about 0.35 ms median and 1.1 ms p99 on a shared 2-core VM
    (``python bench/bench_from_state.py``).
    Raises PlanningError naming the field for bad input, and when the numbers leave the
    range where a float plan is exact.
    """
    x0, v0, a0, j0 = check_state(state, limits)
    x1 = check_finite("x1", x1)
    start: State = (x0, v0, a0, j0)
    if v0 == 0.0 and a0 == 0.0 and j0 == 0.0:
        return plan(x0, x1, limits)
    if _below_resolution(start, x1, 0.0, limits):  # cheap test first, then with the move
        move = plan(x0, x1, limits)
        if _below_resolution(start, x1, move.duration, limits):
            # the move itself, integrated from the exact state (as plan_stop holds it)
            pieces = [(seg.snap, seg.duration) for seg in move.segments]
            return Trajectory.from_pieces(PROFILE, start, pieces, end=(x1, 0.0, 0.0, 0.0))
    try:
        best = _fastest(start, x1, limits)
        if best is None:
            best = _stop_then_go(start, x1, limits)
    except (OverflowError, ZeroDivisionError, ValueError) as exc:
        raise PlanningError(
            f"cannot plan from {start!r} to {x1!r} m within {limits}: the numbers leave the "
            f"range of exact float arithmetic ({exc}); rescale the limits or the state"
        ) from exc
    return best


_RESOLUTION = 2.0**-60  # below half an ulp of any bound: a change that rounds away


def _below_resolution(start: State, x1: float, t_move: float, lim: Limits) -> bool:
    """True when the state's own motion, over the move's time scale, changes none of x, v,
    a, j by more than 2^-60 of its bound (of max(1, |x|) for x): rest, at float resolution.

    Such states (a = 1e-215, v = 5e-324) underflow the families' closed forms; the move
    from rest, integrated from the exact state, is then within the bounds to rounding.
    """
    x0, v0, a0, j0 = start
    vmax, amax, jmax, smax = lim.as_tuple()
    t = t_move + vmax / amax + amax / jmax + jmax / smax  # >= any stop or move involved
    v, a, j = abs(v0), abs(a0), abs(j0)
    eps = _RESOLUTION
    return (
        j <= eps * jmax
        and a + j * t <= eps * amax
        and v + t * (a + 0.5 * j * t) <= eps * vmax
        and t * (v + t * (0.5 * a + j * t / 6.0)) <= eps * max(1.0, abs(x0), abs(x1))
    )


def _stop_then_go(start: State, x1: float, limits: Limits) -> Trajectory:
    """The always-feasible plan: the planned stop, then the rest-to-rest move."""
    stop = plan_stop(start, limits)
    move = plan(stop.end[0], x1, limits)
    if not stop.segments:
        # motion below float resolution: the move itself, integrated from the exact state
        pieces = [(seg.snap, seg.duration) for seg in move.segments]
        return Trajectory.from_pieces(PROFILE, start, pieces, end=(x1, 0.0, 0.0, 0.0))
    segs = list(stop.segments)
    t = stop.duration
    for seg in move.segments:
        segs.append(Segment(t, seg.duration, seg.snap, seg.x0, seg.v0, seg.a0, seg.j0))
        t += seg.duration
    return Trajectory(PROFILE, segs, start, (x1, 0.0, 0.0, 0.0))


# -- the families -------------------------------------------------------------------------


class _Frame:
    """The problem in the frame x0 = 0, mirrored so that the target is ahead of the stop."""

    __slots__ = (
        "_free",
        "_notch",
        "a",
        "amax",
        "d",
        "dist",
        "j",
        "jmax",
        "lim",
        "memo",
        "pre",
        "smax",
        "t_hold",
        "v",
        "vmax",
    )

    def __init__(self, v: float, a: float, j: float, dist: float, lim: Limits) -> None:
        self.lim = lim
        self.vmax, self.amax, self.jmax, self.smax = lim.as_tuple()
        self.pre: Plan = []
        self.d = 0.0  # position gained by the jerk correction
        if abs(j) > self.jmax:
            # a jerk beyond the bound: back to it at full snap, the fastest any path can
            dt = (abs(j) - self.jmax) / self.smax
            snap = -math.copysign(self.smax, j)
            self.d, v, a, j = advance(0.0, v, a, j, snap, dt)
            j = math.copysign(self.jmax, j)
            self.pre.append((snap, dt, (a, j)))
        self.v, self.a, self.j = v, a, j
        self.dist = dist
        self.t_hold = self.vmax / self.amax  # time scale of a hold at ±amax per unit of p
        self._free: dict[float, tuple[Plan, float]] = {}  # the root solves' evaluations
        self._notch: dict[float, tuple[Plan, float]] = {}
        self.memo = [math.nan]  # the last level stop's plateau, a warm start

    def level(self, p: float) -> tuple[float, float]:
        """(c1, hold) for the parameter p: c1 = p within ±amax, beyond it a hold."""
        if -self.amax <= p <= self.amax:
            return p, 0.0
        return math.copysign(self.amax, p), (abs(p) - self.amax) / self.amax * self.t_hold

    def rise(self, p: float) -> tuple[Plan, State]:
        """The pieces (a, j) -> (c1, 0) [+ hold], and the state after them."""
        c1, hold = self.level(p)
        pcs = _to_target(self.a, self.j, c1, self.smax, self.jmax)
        out: Plan = [(s, dt, None) for s, dt in pcs]
        if out:
            s, dt, _k = out[-1]
            out[-1] = (s, dt, (c1, 0.0))
        if hold > 0.0:
            out.append((0.0, hold, (c1, 0.0)))
        return out, _run_plan(self.d, self.v, self.a, self.j, out)

    def free(self, p: float) -> tuple[Plan, float]:
        """The free family at p: its pieces (after the jerk correction) and end position."""
        got = self._free.get(p)
        if got is None:
            rise, (x, v, a, j) = self.rise(p)
            rest = _vstop_level(v, a, self.lim, self.memo)
            got = self._free[p] = (rise + rest, _run_plan(x, v, a, j, rest)[0])
        return got

    def free_x(self, p: float) -> float:
        """``free(p)[1]`` without the pieces: the end position, integrated in the same order."""
        c1, hold = self.level(p)
        x, v, a, j = self.d, self.v, self.a, self.j
        for s, dt in _to_target(a, j, c1, self.smax, self.jmax):
            x += dt * (v + dt * (0.5 * a + dt * (j / 6.0 + s * dt / 24.0)))
            v += dt * (a + dt * (0.5 * j + s * dt / 6.0))
            a += dt * (j + 0.5 * s * dt)
            j += s * dt
        a, j = c1, 0.0
        if hold > 0.0:
            x += hold * (v + hold * (0.5 * a + hold * (j / 6.0)))
            v += hold * (a + hold * (0.5 * j))
        return _level_x(x, v, c1, self.lim, self.memo)

    def notch(self, tau: float) -> tuple[Plan, float]:
        """With j < 0: a notch in the jerk (+d tau, -d tau) delays the fall, then the stop."""
        got = self._notch.get(tau)
        if got is None:
            smax = self.smax
            x, v, a, j = advance(self.d, self.v, self.a, self.j, smax, tau)
            x, v, a, j = advance(x, v, a, j, -smax, tau)
            j = self.j  # exactly back on the state's jerk
            rest = _vstop(v, a, j, self.lim)
            notch: Plan = [(smax, tau, None), (-smax, tau, (a, j))]
            got = self._notch[tau] = (notch + rest, _run_plan(x, v, a, j, rest)[0])
        return got

    def cruise(self) -> tuple[Plan, float, float] | None:
        """The velocity-level move to (vmax, 0, 0) and the deceleration; None if no cruise.

        Returns (pieces without the cruise, cruise index, cruise duration).
        """
        dec = _deceleration(self.lim)
        v, a, j = self.v, self.a, self.j
        if v >= 0.0 and a >= 0.0 and a + j * abs(j) / (2.0 * self.smax) >= 0.0:
            # a stays >= 0 through stage 1, so v >= v0 >= 0 on the move to vmax (plan_stop's
            # hull): the move gains x >= 0 and the deceleration alone must fit in dist
            d_dec = _run_plan(0.0, self.vmax, 0.0, 0.0, dec)[0]
            if self.dist < self.d + d_dec * (1.0 - 1e-9):
                return None
        move = _vstop(v - self.vmax, a, j, self.lim)
        if move:
            s, dt, _k = move[-1]
            move[-1] = (s, dt, (0.0, 0.0))
        x, v, _a, _j = _run_plan(self.d, v, a, j, move)
        x_end = _run_plan(x, v, 0.0, 0.0, dec)[0]
        if not (v > 0.0 and x_end <= self.dist):
            return None
        hold = (self.dist - x_end) / v
        return [*move, (0.0, hold, (0.0, 0.0)), *dec], x_end, hold

    def fall(self, c1: float, jm: float) -> Plan:
        """Minimum time (c1, 0) -> (0, -jm) for c1 > 0: -d, a coast at -ĵ if needed, +d."""
        smax, jmax = self.smax, self.jmax
        jsw = math.sqrt(smax * c1 + 0.5 * jm * jm)
        if jsw <= jmax:
            out: Plan = [(-smax, jsw / smax, None), (smax, max(jsw - jm, 0.0) / smax, None)]
        else:
            coast = (c1 - (jmax * jmax - 0.5 * jm * jm) / smax) / jmax
            out = [
                (-smax, jmax / smax, None),
                (0.0, max(coast, 0.0), None),
                (smax, (jmax - jm) / smax, None),
            ]
        s, dt, _k = out[-1]
        out[-1] = (s, dt, (0.0, -jm))
        return out

    def touch(self, jm: float) -> tuple[Plan, float] | None:
        """The touching family at kink jerk jm: the fall from c1 reaches a = 0 at v = v̂.

        The rise parameter p comes from "v = v̂ at a = 0" (v there grows with p).
        """
        c_min = 0.5 * jm * jm / self.smax  # the least c1 from which a fall reaches -jm
        if c_min > self.amax:
            return None

        def v_cross(p: float) -> float:
            _rise, (_x, v, c1, _j) = self.rise(p)
            return _run_plan(0.0, v, c1, 0.0, self.fall(c1, jm))[1] - self.vmax

        lo = max(c_min, 1e-300)
        f_lo = v_cross(lo)
        if f_lo > 0.0:
            return None
        hi, step = max(2.0 * lo, 0.5 * self.amax), self.amax
        f_hi = v_cross(hi)
        for _ in range(60):
            if f_hi >= 0.0:
                break
            lo, f_lo = hi, f_hi
            hi += step
            step *= 2.0
            f_hi = v_cross(hi)
        if f_hi < 0.0:
            return None
        p = _root(v_cross, lo, hi, f_lo, f_hi, 1e-15 * self.vmax)
        rise, (x, v, c1, _j) = self.rise(p)
        down = self.fall(c1, jm)
        x, v, a, j = _run_plan(x, v, c1, 0.0, down)
        rest = _vstop(v, a, j, self.lim)
        return rise + down + rest, _run_plan(x, v, a, j, rest)[0]


_DECELERATIONS: dict[tuple[float, float, float, float], Plan] = {}


def _deceleration(lim: Limits) -> Plan:
    """The rest-to-rest deceleration from vmax (the seed's pieces), kept per limits: the
    limits of a controller change rarely, the plans from them every retarget."""
    key = lim.as_tuple()
    dec = _DECELERATIONS.get(key)
    if dec is None:
        if len(_DECELERATIONS) >= 64:
            _DECELERATIONS.clear()  # bounded: a sweep over many limits does not grow it
        st = seed_times(math.inf, *key)
        dec = [(-s, dt, None) for s, dt in accel_pieces(lim.smax, st.t_d, st.t_j, st.t_a)]
        _DECELERATIONS[key] = dec
    return dec


def _run_plan(x: float, v: float, a: float, j: float, pieces: Plan) -> State:
    """The state after the pieces; a knot imposes its exact (a, j)."""
    for s, dt, knot in pieces:
        x, v, a, j = advance(x, v, a, j, s, dt)
        if knot is not None:
            a, j = knot
    return x, v, a, j


def _vstop(v: float, a: float, j: float, lim: Limits) -> Plan:
    """The velocity-level stop of plan_stop from (v, a, j), in either direction."""
    key = v if v != 0.0 else (a if a != 0.0 else j)
    if key == 0.0:
        return []
    if key > 0.0:
        return _stop_pieces(v, a, j, lim)
    out: Plan = []
    for s, dt, k in _stop_pieces(-v, -a, -j, lim):
        out.append((-s, dt, None if k is None else (-k[0], -k[1])))
    return out


def _vstop_level(v: float, c1: float, lim: Limits, memo: list[float]) -> Plan:
    """``_vstop(v, c1, 0)`` in closed forms: the stop's plateau root from a level c1."""
    if c1 == 0.0 or v == 0.0:
        return _vstop(v, c1, 0.0, lim)
    phase1, level, hold, phase2 = _level_parts(v, c1, lim, memo)
    out: Plan = [(s, dt, None) for s, dt in phase1]
    if hold > 0.0 and out:
        s, dt, _k = out[-1]
        out[-1] = (s, dt, (level, 0.0))
        out.append((0.0, hold, (level, 0.0)))
    out += [(s, dt, None) for s, dt in phase2]
    return out


def _level_x(x: float, v: float, c1: float, lim: Limits, memo: list[float]) -> float:
    """The end position of ``_vstop_level(v, c1)`` from x, as _run_plan integrates it."""
    if c1 == 0.0 or v == 0.0:
        return _run_plan(x, v, c1, 0.0, _vstop(v, c1, 0.0, lim))[0]
    phase1, level, hold, phase2 = _level_parts(v, c1, lim, memo)
    a, j = c1, 0.0
    for s, dt in phase1:
        x += dt * (v + dt * (0.5 * a + dt * (j / 6.0 + s * dt / 24.0)))
        v += dt * (a + dt * (0.5 * j + s * dt / 6.0))
        a += dt * (j + 0.5 * s * dt)
        j += s * dt
    if hold > 0.0 and phase1:
        a, j = level, 0.0
        x += hold * (v + hold * (0.5 * a + hold * (j / 6.0)))
        v += hold * (a + hold * (0.5 * j))
    for s, dt in phase2:
        x += dt * (v + dt * (0.5 * a + dt * (j / 6.0 + s * dt / 24.0)))
        v += dt * (a + dt * (0.5 * j + s * dt / 6.0))
        a += dt * (j + 0.5 * s * dt)
        j += s * dt
    return x


def _level_parts(
    v: float, c1: float, lim: Limits, memo: list[float]
) -> tuple[Pieces, float, float, Pieces]:
    """(phase 1, plateau level, hold, phase 2) of the stop from (v, c1, 0), c1 and v != 0.

    From j = 0 every minimum-time (c1, 0) -> (c2, 0) is point-symmetric, so its velocity
    gain is (c1 + c2)/2 times its duration: the residual costs a few flops, not a path.
    ``memo[0]`` is the last plateau magnitude found, Newton's start when it is bracketed
    (a root solve over c1 evaluates nearby stops in turn).
    """
    amax, jmax, smax = lim.amax, lim.jmax, lim.smax
    stage1 = _to_target(c1, 0.0, 0.0, smax, jmax)
    t1 = stage1[0][1] + stage1[1][1] + (stage1[2][1] if len(stage1) > 2 else 0.0)
    v1 = v + 0.5 * c1 * t1
    vscale = abs(v) + abs(v1) + abs(c1) * t1
    if abs(v1) <= _NOISE * vscale:
        return stage1, 0.0, 0.0, []
    d = -1.0 if v1 > 0.0 else 1.0
    rj = jmax / smax
    lim_d = jmax * rj  # the jump at which the jerk bound starts to bind

    def residual(c: float) -> tuple[float, float]:
        """d * (end velocity) at plateau c without hold, and its slope in c (for Newton).

        span(delta), the duration of the minimum-time (c, 0) -> (c ± delta, 0), is
        2 sqrt(delta/smax) up to lim_d, then delta/jmax + rj.
        """
        c2 = d * c
        diff = c1 - c2
        delta = abs(diff)
        if delta <= lim_d:
            sp_d = 2.0 * math.sqrt(delta / smax)
            dsp_d = 2.0 / (sp_d * smax) if sp_d > 0.0 else math.inf
        else:
            sp_d = delta / jmax + rj
            dsp_d = 1.0 / jmax
        if c <= lim_d:
            sp_c = 2.0 * math.sqrt(c / smax)
            c_dsp_c = 0.5 * sp_c  # c span'(c) = sqrt(c/smax)
        else:
            sp_c = c / jmax + rj
            c_dsp_c = c / jmax
        r = d * (v + 0.5 * (c1 + c2) * sp_d) + 0.5 * c * sp_c
        slope_d = 0.0 if c1 + c2 == 0.0 else (c1 + c2) * dsp_d * (1.0 if diff > 0.0 else -1.0)
        return r, 0.5 * (sp_d - slope_d + sp_c + c_dsp_c)

    c, hold = _level_plateau(residual, d * v1, d * c1, amax, vscale, memo[0])
    memo[0] = c
    return _to_target(c1, 0.0, d * c, smax, jmax), d * c, hold, _phase2(c, d, smax, jmax)


def _level_plateau(
    residual: Callable[[float], tuple[float, float]],
    r0: float,
    a_ext: float,
    amax: float,
    vscale: float,
    guess: float,
) -> tuple[float, float]:
    """stop._solve_plateau for a residual with its slope: the same brackets, Newton in them
    (from ``guess`` when it lies in the bracket)."""
    tol = _ROOT_TOL * vscale
    knot = min(max(a_ext, 0.0), amax)
    r_top = residual(amax)[0]
    if knot > 0.0:
        r_knot = r_top if knot == amax else residual(knot)[0]
        if r_knot >= 0.0:
            return _newton(residual, 0.0, knot, r0, r_knot, tol, guess), 0.0
        lo, r_lo = knot, r_knot
    else:
        lo, r_lo = 0.0, r0
    if r_top <= 0.0:
        return amax, -r_top / amax  # full plateau: hold at â for the rest
    return _newton(residual, lo, amax, r_lo, r_top, tol, guess), 0.0


def _newton(
    f: Callable[[float], tuple[float, float]],
    lo: float,
    hi: float,
    f_lo: float,
    f_hi: float,
    tol: float,
    guess: float,
) -> float:
    """x in [lo, hi] with |f(x)| <= tol, given f(lo) < 0 <= f(hi), f returning (f, f'):
    Newton inside the bracket while |f| at least halves; else false position on the
    bracket, and a bisection (in log scale across decades) after two such steps."""
    if f_hi <= tol:
        return hi
    # the guess, else false position to start (exact for a root decades below hi, lo = 0)
    warm = lo < guess < hi
    x = guess if warm else lo + (hi - lo) * (-f_lo / (f_hi - f_lo))
    if not lo < x < hi:
        x = 0.5 * (lo + hi)
    f_prev = math.inf
    fallbacks = 0
    for _ in range(100):
        fx, dfx = f(x)
        if abs(fx) <= tol:
            return x
        if fx < 0.0:
            lo, f_lo = x, fx
        else:
            hi, f_hi = x, fx
        if hi - lo <= 4e-16 * hi:
            break
        nx = x - fx / dfx if 0.0 < dfx < math.inf else math.nan
        if warm and not abs(nx - x) <= 0.1 * abs(x):
            # the warm start is far from this root: false position, as a cold start would
            nx = lo + (hi - lo) * (-f_lo / (f_hi - f_lo))
        elif lo < nx < hi and abs(fx) <= 0.5 * f_prev:
            fallbacks = 0
        elif fallbacks < 2:
            # Newton left the bracket or stalled (tiny steps near a kink of infinite slope)
            fallbacks += 1
            nx = lo + (hi - lo) * (-f_lo / (f_hi - f_lo))
        else:
            fallbacks = 0
            nx = math.sqrt(lo) * math.sqrt(hi) if lo > 0.0 and hi > 1e3 * lo else 0.5 * (lo + hi)
        if not lo < nx < hi:
            nx = 0.5 * (lo + hi)
        f_prev = abs(fx)
        warm = False
        x = nx
    return lo if -f_lo < f_hi else hi


def _solve(
    f: Callable[[float], float], lo: float, hi: float, f_lo: float, f_hi: float, tol: float
) -> float:
    """x in [lo, hi] with |f(x)| <= tol, given f(lo) < 0 <= f(hi): Brent's method.

    Inverse quadratic interpolation where it makes progress, bisection where it does not
    (x(c1) is nearly flat over most of a bracket and steep at one end, where false
    position creeps); never leaves the bracket, stops at its float resolution.
    """
    if f_hi <= tol:
        return hi
    if -f_lo <= tol:
        return lo
    # a bracket steeper at one end (x(c1) grows like a power of c1 from the other): secant
    # steps in log-log scale from the flatter end (first exponent 3, then fitted), while
    # they stay in the bracket and the fit is sane; Brent finishes
    flat_lo = -f_lo < 0.3 * f_hi
    if flat_lo or f_hi < -0.3 * f_lo:
        x0, f0 = (lo, f_lo) if flat_lo else (hi, f_hi)
        xr, fr = (hi, f_hi) if flat_lo else (lo, f_lo)  # the reference point of the fit
        n = 3.0
        for _ in range(8):
            x = x0 + (xr - x0) * math.pow(-f0 / (fr - f0), 1.0 / n)
            if not lo < x < hi:
                break
            fx = f(x)
            if abs(fx) <= tol:
                return x
            if fx < 0.0:
                lo, f_lo = x, fx
            else:
                hi, f_hi = x, fx
            ratio = (fx - f0) / (fr - f0)
            dist = (x - x0) / (xr - x0)
            if not (0.0 < ratio < 1.0 and 0.0 < dist < 1.0) or hi - lo <= 1e-3 * abs(x):
                break
            n = math.log(ratio) / math.log(dist)
            if not 0.5 < n < 12.0:
                break
            xr, fr = x, fx
    a, fa, b, fb = lo, f_lo, hi, f_hi
    c, fc = a, fa
    d = e = b - a
    for _ in range(200):
        if (fb > 0.0) == (fc > 0.0):
            c, fc = a, fa
            d = e = b - a
        if abs(fc) < abs(fb):
            a, b, c = b, c, b
            fa, fb, fc = fb, fc, fb
        res = 2.2e-16 * abs(b) + 1e-300  # float resolution at b
        xm = 0.5 * (c - b)
        if abs(xm) <= res or abs(fb) <= tol:
            return b
        if abs(e) >= res and abs(fa) > abs(fb):
            sr = fb / fa
            if a == c:
                p = 2.0 * xm * sr
                q = 1.0 - sr
            else:
                q = fa / fc
                r = fb / fc
                p = sr * (2.0 * xm * q * (q - r) - (b - a) * (r - 1.0))
                q = (q - 1.0) * (r - 1.0) * (sr - 1.0)
            if p > 0.0:
                q = -q
            p = abs(p)
            if 2.0 * p < min(3.0 * xm * q - abs(res * q), abs(e * q)):
                e, d = d, p / q
            else:
                d = e = _bisect(b, c)
        else:
            d = e = _bisect(b, c)
        a, fa = b, fb
        b += d if abs(d) > res else math.copysign(res, xm)
        fb = f(b)
    return b


def _bisect(b: float, c: float) -> float:
    """The step from b to the middle of [b, c]: in log scale when the bracket spans decades
    on one side of zero (a root at 2e-4 in [1e-9, 0.16], x(c1) flat near c1 = 0)."""
    if b * c > 0.0:
        small, big = (b, c) if abs(b) < abs(c) else (c, b)
        if abs(big) > 1e3 * abs(small):
            return math.copysign(math.sqrt(abs(small)) * math.sqrt(abs(big)), b) - b
    return 0.5 * (c - b)


def _all_roots(f: Callable[[float], float], fr: _Frame, tol: float) -> list[float]:
    """Every root of f found between knots: ±amax, 0 and a_ext (where the rise turns from
    a trough to a peak and x dips sharply), widened by holds at the ends."""
    amax = fr.amax
    a_ext = fr.a + fr.j * abs(fr.j) / (2.0 * fr.smax)
    knots = sorted({-amax, 0.0, amax, min(max(a_ext, -amax), amax)})
    vals = [f(p) for p in knots]
    step = amax
    for _ in range(60):
        if vals[0] < 0.0:
            break
        knots.insert(0, knots[0] - step)
        vals.insert(0, f(knots[0]))
        step *= 2.0
    step = amax
    for _ in range(60):
        if vals[-1] >= 0.0:
            break
        knots.append(knots[-1] + step)
        vals.append(f(knots[-1]))
        step *= 2.0
    roots: list[float] = []
    for (pa, ra), (pb, rb) in zip(
        zip(knots, vals, strict=True), zip(knots[1:], vals[1:], strict=True), strict=False
    ):
        if ra < 0.0 <= rb:
            roots.append(_solve(f, pa, pb, ra, rb, tol))
        elif rb < 0.0 <= ra:
            roots.append(_solve(lambda q: -f(q), pa, pb, -ra, -rb, tol))
    return roots


def _fastest(start: State, x1: float, lim: Limits) -> Trajectory | None:
    """The fastest verified candidate of the families, or None (then stop-then-go)."""
    x0, v0, a0, j0 = start
    stop_x = _run_plan(0.0, v0, a0, j0, _vstop(v0, a0, j0, lim))[0]
    dist = x1 - x0
    sign = 1.0 if dist >= stop_x else -1.0
    fr = _Frame(sign * v0, sign * a0, sign * j0, sign * dist, lim)
    tol_x = END_TOLERANCE * max(1.0, abs(x1))
    cands: list[Plan] = []

    cruise = fr.cruise()
    if cruise is not None:
        cands.append(fr.pre + cruise[0])
    else:
        scale = max(abs(fr.dist), abs(stop_x), 1e-300)
        # the position residual's tolerance: 1e-3 of the end accuracy promised, in m
        tol = max(1e-15, min(1e-9, 1e-3 * tol_x / scale))

        def resid(p: float) -> float:
            return (fr.free_x(p) - fr.dist) / scale

        inside = abs(v0) <= lim.vmax and abs(a0) <= lim.amax and abs(j0) <= lim.jmax
        if fr.j < 0.0 and inside:
            tau_hi = -fr.j / fr.smax
            x_hi = fr.notch(tau_hi)[1]
            if fr.dist <= x_hi:

                def resid_n(tau: float) -> float:
                    return (fr.notch(tau)[1] - fr.dist) / scale

                r_lo = resid_n(0.0)
                if r_lo < 0.0:
                    tau = _solve(resid_n, 0.0, tau_hi, r_lo, (x_hi - fr.dist) / scale, tol)
                    cands.append(fr.pre + fr.notch(tau)[0])
        touched = False
        for p in _all_roots(resid, fr, tol):
            pieces, _x = fr.free(p)
            free_plan = fr.pre + pieces
            cands.append(free_plan)
            if not touched and _peak_v(fr, free_plan) > fr.vmax * (1.0 + _BOUND_SLACK):
                touched = True
                touch = _solve_touch(fr, scale, tol)
                if touch is not None:
                    cands.append(fr.pre + touch)
    # fastest first, by the pieces' durations; built and verified only until one passes:
    # within the limits if any candidate is, else within the promised (wider) bounds
    cands.sort(key=_duration)
    built: list[Trajectory] = []
    for pieces in cands:
        traj = _build(start, pieces, sign, x1)
        if _verify(traj, x1, tol_x, lim, (lim.vmax, lim.amax, lim.jmax)):
            return traj
        built.append(traj)
    # none within the limits: stop-then-go, if it is (from a state of a planned move a
    # family's velocity move to vmax can overshoot it by a few 1e-4, where the stop,
    # braking through a = 0, does not), before any plan within the wider bounds
    fallback = _stop_then_go(start, x1, lim)
    if _verify(fallback, x1, tol_x, lim, (lim.vmax, lim.amax, lim.jmax)):
        return fallback
    built.sort(key=lambda t: t.duration)
    wider = _promised(start, lim)
    for traj in built:
        if _verify(traj, x1, tol_x, lim, wider):
            return traj
    return None


def _duration(pieces: Plan) -> float:
    return sum(dt for _s, dt, _k in pieces if dt > 0.0)


def _solve_touch(fr: _Frame, scale: float, tol: float) -> Plan | None:
    """The touching family's root in the kink jerk jm: X(0) is the cruise family's end."""
    jm_top = min(fr.jmax, math.sqrt(2.0 * fr.smax * fr.amax))

    def resid(jm: float) -> float:
        got = fr.touch(jm)
        return -1.0 if got is None else (got[1] - fr.dist) / scale

    r_hi = resid(0.0)  # the nested fall: beyond the target, else the cruise would exist
    r_lo = resid(jm_top)
    if not (r_lo < 0.0 <= r_hi):
        return None
    # X falls as jm grows: root of -resid, increasing in jm
    jm = _solve(lambda q: -resid(q), 0.0, jm_top, -r_hi, -r_lo, tol)
    got = fr.touch(jm)
    return None if got is None else got[0]


def _peak_v(fr: _Frame, pieces: Plan) -> float:
    x, v, a, j = 0.0, fr.v, fr.a, fr.j
    if fr.pre:
        # the jerk correction ran from the original state; its peak v is the state's hull
        pieces = pieces[len(fr.pre) :]
        x = fr.d
    peak = v
    for s, dt, knot in pieces:
        for tau in _v_taus(a, j, s, dt):
            peak = max(peak, advance(x, v, a, j, s, tau)[1])
        x, v, a, j = advance(x, v, a, j, s, dt)
        if knot is not None:
            a, j = knot
        peak = max(peak, v)
    return peak


def _v_taus(a: float, j: float, s: float, dt: float) -> list[float]:
    """Times in (0, dt) where a = 0 (v's extrema) on a piece of snap s."""
    out: list[float] = []
    if s != 0.0:
        disc = j * j - 2.0 * s * a
        if disc >= 0.0:
            r = math.sqrt(disc)
            out = [(-j + r) / s, (-j - r) / s]
    elif j != 0.0:
        out = [-a / j]
    return [t for t in out if 0.0 < t < dt]


# -- building and checking ----------------------------------------------------------------


def _build(start: State, pieces: Plan, sign: float, x1: float) -> Trajectory:
    """Integrate the pieces from ``start`` with snaps times ``sign``; equal snaps merge."""
    x, v, a, j = start
    t = 0.0
    segs: list[Segment] = []
    cur: list[float] | None = None
    for snap, dt, knot in pieces:
        snap = sign * snap + 0.0
        if dt > 0.0:
            if cur is not None and cur[2] == snap:
                cur[1] += dt
            else:
                if cur is not None:
                    segs.append(Segment(*cur))
                cur = [t, dt, snap, x, v, a, j]
            x, v, a, j = advance(cur[3], cur[4], cur[5], cur[6], snap, cur[1])
            t = cur[0] + cur[1]
        if knot is not None and (cur is not None or segs):
            a, j = sign * knot[0] + 0.0, sign * knot[1] + 0.0
            if cur is not None:
                segs.append(Segment(*cur))
                cur = None
    if cur is not None:
        segs.append(Segment(*cur))
    return Trajectory(PROFILE, segs, start, (x1, 0.0, 0.0, 0.0))


def _promised(start: State, lim: Limits) -> tuple[float, float, float]:
    """The docstring's bounds on |v|, |a|, |j| from ``start`` (the limits when inside)."""
    _x, v0, a0, j0 = start
    vmax, amax, jmax, smax = lim.as_tuple()
    jb = max(jmax, abs(j0))
    a_ext = a0 + j0 * abs(j0) / (2.0 * smax)
    ab = max(amax, abs(a0), abs(a_ext))
    # stage 1's hull (its peak |v|), as plan_stop promises
    return max(vmax, _stage1_peak(v0, a0, j0, lim)), ab, jb


def _stage1_peak(v: float, a: float, j: float, lim: Limits) -> float:
    pieces: Plan = []
    x = 0.0
    peak = abs(v)
    jmax, smax = lim.jmax, lim.smax
    if abs(j) > jmax:
        dt = (abs(j) - jmax) / smax
        snap = -math.copysign(smax, j)
        for tau in _v_taus(a, j, snap, dt):
            peak = max(peak, abs(advance(x, v, a, j, snap, tau)[1]))
        x, v, a, j = advance(x, v, a, j, snap, dt)
        j = math.copysign(jmax, j)
        peak = max(peak, abs(v))
    pieces = [(s, dt, None) for s, dt in _to_target(a, j, 0.0, smax, jmax)]
    for s, dt, _k in pieces:
        for tau in _v_taus(a, j, s, dt):
            peak = max(peak, abs(advance(x, v, a, j, s, tau)[1]))
        x, v, a, j = advance(x, v, a, j, s, dt)
        peak = max(peak, abs(v))
    return peak


def _verify(
    traj: Trajectory, x1: float, tol_x: float, lim: Limits, bounds: tuple[float, float, float]
) -> bool:
    """Bounds at every segment's analytic extrema, and the end at rest on the target."""
    if not traj.segments or not math.isfinite(traj.duration):
        return False
    vb, ab, jb = (b * (1.0 + _BOUND_SLACK) for b in bounds)
    for seg in traj.segments:
        s, dt = seg.snap, seg.duration
        a0, j0 = seg.a0, seg.j0
        x, v, a, j = seg.end()
        if abs(v) > vb or abs(a) > ab or abs(j) > jb:
            return False
        for tau in _v_taus(a0, j0, s, dt):
            if abs(seg.at(tau)[1]) > vb:
                return False
        if s != 0.0:
            tau = -j0 / s
            if 0.0 < tau < dt and abs(seg.at(tau)[2]) > ab:
                return False
    x, v, a, j = traj.segments[-1].end()
    return (
        abs(x - x1) <= tol_x
        and abs(v) <= END_TOLERANCE * lim.vmax
        and abs(a) <= END_TOLERANCE * lim.amax
        and abs(j) <= END_TOLERANCE * lim.jmax
    )


__all__ = ["PROFILE", "plan_from_state"]
