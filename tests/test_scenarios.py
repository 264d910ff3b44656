"""The seed's claims on the reference cart, judged on the plant's true cart position.

Each test runs named scenarios (``dmcd.runtime.scenarios``, the README's table) in
lockstep; the figures in the README come from ``python bench/scenario_report.py``.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path
from typing import Any

import pytest

from dmcd.config import apply_overrides, load_yaml
from dmcd.errors import ConfigError
from dmcd.runtime.scenarios import SCENARIOS
from dmcd.runtime.simulate import SimulationResult, simulate
from dmcd.schema import Config

UM = 1e-6


FINE = 64
"""Plant substeps of the finer check: 4× the default's resolution of the contacts."""


Run = tuple[int, str]
"""(plant substeps, 0 = the default; drives.bus)."""


@cache
def result(name: str, run: Run = (0, "virtual")) -> SimulationResult:
    substeps, bus = run
    sets = [f"plant.substeps={substeps}"] if substeps else []
    if "drives.bus=direct" not in SCENARIOS[name].overrides:
        sets.append(f"drives.bus={bus}")
    return SCENARIOS[name].run(apply_overrides(Config(), sets))


def metrics(name: str, run: Run = (0, "virtual")) -> dict[str, Any]:
    return result(name, run).metrics


RESOLUTIONS = pytest.mark.parametrize(
    "sub",
    [(0, "virtual"), (FINE, "virtual"), (0, "direct"), (FINE, "direct")],
    ids=["can", f"can-{FINE}-substeps", "direct", f"direct-{FINE}-substeps"],
)
"""Every claim over the CAN bus (the default) and the direct backend, at the default plant
resolution and at 4× finer contacts."""


@RESOLUTIONS
def test_split_settles_within_3_um_and_stays(sub: Run) -> None:
    m = metrics("split", sub)
    assert m["settle_time"] is not None  # within simulation.settle_tolerance_m = 3 µm
    assert Config().simulation.settle_tolerance_m == pytest.approx(3 * UM)
    assert abs(m["final_error"]) <= 3 * UM
    assert m["rms_error_standstill"] <= 2 * UM
    assert m["max_error_standstill"] <= 3 * UM


@RESOLUTIONS
def test_without_the_split_the_cart_ends_at_least_10x_further_off(sub: Run) -> None:
    split, bare = metrics("split", sub), metrics("no-split", sub)
    assert bare["settle_time"] is None
    # the cart stays wherever static friction caught it inside the 0.2 mm gap
    assert abs(bare["final_error"]) >= 10 * max(abs(split["final_error"]), 3 * UM)
    assert bare["rms_error_standstill"] >= 10 * split["rms_error_standstill"]


@pytest.mark.parametrize("x1", [0.0501, 0.055, 0.08, 0.15, 0.049, 0.0, -0.05])
@pytest.mark.parametrize("substeps", [16, FINE])
def test_split_accuracy_holds_for_other_moves_and_finer_physics(x1: float, substeps: int) -> None:
    """Both directions, 0.1 mm to 0.1 m, and the plant at 4× the contact resolution
    (direct backend: the CAN runs of the claims above cover the bus)."""
    config = apply_overrides(Config(), [f"plant.substeps={substeps}", "drives.bus=direct"])
    m = simulate(config, x1, 0.05).metrics
    assert m["settle_time"] is not None, m
    assert abs(m["final_error"]) <= 3 * UM
    assert m["rms_error_standstill"] <= 2 * UM


@RESOLUTIONS
def test_with_a_high_i_gain_plain_pi_diverges_and_conditioned_settles(sub: Run) -> None:
    """The seed's Figure 6 case: high I gain, a third-order move that asks more than the
    motors give. Plain PI winds up and its oscillation grows; conditioned settles."""
    plain, cond = metrics("windup-plain", sub), metrics("windup-conditioned", sub)
    # the move saturates the drives: u sits at the split's lowered limit
    u_limit = 2 * Config().drives.torque_max_nm - Config().split.eps_bw
    run = result("windup-plain", sub)
    u = [row[run.columns.index("u")] for row in run.rows]
    assert max(abs(x) for x in u) == pytest.approx(u_limit, rel=1e-9)
    assert Config().simulation.settle_tolerance_m == pytest.approx(3 * UM)
    band = SCENARIOS["windup-plain"].config().simulation.settle_tolerance_m
    assert band == pytest.approx(50 * UM)
    assert plain["settle_time"] is None  # not even within the 50 µm band
    assert plain["overshoot"] > 0.1  # the oscillation grows to decimetres
    assert cond["settle_time"] is not None and cond["settle_time"] < 0.2
    assert cond["overshoot"] < 0.05 * plain["overshoot"]
    assert abs(cond["final_error"]) <= 3 * UM


@RESOLUTIONS
def test_with_a_milder_i_gain_conditioned_settles_faster_with_less_overshoot(sub: Run) -> None:
    """Where plain PI still settles: conditioned is faster and overshoots about half as much
    (1.6-1.7x faster here: the issue's 2x is met only where plain PI diverges, README)."""
    plain, cond = metrics("windup-mild-plain", sub), metrics("windup-mild-conditioned", sub)
    assert plain["settle_time"] is not None and cond["settle_time"] is not None
    assert plain["settle_time"] >= 1.5 * cond["settle_time"]
    assert cond["overshoot"] <= 0.6 * plain["overshoot"]


@RESOLUTIONS
def test_split_needs_less_energy_than_a_constant_preload_at_equal_accuracy(sub: Run) -> None:
    split, constant = metrics("split", sub), metrics("constant-preload", sub)
    assert split["duration"] == constant["duration"]
    assert split["simulated_s"] == pytest.approx(split["duration"] + 1.0, abs=2e-3)
    assert split["energy"] < 0.5 * constant["energy"]
    for m in (split, constant):  # equal accuracy: both hold the 3 µm tolerance at the end
        assert m["settle_time"] is not None
        assert m["max_error_standstill"] <= 3 * UM


@RESOLUTIONS
def test_split_against_the_trajectory_keeps_the_motors_opposed_and_spends_as_much(
    sub: Run,
) -> None:
    """SPEC §2: measured against the moving reference, the split is a permanent preload."""
    against_traj = metrics("split-vs-trajectory", sub)
    constant = metrics("constant-preload", sub)
    assert against_traj["energy"] == pytest.approx(constant["energy"], rel=0.05)


@RESOLUTIONS
def test_ppipi_with_the_observer_positions_and_tracks_like_ppi(sub: Run) -> None:
    ppi, ppipi = metrics("split", sub), metrics("ppipi", sub)
    assert ppipi["settle_time"] is not None
    assert abs(ppipi["final_error"]) <= 3 * UM
    assert ppipi["rms_error_standstill"] <= 2 * UM
    # tracking as the controller sees it (the motor encoders): no worse than P-PI
    assert ppipi["rms_following_error_measured"] <= ppi["rms_following_error_measured"]


@RESOLUTIONS
def test_ffpid_holds_the_target_to_micrometres(sub: Run) -> None:
    m = metrics("ffpid", sub)
    assert m["settle_time"] is not None
    assert abs(m["final_error"]) <= 3 * UM and m["rms_error_standstill"] <= 2 * UM


@RESOLUTIONS
def test_the_seed_schedule_ends_further_off_than_none(sub: Run) -> None:
    """Why the schedule is off by default: ×1/100 starves the integrator (README)."""
    scheduled, plain = metrics("schedule", sub), metrics("split", sub)
    assert metrics("schedule", sub)["zone_switches"] >= 1
    assert abs(scheduled["final_error"]) > 2 * abs(plain["final_error"])


@RESOLUTIONS
def test_a_linear_scale_sees_the_cart_through_the_backlash_without_a_preload(sub: Run) -> None:
    m = metrics("linear-scale", sub)
    assert m["settle_time"] is not None
    assert abs(m["final_error"]) <= 1 * UM
    assert m["rms_error_standstill"] <= 1 * UM


def test_position_source_scale_needs_a_scale_and_the_direct_backend() -> None:
    with pytest.raises(ConfigError, match=r"drives\.linear_scale_resolution_m"):
        apply_overrides(Config(), ["controller.position_source=scale", "drives.bus=direct"])
    with pytest.raises(ConfigError, match=r"drives\.bus: direct"):
        apply_overrides(
            Config(), ["controller.position_source=scale", "drives.linear_scale_resolution_m=1e-7"]
        )


def test_config_sim_yaml_spells_out_the_defaults() -> None:
    path = Path(__file__).resolve().parent.parent / "config" / "sim.yaml"
    assert load_yaml(Config, path) == Config()


def test_config_cart_yaml_is_the_real_cart_on_socketcan() -> None:
    from dmcd.drives.epos3 import DriveSetupError
    from dmcd.runtime.backends import open_backend

    path = Path(__file__).resolve().parent.parent / "config" / "cart.yaml"
    cart = load_yaml(Config, path)
    assert cart.drives.bus == "socketcan" and cart.drives.channel == "can0"
    assert cart.daemon.socket_path == "/run/dmcd/dmcd.sock"
    assert cart.controller == Config().controller  # the simulated cart's gains to start
    # never can0: on the cart's PC it is up, and this would set up and enable the real
    # drives. No Linux interface name holds a '/' (the kernel's dev_valid_name refuses it):
    # opening it fails on any machine, with what to do, naming it
    nowhere = apply_overrides(cart, ["drives.channel=dmcd/none"])
    with pytest.raises(DriveSetupError, match=r"socketcan interface 'dmcd/none'.*ip link set"):
        open_backend(nowhere, 0.0)
    with pytest.raises(ConfigError, match="dmcd simulate needs the simulated cart"):
        simulate(cart, 0.1, 0.05)
