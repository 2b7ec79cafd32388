"""MAVSDK (4.x Python binding) driven one command at a time from a test, in its own process.

``python tests/mavsdk_driver.py URL`` connects to one vehicle, then reads JSON commands from
stdin, one per line, and answers each with one JSON line on stdout:
``{"ok": true, ...}`` or ``{"ok": false, "error": "..."}``. A separate process so a stuck
client cannot hang the test (:class:`MavsdkDriver` kills it on timeout).

Commands (``{"do": NAME, ...}``): ``connect`` {timeout_s} -> sysid; ``status`` -> armed,
in_air, flight_mode, heading_deg, position_ned, velocity_ned; ``arm`` {timeout_s} (retried while
refused) -> attempts; ``takeoff``;
``offboard_start`` (zero NED velocity first, as MAVSDK requires); ``velocity_ned`` {n, e, d}
(yaw held at the current heading); ``velocity_body`` {f, r, d}; ``offboard_stop``; ``quit``.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.action import ActionError
from mavsdk.plugins.offboard import VelocityBodyYawspeed, VelocityNedYaw

__all__ = ["MavsdkDriver"]


class MavsdkDriver:
    """Test side: starts this file as a subprocess and sends it commands.

    Parameters
    ----------
    url : str
        MAVSDK connection URL of the vehicle (``VehicleEndpoint.mavsdk_url``).
    log_path : path
        The driver's stderr (MAVSDK's own log).
    """

    def __init__(self, url: str, log_path: Path):
        self.log_path = log_path
        self._log = open(log_path, "w")
        self.proc = subprocess.Popen([sys.executable, __file__, url], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=self._log, text=True, bufsize=1)

    def do(self, command: str, wait_s: float = 30.0, **fields: Any) -> dict[str, Any]:
        """Send one command (``fields`` go with it); its answer within ``wait_s`` (fails the test with the error)."""
        __tracebackhide__ = True
        self.proc.stdin.write(json.dumps({"do": command, **fields}) + "\n")
        self.proc.stdin.flush()
        box: list[str] = []

        def read() -> None:
            box.append(self.proc.stdout.readline())

        t = threading.Thread(target=read, daemon=True)
        t.start()
        t.join(wait_s)
        if not box or not box[0]:
            self.close()
            raise AssertionError(f"MAVSDK did not answer {command!r} within {wait_s:g} s; its log:\n"
                                 + self.log_path.read_text(errors="replace")[-2000:])
        answer = json.loads(box[0])
        if not answer.get("ok"):
            raise AssertionError(f"MAVSDK {command!r} failed: {answer.get('error')}")
        return answer

    def close(self) -> None:
        """Quit (kill if it does not)."""
        if self.proc.poll() is None:
            try:
                self.proc.stdin.write(json.dumps({"do": "quit"}) + "\n")
                self.proc.stdin.flush()
                self.proc.wait(5)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait()
        self._log.close()


# ---------------------------------------------------------------------- the driver process


async def _first(gen, timeout_s: float = 10.0):
    async def one():
        async for x in gen:
            return x

    return await asyncio.wait_for(one(), timeout_s)


async def _serve(url: str) -> None:
    loop = asyncio.get_running_loop()
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as mavsdk:
        await mavsdk.add_any_connection(url)
        system = tel = act = off = None
        while True:
            line = await loop.run_in_executor(None, sys.stdin.readline)
            if not line:
                return
            cmd = json.loads(line)
            do = cmd["do"]
            out: dict[str, Any] = {"ok": True}
            try:
                if do == "quit":
                    print(json.dumps(out), flush=True)
                    return
                if do == "connect":
                    system = await mavsdk.first_autopilot(timeout_s=float(cmd.get("timeout_s", 20.0)))
                    if system is None:
                        raise RuntimeError(f"no autopilot heard on {url}")
                    tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
                    out["sysid"] = await system.get_system_id()
                elif do == "status":
                    e = await _first(tel.subscribe_attitude_euler())
                    pv = await _first(tel.subscribe_position_velocity_ned())
                    out.update(armed=await _first(tel.subscribe_armed()), in_air=await _first(tel.subscribe_in_air()),
                               flight_mode=(await _first(tel.subscribe_flight_mode())).name,
                               heading_deg=e.yaw_deg,
                               position_ned=[pv.position.north_m, pv.position.east_m, pv.position.down_m],
                               velocity_ned=[pv.velocity.north_m_s, pv.velocity.east_m_s, pv.velocity.down_m_s])
                elif do == "arm":  # retried while refused (a booting autopilot refuses until it is ready)
                    deadline = loop.time() + float(cmd.get("timeout_s", 60.0))
                    out["attempts"] = 0
                    while True:
                        out["attempts"] += 1
                        try:
                            await act.arm()
                            break
                        except ActionError:  # refused: try again until the deadline
                            if loop.time() > deadline:
                                raise
                            await asyncio.sleep(1.0)
                elif do == "takeoff":
                    await act.takeoff()
                elif do == "offboard_start":
                    yaw = (await _first(tel.subscribe_attitude_euler())).yaw_deg
                    await off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, yaw))
                    await off.start()
                    out["active"] = await off.is_active()
                elif do == "velocity_ned":
                    yaw = (await _first(tel.subscribe_attitude_euler())).yaw_deg
                    await off.set_velocity_ned(VelocityNedYaw(cmd["n"], cmd["e"], cmd["d"], yaw))
                elif do == "velocity_body":
                    await off.set_velocity_body(VelocityBodyYawspeed(cmd["f"], cmd["r"], cmd["d"], 0.0))
                elif do == "offboard_stop":
                    await off.stop()
                else:
                    raise ValueError(f"unknown command {do!r}")
            except Exception as exc:  # noqa: BLE001 - every failure goes back to the test as its answer
                out = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
            print(json.dumps(out), flush=True)


if __name__ == "__main__":
    asyncio.run(_serve(sys.argv[1]))
