"""``loadshare plant``: the payload and all n AMs served as MAVLink 2 vehicles over UDP.

One non-blocking UDP socket per vehicle, bound to ``host:local_port(i)``; a single
selector loop serves all of them. Each vehicle sends to ``host:offboard_port(i)``,
to the GCS port (if not 0) and to every address it has heard valid MAVLink from.
Clocks follow system contract 4 (lockstep / real time); see docs/plant.md.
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

from loadshare.bridge import signing
from loadshare.bridge.errors import UserError
from loadshare.bridge.frames import rotate, rotate_inverse
from loadshare.bridge.mav import MAV_COMP_ID_AUTOPILOT, mavlink, new_parser, parse_datagram
from loadshare.bridge.ports import layout
from loadshare.bridge.records import TruthRecorder
from loadshare.bridge.scenario import Scenario, add_override_arguments, scenario_from_args
from loadshare.plant import telemetry
from loadshare.plant.dialect import BootProfile
from loadshare.plant.dynamics import Plant
from loadshare.plant.faults import LinkFaults
from loadshare.plant.stats import LoopStats
from loadshare.plant.vehicle import Vehicle

__all__ = ["add_arguments", "run", "PlantServer"]

log = logging.getLogger("loadshare.plant")


_MAX_PEERS = 8
_HEARTBEAT_WALL_S = 1.0


def _event(event: str, **fields) -> None:
    """One structured log line: ``event=NAME key=value ...``."""
    if log.isEnabledFor(logging.INFO):
        log.info("event=%s %s", event, " ".join(f"{k}={v}" for k, v in fields.items()))


class _Link:
    """The UDP side of one vehicle: socket, destinations, parsers, encoder, tlog."""

    def __init__(self, i: int, sock: socket.socket, fixed: list[tuple[str, int]], tlog_path: Path | None):
        self.i = i
        self.sock = sock
        self.fixed = list(dict.fromkeys(fixed))
        self.peers: dict[tuple[str, int], object] = {}  # address -> parser
        self.dests = list(self.fixed)
        self.tlog = open(tlog_path, "wb") if tlog_path else None
        self.send_errors = 0
        self.mav = mavlink.MAVLink(self, srcSystem=i + 1, srcComponent=MAV_COMP_ID_AUTOPILOT)
        self.signing = None  # shared pymavlink signing state when a key is set (bridge/signing.py)
        self.blocked = False  # link cut (plant/faults.py): nothing sent or accepted

    def sign_with(self, key: bytes) -> None:
        """Sign everything sent and accept only correctly signed frames (one state for all parsers)."""
        self.signing = signing.new_state(key)
        signing.attach(self.mav, self.signing)
        self.rejections = signing.Rejections(self.signing)
        for p in self.peers.values():
            signing.attach(p, self.signing)

    def new_parser(self):
        """A robust parser for one peer address (sharing the link's signing state)."""
        p = new_parser(self.i + 1, MAV_COMP_ID_AUTOPILOT)
        if self.signing is not None:
            signing.attach(p, self.signing)
        return p

    def write(self, buf: bytes) -> None:
        """File interface used by ``MAVLink.send``: one frame to every destination (+ tlog)."""
        if self.blocked:
            return
        for addr in self.dests:
            try:
                self.sock.sendto(buf, addr)
            except OSError:
                self.send_errors += 1
        if self.tlog:
            self.tlog.write(struct.pack(">Q", int(time.time() * 1e6)) + buf)

    def log_rx(self, buf: bytes) -> None:
        if self.tlog:
            self.tlog.write(struct.pack(">Q", int(time.time() * 1e6)) + bytes(buf))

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
        self.dests = list(dict.fromkeys(self.fixed + list(self.peers)))
        _event("peer", vehicle=self.i, addr=f"{addr[0]}:{addr[1]}")

    def close(self) -> None:
        if self.tlog and not self.tlog.closed:
            self.tlog.close()
        self.sock.close()


class PlantServer:
    """The plant process.

    Parameters
    ----------
    sc : Scenario
        Scenario (dialect and host already overridden as wanted).
    lockstep : bool
        Lockstep (True) or real-time clock.
    speed : float
        Real-time factor (sim seconds per wall second) of real-time pacing.
    out_dir : path or None
        Where truth.csv and vehicle{i}.tlog go; None = no records.
    lockstep_timeout_s : float
        Wall-clock watchdog of a vehicle that stops answering in lockstep.
    steps : int
        Control steps after the start gate before the plant exits.
    """

    def __init__(self, sc: Scenario, lockstep: bool, speed: float, out_dir: Path | None, lockstep_timeout_s: float, steps: int):
        self.sc = sc
        self.lockstep = lockstep
        self.speed = speed
        self.timeout = lockstep_timeout_s
        self.linger_s = 5.0
        self.steps = steps
        self.ts = sc.control_period_s
        self.plant = Plant.from_scenario(sc)
        self.payload_ned = np.asarray(sc.payload.position_ned_m, dtype=float)
        if sc.plant.start == "ground":  # every AM on the ground (NED z = 0) below its scenario position
            s = self.plant.state
            w = rotate(s.q, s.r)
            w[:, 2] = self.payload_ned[2]
            s.r = rotate_inverse(s.q, w)
        boot = BootProfile(sc.plant.boot, sc.plant.boot_ready_s or None)
        self.stop = False
        self.t = 0.0  # simulation time since boot [s]
        self.wall0 = time.monotonic()
        self.stats = LoopStats(sc.n)
        self.stats_path = out_dir / "plant_stats.json" if out_dir is not None else None
        lay = layout(sc)
        host = sc.network.host
        self.sel = selectors.DefaultSelector()
        self.links: list[_Link] = []
        self.vehicles: list[Vehicle] = []
        limit = max(50.0, 2.0 * sc.control.max_speed_mps)
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
        try:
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
                fixed = [(host, lay.offboard_port(i))] + ([(host, lay.gcs_port)] if lay.gcs_port else [])
                link = _Link(i, sock, fixed, out_dir / f"vehicle{i}.tlog" if out_dir else None)
                key = signing.key_for(sc, i)
                if key is not None:
                    link.sign_with(key)
                self.links.append(link)
                self.vehicles.append(Vehicle(i, sc.network.dialect, link.mav, limit, log=self._vlog, boot=boot,
                                             start=sc.plant.start, payload=sc.payload.present))
                self.sel.register(sock, selectors.EVENT_READ, i)
        except OSError:
            self.close()
            raise
        self.truth = TruthRecorder(out_dir / "truth.csv", sc.n, flush_every=1) if out_dir else None
        self.last_hb_wall = [-math.inf] * sc.n
        self.unresponsive = [False] * sc.n
        self.expect_stamp: int | None = None
        """Lockstep: the stamp every active vehicle must answer (None outside the stepping phase)."""
        self.answered = [False] * sc.n
        self.gating = False
        self.faults = LinkFaults(sc) if sc.faults.any else None
        self.step_k = 0
        self._sig_text_wall = [-math.inf] * sc.n
        _event("start", n=sc.n, dialect=sc.network.dialect, clock="lockstep" if lockstep else "realtime",
               local=f"{host}:{lay.local_port(0)}", offboard=f"{host}:{lay.offboard_port(0)}", gcs=lay.gcs_port)

    def _vlog(self, event: str, **fields) -> None:
        _event(event, **fields)

    # ------------------------------------------------------------------ I/O

    def wall(self) -> float:
        return time.monotonic() - self.wall0

    def _views(self, stamp_ms: int) -> telemetry.AmViews:
        s = self.plant.state
        views = telemetry.am_views(s.q, s.omega, s.r, s.v, self.payload_ned, stamp_ms)
        for i, v in enumerate(self.vehicles):  # height above the ground (NED z = 0) [m, up]
            v.set_altitude(-float(views.pos[i, 2]))
        return views

    def _send(self, i: int, msg) -> None:
        if msg is not None:
            self.links[i].mav.send(msg)

    def _emit(self, i: int, msg_id: int, views: telemetry.AmViews) -> None:
        m = telemetry.build(self.links[i].mav, msg_id, self.vehicles[i], views, i, int(time.time() * 1e6))
        if m is not None:
            self._send(i, m)
            if msg_id == 0:
                self.last_hb_wall[i] = self.wall()
            elif msg_id == 31:
                self.stats.on_attitude(i, views.time_boot_ms, self.vehicles[i].active)

    def _serve_due(self, i: int, views: telemetry.AmViews, sched_now: float, skip: tuple[int, ...] = ()) -> None:
        v = self.vehicles[i]
        v.set_schedule_clock(sched_now)
        for mid in v.schedule.due(sched_now):
            if mid not in skip:
                self._emit(i, mid, views)
        if self.wall() - self.last_hb_wall[i] >= _HEARTBEAT_WALL_S:
            self._emit(i, 0, views)

    def _drain_requests(self, i: int, views: telemetry.AmViews) -> None:
        v = self.vehicles[i]
        while v.requested:
            self._emit(i, v.requested.pop(0), views)

    def poll(self, timeout: float, stamp_ms: int) -> None:
        """Receive and handle everything that arrives within ``timeout`` [s wall]."""
        for key, _ in self.sel.select(max(0.0, timeout)):
            i = key.data
            link, veh = self.links[i], self.vehicles[i]
            while True:
                try:
                    data, addr = link.sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    veh.counters["recv_error"] += 1
                    break
                if link.blocked:
                    veh.counters["fault_cut_rx"] += 1
                    continue
                self._datagram(i, link, veh, data, addr, stamp_ms)

    def _datagram(self, i: int, link: _Link, veh: Vehicle, data: bytes, addr, stamp_ms: int) -> None:
        parser = link.parser(addr)
        dg = parse_datagram(parser, data)
        msgs = dg.messages
        if dg.error is not None:
            veh.counters["parse_error"] += 1
            _event("parse_error", vehicle=i, error=dg.error)
        if dg.torn:  # a datagram holds whole frames: drop a torn tail
            veh.counters["truncated"] += 1
            parser = link.new_parser()
            if addr in link.peers:
                link.peers[addr] = parser
        if link.signing is not None:
            self._count_signing(i, link, veh)
        good = False
        views = None
        for m in msgs:
            if m.get_type() != "BAD_DATA":
                good = True
                link.log_rx(m.get_msgbuf())
            if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and veh.accepts_target(m):
                self.stats.on_setpoint(i, int(m.time_boot_ms))
                if self.unresponsive[i]:
                    self.unresponsive[i] = False
                    _event("rejoin", vehicle=i, t=f"{self.t:.3f}")
                if self.expect_stamp is not None:
                    if int(m.time_boot_ms) != self.expect_stamp:
                        if veh.active:
                            # lockstep: an answer to an earlier sample is late; applying it would
                            # make the run depend on timing, so it is dropped
                            veh.counters["stale_setpoint"] += 1
                            continue
                        # an inactive vehicle (u = 0) takes its client's lifecycle stream, so a
                        # restarted agent can prove its stream and re-enter offboard mid-run
                    else:
                        self.answered[i] = True
                        if self.faults is not None and not self.gating and self._fault_setpoint(i, veh, m):
                            continue
            was_active = veh.active
            try:
                replies = veh.handle(m, self.t, self.wall(), self.plant.state.q)
            except Exception as exc:  # noqa: BLE001 - one bad message must not stop the plant
                veh.counters["handler_error"] += 1
                _event("handler_error", vehicle=i, msg=m.get_type(), error=repr(exc))
                replies = []
            if self.gating:
                # step 0 is stamped 0 like the gate: a stamp-0 setpoint of an active vehicle answers it
                if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and veh.active and int(m.time_boot_ms) == 0:
                    self.answered[i] = True
                elif was_active and not veh.active:
                    self.answered[i] = False
            for r in replies:
                self._send(i, r)
            if veh.requested:
                views = views or self._views(stamp_ms)
                self._drain_requests(i, views)
        if good:
            link.add_peer(addr, parser)
        elif msgs:
            veh.counters["garbage_datagram"] += 1

    def _fault_setpoint(self, i: int, veh: Vehicle, m) -> bool:
        """Link loss/latency of a lockstep setpoint (plant/faults.py); True = not handled now."""
        f = self.faults
        stamp = int(m.time_boot_ms)
        if f.dropped(i, stamp):
            veh.counters["fault_setpoint_dropped"] += 1
            return True
        if f.delays():
            f.queue(i, self.step_k, stamp, m)
            return True
        return False

    def _deliver_delayed(self, k: int) -> None:
        """Hand the setpoints delayed to step ``k`` to their vehicles (converted at this step)."""
        for i, m in self.faults.due(k):
            for r in self.vehicles[i].handle(m, self.t, self.wall(), self.plant.state.q):
                self._send(i, r)

    def _apply_cuts(self, t: float) -> None:
        for i, link in enumerate(self.links):
            cut = self.faults.cut(i, t)
            if cut != link.blocked:
                link.blocked = cut
                _event("fault_cut" if cut else "fault_cut_end", vehicle=i, t=f"{t:.3f}")

    def _count_signing(self, i: int, link: _Link, veh: Vehicle) -> None:
        """Count frames pymavlink's signing refused; one STATUSTEXT per second at most."""
        unsigned, bad = link.rejections.take()
        if unsigned or bad:
            veh.counters["unsigned_rejected"] += unsigned
            veh.counters["bad_signature"] += bad
            now = self.wall()
            if now - self._sig_text_wall[i] >= 1.0:
                self._sig_text_wall[i] = now
                _event("signature_reject", vehicle=i, t=f"{self.t:.3f}", unsigned=unsigned, bad=bad)
                self._send(i, veh.text(4, f"Rejected {unsigned} unsigned, {bad} badly signed MAVLink frames"))

    def flush(self) -> None:
        for link in self.links:
            if link.tlog:
                link.tlog.flush()

    # ------------------------------------------------------------------ clocks

    def _all_active(self) -> bool:
        return all(v.active for v in self.vehicles)

    def _gate_tick(self, views: telemetry.AmViews, sched_now: float) -> None:
        for i, v in enumerate(self.vehicles):
            for m in v.tick(self.t, self.wall()):
                self._send(i, m)
            self._serve_due(i, views, sched_now)
        self.flush()

    def _truth_row(self, t: float) -> None:
        """Truth row of the current state at time ``t`` [s since the start gate]."""
        if self.truth:
            s = self.plant.state
            self.truth.write(t, s.q, s.omega, s.r, s.v)

    def run_lockstep(self) -> int:
        """Contract 4, lockstep. Returns the exit status."""
        # Gate: sim time frozen at 0, wall-clock paced service, stamps 0.
        next_tick = self.wall()
        self.gating = True
        while not self.stop:
            self.poll(next_tick - self.wall(), 0)
            if self.wall() < next_tick:
                continue
            self._gate_tick(self._views(0), self.wall())
            next_tick += self.ts
            if self.wall() - next_tick > 0.5:
                next_tick = self.wall()
            if self._all_active():
                break
        self.gating = False
        if self.stop:
            return 0
        _event("gate_open", t="0.000", wall=f"{self.wall():.3f}")
        self.stats.mark("gate_open")
        answered0 = [a and v.active for a, v in zip(self.answered, self.vehicles, strict=False)]
        self.expect_stamp = 0
        for v in self.vehicles:
            v.schedule.reset(0.0)
        for k in range(self.steps + 1):
            if self.stop:
                break
            self.t = k * self.ts
            self.step_k = k
            if self.faults is not None:
                self._apply_cuts(self.t)
            stamp = int(round(self.t * 1000))
            self._truth_row(self.t)
            views = self._views(stamp)
            for i, v in enumerate(self.vehicles):
                for m in v.tick(self.t, self.wall()):
                    self._send(i, m)
                self._emit(i, 32, views)
                self._emit(i, 31, views)
                self._serve_due(i, views, self.t, skip=(31, 32))
            self.flush()
            if k == self.steps:
                break
            self._wait_step(stamp, views, answered0 if k == 0 else None)
            if self.faults is not None and self.faults.delays():
                self._deliver_delayed(k)
            u = np.array([v.u_applied(self.plant.state.q) for v in self.vehicles])
            self.plant.advance(u, self.sc.substeps)
        if not self.stop:
            _event("end", t=f"{self.t:.3f}", steps=self.steps)
            self.stats.mark("end")
            self._linger()
        return 0

    def _linger(self) -> None:
        """After the last step: time frozen, keep serving until every vehicle left offboard/guided.

        Agents stop at the end of the scenario by switching their vehicle to a hold, which
        needs an ACK and a heartbeat showing the new mode; a vehicle that vanished at the
        end would make each agent wait for its heartbeat timeout instead. Bounded by
        ``linger_s`` of wall time; once no vehicle is active a last heartbeat goes out.
        """
        stamp = int(round(self.t * 1000))
        views = self._views(stamp)
        deadline = self.wall() + self.linger_s
        while not self.stop and self.wall() < deadline and any(v.active for v in self.vehicles):
            self.poll(0.02, stamp)
            for i in range(self.sc.n):
                if self.wall() - self.last_hb_wall[i] >= _HEARTBEAT_WALL_S:
                    self._emit(i, 0, views)
            self.flush()
        for i in range(self.sc.n):
            self._emit(i, 0, views)
        self.flush()
        _event("linger_done", t=f"{self.t:.3f}", active=sum(v.active for v in self.vehicles))

    def _wait_step(self, stamp: int, views: telemetry.AmViews, answered: list[bool] | None) -> None:
        self.expect_stamp = stamp
        self.answered = list(answered) if answered else [False] * self.sc.n
        sent = self.wall()
        while not self.stop:
            waiting = [
                i for i, v in enumerate(self.vehicles)
                if v.active and not self.unresponsive[i] and not self.answered[i] and not self.links[i].blocked
            ]
            now = self.wall()
            if not waiting:
                pace_until = sent + self.ts / self.speed
                if any(self.answered) or now >= pace_until:
                    break
                self.poll(min(pace_until - now, 0.05), stamp)
                continue
            if now - sent > self.timeout:
                for i in waiting:
                    self.unresponsive[i] = True
                    _event("watchdog", vehicle=i, t=f"{self.t:.3f}", waited_s=f"{now - sent:.2f}")
                    self._send(i, self.vehicles[i].text(4, f"Plant: vehicle {i + 1} stopped answering setpoints"))
                continue
            self.poll(min(0.05, self.timeout - (now - sent) + 1e-3), stamp)
            for i in range(self.sc.n):  # wall-clock heartbeats while waiting
                if self.wall() - self.last_hb_wall[i] >= _HEARTBEAT_WALL_S:
                    self._emit(i, 0, views)
            self.flush()

    def run_realtime(self) -> int:
        """Contract 4, real time paced at ``speed``. Returns the exit status."""
        k = 0
        start_k: int | None = None
        base_wall = self.wall()
        while not self.stop:
            target = base_wall + (k * self.ts) / self.speed
            now = self.wall()
            if now < target:
                self.poll(target - now, int(round(self.t * 1000)))
                continue
            if now - target > 0.5:
                _event("overrun", t=f"{self.t:.3f}", behind_s=f"{now - target:.3f}")
                base_wall = now - (k * self.ts) / self.speed
            self.t = k * self.ts
            if self.faults is not None:
                self._apply_cuts(self.t)
            if start_k is None and self._all_active():
                start_k = k
                _event("gate_open", t=f"{self.t:.3f}", wall=f"{now:.3f}")
                self.stats.mark("gate_open")
            stamp = int(round(self.t * 1000))
            views = self._views(stamp)
            if start_k is not None:
                self._truth_row((k - start_k) * self.ts)
            for i, v in enumerate(self.vehicles):
                for m in v.tick(self.t, now):
                    self._send(i, m)
                self._serve_due(i, views, self.t)
            self.flush()
            if start_k is not None:
                if k - start_k >= self.steps:
                    _event("end", t=f"{self.t:.3f}", steps=self.steps)
                    self.stats.mark("end")
                    self._linger()
                    break
                u = np.array([v.u_applied(self.plant.state.q) for v in self.vehicles])
                self.plant.advance(u, self.sc.substeps)
            k += 1
        return 0

    def close(self) -> None:
        """Flush records and release the sockets."""
        if getattr(self, "truth", None):
            self.truth.close()
        if getattr(self, "stats_path", None) is not None:
            self.stats.write(self.stats_path, self.ts, self.steps)
        for link in self.links:
            try:
                self.sel.unregister(link.sock)
            except (KeyError, ValueError):
                pass
            link.close()
        for i, v in enumerate(self.vehicles):
            if v.counters:
                _event("counters", vehicle=i, **dict(sorted(v.counters.items())))


# ---------------------------------------------------------------------- CLI


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``loadshare plant``."""
    p.add_argument("scenario", help="scenario TOML file")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", dest="lockstep", action="store_true", default=True,
                      help="simulated time advances only when every active vehicle answered (default)")
    mode.add_argument("--realtime", dest="lockstep", action="store_false", help="simulated time follows the wall clock")
    p.add_argument("--speed", type=float, default=1.0, help="real-time factor (sim s per wall s), default 1")
    p.add_argument("--dialect", choices=("px4", "ardupilot"), default=None, help="autopilot to imitate (default: scenario)")
    p.add_argument("--out", type=Path, default=None, help="directory for truth.csv and vehicle{i}.tlog (default: none)")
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


def run(args: argparse.Namespace) -> int:
    """Run ``loadshare plant``."""
    _setup_logging(args.log_level)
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
    try:
        server = PlantServer(sc, args.lockstep, args.speed, args.out, args.lockstep_timeout, sc.steps)
    except OSError as exc:
        raise UserError(str(exc)) from None
    server.linger_s = args.linger

    def _stop(signum, _frame):
        server.stop = True
        _event("signal", signal=signal.Signals(signum).name)

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        return server.run_lockstep() if args.lockstep else server.run_realtime()
    finally:
        server.close()
        for s, h in old.items():
            signal.signal(s, h)
