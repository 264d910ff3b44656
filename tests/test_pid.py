"""The PID: anti-windup modes, the filtered D term, bumpless gain changes."""

from __future__ import annotations

import math

import pytest

from dmcd.control.pid import Pid, PidConfig
from dmcd.errors import ConfigError

T = 1e-3


def test_pi_matches_the_hand_computed_sum() -> None:
    pid = Pid(T, "off")
    errors = [1.0, 0.5, -0.25, 2.0]
    integral = 0.0
    for e in errors:
        out = pid.update(e, kp=3.0, ki=7.0)
        integral += 7.0 * T * e
        assert out == pytest.approx(3.0 * e + integral, rel=1e-15)
        assert pid.p_term == 3.0 * e
        assert pid.i_term == pytest.approx(integral, rel=1e-15)


def test_filtered_derivative_of_a_ramp_converges_to_kd_times_slope() -> None:
    pid = Pid(T, "off")
    slope, kd, n = 2.0, 0.5, 200.0
    out = 0.0
    for k in range(2000):
        out = pid.update(slope * k * T, kp=0.0, ki=0.0, kd=kd, n=n)
    assert pid.d_term == pytest.approx(kd * slope, rel=1e-9)
    assert out == pytest.approx(kd * slope, rel=1e-9)
    # the filter limits the kick of a unit step to kd·N/(1 + N·T), not kd/T
    step = Pid(T, "off")
    step.update(0.0, 0.0, 0.0, kd, n)
    kick = step.update(1.0, 0.0, 0.0, kd, n)
    assert kick == pytest.approx(kd * n / (1.0 + n * T))
    assert kick < kd / T / 4.0


def test_changing_ki_never_jumps_the_output() -> None:
    pid = Pid(T, "off")
    for _ in range(100):
        pid.update(1.0, kp=0.0, ki=50.0)
    before = pid.i_term
    out = pid.update(0.0, kp=0.0, ki=5000.0)  # zero error: the new ki adds nothing yet
    assert out == before


def test_transfer_absorbs_a_kp_change() -> None:
    pid = Pid(T, "off")
    out_old = pid.update(0.2, kp=10.0, ki=1.0)
    pid.transfer(10.0 * 0.2 - 0.1 * 0.2)
    pid.prev_error = 0.2
    pid.i_term -= 1.0 * T * 0.2  # re-evaluate the same sample with the new kp
    out_new = pid.update(0.2, kp=0.1, ki=1.0)
    assert out_new == pytest.approx(out_old, rel=1e-12)


@pytest.mark.parametrize("mode", ["conditioned", "conditional", "off"])
def test_integrator_under_saturation(mode: str) -> None:
    pid = Pid(T, mode)
    for _ in range(1000):
        pid.update(1.0, kp=0.5, ki=10.0, limit=1.0)
    if mode == "off":
        assert pid.i_term == pytest.approx(10.0, rel=1e-9)  # wound up: 10 × 1 s
    else:
        assert pid.i_term <= 0.5 + 10.0 * T  # held once p + i reached the limit
    assert pid.saturated


def test_conditional_integration_unwinds_but_conditioned_holds() -> None:
    """Saturated high with a negative error: LinuxCNC integrates, the seed's scheme holds."""
    for mode, moves in (("conditional", True), ("conditioned", False)):
        pid = Pid(T, mode)
        pid.reset(i_term=5.0)
        pid.update(-0.1, kp=1.0, ki=100.0, offset=0.0, limit=1.0)
        assert pid.saturated
        assert (pid.i_term < 5.0) is moves


def test_bad_configuration_names_the_field() -> None:
    with pytest.raises(ConfigError, match=r"^kp must be"):
        PidConfig(kp=-1.0)
    with pytest.raises(ConfigError, match=r"^ki must be"):
        PidConfig(ki=math.nan)
    with pytest.raises(ConfigError, match=r"^n must be > 0"):
        PidConfig(n=0.0)
    with pytest.raises(ConfigError, match="antiwindup must be one of"):
        Pid(T, "clamp")
