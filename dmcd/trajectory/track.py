"""Checks that make a reference function fit to be tracked by the cart (``track``).

A tracked reference must start where the cart holds, at rest, and keep within the move
limits and the soft position limits. :func:`plan_track` checks the start exactly and the
first :data:`CHECK_SPAN_S` seconds on :data:`CHECK_SAMPLES` samples (bounded work: it runs
in the cycle thread); :class:`TrackGuard` then checks every cycle's sample, because a
function can leave its limits later than any finite check looks.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from dmcd.errors import PlanningError
from dmcd.trajectory.limits import Limits
from dmcd.trajectory.reference import Reference, make_reference

START_POSITION_TOLERANCE_M = 1e-6
START_VELOCITY_TOLERANCE_M_S = 1e-6
LIMIT_SLACK = 1e-9
"""Relative slack on vmax and amax, for a function that touches its bound exactly."""
CHECK_SAMPLES = 512
CHECK_SPAN_S = 60.0


@dataclass(frozen=True, slots=True)
class TrackPlan:
    """A checked reference (sampled from its own t = 0) and how long to track it."""

    reference: Reference
    duration_s: float
    """Seconds until the daemon ends the track with a planned stop; inf: until ``stop``."""


class TrackGuard:
    """Per-cycle check of a tracked reference sample: plain float comparisons."""

    __slots__ = ("amax", "soft_max_m", "soft_min_m", "vmax")

    def __init__(self, limits: Limits, soft_min_m: float, soft_max_m: float) -> None:
        self.vmax = limits.vmax * (1.0 + LIMIT_SLACK)
        self.amax = limits.amax * (1.0 + LIMIT_SLACK)
        self.soft_min_m = soft_min_m
        self.soft_max_m = soft_max_m

    def check(self, x_m: float, v_m_s: float, a_m_s2: float) -> str | None:
        """None while the sample is within bounds, else why not (NaN is out of bounds)."""
        if not self.soft_min_m <= x_m <= self.soft_max_m:
            return (
                f"the reference left the soft limits [{self.soft_min_m}, {self.soft_max_m}] m "
                f"at {x_m!r} m"
            )
        if not abs(v_m_s) <= self.vmax:
            return f"the reference velocity {v_m_s!r} m/s exceeds vmax {self.vmax:.6g} m/s"
        if not abs(a_m_s2) <= self.amax:
            return f"the reference acceleration {a_m_s2!r} m/s^2 exceeds amax {self.amax:.6g} m/s^2"
        return None


def plan_track(
    signal: str,
    function: str,
    params: Mapping[str, object],
    hold_m: float,
    limits: Limits,
    soft_min_m: float,
    soft_max_m: float,
    duration_s: float = math.inf,
) -> TrackPlan:
    """The reference ``function`` of ``signal``, checked to start at rest at ``hold_m``.

    Velocity and acceleration signals are integrated from ``hold_m`` at rest; a position
    signal must itself start at ``hold_m`` (choose its offset and phase). Raises
    PlanningError naming what is wrong: a bad parameter, a jump at the start, or a sample
    in the checked span beyond vmax, amax or the soft limits.
    """
    if not (duration_s > 0.0):
        raise PlanningError(f"duration must be > 0 s, got {duration_s!r}")
    reference = make_reference(signal, function, params, hold_m, 0.0)
    x0, v0, _, _ = reference.sample(0.0)  # a(0) is checked with the span below
    if not abs(x0 - hold_m) <= START_POSITION_TOLERANCE_M:
        raise PlanningError(
            f"the {function} {signal} reference starts at {x0!r} m but the cart holds "
            f"{hold_m!r} m: set its offset (or phase) so that it starts there, or move there "
            "first"
        )
    if not abs(v0) <= START_VELOCITY_TOLERANCE_M_S:
        raise PlanningError(
            f"the {function} {signal} reference starts at {v0!r} m/s: it must start at rest "
            "(for a sine position, phase -pi/2 or pi/2 starts at rest)"
        )
    guard = TrackGuard(limits, soft_min_m, soft_max_m)
    span = min(duration_s, CHECK_SPAN_S)
    for i in range(CHECK_SAMPLES + 1):
        t = span * i / CHECK_SAMPLES
        x, v, a, _ = reference.sample(t)
        why = guard.check(x, v, a)
        if why is not None:
            raise PlanningError(f"{why} (t = {t:.6g} s into the track)")
    return TrackPlan(reference, duration_s)
