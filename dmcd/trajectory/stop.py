"""A planned stop: from any moving reference state to rest, snap-limited (docs/model.md §3).

The velocity ``w = v`` of a stop is a chain of three integrators ``w''' = s`` that must
reach ``(w, w', w'') = (0, 0, 0)``: a rest-to-rest move of the velocity, with initial
acceleration and jerk, bounds ``â, ĵ, d̂`` on its derivatives and the position left free.
The profile is the shape the time-optimal solutions of that problem take:

    phase 1   (a, j) -> (c, 0)   minimum time under |s| <= d̂, |j| <= ĵ   (<= 3 pieces)
    plateau   a = c              only when |c| = â                       (<= 1 piece)
    phase 2   (c, 0) -> (0, 0)   minimum time                            (<= 3 pieces)

with one free parameter, the plateau acceleration ``c``, fixed by "the velocity ends at
zero": one bracketed 1-D root, or the planner's closed form from a cruise (a = j = 0),
where the stop is the deceleration phase of a rest-to-rest move. ``c = 0`` is "stage 1":
(a, j) to (0, 0) in minimum time; its end velocity ``v1`` says which way to brake.

Going from (a, j) straight to the braking plateau, rather than through (0, 0) first, is
what keeps a stop from a planned move within v̂: stage 1 alone overshoots v̂ (by 1-3 %)
from states of moves whose velocity touches v̂; the stop brakes on through a = 0.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

from dmcd.errors import PlanningError
from dmcd.trajectory.limits import Limits, check_state
from dmcd.trajectory.seed_profile import seed_times
from dmcd.trajectory.segments import Segment, State, Trajectory, advance

PROFILE = "stop"
END_TOLERANCE = 1e-9
"""Relative accuracy of the rest reached: v, a, j to their bound or the state's own scale."""

_NOISE = 1e-13  # a stage-1 end velocity this small (relative) is rounding, not motion
_ROOT_TOL = 1e-15  # relative velocity residual at which the plateau root is accepted

Pieces = list[tuple[float, float]]
"""(snap m/s^4, duration s) pieces."""
Knot = tuple[float, float] | None
"""(a, j) imposed after a piece: exact values at a plateau, so rounding does not drift."""
Plan = list[tuple[float, float, Knot]]
State3 = tuple[float, float, float]
"""(velocity m/s, acceleration m/s^2, jerk m/s^3)."""


def plan_stop(state: State, limits: Limits) -> Trajectory:
    """The stop from ``state = (x, v, a, j)`` (m, m/s, m/s², m/s³) to rest within ``limits``.

    Returns a Trajectory (profile ``"stop"``) that starts exactly at ``state`` and holds
    ``(x_end, 0, 0, 0)`` at and after its end, ``x_end`` the integrated stopping position.
    Snap is piecewise constant, jerk and all lower derivatives are continuous, and the
    polynomials end at rest to 1e-9 relative. At rest, or moving below float resolution,
    it has no segments and holds the state. Guarantees, with
    ``a_ext = a0 + j0|j0|/(2 smax)``, the acceleration every snap-limited path reaches:

    * ``|s| <= smax``; ``|j| <= max(jmax, |j0|)`` (a jerk beyond jmax is first brought back
      at full snap); ``|a| <= max(amax, |a0|, |a_ext|)``, so amax from any state of a move;
    * velocity: v stays between 0 and the velocities stage 1 passes through (stage 1:
      (a, j) to (0, 0) in minimum time, after that jerk correction), so
      ``|v| <= max |v| over stage 1``: |v0| unless a pushes v outward (a of the sign of v,
      or turning to it). The stop reverses only if stage 1 does, and once a has turned
      against v for good, |v| falls monotonically to 0. Stage 1 can exceed vmax from a
      state of a planned move; the stop itself keeps ``|v| <= vmax`` from every such state
      (tested, not proved);
    * duration (tested, not proved): at most stage 1 plus the time-optimal deceleration
      from its end velocity; from a cruise (a = j = 0) exactly the deceleration phase of a
      rest-to-rest move at that speed;
    * ``plan_stop((-x, -v, -a, -j))`` is the exact mirror of ``plan_stop((x, v, a, j))``.

    Raises PlanningError naming the component for a non-finite state, and when the numbers
    leave the range where a float plan is exact. Cost: tens of µs (tests/test_stop.py).
    """
    x0, v0, a0, j0 = check_state(state, limits)
    start: State = (x0, v0, a0, j0)
    if v0 == 0.0 and a0 == 0.0 and j0 == 0.0:
        return Trajectory(PROFILE, (), start, start)
    # plan in the frame where the first non-zero of (v, a, j) is positive: exact mirror
    key = v0 if v0 != 0.0 else (a0 if a0 != 0.0 else j0)
    sign = 1.0 if key > 0.0 else -1.0
    try:
        pieces = _stop_pieces(sign * v0, sign * a0, sign * j0, limits)
        traj = _build(start, pieces, sign)
    except (OverflowError, ZeroDivisionError, ValueError) as exc:
        raise _out_of_range(start, limits, str(exc)) from exc
    if not traj.segments:
        # motion below float resolution (e.g. a = 5e-324): no piece lasts; hold the state
        return Trajectory(PROFILE, (), start, start)
    _check_end(traj, limits)
    return traj


# -- the profile ------------------------------------------------------------------------


def _stop_pieces(v: float, a: float, j: float, lim: Limits) -> Plan:
    """The stop from (v, a, j) with v >= 0 (or v = 0, first non-zero of a, j positive)."""
    jmax, smax = lim.jmax, lim.smax
    plan: Plan = []
    if abs(j) > jmax:
        # a jerk beyond the bound: back to it at full snap, the fastest any path can
        dt = (abs(j) - jmax) / smax
        snap = -math.copysign(smax, j)
        _, v, a, j = advance(0.0, v, a, j, snap, dt)
        j = math.copysign(jmax, j)
        plan.append((snap, dt, None))
    stage1 = _to_target(a, j, 0.0, smax, jmax)
    v1 = _run(v, a, j, stage1)[0]
    return plan + _unified(v, a, j, v1, stage1, lim)


def _unified(v: float, a: float, j: float, v1: float, stage1: Pieces, lim: Limits) -> Plan:
    """Phase 1 to (d c, 0), plateau, phase 2 to rest; ``d c`` brakes the velocity ``v1``.

    Why v stays within hull(0, velocities of stage 1), for v1 > 0 (the plateau at -c; the
    mirror for v1 < 0). Stage 1 aims a at 0, phase 1 at -c below it: when stage 1 starts
    with snap -d̂, so does phase 1, and it switches later; when stage 1 starts with +d̂,
    phase 1 starts with -d̂ or switches earlier. So phase 1's jerk, hence a and v, stays at
    or below stage 1's until stage 1 ends with a = 0.
    Once the paths part, a crosses zero at most once more, downward, and is <= 0 from
    stage 1's end on; so v rises, if at all, below stage 1's velocities, then falls
    monotonically to 0, never below min(0, v where the paths parted).
    """
    _vmax, amax, jmax, smax = lim.as_tuple()
    a_ref = max(abs(a), abs(a + j * abs(j) / (2.0 * smax)))
    t1 = sum(d for _s, d in stage1)
    vscale = abs(v) + abs(v1) + a_ref * t1
    if abs(v1) <= _NOISE * vscale:
        return [(s, d, None) for s, d in stage1]
    d = -1.0 if v1 > 0.0 else 1.0  # sign of the plateau acceleration

    def residual(c: float) -> float:
        """d * (end velocity) with plateau c and no hold: < 0 means brake more."""
        vel = _run(v, a, j, _to_target(a, j, d * c, smax, jmax))[0]
        return d * vel + _phase2_gain(c, smax, jmax)

    if a == 0.0 and j == 0.0:
        # from a cruise: the mirror of a move's acceleration to |v|, the planner's own times
        st = seed_times(math.inf, abs(v), amax, jmax, smax)
        c = smax * st.t_d * (st.t_d + st.t_j)
        hold = st.t_a
    else:
        c, hold = _solve_plateau(
            residual, d * v1, d * (a + j * abs(j) / (2.0 * smax)), amax, vscale
        )
    plan: Plan = []
    phase1 = _to_target(a, j, d * c, smax, jmax)
    if hold > 0.0:
        # exact (a, j) at the plateau's ends, so no residual jerk drifts over a long hold
        plan += [(s, dt, None) for s, dt in phase1[:-1]]
        plan.append((phase1[-1][0], phase1[-1][1], (d * c, 0.0)))
        plan.append((0.0, hold, (d * c, 0.0)))
    else:
        plan += [(s, dt, None) for s, dt in phase1]
    plan += [(s, dt, None) for s, dt in _phase2(c, d, smax, jmax)]
    return plan


def _solve_plateau(
    residual: Callable[[float], float], r0: float, a_ext: float, amax: float, vscale: float
) -> tuple[float, float]:
    """(c, hold): the plateau magnitude and its duration, from residual(c) = 0.

    ``r0 = residual(0) < 0``; ``a_ext`` is the unavoidable extreme of a in the plateau's
    direction. For c < a_ext phase 1 passes a_ext and comes back to c ("from above"); the
    residual there rises, then falls steeply toward c = a_ext. Above a_ext it increases.
    A root above a_ext is the faster stop when both exist, so it is taken when it exists.
    """
    tol = _ROOT_TOL * vscale
    knot = min(max(a_ext, 0.0), amax)
    r_top = residual(amax)
    if knot > 0.0:
        r_knot = r_top if knot == amax else residual(knot)
        if r_knot >= 0.0:
            return _root(residual, 0.0, knot, r0, r_knot, tol), 0.0
        lo, r_lo = knot, r_knot
    else:
        lo, r_lo = 0.0, r0
    if r_top <= 0.0:
        return amax, -r_top / amax  # full plateau: hold at â for the rest
    return _root(residual, lo, amax, r_lo, r_top, tol), 0.0


# -- closed-form pieces -----------------------------------------------------------------


def _to_target(a: float, j: float, target: float, smax: float, jmax: float) -> Pieces:
    """Minimum-time (a, j) -> (target, 0) under |s| <= smax, |j| <= jmax (and |j| <= jmax now).

    The double integrator a'' = s: bang-bang about the switching curve
    a = target - j|j|/(2 smax), with a coast at |j| = jmax when the switch jerk exceeds it.
    """
    sigma = a - target + j * abs(j) / (2.0 * smax)  # > 0: above the curve
    u, beta = (1.0, j) if sigma >= 0.0 else (-1.0, -j)  # u = -1: the mirror, snap +smax first
    sigma *= u
    # squared |jerk| at the switch, j_sw^2 = beta^2/2 + smax (a - target), free of cancellation
    peak2 = smax * sigma + (beta * beta if beta < 0.0 else 0.0)
    jsw = math.sqrt(peak2)
    if jsw <= jmax:
        # (beta + jsw) / smax, in a form without cancellation when beta < 0 and jsw ~ -beta
        t1 = (beta + jsw) / smax if beta >= 0.0 else sigma / (jsw - beta)
        return [(-u * smax, t1), (u * smax, jsw / smax)]
    return [
        (-u * smax, max((beta + jmax) / smax, 0.0)),
        (0.0, max((peak2 - jmax * jmax) / (smax * jmax), 0.0)),
        (u * smax, jmax / smax),
    ]


def _phase2(c: float, d: float, smax: float, jmax: float) -> Pieces:
    """(d c, 0) -> (0, 0) in minimum time: the symmetric ramp, with a jerk coast if needed."""
    if not c > 0.0:
        return []
    ramp = math.sqrt(c / smax)  # not sqrt(smax c) / smax: no underflow to 0 for tiny c
    if ramp * smax <= jmax:
        return [(-d * smax, ramp), (d * smax, ramp)]
    ramp = jmax / smax
    return [(-d * smax, ramp), (0.0, max(c / jmax - ramp, 0.0)), (d * smax, ramp)]


def _phase2_gain(c: float, smax: float, jmax: float) -> float:
    """|velocity change| of phase 2 from |a| = c: c times half its duration (point symmetry)."""
    if not c > 0.0:
        return 0.0
    ramp = math.sqrt(c / smax)
    if ramp * smax <= jmax:
        return c * ramp
    return 0.5 * c * (c / jmax + jmax / smax)


def _run(v: float, a: float, j: float, pieces: Sequence[tuple[float, float]]) -> State3:
    """(v, a, j) after the pieces: the velocity part of the exact integration."""
    for s, dt in pieces:
        v += dt * (a + dt * (0.5 * j + s * dt / 6.0))
        a += dt * (j + 0.5 * s * dt)
        j += s * dt
    return v, a, j


def _root(
    f: Callable[[float], float], lo: float, hi: float, f_lo: float, f_hi: float, tol: float
) -> float:
    """x in [lo, hi] with f(x) = 0, given f(lo) < 0 <= f(hi): Anderson-Björck false position.

    Never leaves the bracket (about 9 evaluations on average, under 30 in the tests' draws);
    stops at |f| <= tol or at float resolution of the bracket, whichever comes first.
    """
    if f_hi <= tol:
        return hi
    side = 0
    stalled = False
    for _ in range(200):
        if hi - lo <= 4e-16 * hi:
            break
        if stalled and lo > 0.0 and hi > 1e3 * lo:
            # false position creeps (x doubles per step) across a bracket of many decades,
            # e.g. a root at 6e-90 in [1e-133, 0.02]: bisect in log scale instead
            x = math.sqrt(lo) * math.sqrt(hi)
        else:
            # from the lower end: exact when the root is many decades below hi (lo = 0)
            x = lo + (hi - lo) * (-f_lo / (f_hi - f_lo))
        if not lo < x < hi:
            x = 0.5 * (lo + hi)
        fx = f(x)
        if abs(fx) <= tol:
            return x
        if fx < 0.0:
            stalled = side == -1
            if stalled:  # the same end kept twice: shrink the other's weight
                m = 1.0 - fx / f_lo
                f_hi *= m if m > 0.0 else 0.5
            lo, f_lo, side = x, fx, -1
        else:
            stalled = side == 1
            if stalled:
                m = 1.0 - fx / f_hi
                f_lo *= m if m > 0.0 else 0.5
            hi, f_hi, side = x, fx, 1
    return lo if -f_lo < f_hi else hi


# -- building and checking --------------------------------------------------------------


def _build(start: State, plan: Plan, sign: float) -> Trajectory:
    """Integrate the plan from ``start`` with snaps times ``sign``; equal snaps merge.

    A knot replaces (a, j) after its piece by the exact values (times ``sign``) and ends
    the merge there.
    """
    x, v, a, j = start
    t = 0.0
    segs: list[Segment] = []
    cur: list[float] | None = None  # [t0, duration, snap, x0, v0, a0, j0] being merged
    for snap, dt, knot in plan:
        snap = sign * snap + 0.0  # a mirrored zero (-0.0) reads as 0.0 in JSON and CSV
        if dt > 0.0:
            if cur is not None and cur[2] == snap:
                cur[1] += dt
            else:
                if cur is not None:
                    segs.append(Segment(*cur))
                cur = [t, dt, snap, x, v, a, j]
            x, v, a, j = advance(cur[3], cur[4], cur[5], cur[6], snap, cur[1])
            t = cur[0] + cur[1]
        if knot is not None and (cur is not None or segs):  # nothing ran yet: the state
            a, j = sign * knot[0] + 0.0, sign * knot[1] + 0.0  # itself is exact
            if cur is not None:
                segs.append(Segment(*cur))
                cur = None
    if cur is not None:
        segs.append(Segment(*cur))
    return Trajectory(PROFILE, segs, start, (x, 0.0, 0.0, 0.0))


def _check_end(traj: Trajectory, lim: Limits) -> None:
    """Refuse a plan whose polynomials do not land at rest (no jump at its end)."""
    if not traj.segments:
        return
    _x0, v0, a0, j0 = traj.start
    if not math.isfinite(traj.duration) or not math.isfinite(traj.end[0]):
        raise _out_of_range(traj.start, lim, f"duration {traj.duration!r}, end {traj.end!r}")
    a_ref = max(lim.amax, abs(a0), abs(a0 + j0 * abs(j0) / (2.0 * lim.smax)))
    v_ref = max(lim.vmax, abs(v0), a_ref * traj.duration)
    j_ref = max(lim.jmax, abs(j0))
    _x, v, a, j = traj.segments[-1].end()
    if not (
        abs(v) <= END_TOLERANCE * v_ref
        and abs(a) <= END_TOLERANCE * a_ref
        and abs(j) <= END_TOLERANCE * j_ref
    ):
        raise _out_of_range(traj.start, lim, f"end state {(v, a, j)!r} is not at rest")


def _out_of_range(state: State, limits: Limits, why: str) -> PlanningError:
    return PlanningError(
        f"cannot plan a stop from {state!r} within {limits}: the numbers leave the range of "
        f"exact float arithmetic ({why}); rescale the limits or the state"
    )


__all__ = ["PROFILE", "plan_stop"]
