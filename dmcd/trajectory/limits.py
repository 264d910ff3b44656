"""Kinematic bounds of a move: velocity, acceleration, jerk and snap, all SI and positive."""

from __future__ import annotations

import math
from dataclasses import dataclass

from dmcd.errors import PlanningError

FIELDS = ("vmax", "amax", "jmax", "smax")


def check_finite(name: str, value: float) -> float:
    """Return ``value`` as a float, or raise a PlanningError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise PlanningError(f"{name} must be a real number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise PlanningError(f"{name} must be finite, got {value!r}")
    return value


def check_state(state: object, limits: object) -> tuple[float, float, float, float]:
    """``state`` as (x, v, a, j) floats, after ``limits`` is checked to be a Limits; or a
    PlanningError naming the component (``state.x`` ...) or the argument."""
    if not isinstance(limits, Limits):
        raise PlanningError(f"limits must be a Limits, got {type(limits).__name__}")
    try:
        if len(state) != 4:  # type: ignore[arg-type]
            raise TypeError
    except TypeError:
        raise PlanningError(f"state must be (x, v, a, j), got {state!r}") from None
    x, v, a, j = (
        check_finite(f"state.{n}", c)
        for n, c in zip(("x", "v", "a", "j"), state, strict=True)  # type: ignore[call-overload]
    )
    return x, v, a, j


@dataclass(frozen=True, slots=True)
class Limits:
    """Bounds |v| <= vmax (m/s), |a| <= amax (m/s^2), |j| <= jmax (m/s^3), |s| <= smax (m/s^4)."""

    vmax: float
    amax: float
    jmax: float
    smax: float

    def __post_init__(self) -> None:
        for name in FIELDS:
            value = check_finite(name, getattr(self, name))
            if not value > 0.0:
                raise PlanningError(f"{name} must be positive and finite, got {value!r}")
            object.__setattr__(self, name, value)

    def as_tuple(self) -> tuple[float, float, float, float]:
        return (self.vmax, self.amax, self.jmax, self.smax)
