"""The offboard lifecycle state machine, fed by hand (no sockets)."""

from __future__ import annotations

import pytest

from loadshare.agents.lifecycle import APM_GUIDED, APM_LOITER, PX4_HOLD, PX4_OFFBOARD, Lifecycle, Status

ACCEPTED, TEMP_REJECTED, FAILED = 0, 1, 4


class Sim:
    """Drives a Lifecycle with a scripted vehicle; records commands and streams."""

    def __init__(self, lc: Lifecycle, *, custom_mode=0, armed=False, landed=2, alt=0.0):
        self.lc = lc
        self.t = 0.0
        self.st = dict(armed=armed, custom_mode=custom_mode, landed_state=landed, altitude_m=alt)
        self.sent = []  # (t, name, params)
        self.streams = []  # (t, phase, stream)

    def step(self, dt=0.05):
        self.t += dt
        out = self.lc.update(Status(now=self.t, **self.st))
        self.streams.append((self.t, self.lc.phase, out.stream))
        if out.command is not None:
            self.sent.append((self.t, out.command.name, out.command.params))
        return out.command

    def answer(self, cmd, result, **state):
        self.st.update(state)
        self.lc.command_result(cmd.name, result, self.t)

    def run_until(self, pred, limit=2000, respond=None):
        for _ in range(limit):
            cmd = self.step()
            if cmd is not None and respond is not None:
                respond(cmd)
            if pred():
                return
        raise AssertionError(f"stuck in {self.lc.phase}")


def test_px4_prestream_arm_offboard_then_hold():
    lc = Lifecycle("px4", prestream_s=1.0)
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
    lc.request_stop()
    sim.run_until(lambda: lc.finished, respond=respond)
    assert lc.phase == "done"
    assert [s[1] for s in sim.sent] == ["arm", "offboard", "hold"]
    assert lc.history == ["prestream", "arm", "offboard", "active", "stop_zero", "hold", "done"]
    assert any(stream == "zero" for _, phase, stream in sim.streams if phase == "stop_zero")


def test_px4_arm_refused_is_retried_with_growing_back_off():
    lc = Lifecycle("px4", prestream_s=0.0, backoff_s=(0.5, 2.0))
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


def test_px4_offboard_refused_too_often_fails_with_reason():
    lc = Lifecycle("px4", prestream_s=0.0, mode_tries=3, backoff_s=(0.1, 0.1))
    sim = Sim(lc)

    def respond(cmd):
        if cmd.name == "arm":
            sim.answer(cmd, ACCEPTED, armed=True)
        else:
            sim.answer(cmd, TEMP_REJECTED)

    sim.run_until(lambda: lc.finished, respond=respond)
    assert lc.phase == "failed" and "offboard" in lc.reason
    assert [s[1] for s in sim.sent].count("offboard") == 3


def test_offboard_hands_over_on_ack_and_is_resent_if_the_heartbeat_never_shows_it():
    lc = Lifecycle("px4", prestream_s=0.0, confirm_s=1.0)
    sim = Sim(lc)
    shown = [False]

    def respond(cmd):
        if cmd.name == "arm":
            sim.answer(cmd, ACCEPTED, armed=True)
        elif cmd.name == "offboard":
            sim.answer(cmd, ACCEPTED, custom_mode=PX4_OFFBOARD if shown[0] else PX4_HOLD)
            shown[0] = True  # the second try sticks

    sim.run_until(lambda: lc.active, respond=respond)  # control starts on the ACK
    t_first = sim.t
    sim.run_until(lambda: lc.phase == "offboard", respond=respond, limit=30)
    assert sim.t - t_first >= 1.0  # heartbeats showed HOLD for confirm_s
    sim.run_until(lambda: lc.active, respond=respond)
    for _ in range(40):
        sim.step()
    assert lc.active
    assert [s[1] for s in sim.sent].count("offboard") == 2
    assert lc.history == ["prestream", "arm", "offboard", "active", "offboard", "active"]


def test_mode_taken_over_after_confirmation_is_reported_not_fought():
    lc = Lifecycle("px4", prestream_s=0.0)
    sim = Sim(lc)

    def respond(cmd):
        sim.answer(cmd, ACCEPTED, armed=True, custom_mode=PX4_OFFBOARD if cmd.name == "offboard" else 0)

    sim.run_until(lambda: lc.active, respond=respond)
    sim.step()
    sim.st.update(custom_mode=PX4_HOLD)  # e.g. the pilot switched to HOLD
    logs = []
    for _ in range(100):
        logs += sim.lc.update(Status(now=sim.t, **sim.st)).log
        sim.t += 0.05
    assert [ev for ev, _ in logs] == ["mode_lost"]
    assert lc.active and [s[1] for s in sim.sent] == ["arm", "offboard"]


def test_ardupilot_landed_guided_arm_retry_takeoff_airborne():
    lc = Lifecycle("ardupilot", takeoff_alt_m=4.0, backoff_s=(0.2, 1.0))
    sim = Sim(lc, custom_mode=0, landed=1)
    fails = [2]

    def respond(cmd):
        if cmd.name == "guided":
            assert cmd.params == (1, APM_GUIDED, 0)
            sim.answer(cmd, ACCEPTED, custom_mode=APM_GUIDED)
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
            assert cmd.params == (129, APM_LOITER, 0)
            sim.answer(cmd, ACCEPTED, custom_mode=APM_LOITER)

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
    lc = Lifecycle("ardupilot", landed_wait_s=0.5)
    sim = Sim(lc, custom_mode=APM_GUIDED, landed=None)
    sim.run_until(lambda: lc.phase == "arm")
    assert sim.sent == []  # already GUIDED: nothing to send

    def respond(cmd):
        sim.answer(cmd, ACCEPTED, armed=True)

    sim.run_until(lambda: lc.active, respond=respond)
    assert "takeoff" not in lc.history and [s[1] for s in sim.sent] == ["arm"]


def test_px4_landed_climbs_before_control():
    lc = Lifecycle("px4", prestream_s=0.0, takeoff_alt_m=2.0)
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


def test_arming_gives_up_after_the_timeout():
    lc = Lifecycle("ardupilot", arm_timeout_s=3.0, backoff_s=(0.5, 0.5))
    sim = Sim(lc, custom_mode=APM_GUIDED)
    sim.run_until(lambda: lc.finished, respond=lambda cmd: sim.answer(cmd, FAILED))
    assert lc.phase == "failed" and "arming refused" in lc.reason
    assert lc.arm_refusals >= 4


def test_stop_before_arming_needs_no_hold():
    lc = Lifecycle("px4", prestream_s=5.0)
    sim = Sim(lc)
    sim.step()
    lc.request_stop()
    sim.step()
    assert lc.phase == "done" and sim.sent == []


def test_unknown_dialect_is_refused():
    with pytest.raises(ValueError):
        Lifecycle("inav")
