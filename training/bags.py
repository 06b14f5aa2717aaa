"""Decode rosbag2 bags recorded by the stack into :class:`~msgs_schema.episode.Episode` records.

Reads with ``rosbags`` (pure Python: no ROS installation, no ``rclpy.init``), groups the messages
by stamp (every message of one state carries the state's ROS time), rebuilds each state's
observations and masks from the slot's odometry and front gap with the same shared code the CAV
nodes use, and takes rewards, applied actions, fallback flags and episode boundaries from the
step status. A bag that cannot be read is named in a warning and skipped, or raises with
``strict``.
"""

from __future__ import annotations

import logging
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.rosbag2 import Reader

from msgs_schema import topics
from msgs_schema.codec import decode_front_gap, decode_odometry, decode_step_status
from msgs_schema.episode import Episode
from msgs_schema.observation import ObservationNormalisation
from sim_bridge.bags import TYPESTORE
from sim_bridge.masks import action_mask
from sim_bridge.observe import EMPTY_OBSERVATION, vehicle_observation

log = logging.getLogger(__name__)


class BagError(RuntimeError):
    """A bag that cannot be decoded; the message names it and says why."""


def _messages(bag: Path) -> Iterator[tuple[str, Any]]:
    with Reader(bag) as reader:
        for connection, _, raw in reader.messages():
            yield connection.topic, TYPESTORE.deserialize_cdr(raw, connection.msgtype)


def read_bag_episodes(
    bag: Path,
    junction_entry_m: float,
    norm: ObservationNormalisation | None = None,
    step_length_s: float = 0.1,
    mask_min_gap_m: float = 5.0,
    stop_margin_m: float | None = 1.0,
    n_slots: int = topics.N_SLOTS,
) -> list[Episode]:
    """Every complete episode of one bag, in order (a trailing incomplete one is dropped)."""
    norm = norm or ObservationNormalisation()
    odom_slot = {topics.odom_topic(i): i for i in range(n_slots)}
    gap_slot = {topics.front_gap_topic(i): i for i in range(n_slots)}
    states: dict[int, dict[str, Any]] = defaultdict(dict)
    try:
        for topic, msg in _messages(Path(bag)):
            if topic == topics.STEP_TOPIC:
                status = decode_step_status(msg, n_slots)
                states[status.stamp_ns]["status"] = status
            elif topic in odom_slot:
                reading = decode_odometry(msg)
                states[reading.stamp_ns][f"odom{odom_slot[topic]}"] = reading
            elif topic in gap_slot:
                stamp, gap = decode_front_gap(msg)
                states[stamp][f"gap{gap_slot[topic]}"] = gap
    except Exception as exc:  # rosbags raises several types for damaged files
        raise BagError(f"bag {bag} cannot be read: {type(exc).__name__}: {exc}") from exc

    needed = {"status"} | {f"{k}{i}" for i in range(n_slots) for k in ("odom", "gap")}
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
    current: list[tuple[Any, np.ndarray, np.ndarray]] = []
    for stamp in stamps:
        entry = states[stamp]
        status = entry["status"]
        obs, avail = [], []
        for slot in range(n_slots):
            reading, gap = entry[f"odom{slot}"], entry[f"gap{slot}"]
            occupied = reading.vehicle_id is not None
            obs.append(
                vehicle_observation(slot, reading.x_m, reading.y_m, reading.speed_mps,
                                    reading.qz, reading.qw, junction_entry_m, norm, gap)
                if occupied else EMPTY_OBSERVATION
            )
            avail.append(action_mask(occupied, reading.speed_mps, gap, step_length_s,
                                     norm.speed_scale_mps, mask_min_gap_m, stop_margin_m))
        if status.step == 0:
            current = []
        current.append((status, np.asarray(obs, dtype=np.float32), np.stack(avail)))
        if status.step > 0 and (status.terminated or status.truncated):
            episodes.append(_episode(current))
            current = []
    return episodes


def _episode(states: list[tuple[Any, np.ndarray, np.ndarray]]) -> Episode:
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


def read_bag_dir(bags: Path, strict: bool = False, **kwargs: Any) -> list[Episode]:
    """Episodes of every bag under ``bags`` (folders holding a ``metadata.yaml``)."""
    episodes = []
    for bag in sorted(p.parent for p in Path(bags).rglob("metadata.yaml")):
        try:
            episodes += read_bag_episodes(bag, **kwargs)
        except BagError as exc:
            if strict:
                raise
            log.warning("skipping %s", exc)
    return episodes
