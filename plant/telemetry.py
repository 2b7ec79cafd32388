"""Telemetry of each simulated AM, built from the plant truth (system contract 2). No I/O.

:func:`am_views` turns the plant state into what every vehicle reports, in MAVLink's
frames; :func:`build` encodes one message of one vehicle with a pymavlink
``MAVLink`` object (encoding only; the caller sends it). Which messages exist, which form a
control step's sample and which are one-shot is the telemetry table's
(:mod:`loadshare.bridge.telemetry_table`); this module attaches one encoder per table row, keyed by
the same ids, and refuses to import when a row has no encoder or an encoder no row.

Frames (see ``loadshare.bridge.frames``): the payload attitude q_IB (body FLU →
world NWU) is reported as ``paper_quat_to_mavlink(q_IB)`` (body FRD → world NED);
body rates as ``paper_body_to_frd(ω)``; AM i's position as
``payload.position_ned_m + C_FLIP R(q_IB) r_i`` [m, world NED] and its velocity as
``C_FLIP R(q_IB) (v_i + ω × r_i)`` [m/s, world NED] (true world velocity).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from loadshare.bridge.frames import (
    euler_zyx_from_quat,
    paper_body_to_frd,
    paper_quat_to_mavlink,
    paper_world_to_ned,
    rotate,
)
from loadshare.bridge.mav import mavlink
from loadshare.bridge.scenario import HOME_ALT_M, HOME_LAT_DEG, HOME_LON_DEG
from loadshare.bridge.telemetry_table import BY_ID, ONE_SHOT, SAMPLE_MESSAGES, STREAMABLE

__all__ = [
    "AmViews",
    "am_views",
    "build",
    "Link",
    "STREAMABLE",
    "SAMPLE_MESSAGES",
    "ONE_SHOT",
    "SENSORS",
]

_EARTH_RADIUS_M = 6_378_137.0
_ML = mavlink

#: SYS_STATUS sensors present and enabled: gyro, accel, mag, baro, GPS, vision position,
#: AHRS, pre-arm check. Health drops GPS and PREARM_CHECK while the autopilot's position
#: estimate is not ready / arming would fail, and AHRS until its attitude estimate is.
SENSORS = (
    _ML.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | _ML.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | _ML.MAV_SYS_STATUS_SENSOR_3D_MAG
    | _ML.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | _ML.MAV_SYS_STATUS_SENSOR_GPS
    | _ML.MAV_SYS_STATUS_SENSOR_VISION_POSITION
    | _ML.MAV_SYS_STATUS_AHRS
    | _ML.MAV_SYS_STATUS_PREARM_CHECK
)


class Link(enum.StrEnum):
    """The MAVLink links of one vehicle, each with its own stream set and rates (PX4 SITL runs one
    MAVLink instance per link; the dialect gives each link's default rates)."""

    OFFBOARD = "offboard"
    """To the vehicle's offboard client (the agent: offboard_port(i)) and every other address heard from."""
    GCS = "gcs"
    """To the ground station port (network.gcs_port, 14550; none when 0)."""


#: AUTOPILOT_VERSION capabilities: MISSION_FLOAT, PARAM_FLOAT, MISSION_INT, COMMAND_INT,
#: SET_POSITION_TARGET_LOCAL_NED, MAVLINK2.
_CAPABILITIES = (
    _ML.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | _ML.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | _ML.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | _ML.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | _ML.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | _ML.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)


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
    pos : numpy.ndarray, shape (n, 3)
        AM positions [m, world NED].
    vel : numpy.ndarray, shape (n, 3)
        AM velocities [m/s, world NED].
    shared : dict
        Messages whose fields are the same for every vehicle at this instant (the payload's attitude and
        rates), by message id: encoded once, sent by every vehicle (each packs it with its own header).
    """

    time_boot_ms: int
    q: np.ndarray
    rates: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    shared: dict = field(default_factory=dict)

    @cached_property
    def euler(self) -> tuple[float, float, float]:
        """roll, pitch, yaw [rad], intrinsic ZYX of ``q`` (computed once, when a message needs it)."""
        return euler_zyx_from_quat(self.q)

    @cached_property
    def pos_rows(self) -> list[list[float]]:
        """:attr:`pos` as Python floats, one row per AM (converted once for all vehicles)."""
        return self.pos.tolist()

    @cached_property
    def vel_rows(self) -> list[list[float]]:
        """:attr:`vel` as Python floats, one row per AM."""
        return self.vel.tolist()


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
    wx, wy, wz = (float(x) for x in omega)
    # ω × r_i for every row as one product with the cross-product matrix (np.cross costs ~17 µs)
    w_cross_t = np.array(((0.0, wz, -wy), (-wz, 0.0, wx), (wy, -wx, 0.0)))
    vel = paper_world_to_ned(rotate(q_ib, np.asarray(v) + np.asarray(r, dtype=float) @ w_cross_t))
    return AmViews(int(time_boot_ms), q_m, paper_body_to_frd(omega), pos, vel)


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
        Protocol state of vehicle i (mode, armed, landed state, readiness, dialect).
    views : AmViews
        Current telemetry quantities.
    i : int
        Vehicle index (0-based).
    wall_unix_us : int
        Wall-clock UNIX time [µs] (SYSTEM_TIME, GPS).

    Returns
    -------
    pymavlink message or None
        None if ``msg_id`` is not a message this plant produces. A message whose fields are the same for
        every vehicle (ATTITUDE_QUATERNION, ATTITUDE: the payload's attitude) is one object per ``views``
        (:attr:`AmViews.shared`), to be sent at once: ``mav.send`` packs it with each vehicle's header.
    """
    encode = _ENCODERS.get(msg_id)
    return encode(mav, veh, views, i, wall_unix_us) if encode is not None else None


def _heartbeat(mav, veh, views, i, wall_us):
    return mav.heartbeat_encode(
        _ML.MAV_TYPE_QUADROTOR, veh.autopilot, veh.base_mode(), veh.custom_mode, veh.system_status, 3
    )


def _attitude_quaternion(mav, veh, views, i, wall_us):
    m = views.shared.get(_ATTITUDE_QUATERNION)  # the payload's attitude: the same for every AM
    if m is None:
        q, w = views.q, views.rates
        m = views.shared[_ATTITUDE_QUATERNION] = mav.attitude_quaternion_encode(
            views.time_boot_ms, float(q[0]), float(q[1]), float(q[2]), float(q[3]), float(w[0]), float(w[1]),
            float(w[2]), [0.0] * 4,
        )
    return m


def _local_position_ned(mav, veh, views, i, wall_us):
    p, u = views.pos_rows[i], views.vel_rows[i]
    return mav.local_position_ned_encode(views.time_boot_ms, p[0], p[1], p[2], u[0], u[1], u[2])


def _attitude(mav, veh, views, i, wall_us):
    m = views.shared.get(_ATTITUDE)
    if m is None:
        (roll, pitch, yaw), w = views.euler, views.rates
        m = views.shared[_ATTITUDE] = mav.attitude_encode(
            views.time_boot_ms, roll, pitch, yaw, float(w[0]), float(w[1]), float(w[2]))
    return m


def _sys_status(mav, veh, views, i, wall_us):
    health = SENSORS | veh.ap.sys_status_extra_health
    if not veh.position_ready:
        health &= ~_ML.MAV_SYS_STATUS_SENSOR_GPS
    if not veh.attitude_ready:
        health &= ~_ML.MAV_SYS_STATUS_AHRS
    if not veh.armable:
        health &= ~_ML.MAV_SYS_STATUS_PREARM_CHECK
    return mav.sys_status_encode(SENSORS, SENSORS, health, 100, 16000, -1, 100, 0, 0, 0, 0, 0, 0)


def _system_time(mav, veh, views, i, wall_us):
    return mav.system_time_encode(wall_us, views.time_boot_ms)


def _extended_sys_state(mav, veh, views, i, wall_us):
    return mav.extended_sys_state_encode(veh.ap.vtol_state, veh.landed_state)


def _global_position_int(mav, veh, views, i, wall_us):
    p, u = views.pos[i], views.vel[i]
    lat, lon = _latlon(float(p[0]), float(p[1]))
    hdg = int(round(math.degrees(views.euler[2]) * 100)) % 36000
    return mav.global_position_int_encode(
        views.time_boot_ms, lat, lon, int(round((HOME_ALT_M - p[2]) * 1000)), int(round(-p[2] * 1000)),
        _int16(u[0] * 100), _int16(u[1] * 100), _int16(u[2] * 100), hdg,
    )


def _gps_raw_int(mav, veh, views, i, wall_us):
    p, u = views.pos[i], views.vel[i]
    lat, lon = _latlon(float(p[0]), float(p[1]))
    speed = min(int(round(math.hypot(u[0], u[1]) * 100)), 65534)  # uint16, 65535 = unknown
    cog = int(round(math.degrees(math.atan2(u[1], u[0])) * 100)) % 36000
    fix, sats = (_ML.GPS_FIX_TYPE_3D_FIX, 12) if veh.position_ready else (_ML.GPS_FIX_TYPE_NO_GPS, 0)
    return mav.gps_raw_int_encode(
        wall_us, fix, lat, lon, int(round((HOME_ALT_M - p[2]) * 1000)), 80, 120, speed, cog, sats
    )


def _home_position(mav, veh, views, i, wall_us):
    lat, lon = _latlon(0.0, 0.0)
    return mav.home_position_encode(
        lat, lon, int(HOME_ALT_M * 1000), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, views.time_boot_ms * 1000
    )


def _autopilot_version(mav, veh, views, i, wall_us):
    return mav.autopilot_version_encode(
        _CAPABILITIES, veh.ap.sw_version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, veh.sysid, [0] * 18
    )


_ATTITUDE_QUATERNION = _ML.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
_ATTITUDE = _ML.MAVLINK_MSG_ID_ATTITUDE

_ENCODERS = {  # keys: the telemetry table's ids (checked below)
    _ML.MAVLINK_MSG_ID_HEARTBEAT: _heartbeat,
    _ML.MAVLINK_MSG_ID_SYS_STATUS: _sys_status,
    _ML.MAVLINK_MSG_ID_SYSTEM_TIME: _system_time,
    _ML.MAVLINK_MSG_ID_GPS_RAW_INT: _gps_raw_int,
    _ML.MAVLINK_MSG_ID_ATTITUDE: _attitude,
    _ML.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: _attitude_quaternion,
    _ML.MAVLINK_MSG_ID_LOCAL_POSITION_NED: _local_position_ned,
    _ML.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: _global_position_int,
    _ML.MAVLINK_MSG_ID_HOME_POSITION: _home_position,
    _ML.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: _extended_sys_state,
    _ML.MAVLINK_MSG_ID_AUTOPILOT_VERSION: _autopilot_version,
}

_missing, _extra = set(BY_ID) - set(_ENCODERS), set(_ENCODERS) - set(BY_ID)
if _missing or _extra:
    raise RuntimeError("plant/telemetry.py: the encoders do not match bridge/telemetry_table.py "
                       f"(no encoder: {sorted(_missing)}, not in the table: {sorted(_extra)})")
