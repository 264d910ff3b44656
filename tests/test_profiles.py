"""Drive profiles (``dmcd.drives.profiles``): each CAN profile's set-up against its own
simulated drive, then a short lockstep hold and move; a wrong identity refused naming
both; the table's data (the EtherCAT profile's too) and the configuration's checks.

The simulation is the embedded one (two simulated drives on a python-can virtual bus,
set up over real canopen SDO traffic, then run in lockstep: the drives act on each SYNC
in the master's thread), built here with the profile on both sides.
"""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import can
import pytest

from dmcd.config import apply_overrides, load_yaml, load_yaml_text, to_mapping
from dmcd.drives import startup
from dmcd.drives.canopen_backend import CanopenDrives
from dmcd.drives.epos3 import DriveSetupError, Epos3Setup
from dmcd.drives.profiles import DEFAULT_PROFILE, PROFILES, profile
from dmcd.drives.sdo_setup import configure_nodes
from dmcd.drives.startup import Pacer
from dmcd.errors import ConfigError
from dmcd.schema import Config, DrivesConfig
from dmcd.sim import SimDriveConfig, SimulatedCart

T = 1e-3
CAN_PROFILES = [p.name for p in PROFILES.values() if p.transport == "can"]
MODE_OF: dict[str, Literal["cst", "current"]] = {
    "epos3-can": "cst", "epos4-can": "cst", "epos2-can": "current",
}  # fmt: skip
CONFIG_DIR = Path(__file__).resolve().parents[1] / "config"


@dataclass
class Rig:
    drives: CanopenDrives
    sim: SimulatedCart
    config: Config


def setups_for(config: Config, name: str, product_code: int | None = None) -> list[Epos3Setup]:
    d = config.drives
    units = d.units()
    return [
        Epos3Setup(
            node_id=node, mode=d.mode, master_node_id=d.master_node_id,
            heartbeat_timeout_ms=d.heartbeat_timeout_ms, drive_heartbeat_ms=d.drive_heartbeat_ms,
            abort_connection=d.abort_connection, rated_torque_mnm=units.rated_torque_mnm,
            max_torque_permille=units.max_torque_permille(d.torque_max_nm),
            current_limit_ma=round(d.current_limit_a * 1000.0), sdo_timeout_s=d.sdo_timeout_s,
            period_us=round(config.period_s * 1e6), profile=name,
            rated_torque_nm=d.rated_torque_nm, product_code=product_code,
        )
        for node in d.node_ids
    ]  # fmt: skip


@contextmanager
def rig(
    name: str, sim_config: SimDriveConfig | None = None, product_code: int | None = None
) -> Iterator[Rig]:
    """Both ends on profile ``name``: set up over SDO, enabled, lockstep."""
    base = Config()
    drives = replace(base.drives, profile=name, mode=MODE_OF[name])
    config = replace(base, drives=drives)
    d = config.drives
    channel = f"profiles-{uuid.uuid4().hex}"
    master = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    slave = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    sim_config = sim_config or SimDriveConfig(
        profile=name, rated_torque_nm=d.rated_torque_nm,
        torque_constant_nm_per_a=d.torque_constant_nm_per_a,
    )  # fmt: skip
    sim = SimulatedCart(slave, config.plant, 0.05, T, d.node_ids, sim_config)
    pair: CanopenDrives | None = None
    try:
        configure_nodes(master, setups_for(config, name, product_code), sim, None, None)
        pair = CanopenDrives(
            master, d.node_ids, d.units(), d.mode, T, d.master_node_id,
            d.master_heartbeat_ms / 1000.0, pump=sim.pump, between=sim.between_cycles,
        )  # fmt: skip
        sim.use_time_source(lambda: pair.t_s if pair is not None else 0.0)
        startup.enable(pair, d.enable_timeout_cycles, Pacer(T, None))
        yield Rig(pair, sim, config)
    finally:
        if pair is not None:
            pair.close()
        sim.close()
        master.shutdown()
        slave.shutdown()


@pytest.mark.parametrize("name", CAN_PROFILES)
def test_each_can_profile_sets_up_holds_and_moves_its_simulated_drive(name: str) -> None:
    with rig(name) as r:
        assert r.drives.enabled
        prof = profile(name)
        node = r.sim.drives[0]
        assert node.mode == prof.mode(MODE_OF[name]).code  # 0x6060 as the profile says
        d = r.config.drives
        quantum_nm = (  # one count of the command object, in N·m
            d.rated_torque_nm / 1000.0 if MODE_OF[name] == "cst"
            else d.torque_constant_nm_per_a / 1000.0
        )  # fmt: skip
        t = 0.0
        x0 = r.sim.cart.x_m
        for _ in range(50):  # hold: zero torque, the cart stays
            fb = r.drives.sync(t)
            assert fb.ok
            r.drives.command(0.0, 0.0)
            t += T
        assert r.sim.cart.x_m == pytest.approx(x0, abs=1e-9)
        tau_nm = 0.0123  # not a whole count of either unit: rounding shows
        for _ in range(100):  # move: the same torque on both motors
            fb = r.drives.sync(t)
            assert fb.ok
            r.drives.command(tau_nm, tau_nm)
            t += T
        for drive in r.sim.drives:  # the unit reached the plant: within one count
            assert abs(drive.torque_nm - tau_nm) <= quantum_nm / 2 + 1e-12
        assert r.sim.cart.x_m > x0 + 1e-6  # it moved forward
        fb = r.drives.sync(t)  # the feedback is the encoders as latched at this SYNC
        assert (fb.counts_a, fb.counts_b) == r.sim.cart.encoder_counts()


def test_epos2_simulated_drive_has_no_cst_and_has_0x2030() -> None:
    with rig("epos2-can") as r:
        od = r.sim.drives[0].node.object_dictionary
        assert 0x2030 in od and 0x6071 not in od and 0x6076 not in od and 0x6072 not in od
        assert not od[0x6502].default & (1 << 9)  # supported modes: no CST


def test_epos4_simulated_drive_has_cst_0x6076_read_only_and_0x3001() -> None:
    with rig("epos4-can") as r:
        od = r.sim.drives[0].node.object_dictionary
        assert 0x6071 in od and 0x2030 not in od and 0x6410 not in od
        assert [od[0x3001][s].name for s in range(1, 6)] == [
            "Nominal current", "Output current limit", "Number of pole pairs",
            "Thermal time constant winding", "Torque constant",
        ]  # fmt: skip
        assert not od[0x6076].writable
        assert od[0x6502].default & (1 << 9)


def test_epos2_refuses_cst_at_the_drive_naming_the_allowed_mode() -> None:
    with pytest.raises(ConfigError, match=r"drives.mode 'cst' .* epos2-can .*allowed: current"):
        DrivesConfig(profile="epos2-can", mode="cst")


def test_wrong_identity_refused_naming_node_expected_and_found_in_hex() -> None:
    """An EPOS2-like product code on the epos4-can set-up: refused before any write."""
    bad = SimDriveConfig(profile="epos4-can", product_code=0x12345678, rated_torque_nm=0.25,
                         torque_constant_nm_per_a=0.025)  # fmt: skip
    with pytest.raises(DriveSetupError) as caught, rig("epos4-can", bad):
        pass
    text = str(caught.value)
    assert text.startswith("node 1: identity check: vendor id 0x000000FB, product code 0x12345678")
    assert "expected vendor id 0x000000FB, product code & 0xFFFF0000 in (0x6A500000" in text
    assert "drives.profile epos4-can" in text


def test_wrong_vendor_refused_with_the_default_profile_naming_both() -> None:
    bad = SimDriveConfig(vendor_id=0x1234)
    with pytest.raises(DriveSetupError) as caught, rig(DEFAULT_PROFILE, bad):
        pass
    assert str(caught.value) == (
        "node 1: identity check: vendor id 0x00001234, product code 0x64400000 found; expected "
        "vendor id 0x000000FB, product code 0x64400000 (drives.profile epos3-can: EPOS3 70/10 "
        "object model on CANopen (dmcd's simulated drives))"
    )


def test_product_code_pins_0x1018_2_exactly() -> None:
    pinned = r"expected vendor id 0x000000FB, product code 0x61500001 \(drives.profile epos4"
    with pytest.raises(DriveSetupError, match=pinned), rig("epos4-can", product_code=0x61500001):
        pass
    with rig("epos4-can", product_code=0x6A500000) as r:  # the simulated drive's own
        assert r.drives.enabled


def test_epos4_rated_torque_that_disagrees_is_refused_naming_the_unit() -> None:
    """The drive's own 0x6076 (µN·m) is 0.25 N·m; the configuration says 0.2 N·m."""
    sim = SimDriveConfig(profile="epos4-can", rated_torque_nm=0.2, torque_constant_nm_per_a=0.025)
    wrong = (r"^node 1: rated torque 0x6076:0 reads 200000 µN·m = 0.2 N·m \(drives.profile "
             r"epos4-can\), drives.rated_torque_nm is 0.25 N·m")  # fmt: skip
    with pytest.raises(DriveSetupError, match=wrong), rig("epos4-can", sim):
        pass


# -- the table -----------------------------------------------------------------------------


def test_unknown_profile_names_the_allowed_ones() -> None:
    with pytest.raises(ConfigError, match=r"must be one of epos3-can, epos3-ethercat, epos4-can, "
                       r"epos2-can, got 'epos5'"):  # fmt: skip
        profile("epos5")


def test_epos3_ethercat_profile_data() -> None:
    p = profile("epos3-ethercat")
    assert p.transport == "ethercat"
    assert (p.identity.vendor_id, p.identity.product_codes) == (0xFB, (0x64400000,))
    assert [m.name for m in p.modes] == ["cst"] and p.modes[0].code == 10
    assert (p.modes[0].target, p.modes[0].actual) == (0x60710010, 0x60770010)
    assert p.rated_torque is not None and (p.rated_torque.index, p.rated_torque.unit_si) == (
        0x2076, 1e-6,
    )  # fmt: skip
    assert not p.rated_torque_written and p.max_torque is None and not p.polarity
    assert not p.heartbeat and not p.simulated


def test_profiles_are_frozen_and_modes_carry_their_objects() -> None:
    p = profile("epos2-can")
    with pytest.raises(AttributeError):
        p.name = "x"  # type: ignore[misc]
    assert [(m.name, m.code, m.target, m.unit) for m in p.modes] == [
        ("current", -3, 0x20300010, "mA")
    ]
    e4 = profile("epos4-can").identity
    assert e4.product_matches(0x61500000) and e4.product_matches(0x6552ABCD)
    assert not e4.product_matches(0x69500000)  # EPOS4 Micro 24/5 EtherCAT: no CAN port


def test_an_ethercat_profile_on_a_can_bus_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"epos3-ethercat is an EtherCAT drive; drives.bus "
                       r"socketcan is CAN \(a profile for it: epos3-can, epos4-can, "
                       r"epos2-can\)"):  # fmt: skip
        DrivesConfig(bus="socketcan", profile="epos3-ethercat")


@pytest.mark.parametrize("name", CAN_PROFILES)
def test_a_can_profile_on_ethercat_is_refused_naming_both(name: str) -> None:
    with pytest.raises(ConfigError, match=rf"^drives.profile {name} is a CAN drive; drives.bus "
                       r"ethercat is EtherCAT \(a profile for it: epos3-ethercat\)$"):  # fmt: skip
        DrivesConfig(bus="ethercat", channel="eth1", profile=name, mode=MODE_OF[name])


def test_the_default_profile_follows_the_bus() -> None:
    """No profile given: epos3-ethercat on ethercat, epos3-can on every other bus (what
    every file without it ran before); a --set of the bus picks the new bus's default,
    a profile given stays as given (and is refused where it does not fit)."""
    assert DrivesConfig().profile == DEFAULT_PROFILE == "epos3-can"
    for bus in ("virtual", "direct", "socketcan", "udp_multicast"):
        channel = "239.74.163.2" if bus == "udp_multicast" else "can0"
        assert DrivesConfig(bus=bus, channel=channel).profile == "epos3-can"
    assert DrivesConfig(bus="ethercat", channel="eth1").profile == "epos3-ethercat"
    moved = apply_overrides(Config(), ["drives.bus=ethercat", "drives.channel=eth1"])
    assert moved.drives.profile == "epos3-ethercat"
    back = apply_overrides(moved, ["drives.bus=virtual"])
    assert back.drives.profile == "epos3-can"
    given = apply_overrides(Config(), ["drives.profile=epos4-can"])
    with pytest.raises(ConfigError, match=r"drives.profile epos4-can is a CAN drive; drives.bus "
                       r"ethercat is EtherCAT"):  # fmt: skip
        apply_overrides(given, ["drives.bus=ethercat", "drives.channel=eth1"])
    text = "drives: {bus: ethercat, channel: eth1}\n"
    assert load_yaml_text(Config, text, source="t").drives.profile == "epos3-ethercat"
    assert to_mapping(moved)["drives"]["profile"] == "epos3-ethercat"  # a plain str
    assert type(to_mapping(moved)["drives"]["profile"]) is str


def test_reversed_polarity_needs_0x607e_in_the_profile() -> None:
    with pytest.raises(ConfigError, match=r"polarity reversed needs 0x607E.*epos2-can"):
        DrivesConfig(profile="epos2-can", mode="current", polarity=("normal", "reversed"))


def test_cart_configs_name_their_profile() -> None:
    """cart.yaml: the seed's cart, two EPOS3 70/10 on EtherCAT; cart-can.yaml: a CAN drive."""
    cart = load_yaml(Config, CONFIG_DIR / "cart.yaml").drives
    can_cart = load_yaml(Config, CONFIG_DIR / "cart-can.yaml").drives
    assert (cart.bus, cart.profile, cart.mode) == ("ethercat", "epos3-ethercat", "cst")
    assert type(cart.profile) is str  # named in the file, not the bus's default
    assert cart.polarity == ("normal", "normal")  # no 0x607E on the real EPOS3
    assert can_cart.bus == "socketcan" and profile(can_cart.profile).transport == "can"
    assert can_cart.profile == "epos4-can"
