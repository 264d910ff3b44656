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
from dmcd.runtime.scenarios import FIG3, SCENARIOS
from dmcd.runtime.simulate import SimulationResult, simulate
from dmcd.schema import Config
from tests import readme

UM = 1e-6


FINE = 64
"""Plant substeps of the finer check: 4× the default's resolution of the contacts."""


Run = tuple[int, str]
"""(plant substeps, 0 = the default; drives.bus)."""


def result(name: str, run: Run = (0, "virtual")) -> SimulationResult:
    substeps, bus = run
    if "drives.bus=direct" in SCENARIOS[name].overrides:
        bus = "direct"  # one run, however it is asked for
    return _result(name, substeps, bus)


@cache
def _result(name: str, substeps: int, bus: str) -> SimulationResult:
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


SPLIT_ACCURACY = readme.table("| x1 [m] | 16 substeps (default) | 64 substeps |")
"""The README's split-accuracy table: x1, then (final error / rms) at 16 and at 64 substeps."""


@pytest.mark.parametrize(
    ("row", "column"),
    [(row, column) for row in range(len(SPLIT_ACCURACY)) for column in (1, 2)],
    ids=[f"{r[0]}-{s}-substeps" for r in SPLIT_ACCURACY for s in (16, FINE)],
)
def test_split_accuracy_holds_for_other_moves_and_finer_physics(row: int, column: int) -> None:
    """The README's split-accuracy table, over CAN: moves from 0.05 m in both directions,
    0.1 mm to 0.1 m, at the default plant resolution and at 4× finer contacts; every final
    error within ±2.0 µm as the README says, and every cell as printed."""
    cells = SPLIT_ACCURACY[row]
    x1, substeps = float(cells[0]), (16, FINE)[column - 1]
    assert Config().plant.substeps == 16
    if x1 == FIG3[1]:  # the Figure 3 move: the claims' own run
        m = metrics("split", (0 if substeps == 16 else substeps, "virtual"))
    else:
        config = apply_overrides(Config(), [f"plant.substeps={substeps}", "drives.bus=virtual"])
        m = simulate(config, x1, FIG3[0]).metrics
    assert m["settle_time"] is not None, m
    assert abs(m["final_error"]) <= 2.0 * UM
    assert m["rms_error_standstill"] <= 2 * UM
    final, rms = readme.numbers(cells[column])
    assert readme.shown(m["final_error"] / UM, final), (m["final_error"] / UM, cells[column])
    assert readme.shown(m["rms_error_standstill"] / UM, rms), cells[column]


def test_split_accuracy_table_covers_both_directions_and_four_decades() -> None:
    moves = [float(cells[0]) - FIG3[0] for cells in SPLIT_ACCURACY]
    assert len(moves) == 11 and FIG3[1] - FIG3[0] in moves  # "10 other moves" and Figure 3
    assert min(abs(d) for d in moves) == pytest.approx(1e-4)
    assert max(abs(d) for d in moves) == pytest.approx(0.1)
    assert sum(d < 0 for d in moves) == 4 and sum(d > 0 for d in moves) == 7


RESULTS = readme.table("| scenario | settle | final error |")
"""The README's results table, one row per named scenario."""


def test_the_results_table_lists_every_scenario_once() -> None:
    assert [cells[0].strip("`") for cells in RESULTS] == list(SCENARIOS)


@pytest.mark.parametrize("cells", RESULTS, ids=[cells[0].strip("`") for cells in RESULTS])
def test_the_results_table_is_what_the_scenarios_give_over_can(cells: list[str]) -> None:
    """Every cell as printed (to its last digit), over CAN at the default 16 substeps, as
    ``python bench/scenario_report.py`` prints it (linear-scale: on the direct backend)."""
    name = cells[0].strip("`")
    m = metrics(name)
    band_um = SCENARIOS[name].config().simulation.settle_tolerance_m / UM
    settle, *rest = cells[1:]
    if band_um != 3.0:
        assert settle.endswith(f"({band_um:g} µm)"), settle
        settle = settle.rsplit("(", 1)[0].strip()
    if settle == "never":
        assert m["settle_time"] is None, m["settle_time"]
    else:
        assert m["settle_time"] is not None and settle.endswith(" s"), settle
        assert readme.shown(m["settle_time"], readme.numbers(settle)[0]), (m, settle)
    keys = [
        ("final_error", UM), ("rms_error_standstill", UM), ("overshoot", UM),
        ("rms_following_error", UM), ("rms_following_error_measured", UM), ("energy", 1.0),
        ("peak_torque", 1.0),
    ]  # fmt: skip
    figures = [f for cell in rest for f in readme.numbers(cell)]
    assert len(figures) == len(keys), rest
    for (key, unit), figure in zip(keys, figures, strict=True):
        assert readme.shown(m[key] / unit, figure), (name, key, m[key] / unit, figure)


def test_the_results_prose_figures() -> None:
    """The figures the README's results bullets derive from the table, and the ones at
    64 substeps, each to the digits printed there."""
    split, bare = metrics("split"), metrics("no-split")
    assert round(bare["final_error"] / UM, 1) == -95.9  # "ends −95.9 µm off"
    assert round(bare["final_error"] / split["final_error"], -2) == 7400  # "7400× further off"
    assert round(bare["final_error_measured"] / UM, 1) == 4.0  # "the encoders read +4.0 µm"
    fine = (FINE, "virtual")
    assert round(metrics("split", fine)["final_error"] / UM, 2) == -0.04  # "At 64 substeps"
    assert round(metrics("no-split", fine)["final_error"] / UM, 1) == -100.5
    assert round(metrics("schedule")["final_error"] / UM, 1) == -8.5
    assert round(metrics("schedule", fine)["final_error"] / UM, 1) == -2.3
    plain, cond = metrics("windup-plain"), metrics("windup-conditioned")
    assert round(plain["overshoot"], 2) == 0.23 and round(cond["overshoot"] * 1e3, 1) == 3.1
    mild, mild_cond = metrics("windup-mild-plain"), metrics("windup-mild-conditioned")
    assert round(mild["settle_time"] / mild_cond["settle_time"], 2) == 1.66  # "1.66× faster"
    assert round(mild["overshoot"] / mild_cond["overshoot"], 2) == 1.85  # "1.85× less"
    energy = split["energy"] / metrics("constant-preload")["energy"]
    assert round(energy, 2) == 0.30  # "ratio 0.30"
    # "asks 45 m/s² of a cart whose motors give 36.5": the split's lowered limit, 13 kg
    config, plant = Config(), Config().plant
    u_limit_nm = 2 * config.drives.torque_max_nm - config.split.eps_bw
    mass_kg = plant.mass_kg + 2 * plant.reflected_mass_kg
    assert round(u_limit_nm * plant.force_per_torque_n_per_nm / mass_kg, 1) == 36.5


def test_the_switching_table_gives_each_scenario_its_overrides() -> None:
    """Each row's command of the README's "Switching scenarios" runs that scenario."""
    rows = readme.table("| scenario | what it changes | command |")
    for cells in rows:
        command = cells[2].strip("`").replace("… ", "dmcd simulate --move 0.1 ")
        for name in (n.strip("` ") for n in cells[0].split(",")):
            scenario = SCENARIOS[name]
            if command.startswith("dmcd simulate --scenario "):
                assert command.split()[3] in SCENARIOS
                continue
            words = command.split()
            assert words[:4] == ["dmcd", "simulate", "--move", f"{scenario.x1_m:g}"], command
            assert scenario.x0_m == 0.05  # --from's default
            sets = [words[i + 1] for i, w in enumerate(words) if w == "--set"]
            assert sorted(sets) == sorted(scenario.overrides), (name, command)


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
    """docs/model.md §2: measured against the moving reference, the split is a permanent preload."""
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
    """Why the seed's schedule is not the default's: ×1/100 starves the integrator (README)."""
    scheduled, plain = metrics("schedule", sub), metrics("split", sub)
    assert metrics("schedule", sub)["zone_switches"] >= 1
    assert abs(scheduled["final_error"]) > 2 * abs(plain["final_error"])


@pytest.mark.parametrize(
    "sub", [(0, "direct"), (FINE, "direct")], ids=["direct", f"direct-{FINE}-substeps"]
)
def test_a_linear_scale_sees_the_cart_through_the_backlash_without_a_preload(sub: Run) -> None:
    """Two ways, not four: the scenario runs on the direct backend (no drive object carries
    a scale on the bus), as the README says."""
    assert "drives.bus=direct" in SCENARIOS["linear-scale"].overrides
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


def test_config_cart_yaml_is_the_seeds_cart_on_ethercat() -> None:
    from dmcd.drives.epos3 import DriveSetupError
    from dmcd.runtime.backends import open_backend

    path = Path(__file__).resolve().parent.parent / "config" / "cart.yaml"
    cart = load_yaml(Config, path)
    assert (cart.drives.bus, cart.drives.profile) == ("ethercat", "epos3-ethercat")
    assert cart.drives.channel == "enp2s0"  # a typical NIC name; the file says to set yours
    assert cart.daemon.socket_path == "/run/dmcd/dmcd.sock"
    assert cart.controller == Config().controller  # the simulated cart's gains to start
    # never the file's NIC: on the cart's PC it is the chain, and this would set up and
    # enable the real drives. A name no machine has (at most 15 characters, IFNAMSIZ):
    # opening it fails, naming it, before any frame could go out
    nowhere = apply_overrides(cart, ["drives.channel=dmcd-noif0"])
    with pytest.raises(
        DriveSetupError, match=r"drives.channel 'dmcd-noif0': cannot open the interface for "
        r"EtherCAT"
    ):  # fmt: skip
        open_backend(nowhere, 0.0)
    with pytest.raises(ConfigError, match=r"dmcd simulate needs the simulated cart: drives.bus "
                       r"ethercat is for dmcd run"):  # fmt: skip
        simulate(cart, 0.1, 0.05)


def test_config_cart_can_yaml_is_a_cart_on_socketcan() -> None:
    from dmcd.drives.epos3 import DriveSetupError
    from dmcd.runtime.backends import open_backend

    path = Path(__file__).resolve().parent.parent / "config" / "cart-can.yaml"
    cart = load_yaml(Config, path)
    assert cart.drives.bus == "socketcan" and cart.drives.channel == "can0"
    assert cart.daemon.socket_path == "/run/dmcd/dmcd.sock"
    assert cart.controller == Config().controller  # the simulated cart's gains to start
    # never can0: on the cart's PC it is up, and this would set up and enable the real
    # drives. No Linux interface name is longer than 15 characters (IFNAMSIZ 16 with its
    # NUL): opening this one fails on any machine, with what to do, naming it
    nowhere = apply_overrides(cart, ["drives.channel=dmcd-no-such-interface"])
    with pytest.raises(
        DriveSetupError, match=r"socketcan interface 'dmcd-no-such-interface'.*ip link set"
    ):
        open_backend(nowhere, 0.0)
    with pytest.raises(ConfigError, match="dmcd simulate needs the simulated cart"):
        simulate(cart, 0.1, 0.05)
