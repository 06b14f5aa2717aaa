"""An impaired wire between the two hosts (``--split-hosts --wire DELAY_MS:LOSS``): frames are
delayed and lost *below* DDS, where its reliable QoS can repair what is lost.

The CAV nodes' injector (:mod:`cav_core.impairment` in the node) drops whole messages above DDS:
no DDS mechanism sees those losses, so reliable and best-effort topics behave alike under it. To
measure what the QoS choice changes, the loss has to hit the packets. This kernel has no
``netem`` (nor a ``tc`` drop action, iptables or nft), so the wire is a user-space relay: a third
network namespace sits between the road side and the vehicles, holding the far end of each
host's veth, and this process forwards every Ethernet frame from one to the other through a
seeded :class:`~cav_core.impairment.ImpairedLink` per direction, the same link model as the
nodes' injector (exponential one-way delay of the given mean, FIFO, independent loss):

- IPv4 frames (every DDS packet: the hosts speak UDP only) go through the link; others (ARP)
  pass at once, so the hosts always find each other;
- loss is per frame, as on a real link: a datagram larger than the MTU travels as IP fragments
  and is lost if any of them is;
- a forwarded UDP datagram's checksum is cleared (0: "none", legal in IPv4): a veth leaves the
  checksum to be completed by the hardware it does not have, and a frame re-sent from a packet
  socket would otherwise arrive with a partial one and be dropped.

Loss is what the wire is for. Its delay is the same model on a whole link, and that compounds:
one FIFO per direction carries every frame, and a frame's draw only ever adds to the wait of the
frames queued behind it, so a burst of a state's frames (some 40) leaves with the largest of
their draws, several times the mean asked for. A delay per message and node is the nodes'
injector's (``--impair``), which the delay table uses.

The wire is clean until the relay gets ``SIGUSR1``, which the launcher sends as soon as it reads
the bridge's "matched" event (every topic matched, stepping begins): discovery and the nodes'
bring-up (lifecycle services) cross a clean link, and the impairment hits the run's messages, as
the nodes' injector does (a CAV node respawned later comes up over the impaired link). Over a
link lossy from the start, bring-up did not always finish within the launcher's 120 s here
(docs/across-hosts.md).

The hosts keep their addresses on one /30; to them the wire is a switch that loses frames. The
relay writes its counts (frames offered, lost, forwarded each way; frames passed untouched) as
JSON to ``--out`` when stopped (SIGTERM or SIGINT). The launcher polls it with its children: a
relay that dies (whatever its exit code) stops the run at once, naming the relay and its code,
since no frame crosses between the hosts without it.

Run by the launcher inside the wire namespace: ``python -m stack.wire --road IF --vehicles IF
--delay-ms 20 --loss 0.05 --seed 0 --out FILE``. Needs ``CAP_NET_RAW`` (root).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import select
import signal
import socket
import struct
import sys
import time
from pathlib import Path

from cav_core.impairment import INBOUND, OUTBOUND, ImpairedLink, Impairment

WIRE_LINK_ID = 8
"""The links' slot in the draws' seed ``(seed, slot, direction)``: after the 8 CAV slots, so the
wire never draws what a node's injector draws."""
ETH_P_ALL = 0x0003
SOCKET_BUFFER_BYTES = 16 << 20
"""Receive and send buffer of each packet socket."""
_SO_RCVBUFFORCE, _SO_SNDBUFFORCE = 33, 32
_SOL_PACKET, _PACKET_STATISTICS, _PACKET_IGNORE_OUTGOING = 263, 6, 23
ETHERTYPE_IPV4 = b"\x08\x00"
IPPROTO_UDP = 17
_ETH_HEADER = 14
MAX_FRAME = 65536


def is_ipv4(frame: bytes) -> bool:
    """Whether an Ethernet frame carries IPv4 (the frames the wire impairs)."""
    return len(frame) >= _ETH_HEADER + 20 and frame[12:14] == ETHERTYPE_IPV4


def is_fragment(frame: bytes) -> bool:
    """Whether an IPv4 frame is a fragment of a larger datagram (more fragments, or an offset)."""
    return is_ipv4(frame) and struct.unpack_from("!H", frame, _ETH_HEADER + 6)[0] & 0x3FFF != 0


def clear_udp_checksum(frame: bytes) -> bytes:
    """The frame with its UDP checksum set to 0 (none) if it is the first (or only) fragment of
    an IPv4 UDP datagram; any other frame unchanged."""
    if not is_ipv4(frame) or frame[_ETH_HEADER + 9] != IPPROTO_UDP:
        return frame
    fragment_offset = struct.unpack_from("!H", frame, _ETH_HEADER + 6)[0] & 0x1FFF
    if fragment_offset != 0:
        return frame
    at = _ETH_HEADER + (frame[_ETH_HEADER] & 0x0F) * 4 + 6
    if len(frame) < at + 2:
        return frame
    return frame[:at] + b"\x00\x00" + frame[at + 2:]


class WireRelay:
    """Forwards frames between two interfaces of this namespace, through one impaired link per
    direction (``road -> vehicles``: :data:`~cav_core.impairment.INBOUND`, as for a node)."""

    def __init__(self, road_if: str, vehicles_if: str, impairment: Impairment) -> None:
        self.sockets = []
        for name in (road_if, vehicles_if):
            # Protocol 0 receives nothing until bound: no frame of another interface is queued
            # on this socket before it is bound to its own.
            sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, 0)
            # Room for the bursts of a stack's start (ten processes discovering each other) while
            # this process waits for a core: what overflows the buffer is lost unasked.
            for option, force in ((socket.SO_RCVBUF, _SO_RCVBUFFORCE),
                                  (socket.SO_SNDBUF, _SO_SNDBUFFORCE)):
                try:
                    sock.setsockopt(socket.SOL_SOCKET, force, SOCKET_BUFFER_BYTES)
                except OSError:  # without CAP_NET_ADMIN: as large as the system allows
                    sock.setsockopt(socket.SOL_SOCKET, option, SOCKET_BUFFER_BYTES)
            # Not even a copy of what this relay sends (half the frames to read); on an older
            # kernel the copies are skipped in _receive.
            with contextlib.suppress(OSError):
                sock.setsockopt(_SOL_PACKET, _PACKET_IGNORE_OUTGOING, 1)
            sock.bind((name, ETH_P_ALL))
            sock.setblocking(False)
            self.sockets.append(sock)
        self.links: list[ImpairedLink[bytes]] = [
            ImpairedLink(impairment, WIRE_LINK_ID, INBOUND),  # road side -> vehicles
            ImpairedLink(impairment, WIRE_LINK_ID, OUTBOUND),  # vehicles -> road side
        ]
        self.passed = [0, 0]
        """Non-IPv4 frames forwarded untouched, per direction."""
        self.forwarded = [0, 0]
        self.fragments = [0, 0]
        """IPv4 frames that were fragments of a larger datagram, per direction."""
        self.clean = [0, 0]
        """IPv4 frames forwarded before the impairment started, per direction."""
        self.kernel_drops = [0, 0]
        """Frames the kernel dropped because a socket's buffer was full, per direction."""
        self.send_errors = [0, 0]
        """Frames the far interface refused (a full queue, or the namespace going away)."""
        self.impairing = False
        """Set by :meth:`start_impairing` (``SIGUSR1``); until then every frame passes."""
        self.running = True

    def _send(self, side: int, frame: bytes) -> bool:
        """Send ``frame`` out of the far side of ``side``; a refusal is counted, never raised."""
        out = self.sockets[1 - side]
        for attempt in range(2):
            try:
                out.send(frame)
                return True
            except BlockingIOError:  # the interface's queue is full: wait for room, once
                if attempt == 0:
                    select.select([], [out], [], 0.05)
            except OSError:
                break
        self.send_errors[side] += 1
        return False

    def _receive(self, side: int, now_s: float) -> None:
        sock = self.sockets[side]
        while True:
            try:
                frame, address = sock.recvfrom(MAX_FRAME)
            except BlockingIOError:
                return
            if address[2] == socket.PACKET_OUTGOING:  # what this relay itself sent
                continue
            if not is_ipv4(frame):
                self.passed[side] += self._send(side, frame)
            elif self.impairing:
                self.fragments[side] += is_fragment(frame)
                self.links[side].offer(frame, now_s)
            else:
                self.clean[side] += self._send(side, clear_udp_checksum(frame))

    def _deliver(self, now_s: float) -> None:
        for side, link in enumerate(self.links):
            for frame in link.due(now_s):
                self.forwarded[side] += self._send(side, clear_udp_checksum(frame))

    def start_impairing(self) -> None:
        """From now on IPv4 frames go through the impaired links."""
        self.impairing = True

    def run(self) -> None:
        """Forward until :attr:`running` is cleared (a signal handler does it)."""
        while self.running:
            now = time.monotonic()
            due = [t for link in self.links if (t := link.next_due_s()) is not None]
            timeout = max(0.0, min(due) - now) if due else 0.2
            try:
                readable, _, _ = select.select(self.sockets, [], [], min(timeout, 0.2))
            except InterruptedError:
                continue
            now = time.monotonic()
            for sock in readable:
                self._receive(self.sockets.index(sock), now)
            self._deliver(time.monotonic())

    def _read_kernel_drops(self) -> None:
        """Add the kernel's drop counts of each socket (reading them resets them)."""
        for side, sock in enumerate(self.sockets):
            stats = sock.getsockopt(_SOL_PACKET, _PACKET_STATISTICS, 8)
            self.kernel_drops[side] += struct.unpack("II", stats)[1]

    def counts(self) -> dict[str, dict[str, int]]:
        """Per direction, once impairing: frames offered to the link, lost, forwarded, still
        queued, refused by the far interface (offered = lost + forwarded + queued + refused),
        and of the offered, IP fragments; before it: IPv4 frames forwarded clean; non-IP frames
        passed; frames the kernel dropped before the relay read them (a full buffer)."""
        self._read_kernel_drops()
        out = {}
        for side, key in ((0, "road_side_to_vehicles"), (1, "vehicles_to_road_side")):
            counts = self.links[side].counts()
            out[key] = {"offered": counts["offered"], "lost": counts["lost"],
                        "forwarded": self.forwarded[side], "passed_non_ip": self.passed[side],
                        "queued": counts["queued"], "send_errors": self.send_errors[side],
                        "ip_fragments": self.fragments[side],
                        "clean_before_start": self.clean[side],
                        "kernel_drops": self.kernel_drops[side]}
        return out


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m stack.wire`` (the launcher starts it in the wire namespace)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--road", required=True, help="interface towards the road side")
    parser.add_argument("--vehicles", required=True, help="interface towards the vehicles")
    parser.add_argument("--delay-ms", type=float, default=0.0)
    parser.add_argument("--loss", type=float, default=0.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True, help="JSON of the counts, at exit")
    args = parser.parse_args(argv)
    try:
        impairment = Impairment(args.delay_ms, args.loss, args.seed)
        relay = WireRelay(args.road, args.vehicles, impairment)
    except (ValueError, OSError) as exc:
        print(f"cav-wire: {exc}", file=sys.stderr, flush=True)
        return 2

    def stop(*_: object) -> None:
        relay.running = False

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGUSR1, lambda *_: relay.start_impairing())
    _stop_with_parent()
    print("cav-wire: forwarding", flush=True)
    try:
        relay.run()
    finally:  # the counts, whatever stopped the relay
        report = {**impairment.as_dict(), "unit": "ethernet frame", **relay.counts()}
        partial = args.out.with_suffix(".partial")
        partial.write_text(json.dumps(report, indent=1))
        partial.replace(args.out)  # whole or not at all
    return 0


def _stop_with_parent() -> None:
    """Ask the kernel for a SIGTERM when the launcher dies (a killed launcher must not leave a
    relay holding the wire namespace)."""
    import ctypes

    pr_set_pdeathsig = 1
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(pr_set_pdeathsig, signal.SIGTERM, 0, 0, 0)


if __name__ == "__main__":
    raise SystemExit(main())
