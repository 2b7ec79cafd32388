"""The agent process against fake PX4-style and ArduPilot-style vehicles (pymavlink, own UDP socket).

The fake vehicle is a thread in the test: it sends from its own UDP socket to the agent's
offboard port (as PX4 SITL does), streams HEARTBEAT, ATTITUDE_QUATERNION, LOCAL_POSITION_NED
and EXTENDED_SYS_STATE, answers commands like the real autopilot would (PX4 refuses OFFBOARD
without a setpoint stream; ArduPilot refuses arming with FAILED twice, flies NAV_TAKEOFF and
cancels the takeoff if a velocity setpoint arrives on the ground) and records everything the
agent sent. The agent runs as a real subprocess (``python -m loadshare.tools.cli agent``).
"""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from loadshare.bridge.autopilots import CopterMode, Px4Mode, px4_main_sub
from loadshare.bridge.events import read_events
from loadshare.bridge.mav import GATE_PENDING, NOT_A_SAMPLE_MS, RELEASE_VALUE_NAME, mavutil
from loadshare.tools.cli import main
from loadshare.tools.pytest_plugin import free_port_block

ml = mavutil.mavlink
PX4_HOLD, PX4_OFFBOARD = Px4Mode.HOLD, Px4Mode.OFFBOARD

pytestmark = pytest.mark.integration


def _base() -> int:
    """Offboard base port of a test's private block (zenoh at base − 93 … local at base + 40 + n):
    drawn from the plugin's cross-process registry, so tests running in parallel never share one."""
    return free_port_block(140, tcp=True) + 93


def write_scenario(tmp: Path, name: str, dialect: str, base: int, *, n: int = 3, duration: float = 600.0,
                   lockstep_wait_s: float = 2.0) -> Path:
    """Free-flying followers (formation only) on non-default ports."""
    text = f"""
[scenario]
name = "{name}"
duration_s = {duration}
[payload]
present = false
[formation]
n = {n}
[control]
rate_hz = 50.0
[plant]
dt_s = 0.002
[roles]
default = "follower"
[network]
offboard_base_port = {base}
local_base_port = {base + 40}
zenoh_base_port = {base - 93}
gcs_port = 0
dialect = "{dialect}"
[agent]
takeoff_alt_m = 3.0
lockstep_wait_s = {lockstep_wait_s}
"""
    path = tmp / f"{name}.toml"
    path.write_text(text)
    return path


class FakeVehicle(threading.Thread):
    """A minimal PX4- or ArduPilot-like vehicle on its own UDP socket (pymavlink).

    Parameters
    ----------
    dialect : 'px4' | 'ardupilot'
    port : int
        The agent's offboard port (the fake sends there, from an ephemeral port).
    landed : bool
        Start on the ground (ArduPilot: needs NAV_TAKEOFF).
    arm_failures : int
        Number of arm commands answered FAILED before one is accepted.
    repeat_samples : bool
        Send every telemetry sample a second time half a period later (as the lockstep plant does
        when an answer was lost).
    """

    def __init__(self, dialect: str, port: int, sysid: int = 1, *, landed: bool = False, arm_failures: int = 0,
                 repeat_samples: bool = False):
        super().__init__(daemon=True)
        self.repeat_samples = repeat_samples
        self.port = port
        self.dialect = dialect
        self.sysid = sysid
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=sysid, source_component=1)
        self.armed = False
        self.custom_mode = Px4Mode.HOLD if dialect == "px4" else CopterMode.STABILIZE
        self.landed_state = ml.MAV_LANDED_STATE_ON_GROUND if landed else ml.MAV_LANDED_STATE_IN_AIR
        self.z = 0.0 if landed else -10.0
        self.climb_to: float | None = None
        self.arm_failures = arm_failures
        self.events: list[tuple] = []  # ("cmd", t, command, params, confirmation) / ("sp", t, msg fields…)
        self.setpoints: list[dict] = []
        self.errors: list[str] = []
        self.t0 = time.monotonic()
        self._halt = threading.Event()
        self.lock = threading.Lock()

    def stop(self):
        self._halt.set()
        self.join(timeout=5)
        self.conn.close()

    def now_ms(self) -> int:
        return int((time.monotonic() - self.t0) * 1000)

    def _ack(self, command: int, result: int) -> None:
        self.conn.mav.command_ack_send(command, result, 0, 0, 0, 0)

    def _heartbeat(self) -> None:
        autopilot = ml.MAV_AUTOPILOT_PX4 if self.dialect == "px4" else ml.MAV_AUTOPILOT_ARDUPILOTMEGA
        base = 1 | (128 if self.armed else 0)
        self.conn.mav.heartbeat_send(ml.MAV_TYPE_QUADROTOR, autopilot, base, self.custom_mode,
                                     ml.MAV_STATE_ACTIVE if self.armed else ml.MAV_STATE_STANDBY)

    def _handle(self, msg) -> None:
        t = time.monotonic() - self.t0
        mtype = msg.get_type()
        if mtype == "COMMAND_LONG":
            params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
            with self.lock:
                self.events.append(("cmd", t, msg.command, params, msg.confirmation,
                                    msg.get_srcSystem(), msg.get_srcComponent()))
            self._command(msg.command, params)
        elif mtype == "SET_POSITION_TARGET_LOCAL_NED":
            rec = dict(t=t, stamp=msg.time_boot_ms, frame=msg.coordinate_frame, mask=msg.type_mask,
                       v=(msg.vx, msg.vy, msg.vz), yaw_rate=msg.yaw_rate, landed=self.landed_state,
                       mode=self.custom_mode, armed=self.armed, target=(msg.target_system, msg.target_component))
            with self.lock:
                self.events.append(("sp", t))
                self.setpoints.append(rec)
            if self.dialect == "ardupilot" and self.climb_to is not None and self.landed_state != ml.MAV_LANDED_STATE_IN_AIR:
                self.climb_to = None  # real ArduPilot: a velocity on the ground cancels the takeoff
                self.errors.append("velocity setpoint before airborne cancelled the takeoff")
        elif mtype == "HEARTBEAT" and msg.get_srcComponent() == 191:
            with self.lock:
                self.events.append(("hb", t, msg.type, msg.autopilot, msg.get_srcSystem()))

    def _recent_setpoints(self, window: float) -> int:
        t = time.monotonic() - self.t0
        return sum(1 for s in self.setpoints if t - s["t"] <= window)

    def _command(self, command: int, p) -> None:
        if command == ml.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._ack(command, ml.MAV_RESULT_ACCEPTED)
        if command == ml.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1 and self.arm_failures > 0:
                self.arm_failures -= 1
                self.conn.mav.statustext_send(ml.MAV_SEVERITY_CRITICAL, b"PreArm: Need Position Estimate")
                return self._ack(command, ml.MAV_RESULT_FAILED)
            self.armed = p[0] == 1
            return self._ack(command, ml.MAV_RESULT_ACCEPTED)
        if command == ml.MAV_CMD_DO_SET_MODE:
            if self.dialect == "px4":
                mode = (int(p[1]) << 16) | (int(p[2]) << 24)
                if mode == PX4_OFFBOARD and self._recent_setpoints(0.5) < 2:
                    return self._ack(command, ml.MAV_RESULT_TEMPORARILY_REJECTED)
            else:
                mode = int(p[1])
            self.custom_mode = mode
            return self._ack(command, ml.MAV_RESULT_ACCEPTED)
        if command == ml.MAV_CMD_NAV_TAKEOFF:
            if self.dialect == "ardupilot" and self.armed and self.custom_mode == CopterMode.GUIDED:
                self.climb_to = -float(p[6])
                self.landed_state = ml.MAV_LANDED_STATE_TAKEOFF
                return self._ack(command, ml.MAV_RESULT_ACCEPTED)
            return self._ack(command, ml.MAV_RESULT_FAILED)
        return self._ack(command, ml.MAV_RESULT_UNSUPPORTED)

    def run(self) -> None:
        next_hb = next_tel = next_ext = 0.0
        repeat: tuple[float, int] | None = None  # (when, stamp) of the sample to send again
        last = time.monotonic()
        while not self._halt.is_set():
            now = time.monotonic()
            dt, last = now - last, now
            if self.climb_to is not None and now - self.t0 > 0:
                self.z = max(self.climb_to, self.z - 3.0 * dt)  # climbs at 3 m/s
                if self.z < -0.5:
                    self.landed_state = ml.MAV_LANDED_STATE_IN_AIR
            if now >= next_hb:
                self._heartbeat()
                next_hb = now + 0.2
            if repeat is not None and now >= repeat[0]:
                self._sample(repeat[1])
                repeat = None
            if now >= next_tel:
                stamp = self.now_ms()
                self._sample(stamp)
                next_tel = now + 0.02
                if self.repeat_samples:
                    repeat = (now + 0.01, stamp)
            if now >= next_ext:
                self.conn.mav.extended_sys_state_send(0, self.landed_state)
                next_ext = now + 0.2
            try:
                while (msg := self.conn.recv_msg()) is not None:
                    self._handle(msg)
            except OSError:
                pass  # agent socket not up yet (ECONNREFUSED on loopback)
            time.sleep(0.002)

    def _sample(self, stamp: int) -> None:
        self.conn.mav.local_position_ned_send(stamp, 1.0, 2.0, self.z, 0, 0, 0)
        self.conn.mav.attitude_quaternion_send(stamp, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    def commands(self) -> list[tuple]:
        with self.lock:
            return [e for e in self.events if e[0] == "cmd" and e[2] != ml.MAV_CMD_SET_MESSAGE_INTERVAL]


def start_agent(scenario: Path, *extra: str, clock: str = "--realtime") -> subprocess.Popen:
    cmd = [sys.executable, "-m", "loadshare.tools.cli", "agent", "--id", "0", "--scenario", str(scenario),
           clock, *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def agent_events(scenario: Path, name: str | None = None) -> list[dict]:
    """The events the agent that :func:`flying` started wrote (of one name, or all)."""
    ev = read_events(scenario.parent / "agent0.events.jsonl")
    return [e for e in ev if name is None or e["event"] == name]


@contextlib.contextmanager
def flying(veh: FakeVehicle, scenario: Path, *extra: str, clock: str = "--realtime"):
    """Start the fake vehicle and an agent for it on the vehicle's port (its events next to the scenario:
    :func:`agent_events`); yields the agent process.
    On the way out the agent is killed if it is still running and the vehicle stops."""
    veh.start()
    agent = start_agent(scenario, "--mavlink", f"udpin:127.0.0.1:{veh.port}",
                        "--events", str(scenario.parent / "agent0.events.jsonl"), *extra, clock=clock)
    try:
        yield agent
    finally:
        if agent.poll() is None:
            agent.kill()
        veh.stop()


def wait_until(pred, timeout: float, what: str):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def stop_agent(proc: subprocess.Popen, sig: int = signal.SIGTERM) -> tuple[int, str]:
    proc.send_signal(sig)
    try:
        _, err = proc.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
        raise AssertionError(f"agent did not stop on SIGTERM:\n{err}") from None
    return proc.returncode, err


def test_px4_streams_setpoints_before_offboard_then_holds(tmp_path):
    base = _base()
    sc = write_scenario(tmp_path, "wire-px4", "px4", base)
    veh = FakeVehicle("px4", base)
    with flying(veh, sc) as agent:
        wait_until(lambda: veh.custom_mode == PX4_OFFBOARD and len(veh.setpoints) > 60, 30, "OFFBOARD and setpoints")
        rc, err = stop_agent(agent)
        wait_until(lambda: veh.custom_mode == PX4_HOLD, 5, "HOLD after SIGTERM")
    assert rc == 0, err
    cmds = veh.commands()
    seq = [(c[2], tuple(round(x) for x in c[3][:3])) for c in cmds]
    arm = seq.index((400, (1, 0, 0)))
    offboard = seq.index((176, (129, *px4_main_sub(Px4Mode.OFFBOARD))))
    hold = seq.index((176, (129, *px4_main_sub(Px4Mode.HOLD))))
    assert arm < offboard < hold, seq
    # every command comes from the onboard computer of the vehicle's own system
    assert {(c[5], c[6]) for c in cmds} == {(1, 191)}
    t_offboard = cmds[offboard][1]
    before = [s for s in veh.setpoints if s["t"] < t_offboard]
    assert len(before) >= 10, "setpoints must stream before DO_SET_MODE OFFBOARD"
    span = before[-1]["t"] - before[0]["t"]
    assert len(before) - 1 >= 10 * span * 0.9, f"pre-stream below 10 Hz: {len(before)} in {span:.2f} s"
    assert all(s["frame"] == ml.MAV_FRAME_LOCAL_NED and s["mask"] == 1479 and s["yaw_rate"] == 0.0
               for s in veh.setpoints)
    assert all(s["target"] == (1, 1) for s in veh.setpoints)
    # in OFFBOARD: one setpoint per telemetry sample, stamped with the sample's time_boot_ms
    active = [s for s in veh.setpoints if s["mode"] == PX4_OFFBOARD and s["stamp"] != 2**32 - 1]
    assert len(active) > 20
    stamps = [s["stamp"] for s in active]
    assert len(set(stamps)) == len(stamps), "more than one setpoint for a sample"
    hbs = [e for e in veh.events if e[0] == "hb"]
    assert hbs and all(e[2:] == (ml.MAV_TYPE_ONBOARD_CONTROLLER, ml.MAV_AUTOPILOT_INVALID, 1) for e in hbs)
    summary = agent_events(sc, "summary")
    assert len(summary) == 1 and summary[0]["agent"] == 0 and summary[0]["stop"] == "SIGTERM", summary
    # neighbour 1 never runs: its edge is dropped with a warning and the agent keeps flying
    missing = agent_events(sc, "neighbours_missing")
    assert missing and all(e["agent"] == 0 and e["missing"] == [1] for e in missing), missing


def test_a_repeated_sample_is_answered_again_with_the_same_setpoint(tmp_path):
    """The lockstep plant re-sends a sample whose answer it did not get (UDP lost it): the agent
    answers a repeated stamp with the setpoint it gave, and computes nothing new for it."""
    base = _base()
    sc = write_scenario(tmp_path, "wire-repeat", "px4", base)
    veh = FakeVehicle("px4", base, repeat_samples=True)
    with flying(veh, sc) as agent:
        wait_until(lambda: veh.custom_mode == PX4_OFFBOARD and len(veh.setpoints) > 120, 30, "OFFBOARD and setpoints")
        rc, err = stop_agent(agent)
    assert rc == 0, err
    by_stamp: dict[int, list[tuple]] = {}
    for s in veh.setpoints:
        if s["mode"] == PX4_OFFBOARD and s["stamp"] != 2**32 - 1:
            by_stamp.setdefault(s["stamp"], []).append(s["v"])
    twice = {k: v for k, v in by_stamp.items() if len(v) == 2}
    assert len(twice) >= 20, f"{len(twice)} of {len(by_stamp)} stamps answered twice"
    assert all(len(v) <= 2 for v in by_stamp.values()), "a stamp sent twice is answered at most twice"
    assert all(v[0] == v[1] for v in twice.values()), "the repeated answer must be the same setpoint"
    (summary,) = agent_events(sc, "summary")
    assert summary["answers_repeated"] >= len(twice) and summary["samples"] == summary["setpoints"], summary


def test_lockstep_agent_without_neighbours_waits_once_then_keeps_the_rate(tmp_path):
    base = _base()
    sc = write_scenario(tmp_path, "wire-lockstep", "px4", base, lockstep_wait_s=0.5)
    veh = FakeVehicle("px4", base)
    with flying(veh, sc, clock="--lockstep") as agent:
        wait_until(lambda: veh.custom_mode == PX4_OFFBOARD, 30, "OFFBOARD")
        t_active = time.monotonic() - veh.t0
        time.sleep(2.5)
        rc, err = stop_agent(agent)
    assert rc == 0, err
    answered = [s for s in veh.setpoints if t_active + 1.0 < s["t"] < t_active + 2.5 and s["stamp"] != 2**32 - 1]
    # after the first bounded wait (0.5 s) the missing neighbour no longer stalls each sample:
    # the fake streams at 50 Hz (75 samples in 1.5 s); stalled, the agent would answer 3
    assert len(answered) >= 25, f"{len(answered)} setpoints in 1.5 s"
    (summary,) = agent_events(sc, "summary")
    assert agent_events(sc, "neighbours_missing") and summary["wait_missed"] >= 1, summary


def test_ardupilot_landed_guided_arm_retry_takeoff_then_velocity(tmp_path):
    base = _base()
    sc = write_scenario(tmp_path, "wire-apm", "ardupilot", base)
    veh = FakeVehicle("ardupilot", base, landed=True, arm_failures=2)
    with flying(veh, sc) as agent:
        wait_until(lambda: len([s for s in veh.setpoints if s["landed"] == ml.MAV_LANDED_STATE_IN_AIR]) > 30,
                   40, "velocity setpoints in the air")
        rc, err = stop_agent(agent, signal.SIGINT)  # Ctrl-C
        wait_until(lambda: veh.custom_mode == CopterMode.LOITER, 5, "LOITER after SIGTERM")
    assert rc == 0, err
    cmds = veh.commands()
    seq = [(c[2], round(c[3][0]), round(c[3][1])) for c in cmds]
    assert seq[0] == (176, 1, CopterMode.GUIDED), seq  # GUIDED first
    arms = [i for i, c in enumerate(seq) if c[0] == 400]
    assert len(arms) == 3, f"arm refused twice must be retried: {seq}"
    takeoff = [i for i, c in enumerate(seq) if c[0] == 22]
    assert len(takeoff) == 1 and takeoff[0] > arms[-1]
    assert cmds[takeoff[0]][3][6] == pytest.approx(3.0)  # p7 = agent.takeoff_alt_m
    assert seq[-1] == (176, 129, CopterMode.LOITER), seq  # leave to LOITER
    assert not veh.errors, veh.errors
    assert veh.setpoints and all(s["landed"] == ml.MAV_LANDED_STATE_IN_AIR for s in veh.setpoints), \
        "no velocity setpoint before airborne"
    assert all(s["frame"] == 1 and s["mask"] == 1479 for s in veh.setpoints)
    refused = agent_events(sc, "arm_refused")
    assert len(refused) == 2 and all(any("Need Position Estimate" in r for r in e["reasons"]) for e in refused), refused


def test_connect_timeout_is_one_clear_line(tmp_path):
    base = _base()
    sc = write_scenario(tmp_path, "wire-silent", "px4", base)
    proc = subprocess.run([sys.executable, "-m", "loadshare.tools.cli", "agent", "--id", "0", "--scenario", str(sc),
                           "--mavlink", f"udpin:127.0.0.1:{base}", "--connect-timeout", "1"],
                          capture_output=True, text=True, timeout=30)
    assert proc.returncode != 0
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "no HEARTBEAT from vehicle sysid 1" in lines[0] and "within 1 s" in lines[0], proc.stderr


def test_waits_for_the_first_heartbeat_with_progress_then_connects(tmp_path):
    """No --connect-timeout: the agent waits as long as it takes (a real autopilot may boot for
    a minute), says so every 5 s, then connects and flies when the vehicle finally appears."""
    base = _base()
    sc = write_scenario(tmp_path, "wire-late", "px4", base)
    events = tmp_path / "agent.events.jsonl"
    agent = start_agent(sc, "--mavlink", f"udpin:127.0.0.1:{base}", "--heartbeat-timeout", "1",
                        "--events", str(events))
    veh = FakeVehicle("px4", base)
    try:
        wait_until(lambda: events.exists() and "waiting_heartbeat" in events.read_text(), 30, "a progress line")
        assert agent.poll() is None, agent.communicate()[1]
        veh.start()
        wait_until(lambda: veh.custom_mode == PX4_OFFBOARD and len(veh.setpoints) > 60, 30,
                   "OFFBOARD and setpoints after the late vehicle")
        rc, err = stop_agent(agent)
    finally:
        if agent.poll() is None:
            agent.kill()
        veh.stop()
    assert rc == 0, err
    ev = read_events(events)
    progress = [e for e in ev if e["event"] == "waiting_heartbeat"]
    assert [(e["sysid"], e["url"], e["waited_s"]) for e in progress] == [(1, f"udpin:127.0.0.1:{base}", 5)], progress
    assert {e["source"] for e in ev} == {"agent0"} and all(e["agent"] == 0 for e in ev)
    names = [e["event"] for e in ev]
    assert names.index("waiting_heartbeat") < names.index("connected") < names.index("summary") < names.index("exit")
    connected = next(e for e in ev if e["event"] == "connected")
    assert connected["neighbours"] == "freshest" and connected["dialect"] == "px4"
    assert ev[-1]["event"] == "exit" and ev[-1]["code"] == 0
    phases = [e["phase"] for e in ev if e["event"] == "phase"]
    assert "active" in phases and phases.index("active") < phases.index("stop_zero"), phases


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--id", "7"], "--id 7 is out of range"),
        (["--id", "0", "--mavlink", "bogus:nothing"], "cannot open MAVLink connection"),
        (["--id", "0", "--heartbeat-timeout", "-1"], "--heartbeat-timeout"),
        (["--id", "0", "--duration", "-1"], "--duration -1.0 is out of range (allowed: > 0 and <= 86400)"),
        (["--id", "3", "--n", "3"], "--id 3 is out of range"),
        (["--id", "0", "--cpus", "4096"], "--cpus '4096': core(s) [4096] not available here"),
        (["--id", "0", "--cpus", "one"], "--cpus 'one': expected core numbers like 0 or 0,2"),
    ],
)
def test_bad_arguments_are_one_clear_line(tmp_path, capsys, args, needle):
    sc = write_scenario(tmp_path, "wire-bad", "px4", _base())
    assert main(["agent", "--scenario", str(sc), *args]) != 0
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], lines


def test_unknown_autopilot_is_refused(tmp_path):
    base = _base()
    sc = write_scenario(tmp_path, "wire-unknown", "px4", base)
    veh = FakeVehicle("px4", base)
    veh.dialect = "other"
    veh._heartbeat = lambda: veh.conn.mav.heartbeat_send(ml.MAV_TYPE_QUADROTOR, ml.MAV_AUTOPILOT_GENERIC, 1, 0, 3)
    veh.start()
    try:
        proc = subprocess.run([sys.executable, "-m", "loadshare.tools.cli", "agent", "--id", "0", "--scenario",
                               str(sc), "--mavlink", f"udpin:127.0.0.1:{base}", "--heartbeat-timeout", "5"],
                              capture_output=True, text=True, timeout=30)
    finally:
        veh.stop()
    assert proc.returncode != 0
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "none of PX4 (12), ArduPilot (3)" in lines[0], proc.stderr


def test_hosted_agents_fail_alone_and_the_host_names_who_failed(tmp_path):
    """Two agents in one process: agent 1's vehicle never answers (--connect-timeout), agent 0 flies
    on regardless until SIGTERM, leaves to HOLD, and the process exits 2 naming agent 1 only."""
    base = _base()
    sc = write_scenario(tmp_path, "wire-host", "px4", base)
    events = tmp_path / "agents.events.jsonl"
    veh = FakeVehicle("px4", base)
    veh.start()
    agent = subprocess.Popen([sys.executable, "-m", "loadshare.tools.cli", "agent", "--id", "0", "--id", "1",
                              "--scenario", str(sc), "--realtime", "--connect-timeout", "2",
                              "--mavlink", f"udpin:127.0.0.1:{base}", "--mavlink", f"udpin:127.0.0.1:{base + 1}",
                              "--events", str(events)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_until(lambda: events.exists() and '"exit"' in events.read_text(), 30, "agent 1's exit")
        n0 = len(veh.setpoints)
        time.sleep(1.0)
        assert len(veh.setpoints) > n0 + 10, "agent 0 must keep flying after agent 1 failed"
        rc, err = stop_agent(agent)
        wait_until(lambda: veh.custom_mode == PX4_HOLD, 5, "HOLD after SIGTERM")
    finally:
        if agent.poll() is None:
            agent.kill()
        veh.stop()
    assert rc == 2, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("loadshare: error: agent 1: no HEARTBEAT from vehicle sysid 2") and "agent 0" not in last, err
    ev = read_events(events)
    assert sorted((e["agent"], e["code"]) for e in ev if e["event"] == "exit") == [(0, 0), (1, 2)]
    assert [e["agent"] for e in ev if e["event"] == "connected"] == [0]


class ReleasingVehicle(FakeVehicle):
    """A fake vehicle that announces the loadshare plant's start gate (NAMED_VALUE_INT LS_RELEASE) ``delay_ms``
    after the agent's first control setpoint, with every sample from then on; with ``pending``, it says
    GATE_PENDING with every sample before (as the plant does before the gate)."""

    release_ms: int | None = None
    delay_ms = 1000
    pending = False

    def _sample(self, stamp: int) -> None:
        with self.lock:
            control = [s["stamp"] for s in self.setpoints if s["stamp"] != NOT_A_SAMPLE_MS]
        if self.release_ms is None and control:
            self.release_ms = control[0] + self.delay_ms
        if self.release_ms is not None and stamp >= self.release_ms:
            self.conn.mav.named_value_int_send(stamp, RELEASE_VALUE_NAME.encode(), self.release_ms)
        elif self.pending:
            self.conn.mav.named_value_int_send(stamp, RELEASE_VALUE_NAME.encode(), GATE_PENDING)
        super()._sample(stamp)


def _control_stamps_to_the_end(veh: ReleasingVehicle, sc) -> list[int]:
    """Fly one agent against ``veh`` to its scenario's end (exit 0); the stamps [ms] its control setpoints answered."""
    with flying(veh, sc) as agent:
        try:
            agent.wait(60)
        except subprocess.TimeoutExpired:
            pytest.fail("the agent did not reach its scenario's end")
    assert agent.returncode == 0, agent.stderr.read()[-2000:]
    return [s["stamp"] for s in veh.setpoints if s["stamp"] != NOT_A_SAMPLE_MS]


def test_the_scenario_duration_counts_from_the_plants_start_gate(tmp_path):
    """An agent in control before the gate (the others were not yet) stops duration after the gate, not before."""
    base = free_port_block(140, tcp=True) + 93  # zenoh at base − 93, offboard at base, local at base + 40
    sc = write_scenario(tmp_path, "wire-release", "px4", base, duration=2.0)
    veh = ReleasingVehicle("px4", base)
    control = _control_stamps_to_the_end(veh, sc)
    assert veh.release_ms is not None and veh.release_ms - control[0] >= 1000
    # the last control setpoint answers the sample just before gate + duration (50 Hz: 20 ms apart)
    assert veh.release_ms + 2000 - 40 <= control[-1] < veh.release_ms + 2000


def test_the_scenario_duration_does_not_count_while_the_plant_says_the_gate_is_pending(tmp_path):
    """An agent in control while the plant says its gate is pending (GATE_PENDING) for longer than the scenario's
    duration keeps flying until the gate and stops duration after it (lockstep: the others' late takeoffs ran
    simulated time before the gate; counted from the first sample, it would leave the gate unopened)."""
    base = free_port_block(140, tcp=True) + 93  # zenoh at base − 93, offboard at base, local at base + 40
    sc = write_scenario(tmp_path, "wire-pending", "px4", base, duration=2.0)
    veh = ReleasingVehicle("px4", base)
    veh.delay_ms, veh.pending = 3000, True  # the gate opens 3 s after the first control sample, 1 s after 2 s
    control = _control_stamps_to_the_end(veh, sc)
    assert veh.release_ms is not None and veh.release_ms - control[0] == 3000
    assert veh.release_ms + 2000 - 40 <= control[-1] < veh.release_ms + 2000, (
        f"expected the last control setpoint within 40 ms before the gate + 2 s ({veh.release_ms + 2000} ms), "
        f"got {control[-1]} ms (first control sample {control[0]} ms)")
