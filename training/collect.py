"""Episode collectors for the trainer and the evaluation, as local processes or as Ray actors.

A :class:`Collector` owns one environment (libsumo runs one simulation per process, so one
collector per process) and a copy of the agent network. It runs :class:`Job` s:

- ``train``: one epsilon-greedy episode of the batched network (:class:`NetworkTeam`) on the
  training scenario (for a PPO actor: each action drawn from its masked softmax), returned as an
  :class:`~msgs_schema.episode.Episode` with its metrics;
- ``eval``: ``count`` greedy episodes of the same batched network on the evaluation scenario,
  from seed ``seed`` on, returned as the records of :func:`training.rollout.run_episodes`
  (greedy, the batched forward picks the actions of the nodes' per-slot :class:`NetworkPolicy`
  up to float rounding, at a fraction of its cost).

A job names the weights version it must run with; the weights travel beside a job only when the
collector's copy is older. What a job returns depends only on the job and its weights, never on
which collector ran it or where: the same job gives the same episode in a local process and in a
Ray actor (a test checks it), and an evaluation split over collectors gives the records of one
serial run.

Two pools run collectors behind the same three calls (``submit``, ``poll``, ``close``):

- :class:`LocalPool`: ``spawn`` processes on this machine, jobs in per-collector queues, results in
  one shared queue;
- :class:`RayPool`: Ray actors (``num_cpus=1`` each, so each one is its own process with its own
  libsumo), on a local Ray instance or an existing cluster (``address``). Every machine of the
  cluster needs the project installed at the same path (``./scripts/setup-venv.sh``) and the
  same Python (docs/training.md, Ray).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import queue
import signal
import socket
import subprocess
import sys
import time
import traceback
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch

from cav_nodes.agent_net import AgentNetConfig, AgentNetwork
from cav_nodes.policies import NetworkTeam
from sim_bridge.config import EnvConfig
from sim_bridge.env import IntersectionEnv
from training.rollout import collect_episode, run_episodes

COLLECTOR_NICENESS = 10
"""Collector processes run at this lower CPU priority: the learner is the loop's serial chain, so
on a machine it shares with collectors it takes a core first and they use what is left (on 2
cores, equal priority left the learner about 70 % of a core)."""
Weights = dict[str, np.ndarray]
"""An agent network's state dict as NumPy arrays (what crosses process boundaries)."""
RAY_CONNECT_TIMEOUT_S = 30.0
"""How long ``--ray ADDRESS`` may take to answer before the command gives up, naming it (read
at each call, so a test may lower it)."""
_HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes((0, 0, 0, 4, 0, 0, 0, 0, 0))
"""An HTTP/2 client's connection preface and an empty SETTINGS frame: a gRPC server (a Ray head)
answers with a SETTINGS frame of its own."""
_HTTP2_SETTINGS = 4
"""The frame type byte of an HTTP/2 SETTINGS frame."""
_PROBE_MARK = "cav-ray-probe:"
_RAY_PROBE = f"""
import sys
try:
    import ray
    ray.init(address=sys.argv[1], log_to_driver=False)
    ray.shutdown()
except Exception as exc:
    text = str(exc).strip()
    print("{_PROBE_MARK}", type(exc).__name__ + ": " + (text.splitlines()[0] if text else ""))
    sys.exit(3)
"""
"""The throw-away driver of :func:`_probe_ray`."""


def export_weights(agent: AgentNetwork) -> Weights:
    """The agent network's weights as NumPy copies: what a collector loads."""
    return {k: v.detach().cpu().numpy().copy() for k, v in agent.state_dict().items()}


@dataclass(frozen=True)
class Job:
    """One unit of collection work. ``kind`` is ``train`` (one episode of seed ``seed`` at
    ``epsilon``) or ``eval`` (``count`` greedy episodes from seed ``seed``); ``version`` is the
    weights version it runs with; ``tag`` is the learner's bookkeeping (which evaluation)."""

    kind: str
    seed: int
    version: int
    epsilon: float = 0.0
    count: int = 1
    tag: int = 0

    def __post_init__(self) -> None:
        if self.kind not in ("train", "eval"):
            raise ValueError(f"job kind {self.kind!r} must be train or eval")


@dataclass
class Result:
    """What a job returns: ``episode`` and ``summary`` (train) or ``records`` (eval)."""

    job: Job
    episode: Any = None
    """The :class:`~msgs_schema.episode.Episode` of a train job."""
    summary: dict[str, Any] = field(default_factory=dict)
    """The environment's metrics summary of a train job's episode."""
    records: list[dict[str, Any]] = field(default_factory=list)
    """The per-episode records of an eval job, in seed order."""


@dataclass(frozen=True)
class CollectorSpec:
    """Everything a collector process needs to build its environment and network (picklable)."""

    density: float
    env_overrides: dict[str, Any]
    agent_config: dict[str, int]
    sample_actions: bool = False
    """Train jobs draw each action from the masked softmax of the network's outputs (a PPO
    actor) instead of epsilon-greedy over its Q-values."""


class Collector:
    """One environment and one agent network; runs jobs (see the module docstring)."""

    def __init__(self, spec: CollectorSpec) -> None:
        torch.set_num_threads(1)
        self.train_config = EnvConfig.from_kwargs(density=spec.density, **spec.env_overrides)
        self.eval_config = EnvConfig.for_evaluation(spec.density, spec.env_overrides)
        self.network = AgentNetwork(AgentNetConfig(**spec.agent_config))
        self.sample_actions = spec.sample_actions
        self.version = -1
        self._env: Any = None

    def load(self, version: int, weights: Weights) -> None:
        """Take the learner's weights ``version``."""
        # A copy: arrays from Ray's object store are read-only.
        self.network.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in
                                      weights.items()})
        self.version = version

    def run(self, job: Job) -> Result:
        """Run ``job`` with the loaded weights (which must be the job's version)."""
        if job.version != self.version:
            raise RuntimeError(f"job needs weights version {job.version}, the collector holds "
                               f"{self.version}")
        if job.kind == "train":
            return self._train(job)
        return self._eval(job)

    def _train(self, job: Job) -> Result:
        if self._env is None:
            self._env = IntersectionEnv(self.train_config)
        team = NetworkTeam(self.network, self._env.n_agents, job.epsilon,
                           sample=self.sample_actions)
        episode = collect_episode(self._env, team, job.seed)
        return Result(job, episode=episode, summary=self._env.metrics.summary())

    def _eval(self, job: Job) -> Result:
        self.close()  # the process's one libsumo goes to the evaluation's environment
        team = NetworkTeam(self.network, self.eval_config.n_agents, epsilon=0.0)
        return Result(job, records=run_episodes(team, job.count, job.seed, self.eval_config))

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None


def seed_blocks(first_seed: int, episodes: int, parts: int) -> list[tuple[int, int]]:
    """``episodes`` consecutive seeds from ``first_seed`` in at most ``parts`` contiguous blocks
    of near-equal size, as ``(first seed, count)``: how evaluations are split over workers."""
    parts = min(parts, episodes)
    blocks, first = [], first_seed
    for index in range(parts):
        count = episodes // parts + (index < episodes % parts)
        blocks.append((first, count))
        first += count
    return blocks


class CollectorPool(Protocol):
    """Collectors behind one interface: the trainer's loop does not know where they run."""

    size: int

    def submit(self, index: int, job: Job, weights: Weights | None) -> None:
        """Queue ``job`` on collector ``index``; ``weights`` (the job's version) when its copy is
        older. Jobs of one collector run in the order they were submitted."""
        ...

    def poll(self, timeout_s: float) -> list[tuple[int, Result]]:
        """Results finished so far, waiting at most ``timeout_s`` for the first one."""
        ...

    def close(self) -> None: ...


# ---------------------------------------------------------------------- local processes
def _serve(index: int, spec: CollectorSpec, jobs: Any, results: Any) -> None:
    """A local collector process: jobs from its queue until ``None``; an error is sent back
    (with its traceback) instead of a result, and ends the process. Ctrl-C is the trainer's to
    handle (it saves a resumable state and closes the pool): the collector ignores it."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    os.nice(COLLECTOR_NICENESS)
    collector = Collector(spec)
    try:
        while True:
            item = jobs.get()
            if item is None:
                break
            job, weights = item
            if weights is not None:
                collector.load(job.version, weights)
            results.put((index, collector.run(job)))
    except Exception:  # reported to the learner, which stops the run naming the collector
        results.put((index, traceback.format_exc()))
    finally:
        collector.close()


class CollectorError(RuntimeError):
    """A collector failed; the message names it and carries its traceback."""


class LocalPool:
    """``size`` collector processes on this machine (``spawn``: a clean libsumo in each)."""

    def __init__(self, size: int, spec: CollectorSpec) -> None:
        if size < 1:
            raise ValueError(f"a pool needs at least one collector, got {size}")
        ctx = mp.get_context("spawn")
        self.size = size
        self._results = ctx.Queue()
        self._jobs = [ctx.Queue() for _ in range(size)]
        self._procs = [
            ctx.Process(target=_serve, args=(i, spec, self._jobs[i], self._results),
                        daemon=True, name=f"collector-{i}")
            for i in range(size)
        ]
        for proc in self._procs:
            proc.start()

    def submit(self, index: int, job: Job, weights: Weights | None) -> None:
        self._jobs[index].put((job, weights))

    def poll(self, timeout_s: float) -> list[tuple[int, Result]]:
        out: list[tuple[int, Result]] = []
        try:
            out.append(self._results.get(timeout=timeout_s) if timeout_s > 0
                       else self._results.get_nowait())
            while True:
                out.append(self._results.get_nowait())
        except queue.Empty:
            pass
        for index, result in out:
            if isinstance(result, str):
                raise CollectorError(f"collector {index} failed:\n{result}")
        if not out:
            for index, proc in enumerate(self._procs):
                if not proc.is_alive():
                    raise CollectorError(f"collector {index} died (exit code {proc.exitcode})")
        return out

    def close(self) -> None:
        for jobs in self._jobs:
            with contextlib.suppress(Exception):
                jobs.put(None)
        for proc in self._procs:
            proc.join(timeout=15)
            if proc.is_alive():
                proc.kill()
                proc.join(timeout=5)


# ---------------------------------------------------------------------- Ray actors
class _NiceCollector(Collector):
    """A collector that lowers its own process's priority (a Ray actor is its own process)."""

    def __init__(self, spec: CollectorSpec) -> None:
        os.nice(COLLECTOR_NICENESS)
        super().__init__(spec)


class RayPool:
    """``size`` collectors as Ray actors (``num_cpus=1`` each).

    Args:
        address: an existing cluster (``ray start --head`` on one machine,
            ``ray start --address=HEAD:6379`` on the others; then ``HEAD:6379`` or ``auto``
            here); empty for a local Ray instance started (and shut down) by this pool, with one
            CPU per collector or the machine's count, whichever is larger.
    """

    def __init__(self, size: int, spec: CollectorSpec, address: str = "") -> None:
        import ray

        if size < 1:
            raise ValueError(f"a pool needs at least one collector, got {size}")
        self.size = size
        self._ray = ray
        self._owns_ray = not ray.is_initialized()
        if self._owns_ray:
            init_ray(address, size)
        actor: Any = ray.remote(num_cpus=1)(_NiceCollector)  # methods gain .remote
        self._actors: list[Any] = [actor.remote(spec) for _ in range(size)]
        self._pending: dict[Any, int] = {}

    def submit(self, index: int, job: Job, weights: Weights | None) -> None:
        actor = self._actors[index]
        if weights is not None:
            actor.load.remote(job.version, weights)  # a caller's calls run in order
        self._pending[actor.run.remote(job)] = index

    def poll(self, timeout_s: float) -> list[tuple[int, Result]]:
        ray = self._ray
        if not self._pending:
            return []
        refs = list(self._pending)
        ready, rest = ray.wait(refs, num_returns=1, timeout=max(timeout_s, 0.0))
        if ready and rest:
            more, _ = ray.wait(rest, num_returns=len(rest), timeout=0)
            ready += more
        out = []
        for ref in ready:
            index = self._pending.pop(ref)
            try:
                out.append((index, ray.get(ref)))
            except Exception as exc:  # RayTaskError / RayActorError: name the collector
                raise CollectorError(f"collector {index} (Ray actor) failed: {exc}") from exc
        return out

    def close(self) -> None:
        ray = self._ray
        for actor in self._actors:
            with contextlib.suppress(Exception):
                ray.kill(actor)
        if self._owns_ray:
            ray.shutdown()


def _http2_reply(conn: socket.socket, deadline: float) -> bytes:
    """The first frame header (9 bytes, fewer if the peer closes) a server sends back to an
    HTTP/2 client preface on ``conn``, waiting until ``deadline`` (``TimeoutError`` then)."""
    conn.sendall(_HTTP2_PREFACE)
    reply = b""
    while len(reply) < 9:
        conn.settimeout(max(deadline - time.monotonic(), 1e-3))
        chunk = conn.recv(9 - len(reply))
        if not chunk:
            break
        reply += chunk
    return reply


def _not_grpc(reply: bytes) -> str:
    """What a reply that is not an HTTP/2 SETTINGS frame says about the server."""
    if not reply:
        return "it closed the connection without a word"
    if reply.startswith(b"HTTP/") or reply.lstrip().startswith(b"<"):  # a status line or a page
        return "an HTTP/1 server answered"
    return f"it answered {reply!r}, not HTTP/2"


def check_ray_address(address: str, timeout_s: float | None = None) -> None:
    """``ValueError`` naming ``--ray ADDRESS`` unless its head answers within ``timeout_s``
    (default :data:`RAY_CONNECT_TIMEOUT_S`) the way a Ray head does: a TCP connection, then an
    HTTP/2 SETTINGS frame to an HTTP/2 preface (Ray's GCS and its client server speak gRPC, so an
    HTTP server, a database or anything else that listens there is refused at once, not waited
    on for minutes by Ray's own connect). ``""``, a local instance, and ``auto``, which Ray
    resolves itself, pass without a probe (:func:`init_ray` checks those). With ``RAY_USE_TLS``
    set the head speaks TLS first, so only the TCP connection is checked."""
    if address in ("", "auto"):
        return
    timeout_s = RAY_CONNECT_TIMEOUT_S if timeout_s is None else timeout_s
    target = address.removeprefix("ray://")
    host, sep, port_text = target.rpartition(":")
    if not sep or not host or not port_text.isdigit():
        raise ValueError(f"--ray {address}: give HEAD:PORT (e.g. 10.0.0.5:6379) or auto")
    deadline = time.monotonic() + timeout_s
    try:
        conn = socket.create_connection((host.strip("[]"), int(port_text)), timeout=timeout_s)
    except OSError as exc:
        reason = "no answer" if isinstance(exc, TimeoutError) else (exc.strerror or str(exc))
        raise ValueError(f"--ray {address}: the Ray head cannot be reached within "
                         f"{timeout_s:g} s ({reason})") from None
    with conn:
        if os.environ.get("RAY_USE_TLS", "0").lower() in ("1", "true"):
            return
        try:
            reply = _http2_reply(conn, deadline)
        except TimeoutError:
            raise ValueError(f"--ray {address}: something accepted the connection but did not "
                             f"answer within {timeout_s:g} s as a Ray head does (gRPC)") from None
        except OSError as exc:
            reply = b""
            if not isinstance(exc, ConnectionResetError):
                raise ValueError(f"--ray {address}: the connection failed "
                                 f"({exc.strerror or exc})") from None
    if len(reply) < 9 or reply[3] != _HTTP2_SETTINGS:
        raise ValueError(f"--ray {address} is not a Ray head: {_not_grpc(reply)} (a Ray head's "
                         "GCS port speaks gRPC; `ray start --head` prints the address, "
                         "HEAD:6379 by default)")


def _probe_ray(address: str, timeout_s: float) -> None:
    """Connect a throw-away driver process to the cluster at ``address`` and disconnect:
    ``ValueError`` naming the address when it fails or takes over ``timeout_s`` (the process
    group is then killed). Ray's own connect retries for many minutes; this bounds it, and it
    resolves ``auto`` as Ray does."""
    proc = subprocess.Popen([sys.executable, "-c", _RAY_PROBE, address],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        out, _ = proc.communicate(timeout=max(timeout_s, 1e-3))
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise ValueError(f"--ray {address}: no Ray cluster answered within {timeout_s:g} s "
                         "(is the head up, and is it Ray's GCS port?)") from None
    if proc.returncode != 0:
        lines = [line for line in out.splitlines() if line.startswith(_PROBE_MARK)]
        reason = (lines[-1].removeprefix(_PROBE_MARK).strip() if lines
                  else f"the probe exited with {proc.returncode}")
        raise ValueError(f"--ray {address}: cannot connect to a Ray cluster ({reason})")


def init_ray(address: str, size: int, timeout_s: float | None = None) -> None:
    """Connect to the cluster at ``address``, or start a local Ray instance with CPUs for
    ``size`` single-CPU actors (at least the machine's count), no dashboard and a small object
    store (episodes and weights are a few MB). A cluster must answer within ``timeout_s``
    (default :data:`RAY_CONNECT_TIMEOUT_S`; :func:`check_ray_address`, then a probe driver):
    otherwise ``ValueError`` naming the address, before this process connects."""
    import ray

    if address:
        timeout_s = RAY_CONNECT_TIMEOUT_S if timeout_s is None else timeout_s
        started = time.monotonic()
        check_ray_address(address, timeout_s)
        _probe_ray(address, timeout_s - (time.monotonic() - started))
        try:
            ray.init(address=address, log_to_driver=True)
        except (ConnectionError, RuntimeError) as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ValueError(f"--ray {address}: cannot connect to a Ray cluster "
                             f"({first})") from None
        return
    ray.init(num_cpus=max(size, os.cpu_count() or 1), include_dashboard=False,
             object_store_memory=256 * 1024 * 1024, log_to_driver=True)


def make_pool(size: int, spec: CollectorSpec, ray_address: str | None) -> CollectorPool:
    """Local processes (``ray_address`` ``None``) or Ray actors (``""``: a local Ray instance,
    else the cluster at that address)."""
    if ray_address is None:
        return LocalPool(size, spec)
    return RayPool(size, spec, ray_address)
