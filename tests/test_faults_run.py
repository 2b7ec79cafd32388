"""Fault injection through ``loadshare run`` (real plant, agents, UDP and Zenoh; lockstep):
a setpoint stream that stops, and link loss/latency/jitter/cut together with a Zenoh partition."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from plant_helpers import SCENARIOS, isolated_scenario

from loadshare.bridge.events import read_events
from loadshare.bridge.mav import mavutil
from loadshare.bridge.records import load_truth

pytestmark = pytest.mark.integration
CLI = [sys.executable, "-m", "loadshare.tools.cli"]


def _run(scenario: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(CLI + ["run", str(scenario), "--out", str(out), "--quiet", "--no-plots", *extra],
                          capture_output=True, text=True, timeout=300)


def _events(path: Path, name: str) -> list[dict]:
    return [e for e in read_events(path) if e["event"] == name]


def _texts_sent(tlog: Path, sysid: int) -> list[str]:
    """STATUSTEXTs vehicle ``sysid`` sent on its link (from its tlog)."""
    log = mavutil.mavlink_connection(str(tlog))
    out = []
    while (m := log.recv_match(type="STATUSTEXT")) is not None:
        if m.get_srcSystem() == sysid:
            out.append(m.text)
    return out


@pytest.mark.parametrize("dialect,timeout_s", [("px4", 1.0), ("ardupilot", 3.0)])
def test_stopped_setpoints_hold_within_the_dialect_timeout_others_fly_on(tmp_path, dialect, timeout_s):
    sc = isolated_scenario(SCENARIOS / "paper-nominal.toml", tmp_path)
    out = tmp_path / "out"
    stop_at, duration = 2.0, 6.0
    proc = _run(sc, out, "--n", "3", "--duration", str(duration), "--dialect", dialect,
                "--fault", "stop_setpoints_agent=1", "--fault", f"stop_setpoints_at_s={stop_at}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    plant = out / "plant.events.jsonl"
    # the plant's watchdog stops waiting for the silent vehicle (event + STATUSTEXT) ...
    wd = _events(plant, "watchdog")
    assert [e["vehicle"] for e in wd] == [1] and wd[0]["t"] == pytest.approx(stop_at)
    # ... and the dialect's setpoint-loss failsafe runs in sim time within its timeout
    fs = [e for e in _events(plant, "failsafe") if e["vehicle"] == 1]
    assert len(fs) == 1
    t_fs = fs[0]["t"]
    assert stop_at < t_fs <= stop_at + timeout_s + 0.01 + 1e-6
    assert fs[0]["action"] == ("offboard_lost_to_hold" if dialect == "px4" else "guided_timeout_stop")
    texts = _texts_sent(out / "vehicle1.tlog", 2)
    assert any("stopped answering setpoints" in t for t in texts), texts
    if dialect == "px4":
        assert any("Failsafe: offboard lost" in t for t in texts), texts
    agents = json.loads((out / "summary.json").read_text())["agents"]
    assert int(agents["1"]["setpoints_withheld"]) > 0
    # the others keep flying every step to the end
    steps = int(duration * 100)
    for i in ("0", "2"):
        a = agents[i]
        assert a["stop"] == "end_of_scenario" and int(a["setpoints"]) >= steps, a
    assert len(load_truth(out / "truth.csv").t) == steps + 1


def test_link_loss_latency_jitter_cut_and_zenoh_partition_reconverge(tmp_path):
    sc = isolated_scenario(SCENARIOS / "paper-nominal.toml", tmp_path)
    out = tmp_path / "out"
    faults = ["link_vehicles=[1]", "link_loss_pct=20", "link_latency_s=0.03", "link_jitter_s=0.02",
              "link_cut_s=[1.0, 1.4]",  # shorter than COM_OF_LOSS_T: the AM holds its last setpoint
              "zenoh_edges=[[1, 2]]", "zenoh_partition_s=[2.0, 3.5]"]  # longer than staleness_s = 0.5
    # one process per agent: agents{i}.log is agent i's log (read below for the bus messages)
    proc = _run(sc, out, "--n", "3", "--duration", "10", "--agent-hosts", "3", *[x for f in faults for x in ("--fault", f)])
    assert proc.returncode == 0, proc.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["agent_host_ids"] == [[0], [1], [2]]
    c = s["vehicles"]["1"]
    assert int(c["fault_setpoint_dropped"]) > 100 and int(c["fault_cut_rx"]) > 0, c
    assert "fault_setpoint_dropped" not in s["vehicles"]["0"]
    plant = out / "plant.events.jsonl"
    assert [(e["vehicle"], e["t"]) for e in _events(plant, "fault_cut")] == [(1, pytest.approx(1.0))]
    assert [(e["vehicle"], e["t"]) for e in _events(plant, "fault_cut_end")] == [(1, pytest.approx(1.4))]
    assert _events(plant, "watchdog") == [] and _events(plant, "failsafe") == []
    # partition: both ends drop the edge when it goes stale and take it back when it heals
    for i, j in ((1, 2), (2, 1)):
        ev = [e for e in read_events(out / f"agents{i}.events.jsonl") if e.get("agent") == i]
        gone = [k for k, e in enumerate(ev)  # in flight (with its stamp), not the start-up wait
                if e["event"] == "neighbours_missing" and "stamp_ms" in e and j in e["missing"]]
        back = [k for k, e in enumerate(ev) if e["event"] == "neighbours_back"]
        assert gone and back and back[-1] > gone[0], (i, [e["event"] for e in ev])
        bus = s["agents"][str(i)]
        assert int(bus["bus_fault_partitioned"]) == 150, bus  # stamps 2.00 .. 3.49 s
    assert s["converged"] is True, s
    assert s["formation_error_final_m"] < 0.01 and s["centroid_to_com_final_m"] < 1e-3
