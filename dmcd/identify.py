"""``dmcd identify``: a test motion on the cart, and the plant values the encoders show.

Four phases, each a script of torques per cycle (a generator: one ``(tau_a, tau_b)`` per
cycle), reading only what a real cart gives: the two motor encoders and the torques it
commanded. ``Experiment.step`` is the whole per-cycle interface, so the same script runs
in lockstep on the simulated drives and paced by the clock on a real bus
(``dmcd.runtime.identify``). docs/identify.md derives each estimate.

1. ``backlash``: the motors squeeze the cart with opposed torques ±τ (a forward, b back,
   then the other way round) at several levels. The motors' relative position differs
   between the two ways by the sum of both gaps plus the four contact deflections,
   ``gap_a + gap_b + 4·F/k``: a line in the force F whose intercept is the gaps and whose
   slope gives the contact stiffness k.
2. ``breakaway``: both motors push one way with a slow force ramp; the static friction is
   the force at which the cart leaves its place (beyond the gears' deflection), each way.
3. ``gaps``: one motor holds the cart lightly, the other swings across its gap and back
   with a force below the static friction, so the cart stays: its travel against the
   holding motor is its own gap (plus its two deflections, known from 1). In free
   flight across the gap the swinging rotor accelerates at F/m: its reflected mass.
4. ``velocity``: the controller (the daemon's own ``ControlLoop``) runs the cart at
   several cruise speeds each way. The mean force at a cruise speed is the friction
   there (Coulomb + viscous: a line in v); the momentum change between two cruises is
   the impulse less the friction's, which gives the moving mass (cart + both rotors).
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections.abc import Callable, Generator
from dataclasses import dataclass, field
from typing import Any

from dmcd.errors import ConfigError, DmcdError
from dmcd.runtime.simulate import build_loop
from dmcd.schema import Config

Torques = tuple[float, float]
Script = Generator[Torques, None, None]
Progress = Callable[[str], None]

PHASES = ("backlash", "breakaway", "gaps", "velocity")
PHASE_TITLES = {
    "backlash": "backlash and contact stiffness: opposed preload",
    "breakaway": "static friction: force ramps until breakaway",
    "gaps": "each motor's gap and rotor: swings against the other motor",
    "velocity": "Coulomb and viscous friction, moving mass: runs at cruise speeds",
}
VELOCITY_WINDOW_S = 0.015
"""Half the span of positions a velocity is fitted to."""
CLOSING_SPEED_M_S = 0.005
"""How fast a motor closes its gap under the contact torque with active damping."""
REFERENCE_MASS_NOTE = "controller.feedforward.mass_kg"


class IdentifyError(DmcdError):
    """The identification was refused or aborted (the message says which and why)."""


def torque_quantum_nm(config: Config) -> float:
    """The drives' torque resolution at the motor (N·m): 1 ‰ of the rated torque in CST,
    1 mA times the torque constant in current mode. The script commands exact multiples
    of it, so the torque it records is the one the drives apply."""
    d = config.drives
    if d.mode == "current":
        return d.torque_constant_nm_per_a / 1000.0
    return d.rated_torque_nm / 1000.0


@dataclass
class Record:
    """Per cycle: time (s), both motors' positions (m, count centres, cart coordinates),
    the torques commanded in that cycle (N·m) and the phase's index in ``PHASES``."""

    t_s: list[float] = field(default_factory=list)
    ya_m: list[float] = field(default_factory=list)
    yb_m: list[float] = field(default_factory=list)
    tau_a_nm: list[float] = field(default_factory=list)
    tau_b_nm: list[float] = field(default_factory=list)
    phase: list[int] = field(default_factory=list)


@dataclass
class Estimates:
    """What the test motion found (SI; ``None``: not measurable on this run)."""

    gap_sum_m: float = math.nan  # gap_a + gap_b from the opposed preload
    stiffness_n_per_m: float | None = None  # one gear contact's
    gap_a_m: float = math.nan
    gap_b_m: float = math.nan
    static_forward_n: float = math.nan
    static_backward_n: float = math.nan
    coulomb_n: float = math.nan
    viscous_ns_per_m: float = math.nan
    coulomb_forward_n: float = math.nan
    coulomb_backward_n: float = math.nan
    moving_mass_kg: float = math.nan  # cart + both rotors (what a force accelerates)
    rotor_a_kg: float = math.nan  # each rotor's inertia reflected to the cart, J·(n/d)²
    rotor_b_kg: float = math.nan

    @property
    def backlash_m(self) -> float:
        """``plant.backlash_m`` (one value for both motors): the mean of the two gaps."""
        return 0.5 * (self.gap_a_m + self.gap_b_m)

    @property
    def static_n(self) -> float:
        return 0.5 * (self.static_forward_n + self.static_backward_n)

    @property
    def rotor_kg(self) -> float:
        return 0.5 * (self.rotor_a_kg + self.rotor_b_kg)

    @property
    def cart_mass_kg(self) -> float:
        """The cart alone: the moving mass less both rotors' reflected inertia."""
        return self.moving_mass_kg - self.rotor_a_kg - self.rotor_b_kg


@dataclass
class Fits:
    """The data behind the estimates, for the plot: (force N, value) pairs and lines."""

    preload: list[tuple[float, float]] = field(default_factory=list)  # (F, D) m
    preload_line: tuple[float, float] = (math.nan, math.nan)  # D = a + b·F
    cruise: list[tuple[float, float]] = field(default_factory=list)  # (v m/s, F N) signed
    friction_line: tuple[float, float] = (math.nan, math.nan)  # |F| = Fc + b·|v|
    breakaway: list[tuple[float, float]] = field(default_factory=list)  # (t s, F N)
    mass: list[tuple[float, float]] = field(default_factory=list)  # (Δv m/s, Δp N·s)


def line_fit(xs: list[float], ys: list[float]) -> tuple[float, float]:
    """Least squares ``y = a + b·x``: (a, b). Needs two different x."""
    n = len(xs)
    mx = sum(xs) / n
    my = sum(ys) / n
    sxx = sum((x - mx) ** 2 for x in xs)
    sxy = sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True))
    b = sxy / sxx
    return my - b * mx, b


def quadratic_fit(ts: list[float], ys: list[float]) -> float:
    """Least squares ``y = c0 + c1·t + c2·t²``: the second derivative 2·c2."""
    t0 = ts[0]
    return 2.0 * polyfit2([t - t0 for t in ts], ys)[2]


class SpeedProfile:
    """A velocity reference through cruise speeds, with raised-cosine accelerations:
    from rest at ``x0_m`` through each (speed, cruise time) to rest. ``sample(t)`` is
    (x, v, a, j) at ``t`` s from its start (at rest at the end after it)."""

    def __init__(self, x0_m: float, speeds_m_s: list[float], cruise_s: float,
                 transition_s: float) -> None:  # fmt: skip
        # segments: (t0, duration, v0, v1, x0, is_transition)
        self.segments: list[tuple[float, float, float, float, float, bool]] = []
        self.cruises: list[tuple[float, float, float]] = []  # (t0, t1, v) of each cruise
        t, x, v = 0.0, x0_m, 0.0
        for target in [*speeds_m_s, 0.0]:
            self.segments.append((t, transition_s, v, target, x, True))
            x += (v + target) * 0.5 * transition_s
            t += transition_s
            v = target
            if target != 0.0:
                self.segments.append((t, cruise_s, v, v, x, False))
                self.cruises.append((t, t + cruise_s, v))
                x += v * cruise_s
                t += cruise_s
        self.duration = t
        self.end_m = x

    def sample(self, t: float) -> tuple[float, float, float, float]:
        for t0, dur, v0, v1, x0, transition in self.segments:
            if t < t0 + dur:
                tau = max(t - t0, 0.0)
                if not transition:
                    return (x0 + v0 * tau, v0, 0.0, 0.0)
                dv = v1 - v0
                w = 2.0 * math.pi / dur
                x = x0 + v0 * tau + dv * (tau * tau / (2.0 * dur) + (math.cos(w * tau) - 1.0)
                                          / (w * w * dur))  # fmt: skip
                v = v0 + dv * (tau / dur - math.sin(w * tau) / (2.0 * math.pi))
                a = dv / dur * (1.0 - math.cos(w * tau))
                j = dv / dur * w * math.sin(w * tau)
                return (x, v, a, j)
        return (self.end_m, 0.0, 0.0, 0.0)


def run_travel_m(config: Config) -> float:
    """How far one velocity run goes (m): each cruise plus the transitions between."""
    c = config.identify
    profile = SpeedProfile(0.0, list(c.speeds_m_s), c.cruise_s, c.transition_s)
    return profile.end_m


def longest_s(config: Config) -> float:
    """The longest the test motion can take (s): every hold and ramp, each breakaway ramp
    to ``identify.breakaway_max_n``, both velocity runs (a bound, not a forecast)."""
    c = config.identify
    backlash = 2.0 * (3.0 * c.ramp_s + c.settle_s + len(c.preload_nm) * (c.ramp_s + c.hold_s))
    ramp_s = c.breakaway_max_n / c.ramp_n_per_s
    breakaway = 2.0 * (2.0 * c.ramp_s + 2.0 * c.settle_s + c.average_s + ramp_s)
    gaps = 2.0 * (c.ramp_s + 3.0 * c.settle_s)
    profile = SpeedProfile(0.0, list(c.speeds_m_s), c.cruise_s, c.transition_s)
    velocity = 2.0 * (profile.duration + c.settle_s)
    return backlash + breakaway + gaps + velocity + c.ramp_s


class Experiment:
    """The test motion's script and its record; ``step`` once per cycle.

    ``offset_m``: the coordinate of the encoders' zero (the cart's position is the mean of
    the two motors' count centres plus it). ``x0_m``, the start, is the first cycle's.
    """

    def __init__(self, config: Config, offset_m: float = 0.0,
                 progress: Progress | None = None) -> None:  # fmt: skip
        self.config = config
        self.cfg = config.identify
        mech = config.drives.mechanics()
        self.mpc = mech.metres_per_count
        self.fpt = mech.force_per_torque  # N at the cart per N·m at a motor
        self.period_s = config.period_s
        self.quantum_nm = torque_quantum_nm(config)
        self.torque_max_nm = config.drives.torque_max_nm
        self.delay = config.drives.torque_delay_cycles
        self.offset_m = offset_m
        self.progress = progress
        self.record = Record()
        self.estimates = Estimates()
        self.fits = Fits()
        self.phase = 0
        self.phase_spans: list[tuple[str, float, float]] = []
        self.t_s = 0.0
        self.counts = (0, 0)
        self.x0_m = math.nan
        self.tau = (0.0, 0.0)  # the last command
        self.done = False
        self._script: Script = self._run()
        self._check()

    def _check(self) -> None:
        """Torque levels within the drives' limit (a level that would clip lies)."""
        c = self.cfg
        top = self.torque_max_nm
        for i, level in enumerate(c.preload_nm):
            if level >= top:
                raise ConfigError(
                    f"identify.preload_nm[{i}] must be below drives.torque_max_nm = {top} N·m, "
                    f"got {level!r}"
                )
        if c.breakaway_max_n / (2.0 * self.fpt) >= top:
            raise ConfigError(
                f"identify.breakaway_max_n must be below 2·drives.torque_max_nm·n/d = "
                f"{2.0 * top * self.fpt:g} N, got {c.breakaway_max_n!r}"
            )
        travel = run_travel_m(self.config)
        if travel >= 0.5 * c.travel_m:
            raise ConfigError(
                f"identify.travel_m = {c.travel_m} m is too short for the velocity runs: they "
                f"go {travel:.4f} m each way from the start, which must be under half the "
                "window: raise identify.travel_m or lower identify.speeds_m_s / cruise_s"
            )

    @property
    def phase_name(self) -> str:
        return PHASES[self.phase]

    # -- the per-cycle interface -----------------------------------------------------------

    def step(self, t_s: float, counts_a: int, counts_b: int) -> Torques | None:
        """One cycle's encoders in, its torques out; ``None`` once the script has ended.

        Raises IdentifyError if the cart leaves the travel window (the caller takes the
        torque off)."""
        mpc = self.mpc
        ya = (counts_a + 0.5) * mpc + self.offset_m
        yb = (counts_b + 0.5) * mpc + self.offset_m
        x = 0.5 * (ya + yb)
        if self.x0_m != self.x0_m:
            self.x0_m = x
        elif abs(x - self.x0_m) > 0.5 * self.cfg.travel_m:
            raise IdentifyError(
                f"aborted in phase {PHASES[self.phase]}: the cart at {x:.6f} m left the travel "
                f"window {self.x0_m:.6f} ± {0.5 * self.cfg.travel_m:g} m (identify.travel_m)"
            )
        rec = self.record
        self.t_s = t_s
        self.counts = (counts_a, counts_b)
        rec.t_s.append(t_s)
        rec.ya_m.append(ya)
        rec.yb_m.append(yb)
        try:
            tau_a, tau_b = next(self._script)
        except StopIteration:
            self.done = True
            rec.t_s.pop()
            rec.ya_m.pop()
            rec.yb_m.pop()
            return None
        q = self.quantum_nm
        tau_a = round(tau_a / q) * q
        tau_b = round(tau_b / q) * q
        self.tau = (tau_a, tau_b)
        rec.tau_a_nm.append(tau_a)
        rec.tau_b_nm.append(tau_b)
        rec.phase.append(self.phase)
        return self.tau

    # -- script helpers --------------------------------------------------------------------

    def _cycles(self, seconds: float) -> int:
        return max(1, round(seconds / self.period_s))

    def _hold(self, tau_a: float, tau_b: float, seconds: float) -> Script:
        for _ in range(self._cycles(seconds)):
            yield (tau_a, tau_b)

    def _ramp(self, tau_a: float, tau_b: float, seconds: float) -> Script:
        a0, b0 = self.tau
        n = self._cycles(seconds)
        for i in range(1, n + 1):
            f = i / n
            yield (a0 + (tau_a - a0) * f, b0 + (tau_b - b0) * f)

    def _damped(self, tau_a: float, tau_b: float, seconds: float) -> Script:
        """Hold torques with active damping of each motor's own velocity: a motor crossing
        its gap under a small torque lands at about ``CLOSING_SPEED_M_S`` and does not
        bounce; at rest (the count steady) the torques are exactly the ones asked for."""
        rec = self.record
        fpt = self.fpt
        force = max(abs(tau_a), abs(tau_b)) * fpt
        gain = force / CLOSING_SPEED_M_S / fpt / self.period_s  # N·m per metre per cycle
        cap = 4.0 * max(abs(tau_a), abs(tau_b))
        for _ in range(self._cycles(seconds)):
            if len(rec.t_s) < 2:
                yield (tau_a, tau_b)
                continue
            da = max(-cap, min(cap, gain * (rec.ya_m[-1] - rec.ya_m[-2])))
            db = max(-cap, min(cap, gain * (rec.yb_m[-1] - rec.yb_m[-2])))
            yield (tau_a - da, tau_b - db)

    def _mean(self, values: list[float], seconds: float) -> float:
        n = self._cycles(seconds)
        tail = values[-n:]
        return sum(tail) / len(tail)

    def _relative(self, seconds: float) -> float:
        """Mean of y_a − y_b over the last ``seconds`` (m)."""
        rec = self.record
        n = self._cycles(seconds)
        pairs = zip(rec.ya_m[-n:], rec.yb_m[-n:], strict=True)
        diffs = [a - b for a, b in pairs]
        return sum(diffs) / len(diffs)

    def _say(self, text: str) -> None:
        if self.progress is not None:
            self.progress(text)

    def acting_force_n(self, k: int) -> float:
        """The total force the motors put on the system over [t_k, t_k+1) (N): the
        torques commanded ``delay`` cycles before (a synchronous RPDO acts at the next
        SYNC)."""
        rec = self.record
        i = k - self.delay
        if i < 0:
            return 0.0
        return (rec.tau_a_nm[i] + rec.tau_b_nm[i]) * self.fpt

    # -- the script --------------------------------------------------------------------------

    def _run(self) -> Script:
        for index, (name, phase) in enumerate(
            zip(PHASES, (self._backlash, self._breakaway, self._gaps, self._velocity),
                strict=True)
        ):  # fmt: skip
            self.phase = index
            t0 = self.t_s
            self._say(f"phase {index + 1}/{len(PHASES)} {name}: {PHASE_TITLES[name]}")
            yield from phase()
            self.phase_spans.append((name, t0, self.t_s))
        yield from self._ramp(0.0, 0.0, self.cfg.ramp_s)

    def _backlash(self) -> Script:
        c = self.cfg
        q = self.quantum_nm
        levels = sorted(round(level / q) * q for level in c.preload_nm)
        rel: dict[int, list[float]] = {1: [], -1: []}
        for s in (1, -1):
            yield from self._ramp(s * levels[0], -s * levels[0], c.ramp_s)  # across, gently
            yield from self._hold(s * levels[0], -s * levels[0], c.settle_s)
            for level in levels:
                yield from self._ramp(s * level, -s * level, c.ramp_s)
                yield from self._hold(s * level, -s * level, c.hold_s)
                rel[s].append(self._relative(c.average_s))
            yield from self._ramp(s * levels[0], -s * levels[0], c.ramp_s)
        forces = [level * self.fpt for level in levels]
        widths = [p - m for p, m in zip(rel[1], rel[-1], strict=True)]
        intercept, slope = line_fit(forces, widths)
        est = self.estimates
        est.gap_sum_m = intercept
        # 4 deflections F/k (two contacts, each way) per unit of force: slope = 4/k
        est.stiffness_n_per_m = 4.0 / slope if slope > 0.0 else None
        self.fits.preload = list(zip(forces, widths, strict=True))
        self.fits.preload_line = (intercept, slope)
        k = est.stiffness_n_per_m
        self._say(
            f"  gaps a + b {intercept * 1e3:.4f} mm, contact stiffness "
            + (f"{k:.4g} N/m" if k is not None else "not measurable (no deflection)")
        )

    def _deflection_m(self, force_n: float) -> float:
        k = self.estimates.stiffness_n_per_m
        return force_n / k if k is not None else 0.0

    def _breakaway(self) -> Script:
        for sign in (1.0, -1.0):
            yield from self._breakaway_one(sign)
        est = self.estimates
        self._say(f"  static friction {est.static_forward_n:.3f} N forward, "
                  f"{est.static_backward_n:.3f} N backward")  # fmt: skip

    def _breakaway_one(self, sign: float) -> Script:
        c = self.cfg
        q = self.quantum_nm
        rec = self.record
        contact = sign * max(q, round(c.contact_nm / q) * q)
        yield from self._ramp(contact, contact, c.ramp_s)
        yield from self._damped(contact, contact, c.settle_s)  # both gaps closed, one way
        yield from self._hold(contact, contact, c.average_s)
        x_ref = 0.5 * (self._mean(rec.ya_m, c.average_s) + self._mean(rec.yb_m, c.average_s))
        f0 = 2.0 * contact * self.fpt
        threshold = c.breakaway_counts * self.mpc
        start = len(rec.t_s)
        f = f0
        step_n = sign * c.ramp_n_per_s * self.period_s
        while True:
            f += step_n
            if abs(f) > c.breakaway_max_n:
                raise IdentifyError(
                    f"aborted in phase breakaway: the cart did not move "
                    f"{'forward' if sign > 0 else 'backward'} under "
                    f"{c.breakaway_max_n:g} N (identify.breakaway_max_n): is it blocked?"
                )
            # one quantum on one motor at a time: the total force in steps of one quantum
            units = round(f / self.fpt / q)
            yield (math.ceil(units / 2) * q, math.floor(units / 2) * q)
            k = len(rec.t_s) - 1
            if sign * (self._moved(k, x_ref, f0)) > threshold:
                break
        # the last cycle still at its place (within a count, beyond the deflection)
        j = k
        while j > start and sign * self._moved(j, x_ref, f0) > self.mpc:
            j -= 1
        # it moved under the force level acting then (the ramp is a staircase of torque
        # quanta) and held under the level before it: the breakaway lies between the two
        level = self.acting_force_n(j)
        i = j
        while i > start and abs(self.acting_force_n(i - 1) - level) < 1e-9:
            i -= 1
        force = 0.5 * abs(self.acting_force_n(i - 1) + level)
        self.fits.breakaway.append((rec.t_s[j], sign * force))
        if sign > 0:
            self.estimates.static_forward_n = force
        else:
            self.estimates.static_backward_n = force
        yield from self._ramp(0.0, 0.0, c.ramp_s)
        yield from self._hold(0.0, 0.0, c.settle_s)

    def _moved(self, k: int, x_ref: float, f0: float) -> float:
        """How far the cart has moved at cycle ``k`` (m): the motors' mean less their
        contact deflection under the force acting then (each motor carries half)."""
        rec = self.record
        x = 0.5 * (rec.ya_m[k] + rec.yb_m[k])
        force = self.acting_force_n(k - 1) if k >= 1 else f0
        return x - x_ref - self._deflection_m(0.5 * (force - f0))

    def _gaps(self) -> Script:
        est = self.estimates
        static = min(est.static_forward_n, est.static_backward_n)
        q = self.quantum_nm
        probe = max(q, round(self.cfg.probe_fraction * static / self.fpt / q) * q)
        rotors: list[list[float]] = [[], []]
        for i in (0, 1):
            gap, accels = yield from self._gap_one(i, probe)
            rotors[i] = accels
            if i == 0:
                est.gap_a_m = gap
            else:
                est.gap_b_m = gap
        force = probe * self.fpt
        est.rotor_a_kg = force / (sum(rotors[0]) / len(rotors[0]))
        est.rotor_b_kg = force / (sum(rotors[1]) / len(rotors[1]))
        self._say(f"  gap a {est.gap_a_m * 1e3:.4f} mm, gap b {est.gap_b_m * 1e3:.4f} mm "
                  f"(swung at {force:.3f} N); rotors reflected {est.rotor_a_kg:.3f} kg, "
                  f"{est.rotor_b_kg:.3f} kg")  # fmt: skip

    def _gap_one(self, i: int, probe: float) -> Generator[Torques, None, tuple[float, list[float]]]:
        """Motor ``i`` swings (−, +, −) while the other holds the cart forward."""
        c = self.cfg
        rec = self.record

        def torques(swing: float) -> Torques:
            return (swing, probe) if i == 0 else (probe, swing)

        def rel() -> float:
            r = self._relative(c.average_s)
            return r if i == 0 else -r

        own = rec.ya_m if i == 0 else rec.yb_m
        yield from self._ramp(*torques(-probe), c.ramp_s)
        yield from self._hold(*torques(-probe), c.settle_s)
        r0 = rel()
        y0 = self._mean(own, c.average_s)
        first = len(rec.t_s)
        yield from self._hold(*torques(probe), c.settle_s)
        r1 = rel()
        y1 = self._mean(own, c.average_s)
        second = len(rec.t_s)
        yield from self._hold(*torques(-probe), c.settle_s)
        r2 = rel()
        deflections = 2.0 * self._deflection_m(probe * self.fpt)
        gap = 0.5 * ((r1 - r0) + (r1 - r2)) - deflections
        accels = []
        # in free flight the cart stays; its jolt at the landing is left out (the landing
        # point is the start plus the travel against the holding motor)
        flights = ((first, second, y0, y0 + (r1 - r0)), (second, len(rec.t_s), y1, y1 - (r1 - r2)))
        for lo, hi, y_from, y_to in flights:
            a = self._free_flight(own, lo, hi, y_from, y_to)
            if a is not None:
                accels.append(a)
        if not accels:
            raise IdentifyError(
                f"aborted in phase gaps: motor {'ab'[i]} never flew freely across its gap "
                "(too few cycles between its contacts: lower identify.probe_fraction)"
            )
        return gap, accels

    def _free_flight(self, own: list[float], lo: int, hi: int, y_from: float,
                     y_to: float) -> float | None:  # fmt: skip
        """|acceleration| of a rotor in free flight from ``y_from`` towards ``y_to``: a
        parabola fitted to its first pass through the middle 80 % between the two."""
        span = y_to - y_from
        ts: list[float] = []
        ys: list[float] = []
        rec = self.record
        for k in range(lo, hi):
            u = (own[k] - y_from) / span
            if 0.1 < u < 0.9:
                ts.append(rec.t_s[k])
                ys.append(own[k])
            elif ts:
                break
        if len(ts) < 6:
            return None
        return abs(quadratic_fit(ts, ys))

    def _velocity(self) -> Script:
        c = self.cfg
        rec = self.record
        loop = build_loop(self.config)
        loop.offset_m = self.offset_m  # the loop's coordinate is ours
        x_start = 0.5 * (self._mean(rec.ya_m, c.average_s) + self._mean(rec.yb_m, c.average_s))
        speeds = list(c.speeds_m_s)
        out = SpeedProfile(x_start, speeds, c.cruise_s, c.transition_s)
        back = SpeedProfile(out.end_m, [-v for v in speeds], c.cruise_s, c.transition_s)
        cruises: list[tuple[float, float, float]] = []
        ferror = self.config.supervisor.ferror_m
        for profile in (out, back):
            t0 = self.t_s + self.period_s  # the reference starts with the next cycle
            loop.follow(profile, t0, profile.duration, profile.end_m)
            cruises += [(t0 + a, t0 + b, v) for a, b, v in profile.cruises]
            for _ in range(self._cycles(profile.duration + c.settle_s)):
                ca, cb = self.counts
                torques = loop.step(self.t_s, ca, cb)
                if abs(loop.x_ref - loop.x_cart) > ferror:  # the supervisor's limit
                    raise IdentifyError(
                        f"aborted in phase velocity: following error "
                        f"{(loop.x_ref - loop.x_cart) * 1e3:+.3f} mm beyond "
                        f"supervisor.ferror_m = {ferror:g} m"
                    )
                yield torques
        self._friction_and_mass(cruises)

    def _window(self, t0: float, t1: float) -> tuple[int, int]:
        """Record indices of the cycles in [t0, t1)."""
        ts = self.record.t_s
        return bisect.bisect_left(ts, t0 - 1e-9), bisect.bisect_left(ts, t1 - 1e-9)

    def _velocity_at(self, t: float) -> tuple[float, float]:
        """The cart's position (m) and velocity (m/s) at ``t``: a quadratic fitted to the
        motors' mean over ±``VELOCITY_WINDOW_S`` (unbiased under a steady acceleration)."""
        rec = self.record
        lo, hi = self._window(t - VELOCITY_WINDOW_S, t + VELOCITY_WINDOW_S)
        ts = [rec.t_s[k] - t for k in range(lo, hi)]
        xs = [0.5 * (rec.ya_m[k] + rec.yb_m[k]) for k in range(lo, hi)]
        c0, c1, _ = polyfit2(ts, xs)
        return c0, c1

    def impulse_ns(self, lo: int, hi: int) -> float:
        """∫F dt from row ``lo``'s time to row ``hi``'s (N·s). Rows are cycles with
        feedback; where cycles between two rows had none (a missed TPDO, a stalled host)
        the drives went on with the last torques commanded, so each row's torques act
        from ``delay`` cycles after it until the next row's take over."""
        rec = self.record
        ts = rec.t_s
        period = self.period_s
        total = 0.0
        for k in range(lo, hi):
            span = ts[k + 1] - ts[k]
            first = min(span, self.delay * period)
            # the previous row's torques for the first ``delay`` cycles, then this row's
            total += self.acting_force_n(k) * first
            total += (rec.tau_a_nm[k] + rec.tau_b_nm[k]) * self.fpt * (span - first)
        return total

    def _friction_and_mass(self, cruises: list[tuple[float, float, float]]) -> None:
        """One least squares over windows [t1, t2] inside and between the cruises:
        ∫F dt = Mt·(v2 − v1) + Fc·sgn(v)·(t2 − t1) + b·(x2 − x1), for (Mt, Fc, b)."""
        c = self.cfg
        rec = self.record
        skip = min(0.1, 0.4 * c.cruise_s)  # the controller settles after a transition
        margin = min(2.0 * VELOCITY_WINDOW_S, 0.2 * c.cruise_s)
        # (t_a, t_b, v) per cruise: the part of it the windows start and end in
        spans = [(t0 + skip, t1 - margin, v) for t0, t1, v in cruises]
        windows: list[tuple[float, float, float]] = []  # t1, t2, sign
        for t_a, t_b, v in spans:
            windows.append((t_a, t_b, math.copysign(1.0, v)))
        for (_, t_b, va), (t_a, _, vb) in itertools.pairwise(spans):
            if va * vb > 0.0:  # one way: no stop between (static friction is no line in v)
                windows.append((t_b, t_a, math.copysign(1.0, va)))
        rows: list[tuple[float, float, float, float, float]] = []  # dv, s·dt, dx, J, dt
        for t1, t2, sgn in windows:
            x1, v1 = self._velocity_at(t1)
            x2, v2 = self._velocity_at(t2)
            lo, hi = self._window(t1, t2)
            impulse = self.impulse_ns(lo, hi)
            dt = rec.t_s[hi] - rec.t_s[lo]
            rows.append((v2 - v1, sgn * dt, x2 - x1, impulse, dt))
        mt, fc, b = lstsq3([(r[0], r[1], r[2]) for r in rows], [r[3] for r in rows])
        est = self.estimates
        est.moving_mass_kg, est.coulomb_n, est.viscous_ns_per_m = mt, fc, b
        for sgn in (1.0, -1.0):  # each way: Coulomb with the mass and viscous of the fit
            side = [r for r in rows if r[1] * sgn > 0.0]
            rest = sum(sgn * (r[3] - mt * r[0] - b * r[2]) for r in side)
            value = rest / sum(r[4] for r in side)
            if sgn > 0:
                est.coulomb_forward_n = value
            else:
                est.coulomb_backward_n = value
        for t_a, t_b, v in spans:
            lo, hi = self._window(t_a, t_b)
            force = sum(self.acting_force_n(k) for k in range(lo, hi)) / (hi - lo)
            self.fits.cruise.append((v, force))
        self.fits.friction_line = (fc, b)
        self.fits.mass = [(r[0], r[3] - r[1] * fc - b * r[2]) for r in rows]
        self._say(
            f"  Coulomb {fc:.3f} N, viscous {b:.3f} N·s/m, moving mass "
            f"{est.moving_mass_kg:.3f} kg (cart {est.cart_mass_kg:.3f} kg + rotors)"
        )


def polyfit2(ts: list[float], ys: list[float]) -> tuple[float, float, float]:
    """Least squares ``y = c0 + c1·t + c2·t²``: (c0, c1, c2)."""
    cols = [(1.0, t, t * t) for t in ts]
    return lstsq3(cols, ys)


def lstsq3(cols: list[tuple[float, float, float]], ys: list[float]) -> tuple[float, float, float]:
    """Least squares for three unknowns: the normal equations by Cramer's rule."""
    a = [[sum(r[i] * r[j] for r in cols) for j in range(3)] for i in range(3)]
    rhs = [sum(r[i] * y for r, y in zip(cols, ys, strict=True)) for i in range(3)]

    def det(m: list[list[float]]) -> float:
        return (
            m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
        )

    d = det(a)
    out = []
    for j in range(3):
        m = [[rhs[i] if col == j else a[i][col] for col in range(3)] for i in range(3)]
        out.append(det(m) / d)
    return out[0], out[1], out[2]


# -- the results ----------------------------------------------------------------------------

GAIN_PATHS = (
    "controller.cascade.vel.kp", "controller.cascade.vel.ki", "controller.cascade.vel.kd",
    "controller.cascade.acc.kp", "controller.cascade.acc.ki", "controller.cascade.acc.kd",
    "controller.ffpid.pid.kp", "controller.ffpid.pid.ki", "controller.ffpid.pid.kd",
)  # fmt: skip
"""The gains that are a force (or a mass) per unit of error: they scale with the mass so
that the loops keep their bandwidths. pos_kp (1/s) and vel_nested (an acceleration
command) do not depend on the mass."""


def plant_values(est: Estimates, config: Config) -> dict[str, float | None]:
    """The ``plant`` section's values the test motion found (None: not measured)."""
    fpt = config.drives.mechanics().force_per_torque
    return {
        "mass_kg": est.cart_mass_kg,
        "rotor_inertia_kgm2": est.rotor_kg / (fpt * fpt),
        "backlash_m": est.backlash_m,
        "contact_stiffness_n_per_m": est.stiffness_n_per_m,
        "coulomb_n": est.coulomb_n,
        "static_n": est.static_n,
        "viscous_ns_per_m": est.viscous_ns_per_m,
    }


def suggested(est: Estimates, config: Config) -> dict[str, float]:
    """Dotted paths to the suggested controller values: the feed-forward's model from the
    estimates, the force gains scaled by the moving mass over the mass the configuration
    was tuned for (``controller.feedforward.mass_kg``), the compliance 1/(2k)."""
    from dmcd.config import get_path

    ff = config.controller.feedforward
    ratio = est.moving_mass_kg / ff.mass_kg if ff.mass_kg > 0.0 else 1.0
    out: dict[str, float] = {
        "controller.feedforward.mass_kg": est.moving_mass_kg,
        "controller.feedforward.coulomb_n": est.coulomb_n,
        "controller.feedforward.viscous_ns_per_m": est.viscous_ns_per_m,
    }
    if est.stiffness_n_per_m is not None:
        out["controller.compliance_m_per_n"] = 0.5 / est.stiffness_n_per_m
    for path in GAIN_PATHS:
        value = float(get_path(config, path))
        if value != 0.0:
            out[path] = value * ratio
    return out


def mass_ratio(est: Estimates, config: Config) -> float:
    ff = config.controller.feedforward
    return est.moving_mass_kg / ff.mass_kg if ff.mass_kg > 0.0 else 1.0


def _nest(flat: dict[str, Any]) -> dict[str, Any]:
    tree: dict[str, Any] = {}
    for path, value in flat.items():
        node = tree
        *parents, leaf = path.split(".")
        for name in parents:
            node = node.setdefault(name, {})
        node[leaf] = value
    return tree


def fragment(est: Estimates, config: Config) -> dict[str, Any]:
    """The YAML fragment as a tree: ``plant`` (the cart's values) and the suggested
    ``controller`` values (merge it into a configuration file)."""
    plant = {k: v for k, v in plant_values(est, config).items() if v is not None}
    return {"plant": plant, **_nest(suggested(est, config))}


def fragment_yaml(est: Estimates, config: Config, header: list[str]) -> str:
    """The fragment as YAML text, with comments saying where each value comes from."""
    import yaml

    plant = plant_values(est, config)
    notes = {
        "mass_kg": f"the cart alone: moving mass {est.moving_mass_kg:.4g} kg less both rotors",
        "rotor_inertia_kgm2": f"per motor; reflected {est.rotor_a_kg:.4g} kg (a), "
        f"{est.rotor_b_kg:.4g} kg (b) at the cart",
        "backlash_m": f"mean of motor a {est.gap_a_m * 1e3:.4f} mm, motor b "
        f"{est.gap_b_m * 1e3:.4f} mm (a + b {est.gap_sum_m * 1e3:.4f} mm under preload)",
        "contact_stiffness_n_per_m": "one gear contact, from the preload's deflection",
        "coulomb_n": f"forward {est.coulomb_forward_n:.4g} N, backward "
        f"{est.coulomb_backward_n:.4g} N",
        "static_n": f"breakaway forward {est.static_forward_n:.4g} N, backward "
        f"{est.static_backward_n:.4g} N",
        "viscous_ns_per_m": "slope of the cruise forces over speed",
    }
    lines = [f"# {h}" if h else "#" for h in header]
    lines.append("plant:")
    for name, value in plant.items():
        if value is None:
            lines.append(f"  # {name}: not measurable on this run ({notes[name]})")
            continue
        lines.append(f"  {name}: {_num(value)}  # {notes[name]}")
    ratio = mass_ratio(est, config)
    lines.append(
        f"# suggested: the model from the estimates; force gains × {ratio:.4f} (moving mass "
        f"over {REFERENCE_MASS_NOTE} = {config.controller.feedforward.mass_kg:g} kg)"
    )
    shown = {path: float(f"{value:.6g}") for path, value in suggested(est, config).items()}
    body = yaml.safe_dump(_nest(shown), sort_keys=False,
                          default_flow_style=False)  # fmt: skip
    return "\n".join(lines) + "\n" + body


def _num(value: float) -> str:
    return f"{value:.6g}" if abs(value) < 1e5 else f"{value:.6e}"
