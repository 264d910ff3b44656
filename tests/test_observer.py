"""Velocity/acceleration observers on quantised positions: accuracy, lag, stability, safety."""

from __future__ import annotations

import math
from functools import cache
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dmcd.control.observer import (
    DEFAULT_MEASUREMENT_STD_M,
    ENCODER_COUNT_M,
    KINDS,
    Observer,
    ObserverConfig,
    abg_gain,
    kalman_gain,
    kalman_natural_hz,
)
from dmcd.errors import ConfigError
from dmcd.trajectory import Limits, plan

T = 1e-3
LEVEL = 1.534e-6 / 2  # mean of two encoders, 1.534 µm per count each
SETTLE = 0.2


def quantise(x: float) -> float:
    return math.floor(x / LEVEL) * LEVEL


@cache
def figure3() -> tuple[np.ndarray, np.ndarray, list[float]]:
    """Times, true (x, v, a, j) rows, and quantised measurements: the seed's move + 1 s rest."""
    traj = plan(0.05, 0.10, Limits(vmax=0.04, amax=0.02, jmax=0.03, smax=0.1))
    n = int((traj.duration + 1.0) / T)
    ts = np.arange(n) * T
    truth = np.array([traj.sample(float(t)) for t in ts])
    meas = [quantise(float(x)) for x in truth[:, 0]]
    return ts, truth, meas


def run(config: ObserverConfig, meas: list[float], u: list[float] | None = None) -> np.ndarray:
    obs = Observer(config, T)
    obs.reset(meas[0])
    if u is None:
        return np.array([obs.update(y) for y in meas])
    return np.array([obs.update(y, uk) for y, uk in zip(meas, u, strict=True)])


def errors(config: ObserverConfig, feed_forward: bool = False) -> dict[str, float]:
    """rms/max errors after the settle and least-squares lags of v̂ (vs a) and â (vs j)."""
    ts, truth, meas = figure3()
    out = run(config, meas, list(truth[:, 2]) if feed_forward else None)
    m = ts >= SETTLE
    _, v, a, j = truth[m].T
    ev = out[m, 1] - v
    ea = out[m, 2] - a
    return {
        "v_rms": float(np.sqrt(np.mean(ev**2))),
        "v_max": float(np.max(np.abs(ev))),
        "a_rms": float(np.sqrt(np.mean(ea**2))),
        "v_lag": float(-np.dot(ev, a) / np.dot(a, a)),
        "a_lag": float(-np.dot(ea, j) / np.dot(j, j)),
    }


def second_difference_a_rms() -> float:
    ts, truth, meas = figure3()
    y = np.array(meas)
    d2 = np.zeros_like(y)
    d2[2:] = (y[2:] - 2 * y[1:-1] + y[:-2]) / T**2
    m = ts >= SETTLE
    return float(np.sqrt(np.mean((d2[m] - truth[m, 2]) ** 2)))


# bounds ≈ 1.5× the figures measured (module docstring); lags in seconds
FIGURE3_BOUNDS: dict[str, dict[str, tuple[float, float]]] = {
    "abg": {
        "v_rms": (0.0, 3e-5),
        "v_max": (0.0, 1.6e-4),
        "a_rms": (0.0, 2e-3),
        "v_lag": (-2e-4, 2e-4),
        "a_lag": (0.013, 0.018),  # ≈ 3/ω at 30 Hz: 15.9 ms
    },
    "kalman": {
        "v_rms": (0.0, 4.5e-5),
        "v_max": (0.0, 2.4e-4),
        "a_rms": (0.0, 7e-3),
        "v_lag": (-2e-4, 2e-4),
        "a_lag": (-1e-3, 1e-3),
    },
    "difference": {
        "v_rms": (0.0, 2.7e-4),
        "v_max": (0.0, 8e-4),
        "a_rms": (0.0, 0.27),
        "v_lag": (0.0, 2e-3),
        "a_lag": (0.0, 3e-3),
    },
}


@pytest.mark.parametrize("kind", KINDS)
def test_figure3_move_errors(kind: str) -> None:
    measured = errors(ObserverConfig(kind=kind))  # type: ignore[arg-type]
    for name, (low, high) in FIGURE3_BOUNDS[kind].items():
        assert low <= measured[name] <= high, (name, measured[name])


@pytest.mark.parametrize("kind", ["abg", "kalman"])
def test_acceleration_far_better_than_second_difference(kind: str) -> None:
    baseline = second_difference_a_rms()
    assert baseline > 0.3  # a one-level step is 0.77 m/s² at 1 kHz
    assert errors(ObserverConfig(kind=kind))["a_rms"] * 5 <= baseline  # type: ignore[arg-type]
    # and by a wide margin in fact
    assert errors(ObserverConfig(kind=kind))["a_rms"] * 50 <= baseline  # type: ignore[arg-type]


def test_known_acceleration_input_removes_the_abg_lag() -> None:
    plain = errors(ObserverConfig(kind="abg"))
    fed = errors(ObserverConfig(kind="abg"), feed_forward=True)
    assert fed["a_lag"] < 1e-3 < 0.013 < plain["a_lag"]
    assert fed["a_rms"] <= plain["a_rms"] * 1.01


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("velocity", [0.01, -0.037, 1e-4])
def test_constant_velocity_ramp_has_no_steady_error(kind: str, velocity: float) -> None:
    config = ObserverConfig(kind=kind)  # type: ignore[arg-type]
    x0 = 0.0123
    n = 3000
    exact = [x0 + velocity * k * T for k in range(n)]
    # unquantised: the error vanishes (type ≥ 2 observers; the difference is exact too)
    obs = Observer(config, T)
    obs.reset(x0)
    for y in exact:
        out = obs.update(y)
    assert out[1] == pytest.approx(velocity, rel=1e-9, abs=1e-12)
    assert abs(out[2]) <= 1e-8
    # quantised: the mean velocity error over the last second is below a part in 1e4 and
    # the instantaneous one is of the quantisation's size
    obs = Observer(config, T)
    obs.reset(quantise(x0), velocity)
    v_hat = np.array([obs.update(quantise(y))[1] for y in exact])[n // 3 :]
    assert abs(np.mean(v_hat) - velocity) <= 1e-4 * abs(velocity) + 1e-7
    limit = 1e-3 if kind == "difference" else 3e-4
    assert np.max(np.abs(v_hat - velocity)) <= limit


@pytest.mark.parametrize("kind", KINDS)
def test_constant_position_brings_v_and_a_to_zero(kind: str) -> None:
    obs = Observer(ObserverConfig(kind=kind), T)  # type: ignore[arg-type]
    x = quantise(0.0765)
    obs.reset(x, 0.02, 0.1)
    for _ in range(3000):
        x_hat, v_hat, a_hat = obs.update(x)
    assert abs(v_hat) <= 1e-9 and abs(a_hat) <= 1e-9 and abs(obs.j_hat) <= 1e-9
    assert x_hat == pytest.approx(x, abs=1e-12)


def transition(n: int, h: float) -> np.ndarray:
    a = np.zeros((n, n))
    for i in range(n):
        for j in range(i, n):
            a[i, j] = h ** (j - i) / math.factorial(j - i)
    return a


def error_matrix(gain: tuple[float, ...], h: float) -> np.ndarray:
    """(I − L·C)·A: the estimation error after one predict–correct cycle."""
    n = len(gain)
    a = transition(n, h)
    c = np.zeros((1, n))
    c[0, 0] = 1.0
    m: np.ndarray = (np.eye(n) - np.array(gain).reshape(-1, 1) @ c) @ a
    return m


@pytest.mark.parametrize("period", [1e-4, 1e-3, 2e-3, 1e-2])
@pytest.mark.parametrize("fraction", [1e-4, 0.01, 0.03, 0.1, 0.2, 0.249])
def test_abg_poles_are_the_triple_pole_inside_the_circle(period: float, fraction: float) -> None:
    bandwidth = fraction / period
    obs = Observer(ObserverConfig(kind="abg", bandwidth_hz=bandwidth), period)
    assert obs.gain == abg_gain(bandwidth, period)
    poles = np.linalg.eigvals(error_matrix(obs.gain, period))
    target = math.exp(-2 * math.pi * bandwidth * period)
    assert np.max(np.abs(poles)) < 1.0
    # a triple root moves by ~ eps^(1/3) under rounding
    assert np.max(np.abs(poles - target)) <= 1e-4
    assert np.real(np.poly(poles)) == pytest.approx(np.poly([target] * 3), abs=1e-12)


def scaled_process_noise(q: float, r: float, h: float) -> np.ndarray:
    """White-snap process noise over one period for z_i = x_i·T^i, divided by r²."""
    return np.array(
        [
            [
                h**7 / (math.factorial(3 - i) * math.factorial(3 - j) * (7 - i - j)) * (q / r) ** 2
                for j in range(4)
            ]
            for i in range(4)
        ]
    )


def riccati_iteration(q: float, r: float, h: float) -> np.ndarray:
    """Plain iteration of the prior-covariance Riccati recursion, in scaled coordinates."""
    a = transition(4, 1.0)
    q0 = scaled_process_noise(q, r, h)
    p = np.eye(4)
    for _ in range(100000):
        k = p[:, 0] / (p[0, 0] + 1.0)
        nxt = a @ (p - np.outer(k, p[0, :])) @ a.T + q0
        done = np.max(np.abs(nxt - p)) <= 1e-14 * np.max(np.abs(nxt))
        p = nxt
        if done:
            break
    gain: np.ndarray = p[:, 0] / (p[0, 0] + 1.0) / np.array([h**i for i in range(4)])
    return gain


@pytest.mark.parametrize(
    ("q", "r", "period"),
    [
        (10.0, DEFAULT_MEASUREMENT_STD_M, 1e-3),
        (1.0, 1e-6, 1e-3),
        (1e3, 1e-7, 5e-4),
        (0.1, DEFAULT_MEASUREMENT_STD_M, 1e-2),
        (50.0, 1e-8, 1e-3),
    ],
)
def test_kalman_gain_solves_the_riccati_equation(q: float, r: float, period: float) -> None:
    gain = kalman_gain(q, r, period)
    assert np.allclose(gain, riccati_iteration(q, r, period), rtol=1e-9, atol=0.0)
    # scipy agrees too (in scaled coordinates; unscaled, its answer is off by ~1e-6)
    scipy_linalg = pytest.importorskip("scipy.linalg")
    c = np.zeros((4, 1))
    c[0, 0] = 1.0
    p = scipy_linalg.solve_discrete_are(
        transition(4, 1.0).T, c, scaled_process_noise(q, r, period), np.eye(1)
    )
    scale = np.array([period**i for i in range(4)])
    assert np.allclose(gain, p[:, 0] / (p[0, 0] + 1.0) / scale, rtol=1e-6, atol=0.0)


@pytest.mark.parametrize("period", [1e-4, 1e-3, 1e-2])
@pytest.mark.parametrize("q", [1e-6, 1e-3, 0.1, 1.0, 10.0, 1e3, 1e5])
@pytest.mark.parametrize("r", [1e-8, DEFAULT_MEASUREMENT_STD_M, 1e-5])
def test_kalman_poles_inside_the_unit_circle(period: float, q: float, r: float) -> None:
    config = ObserverConfig(kind="kalman", process_snap_std=q, measurement_std_m=r)
    f_n = kalman_natural_hz(q, r, period)
    if not 1e-3 <= f_n < 0.25 / period:
        with pytest.raises(ConfigError, match=r"^process_snap_std"):
            Observer(config, period)
        return
    obs = Observer(config, period)
    poles = np.linalg.eigvals(error_matrix(obs.gain, period))
    assert np.max(np.abs(poles)) < 1.0
    # Butterworth pattern: the slowest pole's real part in s is ω·cos(67.5°)
    s = np.log(poles.astype(complex)) / period
    assert np.min(-s.real) == pytest.approx(2 * math.pi * f_n * math.cos(3 * math.pi / 8), rel=0.05)


@pytest.mark.parametrize("period", [1e-4, 1e-3, 1e-2])
@pytest.mark.parametrize("fraction", [1e-4, 0.05, 0.2, 0.499])
def test_difference_filter_is_stable(period: float, fraction: float) -> None:
    obs = Observer(ObserverConfig(kind="difference", velocity_filter_hz=fraction / period), period)
    assert obs.gain == ()
    obs.reset(0.0, 1.0, 1.0)
    for _ in range(int(20 / fraction) + 100):
        _, v, a = obs.update(0.0)
    assert abs(v) < 1e-9 and abs(a) < 1e-9


@pytest.mark.parametrize(
    ("kwargs", "period", "field"),
    [
        ({"kind": "abg", "bandwidth_hz": 250.0}, 1e-3, "bandwidth_hz"),
        ({"kind": "abg", "bandwidth_hz": 600.0}, 1e-3, "bandwidth_hz"),
        ({"kind": "abg", "bandwidth_hz": 30.0}, 1e-2, "bandwidth_hz"),
        ({"kind": "difference", "velocity_filter_hz": 500.0}, 1e-3, "velocity_filter_hz"),
        ({"kind": "kalman", "process_snap_std": 1e9}, 1e-3, "process_snap_std"),
        ({"kind": "kalman", "process_snap_std": 1e-30}, 1e-3, "process_snap_std"),
        ({}, 0.0, "period_s"),
        ({}, -1e-3, "period_s"),
        ({}, math.nan, "period_s"),
        ({}, math.inf, "period_s"),
    ],
)
def test_bad_config_for_the_period_names_the_field(
    kwargs: dict[str, Any], period: float, field: str
) -> None:
    with pytest.raises(ConfigError) as info:
        Observer(ObserverConfig(**kwargs), period)
    assert str(info.value).startswith(field)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"kind": "luenberger"}, "kind"),
        ({"bandwidth_hz": 0.0}, "bandwidth_hz"),
        ({"bandwidth_hz": -5.0}, "bandwidth_hz"),
        ({"bandwidth_hz": math.nan}, "bandwidth_hz"),
        ({"bandwidth_hz": math.inf}, "bandwidth_hz"),
        ({"process_snap_std": 0.0}, "process_snap_std"),
        ({"process_snap_std": math.nan}, "process_snap_std"),
        ({"measurement_std_m": -1e-7}, "measurement_std_m"),
        ({"measurement_std_m": math.inf}, "measurement_std_m"),
        ({"velocity_filter_hz": 0.0}, "velocity_filter_hz"),
        ({"velocity_filter_hz": "fast"}, "velocity_filter_hz"),
        ({"velocity_filter_hz": True}, "velocity_filter_hz"),
    ],
)
def test_bad_config_names_the_field(kwargs: dict[str, Any], field: str) -> None:
    with pytest.raises(ConfigError) as info:
        ObserverConfig(**kwargs)
    message = str(info.value)
    assert message.startswith(field) and repr(kwargs[field]) in message


def test_defaults() -> None:
    config = ObserverConfig()
    assert config.kind == "difference"  # the P-PI cascade's choice (lowest lag)
    assert config.bandwidth_hz == 30.0 and config.velocity_filter_hz == 200.0
    assert config.process_snap_std == 10.0
    assert config.measurement_std_m == pytest.approx(0.5 * 1.534e-6 / math.sqrt(12), rel=1e-3)
    assert pytest.approx(1.534e-6, rel=1e-3) == ENCODER_COUNT_M
    assert kalman_natural_hz(10.0, config.measurement_std_m, 1e-3) == pytest.approx(30.9, abs=0.1)


hostile = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 1e150, 0.05]),
    st.floats(min_value=0.0, max_value=0.1),
)


@settings(
    max_examples=300, derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
@given(
    kind=st.sampled_from(KINDS),
    reset=st.booleans(),
    inputs=st.lists(st.tuples(hostile, hostile), min_size=1, max_size=60),
)  # fmt: skip
def test_non_finite_input_never_gives_nan(
    kind: str, reset: bool, inputs: list[tuple[float, float]]
) -> None:
    obs = Observer(ObserverConfig(kind=kind), T)  # type: ignore[arg-type]
    if reset:
        obs.reset(0.05)
    for y, u in inputs:
        out = obs.update(y, u)
        assert all(math.isfinite(value) for value in out), (y, u, out)
        assert math.isfinite(obs.j_hat)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_measurement_predicts_only(kind: str, bad: float) -> None:
    obs = Observer(ObserverConfig(kind=kind), T)  # type: ignore[arg-type]
    velocity = 0.02
    obs.reset(0.05, velocity)
    for k in range(1, 2001):
        x_hat, v_hat, a_hat = obs.update(0.05 + velocity * k * T)
    # a dropped measurement: the estimate coasts on the model
    x_next, v_next, _ = obs.update(bad)
    assert x_next == pytest.approx(x_hat + v_hat * T + 0.5 * a_hat * T * T, abs=1e-12)
    assert v_next == pytest.approx(v_hat, abs=1e-9)
    # and when measurements come back it is still on the ramp
    for k in range(2002, 2101):
        out = obs.update(0.05 + velocity * k * T)
    assert out[0] == pytest.approx(0.05 + velocity * 2100 * T, abs=1e-9)
    assert out[1] == pytest.approx(velocity, abs=1e-7)


@pytest.mark.parametrize("kind", KINDS)
def test_reset_forgets_the_past(kind: str) -> None:
    config = ObserverConfig(kind=kind)  # type: ignore[arg-type]
    used = Observer(config, T)
    used.reset(0.0)
    for k in range(500):
        used.update(math.sin(k * 0.01) * 1e-3, 0.3)
    used.reset(0.07, 0.01, 0.002)
    fresh = Observer(config, T)
    fresh.reset(0.07, 0.01, 0.002)
    ys = [0.07 + 0.01 * k * T + 0.001 * (k * T) ** 2 for k in range(1, 300)]
    assert [used.update(y) for y in ys] == [fresh.update(y) for y in ys]


@pytest.mark.parametrize("kind", KINDS)
def test_first_measurement_starts_an_unreset_observer(kind: str) -> None:
    obs = Observer(ObserverConfig(kind=kind), T)  # type: ignore[arg-type]
    assert obs.update(math.nan) == (0.0, 0.0, 0.0)
    assert obs.update(0.0625) == (0.0625, 0.0, 0.0)
    out = obs.update(0.0625)
    assert out[0] == pytest.approx(0.0625, abs=1e-15) and out[1] == 0.0


def test_known_acceleration_passes_straight_through() -> None:
    # a cart that accelerates exactly as commanded leaves the unknown part at zero
    for kind in ("abg", "kalman"):
        obs = Observer(ObserverConfig(kind=kind), T)
        obs.reset(0.0)
        x = v = 0.0
        for _ in range(200):
            u = 0.5
            x += v * T + 0.5 * u * T * T
            v += u * T
            out = obs.update(x, u)
        assert out[1] == pytest.approx(v, rel=1e-9)
        assert out[2] == pytest.approx(0.5, rel=1e-9)
