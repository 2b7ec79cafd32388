"""When an agent passes its lifecycle in the control phase (unit test of ``agents/agent.py`` alone).

Real time: every ``SERVICE_ACTIVE_S`` of wall time. Lockstep: as much wall time *and* simulated time,
riding on the samples, with a timer only ``SERVICE_PACED_S`` after the last sample began (a lockstep
run slower than real time would otherwise pass the lifecycle once or twice per sample with nothing new
to see; docs/benchmarks.md, issue 22 third session). The agent's link and lifecycle are stand-ins.
"""

from __future__ import annotations

from types import SimpleNamespace

import pytest
from plant_helpers import SCENARIOS

from loadshare.agents.agent import SERVICE_ACTIVE_S, SERVICE_PACED_S, Agent, AgentOptions, AgentState
from loadshare.agents.logs import EventLog
from loadshare.bridge.neighbours import Inbox
from loadshare.bridge.scenario import load_scenario


class _Events:
    def emit(self, event: str, **fields) -> None:
        pass


_INBOX = Inbox()  # never posted to: the agents here open no bus


def _flying_agent(lockstep: bool, stamp_ms: int) -> Agent:
    sc = load_scenario(SCENARIOS / "paper-nominal.toml")
    agent = Agent(sc, 0, AgentOptions("udpin:127.0.0.1:0", lockstep=lockstep), log=EventLog(0, events=_Events()),
                  inbox=_INBOX, zenoh_config=object())
    agent.state = AgentState.FLYING
    agent.lc = SimpleNamespace(active=True)
    agent.link = SimpleNamespace(view=SimpleNamespace(attitude=SimpleNamespace(time_boot_ms=stamp_ms)))
    # the last lifecycle pass ran at wall time 10.0 s with the sample stamped 1 000 ms
    agent._next_service = 10.0 + SERVICE_ACTIVE_S
    agent._next_service_ms = 1000 + round(1000 * SERVICE_ACTIVE_S)
    return agent


@pytest.mark.parametrize("lockstep, stamp_ms, now, due", [
    (True, 1030, 10.01, False),  # neither wall nor sim time
    (True, 1030, 10.20, False),  # wall time passed, the samples not: a slow lockstep run
    (True, 1050, 10.20, True),   # both
    (True, 1090, 10.02, False),  # sim time passed, wall time not: a fast lockstep run, as in real time
    (True, 0, 10.20, True),      # stamp 0: time stands still before the gate, wall time alone
    (False, 1030, 10.20, True),  # real time: wall time alone
])
def test_the_lifecycle_pass_is_due_after_wall_and_in_lockstep_also_sim_time(lockstep, stamp_ms, now, due):
    agent = _flying_agent(lockstep, stamp_ms)
    assert agent._service_due(now) is due, f"expected due={due} at {now} s wall, stamp {stamp_ms} ms"


def test_lockstep_in_control_the_timer_waits_for_the_samples_unless_stopping():
    agent = _flying_agent(True, 1030)
    agent._last_sample_wall = 10.04
    assert agent._deadline_flying(10.04, float("inf")) == pytest.approx(10.04 + SERVICE_PACED_S)
    agent.stop_reason = "SIGTERM"  # a stop is served at the next lifecycle pass, not after the samples
    assert agent._deadline_flying(10.04, float("inf")) == pytest.approx(10.0 + SERVICE_ACTIVE_S)
    real = _flying_agent(False, 1030)
    real._last_sample_wall = 10.04
    assert real._deadline_flying(10.04, float("inf")) == pytest.approx(10.0 + SERVICE_ACTIVE_S)
