"""The standstill hold's friction skip under a steady load on the cart (an inclined axis,
cable drag, a process force).

The skip steps the integrator across the band of forces that leave an unloaded cart stuck
in friction. A load shifts that band, and a skip that does not know it drains the force
that holds the cart: it slips, tens of µm at a time, and cycles there and back. So the
skip stands down for the rest of the target when the integrator holds more than 2×
Coulomb as the window first fills, which no unloaded cart stuck in friction needs. A
load under that is not seen: 3 N still cycles (28 µm peak to peak; README, the
standstill hold). The load is emulated by an equal extra torque on both motors, which
reaches the cart as 2·τ·n/r through the contacts; the loop's belief then misses that
force's deflection (L/2k: 4 µm at 8 N), so these tests judge how still the true cart
stands, not where.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import pytest

from dmcd.config import apply_overrides
from dmcd.control import loop
from dmcd.plant import cart as plant_cart
from dmcd.runtime.simulate import simulate
from dmcd.schema import Config

X0_M, X1_M = 0.005, 0.0501


@pytest.fixture
def load_n(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> Iterator[float]:
    load: float = request.param
    p = Config().plant
    extra_nm = load / (2.0 * p.gear_ratio / p.pinion_radius_m)
    step = plant_cart.Cart.step

    def loaded(self: plant_cart.Cart, tau_a: float, tau_b: float, period_s: float) -> None:
        step(self, tau_a + extra_nm, tau_b + extra_nm, period_s)

    monkeypatch.setattr(plant_cart.Cart, "step", loaded)
    yield load


def standstill_spread_um(overrides: list[str]) -> float:
    """Peak-to-peak of the true cart from 0.3 s after the move to 3 s after it (µm)."""
    config = apply_overrides(Config(), ["drives.bus=direct", "simulation.after_move_s=3",
                                        *overrides])  # fmt: skip
    result = simulate(config, X1_M, X0_M)
    it, ix = result.columns.index("t"), result.columns.index("x_true")
    after = result.trajectory.duration + 0.3
    xs = [row[ix] for row in result.rows if row[it] >= after]
    return (max(xs) - min(xs)) / 1e-6


@pytest.mark.parametrize("load_n", [-8.0, 8.0, 15.0, -15.0], indirect=True)
def test_a_loaded_cart_stands_still_under_the_hold(load_n: float) -> None:
    # before the skip stood down: 45, 48, 45 and 0 µm peak to peak, cycling
    spread = standstill_spread_um([])
    print(f"load {load_n:+.0f} N: the true cart within {spread:.2f} µm peak to peak")
    assert spread < 5.0, spread


@pytest.mark.parametrize("load_n", [15.0], indirect=True)
def test_without_the_stand_down_the_skip_cycles_a_loaded_cart(
    load_n: float, monkeypatch: pytest.MonkeyPatch
) -> None:
    """What the stand-down prevents: the skip left on."""
    monkeypatch.setattr(loop, "SKIP_LOAD_COULOMBS", math.inf)
    assert standstill_spread_um([]) > 20.0


@pytest.mark.parametrize("load_n", [0.0], indirect=True)
def test_an_unloaded_cart_keeps_the_skip_and_its_micrometre(load_n: float) -> None:
    config = apply_overrides(Config(), ["drives.bus=direct"])
    assert abs(simulate(config, X1_M, X0_M).metrics["final_error"]) < 1e-6
