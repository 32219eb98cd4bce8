"""The rig link's authentication: its cost per packet, and its effect on a round trip.

    .venv/bin/python benchmarks/bench_link.py [--blocks 20] [--block 500] [--json]

1. **Per packet** (one process, ``timeit``, median of 7 repeats): the tag alone
   (HMAC-SHA256-128 as ``protocol.Mac`` computes it, next to a copy of a keyed ``hmac.new``
   object, ``hmac.digest`` one-shot, a fresh ``hmac.new`` per packet, and the CRC32 of
   protocol version 1), then each end's
   whole work per packet: the rig sealing a state and checking a command
   (``RigSideLink``), the bridge checking a state and sealing a command (``RigLink``).
2. **Round trip** (two processes over loopback UDP, the link path only): the rig side seals
   a state and sends it; the bridge side receives it through ``RigLink.receive`` and
   answers with ``RigLink.command`` at once; the rig side checks the answer through
   ``RigSideLink.receive``. Measured on the rig side from before sealing to after the
   check, four tags per round trip, like the emulator's ``cmd_latency_ns`` plus its own
   sealing and checking. Two link pairs run side by side, alternating in blocks: one as
   the stack runs it, one whose session tags are a CRC32 (padded to the same 16 bytes) in
   place of the HMAC; the difference of the two is the HMAC's share of the round trip.

Timings depend on the machine's load: run it under ``quiet`` with ``benchmarks/timer_floor.py``
in the same minute.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import hmac
import json
import os
import select
import socket
import subprocess
import sys
import time
import timeit
import zlib
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from hardware_bridge import protocol as P  # noqa: E402
from hardware_bridge.link import RigKey, RigLink, RigSideLink, Session  # noqa: E402

KEY = RigKey(bytes(range(32)), "benchmark")
STATE = P.StatePacket(0, 0, step=1, rig_time_ns=123, q=(0.01, 1.2, 0.3), dq=(0.1, -0.2, 0.3),
                      effort=(350.0, -12.5, 4.25), grf=(20.0, 100.0), cmd_seq=7, cmd_latency_ns=150_000)
EFFORT = (350.0, -12.5, 4.25)


class Crc32Tag(P.Mac):
    """The baseline: a CRC32 where the HMAC goes, padded to the tag's 16 bytes (what version 1
    checked, in the same place and the same packet size). Benchmark only: authenticates nothing."""

    def __init__(self) -> None:  # noqa: D107 - no key
        pass

    def tag(self, data: bytes) -> bytes:
        return zlib.crc32(data).to_bytes(4, "little") * 4


def _median_us(stmt, number: int) -> float:
    return float(np.median(timeit.repeat(stmt, number=number, repeat=7)) / number * 1e6)


def per_packet(number: int = 20_000) -> dict:
    state_bytes = P.encode_state(STATE, P.Mac(KEY.secret))[:-P.TAG_SIZE]
    mac = P.Mac(KEY.secret)
    keyed = hmac.new(KEY.secret, digestmod="sha256")

    def hmac_copy():
        h = keyed.copy()
        h.update(state_bytes)
        return h.digest()[:16]

    tags = {
        "Mac.tag (keyed SHA-256 states copied, the stack's)": lambda: mac.tag(state_bytes),
        "a copy of one hmac.new object per packet": hmac_copy,
        "hmac.digest one-shot": lambda: hmac.digest(KEY.secret, state_bytes, "sha256")[:16],
        "hmac.new per packet": lambda: hmac.new(KEY.secret, state_bytes, hashlib.sha256).digest()[:16],
        "zlib.crc32 (protocol version 1)": lambda: zlib.crc32(state_bytes),
    }
    out = {"tag_of_a_state_us": {name: _median_us(f, number) for name, f in tags.items()}}
    # Each end's whole work per packet, in a session (windows and counters included), with the
    # HMAC and with the CRC32 in its place; repeats interleaved, so drift hits both alike.
    samples = {variant: {} for variant in VARIANTS}
    for _ in range(7):
        for variant in VARIANTS:
            for name, seconds in _link_work(variant, number).items():
                samples[variant].setdefault(name, []).append(seconds / number * 1e6)
    out["per_packet_us"] = {v: {name: float(np.median(t)) for name, t in ops.items()}
                            for v, ops in samples.items()}
    out["link_work_per_round_trip_us"] = {v: sum(ops.values()) for v, ops in out["per_packet_us"].items()}
    # The emulator stamps a state before sealing it and a command on arrival, before checking
    # it: three of the four are inside its cmd_latency_ns (docs/hardware.md, the rig round trip).
    hmac_us, crc_us = out["per_packet_us"]["hmac"], out["per_packet_us"]["crc32"]
    out["hmac_in_the_rigs_round_trip_us"] = sum(hmac_us[k] - crc_us[k] for k in list(hmac_us)[:3])
    return out


VARIANTS = ("hmac", "crc32")


def _session(variant: str) -> tuple[RigLink, RigSideLink]:
    bridge = RigLink(KEY, ("127.0.0.1", 1), rate_hz=1000.0)
    rig = RigSideLink(KEY, watchdog_s=1e9)
    _, welcome = rig.receive(bridge.hello(0.0), ("127.0.0.1", 2), 0.0, held=True)
    assert isinstance(bridge.receive(welcome, ("127.0.0.1", 1), 0.0), Session)
    rig.receive(bridge.command((0.0, 0.0, 0.0), safe=True, stamp_ns=0), ("127.0.0.1", 2), 0.0, held=True)
    if variant == "crc32":
        bridge._mac = rig._mac = Crc32Tag()
    return bridge, rig


def _link_work(variant: str, number: int) -> dict[str, float]:
    """Seconds for ``number`` of each of the four packet operations of one round trip."""
    bridge, rig = _session(variant)
    states = [rig.seal_state(dataclasses.replace(STATE, step=k))[0] for k in range(1, number + 1)]
    commands = [bridge.command(EFFORT, safe=False, stamp_ns=0) for _ in range(number)]
    si, ci = iter(states), iter(commands)
    rig_addr, bridge_addr = ("127.0.0.1", 1), ("127.0.0.1", 2)
    out = {
        "rig: seal a state (RigSideLink.seal_state)": timeit.timeit(
            lambda: rig.seal_state(STATE), number=number),
        "bridge: check a state (RigLink.receive)": timeit.timeit(
            lambda: bridge.receive(next(si), rig_addr, 0.0), number=number),
        "bridge: seal a command (RigLink.command)": timeit.timeit(
            lambda: bridge.command(EFFORT, safe=False, stamp_ns=0), number=number),
        "rig: check a command (RigSideLink.receive)": timeit.timeit(
            lambda: rig.receive(next(ci), bridge_addr, 0.0, held=False), number=number),
    }
    assert not bridge.rejected and not rig.rejected, (bridge.rejected, rig.rejected)
    return out


# --- the round trip ---------------------------------------------------------------------------

def _ready(socks: list[socket.socket], spin: bool) -> list[socket.socket]:
    if not spin:
        return select.select(socks, [], [], 0.05)[0]
    while True:  # poll without sleeping: no wake-up in the path
        ready = select.select(socks, [], [], 0)[0]
        if ready:
            return ready


def serve_bridge(ports: list[int], baseline_port: int, spin: bool) -> int:
    """The child: a RigLink per rig socket, answering every state with a command at once."""
    socks, links = [], {}
    for port in ports:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        links[s] = RigLink(KEY, ("127.0.0.1", port), rate_hz=1000.0, hello_period_s=0.01)
        socks.append(s)
    while True:
        for s, link in links.items():
            if link.session is None:
                hello = link.hello(time.monotonic())
                if hello is not None:
                    s.sendto(hello, link.rig_addr)
        for s in (_ready(socks, spin) if all(link.session for link in links.values())
                  else select.select(socks, [], [], 0.05)[0]):
            data, addr = s.recvfrom(2048)
            if data == b"stop":
                return 0
            link = links[s]
            event = link.receive(data, addr, time.monotonic())
            if isinstance(event, Session):
                s.sendto(link.command((0.0, 0.0, 0.0), safe=True, stamp_ns=0), addr)  # binds it
                if link.rig_addr[1] == baseline_port:
                    link._mac = Crc32Tag()  # from here on: the session's tags only
            elif isinstance(event, P.StatePacket):
                s.sendto(link.command(EFFORT, safe=False, stamp_ns=0), addr)


def round_trips(blocks: int, block: int, spin: bool) -> dict:
    socks = {name: socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for name in ("hmac", "crc32")}
    for s in socks.values():
        s.bind(("127.0.0.1", 0))
        s.settimeout(10.0)  # a lost datagram on loopback fails the run instead of hanging it
    ports = {name: s.getsockname()[1] for name, s in socks.items()}
    child = subprocess.Popen([sys.executable, __file__, "--serve-bridge", str(ports["hmac"]),
                              str(ports["crc32"])] + (["--spin"] if spin else []), cwd=REPO)
    links = {name: RigSideLink(KEY, watchdog_s=1e9) for name in socks}
    peers = {}
    try:
        for name, s in socks.items():  # the handshake, then the first state
            deadline = time.monotonic() + 30.0
            while links[name].session is None:
                assert time.monotonic() < deadline, "the bridge side never opened a session"
                if select.select([s], [], [], 0.1)[0]:
                    data, addr = s.recvfrom(2048)
                    _, reply = links[name].receive(data, addr, time.monotonic(), held=True)
                    if reply is not None:
                        s.sendto(reply, addr)
            peers[name] = links[name].peer
            if name == "crc32":
                links[name]._mac = Crc32Tag()
        rtt = {name: [] for name in socks}
        step = 0
        for b in range(2 * blocks):
            name = ("hmac", "crc32")[b % 2]
            s, link, peer = socks[name], links[name], peers[name]
            times = rtt[name]
            for _ in range(block):
                step += 1
                t0 = time.perf_counter_ns()
                data, _ = link.seal_state(dataclasses.replace(STATE, step=step))
                s.sendto(data, peer)
                while True:
                    _ready([s], spin)
                    reply, addr = s.recvfrom(2048)
                    cmd, _ = link.receive(reply, addr, 0.0, held=False)
                    if cmd is not None and cmd.effort == EFFORT:
                        break
                times.append(time.perf_counter_ns() - t0)
        for name, s in socks.items():
            s.sendto(b"stop", peers[name])
    finally:
        try:
            child.wait(10)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()
        for s in socks.values():
            s.close()
    out = {}
    for name, times in rtt.items():
        arr = np.array(times) / 1e3
        out[name] = {"round_trips": int(arr.size), "p50_us": float(np.percentile(arr, 50)),
                     "p99_us": float(np.percentile(arr, 99)), "mean_us": float(arr.mean())}
    # Per block pair (one HMAC block, the CRC32 block right after it): drift cancels.
    a = np.array(rtt["hmac"]).reshape(blocks, block) / 1e3
    c = np.array(rtt["crc32"]).reshape(blocks, block) / 1e3
    diffs = np.median(a, axis=1) - np.median(c, axis=1)
    out["hmac_minus_crc32_p50_us"] = {"median_of_block_pairs": float(np.median(diffs)),
                                      "min": float(diffs.min()), "max": float(diffs.max()),
                                      "overall": out["hmac"]["p50_us"] - out["crc32"]["p50_us"]}
    return out


def _print_round_trip(title: str, rt: dict) -> None:
    print(title)
    for name in VARIANTS:
        r = rt[name]
        print(f"  {name:6s} p50 {r['p50_us']:7.2f} us  p99 {r['p99_us']:7.2f} us  "
              f"mean {r['mean_us']:7.2f} us")
    d = rt["hmac_minus_crc32_p50_us"]
    print(f"  HMAC - CRC32 at p50: {d['median_of_block_pairs']:.2f} us (median of block pairs; "
          f"range {d['min']:.2f} .. {d['max']:.2f}), {d['overall']:.2f} us overall")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--blocks", type=int, default=20, help="blocks per variant (default 20)")
    p.add_argument("--block", type=int, default=500, help="round trips per block (default 500)")
    p.add_argument("--number", type=int, default=20_000, help="calls per timeit repeat (default 20000)")
    p.add_argument("--wait", choices=("spin", "select", "both"), default="both",
                   help="how both ends wait for a datagram: polling (no wake-up in the path: the "
                        "link's own work), select() as the bridge and the emulator do, or both (default)")
    p.add_argument("--cpu-latency", type=int, default=None, metavar="US",
                   help="hold /dev/cpu_dma_latency at US during the round trips (as launch.sh --cpu-latency)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--serve-bridge", nargs=2, type=int, metavar=("HMAC_PORT", "CRC32_PORT"),
                   help=argparse.SUPPRESS)
    p.add_argument("--spin", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.serve_bridge:
        return serve_bridge(list(args.serve_bridge), args.serve_bridge[1], args.spin)
    if args.blocks < 1 or args.block < 1 or args.number < 1:
        p.error("--blocks, --block and --number must be >= 1")
    from stack_common import cpu_latency

    if args.cpu_latency is not None and not 0 <= args.cpu_latency <= cpu_latency.MAX_US:
        p.error(f"--cpu-latency must be in 0..{cpu_latency.MAX_US}, got {args.cpu_latency}")
    results = {"load_average": os.getloadavg(), **per_packet(args.number), "cpu_latency_us": args.cpu_latency}
    waits = ("spin", "select") if args.wait == "both" else (args.wait,)
    try:
        with cpu_latency.held(args.cpu_latency) if args.cpu_latency is not None else contextlib.nullcontext():
            for wait in waits:
                results[f"round_trip_{wait}"] = round_trips(args.blocks, args.block, wait == "spin")
    except cpu_latency.CpuLatencyRefused as exc:
        p.error(f"--cpu-latency: {exc}")
    if args.json:
        print(json.dumps(results))
        return 0
    print(f"rig link authentication, load average {results['load_average']}")
    print("tag of one state packet (132 bytes), median of 7 repeats:")
    for name, us in results["tag_of_a_state_us"].items():
        print(f"  {name:52s} {us:6.2f} us")
    print("each end's work per packet, in a session, median of 7 interleaved repeats:")
    print(f"  {'':52s} {'HMAC':>8s} {'CRC32':>8s}")
    for name in results["per_packet_us"]["hmac"]:
        h, c = (results["per_packet_us"][v][name] for v in VARIANTS)
        print(f"  {name:52s} {h:6.2f} us {c:6.2f} us")
    work = results["link_work_per_round_trip_us"]
    print(f"  {'the four, one round trip':52s} {work['hmac']:6.2f} us {work['crc32']:6.2f} us"
          f"   (HMAC - CRC32: {work['hmac'] - work['crc32']:.2f} us)")
    rig = results["hmac_in_the_rigs_round_trip_us"]
    print(f"  HMAC - CRC32 inside the rig's round-trip figure (its seal, the bridge's check and seal): "
          f"{rig:.2f} us")
    held_text = "" if args.cpu_latency is None else f", CPU latency held at {args.cpu_latency} us"
    for wait in waits:
        how = "polling" if wait == "spin" else "in select()"
        _print_round_trip(f"link round trip over loopback, {args.blocks} x {args.block} per variant, "
                          f"alternating blocks, both ends {how}{held_text}:", results[f"round_trip_{wait}"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
