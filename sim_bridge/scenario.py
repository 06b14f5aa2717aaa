"""Generate the intersection's SUMO files with SUMO's own tools, reproducibly and cached.

``netconvert`` builds the network from plain node/edge/connection XML and ``duarouter`` routes the
flows (``--keep-flows``, so arrivals stay random and are drawn by SUMO from each episode's seed).
A ``.sumocfg`` beside them holds every simulation option the environment relies on, so that
``sumo-gui -c <folder>/intersection.sumocfg`` shows exactly the scenario the agents see.

Files of one :class:`ScenarioConfig` live in one folder named by the config's digest; generation
writes to a temporary folder and renames it into place, so parallel processes never see half a
scenario.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, cast

from cav_core.layout import ARM_DIRECTIONS, ARMS, DEFAULT_DENSITY_VEH_H_LANE, LANES_PER_ARM, SLOTS
from sim_bridge.config import JUNCTION_TYPES, SUMO_NODE_TYPES, ScenarioConfig

SUMOCFG_NAME = "intersection.sumocfg"
NET_NAME = "intersection.net.xml"
ROUTES_NAME = "intersection.rou.xml"
VTYPES_NAME = "intersection.vtypes.xml"
GENERATOR_VERSION = 3
"""Bumped whenever the generated files change, so stale cached scenarios are never reused."""
HDV_TYPE = "hdv"
CAV_TYPE = "cav"
INITIAL_VEHICLE_PREFIX = "init_"
"""Id prefix of the vehicles placed on every lane at time 0 (``initial_vehicles_per_lane``)."""
"""Type a vehicle takes when it first holds an agent slot: the same physical parameters as
``hdv`` but red (as in the paper's figure), so SUMO's outputs and sumo-gui tell CAVs apart."""


def sumo_home() -> Path:
    """SUMO_HOME of the ``eclipse-sumo`` package, else of the ``SUMO_HOME`` variable.

    The package comes first because importing ``libsumo`` points ``SUMO_HOME`` at its data-only
    ``sumo_data`` package, which has no binaries.
    """
    try:
        import sumo  # the eclipse-sumo wheel
    except ImportError:
        if os.environ.get("SUMO_HOME"):
            return Path(os.environ["SUMO_HOME"])
        raise RuntimeError("SUMO not found: install eclipse-sumo or set SUMO_HOME") from None
    return Path(sumo.SUMO_HOME)


def sumo_binary(name: str) -> Path:
    """Path of a SUMO tool (``netconvert``, ``duarouter``, ``sumo``, ``sumo-gui``)."""
    path = sumo_home() / "bin" / name
    if not path.exists():
        raise RuntimeError(f"SUMO tool {name} not found at {path}")
    return path


@dataclass(frozen=True)
class ScenarioFiles:
    """Paths of one generated scenario."""

    folder: Path
    sumocfg: Path
    net: Path
    routes: Path
    vtypes: Path
    in_lane_length_m: float
    """Measured length of the incoming lanes (from the arm's end to the junction)."""
    junction_entry_m: float
    """Distance from the centre, along an arm's axis, at which the incoming lanes end."""


def default_cache_dir() -> Path:
    """Where scenarios are generated unless told otherwise: ``$CAV_SCENARIO_CACHE`` or
    ``~/.cache/cav-intersection/scenarios``."""
    env = os.environ.get("CAV_SCENARIO_CACHE")
    if env:
        return Path(env)
    return Path.home() / ".cache" / "cav-intersection" / "scenarios"


def _run(tool: str, args: list[str], cwd: Path) -> None:
    env = dict(os.environ, SUMO_HOME=str(sumo_home()))
    proc = subprocess.run(
        [str(sumo_binary(tool)), *args], cwd=cwd, env=env, capture_output=True, text=True
    )
    if proc.returncode != 0:
        raise RuntimeError(f"{tool} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")


def _write_xml(root: ET.Element, path: Path) -> None:
    ET.indent(root)
    ET.ElementTree(root).write(path, encoding="UTF-8", xml_declaration=True)


def _plain_network(cfg: ScenarioConfig, folder: Path, arm_node_distance: float) -> None:
    nodes = ET.Element("nodes")
    node_type = SUMO_NODE_TYPES.get(cfg.junction_type, cfg.junction_type)
    centre = ET.SubElement(nodes, "node", id="C", x="0", y="0", type=node_type)
    if cfg.junction_type == "traffic_light":
        # SUMO's actuated programme: netconvert's default phases, each green lasting between
        # minDur and maxDur while the induction loops SUMO places itself see vehicles coming
        # (without tlType, the programme would be fixed-time).
        centre.set("tlType", "actuated")
    for arm in ARMS:
        dx, dy = ARM_DIRECTIONS[arm]
        ET.SubElement(
            nodes,
            "node",
            id=arm.upper(),
            x=f"{dx * arm_node_distance:.3f}",
            y=f"{dy * arm_node_distance:.3f}",
            type="dead_end",
        )
    _write_xml(nodes, folder / "intersection.nod.xml")

    edges = ET.Element("edges")
    # The major road of a priority junction is east-west.
    priority = {"n": 1, "s": 1, "w": 2, "e": 2}
    for arm in ARMS:
        common: dict[str, Any] = {
            "numLanes": str(LANES_PER_ARM),
            "speed": f"{cfg.speed_limit_mps}",
            "width": f"{cfg.lane_width_m}",
            "priority": str(priority[arm]),
        }
        ET.SubElement(
            edges,
            "edge",
            id=f"{arm}_in",
            to="C",
            **cast("dict[str, Any]", {"from": arm.upper()}),
            **common,
        )
        ET.SubElement(
            edges,
            "edge",
            id=f"{arm}_out",
            to=arm.upper(),
            **cast("dict[str, Any]", {"from": "C"}),
            **common,
        )
    _write_xml(edges, folder / "intersection.edg.xml")

    connections = ET.Element("connections")
    for slot in SLOTS:
        ET.SubElement(
            connections,
            "connection",
            to=slot.out_edge,
            fromLane=str(slot.lane_index),
            toLane=str(slot.lane_index),
            **cast("dict[str, Any]", {"from": slot.in_edge}),
        )
    _write_xml(connections, folder / "intersection.con.xml")


def _netconvert(folder: Path) -> None:
    _run(
        "netconvert",
        [
            "--node-files", "intersection.nod.xml",
            "--edge-files", "intersection.edg.xml",
            "--connection-files", "intersection.con.xml",
            "--output-file", NET_NAME,
            "--no-turnarounds", "true",
            "--offset.disable-normalization", "true",
            "--junctions.corner-detail", "5",
        ],
        folder,
    )


def _in_lane_length(net: Path) -> float:
    root = ET.parse(net).getroot()
    lengths = [
        float(cast(str, lane.get("length")))
        for edge in root.iter("edge")
        if edge.get("id", "").endswith("_in")
        for lane in edge.iter("lane")
    ]
    return min(lengths)


def _junction_entry(net: Path) -> float:
    """Axial distance from the centre of the incoming lanes' ends (the same for every arm)."""
    root = ET.parse(net).getroot()
    ends = []
    for edge in root.iter("edge"):
        if edge.get("id", "").endswith("_in"):
            for lane in edge.iter("lane"):
                x, y = (float(v) for v in cast(str, lane.get("shape")).split()[-1].split(","))
                ends.append(max(abs(x), abs(y)))
    if max(ends) - min(ends) > 1e-6:
        raise RuntimeError(f"incoming lanes end at different distances: {sorted(set(ends))}")
    return ends[0]


def _demand(cfg: ScenarioConfig, folder: Path) -> None:
    routes = ET.Element("routes")
    vtype: dict[str, Any] = dict(
        carFollowModel="IDM",
        length=f"{cfg.vehicle_length_m}",
        minGap=f"{cfg.idm_min_gap_m}",
        tau=f"{cfg.idm_time_gap_s}",
        delta=f"{cfg.idm_delta}",
        accel=f"{cfg.idm_accel_mps2}",
        decel=f"{cfg.idm_decel_mps2}",
        maxSpeed=f"{cfg.idm_desired_speed_mps}",
        speedFactor="1",
        speedDev="0",
    )
    # The types live in their own additional file: duarouter would drop ``cav``, which no route
    # uses until the environment assigns it.
    types = ET.Element("additional")
    ET.SubElement(types, "vType", id=HDV_TYPE, color="255,200,0", **vtype)
    ET.SubElement(types, "vType", id=CAV_TYPE, color="220,30,30", **vtype)
    _write_xml(types, folder / VTYPES_NAME)
    for slot in SLOTS:
        for k in range(cfg.initial_vehicles_per_lane):
            ET.SubElement(
                routes,
                "trip",
                id=f"{INITIAL_VEHICLE_PREFIX}{slot.index}_{k}",
                type=HDV_TYPE,
                depart="0",
                departLane=str(slot.lane_index),
                departPos="random",
                departSpeed="0",
                to=slot.out_edge,
                **cast("dict[str, Any]", {"from": slot.in_edge}),
            )
    if cfg.density_veh_h_lane > 0:
        rate = cfg.density_veh_h_lane / 3600.0
        for slot in SLOTS:
            ET.SubElement(
                routes,
                "flow",
                id=f"flow_{slot.index}",
                type=HDV_TYPE,
                begin="0",
                end=f"{cfg.demand_duration_s}",
                period=f"exp({rate:.8f})",
                departLane=str(slot.lane_index),
                departPos="base",
                departSpeed="random",
                to=slot.out_edge,
                **cast("dict[str, Any]", {"from": slot.in_edge}),
            )
    _write_xml(routes, folder / "intersection.trips.xml")
    if len(routes) == 0:  # no demand at all: duarouter refuses an empty input
        _write_xml(ET.Element("routes"), folder / ROUTES_NAME)
        return
    _run(
        "duarouter",
        [
            "--net-file", NET_NAME,
            "--additional-files", VTYPES_NAME,
            "--route-files", "intersection.trips.xml",
            "--output-file", ROUTES_NAME,
            "--keep-flows", "true",
            "--no-step-log", "true",
            "--write-license", "false",
        ],
        folder,
    )
    routes_path = folder / ROUTES_NAME
    tree = ET.parse(routes_path)
    for vtype_element in tree.getroot().findall("vType"):
        tree.getroot().remove(vtype_element)
    tree.write(routes_path, encoding="UTF-8", xml_declaration=True)
    (folder / "intersection.rou.alt.xml").unlink(missing_ok=True)


def sumo_options(step_length_s: float, junction_type: str = "priority") -> dict[str, str]:
    """Simulation options the environment's correctness rests on (written into the .sumocfg,
    which is all :class:`sim_bridge.sumo_sim.SumoSimulation` starts SUMO from).

    - ballistic update: position advances by ``v*dt + a*dt^2/2``, the paper's kinematics;
    - junction collision checks on, detection at physical contact only (``mingap-factor 0``), and
      collided vehicles removed from the road (``action remove``), counted once; junction checks
      off for the ``overpass`` junction, whose crossing movements are taken to be on separate
      levels (every exit lane is fed by exactly one incoming lane, so its vehicles meet nobody
      else on the junction). Both overpass references run there: ``overpass``, the limit, where
      the ``accelerate`` rule drives the slot vehicles (no movement conflicts with another, so
      the road side holds nobody; the mask still keeps the left turns to their internal lanes'
      speed), and ``overpass-sumo``, where SUMO drives them. Collisions on the lanes are still
      detected;
    - no teleporting, so a vehicle never jumps out of its slot;
    - volumetric fuel, so ``getFuelConsumption`` is in ml/s.
    """
    return {
        "step-length": f"{step_length_s}",
        "step-method.ballistic": "true",
        "collision.check-junctions": "false" if junction_type == "overpass" else "true",
        "collision.action": "remove",
        "collision.mingap-factor": "0",
        "time-to-teleport": "-1",
        "emissions.volumetric-fuel": "true",
        "no-step-log": "true",
        "no-warnings": "true",
    }


def _sumocfg(folder: Path, step_length_s: float, junction_type: str) -> None:
    root = ET.Element("configuration")
    inputs = ET.SubElement(root, "input")
    ET.SubElement(inputs, "net-file", value=NET_NAME)
    ET.SubElement(inputs, "route-files", value=ROUTES_NAME)
    ET.SubElement(inputs, "additional-files", value=VTYPES_NAME)
    sections = {
        "time": ("step-length",),
        "processing": (
            "step-method.ballistic",
            "collision.check-junctions",
            "collision.action",
            "collision.mingap-factor",
            "time-to-teleport",
        ),
        "emissions": ("emissions.volumetric-fuel",),
        "report": ("no-step-log", "no-warnings"),
    }
    options = sumo_options(step_length_s, junction_type)
    for section, names in sections.items():
        element = ET.SubElement(root, section)
        for name in names:
            ET.SubElement(element, name, value=options[name])
    _write_xml(root, folder / SUMOCFG_NAME)


def generate(
    cfg: ScenarioConfig, cache_dir: Path | None = None, step_length_s: float = 0.1
) -> ScenarioFiles:
    """Return the scenario files of ``cfg``, generating them first if they are not cached."""
    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    folder = cache_dir / f"{cfg.digest()}-dt{step_length_s:g}-v{GENERATOR_VERSION}"
    meta_path = folder / "scenario.json"
    if not meta_path.exists():
        cache_dir.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".tmp-", dir=cache_dir))
        try:
            # Two netconvert passes: the first measures how much of the arm the junction takes,
            # the second moves the arm ends so every incoming lane is exactly arm_length_m long.
            guess = cfg.arm_length_m + LANES_PER_ARM * cfg.lane_width_m
            _plain_network(cfg, tmp, guess)
            _netconvert(tmp)
            shortfall = cfg.arm_length_m - _in_lane_length(tmp / NET_NAME)
            _plain_network(cfg, tmp, guess + shortfall)
            _netconvert(tmp)
            _demand(cfg, tmp)
            _sumocfg(tmp, step_length_s, cfg.junction_type)
            meta = {
                "scenario": asdict(cfg),
                "step_length_s": step_length_s,
                "in_lane_length_m": _in_lane_length(tmp / NET_NAME),
                "junction_entry_m": _junction_entry(tmp / NET_NAME),
            }
            (tmp / "scenario.json").write_text(json.dumps(meta, indent=2))
            try:
                tmp.rename(folder)
            except OSError:
                if not meta_path.exists():  # lost a race with a half-written folder: surface it
                    raise
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
    meta = json.loads(meta_path.read_text())
    return ScenarioFiles(
        folder=folder,
        sumocfg=folder / SUMOCFG_NAME,
        net=folder / NET_NAME,
        routes=folder / ROUTES_NAME,
        vtypes=folder / VTYPES_NAME,
        in_lane_length_m=float(meta["in_lane_length_m"]),
        junction_entry_m=float(meta["junction_entry_m"]),
    )


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``cav-scenario``."""
    parser = argparse.ArgumentParser(prog="cav-scenario", description=main.__doc__)
    parser.add_argument("--density", type=float, default=DEFAULT_DENSITY_VEH_H_LANE,
                        help="veh/h/lane (default: %(default)g)")
    parser.add_argument("--junction-type", default="priority", choices=JUNCTION_TYPES,
                        help="the junction's control (default: %(default)s)")
    parser.add_argument("--out", type=Path, default=Path("scenario"),
                        help="output folder (default: %(default)s)")
    return parser


def main(argv: list[str] | None = None) -> int:
    """``cav-scenario``: write a scenario's files into a folder and print how to open it."""
    args = build_parser().parse_args(argv)
    cfg = ScenarioConfig(density_veh_h_lane=args.density, junction_type=args.junction_type)
    files = generate(cfg)
    args.out.mkdir(parents=True, exist_ok=True)
    for path in files.folder.iterdir():
        shutil.copy2(path, args.out / path.name)
    print(f"scenario written to {args.out}")
    print(f"open it with: {sumo_binary('sumo-gui')} -c {args.out / SUMOCFG_NAME} --seed 0")
    return 0
