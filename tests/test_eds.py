"""The EPOS3 EDS: canopen parses it for any node id, every object dmcd uses has the type,
access and default the facts give, and a LocalNode built from it answers SDO on a
virtual bus."""

from __future__ import annotations

import configparser
import importlib.resources
import itertools
import os
import pathlib
from collections.abc import Iterator

import canopen
import pytest
from canopen.objectdictionary import ODArray, ODRecord, ODVariable, datatypes
from canopen.sdo.base import SdoVariable

from dmcd.drives import eds as eds_module
from dmcd.drives.eds import eds_path, load_od
from dmcd.errors import ConfigError

REPO = pathlib.Path(__file__).resolve().parents[1]
REPO_EDS = REPO / "eds" / "epos3.eds"

I8, I16, I32 = datatypes.INTEGER8, datatypes.INTEGER16, datatypes.INTEGER32
U8, U16, U32 = datatypes.UNSIGNED8, datatypes.UNSIGNED16, datatypes.UNSIGNED32
VS = datatypes.VISIBLE_STRING

# (index, sub, data type, access, PDO-mappable, default for node 1 or None = any)
OBJECTS = [
    (0x1000, 0, U32, "ro", False, 0x00020192),
    (0x1001, 0, U8, "ro", False, 0),
    (0x1003, 0, U8, "rw", False, 0),
    *[(0x1003, s, U32, "ro", False, 0) for s in range(1, 9)],
    (0x1005, 0, U32, "rw", False, 0x80),
    (0x1006, 0, U32, "rw", False, 0),
    (0x1008, 0, VS, "const", False, None),
    (0x1014, 0, U32, "rw", False, 0x81),
    (0x1016, 0, U8, "ro", False, 1),
    (0x1016, 1, U32, "rw", False, 0),
    (0x1017, 0, U16, "rw", False, 0),
    (0x1018, 1, U32, "ro", False, 0xFB),
    (0x1018, 2, U32, "ro", False, None),
    (0x1018, 3, U32, "ro", False, None),
    (0x1018, 4, U32, "ro", False, None),
    (0x2027, 0, I16, "ro", False, None),
    (0x2028, 0, I32, "ro", False, None),
    (0x2030, 0, I16, "rw", True, 0),
    (0x2210, 1, U32, "rw", False, 2048),
    (0x2210, 2, U16, "rw", False, None),
    (0x6007, 0, I16, "rw", False, 1),
    (0x603F, 0, U16, "ro", False, None),
    (0x6040, 0, U16, "rw", True, None),
    (0x6041, 0, U16, "ro", True, None),
    (0x605A, 0, I16, "rw", False, 2),
    (0x6060, 0, I8, "rw", True, None),
    (0x6061, 0, I8, "ro", True, None),
    (0x6064, 0, I32, "ro", True, None),
    (0x6065, 0, U32, "rw", False, None),
    (0x606C, 0, I32, "ro", True, None),
    (0x6071, 0, I16, "rw", True, 0),
    (0x6072, 0, U16, "rw", False, 1000),
    (0x6076, 0, U32, "rw", False, None),
    (0x6077, 0, I16, "ro", True, None),
    (0x6078, 0, I16, "ro", True, None),
    (0x6410, 1, U16, "rw", False, None),
    (0x6410, 2, U16, "rw", False, None),
    (0x6410, 3, U8, "rw", False, None),
    (0x6410, 4, U32, "rw", False, None),
    (0x6410, 5, U16, "rw", False, None),
    (0x6410, 6, U32, "rw", False, None),
    (0x6502, 0, U32, "ro", False, None),
]

_channels = itertools.count()


def unique_channel(name: str) -> str:
    """A virtual-bus channel no other test (or xdist worker) shares."""
    return f"dmcd-test-eds-{name}-{os.getpid()}-{next(_channels)}"


def entry(od: canopen.ObjectDictionary, index: int, sub: int = 0) -> ODVariable:
    """The variable at ``index:sub`` (sub 0 of a plain VAR), typed for the tests."""
    obj = od[index]
    if isinstance(obj, ODVariable):
        assert sub == 0
        return obj
    assert sub in obj, f"0x{index:04X}:{sub} missing"
    var = obj[sub]
    assert isinstance(var, ODVariable)
    return var


def default(od: canopen.ObjectDictionary, index: int, sub: int = 0) -> int:
    """The integer default of ``index:sub`` as parsed for the dictionary's node id."""
    value = entry(od, index, sub).default
    assert isinstance(value, int), f"0x{index:04X}:{sub} has no integer default: {value!r}"
    return value


def group(od: canopen.ObjectDictionary, index: int) -> ODRecord | ODArray:
    obj = od[index]
    assert isinstance(obj, ODRecord | ODArray), hex(index)
    return obj


def sdo(
    node: canopen.RemoteNode | canopen.LocalNode, index: int, sub: int | None = None
) -> SdoVariable:
    """The SDO variable of a node (over the bus for a remote one), typed for the tests."""
    obj = node.sdo[index]
    if sub is not None:
        assert not isinstance(obj, SdoVariable)
        obj = obj[sub]
    assert isinstance(obj, SdoVariable)
    return obj


@pytest.fixture(scope="module")
def od1() -> canopen.ObjectDictionary:
    return load_od(1)


# --- parsing --------------------------------------------------------------------------


@pytest.mark.parametrize("node_id", [1, 2, 127])
def test_parses_and_cob_ids_resolve(node_id: int) -> None:
    """$NODEID COB-IDs resolve for the node id given at parse time, by every entry point."""
    n = node_id
    ods = [
        load_od(n),
        canopen.import_od(str(REPO_EDS), n),
        canopen.RemoteNode(n, str(eds_path())).object_dictionary,
    ]
    for od in ods:
        assert [default(od, 0x1800 + i, 1) for i in range(4)] == [
            0x180 + n,
            0x280 + n,
            0x380 + n,
            0x480 + n,
        ]
        assert [default(od, 0x1400 + i, 1) for i in range(4)] == [
            0x200 + n,
            0x300 + n,
            0x400 + n,
            0x500 + n,
        ]
        assert default(od, 0x1014) == 0x80 + n
        assert entry(od, 0x1014).relative
        assert default(od, 0x1005) == 0x80
        assert not entry(od, 0x1005).relative


def test_cob_ids_for_nodes_1_and_2(od1: canopen.ObjectDictionary) -> None:
    """The two drives of the cart, spelled out."""
    od2 = load_od(2)
    assert default(od1, 0x1800, 1) == 0x181
    assert default(od2, 0x1800, 1) == 0x182
    assert default(od1, 0x1400, 1) == 0x201
    assert default(od1, 0x1014) == 0x81
    node = canopen.RemoteNode(1, od1)
    assert (node.sdo.rx_cobid, node.sdo.tx_cobid) == (0x601, 0x581)
    local = canopen.LocalNode(2, od2)
    assert (local.sdo.rx_cobid, local.sdo.tx_cobid) == (0x602, 0x582)
    assert local.emcy.cob_id == 0x82


def test_without_node_id_cob_ids_do_not_resolve() -> None:
    """The canopen pitfall load_od exists for: no node id at parse time, no COB-ID."""
    od = canopen.import_od(str(REPO_EDS))
    assert entry(od, 0x1800, 1).default is None
    assert getattr(entry(od, 0x1800, 1), "default_raw", None) == "$NODEID+0x180"


@pytest.mark.parametrize(
    ("index", "sub", "data_type", "access", "pdo", "default"),
    OBJECTS,
    ids=[f"{i:04X}sub{s}" for i, s, *_ in OBJECTS],
)
def test_object_types(
    od1: canopen.ObjectDictionary,
    index: int,
    sub: int,
    data_type: int,
    access: str,
    pdo: bool,
    default: int | None,
) -> None:
    """Data type, access type and PDO mappability of every object the issue lists."""
    var = entry(od1, index, sub)
    assert var.data_type == data_type
    assert var.access_type == access
    assert var.pdo_mappable is pdo
    assert var.default is not None, "every entry has a default (LocalNode serves it)"
    if default is not None:
        assert var.default == default


def test_object_kinds(od1: canopen.ObjectDictionary) -> None:
    """ARRAY for the error history and the heartbeat consumer, RECORD for the rest."""
    assert isinstance(od1[0x1003], ODArray)
    assert isinstance(od1[0x1016], ODArray)
    for index in (0x1018, 0x2210, 0x6410, *range(0x1400, 0x1404), *range(0x1800, 0x1804)):
        assert isinstance(od1[index], ODRecord), hex(index)
    for index in (*range(0x1600, 0x1604), *range(0x1A00, 0x1A04)):
        assert isinstance(od1[index], ODRecord), hex(index)
    assert getattr(entry(od1, 0x1008), "default", None) == "EPOS3 70/10"


def test_device_info(od1: canopen.ObjectDictionary) -> None:
    info = od1.device_information
    assert info.vendor_name == "maxon motor ag"
    assert info.vendor_number == 0xFB
    assert info.product_name == "EPOS3 70/10 (dmcd model)"
    assert info.allowed_baudrates == {k * 1000 for k in (20, 50, 125, 250, 500, 800, 1000)}
    assert (info.nr_of_RXPDO, info.nr_of_TXPDO) == (4, 4)


# --- PDOs -----------------------------------------------------------------------------


def mapping(od: canopen.ObjectDictionary, index: int) -> list[tuple[int, int, int]]:
    """The default (index, sub, bits) entries of a mapping record."""
    values = [default(od, index, s) for s in range(1, default(od, index, 0) + 1)]
    return [(v >> 16, (v >> 8) & 0xFF, v & 0xFF) for v in values]


def test_all_pdo_objects_exist(od1: canopen.ObjectDictionary) -> None:
    """4 RPDO and 4 TPDO communication and mapping records with the CiA 301 sub-indices."""
    for i in range(4):
        assert sorted(group(od1, 0x1400 + i)) == [0, 1, 2]
        assert default(od1, 0x1400 + i, 0) == 2
        assert default(od1, 0x1400 + i, 2) == 255
        assert sorted(group(od1, 0x1800 + i)) == [0, 1, 2, 3, 5]
        assert default(od1, 0x1800 + i, 0) == 5
        for sub, data_type in ((1, U32), (2, U8), (3, U16), (5, U16)):
            var = entry(od1, 0x1800 + i, sub)
            assert (var.data_type, var.access_type) == (data_type, "rw")
        for base in (0x1600, 0x1A00):
            assert sorted(group(od1, base + i)) == list(range(9))
            sub0 = entry(od1, base + i, 0)
            assert (sub0.data_type, sub0.access_type) == (U8, "rw")
            for sub in range(1, 9):
                var = entry(od1, base + i, sub)
                assert (var.data_type, var.access_type) == (U32, "rw")


def test_default_mappings_are_valid_and_need_disabling(od1: canopen.ObjectDictionary) -> None:
    """Every default mapping names a mappable object of the right size and fits 8 bytes;
    all eight PDOs are valid and every RPDO carries the controlword, so disabling the unused
    ones is a real step for the master."""
    for base in (0x1600, 0x1A00):
        for i in range(4):
            entries = mapping(od1, base + i)
            assert entries
            assert sum(bits for *_, bits in entries) <= 64
            for index, sub, bits in entries:
                var = entry(od1, index, sub)
                assert var.pdo_mappable, hex(index)
                assert len(var) == bits, hex(index)
    for i in range(4):
        assert (0x6040, 0, 16) in mapping(od1, 0x1600 + i)
        assert (0x6041, 0, 16) in mapping(od1, 0x1A00 + i)
        assert not default(od1, 0x1400 + i, 1) & 0x80000000
        assert not default(od1, 0x1800 + i, 1) & 0x80000000
    assert mapping(od1, 0x1600) == [(0x6040, 0, 16)]
    assert mapping(od1, 0x1A00) == [(0x6041, 0, 16)]


def test_canopen_reads_the_default_pdo_maps(od1: canopen.ObjectDictionary) -> None:
    """canopen's own PDO machinery accepts the records (read from the dictionary)."""
    network = canopen.Network()  # never connected: subscribe only registers callbacks
    node = network.add_node(1, od1)
    node.tpdo.read(from_od=True)  # type: ignore[no-untyped-call]
    node.rpdo.read(from_od=True)  # type: ignore[no-untyped-call]
    assert node.tpdo[1].cob_id == 0x181
    assert node.tpdo[1].enabled
    assert [v.index for v in node.tpdo[3].map] == [0x6041, 0x6064]
    assert [v.index for v in node.rpdo[3].map] == [0x6040, 0x6071]
    assert node.rpdo[4].cob_id == 0x501


# --- the file -------------------------------------------------------------------------


def test_eds_path_is_the_repo_file() -> None:
    path = eds_path()
    assert path.is_file()
    assert path.read_bytes() == REPO_EDS.read_bytes()


def test_eds_path_falls_back_to_the_repo_file(
    monkeypatch: pytest.MonkeyPatch, tmp_path: pathlib.Path
) -> None:
    """Without the packaged copy the source tree's file is used; without both, an error."""
    monkeypatch.setattr(importlib.resources, "files", lambda _package: tmp_path)
    assert eds_path() == eds_module._REPO_EDS
    monkeypatch.setattr(eds_module, "_REPO_EDS", tmp_path / "missing.eds")
    with pytest.raises(FileNotFoundError, match="EPOS3 EDS not found"):
        eds_path()


def test_packaged_copy_is_a_relative_symlink() -> None:
    link = REPO / "dmcd" / "data" / "epos3.eds"
    assert link.is_symlink()
    assert os.readlink(link) == "../../eds/epos3.eds"
    assert link.resolve() == REPO_EDS.resolve()


def test_object_lists_match_the_sections() -> None:
    """canopen ignores the object lists; keep them honest so other tools see the same."""
    eds = configparser.RawConfigParser(inline_comment_prefixes=(";",))
    eds.optionxform = str  # type: ignore[assignment,method-assign]
    eds.read(REPO_EDS, encoding="ascii")
    sections = {int(s, 16) for s in eds.sections() if len(s) == 4 and s.isalnum()}
    listed: dict[str, set[int]] = {}
    for name in ("MandatoryObjects", "OptionalObjects", "ManufacturerObjects"):
        count = int(eds.get(name, "SupportedObjects"))
        listed[name] = {int(eds.get(name, str(k)), 0) for k in range(1, count + 1)}
        assert len(listed[name]) == count
    assert listed["MandatoryObjects"] == {0x1000, 0x1001, 0x1018}
    assert all(0x2000 <= i < 0x6000 for i in listed["ManufacturerObjects"])
    assert set().union(*listed.values()) == sections
    assert sum(len(v) for v in listed.values()) == len(sections)
    for section in eds.sections():
        if len(section) == 4 and eds.has_option(section, "SubNumber"):
            subs = [s for s in eds.sections() if s.startswith(f"{section}sub")]
            assert int(eds.get(section, "SubNumber"), 0) == len(subs), section


def test_load_od_rejects_bad_node_ids() -> None:
    for bad in (0, 128, -1, True, 1.0, "1"):
        with pytest.raises(ConfigError, match=r"node id .* 1\.\.127"):
            load_od(bad)  # type: ignore[arg-type]


# --- SDO on a virtual bus -------------------------------------------------------------


@pytest.fixture
def pair() -> Iterator[tuple[canopen.RemoteNode, canopen.LocalNode]]:
    """A LocalNode (node 1, the EDS) and a plain RemoteNode on two virtual buses of one
    unique channel, both disconnected afterwards."""
    channel = unique_channel("sdo")
    slave_net, master_net = canopen.Network(), canopen.Network()
    for net in (slave_net, master_net):
        net.NOTIFIER_CYCLE = 0.01  # disconnect waits up to one cycle (1 s by default)
    try:
        slave_net.connect(interface="virtual", channel=channel)
        master_net.connect(interface="virtual", channel=channel)
        local = canopen.LocalNode(1, load_od(1))
        slave_net.add_node(local)
        remote = master_net.add_node(1, str(eds_path()))
        remote.sdo.RESPONSE_TIMEOUT = 2.0
        yield remote, local
    finally:
        master_net.disconnect()
        slave_net.disconnect()


def test_local_node_answers_sdo(pair: tuple[canopen.RemoteNode, canopen.LocalNode]) -> None:
    """Expedited uploads of 0x1000 and the identity, a segmented one of the device name."""
    remote, _ = pair
    assert sdo(remote, 0x1000).raw == 0x00020192
    assert sdo(remote, 0x1018, 1).raw == 0xFB
    assert sdo(remote, 0x1018, 0).raw == 4
    assert sdo(remote, 0x1008).raw == "EPOS3 70/10"
    assert sdo(remote, 0x1800, 1).raw == 0x181
    assert sdo(remote, 0x6072).raw == 1000


def test_local_node_sdo_download_and_access(
    pair: tuple[canopen.RemoteNode, canopen.LocalNode],
) -> None:
    """Writes land in the slave's store; read-only objects and missing ones are aborted."""
    remote, local = pair
    sdo(remote, 0x1016, 1).raw = (0x7F << 16) | 100  # watch node 127, 100 ms
    assert sdo(remote, 0x1016, 1).raw == 0x007F0064
    sdo(remote, 0x6071).raw = -250
    assert sdo(local, 0x6071).raw == -250  # the slave's own view
    with pytest.raises(canopen.SdoAbortedError) as ro:
        sdo(remote, 0x6041).raw = 0x0237
    assert ro.value.code == 0x06010002  # attempt to write a read-only object
    with pytest.raises(canopen.SdoAbortedError) as missing:
        remote.sdo.upload(0x60B2, 0)  # torque offset: not in dmcd's model
    assert missing.value.code == 0x06020000
