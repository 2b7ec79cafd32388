"""The swarm split over three hosts as docs/operations.md tells users, in Linux network namespaces.

Host A runs the plant and the Zenoh router (``python -m loadshare.tools.zenoh_router``), host B
agents 0–1 and host C agents 2–3, each agent host ``loadshare agent --id … --mavlink
udpout:<A>:<14580+i> --zenoh-connect tcp/<A>:7447``; the three namespaces meet on a bridge.
The swarm converges, then (a) the router is restarted, (b) host B's link is cut for 3 s, (c) host C
is killed and started again. After each the swarm converges again, the agents tell in their
events what they lost and when they got it back, and no other process is restarted.
Lockstep: the plant's truth says when each step happened, whatever the machine's load.

Needs root and ``ip`` (iproute2); skipped with the reason otherwise.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from blocking import wait_event
from plant_helpers import SCENARIOS

from loadshare.bridge.events import read_events
from loadshare.bridge.records import load_truth
from loadshare.bridge.scenario import apply_overrides, load_scenario
from loadshare.tools.faults import ATTITUDE_THRESHOLD_RAD, FORMATION_THRESHOLD_M
from loadshare.tools.metrics import attitude_errors, edge_errors
from loadshare.tools.run import TruthTail

pytestmark = pytest.mark.integration

N = 4
HOSTS = {"b": (0, 1), "c": (2, 3)}
DURATION_S = 60.0
ROUTER_AT_S, CUT_AT_S, KILL_AT_S = 12.0, 26.0, 40.0
"""Sim times [s] of the three disruptions (the swarm converges within ~6 s of sim time)."""
CUT_WALL_S = 3.0
WALL_LIMIT_S = 400.0


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)


class Net:
    """Three namespaces A, B, C (10.231.<k>.1/.2/.3): a bridge in A with A's address, B and C on it by
    a veth pair each; nothing is made in the caller's namespace, and :meth:`close` deletes the three."""

    def __init__(self):
        k = os.getpid() % 200 + 20
        tag = f"{os.getpid() % 100000}"
        self.ns = {h: f"ls23{h}{tag}" for h in "abc"}
        self.addr = {h: f"10.231.{k}.{i + 1}" for i, h in enumerate("abc")}
        self.port = {h: f"port{h}" for h in "bc"}  # bridge port of host h, in A (the one a cut takes down)
        self._made: list[str] = []

    def make(self) -> None:
        for h in "abc":
            _ip("netns", "add", self.ns[h])
            self._made.append(h)
            _ip("-n", self.ns[h], "link", "set", "lo", "up")
        a = self.ns["a"]
        _ip("-n", a, "link", "add", "br0", "type", "bridge")
        _ip("-n", a, "addr", "add", f"{self.addr['a']}/24", "dev", "br0")
        _ip("-n", a, "link", "set", "br0", "up")
        for h in "bc":
            _ip("link", "add", self.port[h], "netns", a, "type", "veth", "peer", "name", "eth0", "netns", self.ns[h])
            _ip("-n", a, "link", "set", self.port[h], "master", "br0")
            _ip("-n", a, "link", "set", self.port[h], "up")
            _ip("-n", self.ns[h], "addr", "add", f"{self.addr[h]}/24", "dev", "eth0")
            _ip("-n", self.ns[h], "link", "set", "eth0", "up")

    def exec(self, h: str) -> list[str]:
        return ["ip", "netns", "exec", self.ns[h]]

    def link(self, h: str, up: bool) -> None:
        """Take host h's link down (no frame in or out) or up again."""
        _ip("-n", self.ns["a"], "link", "set", self.port[h], "up" if up else "down")

    def close(self) -> None:
        for h in self._made:
            _ip("netns", "del", self.ns[h], check=False)


@pytest.fixture
def net():
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("network namespaces need root and iproute2 ('ip')")
    n = Net()
    try:
        n.make()
    except subprocess.CalledProcessError as exc:
        n.close()
        pytest.skip(f"cannot create network namespaces here: {exc.stderr.strip() or exc}")
    yield n
    n.close()


class Procs:
    """Processes started in namespaces (each in its own process group), stopped in teardown."""

    def __init__(self, d: Path):
        self.d = d
        self.live: dict[str, subprocess.Popen] = {}
        self.logs: list = []

    def start(self, name: str, argv: list[str]) -> subprocess.Popen:
        log = open(self.d / f"{name}.log", "w")
        self.logs.append(log)
        p = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                             start_new_session=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
        self.live[name] = p
        return p

    def kill(self, name: str, sig=signal.SIGKILL) -> None:
        p = self.live.pop(name)
        os.killpg(p.pid, sig)
        p.wait(20)

    def close(self) -> None:
        for p in self.live.values():
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        for p in self.live.values():
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        for log in self.logs:
            log.close()


def _converged_at(tr, sc, t: float) -> tuple[float, float]:
    """(attitude error [rad], max formation error [m]) of the last truth row before sim time t."""
    k = int(np.searchsorted(tr.t, t)) - 1
    theta = attitude_errors(tr, sc)
    emax = np.linalg.norm(edge_errors(tr, sc), axis=2).max(axis=1)
    return float(theta[k]), float(emax[k])


def _events(path: Path, name: str, agent: int | None = None) -> list[dict]:
    return [e for e in read_events(path) if e["event"] == name and (agent is None or e.get("agent") == agent)]


def test_swarm_over_three_hosts_survives_router_restart_cut_link_and_host_restart(net, tmp_path):
    py = [sys.executable, "-m"]
    scenario = SCENARIOS / "paper-nominal.toml"
    sc = apply_overrides(load_scenario(scenario), N, DURATION_S)
    a = net.addr["a"]
    procs = Procs(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    router = [*net.exec("a"), *py, "loadshare.tools.zenoh_router", "--listen", f"tcp/{a}:7447",
              "--events", str(tmp_path / "router.events.jsonl")]

    def agent_host(h: str, run: int) -> subprocess.Popen:
        ids = HOSTS[h]
        argv = [*net.exec(h), *py, "loadshare.tools.cli", "agent", "--scenario", str(scenario), "--n", str(N),
                "--duration", str(DURATION_S), "--lockstep", "--zenoh-connect", f"tcp/{a}:7447",
                "--events", str(tmp_path / f"{h}{run}.events.jsonl")]
        for i in ids:
            argv += ["--id", str(i), "--mavlink", f"udpout:{a}:{sc.network.local_base_port + i}"]
        return procs.start(f"{h}{run}", argv)

    tail = TruthTail(out / "truth.csv", sc)
    marks: dict[str, float] = {}
    t_wall0 = time.monotonic()

    def sim_time_reaches(t: float) -> float:
        while True:
            tail.poll()
            st = tail.status()
            if st is not None and st[0] >= t:
                return st[0]
            assert procs.live["plant"].poll() is None, (tmp_path / "plant.log").read_text()[-3000:]
            assert time.monotonic() - t_wall0 < WALL_LIMIT_S, f"sim time {st and st[0]} after {WALL_LIMIT_S} s wall"
            time.sleep(0.05)

    try:
        wait_event(tmp_path / "router.events.jsonl", "listening", 30, procs.start("router", router))
        procs.start("plant", [*net.exec("a"), *py, "loadshare.tools.cli", "plant", str(scenario), "--n", str(N),
                              "--duration", str(DURATION_S), "--lockstep", "--host", a, "--out", str(out),
                              "--events", str(tmp_path / "plant.events.jsonl")])
        b, _ = agent_host("b", 0), agent_host("c", 0)

        # (a) the router goes away for 2 s and comes back on the same endpoint
        marks["router"] = sim_time_reaches(ROUTER_AT_S)
        procs.kill("router", signal.SIGKILL)
        time.sleep(2.0)
        procs.start("router", router)

        # (b) host B's link is cut for 3 s (its bridge port down: no frame in or out)
        marks["cut"] = sim_time_reaches(CUT_AT_S)
        net.link("b", up=False)
        time.sleep(CUT_WALL_S)
        net.link("b", up=True)

        # (c) host C dies (SIGKILL) and is started again, as a supervisor would
        marks["kill"] = sim_time_reaches(KILL_AT_S)
        procs.kill("c0", signal.SIGKILL)
        time.sleep(1.0)
        agent_host("c", 1)

        plant = procs.live["plant"]
        plant.wait(WALL_LIMIT_S - (time.monotonic() - t_wall0))
        assert plant.returncode == 0, (tmp_path / "plant.log").read_text()[-3000:]
        assert b.wait(30) == 0, "host B's agents end with the scenario by themselves"
        # the restarted agents learn the start gate from the plant's LS_RELEASE announcement before every
        # HEARTBEAT, so they count the scenario from the swarm's start and end with it by themselves too
        c1 = procs.live["c1"]
        assert c1.wait(30) == 0, (tmp_path / "c1.log").read_text()[-2000:]
    finally:
        tail.close()
        procs.close()

    tr = load_truth(out / "truth.csv")
    assert tr.t[-1] >= DURATION_S - 0.02
    # the swarm converged before each disruption and again before the next one and at the end
    checks = {"first": marks["router"], "after router restart": marks["cut"], "after the cut": marks["kill"],
              "after host restart": DURATION_S}
    for what, t in checks.items():
        theta, emax = _converged_at(tr, sc, t)
        assert theta < ATTITUDE_THRESHOLD_RAD and emax < FORMATION_THRESHOLD_M, (what, t, theta, emax)

    eb, ec0, ec1 = (tmp_path / f"{x}.events.jsonl" for x in ("b0", "c0", "c1"))
    # (a) every agent lost its Zenoh link and got it back; across the hosts each lost its neighbour and got it back
    for path, ids in ((eb, HOSTS["b"]), (ec0, HOSTS["c"])):
        for i in ids:
            lost, back = _events(path, "zenoh_link_lost", i), _events(path, "zenoh_link_back", i)
            assert lost and back and back[0]["wall_unix_s"] > lost[0]["wall_unix_s"], (i, lost, back)
    for path, i, j in ((eb, 1, 2), (ec0, 2, 1)):
        lost, back = _events(path, "neighbour_lost", i), _events(path, "neighbour_back", i)
        assert any(e["neighbour"] == j for e in lost) and any(e["neighbour"] == j for e in back), (i, lost, back)
    # (b) host B's agents lost their vehicle link for about the cut and got it back
    for i in HOSTS["b"]:
        lost, back = _events(eb, "vehicle_link_lost", i), _events(eb, "vehicle_link_back", i)
        assert lost and back, (i, lost, back)
        # heartbeats are 1 Hz: the gap between the last before the cut and the first after is 3–4 s
        assert CUT_WALL_S - 0.5 <= back[0]["lost_for_s"] <= CUT_WALL_S + 1.5, back
    # (c) agent 1 (host B) lost its neighbour 2 when host C died and got it back from the restarted host
    kill_lost = [e for e in _events(eb, "neighbour_lost", 1) if e["neighbour"] == 2]
    kill_back = [e for e in _events(eb, "neighbour_back", 1) if e["neighbour"] == 2]
    assert len(kill_lost) >= 2 and len(kill_back) >= 2, (kill_lost, kill_back)  # router restart, then host C
    # the restarted host flew its agents to the end of the scenario
    for i in HOSTS["c"]:
        assert _events(ec1, "connected", i) and _events(ec1, "summary", i)
        assert _events(ec1, "summary", i)[-1]["stop"] == "end_of_scenario", _events(ec1, "summary", i)
        assert _events(ec1, "exit", i)[-1]["code"] == 0
    # host B's process was never restarted: one summary per agent, after the whole scenario
    for i in HOSTS["b"]:
        assert len(_events(eb, "summary", i)) == 1
