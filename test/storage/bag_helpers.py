"""What the bag tests share: the topics and messages of a recorded episode, as the graph
publishes them."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from rthcp_core.messages import EpisodeEvent
from rthcp_core.storage.bag_writer import BagWriter, qos_profile_yaml
from rthcp_core.storage.cdr import (EPISODE_TOPIC, EPISODE_TYPE, encode, encode_episode_event,
                                    encode_joint_state, message, typestore)

JS = "/furuta/joint_states"
CMD = "/furuta/command"
PERIOD_NS = 20_000_000
T0_NS = 1_700_000_000_000_000_000
REPO = Path(__file__).resolve().parents[2]


def topics():
    return {JS: ("sensor_msgs/msg/JointState", qos_profile_yaml("best_effort", depth=5)),
            EPISODE_TOPIC: (EPISODE_TYPE, qos_profile_yaml("reliable", "transient_local")),
            CMD: ("std_msgs/msg/Float64MultiArray", None)}


def joint_state(k: int) -> bytes:
    rng = np.random.default_rng(k)
    return encode_joint_state(T0_NS + k * PERIOD_NS, ["rotor", "pendulum"], rng.normal(size=2),
                              rng.normal(size=2), [0.1 * k, 0.0])


def command(volts: float) -> bytes:
    store = typestore()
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
