"""Planner properties over a wide space of moves, the seed's Figure 3, and validation."""

from __future__ import annotations

import math

import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from dmcd.errors import PlanningError
from dmcd.trajectory import PROFILES, Limits, plan
from dmcd.trajectory.seed_profile import seed_times
from tests.trajectory_checks import check_trajectory

FIG3 = dict(vmax=0.04, amax=0.02, jmax=0.03, smax=0.1)

log_distance = st.floats(min_value=-6.0, max_value=1.0).map(lambda e: 10.0**e)
log_ratio = st.floats(min_value=-3.0, max_value=3.0).map(lambda e: 10.0**e)  # six decades


@settings(
    max_examples=400, derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
@given(
    x0=st.floats(min_value=-5.0, max_value=5.0),
    distance=log_distance,
    negative=st.booleans(),
    v=log_ratio,
    a=log_ratio,
    j=log_ratio,
    s=log_ratio,
    profile=st.sampled_from(PROFILES),
)
@example(x0=0.05, distance=0.05, negative=False, v=0.04, a=0.02, j=0.03, s=0.1, profile="optimal")
@example(x0=0.0, distance=1e-6, negative=True, v=1e3, a=1e-3, j=1e3, s=1e-3, profile="optimal")
def test_every_move_is_exact_bounded_and_continuous(
    x0: float,
    distance: float,
    negative: bool,
    v: float,
    a: float,
    j: float,
    s: float,
    profile: str,
) -> None:
    x1 = x0 - distance if negative else x0 + distance
    assume(x1 != x0)
    lim = Limits(v, a, j, s)
    traj = plan(x0, x1, lim, profile)
    check_trajectory(traj, x0, x1, lim)
    if profile == "optimal":
        seed = plan(x0, x1, lim, "seed")
        assert traj.duration <= seed.duration * (1.0 + 1e-12)


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.parametrize(
    ("x0", "x1", "limits"),
    [
        (0.3, 0.3, (1.0, 1.0, 1.0, 1.0)),  # zero distance
        (1.0, 1.0 + 1e-12, (0.04, 0.02, 0.03, 0.1)),  # tiny distance
        (0.0, 1e-9, (1.0, 1.0, 1.0, 1.0)),
        (0.0, 10.0, (1e9, 0.02, 0.03, 0.1)),  # one limit far larger than the rest
        (0.0, -10.0, (0.04, 1e9, 0.03, 0.1)),
        (0.0, 10.0, (0.04, 0.02, 1e9, 0.1)),
        (0.0, 0.05, (0.04, 0.02, 0.03, 1e9)),
        (0.0, 5.0, (1e-6, 1.0, 1.0, 1.0)),  # one limit far smaller
        (0.0, 5.0, (1.0, 1.0, 1.0, 1e-6)),
        (1e6, 1e6 + 3.0, (0.5, 0.5, 0.5, 0.5)),  # far from the origin
    ],
)
def test_degenerate_cases(x0: float, x1: float, limits: tuple[float, ...], profile: str) -> None:
    lim = Limits(*limits)
    traj = plan(x0, x1, lim, profile)
    check_trajectory(traj, x0, x1, lim)


def test_seed_reproduces_figure_3() -> None:
    times = seed_times(0.05, **FIG3)
    # the seed's own units are cm; the times are the same in SI
    assert times.t_d == pytest.approx(0.3, abs=1e-4)
    assert times.t_j == pytest.approx(0.3667, abs=1e-4)
    assert times.t_a == pytest.approx(0.2034, abs=1e-4)
    assert times.t_v == 0.0
    assert times.binding == ("jerk", "acceleration", "distance")
    traj = plan(0.05, 0.10, Limits(**FIG3), "seed")
    assert traj.duration == pytest.approx(4.2734, abs=1e-3)
    # 15 pieces, the empty cruise dropped
    assert len(traj.segments) == 14
    peak_acc = max(abs(traj.sample(t)[2]) for t in [k * 1e-3 for k in range(4274)])
    assert peak_acc == pytest.approx(0.02, rel=1e-6)


def test_optimal_beats_seed_on_figure_3() -> None:
    traj = plan(0.05, 0.10, Limits(**FIG3))
    assert traj.profile == "optimal"
    assert traj.duration <= 4.22
    assert traj.duration < plan(0.05, 0.10, Limits(**FIG3), "seed").duration


def test_short_moves_gain_about_seven_percent() -> None:
    lim = Limits(1.0, 1.0, 1.0, 1.0)
    opt = plan(0.0, 1e-4, lim).duration
    seed = plan(0.0, 1e-4, lim, "seed").duration
    # purely snap-limited: the nested profile is 2^(1/8)·... = 7.45 % slower (docs/model.md §3)
    assert seed / opt == pytest.approx(1.0745, abs=5e-4)


def test_cruise_moves_match_the_nested_profile() -> None:
    lim = Limits(**FIG3)
    opt = plan(0.0, 2.0, lim).duration
    seed = plan(0.0, 2.0, lim, "seed").duration
    assert opt == pytest.approx(seed, rel=1e-12)


@pytest.mark.parametrize("field", ["vmax", "amax", "jmax", "smax"])
@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf, -math.inf])
def test_limits_name_the_bad_field(field: str, bad: float) -> None:
    values = dict(FIG3)
    values[field] = bad
    with pytest.raises(PlanningError, match=field) as info:
        Limits(**values)
    assert isinstance(info.value, ValueError)


def test_limits_reject_non_numbers() -> None:
    with pytest.raises(PlanningError, match="jmax"):
        Limits(1.0, 1.0, "3", 1.0)  # type: ignore[arg-type]
    with pytest.raises(PlanningError, match="vmax"):
        Limits(True, 1.0, 1.0, 1.0)


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_plan_names_bad_positions(bad: float) -> None:
    with pytest.raises(PlanningError, match="x1"):
        plan(0.0, bad, Limits(**FIG3))
    with pytest.raises(PlanningError, match="x0"):
        plan(bad, 0.0, Limits(**FIG3))


def test_plan_rejects_unknown_profile() -> None:
    with pytest.raises(PlanningError, match="profile"):
        plan(0.0, 1.0, Limits(**FIG3), "fastest")


def test_sampling_is_plain_floats() -> None:
    traj = plan(0.05, 0.10, Limits(**FIG3))
    for t in (-1.0, 0.0, 0.5, 2.0, 4.0, 10.0):
        assert all(type(f) is float for f in traj.sample(t))
    assert type(traj.sample_snap(0.1)) is float
    assert traj.sample_snap(0.01) == 0.1
    assert traj.sample_snap(-0.1) == 0.0


def _touching_range(lim: Limits) -> tuple[float, float]:
    """Distances (m) whose optimum touches v̂ at the midpoint without a cruise."""
    from dmcd.trajectory.optimal import _Half

    half = _Half(*lim.as_tuple())
    p_v = half.solve(1, lim.vmax, 0.0)
    x_entry = half.end(p_v, 0.0)[0]
    x_exit = 0.5 * lim.vmax * seed_times(math.inf, *lim.as_tuple()).accel_time
    return 2.0 * x_entry, 2.0 * x_exit


@settings(max_examples=300, derandomize=True, deadline=None)
@given(
    v=log_ratio,
    a=log_ratio,
    j=log_ratio,
    s=log_ratio,
    w=st.floats(min_value=0.0, max_value=1.0),
    negative=st.booleans(),
)
def test_velocity_touching_moves(
    v: float, a: float, j: float, s: float, w: float, negative: bool
) -> None:
    """The rare family between no cruise and cruise, sampled on purpose."""
    lim = Limits(v, a, j, s)
    lo, hi = _touching_range(lim)
    assume(hi > lo)
    length = lo + w * (hi - lo)
    x1 = -length if negative else length
    traj = plan(0.0, x1, lim)
    check_trajectory(traj, 0.0, x1, lim)
    assert traj.duration <= plan(0.0, x1, lim, "seed").duration * (1.0 + 1e-12)
    peak_v = abs(traj.sample(0.5 * traj.duration)[1])  # at the midpoint
    assert peak_v == pytest.approx(v, rel=1e-9)  # it does touch v̂


huge_range = st.floats(min_value=-300.0, max_value=300.0).map(lambda e: 10.0**e)


@settings(max_examples=300, derandomize=True, deadline=None)
@given(
    x0=st.floats(min_value=-1e300, max_value=1e300),
    distance=huge_range,
    v=huge_range,
    a=huge_range,
    j=huge_range,
    s=huge_range,
    profile=st.sampled_from(PROFILES),
)
def test_any_finite_input_plans_exactly_or_raises_planning_error(
    x0: float, distance: float, v: float, a: float, j: float, s: float, profile: str
) -> None:
    """Far outside any cart: either an exact plan or the documented ValueError, never another."""
    lim = Limits(v, a, j, s)
    x1 = x0 + distance
    try:
        traj = plan(x0, x1, lim, profile)
    except PlanningError:
        return
    check_trajectory(traj, x0, x1, lim)
