"""Bags as the recorder writes them, of twin episodes under random voltages: what the
learner's tests (the node process and its ROS-free logic) learn from."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from rthcp_core.config import RunConfig
from rthcp_core.messages import EpisodeEvent, joint_state_fields
from rthcp_core.storage.bag_writer import BagWriter
from rthcp_core.storage.cdr import (EPISODE_TOPIC, EPISODE_TYPE, JOINT_STATE_TYPE,
                                    encode_episode_event, encode_joint_state)
from rthcp_core.system.twin import make_env
from rthcp_core.topics import JOINT_STATES

DT_NS = 20_000_000


def write_twin_bag(directory: Path, episodes: range, seed: int, t0_ns: int, ticks: int,
                   chunk_duration_s: float = 1.0) -> int:
    """One split per episode of ``ticks`` joint states (start and end records around them),
    the twin reset with ``seed + episode`` and driven by actions uniform in [-1, 1] drawn
    from ``seed``; returns the transitions in the bag (``ticks - 1`` an episode)."""
    env = make_env(RunConfig())
    rng = np.random.default_rng(seed)
    topics = {JOINT_STATES: JOINT_STATE_TYPE, EPISODE_TOPIC: EPISODE_TYPE}
    with BagWriter(directory, topics, split_on_episode=True,
                   chunk_duration_s=chunk_duration_s) as bag:
        tick = 0
        for episode in episodes:
            bag.new_split()
            obs, _ = env.reset(seed=seed + episode)
            volts = 0.0
            for k in range(ticks):
                stamp = t0_ns + tick * DT_NS
                if k == 0:
                    bag.write(EPISODE_TOPIC, encode_episode_event(
                        EpisodeEvent("start", episode, tick, stamp)), stamp)
                names, pos, vel, eff = joint_state_fields(obs, volts)
                bag.write(JOINT_STATES, encode_joint_state(stamp, names, pos, vel, eff), stamp)
                if k == ticks - 1:
                    bag.write(EPISODE_TOPIC, encode_episode_event(
                        EpisodeEvent("end", episode, tick, stamp)), stamp + 1)
                action = float(rng.uniform(-1, 1))
                volts = 4.0 * action
                obs, *_ = env.step(np.array([action]))
                tick += 1
    return len(episodes) * (ticks - 1)
