"""The ``axes:`` configuration (dmcd.machine_config, dmcd.schema's MachineConfig) and the bus
time of a CAN bus (dmcd.drives.bustime): merge semantics, errors naming the axis and the
key, --set overrides, the cross-axis checks, bus grouping and the bus-time figures."""

from __future__ import annotations

import re
import textwrap
from pathlib import Path

import pytest

from dmcd.config import load_yaml
from dmcd.drives import safety
from dmcd.drives.bustime import (
    HEARTBEAT_BITS,
    PAIR_BITS,
    SYNC_BITS,
    bus_bits_per_period,
    bus_time_s,
    check_bus_time,
    frame_bits,
    pairs_that_fit,
)
from dmcd.drives.epos3 import RPDO1, TPDO1
from dmcd.errors import ConfigError
from dmcd.machine_config import (
    DEFAULT_SOURCE,
    load_machine,
    load_machine_text,
    machine_from_mapping,
    single_axis,
)
from dmcd.schema import (
    CAN_BITRATES_BIT_S,
    AxisConfig,
    Config,
    DrivesConfig,
    MachineConfig,
    MachineSection,
    MoveConfig,
    bus_groups,
    machine_of,
)

CONFIG_DIR = Path(__file__).resolve().parent.parent / "config"

TWO_AXES = """
drives: {bus: virtual, channel: vcan0, node_ids: [1, 2]}
move: {vmax: 0.05, amax: 0.02}
daemon: {soft_min_m: -0.4, soft_max_m: 0.4, socket_path: /tmp/m.sock}
axes:
  - name: x
  - name: y
    drives: {node_ids: [3, 4]}
    move: {vmax: 0.03}
    daemon: {soft_max_m: 0.2}
"""


def load(text: str, overrides: tuple[str, ...] = ()) -> MachineConfig:
    return load_machine_text(textwrap.dedent(text), source="m.yaml", overrides=overrides)


def refused(text: str, overrides: tuple[str, ...] = ()) -> str:
    with pytest.raises(ConfigError) as info:
        load(text, overrides)
    return str(info.value)


# --- single-axis files and the embedded default -------------------------------------------


@pytest.mark.parametrize("path", sorted(CONFIG_DIR.glob("*.yaml")), ids=lambda p: p.name)
def test_every_config_file_loads_as_a_machine(path: Path) -> None:
    mc = load_machine(path)
    assert mc.axes and mc.period_s == mc.base.period_s
    if "axes" not in path.read_text(encoding="utf-8"):  # single-axis: exactly today's Config
        assert mc.names == ("x",)
        assert mc.axes[0].config == load_yaml(Config, path) == mc.base
        assert mc.machine == MachineSection()


def test_embedded_default_is_the_default_config_as_axis_x() -> None:
    mc = load_machine(None)
    assert mc.names == ("x",) and mc.axes[0].config == Config() == mc.base
    assert mc.machine.fault_policy == "all"
    assert load_machine(None, ["move.vmax=0.02"]).axis("x").config.move.vmax == 0.02
    with pytest.raises(ConfigError, match=re.escape(DEFAULT_SOURCE)):
        load_machine(None, ["drives.bitrate=125000"])  # one pair needs 4.1 ms at 125 kbit/s


def test_machine_of_wraps_any_config() -> None:
    config = Config(period_s=2e-3)
    mc = machine_of(config)
    assert mc.names == ("x",) and mc.axis("x").config is config and mc.base is config
    assert single_axis(mc) is config
    with pytest.raises(ConfigError, match=r"unknown axis 'y'; known axes: x"):
        mc.axis("y")


def test_single_axis_file_takes_machine_section_and_axis_x_overrides() -> None:
    mc = load("machine: {fault_policy: axis}\nmove: {vmax: 0.02}\n", ("axes.x.move.amax=0.01",))
    assert mc.machine.fault_policy == "axis"
    assert mc.axes[0].config is mc.base and mc.base.move == MoveConfig(vmax=0.02, amax=0.01)


# --- merge semantics ----------------------------------------------------------------------


def test_top_level_sections_are_deep_merged_defaults() -> None:
    mc = load(TWO_AXES)
    x, y = mc.axis("x").config, mc.axis("y").config
    assert mc.names == ("x", "y")
    assert x.move.vmax == 0.05 and x.move.amax == 0.02  # the defaults, untouched
    assert y.move.vmax == 0.03 and y.move.amax == 0.02  # its key wins, the sibling merges
    assert x.drives.node_ids == (1, 2) and y.drives.node_ids == (3, 4)
    assert y.drives.bus == "virtual" and y.drives.channel == "vcan0"  # merged from the top
    assert x.daemon.soft_max_m == 0.4 and y.daemon.soft_max_m == 0.2
    assert y.daemon.soft_min_m == -0.4
    assert (
        y.daemon.socket_path == x.daemon.socket_path == "/tmp/m.sock" == mc.base.daemon.socket_path
    )
    assert mc.base.move.vmax == 0.05 and mc.base.drives.node_ids == (1, 2)
    assert mc.period_s == x.period_s == y.period_s == 1e-3


def test_lists_are_replaced_not_merged() -> None:
    mc = load(
        """
        split: {weights: [1.0, 2.0, 3.0], derivatives: [0, 1]}
        drives: {channel: a}
        axes:
          - {name: x}
          - {name: y, split: {derivatives: [0]}, drives: {channel: b}}
        """
    )
    assert mc.axis("x").config.split.derivatives == (0, 1)
    assert mc.axis("y").config.split.derivatives == (0,)  # replaced whole, not [0, 1]
    assert mc.axis("y").config.split.weights == (1.0, 2.0, 3.0)


# --- errors naming the axis and the key ---------------------------------------------------


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            "axes:\n  - {name: x}\n  - {name: y, drives: {node_ids: [3, x]}}\n",
            "m.yaml: axes[1] (y): drives.node_ids[1]: expected an integer, got 'x' (str)",
        ),
        (
            "axes:\n  - {name: x}\n  - {name: y, drives: {node_ids: [3, 4, 5]}}\n",
            "m.yaml: axes[1] (y): drives.node_ids: expected a list of 2 items, got 3",
        ),
        (
            "axes:\n  - {name: x, move: {vmax: -1}}\n",
            "m.yaml: axes[0] (x): move.vmax must be a finite number > 0 m/s, got -1.0",
        ),
        (
            "axes:\n  - {name: x, mvoe: {vmax: 1}}\n",
            "m.yaml: axes[0] (x): mvoe: unknown key; known keys here: name, move, controller, "
            "split, observer, drives, plant, simulation, daemon, supervisor, identify; did you "
            "mean move?",
        ),
        (
            "axes:\n  - {name: x}\n  - {name: y, period_s: 0.002}\n",
            "m.yaml: axes[1] (y): period_s: machine-wide: set it at the top level",
        ),
        (
            "axes:\n  - {name: x, machine: {fault_policy: axis}}\n",
            "m.yaml: axes[0] (x): machine: machine-wide: set it at the top level",
        ),
        (
            "axes:\n  - {name: x, daemon: {socket_path: /tmp/x.sock}}\n",
            "m.yaml: axes[0] (x): daemon.socket_path: machine-wide (one daemon serves every "
            "axis): set it at the top level; per axis: daemon.soft_min_m, daemon.soft_max_m, "
            "daemon.start_position_m, daemon.homed_at_start",
        ),
        (
            "axes:\n  - {name: x, daemon: {soft_mni_m: 0}}\n",
            "m.yaml: axes[0] (x): daemon.soft_mni_m: unknown key; known keys here: soft_min_m, "
            "soft_max_m, start_position_m, homed_at_start; did you mean soft_min_m?",
        ),
        (
            "axes:\n  - {name: x, daemon: {soft_min_m: 2}}\n",
            "m.yaml: axes[0] (x): daemon.soft_min_m (2.0) must be below soft_max_m (1.0)",
        ),
        ("axes:\n  - {drives: {}}\n", "m.yaml: axes[0]: name is required (e.g. name: x)"),
        (
            "axes:\n  - {name: X}\n",
            "m.yaml: axes[0]: name: expected 1 to 16 of a-z, 0-9, _ starting with a letter, "
            "got 'X'",
        ),
        ("axes: []\n", "m.yaml: axes: expected a non-empty list of axes, got []"),
        ("axes:\n  - 3\n", "m.yaml: axes[0]: expected a mapping with name and sections, got 3"),
        (
            "axes:\n  - {name: x}\n  - {name: y, drives: {node_ids: [3, 4]}}\n"
            "  - {name: x, drives: {node_ids: [5, 6]}}\n",
            "m.yaml: axes[2] (x): name: 'x' is already axes[0]'s; names must be unique",
        ),
        (
            "axis:\n  - {name: x}\n",
            "m.yaml: axis: unknown key; known keys here: period_s, move, controller, split, "
            "observer, drives, plant, simulation, daemon, supervisor, identify, machine, axes; "
            "did you mean axes?",
        ),
        (
            "machine: {fault_policy: some}\n",
            "m.yaml: machine.fault_policy: expected one of 'all', 'axis', got 'some' (str)",
        ),
    ],
)
def test_errors_name_the_axis_and_the_key(text: str, message: str) -> None:
    assert refused(text) == message


def test_error_after_the_merge_names_the_axis() -> None:
    # top-level split.eps_bw 0.5 is valid with the default 0.5 N·m; y's 0.2 N·m makes it too big
    text = (
        "split: {eps_bw: 0.5}\naxes:\n  - {name: x}\n"
        "  - {name: y, drives: {torque_max_nm: 0.2, node_ids: [3, 4]}}\n"
    )
    assert refused(text).startswith(
        "m.yaml: axes[1] (y): split.eps_bw must be < 2·drives.torque_max_nm = 0.4 N·m"
    )


def test_errors_in_the_defaults_name_the_top_level_key() -> None:
    assert refused("drives: {node_ids: [1, 1]}\naxes:\n  - {name: x}\n").startswith(
        "m.yaml: drives.node_ids (1, 1) and master_node_id 127 must be three different"
    )


def test_file_errors_name_the_file(tmp_path: Path) -> None:
    path = tmp_path / "three.yaml"
    path.write_text("axes:\n  - {name: x}\n  - {name: y, drives: {node_ids: [3]}}\n")
    with pytest.raises(ConfigError, match=rf"^{re.escape(str(path))}: axes\[1\] \(y\): drives"):
        load_machine(path)
    with pytest.raises(ConfigError, match="no such configuration file"):
        load_machine(tmp_path / "missing.yaml")
    path.write_text("axes:\n  - {name: x}\n  - {name: x}\naxes: []\n")
    with pytest.raises(ConfigError, match=r"duplicate key 'axes'"):
        load_machine(path)


# --- cross-axis checks --------------------------------------------------------------------


@pytest.mark.parametrize(
    ("axes", "message"),
    [
        (
            "  - {name: x}\n  - {name: y}\n",
            "m.yaml: axes x, y share bus virtual can0: drives.node_ids: node 1 is both x's and "
            "y's; node ids must be unique on a bus",
        ),
        (
            "  - {name: x}\n  - {name: y, drives: {node_ids: [3, 4], bitrate: 500000}}\n",
            "m.yaml: axes x, y share bus virtual can0: drives.bitrate differs (x: 1000000, "
            "y: 500000); the axes on one bus must agree on it (one master, one bit rate per bus)",
        ),
        (
            "  - {name: x}\n  - {name: y, drives: {node_ids: [3, 4], master_node_id: 100}}\n",
            "m.yaml: axes x, y share bus virtual can0: drives.master_node_id differs (x: 127, "
            "y: 100); the axes on one bus must agree on it (one master, one bit rate per bus)",
        ),
        (
            # the master's id is x's and y's (they agree on it) and y's drive's: y's own check
            "  - {name: x, drives: {master_node_id: 3}}\n"
            "  - {name: y, drives: {node_ids: [3, 4], master_node_id: 3}}\n",
            "m.yaml: axes[1] (y): drives.node_ids (3, 4) and master_node_id 3 must be three "
            "different CANopen node ids in 1..127",
        ),
        (
            "  - {name: x, drives: {master_node_id: 3}}\n"
            "  - {name: y, drives: {node_ids: [3, 4], master_node_id: 5}}\n",
            "m.yaml: axes x, y share bus virtual can0: drives.master_node_id differs (x: 3, "
            "y: 5); the axes on one bus must agree on it (one master, one bit rate per bus)",
        ),
        (
            "  - {name: x, drives: {master_node_id: 3}}\n"
            "  - {name: y, drives: {node_ids: [4, 5], master_node_id: 3}}\n"
            "  - {name: z, drives: {node_ids: [3, 6], channel: other}}\n",
            None,  # the master's id is a drive's on another bus only: allowed
        ),
        (
            "  - {name: x, drives: {node_ids: [1, 2]}}\n"
            "  - {name: y, drives: {node_ids: [1, 2], bus: socketcan}}\n",
            None,  # the same channel name on another kind of bus is another bus
        ),
        (
            "  - {name: x, drives: {bus: direct}}\n  - {name: y, drives: {node_ids: [3, 4]}}\n",
            "m.yaml: axes x (drives.bus: direct) and y (drives.bus: virtual): a direct axis (the "
            "plant in memory, no bus) cannot share a machine with CAN buses; make every axis "
            "direct or none",
        ),
        (
            "  - {name: x}\n  - {name: y, drives: {node_ids: [3, 4], master_heartbeat_ms: 50}}\n",
            "m.yaml: axes x, y share bus virtual can0: drives.master_heartbeat_ms differs (x: 100, "
            "y: 50); the axes on one bus must agree on it (one master, one bit rate per bus)",
        ),
    ],
)
def test_cross_axis_checks(axes: str, message: str | None) -> None:
    text = "axes:\n" + axes
    if message is None:
        load(text)
    else:
        assert refused(text) == message


def test_direct_axes_may_share_a_machine() -> None:
    mc = load(
        "drives: {bus: direct, torque_delay_cycles: 0}\naxes:\n  - {name: a}\n  - {name: b}\n"
    )
    assert bus_groups(mc) == {("direct", "a"): ["a"], ("direct", "b"): ["b"]}
    check_bus_time(mc)  # never applied to direct


def test_machine_config_refuses_what_the_loader_cannot_make() -> None:
    with pytest.raises(ConfigError, match="axes must be a non-empty list"):
        MachineConfig(base=Config(), axes=())
    with pytest.raises(ConfigError, match=r"name must be 1 to 16 .*got 'Y'"):
        AxisConfig("Y", Config())
    with pytest.raises(
        ConfigError,
        match=r"axes\[0\] \(x\): period_s \(0.002\) differs from the machine's \(0.001\): "
        "period_s is machine-wide",
    ):
        MachineConfig(base=Config(), axes=(AxisConfig("x", Config(period_s=2e-3)),))
    with pytest.raises(ConfigError, match=r"axes\[1\] \(x\): name 'x' is already axes\[0\]'s"):
        MachineConfig(base=Config(), axes=(AxisConfig("x", Config()),) * 2)
    with pytest.raises(ConfigError, match="fault_policy must be all or axis"):
        MachineSection(fault_policy="some")  # type: ignore[arg-type]


# --- --set overrides ----------------------------------------------------------------------


def test_override_of_one_axis() -> None:
    mc = load(TWO_AXES, ("axes.y.drives.channel=vcan1", "axes.y.drives.node_ids=1,2"))
    assert mc.axis("y").config.drives.channel == "vcan1"
    assert mc.axis("y").config.drives.node_ids == (1, 2)  # another bus now: allowed
    assert mc.axis("x").config.drives.channel == "vcan0" and mc.base.drives.channel == "vcan0"


def test_top_level_override_is_a_default_an_entry_keeps_its_own() -> None:
    mc = load(TWO_AXES, ("move.vmax=0.01", "move.jmax=0.05", "daemon.soft_max_m=0.3"))
    x, y = mc.axis("x").config, mc.axis("y").config
    assert mc.base.move.vmax == x.move.vmax == 0.01
    assert y.move.vmax == 0.03  # y's entry sets move.vmax: it keeps its own
    assert x.move.jmax == y.move.jmax == 0.05  # nobody sets jmax: everyone takes it
    assert x.daemon.soft_max_m == 0.3 and y.daemon.soft_max_m == 0.2


def test_axis_override_beats_entry_and_top_level_override_in_any_order() -> None:
    for items in (
        ("axes.y.move.vmax=0.02", "move.vmax=0.01"),
        ("move.vmax=0.01", "axes.y.move.vmax=0.02"),
    ):
        mc = load(TWO_AXES, items)
        assert mc.axis("y").config.move.vmax == 0.02 and mc.axis("x").config.move.vmax == 0.01


def test_machine_wide_override_reaches_every_axis() -> None:
    mc = load(TWO_AXES, ("period_s=0.002", "daemon.fifo_priority=0", "machine.fault_policy=axis"))
    assert mc.period_s == 0.002 and all(a.config.period_s == 0.002 for a in mc.axes)
    assert all(a.config.daemon.fifo_priority == 0 for a in mc.axes)
    assert mc.machine.fault_policy == "axis"


@pytest.mark.parametrize(
    ("item", "message"),
    [
        ("axes.w.move.vmax=1", "--set: axes.w.move.vmax: unknown axis; known axes: x, y"),
        ("axes.y=1", "--set: axes.y: expected axes.<name>.<section>.<key>=value"),
        (
            "axes.y.period_s=0.002",
            "--set: axes.y.period_s: machine-wide: set it at the top level (--set period_s=0.002)",
        ),
        (
            "axes.y.daemon.socket_path=/x",
            "--set: axes.y.daemon.socket_path: machine-wide: set it at the top level "
            "(--set daemon.socket_path=/x)",
        ),
        (
            "axes.y.drives.node_ids=1,x",
            "--set: axes[1] (y): drives.node_ids[1]: expected an integer, got 'x'",
        ),
        (
            "axes.y.drives.nodes=1,2",
            "--set: axes[1] (y): drives.nodes: unknown key; known keys here: bus, channel, "
            "bitrate, rx_timeout_s, max_missed_feedback, node_ids, master_node_id, mode, "
            "torque_constant_nm_per_a, master_heartbeat_ms, drive_heartbeat_ms, "
            "heartbeat_timeout_ms, abort_connection, sdo_timeout_s, enable_timeout_cycles, "
            "gear_ratio, pinion_radius_m, encoder_counts_per_turn, torque_max_nm, "
            "rated_torque_nm, current_limit_a, polarity, torque_delay_cycles, "
            "linear_scale_resolution_m, profile, product_code; did you mean node_ids?",
        ),
        (
            "machine.fault_policy=some",
            "--set: machine.fault_policy: expected one of 'all', 'axis', got 'some'",
        ),
        (
            "move.vmx=1",
            "--set: move.vmx: unknown key; known keys here: profile, vmax, amax, jmax, smax; "
            "did you mean vmax?",
        ),
        # x takes the top-level node ids (it sets none itself): now y's
        (
            "drives.node_ids=3,4",
            "m.yaml: axes x, y share bus virtual vcan0: drives.node_ids: node 3 is both x's "
            "and y's; node ids must be unique on a bus",
        ),
    ],
)
def test_override_errors(item: str, message: str) -> None:
    assert refused(TWO_AXES, (item,)) == message


def test_override_error_found_only_in_one_axis_names_it() -> None:
    text = "axes:\n  - {name: x}\n  - {name: y, drives: {torque_max_nm: 0.2, node_ids: [3, 4]}}\n"
    assert refused(text, ("split.eps_bw=0.5",)).startswith(
        "--set: axes[1] (y): split.eps_bw must be < 2·drives.torque_max_nm = 0.4 N·m"
    )


# --- bus grouping -------------------------------------------------------------------------


def test_bus_groups_in_axis_order() -> None:
    mc = load(
        """
        drives: {bus: virtual, channel: vcan0}
        axes:
          - {name: b, drives: {node_ids: [1, 2]}}
          - {name: a, drives: {channel: vcan1, node_ids: [1, 2]}}
          - {name: c, drives: {node_ids: [3, 4]}}
          - {name: d, drives: {bus: socketcan, channel: vcan0, node_ids: [1, 2]}}
        """
    )
    assert bus_groups(mc) == {
        ("virtual", "vcan0"): ["b", "c"],
        ("virtual", "vcan1"): ["a"],
        ("socketcan", "vcan0"): ["d"],
    }
    assert list(bus_groups(mc)) == [
        ("virtual", "vcan0"),
        ("virtual", "vcan1"),
        ("socketcan", "vcan0"),
    ]


def test_sim_3axis_structure() -> None:
    mc = load_machine(CONFIG_DIR / "sim-3axis.yaml")
    assert mc.names == ("x", "y", "z") and mc.machine.fault_policy == "all"
    assert bus_groups(mc) == {("virtual", "vcan0"): ["x", "y"], ("virtual", "vcan1"): ["z"]}
    ids = {a.name: a.config.drives.node_ids for a in mc.axes}
    assert ids == {"x": (1, 2), "y": (3, 4), "z": (5, 6)}
    assert all(a.config.drives.bus == "virtual" for a in mc.axes)
    vmax = {a.name: a.config.move.vmax for a in mc.axes}
    assert vmax["z"] < vmax["y"] < vmax["x"]  # a synchronised move is stretched to z's time
    limits = {(a.config.daemon.soft_min_m, a.config.daemon.soft_max_m) for a in mc.axes}
    assert len(limits) == 3  # soft limits per axis
    starts = {a.name: a.config.daemon.start_position_m for a in mc.axes}
    assert starts == {"x": 0.0, "y": 0.05, "z": -0.05}
    for a in mc.axes:
        assert (
            a.config.daemon.soft_min_m
            < a.config.daemon.start_position_m
            < a.config.daemon.soft_max_m
        )
        # everything else is the simulated reference cart of config/sim.yaml
        assert a.config.controller == Config().controller and a.config.plant == Config().plant
    assert mc.base == Config(drives=DrivesConfig(channel="vcan0"))
    assert load_yaml(Config, CONFIG_DIR / "sim.yaml") == Config()
    with pytest.raises(ConfigError, match=r"bus virtual vcan0 \(axes x, y, z\)"):
        load_machine(CONFIG_DIR / "sim-3axis.yaml", ["axes.z.drives.channel=vcan0"])


# --- bus time ------------------------------------------------------------------------------


def test_frame_bits_by_hand() -> None:
    # 47 + 8n + floor((34 + 8n - 1) / 4): SYNC, RPDO1 (4 bytes), TPDO1 (8 bytes), heartbeat
    assert [frame_bits(n) for n in (0, 1, 4, 8)] == [55, 65, 95, 135]
    assert (TPDO1.size, RPDO1.size) == (8, 4)
    assert SYNC_BITS == 55 and HEARTBEAT_BITS == 65 and PAIR_BITS == 460
    for n in range(9):  # the same worst case as dmcd.drives.safety's bus figures
        assert frame_bits(n) == safety.frame_bits(n)[1]
    with pytest.raises(ValueError, match=r"dlc must be 0\.\.8"):
        frame_bits(9)


def test_two_pairs_fit_1khz_at_1mbit_three_do_not() -> None:
    # 55 + 0.65 (master's heartbeat every 100 ms) + n × (460 + 1.3) bits at 1 µs a bit
    assert bus_time_s(2, 1_000_000, 1e-3) == pytest.approx(516.95e-6)
    assert bus_time_s(4, 1_000_000, 1e-3) == pytest.approx(978.25e-6)
    assert bus_time_s(4, 1_000_000, 1e-3) <= 1e-3
    assert bus_time_s(6, 1_000_000, 1e-3) == pytest.approx(1439.55e-6)
    assert bus_time_s(6, 1_000_000, 1e-3) > 1e-3
    assert pairs_that_fit(1_000_000, 1e-3) == 2
    # the master's heartbeat every 2 ms (config/cart-can.yaml) costs 32.5 bits: only one pair fits
    assert bus_time_s(4, 1_000_000, 1e-3, master_heartbeat_ms=2) == pytest.approx(1010.1e-6)
    assert pairs_that_fit(1_000_000, 1e-3, master_heartbeat_ms=2) == 1
    assert pairs_that_fit(500_000, 1e-3) == 0 and pairs_that_fit(500_000, 2e-3) == 2
    assert pairs_that_fit(1_000_000, 5e-3) == 10
    assert bus_bits_per_period(2, 1e-3, drive_heartbeat_ms=[10, 100]) == pytest.approx(
        55 + 460 + 0.65 + 6.5 + 0.65
    )
    with pytest.raises(ValueError, match="3 periods for 2 drives"):
        bus_bits_per_period(2, 1e-3, drive_heartbeat_ms=[1, 2, 3])


def three_on_one_bus(bus: str, channel: str) -> MachineConfig:
    return machine_from_mapping(
        {
            "drives": {"bus": bus, "channel": channel},
            "axes": [
                {"name": "x", "drives": {"node_ids": [1, 2]}},
                {"name": "y", "drives": {"node_ids": [3, 4]}},
                {"name": "z", "drives": {"node_ids": [5, 6]}},
            ],
        }
    )


@pytest.mark.parametrize(
    ("bus", "channel"),
    [("virtual", "vcan0"), ("socketcan", "can0"), ("udp_multicast", "239.74.163.2")],
)
def test_check_bus_time_refuses_three_pairs_on_a_can_bus(bus: str, channel: str) -> None:
    mc = three_on_one_bus(bus, channel)  # machine_from_mapping: no bus-time check yet
    with pytest.raises(ConfigError) as info:
        check_bus_time(mc)
    assert str(info.value) == (
        f"bus {bus} {channel} (axes x, y, z): 1.44 ms of PDO traffic per 1 ms period at "
        "1 Mbit/s (3 pairs; at most 2 fit): put some axes on another drives.channel, or raise "
        "drives.bitrate or period_s"
    )


def test_load_machine_refuses_at_set_up_naming_the_file() -> None:
    text = "axes:\n" + "".join(
        f"  - {{name: {n}, drives: {{node_ids: [{2 * i + 1}, {2 * i + 2}]}}}}\n"
        for i, n in enumerate("xyz")
    )
    assert refused(text).startswith("m.yaml: bus virtual can0 (axes x, y, z): 1.44 ms")
    assert load(text, ("period_s=0.002",)).names == ("x", "y", "z")  # 1.44 ms of 2 ms
    assert refused(text, ("drives.bitrate=500000", "period_s=0.002")).startswith(
        "m.yaml: bus virtual can0 (axes x, y, z): 2.89 ms of PDO traffic per 2 ms period at "
        "500 kbit/s (3 pairs; at most 2 fit)"
    )
    assert refused(text[: text.index("  - {name: y")], ("drives.bitrate=250000",)) == (
        "m.yaml: bus virtual can0 (axes x): 2.07 ms of PDO traffic per 1 ms period at "
        "250 kbit/s (1 pair; none fits): put some axes on another drives.channel, or raise "
        "drives.bitrate or period_s"
    )


def test_bus_time_never_applies_to_direct() -> None:
    check_bus_time(
        load(
            "drives: {bus: direct, torque_delay_cycles: 0, bitrate: 10000}\naxes:\n  - {name: x}\n"
        )
    )


def test_bitrate_is_a_cia301_rate() -> None:
    assert DrivesConfig().bitrate == 1_000_000
    assert CAN_BITRATES_BIT_S == (
        10_000,
        20_000,
        50_000,
        125_000,
        250_000,
        500_000,
        800_000,
        1_000_000,
    )
    for rate in CAN_BITRATES_BIT_S:
        assert DrivesConfig(bitrate=rate).bitrate == rate
    assert refused("drives: {bitrate: 1000001}\n") == (
        "m.yaml: drives.bitrate must be one of the CiA 301 bit rates 10000, 20000, 50000, "
        "125000, 250000, 500000, 800000, 1000000 bit/s, got 1000001"
    )
    assert refused("drives: {bitrate: 1000000.0}\n").startswith(
        "m.yaml: drives.bitrate: expected an integer, got 1000000.0 (float)"
    )


def test_config_readme_example_loads() -> None:
    text = (CONFIG_DIR / "README.md").read_text(encoding="utf-8")
    block = re.search(r"```yaml\n(.*?)```", text, re.S)
    assert block is not None
    mc = load_machine_text(block.group(1), source="config/README.md")
    assert mc.names == ("x", "y") and mc.axis("y").config.move.vmax == 0.03
    assert mc.axis("y").config.move.amax == mc.axis("x").config.move.amax
    assert bus_groups(mc) == {("virtual", "vcan0"): ["x", "y"]}
