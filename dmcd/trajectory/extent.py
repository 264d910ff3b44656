"""Where a piecewise-constant-snap path goes: its position extrema, found analytically.

On a segment the position is a quartic; its extrema lie at the segment's ends or where
the velocity, a cubic, is zero. The cubic is split at the roots of its derivative (the
acceleration, a quadratic) into monotone pieces, and each piece with a sign change
holds exactly one root, found by bracketed false position to float resolution. Plain
floats, no allocation beyond a few small lists: it runs between two cycles.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable

from dmcd.errors import PlanningError
from dmcd.trajectory.segments import Segment, Trajectory


def _velocity(seg: Segment, tau: float) -> float:
    return seg.v0 + tau * (seg.a0 + tau * (0.5 * seg.j0 + seg.snap * tau / 6.0))


def _position(seg: Segment, tau: float) -> float:
    return seg.at(tau)[0]


def _acceleration_roots(seg: Segment, length: float) -> list[float]:
    """Times in (0, length) where a = a0 + j0 τ + s τ²/2 is zero (v's turning points)."""
    s, j, a = seg.snap, seg.j0, seg.a0
    roots: list[float] = []
    if s != 0.0:
        disc = j * j - 2.0 * s * a
        if disc >= 0.0:
            r = math.sqrt(disc)
            # the stable pair: q = -(j + sign(j) r), roots q/s and 2a/q (no cancellation)
            q = -(j + math.copysign(r, j))
            if q != 0.0:
                roots += [q / s, 2.0 * a / q]
            else:
                roots.append(0.0)
    elif j != 0.0:
        roots.append(-a / j)
    return sorted(t for t in roots if 0.0 < t < length)


def segment_range(seg: Segment, length: float | None = None) -> tuple[float, float]:
    """(min x, max x) over the first ``length`` s of ``seg`` (all of it by default)."""
    end = seg.duration if length is None else min(max(length, 0.0), seg.duration)
    x_end = _position(seg, end)
    lo, hi = min(seg.x0, x_end), max(seg.x0, x_end)
    knots = [0.0, *_acceleration_roots(seg, end), end]
    for t_a, t_b in itertools.pairwise(knots):
        v_a, v_b = _velocity(seg, t_a), _velocity(seg, t_b)
        if v_a == 0.0 or v_b == 0.0 or (v_a > 0.0) == (v_b > 0.0):
            # no interior sign change: x is monotone on the piece (its ends are checked,
            # a zero at a knot is an end or a turning point found on either side)
            for tau in (t_a, t_b):
                x = _position(seg, tau)
                lo, hi = min(lo, x), max(hi, x)
            continue
        x = _position(seg, _monotone_root(seg, t_a, t_b, v_a, v_b))
        lo, hi = min(lo, x), max(hi, x)
    return lo, hi


def _monotone_root(seg: Segment, t_a: float, t_b: float, v_a: float, v_b: float) -> float:
    """The one zero of v in (t_a, t_b), v monotone there with v_a, v_b of opposite signs:
    Newton from the false-position point, kept in the bracket (a few steps)."""
    s, j, a, v0 = seg.snap, seg.j0, seg.a0, seg.v0
    t = t_a - v_a * (t_b - t_a) / (v_b - v_a)
    for _ in range(40):
        v = v0 + t * (a + t * (0.5 * j + s * t / 6.0))
        if v == 0.0:
            return t
        if (v > 0.0) == (v_a > 0.0):
            t_a = t
        else:
            t_b = t
        dv = a + t * (j + 0.5 * s * t)
        step = v / dv if dv != 0.0 else math.inf
        t_new = t - step
        if not t_a < t_new < t_b:
            t_new = 0.5 * (t_a + t_b)
        if abs(t_new - t) <= 1e-15 * max(abs(t), 1e-300) or t_b - t_a <= 4e-16 * t_b:
            return t_new
        t = t_new
    return t


def segment_inside(seg: Segment, length: float, soft_min_m: float, soft_max_m: float) -> bool:
    """Whether the first ``length`` s of ``seg`` stay in [soft_min_m, soft_max_m]: a cheap
    bound of |x - x0| first, the exact extrema only for a segment that comes near."""
    end = min(max(length, 0.0), seg.duration)
    bound = end * (abs(seg.v0) + end * (0.5 * abs(seg.a0)
                   + end * (abs(seg.j0) / 6.0 + abs(seg.snap) * end / 24.0)))  # fmt: skip
    if soft_min_m <= seg.x0 - bound and seg.x0 + bound <= soft_max_m:
        return True
    lo, hi = segment_range(seg, end)
    return soft_min_m <= lo and hi <= soft_max_m


def trajectory_inside(
    traj: Trajectory, soft_min_m: float, soft_max_m: float, until_s: float = math.inf
) -> bool:
    """Whether ``traj`` over [0, until_s] (its held end included) stays in the limits."""
    if not soft_min_m <= traj.start[0] <= soft_max_m:
        return False
    if until_s >= traj.duration and not soft_min_m <= traj.end[0] <= soft_max_m:
        return False
    for seg in traj.segments:
        if seg.t0 >= until_s:
            break
        if not segment_inside(seg, until_s - seg.t0, soft_min_m, soft_max_m):
            return False
    return True


def path_range(segments: Iterable[Segment], until_s: float = math.inf) -> tuple[float, float]:
    """(min x, max x) over the segments up to ``until_s`` from the trajectory's start;
    (inf, -inf) when no segment starts before it."""
    lo, hi = math.inf, -math.inf
    for seg in segments:
        if seg.t0 >= until_s and seg.t0 > 0.0:
            break
        s_lo, s_hi = segment_range(seg, until_s - seg.t0)
        lo, hi = min(lo, s_lo), max(hi, s_hi)
    return lo, hi


def trajectory_range(traj: Trajectory, until_s: float = math.inf) -> tuple[float, float]:
    """(min x, max x) of ``traj`` over [0, until_s], its start and held end included."""
    x_start = traj.start[0]
    lo, hi = path_range(traj.segments, until_s)
    lo, hi = min(lo, x_start), max(hi, x_start)
    if until_s >= traj.duration:
        lo, hi = min(lo, traj.end[0]), max(hi, traj.end[0])
    return lo, hi


class SoftLimitExcursion(PlanningError):
    """A path that would leave the soft limits; ``position`` is how far it would go."""

    def __init__(self, position_m: float, bound: str, limit_m: float) -> None:
        super().__init__(f"the path would reach {position_m:.6g} m, beyond {bound} {limit_m:g} m")
        self.position_m = position_m
        self.bound = bound
        self.limit_m = limit_m


def check_inside(lo: float, hi: float, soft_min_m: float, soft_max_m: float) -> None:
    """Raise SoftLimitExcursion when [lo, hi] is not inside [soft_min_m, soft_max_m]."""
    if hi > soft_max_m:
        raise SoftLimitExcursion(hi, "soft_max", soft_max_m)
    if lo < soft_min_m:
        raise SoftLimitExcursion(lo, "soft_min", soft_min_m)


def check_trajectory_inside(traj: Trajectory, soft_min_m: float, soft_max_m: float) -> None:
    """Raise SoftLimitExcursion naming how far ``traj`` would go beyond the soft limits."""
    if not trajectory_inside(traj, soft_min_m, soft_max_m):
        lo, hi = trajectory_range(traj)
        check_inside(lo, hi, soft_min_m, soft_max_m)


__all__ = [
    "SoftLimitExcursion",
    "check_inside",
    "check_trajectory_inside",
    "path_range",
    "segment_inside",
    "segment_range",
    "trajectory_inside",
    "trajectory_range",
]
