"""Thin MAVLink link of one agent to one vehicle (pymavlink ``mavutil``).

The link owns one pymavlink connection (any connection string, e.g. the
PX4-style ``udpin:0.0.0.0:14540``), speaks MAVLink 2 as the vehicle's onboard
computer (source system = the vehicle's system id, component 191
MAV_COMP_ID_ONBOARD_COMPUTER) and keeps a typed, timestamped view of the
vehicle's latest telemetry. It has no thread: the 1 Hz heartbeat and the command
retransmissions are timers that :meth:`MavlinkLink.tick` serves when they are due
(:meth:`MavlinkLink.next_deadline` says when), so many links can share one event loop.

Incoming traffic is drained without blocking: an event loop calls
:meth:`MavlinkLink.read` when :meth:`MavlinkLink.fileno` is readable (it parses every
queued datagram), then :meth:`MavlinkLink.tick` (measured faster than a reader thread plus a
queue, see docs/agents.md). The link never blocks; tests without a loop of their own wait on it
with ``tests/blocking.py`` (``poll``, ``wait_heartbeat``).

Commands (COMMAND_LONG) go through :class:`CommandSender`: 0.5 s per try and 3
retransmissions with an incremented ``confirmation`` (as pymavlink/MAVSDK do),
IN_PROGRESS extends the wait to 3 s; every COMMAND_ACK is matched by command id
and source (sysid, 1). Parameter reads (PARAM_REQUEST_READ by name) go through
:class:`ParamReader` with the same tries: each is answered by a PARAM_VALUE of that name
from (sysid, 1); no answer after the retries = the autopilot has no such parameter.
"""

from __future__ import annotations

import errno
import fcntl
import math
import termios
import time
from collections import deque
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from loadshare.bridge import autopilots, signing
from loadshare.bridge.mav import (
    GATE_PENDING,
    MAV_COMP_ID_AUTOPILOT,
    MAV_COMP_ID_ONBOARD_COMPUTER,
    NOT_A_SAMPLE_MS,
    RELEASE_VALUE_NAME,
    VELOCITY_TYPE_MASK,
    mavlink,
    mavutil,
    new_parser,
    parse_datagram,
)

__all__ = [
    "LinkError",
    "AttitudeSample",
    "LocalPosition",
    "GlobalPosition",
    "VehicleView",
    "PendingCommand",
    "CommandSender",
    "ParamRead",
    "ParamReader",
    "MavlinkLink",
    "geodetic_to_ned",
]


COMMAND_TRY_S = 0.5
COMMAND_RETRIES = 3
COMMAND_IN_PROGRESS_S = 3.0


_NONE_QUEUED = bytes(4)  # FIONREAD's answer when no datagram (or an empty one) is queued


class LinkError(RuntimeError):
    """The vehicle cannot be reached or does not behave as a vehicle (one-line message)."""


# --------------------------------------------------------------------------- typed view
# The received records are NamedTuples: immutable like a frozen dataclass, built in half its time (one
# ATTITUDE_QUATERNION and one LOCAL_POSITION_NED per agent and control step; docs/benchmarks.md).


class AttitudeSample(NamedTuple):
    """One ATTITUDE_QUATERNION."""

    time_boot_ms: int
    """Vehicle time stamp [ms] (plant: simulation time)."""
    q: np.ndarray
    """Attitude [w, x, y, z], body FRD → world NED."""
    rates_frd: np.ndarray
    """Body rates (rollspeed, pitchspeed, yawspeed) [rad/s, body FRD]."""
    wall: float
    """Receive time [s, time.monotonic()]."""


class LocalPosition(NamedTuple):
    """One LOCAL_POSITION_NED."""

    time_boot_ms: int
    """Vehicle time stamp [ms]."""
    position_ned_m: np.ndarray
    """x, y, z [m, vehicle's local NED]."""
    velocity_ned_mps: np.ndarray
    """vx, vy, vz [m/s, local NED]."""
    wall: float
    """Receive time [s, time.monotonic()]."""


class GlobalPosition(NamedTuple):
    """One GLOBAL_POSITION_INT."""

    time_boot_ms: int
    """Vehicle time stamp [ms]."""
    lat_deg: float
    """Latitude [deg, WGS84]."""
    lon_deg: float
    """Longitude [deg, WGS84]."""
    alt_m: float
    """Altitude [m, AMSL]."""
    relative_alt_m: float
    """Altitude above home [m]."""
    wall: float
    """Receive time [s, time.monotonic()]."""


@dataclass
class VehicleView:
    """The latest state the vehicle reported (None = never received)."""

    autopilot: int | None = None
    """HEARTBEAT.autopilot (12 PX4, 3 ArduPilot)."""
    base_mode: int = 0
    """HEARTBEAT.base_mode flags."""
    custom_mode: int | None = None
    """HEARTBEAT.custom_mode (PX4 main<<16|sub<<24, ArduPilot mode number)."""
    system_status: int | None = None
    """HEARTBEAT.system_status (MAV_STATE); None before the first heartbeat."""
    heartbeat_wall: float = 0.0
    """Receive time of the last heartbeat [s, monotonic]."""
    landed_state: int | None = None
    """EXTENDED_SYS_STATE.landed_state (1 on ground, 2 in air, 3 takeoff, 4 landing)."""
    attitude: AttitudeSample | None = None
    local: LocalPosition | None = None
    global_pos: GlobalPosition | None = None
    statustexts: deque = field(default_factory=lambda: deque(maxlen=32))
    """(severity, text) of the last STATUSTEXTs."""
    released_ms: int | None = None
    """The loadshare plant's start gate: time_boot_ms [ms] of the experiment's first step
    (NAMED_VALUE_INT :data:`~loadshare.bridge.mav.RELEASE_VALUE_NAME`); None before it and from a real autopilot."""
    gate_pending: bool = False
    """The loadshare plant said its start gate is still closed (``RELEASE_VALUE_NAME`` =
    :data:`~loadshare.bridge.mav.GATE_PENDING`) and has not opened it since; never set by a real autopilot."""

    @property
    def armed(self) -> bool:
        """Armed as shown by HEARTBEAT.base_mode bit 128."""
        return bool(self.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)


def _param_id(raw) -> str:
    """A PARAM_VALUE's param_id as text (pymavlink gives str or bytes, NUL-padded to 16)."""
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return raw.split("\x00", 1)[0]


def geodetic_to_ned(lat_deg: float, lon_deg: float, alt_m: float, ref: tuple[float, float, float]) -> np.ndarray:
    """Position [m, local NED tangent plane about ``ref``] of a WGS84 point.

    Flat-earth approximation as ArduPilot's ``Location::get_distance_NE`` (error
    below 1 cm per 100 m at the short distances of a formation).

    Parameters
    ----------
    lat_deg, lon_deg : float
        Point [deg].
    alt_m : float
        Point altitude [m, AMSL].
    ref : (lat_deg, lon_deg, alt_m)
        Reference point (origin of the plane).
    """
    lat0, lon0, alt0 = ref
    scale = 6378137.0 * math.pi / 180.0  # metres per degree on the equator
    north = (lat_deg - lat0) * scale
    east = (lon_deg - lon0) * scale * math.cos(math.radians((lat_deg + lat0) / 2.0))
    return np.array([north, east, -(alt_m - alt0)])


# --------------------------------------------------------------------------- commands


@dataclass
class PendingCommand:
    """A COMMAND_LONG waiting for its final COMMAND_ACK."""

    name: str
    command: int
    params: tuple[float, ...]
    sent_at: float = 0.0
    tries: int = 0
    deadline: float = 0.0
    result: int | None = None
    """Final MAV_RESULT, or None while pending; -1 = no ack after all retries (timeout)."""

    @property
    def done(self) -> bool:
        return self.result is not None

    @property
    def accepted(self) -> bool:
        return self.result == mavlink.MAV_RESULT_ACCEPTED


class _Retransmitter:
    """What COMMAND_LONG and PARAM_REQUEST_READ share: pending requests by key, each retransmitted every
    ``COMMAND_TRY_S`` up to ``COMMAND_RETRIES`` times, then given up (no I/O of its own)."""

    def __init__(self, send):
        self._send = send
        self.pending: dict = {}

    def _put(self, item) -> None:
        """Put one try of ``item`` on the wire."""
        raise NotImplementedError

    def _give_up(self, item) -> None:
        """Mark ``item`` as finished without an answer."""
        raise NotImplementedError

    def _transmit(self, item, now: float) -> None:
        self._put(item)
        item.tries += 1
        item.sent_at = now
        item.deadline = now + COMMAND_TRY_S

    def next_deadline(self) -> float:
        """Earliest retransmission or timeout [s, monotonic] (inf when nothing is pending)."""
        if not self.pending:  # the usual case in flight (asked per agent and event)
            return math.inf
        return min(item.deadline for item in self.pending.values())

    def tick(self, now: float) -> list:
        """Retransmit the due requests; return the ones that timed out now."""
        out = []
        for key, item in list(self.pending.items()):
            if now < item.deadline:
                continue
            if item.tries <= COMMAND_RETRIES:
                self._transmit(item, now)
            else:
                self._give_up(item)
                del self.pending[key]
                out.append(item)
        return out


class CommandSender(_Retransmitter):
    """Retransmission and ack matching of COMMAND_LONG for one target (no I/O of its own).

    Parameters
    ----------
    send : callable
        ``send(command, confirmation, params)`` puts one COMMAND_LONG on the wire.
    """

    pending: dict[int, PendingCommand]

    def start(self, name: str, command: int, params, now: float) -> PendingCommand:
        """Send a command (first try) and return its pending record."""
        p = tuple(float(x) for x in params) + (0.0,) * (7 - len(params))
        pc = PendingCommand(name, int(command), p)
        self.pending[pc.command] = pc
        self._transmit(pc, now)
        return pc

    def _put(self, pc: PendingCommand) -> None:
        self._send(pc.command, pc.tries, pc.params)  # confirmation = the number of earlier tries

    def _give_up(self, pc: PendingCommand) -> None:
        pc.result = -1

    def on_ack(self, command: int, result: int, now: float) -> PendingCommand | None:
        """Feed a COMMAND_ACK from the target; returns the command it finished, if any."""
        pc = self.pending.get(command)
        if pc is None:
            return None
        if result == mavlink.MAV_RESULT_IN_PROGRESS:
            pc.deadline = now + COMMAND_IN_PROGRESS_S
            pc.tries = COMMAND_RETRIES + 1  # no more retransmissions, only the long wait
            return None
        pc.result = int(result)
        del self.pending[command]
        return pc


# --------------------------------------------------------------------------- parameter reads


@dataclass
class ParamRead:
    """A PARAM_REQUEST_READ (by name) waiting for its PARAM_VALUE."""

    name: str
    """Parameter id (at most 16 characters)."""
    sent_at: float = 0.0
    tries: int = 0
    deadline: float = 0.0
    value: float | None = None
    """The PARAM_VALUE's param_value (as sent: REAL32 parameters are their value), None while pending."""
    param_type: int | None = None
    """The PARAM_VALUE's MAV_PARAM_TYPE."""
    timed_out: bool = False
    """No PARAM_VALUE after all retries (the autopilot has no such parameter, or the link lost them)."""

    @property
    def done(self) -> bool:
        return self.value is not None or self.timed_out


class ParamReader(_Retransmitter):
    """Retransmission and matching of PARAM_REQUEST_READ by name for one target (no I/O of its own).

    The tries are :class:`CommandSender`'s (``COMMAND_TRY_S`` each, ``COMMAND_RETRIES`` retransmissions).

    Parameters
    ----------
    send : callable
        ``send(name)`` puts one PARAM_REQUEST_READ (param_index −1) on the wire.
    """

    pending: dict[str, ParamRead]

    def start(self, name: str, now: float) -> ParamRead:
        """Ask for parameter ``name`` (first try) and return its pending record."""
        if len(name) > 16:
            raise ValueError(f"parameter name {name!r} is longer than 16 characters")
        pr = ParamRead(name)
        self.pending[name] = pr
        self._transmit(pr, now)
        return pr

    def _put(self, pr: ParamRead) -> None:
        self._send(pr.name)

    def _give_up(self, pr: ParamRead) -> None:
        pr.timed_out = True

    def on_value(self, name: str, value: float, param_type: int) -> ParamRead | None:
        """Feed a PARAM_VALUE from the target; returns the read it answered, if one was pending."""
        pr = self.pending.pop(name, None)
        if pr is not None:
            pr.value = float(value)
            pr.param_type = int(param_type)
        return pr


# --------------------------------------------------------------------------- link


class MavlinkLink:
    """One agent's MAVLink connection to vehicle ``sysid`` (component 1).

    Parameters
    ----------
    url : str
        pymavlink connection string (``udpin:0.0.0.0:14540``, ``udpout:…``, ``tcp:…``, a serial device).
    sysid : int
        Target system id (vehicle i → i + 1); also this link's own source system.
    heartbeat_period_s : float or None
        Own HEARTBEAT period [s, wall] once :meth:`start_heartbeat` was called (default 1).
    batch_sends : bool
        Keep what is sent until :meth:`flush` (an event loop flushes every link once per turn, so
        a vehicle process receives one burst per turn instead of waking once per datagram).
        Default False: every send goes out at once.
    """

    def __init__(self, url: str, sysid: int, *, heartbeat_period_s: float = 1.0, batch_sends: bool = False):
        self.url = url
        self.sysid = int(sysid)
        try:
            self.conn = mavutil.mavlink_connection(
                url,
                source_system=self.sysid,
                source_component=MAV_COMP_ID_ONBOARD_COMPUTER,
                autoreconnect=False,
            )
        except (OSError, ValueError) as exc:
            raise LinkError(f"cannot open MAVLink connection {url!r}: {exc}") from None
        except Exception as exc:  # noqa: BLE001 - pymavlink raises bare Exception for unknown schemes/devices
            raise LinkError(f"cannot open MAVLink connection {url!r}: {exc}") from None
        self.view = VehicleView()
        self.commands = CommandSender(self._send_command_long)
        self.params = ParamReader(self._send_param_request_read)
        self.finished: list[PendingCommand] = []
        """Commands finished (acked or timed out) since the last :meth:`take_finished`."""
        self.counters = {"rx": 0, "rx_bad": 0, "tx_setpoints": 0, "tx_setpoints_streamed": 0, "tx_commands": 0, "tx_heartbeats": 0, "tx_param_reads": 0}
        self.heartbeat_period_s = float(heartbeat_period_s)
        self._next_heartbeat = math.inf  # no heartbeat before start_heartbeat()
        self._fd = self.conn.fd if getattr(self.conn, "fd", None) is not None else None
        self._new_attitude = False
        # UDP: each datagram holds whole frames and is parsed on its own, so a torn or lying
        # frame from a stranger cannot swallow the vehicle's next datagram (tests/test_fuzz.py)
        self._udp = isinstance(self.conn, mavutil.mavudp)
        # a listening UDP link without a client timeout (``udpin:``, the agents' PX4-style link) reads and
        # sends on pymavlink's socket itself: mavudp.recv stamps every datagram's address with time.time()
        # and mavudp.write walks its client set with a clock read per datagram, where only a new address
        # changes anything (``_clients``: mavudp's own set, which it keeps sending to). Other links go
        # through pymavlink's recv and write.
        self._clients: set | None = None
        if self._udp and self.conn.udp_server and self.conn.timeout <= 0:
            self._clients = self.conn.clients
        self._inq = bytearray(4)  # FIONREAD's answer: bytes of the next queued datagram (0: none, or an empty one)
        self._parser = None
        self._out: list[bytes] = []
        self._batch = bool(batch_sends)
        if batch_sends or self._clients is not None:
            self.conn.mav.file = self  # pymavlink's encoder writes its frames through write() below

    def write(self, buf: bytes) -> None:
        """The encoder's file: hold the frame for :meth:`flush` (``batch_sends``), else send it at once."""
        if self._batch:
            self._out.append(buf)
        elif self._clients is not None:
            self._send_to_clients(buf)
        else:
            self.conn.write(buf)

    def _send_to_clients(self, buf: bytes) -> None:
        """One datagram to every address heard from: what mavudp.write does for a listening link without a
        client timeout, without its clock read and set per datagram."""
        sendto = self.conn.port.sendto
        for addr in self._clients:
            try:
                sendto(buf, addr)
            except OSError:
                return  # as mavudp.write: a failed send drops this frame (the peer is gone or not there yet)

    def flush(self) -> None:
        """Send the held frames, in order, one datagram each (nothing to do without ``batch_sends``)."""
        if self._out:
            out, self._out = self._out, []
            clients = self._clients
            if clients is None:
                write = self.conn.write
                for buf in out:
                    write(buf)
                return
            send = self._send_to_clients
            for buf in out:
                send(buf)

    def fileno(self) -> int | None:
        """The descriptor to wait on for incoming traffic (None: poll instead, e.g. some serial ports)."""
        return self._fd

    # ---- sending

    def _send_command_long(self, command: int, confirmation: int, params) -> None:
        self.conn.mav.command_long_send(self.sysid, 1, command, confirmation, *params)
        self.counters["tx_commands"] += 1

    def _send_param_request_read(self, name: str) -> None:
        self.conn.mav.param_request_read_send(self.sysid, 1, name.encode(), -1)
        self.counters["tx_param_reads"] += 1

    def read_param(self, name: str, now: float | None = None) -> ParamRead:
        """Start a PARAM_REQUEST_READ of ``name`` (retransmission and timeout run in :meth:`tick`; the
        answer fills the returned record)."""
        return self.params.start(name, time.monotonic() if now is None else now)

    def send_heartbeat(self) -> None:
        """One HEARTBEAT as an onboard controller (MAV_TYPE_ONBOARD_CONTROLLER, autopilot INVALID)."""
        self.conn.mav.heartbeat_send(
            mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE
        )
        self.counters["tx_heartbeats"] += 1

    def start_heartbeat(self, period_s: float | None = None, now: float | None = None) -> None:
        """Send a heartbeat now and then every ``period_s`` from :meth:`tick` (default: the constructor's)."""
        if period_s is not None:
            self.heartbeat_period_s = float(period_s)
        self._next_heartbeat = time.monotonic() if now is None else now
        self.tick(self._next_heartbeat)

    def send_velocity(self, time_boot_ms: int, v_ned: np.ndarray) -> None:
        """SET_POSITION_TARGET_LOCAL_NED: velocity [m/s, world NED], frame LOCAL_NED, mask 1479, yaw_rate 0."""
        self.conn.mav.set_position_target_local_ned_send(
            int(time_boot_ms) & 0xFFFFFFFF,
            self.sysid,
            1,
            mavlink.MAV_FRAME_LOCAL_NED,
            VELOCITY_TYPE_MASK,
            0.0, 0.0, 0.0,
            float(v_ned[0]), float(v_ned[1]), float(v_ned[2]),
            0.0, 0.0, 0.0,
            0.0, 0.0,
        )
        self.counters["tx_setpoints"] += 1
        if time_boot_ms == NOT_A_SAMPLE_MS:  # a stream setpoint (lifecycle, keepalive): it answers no sample
            self.counters["tx_setpoints_streamed"] += 1

    def command(self, name: str, command: int, params, now: float | None = None) -> PendingCommand:
        """Start a COMMAND_LONG (ack wait and retransmission run in :meth:`tick`)."""
        return self.commands.start(name, command, params, time.monotonic() if now is None else now)

    def request_interval(self, msg_id: int, rate_hz: float | None, now: float | None = None) -> PendingCommand:
        """MAV_CMD_SET_MESSAGE_INTERVAL for ``msg_id`` at ``rate_hz`` (None: stop the message, interval −1)."""
        interval = -1 if rate_hz is None else 1e6 / rate_hz
        return self.command(f"interval_{msg_id}", mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                            (msg_id, interval, 0, 0, 0, 0, 0), now)

    # ---- timers

    def next_deadline(self) -> float:
        """When :meth:`tick` has work next [s, monotonic]: heartbeat or command retransmission/timeout."""
        if not self.commands.pending and not self.params.pending:  # in flight: asked per agent and event
            return self._next_heartbeat
        return min(self._next_heartbeat, self.commands.next_deadline(), self.params.next_deadline())

    def tick(self, now: float) -> None:
        """Send the heartbeat when due; retransmit due commands and finish timed-out ones."""
        if now >= self._next_heartbeat:
            try:
                self.send_heartbeat()
            except OSError:
                pass  # transient send error (e.g. no client address yet); the next beat retries
            # a late beat does not make up for the missed ones: the next is one period on
            self._next_heartbeat = max(self._next_heartbeat + self.heartbeat_period_s, now)
        if self.commands.pending:
            self.finished.extend(self.commands.tick(now))
        if self.params.pending:
            self.params.tick(now)  # a timed-out read says so itself (ParamRead.timed_out)

    # ---- receiving

    def read(self, now: float | None = None) -> bool:
        """Parse everything queued on the connection (no waiting); True if a new ATTITUDE_QUATERNION came."""
        now = time.monotonic() if now is None else now
        self._new_attitude = False
        if self._udp:
            self._read_datagrams(now)
        else:
            while True:
                try:
                    msg = self.conn.recv_msg()
                except (OSError, ValueError) as exc:
                    raise LinkError(f"MAVLink connection {self.url!r} failed: {exc}") from None
                if msg is None:
                    break
                self._handle(msg, now)
        return self._new_attitude

    def _new_parser(self):
        p = new_parser(self.sysid, MAV_COMP_ID_ONBOARD_COMPUTER)
        if self.conn.mav.signing.secret_key is not None:
            # the connection's signing state, shared so replay checks see every frame
            signing.attach(p, self.conn.mav.signing)
        return p

    def _read_datagrams(self, now: float) -> None:
        """UDP: parse every queued datagram on its own; a torn tail is dropped (counted rx_bad)."""
        conn = self.conn
        if self._parser is None:
            self._parser = self._new_parser()
        clients = self._clients
        if clients is not None:
            sock, fd, inq = conn.port, self._fd, self._inq
        while True:
            if clients is None:
                try:
                    data = conn.recv()
                except (OSError, ValueError) as exc:
                    raise LinkError(f"MAVLink connection {self.url!r} failed: {exc}") from None
                if not data:
                    return
            else:
                try:
                    data, addr = sock.recvfrom(mavutil.UDP_MAX_PACKET_LEN)
                except (BlockingIOError, InterruptedError):
                    return
                except OSError as exc:
                    if exc.errno == errno.ECONNREFUSED:  # as mavudp.recv: an ICMP error of an earlier send
                        return
                    raise LinkError(f"MAVLink connection {self.url!r} failed: {exc}") from None
                if addr not in clients:  # as mavudp.recv: later sends go to every address heard from
                    clients.add(addr)
                    conn.clients_last_alive[addr] = time.time()
                if not data:
                    return
            dg = parse_datagram(self._parser, data)
            msgs = dg.messages
            if dg.error is not None:
                self.counters["rx_bad"] += 1
            if dg.torn:
                self.counters["rx_bad"] += 1
                self._parser = self._new_parser()
            for m in msgs:  # (no conn.post_message: nothing reads pymavlink's per-type cache)
                self._handle(m, now)
            if clients is not None:
                # anything more queued? FIONREAD (0.9 µs) instead of a recvfrom that fails with EAGAIN (2.5–2.9 µs,
                # the exception): the loop reads one datagram per turn in the usual case. 0 is also an empty
                # datagram: the socket stays readable and the next read takes it.
                fcntl.ioctl(fd, termios.FIONREAD, inq)
                if inq == _NONE_QUEUED:
                    return

    def take_finished(self) -> list[PendingCommand]:
        """Commands that finished since the last call (acked or timed out)."""
        out, self.finished = self.finished, []
        return out

    def _handle(self, msg, now: float) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self.counters["rx_bad"] += 1
            return
        if msg.get_srcSystem() != self.sysid or msg.get_srcComponent() != MAV_COMP_ID_AUTOPILOT:
            return
        self.counters["rx"] += 1
        v = self.view
        if mtype == "ATTITUDE_QUATERNION":
            v.attitude = AttitudeSample(
                int(msg.time_boot_ms),
                np.array([msg.q1, msg.q2, msg.q3, msg.q4]),
                np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed]),
                now,
            )
            self._new_attitude = True
        elif mtype == "LOCAL_POSITION_NED":
            v.local = LocalPosition(
                int(msg.time_boot_ms), np.array([msg.x, msg.y, msg.z]), np.array([msg.vx, msg.vy, msg.vz]), now
            )
        elif mtype == "HEARTBEAT":
            if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                return
            v.autopilot = int(msg.autopilot)
            v.base_mode = int(msg.base_mode)
            v.custom_mode = int(msg.custom_mode)
            v.system_status = int(msg.system_status)
            v.heartbeat_wall = now
        elif mtype == "COMMAND_ACK":
            done = self.commands.on_ack(int(msg.command), int(msg.result), now)
            if done is not None:
                self.finished.append(done)
        elif mtype == "EXTENDED_SYS_STATE":
            v.landed_state = int(msg.landed_state)
        elif mtype == "GLOBAL_POSITION_INT":
            v.global_pos = GlobalPosition(
                int(msg.time_boot_ms), msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3, msg.relative_alt * 1e-3, now
            )
        elif mtype == "PARAM_VALUE":
            if self.params.pending:
                self.params.on_value(_param_id(msg.param_id), msg.param_value, msg.param_type)
        elif mtype == "STATUSTEXT":
            v.statustexts.append((int(msg.severity), str(msg.text)))
        elif mtype == "NAMED_VALUE_INT" and msg.name == RELEASE_VALUE_NAME:
            value = int(msg.value)
            v.gate_pending = value == GATE_PENDING
            if not v.gate_pending:
                v.released_ms = value

    def dialect(self) -> str | None:
        """The autopilot's registry name (:func:`loadshare.bridge.autopilots.names`) once a HEARTBEAT
        from (sysid, 1) arrived, else None.

        Raises
        ------
        LinkError
            The vehicle is an autopilot that is not registered.
        """
        if self.view.autopilot is None:
            return None
        ap = autopilots.by_heartbeat(self.view.autopilot)
        if ap is None:
            known = ", ".join(f"{a.label} ({a.heartbeat})" for a in map(autopilots.get, autopilots.names()))
            raise LinkError(
                f"vehicle sysid {self.sysid} on {self.url} is autopilot {self.view.autopilot}, none of {known}"
            )
        return ap.name

    def no_heartbeat_error(self, timeout_s: float) -> LinkError:
        """The error for no HEARTBEAT within ``timeout_s`` (one line)."""
        return LinkError(f"no HEARTBEAT from vehicle sysid {self.sysid} comp 1 on {self.url} within {timeout_s:g} s")

    def close(self) -> None:
        """Send what is held, then close the connection (no more heartbeats)."""
        self._next_heartbeat = math.inf
        try:
            self.flush()
        except OSError:
            pass  # the peer is gone: nothing to deliver to
        self.conn.close()
