"""`rthcp topic list | echo | hz | info`: a live graph's topics seen with only rclpy installed.

``make demo`` installs rclpy from PyPI, which brings no ``ros2`` command; these are the
``ros2 topic`` verbs experiments need, with their arguments and output: ``list [-t]``
prints ``name [type]``, ``echo`` YAML messages separated by ``---``, ``hz`` the
``average rate`` / ``min max std dev window`` pair each second, ``info [-v]`` the endpoint
counts and, verbose, each endpoint's node and QoS. Any message type installed for Python
works: the type is read from the graph and its class imported from ``<package>.msg``. A
subscription takes the QoS every publisher offers (reliable only when all publishers are,
transient_local only when all are), so nothing is refused and nothing is lost that a
matching subscriber would get.

The pure parts (message to dict and YAML, the hz statistics, the QoS choice) are plain
functions; the rest runs in a ``RosSession``: a hidden node in a context of its own on
``--domain-id`` or ROS_DOMAIN_ID, which a Ctrl-C or SIGTERM ends cleanly (status 0). A bad
topic, type or field raises ``TopicError``, one line naming it.
"""
from __future__ import annotations

import array
import importlib
import math
import os
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Sequence, TextIO

import numpy as np
import rclpy
import yaml
from rclpy.exceptions import InvalidTopicNameException
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.validate_full_topic_name import validate_full_topic_name

from rthcp_ros.launcher import validate_domain_id

#: strings and arrays longer than this are cut in echo's output (``ros2 topic echo``'s default)
TRUNCATE_LENGTH = 128
#: intervals hz keeps by default (``ros2 topic hz``'s)
HZ_WINDOW = 10_000
#: how long echo, hz and info wait for the topic to appear (seconds; 0: as long as it takes)
TOPIC_TIMEOUT_S = 10.0
#: how long list waits for discovery before it prints (seconds)
LIST_SPIN_TIME_S = 1.0
#: depth of echo's and hz's subscriptions: room for a burst while the output is written
SUBSCRIPTION_DEPTH = 100


class TopicError(RuntimeError):
    """A topic, message type, field or domain that cannot be inspected; the message is one
    line naming the bad value."""


# --------------------------------------------------------------------------- messages

def _is_message(value: Any) -> bool:
    return hasattr(value, "get_fields_and_field_types")


def _plain(value: Any, truncate_length: int | None) -> Any:
    """A field value as YAML-ready plain data: messages as dicts, arrays as lists, bytes as
    the string of their characters (as ``ros2 topic echo`` shows a ``byte``); strings and
    sequences longer than ``truncate_length`` are cut and end with ``...``."""
    if _is_message(value):
        return message_to_dict(value, truncate_length)
    if isinstance(value, bytes):
        value = "".join(chr(b) for b in value)
    if isinstance(value, str):
        if truncate_length is not None and len(value) > truncate_length:
            return value[:truncate_length] + "..."
        return value
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, (list, tuple, array.array)):
        cut = truncate_length is not None and len(value) > truncate_length
        items = [_plain(v, truncate_length)
                 for v in (value[:truncate_length] if cut else value)]
        return items + ["..."] if cut else items
    if isinstance(value, np.generic):
        return value.item()
    return value


def message_to_dict(msg: Any, truncate_length: int | None = TRUNCATE_LENGTH) -> dict[str, Any]:
    """The fields of a ROS message, in definition order, as plain data (nested dicts,
    lists, numbers, strings)."""
    return {name: _plain(getattr(msg, name), truncate_length)
            for name in msg.get_fields_and_field_types()}


def _dump(data: Any) -> str:
    text = yaml.safe_dump(data, sort_keys=False, allow_unicode=True, width=sys.maxsize,
                          default_flow_style=False)
    return text[:-len("...\n")] if text.endswith("\n...\n") else text   # a bare scalar


def message_to_yaml(msg: Any, truncate_length: int | None = TRUNCATE_LENGTH) -> str:
    """A ROS message as the YAML ``ros2 topic echo`` prints (block style, one field a line,
    floats as YAML writes them: ``0.5``, ``1.0e-05``, ``.nan``)."""
    return _dump(message_to_dict(msg, truncate_length))


def value_to_yaml(value: Any, truncate_length: int | None = TRUNCATE_LENGTH) -> str:
    """What echo prints for ``value``: a message or a sequence in YAML block style, a
    number or string as its YAML scalar; ends with a newline."""
    return _dump(_plain(value, truncate_length))


def field_path(msg_class: type, field: str | None) -> tuple[str, ...]:
    """``--field a.b.c`` as ``("a", "b", "c")``, checked against ``msg_class``: TopicError
    naming the first part its message has no field of."""
    if not field:
        return ()
    parts = tuple(field.split("."))
    current: Any = msg_class()
    for i, part in enumerate(parts):
        if not _is_message(current) or part not in current.get_fields_and_field_types():
            where = ".".join(parts[:i]) or _type_name(msg_class)
            known = (", ".join(current.get_fields_and_field_types()) if _is_message(current)
                     else "none: not a message")
            raise TopicError(f"--field {field!r}: {where} has no field {part!r} (fields: "
                             f"{known})")
        current = getattr(current, part)
    return parts


def select_field(msg: Any, parts: Sequence[str]) -> Any:
    for part in parts:
        msg = getattr(msg, part)
    return msg


def _type_name(msg_class: type) -> str:
    module = msg_class.__module__.split(".")[0]
    return f"{module}/msg/{msg_class.__name__}"


def absolute_type(type_name: str) -> str:
    """``pkg/Type`` as ``pkg/msg/Type``, the form the graph reports."""
    parts = type_name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else type_name


def message_class(type_name: str) -> type:
    """The Python class of ``type_name`` (``pkg/msg/Type``, or ``pkg/Type``), imported from
    the installed ``pkg.msg``; TopicError naming the type when it is not installed."""
    parts = type_name.split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or parts[1] != "msg" or not all(parts):
        raise TopicError(f"message type {type_name!r}: expected <package>/msg/<Type>, e.g. "
                         "sensor_msgs/msg/JointState")
    package, _, name = parts
    try:
        msg_class = getattr(importlib.import_module(f"{package}.msg"), name)
    except (ImportError, AttributeError, ValueError) as err:
        raise TopicError(f"message type {type_name!r} is unknown: no {name} in the Python "
                         f"package {package}.msg ({type(err).__name__}; is it "
                         "installed in this environment?)") from None
    if not _is_message(msg_class):
        raise TopicError(f"message type {type_name!r}: {package}.msg.{name} is not a message")
    return msg_class


# --------------------------------------------------------------------------- QoS

def matching_qos(reliabilities: Iterable[str], durabilities: Iterable[str],
                 depth: int = 10) -> QoSProfile:
    """A QoS every offer accepts and that loses nothing a stricter one would get:
    reliable when every offer is (a reliable subscription refuses a best-effort
    publisher), transient_local when every offer is (a transient_local subscription refuses
    a volatile one); the policies are named in lower case (``reliable``, ``best_effort``,
    ``transient_local``, ``volatile``), as rosbag2 stores them."""
    reliabilities, durabilities = list(reliabilities), list(durabilities)
    reliable = not reliabilities or all(r == "reliable" for r in reliabilities)
    latched = bool(durabilities) and all(d == "transient_local" for d in durabilities)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(1, int(depth)),
                      reliability=(ReliabilityPolicy.RELIABLE if reliable
                                   else ReliabilityPolicy.BEST_EFFORT),
                      durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                                  else DurabilityPolicy.VOLATILE))


def qos_for_publishers(publishers: Sequence[Any], depth: int = 10) -> QoSProfile:
    """``matching_qos`` of the QoS the publishers (``get_publishers_info_by_topic``) offer."""
    return matching_qos([p.qos_profile.reliability.name.lower() for p in publishers],
                        [p.qos_profile.durability.name.lower() for p in publishers], depth)


# --------------------------------------------------------------------------- hz

@dataclass(frozen=True)
class HzStats:
    """Rate statistics over a window of intervals between consecutive messages."""

    rate_hz: float
    min_s: float
    max_s: float
    std_dev_s: float
    window: int       # messages in the window: one more than its intervals


def hz_statistics(intervals_s: Sequence[float]) -> HzStats | None:
    """Average rate (1 / mean interval), shortest and longest interval and their standard
    deviation (population), as ``ros2 topic hz`` computes them; None without an interval."""
    n = len(intervals_s)
    if n == 0:
        return None
    mean = sum(intervals_s) / n
    std = math.sqrt(sum((x - mean) ** 2 for x in intervals_s) / n)
    rate = 1.0 / mean if mean > 0 else math.inf
    return HzStats(rate, min(intervals_s), max(intervals_s), std, n + 1)


def format_hz(stats: HzStats) -> str:
    return (f"average rate: {stats.rate_hz:.3f}\n\tmin: {stats.min_s:.3f}s max: "
            f"{stats.max_s:.3f}s std dev: {stats.std_dev_s:.5f}s window: {stats.window}")


class HzWindow:
    """Receive times in, the newest ``window`` intervals kept; ``report`` is what hz prints
    each second: the statistics, ``no new messages`` when none came since the last report,
    None before the second message."""

    def __init__(self, window: int = HZ_WINDOW) -> None:
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise TopicError(f"--window {window!r}: must be an integer of at least 1")
        self.intervals: deque[float] = deque(maxlen=window)
        self._last_ns: int | None = None
        self._new = 0

    def add(self, t_ns: int) -> None:
        if self._last_ns is not None:
            self.intervals.append((t_ns - self._last_ns) * 1e-9)
        self._last_ns = t_ns
        self._new += 1

    def report(self) -> str | None:
        stats = hz_statistics(self.intervals)
        if stats is None:
            return None
        if self._new == 0:
            return "no new messages"
        self._new = 0
        return format_hz(stats)


# --------------------------------------------------------------------------- the session

def resolve_domain_id(domain_id: int | None, environ: dict[str, str] | None = None
                      ) -> int | None:
    """``--domain-id``, else ROS_DOMAIN_ID, checked (TopicError naming a bad one); None:
    neither, rmw's default domain 0."""
    if domain_id is None:
        text = (os.environ if environ is None else environ).get("ROS_DOMAIN_ID", "").strip()
        if not text:
            return None
        try:
            domain_id = int(text)
        except ValueError:
            raise TopicError(f"ROS_DOMAIN_ID={text!r}: not an integer") from None
        what = "ROS_DOMAIN_ID"
    else:
        what = "--domain-id"
    try:
        return validate_domain_id(domain_id, what)
    except ValueError as err:
        raise TopicError(str(err)) from None


def absolute_topic(topic: str) -> str:
    """``topic`` as a full name (``furuta/joint_states`` -> ``/furuta/joint_states``, as a
    node in the root namespace resolves it); TopicError when it is no valid name."""
    name = topic if topic.startswith("/") else "/" + topic
    try:
        validate_full_topic_name(name)
    except InvalidTopicNameException as err:
        reason = str(err).splitlines()[0]
        raise TopicError(f"topic {topic!r} is not a valid topic name: {reason}") from None
    return name


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


class RosSession:
    """A hidden node (``_rthcp_<what>_<pid>``) in an rclpy context of its own, with an
    executor; SIGINT and SIGTERM raise KeyboardInterrupt in the calling (main) thread, so
    the caller ends cleanly. ``wait_for`` and ``spin`` spin in slices short enough for a
    signal to be seen at once."""

    SLICE_S = 0.05

    def __init__(self, what: str, domain_id: int | None) -> None:
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(f"_rthcp_{what}_{os.getpid()}", context=self.context,
                                      enable_rosout=False, start_parameter_services=False)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._main = threading.current_thread() is threading.main_thread()
        if self._main:          # signal handlers can only be set there
            self._previous = {signal.SIGINT: signal.signal(signal.SIGINT, _interrupt),
                              signal.SIGTERM: signal.signal(signal.SIGTERM, _interrupt)}

    def spin_for(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while (left := deadline - time.monotonic()) > 0:
            self.executor.spin_once(timeout_sec=min(self.SLICE_S, left))

    def wait_for(self, predicate: Callable[[], Any], timeout_s: float) -> bool:
        """Spin until ``predicate()`` holds; False once ``timeout_s`` passed (0: never)."""
        deadline = time.monotonic() + timeout_s if timeout_s > 0 else math.inf
        while not predicate():
            if time.monotonic() >= deadline:
                return bool(predicate())
            self.executor.spin_once(timeout_sec=self.SLICE_S)
        return True

    def spin(self) -> None:
        """Until Ctrl-C (KeyboardInterrupt, for the caller to end on)."""
        while True:
            self.executor.spin_once(timeout_sec=self.SLICE_S)

    def topic_types(self) -> dict[str, list[str]]:
        return dict(self.node.get_topic_names_and_types())

    def wait_for_publishers(self, topic: str, timeout_s: float) -> list[str]:
        """The topic's types once it has a publisher; TopicError naming it after
        ``timeout_s`` without one."""
        if self.wait_for(lambda: self.node.count_publishers(topic) > 0
                         and topic in self.topic_types(), timeout_s):
            return self.topic_types()[topic]
        known = topic in self.topic_types()
        raise TopicError(f"topic {topic!r} " + ("has subscribers but no publisher"
                                                 if known else "not found: no publisher")
                         + f" after {timeout_s:g} s (rthcp topic list shows the topics)")

    def close(self) -> None:
        if self._main:
            signal.signal(signal.SIGINT, signal.SIG_IGN)     # a second Ctrl-C must not cut it
        try:
            self.executor.shutdown(timeout_sec=1.0)
            self.node.destroy_node()
            self.context.try_shutdown()
        finally:
            if self._main:
                for signum, handler in self._previous.items():
                    signal.signal(signum, handler)

    def __enter__(self) -> "RosSession":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _write(out: TextIO, text: str) -> None:
    out.write(text)
    out.flush()


def _single_type(topic: str, types: list[str]) -> str:
    if len(types) != 1:
        raise TopicError(f"topic {topic!r} has more than one type ({', '.join(types)}): "
                         "name the one to use")
    return types[0]


# --------------------------------------------------------------------------- the verbs

def _hidden(name: str) -> bool:
    """A hidden name: one of its tokens starts with ``_`` (``ros2 topic list`` skips them)."""
    return any(token.startswith("_") for token in name.split("/"))


def _plural(count: int, what: str) -> str:
    return f"{count} {what}{'' if count == 1 else 's'}"


def topic_list(*, domain_id: int | None = None, show_types: bool = False,
               count_only: bool = False, include_hidden: bool = False, verbose: bool = False,
               spin_time_s: float = LIST_SPIN_TIME_S, out: TextIO = sys.stdout) -> int:
    """``ros2 topic list [-t] [-c] [-v] [--include-hidden-topics]`` after ``spin_time_s`` of
    discovery."""
    domain_id = resolve_domain_id(domain_id)
    try:
        with RosSession("topic_list", domain_id) as session:
            session.spin_for(spin_time_s)
            topics = sorted((name, types) for name, types in session.topic_types().items()
                            if include_hidden or not _hidden(name))
            node = session.node
            if count_only:
                _write(out, f"{len(topics)}\n")
            elif verbose:
                lines = ["Published topics:"]
                lines += [f" * {name} [{', '.join(types)}] "
                          f"{_plural(node.count_publishers(name), 'publisher')}"
                          for name, types in topics if node.count_publishers(name)]
                lines += ["", "Subscribed topics:"]
                lines += [f" * {name} [{', '.join(types)}] "
                          f"{_plural(node.count_subscribers(name), 'subscriber')}"
                          for name, types in topics if node.count_subscribers(name)]
                _write(out, "\n".join(lines) + "\n\n")
            else:
                _write(out, "".join(f"{name} [{', '.join(types)}]\n" if show_types
                                    else f"{name}\n" for name, types in topics))
    except KeyboardInterrupt:
        pass
    return 0


def topic_echo(topic: str, type_name: str | None = None, *, domain_id: int | None = None,
               once: bool = False, field: str | None = None,
               truncate_length: int | None = TRUNCATE_LENGTH,
               timeout_s: float = TOPIC_TIMEOUT_S, out: TextIO = sys.stdout) -> int:
    """``ros2 topic echo TOPIC [TYPE] [--once] [--field F]``: each message as YAML, then
    ``---``; until Ctrl-C, or the first message with ``once``."""
    topic = absolute_topic(topic)
    domain_id = resolve_domain_id(domain_id)
    msg_class = message_class(type_name) if type_name else None
    parts = field_path(msg_class, field) if msg_class is not None else ()
    received = 0
    try:
        with RosSession("topic_echo", domain_id) as session:
            types = session.wait_for_publishers(topic, timeout_s)
            if type_name is None:
                type_name = _single_type(topic, types)
                msg_class = message_class(type_name)
                parts = field_path(msg_class, field)
            elif absolute_type(type_name) not in types:
                raise TopicError(f"topic {topic!r} has type {', '.join(types)}, not "
                                 f"{type_name!r}")

            def on_message(msg) -> None:
                nonlocal received
                if once and received:
                    return
                received += 1
                _write(out, value_to_yaml(select_field(msg, parts), truncate_length) + "---\n")

            qos = qos_for_publishers(session.node.get_publishers_info_by_topic(topic),
                                     SUBSCRIPTION_DEPTH)
            session.node.create_subscription(msg_class, topic, on_message, qos)
            session.wait_for(lambda: once and received > 0, 0)
    except KeyboardInterrupt:
        pass
    return 0


def topic_hz(topic: str, *, domain_id: int | None = None, window: int = HZ_WINDOW,
             timeout_s: float = TOPIC_TIMEOUT_S, out: TextIO = sys.stdout) -> int:
    """``ros2 topic hz TOPIC [--window N]``: every second, the rate over the newest
    ``window`` intervals (receive times on the monotonic clock); until Ctrl-C. Messages are
    taken serialized: nothing is deserialised, so a fast topic costs little."""
    topic = absolute_topic(topic)
    domain_id = resolve_domain_id(domain_id)
    stats = HzWindow(window)
    try:
        with RosSession("topic_hz", domain_id) as session:
            type_name = _single_type(topic, session.wait_for_publishers(topic, timeout_s))
            msg_class = message_class(type_name)
            qos = qos_for_publishers(session.node.get_publishers_info_by_topic(topic),
                                     SUBSCRIPTION_DEPTH)
            session.node.create_subscription(msg_class, topic,
                                             lambda data: stats.add(time.monotonic_ns()),
                                             qos, raw=True)

            def report() -> None:
                text = stats.report()
                if text is not None:
                    _write(out, text + "\n")

            session.node.create_timer(1.0, report)
            session.spin()
    except KeyboardInterrupt:
        pass
    return 0


#: how long info goes on discovering once the topic is found: the other endpoints
INFO_SETTLE_S = 0.5


def topic_info(topic: str, *, domain_id: int | None = None, verbose: bool = False,
               timeout_s: float = TOPIC_TIMEOUT_S, out: TextIO = sys.stdout) -> int:
    """``ros2 topic info TOPIC [-v]``: its type and publisher / subscription counts; with
    ``verbose`` every endpoint's node, GID and QoS."""
    topic = absolute_topic(topic)
    domain_id = resolve_domain_id(domain_id)
    try:
        with RosSession("topic_info", domain_id) as session:
            node = session.node
            own = node.get_name()

            def endpoints() -> tuple[list, list, list]:
                return (session.topic_types().get(topic, []),
                        [p for p in node.get_publishers_info_by_topic(topic)
                         if p.node_name != own],
                        [s for s in node.get_subscriptions_info_by_topic(topic)
                         if s.node_name != own])

            def known() -> bool:
                types, publishers, subscribers = endpoints()
                return bool(types) and bool(publishers or subscribers)

            # discovery brings the name before every endpoint (and a process leaving the
            # graph takes its endpoints first): a topic counts once a type and an endpoint
            # of another node are seen, again after the settle time
            found = False
            deadline = time.monotonic() + timeout_s
            while not found:
                left_s = max(0.0, deadline - time.monotonic())
                if not session.wait_for(known, left_s if left_s > 0 else 1e-3):
                    raise TopicError(f"topic {topic!r} not found after {timeout_s:g} s "
                                     "(rthcp topic list shows the topics)")
                session.spin_for(INFO_SETTLE_S)
                found = known() or time.monotonic() >= deadline
            types, publishers, subscribers = endpoints()
            if not verbose:
                lines = [f"Type: {'; '.join(types)}", f"Publisher count: {len(publishers)}",
                         f"Subscription count: {len(subscribers)}"]
                _write(out, "\n".join(lines) + "\n")
                return 0
            lines = [f"Type: {'; '.join(types)}", "", f"Publisher count: {len(publishers)}",
                     ""]
            for endpoint in publishers:
                lines += [str(endpoint), ""]
            lines += [f"Subscription count: {len(subscribers)}", ""]
            for endpoint in subscribers:
                lines += [str(endpoint), ""]
            _write(out, "\n".join(lines) + "\n")
    except KeyboardInterrupt:
        pass
    return 0
