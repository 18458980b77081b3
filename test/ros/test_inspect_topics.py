"""`rthcp topic list | echo | hz | info` (rthcp_ros.inspect_topics): the pure parts (message to
dict and YAML, hz statistics, the QoS choice) without a graph, then each verb as a
subprocess against a bridge on the twin, its output in ``ros2 topic``'s shape, and the
errors a wrong topic, type or field gives: one line, status 2."""
from __future__ import annotations

import re
import signal
import subprocess
import sys
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest
import yaml

from harness import REPO, Graph, new_domain_id

# --------------------------------------------------------------------------- without a graph


def test_a_message_becomes_yaml_in_field_order_with_arrays_as_lists():
    from sensor_msgs.msg import JointState

    from rthcp_ros.inspect_topics import message_to_dict, message_to_yaml
    msg = JointState(name=["rotor", "pendulum"], position=[0.5, -1e-5], velocity=[0.0, 2.0],
                     effort=[float("nan"), 0.0])
    msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id = 12, 34, "base"
    data = message_to_dict(msg)
    assert list(data) == ["header", "name", "position", "velocity", "effort"]
    assert data["header"] == {"stamp": {"sec": 12, "nanosec": 34}, "frame_id": "base"}
    text = message_to_yaml(msg)
    assert text.startswith("header:\n  stamp:\n    sec: 12\n    nanosec: 34\n  frame_id: base\n"
                           "name:\n- rotor\n- pendulum\nposition:\n- 0.5\n- -1.0e-05\n")
    assert "effort:\n- .nan\n- 0.0\n" in text
    back = yaml.safe_load(text)
    assert back["position"] == [0.5, -1e-5] and np.isnan(back["effort"][0])


def test_nested_messages_bytes_fixed_arrays_and_truncation():
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import PoseWithCovariance

    from rthcp_ros.inspect_topics import message_to_dict, value_to_yaml
    array = DiagnosticArray(status=[DiagnosticStatus(level=b"\x01", name="rthcp/bridge",
                                                     values=[KeyValue(key="k", value="v")])])
    status = message_to_dict(array)["status"][0]
    assert status["level"] == "\x01" and status["values"] == [{"key": "k", "value": "v"}]
    covariance = message_to_dict(PoseWithCovariance(), truncate_length=4)["covariance"]
    assert covariance == [0.0, 0.0, 0.0, 0.0, "..."]          # 36 doubles, cut after 4
    assert len(message_to_dict(PoseWithCovariance(), truncate_length=None)["covariance"]) == 36
    assert value_to_yaml(0.25) == "0.25\n" and value_to_yaml([1.0, 2.0]) == "- 1.0\n- 2.0\n"
    assert value_to_yaml("x" * 10, truncate_length=3) == "xxx...\n"


def test_fields_and_types_are_checked_by_name():
    from sensor_msgs.msg import JointState

    from rthcp_ros.inspect_topics import TopicError, field_path, message_class
    assert message_class("sensor_msgs/msg/JointState") is JointState
    assert message_class("sensor_msgs/JointState") is JointState
    assert field_path(JointState, "header.stamp.sec") == ("header", "stamp", "sec")
    with pytest.raises(TopicError, match="header has no field 'stmp' .fields: stamp, frame_id"):
        field_path(JointState, "header.stmp")
    with pytest.raises(TopicError, match="'no_pkg/msg/X' is unknown"):
        message_class("no_pkg/msg/X")
    with pytest.raises(TopicError, match="expected <package>/msg/<Type>"):
        message_class("JointState")


def test_hz_statistics_are_those_of_ros2_topic_hz():
    from rthcp_ros.inspect_topics import HzWindow, format_hz, hz_statistics
    stats = hz_statistics([0.02, 0.02, 0.03, 0.01])
    assert stats.rate_hz == pytest.approx(50.0) and stats.window == 5
    assert (stats.min_s, stats.max_s) == (0.01, 0.03)
    assert stats.std_dev_s == pytest.approx(np.std([0.02, 0.02, 0.03, 0.01]))
    assert format_hz(stats) == ("average rate: 50.000\n\tmin: 0.010s max: 0.030s "
                                "std dev: 0.00707s window: 5")
    assert hz_statistics([]) is None
    window = HzWindow(window=3)
    window.add(0)
    assert window.report() is None                      # one message: no interval yet
    for k in range(1, 6):
        window.add(k * 10_000_000)
    assert list(window.intervals) == pytest.approx([0.01] * 3)   # the newest 3 only
    assert window.report().startswith("average rate: 100.000\n")
    assert window.report() == "no new messages"


def test_the_subscription_qos_accepts_every_publisher():
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    from rthcp_ros.inspect_topics import matching_qos, qos_for_publishers

    def publisher(reliability, durability):
        return SimpleNamespace(qos_profile=QoSProfile(depth=1, reliability=reliability,
                                                      durability=durability))

    reliable_latched = publisher(ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL)
    best_effort = publisher(ReliabilityPolicy.BEST_EFFORT, DurabilityPolicy.VOLATILE)
    qos = qos_for_publishers([reliable_latched], depth=7)
    assert (qos.reliability, qos.durability, qos.depth) == (
        ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL, 7)
    qos = qos_for_publishers([reliable_latched, best_effort])
    assert (qos.reliability, qos.durability) == (ReliabilityPolicy.BEST_EFFORT,
                                                 DurabilityPolicy.VOLATILE)
    assert matching_qos([], []).reliability == ReliabilityPolicy.RELIABLE


def test_domains_and_topic_names_are_checked():
    from rthcp_ros.inspect_topics import TopicError, absolute_topic, resolve_domain_id
    assert resolve_domain_id(None, {}) is None
    assert resolve_domain_id(None, {"ROS_DOMAIN_ID": "17"}) == 17
    assert resolve_domain_id(3, {"ROS_DOMAIN_ID": "17"}) == 3
    with pytest.raises(TopicError, match="ROS_DOMAIN_ID='x'"):
        resolve_domain_id(None, {"ROS_DOMAIN_ID": "x"})
    with pytest.raises(TopicError, match="--domain-id 999"):
        resolve_domain_id(999, {})
    assert absolute_topic("furuta/joint_states") == "/furuta/joint_states"
    with pytest.raises(TopicError, match="'/bad topic' is not a valid topic name"):
        absolute_topic("/bad topic")


# --------------------------------------------------------------------------- a live bridge


@pytest.fixture(scope="module")
def bridge_graph(tmp_path_factory):
    """One bridge on the twin (joint states at 50 Hz, episode records) for the whole module."""
    graph = Graph(tmp_path_factory.mktemp("inspect"), new_domain_id())
    graph.start("bridge", "realtime_priority:=0")
    assert graph.wait_log("bridge", "bridge ready", 60), graph.procs["bridge"].log()[-3000:]
    yield graph
    graph.close()


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "rthcp_core.headless.cli", *args]


#: the short commands the tests check, run all at once: each process spends most of its
#: start-up importing, which two cores share better than a queue of them
COMMANDS = {"list": ("topic", "list", "-t", "--spin-time", "6"),
            "echo": ("topic", "echo", "/furuta/joint_states", "--once"),
            "field": ("topic", "echo", "furuta/joint_states", "--once", "--field",
                      "header.stamp"),
            # the bridge's endpoints can take seconds to be discovered by five processes
            # starting at once on two cores: info waits for one, up to its timeout
            "info": ("topic", "info", "/furuta/joint_states", "--timeout", "30"),
            "info -v": ("topic", "info", "/furuta/joint_states", "-v", "--timeout", "30")}


@pytest.fixture(scope="module")
def runs(bridge_graph) -> dict[str, subprocess.CompletedProcess]:
    procs = {key: subprocess.Popen(_cli(*args), env=bridge_graph.env, cwd=REPO,
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for key, args in COMMANDS.items()}
    done = {}
    for key, proc in procs.items():
        out, err = proc.communicate(timeout=90)
        done[key] = subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
    return done


def _documents(text: str) -> list:
    """The YAML messages of echo's output (each followed by a --- line)."""
    assert text.endswith("---\n"), text[-500:]
    return [yaml.safe_load(part) for part in text.split("---\n")[:-1]]


def test_list_shows_the_graphs_topics_with_their_types(runs):
    done = runs["list"]
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert "/furuta/joint_states [sensor_msgs/msg/JointState]" in lines, done.stdout
    assert "/rthcp/episode [std_msgs/msg/String]" in lines
    assert all(re.fullmatch(r"/\S+ \[[\w/, ]+\]", line) for line in lines), lines
    assert lines == sorted(lines)


def test_echo_once_prints_one_yaml_message_and_a_field(runs):
    done = runs["echo"]
    assert done.returncode == 0, done.stderr
    (msg,) = _documents(done.stdout)
    assert list(msg) == ["header", "name", "position", "velocity", "effort"]
    assert msg["name"] == ["rotor", "pendulum"] and len(msg["position"]) == 2
    assert set(msg["header"]["stamp"]) == {"sec", "nanosec"}
    done = runs["field"]
    assert done.returncode == 0, done.stderr
    (stamp,) = _documents(done.stdout)
    assert set(stamp) == {"sec", "nanosec"} and stamp["sec"] > 0


class _Output:
    """A process's stdout, read line by line in a thread while it runs."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc = proc
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line)

    def count(self, prefix: str) -> int:
        return sum(line.startswith(prefix) for line in list(self.lines))

    def text(self) -> str:
        self._thread.join(timeout=10)
        return "".join(self.lines)


def _start(graph: Graph, *args: str) -> tuple[subprocess.Popen, _Output]:
    proc = subprocess.Popen(_cli(*args), env=graph.env, cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    return proc, _Output(proc)


def test_hz_and_echo_run_until_ctrl_c_and_end_with_status_0(bridge_graph):
    """hz prints ros2 topic hz's two lines each second; echo a message per joint state.
    Both run at once until hz has reported 3 times, then get SIGINT, as Ctrl-C sends."""
    hz, hz_out = _start(bridge_graph, "topic", "hz", "/furuta/joint_states", "--window", "40")
    echo, echo_out = _start(bridge_graph, "topic", "echo", "/furuta/joint_states", "--field",
                            "position")
    try:
        deadline = time.monotonic() + 45
        while time.monotonic() < deadline and hz.poll() is None and echo.poll() is None \
                and (hz_out.count("average rate") < 3 or echo_out.count("---") < 20):
            time.sleep(0.2)
    finally:
        for proc in (hz, echo):
            proc.send_signal(signal.SIGINT)
        hz.wait(timeout=20)
        echo.wait(timeout=20)
    hz_err, echo_err = hz.stderr.read(), echo.stderr.read()
    assert hz.returncode == 0 and echo.returncode == 0, (hz_err, echo_err)
    assert "Traceback" not in hz_err + echo_err
    reports = re.findall(r"^average rate: (\d+\.\d{3})\n\tmin: \d+\.\d{3}s max: \d+\.\d{3}s "
                         r"std dev: \d+\.\d{5}s window: (\d+)$", hz_out.text(), re.M)
    assert len(reports) >= 3, hz_out.text()
    rate, window = float(reports[-1][0]), int(reports[-1][1])
    assert 25.0 < rate < 75.0 and 2 <= window <= 41, hz_out.text()    # the twin's 50 Hz
    positions = _documents(echo_out.text())
    assert len(positions) >= 20 and all(len(p) == 2 for p in positions), positions[-3:]


def test_info_counts_the_endpoints_and_names_their_nodes_and_qos(runs):
    done = runs["info"]
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[:2] == ["Type: sensor_msgs/msg/JointState", "Publisher count: 1"], lines
    assert re.fullmatch(r"Subscription count: \d+", lines[2])
    done = runs["info -v"]
    assert done.returncode == 0, done.stderr
    out = done.stdout
    assert out.startswith("Type: sensor_msgs/msg/JointState\n\nPublisher count: 1\n\n"
                          "Node name: bridge\nNode namespace: /\n"), out
    assert "Endpoint type: PUBLISHER\n" in out and "  Reliability: RELIABLE\n" in out
    assert "  Durability: VOLATILE\n" in out and re.search(r"\nSubscription count: \d+\n", out)


def _one_line_error(capsys, argv, *needles) -> None:
    from rthcp_core.headless import cli
    assert cli.main(argv) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.count("\n") == 1, captured
    assert "Traceback" not in captured.err
    for needle in needles:
        assert needle in captured.err, captured.err


def test_wrong_topics_types_and_fields_are_one_line_errors(bridge_graph, capsys):
    domain = ["--domain-id", str(bridge_graph.domain_id)]
    _one_line_error(capsys, ["topic", "echo", "/no/such/topic", "--timeout", "1", *domain],
                    "'/no/such/topic' not found: no publisher after 1 s")
    _one_line_error(capsys, ["topic", "hz", "/no/such/topic", "--timeout", "1", *domain],
                    "'/no/such/topic'")
    _one_line_error(capsys, ["topic", "info", "/no/such/topic", "--timeout", "1", *domain],
                    "'/no/such/topic' not found")
    _one_line_error(capsys, ["topic", "echo", "/furuta/joint_states", "no_pkg/msg/Nothing",
                             *domain], "'no_pkg/msg/Nothing' is unknown")
    _one_line_error(capsys, ["topic", "echo", "/furuta/joint_states", "std_msgs/msg/String",
                             *domain], "has type sensor_msgs/msg/JointState, not "
                    "'std_msgs/msg/String'")
    _one_line_error(capsys, ["topic", "echo", "/furuta/joint_states", "--field", "header.x",
                             *domain], "--field 'header.x'")
    _one_line_error(capsys, ["topic", "list", "--domain-id", "500"], "--domain-id 500")
