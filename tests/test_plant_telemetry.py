"""Telemetry packing stays valid when the simulated swarm diverges (no exception, saturated fields)."""


import numpy as np

from loadshare.bridge.mav import mavutil
from loadshare.plant import telemetry
from loadshare.plant.vehicle import Vehicle


def test_diverged_velocity_saturates_instead_of_stopping_the_plant():
    mav = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    veh = Vehicle(0, "px4", mav, 50.0)
    v = np.array([[1e4, -1e4, 5e3]])  # [m/s, body FLU]: far beyond int16 cm/s
    views = telemetry.am_views(np.array([1.0, 0, 0, 0]), np.zeros(3), np.zeros((1, 3)), v, np.array([0, 0, -10.0]), 1000)
    gpi = telemetry.build(mav, 33, veh, views, 0, 0)
    buf = gpi.pack(mav)
    back = mavutil.mavlink.MAVLink(None).parse_char(buf)
    assert (back.vx, back.vy) == (32767, 32767) and back.vz == -32768  # NED: y and z flip sign (C_FLIP)
    gps = telemetry.build(mav, 24, veh, views, 0, 0)
    assert mavutil.mavlink.MAVLink(None).parse_char(gps.pack(mav)).vel == 65534


def test_every_streamable_or_one_shot_message_has_an_encoder_and_no_other():
    mav = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    veh = Vehicle(0, "px4", mav, 50.0)
    views = telemetry.am_views(np.array([1.0, 0, 0, 0]), np.zeros(3), np.zeros((1, 3)), np.zeros((1, 3)),
                               np.array([0, 0, -10.0]), 1000)
    for mid in telemetry.STREAMABLE | telemetry.ONE_SHOT:
        m = telemetry.build(mav, mid, veh, views, 0, 0)
        assert m is not None and m.get_msgId() == mid
    assert telemetry.build(mav, mavutil.mavlink.MAVLINK_MSG_ID_VFR_HUD, veh, views, 0, 0) is None
