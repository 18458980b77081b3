"""ROS 2 messages as CDR bytes, encoded and decoded without ROS.

The recorder hands the bag writer raw serialized messages and the learner reads them back,
so both sides need the Jazzy message definitions and rmw's little-endian CDR without an
install of ROS: the typestore shipped with ``rosbags`` provides them. The joint states and
the /rthcp/episode records have their own helpers, and ``JointStateFrame`` packs the serial
bridge's joint states in place on its latency path.
"""
from __future__ import annotations

import functools
import struct
from typing import Sequence

import numpy as np

from rthcp_core import topics
from rthcp_core.messages import EpisodeEvent
from rthcp_core.storage.bag_reader import BagError
from rthcp_core.validation import InvalidInput

EPISODE_TOPIC = topics.EPISODE
EPISODE_TYPE = topics.EPISODE_TYPE
JOINT_STATE_TYPE = topics.JOINT_STATE_TYPE


# --------------------------------------------------------------------------- types and CDR

@functools.lru_cache(maxsize=1)
def typestore():
    """The Jazzy message definitions shipped with rosbags (no ROS install needed)."""
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_JAZZY)


def require_type(type_name: str) -> None:
    """InvalidInput unless ``type_name`` is a message type the Jazzy typestore knows."""
    if not isinstance(type_name, str) or type_name not in typestore().types:
        raise InvalidInput(f"message type {type_name!r} is unknown to the Jazzy typestore "
                           "(expected e.g. 'sensor_msgs/msg/JointState')")


@functools.lru_cache(maxsize=None)
def message_definition(type_name: str) -> str:
    """Concatenated .msg text with dependencies, in rosbag2's '=====\\nMSG: pkg/Type' layout."""
    require_type(type_name)
    text, _ = typestore().generate_msgdef(type_name, ros_version=2)
    return text


@functools.lru_cache(maxsize=None)
def type_description_hash(type_name: str) -> str:
    """RIHS01 type hash, the value Jazzy puts in metadata and channel 'topic_type_hash'."""
    require_type(type_name)
    return typestore().hash_rihs01(type_name)


def message(type_name: str, **fields):
    """Build a rosbags message object of ``type_name`` (for encode)."""
    require_type(type_name)
    try:
        return typestore().types[type_name](**fields)
    except TypeError as err:
        raise InvalidInput(f"fields {sorted(fields)} do not build {type_name}: {err}") from None


def encode(type_name: str, msg) -> bytes:
    """Serialize a rosbags message object to little-endian CDR, as rmw does."""
    require_type(type_name)
    return bytes(typestore().serialize_cdr(msg, type_name))


def decode(type_name: str, cdr: bytes):
    """Deserialize CDR bytes into a rosbags message object (attributes as in ROS)."""
    require_type(type_name)
    try:
        return typestore().deserialize_cdr(cdr, type_name)
    except Exception as err:  # rosbags raises struct/index/assertion errors on bad bytes
        raise InvalidInput(f"{len(cdr)} bytes are not a CDR {type_name}: "
                           f"{type(err).__name__}: {err}") from None


# builtin_interfaces/Time keeps whole seconds in an int32: stamps end in January 2038
STAMP_LIMIT_NS = 2**31 * 1_000_000_000


def _require_stamp(stamp_ns: int) -> None:
    if (isinstance(stamp_ns, bool) or not isinstance(stamp_ns, (int, np.integer))
            or not 0 <= stamp_ns < STAMP_LIMIT_NS):
        raise InvalidInput(f"stamp_ns must be an integer in [0, {STAMP_LIMIT_NS}) "
                           f"(a ROS Time), got {stamp_ns!r}")


def _stamp(stamp_ns: int):
    store = typestore()
    _require_stamp(stamp_ns)
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return store.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)


def encode_joint_state(stamp_ns: int, names: Sequence[str], position, velocity,
                       effort, frame_id: str = "") -> bytes:
    """CDR of a sensor_msgs/JointState; the twin bridge and tests use it without rclpy."""
    store = typestore()
    header = store.types["std_msgs/msg/Header"](stamp=_stamp(stamp_ns), frame_id=frame_id)
    msg = store.types[JOINT_STATE_TYPE](
        header=header, name=[str(n) for n in names],
        position=np.asarray(position, dtype=np.float64).reshape(-1),
        velocity=np.asarray(velocity, dtype=np.float64).reshape(-1),
        effort=np.asarray(effort, dtype=np.float64).reshape(-1))
    return encode(JOINT_STATE_TYPE, msg)


def decode_joint_state(cdr: bytes) -> tuple[int, tuple[str, ...], np.ndarray, np.ndarray,
                                            np.ndarray]:
    """(stamp_ns, names, position, velocity, effort) of a JointState; arrays are float64 copies."""
    msg = decode(JOINT_STATE_TYPE, cdr)
    stamp_ns = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
    return (stamp_ns, tuple(msg.name), np.array(msg.position, dtype=np.float64),
            np.array(msg.velocity, dtype=np.float64), np.array(msg.effort, dtype=np.float64))


class JointStateFrame:
    """The CDR of a JointState with fixed names and 2-element arrays, refilled per message.

    The serial bridge publishes one per device tick, on its latency path: rclpy converts a
    message object field by field (7 us hot) where publishing bytes takes 2, so the layout is
    encoded once here and each message only packs the stamp and the six doubles in place.
    """

    _PROBE_SEC, _PROBE_NANOSEC = 0x1234_5678, 0x0765_4321
    _PROBES = ((1.25, 2.25), (3.25, 4.25), (5.25, 6.25))   # position, velocity, effort

    def __init__(self, names: Sequence[str]):
        if len(names) != 2:
            raise InvalidInput(f"names = {list(names)!r}: JointStateFrame holds two joints")
        cdr = encode_joint_state(self._PROBE_SEC * 1_000_000_000 + self._PROBE_NANOSEC,
                                 names, *self._PROBES)
        # the offsets are found, not computed: CDR alignment is rosbags' business
        self._stamp_at = self._offset(cdr, struct.pack("<iI", self._PROBE_SEC,
                                                       self._PROBE_NANOSEC))
        self._arrays_at = tuple(self._offset(cdr, struct.pack("<2d", *probe))
                                for probe in self._PROBES)
        self._buffer = bytearray(cdr)

    @staticmethod
    def _offset(cdr: bytes, pattern: bytes) -> int:
        at = cdr.find(pattern)
        if at < 0 or cdr.find(pattern, at + 1) >= 0:   # pragma: no cover - layout guard
            raise BagError("<JointStateFrame>", f"pattern {pattern.hex()} not unique in CDR")
        return at

    def pack(self, stamp_ns: int, position: Sequence[float], velocity: Sequence[float],
             effort: Sequence[float]) -> bytes:
        """CDR bytes of this JointState (``stamp_ns`` a ROS Time; two floats per array)."""
        _require_stamp(stamp_ns)
        buf = self._buffer
        struct.pack_into("<iI", buf, self._stamp_at, *divmod(stamp_ns, 1_000_000_000))
        for at, values in zip(self._arrays_at, (position, velocity, effort)):
            struct.pack_into("<2d", buf, at, *values)
        return bytes(buf)


# --------------------------------------------------------------------------- episode records

def encode_episode_event(event: EpisodeEvent) -> bytes:
    """CDR of the std_msgs/String carrying ``event``."""
    return encode(EPISODE_TYPE, message(EPISODE_TYPE, data=event.to_json()))


def decode_episode_event(cdr: bytes) -> EpisodeEvent:
    return EpisodeEvent.from_json(decode(EPISODE_TYPE, cdr).data)
