"""The time-optimal rest-to-rest profile under velocity, acceleration, jerk and snap bounds.

A symmetric optimum exists (a move and its time-reversed mirror are both feasible and the
feasible set is convex), so only the first half is planned: from rest to the midpoint
``x = L/2`` with zero acceleration, velocity and jerk free there. Its snap is bang-bang
with arcs on the jerk and acceleration bounds (docs/model.md §3):

    +d r1 | 0 h1 (j = ĵ) | -d r1 | 0 ha (a = â) | -d r2 | 0 h2 (j = -ĵ) | +d r3

* velocity bound inactive: ``r3 = 0``; the rise-and-plateau time ``p = 2 r1 + h1 + ha``
  fixes the rest (r1, then h1, then ha grow in turn; the negative lobe balances the
  acceleration), and the midpoint position grows with ``p``;
* velocity bound touched at the midpoint: ``v(τ) = v̂`` adds the last ramp ``r3``;
* a cruise at v̂: the nested profile (jerk back to zero at v̂) is optimal, plus cruise.

Each family is solved to float resolution; the tests hold the result against a linear
program over piecewise-constant snap (optimal/LP at most 1.00035 on the 37 cases checked;
the LP checks bounds at grid points only, so it may sit slightly below any exact move).
"""

from __future__ import annotations

import math

from dmcd.trajectory.roots import solve_increasing
from dmcd.trajectory.seed_profile import SeedTimes, accel_pieces, seed_times
from dmcd.trajectory.segments import advance

Pieces = list[tuple[float, float]]


class _Half:
    """The half-profile family for one set of bounds (all positive floats, SI)."""

    __slots__ = ("a", "h1max", "j", "k1", "k2", "r1max", "rj", "s", "v")

    def __init__(self, vmax: float, amax: float, jmax: float, smax: float) -> None:
        self.s = smax
        self.j = jmax
        self.a = amax
        self.v = vmax
        self.rj = jmax / smax
        ra = math.sqrt(amax / smax)
        jerk_first = self.rj < ra  # the rise's jerk reaches ĵ before its acceleration â
        self.r1max = self.rj if jerk_first else ra
        self.h1max = max(amax / jmax - self.rj, 0.0) if jerk_first else 0.0
        self.k1 = 2.0 * self.r1max  # knots of p: ramp, then jerk arc, then â arc
        self.k2 = self.k1 + self.h1max

    def times(self, p: float, r3: float) -> tuple[float, float, float, float, float]:
        """(r1, h1, ha, r2, h2) for rise time ``p`` (s) and last ramp ``r3`` (s)."""
        if p <= self.k1:
            r1, h1, ha = 0.5 * p, 0.0, 0.0
        else:
            r1 = self.r1max
            rest = p - self.k1
            h1 = min(rest, self.h1max)
            ha = rest - h1
        area = r1 * (r1 + h1)  # the negative lobe must remove the peak acceleration
        r2 = -r3 + math.sqrt(2.0 * r3 * r3 + 2.0 * area)
        h2 = 0.0
        rj = self.rj
        if r2 > rj:
            r2 = rj
            h2 = max((area - 0.5 * rj * rj - rj * r3 + 0.5 * r3 * r3) / rj, 0.0)
        return r1, h1, ha, r2, h2

    def pieces(self, p: float, r3: float) -> Pieces:
        r1, h1, ha, r2, h2 = self.times(p, r3)
        s = self.s
        return [(s, r1), (0.0, h1), (-s, r1), (0.0, ha), (-s, r2), (0.0, h2), (s, r3)]

    def end(self, p: float, r3: float) -> tuple[float, float]:
        """(x, v) at the midpoint: exact integration of the seven pieces."""
        r1, h1, ha, r2, h2 = self.times(p, r3)
        s = self.s
        # +s r1
        j = s * r1
        a = 0.5 * s * r1 * r1
        v = s * r1**3 / 6.0
        x = s * r1**4 / 24.0
        # 0 h1 (j const)
        x += h1 * (v + h1 * (0.5 * a + h1 * j / 6.0))
        v += h1 * (a + 0.5 * j * h1)
        a += j * h1
        # -s r1, then 0 ha, -s r2, 0 h2, +s r3
        for snap, dt in ((-s, r1), (0.0, ha), (-s, r2), (0.0, h2), (s, r3)):
            x += dt * (v + dt * (0.5 * a + dt * (j / 6.0 + snap * dt / 24.0)))
            v += dt * (a + dt * (0.5 * j + snap * dt / 6.0))
            a += dt * (j + 0.5 * snap * dt)
            j += snap * dt
        return x, v

    def plateau_line(self, r3: float) -> tuple[float, float, float, float]:
        """At p = k2 (plateau about to grow): (x, v, dx/dha at ha=0, and â)."""
        x0, v0 = self.end(self.k2, r3)
        _r1, _h1, _ha, r2, h2 = self.times(self.k2, r3)
        # a longer plateau δ: v grows by â δ, x by δ (v_m + â t_fall) + â δ²/2, with v_m the
        # plateau's velocity and t_fall the time after it
        t_fall = r2 + h2 + r3
        slope = self._plateau_velocity() + self.a * t_fall
        return x0, v0, slope, self.a

    def _plateau_velocity(self) -> float:
        """Velocity on the plateau: the symmetric rise (+d r1, 0 h1, -d r1) gains peak·T/2."""
        r1 = self.r1max
        h1 = self.h1max
        peak = self.s * r1 * (r1 + h1)
        return 0.5 * peak * (2.0 * r1 + h1)

    def solve(self, which: int, target: float, r3: float) -> float:
        """p with end(p, r3)[which] = target; ``which`` 0 = position, 1 = velocity."""
        k2 = self.k2
        f_k2 = self.end(k2, r3)[which]
        if target > f_k2:
            x0, v0, slope, acc = self.plateau_line(r3)
            if which == 1:
                return k2 + (target - v0) / acc
            # x0 + slope δ + acc δ²/2 = target, stable root
            c = target - x0
            return k2 + 2.0 * c / (slope + math.sqrt(slope * slope + 2.0 * acc * c))

        # x is a degree-4 and v a degree-3 form in the durations, so their 4th and 3rd
        # roots are nearly linear in p: false position on the root converges in a few steps.
        power = 0.25 if which == 0 else 1.0 / 3.0

        def f(p: float) -> float:
            return math.pow(max(self.end(p, r3)[which], 0.0), power)

        goal = math.pow(target, power)
        lo, f_lo = 0.0, f(0.0)
        if r3 == 0.0:
            # pure bang-bang below this knot: every duration scales with p, closed form
            p_a = min(math.sqrt(2.0) * self.rj, self.k1)
            f_a = f(p_a)
            if goal <= f_a:
                return p_a * goal / f_a
            lo, f_lo = p_a, f_a
        if self.k1 > lo:
            f_k1 = f(self.k1)
            if goal <= f_k1:
                return solve_increasing(f, goal, lo, self.k1, f_lo, f_k1)
            lo, f_lo = self.k1, f_k1
        return solve_increasing(f, goal, lo, k2, f_lo, math.pow(f_k2, power))


def optimal_pieces(distance: float, vmax: float, amax: float, jmax: float, smax: float) -> Pieces:
    """(snap, duration) pieces of the time-optimal rest-to-rest move over ``distance`` (m)."""
    length = abs(distance)
    if length == 0.0:
        return []
    sign = 1.0 if distance > 0.0 else -1.0
    half = _Half(vmax, amax, jmax, smax)
    target = 0.5 * length
    p = half.solve(0, target, 0.0)
    if half.end(p, 0.0)[1] <= vmax:
        first = half.pieces(p, 0.0)
    else:
        st = seed_times(math.inf, vmax, amax, jmax, smax)
        x_exit = 0.5 * vmax * st.accel_time  # the nested profile at v̂, no cruise
        if target >= x_exit:
            acc = accel_pieces(smax, st.t_d, st.t_j, st.t_a)
            # the cruise from the integrated floats, so a long cruise adds no rounding drift
            x = v = a = j = 0.0
            for snap, dt in acc:
                x, v, a, j = advance(x, v, a, j, snap, dt)
            first = [*acc, (0.0, max(target - x, 0.0) / v)]
        else:
            first = _touching(half, target, st)
    full = first + [(-s, d) for s, d in reversed(first)]
    return [(sign * s, d) for s, d in full]


def _touching(half: _Half, target: float, st: SeedTimes) -> Pieces:
    """The family with v(τ) = v̂ at the midpoint: (p, r3) from the position and velocity.

    Newton on the two end conditions, started on the line between the family's ends (the
    no-cruise move that first touches v̂, and the nested profile at v̂); nested 1-D solves
    are the fallback when Newton leaves the family or stalls.
    """
    vmax = half.v
    r3_exit = st.t_d
    p_exit = 2.0 * st.t_d + st.t_j + st.t_a
    p_entry = half.solve(1, vmax, 0.0)
    x_entry = half.end(p_entry, 0.0)[0]
    x_exit = 0.5 * vmax * st.accel_time
    w = (target - x_entry) / (x_exit - x_entry) if x_exit > x_entry else 0.5
    w = min(max(w, 0.0), 1.0)
    found = _newton2(half, target, p_entry + w * (p_exit - p_entry), w * r3_exit, r3_exit)
    if found is None:
        found = _nested(half, target, r3_exit)
    return half.pieces(*found)


def _in_family(half: _Half, p: float, r3: float, r3_exit: float) -> bool:
    """True when (p, r3) is a valid member: the lobe ends on its up-ramp, no negative hold."""
    if not (p > 0.0 and 0.0 <= r3 <= r3_exit * (1.0 + 1e-12)):
        return False
    r1, h1, _ha, r2, _h2 = half.times(p, r3)
    area = r1 * (r1 + h1)
    rj = half.rj
    raw_h2 = (area - 0.5 * rj * rj - rj * r3 + 0.5 * r3 * r3) / rj if r2 >= rj else 0.0
    return r2 >= r3 * (1.0 - 1e-12) and raw_h2 >= -1e-12 * (p + r3)


def _newton2(
    half: _Half, target: float, p: float, r3: float, r3_exit: float
) -> tuple[float, float] | None:
    """Solve x(p, r3) = target, v(p, r3) = v̂ by Newton with a forward-difference Jacobian."""
    vmax = half.v
    scale_p = max(p, 1e-300)
    scale_r = max(r3_exit, 1e-300)
    for _ in range(30):
        x, v = half.end(p, r3)
        gx = x / target - 1.0
        gv = v / vmax - 1.0
        if abs(gx) <= 1e-14 and abs(gv) <= 1e-14:
            return (p, r3) if _in_family(half, p, r3, r3_exit) else None
        dp = 1e-7 * scale_p
        dr = 1e-7 * scale_r if r3 + 1e-7 * scale_r <= r3_exit else -1e-7 * scale_r
        xp, vp = half.end(p + dp, r3)
        xr, vr = half.end(p, r3 + dr)
        a11 = (xp - x) / (target * dp)
        a21 = (vp - v) / (vmax * dp)
        a12 = (xr - x) / (target * dr)
        a22 = (vr - v) / (vmax * dr)
        det = a11 * a22 - a12 * a21
        if det == 0.0 or not math.isfinite(det):
            return None
        step_p = (gx * a22 - gv * a12) / det
        step_r = (gv * a11 - gx * a21) / det
        # damp so that the iterate stays in p > 0, 0 <= r3 <= r3_exit
        k = 1.0
        if p - step_p <= 0.0:
            k = min(k, 0.5 * p / step_p)
        if r3 - step_r < 0.0:
            k = min(k, r3 / step_r) if step_r > 0.0 else k
        if r3 - step_r > r3_exit:
            k = min(k, (r3 - r3_exit) / step_r) if step_r < 0.0 else k
        p -= k * step_p
        r3 -= k * step_r
        r3 = min(max(r3, 0.0), r3_exit)
    return None


def _nested(half: _Half, target: float, r3_exit: float) -> tuple[float, float]:
    """Fallback: r3 from the position by false position, p from the velocity inside it."""
    vmax = half.v

    def p_for(r3: float) -> float:
        return half.solve(1, vmax, r3)

    def x_of_r3(r3: float) -> float:
        return half.end(p_for(r3), r3)[0]

    x_lo = x_of_r3(0.0)
    x_hi = x_of_r3(r3_exit)
    r3 = solve_increasing(x_of_r3, target, 0.0, r3_exit, x_lo, x_hi)
    return p_for(r3), r3


__all__ = ["optimal_pieces"]
