"""executor: plays one buffered action per joint state; never waits for the planner.

Subscribes /furuta/joint_states (the clock: each accepted state is one tick, its stamp says
which: ticks no state came for, in a serial outage, are skipped), /rthcp/plan and
/rthcp/episode; publishes /furuta/command (std_msgs/Float64MultiArray, one element, volts).
A plan is stamped with the state it was planned from; that stamp names the executor's tick k
and the points' time_from_start = (d + j) dt the ticks k + d + j it fills in the rthcp_core
ActionBuffer. A tick no plan covers plays 0 V and counts a gap; gaps are counted inside
episodes once a planned action has played (start-up and homing are not gaps). An episode
start drops the previous episode's actions and plays 0 V for its first d ticks, no gaps, as
the headless runner does (rthcp_core.graph.executor_logic.ExecutorLogic).
"""
from __future__ import annotations

import json
import os
import sys

from rclpy.duration import Duration
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String
from trajectory_msgs.msg import JointTrajectory

from rthcp_core.config import ConfigError
from rthcp_core.graph.diagnostics import Rolling
from rthcp_core.graph.executor_logic import NO_PLAN_WARNING_S, ExecutorLogic
from rthcp_core.graph.node_params import ExecutorParams
from rthcp_core.messages import stamp_to_ns
from rthcp_core.validation import InvalidInput
from rthcp_ros import common

SUMMARY = "executor: one buffered action per joint state (ActionBuffer), 0 V on a gap."


class ExecutorNode(Node):
    def __init__(self) -> None:
        super().__init__("executor")
        self.params, self.run, _ = common.declare_node_parameters(self, ExecutorParams,
                                                                  ["task"])
        task = self.run.task
        try:
            self.logic = ExecutorLogic(task.period_s, task.max_voltage_v,
                                       self.params.fallback_voltage_v,
                                       self.params.out_of_bounds)
        except InvalidInput as err:
            raise ConfigError(str(err)) from None
        self.realtime = common.set_realtime(self, self.params.realtime_priority)
        self.refused_states = 0
        self.plan_latency_ms = Rolling()   # state stamp -> plan received
        self.state_age_ms = Rolling()      # state stamp -> state received

        self.command_pub = self.create_publisher(Float64MultiArray, common.COMMAND,
                                                 common.COMMAND_QOS)
        # the episode records first: when a start record and its state are both waiting, the
        # executor takes subscriptions in creation order, so the start applies at its state
        self.create_subscription(String, common.EPISODE, self.on_episode, common.EPISODE_QOS)
        self.create_subscription(JointState, common.JOINT_STATES, self.on_joint_state,
                                 common.JOINT_STATES_QOS)
        self.create_subscription(JointTrajectory, common.PLAN, self.on_plan, common.PLAN_QOS)
        self.diagnostics = common.Diagnostics(self, self.params.diagnostics_period_s,
                                              self.collect)
        self._msg = Float64MultiArray()
        self.get_logger().info(f"executor ready: dt {task.period_s} s, V_max "
                               f"{task.max_voltage_v} V, fallback "
                               f"{self.params.fallback_voltage_v} V")

    # ---------------------------------------------------------------- callbacks

    def on_joint_state(self, msg: JointState) -> None:
        sample = common.checked_joint_state(self, msg)
        if sample is None:
            self.refused_states += 1
            return
        voltage_v, _ = self.logic.on_state(sample.stamp_ns)
        self._msg.data = [voltage_v]
        self.command_pub.publish(self._msg)
        self.state_age_ms.add((common.now_ns(self) - sample.stamp_ns) * 1e-6)
        if self.logic.waiting_too_long():
            self.get_logger().warning(
                f"no plan on {common.PLAN} in {NO_PLAN_WARNING_S:.0f} s since the first joint "
                f"state: playing {voltage_v} V; is a planner running on ROS_DOMAIN_ID "
                f"{os.environ.get('ROS_DOMAIN_ID', '0')} (it may still be calibrating or "
                "compiling)?")
        if self.logic.consecutive_gaps == 1:
            self.get_logger().warning(f"gap at tick {self.logic.tick}: no planned action, "
                                      f"sending {voltage_v} V", throttle_duration_sec=1.0)

    def on_plan(self, msg: JointTrajectory) -> None:
        received_ns = common.now_ns(self)
        stamp_ns = stamp_to_ns(msg.header.stamp.sec, msg.header.stamp.nanosec)
        try:
            self.logic.on_plan(stamp_ns, [p.time_from_start.sec + 1e-9 * p.time_from_start.nanosec
                                          for p in msg.points], [p.effort for p in msg.points])
        except InvalidInput as err:
            self.get_logger().warning(f"refused plan stamped {stamp_ns}: {err}",
                                      throttle_duration_sec=1.0)
            return
        self.plan_latency_ms.add((received_ns - stamp_ns) * 1e-6)

    def on_episode(self, msg: String) -> None:
        event = common.checked_episode_event(self, msg)
        if event is None:
            return
        self.logic.on_episode(event)

    # ---------------------------------------------------------------- reporting

    def values(self) -> dict:
        return {**self.logic.counters(), "states_refused": self.refused_states,
                "realtime": self.realtime,
                # who gets the commands (bridge, recorder...): discovery can take seconds
                "command_subscribers": self.command_pub.get_subscription_count(),
                "plan_latency_ms_p50": self.plan_latency_ms.percentile(50),
                "plan_latency_ms_p99": self.plan_latency_ms.percentile(99),
                "plan_latency_ms_max": self.plan_latency_ms.max(),
                "state_age_ms_p99": self.state_age_ms.percentile(99)}

    def collect(self):
        values = self.values()
        if not self.logic.armed:
            return common.Diagnostics.WARN, "waiting for the first plan", values
        if self.logic.gaps:
            return common.Diagnostics.WARN, f"{self.logic.gaps} gaps", values
        return common.Diagnostics.OK, "no gaps", values

    def close(self) -> None:
        self.command_pub.wait_for_all_acked(Duration(seconds=1.0))   # the last commands
        print("SUMMARY " + json.dumps({"node": "executor", **self.values()}), flush=True)


def main(argv: list[str] | None = None) -> int:
    return common.run_node("executor", SUMMARY, ExecutorParams, ["task"], ExecutorNode, argv)


if __name__ == "__main__":
    sys.exit(main())
