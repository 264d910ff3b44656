"""How far a cart can run while its drives wait for a dead master, and what the bus carries.

When the master dies (or its cycle hangs), the synchronous RPDOs stop and every drive
keeps applying the last torque it was given: a synchronous RPDO acts at the next SYNC,
and with no new one the old target stays. The drives notice only through their
heartbeat consumer 0x1016 (CiA 301: it starts at the first heartbeat received and trips
when none came for the consumer time), then apply the abort-connection option 0x6007.
Worst case: the master dies just after a heartbeat, holding both motors at full torque;
the cart accelerates for the whole consumer time.

On EtherCAT (``drives.bus: ethercat``) the drives' wait is their sync-manager watchdog
(``drives.heartbeat_timeout_ms`` after the last process-data frame, then SAFE-OP and the
torque off): the same distance for the same time; a stall is noticed once it exceeds
the watchdog less one period (a frame goes out every period), and there is no CAN bus
time to count.

``python -m dmcd.drives.safety config/cart.yaml`` (EtherCAT) or ``config/cart-can.yaml``
(CAN) prints the figures for a configuration; ``tests/test_drive_safety.py`` asserts the
ones the README gives.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from dmcd.schema import Config

BITRATE_BIT_S = 1_000_000  # the cart's CAN bus
TPDO1_BYTES = 8  # statusword u16, position actual i32, torque/current actual i16
RPDO1_BYTES = 4  # controlword u16, target torque/current i16
HEARTBEAT_BYTES = 1  # the NMT state


def frame_bits(data_bytes: int) -> tuple[int, int]:
    """(bits without stuffing, worst case with stuffing) of a standard 11-bit data frame:
    47 bits of frame around 8 per data byte, and at most one stuff bit per 4 of the 34 + 8n
    stuffed bits (ISO 11898 stuffing after five equal bits; the same formula as
    bench/bench_bus.py, whose measured 429 µs a cycle this reproduces)."""
    plain = 47 + 8 * data_bytes
    return plain, plain + (34 + 8 * data_bytes - 1) // 4


@dataclass(frozen=True)
class DeadMaster:
    """The worst case of a dead master for one configuration (SI)."""

    acceleration_m_s2: float  # both motors at full torque, no friction, no preload
    wait_s: float  # the drives' consumer time: from the last heartbeat to their reaction
    start_speed_m_s: float  # the cart's speed when the master died
    speed_at_reaction_m_s: float
    distance_m: float  # travelled while the drives wait
    tolerated_stall_s: float  # a master stall shorter than this goes unnoticed


def full_torque_acceleration_m_s2(config: Config) -> float:
    """Both motors at ``drives.torque_max_nm`` on the plant's mass plus both rotors'
    reflected inertia, J·(n/d)² each (docs/model.md §6: 8 kg + 2 × 2.5 kg = 13 kg, 500 N:
    38.5 m/s²).

    Friction (it opposes motion) and the split's preload (the motors pulling against
    each other, 2·τmax − eps_bw of drive: 36.5 m/s² with eps_bw = 0.05 N·m) are left out:
    the worst case."""
    d, p = config.drives, config.plant
    force_per_torque = d.gear_ratio / d.pinion_radius_m  # N at the cart per N·m at a motor
    mass_kg = p.mass_kg + 2.0 * p.rotor_inertia_kgm2 * force_per_torque**2
    return 2.0 * d.torque_max_nm * force_per_torque / mass_kg


def dead_master(config: Config, start_speed_m_s: float = 0.0) -> DeadMaster:
    """The distance the cart covers at full torque during the drives' consumer time (on
    EtherCAT their SM watchdog) ``drives.heartbeat_timeout_ms``, from ``start_speed_m_s``
    (the direction of the torque): ``v0·T + a·T²/2``."""
    d = config.drives
    a = full_torque_acceleration_m_s2(config)
    wait = d.heartbeat_timeout_ms / 1000.0
    return DeadMaster(
        acceleration_m_s2=a,
        wait_s=wait,
        start_speed_m_s=start_speed_m_s,
        speed_at_reaction_m_s=start_speed_m_s + a * wait,
        distance_m=start_speed_m_s * wait + 0.5 * a * wait * wait,
        tolerated_stall_s=wait - _sign_of_life_s(config),
    )


def _sign_of_life_s(config: Config) -> float:
    """How often the drives hear from a live master: its heartbeat on CAN, its
    process-data frame (every period) on EtherCAT."""
    if config.drives.bus == "ethercat":
        return config.period_s
    return config.drives.master_heartbeat_ms / 1000.0


@dataclass(frozen=True)
class BusTime:
    """Bus time per control cycle at 1 Mbit/s (µs), steady state."""

    per_cycle_us: float  # without bit stuffing
    worst_case_us: float  # with worst-case stuffing
    heartbeats_us: float  # the three heartbeats' share (no stuffing)
    period_us: float

    @property
    def load(self) -> float:
        return self.per_cycle_us / self.period_us


def bus_time(config: Config) -> BusTime:
    """One SYNC, one TPDO1 and one RPDO1 per drive every cycle, the master's heartbeat
    every ``master_heartbeat_ms`` and each drive's every ``drive_heartbeat_ms``."""
    d = config.drives
    period_s = config.period_s
    sync, tpdo, rpdo, beat = (frame_bits(n) for n in (0, TPDO1_BYTES, RPDO1_BYTES,
                                                       HEARTBEAT_BYTES))  # fmt: skip
    beats_per_cycle = period_s * (1000.0 / d.master_heartbeat_ms + 2000.0 / d.drive_heartbeat_ms)
    us_per_bit = 1e6 / BITRATE_BIT_S
    plain = (sync[0] + 2 * tpdo[0] + 2 * rpdo[0]) * us_per_bit
    worst = (sync[1] + 2 * tpdo[1] + 2 * rpdo[1]) * us_per_bit
    beats = beats_per_cycle * beat[0] * us_per_bit
    return BusTime(plain + beats, worst + beats_per_cycle * beat[1] * us_per_bit, beats,
                   period_s * 1e6)  # fmt: skip


def report(config: Config) -> str:
    """The figures, as the README quotes them."""
    d = config.drives
    rest, moving = dead_master(config), dead_master(config, config.move.vmax)
    stall = f"a master stall up to {rest.tolerated_stall_s * 1e3:.0f} ms goes unnoticed"
    if d.bus == "ethercat":
        watch = (f"EtherCAT: the slaves' SM watchdog {d.heartbeat_timeout_ms} ms "
                 f"(drives.heartbeat_timeout_ms), a process-data frame every "
                 f"{config.period_s * 1e3:g} ms: {stall}")  # fmt: skip
        bus_line = "bus: EtherCAT, one process-data frame per cycle (no CAN bus time)"
    else:
        watch = (f"master heartbeat every {d.master_heartbeat_ms} ms, drives' consumer time "
                 f"{d.heartbeat_timeout_ms} ms: {stall}")  # fmt: skip
        bus = bus_time(config)
        bus_line = (f"bus: {bus.per_cycle_us:.1f} µs per {bus.period_us:.0f} µs cycle "
                    f"({100 * bus.load:.1f} %; {bus.worst_case_us:.1f} µs with worst-case "
                    f"stuffing), heartbeats {bus.heartbeats_us:.1f} µs of it")  # fmt: skip
    return "\n".join((
        f"full torque: {rest.acceleration_m_s2:.2f} m/s² (2 × {d.torque_max_nm} N·m)",
        watch,
        f"dead master, from rest: {rest.distance_m * 1e3:.2f} mm, "
        f"{rest.speed_at_reaction_m_s:.3f} m/s when the drives react",
        f"dead master, from move.vmax {config.move.vmax} m/s: {moving.distance_m * 1e3:.2f} mm, "
        f"{moving.speed_at_reaction_m_s:.3f} m/s",
        bus_line,
    ))  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    from dmcd.config import load_yaml
    from dmcd.schema import Config

    args = sys.argv[1:] if argv is None else argv
    config = load_yaml(Config, args[0]) if args else Config()
    print(report(config))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
