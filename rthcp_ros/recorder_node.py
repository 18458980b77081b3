"""recorder: raw subscriptions written as a rosbag2 bag (mcap storage, cdr), like
``ros2 bag record -s mcap --max-bag-duration N``.

Callbacks receive the serialized bytes (``raw=True``) and only queue them with their receive
time; a writer thread appends them through rthcp_core.storage.bag_writer.BagWriter, so the DDS
side never waits for compression or the disk. A full queue drops (and counts) instead of
blocking. Splits close after ``max_bag_duration_s`` and, with ``split_on_episode``, just before
each episode start record, so a finished episode is complete in closed splits. Chunks are
closed about every ``chunk_duration_s``, so a crash loses at most about that much.
"""
from __future__ import annotations

import importlib
import json
import queue
import sys
import threading
import time
from datetime import datetime
from pathlib import Path

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from rthcp_core.config import ConfigError
from rthcp_core.graph.node_params import RecorderParams
from rthcp_core.storage.bag_writer import BagWriter, qos_profile_yaml
from rthcp_core.storage.cdr import decode_episode_event
from rthcp_core.topics import EPISODE, MESSAGE_TYPES
from rthcp_core.validation import InvalidInput
from rthcp_ros import common

SUMMARY = "recorder: raw (undeserialised) messages into a rosbag2 mcap bag, split by time/episode."

QUEUE_LIMIT = 20_000


def _message_class(type_name: str):
    package, kind, name = type_name.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


def _qos_yaml(qos: QoSProfile) -> str:
    return qos_profile_yaml(
        reliability="reliable" if qos.reliability == ReliabilityPolicy.RELIABLE
        else "best_effort",
        durability="transient_local" if qos.durability == DurabilityPolicy.TRANSIENT_LOCAL
        else "volatile", history="keep_last", depth=qos.depth)


class RecorderNode(Node):
    def __init__(self) -> None:
        super().__init__("recorder")
        self.params, _, _ = common.declare_node_parameters(self, RecorderParams)
        p = self.params
        name = p.bag_name or datetime.now().strftime("rthcp_%Y%m%d_%H%M%S")
        self.bag_dir = Path(p.output) / name
        try:
            self.writer = BagWriter(self.bag_dir, {},
                                    max_bag_duration_s=p.max_bag_duration_s or None,
                                    split_on_episode=p.split_on_episode,
                                    chunk_duration_s=p.chunk_duration_s,
                                    custom_data={"recorder": "rthcp_ros recorder"})
        except Exception as err:  # noqa: BLE001 - BagError / InvalidInput / OSError
            raise ConfigError(f"output = {p.output!r}, bag_name = {name!r}: {err}") from None
        self._queue: queue.Queue = queue.Queue(maxsize=QUEUE_LIMIT)
        self.received: dict[str, int] = {}
        self.dropped = 0
        self.bad_episode_records = 0
        self._subscribed: set[str] = set()
        self._stop = threading.Event()
        # a write that fails (disk full, directory gone) ends the node, instead of a recorder
        # that still receives and counts while nothing reaches the bag
        self._thread = common.start_worker(self, self._write_loop, "recorder-writer")
        for topic in p.topics:      # the graph's own topics at once, others once published
            if topic in MESSAGE_TYPES:
                self._subscribe(topic, MESSAGE_TYPES[topic], common.QOS_BY_TOPIC[topic])
        self._discover()
        if len(self._subscribed) < len(p.topics):
            self.create_timer(1.0, self._discover)
        self.diagnostics = common.Diagnostics(self, p.diagnostics_period_s, self.collect)
        self.get_logger().info(f"recording {sorted(self._subscribed)} to {self.bag_dir}")

    # ---------------------------------------------------------------- subscriptions

    def _subscribe(self, topic: str, type_name: str, qos: QoSProfile) -> None:
        try:
            msg_class = _message_class(type_name)
            self.writer.add_topic(topic, type_name, _qos_yaml(qos))
        except (ImportError, AttributeError, ValueError, InvalidInput) as err:
            self.get_logger().warning(f"cannot record {topic} ({type_name}): {err}")
            self._subscribed.add(topic)      # do not retry every second
            return
        self.received[topic] = 0
        self.create_subscription(msg_class, topic, lambda data, t=topic: self._on_raw(t, data),
                                 qos, raw=True)
        self._subscribed.add(topic)

    def _discover(self) -> None:
        """Topics not known in advance: subscribe once a publisher shows up (ros2 bag does)."""
        missing = [t for t in self.params.topics if t not in self._subscribed]
        if not missing:
            return
        types = dict(self.get_topic_names_and_types())
        for topic in missing:
            if topic not in types:
                continue
            publishers = self.get_publishers_info_by_topic(topic)
            reliable = publishers and all(
                info.qos_profile.reliability == ReliabilityPolicy.RELIABLE for info in publishers)
            qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE if reliable
                             else ReliabilityPolicy.BEST_EFFORT)
            self._subscribe(topic, types[topic][0], qos)

    def _on_raw(self, topic: str, data: bytes) -> None:
        self.received[topic] += 1
        try:
            self._queue.put_nowait((topic, data, time.time_ns()))
        except queue.Full:
            self.dropped += 1
            self.writer.note_dropped()

    # ---------------------------------------------------------------- writer thread

    def _write_loop(self) -> None:
        while True:
            try:
                item = self._queue.get(timeout=0.2)
            except queue.Empty:
                self.writer.flush_if_due(time.time_ns())
                if self._stop.is_set():
                    return
                continue
            if item is None:
                return
            topic, data, log_ns = item
            if topic == EPISODE and self.params.split_on_episode:
                try:
                    if decode_episode_event(data).event == "start":
                        self.writer.new_split()  # the finished episode is in closed splits
                except InvalidInput:
                    self.bad_episode_records += 1
            self.writer.write(topic, data, log_ns)
            self.writer.flush_if_due(log_ns)

    # ---------------------------------------------------------------- reporting

    def values(self) -> dict:
        current = self.writer.current_file
        values = {"bag": str(self.bag_dir), "written": self.writer.messages_written,
                  "dropped": self.dropped, "queued": self._queue.qsize(),
                  "closed_splits": len(self.writer.closed_files),
                  "current_split": current.name if current else "none"}
        for topic, count in sorted(self.received.items()):
            values[f"received {topic}"] = count
        return values

    def collect(self):
        values = self.values()
        if self.dropped:
            return common.Diagnostics.WARN, f"{self.dropped} messages dropped", values
        return common.Diagnostics.OK, f"recording to {self.bag_dir}", values

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():       # a dead writer drains nothing: put() could block
            self._queue.put(None)         # after everything received (callbacks stopped)
            self._thread.join(timeout=10.0)
        try:
            self.writer.close()
        except Exception as err:  # noqa: BLE001 - the cause is logged; the summary follows
            self.get_logger().error(f"closing the bag failed: {type(err).__name__}: {err}")
        print("SUMMARY " + json.dumps({"node": "recorder", **self.values()}), flush=True)


def main(argv: list[str] | None = None) -> int:
    return common.run_node("recorder", SUMMARY, RecorderParams, [], RecorderNode, argv)


if __name__ == "__main__":
    sys.exit(main())
