"""Shared pytest fixtures, and the order the long tests run in under pytest-xdist."""

from __future__ import annotations

from pathlib import Path

import pytest
from plant_helpers import SCENARIOS, GroundStartPair, ground_start_pair

LONG_TESTS: dict[str, float] = {
    # node id prefix: wall seconds of each test it names (the longest prefix that matches counts), setup and teardown
    # included (a module or session fixture's run is charged to the test that builds it), from `--cpu-report=FILE` of a
    # suite at one worker per core on the 2-core machine beside other helpers' work (load average 6-13;
    # docs/benchmarks.md, "Issue 22, fifth session: the test suite"; the record has each test's CPU too).
    "tests/test_control_limits.py::test_beyond_quick_prints": 174.0,  # in-process, 22-32 s of CPU (HiGHS)
    "tests/test_beyond.py::test_limit_aware_law_converges_within_the_caps_in_lockstep": 36.0,
    "tests/test_beyond.py::test_limit_aware_law_converges_within_the_caps_in_lockstep[beyond-leader-follower-px4]": 81.0,
    "tests/test_beyond.py::test_limit_aware_law_converges_within_the_caps_in_lockstep[beyond-nominal-px4]": 64.0,
    "tests/test_beyond.py::test_limit_aware_law_converges_within_the_caps_in_lockstep[beyond-nominal-ardupilot-j50]":
        64.0,
    "tests/test_beyond.py::test_limit_aware_law_converges_within_the_caps_in_lockstep[beyond-leader-follower-ardupilot]":
        62.0,
    "tests/test_beyond.py::test_limit_aware_law_converges_within_the_caps_in_lockstep[beyond-nominal-ardupilot]": 48.0,
    "tests/test_beyond.py::test_limit_aware_law_converges_within_the_caps_in_lockstep[beyond-workspace": 19.0,
    "tests/test_reference.py::test_reference_cli_writes_the_contract": 58.0,
    "tests/test_soak.py": 51.0,
    "tests/test_realtime_fidelity.py::test_realtime_paper_run_is_released": 50.0,
    "tests/test_multihost.py::test_swarm_over_three_hosts": 44.0,
    "tests/test_faults_restart.py::test_killed_agent_restarts": 42.0,
    "tests/test_agent_ground_start.py::test_agents_take_off_and_hold": 37.0,
    "tests/test_ground_start_repeatable.py": 36.0,  # the pair of runs, which the hash test's ground entries read too
    "tests/test_plant_mavsdk.py": 32.0,
    "tests/test_control_limits.py::test_followers_running_the_formation_law": 34.0,
    "tests/test_faults_run.py::test_link_loss_latency_jitter_cut": 34.0,
    "tests/test_plant_lockstep.py::test_lockstep_repeatable_and_records": 32.0,
    "tests/test_run.py::test_realtime_run_serves_its_agents": 30.0,
    "tests/test_run.py::test_nominal_lockstep_matches_reference": 30.0,
    "tests/test_beyond.py::test_the_ardupilot_leader_needs_the_gain_schedule": 29.0,
}
"""The known-long tests, kept here only. With ``--dist worksteal`` each worker first gets a contiguous share of
the collection and an idle one takes the *tail* of the longest queue; a 150 s test near the end of a share starts
late and makes the suite's tail. :func:`pytest_collection_modifyitems` therefore deals these tests among the
workers by weight (longest first, each to the least loaded share) and puts them at the head of their worker's
share; every other test keeps its order and fills the shares. Tests that share a module-scoped fixture instance
move together (it is built once per worker that runs them)."""


def _weight(nodeid: str) -> float:
    matches = [p for p in LONG_TESTS if nodeid.startswith(p)]
    return LONG_TESTS[max(matches, key=len)] if matches else 0.0


def _group(item) -> object:
    """Tests that must stay on one worker: those reading one module-scoped fixture instance, or one parametrized
    session-scoped fixture instance (across modules: ``ground_start_runs``); else the test alone."""
    info = getattr(item, "_fixtureinfo", None)
    params = getattr(getattr(item, "callspec", None), "params", {})
    defs = {name: d[-1].scope for name, d in (info.name2fixturedefs.items() if info else ()) if d}
    session = sorted((name, repr(params[name])) for name, scope in defs.items() if scope == "session" and name in params)
    if session:
        return ("session", tuple(session))
    shared = sorted((name, repr(params.get(name))) for name, scope in defs.items()
                    if scope in ("module", "class", "package"))
    return (item.nodeid.split("::")[0], tuple(shared)) if shared else item.nodeid


def _shares(total: int, workers: int) -> list[int]:
    """Sizes of xdist worksteal's first shares: worker i gets ``remaining // (workers - i)`` items."""
    sizes = []
    for i in range(workers):
        sizes.append(total // (workers - i))
        total -= sizes[-1]
    return sizes


def deal(items: list, workers: int, weight=lambda item: _weight(item.nodeid), group=_group) -> list:
    """``items`` reordered so that each of ``workers`` first shares begins with its part of the long tests."""
    groups: dict[object, list] = {}
    for item in items:
        groups.setdefault(group(item), []).append(item)
    weights = {g: sum(weight(i) for i in its) for g, its in groups.items()}
    heavy = sorted((g for g in groups if weights[g] > 0), key=lambda g: -weights[g])
    sizes = _shares(len(items), workers)
    bins: list[list] = [[] for _ in range(workers)]
    load = [0.0] * workers
    for g in heavy:
        room = [b for b in range(workers) if len(bins[b]) + len(groups[g]) <= sizes[b]] or list(range(workers))
        b = min(room, key=lambda b: load[b])
        bins[b].extend(groups[g])
        load[b] += weights[g]
    placed = {id(i) for b in bins for i in b}
    light = [i for i in items if id(i) not in placed]
    out: list = []
    for b in range(workers):
        take = max(0, sizes[b] - len(bins[b]))
        out += bins[b] + light[:take]
        light = light[take:]
    return out + light


def pytest_collection_modifyitems(config, items):
    workers = getattr(config, "workerinput", {}).get("workercount")  # set on an xdist worker
    if workers and workers > 1:
        items[:] = deal(items, int(workers))


@pytest.fixture(scope="session")
def scenario_dir() -> Path:
    """The repository's scenarios/ folder."""
    return SCENARIOS


@pytest.fixture(scope="session")
def ground_start_runs(request, tmp_path_factory) -> GroundStartPair:
    """The ground-start run pair of the dialect given as the indirect parameter (``parametrize("ground_start_runs",
    ["px4"], indirect=True)``), flown once per worker and read by both the repeatability and the hash test (the
    ordering below keeps the tests of one dialect on one worker)."""
    return ground_start_pair(request.param, tmp_path_factory.mktemp(f"ground-start-{request.param}"))
