"""Helpers for tests of the plant process: pymavlink clients, a scripted multi-vehicle driver.

Used by ``tests/test_plant_*.py``; real processes and real UDP on loopback. Scenarios on
private ports, the plant subprocess and free ports come from the public testing API
(:mod:`loadshare.tools.pytest_plugin`, one home for them), re-exported here for the tests.
"""

from __future__ import annotations

import dataclasses
import math
import os
import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from loadshare.bridge.autopilots import CopterMode, Px4Mode, set_mode_params
from loadshare.bridge.events import read_events
from loadshare.bridge.mav import mavutil
from loadshare.bridge.scenario import load_scenario
from loadshare.tools.procs import (
    AgentHostOptions,
    PlantOptions,
    agent_command,
    command_line,
    descendants,
    plant_command,
)
from loadshare.tools.pytest_plugin import (
    Motion,
    PlantProcess,
    TelemetryProbe,
    free_port_block,
    isolated_scenario,
    write_scenario,
)
from loadshare.tools.scenario_text import with_keys

__all__ = ["write_scenario", "PlantProcess", "Client", "Driver", "free_port_block", "isolated_scenario", "SCENARIOS",
           "EAST", "with_initial_attitude", "fly_leg", "CLI", "HASH_DURATION_S", "lockstep_run", "GROUND_START_STEM",
           "GroundStartPair", "ground_start_pair", "lockstep_run_agent0_late", "GROUND_START_STOP_S"]


_ML = mavutil.mavlink

ARDUPILOT_ASKED_HZ: dict[int, float] = {
    _ML.MAVLINK_MSG_ID_SYS_STATUS: 5.0,
    _ML.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    _ML.MAVLINK_MSG_ID_GPS_RAW_INT: 5.0,
    _ML.MAVLINK_MSG_ID_ATTITUDE: 100.0,
    _ML.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 100.0,
    _ML.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 50.0,
    _ML.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    _ML.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    _ML.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
}
"""What :class:`Client` asks an ArduPilot vehicle for (SET_MESSAGE_INTERVAL), as every ArduPilot client must:
ArduCopter streams only HEARTBEAT until asked (plant/ardupilot.py ``STREAM_RATES_HZ``). Every message the
tests read, at the rates they were written against."""


class Client:
    """A pymavlink client listening on a vehicle's offboard port (``udpin``)."""

    def __init__(self, port: int, source_system: int = 250, source_component: int = 190):
        self.m = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{port}", source_system=source_system, source_component=source_component
        )
        # a client that waits for one vehicle while others stream must not lose the next answer
        # to a full socket buffer (as the plant, ask for 4 MB, capped at rmem_max)
        self.m.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.port = port
        self.texts: list[str] = []
        """Every STATUSTEXT seen by :meth:`recv`."""
        self.latest: dict[str, object] = {}
        """The newest message of each type that :meth:`drain` read."""
        self.asked = False
        """The streams of :data:`ARDUPILOT_ASKED_HZ` were asked for (ArduPilot vehicles only)."""

    @property
    def mav(self):
        return self.m.mav

    def recv(self, types=None, timeout: float = 10.0, cond=None):
        """Next message of ``types`` (list) satisfying ``cond``; None on timeout."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            msg = self.m.recv_match(blocking=True, timeout=min(left, 0.2))
            if msg is None:
                continue
            if msg.get_type() == "STATUSTEXT":
                self.texts.append(msg.text)
            if types is not None and msg.get_type() not in types:
                continue
            if cond is None or cond(msg):
                return msg

    def heartbeat(self, timeout: float = 20.0, ready: bool = True, ask: bool = True):
        """The vehicle's HEARTBEAT; with ``ready``, the first one after its boot, once its position
        estimate is ready (GPS_RAW_INT 3D fix), as a real client waits for a booting autopilot.
        Reads the backlog first (:meth:`drain`). With ``ask``, an ArduPilot vehicle is asked for
        :data:`ARDUPILOT_ASKED_HZ` once (:meth:`ask_streams`)."""
        self.latest.clear()
        self.drain()  # what waited is old (and a full buffer would lose the answers to come)
        deadline = time.monotonic() + timeout
        cond = (lambda h: h.system_status >= mavutil.mavlink.MAV_STATE_STANDBY) if ready else None
        hb = self.latest.get("HEARTBEAT")  # the newest one that waited, if it says enough
        if hb is None or (cond is not None and not cond(hb)):
            hb = self.recv(["HEARTBEAT"], timeout, cond=cond)
        if hb is None:
            raise TimeoutError(f"no heartbeat on port {self.port}")
        self.m.target_system, self.m.target_component = hb.get_srcSystem(), 1
        if ask and not self.asked and hb.autopilot == _ML.MAV_AUTOPILOT_ARDUPILOTMEGA:
            self.ask_streams()
        if ready:
            def fixed(g):
                return g.fix_type >= mavutil.mavlink.GPS_FIX_TYPE_3D_FIX

            fix = self.latest.get("GPS_RAW_INT")
            if fix is None or not fixed(fix):
                fix = self.recv(["GPS_RAW_INT"], deadline - time.monotonic(), cond=fixed)
            if fix is None:
                raise TimeoutError(f"vehicle on port {self.port} not ready")
        return hb

    def ask_streams(self, rates_hz: dict[int, float] | None = None) -> None:
        """SET_MESSAGE_INTERVAL for each (message id, rate [Hz]) of ``rates_hz`` (default
        :data:`ARDUPILOT_ASKED_HZ`), one after the other, each ACCEPTED."""
        for msg_id, hz in (ARDUPILOT_ASKED_HZ if rates_hz is None else rates_hz).items():
            ack = self.command(_ML.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)
            assert ack is not None and ack.result == _ML.MAV_RESULT_ACCEPTED, (msg_id, ack)
        self.asked = True

    def drain(self) -> int:
        """Read what waits in the socket (STATUSTEXTs are kept in :attr:`texts`); returns how many messages.

        A client that did not read for a while has a full receive buffer (``net.core.rmem_max`` caps
        it at 208 KB on a stock Linux, ~2 s of a vehicle's streams): the kernel drops what comes next,
        e.g. the answer to a command sent now. A GCS reads all the time; this catches up first.
        """
        n = 0
        while (msg := self.m.recv_match(blocking=False)) is not None:
            n += 1
            self.latest[msg.get_type()] = msg
            if msg.get_type() == "STATUSTEXT":
                self.texts.append(msg.text)
        return n

    def command(self, cmd: int, *params: float, timeout: float = 5.0, target=None, use_int: bool = False):
        """Send COMMAND_LONG (or COMMAND_INT) and return its COMMAND_ACK (or None); reads the backlog first."""
        self.drain()
        p = list(params) + [0.0] * (7 - len(params))
        ts, tc = target if target else (self.m.target_system, 1)
        if use_int:
            self.mav.command_int_send(ts, tc, 0, cmd, 0, 0, p[0], p[1], p[2], p[3], int(p[4]), int(p[5]), p[6])
        else:
            self.mav.command_long_send(ts, tc, cmd, 0, *p)
        return self.recv(["COMMAND_ACK"], timeout, cond=lambda a: a.command == cmd)

    def setpoint(self, stamp_ms: int, vx: float, vy: float, vz: float, frame: int = 1, mask: int = 1479, target=None):
        ts, tc = target if target else (self.m.target_system, 1)
        self.mav.set_position_target_local_ned_send(
            stamp_ms, ts, tc, frame, mask, 0, 0, 0, vx, vy, vz, 0, 0, 0, 0, 0
        )

    def stream_setpoints(self, seconds: float, vel=(0.0, 0.0, 0.0), frame: int = 1, hz: float = 20.0) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.setpoint(0, *vel, frame=frame)
            self.m.recv_match(blocking=True, timeout=1.0 / hz)

    def close(self) -> None:
        self.m.close()


class Driver:
    """A scripted multi-vehicle client: engages every vehicle, then answers every ATTITUDE_QUATERNION.

    Parameters
    ----------
    clients : list of Client
        One per vehicle (index = vehicle id).
    dialect : str
        'px4' or 'ardupilot'.
    command : callable
        ``command(i, stamp_ms, lpn) -> (vx, vy, vz, frame)`` or None (do not answer).
    """

    def __init__(self, clients: list[Client], dialect: str, command):
        self.clients = clients
        self.dialect = dialect
        self.command = command
        self.log: list[list] = [[] for _ in clients]
        """Per vehicle: every message received after engage (in arrival order)."""
        self.lpn: list = [None] * len(clients)

    def engage(self) -> None:
        """Heartbeat, proof-of-life stream (PX4), arm, OFFBOARD/GUIDED on every vehicle."""
        for c in self.clients:
            c.heartbeat()
        for c in self.clients:
            if self.dialect == "px4":
                c.stream_setpoints(0.6)
            ack = c.command(400, 1)
            assert ack is not None and ack.result == 0, ack
            mode = Px4Mode.OFFBOARD if self.dialect == "px4" else CopterMode.GUIDED
            ack = c.command(176, *set_mode_params(self.dialect, mode))
            assert ack is not None and ack.result == 0, ack

    def run(self, until, timeout: float = 60.0) -> None:
        """Serve until ``until(self)`` is true (checked after every message); raise on timeout."""
        deadline = time.monotonic() + timeout
        socks = {c.m.port.fileno(): i for i, c in enumerate(self.clients)}
        while time.monotonic() < deadline:
            ready, _, _ = select.select(list(socks), [], [], 0.1)
            if not ready and until(self):
                return
            for fd in ready:
                i = socks[fd]
                c = self.clients[i]
                while True:
                    msg = c.m.recv_match(blocking=False)
                    if msg is None:
                        break
                    self.log[i].append(msg)
                    t = msg.get_type()
                    if t == "LOCAL_POSITION_NED":
                        self.lpn[i] = msg
                    elif t == "ATTITUDE_QUATERNION":
                        cmd = self.command(i, msg.time_boot_ms, self.lpn[i])
                        if cmd is not None:
                            vx, vy, vz, frame = cmd
                            c.setpoint(msg.time_boot_ms, vx, vy, vz, frame=frame)
                    if until(self):
                        return
        raise TimeoutError("driver: condition not reached")

    def of_type(self, i: int, t: str) -> list:
        return [m for m in self.log[i] if m.get_type() == t]


ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"


CLI = [sys.executable, "-m", "loadshare.tools.cli"]
"""The ``loadshare`` command as the tests start it (this interpreter)."""
HASH_DURATION_S = 3.0
"""Simulated seconds of the recorded lockstep runs (tests/data/trajectory_hashes.json) [s]."""
GROUND_START_STEM = "free-formation"
"""The scenario of the ground-start repeatability test, whose first run of each pair is also its hash entry's run."""


def lockstep_run(scenario: Path, dialect: str, out: Path, duration_s: float = HASH_DURATION_S,
                 timeout_s: float = 300.0) -> subprocess.CompletedProcess:
    """``loadshare run SCENARIO --lockstep --duration D --no-reference --no-plots --quiet --dialect DIALECT --out OUT``,
    to its end: the run of every trajectory hash entry and of the ground-start repeatability test (neither reads the
    figures, tests/test_run.py does)."""
    return subprocess.run(CLI + ["run", str(scenario), "--lockstep", "--duration", str(duration_s), "--no-reference",
                                 "--no-plots", "--quiet", "--dialect", dialect, "--out", str(out)],
                          capture_output=True, text=True, timeout=timeout_s)


@dataclasses.dataclass(frozen=True)
class GroundStartPair:
    """Two identical seeded lockstep runs of :data:`GROUND_START_STEM` from the ground in one dialect."""

    dialect: str
    scenario: Path
    """The private-port copy both runs flew."""
    outs: tuple[Path, Path]
    """Their ``--out`` directories (run a, run b)."""
    runs: tuple[subprocess.CompletedProcess, subprocess.CompletedProcess]


GROUND_START_STOP_S = 4.0
"""Wall seconds agent 0's process is stopped from its start in the disturbed run b of the ground-start pair (its
arming then comes 2-3 s of simulated time after the others' on the 2-core machine; the experiment's 3 s would
be used up)."""


def lockstep_run_agent0_late(scenario: Path, dialect: str, out: Path, stop_s: float = GROUND_START_STOP_S,
                             duration_s: float = HASH_DURATION_S) -> subprocess.CompletedProcess:
    """:func:`lockstep_run` with one agent process per AM (``--agent-hosts`` n) and agent 0's process stopped
    (SIGSTOP) for ``stop_s`` wall seconds from its start: it arms late in wall time while the others' takeoffs
    already run simulated time."""
    n = load_scenario(scenario).n
    argv = CLI + ["run", str(scenario), "--lockstep", "--duration", str(duration_s), "--no-reference", "--no-plots",
                  "--quiet", "--dialect", dialect, "--out", str(out), "--agent-hosts", str(n)]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        events0 = str(out / "agents0.events.jsonl")  # agent host 0 runs agent 0 alone
        deadline = time.monotonic() + 60
        while not (host := [pid for pid in descendants(proc.pid) if events0 in " ".join(command_line(pid) or ())]):
            assert proc.poll() is None and time.monotonic() < deadline, "expected agent host 0 to start"
            time.sleep(0.005)
        os.kill(host[0], signal.SIGSTOP)
        time.sleep(stop_s)
        os.kill(host[0], signal.SIGCONT)
        stdout, stderr = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return subprocess.CompletedProcess(argv, proc.returncode, stdout, stderr)


def ground_start_pair(dialect: str, tmp: Path) -> GroundStartPair:
    """Fly the pair (tests/conftest.py holds it as a session fixture: the repeatability test reads both runs, the
    trajectory hash test run a, so the suite flies each pair once). Run b is disturbed on purpose
    (:func:`lockstep_run_agent0_late`)."""
    scenario = isolated_scenario(SCENARIOS / f"{GROUND_START_STEM}.toml", tmp)
    outs = (tmp / "a", tmp / "b")
    runs = (lockstep_run(scenario, dialect, outs[0]), lockstep_run_agent0_late(scenario, dialect, outs[1]))
    return GroundStartPair(dialect, scenario, outs, runs)


EAST = (math.cos(math.pi / 4), 0.0, 0.0, -math.sin(math.pi / 4))
"""Payload attitude [w, x, y, z] (paper frame, z up) whose AMs head east (MAVLink yaw +90°)."""


def with_initial_attitude(src: Path, dst_dir: Path, attitude) -> Path:
    """A copy of scenario ``src`` in ``dst_dir`` with ``[payload] initial_attitude`` set (the AMs' heading follows it)."""
    dst = Path(dst_dir) / f"heading-{src.name}"
    dst.write_text(with_keys(src.read_text(), "payload", {"initial_attitude": "[" + ", ".join(repr(float(x)) for x in attitude) + "]"}))
    return dst


def fly_leg(probe: TelemetryProbe, expected_ned_mps, every=None, settle_s: float = 0.5, window_s: float = 2.0,
            tol_mps: float = 0.1) -> Motion:
    """After ``settle_s`` of simulated time, the vehicle's motion over ``window_s`` must be ``expected_ned_mps``.

    ``every`` keeps the client's command going while waiting (called at 10 Hz of wall time).
    """
    __tracebackhide__ = True
    start = probe.wait_sim(settle_s, every=every)
    motion = probe.motion(start, probe.wait_sim(window_s, every=every))
    motion.assert_velocity(expected_ned_mps, tol_mps)
    return motion


def run_lockstep_swarm(scenario: Path, out: Path, hosts: list[list[int]], *, watch=None,
                       plant_timeout_s: float = 90.0, env: dict[str, str] | None = None,
                       ) -> tuple[list[list[dict]], list[str]]:
    """Plant (``--lockstep --out out``) + one ``loadshare agent`` process per id group, run to the end.

    ``hosts``: the agent ids of each agent process (``[[0], [1], [2]]`` one per agent, ``[[0, 1, 2]]``
    hosted). ``watch(procs)`` runs while the swarm flies; ``env``: the processes' environment (default: ours). Asserts every process exited 0; returns each
    group's events and stderr.
    """
    out.mkdir(parents=True, exist_ok=True)
    plant = subprocess.Popen(plant_command(PlantOptions(scenario, "lockstep", out)),
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
    agents = [subprocess.Popen(agent_command(AgentHostOptions(ids, scenario, "lockstep", out / f"agents{k}.jsonl")),
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
              for k, ids in enumerate(hosts)]
    errs = []
    try:
        if watch is not None:
            watch([plant, *agents])
        _, perr = plant.communicate(timeout=plant_timeout_s)
        for a in agents:
            errs.append(a.communicate(timeout=30)[1])
    finally:
        for p in [plant, *agents]:
            if p.poll() is None:
                p.kill()
                p.communicate()
    assert plant.returncode == 0, perr
    for ids, a, e in zip(hosts, agents, errs, strict=True):
        assert a.returncode == 0, f"agents {ids}:\n{e}"
    return [read_events(out / f"agents{k}.jsonl") for k in range(len(hosts))], errs
