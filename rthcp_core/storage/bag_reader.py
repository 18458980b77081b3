"""rosbag2 bags (mcap storage, cdr) read without ROS: the learner's side of the recording.

A bag is what Jazzy's ``ros2 bag record -s mcap`` produces, or ``bag_writer.BagWriter``: a
directory with ``metadata.yaml`` (version 9) and ``<dir>_<i>.mcap`` split files. Only
finished splits are read (``list_splits``): those the metadata lists, those a newer split
follows, and, for crash recovery, the newest unlisted one once no live writer has it and it
has not changed for a while. A split is read sequentially, chunk by chunk with each chunk's
CRC checked, so no footer is needed and a file a killed writer cut short yields its
complete chunks (``read_messages``, ``read_split_safely``). ``BagScanner`` walks a directory
of bags for the splits not read yet, one unreadable bag never stopping the others.
"""
from __future__ import annotations

import fcntl
import logging
import os
import re
import time
from pathlib import Path
from typing import Callable, Iterable, Iterator

import yaml
from mcap.records import Channel, Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk

METADATA_FILE = "metadata.yaml"
STORAGE_ID = "mcap"

_SPLIT_INDEX = re.compile(r"_(\d+)\.mcap$")
_MAX_RECORD_BYTES = 1 << 30


class BagError(RuntimeError):
    """A bag that cannot be written or read as asked; ``path`` names the file or directory."""

    def __init__(self, path: os.PathLike | str, reason: str):
        self.path = Path(path)
        super().__init__(f"{self.path}: {reason}")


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