"""Helpers for tests of the plant process: temporary scenarios, a plant subprocess, pymavlink clients.

Used by ``tests/test_plant_*.py``; real processes and real UDP on loopback.
"""

from __future__ import annotations

import os
import random
import select
import socket
import subprocess
import sys
import time
import tomllib
from pathlib import Path

from loadshare.bridge.mav import mavutil

__all__ = ["write_scenario", "PlantProcess", "Client", "Driver", "free_port_block", "isolated_scenario", "SCENARIOS"]



def free_port_block(count: int, lo: int = 24000, hi: int = 30000, tcp: bool = False) -> int:
    """A base port such that ``count`` consecutive UDP (and with ``tcp``, TCP) ports are free on 127.0.0.1 (best effort)."""
    rng = random.Random(os.getpid() ^ int(time.time() * 1e6))
    kinds = (socket.SOCK_DGRAM, socket.SOCK_STREAM) if tcp else (socket.SOCK_DGRAM,)
    for _ in range(200):
        base = rng.randrange(lo, hi - count)
        socks = []
        try:
            for p in range(base, base + count):
                for kind in kinds:
                    s = socket.socket(socket.AF_INET, kind)
                    socks.append(s)
                    s.bind(("127.0.0.1", p))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free port block")


def write_scenario(
    path: Path,
    n: int = 3,
    dialect: str = "px4",
    present: bool = True,
    attitude: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0),
    duration_s: float = 30.0,
    rate_hz: float = 100.0,
    extra: str = "",
) -> tuple[Path, int, int]:
    """Write a small scenario with free ports. Returns (path, offboard_base, local_base)."""
    base = free_port_block(2 * n + 2)
    off, loc = base, base + n + 1
    text = f"""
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
gcs_port = 0
dialect = "{dialect}"
{extra}
"""
    path.write_text(text)
    return path, off, loc


class PlantProcess:
    """``loadshare plant`` as a subprocess; always ``stop()`` it (fixtures do)."""

    def __init__(self, scenario: Path, *args: str, log_path: Path | None = None):
        self.log_path = log_path
        self._log = open(log_path, "wb") if log_path else subprocess.DEVNULL
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "loadshare.tools.cli", "plant", str(scenario), *args],
            stdout=subprocess.DEVNULL,
            stderr=self._log,
        )

    def wait(self, timeout: float) -> int:
        return self.proc.wait(timeout)

    def stop(self) -> int | None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        if self._log is not subprocess.DEVNULL:
            self._log.close()
        return self.proc.returncode

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path else ""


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

    def heartbeat(self, timeout: float = 20.0, ready: bool = True):
        """The vehicle's HEARTBEAT; with ``ready``, the first one after its boot, once its position
        estimate is ready (GPS_RAW_INT 3D fix), as a real client waits for a booting autopilot."""
        deadline = time.monotonic() + timeout
        cond = (lambda h: h.system_status >= mavutil.mavlink.MAV_STATE_STANDBY) if ready else None
        hb = self.recv(["HEARTBEAT"], timeout, cond=cond)
        if hb is None:
            raise TimeoutError(f"no heartbeat on port {self.port}")
        self.m.target_system, self.m.target_component = hb.get_srcSystem(), 1
        if ready:
            fix = self.recv(["GPS_RAW_INT"], deadline - time.monotonic(),
                            cond=lambda g: g.fix_type >= mavutil.mavlink.GPS_FIX_TYPE_3D_FIX)
            if fix is None:
                raise TimeoutError(f"vehicle on port {self.port} not ready")
        return hb

    def command(self, cmd: int, *params: float, timeout: float = 5.0, target=None, use_int: bool = False):
        """Send COMMAND_LONG (or COMMAND_INT) and return its COMMAND_ACK (or None)."""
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
            ack = c.command(176, 1, 6, 0) if self.dialect == "px4" else c.command(176, 1, 4)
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


def isolated_scenario(src: Path, dst_dir: Path, **overrides: str) -> Path:
    """Copy a scenario file and give it a private block of ports (UDP vehicles, TCP Zenoh, no GCS).

    ``overrides``: extra ``key = value`` lines (TOML literals) for [network].
    """
    n = tomllib.loads(src.read_text())["formation"]["n"]
    n = max(n, 16)
    base = free_port_block(3 * n + 3, lo=30000, hi=60000, tcp=True)
    lines = [
        "",
        "[network]",
        f"offboard_base_port = {base}",
        f"local_base_port = {base + n + 1}",
        f"zenoh_base_port = {base + 2 * n + 2}",
        "gcs_port = 0",
    ] + [f"{k} = {v}" for k, v in overrides.items()]
    dst = dst_dir / src.name
    dst.write_text(src.read_text() + "\n".join(lines) + "\n")
    return dst
