"""rosbag2 bags (mcap storage, cdr) written and read without ROS.

The recorder hands us raw serialized messages, so the hot path never deserialises; the learner
reads finished splits back. The on-disk layout is what Jazzy's ``ros2 bag record -s mcap``
produces (a directory with ``metadata.yaml`` version 9 and ``<dir>_<i>.mcap`` files with ros2msg
schemas), so ``rosbags`` and ``ros2 bag info`` read our bags and the learner reads theirs.

Crash safety: chunks are closed by time (``chunk_duration_s``) and flushed to the OS, so a killed
recorder loses at most about one chunk; ``metadata.yaml`` is replaced atomically whenever a split
closes, so it always describes complete files only.
"""
from __future__ import annotations

import fcntl
import functools
import logging
import math
import os
import re
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator, Mapping, Sequence

import numpy as np
import yaml
from mcap.records import Channel, Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from rthcp_core import topics
from rthcp_core.messages import EpisodeEvent
from rthcp_core.validation import InvalidInput

ROS_DISTRO = "jazzy"
METADATA_VERSION = 9
METADATA_FILE = "metadata.yaml"
STORAGE_ID = "mcap"
SERIALIZATION_FORMAT = "cdr"
SCHEMA_ENCODING = "ros2msg"
MCAP_PROFILE = "ros2"
LIBRARY = "rthcp_core.storage.bag (mcap-python)"

EPISODE_TOPIC = topics.EPISODE
EPISODE_TYPE = topics.EPISODE_TYPE
JOINT_STATE_TYPE = topics.JOINT_STATE_TYPE

# What rmw reports for "no limit" (RMW_DURATION_INFINITE); real Jazzy bags carry these.
INFINITE_DURATION = {"sec": 9223372036, "nsec": 854775807}
_QOS_CHOICES = {
    "history": ("keep_last", "keep_all", "system_default", "unknown"),
    "reliability": ("reliable", "best_effort", "system_default", "best_available", "unknown"),
    "durability": ("volatile", "transient_local", "system_default", "best_available", "unknown"),
    "liveliness": ("automatic", "manual_by_topic", "system_default", "best_available",
                   "unknown"),
}
_QOS_TIMES = ("deadline", "lifespan", "liveliness_lease_duration")
_SPLIT_INDEX = re.compile(r"_(\d+)\.mcap$")
_MAX_RECORD_BYTES = 1 << 30


class BagError(RuntimeError):
    """A bag that cannot be written or read as asked; ``path`` names the file or directory."""

    def __init__(self, path: os.PathLike | str, reason: str):
        self.path = Path(path)
        super().__init__(f"{self.path}: {reason}")


# --------------------------------------------------------------------------- types and CDR

@functools.lru_cache(maxsize=1)
def typestore():
    """The Jazzy message definitions shipped with rosbags (no ROS install needed)."""
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_JAZZY)


def _require_type(type_name: str) -> None:
    if not isinstance(type_name, str) or type_name not in typestore().types:
        raise InvalidInput(f"message type {type_name!r} is unknown to the Jazzy typestore "
                           "(expected e.g. 'sensor_msgs/msg/JointState')")


@functools.lru_cache(maxsize=None)
def message_definition(type_name: str) -> str:
    """Concatenated .msg text with dependencies, in rosbag2's '=====\\nMSG: pkg/Type' layout."""
    _require_type(type_name)
    text, _ = typestore().generate_msgdef(type_name, ros_version=2)
    return text


@functools.lru_cache(maxsize=None)
def type_description_hash(type_name: str) -> str:
    """RIHS01 type hash, the value Jazzy puts in metadata and channel 'topic_type_hash'."""
    _require_type(type_name)
    return typestore().hash_rihs01(type_name)


def message(type_name: str, **fields):
    """Build a rosbags message object of ``type_name`` (for encode)."""
    _require_type(type_name)
    try:
        return typestore().types[type_name](**fields)
    except TypeError as err:
        raise InvalidInput(f"fields {sorted(fields)} do not build {type_name}: {err}") from None


def encode(type_name: str, msg) -> bytes:
    """Serialize a rosbags message object to little-endian CDR, as rmw does."""
    _require_type(type_name)
    return bytes(typestore().serialize_cdr(msg, type_name))


def decode(type_name: str, cdr: bytes):
    """Deserialize CDR bytes into a rosbags message object (attributes as in ROS)."""
    _require_type(type_name)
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


# --------------------------------------------------------------------------- QoS

def qos_profile_yaml(reliability: str = "reliable", durability: str = "volatile",
                     history: str = "keep_last", depth: int = 10) -> str:
    """One offered QoS profile as the YAML list rosbag2 v9 stores (durations infinite)."""
    profile = {"history": history, "depth": depth, "reliability": reliability,
               "durability": durability, "deadline": dict(INFINITE_DURATION),
               "lifespan": dict(INFINITE_DURATION), "liveliness": "automatic",
               "liveliness_lease_duration": dict(INFINITE_DURATION),
               "avoid_ros_namespace_conventions": False}
    text = yaml.safe_dump([profile], sort_keys=False)
    parse_qos_profiles(text)  # validates the arguments
    return text


def parse_qos_profiles(text: str | None) -> list[dict]:
    """Validate a rosbag2 v9 offered_qos_profiles YAML string; None or '' means no profiles."""
    if text is None or text.strip() == "":
        return []
    try:
        profiles = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise InvalidInput(f"offered_qos_profiles is not YAML: {err}") from None
    if not isinstance(profiles, list):
        raise InvalidInput(f"offered_qos_profiles must be a YAML list, got {text!r:.200}")
    for i, p in enumerate(profiles):
        if not isinstance(p, dict):
            raise InvalidInput(f"offered_qos_profiles[{i}] must be a mapping, got {p!r}")
        for key, choices in _QOS_CHOICES.items():
            if p.get(key) not in choices:
                raise InvalidInput(f"offered_qos_profiles[{i}].{key}={p.get(key)!r}, "
                                   f"expected one of {choices}")
        depth = p.get("depth")
        if isinstance(depth, bool) or not isinstance(depth, int) or depth < 0:
            raise InvalidInput(f"offered_qos_profiles[{i}].depth={depth!r}, "
                               "expected a non-negative integer")
        for key in _QOS_TIMES:
            t = p.get(key)
            if not (isinstance(t, dict) and all(isinstance(t.get(k), int) and t.get(k) >= 0
                                                for k in ("sec", "nsec"))):
                raise InvalidInput(f"offered_qos_profiles[{i}].{key}={t!r}, "
                                   "expected {sec: int, nsec: int}")
        if not isinstance(p.get("avoid_ros_namespace_conventions"), bool):
            raise InvalidInput(f"offered_qos_profiles[{i}].avoid_ros_namespace_conventions="
                               f"{p.get('avoid_ros_namespace_conventions')!r}, expected a bool")
    return profiles


# --------------------------------------------------------------------------- writing

@dataclass
class _TopicInfo:
    name: str
    type_name: str
    qos_yaml: str
    qos_profiles: list
    type_hash: str


@dataclass
class _FileInfo:
    path: str
    start_ns: int
    end_ns: int
    message_count: int
    topic_counts: dict


class _OpenSplit:
    """One mcap file being written."""

    def __init__(self, path: Path, topics: Mapping[str, _TopicInfo]):
        self.path = path
        self.stream = open(path, "xb")
        try:
            # held until the file is closed (or the process dies): a reader can tell a split
            # still being written from one a crashed writer left (list_splits)
            fcntl.flock(self.stream.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:   # no flock on this filesystem: readers fall back to the file's age
            pass
        try:
            try:
                self.writer = Writer(self.stream, compression=CompressionType.ZSTD)
            except Exception:  # zstandard missing on this install: write uncompressed chunks
                self.writer = Writer(self.stream, compression=CompressionType.NONE)
            self.writer.start(profile=MCAP_PROFILE, library=LIBRARY)
            self.channel_ids: dict[str, int] = {}
            self.schema_ids: dict[str, int] = {}
            for topic in topics.values():
                self.add_topic(topic)
        except BaseException:
            self.stream.close()
            raise
        self.start_ns: int | None = None
        self.end_ns: int | None = None
        self.count = 0
        self.topic_counts: dict[str, int] = {}
        self.chunk_start_ns: int | None = None

    def add_topic(self, topic: _TopicInfo) -> None:
        schema_id = self.schema_ids.get(topic.type_name)
        if schema_id is None:
            schema_id = self.writer.register_schema(
                name=topic.type_name, encoding=SCHEMA_ENCODING,
                data=message_definition(topic.type_name).encode())
            self.schema_ids[topic.type_name] = schema_id
        self.channel_ids[topic.name] = self.writer.register_channel(
            topic=topic.name, message_encoding=SERIALIZATION_FORMAT, schema_id=schema_id,
            metadata={"offered_qos_profiles": topic.qos_yaml, "topic_type_hash": topic.type_hash})


class BagWriter:
    """Writes one rosbag2 bag directory; thread-safe (a lock around every call).

    ``topics`` maps topic -> (type name, offered QoS YAML or None). Splits close when a message
    arrives ``max_bag_duration_s`` or more after the split's first one (``--max-bag-duration``)
    and on ``new_split()`` (episode boundaries, when ``split_on_episode``). Chunks close when a
    message arrives ``chunk_duration_s`` after the chunk's first one, or on ``flush_if_due``
    from a timer, so a killed process loses at most about that long of data. All times are the
    caller's log (receive) times in ns.
    """

    def __init__(self, directory: os.PathLike | str,
                 topics: Mapping[str, tuple[str, str | None] | str],
                 max_bag_duration_s: float | None = None, split_on_episode: bool = False,
                 chunk_duration_s: float = 1.0, custom_data: Mapping[str, str] | None = None):
        self.directory = Path(directory)
        if max_bag_duration_s is not None and not (
                isinstance(max_bag_duration_s, (int, float)) and math.isfinite(max_bag_duration_s)
                and max_bag_duration_s > 0):
            raise InvalidInput(f"max_bag_duration_s must be a positive number or None, "
                               f"got {max_bag_duration_s!r}")
        if not (isinstance(chunk_duration_s, (int, float)) and math.isfinite(chunk_duration_s)
                and chunk_duration_s > 0):
            raise InvalidInput(f"chunk_duration_s must be a positive number, "
                               f"got {chunk_duration_s!r}")
        if custom_data is not None and not all(isinstance(k, str) and isinstance(v, str)
                                               for k, v in custom_data.items()):
            raise InvalidInput(f"custom_data must map str to str, got {custom_data!r}")
        self.max_bag_duration_ns = (None if max_bag_duration_s is None
                                    else int(round(max_bag_duration_s * 1e9)))
        self.split_on_episode = bool(split_on_episode)
        self.chunk_duration_ns = int(round(chunk_duration_s * 1e9))
        self.custom_data = dict(custom_data) if custom_data else None
        self._topics: dict[str, _TopicInfo] = {}
        for name, spec in topics.items():
            self._topics[name] = self._topic_info(name, spec)
        if self.directory.exists() and (not self.directory.is_dir()
                                        or any(self.directory.iterdir())):
            raise BagError(self.directory, "output directory already exists and is not empty")
        self.directory.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._files: list[_FileInfo] = []
        self._split: _OpenSplit | None = None
        self._next_index = 0
        self._closed = False
        self.messages_written = 0
        self.messages_dropped = 0
        self._write_metadata()

    @staticmethod
    def _topic_info(name: str, spec) -> _TopicInfo:
        if not isinstance(name, str) or not name.startswith("/"):
            raise InvalidInput(f"topic names must be absolute strings, got {name!r}")
        if isinstance(spec, str):
            spec = (spec, None)
        if not isinstance(spec, (tuple, list)) or len(spec) != 2:
            raise InvalidInput(f"topic {name}: expected (type_name, qos_yaml | None), got {spec!r}")
        type_name, qos = spec
        _require_type(type_name)
        profiles = parse_qos_profiles(qos)
        return _TopicInfo(name=name, type_name=type_name, qos_yaml=qos or "",
                          qos_profiles=profiles, type_hash=type_description_hash(type_name))

    # ---- public API

    def add_topic(self, topic: str, type_name: str, qos_profile_yaml: str | None = None) -> None:
        """Register a topic discovered after start; an existing one must keep its type."""
        info = self._topic_info(topic, (type_name, qos_profile_yaml))
        with self._lock:
            self._check_open()
            old = self._topics.get(topic)
            if old is not None:
                if old.type_name != type_name:
                    raise InvalidInput(f"topic {topic} is already recorded as {old.type_name}, "
                                       f"not {type_name}")
                return
            self._topics[topic] = info
            if self._split is not None:
                self._split.add_topic(info)

    def write(self, topic: str, serialized_cdr: bytes, log_time_ns: int,
              publish_time_ns: int | None = None) -> None:
        """Append one raw message; never deserialises."""
        with self._lock:
            self._check_open()
            if topic not in self._topics:
                raise InvalidInput(f"topic {topic!r} was not registered with the bag writer")
            if isinstance(log_time_ns, bool) or not isinstance(log_time_ns, (int, np.integer)) \
                    or log_time_ns < 0:
                raise InvalidInput(f"log_time_ns must be a non-negative integer, "
                                   f"got {log_time_ns!r}")
            log_time_ns = int(log_time_ns)
            split = self._split
            if (split is not None and self.max_bag_duration_ns is not None
                    and split.start_ns is not None
                    and log_time_ns - split.start_ns >= self.max_bag_duration_ns):
                self._close_split()
                split = None
            if split is None:
                split = self._open_split()
            split.writer.add_message(
                channel_id=split.channel_ids[topic], log_time=log_time_ns,
                data=serialized_cdr,
                publish_time=log_time_ns if publish_time_ns is None else int(publish_time_ns))
            split.count += 1
            split.topic_counts[topic] = split.topic_counts.get(topic, 0) + 1
            split.start_ns = log_time_ns if split.start_ns is None else min(split.start_ns,
                                                                            log_time_ns)
            split.end_ns = log_time_ns if split.end_ns is None else max(split.end_ns, log_time_ns)
            self.messages_written += 1
            if split.chunk_start_ns is None:
                split.chunk_start_ns = log_time_ns
            elif log_time_ns - split.chunk_start_ns >= self.chunk_duration_ns:
                self._flush_chunk(split)

    def flush_if_due(self, now_ns: int) -> bool:
        """Close the open chunk if it is older than chunk_duration_s; call from a timer so a
        quiet topic does not hold data in memory. Returns whether it flushed."""
        with self._lock:
            split = self._split
            if (self._closed or split is None or split.chunk_start_ns is None
                    or now_ns - split.chunk_start_ns < self.chunk_duration_ns):
                return False
            self._flush_chunk(split)
            return True

    def new_split(self) -> bool:
        """Close the current split at an episode boundary (no-op unless split_on_episode, or
        when the split is empty). Returns whether a split was closed."""
        with self._lock:
            self._check_open()
            if not self.split_on_episode or self._split is None or self._split.count == 0:
                return False
            self._close_split()
            return True

    def note_dropped(self, count: int = 1) -> None:
        """Count messages the caller could not hand over (queue overflow), for diagnostics."""
        with self._lock:
            self.messages_dropped += int(count)

    def close(self) -> None:
        """Finish the open split and write the final metadata.yaml; idempotent."""
        with self._lock:
            if self._closed:
                return
            if self._split is not None:
                self._close_split()
            elif not self._files:  # rosbag2 leaves one (empty) file even with no messages
                self._open_split()
                self._close_split()
            self._closed = True
            self._write_metadata()

    @property
    def closed_files(self) -> list[Path]:
        with self._lock:
            return [self.directory / f.path for f in self._files]

    @property
    def current_file(self) -> Path | None:
        with self._lock:
            return None if self._split is None else self._split.path

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- internals (lock held)

    def _check_open(self) -> None:
        if self._closed:
            raise BagError(self.directory, "bag writer is closed")

    def _open_split(self) -> _OpenSplit:
        path = self.directory / f"{self.directory.name}_{self._next_index}.mcap"
        self._next_index += 1
        self._split = _OpenSplit(path, self._topics)
        return self._split

    @staticmethod
    def _flush_chunk(split: _OpenSplit) -> None:
        split.writer.flush()  # finishes the chunk and its message index, then flushes to the OS
        split.chunk_start_ns = None

    def _close_split(self) -> None:
        split, self._split = self._split, None
        assert split is not None
        start = split.start_ns or 0
        self._files.append(_FileInfo(
            path=split.path.name, start_ns=start,
            end_ns=start if split.end_ns is None else split.end_ns,
            message_count=split.count, topic_counts=dict(split.topic_counts)))
        try:
            # Jazzy's mcap plugin stores the bag metadata in each file too (for reindexing).
            split.writer.add_metadata("rosbag2", {
                "serialized_metadata": yaml.safe_dump(self._metadata(), sort_keys=False),
                "ROS_DISTRO": ROS_DISTRO})
            split.writer.finish()
            split.stream.flush()
            os.fsync(split.stream.fileno())
        finally:
            split.stream.close()
        self._write_metadata()

    def _metadata(self) -> dict:
        files = self._files
        count = sum(f.message_count for f in files)
        if count:
            start = min(f.start_ns for f in files if f.message_count)
            end = max(f.end_ns for f in files if f.message_count)
        else:
            start = end = 0
        topics = []
        for info in self._topics.values():
            topics.append({
                "topic_metadata": {
                    "name": info.name, "type": info.type_name,
                    "serialization_format": SERIALIZATION_FORMAT,
                    "offered_qos_profiles": info.qos_profiles,
                    "type_description_hash": info.type_hash},
                "message_count": sum(f.topic_counts.get(info.name, 0) for f in files)})
        return {"rosbag2_bagfile_information": {
            "version": METADATA_VERSION,
            "storage_identifier": STORAGE_ID,
            "duration": {"nanoseconds": end - start},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": count,
            "topics_with_message_count": topics,
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [f.path for f in files],
            "files": [{"path": f.path,
                       "starting_time": {"nanoseconds_since_epoch": f.start_ns},
                       "duration": {"nanoseconds": f.end_ns - f.start_ns},
                       "message_count": f.message_count} for f in files],
            "custom_data": self.custom_data,
            "ros_distro": ROS_DISTRO}}

    def _write_metadata(self) -> None:
        text = yaml.safe_dump(self._metadata(), sort_keys=False, default_flow_style=False)
        target = self.directory / METADATA_FILE
        tmp = self.directory / f".{METADATA_FILE}.tmp"
        with open(tmp, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)


# --------------------------------------------------------------------------- reading

def _split_sort_key(path: Path) -> tuple[int, str]:
    match = _SPLIT_INDEX.search(path.name)
    return (int(match.group(1)) if match else -1, path.name)


def read_metadata(directory: os.PathLike | str) -> dict | None:
    """The rosbag2_bagfile_information mapping, or None when there is no metadata.yaml yet."""
    path = Path(directory) / METADATA_FILE
    if not path.exists():
        return None
    try:
        info = yaml.safe_load(path.read_text())["rosbag2_bagfile_information"]
    except (OSError, yaml.YAMLError, TypeError, KeyError) as err:
        raise BagError(path, f"unreadable rosbag2 metadata: {type(err).__name__}: {err}") \
            from None
    if not isinstance(info, dict):
        raise BagError(path, "rosbag2_bagfile_information is not a mapping")
    _check_metadata_shape(path, info)
    return info


#: metadata fields this module reads, and what each must be where present (rosbag2's own
#: shapes); a wrong type raised TypeError deep in list_splits, which stopped every bag
_METADATA_SHAPES = {"storage_identifier": (str, "a string"),
                    "compression_format": (str, "a string"),
                    "compression_mode": (str, "a string"),
                    "relative_file_paths": (list, "a list of file names"),
                    "files": (list, "a list of mappings"),
                    "message_count": (int, "an integer"),
                    "version": (int, "an integer")}


def _check_metadata_shape(path: Path, info: dict) -> None:
    """BagError naming the metadata file and the field whose value has the wrong shape."""
    for name, (kind, what) in _METADATA_SHAPES.items():
        value = info.get(name)
        if value is None:
            continue
        if not isinstance(value, kind) or isinstance(value, bool):
            raise BagError(path, f"rosbag2_bagfile_information.{name} = {value!r:.80}: must be "
                                 f"{what}")
    for i, name in enumerate(info.get("relative_file_paths") or []):
        if not isinstance(name, str) or not name:
            raise BagError(path, f"rosbag2_bagfile_information.relative_file_paths[{i}] = "
                                 f"{name!r:.80}: must be a file name")
    for i, entry in enumerate(info.get("files") or []):
        if not isinstance(entry, dict) or not isinstance(entry.get("path"), str):
            raise BagError(path, f"rosbag2_bagfile_information.files[{i}] = {entry!r:.80}: "
                                 "must be a mapping with a path")


#: split files of storage or compression this module cannot read (sqlite3, per-file zstd)
_FOREIGN_SPLIT = re.compile(r"\.(db3|mcap\.[A-Za-z0-9]+)$")


def _require_readable_storage(directory: Path, info: dict) -> None:
    """BagError when the metadata says the bag is not plain mcap (it was found by its
    metadata.yaml, and its files were ignored without a word): another storage plugin
    (``-s sqlite3``), whole files compressed (``--compression-mode file``: ``*.mcap.zstd``)
    or each message's data compressed (``--compression-mode message``)."""
    files = [str(p) for p in info.get("relative_file_paths") or []]
    shown = f" ({', '.join(files[:3])}{', ...' if len(files) > 3 else ''})" if files else ""
    storage = info.get("storage_identifier") or STORAGE_ID
    if storage != STORAGE_ID:
        raise BagError(directory, f"storage_identifier {storage!r}{shown}: only "
                                  f"{STORAGE_ID!r} bags can be read (ros2 bag record -s mcap)")
    mode = (info.get("compression_mode") or "").upper()
    compression = info.get("compression_format") or ""
    if mode in ("FILE", "MESSAGE") and compression:
        what = "each split file" if mode == "FILE" else "each message's data"
        raise BagError(directory, f"compression_mode {mode} ({compression}){shown}: {what} is "
                                  "compressed, which cannot be read here; record without "
                                  "--compression-mode (mcap compresses its chunks itself) or "
                                  "convert the bag (ros2 bag convert)")
    for name in files:
        if not name.endswith(".mcap"):
            raise BagError(directory / name, "listed in metadata.yaml but not an .mcap split: "
                                             "cannot be read")


def _being_written(path: Path) -> bool:
    """Whether a live writer has the split: a BagWriter holds its lock, and a writer that
    takes none (``ros2 bag record``, which keeps a chunk in memory until it is full, so its
    open split can sit untouched on disk for minutes) still has the file open. False where
    neither can be seen (no flock here; a writer in another user's or container's
    processes)."""
    try:
        with open(path, "rb") as stream:
            try:
                fcntl.flock(stream.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
            except BlockingIOError:
                return True
            except OSError:
                pass
            else:
                fcntl.flock(stream.fileno(), fcntl.LOCK_UN)
    except OSError:
        return False
    return _open_in_a_process(path)


def _open_in_a_process(path: Path) -> bool:
    """Whether a process we can see (Linux /proc) has ``path`` open."""
    try:
        target = os.stat(path)
        pids = [entry.name for entry in os.scandir("/proc") if entry.name.isdigit()]
    except OSError:
        return False
    for pid in pids:
        try:
            fds = list(os.scandir(f"/proc/{pid}/fd"))
        except OSError:                  # gone meanwhile, or not ours to look at
            continue
        for fd in fds:
            try:
                opened = os.stat(fd.path)
            except OSError:
                continue
            if opened.st_ino == target.st_ino and opened.st_dev == target.st_dev:
                return True
    return False


def list_closed_splits(directory: os.PathLike | str,
                       stale_after_s: float | None = None) -> list[Path]:
    """The bag's finished mcap files, oldest first (``list_splits`` without the flags)."""
    return [path for path, _ in list_splits(directory, stale_after_s)]


def list_splits(directory: os.PathLike | str, stale_after_s: float | None = None,
                notes: list[str] | None = None) -> list[tuple[Path, bool]]:
    """The bag's finished mcap files, oldest first, each with whether it is stale.

    A split is finished when metadata.yaml lists it or a newer split exists (how a running
    ``ros2 bag record`` looks). With ``stale_after_s``, the newest unlisted split also counts,
    flagged stale, once unmodified that long and no live writer has it (``_being_written``:
    its writer died), so the learner reads what a crash left: it ends early, read it with
    ``read_split_safely(..., keep_partial=True)``.

    A metadata.yaml that cannot be read (not YAML, fields of the wrong type) hides no split:
    they are listed as though there were none yet, by file order, and the problem goes to
    ``notes`` (logged when none is given); so do split files of another storage found on
    disk. Metadata that says the bag is not plain mcap raises BagError naming why.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise BagError(directory, "bag directory does not exist")

    def note(text: str) -> None:
        if notes is None:
            logging.getLogger(__name__).warning("%s", text)
        else:
            notes.append(text)

    files = sorted((p for p in directory.iterdir() if p.suffix == ".mcap" and p.is_file()),
                   key=_split_sort_key)
    try:
        info = read_metadata(directory)
    except BagError as err:
        note(f"{err}; its splits are listed by file order instead")
        info = None
    if info is not None:
        _require_readable_storage(directory, info)
    for foreign in sorted(p.name for p in directory.iterdir() if _FOREIGN_SPLIT.search(p.name)):
        note(f"{directory / foreign}: not a plain .mcap split (another storage or a "
             "compressed file): skipped, cannot be read")
    listed = {Path(p).name for p in (info or {}).get("relative_file_paths") or []}
    closed = [(p, False) for i, p in enumerate(files)
              if p.name in listed or i < len(files) - 1]
    if files and files[-1].name not in listed and stale_after_s is not None:
        try:
            age_s = time.time() - files[-1].stat().st_mtime
        except OSError:
            age_s = 0.0
        if age_s >= stale_after_s and not _being_written(files[-1]):
            closed.append((files[-1], True))
    return closed


def bag_directories(root: Path) -> list[Path]:
    """``root`` itself if it is a bag, else its sub-directories that are bags (by name)."""
    if not root.is_dir():
        return []
    if (root / "metadata.yaml").exists() or any(root.glob("*.mcap")):
        return [root]
    return sorted(p for p in root.iterdir()
                  if p.is_dir() and ((p / "metadata.yaml").exists() or any(p.glob("*.mcap"))))


class BagScanner:
    """The splits under ``root`` (a bag, or a directory of bags) not read yet, bag by bag.

    One bag that cannot be listed (another storage, malformed metadata, any error) is
    skipped alone: its problem is kept in ``problems`` (bag -> why) and passed to ``warn``
    when it appears or changes, not on every scan (a learner scans several times a second).
    A bag whose problem is gone (fixed, or deleted) leaves ``problems``.
    """

    def __init__(self, root: os.PathLike | str, stale_after_s: float | None,
                 warn: Callable[[str], None]):
        self.root = Path(root)
        self.stale_after_s = stale_after_s
        self.warn = warn
        self.problems: dict[str, str] = {}

    def new_splits(self, processed: set[str]) -> list[tuple[Path, bool]]:
        """(split, stale) whose resolved path is not in ``processed``; stale: left
        unfinished by a recorder that died (``list_splits``)."""
        splits: list[tuple[Path, bool]] = []
        for directory in bag_directories(self.root):
            notes: list[str] = []
            try:
                splits += list_splits(directory, stale_after_s=self.stale_after_s,
                                      notes=notes)
            except Exception as err:  # noqa: BLE001 - one bag must not stop the others
                kind = "" if isinstance(err, BagError) else f"{type(err).__name__}: "
                notes.append(f"cannot list {directory}, skipped: {kind}{err}")
            problem, key = "; ".join(notes), str(directory)
            if problem and self.problems.get(key) != problem:
                self.warn(problem)
            if problem:
                self.problems[key] = problem
            else:
                self.problems.pop(key, None)
        return [(split, stale) for split, stale in splits
                if str(split.resolve()) not in processed]


def read_messages(mcap_path: os.PathLike | str, topics: Iterable[str] | None = None
                  ) -> Iterator[tuple[str, int, bytes]]:
    """(topic, log_time_ns, cdr) in file order, reading sequentially (no footer needed).

    Chunks are checked (CRC) and decoded whole, so only complete chunks yield messages. A file
    that ends early (killed writer) or is damaged raises BagError naming it, after everything
    before the damage was yielded.
    """
    path = Path(mcap_path)
    wanted = None if topics is None else set(topics)
    try:
        stream = open(path, "rb")
    except OSError as err:
        raise BagError(path, f"cannot open: {err.strerror or err}") from None
    count = 0
    with stream:
        reader = StreamReader(stream, emit_chunks=True, record_size_limit=_MAX_RECORD_BYTES)
        channels: dict[int, Channel] = {}
        try:
            for record in reader.records:
                inner = (breakup_chunk(record, validate_crc=True) if isinstance(record, Chunk)
                         else (record,))
                for rec in inner:
                    if isinstance(rec, Channel):
                        channels[rec.id] = rec
                    elif isinstance(rec, Message):
                        channel = channels.get(rec.channel_id)
                        if channel is None:
                            raise BagError(path, f"message on unknown channel {rec.channel_id}")
                        if wanted is None or channel.topic in wanted:
                            count += 1
                            yield channel.topic, rec.log_time, bytes(rec.data)
        except BagError:
            raise
        except Exception as err:  # EndOfFile, CRC, decompression, struct errors
            reason = str(err) or "unexpected end of file"
            raise BagError(path, f"truncated or corrupt MCAP after {count} messages "
                                 f"({type(err).__name__}: {reason})") from None


def read_split_safely(mcap_path: os.PathLike | str, topics: Iterable[str] | None = None,
                      keep_partial: bool = False
                      ) -> tuple[list[tuple[str, int, bytes]], str | None]:
    """All messages of a split, or ([], warning naming the file) when it is truncated/corrupt.

    With ``keep_partial`` the complete chunks before the damage are returned with the warning
    (crash recovery); the last episode in them may then lack its end record.
    """
    messages: list[tuple[str, int, bytes]] = []
    try:
        for item in read_messages(mcap_path, topics):
            messages.append(item)
    except BagError as err:
        if keep_partial:
            return messages, f"damaged bag file, kept {len(messages)} messages: {err}"
        return [], f"skipping damaged bag file: {err}"
    return messages, None
