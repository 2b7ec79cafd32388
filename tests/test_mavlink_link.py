"""MavlinkLink and CommandSender: unit tests and one real-UDP exchange with a pymavlink peer."""

from __future__ import annotations

import math
import select
import socket
import time

import numpy as np
import pytest
from blocking import poll, wait_heartbeat

from loadshare.bridge.autopilots import CopterMode, Px4Mode
from loadshare.bridge.mav import mavutil, result_name
from loadshare.bridge.mavlink_link import (
    COMMAND_RETRIES,
    CommandSender,
    LinkError,
    MavlinkLink,
    geodetic_to_ned,
)
from loadshare.tools.pytest_plugin import free_port_block

ml = mavutil.mavlink


def test_command_is_retransmitted_with_incremented_confirmation_then_times_out():
    wire = []
    cs = CommandSender(lambda cmd, conf, params: wire.append((cmd, conf, params)))
    pc = cs.start("arm", 400, (1,), now=0.0)
    assert wire == [(400, 0, (1.0, 0, 0, 0, 0, 0, 0))]
    timed_out = []
    for k in range(1, 30):
        timed_out += cs.tick(k * 0.1)
    assert [c for _, c, _ in wire] == list(range(COMMAND_RETRIES + 1))  # 4 transmissions
    assert timed_out == [pc] and pc.result == -1 and result_name(pc.result) == "TIMEOUT"
    assert 400 not in cs.pending


def test_ack_finishes_only_its_command_and_in_progress_extends_the_wait():
    wire = []
    cs = CommandSender(lambda cmd, conf, params: wire.append(cmd))
    pc = cs.start("mode", 176, (1, 4), now=0.0)
    assert cs.on_ack(400, 0, 0.1) is None and not pc.done  # other command id
    assert cs.on_ack(176, ml.MAV_RESULT_IN_PROGRESS, 0.2) is None
    assert cs.tick(1.0) == [] and len(wire) == 1  # no retransmission while in progress
    done = cs.on_ack(176, ml.MAV_RESULT_DENIED, 2.0)
    assert done is pc and pc.result == ml.MAV_RESULT_DENIED and not pc.accepted
    assert result_name(pc.result) == "DENIED"


def test_geodetic_to_ned_small_offsets():
    ref = (47.397742, 8.545594, 488.0)
    p = geodetic_to_ned(47.397742 + 1e-4, 8.545594 + 1e-4, 498.0, ref)
    assert p[0] == pytest.approx(11.132, abs=1e-3)
    assert p[1] == pytest.approx(11.132 * math.cos(math.radians(47.397742)), abs=1e-3)
    assert p[2] == pytest.approx(-10.0)
    np.testing.assert_allclose(geodetic_to_ned(*ref, ref), 0.0)


def test_link_over_udp_with_a_pymavlink_vehicle():
    port = free_port_block(1)
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", 3)
    veh = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=3, source_component=1)
    other = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=4, source_component=1)
    try:
        link.start_heartbeat(0.2)
        # another system's traffic on the same port is ignored
        other.mav.heartbeat_send(2, ml.MAV_AUTOPILOT_ARDUPILOTMEGA, 1, CopterMode.GUIDED, 3)
        veh.mav.heartbeat_send(2, ml.MAV_AUTOPILOT_PX4, 1 | 128, Px4Mode.OFFBOARD, 4)
        assert wait_heartbeat(link, 5.0) == "px4"
        assert link.view.armed and link.view.custom_mode == Px4Mode.OFFBOARD
        veh.mav.local_position_ned_send(120, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3)
        veh.mav.attitude_quaternion_send(120, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3)
        veh.mav.extended_sys_state_send(0, 2)
        veh.mav.statustext_send(4, b"PreArm: test")
        other.mav.attitude_quaternion_send(999, 0.0, 1.0, 0.0, 0.0, 0, 0, 0)
        end = time.monotonic() + 5
        while link.view.landed_state is None and time.monotonic() < end:
            poll(link, 0.05)
        v = link.view
        assert v.attitude.time_boot_ms == 120 and v.local.time_boot_ms == 120
        np.testing.assert_allclose(v.local.position_ned_m, [1, 2, -3])
        np.testing.assert_allclose(v.attitude.rates_frd, [0.1, 0.2, 0.3], rtol=1e-6)
        assert v.landed_state == 2 and list(v.statustexts) == [(4, "PreArm: test")]

        link.send_velocity(120, np.array([0.5, -0.25, 0.125]))
        link.request_interval(ml.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 50.0)
        got = {}
        end = time.monotonic() + 5
        while len(got) < 3 and time.monotonic() < end:
            poll(link, 0.0)  # the heartbeat is a timer of the link, served by poll (no thread)
            m = veh.recv_match(blocking=True, timeout=0.2)
            if m is not None and m.get_type() in ("SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG", "HEARTBEAT"):
                got[m.get_type()] = m
        sp, cmd, hb = got["SET_POSITION_TARGET_LOCAL_NED"], got["COMMAND_LONG"], got["HEARTBEAT"]
        assert (sp.get_srcSystem(), sp.get_srcComponent()) == (3, 191)
        assert (sp.target_system, sp.target_component, sp.coordinate_frame, sp.type_mask) == (3, 1, 1, 1479)
        assert (sp.vx, sp.vy, sp.vz, sp.yaw_rate, sp.time_boot_ms) == (0.5, -0.25, 0.125, 0.0, 120)
        assert (cmd.command, cmd.param1, cmd.param2, cmd.confirmation) == (511, 31, 20000, 0)
        assert (hb.type, hb.autopilot) == (ml.MAV_TYPE_ONBOARD_CONTROLLER, ml.MAV_AUTOPILOT_INVALID)
        veh.mav.command_ack_send(511, 0, 0, 0, 3, 191)
        end = time.monotonic() + 5
        done = []
        while not done and time.monotonic() < end:
            poll(link, 0.05)
            done = link.take_finished()
        assert done and done[0].accepted
    finally:
        link.close()
        veh.close()
        other.close()


def test_wait_heartbeat_times_out_with_a_clear_error():
    link = MavlinkLink(f"udpin:127.0.0.1:{free_port_block(1)}", 1)
    try:
        with pytest.raises(LinkError, match="no HEARTBEAT from vehicle sysid 1 comp 1"):
            wait_heartbeat(link, 0.3)
    finally:
        link.close()


def test_bad_connection_string_is_a_link_error():
    with pytest.raises(LinkError, match="cannot open MAVLink connection"):
        MavlinkLink("udpin:127.0.0.1:notaport", 1)


def test_one_read_takes_every_queued_datagram_and_a_flush_reaches_every_sender():
    """The agent's udpin link reads its socket itself: one read() takes every datagram queued (FIONREAD
    says when none is left), an empty datagram loses nothing behind it, and the held frames go out at
    the flush to every address heard from, as pymavlink's mavudp would send them."""
    port = free_port_block(1)
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", 3, batch_sends=True)
    veh = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=3, source_component=1)
    other = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=4, source_component=1)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        veh.mav.heartbeat_send(2, ml.MAV_AUTOPILOT_PX4, 1, Px4Mode.OFFBOARD, 4)  # one datagram per message
        veh.mav.local_position_ned_send(120, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3)
        veh.mav.attitude_quaternion_send(120, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3)
        other.mav.heartbeat_send(2, ml.MAV_AUTOPILOT_PX4, 1, Px4Mode.OFFBOARD, 4)  # another system: ignored
        assert select.select([link.fileno()], [], [], 2.0)[0]
        assert link.read() is True  # loopback: all four are queued before the first is read
        assert link.counters["rx"] == 3, f"expected the vehicle's 3 messages in one read, got {link.counters}"
        assert link.view.custom_mode == Px4Mode.OFFBOARD and link.view.local.time_boot_ms == 120
        assert link.read() is False and link.counters["rx"] == 3  # nothing left

        raw.sendto(b"", ("127.0.0.1", port))
        veh.mav.local_position_ned_send(130, 4.0, 5.0, -6.0, 0.0, 0.0, 0.0)
        for _ in range(3):  # the empty datagram ends one read; the socket stays readable for the next
            if link.view.local.time_boot_ms == 130:
                break
            assert select.select([link.fileno()], [], [], 2.0)[0], "a datagram behind an empty one was lost"
            link.read()
        assert link.view.local.time_boot_ms == 130

        link.send_velocity(120, np.array([0.5, -0.25, 0.125]))
        assert veh.recv_match(type="SET_POSITION_TARGET_LOCAL_NED", blocking=True, timeout=0.2) is None  # held
        link.flush()
        for peer in (veh, other):
            sp = peer.recv_match(type="SET_POSITION_TARGET_LOCAL_NED", blocking=True, timeout=2.0)
            assert sp is not None and (sp.time_boot_ms, sp.vx, sp.vy, sp.vz) == (120, 0.5, -0.25, 0.125)
    finally:
        link.close()
        veh.close()
        other.close()
        raw.close()
