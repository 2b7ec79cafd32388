"""Beyond the paper, end to end: the limit-aware law on vehicles that fly like PX4 or ArduCopter (the plant's motion models),
through ``loadshare run`` in lockstep (real plant and agent processes, UDP MAVLink, Zenoh on loopback).

Each scenario must converge (attitude error <= 0.01 rad, formation settled, centroid at the COM) within its
duration, never send a setpoint above the caps it knows, and match the in-process reference. The unchanged
(paper) law on the same vehicles does not converge (checked in-process: the same model the run reproduces)."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
from plant_helpers import SCENARIOS, isolated_scenario

from loadshare.bridge.scenario import load_scenario
from loadshare.tools.metrics import summarize
from loadshare.tools.reference import run_reference

CLI = [sys.executable, "-m", "loadshare.tools.cli"]
integration = pytest.mark.integration
SCENARIO_NAMES = ["beyond-nominal-px4", "beyond-leader-follower-px4", "beyond-workspace-leader-follower",
                  "beyond-nominal-ardupilot", "beyond-nominal-px4-j50", "beyond-leader-follower-ardupilot"]


@pytest.fixture(scope="module", params=SCENARIO_NAMES)
def beyond_run(request, tmp_path_factory):
    d = tmp_path_factory.mktemp(request.param)
    sc = isolated_scenario(SCENARIOS / f"{request.param}.toml", d)
    out = d / "out"
    proc = subprocess.run(CLI + ["run", str(sc), "--out", str(out), "--quiet"], capture_output=True, text=True,
                          timeout=1800)
    return request.param, proc, out


@integration
def test_limit_aware_law_converges_within_the_caps_in_lockstep(beyond_run):
    name, proc, out = beyond_run
    assert proc.returncode == 0, proc.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    sc = load_scenario(SCENARIOS / f"{name}.toml")
    assert s["converged"] is True, {k: s[k] for k in ("attitude_settle_s", "formation_settle_s", "centroid_to_com_final_m")}
    assert s["attitude_settle_s"] < sc.duration_s and s["formation_settle_s"] < sc.duration_s
    dev = s["deviation_from_reference"]
    assert dev["max_abs_dq"] <= 1e-3 and dev["max_abs_dr_m"] <= 1e-2, dev
    c = sc.control
    for i, row in s["limits"]["per_am"].items():
        sp = row["setpoint_max_mps"]
        for key, cap in (("horizontal", c.speed_cap_horizontal_mps), ("up", c.speed_cap_up_mps),
                         ("down", c.speed_cap_down_mps)):
            assert cap == 0.0 or sp[key] <= cap, (i, sp)
        assert row["commanded"]["samples"] >= sc.steps  # every sample of the run had a command
        if c.workspace_radius_m > 0:
            assert row["max_grasp_offset_m"] <= c.workspace_radius_m + 0.01, (i, row)
    if c.workspace_radius_m > 0:
        cut = sum(r["commanded"]["workspace_samples"] for r in s["limits"]["per_am"].values())
        assert cut > 0, "the workspace limit must bind in this scenario"
    assert "## Limits" in (out / "report.md").read_text()


@pytest.mark.parametrize("name", [n for n in SCENARIO_NAMES if "workspace" not in n])
def test_the_unchanged_law_fails_on_the_same_vehicles(name):
    sc = load_scenario(SCENARIOS / f"{name}.toml")
    paper = dataclasses.replace(sc, duration_s=40.0, control=dataclasses.replace(
        sc.control, law="paper", response_time_s=0.0, speed_cap_horizontal_mps=0.0, speed_cap_up_mps=0.0,
        speed_cap_down_mps=0.0, workspace_radius_m=0.0, velocity_feedback_gain=0.0, formation_gate_mps=0.0))
    m = summarize(run_reference(paper), paper)
    assert m["converged"] is False and m["attitude_settle_s"] is None


@pytest.mark.parametrize("change", [{"velocity_feedback_gain": 0.0}, {"formation_gate_mps": 0.0}])
def test_the_paper_payload_needs_the_lag_compensation_and_the_formation_gate(change):
    """beyond-nominal-px4-j50 without either part of the design does not converge (in-process, same model)."""
    sc = load_scenario(SCENARIOS / "beyond-nominal-px4-j50.toml")
    assert sc.payload.inertia_kgm2[0] == 50.0  # the paper's payload
    without = dataclasses.replace(sc, control=dataclasses.replace(sc.control, **change))
    m = summarize(run_reference(without), without)
    assert m["converged"] is False and m["attitude_settle_s"] is None, m


def test_the_ardupilot_leader_needs_the_gain_schedule():
    """beyond-leader-follower-ardupilot with its gains fixed at either end of the schedule does not converge within
    its duration (in-process, same model): matched to the small-signal response the leader's large commands run into
    GUIDED's acceleration limit and the payload tumbles; matched to the large-signal one the last part is too slow."""
    sc = load_scenario(SCENARIOS / "beyond-leader-follower-ardupilot.toml")
    c = sc.control
    assert c.response_time_small_s > 0.0 and sc.roles.count("leader") == 1
    for tau in (c.response_time_small_s, c.response_time_s):
        fixed = dataclasses.replace(sc, control=dataclasses.replace(c, response_time_s=tau, response_time_small_s=0.0,
                                                                    response_schedule_rad=0.0))
        m = summarize(run_reference(fixed), fixed)
        assert m["converged"] is False and m["attitude_settle_s"] is None, (tau, m)


def test_the_unchanged_law_leaves_the_workspace():
    sc = load_scenario(SCENARIOS / "beyond-workspace-leader-follower.toml")
    paper = dataclasses.replace(sc, control=dataclasses.replace(sc.control, law="paper", workspace_radius_m=0.0))
    tr = run_reference(paper)
    assert np.linalg.norm(tr.r - tr.r[0][None], axis=2).max() > sc.control.workspace_radius_m + 1.0
