"""``loadshare agent``: one AM's decentralized controller over MAVLink and Zenoh.

The agent connects to its vehicle (:mod:`loadshare.bridge.mavlink_link`), runs the
dialect's offboard lifecycle (:mod:`loadshare.agents.lifecycle`), then answers every
ATTITUDE_QUATERNION sample with exactly one velocity setpoint (contract 5):

1. q_IB = mavlink_quat_to_paper(q), ω = frd_to_paper_body(rates);
2. own position [m, world NED] (LOCAL_POSITION_NED, or GLOBAL_POSITION_INT about the
   scenario's reference point) is published on the neighbour bus *before* waiting;
3. neighbours' positions → paper world (NWU) → body: rel_j = R(q_IB)ᵀ (r_j − r_i);
4. u_i = AgentController.step(...) [m/s, body FLU]; v_ned = C_FLIP R(q_IB) u_i, sent in
   frame LOCAL_NED with type_mask 1479 (yaw_rate 0 holds the heading), stamped with the
   sample's time_boot_ms.

A neighbour that has not arrived (or is stale) drops its edge term: the agent keeps
flying on the remaining edges. See docs/agents.md.
"""

from __future__ import annotations

import argparse
import json
import resource
import signal
import time
from pathlib import Path

import numpy as np
import zenoh

from loadshare.agents.control import AgentController, Observation
from loadshare.agents.faults import agent_fault_options, bus_class
from loadshare.agents.lifecycle import Lifecycle, Status, make_lifecycle
from loadshare.agents.logs import EventLog
from loadshare.bridge.errors import UserError
from loadshare.bridge.frames import C_FLIP, frd_to_paper_body, mavlink_quat_to_paper, ned_to_paper_world, quat_rotmat
from loadshare.bridge.mav import NOT_A_SAMPLE_MS, mavlink, msg_name, result_name
from loadshare.bridge.mavlink_link import LinkError, MavlinkLink, geodetic_to_ned
from loadshare.bridge.neighbours import NeighbourBus
from loadshare.bridge.ports import layout
from loadshare.bridge.scenario import Scenario, add_override_arguments, scenario_from_args
from loadshare.bridge.signing import sign_connection
from loadshare.bridge.zenoh_config import add_zenoh_arguments, config_from_args

__all__ = ["add_arguments", "run", "Agent"]

STREAM_PERIOD_S = 0.05  # lifecycle setpoint stream: 20 Hz (PX4 needs >= 2 Hz, we promise >= 10)
CLIMB_SPEED_MPS = 1.0
KEEPALIVE_S = 0.25  # realtime only: re-send the last setpoint when telemetry pauses this long
VEHICLE_GONE_S = 3.0  # while leaving to hold: no heartbeat this long = the vehicle is gone


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``loadshare agent``."""
    parser.add_argument("--id", type=int, required=True, help="AM id, 0-based (vehicle system id = id + 1)")
    parser.add_argument("--scenario", required=True, metavar="FILE", help="scenario TOML file")
    parser.add_argument("--mavlink", metavar="URL", default=None,
                        help="pymavlink connection string (default: udpin on the vehicle's offboard port)")
    add_zenoh_arguments(parser)
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", dest="lockstep", action="store_true", default=True,
                      help="wait (bounded) for every neighbour's message of each sample (default)")
    mode.add_argument("--realtime", dest="lockstep", action="store_false",
                      help="wait at most 0.3 control periods for neighbours, then use the fresh ones")
    parser.add_argument("--heartbeat-timeout", type=float, default=10.0, metavar="S",
                        help="give up when the vehicle sends no HEARTBEAT for S seconds (default 10)")
    parser.add_argument("--realtime-wait", type=float, default=0.3, metavar="F",
                        help="real time: wait at most F control periods for the neighbours' same-step messages "
                             "(default 0.3; 0 = use the latest received at once)")
    parser.add_argument("--stats-dir", type=Path, default=None, metavar="DIR",
                        help="write agent{id}_stats.json (publish / neighbour receipt wall times) there at exit")
    parser.add_argument("--stop-setpoints-at", type=float, default=None, metavar="T",
                        help="fault injection: send no setpoints from sim time T [s] on (docs/faults.md)")
    add_override_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Run one agent until the scenario ends or a signal arrives; 0 on a clean stop."""
    sc = scenario_from_args(args.scenario, args)
    if not 0 <= args.id < sc.n:
        raise UserError(f"--id {args.id} is out of range for scenario {sc.name!r} (allowed: 0..{sc.n - 1})")
    if not args.heartbeat_timeout > 0:
        raise UserError(f"--heartbeat-timeout {args.heartbeat_timeout} must be > 0")
    url = args.mavlink or layout(sc).agent_url(args.id)
    zcfg = config_from_args(sc, args.id, args)
    key, stop_at = agent_fault_options(sc, args.id, args.stop_setpoints_at)
    agent = Agent(sc, args.id, url, zcfg, lockstep=args.lockstep, heartbeat_timeout_s=args.heartbeat_timeout)
    agent.mavlink_key, agent.stop_setpoints_at_s = key, stop_at
    if not 0.0 <= args.realtime_wait <= 1.0:
        raise UserError(f"--realtime-wait {args.realtime_wait} must be within 0..1 control periods")
    agent.realtime_wait = args.realtime_wait
    if args.stats_dir is not None:
        agent.stats = {"publish": [], "receive": {str(j): [] for j in agent.neighbours}}
        agent.stats_path = args.stats_dir / f"agent{args.id}_stats.json"
    return agent.run()


class Agent:
    """One agent process: link, lifecycle, neighbour bus and the control loop.

    Parameters
    ----------
    sc : Scenario
    agent_id : int
        0-based id; the vehicle is MAVLink system ``agent_id + 1``.
    url : str
        pymavlink connection string.
    zenoh_config : zenoh.Config
        Neighbour bus session configuration.
    lockstep : bool
        Bounded wait for the neighbours' messages of each stamp (True) or real-time waits.
    heartbeat_timeout_s : float
        Wall-clock bound on the first HEARTBEAT and on heartbeat gaps later.
    """

    def __init__(self, sc: Scenario, agent_id: int, url: str, zenoh_config, *, lockstep: bool = True,
                 heartbeat_timeout_s: float = 10.0):
        self.sc = sc
        self.id = agent_id
        self.url = url
        self.zenoh_config = zenoh_config
        self.lockstep = lockstep
        self.hb_timeout = heartbeat_timeout_s
        self.log = EventLog(agent_id)
        self.ctrl = AgentController(sc, agent_id)
        self.neighbours = self.ctrl.neighbours
        self.stop_reason: str | None = None
        self.counters = {
            "samples": 0, "setpoints": 0, "lifecycle_setpoints": 0, "keepalives": 0, "duplicates": 0,
            "wait_late": 0, "wait_missed": 0, "no_position": 0, "position_stamp_mismatch": 0,
        }
        self._seq = 0
        self._last_published: int | None = None
        self._bus = None
        self._last_stamp: int | None = None
        self._first_stamp: int | None = None
        self._z_start: float | None = None
        self._degraded = False
        self._last_v = np.zeros(3)
        self._last_send = 0.0
        self._hot_s = 0.0
        self._hot_max_s = 0.0
        self.realtime_wait = 0.3
        """Real time: bound on the neighbour wait [control periods]."""
        self.stats: dict | None = None
        """Benchmark records (``--stats-dir``): [stamp, time.monotonic()] of own publishes and neighbour receipts."""
        self.stats_path: Path | None = None
        self.mavlink_key: bytes | None = None
        """MAVLink 2 signing key (None = unsigned), bridge/signing.py."""
        self.stop_setpoints_at_s: float | None = None
        """Fault injection: no setpoints from this sim time [s] on."""
        self._sig_rejections = None
        ag = sc.agent
        self._ref = (ag.reference_lat_deg, ag.reference_lon_deg, ag.reference_alt_m)
        if ag.attitude_source == "scenario":
            q0 = np.asarray(sc.payload.initial_attitude, dtype=float)
            self._fixed_q = q0 / np.linalg.norm(q0)
            self._fixed_R = quat_rotmat(self._fixed_q)
        else:
            self._fixed_q = None
            self._fixed_R = None

    # ---- signals

    def _on_signal(self, signum, _frame) -> None:
        self.stop_reason = self.stop_reason or signal.Signals(signum).name

    # ---- position

    def position_ned(self, view) -> np.ndarray | None:
        """Own position [m, world NED] from the configured source, None if not received yet."""
        if self.sc.agent.position_source == "global":
            g = view.global_pos
            return None if g is None else geodetic_to_ned(g.lat_deg, g.lon_deg, g.alt_m, self._ref)
        return None if view.local is None else view.local.position_ned_m

    # ---- main

    def run(self) -> int:
        """Connect, fly the lifecycle and the control loop, leave to hold; returns the exit status."""
        old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            try:
                link = MavlinkLink(self.url, self.id + 1)
            except LinkError as exc:
                raise UserError(str(exc)) from None
            try:
                if self.mavlink_key is not None:
                    self._sig_rejections = sign_connection(link.conn, self.mavlink_key)
                link.start_heartbeat()
                try:
                    dialect = link.wait_heartbeat(self.hb_timeout)
                except LinkError as exc:
                    raise UserError(str(exc)) from None
                self.log.event("connected", url=self.url, sysid=self.id + 1, dialect=dialect,
                               autopilot=link.view.autopilot, custom_mode=link.view.custom_mode)
                if dialect != self.sc.network.dialect:
                    self.log.warning("dialect_differs", scenario=self.sc.network.dialect, vehicle=dialect)
                bus_cls, bus_kw = bus_class(self.sc, self.id, NeighbourBus)
                bus = bus_cls(self.sc.swarm, self.id, self.neighbours, range(self.sc.n), **bus_kw,
                                   config=self.zenoh_config, staleness_s=self.sc.control.staleness_s,
                                   # real time: vehicles' time_boot_ms are not one clock (real
                                   # autopilots count from their own boot), so age by receipt
                                   clock="sim" if self.lockstep else "wall",
                                   logger=self.log.child("neighbours"))
                try:
                    bus.open()
                except zenoh.ZError as exc:
                    raise UserError(f"cannot open the Zenoh neighbour bus: {exc}") from None
                try:
                    return self._fly(link, bus, dialect)
                finally:
                    bus.close()
            finally:
                link.close()
        finally:
            for s, h in old.items():
                signal.signal(s, h)
            self.log.close()

    def _request_rates(self, link: MavlinkLink) -> None:
        rate = self.sc.control.rate_hz
        wanted = [(mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, rate), (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, rate),
                  (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 2.0),
                  # ATTITUDE (Euler) duplicates ATTITUDE_QUATERNION: stopping it saves a third
                  # of the vehicle's per-step sends (None = stop, interval -1)
                  (mavlink.MAVLINK_MSG_ID_ATTITUDE, None)]
        if self.sc.agent.position_source == "global":
            wanted.append((mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, rate))
        for msg_id, hz in wanted:
            if hz is None:
                pc = link.command(f"interval_{msg_id}", mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, -1, 0, 0, 0, 0, 0))
            else:
                pc = link.request_interval(msg_id, hz)
            while not pc.done and self.stop_reason is None:
                link.poll(0.05)
            link.take_finished()
            name = msg_name(msg_id)
            if pc.accepted:
                self.log.event("message_interval", message=name, rate_hz="stop" if hz is None else hz, result="ACCEPTED")
            elif pc.done:
                self.log.warning("message_interval_refused", message=name, rate_hz=hz, result=result_name(pc.result))

    def _status(self, link: MavlinkLink, now: float, texts: list[tuple[int, str]]) -> Status:
        v = link.view
        pos = self.position_ned(v)
        alt = None
        if pos is not None:
            if self._z_start is None:
                self._z_start = float(pos[2])
            alt = -(float(pos[2]) - self._z_start)
        return Status(now=now, armed=v.armed, custom_mode=v.custom_mode, system_status=v.system_status,
                      landed_state=v.landed_state, altitude_m=alt, texts=texts)

    def _fly(self, link: MavlinkLink, bus, dialect: str) -> int:
        ag = self.sc.agent
        self._bus = bus
        self._request_rates(link)
        if self.lockstep and self.neighbours:
            ok = bus.wait_ready(2.5 * ag.lockstep_wait_s)
            self.log.event("neighbours_ready" if ok else "neighbours_missing", missing=bus.missing())
        lc = make_lifecycle(dialect, takeoff_alt_m=ag.takeoff_alt_m, arm_timeout_s=ag.arm_timeout_s,
                            end_state=ag.end_state)
        next_stream = 0.0
        pending = False
        exit_code = 0
        while True:
            timeout = 0.02 if not lc.active else 0.05
            new_att = link.poll(timeout)
            # a sample that arrived before the lifecycle handed over control is answered
            # as soon as it does (lockstep: the gate opens on activation and sends step 0 at once)
            pending = pending or new_att
            now = time.monotonic()
            if link.view.attitude is not None:
                self.log.sim_time_s = link.view.attitude.time_boot_ms / 1000.0
            for pc in link.take_finished():
                for ev, fields in lc.command_result(pc.name, pc.result, now):
                    self.log.event(ev, **fields)
            texts = []
            while link.view.statustexts:
                sev, text = link.view.statustexts.popleft()
                texts.append((sev, text))
                self.log.event("statustext", severity=sev, text=text)
            if lc.stopping and now - link.view.heartbeat_wall > VEHICLE_GONE_S:
                self.log.warning("vehicle_gone", seconds=round(now - link.view.heartbeat_wall, 1), phase=lc.phase)
                break  # e.g. the plant ended the scenario and exited: nothing left to command
            if now - link.view.heartbeat_wall > self.hb_timeout:
                self.log.warning("heartbeat_lost", seconds=round(now - link.view.heartbeat_wall, 1))
                if lc.stopping:
                    break  # the vehicle went away while we were leaving: nothing left to command
                self._summary(link, bus, lc)
                raise UserError(f"vehicle sysid {self.id + 1} on {self.url}: no HEARTBEAT for {self.hb_timeout:g} s")
            if self.stop_reason is not None:
                lc.request_stop(self.stop_reason)
            step = lc.update(self._status(link, now, texts))
            for ev, fields in step.log:
                self.log.event(ev, **fields)
            if step.command is not None:
                c = step.command
                link.command(c.name, c.command, c.params, now)
                self.log.event("command", name=c.name, command=c.command, params=list(c.params))
            if new_att and not lc.active:
                self._publish_only(link)  # neighbours see this AM from connect on (lockstep gate)
            if step.stream in ("zero", "climb") and now >= next_stream:
                v = np.zeros(3) if step.stream == "zero" else np.array([0.0, 0.0, -CLIMB_SPEED_MPS])
                link.send_velocity(NOT_A_SAMPLE_MS, v)
                self.counters["lifecycle_setpoints"] += 1
                next_stream = now + STREAM_PERIOD_S
            elif step.stream == "control":
                if pending:
                    pending = False
                    self._sample(link, bus)
                    if self.stop_reason == "end_of_scenario":
                        lc.request_stop(self.stop_reason)
                elif not self.lockstep and now - self._last_send > KEEPALIVE_S:
                    link.send_velocity(NOT_A_SAMPLE_MS, self._last_v)
                    self._last_send = now
                    self.counters["keepalives"] += 1
            if lc.finished:
                if lc.phase == "failed":
                    stopping = "active" in lc.history or self.stop_reason is not None
                    self.log.warning("lifecycle_failed", reason=lc.reason, history=",".join(lc.history))
                    if not stopping:
                        exit_code = 1
                break
        self._summary(link, bus, lc)
        if exit_code:
            raise UserError(f"vehicle sysid {self.id + 1}: {lc.reason}")
        return 0

    def _summary(self, link: MavlinkLink, bus, lc: Lifecycle) -> None:
        if self.stats is not None and self.stats_path is not None:

            ru = resource.getrusage(resource.RUSAGE_SELF)
            self.stats.update(cpu_user_s=ru.ru_utime, cpu_system_s=ru.ru_stime, max_rss_kb=ru.ru_maxrss,
                              samples=self.counters["samples"])
            self.stats_path.write_text(json.dumps(self.stats))
        n = max(self.counters["samples"], 1)
        self.log.event(
            "summary", stop=self.stop_reason or lc.phase, phases=",".join(lc.history), **self.counters,
            arm_refusals=lc.arm_refusals, hot_path_mean_us=round(1e6 * self._hot_s / n, 1),
            hot_path_max_us=round(1e6 * self._hot_max_s, 1),
            **{f"link_{k}": v for k, v in link.counters.items()},
            **{f"bus_{k}": v for k, v in bus.counters.items() if v},
            **self._fault_counters(),
        )

    def _fault_counters(self) -> dict:
        out = {}
        if self._sig_rejections is not None:
            st = self._sig_rejections.state
            out["sig_rejected_unsigned"] = max(0, st.reject_count - st.badsig_count)
            out["sig_bad_signature"] = st.badsig_count
        return out

    def _next_seq(self, stamp: int) -> int:
        """Bus seq: (stamp << 8) or more, strictly increasing, so a restarted agent continues above its
        predecessor (the bus drops lower seqs); stamps up to 2**24 ms (4.6 h)."""
        self._seq = max(self._seq + 1, (int(stamp) & 0xFFFFFF) << 8)
        return self._seq

    def _publish_only(self, link: MavlinkLink) -> None:
        """Publish own position for a telemetry sample outside the control phase (no setpoint)."""
        stamp = link.view.attitude.time_boot_ms
        if stamp == self._last_published and stamp != 0:
            return
        pos = self.position_ned(link.view)
        if pos is not None:
            self._last_published = stamp
            self._bus.publish(self._next_seq(stamp), stamp, pos)

    # ---- one control sample (the hot path)

    def _sample(self, link: MavlinkLink, bus) -> None:
        view = link.view
        att = view.attitude
        stamp = att.time_boot_ms
        if stamp == self._last_stamp and stamp != 0:
            self.counters["duplicates"] += 1  # a repeated stamp is not a new sample (stamp 0: frozen lockstep)
            return
        if self._first_stamp is None:
            self._first_stamp = stamp
        if (stamp - self._first_stamp) / 1000.0 >= self.sc.duration_s - 1e-9:
            self.stop_reason = self.stop_reason or "end_of_scenario"
            return
        self._last_stamp = stamp
        self.log.sim_time_s = stamp / 1000.0
        t0 = time.perf_counter()
        if self._fixed_q is not None:
            q, omega, R = self._fixed_q, np.zeros(3), self._fixed_R
        else:
            q = mavlink_quat_to_paper(att.q)
            omega = frd_to_paper_body(att.rates_frd)
            R = quat_rotmat(q)  # one matrix per sample, used for every rotation below
        pos = self.position_ned(view)
        if pos is None:
            self.counters["no_position"] += 1
        else:
            if (self.sc.agent.position_source == "local" and view.local.time_boot_ms != stamp):
                self.counters["position_stamp_mismatch"] += 1
            self._last_published = stamp
            if self.stats is not None:
                self.stats["publish"].append([stamp, time.monotonic()])
            bus.publish(self._next_seq(stamp), stamp, pos)
        rel: dict[int, np.ndarray] = {}
        if self.neighbours:
            t_wait = time.perf_counter()
            if self.lockstep:
                wait_s = 0.3 * self.sc.control_period_s if (self._degraded and stamp != 0) else self.sc.agent.lockstep_wait_s
            else:
                wait_s = self.realtime_wait * self.sc.control_period_s
            got = bus.wait_for(stamp, wait_s)
            t0 += time.perf_counter() - t_wait  # the wait is not compute time
            arrived = [j for j in self.neighbours if j in got and got[j].time_boot_ms >= stamp]
            if self.stats is not None:
                for j in arrived:
                    if got[j].time_boot_ms == stamp:
                        self.stats["receive"][str(j)].append([stamp, got[j].receive_wall_time])
            if len(arrived) < len(self.neighbours):
                self.counters["wait_missed" if self.lockstep else "wait_late"] += 1
                if not self._degraded:
                    self.log.warning("neighbours_missing", stamp_ms=stamp,
                                     missing=[j for j in self.neighbours if j not in arrived])
                self._degraded = True
            elif self._degraded:
                self.log.event("neighbours_back", stamp_ms=stamp)
                self._degraded = False
            if pos is not None:
                p_i = ned_to_paper_world(pos)
                for j, st in bus.fresh(stamp).items():
                    rel[j] = (ned_to_paper_world(st.position_ned_m) - p_i) @ R
        u = self.ctrl.step(Observation(t=stamp / 1000.0, q=q, omega=omega, rel=rel))
        v_ned = C_FLIP @ (R @ u)
        if self.stop_setpoints_at_s is not None and stamp / 1000.0 >= self.stop_setpoints_at_s - 1e-9:
            if "setpoints_withheld" not in self.counters:
                self.counters["setpoints_withheld"] = 0
                self.log.warning("fault_stop_setpoints", stamp_ms=stamp)
            self.counters["setpoints_withheld"] += 1
            return
        link.send_velocity(stamp, v_ned)
        self._last_v = v_ned
        self._last_send = time.monotonic()
        self.counters["samples"] += 1
        self.counters["setpoints"] += 1
        dt = time.perf_counter() - t0
        self._hot_s += dt
        self._hot_max_s = max(self._hot_max_s, dt)
