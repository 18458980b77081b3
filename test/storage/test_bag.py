"""rosbag2 bags written by rthcp_core.storage.bag: read back by rosbags (an independent reader), split,
crash-tolerant, and readable by the learner's helpers."""
import os
import re
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from rosbags.interfaces import MessageDefinitionFormat
from rosbags.rosbag2 import Reader

from rthcp_core.storage import bag
from rthcp_core.storage.bag import (EPISODE_TOPIC, BagError, BagWriter, JointStateFrame,
                            decode, decode_episode_event, decode_joint_state, encode,
                            encode_episode_event, encode_joint_state, list_closed_splits,
                            list_splits, message, qos_profile_yaml, read_messages,
                            read_split_safely)
from rthcp_core.messages import EpisodeEvent
from rthcp_core.validation import InvalidInput

JS = "/furuta/joint_states"
CMD = "/furuta/command"
PERIOD_NS = 20_000_000
T0_NS = 1_700_000_000_000_000_000
REPO = Path(__file__).resolve().parents[2]


def topics():
    return {JS: ("sensor_msgs/msg/JointState", qos_profile_yaml("best_effort", depth=5)),
            EPISODE_TOPIC: (bag.EPISODE_TYPE, qos_profile_yaml("reliable", "transient_local")),
            CMD: ("std_msgs/msg/Float64MultiArray", None)}


def joint_state(k: int) -> bytes:
    rng = np.random.default_rng(k)
    return encode_joint_state(T0_NS + k * PERIOD_NS, ["rotor", "pendulum"], rng.normal(size=2),
                              rng.normal(size=2), [0.1 * k, 0.0])


def command(volts: float) -> bytes:
    store = bag.typestore()
    layout = store.types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
    return encode("std_msgs/msg/Float64MultiArray",
                  message("std_msgs/msg/Float64MultiArray", layout=layout,
                          data=np.array([volts])))


def write_episode(writer: BagWriter, ticks: int, episode: int = 0, first_tick: int = 0):
    """Record one episode as the graph would; returns every (topic, t, data) written."""
    written = []

    def put(topic, data, t):
        writer.write(topic, data, t)
        written.append((topic, t, data))

    t_start = T0_NS + first_tick * PERIOD_NS
    put(EPISODE_TOPIC, encode_episode_event(EpisodeEvent("start", episode, first_tick, t_start)),
        t_start)
    for k in range(first_tick, first_tick + ticks):
        t = T0_NS + k * PERIOD_NS
        put(JS, joint_state(k), t)
        put(CMD, command(0.01 * k), t + 1000)
    t_end = T0_NS + (first_tick + ticks - 1) * PERIOD_NS
    put(EPISODE_TOPIC, encode_episode_event(
        EpisodeEvent("end", episode, first_tick + ticks - 1, t_end, terminated=True)), t_end + 2000)
    return written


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


def test_rosbags_reads_every_message_with_types_and_definitions(tmp_path):
    directory = tmp_path / "run"
    with BagWriter(directory, topics()) as writer:
        written = write_episode(writer, 60)
    assert writer.messages_written == len(written) == 122

    with Reader(directory) as reader:
        assert reader.message_count == len(written)
        conns = {c.topic: c for c in reader.connections}
        assert set(conns) == {JS, EPISODE_TOPIC, CMD}
        for name, (type_name, _) in topics().items():
            conn = conns[name]
            assert conn.msgtype == type_name
            assert conn.msgdef.format == MessageDefinitionFormat.MSG
            assert conn.msgdef.data == bag.message_definition(type_name)
            assert conn.digest == bag.type_description_hash(type_name)
        assert conns[JS].msgcount == 60 and conns[EPISODE_TOPIC].msgcount == 2
        assert "MSG: std_msgs/Header" in conns[JS].msgdef.data
        got = [(c.topic, t, bytes(d)) for c, t, d in reader.messages()]
        assert reader.ros_distro == "jazzy"
    assert sorted(got, key=lambda m: m[1]) == sorted(written, key=lambda m: m[1])
    # the independent reader's typestore decodes our CDR the same way
    store = bag.typestore()
    first_js = next(d for tp, _, d in got if tp == JS)
    assert list(store.deserialize_cdr(first_js, "sensor_msgs/msg/JointState").name) == \
        ["rotor", "pendulum"]
    # the mcap reference reader sees the ros2 profile, ros2msg schemas and cdr channels
    (split,) = list_closed_splits(directory)
    with open(split, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert {s.name: s.encoding for s in summary.schemas.values()} == {
            t: "ros2msg" for t, _ in topics().values()}
        for channel in summary.channels.values():
            assert channel.message_encoding == "cdr"
            assert set(channel.metadata) == {"offered_qos_profiles", "topic_type_hash"}
        assert summary.statistics.message_count == len(written)
        assert sum(1 for _ in reader.iter_messages()) == len(written)
    # and our own sequential reader returns exactly the file contents too
    assert sorted(read_messages(split), key=lambda m: m[1]) == sorted(written,
                                                                      key=lambda m: m[1])
    assert [m for m in read_messages(split, [EPISODE_TOPIC])] == \
        [m for m in written if m[0] == EPISODE_TOPIC]


def test_metadata_has_what_ros2_bag_info_reads(tmp_path):
    directory = tmp_path / "info_bag"
    with BagWriter(directory, topics(), custom_data={"run": "test"}) as writer:
        write_episode(writer, 10)
    info = yaml.safe_load((directory / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    for key in ("version", "storage_identifier", "duration", "starting_time", "message_count",
                "topics_with_message_count", "compression_format", "compression_mode",
                "relative_file_paths", "files", "custom_data", "ros_distro"):
        assert key in info, key
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    assert info["ros_distro"] == "jazzy" and info["custom_data"] == {"run": "test"}
    assert info["relative_file_paths"] == ["info_bag_0.mcap"]
    assert (directory / "info_bag_0.mcap").is_file()
    assert info["message_count"] == 22
    assert info["starting_time"]["nanoseconds_since_epoch"] == T0_NS
    assert info["duration"]["nanoseconds"] == 9 * PERIOD_NS + 2000
    (file_info,) = info["files"]
    assert file_info["path"] == "info_bag_0.mcap" and file_info["message_count"] == 22
    assert set(file_info) == {"path", "starting_time", "duration", "message_count"}
    by_name = {t["topic_metadata"]["name"]: t for t in info["topics_with_message_count"]}
    js = by_name[JS]
    assert js["message_count"] == 10
    assert set(js["topic_metadata"]) == {"name", "type", "serialization_format",
                                         "offered_qos_profiles", "type_description_hash"}
    assert js["topic_metadata"]["serialization_format"] == "cdr"
    assert js["topic_metadata"]["type_description_hash"].startswith("RIHS01_")
    (qos,) = js["topic_metadata"]["offered_qos_profiles"]  # v9: a list, enums as strings
    assert qos["reliability"] == "best_effort" and qos["history"] == "keep_last"
    assert qos["depth"] == 5 and qos["deadline"] == bag.INFINITE_DURATION
    assert by_name[CMD]["topic_metadata"]["offered_qos_profiles"] == []
    assert not (directory / ".metadata.yaml.tmp").exists()


def test_split_by_duration_lists_every_file(tmp_path):
    directory = tmp_path / "long"
    writer = BagWriter(directory, topics(), max_bag_duration_s=1.0)
    written = []
    for k in range(175):  # 3.5 s at 50 Hz
        writer.write(JS, joint_state(k), T0_NS + k * PERIOD_NS)
        written.append((JS, T0_NS + k * PERIOD_NS, joint_state(k)))
    writer.close()
    info = yaml.safe_load((directory / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    names = [f"long_{i}.mcap" for i in range(4)]
    assert info["relative_file_paths"] == names
    assert [f["message_count"] for f in info["files"]] == [50, 50, 50, 25]
    assert all(f["duration"]["nanoseconds"] < 1_000_000_000 for f in info["files"])
    assert sorted(p.name for p in directory.glob("*.mcap")) == names
    assert [p.name for p in list_closed_splits(directory)] == names
    with Reader(directory) as reader:
        assert [(c.topic, t, bytes(d)) for c, t, d in reader.messages()] == written
    assert [m for p in list_closed_splits(directory) for m in read_messages(p)] == written


def test_episode_splits_and_metadata_survive_a_crash(tmp_path):
    directory = tmp_path / "episodes"
    writer = BagWriter(directory, topics(), split_on_episode=True)
    first = write_episode(writer, 20, episode=0)
    assert writer.new_split() is True
    assert writer.new_split() is False  # nothing written since: no empty split
    write_episode(writer, 20, episode=1, first_tick=20)
    # the writer is never closed (as if killed): metadata already lists the finished split
    assert writer.closed_files == [directory / "episodes_0.mcap"]
    assert writer.current_file == directory / "episodes_1.mcap"
    assert list_closed_splits(directory) == [directory / "episodes_0.mcap"]
    with Reader(directory) as reader:  # a crashed recording stays readable up to the last split
        assert [(c.topic, t, bytes(d)) for c, t, d in reader.messages()] == first
    assert BagWriter(tmp_path / "no_split", topics()).new_split() is False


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


CRASH_SCRIPT = textwrap.dedent("""
    import os, sys
    from rthcp_core.storage.bag import BagWriter, encode_joint_state
    writer = BagWriter(sys.argv[1], {"/furuta/joint_states": "sensor_msgs/msg/JointState"},
                       chunk_duration_s=1.0)
    for k in range(150):  # 3 s at 50 Hz
        t = 1_700_000_000_000_000_000 + k * 20_000_000
        writer.write("/furuta/joint_states", encode_joint_state(t, ["rotor", "pendulum"],
                     [k, 0.0], [0.0, 0.0], [0.0, 0.0]), t)
    os._exit(0)  # killed: no close, no finalizers, no buffered-file flush
""")


def test_killed_recorder_loses_at_most_one_chunk_duration(tmp_path):
    directory = tmp_path / "killed"
    subprocess.run([sys.executable, "-c", CRASH_SCRIPT, str(directory)], check=True,
                   cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=60)
    (path,) = directory.glob("*.mcap")
    assert list_closed_splits(directory) == []  # still "being written" as far as anyone knows
    assert list_closed_splits(directory, stale_after_s=0.0) == [path]
    messages, warning = read_split_safely(path, keep_partial=True)
    assert warning is not None and str(path) in warning
    recovered = [decode_joint_state(d)[2][0] for _, _, d in messages]
    assert recovered == list(range(len(recovered)))  # an exact prefix, nothing garbled
    assert len(recovered) >= 150 - 50  # lost at most 1 s of 50 Hz messages
    assert len(recovered) < 150  # the open chunk really was lost (the bound is not vacuous)


def test_timer_flush_bounds_loss_when_traffic_stops(tmp_path):
    writer = BagWriter(tmp_path / "quiet", topics(), chunk_duration_s=1.0)
    for k in range(5):
        writer.write(JS, joint_state(k), T0_NS + k * PERIOD_NS)
    path = writer.current_file
    assert read_split_safely(path, keep_partial=True)[0] == []  # still in the open chunk
    assert writer.flush_if_due(T0_NS + 500_000_000) is False
    assert writer.flush_if_due(T0_NS + 1_000_000_000) is True
    messages, warning = read_split_safely(path, keep_partial=True)
    assert len(messages) == 5 and warning is not None  # no footer yet: file still open
    writer.close()
    assert read_split_safely(path) == (messages, None)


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


def test_bad_writer_input_is_refused(tmp_path):
    with pytest.raises(InvalidInput, match="sensor_msgs/msg/NoSuchType"):
        BagWriter(tmp_path / "a", {JS: ("sensor_msgs/msg/NoSuchType", None)})
    with pytest.raises(InvalidInput, match="reliability='sometimes'"):
        BagWriter(tmp_path / "b", {JS: ("sensor_msgs/msg/JointState",
                                        qos_profile_yaml().replace("reliable", "sometimes"))})
    with pytest.raises(InvalidInput, match="chunk_duration_s"):
        BagWriter(tmp_path / "c", topics(), chunk_duration_s=0.0)
    with pytest.raises(InvalidInput, match="max_bag_duration_s"):
        BagWriter(tmp_path / "d", topics(), max_bag_duration_s=float("nan"))
    occupied = tmp_path / "e"
    occupied.mkdir()
    (occupied / "old.mcap").write_bytes(b"x")
    with pytest.raises(BagError, match="not empty"):
        BagWriter(occupied, topics())
    writer = BagWriter(tmp_path / "f", topics())
    with pytest.raises(InvalidInput, match="/not/registered"):
        writer.write("/not/registered", b"", T0_NS)
    with pytest.raises(InvalidInput, match="log_time_ns"):
        writer.write(JS, joint_state(0), -5)
    with pytest.raises(InvalidInput, match="already recorded as sensor_msgs/msg/JointState"):
        writer.add_topic(JS, "std_msgs/msg/String")
    writer.close()
    with pytest.raises(BagError, match="closed"):
        writer.write(JS, joint_state(0), T0_NS)
    with pytest.raises(InvalidInput, match="not a CDR"):
        decode_joint_state(b"\x00\x01\x00\x00\x05")


def test_empty_bag_and_late_topic_are_valid_rosbag2(tmp_path):
    directory = tmp_path / "empty"
    BagWriter(directory, topics()).close()
    with Reader(directory) as reader:
        assert reader.message_count == 0 and len(reader.connections) == 3
    directory = tmp_path / "late"
    with BagWriter(directory, {JS: "sensor_msgs/msg/JointState"}) as writer:
        writer.write(JS, joint_state(0), T0_NS)
        writer.add_topic("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray")
        store = bag.typestore()
        diag = store.types["diagnostic_msgs/msg/DiagnosticArray"](
            header=store.types["std_msgs/msg/Header"](stamp=bag._stamp(T0_NS), frame_id=""),
            status=[])
        writer.write("/diagnostics", encode("diagnostic_msgs/msg/DiagnosticArray", diag),
                     T0_NS + 1)
    with Reader(directory) as reader:
        assert {c.topic: c.msgcount for c in reader.connections} == {JS: 1, "/diagnostics": 1}


LIVE_SCRIPT = textwrap.dedent("""
    import sys, time
    from rthcp_core.storage.bag import BagWriter, encode_joint_state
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
        bag.read_metadata(directory)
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
    real = bag.list_splits

    def list_splits(directory, **kwargs):
        if Path(directory).name == "b_bad":
            raise TypeError("'int' object is not iterable")
        return real(directory, **kwargs)

    monkeypatch.setattr(bag, "list_splits", list_splits)
    warnings: list[str] = []
    scanner = bag.BagScanner(tmp_path, 3600.0, warnings.append)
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
    scanner = bag.BagScanner(tmp_path, 3600.0, warnings.append)
    assert len(scanner.new_splits(processed=set())) == 2
    assert len(scanner.problems) == 1 and "compression_mode FILE (zstd)" in warnings[0]
    (foreign / "metadata.yaml").unlink()              # fixed (or gone): no longer counted
    scanner.new_splits(processed=set())
    assert scanner.problems == {}
