"""Trajectory planning: time-optimal snap-limited moves and reference functions."""

from dmcd.trajectory.limits import Limits
from dmcd.trajectory.planner import PROFILES, plan
from dmcd.trajectory.segments import Segment, State, Trajectory

__all__ = ["PROFILES", "Limits", "Segment", "State", "Trajectory", "plan"]
