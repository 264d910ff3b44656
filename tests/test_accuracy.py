"""Micrometre positioning on every move (issue 15): the standstill hold, judged on truth.

Twenty seeded moves (``accuracy_moves``: anywhere in the travel, 0.1 mm to 0.2 m, both
directions) run over the virtual CAN bus in lockstep at the default 16 plant substeps and
at 64 (contacts resolved 4× finer), two processes at a time, each ending and staying
within 1 µm of the target on the true cart position. At 16 substeps each move also runs
with a constant preload (∫τ² must stay below it) and without the split (≥ 10× further
off). ``bench/accuracy_sweep.py`` runs the same moves (and four more); then the hold's
parts on their own: the dither's triangle, the window's mean, the torques' sum, and where
the hold is off.
"""

from __future__ import annotations

import math
import re
from concurrent.futures import ProcessPoolExecutor
from functools import cache
from typing import Any

import pytest

from dmcd.config import apply_overrides
from dmcd.control.loop import ControlLoop
from dmcd.control.vernier import HoldConfig, Vernier
from dmcd.errors import ConfigError
from dmcd.runtime.scenarios import ACCURACY_DISTANCE_M, ACCURACY_TRAVEL_M, accuracy_moves
from dmcd.runtime.simulate import build_loop, simulate
from dmcd.schema import Config
from dmcd.trajectory import plan

UM = 1e-6
MOVES = 20
SEED = 15
SUBSTEPS = (16, 64)

Job = tuple[float, float, int, str]
"""(x0, x1, plant substeps, variant: "" the defaults, "constant" preload, "bare" no split)."""

VARIANTS = {"": (), "constant": ("split.form=constant",), "bare": ("split.eps_bw=0",)}


def _run(job: Job) -> dict[str, Any]:
    x0, x1, substeps, variant = job
    sets = ["drives.bus=virtual", f"plant.substeps={substeps}", *VARIANTS[variant]]
    config = apply_overrides(Config(), sets)
    result = simulate(config, x1, x0)
    col = {name: i for i, name in enumerate(result.columns)}
    # what the controller believed at the end: its cart position (x − F/2k) over the window
    window = result.rows[-config.controller.hold.period_cycles :]
    c = config.controller.compliance_m_per_n * config.drives.mechanics().force_per_torque
    belief = sum(r[col["x"]] - c * r[col["u"]] - r[col["x_true"]] for r in window) / len(window)
    return {**result.metrics, "belief_error": belief}


def _jobs() -> list[Job]:
    moves = accuracy_moves(MOVES, SEED)
    jobs = [(x0, x1, s, "") for s in SUBSTEPS for x0, x1 in moves]
    jobs += [(x0, x1, 16, v) for v in ("constant", "bare") for x0, x1 in moves]
    return jobs


@cache
def seeded_runs() -> dict[Job, dict[str, Any]]:
    jobs = _jobs()
    with ProcessPoolExecutor(2) as pool:
        return dict(zip(jobs, pool.map(_run, jobs), strict=True))


def runs(substeps: int, variant: str = "") -> list[dict[str, Any]]:
    """The seeded moves' metrics in the moves' order."""
    all_runs = seeded_runs()
    return [all_runs[(x0, x1, substeps, variant)] for x0, x1 in accuracy_moves(MOVES, SEED)]


def test_the_seeded_moves_cover_the_travel_both_directions_and_three_decades() -> None:
    moves = accuracy_moves(MOVES, SEED)
    assert moves == accuracy_moves(MOVES, SEED)  # seeded
    low, high = ACCURACY_TRAVEL_M
    lengths = [abs(x1 - x0) for x0, x1 in moves]
    assert all(low <= x <= high for move in moves for x in move)
    assert all(ACCURACY_DISTANCE_M[0] <= d <= ACCURACY_DISTANCE_M[1] for d in lengths)
    ups = sum(x1 > x0 for x0, x1 in moves)
    assert 5 <= ups <= MOVES - 5
    assert min(lengths) < 2e-4 and max(lengths) > 0.15  # 0.1 mm ... 0.2 m
    assert min(x0 for x0, _ in moves) < -0.5 and max(x0 for x0, _ in moves) > 0.5
    assert Config().plant.substeps == SUBSTEPS[0]  # the default resolution is the first


@pytest.mark.parametrize("substeps", SUBSTEPS)
@pytest.mark.parametrize("index", range(MOVES))
def test_every_seeded_move_ends_and_stays_within_1_um(index: int, substeps: int) -> None:
    m = runs(substeps)[index]
    assert m["fault"] is None and m["missed_feedback"] == 0
    assert m["settle_time"] is not None  # within 3 µm from then on
    assert abs(m["final_error"]) <= 1 * UM, m["final_error"]
    assert m["rms_error_standstill"] <= 1 * UM, m["rms_error_standstill"]


@pytest.mark.parametrize("substeps", SUBSTEPS)
def test_the_hold_knows_where_the_cart_is_to_a_fraction_of_a_count(substeps: int) -> None:
    """The window's mean of the dithered readings, less the deflection, against the truth:
    a count is 1.53 µm, its centre up to 0.77 µm off; the mean is within 0.4 µm (0.1 µm
    rms over the moves)."""
    beliefs = [abs(m["belief_error"]) for m in runs(substeps)]
    assert max(beliefs) <= 0.4 * UM
    assert math.sqrt(sum(b * b for b in beliefs) / len(beliefs)) <= 0.15 * UM


def test_every_move_spends_less_than_a_constant_preload_on_the_same_move() -> None:
    """∫τ² over the move and its second of standstill below a constant preload of the same
    ε_bw on the same move: 0.2 of it on the long moves; close to 1 on the shortest, which
    run within ε_th = 1 mm of the target, where the split preloads fully, all the time
    (the dither lowers the preload by up to 2 counts' worth at standstill)."""
    ratios = [
        m["energy"] / c["energy"] for m, c in zip(runs(16), runs(16, "constant"), strict=True)
    ]
    assert max(ratios) < 1.0
    assert min(ratios) < 0.25  # the long moves move with the preload off


def test_without_the_split_every_move_ends_at_least_10x_further_off() -> None:
    for m, bare in zip(runs(16), runs(16, "bare"), strict=True):
        assert abs(bare["final_error"]) >= 10 * max(abs(m["final_error"]), 1 * UM), (m, bare)


# -- the parts ---------------------------------------------------------------------------


def test_the_dither_is_a_triangle_of_the_sweep_amplitude() -> None:
    q = 1.5e-6
    v = Vernier(HoldConfig(sweep_counts=2, period_cycles=8), q, 4.0)
    values = [v.dither_nm() for _ in range(16)]
    amplitude = 2 * q * 4.0
    assert values[:8] == pytest.approx(
        [amplitude * k for k in (0, 0.25, 0.5, 0.75, 1, 0.75, 0.5, 0.25)]
    )
    assert values[8:] == values[:8]  # periodic
    assert min(values) == 0.0 and max(values) == pytest.approx(amplitude)


def test_the_window_mean_is_the_mean_of_the_last_period_and_restarts_on_reset() -> None:
    v = Vernier(HoldConfig(period_cycles=4), 1.5e-6, 1.0)
    assert v.push(1.0) == 1.0 and not v.full
    for x in (2.0, 3.0, 4.0):
        mean = v.push(x)
    assert v.full and mean == pytest.approx(2.5)
    assert v.push(10.0) == pytest.approx((2.0 + 3.0 + 4.0 + 10.0) / 4)  # oldest dropped
    v.reset()
    assert not v.full and v.push(7.0) == 7.0


def test_a_sweep_of_whole_counts_averages_the_quantisation_away() -> None:
    """The identity the hold rests on: each motor swept uniformly over one count (a
    and b in opposite directions, their mean fixed), the mean of the centre-of-count
    readings over the sweep is the true mean, wherever it sits in its counts."""
    q = 1.0
    for offset in (0.0, 0.13, 0.5, 0.77, 0.99):
        y_a, y_b = 10.0 + offset, -3.0 + 0.41 * offset
        n = 1000
        readings = []
        for k in range(n):
            s = (k + 0.5) / n * q  # uniform over one count
            c_a, c_b = math.floor((y_a - s) / q), math.floor((y_b + s) / q)
            readings.append((c_a + c_b + 1) * q / 2)
        true_mean = (y_a + y_b) / 2
        assert sum(readings) / n == pytest.approx(true_mean, abs=2e-3)
        # one reading alone is on the pair's half-count grid, off the mean between points
        assert all(abs(2 * r / q - round(2 * r / q)) < 1e-9 for r in readings)
        grid_off = abs(2 * true_mean / q - round(2 * true_mean / q)) * q / 2
        assert max(abs(r - true_mean) for r in readings) >= grid_off - 1e-12
        if offset:
            assert max(abs(r - true_mean) for r in readings) > 0.05


def _loop(*sets: str) -> ControlLoop:
    return build_loop(apply_overrides(Config(), list(sets)))


def test_the_dither_lowers_the_preload_and_keeps_the_torques_sum() -> None:
    loop = _loop()
    loop.hold(0.0)
    config = Config()
    dithers, preloads = set(), []
    for k in range(40):
        tau_a, tau_b = loop.step(k * config.period_s, 0, 0)
        assert tau_a + tau_b == pytest.approx(loop.u_nm, abs=1e-15)
        preloads.append(tau_a - tau_b)
        dithers.add(round(loop.dither_nm, 9))
    assert len(dithers) > 2  # it dithers at standstill ...
    assert max(preloads) <= config.split.eps_bw + 1e-12  # ... only ever below the preload
    assert min(preloads) > 0.0  # both motors stay opposed


def test_the_hold_is_off_while_moving_and_without_a_preload() -> None:
    config = Config()
    traj = plan(0.0, 0.01, config.move.limits(), config.move.profile)
    loop = _loop()
    loop.follow(traj, 0.0, traj.duration, 0.01)
    for k in range(20):
        loop.step(k * config.period_s, 0, 0)
        assert loop.dither_nm == 0.0 and not loop.vernier_on
    assert _loop("controller.scheme=ffpid").vernier is None  # tuned with P-PI: worse there
    bare = _loop("split.eps_bw=0")
    assert bare.vernier is None
    bare.hold(0.0)
    for k in range(20):
        tau_a, tau_b = bare.step(k * config.period_s, 0, 0)
        assert tau_a == tau_b


def test_hold_config_errors_name_the_field_and_range() -> None:
    with pytest.raises(
        ConfigError, match=re.escape("period_cycles must be an even integer in 4..10000")
    ):
        HoldConfig(period_cycles=7)
    with pytest.raises(ConfigError, match=re.escape("sweep_counts must be an integer in 1..16")):
        HoldConfig(sweep_counts=0)
    with pytest.raises(ConfigError, match="friction_skip_n_per_s must be a finite number ≥ 0"):
        HoldConfig(friction_skip_n_per_s=-1.0)
    with pytest.raises(ConfigError, match="moved_counts must be > 0"):
        HoldConfig(moved_counts=0.0)
    with pytest.raises(
        ConfigError, match=re.escape("controller.hold needs controller.compliance_m_per_n")
    ):
        _loop("controller.compliance_m_per_n=0")
    with pytest.raises(ConfigError, match=re.escape(
        "controller.hold.sweep_counts 9: the dither (0.05522 N·m) must stay under the preload "
        "split.eps_bw (0.05 N·m); at most 8 counts here"
    )):  # fmt: skip
        _loop("controller.hold.sweep_counts=9")
    assert _loop("controller.hold.sweep_counts=8").vernier is not None


def test_a_linear_scale_reading_ends_the_hold_and_its_window() -> None:
    """Encoder samples in the window and then the scale (a cycle's fallback to the encoders
    with ``position_source: scale``): the window goes, the next encoder cycle starts it
    again, and its samples never mix with what the scale reads."""
    loop = _loop(
        "controller.position_source=scale",
        "drives.linear_scale_resolution_m=1e-7",
        "drives.bus=direct",
    )
    assert loop.vernier is not None
    loop.hold(0.0)
    for k in range(12):  # no scale reading: the encoders, the hold on, its window full
        loop.step(k * 1e-3, 0, 0)
    assert loop.vernier_on and loop.vernier.full
    loop.step(12e-3, 0, 0, scale_m=0.0)
    assert not loop.vernier_on and loop.vernier.filled == 0
    loop.step(13e-3, 0, 0)
    assert loop.vernier_on and loop.vernier.filled == 1
