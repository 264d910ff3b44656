"""Running ``dmcd identify``'s test motion on a backend: the checks, then the cycles.

The drives are those of ``drives.bus``, opened as ``dmcd simulate`` and ``dmcd run`` open
them (``open_backend``): the simulated EPOS3 drives on a virtual CAN bus, run in lockstep
(bit-for-bit repeatable), or the plant in memory; a real bus (socketcan, udp_multicast,
ethercat) is run paced by the clock, one cycle per absolute deadline at the period. The
cycle is the drive path the daemon uses: ``sync``, the experiment's torques, ``command``.

Refused before any torque: the start at or beyond a soft limit, or the travel window
(``identify.travel_m`` centred on the start) crossing one; a position that is not homed
(``daemon.homed_at_start`` false and no ``position_m`` given); drives that are faulted or
not enabled. Aborted with the torque off: a drive fault, feedback missing
``drives.max_missed_feedback`` cycles in a row, the cart leaving the travel window.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from dmcd.drives import cia402
from dmcd.identify import (
    Estimates,
    Experiment,
    Fits,
    IdentifyError,
    Progress,
    Record,
    longest_s,
)
from dmcd.runtime.backends import Backend, open_backend
from dmcd.schema import Config


@dataclass
class Identification:
    """A finished test motion: the estimates, the fits and the record behind them."""

    estimates: Estimates
    fits: Fits
    record: Record
    phase_spans: list[tuple[str, float, float]]
    x0_m: float
    bus: str
    truth: dict[str, float] | None = None  # the simulated plant's values (None: a real cart)
    anomalies: dict[str, int] = field(default_factory=dict)


def truth_of(config: Config) -> dict[str, float]:
    """The simulated plant's values, in the estimates' terms (for comparison)."""
    p = config.plant
    return {
        "mass_kg": p.mass_kg,
        "rotor_inertia_kgm2": p.rotor_inertia_kgm2,
        "rotor_reflected_kg": p.reflected_mass_kg,
        "moving_mass_kg": p.mass_kg + 2.0 * p.reflected_mass_kg,
        "backlash_m": p.backlash_m,
        "contact_stiffness_n_per_m": p.contact_stiffness_n_per_m,
        "coulomb_n": p.coulomb_n,
        "static_n": p.static_n,
        "viscous_ns_per_m": p.viscous_ns_per_m,
    }


def check_start(config: Config, x0_m: float) -> None:
    """Refuse a start at or beyond a soft limit, or a window that crosses one."""
    d = config.daemon
    half = 0.5 * config.identify.travel_m
    lo, hi = x0_m - half, x0_m + half
    where = (f"the cart stands at {x0_m:.6f} m; the test motion needs identify.travel_m = "
             f"{config.identify.travel_m:g} m centred on it, [{lo:.6f}, {hi:.6f}] m")  # fmt: skip
    if x0_m >= d.soft_max_m or hi > d.soft_max_m:
        raise IdentifyError(
            f"refused at a soft limit: {where}, beyond daemon.soft_max_m = {d.soft_max_m:g} m: "
            f"move the cart to at most {d.soft_max_m - half:.6f} m first"
        )
    if x0_m <= d.soft_min_m or lo < d.soft_min_m:
        raise IdentifyError(
            f"refused at a soft limit: {where}, beyond daemon.soft_min_m = {d.soft_min_m:g} m: "
            f"move the cart to at least {d.soft_min_m + half:.6f} m first"
        )


def check_homed(config: Config, position_m: float | None) -> None:
    if position_m is None and not config.daemon.homed_at_start:
        raise IdentifyError(
            "refused: the position is not homed (daemon.homed_at_start is false: the "
            "incremental encoders start from 0 where the cart stands), so the soft limits "
            "mean nothing: give the cart's position now with --position X (m), measured at "
            "your reference mark"
        )


def check_drives(backend: Backend) -> None:
    """Refuse faulted drives, or drives that are not in Operation enabled."""
    drives = backend.drives
    fault = drives.fault
    in_fault = [d.node_id for d in drives.drives if d.state is cia402.State.FAULT]
    if fault is not None or in_fault:
        cause = fault or f"node {', '.join(map(str, in_fault))} in CiA 402 FAULT"
        raise IdentifyError(f"refused while faulted: {cause}; clear the fault first "
                            "(the drives' fault reset, or dmcctl reset on the daemon)")  # fmt: skip
    if not drives.enabled:
        states = ", ".join(f"node {d.node_id}: {cia402.State(int(d.state)).name}"  # type: ignore[call-overload]
                           for d in drives.drives)  # fmt: skip
        raise IdentifyError(f"refused: the drives are not enabled ({states})")


def identify(
    config: Config,
    position_m: float | None = None,
    progress: Progress | None = None,
    backend: Backend | None = None,
    between: Callable[[Backend, int], None] | None = None,
) -> Identification:
    """Open the configured drives (unless ``backend`` is given: it is closed at the end),
    check, run the test motion and return what it found.

    ``position_m``: the cart's position now (m), declared as ``set_position`` does; None:
    the encoders' own coordinate (the simulated cart's is known; a real one must be homed).
    ``between(backend, k)``: called between cycles (tests inject faults with it).
    """
    check_homed(config, position_m)
    x_sim = config.daemon.start_position_m
    if backend is None and config.drives.bus in ("virtual", "direct"):
        check_start(config, x_sim if position_m is None else position_m)
    if backend is None:
        backend = open_backend(config, x_sim)
    try:
        return _run(config, backend, position_m, progress, between)
    finally:
        try:
            backend.report()
        finally:
            backend.close()


def _run(
    config: Config,
    backend: Backend,
    position_m: float | None,
    progress: Progress | None,
    between: Callable[[Backend, int], None] | None,
) -> Identification:
    drives = backend.drives
    period = config.period_s
    pacer = None
    start_ns = 0
    realtime = backend.cart is None and backend.sim is None
    if realtime:  # a real bus: the clock paces it, with the daemon's real-time set-up
        from dmcd.drives.startup import Pacer
        from dmcd.runtime import rt
        from dmcd.runtime.clock import clock_nanosleep_sleeper, relative_sleeper

        d = config.daemon
        report = rt.apply(d.fifo_priority or None, d.lock_memory, True)
        for warning in report.warnings:
            if progress is not None:
                progress(f"real-time set-up: {warning}")
        sleeper = clock_nanosleep_sleeper() or relative_sleeper(time.monotonic_ns)
        pacer = Pacer(period, time.monotonic_ns, sleeper)
        start_ns = pacer.next_ns
    experiment: Experiment | None = None
    max_missed = config.drives.max_missed_feedback
    max_cycles = round(1.5 * longest_s(config) / period) + 1000
    missed = 0
    last = (0.0, 0.0)
    k = reported = 0
    try:
        while True:
            if pacer is not None:
                pacer.wait()
                # the deadline's own cycle: a passed deadline was skipped, not run late
                k = (pacer.next_ns - start_ns) // pacer.period_ns - 1
            fb = drives.sync(k * period)
            if experiment is None:
                if not fb.ok:  # the first feedback decides the coordinate: wait for it
                    missed += 1
                    if missed >= max_missed:
                        raise IdentifyError(f"refused: no feedback from the drives in "
                                            f"{missed} cycles")  # fmt: skip
                    drives.command(0.0, 0.0)
                    k += 1
                    continue
                check_drives(backend)
                mpc = config.drives.mechanics().metres_per_count
                raw = (fb.counts_a + fb.counts_b + 1) * 0.5 * mpc
                offset = 0.0 if position_m is None else position_m - raw
                check_start(config, raw + offset)
                experiment = Experiment(config, offset, progress)
                missed = 0
            if fb.fault is not None:
                raise IdentifyError(f"aborted in phase {experiment.phase_name}: faulted: "
                                    f"{fb.fault}")  # fmt: skip
            if not fb.ok:
                missed += 1
                if missed >= max_missed:
                    raise IdentifyError(f"aborted in phase {experiment.phase_name}: feedback "
                                        f"missing in {missed} cycles in a row")  # fmt: skip
                drives.command(*last)
            else:
                missed = 0
                out = experiment.step(k * period, fb.counts_a, fb.counts_b)
                if out is None:
                    drives.command(0.0, 0.0)
                    break
                last = out
                drives.command(*out)
            k += 1
            if k >= max_cycles:  # the script is finite: this is a bug, stopped safely
                raise IdentifyError(f"aborted in phase {experiment.phase_name}: the test "
                                    f"motion ran {k} cycles, longer than it can")  # fmt: skip
            if k - reported >= 1000:  # the bus's anomalies, now and then, between cycles
                reported = k
                backend.report()
            if between is not None:
                between(backend, k)
    except BaseException:
        try:  # the torque off at once (the next SYNC applies it), the drives disabled
            drives.command(0.0, 0.0)
            drives.disable()
        finally:
            raise
    finally:
        if realtime:
            from dmcd.runtime import rt

            rt.thaw_gc()
            rt.reset_scheduler()
            rt.unlock_memory()
    assert experiment is not None
    anomalies: dict[str, int] = {}
    if backend.bus is not None:
        anomalies = {key: v for key, v in backend.bus.anomalies.items() if v}
    truth = truth_of(config) if backend.cart is not None else None
    return Identification(experiment.estimates, experiment.fits, experiment.record,
                          experiment.phase_spans, experiment.x0_m, config.drives.bus, truth,
                          anomalies)  # fmt: skip


def as_dict(result: Identification, config: Config) -> dict[str, Any]:
    """The figures ``dmcd identify --json`` prints (SI)."""
    from dmcd.identify import fragment, plant_values

    est = result.estimates
    found = plant_values(est, config)
    doc: dict[str, Any] = {
        "bus": result.bus,
        "start_m": result.x0_m,
        "cycles": len(result.record.t_s),
        "simulated_s": len(result.record.t_s) * config.period_s,
        "estimates": {
            "gap_a_m": est.gap_a_m,
            "gap_b_m": est.gap_b_m,
            "gap_sum_m": est.gap_sum_m,
            "backlash_m": est.backlash_m,
            "contact_stiffness_n_per_m": est.stiffness_n_per_m,
            "static_forward_n": est.static_forward_n,
            "static_backward_n": est.static_backward_n,
            "static_n": est.static_n,
            "coulomb_n": est.coulomb_n,
            "coulomb_forward_n": est.coulomb_forward_n,
            "coulomb_backward_n": est.coulomb_backward_n,
            "viscous_ns_per_m": est.viscous_ns_per_m,
            "moving_mass_kg": est.moving_mass_kg,
            "rotor_a_reflected_kg": est.rotor_a_kg,
            "rotor_b_reflected_kg": est.rotor_b_kg,
            "mass_kg": est.cart_mass_kg,
            "rotor_inertia_kgm2": found["rotor_inertia_kgm2"],
        },
        "phases": [{"name": n, "t0": a, "t1": b} for n, a, b in result.phase_spans],
        "fragment": fragment(est, config),
        "bus_anomalies": result.anomalies,
    }
    if result.truth is not None:
        doc["plant"] = result.truth
        errors: dict[str, float] = {}
        for key, value in doc["estimates"].items():
            true = result.truth.get(key)
            if true is not None and value is not None and true != 0.0:
                errors[key] = value / true - 1.0
        for key in ("gap_a_m", "gap_b_m"):
            errors[key] = doc["estimates"][key] / result.truth["backlash_m"] - 1.0
        doc["relative_errors"] = errors
    return doc
