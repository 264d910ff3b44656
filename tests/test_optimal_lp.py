"""`optimal` against the bound of a linear program over piecewise-constant snap (HiGHS)."""

from __future__ import annotations

import random

import pytest

import dmcd.trajectory.optimal as optimal_mod
from dmcd.trajectory import Limits, plan
from tests.lp_oracle import lp_min_time
from tests.trajectory_checks import check_trajectory

MARGIN = 0.005  # the target: within 0.5 % of the LP bound


def _random_cases(count: int, seed: int) -> list[tuple[float, tuple[float, float, float, float]]]:
    rng = random.Random(seed)
    cases: list[tuple[float, tuple[float, float, float, float]]] = []
    for _ in range(count):
        length = 10.0 ** rng.uniform(-3.0, 0.0)
        vmax, amax, jmax, smax = (0.1 * 10.0 ** rng.uniform(-1.5, 1.5) for _ in range(4))
        cases.append((length, (vmax, amax, jmax, smax)))
    return cases


# Moves in which the velocity bound is touched at the midpoint without a cruise (the
# family with the extra ramp r3), found by search; the random draw rarely lands there.
TOUCHING = [
    (0.0050, (0.005, 0.02, 0.03, 0.1)),
    (0.0135, (0.01, 0.02, 0.03, 0.1)),
    (0.0365, (0.02, 0.02, 0.03, 0.1)),
    (0.0025, (0.003, 0.1, 0.1, 0.1)),
    (0.0500, (0.05, 1.0, 1.0, 1.0)),
    (0.1600, (0.1, 1.0, 0.3, 0.5)),
]
FIG3 = [(0.05, (0.04, 0.02, 0.03, 0.1))]
CASES = FIG3 + TOUCHING + _random_cases(30, seed=20261214)


def test_touching_cases_use_the_touching_family(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[float] = []
    real = optimal_mod._touching

    def spy(*args: object) -> object:
        calls.append(1.0)
        return real(*args)  # type: ignore[arg-type]

    monkeypatch.setattr(optimal_mod, "_touching", spy)
    for length, limits in TOUCHING:
        plan(0.0, length, Limits(*limits))
    assert len(calls) == len(TOUCHING)


@pytest.mark.parametrize(("length", "limits"), CASES)
def test_optimal_within_half_a_percent_of_lp(length: float, limits: tuple[float, ...]) -> None:
    lim = Limits(*limits)
    traj = plan(0.0, length, lim)
    check_trajectory(traj, 0.0, length, lim)
    ours = traj.duration
    seed = plan(0.0, length, lim, "seed").duration
    bound = lp_min_time(length, lim.as_tuple(), t_hi=seed * 1.02, n=300).duration
    assert ours <= bound * (1.0 + MARGIN), (ours, bound)
    # the LP's grid checks bounds only at its points, so it may be slightly faster than any
    # exact move, never by much: a much faster `ours` would mean a violated bound
    assert ours >= bound * (1.0 - MARGIN), (ours, bound)
    assert ours <= seed * (1.0 + 1e-12)
