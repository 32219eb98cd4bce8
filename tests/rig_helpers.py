"""A scripted rig for the bridge's in-process tests: the rig's side of the link
(``RigSideLink``, the emulator's own) on a loopback socket, states at ~1 kHz, every
command it applies recorded, and bad states injected on request."""

from __future__ import annotations

import dataclasses
import queue
import select
import socket
import threading
import time

from hardware_bridge import protocol as P
from hardware_bridge.link import RigKey, RigSideLink, resolve_key

INSIDE = (0.0, 1.2, 0.3)


class FakeRig:
    """States sent to the session's peer every ~1 ms, each echoing the newest command's
    effort and seq. ``inject(seq_ahead=..., step_ahead=... or step=...)``: the next state goes
    out that far ahead of the newest sequence and step numbers (or at ``step``), with a valid
    tag (a rig that has the key); then the real stream goes on where it was."""

    def __init__(self, key: RigKey | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.link = RigSideLink(key or resolve_key(None, {}, "127.0.0.1"), watchdog_s=0.010)
        self.q = INSIDE
        self.commands: list[tuple[float, P.CommandPacket]] = []
        self.states_sent = 0
        self.step = 0
        self._spoofs: queue.Queue = queue.Queue()
        self.spoofed: list[tuple[int, int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def inject(self, *, seq_ahead: int = 1, step_ahead: int = 1, step: int | None = None) -> None:
        self._spoofs.put((seq_ahead, step_ahead, step))

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            if select.select([self.sock], [], [], 0.0005)[0]:
                data, addr = self.sock.recvfrom(2048)
                cmd, reply = self.link.receive(data, addr, time.monotonic(), held=not self.commands)
                if reply is not None:
                    self.sock.sendto(reply, addr)
                if cmd is not None:
                    self.commands.append((time.monotonic(), cmd))
            if self.link.peer is not None and time.monotonic() >= next_t:
                next_t += 0.001
                self._send_state()

    def _send_state(self) -> None:
        last = self.commands[-1][1] if self.commands else None
        self.step += 1
        state = P.StatePacket(0, 0, self.step, time.monotonic_ns(), self.q, (0.0, 0.0, 0.0),
                              last.effort if last else (0.0, 0.0, 0.0), (0.0, 0.0),
                              cmd_seq=last.seq if last else 0)
        try:
            seq_ahead, step_ahead, step = self._spoofs.get_nowait()
        except queue.Empty:
            data, _ = self.link.seal_state(state)
        else:
            # A rig with the key, sending what it likes (the link's private numbers and key).
            seq = (self.link._state_seq + seq_ahead) % P.SEQ_MODULO
            step = self.step - 1 + step_ahead if step is None else step
            data = P.encode_state(dataclasses.replace(state, step=step), self.link._mac,
                                  session=self.link.session, seq=seq)
            self.spoofed.append((seq, step))
            self.step -= 1  # the real stream goes on where it was
        self.sock.sendto(data, self.link.peer)
        self.states_sent += 1

    def since(self, t: float) -> list[P.CommandPacket]:
        return [cmd for when, cmd in list(self.commands) if when >= t]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.sock.close()
