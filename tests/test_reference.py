"""Reference functions (docs/model.md §3): closed-form derivatives and primitives, checked.

Derivatives are held against 5-point central differences, primitives against
scipy.integrate.quad, tables against their points and for continuity at the knots.
All hypothesis tests are derandomised so the suite is deterministic.
"""

from __future__ import annotations

import itertools
import math
import re
import time
from collections.abc import Callable, Mapping, Sequence

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.integrate import quad

from dmcd.errors import PlanningError
from dmcd.trajectory.reference import (
    FUNCTIONS,
    PARAMETERS,
    SIGNALS,
    Reference,
    make_reference,
)

SETTINGS = settings(
    derandomize=True,
    max_examples=20,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
COMBOS = [(s, f) for s in SIGNALS for f in FUNCTIONS]
NAMES = ("x", "v", "a", "j")


def reals(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


@st.composite
def tables(draw: st.DrawFn, max_points: int = 8) -> dict[str, list[float]]:
    """Tables with gaps of 0.2 to 1.5 s starting near 0 and values in [-3, 3]."""
    n = draw(st.integers(2, max_points))
    t = draw(reals(-1.0, 1.0))
    times = [t]
    for _ in range(n - 1):
        t += draw(reals(0.2, 1.5))
        times.append(t)
    values = [draw(reals(-3.0, 3.0)) for _ in range(n)]
    return {"times": times, "values": values}


def params_for(function: str) -> st.SearchStrategy[dict[str, object]]:
    """Moderate parameters of ``function`` (so finite differences stay accurate)."""
    if function == "constant":
        return st.fixed_dictionaries({"value": reals(-10.0, 10.0)})
    if function == "ramp":
        return st.fixed_dictionaries({"slope": reals(-5.0, 5.0), "offset": reals(-5.0, 5.0)})
    if function == "sine":
        return st.fixed_dictionaries(
            {
                "amplitude": reals(-3.0, 3.0),
                "frequency": st.one_of(st.just(0.0), reals(0.05, 3.0)),
                "phase": reals(-math.pi, math.pi),
                "offset": reals(-2.0, 2.0),
            }
        )
    return tables()  # type: ignore[return-value]


def signal_function(function: str, p: Mapping[str, object]) -> Callable[[float], float]:
    """An independent evaluation of the function itself (not for tables)."""
    f = {k: float(v) for k, v in p.items()}  # type: ignore[arg-type]
    if function == "constant":
        return lambda t: f["value"]
    if function == "ramp":
        return lambda t: f["offset"] + f["slope"] * t
    if function == "sine":
        w = 2.0 * math.pi * f["frequency"]
        return lambda t: f["offset"] + f["amplitude"] * math.sin(w * t + f["phase"])
    raise AssertionError(function)


def knots(p: Mapping[str, object]) -> list[float]:
    times = p.get("times")
    return list(times) if isinstance(times, list) else []


def diff5(f: Callable[[float], float], t: float, h: float) -> float:
    """Fourth-order central difference f'(t), step h."""
    return (f(t - 2 * h) - 8 * f(t - h) + 8 * f(t + h) - f(t + 2 * h)) / (12 * h)


def component(ref: Reference, i: int) -> Callable[[float], float]:
    return lambda t: ref.sample(t)[i]


def scale_of(ref: Reference, ts: Sequence[float], i: int) -> float:
    return 1.0 + max(abs(ref.sample(t)[i]) for t in ts)


def draw_reference(
    data: st.DataObject, signal: str, function: str
) -> tuple[dict[str, object], float, float, Reference]:
    """Draw parameters and integration constants, and build the reference from them."""
    p = data.draw(params_for(function), label="params")
    x0 = data.draw(reals(-5.0, 5.0), label="start_position")
    v0 = data.draw(reals(-5.0, 5.0), label="start_velocity")
    return p, x0, v0, make_reference(signal, function, p, start_position=x0, start_velocity=v0)


@pytest.mark.parametrize(("signal", "function"), COMBOS)
@SETTINGS
@given(data=st.data())
def test_analytic_consistency(signal: str, function: str, data: st.DataObject) -> None:
    """Each component is the derivative of the previous and the previous is its primitive."""
    p, _x0, _v0, ref = draw_reference(data, signal, function)
    ks = knots(p)
    gap = min((b - a for a, b in itertools.pairwise(ks)), default=1.0)
    h = 1e-3 * min(gap, 1.0)
    t = data.draw(reals(-2.0, 5.0), label="t")
    # Finite differences must not straddle a knot (the highest derivative has kinks there).
    near = [k for k in ks if abs(t - k) < 3 * h]
    if near:
        t = near[0] + 4 * h
    stencil = [t + m * h for m in (-2, -1, 0, 1, 2)]
    for i in range(3):
        fd = diff5(component(ref, i), t, h)
        exact = ref.sample(t)[i + 1]
        tol = 1e-6 * (scale_of(ref, stencil, i + 1) + scale_of(ref, stencil, i))
        assert fd == pytest.approx(exact, abs=tol), f"d{NAMES[i]}/dt vs {NAMES[i + 1]} at t={t}"
    for i in range(3):
        lo, hi = min(0.0, t), max(0.0, t)
        pts = [k for k in ks if lo < k < hi] or None
        scale = scale_of(ref, [0.0, t], i) + scale_of(ref, [0.0, t], i + 1) * abs(t)
        integral, err = quad(
            component(ref, i + 1), 0.0, t, points=pts, epsabs=1e-11 * scale, epsrel=1e-11, limit=200
        )
        delta = ref.sample(t)[i] - ref.sample(0.0)[i]
        tol = 1e-9 * scale + 10 * err
        assert delta == pytest.approx(integral, abs=tol), f"∫{NAMES[i + 1]} vs {NAMES[i]}"


@pytest.mark.parametrize(("signal", "function"), COMBOS)
@SETTINGS
@given(data=st.data())
def test_signal_and_integration_constants(signal: str, function: str, data: st.DataObject) -> None:
    """The signal component is the function itself; x(0), v(0) are the given constants."""
    p, x0, v0, ref = draw_reference(data, signal, function)
    assert isinstance(ref, Reference)
    assert ref.signal == signal
    order = SIGNALS.index(signal)
    at0 = ref.sample(0.0)
    if order >= 1:
        assert at0[0] == pytest.approx(x0, rel=1e-12, abs=1e-12)
    if order == 2:
        assert at0[1] == pytest.approx(v0, rel=1e-12, abs=1e-12)
    if function != "table":
        g = signal_function(function, p)
        for t in data.draw(st.lists(reals(-50.0, 50.0), min_size=1, max_size=5), label="ts"):
            assert ref.sample(t)[order] == pytest.approx(g(t), rel=1e-12, abs=1e-11)


@pytest.mark.parametrize("signal", SIGNALS)
@SETTINGS
@given(p=tables())
def test_table_passes_through_points_and_holds(signal: str, p: dict[str, list[float]]) -> None:
    """The signal hits every table point; outside the table it holds the end value at rest."""
    ref = make_reference(signal, "table", p, start_position=0.3, start_velocity=-0.2)
    order = SIGNALS.index(signal)
    times, values = p["times"], p["values"]
    span = times[-1] - times[0]
    for t, y in zip(times, values, strict=True):
        assert ref.sample(t)[order] == pytest.approx(y, rel=1e-12, abs=1e-12)
    for t, y in ((times[0] - 0.7 * span, values[0]), (times[-1] + 2.0 * span, values[-1])):
        state = ref.sample(t)
        assert state[order] == pytest.approx(y, rel=1e-12, abs=1e-12)
        assert all(d == 0.0 for d in state[order + 1 :])


def assert_continuous(ref: Reference, t: float, i: int, gap: float) -> None:
    """Component ``i`` has no jump at ``t``: left and right values agree to O(delta)."""
    f = component(ref, i)
    delta = 1e-7 * gap
    g = 1e-2 * gap
    slope = (abs(f(t + g) - f(t)) + abs(f(t) - f(t - g))) / g
    jump = abs(f(t - delta) - f(t))
    tol = 20 * delta * slope + 1e-9 * (1.0 + abs(f(t)))
    assert jump <= tol, f"{NAMES[i]} jumps by {jump} at knot {t}"


@pytest.mark.parametrize("signal", SIGNALS)
@SETTINGS
@given(p=tables())
def test_table_continuity_at_knots(signal: str, p: dict[str, list[float]]) -> None:
    """x, v, a are continuous at every knot, j at interior knots (the spline is C4 inside)."""
    ref = make_reference(signal, "table", p, start_position=-1.0, start_velocity=0.5)
    times = p["times"]
    gap = min(b - a for a, b in itertools.pairwise(times))
    for k, t in enumerate(times):
        for i in range(3):
            assert_continuous(ref, t, i, gap)
        if 0 < k < len(times) - 1 or signal != "position":
            assert_continuous(ref, t, 3, gap)


def test_two_point_table_is_the_minimum_jerk_quintic() -> None:
    """Two points give 10u^3 - 15u^4 + 6u^5: the rest-to-rest quintic, exactly."""
    ref = make_reference("position", "table", {"times": [1.0, 3.0], "values": [2.0, 6.0]})
    for u in (0.0, 0.1, 0.25, 0.5, 0.9, 1.0 - 1e-15):
        t = 1.0 + 2.0 * u
        x = 2.0 + 4.0 * (10 * u**3 - 15 * u**4 + 6 * u**5)
        v = 2.0 * (30 * u**2 - 60 * u**3 + 30 * u**4)
        a = 1.0 * (60 * u - 180 * u**2 + 120 * u**3)
        j = 0.5 * (60 - 360 * u + 360 * u**2)
        assert ref.sample(t) == pytest.approx((x, v, a, j), rel=1e-12, abs=1e-12)
    assert ref.sample(3.0) == (6.0, 0.0, 0.0, 0.0)  # held at rest; only j jumps (30 -> 0)


def test_constant_table_is_constant() -> None:
    ref = make_reference("velocity", "table", {"times": [0, 1, 2.5, 3], "values": [2, 2, 2, 2]})
    for t in (-1.0, 0.0, 0.4, 1.0, 2.7, 9.0):
        assert ref.sample(t) == pytest.approx((2.0 * t, 2.0, 0.0, 0.0), abs=1e-12)


def test_large_table_builds_fast_and_interpolates() -> None:
    """Construction is linear in the number of points; sampling finds the piece by bisection."""
    n = 5000
    times = [0.01 * i + 0.004 * math.sin(i) for i in range(n)]
    values = [math.sin(0.3 * t) + 0.1 * math.cos(7 * t) for t in times]
    start = time.perf_counter()
    ref = make_reference("acceleration", "table", {"times": times, "values": values})
    assert time.perf_counter() - start < 2.0
    for k in range(0, n, 97):
        assert ref.sample(times[k])[2] == pytest.approx(values[k], rel=1e-12, abs=1e-12)
    for k in (1, 2500, n - 2):
        for i in range(4):
            assert_continuous(ref, times[k], i, 0.002)


@pytest.mark.parametrize("signal", ["velocity", "acceleration"])
@settings(SETTINGS, max_examples=60)
@given(
    amplitude=reals(-3.0, 3.0),
    frequency=st.one_of(st.just(5e-324), reals(1e-300, 1e-6), reals(1e-6, 1.0)),
    phase=st.one_of(st.sampled_from([0.0, math.pi / 2, -math.pi]), reals(-math.pi, math.pi)),
    offset=st.one_of(st.just(0.0), reals(-2.0, 2.0)),
    u=st.one_of(reals(-1e-3, 1e-3), reals(-1.0, 1.0), reals(1.0, 2.0), reals(-2.0, -1.0)),
)
def test_sine_primitives_for_small_phase_advance(
    signal: str, amplitude: float, frequency: float, phase: float, offset: float, u: float
) -> None:
    """For |w t| <= 2 the primitives match their Taylor series, down to tiny frequencies."""
    w = 2.0 * math.pi * frequency
    t = u / w if w > 0.0 else 0.0
    if not math.isfinite(t) or abs(t) > 1e6:
        t = math.copysign(1e6, u)
    u = w * t
    p = {"amplitude": amplitude, "frequency": frequency, "phase": phase, "offset": offset}
    ref = make_reference(signal, "sine", p, start_position=0.5, start_velocity=-0.25)
    # k-th primitive of sin(w s + phase) from 0: sum_n sin(phase + n pi/2) w^n t^(n+k)/(n+k)!
    terms = [math.sin(phase + n * math.pi / 2) * u**n for n in range(40)]

    def primitive(k: int) -> float:
        return t**k * math.fsum(c / math.factorial(n + k) for n, c in enumerate(terms))

    sp, cp = abs(math.sin(phase)), abs(math.cos(phase))
    state = ref.sample(t)
    # Tolerances: a few ulps of the sizes of the terms that are summed.
    x = 0.5 + offset * t + amplitude * primitive(1)
    size = 0.5 + abs(offset * t) + abs(amplitude * t) * (sp + cp * abs(u) / 2)
    if signal == "acceleration":
        assert state[1] == pytest.approx(
            -0.25 + offset * t + amplitude * primitive(1), abs=1e-13 * size
        )
        x = 0.5 - 0.25 * t + 0.5 * offset * t * t + amplitude * primitive(2)
        size = (
            0.5
            + abs(0.25 * t)
            + abs(offset) * t * t
            + abs(amplitude) * t * t * (sp / 2 + cp * abs(u) / 6)
        )
    assert state[0] == pytest.approx(x, abs=1e-13 * size)


@pytest.mark.parametrize("frequency", [1e-12, 1e-3, 1.0, 20.0])
@pytest.mark.parametrize("u", [-1.5, -0.3, 1e-6, 1e-3, 0.1, 0.999, 1.001, 2.0])
def test_sine_second_primitive_has_no_cancellation(frequency: float, u: float) -> None:
    """x of sin(w t) as acceleration is (u - sin u)/w^2, accurate to ulps even for tiny u."""
    w = 2.0 * math.pi * frequency
    t = u / w
    ref = make_reference("acceleration", "sine", {"amplitude": 1.0, "frequency": frequency})
    series = math.fsum(
        (-1) ** k * (w * t) ** (2 * k + 3) / math.factorial(2 * k + 3) for k in range(20)
    )
    assert ref.sample(t)[0] == pytest.approx(series / (w * w), rel=1e-14)


def test_zero_frequency_is_the_limit_of_small_ones() -> None:
    base = {"amplitude": 1.5, "phase": 0.4, "offset": -0.3}
    for signal in SIGNALS:
        at0 = make_reference(signal, "sine", {**base, "frequency": 0.0}, 1.0, 2.0)
        tiny = make_reference(signal, "sine", {**base, "frequency": 1e-15}, 1.0, 2.0)
        for t in (-3.0, 0.0, 0.5, 10.0):
            assert tiny.sample(t) == pytest.approx(at0.sample(t), rel=1e-12, abs=1e-12)


@pytest.mark.parametrize(("signal", "function"), COMBOS)
@SETTINGS
@given(data=st.data())
def test_never_nan_and_plain_floats(signal: str, function: str, data: st.DataObject) -> None:
    """Finite parameters and times give finite plain-float samples, knots and t = 0 included."""
    if function == "sine":
        p: dict[str, object] = data.draw(
            st.fixed_dictionaries(
                {
                    "amplitude": reals(-1e3, 1e3),
                    "frequency": st.one_of(
                        st.just(0.0), st.just(5e-324), reals(0.0, 1e-6), reals(0.0, 50.0)
                    ),
                    "phase": reals(-10.0, 10.0),
                    "offset": reals(-1e3, 1e3),
                }
            ),
            label="params",
        )
    else:
        p = data.draw(params_for(function), label="params")
    ref = make_reference(signal, function, p, 1.0, -1.0)
    ts = [*data.draw(st.lists(reals(-1e3, 1e3), max_size=5), label="ts"), 0.0, -0.0, 5e-324]
    ts += knots(p)
    for t in ts:
        state = ref.sample(t)
        assert len(state) == 4
        assert all(type(c) is float and math.isfinite(c) for c in state), (t, state)
    assert all(type(c) is float for c in ref.sample(1))  # int time, int parameters
    assert all(type(c) is float for c in make_reference(signal, "constant", {"value": 1}).sample(2))


NAN = float("nan")
INF = float("inf")
GOOD_TABLE = {"times": [0.0, 1.0, 2.0], "values": [0.0, 1.0, 0.0]}
SINE = {"amplitude": 1.0, "frequency": 1.0}
FREQ_NAN = "sine.frequency must be finite and >= 0, got nan"
INCREASING = re.escape("table.times must be strictly increasing, got times[2]=1.0 <= times[1]=1.0")
HUGE_TABLE = {"times": [0, 1e-3, 2e-3], "values": [0, 1e300, 0]}


@pytest.mark.parametrize(
    ("signal", "function", "params", "kwargs", "match"),
    [
        ("speed", "constant", {"value": 1}, {}, r"^signal must be one of position, velocity, "),
        ("position", "square", {}, {}, r"^function must be one of constant, ramp, sine, table"),
        ("position", "constant", {}, {}, r"^constant\.value is required"),
        ("position", "constant", {"value": 1, "vlaue": 2}, {}, r"constant\.vlaue .*allowed: va"),
        ("position", "constant", {"value": NAN}, {}, r"^constant\.value must be .*got nan"),
        ("position", "constant", {"value": INF}, {}, r"^constant\.value must be finite|inf"),
        ("position", "constant", {"value": "1"}, {}, r"^constant\.value must be a finite real"),
        ("position", "constant", {"value": True}, {}, r"^constant\.value .*got True"),
        ("position", "constant", {"value": None}, {}, r"^constant\.value .*got None"),
        ("position", "constant", {"value": 10**400}, {}, r"^constant\.value must be"),
        ("position", "constant", [("value", 1)], {}, r"^constant parameters must be a mapping"),
        ("velocity", "ramp", {"offset": 1.0}, {}, r"^ramp\.slope is required"),
        ("velocity", "ramp", {"slope": [1.0]}, {}, r"^ramp\.slope must be"),
        ("velocity", "sine", {**SINE, "frequency": -1.0}, {}, r"^sine\.frequency must be "),
        ("velocity", "sine", {**SINE, "frequency": NAN}, {}, r"^" + re.escape(FREQ_NAN) + "$"),
        ("velocity", "sine", {**SINE, "frequency": 1e300}, {}, r"^sine\.frequency must keep "),
        ("velocity", "sine", {**SINE, "phase": INF}, {}, r"^sine\.phase must be"),
        ("velocity", "sine", {**SINE, "offset": "0"}, {}, r"^sine\.offset must be"),
        ("velocity", "sine", {"frequency": 1.0}, {}, r"^sine\.amplitude is required"),
        ("velocity", "sine", {**SINE, "freq": 1.0}, {}, r"^sine\.freq is not a parameter"),
        ("position", "table", {"times": [0], "values": [1]}, {}, r"^table\.times .* 2 points"),
        ("position", "table", {"times": [0, 1, 1], "values": [0, 1, 2]}, {}, INCREASING),
        ("position", "table", {"times": [0, 2, 1], "values": [0, 1, 2]}, {}, r"^table\.times mu"),
        ("position", "table", {"times": [0, 1, 2], "values": [0, 1]}, {}, r"^table\.values .*3"),
        ("position", "table", {"times": "012", "values": [0, 1, 2]}, {}, r"^table\.times .*list"),
        ("position", "table", {"times": [0, NAN], "values": [0, 1]}, {}, r"^table\.times\[1\] "),
        ("position", "table", {"times": [0, 1], "values": [0, INF]}, {}, r"^table\.values\[1\] "),
        ("position", "table", {"times": [0, 1]}, {}, r"^table\.values is required"),
        ("position", "table", HUGE_TABLE, {}, r"^table\.values / table\.times spacing too large"),
        ("velocity", "constant", {"value": 1}, {"start_position": NAN}, r"^start_position must"),
        ("acceleration", "constant", {"value": 1}, {"start_velocity": "0"}, r"^start_velocity "),
    ],
)
def test_validation_names_the_field(
    signal: str, function: str, params: object, kwargs: dict[str, object], match: str
) -> None:
    with pytest.raises(PlanningError, match=match) as info:
        make_reference(signal, function, params, **kwargs)  # type: ignore[arg-type]
    assert isinstance(info.value, ValueError)


def test_good_inputs_of_every_type_are_accepted() -> None:
    assert set(PARAMETERS) == set(FUNCTIONS)
    make_reference("position", "table", {"times": (0, 1), "values": (1, 2)})
    make_reference("acceleration", "ramp", {"slope": 1})
    make_reference("velocity", "sine", {"amplitude": 1, "frequency": 0})
    make_reference("position", "table", GOOD_TABLE)
