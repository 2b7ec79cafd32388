"""``loadshare run`` faults that need a whole swarm: an agent killed and restarted, and 10 % Zenoh
loss with 20 ms latency (real processes, UDP, Zenoh; lockstep)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
from plant_helpers import SCENARIOS, isolated_scenario

pytestmark = pytest.mark.integration
CLI = [sys.executable, "-m", "loadshare.tools.cli"]


def _run(scenario: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(CLI + ["run", str(scenario), "--out", str(out), "--quiet", *extra],
                          capture_output=True, text=True, timeout=300)


def _summary(log: Path) -> dict[str, str]:
    lines = [x for x in log.read_text().splitlines() if "event=summary " in x]
    return dict(re.findall(r"(\w+)=(\S+)", lines[-1]))


def test_killed_agent_restarts_rejoins_and_the_swarm_reconverges(tmp_path):
    sc = isolated_scenario(SCENARIOS / "paper-nominal.toml", tmp_path)
    out = tmp_path / "out"
    proc = _run(sc, out, "--n", "3", "--duration", "30", "--fault", "kill_agent=1", "--fault", "kill_at_s=1.0",
                "--fault", "restart_at_s=2.0")
    assert proc.returncode == 0, proc.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    f = s["faults"]
    assert f["agent"] == 1 and 1.0 <= f["killed_at_s"] < f["restarted_at_s"] <= f["rejoined_at_s"] < 30, f
    assert f["recovery_s"] is not None and f["rejoined_at_s"] + f["recovery_s"] < 30, f
    assert s["exit_codes"] == {"plant": 0, "agent0": 0, "agent2": 0, "agent1-restart": 0}
    plant = (out / "plant.log").read_text()
    assert "event=watchdog vehicle=1" in plant and "event=rejoin vehicle=1" in plant
    # the new process found its vehicle, re-entered offboard and flew the rest of the run
    r = _summary(out / "agent1-restart.log")
    assert "offboard,active" in r["phases"] and int(r["samples"]) > 100, r
    # its bus seq continued above its predecessor's: the neighbours accepted its messages
    for i in (0, 2):
        n = _summary(out / f"agent{i}.log")
        assert "bus_dropped_out_of_order" not in n, n
    assert s["converged"] is True and s["formation_error_final_m"] < 0.01


def test_ten_percent_zenoh_loss_with_20ms_latency_still_converges(tmp_path):
    sc = isolated_scenario(SCENARIOS / "paper-nominal.toml", tmp_path)
    out = tmp_path / "out"
    proc = _run(sc, out, "--duration", "8", "--fault", "zenoh_loss_pct=10", "--fault", "zenoh_latency_s=0.02")
    assert proc.returncode == 0, proc.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    dropped = sum(int(_summary(out / f"agent{i}.log").get("bus_fault_dropped", 0)) for i in range(8))
    received = sum(int(_summary(out / f"agent{i}.log")["bus_received"]) for i in range(8))
    assert 0.07 < dropped / (dropped + received) < 0.13, (dropped, received)
    assert s["converged"] is True, s
    assert s["formation_error_final_m"] < 0.02 and s["centroid_to_com_final_m"] < 1e-3, s
    # the faults did change the run (the edges saw old and missing data)
    assert s["deviation_from_reference"]["max_abs_dr_m"] > 1e-3
