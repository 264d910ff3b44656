"""plan_velocity, plan_jog and the analytic position extrema (dmcd.trajectory.jog, .extent).

Seeded property tests (hypothesis, derandomized): the transition starts exactly at the
state, ends at (x_T, v1, 0, 0) and holds the bounds; the jog's stop is at the latest cycle
from which the path rests inside the soft limits; the analytic range of a path is what
dense sampling finds, never less.
"""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dmcd.errors import PlanningError
from dmcd.trajectory import Limits, Trajectory, plan, plan_stop
from dmcd.trajectory.extent import SoftLimitExcursion, trajectory_inside, trajectory_range
from dmcd.trajectory.jog import JogReference, plan_jog, plan_velocity
from tests.trajectory_checks import segment_extremes

LIM = Limits(0.04, 0.02, 0.03, 0.1)
SETTINGS = settings(max_examples=300, deadline=None, derandomize=True)


@st.composite
def move_states(draw: st.DrawFn) -> tuple[float, float, float, float]:
    """A state taken on a planned rest-to-rest move under LIM."""
    x0 = draw(st.integers(-50_000, 50_000)) * 1e-6  # µm: no subnormal distances
    x1 = draw(st.integers(-50_000, 50_000)) * 1e-6
    traj = plan(x0, x1, LIM)
    return traj.sample(draw(st.floats(0.0, 1.0)) * traj.duration)


def dense_range(
    traj: JogReference | Trajectory, until: float, n: int = 4000
) -> tuple[float, float]:
    xs = [traj.sample(until * i / n)[0] for i in range(n + 1)]
    return min(xs), max(xs)


@SETTINGS
@given(move_states(), st.floats(-0.04, 0.04))
def test_the_transition_starts_at_the_state_ends_at_the_velocity_within_the_bounds(
    state: tuple[float, float, float, float], v1: float
) -> None:
    traj = plan_velocity(state, v1, LIM)
    assert traj.sample(0.0) == state
    x, v, a, j = traj.segments[-1].end() if traj.segments else state
    assert abs(v - v1) <= 1e-9 * LIM.vmax and abs(a) <= 1e-9 * LIM.amax
    assert abs(j) <= 1e-9 * LIM.jmax and abs(x - traj.end[0]) <= 1e-12
    assert traj.end[1:] == (v1, 0.0, 0.0) or not traj.segments
    vpk, apk, jpk, spk = segment_extremes(traj)
    assert vpk <= LIM.vmax * (1 + 1e-9) and apk <= LIM.amax * (1 + 1e-9)
    assert jpk <= LIM.jmax * (1 + 1e-9) and spk <= LIM.smax
    for prev, nxt in zip(traj.segments, traj.segments[1:], strict=False):
        end = prev.end()
        for got, want in zip((nxt.x0, nxt.v0, nxt.a0, nxt.j0), end, strict=True):
            assert got == pytest.approx(want, rel=1e-12, abs=1e-15)


def test_a_velocity_above_vmax_is_refused_naming_the_range() -> None:
    with pytest.raises(PlanningError, match=r"v1 must be in \[-0.04, 0.04\] m/s"):
        plan_velocity((0.0, 0.0, 0.0, 0.0), 0.041, LIM)


@SETTINGS
@given(move_states(), st.floats(-0.04, 0.04).filter(lambda v: abs(v) > 1e-4))
def test_the_jog_stops_at_the_latest_cycle_that_rests_inside_the_soft_limits(
    state: tuple[float, float, float, float], v1: float
) -> None:
    soft_min, soft_max, period = -0.12, 0.12, 1e-3
    try:
        jog = plan_jog(state, v1, LIM, soft_min, soft_max, period)
    except SoftLimitExcursion:  # only when stopping at once already leaves the limits
        assert not trajectory_inside(plan_stop(state, LIM), soft_min, soft_max)
        return
    assert jog.stop is not None and math.isfinite(jog.duration)
    n = round(jog.stop_at_s / period)
    assert n * period == pytest.approx(jog.stop_at_s, abs=1e-12)
    lo, hi = dense_range(jog, jog.duration)
    assert soft_min <= lo and hi <= soft_max
    assert soft_min <= jog.end_position <= soft_max
    # continuous at the stop's start
    free = JogReference(jog.transition)
    assert jog.stop.start == free.sample(jog.stop_at_s)
    # one cycle later would not rest inside (or its path would leave)
    later = (n + 1) * period
    stop = plan_stop(free.sample(later), LIM)
    lo_l, hi_l = trajectory_range(stop)
    lo_p, hi_p = dense_range(free, later, 2000)
    assert not (soft_min <= min(lo_l, lo_p) and max(hi_l, hi_p) <= soft_max)


@SETTINGS
@given(move_states(), st.floats(-0.05, 0.05))
def test_the_analytic_range_is_the_dense_one(
    state: tuple[float, float, float, float], v1: float
) -> None:
    traj = plan_velocity(state, max(-0.04, min(0.04, v1)), LIM)
    stop = plan_stop(traj.sample(0.6 * traj.duration), LIM)
    for path in (traj, stop):
        lo, hi = trajectory_range(path)
        d_lo, d_hi = dense_range(path, path.duration, 2000)
        assert lo <= d_lo + 1e-15 and hi >= d_hi - 1e-15  # never less than sampled
        # and the sampled one is as close as its spacing allows: a dt^2/8 at an extremum
        slack = LIM.amax * (path.duration / 2000) ** 2 / 8 + 1e-15
        assert lo >= d_lo - slack and hi <= d_hi + slack
        assert trajectory_inside(path, lo, hi)
        assert not trajectory_inside(path, lo + 1e-7, hi) or lo + 1e-7 > hi
