"""Opt-in: the agents take off and fly formation on N real autopilot SITL instances.

Runs only when an environment variable names a real SITL binary (``make test-real``):

* ``LOADSHARE_ARDUCOPTER`` — ``<ardupilot>/build/sitl/bin/arducopter``;
* ``LOADSHARE_PX4`` — the PX4 build folder ``<px4>/build/px4_sitl_default`` (SIH simulator).

Acceptance of issue "Real autopilots": three instances and three agents started at the same
moment (``--realtime``, ``scenarios/free-formation.toml``, nothing else on the agent command
line); within 4 minutes all three are airborne and every pair is 4 ± 0.5 m apart for 10 s,
measured independently from the autopilots' own GLOBAL_POSITION_INT (not through the agents);
every agent exits 0 and leaves its vehicle in the scenario's end state (hold). The timeline
seen (boot → armed → airborne → formed) is written to ``<tmp>/timeline.json`` and printed.

The same flight with the limit-aware law (``control.law = "limit_aware"``, the stack's default speed
caps as the law's caps): the same acceptance, and every setpoint the agents sent (their ``summary``
event's largest horizontal speed, climb and descent rate) within those caps. And once more with the caps
read from the autopilots (``control.speed_caps_from = "autopilot"``): every agent's ``speed_caps`` event
says the stack's default parameters, converted to m/s, and its setpoints stay within them.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from plant_helpers import SCENARIOS
from real_sitl import SitlSwarm, Watcher

from loadshare.bridge.autopilots import CopterMode, Px4Mode
from loadshare.bridge.events import read_events
from loadshare.plant.motion import ArduCopterParams, Px4Params
from loadshare.tools.scenario_text import with_keys

pytestmark = [pytest.mark.integration, pytest.mark.real_autopilot]

N = 3
FORMATION_M = 4.0
TOLERANCE_M = 0.5
HOLD_FOR_S = 10.0
WITHIN_S = 240.0

AUTOPILOTS = {
    "arducopter": ("LOADSHARE_ARDUCOPTER", {CopterMode.LOITER, CopterMode.BRAKE, CopterMode.POSHOLD}),
    "px4": ("LOADSHARE_PX4", {Px4Mode.HOLD}),
}


#: the stacks' default speed caps [m/s] (horizontal, up, down): PX4 MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP / _DN
#: (plant/motion.py Px4Params); ArduCopter WPNAV_SPEED (1000 cm/s default, bounds waypoint navigation),
#: WPNAV_SPEED_UP / _DN (ArduCopterParams, cm/s)
STACK_CAPS = {
    "px4": (Px4Params.MPC_XY_VEL_MAX, Px4Params.MPC_Z_VEL_MAX_UP, Px4Params.MPC_Z_VEL_MAX_DN),
    "arducopter": (ArduCopterParams.WPNAV_SPEED * 0.01, ArduCopterParams.WPNAV_SPEED_UP * 0.01,
                   ArduCopterParams.WPNAV_SPEED_DN * 0.01),
}


def _binary(autopilot: str) -> Path:
    var = AUTOPILOTS[autopilot][0]
    path = os.environ.get(var)
    if not path:
        pytest.skip(f"{var} is not set: no real {autopilot} SITL binary to test against (see docs/real-autopilots.md)")
    if not Path(path).exists():
        pytest.fail(f"{var}={path} does not exist")
    return Path(path)


@pytest.mark.parametrize("autopilot", sorted(AUTOPILOTS))
def test_agents_fly_formation_on_real_sitl(autopilot, tmp_path):
    _fly_formation(autopilot, SCENARIOS / "free-formation.toml", tmp_path)


@pytest.mark.parametrize("autopilot", sorted(AUTOPILOTS))
def test_limit_aware_agents_fly_formation_within_the_caps_on_real_sitl(autopilot, tmp_path):
    h, up, down = STACK_CAPS[autopilot]
    scenario = tmp_path / "free-formation-limit-aware.toml"
    scenario.write_text(with_keys((SCENARIOS / "free-formation.toml").read_text(), "control", {
        "law": '"limit_aware"', "speed_cap_horizontal_mps": repr(h), "speed_cap_up_mps": repr(up),
        "speed_cap_down_mps": repr(down)}))
    summaries = _fly_formation(autopilot, scenario, tmp_path)
    print(json.dumps({"caps_mps": [h, up, down], "setpoint_max_mps": {
        i: [ev["setpoint_max_horizontal_mps"], ev["setpoint_max_up_mps"], ev["setpoint_max_down_mps"]]
        for i, ev in summaries.items()}}))
    for i, ev in summaries.items():
        got = (ev["setpoint_max_horizontal_mps"], ev["setpoint_max_up_mps"], ev["setpoint_max_down_mps"])
        assert ev["setpoints"] > 0, f"agent {i} sent no setpoint"
        assert all(g <= c for g, c in zip(got, (h, up, down), strict=True)), (
            f"agent {i}: expected every setpoint within the caps (horizontal, up, down) {(h, up, down)} m/s, "
            f"got largest {got}")


@pytest.mark.parametrize("autopilot", sorted(AUTOPILOTS))
def test_limit_aware_agents_read_the_caps_from_real_sitl(autopilot, tmp_path):
    caps = STACK_CAPS[autopilot]
    scenario = tmp_path / "free-formation-caps-from-autopilot.toml"
    scenario.write_text(with_keys((SCENARIOS / "free-formation.toml").read_text(), "control", {
        "law": '"limit_aware"', "speed_caps_from": '"autopilot"'}))
    summaries = _fly_formation(autopilot, scenario, tmp_path)
    read = {i: [e for e in read_events(tmp_path / f"agent{i}.events") if e.get("event") == "speed_caps"] for i in range(N)}
    print(json.dumps({"speed_caps": read, "setpoint_max_mps": {
        i: [ev["setpoint_max_horizontal_mps"], ev["setpoint_max_up_mps"], ev["setpoint_max_down_mps"]]
        for i, ev in summaries.items()}}))
    for i, ev in summaries.items():
        assert len(read[i]) == 1 and read[i][0]["source"] == "autopilot", f"agent {i}: expected one speed_caps event " \
            f"from the autopilot, got {read[i]}"
        got = (read[i][0]["horizontal_mps"], read[i][0]["up_mps"], read[i][0]["down_mps"])
        assert got == pytest.approx(caps), f"agent {i}: expected the stack's default caps {caps} m/s, read {got}"
        sent = (ev["setpoint_max_horizontal_mps"], ev["setpoint_max_up_mps"], ev["setpoint_max_down_mps"])
        assert ev["setpoints"] > 0, f"agent {i} sent no setpoint"
        assert all(s <= c for s, c in zip(sent, got, strict=True)), (
            f"agent {i}: expected every setpoint within the caps read {got} m/s, got largest {sent}")


def _fly_formation(autopilot: str, scenario: Path, tmp_path: Path) -> dict[int, dict]:
    """N agents on N real SITL instances fly ``scenario``; asserts the acceptance above and returns each
    agent's ``summary`` event."""
    binary = _binary(autopilot)
    agents: list[subprocess.Popen] = []
    with SitlSwarm(autopilot, binary, N, tmp_path / "sitl") as sw:
        for i in range(N):
            log = open(tmp_path / f"agent{i}.log", "w")
            agents.append(subprocess.Popen(
                [sys.executable, "-m", "loadshare.tools.cli", "agent", "--id", str(i), "--scenario", str(scenario),
                 "--realtime", "--events", str(tmp_path / f"agent{i}.events")], stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT))
        watcher = Watcher(autopilot, N, sw.t0)
        formed_since = None
        formed_s = None
        worst: list[float] | None = None
        trace: list[list] = []  # [t, estimates' pairs, truth's pairs, estimate errors, agents running] per poll: timeline.json
        try:
            # past the formation, the watch goes on while an agent flies (the trace of the whole flight; the
            # agents are waited for below anyway)
            while time.monotonic() - sw.t0 < WITHIN_S and (formed_s is None or any(a.poll() is None for a in agents)):
                watcher.poll(0.5)
                now = time.monotonic() - sw.t0
                d = watcher.pair_distances_m()
                airborne = all(t.airborne_s is not None and (t.relative_alt_m or 0) > 2.0
                               for t in watcher.tracks.values())
                ok = airborne and d is not None and all(abs(x - FORMATION_M) <= TOLERANCE_M for x in d)
                worst = d
                if d is not None:
                    truth, err = watcher.pair_distances_m(truth=True), watcher.estimate_errors_m()
                    trace.append([round(now, 2), [round(x, 3) for x in d], truth and [round(x, 3) for x in truth],
                                  err and [round(x, 3) for x in err], sum(a.poll() is None for a in agents)])
                if ok and formed_since is None:
                    formed_since = now
                elif not ok:
                    formed_since = None
                if formed_s is None and formed_since is not None and now - formed_since >= HOLD_FOR_S:
                    formed_s = formed_since
            codes = []
            for a in agents:
                try:
                    codes.append(a.wait(timeout=150))
                except subprocess.TimeoutExpired:
                    a.terminate()
                    codes.append(a.wait(10))
            watcher.poll(2.0)
        finally:
            for a in agents:
                if a.poll() is None:
                    a.kill()
                    a.wait()
            watcher.close()
    timeline = {
        "autopilot": autopilot,
        "formed_s": formed_s,
        "vehicles": {s: {"first_heartbeat_s": t.first_heartbeat_s, "armed_s": t.armed_s, "airborne_s": t.airborne_s,
                         "final_mode": t.custom_mode, "armed_at_end": t.armed}
                     for s, t in watcher.tracks.items()},
        "last_pair_distances_m": worst,
        "agent_exit_codes": codes,
        "pair_distance_trace": trace,
    }
    (tmp_path / "timeline.json").write_text(json.dumps(timeline, indent=2))
    print(json.dumps({k: v for k, v in timeline.items() if k != "pair_distance_trace"}, indent=2))
    print(f"timeline with the pair distances every poll: {tmp_path / 'timeline.json'}")
    logs = "\n".join(f"--- agent{i}\n" + (tmp_path / f"agent{i}.log").read_text()[-2000:] for i in range(N))
    assert formed_s is not None, (
        f"expected all {N} airborne and every pair {FORMATION_M} ± {TOLERANCE_M} m for {HOLD_FOR_S} s within "
        f"{WITHIN_S} s; last pair distances {worst}, tracks {timeline['vehicles']}\n{logs}")
    assert codes == [0] * N, f"expected every agent to exit 0, got {codes}\n{logs}"
    holds = AUTOPILOTS[autopilot][1]
    end_modes = {s: t.custom_mode for s, t in watcher.tracks.items()}
    assert all(m in holds for m in end_modes.values()), f"expected every vehicle left in a hold mode {holds}, got {end_modes}"
    summaries = {}
    for i in range(N):
        found = [e for e in read_events(tmp_path / f"agent{i}.events") if e.get("event") == "summary"]
        assert found, f"agent {i} wrote no summary event\n{logs}"
        summaries[i] = found[-1]
    return summaries
