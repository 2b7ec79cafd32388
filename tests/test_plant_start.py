"""A commanded vehicle moves at once, whatever the others do (issue 11): held payload, clocks, pacing, texts.

Real ``loadshare plant`` subprocesses on free loopback ports. The "plain" client here is what
MAVSDK, MAVProxy and hand-written pymavlink scripts are to the plant: it stamps its setpoints
with its own clock instead of echoing the plant's time_boot_ms. Motion is measured from
LOCAL_POSITION_NED in simulated time (time_boot_ms); events are read from ``--events``.
"""

from __future__ import annotations

import json
import math
import select
import subprocess
import sys
import time

import numpy as np
import pytest
from plant_helpers import Client, PlantProcess, write_scenario

from loadshare.bridge.events import read_events
from loadshare.bridge.mav import GATE_PENDING, RELEASE_VALUE_NAME, mavlink
from loadshare.bridge.records import load_truth

pytestmark = pytest.mark.integration

EAST = (math.cos(math.pi / 4), 0.0, 0.0, -math.sin(math.pi / 4))  # paper q_IB: heading east (MAVLink yaw +90°)
ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
ACCEPTED = mavlink.MAV_RESULT_ACCEPTED


class PlainClient:
    """A pymavlink client that stamps setpoints with its own milliseconds (like MAVSDK) at 20 Hz."""

    def __init__(self, c: Client, dialect: str):
        self.c, self.dialect = c, dialect
        self.t0 = time.monotonic()
        self.lpn: list = []

    def _stamp(self) -> int:
        return 1 + int((time.monotonic() - self.t0) * 1000)

    def fly(self, seconds: float, vel=(0.0, 0.0, 0.0), frame: int = mavlink.MAV_FRAME_LOCAL_NED) -> None:
        """Stream ``vel`` for ``seconds`` of wall time, collecting LOCAL_POSITION_NED."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.c.setpoint(self._stamp(), *vel, frame=frame)
            stop = time.monotonic() + 0.05
            while (left := stop - time.monotonic()) > 0:
                m = self.c.recv(["LOCAL_POSITION_NED"], timeout=left)
                if m is not None:
                    self.lpn.append(m)

    def fly_until(self, stamp_ms: int, vel=(0.0, 0.0, 0.0), frame: int = mavlink.MAV_FRAME_LOCAL_NED,
                  wall_s: float = 60.0) -> None:
        """Stream ``vel`` until a LOCAL_POSITION_NED stamped after ``stamp_ms`` [ms of simulated time] came in:
        waits on simulated time, not wall time (a loaded machine slows the plant, not the test's verdict)."""
        deadline = time.monotonic() + wall_s
        while not (self.lpn and self.lpn[-1].time_boot_ms > stamp_ms) and time.monotonic() < deadline:
            self.fly(0.1, vel, frame)

    def engage(self) -> None:
        """PX4: setpoint stream, arm (retried while the booting autopilot refuses), OFFBOARD;
        ArduPilot: arm, GUIDED (each ACKed ACCEPTED at last)."""
        self.c.heartbeat()
        if self.dialect == "px4":
            self.fly(0.6)
        deadline = time.monotonic() + 20
        while (ack := self.c.command(ARM, 1)) is not None and ack.result != ACCEPTED and time.monotonic() < deadline:
            self.fly(0.5)
        assert ack is not None and ack.result == ACCEPTED
        mode = (1, 6, 0) if self.dialect == "px4" else (1, 4)
        assert self.c.command(SET_MODE, *mode).result == ACCEPTED

    def velocity(self, since: int) -> tuple[np.ndarray, float]:
        """Mean NED velocity [m/s] from positions after stamp ``since``, and the sim time it spans [s]."""
        ms = [m for m in self.lpn if m.time_boot_ms > since]
        a, b = ms[0], ms[-1]
        dt = (b.time_boot_ms - a.time_boot_ms) / 1000.0
        return np.array([b.x - a.x, b.y - a.y, b.z - a.z]) / dt, dt


def _named(events: list[dict], name: str) -> list[dict]:
    return [e for e in events if e["event"] == name]


@pytest.mark.parametrize(
    "dialect,clock,present,frame,attitude,expect",
    [
        ("px4", "default", True, mavlink.MAV_FRAME_LOCAL_NED, (1.0, 0.0, 0.0, 0.0), (1.0, 0.0, 0.0)),
        ("px4", "lockstep", True, mavlink.MAV_FRAME_BODY_NED, EAST, (0.0, 1.0, 0.0)),
        ("ardupilot", "default", False, mavlink.MAV_FRAME_BODY_NED, EAST, (0.0, 1.0, 0.0)),
        ("ardupilot", "lockstep", True, mavlink.MAV_FRAME_LOCAL_NED, (1.0, 0.0, 0.0, 0.0), (1.0, 0.0, 0.0)),
    ],
)
def test_one_vehicle_moves_while_seven_idle(tmp_path, dialect, clock, present, frame, attitude, expect):
    path, off, _ = write_scenario(tmp_path / "s.toml", n=8, dialect=dialect, present=present, attitude=attitude,
                                  duration_s=600)
    events = tmp_path / "plant.events.jsonl"
    args = (["--lockstep"] if clock == "lockstep" else []) + ["--events", str(events)]
    proc = PlantProcess(path, *args, log_path=tmp_path / "plant.log")
    c, idle = Client(off + 2), Client(off + 5)
    try:
        p = PlainClient(c, dialect)
        p.engage()
        idle.heartbeat(ready=False)  # an ArduPilot vehicle is asked for its streams (plant_helpers.ARDUPILOT_ASKED_HZ)
        idle_before = idle.recv(["LOCAL_POSITION_NED"])
        c.drain()  # the backlog is old: the flight starts from the vehicle's current stamp
        now = c.recv(["LOCAL_POSITION_NED"])
        start = max([now.time_boot_ms] + [m.time_boot_ms for m in p.lpn])
        p.fly_until(start + 1800, (1.0, 0.0, 0.0), frame=frame)  # north (NED) or forward (body) at 1 m/s
        v, span = p.velocity(start + 300)  # after the command took effect
        idle_after = idle.recv(["LOCAL_POSITION_NED"], cond=lambda m: m.time_boot_ms > start + 1000)
        c.recv(["STATUSTEXT"], timeout=0.5)
    finally:
        c.close()
        idle.close()
        assert proc.stop() == 0
    assert span > 1.0  # simulated time ran for the commanded vehicle
    assert v == pytest.approx(expect, abs=0.02)
    # the idle vehicles did not move (the payload is held; nothing else moves them)
    assert [idle_after.x, idle_after.y, idle_after.z] == pytest.approx([idle_before.x, idle_before.y, idle_before.z], abs=1e-6)
    ev = read_events(events)
    assert _named(ev, "start")[0]["clock"] == ("lockstep" if clock == "lockstep" else "realtime")
    assert {"vehicle": 2} in [{"vehicle": e["vehicle"]} for e in _named(ev, "vehicle_active")]
    assert not _named(ev, "gate_open")  # the experiment waits for all eight
    if present:
        assert any(e["active"] == 1 and e["n"] == 8 for e in _named(ev, "payload_held"))
        assert "payload held: 1 of 8 vehicles active" in c.texts
    paced = _named(ev, "paced_realtime")
    if clock == "lockstep":
        assert [e["vehicle"] for e in paced] == [2] and isinstance(paced[0]["t"], float)
        assert any("paced in real time" in t for t in c.texts)
        assert 0.5 < v_over_wall(p) < 1.5  # paced in real time: sim time runs at about wall speed
    else:
        assert not paced


def v_over_wall(p: PlainClient) -> float:
    """Simulated seconds per wall second over the client's positions (receipt order ~ wall time)."""
    ms = [m.time_boot_ms for m in p.lpn]
    return (ms[-1] - ms[len(ms) // 2]) / 1000.0 / (2.0 * (len(ms) - len(ms) // 2) / len(ms))


def _serve(clients: list[Client], echo: set[int], plain: dict[int, tuple], until, timeout: float = 60.0) -> dict:
    """Serve several clients at once until ``until(lpn)``: the ``echo`` ones answer each ATTITUDE_QUATERNION
    with its stamp (lockstep clients), the ``plain`` ones stream their velocity at 20 Hz with their own
    stamps. Returns every LOCAL_POSITION_NED received, per client."""
    socks = {c.m.port.fileno(): i for i, c in enumerate(clients)}
    lpn: dict[int, list] = {i: [] for i in range(len(clients))}
    deadline, next_plain = time.monotonic() + timeout, 0.0
    while time.monotonic() < deadline and not until(lpn):
        if time.monotonic() >= next_plain:
            for i, vel in plain.items():
                clients[i].setpoint(1 + int(time.monotonic() * 1000) % 100_000, *vel)
            next_plain = time.monotonic() + 0.05
        ready, _, _ = select.select(list(socks), [], [], 0.01)
        for fd in ready:
            i = socks[fd]
            while (m := clients[i].m.recv_match(blocking=False)) is not None:
                if m.get_type() == "ATTITUDE_QUATERNION" and i in echo:
                    clients[i].setpoint(m.time_boot_ms, 0.0, 0.0, 0.0)
                elif m.get_type() == "LOCAL_POSITION_NED":
                    lpn[i].append(m)
    assert until(lpn), "condition not reached"
    return lpn


def _for(seconds: float):
    end = time.monotonic() + seconds
    return lambda _lpn: time.monotonic() >= end


def test_lockstep_paced_client_does_not_freeze_the_swarm(tmp_path):
    """Lockstep, 3 vehicles: lockstep clients on 0 and 2, a plain client on 1. Time runs for 1 before the
    gate, with 0 answering every step; after it, the experiment runs in real time and ends."""
    path, off, _ = write_scenario(tmp_path / "s.toml", n=3, duration_s=1.0)
    events = tmp_path / "ev.jsonl"
    proc = PlantProcess(path, "--lockstep", "--events", str(events), "--out", str(tmp_path / "rec"),
                        log_path=tmp_path / "plant.log")
    clients = [Client(off + i) for i in range(3)]
    try:
        clients[2].heartbeat()
        PlainClient(clients[0], "px4").engage()
        PlainClient(clients[1], "px4").engage()
        east = {1: (0.0, 0.5, 0.0)}
        # until vehicle 1's simulated time passed 1.6 s (a loaded machine slows the plant, not the verdict)
        lpn = _serve(clients, {0}, {**east, 2: (0.0, 0.0, 0.0)}, lambda got: any(m.time_boot_ms > 1600 for m in got[1][-1:]))
        ms = [m for m in lpn[1] if m.time_boot_ms > 500]
        a, b = ms[0], ms[-1]
        v_east = (b.y - a.y) / ((b.time_boot_ms - a.time_boot_ms) / 1000.0)
        assert (b.time_boot_ms - a.time_boot_ms) > 1000  # time ran before the gate, in about real time
        stamps0 = {m.time_boot_ms for m in lpn[0]}
        assert len(stamps0) > 100  # the lockstep client got (and answered) every step
        # the last vehicle (its setpoint stream is running) arms and enters OFFBOARD while the others are
        # served: the gate opens, then 1 s of experiment
        clients[2].mav.command_long_send(3, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0)
        _serve(clients, {0}, {**east, 2: (0.0, 0.0, 0.0)}, _for(0.3))
        clients[2].mav.command_long_send(3, 1, SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)
        _serve(clients, {0, 2}, east, lambda _lpn: any(e["event"] == "end" for e in read_events(events)),
               timeout=30)
    finally:
        for c in clients:
            c.close()
        proc.stop()
    assert v_east == pytest.approx(0.5, abs=0.02)
    ev = read_events(events)
    assert [e["vehicle"] for e in _named(ev, "paced_realtime")] == [1]
    assert not _named(ev, "watchdog")
    assert _named(ev, "gate_open")[0]["t"] > 1.0
    traj = load_truth(tmp_path / "rec" / "truth.csv")
    assert len(traj.t) == 101 and traj.t[0] == 0.0
    stats = json.loads((tmp_path / "rec" / "plant_stats.json").read_text())
    # paced for vehicle 1: its setpoints apply on receipt and the experiment runs at most at real time (the
    # upper bound: a lockstep plant not pacing would step this 3-vehicle swarm several times faster). The lower
    # bound tells waiting for vehicle 1 apart from a loaded machine: a plant waiting for the paced client would
    # resend its sample every RESEND_S = 0.2 s each step (rtf ≤ 0.01 / 0.21 ≈ 0.05) or give it up on the 5 s
    # watchdog (asserted above); 0.2 keeps a factor 4 to that and lets the two lockstep clients this test
    # serves in Python take up to 5 periods per step under load (0.6 failed so in a suite at two workers per core)
    assert 0.2 < stats["realtime_factor"] < 1.4, f"expected a paced real-time experiment, got {stats}"
    # the loop ran Python's collector on its own schedule (bridge/gc_schedule.py) and says what it did
    assert len(stats["gc"]["collections"]) == 3 and stats["gc"]["forced"] >= 0 and stats["gc"]["max_ms"] >= 0


MAVSDK_SCRIPT = r"""
import asyncio, json, sys
from mavsdk.asyncio import Mavsdk, Configuration, ComponentType
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.plugins.offboard import VelocityNedYaw

async def first(gen):
    async for x in gen:
        return x

async def main(port):
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as m:
        await m.add_any_connection(f"udpin://127.0.0.1:{port}")
        s = await m.first_autopilot(timeout_s=20.0)
        tel, act, off = TelemetryAsync(s), ActionAsync(s), OffboardAsync(s)
        await asyncio.wait_for(first(tel.subscribe_position_velocity_ned()), 10)
        async def armable():  # a booting autopilot refuses to arm until its checks pass
            async for h in tel.subscribe_health():
                if h.is_armable:
                    return
        await asyncio.wait_for(armable(), 30)
        await act.arm()
        await off.set_velocity_ned(VelocityNedYaw(0.0, 1.0, 0.0, 0.0))  # MAVSDK streams it from here
        await asyncio.sleep(0.5)
        await off.start()
        await asyncio.sleep(1.0)
        a = await asyncio.wait_for(first(tel.subscribe_position_velocity_ned()), 10)
        t0 = asyncio.get_running_loop().time()
        await asyncio.sleep(2.0)
        b = await asyncio.wait_for(first(tel.subscribe_position_velocity_ned()), 10)
        t1 = asyncio.get_running_loop().time()
        await off.stop()
        print("RESULT " + json.dumps({"d": [b.position.north_m - a.position.north_m, b.position.east_m - a.position.east_m],
                                      "wall": t1 - t0, "v": [b.velocity.north_m_s, b.velocity.east_m_s]}), flush=True)

asyncio.run(main(int(sys.argv[1])))
"""


def test_mavsdk_flies_one_vehicle_of_a_lockstep_plant(tmp_path):
    """MAVSDK does not echo stamps: in lockstep it is paced in real time, the seven others idle."""
    path, off, _ = write_scenario(tmp_path / "s.toml", n=8, duration_s=600)
    proc = PlantProcess(path, "--lockstep", log_path=tmp_path / "plant.log")
    try:
        res = subprocess.run([sys.executable, "-c", MAVSDK_SCRIPT, str(off + 1)], capture_output=True, text=True,
                             timeout=90)
    finally:
        assert proc.stop() == 0
    line = next((ln for ln in res.stdout.splitlines() if ln.startswith("RESULT ")), None)
    assert line is not None, res.stderr[-3000:]
    r = json.loads(line[7:])
    assert r["v"] == pytest.approx([0.0, 1.0], abs=0.02)
    # east at 1 m/s, paced at most at real time: the distance is simulated time and may not outrun the wall
    # clock (a lockstep plant not pacing a client without stamp echo would step far faster than that, nobody
    # waits for the seven others); it may fall behind on a loaded machine (the plant starved of CPU: 0.55 m in
    # 2.08 s in a suite at two workers per core), so the lower bound tells only a plant that waits for the
    # MAVSDK client (a resent sample every RESEND_S = 0.2 s each step: rtf ≈ 0.05, then the 5 s watchdog)
    # from a slow one: rtf 0.2, a factor 4 above it
    assert abs(r["d"][0]) < 0.05 and 0.2 * r["wall"] < r["d"][1] < 1.3 * r["wall"], (
        f"expected {r['wall']:.2f} s of wall to fly east at most {1.3 * r['wall']:.2f} m and at least "
        f"{0.2 * r['wall']:.2f} m, got {r['d']}")


def test_ground_start_climbs_and_lands_on_the_ground(tmp_path):
    """Without a payload each AM starts on the ground, climbs when commanded up and stops on landing."""
    path, off, _ = write_scenario(tmp_path / "s.toml", n=3, present=False, duration_s=600,
                                  extra='[plant]\nstart = "ground"\n')
    proc = PlantProcess(path, log_path=tmp_path / "plant.log")
    c = Client(off)
    try:
        p = PlainClient(c, "px4")
        p.engage()
        assert p.lpn[-1].z == pytest.approx(0.0, abs=1e-6)  # on the ground (NED origin height)
        p.fly(6.0, (0.0, 0.0, -1.0))  # up: PX4 lifts off 3.4 s after the first upward setpoint (spool-up, ramp)
        up = p.lpn[-1].z
        p.fly(6.0, (0.0, 0.0, 1.0))  # down, longer than the climb
        down = p.lpn[-1]
    finally:
        c.close()
        assert proc.stop() == 0
    assert up < -1.0  # climbed (after the dialect's lift-off delay)
    assert down.z == pytest.approx(0.0, abs=1e-6) and down.vz == pytest.approx(0.0, abs=1e-6)


def test_lockstep_takeoff_of_a_silent_client_while_time_runs_is_not_waited_for(tmp_path):
    """ArduCopter from the ground in lockstep: while vehicle 1 climbs on its NAV_TAKEOFF (time runs for it
    before the gate), vehicle 0 is armed in GUIDED (active: the clock waits for its answer) and sent its
    own NAV_TAKEOFF by a client that then only waits, as the agent does. The clock learns of the takeoff
    when it is accepted, not at the next publish (which would wait for that answer until the watchdog):
    vehicle 0 climbs in simulated time and no watchdog fires."""
    path, off, _ = write_scenario(tmp_path / "s.toml", n=3, dialect="ardupilot", present=False, duration_s=600,
                                  extra='[plant]\nstart = "ground"\n')
    events = tmp_path / "plant.events.jsonl"
    proc = PlantProcess(path, "--lockstep", "--events", str(events), log_path=tmp_path / "plant.log")
    c0, c1 = Client(off), Client(off + 1)
    try:
        p1 = PlainClient(c1, "ardupilot")
        p1.engage()
        ack = c1.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10.0)  # a climb of several seconds
        assert ack is not None and ack.result == ACCEPTED, ack
        c0.heartbeat()
        assert c0.command(SET_MODE, 1, 4).result == ACCEPTED  # GUIDED, not armed: not active yet
        deadline = time.monotonic() + 20
        while (ack := c0.command(ARM, 1)) is not None and ack.result != ACCEPTED and time.monotonic() < deadline:
            time.sleep(0.2)  # no setpoint: a client that only commands
        assert ack is not None and ack.result == ACCEPTED, ack
        ack = c0.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0)
        assert ack is not None and ack.result == ACCEPTED, ack
        top = c0.recv(["LOCAL_POSITION_NED"], cond=lambda m: m.z < -2.9, timeout=30)  # silent meanwhile
    finally:
        c0.close()
        c1.close()
        assert proc.stop() == 0
    ev = read_events(events)
    assert top is not None, "expected vehicle 0's takeoff to climb to 3 m in simulated time"
    assert not _named(ev, "watchdog"), f"expected no watchdog (the takeoff is not an answer to wait for), got {_named(ev, 'watchdog')}"


def test_lockstep_ground_start_client_on_its_own_clock_flies_after_its_takeoff(tmp_path):
    """ArduCopter from the ground in lockstep, one vehicle of three flown by a plain client (its own stamps):
    NAV_TAKEOFF climbs in simulated time while the client waits (not waited for, no watchdog), and once the
    client is paced in real time its velocity applies at once, gate or not (the hold that lasts until the
    gate is for lockstep clients only)."""
    path, off, _ = write_scenario(tmp_path / "s.toml", n=3, dialect="ardupilot", present=False, duration_s=600,
                                  extra='[plant]\nstart = "ground"\n')
    events = tmp_path / "plant.events.jsonl"
    proc = PlantProcess(path, "--lockstep", "--events", str(events), log_path=tmp_path / "plant.log")
    c = Client(off + 1)
    try:
        p = PlainClient(c, "ardupilot")
        p.engage()
        ack = c.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0)
        assert ack is not None and ack.result == ACCEPTED, ack
        top = c.recv(["LOCAL_POSITION_NED"], cond=lambda m: m.z < -2.9, timeout=30)  # no setpoint meanwhile
        assert top is not None, "expected the takeoff to climb to 3 m in simulated time"
        start = top.time_boot_ms
        p.fly_until(start + 3000, (1.0, 0.0, 0.0))
        v, span = p.velocity(start + 1500)  # after the client was found paced
    finally:
        c.close()
        assert proc.stop() == 0
    ev = read_events(events)
    assert not _named(ev, "watchdog"), _named(ev, "watchdog")
    assert [e["vehicle"] for e in _named(ev, "paced_realtime")] == [1]
    assert not _named(ev, "gate_open")  # the experiment waits for all three
    assert span > 1.0 and v == pytest.approx((1.0, 0.0, 0.0), abs=0.02), (v, span)


def _gate_and_heartbeats(clients: list[PlainClient], seconds: float, sending: bool) -> list[tuple[str, int | None]]:
    """The first client's HEARTBEAT and LS_RELEASE (value) messages of ``seconds`` of wall time in arrival order;
    with ``sending``, every client streams zero setpoints meanwhile (the others' backlog is read and dropped)."""
    seen: list[tuple[str, int | None]] = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if sending:
            for q in clients:
                q.c.setpoint(q._stamp(), 0.0, 0.0, 0.0)
        for q in clients[1:]:
            q.c.drain()
        m = clients[0].c.recv(["HEARTBEAT", "NAMED_VALUE_INT"], timeout=0.05)
        if m is not None and m.get_type() == "HEARTBEAT":
            seen.append(("HEARTBEAT", None))
        elif m is not None and m.name == RELEASE_VALUE_NAME:
            seen.append((RELEASE_VALUE_NAME, int(m.value)))
    return seen


@pytest.mark.parametrize("clock", ["default", "lockstep"])
def test_the_start_gate_is_announced_before_every_heartbeat_pending_then_with_its_stamp(tmp_path, clock):
    """Before the gate every HEARTBEAT comes right after NAMED_VALUE_INT LS_RELEASE = GATE_PENDING (a client
    that takes control on the HEARTBEAT showing its mode knows by then not to count its duration yet); from
    the gate on, LS_RELEASE carries the gate's time_boot_ms, again before every HEARTBEAT."""
    path, off, _ = write_scenario(tmp_path / "s.toml", n=3, dialect="ardupilot", present=False, duration_s=600)
    events = tmp_path / "plant.events.jsonl"
    proc = PlantProcess(path, *(["--lockstep"] if clock == "lockstep" else []), "--events", str(events),
                        log_path=tmp_path / "plant.log")
    clients = [PlainClient(Client(off + i), "ardupilot") for i in range(3)]
    try:
        clients[0].c.heartbeat(ready=False, ask=False)
        windows = [_gate_and_heartbeats(clients, 2.5, sending=False)]
        for q in clients:
            q.engage()
        # streaming: controlled (real time) / paced (lockstep), so the gate opens
        windows.append(_gate_and_heartbeats(clients, 4.0, sending=True))
    finally:
        for q in clients:
            q.c.close()
        assert proc.stop() == 0
    gate = _named(read_events(events), "gate_open")
    assert len(gate) == 1, f"expected the gate to open once, got {gate}"
    gate_ms = round(gate[0]["t"] * 1000)
    for seen in windows:
        beats = [k for k, (kind, _) in enumerate(seen) if kind == "HEARTBEAT"]
        assert len(beats) >= 2, f"expected at least 2 heartbeats in a window of 2.5 s or more, got {seen}"
        assert all(seen[k - 1][0] == RELEASE_VALUE_NAME for k in beats if k > 0), (
            f"expected every HEARTBEAT right after an {RELEASE_VALUE_NAME}, got {seen}")
    values = [value for seen in windows for kind, value in seen if kind == RELEASE_VALUE_NAME]
    pending = values.index(gate_ms) if gate_ms in values else len(values)
    assert pending >= 2 and values == [GATE_PENDING] * pending + [gate_ms] * (len(values) - pending) \
        and len(values) - pending >= 2, (
            f"expected {RELEASE_VALUE_NAME} = {GATE_PENDING} (pending) before the gate, then its time_boot_ms "
            f"{gate_ms} (each at least twice), got {values}")
