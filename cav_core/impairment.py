"""A seeded fault injector for a vehicle's link: late and lost messages (pure, no ROS).

A real CAV talks to the road side over a radio that delays messages and loses some. The CAV
node puts an :class:`ImpairedLink` between the rclpy layer and its logic, one per direction
(inbound: the slot's odometry, range and junction state before the node sees them; outbound:
its command before it is published). Each message independently

- is lost with probability ``loss`` (what no DDS retransmission recovers: the message never
  reaches the node's logic, or never leaves it);
- otherwise is delayed by a one-way delay drawn from an exponential distribution of mean
  ``delay_ms`` (queueing delay: most messages arrive well before the mean, one in twenty after
  three times it), and delivered in order: a message is never delivered before one offered
  ahead of it on the same link (DDS keeps a writer's order), so a long delay holds up the
  messages behind it.

Below DDS, where a reliable topic's retransmissions can repair a loss, the same link model runs
on Ethernet frames between two hosts (:mod:`stack.wire`, ``--split-hosts --wire``; this kernel
has no ``netem``, so that relay is a user-space process).

The draws come from a NumPy generator seeded with ``(seed, slot, direction)``: the same run
with the same seed loses and delays the same messages. Off (``delay_ms == loss == 0``) by
default.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Generic, TypeVar

import numpy as np

T = TypeVar("T")
INBOUND, OUTBOUND = 0, 1
"""Directions of a node's link: what reaches the node, what it sends."""


@dataclass(frozen=True)
class Impairment:
    """Mean one-way delay (ms) and the share of messages lost, with the draws' seed."""

    delay_ms: float = 0.0
    loss: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.delay_ms) and self.delay_ms >= 0.0):
            raise ValueError(f"delay {self.delay_ms!r} ms must be a finite number >= 0")
        if not (math.isfinite(self.loss) and 0.0 <= self.loss < 1.0):
            raise ValueError(f"loss {self.loss!r} must be a share in [0, 1)")

    @property
    def active(self) -> bool:
        return self.delay_ms > 0.0 or self.loss > 0.0

    @classmethod
    def parse(cls, text: str, seed: int = 0) -> Impairment:
        """``DELAY_MS:LOSS`` (``"20:0.2"``: 20 ms mean one-way delay, 20 % lost);
        ``ValueError`` naming the text otherwise."""
        delay, sep, loss = text.partition(":")
        try:
            if not sep:
                raise ValueError("no ':'")
            return cls(float(delay), float(loss), seed)
        except ValueError as exc:
            raise ValueError(
                f"impairment {text!r} must be DELAY_MS:LOSS, e.g. 20:0.2 ({exc})"
            ) from None

    def as_dict(self) -> dict[str, float | int | str]:
        return {"delay_ms": self.delay_ms, "loss": self.loss, "seed": self.seed,
                "delay_distribution": "exponential", "order": "fifo per link"}


class ImpairedLink(Generic[T]):
    """One direction of one node's link: :meth:`offer` messages, take them back from
    :meth:`due` when their time has come (times in seconds, any monotonic clock)."""

    def __init__(self, impairment: Impairment, slot: int, direction: int) -> None:
        self.impairment = impairment
        self.rng = np.random.default_rng([impairment.seed, slot, direction])
        self.queue: deque[tuple[float, T]] = deque()
        self.offered = 0
        self.lost = 0
        self._last_due = -math.inf

    def offer(self, item: T, now_s: float) -> bool:
        """Queue ``item`` for delivery, or lose it (returns False)."""
        self.offered += 1
        if self.impairment.loss > 0.0 and self.rng.random() < self.impairment.loss:
            self.lost += 1
            return False
        delay_s = (self.rng.exponential(self.impairment.delay_ms) / 1000.0
                   if self.impairment.delay_ms > 0.0 else 0.0)
        self._last_due = max(now_s + delay_s, self._last_due)
        self.queue.append((self._last_due, item))
        return True

    def due(self, now_s: float) -> list[T]:
        """The queued messages whose delivery time has come, in order."""
        out = []
        while self.queue and self.queue[0][0] <= now_s:
            out.append(self.queue.popleft()[1])
        return out

    def next_due_s(self) -> float | None:
        """When the next queued message is due (``None``: nothing queued)."""
        return self.queue[0][0] if self.queue else None

    def counts(self) -> dict[str, int]:
        return {"offered": self.offered, "lost": self.lost, "queued": len(self.queue)}
