"""Parameters of the simulated cart: the reference cart (docs/model.md §6), validated."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from dmcd.errors import ConfigError

# (field, unit, strictly positive?) for every float field; others are >= 0.
_FLOAT_FIELDS: tuple[tuple[str, str, bool], ...] = (
    ("mass_kg", "kg", True),
    ("pinion_radius_m", "m", True),
    ("gear_ratio", "", True),
    ("rotor_inertia_kgm2", "kg·m²", True),
    ("torque_max_nm", "N·m", True),
    ("backlash_m", "m", False),
    ("contact_stiffness_n_per_m", "N/m", True),
    ("contact_damping_ns_per_m", "N·s/m", False),
    ("coulomb_n", "N", False),
    ("static_n", "N", False),
    ("stribeck_velocity_m_s", "m/s", True),
    ("viscous_ns_per_m", "N·s/m", False),
    ("linear_scale_resolution_m", "m", False),
    ("noise_std_counts", "counts", False),
    ("motor_viscous_nms_per_rad", "N·m·s/rad", False),
)
SUBSTEPS_MAX = 1000
"""Upper bound on substeps per control period (beyond it a step costs milliseconds)."""


def _unit(unit: str) -> str:
    return f" {unit}" if unit else ""


@dataclass(frozen=True, slots=True)
class CartParams:
    """One cart with two motors behind backlash; SI units, named in each field.

    ``backlash_m`` is the TOTAL gap 2δ per motor, measured at the cart. ``noise_std_counts``
    is Gaussian noise added to each motor encoder before quantisation, drawn from
    ``random.Random(seed)``. ``linear_scale_resolution_m`` = 0 means no linear scale.
    """

    mass_kg: float = 8.0
    pinion_radius_m: float = 0.01
    gear_ratio: float = 5.0
    rotor_inertia_kgm2: float = 1.0e-5
    torque_max_nm: float = 0.5
    backlash_m: float = 0.2e-3
    contact_stiffness_n_per_m: float = 1e6
    contact_damping_ns_per_m: float = 200.0
    coulomb_n: float = 4.0
    static_n: float = 6.0
    stribeck_velocity_m_s: float = 1e-3
    viscous_ns_per_m: float = 20.0
    encoder_counts_per_turn: int = 8192
    linear_scale_resolution_m: float = 0.0
    noise_std_counts: float = 0.0
    seed: int = 0
    substeps: int = 16
    motor_viscous_nms_per_rad: float = 0.0

    def __post_init__(self) -> None:
        for name, unit, positive in _FLOAT_FIELDS:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"{name} must be a real number in{_unit(unit)}, got {value!r}")
            value = float(value)
            bound = "> 0" if positive else ">= 0"
            if not math.isfinite(value):
                raise ConfigError(f"{name} must be finite and {bound}{_unit(unit)}, got {value!r}")
            if (positive and not value > 0.0) or (not positive and value < 0.0):
                raise ConfigError(f"{name} must be {bound}{_unit(unit)}, got {value!r}")
            object.__setattr__(self, name, value)
        if self.static_n < self.coulomb_n:
            raise ConfigError(
                f"static_n must be >= coulomb_n ({self.coulomb_n!r} N), got {self.static_n!r}"
            )
        self._check_int("encoder_counts_per_turn", 1, None)
        self._check_int("substeps", 1, SUBSTEPS_MAX)
        self._check_int("seed", None, None)

    def _check_int(self, name: str, low: int | None, high: int | None) -> None:
        value = getattr(self, name)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{name} must be an integer, got {value!r}")
        if (low is not None and value < low) or (high is not None and value > high):
            allowed = f"in {low}..{high}" if high is not None else f">= {low}"
            raise ConfigError(f"{name} must be {allowed}, got {value!r}")

    @property
    def force_per_torque_n_per_nm(self) -> float:
        """Force at the cart per motor torque, n/d (1/m): 500 N per N·m for the defaults."""
        return self.gear_ratio / self.pinion_radius_m

    @property
    def reflected_mass_kg(self) -> float:
        """Rotor inertia seen at the cart, J·(n/d)² (kg): 2.5 kg for the defaults."""
        return self.rotor_inertia_kgm2 * self.force_per_torque_n_per_nm**2

    @property
    def metres_per_count(self) -> float:
        """Cart travel per quadrature count, 2π·d/(n·counts) (m): ≈ 1.534 µm by default."""
        return (
            2.0 * math.pi * self.pinion_radius_m / (self.gear_ratio * self.encoder_counts_per_turn)
        )

    @property
    def half_backlash_m(self) -> float:
        """Half the dead zone, δ (m): the motor is free while |y − x| ≤ δ."""
        return 0.5 * self.backlash_m


FIELD_NAMES = tuple(f.name for f in fields(CartParams))
