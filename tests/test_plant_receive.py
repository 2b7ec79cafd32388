"""The plant's receive passes (``PlantServer.poll``), on a real server with its UDP sockets on loopback.

One datagram per ready socket and pass, passes until no socket is ready: everything queued when a poll
starts (and what arrives meanwhile) is handled in that poll, sockets take turns, and a flood ends the poll
after ``_MAX_PASSES`` passes so the loop's timers still run.
"""

from __future__ import annotations

import socket
import time

import pytest

from loadshare.bridge.scenario import load_scenario
from loadshare.plant import server as plant_server
from loadshare.plant.server import PlantServer
from loadshare.tools.pytest_plugin import write_scenario

GARBAGE = b"\x00\x01 no MAVLink frame in here"
"""A datagram with nothing but BAD_DATA: each one is counted once as ``garbage_datagram``."""


@pytest.fixture
def served(tmp_path):
    """A lockstep PlantServer of 3 vehicles (not running its loop) and a raw UDP sender."""
    path, _offboard, local = write_scenario(tmp_path / "s.toml", n=3)
    server = PlantServer(load_scenario(path), lockstep=True)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        yield server, raw, local
    finally:
        raw.close()
        server.close()


def _garbage(server: PlantServer) -> list[int]:
    return [v.counters["garbage_datagram"] for v in server.vehicles]


def _queue(raw: socket.socket, local: int, counts: dict[int, int]) -> None:
    for i, k in counts.items():
        for _ in range(k):
            raw.sendto(GARBAGE, ("127.0.0.1", local + i))
    time.sleep(0.05)  # loopback delivers at once; this only lets the kernel finish queueing


def test_one_poll_handles_every_queued_datagram_of_every_socket(served):
    server, raw, local = served
    _queue(raw, local, {0: 5, 1: 1, 2: 3})
    server.poll(1.0)
    assert _garbage(server) == [5, 1, 3]
    server.poll(0.0)  # nothing was left behind for a later poll
    assert _garbage(server) == [5, 1, 3]


def test_sockets_take_turns_one_datagram_per_pass(served, monkeypatch):
    server, raw, local = served
    order: list[int] = []
    receive = PlantServer._receive

    def spy(self, i):
        order.append(i)
        receive(self, i)

    monkeypatch.setattr(PlantServer, "_receive", spy)
    _queue(raw, local, {0: 3, 2: 2})
    server.poll(1.0)
    # three passes: both sockets in the first two, vehicle 0's last datagram alone in the third
    assert sorted(order[:2]) == [0, 2] and sorted(order[2:4]) == [0, 2] and order[4:] == [0], order
    assert _garbage(server) == [3, 0, 2]


def test_a_flood_ends_the_poll_after_max_passes(served):
    server, raw, local = served
    flood = plant_server._MAX_PASSES + 20
    _queue(raw, local, {1: flood})
    server.poll(1.0)
    assert _garbage(server)[1] == plant_server._MAX_PASSES, "one datagram per pass, at most _MAX_PASSES passes"
    server.poll(0.0)
    assert _garbage(server)[1] == flood  # the rest in the next poll: nothing is dropped
