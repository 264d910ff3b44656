"""Named simulation scenarios: the seed's claims as runs (README table, tests, benchmark).

Each scenario is a move and a list of ``--set`` overrides on the reference cart's
configuration, so that ``dmcd simulate --move X1 --from X0 --set ...`` reproduces it.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

from dmcd.config import apply_overrides
from dmcd.runtime.simulate import SimulationResult, simulate
from dmcd.schema import Config

FIG3 = (0.05, 0.10)
"""The seed's Figure 3 move in SI (m)."""

FAST = (
    "move.smax=1e7",
    "move.vmax=1",
    "move.amax=30",
    "move.jmax=1000",
    "controller.cascade.vel.ki=8e4",
)
"""The fast move of the README's gain-schedule figures: third order, within the torque."""

SEED_SCHEDULE = (
    "controller.schedule.near_position_m=2e-3",
    "controller.schedule.near_pos_scale=0.01",
    "controller.schedule.near_vel_scale=0.01",
    "controller.schedule.drop_velocity_error=true",
)
"""The seed's gain schedule (the default's zone and scales replaced; the default is on)."""

WINDUP = (
    "move.smax=1e7",  # third order: snap effectively unbounded, jerk-limited moves
    "move.vmax=1.0",
    "move.amax=45",  # more than the two motors give (≈ 36.5 m/s² at the lowered limit)
    "move.jmax=3000",
    "simulation.settle_tolerance_m=5e-5",  # settling judged on the oscillation's band
)


@dataclass(frozen=True)
class Scenario:
    """One run: what it shows, the move (m) and the overrides."""

    description: str
    x0_m: float
    x1_m: float
    overrides: tuple[str, ...] = ()

    def config(self, base: Config | None = None) -> Config:
        return apply_overrides(base or Config(), list(self.overrides))

    def run(self, base: Config | None = None) -> SimulationResult:
        return simulate(self.config(base), self.x1_m, self.x0_m)

    def command(self) -> str:
        sets = "".join(f" --set {item}" for item in self.overrides)
        return f"dmcd simulate --from {self.x0_m:g} --move {self.x1_m:g}{sets}"


SCENARIOS: dict[str, Scenario] = {
    "split": Scenario("Figure 3 move, C^N split on (the defaults)", *FIG3),
    "no-split": Scenario("same cart, same gains, no preload", *FIG3, ("split.eps_bw=0",)),
    "constant-preload": Scenario(
        "permanent opposing preload of the same eps_bw", *FIG3, ("split.form=constant",)
    ),
    "split-vs-trajectory": Scenario(
        "C^N split measured against the moving trajectory",
        *FIG3,
        ("split.reference=trajectory",),
    ),
    "schedule": Scenario(
        "the seed's gain schedule (P gains x1/100 within 2 mm, no velocity error)",
        *FIG3,
        SEED_SCHEDULE,
    ),
    "ppipi": Scenario(
        "P-PI-PI with the alpha-beta-gamma observer (30 Hz)",
        *FIG3,
        ("controller.scheme=ppipi", "observer.kind=abg"),
    ),
    "ffpid": Scenario("the feed-forward PID scheme", *FIG3, ("controller.scheme=ffpid",)),
    "linear-scale": Scenario(
        "a 0.1 µm linear scale on the cart as the position, no preload",
        *FIG3,
        (
            "drives.bus=direct",  # the scale is not on the CAN bus (yet)
            "plant.linear_scale_resolution_m=1e-7",
            "drives.linear_scale_resolution_m=1e-7",
            "controller.position_source=scale",
            "controller.cascade.pos_kp=40",  # the scale sees the cart: non-colocated, gentler
            "split.eps_bw=0",
        ),
    ),
    "windup-plain": Scenario(
        "I gain 8e4, third-order move beyond the torque limit, plain PI: diverges",
        *FIG3,
        (*WINDUP, "controller.cascade.vel.ki=8e4", "controller.antiwindup=off"),
    ),
    "windup-conditioned": Scenario(
        "the same with conditioned anti-windup",
        *FIG3,
        (*WINDUP, "controller.cascade.vel.ki=8e4", "controller.antiwindup=conditioned"),
    ),
    "windup-mild-plain": Scenario(
        "I gain 5e4: plain PI overshoots and rings but settles",
        *FIG3,
        (*WINDUP, "controller.cascade.vel.ki=5e4", "controller.antiwindup=off"),
    ),
    "windup-mild-conditioned": Scenario(
        "the same with conditioned anti-windup",
        *FIG3,
        (*WINDUP, "controller.cascade.vel.ki=5e4", "controller.antiwindup=conditioned"),
    ),
}


ACCURACY_TRAVEL_M = (-1.0, 1.0)
"""Where the accuracy moves start and end: the daemon's default soft limits."""
ACCURACY_DISTANCE_M = (1e-4, 0.2)
"""The accuracy moves' lengths: 0.1 mm to 0.2 m, drawn log-uniform (every decade alike)."""


def accuracy_moves(count: int, seed: int = 15) -> list[tuple[float, float]]:
    """``count`` seeded moves (x0, x1) in m: start uniform over the travel, length
    log-uniform over ``ACCURACY_DISTANCE_M``, directions alternating (both equally often);
    a move that would leave the travel goes the other way."""
    rng = random.Random(seed)
    low, high = ACCURACY_TRAVEL_M
    d_low, d_high = (math.log(d) for d in ACCURACY_DISTANCE_M)
    moves = []
    for k in range(count):
        x0 = rng.uniform(low, high)
        distance = math.exp(rng.uniform(d_low, d_high))
        sign = 1.0 if k % 2 == 0 else -1.0
        if not low <= x0 + sign * distance <= high:
            sign = -sign
        moves.append((x0, x0 + sign * distance))
    return moves
