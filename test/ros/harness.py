"""Real-process ROS harness shared by test/ros and test/benchmarks: node subprocesses
(``python -m rthcp_ros.<node>_node --ros-args ...``) in a ROS_DOMAIN_ID of their own, and a
probe node in the calling process that watches the topics over real DDS on loopback."""
from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
_DOMAINS = itertools.count()


def new_domain_id() -> int:
    """A domain per test, offset by pid so two concurrent test runs do not share one."""
    return 120 + (os.getpid() * 7 + next(_DOMAINS)) % 100


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen
    log_path: Path
    summary: dict | None = None

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")


class Graph:
    """The node processes of one test; anything left running is stopped at teardown."""

    def __init__(self, tmp_path: Path, domain_id: int):
        self.tmp_path = tmp_path
        self.domain_id = domain_id
        self.procs: dict[str, Proc] = {}
        self.env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id), PYTHONUNBUFFERED="1")

    def start(self, node: str, *params: str, name: str | None = None,
              params_file: bool = True) -> Proc:
        name = name or node
        cmd = [sys.executable, "-m", f"rthcp_ros.{node}_node", "--ros-args"]
        if params_file:
            cmd += ["--params-file", str(REPO / "config" / f"{node}.yaml")]
        for p in params:
            cmd += ["-p", p]
        log_path = self.tmp_path / f"{name}.log"
        out = open(log_path, "w")
        popen = subprocess.Popen(cmd, cwd=REPO, env=self.env, stdout=out,
                                 stderr=subprocess.STDOUT)
        out.close()
        proc = Proc(name, popen, log_path)
        self.procs[name] = proc
        return proc

    def wait_log(self, name: str, text: str, timeout_s: float = 60.0) -> bool:
        proc = self.procs[name]
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if text in proc.log():
                return True
            if proc.popen.poll() is not None:
                return text in proc.log()
            time.sleep(0.2)
        return False

    def stop(self, name: str, timeout_s: float = 20.0) -> dict:
        """SIGINT, wait, and return the node's SUMMARY line (its final counters)."""
        proc = self.procs[name]
        if proc.popen.poll() is None:
            proc.popen.send_signal(signal.SIGINT)
            try:
                proc.popen.wait(timeout_s)
            except subprocess.TimeoutExpired:
                proc.popen.kill()
                proc.popen.wait()
                raise AssertionError(f"{name} did not stop on SIGINT:\n{proc.log()[-3000:]}")
        for line in proc.log().splitlines():
            if line.startswith("SUMMARY "):
                proc.summary = json.loads(line[len("SUMMARY "):])
        assert proc.summary is not None, f"{name} printed no SUMMARY:\n{proc.log()[-3000:]}"
        return proc.summary

    def assert_running(self) -> None:
        for proc in self.procs.values():
            if proc.popen.poll() is not None and proc.summary is None:
                raise AssertionError(f"{proc.name} exited with {proc.popen.returncode}:\n"
                                     f"{proc.log()[-3000:]}")

    def kill(self, name: str) -> None:
        proc = self.procs[name]
        proc.popen.kill()
        proc.popen.wait()
        proc.summary = {"killed": True}

    def close(self) -> None:
        for proc in self.procs.values():
            if proc.popen.poll() is None:
                proc.popen.send_signal(signal.SIGINT)
        for proc in self.procs.values():
            try:
                proc.popen.wait(10)
            except subprocess.TimeoutExpired:
                proc.popen.kill()
                proc.popen.wait()


@dataclass
class Probe:
    """A node in this test process: latest /diagnostics per node, commands, checkpoints."""

    domain_id: int
    diagnostics: dict = field(default_factory=dict)
    commands: list = field(default_factory=list)          # (monotonic receive time, volts)
    joint_states: int = 0

    def __post_init__(self):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray, String

        from rthcp_ros import common

        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=self.domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node("probe", context=self.context)
        self.node.create_subscription(DiagnosticArray, common.DIAGNOSTICS, self._on_diag,
                                      common.DIAGNOSTICS_QOS)
        self.node.create_subscription(Float64MultiArray, common.COMMAND, self._on_command,
                                      common.COMMAND_QOS)
        self.node.create_subscription(JointState, common.JOINT_STATES, self._on_state,
                                      common.JOINT_STATES_QOS)
        self.checkpoint_pub = self.node.create_publisher(String, common.CHECKPOINT,
                                                         common.CHECKPOINT_QOS)
        self.announcements: list = []
        self.node.create_subscription(String, common.CHECKPOINT,
                                      lambda m: self.announcements.append(json.loads(m.data)),
                                      common.CHECKPOINT_QOS)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self):
        try:
            self.executor.spin()
        except Exception:  # noqa: BLE001 - context shut down at teardown
            pass

    def _on_diag(self, msg):
        for status in msg.status:
            values = {}
            for kv in status.values:
                try:
                    values[kv.key] = float(kv.value)
                except ValueError:
                    values[kv.key] = kv.value
            self.diagnostics[status.name.split("/")[-1]] = values

    def _on_command(self, msg):
        self.commands.append((time.monotonic(), float(msg.data[0])))

    def _on_state(self, msg):
        self.joint_states += 1

    def diag(self, node: str, key: str, default=None):
        return self.diagnostics.get(node, {}).get(key, default)

    def wait_for(self, predicate, timeout_s: float, graph: "Graph | None" = None) -> bool:
        """Poll ``predicate``; with ``graph``, fail at once when one of its nodes died."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate():
                return True
            if graph is not None:
                graph.assert_running()
            time.sleep(0.1)
        return bool(predicate())

    def announce(self, path: str, version: int) -> None:
        from std_msgs.msg import String
        self.checkpoint_pub.publish(String(data=json.dumps({"path": path,
                                                            "version": version})))

    def close(self):
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        self.context.try_shutdown()


