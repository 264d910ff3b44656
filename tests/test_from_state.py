"""plan_from_state: the time-optimal move from any state to rest at a target.

All hypothesis tests are derandomised (the suite is deterministic); their max_examples sum
to 2800. Limits span six decades (1e-3..1e3 times the reference cart's). States are taken
on planned moves, on planned stops, on plans of plan_from_state itself, and beyond the
bounds (a move at higher limits, planned from with lower ones).

Cost per plan (pure Python) is measured with ``python -m tests.test_from_state``; no test
times anything.
"""

from __future__ import annotations

import math
import random
import sys
import time

from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

import dmcd.trajectory.from_state as from_state
from dmcd.errors import PlanningError
from dmcd.trajectory import Limits, State, Trajectory, plan, plan_from_state, plan_stop
from tests.test_stop import stage1, v_range
from tests.trajectory_checks import segment_extremes

REL = 1e-9
CART = Limits(vmax=0.04, amax=0.02, jmax=0.03, smax=0.1)  # dmcd.schema MoveConfig defaults
GRID = 400
SLACK = 1e-9  # relative: the same durations summed in another order (tests/test_from_state_lp)


def _settings(n: int) -> settings:
    return settings(
        max_examples=n,
        derandomize=True,
        database=None,  # derandomize alone still replays the local example database
        deadline=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
    )


unit = st.floats(min_value=0.0, max_value=1.0)


@st.composite
def limits(draw: st.DrawFn) -> Limits:
    """The cart's limits, or a common scale over six decades times a decade each way."""
    if draw(st.integers(0, 5)) == 0:
        return CART
    scale = 10.0 ** draw(st.floats(min_value=-3.0, max_value=3.0))
    return Limits(
        *(
            b * scale * 10.0 ** draw(st.floats(min_value=-1.0, max_value=1.0))
            for b in CART.as_tuple()
        )
    )


def _length(draw: st.DrawFn, lim: Limits) -> float:
    """A distance from far below to far above the move's natural length vmax²/amax."""
    exponent: float = draw(st.floats(min_value=-4.0, max_value=1.5))
    return float(10.0**exponent) * lim.vmax**2 / lim.amax


@st.composite
def targets(draw: st.DrawFn, x: float, lim: Limits) -> float:
    return x + math.copysign(_length(draw, lim), draw(st.floats(-1.0, 1.0)))


@st.composite
def move_states(draw: st.DrawFn) -> tuple[State, float, Limits]:
    """A state on a planned move (rest-to-rest, a stop from it, or a plan from a state)."""
    lim = draw(limits())
    x0 = draw(st.floats(min_value=-1.0, max_value=1.0))
    move = plan(x0, draw(targets(x0, lim)), lim)
    state = move.sample(draw(unit) * move.duration)
    kind = draw(st.integers(0, 2))
    if kind == 1:
        stop = plan_stop(state, lim)
        state = stop.sample(draw(unit) * stop.duration)
    elif kind == 2:
        again = plan_from_state(state, draw(targets(state[0], lim)), lim)
        state = again.sample(draw(unit) * again.duration)
    return state, draw(targets(state[0], lim)), lim


@st.composite
def lowered_states(draw: st.DrawFn) -> tuple[State, float, Limits]:
    """A state of a move at higher limits: beyond the lowered limits in some derivative."""
    lim = draw(limits())
    high = Limits(*(b * 10.0 ** draw(st.floats(0.0, 1.0)) for b in lim.as_tuple()))
    x0 = draw(st.floats(min_value=-1.0, max_value=1.0))
    move = plan(x0, draw(targets(x0, high)), high)
    state = move.sample(draw(unit) * move.duration)
    return state, draw(targets(state[0], lim)), lim


# -- checks -------------------------------------------------------------------------------


def stage1_peak_v(state: State, lim: Limits) -> float:
    """Peak |v| of stage 1, (a, j) to (0, 0) in minimum time (test_stop's own reference)."""
    path = Trajectory.from_pieces("stage1", state, stage1(state, lim))
    lo, hi = v_range(path)
    return max(-lo, hi)


def promised(state: State, lim: Limits) -> tuple[float, float, float, float]:
    """The docstring's bounds: the limits, widened only by a state beyond them."""
    _x, _v0, a0, j0 = state
    a_ext = a0 + j0 * abs(j0) / (2.0 * lim.smax)
    return (
        lim.vmax,
        max(lim.amax, abs(a0), abs(a_ext)),
        max(lim.jmax, abs(j0)),
        lim.smax,
    )


def check_plan(traj: Trajectory, state: State, x1: float, bounds: tuple[float, ...]) -> None:
    """Starts at the state, continuous, ends at rest on x1, within ``bounds`` everywhere."""
    vb, ab, jb, sb = bounds
    assert traj.start == state and traj.sample(0.0) == state
    assert traj.end == (x1, 0.0, 0.0, 0.0)
    assert math.isfinite(traj.duration) and traj.duration > 0.0
    first = traj.segments[0]
    assert (first.x0, first.v0, first.a0, first.j0) == state
    xscale = max(1.0, abs(state[0]), abs(x1))
    t = 0.0
    for prev, nxt in zip(traj.segments, traj.segments[1:], strict=False):
        t += prev.duration
        assert nxt.t0 == t
        end = prev.end()
        assert abs(end[0] - nxt.x0) <= REL * xscale
        for got, want, bound in zip(end[1:], (nxt.v0, nxt.a0, nxt.j0), (vb, ab, jb), strict=True):
            assert abs(got - want) <= REL * bound, (got, want)
    for seg in traj.segments:
        assert seg.duration > 0.0
        assert all(math.isfinite(f) for f in (seg.t0, seg.snap, seg.x0, seg.v0, seg.a0, seg.j0))
    # the last polynomial lands on the target at rest, as `plan` promises
    x, v, a, j = traj.segments[-1].end()
    assert abs(x - x1) <= REL * max(1.0, abs(x1)), (x, x1)
    assert abs(v) <= REL * vb and abs(a) <= REL * ab and abs(j) <= REL * jb, (v, a, j)
    assert traj.sample(traj.duration + 1.0) == (x1, 0.0, 0.0, 0.0)
    for k in range(GRID + 1):
        t_s = traj.duration * k / GRID
        _x, v, a, j = traj.sample(t_s)
        assert abs(v) <= vb * (1.0 + REL), (t_s, v, vb)
        assert abs(a) <= ab * (1.0 + REL), (t_s, a, ab)
        assert abs(j) <= jb * (1.0 + REL), (t_s, j, jb)
        assert abs(traj.sample_snap(t_s)) <= sb
    for peak, bound in zip(segment_extremes(traj), bounds, strict=True):
        assert peak <= bound * (1.0 + REL), (peak, bound)


def stop_then_go(state: State, x1: float, lim: Limits) -> float:
    stop = plan_stop(state, lim)
    return stop.duration + plan(stop.end[0], x1, lim).duration


# -- properties ---------------------------------------------------------------------------


TOUCHING = Limits(0.005, 0.02, 0.03, 0.1)  # the move to 5 mm touches vmax mid-way
TOUCHING_MOVE = plan(0.0, 0.005, TOUCHING)


@_settings(1000)
@given(move_states())
@example(((0.0, 0.0, 0.0, 0.0), 0.05, CART))
@example((TOUCHING_MOVE.sample(0.4999 * TOUCHING_MOVE.duration), 0.006, TOUCHING))
@example((TOUCHING_MOVE.sample(0.3 * TOUCHING_MOVE.duration), -0.002, TOUCHING))
@example((plan(0.05, 0.1, CART).sample(2.0), 0.2, CART))  # the seed's Figure 3 move
@example((plan(0.05, 0.1, CART).sample(2.0), 0.0, CART))
# three states the LP showed needed a family beyond free + cruise: a notch in the jerk (a
# fall on the jerk bound, target a little beyond the stop), a reversal from a cruise into
# vmax (touching), and a root of the free family on the far side of a_ext
@example(
    (
        (0.04611158446251744, 0.02500908111480974, 0.0027698863720648503, -0.004622111611082342),
        0.12924948149276067,
        Limits(0.0803981280136955, 0.0755921500292167, 0.004622111611082342, 0.011394491612289418),
    )
)
@example(((0.13227057221687227, 0.04, 8.673617379884035e-19, 0.0), 0.07641218904192189, CART))
@example(
    (
        (0.0024439262298569684, 0.002352215065778977, -0.006806018005100007, -0.006920998443971663),
        0.00271699844740525,
        CART,
    )
)
# motion below float resolution (a denormal a, j): found by hypothesis; the families'
# closed forms underflowed (ZeroDivisionError in seed_times)
@example(
    (
        (0.0, 0.0, 1.0320751719793744e-215, 4.543292136720628e-107),
        80.00000000000001,
        Limits(vmax=12.649110640673518, amax=2.0, jmax=3.0, smax=100.0),
    )
)
# found by hypothesis (with the example database on): the cruise family's velocity move
# to vmax overshot it by 4e-4 relative from this state of a planned move; the stop, then
# the move, is within the limits and is taken before any plan within the wider bounds
@example(
    (
        (0.007271493223725832, 0.018876056366324938, 0.030377791585529224, 0.0037564443203398287),
        0.21113523306207357,
        Limits(vmax=0.04, amax=0.07848379516969071, jmax=0.03, smax=0.1),
    )
)
def test_from_a_state_of_a_planned_move_within_all_limits(
    case: tuple[State, float, Limits],
) -> None:
    state, x1, lim = case
    traj = plan_from_state(state, x1, lim)
    if state[1:] == (0.0, 0.0, 0.0) and state[0] == x1:
        assert traj.duration == 0.0 and traj.end == (x1, 0.0, 0.0, 0.0)
        return
    check_plan(traj, state, x1, lim.as_tuple())
    assert traj.duration <= stop_then_go(state, x1, lim) * (1.0 + SLACK)


@_settings(600)
@given(lowered_states())
def test_from_a_state_beyond_the_bounds_keeps_the_guarantees(
    case: tuple[State, float, Limits],
) -> None:
    state, x1, lim = case
    traj = plan_from_state(state, x1, lim)
    if state[1:] == (0.0, 0.0, 0.0) and state[0] == x1:
        return
    vb, ab, jb, sb = promised(state, lim)
    check_plan(traj, state, x1, (max(vb, stage1_peak_v(state, lim)), ab, jb, sb))
    assert traj.duration <= stop_then_go(state, x1, lim) * (1.0 + SLACK)


@_settings(300)
@given(move_states())
def test_from_rest_it_is_plan(case: tuple[State, float, Limits]) -> None:
    state, x1, lim = case
    rest = (state[0], 0.0, 0.0, 0.0)
    got = plan_from_state(rest, x1, lim)
    want = plan(state[0], x1, lim)
    assert got.segments == want.segments and got.end == want.end


@_settings(500)
@given(st.one_of(move_states(), lowered_states()))
def test_mirror_symmetry(case: tuple[State, float, Limits]) -> None:
    """The mirrored state and target give the mirrored plan (durations to rounding)."""
    state, x1, lim = case
    x, v, a, j = state
    traj = plan_from_state(state, x1, lim)
    mirror = plan_from_state((-x, -v, -a, -j), -x1, lim)
    assert math.isclose(traj.duration, mirror.duration, rel_tol=1e-9, abs_tol=1e-300)
    for k in range(9):
        t = traj.duration * k / 8.0
        got, neg = traj.sample(t), mirror.sample(t)
        for g, n, b in zip(got, neg, (max(1.0, abs(x1)), *lim.as_tuple()[:3]), strict=False):
            assert abs(g + n) <= 1e-7 * b, (t, got, neg)


@_settings(200)
@given(lowered_states())
def test_a_jerk_beyond_the_bound_comes_back_at_full_snap(case: tuple[State, float, Limits]) -> None:
    state, x1, lim = case
    j0 = state[3]
    if abs(j0) <= lim.jmax:
        return
    traj = plan_from_state(state, x1, lim)
    first = traj.segments[0]
    back = (abs(j0) - lim.jmax) / lim.smax  # the least time any snap-limited path needs
    assert first.snap == -math.copysign(lim.smax, j0)
    assert first.duration >= back * (1.0 - REL)
    for k in range(GRID + 1):
        t = back + (traj.duration - back) * k / GRID
        assert abs(traj.sample(t)[3]) <= lim.jmax * (1.0 + REL)


@_settings(200)
@given(move_states())
@example(((0.0, 5.5e-301, 5.2e-201, 3.2e-101), 0.05, CART))  # motion below float resolution
def test_the_fallback_is_a_plan_too(case: tuple[State, float, Limits]) -> None:
    """Stop-then-go, returned when no family verifies, keeps the same promises."""
    state, x1, lim = case
    if state[1:] == (0.0, 0.0, 0.0):
        return
    check_plan(from_state._stop_then_go(state, x1, lim), state, x1, lim.as_tuple())


BELOW_RESOLUTION = (
    (0.0, 0.0, 1.0320751719793744e-215, 4.543292136720628e-107),
    (0.0, 5e-324, 0.0, 0.0),
    (0.0, -1e-300, 0.0, 0.0),
    (0.0, 0.0, 5e-324, 0.0),
    (0.0, 0.0, 0.0, -5e-324),
    (0.0, 1e-150, 1e-215, 4.5e-107),
    (0.0, -5e-324, 1e-310, -1e-160),
    (0.0, 1e-30, -1e-200, 1e-300),
    (1.0, 1e-25, 1e-25, 1e-25),
)
SCALES = (CART, Limits(12.649110640673518, 2.0, 3.0, 100.0), Limits(1e-6, 1e-7, 1e-7, 1e-6))


def test_motion_below_float_resolution_plans_from_the_exact_state() -> None:
    """Denormal v, a or j: a plan from the exact state (the move from rest, to rounding)."""
    for state in BELOW_RESOLUTION:
        for lim in SCALES:
            stop = plan_stop(state, lim)  # the sibling: plan_stop's closed forms underflowed
            assert stop.start == state
            for x1 in (state[0] + 80.0, state[0] - 3e-3, state[0] + 1e-9):
                traj = plan_from_state(state, x1, lim)
                check_plan(traj, state, x1, lim.as_tuple())
                assert traj.duration <= stop_then_go(state, x1, lim) * (1.0 + SLACK)
            # the target at the state: at most a stop, which holds the state or ends at x1
            traj = plan_from_state(state, state[0], lim)
            assert traj.start == state and traj.end == (state[0], 0.0, 0.0, 0.0)


def test_bad_input_names_the_field() -> None:
    for state, x1, field in (
        ((0.0, math.nan, 0.0, 0.0), 1.0, "state.v"),
        ((0.0, 0.0, 0.0, math.inf), 1.0, "state.j"),
        ((0.0, 0.0, 0.0, 0.0), math.nan, "x1"),
    ):
        try:
            plan_from_state(state, x1, CART)
        except PlanningError as exc:
            assert field in str(exc)
        else:
            raise AssertionError(field)


def test_target_at_the_stopping_point_is_the_stop() -> None:
    state = plan(0.0, 0.1, CART).sample(2.0)
    stop = plan_stop(state, CART)
    traj = plan_from_state(state, stop.end[0], CART)
    assert math.isclose(traj.duration, stop.duration, rel_tol=1e-9)


# -- cost ---------------------------------------------------------------------------------


def _random_cases(count: int, seed: int) -> list[tuple[State, float, Limits]]:
    rng = random.Random(seed)
    out: list[tuple[State, float, Limits]] = []
    while len(out) < count:
        lim = Limits(*(b * 10.0 ** rng.uniform(-1.0, 1.0) for b in CART.as_tuple()))
        nat = lim.vmax**2 / lim.amax
        move = plan(0.0, math.copysign(nat * 10.0 ** rng.uniform(-3, 1), rng.uniform(-1, 1)), lim)
        state = move.sample(rng.uniform(0.0, 1.0) * move.duration)
        x1 = state[0] + math.copysign(nat * 10.0 ** rng.uniform(-3, 1), rng.uniform(-1, 1))
        out.append((state, x1, lim))
    return out


def _measure(count: int = 10_000, seed: int = 12) -> None:
    cases = _random_cases(count, seed)
    costs: list[float] = []
    for state, x1, lim in cases:
        t0 = time.perf_counter()
        plan_from_state(state, x1, lim)
        costs.append(time.perf_counter() - t0)
    costs.sort()
    print(
        f"plan_from_state over {count} random states on moves (seed {seed}): "
        f"p50 {costs[count // 2] * 1e6:.0f} µs, p99 {costs[int(count * 0.99)] * 1e6:.0f} µs, "
        f"max {costs[-1] * 1e6:.0f} µs ({sys.version.split()[0]})"
    )


if __name__ == "__main__":
    _measure()
