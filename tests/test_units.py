"""dmcd.drives.units: the one place where SI meets the object dictionary's units."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dmcd.drives.units import INT16_MAX, Units
from dmcd.errors import ConfigError
from dmcd.schema import Config

UNITS = Config().drives.units()


def test_reference_cart_scales() -> None:
    assert UNITS.metres_per_count == pytest.approx(2 * math.pi * 0.01 / (5 * 8192))
    assert UNITS.rated_torque_mnm == 250
    assert UNITS.torque_to_permille(0.25) == 1000
    assert UNITS.torque_to_permille(-0.025) == -100  # the split's half preload
    assert UNITS.max_torque_permille(0.5) == 2000
    assert UNITS.torque_constant_unm_per_a == 25_000
    assert UNITS.torque_to_ma(0.05) == 2000


@settings(derandomize=True, max_examples=300)
@given(st.floats(-0.8, 0.8))  # within INT16 of both units (32.767 A × 0.025 N·m/A)
def test_torque_round_trips_within_half_a_unit(tau: float) -> None:
    permille = UNITS.torque_to_permille(tau)
    assert abs(UNITS.permille_to_torque(permille) - tau) <= 0.5e-3 * UNITS.rated_torque_nm + 1e-15
    ma = UNITS.torque_to_ma(tau)
    assert abs(UNITS.ma_to_torque(ma) - tau) <= 0.5e-3 * UNITS.torque_constant_nm_per_a + 1e-15


def test_rounding_is_symmetric_and_fields_never_overflow() -> None:
    half = 0.5e-3 * UNITS.rated_torque_nm
    assert UNITS.torque_to_permille(half) == 1 and UNITS.torque_to_permille(-half) == -1
    assert UNITS.torque_to_permille(1e9) == INT16_MAX
    assert UNITS.torque_to_permille(-1e9) == -INT16_MAX
    assert UNITS.torque_to_permille(math.inf) == INT16_MAX
    assert UNITS.torque_to_permille(math.nan) == 0


def test_counts_and_metres() -> None:
    assert UNITS.counts_to_m(8192 * 5) == pytest.approx(2 * math.pi * 0.01)
    x = 0.1
    n = UNITS.m_to_counts(x)
    assert UNITS.counts_to_m(n) <= x < UNITS.counts_to_m(n + 1)


def test_bad_scales_name_the_field() -> None:
    with pytest.raises(ConfigError, match=r"^rated_torque_nm"):
        Units(1e-6, 0.0, 0.05)
    with pytest.raises(ConfigError, match="0x6072"):
        UNITS.max_torque_permille(1e3)
