"""Velocity and acceleration of the cart from quantised encoder positions.

The controller sees the mean of two motor encoders, ≈ 0.767 µm per level (1.534 µm per
count); a one-level step is 0.77 mm/s in a backward difference and 0.77 m/s² in a second
difference at 1 kHz, far too noisy for the acceleration PI of a P-PI-PI cascade (docs/model.md §4).
Three estimators, all predict–correct with a constant gain, chosen by ``kind``:

``abg``
    α-β-γ filter: state [x, v, a], constant-acceleration model, gains that put the three
    poles of the error dynamics at ``z = exp(−2π·bandwidth_hz·T)`` (critically damped:
    no overshoot). Velocity has no lag on ramps and parabolas; acceleration lags like a
    third-order low pass, ≈ 3/(2π·f) (16 ms at 30 Hz).
``kalman``
    Steady-state Kalman filter: state [x, v, a, j], constant-jerk model driven by white
    snap of density ``process_snap_std`` (m/s⁴/√Hz), measurement noise
    ``measurement_std_m``. The poles are the Butterworth pattern of natural frequency
    ``f_n = (q²/(r²·T))^(1/8)/2π``. Tracking jerk removes the acceleration lag on the
    planner's snap-limited moves; the price is ≈ 60 % overshoot of â after a step in the
    true acceleration (abg: none).
``difference``
    Backward differences of the measurement, each through a first-order low pass at
    ``velocity_filter_hz`` (velocity, then the difference of the filtered velocity):
    the baseline the seed had, kept for comparison.

A known acceleration ``u_accel_m_s2`` (the one that acted over the last period, e.g. the
previous command converted to m/s², or the planner's feed-forward) enters the model
as an input: the state then holds only the unknown part, so commanded acceleration reaches
``a_hat`` without the observer's lag. With u = 0 the models are the plain ones above.

Tuning (1 kHz, measurement floor-quantised to 1.534 µm/2, seed Figure 3 move
0.05 → 0.10 m plus 1 s at rest, errors after a 0.2 s settle; "lag" is the least-squares
delay of v̂ against a and of â against j; "step" is the time â takes to reach 50 % of a
step in the true acceleration; "1-level" the peak |â| after a single 0.767 µm step):

=================  =========  =========  =========  =====  =======  =======  ========
kind               v rms      v max      a rms      v lag  a lag    step     1-level
                   m/s        m/s        m/s²       ms     ms       ms       m/s²
=================  =========  =========  =========  =====  =======  =======  ========
abg 30 Hz          2.0e-5     1.1e-4     1.3e-3     0.0    15.5     14       6.3e-3
abg 60 Hz          5.5e-5     2.2e-4     7.1e-3     0.0    7.6      7        2.5e-2
kalman q=1         1.4e-5     1.0e-4     1.2e-3     0.0    0.0      13 (*)   6.6e-3
kalman q=10        3.1e-5     1.6e-4     4.8e-3     0.0    0.0      7 (*)    2.1e-2
kalman q=100       6.9e-5     2.8e-4     2.0e-2     0.0    0.4      4 (*)    6.6e-2
difference 200 Hz  1.8e-4     5.5e-4     1.8e-1     0.9    0.9      2        3.9e-1
2nd difference     —          —          4.7e-1     —      —        —        7.7e-1
=================  =========  =========  =========  =====  =======  =======  ========

(*) with ≈ 60 % overshoot. Defaults: abg 30 Hz, kalman q = 10 m/s⁴/√Hz, difference
200 Hz. Passing the true acceleration as ``u_accel_m_s2`` leaves the noise unchanged and
cuts the abg acceleration lag from 15.5 ms to 0.5 ms (half a period: the input is taken
as constant over the last period).

Why these defaults. Noise is cheap here: on the reference cart (13 kg with the reflected
rotor inertia, 500 N per N·m of total torque) 1e-3 m/s² is 2.6e-5 N·m of total torque,
so the bandwidth is set by lag, not by noise. Lower bandwidths give slightly smaller rms
errors on this slow move (abg: a rms 6.8e-4 at 15–20 Hz) but an acceleration lag of
3/ω ≥ 24 ms, which would cap an acceleration loop at a few Hz; above ≈ 60 Hz the noise
grows as f^2.5. abg 30 Hz sits between. The Kalman filter at q = 10 (f_n ≈ 31 Hz with the
default r) answers an acceleration step twice as fast as abg 30 Hz and has no lag on
planned moves, for 3.6× its acceleration noise (still ≈ 1e-4 N·m); q = 1 matches abg
30 Hz in step speed and noise if the noise matters more. A one-level jitter at standstill
moves â by ≈ 6e-3 (abg) / 2e-2 (kalman) m/s²: this is why the torque split measures
position alone by default (an acceleration term at weight 1 would drop the preload).
In the closed loop (README): ``difference`` is the default, the P-PI cascade's choice for
its 0.9 ms lag; P-PI-PI runs on ``abg`` at 30 Hz fed with the commanded force.
``measurement_std_m`` defaults to the quantisation noise of the averaged encoders,
(1.534 µm/2)/√12 = 0.221 µm.

``update`` is on the hot path: float arithmetic only; the Kalman gain is computed once,
at construction, by the doubling algorithm for the discrete Riccati equation (numpy).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from dmcd.errors import ConfigError

ObserverKind = Literal["abg", "kalman", "difference"]
KINDS: tuple[str, ...] = ("abg", "kalman", "difference")

ENCODER_COUNT_M = 2.0 * math.pi * 0.01 / (5 * 8192)
"""Cart travel per quadrature count of one motor encoder on the reference cart (m)."""
DEFAULT_MEASUREMENT_STD_M = 0.5 * ENCODER_COUNT_M / math.sqrt(12.0)
"""Quantisation noise of the mean of two encoders: (count/2)/√12 (m)."""
KALMAN_MIN_HZ = 1e-3
"""Lowest Kalman natural frequency accepted (Hz): below it the filter would take hours."""

_GATE = 1e150
"""Innovations (m) beyond ±_GATE are treated like non-finite measurements (no overflow)."""


def _positive(field: str, value: object, unit: str) -> float:
    """``value`` as a finite float > 0, or a ConfigError naming ``field``."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{field} must be a finite number > 0 {unit}, got {value!r}")
    result = float(value)
    if not (math.isfinite(result) and result > 0.0):
        raise ConfigError(f"{field} must be a finite number > 0 {unit}, got {value!r}")
    return result


@dataclass(frozen=True)
class ObserverConfig:
    """Which estimator and its tuning (see the module docstring for the measurements).

    ``bandwidth_hz`` (abg): triple pole, 0 < f < 1/(4T). ``process_snap_std`` (kalman):
    white snap density, m/s⁴/√Hz. ``measurement_std_m`` (kalman): position noise, m.
    ``velocity_filter_hz`` (difference): first-order low pass, 0 < f < 1/(2T).
    """

    # the P-PI cascade runs best on the low-lag difference (0.9 ms); P-PI-PI needs an
    # acceleration estimate and takes "kalman" or "abg" (README, scenario table)
    kind: ObserverKind = "difference"
    bandwidth_hz: float = 30.0
    process_snap_std: float = 10.0
    measurement_std_m: float = DEFAULT_MEASUREMENT_STD_M
    velocity_filter_hz: float = 200.0

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f"kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        for field, unit in (
            ("bandwidth_hz", "Hz"),
            ("process_snap_std", "m/s⁴/√Hz"),
            ("measurement_std_m", "m"),
            ("velocity_filter_hz", "Hz"),
        ):
            object.__setattr__(self, field, _positive(field, getattr(self, field), unit))


def transition_matrix(order: int, period_s: float) -> list[list[float]]:
    """The chain of ``order`` integrators sampled with period T: A[i][j] = T^(j−i)/(j−i)!."""
    return [
        [period_s ** (j - i) / math.factorial(j - i) if j >= i else 0.0 for j in range(order)]
        for i in range(order)
    ]


def abg_gain(bandwidth_hz: float, period_s: float) -> tuple[float, float, float]:
    """Gains (α, β/T, γ/T²) placing the three poles of (I − L·C)·A at exp(−2π·f·T)."""
    p = math.exp(-2.0 * math.pi * bandwidth_hz * period_s)
    q = 1.0 - p
    return (
        1.0 - p * p * p,
        1.5 * q * q * (1.0 + p) / period_s,
        q * q * q / (period_s * period_s),
    )


def kalman_natural_hz(process_snap_std: float, measurement_std_m: float, period_s: float) -> float:
    """Natural frequency (Hz) of the steady-state constant-jerk Kalman filter's poles."""
    ratio = process_snap_std / measurement_std_m
    return float((ratio * ratio / period_s) ** 0.125 / (2.0 * math.pi))


def kalman_gain(
    process_snap_std: float, measurement_std_m: float, period_s: float
) -> tuple[float, float, float, float]:
    """Steady-state Kalman gain for [x, v, a, j] under white snap, measuring x.

    Solved in the scaled state z_i = x_i·T^i with R = 1, where the discretised process
    noise is ρ·Q0 with ρ = q²·T⁷/r² and Q0_ij = 1/((3−i)!·(3−j)!·(7−i−j)), by the
    structure-preserving doubling algorithm (quadratic convergence, no slow tail).
    """
    n = 4
    rho = (process_snap_std / measurement_std_m) ** 2 * period_s**7
    fact = [math.factorial(k) for k in range(n)]
    q0 = np.array(
        [
            [1.0 / (fact[n - 1 - i] * fact[n - 1 - j] * (2 * n - 1 - i - j)) for j in range(n)]
            for i in range(n)
        ]
    )
    a_scaled = np.array(transition_matrix(n, 1.0))
    c = np.zeros((1, n))
    c[0, 0] = 1.0
    # Filter DARE P = A P A' − A P C'(C P C' + 1)⁻¹ C P A' + Q is the control DARE of (A', C').
    ak = a_scaled.T.copy()
    gk = c.T @ c
    hk = rho * q0
    eye = np.eye(n)
    for _ in range(200):
        w = np.linalg.solve(eye + gk @ hk, eye)
        a_next = ak @ w @ ak
        g_next = gk + ak @ w @ gk @ ak.T
        h_next = hk + ak.T @ hk @ w @ ak
        done = np.max(np.abs(h_next - hk)) <= 1e-15 * np.max(np.abs(h_next))
        ak, gk, hk = a_next, g_next, 0.5 * (h_next + h_next.T)
        if done:
            break
    else:
        raise ConfigError(
            "process_snap_std: the Kalman Riccati equation did not converge for "
            f"process_snap_std={process_snap_std!r}, measurement_std_m={measurement_std_m!r}"
        )
    p_prior = hk
    k_scaled = p_prior[:, 0] / (p_prior[0, 0] + 1.0)
    gain = tuple(float(k_scaled[i]) / period_s**i for i in range(n))
    if not all(math.isfinite(g) for g in gain):
        raise ConfigError(
            f"process_snap_std: the Kalman gain is not finite for process_snap_std="
            f"{process_snap_std!r}, measurement_std_m={measurement_std_m!r}"
        )
    return (gain[0], gain[1], gain[2], gain[3])


class Observer:
    """Estimates (x, v, a) of the cart from one position measurement per period.

    When deadlines were skipped, ``elapse(n)`` before ``update`` makes that update cover
    the n periods since the last one (``elapse(1)`` after it restores the one-period
    coefficients). Call ``reset`` with the known state before the first ``update`` (else
    the first finite measurement starts it at rest). A NaN, infinite or absurd
    (innovation > 1e150 m) measurement skips the correction: the estimate is predicted
    only.
    """

    __slots__ = (
        "_a",
        "_alpha",
        "_alpha1",
        "_g0",
        "_g1",
        "_g2",
        "_g3",
        "_h",
        "_h2",
        "_h3",
        "_inv_h",
        "_j",
        "_mode",
        "_one",
        "_ready",
        "_v",
        "_x",
        "config",
        "gain",
        "period_s",
    )

    def __init__(self, config: ObserverConfig, period_s: float) -> None:
        if not isinstance(config, ObserverConfig):
            raise ConfigError(f"config must be an ObserverConfig, got {type(config).__name__}")
        period = _positive("period_s", period_s, "s")
        self.config = config
        self.period_s = period
        self._h = period
        self._inv_h = 1.0 / period
        self._h2 = 0.5 * period * period
        self._h3 = period * period * period / 6.0
        self._alpha = 0.0
        self._g0 = self._g1 = self._g2 = self._g3 = 0.0
        limit_hz = 0.25 / period
        gain: tuple[float, ...]
        if config.kind == "abg":
            if not config.bandwidth_hz < limit_hz:
                raise ConfigError(
                    f"bandwidth_hz must be > 0 and < Nyquist/2 = {limit_hz:g} Hz "
                    f"(period {period:g} s), got {config.bandwidth_hz!r}"
                )
            gain = abg_gain(config.bandwidth_hz, period)
            self._mode = 3
        elif config.kind == "kalman":
            f_n = kalman_natural_hz(config.process_snap_std, config.measurement_std_m, period)
            if not KALMAN_MIN_HZ <= f_n < limit_hz:
                raise ConfigError(
                    "process_snap_std with measurement_std_m must give a Kalman natural "
                    f"frequency (q²/(r²·T))^(1/8)/2π in [{KALMAN_MIN_HZ:g}, {limit_hz:g}) Hz "
                    f"(period {period:g} s), got {f_n:.6g} Hz from "
                    f"process_snap_std={config.process_snap_std!r}, "
                    f"measurement_std_m={config.measurement_std_m!r}"
                )
            gain = kalman_gain(config.process_snap_std, config.measurement_std_m, period)
            self._mode = 4
        else:
            nyquist = 0.5 / period
            if not config.velocity_filter_hz < nyquist:
                raise ConfigError(
                    f"velocity_filter_hz must be > 0 and < Nyquist = {nyquist:g} Hz "
                    f"(period {period:g} s), got {config.velocity_filter_hz!r}"
                )
            gain = ()
            self._alpha = 1.0 - math.exp(-2.0 * math.pi * config.velocity_filter_hz * period)
            self._mode = 0
        self._alpha1 = self._alpha
        # the one-period coefficients, restored by elapse(1) exactly (bit-for-bit)
        self._one = (self._h, self._inv_h, self._h2, self._h3, self._alpha)
        self.gain = gain
        """The correction gain L (per state: 1, 1/s, 1/s², 1/s³); empty for ``difference``."""
        if gain:
            self._g0, self._g1, self._g2 = gain[0], gain[1], gain[2]
            if len(gain) > 3:
                self._g3 = gain[3]
        self._x = self._v = self._a = self._j = 0.0
        self._ready = False

    @property
    def j_hat(self) -> float:
        """The jerk estimate (m/s³) of the ``kalman`` model; 0 for the other kinds."""
        return self._j

    def reset(self, x_m: float, v_m_s: float = 0.0, a_m_s2: float = 0.0) -> None:
        """Start from a known state (m, m/s, m/s²); non-finite values count as 0."""
        self._x = x_m if x_m - x_m == 0.0 else 0.0
        self._v = v_m_s if v_m_s - v_m_s == 0.0 else 0.0
        self._a = a_m_s2 if a_m_s2 - a_m_s2 == 0.0 else 0.0
        self._j = 0.0
        self._ready = True

    def elapse(self, periods: int) -> None:
        """The next ``update`` covers ``periods`` periods (deadlines were skipped); 1 restores
        the precomputed one-period coefficients.

        Over n periods: the model predicts over h = n·T (abg, kalman: the transition
        matrix of n·T, the same fixed gain L corrects, as a filter that missed n − 1
        measurements and predicted through them); ``difference`` takes the backward
        difference over n·T (the mean velocity of the gap) through its low pass as n
        samples of it would pass, α_n = 1 − (1 − α)^n. Computed here, off the one-period
        path, only when the time skips.
        """
        if periods == 1:
            self._h, self._inv_h, self._h2, self._h3, self._alpha = self._one
            return
        if not (type(periods) is int and periods > 1):
            raise ValueError(f"periods must be an int >= 1, got {periods!r}")
        h = periods * self.period_s
        self._h = h
        self._inv_h = 1.0 / h
        self._h2 = 0.5 * h * h
        self._h3 = h * h * h / 6.0
        self._alpha = 1.0 - (1.0 - self._alpha1) ** periods

    def update(self, x_meas_m: float, u_accel_m_s2: float = 0.0) -> tuple[float, float, float]:
        """(x̂ m, v̂ m/s, â m/s²) after the measurement ``x_meas_m`` of this period.

        ``u_accel_m_s2`` is the known acceleration that acted over the last period (0 if
        none); the state carries the rest, and ``â`` is their sum.
        """
        if not self._ready:
            if -_GATE < x_meas_m < _GATE:
                self.reset(x_meas_m)
            return (self._x, self._v, self._a)
        mode = self._mode
        h = self._h
        if mode == 0:
            if -_GATE < x_meas_m - self._x < _GATE:
                v_old = self._v
                v = v_old + self._alpha * ((x_meas_m - self._x) * self._inv_h - v_old)
                a = self._a
                a += self._alpha * ((v - v_old) * self._inv_h - a)
                self._x = x_meas_m
                self._v = v
                self._a = a
                return (x_meas_m, v, a)
            self._x += h * self._v
            return (self._x, self._v, self._a)
        u = u_accel_m_s2 if -_GATE < u_accel_m_s2 < _GATE else 0.0
        v = self._v
        a = self._a
        acc = u + a
        if mode == 3:
            x = self._x + h * v + self._h2 * acc
            v += h * acc
            r = x_meas_m - x
            if -_GATE < r < _GATE:
                x += self._g0 * r
                v += self._g1 * r
                a += self._g2 * r
        else:
            j = self._j
            x = self._x + h * v + self._h2 * acc + self._h3 * j
            v += h * acc + self._h2 * j
            a += h * j
            r = x_meas_m - x
            if -_GATE < r < _GATE:
                x += self._g0 * r
                v += self._g1 * r
                a += self._g2 * r
                j += self._g3 * r
            self._j = j
        self._x = x
        self._v = v
        self._a = a
        return (x, v, u + a)
