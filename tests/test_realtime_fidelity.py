"""A real-time paper run is as faithful as lockstep (issue 19): real processes, UDP, Zenoh on loopback.

Item 1: the plant releases the payload only once every agent controls its vehicle (each agent
confirmed OFFBOARD from a HEARTBEAT before the gate; the plant's ``controlled`` notes precede
it), and the AMs move from the first control period after the release, as in lockstep.
Item 2: the run's metrics against the in-process reference within real time's bounds
(``loadshare.tools.metrics.fidelity``: the reference metrics, not wall time, so the tolerances
hold on a loaded 2-core machine), and report.md says so. Item 3: the deadlines are split into
start-up and steady state next to the stall probe of the same run. Item 5: leader-follower with
one process per agent.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from loadshare.bridge.records import load_truth
from loadshare.tools.metrics import FIDELITY_KEYS
from loadshare.tools.pytest_plugin import isolated_scenario

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[1]
TS = 0.01  # control period of the paper scenarios [s]
SPEED = 0.5
"""Real-time factor of the runs: 20 ms of wall time per control period, so the agents keep their
deadlines on a 2-core machine that other work loads (at speed 1 and a load average of 10-15 from
other work, half the answers missed their period and report.md flagged max |ω_y| 17 % off the
reference). What is asserted is the plant's faithfulness in its real-time mode; what the machine
can hold at speed 1 is what the deadlines and the stall probe of every run report."""


def _events(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


@pytest.mark.parametrize("scenario,extra", [
    ("paper-nominal", []),
    ("paper-leader-follower", ["--agent-hosts", "8"]),  # one process per agent, as real autopilots
])
def test_realtime_paper_run_is_released_controlled_and_matches_the_reference(tmp_path, scenario, extra):
    sc = isolated_scenario(ROOT / "scenarios" / f"{scenario}.toml", tmp_path)
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "loadshare.tools.cli", "run", str(sc), "--realtime", "--speed", str(SPEED),
                           "--duration", "8", "--quiet", "--no-plots", "--out", str(out), *extra], capture_output=True, text=True,
                           timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())

    # 1. released only when every agent controls: each agent confirmed its mode before the gate,
    # the plant saw every vehicle controlled before it, and the AMs move from the first period on
    plant = _events(out / "plant.events.jsonl")
    gate = next(e for e in plant if e["event"] == "gate_open")
    controlled = {e["vehicle"]: e for e in plant if e["event"] == "controlled"}
    assert sorted(controlled) == list(range(8))
    assert all(e["wall_unix_s"] <= gate["wall_unix_s"] for e in controlled.values())
    agents = [e for k in range(s["agent_hosts"]) for e in _events(out / f"agents{k}.events.jsonl")]
    confirmed: dict[int, float] = {}  # each agent's first confirmation (later ones: leaving at the end)
    for e in agents:
        if e["event"] == "mode_confirmed" and e["mode"] in ("offboard", "guided"):
            confirmed.setdefault(e["agent"], e["wall_unix_s"])
    assert sorted(confirmed) == list(range(8)) and max(confirmed.values()) <= gate["wall_unix_s"]
    tr = load_truth(out / "truth.csv")
    speed = np.linalg.norm(tr.v, axis=2).max(axis=1)
    assert tr.t[0] == 0.0 and speed[0] == 0.0  # the scenario's state at the release
    assert tr.t[int(np.argmax(speed > 0))] <= TS + 1e-9  # the first AM motion: one period after the release
    assert np.all(speed[1:int(round(1.0 / TS))] > 0)  # and no standstill meanwhile (the agents control)

    # 2. the reference's figures within real time's bounds
    fid = s["realtime_fidelity"]
    assert fid["within_bounds"], fid["problems"]
    assert set(FIDELITY_KEYS) <= set(fid["checks"]) and s["deviation_from_reference"]["max_abs_dq"] <= 0.02
    report = (out / "report.md").read_text()
    assert "matches the in-process reference" in report and "Warning" not in report

    # 3. deadlines split per window and vehicle, next to the machine's stalls of the same run
    dl = s["deadlines"]
    for w in ("startup", "steady"):
        assert len(dl[w]["missed_per_vehicle"]) == 8 and len(dl[w]["deadlines_per_vehicle"]) == 8
        assert sum(dl[w]["missed_per_vehicle"]) == dl[w]["missed"] <= dl[w]["deadlines"]
    assert dl["steady"]["deadlines"] >= 8 * 0.5 * 8 / TS  # the steady state spans (most of) the run
    probe = s["stall_probe"]
    assert probe["steady"]["count"] > 0.5 * 8 / TS and probe["startup"]["count"] > 0
    assert "## Deadlines and machine stalls" in report and "| start-up |" in report and "| steady state |" in report
