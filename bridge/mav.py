"""The one home of pymavlink in loadshare: MAVLink 2 wire protocol, encoders, datagram parsing.

Every module that speaks MAVLink imports ``mavutil`` and ``mavlink`` from here, never
from pymavlink directly, so the MAVLink 2 choice (``MAVLINK20``) is made once, before
pymavlink picks its wire protocol. The numbers of the protocol are pymavlink's enums
(``mavlink.MAV_CMD_COMPONENT_ARM_DISARM``, ``mavlink.MAV_RESULT_ACCEPTED`` …); the
few facts pymavlink does not name are defined here once.

A UDP datagram holds whole MAVLink frames: :func:`parse_datagram` parses one datagram
with a robust parser and reports a torn tail, so that a stranger's broken frame cannot
swallow the next datagram of a good peer (the plant and the agent link both use it).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink picks its wire protocol
from pymavlink import mavutil

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # imported elsewhere first without MAVLINK20
    mavutil.set_dialect(mavutil.current_dialect)

mavlink = mavutil.mavlink

__all__ = [
    "mavutil",
    "mavlink",
    "MAV_COMP_ID_AUTOPILOT",
    "MAV_COMP_ID_ONBOARD_COMPUTER",
    "VELOCITY_TYPE_MASK",
    "NOT_A_SAMPLE_MS",
    "LIFECYCLE_ANSWER_FLAG",
    "lifecycle_answer_ms",
    "lifecycle_answered_ms",
    "RELEASE_VALUE_NAME",
    "GATE_PENDING",
    "FORCE_ARM_MAGIC",
    "SET_MODE_ACK_COMMAND",
    "new_parser",
    "Datagram",
    "parse_datagram",
    "result_name",
    "msg_name",
]

MAV_COMP_ID_AUTOPILOT = mavlink.MAV_COMP_ID_AUTOPILOT1  # 1
MAV_COMP_ID_ONBOARD_COMPUTER = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191

#: SET_POSITION_TARGET_LOCAL_NED type_mask: velocity + yaw_rate used; position,
#: acceleration and yaw ignored (0x05C7 = 1479).
VELOCITY_TYPE_MASK = (
    mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
)

#: time_boot_ms of setpoints that answer no telemetry sample (lifecycle streams): never a sample stamp.
NOT_A_SAMPLE_MS = 2**32 - 1

LIFECYCLE_ANSWER_FLAG = 1 << 31
"""Lockstep: bit of time_boot_ms that marks a *lifecycle answer*: a lifecycle setpoint (the PX4 agent's
climb from the ground, before it controls) computed for the sample stamped ``s`` carries
``s | LIFECYCLE_ANSWER_FLAG``. The lockstep plant waits for it and integrates that step with it, as with any
answer (the lockstep contract), but does not count the client in control at the start gate. Sample stamps
stay below 2**24 ms (4.6 h), so no sample stamp has the bit; ``NOT_A_SAMPLE_MS`` is no lifecycle answer.
A real autopilot does not read a setpoint's time_boot_ms for offboard control."""


def lifecycle_answer_ms(stamp_ms: int) -> int:
    """time_boot_ms of a lifecycle setpoint that answers the sample stamped ``stamp_ms``."""
    return (int(stamp_ms) & 0xFFFFFF) | LIFECYCLE_ANSWER_FLAG


def lifecycle_answered_ms(time_boot_ms: int) -> int | None:
    """The sample stamp a lifecycle answer answers, None if ``time_boot_ms`` is none (a sample's echo,
    ``NOT_A_SAMPLE_MS``)."""
    if time_boot_ms == NOT_A_SAMPLE_MS or not time_boot_ms & LIFECYCLE_ANSWER_FLAG:
        return None
    return int(time_boot_ms) & ~LIFECYCLE_ANSWER_FLAG

#: NAMED_VALUE_INT name (≤ 10 characters) of the loadshare plant's start gate: its ``value`` is the
#: time_boot_ms [ms] of the experiment's first step (the payload's release), or :data:`GATE_PENDING` while
#: the gate is still closed. The plant sends it before every HEARTBEAT (so a client has it before the
#: HEARTBEAT that shows it its mode) and at the gate, before the gate's sample; an agent counts the
#: scenario's duration from the gate, and not at all while it is pending. A real autopilot never sends it:
#: the agent then counts from its first control sample.
RELEASE_VALUE_NAME = "LS_RELEASE"

#: ``RELEASE_VALUE_NAME``'s value before the gate (a time_boot_ms is never negative): the plant holds the
#: experiment's start until every vehicle is active and controlled (docs/plant.md, "the start gate").
GATE_PENDING = -1

#: MAV_CMD_COMPONENT_ARM_DISARM param2 values that force arming (PX4 21196, ArduPilot 2989).
FORCE_ARM_MAGIC = (21196.0, 2989.0)

#: ArduPilot answers a SET_MODE message with a COMMAND_ACK whose command is the message id (11).
SET_MODE_ACK_COMMAND = mavlink.MAVLINK_MSG_ID_SET_MODE


def new_parser(sysid: int, compid: int):
    """A robust pymavlink parser/encoder without a file (signing: ``bridge.signing.attach``)."""
    p = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    p.robust_parsing = True
    return p


@dataclass
class Datagram:
    """What one UDP datagram held."""

    messages: list
    """Decoded messages (BAD_DATA entries included, as pymavlink returns them)."""
    torn: bool
    """The datagram ended inside a frame; the parser must be replaced (its buffer is dirty)."""
    error: str | None
    """Name of the exception pymavlink raised on hostile input, None if it parsed."""


def parse_datagram(parser, data: bytes) -> Datagram:
    """Parse one datagram with ``parser`` (robust parsing); a datagram holds whole frames."""
    error = None
    try:
        msgs = parser.parse_buffer(data) or []
    except Exception as exc:  # noqa: BLE001 - pymavlink raises many kinds on hostile input
        msgs, error = [], type(exc).__name__
    return Datagram(msgs, parser.buf_len() > 0, error)


def result_name(result: int | None) -> str:
    """Readable name of a MAV_RESULT (or 'TIMEOUT' for -1, 'PENDING' for None)."""
    if result is None:
        return "PENDING"
    if result == -1:
        return "TIMEOUT"
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name.removeprefix("MAV_RESULT_") if entry else str(result)


def msg_name(msg_id: int) -> str:
    """Message name of a MAVLink message id (the id as text if unknown)."""
    cls = mavlink.mavlink_map.get(msg_id)
    return cls.msgname if cls is not None else str(msg_id)
