"""Serial-path speed (run: pytest -s test/benchmarks/bench_protocol.py).

Prints: parser throughput in State frames/s against what 1 kHz control needs (target: at
least 10x), encode + parse latency of one State frame, and the latency from the firmware
emulator writing a State to SerialBackend.read() returning it over a real pty, with the
emulator in its own process (as the firmware is on its own chip) and the host writing a
Command back every tick. RTHCP_BENCH_TICKS sets the number of ticks (default 3000 = 60 s;
the issue's 0-missed-ticks target is stated for 15000). The pty latency is mostly OS
scheduling: on a busy machine compare with `chrt -f 50 pytest -s ...` (both processes
SCHED_FIFO, as the bridge's realtime_priority parameter does).
"""
import ast
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from rthcp_core import protocol as proto
from rthcp_core.backends import SerialBackend
from rthcp_core.config import SerialConfig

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


def test_bench_emulator_to_serial_backend_latency() -> None:
    ticks = int(os.environ.get("RTHCP_BENCH_TICKS", "3000"))
    with tempfile.TemporaryDirectory(prefix="rthcp-bench-") as tmp:
        link, log = Path(tmp) / "tty", Path(tmp) / "send.log"
        emu = subprocess.Popen(
            [sys.executable, "-m", "rthcp_core.emulator", "--pty", "--link", str(link),
             "--send-log", str(log), "--duration-s", str(ticks * 0.02 + 30)],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            deadline = time.monotonic() + 30
            while not link.exists():
                assert time.monotonic() < deadline and emu.poll() is None, "emulator failed"
                time.sleep(0.05)
            backend = SerialBackend(SerialConfig(port=str(link)))
            received: dict[int, tuple[float, float]] = {}
            with backend:
                k = 0
                while len(received) < ticks:
                    sample = backend.read(0.2)
                    t = time.monotonic()
                    assert sample is not None, backend.diagnostics()
                    received[sample.seq] = (sample.host_time_s, t)
                    backend.write(0.5 * np.sin(0.05 * k))   # keep the watchdog fed
                    k += 1
                diag = backend.diagnostics()
        finally:
            emu.send_signal(signal.SIGINT)
            out, _ = emu.communicate(timeout=30)
        sent = {int(a): float(b) for a, b in
                (line.split() for line in log.read_text().splitlines())}
    stats_line = [line for line in out.splitlines() if "stopped;" in line]
    stats = ast.literal_eval(stats_line[-1].split("stopped; ", 1)[1]) if stats_line else {}
    seqs = np.array(sorted(received))
    latency_ms = np.array([(t - sent[seq]) * 1e3 for seq, (_, t) in received.items()])
    transport_ms = np.array([(rx - sent[seq]) * 1e3 for seq, (rx, _) in received.items()])
    host_ms = np.array([(t - rx) * 1e3 for rx, t in received.values()])
    missed = int(seqs[-1] - seqs[0] + 1 - len(seqs))
    print(f"\nemulator (own process) -> pty -> SerialBackend.read(), {len(latency_ms)} ticks "
          f"at 50 Hz:")
    print(f"  latency p50 {np.percentile(latency_ms, 50):.3f} ms, "
          f"p99 {np.percentile(latency_ms, 99):.3f} ms, "
          f"p99.9 {np.percentile(latency_ms, 99.9):.3f} ms, max {latency_ms.max():.3f} ms")
    for name, values in (("  of which pty transport", transport_ms),
                         ("  of which host parse+map", host_ms)):
        print(f"{name}: p50 {np.percentile(values, 50):.3f} ms, "
              f"p99 {np.percentile(values, 99):.3f} ms")
    worst = sorted(received, key=lambda q: received[q][1] - sent[q])[-5:]
    print(f"  worst ticks (index from the first): {[int(q - seqs[0]) for q in worst]}")
    print(f"  missed ticks: {missed} (backend seq_gaps {diag['seq_gaps']}, "
          f"missed_ticks {diag['missed_ticks']}), parser errors {diag['parser']['errors']}, "
          f"outages {diag['outages']}; emulator overruns {stats.get('overruns', 0)}, "
          f"states sent {stats.get('states_sent', 0)}")
    assert missed == 0 or missed == diag["missed_ticks"]
