"""Offboard lifecycle of one agent, per autopilot dialect. No I/O.

A small state machine fed by what the link saw (:class:`Status`) and by the
results of the commands it asked for; it answers with :class:`Step`: at most one
command to send, and what to stream meanwhile. The runner executes it.

PX4 (spec §7, §9):
  PRESTREAM (zero velocity setpoints ≥ 10 Hz for ``prestream_s``) → ARM (COMMAND 400 p1 = 1,
  retried with back-off while refused; armed confirmed by HEARTBEAT bit 128) →
  OFFBOARD (DO_SET_MODE(1|128, 6, 0); control starts on ACK ACCEPTED as with MAVSDK, and
  the heartbeat must show custom_mode 393216 within ``confirm_s`` or the command is re-sent) →
  [CLIMB if landed: vz = −climb speed until ``takeoff_alt_m`` above the start] → ACTIVE.
ArduPilot (spec §7, §9, §11):
  GUIDED (DO_SET_MODE(1, 4, 0); confirmed custom_mode 4) → ARM (retried with back-off: a real
  ArduPilot answers FAILED for ~45 s until its EKF is ready) → [if landed:
  TAKEOFF (MAV_CMD_NAV_TAKEOFF p7 = ``takeoff_alt_m``) → AIRBORNE wait: no velocity setpoint
  until in air and 90 % of the altitude reached — setpoints on the ground cancel the takeoff] → ACTIVE.
Stop (signal or end of scenario): zero velocity, then HOLD — PX4 DO_SET_MODE(1|128, 4, 3),
ArduPilot DO_SET_MODE(1|128, 5) LOITER — confirmed in the heartbeat, then DONE.

A command that is denied is retried (arm with back-off, modes up to ``mode_tries`` times);
when the retries are exhausted the machine goes to FAILED with a reason.
"""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = [
    "Status",
    "Command",
    "Step",
    "Lifecycle",
    "PX4_OFFBOARD",
    "PX4_HOLD",
    "APM_GUIDED",
    "APM_LOITER",
    "ACCEPTED",
]

# MAVLink numbers used here (common.xml); kept literal so this module has no pymavlink import.
CMD_ARM = 400
CMD_DO_SET_MODE = 176
CMD_NAV_TAKEOFF = 22
ACCEPTED = 0
TIMEOUT = -1
LANDED_ON_GROUND = 1
LANDED_IN_AIR = 2

PX4_OFFBOARD = 6 << 16  # 393216
PX4_HOLD = (4 << 16) | (3 << 24)  # 50593792
APM_GUIDED = 4
APM_LOITER = 5
BASE_CUSTOM = 1
BASE_ARMED = 128


@dataclass
class Status:
    """What the vehicle last reported (input of :meth:`Lifecycle.update`)."""

    now: float
    """Wall time [s, monotonic]."""
    armed: bool = False
    custom_mode: int | None = None
    """HEARTBEAT custom_mode."""
    landed_state: int | None = None
    """EXTENDED_SYS_STATE landed_state; None if never received."""
    altitude_m: float | None = None
    """Height above the start of the lifecycle [m, up] (from LOCAL_POSITION_NED z), None if unknown."""


@dataclass(frozen=True)
class Command:
    """A COMMAND_LONG the runner should send (with ack wait and retransmission)."""

    name: str
    command: int
    params: tuple[float, ...]


@dataclass
class Step:
    """What to do now."""

    command: Command | None = None
    """Command to send (only when none is outstanding)."""
    stream: str = "none"
    """'none' (send no setpoint), 'zero' (zero velocity at the stream rate), 'climb' (vz = −climb),
    'control' (one setpoint per telemetry sample)."""
    log: list[tuple[str, dict]] = field(default_factory=list)
    """Events to log: (event, fields)."""


class Lifecycle:
    """The state machine of one agent.

    Parameters
    ----------
    dialect : {'px4', 'ardupilot'}
    takeoff_alt_m : float
        Altitude for MAV_CMD_NAV_TAKEOFF / the PX4 climb when the vehicle is landed [m].
    prestream_s : float
        PX4: zero setpoints streamed before the first arm attempt [s].
    arm_timeout_s : float
        Give up arming after this long [s].
    backoff_s : (first, max)
        Arming back-off after a refusal: doubles from first up to max [s].
    confirm_s : float
        How long a mode/arm change may take to show in the heartbeat before the command is re-sent [s].
    mode_tries : int
        Attempts for each mode change before FAILED.
    landed_wait_s : float
        How long to wait for an EXTENDED_SYS_STATE before assuming "in air" when none arrives [s].
    """

    def __init__(
        self,
        dialect: str,
        *,
        takeoff_alt_m: float = 5.0,
        prestream_s: float = 1.0,
        arm_timeout_s: float = 120.0,
        backoff_s: tuple[float, float] = (0.5, 5.0),
        confirm_s: float = 3.0,
        mode_tries: int = 5,
        landed_wait_s: float = 1.5,
        airborne_timeout_s: float = 60.0,
    ):
        if dialect not in ("px4", "ardupilot"):
            raise ValueError(f"unknown dialect {dialect!r}")
        self.dialect = dialect
        self.takeoff_alt_m = takeoff_alt_m
        self.prestream_s = prestream_s
        self.arm_timeout_s = arm_timeout_s
        self.backoff = backoff_s
        self.confirm_s = confirm_s
        self.mode_tries = mode_tries
        self.landed_wait_s = landed_wait_s
        self.airborne_timeout_s = airborne_timeout_s
        self.phase = "start"
        self.reason = ""
        self._t_phase = 0.0
        self._t0: float | None = None
        self._outstanding: str | None = None
        self._next_try = 0.0
        self._arm_delay = backoff_s[0]
        self._arm_start: float | None = None
        self._tries = 0
        self._awaiting_confirm = False
        self._stop_requested = False
        self._verify: tuple | None = None
        self._held_mode: int | None = None
        self._mode_lost = False
        self.arm_refusals = 0
        self.history: list[str] = []
        """Phases entered, in order."""

    # ---- inputs

    @property
    def active(self) -> bool:
        """True while the control loop owns the setpoints."""
        return self.phase == "active"

    @property
    def finished(self) -> bool:
        return self.phase in ("done", "failed")

    def request_stop(self) -> None:
        """Leave offboard/guided to a hold (idempotent)."""
        self._stop_requested = True

    def command_result(self, name: str, result: int, now: float) -> list[tuple[str, dict]]:
        """Feed the final result of a command that :meth:`update` asked for; returns log events."""
        self._outstanding = None
        log = [("command_result", {"command": name, "result": result})]
        ok = result == ACCEPTED
        if name == "arm":
            if ok:
                self._awaiting_confirm = True
                self._confirm_deadline = now + self.confirm_s
            else:
                self.arm_refusals += 1
                self._next_try = now + self._arm_delay
                log.append(("arm_refused", {"result": result, "retry_in_s": round(self._arm_delay, 2)}))
                self._arm_delay = min(self._arm_delay * 2.0, self.backoff[1])
        elif name in ("offboard", "guided", "hold"):
            if ok:
                self._awaiting_confirm = True
                self._confirm_deadline = now + self.confirm_s
            else:
                self._next_try = now + self.backoff[0]
                log.append(("mode_refused", {"command": name, "result": result, "tries": self._tries}))
        elif name == "takeoff":
            if ok:
                self._awaiting_confirm = True
            else:
                self._next_try = now + self._arm_delay
                log.append(("takeoff_refused", {"result": result, "tries": self._tries}))
        return log

    # ---- the machine

    def _enter(self, phase: str, now: float, log: list) -> None:
        self.phase = phase
        self._t_phase = now
        self._tries = 0
        self._awaiting_confirm = False
        self._next_try = now
        self.history.append(phase)
        log.append(("phase", {"phase": phase}))

    def _fail(self, reason: str, now: float, log: list) -> None:
        self.reason = reason
        self._enter("failed", now, log)
        log.append(("lifecycle_failed", {"reason": reason}))

    def _stream_for(self, phase: str) -> str:
        if phase == "active":
            return "control"
        if phase == "climb":
            return "climb"
        if self.dialect == "px4" and phase in ("prestream", "arm", "offboard", "stop_zero", "hold"):
            return "zero"
        if self.dialect == "ardupilot" and phase in ("stop_zero", "hold") and "active" in self.history:
            return "zero" if phase == "stop_zero" else "none"
        return "none"

    def _mode_command(self, which: str) -> Command:
        if which == "offboard":
            return Command("offboard", CMD_DO_SET_MODE, (BASE_CUSTOM | BASE_ARMED, 6, 0))
        if which == "guided":
            return Command("guided", CMD_DO_SET_MODE, (BASE_CUSTOM, APM_GUIDED, 0))
        if self.dialect == "px4":
            return Command("hold", CMD_DO_SET_MODE, (BASE_CUSTOM | BASE_ARMED, 4, 3))
        return Command("hold", CMD_DO_SET_MODE, (BASE_CUSTOM | BASE_ARMED, APM_LOITER, 0))

    def _mode_target(self, which: str) -> int:
        return {"offboard": PX4_OFFBOARD, "guided": APM_GUIDED}.get(
            which, PX4_HOLD if self.dialect == "px4" else APM_LOITER
        )

    def _mode_phase(self, which: str, st: Status, log: list, next_phase, early: bool = False) -> Command | None:
        """Send the mode command, wait for the heartbeat to show it, retry up to mode_tries.

        ``early``: go on as soon as the ACK is ACCEPTED (as MAVSDK's offboard.start() does) and
        verify the mode in the heartbeats of the next ``confirm_s`` (:meth:`_verify_mode`).
        """
        target = self._mode_target(which)
        if st.custom_mode == target and (self._awaiting_confirm or self._tries == 0):
            next_phase()
            if which != "hold":
                self._held_mode = target
            return None
        if early and self._awaiting_confirm:
            tries = self._tries
            next_phase()
            self._verify = (which, target, st.now + self.confirm_s, tries)
            return None
        if self._outstanding is not None:
            return None
        if self._awaiting_confirm and st.now < self._confirm_deadline:
            return None
        if st.now < self._next_try:
            return None
        if self._tries >= self.mode_tries:
            self._fail(f"{which} mode not entered after {self._tries} tries", st.now, log)
            return None
        self._tries += 1
        self._awaiting_confirm = False
        self._outstanding = which
        return self._mode_command(which)

    def _verify_mode(self, st: Status, log: list) -> None:
        """After an early hand-over: the heartbeat must show the mode within confirm_s, else re-send.

        Once confirmed (or for modes confirmed before), a later change of mode — a pilot or a
        failsafe taking over — is reported once and respected (no automatic re-entry).
        """
        if self._verify is not None:
            which, target, deadline, tries = self._verify
            if st.custom_mode == target:
                self._verify = None
                self._held_mode = target
                log.append(("mode_confirmed", {"mode": which}))
            elif st.now > deadline:
                self._verify = None
                log.append(("mode_not_confirmed", {"mode": which, "custom_mode": st.custom_mode}))
                self._enter(which, st.now, log)
                self._tries = tries
        elif self._held_mode is not None and st.custom_mode != self._held_mode and not self._mode_lost:
            self._mode_lost = True
            log.append(("mode_lost", {"custom_mode": st.custom_mode, "armed": st.armed}))

    def update(self, st: Status) -> Step:
        """Advance the machine with the latest status; returns what to do now."""
        log: list = []
        now = st.now
        if self.phase in ("active", "climb", "airborne_wait"):
            self._verify_mode(st, log)
        if self._t0 is None:
            self._t0 = now
        if self._stop_requested and self.phase not in ("stop_zero", "hold", "done", "failed"):
            if self.phase in ("start", "prestream", "guided") and not st.armed:
                self._enter("done", now, log)  # never took control: nothing to leave
            else:
                self._enter("stop_zero", now, log)
        cmd = None
        p = self.phase
        if p == "start":
            self._enter("prestream" if self.dialect == "px4" else "guided", now, log)
        elif p == "prestream":
            if now - self._t_phase >= self.prestream_s:
                self._enter("arm", now, log)
                self._arm_start = now
        elif p == "guided":
            cmd = self._mode_phase("guided", st, log, lambda: self._begin_arm(now, log))
        elif p == "arm":
            cmd = self._arm_step(st, log)
        elif p == "offboard":
            cmd = self._mode_phase("offboard", st, log, lambda: self._after_offboard(st, log), early=True)
        elif p == "landed_check":
            self._landed_check(st, log)
        elif p == "takeoff":
            if self._awaiting_confirm:
                self._enter("airborne_wait", now, log)
            elif self._outstanding is None and now >= self._next_try:
                if self._tries >= self.mode_tries:
                    self._fail(f"takeoff refused {self._tries} times", now, log)
                else:
                    self._tries += 1
                    self._outstanding = "takeoff"
                    cmd = Command("takeoff", CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, self.takeoff_alt_m))
        elif p in ("airborne_wait", "climb"):
            if self._airborne(st):
                self._enter("active", now, log)
            elif now - self._t_phase > self.airborne_timeout_s:
                self._fail(f"not airborne {self.airborne_timeout_s:g} s after takeoff", now, log)
            elif not st.armed and now - self._t_phase > self.confirm_s:
                self._fail("vehicle disarmed during takeoff", now, log)
        elif p == "stop_zero":
            # one stream period of zero velocity is sent by the runner, then leave to hold
            if now - self._t_phase >= 0.1:
                self._enter("hold", now, log)
        elif p == "hold":
            cmd = self._mode_phase("hold", st, log, lambda: self._enter("done", now, log))
            if self.phase == "failed":
                self.reason = "hold mode not confirmed"
        return Step(cmd, self._stream_for(self.phase), log)

    def _begin_arm(self, now: float, log: list) -> None:
        self._enter("arm", now, log)
        self._arm_start = now

    def _arm_step(self, st: Status, log: list) -> Command | None:
        if st.armed and (self._awaiting_confirm or self._tries == 0):
            if self.dialect == "px4":
                self._enter("offboard", st.now, log)
            else:
                self._enter("landed_check", st.now, log)
            return None
        if self._outstanding is not None:
            return None
        if self._awaiting_confirm and st.now < self._confirm_deadline:
            return None
        if st.now - (self._arm_start or st.now) > self.arm_timeout_s:
            self._fail(f"arming refused for {self.arm_timeout_s:g} s ({self.arm_refusals} refusals)", st.now, log)
            return None
        if st.now < self._next_try:
            return None
        self._tries += 1
        self._awaiting_confirm = False
        self._outstanding = "arm"
        return Command("arm", CMD_ARM, (1, 0, 0, 0, 0, 0, 0))

    def _after_offboard(self, st: Status, log: list) -> None:
        if st.landed_state == LANDED_ON_GROUND:
            self._enter("climb", st.now, log)
        else:
            self._enter("active", st.now, log)

    def _landed_check(self, st: Status, log: list) -> None:
        if st.landed_state is None and st.now - self._t_phase < self.landed_wait_s:
            return
        if st.landed_state in (None, LANDED_IN_AIR):
            self._enter("active", st.now, log)
        else:
            self._enter("takeoff", st.now, log)

    def _airborne(self, st: Status) -> bool:
        alt_ok = st.altitude_m is not None and st.altitude_m >= 0.9 * self.takeoff_alt_m
        in_air = st.landed_state in (None, LANDED_IN_AIR)
        return alt_ok and in_air
