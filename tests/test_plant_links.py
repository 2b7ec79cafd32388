"""Per-link streams (issue 22): every vehicle serves its offboard link (the agent) and its GCS link
(a ground station on network.gcs_port, 14550 by default) with their own stream sets and rates, as
PX4 SITL runs one MAVLink instance per link; SET_MESSAGE_INTERVAL / REQUEST_DATA_STREAM act on the
link they came in on. Real plant process, real UDP on loopback, pymavlink clients on both links
at once (the GCS port is a private one standing in for 14550)."""

from __future__ import annotations

import select
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from plant_helpers import Client, PlantProcess, free_port_block, write_scenario

from loadshare.bridge.mav import mavutil
from loadshare.plant import ardupilot, px4, telemetry
from loadshare.plant.vehicle import Vehicle
from loadshare.tools.scenario_text import with_keys

ml = mavutil.mavlink
pytestmark = pytest.mark.integration

ATTQ, LPN, ATT, GPI = (ml.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, ml.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                       ml.MAVLINK_MSG_ID_ATTITUDE, ml.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)
_NAMES = {ATTQ: "ATTITUDE_QUATERNION", LPN: "LOCAL_POSITION_NED", ATT: "ATTITUDE", GPI: "GLOBAL_POSITION_INT"}


def _scenario(tmp_path: Path, dialect: str) -> tuple[Path, int, int]:
    path, off, _ = write_scenario(tmp_path / "links.toml", n=3, dialect=dialect)
    gcs = free_port_block(1)
    path.write_text(with_keys(path.read_text(), "network", {"gcs_port": str(gcs)}))
    return path, off, gcs


def _collect(clients: dict[str, Client], seconds: float) -> dict[str, dict[str, list[int]]]:
    """Both links read at once for ``seconds`` of wall time: per client, per message type, the
    time_boot_ms stamps [ms of simulated time] of vehicle sysid 1 (None-stamped types get 0)."""
    for c in clients.values():
        c.drain()
    got: dict[str, dict[str, list[int]]] = {k: defaultdict(list) for k in clients}
    by_fd = {c.m.port.fileno(): (k, c) for k, c in clients.items()}
    end = time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        ready, _, _ = select.select(list(by_fd), [], [], min(left, 0.1))
        for fd in ready:
            k, c = by_fd[fd]
            while (m := c.m.recv_match(blocking=False)) is not None:
                if m.get_srcSystem() == 1:
                    got[k][m.get_type()].append(int(getattr(m, "time_boot_ms", 0)))
    return got


def _rate(stamps: list[int]) -> float:
    """Messages per second of simulated time over the stamps' span."""
    assert len(stamps) >= 3, f"only {len(stamps)} messages"
    return (len(stamps) - 1) / ((stamps[-1] - stamps[0]) * 1e-3)


def _interval(c: Client, msg_id: int, hz: float | None) -> int:
    us = -1 if hz is None else 1e6 / hz
    ack = c.command(ml.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, us)
    assert ack is not None, "no COMMAND_ACK"
    return ack.result


def _get_interval(c: Client, msg_id: int) -> int:
    c.command(ml.MAV_CMD_GET_MESSAGE_INTERVAL, msg_id)
    mi = c.recv(["MESSAGE_INTERVAL"], timeout=5, cond=lambda m: m.message_id == msg_id)
    assert mi is not None, "no MESSAGE_INTERVAL"
    return mi.interval_us


def test_px4_gcs_and_agent_get_their_own_rates_at_once(tmp_path):
    path, off, gcs_port = _scenario(tmp_path, "px4")
    proc = PlantProcess(path, "--realtime", log_path=tmp_path / "plant.log")
    agent, gcs = Client(off), Client(gcs_port)
    try:
        agent.heartbeat()
        gcs.heartbeat()  # the GCS link streams GPS_RAW_INT too (normal instance: 5 Hz)
        gcs.m.target_system = 1  # the GCS port hears every vehicle: talk to the agent's
        # each asks on its own link; the other link keeps its rate
        assert _interval(agent, ATTQ, 100.0) == ml.MAV_RESULT_ACCEPTED
        assert _interval(gcs, LPN, 2.0) == ml.MAV_RESULT_ACCEPTED
        assert _get_interval(agent, LPN) == round(1e6 / 30.0)  # onboard default
        assert _get_interval(gcs, LPN) == 500_000
        assert _get_interval(gcs, ATTQ) == 100_000  # normal default 10 Hz, the agent's 100 Hz is not the GCS's
        # PX4 has no handler for REQUEST_DATA_STREAM: a request for everything at 50 Hz changes nothing
        gcs.mav.request_data_stream_send(1, 1, ml.MAV_DATA_STREAM_ALL, 50, 1)
        got = _collect({"agent": agent, "gcs": gcs}, 4.0)
    finally:
        agent.close()
        gcs.close()
        assert proc.stop() == 0, proc.log_tail()
    a, g = got["agent"], got["gcs"]
    want_agent = {ATTQ: 100.0, LPN: 30.0, ATT: 100.0, GPI: 50.0}  # requested, then PX4 onboard defaults
    want_gcs = {ATTQ: 10.0, LPN: 2.0, ATT: 15.0, GPI: 5.0}  # PX4 normal defaults, LPN as the GCS asked
    for mid, hz in want_agent.items():
        assert _rate(a[_NAMES[mid]]) == pytest.approx(hz, rel=0.15), ("agent", _NAMES[mid])
    for mid, hz in want_gcs.items():
        assert _rate(g[_NAMES[mid]]) == pytest.approx(hz, rel=0.15), ("gcs", _NAMES[mid])
    assert "SYSTEM_TIME" in a and "SYSTEM_TIME" not in g  # not among the normal instance's streams
    # both links carry the same truth: the GCS's attitude samples are among the agent's
    assert set(g["ATTITUDE_QUATERNION"]) <= set(a["ATTITUDE_QUATERNION"])


def test_ardupilot_gcs_and_agent_get_their_own_rates_at_once(tmp_path):
    """The agent asks on its link what the recorded ArduCopter client asked (SET_MESSAGE_INTERVAL) and
    gets the recorded rates, while a ground station asks by REQUEST_DATA_STREAM on its own link."""
    path, off, gcs_port = _scenario(tmp_path, "ardupilot")
    proc = PlantProcess(path, "--realtime", log_path=tmp_path / "plant.log")
    agent, gcs = Client(off), Client(gcs_port)
    recorded = ardupilot.RECORDED_CLIENT_RATES_HZ
    try:
        agent.heartbeat(ready=False, ask=False)
        gcs.heartbeat(ready=False, ask=False)
        gcs.m.target_system = 1  # the GCS port hears every vehicle: talk to the agent's
        idle = _collect({"agent": agent, "gcs": gcs}, 1.5)
        # ArduCopter's MAVn_* stream rates are 0 (params.txt, the recording): a client that asks nothing gets
        # heartbeats, on either link (and the loadshare plant's own start-gate announcement before each,
        # NAMED_VALUE_INT LS_RELEASE: one per heartbeat, no stream)
        for who in ("agent", "gcs"):
            assert set(idle[who]) <= {"HEARTBEAT", "STATUSTEXT", "NAMED_VALUE_INT"}, (who, sorted(idle[who]))
            assert len(idle[who]["NAMED_VALUE_INT"]) <= len(idle[who]["HEARTBEAT"]) + 1, (who, dict(idle[who]))
        agent.ask_streams(recorded)
        gcs.mav.request_data_stream_send(1, 1, ml.MAV_DATA_STREAM_POSITION, 4, 1)
        gcs.mav.request_data_stream_send(1, 1, ml.MAV_DATA_STREAM_EXTRA1, 10, 1)
        agent.mav.request_data_stream_send(1, 1, ml.MAV_DATA_STREAM_EXTRA1, 0, 0)  # stop: on the agent's link only
        # each link answers GET_MESSAGE_INTERVAL with its own rate
        ess = ml.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
        assert _get_interval(agent, ess) == round(1e6 / recorded[ess])
        assert _get_interval(gcs, LPN) == 250_000 and _get_interval(agent, LPN) == round(1e6 / recorded[LPN])
        got = _collect({"agent": agent, "gcs": gcs}, 4.0)
    finally:
        agent.close()
        gcs.close()
        assert proc.stop() == 0, proc.log_tail()
    a, g = got["agent"], got["gcs"]
    assert _rate(g["GLOBAL_POSITION_INT"]) == pytest.approx(4.0, rel=0.15)
    assert _rate(g["LOCAL_POSITION_NED"]) == pytest.approx(4.0, rel=0.15)
    assert _rate(g["ATTITUDE"]) == pytest.approx(10.0, rel=0.15)
    assert "ATTITUDE_QUATERNION" not in g  # in no stream group: SET_MESSAGE_INTERVAL only
    assert "ATTITUDE" not in a  # stopped on the agent's link
    for mid in (ATTQ, LPN, GPI):  # the recorded client's rates on the agent's link, not the GCS's
        assert _rate(a[_NAMES[mid]]) == pytest.approx(recorded[mid], rel=0.15), ("agent", _NAMES[mid])
    assert len(a["EXTENDED_SYS_STATE"]) == pytest.approx(4.0 * recorded[ess], abs=2)
    assert "EXTENDED_SYS_STATE" not in g  # in no stream group


# ---------------------------------------------------------------------- one vehicle, no sockets


def _vehicle(dialect: str) -> Vehicle:
    return Vehicle(0, dialect, mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1), 50.0)


def _cmd_long(cmd: int, *p: float):
    q = list(p) + [0.0] * (7 - len(p))
    return ml.MAVLink_command_long_message(1, 1, cmd, 0, *q)


@pytest.mark.parametrize("dialect", ["px4", "ardupilot"])
def test_each_link_starts_from_its_dialects_table(dialect):
    v = _vehicle(dialect)
    table = {"px4": px4.STREAM_RATES_HZ, "ardupilot": ardupilot.STREAM_RATES_HZ}[dialect]
    for link in telemetry.Link:
        want = {m: 1.0 / hz for m, hz in table[link].items()}
        assert v.schedules[link].interval == want
        assert set(want) <= telemetry.STREAMABLE


def test_a_message_interval_changes_only_the_link_it_came_in_on():
    v = _vehicle("px4")
    q = np.array([1.0, 0.0, 0.0, 0.0])
    before = dict(v.schedules[telemetry.Link.OFFBOARD].interval)
    out = v.handle(_cmd_long(ml.MAV_CMD_SET_MESSAGE_INTERVAL, ATTQ, 250_000), 0.0, 0.0, q, telemetry.Link.GCS)
    assert out[0].get_type() == "COMMAND_ACK" and out[0].result == ml.MAV_RESULT_ACCEPTED
    assert v.schedules[telemetry.Link.GCS].interval[ATTQ] == pytest.approx(0.25)
    assert v.schedules[telemetry.Link.OFFBOARD].interval == before
    v.handle(_cmd_long(ml.MAV_CMD_REQUEST_MESSAGE, ml.MAVLINK_MSG_ID_AUTOPILOT_VERSION), 0.0, 0.0, q,
             telemetry.Link.GCS)
    assert v.requested == [(telemetry.Link.GCS, ml.MAVLINK_MSG_ID_AUTOPILOT_VERSION)]


def test_px4_ignores_request_data_stream_and_ardupilot_sets_the_group():
    q = np.array([1.0, 0.0, 0.0, 0.0])
    msg = ml.MAVLink_request_data_stream_message(1, 1, ml.MAV_DATA_STREAM_POSITION, 4, 1)
    p = _vehicle("px4")
    before = {k: dict(s.interval) for k, s in p.schedules.items()}
    p.handle(msg, 0.0, 0.0, q, telemetry.Link.GCS)
    assert {k: s.interval for k, s in p.schedules.items()} == before and p.counters["ignored_msg"] == 1
    a = _vehicle("ardupilot")
    a.handle(msg, 0.0, 0.0, q, telemetry.Link.GCS)
    gcs = a.schedules[telemetry.Link.GCS].interval
    assert gcs[GPI] == pytest.approx(0.25) and gcs[LPN] == pytest.approx(0.25)
    a.handle(ml.MAVLink_request_data_stream_message(1, 1, ml.MAV_DATA_STREAM_ALL, 0, 0), 0.0, 0.0, q,
             telemetry.Link.GCS)
    assert all(gcs[m] is None for ids in ardupilot.DATA_STREAMS.values() for m in ids)
    assert a.schedules[telemetry.Link.OFFBOARD].interval == {ml.MAVLINK_MSG_ID_HEARTBEAT: 1.0}  # untouched
    a.handle(ml.MAVLink_request_data_stream_message(1, 1, ml.MAV_DATA_STREAM_POSITION, 4, 7), 0.0, 0.0, q,
             telemetry.Link.GCS)
    assert a.counters["data_stream_rejected"] == 1
