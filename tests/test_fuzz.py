"""Bad input during a lockstep run: >= 100 000 hostile MAVLink frames at the plant's endpoints,
garbage at every agent's MAVLink input and on the agents' Zenoh keys. Nothing may crash or stall,
every bad input is counted, and the run's truth still matches the in-process reference."""

from __future__ import annotations

import json
import random
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from fuzz import FrameFuzzer, garbage_states
from plant_helpers import SCENARIOS, isolated_scenario

from loadshare.bridge.events import read_events
from loadshare.bridge.neighbours import state_key
from loadshare.bridge.ports import layout
from loadshare.bridge.scenario import load_scenario

pytestmark = pytest.mark.integration
CLI = [sys.executable, "-m", "loadshare.tools.cli"]
N = 3
PLANT_FRAMES = 100_000
AGENT_FRAMES = 15_000
ZENOH_MESSAGES = 3_000
DURATION_S = 30  # long enough that every frame arrives while the swarm flies
STEPS = int(DURATION_S * 100)


def _summary_fields(out: Path, agent: int) -> dict:
    """Agent ``agent``'s summary counters (its ``summary`` event, gathered into summary.json by ``loadshare run``)."""
    return json.loads((out / "summary.json").read_text())["agents"].get(str(agent), {})


class _Progress:
    """Counts the rows of a growing truth.csv (control steps done), reading only what was appended."""

    def __init__(self, path: Path):
        self.path, self.rows, self._f, self._lock = path, 0, None, threading.Lock()

    def steps(self) -> int:
        with self._lock:
            if self._f is None:
                try:
                    self._f = open(self.path, "rb")
                except OSError:
                    return 0
            self.rows += self._f.read().count(b"\n")
            return self.rows

    def close(self) -> None:
        if self._f:
            self._f.close()


def _frames(seed: int, count: int) -> list[bytes]:
    """``count`` hostile datagrams of :class:`FrameFuzzer` ``seed``, made before the run: made while it ran (7 µs a
    frame, beside the other sender and the Zenoh garbage under one GIL) they once came too slowly on a loaded
    2-core machine, and the lockstep run ended before the last of them was sent."""
    fuzzer = FrameFuzzer(seed, N)
    return [fuzzer.frame() for _ in range(count)]


def _blast(ports: list[int], frames: list[bytes], per_step: float, progress: _Progress, sent: list[int]) -> None:
    """Send the hostile datagrams ``frames``, paced to ``per_step`` per control step the plant completed
    (so the flood follows the plant's speed on any machine and is spread over the run)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    deadline = time.monotonic() + 240
    total = len(frames)
    try:
        k = 0
        while k < total and time.monotonic() < deadline:
            allowed = min(total, int((progress.steps() + 20) * per_step))
            if k >= allowed:
                time.sleep(0.005)
                continue
            for _ in range(min(allowed - k, 20)):
                s.sendto(frames[k], ("127.0.0.1", ports[k % len(ports)]))
                k += 1
            sent[0] = k
    finally:
        s.close()


@pytest.fixture(scope="module")
def fuzzed_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz")
    path = isolated_scenario(SCENARIOS / "paper-nominal.toml", d)
    sc = load_scenario(path).with_n(N)
    lay = layout(sc)
    out = d / "out"
    plant_frames, agent_frames = _frames(1, PLANT_FRAMES), _frames(2, AGENT_FRAMES)
    proc = subprocess.Popen(CLI + ["run", str(path), "--out", str(out), "--quiet", "--no-plots", "--n", str(N), "--duration", str(DURATION_S)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        events = out / "plant.events.jsonl"
        if events.exists() and any(e["event"] == "gate_open" for e in read_events(events)):
            break
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    else:
        proc.kill()
        pytest.fail("the swarm did not start")
    plant_sent, agent_sent = [0], [0]
    progress = _Progress(out / "truth.csv")
    # everything is sent by 80 % of the run
    threads = [
        threading.Thread(target=_blast, args=([lay.local_port(i) for i in range(N)], plant_frames,
                                              PLANT_FRAMES / (0.8 * STEPS), progress, plant_sent)),
        threading.Thread(target=_blast, args=([lay.offboard_port(i) for i in range(N)], agent_frames,
                                              AGENT_FRAMES / (0.8 * STEPS), progress, agent_sent)),
    ]
    for t in threads:
        t.start()
    # garbage on the Zenoh keys of every agent, from a stranger peer connected to agent 1
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("connect/endpoints", json.dumps([lay.zenoh_endpoint(1)]))
    cfg.insert_json5("listen/endpoints", "[]")
    rng = random.Random(3)
    zenoh_sent = 0
    with zenoh.open(cfg) as session:
        pubs = {j: session.declare_publisher(state_key(sc.swarm, j)) for j in range(N)}
        time.sleep(0.5)
        for k in range(ZENOH_MESSAGES):
            j = k % N
            pubs[j].put(garbage_states(rng, j))
            zenoh_sent += 1
            if k % 100 == 0:
                time.sleep(0.01)
        for t in threads:
            t.join()
        running_at_end = proc.poll() is None
    stdout, stderr = proc.communicate(timeout=300)
    progress.close()
    return {"proc": proc, "out": out, "stderr": stderr, "plant_sent": plant_sent[0], "agent_sent": agent_sent[0],
            "zenoh_sent": zenoh_sent, "running_at_end": running_at_end, "sc": sc}


def test_plant_survives_100k_hostile_frames_and_result_is_unchanged(fuzzed_run):
    r = fuzzed_run
    assert r["proc"].returncode == 0, r["stderr"][-3000:]
    assert r["plant_sent"] >= PLANT_FRAMES and r["running_at_end"], "the frames must arrive during the run"
    s = json.loads((r["out"] / "summary.json").read_text())
    dev = s["deviation_from_reference"]
    assert dev["samples_compared"] == STEPS + 1
    assert dev["max_abs_dq"] <= 1e-4 and dev["max_abs_dr_m"] <= 1e-3, dev  # the fidelity bar of a clean run
    counted = 0
    for i in range(N):
        c = s["vehicles"][str(i)]
        bad = sum(int(c.get(k, 0)) for k in ("garbage_datagram", "bad_data", "truncated", "parse_error",
                                               "wrong_target", "unknown_msg", "setpoint_rejected", "stale_setpoint"))
        assert bad > 0.3 * PLANT_FRAMES / N, (i, c)  # visible per vehicle (the kernel may drop some datagrams)
        assert int(c.get("handler_error", 0)) == 0, c
        counted += bad
    assert [e for e in read_events(r["out"] / "plant.events.jsonl") if e["event"] == "watchdog"] == []


def test_agents_survive_garbage_on_their_mavlink_input(fuzzed_run):
    r = fuzzed_run
    assert r["proc"].returncode == 0, r["stderr"][-3000:]
    for i in range(N):
        f = _summary_fields(r["out"], i)
        assert f.get("stop") == "end_of_scenario", f
        # every step answered: at least one sample per step (stamp 0 may be answered more than
        # once, the gate repeats it, but how often depends on who became active last)
        assert int(f["samples"]) >= STEPS and int(f["setpoints"]) == int(f["samples"]), f
        assert int(f["wait_missed"]) == 0, f
        assert int(f["link_rx_bad"]) > 0.3 * AGENT_FRAMES / N, f


def test_agents_drop_garbage_on_their_zenoh_keys(fuzzed_run):
    r = fuzzed_run
    f = _summary_fields(r["out"], 1)  # the stranger is connected to agent 1 (neighbours 0 and 2)
    dropped = sum(int(v) for k, v in f.items() if k.startswith("bus_dropped_"))
    assert dropped >= 0.5 * ZENOH_MESSAGES * 2 / N, f
    assert int(f["samples"]) >= STEPS and int(f["wait_missed"]) == 0, f
