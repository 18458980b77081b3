"""Real-process ROS harness shared by test/ros and test/benchmarks: node subprocesses
(``python -m rthcp_ros.<node>_node --ros-args ...``) in a ROS_DOMAIN_ID of their own, and a
probe node in the calling process that watches the topics over real DDS on loopback.

Both are rthcp_ros.launcher's, as `make demo` uses them; what the tests add: a stop that
insists on the node's SUMMARY line, a check that no node died, the checkpoint topic.
"""
from __future__ import annotations

import itertools
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from rthcp_ros import launcher

REPO = Path(__file__).resolve().parents[2]
launcher.use_local_discovery()
_DOMAINS = itertools.count()


def new_domain_id() -> int:
    """A domain per test, offset by pid so two concurrent test runs do not share one, and
    not one a participant on this machine (another run's node) is in already."""
    return launcher.pick_domain_id(120 + (os.getpid() * 7 + n) % 100 for n in _DOMAINS)


@dataclass
class Proc(launcher.NodeProcess):
    """A node process of a test, with the SUMMARY it printed when stopped."""

    summary: dict | None = None


class Graph:
    """The node processes of one test; anything left running is stopped at teardown."""

    def __init__(self, tmp_path: Path, domain_id: int):
        self.tmp_path = tmp_path
        self.domain_id = domain_id
        self.procs: dict[str, Proc] = {}
        self.env = launcher.node_env(domain_id)

    def start(self, node: str, *params: str, name: str | None = None,
              params_file: bool = True) -> Proc:
        name = name or node
        proc = launcher.start_node(node, params, self.tmp_path / f"{name}.log", self.env,
                                   name=name, params_file=params_file, repo=REPO, kind=Proc)
        self.procs[name] = proc
        return proc

    def wait_log(self, name: str, text: str, timeout_s: float = 60.0) -> bool:
        return self.procs[name].wait_log(text, timeout_s)

    def stop(self, name: str, timeout_s: float = 20.0) -> dict:
        """SIGINT, wait, and return the node's SUMMARY line (its final counters)."""
        proc = self.procs[name]
        killed_before = proc.killed
        proc.stop(timeout_s)
        if proc.killed and not killed_before:
            raise AssertionError(f"{name} did not stop on SIGINT:\n{proc.log()[-3000:]}")
        found = launcher.summary_from_log(proc.log())
        if found is not None:
            proc.summary = found
        assert proc.summary is not None, f"{name} printed no SUMMARY:\n{proc.log()[-3000:]}"
        return proc.summary

    def assert_running(self) -> None:
        for proc in self.procs.values():
            if not proc.running() and proc.summary is None:
                raise AssertionError(f"{proc.name} exited with {proc.returncode}:\n"
                                     f"{proc.log()[-3000:]}")

    def kill(self, name: str) -> None:
        proc = self.procs[name]
        proc.kill()
        proc.summary = {"killed": True}

    def close(self) -> None:
        for proc in self.procs.values():
            proc.interrupt()
        for proc in self.procs.values():
            proc.stop(10.0)


class Probe(launcher.Probe):
    """A node in this test process: latest /diagnostics per node, commands, joint states,
    and the checkpoint topic (announce one, hear the learner's)."""

    def __init__(self, domain_id: int) -> None:
        self.announcements: list[dict] = []
        super().__init__(domain_id, name="probe",
                         watch=("diagnostics", "command", "joint_states"))

    def _create_entities(self) -> None:
        from std_msgs.msg import String

        from rthcp_ros import common

        super()._create_entities()
        self.checkpoint_pub = self.node.create_publisher(String, common.CHECKPOINT,
                                                         common.CHECKPOINT_QOS)
        self.node.create_subscription(String, common.CHECKPOINT,
                                      lambda m: self.announcements.append(json.loads(m.data)),
                                      common.CHECKPOINT_QOS)

    def wait_for(self, predicate: Callable[[], Any], timeout_s: float,
                 graph: Graph | None = None) -> bool:
        """Poll ``predicate``; with ``graph``, fail at once when one of its nodes died."""
        return super().wait_for(predicate, timeout_s,
                                None if graph is None else graph.assert_running)

    def announce(self, path: str, version: int) -> None:
        from std_msgs.msg import String
        self.checkpoint_pub.publish(String(data=json.dumps({"path": path,
                                                            "version": version})))
