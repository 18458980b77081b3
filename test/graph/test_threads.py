"""rthcp_core.graph.threads: a worker thread that dies is reported and ends its node."""
from __future__ import annotations

from rthcp_core.graph.threads import start_thread

from recording_logger import RecordingLogger

WAIT_S = 10.0


def test_a_thread_that_dies_is_logged_and_requests_the_exit():
    logs: list = []
    exits: list = []

    def target():
        raise ValueError("bad state")

    start_thread(target, "planner-worker", RecordingLogger(logs),
                 exits.append).join(WAIT_S)
    assert exits == ["planner-worker thread failed: ValueError: bad state"]
    assert logs[0][0] == "fatal" and logs[0][1].startswith(exits[0] + "\nTraceback")


def test_a_thread_that_returns_requests_nothing():
    logs: list = []
    exits: list = []
    start_thread(lambda: None, "planner-loader", RecordingLogger(logs),
                 exits.append).join(WAIT_S)
    assert logs == [] and exits == []
