"""What every rthcp node shares: QoS per topic, parameter declaration, diagnostics, main().

Parameters: each node declares the fields of its ``rthcp_core.graph.node_params.<Node>Params``
dataclass and the RunConfig sections it uses as dotted names (``task.max_voltage_v``), with
the dataclass fields' ``help`` as descriptions. ``run_config`` names a RunConfig YAML shared
by the nodes; its values become the defaults that ``--params-file`` / ``-p`` override. An
invalid or unknown parameter makes the node exit (status 2) with the parameter and value.
A worker thread that dies (``start_worker``) ends the node with status 1
(``EXIT_WORKER_FAILED``), its error logged: a node whose work stopped must not look alive.
"""
from __future__ import annotations

import dataclasses
import gc
import os
import signal
import sys
import threading
import time
from typing import Any, Callable, Mapping, Sequence

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from rthcp_core.config import ConfigError, RunConfig, from_dict, load_config
from rthcp_core.graph.diagnostics import diagnostic_values
from rthcp_core.graph.node_params import (NodeParameter, merge, parameter_table, require_known,
                                          unflatten)
from rthcp_core.graph.threads import start_thread
from rthcp_core.messages import EpisodeEvent, joint_state_sample, stamp_to_ns
from rthcp_core.topics import CHECKPOINT, COMMAND, DIAGNOSTICS, EPISODE, JOINT_STATES, PLAN
from rthcp_core.validation import InvalidInput

# ---------------------------------------------------------------------------- topics and QoS

# the topic names live in rthcp_core.topics; the nodes use them as common.<NAME>
RESET_SERVICE = "/furuta/reset"


def _qos(depth: int, latched: bool = False) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                                  else DurabilityPolicy.VOLATILE))


#: reliable, volatile: on loopback every state must arrive (recorded = published); depth 50
#: (1 s) so a subscriber stalled for a moment (the recorder flushing) catches up, not drops.
JOINT_STATES_QOS = _qos(50)
#: reliable, depth 50 (1 s): only the newest command matters to the bridge, but the recorder
#: must get every one, also after a 200 ms stall (depth 10 lost 6 in a run on a stalling VM).
COMMAND_QOS = _qos(50)
#: reliable, depth 50: a plan is small and each one must reach the executor and the recorder.
PLAN_QOS = _qos(50)
#: reliable, transient_local, depth 20: a node (recorder, learner) that joins late still gets
#: the latest boundaries; consumers ignore duplicates.
EPISODE_QOS = _qos(20, latched=True)
#: reliable, transient_local, depth 1: a restarted planner gets the newest weights at once.
CHECKPOINT_QOS = _qos(1, latched=True)
#: reliable, volatile, depth 10: the /diagnostics convention.
DIAGNOSTICS_QOS = _qos(10)

QOS_BY_TOPIC = {JOINT_STATES: JOINT_STATES_QOS, COMMAND: COMMAND_QOS, PLAN: PLAN_QOS,
                EPISODE: EPISODE_QOS, CHECKPOINT: CHECKPOINT_QOS, DIAGNOSTICS: DIAGNOSTICS_QOS}

#: parameters every rclpy node has; never "unknown"
_BUILTIN_PARAMETERS = {"use_sim_time", "start_type_description_service"}


# ---------------------------------------------------------------------------- parameters

def _ros_value(value: Any) -> Any:
    """A parameter value as rclpy returns it -> plain Python (arrays become lists)."""
    if isinstance(value, (str, bool, int, float)) or value is None:
        return value
    return list(value)


def _declare(node: Node, rows: Sequence[NodeParameter]) -> dict[str, Any]:
    """Declare each parameter of the table; the nested values the node was given."""
    values: dict[str, Any] = {}
    for row in rows:
        descriptor = ParameterDescriptor(name=row.name, description=row.description,
                                         dynamic_typing=True)
        values[row.name] = _ros_value(node.declare_parameter(row.name, row.default,
                                                             descriptor).value)
    return unflatten(values)


def declare_node_parameters(node: Node, params_cls: type, run_sections: Sequence[str] = (),
                            extra_sections: Mapping[str, type] | None = None
                            ) -> tuple[Any, RunConfig, dict[str, Any]]:
    """Declare and read the node's parameters (``node_params.parameter_table``, the list
    ``--help`` prints); ConfigError names any bad one.

    ``run_sections`` are the RunConfig fields the node exposes as parameters (top-level
    scalars like ``seed`` or whole sections like ``task``), with the ``run_config`` file's
    values as defaults; ``extra_sections`` are further config dataclasses (``safety`` ->
    SafetyConfig) returned built in the third value.
    """
    node_rows = parameter_table(params_cls())
    params = from_dict(params_cls, _declare(node, node_rows), params_cls.__name__)
    base = load_config(getattr(params, "run_config", "") or None)
    extra_sections = extra_sections or {}
    run_rows = parameter_table(run=base, run_sections=run_sections)
    extra_rows = parameter_table(extra_sections=extra_sections)
    exposed = _declare(node, run_rows)
    extra_values = _declare(node, extra_rows)
    extras = {section: from_dict(cls, extra_values.get(section, {}), cls.__name__)
              for section, cls in extra_sections.items()}
    given = set(getattr(node, "_parameter_overrides", {}) or {}) - _BUILTIN_PARAMETERS
    require_known(given, [row.name for row in node_rows + run_rows + extra_rows])
    run = from_dict(RunConfig, merge(dataclasses.asdict(base), exposed), "RunConfig")
    return params, run, extras


# ---------------------------------------------------------------------------- diagnostics

class Diagnostics:
    """Publishes one DiagnosticStatus named ``<node>: <what>`` at a fixed period."""

    OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR

    def __init__(self, node: Node, period_s: float,
                 collect: Callable[[], tuple[int, str, Mapping[str, Any]]]) -> None:
        self.node = node
        self.collect = collect
        self.publisher = node.create_publisher(DiagnosticArray, DIAGNOSTICS, DIAGNOSTICS_QOS)
        self.timer = node.create_timer(period_s, self.publish)

    def publish(self) -> None:
        level, message, values = self.collect()
        status = DiagnosticStatus(level=bytes([level]) if isinstance(level, int) else level,
                                  name=f"rthcp/{self.node.get_name()}", message=message,
                                  hardware_id="furuta")
        status.values = [KeyValue(key=k, value=v) for k, v in diagnostic_values(values)]
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.node.get_clock().now().to_msg()
        self.publisher.publish(array)


def set_realtime(node: Node, priority: int) -> bool:
    """SCHED_FIFO at ``priority`` for every thread of this process: the ones that exist (the
    middleware's receive threads too, or they would queue behind a busy planner) and, through
    the calling thread, the ones started later. False, with a warning, where not permitted."""
    if not priority:
        return False
    param = os.sched_param(priority)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, param)
        for tid in os.listdir("/proc/self/task"):
            try:
                os.sched_setscheduler(int(tid), os.SCHED_FIFO, param)
            except ProcessLookupError:   # a thread that just ended
                pass
    except (PermissionError, OSError, AttributeError) as err:
        node.get_logger().warning(f"realtime_priority = {priority}: not granted ({err}); "
                                  "running at normal priority")
        return False
    return True


def checked_joint_state(node: Node, msg):
    """The JointState as a checked ``JointSample``, or None: refused and logged, field named.

    No action is ever computed from a refused message.
    """
    stamp = msg.header.stamp
    try:
        return joint_state_sample(stamp_to_ns(stamp.sec, stamp.nanosec), msg.name,
                                  msg.position, msg.velocity, msg.effort)
    except InvalidInput as err:
        node.get_logger().warning(f"refused joint state: {err}", throttle_duration_sec=1.0)
        return None


def checked_episode_event(node: Node, msg) -> EpisodeEvent | None:
    """The /rthcp/episode record, or None: a malformed one is logged and ignored."""
    try:
        return EpisodeEvent.from_json(msg.data)
    except InvalidInput as err:
        node.get_logger().warning(f"ignored episode record: {err}")
        return None


def now_ns(node: Node) -> int:
    return node.get_clock().now().nanoseconds


# ---------------------------------------------------------------------------- main

def _help_text(prog: str, summary: str, params_cls: type, run_sections: Sequence[str],
               extra_sections: Mapping[str, type]) -> str:
    """The parameters ``declare_node_parameters`` declares, with the built-in defaults (a
    ``run_config`` file given at start-up replaces those of the RunConfig sections)."""
    lines = [f"usage: ros2 run rthcp_ros {prog} --ros-args --params-file config/{prog}.yaml "
             "[-p name:=value ...]", "", summary, "", "parameters:"]
    for row in parameter_table(params_cls(), RunConfig(), run_sections, extra_sections):
        lines.append(f"  {row.name} ({row.type_name}, default {row.default!r}): "
                     f"{row.description}")
    return "\n".join(lines)


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


EXIT_INVALID_PARAMETER = 2    # also: the hardware a node needs could not be started
EXIT_WORKER_FAILED = 1


class StartupError(Exception):
    """The node's parameters are valid, but what they point to could not be started (a
    device that is absent, or that speaks another protocol version): exit status 2, with
    the message, as for an invalid parameter, but not called one."""


class ExitRequest:
    """A node's request, from any thread, that ``run_node`` stop spinning and end the process
    with ``status``; the first request wins. ``run_node`` then runs the node's ``close()``
    (motor to 0 V, final records) as on Ctrl-C."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._event = threading.Event()
        self._wake: Callable[[], None] | None = None
        self.status = 0
        self.reason = ""

    @property
    def requested(self) -> bool:
        return self._event.is_set()

    def request(self, status: int, reason: str) -> None:
        with self._lock:
            if self._event.is_set():
                return
            self.status, self.reason = int(status), reason
            self._event.set()
            wake = self._wake
        if wake is not None:
            wake()

    def attach(self, wake: Callable[[], None]) -> None:
        """``wake`` (a guard condition's trigger) interrupts the executor's wait."""
        with self._lock:
            self._wake = wake


def exit_request(node: Node) -> ExitRequest:
    """The node's ExitRequest (created on first use)."""
    request = getattr(node, "_rthcp_exit_request", None)
    if request is None:
        request = ExitRequest()
        node._rthcp_exit_request = request
    return request


def start_worker(node: Node, target: Callable[[], None], name: str) -> threading.Thread:
    """Start a daemon thread running ``target``; an exception escaping it is logged with its
    traceback and ends the node (EXIT_WORKER_FAILED), instead of a live process whose work
    silently stopped (``rthcp_core.graph.threads.start_thread``)."""
    return start_thread(target, name, node.get_logger(),
                        lambda reason: exit_request(node).request(EXIT_WORKER_FAILED, reason))


def run_node(prog: str, summary: str, params_cls: type, run_sections: Sequence[str],
             factory: Callable[[], Node], argv: list[str] | None = None,
             threads: int = 1, extra_sections: Mapping[str, type] | None = None) -> int:
    """rclpy init, build the node, spin until Ctrl-C / SIGTERM or the node's ExitRequest
    (a dead worker: status 1), clean up (``node.close()``); returns the status.

    ``--help`` (before ``--ros-args``) lists the parameters and exits without ROS.
    """
    argv = list(sys.argv if argv is None else argv)
    own = argv[1:argv.index("--ros-args")] if "--ros-args" in argv else argv[1:]
    if "-h" in own or "--help" in own:
        print(_help_text(prog, summary, params_cls, run_sections, extra_sections or {}))
        return 0
    # Our own SIGINT/SIGTERM handling: the node's threads are stopped (and the motor zeroed)
    # before the context goes away, instead of rclpy invalidating it under them.
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    signal.signal(signal.SIGTERM, _interrupt)
    signal.signal(signal.SIGINT, _interrupt)
    node = None
    status = 0
    try:
        node = factory()
        request = exit_request(node)
        # a no-op callback: triggering it makes spin_once return, so the request is seen
        request.attach(node.create_guard_condition(lambda: None).trigger)
        gc.freeze()   # start-up objects (torch, messages) never scanned again: short GC pauses
        executor = (SingleThreadedExecutor() if threads <= 1
                    else MultiThreadedExecutor(num_threads=threads))
        executor.add_node(node)
        while rclpy.ok() and not request.requested:   # what executor.spin() loops on
            executor.spin_once()
        if request.requested:
            status = request.status
            print(f"{prog}: ending with status {status}: {request.reason}", file=sys.stderr,
                  flush=True)
    except ConfigError as err:
        print(f"{prog}: invalid parameter: {err}", file=sys.stderr, flush=True)
        status = EXIT_INVALID_PARAMETER
    except StartupError as err:
        print(f"{prog}: cannot start: {err}", file=sys.stderr, flush=True)
        status = EXIT_INVALID_PARAMETER
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)   # a second Ctrl-C must not cut cleanup
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        if node is not None:
            close = getattr(node, "close", None)
            if close is not None:
                close()
        _leave_the_graph(prog, node, status)
    return status


#: how long a stopped node may take to leave the middleware before it exits regardless
TEARDOWN_TIMEOUT_S = 10.0


def _leave_the_graph(prog: str, node: Node | None, status: int) -> None:
    """Flush, destroy the node and shut rclpy down, in a thread given TEARDOWN_TIMEOUT_S.

    Everything the node owns is already closed (``close()``: the motor at 0 V, the bag
    closed, the final checkpoint, the SUMMARY line); a middleware that does not come back
    from its teardown (a peer killed mid-handshake) must not keep the process alive until
    its supervisor kills it, so the process then exits with ``status`` at once.
    """
    def teardown() -> None:
        if node is not None:
            flush_publishers(node)
            node.destroy_node()
        if rclpy.ok():
            rclpy.try_shutdown()

    thread = threading.Thread(target=teardown, name="teardown", daemon=True)
    thread.start()
    thread.join(TEARDOWN_TIMEOUT_S)
    if thread.is_alive():
        print(f"{prog}: the middleware did not shut down within {TEARDOWN_TIMEOUT_S:.0f} s; "
              "exiting without it", file=sys.stderr, flush=True)
        os._exit(status)


#: how long a stopping node waits for its last messages to be acknowledged
FLUSH_TIMEOUT_S = 1.0


def flush_publishers(node: Node, timeout_s: float = FLUSH_TIMEOUT_S) -> bool:
    """Wait until every reliable subscriber has acknowledged what this node published.

    A node that exits at once takes its unacknowledged messages with it: the executor's
    last commands, stopped after the bridge, were missing from a recorder that was still
    running. Returns whether everything was acknowledged within ``timeout_s`` in all.
    """
    deadline = time.monotonic() + timeout_s
    acked = True
    for publisher in node.publishers:
        left_s = max(0.0, deadline - time.monotonic())
        acked = publisher.wait_for_all_acked(Duration(nanoseconds=int(left_s * 1e9))) and acked
    return acked
