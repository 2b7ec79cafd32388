"""Standard clients fly one vehicle of an 8-vehicle paper-nominal plant while the others stay idle (issue 11).

* plain pymavlink in the ArduPilot dialect: GUIDED, arm (take off if landed),
  SET_POSITION_TARGET_LOCAL_NED velocities in MAV_FRAME_LOCAL_NED (north, east),
  MAV_FRAME_BODY_OFFSET_NED (forward) and MAV_FRAME_BODY_NED (right), re-sent at 10 Hz as
  ArduPilot wants them, in real time and in lockstep;
* MAVProxy driven through its stdin (``mode GUIDED``, ``arm throttle``, ``velocity x y z``),
  with the plant's default clock;
* the example of docs/testing-your-stack.md, run as a user would (the plugin found through
  its entry point).

The plants come from the public testing API; motion is measured in simulated time from the
plant's telemetry by an independent pymavlink probe. The AMs head east so that body frames
cannot pass for NED.
"""

from __future__ import annotations

import math
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
from plant_helpers import EAST, ROOT, SCENARIOS, fly_leg, with_initial_attitude

from loadshare.bridge.autopilots import CopterMode
from loadshare.bridge.mav import VELOCITY_TYPE_MASK, mavlink, mavutil
from loadshare.tools.pytest_plugin import body_to_ned

pytestmark = pytest.mark.integration

#: velocity only, yaw and yaw rate ignored: ArduPilot's documented "use velocity" mask (3527)
VELOCITY_ONLY = VELOCITY_TYPE_MASK | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE


def _plant(loadshare_plant, tmp_path, clock: str):
    scenario = with_initial_attitude(SCENARIOS / "paper-nominal.toml", tmp_path, EAST)
    plant = loadshare_plant(scenario, dialect="ardupilot", clock=clock, duration_s=600)
    assert plant.n == 8 and plant.dialect == "ardupilot"
    return plant


def _airborne(probe, command, wall_s: float = 40.0) -> None:
    """Take off (``command()`` sends it) if the vehicle reports it is on the ground."""
    landed = probe.wait_for(lambda s: s.landed_state is not None, "an EXTENDED_SYS_STATE").landed_state
    if landed != mavlink.MAV_LANDED_STATE_IN_AIR:
        probe.wait_for(lambda s: s.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR, "IN_AIR after NAV_TAKEOFF",
                       wall_s=wall_s, every=command, period_s=2.0)


@pytest.mark.parametrize("clock", ["realtime", "lockstep"])
def test_pymavlink_flies_an_ardupilot_vehicle_in_guided_in_ned_and_body_frames(loadshare_plant, tmp_path, clock):
    plant = _plant(loadshare_plant, tmp_path, clock)
    flown, idle = 1, 5
    probe, still = plant.probe(flown), plant.probe(idle)
    idle_start = still.latest()
    m = mavutil.mavlink_connection(plant.vehicles[flown].pymavlink_url, source_system=255, source_component=190)
    try:
        hb = m.wait_heartbeat(timeout=20)
        assert hb is not None and m.target_system == flown + 1
        assert hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA

        def drain() -> None:
            while m.recv_match(blocking=False) is not None:
                pass

        def guided() -> None:
            m.set_mode("GUIDED")
            drain()

        def arm() -> None:
            m.arducopter_arm()
            drain()

        probe.wait_for(lambda s: s.custom_mode == CopterMode.GUIDED, "GUIDED", wall_s=40, every=guided, period_s=2.0)
        # re-sent while refused: a booting ArduPilot refuses to arm until its EKF is ready
        probe.wait_for(lambda s: s.armed, "armed in GUIDED", wall_s=60, every=arm, period_s=2.0)
        _airborne(probe, lambda: (m.mav.command_long_send(m.target_system, m.target_component,
                                                          mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 5.0),
                                  drain()))
        yaw = probe.latest().yaw_rad
        assert yaw == pytest.approx(math.pi / 2, abs=0.01)  # east
        legs = [(mavlink.MAV_FRAME_LOCAL_NED, (1.0, 0.0, 0.0), (1.0, 0.0, 0.0)),
                (mavlink.MAV_FRAME_LOCAL_NED, (0.0, 1.0, 0.0), (0.0, 1.0, 0.0)),
                (mavlink.MAV_FRAME_BODY_OFFSET_NED, (1.0, 0.0, 0.0), tuple(body_to_ned(1.0, 0.0, 0.0, yaw))),
                (mavlink.MAV_FRAME_BODY_NED, (0.0, 1.0, 0.0), tuple(body_to_ned(0.0, 1.0, 0.0, yaw)))]
        for frame, (vx, vy, vz), expected in legs:
            def send(frame=frame, vx=vx, vy=vy, vz=vz) -> None:
                # stamped with the client's own clock, as MAVSDK and MAVProxy do (a constant 0 cannot be
                # told from a lockstep client answering the held stamp 0: plant/clock.py)
                stamp = int(time.monotonic() * 1000) & 0xFFFFFFFF
                m.mav.set_position_target_local_ned_send(stamp, m.target_system, m.target_component, frame, VELOCITY_ONLY,
                                                         0, 0, 0, vx, vy, vz, 0, 0, 0, 0, 0)
                drain()

            fly_leg(probe, expected, every=send)
    finally:
        m.close()
    still.motion(idle_start).assert_still(0.02)


class _MavProxy:
    """MAVProxy 1.8 on one vehicle, commands typed into its stdin."""

    def __init__(self, url: str, cwd: Path):
        exe = Path(sys.executable).parent / "mavproxy.py"
        self.log_path = cwd / "mavproxy.log"
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen([str(exe), f"--master={url}", "--no-state", "--source-component=190"],
                                     stdin=subprocess.PIPE, stdout=self._log, stderr=subprocess.STDOUT, text=True, cwd=cwd)

    def type(self, line: str) -> None:
        """Type one command line."""
        assert self.proc.poll() is None, f"MAVProxy exited ({self.proc.returncode}): {self.log_path.read_text()[-2000:]}"
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()


def test_mavproxy_flies_an_ardupilot_vehicle_with_arm_throttle_mode_guided_and_velocity(loadshare_plant, tmp_path):
    plant = _plant(loadshare_plant, tmp_path, "default")
    flown, idle = 3, 0
    probe, still = plant.probe(flown), plant.probe(idle)
    idle_start = still.latest()
    mp = _MavProxy(plant.vehicles[flown].pymavlink_url, tmp_path)
    try:
        probe.wait_for(lambda s: s.custom_mode == CopterMode.GUIDED, "GUIDED after 'mode GUIDED'", wall_s=40,
                       every=lambda: mp.type("mode GUIDED"), period_s=3.0)
        probe.wait_for(lambda s: s.armed, "armed after 'arm throttle'", wall_s=60,
                       every=lambda: mp.type("arm throttle"), period_s=3.0)
        _airborne(probe, lambda: mp.type("takeoff 5"))
        yaw = probe.latest().yaw_rad
        # MAVProxy's 'velocity x y z' is MAV_FRAME_BODY_NED (forward, right, down), sent once per command:
        # typed again every 0.5 s, well inside ArduPilot's 3 s guided timeout
        for fields, body in (("1 0 0", (1.0, 0.0, 0.0)), ("0 1 0", (0.0, 1.0, 0.0))):
            fly_leg(probe, tuple(body_to_ned(*body, yaw)), every=lambda fields=fields: mp.type(f"velocity {fields}"))
    finally:
        mp.close()
    assert yaw == pytest.approx(math.pi / 2, abs=0.01)  # so forward was east and right was south
    still.motion(idle_start).assert_still(0.02)


def test_the_documented_example_passes_as_a_users_test(tmp_path):
    text = (ROOT / "docs" / "testing-your-stack.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.DOTALL)
    assert blocks, "docs/testing-your-stack.md has no python example"
    (tmp_path / "test_my_stack.py").write_text(blocks[0])
    # a fresh pytest in a directory of its own: no conftest, the fixture comes from the entry point
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "test_my_stack.py"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    assert "1 passed" in r.stdout, r.stdout[-2000:]
