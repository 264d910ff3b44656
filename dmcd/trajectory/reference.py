"""Reference-function mode of the planner (docs/model.md §3): a position, velocity or acceleration
reference given as a function of time, sampled into (x, v, a, j) in closed form.

The function is the named signal; the other components are its exact derivatives and
primitives. Primitives start from explicit constants: ``start_position`` (x at t = 0) for
velocity and acceleration signals, plus ``start_velocity`` (v at t = 0) for acceleration
signals. Units are SI: t in s, x in m, v in m/s, a in m/s^2, j in m/s^3.

Everything is precomputed at construction; :meth:`Reference.sample` runs every control
cycle and uses plain floats and :mod:`math` only: Horner evaluation of one polynomial piece
(found by bisection, O(log n)) or two trigonometric calls for a sine.

Functions and parameters (see :data:`PARAMETERS`; a default of ``None`` means required):

* ``constant`` {value}: value.
* ``ramp`` {slope, offset = 0}: offset + slope*t.
* ``sine`` {amplitude, frequency (Hz, >= 0), phase (rad) = 0, offset = 0}:
  offset + amplitude*sin(2*pi*frequency*t + phase).
* ``table`` {times (s), values}: a quintic interpolating spline (C4 inside the table) with
  zero first and second derivatives at both end knots, so that holding the first value
  before ``times[0]`` and the last value after ``times[-1]`` keeps the signal C2 everywhere;
  x, v and a are therefore continuous for every signal (j too, except for a position table
  at its two end knots). Two points give the minimum-jerk rest-to-rest quintic.
"""

from __future__ import annotations

import math
import numbers
from abc import ABC, abstractmethod
from bisect import bisect_right
from collections.abc import Iterable, Mapping, Sequence
from collections.abc import Set as AbstractSet

from dmcd.errors import PlanningError

State = tuple[float, float, float, float]
"""(position m, velocity m/s, acceleration m/s^2, jerk m/s^3)."""

SIGNALS = ("position", "velocity", "acceleration")
FUNCTIONS = ("constant", "ramp", "sine", "table")

PARAMETERS: Mapping[str, Mapping[str, float | None]] = {
    "constant": {"value": None},
    "ramp": {"slope": None, "offset": 0.0},
    "sine": {"amplitude": None, "frequency": None, "phase": 0.0, "offset": 0.0},
    "table": {"times": None, "values": None},
}
"""Parameter names of each function with their defaults; ``None`` marks a required one."""

_DEGREE = 7
"""Highest degree of a position polynomial piece (quintic table integrated twice)."""

# (u - sin u) / u^3 = sum_k (-1)^k u^(2k) / (2k+3)!, enough terms for |u| < 1 to ~1e-17.
_C3 = tuple((-1.0) ** k / math.factorial(2 * k + 3) for k in range(9))


class Reference(ABC):
    """A reference of one signal sampled at time t (s) into (x, v, a, j), SI units."""

    __slots__ = ("function", "signal")

    def __init__(self, signal: str, function: str) -> None:
        self.signal = signal
        self.function = function

    @abstractmethod
    def sample(self, t: float) -> State:
        """(x m, v m/s, a m/s^2, j m/s^3) at time ``t`` (s, finite); each the next's primitive."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(signal={self.signal!r}, function={self.function!r})"


class PolynomialReference(Reference):
    """Piecewise polynomial position, degree <= 7, pieces split at ``breaks`` (s).

    Piece ``k`` covers ``breaks[k-1] <= t < breaks[k]`` and is expanded around its own
    origin; each piece stores x, v, a and j coefficients so sampling is four Horner loops.
    """

    __slots__ = ("_breaks", "_pieces")

    def __init__(
        self,
        signal: str,
        function: str,
        breaks: Sequence[float],
        pieces: Sequence[tuple[float, ...]],
    ) -> None:
        super().__init__(signal, function)
        if len(pieces) != len(breaks) + 1:
            raise ValueError("need exactly one more piece than breaks")
        self._breaks = tuple(breaks)
        self._pieces = tuple(pieces)

    def sample(self, t: float) -> State:
        """(x, v, a, j) at ``t`` (s): bisect for the piece, then Horner in t - origin."""
        (
            o, x0, x1, x2, x3, x4, x5, x6, x7,
            v0, v1, v2, v3, v4, v5, v6,
            a0, a1, a2, a3, a4, a5,
            j0, j1, j2, j3, j4,
        ) = self._pieces[bisect_right(self._breaks, t)]  # fmt: skip
        d = t - o
        return (
            x0 + d * (x1 + d * (x2 + d * (x3 + d * (x4 + d * (x5 + d * (x6 + d * x7)))))),
            v0 + d * (v1 + d * (v2 + d * (v3 + d * (v4 + d * (v5 + d * v6))))),
            a0 + d * (a1 + d * (a2 + d * (a3 + d * (a4 + d * a5)))),
            j0 + d * (j1 + d * (j2 + d * (j3 + d * j4))),
        )


class SineReference(Reference):
    """offset + amplitude*sin(w*t + phase) as position, velocity or acceleration, w > 0 rad/s.

    Primitives use the half angle h = w*t/2 and t-scaled forms such as (1 - cos u)/u^2, so
    they stay accurate (and finite) for frequencies down to the smallest positive float.
    """

    __slots__ = (
        "_a",
        "_aw",
        "_aw2",
        "_aw3",
        "_cos_phi",
        "_half_w",
        "_offset",
        "_order",
        "_sin_phi",
        "_v0",
        "_x0",
    )

    def __init__(
        self,
        signal: str,
        amplitude: float,
        omega: float,
        phase: float,
        offset: float,
        start_position: float,
        start_velocity: float,
    ) -> None:
        super().__init__(signal, "sine")
        self._order = SIGNALS.index(signal)
        self._a = amplitude
        self._aw = amplitude * omega
        self._aw2 = self._aw * omega
        self._aw3 = self._aw2 * omega
        self._half_w = 0.5 * omega
        self._cos_phi = math.cos(phase)
        self._sin_phi = math.sin(phase)
        self._offset = offset
        self._x0 = start_position
        self._v0 = start_velocity

    def sample(self, t: float) -> State:
        """(x, v, a, j) at ``t`` (s) from sin/cos of the half angle, primitives in closed form."""
        h = self._half_w * t
        sh = math.sin(h)
        ch = math.cos(h)
        cp = self._cos_phi
        sp = self._sin_phi
        sin_u = 2.0 * sh * ch
        cos_u = 1.0 - 2.0 * sh * sh
        s = sin_u * cp + cos_u * sp  # sin(w t + phase)
        c = cos_u * cp - sin_u * sp  # cos(w t + phase)
        order = self._order
        if order == 0:
            return (self._offset + self._a * s, self._aw * c, -self._aw2 * s, -self._aw3 * c)
        r = sh / h if h != 0.0 else 1.0  # sin(h)/h
        u = 2.0 * h  # w t
        c2 = 0.5 * r * r  # (1 - cos u)/u^2
        i1 = t * (cp * u * c2 + sp * r * ch)  # integral of sin(w s + phase), s from 0 to t
        offset = self._offset
        if order == 1:
            return (
                self._x0 + t * offset + self._a * i1,
                offset + self._a * s,
                self._aw * c,
                -self._aw2 * s,
            )
        if -1.0 < u < 1.0:
            w = u * u
            k0, k1, k2, k3, k4, k5, k6, k7, k8 = _C3
            c3 = k0 + w * (k1 + w * (k2 + w * (k3 + w * (k4 + w * (k5 + w * (k6 + w * (
                k7 + w * k8)))))))  # fmt: skip
        else:
            c3 = (u - sin_u) / (u * u * u)  # (u - sin u)/u^3
        i2 = t * t * (cp * u * c3 + sp * c2)  # double integral of sin(w s + phase)
        v0 = self._v0
        return (
            self._x0 + t * (v0 + 0.5 * t * offset) + self._a * i2,
            v0 + t * offset + self._a * i1,
            offset + self._a * s,
            self._aw * c,
        )


def make_reference(
    signal: str,
    function: str,
    params: Mapping[str, object],
    start_position: float = 0.0,
    start_velocity: float = 0.0,
) -> Reference:
    """Build a validated reference; raises PlanningError naming the offending field.

    ``start_position`` (m) is x(0) for velocity and acceleration signals, ``start_velocity``
    (m/s) is v(0) for acceleration signals; a constant that the signal fixes is ignored.
    """
    if not isinstance(signal, str) or signal not in SIGNALS:
        raise PlanningError(f"signal must be one of {', '.join(SIGNALS)}, got {signal!r}")
    if not isinstance(function, str) or function not in FUNCTIONS:
        raise PlanningError(f"function must be one of {', '.join(FUNCTIONS)}, got {function!r}")
    x0 = _real("start_position", start_position)
    v0 = _real("start_velocity", start_velocity)
    given = _check_names(function, params)
    if function == "table":
        times, values = _table(given["times"], given["values"])
        try:
            coefs = _quintic_spline(times, values)
        except (ZeroDivisionError, OverflowError):
            raise PlanningError(
                "table.values / table.times spacing too large: the spline must stay finite"
            ) from None
        origins = [times[0], *times]
        signal_polys = [[values[0]], *coefs, [values[-1]]]
        return _polynomial(signal, function, times, origins, signal_polys, x0, v0)
    rules = {"frequency": "finite and >= 0"}
    num = {
        name: _real(f"{function}.{name}", value, rules.get(name, "a finite real number"))
        for name, value in given.items()
    }
    if function == "constant":
        return _polynomial(signal, function, (), [0.0], [[num["value"]]], x0, v0)
    if function == "ramp":
        return _polynomial(signal, function, (), [0.0], [[num["offset"], num["slope"]]], x0, v0)
    freq = num["frequency"]
    if not freq >= 0.0:
        raise PlanningError(f"sine.frequency must be finite and >= 0, got {freq!r}")
    amp, phase, offset = num["amplitude"], num["phase"], num["offset"]
    if freq == 0.0:
        value = offset + amp * math.sin(phase)
        return _polynomial(signal, function, (), [0.0], [[value]], x0, v0)
    omega = 2.0 * math.pi * freq
    if not math.isfinite(amp * omega * omega * omega):
        raise PlanningError(
            "sine.frequency must keep amplitude*(2*pi*frequency)**3 finite, "
            f"got frequency={freq!r} with amplitude={amp!r}"
        )
    return SineReference(signal, amp, omega, phase, offset, x0, v0)


def _real(name: str, value: object, rule: str = "a finite real number") -> float:
    """``value`` as a finite float, or a PlanningError naming ``name`` and the ``rule``."""
    if isinstance(value, numbers.Real) and not isinstance(value, bool):
        try:
            out = float(value)
        except (OverflowError, ValueError):
            out = math.inf
        if math.isfinite(out):
            return out
    raise PlanningError(f"{name} must be {rule}, got {value!r}")


def _check_names(function: str, params: Mapping[str, object]) -> dict[str, object]:
    """The parameters of ``function`` with defaults filled in; rejects unknown or missing ones."""
    if not isinstance(params, Mapping):
        raise PlanningError(f"{function} parameters must be a mapping, got {params!r}")
    spec = PARAMETERS[function]
    allowed = ", ".join(spec)
    for name in params:
        if name not in spec:
            raise PlanningError(
                f"{function}.{name} is not a parameter of {function}; allowed: {allowed}"
            )
    out: dict[str, object] = {}
    for name, default in spec.items():
        if name in params:
            out[name] = params[name]
        elif default is None:
            raise PlanningError(f"{function}.{name} is required (parameters: {allowed})")
        else:
            out[name] = default
    return out


def _real_list(name: str, value: object) -> list[float]:
    """``value`` as a list of finite floats, or a PlanningError naming ``name`` or an element."""
    if isinstance(value, (str, bytes, bytearray, Mapping, AbstractSet)) or not isinstance(
        value, Iterable
    ):
        raise PlanningError(f"{name} must be a list of finite real numbers, got {value!r}")
    return [_real(f"{name}[{i}]", item) for i, item in enumerate(value)]


def _table(times_in: object, values_in: object) -> tuple[list[float], list[float]]:
    """Validated table points: >= 2 strictly increasing finite times, as many finite values."""
    times = _real_list("table.times", times_in)
    values = _real_list("table.values", values_in)
    if len(times) < 2:
        raise PlanningError(f"table.times must have at least 2 points, got {len(times)}")
    if len(values) != len(times):
        raise PlanningError(
            f"table.values must have as many points as table.times ({len(times)}), "
            f"got {len(values)}"
        )
    for i in range(1, len(times)):
        if not times[i] > times[i - 1]:
            raise PlanningError(
                "table.times must be strictly increasing, got "
                f"times[{i}]={times[i]!r} <= times[{i - 1}]={times[i - 1]!r}"
            )
    return times, values


def _quintic_hessian() -> tuple[tuple[float, ...], ...]:
    """Energy int (s''')^2 of one quintic Hermite piece in scaled end data, times h^5.

    Scaled data w = (y0, h*m0, h^2*M0, y1, h*m1, h^2*M1) (value, slope, curvature at both
    ends); the energy of a piece of length h is w^T Q w / h^5 with this constant Q.
    """
    # A = c3 h^3, B = c4 h^4, C = c5 h^5 from D, E, F (the end mismatches of the Taylor
    # quadratic), then s'''(u h) = (6A + 24B u + 60C u^2) / h^3 and its square integrated.
    d = (-1.0, -1.0, -0.5, 1.0, 0.0, 0.0)
    e = (0.0, -1.0, -1.0, 0.0, 1.0, 0.0)
    f = (0.0, 0.0, -1.0, 0.0, 0.0, 1.0)
    mix = ((10.0, -4.0, 0.5), (-15.0, 7.0, -1.0), (6.0, -3.0, 0.5))
    gram = ((36.0, 72.0, 120.0), (72.0, 192.0, 360.0), (120.0, 360.0, 720.0))
    rows = [[m[0] * d[k] + m[1] * e[k] + m[2] * f[k] for k in range(6)] for m in mix]
    return tuple(
        tuple(
            sum(rows[r][a] * gram[r][s] * rows[s][b] for r in range(3) for s in range(3))
            for b in range(6)
        )
        for a in range(6)
    )


_Q = _quintic_hessian()

Block = tuple[float, float, float, float]
"""A 2x2 matrix, row-major."""


def _mul(p: Block, q: Block) -> Block:
    return (
        p[0] * q[0] + p[1] * q[2],
        p[0] * q[1] + p[1] * q[3],
        p[2] * q[0] + p[3] * q[2],
        p[2] * q[1] + p[3] * q[3],
    )


def _inv(p: Block) -> Block:
    det = p[0] * p[3] - p[1] * p[2]
    return (p[3] / det, -p[1] / det, -p[2] / det, p[0] / det)


def _apply(p: Block, x: tuple[float, float]) -> tuple[float, float]:
    return (p[0] * x[0] + p[1] * x[1], p[2] * x[0] + p[3] * x[1])


def _quintic_spline(times: Sequence[float], values: Sequence[float]) -> list[list[float]]:
    """Coefficients (in t - times[i]) of the C4 quintic spline with s' = s'' = 0 at both ends.

    Minimises int (s''')^2: the slopes and curvatures at interior knots solve a symmetric
    positive definite block-tridiagonal system (2x2 blocks), eliminated in O(n).
    """
    n = len(times) - 1
    hs = [times[i + 1] - times[i] for i in range(n)]
    slope = [0.0] * (n + 1)
    curv = [0.0] * (n + 1)
    unknowns = n - 1
    if unknowns > 0:
        diag = [[0.0, 0.0, 0.0, 0.0] for _ in range(unknowns)]
        upper = [[0.0, 0.0, 0.0, 0.0] for _ in range(unknowns)]
        rhs = [[0.0, 0.0] for _ in range(unknowns)]
        for i, h in enumerate(hs):
            scale = (1.0, h, h * h, 1.0, h, h * h)
            inv_h5 = 1.0 / (h * h * h * h * h)
            q = [[_Q[a][b] * scale[a] * scale[b] * inv_h5 for b in range(6)] for a in range(6)]
            dy = values[i + 1] - values[i]  # the energy sees y only through y1 - y0
            for knot, local in ((i, 1), (i + 1, 4)):
                if 1 <= knot <= unknowns:
                    blk = diag[knot - 1]
                    blk[0] += q[local][local]
                    blk[1] += q[local][local + 1]
                    blk[2] += q[local + 1][local]
                    blk[3] += q[local + 1][local + 1]
                    rhs[knot - 1][0] -= q[local][3] * dy
                    rhs[knot - 1][1] -= q[local + 1][3] * dy
            if i >= 1 and i + 1 <= unknowns:
                upper[i - 1] = [q[1][4], q[1][5], q[2][4], q[2][5]]
        # Block Thomas (block LDL^T): forward elimination, then back substitution.
        piv: list[Block] = []
        red: list[tuple[float, float]] = []
        for k in range(unknowns):
            dk: Block = (diag[k][0], diag[k][1], diag[k][2], diag[k][3])
            bk = (rhs[k][0], rhs[k][1])
            if k > 0:
                u = upper[k - 1]
                lower: Block = (u[0], u[2], u[1], u[3])  # transpose of the upper block
                x = _mul(lower, _inv(piv[k - 1]))
                xu = _mul(x, (u[0], u[1], u[2], u[3]))
                dk = (dk[0] - xu[0], dk[1] - xu[1], dk[2] - xu[2], dk[3] - xu[3])
                xb = _apply(x, red[k - 1])
                bk = (bk[0] - xb[0], bk[1] - xb[1])
            piv.append(dk)
            red.append(bk)
        z: tuple[float, float] = _apply(_inv(piv[-1]), red[-1])
        slope[unknowns], curv[unknowns] = z
        for k in range(unknowns - 2, -1, -1):
            u = upper[k]
            uz = _apply((u[0], u[1], u[2], u[3]), z)
            z = _apply(_inv(piv[k]), (red[k][0] - uz[0], red[k][1] - uz[1]))
            slope[k + 1], curv[k + 1] = z
    coefs: list[list[float]] = []
    for i, h in enumerate(hs):
        y0, m0, c0 = values[i], slope[i], curv[i]
        d = values[i + 1] - y0 - h * (m0 + 0.5 * h * c0)
        e = h * (slope[i + 1] - m0 - h * c0)
        f = h * h * (curv[i + 1] - c0)
        h3 = h * h * h
        coefs.append(
            [
                y0,
                m0,
                0.5 * c0,
                (10.0 * d - 4.0 * e + 0.5 * f) / h3,
                (-15.0 * d + 7.0 * e - f) / (h3 * h),
                (6.0 * d - 3.0 * e + 0.5 * f) / (h3 * h * h),
            ]
        )
    return coefs


def _horner(coefs: Sequence[float], d: float) -> float:
    out = 0.0
    for c in reversed(coefs):
        out = out * d + c
    return out


def _integrate(
    breaks: Sequence[float],
    origins: Sequence[float],
    polys: Sequence[Sequence[float]],
    value_at_zero: float,
) -> list[list[float]]:
    """Continuous piecewise primitive of ``polys`` (each in t - origin) equal to it at t = 0."""
    out: list[list[float]] = []
    const = 0.0
    for k, poly in enumerate(polys):
        prim = [0.0, *(c / (i + 1) for i, c in enumerate(poly))]
        if k > 0:  # continuity at breaks[k-1] with the previous piece
            b = breaks[k - 1]
            const = _horner(out[-1], b - origins[k - 1]) - _horner(prim, b - origins[k])
        prim[0] = const
        out.append(prim)
    k0 = bisect_right(breaks, 0.0)
    shift = value_at_zero - _horner(out[k0], 0.0 - origins[k0])
    for prim in out:
        prim[0] += shift
    return out


def _derivative(poly: Sequence[float]) -> list[float]:
    return [i * c for i, c in enumerate(poly) if i > 0]


def _polynomial(
    signal: str,
    function: str,
    breaks: Sequence[float],
    origins: Sequence[float],
    signal_polys: Sequence[Sequence[float]],
    start_position: float,
    start_velocity: float,
) -> PolynomialReference:
    """Integrate the signal pieces into position pieces and store x, v, a, j coefficients."""
    if signal == "position":
        position = [list(p) for p in signal_polys]
    elif signal == "velocity":
        position = _integrate(breaks, origins, signal_polys, start_position)
    else:
        velocity = _integrate(breaks, origins, signal_polys, start_velocity)
        position = _integrate(breaks, origins, velocity, start_position)
    pieces: list[tuple[float, ...]] = []
    for origin, x in zip(origins, position, strict=True):
        x = x + [0.0] * (_DEGREE + 1 - len(x))
        v = _derivative(x)
        a = _derivative(v)
        j = _derivative(a)
        piece = (origin, *x, *v, *a, *j)
        if not all(math.isfinite(c) for c in piece):
            fields = "table.values / table.times spacing" if function == "table" else function
            raise PlanningError(
                f"{fields} too large: the {signal} reference's polynomial coefficients "
                "must stay finite"
            )
        pieces.append(piece)
    return PolynomialReference(signal, function, breaks, pieces)
