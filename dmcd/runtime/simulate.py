"""Closed-loop simulation in lockstep: one planned move on the simulated cart, judged on truth.

The runner, the core and the drive interface are the daemon's; only the clock (simulated
time, one period per cycle) and the backend (the plant in memory) differ.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from dmcd.control.loop import ControlLoop
from dmcd.errors import ConfigError
from dmcd.runtime.backends import open_backend
from dmcd.runtime.runner import COLUMNS, Runner
from dmcd.runtime.telemetry import Telemetry
from dmcd.schema import Config
from dmcd.trajectory import Trajectory, plan

MAX_CYCLES = 10_000_000


@dataclass(frozen=True)
class SimulationResult:
    """The run's telemetry (one row per cycle, ``COLUMNS``) and its summary figures."""

    trajectory: Trajectory
    x0_m: float
    x1_m: float
    columns: tuple[str, ...]
    rows: list[tuple[float, ...]]
    metrics: dict[str, Any]


def build_loop(config: Config) -> ControlLoop:
    return ControlLoop(
        config.controller,
        config.split,
        config.observer,
        config.drives.mechanics(),
        config.period_s,
        config.drives.torque_delay_cycles,
    )


def simulate(
    config: Config,
    x1_m: float,
    x0_m: float = 0.05,
    duration_s: float | None = None,
    progress: Callable[[int], None] | None = None,
    canlog: str | None = None,
) -> SimulationResult:
    """Hold ``x0_m``, move to ``x1_m`` from t = 0, run ``duration_s`` (default: move + after).

    The drives are those of ``drives.bus``: simulated EPOS3 drives on a virtual CAN bus
    (set up over SDO and enabled first; ``canlog`` records the bus) or the plant in memory.
    """
    for name, value in (("--move", x1_m), ("--from", x0_m)):
        if not math.isfinite(value):
            raise ConfigError(f"{name} must be a finite position in m, got {value!r}")
    traj = plan(x0_m, x1_m, config.move.limits(), config.move.profile)
    if duration_s is None:
        duration_s = traj.duration + config.simulation.after_move_s
    if not (math.isfinite(duration_s) and duration_s > 0.0):
        raise ConfigError(f"--duration must be > 0 s, got {duration_s!r}")
    period = config.period_s
    cycles = math.floor(duration_s / period + 1e-9) + 1
    if cycles > MAX_CYCLES:
        raise ConfigError(
            f"--duration gives {cycles} cycles at period_s={period}; at most {MAX_CYCLES}"
        )
    if config.drives.bus in ("socketcan", "ethercat"):  # real drives: never from simulate
        raise ConfigError(
            f"dmcd simulate needs the simulated cart: drives.bus {config.drives.bus} is for "
            "dmcd run (--bus direct simulates the file's cart without its drives)"
        )
    if canlog is not None and config.drives.bus == "direct":
        raise ConfigError("--canlog needs a CAN bus: drives.bus is direct")
    backend = open_backend(config, x0_m, canlog)
    try:
        loop = build_loop(config)
        loop.follow(traj, 0.0, traj.duration, x1_m)
        cart = backend.cart
        assert cart is not None  # the simulated plant (bus virtual or direct)

        def truth() -> tuple[float, float, float, float]:
            g_a, g_b = cart.gaps_m()
            return (cart.x_m, cart.v_m_s, g_a, g_b)

        telemetry = Telemetry(COLUMNS, cycles)
        runner = Runner(
            loop, backend.drives, period, telemetry, truth, config.drives.max_missed_feedback
        )

        def tick(done: int) -> None:  # between cycles: bus anomalies, then the caller's
            backend.report()
            if progress is not None:
                progress(done)

        runner.run_lockstep(cycles, tick)
    finally:
        try:
            backend.report()
        finally:
            backend.close()
    rows = telemetry.snapshot()
    metrics = summarise(rows, traj, x0_m, x1_m, config, loop)
    metrics["bus"] = config.drives.bus
    metrics["missed_feedback"] = runner.missed_total
    metrics["fault"] = runner.fault
    if backend.bus is not None:
        metrics["bus_anomalies"] = {k: v for k, v in backend.bus.anomalies.items() if v}
    return SimulationResult(traj, x0_m, x1_m, COLUMNS, rows, metrics)


def summarise(
    rows: list[tuple[float, ...]],
    traj: Trajectory,
    x0_m: float,
    x1_m: float,
    config: Config,
    loop: ControlLoop,
) -> dict[str, Any]:
    """The figures ``dmcd simulate --json`` prints (SI units; errors on the true position)."""
    col = {name: i for i, name in enumerate(COLUMNS)}
    it, ix, ixr = col["t"], col["x_true"], col["x_ref"]
    ita, itb = col["tau_a"], col["tau_b"]
    period = config.period_s
    t_end = traj.duration
    tol = config.simulation.settle_tolerance_m
    sigma = 1.0 if x1_m >= x0_m else -1.0
    last_out = -1
    for k, row in enumerate(rows):
        if row[it] >= t_end - 1e-12 and abs(row[ix] - x1_m) > tol:
            last_out = k
    settle: float | None
    if last_out == len(rows) - 1 or rows[-1][it] < t_end - 1e-12:
        settle = None  # outside at the end, or the run ended before the move did
    elif last_out < 0:
        settle = 0.0
    else:
        settle = max(0.0, rows[last_out + 1][it] - t_end)
    window = config.simulation.standstill_window_s
    t_last = rows[-1][it]
    tail = [row[ix] - x1_m for row in rows if row[it] > t_last - window + 1e-12]
    moving = [row[ixr] - row[ix] for row in rows if row[it] <= t_end]
    seen = [row[ixr] - row[col["x"]] for row in rows if row[it] <= t_end]
    energy = sum(row[ita] ** 2 + row[itb] ** 2 for row in rows) * period
    return {
        "duration": t_end,
        "settle_time": settle,
        "final_error": rows[-1][ix] - x1_m,
        "final_error_measured": rows[-1][col["x"]] - x1_m,
        "max_following_error": max(abs(row[ixr] - row[ix]) for row in rows),
        "rms_following_error": math.sqrt(sum(e * e for e in moving) / len(moving)),
        "rms_following_error_measured": math.sqrt(sum(e * e for e in seen) / len(seen)),
        "overshoot": max(0.0, max(sigma * (row[ix] - x1_m) for row in rows)),
        "rms_error_standstill": math.sqrt(sum(e * e for e in tail) / len(tail)),
        "max_error_standstill": max(abs(e) for e in tail),
        "energy": energy,
        "peak_torque": max(max(abs(row[ita]), abs(row[itb])) for row in rows),
        "cycles": len(rows),
        "zone_switches": loop.cascade.switches,
        "simulated_s": len(rows) * period,
    }
