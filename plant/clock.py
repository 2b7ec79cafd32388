"""The plant's clock: start gate, lockstep stepping, real-time pacing, watchdog, linger. No I/O.

:class:`Clock` decides *when* the plant publishes telemetry, integrates a control period
and opens the start gate; ``plant/server.py`` does the sockets and calls it. Everything comes
in as arguments (``now`` is a monotonic wall clock [s], the fleet's state through
:class:`Fleet`), everything goes out as actions returned by :meth:`Clock.update`, so the clock
is tested alone with fake time (``tests/test_plant_clock.py``). The server tells it when a
vehicle becomes active or inactive (:meth:`Clock.note_active`) or its link is cut
(:meth:`Clock.note_cut`); the work per call is O(1), per step O(n). What it knows of each vehicle is one
:class:`VehicleClock` record in :attr:`Clock.vehicles`.

Time: step ``k`` (0, 1, …, counted from plant start) is simulation time t_k = k·Ts [s] and
stamp round(t_k·1000) [ms] (time_boot_ms). Phases: ``held`` (before the start gate: the
payload is held, every vehicle moves with its own applied velocity), ``running`` (the
experiment: from the gate step k_g for ``steps`` steps), ``linger`` (until every vehicle left
offboard/guided, at most ``linger_s``: lockstep time frozen; real time keeps running without
truth rows, as a real autopilot's clock does, so clients that count the scenario's duration from
their own first sample reach their end), ``done``. The gate opens at the first step
at which every vehicle is active.

**Real time.** Step k is due at base + k·Ts/speed [s wall]; a lag over :data:`OVERRUN_S` is
dropped (``overrun`` note, base moved). At a due step k+1: integrate the period k → k+1 with the
velocities applied at that moment, then publish k+1. A setpoint answering sample k that arrived
within its period is therefore applied to the whole period k, as in lockstep and in the
in-process reference (stamps aligned). While answers of clients that answer our samples are
missing, the plant waits for them at most :data:`ANSWER_GRACE` periods past the period's end (the
schedule stays); one that comes later (a missed deadline) applies from the next period. Before the gate of a payload the state stands still (nothing is
integrated: the experiment starts from exactly the scenario's state) while time runs, unless a vehicle
needs it (as in lockstep: its applied velocity is not zero without it being controlled by a
client that answers our samples — the dialect's takeoff, a third-party client's stream).

**Start gate in real time: every vehicle controlled.** Active (armed in OFFBOARD/GUIDED) is not
enough: a client that takes control only once a HEARTBEAT shows the mode (our agents, as real
autopilots need) streams lifecycle setpoints until then, and a payload released meanwhile falls
uncontrolled. From MAVLink alone the plant knows a vehicle is *controlled* once it received

* (causal rule) a setpoint that echoes the stamp (time_boot_ms) of a sample sent on that link
  *after* the first HEARTBEAT showing the activated mode went out: the client read that
  HEARTBEAT before the sample on the same socket, so the answer was computed by a client that
  already controls; or
* (fallback, third-party clients such as MAVSDK or MAVProxy, whose setpoints echo none of our
  samples) a setpoint echoing no recent sample (lifecycle stamps ``NOT_A_SAMPLE_MS`` excepted)
  that arrived :data:`CONTROL_RTT_S` or more after that HEARTBEAT went out: by then a client that
  waits for the HEARTBEAT has heard it (the round trip of a loopback or LAN link).

The gate opens at the first due step at which every vehicle is controlled (or its link cut),
``controlled`` note per vehicle (``rule`` echo / round_trip).

**Lockstep.** After publishing step k the clock waits for every *waited* vehicle (active,
responsive, not paced, link not cut) to answer stamp k (a setpoint stamped with it), then
integrates. While nobody is waited for, and whenever a paced vehicle is active, steps are paced
at Ts/speed of wall time; otherwise they follow the answers at once. Details:

* Answers are per stamp: a new stamp clears them, so answers received while the gate was held
  at the gate's stamp answer the experiment's first step (the state is the same).
* A setpoint from an active lockstep vehicle that echoes an earlier stamp is *stale* (dropped:
  applying it would make the run depend on timing). A setpoint that answers no sample — it
  echoes no stamp of the last :data:`RECENT_STAMPS` steps, the same earlier stamp as its previous
  one, or (while a stamp stands still) the current stamp more often than samples were sent — is
  odd; :data:`PACE_AFTER` odd setpoints (bursts counting once) within :data:`PACE_WINDOW_S` show
  a client that streams on its own clock (MAVSDK, MAVProxy, a plain pymavlink script, also one
  sending time_boot_ms = 0). That vehicle is then *paced*: it is no longer waited for, its
  setpoints apply on receipt, and time runs in real time while it is active
  (``paced_realtime`` note + a STATUSTEXT). :data:`REJOIN_AFTER` setpoints in a row that echo the
  current stamp put it back into lockstep (``rejoin``). While a stamp stands still its sample is
  re-sent to a vehicle that answered it only every :data:`RESERVE_ANSWERED_S` (a lockstep client
  answers each sample at most once), so such a stream shows.
* Loss: UDP may drop a sample or its answer. A waited-for vehicle gets the step's sample again
  every :data:`RESEND_S` until it answers; a lockstep client answers a repeated sample with the
  answer it gave (same stamp, same setpoint), so a lost datagram costs wall time, not the step.
* Watchdog: a vehicle waited for longer than ``watchdog_s`` of wall time is unresponsive (not
  waited for, ``watchdog`` note + STATUSTEXT) until its next setpoint (``rejoin``). Time in which
  the plant itself did not run (an update more than :data:`STALL_S` after the wake-up it asked
  for; it asks at least every :data:`MAX_SLEEP_S` while the watchdog waits) does not count:
  ``stall`` note, and the answers that came meanwhile are read first.
* Before the gate, time stands still at the current stamp (re-served every Ts of wall time)
  while nothing needs it: a lockstep swarm that answers the held stamp starts the experiment
  from exactly the scenario's state, however long its members take to become active. Time runs
  (paced at Ts/speed, lockstep vehicles still waited for at every step) while a vehicle needs
  it: an active paced vehicle, a vehicle its autopilot flies by itself (:attr:`VehicleClock.autonomous`:
  its takeoff, spool-up included, and before the gate the hold after it until settled; such a vehicle
  is not waited for, since its client must stay silent, and the gate waits until none is left), or a
  vehicle whose applied velocity is not zero without it being an active lockstep vehicle that answered
  the current stamp (a client that streams its own stamps, the dialect's landing), or an active vehicle
  whose client *prepares* it with lifecycle answers (:attr:`VehicleClock.preparing`: the PX4 agent's
  climb, one setpoint per sample marked by ``bridge.mav.lifecycle_answer_ms``): such a vehicle is waited
  for at every step like any lockstep vehicle, but the gate waits until its client controls. Each
  :class:`Advance` before the gate names the vehicles in control (:attr:`Advance.in_control`).

"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Protocol

from loadshare.bridge.mav import NOT_A_SAMPLE_MS, lifecycle_answered_ms, mavlink

__all__ = [
    "Clock",
    "VehicleClock",
    "Fleet",
    "Publish",
    "Advance",
    "Resend",
    "GateOpen",
    "End",
    "LingerDone",
    "Note",
    "Text",
    "ANSWER",
    "APPLY",
    "STALE",
    "HELD",
    "RUNNING",
    "LINGER",
    "DONE",
    "OVERRUN_S",
    "PACE_AFTER",
    "ODD_DEBOUNCE_S",
    "PACE_WINDOW_S",
    "RECENT_STAMPS",
    "REJOIN_AFTER",
    "SAMPLES_IN_FLIGHT",
    "RESERVE_ANSWERED_S",
    "RESEND_S",
    "STALL_S",
    "MAX_SLEEP_S",
    "CONTROL_RTT_S",
    "ANSWER_GRACE",
]

HELD, RUNNING, LINGER, DONE = "held", "running", "linger", "done"

ANSWER = "answer"
"""The setpoint answers the current stamp: apply it, the vehicle is no longer waited for."""
APPLY = "apply"
"""Apply the setpoint on receipt (inactive or paced vehicle, real-time clock)."""
STALE = "stale"
"""Drop the setpoint (an active lockstep vehicle's answer to another stamp)."""

OVERRUN_S = 0.5
"""Real time: a lag behind the schedule larger than this [s wall] is dropped, not caught up."""
PACE_AFTER = 5
"""Lockstep: setpoints that answer no sample (at least :data:`ODD_DEBOUNCE_S` apart, within
:data:`PACE_WINDOW_S`) before a vehicle is paced in real time."""
ODD_DEBOUNCE_S = 0.1
"""Lockstep: such setpoints closer together than this [s wall] count once (a burst is no stream)."""
PACE_WINDOW_S = 2.0
"""Lockstep: the :data:`PACE_AFTER` setpoints that pace a vehicle lie within this many wall seconds."""
RECENT_STAMPS = 256
"""Lockstep: how many published stamps count as echoes (older or unknown stamps are not)."""
REJOIN_AFTER = 3
"""Lockstep: setpoints in a row that echo the current stamp before a paced vehicle is waited for again."""
SAMPLES_IN_FLIGHT = 3
"""Lockstep: samples a client may have received and not yet answered that count (a lockstep client
answers each sample at most once; more setpoints with a standing stamp are a client's own stream)."""
RESERVE_ANSWERED_S = 0.25
"""Lockstep: a standing stamp's sample is re-sent to a vehicle that answered it every this many wall
seconds (to the others every tick), so a client that streams the stamp by itself shows (> 4 Hz)."""

RESEND_S = 0.2
"""Lockstep: a waited-for vehicle that has not answered the step's sample this many wall seconds
after it went out gets it again (UDP may lose the sample or the answer, e.g. when a flood fills a
socket's receive buffer; a lockstep client answers a repeated sample with its answer again)."""

STALL_S = 1.0
"""Lockstep: an :meth:`Clock.update` later than this [s wall] after the time :meth:`Clock.wake_at`
asked for means the plant itself did not run (suspended, starved of CPU); the watchdog does not
count that time, since the plant could not hear the answers meanwhile (``stall`` note)."""
MAX_SLEEP_S = 0.25
"""Lockstep: while the watchdog waits, the clock asks to be woken at least this often [s wall], so
a stall of the plant shows as a late wake-up."""

CONTROL_RTT_S = 0.1
"""Real time: a setpoint that echoes none of our samples counts as control this many wall seconds
after the vehicle's first HEARTBEAT in the activated mode went out (the fallback of the start gate
for third-party clients). A bound on a client's round trip on loopback or a LAN: the agents'
sample → setpoint latency at the plant is p99 7.4 ms, max 11 ms on a loaded 2-core machine
(``plant_stats.json`` of a real-time paper-nominal run); 0.1 s is ten control periods at 100 Hz."""

ANSWER_GRACE = 1.0
"""Real time: after a period's end the plant waits at most this many control periods for the answers to
its sample still missing from clients that answer our samples, then integrates the period (a later
answer is a missed deadline and applies from the next period). The schedule does not move: the next
sample is due when it was. A client that missed the grace is not waited for again until it answers a
sample again (a killed agent costs one grace, not one per period). On the 2-core machine loaded by other work (load average 10–13) the agents'
answers took p50 6–8 ms, p90 10–16 ms of a 10 ms period: 20-s paper-nominal runs missed 66 % of the
deadlines with a grace of 0.5 periods (max |ω_y| 15.5 % above the reference's), 45 % with 1.0
(1.4 %, max |Δq| 9.8e-4)."""

_INFO = mavlink.MAV_SEVERITY_INFO
_WARNING = mavlink.MAV_SEVERITY_WARNING


class Fleet(Protocol):
    """What the clock asks about the vehicles (before the gate, once per tick)."""

    def moving(self, i: int) -> bool:
        """Vehicle ``i``'s applied velocity is not zero."""


@dataclass(frozen=True)
class Publish:
    """Send the telemetry of step ``k`` (stamp ``stamp_ms``) and run the vehicles' periodic checks."""

    k: int
    stamp_ms: int
    step: bool
    """True: a control step (lockstep: every vehicle's sample; a truth row once the experiment runs).
    False: a service tick at a stamp that stands still (streams on their schedule only)."""
    sched_s: float
    """Value [s] of the clock the message streams are scheduled on: Ts per publish."""
    experiment_t: float | None
    """Time since the start gate [s] (None before it)."""


@dataclass(frozen=True)
class Advance:
    """Integrate one control period from step ``k`` to ``k + 1`` with the applied velocities."""

    k: int
    held: bool
    """The payload is still held (its attitude does not move)."""
    in_control: frozenset[int] = frozenset()
    """Lockstep, before the gate: the vehicles whose lockstep client answered this step's sample with a
    control setpoint (active, not preparing, not paced, not flown by its autopilot alone). In a ground start
    their state stands still until the gate (``plant/server.py``, docs/plant.md)."""


@dataclass(frozen=True)
class Resend:
    """Send vehicle ``vehicle`` the current step's sample again (it became active after it went out,
    or its sample or answer was lost: :data:`RESEND_S`)."""

    vehicle: int


@dataclass(frozen=True)
class GateOpen:
    """Every vehicle is active: the experiment starts at step ``k`` (release the payload)."""

    k: int
    t: float
    """Simulation time [s] of the gate."""
    wall: float
    """Wall clock [s] of the gate."""


@dataclass(frozen=True)
class End:
    """The experiment's last step was published (the clock lingers now)."""

    t: float
    steps: int


@dataclass(frozen=True)
class LingerDone:
    """Linger over: send every vehicle a last heartbeat and exit."""

    t: float
    active: int


@dataclass(frozen=True)
class Note:
    """A structured event (name + JSON fields) for the events file and the log."""

    event: str
    fields: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Text:
    """A STATUSTEXT to vehicle ``vehicle``'s clients (None: to every vehicle's)."""

    vehicle: int | None
    severity: int
    text: str


@dataclass(slots=True)
class VehicleClock:
    """What the clock knows of one vehicle (one record per vehicle: :attr:`Clock.vehicles`)."""

    active: bool = False
    """Armed and in OFFBOARD/GUIDED, as the server last noted."""
    cut: bool = False
    """The link is cut (fault injection): it cannot answer."""
    controlled: bool = False
    """Real time: the vehicle's client controls it (module docstring: the start gate)."""
    active_hb: float | None = None
    """Real time: wall time [s] of the first HEARTBEAT in the activated mode sent (None: not yet)."""
    control_stamp: int | None = None
    """Real time: stamp [ms] of the first sample sent after that HEARTBEAT (None: not yet)."""
    echoing: bool = False
    """Real time: the active vehicle's client answers our samples (any since activation)."""
    answered: bool = False
    """Lockstep: answered the current stamp."""
    unresponsive: bool = False
    """Lockstep: the watchdog fired; not waited for until its next setpoint."""
    paced: bool = False
    """Lockstep: the client does not echo stamps; paced in real time, not waited for."""
    lifecycle: bool = False
    """Lockstep: the client's last setpoint was a lifecycle command (``NOT_A_SAMPLE_MS``)."""
    preparing: bool = False
    """Lockstep: the client's last setpoint was a lifecycle answer (``bridge.mav.lifecycle_answer_ms``: the
    PX4 agent's climb, one per sample): waited for and applied as an answer, but not in control yet (the
    gate waits for it) and time runs for it."""
    autonomous: bool = False
    """The autopilot flies the vehicle by itself and its client can only wait (its takeoff; before
    the gate in lockstep also the height hold after it until settled): not waited for, and before
    the gate time runs for it and the gate waits for it (``Vehicle.autonomous``)."""
    odd_times: deque[float] = field(default_factory=lambda: deque(maxlen=PACE_AFTER))
    """Lockstep: wall times [s] of the last setpoints that answered no sample (debounced)."""
    echoes: int = 0
    """Lockstep, paced: setpoints in a row that echoed the current stamp."""
    last_stamp: int = -1
    """Stamp [ms] of the vehicle's previous setpoint."""
    credit: int = 0
    """Lockstep: samples of the current stamp sent and not answered yet (capped at :data:`SAMPLES_IN_FLIGHT`)."""
    sample_wall: float = -math.inf
    """Lockstep: wall time [s] the current stamp's sample last went out."""

    @property
    def waited(self) -> bool:
        """Lockstep: the clock waits for its answer (active, not answered, responsive, not paced, link
        not cut, not on its lifecycle stream, not flown by its autopilot alone)."""
        return (self.active and not self.answered and not self.unresponsive and not self.paced
                and not self.cut and not self.lifecycle and not self.autonomous)


class Clock:
    """The plant's clock (see the module docstring).

    Parameters
    ----------
    n : int
        Number of vehicles.
    ts : float
        Control period Ts [s of simulation time].
    steps : int
        Control steps of the experiment after the start gate (≥ 0).
    lockstep : bool
        Lockstep (True) or real-time clock.
    speed : float
        Real-time factor of every wall-paced step (sim seconds per wall second).
    watchdog_s : float
        Lockstep: wall seconds a vehicle is waited for before it is declared unresponsive.
    linger_s : float
        Wall seconds to keep serving after the end while a vehicle is still active.
    payload : bool
        A payload is present (held until the gate; the STATUSTEXTs say so).
    held_text_s : float
        Period [s wall] of the "payload held: …" STATUSTEXT to every vehicle before the gate.
    now : float
        Wall clock [s] at construction (start of the real-time schedule and of the first tick).
    """

    def __init__(self, n: int, ts: float, steps: int, *, lockstep: bool, speed: float = 1.0,
                 watchdog_s: float = 5.0, linger_s: float = 5.0, payload: bool = True,
                 held_text_s: float = 5.0, now: float = 0.0):
        for name, value in (("ts", ts), ("speed", speed), ("watchdog_s", watchdog_s), ("held_text_s", held_text_s)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be > 0, got {value!r}")
        if not (math.isfinite(linger_s) and linger_s >= 0):
            raise ValueError(f"linger_s must be >= 0, got {linger_s!r}")
        if n < 1 or steps < 0:
            raise ValueError(f"need n >= 1 and steps >= 0, got n={n}, steps={steps}")
        self.n = n
        self.ts = float(ts)
        self.steps = int(steps)
        self.lockstep = lockstep
        self.speed = float(speed)
        self.watchdog_s = float(watchdog_s)
        self.linger_s = float(linger_s)
        self.payload = payload
        self.held_text_s = float(held_text_s)
        self.k = 0
        """Current step (published, or next to publish) [control periods since plant start]; written by
        :meth:`_next_step` only."""
        self.stamp_ms = 0
        """time_boot_ms of the current step [ms] (kept with :attr:`k`: asked per sample and setpoint)."""
        self.gate_k: int | None = None
        """Step of the start gate (None before it)."""
        self.phase = HELD
        self._pace = self.ts / self.speed  # wall seconds per paced step
        self._out: list = []  # notes and texts raised between updates (on_setpoint, note_active)
        self.vehicles = [VehicleClock() for _ in range(n)]
        """What the clock knows of each vehicle (index = vehicle)."""
        self._awaited: set[int] = set()  # real time, running: answers to the published sample still missing
        self._late: set[int] = set()  # real time: missed the last grace; not waited for until it answers a sample
        self._published = False  # step k published as a control step
        self._ticks = 0  # publishes so far (the stream schedule clock)
        self._next_held_text = now
        self._linger_until = math.inf
        # real time
        self._base_wall = now
        self._base_k = 0
        # lockstep
        self._all_active_since: float | None = None  # wall time every vehicle was active (gate pending)
        self._needs_sample: set[int] = set()  # active since the step's sample went out: resend it
        self._resend_due = math.inf  # wall time of the next look for a sample to send again (RESEND_S)
        self._waited: set[int] = set()  # active, not answered, responsive, not paced, not cut
        self._n_answered = 0  # active vehicles that answered the current stamp
        self._paced_active: set[int] = set()
        self._need = False  # before the gate: some vehicle needs time to run (checked each tick)
        self._next_need_check = now
        self._recent: deque[int] = deque(maxlen=RECENT_STAMPS)
        self._recent_set: set[int] = set()
        self._want_since: float | None = None  # wall time since which the clock wants to step
        self._last_advance = now - self._pace
        self._next_serve = now
        self._promised = math.inf  # the wake-up time wake_at last asked for

    # ------------------------------------------------------------------ state

    @property
    def t(self) -> float:
        """Simulation time of the current step [s since plant start]."""
        return self.k * self.ts

    @property
    def experiment_t(self) -> float | None:
        """Time since the start gate [s] (None before it)."""
        return None if self.gate_k is None else (self.k - self.gate_k) * self.ts

    @property
    def done(self) -> bool:
        """Linger is over: the plant exits."""
        return self.phase == DONE

    # ------------------------------------------------------------------ inputs

    def on_setpoint(self, i: int, stamp_ms: int, now: float) -> str:
        """Vehicle ``i`` received a setpoint stamped ``stamp_ms`` [ms] at wall time ``now`` [s].

        Returns :data:`ANSWER`, :data:`APPLY` or :data:`STALE` (drop it).
        """
        v = self.vehicles[i]
        if not self.lockstep:
            repeat, v.last_stamp = stamp_ms == v.last_stamp, stamp_ms
            if v.active and not v.controlled:
                self._check_control(i, stamp_ms, repeat, now)
            if stamp_ms == self.stamp_ms:
                self._awaited.discard(i)
            if stamp_ms in self._recent_set:
                self._late.discard(i)  # it answers samples (if late): waited for again from the next one
            return APPLY
        active = v.active
        lifecycle = stamp_ms == NOT_A_SAMPLE_MS
        if lifecycle != v.lifecycle:
            v.lifecycle = lifecycle
            self._refresh(i)
        answered = lifecycle_answered_ms(stamp_ms)
        v.preparing = answered is not None  # (a lifecycle answer is an answer to that sample from here on)
        if answered is not None:
            stamp_ms = answered
        if v.unresponsive and not lifecycle:
            v.unresponsive = False
            self._out.append(Note("rejoin", {"vehicle": i, "t": self.t}))
            self._refresh(i)
        repeat, v.last_stamp = stamp_ms == v.last_stamp, stamp_ms
        if stamp_ms == self.stamp_ms:
            return self._echo(i, active, now)
        v.echoes = 0
        if not active or v.paced or lifecycle:
            # an inactive vehicle (u = 0) takes its client's lifecycle stream, so a restarted
            # agent can prove its stream and re-enter offboard mid-run; a paced one its commands;
            # an active one a lifecycle command (zero velocity while it takes or leaves control,
            # a climb): it says it answers no sample, so it is not waited for meanwhile
            return APPLY
        if stamp_ms in self._recent_set and not repeat:
            # a (first) answer to an earlier step: late. The same old stamp again and again is
            # no answer (a plain client's time_boot_ms = 0)
            return STALE
        return self._pace_vehicle(i) if self._odd(i, now) else STALE

    def _echo(self, i: int, active: bool, now: float) -> str:
        """A setpoint of vehicle ``i`` stamped with the current stamp."""
        v = self.vehicles[i]
        if v.paced:
            # a stamp of its own clock may equal ours by chance: rejoin after a run of echoes
            v.echoes += 1
            if v.echoes < REJOIN_AFTER:
                return APPLY
            v.paced = False
            self._out.append(Note("rejoin", {"vehicle": i, "t": self.t}))
            self._refresh(i)
        if active:
            if v.credit > 0:
                v.credit -= 1
            elif self._odd(i, now):
                # more echoes than samples sent, again and again: a client streaming this stamp
                # by itself (e.g. time_boot_ms = 0 while time stands at 0), not answering samples
                return self._pace_vehicle(i)
        # only an active vehicle's setpoint answers (its client controls it): a lifecycle
        # stream stamped like the held stamp before activation does not
        if active and not v.answered:
            v.answered = True
            self._n_answered += 1
            self._waited.discard(i)
        return ANSWER

    def _odd(self, i: int, now: float) -> bool:
        """Note a setpoint that answers no sample; True once they say the client streams by itself.

        Setpoints closer than :data:`ODD_DEBOUNCE_S` count once, so a lockstep client answering a
        backlog of samples at once does not count as a stream; :data:`PACE_AFTER` within
        :data:`PACE_WINDOW_S` do.
        """
        v = self.vehicles[i]
        times = v.odd_times
        if times and now - times[-1] < ODD_DEBOUNCE_S:
            return False
        times.append(now)
        return len(times) == PACE_AFTER and now - times[0] <= PACE_WINDOW_S

    def _pace_vehicle(self, i: int) -> str:
        """Vehicle ``i``'s client does not answer samples: pace it in real time, say so."""
        v = self.vehicles[i]
        v.paced = True
        v.odd_times.clear()
        if v.answered:
            v.answered = False
            self._n_answered -= 1
        self._refresh(i)
        self._out.append(Note("paced_realtime", {"vehicle": i, "t": self.t}))
        self._out.append(Text(i, _WARNING, "Lockstep: stamps not echoed, paced in real time"))
        return APPLY

    def _check_control(self, i: int, stamp_ms: int, repeat: bool, now: float) -> None:
        """Real time: does this setpoint of active vehicle ``i`` show that its client controls it?"""
        v = self.vehicles[i]
        hb = v.active_hb
        if stamp_ms == NOT_A_SAMPLE_MS or lifecycle_answered_ms(stamp_ms) is not None:
            return
        if hb is None:
            v.echoing = v.echoing or (stamp_ms in self._recent_set and not repeat)
            return
        if stamp_ms in self._recent_set and not repeat:  # echoes one of our samples
            v.echoing = True  # its motion waits for the gate (it answers the held state)
            first = v.control_stamp
            if first is None or stamp_ms < first:
                return  # answers a sample sent before the activated HEARTBEAT: not proof
            rule = "echo"
        elif now - hb >= CONTROL_RTT_S:
            rule = "round_trip"
        else:
            return
        v.controlled = True
        self._out.append(Note("controlled", {"vehicle": i, "t": self.t, "rule": rule,
                                             "after_heartbeat_s": now - hb}))

    def on_heartbeat(self, i: int, now: float) -> None:
        """The server sent vehicle ``i``'s HEARTBEAT at wall time ``now`` (its mode as :attr:`active` says)."""
        v = self.vehicles[i]
        if v.active and v.active_hb is None:
            v.active_hb = now

    def on_sample(self, i: int, now: float) -> None:
        """The server sent vehicle ``i`` the current stamp's sample (ATTITUDE_QUATERNION) at ``now``."""
        v = self.vehicles[i]
        v.credit = min(v.credit + 1, SAMPLES_IN_FLIGHT)
        v.sample_wall = now
        self._needs_sample.discard(i)
        if v.active_hb is not None and v.control_stamp is None:
            v.control_stamp = self.stamp_ms

    def resend_sample(self, i: int, now: float) -> bool:
        """Should a service tick at a standing stamp send vehicle ``i`` the sample again?

        Every tick until its lockstep client answered it, then every :data:`RESERVE_ANSWERED_S`.
        """
        v = self.vehicles[i]
        if v.active and v.answered and not v.paced:
            return now - v.sample_wall >= RESERVE_ANSWERED_S
        return True

    def forget_answers(self) -> None:
        """The state changed without a new stamp (payload released with its initial ω): ask again."""
        self._new_stamp()

    def note_active(self, i: int, active: bool) -> None:
        """Vehicle ``i`` became active (armed in OFFBOARD/GUIDED) or stopped being active."""
        v = self.vehicles[i]
        active = bool(active)
        if active == v.active:
            return
        v.active = active
        v.lifecycle = v.preparing = False
        v.controlled = v.echoing = False  # control is shown anew after each activation
        v.active_hb = v.control_stamp = None
        if not active:
            self._all_active_since = None
        self._out.append(Note("vehicle_active" if active else "vehicle_inactive", {"vehicle": i, "t": self.t}))
        v.odd_times.clear()
        if not active:
            if v.answered:
                v.answered = False
                self._n_answered -= 1
        self._refresh(i)
        if active and self._published and self.lockstep:
            self._needs_sample.add(i)  # it may have ignored the step's sample while inactive
        if self.phase == HELD and not self._all_active():  # (all active: the gate opens at once)
            if active:
                self._out.append(Text(i, _INFO, self._held_text()))
            if self.payload:
                self._out.append(Note("payload_held", {"active": self._n_active(), "n": self.n}))

    def note_autonomous(self, i: int, autonomous: bool) -> None:
        """Vehicle ``i``'s autopilot flies it by itself (True: its takeoff, or the hold after it until
        settled before the gate) or no longer (False); the server tells it every tick."""
        v = self.vehicles[i]
        autonomous = bool(autonomous)
        if autonomous != v.autonomous:
            v.autonomous = autonomous
            self._refresh(i)

    def note_cut(self, i: int, cut: bool) -> None:
        """Vehicle ``i``'s link is cut (True) or back (False): a cut vehicle is not waited for."""
        v = self.vehicles[i]
        v.cut = bool(cut)
        self._refresh(i)

    def _refresh(self, i: int) -> None:
        """Recompute what vehicle ``i``'s flags imply (the wait set, the paced active vehicles)."""
        v = self.vehicles[i]
        if v.waited:
            self._waited.add(i)
        else:
            self._waited.discard(i)
        if v.active and v.paced:
            self._paced_active.add(i)
        else:
            self._paced_active.discard(i)

    def _new_stamp(self) -> None:
        # :meth:`_refresh` inlined for the one flag a new stamp changes (answered): the paced set
        # depends on neither answered nor credit
        self._n_answered = 0
        waited = self._waited
        for i, v in enumerate(self.vehicles):
            v.answered = False
            v.credit = 0
            if v.waited:
                waited.add(i)
            else:
                waited.discard(i)

    # ------------------------------------------------------------------ driving

    def update(self, now: float, fleet: Fleet) -> list:
        """Everything due at wall time ``now``, in order (actions, notes, texts)."""
        acts, self._out = self._out, []
        late, self._promised = now - self._promised, math.inf
        if late > STALL_S and self.lockstep:
            self._stalled(late, acts)
        if self.phase == LINGER:
            self._linger(now, acts)
            if self.phase == LINGER and not self.lockstep:
                self._realtime(now, acts, fleet)
        elif self.phase != DONE:
            if self.lockstep:
                if self.phase == HELD and self._all_active() and self._gate_ready(now, acts):
                    self._open_gate(now, acts)
                    # publish the gate's step; decide on its answers at the next update, after
                    # the server released the payload (which may call forget_answers)
                    self._publish_step(now, acts)
                    return acts
                if self.phase == HELD:
                    self._held_texts(now, acts)
                self._lockstep(now, fleet, acts)
            else:
                if self.phase == HELD:
                    self._held_texts(now, acts)
                self._realtime(now, acts, fleet)
        return acts

    def wake_at(self, now: float) -> float:
        """Wall time [s] by which :meth:`update` has something to do even if nothing arrives."""
        wake = self._wake_at(now)
        if self.lockstep and (self._want_since is not None or self._all_active_since is not None):
            wake = min(wake, now + MAX_SLEEP_S)  # a watchdog wait runs: a stall must show
        self._promised = max(wake, now)  # (-inf: at once)
        return wake

    def _stalled(self, late: float, acts: list) -> None:
        """The plant did not run for ``late`` wall seconds: the watchdog's waits do not count them."""
        if self._want_since is not None:
            self._want_since += late
        if self._all_active_since is not None:
            self._all_active_since += late
        acts.append(Note("stall", {"t": self.t, "wall_s": late}))

    def _wake_at(self, now: float) -> float:
        if self.phase == DONE or self._out or self._needs_sample:
            return now
        if self.phase == LINGER:
            return self._linger_until if self.lockstep else min(self._linger_until, self._due())
        if not self.lockstep:
            return min(self._next_held_text, self._due()) if self.phase == HELD else self._realtime_wake(now)
        if self.phase == HELD:
            wake = min(self._next_held_text, self._next_need_check)
            if self._all_active_since is not None:
                wake = min(wake, self._all_active_since + self.watchdog_s)
            if not self._need:
                return min(wake, self._next_serve)
        else:
            wake = math.inf
        if not self._published:
            return now
        if self._waited:
            since = self._want_since if self._want_since is not None else now
            return min(wake, since + self.watchdog_s, self._resend_due)
        return min(wake, self._advance_at())

    # ------------------------------------------------------------------ phases

    def _gate_ready(self, now: float, acts: list) -> bool:
        """Every vehicle is active: lockstep also waits until each answers samples (or is paced).

        A lockstep client that is active but still on its lifecycle stream (an agent confirming
        its mode, or climbing after takeoff) is not in control yet; the experiment starts when it
        is. A silent one is waited for ``watchdog_s``, then declared unresponsive.
        """
        if not self.lockstep:
            return True
        vs = self.vehicles
        pending = [i for i, v in enumerate(vs) if not (v.answered or v.paced or v.unresponsive or v.cut)]
        # the others are busy, not gone: on their lifecycle stream, or their autopilot flies them alone
        silent = [i for i in pending if not (vs[i].lifecycle or vs[i].autonomous)]
        if not silent:
            self._all_active_since = None
            # a vehicle still in its autopilot's takeoff or hold, or whose client still prepares it (a
            # lifecycle answer: the PX4 agent's climb), is not in a defined state yet, even if its client
            # answers: the experiment starts once every autopilot and client is done (docs/plant.md)
            return not pending and not any((v.autonomous or v.preparing) and not v.cut for v in vs)
        if self._all_active_since is None:
            self._all_active_since = now
        waited = now - self._all_active_since
        if waited <= self.watchdog_s:
            return False
        for i in silent:
            self.vehicles[i].unresponsive = True
            self._refresh(i)
            acts.append(Note("watchdog", {"vehicle": i, "t": self.t, "waited_s": waited}))
            acts.append(Text(i, _WARNING, f"Plant: vehicle {i + 1} stopped answering setpoints"))
        self._all_active_since = None
        return len(silent) == len(pending)

    def _open_gate(self, now: float, acts: list) -> None:
        self.gate_k = self.k
        self.phase = RUNNING
        self._published = False  # publish the gate's step as the experiment's first step
        acts.append(GateOpen(self.k, self.t, now))
        text = f"payload released: all {self.n} vehicles active" if self.payload else f"all {self.n} vehicles active: experiment started"
        acts.append(Text(None, _INFO, text))

    def _publish_step(self, now: float, acts: list) -> None:
        stamp = self.stamp_ms
        if stamp not in self._recent_set:
            if len(self._recent) == self._recent.maxlen:
                self._recent_set.discard(self._recent[0])
            self._recent.append(stamp)
            self._recent_set.add(stamp)
        # after the end no truth rows (experiment_t None); in real time time still runs there
        acts.append(Publish(self.k, stamp, True, self._ticks * self.ts,
                            None if self.phase == LINGER else self.experiment_t))
        self._ticks += 1
        self._published = True
        self._needs_sample.clear()
        self._want_since = now
        self._resend_due = now + RESEND_S
        if self.phase == RUNNING and self.k - self.gate_k >= self.steps:
            acts.append(End(self.t, self.steps))
            self.phase = LINGER
            self._linger_until = now + self.linger_s

    def _advance(self, now: float, acts: list) -> None:
        held = self.phase == HELD
        control = frozenset(i for i, v in enumerate(self.vehicles) if v.active and v.answered and not (
            v.preparing or v.paced or v.autonomous or v.cut)) if held else frozenset()
        acts.append(Advance(self.k, held, control))
        self._next_step()
        self._new_stamp()
        self._published = False
        due = self._last_advance + self._pace
        # paced steps keep their cadence (catching up less than one period, never in a burst);
        # a step taken early (lockstep answers) restarts the cadence from now
        self._last_advance = due if 0.0 <= now - due < self._pace else now

    def _next_step(self) -> None:
        self.k += 1
        self.stamp_ms = _stamp(self.k, self.ts)

    def _realtime_wake(self, now: float) -> float:
        """Real time: the due time of the next step, or the end of the grace for the answers still missing."""
        due = self._due()
        if now < due or not self._awaited or not self._published:
            return due
        return due + ANSWER_GRACE * self._pace

    def _realtime(self, now: float, acts: list, fleet: Fleet) -> None:
        due = self._due()
        if now < due:
            return
        if self._published and self._awaited and now < due + ANSWER_GRACE * self._pace:
            return  # the answers still missing may come within the grace
        if now - due > OVERRUN_S:
            acts.append(Note("overrun", {"t": self.t, "behind_s": now - due}))
            self._base_wall, self._base_k = now, self.k + (1 if self._published else 0)
        if self._published:
            # the period k → k+1 is over: integrate it with what is applied now (the answers to
            # sample k that arrived within it); a held payload's swarm only while a vehicle needs time
            if self.phase != HELD or not self.payload or self._time_needed(fleet):
                acts.append(Advance(self.k, self.phase == HELD))
            self._late = set(self._awaited)  # a silent client costs one grace, not one per period
            self._next_step()
            self._published = False
        if self.phase == HELD and self._controlled_all():
            self._open_gate(now, acts)  # the state the gate's sample shows is the released one
        self._publish_step(now, acts)
        # after the experiment's last step, the clock keeps running as a real autopilot's does
        # until every client left (linger); those steps have no truth rows
        self._awaited = ({i for i, v in enumerate(self.vehicles)
                          if v.active and v.echoing and not v.cut and i not in self._late}
                         if self.phase == RUNNING else set())

    def _controlled_all(self) -> bool:
        """Real time: every vehicle is active and controlled by its client (or its link is cut)."""
        return all(v.active and (v.controlled or v.cut) for v in self.vehicles)

    def _all_active(self) -> bool:
        return all(v.active for v in self.vehicles)

    def _n_active(self) -> int:
        return sum(v.active for v in self.vehicles)

    def _due(self) -> float:
        """Wall time at which the next real-time step is due (the current one if not published yet)."""
        return self._base_wall + (self.k + (1 if self._published else 0) - self._base_k) * self._pace

    def _lockstep(self, now: float, fleet: Fleet, acts: list) -> None:
        if self.phase == HELD:
            if now >= self._next_need_check:
                self._need = self._time_needed(fleet)
                self._next_need_check = now + self.ts
            if not self._need:
                self._want_since = None
                self._serve_tick(now, acts)
                return
        if not self._published:
            self._publish_step(now, acts)  # time runs: every vehicle gets this step's sample
            if self.phase == LINGER:
                return
        elif self._want_since is None:
            self._want_since = now
        if self._waited:
            # wait for the answers (heartbeats go on); the step's sample goes again only to a
            # vehicle that became active after it went out
            if self._needs_sample:  # (empty in nearly every pass: no set, list and generator built for nothing)
                acts.extend(Resend(i) for i in sorted(self._needs_sample & self._waited))
                self._needs_sample.clear()
            if now >= self._resend_due:  # a lost sample or answer: the sample again
                for i in sorted(self._waited):
                    v = self.vehicles[i]
                    if now - v.sample_wall >= RESEND_S:
                        v.sample_wall = now
                        acts.append(Resend(i))
                self._resend_due = min(self.vehicles[i].sample_wall for i in self._waited) + RESEND_S
            self._watchdog(now, acts)
            return
        if now >= self._advance_at():
            self._advance(now, acts)
            if self.phase == HELD:
                self._need = self._time_needed(fleet)
            if self.phase == RUNNING or self._need:
                self._publish_step(now, acts)

    def _serve_tick(self, now: float, acts: list) -> None:
        """Re-serve the standing stamp every Ts of wall time (streams on their schedule)."""
        if now < self._next_serve:
            return
        acts.append(Publish(self.k, self.stamp_ms, False, self._ticks * self.ts, self.experiment_t))
        self._ticks += 1
        self._next_serve += self.ts
        if now - self._next_serve > OVERRUN_S:
            self._next_serve = now

    def _advance_at(self) -> float:
        """Wall time from which the next lockstep step may be integrated (the waited-for answers are in)."""
        fast = self.phase == RUNNING and not self._paced_active and self._n_answered > 0
        return -math.inf if fast else self._last_advance + self._pace

    def _time_needed(self, fleet: Fleet) -> bool:
        """Before the gate: does some vehicle need time to run (see the module docstring)?

        Lockstep: a vehicle moving without being an active lockstep vehicle that answered the
        current stamp, or an active paced one. Real time: a vehicle moving without its client
        answering our samples since its activation (a client that answers them, even before it
        has proven control, commands for the held state: its motion waits for the gate).
        """
        if self._paced_active:
            return True
        for i, v in enumerate(self.vehicles):
            if self.lockstep and (v.autonomous or (v.active and v.preparing and not v.cut)):
                return True  # its takeoff (spool-up included) and hold, or its client's climb, run in simulated steps
            if self.lockstep:
                waits = v.active and v.answered and not v.paced
            else:
                waits = v.active and v.echoing
            if not waits and fleet.moving(i):
                return True
        return False

    def _watchdog(self, now: float, acts: list) -> None:
        waited = now - self._want_since
        if waited <= self.watchdog_s:
            return
        for i in sorted(self._waited):
            self.vehicles[i].unresponsive = True
            self._refresh(i)
            acts.append(Note("watchdog", {"vehicle": i, "t": self.t, "waited_s": waited}))
            acts.append(Text(i, _WARNING, f"Plant: vehicle {i + 1} stopped answering setpoints"))

    def _linger(self, now: float, acts: list) -> None:
        active = self._n_active()
        if now >= self._linger_until or active == 0:
            acts.append(LingerDone(self.t, active))
            self.phase = DONE

    # ------------------------------------------------------------------ what the clients hear

    def _held_text(self) -> str:
        active = self._n_active()
        if self.payload:
            return f"payload held: {active} of {self.n} vehicles active"
        return f"moving as commanded; {active} of {self.n} vehicles active"

    def _held_texts(self, now: float, acts: list) -> None:
        """Every ``held_text_s`` before the gate: tell every client what the plant waits for."""
        if now < self._next_held_text:
            return
        self._next_held_text = now + self.held_text_s
        if self.payload:
            acts.append(Text(None, _INFO, self._held_text()))


def _stamp(k: int, ts: float) -> int:
    return int(round(k * ts * 1000))
