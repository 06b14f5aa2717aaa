"""``cav-launch``: the whole decentralised stack as separate OS processes.

Before anything starts it checks every flag (``--episodes >= 1``, ``--seed >= 0``,
``--deadline > 0``, ``--epsilon`` in [0, 1], a domain id DDS allows, every output path --
``--json``, ``--plot``, ``--record`` (a folder that does not exist yet), ``--sumo-output``,
``--run-dir`` -- creatable where it points, :func:`sim_bridge.report.check_writable`) and builds
the run as ``cav-eval`` does (:func:`stack.run_setup.set_up_run`: configuration, the scenario's
:class:`~cav_core.spec.CavSpec`, the team); a checkpoint policy is loaded and checked against
the spec, so a bad or mismatched checkpoint fails here, naming the file and the field, not in
ten processes. ``--policy default`` is the shipped checkpoint of the nearest density (a density
midway between two takes the lower one's); the launcher says at start which one and why.

Its seeds follow :mod:`cav_core.seeds`: like ``cav-eval`` and ``cav-compare`` it refuses seeds
that meet the training stream, unless ``--training-collection`` says the run records training
data (``cav-round``'s collect step, which records its bags with the stack on
:func:`~cav_core.seeds.training_seed` seeds); such a run must then record (``--record``) and
stay on training seeds. At start it says which stream its seeds are on.

Then it starts the recorder (with ``--record``), one CAV node per slot and the SUMO bridge, in a
ROS domain of the run's own with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` unless the user chose
otherwise, and drives the managed nodes (CAV nodes, recorder) through their lifecycle
(:mod:`stack.lifecycle`): configure (the node loads its policy and checks the spec), activate.
A node that cannot configure fails the launch before the first step, naming the node and the
reason. Once every node is active the launcher publishes the run id on ``/stack/start`` and the
bridge (started with ``wait_for_start``) takes its first step.

During the run it shows progress (episode, step, mean speed, collisions). A CAV node that dies is
covered by the bridge's safe fallback and respawned (as ``launch_ros`` does with
``respawn=True``), configured and activated again; ``--no-restart`` stops the run instead. A node
that refuses its spec or sees a foreign run (exit codes 3, 4) is not respawned: the run stops. A
dead bridge or recorder stops the run with a non-zero exit. Ctrl-C reaches every child at once;
the results of the finished episodes are still written, marked ``interrupted``.

With ``--split-hosts --wire`` the relay is watched like a child: a relay that dies stops the run
at once (naming it and its exit code), since the link between the hosts is gone with it. With
``--split-hosts --foxglove`` the server listens on the road side's loopback and the launcher
forwards the port from the machine's own namespace (``--foxglove-host``) to it
(:class:`stack.netns.PortForward`), printing the address to connect to. Every start with root
removes the network namespaces of launchers that are gone (killed before their clean-up);
``cav-launch --clean-namespaces`` does only that and prints what it removed.

At the end it prints the metrics table (the one of ``cav-eval`` plus ``fallback_steps``,
``late_commands`` and ``invalid_commands``) and writes JSON (``status``: ``complete``,
``interrupted`` or ``failed``; ``restarts`` per node) and PNG like ``cav-eval``. A run that
fails (a node dead in bring-up included) still writes its JSON, ``status`` ``failed`` with the
``failures``, and exits 1.

Shutdown is bounded: every wait in it (children, relay, the bridge's output, rclpy's shutdown,
the namespaces) has a timeout, and a last-resort watchdog (:class:`ShutdownWatchdog`), armed
when shutdown begins, ends a launcher that has still not finished after
:data:`SHUTDOWN_TIMEOUT_S`: it says what shutdown was waiting for, kills what is left, writes the
JSON it has (``failed``) and exits 1 (``os._exit``).
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from cav_core.impairment import Impairment
from cav_core.layout import DEFAULT_DENSITY_VEH_H_LANE
from cav_core.seeds import MAX_SEED, TRAINING, SeedError, check_evaluation_seeds
from cav_core.spec import CavSpec
from cav_nodes.policies import (
    BASELINE_POLICIES,
    POLICIES,
    policy_class,
    resolve_policy,
)
from msgs_schema.topics import BRIDGE_TIMEOUT_S, N_SLOTS, QOS_ENV, QOS_RELIABILITIES
from sim_bridge.config import parse_overrides
from sim_bridge.metrics import METRIC_KEYS
from sim_bridge.report import check_writable, ci95_record, format_table, mean_record, plot_run
from stack.netns import (
    HostPair,
    HostsError,
    PortForward,
    check_can_split,
    enter,
    remove_orphans,
)
from stack.run_setup import set_up_run
from viz import FOXGLOVE_PORT

ROS_EXTRA_KEYS = ("fallback_steps", "late_commands", "invalid_commands")
MAX_DOMAIN_ID = 232
"""The largest ROS domain id Fast DDS maps to valid UDP ports (ROS 2 documents 0-232)."""
WIRE_START_TIMEOUT_S = 10.0
"""How long the wire relay may take to open its sockets."""
FATAL_NODE_CODES = {2: "bad parameters", 3: "spec mismatch", 4: "foreign run on the domain"}
"""Exit codes of a CAV node that a respawn would not cure."""
MAX_RESTARTS = 5
"""Respawns per node; beyond that its slot stays on the fallback for the rest of the run."""
START_TIMEOUT_S = 120.0
SHUTDOWN_TIMEOUT_S = 90.0
"""The last resort: a shutdown not finished this long after it began ends the launcher."""
KILL_WAIT_S = 5.0
"""How long a child may take to go after SIGKILL before the launcher stops waiting for it."""
MANAGER_STOP_TIMEOUT_S = 10.0
"""How long rclpy (the lifecycle manager, its executor, the context) may take to shut down."""
DEFAULT_RUN_DIR = Path("out") / "launch"


def follower_timeout_s(deadline_s: float) -> float:
    """The ``bridge_timeout_s`` the launcher gives the CAV nodes and the recorder: their own
    allowance (:data:`msgs_schema.topics.BRIDGE_TIMEOUT_S`) plus the lockstep ``deadline_s``,
    the longest the bridge waits for one late command without publishing. With less, one
    node's late command (or a descheduled process on a loaded machine) makes every node that
    did answer quit, and the run grinds on through fallbacks instead of going on."""
    return BRIDGE_TIMEOUT_S + float(deadline_s)


class ShutdownWatchdog:
    """The last resort against a shutdown that hangs (a futex in a library, a child that does not
    go): armed when shutdown begins, it waits ``timeout_s``; unless disarmed by then, it says what
    shutdown was waiting for (:meth:`step` names it), calls ``on_expire`` (the launcher's: kill
    what is left, write the JSON it has) and ends the process with ``exit(code)`` (``os._exit``:
    no lock, thread or library can hold it up). A daemon thread: it never keeps a process
    alive."""

    def __init__(self, timeout_s: float, on_expire: Callable[[str], None],
                 exit: Callable[[int], object] = os._exit) -> None:
        self.timeout_s = timeout_s
        self.on_expire: Callable[[str], None] | None = on_expire
        self.exit = exit
        self.code = 1
        """The exit status when it fires."""
        self.waiting_for = "the shutdown to begin"
        self.fired = False
        self._done = threading.Event()
        self._thread: threading.Thread | None = None

    def arm(self) -> None:
        """Start counting (once; later calls do nothing)."""
        if self._thread is None and not self._done.is_set():
            self._thread = threading.Thread(target=self._watch, name="shutdown-watchdog",
                                            daemon=True)
            self._thread.start()

    def step(self, what: str) -> None:
        """Shutdown is now waiting for ``what``."""
        self.waiting_for = what

    def disarm(self) -> None:
        self._done.set()

    def _watch(self) -> None:
        if self._done.wait(self.timeout_s):
            return
        self.fired = True
        _say(f"shutdown did not finish within {self.timeout_s:g} s: it was waiting for "
             f"{self.waiting_for}; exiting with what it has")
        try:
            if self.on_expire is not None:
                self.on_expire(self.waiting_for)
        except BaseException as exc:
            _say(f"the watchdog's clean-up failed: {exc!r}")
        finally:
            for stream in (sys.stdout, sys.stderr):
                with contextlib.suppress(Exception):
                    stream.flush()
            self.exit(self.code)


def _bounded(fn: Callable[[], object], timeout_s: float) -> bool:
    """Run ``fn`` in a daemon thread for at most ``timeout_s``; whether it finished (an exception
    in it counts as finished; it is reported)."""
    def target() -> None:
        try:
            fn()
        except Exception as exc:
            _say(f"{getattr(fn, '__name__', 'shutdown step')} failed: {exc!r}")

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(timeout_s)
    return not thread.is_alive()


_LIBC = ctypes.CDLL(None, use_errno=True)
_PR_SET_PDEATHSIG = 1


def _stop_with_launcher() -> None:
    """In a child between fork and exec: the kernel sends it SIGTERM when the launcher dies, so
    a launcher killed with SIGKILL (which runs no clean-up) does not leave its nodes running
    (they sit in sessions of their own, out of reach of the terminal's signals). Kept across the
    ``ip netns exec`` of split hosts, which execs the node in the same process."""
    _LIBC.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)


@dataclass
class Child:
    """One started process and what it is."""

    name: str
    argv: list[str]
    log_path: Path | None
    proc: subprocess.Popen | None = None
    restarts: int = 0
    log: IO[bytes] | None = None
    given_up: bool = False
    managed: bool = True
    """A lifecycle node the launcher configures and activates (the Foxglove server is not)."""
    namespace: str | None = None
    """The network namespace it runs in (``--split-hosts``), ``None``: the launcher's."""
    extra_env: dict[str, str] = field(default_factory=dict)

    def start(self, env: dict[str, str]) -> None:
        if self.log_path is not None:
            self.log = self.log_path.open("ab")
        argv = self.argv if self.namespace is None else [
            "ip", "netns", "exec", self.namespace, *self.argv]  # ip execs: the pid is the child's
        self.proc = subprocess.Popen(
            argv,
            env={**env, **self.extra_env},
            stdout=subprocess.PIPE if self.log is None else self.log,
            stderr=subprocess.STDOUT if self.log is not None else None,
            start_new_session=True,  # Ctrl-C reaches the launcher only; it stops the children
            preexec_fn=_stop_with_launcher,
        )

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def signal(self, sig: int) -> None:
        if self.proc is not None and self.alive():
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, sig)

    @property
    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.returncode

    def impairment_report(self) -> dict[str, Any] | None:
        """The last ``impairment {json}`` line a CAV node logged (its injector's counts)."""
        if self.log_path is None or not self.log_path.exists():
            return None
        hits = re.findall(r"impairment (\{.*\})", self.log_path.read_text(errors="replace"))
        return json.loads(hits[-1]) if hits else None

    def last_error(self) -> str | None:
        """The reason a managed node logged for a failed transition or a fatal stop."""
        if self.log_path is None or not self.log_path.exists():
            return None
        text = self.log_path.read_text(errors="replace")
        hits = re.findall(r"configure failed: (.*)", text)
        if hits:
            return hits[-1].strip()
        errors = re.findall(r"\[ERROR\][^\]]*\]: (.*)", text)
        return errors[-1].strip() if errors else None


@dataclass
class LaunchResult:
    code: int
    results: dict[str, Any] | None
    status: str = "complete"
    failures: list[str] = field(default_factory=list)
    restarts: dict[str, int] = field(default_factory=dict)
    impairment: dict[str, Any] = field(default_factory=dict)
    """Per CAV node, what its fault injector did (``--impair``; from the node's log)."""
    hosts: dict[str, Any] = field(default_factory=dict)
    """``--split-hosts``: the two namespaces, their addresses, the bytes the link carried."""
    watchdog: ShutdownWatchdog | None = None
    """Still armed when the caller asked to hold it (``main``: until the results are written)."""


def ros_environment(domain_id: int | None) -> dict[str, str]:
    """The children's environment: a domain id of this run's own and localhost-only discovery,
    unless the user set them."""
    env = dict(os.environ)
    if domain_id is not None:
        env["ROS_DOMAIN_ID"] = str(domain_id)
    elif "ROS_DOMAIN_ID" not in env:
        env["ROS_DOMAIN_ID"] = str(1 + os.getpid() % 200)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def _params(**values: Any) -> list[str]:
    argv = ["--ros-args"]
    for name, value in values.items():
        if isinstance(value, bool):
            value = "true" if value else "false"
        elif isinstance(value, float):
            value = repr(value)
        elif isinstance(value, str):
            value = "'" + value.replace("'", "''") + "'"  # a YAML string, whatever it holds
        argv += ["-p", f"{name}:={value}"]
    return argv


def build_children(
    args: argparse.Namespace, run_dir: Path, spec: CavSpec, run_id: str
) -> list[Child]:
    """The processes of one run: Foxglove server, recorder, CAV nodes, bridge (in start
    order)."""
    logs = run_dir / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    py = sys.executable
    spec_json = spec.to_json()
    children = []
    if args.foxglove is not None:
        children.append(
            Child("foxglove", [py, "-m", "viz.foxglove_server", *_params(
                port=args.foxglove,
                # Split hosts: on the road side's loopback; the launcher forwards the port.
                host="127.0.0.1" if args.split_hosts else args.foxglove_host)],
                  logs / "foxglove.log", managed=False)
        )
    if args.record:
        children.append(
            Child("recorder", [py, "-m", "sim_bridge.recorder_node",
                               *_params(output=str(args.record), autostart=False,
                                        markers=not args.no_markers,
                                        bridge_timeout_s=follower_timeout_s(args.deadline))],
                  logs / "recorder.log")
        )
    for slot in range(N_SLOTS):
        children.append(
            Child(
                f"cav_{slot}",
                [py, "-m", "cav_nodes.cav_node", *_params(
                    slot=slot,
                    seed=args.seed,
                    policy=args.policy,
                    epsilon=float(args.epsilon),
                    sample=bool(args.sample),
                    network_seed=args.network_seed,
                    impair_delay_ms=float(args.impairment.delay_ms),
                    impair_loss=float(args.impairment.loss),
                    impair_seed=int(args.impairment.seed),
                    spec_json=spec_json,
                    run_id=run_id,
                    autostart=False,
                    bridge_timeout_s=follower_timeout_s(args.deadline),
                )],
                logs / f"cav_{slot}.log",
            )
        )
    children.append(
        Child(
            "bridge",
            [py, "-m", "sim_bridge.bridge_node", *_params(
                episodes=args.episodes,
                seed=args.seed,
                density=float(args.density),
                mode=args.mode,
                cav_driver=policy_class(args.policy).cav_driver,
                expect_recorder=bool(args.record),
                results_path=str(run_dir / "bridge_results.json"),
                sumo_output_dir=str(args.sumo_output or ""),
                command_deadline_s=float(args.deadline),
                config_json=json.dumps(args.overrides),
                run_id=run_id,
                spec_json=spec_json,
                wait_for_start=True,
            )],
            None,
        )
    )
    return children


def _reader(stream: IO[bytes], lines: list[dict[str, Any]], echo: IO[str]) -> None:
    for raw in iter(stream.readline, b""):
        text = raw.decode(errors="replace").rstrip()
        try:
            lines.append(json.loads(text))
        except json.JSONDecodeError:
            print(f"[bridge] {text}", file=echo, flush=True)


def _say(text: str) -> None:
    print(f"[launch] {text}", file=sys.stderr, flush=True)


class Supervisor:
    """Starts, brings up, watches and stops the processes of one run."""

    def __init__(self, args: argparse.Namespace, run_dir: Path, spec: CavSpec,
                 hold_watchdog: bool = False) -> None:
        self.args = args
        self.run_dir = run_dir
        self.run_id = uuid.uuid4().hex[:12]
        self.env = ros_environment(args.domain_id)
        self.env[QOS_ENV] = args.qos  # every process of the run, the same profile
        self.children = build_children(args, run_dir, spec, self.run_id)
        self.hosts: HostPair | None = (
            HostPair(self.run_id, wire=args.wire_impairment is not None)
            if args.split_hosts else None
        )
        self.wire: subprocess.Popen[bytes] | None = None
        self.wire_out = run_dir / "wire.json"
        """The relay's counts, written when it stops."""
        self.wire_counts: dict[str, Any] | None = None
        self.wire_reported = False
        """The relay's death is already among the failures."""
        self.forward: PortForward | None = None
        self.watchdog = ShutdownWatchdog(SHUTDOWN_TIMEOUT_S, self._last_resort)
        self.hold_watchdog = hold_watchdog
        """Leave the watchdog armed when :meth:`run` returns (``main`` disarms it once the
        results are written); otherwise :meth:`run` disarms it."""
        if self.hosts is not None:
            for child in self.children:
                child.namespace = self.hosts.namespace_of(child.name)
                child.extra_env = self.hosts.environment(child.namespace)
        self.bridge = self.children[-1]
        self.managed = {c.name: c for c in self.children[:-1] if c.managed}
        self.events: list[dict[str, Any]] = []
        self.result = LaunchResult(code=0, results=None)
        self.interrupted = False
        self.manager: Any = None
        self._seen = 0
        """Bridge events already shown."""

    # ------------------------------------------------------------------ the run
    def run(self) -> LaunchResult:
        previous_handler = signal.getsignal(signal.SIGINT)
        signal.signal(signal.SIGINT, self._on_sigint)
        _clean_orphans_quietly()
        _say(f"run {self.run_id}: ROS_DOMAIN_ID={self.env['ROS_DOMAIN_ID']} "
             f"ROS_AUTOMATIC_DISCOVERY_RANGE={self.env['ROS_AUTOMATIC_DISCOVERY_RANGE']} "
             f"logs in {self.run_dir / 'logs'}")
        try:
            if self.hosts is not None:
                self.hosts.create()
                _say(f"hosts: road side {self.hosts.road_side} ({self.hosts.road_side_ip}), "
                     f"vehicles {self.hosts.vehicles} ({self.hosts.vehicles_ip})")
                if self.args.wire_impairment is not None:
                    self._start_wire()
                if self.args.foxglove is not None:
                    self._start_forward()  # before the launcher's thread enters the road side
            elif self.args.foxglove is not None:
                _say(f"foxglove: connect to ws://{_host_for_url(self.args.foxglove_host)}:"
                     f"{self.args.foxglove}")
            for child in self.children:
                child.start(self.env)
            self._write_pids()
            self._start_manager()
            assert self.bridge.proc is not None and self.bridge.proc.stdout is not None
            reader = threading.Thread(
                target=_reader, args=(self.bridge.proc.stdout, self.events, sys.stderr),
                daemon=True,
            )
            reader.start()
            if self._bring_up():
                self._supervise()
            self.watchdog.arm()  # from here on, shutdown: bounded
            if self.interrupted or self.result.status != "complete":
                # Ctrl-C or a failure: every child at once (the bridge writes its results), so
                # no episode goes on after the run has been called off.
                self._signal_all(signal.SIGINT)
            self.watchdog.step("the bridge's output to end")
            reader.join(timeout=10 if self.interrupted else 5)
            self._show_progress()
            self._stop(grace_s=0.0 if self.result.status != "complete" else 15.0)
            self._finish()
        except HostsError as exc:
            self._fail(f"could not split the hosts: {exc}")
        finally:
            self.watchdog.arm()
            self._stop(grace_s=0.0)
            if self.manager is not None:
                self.watchdog.step("rclpy to shut down (lifecycle manager, executor, context)")
                if not _bounded(self._stop_manager, MANAGER_STOP_TIMEOUT_S):
                    _say(f"rclpy did not shut down within {MANAGER_STOP_TIMEOUT_S:g} s; "
                         "going on without it")
            if self.forward is not None:
                self.watchdog.step("the Foxglove port forward to stop")
                self.forward.stop()
            if self.hosts is not None:
                self.watchdog.step("the wire relay to stop")
                self._stop_wire()
                self.watchdog.step("the namespaces to be removed")
                if self.hosts.created:
                    self.result.hosts = self.hosts.summary()
                    if self.wire_counts is not None:
                        self.result.hosts["wire_frames"] = self.wire_counts
                self.hosts.remove()
            signal.signal(signal.SIGINT, previous_handler)
            for child in self.children:
                if child.log is not None:
                    child.log.close()
        self._collect()
        self.watchdog.step("the results to be written")
        if self.hold_watchdog:
            self.result.watchdog = self.watchdog
        else:
            self.watchdog.disarm()
        return self.result

    def _collect(self) -> None:
        """Restarts and the injectors' counts into the result."""
        self.result.restarts = {c.name: c.restarts for c in self.children if c.restarts}
        if self.args.impairment.active:
            self.result.impairment = {
                c.name: report for c in self.children
                if (report := c.impairment_report()) is not None
            }

    def _last_resort(self, waiting_for: str) -> None:
        """The watchdog's clean-up (it exits the process after it): kill what is left, remove
        the namespaces, write the JSON with what the run has. Waits for nothing."""
        self._fail(f"shutdown did not finish within {SHUTDOWN_TIMEOUT_S:g} s (it was waiting "
                   f"for {waiting_for})")
        self.watchdog.code = self.result.code or 1
        for child in self.children:
            child.signal(signal.SIGKILL)
        if self.wire is not None:
            with contextlib.suppress(OSError):
                self.wire.kill()
        if self.hosts is not None:
            self.hosts.remove()
        path = self.run_dir / "bridge_results.json"
        with contextlib.suppress(OSError, ValueError):
            if self.result.results is None and path.exists():
                self.result.results = json.loads(path.read_text())
        with contextlib.suppress(Exception):
            self._collect()
        if self.args.json is not None:
            write_report(self.args, self.result)

    def _start_forward(self) -> None:
        """``--split-hosts --foxglove``: the server binds the road side's loopback; forward the
        port from this namespace (where the user is) to it, and say where to connect."""
        assert self.hosts is not None
        host, port = self.args.foxglove_host, self.args.foxglove
        try:
            check_port_free_in(self.hosts.road_side, "127.0.0.1", port, "--foxglove")
            self.forward = PortForward(host, port, self.hosts.road_side).start()
        except (OSError, ValueError) as exc:
            raise HostsError(f"--foxglove {port}: cannot listen on {host}:{port} "
                             f"({getattr(exc, 'strerror', None) or exc})") from None
        _say(f"foxglove: connect to ws://{_host_for_url(host)}:{port} (forwarded to the server "
             f"on 127.0.0.1:{port} in {self.hosts.road_side})")

    def _start_wire(self) -> None:
        """The relay between the hosts (:mod:`stack.wire`), in the wire namespace, logging to
        ``logs/wire.log``; returns once it forwards (``HostsError`` if it has not within
        :data:`WIRE_START_TIMEOUT_S`)."""
        assert self.hosts is not None and self.args.wire_impairment is not None
        impairment = self.args.wire_impairment
        log_path = self.run_dir / "logs" / "wire.log"
        self.wire_out.unlink(missing_ok=True)
        with log_path.open("w") as log:
            self.wire = subprocess.Popen(
                ["ip", "netns", "exec", self.hosts.wire_ns, sys.executable, "-m", "stack.wire",
                 "--road", self.hosts.wire_road_if, "--vehicles", self.hosts.wire_vehicles_if,
                 "--delay-ms", repr(impairment.delay_ms), "--loss", repr(impairment.loss),
                 "--seed", str(impairment.seed), "--out", str(self.wire_out)],
                stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
            )
        deadline = time.monotonic() + WIRE_START_TIMEOUT_S
        while "forwarding" not in log_path.read_text(errors="replace"):
            if self.wire.poll() is not None or time.monotonic() > deadline:
                self.wire.kill()
                self.wire.wait()
                self.wire = None
                text = log_path.read_text(errors="replace").strip()
                raise HostsError(f"the wire relay did not start: {text or 'no output'}")
            time.sleep(0.05)
        _say(f"wire: {self.hosts.wire_ns}, {impairment.delay_ms:g} ms mean one-way delay, "
             f"{impairment.loss:.0%} of frames lost, both ways")

    def _wire_died(self) -> bool:
        """Whether the relay has died; the first time, the run fails, naming it and its code
        (the link between the hosts is gone with it: every message after it is lost)."""
        if self.wire is None or self.wire.poll() is None:
            return False
        if not self.wire_reported:
            self.wire_reported = True
            assert self.hosts is not None
            self._fail(f"the wire relay (stack.wire in {self.hosts.wire_ns}, pid "
                       f"{self.wire.pid}) exited with {self.wire.returncode} during the run; "
                       "the link between the hosts is down: stopping the run (see "
                       "logs/wire.log)")
        return True

    def _stop_wire(self) -> None:
        """Stop the relay (it writes its counts) and keep them for the run's results; a relay
        that died during the run fails it (its link carried nothing after that). Never raises;
        waits at most some 15 s."""
        if self.wire is None:
            return
        died = self._wire_died()
        if not died:
            self.wire.send_signal(signal.SIGTERM)
            try:
                self.wire.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.wire.kill()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    self.wire.wait(timeout=KILL_WAIT_S)
        try:
            self.wire_counts = json.loads(self.wire_out.read_text())
        except (OSError, ValueError) as exc:
            if not died:  # a dead relay has said why already
                self._fail(f"the wire relay left no counts ({exc}); see logs/wire.log")
        self.wire = None

    def _on_sigint(self, *_: object) -> None:
        self.interrupted = True
        self._signal_all(signal.SIGINT)  # at once: no child keeps stepping

    def _fail(self, message: str, status: str = "failed") -> None:
        if self.result.status == "complete":
            self.result.status = status
        self.result.failures.append(message)
        self.result.code = self.result.code or 1
        _say(message)

    def _start_manager(self) -> None:
        # The launcher's own node joins the run's domain (rclpy reads it from the environment).
        os.environ["ROS_DOMAIN_ID"] = self.env["ROS_DOMAIN_ID"]
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = self.env["ROS_AUTOMATIC_DISCOVERY_RANGE"]
        if self.hosts is not None:  # the manager sits on the road side, like the bridge
            os.environ.update(self.hosts.environment(self.hosts.road_side))
            enter(self.hosts.road_side)
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        from stack.lifecycle import LifecycleManager  # imports rclpy: only once the run starts

        self._rclpy = rclpy
        rclpy.init(args=[], signal_handler_options=SignalHandlerOptions.NO)
        self.manager = LifecycleManager(list(self.managed), self.run_id)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.manager)

    def _stop_manager(self) -> None:
        """Take the manager out of its executor and shut both down before rclpy itself (a node
        destroyed while still in an executor can crash the interpreter on its way out)."""
        executor = getattr(self, "executor", None)
        if executor is not None:
            executor.remove_node(self.manager)
            executor.shutdown(timeout_sec=1.0)
        self.manager.destroy_node()
        self._rclpy.try_shutdown()

    def _spin(self, timeout_s: float = 0.05) -> None:
        self.executor.spin_once(timeout_sec=timeout_s)
        self.manager.poll()
        if self.manager.foreign is not None and self.result.status == "complete":
            self._fail(f"another stack (run {self.manager.foreign}) is on ROS_DOMAIN_ID="
                       f"{self.env['ROS_DOMAIN_ID']}: stopping this run (give each stack a "
                       "domain id of its own)")

    def _bring_up(self) -> bool:
        """Configure and activate every managed node, then let the bridge start. False if the
        run cannot start (a node failed, a process died, Ctrl-C)."""
        deadline = time.monotonic() + START_TIMEOUT_S
        while not self.manager.all_active():
            self._spin()
            self._show_progress()
            if self.interrupted or self.result.status != "complete" or self._wire_died():
                return False
            for name, reason in self.manager.failures().items():
                detail = self.managed[name].last_error() or reason
                self._fail(f"{name} could not configure: {detail}; stopping before the "
                           "first step")
                return False
            for child in self.children:
                if not child.alive():
                    detail = child.last_error()
                    self._fail(f"{child.name} exited with {child.returncode} before the first "
                               f"step" + (f": {detail}" if detail else ""))
                    return False
            if time.monotonic() > deadline:
                pending = [n for n, m in self.manager.managed.items() if not m.active]
                self._fail(f"not active within {START_TIMEOUT_S:.0f} s: {', '.join(pending)}")
                return False
        self.manager.publish_start()
        _say("every managed node is active; starting the bridge")
        return True

    def _supervise(self) -> None:
        while self.bridge.alive() and not self.interrupted:
            self._spin()
            self._show_progress()
            if self.result.status != "complete" or self._wire_died():
                return
            for child in self.children[:-1]:
                if child.alive() or child.given_up or child.returncode == 0:
                    continue  # nodes exit 0 only when the run is over (or the bridge has gone)
                code = child.returncode
                reason = child.last_error()
                if not child.managed:  # the live view: the run goes on without it
                    child.given_up = True
                    _say(f"{child.name} exited with {code}; the run goes on without it")
                    continue
                if code in FATAL_NODE_CODES or child.name == "recorder" or self.args.no_restart:
                    what = FATAL_NODE_CODES.get(code or 0, "died")
                    self._fail(f"{child.name} exited with {code} ({what})"
                               + (f": {reason}" if reason else "") + "; stopping the run")
                    return
                if child.restarts >= MAX_RESTARTS:
                    child.given_up = True
                    _say(f"{child.name} died {child.restarts + 1} times; its slot stays on the "
                         "fallback")
                    continue
                child.restarts += 1
                _say(f"{child.name} died (code {code}); its slot is on the fallback; "
                     f"respawning ({child.restarts})")
                child.start(self.env)
                self.manager.restart(child.name)
                self._write_pids()
        if self.interrupted:
            self.result.status = "interrupted"
            self.result.code = 130
        elif self.bridge.returncode != 0:
            errors = [e["message"] for e in self.events if e.get("event") == "error"]
            self._fail(f"bridge exited with {self.bridge.returncode}"
                       + (f": {errors[-1]}" if errors else ""))

    def _finish(self) -> None:
        if self.interrupted and self.result.status == "complete":
            self.result.status, self.result.code = "interrupted", 130
        path = self.run_dir / "bridge_results.json"
        if path.exists():
            self.result.results = json.loads(path.read_text())
            if self.result.status == "complete" and not self.result.results.get("complete"):
                self._fail("the bridge ended before its last episode")

    # ------------------------------------------------------------------ helpers
    def _signal_all(self, sig: int) -> None:
        for child in self.children:
            child.signal(sig)

    def _write_pids(self) -> None:
        """``pids.json``: the process id of every child, for whoever supervises or tests it."""
        pids = {c.name: c.proc.pid for c in self.children if c.proc is not None}
        if self.wire is not None:
            pids["wire"] = self.wire.pid
        tmp = self.run_dir / "pids.json.tmp"
        tmp.write_text(json.dumps(pids))
        tmp.replace(self.run_dir / "pids.json")

    def _stop(self, grace_s: float) -> None:
        """Let the children finish on their own for ``grace_s``, then SIGINT, then SIGKILL."""
        children = self.children
        self.watchdog.step("the children to stop")
        deadline = time.monotonic() + grace_s
        while any(c.alive() for c in children) and time.monotonic() < deadline:
            time.sleep(0.05)
        for child in children:
            child.signal(signal.SIGINT)
        deadline = time.monotonic() + 10.0
        while any(c.alive() for c in children) and time.monotonic() < deadline:
            time.sleep(0.05)
        for child in children:
            child.signal(signal.SIGKILL)
        for child in children:
            if child.proc is None:
                continue
            self.watchdog.step(f"{child.name} (pid {child.proc.pid}) to exit after SIGKILL")
            try:
                child.proc.wait(timeout=KILL_WAIT_S)
            except subprocess.TimeoutExpired:
                _say(f"{child.name} (pid {child.proc.pid}) has not exited {KILL_WAIT_S:g} s "
                     "after SIGKILL; not waiting for it")

    def _show_progress(self) -> None:
        for event in self.events[self._seen:]:
            kind = event.get("event")
            if kind == "progress":
                speed = event["mean_speed"]
                _say(f"episode {event['episode'] + 1}/{self.args.episodes} step "
                     f"{event['step']:3d} mean speed "
                     f"{speed if speed is None else round(speed, 2)} m/s, "
                     f"collisions {event['collisions']}")
            elif kind == "matched":
                _say(f"all topics matched after {event['after_s']} s (the CAV nodes' own "
                     f"sides {event['node_side_lag_s']} s after the bridge's); stepping")
                if self.wire is not None and self.wire.poll() is None:
                    self.wire.send_signal(signal.SIGUSR1)  # the run's messages: impaired now
            elif kind == "error":
                _say(f"bridge error: {event['message']}")
        self._seen = len(self.events)


def run_stack(args: argparse.Namespace, run_dir: Path, spec: CavSpec,
              hold_watchdog: bool = False) -> LaunchResult:
    """Start every process, bring the managed nodes up, supervise until the bridge ends. With
    ``hold_watchdog`` the shutdown watchdog stays armed in the result (the caller disarms it)."""
    return Supervisor(args, run_dir, spec, hold_watchdog=hold_watchdog).run()


def clean_namespaces() -> int:
    """``cav-launch --clean-namespaces``: remove the namespaces of launchers that are gone,
    saying which; 0, or 1 if one could not be removed, 2 without root or ``ip``."""
    try:
        check_can_split()
    except HostsError as exc:
        print(f"cav-launch: --clean-namespaces: {exc}", file=sys.stderr)
        return 2
    removed, failed = remove_orphans()
    for ns in removed:
        print(f"removed {ns}")
    for ns in failed:
        print(f"could not remove {ns}", file=sys.stderr)
    if not removed and not failed:
        print("no namespace of a launcher that is gone")
    return 1 if failed else 0


def _clean_orphans_quietly() -> None:
    """At a start with root: remove what launchers that are gone left, saying so."""
    try:
        check_can_split()
    except HostsError:
        return
    removed, failed = remove_orphans()
    if removed:
        _say(f"removed {len(removed)} network namespace(s) of launchers that are gone: "
             f"{', '.join(removed)}")
    if failed:
        _say(f"could not remove the namespaces {', '.join(failed)} (run `cav-launch "
             "--clean-namespaces` as root)")


def build_parser() -> argparse.ArgumentParser:
    """The ``cav-launch`` command line: every option with a help line and its default."""
    parser = argparse.ArgumentParser(prog="cav-launch", description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3,
                        help="episodes to run (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the first episode; episode k runs seed S + k (default: "
                             "%(default)s, a development seed). Seeds that meet the training "
                             "stream are refused unless --training-collection says the run "
                             "records training data (see cav_core.seeds)")
    parser.add_argument("--training-collection", action="store_true",
                        help="this run records episodes to train on (cav-round's collect step): "
                             "--seed must then be a training-stream seed "
                             "(cav_core.seeds.training_seed) and --record is needed; without "
                             "it, training seeds are refused, as cav-eval and cav-compare do")
    parser.add_argument("--density", type=float, default=DEFAULT_DENSITY_VEH_H_LANE,
                        help="demand per incoming lane, veh/h/lane (default: %(default)s)")
    parser.add_argument("--policy", default="keep",
                        help=f"one of {', '.join(POLICIES)}, or a checkpoint folder; 'default' "
                             "is the shipped checkpoint trained for the density nearest "
                             "--density (policies/defaults.json; midway between two, e.g. 225 "
                             "between 150 and 300, the lower density's), named at start "
                             "(default: %(default)s)")
    parser.add_argument("--epsilon", type=float, default=0.0,
                        help="network policies: share of uniformly random available actions "
                             "(epsilon-greedy exploration; default: %(default)s)")
    parser.add_argument("--sample", action="store_true",
                        help="network policies draw from the masked softmax of their outputs "
                             "(a PPO actor's stochastic policy) instead of the argmax")
    parser.add_argument("--network-seed", type=int, default=0,
                        help="seed of the weights of 'untrained' (default: %(default)s)")
    parser.add_argument("--record", type=Path,
                        help="record a rosbag2 bag into this new folder (default: none, "
                             "nothing recorded)")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                        help="lockstep: the bridge steps as soon as every CAV has answered; "
                             "realtime: one step per step length of wall time "
                             "(default: %(default)s)")
    parser.add_argument("--domain-id", type=int, help="ROS_DOMAIN_ID (default: derived)")
    parser.add_argument("--deadline", type=float, default=1.0,
                        help="lockstep: seconds to wait for commands before the fallback "
                             "(default: %(default)s)")
    parser.add_argument("--restart", action="store_true",
                        help="respawn CAV nodes that die (the default; kept for old scripts)")
    parser.add_argument("--no-restart", action="store_true",
                        help="stop the run when a CAV node dies instead of respawning it")
    parser.add_argument("--json", type=Path,
                        help="write the run's episodes, mean and 95 %% CI, status and failures "
                             "as JSON here (default: none)")
    parser.add_argument("--plot", type=Path,
                        help="write a PNG of speed and fuel over time and a top-down snapshot "
                             "here (default: none)")
    parser.add_argument("--sumo-output", type=Path,
                        help="folder for SUMO's XML outputs (tripinfo, collisions, summary; "
                             "default: none, SUMO writes none)")
    parser.add_argument("--run-dir", type=Path, default=None,
                        help=f"logs and bridge results (default: {DEFAULT_RUN_DIR}/<time>)")
    parser.add_argument("--clean-namespaces", action="store_true",
                        help="only remove the network namespaces of --split-hosts launchers "
                             "that are gone (killed before their clean-up), print them, exit")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="any environment config field (sim_bridge/config.py), repeatable, "
                             "e.g. --set warmup_steps=300 (default: none)")
    parser.add_argument("--foxglove", type=int, nargs="?", const=FOXGLOVE_PORT,
                        metavar="PORT",
                        help="stream the run to Foxglove over WebSocket (port "
                             f"{FOXGLOVE_PORT} if none given; default: no Foxglove server)")
    parser.add_argument("--foxglove-host", default="127.0.0.1",
                        help="address the Foxglove server binds to (default: %(default)s, "
                             "localhost only)")
    parser.add_argument("--impair", metavar="DELAY_MS:LOSS",
                        help="the CAV nodes' fault injector: mean one-way delay (ms) and share "
                             "of messages lost, both directions (e.g. 20:0.2); seeded by --seed "
                             "(default: none, no impairment)")
    parser.add_argument("--split-hosts", action="store_true",
                        help="bridge and recorder in one network namespace, the CAV nodes in "
                             "another (created for the run, removed after it; needs root)")
    parser.add_argument("--wire", metavar="DELAY_MS:LOSS",
                        help="with --split-hosts: impair the link between the hosts itself, "
                             "below DDS (frames delayed and lost by a relay between them, where "
                             "reliable QoS can repair them); seeded by --seed (default: none)")
    parser.add_argument("--qos", choices=QOS_RELIABILITIES, default="reliable",
                        help="reliability of the per-state topics (states, commands, viewer "
                             "topics) in every process of the run (default: %(default)s)")
    parser.add_argument("--no-markers", action="store_true",
                        help="record the contract topics only (lean training bags: no road, "
                             "vehicle markers, poses or metrics)")
    return parser


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    return build_parser().parse_args(argv)


def check_port_free(host: str, port: int, flag: str) -> None:
    """``ValueError`` naming ``flag`` unless a TCP server can listen on ``host:port`` now."""
    if not 1 <= port <= 65535:
        raise ValueError(f"{flag} {port} must be a TCP port (1-65535)")
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host, port))
        except OSError as exc:
            raise ValueError(f"{flag} {port}: cannot listen on {host}:{port} ({exc.strerror})")\
                from None


def check_port_free_in(namespace: str, host: str, port: int, flag: str) -> None:
    """:func:`check_port_free` inside the network namespace ``namespace`` (from a thread of its
    own that enters it, so the caller stays where it is)."""
    errors: list[BaseException] = []

    def probe() -> None:
        try:
            enter(namespace)
            check_port_free(host, port, flag)
        except (HostsError, ValueError, OSError) as exc:
            errors.append(exc)

    thread = threading.Thread(target=probe, daemon=True)
    thread.start()
    thread.join(timeout=10)
    if thread.is_alive():
        raise ValueError(f"{flag} {port}: the port check in {namespace} did not finish")
    if errors:
        raise ValueError(f"{errors[0]} (in {namespace})")


def _host_for_url(host: str) -> str:
    return f"[{host}]" if ":" in host else host


def validate(args: argparse.Namespace) -> CavSpec:
    """Check every flag before anything starts; the scenario's spec. ``ValueError`` on the first
    problem, naming the flag."""
    if args.episodes < 1:
        raise ValueError(f"--episodes {args.episodes} must be >= 1")
    if args.seed < 0:
        raise ValueError(f"--seed {args.seed} must be >= 0")
    args.seed_stream = check_launch_seeds(args)
    if not args.deadline > 0:
        raise ValueError(f"--deadline {args.deadline} must be > 0 seconds")
    if not 0.0 <= args.epsilon <= 1.0:
        raise ValueError(f"--epsilon {args.epsilon} must be in [0, 1]")
    if args.sample and args.epsilon > 0.0:
        raise ValueError(f"--sample and --epsilon {args.epsilon} are two ways to explore: use one")
    if args.sample and args.policy in BASELINE_POLICIES:
        raise ValueError(f"--sample applies to network policies, not to --policy {args.policy}")
    if args.network_seed < 0:
        raise ValueError(f"--network-seed {args.network_seed} must be >= 0")
    if args.domain_id is not None and not 0 <= args.domain_id <= MAX_DOMAIN_ID:
        raise ValueError(f"--domain-id {args.domain_id} must be in [0, {MAX_DOMAIN_ID}]")
    if args.restart and args.no_restart:
        raise ValueError("--restart and --no-restart contradict each other")
    try:
        args.impairment = (Impairment.parse(args.impair, seed=args.seed)
                           if args.impair else Impairment(seed=args.seed))
    except ValueError as exc:
        raise ValueError(f"--impair: {exc}") from None
    if args.split_hosts:
        try:
            check_can_split()
        except HostsError as exc:
            raise ValueError(str(exc)) from None
    args.wire_impairment = None
    if args.wire is not None:
        if not args.split_hosts:
            raise ValueError("--wire impairs the link between the hosts: give --split-hosts too")
        try:
            args.wire_impairment = Impairment.parse(args.wire, seed=args.seed)
        except ValueError as exc:
            raise ValueError(f"--wire: {exc}") from None
    if args.no_markers and args.record is None:
        raise ValueError("--no-markers only changes what --record writes: give --record too")
    if args.foxglove is not None:
        check_port_free(args.foxglove_host, args.foxglove, "--foxglove")
    args.overrides = parse_overrides(args.set)
    resolved = resolve_policy(args.policy, args.density)
    if resolved not in POLICIES and not Path(resolved).is_dir():
        raise ValueError(
            f"unknown policy {resolved!r}: expected one of {POLICIES} or a checkpoint"
        )
    if args.record is not None and args.record.exists():
        raise ValueError(f"--record {args.record} exists already; bags are never overwritten")
    for flag, path, folder in (("--json", args.json, False), ("--plot", args.plot, False),
                               ("--record", args.record, True),
                               ("--sumo-output", args.sumo_output, True),
                               ("--run-dir", args.run_dir or DEFAULT_RUN_DIR, True)):
        if path is not None:
            check_writable(path, flag, folder)
    # The run's set-up, as cav-eval builds it: the policy's own needs (cav_driver; the junction
    # of signal, overpass and overpass-sumo; a checkpoint's observation mode) go to the bridge
    # and into the spec the CAV nodes check, and a --set that contradicts them is refused. A
    # policy-driven reference (overpass, the limit) runs its CAV nodes as accelerate does; a
    # SUMO-driven one's nodes answer the no-op. A checkpoint is loaded and checked here, not
    # in 8 node processes.
    run = set_up_run(args.policy, args.density, args.overrides, epsilon=args.epsilon,
                     network_seed=args.network_seed, sample=args.sample, prog=None)
    if run.load_spec != run.spec:  # the nodes load a checkpoint with the scenario's spec
        raise ValueError(
            f"--policy {run.policy} was trained for another spec than this scenario's "
            f"({'; '.join(run.load_spec.differences(run.spec))}, trained != scenario): the CAV "
            "nodes run a checkpoint only under its own spec (cav-eval can run it with the "
            "shield swapped)"
        )
    args.choice = run.choice
    args.overrides = {
        k: v for k, v in {**args.overrides, **run.needs.scenario_overrides}.items()
        if k != "cav_driver"
    }
    args.files = run.files
    args.policy = str(Path(run.policy).resolve()) if Path(run.policy).is_dir() else run.policy
    return run.spec


def check_launch_seeds(args: argparse.Namespace) -> str:
    """The stream of the run's seeds (:mod:`cav_core.seeds`); ``ValueError`` naming ``--seed``
    for seeds the run may not use. A run is an evaluation unless ``--training-collection`` says
    it records training data, and then its seeds must be training seeds: ``cav-round``'s collect
    step records its bags with the stack on seeds of the training stream
    (:func:`~cav_core.seeds.training_seed`), and no other run may touch them, so that no
    evaluation ever meets a training episode's traffic."""
    if not args.training_collection:
        try:
            return check_evaluation_seeds(args.seed, args.episodes)
        except SeedError as exc:
            raise SeedError(f"{exc} (a run that records training data, as cav-round's collect "
                            "step does, says so with --training-collection)") from None
    if args.record is None:
        raise ValueError("--training-collection records training data: give --record too")
    last = args.seed + args.episodes - 1
    if not TRAINING.contains(args.seed) or last > MAX_SEED:
        raise SeedError(f"--seed {args.seed}: a training collection runs on the "
                        f"{TRAINING.describe()} (cav_core.seeds.training_seed), not on "
                        f"{args.seed:,}-{last:,}")
    return TRAINING.name


def write_report(args: argparse.Namespace, result: LaunchResult) -> None:
    """The JSON of the run: whatever episodes finished, with the run's status."""
    results = result.results or {}
    records = results.get("episodes", [])
    report = {
        "policy": args.policy,
        "mode": args.mode,
        "status": result.status,
        "failures": result.failures,
        "config": results.get("config"),
        "spec": results.get("spec"),
        "episodes": records,
        "mean": mean_record(records, [*METRIC_KEYS, *ROS_EXTRA_KEYS]) if records else None,
        "ci95": ci95_record(records, [*METRIC_KEYS, *ROS_EXTRA_KEYS]) if records else None,
        "fallback_steps": results.get("fallback_steps"),
        "deadline_misses": results.get("deadline_misses"),
        "restarts": result.restarts,
    }
    if args.impairment.active:  # recorded when on: settings and each node's counts
        report["impairment"] = {**args.impairment.as_dict(), "nodes": result.impairment}
    if args.split_hosts:
        report["hosts"] = result.hosts
    report["qos"] = args.qos
    args.json.parent.mkdir(parents=True, exist_ok=True)
    partial = args.json.with_name(args.json.name + ".partial")
    partial.write_text(json.dumps(report, indent=1, allow_nan=False))
    partial.replace(args.json)  # whole or not at all (the watchdog may write it too)
    _say(f"wrote {args.json} ({len(records)} episode(s), {result.status})")


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``cav-launch``."""
    args = parse_args(argv)
    if args.clean_namespaces:
        return clean_namespaces()
    try:
        spec = validate(args)
    except ValueError as exc:  # CheckpointError and SpecError included
        print(f"cav-launch: {exc}", file=sys.stderr)
        return 2
    run_dir = args.run_dir or DEFAULT_RUN_DIR / time.strftime("%Y%m%d-%H%M%S")
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"cav-launch: --run-dir {run_dir}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    if args.choice is not None:  # which shipped checkpoint, and why (as cav-eval says it)
        _say(args.choice)
    held = {"report": ", held out", "training": ", a training collection"}
    _say(f"policy {args.policy} at {args.density:g} veh/h/lane, {args.episodes} episode(s) from "
         f"seed {args.seed} ({args.seed_stream} seeds"
         f"{held.get(args.seed_stream, ', not held out')})")
    result = run_stack(args, run_dir, spec, hold_watchdog=True)
    try:
        return _report(args, result)
    finally:
        watchdog = getattr(result, "watchdog", None)
        if watchdog is not None and argv is None:
            # The command line: the watchdog also covers the interpreter's exit.
            watchdog.on_expire = None
            watchdog.code = result.code
            watchdog.step("the interpreter to exit (the results are written)")
        elif watchdog is not None:  # called in process (tests): never exit the caller
            watchdog.disarm()


def _report(args: argparse.Namespace, result: LaunchResult) -> int:
    """The table, the JSON and the plot of a run; its exit status."""
    if result.restarts:
        _say(f"restarts: {result.restarts}")
    records = (result.results or {}).get("episodes", [])
    if records:
        print(format_table(records, extra_keys=ROS_EXTRA_KEYS,
                           title=f"policy={args.policy} density={args.density:g} (ROS stack, "
                                 f"{args.mode}, {result.status})"))
    else:
        _say("no finished episode")
    if args.json and (records or result.status != "complete"):
        write_report(args, result)
    if args.plot and records and result.results is not None:
        plot_run(records, result.results["snapshot"], args.files.net, args.plot,
                 title=f"{args.policy}, {args.density:g} veh/h/lane",
                 snapshot_time_s=result.results["snapshot_time_s"])
        _say(f"wrote {args.plot}")
    return result.code


if __name__ == "__main__":
    raise SystemExit(main())
