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
    binary = _binary(autopilot)
    scenario = SCENARIOS / "free-formation.toml"
    agents: list[subprocess.Popen] = []
    with SitlSwarm(autopilot, binary, N, tmp_path / "sitl") as sw:
        for i in range(N):
            log = open(tmp_path / f"agent{i}.log", "w")
            agents.append(subprocess.Popen(
                [sys.executable, "-m", "loadshare.tools.cli", "agent", "--id", str(i), "--scenario", str(scenario),
                 "--realtime"], stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT))
        watcher = Watcher(autopilot, N, sw.t0)
        formed_since = None
        formed_s = None
        worst: list[float] | None = None
        try:
            while time.monotonic() - sw.t0 < WITHIN_S and formed_s is None:
                watcher.poll(0.5)
                now = time.monotonic() - sw.t0
                d = watcher.pair_distances_m()
                airborne = all(t.airborne_s is not None and (t.relative_alt_m or 0) > 2.0
                               for t in watcher.tracks.values())
                ok = airborne and d is not None and all(abs(x - FORMATION_M) <= TOLERANCE_M for x in d)
                worst = d
                if ok and formed_since is None:
                    formed_since = now
                elif not ok:
                    formed_since = None
                if formed_since is not None and now - formed_since >= HOLD_FOR_S:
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
    }
    (tmp_path / "timeline.json").write_text(json.dumps(timeline, indent=2))
    print(json.dumps(timeline, indent=2))
    logs = "\n".join(f"--- agent{i}\n" + (tmp_path / f"agent{i}.log").read_text()[-2000:] for i in range(N))
    assert formed_s is not None, (
        f"expected all {N} airborne and every pair {FORMATION_M} ± {TOLERANCE_M} m for {HOLD_FOR_S} s within "
        f"{WITHIN_S} s; last pair distances {worst}, tracks {timeline['vehicles']}\n{logs}")
    assert codes == [0] * N, f"expected every agent to exit 0, got {codes}\n{logs}"
    holds = AUTOPILOTS[autopilot][1]
    end_modes = {s: t.custom_mode for s, t in watcher.tracks.items()}
    assert all(m in holds for m in end_modes.values()), f"expected every vehicle left in a hold mode {holds}, got {end_modes}"
