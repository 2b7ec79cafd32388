"""Fault injection through ``loadshare run`` (real plant, agents, UDP and Zenoh; lockstep):
a setpoint stream that stops, and link loss/latency/jitter/cut together with a Zenoh partition."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
from plant_helpers import SCENARIOS, isolated_scenario

from loadshare.bridge.records import load_truth

pytestmark = pytest.mark.integration
CLI = [sys.executable, "-m", "loadshare.tools.cli"]


def _run(scenario: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(CLI + ["run", str(scenario), "--out", str(out), "--quiet", *extra],
                          capture_output=True, text=True, timeout=300)


def _events(log: Path, name: str) -> list[dict[str, str]]:
    return [dict(re.findall(r"(\w+)=(\"[^\"]*\"|\S+)", x)) for x in log.read_text().splitlines() if f"event={name} " in x]


def _summary(log: Path) -> dict[str, str]:
    return _events(log, "summary")[-1]


@pytest.mark.parametrize("dialect,timeout_s", [("px4", 1.0), ("ardupilot", 3.0)])
def test_stopped_setpoints_hold_within_the_dialect_timeout_others_fly_on(tmp_path, dialect, timeout_s):
    sc = isolated_scenario(SCENARIOS / "paper-nominal.toml", tmp_path)
    out = tmp_path / "out"
    stop_at, duration = 2.0, 6.0
    proc = _run(sc, out, "--n", "3", "--duration", str(duration), "--dialect", dialect,
                "--fault", "stop_setpoints_agent=1", "--fault", f"stop_setpoints_at_s={stop_at}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    plant = out / "plant.log"
    # the plant's watchdog stops waiting for the silent vehicle (log + STATUSTEXT) ...
    wd = _events(plant, "watchdog")
    assert [e["vehicle"] for e in wd] == ["1"] and float(wd[0]["t"]) == pytest.approx(stop_at)
    # ... and the dialect's setpoint-loss failsafe runs in sim time within its timeout
    fs = [e for e in _events(plant, "failsafe") if e["vehicle"] == "1"]
    assert len(fs) == 1
    t_fs = float(fs[0]["t"])
    assert stop_at < t_fs <= stop_at + timeout_s + 0.01 + 1e-6
    assert fs[0]["action"] == ("offboard_lost_to_hold" if dialect == "px4" else "guided_timeout_stop")
    texts = [e["text"] for e in _events(out / "agent1.log", "statustext")]
    assert any("stopped answering setpoints" in t for t in texts), texts
    if dialect == "px4":
        assert any("Failsafe: offboard lost" in t for t in texts), texts
    a1 = _summary(out / "agent1.log")
    assert int(a1["setpoints_withheld"]) > 0
    # the others keep flying every step to the end
    steps = int(duration * 100)
    for i in (0, 2):
        s = _summary(out / f"agent{i}.log")
        assert s["stop"] == "end_of_scenario" and int(s["setpoints"]) >= steps, s
    assert len(load_truth(out / "truth.csv").t) == steps + 1


def test_link_loss_latency_jitter_cut_and_zenoh_partition_reconverge(tmp_path):
    sc = isolated_scenario(SCENARIOS / "paper-nominal.toml", tmp_path)
    out = tmp_path / "out"
    faults = ["link_vehicles=[1]", "link_loss_pct=20", "link_latency_s=0.03", "link_jitter_s=0.02",
              "link_cut_s=[1.0, 1.4]",  # shorter than COM_OF_LOSS_T: the AM holds its last setpoint
              "zenoh_edges=[[1, 2]]", "zenoh_partition_s=[2.0, 3.5]"]  # longer than staleness_s = 0.5
    proc = _run(sc, out, "--n", "3", "--duration", "10", *[x for f in faults for x in ("--fault", f)])
    assert proc.returncode == 0, proc.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    c = s["vehicles"]["1"]
    assert int(c["fault_setpoint_dropped"]) > 100 and int(c["fault_cut_rx"]) > 0, c
    assert "fault_setpoint_dropped" not in s["vehicles"]["0"]
    plant = (out / "plant.log").read_text()
    assert "event=fault_cut vehicle=1 t=1.000" in plant and "event=fault_cut_end vehicle=1 t=1.400" in plant
    assert "event=watchdog" not in plant and "event=failsafe" not in plant
    # partition: both ends drop the edge when it goes stale and take it back when it heals
    for i, j in ((1, 2), (2, 1)):
        log = (out / f"agent{i}.log").read_text()
        assert f"neighbour {j} stale" in log and f"neighbour {j} fresh again" in log, i
        bus = _summary(out / f"agent{i}.log")
        assert int(bus["bus_fault_partitioned"]) == 150, bus  # stamps 2.00 .. 3.49 s
    assert s["converged"] is True, s
    assert s["formation_error_final_m"] < 0.01 and s["centroid_to_com_final_m"] < 1e-3
