"""planner: d-step MPC on the live joint states (``algorithm``: RT-HCP, RT-PETS, RT-TDMPC;
the TD3 baseline), one inference at a time.

On every d-th accepted /furuta/joint_states message (or the first one after the previous
inference finished, if it ran late) the callback hands the state to a worker thread and
returns. The worker plans H^p actions for ticks k+d ... with the rthcp_core controller, from
the d actions still pending for ticks k ... k+d-1, and publishes them on /rthcp/plan stamped
with the state's stamp.

Pending actions: the planner keeps a mirror ActionBuffer of the plans it published, ticked
by the same joint states the executor ticks on (ticks from their stamps, skipped ticks
included), and reads ``pending(k, d)`` from it. This is exact whenever the executor received
every plan (reliable QoS on one host), and needs no extra topic or round trip; the
executor's late/ignored counters on /diagnostics show when it would not be. The executor's
fallback is 0 V (ExecutorParams refuses any other), which the mirror predicts.

Episodes: at a start record the mirror is cleared and the first decision is due at the
episode's first state (0 V pending), as in the headless runner; a decision taken from the
previous episode's states is not published (rthcp_core.graph.planner_logic.PlannerLogic).

Weights: /rthcp/checkpoint announces a file; a loader thread reads it and stages the new
networks; the worker swaps them in between two decisions, never during one. Exploration
noise only in training episodes (the episode records say which). The decisions, the loader
and the choice of d are rthcp_core.graph.planner_worker.PlannerWorker; this node converts
messages and reports.
"""
from __future__ import annotations

import json
import sys
from typing import Sequence

import torch
from builtin_interfaces.msg import Duration
from rclpy.duration import Duration as RclDuration
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from rthcp_core.graph.node_params import PlannerParams
from rthcp_core.graph.planner_worker import PlannerWorker
from rthcp_core.messages import checkpoint_announcement_path, ns_to_stamp
from rthcp_core.validation import InvalidInput
from rthcp_ros import common

SUMMARY = ("planner: d-step MPC on the joint states -> /rthcp/plan (RT-HCP, RT-PETS, RT-TDMPC; "
           "TD3 acts on each state).")
RUN_SECTIONS = ["algorithm", "seed", "delay_steps", "torch_threads", "task", "physics",
                "model", "td3", "planner", "pets", "tdmpc"]


def plan_message(stamp_ns: int, points: Sequence[tuple[float, float]]) -> JointTrajectory:
    """The /rthcp/plan message: stamped with the state planned from, one rotor effort (V)
    per point, due ``time_from_start`` after that stamp."""
    msg = JointTrajectory()
    msg.header.stamp.sec, msg.header.stamp.nanosec = ns_to_stamp(stamp_ns)
    msg.joint_names = ["rotor"]
    for t_s, volts in points:
        sec, nanosec = ns_to_stamp(int(round(t_s * 1e9)))
        msg.points.append(JointTrajectoryPoint(
            effort=[volts], time_from_start=Duration(sec=sec, nanosec=nanosec)))
    return msg


class PlannerNode(Node):
    def __init__(self) -> None:
        super().__init__("planner")
        self.params, self.run, _ = common.declare_node_parameters(self, PlannerParams,
                                                                  RUN_SECTIONS)
        # before any thread starts: the worker and the loader inherit it
        self.realtime = common.set_realtime(self, self.params.realtime_priority)
        torch.set_num_threads(self.run.torch_threads)
        self.period_s = self.run.task.period_s
        self.refused_states = 0
        # the start networks, d (fixed or calibrated) and the warm-up, before subscribing
        self.worker = PlannerWorker(self.run, self.params, self._publish, self.get_logger(),
                                    self._request_exit)
        self.delay_steps = self.worker.delay_steps

        self.plan_pub = self.create_publisher(JointTrajectory, common.PLAN, common.PLAN_QOS)
        # episode records first: with a start record and its state both waiting, the start
        # applies at its state (subscriptions are taken in creation order)
        self.create_subscription(String, common.EPISODE, self.on_episode, common.EPISODE_QOS)
        self.create_subscription(JointState, common.JOINT_STATES, self.on_joint_state,
                                 common.JOINT_STATES_QOS)
        self.create_subscription(String, common.CHECKPOINT, self.on_checkpoint,
                                 common.CHECKPOINT_QOS)
        self.diagnostics = common.Diagnostics(self, self.params.diagnostics_period_s,
                                              self.collect)
        self.worker.start()

    # ---------------------------------------------------------------- what the worker calls

    def _publish(self, stamp_ns: int, points: Sequence[tuple[float, float]]) -> None:
        self.plan_pub.publish(plan_message(stamp_ns, points))

    def _request_exit(self, reason: str) -> None:
        common.exit_request(self).request(common.EXIT_WORKER_FAILED, reason)

    # ---------------------------------------------------------------- callbacks

    def on_joint_state(self, msg: JointState) -> None:
        sample = common.checked_joint_state(self, msg)
        if sample is None:
            self.refused_states += 1
            return
        self.worker.on_state(sample.stamp_ns, sample.state)

    def on_episode(self, msg: String) -> None:
        event = common.checked_episode_event(self, msg)
        if event is not None:
            self.worker.on_episode(event)

    def on_checkpoint(self, msg: String) -> None:
        try:
            path = checkpoint_announcement_path(msg.data)
        except InvalidInput as err:
            self.get_logger().warning(f"ignored checkpoint announcement: {err}")
            return
        self.worker.announce(path)

    # ---------------------------------------------------------------- reporting

    def values(self) -> dict:
        return self.worker.values(self.realtime, self.plan_pub.get_subscription_count(),
                                  self.refused_states)

    def collect(self):
        values = self.values()
        worker = self.worker
        if worker.decision_failures:
            return (common.Diagnostics.ERROR, f"{worker.decision_failures} decisions failed",
                    values)
        if worker.schedule.late:
            return (common.Diagnostics.WARN, f"{worker.schedule.late} decisions late "
                    f"(T_i p99 {values['t_i_ms_p99']:.1f} ms vs d dt "
                    f"{self.delay_steps * self.period_s * 1e3:.0f} ms)", values)
        return common.Diagnostics.OK, f"d = {self.delay_steps}", values

    def close(self) -> None:
        self.worker.stop(timeout_s=2.0)
        self.plan_pub.wait_for_all_acked(RclDuration(seconds=1.0))
        print("SUMMARY " + json.dumps({"node": "planner", **self.values()}), flush=True)


def main(argv: list[str] | None = None) -> int:
    return common.run_node("planner", SUMMARY, PlannerParams, RUN_SECTIONS, PlannerNode, argv)


if __name__ == "__main__":
    sys.exit(main())
