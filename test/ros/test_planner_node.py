"""The planner node's message conversion, in-process without a graph: checkpoint
announcements it cannot parse are logged, not raised, and a plan's points become the
/rthcp/plan JointTrajectory. The decisions, the loader and the choice of d are tested in
test/graph/test_planner_worker.py."""
from __future__ import annotations

from types import SimpleNamespace

from rthcp_ros.planner_node import PlannerNode, plan_message

T0 = 1_700_000_000_123_456_789


def test_a_checkpoint_announcement_it_cannot_parse_is_logged_not_raised():
    """A deeply nested JSON announcement raised RecursionError out of on_checkpoint (it
    caught ValueError / TypeError / KeyError only): the callback took the node down."""
    warnings: list[str] = []
    announced: list[str] = []
    logger = SimpleNamespace(warning=warnings.append)
    node = SimpleNamespace(worker=SimpleNamespace(announce=announced.append),
                           get_logger=lambda: logger)
    for text in ("[" * 2_000 + "]" * 2_000, "[" * 100_000 + "]" * 100_000, '{"step": 1}'):
        PlannerNode.on_checkpoint(node, SimpleNamespace(data=text))
    assert len(warnings) == 3 and announced == []
    assert all(w.startswith("ignored checkpoint announcement") for w in warnings)
    PlannerNode.on_checkpoint(node, SimpleNamespace(data='{"path": "/c/a.pt", "step": 1}'))
    assert announced == ["/c/a.pt"] and len(warnings) == 3


def test_a_plan_is_stamped_with_its_state_and_has_one_rotor_effort_per_point():
    msg = plan_message(T0, [(0.04, 2.0), (0.06, -1.5), (1.0, 4.0)])
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_700_000_000, 123_456_789)
    assert msg.joint_names == ["rotor"]
    assert [list(p.effort) for p in msg.points] == [[2.0], [-1.5], [4.0]]
    assert [(p.time_from_start.sec, p.time_from_start.nanosec) for p in msg.points] == [
        (0, 40_000_000), (0, 60_000_000), (1, 0)]


def test_the_worker_logs_through_an_rclpy_logger_at_each_severity():
    """rclpy refuses a second severity from one call site (ValueError): the worker's logic
    calls the logger's own method per severity, so the node's logger takes every line."""
    from rclpy.logging import get_logger

    from rthcp_core.config import RunConfig
    from rthcp_core.graph.planner_worker import choose_delay
    from rthcp_core.graph.threads import start_thread

    logger = get_logger("planner_node_test")             # one logger, as Node.get_logger()
    exits: list = []

    def dies():
        raise ValueError("bad state")

    for _ in range(2):
        assert choose_delay(RunConfig(delay_steps=2), None, 20, 1.5, logger) == 2   # info
        start_thread(dies, "planner-worker", logger, exits.append).join(10.0)       # fatal
    assert exits == ["planner-worker thread failed: ValueError: bad state"] * 2
