"""What the runner needs of "two drives": feedback at the cycle's start, torques at its end.

It is the shape a CANopen bus imposes (SYNC → TPDOs in, RPDOs out), so that the direct
backend and the bus backend are interchangeable under the same runner.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Protocol


class Feedback(NamedTuple):
    """Both drives' encoders latched at the cycle's SYNC; ``ok`` is False if one is missing.

    ``scale_m`` is the cart's linear scale (m, floored to its resolution) when the cart has
    one, NaN otherwise. ``fault`` names a drive fault the backend has latched (a drive that
    left Operation enabled, an EMCY): the runner then takes the torque off and keeps it.
    """

    t_s: float
    counts_a: int
    counts_b: int
    ok: bool
    scale_m: float = math.nan
    fault: str | None = None


class DrivePair(Protocol):
    """Two torque-controlled drives on one cart."""

    def sync(self, t_s: float) -> Feedback:
        """Start the cycle at ``t_s``: latch and return both encoders."""
        ...

    def command(self, tau_a_nm: float, tau_b_nm: float) -> None:
        """End the cycle: the two torque targets (N·m, motor side)."""
        ...

    def close(self) -> None:
        """Torque off and release the backend."""
        ...
