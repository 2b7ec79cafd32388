"""A seeded lockstep run from the ground reproduces the same trajectory (docs/plant.md, "the start gate").

``scenarios/free-formation.toml`` (no payload, ``start = "ground"``, autopilot response) with
``loadshare run --lockstep``: real plant, agent and Zenoh processes on a private port block. The
agents arm, take off (ArduCopter: NAV_TAKEOFF, flown by the autopilot alone while the agent stays
silent; PX4: the agent's own climb in OFFBOARD, one lifecycle answer per sample) and fly formation. Two runs per dialect must give
byte-identical truth.csv, and the experiment must start with the takeoff over: every AM at rest at
the takeoff height (before the fix the gate opened on the watchdog, mid-takeoff, with a climb
velocity that had grown on the wall clock).

The second run is disturbed on purpose: one agent process per AM, and agent 0's process is stopped (SIGSTOP) for
:data:`plant_helpers.GROUND_START_STOP_S` wall seconds from its start, so it arms late in wall time while the
others' takeoffs already run simulated time (its ``arm`` event has t > 0). The trajectory must not depend on it.
(Before the gate was announced pending, the agents in control counted their 3 s from their first sample, used
them up before the gate, left GUIDED/OFFBOARD, and the run failed on its start-up timeout: the failure seen at
two test workers per core, issue 22.)
"""

from __future__ import annotations

import numpy as np
import pytest
from plant_helpers import GROUND_START_STOP_S
from plant_helpers import HASH_DURATION_S as DURATION_S

from loadshare.bridge.events import read_events
from loadshare.bridge.records import load_truth
from loadshare.bridge.scenario import load_scenario

pytestmark = pytest.mark.integration


@pytest.mark.parametrize("ground_start_runs", ["ardupilot", "px4"], indirect=True)
def test_free_formation_from_the_ground_is_repeatable_in_lockstep(ground_start_runs):
    # the pair (tests/conftest.py, plant_helpers.ground_start_pair) is flown once: run a is also the trajectory hash
    # test's free-formation run of this dialect
    dialect, runs = ground_start_runs.dialect, ground_start_runs.runs
    sc = load_scenario(ground_start_runs.scenario)
    late = [e for e in read_events(ground_start_runs.outs[1] / "plant.events.jsonl")
            if e["event"] == "arm" and e["vehicle"] == 0 and e["armed"]]
    assert late and late[0]["t"] > 0.0, (
        f"expected agent 0, stopped {GROUND_START_STOP_S} s at its start, to arm after simulated time ran for the "
        f"others' takeoffs (t > 0), got arm events {late}")
    a, b = (out / "truth.csv" for out in ground_start_runs.outs)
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
    events = list(read_events(ground_start_runs.outs[0] / "plant.events.jsonl"))
    for tag, out in zip("ab", ground_start_runs.outs, strict=True):
        watchdog = [e for e in read_events(out / "plant.events.jsonl") if e["event"] == "watchdog"]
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
