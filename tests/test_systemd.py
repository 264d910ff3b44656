"""The systemd unit: what it must say (parsed here), and systemd's own verdict on it.

``systemd-analyze verify`` runs where the tool is installed (Debian package ``systemd``);
it needs no running systemd. It is given a copy of the unit in a temporary directory, and
a second copy whose ExecStart names the installed ``dmcd`` directly (the override the
README describes for a venv elsewhere).
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

UNIT = Path(__file__).resolve().parents[1] / "systemd" / "dmcd.service"
README = UNIT.parent / "README.md"

Unit = dict[str, dict[str, list[str]]]


def parse_unit(text: str) -> Unit:
    """systemd's ini dialect: sections, repeatable keys (values kept in order), comments."""
    unit: Unit = {}
    section: dict[str, list[str]] | None = None
    pending = ""
    for raw in text.splitlines():
        line = pending + raw.strip() if pending else raw.strip()
        pending = ""
        if not line or line[0] in "#;":
            continue
        if line.endswith("\\"):
            pending = line[:-1] + " "
            continue
        if line.startswith("[") and line.endswith("]"):
            section = unit.setdefault(line[1:-1], {})
            continue
        assert section is not None, f"key outside a section: {line!r}"
        key, sep, value = line.partition("=")
        assert sep, f"not a key=value line: {line!r}"
        section.setdefault(key.strip(), []).append(value.strip())
    return unit


@pytest.fixture(scope="module")
def service() -> dict[str, list[str]]:
    return parse_unit(UNIT.read_text(encoding="utf-8"))["Service"]


def one(service: dict[str, list[str]], key: str) -> str:
    assert key in service, f"{key}= missing from [Service]"
    return service[key][-1]


def test_type_notify_and_restart(service: dict[str, list[str]]) -> None:
    assert one(service, "Type") == "notify"
    assert one(service, "NotifyAccess") == "main"
    assert one(service, "Restart") == "on-failure"
    assert one(service, "RestartSec")
    assert one(service, "WatchdogSec") == "2s"


def test_exec_start_and_its_socket_in_the_runtime_directory(
    service: dict[str, list[str]],
) -> None:
    exec_start = one(service, "ExecStart")
    assert exec_start == (
        "/usr/bin/env dmcd run --config /etc/dmcd/cart.yaml --socket /run/dmcd/dmcd.sock"
    )
    assert one(service, "RuntimeDirectory") == "dmcd"  # /run/dmcd
    assert one(service, "RuntimeDirectoryMode") == "0750"
    assert one(service, "StateDirectory") == "dmcd"
    assert one(service, "User") == one(service, "Group") == "dmcd"


def test_realtime_scheduling_and_limits(service: dict[str, list[str]]) -> None:
    assert one(service, "CPUSchedulingPolicy") == "fifo"
    priority = int(one(service, "CPUSchedulingPriority"))
    assert priority == 80
    assert priority <= int(one(service, "LimitRTPRIO")) == 90
    assert one(service, "LimitMEMLOCK") == "infinity"
    assert service.get("RestrictRealtime", ["no"])[-1] == "no"  # yes would forbid FIFO


@pytest.mark.parametrize(
    "key",
    [
        "NoNewPrivileges",
        "ProtectHome",
        "PrivateTmp",
        "PrivateDevices",
        "ProtectKernelTunables",
        "ProtectKernelModules",
        "ProtectKernelLogs",
        "ProtectControlGroups",
        "ProtectClock",
        "ProtectHostname",
        "RestrictNamespaces",
        "RestrictSUIDSGID",
        "LockPersonality",
        "MemoryDenyWriteExecute",
        "RemoveIPC",
    ],
)
def test_hardening_switches_are_on(service: dict[str, list[str]], key: str) -> None:
    assert one(service, key) == "yes"


def test_hardening_values(service: dict[str, list[str]]) -> None:
    assert one(service, "ProtectSystem") == "strict"
    assert one(service, "SystemCallArchitectures") == "native"
    assert one(service, "CapabilityBoundingSet") == ""
    assert service.get("AmbientCapabilities", [""])[-1] == ""


def test_the_can_bus_stays_reachable(service: dict[str, list[str]]) -> None:
    families = one(service, "RestrictAddressFamilies").split()
    assert {"AF_CAN", "AF_UNIX", "AF_NETLINK"} <= set(families)
    assert not {"AF_INET", "AF_INET6", "AF_PACKET"} & set(families)
    assert not families[0].startswith("~")  # an allow list, not a deny list
    assert service.get("PrivateNetwork", ["no"])[-1] == "no"


def test_readme_has_the_install_steps() -> None:
    text = README.read_text(encoding="utf-8")
    for needle in (
        "useradd --system",
        "venv",
        "/etc/dmcd/cart.yaml",
        "ip link set can0 up type can bitrate 1000000",
        "systemctl enable --now dmcd",
        "journalctl -u dmcd",
    ):
        assert needle in text


def _verify(unit: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["systemd-analyze", "verify", str(unit)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
        cwd=unit.parent,
    )


def _complaints(proc: subprocess.CompletedProcess[str], unit: Path) -> list[str]:
    """The output lines about our unit (other units on the system are not ours to judge)."""
    out = (proc.stdout + proc.stderr).splitlines()
    return [line for line in out if unit.name in line or str(unit) in line]


needs_systemd = pytest.mark.skipif(
    shutil.which("systemd-analyze") is None,
    reason="systemd-analyze not on PATH (Debian: apt-get install systemd)",
)


@needs_systemd
def test_systemd_analyze_verify(tmp_path: Path) -> None:
    unit = tmp_path / "dmcd.service"
    shutil.copy(UNIT, unit)
    proc = _verify(unit)
    assert _complaints(proc, unit) == []
    assert proc.returncode == 0, proc.stdout + proc.stderr


@needs_systemd
def test_systemd_analyze_verify_with_the_installed_dmcd(tmp_path: Path) -> None:
    dmcd = shutil.which("dmcd")
    if dmcd is None:
        pytest.skip("dmcd is not installed on PATH")
    text = UNIT.read_text(encoding="utf-8")
    unit = tmp_path / "dmcd.service"
    unit.write_text(text.replace("ExecStart=/usr/bin/env dmcd ", f"ExecStart={dmcd} "))
    assert f"ExecStart={dmcd} run" in unit.read_text()
    proc = _verify(unit)
    assert _complaints(proc, unit) == []
    assert proc.returncode == 0, proc.stdout + proc.stderr


@needs_systemd
def test_systemd_analyze_verify_catches_a_broken_unit(tmp_path: Path) -> None:
    """The verify above is not vacuous: a typo in this unit is reported."""
    unit = tmp_path / "dmcd.service"
    unit.write_text(UNIT.read_text(encoding="utf-8").replace("Type=notify", "Type=notfy"))
    proc = _verify(unit)
    assert any("notfy" in line for line in _complaints(proc, unit))


@needs_systemd
def test_systemd_analyze_security_exposure(tmp_path: Path) -> None:
    unit = tmp_path / "dmcd.service"
    shutil.copy(UNIT, unit)
    proc = subprocess.run(
        ["systemd-analyze", "security", "--offline=true", "--no-pager", str(unit)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
        cwd=tmp_path,
    )
    match = re.search(r"Overall exposure level for dmcd\.service: ([0-9.]+)", proc.stdout)
    if match is None:
        pytest.skip(f"systemd-analyze security --offline not supported: {proc.stderr.strip()}")
    assert float(match.group(1)) <= 2.0, proc.stdout
