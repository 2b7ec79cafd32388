"""One AM's agent as an event-driven object: link, lifecycle, neighbour bus and control law.

An :class:`Agent` never blocks. The event loop that hosts it (:mod:`loadshare.agents.host`,
one loop for every agent of a process) calls

* :meth:`Agent.on_readable` when its MAVLink socket (:meth:`Agent.fileno`) is readable,
* :meth:`Agent.on_bus` when its neighbour bus took in a message or a liveliness change,
* :meth:`Agent.on_timer` once :attr:`Agent.deadline` [s, monotonic] has passed,

and each call does what is due and sets the next deadline. A lone agent and a hosted one run
exactly this code; hosted agents share the loop, the inbox descriptor of the bus callbacks
and (by default) the Zenoh session, nothing else: each has its own socket, system id,
lifecycle, command sender, publisher, subscribers, liveliness token and received history,
and learns its neighbours' states only from its own bus subscriptions.

States of one agent: ``connecting`` (waiting for the first HEARTBEAT, a progress line every
5 s, bounded only by ``connect_timeout_s``) → ``rates`` (SET_MESSAGE_INTERVAL one by one) →
``caps`` (only with ``control.speed_caps_from = 'autopilot'``: PARAM_REQUEST_READ of the autopilot's
speed-cap parameters, its lifecycle's :attr:`~loadshare.agents.lifecycle.Lifecycle.speed_cap_params`,
retried as commands are; the controller's caps are built from the answers, event ``speed_caps``) →
``ready_wait`` (lockstep: the neighbours' liveliness tokens, bounded) → ``flying`` (the
lifecycle; in its control phase one setpoint per ATTITUDE_QUATERNION sample) → ``done``.

One control sample (contract 5) is split in two at the neighbour wait:

1. :meth:`Agent._begin_sample` — q_IB = mavlink_quat_to_paper(q), ω = frd_to_paper_body(rates),
   own position [m, world NED] (LOCAL_POSITION_NED, or GLOBAL_POSITION_INT about the scenario's
   reference point) published on the bus *before* waiting;
2. the neighbour mode: ``same-stamp lockstep`` (the plant in lockstep shares one clock: wait,
   bounded, until every neighbour's message of this stamp is there — a state of the agent,
   not a blocking call), ``freshest`` (real time, vehicles with their own clocks: use the
   freshest neighbour states at once) or ``same-stamp wait`` (real time with
   ``realtime_wait`` > 0 control periods: a short bounded wait);
3. :meth:`Agent._finish_sample` — rel_j = R(q_IB)ᵀ (r_j − r_i), u_i = AgentController.step(...)
   [m/s, body FLU], v_ned = C_FLIP R(q_IB) u_i sent in LOCAL_NED with type_mask 1479 and
   the sample's time_boot_ms.

A neighbour that has not arrived (or is stale) drops its edge term. See docs/agents.md.
"""

from __future__ import annotations

import json
import math
import resource
import time
from array import array
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import NamedTuple

import numpy as np
import zenoh

from loadshare.agents.control import AgentController, ControllerParams, Observation
from loadshare.agents.faults import bus_class
from loadshare.agents.lifecycle import Phase, Status, Stream, lifecycle_class, make_lifecycle
from loadshare.agents.logs import EventLog
from loadshare.bridge.formation import Formation
from loadshare.bridge.frames import C_FLIP, frd_to_paper_body, mavlink_quat_to_paper, ned_to_paper_world, quat_rotmat
from loadshare.bridge.mav import NOT_A_SAMPLE_MS, lifecycle_answer_ms, msg_name, result_name
from loadshare.bridge.mavlink_link import LinkError, MavlinkLink, geodetic_to_ned
from loadshare.bridge.neighbours import Inbox, NeighbourBus, stamp_time_rows
from loadshare.bridge.scenario import Scenario
from loadshare.bridge.signing import sign_connection
from loadshare.bridge.telemetry_table import agent_requests

__all__ = ["AgentOptions", "Agent", "AgentState", "neighbour_mode"]

STREAM_PERIOD_S = 0.05  # lifecycle setpoint stream: 20 Hz (PX4 needs >= 2 Hz, we promise >= 10)
CLIMB_SPEED_MPS = 1.0
_CLIMB_NED = np.array([0.0, 0.0, -CLIMB_SPEED_MPS])  # the climb setpoint [m/s, world NED]
KEEPALIVE_S = 0.25  # real time only: re-send the last setpoint when telemetry pauses this long
VEHICLE_GONE_S = 3.0  # while leaving: no heartbeat this long = the vehicle is gone
SERVICE_IDLE_S = 0.02  # lifecycle update period without traffic, before control starts
SERVICE_ACTIVE_S = 0.05  # ... and once the control loop owns the setpoints
SERVICE_PACED_S = 0.5  # lockstep, in control: the lifecycle pass rides on the samples; a timer only this long after the last
CONNECT_PROGRESS_S = 5.0  # a "waiting for HEARTBEAT" line this often
POLL_S = 0.005  # links without a descriptor (rare serial setups) are read this often
LINK_LOST_S = 2.5  # no HEARTBEAT this long [s wall] (PX4, ArduPilot and the plant send 1 Hz): vehicle_link_lost


class AgentState(StrEnum):
    """States of one agent (module docstring); events carry the ``.value``."""

    NEW = "new"
    CONNECTING = "connecting"
    """Waiting for the first HEARTBEAT."""
    RATES = "rates"
    """SET_MESSAGE_INTERVAL one by one."""
    CAPS = "caps"
    """``control.speed_caps_from = 'autopilot'``: reading the speed-cap parameters (PARAM_REQUEST_READ)."""
    READY_WAIT = "ready_wait"
    """Lockstep: waiting for the neighbours' liveliness tokens (bounded)."""
    FLYING = "flying"
    """The lifecycle runs; in its control phase one setpoint per sample."""
    DONE = "done"


def neighbour_mode(lockstep: bool, realtime_wait: float) -> str:
    """Name of the neighbour mode: 'same-stamp lockstep', 'freshest' or 'same-stamp wait ≤ F periods'."""
    if lockstep:
        return "same-stamp lockstep"
    if realtime_wait > 0:
        return f"same-stamp wait ≤ {realtime_wait:g} periods"
    return "freshest"


@dataclass(frozen=True)
class AgentOptions:
    """How one agent runs (``loadshare agent`` options, one set per hosted agent)."""

    url: str
    """pymavlink connection string of the vehicle."""
    lockstep: bool = True
    """The plant in lockstep (one shared clock): wait for the neighbours' same-stamp messages."""
    realtime_wait: float = 0.0
    """Real time: bound of a same-stamp neighbour wait [control periods]; 0 = freshest states at once."""
    heartbeat_timeout_s: float = 10.0
    """Give up when the vehicle sends no HEARTBEAT for this long after connecting [s, wall]."""
    connect_timeout_s: float | None = None
    """Bound on the wait for the first HEARTBEAT [s, wall]; None = as long as it takes."""
    mavlink_key: bytes | None = None
    """MAVLink 2 signing key (None = unsigned), bridge/signing.py."""
    stop_setpoints_at_s: float | None = None
    """Fault injection: no setpoints from this sim time [s] on."""
    stats_path: Path | None = None
    """Benchmark record (publish / neighbour receipt wall times, CPU) written here at exit."""

    @property
    def neighbour_mode(self) -> str:
        """See :func:`neighbour_mode`."""
        return neighbour_mode(self.lockstep, self.realtime_wait)


class _Sample(NamedTuple):
    """What one control sample saw when it began (the neighbour wait may come in between; immutable, a
    NamedTuple: one per sample, built in less than half the time of a frozen dataclass)."""

    stamp: int
    """time_boot_ms of the ATTITUDE_QUATERNION [ms]."""
    q: np.ndarray
    """q_IB [w, x, y, z], body FLU → world NWU."""
    omega: np.ndarray
    """Body rate [rad/s, body FLU]."""
    R: np.ndarray
    """R(q_IB) (3×3)."""
    pos: np.ndarray | None
    """Own position [m, world NED], None if not received."""


@dataclass(slots=True)
class _NeighbourWait:
    """A sample waiting for its neighbours' same-stamp messages (lockstep, or a bounded real-time wait)."""

    sample: _Sample
    pending: dict[int, int]
    """Neighbours still missing (bus bookkeeping, :meth:`NeighbourBus.still_pending`)."""
    deadline: float
    """Give up waiting at this wall time [s, monotonic]."""


@dataclass(frozen=True, slots=True)
class _StateOps:
    """What one :class:`AgentState` does on each kind of event (one row of ``Agent._STATES``)."""

    timer: Callable[[Agent, float], None]
    """``on_timer`` work: (agent, now)."""
    input: Callable[[Agent, float, bool], None]
    """MAVLink input parsed: (agent, now, new ATTITUDE_QUATERNION sample)."""
    bus: Callable[[Agent, float], None]
    """The neighbour bus took something in: (agent, now)."""
    deadline: Callable[[Agent, float, float], float]
    """Next deadline: (agent, now, the link's own deadline) -> [s, monotonic]."""


def _nothing(*_args) -> None:
    """A state that does nothing on this event."""


def _link_deadline(agent: Agent, now: float, d: float) -> float:
    return d


class Agent:
    """One agent: its vehicle link, lifecycle, neighbour bus and control loop (event-driven).

    Parameters
    ----------
    sc : Scenario
    agent_id : int
        0-based id; the vehicle is MAVLink system ``agent_id + 1``.
    options : AgentOptions
    log : EventLog
        This agent's log lines and structured events.
    inbox : Inbox
        Where the bus callbacks queue received messages (one per host process).
    zenoh_session : zenoh.Session, optional
        The host's session to declare this agent's publisher, subscribers and token on.
    zenoh_config : zenoh.Config, optional
        Configuration of a session of this agent's own instead (give exactly one of the two).
    """

    def __init__(self, sc: Scenario, agent_id: int, options: AgentOptions, *, log: EventLog, inbox: Inbox,
                 zenoh_session: zenoh.Session | None = None, zenoh_config: zenoh.Config | None = None):
        if (zenoh_session is None) == (zenoh_config is None):
            raise ValueError("give exactly one of zenoh_session and zenoh_config")
        self.sc = sc
        self.id = int(agent_id)
        self.opts = options
        self.log = log
        self._inbox = inbox
        self._zenoh_session = zenoh_session
        self._zenoh_config = zenoh_config
        formation = Formation.from_scenario(sc)
        self.ctrl = AgentController(ControllerParams.from_scenario(sc, agent_id, formation))
        self.neighbours = self.ctrl.neighbours
        # the grasp's home point for the limit-aware workspace: the start position r_i(0) [m, body] and the
        # payload point it is measured from [m, paper world] (a manipulator's joint state in a real AM)
        self._grasp_home = formation.initial_positions()[self.id] if sc.control.workspace_radius_m > 0.0 else None
        self._payload_world = ned_to_paper_world(np.asarray(sc.payload.position_ned_m, dtype=float))
        self._feed_velocity = sc.control.law == "limit_aware" and sc.control.velocity_feedback_gain > 0.0
        self.state = AgentState.NEW
        self.done = False
        """True once the agent finished (state ``done``: link and bus closed); set with the state in
        :meth:`_finish` (a plain attribute: the host loop asks it after every callback)."""
        self._fd: int | None = None  # fileno(): the link's descriptor from start() until the end
        self.deadline = math.inf
        """When :meth:`on_timer` has work next [s, monotonic]."""
        self.exit_code: int | None = None
        """0 after a clean stop, non-zero after a failure; None while running."""
        self.error: str | None = None
        """One-line reason of a failure."""
        self.stop_reason: str | None = None
        self.link: MavlinkLink | None = None
        self.bus: NeighbourBus | None = None
        self.lc = None
        self.counters = {
            "samples": 0, "setpoints": 0, "lifecycle_setpoints": 0, "keepalives": 0, "duplicates": 0, "answers_repeated": 0,
            "wait_late": 0, "wait_missed": 0, "not_fresh": 0, "no_position": 0, "position_stamp_mismatch": 0,
        }
        # benchmark record: flat (stamp, wall time) pairs, no object per sample for the collector to walk
        self._stats: dict | None = {"publish": array("d")} if options.stats_path is not None else None
        self._sig_rejections = None
        self._dialect: str | None = None
        self._t_connect = 0.0
        self._next_progress = 0.0
        self._rates: list[tuple[int, float | None]] = []
        self._rate_cmd: tuple | None = None  # (pending command, message id, rate [Hz] or None = stop)
        self._cap_reads: list = []  # the pending PARAM_REQUEST_READs of the speed caps (state CAPS)
        self._ready_deadline = 0.0
        self._next_service = 0.0
        self._next_service_ms = 0  # lockstep, in control: the next lifecycle pass also waits for this sample stamp
        self._last_sample_wall = 0.0  # when the last control sample began [s, monotonic]
        self._next_stream = 0.0
        self._pending = False  # an unanswered ATTITUDE_QUATERNION sample
        self._wait: _NeighbourWait | None = None
        self._wait_input = False  # MAVLink input deferred while waiting
        self._seq = 0
        self._last_published: int | None = None
        self._last_stamp: int | None = None
        self._answered: int | None = None  # stamp of the last sample answered with a setpoint
        self._first_stamp: int | None = None
        self._z_start: float | None = None
        self._degraded = False
        self._link_lost_since: float | None = None  # wall time of the last HEARTBEAT before a vehicle_link_lost
        self._neighbour_lost_since: dict[int, float] = {}  # neighbour -> when its liveliness token went away
        self._last_v = np.zeros(3)
        self._setpoint_max = [0.0, 0.0, 0.0]  # largest horizontal speed², climb and descent rate sent [m/s, NED]
        self._last_send = 0.0
        self._hot_s = 0.0
        self._hot_max_s = 0.0
        self._hot_part = 0.0
        ag = sc.agent
        self._ref = (ag.reference_lat_deg, ag.reference_lon_deg, ag.reference_alt_m)
        self._global = ag.position_source == "global"
        self._waits = options.lockstep or options.realtime_wait > 0
        if ag.attitude_source == "scenario":
            q0 = np.asarray(sc.payload.initial_attitude, dtype=float)
            self._fixed_q = q0 / np.linalg.norm(q0)
            self._fixed_R = quat_rotmat(self._fixed_q)
        else:
            self._fixed_q = None
            self._fixed_R = None

    # ------------------------------------------------------------------ host interface

    def fileno(self) -> int | None:
        """The MAVLink descriptor to wait on (None before :meth:`start`, after the end, or without one).

        It changes only in :meth:`start` and when the agent finishes (:attr:`done`)."""
        return self._fd

    def start(self, now: float) -> None:
        """Open the MAVLink link and start waiting for the vehicle's first HEARTBEAT."""
        try:
            # lockstep: the plant steps only once every setpoint is in, so one burst per loop turn
            # costs nothing and spares it a wake-up per datagram; real time sends at once (latency)
            self.link = MavlinkLink(self.opts.url, self.id + 1, batch_sends=self.opts.lockstep)
        except LinkError as exc:
            self._finish(2, str(exc))
            return
        self._fd = self.link.fileno()
        if self.opts.mavlink_key is not None:
            self._sig_rejections = sign_connection(self.link.conn, self.opts.mavlink_key)
        self.link.start_heartbeat(now=now)
        self.state = AgentState.CONNECTING
        self._t_connect = now
        self._next_progress = now + CONNECT_PROGRESS_S
        self._update_deadline(now)

    def flush(self) -> None:
        """Send what this turn of the loop produced (setpoints, commands, heartbeat)."""
        if self.link is not None and not self.done:
            try:
                self.link.flush()
            except OSError as exc:
                self._fail(f"MAVLink connection {self.opts.url!r} failed: {exc}")

    def request_stop(self, reason: str) -> None:
        """Leave (signal): before the vehicle answered at all, stop at once; otherwise via the lifecycle."""
        self.stop_reason = self.stop_reason or reason
        if self.state == AgentState.CONNECTING:
            self.log.event("stopped", reason=reason, state=AgentState.CONNECTING.value)
            self._finish(0)
        elif not self.done:
            self.deadline = 0.0  # act on it at the next timer pass

    def on_readable(self, now: float) -> None:
        """The MAVLink socket is readable: parse everything queued and act on it (a broken link ends the agent)."""
        try:
            new_att = self.link.read(now)
        except LinkError as exc:
            self._fail(str(exc))
            return
        self._on_input(now, new_att)

    def on_bus(self, now: float) -> None:
        """The neighbour bus took something in (a neighbour's state or liveliness)."""
        if self.bus.alive_changes:
            self._neighbour_liveliness()
        self._STATES[self.state].bus(self, now)

    def _bus_flying(self, now: float) -> None:
        w = self._wait
        if w is not None:
            left = self.bus.still_pending(w.pending, w.sample.stamp)
            if left:
                w.pending = left
            else:
                self._end_wait(now, timed_out=False)

    def _bus_ready_wait(self, now: float) -> None:
        if self.bus.ready():
            self._neighbours_ready(now, True)

    def on_timer(self, now: float) -> None:
        """Serve what is due: heartbeat, command retransmissions, lifecycle, the neighbour wait's deadline."""
        if self.done:
            return
        self.link.tick(now)
        if self._fd is None:  # a link without a descriptor (self._fd is the link's until the end)
            self.on_readable(now)
            if self.done:
                return
        self._STATES[self.state].timer(self, now)
        if not self.done:
            self._update_deadline(now)

    def _timer_ready_wait(self, now: float) -> None:
        if self.stop_reason is not None or now >= self._ready_deadline:
            self._neighbours_ready(now, self.bus.ready())

    def _timer_flying(self, now: float) -> None:
        if self._wait is not None:
            if now >= self._wait.deadline:
                self._end_wait(now, timed_out=True)
        elif now >= self._next_service or self.stop_reason is not None:
            self._service(now, False)

    # ------------------------------------------------------------------ states

    def _on_input(self, now: float, new_att: bool) -> None:
        self._STATES[self.state].input(self, now, new_att)
        if not self.done:
            self._update_deadline(now)

    def _input_flying(self, now: float, new_att: bool) -> None:
        if self._wait is not None:
            self._wait_input = self._wait_input or new_att  # answered after the sample in hand
            self._pending = self._pending or new_att
        elif self._steady(now):
            if new_att:  # the control phase between lifecycle passes: the sample only
                self._begin_sample(now)
                if self._wait is None:
                    self._after_sample(now)
        else:
            self._service(now, new_att)

    def _connecting(self, now: float) -> None:
        try:
            dialect = self.link.dialect()
        except LinkError as exc:
            self._finish(2, str(exc))
            return
        if dialect is not None:
            self._connected(now, dialect)
            return
        waited = now - self._t_connect
        limit = self.opts.connect_timeout_s
        if limit is not None and waited >= limit:
            self._finish(2, str(self.link.no_heartbeat_error(limit)))
        elif now >= self._next_progress:
            self.log.event("waiting_heartbeat", sysid=self.id + 1, url=self.opts.url, waited_s=round(waited),
                           msg=f"waiting for HEARTBEAT from sysid {self.id + 1} on {self.opts.url}: {waited:.0f} s")
            self._next_progress += CONNECT_PROGRESS_S

    def _connected(self, now: float, dialect: str) -> None:
        link = self.link
        self._dialect = dialect
        self.log.event("connected", url=self.opts.url, sysid=self.id + 1, dialect=dialect,
                       autopilot=link.view.autopilot, custom_mode=link.view.custom_mode,
                       neighbours=self.opts.neighbour_mode)
        if dialect != self.sc.network.dialect:
            self.log.warning("dialect_differs", scenario=self.sc.network.dialect, vehicle=dialect)
        cls, kw = bus_class(self.sc, self.id, NeighbourBus)
        self.bus = cls(self.sc.swarm, self.id, self.neighbours, range(self.sc.n), **kw,
                       session=self._zenoh_session, config=self._zenoh_config, inbox=self._inbox,
                       staleness_s=self.sc.control.staleness_s,
                       # real time: vehicles' time_boot_ms are not one clock (real
                       # autopilots count from their own boot), so age by receipt
                       clock="sim" if self.opts.lockstep else "wall",
                       logger=self.log.child("neighbours"), record_receipts=self._stats is not None)
        try:
            self.bus.open()
        except zenoh.ZError as exc:
            self.bus = None
            self._finish(2, f"cannot open the Zenoh neighbour bus: {exc}")
            return
        # the streams the agent reads at the control rate, the others the autopilot sends by default
        # stopped: the telemetry table says which (bridge/telemetry_table.py)
        self._rates = agent_requests(self.sc.control.rate_hz, self._global)
        self.state = AgentState.RATES
        self._rates_step(now)

    def _rates_step(self, now: float) -> None:
        """Request the message intervals one after the other (they share the command id)."""
        link = self.link
        if self._rate_cmd is not None:
            pc, msg_id, hz = self._rate_cmd
            if not pc.done and self.stop_reason is None:
                return
            link.take_finished()
            self._rate_cmd = None
            name = msg_name(msg_id)
            if pc.accepted:
                self.log.event("message_interval", message=name, rate_hz="stop" if hz is None else hz, result="ACCEPTED")
            elif pc.done:
                self.log.warning("message_interval_refused", message=name, rate_hz=hz, result=result_name(pc.result))
        if self._rates and self.stop_reason is None:
            msg_id, hz = self._rates.pop(0)
            self._rate_cmd = (link.request_interval(msg_id, hz, now), msg_id, hz)
            return
        link.take_finished()
        self._rate_cmd = None
        c = self.sc.control
        if self.ctrl.limit_aware and c.speed_caps_from == "autopilot" and self.stop_reason is None:
            self._start_caps(now)
            return
        if self.ctrl.limit_aware:
            lim = self.ctrl.limits
            self.log.event("speed_caps", source="scenario", horizontal_mps=lim.horizontal_mps, up_mps=lim.up_mps,
                           down_mps=lim.down_mps)
        self._setup_done(now)

    def _start_caps(self, now: float) -> None:
        """Ask the vehicle for its speed-cap parameters (names: the autopilot's lifecycle module)."""
        spec = lifecycle_class(self._dialect).speed_cap_params
        if spec is None:
            self._finish(2, f"vehicle sysid {self.id + 1}: no speed-cap parameters are known for autopilot "
                            f"{self._dialect!r} (control.speed_caps_from = 'autopilot')")
            return
        self._cap_reads = [self.link.read_param(name, now) for name in spec.names]
        self.state = AgentState.CAPS

    def _caps_step(self, now: float) -> None:
        """Once every cap parameter was answered (or given up on): the controller's caps, or a failure."""
        if self.stop_reason is not None:  # as after the rates: the lifecycle leaves (nothing was flown)
            self._cap_reads = []
            self._setup_done(now)
            return
        if not all(r.done for r in self._cap_reads):
            return
        spec = lifecycle_class(self._dialect).speed_cap_params
        got = {r.name: (r.value, r.param_type) for r in self._cap_reads if not r.timed_out}
        tries = max(r.tries for r in self._cap_reads)
        self._cap_reads = []
        try:
            h, up, down = spec.caps(got)
        except ValueError as exc:
            self._finish(2, f"vehicle sysid {self.id + 1}: speed caps from the autopilot: {exc}"
                            + (f" after {tries} requests" if len(got) < len(spec.names) else ""))
            return
        self.ctrl = AgentController(self.ctrl.params.with_speed_caps(h, up, down))
        self.log.event("speed_caps", source="autopilot", dialect=self._dialect, horizontal_mps=h, up_mps=up,
                       down_mps=down, params={name: got[name][0] for name in spec.names}, to_mps=spec.to_mps)
        self._setup_done(now)

    def _setup_done(self, now: float) -> None:
        """Rates (and caps) set: wait for the neighbours (lockstep) or start flying."""
        if self.opts.lockstep and self.neighbours and self.stop_reason is None:
            self.state = AgentState.READY_WAIT
            self._ready_deadline = now + 2.5 * self.sc.agent.lockstep_wait_s
            if self.bus.ready():
                self._neighbours_ready(now, True)
        else:
            self._start_flying(now)

    def _neighbours_ready(self, now: float, ok: bool) -> None:
        self.log.event("neighbours_ready" if ok else "neighbours_missing", missing=self.bus.missing())
        self._start_flying(now)

    def _start_flying(self, now: float) -> None:
        ag = self.sc.agent
        self.lc = make_lifecycle(self._dialect, takeoff_alt_m=ag.takeoff_alt_m, arm_timeout_s=ag.arm_timeout_s,
                                 end_state=ag.end_state)
        self.state = AgentState.FLYING
        self._next_stream = 0.0
        self._service(now, False)

    # ------------------------------------------------------------------ lifecycle service

    def position_ned(self, view) -> np.ndarray | None:
        """Own position [m, world NED] from the configured source, None if not received yet."""
        if self._global:
            g = view.global_pos
            return None if g is None else geodetic_to_ned(g.lat_deg, g.lon_deg, g.alt_m, self._ref)
        return None if view.local is None else view.local.position_ned_m

    def _status(self, now: float, texts: list):
        v = self.link.view
        pos = self.position_ned(v)
        alt = None
        if pos is not None:
            if self._z_start is None:
                self._z_start = float(pos[2])
            alt = -(float(pos[2]) - self._z_start)
        return Status(now=now, armed=v.armed, custom_mode=v.custom_mode, system_status=v.system_status,
                      landed_state=v.landed_state, altitude_m=alt, texts=texts)

    def _take_texts(self) -> list[tuple[int, str]]:
        """STATUSTEXTs received since the last call (each logged)."""
        q = self.link.view.statustexts
        out = []
        while q:
            sev, text = q.popleft()
            self.log.event("statustext", severity=sev, text=text)
            out.append((sev, text))
        return out

    def _neighbour_liveliness(self) -> None:
        """``neighbour_lost`` / ``neighbour_back`` when a neighbour's liveliness token goes away / comes back
        (its process ended, or the Zenoh path to it broke: router restart, cut link)."""
        for j, visible, at in self.bus.take_alive_changes():
            if not visible:
                self._neighbour_lost_since[j] = at
                self.log.warning("neighbour_lost", neighbour=j, cause="liveliness token gone")
            elif j in self._neighbour_lost_since:
                self.log.event("neighbour_back", neighbour=j,
                               lost_for_s=round(at - self._neighbour_lost_since.pop(j), 3))

    def _vehicle_silent(self, now: float) -> bool:
        """Heartbeat checks; True when the agent finished because the vehicle went silent."""
        silent = now - self.link.view.heartbeat_wall
        leaving = self.lc.stopping
        if self._link_lost_since is None and silent > LINK_LOST_S and not leaving:
            self._link_lost_since = self.link.view.heartbeat_wall
            self.log.warning("vehicle_link_lost", silent_s=round(silent, 2), url=self.opts.url,
                             gives_up_after_s=self.opts.heartbeat_timeout_s)
        elif self._link_lost_since is not None and silent <= LINK_LOST_S:
            self.log.event("vehicle_link_back", lost_for_s=round(self.link.view.heartbeat_wall - self._link_lost_since, 3),
                           url=self.opts.url)
            self._link_lost_since = None
        if leaving and silent > VEHICLE_GONE_S:
            self.log.warning("vehicle_gone", seconds=round(silent, 1), phase=self.lc.phase.value)
            self._end(0)  # e.g. the plant ended the scenario and exited: nothing left to command
            return True
        if silent > self.opts.heartbeat_timeout_s:
            self.log.warning("heartbeat_lost", seconds=round(silent, 1))
            if leaving:
                self._end(0)  # the vehicle went away while we were leaving: nothing left to command
            else:
                self._end(2, f"vehicle sysid {self.id + 1} on {self.opts.url}: no HEARTBEAT for "
                             f"{self.opts.heartbeat_timeout_s:g} s")
            return True
        return False

    def _service(self, now: float, new_att: bool) -> None:
        """One pass of the lifecycle: command results, heartbeat checks, update, streams, the sample."""
        link, lc = self.link, self.lc
        # a sample that arrived before the lifecycle handed over control is answered
        # as soon as it does (lockstep: the gate opens on activation and sends step 0 at once)
        self._pending = self._pending or new_att
        if link.view.attitude is not None:
            self.log.sim_time_s = link.view.attitude.time_boot_ms / 1000.0
        for pc in link.take_finished():
            for ev, fields in lc.command_result(pc.name, pc.result, now):
                self.log.event(ev, **fields)
        texts = self._take_texts()
        if self._vehicle_silent(now):
            return
        if self.stop_reason is not None:
            lc.request_stop(self.stop_reason)
        step = lc.update(self._status(now, texts))
        self._next_service = now + (SERVICE_ACTIVE_S if lc.active else SERVICE_IDLE_S)
        if link.view.attitude is not None:
            self._next_service_ms = link.view.attitude.time_boot_ms + round(1000 * SERVICE_ACTIVE_S)
        for ev, fields in step.log:
            self.log.event(ev, **fields)
        if step.command is not None:
            c = step.command
            link.command(c.name, c.command, c.params, now)
            self.log.event("command", name=c.name, command=c.command, params=list(c.params))
        if new_att and not lc.active:
            self._publish_only()  # neighbours see this AM from connect on (lockstep gate)
        self._stream(now, step.stream)
        if self.done or self._wait is not None:
            return
        self._after_step(now)

    def _paced(self) -> bool:
        """Lockstep in control, nothing to stop: the lifecycle pass rides on the samples (:meth:`_service_due`)."""
        return self.opts.lockstep and self.lc.active and self.stop_reason is None

    def _service_due(self, now: float) -> bool:
        """The lifecycle's next pass is due: ``SERVICE_ACTIVE_S`` of wall time since the last one and, when
        :meth:`_paced`, as much simulated time too. In lockstep the vehicle changes only when the plant steps:
        a run slower than real time (n = 128 on 2 cores: 60–100 ms of wall time a step) would otherwise pass
        the lifecycle once or twice per sample with nothing new to see, and a timer pass between the samples
        costs a loop pass of its own. Without samples (the plant stopped) the timer still passes it,
        ``SERVICE_PACED_S`` after the last one began (docs/benchmarks.md, issue 22 third session)."""
        if now < self._next_service:
            return False
        if self._paced():
            att = self.link.view.attitude  # stamp 0: lockstep time stands still before the gate (wall time only)
            return att is None or att.time_boot_ms == 0 or att.time_boot_ms >= self._next_service_ms
        return True

    def _steady(self, now: float) -> bool:
        """In control with nothing for the lifecycle to see: no stop, no command result, no
        STATUSTEXT, and its last pass less than one service period ago (it still runs at
        least every ``SERVICE_ACTIVE_S``: mode changes, heartbeat gaps)."""
        link = self.link
        return (self.lc.active and not self._service_due(now) and self.stop_reason is None
                and not link.finished and not link.view.statustexts and not self._pending)

    def _stream(self, now: float, stream: Stream) -> None:
        """What the lifecycle step streams: zero/climb setpoints, or the control sample."""
        link = self.link
        if stream == Stream.CLIMB and self.opts.lockstep:
            # lockstep: the climb answers every sample (a lifecycle answer, bridge.mav), so the plant steps
            # it in simulated time with the setpoint computed for each step's sample (docs/plant.md)
            if self._pending and link.view.attitude is not None:
                self._pending = False
                link.send_velocity(lifecycle_answer_ms(link.view.attitude.time_boot_ms), _CLIMB_NED)
                self.counters["lifecycle_setpoints"] += 1
        elif stream in (Stream.ZERO, Stream.CLIMB) and now >= self._next_stream:
            v = np.zeros(3) if stream == Stream.ZERO else _CLIMB_NED
            link.send_velocity(NOT_A_SAMPLE_MS, v)
            self.counters["lifecycle_setpoints"] += 1
            self._next_stream = now + STREAM_PERIOD_S
        elif stream == Stream.CONTROL:
            if self._pending:
                self._pending = False
                self._begin_sample(now)
            elif not self.opts.lockstep and now - self._last_send > KEEPALIVE_S:
                link.send_velocity(NOT_A_SAMPLE_MS, self._last_v)
                self._last_send = now
                self.counters["keepalives"] += 1

    def _after_sample(self, now: float) -> None:
        """After a sample outside a lifecycle pass: the scenario's end is the lifecycle's next."""
        if self.stop_reason == "end_of_scenario":
            self.lc.request_stop(self.stop_reason)
            self._next_service = now  # the lifecycle leaves at once

    def _after_step(self, now: float) -> None:
        """After a lifecycle step (and its sample): scenario end, lifecycle end."""
        lc = self.lc
        if self.stop_reason == "end_of_scenario":
            lc.request_stop(self.stop_reason)
        if lc.finished:
            if lc.phase == Phase.FAILED:
                stopping = Phase.ACTIVE in lc.history or self.stop_reason is not None
                self.log.warning("lifecycle_failed", reason=lc.reason, history=",".join(p.value for p in lc.history))
                if not stopping:
                    self._end(2, f"vehicle sysid {self.id + 1}: {lc.reason}")
                    return
            self._end(0)

    # ------------------------------------------------------------------ the control sample (hot path)

    def _next_seq(self, stamp: int) -> int:
        """Bus seq: (stamp << 8) or more, strictly increasing, so a restarted agent continues above its
        predecessor (the bus drops lower seqs); stamps up to 2**24 ms (4.6 h)."""
        self._seq = max(self._seq + 1, (int(stamp) & 0xFFFFFF) << 8)
        return self._seq

    def _publish_only(self) -> None:
        """Publish own position for a telemetry sample outside the control phase (no setpoint)."""
        view = self.link.view
        stamp = view.attitude.time_boot_ms
        if stamp == self._last_published and stamp != 0:
            return
        pos = self.position_ned(view)
        if pos is not None:
            self._last_published = stamp
            self.bus.publish(self._next_seq(stamp), stamp, pos)

    def _attitude(self, att) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """q_IB, ω [rad/s, body FLU] and R(q_IB) of a sample (or the scenario's fixed attitude)."""
        if self._fixed_q is not None:
            return self._fixed_q, np.zeros(3), self._fixed_R
        q = mavlink_quat_to_paper(att.q)
        return q, frd_to_paper_body(att.rates_frd), quat_rotmat(q)  # one matrix per sample, reused below

    def _begin_sample(self, now: float) -> None:
        """Take a new ATTITUDE_QUATERNION sample: publish own state, then wait for the neighbours or finish."""
        view = self.link.view
        att = view.attitude
        stamp = att.time_boot_ms
        if stamp == self._last_stamp and stamp != 0:
            # a repeated stamp is not a new sample (stamp 0: frozen lockstep). The lockstep plant
            # repeats a sample whose answer has not come (UDP lost it): give the same answer again
            self.counters["duplicates"] += 1
            if self._answered == stamp:
                self.link.send_velocity(stamp, self._last_v)
                self._last_send = now
                self.counters["answers_repeated"] += 1
            return
        if self._first_stamp is None:
            self._first_stamp = stamp
        # the scenario's duration counts from the loadshare plant's start gate when it says so (an agent
        # that took control before the others did would stop early), not at all while the plant says the
        # gate is pending (lockstep: time may run long before it, for another vehicle's late takeoff), and
        # from the first control sample when the peer says neither (a real autopilot)
        if view.released_ms is not None:
            start = view.released_ms
        else:
            start = None if view.gate_pending else self._first_stamp
        if start is not None and (stamp - start) / 1000.0 >= self.sc.duration_s - 1e-9:
            self.stop_reason = self.stop_reason or "end_of_scenario"
            return
        self._last_stamp = stamp
        self._last_sample_wall = now
        self.log.sim_time_s = stamp / 1000.0
        t0 = time.perf_counter()
        q, omega, R = self._attitude(att)
        pos = self.position_ned(view)
        if pos is None:
            self.counters["no_position"] += 1
        else:
            if not self._global and view.local.time_boot_ms != stamp:
                self.counters["position_stamp_mismatch"] += 1
            self._last_published = stamp
            if self._stats is not None:
                self._stats["publish"].extend((stamp, time.monotonic()))
            self.bus.publish(self._next_seq(stamp), stamp, pos)
        sample = _Sample(stamp, q, omega, R, pos)
        if self.neighbours and self._waits:
            pend = self.bus.pending(stamp)
            if pend:
                self._hot_part = time.perf_counter() - t0  # the wait is not compute time
                self._wait = _NeighbourWait(sample, pend, time.monotonic() + self._wait_bound_s(stamp))
                self.deadline = self._wait.deadline
                return
        self._hot_part = time.perf_counter() - t0
        self._finish_sample(sample, timed_out=False)

    def _wait_bound_s(self, stamp: int) -> float:
        """Wall-clock bound of the neighbour wait of one sample [s]."""
        if not self.opts.lockstep:
            return self.opts.realtime_wait * self.sc.control_period_s
        if self._degraded and stamp != 0:
            return 0.3 * self.sc.control_period_s  # after a miss: do not stall every sample on a dead neighbour
        return self.sc.agent.lockstep_wait_s

    def _end_wait(self, now: float, timed_out: bool) -> None:
        sample = self._wait.sample
        self._wait = None
        self._finish_sample(sample, timed_out=timed_out)
        if self.done:
            return
        deferred, self._wait_input = self._wait_input, False
        if deferred:
            self._service(now, True)
        else:
            self._after_sample(now)
        if not self.done:
            self._update_deadline(now)

    def _neighbour_edges(self, sample: _Sample, timed_out: bool) -> dict[int, np.ndarray]:
        """rel_j = R(q)ᵀ (r_j − r_i) [m, body] of the neighbours the sample uses; counts the missing."""
        bus, stamp = self.bus, sample.stamp
        if self._waits:
            if timed_out:
                bus.count_wait_timeout()
            arrived = bus.answered(stamp)
            fresh = None
            counter = "wait_missed" if self.opts.lockstep else "wait_late"
        else:
            fresh = bus.fresh(stamp)
            arrived = [j for j in self.neighbours if j in fresh]
            counter = "not_fresh"
        if len(arrived) < len(self.neighbours):
            self.counters[counter] += 1
            if not self._degraded:
                self.log.warning("neighbours_missing", stamp_ms=stamp,
                                 missing=[j for j in self.neighbours if j not in arrived])
            self._degraded = True
        elif self._degraded:
            self.log.event("neighbours_back", stamp_ms=stamp)
            self._degraded = False
        rel: dict[int, np.ndarray] = {}
        if sample.pos is not None:
            p_i = ned_to_paper_world(sample.pos)
            R = sample.R
            for j, st in (fresh if fresh is not None else bus.fresh(stamp)).items():
                rel[j] = (ned_to_paper_world(st.position_ned_m) - p_i) @ R
        return rel

    def _own_velocity(self, sample: _Sample) -> np.ndarray | None:
        """ṙ_i [m/s, body]: the flown velocity relative to the payload for the lag compensation
        (``control.velocity_feedback_gain``), None when it is off or LOCAL_POSITION_NED is missing.

        LOCAL_POSITION_NED's velocity is the grasp point's world velocity R (ṙ_i + ω × r_i); r_i is the
        position relative to the payload's COM, as for the workspace's grasp offset.
        """
        local = self.link.view.local
        if not self._feed_velocity or sample.pos is None or local is None:
            return None
        r = (ned_to_paper_world(sample.pos) - self._payload_world) @ sample.R
        return ned_to_paper_world(local.velocity_ned_mps) @ sample.R - np.cross(sample.omega, r)

    def _finish_sample(self, sample: _Sample, timed_out: bool) -> None:
        """Neighbour edges, control law, one setpoint stamped with the sample's time_boot_ms."""
        t0 = time.perf_counter()
        stamp = sample.stamp
        rel = self._neighbour_edges(sample, timed_out) if self.neighbours else {}
        grasp = None
        if self._grasp_home is not None and sample.pos is not None:
            grasp = (ned_to_paper_world(sample.pos) - self._payload_world) @ sample.R - self._grasp_home
        u = self.ctrl.step(Observation(t=stamp / 1000.0, q=sample.q, omega=sample.omega, rel=rel, grasp_offset=grasp,
                                       velocity=self._own_velocity(sample) if self._feed_velocity else None))
        v_ned = C_FLIP @ (sample.R @ u)
        stop_at = self.opts.stop_setpoints_at_s
        if stop_at is not None and stamp / 1000.0 >= stop_at - 1e-9:
            if "setpoints_withheld" not in self.counters:
                self.counters["setpoints_withheld"] = 0
                self.log.warning("fault_stop_setpoints", stamp_ms=stamp)
            self.counters["setpoints_withheld"] += 1
            return
        self.link.send_velocity(stamp, v_ned)
        # the largest setpoints sent: compares of plain floats per sample, the square root once in the summary
        vx, vy, vz = v_ned.tolist()
        sp = self._setpoint_max
        h2 = vx * vx + vy * vy
        if h2 > sp[0]:
            sp[0] = h2
        if -vz > sp[1]:
            sp[1] = -vz
        if vz > sp[2]:
            sp[2] = vz
        self._answered = stamp
        self._last_v = v_ned
        self._last_send = time.monotonic()
        self.counters["samples"] += 1
        self.counters["setpoints"] += 1
        dt = self._hot_part + time.perf_counter() - t0
        self._hot_s += dt
        self._hot_max_s = max(self._hot_max_s, dt)

    # ------------------------------------------------------------------ the end

    def _update_deadline(self, now: float) -> None:
        d = self.link.next_deadline() if self.link is not None else math.inf
        d = self._STATES[self.state].deadline(self, now, d)
        if self.stop_reason is not None and self.state != AgentState.FLYING:
            d = now
        if self.link is not None and self._fd is None:  # polled: a link without a descriptor
            d = min(d, now + POLL_S)
        self.deadline = d

    def _fail(self, error: str) -> None:
        """A failure of the link in flight: summary (if flying), then finish non-zero."""
        if self.state == AgentState.FLYING:
            self._end(2, error)
        else:
            self._finish(2, error)

    def _end(self, code: int, error: str | None = None) -> None:
        """Finish after flying: the summary line, then close."""
        self._summary()
        self._finish(code, error)

    def _summary(self) -> None:
        lc, link, bus = self.lc, self.link, self.bus
        if self._stats is not None:
            ru = resource.getrusage(resource.RUSAGE_SELF)  # the whole process (shared by hosted agents)
            record = {"publish": stamp_time_rows(self._stats["publish"]), "cpu_user_s": ru.ru_utime,
                      "cpu_system_s": ru.ru_stime, "max_rss_kb": ru.ru_maxrss, "samples": self.counters["samples"],
                      "receive": {str(j): stamp_time_rows(rows) for j, rows in (bus.receipts or {}).items()}}
            self.opts.stats_path.write_text(json.dumps(record))
        n = max(self.counters["samples"], 1)
        self.log.event(
            "summary", stop=self.stop_reason or lc.phase.value, phases=",".join(p.value for p in lc.history),
            **self.counters,
            arm_refusals=lc.arm_refusals, hot_path_mean_us=round(1e6 * self._hot_s / n, 1),
            hot_path_max_us=round(1e6 * self._hot_max_s, 1),
            **{f"link_{k}": v for k, v in link.counters.items()},
            **{f"bus_{k}": v for k, v in bus.counters.items() if v},
            bus_edges=bus.edges,
            **self._fault_counters(),
            setpoint_max_horizontal_mps=math.sqrt(self._setpoint_max[0]), setpoint_max_up_mps=self._setpoint_max[1],
            setpoint_max_down_mps=self._setpoint_max[2],
            **(self.ctrl.counters.as_fields(self.sc.control_period_s) if self.ctrl.limit_aware else {}),
            **(self._caps_fields() if self.ctrl.limit_aware else {}),
        )

    def _caps_fields(self) -> dict:
        """The speed caps the law kept to [m/s] (0 = none) and where they came from."""
        lim = self.ctrl.limits
        return {"speed_cap_horizontal_mps": lim.horizontal_mps, "speed_cap_up_mps": lim.up_mps,
                "speed_cap_down_mps": lim.down_mps, "speed_caps_source": self.sc.control.speed_caps_from}

    def _fault_counters(self) -> dict:
        out = {}
        if self._sig_rejections is not None:
            st = self._sig_rejections.state
            out["sig_rejected_unsigned"] = max(0, st.reject_count - st.badsig_count)
            out["sig_bad_signature"] = st.badsig_count
        return out

    def abort(self, error: str) -> None:
        """Close everything at once (the host loop ended abnormally)."""
        self._finish(1, error)

    def _finish(self, code: int, error: str | None = None) -> None:
        """Close the bus and the link; record the exit (structured event ``exit``)."""
        if self.done:
            return
        self.state = AgentState.DONE
        self.done = True
        self._fd = None
        self.deadline = math.inf
        self.exit_code = code
        self.error = error
        self._wait = None
        if self.bus is not None:
            self.bus.close()
        if self.link is not None:
            self.link.close()
        self.log.emit("exit", code=code, **({"error": error} if error else {}))

    # ------------------------------------------------------------------ the states' table

    def _deadline_connecting(self, now: float, d: float) -> float:
        d = min(d, self._next_progress)
        if self.opts.connect_timeout_s is not None:
            d = min(d, self._t_connect + self.opts.connect_timeout_s)
        return d

    def _deadline_rates(self, now: float, d: float) -> float:
        return min(d, now + SERVICE_ACTIVE_S)

    def _deadline_ready_wait(self, now: float, d: float) -> float:
        return min(d, self._ready_deadline)

    def _deadline_flying(self, now: float, d: float) -> float:
        if self._wait is not None:
            return min(d, self._wait.deadline)
        if self._paced():
            return min(d, max(self._next_service, self._last_sample_wall + SERVICE_PACED_S))
        return min(d, self._next_service)

    def _input_connecting(self, now: float, new_att: bool) -> None:
        self._connecting(now)

    def _input_rates(self, now: float, new_att: bool) -> None:
        self._rates_step(now)

    def _input_caps(self, now: float, new_att: bool) -> None:
        self._caps_step(now)

    _STATES = {
        AgentState.NEW: _StateOps(_nothing, _nothing, _nothing, _link_deadline),
        AgentState.CONNECTING: _StateOps(_connecting, _input_connecting, _nothing, _deadline_connecting),
        AgentState.RATES: _StateOps(_rates_step, _input_rates, _nothing, _deadline_rates),
        AgentState.CAPS: _StateOps(_caps_step, _input_caps, _nothing, _deadline_rates),
        AgentState.READY_WAIT: _StateOps(_timer_ready_wait, _nothing, _bus_ready_wait, _deadline_ready_wait),
        AgentState.FLYING: _StateOps(_timer_flying, _input_flying, _bus_flying, _deadline_flying),
        AgentState.DONE: _StateOps(_nothing, _nothing, _nothing, _link_deadline),
    }
    """state -> what it does on a timer, on MAVLink input, on bus input, and its next deadline."""
