"""The learner node without ROS: recorded bags in, checkpoints out.

``BagLearner.poll_once`` scans ``bag_dir`` (one bag directory, ours or ``ros2 bag record -s
mcap``'s, or a directory of them) for closed splits, reads /furuta/joint_states and
/rthcp/episode from each, and cuts transitions with ``TransitionBuilder`` (never across a
reset). Each finished episode goes to ``Learner.learn_recorded``: TD3 after each transition,
model refit and imagination after the episode. New weights are written atomically
(rthcp_core.storage.checkpoint), the oldest beyond ``keep_checkpoints`` deleted, and
announced through the ``announce`` callable, at most one per ``announce_period_s``, also
between the splits of a backlog: behind the recording, one scan holds minutes of learning.

A truncated or corrupt split is skipped with a warning naming it, except the one a crashed
recorder left (unlisted, untouched for ``stale_split_s`` and not locked by a live writer,
bag_reader.list_splits): its complete chunks are learned from, the episode it leaves open
closed truncated (TransitionBuilder.close_open), and the recovery logged and counted
(``splits_recovered``, ``messages_recovered``). No split is read twice.

Restart (``resume``): the newest loadable checkpoint gives the networks and the list of
splits already learned from, and is announced again; those splits are read again only to
refill the replay buffer (no updates), later ones are learned from. An episode that misses
ticks (a recorder started or stopped mid-episode) is learned from, but its partial return is
not logged (EpisodeData.complete).

What needs ROS comes in from the node: ``announce(path, version, step)`` publishes a
checkpoint, ``logger`` is any object with ``info``, ``warning`` and ``error`` (an rclpy node's
logger, a logging.Logger); the clock (``time.monotonic`` by default) times the announcements,
the refused-message warnings and the episodes' ``wall_s``.
"""
from __future__ import annotations

import csv
import logging
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterable

from rthcp_core.agent.methods import make_learner
from rthcp_core.config import ConfigError, RunConfig
from rthcp_core.graph.node_params import LearnerParams
from rthcp_core.graph.transitions import EpisodeData, TransitionBuilder
from rthcp_core.messages import joint_state_sample
from rthcp_core.storage.bag_reader import BagScanner, read_split_safely
from rthcp_core.storage.cdr import decode_episode_event, decode_joint_state
from rthcp_core.storage.checkpoint import (checkpoint_path, list_checkpoints,
                                           load_latest_checkpoint, save_checkpoint)
from rthcp_core.topics import EPISODE, JOINT_STATES
from rthcp_core.validation import InvalidInput

#: the topics a split is read for
TOPICS = (JOINT_STATES, EPISODE)
#: the columns of ``<checkpoint_dir>/episodes.csv``, one row per complete learned episode
EPISODE_FIELDS = ["episode", "evaluation", "terminated", "transitions", "return", "step",
                  "version", "wall_s"]
#: a refused recorded message is logged at most once per this long (a damaged bag holds
#: thousands)
REFUSED_LOG_PERIOD_S = 5.0

Announce = Callable[[Path, int, int], None]


class BagLearner:
    """Closed splits -> transitions -> ``Learner`` -> checkpoints (module doc).

    ``poll_once`` reads every split not read yet and returns whether there was one; ``run``
    polls until ``stop``, every ``poll_period_s`` while nothing is new (the node's worker
    thread). ``maybe_checkpoint`` writes and announces the networks when they changed and
    ``announce_period_s`` has passed (``force``: at once, on close). ``values`` holds the
    counters the node's diagnostics and summary report.
    """

    def __init__(self, run: RunConfig, params: LearnerParams, announce: Announce,
                 logger: Any = None, clock: Callable[[], float] = time.monotonic) -> None:
        self.params = params
        self.announce = announce
        self.log = logger if logger is not None else logging.getLogger(__name__)
        self.clock = clock
        self.bag_root = Path(params.bag_dir)
        self.checkpoint_dir = Path(params.checkpoint_dir)
        self.checkpoint_dir.mkdir(parents=True, exist_ok=True)
        self.learner = make_learner(run)
        self.builder = TransitionBuilder(run.task)
        self.processed: set[str] = set()
        self.learned: set[str] = set()       # splits whose data the networks have seen
        self.replay_only: set[str] = set()   # from the checkpoint: refill, do not update
        self.splits_skipped = 0
        # closed splits found and not yet learned from: above 1 for long, the learner is
        # slower than the recording (a small machine) and learns from older data
        self.splits_behind = 0
        self.splits_behind_max = 0
        # bags skipped or partly read: counted (bags_with_problems), each named once
        self.scanner = BagScanner(self.bag_root, params.stale_split_s, self.log.warning)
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
        self._refused_logged_at: float | None = None
        self._t0 = clock()
        self._stop = threading.Event()

    # ---------------------------------------------------------------- resume

    def resume(self) -> tuple[Path, int, int] | None:
        """Networks and learned splits from the newest loadable checkpoint, announced again
        (a planner started later gets it); returns its (path, version, step), or None when
        there is none. ConfigError names a checkpoint of other networks or settings."""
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
        self.log.info(f"resumed from {path}: version {self.learner.stats.version}, "
                      f"step {meta.get('step')}, {len(self.replay_only)} splits "
                      "to re-read for the replay buffer")
        resumed = path, self.learner.stats.version, int(meta.get("step", 0))
        self._announce(*resumed)
        return resumed

    # ---------------------------------------------------------------- worker

    def run(self) -> None:
        """Poll and checkpoint until ``stop``; an error inside one poll is logged and the
        next poll goes on, one outside it (a checkpoint that cannot be written) escapes."""
        while not self._stop.is_set():
            try:
                progressed = self.poll_once()
            except Exception as err:  # noqa: BLE001 - log and keep serving
                self.log.error(f"learner step failed: {type(err).__name__}: {err}")
                progressed = False
            self.maybe_checkpoint(force=False)
            if not progressed:
                self._stop.wait(self.params.poll_period_s)

    def stop(self) -> None:
        """Ends ``run`` at its next wait, or between two splits."""
        self._stop.set()

    def poll_once(self) -> bool:
        """Learn from every closed split not read yet; returns whether there was one."""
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
                self.log.warning(warning)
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
                self.log.warning(
                    f"{split}: {why}; recovered "
                    f"{len(messages)} messages, {sum(len(e.transitions) for e in episodes)} "
                    f"transitions ({sum(e.truncated for e in episodes)} episodes cut short)"
                    + (f" [{warning}]" if warning else ""))
            for episode in episodes:
                self.learn_episode(episode, update=not replaying)
            # behind the stream, one scan holds minutes of learning: the planner gets the
            # weights as they come (announce_period_s apart), not when the backlog is gone
            self.maybe_checkpoint(force=False)
        self.splits_behind = 0
        return bool(splits)

    def _ingest(self, messages: Iterable[tuple[str, int, bytes]]) -> int:
        """Feed the builder; returns the newest joint state stamp (0 if none)."""
        newest_ns = 0
        for topic, _, cdr in messages:
            try:
                if topic == JOINT_STATES:
                    stamp_ns, names, position, velocity, effort = decode_joint_state(cdr)
                    self.builder.add_sample(joint_state_sample(stamp_ns, names, position,
                                                               velocity, effort))
                    newest_ns = max(newest_ns, stamp_ns)
                else:
                    self.builder.add_event(decode_episode_event(cdr))
            except InvalidInput as err:
                if topic == JOINT_STATES:
                    self.states_refused += 1
                else:
                    self.episode_records_refused += 1
                now = self.clock()
                if (self._refused_logged_at is None
                        or now - self._refused_logged_at >= REFUSED_LOG_PERIOD_S):
                    self._refused_logged_at = now
                    self.log.warning(f"refused recorded {topic} message: {err}")
        return newest_ns

    def learn_episode(self, episode: EpisodeData, update: bool) -> None:
        """Hand one episode's transitions to the learner (``update``: learn from them, else
        only refill the replay buffer) and, when it is complete, log its return."""
        self.learner.learn_recorded(episode.transitions, learn=update)
        if not update:
            return
        if not episode.complete:   # a partial return is no episode's return: not logged
            if not episode.truncated:
                self.log.info(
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

    def _append_episode_row(self, episode: EpisodeData, kind: str) -> None:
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
                             f"{self.clock() - self._t0:.1f}"])

    # ---------------------------------------------------------------- checkpoints

    def maybe_checkpoint(self, force: bool) -> None:
        """Write, rotate and announce a checkpoint when the networks changed since the last
        one and ``announce_period_s`` has passed since it (``force``: whenever they changed).
        """
        version = self.learner.stats.version
        if version == self._last_saved_version:
            return
        if not force and self.clock() - self._last_announce < self.params.announce_period_s:
            return
        step = self.learner.stats.observed_transitions
        payload = self.learner.checkpoint_payload(step, self.episodes)
        payload.pop("replay", None)          # the bags are the replay buffer's source, and
        payload.pop("imagined", None)        # D_im is not resumed here: the planner loads less
        payload["ros"] = {"learned_splits": sorted(self.learned | self.replay_only),
                          "episodes": self.episodes}
        path = save_checkpoint(checkpoint_path(self.checkpoint_dir, step), payload)
        self._last_saved_version = version
        self._last_announce = self.clock()
        for _, old in list_checkpoints(self.checkpoint_dir)[:-self.params.keep_checkpoints]:
            old.unlink(missing_ok=True)
        self._announce(path, version, step)
        self.log.info(f"checkpoint version {version} at step {step}: {path}")

    def _announce(self, path: Path, version: int, step: int) -> None:
        self.announced_version, self.announced_path = version, str(path.resolve())
        self.announce(Path(self.announced_path), version, step)

    # ---------------------------------------------------------------- reporting

    def values(self) -> dict[str, Any]:
        """The learner's counters, as its diagnostics and SUMMARY line report them."""
        s = self.learner.stats
        return {"real_transitions": s.real_transitions,
                "observed_transitions": s.observed_transitions,
                "imagined_transitions": s.imagined_transitions, "td3_updates": s.td3_updates,
                "tdmpc_updates": s.tdmpc_updates, "updates_refused": s.refused_updates,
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
