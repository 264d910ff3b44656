"""Planning from a moving state: (x0, v0, a0, j0) to rest at x1 within the four bounds.

INTERIM implementation (the API is final, the profile is not): the planned stop from
the state, then the time-optimal rest-to-rest move to the target. Feasible and
continuous, but not time-optimal; it is replaced by the time-optimal planner.
"""

from __future__ import annotations

from dmcd.errors import PlanningError
from dmcd.trajectory.limits import Limits, check_finite
from dmcd.trajectory.planner import plan
from dmcd.trajectory.segments import State, Trajectory
from dmcd.trajectory.stop import plan_stop

PROFILE = "optimal"


def plan_from_state(state: State, x1: float, limits: Limits) -> Trajectory:
    """The move from ``state = (x, v, a, j)`` (m, m/s, m/s², m/s³) to rest at ``x1`` (m).

    Starts exactly at ``state``; x, v, a and j are continuous; holds ``(x1, 0, 0, 0)`` at
    and after its end. Raises PlanningError naming the field for bad input.
    """
    x1 = check_finite("x1", x1)
    stop = plan_stop(state, limits)
    move = plan(stop.end[0], x1, limits)
    pieces = [(s.snap, s.duration) for s in stop.segments + move.segments]
    if not pieces:
        return Trajectory(PROFILE, (), stop.start, (x1, 0.0, 0.0, 0.0))
    traj = Trajectory.from_pieces(PROFILE, stop.start, pieces, end=(x1, 0.0, 0.0, 0.0))
    if not traj.duration > 0.0:
        raise PlanningError(f"cannot plan from {state!r} to {x1!r}")
    return traj


__all__ = ["PROFILE", "plan_from_state"]
