"""Plan a rest-to-rest move: validate, pick a profile, build the trajectory, check it."""

from __future__ import annotations

import math

from dmcd.errors import PlanningError
from dmcd.trajectory.limits import Limits, check_finite
from dmcd.trajectory.optimal import optimal_pieces
from dmcd.trajectory.seed_profile import seed_pieces, seed_times
from dmcd.trajectory.segments import Trajectory

PROFILES = ("optimal", "seed")
END_TOLERANCE = 1e-9
"""Relative accuracy promised at t_f: position to max(1, |x1|), v, a, j to their bounds."""


def plan(x0: float, x1: float, limits: Limits, profile: str = "optimal") -> Trajectory:
    """The move from rest at ``x0`` (m) to rest at ``x1`` (m) within ``limits``.

    Raises PlanningError (a ValueError) naming the field for bad input, and when the
    numbers leave the range where a float plan is exact (e.g. limits of 1e-300).
    """
    x0 = check_finite("x0", x0)
    x1 = check_finite("x1", x1)
    if not isinstance(limits, Limits):
        raise PlanningError(f"limits must be a Limits, got {type(limits).__name__}")
    if profile not in PROFILES:
        raise PlanningError(f"profile must be one of {', '.join(PROFILES)}, got {profile!r}")
    distance = x1 - x0
    if not math.isfinite(distance):
        raise PlanningError(f"x1 - x0 must be finite, got x0={x0!r}, x1={x1!r}")
    v, a, j, s = limits.as_tuple()
    try:
        if profile == "optimal":
            pieces = optimal_pieces(distance, v, a, j, s)
        else:
            sign = 1.0 if distance >= 0.0 else -1.0
            pieces = seed_pieces(seed_times(distance, v, a, j, s), s, sign)
        traj = Trajectory.from_pieces(profile, (x0, 0.0, 0.0, 0.0), pieces, end=(x1, 0.0, 0.0, 0.0))
    except (OverflowError, ZeroDivisionError, ValueError) as exc:
        raise _out_of_range(x0, x1, limits, str(exc)) from exc
    _check_end(traj, x0, x1, limits)
    return traj


def _out_of_range(x0: float, x1: float, limits: Limits, why: str) -> PlanningError:
    return PlanningError(
        f"cannot plan {x0!r} -> {x1!r} m within {limits}: the move's numbers leave the "
        f"range of exact float arithmetic ({why}); rescale the limits or the distance"
    )


def _check_end(traj: Trajectory, x0: float, x1: float, limits: Limits) -> None:
    """Refuse a plan whose polynomials do not land on the target at rest (no jump at t_f)."""
    if not traj.segments:
        if x0 != x1:
            raise _out_of_range(x0, x1, limits, "no segments for a non-zero distance")
        return
    if not math.isfinite(traj.duration):
        raise _out_of_range(x0, x1, limits, f"duration {traj.duration!r}")
    x, v, a, j = traj.segments[-1].end()
    ok = abs(x - x1) <= END_TOLERANCE * max(1.0, abs(x1))
    ok = ok and abs(v) <= END_TOLERANCE * limits.vmax
    ok = ok and abs(a) <= END_TOLERANCE * limits.amax
    ok = ok and abs(j) <= END_TOLERANCE * limits.jmax
    if not ok:
        raise _out_of_range(x0, x1, limits, f"end state {(x, v, a, j)!r}")
