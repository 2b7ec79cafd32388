"""A seeded lockstep run from the ground reproduces the same trajectory (docs/plant.md, "the start gate").

``scenarios/free-formation.toml`` (no payload, ``start = "ground"``, autopilot response) with
``loadshare run --lockstep``: real plant, agent and Zenoh processes on a private port block. The
agents arm, take off (ArduCopter: NAV_TAKEOFF, flown by the autopilot alone while the agent stays
silent; PX4: the agent's own climb in OFFBOARD, one lifecycle answer per sample) and fly formation. Two runs per dialect must give
byte-identical truth.csv, and the experiment must start with the takeoff over: every AM at rest at
the takeoff height (before the fix the gate opened on the watchdog, mid-takeoff, with a climb
velocity that had grown on the wall clock).

The second run is disturbed on purpose: one agent process per AM (``--agent-hosts 3``, the first run has the
default hosts), and agent 0's process is stopped (SIGSTOP) for :data:`STOP_S` wall seconds from its start, so
it arms late in wall time while the others' takeoffs already run simulated time (its ``arm`` event has t > 0).
The trajectory must not depend on it. (Before the gate was announced pending, the agents in control counted
their 3 s from their first sample, used them up before the gate, left GUIDED/OFFBOARD, and the run failed on
its start-up timeout: the failure seen at two test workers per core, issue 22.)
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from plant_helpers import SCENARIOS, isolated_scenario

from loadshare.bridge.events import read_events
from loadshare.bridge.records import load_truth
from loadshare.bridge.scenario import load_scenario

pytestmark = pytest.mark.integration

DURATION_S = 3.0
STOP_S = 4.0
"""Wall seconds agent 0's process is stopped from its start in the disturbed run (its arming then comes
2-3 s of simulated time after the others' on the 2-core machine; the experiment's 3 s would be used up)."""


def _children(pid: int) -> dict[int, str]:
    """Child processes of ``pid`` (Linux /proc): pid → command line."""
    out = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            if ppid == pid:
                out[int(entry.name)] = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, IndexError, ValueError):
            continue  # gone meanwhile
    return out


def _run(scenario: Path, dialect: str, out: Path, stop_agent0_s: float = 0.0) -> subprocess.CompletedProcess:
    """``loadshare run --lockstep``; with ``stop_agent0_s``, one agent process per AM and agent 0's stopped for
    that many wall seconds from its start."""
    argv = [sys.executable, "-m", "loadshare.tools.cli", "run", str(scenario), "--lockstep", "--duration",
            str(DURATION_S), "--no-reference", "--quiet", "--dialect", dialect, "--out", str(out)]
    if stop_agent0_s:
        argv += ["--agent-hosts", "3"]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        if stop_agent0_s:
            events0 = str(out / "agents0.events.jsonl")  # agent host 0 runs agent 0 alone
            deadline = time.monotonic() + 60
            while not (host := [p for p, cmd in _children(proc.pid).items() if events0 in cmd]):
                assert proc.poll() is None and time.monotonic() < deadline, "expected agent host 0 to start"
                time.sleep(0.005)
            os.kill(host[0], signal.SIGSTOP)
            time.sleep(stop_agent0_s)
            os.kill(host[0], signal.SIGCONT)
        stdout, stderr = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return subprocess.CompletedProcess(argv, proc.returncode, stdout, stderr)


@pytest.mark.parametrize("dialect", ["ardupilot", "px4"])
def test_free_formation_from_the_ground_is_repeatable_in_lockstep(tmp_path, dialect):
    scenario = isolated_scenario(SCENARIOS / "free-formation.toml", tmp_path)
    sc = load_scenario(scenario)
    runs = [_run(scenario, dialect, tmp_path / "a"), _run(scenario, dialect, tmp_path / "b", stop_agent0_s=STOP_S)]
    late = [e for e in read_events(tmp_path / "b" / "plant.events.jsonl")
            if e["event"] == "arm" and e["vehicle"] == 0 and e["armed"]]
    assert late and late[0]["t"] > 0.0, (
        f"expected agent 0, stopped {STOP_S} s at its start, to arm after simulated time ran for the others' "
        f"takeoffs (t > 0), got arm events {late}")
    a, b = tmp_path / "a" / "truth.csv", tmp_path / "b" / "truth.csv"
    ta, tb = a.read_bytes(), b.read_bytes()
    tr = load_truth(a)
    if ta != tb:
        other = load_truth(b)
        k = next((k for k in range(min(len(tr.t), len(other.t))) if not (
            np.array_equal(tr.r[k], other.r[k]) and np.array_equal(tr.v[k], other.v[k]))), None)
        if k is None:  # r and v agree where both have rows: one run is shorter, or q / omega differ
            pytest.fail(f"{dialect}: expected byte-identical truth.csv of two seeded lockstep runs (b: agent 0 late); r and v agree "
                        f"over the {min(len(tr.t), len(other.t))} rows both have, the runs have {len(tr.t)} and "
                        f"{len(other.t)} rows (exit codes {[r.returncode for r in runs]})")
        pytest.fail(f"{dialect}: expected byte-identical truth.csv of two seeded lockstep runs (b: agent 0 late); first differing row "
                    f"{k} (t = {tr.t[k]:g} s): v {tr.v[k].tolist()} vs {other.v[k].tolist()}")
    for res in runs:  # after the comparison: a run that fails to repeat says so first
        assert res.returncode == 0, f"expected loadshare run to exit 0, got {res.returncode}:\n{res.stderr[-3000:]}"
    steps = round(DURATION_S / sc.control_period_s)
    assert len(tr.t) == steps + 1, f"expected {steps + 1} truth rows, got {len(tr.t)}"
    events = list(read_events(tmp_path / "a" / "plant.events.jsonl"))
    for tag in ("a", "b"):
        watchdog = [e for e in read_events(tmp_path / tag / "plant.events.jsonl") if e["event"] == "watchdog"]
        assert not watchdog, f"run {tag}: expected no vehicle given up by the watchdog before or after the gate, got {watchdog}"
    # the formation moved during the experiment (not a trivial constant file)
    assert np.ptp(tr.r[:, :, :2]) > 0.01, "expected the AMs to move horizontally after the gate"
    # r [m, body FLU, level] from the scenario's point, which is -position_ned_m[2] above the ground
    ground_to_point = -sc.payload.position_ned_m[2]
    heights = tr.r[0, :, 2] + ground_to_point
    if dialect == "px4":
        # every agent climbed from the ground on its lifecycle answers, stepped in simulated time, and its AM
        # stood still from its first control sample (at 90 % of the takeoff height) to the gate: the same
        # height and velocity for every AM, whenever each agent got there on the wall clock
        assert np.ptp(heights) == 0.0 and heights[0] >= 0.9 * sc.agent.takeoff_alt_m - 1e-9, (
            f"expected every AM at the same height >= {0.9 * sc.agent.takeoff_alt_m:g} m at the gate, "
            f"got {heights.tolist()}")
        assert np.ptp(tr.v[0], axis=0).tolist() == [0.0] * 3, f"expected the same velocity for every AM at the gate, got {tr.v[0].tolist()}"
    if dialect == "ardupilot":
        # the experiment starts with every NAV_TAKEOFF done: at rest at the takeoff height
        assert heights.tolist() == [sc.agent.takeoff_alt_m] * sc.n, (
            f"expected every AM at {sc.agent.takeoff_alt_m} m at the gate, got {heights.tolist()}")
        assert not np.any(tr.v[0]), f"expected every AM at rest at the gate, got v = {tr.v[0].tolist()}"
        takeoffs = [e for e in events if e["event"] == "takeoff"]
        gate = next(e for e in events if e["event"] == "gate_open")
        assert len(takeoffs) == sc.n and gate["t"] > 0.0, (
            f"expected {sc.n} takeoffs flown in simulated time before the gate, got {takeoffs}, gate {gate}")
