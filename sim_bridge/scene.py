"""What the bridge shows a viewer: the road from SUMO's network, every vehicle from the simulation.

Fills the plain records of :mod:`msgs_schema.scene` (the bridge encodes them into markers):
:func:`road_geometry` once per run from the generated ``.net.xml`` (frame ``junction``: the
network's own coordinates, centred on the junction), :func:`vehicle_boxes` every state. A slot
vehicle's box stands on exactly the reading its odometry publishes (the environment's own), so a
viewer's boxes and the contract's odometry agree to the bit; the other vehicles' poses are read
from SUMO.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Sequence
from pathlib import Path

from cav_core.observe import sumo_angle_quaternion
from msgs_schema.junction import slot_states
from msgs_schema.scene import Lane, RoadGeometry, VehicleBox, box_from_front, role_of
from msgs_schema.topics import run_vehicle_id
from sim_bridge.conflicts import JUNCTION_ID
from sim_bridge.env import IntersectionEnv


def road_geometry(net_path: Path | str, junction_id: str = JUNCTION_ID) -> RoadGeometry:
    """Lanes (centre lines and widths, internal lanes left out: the junction box covers them), a
    stop line across the end of every lane that enters ``junction_id``, and the box's outline."""
    import sumolib

    net = sumolib.net.readNet(str(net_path))
    lanes, stop_lines = [], []
    for edge in sorted(net.getEdges(), key=lambda e: e.getID()):
        for lane in edge.getLanes():
            shape = [(float(x), float(y)) for x, y in lane.getShape()]
            width = float(lane.getWidth())
            lanes.append(Lane(lane.getID(), tuple(shape), width))
            if edge.getToNode().getID() == junction_id and len(shape) >= 2:
                (x0, y0), (x1, y1) = shape[-2], shape[-1]
                norm = math.hypot(x1 - x0, y1 - y0)
                nx, ny = -(y1 - y0) / norm * width / 2, (x1 - x0) / norm * width / 2
                stop_lines.append(((x1 + nx, y1 + ny), (x1 - nx, y1 - ny)))
    outline = tuple((float(x), float(y)) for x, y in net.getNode(junction_id).getShape())
    if len(outline) > 1 and outline[0] == outline[-1]:
        outline = outline[:-1]
    return RoadGeometry(tuple(lanes), tuple(stop_lines), outline)


def slot_roles(env: IntersectionEnv, fallback_slots: Collection[int]) -> list[str]:
    """The role of each slot's vehicle now (:func:`msgs_schema.scene.role_of`)."""
    occupied = [vid is not None for vid in env.holders]
    states: Sequence[str | None] = [None] * len(occupied)
    if env.junction is not None:
        states = slot_states(occupied, env.junction, env.deferred_slots())
    return [role_of(slot, states[slot], slot in fallback_slots) for slot in range(len(occupied))]


def vehicle_boxes(
    env: IntersectionEnv, episode: int, fallback_slots: Collection[int] = ()
) -> list[VehicleBox]:
    """Every vehicle on the road after the last step, slot vehicles first (in slot order), with
    run-unique ids (:func:`msgs_schema.topics.run_vehicle_id`); ``fallback_slots``: the slots the
    safe fallback drove in the transition into this state."""
    sim = env.sumo
    boxes = []
    roles = slot_roles(env, fallback_slots)
    holders = set()
    for slot, vid in enumerate(env.holders):
        reading = env.readings[slot]
        if vid is None or reading is None:
            continue
        holders.add(vid)
        length, width = sim.footprint(vid)
        boxes.append(box_from_front(
            run_vehicle_id(vid, episode), slot, roles[slot], (reading.x_m, reading.y_m),
            reading.qz, reading.qw, length, width, reading.speed_mps,
        ))
    for vid in env.vehicle_ids:
        if vid in holders:
            continue
        pose = sim.pose(vid)
        qz, qw = sumo_angle_quaternion(pose["angle"])
        length, width = sim.footprint(vid)
        boxes.append(box_from_front(
            run_vehicle_id(vid, episode), -1, role_of(-1, None, False), (pose["x"], pose["y"]),
            qz, qw, length, width, pose["speed"],
        ))
    return boxes
