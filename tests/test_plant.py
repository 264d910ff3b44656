"""The simulated cart: parameters, energy, friction, backlash, saturation, encoders."""

from __future__ import annotations

import copy
import itertools
import math
import random
import statistics
from collections import Counter

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import dmcd.plant.cart
import tests.plant_reference
from dmcd.errors import ConfigError
from dmcd.plant import MAX_MODE_ITERATIONS, Cart, CartParams
from tests.plant_reference import reference_step

PERIOD_S = 1e-3
DEFAULTS = CartParams()
DELTA_M = DEFAULTS.half_backlash_m  # 0.1 mm
K_N_PER_M = DEFAULTS.contact_stiffness_n_per_m
ND = DEFAULTS.force_per_torque_n_per_nm  # 500 N per N·m
LOSSLESS = CartParams(
    coulomb_n=0.0, static_n=0.0, viscous_ns_per_m=0.0, contact_damping_ns_per_m=0.0
)
FRICTIONLESS = CartParams(coulomb_n=0.0, static_n=0.0, viscous_ns_per_m=0.0)


def run(cart: Cart, tau_a: float, tau_b: float, periods: int) -> None:
    for _ in range(periods):
        cart.step(tau_a, tau_b, PERIOD_S)


def state(cart: Cart) -> tuple[float, ...]:
    return (cart.x_m, cart.v_m_s, cart.y_a_m, cart.y_b_m, cart.w_a_m_s, cart.w_b_m_s)


def preloaded(params: CartParams, force_n: float) -> Cart:
    """A cart at rest at 0 with motor a pressed on its + side by ``force_n`` (N), b centred."""
    cart = Cart(params)
    cart.y_a_m = params.half_backlash_m + force_n / params.contact_stiffness_n_per_m
    return cart


# --- parameters ---------------------------------------------------------------------------


def test_defaults_are_the_reference_cart_of_spec_6() -> None:
    p = DEFAULTS
    assert (p.mass_kg, p.pinion_radius_m, p.gear_ratio, p.rotor_inertia_kgm2) == (
        8.0, 0.01, 5.0, 1.0e-5,
    )  # fmt: skip
    assert (p.torque_max_nm, p.backlash_m) == (0.5, 0.2e-3)
    assert (p.contact_stiffness_n_per_m, p.contact_damping_ns_per_m) == (1e6, 200.0)
    assert (p.coulomb_n, p.static_n, p.stribeck_velocity_m_s, p.viscous_ns_per_m) == (
        4.0, 6.0, 1e-3, 20.0,
    )  # fmt: skip
    assert p.encoder_counts_per_turn == 8192
    assert (p.linear_scale_resolution_m, p.noise_std_counts, p.seed) == (0.0, 0.0, 0)
    assert (p.substeps, p.motor_viscous_nms_per_rad) == (16, 0.0)


def test_derived_quantities() -> None:
    assert DEFAULTS.force_per_torque_n_per_nm == pytest.approx(500.0, rel=1e-15)
    assert DEFAULTS.reflected_mass_kg == pytest.approx(2.5, rel=1e-15)
    assert DEFAULTS.metres_per_count == pytest.approx(2 * math.pi * 0.01 / (5 * 8192), rel=1e-15)
    assert DEFAULTS.metres_per_count == pytest.approx(1.534e-6, rel=1e-3)
    assert DEFAULTS.half_backlash_m == pytest.approx(1e-4, rel=1e-15)


@pytest.mark.parametrize(
    ("changes", "start"),
    [
        ({"mass_kg": -1.0}, "mass_kg must be > 0 kg, got -1.0"),
        ({"mass_kg": 0.0}, "mass_kg must be > 0 kg, got 0.0"),
        ({"mass_kg": math.nan}, "mass_kg must be finite"),
        ({"pinion_radius_m": math.inf}, "pinion_radius_m must be finite"),
        ({"gear_ratio": 0}, "gear_ratio must be > 0"),
        ({"rotor_inertia_kgm2": -1e-5}, "rotor_inertia_kgm2 must be > 0 kg·m²"),
        ({"torque_max_nm": 0.0}, "torque_max_nm must be > 0 N·m, got 0.0"),
        ({"backlash_m": -1e-4}, "backlash_m must be >= 0 m, got -0.0001"),
        ({"contact_stiffness_n_per_m": 0.0}, "contact_stiffness_n_per_m must be > 0"),
        ({"contact_damping_ns_per_m": -1.0}, "contact_damping_ns_per_m must be >= 0"),
        ({"coulomb_n": -4.0}, "coulomb_n must be >= 0 N"),
        ({"static_n": 3.0}, "static_n must be >= coulomb_n (4.0 N), got 3.0"),
        ({"stribeck_velocity_m_s": 0.0}, "stribeck_velocity_m_s must be > 0 m/s"),
        ({"viscous_ns_per_m": math.nan}, "viscous_ns_per_m must be finite"),
        ({"encoder_counts_per_turn": 0}, "encoder_counts_per_turn must be >= 1, got 0"),
        ({"encoder_counts_per_turn": 8192.0}, "encoder_counts_per_turn must be an integer"),
        ({"linear_scale_resolution_m": -1e-6}, "linear_scale_resolution_m must be >= 0"),
        ({"noise_std_counts": -0.5}, "noise_std_counts must be >= 0"),
        ({"seed": 1.5}, "seed must be an integer"),
        ({"substeps": 0}, "substeps must be in 1..1000, got 0"),
        ({"substeps": 1001}, "substeps must be in 1..1000, got 1001"),
        ({"substeps": True}, "substeps must be an integer"),
        ({"motor_viscous_nms_per_rad": -1.0}, "motor_viscous_nms_per_rad must be >= 0"),
        ({"mass_kg": "8"}, "mass_kg must be a real number"),
    ],
)
def test_bad_params_raise_config_error_naming_the_field(
    changes: dict[str, object], start: str
) -> None:
    with pytest.raises(ConfigError) as info:
        CartParams(**changes)  # type: ignore[arg-type]
    assert str(info.value).startswith(start)


def test_int_float_fields_are_stored_as_floats() -> None:
    p = CartParams(mass_kg=8, backlash_m=0)
    assert isinstance(p.mass_kg, float)
    assert isinstance(p.backlash_m, float)


def test_bad_step_inputs_are_rejected() -> None:
    cart = Cart(DEFAULTS)
    with pytest.raises(ValueError, match="tau_a_nm"):
        cart.step(math.nan, 0.0, PERIOD_S)
    with pytest.raises(ValueError, match="tau_b_nm"):
        cart.step(0.0, math.nan, PERIOD_S)
    for period in (0.0, -1e-3, math.inf, math.nan):
        with pytest.raises(ValueError, match="period_s"):
            cart.step(0.0, 0.0, period)
    with pytest.raises(ValueError, match="x0_m"):
        Cart(DEFAULTS, math.nan)
    assert state(cart) == (0.0,) * 6


# --- initial state, time, encoders --------------------------------------------------------


def test_initial_state_is_at_rest_with_gaps_centred() -> None:
    cart = Cart(DEFAULTS, x0_m=0.05)
    assert state(cart) == (0.05, 0.0, 0.05, 0.05, 0.0, 0.0)
    assert cart.gaps_m() == (0.0, 0.0)
    assert cart.contact_forces_n() == (0.0, 0.0)
    assert cart.energy_j() == 0.0
    assert cart.time_s == 0.0
    # Encoders are absolute in cart coordinates: 0.05 m worth of counts.
    counts = math.floor(0.05 / DEFAULTS.metres_per_count)
    assert cart.encoder_counts() == (counts, counts)
    assert cart.linear_scale_m() is None
    run(cart, 0.0, 0.0, 10)
    assert cart.time_s == pytest.approx(10 * PERIOD_S, rel=1e-12)
    assert state(cart) == (0.05, 0.0, 0.05, 0.05, 0.0, 0.0)  # no force: nothing moves


def test_encoders_floor_quantise_in_steps_of_metres_per_count() -> None:
    mpc = DEFAULTS.metres_per_count
    cart = Cart(DEFAULTS)
    for j, frac in [(0, 0.5), (1, 0.01), (7, 0.99), (-1, 0.5), (-3, 0.2), (12345, 0.5)]:
        cart.y_a_m = (j + frac) * mpc
        cart.y_b_m = -(j + frac) * mpc
        a, b = cart.encoder_counts()
        assert type(a) is int and type(b) is int
        assert a == j
        assert b == -j - 1
    # A slow sweep: each count is one metres_per_count of travel, no count skipped.
    cart = Cart(DEFAULTS)
    counts = []
    for i in range(2000):
        cart.y_a_m = i * mpc / 7.3
        counts.append(cart.encoder_counts()[0])
    assert all(0 <= b - a <= 1 for a, b in itertools.pairwise(counts))
    assert counts[-1] == math.floor(1999 / 7.3)


def test_encoder_noise_is_seeded_and_latched_per_step() -> None:
    def readings(seed: int) -> list[tuple[int, int]]:
        cart = Cart(CartParams(noise_std_counts=2.0, seed=seed), x0_m=0.01)
        out = []
        for _ in range(400):
            cart.step(0.0, 0.0, PERIOD_S)
            first = cart.encoder_counts()
            assert cart.encoder_counts() == first  # latched: repeated reads agree
            out.append(first)
        return out

    same, again, other = readings(3), readings(3), readings(4)
    assert same == again
    assert same != other
    exact = math.floor(0.01 / DEFAULTS.metres_per_count)
    deviations = [a - exact for a, _ in same] + [b - exact for _, b in same]
    # floor(true + N(0, 2)) has mean ≈ true's fraction − 0.5 and std ≈ sqrt(4 + 1/12).
    assert 1.7 < statistics.pstdev(deviations) < 2.3
    assert abs(statistics.fmean(deviations)) < 0.5


def test_linear_scale_quantises_the_cart_position() -> None:
    cart = Cart(CartParams(linear_scale_resolution_m=1e-6), x0_m=0.0123456789)
    scale = cart.linear_scale_m()
    assert scale is not None
    assert scale == pytest.approx(0.012345, abs=1e-12)
    assert scale <= cart.x_m < scale + 1e-6


# --- energy -------------------------------------------------------------------------------


def test_undamped_frictionless_bounce_never_gains_energy() -> None:
    cart = Cart(LOSSLESS)
    cart.w_a_m_s = 0.05  # motor a flies into the cart's + side
    energy = cart.energy_j()
    touched = bounced = False
    for _ in range(300):
        cart.step(0.0, 0.0, PERIOD_S)
        new = cart.energy_j()
        assert new <= energy * (1.0 + 1e-12)
        energy = new
        touched = touched or cart.contact_forces_n()[0] > 0.0
        bounced = bounced or cart.w_a_m_s - cart.v_m_s < 0.0
    assert touched and bounced
    assert cart.v_m_s > 0.0  # the cart took momentum
    total = DEFAULTS.mass_kg * cart.v_m_s + DEFAULTS.reflected_mass_kg * (
        cart.w_a_m_s + cart.w_b_m_s
    )
    assert total == pytest.approx(DEFAULTS.reflected_mass_kg * 0.05, rel=1e-12)  # momentum
    assert cart.unconverged_substeps == 0


def test_damped_contact_strictly_dissipates() -> None:
    cart = Cart(CartParams(coulomb_n=0.0, static_n=0.0, viscous_ns_per_m=0.0))
    cart.w_a_m_s = 0.05
    energy = cart.energy_j()
    contacts = 0
    for _ in range(300):
        before = cart.gaps_m()
        cart.step(0.0, 0.0, PERIOD_S)
        after = cart.gaps_m()
        new = cart.energy_j()
        in_contact = any(abs(g) > DELTA_M for g in before + after)
        if in_contact:
            contacts += 1
            assert new < energy
        else:
            assert new <= energy * (1.0 + 1e-12)
        energy = new
    assert contacts > 5
    assert cart.unconverged_substeps == 0


def test_contact_forces_push_and_never_pull() -> None:
    cart = Cart(FRICTIONLESS)
    cart.w_a_m_s = 0.2
    cart.w_b_m_s = -0.1
    for i in range(400):
        cart.step(0.02 * math.sin(i / 7.0), -0.03 * math.cos(i / 11.0), PERIOD_S)
        for g, f in zip(cart.gaps_m(), cart.contact_forces_n(), strict=True):
            if f != 0.0:
                assert abs(g) >= DELTA_M * (1.0 - 1e-9)
                assert f * g > 0.0


@settings(max_examples=150, deadline=None, derandomize=True)
@given(
    v=st.floats(-0.5, 0.5),
    w_a=st.floats(-0.5, 0.5),
    w_b=st.floats(-0.5, 0.5),
    gap_a=st.floats(-3 * DELTA_M, 3 * DELTA_M),
    gap_b=st.floats(-3 * DELTA_M, 3 * DELTA_M),
    substeps=st.integers(1, 64),
    damping=st.sampled_from([0.0, 20.0, 200.0, 5000.0]),
    coulomb=st.sampled_from([0.0, 4.0]),
    viscous=st.sampled_from([0.0, 20.0]),
)
def test_energy_never_increases_without_torque(
    v: float,
    w_a: float,
    w_b: float,
    gap_a: float,
    gap_b: float,
    substeps: int,
    damping: float,
    coulomb: float,
    viscous: float,
) -> None:
    params = CartParams(
        substeps=substeps, contact_damping_ns_per_m=damping, coulomb_n=coulomb,
        static_n=1.5 * coulomb, viscous_ns_per_m=viscous,
    )  # fmt: skip
    cart = Cart(params, x0_m=0.02)
    cart.v_m_s, cart.w_a_m_s, cart.w_b_m_s = v, w_a, w_b
    cart.y_a_m, cart.y_b_m = 0.02 + gap_a, 0.02 + gap_b
    energy = start = cart.energy_j()
    for _ in range(100):
        cart.step(0.0, 0.0, PERIOD_S)
        new = cart.energy_j()
        assert new <= energy + 1e-12 * start
        energy = new
    assert cart.unconverged_substeps == 0


# --- friction -----------------------------------------------------------------------------


def test_force_below_static_friction_sticks_exactly() -> None:
    cart = preloaded(DEFAULTS, 5.0)  # 5 N < F_s = 6 N, backlash closed, spring at rest
    start = state(cart)
    for _ in range(2000):
        cart.step(5.0 / ND, 0.0, PERIOD_S)
        assert cart.v_m_s == 0.0
        assert cart.x_m == start[0]
    assert cart.contact_forces_n()[0] == pytest.approx(5.0, rel=1e-9)
    assert cart.gaps_m()[0] == pytest.approx(DELTA_M + 5.0 / K_N_PER_M, rel=1e-9)


def test_force_above_static_friction_breaks_away_to_the_viscous_speed() -> None:
    cart = preloaded(DEFAULTS, 7.0)
    run(cart, 7.0 / ND, 0.0, 10)
    assert cart.v_m_s > 0.0
    run(cart, 7.0 / ND, 0.0, 4000)  # τ = (M + 2m)/b ≈ 0.5 s: 8 time constants
    expected = (7.0 - DEFAULTS.coulomb_n) / DEFAULTS.viscous_ns_per_m  # 0.15 m/s
    assert cart.v_m_s == pytest.approx(expected, rel=0.02)
    assert cart.unconverged_substeps == 0


def test_impact_breaks_loose_a_force_between_coulomb_and_static() -> None:
    # 5 N held from a centred gap: the motor's impact exceeds F_s, and once sliding only
    # F_c = 4 N resists, so the cart keeps going at (5 − 4)/20 m/s — stick-slip hysteresis.
    cart = Cart(DEFAULTS)
    run(cart, 5.0 / ND, 0.0, 4000)
    assert cart.v_m_s == pytest.approx(0.05, rel=0.02)


def test_force_below_coulomb_stops_after_the_impact() -> None:
    cart = Cart(DEFAULTS)
    run(cart, 3.0 / ND, 0.0, 1000)
    x_stuck = cart.x_m
    assert x_stuck > 0.0  # the impact moved it a little
    run(cart, 3.0 / ND, 0.0, 500)
    assert cart.v_m_s == 0.0
    assert cart.x_m == x_stuck
    assert cart.gaps_m()[0] == pytest.approx(DELTA_M + 3.0 / K_N_PER_M, rel=1e-6)


# --- backlash and drive -------------------------------------------------------------------


def test_motor_crosses_its_dead_zone_before_the_cart_moves() -> None:
    cart = Cart(DEFAULTS)
    tau = 2.0 / ND
    while cart.x_m == 0.0:
        assert cart.gaps_m()[0] <= DELTA_M * (1.0 + 1e-9) or cart.contact_forces_n()[0] > 0
        cart.step(tau, 0.0, PERIOD_S)
        assert cart.time_s < 0.1
    # The cart moved only once motor a had travelled δ (from the centre) onto its + side.
    assert cart.y_a_m >= DELTA_M
    assert cart.gaps_m()[0] >= DELTA_M * (1.0 - 1e-9)


def test_reversing_crosses_the_full_gap_before_the_cart_reverses() -> None:
    cart = Cart(DEFAULTS)
    run(cart, 0.02, 0.0, 300)
    assert cart.v_m_s > 0.0 and cart.gaps_m()[0] > DELTA_M
    for _ in range(1000):
        cart.step(-0.02, 0.0, PERIOD_S)
        if cart.v_m_s < 0.0:
            break
    else:
        pytest.fail("the cart never reversed")
    assert cart.gaps_m()[0] < -DELTA_M  # motor a went from +δ to −δ: 2δ of relative travel
    assert cart.contact_forces_n()[0] < 0.0


def test_in_step_drive_closes_both_gaps_and_moves_the_cart() -> None:
    cart = Cart(DEFAULTS)
    run(cart, 0.02, 0.02, 500)
    g_a, g_b = cart.gaps_m()
    assert g_a > DELTA_M and g_b > DELTA_M
    assert cart.v_m_s > 0.0 and cart.x_m > 0.0
    f_a, f_b = cart.contact_forces_n()
    assert f_a == pytest.approx(f_b, rel=1e-6)
    assert f_a > 0.0


@pytest.mark.parametrize("params", [DEFAULTS, FRICTIONLESS], ids=["friction", "frictionless"])
def test_opposed_torques_preload_the_cart_and_hold_it(params: CartParams) -> None:
    tau = 0.1
    force = tau * ND  # 50 N each way
    cart = Cart(params, x0_m=0.05)
    run(cart, tau, -tau, 1000)
    g_a, g_b = cart.gaps_m()
    assert g_a == pytest.approx(DELTA_M + force / K_N_PER_M, rel=1e-6)
    assert g_b == pytest.approx(-DELTA_M - force / K_N_PER_M, rel=1e-6)
    assert cart.contact_forces_n()[0] == pytest.approx(force, rel=1e-6)
    assert cart.contact_forces_n()[1] == pytest.approx(-force, rel=1e-6)
    assert abs(cart.x_m - 0.05) < 1e-12
    assert abs(cart.v_m_s) < 1e-12


@pytest.mark.parametrize(("big", "limited"), [(10.0, 0.5), (-10.0, -0.5), (math.inf, 0.5)])
def test_torque_saturates_per_motor(big: float, limited: float) -> None:
    clipped, exact = Cart(DEFAULTS), Cart(DEFAULTS)
    for _ in range(200):
        clipped.step(big, 0.1, PERIOD_S)
        exact.step(limited, 0.1, PERIOD_S)
    assert state(clipped) == state(exact)
    for _ in range(200):
        clipped.step(0.1, big, PERIOD_S)
        exact.step(0.1, limited, PERIOD_S)
    assert state(clipped) == state(exact)


@pytest.mark.parametrize(("tau_a", "tau_b"), [(0.05, 0.05), (0.1, 0.0)])
def test_free_acceleration_sees_cart_plus_both_rotors(tau_a: float, tau_b: float) -> None:
    # With motor b idle the cart drags it along on its − side, so it counts too.
    cart = Cart(FRICTIONLESS)
    run(cart, tau_a, tau_b, 300)
    v0, t0 = cart.v_m_s, cart.time_s
    run(cart, tau_a, tau_b, 500)
    accel = (cart.v_m_s - v0) / (cart.time_s - t0)
    total_mass = DEFAULTS.mass_kg + 2 * DEFAULTS.reflected_mass_kg  # 13 kg
    assert accel == pytest.approx((tau_a + tau_b) * ND / total_mass, rel=0.01)
    assert cart.unconverged_substeps == 0


def test_motor_viscous_damps_a_free_motor() -> None:
    b_rot = 1e-4  # N·m·s/rad → b_rot·(n/d)² = 25 N·s/m at the cart
    cart = Cart(CartParams(motor_viscous_nms_per_rad=b_rot, backlash_m=1.0))
    cart.w_a_m_s = 0.1
    run(cart, 0.0, 0.0, 100)
    rate = b_rot * ND**2 / DEFAULTS.reflected_mass_kg  # 10 /s
    assert cart.w_a_m_s == pytest.approx(0.1 * math.exp(-rate * 0.1), rel=0.01)
    assert cart.x_m == 0.0  # never reached the cart through a 1 m gap


# --- numerics -----------------------------------------------------------------------------


def test_substeps_converge() -> None:
    def push(substeps: int) -> Cart:
        cart = Cart(CartParams(substeps=substeps))
        run(cart, 0.05, 0.0, 300)
        return cart

    coarse, fine, finest = push(4), push(32), push(256)
    travel = finest.x_m  # ≈ 13 mm, through one impact and sliding friction
    # 4 substeps: within 0.3 % of travel and velocity; the error shrinks ≈ first order.
    assert abs(coarse.x_m - fine.x_m) < 3e-3 * travel
    assert coarse.v_m_s == pytest.approx(fine.v_m_s, rel=1e-3)
    assert abs(fine.x_m - finest.x_m) < abs(coarse.x_m - finest.x_m) / 4
    assert coarse.unconverged_substeps == fine.unconverged_substeps == 0


def test_one_substep_is_stable() -> None:
    cart = Cart(CartParams(substeps=1))
    run(cart, 0.3, -0.3, 500)  # stiff preload: ω·h ≈ 0.6 per step, backward Euler holds
    assert cart.gaps_m()[0] == pytest.approx(DELTA_M + 150.0 / K_N_PER_M, rel=1e-6)
    assert abs(cart.v_m_s) < 1e-9


def _reference_restitution(k: float, c: float, mu: float, speed: float) -> float:
    """Coefficient of restitution of one contact, by RK4 on the relative coordinate.

    Independent of the plant's integrator: μ·p̈ = −max(0, k·p + c·ṗ) while p > 0, from
    p = 0 at ṗ = ``speed``, until the contact lets go.
    """

    def acc(p: float, u: float) -> float:
        return -max(0.0, k * p + c * u) / mu if p > 0.0 else 0.0

    dt, p, u, t = 2e-7, 0.0, speed, 0.0
    while True:
        k1p, k1u = u, acc(p, u)
        k2p, k2u = u + dt / 2 * k1u, acc(p + dt / 2 * k1p, u + dt / 2 * k1u)
        k3p, k3u = u + dt / 2 * k2u, acc(p + dt / 2 * k2p, u + dt / 2 * k2u)
        k4p, k4u = u + dt * k3u, acc(p + dt * k3p, u + dt * k3u)
        p += dt / 6 * (k1p + 2 * k2p + 2 * k3p + k4p)
        u += dt / 6 * (k1u + 2 * k2u + 2 * k3u + k4u)
        t += dt
        if t > 1e-4 and (p <= 0.0 or k * p + c * u <= 0.0):
            return -u / speed


@pytest.mark.parametrize("damping", [0.0, 200.0])
def test_fine_substeps_match_an_independent_impact_reference(damping: float) -> None:
    params = CartParams(
        coulomb_n=0.0, static_n=0.0, viscous_ns_per_m=0.0,
        contact_damping_ns_per_m=damping, substeps=64,
    )  # fmt: skip
    m, big_m = params.reflected_mass_kg, params.mass_kg
    expected = _reference_restitution(K_N_PER_M, damping, m * big_m / (m + big_m), 0.01)
    cart = Cart(params)
    cart.y_a_m = DELTA_M  # motor a just touching, flying in at 1 cm/s
    cart.w_a_m_s = 0.01
    for _ in range(100):  # 10 ms at 0.1 ms periods: one ≈ 4.3 ms contact, b never reached
        cart.step(0.0, 0.0, 1e-4)
    assert abs(cart.gaps_m()[1]) < DELTA_M
    assert (cart.v_m_s - cart.w_a_m_s) / 0.01 == pytest.approx(expected, rel=3e-3)


# --- the optimised step against its plain form ----------------------------------------------


def random_carts(seed: int, n: int) -> list[tuple[Cart, list[tuple[float, float, float]]]]:
    """``n`` carts in random states (gaps within ±3δ, either side in contact or free, in
    motion or at rest), each with a random sequence of torques (some beyond τ_max, some
    held at zero) and periods, over several parameter sets."""
    rng = random.Random(seed)
    param_sets = [
        DEFAULTS, FRICTIONLESS, LOSSLESS, CartParams(substeps=1), CartParams(substeps=4),
        CartParams(motor_viscous_nms_per_rad=2e-4, backlash_m=1e-3),
        CartParams(contact_stiffness_n_per_m=1e8, contact_damping_ns_per_m=5e3),
        CartParams(noise_std_counts=0.7, seed=3),
    ]  # fmt: skip
    out = []
    for i in range(n):
        p = param_sets[i % len(param_sets)]
        dl = p.half_backlash_m
        cart = Cart(p, rng.uniform(-0.1, 0.1))
        cart.v_m_s = rng.choice((0.0, rng.uniform(-0.3, 0.3), rng.uniform(-1e-3, 1e-3)))
        cart.y_a_m = cart.x_m + rng.uniform(-3.0, 3.0) * dl
        cart.y_b_m = cart.x_m + rng.choice((dl, -dl, rng.uniform(-3.0, 3.0) * dl))
        cart.w_a_m_s = cart.v_m_s + rng.uniform(-0.2, 0.2)
        cart.w_b_m_s = rng.choice((cart.v_m_s, rng.uniform(-0.5, 0.5)))
        torques = [
            (rng.choice((0.0, rng.uniform(-0.7, 0.7))), rng.uniform(-0.7, 0.7),
             rng.choice((1e-3, 5e-4, 2e-3)))
            for _ in range(25)
        ]  # fmt: skip
        out.append((cart, torques))
    return out


def exact(cart: Cart) -> str:
    """Every float of the state, bit for bit (repr tells -0.0 from 0.0)."""
    return repr((cart.state(), cart.encoder_counts(), cart.contact_forces_n(), cart.time_s))


@pytest.mark.parametrize("max_iterations", [MAX_MODE_ITERATIONS, 2, 1])
def test_the_step_is_its_plain_form_bit_for_bit(
    max_iterations: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    # fewer mode iterations allowed: the unconverged substeps are met too
    monkeypatch.setattr(dmcd.plant.cart, "MAX_MODE_ITERATIONS", max_iterations)
    monkeypatch.setattr(tests.plant_reference, "MAX_MODE_ITERATIONS", max_iterations)
    modes: Counter[tuple[int, int]] = Counter()
    unconverged = 0
    for cart, torques in random_carts(seed=11, n=400):
        twin = copy.copy(cart)  # slots copied: same params, same (fresh) noise generator
        twin._rng = random.Random()
        twin._rng.setstate(cart._rng.getstate())
        assert exact(twin) == exact(cart)
        for tau_a, tau_b, period in torques:
            cart.step(tau_a, tau_b, period)
            reference_step(twin, tau_a, tau_b, period, modes)
            assert exact(cart) == exact(twin), (cart.params, tau_a, tau_b, period)
            assert cart.unconverged_substeps == twin.unconverged_substeps
        unconverged += cart.unconverged_substeps
    if max_iterations < MAX_MODE_ITERATIONS:
        assert unconverged > 0
        return
    # the cases were met: every mode, and flips out of each of them
    assert {s for s, _ in modes} == {-2, -1, 0, 1, 2}
    assert {s for s, n in modes if s != n} == {-2, -1, 0, 1, 2}, modes
    assert unconverged == 0
