"""Several agents in one process (``loadshare agent --ids …``) against the real plant, lockstep.

* A hosted swarm and a one-process-per-agent swarm fly the same lockstep trajectory to the last
  bit (the plant's truth.csv byte for byte): hosting changes where the agents run, not what
  they compute or see.
* Hosted agents share nothing but the loop: each has its own liveliness token on the bus, and
  with the bus edge 0–1 partitioned (``[faults]``, receiver side) the hosted agent 0 never
  learns agent 1's state although both live in one process — it has no other way to read it.

Real processes, real UDP sockets, pymavlink and Zenoh sessions on 127.0.0.1.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from plant_helpers import free_port_block, run_lockstep_swarm

from loadshare.bridge.neighbours import alive_key
from loadshare.bridge.records import load_truth
from loadshare.bridge.scenario import load_scenario
from loadshare.bridge.zenoh_config import session_config

pytestmark = pytest.mark.integration

CLI = [sys.executable, "-m", "loadshare.tools.cli"]
N = 3


def write_scenario(tmp: Path, name: str, *, payload: bool, extra: str = "") -> Path:
    """n = 3 on a private port block; with a tilted payload the attitude and rate laws act too."""
    base = free_port_block(3 * N + 3, lo=30000, hi=60000, tcp=True)
    roles = "nominal" if payload else "follower"
    text = f"""
[scenario]
name = "{name}"
duration_s = 1.0
seed = 3
[payload]
present = {"true" if payload else "false"}
initial_attitude = [0.98, 0.1, -0.15, 0.08]
[formation]
n = {N}
z_ref_m = 4.0
[control]
rate_hz = 50.0
[plant]
dt_s = 0.002
[roles]
default = "{roles}"
[network]
offboard_base_port = {base}
local_base_port = {base + N + 1}
zenoh_base_port = {base + 2 * N + 2}
gcs_port = 0
dialect = "px4"
{extra}
"""
    path = tmp / f"{name}.toml"
    path.write_text(text)
    return path


def run_swarm(scenario: Path, out: Path, hosts: list[list[int]], *, watch=None) -> list[list[dict]]:
    """Each agent process's events of a lockstep run (:func:`plant_helpers.run_lockstep_swarm`)."""
    return run_lockstep_swarm(scenario, out, hosts, watch=watch)[0]


def summaries(events: list[dict]) -> dict[int, dict]:
    return {e["agent"]: e for e in events if e["event"] == "summary"}


def test_hosted_and_one_per_process_swarms_fly_the_same_trajectory_to_the_last_bit(tmp_path):
    path = write_scenario(tmp_path, "host-bits", payload=True)
    sc = load_scenario(path)
    hosted = run_swarm(path, tmp_path / "hosted", [[0, 1, 2]])
    single = run_swarm(path, tmp_path / "single", [[0], [1], [2]])

    a = (tmp_path / "hosted" / "truth.csv").read_bytes()
    b = (tmp_path / "single" / "truth.csv").read_bytes()
    tr = load_truth(tmp_path / "hosted" / "truth.csv")
    assert len(tr.t) == sc.steps + 1
    assert np.abs(tr.r[-1] - tr.r[0]).max() > 0.05 and np.abs(tr.omega).max() > 1e-3, "the run must move"
    assert a == b, "hosted and one-per-process lockstep runs differ"

    # one host process: one events file, source "agents", every event names its agent
    ev = hosted[0]
    assert {e["source"] for e in ev} == {"agents"} and {e["agent"] for e in ev} == {0, 1, 2}
    assert sorted(e["sysid"] for e in ev if e["event"] == "connected") == [1, 2, 3]
    assert all(e["neighbours"] == "same-stamp lockstep" for e in ev if e["event"] == "connected")
    assert sorted((e["agent"], e["code"]) for e in ev if e["event"] == "exit") == [(0, 0), (1, 0), (2, 0)]
    for layout in (hosted, single):
        s = {i: v for evs in layout for i, v in summaries(evs).items()}
        assert sorted(s) == [0, 1, 2]
        for i, v in s.items():
            assert v["stop"] == "end_of_scenario" and v["wait_missed"] == 0, v
            assert v["samples"] == v["setpoints"] >= sc.steps, v
            # each agent's own bus: its neighbours' messages only (path graph: 1 has two)
            assert v["bus_received"] >= (2 if i == 1 else 1) * sc.steps, v
    assert {e["source"] for e in single[1]} == {"agent1"}


def _alive_ids(endpoint: str, swarm: str, procs) -> set[int]:
    """The agents whose liveliness token a separate Zenoh session sees (while the swarm runs)."""
    seen: set[int] = set()
    prefix = alive_key(swarm, 0).rsplit("/", 2)[0]
    cfg = session_config(listen=[], connect=[endpoint], mode="client")
    end = time.monotonic() + 30
    while True:  # the host listens once its Python has started
        try:
            s = zenoh.open(cfg)
            break
        except zenoh.ZError:
            if time.monotonic() > end or not all(p.poll() is None for p in procs):
                return seen
            time.sleep(0.1)
    with s:
        while len(seen) < N and time.monotonic() < end and all(p.poll() is None for p in procs):
            for reply in s.liveliness().get(f"{prefix}/*/alive", timeout=1.0):
                if reply.ok is not None:
                    seen.add(int(str(reply.ok.key_expr).split("/")[-2]))
            time.sleep(0.05)
    return seen


def test_hosted_agent_sees_a_hosted_neighbour_only_through_the_bus(tmp_path):
    free = write_scenario(tmp_path, "host-free", payload=False)
    cut = write_scenario(tmp_path, "host-cut", payload=False,
                         extra="[faults]\nzenoh_edges = [[0, 1]]\nzenoh_partition_s = [0.0, 1000.0]\n")
    sc = load_scenario(cut)
    endpoint = f"tcp/127.0.0.1:{sc.network.zenoh_base_port}"
    alive: set[int] = set()
    events = run_swarm(cut, tmp_path / "cut", [[0, 1, 2]],
                       watch=lambda procs: alive.update(_alive_ids(endpoint, sc.swarm, procs)))
    run_swarm(free, tmp_path / "free", [[0, 1, 2]])

    assert alive == {0, 1, 2}, "each hosted agent declares its own liveliness token"
    s = summaries(events[0])
    # agent 0's only neighbour is 1: every message of the cut edge is dropped at 0's bus,
    # so 0 never has 1's state — in the same process, with 1's state a function call away
    assert s[0].get("bus_received", 0) == 0 and s[0]["bus_fault_partitioned"] >= sc.steps, s[0]
    assert s[1]["bus_received"] >= sc.steps and s[1]["bus_fault_partitioned"] >= sc.steps, s[1]  # 2 only
    assert s[2]["bus_received"] >= sc.steps and "bus_fault_partitioned" not in s[2], s[2]
    cut_tr = load_truth(tmp_path / "cut" / "truth.csv")
    free_tr = load_truth(tmp_path / "free" / "truth.csv")
    # free-flying followers move on formation terms only: without its one edge agent 0 stays put
    np.testing.assert_array_equal(cut_tr.r[:, 0], np.repeat(cut_tr.r[:1, 0], len(cut_tr.t), axis=0))
    assert np.linalg.norm(free_tr.r[-1, 0] - free_tr.r[0, 0]) > 0.1
    assert np.linalg.norm(cut_tr.r[-1, 2] - cut_tr.r[0, 2]) > 0.1  # the uncut edge 1–2 still acts
