"""The planner node's loader thread, in-process without a graph: a checkpoint it cannot use,
for whatever reason, is logged and counted and the node plans on with its old weights."""
from __future__ import annotations

import threading
from types import SimpleNamespace

from rthcp_core.storage.checkpoint import checkpoint_path, save_checkpoint
from rthcp_core.config import RunConfig, from_dict
from rthcp_core.agent.schedule import Learner
from rthcp_ros import planner_node
from rthcp_ros.planner_node import PlannerNode


def _loader(path: str) -> tuple[SimpleNamespace, list[str]]:
    """What ``_load`` uses of the node; the first warning stops the loop."""
    warnings: list[str] = []
    stop = threading.Event()
    logger = SimpleNamespace(warning=lambda text: (warnings.append(text), stop.set()))
    node = SimpleNamespace(_stop=stop, _load_cond=threading.Condition(), _load_queue=[path],
                           swap_failures=0, version=3, _staged=None,
                           run=from_dict(RunConfig, {"td3": {"hidden_sizes": [16, 16]}}),
                           get_logger=lambda: logger)
    return node, warnings


def test_any_error_while_loading_keeps_the_old_weights_and_the_loader_alive(monkeypatch):
    """A checksum-valid but malformed payload raised TypeError / ValueError / RuntimeError,
    which _load did not catch: the loader thread died and took the planner node with it."""
    def broken(payload, expected=None):
        raise RuntimeError("Expected a CPUGeneratorImplState of size 5056")

    monkeypatch.setattr(planner_node, "load_checkpoint", lambda path: {})
    monkeypatch.setattr(planner_node, "networks_from_payload", broken)
    node, warnings = _loader("ckpt.pt")
    PlannerNode._load(node)                      # returns (stopped), does not raise
    assert node.swap_failures == 1 and node._staged is None
    assert warnings == ["checkpoint ckpt.pt not loaded, keeping version 3: RuntimeError: "
                        "Expected a CPUGeneratorImplState of size 5056"]


def test_a_checkpoint_of_another_configuration_is_not_swapped_in(tmp_path):
    foreign = from_dict(RunConfig, {"td3": {"hidden_sizes": [16, 16]},
                                    "task": {"max_voltage_v": 8.0}})
    path = save_checkpoint(checkpoint_path(tmp_path, 7),
                           Learner(foreign, capacity=20).checkpoint_payload(7, 1))
    node, warnings = _loader(str(path))
    PlannerNode._load(node)
    assert node.swap_failures == 1 and node._staged is None
    assert "ConfigError" in warnings[0] and "task.max_voltage_v = 8.0 there, 4.0 here" \
        in warnings[0]


def test_a_checkpoint_announcement_it_cannot_parse_is_logged_not_raised():
    """A deeply nested JSON announcement raised RecursionError out of on_checkpoint (it
    caught ValueError / TypeError / KeyError only): the callback took the node down."""
    warnings: list[str] = []
    logger = SimpleNamespace(warning=warnings.append)
    node = SimpleNamespace(_load_cond=threading.Condition(), _load_queue=[],
                           get_logger=lambda: logger)
    for text in ("[" * 2_000 + "]" * 2_000, "[" * 100_000 + "]" * 100_000, '{"step": 1}'):
        PlannerNode.on_checkpoint(node, SimpleNamespace(data=text))
    assert len(warnings) == 3 and node._load_queue == []
    assert all(w.startswith("ignored checkpoint announcement") for w in warnings)
    PlannerNode.on_checkpoint(node, SimpleNamespace(data='{"path": "/c/a.pt", "step": 1}'))
    assert node._load_queue == ["/c/a.pt"] and len(warnings) == 3
