"""The ROS benchmark's baseline runs: real rclpy processes exchanging the stack's per-state
message set (``bench.echo``), on rclpy's default executor and on the EventsExecutor the
stack's nodes spin. Speed is never asserted; that every round is answered is."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.ros_helpers import fresh_domain_id

pytestmark = [pytest.mark.ros]


@pytest.mark.parametrize("executor", ["default", "events"])
def test_the_echo_baseline_answers_every_round_on_either_executor(
    tmp_path: Path, executor: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    from bench.ros import run_echo

    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    domain = fresh_domain_id()
    result = run_echo(30, domain, tmp_path, executor)
    recorded = json.loads((tmp_path / f"echo_{domain}.json").read_text())
    assert recorded["rounds"] == 30 and len(recorded["latencies_s"]) == 30
    assert all(latency > 0 for latency in recorded["latencies_s"])
    assert result["per_s"] == pytest.approx(30 / recorded["elapsed_s"])
    assert 0 < result["p50_ms"] <= result["p99_ms"]
