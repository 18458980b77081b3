"""The learner node's bag scan, in-process without a graph: a bag that cannot be listed is
skipped alone, counted, and logged once, not on every poll."""
from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import yaml

from rthcp_core import bag
from rthcp_ros import learner_node
from rthcp_ros.learner_node import LearnerNode
from test_learner import write_bag

T0_NS = 1_700_000_000 * 10**9


def _scanner(root: Path) -> tuple[SimpleNamespace, list[str]]:
    warnings: list[str] = []
    logger = SimpleNamespace(warning=lambda text, **_: warnings.append(text))
    node = SimpleNamespace(bag_root=root, params=SimpleNamespace(stale_split_s=3600.0),
                           processed=set(), bag_problems={}, get_logger=lambda: logger)
    return node, warnings


def test_one_bag_that_cannot_be_listed_stops_no_other(tmp_path, monkeypatch):
    """relative_file_paths: 5 in one bag's metadata raised TypeError out of list_splits; the
    learner caught only BagError, logged it three times a second, and read no bag at all."""
    write_bag(tmp_path / "a_good", range(2), T0_NS, seed=1)
    write_bag(tmp_path / "b_bad", range(1), T0_NS + 100 * 10**9, seed=2)
    real = bag.list_splits

    def list_splits(directory, **kwargs):
        if Path(directory).name == "b_bad":
            raise TypeError("'int' object is not iterable")
        return real(directory, **kwargs)

    monkeypatch.setattr(learner_node, "list_splits", list_splits)
    node, warnings = _scanner(tmp_path)
    for _ in range(3):                                  # three polls
        splits = LearnerNode._new_splits(node)
    assert [s.name for s, _ in splits] == ["a_good_0.mcap", "a_good_1.mcap"]
    assert list(node.bag_problems) == [str(tmp_path / "b_bad")]
    assert len(warnings) == 1 and "b_bad, skipped: TypeError: 'int' object is not iterable" \
        in warnings[0]


def test_a_bag_of_another_compression_is_counted_and_named(tmp_path):
    write_bag(tmp_path / "a_good", range(2), T0_NS, seed=1)
    foreign = tmp_path / "b_zstd"
    write_bag(foreign, range(1), T0_NS + 100 * 10**9, seed=2)
    meta = yaml.safe_load((foreign / "metadata.yaml").read_text())
    meta["rosbag2_bagfile_information"].update(compression_format="zstd",
                                               compression_mode="FILE")
    (foreign / "metadata.yaml").write_text(yaml.safe_dump(meta))
    node, warnings = _scanner(tmp_path)
    assert len(LearnerNode._new_splits(node)) == 2
    assert len(node.bag_problems) == 1 and "compression_mode FILE (zstd)" in warnings[0]
    (foreign / "metadata.yaml").unlink()              # fixed (or gone): no longer counted
    LearnerNode._new_splits(node)
    assert node.bag_problems == {}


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
