"""plan_stop: a snap-limited stop from a moving reference state to rest.

All hypothesis tests are derandomised, so the suite is deterministic.

Cost per call (pure Python 3.11, one core of the development machine), measured with
``python -m tests.test_stop``: median 22 µs, p99 50 µs, max ~0.23 ms over 4000 calls,
2000 states sampled from planned moves (the reference cart and random limits) and 2000
random states within the limits; the target is well under 300 µs. No test times anything.
"""

from __future__ import annotations

import math
import random
import time
from collections.abc import Sequence

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from dmcd.errors import PlanningError
from dmcd.trajectory import Limits, State, Trajectory, plan, plan_stop
from dmcd.trajectory.seed_profile import seed_times
from dmcd.trajectory.segments import advance
from tests.trajectory_checks import critical_taus, segment_extremes

REL = 1e-9
CART = Limits(vmax=0.04, amax=0.02, jmax=0.03, smax=0.1)  # dmcd.schema MoveConfig defaults
GRID = 2000

SETTINGS = settings(
    max_examples=500, derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)

log_ratio = st.floats(min_value=-1.5, max_value=1.5).map(lambda e: 10.0**e)  # three decades
unit = st.floats(min_value=0.0, max_value=1.0)
signed = st.floats(min_value=-1.0, max_value=1.0)


@st.composite
def limits(draw: st.DrawFn) -> Limits:
    """The reference cart's limits, or random positive ones around them."""
    if draw(st.booleans()):
        return CART
    return Limits(*(base * draw(log_ratio) for base in CART.as_tuple()))


@st.composite
def planned_states(draw: st.DrawFn) -> tuple[State, Limits]:
    """A state the daemon stops from: a rest-to-rest move sampled at a random time."""
    lim = draw(limits())
    distance = 10.0 ** draw(st.floats(min_value=-5.0, max_value=1.0))
    x0 = draw(st.floats(min_value=-1.0, max_value=1.0))
    x1 = x0 - distance if draw(st.booleans()) else x0 + distance
    move = plan(x0, x1, lim)
    return move.sample(draw(unit) * move.duration), lim


@st.composite
def box_states(draw: st.DrawFn, scale: float) -> tuple[State, Limits]:
    """Any state with |v|, |a|, |j| up to ``scale`` times the limits (feasible or not)."""
    lim = draw(limits())
    vmax, amax, jmax, _smax = lim.as_tuple()
    state = (
        draw(signed),
        scale * vmax * draw(signed),
        scale * amax * draw(signed),
        scale * jmax * draw(signed),
    )
    return state, lim


# -- independent references ------------------------------------------------------------


def run(v: float, a: float, j: float, s: float, dt: float) -> tuple[float, float, float]:
    return advance(0.0, v, a, j, s, dt)[1:]


def stage1(state: State, lim: Limits) -> list[tuple[float, float]]:
    """Stage 1, computed independently of the module: (a, j) to (0, 0) in minimum time.

    The jerk first back within jmax at full snap, then bang-bang about the switching curve
    sigma = a + j|j|/(2 smax) = 0 with a coast at the jerk bound, the switching instant
    found by bisection (the module uses closed forms).
    """
    _x, v, a, j = state
    smax, jmax = lim.smax, lim.jmax
    pieces: list[tuple[float, float]] = []
    if abs(j) > jmax:
        dt = (abs(j) - jmax) / smax
        pieces.append((-math.copysign(smax, j), dt))
        v, a, j = run(v, a, j, -math.copysign(smax, j), dt)
        j = math.copysign(jmax, j)
    sigma0 = a + j * abs(j) / (2.0 * smax)
    if sigma0 == 0.0 and j == 0.0:
        return pieces
    u = -1.0 if sigma0 > 0.0 or (sigma0 == 0.0 and j > 0.0) else 1.0
    t_ramp = max((u * jmax - j) / (u * smax), 0.0)

    def along(t: float) -> tuple[float, float, float]:
        if t <= t_ramp:
            return run(v, a, j, u * smax, t)
        w, b, _k = run(v, a, j, u * smax, t_ramp)
        return run(w, b, u * jmax, 0.0, t - t_ramp)

    def crossed(t: float) -> bool:
        _w, b, k = along(t)
        return u * (b + k * abs(k) / (2.0 * smax)) >= 0.0

    hi = math.sqrt(abs(a) / smax) + abs(j) / smax  # the natural time scale
    while not crossed(hi):
        hi *= 2.0
    lo = 0.0
    for _ in range(2000):  # to float resolution
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        lo, hi = (lo, mid) if crossed(mid) else (mid, hi)
    t_sw = hi
    pieces.append((u * smax, min(t_sw, t_ramp)))
    if t_sw > t_ramp:
        pieces.append((0.0, t_sw - t_ramp))
    _w, _b, j_sw = along(t_sw)
    pieces.append((-math.copysign(smax, j_sw), abs(j_sw) / smax))
    return pieces


def v_range(traj: Trajectory) -> tuple[float, float]:
    """Exact (min v, max v) of a trajectory: its start, every segment end, every a = 0."""
    lo = hi = traj.start[1]
    for seg in traj.segments:
        for tau in critical_taus(seg):
            if 0.0 <= tau <= seg.duration:
                v = seg.at(tau)[1]
                lo, hi = min(lo, v), max(hi, v)
    return lo, hi


def decel_time(speed: float, lim: Limits) -> float:
    """The time-optimal deceleration from a cruise at ``speed``: the planner's own phase."""
    if speed == 0.0:
        return 0.0
    return seed_times(math.inf, speed, lim.amax, lim.jmax, lim.smax).accel_time


# -- the checks ------------------------------------------------------------------------


def check_stop(traj: Trajectory, state: State, bounds: Sequence[float]) -> None:
    """Start at ``state``, continuous, at rest at the end, |v|, |a|, |j|, |s| within bounds."""
    vb, ab, jb, sb = bounds
    assert traj.profile == "stop"
    assert traj.start == state and traj.sample(0.0) == state
    assert math.isfinite(traj.duration) and traj.duration > 0.0
    first = traj.segments[0]
    assert (first.x0, first.v0, first.a0, first.j0) == state
    xscale = max(1.0, abs(state[0]), abs(traj.end[0]))
    t = 0.0
    for prev, nxt in zip(traj.segments, traj.segments[1:], strict=False):
        t += prev.duration
        assert nxt.t0 == t
        end = prev.end()
        assert abs(end[0] - nxt.x0) <= REL * xscale
        for got, want, bound in zip(end[1:], (nxt.v0, nxt.a0, nxt.j0), (vb, ab, jb), strict=True):
            assert abs(got - want) <= REL * bound
    for seg in traj.segments:
        assert seg.duration > 0.0
        assert all(math.isfinite(f) for f in (seg.t0, seg.snap, seg.x0, seg.v0, seg.a0, seg.j0))
    # at rest: the last polynomial lands there, and the held end is exactly zero
    x, v, a, j = traj.segments[-1].end()
    assert traj.end == (traj.end[0], 0.0, 0.0, 0.0)
    assert abs(x - traj.end[0]) <= REL * xscale
    assert abs(v) <= REL * vb and abs(a) <= REL * ab and abs(j) <= REL * jb
    assert traj.sample(traj.duration + 1.0) == traj.end
    # a fine grid plus every boundary, through the per-cycle sampler
    times = [traj.duration * k / GRID for k in range(GRID + 1)]
    times += [seg.t0 for seg in traj.segments]
    for t_s in times:
        _x, v, a, j = traj.sample(t_s)
        assert abs(v) <= vb * (1.0 + REL), (t_s, v, vb)
        assert abs(a) <= ab * (1.0 + REL), (t_s, a, ab)
        assert abs(j) <= jb * (1.0 + REL), (t_s, j, jb)
        assert abs(traj.sample_snap(t_s)) <= sb
    # and the exact extremes between the grid points
    peaks = segment_extremes(traj)
    for peak, bound in zip(peaks, bounds, strict=True):
        assert peak <= bound * (1.0 + REL)


def check_against_stage1(traj: Trajectory, state: State, lim: Limits) -> None:
    """The velocity hull and duration bound promised relative to stage 1."""
    pieces = stage1(state, lim)
    path = Trajectory.from_pieces("stage1", state, pieces)
    lo1, hi1 = v_range(path)
    _x, v1, _a, _j = path.end
    t1 = path.duration
    lo, hi = v_range(traj)
    a_ext = state[2] + state[3] * abs(state[3]) / (2.0 * lim.smax)
    vscale = abs(state[1]) + abs(v1) + max(abs(state[2]), abs(a_ext)) * t1
    # v between 0 and stage 1's velocities, to rounding of the velocities involved; at
    # least one denormal step (5e-324), which a relative tolerance of denormals underflows
    tol = max(REL * vscale, math.ulp(0.0))
    assert lo >= min(lo1, 0.0) - tol, (lo, lo1)
    assert hi <= max(hi1, 0.0) + tol, (hi, hi1)
    # duration: at most stage 1 and the time-optimal deceleration from its end velocity; a
    # rounding-level v1 (1e-13 of the scale) is no motion, so allow its deceleration time
    bound = t1 + decel_time(abs(v1), lim)
    allowance = decel_time(1e-12 * vscale, lim)
    assert traj.duration <= bound * (1.0 + REL) + allowance, (traj.duration, bound)


# -- properties ------------------------------------------------------------------------


TOUCHING = Limits(0.005, 0.02, 0.03, 0.1)  # the move to 5 mm touches vmax mid-way
TOUCHING_MOVE = plan(0.0, 0.005, TOUCHING)


def touching_state(fraction: float) -> State:
    return TOUCHING_MOVE.sample(fraction * TOUCHING_MOVE.duration)


@SETTINGS
@given(planned_states())
@example((touching_state(0.1475), TOUCHING))  # stage 1 alone would pass vmax by 1 %
@example((touching_state(0.4999), TOUCHING))  # just before the velocity peak
@example((plan(0.05, 0.1, CART).sample(2.0), CART))  # the seed's Figure 3 move
# 1e-45 s into a move (a clean clone's draw): the plateau root lies 88 decades below amax,
# where false position alone crept and ran out of steps, so the stop reversed by 0.1 %
@example(
    (
        (
            1.4575967371319661e-179,
            7.581152301590188e-135,
            2.95729275229758e-90,
            7.69063424211239e-46,
        ),
        Limits(vmax=0.04, amax=0.02, jmax=0.03, smax=0.1),
    )
)
def test_stop_from_a_planned_move_is_within_all_limits(case: tuple[State, Limits]) -> None:
    state, lim = case
    if state[1:] == (0.0, 0.0, 0.0):
        return  # at rest (the move's ends): covered by test_at_rest
    traj = plan_stop(state, lim)
    check_stop(traj, state, lim.as_tuple())
    check_against_stage1(traj, state, lim)
    # a stop never reverses the move
    lo, hi = v_range(traj)
    if state[1] >= 0.0:
        assert lo >= -REL * lim.vmax
    if state[1] <= 0.0:
        assert hi <= REL * lim.vmax


@SETTINGS
@given(box_states(scale=1.0))
def test_stop_from_any_state_within_the_limits(case: tuple[State, Limits]) -> None:
    """Also states no move reaches: |a| can then pass amax (a + j|j|/2s), v grow."""
    state, lim = case
    if state[1:] == (0.0, 0.0, 0.0):
        return
    traj = plan_stop(state, lim)
    check_stop(traj, state, promised_bounds(traj, state, lim))
    check_against_stage1(traj, state, lim)


@SETTINGS
@given(box_states(scale=3.0))
def test_stop_from_a_state_outside_the_limits(case: tuple[State, Limits]) -> None:
    """Beyond the limits: never beyond max(limit, |initial|) for j, a_ext for a."""
    state, lim = case
    if state[1:] == (0.0, 0.0, 0.0):
        return
    traj = plan_stop(state, lim)
    check_stop(traj, state, promised_bounds(traj, state, lim))
    check_against_stage1(traj, state, lim)


def promised_bounds(traj: Trajectory, state: State, lim: Limits) -> tuple[float, ...]:
    """The docstring's bounds: j, a as promised; v by the hull (checked separately)."""
    _x, _v0, a0, j0 = state
    a_ext = a0 + j0 * abs(j0) / (2.0 * lim.smax)
    lo, hi = v_range(traj)
    vb = max(lim.vmax, -lo, hi)
    return (vb, max(lim.amax, abs(a0), abs(a_ext)), max(lim.jmax, abs(j0)), lim.smax)


@SETTINGS
@given(st.one_of(planned_states(), box_states(scale=1.0), box_states(scale=3.0)))
def test_mirror_symmetry_is_exact(case: tuple[State, Limits]) -> None:
    state, lim = case
    x, v, a, j = state
    traj = plan_stop(state, lim)
    mirror = plan_stop((-x, -v, -a, -j), lim)
    assert len(traj.segments) == len(mirror.segments)
    for seg, neg in zip(traj.segments, mirror.segments, strict=True):
        assert (seg.t0, seg.duration) == (neg.t0, neg.duration)
        assert (seg.snap, seg.x0, seg.v0, seg.a0, seg.j0) == (
            -neg.snap + 0.0,
            -neg.x0,
            -neg.v0,
            -neg.a0,
            -neg.j0,
        )
    assert traj.end == tuple(-c + 0.0 for c in mirror.end)


@settings(max_examples=150, derandomize=True, deadline=None)
@given(limits(), st.floats(min_value=0.05, max_value=1.0), st.booleans())
def test_from_a_cruise_it_is_the_moves_deceleration(
    lim: Limits, fraction: float, negative: bool
) -> None:
    """From (x, ±v, 0, 0): the deceleration phase of a move cruising at v, piece by piece."""
    speed = fraction * lim.vmax
    sign = -1.0 if negative else 1.0
    slow = Limits(speed, lim.amax, lim.jmax, lim.smax)
    times = seed_times(math.inf, speed, lim.amax, lim.jmax, lim.smax)
    length = 4.0 * speed * times.accel_time  # long enough for a cruise
    move = plan(0.0, sign * length, slow)
    # the cruise: the longest zero-snap segment at (almost) zero acceleration and jerk
    cruise = max(
        (
            k
            for k, s in enumerate(move.segments)
            if s.snap == 0.0 and abs(s.a0) <= 1e-12 * lim.amax and abs(s.j0) <= 1e-12 * lim.jmax
        ),
        key=lambda k: move.segments[k].duration,
    )
    decel = move.segments[cruise + 1 :]
    x_c = decel[0].x0
    traj = plan_stop((x_c, sign * speed, 0.0, 0.0), lim)
    check_stop(traj, (x_c, sign * speed, 0.0, 0.0), lim.as_tuple())
    assert len(traj.segments) == len(decel)
    for ours, theirs in zip(traj.segments, decel, strict=True):
        assert ours.snap == theirs.snap
        assert ours.duration == pytest.approx(theirs.duration, rel=REL, abs=REL * 1e-3)
    assert traj.duration == pytest.approx(move.duration - decel[0].t0, rel=REL)
    assert traj.duration == pytest.approx(times.accel_time, rel=1e-12)
    distance = traj.end[0] - x_c
    assert distance == pytest.approx(sign * length - x_c, rel=REL)
    assert distance == pytest.approx(sign * 0.5 * speed * times.accel_time, rel=1e-12)


def test_reference_cart_cruise_stop() -> None:
    """The cart at full speed: the Figure 3 limits' deceleration, 3.19 s over 6.38 cm."""
    times = seed_times(math.inf, CART.vmax, CART.amax, CART.jmax, CART.smax)
    traj = plan_stop((0.1, CART.vmax, 0.0, 0.0), CART)
    check_stop(traj, (0.1, CART.vmax, 0.0, 0.0), CART.as_tuple())
    assert traj.duration == pytest.approx(times.accel_time, rel=1e-12)
    assert traj.end[0] - 0.1 == pytest.approx(0.5 * CART.vmax * times.accel_time, rel=1e-12)


def test_stage_1_alone_would_overshoot_vmax() -> None:
    """Why the stop brakes through a = 0: from this move's first jerk ramp, bringing (a, j)
    to (0, 0) first (the two-stage stop) passes vmax by 1 %; the stop stays 1 % below."""
    lim = TOUCHING
    state = touching_state(0.1475)
    _lo1, hi1 = v_range(Trajectory.from_pieces("stage1", state, stage1(state, lim)))
    assert hi1 > 1.01 * lim.vmax
    traj = plan_stop(state, lim)
    check_stop(traj, state, lim.as_tuple())
    assert v_range(traj)[1] < 0.99 * lim.vmax


@pytest.mark.parametrize("x", [0.0, -3.5, 1e6])
def test_at_rest(x: float) -> None:
    traj = plan_stop((x, 0.0, 0.0, 0.0), CART)
    assert traj.segments == ()
    assert traj.duration == 0.0
    assert traj.start == traj.end == (x, 0.0, 0.0, 0.0)
    assert traj.sample(1.0) == (x, 0.0, 0.0, 0.0)


@pytest.mark.parametrize(
    "state",
    [
        (0.0, 1e-300, 0.0, 0.0),
        (0.0, -5e-324, 0.0, 0.0),
        (0.0, 0.0, 1e-300, 0.0),
        (0.0, 0.0, 0.0, -5e-324),
        (0.0, 5e-324, 5e-324, -5e-324),
        (0.0, -1e-320, 3e-320, 1e-319),
        (0.0, 1e-12, -1e-12, 1e-12),
        (0.0, 0.04, 1e-300, -1e-300),  # a cruise with a rounding-level rest
        (0.0, 1e-15, 0.02, 0.0),  # almost no speed, full acceleration
        (0.0, 0.04, 0.0, 0.03),  # full speed, jerk still rising
        (0.0, 0.04, 0.02, 0.0),
        (0.0, -0.04, 0.02, -0.03),
        (2.0, 0.0, 0.0, 0.3),  # jerk ten times the bound
    ],
)
def test_degenerate_and_tiny_states(state: State) -> None:
    traj = plan_stop(state, CART)
    check_stop(traj, state, promised_bounds(traj, state, CART))
    check_against_stage1(traj, state, CART)
    assert all(seg.duration > 0.0 and math.isfinite(seg.duration) for seg in traj.segments)


def test_motion_below_float_resolution_is_held() -> None:
    """a = 5e-324 moves nothing in any representable time: the state itself is returned."""
    state = (1.0, 0.0, 5e-324, 0.0)
    traj = plan_stop(state, CART)
    assert traj.segments == ()
    assert traj.start == traj.end == state


@pytest.mark.parametrize("index", range(4))
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_state_is_refused_by_name(index: int, bad: float) -> None:
    state = [0.01, 0.02, 0.01, 0.01]
    state[index] = bad
    with pytest.raises(PlanningError, match=f"state\\.{'xvaj'[index]} must be finite"):
        plan_stop((state[0], state[1], state[2], state[3]), CART)


def test_bad_state_and_limits_are_refused() -> None:
    with pytest.raises(PlanningError, match=r"state\.v must be a real number"):
        plan_stop((0.0, "fast", 0.0, 0.0), CART)  # type: ignore[arg-type]
    with pytest.raises(PlanningError, match="state must be"):
        plan_stop((0.0, 1.0, 0.0), CART)  # type: ignore[arg-type]
    with pytest.raises(PlanningError, match="state must be"):
        plan_stop(1.0, CART)  # type: ignore[arg-type]
    with pytest.raises(PlanningError, match="limits must be a Limits"):
        plan_stop((0.0, 1.0, 0.0, 0.0), (1.0, 1.0, 1.0, 1.0))  # type: ignore[arg-type]


def test_numbers_beyond_float_range_are_refused() -> None:
    with pytest.raises(PlanningError, match="cannot plan a stop"):
        plan_stop((0.0, 1e300, 0.0, 0.0), Limits(1.0, 1e-300, 1.0, 1.0))


# -- cost (not a test: python -m tests.test_stop) --------------------------------------


def _bench(count: int = 2000, seed: int = 1) -> None:
    """Median and p99 time per call over planned-move states and random in-limit states."""
    rng = random.Random(seed)
    cases: list[tuple[State, Limits]] = []
    for k in range(count):
        lim = (
            CART
            if k % 4 == 0
            else Limits(*(b * 10.0 ** rng.uniform(-1.5, 1.5) for b in CART.as_tuple()))
        )
        move = plan(0.0, 10.0 ** rng.uniform(-5.0, 1.0), lim)
        cases.append((move.sample(rng.uniform(0.0, move.duration)), lim))
        v, a, j = (rng.uniform(-1.0, 1.0) * b for b in lim.as_tuple()[:3])
        cases.append(((0.0, v, a, j), lim))
    took = []
    for state, lim in cases:
        t0 = time.perf_counter()
        plan_stop(state, lim)
        took.append(time.perf_counter() - t0)
    took.sort()
    n = len(took)
    print(
        f"{n} calls: median {took[n // 2] * 1e6:.1f} µs, p99 {took[int(0.99 * n)] * 1e6:.1f} "
        f"µs, max {took[-1] * 1e6:.1f} µs"
    )


if __name__ == "__main__":
    _bench()
