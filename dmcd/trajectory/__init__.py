"""Trajectory planning: time-optimal snap-limited moves and reference functions."""

from dmcd.trajectory.from_state import plan_from_state
from dmcd.trajectory.limits import Limits
from dmcd.trajectory.planner import PROFILES, plan
from dmcd.trajectory.reference import FUNCTIONS, SIGNALS, Reference, make_reference
from dmcd.trajectory.segments import Segment, State, Trajectory
from dmcd.trajectory.stop import plan_stop

__all__ = [
    "FUNCTIONS",
    "PROFILES",
    "SIGNALS",
    "Limits",
    "Reference",
    "Segment",
    "State",
    "Trajectory",
    "make_reference",
    "plan",
    "plan_from_state",
    "plan_stop",
]
