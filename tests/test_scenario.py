"""Generated SUMO files: geometry, demand and drivers as the paper's tables say."""

from __future__ import annotations

import subprocess
import xml.etree.ElementTree as ET

import pytest
import sumolib

from cav_core.layout import SLOTS
from sim_bridge.config import ScenarioConfig
from sim_bridge.scenario import generate, sumo_binary

pytestmark = pytest.mark.sumo


@pytest.fixture(scope="module")
def files():
    return generate(ScenarioConfig())


def test_network_geometry(files) -> None:
    net = sumolib.net.readNet(str(files.net), withInternal=True)
    junction = net.getNode("C")
    assert junction.getType() == "priority"
    assert junction.getCoord() == pytest.approx((0.0, 0.0))
    for arm in "nwse":
        for direction in ("in", "out"):
            edge = net.getEdge(f"{arm}_{direction}")
            assert edge.getLaneNumber() == 2
            for lane in edge.getLanes():
                assert lane.getLength() == pytest.approx(100.0, abs=0.01)
                assert lane.getWidth() == pytest.approx(3.2)
                assert lane.getSpeed() == pytest.approx(15.0)
    assert files.in_lane_length_m == pytest.approx(100.0, abs=0.01)


def test_each_incoming_lane_has_exactly_its_movement(files) -> None:
    net = sumolib.net.readNet(str(files.net))
    for slot in SLOTS:
        lane = net.getLane(slot.in_lane)
        targets = [(c.getTo().getID(), c.getDirection()) for c in lane.getOutgoing()]
        expected_dir = "s" if slot.movement == "through" else "l"
        assert targets == [(slot.out_edge, expected_dir)], slot


def test_demand_and_driver_model(files) -> None:
    root = ET.parse(files.routes).getroot()
    types = {t.get("id"): t.attrib for t in ET.parse(files.vtypes).getroot().iter("vType")}
    for name in ("hdv", "cav"):
        t = types[name]
        assert t["carFollowModel"] == "IDM"
        assert float(t["tau"]) == 1.0 and float(t["minGap"]) == 5.0
        assert float(t["delta"]) == 4.0 and float(t["maxSpeed"]) == 15.0
        assert float(t["length"]) == 5.0
    flows = list(root.iter("flow"))
    assert len(flows) == 8
    for flow in flows:
        assert flow.get("period") == "exp(0.04166667000000000287)" or flow.get(
            "period"
        ).startswith("exp(0.041666")
        assert flow.get("departSpeed") == "random"
    initial = [v for v in root.iter("vehicle") if v.get("depart") in ("0", "0.00")]
    assert len(initial) == 8
    # The time-0 vehicles start at rest (at random positions), so none is dropped in unable to
    # stop before the junction.
    assert all(float(v.get("departSpeed")) == 0.0 and v.get("departPos") == "random"
               for v in initial)


def test_density_is_configurable(tmp_path) -> None:
    files = generate(ScenarioConfig(density_veh_h_lane=300.0), cache_dir=tmp_path)
    periods = {f.get("period") for f in ET.parse(files.routes).getroot().iter("flow")}
    assert periods == {p for p in periods if p.startswith("exp(0.08333")}


def test_sumocfg_runs_in_the_sumo_binary(files, tmp_path) -> None:
    """What a user opens in sumo-gui runs headless in the sumo binary with the same options."""
    proc = subprocess.run(
        [str(sumo_binary("sumo")), "-c", str(files.sumocfg), "--end", "20", "--seed", "1",
         "--collision-output", str(tmp_path / "c.xml")],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    cfg = ET.parse(files.sumocfg).getroot()
    options = {e.tag: e.get("value") for section in cfg for e in section}
    assert options["step-method.ballistic"] == "true"
    assert options["collision.check-junctions"] == "true"
    assert options["emissions.volumetric-fuel"] == "true"
    assert options["step-length"] == "0.1"
    assert sumo_binary("sumo-gui").exists()
