"""The learner node's resume, in-process without a graph (its bag scan is bag.BagScanner,
tested in test_bag)."""
from __future__ import annotations

from types import SimpleNamespace

from rthcp_ros.learner_node import LearnerNode


def test_a_checkpoint_of_another_run_config_is_refused_naming_the_file_and_field(tmp_path):
    """A learner started on a checkpoint directory of another experiment (here the TD3
    baseline) must exit 2 (ConfigError) saying which checkpoint and which field, not resume
    it silently or die with a traceback."""
    import dataclasses

    import pytest
    from rthcp_core.storage.checkpoint import checkpoint_path, save_checkpoint
    from rthcp_core.config import ConfigError, RunConfig
    from rthcp_core.agent.schedule import Learner

    td3 = Learner(dataclasses.replace(RunConfig(), algorithm="td3"), capacity=100)
    payload = td3.checkpoint_payload(step=1000, episode=2)
    save_checkpoint(checkpoint_path(tmp_path, 1000), payload)
    logger = SimpleNamespace(info=lambda text, **_: None)
    node = SimpleNamespace(checkpoint_dir=tmp_path, learner=Learner(RunConfig(), capacity=100),
                           get_logger=lambda: logger)
    with pytest.raises(ConfigError, match=r"checkpoint_00001000\.pt cannot be resumed.*"
                                          r"algorithm = 'td3' there, 'rthcp' here"):
        LearnerNode._resume(node)


def test_a_backlog_of_splits_is_checkpointed_as_it_is_learned_not_at_its_end(tmp_path,
                                                                                 monkeypatch):
    """Behind the live stream one scan finds many splits, minutes of learning (the tenth
    session's demo: 21 at most, checkpoints 4 min apart): the planner must get the weights
    between them (throttled by announce_period_s inside _maybe_checkpoint), not after all."""
    import threading

    from rthcp_ros import learner_node

    monkeypatch.setattr(learner_node, "read_split_safely", lambda *a, **k: ([], None))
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
        _ingest=lambda messages: 0, _learn_episode=learn,
        _maybe_checkpoint=lambda force: checkpointed.append((learner.stats.version, force)))
    assert LearnerNode._poll_once(node) is True
    assert checkpointed == [(1, False), (2, False), (3, False)]
    assert node.splits_behind == 0 and node.splits_behind_max == 3
