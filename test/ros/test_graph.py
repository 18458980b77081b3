"""The live graph on the twin, as real processes: runs without gaps, records every message,
swaps weights without a gap, and falls back to 0 V when the planner dies."""
from __future__ import annotations

import time

import numpy as np

from rthcp_core.agent.schedule import Learner
from rthcp_core.config import RunConfig
from rthcp_core.storage.checkpoint import checkpoint_path, save_checkpoint

RUN_S = 20.0


def _armed(probe) -> bool:
    return (probe.diag("executor", "played") or 0) > 0


def _subscribers(probe, node: str, topic: str) -> int:
    return int(probe.diag(node, f"{topic}_subscribers") or 0)


def test_graph_runs_records_and_swaps_weights_without_gaps(graph, probe, tmp_path,
                                                           fast_planner):
    learner = Learner(RunConfig(), capacity=100)
    learner.stats.version = 5
    payload = learner.checkpoint_payload(step=1000, episode=2)
    payload.pop("replay")
    ckpt = save_checkpoint(checkpoint_path(tmp_path / "ckpt", 1000), payload)

    graph.start("recorder", f"output:={tmp_path / 'bags'}", "bag_name:=run")
    graph.start("executor")
    graph.start("planner", "delay_steps:=0", *fast_planner)
    assert graph.wait_log("planner", "H_e,min"), graph.procs["planner"].log()
    # the bag must hold every command and plan from the first tick on, and DDS discovery
    # can take seconds (dozens of commands would go unrecorded): wait for the recorder's match
    # (commands: recorder + probe; plans: recorder + executor)
    assert probe.wait_for(lambda: _subscribers(probe, "executor", "command") >= 2
                          and _subscribers(probe, "planner", "plan") >= 2, 30, graph), \
        probe.diagnostics
    graph.start("bridge", "wait_for_subscribers:=4", "eval_every:=2",   # + probe
                "task.episode_steps:=300")      # >= 2 episodes, one of them an evaluation
    assert probe.wait_for(lambda: _armed(probe), 90, graph), (
        graph.procs["bridge"].log()[-2000:], graph.procs["executor"].log()[-2000:])
    t0 = time.monotonic()
    time.sleep(RUN_S / 2)
    probe.announce(str(ckpt), 5)                         # the learner's announcement
    assert probe.wait_for(lambda: probe.diag("planner", "checkpoint_version") == 5, 20)
    time.sleep(max(0.0, RUN_S - (time.monotonic() - t0)))

    bridge = graph.stop("bridge")
    executor = graph.stop("executor")
    planner = graph.stop("planner")
    recorder = graph.stop("recorder")

    print(f"\nbridge jitter p50/p99/max {bridge['jitter_ms_p50']:.2f}/"
          f"{bridge['jitter_ms_p99']:.2f}/{bridge['jitter_ms_max']:.2f} ms, stale ticks "
          f"{bridge['stale_ticks']}/{bridge['ticks']}; planner d {planner['d']} T_i p50/p99 "
          f"{planner['t_i_ms_p50']:.1f}/{planner['t_i_ms_p99']:.1f} ms; executor plan latency "
          f"p99 {executor['plan_latency_ms_p99']:.1f} ms, late plans {executor['plans_late']}")
    # every tick covered, the weight swap included; a machine that stalls a process for
    # longer than a tick or the plans past their d-tick cover (a loaded CI VM can: bridge
    # jitter of up to 64 ms) may lose a few ticks then, never more than 2 % of them
    stalled = (bridge["jitter_ms_max"] > 20.0
               or executor["plan_latency_ms_p99"] > 20.0 * planner["d"])
    assert executor["gaps"] == 0 or (stalled and executor["gaps"] <= 0.02 * executor["played"]), \
        (bridge["jitter_ms_max"], executor)
    assert executor["plans_refused"] == 0 and executor["states_refused"] == 0
    # a stall that long also costs ticks: the bridge restarts its schedule after 0.1 s
    assert executor["played"] > 0.8 * RUN_S / 0.02 or stalled, (bridge["jitter_ms_max"],
                                                                 executor)
    assert planner["swaps"] == 1 and planner["checkpoint_version"] == 5, planner
    assert planner["decision_failures"] == 0, planner
    assert planner["decisions"] > RUN_S / 0.02 / (planner["d"] + 2), planner
    assert bridge["ticks"] > 0.8 * RUN_S / 0.02 or stalled, bridge
    assert bridge["episodes_done"] >= 2, bridge
    # a command timeout at most before the start, or when the machine stalled the executor
    assert bridge["trips"].get("command_timeout", 0) <= 1 or stalled, bridge

    # the bag: rosbags opens it, and every published joint state is in it
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    with AnyReader([tmp_path / "bags" / "run"],
                   default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        counts = {c.topic: 0 for c in reader.connections}
        episodes, stamps = [], []
        for conn, _, raw in reader.messages():
            counts[conn.topic] += 1
            if conn.topic == "/rthcp/episode":
                episodes.append(reader.deserialize(raw, conn.msgtype).data)
            elif conn.topic == "/furuta/joint_states":
                msg = reader.deserialize(raw, conn.msgtype)
                assert list(msg.name) == ["rotor", "pendulum"]
                stamps.append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
    assert counts["/furuta/joint_states"] == bridge["ticks"], (counts, bridge, recorder)
    assert counts["/furuta/command"] == executor["ticks"], (counts, executor)
    assert counts["/rthcp/plan"] >= planner["decisions"] - 1, (counts, planner)
    assert sum(counts.values()) == recorder["written"] and recorder["dropped"] == 0
    assert any('"event":"start"' in e for e in episodes) and \
        any('"evaluation":true' in e for e in episodes)
    assert np.all(np.diff(np.sort(stamps)) > 0)
    assert recorder["closed_splits"] >= 2, recorder                # split per episode


def test_killing_the_planner_makes_the_executor_send_zero_and_count_gaps(graph, probe,
                                                                        fast_planner):
    graph.start("executor")
    graph.start("planner", "delay_steps:=2", *fast_planner)
    graph.start("bridge", "wait_for_subscribers:=3")           # executor, planner, probe
    assert probe.wait_for(lambda: _armed(probe), 90, graph), graph.procs["executor"].log()[-2000:]
    time.sleep(2.0)
    before = probe.diag("executor", "gaps") or 0
    played_before = probe.diag("executor", "played") or 0
    graph.kill("planner")
    killed = time.monotonic()
    time.sleep(3.0)
    # the buffer covered at most H^p = 10 ticks (0.2 s) after the last plan
    after = [v for t, v in probe.commands if t > killed + 0.5]
    assert len(after) > 50 and all(v == 0.0 for v in after), after[:20]
    assert probe.wait_for(lambda: (probe.diag("executor", "gaps") or 0) > before + 50, 5)
    executor = graph.stop("executor")
    bridge = graph.stop("bridge")
    # none while planning, unless the machine stalled a process past a tick or the plans
    # past their d = 2 ticks of cover (measured as in the test above; the plan latency is
    # of the planning phase only, the bridge's jitter of the whole run)
    stalled = bridge["jitter_ms_max"] > 20.0 or executor["plan_latency_ms_p99"] > 20.0 * 2
    assert before == 0 or (stalled and before <= max(5, 0.02 * played_before)), \
        (before, played_before, bridge["jitter_ms_max"], executor["plan_latency_ms_p99"])
    assert executor["gaps"] >= 100 and executor["max_consecutive_gaps"] >= 100, executor
    assert bridge["safety_tripped"] == "none", bridge
