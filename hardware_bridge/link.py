"""The rig link, both ends (pure: no rclpy, no sockets; times and addresses passed in).

:class:`RigLink` is the bridge's end, :class:`RigSideLink` the rig's (the emulator runs
it; a rig controller implements the same rules). They speak :mod:`hardware_bridge.protocol`
version 2:

1. **Keys.** One shared secret per rig (:func:`resolve_key`): a key file or the
   environment, never the command line. Without one, a loopback rig runs on a public key
   (sessions and integrity, no authentication); any other rig is refused.
2. **Handshake.** The bridge sends *hello* (its run id, a fresh nonce); a rig that may
   take a session answers *welcome* (its run id, a fresh nonce of its own) or *refuse*.
   Both derive the session id and key from the secret and both nonces, so no packet of
   an earlier session, or of another bridge's, is valid in this one. The rig binds to
   the session (and the hello's address) on its first valid command, and takes a new
   session only while its leg is held and its current session is silent, or from the
   same bridge run at the same address (a bridge re-establishing its own link).
3. **Every packet** carries an HMAC-SHA256 tag (16 bytes) under the handshake key
   (hello, welcome, refuse) or the session key (state, command).
4. **Windows.** A sequence number must be newer than the newest accepted one and at most
   ``SEQ_WINDOW`` ahead (RFC 1982 arithmetic, a 64-packet bitmap tells replays from late
   packets); a state's step must increase and may run ahead of its sequence number by
   at most ``STALL_WINDOW_S`` of rig periods (missed periods of a stalled rig). Anything
   outside is rejected and counted, never adopted: a link whose packets stay outside
   goes silent and the bridge opens a new session.

Every rejection is counted by reason (``rejected``); ``status()`` gives the counters as
strings for /diagnostics.
"""

from __future__ import annotations

import ipaddress
import math
import os
import socket
import stat
import sys
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from . import protocol as P

KEY_FILE_ENV = "PROSTHESIS_RIG_KEY_FILE"
KEY_ENV = "PROSTHESIS_RIG_KEY"
MIN_KEY_BYTES = 16
NEW_KEY_BYTES = 32
# Known to everyone: a link on it has sessions and integrity, but anyone can make a session.
PUBLIC_LOOPBACK_KEY = b"PLEG/2 public loopback key: authenticates nothing"

SEQ_WINDOW = 1 << 16  # 65 s of states at 1 kHz: a jump beyond it is rejected (seq_jump)
REPLAY_BITMAP = 64  # packets behind the newest told apart as replayed or late
STALL_WINDOW_S = 1.0  # a state's step may run ahead of its seq by this many seconds of periods
REHANDSHAKE_S = 0.1  # the bridge opens a new session after this long without a valid state
MAX_PENDING = 16  # welcomed, unconfirmed sessions the rig keeps (one per source address)


# --- keys ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class RigKey:
    """The shared secret of one rig and where it came from (``source``, for messages)."""

    secret: bytes = field(repr=False)
    source: str

    @property
    def authenticated(self) -> bool:
        return self.secret != PUBLIC_LOOPBACK_KEY

    def describe(self) -> str:
        if not self.authenticated:
            return "public loopback key (no rig key given): sessions and integrity, no authentication"
        return f"HMAC-SHA256-128, key from {self.source}"


def parse_key(text: str, where: str) -> bytes:
    """A key written as hex digits (whitespace ignored), at least MIN_KEY_BYTES bytes."""
    digits = "".join(text.split())
    try:
        secret = bytes.fromhex(digits)
    except ValueError:
        raise ValueError(f"{where}: a rig key is hex digits (e.g. from `python -m hardware_bridge.link "
                         f"keygen FILE`), this is not") from None
    if len(secret) < MIN_KEY_BYTES:
        raise ValueError(f"{where}: the rig key has {len(secret)} bytes, at least {MIN_KEY_BYTES} "
                         f"are needed ({2 * NEW_KEY_BYTES} hex digits recommended)")
    return secret


def read_key_file(path: str | os.PathLike) -> RigKey:
    """Read a key file; refused (ValueError naming the file) if missing, unreadable, open
    to group or others, or not a key."""
    p = Path(path)
    where = f"rig key file {str(p)!r}"
    try:
        st = p.stat()
    except OSError as exc:
        raise ValueError(f"{where}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise ValueError(f"{where} is not a regular file")
    if st.st_mode & 0o077:
        raise ValueError(f"{where} is open to group or others (mode {stat.S_IMODE(st.st_mode):04o}): "
                         f"run chmod 600 {p}")
    try:
        text = p.read_bytes().decode("ascii")
    except OSError as exc:
        raise ValueError(f"{where}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ValueError(f"{where}: a rig key is hex digits, this file is not text") from None
    return RigKey(parse_key(text, where), f"file {p}")


def is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def resolve_key(key_file: str | None, environ: Mapping[str, str], host: str) -> RigKey:
    """The rig's key: ``key_file`` if given, else the file named by $PROSTHESIS_RIG_KEY_FILE,
    else the hex key in $PROSTHESIS_RIG_KEY. With none, a loopback ``host`` gets the public
    key; any other host is refused (ValueError saying how to give one)."""
    if key_file:
        return read_key_file(key_file)
    if environ.get(KEY_FILE_ENV):
        return read_key_file(environ[KEY_FILE_ENV])
    if environ.get(KEY_ENV):
        return RigKey(parse_key(environ[KEY_ENV], f"${KEY_ENV}"), f"${KEY_ENV}")
    if is_loopback(host):
        return RigKey(PUBLIC_LOOPBACK_KEY, "public")
    raise ValueError(f"no rig key for {host}, which is not a loopback address: set ${KEY_FILE_ENV} "
                     f"to a key file (mode 0600; `python -m hardware_bridge.link keygen FILE` makes one) "
                     f"or ${KEY_ENV} to the key in hex. The key never goes on the command line.")


def write_new_key(path: str | os.PathLike) -> None:
    """A fresh random key in a new file, mode 0600 (refuses to overwrite)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(os.urandom(NEW_KEY_BYTES).hex() + "\n")


# --- the sequence window ------------------------------------------------------------------------

class SequenceWindow:
    """The newest accepted 32-bit sequence number and which of the 64 before it were seen.

    ``check(seq)`` gives None (newer, within ``max_jump``) or the rejection reason:
    ``seq_jump`` (too far ahead), ``replay`` (already accepted), ``late`` (older than the
    newest, not seen: reordered or an old copy), ``too_old`` (behind the bitmap), ``zero_seq``.
    """

    def __init__(self, max_jump: int = SEQ_WINDOW, newest: int = 0) -> None:
        self.max_jump = max_jump
        self.newest = newest
        self._seen = 0  # bit i: newest − i was accepted

    def check(self, seq: int) -> str | None:
        if seq == 0:
            return "zero_seq"
        d = P.seq_delta(seq, self.newest)
        if d > 0:
            return "seq_jump" if d > self.max_jump else None
        if -d >= REPLAY_BITMAP:
            return "too_old"
        return "replay" if (self._seen >> -d) & 1 else "late"

    def accept(self, seq: int) -> int:
        """Adopt ``seq`` (checked before); returns how many sequence numbers were skipped."""
        d = P.seq_delta(seq, self.newest)
        self._seen = ((self._seen << d) | 1) & ((1 << REPLAY_BITMAP) - 1) if d < REPLAY_BITMAP else 1
        self.newest = seq
        return d - 1


def _random_run_id(nonce: Callable[[int], bytes]) -> int:
    return int.from_bytes(nonce(4), "little") or 1


@dataclass(frozen=True)
class Session:
    """RigLink.receive: a session was opened (``restart``: by a rig run other than the last)."""

    session: int
    rig_run: int
    restart: bool
    held: bool


@dataclass(frozen=True)
class Refusal:
    """RigLink.receive: the rig refused our hello (``reason``: busy, not_peer)."""

    reason: str


# --- the bridge's end ---------------------------------------------------------------------------

class RigLink:
    """The bridge's end of the rig link: handshake, authentication, windows, counters.

    ``receive`` takes every datagram and returns a valid new ``StatePacket``, a
    ``Session`` or ``Refusal`` event, or None (rejected and counted, or ignored);
    ``hello`` gives a hello when one is due; ``command`` seals a command in the session.
    """

    def __init__(self, key: RigKey, rig_addr: tuple[str, int], *, rate_hz: float,
                 stale_s: float = 0.010, hello_period_s: float = 0.010, rehandshake_s: float = REHANDSHAKE_S,
                 nonce: Callable[[int], bytes] = os.urandom) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        self.key = key
        self.rig_addr = rig_addr
        self.stale_s, self.hello_period_s, self.rehandshake_s = stale_s, hello_period_s, rehandshake_s
        self.max_stall = max(1, round(rate_hz * STALL_WINDOW_S))
        self._key = key.secret
        self._hs = P.handshake_mac(key.secret)
        self._nonce = nonce
        self.run_id = _random_run_id(nonce)
        self._hello_nonce: bytes | None = None
        self._hello_seq = 0
        self._last_hello_s = -math.inf
        self._welcomed: tuple | None = None  # (run, nonces) of the welcome that opened the session
        self.session: int | None = None
        self.rig_run: int | None = None
        self._mac: P.Mac | None = None
        self._session_s = -math.inf
        self._states = SequenceWindow()
        self._last_step: int | None = None
        self._cmd_seq = 0
        self.newest_seq = 0  # of the newest accepted state: the answers_seq of commands
        self.closed = False
        self.last_rx_s: float | None = None
        self._stale = True
        self.rejected: Counter[str] = Counter()
        self.refusals: Counter[str] = Counter()
        self.last_refusal: str | None = None
        self.handshakes = 0
        self.restarts = 0
        self.received = 0
        self.lost = 0
        self.gaps = 0
        self.stale_events = 0

    # --- outgoing -----------------------------------------------------------------------------
    def hello(self, now_s: float) -> bytes | None:
        """A hello when one is due: no session yet, or no valid state for ``rehandshake_s``
        (the rig restarted or the link broke), at most every ``hello_period_s``."""
        if self.closed or now_s - self._last_hello_s < self.hello_period_s:
            return None
        if self.session is not None:
            heard = self._session_s if self.last_rx_s is None else max(self.last_rx_s, self._session_s)
            if now_s - heard <= self.rehandshake_s:
                return None
        if self._hello_nonce is None:
            self._hello_nonce = self._nonce(P.NONCE_SIZE)
        self._last_hello_s = now_s
        self._hello_seq = P.seq_next(self._hello_seq)
        return P.encode_hello(P.HelloPacket(self.run_id, self._hello_seq, self._hello_nonce), self._hs)

    def command(self, effort, *, safe: bool, stamp_ns: int, close: bool = False) -> bytes | None:
        """A command in the session (None without one); ``close`` ends the session."""
        if self._mac is None or self.session is None:
            return None
        self._cmd_seq = P.seq_next(self._cmd_seq)
        flags = (P.COMMAND_SAFE if safe or close else 0) | (P.COMMAND_CLOSE if close else 0)
        data = P.encode_command(P.CommandPacket(self.session, self._cmd_seq, stamp_ns, self.newest_seq,
                                                tuple(effort), flags), self._mac)
        if close:
            self._mac, self.closed = None, True
        return data

    @property
    def command_seq(self) -> int:
        """The sequence number of the last command sealed."""
        return self._cmd_seq

    # --- incoming -----------------------------------------------------------------------------
    def receive(self, data: bytes, addr, now_s: float) -> P.StatePacket | Session | Refusal | None:
        if addr != self.rig_addr:
            return self._reject("wrong_source")
        try:
            header = P.parse_header(data)
            if header.kind == P.KIND_STATE:
                return self._on_state(data, header, now_s)
            if header.kind in (P.KIND_WELCOME, P.KIND_REFUSE):
                return self._on_handshake(data, header, now_s)
            return self._reject("wrong_kind")
        except P.PacketError as exc:
            return self._reject(exc.reason)

    def _on_state(self, data: bytes, header: P.Header, now_s: float) -> P.StatePacket | None:
        if self._mac is None:
            return self._reject("no_session")
        if header.session != self.session:
            return self._reject("wrong_session")
        p = P.open_packet(data, header, self._mac)
        reason = self._states.check(p.seq)
        if reason is None and self._last_step is not None:
            if p.step <= self._last_step:
                reason = "step_back"
            elif p.step - self._last_step - P.seq_delta(p.seq, self._states.newest) > self.max_stall:
                reason = "step_jump"
        if reason is not None:
            return self._reject(reason)
        skipped = self._states.accept(p.seq)
        if skipped:
            self.gaps += 1
            self.lost += skipped
        self._last_step = p.step
        self.newest_seq = p.seq
        self.received += 1
        self.last_rx_s = now_s
        self._stale = False
        return p

    def _on_handshake(self, data: bytes, header: P.Header, now_s: float) -> Session | Refusal | None:
        p = P.open_packet(data, header, self._hs)
        if self._hello_nonce is None or p.bridge_nonce != self._hello_nonce:
            if isinstance(p, P.WelcomePacket) and (p.run, p.bridge_nonce, p.rig_nonce) == self._welcomed:
                return None  # the rig answered a repeated hello again
            return self._reject("stale_handshake")
        if isinstance(p, P.RefusePacket):
            self.refusals[p.reason_name] += 1
            self.last_refusal = p.reason_name
            return Refusal(p.reason_name)
        assert isinstance(p, P.WelcomePacket)
        self.session, self._mac = P.session_keys(self._key, p.bridge_nonce, p.rig_nonce, self.run_id, p.run)
        restart = self.rig_run is not None and p.run != self.rig_run
        self.rig_run = p.run
        self.restarts += restart
        self.handshakes += 1
        self._welcomed, self._hello_nonce = (p.run, p.bridge_nonce, p.rig_nonce), None
        self._session_s = now_s
        self._states, self._last_step, self._cmd_seq, self.newest_seq = SequenceWindow(), None, 0, 0
        self.last_refusal = None
        return Session(self.session, p.run, restart, bool(p.status & P.RIG_HELD))

    def _reject(self, reason: str) -> None:
        self.rejected[reason] += 1
        return None

    # --- state --------------------------------------------------------------------------------
    def stale(self, now_s: float) -> bool:
        """True when no valid state arrived within ``stale_s``; counts each onset once."""
        fresh = self.last_rx_s is not None and now_s - self.last_rx_s <= self.stale_s
        if not fresh and not self._stale:
            self.stale_events += 1
        self._stale = not fresh
        return self._stale

    def state_name(self) -> str:
        if self.closed:
            return "closed"
        if self.session is None:
            return f"refused: {self.last_refusal}" if self.last_refusal else "handshaking"
        return "stale" if self._stale else "up"

    def status(self) -> dict[str, str]:
        out = {"rig_auth": self.key.describe(), "link": self.state_name(),
               "rig_session": f"{self.session:#010x}" if self.session is not None else "none",
               "rig_run": f"{self.rig_run:#010x}" if self.rig_run is not None else "none",
               "handshakes": str(self.handshakes), "rig_restarts": str(self.restarts),
               "states_received": str(self.received), "states_lost": str(self.lost),
               "sequence_gaps": str(self.gaps), "rig_stale_events": str(self.stale_events),
               "rig_stale": str(self._stale).lower()}
        for reason, n in sorted(self.refusals.items()):
            out[f"refusals.{reason}"] = str(n)
        return out


# --- the rig's end ------------------------------------------------------------------------------

@dataclass
class _Pending:
    """A welcome sent, not yet confirmed by a command of the session it opens."""

    addr: tuple
    bridge_run: int
    bridge_nonce: bytes
    rig_nonce: bytes
    session: int
    mac: P.Mac


class RigSideLink:
    """The rig's end: which hello may open a session, which command may be applied.

    ``receive(data, addr, now_s, held=...)`` returns ``(command, reply)``: the command to
    apply (None if rejected or not a command) and a datagram to send back to ``addr``
    (welcome or refuse) or None. States go only to ``peer``, sealed by ``seal_state``.
    """

    def __init__(self, key: RigKey, *, watchdog_s: float, peer: tuple[str, int] | None = None,
                 nonce: Callable[[int], bytes] = os.urandom) -> None:
        self.key = key
        self._key = key.secret
        self._hs = P.handshake_mac(key.secret)
        self._nonce = nonce
        self.run_id = _random_run_id(nonce)
        self.watchdog_s = watchdog_s
        self.only_from = peer
        self.peer: tuple | None = None
        self.session: int | None = None
        self._mac: P.Mac | None = None
        self._bridge_run: int | None = None
        self._bound_nonce: bytes | None = None
        # Welcomes not yet confirmed, one per source address: a hello replayed from elsewhere
        # cannot displace the real bridge's before its first command arrives.
        self._pending: dict[tuple, _Pending] = {}
        self._commands = SequenceWindow()
        self._last_command_s: float | None = None
        self._reply_seq = 0
        self._state_seq = 0
        self.rejected: Counter[str] = Counter()
        self.refused: Counter[str] = Counter()
        self.sessions = 0
        self.closes = 0

    def live(self, now_s: float) -> bool:
        """The bound session's bridge sent a valid command within the watchdog time."""
        return self._last_command_s is not None and now_s - self._last_command_s <= self.watchdog_s

    def _may_open(self, addr, bridge_run: int, now_s: float, held: bool) -> bool:
        if self.session is None:
            return True
        if addr == self.peer and bridge_run == self._bridge_run:
            return True  # the bound bridge re-establishing its own link
        return held and not self.live(now_s)

    def receive(self, data: bytes, addr, now_s: float, *,
                held: bool) -> tuple[P.CommandPacket | None, bytes | None]:
        try:
            header = P.parse_header(data)
            if header.kind == P.KIND_HELLO:
                return None, self._on_hello(data, header, addr, now_s, held)
            if header.kind == P.KIND_COMMAND:
                return self._on_command(data, header, addr, now_s, held), None
            self._reject("wrong_kind")
        except P.PacketError as exc:
            self._reject(exc.reason)
        return None, None

    def _on_hello(self, data: bytes, header: P.Header, addr, now_s: float, held: bool) -> bytes | None:
        p = P.open_packet(data, header, self._hs)
        pending = self._pending.get(addr)
        if pending is not None and pending.bridge_nonce == p.nonce:
            return self._welcome(pending.bridge_nonce, pending.rig_nonce, held)  # it was lost: again
        if addr == self.peer and p.nonce == self._bound_nonce:
            return None  # a repeat of the hello that opened the bound session (sent before the welcome)
        if self.only_from is not None and addr != self.only_from:
            return self._refuse(p, P.REFUSE_NOT_PEER)
        if not self._may_open(addr, p.run, now_s, held):
            return self._refuse(p, P.REFUSE_BUSY)
        rig_nonce = self._nonce(P.NONCE_SIZE)
        session, mac = P.session_keys(self._key, p.nonce, rig_nonce, p.run, self.run_id)
        self._pending.pop(addr, None)
        if len(self._pending) >= MAX_PENDING:
            del self._pending[next(iter(self._pending))]  # the oldest
        self._pending[addr] = _Pending(addr, p.run, p.nonce, rig_nonce, session, mac)
        return self._welcome(p.nonce, rig_nonce, held)

    def _welcome(self, bridge_nonce: bytes, rig_nonce: bytes, held: bool) -> bytes:
        self._reply_seq = P.seq_next(self._reply_seq)  # a repeat is a new packet (its own fate on the wire)
        return P.encode_welcome(P.WelcomePacket(self.run_id, self._reply_seq, bridge_nonce, rig_nonce,
                                                P.RIG_HELD if held else 0), self._hs)

    def _refuse(self, hello: P.HelloPacket, reason: int) -> bytes:
        self.refused[P.REFUSE_NAMES[reason]] += 1
        self._reply_seq = P.seq_next(self._reply_seq)
        return P.encode_refuse(P.RefusePacket(self.run_id, self._reply_seq, hello.nonce, reason), self._hs)

    def _on_command(self, data: bytes, header: P.Header, addr, now_s: float,
                    held: bool) -> P.CommandPacket | None:
        pending = next((q for q in self._pending.values() if q.session == header.session), None)
        if pending is not None:
            if addr != pending.addr:
                return self._reject("wrong_source")
            p = P.open_packet(data, header, pending.mac)
            if not self._may_open(addr, pending.bridge_run, now_s, held):
                del self._pending[addr]
                return self._reject("busy")  # another session took the leg in between
            window = SequenceWindow()
            reason = window.check(p.seq)
            if reason is not None:
                return self._reject(reason)
            self.peer, self.session, self._mac = pending.addr, pending.session, pending.mac
            self._bridge_run, self._bound_nonce = pending.bridge_run, pending.bridge_nonce
            self._commands, self._state_seq = window, 0
            self._pending.clear()
            self.sessions += 1
        elif self.session is not None and header.session == self.session:
            if addr != self.peer:
                return self._reject("wrong_source")
            p = P.open_packet(data, header, self._mac)
            reason = self._commands.check(p.seq)
            if reason is not None:
                return self._reject(reason)
        else:
            known = self.session is not None or self._pending
            return self._reject("wrong_session" if known else "no_session")
        self._commands.accept(p.seq)
        self._last_command_s = now_s
        if p.flags & P.COMMAND_CLOSE:
            self.peer = self.session = self._mac = self._bridge_run = self._bound_nonce = None
            self._last_command_s = None
            self.closes += 1
        return p

    def _reject(self, reason: str) -> None:
        self.rejected[reason] += 1
        return None

    def seal_state(self, p: P.StatePacket) -> tuple[bytes, int] | None:
        """The state sealed for the bound peer, with the session's id and next sequence
        number (``p.session`` and ``p.seq`` are replaced), and that number; None unbound."""
        if self._mac is None or self.session is None:
            return None
        self._state_seq = P.seq_next(self._state_seq)
        return P.encode_state(p, self._mac, session=self.session, seq=self._state_seq), self._state_seq

    def status(self) -> dict:
        return {"auth": self.key.describe(), "sessions": self.sessions, "closes": self.closes,
                "handshakes_refused": dict(self.refused), "bound": self.session is not None}


# --- the command line: keys -----------------------------------------------------------------------

def source_address(rig_addr: tuple[str, int]) -> str:
    """The local address of the interface that routes to ``rig_addr`` (no packet is sent);
    ValueError if none does."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.connect(rig_addr)
        except OSError as exc:
            raise ValueError(f"no route to the rig at {rig_addr[0]}:{rig_addr[1]}: "
                             f"{exc.strerror or exc}") from None
        return probe.getsockname()[0]


def main(argv=None) -> int:
    """``python -m hardware_bridge.link keygen FILE`` | ``check HOST``."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m hardware_bridge.link",
                                     description="Rig keys: make one, or check that one is set.")
    sub = parser.add_subparsers(dest="command", required=True)
    gen = sub.add_parser("keygen", help="write a new random key to FILE (mode 0600, never overwrites)")
    gen.add_argument("file")
    check = sub.add_parser("check", help=f"exit 2 unless a usable key is set (${KEY_FILE_ENV}, ${KEY_ENV}) "
                                         "for a rig at HOST (a loopback HOST may go without)")
    check.add_argument("host")
    args = parser.parse_args(argv)
    if args.command == "keygen":
        try:
            write_new_key(args.file)
        except OSError as exc:
            parser.error(f"cannot create {args.file}: {exc.strerror or exc}")
        print(f"rig key written to {args.file} (mode 0600): give it to the rig and to the bridge "
              f"(${KEY_FILE_ENV}={args.file})")
        return 0
    try:
        key = resolve_key(None, os.environ, socket.gethostbyname(args.host))
    except socket.gaierror as exc:
        parser.error(f"rig host {args.host!r} does not resolve: {exc}")
    except ValueError as exc:
        parser.error(str(exc))
    print(f"rig {args.host}: {key.describe()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
