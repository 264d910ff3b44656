"""The control core (cascade, schedule, feed-forward, loop) and the shell pieces around it.

Pure unit tests with synthetic inputs, plus short lockstep runs of the runner on the
direct backend (docs/model.md §2, §4).
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import math
import random
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dmcd.config import apply_overrides
from dmcd.control.cascade import HOLD, MOVE, NEAR, Cascade, CascadeConfig, ScheduleConfig
from dmcd.control.feedforward import FeedForward, FeedForwardConfig, FfPid, FfPidConfig
from dmcd.control.loop import ControlLoop
from dmcd.control.pid import PidConfig
from dmcd.drives.direct import DirectDrives
from dmcd.errors import ConfigError
from dmcd.plant import CartParams
from dmcd.runtime.runner import COLUMNS, Runner
from dmcd.runtime.simulate import build_loop, simulate
from dmcd.runtime.telemetry import Telemetry
from dmcd.schema import Config
from dmcd.trajectory import Limits, plan

T = 1e-3
FPT = 500.0  # n/d of the reference cart: N at the cart per N·m of total motor torque
LIMIT_N = 475.0  # (2·0.5 − 0.05) N·m × 500 N/(N·m): the force limit with the default preload
PROPERTY = settings(max_examples=200, derandomize=True, deadline=None)
FIG3_LIMITS = Limits(0.04, 0.02, 0.03, 0.1)
METRIC_KEYS = (
    "duration", "settle_time", "final_error", "max_following_error", "overshoot",
    "rms_error_standstill", "energy", "peak_torque", "cycles",
)  # fmt: skip


SEED_SCHEDULE = ScheduleConfig(
    enabled=True,
    near_position_m=2e-3,
    near_pos_scale=0.01,
    near_vel_scale=0.01,
    drop_velocity_error=True,
)
"""The seed's schedule: NEAR within 2 mm, HOLD (the velocity error dropped) under 0.5 mm/s
(the default's is NEAR alone within 0.3 µm: the zone tests need all three)."""


def cascade(
    *,
    nested: bool = False,
    antiwindup: str = "conditioned",
    config: CascadeConfig | None = None,
    **schedule: Any,
) -> Cascade:
    """A cascade on the reference cart with the seed's schedule (its three zones) unless
    told otherwise."""
    sch = dataclasses.replace(SEED_SCHEDULE, **schedule)
    return Cascade(
        config or CascadeConfig(),
        sch,
        FeedForwardConfig(),
        T,
        antiwindup,
        nested=nested,
        force_per_torque=FPT,
    )


def clip(x: float, lim: float) -> float:
    return max(-lim, min(lim, x))


def old_zone_output(c: Cascade, args: tuple[float, ...], lim: float) -> float:
    """What ``c`` would output for ``args`` if it stayed in its current zone (on a copy)."""
    ref = copy.deepcopy(c)
    e_pos, v_ref, a_ref, v, a = args
    return clip(ref._force(ref.zone, e_pos, v_ref, a_ref, v, a, lim), lim)


# -- the gain schedule's zones --------------------------------------------------------------


def test_move_while_the_trajectory_runs_whatever_the_error() -> None:
    c = cascade()
    for e_pos, v in ((0.0, 0.0), (1e-9, 0.0), (1e-3, 1e-2), (-5e-4, 0.0), (1.0, -1.0)):
        c.force_n(e_pos, 0.0, 0.0, v, 0.0, False, LIMIT_N)
        assert c.zone == MOVE
    assert c.switches == 0


def test_near_then_hold_then_back_to_move() -> None:
    c = cascade()
    # within near_position_m with a large velocity error: NEAR
    c.force_n(1e-3, 0.0, 0.0, 1e-2, 0.0, True, LIMIT_N)
    assert c.zone == NEAR
    # the velocity error under hold_velocity_m_s: HOLD
    c.force_n(1e-3, 0.0, 0.0, 4e-4, 0.0, True, LIMIT_N)
    assert c.zone == HOLD
    # the trajectory restarts: MOVE at once
    c.force_n(1e-3, 0.0, 0.0, 4e-4, 0.0, False, LIMIT_N)
    assert c.zone == MOVE
    assert c.switches == 3


def test_entering_near_needs_the_entry_threshold() -> None:
    c = cascade()
    c.force_n(2.5e-3, 0.0, 0.0, 1e-2, 0.0, True, LIMIT_N)  # 2.5 mm > 2 mm: stays in MOVE
    assert c.zone == MOVE
    c.force_n(-2.0e-3, 0.0, 0.0, 1e-2, 0.0, True, LIMIT_N)  # |e| = 2 mm: enters NEAR
    assert c.zone == NEAR


def test_position_hysteresis() -> None:
    c = cascade(near_position_m=2e-3, hysteresis=2.0)
    c.force_n(1e-3, 0.0, 0.0, 1e-2, 0.0, True, LIMIT_N)
    assert c.zone == NEAR
    # between the entry (2 mm) and the exit (4 mm) thresholds: stays NEAR, both signs
    for e_pos in (3e-3, -3.9e-3, 4e-3, 2.5e-3):
        c.force_n(e_pos, 0.0, 0.0, 1e-2, 0.0, True, LIMIT_N)
        assert c.zone == NEAR, e_pos
    c.force_n(-4.01e-3, 0.0, 0.0, 1e-2, 0.0, True, LIMIT_N)
    assert c.zone == MOVE
    # and once out, 3 mm is not enough to come back
    c.force_n(3e-3, 0.0, 0.0, 1e-2, 0.0, True, LIMIT_N)
    assert c.zone == MOVE


def test_velocity_hysteresis_of_hold() -> None:
    c = cascade(hold_velocity_m_s=5e-4, hysteresis=2.0)
    c.force_n(1e-4, 0.0, 0.0, 7e-4, 0.0, True, LIMIT_N)  # 0.7 mm/s > 0.5: NEAR
    assert c.zone == NEAR
    c.force_n(1e-4, 0.0, 0.0, -5e-4, 0.0, True, LIMIT_N)
    assert c.zone == HOLD
    c.force_n(1e-4, 0.0, 0.0, 9e-4, 0.0, True, LIMIT_N)  # < 2 × 0.5 mm/s: stays HOLD
    assert c.zone == HOLD
    c.force_n(1e-4, 0.0, 0.0, -1.1e-3, 0.0, True, LIMIT_N)
    assert c.zone == NEAR


def test_velocity_error_is_v_ref_minus_v() -> None:
    c = cascade()
    # v = v_ref = 3 cm/s: no velocity error although the cart moves
    c.force_n(1e-4, 0.03, 0.0, 0.03, 0.0, True, LIMIT_N)
    assert c.zone == HOLD
    d = cascade()
    d.force_n(1e-4, 0.03, 0.0, 0.0, 0.0, True, LIMIT_N)
    assert d.zone == NEAR


def test_without_drop_velocity_error_never_hold() -> None:
    c = cascade(drop_velocity_error=False)
    rng = random.Random(1)
    for _ in range(500):
        c.force_n(rng.uniform(-3e-3, 3e-3), 0.0, 0.0, rng.uniform(-1e-3, 1e-3), 0.0, True, LIMIT_N)
        assert c.zone != HOLD
    assert c.switches > 0  # it did go NEAR and back


def test_schedule_disabled_never_leaves_move() -> None:
    c = cascade(enabled=False)
    rng = random.Random(2)
    for _ in range(500):
        settling = rng.random() < 0.8
        c.force_n(rng.uniform(-3e-3, 3e-3), 0.0, 0.0, rng.uniform(-1e-3, 1e-3), 0.0, settling,
                  LIMIT_N)  # fmt: skip
        assert c.zone == MOVE
    assert c.switches == 0


# -- bumpless switching --------------------------------------------------------------------


def random_inputs(rng: random.Random) -> tuple[float, float, float, float, float]:
    """(e_pos, v_ref, a_ref, v, a) around the schedule's thresholds, so that zones change."""
    v_ref = rng.uniform(-1e-3, 1e-3)
    return (
        rng.uniform(-6e-3, 6e-3),
        v_ref,
        rng.uniform(-0.02, 0.02),
        v_ref - rng.uniform(-1.5e-3, 1.5e-3),
        rng.uniform(-0.05, 0.05),
    )


def drive_random(c: Cascade, seed: int, steps: int, lim: float) -> list[tuple[float, float]]:
    """Random inputs through ``c``; returns (output − old-zone output) at every zone switch."""
    rng = random.Random(seed)
    jumps: list[tuple[float, float]] = []
    for k in range(steps):
        if k % 400 == 0:
            c.reset(rng.uniform(-50.0, 50.0))  # keep the integrators from walking off
        args = random_inputs(rng)
        settling = rng.random() < 0.9
        before = c.zone
        old = old_zone_output(c, args, lim)
        out = c.force_n(*args, settling, lim)
        assert -lim <= out <= lim
        if c.zone != before:
            jumps.append((out - old, old))
        else:
            assert out == old  # no switch: the copy computed the very same output
    return jumps


@pytest.mark.parametrize("lim", [LIMIT_N, 1e5])  # 1e5 N: no switch happens in saturation
@pytest.mark.parametrize("nested", [False, True])
@pytest.mark.parametrize("antiwindup", ["conditioned", "off"])
def test_every_switch_is_bumpless(nested: bool, antiwindup: str, lim: float) -> None:
    bound_nm = 2e-3
    c = cascade(nested=nested, antiwindup=antiwindup, max_switch_jump_nm=bound_nm)
    jumps = drive_random(c, seed=10 + nested, steps=4000, lim=lim)
    assert len(jumps) > 200
    # the bound binds (the gain change alone would jump further) at many switches
    assert sum(abs(j) > 0.99 * bound_nm * FPT for j, _ in jumps) > 50
    assert c.switches == len(jumps)
    for jump, old in jumps:
        assert abs(jump) <= bound_nm * FPT + 1e-9 * max(1.0, abs(old))


@pytest.mark.parametrize("nested", [False, True])
def test_without_the_transfer_switches_jump(nested: bool) -> None:
    """A bound too large to bind: the outputs jump at switches, so the transfer does the work."""
    c = cascade(nested=nested, max_switch_jump_nm=1e6)
    jumps = drive_random(c, seed=10 + nested, steps=4000, lim=1e5)
    big = [j for j, _ in jumps if abs(j) > 2e-3 * FPT]
    assert len(big) > len(jumps) // 2


def test_switch_jump_is_bounded_near_saturation() -> None:
    lim = 40.0
    c = cascade(max_switch_jump_nm=1e-3)
    jumps = drive_random(c, seed=3, steps=3000, lim=lim)
    assert jumps
    assert all(abs(j) <= 1e-3 * FPT + 1e-9 for j, _ in jumps)


def test_switch_into_near_by_hand() -> None:
    c = cascade()
    out_move = c.force_n(1e-3, 0.0, 0.0, 1e-2, 0.0, False, LIMIT_N)
    args = (1e-3, 0.0, 0.0, 1e-2, 0.0)
    old = old_zone_output(c, args, LIMIT_N)
    out_near = c.force_n(*args, True, LIMIT_N)
    assert c.zone == NEAR
    assert old - out_near == pytest.approx(2e-3 * FPT, rel=1e-12)  # limited to 1 N
    assert c.last_jump_n == pytest.approx(out_near - old, rel=1e-12)
    assert abs(out_near - out_move) < 5.0  # not the tens of N the gain change would give


# -- what the zones compute ---------------------------------------------------------------


def into_hold(c: Cascade) -> None:
    for _ in range(5):
        c.force_n(2e-4, 0.0, 0.0, 0.0, 0.0, True, LIMIT_N)
    assert c.zone == HOLD


@pytest.mark.parametrize("nested", [False, True])
def test_hold_output_does_not_depend_on_velocity(nested: bool) -> None:
    c = cascade(nested=nested)
    into_hold(c)
    outs = []
    for v in (0.0, 4e-4, -9e-4, 9.9e-4):  # all within the HOLD exit threshold (1 mm/s)
        d = copy.deepcopy(c)
        outs.append(d.force_n(2e-4, 0.0, 0.0, v, 0.0, True, LIMIT_N))
        assert d.zone == HOLD
    assert outs == [outs[0]] * len(outs)


@pytest.mark.parametrize("nested", [False, True])
def test_move_output_depends_on_velocity(nested: bool) -> None:
    c = cascade(nested=nested)
    outs = {copy.deepcopy(c).force_n(2e-4, 0.0, 0.0, v, 0.0, False, LIMIT_N) for v in (0.0, 4e-4)}
    assert len(outs) == 2


def test_near_scales_the_position_and_velocity_gains() -> None:
    cfg = CascadeConfig(pos_kp=60.0, vel=PidConfig(kp=1600.0, ki=0.0))
    c = cascade(config=cfg, near_pos_scale=0.1, near_vel_scale=0.5, max_switch_jump_nm=1e6)
    args = (1e-3, 0.0, 0.0, 1e-2, 0.0)
    move = c.force_n(*args, False, LIMIT_N)
    assert move == pytest.approx(1600.0 * (60.0 * 1e-3 - 1e-2), rel=1e-12)
    near = c.force_n(*args, True, LIMIT_N)
    assert c.zone == NEAR
    assert near == pytest.approx(0.5 * 1600.0 * (0.1 * 60.0 * 1e-3 - 1e-2), rel=1e-12)


@given(
    e_pos=st.floats(-10.0, 10.0),
    v_ref=st.floats(-5.0, 5.0),
    a_ref=st.floats(-100.0, 100.0),
    v=st.floats(-5.0, 5.0),
    a=st.floats(-1e3, 1e3),
    settling=st.booleans(),
    nested=st.booleans(),
    lim=st.floats(1e-3, 1e3),
)
@PROPERTY
def test_output_within_the_limit(
    e_pos: float, v_ref: float, a_ref: float, v: float, a: float, settling: bool, nested: bool,
    lim: float,
) -> None:  # fmt: skip
    c = cascade(nested=nested)
    for _ in range(3):
        out = c.force_n(e_pos, v_ref, a_ref, v, a, settling, lim)
        assert -lim <= out <= lim


# -- the nested P-PI-PI path ---------------------------------------------------------------


@given(v_ref=st.floats(-0.1, 0.1), a_ref=st.floats(-2.0, 2.0))
@PROPERTY
def test_nested_with_zero_errors_is_the_model_feedforward(v_ref: float, a_ref: float) -> None:
    c = cascade(nested=True)
    ff = FeedForward(FeedForwardConfig())
    for _ in range(3):
        out = c.force_n(0.0, v_ref, a_ref, v_ref, a_ref, False, LIMIT_N)
        assert math.isclose(out, ff.force_n(v_ref, a_ref), rel_tol=1e-12, abs_tol=1e-12)
    want = 13.0 * a_ref + 4.0 * math.tanh(v_ref / 2e-4) + 20.0 * v_ref
    assert math.isclose(out, want, rel_tol=1e-12, abs_tol=1e-12)


@pytest.mark.parametrize("antiwindup", ["conditioned", "conditional", "off"])
def test_nested_velocity_integrator_under_acc_saturation(antiwindup: str) -> None:
    c = cascade(nested=True, antiwindup=antiwindup, enabled=False)
    lim = 10.0
    big = (1e-2, 0.0, 0.0, 0.0, 0.0)  # 1 cm behind: far beyond the 10 N limit
    c.force_n(*big, False, lim)
    assert c.acc.saturated
    held = [c.vel.i_term]
    for _ in range(5):
        assert c.force_n(*big, False, lim) == lim
        assert c.acc.saturated
        held.append(c.vel.i_term)
    ki = CascadeConfig().vel_nested.ki
    if antiwindup != "off":  # e_v pushes into the saturation: both schemes hold
        assert held == [held[0]] * len(held)
    else:
        step = ki * T * 60.0 * 1e-2  # ki·T·e_v with e_v = pos_kp·e_pos
        assert [b - a for a, b in itertools.pairwise(held)] == pytest.approx([step] * 5, rel=1e-9)
    # out of saturation the integrator runs again
    small = (1e-6, 0.0, 0.0, 0.0, 0.0)
    c.force_n(*small, False, 1e6)
    before = c.vel.i_term
    c.force_n(*small, False, 1e6)
    assert not c.acc.saturated
    assert c.vel.i_term == pytest.approx(before + ki * T * 60.0 * 1e-6, rel=1e-9)


@pytest.mark.parametrize(("antiwindup", "moves"), [("conditioned", False), ("conditional", True)])
def test_nested_conditional_integrates_when_the_error_pulls_out(
    antiwindup: str, moves: bool
) -> None:
    """Saturated high by a large a_ref while e_v < 0: only the sign-aware scheme integrates."""
    c = cascade(nested=True, antiwindup=antiwindup, enabled=False)
    lim = 10.0
    pulling = (-1e-4, 0.0, 5.0, 0.0, 0.0)  # ahead of the reference, but a_ref saturates
    c.force_n(*pulling, False, lim)
    assert c.acc.sat_sign == 1
    before = c.vel.i_term
    c.force_n(*pulling, False, lim)
    assert c.acc.sat_sign == 1
    assert (c.vel.i_term < before) is moves


def test_reset_preloads_the_innermost_integrator() -> None:
    for nested in (False, True):
        c = cascade(nested=nested)
        into_hold(c)
        c.reset(12.5)
        assert c.zone == MOVE
        inner, outer = (c.acc, c.vel) if nested else (c.vel, c.acc)
        assert inner.i_term == 12.5 and outer.i_term == 0.0


# -- feed-forward and the feed-forward PID -------------------------------------------------


@given(v=st.floats(-1.0, 1.0), a=st.floats(-50.0, 50.0))
@PROPERTY
def test_feedforward_formula_and_symmetry(v: float, a: float) -> None:
    cfg = FeedForwardConfig(mass_kg=13.0, coulomb_n=4.0, viscous_ns_per_m=20.0,
                            sign_velocity_m_s=2e-4)  # fmt: skip
    ff = FeedForward(cfg)
    want = 13.0 * a + 4.0 * math.tanh(v / 2e-4) + 20.0 * v
    assert math.isclose(ff.force_n(v, a), want, rel_tol=1e-12, abs_tol=1e-12)
    assert ff.force_n(-v, -a) == -ff.force_n(v, a)


def test_feedforward_coulomb_saturates_and_vanishes_at_rest() -> None:
    ff = FeedForward(FeedForwardConfig())
    assert ff.force_n(0.0, 0.0) == 0.0
    assert ff.force_n(0.01, 0.0) == pytest.approx(4.0 + 20.0 * 0.01, rel=1e-12)
    assert ff.force_n(2e-4, 0.0) == pytest.approx(4.0 * math.tanh(1.0) + 20.0 * 2e-4)
    with pytest.raises(ConfigError, match="sign_velocity_m_s"):
        FeedForwardConfig(sign_velocity_m_s=0.0)
    with pytest.raises(ConfigError, match="mass_kg"):
        FeedForwardConfig(mass_kg=-1.0)


@given(
    e_x=st.floats(-1.0, 1.0),
    e_v=st.floats(-1.0, 1.0),
    e_a=st.floats(-10.0, 10.0),
    gains=st.tuples(st.floats(0.0, 10.0), st.floats(0.0, 1.0), st.floats(0.0, 0.1)),
)
@PROPERTY
def test_ffpid_combines_the_errors(
    e_x: float, e_v: float, e_a: float, gains: tuple[float, float, float]
) -> None:
    k_pos, k_vel, k_acc = gains
    cfg = FfPidConfig(k_pos=k_pos, k_vel=k_vel, k_acc=k_acc, pid=PidConfig(kp=7.0, ki=300.0))
    ffpid = FfPid(cfg, T, "off")
    e = k_pos * e_x + k_vel * e_v + k_acc * e_a
    out1 = ffpid.force_n(e_x, e_v, e_a, 0.0, math.inf)
    assert math.isclose(out1, 7.0 * e + 300.0 * T * e, rel_tol=1e-12, abs_tol=1e-15)
    out2 = ffpid.force_n(e_x, e_v, e_a, 0.0, math.inf)
    assert math.isclose(out2, 7.0 * e + 2.0 * 300.0 * T * e, rel_tol=1e-12, abs_tol=1e-15)


def test_ffpid_saturation_judged_with_the_offset() -> None:
    ffpid = FfPid(FfPidConfig(k_pos=1.0, k_vel=0.0, pid=PidConfig(kp=10.0, ki=100.0)), T,
                  "conditioned")  # fmt: skip
    ffpid.force_n(1.0, 0.0, 0.0, 95.0, 100.0)  # 10 + 0.1 + 95 > 100: saturated, I held
    assert ffpid.pid.saturated and ffpid.pid.i_term == 0.0
    ffpid.force_n(1.0, 0.0, 0.0, 0.0, 100.0)
    assert not ffpid.pid.saturated and ffpid.pid.i_term == pytest.approx(0.1)


# -- the ControlLoop -----------------------------------------------------------------------


class Sine:
    """A reference function x = x0 + A·sin(ωt) (with its derivatives)."""

    def __init__(self, x0: float, amp: float, omega: float) -> None:
        self.x0, self.amp, self.omega = x0, amp, omega

    def sample(self, t: float) -> tuple[float, float, float, float]:
        a, w = self.amp, self.omega
        s, c = math.sin(w * t), math.cos(w * t)
        return (self.x0 + a * s, a * w * c, -a * w * w * s, -a * w**3 * c)


def loop_with(**sections: Any) -> ControlLoop:
    """A loop on the default configuration with some sections' fields replaced."""
    cfg = Config()
    changes = {
        name: dataclasses.replace(getattr(cfg, name), **fields) for name, fields in sections.items()
    }
    return build_loop(dataclasses.replace(cfg, **changes))


def counts_at(loop: ControlLoop, x: float) -> int:
    return math.floor(x / loop.mech.metres_per_count)


def test_first_step_holds_the_measured_position() -> None:
    loop = build_loop(Config())
    tau_a, tau_b = loop.step(0.0, 32600, 32603)
    x = (32600 + 32603 + 1) / 2 * loop.mech.metres_per_count
    assert loop.x_meas == pytest.approx(x, rel=1e-15)
    assert loop.x_ref == loop.x_meas == loop.target_m
    assert loop.v_ref == 0.0 and loop.a_ref == 0.0
    assert loop.x_hat == pytest.approx(x, rel=1e-15)
    assert math.isfinite(tau_a) and math.isfinite(tau_b)
    assert loop.u_nm == pytest.approx(0.0, abs=1e-12)
    # zero error: the full preload, T_a − T_b = eps_bw (model.md §2: T_a = −T_b = ε_bw/2)
    assert tau_a - tau_b == pytest.approx(0.05, rel=1e-12)
    assert loop.preload_nm == 0.05
    assert tau_a == pytest.approx(0.025, abs=1e-12) and tau_b == pytest.approx(-0.025, abs=1e-12)
    # the position stays held on later cycles
    loop.step(T, 32610, 32590)
    assert loop.x_ref == pytest.approx(x, rel=1e-15)


def test_first_step_keeps_a_commanded_hold() -> None:
    loop = build_loop(Config())
    loop.hold(0.07)
    loop.step(0.0, 0, 0)
    assert loop.x_ref == 0.07 and loop.target_m == 0.07
    assert loop.preload_nm == 0.0  # 7 cm off target: motors in step
    assert loop.tau_a_nm == loop.tau_b_nm


@given(ca=st.integers(-(2**40), 2**40), cb=st.integers(-(2**40), 2**40))
@PROPERTY
def test_position_is_the_centre_of_the_count_interval(ca: int, cb: int) -> None:
    loop = build_loop(Config())
    loop.step(0.0, ca, cb)
    mpc = 2.0 * math.pi * 0.01 / (5.0 * 8192)
    assert loop.mech.metres_per_count == pytest.approx(mpc, rel=1e-15)
    want = (ca + cb + 1) / 2 * mpc
    assert math.isclose(loop.x_meas, want, rel_tol=1e-14, abs_tol=1e-20)


@pytest.mark.parametrize("scheme", ["ppi", "ppipi", "ffpid"])
@pytest.mark.parametrize("form", ["cosine", "linear", "constant"])
def test_split_invariant_through_the_loop(scheme: str, form: str) -> None:
    rng = random.Random(f"{scheme}-{form}")
    loop = loop_with(controller={"scheme": scheme}, split={"form": form, "derivatives": (0, 1)})
    tmax = loop.mech.torque_max_nm
    t = 0.0
    for episode in range(6):
        ref = Sine(rng.uniform(-0.1, 0.1), rng.uniform(0.0, 2e-3), rng.uniform(0.5, 30.0))
        if episode % 2:
            loop.track(ref, t)
        else:
            loop.follow(ref, t, rng.uniform(0.0, 0.2), rng.uniform(-0.1, 0.1))
        for _ in range(300):
            x = ref.sample(t - loop.ref_t0_s)[0]
            noise = rng.choice((0, 0, 1, 5, 300, 20000))
            ca = counts_at(loop, x) + rng.randint(-noise, noise)
            cb = counts_at(loop, x) + rng.randint(-noise, noise)
            tau_a, tau_b = loop.step(t, ca, cb)
            assert math.isclose(tau_a + tau_b, loop.u_nm, rel_tol=1e-12, abs_tol=1e-15)
            assert abs(tau_a) <= tmax and abs(tau_b) <= tmax
            assert tau_a - tau_b == pytest.approx(loop.preload_nm, abs=1e-15)
            t += T


def test_split_against_target_or_trajectory_mid_move() -> None:
    traj = plan(0.05, 0.10, FIG3_LIMITS)
    preloads: dict[str, list[float]] = {}
    for reference in ("target", "trajectory"):
        loop = loop_with(split={"reference": reference})
        loop.follow(traj, 0.0, traj.duration, 0.10)
        seen = []
        k = 0
        while k * T <= traj.duration / 2:
            c = counts_at(loop, traj.sample(k * T)[0])  # a perfectly tracked move
            loop.step(k * T, c, c)
            seen.append(loop.preload_nm)
            k += 1
        preloads[reference] = seen
    # mid-move the cart is 25 mm from the target: in step against the target (fast),
    # opposed against the trajectory it tracks to within a count (docs/model.md §2)
    assert preloads["target"][-1] == 0.0
    assert preloads["trajectory"][-1] == pytest.approx(0.05, rel=1e-3)
    assert preloads["target"][0] == 0.0  # 5 cm away at the start already
    assert min(preloads["trajectory"]) > 0.049


def test_track_has_no_target_and_never_settles() -> None:
    loop = loop_with(controller={"schedule": SEED_SCHEDULE})
    ref = Sine(0.05, 0.0, 1.0)  # a constant reference function: tracked exactly
    loop.track(ref, 0.0)
    c = counts_at(loop, 0.05)
    for k in range(3000):
        loop.step(k * T, c, c)
        assert loop.zone == MOVE
    assert not loop.has_target
    assert loop.preload_nm == pytest.approx(0.05, rel=1e-3)  # measured against the reference
    # the same standstill held as a target settles into the schedule's zones
    held = loop_with(controller={"schedule": SEED_SCHEDULE})
    held.hold(0.05)
    for k in range(50):
        held.step(k * T, c, c)
    assert held.zone == HOLD


def test_track_splits_against_the_reference_not_an_old_target() -> None:
    loop = build_loop(Config())
    loop.hold(0.0)
    loop.step(0.0, 0, 0)
    ref = Sine(0.08, 0.0, 1.0)
    loop.track(ref, T)
    c = counts_at(loop, 0.08)
    loop.step(T, c, c)
    assert loop.x_ref == 0.08
    assert loop.preload_nm > 0.049  # 8 cm from the old hold target, on the reference


def test_follow_then_settles_after_the_move() -> None:
    loop = loop_with(controller={"schedule": SEED_SCHEDULE})
    traj = plan(0.05, 0.0501, FIG3_LIMITS)
    loop.follow(traj, 0.0, traj.duration, 0.0501)
    k = 0
    while k * T < traj.duration:
        c = counts_at(loop, traj.sample(k * T)[0])
        loop.step(k * T, c, c)
        assert loop.zone == MOVE
        k += 1
    c = counts_at(loop, 0.0501)
    for j in range(20):
        loop.step((k + j) * T, c, c)
    assert loop.zone != MOVE


@pytest.mark.parametrize("scheme", ["ppi", "ppipi", "ffpid"])
def test_extreme_counts_give_finite_torques(scheme: str) -> None:
    loop = loop_with(controller={"scheme": scheme})
    tmax = loop.mech.torque_max_nm
    big = 2**62
    seq = [(big, big), (-big, -big), (big, -big), (0, 0), (big, big), (-big, big - 1), (7, 7)]
    for k, (ca, cb) in enumerate(seq * 3):
        tau_a, tau_b = loop.step(k * T, ca, cb)
        for value in (tau_a, tau_b, loop.u_nm, loop.force_n, loop.preload_nm):
            assert math.isfinite(value)
        assert abs(tau_a) <= tmax and abs(tau_b) <= tmax


# -- the direct backend's transport delay --------------------------------------------------


def pulse_trace(delay: int, cycles: int = 5) -> list[tuple[Any, ...]]:
    """One 0.5 N·m pulse commanded in cycle 0, zero after; the plant state at each SYNC."""
    drives = DirectDrives(CartParams(), 0.0, T, delay)
    trace = []
    for k in range(cycles):
        fb = drives.sync(k * T)
        c = drives.cart
        trace.append((fb.counts_a, fb.counts_b, c.y_a_m, c.w_a_m_s, c.x_m, c.v_m_s))
        drives.command(0.5, 0.5) if k == 0 else drives.command(0.0, 0.0)
    return trace


def test_direct_drives_delay_one_cycle() -> None:
    now, late = pulse_trace(0), pulse_trace(1)
    # delay 0: the torque of cycle 0 acts over [t0, t1]
    assert now[0][:4] == (0, 0, 0.0, 0.0)
    assert now[1][0] > 0 and now[1][3] > 0.0
    # delay 1: nothing has happened at t1; it acts over [t1, t2], the same motion one late
    assert late[1] == late[0] == now[0]
    assert late[2:] == now[1:-1]
    # one period of 0.5 N·m on the free rotor (reflected 2.5 kg at 500 N/N·m): 0.1 m/s
    m_rotor = 1e-5 * FPT**2
    assert now[1][3] == pytest.approx(0.5 * FPT / m_rotor * T, rel=1e-9)


def test_direct_drives_feedback_and_close() -> None:
    drives = DirectDrives(CartParams(), 0.05, T)
    fb = drives.sync(0.0)
    assert fb.ok and fb.t_s == 0.0
    assert fb.counts_a == fb.counts_b == drives.cart.encoder_counts()[0]
    drives.command(0.3, -0.3)
    drives.close()
    assert drives.active == drives.pending == (0.0, 0.0)


@pytest.mark.parametrize("delay", [2, -1, 0.5])
def test_direct_drives_reject_a_bad_delay(delay: Any) -> None:
    with pytest.raises(ConfigError, match="delay_cycles"):
        DirectDrives(CartParams(), 0.0, T, delay)


# -- the telemetry ring --------------------------------------------------------------------


def test_telemetry_ring_wraps_in_time_order() -> None:
    ring = Telemetry(("t", "x"), 4)
    assert len(ring) == 0 and ring.snapshot() == []
    for k in range(3):
        ring.append((float(k), 10.0 * k))
    assert ring.snapshot() == [(0.0, 0.0), (1.0, 10.0), (2.0, 20.0)]
    for k in range(3, 11):
        ring.append((float(k), 10.0 * k))
    assert len(ring) == 4 and ring.count == 11
    assert ring.column("t") == [7.0, 8.0, 9.0, 10.0]
    assert ring.column("x") == [70.0, 80.0, 90.0, 100.0]
    snap = ring.snapshot()
    ring.append((11.0, 110.0))
    assert snap[0] == (7.0, 70.0)  # a snapshot is a copy
    with pytest.raises(ValueError):
        ring.column("nope")


def test_telemetry_exact_capacity_and_one_row() -> None:
    ring = Telemetry(("t",), 3)
    for k in range(3):
        ring.append((float(k),))
    assert ring.column("t") == [0.0, 1.0, 2.0]
    one = Telemetry(("t",), 1)
    for k in range(5):
        one.append((float(k),))
    assert one.snapshot() == [(4.0,)]


@pytest.mark.parametrize("capacity", [0, -1])
def test_telemetry_capacity_must_be_positive(capacity: int) -> None:
    with pytest.raises(ValueError, match="capacity"):
        Telemetry(("t",), capacity)


# -- the runner and the lockstep simulation ------------------------------------------------


def test_runner_rows_and_lockstep_time() -> None:
    cfg = Config()
    drives = DirectDrives(cfg.plant, 0.05, T)
    loop = build_loop(cfg)
    ring = Telemetry(COLUMNS, 5000)
    runner = Runner(loop, drives, T, ring)
    done: list[int] = []
    runner.run_lockstep(2500, done.append)
    runner.run_lockstep(100)
    rows = ring.snapshot()
    assert len(rows) == 2600 and runner.k == 2600
    assert done == [1000, 2000]
    assert [row[0] for row in rows] == [k * T for k in range(2600)]
    assert len(rows[0]) == len(COLUMNS)
    truth = slice(COLUMNS.index("x_true"), COLUMNS.index("gap_b") + 1)
    assert all(math.isnan(v) for v in rows[-1][truth])
    pid = loop.inner_pid
    assert rows[-1][COLUMNS.index("i_term")] == pid.i_term
    assert rows[-1][COLUMNS.index("p_term")] == pid.p_term
    # held at rest at the start position: the loop's hold, torques summing to u
    i = {name: j for j, name in enumerate(COLUMNS)}
    for row in rows:
        assert row[i["x_ref"]] == rows[0][i["x_ref"]]
        assert math.isclose(row[i["tau_a"]] + row[i["tau_b"]], row[i["u"]], abs_tol=1e-15)


def test_simulate_is_bit_for_bit_repeatable() -> None:
    a = simulate(Config(), 0.1, 0.05, 0.5)
    b = simulate(Config(), 0.1, 0.05, 0.5)
    assert a.rows == b.rows
    assert [tuple(map(float.hex, r)) for r in a.rows] == [tuple(map(float.hex, r)) for r in b.rows]
    assert a.metrics == b.metrics


def test_simulate_rows_metrics_and_energy() -> None:
    cfg = Config()
    result = simulate(cfg, 0.0501, 0.05)
    rows, m = result.rows, result.metrics
    assert result.columns == COLUMNS
    want_cycles = math.floor((result.trajectory.duration + 1.0) / T + 1e-9) + 1
    assert len(rows) == m["cycles"] == want_cycles
    assert all(row[0] == k * T for k, row in enumerate(rows))
    for key in METRIC_KEYS:
        assert key in m, key
    assert isinstance(m["cycles"], int)
    assert m["duration"] == result.trajectory.duration
    i = {name: j for j, name in enumerate(COLUMNS)}
    energy = sum(r[i["tau_a"]] ** 2 + r[i["tau_b"]] ** 2 for r in rows) * T
    assert math.isclose(m["energy"], energy, rel_tol=1e-12)
    peak = max(max(abs(r[i["tau_a"]]), abs(r[i["tau_b"]])) for r in rows)
    assert m["peak_torque"] == peak
    assert m["final_error"] == rows[-1][i["x_true"]] - 0.0501
    assert m["max_following_error"] == max(abs(r[i["x_ref"]] - r[i["x_true"]]) for r in rows)
    # the 0.1 mm move arrives: micrometre accuracy on the true position
    assert abs(m["final_error"]) < 5e-6
    assert m["settle_time"] is not None and 0.0 <= m["settle_time"] < 1.0
    assert rows[-1][i["x_ref"]] == 0.0501


@pytest.mark.parametrize(("x0", "x1"), [(0.05, 0.0499), (0.05, 0.0501)])
def test_overshoot_has_the_direction_of_the_move(x0: float, x1: float) -> None:
    result = simulate(Config(), x1, x0)
    i = COLUMNS.index("x_true")
    sigma = 1.0 if x1 >= x0 else -1.0
    past = [sigma * (r[i] - x1) for r in result.rows]
    m = result.metrics
    assert m["overshoot"] == max(0.0, *past)
    assert m["overshoot"] < 1e-5  # the start, 0.1 mm on the other side, is not overshoot
    assert abs(m["final_error"]) < 5e-6
    assert result.rows[0][i] == x0


def test_settle_time_is_none_when_the_run_ends_before_the_move() -> None:
    result = simulate(Config(), 0.1, 0.05, 0.5)  # 0.5 s of a 4.2 s move
    assert abs(result.metrics["final_error"]) > 0.04
    assert result.metrics["settle_time"] is None


def test_observer_command_input_follows_the_torque_delay() -> None:
    """P-PI-PI predicts with the force that acted over the last period: one cycle older
    with a synchronous RPDO (delay 1) than with torques that act at once (delay 0)."""
    sets = ["controller.scheme=ppipi", "observer.kind=abg"]
    for delay in (0, 1):
        config = apply_overrides(
            Config(), [*sets, "drives.bus=direct", f"drives.torque_delay_cycles={delay}"]
        )

        def a_hat(prev_n: float, last_n: float, config: Config = config) -> float:
            loop = build_loop(config)
            loop.step(0.0, 1000, 1000)
            loop.force_prev_n, loop.force_n = prev_n, last_n  # forces of cycles k-2, k-1
            loop.step(1e-3, 1000, 1000)
            return loop.a_hat

        base = a_hat(0.0, 0.0)
        older, newer = a_hat(130.0, 0.0), a_hat(0.0, 130.0)
        if delay:
            assert older != base and newer == base
        else:
            assert newer != base and older == base


def test_eps_bw_beyond_the_torque_limit_names_the_key() -> None:
    with pytest.raises(ConfigError, match=r"split\.eps_bw must be < 2·drives\.torque_max_nm"):
        apply_overrides(Config(), ["split.eps_bw=1.0"])
    with pytest.raises(ConfigError, match="delay_cycles"):
        DirectDrives(CartParams(), 0.0, 1e-3, True)  # a bool is refused at run time


@pytest.mark.parametrize(
    ("x1", "x0", "duration", "option"),
    [
        (math.nan, 0.05, None, "--move"),
        (math.inf, 0.05, None, "--move"),
        (0.1, math.nan, None, "--from"),
        (0.1, -math.inf, None, "--from"),
        (0.1, 0.05, 0.0, "--duration"),
        (0.1, 0.05, -1.0, "--duration"),
        (0.1, 0.05, math.nan, "--duration"),
    ],
)
def test_simulate_rejects_bad_input(
    x1: float, x0: float, duration: float | None, option: str
) -> None:
    with pytest.raises(ConfigError, match=option):
        simulate(Config(), x1, x0, duration)


class _Move:
    """A stand-in trajectory: summarise reads only the duration."""

    duration = 1.0


def _rows(x_true: list[float], period: float = 0.1) -> list[tuple[float, ...]]:
    rows = []
    for k, x in enumerate(x_true):
        row = [0.0] * len(COLUMNS)
        row[COLUMNS.index("t")] = k * period
        row[COLUMNS.index("x_true")] = x
        row[COLUMNS.index("x")] = x
        row[COLUMNS.index("x_ref")] = 1.0
        row[COLUMNS.index("tau_a")] = 0.1
        row[COLUMNS.index("tau_b")] = -0.2
        rows.append(tuple(row))
    return rows


def test_summarise_on_hand_built_rows() -> None:
    """settle_time, the tail window, overshoot and energy against hand-computed values."""
    from dmcd.runtime.simulate import summarise

    cfg = apply_overrides(
        Config(),
        ["period_s=0.1", "simulation.settle_tolerance_m=0.01", "simulation.standstill_window_s=0.3",
         "observer.velocity_filter_hz=1"],
    )  # fmt: skip
    loop = build_loop(cfg)
    # t = 0.0 … 2.0 s; the move ends at 1.0 s; outside the 1 cm band last at t = 1.3 s
    x = [0.0] * 5 + [0.5, 0.9, 1.02, 1.05, 0.98, 1.0, 1.0, 0.97, 1.03, 1.005, 1.0, 1.0, 0.999,
                     1.001, 1.0, 1.0]  # fmt: skip
    m = summarise(_rows(x), _Move(), 0.0, 1.0, cfg, loop)  # type: ignore[arg-type]
    assert m["settle_time"] == pytest.approx(1.4 - 1.0)  # first sample inside for good
    assert m["overshoot"] == pytest.approx(0.05)
    assert m["final_error"] == 0.0
    tail = [v - 1.0 for v in x[18:]]  # t > 2.0 − 0.3 s: the rows at 1.8, 1.9 and 2.0 s
    assert m["rms_error_standstill"] == pytest.approx(math.sqrt(sum(e * e for e in tail) / 3))
    assert m["energy"] == pytest.approx((0.1**2 + 0.2**2) * 0.1 * len(x))
    # a move downwards: overshoot counts below the target
    down = summarise(_rows([2.0 - v for v in x]), _Move(), 2.0, 1.0, cfg, loop)  # type: ignore[arg-type]
    assert down["overshoot"] == pytest.approx(0.05)
    # never inside at the end: null; always inside after the move: 0
    assert summarise(_rows([*x[:-1], 1.2]), _Move(), 0.0, 1.0, cfg, loop)["settle_time"] is None  # type: ignore[arg-type]
    inside = [0.0] * 10 + [1.0] * 11
    assert summarise(_rows(inside), _Move(), 0.0, 1.0, cfg, loop)["settle_time"] == 0.0  # type: ignore[arg-type]


def test_runner_without_feedback_repeats_then_drops_torque() -> None:
    """A missing TPDO is not a measurement: the core is not stepped on stale counts."""

    class Flaky(DirectDrives):
        def __init__(self, *args: Any) -> None:
            super().__init__(*args)
            self.drop: set[int] = set()
            self.k = 0
            self.commands: list[tuple[float, float]] = []

        def sync(self, t_s: float) -> Any:
            fb = super().sync(t_s)
            self.k += 1
            return fb._replace(ok=False) if self.k - 1 in self.drop else fb

        def command(self, tau_a_nm: float, tau_b_nm: float) -> None:
            self.commands.append((tau_a_nm, tau_b_nm))
            super().command(tau_a_nm, tau_b_nm)

    cfg = Config()
    drives = Flaky(cfg.plant, 0.05, T)
    drives.drop = {10, 11, 20, 21, 22}
    loop = build_loop(cfg)
    runner = Runner(loop, drives, T, Telemetry(COLUMNS, 100), max_missed=3)
    runner.run_lockstep(30)
    c = drives.commands
    assert c[10] == c[11] == c[9]  # repeated, not recomputed
    assert c[12] != c[9]
    assert runner.missed_total == 5
    assert c[20] == c[21] == c[19] and c[22] == (0.0, 0.0)
    assert runner.fault is not None and "3 cycles" in runner.fault
    assert all(cmd == (0.0, 0.0) for cmd in c[22:])  # stays off once faulted


def test_observer_reference_input_is_the_acceleration_that_acted() -> None:
    """With ``observer_input: reference`` the observer gets a_ref of the cycle whose force
    acted over the last period: k-2 with the default delay, k-1 without a delay."""
    from dmcd.control.observer import Observer

    class Ramp:
        def sample(self, t: float) -> tuple[float, float, float, float]:
            return (0.0, 0.0, float(round(t / T)), 0.0)  # a_ref = the cycle number

    for delay, lag in ((1, 2), (0, 1)):
        cfg = apply_overrides(
            Config(), ["observer.kind=abg", "controller.observer_input=reference",
                       "drives.bus=direct", f"drives.torque_delay_cycles={delay}"],
        )  # fmt: skip
        loop = build_loop(cfg)
        loop.track(Ramp(), 0.0)
        twin = Observer(cfg.observer, T)
        counts = [1000, 1003, 1010, 1021, 1036, 1055, 1078]
        for k, c in enumerate(counts):
            loop.step(k * T, c, c)
            x = (2 * c + 1) * 0.5 * cfg.drives.mechanics().metres_per_count
            if k == 0:
                twin.reset(x)
            expected = twin.update(x, float(max(0, k - lag)))
            assert (loop.x_hat, loop.v_hat, loop.a_hat) == expected, (delay, k)
