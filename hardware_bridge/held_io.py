"""The rig link's datagrams in and out without letting go of the GIL.

Python's socket calls release the GIL around the system call, non-blocking ones too, and
taking it back waits for whichever thread took it meanwhile: up to the process's switch
interval, or longer while that thread is inside a call that holds the GIL. In the composed
loop process every rig period made two such calls on the critical path (the state in, the
command out), each a chance for the observers' or the executor's thread to run first
(measured: ``hardware_bridge.profile``). On a non-blocking socket the calls return at once,
so :class:`HeldGilSocket` makes them through ``ctypes.PyDLL`` (which keeps the GIL): the
UDP thread lets go of the GIL only where it waits, in ``select()``.

Errors are Python's: ``BlockingIOError`` when nothing is queued, ``OSError`` with the
errno otherwise (an ICMP unreachable from a rig that is down, ...).
"""

from __future__ import annotations

import ctypes
import os
import socket
import struct
import time

_libc = ctypes.PyDLL(None, use_errno=True)  # the process's libc; PyDLL: the GIL stays held
_recvfrom = _libc.recvfrom
_recvfrom.argtypes = (ctypes.c_int, ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int, ctypes.c_void_p,
                      ctypes.POINTER(ctypes.c_uint32))
_recvfrom.restype = ctypes.c_ssize_t
_sendto = _libc.sendto
_sendto.argtypes = (ctypes.c_int, ctypes.c_char_p, ctypes.c_size_t, ctypes.c_int, ctypes.c_char_p,
                    ctypes.c_uint32)
_sendto.restype = ctypes.c_ssize_t
_ioctl = _libc.ioctl
_ioctl.argtypes = (ctypes.c_int, ctypes.c_ulong, ctypes.c_void_p)
_ioctl.restype = ctypes.c_int

MSG_DONTWAIT = socket.MSG_DONTWAIT
SIOCGSTAMPNS = 0x8907  # Linux: the newest datagram's receive stamp (struct timespec)
_SOCKADDR_IN = struct.Struct("=H2s4s8x")  # family (host order), port and address (network order)
_TIMESPEC = struct.Struct("@qq")


def _os_error() -> OSError:
    errno = ctypes.get_errno()
    return OSError(errno, os.strerror(errno))  # BlockingIOError for EAGAIN, and so on


def _wall_minus_monotonic_ns(tries: int = 3) -> int:
    """CLOCK_REALTIME − CLOCK_MONOTONIC now: the wall clock read between two monotonic reads,
    the tightest of ``tries`` brackets (a thread preempted between two reads would otherwise
    shift the offset, and a stamp with it, by the time it was away)."""
    width, offset = None, 0
    for _ in range(tries):
        before = time.monotonic_ns()
        wall = time.time_ns()
        after = time.monotonic_ns()
        if width is None or after - before < width:
            width, offset = after - before, wall - (before + after) // 2
    return offset


class ArrivalStamps:
    """The kernel's receive stamp of the newest datagram read from a UDP socket (the first ask
    turns stamping on; it takes effect within milliseconds), on CLOCK_MONOTONIC. Asked
    through ``ctypes.PyDLL``, so the GIL stays held as in :class:`HeldGilSocket`."""

    def __init__(self, sock: socket.socket) -> None:
        self._sock = sock
        self._stamp = ctypes.create_string_buffer(_TIMESPEC.size)

    def start(self) -> None:
        """The kernel stamps each datagram as it queues it from now on."""
        self.last_ns()

    def last_ns(self) -> int:
        """The newest datagram's stamp (ns; the kernel's is on the wall clock, shifted here
        by the clocks' offset now), or -1 (none yet)."""
        if _ioctl(self._sock.fileno(), SIOCGSTAMPNS, self._stamp) < 0:
            return -1
        sec, nsec = _TIMESPEC.unpack(self._stamp.raw)
        return sec * 1_000_000_000 + nsec - _wall_minus_monotonic_ns()


class HeldGilSocket:
    """``recvfrom``/``sendto`` of a bound, non-blocking IPv4 UDP socket (which stays the
    caller's to close), the GIL held throughout; datagrams go to ``peer``."""

    def __init__(self, sock: socket.socket, peer: tuple[str, int], max_size: int = 2048) -> None:
        if sock.family != socket.AF_INET or sock.type != socket.SOCK_DGRAM:
            raise ValueError("HeldGilSocket takes an IPv4 UDP socket")
        self._sock = sock
        self._max = max_size
        self._buffer = ctypes.create_string_buffer(max_size)
        self._source = ctypes.create_string_buffer(_SOCKADDR_IN.size)
        self._source_len = ctypes.c_uint32()
        self._arrivals = ArrivalStamps(sock)
        self._last_source = b""
        self._last_addr: tuple[str, int] = ("", 0)
        host = socket.gethostbyname(peer[0])
        self._peer = _SOCKADDR_IN.pack(socket.AF_INET, peer[1].to_bytes(2, "big"), socket.inet_aton(host))

    def recvfrom(self) -> tuple[bytes, tuple[str, int]]:
        self._source_len.value = _SOCKADDR_IN.size
        n = _recvfrom(self._sock.fileno(), self._buffer, self._max, MSG_DONTWAIT, self._source,
                      ctypes.byref(self._source_len))
        if n < 0:
            raise _os_error()
        source = self._source.raw
        if source != self._last_source:  # (one peer, mostly: its address parsed once)
            _, port, address = _SOCKADDR_IN.unpack(source)
            self._last_addr = (socket.inet_ntoa(address), int.from_bytes(port, "big"))
            self._last_source = source
        return ctypes.string_at(self._buffer, n), self._last_addr

    def sendto(self, data: bytes) -> None:
        if _sendto(self._sock.fileno(), data, len(data), MSG_DONTWAIT, self._peer, len(self._peer)) < 0:
            raise _os_error()

    def stamp_arrivals(self) -> None:
        """The kernel stamps each datagram as it queues it from now on: :meth:`last_arrival_ns`."""
        self._arrivals.start()

    def last_arrival_ns(self) -> int:
        """:meth:`ArrivalStamps.last_ns` of this socket."""
        return self._arrivals.last_ns()
