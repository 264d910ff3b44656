"""The supervisor's checks, one at a time, on hand-made cycles (pure: no bus, no plant)."""

from __future__ import annotations

import math

import pytest

from dmcd.runtime.supervisor import OFF, STOP, Fault, Supervisor
from dmcd.schema import Config, SupervisorConfig

CFG = SupervisorConfig()
MPC = Config().drives.mechanics().metres_per_count  # 1.53 um per count
T = 1e-3
VMAX = 0.04


def sup(**changes: float) -> Supervisor:
    cfg = SupervisorConfig(**{**CFG.__dict__, **changes})
    return Supervisor(cfg, VMAX, MPC, T, -1.0, 1.0)


def check(s: Supervisor, k: int, a: int = 0, b: int = 0, x_ref: float = 0.0,
          v_ref: float = 0.0, x: float = 0.0, force: float = 0.0, moving: bool = False,
          stopping: bool = False) -> Fault | None:  # fmt: skip
    return s.check(a, b, x_ref, v_ref, x, force, 250.0, 0.0, 0.0, moving, k * T, stopping)


def test_a_quiet_cycle_is_fine_and_nan_is_not() -> None:
    s = sup()
    assert check(s, 0) is None and check(s, 1) is None
    f = s.check(0, 0, 0.0, 0.0, 0.0, math.nan, 250.0, 0.0, 0.0, False, 2 * T)
    assert f is not None and f.kind == "non_finite" and f.reaction == OFF


def test_following_error_window_grows_with_speed_from_min_ferror_to_ferror() -> None:
    s = sup()
    assert check(s, 0, x_ref=0.49e-3) is None  # within 0.5 mm at standstill
    f = check(s, 1, x_ref=0.51e-3)
    assert f is not None and f.kind == "following_error" and f.reaction == STOP
    s = sup()
    assert check(s, 0, x_ref=1.9e-3, v_ref=VMAX) is None  # 2 mm at vmax
    assert check(s, 1, x_ref=2.1e-3, v_ref=VMAX) is not None
    s = sup()  # while stopping the limit doubles, and what is found is "off"
    assert check(s, 0, x_ref=0.9e-3, stopping=True) is None
    f = check(s, 1, x_ref=1.1e-3, stopping=True)
    assert f is not None and f.reaction == OFF and f.cause.startswith("during the quick stop")


def test_soft_limits_only_while_moving() -> None:
    s = sup()
    assert check(s, 0, x=1.5, x_ref=1.5) is None  # holding outside: not a crossing
    f = check(s, 1, x=1.5, x_ref=1.5, moving=True)
    assert f is not None and f.kind == "soft_limit" and f.reaction == STOP


def test_saturation_must_last_saturation_s() -> None:
    s = sup(saturation_s=0.01)
    for k in range(9):
        assert check(s, k, force=250.0) is None
    f = check(s, 9, force=-250.0)
    assert f is not None and f.kind == "saturation"
    s = sup(saturation_s=0.01)
    for k in range(30):  # a break resets the count
        assert check(s, k, force=250.0 if k % 5 else 0.0) is None


def test_encoder_steps_are_judged_over_the_time_since_the_last_check() -> None:
    s = sup()
    limit = CFG.max_speed_m_s * T / MPC  # 327 counts per period
    assert check(s, 0) is None
    f = check(s, 1, a=round(limit) + 5, b=round(limit) + 5)
    assert f is not None and f.kind == "encoder_jump"
    s = sup()
    assert check(s, 0) is None
    assert check(s, 4, a=round(3 * limit), b=round(3 * limit)) is None  # 4 periods later


def test_disagreement_is_relative_to_when_supervision_started() -> None:
    s = sup()
    assert check(s, 0, a=5000, b=0) is None  # a lasting offset is the baseline
    apart = CFG.max_disagreement_m / MPC  # 654 counts
    k, found = 0, None
    while found is None:  # motor a creeps away from b, 100 counts a cycle
        k += 1
        found = check(s, k, a=5000 + 100 * k, b=0)
    assert found.kind == "encoder_disagreement" and found.reaction == OFF
    assert 100 * (k - 1) <= apart < 100 * k


def test_a_frozen_encoder_while_the_reference_moves() -> None:
    s = sup()
    for k in range(CFG.frozen_cycles):
        assert check(s, k, a=0, b=k * 10, v_ref=0.01) is None
    f = check(s, CFG.frozen_cycles, a=0, b=CFG.frozen_cycles * 10, v_ref=0.01)
    assert f is not None and f.kind == "encoder_frozen" and "encoder a" in f.cause
    s = sup()
    for k in range(3 * CFG.frozen_cycles):  # at standstill nothing is expected to change
        assert check(s, k) is None


@pytest.mark.parametrize("burst", [1, 5, 50])
def test_overruns_are_a_fault_only_as_a_streak(burst: int) -> None:
    s = sup(overrun_skipped=100, overrun_window_cycles=1000)
    found = None
    for k in range(0, 6000, 10):
        found = found or s.overruns(k, burst if k % 1200 == 0 else 0)
    assert found is None  # bursts spread out: never 100 within 1000 cycles
    s = sup(overrun_skipped=100, overrun_window_cycles=1000)
    results = [s.overruns(k, burst) for k in range(0, 1000, 10)]
    hit = next((i for i, r in enumerate(results) if r is not None), None)
    assert hit is not None and results[hit] is not None
    assert results[hit].kind == "overruns" and (hit + 1) * burst >= 100  # type: ignore[union-attr]
