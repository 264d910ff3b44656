"""The simulated cart's step in its first, plain form: the reference the optimised
``dmcd.plant.cart.Cart.step`` must match bit for bit (tests/test_plant.py)."""

from __future__ import annotations

import math
from collections import Counter
from typing import Any

from dmcd.plant.cart import MAX_MODE_ITERATIONS

_INF = math.inf


def reference_step(
    self: Any,
    tau_a_nm: float,
    tau_b_nm: float,
    period_s: float,
    modes: Counter[tuple[int, int]] | None = None,
) -> None:
    """``Cart.step`` as first written (``_next_mode`` a function), on ``self``, a Cart;
    ``modes`` counts each (mode, next mode) met."""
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

    n_sub = p.substeps
    h = period_s / n_sub
    nd = p.gear_ratio / p.pinion_radius_m
    pa = tau_a_nm * nd  # motor drive forces at the cart (N)
    pb = tau_b_nm * nd
    m = p.rotor_inertia_kgm2 * nd * nd
    big_m = p.mass_kg
    k = p.contact_stiffness_n_per_m
    c = p.contact_damping_ns_per_m
    dl = self._dl
    fc = p.coulomb_n
    dfs = p.static_n - fc
    inv_vs = 1.0 / p.stribeck_velocity_m_s
    # Per-h constants of the elimination. mm carries the implicit motor viscous term.
    mm = m + h * p.motor_viscous_nms_per_rad * nd * nd
    big_d = k * h + c
    mmd = mm + h * big_d
    r_free, s_free = m / mm, h / mm  # free:    w' = r·w + s·P
    r_con, s_con = m / mmd, h / mmd  # contact: w' = r·w + s·(P − K) + β·v'
    beta_con = h * big_d / mmd
    h_con = big_d * (1.0 - beta_con)
    h_touch = mm / h  # touching: F' = G − (mm/h)·v'
    inv_h = 1.0 / h
    c_h = c * inv_h
    hm = h / big_m  # cart equation scaled by 1/M so a free cart keeps v exactly
    a_base = 1.0 + hm * p.viscous_ns_per_m

    x = self.x_m
    v = self.v_m_s
    ya = self.y_a_m
    yb = self.y_b_m
    wa = self.w_a_m_s
    wb = self.w_b_m_s
    fa = fb = 0.0
    unconverged = 0
    for _ in range(n_sub):
        ga = ya - x
        gb = yb - x
        gp = ga + h * (wa - v)
        sa = 1 if gp > dl else (-1 if gp < -dl else 0)
        gp = gb + h * (wb - v)
        sb = 1 if gp > dl else (-1 if gp < -dl else 0)
        # Coulomb + Stribeck magnitude at the old velocity, times h/M.
        hf = hm * (fc + dfs * math.exp(-((v * inv_vs) ** 2)) if v != 0.0 else fc + dfs)
        for _it in range(MAX_MODE_ITERATIONS):
            # Motor a: w_a' = al_a + be_a·v', F_a' = gg_a − hh_a·v'.
            if sa == 0:
                al_a = r_free * wa + s_free * pa
                be_a = gg_a = hh_a = 0.0
            elif sa == 1 or sa == -1:
                kk = k * (ga - sa * dl)
                al_a = r_con * wa + s_con * (pa - kk)
                be_a = beta_con
                gg_a = kk + big_d * al_a
                hh_a = h_con
            else:  # touching at g' = ±δ
                al_a = ((dl if sa > 0 else -dl) - ga) * inv_h
                be_a = 1.0
                gg_a = pa - (mm * al_a - m * wa) * inv_h
                hh_a = h_touch
            if sb == 0:
                al_b = r_free * wb + s_free * pb
                be_b = gg_b = hh_b = 0.0
            elif sb == 1 or sb == -1:
                kk = k * (gb - sb * dl)
                al_b = r_con * wb + s_con * (pb - kk)
                be_b = beta_con
                gg_b = kk + big_d * al_b
                hh_b = h_con
            else:
                al_b = ((dl if sb > 0 else -dl) - gb) * inv_h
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
            na = _next_mode(sa, ga, ga + h * (wan - vn), wan - vn, fa, k, c, c_h, dl)
            nb = _next_mode(sb, gb, gb + h * (wbn - vn), wbn - vn, fb, k, c, c_h, dl)
            if modes is not None:
                modes[(sa, na)] += 1
                modes[(sb, nb)] += 1
            if na == sa and nb == sb:
                break
            sa = na
            sb = nb
        else:
            unconverged += 1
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


def _next_mode(
    s: int,
    g: float,
    g_new: float,
    dw: float,
    f: float,
    k: float,
    c: float,
    c_h: float,
    dl: float,
) -> int:
    """The contact mode the solution asks for: ``s`` itself when consistent.

    Modes: 0 free, ±1 in contact on the ± side, ±2 touching (new gap exactly ±δ). ``g``,
    ``g_new`` are the old and new gaps (m), ``dw`` = w' − v' (m/s), ``f`` the force (N).
    """
    if s == 0:
        # Free is wrong if the new gap is beyond δ and the spring–damper would push.
        if g_new > dl:
            return 1 if k * (g_new - dl) + c * dw > 0.0 else 0
        if g_new < -dl:
            return -1 if k * (g_new + dl) + c * dw < 0.0 else 0
        return 0
    if s == 1:
        if f < 0.0:
            return 0
        if g_new < dl:  # came from inside: the damper's jump holds it at δ; else it left
            return 2 if g < dl else 0
        return 1
    if s == -1:
        if f > 0.0:
            return 0
        if g_new > -dl:
            return -2 if g > -dl else 0
        return -1
    if s == 2:
        if f < 0.0:
            return 0
        return 1 if f > c_h * (dl - g) else 2
    # s == -2
    if f > 0.0:
        return 0
    return -1 if f < c_h * (-dl - g) else -2
