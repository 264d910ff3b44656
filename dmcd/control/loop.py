"""The pure per-cycle core: encoders → observer → reference → controller → C^N split.

``ControlLoop.step`` takes the cycle's time and the two encoder readings and returns the
two motor torques; every intermediate value of the cycle stays on the object for the
telemetry row. No clock, no I/O: the runner owns those.

Time that skips. The cycle's time is t = k·T; when the real-time clock skipped deadlines,
it jumps by n > 1 periods since the last step (``elapsed_periods``). Each block then
covers the time that passed, decided per block:

- observer: integrates over n·T (``Observer.elapse``): the model predicts over the gap
  and corrects once; the difference estimator takes the mean slope of the gap. Not a
  re-initialisation: the cart kept moving under the last torque and the model knows how.
- PID integrators: ∫e over n·T, by the trapezoid between the gap's two samples
  (ki·n·T·(e_prev + e)/2): the error was there that long, and the I term carries the
  steady force (friction) a re-initialisation would drop; the backward rule of the
  one-period path would count the latest error over the whole gap (a peak following
  error of 116 µm against 75 µm after 60 skipped deadlines mid-move).
- PID derivative filters: the error's change over the gap, the filter pole over n·T
  (the mean slope, not n times it; kd is 0 in the shipped gains).
- the standstill hold (``controller.hold``): its window and dither count cycles, not
  time; a gap shortens the window's span, which the next cycles refill.
- split and gain schedule: no memory of time (the split is a function of this cycle's
  errors, the schedule's zone of its errors with hysteresis, and a zone change is made
  bumpless by ``Cascade._switch`` whatever the time step): nothing to do.
- the reference is sampled at t, so it is where the planned move is by now; the
  observer's known input (the force or planned acceleration that acted) is the one that
  acted over the whole gap: real drives keep the last torque until the next SYNC.

The one-period path is what it was (coefficients precomputed; the others computed only
in the cycle after a skip, then the one-period ones restored).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, Protocol

from dmcd.control.cascade import MOVE, Cascade, CascadeConfig, ScheduleConfig
from dmcd.control.feedforward import FeedForward, FeedForwardConfig, FfPid, FfPidConfig
from dmcd.control.observer import Observer, ObserverConfig
from dmcd.control.pid import AntiWindup, Pid
from dmcd.control.split import CnSplit, SplitConfig
from dmcd.control.vernier import HoldConfig, Vernier
from dmcd.errors import ConfigError

State = tuple[float, float, float, float]


class Reference(Protocol):
    """A trajectory or a reference function: (x, v, a, j) at a time from its start."""

    def sample(self, t: float) -> State: ...


SKIP_LOAD_COULOMBS = 2.0
"""The friction skip stands down when the integrator holds more than this many times the
believed Coulomb force as the hold's window first fills: a load, not friction, holds it."""


@dataclass(frozen=True)
class ControllerConfig:
    """Which scheme runs, with its gains; all forces at the cart (docs/model.md §4)."""

    scheme: Literal["ppi", "ppipi", "ffpid"] = "ppi"
    antiwindup: AntiWindup = "conditioned"
    compliance_m_per_n: float = 5e-7
    # the known acceleration the observer predicts with: the planner's a_ref, the last
    # commanded force / mass (what P-PI-PI needs: its loop closes through the estimate),
    # or none; auto = command for ppipi, reference otherwise
    observer_input: Literal["auto", "reference", "command", "none"] = "auto"
    # where the position comes from: the mean of the two motor encoders (docs/model.md §6), or the
    # cart's linear scale when it has one (drives.linear_scale_resolution_m > 0)
    position_source: Literal["motors", "scale"] = "motors"
    cascade: CascadeConfig = field(default_factory=CascadeConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    feedforward: FeedForwardConfig = field(default_factory=FeedForwardConfig)
    ffpid: FfPidConfig = field(default_factory=FfPidConfig)
    # the standstill preload dither and one-period position average (dmcd/control/vernier.py)
    hold: HoldConfig = field(default_factory=HoldConfig)


@dataclass(frozen=True)
class Mechanics:
    """The scaling the controller believes: metres per encoder count, force per torque."""

    metres_per_count: float
    force_per_torque: float  # n/d, N at the cart per N·m of motor torque
    torque_max_nm: float
    scale_resolution_m: float = 0.0  # the cart's linear scale, 0 = none


class ControlLoop:
    """One controller instance: holds a position, follows a move or tracks a reference."""

    def __init__(
        self,
        controller: ControllerConfig,
        split: SplitConfig,
        observer: ObserverConfig,
        mechanics: Mechanics,
        period_s: float,
        torque_delay_cycles: int = 1,
    ) -> None:
        self.config = controller
        self.mech = mechanics
        self.period_s = period_s
        self._configs = (split, observer)
        self.observer = Observer(observer, period_s)
        self.splitter = CnSplit(split, mechanics.torque_max_nm)
        self.split_to_target = split.reference == "target"
        self.scheme = controller.scheme
        fpt = mechanics.force_per_torque
        self.torque_per_force = 1.0 / fpt
        self.limit_n = self.splitter.u_limit_nm * fpt
        self.cascade = Cascade(
            controller.cascade,
            controller.schedule,
            controller.feedforward,
            period_s,
            controller.antiwindup,
            nested=controller.scheme == "ppipi",
            force_per_torque=fpt,
        )
        self.ffpid = FfPid(controller.ffpid, period_s, controller.antiwindup)
        self.ff = FeedForward(controller.feedforward)
        self.half_mpc = 0.5 * mechanics.metres_per_count
        self.compliance = controller.compliance_m_per_n
        self.use_scale = controller.position_source == "scale"
        self.half_scale = 0.5 * mechanics.scale_resolution_m
        source = controller.observer_input
        if source == "auto":
            source = "command" if controller.scheme == "ppipi" else "reference"
        self.observer_input = ("none", "reference", "command").index(source)
        mass = controller.feedforward.mass_kg
        self.inv_mass = 1.0 / mass if mass > 0.0 else 0.0
        self.force_prev_n = 0.0
        self.a_ref_prev = self.a_ref_last = 0.0
        self.torque_delay_cycles = torque_delay_cycles
        self.reference: Reference | None = None
        self.ref_t0_s = 0.0
        self.ref_end_s = 0.0  # the move's end time; inf for a reference function
        self.target_m = 0.0
        self.has_target = False
        # the cycle's values, for telemetry
        self.x_meas = self.x_hat = self.v_hat = self.a_hat = 0.0
        # the cart itself as the controller sees it: x_meas less the gear deflection F/2k
        # (the motors lead the cart by it; 2-3 µm under the force that holds the cart
        # against static friction); what the position error and ``settled`` are made of
        self.x_cart = 0.0
        self.x_ref = self.v_ref = self.a_ref = 0.0
        self.force_n = self.u_nm = self.tau_a_nm = self.tau_b_nm = self.preload_nm = 0.0
        self.initialised = False
        self.elapsed_periods = 1  # the periods the last step covered (> 1: skipped deadlines)
        self._t_prev_s = math.inf  # the time of the last step (inf: none yet)
        self._skip_after_s = 1.5 * period_s  # a step later than this after the last skips
        self._inv_period = 1.0 / period_s
        self._pids = (self.cascade.vel, self.cascade.acc, self.ffpid.pid)
        # the standstill hold (dmcd/control/vernier.py): needs the opposed preload to dither
        hold = controller.hold
        self.vernier: Vernier | None = None
        # not under FF-PID: tuned with P-PI, the hold made FF-PID's 24 seeded moves worse
        # (worst 2.67 against 1.50 µm, median 0.98 against 0.69; bench/accuracy_sweep.py)
        if hold.enabled and split.enabled and split.eps_bw > 0.0 and controller.scheme != "ffpid":
            if not self.compliance > 0.0:
                raise ConfigError(
                    "controller.hold needs controller.compliance_m_per_n > 0 (the motors'"
                    f" travel per preload force), got {self.compliance!r}"
                )
            per_m = 1.0 / (fpt * self.compliance)  # preload torque per metre of motor travel
            self.vernier = Vernier(hold, mechanics.metres_per_count, per_m)
            if self.vernier.amplitude_nm >= split.eps_bw:
                # a dither the preload cannot give is dropped: the preload would jump
                # between the full and the lowered one and the sweep would not average
                per_count_nm = self.vernier.amplitude_nm / hold.sweep_counts
                most = math.ceil(split.eps_bw / per_count_nm) - 1
                raise ConfigError(
                    f"controller.hold.sweep_counts {hold.sweep_counts}: the dither "
                    f"({self.vernier.amplitude_nm:.4g} N·m) must stay under the preload "
                    f"split.eps_bw ({split.eps_bw:g} N·m); at most {most} counts here"
                )
        self.near_m = hold.near_m
        # the dither moves the motors' mean by nothing: a count off the window's mean is motion
        self.moved_m = hold.moved_counts * mechanics.metres_per_count
        # per cycle; the P-PI integrator's only (P-PI-PI's outer integrator is another force)
        self.skip_n = hold.friction_skip_n_per_s * period_s if controller.scheme == "ppi" else 0.0
        self.coulomb_n = controller.feedforward.coulomb_n
        # the skip assumes no steady load on the cart: it stands down until the next target
        # when the integrator holds more than 2x Coulomb as the window first fills (no
        # unloaded cart stuck in friction needs that; a load does, and the skip would drain
        # the force that holds it). A load under ~2x Coulomb is not seen (README)
        self.skip_off = False
        self._skip_f0 = math.nan  # the integrator when this hold's window first filled
        self.vernier_on = False  # the averaged position is in use (with hysteresis ×2)
        self.dither_nm = 0.0  # this cycle's preload reduction
        self.offset_m = 0.0  # set_position: the coordinate the encoders' zero stands for
        self.declared_m: float | None = None  # set_position, applied at the next measurement

    # -- commands (between cycles) ---------------------------------------------------------

    def restart(self) -> None:
        """Fresh controller state (after a fault: nothing of it, NaN included, survives):
        observer, PIDs, split and histories rebuilt; the coordinate (``offset_m``) kept.
        The next step re-initialises the observer and holds where the cart is."""
        offset, x, x_hat, declared = self.offset_m, self.x_meas, self.x_hat, self.declared_m
        x_cart = self.x_cart
        split, observer = self._configs
        self.__init__(  # type: ignore[misc]
            self.config, split, observer, self.mech, self.period_s, self.torque_delay_cycles
        )
        self.offset_m = offset
        self.x_meas, self.x_hat = x, x_hat  # the last measurement stays what it was
        self.x_cart = x_cart
        self.declared_m = declared

    def declare(self, x_m: float, torque_on: bool = True) -> None:
        """set_position: the cart stands at ``x_m``. Applied to the next measurement's counts
        (not to ``x_meas``, which may be stale after a fault or a reset), then held there;
        the hold's window starts again in the new coordinate.

        ``torque_on``: the drives apply the loop's force, so the motors lead the cart by its
        deflection and the integrator holds what holds the cart. Off (disabled, after a
        reset): no force acts, and whatever the integrator wound up to meanwhile is nobody's
        force: it goes, and the counts stand for the cart as they are."""
        self.declared_m = x_m
        if not torque_on:
            self.cascade.reset()
            self.force_n = 0.0
        if self.vernier is not None:
            self._end_hold()
        self.hold(x_m)

    def hold(self, x_m: float) -> None:
        """Hold ``x_m`` (constant reference, its own target)."""
        self._rearm_skip()
        self.reference = None
        self.target_m = x_m
        self.has_target = True
        self.ref_end_s = 0.0

    def follow(self, reference: Reference, t0_s: float, duration_s: float, target_m: float) -> None:
        """Follow a planned move that starts at ``t0_s`` and ends at ``target_m``."""
        self._rearm_skip()
        self.reference = reference
        self.ref_t0_s = t0_s
        self.ref_end_s = t0_s + duration_s
        self.target_m = target_m
        self.has_target = True

    def track(self, reference: Reference, t0_s: float) -> None:
        """Track a reference function from ``t0_s`` on (no final target)."""
        self.reference = reference
        self.ref_t0_s = t0_s
        self.ref_end_s = float("inf")
        self.has_target = False

    # -- the cycle --------------------------------------------------------------------------

    def step(
        self, t_s: float, counts_a: int, counts_b: int, scale_m: float = math.nan
    ) -> tuple[float, float]:
        """One cycle at time ``t_s``: the two motor torques (N·m) from the two encoders.

        ``scale_m``: the cart's linear scale reading (NaN without one); used instead of the
        encoders with ``position_source: scale`` whenever it is finite.
        """
        if self.use_scale and scale_m == scale_m:
            # the scale sees the cart itself: no gear deflection to remove
            x = scale_m + self.half_scale
            deflection = 0.0
        else:
            # a count stands for the interval [c, c+1): its centre is the unbiased position
            raw = (counts_a + counts_b + 1) * self.half_mpc
            if self.declared_m is not None:  # set_position: the cart is at that place
                # the cart's, not the motors': they lead it by F/2k under the last force
                self.offset_m = self.declared_m - raw + self.compliance * self.force_n
                self.declared_m = None
                self.initialised = False  # the observer restarts at the new coordinate
            x = raw + self.offset_m
            deflection = self.compliance
        t_prev = self._t_prev_s
        self._t_prev_s = t_s
        if not self.initialised:
            self.observer.reset(x)
            self.initialised = True
            t_prev = math.inf  # a fresh start covers no elapsed time
            if not self.has_target and self.reference is None:
                self.hold(x)
        periods = 1
        if t_s - t_prev > self._skip_after_s:  # deadlines skipped
            periods = round((t_s - t_prev) * self._inv_period)
            self._elapse(periods)
        self.elapsed_periods = periods
        self.x_meas = x
        ref = self.reference
        if ref is None:
            x_ref, v_ref, a_ref = self.target_m, 0.0, 0.0
        else:
            x_ref, v_ref, a_ref, _ = ref.sample(t_s - self.ref_t0_s)
        self.a_ref_prev = self.a_ref_last  # a_ref of cycles k-2 and k-1
        self.a_ref_last = self.a_ref
        self.x_ref, self.v_ref, self.a_ref = x_ref, v_ref, a_ref
        mode = self.observer_input
        if mode == 1:
            # the planned acceleration the force acting over the last period was made for
            u_acc = self.a_ref_prev if self.torque_delay_cycles else self.a_ref_last
        elif mode == 2:
            # the force that acted over the last period: computed one or two cycles ago
            force = self.force_prev_n if self.torque_delay_cycles else self.force_n
            u_acc = force * self.inv_mass
        else:
            u_acc = 0.0
        x_hat, v_hat, a_hat = self.observer.update(x, u_acc)
        self.x_hat, self.v_hat, self.a_hat = x_hat, v_hat, a_hat
        settling = t_s >= self.ref_end_s
        lim = self.limit_n
        # the gear contacts deflect under the cart's force: the motors lead the cart by F/2k
        x_cart = x - deflection * self.force_n
        self.x_cart = x_cart
        e_pos = x_ref - x_cart
        dither = 0.0
        vernier = self.vernier
        if vernier is not None:
            # standstill near the target, on the encoders (a linear-scale reading ends it:
            # the window's encoder samples are not what the scale reads)
            near = self.near_m if not self.vernier_on else 2.0 * self.near_m
            if (deflection != 0.0 and settling and self.has_target
                    and abs(self.target_m - x_cart) <= near):  # fmt: skip
                # the dithered counts' one-period mean
                self.vernier_on = True
                x_avg = vernier.push(x_cart)
                if abs(x_cart - x_avg) > self.moved_m:
                    # the cart moves: the window stands for where it was; start it again here
                    vernier.reset()
                    x_avg = vernier.push(x_cart)
                if vernier.full:
                    e_pos = x_ref - x_avg
                    if self.skip_n > 0.0:
                        self._skip_friction(e_pos)
                dither = vernier.dither_nm()
            elif self.vernier_on:
                self._end_hold()
        if self.scheme == "ffpid":
            offset = self.ff.force_n(v_ref, a_ref)
            force = offset + self.ffpid.force_n(e_pos, v_ref - v_hat, a_ref - a_hat, offset, lim)
            force = lim if force > lim else (-lim if force < -lim else force)
        else:
            force = self.cascade.force_n(e_pos, v_ref, a_ref, v_hat, a_hat, settling, lim)
        self.force_prev_n = self.force_n
        self.force_n = force
        u = force * self.torque_per_force
        self.u_nm = u
        if self.split_to_target and self.has_target:
            tau_a, tau_b, f = self.splitter.split(u, x - self.target_m, v_hat, a_hat)
        else:
            tau_a, tau_b, f = self.splitter.split(u, x - x_ref, v_hat - v_ref, a_hat - a_ref)
        if dither != 0.0 and f > dither:
            # less preload, the same sum: each motor eases along its contact
            half = 0.5 * dither
            tau_a -= half
            tau_b += half
            f -= dither
        else:
            dither = 0.0
        self.dither_nm = dither
        self.tau_a_nm, self.tau_b_nm, self.preload_nm = tau_a, tau_b, f
        if periods != 1:
            self._elapse(1)  # the one-period coefficients for the next cycle
        return tau_a, tau_b

    def _end_hold(self) -> None:
        """The averaged position out of use: its window and this hold's load evidence go."""
        assert self.vernier is not None
        self.vernier_on = False
        self.vernier.reset()
        self._skip_f0 = math.nan

    def _rearm_skip(self) -> None:
        """A new target: the friction skip may act again (its load evidence was for the last)."""
        self.skip_off = False
        self._skip_f0 = math.nan

    def _skip_friction(self, e_pos: float) -> None:
        """The cart still near the target: the P-PI integrator's force a step towards the
        error's side, up to the believed Coulomb force (a stuck cart stays where it is),
        unless this target's hold has shown a steady load (``skip_off``)."""
        if self.skip_off:
            return
        pid = self.cascade.vel
        i = pid.i_term
        c = self.coulomb_n
        if self._skip_f0 != self._skip_f0:
            self._skip_f0 = i
            if abs(i) > SKIP_LOAD_COULOMBS * c:  # a load holds the cart there, not friction
                self.skip_off = True
                return
        if e_pos > 0.0:
            if i < c:
                pid.i_term = min(c, i + self.skip_n)
        elif e_pos < 0.0 and i > -c:
            pid.i_term = max(-c, i - self.skip_n)

    def _elapse(self, periods: int) -> None:
        """The blocks with memory of time cover ``periods`` periods in the next update."""
        self.observer.elapse(periods)
        dt_s = periods * self.period_s
        for pid in self._pids:
            pid.dt_s = dt_s if periods != 1 else pid.period_s

    @property
    def position_quantum_m(self) -> float:
        """How far the true position may be from the measured one by rounding alone: half
        a count (the mean of two encoders, each read at the centre of its count), or half
        the linear scale's resolution when the position comes from it (the larger of the
        two: without a reading the encoders stand in)."""
        if self.use_scale:
            return max(self.half_mpc, self.half_scale)
        return self.half_mpc

    @property
    def stepped_at_s(self) -> float:
        """The time of the last step (inf: none yet): the cycle the values belong to."""
        return self._t_prev_s

    @property
    def inner_pid(self) -> Pid:
        """The PID whose output is the force (for the P, I and D terms in telemetry)."""
        if self.scheme == "ffpid":
            return self.ffpid.pid
        return self.cascade.acc if self.cascade.nested else self.cascade.vel

    @property
    def zone(self) -> int:
        return self.cascade.zone if self.scheme != "ffpid" else MOVE
