"""Decode rosbag2 bags recorded by the stack into :class:`~msgs_schema.episode.Episode` records.

Reads with ``rosbags`` (pure Python: no ROS installation, no ``rclpy``; the CDR is decoded by its
typestore and the messages go through :mod:`msgs_schema.records`, which imports no ROS either).
Messages are grouped by stamp (every message of one state carries the state's ROS time); each
state's observations and masks are rebuilt from the slot's odometry and front gap by
:func:`cav_core.observe.observe`, the same function the CAV nodes and the environment call, under
the spec **the bag carries** (the bridge's latched ``/intersection/spec``, which the recorder
writes into every bag). Rewards, applied actions, fallback flags and episode boundaries come from
the step status.

- The road side's junction state (``/intersection/junction``, recorded whenever the bridge
  publishes it) goes in too, through :func:`cav_core.v2x.observe_agent`, the function the CAV
  nodes call: a bag of the ``v2x`` observation mode decodes into the V2X observations (every
  slot's odometry and the junction state of each stamp), bit for bit as the environment and the
  nodes compute them, and needs that topic in every state (a bag without it is refused, naming
  it); in either mode a slot the junction state reports ``deferred`` (SUMO drives it) has the
  no-op as its only action, as in the environment.

- A bag without a spec (recorded before specs travelled with the data) is decoded with the spec
  the caller gives (``default_spec``, built from the command line's configuration), with a
  warning; with none given, with the default scenario's.
- ``overrides`` are the ``--set NAME=VALUE`` values of the command line: one that contradicts the
  configuration recorded in the bag is an error naming both values.
- A bag that cannot be read, or a folder with an MCAP file but no ``metadata.yaml`` (what a killed
  recorder leaves: ``cav-bag recover`` repairs it), is named in a warning and skipped by
  :func:`read_bag_dir`, or raises :class:`BagError` with ``strict``.
"""

from __future__ import annotations

import logging
from collections import defaultdict
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bags.errors import BagError
from cav_core.spec import CavSpec, RunDescription, SpecError
from cav_core.v2x import observe_agent
from msgs_schema import topics
from msgs_schema.episode import Episode
from msgs_schema.junction import decode_junction
from msgs_schema.records import StepStatus, decode_front_gap, decode_odometry, decode_step_status
from sim_bridge.bags import read_messages
from sim_bridge.cav_spec import spec_for
from sim_bridge.config import EnvConfig, map_deprecated, recorded_values
from sim_bridge.scenario import generate

log = logging.getLogger(__name__)
CONTRACT_TOPICS = frozenset(spec.name for spec in topics.contract_topics())
"""What an episode decodes from (a bag's viewer topics are skipped)."""


@dataclass
class BagContents:
    """What one bag decodes into."""

    episodes: list[Episode]
    spec: CavSpec
    """The spec the episodes were decoded with."""
    run: RunDescription | None
    """The run description the bag carries (``None``: an older bag without one)."""


def default_scenario_spec(overrides: Mapping[str, Any] | None = None) -> CavSpec:
    """The spec of the default scenario with ``overrides`` (generates the scenario's files,
    cached, to know where its junction begins)."""
    config = EnvConfig.from_kwargs(**dict(overrides or {}))
    return spec_for(config, generate(config.scenario, step_length_s=config.step_length_s))


def check_overrides(run: RunDescription, overrides: Mapping[str, Any], source: str) -> None:
    """Raise :class:`BagError` if a ``--set`` value contradicts the recorded configuration."""
    recorded = recorded_values(run.flat_config())
    for name, value in map_deprecated(overrides).items():
        key = "density_veh_h_lane" if name == "density" else name
        if key in recorded and recorded[key] != value:
            raise BagError(
                f"{source}: --set {name}={value!r} contradicts the bag's recorded "
                f"{key}={recorded[key]!r} (the bag is decoded with its own configuration)"
            )


def read_bag(
    bag: Path,
    default_spec: CavSpec | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> BagContents:
    """Every complete episode of one bag, in order (a trailing incomplete one is dropped), with
    the spec they were decoded with."""
    bag = Path(bag)
    if not (bag / "metadata.yaml").exists():
        hint = " (a killed recorder's bag: repair it with `cav-bag recover`)" if any(
            bag.glob("*.mcap")) else ""
        raise BagError(f"bag {bag} has no metadata.yaml{hint}")
    odom_slot = {topics.odom_topic(i): i for i in range(topics.N_SLOTS)}
    gap_slot = {topics.front_gap_topic(i): i for i in range(topics.N_SLOTS)}
    states: dict[int, dict[str, Any]] = defaultdict(dict)
    runs: list[RunDescription] = []
    try:
        for topic, msg in read_messages(bag, CONTRACT_TOPICS):
            if topic == topics.STEP_TOPIC:
                status = decode_step_status(msg)
                states[status.stamp_ns]["status"] = status
            elif topic in odom_slot:
                reading = decode_odometry(msg)
                states[reading.stamp_ns][f"odom{odom_slot[topic]}"] = reading
            elif topic in gap_slot:
                stamp, gap = decode_front_gap(msg)
                states[stamp][f"gap{gap_slot[topic]}"] = gap
            elif topic == topics.JUNCTION_TOPIC:
                report = decode_junction(msg)
                states[report.stamp_ns]["junction"] = report
            elif topic == topics.SPEC_TOPIC:
                runs.append(RunDescription.from_json(msg.data, f"bag {bag} {topic}"))
    except SpecError as exc:
        raise BagError(f"bag {bag}: {exc}") from exc
    except Exception as exc:  # rosbags raises several types for damaged files
        raise BagError(f"bag {bag} cannot be read: {type(exc).__name__}: {exc}") from exc

    run = runs[0] if runs else None
    if any(r != run for r in runs):
        raise BagError(f"bag {bag} holds {len({r.run_id for r in runs})} different runs' specs")
    if run is not None:
        check_overrides(run, overrides or {}, f"bag {bag}")
        spec = run.spec
    else:
        spec = default_spec if default_spec is not None else default_scenario_spec(overrides)
        log.warning("bag %s carries no spec (recorded before specs were): decoding it with the "
                    "configuration given (%s)", bag, spec.to_json())
    if spec.n_slots != topics.N_SLOTS:
        raise BagError(f"bag {bag}: spec has {spec.n_slots} slots, the contract {topics.N_SLOTS}")
    return BagContents(_episodes(bag, states, spec), spec, run)


def read_bag_episodes(
    bag: Path,
    default_spec: CavSpec | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> list[Episode]:
    """Every complete episode of one bag (see :func:`read_bag`)."""
    return read_bag(bag, default_spec, overrides).episodes


def _episodes(bag: Path, states: dict[int, dict[str, Any]], spec: CavSpec) -> list[Episode]:
    n_slots = spec.n_slots
    needed = {"status"} | {f"{k}{i}" for i in range(n_slots) for k in ("odom", "gap")}
    if spec.obs_mode == "v2x":  # the V2I entries (v2v reads the peers' odometry only)
        if states and not any("junction" in entry for entry in states.values()):
            raise BagError(
                f"bag {bag}: its spec observes {spec.obs_mode!r}, which needs the road side's "
                f"junction state ({topics.JUNCTION_TOPIC}), and the bag has none"
            )
        needed.add("junction")
    stamps = sorted(states)
    complete = [needed <= states[s].keys() for s in stamps]
    # A recording cut short (recorder killed) ends with partial states: drop that tail only.
    while complete and not complete[-1]:
        log.warning("bag %s: dropping the incomplete state at %d ns", bag, stamps.pop())
        complete.pop()
    if not all(complete):
        first = stamps[complete.index(False)]
        missing = sorted(needed - states[first].keys())
        raise BagError(f"bag {bag}: state at {first} ns lacks {missing}")

    episodes: list[Episode] = []
    current: list[tuple[StepStatus, np.ndarray, np.ndarray]] = []
    for stamp in stamps:
        entry = states[stamp]
        status = entry["status"]
        obs_rows, mask_rows = [], []
        readings = [entry[f"odom{slot}"] for slot in range(n_slots)]
        present = [r if r.vehicle_id is not None else None for r in readings]
        junction = entry.get("junction")
        for slot in range(n_slots):
            obs, mask = observe_agent(
                spec, slot, present[slot], entry[f"gap{slot}"], present, junction
            )
            obs_rows.append(obs)
            mask_rows.append(mask)
        if status.step == 0:
            current = []
        current.append((status, np.asarray(obs_rows, dtype=np.float32),
                        np.asarray(mask_rows, dtype=np.int8)))
        if status.step > 0 and (status.terminated or status.truncated):
            episodes.append(_episode(current))
            current = []
    return episodes


def _episode(states: list[tuple[StepStatus, np.ndarray, np.ndarray]]) -> Episode:
    statuses = [s for s, _, _ in states]
    transitions = statuses[1:]
    return Episode(
        seed=statuses[0].seed,
        obs=np.stack([o for _, o, _ in states]),
        avail=np.stack([a for _, _, a in states]).astype(np.int8),
        actions=np.asarray([s.applied for s in transitions], dtype=np.int64),
        fallback=np.asarray([s.fallback for s in transitions], dtype=bool),
        reward=np.asarray([s.reward for s in transitions], dtype=np.float64),
        collisions=np.asarray([s.collisions for s in transitions], dtype=np.int64),
        vehicles=np.asarray([list(s.vehicles) for s in statuses], dtype=object),
        terminated=transitions[-1].terminated,
        truncated=transitions[-1].truncated,
    )


def bag_folders(bags: Path) -> list[Path]:
    """Every bag under ``bags``: folders holding a ``metadata.yaml`` or an ``.mcap`` file."""
    root = Path(bags)
    found = {p.parent for p in root.rglob("metadata.yaml")}
    found |= {p.parent for p in root.rglob("*.mcap")}
    return sorted(found)


def read_bag_dir(
    bags: Path,
    strict: bool = False,
    default_spec: CavSpec | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> list[Episode]:
    """Episodes of every bag under ``bags``; see :func:`read_bags`."""
    return [ep for contents in read_bags(bags, strict, default_spec, overrides)
            for ep in contents.episodes]


def read_bags(
    bags: Path,
    strict: bool = False,
    default_spec: CavSpec | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> list[BagContents]:
    """Every readable bag under ``bags``. An unreadable bag, or one without ``metadata.yaml``,
    is named in a warning and skipped, or raises :class:`BagError` with ``strict``."""
    if not Path(bags).is_dir():
        raise BagError(f"{bags} is not a folder of bags")
    contents = []
    for bag in bag_folders(bags):
        try:
            contents.append(read_bag(bag, default_spec, overrides))
        except BagError as exc:
            if strict:
                raise
            log.warning("skipping %s", exc)
    return contents
