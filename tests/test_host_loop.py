"""The host loop's selector bookkeeping (unit test of ``agents/host.py`` alone).

The loop registers an agent's descriptor after its start and unregisters it once the agent is
done, and nowhere else (an agent's descriptor changes only then, ``Agent.fileno``). The agents
here are stand-ins with the host interface only, each on a real UDP socket of 127.0.0.1.
"""

from __future__ import annotations

import math
import socket
import threading
import time

from loadshare.agents.host import Host
from loadshare.bridge.neighbours import Inbox


class _Log:
    def event(self, *_args, **_fields) -> None:
        pass

    warning = event


class _StandIn:
    """Reads one datagram per readable call; done after ``last`` datagrams (its socket stays open)."""

    def __init__(self, agent_id: int, last: int):
        self.id = agent_id
        self.last = last
        self.bus = None
        self.log = _Log()
        self.done = False
        self.deadline = math.inf
        self.reads = 0
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self._fd: int | None = None

    def fileno(self) -> int | None:
        return self._fd

    def start(self, now: float) -> None:
        self._fd = self.sock.fileno()

    def on_readable(self, now: float) -> None:
        self.sock.recv(64)
        self.reads += 1
        if self.reads >= self.last:
            self.done, self._fd = True, None

    def on_timer(self, now: float) -> None:
        pass

    def on_bus(self, now: float) -> None:
        pass

    def flush(self) -> None:
        pass

    def request_stop(self, reason: str) -> None:
        self.done, self._fd = True, None

    def abort(self, error: str) -> None:
        self.done, self._fd = True, None


def test_a_finished_agent_leaves_the_selector_and_the_others_are_served_on():
    a, b = _StandIn(0, last=1), _StandIn(1, last=3)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    inbox = Inbox()
    host = Host([a, b], inbox)

    def send_b():  # b's three datagrams, 0.1 s apart
        for _ in range(3):
            time.sleep(0.1)
            tx.sendto(b"y", b.sock.getsockname())

    # a: its one datagram and four more after it is done, left unread in its open socket: a
    # descriptor left in the selector would make every select of the next 0.3 s return at once
    for _ in range(5):
        tx.sendto(b"x", a.sock.getsockname())
    sender = threading.Thread(target=send_b)
    try:
        sender.start()
        host.run()
    finally:
        sender.join()
        for s in (tx, a.sock, b.sock):
            s.close()
        inbox.close()
    assert (a.reads, b.reads) == (1, 3), f"expected reads (1, 3), got {(a.reads, b.reads)}"
    assert host._registered == {}, f"expected no descriptor left registered, got {host._registered}"
    # one pass per datagram read (expected 4), not one per pass while a's datagrams wait
    assert host.iterations <= 8, f"expected about 4 loop passes, got {host.iterations}"
