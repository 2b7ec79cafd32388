"""Protocol state machine of one simulated AM (PX4 or ArduPilot copter dialect). No sockets.

A :class:`Vehicle` consumes decoded pymavlink messages and returns the messages to
send back (encoded with the vehicle's own ``MAVLink`` object, so sysid i+1 and
component 1). It holds the mode, arming state, parameter table, message-interval
table, the last velocity setpoint u_i [m/s, body FLU] and counters of everything
it rejected. Time comes in from the caller: ``t`` is simulation time [s] and
``wall`` a monotonic wall clock [s]. See docs/plant.md for the behaviour table.
"""

from __future__ import annotations

import math
import struct
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

from loadshare.bridge.frames import C_FLIP, paper_quat_to_mavlink, rotate_inverse, yaw_from_quat
from loadshare.plant import telemetry

__all__ = [
    "Vehicle",
    "SetpointError",
    "setpoint_to_body",
    "PX4_OFFBOARD",
    "PX4_HOLD",
    "AP_GUIDED",
    "AP_LOITER",
    "px4_custom_mode",
    "MessageSchedule",
]

# MAV_RESULT
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4
# MAV_SEVERITY
SEV_CRITICAL, SEV_WARNING, SEV_INFO = 2, 4, 6


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4 custom_mode of (main, sub): main mode in bits 16–23, sub mode in bits 24–31."""
    return ((main & 0xFF) << 16) | ((sub & 0xFF) << 24)


PX4_OFFBOARD = px4_custom_mode(6, 0)  # 393216
PX4_HOLD = px4_custom_mode(4, 3)  # 50593792 (AUTO.LOITER)
AP_GUIDED, AP_LOITER, AP_BRAKE, AP_POSHOLD = 4, 5, 17, 16
_AP_HOLDS = {AP_LOITER, AP_BRAKE, AP_POSHOLD}
_AP_DENIED = {6: "RTL", 9: "LAND", 21: "SMART_RTL"}

# frames
_NED_FRAMES = {1, 7}
_HEADING_FRAMES = {8, 9}
_FRD_FRAME = 12


class SetpointError(ValueError):
    """A setpoint the vehicle refuses; ``silent`` mirrors autopilots that stop without a message."""

    def __init__(self, reason: str, silent: bool = False):
        super().__init__(reason)
        self.reason = reason
        self.silent = silent


def setpoint_to_body(
    frame: int, type_mask: int, vel: tuple[float, float, float], q_ib: np.ndarray, dialect: str, limit_mps: float
) -> np.ndarray:
    """Map a SET_POSITION_TARGET_LOCAL_NED velocity setpoint to u_i (contract 3).

    Parameters
    ----------
    frame : int
        MAV_FRAME: 1/7 world NED, 8/9 heading-relative (forward, right, down),
        12 body FRD (PX4 only).
    type_mask : int
        POSITION_TARGET_TYPEMASK; must select velocity only (position bits 0–2
        set, velocity bits 3–5 clear). Accelerations, if used, are ignored unless
        FORCE (512) is also set, which is refused.
    vel : tuple of float
        vx, vy, vz [m/s] in ``frame``.
    q_ib : array_like, shape (4,)
        Payload attitude q_IB (body FLU → world NWU) at receipt.
    dialect : str
        'px4' or 'ardupilot'.
    limit_mps : float
        Largest accepted speed |v| [m/s].

    Returns
    -------
    numpy.ndarray, shape (3,)
        u_i [m/s, body FLU], held until the next setpoint.

    Raises
    ------
    SetpointError
        Non-finite or too large velocity, a non-velocity type_mask or an unsupported frame.
    """
    if (type_mask & 0b111) != 0b111 or (type_mask & 0b111000) != 0:
        raise SetpointError(f"setpoint type_mask {type_mask} is not velocity-only (plant supports velocity)")
    if (type_mask & 512) and (type_mask & 0b111000000) != 0b111000000:
        raise SetpointError("setpoint FORCE with accelerations is not supported")
    v = np.array(vel, dtype=float)
    if not np.all(np.isfinite(v)):
        raise SetpointError("setpoint velocity is not finite")
    speed = float(np.linalg.norm(v))
    if speed > limit_mps:
        raise SetpointError(f"setpoint speed {speed:.3g} m/s exceeds {limit_mps:g} m/s")
    if frame in _NED_FRAMES:
        v_ned = v
    elif frame in _HEADING_FRAMES:
        psi = yaw_from_quat(paper_quat_to_mavlink(q_ib))
        c, s = math.cos(psi), math.sin(psi)
        v_ned = np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])
    elif frame == _FRD_FRAME and dialect == "px4":
        return C_FLIP @ v
    else:
        raise SetpointError(f"setpoint frame {frame} is not supported", silent=dialect == "ardupilot")
    return rotate_inverse(q_ib, C_FLIP @ v_ned)


@dataclass
class _Param:
    name: str
    value: float
    kind: str  # 'real' or 'int'
    lo: float = -math.inf
    hi: float = math.inf
    readonly: bool = False
    honoured: bool = True


class MessageSchedule:
    """Per-message stream intervals and due times on one clock [s].

    ``interval[msg_id]`` is the period [s] or None (stopped).
    """

    def __init__(self, defaults_hz: dict[int, float]):
        self.defaults = {m: (1.0 / hz if hz > 0 else None) for m, hz in defaults_hz.items()}
        self.interval: dict[int, float | None] = dict(self.defaults)
        self.next_due: dict[int, float] = {m: 0.0 for m in self.interval}

    def set_interval(self, msg_id: int, interval_us: float, now: float) -> bool:
        """MAV_CMD_SET_MESSAGE_INTERVAL semantics: 0 default, −1 stop, > 0 period [µs]."""
        if not math.isfinite(interval_us):
            return False
        if interval_us == 0:
            period = self.defaults.get(msg_id)
        elif interval_us == -1:
            period = None
        elif interval_us > 0:
            period = interval_us * 1e-6
        else:
            return False
        self.interval[msg_id] = period
        self.next_due[msg_id] = now
        return True

    def reset(self, now: float) -> None:
        """Make every stream due at ``now`` (clock change)."""
        for m in self.next_due:
            self.next_due[m] = now

    def due(self, now: float, tol: float = 1e-9) -> list[int]:
        """Message ids due at ``now``; advances their due times."""
        out = []
        for m, period in self.interval.items():
            if period is None:
                continue
            nd = self.next_due[m]
            if now + tol >= nd:
                out.append(m)
                nd += period
                if nd <= now + tol:  # fell behind (or period < tick): no burst
                    nd = now + period
                self.next_due[m] = nd
        return out


class Vehicle:
    """One AM as a MAVLink autopilot.

    Parameters
    ----------
    index : int
        Vehicle index i (0-based); sysid = i+1.
    dialect : str
        'px4' or 'ardupilot'.
    mav : pymavlink MAVLink
        Encoder with srcSystem i+1, srcComponent 1.
    speed_limit_mps : float
        Largest accepted setpoint speed [m/s].
    log : callable, optional
        ``log(event, **fields)`` for structured events.
    """

    def __init__(self, index: int, dialect: str, mav, speed_limit_mps: float, log=None):
        if dialect not in ("px4", "ardupilot"):
            raise ValueError(f"unknown dialect {dialect!r}")
        self.index = index
        self.sysid = index + 1
        self.dialect = dialect
        self.mav = mav
        self.speed_limit = float(speed_limit_mps)
        self._log = log or (lambda event, **kw: None)
        self.autopilot = 12 if dialect == "px4" else 3
        self.armed = False
        self.custom_mode = PX4_HOLD if dialect == "px4" else AP_LOITER
        self.u_cmd = np.zeros(3)
        """Last accepted setpoint u_i [m/s, body FLU]."""
        self.have_setpoint = False
        self.last_valid_sp_t: float | None = None
        """Sim time [s] of the last valid setpoint."""
        self._sp_hist: deque[tuple[float, float]] = deque(maxlen=2)  # (wall, sim) of valid setpoints
        self.guided_timed_out = False
        self.last_sp_stamp: int | None = None
        """time_boot_ms of the last setpoint received (valid or not)."""
        self.sp_count = 0
        """Setpoints received (valid or not)."""
        self.counters: Counter[str] = Counter()
        self.altitude_m = 0.0
        """Height above ground [m, up], as the plant last told it (:meth:`set_altitude`)."""
        self.schedule = MessageSchedule(telemetry.DEFAULT_RATES_HZ)
        self.requested: list[int] = []
        """One-shot messages to send (MAV_CMD_REQUEST_MESSAGE), drained by the caller."""
        self._text_wall: dict[str, float] = {}
        self._t_now = 0.0  # sim time [s] of the message being handled
        self._sched_now = 0.0  # value [s] of the clock the streams are scheduled on
        if dialect == "px4":
            plist = [
                _Param("COM_OF_LOSS_T", 1.0, "real", 0.0, 60.0),
                _Param("MAV_SYS_ID", float(self.sysid), "int", readonly=True),
                _Param("MIS_TAKEOFF_ALT", 2.5, "real", 0.0, 1000.0, honoured=False),
            ]
        else:
            plist = [
                _Param("GUID_TIMEOUT", 3.0, "real", 0.1, 5.0),
                _Param("SYSID_THISMAV", float(self.sysid), "int", readonly=True),
                _Param("MAV_SYSID", float(self.sysid), "int", readonly=True),
            ]
        self.params = {p.name: p for p in plist}
        self._param_order = [p.name for p in plist]

    # ------------------------------------------------------------------ state

    @property
    def offboard(self) -> bool:
        """In PX4 OFFBOARD / ArduPilot GUIDED."""
        return self.custom_mode == (PX4_OFFBOARD if self.dialect == "px4" else AP_GUIDED)

    @property
    def active(self) -> bool:
        """Armed and in OFFBOARD/GUIDED (contract 4)."""
        return self.armed and self.offboard

    def base_mode(self) -> int:
        """HEARTBEAT base_mode (spec §2.2)."""
        bm = 1
        if self.dialect == "px4" and (self.custom_mode >> 16) & 0xFF in (4, 6):
            bm |= 4 | 8 | 16
        if self.armed:
            bm |= 128
        return bm

    def system_status(self) -> int:
        """MAV_STATE_ACTIVE (4) when armed, else STANDBY (3)."""
        return 4 if self.armed else 3

    def set_altitude(self, alt_m: float) -> None:
        """The plant tells the vehicle its height above ground [m, up] every step."""
        self.altitude_m = float(alt_m)

    def u_applied(self, q_ib: np.ndarray | None = None) -> np.ndarray:
        """u_i [m/s, body FLU] the plant applies now (0 unless active with a live setpoint).

        ``q_ib``: payload attitude now (for a dialect's own climb or descent; unused here).
        """
        if not self.active or not self.have_setpoint or self.guided_timed_out:
            return np.zeros(3)
        return self.u_cmd

    def stream_alive(self, wall: float, t: float) -> bool:
        """PX4 proof of life: the last two valid setpoints ≤ 0.5 s apart and the last ≤ 0.5 s old.

        Checked on the wall clock, or on sim time when sim time advanced between them
        (so a frozen lockstep clock does not fake a stream).
        """
        if len(self._sp_hist) < 2:
            return False
        (w0, s0), (w1, s1) = self._sp_hist
        if w1 - w0 <= 0.5 and wall - w1 <= 0.5:
            return True
        return 0.0 < s1 - s0 <= 0.5 and t - s1 <= 0.5

    # ------------------------------------------------------------------ outputs

    def text(self, severity: int, text: str, wall: float | None = None, key: str | None = None):
        """A STATUSTEXT message; rate-limited to 1/s per ``key`` when ``wall`` is given (else None)."""
        if wall is not None:
            k = key or text
            if wall - self._text_wall.get(k, -math.inf) < 1.0:
                return None
            self._text_wall[k] = wall
        return self.mav.statustext_encode(severity, text[:50].encode())

    def _ack(self, msg, command: int, result: int):
        return self.mav.command_ack_encode(
            command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )

    def _reject(self, counter: str, out: list, text: str | None, wall: float, severity: int = SEV_WARNING):
        self.counters[counter] += 1
        self._log("reject", vehicle=self.index, t=self._t_now, what=counter, reason=repr(text or ""))
        if text:
            m = self.text(severity, text, wall, key=counter)
            if m is not None:
                out.append(m)

    # ------------------------------------------------------------------ periodic

    def tick(self, t: float, wall: float) -> list:
        """Setpoint-loss failsafes in sim time ``t`` [s]; returns STATUSTEXTs to send."""
        out = []
        if not self.offboard:
            return out
        if self.dialect == "px4":
            limit = self.params["COM_OF_LOSS_T"].value
            last = self.last_valid_sp_t
            if last is None or t - last > limit + 1e-9:
                self.custom_mode = PX4_HOLD
                self.counters["offboard_lost"] += 1
                self._log("failsafe", vehicle=self.index, t=t, action="offboard_lost_to_hold")
                out.append(self.text(SEV_CRITICAL, "Failsafe: offboard lost, Hold activated"))
        else:
            limit = self.params["GUID_TIMEOUT"].value
            last = self.last_valid_sp_t
            if self.have_setpoint and not self.guided_timed_out and last is not None and t - last > limit + 1e-9:
                self.guided_timed_out = True
                self.counters["guided_timeout"] += 1
                self._log("failsafe", vehicle=self.index, t=t, action="guided_timeout_stop")
        return out

    # ------------------------------------------------------------------ input

    def accepts_target(self, msg) -> bool:
        """Target filtering: target_system own or 0, target_component 1 or 0 (if present)."""
        ts = getattr(msg, "target_system", None)
        if ts is not None and ts not in (0, self.sysid):
            return False
        tc = getattr(msg, "target_component", None)
        if tc is not None and tc not in (0, 1):
            return False
        return True

    def handle(self, msg, t: float, wall: float, q_ib: np.ndarray) -> list:
        """Process one decoded message; return the messages to send.

        Parameters
        ----------
        msg : pymavlink message
            Decoded message from a client.
        t : float
            Simulation time [s].
        wall : float
            Monotonic wall clock [s].
        q_ib : array_like, shape (4,)
            Payload attitude q_IB (body FLU → world NWU) now (setpoint conversion).
        """
        mtype = msg.get_type()
        out: list = []
        self._t_now = t
        if mtype == "BAD_DATA":
            self.counters["bad_data"] += 1
            return out
        if mtype.startswith("UNKNOWN_"):
            self.counters["unknown_msg"] += 1
            return out
        if not self.accepts_target(msg):
            self.counters["wrong_target"] += 1
            return out
        if mtype == "SET_POSITION_TARGET_LOCAL_NED":
            self._on_setpoint(msg, t, wall, q_ib, out)
        elif mtype in ("COMMAND_LONG", "COMMAND_INT"):
            self._on_command(msg, t, wall, out)
        elif mtype == "SET_MODE":
            self._on_set_mode(msg, wall, out)
        elif mtype == "PARAM_REQUEST_LIST":
            for k in range(len(self._param_order)):
                out.append(self._param_value(k))
        elif mtype == "PARAM_REQUEST_READ":
            k = msg.param_index
            if k < 0:
                name = msg.param_id.decode(errors="replace") if isinstance(msg.param_id, bytes) else msg.param_id
                k = self._param_order.index(name) if name in self.params else -1
            if 0 <= k < len(self._param_order):
                out.append(self._param_value(k))
            else:
                self.counters["param_unknown"] += 1
        elif mtype == "PARAM_SET":
            self._on_param_set(msg, wall, out)
        elif mtype == "MISSION_REQUEST_LIST":
            out.append(
                self.mav.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type)
            )
        elif mtype == "TIMESYNC":
            if msg.tc1 == 0:
                out.append(self.mav.timesync_encode(int(round(t * 1e9)) + 1, msg.ts1))
        elif mtype == "PING":
            if msg.target_system == 0:
                out.append(self.mav.ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()))
        elif mtype == "HEARTBEAT":
            pass
        else:
            self.counters["ignored_msg"] += 1
        return out

    # ---- setpoints

    def _on_setpoint(self, msg, t: float, wall: float, q_ib: np.ndarray, out: list) -> None:
        self.sp_count += 1
        self.last_sp_stamp = int(msg.time_boot_ms)
        if self.dialect == "ardupilot" and not self.offboard:
            self.counters["setpoint_outside_guided"] += 1  # ArduPilot ignores them silently
            return
        try:
            u = setpoint_to_body(
                int(msg.coordinate_frame), int(msg.type_mask), (msg.vx, msg.vy, msg.vz), q_ib, self.dialect,
                self.speed_limit,
            )
        except SetpointError as exc:
            self.u_cmd = np.zeros(3)
            self.have_setpoint = True  # hold: u = 0
            self._reject("setpoint_rejected", out, None if exc.silent else f"Setpoint refused: {exc.reason}", wall)
            return
        self.u_cmd = u
        self.have_setpoint = True
        self.guided_timed_out = False
        self.last_valid_sp_t = t
        self._sp_hist.append((wall, t))

    # ---- modes

    def _set_mode_px4(self, main: int, sub: int, wall: float, out: list) -> int:
        if main == 6:
            if not self.stream_alive(wall, self._t_now):
                out.append(self.text(SEV_CRITICAL, "Switching to Offboard is currently not available"))
                self.counters["offboard_refused"] += 1
                return TEMPORARILY_REJECTED
            if self.custom_mode != PX4_OFFBOARD:
                self._log("mode", vehicle=self.index, t=self._t_now, mode="OFFBOARD")
            self.custom_mode = PX4_OFFBOARD
            return ACCEPTED
        if main == 4 and sub in (3, 2):
            if sub == 2:
                out.append(self.text(SEV_CRITICAL, "Already higher than takeoff altitude"))
            self.custom_mode = PX4_HOLD
            return ACCEPTED
        if main == 4 and sub in (5, 6, 7):
            out.append(self.text(SEV_CRITICAL, "Mode denied: AM carries a shared payload"))
            return DENIED
        if main in (1, 2, 3, 4, 5, 7, 8):
            out.append(self.text(SEV_CRITICAL, "Mode not available in this plant"))
            return TEMPORARILY_REJECTED
        return DENIED

    def _set_mode_ap(self, mode: int, out: list) -> int:
        if mode == AP_GUIDED:
            if not self.offboard:
                self.have_setpoint = False
                self.u_cmd = np.zeros(3)
                self.guided_timed_out = False
                self._log("mode", vehicle=self.index, t=self._t_now, mode="GUIDED")
            self.custom_mode = AP_GUIDED
            return ACCEPTED
        if mode in _AP_HOLDS:
            self.custom_mode = mode
            return ACCEPTED
        if mode in _AP_DENIED:
            out.append(self.text(SEV_CRITICAL, f"{_AP_DENIED[mode]} denied: AM carries a shared payload"))
            return DENIED
        out.append(self.text(SEV_WARNING, "Flight mode change failed"))
        return FAILED

    def _on_set_mode(self, msg, wall: float, out: list) -> None:
        if not msg.base_mode & 1:
            self.counters["set_mode_rejected"] += 1
            return
        cm = int(msg.custom_mode)
        if self.dialect == "px4":
            self._set_mode_px4((cm >> 16) & 0xFF, (cm >> 24) & 0xFF, wall, out)
        else:
            res = self._set_mode_ap(cm, out)
            out.append(self._ack(msg, 11, res))  # ArduPilot acks SET_MODE with command = 11

    # ---- commands

    def _on_command(self, msg, t: float, wall: float, out: list) -> None:
        if msg.get_type() == "COMMAND_LONG":
            p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        else:
            p = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
        cmd = int(msg.command)
        pre: list = []
        post: list = []
        result = self._command(cmd, p, t, wall, pre, post)
        if result != ACCEPTED:
            self.counters[f"command_{cmd}_result_{result}"] += 1
        self._log("command", vehicle=self.index, t=t, command=cmd, result=result)
        out.extend(m for m in pre if m is not None)
        out.append(self._ack(msg, cmd, result))
        out.extend(m for m in post if m is not None)

    def _command(self, cmd: int, p: list[float], t: float, wall: float, pre: list, post: list) -> int:
        def num(x: float, default: float = 0.0) -> float:
            return default if x is None or not math.isfinite(x) else float(x)

        if cmd == 400:  # COMPONENT_ARM_DISARM
            arm = num(p[0], -1.0)
            if arm not in (0.0, 1.0):
                return DENIED
            if self.armed != (arm == 1.0):
                self._log("arm", vehicle=self.index, t=t, armed=int(arm), force=int(num(p[1]) in (21196, 2989)))
            self.armed = arm == 1.0
            return ACCEPTED
        if cmd == 176:  # DO_SET_MODE
            base = int(num(p[0]))
            if not base & 1:
                return DENIED
            if self.dialect == "px4":
                return self._set_mode_px4(int(num(p[1])), int(num(p[2])), wall, pre)
            return self._set_mode_ap(int(num(p[1])), pre)
        if cmd == 511:  # SET_MESSAGE_INTERVAL
            mid = num(p[0], -1.0)
            if mid not in telemetry.DEFAULT_RATES_HZ:
                return DENIED
            ok = self.schedule.set_interval(int(mid), num(p[1], math.nan), self._sched_now)
            return ACCEPTED if ok else DENIED
        if cmd == 510:  # GET_MESSAGE_INTERVAL -> MESSAGE_INTERVAL after the ack
            mid = num(p[0], -1.0)
            if mid not in telemetry.DEFAULT_RATES_HZ:
                return DENIED
            period = self.schedule.interval[int(mid)]
            us = -1 if period is None else int(round(period * 1e6))
            post.append(self.mav.message_interval_encode(int(mid), us))
            return ACCEPTED
        if cmd == 512:  # REQUEST_MESSAGE
            mid = num(p[0], -1.0)
            if mid not in telemetry.DEFAULT_RATES_HZ and mid not in telemetry.ONE_SHOT:
                return DENIED
            self.requested.append(int(mid))
            return ACCEPTED
        if cmd == 520:  # REQUEST_AUTOPILOT_CAPABILITIES
            self.requested.append(148)
            return ACCEPTED
        if cmd == 22:  # NAV_TAKEOFF
            if self.dialect == "px4":
                post.append(self.text(SEV_CRITICAL, "Already higher than takeoff altitude"))
                self.custom_mode = PX4_HOLD
                return ACCEPTED
            pre.append(self.text(SEV_WARNING, "Takeoff: Already flying"))
            return FAILED
        if cmd in (21, 20):  # NAV_LAND, NAV_RETURN_TO_LAUNCH
            what = "Land" if cmd == 21 else "RTL"
            pre.append(self.text(SEV_CRITICAL, f"{what} denied: AM carries a shared payload"))
            return DENIED
        return UNSUPPORTED

    def set_schedule_clock(self, now: float) -> None:
        """Tell the vehicle the current value [s] of the clock its streams are scheduled on."""
        self._sched_now = now

    # ---- parameters

    def _param_value(self, k: int):
        prm = self.params[self._param_order[k]]
        if prm.kind == "int":
            ptype = 6  # MAV_PARAM_TYPE_INT32
            if self.dialect == "px4":  # PX4 encodes integers bytewise in the float
                value = struct.unpack("<f", struct.pack("<i", int(prm.value)))[0]
            else:
                value = float(prm.value)
        else:
            ptype, value = 9, float(prm.value)  # MAV_PARAM_TYPE_REAL32
        return self.mav.param_value_encode(prm.name.encode(), value, ptype, len(self._param_order), k)

    def _on_param_set(self, msg, wall: float, out: list) -> None:
        name = msg.param_id.decode(errors="replace") if isinstance(msg.param_id, bytes) else msg.param_id
        prm = self.params.get(name)
        if prm is None:
            self._reject("param_unknown", out, None, wall)
            return
        k = self._param_order.index(name)
        if prm.readonly:
            self._reject("param_readonly", out, f"Param {name} is read-only", wall)
            out.append(self._param_value(k))
            return
        value = float(msg.param_value)
        if prm.kind == "int" and self.dialect == "px4":
            value = float(struct.unpack("<i", struct.pack("<f", msg.param_value))[0])
        if not math.isfinite(value) or not prm.lo <= value <= prm.hi:
            self._reject("param_invalid", out, f"Param {name}: {value:g} out of range", wall)
            out.append(self._param_value(k))
            return
        prm.value = value
        self._log("param", vehicle=self.index, name=name, value=value)
        out.append(self._param_value(k))
