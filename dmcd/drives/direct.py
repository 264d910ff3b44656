"""The direct backend: the simulated cart in memory, no bus, stepped by the runner's clock.

Torques written in cycle k act from the SYNC of cycle k+1 when ``delay_cycles`` is 1, as
a synchronous RPDO does on the bus (the default, so the two backends agree); with 0 they
act at once, over the period that follows the cycle that computed them.

Elapsed time: ``sync(t_s)`` advances the plant by the periods since the last SYNC,
round(Δt/T), once per period (at least one, as before, when t does not move on): a
runner that skipped deadlines finds the cart where real drives would have let it roll.
Over a gap the torques are those a synchronous RPDO leaves acting: the last applied
ones until this SYNC (``delay_cycles`` 1), the last written ones (0).
"""

from __future__ import annotations

import math

from dmcd.drives.interface import Feedback
from dmcd.errors import ConfigError
from dmcd.plant import Cart, CartParams


class DirectDrives:
    """Two drives on the in-memory plant; ``cart`` is exposed for the simulation's truth."""

    def __init__(
        self, params: CartParams, x0_m: float, period_s: float, delay_cycles: int = 1
    ) -> None:
        if type(delay_cycles) is not int or delay_cycles not in (0, 1):
            raise ConfigError(f"delay_cycles must be 0 or 1, got {delay_cycles!r}")
        self.cart = Cart(params, x0_m)
        self.period_s = period_s
        self.delay_cycles = delay_cycles
        self.active = (0.0, 0.0)  # torques acting on the plant now
        self.pending = (0.0, 0.0)  # written, waiting for the next SYNC
        self.started = False
        self.t_s = 0.0  # the last SYNC's time
        self._skip_after_s = 1.5 * period_s

    def sync(self, t_s: float) -> Feedback:
        if self.started:
            # the periods since the last SYNC pass under the torques that were active
            torques = self.active if self.delay_cycles else self.pending
            period = self.period_s
            self.cart.step(torques[0], torques[1], period)
            if t_s - self.t_s > self._skip_after_s:  # deadlines skipped: the cart rolled on
                for _ in range(round((t_s - self.t_s) / period) - 1):
                    self.cart.step(torques[0], torques[1], period)
            self.active = self.pending
        self.started = True
        self.t_s = t_s
        counts_a, counts_b = self.cart.encoder_counts()
        scale = self.cart.linear_scale_m()
        return Feedback(t_s, counts_a, counts_b, True, math.nan if scale is None else scale)

    def command(self, tau_a_nm: float, tau_b_nm: float) -> None:
        self.pending = (tau_a_nm, tau_b_nm)

    def close(self) -> None:
        self.active = self.pending = (0.0, 0.0)
