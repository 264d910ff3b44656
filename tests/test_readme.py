"""The README's worked examples, read from README.md and run: what they show is what the
commands print (the real-time factor of ``dmcd simulate`` excepted: a measurement)."""

from __future__ import annotations

import json
import math
import re

import pytest

from dmcd import cli
from dmcd.schema import Config
from dmcd.trajectory import Limits, plan
from tests import readme

FIG3_LIMITS = Limits(0.04, 0.02, 0.03, 0.1)


def output(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    assert cli.main(list(argv)) == 0
    return capsys.readouterr().out


def test_the_plan_summary_is_what_dmcd_plan_prints(capsys: pytest.CaptureFixture[str]) -> None:
    shown = readme.code_block_after("Without `--json` it prints a short summary")
    assert shown.startswith("$ dmcd plan\n")
    assert output(capsys, "plan") == shown.removeprefix("$ dmcd plan\n")


def test_the_1_mm_json_example_is_what_dmcd_plan_prints(capsys: pytest.CaptureFixture[str]) -> None:
    marker = "A 1 mm move, `dmcd plan --from 0 --to 0.001 --json --samples 3`"
    assert marker in readme.text()
    shown = json.loads(readme.code_block_after(marker))
    printed = output(capsys, "plan", "--from", "0", "--to", "0.001", "--json", "--samples", "3")
    assert json.loads(printed) == shown  # every float exactly as printed there


def test_the_profile_durations_table() -> None:
    rows = readme.table("| move | seed | optimal | saved |")
    moves = {"Figure 3": (0.05, 0.10), "1 mm": (0.0, 0.001)}
    assert len(rows) == len(moves)
    for cells, (x0, x1) in zip(rows, moves.values(), strict=True):
        seed = plan(x0, x1, FIG3_LIMITS, profile="seed").duration
        optimal = plan(x0, x1, FIG3_LIMITS).duration
        assert readme.shown(seed, readme.numbers(cells[1])[0]), (cells, seed)
        assert readme.shown(optimal, readme.numbers(cells[2])[0]), (cells, optimal)
        assert readme.shown(100 * (1 - optimal / seed), readme.numbers(cells[3])[0]), cells


def test_the_simulate_example_is_what_dmcd_simulate_prints(
    capsys: pytest.CaptureFixture[str],
) -> None:
    marker = "Every error is judged on the plant's **true** cart position"
    shown = readme.code_block_after(marker).splitlines()
    assert shown[0] == "$ dmcd simulate --move 0.1"
    printed = output(capsys, "simulate", "--move", "0.1").splitlines()
    assert len(printed) == len(shown) - 1
    for want, got in zip(shown[1:], printed, strict=True):
        if want.startswith("cycles"):  # "5199 (7.0× real time)": the speed is measured
            pattern = re.escape(want.split("(")[0]) + r"\([\d.]+× real time\)"
            assert re.fullmatch(pattern, got), (want, got)
        else:
            assert got == want


def test_the_defaults_the_readme_explains() -> None:
    """ "How the defaults were chosen" and the results' bullets name these settings."""
    c = Config()
    vel = c.controller.cascade.vel
    assert (c.controller.cascade.pos_kp, vel.kp, vel.ki) == (60.0, 1200.0, 3.6e4)
    assert round(8e4 / vel.ki, 1) == 2.2  # the windup scenarios' "2.2× the tuned value"
    assert (c.observer.kind, c.observer.velocity_filter_hz) == ("difference", 200.0)
    assert c.observer.bandwidth_hz == 30.0  # the α-β-γ's, in the ppipi scenario
    assert (tuple(c.split.derivatives), c.split.eps_th, c.split.eps_bw) == ((0,), 1e-3, 0.05)
    assert c.controller.compliance_m_per_n == 5e-7
    assert c.plant.contact_stiffness_n_per_m == 1e6
    sch = c.controller.schedule  # "the velocity gain ×0.1 within 0.3 µm of the target"
    assert sch.enabled is True and sch.drop_velocity_error is False
    assert (sch.near_position_m, sch.near_pos_scale, sch.near_vel_scale) == (3e-7, 1.0, 0.1)
    hold = c.controller.hold  # "a triangle of 8 cycles ... within 10 µm ... at 200 N/s"
    assert (hold.enabled, hold.period_cycles, hold.sweep_counts) == (True, 8, 1)
    assert (hold.near_m, hold.friction_skip_n_per_s) == (1e-5, 200.0)
    # "the Stribeck slope (≈ 1700 N·s/m of negative damping just above v = 0)": the
    # steepest fall of (F_s − F_c)·exp(−(v/v_s)²), at v = v_s/√2, less the viscous slope
    p = c.plant
    slope = (p.static_n - p.coulomb_n) * math.sqrt(2 / math.e) / p.stribeck_velocity_m_s
    assert round(slope - p.viscous_ns_per_m, -2) == 1700
    assert round(p.reflected_mass_kg, 6) == 2.5  # "two 2.5 kg motors"
