"""rosbag2 bags read by rthcp_core.storage.bag_reader: only finished splits are listed (a
live writer's never, a crashed one's once stale), damaged files are reported by name after
their complete chunks, and malformed or foreign bags are named without hiding the others."""
import os
import re
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import yaml
from mcap.reader import make_reader

from rthcp_core.storage import bag_reader
from rthcp_core.storage.bag_reader import (BagError, BagScanner, list_closed_splits, list_splits,
                                           read_messages, read_metadata, read_split_safely)
from rthcp_core.storage.bag_writer import BagWriter

from bag_helpers import JS, REPO, T0_NS, joint_state, topics, write_episode


def test_truncated_final_file_is_reported_and_earlier_splits_still_read(tmp_path):
    directory = tmp_path / "cut"
    writer = BagWriter(directory, topics(), split_on_episode=True, chunk_duration_s=0.2)
    first = write_episode(writer, 30, episode=0)
    writer.new_split()
    write_episode(writer, 30, episode=1, first_tick=30)
    writer.close()
    good, last = list_closed_splits(directory)
    data = last.read_bytes()
    last.write_bytes(data[: len(data) // 2])  # cuts through a chunk, footer gone

    messages, warning = read_split_safely(good)
    assert warning is None and messages == first
    messages, warning = read_split_safely(last)
    assert messages == [] and str(last) in warning and "truncated or corrupt" in warning
    partial, warning = read_split_safely(last, keep_partial=True)
    assert str(last) in warning and 0 < len(partial) < 62
    with pytest.raises(BagError, match="cut_1.mcap"):
        list(read_messages(last))
    # a flipped byte inside a chunk is caught by the chunk CRC, not decoded into garbage
    with open(good, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[0]
    corrupt = bytearray(good.read_bytes())
    corrupt[chunk.chunk_start_offset + chunk.chunk_length - 10] ^= 0xFF  # inside its data
    good.write_bytes(bytes(corrupt))
    messages, warning = read_split_safely(good)
    assert messages == [] and str(good) in warning



def test_list_closed_splits_on_a_ros2_bag_record_layout(tmp_path):
    directory = tmp_path / "rec"
    directory.mkdir()
    for i in (0, 1, 10, 2):
        (directory / f"rec_{i}.mcap").write_bytes(b"")
    (directory / "notes.txt").write_text("x")
    # no metadata.yaml until `ros2 bag record` stops: all but the newest split are finished
    assert [p.name for p in list_closed_splits(directory)] == ["rec_0.mcap", "rec_1.mcap",
                                                               "rec_2.mcap"]
    with pytest.raises(BagError, match="does not exist"):
        list_closed_splits(tmp_path / "missing")



LIVE_SCRIPT = textwrap.dedent("""
    import sys, time
    from rthcp_core.storage.bag_writer import BagWriter
    from rthcp_core.storage.cdr import encode_joint_state
    writer = BagWriter(sys.argv[1], {"/furuta/joint_states": "sensor_msgs/msg/JointState"})
    t = 1_700_000_000_000_000_000
    writer.write("/furuta/joint_states", encode_joint_state(t, ["rotor", "pendulum"],
                 [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]), t)
    writer.flush_if_due(t + 2_000_000_000)
    print("written", flush=True)
    time.sleep(60)   # a live recorder with nothing to record: its split stops changing
""")


def test_a_quiet_split_of_a_live_writer_is_never_stale_a_killed_ones_is(tmp_path):
    """Age alone cannot tell a dead writer from a live one that has nothing to write; the
    learner must never read a split that is still growing (it would miss the rest)."""
    directory = tmp_path / "live"
    proc = subprocess.Popen([sys.executable, "-c", LIVE_SCRIPT, str(directory)],
                            stdout=subprocess.PIPE, text=True, cwd=REPO,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        assert proc.stdout.readline().strip() == "written"
        (path,) = directory.glob("*.mcap")
        old = time.time() - 3600
        os.utime(path, (old, old))
        assert list_splits(directory, stale_after_s=1.0) == []   # locked by its writer
    finally:
        proc.kill()
        proc.wait()
    assert list_splits(directory, stale_after_s=1.0) == [(path, True)]
    assert list_splits(directory) == []
    messages, warning = read_split_safely(path, keep_partial=True)
    assert len(messages) == 1 and warning is not None


def test_an_open_split_in_this_process_is_not_stale_either(tmp_path):
    writer = BagWriter(tmp_path / "own", topics(), chunk_duration_s=1.0)
    writer.write(JS, joint_state(0), T0_NS)
    writer.flush_if_due(T0_NS + 2 * 10**9)
    path = writer.current_file
    assert list_splits(tmp_path / "own", stale_after_s=0.0) == []
    writer.close()
    assert list_splits(tmp_path / "own", stale_after_s=0.0) == [(path, False)]   # listed


def test_an_open_split_of_a_writer_that_takes_no_lock_is_not_stale(tmp_path):
    """``ros2 bag record`` takes no lock and keeps a chunk in memory until it is full: its
    open split can sit untouched for minutes. While some process has it open it is not a
    crashed recorder's; once closed (and still unlisted) it is."""
    directory = tmp_path / "foreign"
    directory.mkdir()
    path = directory / "foreign_0.mcap"
    stream = open(path, "wb")
    try:
        stream.write(b"\x89MCAP0\r\n")
        stream.flush()
        old = time.time() - 3600
        os.utime(path, (old, old))
        assert list_splits(directory, stale_after_s=1.0) == []
    finally:
        stream.close()
    os.utime(path, (old, old))
    assert list_splits(directory, stale_after_s=1.0) == [(path, True)]


def _bag_with_metadata(directory, change):
    with BagWriter(directory, topics(), split_on_episode=True) as writer:
        write_episode(writer, 5)
        writer.new_split()
        write_episode(writer, 5, episode=1, first_tick=5)
    meta = yaml.safe_load((directory / "metadata.yaml").read_text())
    change(meta["rosbag2_bagfile_information"])
    (directory / "metadata.yaml").write_text(yaml.safe_dump(meta))
    return sorted(directory.glob("*.mcap"))


@pytest.mark.parametrize("field, value, message", [
    ("relative_file_paths", 5, r"relative_file_paths = 5: must be a list of file names"),
    ("relative_file_paths", [1, 2], r"relative_file_paths\[0\] = 1: must be a file name"),
    ("files", {"path": "x"}, r"files = \{'path': 'x'\}: must be a list"),
    ("storage_identifier", 3, r"storage_identifier = 3: must be a string"),
])
def test_metadata_of_the_wrong_shape_is_a_bag_error_and_hides_no_split(tmp_path, field, value,
                                                                       message):
    """relative_file_paths: 5 raised TypeError in list_splits; the learner caught only
    BagError, so that one bag stopped every bag from being read."""
    directory = tmp_path / "bad"
    splits = _bag_with_metadata(directory, lambda info: info.__setitem__(field, value))
    with pytest.raises(BagError, match=message) as raised:
        read_metadata(directory)
    assert "metadata.yaml" in str(raised.value)
    notes = []
    # listed as though no metadata were written yet: all but the newest, that one when stale
    assert list_splits(directory, notes=notes) == [(splits[0], False)]
    assert list_splits(directory, stale_after_s=0.0) == [(splits[0], False), (splits[1], True)]
    assert len(notes) == 1 and re.search(message, notes[0]) and "file order" in notes[0]


def test_metadata_that_is_not_yaml_hides_no_split(tmp_path):
    directory = tmp_path / "broken"
    splits = _bag_with_metadata(directory, lambda info: None)
    (directory / "metadata.yaml").write_text("rosbag2_bagfile_information: {version: 9\n")
    notes = []
    assert list_splits(directory, stale_after_s=0.0, notes=notes) == [(splits[0], False),
                                                                      (splits[1], True)]
    assert "unreadable rosbag2 metadata" in notes[0]


@pytest.mark.parametrize("change, message", [
    (lambda info: info.update(compression_format="zstd", compression_mode="FILE",
                              relative_file_paths=[p + ".zstd"
                                                   for p in info["relative_file_paths"]]),
     r"compression_mode FILE \(zstd\) \(foreign_0.mcap.zstd, foreign_1.mcap.zstd\): each "
     r"split file is compressed"),
    (lambda info: info.update(compression_format="zstd", compression_mode="MESSAGE"),
     r"compression_mode MESSAGE \(zstd\).*each message's data is compressed"),
    (lambda info: info.update(storage_identifier="sqlite3", relative_file_paths=["x_0.db3"]),
     r"storage_identifier 'sqlite3' \(x_0.db3\): only 'mcap' bags can be read"),
    (lambda info: info.update(relative_file_paths=["x_0.bin"]),
     r"x_0.bin: listed in metadata.yaml but not an .mcap split"),
])
def test_a_bag_of_another_storage_or_compression_is_refused_saying_why(tmp_path, change,
                                                                      message):
    """Found by its metadata.yaml, it yielded no split and no word: every recorded
    transition ignored with the learner's diagnostics OK."""
    directory = tmp_path / "foreign"
    _bag_with_metadata(directory, change)
    with pytest.raises(BagError, match=message):
        list_splits(directory)


def test_split_files_of_another_storage_on_disk_are_noted_by_name(tmp_path):
    directory = tmp_path / "rec"
    directory.mkdir()
    for name in ("rec_0.mcap.zstd", "rec_1.db3", "rec_2.mcap", "rec_3.mcap"):
        (directory / name).write_bytes(b"")
    notes = []
    assert list_splits(directory, notes=notes) == [(directory / "rec_2.mcap", False)]
    assert len(notes) == 2 and "rec_0.mcap.zstd: not a plain .mcap split" in notes[0] \
        and "rec_1.db3" in notes[1]


def _two_split_bag(directory: Path, episode0: int = 0) -> None:
    with BagWriter(directory, topics(), split_on_episode=True) as writer:
        for episode in (episode0, episode0 + 1):
            writer.new_split()
            write_episode(writer, 5, episode=episode, first_tick=10 * episode)


def test_one_bag_that_cannot_be_listed_stops_no_other(tmp_path, monkeypatch):
    """relative_file_paths: 5 in one bag's metadata raised TypeError out of list_splits; the
    learner caught only BagError, logged it three times a second, and read no bag at all."""
    _two_split_bag(tmp_path / "a_good")
    _two_split_bag(tmp_path / "b_bad", episode0=2)
    real = bag_reader.list_splits

    def list_splits(directory, **kwargs):
        if Path(directory).name == "b_bad":
            raise TypeError("'int' object is not iterable")
        return real(directory, **kwargs)

    monkeypatch.setattr(bag_reader, "list_splits", list_splits)
    warnings: list[str] = []
    scanner = BagScanner(tmp_path, 3600.0, warnings.append)
    for _ in range(3):                                  # three polls
        splits = scanner.new_splits(processed=set())
    assert [s.name for s, _ in splits] == ["a_good_0.mcap", "a_good_1.mcap"]
    assert list(scanner.problems) == [str(tmp_path / "b_bad")]
    assert len(warnings) == 1 and "b_bad, skipped: TypeError: 'int' object is not iterable" \
        in warnings[0]
    read = {str(splits[0][0].resolve())}
    assert [s.name for s, _ in scanner.new_splits(processed=read)] == ["a_good_1.mcap"]


def test_a_bag_of_another_compression_is_counted_and_named_until_it_is_gone(tmp_path):
    _two_split_bag(tmp_path / "a_good")
    foreign = tmp_path / "b_zstd"
    _two_split_bag(foreign, episode0=2)
    meta = yaml.safe_load((foreign / "metadata.yaml").read_text())
    meta["rosbag2_bagfile_information"].update(compression_format="zstd",
                                               compression_mode="FILE")
    (foreign / "metadata.yaml").write_text(yaml.safe_dump(meta))
    warnings: list[str] = []
    scanner = BagScanner(tmp_path, 3600.0, warnings.append)
    assert len(scanner.new_splits(processed=set())) == 2
    assert len(scanner.problems) == 1 and "compression_mode FILE (zstd)" in warnings[0]
    (foreign / "metadata.yaml").unlink()              # fixed (or gone): no longer counted
    scanner.new_splits(processed=set())
    assert scanner.problems == {}
