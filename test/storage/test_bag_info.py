"""`rthcp bag info` (rthcp_core.storage.bag_info): what ``ros2 bag info`` prints, for our bags,
for bags another writer made (rosbags, metadata versions 9 and 8), for bags without
metadata.yaml (every split read), and a one-line error for a bag that is cut short or
missing."""
from __future__ import annotations

import re

import pytest
import yaml

from rthcp_core.headless import cli
from rthcp_core.storage.bag_info import (BagSummary, bag_info, bag_messages, format_bag_info,
                                         format_duration, format_size, format_stamp,
                                         normalize_qos_profiles)
from rthcp_core.storage.bag_reader import BagError
from rthcp_core.storage.bag_writer import BagWriter

from bag_helpers import CMD, JS, T0_NS, topics, write_episode

EPISODE = "/rthcp/episode"
LABELS = ["Files:", "Bag size:", "Storage id:", "ROS Distro:", "Duration:", "Start:", "End:",
          "Messages:", "Topic information:"]


def _our_bag(tmp_path, name="ours"):
    """Two episodes in three splits (0.5 s each): 2 x (30 states, 30 commands, 2 records)."""
    directory = tmp_path / name
    with BagWriter(directory, topics(), max_bag_duration_s=0.5) as writer:
        written = write_episode(writer, 30) + write_episode(writer, 30, episode=1,
                                                            first_tick=30)
    return directory, written


def _rows(text: str) -> list[str]:
    """The labels of the rows, in order (continuation rows start with 19 spaces)."""
    return [line[:19].strip() for line in text.splitlines() if not line.startswith(" " * 19)]


def _check_our_summary(summary: BagSummary, written) -> None:
    times = [t for _, t, _ in written]
    assert summary.start_ns == min(times) == T0_NS
    assert summary.end_ns == max(times)
    assert summary.message_count == len(written) == 124
    counts = {t.name: t.message_count for t in summary.topics}
    assert counts == {JS: 60, CMD: 60, EPISODE: 4}
    assert summary.topic(JS).type == "sensor_msgs/msg/JointState"
    assert all(t.serialization_format == "cdr" for t in summary.topics)
    assert summary.storage_id == "mcap" and summary.ros_distro == "jazzy"
    assert [p.name for p in summary.files] == ["ours_0.mcap", "ours_1.mcap", "ours_2.mcap"]
    assert summary.size_bytes == sum(p.stat().st_size for p in summary.files)


def test_our_bag_is_summarised_from_its_metadata_as_ros2_bag_info_prints_it(tmp_path):
    directory, written = _our_bag(tmp_path)
    summary = bag_info(directory)
    assert summary.from_metadata and summary.version == 9
    _check_our_summary(summary, written)
    (profile,) = summary.topic(JS).offered_qos_profiles
    assert (profile["reliability"], profile["durability"], profile["depth"]) == \
        ("best_effort", "volatile", 5)
    assert summary.topic(EPISODE).offered_qos_profiles[0]["durability"] == "transient_local"

    text = format_bag_info(summary)
    assert _rows(text) == LABELS
    lines = text.splitlines()
    assert lines[0] == "Files:             ours_0.mcap"
    assert lines[1:3] == [" " * 19 + "ours_1.mcap", " " * 19 + "ours_2.mcap"]
    assert "Storage id:        mcap" in lines and "ROS Distro:        jazzy" in lines
    assert "Messages:          124" in lines
    assert f"Duration:          {format_duration(summary.duration_ns)}" in lines
    assert re.search(r"^Start: +\w{3} [ \d]\d \d{4} \d\d:\d\d:\d\d\.000000000 "
                     r"\(1700000000\.000000000\)$", text, re.M)
    topic_rows = [line.strip().removeprefix("Topic information:").strip()
                  for line in lines if "Topic: " in line]
    assert topic_rows == [
        "Topic: /furuta/joint_states | Type: sensor_msgs/msg/JointState | Count: 60 | "
        "Serialization Format: cdr",
        "Topic: /rthcp/episode | Type: std_msgs/msg/String | Count: 4 | "
        "Serialization Format: cdr",
        "Topic: /furuta/command | Type: std_msgs/msg/Float64MultiArray | Count: 60 | "
        "Serialization Format: cdr"]


def test_a_bag_without_metadata_is_summarised_from_its_splits(tmp_path):
    directory, written = _our_bag(tmp_path)
    from_metadata = format_bag_info(bag_info(directory))
    (directory / "metadata.yaml").unlink()      # a recorder killed before it wrote one
    summary = bag_info(directory)
    assert not summary.from_metadata
    _check_our_summary(summary, written)
    assert summary.topic(JS).offered_qos_profiles[0]["reliability"] == "best_effort"
    assert format_bag_info(summary) == from_metadata
    one = bag_info(directory / "ours_1.mcap")        # a single split, named as a file
    assert [p.name for p in one.files] == ["ours_1.mcap"] and one.message_count > 0


def _rosbags_bag(path, version: int):
    """A bag written by rosbags (an independent rosbag2 writer), mcap storage."""
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness, QosReliability,
                                    QosTime)
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    forever = QosTime(9223372036, 854775807)
    qos = Qos(QosHistory.KEEP_LAST, 7, QosReliability.BEST_EFFORT,
              QosDurability.TRANSIENT_LOCAL, forever, forever, QosLiveliness.AUTOMATIC,
              forever, False)
    string = store.types["std_msgs/msg/String"]
    with Writer(path, version=version, storage_plugin=StoragePlugin.MCAP) as writer:
        chatter = writer.add_connection("/chatter", "std_msgs/msg/String", typestore=store,
                                        offered_qos_profiles=[qos])
        other = writer.add_connection("/other", "std_msgs/msg/String", typestore=store)
        for i in range(5):
            writer.write(chatter, 2_000_000_000 + i * 10_000_000,
                         store.serialize_cdr(string(data=f"m{i}"), "std_msgs/msg/String"))
        writer.write(other, 2_100_000_000,
                     store.serialize_cdr(string(data="x"), "std_msgs/msg/String"))


@pytest.mark.parametrize("version", [9, 8])
def test_a_bag_another_writer_made_is_read_from_metadata_and_from_its_file(tmp_path, version):
    directory = tmp_path / f"rosbags_v{version}"
    _rosbags_bag(directory, version)
    metadata = yaml.safe_load((directory / "metadata.yaml").read_text())
    qos_field = metadata["rosbag2_bagfile_information"]["topics_with_message_count"][0][
        "topic_metadata"]["offered_qos_profiles"]
    assert isinstance(qos_field, list if version == 9 else str)   # v8: a YAML text, integers
    for summary in (bag_info(directory), bag_info(next(directory.glob("*.mcap")))):
        assert summary.message_count == 6 and summary.start_ns == 2_000_000_000
        assert summary.duration_ns == 100_000_000
        assert [(t.name, t.type, t.message_count) for t in summary.topics] == [
            ("/chatter", "std_msgs/msg/String", 5), ("/other", "std_msgs/msg/String", 1)]
        (profile,) = summary.topic("/chatter").offered_qos_profiles
        assert (profile["reliability"], profile["durability"], profile["history"],
                profile["depth"]) == ("best_effort", "transient_local", "keep_last", 7)
    assert bag_info(directory).ros_distro == "rosbags" and bag_info(directory).version == version
    assert [d for _, _, d in bag_messages(bag_info(directory), ["/other"])] == [
        bytes(d) for d in [_cdr("x")]]


def _cdr(text: str) -> bytes:
    from rthcp_core.storage.cdr import encode, message
    return encode("std_msgs/msg/String", message("std_msgs/msg/String", data=text))


def test_bag_messages_come_split_by_split_in_log_time_order(tmp_path):
    directory, written = _our_bag(tmp_path)
    played = list(bag_messages(bag_info(directory)))
    assert sorted(played, key=lambda m: m[1]) == played
    assert sorted(played, key=lambda m: m[1]) == sorted(written, key=lambda m: m[1])
    assert {t for t, _, _ in bag_messages(bag_info(directory), [JS])} == {JS}


def test_qos_profiles_of_older_bags_get_policy_names():
    text = "- history: 1\n  depth: 5\n  reliability: 2\n  durability: 1\n  liveliness: 1\n"
    (profile,) = normalize_qos_profiles(text)
    assert (profile["history"], profile["reliability"], profile["durability"],
            profile["liveliness"]) == ("keep_last", "best_effort", "transient_local",
                                       "automatic")
    assert normalize_qos_profiles("") == () and normalize_qos_profiles(None) == ()
    with pytest.raises(BagError, match="offered_qos_profiles"):
        normalize_qos_profiles("just text")


def test_sizes_durations_and_stamps_are_formatted_as_rosbag2_does():
    assert format_size(512) == "512 B"
    assert format_size(17000) == "16.6 KiB"
    assert format_size(3 * 1024 ** 2) == "3.0 MiB"
    assert format_duration(1_180_002_000) == "1.180002000s"
    assert format_stamp(1_700_000_000_000_000_001).endswith(
        ".000000001 (1700000000.000000001)")


def test_the_cli_prints_the_summary(tmp_path, capsys):
    directory, _ = _our_bag(tmp_path)
    assert cli.main(["bag", "info", str(directory)]) == 0
    out = capsys.readouterr().out
    assert _rows(out) == LABELS and "Messages:          124" in out


def _one_line_error(capsys, argv, *needles) -> str:
    assert cli.main(argv) == 2
    captured = capsys.readouterr()
    err = captured.err
    assert captured.out == "" and err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith("rthcp bag info: ")
    for needle in needles:
        assert needle in err, err
    return err


def test_a_truncated_split_is_reported_by_name_with_or_without_metadata(tmp_path, capsys):
    directory, _ = _our_bag(tmp_path)
    cut = directory / "ours_1.mcap"
    data = cut.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(BagError, match="truncated MCAP"):
        bag_info(directory)
    _one_line_error(capsys, ["bag", "info", str(directory)], str(cut), "truncated")
    (directory / "metadata.yaml").unlink()
    with pytest.raises(BagError, match=r"truncated or corrupt MCAP after \d+ messages"):
        bag_info(directory)
    _one_line_error(capsys, ["bag", "info", str(directory)], str(cut), "truncated")


def test_missing_bags_and_unreadable_metadata_are_one_line_errors(tmp_path, capsys):
    _one_line_error(capsys, ["bag", "info", str(tmp_path / "nowhere")],
                    str(tmp_path / "nowhere"), "no such bag")
    (tmp_path / "empty").mkdir()
    _one_line_error(capsys, ["bag", "info", str(tmp_path / "empty")], "not a bag")
    directory, _ = _our_bag(tmp_path)
    (directory / "ours_2.mcap").unlink()
    _one_line_error(capsys, ["bag", "info", str(directory)], "ours_2.mcap", "missing")
    (directory / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed\n  x: :")
    _one_line_error(capsys, ["bag", "info", str(directory)], "metadata.yaml", "unreadable")
