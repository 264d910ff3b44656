"""The simulated cart: two motors behind backlash, friction, saturation and encoders.

Coordinates are cart units throughout: the cart sits at ``x_m``; motor i's output is at
``y_i = θ_i·d/n`` with the reflected rotor mass m = J·(n/d)². Motor i pushes the cart only
outside its dead zone |g_i| ≤ δ (g_i = y_i − x, δ = backlash/2), through a spring–damper
that pushes and never pulls. Both motor positions are absolute in cart coordinates: the
constructor puts them at ``x0_m`` (gaps centred), so the encoders read x0_m worth of counts.

Integration, per substep h = period/substeps: linearly implicit backward Euler on the
whole system, solved by elimination (the cart is the hub of a star with two motors). Each
motor is in one of five modes — free, in contact on the + or − side, or "touching" (its new
gap lands exactly on ±δ, the force in between, for the damper's jump at first touch). Modes
are guessed from the predicted gaps, checked against the solution and flipped until they
agree. Backward Euler on the convex contact potential plus damping and Karnopp friction
never gains energy (see tests/test_plant.py), and the stick phase holds v = 0 exactly.
"""

from __future__ import annotations

import math
import random
from typing import Any

from dmcd.plant.params import CartParams

MAX_MODE_ITERATIONS = 8
"""Mode guesses tried per substep before the last solution is kept (and counted)."""

_INF = math.inf


class Cart:
    """State and integrator of the cart and its two motors; plain floats, no I/O, no clock.

    The state attributes may be assigned directly to set up a scenario (tests do):
    ``x_m, v_m_s`` (cart), ``y_a_m, y_b_m, w_a_m_s, w_b_m_s`` (motors, cart units), ``time_s``.
    ``unconverged_substeps`` counts substeps whose contact modes did not settle.
    """

    __slots__ = (
        "_consts", "_cpm", "_dl", "_fa", "_fb", "_na", "_nb", "_rng", "_scale_res",
        "params", "time_s", "unconverged_substeps",
        "v_m_s", "w_a_m_s", "w_b_m_s", "x_m", "y_a_m", "y_b_m",
    )  # fmt: skip

    def __init__(self, params: CartParams, x0_m: float = 0.0) -> None:
        """A cart at rest at ``x0_m`` (m) with both motors centred in their gaps (g = 0)."""
        if not isinstance(params, CartParams):
            raise TypeError(f"params must be a CartParams, got {type(params).__name__}")
        x0 = float(x0_m)
        if not math.isfinite(x0):
            raise ValueError(f"x0_m must be finite, got {x0_m!r}")
        self.params = params
        self.x_m = x0
        self.v_m_s = 0.0
        self.y_a_m = x0
        self.y_b_m = x0
        self.w_a_m_s = 0.0
        self.w_b_m_s = 0.0
        self.time_s = 0.0
        self.unconverged_substeps = 0
        self._dl = params.half_backlash_m
        self._consts: tuple[Any, ...] | None = None  # a step's constants (``_constants``)
        self._fa = 0.0
        self._fb = 0.0
        self._cpm = 1.0 / params.metres_per_count
        self._scale_res = params.linear_scale_resolution_m
        self._rng = random.Random(params.seed)
        self._na = 0.0
        self._nb = 0.0
        self._draw_noise()

    def _draw_noise(self) -> None:
        """Latch fresh encoder noise (counts), so reads between steps agree with each other."""
        std = self.params.noise_std_counts
        if std > 0.0:
            self._na = self._rng.gauss(0.0, std)
            self._nb = self._rng.gauss(0.0, std)

    def step(self, tau_a_nm: float, tau_b_nm: float, period_s: float) -> None:
        """Advance ``period_s`` (s) with motor torques (N·m) held, each saturated to ±τ_max."""
        p = self.params
        tm = p.torque_max_nm
        # Chained comparisons reject NaN (which would otherwise slip through a clamp).
        if not -tm <= tau_a_nm <= tm:
            if tau_a_nm != tau_a_nm:
                raise ValueError(f"tau_a_nm must be a number, got {tau_a_nm!r}")
            tau_a_nm = tm if tau_a_nm > 0.0 else -tm
        if not -tm <= tau_b_nm <= tm:
            if tau_b_nm != tau_b_nm:
                raise ValueError(f"tau_b_nm must be a number, got {tau_b_nm!r}")
            tau_b_nm = tm if tau_b_nm > 0.0 else -tm
        if not 0.0 < period_s < _INF:
            raise ValueError(f"period_s must be > 0 s and finite, got {period_s!r}")

        k_ = self._consts
        if k_ is None or k_[0] != period_s or k_[1] is not p:
            k_ = self._consts = _constants(p, period_s)
        (_, _, n_sub, h, nd, m, k, c, fc, dfs, inv_vs, mm, big_d, r_free, s_free, r_con,
         s_con, beta_con, h_con, h_touch, inv_h, c_h, hm, a_base, hf_rest) = k_  # fmt: skip
        dl = self._dl
        ndl = -dl
        exp = math.exp
        pa = tau_a_nm * nd  # motor drive forces at the cart (N)
        pb = tau_b_nm * nd
        spa = s_free * pa  # the free motors' drive term, the same every substep
        spb = s_free * pb

        x = self.x_m
        v = self.v_m_s
        ya = self.y_a_m
        yb = self.y_b_m
        wa = self.w_a_m_s
        wb = self.w_b_m_s
        fa = fb = 0.0
        unconverged = 0
        # The float operations are those of the reference form (tests/plant_reference.py)
        # in the same order; only the mode tests are inlined and ordered by frequency
        # (contact ±1, then free, then touching), g − (±1)·δ written g ∓ δ (exact).
        for _ in range(n_sub):
            ga = ya - x
            gb = yb - x
            gp = ga + h * (wa - v)
            sa = 1 if gp > dl else (-1 if gp < ndl else 0)
            gp = gb + h * (wb - v)
            sb = 1 if gp > dl else (-1 if gp < ndl else 0)
            # Coulomb + Stribeck magnitude at the old velocity, times h/M.
            hf = hm * (fc + dfs * exp(-((v * inv_vs) ** 2))) if v != 0.0 else hf_rest
            tries = MAX_MODE_ITERATIONS
            while True:
                # Motor a: w_a' = al_a + be_a·v', F_a' = gg_a − hh_a·v'.
                if sa == 1:
                    kk = k * (ga - dl)
                    al_a = r_con * wa + s_con * (pa - kk)
                    be_a = beta_con
                    gg_a = kk + big_d * al_a
                    hh_a = h_con
                elif sa == -1:
                    kk = k * (ga + dl)
                    al_a = r_con * wa + s_con * (pa - kk)
                    be_a = beta_con
                    gg_a = kk + big_d * al_a
                    hh_a = h_con
                elif sa == 0:
                    al_a = r_free * wa + spa
                    be_a = gg_a = hh_a = 0.0
                else:  # touching at g' = ±δ
                    al_a = ((dl if sa > 0 else ndl) - ga) * inv_h
                    be_a = 1.0
                    gg_a = pa - (mm * al_a - m * wa) * inv_h
                    hh_a = h_touch
                if sb == 1:
                    kk = k * (gb - dl)
                    al_b = r_con * wb + s_con * (pb - kk)
                    be_b = beta_con
                    gg_b = kk + big_d * al_b
                    hh_b = h_con
                elif sb == -1:
                    kk = k * (gb + dl)
                    al_b = r_con * wb + s_con * (pb - kk)
                    be_b = beta_con
                    gg_b = kk + big_d * al_b
                    hh_b = h_con
                elif sb == 0:
                    al_b = r_free * wb + spb
                    be_b = gg_b = hh_b = 0.0
                else:
                    al_b = ((dl if sb > 0 else ndl) - gb) * inv_h
                    be_b = 1.0
                    gg_b = pb - (mm * al_b - m * wb) * inv_h
                    hh_b = h_touch
                # Cart, scaled by 1/M: A·v' = B ∓ h·F_mag/M, with Karnopp stick.
                bb = v + hm * (gg_a + gg_b)
                if -hf <= bb <= hf:
                    vn = 0.0
                else:
                    aa = a_base + hm * (hh_a + hh_b)
                    vn = (bb - hf) / aa if bb > 0.0 else (bb + hf) / aa
                wan = al_a + be_a * vn
                wbn = al_b + be_b * vn
                fa = gg_a - hh_a * vn
                fb = gg_b - hh_b * vn
                # The mode each solution asks for (itself when consistent): modes 0 free,
                # ±1 in contact on the ± side, ±2 touching (new gap exactly ±δ).
                if sa == 1:
                    if fa < 0.0:
                        na = 0
                    elif ga + h * (wan - vn) < dl:  # the damper's jump holds it at δ
                        na = 2 if ga < dl else 0
                    else:
                        na = 1
                elif sa == -1:
                    if fa > 0.0:
                        na = 0
                    elif ga + h * (wan - vn) > ndl:
                        na = -2 if ga > ndl else 0
                    else:
                        na = -1
                elif sa == 0:  # wrong if the new gap is beyond δ and the spring–damper pushes
                    dw = wan - vn
                    gn = ga + h * dw
                    if gn > dl:
                        na = 1 if k * (gn - dl) + c * dw > 0.0 else 0
                    elif gn < ndl:
                        na = -1 if k * (gn + dl) + c * dw < 0.0 else 0
                    else:
                        na = 0
                elif sa == 2:
                    na = 0 if fa < 0.0 else (1 if fa > c_h * (dl - ga) else 2)
                else:
                    na = 0 if fa > 0.0 else (-1 if fa < c_h * (ndl - ga) else -2)
                if sb == 1:
                    if fb < 0.0:
                        nb = 0
                    elif gb + h * (wbn - vn) < dl:
                        nb = 2 if gb < dl else 0
                    else:
                        nb = 1
                elif sb == -1:
                    if fb > 0.0:
                        nb = 0
                    elif gb + h * (wbn - vn) > ndl:
                        nb = -2 if gb > ndl else 0
                    else:
                        nb = -1
                elif sb == 0:
                    dw = wbn - vn
                    gn = gb + h * dw
                    if gn > dl:
                        nb = 1 if k * (gn - dl) + c * dw > 0.0 else 0
                    elif gn < ndl:
                        nb = -1 if k * (gn + dl) + c * dw < 0.0 else 0
                    else:
                        nb = 0
                elif sb == 2:
                    nb = 0 if fb < 0.0 else (1 if fb > c_h * (dl - gb) else 2)
                else:
                    nb = 0 if fb > 0.0 else (-1 if fb < c_h * (ndl - gb) else -2)
                if na == sa and nb == sb:
                    break
                tries -= 1
                if not tries:  # the last solution is kept
                    unconverged += 1
                    break
                sa = na
                sb = nb
            x += h * vn
            v = vn
            ya += h * wan
            yb += h * wbn
            wa = wan
            wb = wbn

        self.x_m = x
        self.v_m_s = v
        self.y_a_m = ya
        self.y_b_m = yb
        self.w_a_m_s = wa
        self.w_b_m_s = wb
        self._fa = fa
        self._fb = fb
        self.time_s += period_s
        if unconverged:
            self.unconverged_substeps += unconverged
        if self.params.noise_std_counts > 0.0:
            self._draw_noise()

    def state(self) -> tuple[float, ...]:
        """Everything a step reads or writes of the plant (not the time): if one step with
        some torques leaves it unchanged, so does every further step with them."""
        return (self.x_m, self.v_m_s, self.y_a_m, self.y_b_m, self.w_a_m_s, self.w_b_m_s,
                self._fa, self._fb, self.unconverged_substeps)  # fmt: skip

    def gaps_m(self) -> tuple[float, float]:
        """Gaps g_a, g_b = y_i − x (m); each motor drives the cart only when |g| > δ."""
        return (self.y_a_m - self.x_m, self.y_b_m - self.x_m)

    def contact_forces_n(self) -> tuple[float, float]:
        """Forces F_a, F_b (N) the motors put on the cart in the last substep (+ = forward)."""
        return (self._fa, self._fb)

    def encoder_counts(self) -> tuple[int, int]:
        """Motor encoders (quadrature counts): floor(y_i/metres_per_count + noise), 0 at y = 0.

        The noise is drawn once per step (and at construction), so repeated reads agree.
        """
        cpm = self._cpm
        return (
            math.floor(self.y_a_m * cpm + self._na),
            math.floor(self.y_b_m * cpm + self._nb),
        )

    def linear_scale_m(self) -> float | None:
        """Cart position floored to the linear scale's resolution (m), or None without one."""
        res = self._scale_res
        if res <= 0.0:
            return None
        return math.floor(self.x_m / res) * res

    def energy_j(self) -> float:
        """Kinetic energy of cart and both reflected rotors plus the contact springs' (J)."""
        p = self.params
        m = p.reflected_mass_kg
        dl = self._dl
        pen_a = max(abs(self.y_a_m - self.x_m) - dl, 0.0)
        pen_b = max(abs(self.y_b_m - self.x_m) - dl, 0.0)
        return 0.5 * (
            p.mass_kg * self.v_m_s**2
            + m * (self.w_a_m_s**2 + self.w_b_m_s**2)
            + p.contact_stiffness_n_per_m * (pen_a * pen_a + pen_b * pen_b)
        )


def _constants(p: CartParams, period_s: float) -> tuple[Any, ...]:
    """What a step of ``period_s`` needs of ``p`` that its torques do not change (the
    elimination's per-h constants; ``mm`` carries the implicit motor viscous term):
    computed once per period and parameters, by the same float operations."""
    n_sub = p.substeps
    h = period_s / n_sub
    nd = p.gear_ratio / p.pinion_radius_m
    m = p.rotor_inertia_kgm2 * nd * nd
    k = p.contact_stiffness_n_per_m
    c = p.contact_damping_ns_per_m
    fc = p.coulomb_n
    dfs = p.static_n - fc
    mm = m + h * p.motor_viscous_nms_per_rad * nd * nd
    big_d = k * h + c
    mmd = mm + h * big_d
    beta_con = h * big_d / mmd
    inv_h = 1.0 / h
    hm = h / p.mass_kg  # cart equation scaled by 1/M so a free cart keeps v exactly
    return (
        period_s, p, n_sub, h, nd, m, k, c, fc, dfs, 1.0 / p.stribeck_velocity_m_s, mm,
        big_d,
        m / mm, h / mm,  # free:    w' = r·w + s·P
        m / mmd, h / mmd, beta_con, big_d * (1.0 - beta_con),  # contact: w' = r·w + s·(P−K) + β·v'
        mm / h,  # touching: F' = G − (mm/h)·v'
        inv_h, c * inv_h, hm, 1.0 + hm * p.viscous_ns_per_m,
        hm * (fc + dfs),  # the friction magnitude at rest, times h/M
    )  # fmt: skip
