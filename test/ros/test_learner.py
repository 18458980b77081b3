"""The learner as a real process: learns from closed splits, skips a damaged closed mcap
with a warning naming it, learns what a crashed recorder's last split holds, announces
checkpoints the planner loads, and resumes after a crash while the planner keeps its weights."""
from __future__ import annotations

import os
import time
from pathlib import Path

from rthcp_core.storage.bag_reader import read_split_safely
from rthcp_core.storage.checkpoint import list_checkpoints, load_checkpoint

from support.twin_bags import DT_NS, write_twin_bag

TICKS = 120           # per episode
SMALL = ("td3.hidden_sizes:=[32, 32]", "td3.batch_size:=32", "schedule.learning_starts:=64",
         "schedule.model_fit_first:=64", "schedule.model_fit_every:=200",
         "schedule.imagination_every:=200", "schedule.imagination_rollouts:=16",
         "schedule.imagination_updates:=10", "model.max_fit_steps:=20", "model.batch_size:=32",
         "announce_period_s:=1.0", "poll_period_s:=0.3", "stale_split_s:=1.0")


def write_bag(directory: Path, episodes: range, t0_ns: int, seed: int) -> int:
    """A bag like the recorder's of TICKS-tick twin episodes; the transitions in it."""
    return write_twin_bag(directory, episodes, seed, t0_ns, TICKS)

def test_learner_skips_a_damaged_split_recovers_a_crash_left_one_and_resumes(graph, probe,
                                                                              tmp_path):
    bags = tmp_path / "bags"
    expected = write_bag(bags / "run_a", range(3), 1_700_000_000 * 10**9, seed=1)
    # a recorder killed mid-write in episode 1: its newest split is cut short (the complete
    # chunks stay, the end record is lost), never listed, untouched since, lock released
    crashed = bags / "run_b"
    expected += write_bag(crashed, range(1), 1_700_000_100 * 10**9, seed=2)
    write_bag(tmp_path / "source", range(1, 2), 1_700_000_100 * 10**9 + TICKS * DT_NS, seed=4)
    full = (tmp_path / "source" / "source_0.mcap").read_bytes()
    cut = crashed / "run_b_1.mcap"
    cut.write_bytes(full[: len(full) // 2])
    old = time.time() - 60
    os.utime(cut, (old, old))
    kept, _ = read_split_safely(cut, keep_partial=True)
    recovered = sum(topic == "/furuta/joint_states" for topic, _, _ in kept) - 1
    assert 0 < recovered < TICKS - 1
    expected += recovered
    # a listed (closed) split damaged on disk: skipped with a warning naming it
    write_bag(bags / "run_d", range(9, 10), 1_700_000_300 * 10**9, seed=5)
    damaged = bags / "run_d" / "run_d_0.mcap"
    damaged.write_bytes(damaged.read_bytes()[: damaged.stat().st_size // 2])
    ckpts = tmp_path / "ckpt"
    args = (f"bag_dir:={bags}", f"checkpoint_dir:={ckpts}", *SMALL)

    # the planner runs the learner's network sizes: a checkpoint of other sizes is no
    # network it can plan with
    graph.start("planner", "delay_steps:=1", "planner.torch_compile:=false",
                "planner.population:=50", "planner.policy_samples:=5", "planner.elites:=5",
                SMALL[0])
    graph.start("learner", *args)
    assert graph.wait_log("learner", "skipping damaged bag file"), \
        graph.procs["learner"].log()[-3000:]
    assert graph.wait_log("learner", "left unfinished by a recorder that died"), \
        graph.procs["learner"].log()[-3000:]
    log = graph.procs["learner"].log()
    assert str(damaged) in log and "WARN" in log
    assert f"{cut}: left unfinished by a recorder that died; recovered {len(kept)} messages, " \
        f"{recovered} transitions (1 episodes cut short)" in log, log[-3000:]
    # checkpoints come between splits too (announce_period_s apart): wait for the one that
    # holds everything learned, so that the restart below has nothing left to learn
    assert probe.wait_for(lambda: probe.diag("learner", "real_transitions") == expected
                          and probe.diag("learner", "td3_updates", 0) > 0
                          and probe.diag("learner", "checkpoint_version", -1)
                          == probe.diag("learner", "version", -2) > 0, 90, graph)
    assert probe.wait_for(lambda: probe.announcements, 10)
    announced = probe.announcements[-1]
    assert Path(announced["path"]).is_file() and announced["version"] > 0
    assert probe.wait_for(lambda: probe.diag("planner", "checkpoint_version")
                          == probe.announcements[-1]["version"], 60, graph)

    graph.kill("learner")                                # a crash: no final checkpoint
    probe.diagnostics.pop("learner", None)
    planner_version = probe.diag("planner", "checkpoint_version")
    time.sleep(1.5)
    assert graph.procs["planner"].popen.poll() is None
    assert probe.diag("planner", "checkpoint_version") == planner_version   # keeps weights
    saved = list_checkpoints(ckpts)
    assert saved
    handed_over = load_checkpoint(saved[-1][1])     # networks and counters; no data
    assert "replay" not in handed_over and "imagined" not in handed_over

    heard = len(probe.announcements)
    graph.start("learner", *args, name="learner2")
    assert graph.wait_log("learner2", "resumed from"), graph.procs["learner2"].log()[-3000:]
    # the resumed checkpoint is announced again (latched): a planner started after the
    # restart would otherwise plan with random weights until the next checkpoint
    assert probe.wait_for(lambda: len(probe.announcements) > heard, 30, graph)
    assert probe.announcements[heard]["path"] == str(saved[-1][1].resolve())
    assert probe.wait_for(lambda: probe.diag("learner", "real_transitions") == expected, 60, graph)
    resumed_updates = probe.diag("learner", "td3_updates")  # restored from the checkpoint
    resumed_version = probe.diag("learner", "version")
    time.sleep(1.5)
    assert probe.diag("learner", "td3_updates") == resumed_updates   # old data refills the
    assert probe.diag("learner", "version") == resumed_version       # buffer only
    assert resumed_version >= planner_version            # the newest checkpoint written
    assert probe.announcements[heard]["version"] == resumed_version
    more = write_bag(bags / "run_c", range(3, 4), 1_700_000_200 * 10**9, seed=3)
    assert probe.wait_for(lambda: probe.diag("learner", "real_transitions") == expected + more
                          and probe.diag("learner", "td3_updates", 0) > 0, 60, graph)
    summary = graph.stop("learner2")
    assert summary["version"] > resumed_version and summary["splits_skipped"] == 1, summary
    # run_c's split came alone, after the backlog of the start was learned: nothing waits
    assert summary["splits_behind"] == 0 and summary["splits_behind_max"] >= 2, summary
    assert summary["splits_recovered"] == 1 and summary["messages_recovered"] == len(kept)
    planner = graph.stop("planner")
    assert planner["swaps"] >= 1 and planner["swap_failures"] == 0, planner
    rows = (ckpts / "episodes.csv").read_text().splitlines()
    # the episode cut short has no return: learned from, not listed; replayed ones not again
    assert rows[0].startswith("episode,evaluation") and len(rows) == 1 + 4 + 1, rows
