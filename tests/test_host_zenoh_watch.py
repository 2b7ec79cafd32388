"""The host loop's look at its Zenoh sessions: a client whose router goes away and comes back.

Real Zenoh sessions on 127.0.0.1 (a router session and a ``--zenoh-connect`` client configured by
``bridge/zenoh_config.py``, so Zenoh's own reconnection settings decide how fast it is back); the
agent on the host is a stand-in with just the parts the watch reads (its bus's session, its log).
"""

from __future__ import annotations

import time
from types import SimpleNamespace

import zenoh
from plant_helpers import SCENARIOS, free_port_block

from loadshare.agents.host import Host
from loadshare.bridge.neighbours import Inbox
from loadshare.bridge.scenario import load_scenario
from loadshare.bridge.zenoh_config import session_config, zenoh_config_for_agent


class _Log:
    def __init__(self):
        self.events: list[tuple[str, dict]] = []

    def event(self, name, **fields):
        self.events.append((name, fields))

    warning = event


def _watch_until(host: Host, log: _Log, name: str, wall_s: float) -> dict:
    deadline = time.monotonic() + wall_s
    while time.monotonic() < deadline:
        host._watch_zenoh(time.monotonic())
        for n, f in log.events:
            if n == name:
                return f
        time.sleep(0.05)
    raise AssertionError(f"no {name} within {wall_s} s: {log.events}")


def test_a_client_says_when_it_lost_its_router_and_when_it_is_back():
    port = free_port_block(1, tcp=True)
    endpoint = f"tcp/127.0.0.1:{port}"

    def router() -> zenoh.Session:
        return zenoh.open(session_config(listen=[endpoint], connect=None, mode="router"))

    r = router()
    client = zenoh.open(zenoh_config_for_agent(load_scenario(SCENARIOS / "paper-nominal.toml"), 0, zenoh_connect=endpoint))
    inbox = Inbox()
    log = _Log()
    agent = SimpleNamespace(id=0, bus=SimpleNamespace(session=client), log=log)
    host = Host([agent], inbox)
    host._alive = [agent]
    try:
        up = _watch_until(host, log, "zenoh_link_up", 5.0)
        assert up == {"routers": 1, "peers": 0}
        r.close()
        _watch_until(host, log, "zenoh_link_lost", 5.0)
        assert [n for n, _ in log.events] == ["zenoh_link_up", "zenoh_link_lost"]
        time.sleep(4.5)
        t_back = time.monotonic()
        r = router()
        back = _watch_until(host, log, "zenoh_link_back", 15.0)
        # Zenoh's own retry, CLIENT_RECONNECT: tries 0.25, 0.75, 1.75, 2.75, 3.75, 4.75 s after the loss,
        # so back within ~1 s of the router (Zenoh's default 1 → 2 → 4 s tries at 1, 3, 7 s: 2.5 s later,
        # measured 1.9 s with a 4.6 s outage)
        assert time.monotonic() - t_back < 1.5, back
        assert back["routers"] == 1 and back["lost_for_s"] >= 4.5
    finally:
        client.close()
        r.close()
        inbox.close()
