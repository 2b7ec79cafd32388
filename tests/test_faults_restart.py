"""``loadshare run`` faults that need a whole swarm: an agent killed and restarted, and 10 % Zenoh
loss with 20 ms latency (real processes, UDP, Zenoh; lockstep)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from plant_helpers import SCENARIOS, isolated_scenario

from loadshare.bridge.events import read_events

pytestmark = pytest.mark.integration
CLI = [sys.executable, "-m", "loadshare.tools.cli"]


def _run(scenario: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(CLI + ["run", str(scenario), "--out", str(out), "--quiet", "--no-plots", *extra],
                          capture_output=True, text=True, timeout=300)


DURATION_S = 60.0
"""Simulated duration [s] of the kill/restart run: the restarted process starts on the wall clock while the
sim runs on without it (the plant stopped waiting for the silent vehicle), several simulated seconds per
wall second on an idle machine."""


def test_killed_agent_restarts_rejoins_and_the_swarm_reconverges(tmp_path):
    sc = isolated_scenario(SCENARIOS / "paper-nominal.toml", tmp_path)
    out = tmp_path / "out"
    # the director acts on the sim time it reads from truth.csv (flushed every 0.1 s of wall time: up to
    # ~1 s of sim time late in a fast lockstep run); the restart must come after the sim stood still at the
    # kill and the watchdog gave the vehicle up, whatever the machine's speed: restart at 5 s (the sim
    # cannot pass the killed agent's last answer before the watchdog), and time to rejoin after it
    proc = _run(sc, out, "--n", "3", "--duration", str(DURATION_S), "--fault", "kill_agent=1", "--fault", "kill_at_s=1.0",
                "--fault", "restart_at_s=5.0")
    assert proc.returncode == 0, proc.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    f = s["faults"]
    assert f["agent"] == 1 and 1.0 <= f["killed_at_s"] < f["restarted_at_s"] <= f["rejoined_at_s"] < DURATION_S, f
    assert f["recovery_s"] is not None and f["rejoined_at_s"] + f["recovery_s"] < DURATION_S, f
    # agent 1 ran alone in its process (killed, restarted); 0 and 2 shared theirs and flew on
    alone = s["agent_host_ids"].index([1])
    assert s["exit_codes"]["plant"] == 0 and s["exit_codes"][f"agents{alone}-restart"] == 0, s["exit_codes"]
    assert set(s["exit_codes"].values()) == {0} and f"agents{alone}" not in s["exit_codes"], s["exit_codes"]
    plant = read_events(out / "plant.events.jsonl")
    assert any(e["event"] == "watchdog" and e["vehicle"] == 1 for e in plant)
    assert any(e["event"] == "rejoin" and e["vehicle"] == 1 for e in plant)
    # the new process found its vehicle, re-entered offboard and flew the rest of the run
    r = s["agents"]["1"]
    assert "offboard,active" in r["phases"] and int(r["samples"]) > 100, r
    # its bus seq continued above its predecessor's: the neighbours accepted its messages
    for i in ("0", "2"):
        assert "bus_dropped_out_of_order" not in s["agents"][i], s["agents"][i]
    assert s["converged"] is True and s["formation_error_final_m"] < 0.01


def test_ten_percent_zenoh_loss_with_20ms_latency_still_converges(tmp_path):
    sc = isolated_scenario(SCENARIOS / "paper-nominal.toml", tmp_path)
    out = tmp_path / "out"
    proc = _run(sc, out, "--duration", "8", "--fault", "zenoh_loss_pct=10", "--fault", "zenoh_latency_s=0.02")
    assert proc.returncode == 0, proc.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    agents = [s["agents"][str(i)] for i in range(8)]
    dropped = sum(int(a.get("bus_fault_dropped", 0)) for a in agents)
    received = sum(int(a["bus_received"]) for a in agents)
    assert 0.07 < dropped / (dropped + received) < 0.13, (dropped, received)
    assert s["converged"] is True, s
    assert s["formation_error_final_m"] < 0.02 and s["centroid_to_com_final_m"] < 1e-3, s
    # the faults did change the run (the edges saw old and missing data)
    assert s["deviation_from_reference"]["max_abs_dr_m"] > 1e-3
