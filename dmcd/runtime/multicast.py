"""CAN between processes on one host: python-can's ``udp_multicast``, kept off the network.

python-can's ``udp_multicast`` interface sends every CAN frame as a msgpack-encoded UDP
datagram to a multicast group (``channel``, e.g. ``239.74.163.2``; port 43113); every
bus that joined the group on the host receives it, the sender included. Used as it is,
its datagrams go out on the machine's network interface (its default hop limit is 1:
the whole local network segment). dmcd therefore opens it only:

- inside a network namespace where no interface but ``lo`` is up (a private one, made
  for the purpose; anything else is refused with the commands to make one);
- with a hop limit (IPv4 TTL) of 0, so the kernel delivers each datagram to the
  sockets of this host and transmits it on no interface even if one were up;
- on an IPv4 group (the namespace's route is ``224.0.0.0/4 dev lo``).

A private namespace for the master and the drives (root; both processes inside it)::

    ip netns add dmcd-hil
    ip -n dmcd-hil link set lo up
    ip -n dmcd-hil link set lo multicast on
    ip -n dmcd-hil route add 224.0.0.0/4 dev lo
    ip netns exec dmcd-hil dmcd sim-drives --bus udp_multicast --channel 239.74.163.2 &
    ip netns exec dmcd-hil dmcd run --set drives.bus=udp_multicast \\
        --set drives.channel=239.74.163.2
    ip netns delete dmcd-hil

Two things python-can leaves to its user are done here. A bus does not receive its own
frames (python-can's bus does: multicast loops back to every member on the host): each
bus sends from a socket of its own, and the frames from that socket's port are dropped
by a socket filter in the kernel (a classic BPF program on the receive socket), and
again in Python where no such filter can be attached. And sending never blocks (a full
socket buffer raises ``can.CanOperationError``, as a full SocketCAN queue does).
Received frames carry the kernel's receive time (``SO_TIMESTAMPNS``, wall clock) as
their timestamp; CAN FD frames are refused (``fd=False``: classical CAN only).
"""

from __future__ import annotations

import ctypes
import fcntl
import ipaddress
import select
import socket
import struct
import time
from typing import Any

import can
from can.interfaces.udp_multicast import UdpMulticastBus
from can.interfaces.udp_multicast.utils import pack_message, unpack_message

from dmcd.errors import DmcdError

PORT = 43113
"""The UDP port of every bus (python-can's default)."""
HOP_LIMIT = 0
"""IPv4 TTL of the datagrams: 0 = delivered on this host only, transmitted nowhere."""

_SIOCGIFFLAGS = 0x8913  # linux/sockios.h
_IFF_UP = 0x1  # linux/if.h
_SO_ATTACH_FILTER = 26  # asm-generic/socket.h
_SO_TIMESTAMPNS = 35  # asm-generic/socket.h: the receive time as a struct timespec
_TIMESPEC = struct.Struct("@ll")

NAMESPACE_HINT = (
    "run the master and the drives inside a private network namespace: ip netns add NAME; "
    "ip -n NAME link set lo up; ip -n NAME link set lo multicast on; "
    "ip -n NAME route add 224.0.0.0/4 dev lo; then ip netns exec NAME dmcd ..."
)


class MulticastRefused(DmcdError):
    """udp_multicast would reach beyond this host, or cannot work here (says why)."""


def check_group(group: str) -> str:
    """``group`` if it is an IPv4 multicast address (224.0.0.0/4), else a message why not."""
    try:
        address = ipaddress.ip_address(group)
    except ValueError:
        return f"must be an IPv4 multicast group in 224.0.0.0/4, e.g. 239.74.163.2, got {group!r}"
    if address.version != 4 or not address.is_multicast:
        return f"must be an IPv4 multicast group in 224.0.0.0/4, e.g. 239.74.163.2, got {group!r}"
    return ""


def interfaces_up() -> list[str]:
    """The interfaces that are up in this process's network namespace, except ``lo``.

    Asked of the kernel through a socket (``SIOCGIFFLAGS``), not read from /sys: /sys shows
    the namespace of whoever mounted it, which ``unshare -n`` does not change.
    """
    up = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        for _, name in socket.if_nameindex():
            if name == "lo":
                continue
            request = struct.pack("16sH", name.encode()[:15], 0)
            try:
                flags = struct.unpack_from("16sH", fcntl.ioctl(probe, _SIOCGIFFLAGS, request))[1]
            except OSError:
                continue  # gone since the listing
            if flags & _IFF_UP:
                up.append(name)
    return up


def check_private_namespace() -> None:
    """Refuse (``MulticastRefused``) unless no interface but ``lo`` is up here."""
    up = interfaces_up()
    if up:
        raise MulticastRefused(
            f"udp_multicast refused: {', '.join(up)} {'is' if len(up) == 1 else 'are'} up in "
            "this network namespace, and CAN frames as multicast datagrams must never reach "
            f"a network; {NAMESPACE_HINT}"
        )


def _own_port_filter(port: int) -> tuple[bytes, ctypes.Array[ctypes.c_char]]:
    """A classic BPF program for a UDP socket (the packet starts at the UDP header):
    drop datagrams whose source port is ``port``, accept the rest. Returns the
    ``struct sock_fprog`` and the buffer it points to (keep both alive)."""
    # struct sock_filter {u16 code; u8 jt; u8 jf; u32 k}
    program = b"".join(
        struct.pack("HBBI", code, jt, jf, k)
        for code, jt, jf, k in (
            (0x28, 0, 0, 0),  # BPF_LD|BPF_H|BPF_ABS: A = the source port (offset 0)
            (0x15, 0, 1, port),  # BPF_JMP|BPF_JEQ|BPF_K: A == port ? next : skip one
            (0x06, 0, 0, 0),  # BPF_RET|BPF_K: drop (keep 0 bytes)
            (0x06, 0, 0, 0xFFFFFFFF),  # BPF_RET|BPF_K: keep the whole datagram
        )
    )
    buffer = ctypes.create_string_buffer(program, len(program))
    return struct.pack("HP", len(program) // 8, ctypes.addressof(buffer)), buffer


class IsolatedMulticastBus(UdpMulticastBus):
    """python-can's ``udp_multicast`` bus, opened only in a private network namespace,
    with TTL 0, non-blocking sends and without its own frames (module docstring)."""

    def __init__(self, channel: str, port: int = PORT, **kwargs: Any) -> None:
        reason = check_group(channel)
        if reason:
            raise MulticastRefused(f"udp_multicast channel {reason}")
        check_private_namespace()
        try:
            super().__init__(channel=channel, port=port, hop_limit=HOP_LIMIT, fd=False, **kwargs)
        except can.CanInterfaceNotImplementedError as exc:
            raise MulticastRefused(
                f"udp_multicast needs msgpack: pip install 'dmcd[multicast]' ({exc})"
            ) from exc
        except can.CanError as exc:
            cause = exc.__cause__ or exc.__context__
            raise MulticastRefused(
                f"udp_multicast cannot join {channel}: {cause or exc} (is lo up with "
                f"multicast on and a route 224.0.0.0/4 dev lo? {NAMESPACE_HINT})"
            ) from exc
        self._group = (channel, port)
        tx = self._tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, HOP_LIMIT)
            tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)  # the host's members
            tx.bind(("", 0))  # a port of its own: how this bus knows its frames
            tx.setblocking(False)
            self._own_port = int(tx.getsockname()[1])
            rx = self._rx = self._multicast._socket
            rx.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
            rx.setblocking(False)
            self._ancillary_size = socket.CMSG_SPACE(_TIMESPEC.size)
            fprog, self._bpf = _own_port_filter(self._own_port)
            try:
                rx.setsockopt(socket.SOL_SOCKET, _SO_ATTACH_FILTER, fprog)
                self.kernel_filter = True
            except OSError:
                self.kernel_filter = False  # the check in _recv_internal still drops them
        except BaseException:
            tx.close()
            super().shutdown()
            raise
        self.own_frames_dropped = 0
        self.foreign_datagrams = 0  # datagrams on the group that are no python-can frame

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.is_fd:
            raise can.CanOperationError("cannot send a CAN FD frame: this bus is classical CAN")
        try:
            self._tx.sendto(pack_message(msg), self._group)
        except BlockingIOError:
            raise can.CanOperationError("udp_multicast send buffer full (ENOBUFS)") from None
        except OSError as exc:
            raise can.CanOperationError(f"udp_multicast send failed: {exc}") from exc

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next frame of another bus, or None after ``timeout`` s (None: wait forever).

        Direct, not through ``BusABC.recv``: one non-blocking ``recvmsg`` first (the cycle
        drains the bus with timeout 0: no ``select`` then), ``select`` only to wait.
        """
        sock = self._rx
        if timeout is None or timeout > 0.0:
            deadline = None if timeout is None else time.monotonic() + timeout
        else:
            deadline = 0.0
        while True:
            try:
                data, ancillary, _, sender = sock.recvmsg(4096, self._ancillary_size)
            except BlockingIOError:
                if deadline == 0.0:
                    return None
                wait = None if deadline is None else deadline - time.monotonic()
                if wait is not None and wait <= 0.0:
                    return None
                try:
                    ready, _, _ = select.select((sock,), (), (), wait)
                except (OSError, ValueError) as exc:  # closed, or the interface went away
                    raise can.CanOperationError(f"udp_multicast receive failed: {exc}") from exc
                if not ready:
                    return None
                continue
            except OSError as exc:
                raise can.CanOperationError(f"udp_multicast receive failed: {exc}") from exc
            if sender[1] == self._own_port:  # no kernel filter here: drop our own frames
                self.own_frames_dropped += 1
                continue
            msg = self._decode(data, ancillary)
            if msg is not None and (self._filters is None or self._matches_filters(msg)):
                return msg

    def _decode(self, data: bytes, ancillary: list[tuple[int, int, bytes]]) -> can.Message | None:
        """python-can's msgpack frame; the kernel's receive time as its timestamp."""
        stamp = time.time()
        for level, kind, value in ancillary:
            if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS:
                seconds, nanoseconds = _TIMESPEC.unpack_from(value)
                stamp = seconds + nanoseconds * 1e-9
        try:
            msg = unpack_message(data, replace={"timestamp": stamp}, check=True)
        except Exception:  # a datagram no bus of ours sent: counted and dropped, as a
            self.foreign_datagrams += 1  # CAN controller drops a frame it cannot decode
            return None
        return None if msg.is_fd else msg  # classical CAN only, as python-can's fd=False

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), True

    def shutdown(self) -> None:
        super().shutdown()
        tx = getattr(self, "_tx", None)
        if tx is not None:
            tx.close()


def open_multicast_bus(group: str) -> IsolatedMulticastBus:
    """The udp_multicast bus on ``group``, or ``MulticastRefused`` saying why not."""
    return IsolatedMulticastBus(group)
