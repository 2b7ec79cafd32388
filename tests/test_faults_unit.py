"""Fault and signing building blocks without processes: [faults] validation, deterministic link and
edge fault decisions, key files, pymavlink signing with the forged-timestamp guard; CLI errors."""

from __future__ import annotations

import base64
import subprocess
import sys

import pytest
from plant_helpers import SCENARIOS, isolated_scenario

from loadshare.bridge import signing
from loadshare.bridge.faults import EdgeFaults, uniform
from loadshare.bridge.mav import mavutil
from loadshare.bridge.scenario import ScenarioError, apply_fault_overrides, load_scenario, parse_scenario
from loadshare.plant.faults import DELAYED, DROPPED, LinkFaults, link_faults

CLI = [sys.executable, "-m", "loadshare.tools.cli"]
mavlink = mavutil.mavlink


def _sc(**faults):
    sc = load_scenario(SCENARIOS / "paper-nominal.toml").with_n(3)
    return apply_fault_overrides(sc, [f"{k}={v}" for k, v in faults.items()])


def test_defaults_are_no_fault_and_file_keys_validate():
    sc = load_scenario(SCENARIOS / "paper-nominal.toml")
    assert not sc.faults.any and sc.security.mavlink_key_file == ""
    doc = {"scenario": {"name": "x"}, "faults": {"zenoh_loss_pct": 5.0, "link_cut_s": [1.0, 2.0]}}
    assert parse_scenario(doc).faults.zenoh_loss_pct == 5.0
    for table, msg in (({"zenoh_loss_pct": 101}, "faults.zenoh_loss_pct = 101.0 is out of range"),
                       ({"bogus": 1}, "unknown key faults.bogus"),
                       ({"link_cut_s": [3.0, 1.0]}, "faults.link_cut_s"),
                       ({"link_vehicles": [0, 99]}, "faults.link_vehicles"),
                       ({"kill_agent": 1, "kill_at_s": 2.0, "restart_at_s": 1.0}, "faults.restart_at_s")):
        with pytest.raises(ScenarioError, match=msg.replace("[", r"\[")):
            parse_scenario({"scenario": {"name": "x"}, "faults": table})


def test_link_faults_are_deterministic_and_in_order():
    sc = _sc(link_loss_pct=30, link_latency_s=0.02, link_jitter_s=0.03, link_vehicles="[1]", link_cut_s="[1.0, 1.5]")
    a, b = LinkFaults(sc), LinkFaults(sc)
    drops = [a.dropped(1, 10 * k) for k in range(2000)]
    assert drops == [b.dropped(1, 10 * k) for k in range(2000)]
    assert 0.25 < sum(drops) / len(drops) < 0.35
    assert not any(a.dropped(0, 10 * k) for k in range(500))  # vehicle 0 is not selected
    assert {a.delay_steps(1, 10 * k) for k in range(500)} == {2, 3, 4, 5}  # 20 ms + 0..30 ms at Ts = 10 ms
    for k in range(200):
        a.queue(1, k, 10 * k, k)
    delivered = [m for s in range(300) for _, m in a.due(s)]
    assert delivered == list(range(200))  # in order, nothing lost
    assert not a.cut(1, 0.99) and a.cut(1, 1.0) and a.cut(1, 1.49) and not a.cut(1, 1.5) and not a.cut(0, 1.2)


def test_link_fault_object_holds_setpoints_and_reports_cut_changes():
    sc = _sc(link_loss_pct=30, link_latency_s=0.02, link_vehicles="[1]", link_cut_s="[1.0, 1.5]")
    f = link_faults(sc)
    assert isinstance(f, LinkFaults)
    held = [f.hold(1, k, 10 * k, k) for k in range(400)]
    assert set(held) == {DROPPED, DELAYED} and held.count(DROPPED) == sum(f.dropped(1, 10 * k) for k in range(400))
    g = link_faults(sc)  # vehicle 0 is not selected: never dropped, queued for its own step (in order)
    assert [g.hold(0, k, 10 * k, k) for k in range(50)] == [DELAYED] * 50 and [g.due(k) for k in range(50)] == [[(0, k)] for k in range(50)]
    assert [f.cut_changes(t, 3) for t in (0.5, 1.0, 1.2, 1.5, 1.6)] == [[], [(1, True)], [], [(1, False)], []]


def test_no_link_fault_is_none():
    """Other faults only (or none): the server gets no fault object (one mechanism: ``faults is not None``)."""
    for sc in (_sc(), _sc(zenoh_loss_pct=10)):
        assert link_faults(sc) is None


def test_edge_faults_are_per_edge_and_deterministic():
    sc = _sc(zenoh_loss_pct=10, zenoh_latency_s=0.02, zenoh_edges="[[0, 1]]", zenoh_partition_s="[2.0, 3.0]")
    e1 = EdgeFaults(sc.faults, 1)
    assert e1.applies(0) and not e1.applies(2) and e1.delay_ms(0) == 20 and e1.delay_ms(2) == 0
    v = [e1.verdict(0, 10 * k) for k in range(2000)]
    assert v == [EdgeFaults(sc.faults, 1).verdict(0, 10 * k) for k in range(2000)]
    assert all(x == "fault_partitioned" for x in v[200:300])
    lost = sum(x == "fault_dropped" for x in v[:200] + v[300:]) / 1900
    assert 0.07 < lost < 0.13
    assert all(e1.verdict(2, 10 * k) is None for k in range(2000))
    assert uniform(1, 2, 3) == uniform(1, 2, 3) != uniform(2, 2, 3)


def test_key_files_raw_hex_base64_and_per_vehicle(tmp_path):
    key = bytes(range(32))
    (tmp_path / "raw").write_bytes(key)
    (tmp_path / "hex").write_text(key.hex().upper() + "\n")
    (tmp_path / "b64").write_text(base64.b64encode(key).decode() + "\n")
    for name in ("raw", "hex", "b64"):
        assert signing.load_key(tmp_path / name) == key
    (tmp_path / "bad").write_text("not a key")
    with pytest.raises(signing.SigningKeyError, match="expected 32 raw bytes"):
        signing.load_key(tmp_path / "bad")
    sc_path = isolated_scenario(SCENARIOS / "paper-nominal.toml", tmp_path)
    sc_path.write_text(sc_path.read_text() + '\n[security]\nmavlink_key_file = "keys/v{i}.key"\n')
    sc = load_scenario(sc_path)
    assert signing.key_path(sc, 3) == tmp_path / "keys" / "v3.key"


def _pair(key_rx: bytes):
    rx = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    rx.robust_parsing = True
    signing.attach(rx, signing.new_state(key_rx))
    return rx


def _signed_heartbeat(key: bytes, timestamp: int | None = None) -> bytes:
    tx = mavlink.MAVLink(None, srcSystem=2, srcComponent=191)
    st = signing.new_state(key)
    if timestamp is not None:
        st.timestamp = timestamp
    tx.signing = st
    return bytes(tx.heartbeat_encode(18, 8, 0, 0, 4).pack(tx))


def test_signing_rejects_unsigned_wrong_and_replayed_and_survives_a_forged_timestamp():
    key, wrong = bytes(range(32)), bytes(range(1, 33))
    rx = _pair(key)
    rej = signing.Rejections(rx.signing)
    good = _signed_heartbeat(key)
    assert rx.parse_buffer(good)[0].get_type() == "HEARTBEAT"
    assert rx.parse_buffer(good)[0].get_type() == "BAD_DATA"  # replay: timestamp not newer
    plain = mavlink.MAVLink(None, srcSystem=2, srcComponent=191)
    assert rx.parse_buffer(bytes(plain.heartbeat_encode(18, 8, 0, 0, 4).pack(plain)))[0].get_type() == "BAD_DATA"
    # a forged frame with a far-future timestamp must not lock the real sender out
    forged = _signed_heartbeat(wrong, timestamp=2**47)
    assert rx.parse_buffer(forged)[0].get_type() == "BAD_DATA"
    assert rx.parse_buffer(_signed_heartbeat(key))[0].get_type() == "HEARTBEAT"
    assert rej.take() == (1, 2)


@pytest.mark.parametrize("args,msg", [
    (["--fault", "zenoh_loss_pct=150"], "faults.zenoh_loss_pct = 150.0 is out of range"),
    (["--fault", "nope=1"], "unknown key faults.nope"),
    (["--fault", "zenoh_latency_s"], "must be KEY=VALUE"),
    (["--fault", "kill_agent=7", "--n", "3"], "faults.kill_agent = 7 is out of range"),
    (["--mavlink-key", "/nonexistent/key"], "cannot read MAVLink key file"),
])
def test_bad_fault_options_one_line_nothing_started(tmp_path, args, msg):
    sc = isolated_scenario(SCENARIOS / "paper-nominal.toml", tmp_path)
    out = tmp_path / "out"
    proc = subprocess.run(CLI + ["run", str(sc), "--out", str(out), *args], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and msg in lines[0], proc.stderr
    assert not out.exists()
