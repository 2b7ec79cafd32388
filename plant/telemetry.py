"""Telemetry of each simulated AM, built from the plant truth (system contract 2). No I/O.

:func:`am_views` turns the plant state into what every vehicle reports, in MAVLink's
frames; :func:`build` encodes one message of one vehicle with a pymavlink
``MAVLink`` object (encoding only; the caller sends it).

Frames (see ``loadshare.bridge.frames``): the payload attitude q_IB (body FLU →
world NWU) is reported as ``paper_quat_to_mavlink(q_IB)`` (body FRD → world NED);
body rates as ``paper_body_to_frd(ω)``; AM i's position as
``payload.position_ned_m + C_FLIP R(q_IB) r_i`` [m, world NED] and its velocity as
``C_FLIP R(q_IB) (v_i + ω × r_i)`` [m/s, world NED] (true world velocity).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from loadshare.bridge.frames import (
    euler_zyx_from_quat,
    paper_body_to_frd,
    paper_quat_to_mavlink,
    paper_world_to_ned,
    rotate,
)

__all__ = [
    "AmViews",
    "am_views",
    "build",
    "DEFAULT_RATES_HZ",
    "ONE_SHOT",
    "HOME_LAT_DEG",
    "HOME_LON_DEG",
    "HOME_ALT_M",
    "SENSORS",
]

#: Fixed home (PX4 SITL's default Zurich home); the local NED origin.
HOME_LAT_DEG = 47.3977
HOME_LON_DEG = 8.5456
HOME_ALT_M = 488.0
_EARTH_RADIUS_M = 6_378_137.0

# MAV_SYS_STATUS_SENSOR bits: gyro 1, accel 2, mag 4, abs pressure 8, GPS 32,
# vision position 128, AHRS 0x200000, pre-arm check 0x10000000.
SENSORS = 1 | 2 | 4 | 8 | 32 | 128 | 0x200000 | 0x10000000

#: Default stream rates [Hz] per message id (sim time). 0 HEARTBEAT, 1 SYS_STATUS,
#: 2 SYSTEM_TIME, 24 GPS_RAW_INT, 30 ATTITUDE, 31 ATTITUDE_QUATERNION,
#: 32 LOCAL_POSITION_NED, 33 GLOBAL_POSITION_INT, 242 HOME_POSITION, 245 EXTENDED_SYS_STATE.
DEFAULT_RATES_HZ: dict[int, float] = {
    0: 1.0,
    1: 5.0,
    2: 1.0,
    24: 5.0,
    30: 100.0,
    31: 100.0,
    32: 50.0,
    33: 10.0,
    242: 0.5,
    245: 5.0,
}

#: Messages that can be requested once (MAV_CMD_REQUEST_MESSAGE) but are not streamed by default.
ONE_SHOT = {148}


@dataclass
class AmViews:
    """What all n vehicles report at one instant, MAVLink frames.

    Attributes
    ----------
    time_boot_ms : int
        Simulation time [ms].
    q : numpy.ndarray, shape (4,)
        Attitude [w, x, y, z], body FRD → world NED (shared by all AMs).
    rates : numpy.ndarray, shape (3,)
        Body rates [rad/s, body FRD].
    euler : tuple of float
        roll, pitch, yaw [rad], intrinsic ZYX of ``q``.
    pos : numpy.ndarray, shape (n, 3)
        AM positions [m, world NED].
    vel : numpy.ndarray, shape (n, 3)
        AM velocities [m/s, world NED].
    """

    time_boot_ms: int
    q: np.ndarray
    rates: np.ndarray
    euler: tuple[float, float, float]
    pos: np.ndarray
    vel: np.ndarray


def am_views(
    q_ib: np.ndarray, omega: np.ndarray, r: np.ndarray, v: np.ndarray, payload_ned: np.ndarray, time_boot_ms: int
) -> AmViews:
    """Telemetry quantities of all AMs from the truth (contract 2).

    Parameters
    ----------
    q_ib : array_like, shape (4,)
        Payload attitude q_IB, body FLU → world NWU.
    omega : array_like, shape (3,)
        ω [rad/s, body FLU].
    r, v : array_like, shape (n, 3)
        AM positions [m, body FLU, from the true COM] and velocities ṙ_i [m/s, body FLU].
    payload_ned : array_like, shape (3,)
        Payload COM [m, world NED].
    time_boot_ms : int
        Stamp [ms of simulation time].
    """
    q_m = paper_quat_to_mavlink(q_ib)
    pos = np.asarray(payload_ned, dtype=float) + paper_world_to_ned(rotate(q_ib, r))
    vel = paper_world_to_ned(rotate(q_ib, np.asarray(v) + np.cross(omega, r)))
    return AmViews(int(time_boot_ms), q_m, paper_body_to_frd(omega), euler_zyx_from_quat(q_m), pos, vel)


def _latlon(north_m: float, east_m: float) -> tuple[int, int]:
    """Flat-earth lat/lon [degE7] of a local NED point about the home."""
    lat = HOME_LAT_DEG + math.degrees(north_m / _EARTH_RADIUS_M)
    lon = HOME_LON_DEG + math.degrees(east_m / (_EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))))
    return int(round(lat * 1e7)), int(round(lon * 1e7))


def _int16(x: float) -> int:
    """``round(x)`` saturated to int16 (a diverging run must not stop the plant's telemetry)."""
    return max(-32768, min(32767, int(round(x))))


def build(mav, msg_id: int, veh, views: AmViews, i: int, wall_unix_us: int):
    """Encode message ``msg_id`` of vehicle ``i``.

    Parameters
    ----------
    mav : pymavlink MAVLink
        Encoder of vehicle i (srcSystem i+1, srcComponent 1).
    msg_id : int
        MAVLink message id.
    veh : loadshare.plant.vehicle.Vehicle
        Protocol state of vehicle i (mode, armed, dialect).
    views : AmViews
        Current telemetry quantities.
    i : int
        Vehicle index (0-based).
    wall_unix_us : int
        Wall-clock UNIX time [µs] (SYSTEM_TIME, GPS).

    Returns
    -------
    pymavlink message or None
        None if ``msg_id`` is not a message this plant produces.
    """
    t_ms = views.time_boot_ms
    if msg_id == 0:
        return mav.heartbeat_encode(2, veh.autopilot, veh.base_mode(), veh.custom_mode, veh.system_status(), 3)
    if msg_id == 31:
        q, w = views.q, views.rates
        return mav.attitude_quaternion_encode(
            t_ms, float(q[0]), float(q[1]), float(q[2]), float(q[3]), float(w[0]), float(w[1]), float(w[2]), [0.0] * 4
        )
    if msg_id == 32:
        p, u = views.pos[i], views.vel[i]
        return mav.local_position_ned_encode(
            t_ms, float(p[0]), float(p[1]), float(p[2]), float(u[0]), float(u[1]), float(u[2])
        )
    if msg_id == 30:
        (roll, pitch, yaw), w = views.euler, views.rates
        return mav.attitude_encode(t_ms, roll, pitch, yaw, float(w[0]), float(w[1]), float(w[2]))
    if msg_id == 1:
        # ArduPilot reports the geofence healthy (not breached) even when no fence is enabled;
        # MAVProxy announces "fence breach" otherwise
        health = SENSORS | (0x100000 if veh.dialect == "ardupilot" else 0)
        return mav.sys_status_encode(SENSORS, SENSORS, health, 100, 16000, -1, 100, 0, 0, 0, 0, 0, 0)
    if msg_id == 2:
        return mav.system_time_encode(wall_unix_us, t_ms)
    if msg_id == 245:
        return mav.extended_sys_state_encode(0, 2)  # MAV_VTOL_STATE_UNDEFINED, MAV_LANDED_STATE_IN_AIR
    if msg_id == 33:
        p, u = views.pos[i], views.vel[i]
        lat, lon = _latlon(float(p[0]), float(p[1]))
        hdg = int(round(math.degrees(views.euler[2]) * 100)) % 36000
        return mav.global_position_int_encode(
            t_ms, lat, lon, int(round((HOME_ALT_M - p[2]) * 1000)), int(round(-p[2] * 1000)),
            _int16(u[0] * 100), _int16(u[1] * 100), _int16(u[2] * 100), hdg,
        )
    if msg_id == 24:
        p, u = views.pos[i], views.vel[i]
        lat, lon = _latlon(float(p[0]), float(p[1]))
        speed = min(int(round(math.hypot(u[0], u[1]) * 100)), 65534)  # uint16, 65535 = unknown
        cog = int(round(math.degrees(math.atan2(u[1], u[0])) * 100)) % 36000
        return mav.gps_raw_int_encode(
            wall_unix_us, 3, lat, lon, int(round((HOME_ALT_M - p[2]) * 1000)), 80, 120, speed, cog, 12
        )
    if msg_id == 242:
        lat, lon = _latlon(0.0, 0.0)
        return mav.home_position_encode(
            lat, lon, int(HOME_ALT_M * 1000), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, t_ms * 1000
        )
    if msg_id == 148:
        # MAV_PROTOCOL_CAPABILITY: MISSION_FLOAT 1, PARAM_FLOAT 2, MISSION_INT 4, COMMAND_INT 8,
        # SET_POSITION_TARGET_LOCAL_NED 128, MAVLINK2 8192.
        caps = 1 | 2 | 4 | 8 | 128 | 8192
        sw = (1 << 24) | (15 << 16) | (0 << 8) | 255 if veh.dialect == "px4" else (4 << 24) | (5 << 16) | (7 << 8) | 255
        return mav.autopilot_version_encode(
            caps, sw, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, veh.sysid, [0] * 18
        )
    return None
