"""pytest plugin: loadshare plant vehicles for your own integration tests (docs/testing-your-stack.md).

Installed with loadshare and registered through the ``pytest11`` entry point ``loadshare``,
so its fixtures are available in every test of an environment that has loadshare:

``loadshare_plant``
    Factory fixture. ``plant = loadshare_plant(scenario=None, n=3, dialect="px4",
    clock="realtime")`` starts ``loadshare plant`` as a subprocess on a private block of
    free loopback ports, waits until its sockets are bound and returns a
    :class:`RunningPlant`: one :class:`VehicleEndpoint` per vehicle (connection URLs for
    MAVSDK and pymavlink), the records directory, the plant's JSON-lines events and
    :meth:`RunningPlant.probe` — an independent telemetry listener that measures a
    vehicle's motion in simulated time. At teardown every plant of the test is stopped
    (SIGTERM, wait, SIGKILL only if it hangs) and its records stay in ``tmp_path``; a plant
    that died during the test is reported there with the tail of its log.

The building blocks are public too (:func:`start_plant`, :func:`write_scenario`,
:func:`isolated_scenario`, :func:`free_port_block`, :class:`PlantProcess`,
:class:`TelemetryProbe`), so a session-scoped fixture of your own can hold one plant for
several tests.
"""

from __future__ import annotations

import dataclasses
import fcntl
import json
import math
import os
import random
import signal
import socket
import subprocess
import tempfile
import threading
import time
import tomllib
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np
import pytest

from loadshare.bridge.events import EventReader
from loadshare.bridge.frames import quat_from_euler_zyx, rotate, yaw_from_quat
from loadshare.bridge.mav import MAV_COMP_ID_ONBOARD_COMPUTER, mavlink, mavutil
from loadshare.bridge.ports import layout
from loadshare.bridge.scenario import load_scenario
from loadshare.tools.cpu_report import CpuReport
from loadshare.tools.procs import CLOCKS, Overrides, PlantOptions, events_path, plant_command
from loadshare.tools.scenario_text import with_keys

__all__ = [
    "free_port_block", "write_scenario", "isolated_scenario", "PlantProcess", "VehicleEndpoint",
    "RunningPlant", "start_plant", "TelemetryProbe", "Sample", "Motion", "body_to_ned", "loadshare_plant",
]

_PORTS_LO, _PORTS_HI = 20000, 32700
"""Port range for test plants: below Linux's ephemeral range (32768+), so no client socket takes ours."""
_RESERVATION_S = 120.0
"""A handed-out block is kept from other test processes this long: time for the plant to bind it."""
_REGISTRY = Path(tempfile.gettempdir()) / "loadshare-test-ports.json"

# ---------------------------------------------------------------------- ports


def _ephemeral_low() -> int:
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def _bindable(base: int, count: int, tcp: bool) -> bool:
    kinds = (socket.SOCK_DGRAM, socket.SOCK_STREAM) if tcp else (socket.SOCK_DGRAM,)
    socks = []
    try:
        for port in range(base, base + count):
            for kind in kinds:
                s = socket.socket(socket.AF_INET, kind)
                socks.append(s)
                if kind == socket.SOCK_STREAM:  # as Zenoh's listener: TIME_WAIT does not block it
                    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                s.bind(("127.0.0.1", port))
        return True
    except OSError:
        return False
    finally:
        for s in socks:
            s.close()


def free_port_block(count: int, lo: int = _PORTS_LO, hi: int = _PORTS_HI, tcp: bool = False) -> int:
    """First port of ``count`` consecutive ports that are free on 127.0.0.1 and reserved for the caller.

    Test processes running in parallel (pytest-xdist, several sessions) never get
    overlapping blocks: every block handed out is written, under a file lock, to a
    registry in the temporary directory and avoided by the others for two minutes (the
    time the caller has to bind it; once bound, the bind check keeps it apart).

    Parameters
    ----------
    count : int
        Number of consecutive ports.
    lo, hi : int
        Range to draw from (``hi`` is capped below the ephemeral port range).
    tcp : bool
        Also check TCP (Zenoh listeners), not only UDP.
    """
    hi = min(hi, _ephemeral_low())
    if hi - lo < count:
        raise ValueError(f"port range {lo}..{hi} is smaller than {count} ports")
    rng = random.Random(os.getpid() ^ time.monotonic_ns())
    with open(_REGISTRY.with_suffix(".lock"), "a+") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            taken = json.loads(_REGISTRY.read_text())
        except (OSError, ValueError):
            taken = []
        now = time.time()
        taken = [b for b in taken if isinstance(b, list) and len(b) == 3 and now - b[2] < _RESERVATION_S]
        for _ in range(500):
            base = rng.randrange(lo, hi - count)
            if any(base < b + c and b < base + count for b, c, _ in taken):
                continue
            if _bindable(base, count, tcp):
                taken.append([base, count, now])
                _REGISTRY.write_text(json.dumps(taken))
                return base
    raise RuntimeError(f"no block of {count} free ports in {lo}..{hi} on 127.0.0.1")


# ---------------------------------------------------------------------- scenarios


def write_scenario(
    path: Path,
    n: int = 3,
    dialect: str = "px4",
    present: bool = True,
    attitude: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
    duration_s: float = 30.0,
    rate_hz: float = 100.0,
    extra: str = "",
) -> tuple[Path, int, int]:
    """Write a small scenario on a private block of free ports (UDP vehicles, TCP Zenoh, no GCS stream).

    Parameters
    ----------
    path : path
        File to write.
    n : int
        Number of vehicles (AMs).
    dialect : str
        'px4' or 'ardupilot'.
    present : bool
        Whether the payload is there (False: every vehicle flies on its own).
    attitude : 4 floats
        Initial payload attitude ``[w, x, y, z]`` (paper frame); the AMs' heading follows it.
    duration_s : float
        Simulated duration of the experiment [s].
    rate_hz : float
        Control (telemetry step) rate [Hz].
    extra : str
        TOML appended as it is (more tables).

    Returns
    -------
    (path, offboard_base, local_base)
        Vehicle i sends to ``offboard_base + i`` and listens on ``local_base + i``.
    """
    base = free_port_block(3 * n + 3, tcp=True)  # an agent run on it binds Zenoh's TCP ports too
    off, loc = base, base + n + 1
    path.write_text(f"""
[scenario]
name = "plant-test"
duration_s = {duration_s}
seed = 3

[payload]
initial_attitude = [{", ".join(repr(float(x)) for x in attitude)}]
present = {"true" if present else "false"}

[formation]
n = {n}

[control]
rate_hz = {rate_hz}

[network]
offboard_base_port = {off}
local_base_port = {loc}
zenoh_base_port = {base + 2 * n + 2}
gcs_port = 0
dialect = "{dialect}"
{extra}
""")
    return path, off, loc


def isolated_scenario(src: Path, dst_dir: Path, n: int | None = None, **network: str) -> Path:
    """A copy of scenario ``src`` in ``dst_dir`` on a private block of ports (UDP vehicles, TCP Zenoh, no GCS).

    Parameters
    ----------
    src : path
        Scenario file (its comments and other tables are kept).
    dst_dir : path
        Directory of the copy (same file name).
    n : int, optional
        Swarm size the ports must cover when ``--n`` overrides the file (default: the file's
        ``formation.n``, at least 16).
    **network : str
        More ``[network]`` keys as TOML literals (``dialect='"ardupilot"'``).
    """
    src = Path(src)
    text = src.read_text()
    n = max(n or 0, tomllib.loads(text)["formation"]["n"], 16)
    base = free_port_block(3 * n + 3, tcp=True)
    keys = {"offboard_base_port": str(base), "local_base_port": str(base + n + 1),
            "zenoh_base_port": str(base + 2 * n + 2), "gcs_port": "0", **network}
    dst = Path(dst_dir) / src.name
    dst.write_text(with_keys(text, "network", keys))
    return dst


# ---------------------------------------------------------------------- the process


class PlantProcess:
    """``loadshare plant SCENARIO ARGS…`` as a subprocess (stderr into ``log_path``); always :meth:`stop` it.

    Parameters
    ----------
    scenario : path or PlantOptions
        Scenario file, or the plant's typed options (:class:`loadshare.tools.procs.PlantOptions`;
        then ``args`` and ``events_path`` come from them).
    *args : str
        Further command-line arguments (``--realtime``, ``--out DIR`` …).
    log_path : path, optional
        File for the plant's log (its stderr); None discards it.
    events_path : path, optional
        Passed as ``--events``: the plant's JSON-lines events, read by :meth:`events`.
    """

    def __init__(self, scenario: Path | PlantOptions, *args: str, log_path: Path | None = None,
                 events_path: Path | None = None):
        if isinstance(scenario, PlantOptions):
            if args or events_path is not None:
                raise TypeError("PlantProcess(options): the options hold the arguments and the events file")
            options = scenario
        else:
            options = PlantOptions(scenario, events=Path(events_path) if events_path else None, extra=tuple(args))
        self.log_path = Path(log_path) if log_path else None
        self.events_path = options.events
        self._log: IO[bytes] | int = open(self.log_path, "wb") if self.log_path else subprocess.DEVNULL
        argv = plant_command(options)  # (tools/procs.py: the one builder of the children's command lines)
        self.argv = argv
        self.proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=self._log)
        self.reader = EventReader(self.events_path) if self.events_path else None

    def events(self) -> list[dict[str, Any]]:
        """Every plant event so far (read incrementally; empty without ``events_path``)."""
        if self.reader is None:
            return []
        self.reader.poll()
        return self.reader.events

    def wait_event(self, name: str, wall_s: float = 30.0, **match: Any) -> dict[str, Any]:
        """The first event ``name`` whose fields equal ``match``; fails after ``wall_s`` with what came."""
        __tracebackhide__ = True
        deadline = time.monotonic() + wall_s
        while True:
            for e in self.events():
                if e["event"] == name and all(e.get(k) == v for k, v in match.items()):
                    return e
            if self.proc.poll() is not None or time.monotonic() > deadline:
                got = sorted({e["event"] for e in self.events()})
                state = (f"the plant exited with status {self.proc.returncode}" if self.proc.poll() is not None
                         else f"none within {wall_s:g} s")
                raise AssertionError(f"expected plant event {name!r} {match or ''}: {state}; events seen: {got}; "
                                     f"plant log ({self.log_path}) tail:\n{self.log_tail()}")
            time.sleep(0.05)

    def wait(self, timeout: float) -> int:
        """Wait for the process to end by itself; its exit status."""
        return self.proc.wait(timeout)

    def stop(self, grace_s: float = 10.0) -> int | None:
        """SIGTERM, wait up to ``grace_s``, SIGKILL if it is still there; the exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        if not isinstance(self._log, int):
            self._log.close()
        if self.reader is not None:
            self.reader.poll()
            self.reader.close()
        return self.proc.returncode

    def log_text(self) -> str:
        """The whole log so far."""
        return self.log_path.read_text(errors="replace") if self.log_path else ""

    def log_tail(self, lines: int = 15) -> str:
        """The last lines of the log, indented (for failure messages)."""
        return "\n".join("    " + x for x in self.log_text().splitlines()[-lines:])


# ---------------------------------------------------------------------- vehicles


@dataclasses.dataclass(frozen=True)
class VehicleEndpoint:
    """How a client reaches one plant vehicle (PX4 SITL's port convention, on loopback).

    The vehicle sends from ``local_port`` to ``offboard_port`` and to every address it has
    heard valid MAVLink from, so a client either listens on the offboard port (``udpin``;
    one client per vehicle, as with PX4 SITL) or sends to the local port (``udpout``; the
    vehicle answers the address it heard, up to 8 clients).
    """

    index: int
    """0-based vehicle index (AM id)."""
    sysid: int
    """MAVLink system id (index + 1); the autopilot is component 1."""
    host: str
    """Address the vehicle binds and sends to."""
    offboard_port: int
    """UDP port the vehicle sends its link to (a client listens here)."""
    local_port: int
    """UDP port the vehicle listens on."""

    @property
    def mavsdk_url(self) -> str:
        """MAVSDK (4.x) connection URL: listen where the vehicle sends, ``udpin://127.0.0.1:PORT``."""
        return f"udpin://{self.host}:{self.offboard_port}"

    @property
    def pymavlink_url(self) -> str:
        """pymavlink / MAVProxy connection string: ``udpin:127.0.0.1:PORT``."""
        return f"udpin:{self.host}:{self.offboard_port}"

    @property
    def mavsdk_udpout_url(self) -> str:
        """MAVSDK URL of a second client: send to the vehicle (``udpout://``; MAVSDK's 1 Hz heartbeat makes it heard)."""
        return f"udpout://{self.host}:{self.local_port}"

    @property
    def pymavlink_udpout_url(self) -> str:
        """pymavlink URL of a second client (``udpout:``): send something first so the vehicle hears it."""
        return f"udpout:{self.host}:{self.local_port}"


def body_to_ned(forward: float, right: float, down: float, yaw_rad: float) -> np.ndarray:
    """A body-frame velocity (forward, right, down) [m/s] in NED for a vehicle of heading ``yaw_rad``.

    This is how PX4 and ArduPilot read MAV_FRAME_BODY_NED / BODY_OFFSET_NED velocities: rotated
    by the heading only.
    """
    return rotate(quat_from_euler_zyx(0.0, 0.0, yaw_rad), np.array([forward, right, down], dtype=float))


@dataclasses.dataclass(frozen=True)
class Sample:
    """One LOCAL_POSITION_NED of a vehicle, with the latest attitude and status heard before it."""

    t_s: float
    """Simulated time [s] (``time_boot_ms`` of the message)."""
    position_ned_m: tuple[float, float, float]
    """Position [m, local NED]."""
    velocity_ned_mps: tuple[float, float, float]
    """Velocity the vehicle reports [m/s, local NED]."""
    yaw_rad: float | None
    """Heading [rad, clockwise from north] from the latest ATTITUDE_QUATERNION (None before one)."""
    armed: bool | None
    """From the latest HEARTBEAT (None before one)."""
    custom_mode: int | None
    """HEARTBEAT custom_mode (None before one)."""
    landed_state: int | None
    """EXTENDED_SYS_STATE landed_state (``mavlink.MAV_LANDED_STATE_*``; None before one)."""


@dataclasses.dataclass(frozen=True)
class Motion:
    """How a vehicle moved between two samples."""

    start: Sample
    end: Sample
    texts: tuple[str, ...] = ()
    """STATUSTEXTs the vehicle sent meanwhile (quoted in failure messages)."""

    @property
    def dt_s(self) -> float:
        """Simulated time between the samples [s]."""
        return self.end.t_s - self.start.t_s

    @property
    def displacement_ned_m(self) -> np.ndarray:
        """End minus start position [m, NED]."""
        return np.subtract(self.end.position_ned_m, self.start.position_ned_m)

    @property
    def mean_velocity_ned_mps(self) -> np.ndarray:
        """Displacement over simulated time [m/s, NED]."""
        return self.displacement_ned_m / self.dt_s if self.dt_s > 0 else np.full(3, math.nan)

    def describe(self) -> str:
        """One line: displacement, time window, mean velocity, what the vehicle said."""
        d, v = self.displacement_ned_m, self.mean_velocity_ned_mps
        said = "; vehicle said: " + " | ".join(self.texts[-5:]) if self.texts else ""
        return (f"moved N {d[0]:+.3f} E {d[1]:+.3f} D {d[2]:+.3f} m in {self.dt_s:.2f} s of simulated time "
                f"(t = {self.start.t_s:.2f} → {self.end.t_s:.2f} s), mean velocity N {v[0]:+.2f} E {v[1]:+.2f} "
                f"D {v[2]:+.2f} m/s{said}")

    def assert_velocity(self, expected_ned_mps: Sequence[float], tol_mps: float = 0.1) -> None:
        """Fail unless the mean velocity is ``expected_ned_mps`` within ``tol_mps`` (vector norm)."""
        __tracebackhide__ = True  # pytest: the failure shows the caller's line
        e = np.asarray(expected_ned_mps, dtype=float)
        v = self.mean_velocity_ned_mps
        if not (self.dt_s > 0 and np.linalg.norm(v - e) <= tol_mps):
            raise AssertionError(f"expected velocity N {e[0]:+.2f} E {e[1]:+.2f} D {e[2]:+.2f} m/s "
                                 f"(± {tol_mps:g}), but the vehicle {self.describe()}")

    def assert_still(self, tol_m: float = 0.02) -> None:
        """Fail if the vehicle moved more than ``tol_m`` [m]."""
        __tracebackhide__ = True
        if not np.linalg.norm(self.displacement_ned_m) <= tol_m:
            raise AssertionError(f"expected the vehicle to stay within {tol_m:g} m, but it {self.describe()}")


PROBE_ASKS_HZ: dict[int, float] = {
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 50.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 100.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
}
"""What :class:`TelemetryProbe` asks an ArduPilot vehicle for [Hz]: what a sample holds (position, heading,
landed state), at the rates the plant streamed them unasked before it imitated ArduCopter's zero MAVn_* rates."""
PROBE_ASK_AFTER_S = 1.5
"""Wall seconds without LOCAL_POSITION_NED after which the probe asks (again)."""


class TelemetryProbe:
    """An independent pymavlink listener on one vehicle: its position, velocity and heading in simulated time.

    It connects ``udpout`` to the vehicle's local port (as a second ground station would, so
    the vehicle's own client keeps the offboard port), sends a 1 Hz HEARTBEAT so the vehicle
    keeps it as a destination, and records every LOCAL_POSITION_NED in a background thread.
    An ArduPilot vehicle streams nothing but HEARTBEAT until asked (plant/ardupilot.py): while
    no LOCAL_POSITION_NED comes, the probe asks the link it shares with the vehicle's client for
    :data:`PROBE_ASKS_HZ` (SET_MESSAGE_INTERVAL, once per second), as a ground station would.

    Parameters
    ----------
    endpoint : VehicleEndpoint
        The vehicle.
    source_system : int
        The probe's MAVLink system id (not 0, 245 or 255: those are the clients').
    """

    def __init__(self, endpoint: VehicleEndpoint, source_system: int = 252):
        self.endpoint = endpoint
        self._m = mavutil.mavlink_connection(endpoint.pymavlink_udpout_url, source_system=source_system,
                                             source_component=MAV_COMP_ID_ONBOARD_COMPUTER)
        self._lock = threading.Condition()
        self.samples: list[Sample] = []
        """Every LOCAL_POSITION_NED so far (in arrival order)."""
        self.texts: list[tuple[float, str]] = []
        """(simulated time [s], text) of every STATUSTEXT so far."""
        self._yaw: float | None = None
        self._armed: bool | None = None
        self._mode: int | None = None
        self._landed: int | None = None
        self._t = 0.0
        self._ardupilot = False  # the vehicle's HEARTBEAT says ArduPilot: it streams only what is asked for
        self._last_lpn_wall = -math.inf
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name=f"probe-{endpoint.index}", daemon=True)
        self._thread.start()

    def _heartbeat(self) -> None:
        self._m.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                   mavlink.MAV_STATE_ACTIVE)

    def _loop(self) -> None:
        next_hb = 0.0
        while not self._stop.is_set():
            if time.monotonic() >= next_hb:
                self._heartbeat()
                if self._ardupilot and time.monotonic() - self._last_lpn_wall > PROBE_ASK_AFTER_S:
                    self._ask()
                next_hb = time.monotonic() + 1.0
            msg = self._m.recv_match(blocking=True, timeout=0.1)
            if msg is not None and msg.get_srcSystem() == self.endpoint.sysid:
                self._take(msg)

    def _ask(self) -> None:
        """SET_MESSAGE_INTERVAL for :data:`PROBE_ASKS_HZ` (the answers are not waited for)."""
        for msg_id, hz in PROBE_ASKS_HZ.items():
            self._m.mav.command_long_send(self.endpoint.sysid, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                          msg_id, 1e6 / hz, 0, 0, 0, 0, 0)

    def _take(self, msg) -> None:
        kind = msg.get_type()
        with self._lock:
            if kind == "ATTITUDE_QUATERNION":
                self._yaw = yaw_from_quat(np.array([msg.q1, msg.q2, msg.q3, msg.q4]))
            elif kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
                self._ardupilot = msg.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
                self._armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                self._mode = msg.custom_mode
            elif kind == "EXTENDED_SYS_STATE":
                self._landed = msg.landed_state
            elif kind == "STATUSTEXT":
                self.texts.append((self._t, msg.text))
            elif kind == "LOCAL_POSITION_NED":
                self._last_lpn_wall = time.monotonic()
                self._t = msg.time_boot_ms / 1000.0
                self.samples.append(Sample(self._t, (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz),
                                           self._yaw, self._armed, self._mode, self._landed))
                self._lock.notify_all()

    def _wait(self, cond: Callable[[], bool], wall_s: float, what: Callable[[], str],
              every: Callable[[], None] | None = None, period_s: float = 0.1) -> None:
        __tracebackhide__ = True
        deadline = time.monotonic() + wall_s
        next_call = time.monotonic()
        while True:
            if every is not None and time.monotonic() >= next_call:
                every()
                next_call = time.monotonic() + period_s
            with self._lock:
                if cond():
                    return
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"vehicle {self.endpoint.index} ({self.endpoint.pymavlink_udpout_url}): "
                                         f"{what()} (waited {wall_s:g} s of wall time)")
                self._lock.wait(min(left, period_s if every is not None else 0.2))

    def latest(self, wall_s: float = 10.0) -> Sample:
        """The newest sample (waits up to ``wall_s`` for a first one)."""
        self._wait(lambda: bool(self.samples), wall_s, lambda: "no LOCAL_POSITION_NED heard")
        with self._lock:
            return self.samples[-1]

    def wait_sim(self, seconds: float, wall_s: float | None = None, every: Callable[[], None] | None = None,
                 period_s: float = 0.1) -> Sample:
        """Wait until simulated time has advanced ``seconds`` past the newest sample; the sample then.

        Parameters
        ----------
        seconds : float
            Simulated time to wait [s].
        wall_s : float, optional
            Bound on the wall time (default 10 s + 3 × ``seconds``): a frozen clock fails with
            the time it stood at and what the vehicle said.
        every : callable, optional
            Called about every ``period_s`` wall seconds while waiting (keep a setpoint stream
            going, e.g. ``lambda: mav.set_position_target_local_ned_send(...)``).
        period_s : float
            Period of ``every`` [s, wall].
        """
        t0 = self.latest().t_s
        bound = 10.0 + 3.0 * seconds if wall_s is None else wall_s

        def frozen() -> str:
            said = " | ".join(t for _, t in self.texts[-5:])
            return (f"simulated time did not advance by {seconds:g} s: it stood at t = {self.samples[-1].t_s:.3f} s "
                    f"(started at {t0:.3f} s)" + (f"; vehicle said: {said}" if said else ""))

        self._wait(lambda: self.samples[-1].t_s >= t0 + seconds - 1e-9, bound, frozen, every, period_s)
        with self._lock:
            return self.samples[-1]

    def wait_for(self, cond: Callable[[Sample], bool], what: str, wall_s: float = 20.0,
                 every: Callable[[], None] | None = None, period_s: float = 0.5) -> Sample:
        """The first new sample for which ``cond(sample)`` is true (``what`` names it in the failure).

        ``every`` is called about every ``period_s`` wall seconds while waiting (repeat a
        command until it shows, e.g. a mode change).
        """
        start = len(self.samples)

        def seen() -> bool:
            return any(cond(x) for x in self.samples[start:])

        def came() -> str:
            last = self.samples[-1] if self.samples else None
            said = " | ".join(t for _, t in self.texts[-5:])
            return f"expected {what}, but the last sample was {last}" + (f"; vehicle said: {said}" if said else "")

        self._wait(seen, wall_s, came, every, period_s)
        with self._lock:
            return next(x for x in self.samples[start:] if cond(x))

    def motion(self, start: Sample, end: Sample | None = None) -> Motion:
        """How the vehicle moved from ``start`` to ``end`` (default: the newest sample)."""
        end = end or self.latest()
        with self._lock:
            texts = tuple(t for ts, t in self.texts if start.t_s - 1e-9 <= ts <= end.t_s + 1e-9)
        return Motion(start, end, texts)

    def status_texts(self) -> list[str]:
        """Every STATUSTEXT heard so far."""
        with self._lock:
            return [t for _, t in self.texts]

    def close(self) -> None:
        """Stop listening."""
        self._stop.set()
        self._thread.join(2.0)
        self._m.close()


# ---------------------------------------------------------------------- a running plant


@dataclasses.dataclass
class RunningPlant:
    """A started plant: its vehicles, records, events and probes (see :func:`start_plant`)."""

    process: PlantProcess
    """The plant subprocess."""
    scenario: Path
    """The (private-port) scenario file it runs."""
    n: int
    """Number of vehicles."""
    dialect: str
    """'px4' or 'ardupilot'."""
    clock: str
    """The ``clock`` it was started with (:data:`CLOCKS`)."""
    vehicles: list[VehicleEndpoint]
    """One endpoint per vehicle, by index."""
    records: Path
    """Directory with plant.log, plant.events.jsonl, truth.csv, vehicle{i}.tlog, plant_stats.json."""
    _probes: list[TelemetryProbe] = dataclasses.field(default_factory=list, repr=False)

    def probe(self, index: int) -> TelemetryProbe:
        """A :class:`TelemetryProbe` on vehicle ``index`` (closed with the plant)."""
        p = TelemetryProbe(self.vehicles[index])
        self._probes.append(p)
        return p

    def events(self, name: str | None = None) -> list[dict[str, Any]]:
        """The plant's events so far (all, or those named ``name``)."""
        ev = self.process.events()
        return [e for e in ev if name is None or e["event"] == name]

    def wait_event(self, name: str, wall_s: float = 30.0, **match: Any) -> dict[str, Any]:
        """The first event ``name`` whose fields equal ``match``; fails after ``wall_s`` with what came."""
        __tracebackhide__ = True
        return self.process.wait_event(name, wall_s, **match)

    @property
    def alive(self) -> bool:
        """True while the plant process runs."""
        return self.process.proc.poll() is None

    def stop(self) -> int | None:
        """Close the probes, stop the plant (SIGTERM, wait); its exit status. Records stay."""
        for p in self._probes:
            p.close()
        self._probes.clear()
        return self.process.stop()


def start_plant(records: Path, scenario: Path | str | None = None, *, n: int | None = None,
                dialect: str | None = None, clock: str = "realtime", duration_s: float | None = None,
                speed: float | None = None, args: Sequence[str] = (), start_timeout_s: float = 60.0,
                **scenario_options: Any) -> RunningPlant:
    """Start ``loadshare plant`` on free loopback ports and wait until it serves.

    Parameters
    ----------
    records : path
        Directory for the plant's records (created): ``plant.log``, ``plant.events.jsonl``,
        ``truth.csv``, ``vehicle{i}.tlog``, ``plant_stats.json`` and the scenario copy.
    scenario : path, optional
        Scenario file; it is copied with private ports (and no GCS stream). None: a small
        generated scenario (:func:`write_scenario`, payload present unless
        ``present=False``), ``n`` vehicles (default 3).
    n : int, optional
        Number of vehicles (``--n``; default the scenario's).
    dialect : str, optional
        'px4' or 'ardupilot' (``--dialect``; default the scenario's).
    clock : str
        'realtime' (``--realtime``), 'lockstep' (``--lockstep``) or 'default' (no option).
    duration_s : float, optional
        ``--duration`` (simulated seconds of the experiment once it starts).
    speed : float, optional
        ``--speed`` (real-time pace factor).
    args : sequence of str
        More plant options.
    start_timeout_s : float
        Wall-clock bound for the plant to bind its sockets (its ``start`` event).
    **scenario_options
        For the generated scenario: ``present``, ``attitude``, ``rate_hz``, ``extra``.

    Returns
    -------
    RunningPlant
    """
    if clock not in CLOCKS:
        raise ValueError(f"clock {clock!r} is not one of {CLOCKS}")
    records = Path(records)
    records.mkdir(parents=True, exist_ok=True)
    if scenario is None:
        path, _, _ = write_scenario(records / "scenario.toml", n=n or 3, dialect=dialect or "px4",
                                    duration_s=duration_s or 600.0, **scenario_options)
    else:
        if scenario_options:
            raise TypeError(f"options {sorted(scenario_options)} apply to the generated scenario only")
        path = isolated_scenario(Path(scenario), records, n=n)
    options = PlantOptions(path, clock, records, events_path(records, "plant"), Overrides(n=n, duration_s=duration_s),
                           speed=speed, dialect=dialect, extra=tuple(args))
    proc = PlantProcess(options, log_path=records / "plant.log")
    try:
        start = proc.wait_event("start", start_timeout_s)
    except AssertionError:
        proc.stop()
        raise
    n = int(start["n"])
    return RunningPlant(proc, path, n, str(start["dialect"]), clock, _endpoints(path, n), records)


def _endpoints(scenario: Path, n: int) -> list[VehicleEndpoint]:
    """The vehicles' endpoints from the scenario file's port layout (scaled to ``n``)."""
    sc = load_scenario(scenario).with_n(n)
    lay = layout(sc)
    return [VehicleEndpoint(i, i + 1, sc.network.host, lay.offboard_port(i), lay.local_port(i)) for i in range(n)]


# ---------------------------------------------------------------------- fixtures


@pytest.fixture
def loadshare_plant(tmp_path: Path) -> Iterator[Callable[..., RunningPlant]]:
    """Factory: ``loadshare_plant(scenario=None, *, n, dialect, clock="realtime", …) -> RunningPlant``.

    Takes the arguments of :func:`start_plant` (but ``records``: each plant of the test gets
    ``tmp_path/plant``, ``plant-1``, …). Every plant started is stopped at teardown, its
    records kept; a plant that exited with an error during the test fails the test's
    teardown with its log tail.
    """
    started: list[RunningPlant] = []

    def start(scenario: Path | str | None = None, **kwargs: Any) -> RunningPlant:
        records = tmp_path / ("plant" if not started else f"plant-{len(started)}")
        plant = start_plant(records, scenario, **kwargs)
        started.append(plant)
        return plant

    yield start
    problems = []
    for plant in started:
        died = plant.process.proc.poll()
        plant.stop()
        if died not in (None, 0):
            problems.append(f"the plant ({plant.records}) exited with status {died} during the test; log tail:\n"
                            f"{plant.process.log_tail()}")
    if problems:
        pytest.fail("\n".join(problems), pytrace=False)


# ---------------------------------------------------------------------- --cpu-report


def pytest_addoption(parser):
    parser.addoption("--cpu-report", metavar="FILE", type=Path, default=None,
                     help="(give it as --cpu-report=FILE) write each test's CPU (its worker's and its processes') and process starts to FILE as "
                          "JSON lines and print the top 30 (loadshare.tools.cpu_report)")


def pytest_configure(config):
    path = config.getoption("--cpu-report", None)
    if path is not None:
        config.pluginmanager.register(CpuReport(path.resolve(), config), "loadshare-cpu-report")
