"""MAVSDK (native 4.x binding) flies one AM of a real-time plant: telemetry, arm, offboard NED and body velocity.

MAVSDK runs in its own subprocess (killed on timeout) so a stuck client cannot hang the suite;
the other AMs are engaged by a pymavlink helper so the payload start gate opens. Real time:
assertions are on direction only.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
import time

import pytest
from plant_helpers import Client, PlantProcess, write_scenario

pytestmark = pytest.mark.integration

EAST = (math.cos(math.pi / 4), 0.0, 0.0, -math.sin(math.pi / 4))  # heading east (MAVLink yaw +90°)

SCRIPT = r"""
import asyncio, json, sys
from mavsdk.asyncio import Mavsdk, Configuration, ComponentType
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.plugins.offboard import VelocityNedYaw, VelocityBodyYawspeed
from mavsdk.plugins.telemetry import FlightMode

async def first(gen):
    async for x in gen:
        return x

async def main(port):
    out = {}
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as m:
        await m.add_any_connection(f"udpin://127.0.0.1:{port}")
        sysm = await m.first_autopilot(timeout_s=20.0)
        out["found"] = sysm is not None
        out["sysid"] = await sysm.get_system_id()
        tel, act, off = TelemetryAsync(sysm), ActionAsync(sysm), OffboardAsync(sysm)
        e = await asyncio.wait_for(first(tel.subscribe_attitude_euler()), 10)
        out["roll_deg"], out["pitch_deg"], out["yaw_deg"] = e.roll_deg, e.pitch_deg, e.yaw_deg
        pv = await asyncio.wait_for(first(tel.subscribe_position_velocity_ned()), 10)
        out["p0"] = [pv.position.north_m, pv.position.east_m, pv.position.down_m]
        await act.arm()
        out["armed"] = await asyncio.wait_for(first(tel.subscribe_armed()), 10)
        await off.set_velocity_ned(VelocityNedYaw(1.0, 0.0, 0.0, 0.0))
        await off.start()
        await asyncio.sleep(2.0)
        out["offboard_active"] = await off.is_active()
        fm = await asyncio.wait_for(first(tel.subscribe_flight_mode()), 10)
        out["mode_offboard"] = fm == FlightMode.OFFBOARD
        pv = await asyncio.wait_for(first(tel.subscribe_position_velocity_ned()), 10)
        out["p1"] = [pv.position.north_m, pv.position.east_m, pv.position.down_m]
        await off.set_velocity_body(VelocityBodyYawspeed(1.0, 0.0, 0.0, 0.0))
        await asyncio.sleep(2.0)
        pv = await asyncio.wait_for(first(tel.subscribe_position_velocity_ned()), 10)
        out["p2"] = [pv.position.north_m, pv.position.east_m, pv.position.down_m]
        out["v2"] = [pv.velocity.north_m_s, pv.velocity.east_m_s, pv.velocity.down_m_s]
        await off.stop()
        await asyncio.sleep(1.5)
        fm = await asyncio.wait_for(first(tel.subscribe_flight_mode()), 10)
        out["mode_hold_after_stop"] = fm == FlightMode.HOLD
    print("RESULT " + json.dumps(out), flush=True)

asyncio.run(main(int(sys.argv[1])))
"""


def _helper(clients: list[Client], stop: threading.Event, ready: threading.Event) -> None:
    """Engage the other AMs (stream zero setpoints, arm, OFFBOARD) so the payload gate opens."""
    for c in clients:
        c.heartbeat()
    end = time.monotonic() + 0.6
    while time.monotonic() < end:
        for c in clients:
            c.setpoint(0, 0.0, 0.0, 0.0)
        time.sleep(0.05)
    for c in clients:
        c.command(400, 1)
        c.setpoint(0, 0.0, 0.0, 0.0)
        c.command(176, 1, 6, 0)
    ready.set()
    while not stop.is_set():
        for c in clients:
            c.setpoint(0, 0.0, 0.0, 0.0)
            while c.m.recv_match(blocking=False) is not None:
                pass
        time.sleep(0.05)


def test_mavsdk_offboard_velocity(tmp_path):
    path, off, loc = write_scenario(tmp_path / "s.toml", n=3, present=False, attitude=EAST, duration_s=600)
    proc = PlantProcess(path, "--realtime", log_path=tmp_path / "plant.log")
    others = [Client(off + i) for i in (1, 2)]
    stop, ready = threading.Event(), threading.Event()
    th = threading.Thread(target=_helper, args=(others, stop, ready), daemon=True)
    th.start()
    mav = None
    try:
        assert ready.wait(30)
        mav = subprocess.Popen(
            [sys.executable, "-c", SCRIPT, str(off)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        try:
            stdout, stderr = mav.communicate(timeout=90)
        except subprocess.TimeoutExpired:
            mav.kill()
            stdout, stderr = mav.communicate()
            pytest.fail(f"MAVSDK client timed out: {stderr[-2000:]}")
        line = next((ln for ln in stdout.splitlines() if ln.startswith("RESULT ")), None)
        assert line is not None, stderr[-3000:]
        r = json.loads(line[7:])
    finally:
        stop.set()
        th.join(5)
        if mav is not None and mav.poll() is None:
            mav.kill()
        for c in others:
            c.close()
        proc.stop()
    assert r["found"] and r["sysid"] == 1 and r["armed"] is True
    assert r["yaw_deg"] == pytest.approx(90.0, abs=0.1) and abs(r["roll_deg"]) < 0.1
    assert r["offboard_active"] is True
    d1 = [b - a for a, b in zip(r["p0"], r["p1"], strict=False)]
    d2 = [b - a for a, b in zip(r["p1"], r["p2"], strict=False)]
    assert d1[0] > 0.5 and abs(d1[1]) < 0.2  # NED velocity north -> north
    assert d2[1] > 0.5 and abs(d2[0]) < 0.3  # body forward of an east-facing AM -> east
    assert r["v2"][1] == pytest.approx(1.0, abs=0.05)
    assert r["mode_offboard"] is True and r["mode_hold_after_stop"] is True
