"""Fixtures for the real-process ROS tests: each test gets its own ROS_DOMAIN_ID, a Graph
of node subprocesses and a Probe node (see harness.py)."""
from __future__ import annotations

import pytest

from harness import Graph, Probe, new_domain_id


@pytest.fixture
def domain_id() -> int:
    return new_domain_id()


@pytest.fixture
def graph(tmp_path, domain_id):
    g = Graph(tmp_path, domain_id)
    yield g
    g.close()


@pytest.fixture
def probe(domain_id):
    p = Probe(domain_id)
    yield p
    p.close()


@pytest.fixture
def fast_planner() -> tuple[str, ...]:
    """Planner parameters small enough to keep up on a loaded 2-core CI machine (eager:
    compiling in every node process would cost a minute each)."""
    return ("planner.torch_compile:=false", "planner.population:=64",
            "planner.policy_samples:=8", "planner.elites:=8",
            "planner.iterations:=2", "planner.horizon:=10", "calibration_plans:=20",
            "calibration_margin:=2.0")
