"""A node's worker threads: one that dies ends the node instead of leaving it looking alive.

The ROS-free half of ``rthcp_ros.common.start_worker``: what a thread does when an exception
escapes it (log it at fatal with its traceback, then ask the node to end) is the same for
every node and for the plain-Python tests that drive the nodes' logic.
"""
from __future__ import annotations

import sys
import threading
import traceback
from typing import Callable, Protocol


class Logger(Protocol):
    """What the nodes' ROS-free logic logs through: an rclpy node's logger, a
    ``logging.Logger``, or a test's recorder. One method per severity: rclpy refuses a call
    site that logs at two severities, so no code here picks the method at run time."""

    def info(self, text: str) -> None: ...
    def warning(self, text: str) -> None: ...
    def error(self, text: str) -> None: ...
    def fatal(self, text: str) -> None: ...


#: ``request_exit(reason)``: end the node, one of its threads died
RequestExit = Callable[[str], None]


def start_thread(target: Callable[[], None], name: str, logger: Logger,
                 request_exit: RequestExit) -> threading.Thread:
    """Start a daemon thread running ``target``; an exception escaping it is logged
    (fatal, with its traceback) and passed on as ``request_exit(reason)``, instead of a
    live process whose work silently stopped. ``target`` does its own cleanup (the bridge
    zeroes the motor) first."""
    def run() -> None:
        try:
            target()
        except BaseException as err:  # noqa: BLE001 - reported, and the node ends
            reason = f"{name} thread failed: {type(err).__name__}: {err}"
            try:
                logger.fatal(f"{reason}\n{traceback.format_exc()}")
            except Exception:  # noqa: BLE001 - logging after shutdown: stderr still works
                print(reason, file=sys.stderr, flush=True)
            request_exit(reason)

    thread = threading.Thread(target=run, name=name, daemon=True)
    thread.start()
    return thread
