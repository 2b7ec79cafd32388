"""Agents take off from the ground and fly formation on the plant with its realistic boot.

The plant-side counterpart of ``tests/test_real_autopilots.py`` (issue "Real autopilots"):
``scenarios/free-formation.toml`` as users fly it on real SITL — no payload, vehicles on the
ground, agents in real time — with the plant imitating ArduCopter (including its measured
40 s boot, compressed by ``--speed``) and PX4. Every vehicle must go through the measured
lifecycle (STANDBY → mode → arming refused until ready → takeoff → airborne), reach the 4 m
triangle, leave it in the scenario's end state, and every process must exit 0.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from plant_helpers import SCENARIOS, isolated_scenario

from loadshare.bridge.events import read_events
from loadshare.bridge.frames import rotate
from loadshare.bridge.records import load_truth
from loadshare.tools.scenario_text import with_keys

pytestmark = pytest.mark.integration


@pytest.mark.parametrize("dialect, boot, speed", [("ardupilot", "measured", 4.0), ("px4", "short", 2.0)])
def test_agents_take_off_and_hold_the_triangle_from_the_ground(tmp_path, dialect, boot, speed):
    path = isolated_scenario(SCENARIOS / "free-formation.toml", tmp_path)
    path.write_text(with_keys(path.read_text(), "plant", {"boot": f'"{boot}"'}))
    out = tmp_path / "run"
    res = subprocess.run(
        [sys.executable, "-m", "loadshare.tools.cli", "run", str(path), "--realtime", "--speed", str(speed),
         "--dialect", dialect, "--duration", "30", "--no-reference", "--no-plots", "--quiet", "--startup-timeout", "120",
         "--out", str(out)], capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, f"expected loadshare run to exit 0, got {res.returncode}:\n{res.stderr[-3000:]}"
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["exit_codes"].values()) == {0}, summary["exit_codes"]
    tr = load_truth(out / "truth.csv")
    world = rotate(tr.q[-1], tr.r[-1])  # [m, world NWU, from the frame origin]
    pairs = [float(np.linalg.norm((world[a] - world[b])[:2])) for a, b in ((0, 1), (1, 2), (0, 2))]
    assert all(abs(d - 4.0) < 0.05 for d in pairs), f"expected the 4 m triangle at the end, got pair distances {pairs}"
    assert world[:, 2] == pytest.approx(np.full(3, world[0, 2]), abs=0.2), f"expected one height, got {world[:, 2]}"
    events = [e for f in sorted(out.glob("agents*.events.jsonl")) for e in read_events(f)]
    for i in range(3):
        phases = [e["phase"] for e in events if e["event"] == "phase" and e["agent"] == i]
        takeoff = "takeoff" if dialect == "ardupilot" else "climb"
        assert takeoff in phases and "active" in phases and phases[-1] == "done", (i, phases)
        assert phases.index(takeoff) < phases.index("active")
    if boot == "measured":  # ArduCopter refuses to arm until its EKF uses GPS (≈ 39 s after boot)
        refusals = [e for e in events if e["event"] == "arm_refused"]
        assert refusals and all(e["reasons"] for e in refusals), refusals[:3]
    modes = [e for e in read_events(out / "plant.events.jsonl") if e["event"] == "mode"]
    end_mode = {e["vehicle"]: e["mode"] for e in modes}
    assert set(end_mode.values()) == {"LOITER" if dialect == "ardupilot" else "AUTO.LOITER"}, end_mode
