"""`rthcp bag play`: a recorded bag published again, as ``ros2 bag play`` does, with rclpy only.

Each message goes out as the raw CDR it was recorded as (a publisher's ``publish(bytes)``:
nothing is deserialised), on a publisher with the QoS its recording offered (the bag's
``offered_qos_profiles``: reliable and transient_local only where every recorded publisher
was; the graph's own QoS for one of its topics recorded without profiles). Timing follows
the recording: message k is due ``(t_k - t_start - offset) / rate`` after play starts,
``t_start`` the bag's first message, and the player sleeps on the monotonic clock until
then; every due time is from the start, so lateness does not add up over a long bag.
``schedule`` is that arithmetic alone. ``--loop`` starts over after the last message until
Ctrl-C, which ends play cleanly (status 0).
"""
from __future__ import annotations

import itertools
import math
import sys
import time
from dataclasses import dataclass
from typing import Callable, Iterable, Iterator, Sequence, TextIO

from rclpy.qos import QoSProfile

from rthcp_core.storage.bag_info import BagSummary, TopicSummary, bag_info, bag_messages
from rthcp_core.storage.bag_reader import BagError
from rthcp_core.validation import InvalidInput
from rthcp_ros import common
from rthcp_ros.inspect_topics import RosSession, matching_qos, message_class, resolve_domain_id

#: depth of a played topic recorded without a depth (or with 0, as rmw reports remote ones)
DEFAULT_DEPTH = 10
#: how long play waits at the end for reliable subscribers to acknowledge the last messages
ACK_TIMEOUT_S = 2.0


@dataclass(frozen=True)
class Due:
    """One message to publish ``at_s`` seconds after play (or the loop) started."""

    at_s: float
    topic: str
    log_time_ns: int
    data: bytes


def check_timing(rate: float, start_offset_s: float) -> None:
    """InvalidInput naming ``--rate`` unless it is a positive number, ``--start-offset``
    unless it is a number of seconds >= 0."""
    if not (isinstance(rate, (int, float)) and math.isfinite(rate) and rate > 0):
        raise InvalidInput(f"--rate {rate!r}: must be a positive number")
    if not (isinstance(start_offset_s, (int, float)) and math.isfinite(start_offset_s)
            and start_offset_s >= 0):
        raise InvalidInput(f"--start-offset {start_offset_s!r}: must be a number of seconds "
                           ">= 0")


def schedule(messages: Iterable[tuple[str, int, bytes]], start_ns: int, rate: float = 1.0,
             start_offset_s: float = 0.0) -> Iterator[Due]:
    """The messages (topic, log time, CDR) with their due times: ``(t - start_ns -
    offset) / rate`` seconds; those recorded before ``start_ns + offset`` are skipped.
    The arguments are checked at once (``check_timing``), the messages as they come."""
    check_timing(rate, start_offset_s)
    offset_ns = int(round(start_offset_s * 1e9))
    return (Due((t_ns - start_ns - offset_ns) * 1e-9 / rate, topic, t_ns, data)
            for topic, t_ns, data in messages if t_ns - start_ns - offset_ns >= 0)


def playback_qos(topic: TopicSummary) -> QoSProfile:
    """The publisher QoS for ``topic``: what its recorded publishers offered
    (``matching_qos``, the deepest history recorded), else the graph's own QoS for one of
    its topics, else reliable and volatile, depth 10."""
    profiles = topic.offered_qos_profiles
    if not profiles:
        return common.QOS_BY_TOPIC.get(topic.name) or matching_qos([], [], DEFAULT_DEPTH)
    depths = [p.get("depth") for p in profiles if isinstance(p.get("depth"), int)]
    return matching_qos([str(p.get("reliability")) for p in profiles],
                        [str(p.get("durability")) for p in profiles],
                        max(depths, default=0) or DEFAULT_DEPTH)


def select_topics(summary: BagSummary, topics: Sequence[str] | None) -> list[TopicSummary]:
    """The bag's topics to play: all, or those named (BagError naming one it lacks)."""
    if not topics:
        return list(summary.topics)
    chosen = []
    for name in topics:
        found = summary.topic(name if name.startswith("/") else "/" + name)
        if found is None:
            raise BagError(summary.path, f"--topics {name!r}: not in the bag (topics: "
                                         f"{', '.join(t.name for t in summary.topics)})")
        chosen.append(found)
    return chosen


def play_messages(dues: Iterable[Due], publish: Callable[[str, bytes], None],
                  clock: Callable[[], float] = time.monotonic,
                  sleep: Callable[[float], None] = time.sleep) -> int:
    """Publish each message once its due time has come on ``clock``, counted from the
    first call; returns how many were published."""
    started = clock()
    count = 0
    for due in dues:
        wait_s = started + due.at_s - clock()
        if wait_s > 0:
            sleep(wait_s)
        publish(due.topic, due.data)
        count += 1
    return count


def play(bag: str, *, rate: float = 1.0, topics: Sequence[str] | None = None,
         loop: bool = False, start_offset_s: float = 0.0, domain_id: int | None = None,
         delay_s: float = 0.0, wait_for_subscribers: int = 0,
         log: TextIO = sys.stderr) -> int:
    """``ros2 bag play BAG``: see the module docstring. ``wait_for_subscribers`` holds the
    first message until every played topic has that many subscribers (so nothing goes out
    before they are matched), then ``delay_s`` passes, then play starts."""
    summary = bag_info(bag)
    chosen = select_topics(summary, topics)
    names = [t.name for t in chosen]
    classes = {t.name: message_class(t.type) for t in chosen}
    check_timing(rate, start_offset_s)
    domain_id = resolve_domain_id(domain_id)
    played = 0

    def publish(topic: str, data: bytes) -> None:
        nonlocal played
        publishers[topic].publish(data)
        played += 1

    try:
        with RosSession("bag_play", domain_id) as session:
            node = session.node
            publishers = {t.name: node.create_publisher(classes[t.name], t.name,
                                                        playback_qos(t)) for t in chosen}
            if wait_for_subscribers > 0:
                session.wait_for(lambda: all(p.get_subscription_count() >= wait_for_subscribers
                                             for p in publishers.values()), 0)
            if delay_s > 0:
                time.sleep(delay_s)
            print(f"playing {summary.path}: {sum(t.message_count for t in chosen)} messages "
                  f"on {len(chosen)} topics at rate {rate:g}" + (", looping" if loop else ""),
                  file=log, flush=True)
            for _ in itertools.count() if loop else range(1):
                dues = schedule(bag_messages(summary, names), summary.start_ns, rate,
                                start_offset_s)
                if play_messages(dues, publish) == 0:
                    break                          # nothing to play: no loop to spin in
            common.flush_publishers(node, ACK_TIMEOUT_S)
    except KeyboardInterrupt:
        pass
    print(f"played {played} messages", file=log, flush=True)
    return 0
