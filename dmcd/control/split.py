"""The C^N torque split (docs/model.md §2): one total torque u in, two motor torques out.

While the weighted error ``ẽ = max_i |e⁽ⁱ⁾|/w_i`` is above ``eps_th`` both motors get
u/2 (in step: fast); below it they are pulled apart by a preload f(ẽ) that grows to
``eps_bw`` at ẽ = 0 (opposed: the backlash gaps stay closed). ``T_a + T_b = u`` always,
so the split never changes the force on the cart. The total is clipped to
``u_limit_nm = 2·τ_max − eps_bw`` first, so the perturbed torques never saturate and
the sum stays exact.

Forms of f (ẽ ≥ 0, f = 0 for ẽ > eps_th unless ``constant``):

- ``cosine``:   f = (eps_bw/2)·(1 + cos(π·ẽ/eps_th)), smooth (zero slope at both ends);
- ``linear``:   f = eps_bw·(1 − ẽ/eps_th), continuous, the seed's first try;
- ``constant``: f = eps_bw for every ẽ: the permanent opposition the seed compares
  its energy against.

``split`` is on the hot path: floats and ``math`` only, every constant precomputed.
It has no state and no notion of time: after skipped deadlines it splits as ever.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from dmcd.errors import ConfigError

SplitForm = Literal["cosine", "linear", "constant"]
FORMS: tuple[SplitForm, ...] = ("cosine", "linear", "constant")
SplitReference = Literal["target", "trajectory"]
REFERENCES: tuple[str, ...] = ("target", "trajectory")
DERIVATIVE_ORDERS: tuple[int, ...] = (0, 1, 2)
"""Error derivatives the split may look at: position, velocity, acceleration."""

_ZERO: tuple[float, float, float] = (0.0, 0.0, 0.0)
_INF = math.inf


def _real(field: str, value: object) -> float:
    """``value`` as a finite float, or a ConfigError naming ``field``."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{field} must be a finite number, got {value!r}")
    result = float(value)
    if not math.isfinite(result):
        raise ConfigError(f"{field} must be a finite number, got {value!r}")
    return result


@dataclass(frozen=True)
class SplitConfig:
    """How the total torque is shared between motor a and motor b (docs/model.md §2).

    ``derivatives``: which errors enter ẽ (0 position m, 1 velocity m/s, 2 acceleration
    m/s²); ``weights[i]``: the scale w_i of derivative i (always three, indexed by order);
    ``eps_th``: threshold on ẽ (weighted error units); ``eps_bw``: the full preload
    T_a − T_b at ẽ = 0 (N·m); ``reference``: what the caller measures the errors against
    (the move's ``target`` or the moving ``trajectory``), stored and validated here.
    """

    enabled: bool = True
    form: SplitForm = "cosine"
    # position alone by default: at standstill the velocity and acceleration estimates
    # from quantised encoders jitter far above any useful threshold (README)
    derivatives: tuple[int, ...] = (0,)
    weights: tuple[float, ...] = (1.0, 1.0, 1.0)
    eps_th: float = 1e-3
    eps_bw: float = 0.05
    reference: SplitReference = "target"

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ConfigError(f"enabled must be true or false, got {self.enabled!r}")
        if self.form not in FORMS:
            raise ConfigError(f"form must be one of {', '.join(FORMS)}, got {self.form!r}")
        if self.reference not in REFERENCES:
            raise ConfigError(
                f"reference must be one of {', '.join(REFERENCES)}, got {self.reference!r}"
            )
        derivatives = self.derivatives
        if not isinstance(derivatives, tuple | list) or not derivatives:
            raise ConfigError(
                f"derivatives must be a non-empty subset of {{0, 1, 2}}, got {derivatives!r}"
            )
        for order in derivatives:
            if isinstance(order, bool) or not isinstance(order, int) or order not in (0, 1, 2):
                raise ConfigError(
                    f"derivatives must be a non-empty subset of {{0, 1, 2}}, got {derivatives!r}"
                )
        if list(derivatives) != sorted(set(derivatives)):
            raise ConfigError(
                f"derivatives must be unique and sorted (e.g. [0, 1, 2]), got {derivatives!r}"
            )
        object.__setattr__(self, "derivatives", tuple(derivatives))
        weights = self.weights
        if not isinstance(weights, tuple | list) or len(weights) != len(DERIVATIVE_ORDERS):
            raise ConfigError(
                "weights must have 3 entries (position, velocity, acceleration), "
                f"each > 0, got {weights!r}"
            )
        checked = tuple(_real(f"weights[{i}]", w) for i, w in enumerate(weights))
        for i, w in enumerate(checked):
            if not w > 0.0:
                raise ConfigError(f"weights[{i}] must be > 0, got {w!r}")
        object.__setattr__(self, "weights", checked)
        eps_th = _real("eps_th", self.eps_th)
        if not eps_th > 0.0:
            raise ConfigError(f"eps_th must be > 0, got {eps_th!r}")
        object.__setattr__(self, "eps_th", eps_th)
        eps_bw = _real("eps_bw", self.eps_bw)
        if not eps_bw >= 0.0:
            raise ConfigError(f"eps_bw must be ≥ 0 N·m, got {eps_bw!r}")
        object.__setattr__(self, "eps_bw", eps_bw)


class CnSplit:
    """The C^N filter of docs/model.md §2 for motors limited to ±``torque_max_nm`` each (N·m)."""

    __slots__ = (
        "_bw",
        "_constant",
        "_cosine",
        "_half_bw",
        "_pi_over_th",
        "_preload",
        "_th",
        "_tmax",
        "_u_limit",
        "_use0",
        "_use1",
        "_use2",
        "_w0",
        "_w1",
        "_w2",
        "config",
        "torque_max_nm",
    )

    def __init__(self, config: SplitConfig, torque_max_nm: float) -> None:
        if not isinstance(config, SplitConfig):
            raise ConfigError(f"config must be a SplitConfig, got {type(config).__name__}")
        tmax = _real("torque_max_nm", torque_max_nm)
        if not tmax > 0.0:
            raise ConfigError(f"torque_max_nm must be > 0 N·m, got {tmax!r}")
        if not config.eps_bw < 2.0 * tmax:
            raise ConfigError(
                f"eps_bw must be ≥ 0 and < 2·torque_max_nm = {2.0 * tmax!r} N·m, "
                f"got {config.eps_bw!r}"
            )
        self.config = config
        self.torque_max_nm = tmax
        self._tmax = tmax
        self._preload = config.enabled and config.eps_bw > 0.0
        self._bw = config.eps_bw
        self._half_bw = 0.5 * config.eps_bw
        self._th = config.eps_th
        self._pi_over_th = math.pi / config.eps_th
        self._cosine = config.form == "cosine"
        self._constant = config.form == "constant"
        self._use0 = 0 in config.derivatives
        self._use1 = 1 in config.derivatives
        self._use2 = 2 in config.derivatives
        self._w0, self._w1, self._w2 = config.weights
        if self._preload:
            # 2·τ_max − eps_bw, lowered by ulps until (u_limit + eps_bw)/2 ≤ τ_max in floats:
            # rounding is monotone and f ≤ eps_bw, so no motor torque can then exceed τ_max.
            limit = 2.0 * tmax - config.eps_bw
            while (limit + config.eps_bw) * 0.5 > tmax:
                limit = math.nextafter(limit, 0.0)
            self._u_limit = limit
        else:
            self._u_limit = 2.0 * tmax

    @property
    def u_limit_nm(self) -> float:
        """Limit of the total torque u (N·m): 2·τ_max − eps_bw with a preload, else 2·τ_max."""
        return self._u_limit

    def error_measure(self, e_pos: float, e_vel: float, e_acc: float) -> float:
        """ẽ = max over the configured derivatives of |e_i|/w_i; inf if any of them is NaN."""
        e = 0.0
        if self._use0:
            m = abs(e_pos) / self._w0
            if not m <= e:
                e = m if m == m else _INF
        if self._use1:
            m = abs(e_vel) / self._w1
            if not m <= e:
                e = m if m == m else _INF
        if self._use2:
            m = abs(e_acc) / self._w2
            if not m <= e:
                e = m if m == m else _INF
        return e

    def preload(self, e_pos: float, e_vel: float, e_acc: float) -> float:
        """The torque difference f = T_a − T_b (N·m) the split applies for these errors."""
        if not self._preload:
            return 0.0
        if self._constant:
            return self._bw
        e = self.error_measure(e_pos, e_vel, e_acc)
        if not e <= self._th:
            return 0.0
        if self._cosine:
            return self._half_bw * (1.0 + math.cos(self._pi_over_th * e))
        return self._bw * (1.0 - e / self._th)

    def split(
        self, u_nm: float, e_pos: float, e_vel: float, e_acc: float
    ) -> tuple[float, float, float]:
        """(T_a, T_b, f) in N·m for total torque ``u_nm`` and the errors (m, m/s, m/s²).

        u is clipped to ±u_limit_nm first; a NaN or infinite u gives (0, 0, 0); a NaN or
        infinite error counts as large (no preload unless the form is ``constant``).
        """
        u = u_nm
        lim = self._u_limit
        if not -lim <= u <= lim:
            if u - u != 0.0:  # NaN or ±inf
                return _ZERO
            u = lim if u > 0.0 else -lim
        if not self._preload:
            half = 0.5 * u
            return (half, half, 0.0)
        if self._constant:
            f = self._bw
        else:
            # ẽ inlined from error_measure (a call costs as much as the arithmetic)
            e = 0.0
            if self._use0:
                m = abs(e_pos) / self._w0
                if not m <= e:
                    e = m if m == m else _INF
            if self._use1:
                m = abs(e_vel) / self._w1
                if not m <= e:
                    e = m if m == m else _INF
            if self._use2:
                m = abs(e_acc) / self._w2
                if not m <= e:
                    e = m if m == m else _INF
            if not e <= self._th:
                half = 0.5 * u
                return (half, half, 0.0)
            if self._cosine:
                f = self._half_bw * (1.0 + math.cos(self._pi_over_th * e))
            else:
                f = self._bw * (1.0 - e / self._th)
        tau_a = 0.5 * (u + f)
        tau_b = 0.5 * (u - f)
        # Final guard; u_limit is chosen so that it never acts (tests check it).
        tmax = self._tmax
        if not -tmax <= tau_a <= tmax:
            tau_a = tmax if tau_a > 0.0 else -tmax
        if not -tmax <= tau_b <= tmax:
            tau_b = tmax if tau_b > 0.0 else -tmax
        return (tau_a, tau_b, f)
