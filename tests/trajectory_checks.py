"""Shared checks of a planned trajectory: exact end state, bounds, continuity, finiteness."""

from __future__ import annotations

import math
from bisect import bisect_right

from dmcd.trajectory import Limits, Segment, Trajectory

REL = 1e-9


def critical_taus(seg: Segment) -> list[float]:
    """Times in a segment where v or a may peak: its end, j = 0 (a's extremum) and the
    roots of a = 0 (v's extrema); some may fall outside [0, duration]."""
    taus = [seg.duration]
    if seg.snap != 0.0:
        taus.append(-seg.j0 / seg.snap)
        disc = seg.j0 * seg.j0 - 2.0 * seg.snap * seg.a0
        if disc >= 0.0:
            r = math.sqrt(disc)
            taus += [(-seg.j0 + r) / seg.snap, (-seg.j0 - r) / seg.snap]
    elif seg.j0 != 0.0:
        taus.append(-seg.a0 / seg.j0)
    return taus


def segment_extremes(traj: Trajectory) -> tuple[float, float, float, float]:
    """Largest |v|, |a|, |j|, |s| over the trajectory: dense samples plus analytic extrema."""
    vmax = amax = jmax = smax = 0.0
    for seg in traj.segments:
        smax = max(smax, abs(seg.snap))
        taus = [seg.duration * k / 32.0 for k in range(33)] + critical_taus(seg)
        for tau in taus:
            if 0.0 <= tau <= seg.duration:
                _, v, a, j = seg.at(tau)
                vmax, amax, jmax = max(vmax, abs(v)), max(amax, abs(a)), max(jmax, abs(j))
    return vmax, amax, jmax, smax


def check_trajectory(traj: Trajectory, x0: float, x1: float, lim: Limits) -> None:
    """Assert every property the planner promises for a rest-to-rest move."""
    assert math.isfinite(traj.duration) and traj.duration >= 0.0
    bounds = lim.as_tuple()
    if x0 == x1:
        assert traj.duration == 0.0
    # the last polynomial, evaluated at its own end, lands on the target at rest
    if traj.segments:
        x, v, a, j = traj.segments[-1].end()
        assert abs(x - x1) <= REL * max(1.0, abs(x1)), (x, x1)
        for value, bound in zip((v, a, j), bounds[:3], strict=True):
            assert abs(value) <= REL * bound, (v, a, j, bounds)
        first = traj.segments[0]
        assert (first.x0, first.v0, first.a0, first.j0) == (x0, 0.0, 0.0, 0.0)
    # contiguous in time and continuous in x..j across segments
    t = 0.0
    for prev, nxt in zip(traj.segments, traj.segments[1:], strict=False):
        t += prev.duration
        assert nxt.t0 == t
        end = prev.end()
        start = (nxt.x0, nxt.v0, nxt.a0, nxt.j0)
        assert abs(end[0] - start[0]) <= REL * max(1.0, abs(x1))
        for k in range(1, 4):
            assert abs(end[k] - start[k]) <= REL * bounds[k - 1]
    for seg in traj.segments:
        assert seg.duration > 0.0
        assert all(
            math.isfinite(f)
            for f in (seg.t0, seg.duration, seg.snap, seg.x0, seg.v0, seg.a0, seg.j0)
        )
    peaks = segment_extremes(traj)
    for name, peak, bound in zip(("v", "a", "j", "s"), peaks, bounds, strict=True):
        assert peak <= bound * (1.0 + REL), f"|{name}| peak {peak!r} > bound {bound!r}"
    # the per-cycle sampler agrees with each segment's own polynomial inside and at its ends
    starts = [seg.t0 for seg in traj.segments]
    for seg in traj.segments:
        for frac in (0.0, 0.37, 0.81):
            t_s = seg.t0 + frac * seg.duration
            got = traj.sample(t_s)
            # in floats t_s may round onto the next segment's start: compare with that one
            owner = traj.segments[bisect_right(starts, t_s) - 1]
            want = owner.at(t_s - owner.t0)
            if t_s <= 0.0:
                want = (x0, 0.0, 0.0, 0.0)
            elif t_s >= traj.duration:
                want = (x1, 0.0, 0.0, 0.0)
            assert abs(got[0] - want[0]) <= REL * max(1.0, abs(x1))
            for k in range(1, 4):
                assert abs(got[k] - want[k]) <= REL * bounds[k - 1]
    # sampling holds the start before 0 and the end after t_f
    assert traj.sample(-1.0) == (x0, 0.0, 0.0, 0.0)
    assert traj.sample(traj.duration + 1.0) == (x1, 0.0, 0.0, 0.0)
    for k in range(21):
        state = traj.sample(traj.duration * k / 20.0)
        assert all(math.isfinite(f) for f in state)
