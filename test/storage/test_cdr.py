"""CDR encoding without ROS: joint states (whole and packed in place) and episode records
round-trip, and bytes or fields that make no message are refused."""
import re

import numpy as np
import pytest

from rthcp_core.messages import EpisodeEvent
from rthcp_core.storage.cdr import (JOINT_STATE_TYPE, JointStateFrame, decode, decode_episode_event,
                                    decode_joint_state, encode_episode_event, encode_joint_state,
                                    message)
from rthcp_core.validation import InvalidInput

from bag_helpers import PERIOD_NS, T0_NS


def test_joint_state_frame_packs_the_bytes_a_full_encode_gives():
    frame = JointStateFrame(["rotor", "pendulum"])
    rng = np.random.default_rng(0)
    for k in range(20):                       # refilled in place: nothing of k-1 survives
        stamp_ns = T0_NS + k * PERIOD_NS + int(rng.integers(0, 10**9))
        position, velocity, effort = (tuple(rng.normal(size=2)) for _ in range(3))
        packed = frame.pack(stamp_ns, position, velocity, effort)
        assert packed == encode_joint_state(stamp_ns, ["rotor", "pendulum"], position,
                                            velocity, effort)
    stamp, names, *arrays = decode_joint_state(packed)
    assert stamp == stamp_ns and names == ("rotor", "pendulum")
    np.testing.assert_array_equal(arrays[0], position)
    with pytest.raises(InvalidInput, match="two joints"):
        JointStateFrame(["rotor"])
    for bad_stamp in (-1, 2**31 * 10**9, 1.5e9):     # before 1970, past 2038, not an integer
        with pytest.raises(InvalidInput, match=re.escape(f"got {bad_stamp!r}")):
            frame.pack(bad_stamp, position, velocity, effort)
        with pytest.raises(InvalidInput, match=re.escape(f"got {bad_stamp!r}")):
            encode_joint_state(bad_stamp, ["rotor", "pendulum"], position, velocity, effort)



def test_joint_state_and_episode_event_round_trip():
    stamp_ns, names, pos, vel, eff = decode_joint_state(
        encode_joint_state(T0_NS + 123, ("rotor", "pendulum"), [0.5, -3.0], [1.0, 2.0], [4.5, 0]))
    assert stamp_ns == T0_NS + 123 and names == ("rotor", "pendulum")
    np.testing.assert_array_equal(pos, [0.5, -3.0])
    np.testing.assert_array_equal(vel, [1.0, 2.0])
    np.testing.assert_array_equal(eff, [4.5, 0.0])
    event = EpisodeEvent("end", 3, 1500, T0_NS, terminated=True, evaluation=True)
    assert decode_episode_event(encode_episode_event(event)) == event
    cut = EpisodeEvent("end", 4, 1700, T0_NS, truncated=True)
    assert decode_episode_event(encode_episode_event(cut)) == cut
    assert EpisodeEvent.from_json('{"event":"start","episode":1,"tick":2,"stamp_ns":3,'
                                  '"future_key":1}') == EpisodeEvent("start", 1, 2, 3)
    assert decode("std_msgs/msg/String", encode_episode_event(event)).data == event.to_json()


def test_bytes_or_fields_that_make_no_message_are_refused():
    with pytest.raises(InvalidInput, match="not a CDR"):
        decode_joint_state(b"\x00\x01\x00\x00\x05")
    with pytest.raises(InvalidInput, match="sensor_msgs/msg/NoSuchType"):
        message("sensor_msgs/msg/NoSuchType")
    with pytest.raises(InvalidInput, match=r"\['no_such_field'\] do not build"):
        message(JOINT_STATE_TYPE, no_such_field=1)
