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
from scipy.spatial.transform import Rotation

from loadshare.agents.control import Observation, formation_law, incident_edges
from loadshare.bridge.formation import Formation
from loadshare.bridge.frames import quat_rotmat
from loadshare.bridge.scenario import load_scenario
from loadshare.tools import beyond
from loadshare.tools.metrics import summarize
from loadshare.tools.reference import run_reference

CLI = [sys.executable, "-m", "loadshare.tools.cli"]
integration = pytest.mark.integration
SCENARIO_NAMES = ["beyond-nominal-px4", "beyond-leader-follower-px4", "beyond-workspace-leader-follower",
                  "beyond-nominal-ardupilot", "beyond-nominal-px4-j50", "beyond-leader-follower-ardupilot",
                  "beyond-nominal-ardupilot-j50"]


@pytest.fixture(scope="module", params=SCENARIO_NAMES)
def beyond_run(request, tmp_path_factory):
    d = tmp_path_factory.mktemp(request.param)
    sc = isolated_scenario(SCENARIOS / f"{request.param}.toml", d)
    out = d / "out"
    proc = subprocess.run(CLI + ["run", str(sc), "--out", str(out), "--quiet", "--no-plots"], capture_output=True, text=True,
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


def _lf_j50(**control):
    """paper-leader-follower with the paper's payload behind PX4 (tools/beyond.py ``lf_j50``), 5 s: every run
    of the docs' table has spun past 10 rad/s by 4.3 s."""
    sc = beyond.lf_j50(load_scenario(SCENARIOS / "paper-leader-follower.toml"), **control)
    return dataclasses.replace(sc, duration_s=5.0)


def test_best_effort_am_flies_the_admissible_setpoint_that_moves_it_fastest_toward_the_com():
    sc = _lf_j50()
    am = beyond.BestEffortAM(sc, 0)
    rng = np.random.default_rng(3)
    for _ in range(50):
        q = Rotation.random(random_state=rng).as_quat(scalar_first=True)
        u = am.step(Observation(t=0.0, q=q, omega=np.zeros(3)))
        rot = quat_rotmat(q)
        v = rot @ u
        assert np.hypot(v[0], v[1]) == pytest.approx(10.0) and min(abs(v[2] - 2.5), abs(v[2] + 1.5)) < 1e-12
        # no admissible world velocity (|v_h| <= 10, -1.5 <= v_z <= 2.5) moves the AM faster along the direction to the COM
        ang, rad = rng.uniform(0, 2 * np.pi, 2000), 10.0 * np.sqrt(rng.uniform(0, 1, 2000))
        trial = np.column_stack([rad * np.cos(ang), rad * np.sin(ang), rng.uniform(-1.5, 2.5, 2000)])
        assert (trial @ rot @ am.direction).max() <= u @ am.direction + 1e-9


def test_run_reference_rejects_a_controller_list_of_the_wrong_length():
    sc = _lf_j50()
    with pytest.raises(ValueError, match="controllers: 7 given, the scenario has 8 AMs"):
        run_reference(sc, controllers=beyond.best_effort_controllers(sc, False)[:7])


@pytest.mark.parametrize("control", [{}, {"velocity_feedback_gain": 3.0, "formation_gate_mps": 0.5},
                                     {"velocity_feedback_gain": 6.0}])
def test_leader_follower_with_the_paper_payload_spins_away_behind_px4(control):
    """docs "Leader-follower: what only the leader can do": with j = 50 behind PX4 the limit-aware law (K = 0, 3, 6)
    lets the spin pass 10 rad/s within 5 s (3.98-4.28 s), the AM centroid never nearer than 1.4 m to the true COM
    (1.58 m at 0 s) on the way: the spin never starts to slow."""
    sc = _lf_j50(**control)
    rec = beyond.spin_record(run_reference(sc), sc)
    assert rec["omega_1s"] > 2.4 and rec["spin_away_s"] is not None, rec
    assert rec["com_reached_s"] is None and rec["offset_min_m"] > 1.4, rec


def test_a_best_effort_leader_cannot_stop_the_spin_where_every_am_at_best_effort_reaches_the_com():
    """The same with a leader that knows the COM and flies its best admissible setpoint toward it from t = 0
    (tools/beyond.py ``BestEffortAM``): the centroid does not move 0.05 m closer before the spin passes 10 rad/s;
    every AM doing so (the nominal variant's authority) brings the centroid to the COM after 1.03 s, at 1.8 rad/s."""
    sc = _lf_j50(velocity_feedback_gain=3.0)
    lead = beyond.spin_record(run_reference(sc, controllers=beyond.best_effort_controllers(sc, True)), sc)
    assert lead["spin_away_s"] is not None and lead["spin_away_s"] < 4.0, lead
    assert lead["com_reached_s"] is None and lead["offset_min_m"] > lead["offset_0_m"] - 0.05, lead
    every = beyond.spin_record(run_reference(sc, controllers=beyond.best_effort_controllers(sc, False)), sc)
    assert every["com_reached_s"] is not None and every["com_reached_s"] < 1.1, every
    assert every["omega_at_com_radps"] < 1.9 and every["omega_1s"] < lead["omega_1s"] - 0.5, (every, lead)


def test_the_followers_formation_commands_at_the_start_push_the_centroid_away_from_the_com():
    """At t = 0 the followers' formation commands sum to minus the leader's (1ᵀ D = 0) and point away from the COM
    (docs: why stiffer followers spin the paper's payload away sooner)."""
    sc = _lf_j50()
    form = Formation.from_scenario(sc)
    r0 = form.initial_positions()
    leader = sc.leaders()[0]
    edges = incident_edges(form, leader)
    lead = formation_law(1.0, edges, {e.neighbour: r0[e.neighbour] - r0[leader] for e in edges})
    push, angle = beyond.followers_formation_push(sc)
    assert push == pytest.approx(float(np.linalg.norm(lead[:2])), rel=1e-12)
    assert push > 3.0 and angle < 10.0, (push, angle)


def test_rotating_setpoint_speed_is_guideds_shaping_limit():
    """A setpoint turning at ω keeps within ArduCopter's shaping only up to min(WPNAV_ACCEL_Z/ω, PSC_JERK/ω²):
    defaults 1 m/s² and 5 m/s³ (WPNAV_ACCEL 2.5 m/s² does not bind), and a changed parameter moves it."""
    from loadshare.tools.beyond import rotating_setpoint_speed  # noqa: PLC0415 - the CLI module, only here

    assert rotating_setpoint_speed("ardupilot", 0.5) == pytest.approx(2.0)  # 1 m/s² / ω
    assert rotating_setpoint_speed("ardupilot", 5.0) == pytest.approx(0.2)  # both 1/ω and 5/ω²
    assert rotating_setpoint_speed("ardupilot", 10.0) == pytest.approx(0.05)  # 5 m/s³ / ω²
    sc = load_scenario(SCENARIOS / "beyond-nominal-ardupilot.toml")
    faster = dataclasses.replace(sc, plant=dataclasses.replace(sc.plant, autopilot_params={"WPNAV_ACCEL_Z": 200.0}))
    assert rotating_setpoint_speed("ardupilot", 0.5, faster) == pytest.approx(4.0)


def test_turnover_record_of_a_steady_spin():
    """turnover_record on a payload turning at a constant 2 rad/s about y, the AMs 1 m off the COM flying 1 m/s along
    body x: θ reaches π/2 at π/4 s, 10 s make 10/π turns, the flown world velocity turns too (2 m/s² in each axis)."""
    from loadshare.bridge.records import Trajectory  # noqa: PLC0415
    from loadshare.tools.beyond import turnover_record  # noqa: PLC0415

    sc = load_scenario(SCENARIOS / "beyond-nominal-px4-j50.toml")
    t = np.arange(0.0, 10.0 + 1e-9, 1e-3)
    q = np.stack([np.cos(t), 0.0 * t, np.sin(t), 0.0 * t], axis=1)  # rotation by 2t about y
    omega = np.tile([0.0, 2.0, 0.0], (t.size, 1))
    r = np.tile([1.0, 0.0, 0.0], (t.size, sc.n, 1))
    v = np.tile([1.0, 0.0, 0.0], (t.size, sc.n, 1))
    rec = turnover_record(Trajectory(t, q, omega, r, v), sc)
    assert rec["t_half_s"] == pytest.approx(np.pi / 4.0, abs=2e-3)
    assert rec["omega_half_radps"] == pytest.approx(2.0) and rec["omega_end_radps"] == pytest.approx(2.0)
    assert rec["offset_half_m"] == pytest.approx(1.0) and rec["offset_min_after_m"] == pytest.approx(1.0)
    assert rec["turns"] == pytest.approx(10.0 / np.pi, rel=1e-3)
    assert rec["acc_horizontal_max_mps2"] == pytest.approx(2.0, rel=1e-3)
    assert rec["acc_vertical_max_mps2"] == pytest.approx(2.0, rel=1e-3)


def test_arducopter_cannot_carry_the_paper_payload_through_the_turnover():
    """The finding of docs "What did not work" (ArduCopter, j = 50): beyond-nominal-px4-j50's design on the ArduCopter
    response reaches θ = π/2 with more torque arm and more spin than on PX4 (0.76 m at 2.5 rad/s against 0.46 m at
    1.6 rad/s), never removes the arm (≥ 0.6 m), and the payload spins up for good. If a design makes this converge,
    this test fails: ship it (beyond-nominal-ardupilot-j50 converges on a vehicle with raised shaping only)."""
    from loadshare.tools.beyond import turnover_record  # noqa: PLC0415

    px4 = dataclasses.replace(load_scenario(SCENARIOS / "beyond-nominal-px4-j50.toml"), duration_s=20.0)
    ap = dataclasses.replace(px4, network=dataclasses.replace(px4.network, dialect="ardupilot"))
    tr = run_reference(ap)
    rec, ref = turnover_record(tr, ap), turnover_record(run_reference(px4), px4)
    assert summarize(tr, ap)["converged"] is False
    assert rec["offset_half_m"] > 0.7 > 0.5 > ref["offset_half_m"], (rec, ref)
    assert rec["omega_half_radps"] > 2.3 > 1.7 > ref["omega_half_radps"], (rec, ref)
    assert rec["offset_min_after_m"] > 0.6 and rec["omega_end_radps"] > 20.0, rec


def test_beyond_nominal_ardupilot_j50_needs_the_tuned_shaping():
    """beyond-nominal-ardupilot-j50 with GUIDED's default shaping (no [plant.autopilot_params]) tumbles: the tuning,
    not the law alone, makes it converge (in-process, same model as the lockstep run)."""
    from loadshare.tools.beyond import turnover_record  # noqa: PLC0415

    sc = load_scenario(SCENARIOS / "beyond-nominal-ardupilot-j50.toml")
    assert dict(sc.plant.autopilot_params)["WPNAV_ACCEL"] == 500.0 and sc.payload.inertia_kgm2[0] == 50.0
    default = dataclasses.replace(sc, duration_s=20.0, plant=dataclasses.replace(sc.plant, autopilot_params=()))
    tr = run_reference(default)
    assert summarize(tr, default)["converged"] is False
    assert turnover_record(tr, default)["omega_end_radps"] > 20.0
