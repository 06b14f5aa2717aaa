"""Every road side steps exactly as the code did before it became a module of its own: a few
hundred steps of each, digest by digest, against the trace recorded from that code
(``tests/data/road_side_traces.json``, made by :mod:`tests.road_side_trace`)."""

from __future__ import annotations

import json

import pytest

from tests.road_side_trace import CASES, TRACE_FILE, digest_case

pytestmark = pytest.mark.sumo

RECORDED = json.loads(TRACE_FILE.read_text())


def test_every_case_was_recorded() -> None:
    assert set(RECORDED) == set(CASES)


@pytest.mark.parametrize("name", sorted(CASES))
def test_road_side_matches_the_recorded_trace(name: str) -> None:
    values, policy, seed = CASES[name]
    got = digest_case(values, policy, seed)
    want = RECORDED[name]
    assert len(got) == len(want)
    first = next((k for k, (a, b) in enumerate(zip(got, want, strict=True)) if a != b), None)
    assert first is None, f"{name}: the run parts from the recorded trace at step {first + 1}"
