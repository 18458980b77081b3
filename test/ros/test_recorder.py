"""The recorder as a real process: a writer thread that cannot write ends the node."""
from __future__ import annotations

import shutil
import time


def test_recorder_whose_bag_directory_vanished_ends_with_status_1(graph, probe, tmp_path):
    """The bag directory deleted under a running recorder (a disk unmounted, a cleanup job):
    closing the split fails in the writer thread. The recorder must end (status 1, error in
    its log), not keep receiving and counting while nothing reaches a bag."""
    from rthcp_ros import common

    out = tmp_path / "bags"
    recorder = graph.start("recorder", f"output:={out}", "bag_name:=b",
                           "topics:=['/rthcp/checkpoint']", "max_bag_duration_s:=0.5",
                           "split_on_episode:=false")
    assert graph.wait_log("recorder", "recording", 60), recorder.log()[-3000:]
    probe.announce("/nowhere/a.pt", 1)
    assert probe.wait_for(lambda: (probe.diag("recorder", "written") or 0) >= 1, 30, graph), \
        (probe.diagnostics.get("recorder"), recorder.log()[-2000:])
    shutil.rmtree(out / "b")
    time.sleep(0.6)                      # the next message closes the split (0.5 s)
    probe.announce("/nowhere/b.pt", 2)
    recorder.popen.wait(timeout=30)
    log = recorder.log()
    assert recorder.popen.returncode == common.EXIT_WORKER_FAILED, log[-3000:]
    assert "recorder-writer thread failed: FileNotFoundError" in log, log[-3000:]
    summary = graph.stop("recorder")     # already ended: reads its SUMMARY line
    assert summary["written"] == 1, summary
