"""Node processes and a watching node for a whole rthcp graph: what `make demo`
(``rthcp_ros.demo_graph``) and the real-process tests (``test/ros/harness.py``) share.

A node runs as ``python -m rthcp_ros.<node>_node --ros-args --params-file
config/<node>.yaml -p ...`` in a ROS_DOMAIN_ID of its own, its output in a log file. It runs
in a session of its own, so a terminal Ctrl-C reaches only the launching process, which
stops the nodes in the order it chooses; and it gets SIGTERM when the thread that started it
dies (Linux ``PR_SET_PDEATHSIG``), so a launcher killed outright leaves no node behind.
Stopping is SIGINT (the nodes' clean shutdown: final counters, closed bags, checkpoints),
sent once, then SIGKILL after a timeout.

``Probe`` is an rclpy node in the launching process, spinning in its own thread, that keeps
the newest parsed /diagnostics values of every node (``rthcp_core.graph.diagnostics``) and,
as asked, the episode records, the commands and a count of the joint states.

Nothing here imports rclpy until a Probe is made: the process handling runs without ROS.
"""
from __future__ import annotations

import itertools
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

from rthcp_core.graph.diagnostics import parse_value, status_node

REPO = Path(__file__).resolve().parents[1]
#: ROS_DOMAIN_ID values whose RTPS ports fit in 16 bits (7400 + 250 id + offsets)
DOMAIN_ID_MAX = 232
#: a free domain is looked for among this many candidates
DOMAIN_TRIES = 20
#: the topics a Probe can watch
WATCHABLE = ("diagnostics", "episode", "command", "joint_states")


# ---------------------------------------------------------------------------- domains

def validate_domain_id(value: int, what: str = "--domain-id") -> int:
    """``value`` if it is a usable ROS_DOMAIN_ID; ValueError naming ``what`` and it if not."""
    if isinstance(value, bool) or not isinstance(value, int) \
            or not 0 <= value <= DOMAIN_ID_MAX:
        raise ValueError(f"{what} {value}: must be in 0..{DOMAIN_ID_MAX}")
    return value


def discovery_port(domain_id: int) -> int:
    """The RTPS unicast discovery port of participant 0 in ``domain_id``: bound while any
    DDS participant of that domain runs on this machine."""
    return 7400 + 250 * validate_domain_id(domain_id, "domain") + 10


def domain_in_use(domain_id: int) -> bool:
    """Whether a participant of ``domain_id`` already runs here (its first port is taken)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        try:
            sock.bind(("127.0.0.1", discovery_port(domain_id)))
        except OSError:
            return True
    return False


def pick_domain_id(candidates: Iterable[int], tries: int = DOMAIN_TRIES) -> int:
    """The first of (at most ``tries``) ``candidates`` no participant here uses yet; the
    last one tried when all are in use (a graph of its own is then not certain)."""
    candidate = None
    for candidate in itertools.islice(candidates, tries):
        if not domain_in_use(candidate):
            return candidate
    if candidate is None:
        raise ValueError("pick_domain_id: no candidate domain")
    return candidate


def use_local_discovery() -> None:
    """DDS discovery on loopback only, for the nodes and this process's own participants,
    unless the environment says otherwise (rmw reads it when a context starts)."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


def node_env(domain_id: int, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment of a node: ``base`` (os.environ) in ``domain_id``, output unbuffered
    so that its log is current while it runs."""
    return dict(os.environ if base is None else base,
                ROS_DOMAIN_ID=str(validate_domain_id(domain_id, "ROS_DOMAIN_ID")),
                PYTHONUNBUFFERED="1")


# ---------------------------------------------------------------------------- processes

def _resolve_parent_death_hook() -> Callable[[], Any] | None:
    """A pre-exec hook that makes the child get SIGTERM when its parent thread dies (Linux
    prctl PR_SET_PDEATHSIG), or None where there is no prctl. libc and prctl are looked up
    once, here: the child runs the hook between fork and exec, where it must not import or
    load anything."""
    try:
        import ctypes
        prctl = ctypes.CDLL("libc.so.6", use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    pr_set_pdeathsig, sigterm = 1, int(signal.SIGTERM)
    return lambda: prctl(pr_set_pdeathsig, sigterm)


_PARENT_DEATH_HOOK = _resolve_parent_death_hook()


def summary_from_log(text: str) -> dict[str, Any] | None:
    """The last readable ``SUMMARY {json}`` line a node printed at shutdown (its final
    counters); None if it printed none."""
    found = None
    for line in text.splitlines():
        if line.startswith("SUMMARY "):
            try:
                found = json.loads(line[len("SUMMARY "):])
            except ValueError:
                pass
    return found


@dataclass
class NodeProcess:
    """One started process, its log file, and how it was ended."""

    name: str
    popen: subprocess.Popen
    log_path: Path
    interrupted: bool = False     # SIGINT sent: once, a second one cuts a shutdown short
    killed: bool = False          # SIGKILL sent, by kill() or by stop() after its timeout

    @property
    def returncode(self) -> int | None:
        """The exit status (negative: the signal that ended it); None while it runs."""
        return self.popen.poll()

    def running(self) -> bool:
        return self.popen.poll() is None

    def log(self) -> str:
        """What the process wrote so far; "" before its log file exists."""
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def wait_log(self, text: str, timeout_s: float = 60.0, poll_s: float = 0.2) -> bool:
        """Whether ``text`` appears in the log within ``timeout_s``; at once when the
        process has ended without writing it."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if text in self.log():
                return True
            if not self.running():
                return text in self.log()
            time.sleep(poll_s)
        return text in self.log()

    def interrupt(self) -> None:
        """SIGINT, the node's clean shutdown, unless it was sent already or it has ended."""
        if self.running() and not self.interrupted:
            self.interrupted = True
            self.popen.send_signal(signal.SIGINT)

    def stop(self, timeout_s: float) -> int:
        """SIGINT, then SIGKILL if it has not ended after ``timeout_s``: the exit status."""
        self.interrupt()
        try:
            return self.popen.wait(timeout_s)
        except subprocess.TimeoutExpired:
            return self.kill()

    def kill(self) -> int:
        """SIGKILL (a crash: no shutdown code runs) if it runs; the exit status."""
        if self.running():
            self.killed = True
            self.popen.kill()
        return self.popen.wait()


def start_process(name: str, cmd: Sequence[str], log_path: Path, env: Mapping[str, str],
                  cwd: Path = REPO, kind: type[NodeProcess] = NodeProcess) -> NodeProcess:
    """Start ``cmd`` with stdout and stderr into ``log_path`` (truncated), no stdin, in a
    session of its own, ending with the calling thread; ``kind`` is the NodeProcess class
    (a subclass that keeps more about the process)."""
    log_path = Path(log_path)
    with open(log_path, "w") as out:
        popen = subprocess.Popen(list(cmd), cwd=cwd, env=dict(env), stdout=out,
                                 stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                 start_new_session=True, preexec_fn=_PARENT_DEATH_HOOK)
    return kind(name, popen, log_path)


def node_command(node: str, params: Iterable[str] = (), params_file: bool | Path = True,
                 repo: Path = REPO) -> list[str]:
    """``python -m rthcp_ros.<node>_node --ros-args [--params-file F] [-p name:=value]...``;
    ``params_file`` True is the node's config/<node>.yaml, False none, a path that file."""
    cmd = [sys.executable, "-m", f"rthcp_ros.{node}_node", "--ros-args"]
    if params_file is True:
        params_file = repo / "config" / f"{node}.yaml"
    if params_file is not False:
        cmd += ["--params-file", str(params_file)]
    for param in params:
        cmd += ["-p", param]
    return cmd


def start_node(node: str, params: Iterable[str], log_path: Path, env: Mapping[str, str], *,
               name: str | None = None, params_file: bool | Path = True, repo: Path = REPO,
               kind: type[NodeProcess] = NodeProcess) -> NodeProcess:
    """Start rthcp node ``node`` (``bridge``, ``planner``...) as ``name`` (default: the
    node), from ``repo``, with ``env`` (``node_env``: its ROS_DOMAIN_ID)."""
    return start_process(name or node, node_command(node, params, params_file, repo),
                         log_path, env, cwd=repo, kind=kind)


# ---------------------------------------------------------------------------- the probe

class Probe:
    """An rclpy node in this process, in a context of its own on ``domain_id``, spinning in
    a daemon thread: the newest parsed /diagnostics values per node, and what else ``watch``
    names (``WATCHABLE``).

    ``diagnostics`` maps a node's name (``planner``) to its latest values, each parsed with
    ``parse`` (``rthcp_core.graph.diagnostics.parse_value``); ``episodes`` holds the
    /rthcp/episode records as received, ``commands`` (monotonic receive time, volts) per
    /furuta/command, ``joint_states`` counts /furuta/joint_states. ``on_status(node,
    values)`` and ``on_episode(text)`` run in the spin thread after each update, under
    ``lock``, which readers that need a consistent view hold too. A subscription counts as
    a subscriber of its topic (a bridge waiting for its joint-state subscribers counts a
    Probe that watches them), so a Probe watches only what it is asked to.
    """

    def __init__(self, domain_id: int, *, name: str = "probe",
                 watch: Iterable[str] = ("diagnostics",),
                 on_status: Callable[[str, dict[str, Any]], None] | None = None,
                 on_episode: Callable[[str], None] | None = None,
                 parse: Callable[[str], Any] = parse_value) -> None:
        self.domain_id = validate_domain_id(domain_id, "domain")
        self.watch = tuple(watch)
        unknown = sorted(set(self.watch) - set(WATCHABLE))
        if unknown:
            raise ValueError(f"Probe watch {unknown}: not one of {list(WATCHABLE)}")

        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        self.on_status = on_status
        self.on_episode = on_episode
        self.parse = parse
        self.lock = threading.Lock()
        self.diagnostics: dict[str, dict[str, Any]] = {}
        self.episodes: list[str] = []
        self.commands: list[tuple[float, float]] = []
        self.joint_states = 0
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=self.domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(name, context=self.context)
        self._create_entities()
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, name=f"{name}-spin", daemon=True)
        self._thread.start()

    def _create_entities(self) -> None:
        """The subscriptions ``watch`` names; a subclass adds its own publishers and
        subscriptions here, before the node spins."""
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray, String

        from rthcp_ros import common

        topics = {"diagnostics": (DiagnosticArray, common.DIAGNOSTICS, self._on_diagnostics,
                                  common.DIAGNOSTICS_QOS),
                  "episode": (String, common.EPISODE, self._on_episode, common.EPISODE_QOS),
                  "command": (Float64MultiArray, common.COMMAND, self._on_command,
                              common.COMMAND_QOS),
                  "joint_states": (JointState, common.JOINT_STATES, self._on_joint_state,
                                   common.JOINT_STATES_QOS)}
        for topic in self.watch:
            self.node.create_subscription(*topics[topic])

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:  # noqa: BLE001 - the context goes away at close
            pass

    def _on_diagnostics(self, msg) -> None:
        with self.lock:
            for status in msg.status:
                node = status_node(status.name)
                values = {kv.key: self.parse(kv.value) for kv in status.values}
                self.diagnostics[node] = values
                if self.on_status is not None:
                    self.on_status(node, values)

    def _on_episode(self, msg) -> None:
        with self.lock:
            self.episodes.append(msg.data)
            if self.on_episode is not None:
                self.on_episode(msg.data)

    def _on_command(self, msg) -> None:
        with self.lock:
            self.commands.append((time.monotonic(), float(msg.data[0])))

    def _on_joint_state(self, msg) -> None:
        with self.lock:
            self.joint_states += 1

    def diag(self, node: str, key: str, default: Any = None) -> Any:
        """The newest value of ``key`` from ``node``'s /diagnostics; ``default`` before it."""
        return self.diagnostics.get(node, {}).get(key, default)

    def wait_for(self, predicate: Callable[[], Any], timeout_s: float,
                 check: Callable[[], None] | None = None, poll_s: float = 0.1) -> bool:
        """Poll ``predicate`` until it holds or ``timeout_s`` passed; ``check`` runs between
        polls (and may raise: a node of the graph died)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate():
                return True
            if check is not None:
                check()
            time.sleep(poll_s)
        return bool(predicate())

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        self.context.try_shutdown()
        self._thread.join(timeout=1.0)
