"""Serial-path speed (run: pytest -s test/benchmarks/bench_protocol.py).

Prints: parser throughput in State frames/s against what 1 kHz control needs (target: at
least 10x), encode + parse latency of one State frame, and the latency target as it
is stated: device State frame -> JointState published. The firmware emulator runs in its
own process (as the firmware is on its own chip) and serves a real pty; the bridge node
(rthcp_ros.bridge_node.BridgeNode, backend serial, with its executor spinning) runs in this
process. Per tick it reports, on the one system-wide monotonic clock:

    total      emulator writes the State  ->  bridge's publish() of its JointState returned
    transport  emulator writes the State  ->  SerialBackend's read of the bytes returned
               (the kernel's pty delivery plus this process being woken and scheduled)
    host       bytes read                 ->  JointState published: the host's own code,
               split into parse (frame -> Sample returned by read()), tick (safety, episode
               bookkeeping) and publish (message and rclpy publish)

RTHCP_BENCH_TICKS sets the number of ticks (default 3000 = 60 s; the 0-missed-ticks
target is stated for 15000). RTHCP_BENCH_RT=50 gives the bridge its realtime_priority (the
shipped config/bridge.yaml uses 50); the default 0 is normal priority. RTHCP_BENCH_SPIN_S
sets serial.spin_before_state_s (default 0: the bridge blocks in select). The pty latency is
mostly OS scheduling: report the machine's load (`uptime`) with every figure.
"""
import ast
import gc
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from rthcp_core.hardware import protocol as proto

NEED_FRAMES_S = 1000   # 1 kHz control: one State per tick


def _states(n: int, seed: int = 0) -> list[proto.State]:
    rng = np.random.default_rng(seed)
    counts = rng.integers(-4000, 4000, size=(n, 2))
    return [proto.State(k, 20_000 * k, int(c[0]), int(c[1]), int(rng.integers(-4000, 4000)),
                        1) for k, c in enumerate(counts)]


def _throughput(data: bytes, chunk: int, n_frames: int) -> float:
    best = 0.0
    for _ in range(3):
        parser = proto.StreamParser()
        start = time.perf_counter()
        got = 0
        for i in range(0, len(data), chunk):
            got += len(parser.feed(data[i:i + chunk]))
        seconds = time.perf_counter() - start
        assert got == n_frames
        best = max(best, n_frames / seconds)
    return best


def test_bench_parser_throughput_and_latency() -> None:
    n = 20_000
    states = _states(n)
    data = b"".join(proto.encode(s) for s in states)
    print(f"\nparser throughput ({n} State frames of {proto.STATE_FRAME_SIZE} B, best of 3):")
    for chunk, label in ((proto.STATE_FRAME_SIZE, "one frame per feed"),
                         (4096, "4 KiB per feed"), (7, "7 B per feed (split frames)")):
        rate = _throughput(data, chunk, n)
        print(f"  {label:28s} {rate:10,.0f} frames/s = {rate / NEED_FRAMES_S:6.1f}x "
              f"the 1 kHz need")
    # the same with 5 % of frames corrupted: resynchronisation cost
    rng = np.random.default_rng(1)
    dirty = bytearray(data)
    for k in rng.choice(n, size=n // 20, replace=False):
        dirty[k * proto.STATE_FRAME_SIZE + int(rng.integers(3, proto.STATE_FRAME_SIZE))] ^= 0x5A
    parser = proto.StreamParser()
    start = time.perf_counter()
    got = sum(len(parser.feed(bytes(dirty[i:i + 4096]))) for i in range(0, len(dirty), 4096))
    rate = got / (time.perf_counter() - start)
    print(f"  {'5% corrupted, 4 KiB feeds':28s} {rate:10,.0f} good frames/s "
          f"({got} good, {parser.stats.crc_errors} CRC errors)")

    parser = proto.StreamParser()
    encode_ns, parse_ns = [], []
    for s in states[:10_000]:
        t0 = time.perf_counter_ns()
        frame = proto.encode(s)
        t1 = time.perf_counter_ns()
        assert len(parser.feed(frame)) == 1
        t2 = time.perf_counter_ns()
        encode_ns.append(t1 - t0)
        parse_ns.append(t2 - t1)
    for name, values in (("encode", encode_ns), ("parse", parse_ns),
                         ("encode+parse", np.add(encode_ns, parse_ns))):
        us = np.asarray(values) / 1e3
        print(f"  {name:13s} one State frame: p50 {np.percentile(us, 50):6.1f} us, "
              f"p99 {np.percentile(us, 99):6.1f} us")


def _percentiles(name: str, values_ms: np.ndarray) -> str:
    return (f"  {name:10s} p50 {np.percentile(values_ms, 50):7.3f} ms, "
            f"p99 {np.percentile(values_ms, 99):7.3f} ms, "
            f"p99.9 {np.percentile(values_ms, 99.9):7.3f} ms, max {values_ms.max():7.3f} ms")


def test_bench_device_state_to_joint_state_published() -> None:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from rthcp_ros.bridge_node import BridgeNode

    ticks = int(os.environ.get("RTHCP_BENCH_TICKS", "3000"))
    priority = int(os.environ.get("RTHCP_BENCH_RT", "0"))
    spin_s = float(os.environ.get("RTHCP_BENCH_SPIN_S", "0"))
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="rthcp-bench-") as tmp:
        link, log = Path(tmp) / "tty", Path(tmp) / "send.log"
        emu = subprocess.Popen(
            [sys.executable, "-m", "rthcp_core.hardware.emulator", "--pty", "--link", str(link),
             "--send-log", str(log), "--duration-s", str(ticks * 0.02 + 60)],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        # seq -> (bytes read, read() returned, publish called, publish returned)
        published: dict[int, tuple[float, float, float, float]] = {}
        node = executor = None
        try:
            deadline = time.monotonic() + 30
            while not link.exists():
                assert time.monotonic() < deadline and emu.poll() is None, "emulator failed"
                time.sleep(0.05)
            rclpy.init(domain_id=200 + os.getpid() % 30, args=[
                "bench", "--ros-args", "-p", "backend:=serial", "-p", f"serial.port:={link}",
                "-p", f"realtime_priority:={priority}", "-p", "task.episode_steps:=100000",
                "-p", f"serial.spin_before_state_s:={spin_s}"])
            node = BridgeNode()
            gc.freeze()   # as common.run_node does once the node is built
            backend_read, publish_state = node.logic.backend.read, node._publish_state
            last = []

            def read(timeout_s):
                sample = backend_read(timeout_s)
                if sample is not None:
                    last[:] = [sample, time.monotonic()]
                return sample

            def publish(*args):
                called = time.monotonic()
                publish_state(*args)
                done = time.monotonic()
                if last:              # (the first tick may have been read unwrapped)
                    published[last[0].seq] = (last[0].host_time_s, last[1], called, done)

            node.logic.backend.read, node._publish_state = read, publish
            executor = SingleThreadedExecutor()
            executor.add_node(node)
            spinner = threading.Thread(target=executor.spin, daemon=True)
            spinner.start()
            deadline = time.monotonic() + ticks * 0.02 * 1.5 + 30
            while len(published) < ticks:
                assert time.monotonic() < deadline, node.values()
                time.sleep(0.2)
            diag = node.logic.backend.diagnostics()
            values = node.values()
        finally:
            if node is not None:
                node._stop.set()
                node._thread.join(2.0)
                node.logic.backend.close()
                if executor is not None:
                    executor.shutdown(timeout_sec=1.0)
                node.destroy_node()
            rclpy.try_shutdown()
            emu.send_signal(signal.SIGINT)
            out, _ = emu.communicate(timeout=30)
        sent = {int(a): float(b) for a, b in
                (line.split() for line in log.read_text().splitlines())}
    load_after = os.getloadavg()
    stats_line = [line for line in out.splitlines() if "stopped;" in line]
    stats = ast.literal_eval(stats_line[-1].split("stopped; ", 1)[1]) if stats_line else {}
    seqs = np.array(sorted(published))
    times = np.array([(sent[q],) + published[q] for q in seqs]) * 1e3
    total = times[:, 4] - times[:, 0]
    transport = times[:, 1] - times[:, 0]
    host = times[:, 4] - times[:, 1]
    missed = int(seqs[-1] - seqs[0] + 1 - len(seqs))
    print(f"\ndevice State (emulator process) -> pty -> bridge JointState published, "
          f"{len(seqs)} ticks at 50 Hz, realtime_priority {priority}, spin_before_state_s "
          f"{spin_s} ({diag['polled_reads']} reads while polling) "
          f"(granted: {values['realtime']}); load 1-min {load_before[0]:.2f} before, "
          f"{load_after[0]:.2f} after:")
    print(_percentiles("total", total))
    print(_percentiles("transport", transport))
    print(_percentiles("host", host))
    for name, (a, b) in (("parse", (1, 2)), ("tick", (2, 3)), ("publish", (3, 4))):
        print("  " + _percentiles(name, times[:, b] - times[:, a]))
    worst = seqs[np.argsort(total)[-5:]]
    print(f"  worst ticks (index from the first): {[int(q - seqs[0]) for q in worst]}")
    print(f"  missed ticks: {missed} (backend seq_gaps {diag['seq_gaps']}, missed_ticks "
          f"{diag['missed_ticks']}, outage_missed_ticks "
          f"{diag.get('outage_missed_ticks', 'n/a')}), "
          f"parser errors {diag['parser']['errors']}, outages {diag['outages']} (stalls "
          f"{diag.get('stalls', 'n/a')}, reconnects {diag['reconnects']}); emulator overruns "
          f"{stats.get('overruns', 0)}, states sent {stats.get('states_sent', 0)}")
    if diag["outages"]:
        print(f"  outage cause: {diag['outage_cause']!r}; last error: {diag['last_error']!r}")
    # the backend's own count agrees with what the benchmark saw (outages included)
    assert missed == diag["missed_ticks"], (missed, diag)
