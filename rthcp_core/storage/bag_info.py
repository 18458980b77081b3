"""`rthcp bag info`: what ``ros2 bag info`` prints about a bag, without ROS.

A bag is a directory with ``metadata.yaml`` (rosbag2, version 9 from Jazzy's ``ros2 bag
record`` or ``BagWriter``; older versions read as far as their fields go) and its mcap splits,
a directory of mcap splits without metadata (a recorder killed before it wrote one), or one
``.mcap`` file. With metadata the summary comes from it, as ``ros2 bag info`` does, after a
check that every listed split is there and closed (ends with the MCAP magic): a bag a killed
writer cut short is reported, not summarised as if whole. Without metadata every split is
read through (CRC checked), so a damaged one is named with how far it could be read.

``bag_messages`` yields a summarised bag's messages split by split, each split in log-time
order: what ``rthcp bag play`` publishes.
"""
from __future__ import annotations

import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

import yaml
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from rthcp_core.storage.bag_reader import (METADATA_FILE, STORAGE_ID, BagError, read_messages,
                                           read_metadata)

#: the last bytes of a closed MCAP file (the footer is followed by the magic again)
MCAP_MAGIC = b"\x89MCAP0\r\n"
#: the column the values of ``ros2 bag info`` start at
LABEL_WIDTH = 19

_SPLIT_INDEX = re.compile(r"_(\d+)\.mcap$")
_MAX_RECORD_BYTES = 1 << 30

# integer QoS policies, as rosbag2 before version 9 stored them (rmw's enum values)
_HISTORY = {0: "system_default", 1: "keep_last", 2: "keep_all", 3: "unknown"}
_RELIABILITY = {0: "system_default", 1: "reliable", 2: "best_effort", 3: "unknown",
                4: "best_available"}
_DURABILITY = {0: "system_default", 1: "transient_local", 2: "volatile", 3: "unknown",
               4: "best_available"}
_LIVELINESS = {0: "system_default", 1: "automatic", 2: "manual_by_node", 3: "manual_by_topic",
               4: "unknown", 5: "best_available"}
_POLICIES = {"history": _HISTORY, "reliability": _RELIABILITY, "durability": _DURABILITY,
             "liveliness": _LIVELINESS}


@dataclass(frozen=True)
class TopicSummary:
    """One topic of a bag: what ``ros2 bag info`` lists, and the QoS its publishers offered
    (``offered_qos_profiles``, policies by name: ``{"reliability": "reliable", ...}``)."""

    name: str
    type: str
    message_count: int
    serialization_format: str = "cdr"
    offered_qos_profiles: tuple[dict[str, Any], ...] = ()


@dataclass(frozen=True)
class BagSummary:
    """A bag as ``ros2 bag info`` reports it; ``files`` are the splits, oldest first.

    ``from_metadata`` tells whether the figures come from metadata.yaml (False: from reading
    every split)."""

    path: Path
    files: tuple[Path, ...]
    size_bytes: int
    storage_id: str
    ros_distro: str
    start_ns: int
    duration_ns: int
    message_count: int
    topics: tuple[TopicSummary, ...] = field(default_factory=tuple)
    from_metadata: bool = True
    version: int | None = None

    @property
    def end_ns(self) -> int:
        return self.start_ns + self.duration_ns

    def topic(self, name: str) -> TopicSummary | None:
        return next((t for t in self.topics if t.name == name), None)


# --------------------------------------------------------------------------- QoS

def normalize_qos_profiles(value: Any, where: os.PathLike | str = "<metadata>"
                           ) -> tuple[dict[str, Any], ...]:
    """``offered_qos_profiles`` as a tuple of mappings with policy names.

    Version 9 stores a YAML list with names (``reliability: reliable``); earlier versions a
    YAML text of that list with rmw's integers (``reliability: 1``); an empty string or
    None means none were recorded. BagError naming ``where`` when it is neither.
    """
    if value is None or (isinstance(value, str) and not value.strip()):
        return ()
    if isinstance(value, str):
        try:
            value = yaml.safe_load(value)
        except yaml.YAMLError as err:
            raise BagError(where, f"offered_qos_profiles is not YAML: {err}") from None
    if not isinstance(value, list) or not all(isinstance(p, dict) for p in value):
        raise BagError(where, f"offered_qos_profiles = {value!r:.80}: must be a list of "
                              "mappings")
    profiles = []
    for profile in value:
        named = dict(profile)
        for key, names in _POLICIES.items():
            policy = named.get(key)
            if isinstance(policy, int) and not isinstance(policy, bool):
                named[key] = names.get(policy, "unknown")
            elif isinstance(policy, str):
                named[key] = policy.lower()
        profiles.append(named)
    return tuple(profiles)


# --------------------------------------------------------------------------- reading

def _split_key(path: Path) -> tuple[int, str]:
    match = _SPLIT_INDEX.search(path.name)
    return (int(match.group(1)) if match else -1, path.name)


def _require_closed(path: Path) -> None:
    """BagError unless ``path`` exists and ends with the MCAP magic (a closed file)."""
    try:
        with open(path, "rb") as stream:
            stream.seek(0, os.SEEK_END)
            size = stream.tell()
            stream.seek(max(0, size - len(MCAP_MAGIC)))
            tail = stream.read()
    except FileNotFoundError:
        raise BagError(path, "listed in metadata.yaml but missing") from None
    except OSError as err:
        raise BagError(path, f"cannot open: {err.strerror or err}") from None
    if tail != MCAP_MAGIC:
        raise BagError(path, f"truncated MCAP ({size} bytes, no closing magic): its writer "
                             "did not close it")


def _int_field(info: dict, path: Path, *keys: str) -> int:
    """``info[keys[0]][keys[1]]...`` as an int (0 where absent); BagError naming it if it is
    not an integer."""
    value: Any = info
    for key in keys:
        value = value.get(key) if isinstance(value, dict) else None
    if value is None:
        return 0
    if isinstance(value, bool) or not isinstance(value, int):
        raise BagError(path, f"rosbag2_bagfile_information.{'.'.join(keys)} = {value!r:.80}: "
                             "must be an integer")
    return value


def _from_metadata(directory: Path, info: dict) -> BagSummary:
    meta_path = directory / METADATA_FILE
    storage = info.get("storage_identifier") or STORAGE_ID
    files = tuple(directory / name for name in info.get("relative_file_paths") or [])
    for path in files:
        if storage == STORAGE_ID:
            _require_closed(path)
        elif not path.exists():
            raise BagError(path, "listed in metadata.yaml but missing")
    topics = []
    entries = info.get("topics_with_message_count") or []
    if not isinstance(entries, list):
        raise BagError(meta_path, "rosbag2_bagfile_information.topics_with_message_count: "
                                  "must be a list")
    for i, entry in enumerate(entries):
        meta = entry.get("topic_metadata") if isinstance(entry, dict) else None
        where = f"rosbag2_bagfile_information.topics_with_message_count[{i}]"
        if not (isinstance(meta, dict) and isinstance(meta.get("name"), str)
                and isinstance(meta.get("type"), str)):
            raise BagError(meta_path, f"{where} = {entry!r:.80}: must have a topic_metadata "
                                      "with a name and a type")
        topics.append(TopicSummary(
            name=meta["name"], type=meta["type"],
            message_count=_int_field(entry, meta_path, "message_count"),
            serialization_format=str(meta.get("serialization_format") or "cdr"),
            offered_qos_profiles=normalize_qos_profiles(meta.get("offered_qos_profiles"),
                                                        meta_path)))
    return BagSummary(
        path=directory, files=files,
        size_bytes=sum(p.stat().st_size for p in files if p.exists()),
        storage_id=storage, ros_distro=str(info.get("ros_distro") or ""),
        start_ns=_int_field(info, meta_path, "starting_time", "nanoseconds_since_epoch"),
        duration_ns=_int_field(info, meta_path, "duration", "nanoseconds"),
        message_count=_int_field(info, meta_path, "message_count"), topics=tuple(topics),
        from_metadata=True, version=_int_field(info, meta_path, "version") or None)


@dataclass
class _SplitScan:
    channels: dict[int, tuple[str, str, str, str]] = field(default_factory=dict)
    counts: dict[int, int] = field(default_factory=dict)
    start_ns: int | None = None
    end_ns: int | None = None
    ros_distro: str = ""


def _scan_split(path: Path) -> _SplitScan:
    """Every record of one split, chunks CRC-checked: its channels (topic, type, encoding,
    offered QoS text), message counts and time range; BagError naming it where it ends early
    or is damaged."""
    scan = _SplitScan()
    schemas: dict[int, str] = {}
    count = 0
    try:
        stream = open(path, "rb")
    except OSError as err:
        raise BagError(path, f"cannot open: {err.strerror or err}") from None
    with stream:
        reader = StreamReader(stream, emit_chunks=True, record_size_limit=_MAX_RECORD_BYTES)
        try:
            for record in reader.records:
                inner = (breakup_chunk(record, validate_crc=True) if isinstance(record, Chunk)
                         else (record,))
                for rec in inner:
                    if isinstance(rec, Schema):
                        schemas[rec.id] = rec.name
                    elif isinstance(rec, Channel):
                        scan.channels[rec.id] = (rec.topic, schemas.get(rec.schema_id, ""),
                                                 rec.message_encoding,
                                                 rec.metadata.get("offered_qos_profiles", ""))
                    elif isinstance(rec, Message):
                        count += 1
                        scan.counts[rec.channel_id] = scan.counts.get(rec.channel_id, 0) + 1
                        t = rec.log_time
                        scan.start_ns = t if scan.start_ns is None else min(scan.start_ns, t)
                        scan.end_ns = t if scan.end_ns is None else max(scan.end_ns, t)
                    elif isinstance(rec, Metadata) and rec.name == "rosbag2":
                        scan.ros_distro = rec.metadata.get("ROS_DISTRO", scan.ros_distro)
        except Exception as err:  # EndOfFile, CRC, decompression, struct errors
            reason = str(err) or "unexpected end of file"
            raise BagError(path, f"truncated or corrupt MCAP after {count} messages "
                                 f"({type(err).__name__}: {reason})") from None
    return scan


def _from_scan(path: Path, files: list[Path]) -> BagSummary:
    topics: dict[str, dict[str, Any]] = {}
    start = end = None
    distro = ""
    for split in files:
        scan = _scan_split(split)
        distro = distro or scan.ros_distro
        for channel_id, (topic, type_name, encoding, qos) in scan.channels.items():
            entry = topics.setdefault(topic, {"type": type_name, "format": encoding,
                                              "qos": normalize_qos_profiles(qos, split),
                                              "count": 0})
            entry["count"] += scan.counts.get(channel_id, 0)
        if scan.start_ns is not None:
            start = scan.start_ns if start is None else min(start, scan.start_ns)
            end = scan.end_ns if end is None else max(end, scan.end_ns)
    summaries = tuple(TopicSummary(name, e["type"], e["count"], e["format"] or "cdr", e["qos"])
                      for name, e in topics.items())
    return BagSummary(path=path, files=tuple(files),
                      size_bytes=sum(p.stat().st_size for p in files), storage_id=STORAGE_ID,
                      ros_distro=distro, start_ns=start or 0,
                      duration_ns=0 if start is None else end - start,
                      message_count=sum(t.message_count for t in summaries), topics=summaries,
                      from_metadata=False)


def bag_info(path: os.PathLike | str) -> BagSummary:
    """The summary of the bag at ``path`` (a bag directory, its metadata.yaml, or one .mcap
    file); BagError naming the bag or the file at fault when it cannot be summarised."""
    path = Path(path)
    if path.is_file() and path.name == METADATA_FILE:
        path = path.parent
    if path.is_file():
        if path.suffix != ".mcap":
            raise BagError(path, "not a bag: expected a bag directory or an .mcap file")
        return _from_scan(path, [path])
    if not path.is_dir():
        raise BagError(path, "no such bag (expected a bag directory or an .mcap file)")
    info = read_metadata(path)
    if info is not None:
        return _from_metadata(path, info)
    files = sorted((p for p in path.iterdir() if p.suffix == ".mcap" and p.is_file()),
                   key=_split_key)
    if not files:
        raise BagError(path, f"not a bag: no {METADATA_FILE} and no .mcap files")
    return _from_scan(path, files)


def bag_messages(summary: BagSummary, topics: Iterable[str] | None = None
                 ) -> Iterator[tuple[str, int, bytes]]:
    """(topic, log_time_ns, cdr) of ``summary``'s mcap splits in order, each split sorted by
    log time (a recorder writes in arrival order, which a busy writer thread can shuffle by
    a little); BagError naming a split that turns out damaged, after the messages before
    it. A split is held in memory while it plays: splits are an episode or a time slice."""
    if summary.storage_id != STORAGE_ID:
        raise BagError(summary.path, f"storage_identifier {summary.storage_id!r}: only "
                                     f"{STORAGE_ID!r} bags can be read")
    wanted = None if topics is None else list(topics)
    for split in summary.files:
        messages = list(read_messages(split, wanted))
        messages.sort(key=lambda item: item[1])
        yield from messages


# --------------------------------------------------------------------------- formatting

def format_size(size_bytes: int) -> str:
    """Bytes as rosbag2 prints them: ``512 B``, ``16.6 KiB``, ``3.0 MiB``."""
    size = float(size_bytes)
    units = ("B", "KiB", "MiB", "GiB", "TiB")
    index = 0
    while size >= 1024 and index < len(units) - 1:
        size /= 1024
        index += 1
    return f"{size:.0f} B" if index == 0 else f"{size:.1f} {units[index]}"


def format_duration(duration_ns: int) -> str:
    """``12.345678901s``: seconds with all nine digits of nanoseconds."""
    sec, nsec = divmod(int(duration_ns), 1_000_000_000)
    return f"{sec}.{nsec:09d}s"


def format_stamp(stamp_ns: int) -> str:
    """``Sep  7 2026 15:38:35.549414706 (1788763115.549414706)``: local time, then epoch."""
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    local = time.strftime("%b %e %Y %H:%M:%S", time.localtime(sec))
    return f"{local}.{nsec:09d} ({sec}.{nsec:09d})"


def _row(label: str, value: Any) -> str:
    return f"{label:<{LABEL_WIDTH - 1}} {value}".rstrip()


def format_bag_info(summary: BagSummary) -> str:
    """The text ``ros2 bag info`` prints: one ``Label: value`` row each, values from column
    19, more files and topics on rows of their own under the first."""
    names = [p.name for p in summary.files]
    lines = [_row("Files:", names[0] if names else "")]
    lines += [" " * LABEL_WIDTH + name for name in names[1:]]
    lines += [_row("Bag size:", format_size(summary.size_bytes)),
              _row("Storage id:", summary.storage_id),
              _row("ROS Distro:", summary.ros_distro),
              _row("Duration:", format_duration(summary.duration_ns)),
              _row("Start:", format_stamp(summary.start_ns)),
              _row("End:", format_stamp(summary.end_ns)),
              _row("Messages:", summary.message_count)]
    topics = [f"Topic: {t.name} | Type: {t.type} | Count: {t.message_count} | "
              f"Serialization Format: {t.serialization_format}" for t in summary.topics]
    lines.append(_row("Topic information:", topics[0] if topics else ""))
    lines += [" " * LABEL_WIDTH + line for line in topics[1:]]
    return "\n".join(lines)
