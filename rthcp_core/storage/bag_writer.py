"""rosbag2 bags (mcap storage, cdr) written without ROS: the recorder's side of the recording.

The recorder hands ``BagWriter`` raw serialized messages, so the hot path never
deserialises. The on-disk layout is what Jazzy's ``ros2 bag record -s mcap`` produces (a
directory with ``metadata.yaml`` version 9 and ``<dir>_<i>.mcap`` files with ros2msg
schemas), so ``rosbags`` and ``ros2 bag info`` read our bags and the learner reads theirs.

Crash safety: chunks are closed by time (``chunk_duration_s``) and flushed to the OS, so a killed
recorder loses at most about one chunk; ``metadata.yaml`` is replaced atomically whenever a split
closes, so it always describes complete files only. Each open split holds an exclusive
``flock``, so a reader tells a split still being written from one a crashed writer left.
"""
from __future__ import annotations

import fcntl
import math
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np
import yaml
from mcap.writer import CompressionType, Writer

from rthcp_core.storage.bag_reader import METADATA_FILE, STORAGE_ID, BagError
from rthcp_core.storage.cdr import message_definition, require_type, type_description_hash
from rthcp_core.validation import InvalidInput

ROS_DISTRO = "jazzy"
METADATA_VERSION = 9
SERIALIZATION_FORMAT = "cdr"
SCHEMA_ENCODING = "ros2msg"
MCAP_PROFILE = "ros2"
LIBRARY = "rthcp_core.storage.bag_writer (mcap-python)"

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
        require_type(type_name)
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
