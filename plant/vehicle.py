"""Protocol state machine of one simulated AM as a MAVLink autopilot. No sockets.

A :class:`Vehicle` consumes decoded pymavlink messages and returns the messages to send
back (encoded with the vehicle's own ``MAVLink`` object: sysid i+1, component 1). It is
two halves:

* the shared mechanics, here: target filtering, the parameter protocol, message
  intervals, REQUEST_MESSAGE, TIMESYNC, PING, STATUSTEXT (rate limits, chunks), setpoint
  conversion to u_i [m/s, body FLU], counters, the boot timeline, and the flight phases
  (:class:`FlightPhase`) ``ground`` → ``takeoff`` → ``air`` → ``landing`` → ``ground``, each
  with its rules in one table (``Vehicle._PHASES``);
* a :class:`loadshare.plant.dialect.Dialect` (``plant/px4.py``, ``plant/ardupilot.py``):
  how this autopilot answers modes, arming, takeoff and landing, its boot texts and
  arming checks, failsafes and auto-disarm, parameters and their encoding.

Time. ``handle`` and ``tick`` get ``t``, simulation time [s], and ``wall``, a monotonic
wall clock [s]. The vehicle keeps its own clock ``now`` [s since power-on, its first
call]: it follows ``wall`` while ``t`` stands still at its first value, and ``t`` once
that moves. In lockstep the plant's clock is frozen at 0 until every vehicle is active
(the start gate), so the boot, arming refusals and auto-disarm progress on the wall
clock while the gate is closed, exactly as a real autopilot would while its clients get
ready; once the gate opens (and from the start in real time) everything the vehicle does
is a function of simulation time, so a lockstep run stays repeatable. Setpoint-loss
failsafes (COM_OF_LOSS_T, GUID_TIMEOUT) always run on ``t`` as before.

Where the vehicle is: ``start = 'air'`` (the paper's setting) starts in the air (IN_AIR);
``'ground'`` starts landed at height 0. The server reports the height each step
(:meth:`Vehicle.set_altitude`) and integrates :meth:`Vehicle.flown` over each control period.
:meth:`Vehicle.u_applied` is what the autopilot is asked to fly: 0 unless the vehicle may
move — the client's setpoint when armed in OFFBOARD/GUIDED in the air, the dialect's own climb
in a takeoff, the descent in a landing, never below the ground. With ``response = 'ideal'``
(the paper) the vehicle flies exactly that; with ``'autopilot'`` the client's setpoint goes
through the dialect's motion model (``plant/motion.py``: velocity loop, limits, airframe), whose
firmware parameters are in the vehicle's parameter list (PARAM_SET changes them in flight).
See docs/plant.md for the behaviour table.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter, deque
from collections.abc import Callable
from enum import StrEnum

import numpy as np

from loadshare.bridge.autopilots import mode_name
from loadshare.bridge.frames import C_FLIP, paper_quat_to_mavlink, rotate, rotate_inverse, yaw_from_quat
from loadshare.bridge.mav import FORCE_ARM_MAGIC, MAV_COMP_ID_AUTOPILOT, mavlink
from loadshare.bridge.scenario import PLANT_STARTS, VEHICLE_RESPONSES
from loadshare.plant import telemetry
from loadshare.plant.dialect import ACCEPTED, DENIED, UNSUPPORTED, BootProfile, Frames, Param, Reply, make_dialect
from loadshare.plant.motion import make_motion

__all__ = [
    "Vehicle",
    "FlightPhase",
    "SetpointError",
    "setpoint_to_body",
    "MessageSchedule",
]

_TOUCH_M = 0.02
"""At or below this height [m] the vehicle touches the ground."""
_LIFT_M = 0.10
"""Above this height [m] a vehicle on the ground has left it."""
SETTLE_M = 0.01
"""Lockstep, before the start gate: within this distance [m] of its takeoff's target the height hold
after an autopilot takeoff counts as complete, and the AM is put at rest at the target
(:meth:`Vehicle.settle`). A choice of the plant, within what the real hold does: the recorded
ArduCopter 4.7 SITL hover after its takeoff (``tests/data/arducopter-boot-to-land.tlog``, LOCAL_POSITION_NED
50.4–59.4 s after boot) still creeps by 2 cm (4.876 → 4.896 m up). The hold law (``Climb.hold``, 1.2/s)
flies there from the takeoff's 0.35 m in ≈ 3 s."""
_IN_AIR_M = 1.0
"""Above this height [m] PX4's hover-thrust estimator counts the vehicle in the air until it lands
(MulticopterHoverThrustEstimator.cpp: ``local_pos.dist_bottom > 1.f``)."""
_TEXT_LEN = 50
"""STATUSTEXT.text bytes; longer texts go out in chunks (MAVLink 2 id / chunk_seq)."""

_VELOCITY_ONLY = (
    mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE
)
_VELOCITY_USED = (
    mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
)
_ACCEL_IGNORED = (
    mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
)


class FlightPhase(StrEnum):
    """Where a vehicle is in its flight (``Vehicle.phase``)."""

    GROUND = "ground"
    TAKEOFF = "takeoff"
    """The autopilot's own climb (NAV_TAKEOFF, PX4 AUTO.TAKEOFF), on the ground until lift-off."""
    AIR = "air"
    LANDING = "landing"
    """The autopilot's landing mode, descending."""


@dataclasses.dataclass(frozen=True, slots=True)
class _PhaseRules:
    """What one :class:`FlightPhase` means (one row of ``Vehicle._PHASES``)."""

    fly: Callable[[Vehicle, float | None], list[tuple[int, str]]]
    """Advance from the reported height [m]: (vehicle, height) -> texts."""
    vertical: Callable[[Vehicle, np.ndarray, float], float | None]
    """Up velocity [m/s] the autopilot flies by itself: (vehicle, q_IB, height) -> velocity, None = the client's u."""
    landed_state: Callable[[Vehicle], int]
    """EXTENDED_SYS_STATE landed_state (MAV_LANDED_STATE)."""
    lifted: Callable[[Vehicle], bool]
    """Off the ground or leaving it."""


class SetpointError(ValueError):
    """A setpoint the vehicle refuses; ``silent`` mirrors autopilots that stop without a message."""

    def __init__(self, reason: str, silent: bool = False):
        super().__init__(reason)
        self.reason = reason
        self.silent = silent


def setpoint_to_body(
    frame: int, type_mask: int, vel: tuple[float, float, float], q_ib: np.ndarray, frames: Frames, limit_mps: float
) -> np.ndarray:
    """Map a SET_POSITION_TARGET_LOCAL_NED velocity setpoint to u_i (contract 3).

    Parameters
    ----------
    frame : int
        MAV_FRAME: LOCAL_NED / LOCAL_OFFSET_NED world NED, BODY_NED / BODY_OFFSET_NED
        heading-relative (forward, right, down), BODY_FRD (where ``frames.body_frd``).
    type_mask : int
        POSITION_TARGET_TYPEMASK; must select velocity only (position ignored, velocity
        used). Accelerations, if used, are ignored unless FORCE is also set, which is refused.
    vel : tuple of float
        vx, vy, vz [m/s] in ``frame``.
    q_ib : array_like, shape (4,)
        Payload attitude q_IB (body FLU → world NWU) at receipt.
    frames : Frames
        The frames the dialect accepts (``Dialect.frames``).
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
    if (type_mask & _VELOCITY_ONLY) != _VELOCITY_ONLY or (type_mask & _VELOCITY_USED) != 0:
        raise SetpointError(f"setpoint type_mask {type_mask} is not velocity-only (plant supports velocity)")
    if (type_mask & mavlink.POSITION_TARGET_TYPEMASK_FORCE_SET) and (type_mask & _ACCEL_IGNORED) != _ACCEL_IGNORED:
        raise SetpointError("setpoint FORCE with accelerations is not supported")
    vx, vy, vz = float(vel[0]), float(vel[1]), float(vel[2])  # checked on floats: numpy calls cost µs each
    if not (math.isfinite(vx) and math.isfinite(vy) and math.isfinite(vz)):
        raise SetpointError("setpoint velocity is not finite")
    speed = math.hypot(vx, vy, vz)
    if speed > limit_mps:
        raise SetpointError(f"setpoint speed {speed:.3g} m/s exceeds {limit_mps:g} m/s")
    v = np.array((vx, vy, vz))
    if frame in frames.ned:
        v_ned = v
    elif frame in frames.heading:
        psi = yaw_from_quat(paper_quat_to_mavlink(q_ib))
        c, s = math.cos(psi), math.sin(psi)
        v_ned = np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])
    elif frame == mavlink.MAV_FRAME_BODY_FRD and frames.body_frd:
        return C_FLIP @ v
    else:
        raise SetpointError(f"setpoint frame {frame} is not supported", silent=frames.silent_refusal)
    return rotate_inverse(q_ib, C_FLIP @ v_ned)


class MessageSchedule:
    """Per-message stream intervals and due times on one clock [s].

    ``interval[msg_id]`` is the period [s] or None (stopped); it is changed through :meth:`set_interval`
    only, which keeps the running streams and the earliest due time, so a publish at which nothing is due
    (most of a low-rate link's) costs one compare.
    """

    def __init__(self, defaults_hz: dict[int, float]):
        self.defaults = {m: (1.0 / hz if hz > 0 else None) for m, hz in defaults_hz.items()}
        self.interval: dict[int, float | None] = dict(self.defaults)
        self.next_due: dict[int, float] = {m: 0.0 for m in self.interval}
        self._running: list[tuple[int, float]] = []  # (msg_id, period) of the streams not stopped, in interval's order
        self._earliest = math.inf  # the earliest next_due of a running stream
        self._streams_changed()

    def _streams_changed(self) -> None:
        self._running = [(m, p) for m, p in self.interval.items() if p is not None]
        self._earliest = min((self.next_due[m] for m, _ in self._running), default=math.inf)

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
        self._streams_changed()
        return True

    def reset(self, now: float) -> None:
        """Make every stream due at ``now`` (clock change)."""
        for m in self.next_due:
            self.next_due[m] = now
        self._streams_changed()

    def due(self, now: float, tol: float = 1e-9) -> list[int]:
        """Message ids due at ``now``; advances their due times."""
        at = now + tol
        if at < self._earliest:
            return []
        out = []
        next_due = self.next_due
        earliest = math.inf
        for m, period in self._running:
            nd = next_due[m]
            if at >= nd:
                out.append(m)
                nd += period
                if nd <= at:  # fell behind (or period < tick): no burst
                    nd = now + period
                next_due[m] = nd
            if nd < earliest:
                earliest = nd
        self._earliest = earliest
        return out


class _PowerOnClock:
    """The vehicle's own clock [s since power-on]: wall time while simulation time stands still
    at its first value, simulation time once it moves (see the module docstring). Monotonic."""

    def __init__(self):
        self.now = 0.0
        self._t0: float | None = None
        self._wall0 = 0.0
        self._sim_base: float | None = None  # now [s] when simulation time took over

    def update(self, t: float, wall: float) -> float:
        if self._t0 is None:
            self._t0, self._wall0 = t, wall
        if self._sim_base is None and t != self._t0:
            self._sim_base = self.now
        now = self._sim_base + (t - self._t0) if self._sim_base is not None else wall - self._wall0
        self.now = max(self.now, now)
        return self.now


class Vehicle:
    """One AM as a MAVLink autopilot.

    Parameters
    ----------
    index : int
        Vehicle index i (0-based); sysid = i+1.
    dialect : str
        Autopilot to imitate: a registered dialect (:func:`loadshare.plant.dialect.dialect_names`).
    mav : pymavlink MAVLink
        Encoder with srcSystem i+1, srcComponent 1.
    speed_limit_mps : float
        Largest accepted setpoint speed [m/s].
    log : callable, optional
        ``log(event, **fields)`` for structured events (``mode``, ``arm``, ``failsafe``,
        ``landed_state``, ``boot``, ``command``, ``reject``, ``param``).
    boot : BootProfile, optional
        Boot profile (default: short).
    start : {'air', 'ground'}
        Where the vehicle is at power-on.
    payload : bool
        The AMs carry a shared payload (LAND / RTL refused).
    response : {'ideal', 'autopilot'}
        How the vehicle flies its velocity setpoint (module docstring).
    motion_params : dict, optional
        Firmware parameters of the motion model set at power-on (name -> value, firmware units).
    """

    def __init__(
        self,
        index: int,
        dialect: str,
        mav,
        speed_limit_mps: float,
        *,
        log=None,
        boot: BootProfile | None = None,
        start: str = "air",
        payload: bool = True,
        response: str = "ideal",
        motion_params: dict[str, float] | None = None,
    ):
        if start not in PLANT_STARTS:
            raise ValueError(f"unknown start {start!r} (known: {', '.join(PLANT_STARTS)})")
        if response not in VEHICLE_RESPONSES:
            raise ValueError(f"unknown response {response!r} (known: {', '.join(VEHICLE_RESPONSES)})")
        self.index = index
        self.sysid = index + 1
        self.ap = make_dialect(dialect, boot=boot, payload=payload)
        """The autopilot dialect (plant/px4.py, plant/ardupilot.py)."""
        self.dialect = self.ap.name
        """Dialect name ('px4', 'ardupilot')."""
        self.autopilot = self.ap.autopilot
        self.payload = payload
        self.mav = mav
        self.speed_limit = float(speed_limit_mps)
        self._log = log or (lambda event, **kw: None)
        self.counters: Counter[str] = Counter()
        self.schedules: dict[telemetry.Link, MessageSchedule] = {
            link: MessageSchedule(self.ap.stream_rates_hz.get(link, {})) for link in telemetry.Link}
        """Each link's streams (SET_MESSAGE_INTERVAL / REQUEST_DATA_STREAM act on the link they came in on)."""
        self.requested: list[tuple[telemetry.Link, int]] = []
        """One-shot messages to send (MAV_CMD_REQUEST_MESSAGE): (link, message id), drained by the caller."""
        self._rx_link = telemetry.Link.OFFBOARD  # the link of the message being handled
        self.on_active: Callable[[bool], None] | None = None
        """Called with the new :attr:`active` whenever it changes (the server tells its clock; None: nobody)."""
        self._init_protocol_state()
        self._init_flight_state(start)
        self.response = response
        self._motion = make_motion(self.dialect, motion_params)
        """The dialect's motion model; it flies the setpoints only with response 'autopilot'
        (with 'ideal' it holds the parameters and checks PARAM_SET values)."""
        self._motion.disarmed()  # powered on disarmed (PX4: the hover-thrust estimator at MPC_THR_HOVER)
        self.motion = self._motion if response == "autopilot" else None
        """The motion model that flies this vehicle's setpoints, None with the ideal response."""
        self._motion_names = frozenset(f.name for f in dataclasses.fields(self._motion.params))
        plist = self.ap.params(self.sysid) + self._motion_param_list()
        self.params = {p.name: p for p in plist}
        self._param_order = [p.name for p in plist]

    def _motion_param_list(self) -> list[Param]:
        """The motion model's firmware parameters as entries of the parameter list (acted on only
        with the autopilot response; with 'ideal' stored and echoed like the firmware's)."""
        out = []
        for f in dataclasses.fields(self._motion.params):
            value = getattr(self._motion.params, f.name)
            lo, hi = f.metadata["range"]
            if f.metadata["wire"] == "int16":
                out.append(Param(f.name, value, "int", lo, hi, honoured=self.motion is not None,
                                 int_type=mavlink.MAV_PARAM_TYPE_INT16))
            else:
                out.append(Param(f.name, value, "real", lo, hi, honoured=self.motion is not None))
        return out

    def _init_protocol_state(self) -> None:
        self.armed = False
        """Armed (written by :meth:`set_armed` only)."""
        self.custom_mode = self.ap.initial_mode
        """HEARTBEAT custom_mode (written by :meth:`enter_mode` only)."""
        self.offboard = False
        """In PX4 OFFBOARD / ArduPilot GUIDED (follows :attr:`custom_mode`)."""
        self.active = False
        """Armed and in OFFBOARD/GUIDED: a client commands it (contract 4; follows :attr:`armed` and
        :attr:`custom_mode`). Attributes, not properties: the server and the clock ask them per vehicle and
        message; their two writers keep them (:meth:`_mode_state_changed`)."""
        self._mode_state_changed()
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
        self._text_wall: dict[str, float] = {}
        self._chunk_id = 0
        self._clock = _PowerOnClock()
        self.t = 0.0
        """Simulation time [s] of the latest call."""
        self._wall = 0.0
        self._sched_now = 0.0  # value [s] of the clock the streams are scheduled on
        self._boot_done = self.ap.timeline.boot_s <= 0
        self._boot_text_k = 0

    def _init_flight_state(self, start: str) -> None:
        self.phase = FlightPhase.GROUND if start == "ground" else FlightPhase.AIR
        """Flight phase (:class:`FlightPhase`)."""
        self.altitude_m: float | None = 0.0 if start == "ground" else None
        """Height above the ground [m, up] as the server last reported it (None: not yet, in the air)."""
        self.armed_at = 0.0
        """``now`` [s] of the latest arming."""
        self.landed_at = 0.0
        """``now`` [s] when the vehicle was last found landed."""
        self.airborne_since_arm = start == "air"
        """The vehicle left the ground since it was armed (PX4 auto-disarm)."""
        self.takeoff_target_m: float | None = None
        """Target height of the takeoff in progress or just completed [m]; held until a client commands."""
        self.takeoff_requested_at = 0.0
        self.liftoff_time: float | None = None
        """``now`` [s] the takeoff climb started (None: still on the ground)."""
        self.up_since: float | None = None
        """``now`` [s] since when a client on the ground asks to climb (PX4 OFFBOARD), None if it does not."""
        self._touch_since: float | None = None
        self._last_landed_state = self.landed_state
        self.gate_hold = False
        """Lockstep, before the start gate, for a client that answers samples (set by the server; a client paced
        in real time is released at once, :meth:`open_gate`): the height hold after an autopilot
        takeoff goes on whatever the client sends (its setpoints apply from the gate, :meth:`open_gate`),
        and it ends at rest on the target (:meth:`settle`), so the experiment starts from a state that
        does not depend on when each vehicle got there."""

    # ------------------------------------------------------------------ state

    @property
    def now(self) -> float:
        """Vehicle clock [s since power-on] (module docstring)."""
        return self._clock.now

    @property
    def booting(self) -> bool:
        """The autopilot is still in MAV_STATE_BOOT."""
        return not self._boot_done

    def _mode_state_changed(self) -> None:
        """:attr:`armed` or :attr:`custom_mode` was written: :attr:`offboard` and :attr:`active` follow, and
        :attr:`on_active` hears of a change of :attr:`active`."""
        self.offboard = self.custom_mode == self.ap.offboard_mode
        active = self.armed and self.offboard
        if active != self.active:
            self.active = active
            if self.on_active is not None:
                self.on_active(active)

    @property
    def commanded(self) -> bool:
        """Active with a live client setpoint (not timed out)."""
        return self.active and self.have_setpoint and not self.guided_timed_out

    @property
    def lifted(self) -> bool:
        """Off the ground or leaving it (takeoff climb started, in the air, landing)."""
        return self._PHASES[self.phase].lifted(self)

    @property
    def landed_state(self) -> int:
        """EXTENDED_SYS_STATE landed_state (MAV_LANDED_STATE)."""
        return self._PHASES[self.phase].landed_state(self)

    @property
    def taking_off_on_ground(self) -> bool:
        """In a takeoff that has not left the ground yet."""
        return self.phase == FlightPhase.TAKEOFF and self.liftoff_time is None

    @property
    def autonomous(self) -> bool:
        """The autopilot flies the vehicle by itself and its client can only wait: a takeoff (spool-up
        and climb; ArduCopter cancels it on a setpoint) or, with :attr:`gate_hold`, the height hold
        after it until it is within :data:`SETTLE_M` of the target."""
        if not self.armed:
            return False
        if self.phase == FlightPhase.TAKEOFF:
            return True
        return (self.gate_hold and self.phase == FlightPhase.AIR and self.takeoff_target_m is not None
                and self.altitude_m is not None and abs(self.takeoff_target_m - self.altitude_m) > SETTLE_M)

    @property
    def system_status(self) -> int:
        """HEARTBEAT system_status (MAV_STATE)."""
        return self.ap.system_status(self)

    @property
    def position_ready(self) -> bool:
        """The autopilot's position estimate is ready (armable in OFFBOARD/GUIDED)."""
        return self.ap.position_ready(self)

    @property
    def attitude_ready(self) -> bool:
        """The autopilot's attitude estimate is ready."""
        return self.ap.attitude_ready(self)

    @property
    def armable(self) -> bool:
        """Arming in the current mode would pass the checks."""
        return not self.ap.arm_failures(self, self.custom_mode)

    def base_mode(self) -> int:
        """HEARTBEAT base_mode."""
        return self.ap.base_mode(self)

    def stream_alive(self, wall: float | None = None, t: float | None = None, max_age_s: float = 1.0) -> bool:
        """PX4's offboard signal check: a valid setpoint arrived within ``max_age_s`` (COM_OF_LOSS_T).

        PX4 (``OffboardChecks``) accepts OFFBOARD when an offboard control message is at most
        COM_OF_LOSS_T old — one setpoint suffices, which is what MAVSDK's
        ``set_velocity_ned(); start()`` relies on. Checked on the wall clock, or on sim time when
        sim time advanced since (a frozen lockstep clock ages nothing, so a stream sent before
        the gate stays alive only while it keeps coming). Default: the latest call's clocks.
        """
        wall = self._wall if wall is None else wall
        t = self.t if t is None else t
        if not self._sp_hist:
            return False
        w1, s1 = self._sp_hist[-1]
        return wall - w1 <= max_age_s or 0.0 < t - s1 <= max_age_s

    def param(self, name: str) -> float:
        """Current value of parameter ``name``."""
        return self.params[name].value

    # ------------------------------------------------------------------ server interface

    def set_altitude(self, alt_m: float) -> None:
        """The server's report of the vehicle's height above the ground [m, up] (every step)."""
        self.altitude_m = float(alt_m)

    def u_applied(self, q_ib: np.ndarray) -> np.ndarray:
        """u_i [m/s, body FLU] the plant applies now.

        0 unless the vehicle may move: the client's setpoint when commanded in the air, the
        dialect's climb in a takeoff (and the height hold after it), the descent in a landing,
        a client's climb from the ground where the dialect allows it; the down component is
        clamped at height 0.
        """
        return self._applied(q_ib)[0]

    def _applied(self, q_ib: np.ndarray) -> tuple[np.ndarray, float | None]:
        """(:meth:`u_applied`, the autopilot's own up velocity or None): one look at the flight phase."""
        if not self.armed:
            return np.zeros(3), None
        up = self._vertical_override(q_ib)
        if up is not None:
            u = rotate_inverse(q_ib, np.array([0.0, 0.0, up]))
        elif self.commanded:
            u = self.u_cmd
        else:
            return np.zeros(3), None
        if self.altitude_m is not None and self.altitude_m <= 0.0:
            w = rotate(q_ib, u)
            if w[2] < 0.0:
                w[2] = 0.0
                u = rotate_inverse(q_ib, w)
        return u, up

    def flown(self, q_ib: np.ndarray, period_s: float) -> tuple[np.ndarray, np.ndarray]:
        """What the vehicle flies over the next ``period_s`` [s]: (mean, end) velocity [m/s, body FLU].

        The mean over the period gives the displacement; the end velocity is the vehicle's
        velocity at the next sample (what its telemetry reports then). Ideal response: both
        :meth:`u_applied`. Autopilot response: the client's setpoint (:meth:`u_applied` in world
        NED) through the motion model, which then advances by ``period_s``; the autopilot's own
        climbs, descents and holds (takeoff, landing, on the ground) are flown as the dialect
        shapes them and the model restarts from them (``follow``: what watches the whole flight,
        PX4's hover-thrust estimator, sees them); a disarmed vehicle's model is at rest
        (``disarmed``). The model learns the land detector's airborne state (``in_air``).
        Never below the ground.
        """
        u, up = self._applied(q_ib)
        m = self.motion
        if m is None:
            return u, u
        if not self.armed:
            m.disarmed()
            m.in_air = False
            return u, u
        # the land detector: airborne from above _IN_AIR_M until landed (PX4 mc_hover_thrust_estimator)
        h = self.altitude_m if self.altitude_m is not None else 0.0
        m.in_air = self.phase is not FlightPhase.GROUND and (m.in_air or h > _IN_AIR_M)
        if up is not None:
            m.follow(C_FLIP @ rotate(q_ib, u), period_s)
            return u, u
        v_ned = m.step(C_FLIP @ rotate(q_ib, u), period_s)
        if self.altitude_m is not None and self.altitude_m <= 0.0 and v_ned[2] > 0.0:
            v_ned[2] = 0.0
            m.state.vel[2] = min(m.state.vel[2], 0.0)
        return rotate_inverse(q_ib, C_FLIP @ v_ned), rotate_inverse(q_ib, C_FLIP @ m.state.vel)

    def moving(self, q_ib: np.ndarray) -> bool:
        """The vehicle moves or is asked to (a model still braking counts)."""
        if np.any(self.u_applied(q_ib)):
            return True
        return self.motion is not None and self.armed and bool(np.any(self.motion.state.vel))

    def _vertical_override(self, q_ib: np.ndarray) -> float | None:
        """Up velocity [m/s] the autopilot flies by itself now, None when the client's u applies."""
        h = self.altitude_m if self.altitude_m is not None else 0.0
        return self._PHASES[self.phase].vertical(self, q_ib, h)

    def _up_ground(self, q_ib: np.ndarray, h: float) -> float | None:
        if not self.commanded:
            return 0.0
        return self.ap.ground_climb(self, float(rotate(q_ib, self.u_cmd)[2]))

    def _up_takeoff(self, q_ib: np.ndarray, h: float) -> float | None:
        if self.liftoff_time is None or self.takeoff_target_m is None:
            return 0.0
        return self.ap.climb().velocity(self.now - self.liftoff_time, h, self.takeoff_target_m)

    def _up_landing(self, q_ib: np.ndarray, h: float) -> float | None:
        return -self.ap.land_speed(h)

    def _up_air(self, q_ib: np.ndarray, h: float) -> float | None:
        if (self.commanded and not self.gate_hold) or self.takeoff_target_m is None or self.altitude_m is None:
            return None
        return self.ap.climb().hold(h, self.takeoff_target_m)

    def set_schedule_clock(self, now: float) -> None:
        """Tell the vehicle the current value [s] of the clock its streams are scheduled on."""
        self._sched_now = now

    # ------------------------------------------------------------------ actions (for dialects)

    def enter_mode(self, mode: int, *, keep_takeoff: bool = False) -> None:
        """Switch to custom_mode ``mode`` with its side effects on the flight phase.

        Leaving a mode ends a takeoff and its height hold unless ``keep_takeoff``; the
        dialect's landing mode starts a landing from the air; leaving it while landing
        returns to the air.
        """
        if mode == self.custom_mode:
            return
        old = self.custom_mode
        self.custom_mode = mode
        self._log("mode", vehicle=self.index, t=round(self.t, 3), mode=mode_name(self.dialect, mode))
        self._mode_state_changed()
        if not keep_takeoff:
            self._end_takeoff()
        if mode == self.ap.offboard_mode and self.ap.fresh_setpoint_on_entry:
            self.have_setpoint = False
            self.u_cmd = np.zeros(3)
            self.guided_timed_out = False
        if mode == self.ap.land_mode and self.phase in (FlightPhase.AIR, FlightPhase.TAKEOFF):
            self._set_phase(FlightPhase.LANDING)
        elif old == self.ap.land_mode and self.phase == FlightPhase.LANDING:
            self._set_phase(FlightPhase.AIR)

    def set_armed(self, armed: bool, reason: str = "command") -> None:
        """Arm or disarm (logged); a disarm ends a takeoff."""
        if armed == self.armed:
            return
        self.armed = armed
        self._log("arm", vehicle=self.index, t=round(self.t, 3), armed=int(armed), reason=reason)
        self._mode_state_changed()
        if armed:
            self.armed_at = self.now
            self.airborne_since_arm = self.phase != FlightPhase.GROUND
        else:
            self._end_takeoff()
            self.up_since = None

    def start_takeoff(self, target_m: float) -> None:
        """Begin the autopilot's own climb to ``target_m`` [m above the ground]."""
        self.takeoff_target_m = float(target_m)
        self.takeoff_requested_at = self.now
        self.liftoff_time = None
        self._set_phase(FlightPhase.TAKEOFF)
        self._log("takeoff", vehicle=self.index, t=round(self.t, 3), target_m=round(float(target_m), 3))

    def cancel_takeoff(self) -> None:
        """A takeoff still on the ground is abandoned (the vehicle stays down)."""
        if self.taking_off_on_ground:
            self.takeoff_target_m = None
            self._set_phase(FlightPhase.GROUND)

    def _end_takeoff(self) -> None:
        """A takeoff (or its height hold) ends: in the air the vehicle holds, on the ground it stays."""
        if self.phase == FlightPhase.TAKEOFF:
            self._set_phase(FlightPhase.AIR if self.liftoff_time is not None else FlightPhase.GROUND)
        self.takeoff_target_m = None
        self.liftoff_time = None

    def settle(self, height_m: float) -> float | None:
        """With :attr:`gate_hold`: the height [m] to put the AM at, at rest, when its hold after a takeoff
        is within :data:`SETTLE_M` of the target at ``height_m`` [m] (the motion model is put at rest
        too); None otherwise (nothing changes)."""
        if not (self.gate_hold and self.armed and self.phase == FlightPhase.AIR and self.takeoff_target_m is not None
                and abs(self.takeoff_target_m - height_m) <= SETTLE_M):
            return None
        if self.motion is not None:
            self.motion.reset()
        return self.takeoff_target_m

    def open_gate(self) -> None:
        """The start gate opened (or the client is paced in real time): :attr:`gate_hold` ends; a client that
        already commands takes over now."""
        if not self.gate_hold:
            return
        self.gate_hold = False
        if self.commanded:
            self.release_hold()

    def stop_on_setpoint_timeout(self) -> None:
        """The setpoint timed out (ArduCopter GUID_TIMEOUT): the vehicle stops until the next valid setpoint."""
        self.guided_timed_out = True

    def release_hold(self) -> None:
        """A client commands: the height hold after a takeoff ends (in a takeoff climb too); with
        :attr:`gate_hold` only at the gate (:meth:`open_gate`)."""
        if self.gate_hold:
            return
        if self.phase == FlightPhase.TAKEOFF and self.liftoff_time is not None:
            self._set_phase(FlightPhase.AIR)
        if self.phase != FlightPhase.TAKEOFF:
            self.takeoff_target_m = None
            self.liftoff_time = None

    def _set_phase(self, phase: FlightPhase) -> None:
        if phase == self.phase:
            return
        was_lifted = self.lifted
        self.phase = phase
        if phase == FlightPhase.GROUND:
            if was_lifted:
                self.landed_at = self.now
            self._touch_since = None
        elif phase != FlightPhase.TAKEOFF:
            self.airborne_since_arm = self.airborne_since_arm or self.armed
        self._note_landed_state()

    def _note_landed_state(self) -> None:
        ls = self.landed_state
        if ls != self._last_landed_state:
            self._last_landed_state = ls
            name = mavlink.enums["MAV_LANDED_STATE"][ls].name.removeprefix("MAV_LANDED_STATE_")
            self._log("landed_state", vehicle=self.index, t=round(self.t, 3), state=name)

    def count(self, name: str) -> None:
        """Add one to counter ``name``."""
        self.counters[name] += 1

    def log(self, event: str, **fields) -> None:
        """A structured event with this vehicle's id and the simulation time."""
        self._log(event, vehicle=self.index, t=round(self.t, 3), **fields)

    # ------------------------------------------------------------------ outputs

    def text(self, severity: int, text: str, wall: float | None = None, key: str | None = None):
        """One STATUSTEXT (text cut at 50 bytes); rate-limited to 1/s per ``key`` when ``wall`` is given (else None)."""
        if wall is not None:
            k = key or text
            if wall - self._text_wall.get(k, -math.inf) < 1.0:
                return None
            self._text_wall[k] = wall
        return self.mav.statustext_encode(severity, text.encode()[:_TEXT_LEN])

    def statustexts(self, severity: int, text: str) -> list:
        """The STATUSTEXTs of ``text``: one message, or MAVLink 2 chunks (shared id, chunk_seq
        0, 1, …, the last shorter than 50 bytes) when it is longer, as PX4 sends its long texts."""
        raw = text.encode()
        if len(raw) <= _TEXT_LEN:
            return [self.mav.statustext_encode(severity, raw)]
        self._chunk_id = self._chunk_id % 65535 + 1
        parts = [raw[k : k + _TEXT_LEN] for k in range(0, len(raw), _TEXT_LEN)]
        if len(parts[-1]) == _TEXT_LEN:
            parts.append(b"")
        return [self.mav.statustext_encode(severity, p, self._chunk_id, k) for k, p in enumerate(parts)]

    def _say(self, texts, out: list) -> None:
        for severity, text in texts:
            out.extend(self.statustexts(severity, text))

    def _ack(self, msg, command: int, result: int):
        return self.mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    def _reject(self, counter: str, out: list, text: str | None, wall: float, severity: int = mavlink.MAV_SEVERITY_WARNING):
        self.counters[counter] += 1
        self._log("reject", vehicle=self.index, t=round(self.t, 3), what=counter, reason=text or "")
        if text:
            m = self.text(severity, text, wall, key=counter)
            if m is not None:
                out.append(m)

    # ------------------------------------------------------------------ periodic

    def _advance(self, t: float, wall: float) -> None:
        """Update the clocks and the boot state to (t, wall)."""
        self.t, self._wall = t, wall
        now = self._clock.update(t, wall)
        if not self._boot_done and now >= self.ap.timeline.boot_s:
            self._boot_done = True
            self._log("boot", vehicle=self.index, t=round(t, 3), boot_s=round(now, 3), status="STANDBY")
            self.ap.on_boot_end(self)

    def tick(self, t: float, wall: float) -> list:
        """Boot progress, flight phases, failsafes and auto-disarm at (t, wall); returns STATUSTEXTs to send."""
        self._advance(t, wall)
        out: list = []
        texts = self.ap.timeline.texts
        while self._boot_text_k < len(texts) and texts[self._boot_text_k].at_s <= self.now:
            b = texts[self._boot_text_k]
            out.extend(self.statustexts(b.severity, b.text))
            self._boot_text_k += 1
        texts = self._fly()
        if texts:
            self._say(texts, out)
        texts = self.ap.tick(self)
        if texts:
            self._say(texts, out)
        self._note_landed_state()
        return out

    def _fly(self) -> list[tuple[int, str]]:
        """Advance the flight phase from the reported height; returns texts (landing)."""
        return self._PHASES[self.phase].fly(self, self.altitude_m)

    def _fly_takeoff(self, h: float | None) -> list[tuple[int, str]]:
        if not self.armed:
            return self._fly_air(h)
        if self.liftoff_time is None:
            at = self.ap.liftoff_at(self, self.takeoff_requested_at)
            if self.now >= at:
                self.liftoff_time = at
                self.airborne_since_arm = True
        elif h is not None and self.takeoff_target_m is not None and h >= self.takeoff_target_m - self.ap.climb().done_m:
            self._set_phase(FlightPhase.AIR)
            self.ap.on_takeoff_done(self)
        return []

    def _fly_ground(self, h: float | None) -> list[tuple[int, str]]:
        if h is not None and h > _LIFT_M:
            self._set_phase(FlightPhase.AIR)
        return []

    def _fly_air(self, h: float | None) -> list[tuple[int, str]]:
        """In the air or landing: the land detector (on the ground ``land_detect_s`` → landed)."""
        if h is None:
            return []
        if h > _TOUCH_M:
            self._touch_since = None
        elif self._touch_since is None:
            self._touch_since = self.now
        elif self.now - self._touch_since >= self.ap.land_detect_s:
            landing = self.phase == FlightPhase.LANDING
            self._set_phase(FlightPhase.GROUND)
            return self.ap.on_landed(self, landing)
        return []

    # ------------------------------------------------------------------ input

    def accepts_target(self, msg) -> bool:
        """Target filtering: target_system own or 0, target_component 1 or 0 (if present)."""
        ts = getattr(msg, "target_system", None)
        if ts is not None and ts not in (0, self.sysid):
            return False
        tc = getattr(msg, "target_component", None)
        if tc is not None and tc not in (0, MAV_COMP_ID_AUTOPILOT):
            return False
        return True

    def handle(self, msg, t: float, wall: float, q_ib: np.ndarray,
               link: telemetry.Link = telemetry.Link.OFFBOARD, *, mtype: str | None = None,
               targeted: bool | None = None) -> list:
        """Process one decoded message; return the messages to send (on ``link``, the one it came in on).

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
        link : Link
            The link the message came in on (its stream requests act on that link's schedule).
        mtype : str, optional
            ``msg.get_type()``, when the caller has asked it already.
        targeted : bool, optional
            :meth:`accepts_target` of ``msg``, when the caller has asked it already (the server, for setpoints).
        """
        if mtype is None:
            mtype = msg.get_type()
        out: list = []
        self._rx_link = link
        self._advance(t, wall)
        if mtype == "BAD_DATA":
            self.counters["bad_data"] += 1
            return out
        if mtype.startswith("UNKNOWN_"):
            self.counters["unknown_msg"] += 1
            return out
        if not (self.accepts_target(msg) if targeted is None else targeted):
            self.counters["wrong_target"] += 1
            return out
        handler = self._HANDLERS.get(mtype)
        if handler is None:
            if mtype != "HEARTBEAT":
                self.counters["ignored_msg"] += 1
            return out
        handler(self, msg, q_ib, out)
        return out

    def _on_param_request_list(self, msg, q_ib, out: list) -> None:
        out.extend(self._param_value(k) for k in range(len(self._param_order)))

    def _on_param_request_read(self, msg, q_ib, out: list) -> None:
        k = msg.param_index
        if k < 0:
            name = _param_name(msg.param_id)
            k = self._param_order.index(name) if name in self.params else -1
        if 0 <= k < len(self._param_order):
            out.append(self._param_value(k))
        else:
            self.counters["param_unknown"] += 1

    def _on_mission_request_list(self, msg, q_ib, out: list) -> None:
        out.append(self.mav.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type))

    def _on_timesync(self, msg, q_ib, out: list) -> None:
        if msg.tc1 == 0:
            out.append(self.mav.timesync_encode(int(round(self.t * 1e9)) + 1, msg.ts1))

    def _on_ping(self, msg, q_ib, out: list) -> None:
        if msg.target_system == 0:
            out.append(self.mav.ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()))

    # ---- setpoints

    def _on_setpoint(self, msg, q_ib, out: list) -> None:
        self.sp_count += 1
        self.last_sp_stamp = int(msg.time_boot_ms)
        if not self.ap.setpoints_outside_offboard and not self.offboard:
            self.counters["setpoint_outside_guided"] += 1  # ArduPilot ignores them silently
            return
        try:
            u = setpoint_to_body(
                int(msg.coordinate_frame), int(msg.type_mask), (msg.vx, msg.vy, msg.vz), q_ib, self.ap.frames,
                self.speed_limit,
            )
        except SetpointError as exc:
            self.u_cmd = np.zeros(3)
            self.have_setpoint = True  # hold: u = 0
            self._reject("setpoint_rejected", out, None if exc.silent else f"Setpoint refused: {exc.reason}", self._wall)
            return
        self.u_cmd = u
        self.have_setpoint = True
        self.guided_timed_out = False
        self.last_valid_sp_t = self.t
        self._sp_hist.append((self._wall, self.t))
        if self.phase != FlightPhase.GROUND or float(rotate(q_ib, u)[2]) <= 0.0:
            self.up_since = None
        elif self.up_since is None:
            self.up_since = self.now
        if self.offboard:
            self.ap.on_setpoint(self)

    # ---- modes

    def _on_set_mode(self, msg, q_ib, out: list) -> None:
        if not msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self.counters["set_mode_rejected"] += 1
            return
        reply = self.ap.set_mode(self, self.ap.mode_of_message(int(msg.custom_mode)))
        self._count_result(mavlink.MAVLINK_MSG_ID_SET_MODE, reply.result)
        if self.ap.set_mode_ack_command is None:
            self._say(reply.texts, out)
        else:
            self._reply(msg, self.ap.set_mode_ack_command, reply, out)

    # ---- commands

    def _on_command(self, msg, q_ib, out: list) -> None:
        if msg.get_type() == "COMMAND_LONG":
            p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        else:
            p = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
        cmd = int(msg.command)
        post: list = []
        reply = self._command(cmd, p, post)
        self._count_result(cmd, reply.result)
        self._log("command", vehicle=self.index, t=round(self.t, 3), command=cmd, result=reply.result)
        self._reply(msg, cmd, reply, out)
        out.extend(post)

    def _count_result(self, cmd: int, result: int) -> None:
        if result != ACCEPTED:
            self.counters[f"command_{cmd}_result_{result}"] += 1

    def _reply(self, msg, command: int, reply: Reply, out: list) -> None:
        texts: list = []
        self._say(reply.texts, texts)
        ack = self._ack(msg, command, reply.result)
        out.extend([ack, *texts] if self.ap.texts_after_ack else [*texts, ack])

    def _command(self, cmd: int, p: list[float], post: list) -> Reply:
        """The reply to command ``cmd``; messages that follow its ACK go to ``post``."""
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            arm = _num(p[0], -1.0)
            if arm not in (0.0, 1.0):
                return Reply(DENIED)
            return self.ap.arm(self, _num(p[1]) in FORCE_ARM_MAGIC) if arm == 1.0 else self.ap.disarm(self)
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            if not int(_num(p[0])) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return Reply(DENIED)
            return self.ap.set_mode(self, self.ap.mode_of_command([_num(x) for x in p[:3]]))
        if cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            return self.ap.takeoff(self, p[6] if p[6] is not None else math.nan)
        if cmd == mavlink.MAV_CMD_NAV_LAND:
            return self.ap.land(self)
        if cmd == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return self.ap.return_to_launch(self)
        return Reply(self._stream_command(cmd, p, post))

    def _stream_command(self, cmd: int, p: list[float], post: list) -> int:
        """Message intervals and requests (the same for every dialect), on the link the command came in on."""
        mid = _num(p[0], -1.0)
        schedule = self.schedules[self._rx_link]
        if cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            if mid not in telemetry.STREAMABLE:
                return DENIED
            ok = schedule.set_interval(int(mid), _num(p[1], math.nan), self._sched_now)
            return ACCEPTED if ok else DENIED
        if cmd == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:  # MESSAGE_INTERVAL after the ack
            if mid not in telemetry.STREAMABLE:
                return DENIED
            period = schedule.interval.get(int(mid))
            us = -1 if period is None else int(round(period * 1e6))
            post.append(self.mav.message_interval_encode(int(mid), us))
            return ACCEPTED
        if cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            if mid not in telemetry.STREAMABLE and mid not in telemetry.ONE_SHOT:
                return DENIED
            self.requested.append((self._rx_link, int(mid)))
            return ACCEPTED
        if cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self.requested.append((self._rx_link, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
            return ACCEPTED
        return UNSUPPORTED

    def _on_request_data_stream(self, msg, q_ib, out: list) -> None:
        """REQUEST_DATA_STREAM (ArduPilot): a stream group's rate on this link; start_stop 0 stops it,
        MAV_DATA_STREAM_ALL sets every group. An autopilot without groups (PX4) ignores it."""
        groups = self.ap.data_streams
        if groups is None:
            self.counters["ignored_msg"] += 1
            return
        if msg.start_stop not in (0, 1):
            self.counters["data_stream_rejected"] += 1
            return
        sid = int(msg.req_stream_id)
        chosen = groups.values() if sid == mavlink.MAV_DATA_STREAM_ALL else [groups.get(sid, ())]
        rate = float(msg.req_message_rate) if msg.start_stop == 1 else 0.0
        schedule = self.schedules[self._rx_link]
        for ids in chosen:
            for mid in ids:
                schedule.set_interval(mid, 1e6 / rate if rate > 0 else -1, self._sched_now)

    # ---- parameters

    def _param_value(self, k: int):
        prm = self.params[self._param_order[k]]
        if prm.kind == "int":
            ptype, value = prm.int_type, self.ap.encode_int(prm.value)
        else:
            ptype, value = mavlink.MAV_PARAM_TYPE_REAL32, float(prm.value)
        return self.mav.param_value_encode(prm.name.encode(), value, ptype, len(self._param_order), k)

    def _on_param_set(self, msg, q_ib, out: list) -> None:
        name = _param_name(msg.param_id)
        prm = self.params.get(name)
        if prm is None:
            self._reject("param_unknown", out, None, self._wall)
            return
        k = self._param_order.index(name)
        if prm.readonly:
            self._reject("param_readonly", out, f"Param {name} is read-only", self._wall)
            out.append(self._param_value(k))
            return
        value = self.ap.decode_int(msg.param_value) if prm.kind == "int" else float(msg.param_value)
        if not math.isfinite(value) or not prm.lo <= value <= prm.hi or not self._motion_accepts(name, value):
            self._reject("param_invalid", out, f"Param {name}: {value:g} out of range", self._wall)
            out.append(self._param_value(k))
            return
        prm.value = value
        self._log("param", vehicle=self.index, name=name, value=value)
        out.append(self._param_value(k))

    def _motion_accepts(self, name: str, value: float) -> bool:
        """A motion parameter's new value is one the model can fly (then it is set); other names: True."""
        if name not in self._motion_names:
            return True
        try:
            self._motion.with_param(name, value)
        except ValueError:
            return False
        return True

    def _landed_takeoff(self) -> int:
        return mavlink.MAV_LANDED_STATE_ON_GROUND if self.liftoff_time is None else mavlink.MAV_LANDED_STATE_TAKEOFF

    _PHASES = {
        FlightPhase.GROUND: _PhaseRules(_fly_ground, _up_ground, lambda v: mavlink.MAV_LANDED_STATE_ON_GROUND,
                                        lambda v: False),
        FlightPhase.TAKEOFF: _PhaseRules(_fly_takeoff, _up_takeoff, _landed_takeoff,
                                         lambda v: v.liftoff_time is not None),
        FlightPhase.AIR: _PhaseRules(_fly_air, _up_air, lambda v: mavlink.MAV_LANDED_STATE_IN_AIR, lambda v: True),
        FlightPhase.LANDING: _PhaseRules(_fly_air, _up_landing, lambda v: mavlink.MAV_LANDED_STATE_LANDING,
                                         lambda v: True),
    }
    """flight phase -> its rules: how it advances, what it flies by itself, its landed_state, lifted."""

    _HANDLERS = {
        "SET_POSITION_TARGET_LOCAL_NED": _on_setpoint,
        "COMMAND_LONG": _on_command,
        "COMMAND_INT": _on_command,
        "SET_MODE": _on_set_mode,
        "PARAM_REQUEST_LIST": _on_param_request_list,
        "PARAM_REQUEST_READ": _on_param_request_read,
        "PARAM_SET": _on_param_set,
        "MISSION_REQUEST_LIST": _on_mission_request_list,
        "REQUEST_DATA_STREAM": _on_request_data_stream,
        "TIMESYNC": _on_timesync,
        "PING": _on_ping,
    }


def _num(x: float | None, default: float = 0.0) -> float:
    """A command parameter as a number (NaN / None → ``default``)."""
    return default if x is None or not math.isfinite(x) else float(x)


def _param_name(raw) -> str:
    return raw.decode(errors="replace") if isinstance(raw, bytes) else raw
