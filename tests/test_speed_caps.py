"""Speed caps read from the autopilot (``control.speed_caps_from = 'autopilot'``).

Unit: the conversion of the cap parameters (agents/lifecycle.py ``SpeedCapParams``), the link's retried
PARAM_REQUEST_READ (bridge/mavlink_link.py ``ParamReader``), the scenario rules, and the agent's ``caps``
state with a fake link (this file only). Integration: ``loadshare run`` in lockstep against the real plant
process with ``[plant.autopilot_params]`` overrides: the agents' setpoints keep to what the vehicles said.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import dataclass, field

import pytest
from plant_helpers import isolated_scenario

from loadshare.agents.agent import Agent, AgentOptions, AgentState
from loadshare.agents.ardupilot import ArduPilotLifecycle
from loadshare.agents.lifecycle import SpeedCapParams
from loadshare.agents.logs import EventLog
from loadshare.agents.px4 import Px4Lifecycle
from loadshare.bridge.mav import mavlink
from loadshare.bridge.mavlink_link import COMMAND_RETRIES, COMMAND_TRY_S, ParamRead, ParamReader
from loadshare.bridge.neighbours import Inbox
from loadshare.bridge.scenario import ScenarioError, parse_scenario
from loadshare.tools.reference import plant_speed_caps

CLI = [sys.executable, "-m", "loadshare.tools.cli"]
REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
integration = pytest.mark.integration


# ----------------------------------------------------------------------------- conversion


def test_ardupilot_caps_are_centimetres_per_second_px4_metres_per_second():
    ac = ArduPilotLifecycle.speed_cap_params
    assert ac.names == ("WPNAV_SPEED", "WPNAV_SPEED_UP", "WPNAV_SPEED_DN")
    assert ac.caps({"WPNAV_SPEED": (400.0, REAL32), "WPNAV_SPEED_UP": (250.0, REAL32),
                    "WPNAV_SPEED_DN": (150.0, REAL32)}) == pytest.approx((4.0, 2.5, 1.5))
    px4 = Px4Lifecycle.speed_cap_params
    assert px4.names == ("MPC_XY_VEL_MAX", "MPC_Z_VEL_MAX_UP", "MPC_Z_VEL_MAX_DN")
    assert px4.caps({"MPC_XY_VEL_MAX": (4.0, REAL32), "MPC_Z_VEL_MAX_UP": (3.0, REAL32),
                     "MPC_Z_VEL_MAX_DN": (1.5, REAL32)}) == (4.0, 3.0, 1.5)


@pytest.mark.parametrize("value, ptype, needle", [
    (None, REAL32, "has no parameter B"),
    (0.0, REAL32, "B = 0 is not a speed cap"),
    (-2.0, REAL32, "B = -2 is not a speed cap"),
    (math.nan, REAL32, "B = nan is not a speed cap"),
    (math.inf, REAL32, "B = inf is not a speed cap"),
    (3.0, mavlink.MAV_PARAM_TYPE_INT32, "B is not a REAL32"),
])
def test_a_cap_parameter_missing_or_not_a_speed_is_one_clear_line(value, ptype, needle):
    spec = SpeedCapParams("A", "B", "C", 1.0)
    values = {"A": (1.0, REAL32), "C": (1.0, REAL32)}
    if value is not None:
        values["B"] = (value, ptype)
    with pytest.raises(ValueError, match=needle) as exc:
        spec.caps(values)
    assert "\n" not in str(exc.value)


# ----------------------------------------------------------------------------- the link's reads


def test_param_reads_are_retried_like_commands_then_given_up():
    sent = []
    reader = ParamReader(sent.append)
    pr = reader.start("MPC_XY_VEL_MAX", 0.0)
    t = 0.0
    while reader.pending:
        t = reader.next_deadline()
        reader.tick(t)
    assert sent == ["MPC_XY_VEL_MAX"] * (COMMAND_RETRIES + 1)
    assert pr.timed_out and pr.done and pr.value is None
    assert t == pytest.approx((COMMAND_RETRIES + 1) * COMMAND_TRY_S)


def test_a_param_value_answers_the_read_of_its_name_only():
    reader = ParamReader(lambda name: None)
    a, b = reader.start("A", 0.0), reader.start("B", 0.0)
    assert reader.on_value("C", 1.0, REAL32) is None
    assert reader.on_value("B", 2.5, REAL32) is b and b.value == 2.5 and b.done and not a.done
    assert list(reader.pending) == ["A"]
    with pytest.raises(ValueError, match="longer than 16"):
        reader.start("X" * 17, 0.0)


# ----------------------------------------------------------------------------- scenario rules


def _scenario(dialect: str = "px4", **control):
    return parse_scenario({"scenario": {"name": "caps", "duration_s": 1.0}, "formation": {"n": 3},
                           "network": {"dialect": dialect}, "control": control})


def test_the_key_defaults_to_the_scenario_and_needs_the_limit_aware_law():
    assert _scenario().control.speed_caps_from == "scenario"
    with pytest.raises(ScenarioError, match="needs control.law = 'limit_aware'"):
        _scenario(speed_caps_from="autopilot")
    with pytest.raises(ScenarioError, match="speed_caps_from"):
        _scenario(law="limit_aware", speed_caps_from="vehicle")


def test_scenario_caps_conflict_with_caps_from_the_autopilot():
    with pytest.raises(ScenarioError, match="speed_cap_up_mps = 2.0 conflicts with control.speed_caps_from"):
        _scenario(law="limit_aware", speed_caps_from="autopilot", speed_cap_up_mps=2.0)


# ----------------------------------------------------------------------------- the agent's caps state


@dataclass
class _FakeLink:
    """What the agent's caps state uses of a MavlinkLink: read_param, and the answers a test gives."""

    reads: list[ParamRead] = field(default_factory=list)
    closed: bool = False

    def read_param(self, name: str, now: float) -> ParamRead:
        pr = ParamRead(name, tries=1)
        self.reads.append(pr)
        return pr

    def answer(self, values: dict[str, float]) -> None:
        for pr in self.reads:
            if pr.name in values:
                pr.value, pr.param_type = values[pr.name], REAL32
            else:
                pr.timed_out, pr.tries = True, COMMAND_RETRIES + 1

    def close(self) -> None:
        self.closed = True


class _Events:
    def __init__(self):
        self.lines: list[dict] = []

    def emit(self, event: str, **fields) -> None:
        self.lines.append({"event": event, **fields})


def _agent(dialect: str):
    sc = _scenario(dialect, law="limit_aware", speed_caps_from="autopilot", response_time_s=1.0)
    events = _Events()
    agent = Agent(sc, 0, AgentOptions("udpin:127.0.0.1:0"), log=EventLog(0, events=events), inbox=Inbox(),
                  zenoh_config=object())
    agent.link, agent._dialect = _FakeLink(), dialect
    agent._start_caps(0.0)
    assert agent.state == AgentState.CAPS
    return agent, events


def test_the_agent_builds_its_limits_from_the_vehicles_parameters(monkeypatch):
    agent, events = _agent("ardupilot")
    assert [r.name for r in agent.link.reads] == ["WPNAV_SPEED", "WPNAV_SPEED_UP", "WPNAV_SPEED_DN"]
    before = agent.ctrl
    agent._caps_step(0.1)  # nothing answered yet: still waiting
    assert agent.state == AgentState.CAPS and agent.ctrl is before
    started = []
    monkeypatch.setattr(agent, "_setup_done", started.append)
    agent.link.answer({"WPNAV_SPEED": 400.0, "WPNAV_SPEED_UP": 200.0, "WPNAV_SPEED_DN": 120.0})
    agent._caps_step(0.2)
    lim = agent.ctrl.limits
    assert (lim.horizontal_mps, lim.up_mps, lim.down_mps) == pytest.approx((4.0, 2.0, 1.2))
    assert lim.response_time_s == 1.0 and agent.ctrl.law_gains == before.law_gains  # only the caps changed
    ev = [e for e in events.lines if e["event"] == "speed_caps"]
    assert ev == [{"event": "speed_caps", "agent": 0, "t": 0.0, "source": "autopilot", "dialect": "ardupilot",
                   "horizontal_mps": pytest.approx(4.0), "up_mps": pytest.approx(2.0), "down_mps": pytest.approx(1.2),
                   "params": {"WPNAV_SPEED": 400.0, "WPNAV_SPEED_UP": 200.0, "WPNAV_SPEED_DN": 120.0},
                   "to_mps": 0.01}]
    assert started == [0.2]
    assert agent._caps_fields() == {"speed_cap_horizontal_mps": pytest.approx(4.0), "speed_cap_up_mps": pytest.approx(2.0),
                                    "speed_cap_down_mps": pytest.approx(1.2), "speed_caps_source": "autopilot"}


@pytest.mark.parametrize("answers, needle", [
    ({"MPC_Z_VEL_MAX_UP": 3.0, "MPC_Z_VEL_MAX_DN": 1.5},
     "speed caps from the autopilot: the autopilot has no parameter MPC_XY_VEL_MAX (no PARAM_VALUE to "
     "PARAM_REQUEST_READ) after 4 requests"),
    ({"MPC_XY_VEL_MAX": 0.0, "MPC_Z_VEL_MAX_UP": 3.0, "MPC_Z_VEL_MAX_DN": 1.5}, "MPC_XY_VEL_MAX = 0 is not a speed cap"),
])
def test_the_agent_refuses_to_fly_without_the_caps(answers, needle):
    agent, events = _agent("px4")
    agent.link.answer(answers)
    agent._caps_step(0.5)
    assert agent.done and agent.exit_code == 2
    assert agent.error.startswith("vehicle sysid 1: ") and needle in agent.error and "\n" not in agent.error
    assert agent.link.closed
    assert not [e for e in events.lines if e["event"] == "speed_caps"]
    assert events.lines[-1]["event"] == "exit" and events.lines[-1]["code"] == 2


# ----------------------------------------------------------------------------- against the real plant

_RUN = """
[scenario]
name = "caps-{dialect}"
duration_s = {duration}
seed = 1
[payload]
mass_kg = 3.0
inertia_kgm2 = [50.0, 50.0, 100.0]     # the paper's: the attitude terms ask far more than 4 m/s at once
position_ned_m = [0.0, 0.0, -10.0]
[formation]
n = 3
[control]
law = "limit_aware"
speed_caps_from = "autopilot"
[plant]
vehicle_response = "autopilot"
[plant.autopilot_params]
{param} = {value}
[network]
dialect = "{dialect}"
"""


@integration
@pytest.mark.parametrize("dialect, param, value, cap", [("px4", "MPC_XY_VEL_MAX", 4.0, 4.0),
                                                        ("ardupilot", "WPNAV_SPEED", 400.0, 4.0)])
def test_agents_keep_to_the_caps_their_vehicles_report(tmp_path, dialect, param, value, cap):
    src = tmp_path / "src" / f"caps-{dialect}.toml"
    src.parent.mkdir()
    src.write_text(_RUN.format(dialect=dialect, duration=4.0, param=param, value=value))
    sc = isolated_scenario(src, tmp_path)
    out = tmp_path / "out"
    proc = subprocess.run(CLI + ["run", str(sc), "--out", str(out), "--quiet", "--no-plots"], capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    events = [json.loads(x) for f in sorted(out.glob("**/*.jsonl")) for x in f.read_text().splitlines()]
    caps = [e for e in events if e["event"] == "speed_caps"]
    assert sorted(e["agent"] for e in caps) == [0, 1, 2], caps
    for e in caps:
        assert e["source"] == "autopilot" and e["dialect"] == dialect, e
        assert e["horizontal_mps"] == pytest.approx(cap) and e["params"][param] == value, e
    s = json.loads((out / "summary.json").read_text())
    lim = s["limits"]
    assert lim["caps"]["horizontal_mps"] == pytest.approx(cap) and lim["caps"]["source"].startswith("autopilot"), lim["caps"]
    top = 0.0
    for i, row in lim["per_am"].items():
        assert row["caps"]["horizontal_mps"] == pytest.approx(cap), (i, row)
        top = max(top, row["setpoint_max_mps"]["horizontal"])
        assert row["setpoint_max_mps"]["horizontal"] <= cap, (i, row["setpoint_max_mps"])
    assert top >= 0.99 * cap, f"the cap must bind in this scenario: largest horizontal setpoint {top} m/s"
    assert "autopilot parameters" in (out / "report.md").read_text()
    dev = s["deviation_from_reference"]  # the in-process reference gives its agents the plant's caps too
    assert dev["max_abs_dq"] <= 1e-3 and dev["max_abs_dr_m"] <= 1e-2, dev


@integration
def test_a_vehicle_without_a_usable_cap_stops_the_run_with_one_line(tmp_path):
    src = tmp_path / "src" / "caps-px4.toml"
    src.parent.mkdir()
    src.write_text(_RUN.format(dialect="px4", duration=2.0, param="MPC_XY_VEL_MAX", value=0.0))
    sc = isolated_scenario(src, tmp_path)
    proc = subprocess.run(CLI + ["run", str(sc), "--out", str(tmp_path / "out"), "--quiet", "--no-reference", "--no-plots"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    lines = proc.stderr.strip().splitlines()
    assert lines[0].startswith("loadshare: error: run failed:"), proc.stderr
    # each agent's own one line names the parameter (the run then quotes the last log lines)
    agents = [line for line in lines if "exited with code 2: vehicle sysid" in line]
    assert agents and all("MPC_XY_VEL_MAX = 0 is not a speed cap" in line for line in agents), proc.stderr


def test_the_reference_reads_the_caps_the_plant_vehicles_hold():
    px4 = _scenario("px4", law="limit_aware", speed_caps_from="autopilot")
    assert plant_speed_caps(px4) == (12.0, 3.0, 1.5)  # PX4 1.16 defaults
    ac = parse_scenario({"scenario": {"name": "c"}, "formation": {"n": 3}, "network": {"dialect": "ardupilot"},
                         "control": {"law": "limit_aware", "speed_caps_from": "autopilot"},
                         "plant": {"autopilot_params": {"WPNAV_SPEED": 400.0}}})
    assert plant_speed_caps(ac) == pytest.approx((4.0, 2.5, 1.5))
