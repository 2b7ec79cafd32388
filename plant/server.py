"""``loadshare plant``: the payload and all n AMs served as MAVLink 2 vehicles over UDP.

One non-blocking UDP socket per vehicle, bound to ``host:local_port(i)``; a single
selector loop serves all of them. Each vehicle sends to ``host:offboard_port(i)``,
to the GCS port (if not 0) and to every address it has heard valid MAVLink from.
When to publish, step and open the start gate is decided by :class:`~loadshare.plant.clock.Clock`
(real time or lockstep, docs/plant.md); this module does the sockets, the records and the
packets around it. Events go to the log (stderr, ``event=NAME key=value``, for humans) and,
with ``--events FILE``, as JSON lines to FILE (:class:`loadshare.bridge.events.EventWriter`).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import selectors
import signal
import socket
import struct
import sys
import time
from pathlib import Path

import numpy as np

from loadshare.bridge import autopilots, signing
from loadshare.bridge.affinity import parse_cpus, pin
from loadshare.bridge.errors import UserError
from loadshare.bridge.events import EventWriter, NullEvents, format_fields
from loadshare.bridge.gc_schedule import GcSchedule
from loadshare.bridge.mav import (
    GATE_PENDING,
    MAV_COMP_ID_AUTOPILOT,
    NOT_A_SAMPLE_MS,
    RELEASE_VALUE_NAME,
    mavlink,
    new_parser,
    parse_datagram,
)
from loadshare.bridge.ports import layout
from loadshare.bridge.records import TruthRecorder
from loadshare.bridge.scenario import Scenario, add_override_arguments, scenario_from_args
from loadshare.plant import telemetry
from loadshare.plant.clock import (
    ANSWER,
    RUNNING,
    STALE,
    Advance,
    Clock,
    End,
    GateOpen,
    LingerDone,
    Note,
    Publish,
    Resend,
    Text,
)
from loadshare.plant.dialect import BootProfile
from loadshare.plant.dynamics import Plant
from loadshare.plant.faults import DROPPED, link_faults
from loadshare.plant.motion import scenario_params
from loadshare.plant.stats import LoopStats
from loadshare.plant.vehicle import Vehicle

__all__ = ["add_arguments", "run", "PlantServer", "Notes"]

log = logging.getLogger("loadshare.plant")

_MAX_PEERS = 8
_RECORD_FLUSH_S = 0.1
"""Wall seconds between flushes of the tlogs and truth.csv (one write per file, not one per step)."""
_HEARTBEAT_WALL_S = 1.0
_MAX_DATAGRAM = 1472
"""Bytes of MAVLink frames packed into one UDP datagram at most (an Ethernet MTU less IP/UDP headers)."""
_MAX_PASSES = 64
"""Receive passes (one datagram per ready socket each) of one :meth:`PlantServer.poll` at most."""

_HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT
_ATTITUDE_QUATERNION = mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
_SAMPLE = telemetry.SAMPLE_MESSAGES
_SETPOINT = "SET_POSITION_TARGET_LOCAL_NED"
_OFFBOARD, _GCS = telemetry.Link.OFFBOARD, telemetry.Link.GCS


class Notes:
    """The plant's events: one JSON line each in the events file and one human log line.

    Parameters
    ----------
    events : EventWriter or NullEvents
        Where the JSON lines go.
    """

    def __init__(self, events: EventWriter | NullEvents):
        self.events = events

    def __call__(self, event: str, **fields) -> None:
        """Emit ``event`` with JSON-ready ``fields`` (``vehicle`` an int index, ``t`` a float)."""
        self.events.emit(event, **fields)
        if log.isEnabledFor(logging.INFO):
            log.info("event=%s %s", event, format_fields(fields))


class _WallClocks:
    """The wall clocks as the loop last read them: once per loop turn, once per receive pass (every datagram
    of it), once per publish (the tlog stamps, ``time_usec`` of SYSTEM_TIME / GPS_RAW_INT) and once per
    vehicle's sample (its send time, the monotonic clock only), not once per frame or message.

    Attributes: ``wall`` [s, monotonic since the server started], ``unix_us`` [µs, UNIX time],
    ``tlog`` (``unix_us`` as a tlog record's 8-byte big-endian stamp).
    """

    __slots__ = ("_wall0", "wall", "unix_us", "tlog")

    def __init__(self, wall0: float):
        self._wall0 = wall0
        self.read()

    def read(self) -> float:
        """Read both clocks; returns ``wall``."""
        self.wall = time.monotonic() - self._wall0
        self.unix_us = int(time.time() * 1e6)
        self.tlog = struct.pack(">Q", self.unix_us)
        return self.wall

    def read_wall(self) -> float:
        """Read the monotonic clock only; returns ``wall``."""
        self.wall = time.monotonic() - self._wall0
        return self.wall


class _Channel:
    """One MAVLink link of a vehicle (PX4 SITL: one MAVLink instance): its own encoder (sequence numbers),
    destinations and send queue, on the vehicle's socket.

    Frames encoded with ``mav`` are collected and sent by :meth:`send_pending` as few datagrams
    as they fit in (one per destination per step): one wake-up of each receiver per step.
    """

    def __init__(self, link: _Link, kind: telemetry.Link, fixed: list[tuple[str, int]], tlog):
        self.link = link
        self.kind = kind
        self.fixed = list(dict.fromkeys(fixed))
        self.dests = list(self.fixed)
        self.tlog = tlog  # the offboard link's frames are recorded; the GCS link's are not
        self.mav = mavlink.MAVLink(self, srcSystem=link.i + 1, srcComponent=MAV_COMP_ID_AUTOPILOT)
        self._out = bytearray()

    def write(self, buf: bytes) -> None:
        """File interface used by ``MAVLink.send``: queue one frame (tlog: one record per frame)."""
        if self.link.blocked:
            return
        if self.tlog:
            self.tlog.write(self.link.clocks.tlog + buf)
        if not self._out:
            self.link.dirty.append(self)
        elif len(self._out) + len(buf) > _MAX_DATAGRAM:
            self.send_pending()
            self.link.dirty.append(self)
        self._out += buf

    def send_pending(self) -> None:
        """Send the queued frames as one datagram to every destination."""
        if not self._out:
            return
        data = bytes(self._out)
        self._out.clear()
        for addr in self.dests:
            try:
                self.link.sock.sendto(data, addr)
            except OSError:
                self.link.send_errors += 1


class _Link:
    """The UDP side of one vehicle: socket, its MAVLink links (:class:`_Channel`), parsers, tlog.

    A datagram from the GCS address belongs to the GCS link, any other to the offboard link (whose
    destinations are the offboard port and every other address heard from).
    """

    def __init__(self, i: int, sock: socket.socket, offboard: tuple[str, int], gcs: tuple[str, int] | None,
                 tlog_path: Path | None, notes: Notes, dirty: list, clocks: _WallClocks):
        self.i = i
        self.clocks = clocks  # shared by all links: the tlog stamps
        self.dirty = dirty  # shared by all links: the channels with frames queued
        self.sock = sock
        self.notes = notes
        self.peers: dict[tuple[str, int], object] = {}  # address -> parser
        self.tlog = open(tlog_path, "wb") if tlog_path else None
        self.send_errors = 0
        self.signing = None  # shared pymavlink signing state when a key is set (bridge/signing.py)
        self.blocked = False  # link cut (plant/faults.py): nothing sent or accepted
        self.offboard = _Channel(self, telemetry.Link.OFFBOARD, [offboard], self.tlog)
        self.gcs_addr = gcs
        self.gcs = _Channel(self, telemetry.Link.GCS, [gcs], None) if gcs is not None else None
        self.channels = [c for c in (self.offboard, self.gcs) if c is not None]
        self.mav = self.offboard.mav

    def channel(self, addr: tuple[str, int]) -> _Channel:
        """The link a datagram from ``addr`` came in on."""
        return self.gcs if self.gcs is not None and addr == self.gcs_addr else self.offboard

    def sign_with(self, key: bytes) -> None:
        """Sign everything sent and accept only correctly signed frames (one state for all parsers)."""
        self.signing = signing.new_state(key)
        for c in self.channels:
            signing.attach(c.mav, self.signing)
        self.rejections = signing.Rejections(self.signing)
        for p in self.peers.values():
            signing.attach(p, self.signing)

    def new_parser(self):
        """A robust parser for one peer address (sharing the link's signing state)."""
        p = new_parser(self.i + 1, MAV_COMP_ID_AUTOPILOT)
        if self.signing is not None:
            signing.attach(p, self.signing)
        return p

    def send(self, msg) -> None:
        """``msg`` on every link (heartbeats, texts): each packs it with its own sequence number."""
        for c in self.channels:
            c.mav.send(msg)

    def send_pending(self) -> None:
        for c in self.channels:
            c.send_pending()

    def log_rx(self, buf: bytes) -> None:
        if self.tlog:
            self.tlog.write(self.clocks.tlog + buf)

    def parser(self, addr: tuple[str, int]):
        p = self.peers.get(addr)
        if p is None:
            p = self.new_parser()
        return p

    def add_peer(self, addr: tuple[str, int], parser) -> None:
        if addr in self.peers:
            return
        if len(self.peers) >= _MAX_PEERS:
            self.peers.pop(next(iter(self.peers)))
        self.peers[addr] = parser
        ch = self.offboard
        ch.dests = list(dict.fromkeys(ch.fixed + [a for a in self.peers if a != self.gcs_addr]))
        self.notes("peer", vehicle=self.i, addr=f"{addr[0]}:{addr[1]}")

    def close(self) -> None:
        self.send_pending()
        if self.tlog and not self.tlog.closed:
            self.tlog.close()
        self.sock.close()


class _FleetView:
    """The vehicles as :class:`loadshare.plant.clock.Fleet` sees them."""

    def __init__(self, server: PlantServer):
        self._s = server

    def moving(self, i: int) -> bool:
        return self._s.vehicles[i].moving(self._s.plant.state.q)


class PlantServer:
    """The plant process: sockets, vehicles, dynamics and records around a :class:`Clock`.

    Parameters
    ----------
    sc : Scenario
        Scenario (dialect and host already overridden as wanted).
    lockstep : bool
        Lockstep (True) or real-time clock.
    speed : float
        Real-time factor (sim seconds per wall second) of wall-paced steps.
    out_dir : path or None
        Where truth.csv, vehicle{i}.tlog and plant_stats.json go; None = no records.
    lockstep_timeout_s : float
        Wall-clock watchdog of a vehicle that stops answering in lockstep.
    linger_s : float
        After the end, wall seconds to keep serving until every vehicle left offboard/guided.
    events : EventWriter or NullEvents, optional
        Where the structured events go (default: nowhere but the log).
    """

    def __init__(self, sc: Scenario, *, lockstep: bool, speed: float = 1.0, out_dir: Path | None = None,
                 lockstep_timeout_s: float = 5.0, linger_s: float = 5.0, events: EventWriter | NullEvents | None = None):
        self.sc = sc
        self.lockstep = lockstep
        self._settling = lockstep and sc.plant.start == "ground"
        """Lockstep ground start before the gate: the experiment must start from a state that is a function of
        the scenario alone, so the hold after an autopilot takeoff lasts, and ends at rest on its target, until
        the gate (``Vehicle.gate_hold``, docs/plant.md); not for a vehicle whose client is paced in real time."""
        self.notes = Notes(events if events is not None else NullEvents())
        self.ts = sc.control_period_s
        self.plant = Plant.from_scenario(sc, held=sc.payload.present, on_ground=sc.plant.start == "ground")
        self.payload_ned = np.asarray(sc.payload.position_ned_m, dtype=float)
        self.stop = False
        self.wall0 = time.monotonic()
        self._clocks = _WallClocks(self.wall0)
        self.stats = LoopStats(sc.n)
        self.gc = GcSchedule()
        """Python's collector on the loop's schedule (started by :func:`run`; a server driven otherwise keeps
        CPython's automatic collector)."""
        self.stats_path = out_dir / "plant_stats.json" if out_dir is not None else None
        self.faults = link_faults(sc)  # None when no link fault is configured: no step or answer calls into it
        self._standing = False  # lockstep: the last publish was a service tick at a stamp that stands still
        self.sel = selectors.DefaultSelector()
        self._dirty: list[_Channel] = []  # links with frames queued (sent at the end of each loop turn)
        self.links: list[_Link] = []
        self.vehicles: list[Vehicle] = []
        self.truth = None
        self.record_error: str | None = None
        """Why a record could not be written at exit (the CLI then fails with this line), else None."""
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
        try:
            self._open_links(out_dir)
        except OSError:
            self.close()
            raise
        self.truth = TruthRecorder(out_dir / "truth.csv", sc.n, flush_every=None) if out_dir else None
        self._next_record_flush = -math.inf  # wall time [s] of the next flush of the tlogs and truth rows
        self.last_hb_wall = [-math.inf] * sc.n
        self._hb_check = -math.inf  # wall time of the next look for a vehicle due a wall-clock heartbeat
        self._sig_text_wall = [-math.inf] * sc.n
        self._release_ms: int | None = None  # time_boot_ms of the start gate (bridge/mav.RELEASE_VALUE_NAME)
        self.clock = Clock(sc.n, self.ts, sc.steps, lockstep=lockstep, speed=speed, watchdog_s=lockstep_timeout_s,
                           linger_s=linger_s, payload=sc.payload.present, now=self.wall())
        self.fleet = _FleetView(self)
        for i, v in enumerate(self.vehicles):  # the clock knows each vehicle's mode as soon as it changes
            v.on_active = self._active_changer(i)
        self._views = self._views_at(0)
        # how a period is integrated is the scenario's, fixed for the run: chosen once, not asked each step
        self._integrate = self._integrate_ideal if sc.plant.vehicle_response == "ideal" else self._integrate_flown
        self._perform = {Publish: self._publish, Advance: self._advance, Resend: self._resend, GateOpen: self._gate_open,
                         End: self._end, LingerDone: self._linger_done, Note: self._note, Text: self._text}
        lay = layout(sc)
        host = sc.network.host
        self.notes("start", n=sc.n, dialect=sc.network.dialect, clock="lockstep" if lockstep else "realtime",
                   local=f"{host}:{lay.local_port(0)}", offboard=f"{host}:{lay.offboard_port(0)}", gcs=lay.gcs_port)

    def _open_links(self, out_dir: Path | None) -> None:
        sc = self.sc
        lay = layout(sc)
        host = sc.network.host
        limit = max(50.0, 2.0 * sc.control.max_speed_mps)
        boot = BootProfile(sc.plant.boot, sc.plant.boot_ready_s or None)
        motion_params = scenario_params(sc)
        for i in range(sc.n):
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                sock.bind((host, lay.local_port(i)))
            except OSError as exc:
                sock.close()
                raise OSError(f"cannot bind {host}:{lay.local_port(i)} (vehicle {i}): {exc.strerror}") from None
            sock.setblocking(False)
            # a burst of datagrams (a flood, or every client answering at once) must not be
            # dropped by the kernel while the loop steps: ask for 4 MB (capped at rmem_max)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
            gcs = (host, lay.gcs_port) if lay.gcs_port else None
            link = _Link(i, sock, (host, lay.offboard_port(i)), gcs, out_dir / f"vehicle{i}.tlog" if out_dir else None,
                         self.notes, self._dirty, self._clocks)
            key = signing.key_for(sc, i)
            if key is not None:
                link.sign_with(key)
            self.links.append(link)
            self.vehicles.append(Vehicle(i, sc.network.dialect, link.mav, limit, log=self.notes, boot=boot,
                                         start=sc.plant.start, payload=sc.payload.present,
                                         response=sc.plant.vehicle_response, motion_params=motion_params))
            self.vehicles[-1].gate_hold = self._settling
            self.sel.register(sock, selectors.EVENT_READ, i)

    def _active_changer(self, i: int):
        """What vehicle ``i`` calls when it became active or stopped being active: the clock hears of it."""
        note = self.clock.note_active
        return lambda active: note(i, active)

    def wall(self) -> float:
        """Monotonic wall clock [s since the server started]."""
        return time.monotonic() - self.wall0

    # ------------------------------------------------------------------ the loop

    def run(self) -> int:
        """Serve until the clock is done (or :attr:`stop`); returns the exit status."""
        clock, fleet = self.clock, self.fleet
        while not self.stop:
            for act in clock.update(self._clocks.read(), fleet):  # (a timer turn: the frames it sends get this stamp)
                self._perform[type(act)](act)
            now = self.wall()
            if now >= self._hb_check:
                self._wall_heartbeats(now)
            self._send_pending()
            if now >= self._next_record_flush:
                self._next_record_flush = now + _RECORD_FLUSH_S
                self._flush_records()
            if clock.done:
                break
            wake = min(clock.wake_at(now), self._hb_check, self._next_record_flush)
            # a due collection of Python's collector runs here, before a wait with nothing readable, not inside a
            # step's burst of samples or setpoints (bridge/gc_schedule.py)
            self.gc.before_sleep(wake - self.wall(), self._readable)
            self.poll(wake - self.wall())
        return 0

    def _readable(self) -> bool:
        """Some socket has a datagram waiting (no wait)."""
        return bool(self.sel.select(0))

    def _send_pending(self) -> None:
        """Send every channel's queued frames (sending queues nothing: the list does not change meanwhile)."""
        dirty = self._dirty
        if dirty:
            for ch in dirty:
                ch.send_pending()
            dirty.clear()

    # ------------------------------------------------------------------ what the clock asks for

    def _publish(self, p: Publish) -> None:
        """Telemetry of step ``p.k`` to every vehicle (its sample first), the vehicles' checks, records."""
        t = p.k * self.ts
        fault_t = p.experiment_t if self.lockstep else t  # docs/faults.md
        if fault_t is not None and self.faults is not None:
            self._apply_cuts(fault_t)
        views = self._views = self._views_at(p.stamp_ms)
        self._standing = self.lockstep and not p.step
        rows = views.pos_rows  # (heights: the ground is the NED origin's height, z = 0)
        force = self.lockstep and p.step
        wall = self._clocks.read()
        for i, v in enumerate(self.vehicles):
            v.set_altitude(-rows[i][2])
            for m in v.tick(t, wall):
                self._send(i, m)
            if self._settling and v.gate_hold and self.clock.vehicles[i].paced:
                v.open_gate()  # a client on its own clock (MAVSDK, MAVProxy) flies at once, as before the gate
            self.clock.note_autonomous(i, v.autonomous)
            v.set_schedule_clock(p.sched_s)
            link = self.links[i]
            offboard = v.schedules[_OFFBOARD]
            due = offboard.due(p.sched_s)
            # a standing stamp's sample goes again to a client that answered it only now and then (plant/clock.py)
            sample = p.step or not self.lockstep or self.clock.resend_sample(i, wall)
            for mid in _SAMPLE:
                if sample and (mid in due or (force and offboard.interval.get(mid) is not None)):
                    self._emit(i, mid, views)
            for mid in due:
                if mid not in _SAMPLE:
                    self._emit(i, mid, views)
            link.offboard.send_pending()  # at once: this vehicle's client computes while the next ones are encoded
            if link.gcs is not None:
                for mid in v.schedules[_GCS].due(p.sched_s):
                    self._emit(i, mid, views, link.gcs)
        # the records after the sends: they are not on the clients' path
        if p.step and p.experiment_t is not None and self.truth:
            s = self.plant.state
            self.truth.write(p.experiment_t, s.q, s.omega, s.r, s.v)

    def _flush_records(self) -> None:
        """Push the tlogs, then the truth rows, to the OS (a killed plant's truth never outruns its tlogs);
        a timer of the loop, so frames received while time stands still reach the files too, and at exit."""
        for link in self.links:
            if link.tlog and not link.tlog.closed:
                link.tlog.flush()
        if self.truth:
            self.truth.flush()

    def _resend(self, r: Resend) -> None:
        """The current step's sample again to one vehicle (unless its client stopped the stream)."""
        v = self.vehicles[r.vehicle]
        v.counters["sample_resent"] += 1
        for mid in _SAMPLE:
            if v.schedules[_OFFBOARD].interval.get(mid) is not None:
                self._emit(r.vehicle, mid, self._views)

    def _advance(self, a: Advance) -> None:
        """Integrate one control period with every vehicle's applied velocity."""
        if self.lockstep and self.faults is not None and self.clock.gate_k is not None:
            self._deliver_delayed(a.k - self.clock.gate_k)
        if not self.lockstep:
            # real time: the period is over; the answers already in the sockets belong to it
            self.poll(0.0)
        q = self.plant.state.q
        # lockstep ground start before the gate: an AM in control of its lockstep client stands still as its
        # client's first control sample showed it (position, velocity, motion model) until the gate, so the
        # experiment starts from a state that does not depend on how long the others took (docs/plant.md)
        # (with a velocity lag the state has no period-end velocity to keep: the AM flies on)
        still = a.in_control if (self._settling and a.held and self.sc.plant.velocity_lag_s == 0.0) else None
        if still:
            self._integrate_standing_still(q, still)
        else:
            self._integrate(q)
        if a.held and self._settling:
            self._settle()

    def _settle(self) -> None:
        """Lockstep before the gate: an AM whose hold after its takeoff has reached its target rests there."""
        heights = self.plant.heights()
        for i, v in enumerate(self.vehicles):
            h = v.settle(float(heights[i]))
            if h is not None:
                self.plant.hover(i, h)

    def _integrate_standing_still(self, q: np.ndarray, still: frozenset[int]) -> None:
        """Before the gate: the AMs in ``still`` keep their position and velocity, the others fly as usual."""
        v_now = self.plant.state.v
        if self.sc.plant.vehicle_response == "ideal":
            u = np.array([np.zeros(3) if i in still else v.u_applied(q) for i, v in enumerate(self.vehicles)])
            v_end = np.array([v_now[i] if i in still else u[i] for i in range(len(u))])
            self.plant.advance(u, self.sc.substeps, v_end=v_end)
            return
        flown = [(np.zeros(3), v_now[i].copy()) if i in still else v.flown(q, self.ts) for i, v in enumerate(self.vehicles)]
        self.plant.advance(np.array([f[0] for f in flown]), self.sc.substeps, v_end=np.array([f[1] for f in flown]))

    def _integrate_ideal(self, q: np.ndarray) -> None:
        """Ideal response: every vehicle flies its applied velocity over the period (the plant's v = u)."""
        self.plant.advance(np.array([v.u_applied(q) for v in self.vehicles]), self.sc.substeps)

    def _integrate_flown(self, q: np.ndarray) -> None:
        """Autopilot response: the motion models' mean velocity over the period, and its end velocity."""
        flown = [v.flown(q, self.ts) for v in self.vehicles]
        self.plant.advance(np.array([f[0] for f in flown]), self.sc.substeps, v_end=np.array([f[1] for f in flown]))

    def _gate_open(self, g: GateOpen) -> None:
        self.notes("gate_open", t=g.t, wall=g.wall)
        self._settling = False
        for v in self.vehicles:
            v.open_gate()
        self.stats.mark("gate_open")
        if self.plant.release():
            self.clock.forget_answers()  # the released payload spins: the held answers are outdated
        self._release_ms = self.clock.stamp_ms
        for i in range(self.sc.n):  # before the gate's sample: the clients count the experiment from it
            self._send_gate(i)

    def _send_gate(self, i: int) -> None:
        """NAMED_VALUE_INT ``RELEASE_VALUE_NAME`` to vehicle ``i``'s clients (bridge/mav.py): the gate's
        time_boot_ms, or ``GATE_PENDING`` while it is closed (a client then does not count its duration yet)."""
        value = GATE_PENDING if self._release_ms is None else self._release_ms
        self._send(i, self.links[i].mav.named_value_int_encode(self.clock.stamp_ms, RELEASE_VALUE_NAME.encode(), value))

    def _end(self, e: End) -> None:
        self.notes("end", t=e.t, steps=e.steps)
        self.stats.mark("end")

    def _linger_done(self, d: LingerDone) -> None:
        for i in range(self.sc.n):
            self._emit(i, _HEARTBEAT, self._views)
        self.notes("linger_done", t=d.t, active=d.active)

    def _note(self, n: Note) -> None:
        self.notes(n.event, **n.fields)

    def _text(self, x: Text) -> None:
        for i in range(self.sc.n) if x.vehicle is None else (x.vehicle,):
            self._send(i, self.vehicles[i].text(x.severity, x.text))

    # ------------------------------------------------------------------ sending

    def _views_at(self, stamp_ms: int) -> telemetry.AmViews:
        s = self.plant.state
        return telemetry.am_views(s.q, s.omega, s.r, s.v, self.payload_ned, stamp_ms)

    def _send(self, i: int, msg) -> None:
        """``msg`` of vehicle ``i`` on all its links."""
        if msg is not None:
            self.links[i].send(msg)

    def _emit(self, i: int, msg_id: int, views: telemetry.AmViews, channel: _Channel | None = None) -> None:
        """Message ``msg_id`` of vehicle ``i`` on one link (default: offboard; heartbeats go on every link)."""
        link = self.links[i]
        ch = channel or link.offboard
        m = telemetry.build(ch.mav, msg_id, self.vehicles[i], views, i, self._clocks.unix_us)
        if m is None:
            return
        if msg_id == _HEARTBEAT:
            # the gate (pending or open) before every heartbeat: a client that takes control on the HEARTBEAT
            # showing its mode knows by then whether to count its duration; a lost datagram or a late client
            self._send_gate(i)
            link.send(m)
            self.last_hb_wall[i] = self.wall()
            self.clock.on_heartbeat(i, self.last_hb_wall[i])
            return
        ch.mav.send(m)
        if msg_id == _ATTITUDE_QUATERNION and ch is link.offboard:
            sent = self._clocks.read_wall()  # this vehicle's sample goes out now (the latency's start)
            self.stats.on_attitude(i, views.time_boot_ms, self.vehicles[i].active, sent)
            if views.time_boot_ms == self.clock.stamp_ms:
                self.clock.on_sample(i, sent)

    def _wall_heartbeats(self, now: float) -> None:
        """A heartbeat from every vehicle whose last one is a wall second old (time may stand still)."""
        for i in range(self.sc.n):
            if now - self.last_hb_wall[i] >= _HEARTBEAT_WALL_S:
                self._emit(i, _HEARTBEAT, self._views)
        self._hb_check = min(self.last_hb_wall) + _HEARTBEAT_WALL_S

    def _drain_requests(self, i: int) -> None:
        v, link = self.vehicles[i], self.links[i]
        while v.requested:
            kind, mid = v.requested.pop(0)
            self._emit(i, mid, self._views, link.gcs if kind == _GCS and link.gcs is not None else link.offboard)

    # ------------------------------------------------------------------ receiving

    def poll(self, timeout: float) -> None:
        """Receive and handle everything that arrives within ``timeout`` [s wall], and what arrives meanwhile.

        One datagram per ready socket and pass, passes until no socket is ready: the selector is level-triggered,
        so a socket holding more is ready again in the next pass, and no ``recvfrom`` is made only to find a
        socket empty (one per vehicle and step before: a raised BlockingIOError, 2.2 µs, against 0.9 µs for the
        next pass's select). Datagrams that arrived while a pass handled the others are read without another
        wake-up. At most :data:`_MAX_PASSES` passes: under a flood the loop's timers still run.
        """
        select = self.sel.select
        ready = select(max(0.0, timeout))
        passes = 0
        while ready:
            self._clocks.read()  # every datagram of this pass arrived by now
            for key, _ in ready:
                self._receive(key.data)
            passes += 1
            if passes == _MAX_PASSES:
                return
            ready = select(0.0)

    def _receive(self, i: int) -> None:
        """One datagram from vehicle ``i``'s socket (the selector said it is ready)."""
        link = self.links[i]
        try:
            data, addr = link.sock.recvfrom(65535)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self.vehicles[i].counters["recv_error"] += 1
            return
        if link.blocked:
            self.vehicles[i].counters["fault_cut_rx"] += 1
            return
        self._datagram(i, data, addr)

    def _datagram(self, i: int, data: bytes, addr) -> None:
        """One received datagram: parse it, then hand every message to the clock and the vehicle."""
        link, veh = self.links[i], self.vehicles[i]
        msgs, parser = self._parse(i, data, addr)
        channel = link.channel(addr)
        good = False
        tlog = link.tlog
        for m in msgs:
            mtype = m.get_type()
            if mtype != "BAD_DATA":
                good = True
                if tlog:
                    link.log_rx(m.get_msgbuf())
            if mtype == _SETPOINT:
                # every setpoint that reached the plant, against the agents' link_tx_setpoints (run's soak summary)
                veh.counters["setpoints_received"] += 1
                if m.time_boot_ms == NOT_A_SAMPLE_MS:  # of them the stream setpoints (tools/soak.py)
                    veh.counters["setpoints_streamed_received"] += 1
                targeted = veh.accepts_target(m)  # asked once: the vehicle does not ask again
                if targeted and not self._setpoint_goes_on(i, m):
                    continue
                self._handle(i, m, channel, mtype, targeted)
            else:
                self._handle(i, m, channel, mtype)
        if good:
            if addr not in link.peers:
                link.add_peer(addr, parser)
        elif msgs:
            veh.counters["garbage_datagram"] += 1  # nothing but BAD_DATA in it

    def _parse(self, i: int, data: bytes, addr) -> tuple[list, object]:
        """Messages of a datagram (a torn tail dropped, signing rejections counted) and its parser."""
        link, veh = self.links[i], self.vehicles[i]
        parser = link.parser(addr)
        dg = parse_datagram(parser, data)
        if dg.error is not None:
            veh.counters["parse_error"] += 1
            self.notes("parse_error", vehicle=i, error=dg.error)
        if dg.torn:  # a datagram holds whole frames: drop a torn tail
            veh.counters["truncated"] += 1
            parser = link.new_parser()
            if addr in link.peers:
                link.peers[addr] = parser
        if link.signing is not None:
            self._count_signing(i)
        return dg.messages, parser

    def _setpoint_goes_on(self, i: int, m) -> bool:
        """Stamp bookkeeping of a setpoint; False when the clock drops it or a link fault holds it."""
        veh = self.vehicles[i]
        stamp = int(m.time_boot_ms)
        now = self._clocks.wall
        self.stats.on_setpoint(i, stamp, now)
        verdict = self.clock.on_setpoint(i, stamp, now)
        if verdict == STALE:
            # lockstep: an answer to an earlier sample is late; applying it would make the run
            # depend on timing, so it is dropped
            veh.counters["stale_setpoint"] += 1
            return False
        if verdict == ANSWER and self.faults is not None and self.clock.phase == RUNNING:
            return not self._fault_setpoint(i, m)
        return True

    def _handle(self, i: int, m, channel: _Channel, mtype: str, targeted: bool | None = None) -> None:
        """One message (of type ``mtype``) from a client on ``channel``: the replies go back on that link.
        ``targeted``: the vehicle's target check, when it was made already (``Vehicle.handle``)."""
        veh = self.vehicles[i]
        was = (veh.armed, veh.custom_mode)
        try:
            replies = veh.handle(m, self.clock.t, self._clocks.wall, self.plant.state.q, channel.kind, mtype=mtype,
                                 targeted=targeted)
        except Exception as exc:  # noqa: BLE001 - one bad message must not stop the plant
            veh.counters["handler_error"] += 1
            self.notes("handler_error", vehicle=i, msg=m.get_type(), error=repr(exc))
            replies = []
        for r in replies:
            channel.mav.send(r)
        if mtype != _SETPOINT:
            # a takeoff accepted changes what the clock waits for now, not at the next publish: a lockstep
            # clock standing on a stamp would wait for an answer its client (waiting for the takeoff) never sends
            self.clock.note_autonomous(i, veh.autonomous)
        if self._standing and (veh.armed, veh.custom_mode) != was:
            # time stands still: the 1 Hz heartbeat runs on wall seconds only, and a client confirms a
            # mode or arming by the HEARTBEAT (an ACK is not a change); it need not wait a wall second
            veh.counters["heartbeat_on_change"] += 1
            self._emit(i, _HEARTBEAT, self._views)
        if veh.requested:
            self._drain_requests(i)

    def _count_signing(self, i: int) -> None:
        """Count frames pymavlink's signing refused; one STATUSTEXT per second at most."""
        link, veh = self.links[i], self.vehicles[i]
        unsigned, bad = link.rejections.take()
        if unsigned or bad:
            veh.counters["unsigned_rejected"] += unsigned
            veh.counters["bad_signature"] += bad
            now = self.wall()
            if now - self._sig_text_wall[i] >= 1.0:
                self._sig_text_wall[i] = now
                self.notes("signature_reject", vehicle=i, t=self.clock.t, unsigned=unsigned, bad=bad)
                self._send(i, veh.text(mavlink.MAV_SEVERITY_WARNING,
                                       f"Rejected {unsigned} unsigned, {bad} badly signed MAVLink frames"))

    # ------------------------------------------------------------------ link faults

    def _fault_setpoint(self, i: int, m) -> bool:
        """Link loss/latency of a lockstep setpoint (plant/faults.py); True = not handled now."""
        held = self.faults.hold(i, self.clock.k - self.clock.gate_k, int(m.time_boot_ms), m)
        if held == DROPPED:
            self.vehicles[i].counters["fault_setpoint_dropped"] += 1
        return held is not None

    def _deliver_delayed(self, step: int) -> None:
        """Hand the setpoints delayed to experiment step ``step`` to their vehicles (converted now)."""
        for i, m in self.faults.due(step):
            for r in self.vehicles[i].handle(m, self.clock.t, self.wall(), self.plant.state.q):
                self.links[i].offboard.mav.send(r)

    def _apply_cuts(self, t: float) -> None:
        for i, cut in self.faults.cut_changes(t, len(self.links)):
            link = self.links[i]
            link.send_pending()
            link.blocked = cut
            self.clock.note_cut(i, cut)
            self.notes("fault_cut" if cut else "fault_cut_end", vehicle=i, t=t)

    # ------------------------------------------------------------------ exit

    def close(self) -> None:
        """Flush records and release the sockets."""
        self._flush_records()
        if self.truth:
            self.truth.close()
        if self.stats_path is not None:
            try:
                self.stats.write(self.stats_path, self.ts, self.sc.steps, extra={"gc": self.gc.summary()})
            except OSError as exc:  # e.g. --out removed meanwhile: the sockets are still released below
                self.record_error = f"cannot write {self.stats_path}: {exc.strerror or exc}"
                log.error("event=record_error %s", self.record_error)
        for link in self.links:
            try:
                self.sel.unregister(link.sock)
            except (KeyError, ValueError):
                pass
            link.close()
        for i, v in enumerate(self.vehicles):  # every vehicle, also one with nothing to count
            self.notes("counters", vehicle=i, counters=dict(sorted(v.counters.items())))


# ---------------------------------------------------------------------- CLI


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``loadshare plant``."""
    p.add_argument("scenario", help="scenario TOML file")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", dest="lockstep", action="store_true", default=False,
                      help="simulated time advances when every active lockstep vehicle answered its stamp")
    mode.add_argument("--realtime", dest="lockstep", action="store_false",
                      help="simulated time follows the wall clock (default)")
    p.add_argument("--speed", type=float, default=1.0, help="real-time factor (sim s per wall s), default 1")
    p.add_argument("--dialect", choices=autopilots.names(), default=None, help="autopilot to imitate (default: scenario)")
    p.add_argument("--out", type=Path, default=None, help="directory for truth.csv and vehicle{i}.tlog (default: none)")
    p.add_argument("--cpus", default=None, metavar="LIST",
                   help="run the plant on these CPU cores only, e.g. 0 or 0,2 (Linux; see loadshare run --pin-cpus)")
    p.add_argument("--events", type=Path, default=None, metavar="FILE",
                   help="append the plant's events to FILE as JSON lines (default: log only)")
    p.add_argument("--lockstep-timeout", type=float, default=5.0, metavar="S",
                   help="wall-clock seconds before a silent vehicle is no longer waited for (default 5)")
    p.add_argument("--host", default=None, help="address to bind and send to (default: scenario network.host)")
    add_override_arguments(p)
    p.add_argument("--linger", type=float, default=5.0, metavar="S",
                   help="after the end, keep serving up to S wall seconds until every vehicle left offboard (default 5)")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))


def _setup_logging(level: str) -> None:
    if not log.handlers:
        h = logging.StreamHandler(sys.stderr)
        h.setFormatter(logging.Formatter("ts=%(asctime)s level=%(levelname)s %(message)s"))
        log.addHandler(h)
        log.propagate = False
    log.setLevel(level)


def _scenario(args: argparse.Namespace) -> Scenario:
    """The scenario with the command line's overrides, checked."""
    sc = scenario_from_args(args.scenario, args)
    net = sc.network
    if args.dialect:
        net = dataclasses.replace(net, dialect=args.dialect)
    if args.host:
        net = dataclasses.replace(net, host=args.host)
    sc = dataclasses.replace(sc, network=net)
    if not (math.isfinite(args.speed) and args.speed > 0):
        raise UserError(f"--speed {args.speed} must be > 0")
    if not (math.isfinite(args.lockstep_timeout) and args.lockstep_timeout > 0):
        raise UserError(f"--lockstep-timeout {args.lockstep_timeout} must be > 0")
    if not (math.isfinite(args.linger) and args.linger >= 0):
        raise UserError(f"--linger {args.linger} must be >= 0")
    try:
        for i in range(sc.n):
            signing.key_for(sc, i)
    except signing.SigningKeyError as exc:
        raise UserError(str(exc)) from None
    return sc


def run(args: argparse.Namespace) -> int:
    """Run ``loadshare plant``."""
    if args.cpus is not None:
        pin(parse_cpus(args.cpus))  # first: every thread started later inherits the cores
    _setup_logging(args.log_level)
    sc = _scenario(args)
    events = EventWriter(args.events, "plant") if args.events else NullEvents()
    try:
        try:
            server = PlantServer(sc, lockstep=args.lockstep, speed=args.speed, out_dir=args.out,
                                 lockstep_timeout_s=args.lockstep_timeout, linger_s=args.linger, events=events)
        except OSError as exc:
            raise UserError(str(exc)) from None

        def _stop(signum, _frame):
            server.stop = True
            server.notes("signal", signal=signal.Signals(signum).name)

        old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
        # everything built so far (modules, the scenario, the vehicles) lives as long as the process: frozen,
        # out of the collector's reach (its collections no longer walk it in the loop), the start-up's garbage
        # first; from here on the loop runs the collector between steps (bridge/gc_schedule.py)
        server.gc.start()
        try:
            code = server.run()
        finally:
            server.gc.stop()
            server.close()
            for s, h in old.items():
                signal.signal(s, h)
        if server.record_error is not None:
            raise UserError(server.record_error)
        return code
    finally:
        events.close()
