"""BagLearner, the learner node without ROS, driven on bags written with the bag writer: a
closed split is learned from once, a backlog is checkpointed between its splits at most once
per announce period, old checkpoints are deleted, a restart resumes and only refills, damaged
and crash-left splits are handled as the node's log says. Seeded twin episodes, a fake clock.
"""
from __future__ import annotations

import dataclasses
import os
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from rthcp_core.agent.schedule import Learner
from rthcp_core.config import ConfigError, RunConfig
from rthcp_core.graph.bag_learner import EPISODE_FIELDS, REFUSED_LOG_PERIOD_S, BagLearner
from rthcp_core.graph.node_params import LearnerParams
from rthcp_core.graph.transitions import EpisodeData
from rthcp_core.storage.bag_reader import read_split_safely
from rthcp_core.storage.bag_writer import BagWriter
from rthcp_core.storage.cdr import EPISODE_TOPIC, EPISODE_TYPE, JOINT_STATE_TYPE
from rthcp_core.storage.checkpoint import (checkpoint_path, list_checkpoints, load_checkpoint,
                                           save_checkpoint)
from rthcp_core.topics import JOINT_STATES

from support.twin_bags import DT_NS, write_twin_bag

TICKS = 40                         # per episode: 39 transitions
T0_NS = 1_700_000_000 * 10**9
PERIOD_S = 10.0                    # announce_period_s


def small_run() -> RunConfig:
    """TD3 from the 32nd transition on, small networks, no model fit: milliseconds a split."""
    run = RunConfig()
    return dataclasses.replace(
        run, td3=dataclasses.replace(run.td3, hidden_sizes=[16, 16], batch_size=16),
        schedule=dataclasses.replace(run.schedule, learning_starts=32,
                                     model_fit_first=10**6, imagination_updates=0))


class Clock:
    """A monotonic clock the test moves."""

    def __init__(self, now: float = 1000.0) -> None:
        self.now = now

    def __call__(self) -> float:
        return self.now


class FakeNode:
    """The node's side: the announcements it would publish (path, version, step, time) and
    the lines it would log (level, text); its ``info``, ``warning`` and ``error`` are the
    logger BagLearner gets."""

    def __init__(self, clock: Clock) -> None:
        self.clock = clock
        self.announced: list[tuple[Path, int, int, float]] = []
        self.logged: list[tuple[str, str]] = []
        self._sites: dict[tuple[str, int], str] = {}

    def announce(self, path: Path, version: int, step: int) -> None:
        self.announced.append((path, version, step, self.clock()))

    def _log(self, level: str, text: str) -> None:
        # as an rclpy logger: one call site logs at one severity (ValueError otherwise)
        caller = sys._getframe(2)
        site = (caller.f_code.co_filename, caller.f_lineno)
        assert self._sites.setdefault(site, level) == level, f"{site} logs at two levels"
        self.logged.append((level, text))

    def info(self, text: str) -> None:
        self._log("info", text)

    def warning(self, text: str) -> None:
        self._log("warning", text)

    def error(self, text: str) -> None:
        self._log("error", text)

    def lines(self, level: str) -> list[str]:
        return [text for lvl, text in self.logged if lvl == level]


def make_learner(tmp_path: Path, clock: Clock | None = None,
                 **params) -> tuple[BagLearner, FakeNode]:
    clock = clock or Clock()
    node = FakeNode(clock)
    values = {"bag_dir": str(tmp_path / "bags"), "checkpoint_dir": str(tmp_path / "ckpt"),
              "announce_period_s": PERIOD_S, "poll_period_s": 0.01, **params}
    learner = BagLearner(small_run(), LearnerParams(**values), node.announce, node,
                         clock=clock)
    return learner, node


def write_bag(directory: Path, episodes: range, seed: int, t0_ns: int = T0_NS,
              chunk_duration_s: float = 1.0) -> int:
    """A bag like the recorder's of TICKS-tick twin episodes; the transitions in it."""
    return write_twin_bag(directory, episodes, seed, t0_ns, TICKS, chunk_duration_s)


def slow_learning(learner: BagLearner, clock: Clock, seconds: float) -> None:
    """Each episode learned from takes ``seconds`` on the clock."""
    learn_recorded = learner.learner.learn_recorded

    def timed(transitions, learn):
        clock.now += seconds
        return learn_recorded(transitions, learn=learn)

    learner.learner.learn_recorded = timed


def episode_rows(tmp_path: Path) -> list[str]:
    return (tmp_path / "ckpt" / "episodes.csv").read_text().splitlines()


def test_a_closed_split_is_learned_from_once(tmp_path):
    expected = write_bag(tmp_path / "bags" / "run", range(2), seed=1)
    learner, node = make_learner(tmp_path)
    assert learner.poll_once() is True
    values = learner.values()
    assert values["real_transitions"] == values["observed_transitions"] == expected == 78
    assert values["td3_updates"] == expected - 32 + 1 and values["version"] > 0
    assert values["splits_read"] == 2 and values["episodes"] == 2
    assert values["splits_skipped"] == values["states_refused"] == 0
    # the first checkpoint comes at once, between the splits (8 updates: transitions 32-39)
    assert [(v, s) for _, v, s, _ in node.announced] == [(8, 39)]
    assert learner.poll_once() is False                   # nothing new: nothing read again
    assert learner.values()["real_transitions"] == expected
    assert learner.values()["td3_updates"] == values["td3_updates"]
    rows = episode_rows(tmp_path)
    assert rows[0] == ",".join(EPISODE_FIELDS) and len(rows) == 3
    assert rows[1].startswith("0,0,0,39,") and rows[2].startswith("1,0,0,39,")


def test_a_backlog_is_checkpointed_between_splits_at_most_once_per_period(tmp_path):
    write_bag(tmp_path / "bags" / "run", range(5), seed=2)
    clock = Clock()
    learner, node = make_learner(tmp_path, clock)
    slow_learning(learner, clock, 0.6 * PERIOD_S)         # a split: 6 s of learning
    assert learner.poll_once() is True
    # after splits 1, 3 and 5 (t = 6, 18, 30 s): never two within one period
    assert [t - 1000.0 for *_, t in node.announced] == [6.0, 18.0, 30.0]
    assert [step for _, _, step, _ in node.announced] == [39, 117, 195]
    times = [t for *_, t in node.announced]
    assert all(b - a >= PERIOD_S for a, b in zip(times, times[1:]))
    assert learner.announced_version == learner.learner.stats.version
    path, version, step, _ = node.announced[-1]
    assert path == checkpoint_path(tmp_path / "ckpt", step).resolve() and path.is_file()
    assert learner.splits_behind == 0 and learner.splits_behind_max == 5
    learner.maybe_checkpoint(force=False)                 # unchanged since: nothing new
    assert len(node.announced) == 3


def test_a_backlog_of_splits_is_checkpointed_as_it_is_learned_not_at_its_end(tmp_path,
                                                                                 monkeypatch):
    """Behind the live stream one scan finds many splits, minutes of learning (21 at most
    in a demo run, checkpoints 4 min apart): the planner must get the weights between them
    (throttled by announce_period_s inside maybe_checkpoint), not after all."""
    from rthcp_core.graph import bag_learner

    monkeypatch.setattr(bag_learner, "read_split_safely", lambda *a, **k: ([], None))
    splits = [tmp_path / f"split_{i}.mcap" for i in range(3)]
    learner = SimpleNamespace(stats=SimpleNamespace(version=0))
    checkpointed = []

    def learn(episode, update):
        learner.stats.version += 1

    node = SimpleNamespace(
        scanner=SimpleNamespace(new_splits=lambda processed: [(s, False) for s in splits]),
        processed=set(), learned=set(), replay_only=set(), splits_behind=0,
        splits_behind_max=0, _stop=threading.Event(), learner=learner,
        builder=SimpleNamespace(pop_finished=lambda: ["an episode"]),
        _ingest=lambda messages: 0, learn_episode=learn,
        maybe_checkpoint=lambda force: checkpointed.append((learner.stats.version, force)))
    assert BagLearner.poll_once(node) is True
    assert checkpointed == [(1, False), (2, False), (3, False)]
    assert node.splits_behind == 0 and node.splits_behind_max == 3


def test_checkpoints_beyond_keep_checkpoints_are_deleted_oldest_first(tmp_path):
    write_bag(tmp_path / "bags" / "run", range(4), seed=3)
    clock = Clock()
    learner, node = make_learner(tmp_path, clock, keep_checkpoints=2)
    slow_learning(learner, clock, PERIOD_S)               # every split: a checkpoint
    learner.poll_once()
    assert [step for _, _, step, _ in node.announced] == [39, 78, 117, 156]
    kept = list_checkpoints(tmp_path / "ckpt")
    assert [step for step, _ in kept] == [117, 156]
    assert [path.resolve() for _, path in kept] == [p for p, *_ in node.announced[-2:]]
    assert len(node.lines("info")) == 4 and all(
        text.startswith("checkpoint version ") for text in node.lines("info"))


def test_a_restart_resumes_and_refills_without_updates_then_learns_what_is_new(tmp_path):
    expected = write_bag(tmp_path / "bags" / "run_a", range(2), seed=4)
    first, _ = make_learner(tmp_path)
    first.poll_once()
    first.maybe_checkpoint(force=True)                    # the node's close()
    saved = first.values()
    step, newest = list_checkpoints(tmp_path / "ckpt")[-1]
    assert step == expected and saved["checkpoint_version"] == saved["version"]
    payload = load_checkpoint(newest)
    assert "replay" not in payload and "imagined" not in payload
    assert len(payload["ros"]["learned_splits"]) == 2 and payload["ros"]["episodes"] == 2
    rows = episode_rows(tmp_path)

    learner, node = make_learner(tmp_path)
    resumed = learner.resume()
    assert resumed == (newest, saved["version"], expected)
    # announced again at once: a planner started after the restart gets the weights
    assert [(p, v, s) for p, v, s, _ in node.announced] == [(newest.resolve(),
                                                              saved["version"], expected)]
    assert node.lines("info")[0].startswith(f"resumed from {newest}: version "
                                             f"{saved['version']}, step {expected}, 2 splits")
    assert learner.poll_once() is True
    values = learner.values()
    assert values["real_transitions"] == expected          # the replay buffer is refilled
    for key in ("td3_updates", "version", "episodes", "observed_transitions"):
        assert values[key] == saved[key], key              # ... and nothing is learned twice
    assert episode_rows(tmp_path) == rows
    learner.maybe_checkpoint(force=True)                   # the networks did not change
    assert len(node.announced) == 1

    more = write_bag(tmp_path / "bags" / "run_b", range(2, 3), seed=5,
                     t0_ns=T0_NS + 10**12)
    assert learner.poll_once() is True
    values = learner.values()
    assert values["real_transitions"] == expected + more
    assert values["observed_transitions"] == saved["observed_transitions"] + more
    assert values["td3_updates"] == saved["td3_updates"] + more
    assert values["episodes"] == 3 and len(episode_rows(tmp_path)) == len(rows) + 1
    assert [step for _, _, step, _ in node.announced] == [expected, expected + more]


def test_a_checkpoint_of_another_run_config_is_refused_naming_the_file_and_field(tmp_path):
    """A learner started on a checkpoint directory of another experiment (here the TD3
    baseline) must exit 2 (ConfigError) saying which checkpoint and which field, not resume
    it silently or die with a traceback."""
    td3 = Learner(dataclasses.replace(RunConfig(), algorithm="td3"), capacity=100)
    payload = td3.checkpoint_payload(step=1000, episode=2)
    save_checkpoint(checkpoint_path(tmp_path / "ckpt", 1000), payload)
    learner, node = make_learner(tmp_path)
    learner.learner = Learner(RunConfig(), capacity=100)
    with pytest.raises(ConfigError, match=r"checkpoint_00001000\.pt cannot be resumed.*"
                                          r"algorithm = 'td3' there, 'rthcp' here"):
        learner.resume()
    assert node.announced == []


def test_a_damaged_closed_split_is_skipped_with_a_warning_naming_it(tmp_path):
    write_bag(tmp_path / "bags" / "run", range(2), seed=6)
    damaged = tmp_path / "bags" / "run" / "run_0.mcap"
    damaged.write_bytes(damaged.read_bytes()[: damaged.stat().st_size // 2])
    learner, node = make_learner(tmp_path)
    assert learner.poll_once() is True
    (warning,) = node.lines("warning")
    assert warning.startswith("skipping damaged bag file: ") and str(damaged) in warning
    values = learner.values()
    assert values["splits_skipped"] == 1 and values["splits_read"] == 2
    assert values["real_transitions"] == TICKS - 1 and values["episodes"] == 1
    assert learner.poll_once() is False and len(node.lines("warning")) == 1   # read once


def test_a_crash_left_split_is_learned_from_as_far_as_it_goes(tmp_path):
    """A recorder killed in its second episode: the newest split is cut short, never
    listed, untouched since; its complete chunks are learned from, the episode closed
    truncated (learned from, its return not logged)."""
    crashed = tmp_path / "bags" / "run"
    expected = write_bag(crashed, range(1), seed=7)
    write_bag(tmp_path / "source", range(1, 2), seed=8, t0_ns=T0_NS + TICKS * DT_NS,
              chunk_duration_s=0.2)                      # 10 ticks a chunk
    full = (tmp_path / "source" / "source_0.mcap").read_bytes()
    cut = crashed / "run_1.mcap"
    cut.write_bytes(full[: len(full) * 3 // 4])
    old = time.time() - 60
    os.utime(cut, (old, old))
    kept, _ = read_split_safely(cut, keep_partial=True)
    recovered = sum(topic == JOINT_STATES for topic, _, _ in kept) - 1
    assert 0 < recovered < TICKS - 1
    learner, node = make_learner(tmp_path, stale_split_s=1.0)
    assert learner.poll_once() is True
    (warning,) = node.lines("warning")
    assert warning.startswith(f"{cut}: left unfinished by a recorder that died; recovered "
                              f"{len(kept)} messages, {recovered} transitions (1 episodes "
                              "cut short) [damaged bag file, kept ")
    values = learner.values()
    assert values["real_transitions"] == expected + recovered
    assert values["splits_recovered"] == 1 and values["messages_recovered"] == len(kept)
    assert values["splits_skipped"] == 0 and values["episodes"] == 1
    assert len(episode_rows(tmp_path)) == 2


def test_refused_recorded_messages_are_counted_and_logged_once_per_period(tmp_path):
    clock = Clock()
    learner, node = make_learner(tmp_path, clock)
    topics = {JOINT_STATES: JOINT_STATE_TYPE, EPISODE_TOPIC: EPISODE_TYPE}
    for name, offset in (("a", 0.0), ("b", 1.0), ("c", REFUSED_LOG_PERIOD_S)):
        with BagWriter(tmp_path / "bags" / name, topics) as bag:
            for k in range(3):
                bag.write(JOINT_STATES, b"\x00\x01\x00\x00\x05", T0_NS + k)
            bag.write(EPISODE_TOPIC, b"\x00\x01", T0_NS + 5)
        clock.now = 1000.0 + offset
        learner.poll_once()
    assert learner.states_refused == 9 and learner.episode_records_refused == 3
    # three bags at t = 0, 1 and 5 s: the first and the third are logged
    warnings = node.lines("warning")
    assert len(warnings) == 2 and all(w.startswith(f"refused recorded {JOINT_STATES} "
                                                   "message: ") for w in warnings)
    assert learner.values()["real_transitions"] == 0


def test_run_logs_a_failed_poll_and_goes_on_until_stopped(tmp_path):
    learner, node = make_learner(tmp_path)
    polls = []

    def poll() -> bool:
        polls.append(len(polls))
        if len(polls) == 1:
            raise RuntimeError("disk hiccup")
        learner.stop()
        return True

    learner.poll_once = poll
    learner.run()
    assert polls == [0, 1]
    assert node.lines("error") == ["learner step failed: RuntimeError: disk hiccup"]


def test_an_episode_missing_ticks_is_learned_from_but_its_return_not_logged(tmp_path):
    # a recorder started mid-episode: its partial return was logged as the episode's
    learned = []
    node = SimpleNamespace(
        learner=SimpleNamespace(
            learn_recorded=lambda transitions, learn: learned.append(len(transitions)),
            stats=SimpleNamespace(version=0, observed_transitions=0)),
        episodes=0, last_return={"train": float("nan"), "eval": float("nan")},
        best_eval_return=float("nan"), checkpoint_dir=tmp_path, clock=time.monotonic,
        _t0=time.monotonic(), log=SimpleNamespace(info=lambda text: None))
    node._append_episode_row = lambda e, kind: BagLearner._append_episode_row(node, e, kind)
    partial = EpisodeData(5, True, False, [object()] * 199, 199.0, missing_ticks=300)
    whole = EpisodeData(6, True, False, [object()] * 199, 150.0, missing_ticks=0)
    for episode in (partial, whole):
        BagLearner.learn_episode(node, episode, update=True)
    assert learned == [199, 199]
    assert node.episodes == 1 and node.best_eval_return == 150.0
    rows = (tmp_path / "episodes.csv").read_text().splitlines()
    assert len(rows) == 2 and rows[1].startswith("6,1,0,199,150.000")
