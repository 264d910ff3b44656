"""A jog: a fourth-order move to a target velocity, held, and ended inside the soft limits.

The velocity transition is a planned stop one level up: from ``(v0, a0, j0)`` to
``(v1, 0, 0)`` is the stop of ``(v0 - v1, a0, j0)`` (``plan_stop`` brings ``v - v1``,
``a`` and ``j`` to rest under the same bounds: the offset v1 changes neither a nor j nor
the snap), re-integrated from the real state. Its guarantees are ``plan_stop``'s on
``v - v1``: |s| <= smax, |j| and |a| within their bounds or brought back at the fastest
rate, and ``v`` between ``v1`` and the velocities of the stop's stage 1.

A :class:`JogReference` then cruises at ``v1`` (closed form, ``x = x_T + v1 (t - T)``)
until the planned stop that rests inside the soft limits at the latest cycle: at
``v1 != 0`` every jog ends there, unless ``stop``, another jog or a move comes first.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from dmcd.errors import PlanningError
from dmcd.trajectory.extent import (
    SoftLimitExcursion,
    check_trajectory_inside,
    trajectory_inside,
)
from dmcd.trajectory.limits import Limits, check_finite
from dmcd.trajectory.segments import Segment, State, Trajectory
from dmcd.trajectory.stop import plan_stop

PROFILE = "jog"


def plan_velocity(state: State, v1: float, limits: Limits) -> Trajectory:
    """The transition from ``state = (x, v, a, j)`` to ``(x_T, v1, 0, 0)`` (m, m/s, ...).

    Starts exactly at ``state``; x, v, a and j continuous; after its ``duration`` T the
    Trajectory holds ``end = (x_T, v1, 0, 0)`` (a constant: the cruise is
    :class:`JogReference`'s). Raises PlanningError for ``|v1| > vmax`` or bad input.
    """
    v1 = check_finite("v1", v1)
    if abs(v1) > limits.vmax:
        raise PlanningError(f"v1 must be in [-{limits.vmax:g}, {limits.vmax:g}] m/s, got {v1!r}")
    x0, v0, a0, j0 = (check_finite(f"state.{n}", c) for n, c in zip("xvaj", state, strict=True))
    rel = plan_stop((0.0, v0 - v1, a0, j0), limits)
    # x = x0 + x_rel(t) + v1 t exactly: the stop's own segments (and knots), shifted
    segs = [
        Segment(s.t0, s.duration, s.snap, x0 + s.x0 + v1 * s.t0, s.v0 + v1, s.a0, s.j0)
        for s in rel.segments
    ]
    duration = rel.duration
    end: State = (x0 + rel.end[0] + v1 * duration, v1, 0.0, 0.0)
    start: State = (x0, v0, a0, j0)
    return Trajectory(PROFILE, segs, start, end if segs else (x0, v1, 0.0, 0.0))


class JogReference:
    """Transition, cruise at ``v1`` from ``t_cruise_s``, and the stop from ``stop_at_s``
    (inf: none). ``sample(t)`` is (x, v, a, j) at ``t`` s from the jog's start."""

    __slots__ = ("duration", "end_position", "stop", "stop_at_s", "t_cruise_s", "transition",
                 "v1", "x_cruise")  # fmt: skip

    def __init__(
        self, transition: Trajectory, stop_at_s: float = math.inf, stop: Trajectory | None = None
    ) -> None:
        self.transition = transition
        self.v1 = transition.end[1]
        self.x_cruise = transition.end[0]
        self.t_cruise_s = transition.duration
        self.stop_at_s = stop_at_s if stop is not None else math.inf
        self.stop = stop
        if stop is not None:
            self.duration = stop_at_s + stop.duration
            self.end_position = stop.end[0]
        elif self.v1 == 0.0:
            self.duration = transition.duration
            self.end_position = transition.end[0]
        else:
            self.duration = math.inf
            self.end_position = math.copysign(math.inf, self.v1)

    def sample(self, t: float) -> State:
        if t >= self.stop_at_s:
            assert self.stop is not None
            return self.stop.sample(t - self.stop_at_s)
        if t < self.t_cruise_s:
            return self.transition.sample(t)
        v1 = self.v1
        return (self.x_cruise + v1 * (t - self.t_cruise_s), v1, 0.0, 0.0)

    def inside_until(self, t: float, soft_min_m: float, soft_max_m: float) -> bool:
        """Whether the path without its stop stays in the limits over [0, t]."""
        if not trajectory_inside(self.transition, soft_min_m, soft_max_m, t):
            return False
        if t > self.t_cruise_s:
            return soft_min_m <= self.x_cruise + self.v1 * (t - self.t_cruise_s) <= soft_max_m
        return True


def plan_jog(
    state: State,
    v1: float,
    limits: Limits,
    soft_min_m: float,
    soft_max_m: float,
    period_s: float,
) -> JogReference:
    """The jog from ``state`` at ``v1`` with its stop at the latest cycle (a multiple of
    ``period_s`` from the start) from which the whole path rests inside the soft limits.

    The cruise part is closed form (the stop from a cruise has a fixed length ``D``: the
    rest position is ``x_T + v1 (t - T) + D``); a limit reached before the cruise is
    found by false position on the stop's rest position over the transition, then checked
    cycle by cycle (a bisection over the cycles where the rest is not monotone). Raises
    SoftLimitExcursion when even a stop at the start would leave the limits (naming how
    far it would go).
    """
    transition = plan_velocity(state, v1, limits)
    free = JogReference(transition)
    if v1 == 0.0:  # a transition to rest: it is itself the stop
        check_trajectory_inside(transition, soft_min_m, soft_max_m)
        return free

    t_cruise = transition.duration
    # the stop from the cruise at x: the one from (0, v1, 0, 0), shifted by x (monotone in
    # x: it rests inside exactly when its end does)
    from_cruise = plan_stop((0.0, v1, 0.0, 0.0), limits)
    length = from_cruise.end[0]

    def stop_at(n: int) -> Trajectory | None:
        """The stop begun at cycle ``n`` when the whole path with it stays inside."""
        t = n * period_s
        if not free.inside_until(t, soft_min_m, soft_max_m):
            return None
        if t >= t_cruise:
            x = free.sample(t)[0]
            return _shifted(from_cruise, x) if soft_min_m <= x + length <= soft_max_m else None
        stop = plan_stop(free.sample(t), limits)
        return stop if trajectory_inside(stop, soft_min_m, soft_max_m) else None

    first = stop_at(0)
    if first is None:  # even stopping at once leaves the limits: say how far
        check_trajectory_inside(plan_stop(state, limits), soft_min_m, soft_max_m)
        raise SoftLimitExcursion(state[0], "soft_max" if v1 > 0 else "soft_min",
                                 soft_max_m if v1 > 0 else soft_min_m)  # fmt: skip
    n_cruise = math.ceil(t_cruise / period_s)
    bound = soft_max_m if v1 > 0.0 else soft_min_m
    sign = 1.0 if v1 > 0.0 else -1.0
    t_star = t_cruise + (bound - transition.end[0] - length) / v1
    if t_star < n_cruise * period_s:
        # the limit comes before the cruise: where the stop's rest reaches it, continuous
        def over(t: float) -> float:
            return sign * (plan_stop(free.sample(t), limits).end[0] - bound)

        g_0, g_t = over(0.0), over(t_cruise)
        t_star = _crossing(over, t_cruise, g_0, g_t, period_s) if g_t > 0.0 else t_cruise
    n = math.floor(t_star / period_s)
    for _ in range(6):  # rounding at the bound, or a path that turns: a few cycles earlier
        if n <= 0:
            return JogReference(transition, 0.0, first)
        stop = stop_at(n)
        if stop is not None:
            for _ in range(4):  # the crossing is found to a quarter cycle: maybe one more
                later = stop_at(n + 1)
                if later is None:
                    break
                n, stop = n + 1, later
            return JogReference(transition, n * period_s, stop)
        n -= 1
    lo_n, hi_n, best = 0, n, first  # the rest is not monotone here: bisect over the cycles
    while hi_n - lo_n > 1:
        mid = (lo_n + hi_n) // 2
        stop = stop_at(mid)
        if stop is not None:
            lo_n, best = mid, stop
        else:
            hi_n = mid
    return JogReference(transition, lo_n * period_s, best)


def _crossing(
    f: Callable[[float], float], hi: float, f_lo: float, f_hi: float, resolution: float
) -> float:
    """The t in [0, hi] where f crosses 0 (f(0) < 0 < f(hi)), to ``resolution`` (a cycle:
    the stop begins on one anyway): Illinois false position, the lower end returned."""
    lo, side = 0.0, 0
    for _ in range(60):
        if hi - lo <= 0.25 * resolution:
            break
        t = hi - f_hi * (hi - lo) / (f_hi - f_lo)
        if not lo < t < hi:
            t = 0.5 * (lo + hi)
        g = f(t)
        if g <= 0.0:
            lo, f_lo = t, g
            if side == -1:
                f_hi *= 0.5
            side = -1
        else:
            hi, f_hi = t, g
            if side == 1:
                f_lo *= 0.5
            side = 1
    return lo


def _shifted(traj: Trajectory, dx: float) -> Trajectory:
    """``traj`` moved by ``dx`` metres."""
    segs = [Segment(g.t0, g.duration, g.snap, g.x0 + dx, g.v0, g.a0, g.j0) for g in traj.segments]
    x, v, a, j = traj.start
    return Trajectory(traj.profile, segs, (x + dx, v, a, j), (traj.end[0] + dx, *traj.end[1:]))


__all__ = ["PROFILE", "JogReference", "plan_jog", "plan_velocity"]
