"""``hardware_bridge.held_io.HeldGilSocket``, the rig link's socket calls with the GIL
kept: datagrams in and out over loopback, the source address as Python's socket gives it,
an empty queue as BlockingIOError, a closed socket as OSError."""

from __future__ import annotations

import socket
import time

import pytest

from hardware_bridge.held_io import HeldGilSocket


def test_datagrams_in_and_out_with_the_gil_held():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as mine, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as peer:
        mine.bind(("127.0.0.1", 0))
        mine.setblocking(False)
        peer.bind(("127.0.0.1", 0))
        peer.settimeout(2.0)
        io = HeldGilSocket(mine, peer.getsockname())
        with pytest.raises(BlockingIOError):
            io.recvfrom()
        peer.sendto(b"\x00state\x00" * 10, mine.getsockname())
        time.sleep(0.05)
        data, addr = io.recvfrom()
        assert data == b"\x00state\x00" * 10 and addr == peer.getsockname()
        io.sendto(b"\x00command")
        assert peer.recvfrom(64) == (b"\x00command", mine.getsockname())
    with pytest.raises(OSError):  # closed: an error with its errno, not a crash
        io.recvfrom()
    with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as six, pytest.raises(ValueError):
        HeldGilSocket(six, ("::1", 9))
