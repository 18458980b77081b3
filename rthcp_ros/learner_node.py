"""learner: recorded bags in, checkpoints out; the RT-HCP updates run beside the control loop.

A worker thread runs rthcp_core.graph.bag_learner.BagLearner: it scans ``bag_dir`` for
closed splits, cuts the transitions of /furuta/joint_states and /rthcp/episode at the
episode records, learns from them (``Learner``: TD3 on real data, model refit, imagination)
and writes checkpoints atomically, each announced here on /rthcp/checkpoint (latched) as
JSON {path, version, step}, at most one per ``announce_period_s``. Damaged splits are skipped
with a warning naming them, a crashed recorder's last split is learned from as far as it
goes, and a restart resumes from the newest checkpoint, announced again at once (a planner
started later gets it). The process lowers its own priority (``nice``): the planner and the
bridge come first on a small machine.
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import torch
from rclpy.node import Node
from std_msgs.msg import String

from rthcp_core.graph.bag_learner import BagLearner
from rthcp_core.graph.node_params import LearnerParams
from rthcp_ros import common

SUMMARY = "learner: transitions from recorded bags -> model, TD3, imagination -> checkpoints."
RUN_SECTIONS = ["algorithm", "seed", "torch_threads", "task", "physics", "model", "td3",
                "schedule", "pets", "tdmpc"]


class LearnerNode(Node):
    def __init__(self) -> None:
        super().__init__("learner")
        self.params, self.run, _ = common.declare_node_parameters(self, LearnerParams,
                                                                  RUN_SECTIONS)
        p = self.params
        if p.nice:
            os.nice(p.nice)
        torch.set_num_threads(self.run.torch_threads)
        self.checkpoint_pub = self.create_publisher(String, common.CHECKPOINT,
                                                    common.CHECKPOINT_QOS)
        self.logic = BagLearner(self.run, p, self._announce, self.get_logger())
        self.logic.resume()   # announced, latched: a planner (re)started later plans with it
        self.diagnostics = common.Diagnostics(self, p.diagnostics_period_s, self.collect)
        # an error outside one poll (a checkpoint that cannot be written) ends the node
        self._thread = common.start_worker(self, self.logic.run, "learner-worker")
        self.get_logger().info(f"learner watching {self.logic.bag_root}, checkpoints in "
                               f"{self.logic.checkpoint_dir}, nice +{p.nice}")

    def _announce(self, path: Path, version: int, step: int) -> None:
        self.checkpoint_pub.publish(String(data=json.dumps(
            {"path": str(path), "version": version, "step": step})))

    # ---------------------------------------------------------------- reporting

    def values(self) -> dict:
        return self.logic.values()

    def collect(self):
        values = self.values()
        skipped, problems = self.logic.splits_skipped, self.logic.scanner.problems
        if skipped:
            return common.Diagnostics.WARN, f"{skipped} damaged splits skipped", values
        if problems:
            return (common.Diagnostics.WARN, f"{len(problems)} bags not (all) readable",
                    values)
        return common.Diagnostics.OK, f"version {self.logic.learner.stats.version}", values

    def close(self) -> None:
        self.logic.stop()
        self._thread.join(timeout=60.0)
        if self._thread.is_alive():
            # still inside an update: a checkpoint now could catch the networks half-updated
            self.get_logger().warning(
                "the learner is still busy after 60 s: no final checkpoint, a restart "
                f"resumes from the newest one (version {self.logic.announced_version})")
        else:
            try:
                self.logic.maybe_checkpoint(force=True)   # a restart resumes from here
            except Exception as err:  # noqa: BLE001 - report, do not hide the summary
                self.get_logger().error(f"final checkpoint failed: {err}")
        print("SUMMARY " + json.dumps({"node": "learner", **self.values()}), flush=True)


def main(argv: list[str] | None = None) -> int:
    return common.run_node("learner", SUMMARY, LearnerParams, RUN_SECTIONS, LearnerNode, argv)


if __name__ == "__main__":
    sys.exit(main())
