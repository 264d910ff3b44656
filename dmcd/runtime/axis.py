"""One DMC pair as an axis of a machine: its drives, control loop, supervisor, motion
state, homing and soft limits. Knows no socket: a refused command raises
:class:`dmcd.errors.CommandError`, which the server answers as a JSON-RPC error.

Motion is one of ``hold``, ``move`` (a planned step), ``jog`` (to a velocity, held),
``track`` (a reference function, checked every cycle by a :class:`TrackGuard`), ``stop``
(a planned stop from whatever state the reference was in) and ``quickstop``.

Switching while moving (a retarget, a jog, a re-plan under new limits): the new plan
starts from the running reference's exact state at the cycle in which it takes effect
(:meth:`Axis.state_at`), so x, v, a and j are continuous across the switch. Downstream of
a switch nothing is reset, on purpose: ``ControlLoop.follow`` only swaps the reference
(the observer, the PID integrators with the friction force they carry, the gain
schedule's zone stay: the reference is continuous, so the controller's state stays right
and the torque has no step). ``settled`` needs the reference to have ended, so its timer
starts over for a new target.

The axis reaches its drives only through the :class:`dmcd.drives.interface.DrivePair`
they are: set-up, enable, disable, quick stop, reset, reset communication, the cycle's
feedback and command, and their health.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from typing import Any, cast

import structlog

from dmcd.control.loop import ControlLoop
from dmcd.drives import cia402
from dmcd.drives.interface import DrivePair
from dmcd.errors import (
    BUSY,
    FAULTED,
    INVALID_PARAMS,
    NOT_ENABLED,
    NOT_HOMED,
    OUTSIDE_LIMITS,
    CommandError,
    ConfigError,
    PlanningError,
)
from dmcd.plant import Cart
from dmcd.runtime.runner import COLUMNS, Runner
from dmcd.runtime.simulate import build_loop
from dmcd.runtime.supervisor import STOP, Fault, Supervisor
from dmcd.runtime.telemetry import Telemetry
from dmcd.schema import Config
from dmcd.trajectory import Limits, Trajectory, plan, plan_stop
from dmcd.trajectory.jog import JogReference
from dmcd.trajectory.track import START_VELOCITY_TOLERANCE_M_S, TrackGuard, plan_track

log = structlog.get_logger("dmcd.axis")

ENABLED = cia402.State.OPERATION_ENABLED
LIMIT_UNITS = {"vmax": "m/s", "amax": "m/s^2", "jmax": "m/s^3", "smax": "m/s^4"}

Planned = Trajectory | JogReference
State4 = tuple[float, float, float, float]
Spec = tuple[Any, ...]
"""What the planner process plans (``dmcd.server.planning``)."""


class Axis:
    """One DMC pair: the control loop over its two drives, and its motion."""

    def __init__(
        self,
        name: str,
        config: Config,
        drives: DrivePair,
        cart: Cart | None = None,
        ring_seconds: float | None = None,
    ) -> None:
        self.name = name
        # "axis y: " before a message on a machine of several axes (set by the Machine)
        self.prefix = ""
        self.config = config
        self.period = config.period_s
        self.drives = drives  # the DrivePair: the only way to the drives
        self.cart = cart  # the simulated plant (the truth), None on real drives
        self.t_s = 0.0  # the machine's cycle time
        self.loop: ControlLoop = build_loop(config)
        # settled: the cart (not the motors: they lead it by the gear deflection) within
        # the tolerance however its counts round, so within it in truth too
        tol = config.simulation.settle_tolerance_m
        quantum = self.loop.position_quantum_m
        if tol <= quantum:
            raise ConfigError(
                f"simulation.settle_tolerance_m must be more than half a count of the position "
                f"({quantum:.3g} m), got {tol!r}"
            )
        self.settle_band_m = tol - quantum
        truth = None
        if cart is not None:  # the simulated plant's truth for telemetry and status

            def truth() -> tuple[float, float, float, float]:
                g_a, g_b = cart.gaps_m()
                return (cart.x_m, cart.v_m_s, g_a, g_b)

        seconds = config.daemon.recorder_seconds if ring_seconds is None else ring_seconds
        self.ring = Telemetry(COLUMNS, max(1, round(seconds / self.period)))
        d = config.daemon
        self.supervisor = Supervisor(
            config.supervisor, config.move.vmax, config.drives.mechanics().metres_per_count,
            self.period, d.soft_min_m, d.soft_max_m,
        )  # fmt: skip
        self.runner = Runner(
            self.loop, drives, self.period, self.ring, truth,
            max_missed=config.drives.max_missed_feedback, supervisor=self.supervisor,
        )  # fmt: skip
        self.motion = "hold"
        self.track_guard: TrackGuard | None = None
        self.track_end_s = math.inf
        self.jog: JogReference | None = None  # the running jog (motion "jog")
        self.jog_stop_s = math.inf  # when the running jog's own planned stop begins
        self.limits: Limits = config.move.limits()  # in force: set_limits lowers them
        self.stop_reason: str | None = None
        self.homed = d.homed_at_start  # the coordinate is known (set_position)
        self.settled_since: float | None = None
        # settled for the window since its last motion, and not left the tolerance since
        # (a machine of several axes waits on this: each axis's estimate crosses the band's
        # edge now and then at standstill, all of them at once within it only rarely)
        self.has_settled = False
        # bumped whenever a command or a reaction replaces what the loop follows: a plan
        # predicted on an earlier generation is stale (the planner process's jobs)
        self.generation = 0
        # the axes of the synchronised move this axis runs (empty: none)
        self.sync_group: tuple[str, ...] = ()
        self.handled: Fault | None = None  # the fault report the axis has reacted to
        self.disabled_after = True
        # a new fault: the machine's reaction to it (flight recording, fault policy)
        self.on_fault: Callable[[Axis, Fault], None] | None = None
        m, q = config.move, config.supervisor
        self.quickstop_limits = Limits(m.vmax, max(m.amax, q.quickstop_amax),
                                       max(m.jmax, q.quickstop_jmax),
                                       max(m.smax, q.quickstop_smax))  # fmt: skip

    # -- state ----------------------------------------------------------------------------

    @property
    def moving(self) -> bool:
        return self.loop.reference is not None and self.t_s < self.loop.ref_end_s

    @property
    def state(self) -> str:
        drives = self.drives
        if self.runner.report is not None or drives.fault is not None:
            return "faulted"
        states = {d.state for d in drives.drives}
        if cia402.State.FAULT in states:
            return "faulted"
        if states == {cia402.State.OPERATION_ENABLED}:
            return "moving" if self.moving else "holding"
        if cia402.State.QUICK_STOP_ACTIVE in states:
            return "quickstop"
        return "disabled"

    def fault_cause(self) -> str | None:
        cause = self.runner.fault or self.drives.fault
        if cause is None:
            nodes = [str(d.node_id) for d in self.drives.drives if d.state is cia402.State.FAULT]
            if nodes:
                cause = f"node {', '.join(nodes)} in CiA 402 FAULT (send reset)"
        return cause

    def is_homed(self) -> bool:
        """The coordinate is known: declared (or known at start) and not lost since. A drive
        that rebooted, or a set-up in doubt, may have restarted its encoder from 0."""
        drives = self.drives
        return self.homed and not drives.needs_setup and not any(d.rebooted for d in drives.drives)

    def settled_now(self) -> bool:
        loop = self.loop
        if self.moving or not loop.has_target:
            return False
        return abs(loop.x_cart - loop.target_m) <= self.settle_band_m and abs(loop.v_hat) < 1e-3

    def require_enabled(self) -> None:
        state = self.state
        if state == "faulted":
            raise CommandError(FAULTED, f"{self.prefix}faulted: {self.fault_cause()}; "
                               "send reset first")  # fmt: skip
        if state not in ("holding", "moving"):
            raise CommandError(NOT_ENABLED, f"{self.prefix}drives are {state}; send enable "
                               "first")  # fmt: skip

    def require_homed(self) -> None:
        if not self.is_homed():
            raise CommandError(
                NOT_HOMED,
                f"{self.prefix}the position is not homed (the incremental encoders started "
                "from 0 where the cart stood, or a drive rebooted): set_position at your "
                "reference mark first (dmcctl set-position X), so that the soft limits mean "
                "something",
            )

    # -- between cycles -------------------------------------------------------------------

    def after_cycle(self, t: float) -> None:
        """The axis's work after a cycle: react to a new fault, take the drives off after a
        fault's planned quick stop, supervise only enabled drives, end motions that ended,
        guard a track, say when a jog's own stop began, time ``settled``."""
        self.t_s = t
        runner = self.runner
        if runner.report is not self.handled:
            self.react(runner.report)
        elif (
            runner.report is not None
            and not self.disabled_after
            and (self.motion == "hold" or runner.torque_off)
        ):
            self.drives.disable()  # the planned quick stop is over (or cut short): drives off
            self.disabled_after = True
        drives_on = all(d.state is ENABLED for d in self.drives.drives)
        supervise = drives_on and not runner.torque_off
        if supervise and not runner.supervise:
            self.supervisor.reset()  # its history is stale: the cart may have been moved
        runner.supervise = supervise
        runner.moving = self.moving
        motion = self.motion
        if motion != "hold":
            if not self.moving:
                self.motion = "hold"
                self.jog = None
            elif motion == "track":
                self._guard_track(t)
            elif motion == "jog" and t >= self.jog_stop_s:
                self._jog_stopping(t)
        if self.settled_now():
            if self.settled_since is None:
                self.settled_since = t
            if t - self.settled_since >= self.config.daemon.settle_window_s:
                self.has_settled = True
        else:
            self.settled_since = None
            loop = self.loop
            if (
                self.moving
                or not loop.has_target
                or self.runner.report is not None
                or abs(loop.x_cart - loop.target_m) > self.config.simulation.settle_tolerance_m
            ):
                self.has_settled = False  # fmt: skip

    def react(self, report: Fault | None) -> None:
        """A new fault: a planned quick stop (drives healthy) or torque off (it already
        is, in the runner), then the drives disabled; logged once, between cycles."""
        self.handled = report
        if report is None:
            return
        log.error("fault", axis=self.name, **report.as_dict())
        if self.on_fault is not None:
            self.on_fault(self, report)
        self.disabled_after = False
        if report.reaction == STOP and self.moving:
            self.stop(report.cause, self.quickstop_limits, "quickstop")
        else:
            self.hold_here()
            self.drives.disable()
            self.disabled_after = True

    def internal(self, cause: str, in_cycle: bool) -> None:
        """An exception escaped this axis's cycle or the work after it: an ``internal``
        fault with the torque off, the drives told to disable (no I/O here: the next RPDOs
        carry it) and the usual reaction. Never raises."""
        with contextlib.suppress(Exception):
            self.drives.disable()
        self.motion = "hold"
        self.track_guard = None
        self.runner.fail(cause, in_cycle)
        report = self.runner.report
        if report is not self.handled:
            try:
                self.react(report)
            except Exception:  # the reaction itself failed (e.g. the core): drives off
                self.handled = report
                self.disabled_after = True
                with contextlib.suppress(Exception):
                    self.loop.reference = None  # nothing moving: reset is allowed
                    self.generation += 1

    def _guard_track(self, t: float) -> None:
        loop = self.loop
        assert self.track_guard is not None
        why = self.track_guard.check(loop.x_ref, loop.v_ref, loop.a_ref)
        t0 = t + self.period
        if why is None and t0 >= self.track_end_s:
            why = "the track's duration ended"
            assert loop.reference is not None
            x, v, _, _ = loop.reference.sample(t0 - loop.ref_t0_s)
            if abs(v) <= START_VELOCITY_TOLERANCE_M_S:
                # at rest: hold there, the acceleration step mirroring the one at the start
                loop.hold(x)
                self.generation += 1
                self.motion = "hold"
                self.track_guard = None
                self.stop_reason = why
                return
        if why is not None:
            log.warning("track ended with a planned stop", axis=self.name, reason=why, t=t)
            self.stop(why)

    def _jog_stopping(self, t: float) -> None:
        """The jog's own planned stop has begun (planned with the jog): say so."""
        d = self.config.daemon
        jog = self.jog
        assert jog is not None
        bound = f"soft_max {d.soft_max_m:g} m" if jog.v1 > 0.0 else f"soft_min {d.soft_min_m:g} m"
        self.motion = "stop"
        self.jog = None
        margin_mm = self.jog_margin_m() * 1e3
        self.stop_reason = (f"jog: the planned stop that rests at {jog.end_position:.6f} m, "
                            f"{margin_mm:g} mm inside {bound}")  # fmt: skip
        log.info("jog ends with its planned stop inside the soft limits", axis=self.name, t=t,
                 velocity=jog.v1, rest=jog.end_position, bound=bound)  # fmt: skip

    # -- motion ---------------------------------------------------------------------------

    def hold_here(self) -> None:
        self.motion = "hold"
        self.track_guard = None
        loop = self.loop
        if loop.declared_m is not None:  # set_position not yet applied: x_meas is stale
            loop.hold(loop.declared_m)
        elif loop.initialised:
            loop.hold(loop.x_meas)
        else:  # no measurement since a restart: the next step holds where the cart is
            loop.reference = None
            loop.has_target = False
        loop.cascade.reset()
        self.generation += 1
        self.sync_group = ()

    def check_target(self, x1: float) -> None:
        d = self.config.daemon
        if not d.soft_min_m <= x1 <= d.soft_max_m:
            raise CommandError(
                OUTSIDE_LIMITS,
                f"{self.prefix}position {x1} m is outside the soft limits "
                f"[{d.soft_min_m}, {d.soft_max_m}] m",
            )

    def move_from_rest(self, x1: float, limits: Limits) -> dict[str, Any]:
        """The time-optimal rest-to-rest move from the target held, from the next cycle."""
        t0 = self.t_s + self.period
        x0 = self.loop.target_m
        try:
            traj = plan(x0, x1, limits, self.config.move.profile)
        except ValueError as exc:
            raise CommandError(INVALID_PARAMS, f"{self.prefix}{exc}") from exc
        self.switch(traj, t0, traj.duration, x1, "move")
        return {"from": x0, "to": x1, "duration": traj.duration, "start": t0}

    def move_spec(self, x1: float, limits: Limits) -> Spec:
        d = self.config.daemon
        return ("move", x1, limits, d.soft_min_m, d.soft_max_m)

    def state_at(self, t0: float, method: str) -> State4:
        """The reference's state at ``t0`` (the switching cycle): the running one's, else
        at rest on the target. BUSY in a quick stop (a fault's reaction is not overridden)."""
        if self.motion == "quickstop":
            raise CommandError(BUSY, f"{self.prefix}a quick stop is running; {method} "
                               "after it")  # fmt: skip
        loop = self.loop
        if loop.reference is None or not self.moving:
            if loop.reference is not None and t0 >= loop.ref_end_s:
                return loop.reference.sample(t0 - loop.ref_t0_s)  # where the move rests
            return (loop.target_m, 0.0, 0.0, 0.0)
        return loop.reference.sample(t0 - loop.ref_t0_s)

    def switch(self, reference: Any, t0: float, duration: float, target: float,
               motion: str) -> None:  # fmt: skip
        """Follow ``reference`` from the cycle at ``t0``: whatever ran is replaced (its
        track guard and jog with it)."""
        self.loop.follow(reference, t0, duration, target)
        self.generation += 1
        self.sync_group = ()  # a synchronised move sets its own after the switch
        self.motion = motion
        self.track_guard = None
        self.track_end_s = math.inf
        self.jog = None
        self.jog_stop_s = math.inf
        self.stop_reason = None

    def move_limits(self, p: dict[str, Any]) -> Limits:
        """A move's limits: those in force (``set_limits``), or lower ones the request
        gives. A limit above the configuration's is refused (−32602, naming the configured
        maximum), never clipped: the client learns that its move would not run as asked;
        one between the override and the configuration gets the override's."""
        f = self.limits
        asked = self.capped(p, {"vmax": f.vmax, "amax": f.amax, "jmax": f.jmax,
                                "smax": f.smax})  # fmt: skip
        return Limits(min(asked.vmax, f.vmax), min(asked.amax, f.amax),
                      min(asked.jmax, f.jmax), min(asked.smax, f.smax))  # fmt: skip

    def capped(self, p: dict[str, Any], base: dict[str, float]) -> Limits:
        """``base`` with the fields ``p`` gives, each refused above the configuration's."""
        m = self.config.move
        limits = dict(base)
        for name in limits:
            asked = p.get(name)
            if asked is None:
                continue
            configured = getattr(m, name)
            if asked > configured:
                raise CommandError(
                    INVALID_PARAMS,
                    f"params.{name} must be at most {self.prefix}move.{name} = {configured} "
                    f"{LIMIT_UNITS[name]} (the configuration's), got {asked}",
                    {"field": f"params.{name}", "max": configured},
                )
            limits[name] = asked
        return Limits(**limits)

    def configured_limits(self, p: dict[str, Any]) -> Limits:
        """The configuration's limits lowered by the fields ``p`` gives (``set_limits``)."""
        m = self.config.move
        return self.capped(p, {"vmax": m.vmax, "amax": m.amax, "jmax": m.jmax, "smax": m.smax})

    def limits_dict(self) -> dict[str, float]:
        lim = self.limits
        return {"vmax": lim.vmax, "amax": lim.amax, "jmax": lim.jmax, "smax": lim.smax}

    def check_jog_velocity(self, v1: float, limits: Limits) -> None:
        if abs(v1) > limits.vmax:
            raise CommandError(
                INVALID_PARAMS,
                f"params.velocity must be in [-{limits.vmax:g}, {limits.vmax:g}] m/s (the vmax "
                f"in force{self._of()}), got {v1}",
                {"field": "params.velocity", "min": -limits.vmax, "max": limits.vmax},
            )

    def _of(self) -> str:
        return f" on axis {self.name}" if self.prefix else ""

    def jog_margin_m(self) -> float:
        """How far inside the soft limits a jog's own stop rests: the following-error
        window at standstill (the cart may lag or lead its reference that far without a
        fault; resting closer, a reversal's first millimetres, as the split's preload lets
        go, can carry the measured cart across the limit: a soft_limit fault)."""
        d = self.config.daemon
        return min(self.config.supervisor.min_ferror_m, 0.25 * (d.soft_max_m - d.soft_min_m))

    def jog_spec(self, v1: float, limits: Limits) -> Spec:
        d = self.config.daemon
        margin = self.jog_margin_m()
        return ("jog", v1, limits, d.soft_min_m + margin, d.soft_max_m - margin, self.period)

    def start_jog(self, jog: JogReference, t0: float) -> None:
        self.switch(jog, t0, jog.duration, jog.end_position, "jog")
        self.jog = jog
        self.jog_stop_s = t0 + jog.stop_at_s

    def track(self, p: dict[str, Any]) -> dict[str, Any]:
        self.require_enabled()
        self.require_homed()
        if self.moving:
            raise CommandError(BUSY, f"{self.prefix}a {self.motion} is running; stop it first")
        d = self.config.daemon
        limits = self.limits
        duration = p["duration"] if p["duration"] is not None else math.inf
        try:
            track = plan_track(p["signal"], p["function"], p["params"], self.loop.target_m,
                               limits, d.soft_min_m, d.soft_max_m, duration)  # fmt: skip
        except PlanningError as exc:
            raise CommandError(INVALID_PARAMS, f"{self.prefix}{exc}",
                               {"field": "params"}) from exc  # fmt: skip
        t0 = self.t_s + self.period
        self.loop.track(track.reference, t0)
        self.generation += 1
        self.sync_group = ()
        self.motion = "track"
        self.track_guard = TrackGuard(limits, d.soft_min_m, d.soft_max_m)
        self.track_end_s = t0 + duration
        self.stop_reason = None
        return {"signal": p["signal"], "function": p["function"], "start": t0,
                "duration": p["duration"]}  # fmt: skip

    def stop(
        self, reason: str, limits: Limits | None = None, motion: str = "stop"
    ) -> dict[str, Any]:
        """A planned stop from the reference's state at the next cycle, within the move
        limits (or ``limits``); a move that would reach rest sooner is left to finish."""
        loop = self.loop
        ref = loop.reference
        t0 = self.t_s + self.period
        if ref is None or not self.moving:
            return {"stopped": True, "position": loop.target_m, "duration": 0.0}
        state = ref.sample(t0 - loop.ref_t0_s)
        traj = plan_stop(state, limits or self.limits)
        remaining = loop.ref_end_s - t0
        if self.motion in ("move", "jog", "stop", "quickstop") and remaining <= traj.duration:
            return {"stopped": False, "position": loop.target_m, "duration": max(remaining, 0.0)}
        loop.follow(traj, t0, traj.duration, traj.end[0])
        self.generation += 1
        self.sync_group = ()
        self.motion = motion
        self.track_guard = None
        self.jog = None
        self.stop_reason = reason
        return {"stopped": False, "position": traj.end[0], "duration": traj.duration}

    def quickstop(self) -> dict[str, Any]:
        self.drives.quick_stop()
        self.motion = "hold"
        self.track_guard = None
        self.loop.hold(self.loop.x_meas)
        self.generation += 1
        self.sync_group = ()
        return {"state": "quickstop"}

    def enable(self) -> dict[str, Any]:
        latched = self.runner.fault or self.drives.fault  # a drive still in FAULT after a
        if latched is not None:  # reset is walked out of it by the enable itself
            raise CommandError(FAULTED, f"{self.prefix}faulted: {latched}; send reset first")
        self.hold_here()
        self.drives.enable()
        return {"state": "enabling"}

    def disable(self) -> dict[str, Any]:
        self.drives.disable()
        self.hold_here()
        return {"state": "disabling"}

    def has_fault(self) -> bool:
        drives = self.drives
        in_fault = any(d.state is cia402.State.FAULT for d in drives.drives)
        return self.runner.report is not None or drives.fault is not None or in_fault

    def needs_resetup(self) -> bool:
        """The drives' communication set-up is in doubt: ``reset`` sets them up again."""
        drives = self.drives
        return bool(drives.needs_setup or any(d.rebooted for d in drives.drives))

    def reset(self) -> dict[str, Any]:
        """Clear the fault; it comes back at once if its cause has not gone.

        After a lost heartbeat, a bus-off or a reboot the drives' set-up cannot be
        trusted (an EPOS refuses fault reset after a heartbeat error until NMT reset
        communication, which puts its PDO mapping and heartbeats back to defaults): NMT
        reset communication, then the whole SDO set-up with its read-back, again. That
        blocks the cycle for the set-up's SDO exchanges (the drives are disabled)."""
        cleared = self.runner.report
        drives = self.drives
        if not self.has_fault():
            return {"state": self.state, "cleared": None, "notes": ["no fault to reset"]}
        if self.moving:
            raise CommandError(BUSY, f"{self.prefix}the quick stop is still running; reset "
                               "after it")  # fmt: skip
        notes: list[str] = []
        if self.needs_resetup():
            notes = self._resetup()
        drives.reset()
        self.runner.clear_fault()
        self.handled = None
        self.loop.restart()  # holds where the next measurement says the cart is
        self.generation += 1
        self.runner.pid = self.loop.inner_pid
        self.motion = "hold"
        self.track_guard = None
        return {"state": "disabled", "cleared": cleared.as_dict() if cleared else None,
                "notes": notes}  # fmt: skip

    def _resetup(self) -> list[str]:
        drives = self.drives
        notes = []
        # the encoders' continuity is not proven (a reboot's boot-up frame can be lost on a
        # dead bus): moves wait for set_position
        self.homed = False
        for d in drives.drives:
            if d.rebooted:
                notes.append(f"{self.prefix}node {d.node_id} rebooted: its encoder restarted "
                             "from 0, so the position is not homed: set_position at your "
                             "mark")  # fmt: skip
        if not notes:
            notes.append(f"{self.prefix}the drives were set up again and their encoders may "
                         "have restarted: not homed: set_position at your mark")  # fmt: skip
        log.warning("resetting communication and setting the drives up again", axis=self.name,
                    nodes=[d.node_id for d in drives.drives])  # fmt: skip
        try:
            drives.resetup()
        except Exception as exc:  # the cause has not gone: stay faulted, say why
            raise CommandError(FAULTED, f"{self.prefix}the drives' set-up failed: "
                               f"{exc}") from exc  # fmt: skip
        return notes

    def set_position(self, x_m: float) -> dict[str, Any]:
        if self.moving:
            raise CommandError(BUSY, f"{self.prefix}set_position while moving")
        drives = self.drives
        if self.runner.report is not None or drives.fault is not None or drives.needs_setup:
            cause = self.fault_cause() or "the drives' set-up is in doubt"
            raise CommandError(FAULTED, f"{self.prefix}faulted: {cause}; reset first, then "
                               "set_position against a measurement that can be "
                               "trusted")  # fmt: skip
        loop = self.loop
        # to the next fresh counts (x_meas may be stale). Holding, the integrator is kept:
        # the force that holds the cart does not depend on coordinates (zeroed, the motors
        # of a cart stuck in friction spring back and the loop hunts for it again, the
        # position swinging ±3 µm). Torque off, the motors float in their backlash (the
        # counts give the cart to within the gaps) and the force the integrator wound up
        # meanwhile acts on nothing: it goes
        loop.declare(x_m, torque_on=self.state == "holding")
        self.generation += 1
        self.homed = True
        return {"position": x_m, "homed": True}

    # -- reports --------------------------------------------------------------------------

    def fault_meta(self, trigger: str) -> dict[str, object]:
        loop, report = self.loop, self.runner.report
        meta: dict[str, object] = {
            "trigger": trigger, "axis": self.name, "cycle": self.runner.k, "t": self.t_s,
            "state": self.state, "motion": self.motion, "period_s": self.period,
            "x_meas": loop.x_meas, "v_hat": loop.v_hat, "x_ref": loop.x_ref,
            "target_m": loop.target_m, "tau_a_nm": loop.tau_a_nm, "tau_b_nm": loop.tau_b_nm,
            "missed_feedback": self.runner.missed_total,
        }  # fmt: skip
        if report is not None:
            meta.update({"fault_kind": report.kind, "fault_cycle": report.cycle,
                         "fault_reaction": report.reaction})  # fmt: skip
            meta.update({f"fault.{k}": v for k, v in report.values.items()})
        return meta

    def status(self) -> dict[str, Any]:
        """This axis's part of ``status`` (not yet JSON-safe: the caller makes it so)."""
        loop = self.loop
        cart = self.cart
        return {
            "state": self.state,
            "position": loop.x_cart,  # the cart's: the encoders' less the gear deflection
            "velocity": loop.v_hat,
            "reference": loop.x_ref,
            "target": loop.target_m if loop.has_target else None,
            "moving": self.moving,
            "motion": self.motion,
            "stop_reason": self.stop_reason,
            "limits": self.limits_dict(),
            # not while moving: a move just accepted ends the settling of the hold before
            "settled": self.settled_since is not None and not self.moving,
            "homed": self.is_homed(),
            "fault": self.fault_cause(),
            "fault_detail": self.runner.report.as_dict() if self.runner.report else None,
            "true_position": cart.x_m if cart is not None else None,  # simulated only
            "drives": [
                {"node": d.node_id, "state": cia402.State(cast(int, d.state)).name,
                 "statusword": d.statusword, "nmt": d.nmt_state,
                 "last_emcy": d.emcy[-1][1] if d.emcy else None}
                for d in self.drives.drives
            ],
        }  # fmt: skip

    def values(self) -> dict[str, Any]:
        """This axis's telemetry fields in this cycle (not yet JSON-safe)."""
        loop = self.loop
        return {
            "x": loop.x_meas, "v": loop.v_hat, "x_ref": loop.x_ref, "v_ref": loop.v_ref,
            "a_ref": loop.a_ref, "u": loop.u_nm, "tau_a": loop.tau_a_nm, "tau_b": loop.tau_b_nm,
            "preload": loop.preload_nm, "zone": loop.zone, "state": self.state,
        }  # fmt: skip
