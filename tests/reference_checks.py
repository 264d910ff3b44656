"""The reference across switches: continuous and within the limits on consecutive cycles.

Samples are (cycle number, x_ref, v_ref, a_ref). Two samples of consecutive cycles must
be joined by some path whose jerk stays within jmax: the Taylor remainders of x, v and a
over one period are bounded by what jmax allows, and |v|, |a| stay within vmax, amax. A
jump in any of x, v, a at a switch breaks one of these by orders of magnitude (a 1 µm step
in x against jmax T³/6 = 5e-12 m at the default limits). Pairs of non-consecutive cycles
(a dropped telemetry frame, skipped deadlines) are not judged.
"""

from __future__ import annotations

from collections.abc import Iterable
from itertools import pairwise

from dmcd.trajectory import Limits

REL = 1e-9
ABS_X_M = 1e-15  # rounding of positions near 0.1 m (an ulp is 1.4e-17 m)


def check_continuous(
    samples: Iterable[tuple[int, float, float, float]], limits: Limits, period_s: float
) -> tuple[int, int]:
    """Assert the bounds on every consecutive pair; returns (pairs judged, pairs in all)."""
    vmax, amax, jmax = limits.vmax, limits.amax, limits.jmax
    dt = period_s
    judged = total = 0
    for (k0, x0, v0, a0), (k1, x1, v1, a1) in pairwise(sorted(samples)):
        total += 1
        assert abs(v1) <= vmax * (1 + REL) and abs(a1) <= amax * (1 + REL), (k1, v1, a1)
        if k1 != k0 + 1:
            continue
        judged += 1
        da = a1 - a0
        dv = v1 - v0 - a0 * dt
        dx = x1 - x0 - v0 * dt - 0.5 * a0 * dt * dt
        assert abs(da) <= jmax * dt * (1 + REL) + 1e-15, (k1, "a", da, jmax * dt)
        assert abs(dv) <= jmax * dt * dt / 2 * (1 + REL) + 1e-16, (k1, "v", dv)
        assert abs(dx) <= jmax * dt**3 / 6 * (1 + REL) + ABS_X_M, (k1, "x", dx)
    return judged, total
