"""The CAV nodes' report of their own side of the start-up matching (``msgs_schema.wiring``)."""

from __future__ import annotations

import json

import pytest

from msgs_schema.topics import N_SLOTS
from msgs_schema.wiring import NodeWiring, unwired_slots


def test_a_report_survives_its_json_and_a_malformed_one_says_what_is_wrong() -> None:
    report = NodeWiring("run-a", 5, 2, True)
    assert NodeWiring.from_json(report.to_json()) == report
    good = json.loads(report.to_json())
    cases = {
        "not JSON": "{",
        "exactly run_id": json.dumps({**good, "extra": 1}),
        "slot 8": json.dumps({**good, "slot": N_SLOTS}),
        "slot True": json.dumps({**good, "slot": True}),
        "command_readers -1": json.dumps({**good, "command_readers": -1}),
        "inputs_matched 1": json.dumps({**good, "inputs_matched": 1}),
        "run_id 3": json.dumps({**good, "run_id": 3}),
        "got list": "[]",
    }
    for needle, text in cases.items():
        with pytest.raises(ValueError, match=needle):
            NodeWiring.from_json(text)


def test_a_slot_is_wired_only_with_its_inputs_matched_and_enough_command_readers() -> None:
    reports = {
        0: NodeWiring("r", 0, 2, True),   # bridge and recorder: complete
        1: NodeWiring("r", 1, 1, True),   # the recorder has not matched its commands yet
        2: NodeWiring("r", 2, 2, False),  # a subscription without a publisher
        # 3: no report at all
        4: NodeWiring("r", 4, 0, True),   # not active: its commands reach nobody
    }
    assert unwired_slots(reports, 5, command_readers_wanted=2) == [1, 2, 3, 4]
    assert unwired_slots(reports, 5, command_readers_wanted=1) == [2, 3, 4]
    assert unwired_slots(reports, 1, command_readers_wanted=2) == []
    assert unwired_slots({}, 0, command_readers_wanted=1) == []


class _Endpoint:
    """Stands for an rclpy publisher or subscription: only the matched count is read."""

    def __init__(self, count: int) -> None:
        self.count = count

    def get_subscription_count(self) -> int:
        return self.count

    def get_publisher_count(self) -> int:
        return self.count


def test_observe_reads_the_counts_off_the_endpoints() -> None:
    assert NodeWiring.observe("r", 3, _Endpoint(2), [_Endpoint(1), _Endpoint(4)]) == (
        NodeWiring("r", 3, 2, True))
    # one input without a publisher; an inactive node's commands reach nobody
    assert NodeWiring.observe("r", 3, None, [_Endpoint(1), _Endpoint(0)]) == (
        NodeWiring("r", 3, 0, False))
    assert not NodeWiring.observe("r", 3, _Endpoint(1), []).inputs_matched  # not subscribed yet
