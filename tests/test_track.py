"""``track``'s checks: start at rest where the cart holds, within the limits, every cycle."""

from __future__ import annotations

import math

import pytest

from dmcd.errors import PlanningError
from dmcd.schema import Config
from dmcd.trajectory.track import CHECK_SPAN_S, TrackGuard, plan_track

LIMITS = Config().move.limits()  # vmax 0.04 m/s, amax 0.02 m/s^2
HOLD = 0.05


def sine(amplitude: float, frequency: float, **extra: float) -> dict[str, float]:
    return {"amplitude": amplitude, "frequency": frequency, **extra}


def test_a_position_sine_that_starts_at_rest_where_the_cart_holds_is_accepted() -> None:
    params = sine(0.002, 0.5, phase=-math.pi / 2, offset=HOLD + 0.002)
    track = plan_track("position", "sine", params, HOLD, LIMITS, -1.0, 1.0, 2.0)
    assert track.duration_s == 2.0
    x, v, a, _ = track.reference.sample(0.0)
    assert x == pytest.approx(HOLD, abs=1e-12) and abs(v) < 1e-12 and a > 0.0
    assert track.reference.sample(1.0)[0] == pytest.approx(HOLD + 0.004)


def test_velocity_and_acceleration_signals_integrate_from_the_holding_position() -> None:
    track = plan_track("velocity", "sine", sine(0.01, 0.2), HOLD, LIMITS, -1.0, 1.0)
    assert track.duration_s == math.inf
    assert track.reference.sample(0.0)[:2] == (HOLD, 0.0)
    x_half = track.reference.sample(2.5)[0]  # half a period: 2*A/w further on
    assert x_half == pytest.approx(HOLD + 2 * 0.01 / (2 * math.pi * 0.2), rel=1e-12)
    acc = plan_track("acceleration", "sine", sine(0.005, 0.2), HOLD, LIMITS, -1.0, 1.0, 5.0)
    assert acc.reference.sample(0.0)[:3] == (HOLD, 0.0, 0.0)


@pytest.mark.parametrize(
    ("signal", "params", "words"),
    [
        ("position", sine(0.002, 0.5, phase=-math.pi / 2, offset=HOLD), "starts at 0.048"),
        ("position", sine(0.002, 0.5, offset=HOLD), "must start at rest"),
        ("velocity", sine(0.01, 0.2, offset=0.01), "must start at rest"),
        # A*w = 0.044 m/s over vmax while A*w^2 = 0.0176 m/s^2 stays under amax
        (
            "position",
            sine(0.11, 0.4 / (2 * math.pi), phase=-math.pi / 2, offset=HOLD + 0.11),
            "vmax",
        ),
        ("position", sine(0.0002, 8.0, phase=-math.pi / 2, offset=HOLD + 0.0002), "amax"),
        ("velocity", sine(0.03, 0.01), "soft limits"),  # drifts 1.9 m in 50 s
    ],
)
def test_a_reference_that_jumps_or_leaves_its_limits_is_refused_saying_why(
    signal: str, params: dict[str, float], words: str
) -> None:
    with pytest.raises(PlanningError, match=words):
        plan_track(signal, "sine", params, HOLD, LIMITS, -1.0, 1.0)


def test_bad_parameters_and_duration_are_refused_naming_the_field() -> None:
    with pytest.raises(PlanningError, match=r"sine\.amplitude"):
        plan_track("position", "sine", {"amplitude": "x", "frequency": 1.0}, HOLD, LIMITS,
                   -1.0, 1.0)  # fmt: skip
    with pytest.raises(PlanningError, match="duration must be > 0"):
        plan_track("velocity", "constant", {"value": 0.0}, HOLD, LIMITS, -1.0, 1.0, 0.0)
    with pytest.raises(PlanningError, match="duration must be > 0"):
        plan_track("velocity", "constant", {"value": 0.0}, HOLD, LIMITS, -1.0, 1.0, math.nan)


def test_the_guard_catches_what_the_start_check_does_not_look_at() -> None:
    # a slow ramp in velocity that only leaves vmax after the checked span
    slope = LIMITS.vmax / (2 * CHECK_SPAN_S)
    track = plan_track("acceleration", "constant", {"value": slope}, 0.0, LIMITS, -1e3, 1e3)
    guard = TrackGuard(LIMITS, -1e3, 1e3)
    x, v, a, _ = track.reference.sample(3 * CHECK_SPAN_S)
    why = guard.check(x, v, a)
    assert why is not None and "vmax" in why
    assert guard.check(0.0, LIMITS.vmax, -LIMITS.amax) is None  # touching a bound is fine
    assert guard.check(math.nan, 0.0, 0.0) is not None
    assert "soft limits" in (guard.check(1e3 + 1e-9, 0.0, 0.0) or "")
    assert "amax" in (guard.check(0.0, 0.0, 1.01 * LIMITS.amax) or "")
