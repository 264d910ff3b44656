"""A discrete PID with a filtered D term, selectable anti-windup and bumpless gain changes.

The integrator stores the integral *term* (output units), not the integral of the error,
so changing ``ki`` never jumps the output; ``transfer`` moves a jump caused by a ``kp``
change into the integrator (bumpless switching between gain-schedule zones). Time is
passed in as the fixed period; nothing here reads a clock.

Skipped deadlines: ``dt_s`` is the time the next ``update`` covers, the period unless the
caller sets it (the control loop does, for the one update after a stall, then puts the
period back). Over an elapsed time h the integrator adds ki·h·(e_prev + e)/2, the
trapezoid between the gap's two samples: the error in between is unknown, it drifted
from one to the other while the torque stood still, and the backward rule of the
one-period path would count the latest error over the whole gap (in lockstep, 60
skipped deadlines mid-move: a peak following error of 116 µm against 75 µm with the
trapezoid; ``bench/bench_stall.py``). The D filter takes the error's change over h with
its pole over h (backward Euler, as on the one-period path): the mean slope of the gap,
not n times it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from dmcd.errors import ConfigError

AntiWindup = Literal["conditioned", "conditional", "off"]
ANTIWINDUP_MODES: tuple[str, ...] = ("conditioned", "conditional", "off")
"""conditioned: the integrator holds while the output saturates (the seed, Espina et al.);
conditional: it integrates only when the error pulls out of saturation (LinuxCNC pid);
off: plain integration (the windup the seed's Figure 6 shows)."""


def check_gain(field: str, value: float) -> None:
    """Raise ConfigError unless ``value`` is a finite gain ≥ 0."""
    if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0.0):
        raise ConfigError(f"{field} must be a finite number ≥ 0, got {value!r}")


@dataclass(frozen=True)
class PidConfig:
    """Gains of one PID (output units per error unit) and its D filter coefficient N (1/s)."""

    kp: float = 0.0
    ki: float = 0.0
    kd: float = 0.0
    n: float = 100.0

    def __post_init__(self) -> None:
        for field in ("kp", "ki", "kd", "n"):
            check_gain(field, getattr(self, field))
        if self.n <= 0.0:
            raise ConfigError(f"n must be > 0 1/s (D filter coefficient), got {self.n!r}")


class Pid:
    """PID in parallel form: u = kp·e + ki·∫e + kd·s/(1 + s/N)·e, sampled with period T.

    The D term is the backward-Euler discretisation of the filtered derivative, stable for
    any N. ``update`` returns the unsaturated output; the caller passes the limit the
    output will be clipped to (and any feed-forward added after the PID) so that the
    anti-windup sees the same saturation as the actuator.
    """

    __slots__ = (
        "antiwindup", "d_term", "dt_s", "i_term", "p_term", "period_s", "prev_error",
        "sat_sign", "saturated",
    )  # fmt: skip

    def __init__(self, period_s: float, antiwindup: str = "conditioned") -> None:
        if antiwindup not in ANTIWINDUP_MODES:
            raise ConfigError(
                f"antiwindup must be one of {', '.join(ANTIWINDUP_MODES)}, got {antiwindup!r}"
            )
        self.period_s = period_s
        self.dt_s = period_s  # what the next update covers (skipped deadlines: more)
        self.antiwindup = antiwindup
        self.p_term = 0.0
        self.i_term = 0.0
        self.d_term = 0.0
        self.prev_error = 0.0
        self.saturated = False
        self.sat_sign = 0  # +1 saturated high, −1 low, 0 not saturated

    def reset(self, i_term: float = 0.0, error: float = 0.0) -> None:
        """Clear the state; ``i_term`` preloads the integrator (e.g. to hold a torque)."""
        self.p_term = 0.0
        self.i_term = i_term
        self.d_term = 0.0
        self.prev_error = error
        self.saturated = False
        self.sat_sign = 0

    def update(
        self,
        error: float,
        kp: float,
        ki: float,
        kd: float = 0.0,
        n: float = 100.0,
        offset: float = 0.0,
        limit: float = math.inf,
    ) -> float:
        """One sample: the PID output (without ``offset``) for ``error``.

        ``offset`` is what is added to the output before it is clipped to ±``limit``
        (feed-forward); saturation is judged on the sum, as the seed's conditioned
        scheme compares the torque before and after saturation.
        """
        t = self.period_s
        if self.dt_s == t:
            i_new = self.i_term + ki * t * error
        else:  # a gap of skipped deadlines: the trapezoid between its two samples
            t = self.dt_s
            i_new = self.i_term + ki * t * (0.5 * (error + self.prev_error))
        p = kp * error
        # backward Euler of kd·N·s/(s + N): d_k = (d_{k-1} + kd·N·(e_k − e_{k−1}))/(1 + N·T)
        d = (self.d_term + kd * n * (error - self.prev_error)) / (1.0 + n * t) if kd > 0.0 else 0.0
        mode = self.antiwindup
        total = p + i_new + d + offset
        saturated = total > limit or total < -limit
        if saturated and mode != "off":
            if mode == "conditioned":
                i_new = self.i_term
            elif (total > limit and error > 0.0) or (total < -limit and error < 0.0):
                # conditional: integrate only when the error pulls out of saturation
                i_new = self.i_term
        self.p_term = p
        self.i_term = i_new
        self.d_term = d
        self.prev_error = error
        self.saturated = saturated
        self.sat_sign = (1 if total > limit else -1) if saturated else 0
        return p + i_new + d

    def transfer(self, jump: float) -> None:
        """Absorb an output jump into the integrator (bumpless switching of kp or inputs)."""
        self.i_term += jump
