"""Two hosts on one machine: network namespaces joined by a veth pair (`--split-hosts`).

The road-side host (bridge, recorder, Foxglove server, the launcher's own lifecycle manager)
and the vehicle host (the 8 CAV nodes) each get a network namespace of their own, with its own
loopback, joined by one veth pair on a /30 link (``10.<a>.<b>.1`` road side, ``.2`` vehicles):
processes in one namespace cannot see the other's loopback, so every message between the bridge
and the nodes crosses the link, as it would cross a network between two machines. DDS discovery
runs as it would across real machines on one network (docs/across-hosts.md): every process
names the other host in ``ROS_STATIC_PEERS``, with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``
so nothing is discovered on any other interface, and Fast DDS is told to use UDP only
(``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``: its shared-memory transport would otherwise carry the
data between processes of one machine whatever their namespaces).

With ``--wire`` a third namespace (``cav-<run id>-<pid>-wire``) sits on the link: each host's veth
ends there instead of in the other host, and :mod:`stack.wire` forwards the frames between the
two ends, delayed and lost as asked (the hosts still share the /30 and see a switch).

:class:`HostPair` creates the namespaces and the link, and removes everything it created on
:meth:`HostPair.remove` (idempotent; the launcher calls it in a ``finally``). Every name carries
the pid of the launcher that owns it (``cav-<run id>-<pid>-<role>``), so what a launcher killed
before its clean-up (``kill -9``) left is known by its dead owner: :func:`remove_orphans` deletes
those (the launcher calls it at every start with ``--split-hosts``, and ``cav-launch
--clean-namespaces`` on demand) and leaves the namespaces of live launchers alone;
:func:`remove_stale` clears one run's. Needs root and iproute2's ``ip``.

:class:`PortForward` makes a TCP server of the road side (the Foxglove server,
``--split-hosts --foxglove``) reachable from the machine's own namespace: it listens there and
connects each client to the same port on the road side's loopback.
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import os
import re
import select
import shutil
import socket
import struct
import subprocess
import threading
import time
import zlib
from dataclasses import dataclass, field

NAME_PREFIX = "cav-"
"""Every namespace this module creates is named ``cav-<run id>-<role>``."""
ROAD_SIDE, VEHICLES, WIRE = "road", "veh", "wire"
NAME_PATTERN = re.compile(rf"^{NAME_PREFIX}(?P<run_id>[0-9a-f]+)-(?P<pid>[0-9]+)-"
                          rf"(?P<role>{ROAD_SIDE}|{VEHICLES}|{WIRE})$")
"""``cav-<run id>-<owner pid>-<role>``: the names :class:`HostPair` gives."""
IP_TIMEOUT_S = 30.0
"""The longest one ``ip`` call may take (it never should; a hung one must not hang a launcher)."""
RUNNING_TIMEOUT_S = 10.0
"""How long :meth:`HostPair.create` waits for the kernel to mark each host's veth running."""
_IFF_RUNNING = 0x40
_SIOCGIFFLAGS = 0x8913
_CLONE_NEWNET = 0x40000000


class HostsError(RuntimeError):
    """The namespaces could not be created (not root, no ``ip``, a kernel refusal)."""


def _ip(*args: str) -> None:
    try:
        result = subprocess.run(["ip", *args], capture_output=True, text=True,
                                timeout=IP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        raise HostsError(f"`ip {' '.join(args)}` did not finish within {IP_TIMEOUT_S:g} s")\
            from None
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
    owner_pid: int = field(default_factory=os.getpid)
    """The launcher's pid, in every name: a namespace whose owner is gone is an orphan."""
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
        stem = f"{NAME_PREFIX}{self.run_id}-{self.owner_pid}"
        self.road_side, self.vehicles = f"{stem}-{ROAD_SIDE}", f"{stem}-{VEHICLES}"
        # A /30 of 10.0.0.0/8 of the run's own (a CRC of the run id), so two runs never share.
        base = (zlib.crc32(self.run_id.encode()) % (1 << 22)) << 2
        a, b, c = (base >> 16) & 0xFF, (base >> 8) & 0xFF, base & 0xFF
        self.road_side_ip, self.vehicles_ip = f"10.{a}.{b}.{c + 1}", f"10.{a}.{b}.{c + 2}"
        tag = f"{zlib.crc32(self.run_id.encode()):08x}"
        self.road_if, self.vehicles_if = f"cr{tag}", f"cv{tag}"  # at most 15 characters
        self.wire_ns = f"{stem}-{WIRE}"
        self.wire_road_if, self.wire_vehicles_if = f"wr{tag}", f"wv{tag}"

    def create(self) -> HostPair:
        """Both namespaces, loopback up in each, the veth pair with its addresses; returns once
        each host's veth is running (:func:`wait_running`), so a DDS participant created in
        either from now on sees it."""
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
            for ns, iface in ((self.road_side, road_if), (self.vehicles, veh_if)):
                wait_running(ns, iface, RUNNING_TIMEOUT_S)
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
            try:
                result = subprocess.run(
                    ["ip", "-n", ns, "-s", "-j", "link", "show", "dev", iface],
                    capture_output=True, text=True, timeout=IP_TIMEOUT_S)
                stats = json.loads(result.stdout)[0]["stats64"] if result.returncode == 0 else {}
            except (OSError, ValueError, LookupError, subprocess.TimeoutExpired):
                stats = {}
            out[key] = int(stats.get("tx", {}).get("bytes", 0))
        return out

    def remove(self) -> None:
        """Delete the namespaces created (the veth pair goes with them); never raises."""
        while self.created:
            _delete(self.created.pop())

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


def _is_running(iface: str) -> bool:
    """Whether ``iface`` of the calling thread's namespace has ``IFF_RUNNING`` (what
    ``getifaddrs`` reports; ``ip link`` never shows it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        request = struct.pack("16sH", iface.encode(), 0)
        flags = struct.unpack("16sH", fcntl.ioctl(sock, _SIOCGIFFLAGS, request))[1]
    return bool(flags & _IFF_RUNNING)


def wait_running(namespace: str, iface: str, timeout_s: float) -> None:
    """Return once ``iface`` in ``namespace`` is running (``HostsError`` if not within
    ``timeout_s``; from a thread of its own that enters the namespace).

    The kernel sets ``IFF_RUNNING`` on a veth some time after ``ip link set up`` (its link watch
    runs up to a second later), and Fast DDS leaves out every interface that is not running when
    a participant enumerates them, once, at its creation: a participant created in that second
    (the launcher's own, right after it starts the children) announces only 127.0.0.1, so no
    process of the other host ever reaches it, for the whole run."""
    errors: list[BaseException] = []
    running = threading.Event()

    def probe() -> None:
        try:
            enter(namespace)
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                if _is_running(iface):
                    running.set()
                    return
                time.sleep(0.02)
        except (HostsError, OSError) as exc:
            errors.append(exc)

    thread = threading.Thread(target=probe, name="veth-running", daemon=True)
    thread.start()
    thread.join(timeout_s + 5)
    if not running.is_set():
        why = f": {errors[0]}" if errors else ""
        raise HostsError(f"{iface} in {namespace} was not running within {timeout_s:g} s{why}")


def _delete(namespace: str) -> bool:
    """``ip netns del``; whether it went. Never raises."""
    try:
        result = subprocess.run(["ip", "netns", "del", namespace], capture_output=True,
                                timeout=IP_TIMEOUT_S)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return result.returncode == 0


def list_namespaces() -> list[str]:
    """The machine's named network namespaces."""
    try:
        result = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True,
                                timeout=IP_TIMEOUT_S)
    except (OSError, subprocess.TimeoutExpired):
        return []
    return [line.split()[0] for line in result.stdout.splitlines() if line.strip()]


def remove_stale(run_id: str) -> None:
    """Delete any namespace left by the run ``run_id`` (a launcher killed before its cleanup)."""
    for ns in list_namespaces():
        if ns.startswith(f"{NAME_PREFIX}{run_id}-"):
            _delete(ns)


def _pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` exists and is not a zombie."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def orphans(names: list[str] | None = None) -> list[str]:
    """The namespaces named by :class:`HostPair` whose owning launcher is gone; namespaces of
    live launchers and names of any other form are not among them."""
    found = []
    for ns in list_namespaces() if names is None else names:
        match = NAME_PATTERN.match(ns)
        if match is not None and not _pid_alive(int(match["pid"])):
            found.append(ns)
    return found


def remove_orphans() -> tuple[list[str], list[str]]:
    """Delete every namespace whose launcher is gone (:func:`orphans`): ``(removed, failed)``.
    Processes still running in one keep it alive, unnamed, until they end."""
    removed: list[str] = []
    failed: list[str] = []
    for ns in orphans():
        (removed if _delete(ns) else failed).append(ns)
    return removed, failed


class PortForward:
    """Forwards TCP connections from a port of the calling thread's namespace (bound at once:
    ``OSError`` if it cannot be) to ``127.0.0.1:port`` inside ``namespace``, one daemon thread
    per connection (the accepting thread enters ``namespace``; its listening socket, made
    before, stays where it was made)."""

    def __init__(self, host: str, port: int, namespace: str) -> None:
        self.host, self.port, self.namespace = host, port, namespace
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self.listener = socket.socket(family, socket.SOCK_STREAM)
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.listener.bind((host, port))
            self.listener.listen(16)
        except OSError:
            self.listener.close()
            raise
        self.running = True
        self.thread: threading.Thread | None = None

    def start(self) -> PortForward:
        self.thread = threading.Thread(target=self._accept, name="port-forward", daemon=True)
        self.thread.start()
        return self

    def _accept(self) -> None:
        enter(self.namespace)  # this thread only; sockets made from now on are the road side's
        while self.running:
            try:
                readable, _, _ = select.select([self.listener], [], [], 0.2)
                if not readable:
                    continue
                client, _ = self.listener.accept()
            except (OSError, ValueError):  # closed by stop()
                return
            threading.Thread(target=self._pipe, args=(client,), daemon=True).start()

    def _pipe(self, client: socket.socket) -> None:
        """Copy bytes both ways between ``client`` and the server until either side closes."""
        with client, contextlib.suppress(OSError):
            upstream = socket.create_connection(("127.0.0.1", self.port), timeout=5)
            with upstream:
                upstream.settimeout(None)
                pair = {client: upstream, upstream: client}
                while self.running:
                    readable, _, _ = select.select(list(pair), [], [], 0.5)
                    for sock in readable:
                        data = sock.recv(65536)
                        if not data:
                            return
                        pair[sock].sendall(data)

    def stop(self) -> None:
        """Stop accepting and close the listening socket (open connections end soon after)."""
        self.running = False
        with contextlib.suppress(OSError):
            self.listener.close()
        if self.thread is not None:
            self.thread.join(timeout=2)
