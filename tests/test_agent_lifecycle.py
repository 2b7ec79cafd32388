"""The offboard lifecycle state machines (agents/lifecycle.py, px4.py, ardupilot.py), no sockets.

Three drivers: ``Sim`` answers by hand (every rule in isolation); ``FakeAutopilot`` is a
scripted autopilot in simulated time with the behaviour measured on real ArduCopter 4.7 and
PX4 1.16 SITL (HEARTBEAT at 1 Hz, BOOT then STANDBY, a mode set in BOOT lost when it ends,
arming refused with STATUSTEXT reasons until the estimator is ready, auto-disarm 10 s after
arming on the ground, NAV_TAKEOFF refused unless GUIDED + armed + ready, OFFBOARD refused
without a setpoint stream); ``Recorded`` replays what a real ArduCopter 4.7 sent from boot to
landing (tests/data/arducopter-boot-to-land.tlog) and answers each command as the recording
did.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from loadshare.agents.lifecycle import Status, make_lifecycle
from loadshare.bridge.autopilots import CopterMode, Px4Mode, px4_custom_mode
from loadshare.bridge.mav import mavlink, mavutil

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
TEMP_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
FAILED = mavlink.MAV_RESULT_FAILED
STANDBY, BOOT, ACTIVE = mavlink.MAV_STATE_STANDBY, mavlink.MAV_STATE_BOOT, mavlink.MAV_STATE_ACTIVE
ON_GROUND, IN_AIR = mavlink.MAV_LANDED_STATE_ON_GROUND, mavlink.MAV_LANDED_STATE_IN_AIR
TAKEOFF_STATE, LANDING = mavlink.MAV_LANDED_STATE_TAKEOFF, mavlink.MAV_LANDED_STATE_LANDING
CRITICAL, INFO = mavlink.MAV_SEVERITY_CRITICAL, mavlink.MAV_SEVERITY_INFO
PX4_OFFBOARD, PX4_HOLD, PX4_LAND = Px4Mode.OFFBOARD, Px4Mode.HOLD, Px4Mode.LAND
GUIDED, STABILIZE, LOITER, LAND = CopterMode.GUIDED, CopterMode.STABILIZE, CopterMode.LOITER, CopterMode.LAND
TLOG = Path(__file__).parent / "data" / "arducopter-boot-to-land.tlog"


def lifecycle(dialect: str, **options):
    options.setdefault("takeoff_alt_m", 5.0)
    options.setdefault("arm_timeout_s", 120.0)
    return make_lifecycle(dialect, **options)


# --------------------------------------------------------------------------- answered by hand


class Sim:
    """Drives a lifecycle with a hand-scripted vehicle; records commands, streams and events."""

    def __init__(self, lc, *, custom_mode=0, armed=False, landed=2, alt=0.0, system_status=STANDBY):
        self.lc = lc
        self.t = 0.0
        self.st = dict(armed=armed, custom_mode=custom_mode, landed_state=landed, altitude_m=alt,
                       system_status=system_status)
        self.texts: list[tuple[int, str]] = []
        self.sent = []  # (t, name, params)
        self.streams = []  # (t, phase, stream)
        self.log = []  # (t, event, fields)

    def step(self, dt=0.05):
        self.t += dt
        texts, self.texts = self.texts, []
        out = self.lc.update(Status(now=self.t, texts=texts, **self.st))
        self.streams.append((self.t, self.lc.phase, out.stream))
        self.log += [(self.t, ev, f) for ev, f in out.log]
        if out.command is not None:
            self.sent.append((self.t, out.command.name, out.command.params))
        return out.command

    def answer(self, cmd, result, **state):
        self.st.update(state)
        self.log += [(self.t, ev, f) for ev, f in self.lc.command_result(cmd.name, result, self.t)]

    def run_until(self, pred, limit=4000, respond=None):
        for _ in range(limit):
            cmd = self.step()
            if cmd is not None and respond is not None:
                respond(cmd)
            if pred():
                return
        raise AssertionError(f"stuck in {self.lc.phase}")

    def events(self, name):
        return [f for _, ev, f in self.log if ev == name]


def test_px4_prestream_arm_offboard_then_hold():
    lc = lifecycle("px4", prestream_s=1.0)
    sim = Sim(lc, custom_mode=PX4_HOLD)

    def respond(cmd):
        if cmd.name == "arm":
            sim.answer(cmd, ACCEPTED, armed=True)
        elif cmd.name == "offboard":
            assert cmd.params == (129, 6, 0)
            sim.answer(cmd, ACCEPTED, custom_mode=PX4_OFFBOARD)
        elif cmd.name == "hold":
            assert cmd.params == (129, 4, 3)
            sim.answer(cmd, ACCEPTED, custom_mode=PX4_HOLD)

    sim.run_until(lambda: lc.active, respond=respond)
    names = [s[1] for s in sim.sent]
    assert names == ["arm", "offboard"]
    t_arm = sim.sent[0][0]
    assert t_arm >= 1.0  # zero setpoints streamed for prestream_s first
    assert all(stream == "zero" for t, phase, stream in sim.streams if t < sim.sent[1][0])
    assert sim.streams[-1][2] == "control"
    lc.request_stop("end_of_scenario")
    sim.run_until(lambda: lc.finished, respond=respond)
    assert lc.phase == "done"
    assert [s[1] for s in sim.sent] == ["arm", "offboard", "hold"]
    assert lc.history == ["prestream", "arm", "offboard", "active", "stop_zero", "hold", "done"]
    assert any(stream == "zero" for _, phase, stream in sim.streams if phase == "stop_zero")
    assert sim.events("stopping") == [{"reason": "end_of_scenario", "end_state": "hold"}]


def test_px4_arm_refused_is_retried_with_growing_back_off():
    lc = lifecycle("px4", prestream_s=0.0, backoff_s=(0.5, 2.0))
    sim = Sim(lc)
    refusals = [3]

    def respond(cmd):
        if cmd.name == "arm":
            if refusals[0] > 0:
                refusals[0] -= 1
                sim.answer(cmd, TEMP_REJECTED)
            else:
                sim.answer(cmd, ACCEPTED, armed=True)

    sim.run_until(lambda: lc.phase == "offboard", respond=respond)
    arm_times = [t for t, name, _ in sim.sent if name == "arm"]
    assert len(arm_times) == 4 and lc.arm_refusals == 3
    gaps = [b - a for a, b in zip(arm_times, arm_times[1:], strict=False)]
    assert gaps[0] == pytest.approx(0.5, abs=0.06) and gaps[1] == pytest.approx(1.0, abs=0.06)
    assert gaps[2] == pytest.approx(2.0, abs=0.06)  # capped
    assert [e["result"] for e in sim.events("arm_refused")] == ["TEMPORARILY_REJECTED"] * 3


def test_px4_offboard_refused_until_the_mode_timeout_fails_with_reason():
    lc = lifecycle("px4", prestream_s=0.0, mode_timeout_s=3.0, backoff_s=(0.1, 0.4))
    sim = Sim(lc)

    def respond(cmd):
        if cmd.name == "arm":
            sim.answer(cmd, ACCEPTED, armed=True)
        else:
            sim.answer(cmd, TEMP_REJECTED)

    sim.run_until(lambda: lc.finished, respond=respond)
    assert lc.phase == "failed" and "offboard mode not entered within 3 s" in lc.reason
    assert "TEMPORARILY_REJECTED" in lc.reason
    t_first = next(t for t, name, _ in sim.sent if name == "offboard")
    assert sim.t - t_first == pytest.approx(3.0, abs=0.1)
    assert [s[1] for s in sim.sent].count("offboard") >= 6  # asked again and again, not 5 tries


def test_offboard_counts_only_when_the_heartbeat_shows_it_and_is_asked_again():
    # changed rule: control no longer starts on the ACK (as MAVSDK does) but on the HEARTBEAT
    lc = lifecycle("px4", prestream_s=0.0, confirm_s=1.0)
    sim = Sim(lc, custom_mode=PX4_HOLD)
    shown = [False]

    def respond(cmd):
        if cmd.name == "arm":
            sim.answer(cmd, ACCEPTED, armed=True)
        elif cmd.name == "offboard":
            sim.answer(cmd, ACCEPTED, custom_mode=PX4_OFFBOARD if shown[0] else PX4_HOLD)
            shown[0] = True  # the second request sticks

    sim.run_until(lambda: lc.active, respond=respond)
    offboards = [t for t, name, _ in sim.sent if name == "offboard"]
    assert len(offboards) == 2 and offboards[1] - offboards[0] >= 1.0  # the heartbeat showed HOLD for confirm_s
    # no control while only the ACK said OFFBOARD: the zero stream kept OFFBOARD possible
    assert all(stream == "zero" for t, _, stream in sim.streams if offboards[0] <= t < offboards[1])
    assert sim.events("mode_not_confirmed")[0]["now"] == "AUTO.LOITER"
    assert lc.history == ["prestream", "arm", "offboard", "active"]


def test_mode_taken_over_in_control_yields_and_stops_commanding():
    lc = lifecycle("px4", prestream_s=0.0)
    sim = Sim(lc)

    def respond(cmd):
        sim.answer(cmd, ACCEPTED, armed=True, custom_mode=PX4_OFFBOARD if cmd.name == "offboard" else 0)

    sim.run_until(lambda: lc.active, respond=respond)
    sim.step()
    sim.st.update(custom_mode=PX4_HOLD)  # e.g. the pilot switched to HOLD
    for _ in range(100):
        assert sim.step() is None
    assert [f["mode"] for f in sim.events("mode_lost")] == ["AUTO.LOITER"]
    assert lc.phase == "yielded" and lc.finished and not lc.active
    assert "AUTO.LOITER" in lc.reason and "pilot or failsafe" in lc.reason
    assert all(stream == "none" for _, phase, stream in sim.streams if phase == "yielded")
    lc.request_stop()  # the end of the scenario does not take the vehicle back
    for _ in range(10):
        assert sim.step() is None
    assert [s[1] for s in sim.sent] == ["arm", "offboard"] and lc.phase == "yielded"


def test_ardupilot_landed_guided_arm_retry_takeoff_airborne():
    lc = lifecycle("ardupilot", takeoff_alt_m=4.0, backoff_s=(0.2, 1.0))
    sim = Sim(lc, custom_mode=0, landed=1)
    fails = [2]

    def respond(cmd):
        if cmd.name == "guided":
            assert cmd.params == (1, GUIDED, 0)
            sim.answer(cmd, ACCEPTED, custom_mode=GUIDED)
        elif cmd.name == "arm":
            if fails[0]:
                fails[0] -= 1
                sim.answer(cmd, FAILED)
            else:
                sim.answer(cmd, ACCEPTED, armed=True)
        elif cmd.name == "takeoff":
            assert cmd.params[6] == 4.0
            sim.answer(cmd, ACCEPTED, landed_state=3)
        elif cmd.name == "hold":
            assert cmd.params == (129, LOITER, 0)
            sim.answer(cmd, ACCEPTED, custom_mode=LOITER)

    sim.run_until(lambda: lc.phase == "airborne_wait", respond=respond)
    assert [s[1] for s in sim.sent] == ["guided", "arm", "arm", "arm", "takeoff"]
    # climbing: no velocity setpoint until in air and 90 % of the altitude reached
    for alt, landed in ((1.0, 3), (3.0, 2), (3.5, 2)):
        sim.st.update(altitude_m=alt, landed_state=landed)
        sim.step()
        assert lc.phase == "airborne_wait"
    sim.st.update(altitude_m=3.7)
    sim.step()
    assert lc.active
    assert all(stream == "none" for _, phase, stream in sim.streams if phase != "active")
    lc.request_stop()
    sim.run_until(lambda: lc.finished, respond=respond)
    assert lc.phase == "done" and sim.sent[-1][1] == "hold"


def test_ardupilot_in_air_skips_takeoff_and_no_state_means_in_air_after_wait():
    lc = lifecycle("ardupilot", landed_wait_s=0.5)
    sim = Sim(lc, custom_mode=GUIDED, landed=None)
    sim.run_until(lambda: lc.phase == "arm")
    assert sim.sent == []  # already GUIDED: nothing to send

    def respond(cmd):
        sim.answer(cmd, ACCEPTED, armed=True)

    sim.run_until(lambda: lc.active, respond=respond)
    assert "takeoff" not in lc.history and [s[1] for s in sim.sent] == ["arm"]


def test_px4_landed_climbs_before_control():
    lc = lifecycle("px4", prestream_s=0.0, takeoff_alt_m=2.0)
    sim = Sim(lc, landed=1)

    def respond(cmd):
        if cmd.name == "arm":
            sim.answer(cmd, ACCEPTED, armed=True)
        else:
            sim.answer(cmd, ACCEPTED, custom_mode=PX4_OFFBOARD)

    sim.run_until(lambda: lc.phase == "climb", respond=respond)
    assert sim.step() is None and lc.phase == "climb"
    assert sim.streams[-1][2] == "climb"
    sim.st.update(altitude_m=1.9, landed_state=2)
    sim.step()
    assert lc.active


def test_arming_gives_up_after_the_timeout_not_before():
    lc = lifecycle("ardupilot", arm_timeout_s=3.0, backoff_s=(0.5, 0.5))
    sim = Sim(lc, custom_mode=GUIDED)

    def respond(cmd):
        sim.texts.append((CRITICAL, "Arm: Need Position Estimate"))
        sim.answer(cmd, FAILED)

    sim.run_until(lambda: lc.finished, respond=respond)
    t_first = sim.sent[0][0]
    assert lc.phase == "failed" and "arming refused for 3 s" in lc.reason
    assert "Need Position Estimate" in lc.reason
    assert sim.t - t_first == pytest.approx(3.0, abs=0.1) and lc.arm_refusals >= 5


def test_stop_before_arming_needs_no_hold():
    lc = lifecycle("px4", prestream_s=5.0)
    sim = Sim(lc)
    sim.step()
    lc.request_stop()
    sim.step()
    assert lc.phase == "done" and sim.sent == []


def test_unknown_dialect_and_end_state_are_refused():
    with pytest.raises(ValueError, match="unknown dialect 'inav'"):
        lifecycle("inav")
    with pytest.raises(ValueError, match="end_state 'crash'"):
        lifecycle("px4", end_state="crash")


def test_no_mode_request_before_standby_and_progress_while_booting():
    lc = lifecycle("ardupilot", report_s=2.0)
    sim = Sim(lc, custom_mode=STABILIZE, system_status=BOOT)
    for _ in range(100):  # 5 s of BOOT
        assert sim.step() is None
    assert lc.history == ["standby"]
    assert [f["system_status"] for f in sim.events("waiting_standby")] == ["BOOT", "BOOT"]
    sim.st.update(system_status=STANDBY)
    sim.run_until(lambda: sim.sent)
    assert sim.sent[0][1] == "guided"


def test_px4_tries_arming_before_standby_but_asks_for_offboard_only_after():
    # a PX4 reporting UNINIT (initialising): arming is refused with reasons, no mode is asked for
    lc = lifecycle("px4", prestream_s=0.5, backoff_s=(0.5, 0.5))
    sim = Sim(lc, custom_mode=PX4_HOLD, system_status=mavlink.MAV_STATE_UNINIT)

    def respond(cmd):
        assert cmd.name == "arm"
        if sim.t < 3.0:
            sim.texts.append((CRITICAL, "Arming denied: Resolve system health failures first"))
            sim.answer(cmd, TEMP_REJECTED)
        else:
            sim.answer(cmd, ACCEPTED, armed=True, system_status=ACTIVE)

    sim.run_until(lambda: lc.phase == "offboard", respond=respond)
    assert sim.events("arm_refused")[0]["reasons"] == ["Arming denied: Resolve system health failures first"]
    assert "standby" not in lc.history and [s[1] for s in sim.sent].count("arm") >= 5


def test_arm_refusal_is_logged_with_the_autopilot_reasons_since_the_command():
    lc = lifecycle("ardupilot", backoff_s=(0.5, 0.5), reason_wait_s=0.2)
    sim = Sim(lc, custom_mode=GUIDED)
    sim.texts.append((CRITICAL, "Arm: old text from before"))
    cmd = None
    while cmd is None:
        cmd = sim.step()
    assert cmd.name == "arm"
    sim.texts += [(CRITICAL, "Arm: AHRS: waiting for home"), (INFO, "EKF3 IMU0 initialised")]
    sim.step()
    sim.answer(cmd, FAILED)
    sim.step()
    assert sim.events("arm_refused") == []  # the reasons may still be on their way (PX4 sends them after the ACK)
    sim.texts += [(CRITICAL, "Arm: Accels inconsistent"), (CRITICAL, "Arm: AHRS: waiting for home")]
    for _ in range(4):
        sim.step()
    assert sim.events("arm_refused") == [{"result": "FAILED", "tries": 1, "retry_in_s": 0.5,
                                          "reasons": ["Arm: AHRS: waiting for home", "Arm: Accels inconsistent"]}]


# --------------------------------------------------------------------------- scripted autopilots


class Vehicle:
    """What both test vehicles share: the Status they show and the ACKs due now."""

    t: float
    hb: dict
    landed_state: int | None
    alt: float | None
    texts: list[tuple[int, str]]
    acks: list[tuple[float, str, int]]
    """(due time [s], command name, MAV_RESULT)."""

    def status(self) -> Status:
        texts, self.texts = self.texts, []
        return Status(now=self.t, landed_state=self.landed_state, altitude_m=self.alt, texts=texts, **self.hb)

    def due_acks(self):
        due = [(name, res) for t, name, res in self.acks if t <= self.t]
        self.acks = [a for a in self.acks if a[0] > self.t]
        return due


class FakeAutopilot(Vehicle):
    """An autopilot in simulated time that does what the real SITL did (README, measured).

    HEARTBEAT-derived fields (armed, mode, system_status) reach the lifecycle only at 1 Hz, like
    the real heartbeats; ACKs come ``ack_delay_s`` after the command.

    Parameters
    ----------
    dialect : 'px4' | 'ardupilot'
    boot_s : float
        BOOT until then; ArduPilot drops a mode set during BOOT when it ends.
    report_boot : bool
        Report BOOT in system_status (False: STANDBY from the start, BOOT hidden).
    ready_s : float
        Estimator ready: arming refused before (ArduPilot: in GUIDED; PX4 health checks).
    stabilize_ready_s : float | None
        ArduPilot: arming in STABILIZE is accepted from then on (22 s vs 40 s measured).
    takeoff_ok_s : float
        ArduPilot: NAV_TAKEOFF refused ("EKF not using GPS yet") before then.
    liftoff_s : float
        PX4: spool-up after arming before a climb setpoint lifts the vehicle [s].
    """

    def __init__(self, dialect, *, boot_s=1.3, report_boot=True, ready_s=3.0, stabilize_ready_s=None,
                 takeoff_ok_s=0.0, liftoff_s=1.0, disarm_delay_s=10.0, climb_mps=1.5, landed=True):
        self.dialect = dialect
        self.px4 = dialect == "px4"
        self.boot_s, self.report_boot = boot_s, report_boot
        self.ready_s = ready_s
        self.stabilize_ready_s = ready_s if stabilize_ready_s is None else stabilize_ready_s
        self.takeoff_ok_s, self.liftoff_s = takeoff_ok_s, liftoff_s
        self.disarm_delay_s, self.climb_mps = disarm_delay_s, climb_mps
        self.t = 0.0
        self.mode = PX4_HOLD if self.px4 else STABILIZE
        self.armed = False
        self.armed_at = -math.inf
        self.alt = 0.0 if landed else 10.0
        self.landed_state = ON_GROUND if landed else IN_AIR
        self.target_alt: float | None = None  # ArduPilot takeoff in progress
        self.touchdown_at: float | None = None
        self.stream = "none"
        self.last_setpoint = -math.inf
        self.set_in_boot = False
        self.texts: list[tuple[int, str]] = []
        self.acks: list[tuple[float, str, int]] = []
        self.hb = self._snapshot()
        self.next_hb = 1.0
        self.record: list[tuple] = []  # ("cmd", t, name, params, hb) / ("hb", t, armed, mode, status)
        self.errors: list[str] = []

    # ---- what the lifecycle sees

    def _system_status(self) -> int:
        if self.t < self.boot_s and self.report_boot:
            return BOOT
        return ACTIVE if self.armed else STANDBY

    def _snapshot(self) -> dict:
        return dict(armed=self.armed, custom_mode=self.mode, system_status=self._system_status())

    def text(self, text: str, severity: int = CRITICAL) -> None:
        self.texts.append((severity, text))

    # ---- time

    def advance(self, dt: float) -> None:
        before = self.t
        self.t += dt
        if before < self.boot_s <= self.t and self.set_in_boot and not self.px4:
            self.mode = STABILIZE  # measured: GUIDED set during BOOT falls back when BOOT ends
        on_ground = self.landed_state == ON_GROUND
        if self.armed and on_ground and self.target_alt is None and self.t - self.armed_at >= self.disarm_delay_s:
            self._disarm("Disarming motors")  # DISARM_DELAY / COM_DISARM_PRFLT
        self._move(dt)
        if self.px4 and self.mode == PX4_OFFBOARD and self.t - self.last_setpoint > 1.0:
            self.mode = PX4_HOLD  # COM_OF_LOSS_T failsafe
            self.text("Failsafe: offboard lost", CRITICAL)
        if self.t >= self.next_hb:
            self.next_hb += 1.0
            self.hb = self._snapshot()
            self.record.append(("hb", self.t, self.armed, self.mode, self.hb["system_status"]))

    def _disarm(self, text: str) -> None:
        self.armed = False
        self.target_alt = None
        self.text(text, INFO)

    def _move(self, dt: float) -> None:
        landing = self.mode == (PX4_LAND if self.px4 else LAND)
        if landing and self.armed and self.alt > 0:
            self.alt = max(0.0, self.alt - 1.0 * dt)
            self.landed_state = LANDING if self.alt > 0 else ON_GROUND
            if self.alt == 0:
                self.touchdown_at = self.t
        elif self.target_alt is not None:
            self.alt = min(self.target_alt, self.alt + self.climb_mps * dt)
            self.landed_state = IN_AIR if self.alt >= 0.95 * self.target_alt else TAKEOFF_STATE
        elif (self.px4 and self.armed and self.mode == PX4_OFFBOARD and self.stream == "climb"
              and self.t - self.armed_at >= self.liftoff_s):
            self.alt += self.climb_mps * dt
            self.landed_state = IN_AIR if self.alt > 0.5 else ON_GROUND
        if self.touchdown_at is not None and self.armed and self.t - self.touchdown_at >= 2.0:
            self._disarm("Disarming motors")

    # ---- what the lifecycle sends

    def receive(self, step) -> None:
        if step.command is not None:
            c = step.command
            self.record.append(("cmd", self.t, c.name, c.params, dict(self.hb)))
            result = self._command(c.command, c.params)
            self.acks.append((self.t + 0.05, c.name, result))
        self.stream = step.stream
        if step.stream != "none":
            self.last_setpoint = self.t
            if not self.px4 and self.target_alt is not None and self.landed_state != IN_AIR:
                self.target_alt = None  # measured: a velocity on the ground cancels the takeoff
                self.errors.append(f"{self.t:.2f}: setpoint before airborne cancelled the takeoff")

    def _command(self, command: int, p) -> int:
        if command == mavlink.MAV_CMD_DO_SET_MODE:
            return self._set_mode(px4_custom_mode(int(p[1]), int(p[2])) if self.px4 else int(p[1]))
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            return self._arm()
        if command == mavlink.MAV_CMD_NAV_TAKEOFF and not self.px4:
            return self._takeoff(p[6])
        return mavlink.MAV_RESULT_UNSUPPORTED

    def _set_mode(self, mode: int) -> int:
        if self.px4 and mode == PX4_OFFBOARD and self.t - self.last_setpoint > 0.5:
            return TEMP_REJECTED  # OFFBOARD needs a live setpoint stream first
        self.mode = mode
        self.set_in_boot = self.t < self.boot_s
        return ACCEPTED

    def _arm(self) -> int:
        if self.px4:
            if self.t < self.ready_s:
                self.text("Arming denied: Resolve system health failures first")
                return TEMP_REJECTED
        else:
            ready = self.ready_s if self.mode == GUIDED else self.stabilize_ready_s
            if self.t < self.boot_s:
                self.text("Arm: System not initialised")
                return FAILED
            if self.t < ready:
                self.text("Arm: AHRS: waiting for home")
                self.text("Arm: Need Position Estimate")
                return FAILED
        if not self.armed:
            self.armed, self.armed_at = True, self.t
            self.text("Arming motors", INFO)
        return ACCEPTED

    def _takeoff(self, alt: float) -> int:
        if not (self.armed and self.mode == GUIDED) or self.t < self.takeoff_ok_s:
            self.text("Takeoff: EKF not using GPS yet")
            return FAILED
        self.target_alt = alt
        self.landed_state = TAKEOFF_STATE
        return ACCEPTED

    # ---- reading the record

    def commands(self, name=None):
        return [r for r in self.record if r[0] == "cmd" and (name is None or r[2] == name)]


def fly(lc, ap, *, until: float, dt: float = 0.05, stop_at: float | None = None, at=None):
    """Run the runner's loop (acks → update → command/stream) on ``ap`` until ``until`` or finished.

    Returns the events as (t, event, fields) and the streams as (t, phase, stream).
    """
    log, streams = [], []
    while ap.t < until and not lc.finished:
        ap.advance(dt)
        if at is not None:
            at(ap)
        for name, result in ap.due_acks():
            log += [(ap.t, ev, f) for ev, f in lc.command_result(name, result, ap.t)]
        if stop_at is not None and ap.t >= stop_at:
            lc.request_stop("end_of_scenario")
        step = lc.update(ap.status())
        log += [(ap.t, ev, f) for ev, f in step.log]
        streams.append((ap.t, lc.phase, step.stream))
        ap.receive(step)
    return log, streams


def events(log, name):
    return [(t, f) for t, ev, f in log if ev == name]


def phase_time(log, phase):
    return next(t for t, ev, f in log if ev == "phase" and f["phase"] == phase)


def test_ardupilot_mode_lost_at_end_of_boot_is_requested_again():
    # an autopilot that does not report BOOT: GUIDED is asked for (and shown) during the real
    # BOOT, then falls back to STABILIZE when BOOT ends — as agent0-failed-takeoff.log recorded
    ap = FakeAutopilot("ardupilot", boot_s=1.3, report_boot=False, ready_s=8.0, stabilize_ready_s=4.0)
    lc = lifecycle("ardupilot", takeoff_alt_m=5.0)
    log, _ = fly(lc, ap, until=60.0)
    assert lc.active, lc.reason
    guided = ap.commands("guided")
    assert len(guided) == 2 and guided[0][1] < ap.boot_s < guided[1][1]
    assert [f["now"] for _, f in events(log, "mode_fell_back")] == ["STABILIZE"]
    # never armed in STABILIZE (where NAV_TAKEOFF fails): every arm went to a vehicle showing GUIDED
    assert ap.commands("arm") and all(c[4]["custom_mode"] == GUIDED for c in ap.commands("arm"))
    assert not ap.errors


def test_ardupilot_boot_to_formation_like_the_real_arducopter():
    # measured timeline: STANDBY at ~1.3 s, arming refused until ~40 s (EKF using GPS), takeoff 5 m
    ap = FakeAutopilot("ardupilot", boot_s=1.3, ready_s=40.0, stabilize_ready_s=22.0)
    lc = lifecycle("ardupilot", takeoff_alt_m=5.0)
    log, streams = fly(lc, ap, until=90.0)
    assert lc.active, lc.reason
    assert ap.commands()[0][1] >= ap.boot_s and ap.commands()[0][2] == "guided"
    refusals = events(log, "arm_refused")
    assert len(refusals) >= 15  # 40 s of refusals with back-off ≤ 2 s, no give-up
    assert all(f["reasons"] == ["Arm: AHRS: waiting for home", "Arm: Need Position Estimate"]
               for _, f in refusals[1:])
    arms = [c[1] for c in ap.commands("arm")]
    assert max(b - a for a, b in zip(arms, arms[1:], strict=False)) <= 2.0 + 0.05 + 0.1  # back-off + ACK + ticks
    assert 40.0 <= arms[-1] <= 42.1
    takeoff = ap.commands("takeoff")
    assert len(takeoff) == 1 and takeoff[0][4]["armed"]  # sent once the HEARTBEAT showed armed
    assert takeoff[0][1] - arms[-1] < ap.disarm_delay_s  # well before the auto-disarm
    t_active = phase_time(log, "active")
    assert all(s == "none" for t, _, s in streams if t < t_active)  # no velocity before airborne
    assert ap.alt >= 4.5 and not ap.errors and not events(log, "disarmed")


def test_ardupilot_arming_refused_n_times_then_accepted():
    ap = FakeAutopilot("ardupilot", boot_s=0.5, ready_s=10.0)
    lc = lifecycle("ardupilot", arm_timeout_s=60.0)
    log, _ = fly(lc, ap, until=30.0)
    refusals = events(log, "arm_refused")
    assert lc.active and lc.arm_refusals == len(refusals) == len(ap.commands("arm")) - 1 >= 4
    assert "Arm: AHRS: waiting for home" in refusals[0][1]["reasons"]
    assert [f["retry_in_s"] for _, f in refusals[:4]] == [0.5, 1.0, 2.0, 2.0]


def test_ardupilot_auto_disarm_then_rearm_then_takeoff():
    # takeoff refused for 12 s after arming: the copter disarms itself after 10 s (DISARM_DELAY)
    ap = FakeAutopilot("ardupilot", boot_s=0.5, ready_s=2.0, takeoff_ok_s=16.0)
    lc = lifecycle("ardupilot", takeoff_timeout_s=60.0)
    log, _ = fly(lc, ap, until=60.0)
    assert lc.active, lc.reason
    disarmed = events(log, "disarmed")
    assert [f["phase"] for _, f in disarmed] == ["takeoff"]
    arms = ap.commands("arm")
    assert len(arms) == 2 and arms[1][1] >= disarmed[0][0]  # armed again once the HEARTBEAT showed it
    # no NAV_TAKEOFF to a vehicle whose HEARTBEAT showed it disarmed
    assert all(c[4]["armed"] for c in ap.commands("takeoff"))
    assert ap.commands("takeoff")[-1][1] >= 16.0 and lc.counters["rearms"] == 1
    assert lc.history == ["standby", "guided", "arm", "landed_check", "takeoff", "arm", "landed_check", "takeoff",
                          "airborne_wait", "active"]


def test_ardupilot_takeoff_refused_then_accepted_with_reasons():
    ap = FakeAutopilot("ardupilot", boot_s=0.5, ready_s=2.0, takeoff_ok_s=12.0, disarm_delay_s=1e9)
    lc = lifecycle("ardupilot")
    log, _ = fly(lc, ap, until=40.0)
    refused = events(log, "takeoff_refused")
    assert lc.active and len(refused) >= 5  # more than the old limit of 5 tries
    assert all(f["reasons"] == ["Takeoff: EKF not using GPS yet"] for _, f in refused)
    assert len(ap.commands("takeoff")) == len(refused) + 1


def test_takeoff_refused_gives_up_after_its_timeout():
    ap = FakeAutopilot("ardupilot", boot_s=0.5, ready_s=1.0, takeoff_ok_s=1e9, disarm_delay_s=1e9)
    lc = lifecycle("ardupilot", takeoff_timeout_s=8.0)
    fly(lc, ap, until=40.0)
    assert lc.phase == "failed" and "takeoff refused for 8 s" in lc.reason and "EKF not using GPS" in lc.reason


def test_stale_heartbeat_after_the_arm_ack_is_not_a_disarm():
    # the ACK comes before the next 1 Hz HEARTBEAT shows armed: that is no auto-disarm
    ap = FakeAutopilot("ardupilot", boot_s=0.5, ready_s=1.0)
    lc = lifecycle("ardupilot")
    log, _ = fly(lc, ap, until=20.0)
    assert lc.active and len(ap.commands("arm")) == 1 and not events(log, "disarmed")


def test_px4_sequence_like_the_real_px4_sih():
    # measured: arm TEMPORARILY_REJECTED until ~4.4 s, lift-off ~4.4 s after arming
    ap = FakeAutopilot("px4", boot_s=0.0, ready_s=4.4, liftoff_s=4.4, climb_mps=1.0)
    lc = lifecycle("px4", takeoff_alt_m=5.0)
    log, streams = fly(lc, ap, until=40.0)
    assert lc.active, lc.reason
    refused = events(log, "arm_refused")
    assert refused and all(f["reasons"] == ["Arming denied: Resolve system health failures first"]
                           for _, f in refused)
    offboard = ap.commands("offboard")
    assert len(offboard) == 1 and offboard[0][4]["armed"] and offboard[0][3] == (129, 6, 0)
    assert all(s == "zero" for t, _, s in streams if t <= offboard[0][1])  # stream before OFFBOARD
    assert lc.history == ["prestream", "arm", "offboard", "climb", "active"]
    assert phase_time(log, "active") < 4.4 + 4.4 + 5.0 / 0.9 + 3.0


def test_px4_disarmed_before_liftoff_rearms_and_climbs():
    # spool-up longer than COM_DISARM_PRFLT: PX4 disarms on the ground, the agent arms again
    ap = FakeAutopilot("px4", boot_s=0.0, ready_s=1.0, liftoff_s=1e9)
    lc = lifecycle("px4", takeoff_alt_m=3.0)
    at_disarm = []

    def allow_liftoff(ap):
        if not ap.armed and ap.armed_at > 0 and not at_disarm:
            at_disarm.append(ap.t)
            ap.liftoff_s = 1.0

    log, _ = fly(lc, ap, until=40.0, at=allow_liftoff)
    assert lc.active, lc.reason
    assert [f["phase"] for _, f in events(log, "disarmed")] == ["climb"]
    assert len(ap.commands("arm")) == 2 and lc.history[-4:] == ["climb", "arm", "climb", "active"]


def test_failsafe_mode_change_during_climb_yields():
    ap = FakeAutopilot("px4", boot_s=0.0, ready_s=1.0, liftoff_s=0.5, climb_mps=0.5)
    lc = lifecycle("px4", takeoff_alt_m=10.0)

    def rc_failsafe(ap):
        if ap.alt > 2.0 and ap.mode == PX4_OFFBOARD:
            ap.mode = px4_custom_mode(mavutil.PX4_CUSTOM_MAIN_MODE_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_RTL)

    log, streams = fly(lc, ap, until=60.0, at=rc_failsafe)
    assert lc.phase == "yielded" and [f["mode"] for _, f in events(log, "mode_lost")] == ["AUTO.RTL"]
    assert streams[-1][2] == "none" and len(ap.commands()) == 2  # arm, offboard: nothing after


@pytest.mark.parametrize("dialect", ["px4", "ardupilot"])
def test_pilot_mode_change_while_active_yields(dialect):
    ap = FakeAutopilot(dialect, boot_s=0.5, ready_s=1.0)
    lc = lifecycle(dialect, takeoff_alt_m=3.0)
    fly(lc, ap, until=30.0)
    assert lc.active
    n_cmds = len(ap.commands())
    ap.mode = px4_custom_mode(mavutil.PX4_CUSTOM_MAIN_MODE_POSCTL) if dialect == "px4" else CopterMode.ALT_HOLD
    log, streams = fly(lc, ap, until=40.0, stop_at=35.0)
    assert lc.phase == "yielded" and events(log, "mode_lost")
    assert ("POSCTL" if dialect == "px4" else "ALT_HOLD") in lc.reason
    # the HEARTBEAT (1 Hz) tells of the change within a second; from then on nothing is sent
    assert all(s == "none" for _, phase, s in streams if phase == "yielded") and len(ap.commands()) == n_cmds
    assert phase_time(log, "yielded") - streams[0][0] <= 1.0 + 1e-6


def fly_to_the_end(dialect: str, end_state: str, until: float):
    """Boot, fly to 3 m, stop at 25 s towards ``end_state``; (autopilot, lifecycle, log, streams)."""
    ap = FakeAutopilot(dialect, boot_s=0.5, ready_s=1.0)
    lc = lifecycle(dialect, takeoff_alt_m=3.0, end_state=end_state)
    log, streams = fly(lc, ap, until=until, stop_at=25.0)
    assert lc.phase == "done", lc.reason
    return ap, lc, log, streams


@pytest.mark.parametrize("dialect, params", [("px4", (129, 4, 3)), ("ardupilot", (129, LOITER, 0))])
def test_end_state_hold(dialect, params):
    ap, lc, log, streams = fly_to_the_end(dialect, "hold", 60.0)
    hold = ap.commands("hold")
    assert len(hold) == 1 and hold[0][3] == params
    t_stop = phase_time(log, "stop_zero")
    assert [s for t, _, s in streams if t_stop <= t < hold[0][1]][:2] == ["zero", "zero"]  # zero velocity first
    assert phase_time(log, "done") >= hold[0][1] and ap.hb["custom_mode"] == ap.mode  # confirmed by HEARTBEAT
    assert ap.armed and ap.alt >= 2.7  # hovering


@pytest.mark.parametrize("dialect, params", [("px4", (129, 4, 6)), ("ardupilot", (129, LAND, 0))])
def test_end_state_land(dialect, params):
    ap, lc, log, _ = fly_to_the_end(dialect, "land", 80.0)
    assert [c[3] for c in ap.commands("land")] == [params]
    assert lc.history[-4:] == ["stop_zero", "land", "landing", "done"]
    (t_landed, landed), = events(log, "landed")
    assert ap.alt == 0 and landed["landed_state"] == ON_GROUND and t_landed >= 25.0 + 2.5  # ≥ 2.7 m at ~1 m/s


def test_end_state_land_gives_up_waiting_after_its_timeout():
    ap = FakeAutopilot("ardupilot", boot_s=0.5, ready_s=1.0)
    lc = lifecycle("ardupilot", takeoff_alt_m=30.0, end_state="land", land_timeout_s=5.0, airborne_timeout_s=60)
    log, _ = fly(lc, ap, until=120.0, stop_at=40.0)
    assert lc.phase == "done" and events(log, "land_timeout") and ap.mode == LAND and ap.alt > 0


# --------------------------------------------------------------------------- a real ArduCopter, replayed


class Recorded(Vehicle):
    """What a real ArduCopter 4.7 SITL sent from boot to landing, replayed in time order.

    Status fields change exactly when the recording's messages say so (HEARTBEAT, EXTENDED_SYS_STATE,
    LOCAL_POSITION_NED, STATUSTEXT). A command the lifecycle sends is answered by the recording's
    next COMMAND_ACK of the same command (the recorded client asked the same things), or, if the
    recording has no later one, with its last result for that command.
    """

    def __init__(self, path: Path):
        conn = mavutil.mavlink_connection(str(path))
        self.msgs = []
        while (m := conn.recv_match()) is not None:
            if m.get_type() != "BAD_DATA":
                self.msgs.append(m)
        self.t0 = self.msgs[0]._timestamp
        self.recorded_acks: dict[int, list[tuple[float, int]]] = {}
        for m in self.msgs:
            if m.get_type() == "COMMAND_ACK":
                self.recorded_acks.setdefault(m.command, []).append((m._timestamp - self.t0, m.result))
        self.i = 0
        self.t = 0.0
        self.hb = dict(armed=False, custom_mode=None, system_status=None)
        self.landed_state = None
        self.z0 = None
        self.alt = None
        self.texts = []
        self.acks = []
        self.sent = []  # (t, name, params, hb at send)

    def advance(self, dt):
        self.t += dt
        while self.i < len(self.msgs) and self.msgs[self.i]._timestamp - self.t0 <= self.t:
            self._apply(self.msgs[self.i])
            self.i += 1

    def _apply(self, m):
        kind = m.get_type()
        if kind == "HEARTBEAT":
            self.hb = dict(armed=bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED), custom_mode=m.custom_mode,
                           system_status=m.system_status)
        elif kind == "EXTENDED_SYS_STATE":
            self.landed_state = m.landed_state
        elif kind == "LOCAL_POSITION_NED":
            self.z0 = m.z if self.z0 is None else self.z0
            self.alt = -(m.z - self.z0)
        elif kind == "STATUSTEXT":
            self.texts.append((m.severity, m.text))

    def receive(self, step):
        c = step.command
        if c is None:
            return
        self.sent.append((self.t, c.name, c.params, dict(self.hb)))
        recorded = self.recorded_acks[c.command]
        later = [a for a in recorded if a[0] >= self.t]
        t_ack, result = later[0] if later else (self.t + 0.05, recorded[-1][1])
        self.acks.append((t_ack, c.name, result))


def test_replay_of_a_real_arducopter_boot_to_landing():
    rec = Recorded(TLOG)
    lc = lifecycle("ardupilot", takeoff_alt_m=5.0, end_state="land")
    rec.advance(0.0)
    log, streams = fly(lc, rec, until=75.0, stop_at=56.0)
    first_standby = next(m._timestamp - rec.t0 for m in rec.msgs
                         if m.get_type() == "HEARTBEAT" and m.system_status == STANDBY)
    assert lc.phase == "done", (lc.phase, lc.reason)
    assert lc.history == ["standby", "guided", "arm", "landed_check", "takeoff", "airborne_wait", "active",
                          "stop_zero", "land", "landing", "done"]
    names = [s[1] for s in rec.sent]
    assert names[0] == "guided" and rec.sent[0][0] >= first_standby  # no mode request in BOOT
    # arming only in GUIDED, refused ~38 s with the autopilot's own reasons, never given up
    arms = [s for s in rec.sent if s[1] == "arm"]
    assert all(s[3]["custom_mode"] == GUIDED for s in arms) and len(arms) >= 15
    reasons = {r for _, f in events(log, "arm_refused") for r in f["reasons"]}
    assert {"Arm: AHRS: waiting for home", "Arm: Need Position Estimate"} <= reasons
    assert 39.0 < phase_time(log, "landed_check") < 41.0  # the recorded HEARTBEAT showed armed at 39.98
    takeoff = [s for s in rec.sent if s[1] == "takeoff"]
    assert len(takeoff) == 1 and takeoff[0][3]["armed"] and takeoff[0][2][6] == 5.0
    # formation velocities only once in air at ≥ 4.5 m (recorded landed_state IN_AIR at 47.05)
    t_active = phase_time(log, "active")
    assert 47.0 <= t_active < 48.5
    assert all(s == "none" for t, _, s in streams if t < t_active)
    # end: LAND confirmed by the recorded HEARTBEAT (57.34), done at touchdown (landed_state 69.56)
    land = [s for s in rec.sent if s[1] == "land"]
    assert len(land) == 1 and land[0][2] == (129, LAND, 0)
    assert 57.3 <= phase_time(log, "landing") < 57.5
    assert 69.5 <= phase_time(log, "done") < 70.1
    assert not events(log, "disarmed") and not events(log, "mode_fell_back")
