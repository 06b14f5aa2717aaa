"""The junction's conflict-zone table (pure data), apart from the zone rule that reads it.

Why its own module: the junction map a V2V CAV carries in its spec (:mod:`cav_core.junction_map`)
holds the table, and the spec must not depend on the rule (:mod:`cav_core.zones`, which depends
on the masks, which name the spec). :mod:`cav_core.zones` imports the table from here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

Zone = tuple[float, float]


@dataclass(frozen=True)
class ZoneTable:
    """The junction's conflict zones, per slot in its own arc coordinate (pure data).

    ``zones[i][j]``: ``(start_m, end_m)`` of the stretch of slot ``i``'s centre line where a
    vehicle of slot ``j`` can touch it (``None``: the movements do not conflict)."""

    zones: tuple[tuple[Zone | None, ...], ...]
    vehicle_length_m: float
    hold_point_m: tuple[float, ...] = field(init=False)
    """Per slot: the earliest zone start, or 0 (the stop line) if that is earlier."""
    last_zone_end_m: tuple[float, ...] = field(init=False)
    """Per slot: the latest zone end (``-inf``: no zones); cleared for good once ``u - L`` is
    beyond it."""

    def __post_init__(self) -> None:
        n = len(self.zones)
        if any(len(row) != n for row in self.zones):
            raise ValueError("zones must be a square table, one row and column per slot")
        if not self.vehicle_length_m > 0:
            raise ValueError(f"vehicle_length_m={self.vehicle_length_m} must be > 0")
        for i in range(n):
            for j in range(n):
                zone, back = self.zones[i][j], self.zones[j][i]
                if (zone is None) != (back is None) or (i == j and zone is not None):
                    raise ValueError(
                        f"zones[{i}][{j}] and zones[{j}][{i}] must both be set or both None, "
                        "and a slot never conflicts with itself"
                    )
                if zone is not None and not zone[0] <= zone[1]:
                    raise ValueError(f"zones[{i}][{j}]={zone}: start after end")
        starts = [[z[0] for z in row if z is not None] for row in self.zones]
        ends = [[z[1] for z in row if z is not None] for row in self.zones]
        object.__setattr__(self, "hold_point_m", tuple(min([0.0, *s]) for s in starts))
        object.__setattr__(
            self, "last_zone_end_m", tuple(max(e) if e else -math.inf for e in ends)
        )

    @classmethod
    def without_conflicts(cls, n_slots: int, vehicle_length_m: float) -> ZoneTable:
        """A junction where no movements conflict (the ``overpass`` limit)."""
        return cls(tuple((None,) * n_slots for _ in range(n_slots)), vehicle_length_m)

    @property
    def n_slots(self) -> int:
        return len(self.zones)
