"""Model feed-forward (mass, friction) and the seed's feed-forward PID scheme (docs/model.md §4).

The controllers compute in forces at the cart (N) where the model is natural and hand
the total motor torque (N·m) on: torque = force · d/n for the two motors together.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from dmcd.control.pid import Pid, PidConfig, check_gain
from dmcd.errors import ConfigError


@dataclass(frozen=True)
class FeedForwardConfig:
    """What the controller knows of the cart: inertia and friction at the cart (SI).

    ``mass_kg`` is the total moving mass seen by the motors: cart plus both rotors'
    reflected inertia (8 + 2 × 2.5 kg on the reference cart). Friction is compensated from
    the *reference* velocity, so that it never chatters at standstill.
    """

    velocity_gain: float = 1.0
    mass_kg: float = 13.0
    coulomb_n: float = 4.0
    viscous_ns_per_m: float = 20.0
    sign_velocity_m_s: float = 2e-4

    def __post_init__(self) -> None:
        for name in ("velocity_gain", "mass_kg", "coulomb_n", "viscous_ns_per_m"):
            check_gain(name, getattr(self, name))
        v = self.sign_velocity_m_s
        if not (math.isfinite(v) and v > 0.0):
            raise ConfigError(f"sign_velocity_m_s must be > 0 m/s (smooth sign width), got {v!r}")


class FeedForward:
    """Force feed-forward M·a_ref + F_c·sgn(v_ref) + b·v_ref, the sign smoothed by tanh."""

    __slots__ = ("coulomb_n", "mass_kg", "sign_scale", "viscous")

    def __init__(self, config: FeedForwardConfig) -> None:
        self.mass_kg = config.mass_kg
        self.coulomb_n = config.coulomb_n
        self.viscous = config.viscous_ns_per_m
        self.sign_scale = 1.0 / config.sign_velocity_m_s

    def force_n(self, v_ref: float, a_ref: float) -> float:
        return (
            self.mass_kg * a_ref
            + self.coulomb_n * math.tanh(v_ref * self.sign_scale)
            + self.viscous * v_ref
        )


@dataclass(frozen=True)
class FfPidConfig:
    """Feed-forward PID (docs/model.md §4): error e = k_pos·e_x + k_vel·e_v + k_acc·e_a into a PID.

    The error is in metres (k_vel in s, k_acc in s²); the PID turns it into a force at the
    cart (kp in N/m, ki in N/(m·s), kd in N·s/m).
    """

    k_pos: float = 1.0
    k_vel: float = 0.02
    k_acc: float = 0.0
    pid: PidConfig = field(default_factory=lambda: PidConfig(kp=8.0e4, ki=8.0e5, kd=0.0))

    def __post_init__(self) -> None:
        for name in ("k_pos", "k_vel", "k_acc"):
            check_gain(name, getattr(self, name))


class FfPid:
    """The feed-forward PID scheme; returns the total force at the cart (N)."""

    __slots__ = ("cfg", "pid")

    def __init__(self, config: FfPidConfig, period_s: float, antiwindup: str) -> None:
        self.cfg = config
        self.pid = Pid(period_s, antiwindup)

    def force_n(
        self,
        e_pos: float,
        e_vel: float,
        e_acc: float,
        offset_n: float,
        limit_n: float,
    ) -> float:
        c = self.cfg
        g = c.pid
        e = c.k_pos * e_pos + c.k_vel * e_vel + c.k_acc * e_acc
        return self.pid.update(e, g.kp, g.ki, g.kd, g.n, offset_n, limit_n)
