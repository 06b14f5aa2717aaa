"""The junction's map as a CAV carries it: each slot's path and the conflict zones.

Why: without a road side, a CAV that is to reason about a conflict must know where a peer is
*along the peer's route* and where the stretch they share begins and ends, from what it hears:
the peer's odometry (front-bumper position, speed). The map turns a position into the arc
coordinate ``u`` of :mod:`cav_core.zones` (0 at the stop line, negative on the incoming lane,
``internal_length_m`` where the exit lane starts) and holds the :class:`~cav_core.zones.ZoneTable`
of the junction (every CAV can carry it: it is a function of the map alone).

A slot's *path* is the centre line its front follows through the junction, from one vehicle
length before the stop line to one vehicle length into the exit lane (as
:mod:`sim_bridge.conflicts` reads it from the network); the incoming and exit lanes are straight,
so a position before or after the path projects onto the straight extension of its first or last
segment. SUMO places a vehicle's front on its lane's shape, and every lane's shape is as long as
the lane within 1 cm (checked when the network is read), so the projection gives SUMO's own arc
coordinate within about a centimetre (``tests/test_junction_map.py`` checks it on real episodes).

Pure Python: no ROS, SUMO or torch.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from cav_core.zone_table import Zone, ZoneTable

Point = tuple[float, float]


@dataclass(frozen=True)
class SlotPath:
    """One slot's path: polyline points and the arc coordinate of each."""

    points: tuple[Point, ...]
    arcs: tuple[float, ...]
    """``u`` of each point; strictly increasing, the first ``-vehicle_length_m``."""
    internal_length_m: float
    """Where the exit lane starts (``u``)."""

    def __post_init__(self) -> None:
        if len(self.points) < 2 or len(self.points) != len(self.arcs):
            raise ValueError("a path needs at least two points, each with its arc coordinate")
        if any(b <= a for a, b in itertools.pairwise(self.arcs)):
            raise ValueError("a path's arc coordinates must increase strictly")

    def arc_of(self, x: float, y: float) -> float:
        """``u`` of the point of the path (extended straight at both ends) nearest ``(x, y)``."""
        best_distance, best_u = math.inf, 0.0
        last = len(self.points) - 2
        for k in range(last + 1):
            (ax, ay), (bx, by) = self.points[k], self.points[k + 1]
            dx, dy = bx - ax, by - ay
            length_sq = dx * dx + dy * dy
            t = ((x - ax) * dx + (y - ay) * dy) / length_sq
            if k > 0:
                t = max(t, 0.0)
            if k < last:
                t = min(t, 1.0)
            px, py = ax + t * dx, ay + t * dy
            distance = (x - px) ** 2 + (y - py) ** 2
            if distance < best_distance:
                best_distance = distance
                best_u = self.arcs[k] + t * (self.arcs[k + 1] - self.arcs[k])
        return best_u


@dataclass(frozen=True)
class JunctionMap:
    """Every slot's path and the junction's zone table, the map a V2V CAV carries."""

    paths: tuple[SlotPath, ...]
    table: ZoneTable

    def __post_init__(self) -> None:
        if len(self.paths) != len(self.table.zones):
            raise ValueError(f"{len(self.paths)} paths for a zone table of "
                             f"{len(self.table.zones)} slots")

    @property
    def n_slots(self) -> int:
        return len(self.paths)

    def arc_of(self, slot: int, x: float, y: float) -> float:
        """The arc coordinate of a vehicle of ``slot`` whose front is at ``(x, y)``."""
        return self.paths[slot].arc_of(x, y)

    def zone(self, slot: int, other: int) -> Zone | None:
        """``Z_slot,other`` in ``slot``'s arc coordinate (``None``: no conflict)."""
        return self.table.zones[slot][other]

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON form (what a spec carries)."""
        return {
            "vehicle_length_m": self.table.vehicle_length_m,
            "paths": [{"points": [list(p) for p in path.points], "arcs": list(path.arcs),
                       "internal_length_m": path.internal_length_m} for path in self.paths],
            "zones": [[list(z) if z is not None else None for z in row]
                      for row in self.table.zones],
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> JunctionMap:
        """The map of :meth:`as_dict`'s form; ``ValueError`` naming what is missing or wrong."""
        try:
            paths = tuple(
                SlotPath(tuple((float(p[0]), float(p[1])) for p in path["points"]),
                         tuple(float(u) for u in path["arcs"]), float(path["internal_length_m"]))
                for path in data["paths"])
            zones = tuple(tuple((float(z[0]), float(z[1])) if z is not None else None
                                for z in row) for row in data["zones"])
            return cls(paths, ZoneTable(zones, float(data["vehicle_length_m"])))
        except (KeyError, TypeError, IndexError) as exc:
            raise ValueError(f"junction map: malformed ({exc!r})") from None


def path_from_points(points: Sequence[Point], start_u: float,
                     internal_length_m: float) -> SlotPath:
    """A :class:`SlotPath` of ``points`` whose first lies at ``u = start_u``, the arc
    coordinates measured along the polyline (repeated points dropped)."""
    kept: list[Point] = [points[0]]
    for p in points[1:]:
        if math.hypot(p[0] - kept[-1][0], p[1] - kept[-1][1]) > 1e-9:
            kept.append(p)
    arcs = [start_u]
    for a, b in itertools.pairwise(kept):
        arcs.append(arcs[-1] + math.hypot(b[0] - a[0], b[1] - a[1]))
    return SlotPath(tuple(kept), tuple(arcs), internal_length_m)
