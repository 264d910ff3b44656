"""Plan a rest-to-rest move: validate, pick a profile, build the trajectory."""

from __future__ import annotations

from dmcd.errors import PlanningError
from dmcd.trajectory.limits import Limits, check_finite
from dmcd.trajectory.optimal import optimal_pieces
from dmcd.trajectory.seed_profile import seed_pieces, seed_times
from dmcd.trajectory.segments import Trajectory

PROFILES = ("optimal", "seed")


def plan(x0: float, x1: float, limits: Limits, profile: str = "optimal") -> Trajectory:
    """The move from rest at ``x0`` (m) to rest at ``x1`` (m) within ``limits``."""
    x0 = check_finite("x0", x0)
    x1 = check_finite("x1", x1)
    if not isinstance(limits, Limits):
        raise PlanningError(f"limits must be a Limits, got {type(limits).__name__}")
    distance = x1 - x0
    v, a, j, s = limits.as_tuple()
    if profile == "optimal":
        pieces = optimal_pieces(distance, v, a, j, s)
    elif profile == "seed":
        sign = 1.0 if distance >= 0.0 else -1.0
        pieces = seed_pieces(seed_times(distance, v, a, j, s), s, sign)
    else:
        raise PlanningError(f"profile must be one of {', '.join(PROFILES)}, got {profile!r}")
    return Trajectory.from_pieces(profile, (x0, 0.0, 0.0, 0.0), pieces, end=(x1, 0.0, 0.0, 0.0))
