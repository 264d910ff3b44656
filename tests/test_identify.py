"""``dmcd identify``: the test motion recovers the simulated plant's own values, at both
plant resolutions and on a cart unlike the reference one; and it refuses what it must.

Every run is lockstep over the virtual CAN bus (the simulated EPOS3 drives, bit-for-bit
repeatable); the tolerances are against the configuration's plant values, never numbers
written here: 10 % (5 % for each motor's backlash)."""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

from dmcd.config import apply_overrides
from dmcd.errors import ConfigError
from dmcd.identify import PHASES, Experiment, IdentifyError, fragment_yaml, suggested
from dmcd.runtime.backends import Backend, open_backend
from dmcd.runtime.identify import Identification, as_dict, identify
from dmcd.schema import Config
from tests.netns import NetNs, netns  # noqa: F401 - netns is a fixture

REPO = Path(__file__).resolve().parent.parent
TOLERANCE = 0.10
BACKLASH_TOLERANCE = 0.05

OTHER_CART = (
    "plant.mass_kg=12", "plant.backlash_m=3e-4", "plant.coulomb_n=3", "plant.static_n=5",
    "plant.contact_stiffness_n_per_m=5e5", "plant.viscous_ns_per_m=30",
    "plant.rotor_inertia_kgm2=1.5e-5", "plant.noise_std_counts=0.3", "plant.seed=7",
)  # fmt: skip
"""A heavier cart with more backlash, softer gears, other friction and noisy encoders
(seeded): the same test motion, the same tolerances against its own values."""


SHORT_MOTION = (
    "identify.preload_nm=[0.02, 0.1]", "identify.hold_s=0.1", "identify.settle_s=0.2",
    "identify.ramp_n_per_s=10", "identify.speeds_m_s=[0.01, 0.04]", "identify.cruise_s=0.25",
)  # fmt: skip
"""A shorter test motion (6.6 s): two preload levels, two speeds, shorter holds."""


def check_recovered(result: Identification, config: Config) -> None:
    p = config.plant
    est = result.estimates
    moving = p.mass_kg + 2.0 * p.reflected_mass_kg
    found = {
        "gap_a_m": (est.gap_a_m, p.backlash_m, BACKLASH_TOLERANCE),
        "gap_b_m": (est.gap_b_m, p.backlash_m, BACKLASH_TOLERANCE),
        "backlash_m": (est.backlash_m, p.backlash_m, BACKLASH_TOLERANCE),
        "contact_stiffness": (est.stiffness_n_per_m, p.contact_stiffness_n_per_m, TOLERANCE),
        "static_n": (est.static_n, p.static_n, TOLERANCE),
        "coulomb_n": (est.coulomb_n, p.coulomb_n, TOLERANCE),
        "viscous": (est.viscous_ns_per_m, p.viscous_ns_per_m, TOLERANCE),
        "moving_mass_kg": (est.moving_mass_kg, moving, TOLERANCE),
        "mass_kg": (est.cart_mass_kg, p.mass_kg, TOLERANCE),
        "rotor_a": (est.rotor_a_kg, p.reflected_mass_kg, TOLERANCE),
        "rotor_b": (est.rotor_b_kg, p.reflected_mass_kg, TOLERANCE),
    }
    for name, (value, true, tol) in found.items():
        assert value is not None, name
        assert abs(value / true - 1.0) <= tol, f"{name}: {value!r} against {true!r}"
    # each way on its own, too
    for value, true in ((est.static_forward_n, p.static_n), (est.static_backward_n, p.static_n),
                        (est.coulomb_forward_n, p.coulomb_n),
                        (est.coulomb_backward_n, p.coulomb_n)):  # fmt: skip
        assert abs(value / true - 1.0) <= TOLERANCE


@pytest.fixture(scope="module")
def reference() -> tuple[Identification, Config, list[str]]:
    lines: list[str] = []
    config = Config()
    return identify(config, progress=lines.append), config, lines


def test_the_reference_cart_at_16_substeps(
    reference: tuple[Identification, Config, list[str]],
) -> None:
    result, config, lines = reference
    assert config.plant.substeps == 16
    check_recovered(result, config)
    assert result.bus == "virtual" and not result.anomalies
    # a progress line as each phase starts, and one with what it found
    starts = [line for line in lines if line.startswith("phase ")]
    assert [s.split()[2].rstrip(":") for s in starts] == list(PHASES)
    assert len(lines) == 2 * len(PHASES)
    # the motion stayed in its window, and came back near the start
    xs = [0.5 * (a + b) for a, b in zip(result.record.ya_m, result.record.yb_m, strict=True)]
    half = 0.5 * config.identify.travel_m
    assert max(abs(x - result.x0_m) for x in xs) < half
    assert abs(xs[-1] - result.x0_m) < 1e-3


def test_the_fragment_is_yaml_a_configuration_takes(
    reference: tuple[Identification, Config, list[str]],
) -> None:
    result, config, _ = reference
    text = fragment_yaml(result.estimates, config, ["a header"])
    doc = yaml.safe_load(text)
    assert set(doc) == {"plant", "controller"}
    overrides: list[str] = []

    def flatten(prefix: str, node: Any) -> None:
        for key, value in node.items():
            path = f"{prefix}{key}"
            if isinstance(value, dict):
                flatten(f"{path}.", value)
            else:
                overrides.append(f"{path}={value}")

    flatten("", doc)
    merged = apply_overrides(config, overrides)
    assert merged.plant.backlash_m == pytest.approx(result.estimates.backlash_m, rel=1e-5)
    # the force gains scale with the moving mass over the mass the gains were tuned for
    ratio = result.estimates.moving_mass_kg / config.controller.feedforward.mass_kg
    assert merged.controller.cascade.vel.kp == pytest.approx(
        config.controller.cascade.vel.kp * ratio, rel=1e-5
    )
    assert merged.controller.cascade.pos_kp == config.controller.cascade.pos_kp


def test_the_plot_draws_the_phases(
    reference: tuple[Identification, Config, list[str]], tmp_path: Path
) -> None:
    pytest.importorskip("matplotlib")
    from dmcd.cli.identify import plot_identification

    path = tmp_path / "identify.png"
    plot_identification(reference[0], path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert path.stat().st_size > 20_000


def test_another_cart_with_noisy_encoders_and_lost_tpdos_against_its_own_values() -> None:
    """Also with a drive's TPDO lost twice in a row every 97 cycles (the cycle then has no
    feedback: the last torques are repeated, and the impulses count them)."""
    config = apply_overrides(Config(), list(OTHER_CART))
    backend = open_sim(config)

    def between(b: Backend, k: int) -> None:
        if k % 97 == 0:
            assert b.sim is not None
            b.sim.drives[k % 2].faults.drop_tpdos = 2

    result = identify(config, backend=backend, between=between)
    ts = result.record.t_s
    assert sum(1 for a, b in itertools.pairwise(ts) if b - a > 1.5 * config.period_s) > 100
    check_recovered(result, config)
    ratio = result.estimates.moving_mass_kg / config.controller.feedforward.mass_kg
    assert ratio > 1.3  # heavier: the gains it suggests are higher
    gains = suggested(result.estimates, config)
    assert gains["controller.cascade.vel.ki"] == pytest.approx(
        config.controller.cascade.vel.ki * ratio
    )


def test_64_substeps_as_a_process_with_json(tmp_path: Path) -> None:
    """The CLI end to end at the finer plant resolution: its JSON's estimates against the
    plant values it ran on (the configuration's, recomputed here)."""
    fragment = tmp_path / "id64.yaml"
    path = [str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(path)}
    done = subprocess.run(
        [sys.executable, "-m", "dmcd.cli", "identify", "--set", "plant.substeps=64", "--json",
         "--output", str(fragment)],
        capture_output=True, text=True, env=env, timeout=120, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    doc = json.loads(done.stdout)
    config = apply_overrides(Config(), ["plant.substeps=64"])
    p = config.plant
    est = doc["estimates"]
    for key, true, tol in (
        ("gap_a_m", p.backlash_m, BACKLASH_TOLERANCE),
        ("gap_b_m", p.backlash_m, BACKLASH_TOLERANCE),
        ("contact_stiffness_n_per_m", p.contact_stiffness_n_per_m, TOLERANCE),
        ("static_n", p.static_n, TOLERANCE),
        ("coulomb_n", p.coulomb_n, TOLERANCE),
        ("viscous_ns_per_m", p.viscous_ns_per_m, TOLERANCE),
        ("mass_kg", p.mass_kg, TOLERANCE),
        ("rotor_inertia_kgm2", p.rotor_inertia_kgm2, TOLERANCE),
    ):
        assert abs(est[key] / true - 1.0) <= tol, (key, est[key], true)
    assert doc["plant"]["backlash_m"] == p.backlash_m
    assert [ph["name"] for ph in doc["phases"]] == list(PHASES)
    assert yaml.safe_load(fragment.read_text())["plant"]["mass_kg"] == pytest.approx(
        est["mass_kg"], rel=1e-5
    )
    for phase in PHASES:  # progress on stderr, a line per phase
        assert f"identify: phase {PHASES.index(phase) + 1}/{len(PHASES)} {phase}:" in done.stderr


# -- refusals ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("start", "limit"), [(0.97, "daemon.soft_max_m"), (-0.97, "daemon.soft_min_m"),
                         (1.2, "daemon.soft_max_m")],
)  # fmt: skip
def test_refused_at_a_soft_limit(start: float, limit: str) -> None:
    config = apply_overrides(Config(), [f"daemon.start_position_m={start}"])
    with pytest.raises(IdentifyError, match=rf"refused at a soft limit: .*{limit}"):
        identify(config)


def test_refused_at_a_soft_limit_by_the_declared_position() -> None:
    with pytest.raises(IdentifyError, match=r"refused at a soft limit: .*0\.990000 m"):
        identify(Config(), position_m=0.99)


def test_refused_when_not_homed() -> None:
    config = apply_overrides(Config(), ["daemon.homed_at_start=false"])
    with pytest.raises(IdentifyError, match=r"not homed.*--position"):
        identify(config)


def open_sim(config: Config) -> Backend:
    return open_backend(config, config.daemon.start_position_m)


def test_refused_while_faulted() -> None:
    config = Config()
    backend = open_sim(config)
    assert backend.sim is not None
    backend.sim.drives[0].raise_fault()
    for k in range(3):  # the EMCY and the FAULT statusword reach the master
        backend.drives.sync(k * config.period_s)
        backend.drives.command(0.0, 0.0)
    with pytest.raises(IdentifyError, match=r"refused while faulted: node 1"):
        identify(config, backend=backend)


def test_a_fault_during_the_motion_aborts_it_with_the_torque_off() -> None:
    config = Config()
    backend = open_sim(config)
    assert backend.sim is not None
    cart = backend.cart
    assert cart is not None
    cycles: list[int] = []
    torques: list[int] = []

    def between(b: Backend, k: int) -> None:
        assert b.sim is not None
        if k == 600:  # in the backlash phase: the motors squeeze the cart
            b.sim.drives[1].raise_fault()
        cycles.append(k)
        torques.append(b.sim.drives[0].torque_permille)

    with pytest.raises(IdentifyError, match=r"aborted in phase backlash: faulted: node 2"):
        identify(config, backend=backend, between=between)
    assert torques[cycles.index(599)] != 0  # node 1 was squeezing the cart ...
    assert max(cycles) <= 600 + 2  # ... and the fault ended the motion within two cycles


def test_the_travel_window_must_hold_the_velocity_runs() -> None:
    config = apply_overrides(Config(), ["identify.travel_m=0.04"])
    with pytest.raises(ConfigError, match=r"identify\.travel_m = 0\.04 m is too short"):
        identify(config)


def test_leaving_the_travel_window_aborts() -> None:
    config = Config()
    exp = Experiment(config)
    counts = round(0.01 / config.drives.mechanics().metres_per_count)
    assert exp.step(0.0, counts, counts) is not None
    far = counts + round(0.051 / config.drives.mechanics().metres_per_count)
    with pytest.raises(IdentifyError, match=r"left the travel window .*identify\.travel_m"):
        exp.step(config.period_s, far, far)


def test_preload_beyond_the_torque_limit_is_refused() -> None:
    config = apply_overrides(Config(), ["identify.preload_nm=[0.1, 0.6]"])
    with pytest.raises(ConfigError, match=r"identify\.preload_nm\[1\] must be below"):
        Experiment(config)


def test_cli_refusal_exits_1_naming_the_limit(capsys: pytest.CaptureFixture[str]) -> None:
    from dmcd.cli.main import main

    assert main(["identify", "--plot", "out.txt"]) == 2
    assert "--plot must end in" in capsys.readouterr().err
    path = [str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(path)}
    done = subprocess.run(
        [sys.executable, "-m", "dmcd.cli", "identify", "--set", "daemon.start_position_m=0.98"],
        capture_output=True, text=True, env=env, timeout=60, check=False,
    )  # fmt: skip
    assert done.returncode == 1
    assert "refused at a soft limit" in done.stderr and "daemon.soft_max_m" in done.stderr
    assert done.stdout == ""


def test_as_dict_compares_with_the_plant(
    reference: tuple[Identification, Config, list[str]],
) -> None:
    result, config, _ = reference
    doc = as_dict(result, config)
    assert doc["relative_errors"]["gap_a_m"] == pytest.approx(
        result.estimates.gap_a_m / config.plant.backlash_m - 1.0
    )
    json.dumps(doc, allow_nan=False)


def test_a_following_error_beyond_the_supervisors_limit_aborts_the_runs() -> None:
    weak = ("controller.cascade.pos_kp=0.5", "controller.cascade.vel.kp=1",
            "controller.cascade.vel.ki=0", "controller.feedforward.velocity_gain=0",
            "controller.feedforward.mass_kg=0")  # fmt: skip
    config = apply_overrides(Config(), [*SHORT_MOTION, *weak])
    with pytest.raises(IdentifyError, match=r"aborted in phase velocity: following error .*"
                       r"supervisor\.ferror_m"):  # fmt: skip
        identify(config)


# -- the real-cart path: paced by the clock, the drives in another process ----------------


def test_real_time_over_udp_multicast_against_sim_drives(
    netns: NetNs,  # noqa: F811 - the fixture
    tmp_path: Path,
) -> None:
    """``dmcd identify`` on a bus it does not simulate itself (udp_multicast, the simulated
    drives in ``dmcd sim-drives``, both in a private network namespace): the real-cart
    path, one cycle per deadline of the clock, within the same tolerances."""
    from tests.test_cross_process import SETS, SimDrives, env, reap

    sim = SimDrives(netns, tmp_path)
    try:
        sim.until("ready", 30.0)
        sets = [*SETS, *(arg for s in SHORT_MOTION for arg in ("--set", s))]
        done = subprocess.run(
            netns.command([sys.executable, "-m", "dmcd.cli", "identify", "--json", *sets]),
            capture_output=True, text=True, env=env(), timeout=90, check=False,
        )  # fmt: skip
    finally:
        reap(sim.proc)
    assert done.returncode == 0, done.stderr
    doc = json.loads(done.stdout)
    assert doc["bus"] == "udp_multicast" and "plant" not in doc  # no truth on a real bus
    p = Config().plant  # what the drives' process simulates
    est = doc["estimates"]
    for key, true, tol in (
        ("gap_a_m", p.backlash_m, BACKLASH_TOLERANCE),
        ("gap_b_m", p.backlash_m, BACKLASH_TOLERANCE),
        ("contact_stiffness_n_per_m", p.contact_stiffness_n_per_m, TOLERANCE),
        ("static_n", p.static_n, TOLERANCE),
        ("coulomb_n", p.coulomb_n, TOLERANCE),
        ("viscous_ns_per_m", p.viscous_ns_per_m, TOLERANCE),
        ("mass_kg", p.mass_kg, TOLERANCE),
        ("rotor_inertia_kgm2", p.rotor_inertia_kgm2, TOLERANCE),
    ):
        assert abs(est[key] / true - 1.0) <= tol, (key, est[key], true)


@pytest.mark.parametrize(
    ("setting", "message"),
    [
        ("identify.probe_fraction=0.6", r"probe_fraction must be in \(0, 0\.5\)"),
        ("identify.speeds_m_s=[0.01]", r"speeds_m_s must list at least 2 values"),
        ("identify.speeds_m_s=[0.01, 0.01]", r"speeds_m_s must list different values"),
        ("identify.preload_nm=[0.01, -0.02]", r"preload_nm\[1\] must be a finite number > 0"),
        ("identify.average_s=0.2", r"average_s \(0\.2 s\) must not exceed hold_s"),
        ("identify.breakaway_counts=0", r"breakaway_counts must be an integer in 1\.\.1000"),
        ("identify.travel_m=0", r"travel_m must be a finite number > 0 m"),
    ],
)
def test_the_identify_section_names_what_it_rejects(setting: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        apply_overrides(Config(), [setting])
