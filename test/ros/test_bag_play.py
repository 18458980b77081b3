"""`rthcp bag play` (rthcp_ros.bag_play): the schedule and the QoS choice without ROS, then a
bag played by the command as a subprocess and received here, byte for byte, with its
recorded timing; loop until Ctrl-C; bad bags, topics and rates as one-line errors."""
from __future__ import annotations

import signal
import subprocess
import sys

import numpy as np
import pytest

from rthcp_core.messages import JOINT_NAMES, EpisodeEvent
from rthcp_core.storage.bag_info import bag_info
from rthcp_core.storage.bag_reader import BagError
from rthcp_core.storage.bag_writer import BagWriter, qos_profile_yaml
from rthcp_core.storage.cdr import encode_episode_event, encode_joint_state
from rthcp_core.topics import EPISODE, JOINT_STATES
from rthcp_core.validation import InvalidInput
from rthcp_ros import launcher

from harness import REPO, new_domain_id

T0_NS = 1_750_000_000_000_000_000

# --------------------------------------------------------------------------- without ROS


def test_the_schedule_follows_the_recording_scaled_by_the_rate_from_the_offset():
    from rthcp_ros.bag_play import schedule
    messages = [("/a", T0_NS, b"0"), ("/b", T0_NS + 500_000_000, b"1"),
                ("/a", T0_NS + 1_500_000_000, b"2"), ("/a", T0_NS + 2_000_000_000, b"3")]
    assert [(d.at_s, d.topic, d.data) for d in schedule(messages, T0_NS)] == [
        (0.0, "/a", b"0"), (0.5, "/b", b"1"), (1.5, "/a", b"2"), (2.0, "/a", b"3")]
    assert [d.at_s for d in schedule(messages, T0_NS, rate=2.0)] == [0.0, 0.25, 0.75, 1.0]
    late = list(schedule(messages, T0_NS, rate=0.5, start_offset_s=1.0))
    assert [(d.at_s, d.data) for d in late] == [(1.0, b"2"), (2.0, b"3")]
    for bad in ({"rate": 0.0}, {"rate": float("nan")}, {"start_offset_s": -1.0}):
        with pytest.raises(InvalidInput, match="--rate|--start-offset"):
            schedule(messages, T0_NS, **bad)           # at the call, not at the first message


def test_messages_go_out_at_their_due_times_on_the_clock():
    from rthcp_ros.bag_play import Due, play_messages
    now = [100.0]
    sent = []

    def sleep(seconds):
        now[0] += seconds

    dues = [Due(0.0, "/a", 0, b"0"), Due(0.25, "/a", 1, b"1"), Due(0.25, "/b", 2, b"2"),
            Due(1.0, "/a", 3, b"3")]
    count = play_messages(dues, lambda topic, data: sent.append((now[0], topic, data)),
                          clock=lambda: now[0], sleep=sleep)
    assert count == 4
    assert sent == [(100.0, "/a", b"0"), (100.25, "/a", b"1"), (100.25, "/b", b"2"),
                    (101.0, "/a", b"3")]


def test_the_playback_qos_is_what_the_recording_offered(tmp_path):
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    from rthcp_ros import common
    from rthcp_ros.bag_play import playback_qos, select_topics
    bag = _bag(tmp_path / "bag", 3, qos=True)
    summary = bag_info(bag)
    states = playback_qos(summary.topic(JOINT_STATES))
    assert (states.reliability, states.durability, states.depth) == (
        ReliabilityPolicy.BEST_EFFORT, DurabilityPolicy.VOLATILE, 5)
    episode = playback_qos(summary.topic(EPISODE))
    assert (episode.reliability, episode.durability, episode.depth) == (
        ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL, 20)
    bare = bag_info(_bag(tmp_path / "bare", 3, qos=False))       # recorded without profiles
    assert playback_qos(bare.topic(JOINT_STATES)) == common.JOINT_STATES_QOS
    assert [t.name for t in select_topics(summary, ["furuta/joint_states"])] == [JOINT_STATES]
    with pytest.raises(BagError, match="--topics '/nope': not in the bag"):
        select_topics(summary, ["/nope"])


# --------------------------------------------------------------------------- bags


def _bag(directory, count: int, qos: bool = True, seed: int = 0, period_ms: float = 20.0,
         jitter_ms: float = 0.0):
    """``count`` joint states at ``period_ms`` (+- ``jitter_ms``, uniform), an episode start
    record before them; with ``qos`` their recorded QoS (best effort, depth 5; the records
    reliable, transient_local, depth 20)."""
    rng = np.random.default_rng(seed)
    topics = {JOINT_STATES: ("sensor_msgs/msg/JointState",
                             qos_profile_yaml("best_effort", depth=5) if qos else None),
              EPISODE: ("std_msgs/msg/String",
                        qos_profile_yaml("reliable", "transient_local", depth=20) if qos
                        else None)}
    with BagWriter(directory, topics, max_bag_duration_s=1.0) as writer:
        writer.write(EPISODE, encode_episode_event(EpisodeEvent("start", 0, 0, T0_NS)), T0_NS)
        t = T0_NS + 1_000_000
        for k in range(count):
            writer.write(JOINT_STATES, encode_joint_state(t, JOINT_NAMES, [k, 0.0], [0.0, 0.0],
                                                          [0.0, 0.0]), t)
            t += int((period_ms + rng.uniform(-jitter_ms, jitter_ms)) * 1e6)
    return directory


class _Receiver(launcher.Probe):
    """Raw joint states with the middleware's receive time (ns, system clock), and the
    episode records, in this process."""

    def __init__(self, domain_id: int, qos) -> None:
        self.qos = qos
        self.states: list[tuple[int, bytes]] = []
        self.records: list[bytes] = []
        super().__init__(domain_id, name="play_receiver", watch=())

    def _create_entities(self) -> None:
        from sensor_msgs.msg import JointState
        from std_msgs.msg import String

        from rthcp_ros import common
        self.node.create_subscription(JointState, JOINT_STATES, self._on_state, self.qos,
                                      raw=True)
        self.node.create_subscription(String, EPISODE, self.records.append,
                                      common.EPISODE_QOS, raw=True)

    def _on_state(self, data: bytes, info) -> None:
        with self.lock:
            self.states.append((info["received_timestamp"], data))


def _play(bag, domain_id: int, *args: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "rthcp_core.headless.cli", "bag", "play", str(bag),
           "--domain-id", str(domain_id), *args]
    return subprocess.Popen(cmd, cwd=REPO, env=launcher.node_env(domain_id),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_a_played_bag_arrives_whole_with_its_recorded_timing(tmp_path):
    """150 joint states 20 +- 15 ms apart (3 s), played at rate 1 to a reliable subscriber
    here: every message arrives, byte for byte, and each interval between two arrivals
    (the middleware's receive stamps) is the recorded one within 20 ms at p99. Measured on
    a shared 2-core machine, also with two busy loops beside it: interval error p50 0.03
    to 0.05 ms, p99 1.4 to 4.1 ms, max 1.5 to 5.2 ms; arrivals drift from the recording by
    at most 0.9 to 5.1 ms over the 3 s (every due time counts from the start, so lateness
    does not add up). The bound leaves room for a stall of the player of 15 ms or more."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    bag = _bag(tmp_path / "timing", 150, qos=False, seed=1, jitter_ms=15.0)
    recorded = [(t, data) for topic, t, data in _messages(bag) if topic == JOINT_STATES]
    domain_id = new_domain_id()
    receiver = _Receiver(domain_id, QoSProfile(depth=200,
                                               reliability=ReliabilityPolicy.RELIABLE))
    player = _play(bag, domain_id, "--topics", JOINT_STATES, "--wait-for-subscribers", "1")
    try:
        _, err = player.communicate(timeout=90)
        assert player.returncode == 0, err
        assert receiver.wait_for(lambda: len(receiver.states) >= len(recorded), 10), \
            (len(receiver.states), err)
    finally:
        if player.poll() is None:
            player.kill()
        receiver.close()
    assert f"played {len(recorded)} messages" in err, err
    assert receiver.records == []                               # --topics: the states only
    with receiver.lock:
        received = list(receiver.states)
    assert [data for _, data in received] == [data for _, data in recorded]
    arrival = np.array([t for t, _ in received], dtype=np.int64)
    stamps = np.array([t for t, _ in recorded], dtype=np.int64)
    error_ms = np.abs(np.diff(arrival) - np.diff(stamps)) * 1e-6
    drift_ms = np.abs((arrival - arrival[0]) - (stamps - stamps[0])) * 1e-6
    p50, p99, worst = np.percentile(error_ms, [50, 99, 100])
    print(f"\nplay timing: interval error p50 {p50:.2f} ms, p99 {p99:.2f} ms, max "
          f"{worst:.2f} ms; drift max {drift_ms.max():.2f} ms over "
          f"{(stamps[-1] - stamps[0]) * 1e-9:.1f} s")
    assert p99 < 20.0, (p50, p99, worst)
    assert drift_ms.max() < 50.0, drift_ms.max()


def _messages(bag):
    from rthcp_core.storage.bag_info import bag_messages
    return list(bag_messages(bag_info(bag)))


def test_loop_plays_again_until_ctrl_c_with_the_recorded_qos(tmp_path):
    """Looping at rate 2 until SIGINT (Ctrl-C), which ends play with status 0; meanwhile
    the player's publishers offer what the bag recorded: best-effort joint states, reliable
    transient_local episode records (so a subscriber that joins late still gets them)."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    bag = _bag(tmp_path / "loop", 5, qos=True)
    domain_id = new_domain_id()
    receiver = _Receiver(domain_id, QoSProfile(depth=50,
                                               reliability=ReliabilityPolicy.BEST_EFFORT))
    player = _play(bag, domain_id, "--loop", "--rate", "2", "--wait-for-subscribers", "1")
    offered = {}
    try:
        assert receiver.wait_for(lambda: len(receiver.states) >= 15 or player.poll() is not None,
                                 60), len(receiver.states)
        for topic in (JOINT_STATES, EPISODE):
            (info,) = receiver.node.get_publishers_info_by_topic(topic)
            offered[topic] = (info.qos_profile.reliability, info.qos_profile.durability)
        player.send_signal(signal.SIGINT)
        _, err = player.communicate(timeout=20)
    finally:
        if player.poll() is None:
            player.kill()
        receiver.close()
    assert player.returncode == 0 and "Traceback" not in err, err
    assert "looping" in err and err.splitlines()[-1].startswith("played "), err
    assert offered == {JOINT_STATES: (ReliabilityPolicy.BEST_EFFORT, DurabilityPolicy.VOLATILE),
                       EPISODE: (ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL)}
    assert receiver.records, "no episode record arrived"


def _one_line_error(capsys, argv, *needles) -> None:
    from rthcp_core.headless import cli
    assert cli.main(argv) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.count("\n") == 1, captured
    assert captured.err.startswith("rthcp bag play: ") and "Traceback" not in captured.err
    for needle in needles:
        assert needle in captured.err, captured.err


def test_bad_bags_topics_and_rates_are_one_line_errors(tmp_path, capsys):
    _one_line_error(capsys, ["bag", "play", str(tmp_path / "nowhere")], "nowhere",
                    "no such bag")
    bag = _bag(tmp_path / "bag", 100, qos=True)
    _one_line_error(capsys, ["bag", "play", str(bag), "--topics", "/nope"], "'/nope'")
    _one_line_error(capsys, ["bag", "play", str(bag), "--rate", "0"], "--rate 0.0")
    _one_line_error(capsys, ["bag", "play", str(bag), "--start-offset", "-2"],
                    "--start-offset -2.0")
    cut = sorted(bag.glob("*.mcap"))[-1]
    cut.write_bytes(cut.read_bytes()[:200])
    _one_line_error(capsys, ["bag", "play", str(bag)], str(cut), "truncated")
