"""The C^N torque split (docs/model.md §2): exact sum, per-motor limits, shape of f, validation."""

from __future__ import annotations

import itertools
import math
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dmcd.control.split import FORMS, CnSplit, SplitConfig
from dmcd.errors import ConfigError

TAU_MAX = 0.5
PROPERTY = settings(
    max_examples=500, derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)

log_pos = st.floats(min_value=-8.0, max_value=2.0).map(lambda e: 10.0**e)
any_float = st.floats(allow_nan=True, allow_infinity=True)
error_value = st.one_of(
    st.floats(min_value=-1e3, max_value=1e3),
    st.sampled_from([0.0, -0.0, 1e-12, math.inf, -math.inf, math.nan, 1e300]),
)
derivative_sets = st.sampled_from([(0,), (1,), (2,), (0, 1), (0, 2), (1, 2), (0, 1, 2)])


@st.composite
def splits(draw: st.DrawFn) -> CnSplit:
    """A random valid split for motors of a random torque limit."""
    tmax = draw(st.floats(min_value=1e-3, max_value=100.0))
    config = SplitConfig(
        enabled=draw(st.booleans()),
        form=draw(st.sampled_from(FORMS)),
        derivatives=draw(derivative_sets),
        weights=tuple(draw(log_pos) for _ in range(3)),
        eps_th=draw(log_pos),
        eps_bw=draw(st.one_of(st.just(0.0), st.floats(min_value=0.0, max_value=1.0)))
        * 2.0
        * tmax
        * (1.0 - 1e-12),
    )
    return CnSplit(config, tmax)


def clip(u: float, limit: float) -> float:
    return max(-limit, min(limit, u))


@PROPERTY
@given(
    split=splits(),
    frac=st.floats(min_value=-1.0, max_value=1.0),
    e0=error_value,
    e1=error_value,
    e2=error_value,
)
def test_sum_is_u_and_no_motor_exceeds_its_limit(
    split: CnSplit, frac: float, e0: float, e1: float, e2: float
) -> None:
    u = frac * split.u_limit_nm
    ta, tb, f = split.split(u, e0, e1, e2)
    tmax = split.torque_max_nm
    assert math.isclose(ta + tb, u, rel_tol=1e-15, abs_tol=1e-15 * tmax)
    assert abs(ta) <= tmax and abs(tb) <= tmax
    assert 0.0 <= f <= split.config.eps_bw
    # the final per-motor guard never acts when u was within u_limit
    assert ta == 0.5 * (u + f) and tb == 0.5 * (u - f)


@PROPERTY
@given(split=splits(), u=any_float, e0=error_value, e1=error_value, e2=error_value)
def test_any_input_gives_finite_torques_within_limits(
    split: CnSplit, u: float, e0: float, e1: float, e2: float
) -> None:
    ta, tb, f = split.split(u, e0, e1, e2)
    tmax = split.torque_max_nm
    assert all(math.isfinite(t) for t in (ta, tb, f))
    assert abs(ta) <= tmax and abs(tb) <= tmax
    if not math.isfinite(u):
        assert (ta, tb, f) == (0.0, 0.0, 0.0)
    else:
        # huge u is clipped to ±u_limit before splitting; the guard is still not needed
        uc = clip(u, split.u_limit_nm)
        assert ta == 0.5 * (uc + f) and tb == 0.5 * (uc - f)


@pytest.mark.parametrize("form", FORMS)
@pytest.mark.parametrize("tmax", [0.5, 1e-3, 3.0, 0.1 + 0.2])
@pytest.mark.parametrize("eps_frac", [0.1, 0.5, 0.999999, 1.0 - 2.0**-52])
def test_guard_not_needed_at_the_edge_of_u_limit(form: str, tmax: float, eps_frac: float) -> None:
    split = CnSplit(SplitConfig(form=form, eps_bw=eps_frac * 2.0 * tmax), tmax)  # type: ignore[arg-type]
    lim = split.u_limit_nm
    assert lim <= 2.0 * tmax - split.config.eps_bw + 4 * math.ulp(2.0 * tmax)
    for u in (lim, -lim, 1e9, -1e9):
        ta, tb, f = split.split(u, 0.0, 0.0, 0.0)
        uc = clip(u, lim)
        assert 0.5 * (uc + f) <= tmax and 0.5 * (uc - f) >= -tmax
        assert (ta, tb) == (0.5 * (uc + f), 0.5 * (uc - f))


@pytest.mark.parametrize("eps_bw", [0.06, 0.062, 0.064, 0.066, 0.068, 0.07])
def test_u_limit_is_lowered_where_rounding_would_overshoot(eps_bw: float) -> None:
    tmax = 0.3
    naive = 2.0 * tmax - eps_bw
    assert 0.5 * (naive + eps_bw) > tmax  # the plain formula would need the guard here
    split = CnSplit(SplitConfig(form="constant", eps_bw=eps_bw), tmax)
    assert split.u_limit_nm == math.nextafter(naive, 0.0)
    ta, tb, f = split.split(1.0, 0.0, 0.0, 0.0)
    assert ta == 0.5 * (split.u_limit_nm + f) <= tmax
    assert tb == 0.5 * (split.u_limit_nm - f)


@pytest.mark.parametrize("form", FORMS)
def test_full_preload_at_zero_error(form: str) -> None:
    split = CnSplit(SplitConfig(form=form, eps_bw=0.05), TAU_MAX)  # type: ignore[arg-type]
    ta, tb, f = split.split(0.0, 0.0, 0.0, 0.0)
    assert ta == 0.025 and tb == -0.025 and f == 0.05
    assert split.u_limit_nm == pytest.approx(2.0 * TAU_MAX - 0.05, rel=1e-15)


@pytest.mark.parametrize("form", ["cosine", "linear"])
@pytest.mark.parametrize("e_tilde_factor", [1.0, 1.0000001, 2.0, 1e6])
def test_in_step_above_threshold(form: str, e_tilde_factor: float) -> None:
    split = CnSplit(SplitConfig(form=form, eps_th=5e-4, derivatives=(0, 1, 2)), TAU_MAX)  # type: ignore[arg-type]
    for u in (0.3, -0.7, 0.0):
        for errors in ((5e-4 * e_tilde_factor, 0.0, 0.0), (0.0, -5e-4 * e_tilde_factor, 1e-9)):
            ta, tb, f = split.split(u, *errors)
            assert abs(f) <= 1e-15 * 0.05
            assert ta == pytest.approx(u / 2, abs=1e-17) and tb == pytest.approx(u / 2, abs=1e-17)


def test_constant_form_keeps_full_preload() -> None:
    split = CnSplit(SplitConfig(form="constant", eps_bw=0.05), TAU_MAX)
    for errors in ((0.0, 0.0, 0.0), (1.0, 2.0, 3.0), (math.inf, math.nan, -math.inf)):
        ta, tb, f = split.split(0.2, *errors)
        assert f == 0.05
        assert ta == pytest.approx(0.125, rel=1e-15) and tb == pytest.approx(0.075, rel=1e-15)


@pytest.mark.parametrize("form", ["cosine", "linear"])
def test_f_continuous_and_monotone(form: str) -> None:
    eps_th, eps_bw = 5e-4, 0.05
    split = CnSplit(SplitConfig(form=form, eps_th=eps_th, eps_bw=eps_bw), TAU_MAX)  # type: ignore[arg-type]
    n = 20000
    grid = [2.0 * eps_th * k / n for k in range(n + 1)]
    values = [split.preload(e, 0.0, 0.0) for e in grid]
    assert values[0] == eps_bw and values[-1] == 0.0
    for previous, current in itertools.pairwise(values):
        assert current <= previous
    # continuity: the largest jump between neighbours is of the order of the slope·step
    step = grid[1]
    max_slope = (math.pi / 2 if form == "cosine" else 1.0) * eps_bw / eps_th
    assert max(p - c for p, c in itertools.pairwise(values)) <= 1.01 * max_slope * step
    # no jump at the threshold either
    assert split.preload(eps_th * (1 - 1e-12), 0.0, 0.0) <= 1e-9 * eps_bw


def slope(split: CnSplit, e: float, h: float) -> float:
    return (split.preload(e + h, 0.0, 0.0) - split.preload(max(e - h, 0.0), 0.0, 0.0)) / (
        e + h - max(e - h, 0.0)
    )


def test_cosine_has_zero_slope_at_both_ends_linear_does_not() -> None:
    eps_th, eps_bw = 5e-4, 0.05
    cosine = CnSplit(SplitConfig(form="cosine", eps_th=eps_th, eps_bw=eps_bw), TAU_MAX)
    linear = CnSplit(SplitConfig(form="linear", eps_th=eps_th, eps_bw=eps_bw), TAU_MAX)
    full = eps_bw / eps_th  # the linear form's slope magnitude
    h = 1e-6 * eps_th
    assert abs(slope(cosine, 0.0, h)) <= 1e-5 * full
    assert abs(slope(cosine, eps_th, h)) <= 1e-5 * full
    assert abs(slope(cosine, 0.5 * eps_th, h)) == pytest.approx(math.pi / 2 * full, rel=1e-6)
    assert slope(linear, 0.0, h) == pytest.approx(-full, rel=1e-6)
    assert slope(linear, 0.5 * eps_th, h) == pytest.approx(-full, rel=1e-6)


@pytest.mark.parametrize("form", FORMS)
@pytest.mark.parametrize("config", [{"enabled": False}, {"eps_bw": 0.0}])
def test_disabled_or_zero_preload_is_exactly_half(form: str, config: dict[str, Any]) -> None:
    split = CnSplit(SplitConfig(form=form, **config), TAU_MAX)  # type: ignore[arg-type]
    assert split.u_limit_nm == 2.0 * TAU_MAX
    for u in (0.0, 0.3, -0.123456789, 1.0, -1.0):
        for errors in ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0)):
            assert split.split(u, *errors) == (u / 2, u / 2, 0.0)
    assert split.split(5.0, 0.0, 0.0, 0.0) == (TAU_MAX, TAU_MAX, 0.0)
    assert split.split(-5.0, 0.0, 0.0, 0.0) == (-TAU_MAX, -TAU_MAX, 0.0)


@pytest.mark.parametrize("form", ["cosine", "linear"])
@pytest.mark.parametrize("derivatives", [(0,), (1,), (2,), (0, 1), (0, 2), (1, 2), (0, 1, 2)])
def test_errors_outside_the_derivative_set_have_no_effect(
    form: str, derivatives: tuple[int, ...]
) -> None:
    weights = (2.0, 0.5, 10.0)
    eps_th = 1e-3
    split = CnSplit(
        SplitConfig(form=form, derivatives=derivatives, weights=weights, eps_th=eps_th),  # type: ignore[arg-type]
        TAU_MAX,
    )
    small = 0.3 * eps_th
    for order in range(3):
        errors = [0.0, 0.0, 0.0]
        for wild in (1e6, math.nan, math.inf, small * weights[order]):
            errors[order] = wild
            measured = split.error_measure(*errors)
            f = split.split(0.1, *errors)[2]
            if order not in derivatives:
                assert measured == 0.0 and f == 0.05
            elif wild == small * weights[order]:
                # the weight scales the error: |e|/w = 0.3·eps_th
                assert measured == pytest.approx(small, rel=1e-15)
                assert f == pytest.approx(expected_f(form, small, eps_th, 0.05), rel=1e-12)
            else:
                assert measured == math.inf or measured == 1e6 / weights[order]
                assert f == 0.0


def expected_f(form: str, e_tilde: float, eps_th: float, eps_bw: float) -> float:
    """docs/model.md §2's preload, written out independently of the module."""
    if e_tilde > eps_th:
        return 0.0
    if form == "cosine":
        return eps_bw / 2 * (1 + math.cos(math.pi * e_tilde / eps_th))
    return eps_bw * (1 - e_tilde / eps_th)


def test_error_measure_is_the_weighted_max() -> None:
    split = CnSplit(SplitConfig(weights=(1e-3, 1e-2, 1.0), derivatives=(0, 1, 2)), TAU_MAX)
    assert split.error_measure(2e-7, -3e-6, 1e-4) == pytest.approx(3e-4, rel=1e-15)
    assert split.error_measure(-5e-7, 1e-6, 1e-4) == pytest.approx(5e-4, rel=1e-15)
    assert split.error_measure(0.0, 0.0, -7e-4) == pytest.approx(7e-4, rel=1e-15)
    assert split.error_measure(math.nan, 0.0, 0.0) == math.inf
    assert split.error_measure(0.0, 0.0, -math.inf) == math.inf


def test_cosine_values() -> None:
    split = CnSplit(SplitConfig(eps_th=1e-3, eps_bw=0.04, derivatives=(0, 1, 2)), TAU_MAX)
    assert split.preload(0.5e-3, 0.0, 0.0) == pytest.approx(0.02, rel=1e-12)
    assert split.preload(0.25e-3, 0.0, 0.0) == pytest.approx(0.02 * (1 + math.sqrt(0.5)), rel=1e-12)
    linear = CnSplit(
        SplitConfig(form="linear", eps_th=1e-3, eps_bw=0.04, derivatives=(0, 1, 2)), TAU_MAX
    )
    assert linear.preload(0.25e-3, 0.0, 0.0) == pytest.approx(0.03, rel=1e-12)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"eps_th": 0.0}, "eps_th"),
        ({"eps_th": -1.0}, "eps_th"),
        ({"eps_th": math.nan}, "eps_th"),
        ({"eps_th": math.inf}, "eps_th"),
        ({"eps_th": "1e-3"}, "eps_th"),
        ({"eps_bw": -0.01}, "eps_bw"),
        ({"eps_bw": math.nan}, "eps_bw"),
        ({"eps_bw": math.inf}, "eps_bw"),
        ({"derivatives": (0, 3)}, "derivatives"),
        ({"derivatives": (-1,)}, "derivatives"),
        ({"derivatives": ()}, "derivatives"),
        ({"derivatives": (1, 1)}, "derivatives"),
        ({"derivatives": (2, 0)}, "derivatives"),
        ({"derivatives": (True,)}, "derivatives"),
        ({"derivatives": (1.0,)}, "derivatives"),
        ({"derivatives": 1}, "derivatives"),
        ({"weights": (1.0, 1.0)}, "weights"),
        ({"weights": (1.0, 1.0, 1.0, 1.0)}, "weights"),
        ({"weights": (1.0, 0.0, 1.0)}, "weights[1]"),
        ({"weights": (1.0, 1.0, -2.0)}, "weights[2]"),
        ({"weights": (math.nan, 1.0, 1.0)}, "weights[0]"),
        ({"weights": (1.0, math.inf, 1.0)}, "weights[1]"),
        ({"form": "sine"}, "form"),
        ({"form": "Cosine"}, "form"),
        ({"reference": "move"}, "reference"),
        ({"enabled": 1}, "enabled"),
    ],
)
def test_bad_configs_name_the_field(kwargs: dict[str, Any], field: str) -> None:
    with pytest.raises(ConfigError) as info:
        SplitConfig(**kwargs)
    assert str(info.value).startswith(field)


@pytest.mark.parametrize(
    ("eps_bw", "tmax", "field"),
    [
        (1.0, 0.5, "eps_bw"),
        (1.5, 0.5, "eps_bw"),
        (0.05, 0.0, "torque_max_nm"),
        (0.05, -1.0, "torque_max_nm"),
        (0.05, math.nan, "torque_max_nm"),
        (0.05, math.inf, "torque_max_nm"),
    ],
)
def test_bad_limits_name_the_field(eps_bw: float, tmax: float, field: str) -> None:
    with pytest.raises(ConfigError) as info:
        CnSplit(SplitConfig(eps_bw=eps_bw), tmax)
    message = str(info.value)
    assert message.startswith(field)
    if field == "eps_bw":
        assert "< 2·torque_max_nm = 1.0" in message and repr(eps_bw) in message


def test_messages_state_range_and_value() -> None:
    with pytest.raises(ConfigError, match=r"^eps_th must be > 0, got -1\.0$"):
        SplitConfig(eps_th=-1.0)
    with pytest.raises(ConfigError, match=r"^eps_bw must be ≥ 0 N·m, got -0\.5$"):
        SplitConfig(eps_bw=-0.5)


def test_lists_and_ints_are_normalised() -> None:
    config = SplitConfig(derivatives=[0, 2], weights=[1, 2, 3], eps_th=1, eps_bw=0)  # type: ignore[arg-type]
    assert config.derivatives == (0, 2)
    assert config.weights == (1.0, 2.0, 3.0)
    assert isinstance(config.eps_th, float) and isinstance(config.eps_bw, float)
    assert SplitConfig(reference="trajectory").reference == "trajectory"
