"""The live graph on the twin with the learner running (gap, jitter, latency targets); run:

    BENCH_TICKS=15000 .venv/bin/python -m pytest -s test/benchmarks/bench_ros_graph.py

Starts recorder, learner, executor, planner (config/planner.yaml: P=500, I=3, H^p=5, d
calibrated) and bridge (config/bridge.yaml) as processes, runs BENCH_TICKS ticks (default
15000 = 5 min), stops them and prints: execution gaps, bridge tick-period jitter, planner
T_i and d, state stamp -> plan latency in the executor, joint states published vs recorded,
and what the learner did. The numbers depend on what else the machine runs; the JSON also
records the load average.
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "ros"))

from harness import Graph, Probe, new_domain_id  # noqa: E402

TICKS = int(os.environ.get("BENCH_TICKS", "15000"))


def test_live_graph_targets(tmp_path):
    domain = new_domain_id()
    probe = Probe(domain)
    graph = Graph(tmp_path, domain)
    bags, ckpts = tmp_path / "bags", tmp_path / "ckpt"
    try:
        graph.start("recorder", f"output:={bags}", "bag_name:=bench")
        graph.start("learner", f"bag_dir:={bags}", f"checkpoint_dir:={ckpts}")
        graph.start("executor")
        graph.start("planner")
        graph.start("bridge", "wait_for_subscribers:=4")      # executor, planner, recorder, probe
        assert probe.wait_for(lambda: (probe.diag("executor", "played") or 0) > 0, 180, graph)
        t0 = time.monotonic()
        last = 0.0
        while (probe.diag("bridge", "ticks") or 0) < TICKS:
            graph.assert_running()
            time.sleep(1.0)
            if time.monotonic() - last >= 30:
                last = time.monotonic()
                b, e, p, lr = (probe.diagnostics.get(n, {}) for n in
                               ("bridge", "executor", "planner", "learner"))
                print(f"[{last - t0:5.0f} s] ticks {b.get('ticks')} episode {b.get('episode')} "
                      f"return {b.get('last_return')} | gaps {e.get('gaps')} | d {p.get('d')} "
                      f"T_i p99 {p.get('t_i_ms_p99')} ms | learner transitions "
                      f"{lr.get('real_transitions')} updates {lr.get('td3_updates')} "
                      f"version {lr.get('checkpoint_version')}", flush=True)
        wall_s = time.monotonic() - t0
        load = os.getloadavg()
        bridge = graph.stop("bridge")
        executor = graph.stop("executor")
        planner = graph.stop("planner")
        learner = graph.stop("learner", timeout_s=90)
        recorder = graph.stop("recorder")
    finally:
        graph.close()
        probe.close()

    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    with AnyReader([bags / "bench"], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as r:
        recorded = sum(1 for c, _, _ in r.messages() if c.topic == "/furuta/joint_states")
    result = {
        "ticks": bridge["ticks"], "wall_s": round(wall_s, 1), "loadavg": load,
        "gaps": executor["gaps"], "fallback_ticks": executor["fallback_ticks"],
        "plans_late": executor["plans_late"], "plans_accepted": executor["plans_accepted"],
        "bridge_realtime": bridge["realtime"],
        "jitter_ms": [bridge["jitter_ms_p50"], bridge["jitter_ms_p99"], bridge["jitter_ms_max"]],
        "stale_ticks": bridge["stale_ticks"], "overruns": bridge["overruns"],
        "d": planner["d"], "t_i_ms": [planner["t_i_ms_p50"], planner["t_i_ms_p99"],
                                      planner["t_i_ms_max"]],
        "plan_latency_ms": [executor["plan_latency_ms_p50"], executor["plan_latency_ms_p99"]],
        "latency_target_ms": planner["t_i_ms_p99"] + 5.0,
        "joint_states_published": bridge["ticks"], "joint_states_recorded": recorded,
        "recorder_dropped": recorder["dropped"],
        "episodes": bridge["episodes_done"], "last_return": bridge["last_return"],
        "learner": {k: learner[k] for k in ("real_transitions", "td3_updates", "model_fits",
                                            "imagination_rounds", "version",
                                            "checkpoint_version", "best_eval_return")},
        "planner_swaps": planner["swaps"],
    }
    print("\nBENCH ros_graph " + json.dumps(result, indent=1))
    assert recorded == bridge["ticks"]
