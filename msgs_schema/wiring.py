"""A CAV node's own side of the start-up matching, as it reports it to the bridge (no ROS import).

DDS matches a writer and a reader on each side independently: the bridge seeing a node's command
publisher (its reader has matched) does not mean that publisher has matched the bridge's reader,
and a volatile writer sends nothing to a reader it has not matched, so a node's first command can
vanish although the bridge counted the node in (eProsima/Fast-DDS#2641 describes the same gap).
The bridge alone sees only its half. So each CAV node reports its half on the latched
:data:`~msgs_schema.topics.CAV_WIRING_TOPIC`: how many readers its command publisher has matched
and whether every one of its input subscriptions has matched a publisher. The bridge takes its
first step only once its own endpoints and every node's report agree.

A report is JSON in a ``std_msgs/String``; the run id keeps a stray node of another run out.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass
from typing import Protocol

from msgs_schema.topics import N_SLOTS


class _Publisher(Protocol):
    def get_subscription_count(self) -> int: ...


class _Subscription(Protocol):
    def get_publisher_count(self) -> int: ...


@dataclass(frozen=True)
class NodeWiring:
    """One slot's endpoints as its CAV node sees them."""

    run_id: str
    slot: int
    command_readers: int
    """Readers the slot's command publisher has matched (the bridge, the recorder, viewers); 0
    while the node is not active (its lifecycle publisher sends nothing then)."""
    inputs_matched: bool
    """Every subscription the slot's observation needs has matched a publisher."""

    @classmethod
    def observe(
        cls, run_id: str, slot: int, commands: _Publisher | None, inputs: Iterable[_Subscription]
    ) -> NodeWiring:
        """Read one slot's side off its endpoints (rclpy's, or anything with their counting
        methods): ``commands`` is its command publisher, ``None`` while it sends nothing (not
        active); ``inputs`` the subscriptions its observation needs (none: not matched)."""
        counts = [sub.get_publisher_count() for sub in inputs]
        readers = commands.get_subscription_count() if commands is not None else 0
        return cls(run_id, slot, readers, bool(counts) and min(counts) > 0)

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> NodeWiring:
        """Parse a report; ``ValueError`` saying what is wrong with it."""
        try:
            values = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"wiring report is not JSON: {exc}") from None
        if not isinstance(values, dict) or set(values) != {
            "run_id", "slot", "command_readers", "inputs_matched"
        }:
            raise ValueError(
                "wiring report needs exactly run_id, slot, command_readers, inputs_matched; got "
                f"{sorted(values) if isinstance(values, dict) else type(values).__name__}"
            )
        run_id, slot = values["run_id"], values["slot"]
        readers, matched = values["command_readers"], values["inputs_matched"]
        if not isinstance(run_id, str):
            raise ValueError(f"wiring report: run_id {run_id!r} is not a string")
        if type(slot) is not int or not 0 <= slot < N_SLOTS:
            raise ValueError(f"wiring report: slot {slot!r} is not an int in [0, {N_SLOTS})")
        if type(readers) is not int or readers < 0:
            raise ValueError(f"wiring report: command_readers {readers!r} is not an int >= 0")
        if type(matched) is not bool:
            raise ValueError(f"wiring report: inputs_matched {matched!r} is not a bool")
        return cls(run_id, slot, readers, matched)


def unwired_slots(
    reports: Mapping[int, NodeWiring], n_nodes: int, command_readers_wanted: int
) -> list[int]:
    """The slots among ``0..n_nodes-1`` whose node has not yet reported its side complete: its
    inputs all matched and at least ``command_readers_wanted`` readers of its commands (the
    bridge, plus the recorder when one records)."""
    return [
        slot for slot in range(n_nodes)
        if (report := reports.get(slot)) is None
        or not report.inputs_matched
        or report.command_readers < command_readers_wanted
    ]
