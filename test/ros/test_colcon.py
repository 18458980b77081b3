"""`colcon build` of the repository gives what `ros2 run rthcp_ros <exe>` needs: the ament
index resolves the package, and lib/rthcp_ros/<exe> exists and starts for every node."""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
NODES = ("bridge", "planner", "executor", "learner", "recorder")


def _colcon() -> str:
    found = shutil.which("colcon") or str(Path(sys.executable).parent / "colcon")
    if not Path(found).exists():
        pytest.skip("colcon is not installed")
    return found


def test_colcon_build_installs_every_node_for_ros2_run(tmp_path, domain_id):
    build = subprocess.run(
        [_colcon(), "--log-base", str(tmp_path / "log"), "build", "--base-paths", str(REPO),
         "--build-base", str(tmp_path / "build"), "--install-base", str(tmp_path / "install")],
        cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stdout + build.stderr

    prefix = tmp_path / "install" / "rthcp_ros"
    site = next(prefix.glob("lib/python3*/site-packages"))
    env = dict(os.environ, AMENT_PREFIX_PATH=str(prefix), ROS_DOMAIN_ID=str(domain_id),
               PYTHONPATH=os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")]))
    # what `ros2 run` does: ament index -> prefix -> lib/<package>/<executable>
    resolve = subprocess.run(
        [sys.executable, "-c", "from ament_index_python.packages import get_package_prefix,"
         " get_package_share_directory as share; print(get_package_prefix('rthcp_ros'));"
         " print(share('rthcp_ros'))"], env=env, capture_output=True, text=True, timeout=60)
    assert resolve.returncode == 0, resolve.stderr
    found_prefix, found_share = resolve.stdout.split()
    assert Path(found_prefix) == prefix
    assert (prefix / "share/ament_index/resource_index/packages/rthcp_ros").is_file()
    for node in NODES:
        assert (Path(found_share) / "config" / f"{node}.yaml").is_file(), node

    for node in NODES:
        exe = Path(found_prefix) / "lib" / "rthcp_ros" / node
        assert exe.is_file() and os.access(exe, os.X_OK), exe
        ran = subprocess.run([str(exe), "--help"], cwd=tmp_path, env=env, capture_output=True,
                             text=True, timeout=120)
        assert ran.returncode == 0, (node, ran.stderr[-2000:])
        assert f"ros2 run rthcp_ros {node}" in ran.stdout and "parameters:" in ran.stdout

    # and one really starts as a node from the installed tree, with the installed config
    exe = Path(found_prefix) / "lib" / "rthcp_ros" / "executor"
    log = tmp_path / "executor.log"
    with open(log, "w") as out:
        proc = subprocess.Popen([str(exe), "--ros-args", "--params-file",
                                 str(Path(found_share) / "config" / "executor.yaml")],
                                cwd=tmp_path, env=env, stdout=out, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60
        while "executor ready" not in log.read_text() and time.monotonic() < deadline \
                and proc.poll() is None:
            time.sleep(0.2)
        time.sleep(2.0)
        assert proc.poll() is None, log.read_text()
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=20)
    output = log.read_text()
    assert "executor ready" in output and "SUMMARY" in output, output
