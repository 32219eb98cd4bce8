"""The bridge's end of the rig link and nothing else: a loopback socket that opens a session
with a rig (``connect``) and answers its states (``states``, ``until``) through the bridge's
own link object (``RigLink``), with no ROS, no controller and no safety layer in between.

The emulator's tests play the bridge with it; ``benchmarks/rig_floor.py`` measures with it
the rig round trip's floor on a machine: the emulator answered at once by a process that
does nothing else.
"""

from __future__ import annotations

import select
import socket
import time

from hardware_bridge import protocol as P
from hardware_bridge.link import RigKey, RigLink, Session, resolve_key

from .process import EmulatorProcess

_POLL_S = 0.02  # how often a wait for a datagram checks its deadline
_HANDSHAKE_SAFE_EVERY_S = 0.005  # SAFE zero commands while binding the session
_HOLD_Q = (0.0147, 1.17, 0.12)  # the emulator's initial posture (x0=desired, the bundled gait)


def hold_posture(state: P.StatePacket) -> tuple[float, float, float]:
    """A stiff PD about the emulator's initial posture with the leg's weight carried: keeps it
    in travel for seconds (for a peer that needs the leg off its stand)."""
    q, dq = state.q, state.dq
    return (-505.0 - 20000.0 * (q[0] - _HOLD_Q[0]) - 500.0 * dq[0],
            -200.0 * (q[1] - _HOLD_Q[1]) - 10.0 * dq[1],
            -100.0 * (q[2] - _HOLD_Q[2]) - 5.0 * dq[2])


class LinkPeer:
    """``sent``: seq → the effort sent; ``answered``: seq → the step of the state it answered;
    ``answer_ns``: per answered state, from the state read and checked to the command handed to the socket
    (the peer's own work, ns)."""

    def __init__(self, rig: EmulatorProcess, key: RigKey | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.addr = (rig.host, rig.port)
        self.link = RigLink(key or resolve_key(None, {}, rig.host), self.addr, rate_hz=1000.0)
        self.sent: dict[int, tuple[float, float, float]] = {}
        self.answered: dict[int, int] = {}
        self.answer_ns: list[int] = []
        self.sent_at = 0.0

    def connect(self, timeout_s: float = 10.0) -> Session:
        """Hellos until welcomed, then SAFE zero commands until the first state: the
        session is bound (any of these may be lost on an impaired link). TimeoutError if
        none within ``timeout_s``."""
        end = time.monotonic() + timeout_s
        session = None
        while time.monotonic() < end:
            now = time.monotonic()
            hello = self.link.hello(now)
            if hello is not None:
                self.sock.sendto(hello, self.addr)
            if session is not None and now - self.sent_at >= _HANDSHAKE_SAFE_EVERY_S:
                self.send((0.0, 0.0, 0.0), flags=P.COMMAND_SAFE)
            if select.select([self.sock], [], [], _HANDSHAKE_SAFE_EVERY_S)[0]:
                data, addr = self.sock.recvfrom(2048)
                event = self.link.receive(data, addr, time.monotonic())
                if isinstance(event, Session):
                    session = event
                    self.send((0.0, 0.0, 0.0), flags=P.COMMAND_SAFE)
                elif isinstance(event, P.StatePacket):
                    return session
        raise TimeoutError(f"no session with the rig at {self.addr[0]}:{self.addr[1]} in {timeout_s:g} s: "
                           f"{self.link.status()}, rejected {dict(self.link.rejected)}")

    def send(self, effort, flags: int = 0) -> None:
        data = self.link.command(effort, safe=bool(flags & P.COMMAND_SAFE), stamp_ns=0)
        self.sent[self.link.command_seq] = tuple(float(v) for v in effort)
        self.sock.sendto(data, self.addr)
        self.sent_at = time.monotonic()

    def _next_state(self, end: float) -> P.StatePacket | None:
        """The next valid state before ``end`` (monotonic s), or None at ``end``."""
        while time.monotonic() < end:
            if select.select([self.sock], [], [], _POLL_S)[0]:
                data, addr = self.sock.recvfrom(2048)
                state = self.link.receive(data, addr, time.monotonic())
                if isinstance(state, P.StatePacket):
                    return state
        return None

    def _answer(self, state: P.StatePacket, answer, read_ns: int) -> None:
        effort = None if answer is None else answer(state)
        if effort is not None:
            self.send(effort)
            self.answer_ns.append(time.monotonic_ns() - read_ns)
            self.answered[self.link.command_seq] = state.step

    def states(self, duration_s: float, answer=None) -> list[P.StatePacket]:
        """Receive states for ``duration_s``; ``answer(state)`` gives an effort to send back
        at once (None: no answer)."""
        out = []
        end = time.monotonic() + duration_s
        while (state := self._next_state(end)) is not None:
            read_ns = time.monotonic_ns()
            out.append(state)
            self._answer(state, answer, read_ns)
        return out

    def until(self, predicate, answer=None, timeout_s: float = 30.0) -> list[P.StatePacket]:
        """States until one satisfies ``predicate`` (the others answered with ``answer(state)``
        if given). TimeoutError if none within ``timeout_s``."""
        out = []
        end = time.monotonic() + timeout_s
        while (state := self._next_state(end)) is not None:
            read_ns = time.monotonic_ns()
            out.append(state)
            if predicate(state):
                return out
            self._answer(state, answer, read_ns)
        raise TimeoutError(f"no such state in {timeout_s:g} s; the last: {out[-1:]}")

    def end_session(self) -> None:
        """The CLOSE command, as the bridge ends its session: the rig holds the leg and is free."""
        self.sock.sendto(self.link.command((0.0, 0.0, 0.0), safe=True, stamp_ns=0, close=True), self.addr)

    def close(self) -> None:
        self.sock.close()
