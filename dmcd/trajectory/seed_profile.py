"""The seed's nested 15-segment profile (docs/model.md §3, steps 1–5).

Snap ``+d 0 -d 0 -d 0 +d | 0 | -d 0 +d 0 +d 0 -d`` with durations
``t_d t_j t_d t_a t_d t_j t_d | t_v | ...``: the jerk returns to zero at peak velocity.
Optimal when the move cruises at v̂, up to ~7.5 % slow on short moves.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from dmcd.trajectory.roots import poly_root_increasing


@dataclass(frozen=True, slots=True)
class SeedTimes:
    """Durations (s) of the nested profile and which bound ended each growth step."""

    t_d: float
    t_j: float
    t_a: float
    t_v: float
    binding: tuple[str, ...]

    @property
    def accel_time(self) -> float:
        return 4.0 * self.t_d + 2.0 * self.t_j + self.t_a

    @property
    def duration(self) -> float:
        return 2.0 * self.accel_time + self.t_v


def seed_times(distance: float, vmax: float, amax: float, jmax: float, smax: float) -> SeedTimes:
    """Steps 1–4 of the seed: grow t_d, t_j, t_a, t_v in turn until a bound binds."""
    length = abs(distance)
    if length == 0.0:
        return SeedTimes(0.0, 0.0, 0.0, 0.0, ("distance",))
    # Step 1: t_d, limited by distance, velocity, acceleration or jerk.
    cands = {
        "distance": (length / (8.0 * smax)) ** 0.25,
        "velocity": (vmax / (2.0 * smax)) ** (1.0 / 3.0),
        "acceleration": math.sqrt(amax / smax),
        "jerk": jmax / smax,
    }
    first = min(cands, key=cands.__getitem__)
    t_d = cands[first]
    binding = [first]
    t_j = t_a = 0.0
    stage = first
    if stage == "jerk":
        # Step 2: constant-jerk time t_j (seed eq. 13-15), each relation solved for t_j.
        # distance: 2 d t_d (t_d + t_j)(2 t_d + t_j)^2 = L, a polynomial in t_j.
        k = 2.0 * smax * t_d
        dist_c = [
            k * 4.0 * t_d**3,
            k * 8.0 * t_d**2,
            k * 5.0 * t_d,
            k,
        ]
        c2 = {
            "distance": poly_root_increasing(dist_c, length),
            "acceleration": max(amax / (smax * t_d) - t_d, 0.0),
            # velocity: d t_d (t_d + t_j)(2 t_d + t_j) = v̂
            "velocity": poly_root_increasing(
                [smax * t_d * 2.0 * t_d**2, smax * t_d * 3.0 * t_d, smax * t_d], vmax
            ),
        }
        stage = min(c2, key=c2.__getitem__)
        t_j = c2[stage]
        binding.append(stage)
    if stage == "acceleration":
        # Step 3: constant-acceleration time t_a (seed eq. 16 and 15 solved for t_a).
        a_p = smax * t_d * (t_d + t_j)
        b = 2.0 * t_d + t_j
        c = 4.0 * t_d + 2.0 * t_j
        # a_p (b + t_a)(c + t_a) = L: t_a^2 + (b + c) t_a + b c - L / a_p = 0
        c3 = {
            "distance": poly_root_increasing([b * c, b + c, 1.0], length / a_p),
            "velocity": max(vmax / a_p - b, 0.0),
        }
        stage = min(c3, key=c3.__getitem__)
        t_a = c3[stage]
        binding.append(stage)
    t_v = 0.0
    if stage == "velocity":
        # Step 4: cruise for the distance left at the peak velocity.
        a_p = smax * t_d * (t_d + t_j)
        v_p = a_p * (2.0 * t_d + t_j + t_a)
        # v_p underflows to 0 for a speed below float resolution (a stop from v = 5e-324):
        # no cruise can cover the distance; a caller's end check refuses such a move
        t_v = max(length / v_p - (4.0 * t_d + 2.0 * t_j + t_a), 0.0) if v_p > 0.0 else math.inf
        binding.append("distance")
    return SeedTimes(t_d, t_j, t_a, t_v, tuple(binding))


def accel_pieces(smax: float, t_d: float, t_j: float, t_a: float) -> list[tuple[float, float]]:
    """(snap, duration) of the seed's 7-piece acceleration phase, for a positive move."""
    return [
        (smax, t_d),
        (0.0, t_j),
        (-smax, t_d),
        (0.0, t_a),
        (-smax, t_d),
        (0.0, t_j),
        (smax, t_d),
    ]


def seed_pieces(times: SeedTimes, smax: float, sign: float) -> list[tuple[float, float]]:
    """Step 5: the 15 (snap, duration) pieces, signed by the direction of the move."""
    acc = accel_pieces(smax, times.t_d, times.t_j, times.t_a)
    dec = [(-s, d) for s, d in acc]
    return [(sign * s, d) for s, d in [*acc, (0.0, times.t_v), *dec]]


def seed_distance_check(smax: float, times: SeedTimes) -> float:
    """Distance (m) the times cover, for tests: v_p (T_acc + t_v)."""
    a_p = smax * times.t_d * (times.t_d + times.t_j)
    v_p = a_p * (2.0 * times.t_d + times.t_j + times.t_a)
    return v_p * (times.accel_time + times.t_v)


__all__ = ["SeedTimes", "accel_pieces", "seed_distance_check", "seed_pieces", "seed_times"]
