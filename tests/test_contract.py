"""The topic contract: encode/decode round trips and the command decoder's rules, no spinning."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from cav_core.observe import heading_from_sumo_angle, heading_unit, yaw_quaternion
from msgs_schema import topics
from msgs_schema.actions import ACCELERATIONS_MPS2, NOOP_ACTION
from msgs_schema.codec import (
    CommandError,
    OdomReading,
    StepStatus,
    decode_command,
    decode_front_gap,
    decode_odometry,
    decode_step_status,
    encode_command,
    encode_front_gap,
    encode_odometry,
    encode_step_status,
    from_time,
    to_time,
)
from msgs_schema.topics import sensed_gap
from sim_bridge.commands import CommandCollector

STAMP = 12_300_000_000
ALL = [1] * 7


@given(st.integers(0, 2**62))
def test_time_round_trip(ns: int) -> None:
    assert from_time(to_time(ns)) == ns


def test_odometry_round_trip_is_exact() -> None:
    reading = OdomReading(STAMP, "flow_3.7", -4.8, 37.123456789, 0.25, 0.96, 11.0000001)
    assert decode_odometry(encode_odometry(reading)) == reading
    empty = decode_odometry(encode_odometry(OdomReading(STAMP, None)))
    assert empty.vehicle_id is None and empty.stamp_ns == STAMP


@given(st.floats(-720.0, 720.0))
def test_heading_through_the_quaternion(angle: float) -> None:
    heading = heading_from_sumo_angle(angle)
    cos_h, sin_h = heading_unit(*yaw_quaternion(heading))
    assert cos_h == pytest.approx(math.cos(heading), abs=1e-12)
    assert sin_h == pytest.approx(math.sin(heading), abs=1e-12)


@given(st.floats(0.0, 99.0) | st.just(math.inf))
def test_front_gap_carries_the_float32_value(gap: float) -> None:
    stamp, decoded = decode_front_gap(encode_front_gap(STAMP, "v", gap))
    assert stamp == STAMP and decoded == sensed_gap(gap)


def test_step_status_round_trip() -> None:
    status = StepStatus(
        stamp_ns=STAMP, episode=2, seed=17, step=5, reward=0.1 + 0.2, collisions=1,
        terminated=False, truncated=True, run_done=False,
        vehicles=("a", None, "c", None, None, None, None, "h"),
        applied=(3, -1, 0, -1, -1, -1, -1, 6),
        fallback=(False, False, True, False, False, False, False, False),
        late_commands=4, invalid_commands=2, fallback_steps=6,
    )
    assert decode_step_status(encode_step_status(status)) == status


def test_every_contract_topic_is_listed() -> None:
    names = {spec.name for spec in topics.contract_topics()}
    assert len(names) == 4 + 3 * 8
    assert {"/clock", "/intersection/step", "/intersection/spec", "/cav_0/odom",
            "/cav_7/cmd_accel"} <= names


def _command(stamp: int, vehicle: str, accel: float, others: tuple[float, ...] = (0.0,) * 5):
    msg = encode_command(stamp, vehicle, NOOP_ACTION)
    msg.accel.linear.x = accel
    msg.accel.linear.y, msg.accel.linear.z = others[0], others[1]
    msg.accel.angular.x, msg.accel.angular.y, msg.accel.angular.z = others[2:]
    return msg


@given(
    accel=st.floats(allow_nan=True, allow_infinity=True) | st.sampled_from(ACCELERATIONS_MPS2),
    stamp_offset=st.sampled_from([-100_000_000, 0, 100_000_000]),
    vehicle=st.sampled_from(["veh", "other", ""]),
    other=st.sampled_from([0.0, 0.5, math.nan]),
)
def test_decoder_accepts_exactly_the_well_formed_commands(accel, stamp_offset, vehicle, other):
    msg = _command(STAMP + stamp_offset, vehicle, accel, (other, 0.0, 0.0, 0.0, 0.0))
    well_formed = (
        stamp_offset == 0 and vehicle == "veh" and other == 0.0 and accel in ACCELERATIONS_MPS2
    )
    if well_formed:
        assert ACCELERATIONS_MPS2[decode_command(msg, STAMP, "veh")] == accel
        return
    with pytest.raises(CommandError) as err:
        decode_command(msg, STAMP, "veh")
    expected = (
        "stale" if stamp_offset < 0
        else "future" if stamp_offset > 0
        else "vehicle" if vehicle != "veh"
        else "components" if other != 0.0 or other != other
        else "level"
    )
    assert err.value.reason == expected


def test_collector_rules() -> None:
    holders = ("a", "b", "c", "d", None, "f", "g", "h")
    masks = [ALL] * 8
    masks[6] = [0, 0, 0, 0, 1, 1, 1]  # slot 6 must brake
    c = CommandCollector()
    c.begin(STAMP, holders, masks)
    assert c.offer(0, encode_command(STAMP, "a", 2)) is None
    assert c.offer(0, encode_command(STAMP, "a", 5)) is None  # first one decided
    assert c.offer(1, _command(STAMP, "b", math.nan)) == "level"
    assert c.offer(2, encode_command(STAMP - 100_000_000, "c", 1)) == "stale"
    assert c.offer(3, encode_command(STAMP, "x", 1)) == "vehicle"
    assert c.offer(4, encode_command(STAMP, "e", 1)) is None  # empty slot: ignored
    assert c.offer(6, encode_command(STAMP, "g", 0)) == "unavailable"
    assert c.offer(7, encode_command(STAMP, "h", 6)) is None
    assert not c.complete()  # slots 2 (only a stale command) and 5 undecided
    out = c.finish()
    assert out.actions[0] == 2 and out.actions[7] == 6
    assert out.fallback_slots == [1, 2, 3, 5, 6]
    assert out.late_slots == [2, 5] and out.invalid_slots == [1, 3, 6]
    assert (c.late_commands, c.invalid_commands, c.fallback_steps) == (2, 4, 5)
    assert dict(c.rejections) == {"level": 1, "stale": 1, "vehicle": 1, "unavailable": 1}
    assert np.all(np.asarray(out.actions)[out.fallback_slots] == NOOP_ACTION)
