"""learner: recorded bags in, checkpoints out; the RT-HCP updates run beside the control loop.

A worker thread scans ``bag_dir`` (one bag directory, ours or ``ros2 bag record -s mcap``'s,
or a directory of them) for closed splits, reads /furuta/joint_states and /rthcp/episode
from each, and cuts transitions with rthcp_core.graph.transitions.TransitionBuilder (never across a
reset). Each new transition is followed by ``Learner.after_step`` (TD3 on real data), each
finished episode by ``Learner.between_episodes`` (model refit, imagination). New weights
are written atomically (rthcp_core.storage.checkpoint) and announced on /rthcp/checkpoint as JSON
{path, version, step}, at most one per ``announce_period_s``, also between the splits of a
backlog. A truncated or corrupt split is skipped with a warning naming it,
except the one a crashed recorder left (unlisted, untouched for ``stale_split_s`` and not
locked by a live writer, bag.list_splits): its complete chunks are learned from, the episode
it leaves open closed truncated (TransitionBuilder.close_open), and the recovery logged and
counted (``splits_recovered``, ``messages_recovered``). No split is read twice.

Restart: the newest loadable checkpoint gives the networks and the list of splits already
learned from, and is announced again (a planner started later gets it, latched); those
splits are read again only to refill the replay buffer (no updates), later ones are learned
from. An episode that misses ticks (a recorder started or stopped mid-episode) is learned
from, but its partial return is not logged (EpisodeData.complete). The process lowers its
own priority (``nice``): the planner and the bridge come first on a small machine.
"""
from __future__ import annotations

import csv
import json
import os
import sys
import threading
import time
from pathlib import Path

import torch
from rclpy.node import Node
from std_msgs.msg import String

from rthcp_core.storage.bag import BagScanner, decode_episode_event, decode_joint_state, \
    read_split_safely
from rthcp_core.storage.checkpoint import checkpoint_path, list_checkpoints, load_latest_checkpoint, \
    save_checkpoint
from rthcp_core.config import ConfigError
from rthcp_core.messages import joint_state_sample
from rthcp_core.graph.node_params import LearnerParams
from rthcp_core.agent.schedule import Learner
from rthcp_core.graph.transitions import TransitionBuilder
from rthcp_core.validation import InvalidInput
from rthcp_ros import common

SUMMARY = "learner: transitions from recorded bags -> model, TD3, imagination -> checkpoints."
RUN_SECTIONS = ["algorithm", "seed", "torch_threads", "task", "physics", "model", "td3",
                "schedule"]
TOPICS = (common.JOINT_STATES, common.EPISODE)
EPISODE_FIELDS = ["episode", "evaluation", "terminated", "transitions", "return", "step",
                  "version", "wall_s"]


class LearnerNode(Node):
    def __init__(self) -> None:
        super().__init__("learner")
        self.params, self.run, _ = common.declare_node_parameters(self, LearnerParams,
                                                                  RUN_SECTIONS)
        p = self.params
        if p.nice:
            os.nice(p.nice)
        torch.set_num_threads(self.run.torch_threads)
        self.bag_root = Path(p.bag_dir)
        self.checkpoint_dir = Path(p.checkpoint_dir)
        self.checkpoint_dir.mkdir(parents=True, exist_ok=True)
        self.learner = Learner(self.run)
        self.builder = TransitionBuilder(self.run.task)
        self.processed: set[str] = set()
        self.learned: set[str] = set()       # splits whose data the networks have seen
        self.replay_only: set[str] = set()   # from the checkpoint: refill, do not update
        self.splits_skipped = 0
        # closed splits found and not yet learned from: above 1 for long, the learner is
        # slower than the recording (a small machine) and learns from older data
        self.splits_behind = 0
        self.splits_behind_max = 0
        # bags skipped or partly read: counted (bags_with_problems), each named once
        self.scanner = BagScanner(self.bag_root, p.stale_split_s, self.get_logger().warning)
        self.splits_recovered = 0            # crash-left splits read as far as they go
        self.messages_recovered = 0
        self.states_refused = 0              # recorded joint states that fail the checks
        self.episode_records_refused = 0     # recorded /rthcp/episode records that do
        self.episodes = 0
        self.last_return = {"train": float("nan"), "eval": float("nan")}
        self.best_eval_return = float("nan")
        self.announced_version = -1
        self.announced_path = ""
        self._last_saved_version = -1
        self._last_announce = 0.0
        self._t0 = time.monotonic()
        resumed = self._resume()

        self.checkpoint_pub = self.create_publisher(String, common.CHECKPOINT,
                                                    common.CHECKPOINT_QOS)
        if resumed is not None:   # latched: a planner (re)started later plans with it too
            self._announce(*resumed)
        self.diagnostics = common.Diagnostics(self, p.diagnostics_period_s, self.collect)
        self._stop = threading.Event()
        # an error outside one poll (a checkpoint that cannot be written) ends the node
        self._thread = common.start_worker(self, self._work, "learner-worker")
        self.get_logger().info(f"learner watching {self.bag_root}, checkpoints in "
                               f"{self.checkpoint_dir}, nice +{p.nice}")

    # ---------------------------------------------------------------- resume

    def _resume(self) -> tuple[Path, int, int] | None:
        """Networks and learned splits from the newest loadable checkpoint; returns its
        (path, version, step) to announce, or None when there is none."""
        found = load_latest_checkpoint(self.checkpoint_dir)
        if found is None:
            return None
        path, payload = found
        try:
            meta = self.learner.load_payload(payload, with_replay=False)
        except (ConfigError, InvalidInput) as err:   # exit 2, saying which file to move
            raise ConfigError(f"checkpoint_dir = {str(self.checkpoint_dir)!r}: its newest "
                              f"checkpoint {path.name} cannot be resumed: {err}") from None
        ros = payload.get("ros") or {}
        self.replay_only = set(ros.get("learned_splits") or [])
        self.episodes = int(ros.get("episodes", 0))
        self._last_saved_version = self.learner.stats.version
        self.get_logger().info(f"resumed from {path}: version {self.learner.stats.version}, "
                               f"step {meta.get('step')}, {len(self.replay_only)} splits "
                               "to re-read for the replay buffer")
        return path, self.learner.stats.version, int(meta.get("step", 0))

    # ---------------------------------------------------------------- worker

    def _work(self) -> None:
        while not self._stop.is_set():
            try:
                progressed = self._poll_once()
            except Exception as err:  # noqa: BLE001 - log and keep serving
                self.get_logger().error(f"learner step failed: {type(err).__name__}: {err}")
                progressed = False
            self._maybe_checkpoint(force=False)
            if not progressed:
                self._stop.wait(self.params.poll_period_s)

    def _poll_once(self) -> bool:
        splits = self.scanner.new_splits(self.processed)
        for index, (split, stale) in enumerate(splits):
            if self._stop.is_set():
                return True
            # the backlog: found and not learned from yet, this one included
            self.splits_behind = len(splits) - index
            self.splits_behind_max = max(self.splits_behind_max, self.splits_behind)
            key = str(split.resolve())
            self.processed.add(key)             # never read again, whatever it held
            # a crash-left split ends early by nature: keep its complete chunks
            messages, warning = read_split_safely(split, topics=TOPICS, keep_partial=stale)
            if warning and not stale:
                self.splits_skipped += 1
                self.get_logger().warning(warning)
                continue
            newest_ns = self._ingest(messages)
            replaying = key in self.replay_only
            self.learned.add(key)
            episodes = self.builder.pop_finished()
            if stale:   # its writer is gone: the episodes it leaves open end here
                episodes += self.builder.close_open(newest_ns)
                self.splits_recovered += 1
                self.messages_recovered += len(messages)
                # a cut file: its recorder died; a whole one: nothing listed it (the recorder
                # died before its metadata, or the metadata cannot be read)
                why = ("left unfinished by a recorder that died" if warning else
                       "complete but listed by no metadata.yaml, and untouched for "
                       f"{self.params.stale_split_s} s")
                self.get_logger().warning(
                    f"{split}: {why}; recovered "
                    f"{len(messages)} messages, {sum(len(e.transitions) for e in episodes)} "
                    f"transitions ({sum(e.truncated for e in episodes)} episodes cut short)"
                    + (f" [{warning}]" if warning else ""))
            for episode in episodes:
                self._learn_episode(episode, update=not replaying)
            # behind the stream, one scan holds minutes of learning: the planner gets the
            # weights as they come (announce_period_s apart), not when the backlog is gone
            self._maybe_checkpoint(force=False)
        self.splits_behind = 0
        return bool(splits)

    def _ingest(self, messages) -> int:
        """Feed the builder; returns the newest joint state stamp (0 if none)."""
        newest_ns = 0
        for topic, _, cdr in messages:
            try:
                if topic == common.JOINT_STATES:
                    stamp_ns, names, position, velocity, effort = decode_joint_state(cdr)
                    self.builder.add_sample(joint_state_sample(stamp_ns, names, position,
                                                               velocity, effort))
                    newest_ns = max(newest_ns, stamp_ns)
                else:
                    self.builder.add_event(decode_episode_event(cdr))
            except InvalidInput as err:
                if topic == common.JOINT_STATES:
                    self.states_refused += 1
                else:
                    self.episode_records_refused += 1
                self.get_logger().warning(f"refused recorded {topic} message: {err}",
                                          throttle_duration_sec=5.0)
        return newest_ns

    def _learn_episode(self, episode, update: bool) -> None:
        self.learner.learn_recorded(episode.transitions, learn=update)
        if not update:
            return
        if not episode.complete:   # a partial return is no episode's return: not logged
            if not episode.truncated:
                self.get_logger().info(
                    f"episode {episode.episode}: {episode.missing_ticks} ticks not in the "
                    f"bags (recorded from mid-episode?): learned from "
                    f"{len(episode.transitions)} transitions, its return not logged")
            return
        self.episodes += 1
        kind = "eval" if episode.evaluation else "train"
        self.last_return[kind] = episode.episode_return
        if episode.evaluation and not (self.best_eval_return >= episode.episode_return):
            self.best_eval_return = episode.episode_return
        self._append_episode_row(episode, kind)

    def _append_episode_row(self, episode, kind: str) -> None:
        path = self.checkpoint_dir / "episodes.csv"
        new = not path.exists()
        with path.open("a", newline="") as fh:
            writer = csv.writer(fh)
            if new:
                writer.writerow(EPISODE_FIELDS)
            writer.writerow([episode.episode, int(kind == "eval"), int(episode.terminated),
                             len(episode.transitions), f"{episode.episode_return:.3f}",
                             self.learner.stats.observed_transitions,
                             self.learner.stats.version,
                             f"{time.monotonic() - self._t0:.1f}"])

    # ---------------------------------------------------------------- checkpoints

    def _maybe_checkpoint(self, force: bool) -> None:
        version = self.learner.stats.version
        if version == self._last_saved_version:
            return
        if not force and time.monotonic() - self._last_announce < self.params.announce_period_s:
            return
        step = self.learner.stats.observed_transitions
        payload = self.learner.checkpoint_payload(step, self.episodes)
        payload.pop("replay", None)          # the bags are the replay buffer's source, and
        payload.pop("imagined", None)        # D_im is not resumed here: the planner loads less
        payload["ros"] = {"learned_splits": sorted(self.learned | self.replay_only),
                          "episodes": self.episodes}
        path = save_checkpoint(checkpoint_path(self.checkpoint_dir, step), payload)
        self._last_saved_version = version
        self._last_announce = time.monotonic()
        for _, old in list_checkpoints(self.checkpoint_dir)[:-self.params.keep_checkpoints]:
            old.unlink(missing_ok=True)
        self._announce(path, version, step)
        self.get_logger().info(f"checkpoint version {version} at step {step}: {path}")

    def _announce(self, path: Path, version: int, step: int) -> None:
        self.announced_version, self.announced_path = version, str(path.resolve())
        self.checkpoint_pub.publish(String(data=json.dumps(
            {"path": self.announced_path, "version": version, "step": step})))

    # ---------------------------------------------------------------- reporting

    def values(self) -> dict:
        s = self.learner.stats
        return {"real_transitions": s.real_transitions,
                "observed_transitions": s.observed_transitions,
                "imagined_transitions": s.imagined_transitions, "td3_updates": s.td3_updates,
                "model_fits": s.model_fits, "imagination_rounds": s.imagination_rounds,
                "critic_loss": s.last_critic_loss, "actor_loss": s.last_actor_loss,
                "model_loss": s.last_model_loss, "update_s": s.update_seconds,
                "version": s.version, "checkpoint_version": self.announced_version,
                "episodes": self.episodes, "splits_read": len(self.processed),
                "splits_behind": self.splits_behind, "splits_behind_max": self.splits_behind_max,
                "splits_skipped": self.splits_skipped, "states_refused": self.states_refused,
                "states_off_grid": self.builder.off_grid_samples,
                "states_lone": self.builder.lone_samples,
                "transitions_refused": s.refused_transitions,
                "model_fits_failed": s.failed_model_fits,
                "bags_with_problems": len(self.scanner.problems),
                "episode_records_refused": self.episode_records_refused,
                "splits_recovered": self.splits_recovered,
                "messages_recovered": self.messages_recovered,
                "last_train_return": self.last_return["train"],
                "last_eval_return": self.last_return["eval"],
                "best_eval_return": self.best_eval_return}

    def collect(self):
        values = self.values()
        if self.splits_skipped:
            return (common.Diagnostics.WARN, f"{self.splits_skipped} damaged splits skipped",
                    values)
        if self.scanner.problems:
            return (common.Diagnostics.WARN, f"{len(self.scanner.problems)} bags not (all) "
                    "readable", values)
        return common.Diagnostics.OK, f"version {self.learner.stats.version}", values

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=60.0)
        if self._thread.is_alive():
            # still inside an update: a checkpoint now could catch the networks half-updated
            self.get_logger().warning(
                "the learner is still busy after 60 s: no final checkpoint, a restart "
                f"resumes from the newest one (version {self.announced_version})")
        else:
            try:
                self._maybe_checkpoint(force=True)   # a restart resumes from here
            except Exception as err:  # noqa: BLE001 - report, do not hide the summary
                self.get_logger().error(f"final checkpoint failed: {err}")
        print("SUMMARY " + json.dumps({"node": "learner", **self.values()}), flush=True)


def main(argv: list[str] | None = None) -> int:
    return common.run_node("learner", SUMMARY, LearnerParams, RUN_SECTIONS, LearnerNode, argv)


if __name__ == "__main__":
    sys.exit(main())
