"""The plant process on the wire: identity, commands and ACKs, modes, params (both dialects).

A real ``loadshare plant`` subprocess on free loopback ports; pymavlink clients in this process.
"""

from __future__ import annotations

import math
import socket
import subprocess
import sys
import time

import pytest
from plant_helpers import Client, PlantProcess, write_scenario

from loadshare.bridge.autopilots import CopterMode, Px4Mode, px4_main_sub, set_mode_params
from loadshare.bridge.events import read_events
from loadshare.bridge.mav import SET_MODE_ACK_COMMAND

pytestmark = pytest.mark.integration

N = 8


@pytest.fixture(scope="module", params=["px4", "ardupilot"])
def plant(request, tmp_path_factory):
    d = tmp_path_factory.mktemp(f"plant-{request.param}")
    path, off, loc = write_scenario(d / "s.toml", n=N, dialect=request.param)
    proc = PlantProcess(path, "--lockstep", log_path=d / "plant.log")
    clients = [Client(off + i) for i in range(N)]
    try:
        yield request.param, clients, loc, proc
    finally:
        for c in clients:
            c.close()
        proc.stop()


def _texts(c: Client, seconds: float) -> list[str]:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        c.recv(["STATUSTEXT"], timeout=end - time.monotonic())
    out, c.texts = c.texts, []
    return out


def test_identity_one_system_per_port(plant):
    dialect, clients, _, _ = plant
    for i, c in enumerate(clients):
        hb = c.heartbeat()
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (i + 1, 1)
        assert hb.type == 2 and hb.autopilot == (12 if dialect == "px4" else 3)
        assert hb.base_mode & 1 and hb.mavlink_version == 3
        assert hb.get_header().mlen is not None and c.m.WIRE_PROTOCOL_VERSION == "2.0"
        expected_mode = Px4Mode.HOLD if dialect == "px4" else CopterMode.STABILIZE
        assert hb.custom_mode == expected_mode and hb.system_status == 3
    # for a while every message on port i comes from system i+1 only
    c = clients[3]
    end = time.monotonic() + 1.2
    seen = set()
    while time.monotonic() < end:
        m = c.recv(timeout=0.2)
        if m is not None:
            seen.add(m.get_srcSystem())
    assert seen == {4}


def test_commands_acked_once_per_try(plant):
    dialect, clients, _, _ = plant
    c = clients[0]
    c.heartbeat()

    def ack(cmd, *p, use_int=False):
        a = c.command(cmd, *p, use_int=use_int)
        assert a is not None, f"no ack for {cmd}"
        assert (a.get_srcSystem(), a.get_srcComponent()) == (1, 1)
        assert (a.target_system, a.target_component) == (250, 190)
        return a.result

    assert ack(400, 1) == 0
    assert ack(400, 1) == 0  # retransmission: idempotent
    hb = c.recv(["HEARTBEAT"], cond=lambda h: h.base_mode & 128)
    assert hb is not None and hb.system_status == 4
    assert ack(400, 0, 21196) == 0
    assert c.recv(["HEARTBEAT"], cond=lambda h: not h.base_mode & 128) is not None
    assert ack(400, 1, 0, use_int=True) == 0
    if dialect == "px4":
        assert ack(176, 1 | 128, *px4_main_sub(Px4Mode.HOLD)) == 0
        nan = math.nan
        assert ack(22, nan, nan, nan, nan, nan, nan, nan) == 0  # PX4 accepts, stays in hold
        hb = c.recv(["HEARTBEAT"])
        assert hb.custom_mode == Px4Mode.HOLD and hb.base_mode == 157
    else:
        assert ack(176, *set_mode_params("ardupilot", CopterMode.BRAKE)) == 0
        assert c.recv(["HEARTBEAT"], cond=lambda h: h.custom_mode == CopterMode.BRAKE) is not None
        assert ack(176, *set_mode_params("ardupilot", CopterMode.LOITER)) == 0
        assert ack(22, 0, 0, 0, 0, 0, 0, 10) == 4
    assert ack(21) == 2
    assert ack(511, 245, 1_000_000) == 0
    assert ack(511, 9999, 1_000_000) == 2
    assert ack(510, 245) == 0
    mi = c.recv(["MESSAGE_INTERVAL"], timeout=3)
    assert mi is not None and mi.message_id == 245 and mi.interval_us == 1_000_000
    assert ack(512, 148) == 0
    av = c.recv(["AUTOPILOT_VERSION"], timeout=3)
    assert av is not None and av.capabilities & 8192
    assert ack(512, 242) == 0
    assert c.recv(["HOME_POSITION"], timeout=3) is not None
    assert ack(520, 1) == 0
    assert c.recv(["AUTOPILOT_VERSION"], timeout=3) is not None
    assert ack(31000) == 3
    assert ack(31000, use_int=True) == 3


def test_takeoff_land_statustext(plant):
    dialect, clients, _, _ = plant
    c = clients[1]
    c.heartbeat()
    c.command(21)
    texts = _texts(c, 0.5)
    assert any("Land denied" in t for t in texts), texts
    ack = c.command(22, 0, 0, 0, 0, 0, 0, 10)
    texts = _texts(c, 0.5)
    if dialect == "px4":
        assert any("Already higher than takeoff altitude" in t for t in texts), texts
    else:  # ArduCopter refuses a takeoff in the air without a STATUSTEXT (the plant's periodic "payload held: …"
        # notice before the gate, plant/clock.py held_text_s, can fall into the window: it answers no command)
        answers = [t for t in texts if not t.startswith(("payload held:", "moving as commanded;"))]
        assert ack.result == 4 and answers == [], texts


def test_legacy_set_mode(plant):
    dialect, clients, _, _ = plant
    c = clients[2]
    c.heartbeat()
    if dialect == "px4":
        c.stream_setpoints(0.6)
        c.mav.set_mode_send(3, 1, Px4Mode.OFFBOARD)
        assert c.recv(["HEARTBEAT"], cond=lambda h: h.custom_mode == Px4Mode.OFFBOARD, timeout=3) is not None
        c.mav.set_mode_send(3, 1, Px4Mode.HOLD)
        assert c.recv(["HEARTBEAT"], cond=lambda h: h.custom_mode == Px4Mode.HOLD, timeout=3) is not None
    else:
        c.mav.set_mode_send(3, 1, CopterMode.GUIDED)
        a = c.recv(["COMMAND_ACK"], cond=lambda a: a.command == SET_MODE_ACK_COMMAND)
        assert a is not None and a.result == 0
        assert c.recv(["HEARTBEAT"], cond=lambda h: h.custom_mode == CopterMode.GUIDED, timeout=3) is not None


def test_offboard_entry_needs_stream_px4(plant):
    dialect, clients, _, _ = plant
    c = clients[4]
    c.heartbeat()
    if dialect == "px4":
        a = c.command(176, *set_mode_params("px4", Px4Mode.OFFBOARD))
        assert a.result == 1  # TEMPORARILY_REJECTED without a setpoint stream
        assert c.recv(["HEARTBEAT"]).custom_mode == Px4Mode.HOLD
        c.stream_setpoints(0.6)
        assert c.command(176, *set_mode_params("px4", Px4Mode.OFFBOARD)).result == 0
        assert c.recv(["HEARTBEAT"], cond=lambda h: h.custom_mode == Px4Mode.OFFBOARD) is not None
    else:
        assert c.command(176, *set_mode_params("ardupilot", CopterMode.GUIDED)).result == 0  # GUIDED needs no stream
        assert c.recv(["HEARTBEAT"], cond=lambda h: h.custom_mode == CopterMode.GUIDED) is not None


def test_params_and_mission(plant):
    dialect, clients, _, _ = plant
    c = clients[5]
    c.heartbeat()
    c.mav.param_request_list_send(6, 1)
    names = {}
    end = time.monotonic() + 3
    while time.monotonic() < end and len(names) < 3:
        m = c.recv(["PARAM_VALUE"], timeout=1)
        if m is not None:
            names[m.param_id] = m
    loss = "COM_OF_LOSS_T" if dialect == "px4" else "GUID_TIMEOUT"
    sysid = "MAV_SYS_ID" if dialect == "px4" else "SYSID_THISMAV"
    assert loss in names and sysid in names
    c.mav.param_set_send(6, 1, loss.encode(), 0.5, 9)
    m = c.recv(["PARAM_VALUE"], cond=lambda m: m.param_id == loss)
    assert m.param_value == pytest.approx(0.5)
    c.mav.param_request_read_send(6, 1, sysid.encode(), -1)
    assert c.recv(["PARAM_VALUE"], cond=lambda m: m.param_id == sysid) is not None
    c.mav.mission_request_list_send(6, 1, 0)
    mc = c.recv(["MISSION_COUNT"])
    assert mc is not None and mc.count == 0 and mc.target_system == 250


def test_garbage_and_wrong_targets_counted(tmp_path):
    path, off, loc = write_scenario(tmp_path / "s.toml", n=3)
    events = tmp_path / "plant.events.jsonl"
    proc = PlantProcess(path, "--lockstep", "--events", str(events), log_path=tmp_path / "plant.log")
    c = Client(off + 1)
    try:
        c.heartbeat()
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for blob in (b"\x00\x01garbage" * 10, b"\xfd\x09\x00\x00\x00\x01\x01\x00\x00\x00" + b"\x00" * 11):
            raw.sendto(blob, ("127.0.0.1", loc + 1))
        frame = bytearray(c.mav.command_long_encode(2, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(c.mav))
        frame[-1] ^= 0xFF  # bad CRC
        raw.sendto(bytes(frame), ("127.0.0.1", loc + 1))
        raw.close()
        c.mav.command_long_send(7, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)  # not this vehicle
        c.mav.command_long_send(2, 42, 400, 0, 1, 0, 0, 0, 0, 0, 0)  # not the autopilot component
        assert c.recv(["COMMAND_ACK"], timeout=1.0) is None
        a = c.command(400, 1)
        assert a is not None and a.result == 0  # still serving
    finally:
        c.close()
        assert proc.stop() == 0
    counts = next(e["counters"] for e in read_events(events) if e["event"] == "counters" and e["vehicle"] == 1)
    assert counts.get("wrong_target") == 2
    assert counts.get("bad_data", 0) + counts.get("truncated", 0) >= 3
    # the three datagrams from the raw socket held no valid frame; the client's (valid frames) are not garbage
    assert counts.get("garbage_datagram", 0) == 3, counts


def test_cli_errors_one_line(tmp_path):

    path, off, loc = write_scenario(tmp_path / "s.toml", n=3)
    blocker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    blocker.bind(("127.0.0.1", loc + 1))
    errs = []
    try:
        for args in (["--realtime"], ["--speed", "0"], ["--duration", "-1"]):
            res = subprocess.run(
                [sys.executable, "-m", "loadshare.tools.cli", "plant", str(path), *args],
                capture_output=True, text=True, timeout=30,
            )
            err = [ln for ln in res.stderr.splitlines() if ln.startswith("loadshare: error")]
            assert res.returncode == 2 and len(err) == 1, res.stderr
            errs.append(err[0])
        assert "cannot bind" in errs[0] and str(loc + 1) in errs[0]
        assert "--speed" in errs[1] and "--duration" in errs[2]
    finally:
        blocker.close()
    res = subprocess.run(
        [sys.executable, "-m", "loadshare.tools.cli", "plant", str(tmp_path / "missing.toml")],
        capture_output=True, text=True, timeout=30,
    )
    assert res.returncode == 2 and res.stderr.count("\n") == 1
