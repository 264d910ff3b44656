"""The standstill hold (issue 15): a preload dither, a one-period mean, a friction skip.

Under the split's opposed preload P the motors sit on opposite contacts: y_a = x + δ +
F_a/k and y_b = x − δ + F_b/k with F_a − F_b = P and F_a + F_b = F, the cart's force.
Lowering P by ΔP moves motor a back by ΔP/2k and motor b forward by as much: their mean
(what the controller reads, x + F/2k) and the force on the cart stay what they were, but
each encoder sweeps across its counts. Swept slowly over exactly n counts, the mean of
the centre-of-count readings over one period is the mean of the true motor positions
(the average of floor(u + s) over s uniform on [0, 1) is u), not a count's centre ±q/2
from it. The triangle's amplitude is ΔP = ``sweep_counts``·q·2k (from the loop's
``compliance_m_per_n`` = 1/2k); it only lowers the preload, so no torque grows.

On the reference cart the shortest window wins: 8 cycles (125 Hz, above the 100 Hz of a
2.5 kg motor on its 1e6 N/m contact) sweeps each motor 1.3-1.8 counts rather than one,
yet the window's mean stays within 0.1 µm rms of the true position at the end of 48
moves, and its 4 ms lag lets the hold stop micro-slips that a 40-cycle window (20 ms)
lets run past the target (bench/accuracy_sweep.py; README text of issue 15).

``Vernier`` keeps the running sum of the last ``period_cycles`` cart positions the loop
formed (x_meas − F/2k) and the dither's phase; plain floats, O(1) per cycle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from dmcd.control.pid import check_gain
from dmcd.errors import ConfigError


@dataclass(frozen=True)
class HoldConfig:
    """The standstill hold: on after the move has ended, within ``near_m`` of the target.

    ``sweep_counts``: counts each motor sweeps at the quasi-static amplitude;
    ``period_cycles``: the triangle's period and the average's window (even, ≥ 4);
    ``near_m``: the position error (instant reading)
    within which the averaged position replaces the instant one;
    ``moved_counts``: an instant position this far (counts) from the window's mean means
    the cart moves: the window restarts there, the instant position is used meanwhile;
    ``friction_skip_n_per_s``: with the averaged position in use, the P-PI integrator's
    force goes this fast (besides its own rate) towards the error's side up to the
    believed Coulomb force (``feedforward.coulomb_n``): any force below static friction
    leaves a stuck cart where it is, so crossing that band slowly only wastes time (a
    cart that stopped 1 µm past the target held at −5.7 N by the drag that brought it
    there takes seconds to be pulled back at the integrator's rate); 0 = off.
    """

    enabled: bool = True
    sweep_counts: int = 1
    period_cycles: int = 8
    near_m: float = 1e-5
    friction_skip_n_per_s: float = 200.0
    moved_counts: float = 1.0

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ConfigError(f"enabled must be true or false, got {self.enabled!r}")
        n = self.sweep_counts
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 16:
            raise ConfigError(f"sweep_counts must be an integer in 1..16, got {n!r}")
        p = self.period_cycles
        if isinstance(p, bool) or not isinstance(p, int) or not (4 <= p <= 10_000 and p % 2 == 0):
            raise ConfigError(f"period_cycles must be an even integer in 4..10000, got {p!r}")
        check_gain("near_m", self.near_m)
        check_gain("friction_skip_n_per_s", self.friction_skip_n_per_s)
        if not (math.isfinite(self.moved_counts) and self.moved_counts > 0.0):
            raise ConfigError(f"moved_counts must be > 0, got {self.moved_counts!r}")


class Vernier:
    """The dither's phase and the running average of the cart position (one period)."""

    __slots__ = ("_buf", "_index", "_inv_n", "_n", "_sum", "amplitude_nm", "filled", "phase")

    def __init__(self, config: HoldConfig, metres_per_count: float, torque_per_metre: float):
        """``torque_per_metre``: the preload change (N·m) that moves each motor 1 m on its
        contact, 1/(n/d · compliance) (the loop's mechanics)."""
        self._n = config.period_cycles
        self._inv_n = 1.0 / self._n
        self.amplitude_nm = config.sweep_counts * metres_per_count * torque_per_metre
        if not (math.isfinite(self.amplitude_nm) and self.amplitude_nm >= 0.0):
            raise ConfigError(f"dither amplitude must be finite, got {self.amplitude_nm!r}")
        self._buf = [0.0] * self._n
        self._sum = 0.0
        self._index = 0
        self.filled = 0  # samples in the window since the last reset (≤ period_cycles)
        self.phase = 0  # cycles into the triangle

    def reset(self) -> None:
        """Forget the window (the cart moved: old samples stand for another place)."""
        self._sum = 0.0
        self.filled = 0
        self._index = 0
        self.phase = 0

    def push(self, x_m: float) -> float:
        """Add this cycle's position; the mean of the window (of what it holds so far)."""
        i = self._index
        if self.filled == self._n:
            self._sum += x_m - self._buf[i]
        else:
            self._sum += x_m
            self.filled += 1
        self._buf[i] = x_m
        self._index = i + 1 if i + 1 < self._n else 0
        return self._sum / self.filled

    @property
    def full(self) -> bool:
        return self.filled == self._n

    def dither_nm(self) -> float:
        """This cycle's preload reduction (N·m): a triangle 0 → amplitude → 0 over a period;
        advances the phase."""
        k = self.phase
        self.phase = k + 1 if k + 1 < self._n else 0
        tri = 2.0 * k * self._inv_n
        return self.amplitude_nm * (tri if tri <= 1.0 else 2.0 - tri)
