"""Two hosts on one machine: network namespaces joined by a veth pair (`--split-hosts`).

The road-side host (bridge, recorder, Foxglove server, the launcher's own lifecycle manager)
and the vehicle host (the 8 CAV nodes) each get a network namespace of their own, with its own
loopback, joined by one veth pair on a /30 link (``10.<a>.<b>.1`` road side, ``.2`` vehicles):
processes in one namespace cannot see the other's loopback, so every message between the bridge
and the nodes crosses the link, as it would cross a network between two machines. DDS discovery
runs as it would across real machines on one network (README: "Across hosts"): every process
names the other host in ``ROS_STATIC_PEERS``, with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``
so nothing is discovered on any other interface, and Fast DDS is told to use UDP only
(``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``: its shared-memory transport would otherwise carry the
data between processes of one machine whatever their namespaces).

With ``--wire`` a third namespace (``cav-<run id>-wire``) sits on the link: each host's veth
ends there instead of in the other host, and :mod:`stack.wire` forwards the frames between the
two ends, delayed and lost as asked (the hosts still share the /30 and see a switch).

:class:`HostPair` creates the namespaces and the link, and removes everything it created on
:meth:`HostPair.remove` (idempotent; the launcher calls it in a ``finally``, and
:func:`remove_stale` clears what a killed launcher left). Needs root and iproute2's ``ip``.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
import zlib
from dataclasses import dataclass, field

NAME_PREFIX = "cav-"
"""Every namespace this module creates is named ``cav-<run id>-<role>``."""
ROAD_SIDE, VEHICLES, WIRE = "road", "veh", "wire"
_CLONE_NEWNET = 0x40000000


class HostsError(RuntimeError):
    """The namespaces could not be created (not root, no ``ip``, a kernel refusal)."""


def _ip(*args: str) -> None:
    result = subprocess.run(["ip", *args], capture_output=True, text=True)
    if result.returncode != 0:
        raise HostsError(f"`ip {' '.join(args)}` failed: {result.stderr.strip()}")


def check_can_split() -> None:
    """``HostsError`` unless this process may create network namespaces."""
    if os.geteuid() != 0:
        raise HostsError("--split-hosts creates network namespaces and needs root")
    if shutil.which("ip") is None:
        raise HostsError("--split-hosts needs iproute2's `ip` command")


@dataclass
class HostPair:
    """The two namespaces of one run and the link between them. With ``wire``, a third namespace
    sits on the link: each host's veth ends there (``wire_road_if``, ``wire_vehicles_if``), and
    :mod:`stack.wire` forwards between them, impaired; the hosts keep one /30."""

    run_id: str
    wire: bool = False
    road_side: str = field(init=False)
    vehicles: str = field(init=False)
    road_side_ip: str = field(init=False)
    vehicles_ip: str = field(init=False)
    created: list[str] = field(default_factory=list)
    road_if: str = field(init=False)
    vehicles_if: str = field(init=False)
    wire_ns: str = field(init=False)
    wire_road_if: str = field(init=False)
    wire_vehicles_if: str = field(init=False)

    def __post_init__(self) -> None:
        self.road_side = f"{NAME_PREFIX}{self.run_id}-{ROAD_SIDE}"
        self.vehicles = f"{NAME_PREFIX}{self.run_id}-{VEHICLES}"
        # A /30 of 10.0.0.0/8 of the run's own (a CRC of the run id), so two runs never share.
        base = (zlib.crc32(self.run_id.encode()) % (1 << 22)) << 2
        a, b, c = (base >> 16) & 0xFF, (base >> 8) & 0xFF, base & 0xFF
        self.road_side_ip, self.vehicles_ip = f"10.{a}.{b}.{c + 1}", f"10.{a}.{b}.{c + 2}"
        tag = f"{zlib.crc32(self.run_id.encode()):08x}"
        self.road_if, self.vehicles_if = f"cr{tag}", f"cv{tag}"  # at most 15 characters
        self.wire_ns = f"{NAME_PREFIX}{self.run_id}-{WIRE}"
        self.wire_road_if, self.wire_vehicles_if = f"wr{tag}", f"wv{tag}"

    def create(self) -> HostPair:
        """Both namespaces, loopback up in each, the veth pair with its addresses."""
        check_can_split()
        road_if, veh_if = self.road_if, self.vehicles_if
        try:
            for ns in (self.road_side, self.vehicles):
                _ip("netns", "add", ns)
                self.created.append(ns)
                _ip("-n", ns, "link", "set", "lo", "up")
            if self.wire:  # each host's veth ends in the wire namespace, on the relay
                _ip("netns", "add", self.wire_ns)
                self.created.append(self.wire_ns)
                _ip("-n", self.wire_ns, "link", "set", "lo", "up")
                for ns, iface, far in ((self.road_side, road_if, self.wire_road_if),
                                       (self.vehicles, veh_if, self.wire_vehicles_if)):
                    _ip("-n", ns, "link", "add", iface, "type", "veth", "peer", "name", far,
                        "netns", self.wire_ns)
                    _ip("-n", self.wire_ns, "link", "set", far, "up")
            else:
                _ip("-n", self.road_side, "link", "add", road_if, "type", "veth", "peer",
                    "name", veh_if, "netns", self.vehicles)
            for ns, iface, addr in ((self.road_side, road_if, self.road_side_ip),
                                    (self.vehicles, veh_if, self.vehicles_ip)):
                _ip("-n", ns, "addr", "add", f"{addr}/30", "dev", iface)
                _ip("-n", ns, "link", "set", iface, "up")
        except HostsError:
            self.remove()
            raise
        return self

    def summary(self) -> dict[str, object]:
        """What the run's results say of its hosts: names, addresses, the link's bytes."""
        summary: dict[str, object] = {
            "road_side": self.road_side, "road_side_ip": self.road_side_ip,
            "vehicles": self.vehicles, "vehicles_ip": self.vehicles_ip,
            "link_bytes": self.link_bytes(),
        }
        if self.wire:
            summary["wire"] = self.wire_ns
        return summary

    def link_bytes(self) -> dict[str, int]:
        """Bytes the link has carried each way so far (the veth's own counters)."""
        import json

        out = {}
        for ns, iface, key in ((self.road_side, self.road_if, "road_side_to_vehicles"),
                               (self.vehicles, self.vehicles_if, "vehicles_to_road_side")):
            result = subprocess.run(["ip", "-n", ns, "-s", "-j", "link", "show", "dev", iface],
                                    capture_output=True, text=True)
            stats = json.loads(result.stdout)[0]["stats64"] if result.returncode == 0 else {}
            out[key] = int(stats.get("tx", {}).get("bytes", 0))
        return out

    def remove(self) -> None:
        """Delete the namespaces created (the veth pair goes with them); never raises."""
        while self.created:
            subprocess.run(["ip", "netns", "del", self.created.pop()], capture_output=True)

    def namespace_of(self, child_name: str) -> str:
        """Where a child of the launcher runs: CAV nodes on the vehicle host, the rest on the
        road side."""
        return self.vehicles if child_name.startswith("cav_") else self.road_side

    def environment(self, namespace: str) -> dict[str, str]:
        """What the processes of ``namespace`` add to their environment for discovery."""
        peer = self.vehicles_ip if namespace == self.road_side else self.road_side_ip
        return {"ROS_STATIC_PEERS": peer, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
                "FASTDDS_BUILTIN_TRANSPORTS": "UDPv4"}


def enter(namespace: str) -> None:
    """Move the calling thread into ``namespace`` (threads it starts afterwards follow it)."""
    libc = ctypes.CDLL(None, use_errno=True)
    fd = os.open(f"/run/netns/{namespace}", os.O_RDONLY)
    try:
        if libc.setns(fd, _CLONE_NEWNET) != 0:
            raise HostsError(f"cannot enter {namespace}: {os.strerror(ctypes.get_errno())}")
    finally:
        os.close(fd)


def list_namespaces() -> list[str]:
    """The machine's named network namespaces."""
    result = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True)
    return [line.split()[0] for line in result.stdout.splitlines() if line.strip()]


def remove_stale(run_id: str) -> None:
    """Delete any namespace left by the run ``run_id`` (a launcher killed before its cleanup)."""
    for ns in list_namespaces():
        if ns.startswith(f"{NAME_PREFIX}{run_id}-"):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
