"""MAVLink 2 signing: the plant with a key rejects unsigned, wrongly signed and replayed frames,
accepts correctly signed ones and signs its telemetry; agents sign and reject an unsigned vehicle."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time

import pytest
from plant_helpers import SCENARIOS, Client, PlantProcess, isolated_scenario, write_scenario

from loadshare.bridge.mav import mavutil

pytestmark = pytest.mark.integration
CLI = [sys.executable, "-m", "loadshare.tools.cli"]
KEY = bytes(range(1, 33))
WRONG = bytes(range(101, 133))
ARMED = 128


def _ack(c: Client, cmd: int, timeout: float):
    return c.recv(["COMMAND_ACK"], timeout, cond=lambda a: a.command == cmd)


def _armed(c: Client) -> bool:
    hb = c.recv(["HEARTBEAT"], 5.0, cond=lambda m: m.get_srcSystem() == 1)
    return bool(hb.base_mode & ARMED)


@pytest.fixture
def signed_plant(tmp_path):
    (tmp_path / "swarm.key").write_text(KEY.hex() + "\n")
    path, off, loc = write_scenario(tmp_path / "s.toml", n=3, extra='[security]\nmavlink_key_file = "swarm.key"\n')
    plant = PlantProcess(path, "--lockstep", log_path=tmp_path / "plant.log")
    c = Client(off)
    yield plant, c, loc
    c.close()
    plant.stop()


def test_plant_rejects_unsigned_and_wrong_key_accepts_signed_rejects_replay(signed_plant):
    plant, c, loc = signed_plant
    # an unsigned client still reads the (signed) telemetry, but its commands are refused
    hb = c.heartbeat()
    assert hb.get_msgbuf()[2] & mavutil.mavlink.MAVLINK_IFLAG_SIGNED, "plant telemetry must be signed"
    c.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    assert _ack(c, 400, 1.5) is None
    # a wrong key: refused as well (the client accepts the plant's frames to keep reading them)
    c.m.setup_signing(WRONG, sign_outgoing=True, allow_unsigned_callback=lambda *_: True)
    c.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    assert _ack(c, 400, 1.5) is None
    assert not _armed(c)
    # the right key: accepted; capture a signed DISARM to replay it later
    c.m.setup_signing(KEY, sign_outgoing=True, allow_unsigned_callback=lambda *_: False)
    ack = c.command(400, 1)
    assert ack is not None and ack.result == 0 and ack._signed
    disarm = c.mav.command_long_encode(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0)
    c.mav.send(disarm)
    captured = bytes(disarm.get_msgbuf())
    assert _ack(c, 400, 3.0).result == 0 and not _armed(c)
    assert c.command(400, 1).result == 0 and _armed(c)
    # replay the captured DISARM, from the client's own address and from a stranger's: refused
    c.m.port.sendto(captured, ("127.0.0.1", loc))
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stranger.sendto(captured, ("127.0.0.1", loc))
    stranger.close()
    assert _ack(c, 400, 1.5) is None
    assert _armed(c), "a replayed DISARM must not disarm the vehicle"
    assert any("Rejected" in t and "signed" in t for t in c.texts), c.texts
    # a signed setpoint is accepted as well (it counts as proof of life: OFFBOARD is accepted)
    c.stream_setpoints(0.6)
    assert c.command(176, 1, 6, 0).result == 0
    assert plant.stop() == 0
    log = plant.log_text()
    counters = [x for x in log.splitlines() if "event=counters vehicle=0" in x][0]
    fields = dict(kv.split("=", 1) for kv in counters.split() if "=" in kv)
    assert int(fields["unsigned_rejected"]) >= 1 and int(fields["bad_signature"]) >= 3, counters  # wrong key + 2 replays
    assert "event=signature_reject vehicle=0" in log


def test_signed_swarm_runs_like_the_reference_and_signs_every_frame(tmp_path):
    sc = isolated_scenario(SCENARIOS / "paper-nominal.toml", tmp_path)
    key = tmp_path / "k.bin"
    key.write_bytes(KEY)  # 32 raw bytes
    out = tmp_path / "out"
    proc = subprocess.run(CLI + ["run", str(sc), "--out", str(out), "--quiet", "--no-plots", "--n", "3", "--duration", "2",
                                 "--mavlink-key", str(key)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    dev = s["deviation_from_reference"]
    assert dev["max_abs_dq"] <= 1e-4 and dev["max_abs_dr_m"] <= 1e-3, dev
    for i in range(3):
        c = s["vehicles"].get(str(i), {})
        assert "unsigned_rejected" not in c and "bad_signature" not in c, c
    # every frame in the tlog (both directions) carries a signature that verifies with the key
    mlog = mavutil.mavlink_connection(str(out / "vehicle0.tlog"))
    mlog.setup_signing(KEY, sign_outgoing=False, allow_unsigned_callback=lambda *_: False)
    seen = set()
    while (m := mlog.recv_match()) is not None:
        if m.get_type() == "BAD_DATA":
            continue
        assert m._signed
        seen.add((m.get_srcSystem(), m.get_srcComponent()))
    assert {(1, 1), (1, 191)} <= seen  # the plant's vehicle and agent 0


def test_agent_with_key_refuses_an_unsigned_vehicle(tmp_path):
    path, off, loc = write_scenario(tmp_path / "s.toml", n=3)
    (tmp_path / "k.hex").write_text(KEY.hex())
    plant = PlantProcess(path, "--lockstep", log_path=tmp_path / "plant.log")
    try:
        proc = subprocess.run(CLI + ["agent", "--id", "0", "--scenario", str(path), "--mavlink-key", str(tmp_path / "k.hex"),
                                     "--mavlink", f"udpin:127.0.0.1:{off}", "--connect-timeout", "2"],
                              capture_output=True, text=True, timeout=60)
    finally:
        plant.stop()
    assert proc.returncode != 0
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("loadshare: error:") and "no HEARTBEAT" in last, proc.stderr[-2000:]


@pytest.mark.parametrize("content,what", [(b"short", "expected 32 raw bytes"), (None, "cannot read")])
def test_bad_key_file_is_one_line_and_starts_nothing(tmp_path, content, what):
    path, off, loc = write_scenario(tmp_path / "s.toml", n=3)
    key = tmp_path / "bad.key"
    if content is not None:
        key.write_bytes(content)
    for argv in (["plant", str(path), "--mavlink-key", str(key)],
                 ["agent", "--id", "0", "--scenario", str(path), "--mavlink-key", str(key)]):
        t0 = time.monotonic()
        proc = subprocess.run(CLI + argv, capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2, (argv, proc.stderr)
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and what in lines[0], proc.stderr
        assert time.monotonic() - t0 < 30
