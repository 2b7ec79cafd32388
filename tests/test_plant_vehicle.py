"""Unit tests of the plant's protocol state machine and telemetry math (no sockets)."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from loadshare.bridge.autopilots import CopterMode, Px4Mode
from loadshare.bridge.frames import mavlink_quat_to_paper, quat_from_euler_zyx
from loadshare.bridge.mav import mavutil
from loadshare.plant import telemetry
from loadshare.plant.vehicle import MessageSchedule, SetpointError, Vehicle, make_dialect, setpoint_to_body

ml = mavutil.mavlink
IDENT = np.array([1.0, 0.0, 0.0, 0.0])
PX4_FRAMES = make_dialect("px4").frames
AP_FRAMES = make_dialect("ardupilot").frames
FRAMES = {"px4": PX4_FRAMES, "ardupilot": AP_FRAMES}


def _client():
    return ml.MAVLink(None, srcSystem=250, srcComponent=190)


def _decode(msg):
    """Round-trip through the wire format (as a client would see it)."""
    mav = ml.MAVLink(None, 250, 190)
    return mav.decode(bytearray(msg.pack(mav)))


def _veh(dialect="px4"):
    """A vehicle past its (short) boot: armable, sim time still at 0 and the wall clock at 0."""
    v = Vehicle(0, dialect, ml.MAVLink(None, srcSystem=1, srcComponent=1), 50.0)
    v.tick(0.0, -v.ap.timeline.ready_s)
    v.tick(0.0, 0.0)
    assert v.position_ready and not v.booting
    return v


def _cmd(cmd, *p, ts=1, tc=1):
    p = list(p) + [0.0] * (7 - len(p))
    m = _client().command_long_encode(ts, tc, cmd, 0, *p)
    return _decode(m)


def _sp(vx, vy, vz, frame=1, mask=1479, stamp=0):
    return _decode(_client().set_position_target_local_ned_encode(stamp, 1, 1, frame, mask, 0, 0, 0, vx, vy, vz, 0, 0, 0, 0, 0))


def _acks(out):
    return [m for m in out if m.get_type() == "COMMAND_ACK"]


def test_setpoint_mapping_ned_body_heading_frd():
    # yaw +90 deg (facing east) in MAVLink = paper q about -z
    q_east = mavlink_quat_to_paper(quat_from_euler_zyx(0.0, 0.0, math.pi / 2))
    # frame 1: north velocity expressed in body FLU of an east-facing payload -> body right = -y_FLU
    u = setpoint_to_body(1, 1479, (1.0, 0.0, 0.0), q_east, PX4_FRAMES, 50.0)
    np.testing.assert_allclose(u, [0.0, 1.0, 0.0], atol=1e-12)  # north = left of an east-facing body
    # frame 8: forward -> body +x whatever the heading
    u = setpoint_to_body(8, 1479, (1.0, 0.0, 0.0), q_east, PX4_FRAMES, 50.0)
    np.testing.assert_allclose(u, [1.0, 0.0, 0.0], atol=1e-12)
    # frame 8 keeps vz down (world), frame 12 is full attitude FRD
    q_roll = mavlink_quat_to_paper(quat_from_euler_zyx(math.radians(30), 0.0, 0.0))
    u8 = setpoint_to_body(8, 1479, (0.0, 0.0, 1.0), q_roll, PX4_FRAMES, 50.0)
    np.testing.assert_allclose(u8, [0.0, -math.sin(math.radians(30)), -math.cos(math.radians(30))], atol=1e-12)
    u12 = setpoint_to_body(12, 1479, (0.0, 0.0, 1.0), q_roll, PX4_FRAMES, 50.0)
    np.testing.assert_allclose(u12, [0.0, 0.0, -1.0], atol=1e-12)


@pytest.mark.parametrize(
    "frame,mask,vel,dialect",
    [
        (1, 1479, (math.nan, 0, 0), "px4"),
        (1, 1479, (math.inf, 0, 0), "px4"),
        (1, 1479, (1e6, 0, 0), "ardupilot"),
        (1, 0b110111111000, (0, 0, 0), "px4"),  # position setpoint
        (12, 1479, (1, 0, 0), "ardupilot"),
        (20, 1479, (1, 0, 0), "px4"),
    ],
)
def test_setpoint_refusals(frame, mask, vel, dialect):
    with pytest.raises(SetpointError):
        setpoint_to_body(frame, mask, vel, IDENT, FRAMES[dialect], 50.0)


def test_force_bit_tolerated_when_accels_ignored():
    u = setpoint_to_body(8, 4039, (1.0, 0.0, 0.0), IDENT, AP_FRAMES, 50.0)
    np.testing.assert_allclose(u, [1.0, 0.0, 0.0])


def test_px4_offboard_needs_stream_and_loss_goes_to_hold():
    v = _veh("px4")
    out = v.handle(_cmd(176, 1, 6, 0), 0.0, 0.0, IDENT)
    assert _acks(out)[0].result == 1 and v.custom_mode == Px4Mode.HOLD
    assert any(m.get_type() == "STATUSTEXT" for m in out)
    v.handle(_sp(1, 0, 0), 0.0, 0.0, IDENT)
    v.handle(_sp(1, 0, 0), 0.05, 0.05, IDENT)
    assert _acks(v.handle(_cmd(176, 129, 6, 0), 0.05, 0.1, IDENT))[0].result == 0
    assert v.custom_mode == Px4Mode.OFFBOARD
    v.handle(_cmd(400, 1, math.nan, math.nan), 0.05, 0.1, IDENT)
    assert v.active
    np.testing.assert_allclose(v.u_applied(IDENT), [1.0, 0.0, 0.0])
    assert v.tick(1.04, 0.2) == [] and v.offboard
    out = v.tick(1.06, 0.2)
    assert v.custom_mode == Px4Mode.HOLD and out and out[0].get_type() == "STATUSTEXT"
    np.testing.assert_allclose(v.u_applied(IDENT), 0.0)


def test_ardupilot_guided_timeout_stops_and_stays_guided():
    v = _veh("ardupilot")
    assert _acks(v.handle(_cmd(176, 1, 4), 0.0, 0.0, IDENT))[0].result == 0
    v.handle(_cmd(400, 1), 0.0, 0.0, IDENT)
    v.handle(_sp(0, 1, 0), 1.0, 1.0, IDENT)
    np.testing.assert_allclose(v.u_applied(IDENT), [0.0, -1.0, 0.0])  # east = -y body FLU at identity
    v.tick(3.99, 4.0)
    assert np.any(v.u_applied(IDENT))
    v.tick(4.01, 4.0)
    assert v.custom_mode == CopterMode.GUIDED and not np.any(v.u_applied(IDENT))


def test_commands_results_and_targets():
    v = _veh("ardupilot")
    assert _acks(v.handle(_cmd(22, 0, 0, 0, 0, 0, 0, 10), 0, 0, IDENT))[0].result == 4
    assert _acks(v.handle(_cmd(21), 0, 0, IDENT))[0].result == 2
    assert (_acks(v.handle(_cmd(176, 1, CopterMode.BRAKE), 0, 0, IDENT))[0].result == 0
            and v.custom_mode == CopterMode.BRAKE)
    assert _acks(v.handle(_cmd(31337), 0, 0, IDENT))[0].result == 3
    ack = _acks(v.handle(_cmd(400, 1, 2989), 0, 0, IDENT))[0]
    assert ack.result == 0 and (ack.target_system, ack.target_component) == (250, 190)
    assert v.handle(_cmd(400, 0, ts=7), 0, 0, IDENT) == [] and v.armed
    assert v.handle(_cmd(400, 0, tc=5), 0, 0, IDENT) == [] and v.counters["wrong_target"] == 2
    p = _veh("px4")
    out = p.handle(_cmd(22, math.nan, 0, 0, math.nan, math.nan, math.nan, math.nan), 0, 0, IDENT)
    assert _acks(out)[0].result == 0 and p.custom_mode == Px4Mode.HOLD
    texts = [_decode(m).text for m in out if m.get_type() == "STATUSTEXT"]
    assert any("Already higher" in t for t in texts), texts


def test_params_px4_int_bytewise_and_readonly():
    v = _veh("px4")
    vals = [_decode(m) for m in v.handle(_decode(_client().param_request_list_encode(1, 1)), 0, 0, IDENT)]
    names = {m.param_id: m for m in vals}
    assert names["COM_OF_LOSS_T"].param_value == pytest.approx(1.0)
    sysid = names["MAV_SYS_ID"]
    assert struct.unpack("<i", struct.pack("<f", sysid.param_value))[0] == 1
    out = v.handle(_decode(_client().param_set_encode(1, 1, b"COM_OF_LOSS_T", 0.3, 9)), 0, 0, IDENT)
    assert v.params["COM_OF_LOSS_T"].value == pytest.approx(0.3) and out[-1].get_type() == "PARAM_VALUE"
    v.handle(_decode(_client().param_set_encode(1, 1, b"MAV_SYS_ID", 5.0, 6)), 0, 0, IDENT)
    assert v.params["MAV_SYS_ID"].value == 1 and v.counters["param_readonly"] == 1


def test_schedule_interval_default_and_stop():
    s = MessageSchedule({31: 100.0})
    assert sum(len(s.due(k * 0.01)) for k in range(100)) == 100
    s.set_interval(31, 50_000, 1.0)
    assert sum(len(s.due(1.0 + k * 0.01)) for k in range(100)) == 20
    s.set_interval(31, -1, 2.0)
    assert sum(len(s.due(2.0 + k * 0.01)) for k in range(100)) == 0
    s.set_interval(31, 0, 3.0)
    assert sum(len(s.due(3.0 + k * 0.01)) for k in range(100)) == 100


def _due_by_the_rule(interval: dict, next_due: dict, now: float, tol: float = 1e-9) -> list[int]:
    """MessageSchedule.due's rule over every stream, as written before the schedule kept its running streams."""
    out = []
    for m, period in interval.items():
        if period is None:
            continue
        if now + tol >= next_due[m]:
            out.append(m)
            nd = next_due[m] + period
            next_due[m] = now + period if nd <= now + tol else nd
    return out


def test_schedule_due_skips_nothing_and_keeps_the_order():
    """Mixed rates, streams stopped, started and added while it runs: the same ids in the same order at every
    tick as the plain rule over all streams (the schedule answers a tick with nothing due at once)."""
    s = MessageSchedule({0: 1.0, 1: 5.0, 30: 15.0, 31: 100.0, 32: 0.5, 242: 0.0})
    interval, next_due = dict(s.interval), dict(s.next_due)
    changes = {37: (31, -1), 80: (33, 25_000), 120: (31, 0), 150: (242, 1_000_000), 171: (1, -1), 230: (30, 7_000)}
    seen = 0
    for k in range(400):
        now = k * 0.01
        if k in changes:
            mid, us = changes[k]
            assert s.set_interval(mid, us, now)
            interval[mid] = s.defaults.get(mid) if us == 0 else None if us == -1 else us * 1e-6
            next_due[mid] = now
        expected = _due_by_the_rule(interval, next_due, now)
        assert s.due(now) == expected, (k, expected)
        seen += len(expected)
    assert s.next_due == next_due and seen > 400


def test_telemetry_views_signs():
    # 30 deg roll about body x: quaternion [cos15, sin15, 0, 0] in both conventions, roll +30 deg
    q = np.array([math.cos(math.radians(15)), math.sin(math.radians(15)), 0.0, 0.0])
    r = np.array([[1.0, 2.0, 0.0]])
    views = telemetry.am_views(q, np.array([0.1, 0.2, 0.3]), r, np.zeros((1, 3)), np.array([0.0, 0.0, -10.0]), 0)
    assert views.euler[0] == pytest.approx(math.radians(30))
    np.testing.assert_allclose(views.rates, [0.1, -0.2, -0.3])
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    # body left 2 m rolled right-wing-down by 30 deg: NED y = -2 cos30, z = -10 - 2 sin30
    np.testing.assert_allclose(views.pos[0], [1.0, -2.0 * c, -10.0 - 2.0 * s], atol=1e-12)


def _veh_response(dialect, response, **kw):
    v = Vehicle(0, dialect, ml.MAVLink(None, srcSystem=1, srcComponent=1), 50.0, response=response, **kw)
    v.tick(0.0, -v.ap.timeline.ready_s)
    v.tick(0.0, 0.0)
    return v


@pytest.mark.parametrize("dialect", ["px4", "ardupilot"])
def test_on_active_hears_every_change_of_active_once(dialect):
    """The server's clock learns of a vehicle's activity from ``on_active`` alone (it no longer asks per step):
    armed in OFFBOARD/GUIDED → True, out of that mode or disarmed → False, nothing for a repeated command."""
    v = _veh(dialect)
    heard = []
    v.on_active = heard.append
    offboard = (1, 6, 0) if dialect == "px4" else (1, 4)
    hold = (1, 4, 3) if dialect == "px4" else (1, 5)  # PX4 AUTO.LOITER (Hold), ArduCopter LOITER
    v.handle(_sp(0, 0, 0), 0.0, 0.0, IDENT)
    assert _acks(v.handle(_cmd(400, 1), 0.0, 0.0, IDENT))[0].result == 0 and heard == []  # armed, not offboard
    for _ in range(2):
        assert _acks(v.handle(_cmd(176, *offboard), 0.0, 0.0, IDENT))[0].result == 0
    assert heard == [True] and v.active and v.offboard
    assert _acks(v.handle(_cmd(176, *hold), 0.0, 0.0, IDENT))[0].result == 0
    assert heard == [True, False] and not v.active and not v.offboard
    v.handle(_sp(0, 0, 0), 0.0, 0.0, IDENT)
    assert _acks(v.handle(_cmd(176, *offboard), 0.0, 0.0, IDENT))[0].result == 0
    assert _acks(v.handle(_cmd(400, 0, 21196), 0.0, 0.0, IDENT))[0].result == 0  # forced disarm in the air
    assert heard == [True, False, True, False] and v.offboard and not v.active and not v.armed


def _fly_offboard(v, vel_ned):
    """Into OFFBOARD / GUIDED, armed, with one setpoint (world NED) held."""
    v.handle(_sp(*vel_ned), 0.0, 0.0, IDENT)
    mode = (1, 6, 0) if v.dialect == "px4" else (1, 4)
    assert _acks(v.handle(_cmd(176, *mode), 0.0, 0.0, IDENT))[0].result == 0
    assert _acks(v.handle(_cmd(400, 1), 0.0, 0.0, IDENT))[0].result == 0
    v.handle(_sp(*vel_ned), 0.0, 0.0, IDENT)


@pytest.mark.parametrize("dialect", ["px4", "ardupilot"])
def test_flown_ideal_is_the_setpoint_and_autopilot_is_the_model(dialect):
    ideal, real = _veh_response(dialect, "ideal"), _veh_response(dialect, "autopilot")
    for v in (ideal, real):
        _fly_offboard(v, (20.0, 0.0, 0.0))
    assert ideal.motion is None and real.motion is not None
    # NED north 20 m/s = body FLU +x at identity
    mean, end = ideal.flown(IDENT, 0.01)
    np.testing.assert_array_equal(mean, ideal.u_applied(IDENT))
    np.testing.assert_array_equal(end, ideal.u_applied(IDENT))
    flown = np.array([real.flown(IDENT, 0.05) for _ in range(300)])[:, :, 0]  # 15 s: (mean, end) north
    assert flown[0, 1] < 0.1 and 9.5 < flown[-1, 1] < 10.5  # lagged, capped at the stack's ~10 m/s
    assert np.all(flown[1:, 0] >= flown[:-1, 1] - 1e-9) and np.all(flown[1:, 0] <= flown[1:, 1] + 1e-9)  # mean between the ends
    assert real.moving(IDENT)
    # setpoints stop (zero): the model brakes over seconds, the vehicle keeps moving meanwhile
    real.handle(_sp(0, 0, 0), 0.0, 0.0, IDENT)
    assert not np.any(real.u_applied(IDENT)) and real.flown(IDENT, 0.05)[0][0] > 9.0 and real.moving(IDENT)
    # disarmed: at rest, the model too
    real.handle(_cmd(400, 0), 0.0, 0.0, IDENT)
    assert not np.any(np.array(real.flown(IDENT, 0.05))) and not real.moving(IDENT)


@pytest.mark.parametrize("dialect, name, default, new", [("px4", "MPC_XY_VEL_MAX", 12.0, 4.0),
                                                         ("ardupilot", "WPNAV_ACCEL", 250.0, 120.0)])
def test_motion_params_listed_and_set_in_flight(dialect, name, default, new):
    v = _veh_response(dialect, "autopilot")
    vals = {m.param_id: m for m in (_decode(m) for m in v.handle(_decode(_client().param_request_list_encode(1, 1)), 0, 0, IDENT))}
    assert vals[name].param_value == pytest.approx(default) and vals[name].param_type == ml.MAV_PARAM_TYPE_REAL32
    assert len(vals) == len(v.params) and vals[name].param_count == len(v.params)
    _fly_offboard(v, (20.0, 0.0, 0.0))
    out = v.handle(_decode(_client().param_set_encode(1, 1, name.encode(), new, 9)), 0, 0, IDENT)
    assert out[-1].get_type() == "PARAM_VALUE" and _decode(out[-1]).param_value == pytest.approx(new)
    assert getattr(v.motion.params, name) == pytest.approx(new) and v.params[name].value == pytest.approx(new)
    # refused values: the same PARAM_VALUE answer with the value kept, nothing changed
    out = v.handle(_decode(_client().param_set_encode(1, 1, name.encode(), -5.0, 9)), 0, 0, IDENT)
    assert _decode(out[-1]).param_value == pytest.approx(new) and v.counters["param_invalid"] == 1
    assert getattr(v.motion.params, name) == pytest.approx(new)


def test_motion_param_changes_the_flight_and_int16_angle_max():
    v = _veh_response("px4", "autopilot", motion_params={"MPC_XY_VEL_MAX": 3.0})
    assert v.params["MPC_XY_VEL_MAX"].value == 3.0
    _fly_offboard(v, (20.0, 0.0, 0.0))
    flown = [v.flown(IDENT, 0.05)[1][0] for _ in range(600)]
    assert flown[-1] == pytest.approx(3.0, rel=0.03)
    a = _veh_response("ardupilot", "autopilot")
    m = _decode(a.handle(_decode(_client().param_request_read_encode(1, 1, b"ANGLE_MAX", -1)), 0, 0, IDENT)[0])
    assert m.param_type == ml.MAV_PARAM_TYPE_INT16 and m.param_value == 3000.0
    a.handle(_decode(_client().param_set_encode(1, 1, b"ANGLE_MAX", 2000.0, ml.MAV_PARAM_TYPE_INT16)), 0, 0, IDENT)
    assert a.motion.params.ANGLE_MAX == 2000.0


def test_ideal_vehicle_lists_the_motion_params_not_honoured():
    v = _veh_response("px4", "ideal")
    assert not v.params["MPC_XY_VEL_MAX"].honoured and v.params["COM_OF_LOSS_T"].honoured
    v.handle(_decode(_client().param_set_encode(1, 1, b"MPC_XY_VEL_MAX", 2.0, 9)), 0, 0, IDENT)
    assert v.params["MPC_XY_VEL_MAX"].value == 2.0
    _fly_offboard(v, (20.0, 0.0, 0.0))
    np.testing.assert_allclose(np.array(v.flown(IDENT, 0.01)), [[20.0, 0.0, 0.0]] * 2)
