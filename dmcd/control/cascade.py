"""The cart's cascade controllers (docs/model.md §4): P-PI, P-PI-PI, and the gain schedule.

P-PI: position P → velocity command (+ the planner's velocity feed-forward) → velocity PI
→ force, plus the model feed-forward (mass · a_ref + friction). P-PI-PI: the velocity PI
commands an acceleration (+ a_ref) that an acceleration PI tracks against the observer's
estimate, with the model force M·a_cmd as its feed-forward. Everything is a force at the
cart (N); the caller converts to motor torque.

The schedule has three zones: MOVE (high P gains), NEAR (the trajectory has ended and the
cart is within ``near_position_m``: the position and velocity P gains scaled by
``near_pos_scale`` and ``near_vel_scale``, the seed's 1/100 by default) and
HOLD (NEAR with a small velocity error: the velocity error is dropped so the integral acts
on position alone). At a zone change the output under the old and the new zone is
computed from the same state; any jump beyond ``max_switch_jump_nm`` is absorbed by the
innermost integrator, so the torque step at a switch never exceeds the bound.

Skipped deadlines: the schedule has no memory of time (its zone follows this cycle's
errors, with hysteresis; a switch is bumpless at any time step), so nothing changes here;
the PIDs cover the elapsed time through their ``dt_s`` (``ControlLoop`` sets it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from dmcd.control.feedforward import FeedForward, FeedForwardConfig
from dmcd.control.pid import Pid, PidConfig, check_gain
from dmcd.errors import ConfigError

MOVE, NEAR, HOLD = 0, 1, 2
ZONE_NAMES = ("move", "near", "hold")

Scheme = Literal["ppi", "ppipi", "ffpid"]


@dataclass(frozen=True)
class ScheduleConfig:
    """Gain schedule near the target (docs/model.md §4); thresholds on the observer's estimates
    (the position error on the standstill hold's averaged position when that is in use).

    The default keeps the seed's purpose, a quiet hold, without its ×1/100: within 0.3 µm
    of the target (the hold's mean, well below a 1.53 µm count) the velocity gain is ×0.1,
    the position gain and the integrator unchanged. The velocity P term is what turns the
    quantised velocity into torque noise at standstill: the cycle-to-cycle torque change
    drops ~5× (median 0.17 against 1.0 mN·m over 24 seeded moves at 16 and 64 substeps),
    settling and the worst final error unchanged, since the zone is entered only once the
    cart already stands within 0.3 µm. The seed's ×1/100 on both P gains within 2 mm
    starves the integrator, and a cart that arrives tens of µm off creeps through static
    friction for seconds (README; ``bench/accuracy_sweep.py --schedule``).
    """

    enabled: bool = True
    near_position_m: float = 3e-7
    near_pos_scale: float = 1.0
    near_vel_scale: float = 0.1
    drop_velocity_error: bool = False
    hold_velocity_m_s: float = 5e-4
    hysteresis: float = 2.0
    max_switch_jump_nm: float = 2e-3

    def __post_init__(self) -> None:
        for name in ("near_position_m", "hold_velocity_m_s", "max_switch_jump_nm"):
            check_gain(name, getattr(self, name))
        for name in ("near_pos_scale", "near_vel_scale"):
            s = getattr(self, name)
            if not (math.isfinite(s) and 0.0 < s <= 1.0):
                raise ConfigError(f"{name} must be in (0, 1], got {s!r}")
        h = self.hysteresis
        if not (math.isfinite(h) and h >= 1.0):
            raise ConfigError(f"hysteresis must be ≥ 1 (exit/entry threshold ratio), got {h!r}")


@dataclass(frozen=True)
class CascadeConfig:
    """Gains of the cascade. ``pos_kp`` in 1/s.

    ``vel``: the P-PI velocity PI, a force (kp N·s/m, ki N/m). ``vel_nested``: the P-PI-PI
    velocity PI, an acceleration command (kp 1/s, ki 1/s²); ``acc``: the P-PI-PI
    acceleration PI, a force on top of the model's M·a_cmd (kp kg, ki kg/s).
    """

    pos_kp: float = 60.0
    vel: PidConfig = field(default_factory=lambda: PidConfig(kp=1200.0, ki=3.6e4))
    vel_nested: PidConfig = field(default_factory=lambda: PidConfig(kp=120.0, ki=2400.0))
    acc: PidConfig = field(default_factory=lambda: PidConfig(kp=8.0, ki=0.0))

    def __post_init__(self) -> None:
        check_gain("pos_kp", self.pos_kp)


class Cascade:
    """P-PI or P-PI-PI with the gain schedule; ``force_n`` is called once per cycle."""

    __slots__ = (
        "acc",
        "cfg",
        "ff",
        "jump_limit_n",
        "last_jump_n",
        "mass_kg",
        "nested",
        "schedule",
        "switches",
        "vel",
        "vff",
        "zone",
    )

    def __init__(
        self,
        config: CascadeConfig,
        schedule: ScheduleConfig,
        feedforward: FeedForwardConfig,
        period_s: float,
        antiwindup: str,
        nested: bool,
        force_per_torque: float,
    ) -> None:
        self.cfg = config
        self.schedule = schedule
        self.ff = FeedForward(feedforward)
        self.vff = feedforward.velocity_gain
        self.mass_kg = feedforward.mass_kg
        self.nested = nested
        self.vel = Pid(period_s, antiwindup)
        self.acc = Pid(period_s, antiwindup)
        self.jump_limit_n = schedule.max_switch_jump_nm * force_per_torque
        self.zone = MOVE
        self.switches = 0
        self.last_jump_n = 0.0

    def reset(self, hold_force_n: float = 0.0) -> None:
        """Clear the integrators; ``hold_force_n`` preloads the innermost one."""
        self.vel.reset()
        self.acc.reset()
        (self.acc if self.nested else self.vel).i_term = hold_force_n
        self.zone = MOVE

    def _next_zone(self, settling: bool, e_pos: float, e_vel: float) -> int:
        s = self.schedule
        if not (s.enabled and settling):
            return MOVE
        zone = self.zone
        # leaving a zone takes `hysteresis` times the threshold that entering it takes
        near_m = s.near_position_m * (s.hysteresis if zone != MOVE else 1.0)
        if abs(e_pos) > near_m:
            return MOVE
        hold_v = s.hold_velocity_m_s * (s.hysteresis if zone == HOLD else 1.0)
        return HOLD if s.drop_velocity_error and abs(e_vel) <= hold_v else NEAR

    def _force(
        self,
        zone: int,
        e_pos: float,
        v_ref: float,
        a_ref: float,
        v: float,
        a: float,
        limit_n: float,
    ) -> float:
        c = self.cfg
        sch = self.schedule
        pos_scale = sch.near_pos_scale if zone != MOVE else 1.0
        scale = sch.near_vel_scale if zone != MOVE else 1.0
        v_cmd = pos_scale * c.pos_kp * e_pos
        # HOLD drops the velocity error: the integrator then acts on position alone
        e_v = v_cmd if zone == HOLD else v_cmd + self.vff * v_ref - v
        if not self.nested:
            g = c.vel
            offset = self.ff.force_n(v_ref, a_ref)
            return offset + self.vel.update(e_v, scale * g.kp, g.ki, g.kd, g.n, offset, limit_n)
        g = c.vel_nested
        ga = c.acc
        # the torque saturates one level in: conditioned holds the velocity integrator,
        # conditional holds it only while e_v would push further into that saturation
        mode = self.vel.antiwindup
        sat = self.acc.sat_sign
        hold = sat != 0 and (mode == "conditioned" or (mode == "conditional" and sat * e_v > 0.0))
        if hold:
            i_saved = self.vel.i_term
        a_cmd = a_ref + self.vel.update(e_v, scale * g.kp, g.ki, g.kd, g.n)
        if hold:
            self.vel.i_term = i_saved
            a_cmd = a_ref + self.vel.p_term + i_saved + self.vel.d_term
        offset = self.mass_kg * a_cmd + self.ff.force_n(v_ref, 0.0)
        return offset + self.acc.update(a_cmd - a, ga.kp, ga.ki, ga.kd, ga.n, offset, limit_n)

    def force_n(
        self,
        e_pos: float,
        v_ref: float,
        a_ref: float,
        v: float,
        a: float,
        settling: bool,
        limit_n: float,
    ) -> float:
        """Total force at the cart (N), clipped to ±``limit_n``.

        ``e_pos`` = x_ref − x̂; ``settling``: the trajectory has ended (or there is none).
        """
        zone = self._next_zone(settling, e_pos, v_ref - v)
        if zone != self.zone:
            out = self._switch(zone, e_pos, v_ref, a_ref, v, a, limit_n)
        else:
            out = self._force(zone, e_pos, v_ref, a_ref, v, a, limit_n)
        return limit_n if out > limit_n else (-limit_n if out < -limit_n else out)

    def _switch(
        self, zone: int, e_pos: float, v_ref: float, a_ref: float, v: float, a: float, lim: float
    ) -> float:
        """A zone change: the output under both zones from one state, the excess transferred."""
        saved = (self._state(self.vel), self._state(self.acc))
        old = self._force(self.zone, e_pos, v_ref, a_ref, v, a, lim)
        self._restore(self.vel, saved[0])
        self._restore(self.acc, saved[1])
        new = self._force(zone, e_pos, v_ref, a_ref, v, a, lim)
        old_c = max(-lim, min(lim, old))
        new_c = max(-lim, min(lim, new))
        jump = max(-self.jump_limit_n, min(self.jump_limit_n, new_c - old_c))
        excess = old_c + jump - new_c
        (self.acc if self.nested else self.vel).transfer(excess)
        self.zone = zone
        self.switches += 1
        self.last_jump_n = jump
        return new_c + excess

    @staticmethod
    def _state(pid: Pid) -> tuple[float, float, float, float, bool, int]:
        return (pid.p_term, pid.i_term, pid.d_term, pid.prev_error, pid.saturated, pid.sat_sign)

    @staticmethod
    def _restore(pid: Pid, s: tuple[float, float, float, float, bool, int]) -> None:
        pid.p_term, pid.i_term, pid.d_term, pid.prev_error, pid.saturated, pid.sat_sign = s
