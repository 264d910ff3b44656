"""The seed's claims on the reference cart, judged on the plant's true cart position.

Each test runs named scenarios (``dmcd.runtime.scenarios``, the README's table) in
lockstep; the figures in the README come from ``python bench/scenario_report.py``.
"""

from __future__ import annotations

from functools import cache
from typing import Any

import pytest

from dmcd.config import apply_overrides
from dmcd.errors import ConfigError
from dmcd.runtime.scenarios import SCENARIOS
from dmcd.runtime.simulate import SimulationResult, simulate
from dmcd.schema import Config

UM = 1e-6


@cache
def result(name: str) -> SimulationResult:
    return SCENARIOS[name].run()


def metrics(name: str) -> dict[str, Any]:
    return result(name).metrics


def test_split_settles_within_3_um_and_stays() -> None:
    m = metrics("split")
    assert m["settle_time"] is not None  # within simulation.settle_tolerance_m = 3 µm
    assert Config().simulation.settle_tolerance_m == 3 * UM
    assert abs(m["final_error"]) <= 3 * UM
    assert m["rms_error_standstill"] <= 2 * UM
    assert m["max_error_standstill"] <= 3 * UM


def test_without_the_split_the_cart_ends_at_least_10x_further_off() -> None:
    split, bare = metrics("split"), metrics("no-split")
    assert bare["settle_time"] is None
    # the cart stays wherever static friction caught it inside the 0.2 mm gap
    assert abs(bare["final_error"]) >= 10 * max(abs(split["final_error"]), 3 * UM)
    assert bare["rms_error_standstill"] >= 10 * split["rms_error_standstill"]


@pytest.mark.parametrize("x1", [0.0501, 0.055, 0.08, 0.15, 0.049, 0.0, -0.05])
@pytest.mark.parametrize("substeps", [8, 32])
def test_split_accuracy_holds_for_other_moves_and_finer_physics(x1: float, substeps: int) -> None:
    """Both directions, 0.1 mm to 0.1 m, and the plant at 32 substeps (less numerical damping)."""
    config = apply_overrides(Config(), [f"plant.substeps={substeps}"])
    m = simulate(config, x1, 0.05).metrics
    assert m["settle_time"] is not None, m
    assert abs(m["final_error"]) <= 3 * UM
    assert m["rms_error_standstill"] <= 2 * UM


def test_conditioned_anti_windup_settles_2x_faster_with_smaller_overshoot() -> None:
    plain, cond = metrics("windup-plain"), metrics("windup-conditioned")
    # the move asks more than the motors give: u sits at the split's lowered limit
    u_limit = 2 * Config().drives.torque_max_nm - Config().split.eps_bw
    u = [row[result("windup-plain").columns.index("u")] for row in result("windup-plain").rows]
    assert max(abs(x) for x in u) == pytest.approx(u_limit, rel=1e-9)
    assert plain["settle_time"] is not None and cond["settle_time"] is not None
    assert plain["settle_time"] >= 2.0 * cond["settle_time"]
    assert cond["overshoot"] < plain["overshoot"]
    assert abs(cond["final_error"]) <= 10 * UM


def test_with_a_higher_i_gain_plain_pi_diverges_and_conditioned_still_settles() -> None:
    plain, cond = metrics("windup-plain-high"), metrics("windup-conditioned-high")
    assert plain["settle_time"] is None
    assert plain["overshoot"] > 0.1  # the oscillation grows to decimetres
    assert cond["settle_time"] is not None and cond["settle_time"] < 0.5
    assert cond["overshoot"] < 0.01 * plain["overshoot"]


def test_split_needs_less_energy_than_a_constant_preload_at_equal_accuracy() -> None:
    split, constant = metrics("split"), metrics("constant-preload")
    assert split["duration"] == constant["duration"]
    assert split["simulated_s"] == pytest.approx(split["duration"] + 1.0, abs=2e-3)
    assert split["energy"] < 0.5 * constant["energy"]
    for m in (split, constant):
        assert m["settle_time"] is not None
        assert m["rms_error_standstill"] <= 2 * UM


def test_split_against_the_trajectory_keeps_the_motors_opposed_and_spends_as_much() -> None:
    """SPEC §2: measured against the moving reference, the split is a permanent preload."""
    against_traj, constant = metrics("split-vs-trajectory"), metrics("constant-preload")
    assert against_traj["energy"] == pytest.approx(constant["energy"], rel=0.05)


def test_ppipi_with_the_observer_positions_and_tracks_like_ppi() -> None:
    ppi, ppipi = metrics("split"), metrics("ppipi")
    assert ppipi["settle_time"] is not None
    assert abs(ppipi["final_error"]) <= 3 * UM
    assert ppipi["rms_error_standstill"] <= 2 * UM
    # tracking as the controller sees it (the motor encoders): no worse than P-PI
    assert ppipi["rms_following_error_measured"] <= 1.1 * ppi["rms_following_error_measured"]


def test_the_alternative_schemes_hold_the_target_to_micrometres() -> None:
    for name in ("ffpid", "schedule"):
        m = metrics(name)
        assert abs(m["final_error"]) <= 5 * UM, name
        assert m["rms_error_standstill"] <= 5 * UM, name


def test_a_linear_scale_sees_the_cart_through_the_backlash_without_a_preload() -> None:
    m = metrics("linear-scale")
    assert m["settle_time"] is not None
    assert abs(m["final_error"]) <= 1 * UM
    assert m["rms_error_standstill"] <= 1 * UM


def test_position_source_scale_needs_a_scale() -> None:
    with pytest.raises(ConfigError, match=r"drives\.linear_scale_resolution_m"):
        apply_overrides(Config(), ["controller.position_source=scale"])
