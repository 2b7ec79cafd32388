"""Start N real autopilot SITL instances (ArduCopter or PX4 SIH) laid out as loadshare expects.

Used by the opt-in test ``tests/test_real_autopilots.py`` and by hand::

    python tests/real_sitl.py arducopter /path/to/build/sitl/bin/arducopter --n 3
    python tests/real_sitl.py px4 /path/to/build/px4_sitl_default --n 3

Instance i talks MAVLink to ``udpin:127.0.0.1:14540+i`` (the agent's default URL for id i,
PX4's offboard port layout); system id i + 1. A second, independent link per instance is
used to watch the vehicle without going through the agent:

* ArduCopter: SERIAL1, TCP ``127.0.0.1:5762+10·i`` (MAVLink 2);
* PX4: the GCS link, which every instance sends to UDP 14550 (one listener sees all).

See docs/real-autopilots.md for how to build the binaries and what happens from boot to
formation. Nothing here is used by the default test suite.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from loadshare.bridge.mav import mavlink, mavutil
from loadshare.bridge.scenario import load_scenario

__all__ = ["SitlSwarm", "Watcher", "VehicleTrack", "start_arducopter", "start_px4", "stop_all"]

OFFBOARD_BASE_PORT = 14540
PX4_GCS_PORT = 14550
SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "free-formation.toml"


def home_of(scenario: Path = SCENARIO) -> tuple[float, float, float]:
    """(lat [deg], lon [deg], alt [m AMSL]) every instance starts at: the scenario's reference point."""
    ag = load_scenario(scenario).agent
    return ag.reference_lat_deg, ag.reference_lon_deg, ag.reference_alt_m


def _arducopter_tree(binary: Path) -> Path:
    """ArduPilot source tree of ``<tree>/build/sitl/bin/arducopter`` (defaults files live there)."""
    tree = binary.resolve().parents[3]
    if not (tree / "Tools" / "autotest" / "default_params" / "copter.parm").exists():
        raise FileNotFoundError(f"{binary}: no Tools/autotest/default_params/copter.parm in {tree}")
    return tree


def _px4_build(build: Path) -> Path:
    """PX4 build folder (holding bin/px4 and etc/) from the folder or the px4 binary."""
    build = build.resolve()
    if build.is_file():
        build = build.parent.parent
    if not (build / "bin" / "px4").exists() or not (build / "etc").is_dir():
        raise FileNotFoundError(f"{build}: not a PX4 SITL build folder (bin/px4 and etc/ expected)")
    return build


def _preexec() -> None:
    """Own process group, and die with the parent (ArduCopter dies at start-up without one)."""
    os.setsid()
    with contextlib.suppress(OSError):
        import ctypes  # noqa: PLC0415 - Linux only, needed in the child alone

        ctypes.CDLL("libc.so.6").prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def start_arducopter(binary: Path, i: int, workdir: Path, log, home: tuple[float, float, float]) -> subprocess.Popen:
    """Start ArduCopter SITL instance ``i`` (sysid i + 1) sending to 127.0.0.1:14540+i."""
    tree = _arducopter_tree(binary)
    workdir.mkdir(parents=True, exist_ok=True)
    sysid_file = workdir / "sysid.parm"
    sysid_file.write_text(f"MAV_SYSID {i + 1}\nSYSID_THISMAV {i + 1}\n")
    defaults = f"{tree / 'Tools/autotest/default_params/copter.parm'},{sysid_file}"
    argv = [str(binary), "-I", str(i), "-w", "--model", "+", "--speedup", "1", "--defaults", defaults,
            "--serial0", f"udpclient:127.0.0.1:{OFFBOARD_BASE_PORT + i}",
            "--home", f"{home[0]},{home[1]},{home[2]:g},0"]
    return subprocess.Popen(argv, cwd=workdir, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                            preexec_fn=_preexec)


def start_px4(build: Path, i: int, workdir: Path, log, home: tuple[float, float, float]) -> subprocess.Popen:
    """Start PX4 SITL (SIH quadrotor) instance ``i``; PX4 numbers its system id i + 1 itself."""
    build = _px4_build(build)
    workdir.mkdir(parents=True, exist_ok=True)
    # IMU_GYRO_CAL_EN=0: avoids an occasional loss of all simulated sensors right after arming
    env = dict(os.environ, PX4_SIM_MODEL="sihsim_quadx", PX4_HOME_LAT=str(home[0]), PX4_HOME_LON=str(home[1]),
               PX4_HOME_ALT=str(home[2]), PX4_PARAM_IMU_GYRO_CAL_EN="0")
    argv = [str(build / "bin" / "px4"), "-i", str(i), "-d", "-w", str(workdir), str(build / "etc")]
    return subprocess.Popen(argv, cwd=workdir, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                            env=env, preexec_fn=_preexec)


@dataclass
class VehicleTrack:
    """What the watcher saw of one vehicle, times in seconds since the swarm started."""

    sysid: int
    first_heartbeat_s: float | None = None
    armed_s: float | None = None
    airborne_s: float | None = None
    """First time relative altitude exceeded 2 m."""
    custom_mode: int | None = None
    armed: bool = False
    lat_deg: float | None = None
    lon_deg: float | None = None
    relative_alt_m: float | None = None
    position_wall: float = 0.0
    truth_lat_deg: float | None = None
    """The simulator's ground truth (PX4 SIH: HIL_STATE_QUATERNION; ArduCopter SITL: SIMSTATE) [deg]."""
    truth_lon_deg: float | None = None
    modes: list[tuple[float, int]] = field(default_factory=list)
    """(time, custom_mode) at every mode change seen."""


class Watcher:
    """Independent MAVLink listener: positions and states of every vehicle from the autopilots' own links."""

    def __init__(self, autopilot: str, n: int, t0: float):
        self.autopilot, self.n, self.t0 = autopilot, n, t0
        self.tracks = {i + 1: VehicleTrack(i + 1) for i in range(n)}
        self.conns: list = []
        self._pending_tcp = list(range(n)) if autopilot == "arducopter" else []
        if autopilot == "px4":
            self.conns.append(mavutil.mavlink_connection(f"udpin:127.0.0.1:{PX4_GCS_PORT}", source_system=245))

    def _connect_tcp(self) -> None:
        """ArduCopter: open SERIAL1 (TCP) of every instance once it listens; ask for GLOBAL_POSITION_INT."""
        for i in list(self._pending_tcp):
            try:
                c = mavutil.mavlink_connection(f"tcp:127.0.0.1:{5762 + 10 * i}", source_system=245,
                                               autoreconnect=False, retries=0)
            except OSError:
                continue
            self._pending_tcp.remove(i)
            self.conns.append(c)

    def _request_streams(self, conn, sysid: int) -> None:
        """GLOBAL_POSITION_INT (the estimate) and the simulator's ground truth at 5 Hz on this link
        (ArduCopter's SERIAL1 streams little by default)."""
        truth = (mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION if self.autopilot == "px4"
                 else mavlink.MAVLINK_MSG_ID_SIMSTATE)
        for msg_id in (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, truth):
            conn.mav.command_long_send(sysid, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 1e6 / 5.0,
                                       0, 0, 0, 0, 0)

    def poll(self, seconds: float) -> None:
        """Read everything for ``seconds``."""
        end = time.monotonic() + seconds
        if self._pending_tcp:
            self._connect_tcp()
        while time.monotonic() < end:
            got = False
            for c in self.conns:
                try:
                    m = c.recv_match(blocking=False)
                except (OSError, ConnectionError):
                    continue
                if m is None:
                    continue
                got = True
                self._handle(c, m)
            if not got:
                time.sleep(0.01)

    def _handle(self, conn, m) -> None:
        tr = self.tracks.get(m.get_srcSystem())
        if tr is None or m.get_srcComponent() != 1:
            return
        now = time.monotonic() - self.t0
        kind = m.get_type()
        if kind == "HEARTBEAT" and m.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
            if tr.first_heartbeat_s is None:
                tr.first_heartbeat_s = now
                self._request_streams(conn, tr.sysid)
            tr.armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            if tr.armed and tr.armed_s is None:
                tr.armed_s = now
            if m.custom_mode != tr.custom_mode:
                tr.modes.append((now, int(m.custom_mode)))
                tr.custom_mode = int(m.custom_mode)
        elif kind == "GLOBAL_POSITION_INT":
            tr.lat_deg, tr.lon_deg, tr.relative_alt_m = m.lat * 1e-7, m.lon * 1e-7, m.relative_alt * 1e-3
            tr.position_wall = now
            if tr.relative_alt_m > 2.0 and tr.airborne_s is None:
                tr.airborne_s = now
        elif kind == "HIL_STATE_QUATERNION":
            tr.truth_lat_deg, tr.truth_lon_deg = m.lat * 1e-7, m.lon * 1e-7
        elif kind == "SIMSTATE":
            tr.truth_lat_deg, tr.truth_lon_deg = m.lat * 1e-7, m.lng * 1e-7

    def pair_distances_m(self, truth: bool = False) -> list[float] | None:
        """Horizontal distances [m] of every pair from GLOBAL_POSITION_INT (the autopilots' estimates) or,
        with ``truth``, from the simulator's ground truth; None until all reported."""
        pts = []
        for tr in self.tracks.values():
            lat, lon = (tr.truth_lat_deg, tr.truth_lon_deg) if truth else (tr.lat_deg, tr.lon_deg)
            if lat is None:
                return None
            pts.append((lat, lon))
        out = []
        for a in range(len(pts)):
            for b in range(a + 1, len(pts)):
                (la, lo), (lb, lob) = pts[a], pts[b]
                dn = math.radians(lb - la) * 6378137.0
                de = math.radians(lob - lo) * 6378137.0 * math.cos(math.radians((la + lb) / 2))
                out.append(math.hypot(dn, de))
        return out

    def estimate_errors_m(self) -> list[float] | None:
        """Horizontal distance [m] of every vehicle's estimate (GLOBAL_POSITION_INT) from its ground truth,
        None until all reported both."""
        out = []
        for tr in self.tracks.values():
            if tr.lat_deg is None or tr.truth_lat_deg is None:
                return None
            dn = math.radians(tr.lat_deg - tr.truth_lat_deg) * 6378137.0
            de = math.radians(tr.lon_deg - tr.truth_lon_deg) * 6378137.0 * math.cos(math.radians(tr.lat_deg))
            out.append(math.hypot(dn, de))
        return out

    def close(self) -> None:
        for c in self.conns:
            with contextlib.suppress(OSError):
                c.close()


def stop_all(procs: list[subprocess.Popen]) -> None:
    """SIGTERM every instance started here (its process group), SIGKILL what is left after 5 s."""
    for p in procs:
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGTERM)
    for p in procs:
        try:
            p.wait(5)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait()


class SitlSwarm:
    """N real SITL instances in their own working folders; a context manager that stops them all."""

    def __init__(self, autopilot: str, binary: Path, n: int, workdir: Path, home: tuple[float, float, float] | None = None):
        if autopilot not in ("arducopter", "px4"):
            raise ValueError(f"unknown autopilot {autopilot!r} (arducopter or px4)")
        self.autopilot, self.binary, self.n, self.workdir = autopilot, Path(binary), n, Path(workdir)
        self.home = home or home_of()
        self.procs: list[subprocess.Popen] = []
        self.logs: list = []
        self.t0 = 0.0

    def start(self) -> None:
        """Start every instance now."""
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.t0 = time.monotonic()
        start = start_arducopter if self.autopilot == "arducopter" else start_px4
        for i in range(self.n):
            log = open(self.workdir / f"{self.autopilot}{i}.log", "w")
            self.logs.append(log)
            self.procs.append(start(self.binary, i, self.workdir / f"{self.autopilot}{i}", log, self.home))

    def stop(self) -> None:
        """SIGTERM every instance (its process group), SIGKILL what is left after 5 s."""
        stop_all(self.procs)
        for log in self.logs:
            log.close()

    def __enter__(self) -> SitlSwarm:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def main(argv: list[str] | None = None) -> int:
    """Start N instances and keep them running until Ctrl-C, printing what the watcher sees."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("autopilot", choices=("arducopter", "px4"))
    p.add_argument("binary", type=Path, help="arducopter binary, or the PX4 build folder / px4 binary")
    p.add_argument("--n", type=int, default=3)
    p.add_argument("--workdir", type=Path, default=Path("/tmp/loadshare-sitl"))
    args = p.parse_args(argv)
    with SitlSwarm(args.autopilot, args.binary, args.n, args.workdir) as sw:
        w = Watcher(args.autopilot, args.n, sw.t0)
        try:
            while True:
                w.poll(2.0)
                states = " ".join(f"{s}:{'A' if t.armed else '-'}{t.custom_mode}@{(t.relative_alt_m or 0):.1f}m"
                                  for s, t in w.tracks.items())
                d = w.pair_distances_m()
                sys.stderr.write(f"[{time.monotonic() - sw.t0:6.1f} s] {states} pairs {d and [round(x, 2) for x in d]}\n")
        except KeyboardInterrupt:
            pass
        finally:
            w.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
