"""planner: RT-HCP d-step MPC on the live joint states, one inference at a time.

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
noise only in training episodes (the episode records say which).
"""
from __future__ import annotations

import json
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np
import torch
from builtin_interfaces.msg import Duration
from rclpy.duration import Duration as RclDuration
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from rthcp_core.storage.checkpoint import CheckpointError, load_checkpoint
from rthcp_core.config import ConfigError
from rthcp_core.agent.controllers import make_controller
from rthcp_core.graph.diagnostics import Rolling
from rthcp_core.messages import checkpoint_announcement_path, ns_to_stamp, plan_points
from rthcp_core.agent.model import make_model
from rthcp_core.graph.node_params import PlannerParams
from rthcp_core.agent.planner import HybridPlanner
from rthcp_core.graph.planner_logic import DecisionJob, PlannerLogic, networks_from_payload
from rthcp_core.agent.td3 import TD3Agent
from rthcp_core.validation import InvalidInput
from rthcp_ros import common

SUMMARY = "planner: RT-HCP hybrid CEM d-step MPC (or TD3) on the joint states -> /rthcp/plan."
RUN_SECTIONS = ["algorithm", "seed", "delay_steps", "torch_threads", "task", "physics",
                "model", "td3", "planner"]


@dataclass
class _Job:
    decision: DecisionJob
    stamp_ns: int
    state: np.ndarray


class PlannerNode(Node):
    def __init__(self) -> None:
        super().__init__("planner")
        self.params, self.run, _ = common.declare_node_parameters(self, PlannerParams,
                                                                  RUN_SECTIONS)
        run = self.run
        # before any thread starts: the worker and the loader inherit it
        self.realtime = common.set_realtime(self, self.params.realtime_priority)
        torch.set_num_threads(run.torch_threads)
        self.task = run.task
        self.period_s = run.task.period_s
        self.version = -1                    # checkpoint version planned with (-1: initial)
        self.learner_step = 0                # the learner's step of that checkpoint
        if self.params.checkpoint:
            try:
                model, agent, meta = networks_from_payload(load_checkpoint(
                    self.params.checkpoint), expected=run)
            except (CheckpointError, InvalidInput, ConfigError) as err:
                raise ConfigError(f"checkpoint = {self.params.checkpoint!r}: {err}") from None
            self.version = int(meta.get("version", 0))
            self.learner_step = int(meta.get("step", 0))
        else:
            model = make_model(run.model, run.physics, run.task, seed=run.seed)
            agent = TD3Agent(run.td3, run.seed)
        self.train_ticks = 0                 # training-episode states seen (noise schedule)
        # the noise schedule goes on from the learner's step, or from the states seen here
        self.controller = make_controller(
            run, model, agent, training_step=lambda: max(self.train_ticks, self.learner_step))
        self.hybrid: HybridPlanner | None = self.controller.planner
        self.plan_times_ms = Rolling()
        self.delay_steps = self._choose_delay()
        self._warm_up()

        # the executor's fallback is 0 V (ExecutorParams refuses others): the mirror's too
        self.logic = PlannerLogic(self.delay_steps, self.period_s, fallback_action=0.0)
        self.schedule = self.logic.schedule
        self.explore = self.params.explore_without_episode
        self.refused_states = 0
        self.swaps = 0
        self.swap_failures = 0
        self.decision_failures = 0           # decisions that raised (no plan was sent)
        self.load_ms = Rolling()
        self._job: _Job | None = None
        self._newest_sample = None         # the newest accepted joint state (a late start)
        self._planned_generation = 0         # episode of the last decision (warm start)
        self._staged = None                  # (model, agent, version, step) to swap in
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._load_queue: list[str] = []
        self._load_cond = threading.Condition()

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
        # a worker or loader dying (an error outside one decision) ends the node: a planner
        # that no longer plans, or no longer takes new weights, must not look healthy
        self._worker = common.start_worker(self, self._work, "planner-worker")
        self._loader = common.start_worker(self, self._load, "planner-loader")

    # ---------------------------------------------------------------- start-up

    def _choose_delay(self) -> int:
        run = self.run
        if run.algorithm == "td3":          # RunConfig refuses d > 1 for TD3
            return 1
        if run.delay_steps > 0:             # RunConfig refuses d > planner.horizon
            self.get_logger().info(f"d = {run.delay_steps} (fixed by delay_steps)")
            return run.delay_steps
        from rthcp_core.headless.calibrate import calibrated_delay, decision_times, format_table, \
            table_row
        cfg = run.planner
        margin = self.params.calibration_margin

        def measure() -> dict:
            times = decision_times(self.controller, n=self.params.calibration_plans,
                                   pending_steps=2, warmup=5, seed=run.seed)
            row = table_row(times, cfg.horizon, self.period_s)
            self.get_logger().info(
                f"calibration (Table I), P={cfg.population} I={cfg.iterations} "
                f"threads={cfg.threads} dtype={cfg.dtype}, {row['n']} plans:\n"
                f"{format_table([row])}")
            return row

        # the graph's other nodes start at the same time: spread the attempts out
        d, _ = calibrated_delay(measure, cfg.horizon, self.period_s, margin, pause_s=2.0)
        self.get_logger().info(f"-> d = H_e,min({margin} x T_i p99) = {d} "
                               f"({d * self.period_s * 1e3:.0f} ms)")
        return d

    def _warm_up(self, plans: int = 10) -> None:
        """Throw-away decisions before subscribing: torch's first calls are several times
        slower, and a slow first plan on the live graph would be a gap."""
        for _ in range(plans):
            self.controller.warmup(self.delay_steps)

    # ---------------------------------------------------------------- callbacks

    def on_joint_state(self, msg: JointState) -> None:
        sample = common.checked_joint_state(self, msg)
        if sample is None:
            self.refused_states += 1
            return
        with self._cond:
            decision = self.logic.on_state(sample.stamp_ns)
            self._newest_sample = sample
            self._hand_over(decision, sample)
        if self.explore and self.logic.in_episode:
            self.train_ticks += 1

    def _hand_over(self, decision: DecisionJob | None, sample) -> None:
        """Give the worker a decision to plan (the caller holds ``_cond``)."""
        if decision is not None:
            self._job = _Job(decision, sample.stamp_ns, sample.state)
            self._cond.notify()

    def on_episode(self, msg: String) -> None:
        event = common.checked_episode_event(self, msg)
        if event is None:
            return
        with self._cond:
            applied = self.logic.on_episode(event)
            if applied and event.event == "start":
                self.explore = not event.evaluation
            # a start record after its start state: decide from that state now
            self._hand_over(self.logic.decide_at_late_start(), self._newest_sample)

    def on_checkpoint(self, msg: String) -> None:
        try:
            path = checkpoint_announcement_path(msg.data)
        except InvalidInput as err:
            self.get_logger().warning(f"ignored checkpoint announcement: {err}")
            return
        with self._load_cond:
            self._load_queue[:] = [path]     # only the newest matters
            self._load_cond.notify()

    # ---------------------------------------------------------------- threads

    def _load(self) -> None:
        while not self._stop.is_set():
            with self._load_cond:
                while not self._load_queue and not self._stop.is_set():
                    self._load_cond.wait(0.5)
                if self._stop.is_set():
                    return
                path = self._load_queue.pop()
            t0 = time.perf_counter()
            try:
                model, agent, meta = networks_from_payload(load_checkpoint(path),
                                                           expected=self.run)
            except Exception as err:  # noqa: BLE001 - any bad file: old weights, node alive
                self.swap_failures += 1
                self.get_logger().warning(f"checkpoint {path} not loaded, keeping version "
                                          f"{self.version}: {type(err).__name__}: {err}")
                continue
            self.load_ms.add((time.perf_counter() - t0) * 1e3)
            with self._cond:
                self._staged = (model, agent, int(meta.get("version", 0)),
                                int(meta.get("step", 0)), path)
                self._cond.notify()

    def _swap_if_staged(self) -> None:
        with self._cond:
            staged, self._staged = self._staged, None
        if staged is None:
            return
        model, agent, version, step, path = staged
        self.controller.set_networks(model, agent)
        self.version, self.learner_step = version, step
        self.swaps += 1
        self.get_logger().info(f"planning with checkpoint version {version} ({path})")

    def _work(self) -> None:
        while not self._stop.is_set():
            with self._cond:
                while self._job is None and self._staged is None and not self._stop.is_set():
                    self._cond.wait(0.5)
                if self._stop.is_set():
                    return
                job, self._job = self._job, None
            if job is None:                  # idle: new weights can go in right away
                self._swap_if_staged()
                continue
            try:
                self._decide(job)
            except Exception as err:  # noqa: BLE001 - log, keep the node alive, no plan sent
                self.decision_failures += 1
                self.get_logger().error(f"decision at tick {job.decision.tick} failed: "
                                        f"{type(err).__name__}: {err}")
            finally:
                with self._cond:
                    self.schedule.done()

    def _decide(self, job: _Job) -> None:
        self._swap_if_staged()               # between decisions only
        decision, d = job.decision, self.delay_steps
        pending = self.logic.pending(decision)
        if pending is None:                  # from the previous episode's states: skipped
            return
        if decision.generation != self._planned_generation:   # a new episode: no warm start
            self._planned_generation = decision.generation
            self.controller.reset()
        t0 = time.perf_counter()
        actions = np.asarray(self.controller.decide(job.state, pending, self.explore,
                                                    start_tick=decision.tick + d),
                             dtype=float).reshape(-1)
        self.plan_times_ms.add((time.perf_counter() - t0) * 1e3)
        if not self.logic.record_plan(decision, actions):   # an episode started meanwhile
            return
        msg = JointTrajectory()
        msg.header.stamp.sec, msg.header.stamp.nanosec = ns_to_stamp(job.stamp_ns)
        msg.joint_names = ["rotor"]
        for t_s, volts in plan_points(actions, d, self.period_s, self.task.max_voltage_v):
            sec, nanosec = ns_to_stamp(int(round(t_s * 1e9)))
            msg.points.append(JointTrajectoryPoint(
                effort=[volts], time_from_start=Duration(sec=sec, nanosec=nanosec)))
        self.plan_pub.publish(msg)

    # ---------------------------------------------------------------- reporting

    def values(self) -> dict:
        return {"algorithm": self.run.algorithm, "d": self.delay_steps,
                "realtime": self.realtime,
                "plan_subscribers": self.plan_pub.get_subscription_count(),
                "horizon": self.run.planner.horizon,
                "compiled": self.hybrid is not None and self.hybrid.compiled,
                "compile_error": (self.hybrid.compile_error or "") if self.hybrid else "",
                "t_i_ms_p50": self.plan_times_ms.percentile(50),
                "t_i_ms_p99": self.plan_times_ms.percentile(99),
                "t_i_ms_max": self.plan_times_ms.max(),
                "decisions": self.schedule.decisions - self.logic.stale_decisions,
                "stale_decisions": self.logic.stale_decisions,
                "late_decisions": self.schedule.late,
                "decision_failures": self.decision_failures,
                "explore": self.explore, "active": self.logic.in_episode,
                "noise_std": self.controller.noise_std() if self.explore else 0.0,
                "checkpoint_version": self.version, "swaps": self.swaps,
                "swap_failures": self.swap_failures,
                "checkpoint_load_ms_max": self.load_ms.max(),
                "states_refused": self.refused_states, "ticks": self.logic.tick + 1}

    def collect(self):
        values = self.values()
        if self.decision_failures:
            return (common.Diagnostics.ERROR, f"{self.decision_failures} decisions failed",
                    values)
        if self.schedule.late:
            return (common.Diagnostics.WARN, f"{self.schedule.late} decisions late "
                    f"(T_i p99 {values['t_i_ms_p99']:.1f} ms vs d dt "
                    f"{self.delay_steps * self.period_s * 1e3:.0f} ms)", values)
        return common.Diagnostics.OK, f"d = {self.delay_steps}", values

    def close(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        with self._load_cond:
            self._load_cond.notify_all()
        self._worker.join(timeout=2.0)
        self._loader.join(timeout=2.0)
        self.plan_pub.wait_for_all_acked(RclDuration(seconds=1.0))
        print("SUMMARY " + json.dumps({"node": "planner", **self.values()}), flush=True)


def main(argv: list[str] | None = None) -> int:
    return common.run_node("planner", SUMMARY, PlannerParams, RUN_SECTIONS, PlannerNode, argv)


if __name__ == "__main__":
    sys.exit(main())
