"""Collecting the CAV nodes' commands for one step: validation, lateness and fallback bookkeeping.

Plain Python (no ROS calls) so the rules are tested without spinning. For each published state
the bridge calls :meth:`CommandCollector.begin`, feeds every received message to :meth:`offer`
and, when :meth:`complete` or the deadline passes, takes the step's actions from :meth:`finish`.

Rules: the first well-formed command for the current state decides a slot; a malformed one
(NaN, infinite, not one of the 7 levels, other components set, wrong vehicle, a stamp of a state
not yet published, or an action the slot's mask does not allow) decides it too, as *invalid*:
that slot runs on the fallback this step.
A stale command (answering an older state, e.g. one that arrived after its deadline) is counted
as invalid and otherwise ignored; commands answering a terminal state (which expects none) are
ignored without counting. An occupied slot still undecided at the deadline is *late* and
runs on the fallback. Commands for empty slots are ignored. Nothing invalid ever reaches SUMO.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from msgs_schema.actions import NOOP_ACTION
from msgs_schema.records import CommandError, decode_command, from_time
from msgs_schema.topics import N_SLOTS

if TYPE_CHECKING:
    import numpy as np


@dataclass
class StepCommands:
    """Outcome of one step's collection."""

    actions: list[int]
    """Action per slot (the no-op placeholder for empty and fallback slots)."""
    fallback_slots: list[int]
    late_slots: list[int]
    invalid_slots: list[int]


@dataclass
class CommandCollector:
    n_slots: int = N_SLOTS
    late_commands: int = 0
    invalid_commands: int = 0
    fallback_steps: int = 0
    """Slot-steps driven by the fallback, over the run."""
    rejections: Counter[str] = field(default_factory=Counter)
    """Invalid commands by reason (``stale``, ``level``, ``vehicle``...)."""
    _stamp_ns: int = -1
    _holders: tuple[str | None, ...] = ()
    _masks: tuple[Any, ...] = ()
    _quiet_stamps: set[int] = field(default_factory=set)
    _actions: dict[int, int] = field(default_factory=dict)
    _invalid: set[int] = field(default_factory=set)

    def begin(
        self,
        stamp_ns: int,
        holders: tuple[str | None, ...],
        masks: Sequence[Sequence[int] | np.ndarray],
        expect_commands: bool = True,
    ) -> None:
        """Start collecting for the state ``stamp_ns`` whose slots hold ``holders`` (vehicle ids
        as the commands name them) and allow the actions of ``masks`` (one 7-entry mask per
        slot). A terminal state expects no commands: ``expect_commands=False``."""
        if len(holders) != self.n_slots or len(masks) != self.n_slots:
            raise ValueError(f"expected {self.n_slots} holders and masks")
        if not expect_commands:
            self._quiet_stamps.add(stamp_ns)
        self._stamp_ns = stamp_ns
        self._holders = holders
        self._masks = tuple(masks)
        self._actions = {}
        self._invalid = set()

    def offer(self, slot: int, msg: Any) -> str | None:
        """Take one received command; returns the rejection reason, or ``None`` if accepted or
        ignored."""
        if not 0 <= slot < self.n_slots or self._holders[slot] is None:
            return None
        if from_time(msg.header.stamp) in self._quiet_stamps:
            return None
        if slot in self._actions or slot in self._invalid:
            return None  # already decided for this state
        try:
            action = decode_command(msg, self._stamp_ns, self._holders[slot])
            if not self._masks[slot][action]:
                raise CommandError("unavailable", f"action {action} is masked for slot {slot}")
        except CommandError as exc:
            self.invalid_commands += 1
            self.rejections[exc.reason] += 1
            if exc.reason != "stale":
                self._invalid.add(slot)
            return exc.reason
        self._actions[slot] = action
        return None

    def complete(self) -> bool:
        """Every occupied slot is decided."""
        return all(
            vid is None or slot in self._actions or slot in self._invalid
            for slot, vid in enumerate(self._holders)
        )

    def finish(self) -> StepCommands:
        actions = [NOOP_ACTION] * self.n_slots
        fallback, late = [], []
        for slot, vid in enumerate(self._holders):
            if vid is None:
                continue
            if slot in self._actions:
                actions[slot] = self._actions[slot]
                continue
            fallback.append(slot)
            if slot not in self._invalid:
                late.append(slot)
        self.late_commands += len(late)
        self.fallback_steps += len(fallback)
        return StepCommands(actions, fallback, late, sorted(self._invalid))
