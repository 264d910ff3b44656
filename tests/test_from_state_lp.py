"""`plan_from_state` against the LP bound from an initial state (HiGHS), on seeded cases.

Each case is a rest-to-rest move ``plan(xa, xb, limits)``, the reference state at a time
on it, and a new target of one kind:

* ``reverse``: behind the old start;
* ``extend``: beyond the old target;
* ``shorten``: between the state and the old target;
* ``overshoot``: just ahead of the state, mostly short of where it could stop, so the
  plan must pass the target and come back;
* ``far``: far away either way, so the new move cruises at vmax.

The plan must be within 0.5 % of the LP bound and never slower than finishing the old move
and then going to the new target.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

import pytest

from dmcd.trajectory import Limits, State, plan, plan_from_state
from tests.lp_oracle import finish_then_go, lp_min_time, lp_min_time_from
from tests.trajectory_checks import REL, segment_extremes

MARGIN = 0.005  # the target: within 0.5 % of the LP bound
FLOOR = 0.01  # the LP checks bounds at grid points only: an exact move may beat it by a hair
GRID = 300  # LP steps: the grid's own effect on the bound is ~1e-4 (see the oracle tests)
SLACK = 1e-9  # relative, for "never slower than finishing and then going"
KINDS = ("reverse", "extend", "shorten", "overshoot", "far")


@dataclass(frozen=True)
class Case:
    kind: str
    xa: float
    xb: float
    limits: tuple[float, float, float, float]
    t: float  # s after the old move's start at which the state is taken
    state: State
    x1: float
    baseline: float  # s: finish the old move, then go (tests/lp_oracle.finish_then_go)

    def label(self) -> str:
        return f"{self.kind}-{self.xb - self.xa:.3g}-{self.t:.3g}"


def _cruise_distance(lim: Limits) -> float:
    """A distance (m) beyond which a rest-to-rest move surely cruises at vmax."""
    v, a, j, s = lim.as_tuple()
    return 4.0 * max(v * v / a, v * math.sqrt(v / j), v * float((v / s) ** (1.0 / 3.0)))


def _make_case(rng: random.Random, kind: str) -> Case:
    # limits over four decades; their time scales v/a, a/j, j/s within about two decades of
    # each other, so that a grid of GRID steps resolves every phase (see the oracle's notes)
    vmax = 10.0 ** rng.uniform(-2.5, 0.5)
    amax = vmax / 10.0 ** rng.uniform(-1.0, 1.0)
    jmax = amax / 10.0 ** rng.uniform(-1.0, 1.0)
    smax = jmax / 10.0 ** rng.uniform(-1.0, 1.0)
    limits = (vmax, amax, jmax, smax)
    lim = Limits(*limits)
    xa = rng.uniform(-0.5, 0.5)
    # old moves from short (snap-limited) to long (cruising at vmax)
    length = _cruise_distance(lim) * 10.0 ** rng.uniform(-2.5, 0.5)
    xb = xa + rng.choice((-1.0, 1.0)) * length
    old = plan(xa, xb, lim)
    frac = rng.uniform(0.05, 0.6) if kind == "overshoot" else rng.uniform(0.05, 0.95)
    t = frac * old.duration
    state = old.sample(t)
    x = state[0]
    sense = 1.0 if xb >= xa else -1.0
    if kind == "reverse":
        x1 = xa - sense * length * rng.uniform(0.05, 1.5)
    elif kind == "extend":
        x1 = xb + sense * length * rng.uniform(0.05, 1.5)
    elif kind == "shorten":
        x1 = x + (xb - x) * rng.uniform(0.3, 0.95)
    elif kind == "overshoot":
        x1 = x + (xb - x) * rng.uniform(0.0, 0.3)
    else:
        x1 = x + rng.choice((-1.0, 1.0)) * _cruise_distance(lim) * rng.uniform(1.0, 5.0)
    return Case(kind, xa, xb, limits, t, state, x1, finish_then_go(old, t, x1, lim))


def make_cases(per_kind: int = 7, seed: int = 20261231) -> list[Case]:
    """``per_kind`` cases of each kind, interleaved; deterministic for a given seed."""
    rng = random.Random(seed)
    return [_make_case(rng, kind) for _ in range(per_kind) for kind in KINDS]


CASES = make_cases()


def lp_bound(case: Case, n: int = GRID) -> float:
    """The LP bound (s) of a case; the baseline is a feasible duration to start above."""
    return float(
        lp_min_time_from(case.state, case.x1, case.limits, t_hi=case.baseline, n=n).duration
    )


def test_cases_cover_every_kind_with_a_moving_state() -> None:
    assert len(CASES) >= 30
    for kind in KINDS:
        assert sum(c.kind == kind for c in CASES) >= 6
    for c in CASES:
        assert c.state[1] != 0.0, c  # every state is moving


def test_oracle_from_rest_matches_the_rest_to_rest_oracle() -> None:
    # the sparse from-state LP at rest is the dense rest-to-rest LP (same grid, same bounds)
    limits = (0.04, 0.02, 0.03, 0.1)  # the seed's Figure 3, in m
    dense = lp_min_time(0.05, limits, t_hi=4.4, n=200, dense=True).duration
    sparse = lp_min_time_from((0.05, 0.0, 0.0, 0.0), 0.1, limits, t_hi=4.4, n=200).duration
    assert sparse == pytest.approx(dense, rel=4e-5)
    # and the rest-to-rest oracle's own sparse form (tests/test_optimal_lp.py uses it) is
    # the same LP as the dense one: the same bound up to the solvers' rounding
    rest = lp_min_time(0.05, limits, t_hi=4.4, n=200).duration
    assert rest == pytest.approx(dense, rel=1e-9)
    assert sparse == pytest.approx(4.1987, rel=2e-4)  # the LP's t_f for Figure 3


def test_oracle_on_its_own_move_is_the_rest_of_the_move() -> None:
    # a time-optimal move's remainder is time-optimal from its state (Bellman): the LP from
    # a state on `optimal` to the same target must agree with the time left. Early on the
    # move only: late on it this target is ill-conditioned for the LP (tests/lp_oracle.py)
    lim = Limits(0.04, 0.02, 0.03, 0.1)
    old = plan(0.0, 0.05, lim)
    for frac in (0.1, 0.2):
        t = frac * old.duration
        rest = old.duration - t
        bound = lp_min_time_from(old.sample(t), 0.05, lim.as_tuple(), t_hi=rest, n=GRID)
        assert bound.duration == pytest.approx(rest, rel=1e-4)


@pytest.mark.parametrize("case", CASES, ids=Case.label)
def test_plan_from_state_is_within_half_a_percent_of_lp(case: Case) -> None:
    lim = Limits(*case.limits)
    traj = plan_from_state(case.state, case.x1, lim)
    # the plan starts exactly at the state and ends at rest on the target
    assert traj.start == case.state
    if traj.segments:
        first = traj.segments[0]
        assert (first.x0, first.v0, first.a0, first.j0) == case.state
        x, v, a, j = traj.segments[-1].end()
        assert abs(x - case.x1) <= REL * max(1.0, abs(case.x1)), (x, case.x1)
        for value, bound in zip((v, a, j), case.limits[:3], strict=True):
            assert abs(value) <= REL * bound, ((v, a, j), case.limits)
    # a state on a planned move gets a plan within the bounds
    for name, peak, bound in zip("vajs", segment_extremes(traj), case.limits, strict=True):
        assert peak <= bound * (1.0 + REL), f"|{name}| peak {peak!r} > bound {bound!r}"
    ours = traj.duration
    assert ours <= case.baseline * (1.0 + SLACK), (ours, case.baseline)
    bound = lp_bound(case)
    assert ours <= bound * (1.0 + MARGIN), (ours, bound, ours / bound)
    assert ours >= bound * (1.0 - FLOOR), (ours, bound, ours / bound)


def test_a_free_root_the_earlier_root_search_missed() -> None:
    """A state (10,000-state set of tests/test_from_state.py, seed 12, #2384) where the
    free family's root search of an earlier version returned a plan 22 % slower than the LP."""
    state = (
        0.014328909889898598,
        0.00025172310110755237,
        -0.001724743297899821,
        0.006405209045382065,
    )
    x1 = 0.014354796608351561
    lim = Limits(
        vmax=0.020168541373402762,
        amax=0.03430063725563572,
        jmax=0.006405209045382065,
        smax=0.023689681337329512,
    )
    traj = plan_from_state(state, x1, lim)
    for name, peak, bound in zip("vajs", segment_extremes(traj), lim.as_tuple(), strict=True):
        assert peak <= bound * (1.0 + REL), f"|{name}| peak {peak!r} > bound {bound!r}"
    t_hi = 2.0 * traj.duration  # a feasible horizon for the LP to start above
    bound_s = float(lp_min_time_from(state, x1, lim.as_tuple(), t_hi=t_hi, n=GRID).duration)
    assert traj.duration <= bound_s * (1.0 + MARGIN), (traj.duration, bound_s)
    assert traj.duration >= bound_s * (1.0 - FLOOR), (traj.duration, bound_s)
