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
    from rthcp_core.checkpoint import checkpoint_path, save_checkpoint
    from rthcp_core.config import ConfigError, RunConfig
    from rthcp_core.schedule import Learner

    td3 = Learner(dataclasses.replace(RunConfig(), algorithm="td3"), capacity=100)
    payload = td3.checkpoint_payload(step=1000, episode=2)
    save_checkpoint(checkpoint_path(tmp_path, 1000), payload)
    logger = SimpleNamespace(info=lambda text, **_: None)
    node = SimpleNamespace(checkpoint_dir=tmp_path, learner=Learner(RunConfig(), capacity=100),
                           get_logger=lambda: logger)
    with pytest.raises(ConfigError, match=r"checkpoint_00001000\.pt cannot be resumed.*"
                                          r"algorithm = 'td3' there, 'rthcp' here"):
        LearnerNode._resume(node)
