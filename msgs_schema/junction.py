"""The road side's junction state as ``/intersection/junction`` carries it (no ROS import).

:func:`junction_values` is the encoder the bridge calls (it turns the environment's
:class:`cav_core.shield.JunctionState` into the ``KeyValue`` pairs of the message's one status);
:func:`decode_junction` and :func:`decode_junction_values` are the decoders the CAV nodes and the
bag reader call. Both ends are plain data, so the round trip is tested without ROS, and the
decoder reads rclpy messages and the ``rosbags`` dataclasses of a recorded bag alike. The layout
is documented in :mod:`msgs_schema.topics`.

A slot's ``state`` packs its two flags: ``granted`` is ``state == "granted"``; ``inside`` is
``state in ("inside", "deferred")``; the shield never grants a vehicle that holds the junction,
so no state is lost (the encoder refuses a junction state that says otherwise).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

from msgs_schema.records import from_time
from msgs_schema.topics import JUNCTION_STATUS_NAME, N_SLOTS

EMPTY, HELD, GRANTED, INSIDE, DEFERRED = "empty", "held", "granted", "inside", "deferred"
JUNCTION_STATES: tuple[str, ...] = (EMPTY, HELD, GRANTED, INSIDE, DEFERRED)
"""Every value of ``state_<i>`` (meaning: :mod:`msgs_schema.topics`)."""
ROAD_SIDE_ID = "road_side"
"""``hardware_id`` of the junction status."""


class JunctionView(Protocol):
    """The road side's decisions, slot by slot (one entry per slot in each): what the encoder
    reads of :class:`cav_core.shield.JunctionState` and what the V2X observation reads of it or
    of a decoded :class:`JunctionReport` (:func:`cav_core.observe.v2x_entries`)."""

    @property
    def granted(self) -> Sequence[bool]: ...
    @property
    def inside(self) -> Sequence[bool]: ...
    @property
    def rank(self) -> Sequence[int]: ...
    @property
    def clearing_conflicts(self) -> Sequence[int]: ...
    @property
    def zone_wait_s(self) -> Sequence[float]: ...


@dataclass(frozen=True)
class JunctionReport:
    """One ``/intersection/junction`` message, decoded: a :class:`JunctionView`
    (``granted``, ``inside``, ``rank``, ``clearing_conflicts``), plus ``deferred`` (slots SUMO
    still drives: their CAV may only take the no-op) and each slot's ``state``."""

    stamp_ns: int
    states: tuple[str, ...]
    rank: tuple[int, ...]
    clearing_conflicts: tuple[int, ...]
    zone_wait_s: tuple[float, ...] = ()
    """Zone rule only (empty otherwise): per slot, the rough time until the zone it waits for
    clears (s)."""
    granted: tuple[bool, ...] = field(init=False)
    inside: tuple[bool, ...] = field(init=False)
    deferred: tuple[bool, ...] = field(init=False)
    occupied: tuple[bool, ...] = field(init=False)

    def __post_init__(self) -> None:
        n = len(self.states)
        if not len(self.rank) == len(self.clearing_conflicts) == n or len(
            self.zone_wait_s
        ) not in (0, n):
            raise ValueError(
                "states, rank, clearing_conflicts (and zone_wait_s if given) must have one entry "
                "per slot"
            )
        unknown = sorted({s for s in self.states if s not in JUNCTION_STATES})
        if unknown:
            raise ValueError(f"unknown junction state(s) {unknown}: expected {JUNCTION_STATES}")
        set_ = object.__setattr__
        set_(self, "granted", tuple(s == GRANTED for s in self.states))
        set_(self, "inside", tuple(s in (INSIDE, DEFERRED) for s in self.states))
        set_(self, "deferred", tuple(s == DEFERRED for s in self.states))
        set_(self, "occupied", tuple(s != EMPTY for s in self.states))


def slot_states(
    occupied: Sequence[bool], junction: JunctionView, deferred: Iterable[int] = ()
) -> tuple[str, ...]:
    """Each slot's ``state`` from the road side's decisions; ``ValueError`` if they contradict
    themselves (an empty slot granted or inside, a vehicle both granted and inside, a deferred
    slot not inside)."""
    waiting = set(deferred)
    states = []
    for slot, here in enumerate(occupied):
        granted, inside = bool(junction.granted[slot]), bool(junction.inside[slot])
        if not here:
            if granted or inside or slot in waiting:
                raise ValueError(f"slot {slot} is empty but granted, inside or deferred")
            states.append(EMPTY)
        elif granted and inside:
            raise ValueError(f"slot {slot} is both granted and inside the junction")
        elif slot in waiting:
            if not inside:
                raise ValueError(f"slot {slot} is deferred (SUMO drives it) but not inside")
            states.append(DEFERRED)
        else:
            states.append(INSIDE if inside else GRANTED if granted else HELD)
    return tuple(states)


def junction_values(
    occupied: Sequence[bool], junction: JunctionView, deferred: Iterable[int] = ()
) -> list[tuple[str, str]]:
    """The ``(key, value)`` pairs of the junction status: per slot ``state_<i>``, ``rank_<i>``
    and ``clearing_conflicts_<i>`` (see :func:`slot_states` for the errors)."""
    n = len(occupied)
    if not len(junction.granted) == len(junction.inside) == len(junction.rank) == len(
        junction.clearing_conflicts
    ) == n:
        raise ValueError(f"the junction state must have one entry per slot ({n})")
    states = slot_states(occupied, junction, deferred)
    waits = junction.zone_wait_s
    if len(waits) not in (0, n):
        raise ValueError(f"zone_wait_s must be empty or have one entry per slot ({n})")
    values: list[tuple[str, str]] = []
    for slot in range(n):
        values += [
            (f"state_{slot}", states[slot]),
            (f"rank_{slot}", str(int(junction.rank[slot]))),
            (f"clearing_conflicts_{slot}", str(int(junction.clearing_conflicts[slot]))),
        ]
        if waits:
            values.append((f"zone_wait_{slot}", repr(float(waits[slot]))))
    return values


def decode_junction_values(
    values: Mapping[str, str] | Iterable[Any], stamp_ns: int = 0, n_slots: int = N_SLOTS
) -> JunctionReport:
    """A :class:`JunctionReport` from the status's values: a mapping, ``(key, value)`` pairs or
    ``KeyValue`` messages (anything with ``key`` and ``value``); ``ValueError`` naming a missing
    or malformed field."""
    table: dict[str, str] = {}
    if isinstance(values, Mapping):
        table.update(values)
    else:
        item: Any
        for item in values:
            key, value = (item.key, item.value) if hasattr(item, "key") else item
            table[key] = value
    try:
        states = tuple(table[f"state_{i}"] for i in range(n_slots))
        rank = tuple(int(table[f"rank_{i}"]) for i in range(n_slots))
        clearing = tuple(int(table[f"clearing_conflicts_{i}"]) for i in range(n_slots))
        waits: tuple[float, ...] = ()
        if "zone_wait_0" in table:
            waits = tuple(float(table[f"zone_wait_{i}"]) for i in range(n_slots))
    except KeyError as exc:
        raise ValueError(f"junction status lacks field {exc}") from None
    return JunctionReport(stamp_ns, states, rank, clearing, waits)


def decode_junction(msg: Any, n_slots: int = N_SLOTS) -> JunctionReport:
    """A ``/intersection/junction`` message (rclpy or ``rosbags``) -> :class:`JunctionReport`."""
    entries = [s for s in msg.status if s.name == JUNCTION_STATUS_NAME]
    if len(entries) != 1:
        raise ValueError(f"expected one {JUNCTION_STATUS_NAME!r} status, got {len(entries)}")
    return decode_junction_values(entries[0].values, from_time(msg.header.stamp), n_slots)
