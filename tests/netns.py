"""A private network namespace per test, for CAN on udp_multicast between processes.

udp_multicast sends CAN frames as multicast datagrams; in the machine's own network
namespace they would go out on its network interface. So every test that uses it runs
its processes inside a namespace of its own, made here and removed at the end, also when
the test fails: only ``lo`` (up, multicast on) and the route ``224.0.0.0/4 dev lo``.
``ip netns`` (iproute2) needs root, as CI has; elsewhere the tests are skipped.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import uuid
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

import pytest

GROUP = "239.74.163.2"
"""The multicast group the tests use (python-can's administratively scoped default)."""


@dataclass(frozen=True)
class NetNs:
    """A named network namespace (``ip netns``)."""

    name: str

    def command(self, argv: Sequence[str]) -> list[str]:
        """``argv`` run inside the namespace (``ip netns exec`` execs it: same pid)."""
        return ["ip", "netns", "exec", self.name, *argv]

    def ip(self, *args: str) -> str:
        """``ip -n NAME ARGS`` inside the namespace; its output."""
        done = subprocess.run(["ip", "-n", self.name, *args], capture_output=True, text=True,
                              timeout=10, check=True)  # fmt: skip
        return done.stdout


def _run(*argv: str) -> None:
    subprocess.run(argv, capture_output=True, text=True, timeout=10, check=True)


@contextmanager
def private_netns() -> Iterator[NetNs]:
    """A fresh namespace ``dmcd-<uuid>`` with loopback only, deleted on exit."""
    ns = NetNs(f"dmcd-{uuid.uuid4().hex[:12]}")
    _run("ip", "netns", "add", ns.name)
    try:
        ns.ip("link", "set", "lo", "up")
        ns.ip("link", "set", "lo", "multicast", "on")
        ns.ip("route", "add", "224.0.0.0/4", "dev", "lo")
        yield ns
    finally:
        _run("ip", "netns", "delete", ns.name)


def netns_unavailable() -> str:
    """Why this machine cannot make a namespace for the test ('' if it can)."""
    if shutil.which("ip") is None:
        return "needs ip (iproute2) for a private network namespace"
    if os.geteuid() != 0:
        return "needs root for ip netns (a private network namespace)"
    return ""


@pytest.fixture
def netns() -> Iterator[NetNs]:
    """A private network namespace for the test (removed at teardown, even on failure)."""
    reason = netns_unavailable()
    if reason:
        if os.environ.get("CI"):
            pytest.fail(f"CI must run the udp_multicast tests: {reason}")
        pytest.skip(reason)
    with private_netns() as ns:
        yield ns
