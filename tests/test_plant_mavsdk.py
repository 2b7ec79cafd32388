"""MAVSDK (4.x Python binding) flies one vehicle of a plant while the others stay idle (issue 11).

A user points MAVSDK at one vehicle of ``loadshare plant scenarios/paper-nominal.toml`` and
expects a PX4 SITL vehicle: connect, arm, OFFBOARD, velocity north, east and body-forward,
HOLD on stop — at once, whatever the other seven vehicles do (the payload is held until all
are active). The plant runs through the public testing API (``loadshare_plant``); motion is
measured in simulated time by an independent pymavlink probe on the plant's telemetry, the
idle vehicle by another probe. The AMs head east (the payload's initial attitude turned by
90°) so that body-forward (east) cannot pass for NED north.

In lockstep a client that does not echo the telemetry stamps (MAVSDK) is paced in real time
by the plant; the default clock of ``loadshare plant`` run alone is real time.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from mavsdk_driver import MavsdkDriver
from plant_helpers import EAST, SCENARIOS, fly_leg, with_initial_attitude

from loadshare.bridge.autopilots import Px4Mode
from loadshare.bridge.mav import mavlink
from loadshare.tools.pytest_plugin import body_to_ned

pytestmark = pytest.mark.integration

FLOWN, IDLE = 2, 0
"""Vehicle indices: the one MAVSDK flies (sysid 3) and an idle one watched for motion."""


def _fly_with_mavsdk(plant, tmp_path, flown: int, idle: int) -> None:
    probe, still = plant.probe(flown), plant.probe(idle)
    idle_start = still.latest()
    mav = MavsdkDriver(plant.vehicles[flown].mavsdk_url, tmp_path / "mavsdk.log")
    try:
        assert mav.do("connect")["sysid"] == flown + 1
        st = mav.do("status")
        assert st["heading_deg"] == pytest.approx(90.0, abs=0.5)
        mav.do("arm", timeout_s=60.0, wait_s=70.0)
        probe.wait_for(lambda s: s.armed, "the vehicle armed")
        if not mav.do("status")["in_air"]:  # a vehicle that starts on the ground takes off first, as with PX4 SITL
            mav.do("takeoff")
            probe.wait_for(lambda s: s.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR, "landed_state IN_AIR after takeoff",
                           wall_s=40)
        assert mav.do("offboard_start")["active"] is True
        yaw = probe.latest().yaw_rad
        assert yaw == pytest.approx(math.pi / 2, abs=0.01)
        legs = [("velocity_ned", {"n": 1.0, "e": 0.0, "d": 0.0}, (1.0, 0.0, 0.0)),
                ("velocity_ned", {"n": 0.0, "e": 1.0, "d": 0.0}, (0.0, 1.0, 0.0)),
                ("velocity_body", {"f": 1.0, "r": 0.0, "d": 0.0}, tuple(body_to_ned(1.0, 0.0, 0.0, yaw)))]
        for command, fields, expected in legs:
            mav.do(command, **fields)
            fly_leg(probe, expected)
            # MAVSDK's own telemetry says the same (speed and direction)
            v = np.array(mav.do("status")["velocity_ned"])
            assert np.linalg.norm(v - expected) < 0.1, (command, v, expected)
        np.testing.assert_allclose(body_to_ned(1.0, 0.0, 0.0, yaw), (0.0, 1.0, 0.0), atol=0.02)  # forward is east
        mav.do("offboard_stop")
        probe.wait_for(lambda s: s.custom_mode == Px4Mode.HOLD, "HOLD (AUTO.LOITER) after offboard stop")
        assert mav.do("status")["flight_mode"] == "HOLD"
    finally:
        mav.close()
    still.motion(idle_start).assert_still(0.02)


@pytest.mark.parametrize("clock", ["realtime", "lockstep"])
def test_mavsdk_flies_one_of_eight_paper_nominal_vehicles_north_east_and_body_forward(loadshare_plant, tmp_path, clock):
    scenario = with_initial_attitude(SCENARIOS / "paper-nominal.toml", tmp_path, EAST)
    plant = loadshare_plant(scenario, clock=clock, duration_s=600)
    assert plant.n == 8 and plant.dialect == "px4"
    _fly_with_mavsdk(plant, tmp_path, FLOWN, IDLE)


def test_mavsdk_flies_one_vehicle_without_payload_with_the_plants_default_clock(loadshare_plant, tmp_path):
    plant = loadshare_plant(n=3, present=False, attitude=EAST, clock="default")
    _fly_with_mavsdk(plant, tmp_path, 1, 2)
