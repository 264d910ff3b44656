"""Every unit conversion between dmcd (SI) and the drives' object dictionary, in one place.

Position actual 0x6064 is in quadrature counts of the motor encoder; target torque 0x6071
and torque actual 0x6077 are in per mille of the motor rated torque 0x6076 (CiA 402 CST);
maxon's current mode setting value 0x2030 and current actual 0x6078 are in mA, torque =
current × torque constant. Built once from the configuration; the per-cycle methods are
plain float arithmetic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from dmcd.errors import ConfigError

INT16_MAX = 32767


def _round_int16(value: float) -> int:
    """Round half away from zero and clamp to INT16 (a PDO field never overflows)."""
    if value != value:
        return 0
    if value >= INT16_MAX:
        return INT16_MAX
    if value <= -INT16_MAX:
        return -INT16_MAX
    return math.floor(value + 0.5) if value >= 0.0 else -math.floor(-value + 0.5)


@dataclass(frozen=True)
class Units:
    """Scale factors from the drives' configuration (SI on dmcd's side)."""

    metres_per_count: float
    rated_torque_nm: float
    torque_constant_nm_per_a: float

    def __post_init__(self) -> None:
        for name in ("metres_per_count", "rated_torque_nm", "torque_constant_nm_per_a"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"{name} must be a finite number > 0, got {value!r}")

    # -- position -------------------------------------------------------------------------

    def counts_to_m(self, counts: int) -> float:
        return counts * self.metres_per_count

    def m_to_counts(self, x_m: float) -> int:
        return math.floor(x_m / self.metres_per_count)

    # -- torque as per mille of the rated torque (CST) ------------------------------------

    def torque_to_permille(self, tau_nm: float) -> int:
        return _round_int16(tau_nm * 1000.0 / self.rated_torque_nm)

    def permille_to_torque(self, permille: int) -> float:
        return permille * self.rated_torque_nm / 1000.0

    @property
    def rated_torque_mnm(self) -> int:
        """0x6076 in mNm (the generic CiA 402 unit; EPOS4 would use µNm)."""
        return round(self.rated_torque_nm * 1000.0)

    def max_torque_permille(self, torque_max_nm: float) -> int:
        """0x6072 for a torque limit; UNSIGNED16, at least 1 ‰."""
        value = round(torque_max_nm * 1000.0 / self.rated_torque_nm)
        if not 1 <= value <= 0xFFFF:
            raise ConfigError(
                f"torque_max_nm = {torque_max_nm!r} N·m is {value} ‰ of the rated torque "
                f"{self.rated_torque_nm!r} N·m; 0x6072 takes 1..65535 ‰"
            )
        return value

    # -- torque as a current (maxon current mode) -----------------------------------------

    def torque_to_ma(self, tau_nm: float) -> int:
        return _round_int16(tau_nm * 1000.0 / self.torque_constant_nm_per_a)

    def ma_to_torque(self, milliamps: int) -> float:
        return milliamps * self.torque_constant_nm_per_a / 1000.0

    @property
    def torque_constant_unm_per_a(self) -> int:
        """0x6410:6 in µN·m/A (dmcd's model object for current mode)."""
        return round(self.torque_constant_nm_per_a * 1e6)
