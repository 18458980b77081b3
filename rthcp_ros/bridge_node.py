"""bridge: the pendulum (``backend: sim``, the twin; ``serial``, the robot) on the ROS graph.

Every tick one state is read and published on /furuta/joint_states (effort = the voltage held
during the tick that just ended), and the voltage the safety layer allows is written.
/furuta/command is written to the device on arrival (a command computed from state k is held
from then until the next, the time model of the delay-MDP runner); /rthcp/episode carries the
episode records; /furuta/reset ends the running episode, or starts the next when idle (a
call while a reset is under way is ignored).

What each tick decides (the SafetyLayer, homing, the episodes, the voltage written) is
``rthcp_core.graph.bridge_logic.BridgeLogic``; when the ticks run, how each state is stamped
onto ROS time, the order of publishing and writing, and the lock that keeps the threads
apart are ``rthcp_core.graph.bridge_clock.BridgeTicker``. This node declares the parameters,
opens the backend, converts states to JointState and reports /diagnostics. A tick that
raises (a fatal DeviceError: firmware of another protocol version) -> 0 V, /diagnostics at
ERROR with the error (``tick_error``), and the node ends with exit status 1. Stopping the
node (SIGINT, SIGTERM, a dead tick thread) commands 0 V and ends the running episode with a
truncated end record at its newest state.
"""
from __future__ import annotations

import json
import sys
import threading

from rclpy.duration import Duration
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import Trigger

from rthcp_core.config import SafetyConfig, SerialConfig
from rthcp_core.graph.bridge_clock import BridgeTicker, RosClock
from rthcp_core.graph.bridge_logic import BridgeLogic, make_backend
from rthcp_core.graph.node_params import BridgeParams
from rthcp_core.messages import JOINT_NAMES, EpisodeEvent, joint_state_fields
from rthcp_core.storage.cdr import JointStateFrame
from rthcp_ros import common

SUMMARY = "bridge: the Furuta pendulum (twin or robot) behind SafetyLayer, 50 Hz joint states."
RUN_SECTIONS = ["seed", "task", "physics", "twin"]
EXTRA_SECTIONS = {"safety": SafetyConfig, "serial": SerialConfig}


class BridgeNode(Node):
    def __init__(self) -> None:
        super().__init__("bridge")
        self.params, self.run, extras = common.declare_node_parameters(
            self, BridgeParams, RUN_SECTIONS, EXTRA_SECTIONS)
        self.safety_config: SafetyConfig = extras["safety"]
        self.task = self.run.task
        self.period_s = self.task.period_s
        # refuses inconsistent periods and limits (ConfigError) before the device is opened
        backend = make_backend(self.params.backend, self.run, self.safety_config,
                               extras["serial"])
        self.logic = BridgeLogic(backend, self.task, self.safety_config,
                                 simulated=self.params.backend == "sim",
                                 run_seed=self.run.seed, auto_reset=self.params.auto_reset,
                                 max_episodes=self.params.max_episodes,
                                 eval_every=self.params.eval_every, logger=self.get_logger())
        self.safety = self.logic.safety
        try:
            self.logic.backend.open()
        except Exception as err:  # noqa: BLE001 - DeviceError, OSError: say which device
            where = (f"serial.port = {extras['serial'].port!r}" if self.params.backend == "serial"
                     else f"backend = {self.params.backend!r}")
            raise common.StartupError(f"the device at {where} did not start: "
                                      f"{type(err).__name__}: {err}") from None

        self._lock = threading.Lock()          # held around every call into self.logic
        self._stop = threading.Event()
        self._state_frame = JointStateFrame(JOINT_NAMES)
        # the publish functions are looked up on the node at each call, so a wrapper
        # installed on it (a benchmark's timing) sees every tick
        self.ticks = BridgeTicker(self.logic, self._lock, RosClock(lambda: common.now_ns(self)),
                                  lambda *args: self._publish_state(*args),
                                  lambda event: self._publish_event(event),
                                  diagnostics_period_s=self.params.diagnostics_period_s)

        self.state_pub = self.create_publisher(JointState, common.JOINT_STATES,
                                               common.JOINT_STATES_QOS)
        self.episode_pub = self.create_publisher(String, common.EPISODE, common.EPISODE_QOS)
        self.create_subscription(Float64MultiArray, common.COMMAND, self.on_command,
                                 common.COMMAND_QOS)
        self.create_service(Trigger, common.RESET_SERVICE, self.on_reset)
        self.diagnostics = common.Diagnostics(self, self.params.diagnostics_period_s,
                                              self.collect)
        sys.setswitchinterval(0.0005)   # the tick thread must get the GIL back quickly
        # the executor thread (this one) and the tick thread inherit it
        self.realtime = common.set_realtime(self, self.params.realtime_priority)
        self._thread = common.start_worker(self, self._loop, "bridge-tick")
        self.get_logger().info(f"bridge ready: backend {self.params.backend}, dt "
                               f"{self.period_s} s, V_max {self.safety_config.max_voltage_v} V")

    # ---------------------------------------------------------------- callbacks

    def on_command(self, msg: Float64MultiArray) -> None:
        if len(msg.data) != 1:
            self.get_logger().warning(f"refused command with {len(msg.data)} elements "
                                      "(expected 1, volts)", throttle_duration_sec=1.0)
            return
        with self._lock:
            self.logic.command(float(msg.data[0]))

    def on_reset(self, request, response):
        """BridgeLogic.request_reset: ends the running episode, starts the next when idle,
        ignored while a reset is under way."""
        with self._lock:
            reply = self.logic.request_reset()
        response.success = True
        response.message = reply.message
        if not reply.accepted:
            self.get_logger().info(f"/furuta/reset {response.message}")
        return response

    def _loop(self) -> None:
        """The tick thread (common.start_worker): on any error the motor gets 0 V, /diagnostics
        says ERROR with the error, and the exception ends the node (status 1)."""
        try:
            self.ticks.run(self._stop, self.params.wait_for_subscribers,
                           self.state_pub.get_subscription_count)
        except Exception as err:  # noqa: BLE001 - the motor must see 0 V, then the node ends
            self.ticks.fail(err)
            try:     # now: the node ends before its diagnostics timer would fire again
                self.diagnostics.publish()
            except Exception:  # noqa: BLE001 - the original error matters more
                pass
            raise

    def _publish_state(self, stamp_ns: int, state, applied_v: float) -> None:
        """One JointState, published as CDR bytes packed in place (cdr.JointStateFrame):
        rclpy's conversion of a message object costs more than the publish itself."""
        _, position, velocity, effort = joint_state_fields(state, applied_v)
        self.state_pub.publish(self._state_frame.pack(stamp_ns, position, velocity, effort))

    def _publish_event(self, event: EpisodeEvent) -> None:
        self.episode_pub.publish(String(data=event.to_json()))

    # ---------------------------------------------------------------- reporting

    def values(self, fresh: bool = True) -> dict:
        """BridgeTicker.values: ``fresh=False`` takes the serial tick thread's percentiles."""
        return self.ticks.values(fresh, realtime=self.realtime)

    def collect(self):
        values = self.values(fresh=self.params.backend != "serial")
        if self.ticks.tick_error:   # no more joint states: whatever the phase says
            return (common.Diagnostics.ERROR, f"tick thread failed: {self.ticks.tick_error}",
                    values)
        if self.params.backend == "serial" and not values["serial_connected"]:
            return (common.Diagnostics.WARN, f"serial link {values['serial_phase']}: "
                    f"{values['serial_outage_cause'] or values['serial_last_error']}", values)
        if self.safety.tripped:
            return common.Diagnostics.WARN, f"safety trip: {self.safety.tripped}", values
        return common.Diagnostics.OK, f"{self.logic.phase} {self.logic.episode}", values

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)
        try:
            self.logic.backend.close()   # 0 V first, then release
        finally:
            self.ticks.end_running_episode("bridge stopped")
        # reliable delivery of the last states and records before the writers go away
        for publisher in (self.state_pub, self.episode_pub):
            publisher.wait_for_all_acked(Duration(seconds=1.0))
        print("SUMMARY " + json.dumps({"node": "bridge", **self.values(),
                                       "trips": dict(self.safety.trips)}), flush=True)


def main(argv: list[str] | None = None) -> int:
    return common.run_node("bridge", SUMMARY, BridgeParams, RUN_SECTIONS, BridgeNode, argv,
                           extra_sections=EXTRA_SECTIONS)


if __name__ == "__main__":
    sys.exit(main())
