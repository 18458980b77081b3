"""rosbag2 bags written by rthcp_core.storage.bag_writer: read back by rosbags (an independent
reader) and the mcap reference reader, with the metadata ``ros2 bag info`` reads, split by
time and episode, and crash-tolerant."""
import os
import subprocess
import sys
import textwrap

import pytest
import yaml
from mcap.reader import make_reader
from rosbags.interfaces import MessageDefinitionFormat
from rosbags.rosbag2 import Reader

from rthcp_core.storage.bag_reader import (BagError, list_closed_splits, read_messages,
                                           read_split_safely)
from rthcp_core.storage.bag_writer import INFINITE_DURATION, BagWriter, qos_profile_yaml
from rthcp_core.storage.cdr import (EPISODE_TOPIC, _stamp, decode_joint_state, encode,
                                    message_definition, type_description_hash, typestore)
from rthcp_core.validation import InvalidInput

from bag_helpers import CMD, JS, PERIOD_NS, REPO, T0_NS, joint_state, topics, write_episode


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
            assert conn.msgdef.data == message_definition(type_name)
            assert conn.digest == type_description_hash(type_name)
        assert conns[JS].msgcount == 60 and conns[EPISODE_TOPIC].msgcount == 2
        assert "MSG: std_msgs/Header" in conns[JS].msgdef.data
        got = [(c.topic, t, bytes(d)) for c, t, d in reader.messages()]
        assert reader.ros_distro == "jazzy"
    assert sorted(got, key=lambda m: m[1]) == sorted(written, key=lambda m: m[1])
    # the independent reader's typestore decodes our CDR the same way
    store = typestore()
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
    assert qos["depth"] == 5 and qos["deadline"] == INFINITE_DURATION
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



CRASH_SCRIPT = textwrap.dedent("""
    import os, sys
    from rthcp_core.storage.bag_writer import BagWriter
    from rthcp_core.storage.cdr import encode_joint_state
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


def test_empty_bag_and_late_topic_are_valid_rosbag2(tmp_path):
    directory = tmp_path / "empty"
    BagWriter(directory, topics()).close()
    with Reader(directory) as reader:
        assert reader.message_count == 0 and len(reader.connections) == 3
    directory = tmp_path / "late"
    with BagWriter(directory, {JS: "sensor_msgs/msg/JointState"}) as writer:
        writer.write(JS, joint_state(0), T0_NS)
        writer.add_topic("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray")
        store = typestore()
        diag = store.types["diagnostic_msgs/msg/DiagnosticArray"](
            header=store.types["std_msgs/msg/Header"](stamp=_stamp(T0_NS), frame_id=""),
            status=[])
        writer.write("/diagnostics", encode("diagnostic_msgs/msg/DiagnosticArray", diag),
                     T0_NS + 1)
    with Reader(directory) as reader:
        assert {c.topic: c.msgcount for c in reader.connections} == {JS: 1, "/diagnostics": 1}
