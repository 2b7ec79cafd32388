"""The event loop of one ``loadshare agent`` process: every hosted agent on one selector.

One :class:`Host` serves N :class:`~loadshare.agents.agent.Agent` objects (N = 1 by default)
in one thread: a ``selectors`` loop over every agent's MAVLink socket, the one inbox
descriptor that the Zenoh subscriber callbacks of all hosted buses write to
(:class:`~loadshare.bridge.neighbours.Inbox`, at most one write until drained, none for the
posts of this thread's own publishes) and a
signal wake-up descriptor. Timers (heartbeats, command retransmissions, lifecycle streams,
neighbour-wait deadlines, connect progress) are each agent's :attr:`Agent.deadline`; the
loop sleeps until the earliest one or until a descriptor is readable. Nothing is handed to
another thread on the hot path: Zenoh's own threads only queue raw bytes.

After every callback into an agent the loop gives the buses that took something in
(``inbox.touched``) to their agents (:meth:`Agent.on_bus`), so a same-stamp neighbour wait
ends as soon as its last message has been decoded.

Python's cyclic collector runs on the loop's schedule (:class:`~loadshare.bridge.gc_schedule.GcSchedule`):
the start-up heap frozen, the automatic collector off, a due collection run just before the loop waits with
nothing readable, so a collection does not fall inside a burst of samples (a full one walked 20–110 ms on a
host of 32 agents).

Every :data:`ZENOH_WATCH_S` the loop also looks at each Zenoh session of its agents
(``bridge.neighbours.session_links``: its routers and peers): once a session has been connected, losing
its last router and peer is told by every agent on it as a ``zenoh_link_lost`` event and the
return as ``zenoh_link_back`` (``lost_for_s``). Reconnecting is Zenoh's own work (its
``connect`` retry settings, docs/operations.md); the loop only reports it.
"""

from __future__ import annotations

import math
import selectors
import signal
import socket
import time

from loadshare.agents.agent import Agent
from loadshare.bridge.gc_schedule import GcSchedule
from loadshare.bridge.neighbours import Inbox, session_links

__all__ = ["Host", "ZENOH_WATCH_S"]

_SIGNALS = (signal.SIGINT, signal.SIGTERM)
ZENOH_WATCH_S = 0.5
"""How often [s wall] the loop looks whether each Zenoh session still has a router or peer."""
_INBOX = "inbox"  # the selector's data of the inbox descriptor and of the signal wake-up (an agent's is the agent)
_SIGNAL = "signal"


class Host:
    """Runs hosted agents until every one of them finished.

    Parameters
    ----------
    agents : list of Agent
        Distinct ids, all built with ``inbox``.
    inbox : Inbox
        The inbox of every hosted agent's bus.
    """

    def __init__(self, agents: list[Agent], inbox: Inbox):
        ids = [a.id for a in agents]
        if len(set(ids)) != len(ids):
            raise ValueError(f"agent ids must be distinct: {ids}")
        self.agents = list(agents)
        self.inbox = inbox
        self._by_id = {a.id: a for a in agents}
        self._sel = selectors.DefaultSelector()
        self._registered: dict[int, int] = {}  # agent id -> fd
        self._signal_r: socket.socket | None = None
        self.signal_name: str | None = None
        """Name of the first signal that stopped the host, if any."""
        self.iterations = 0
        """Loop passes (one select each)."""
        self._stop_all = False
        self._alive: list[Agent] = []
        self._acted: dict[int, Agent] = {}  # agents called in the current loop turn (their output is flushed)
        self._next_watch = 0.0
        self._zenoh_links: dict[int, tuple[bool, float]] = {}  # id(session) -> (connected, since [s monotonic])
        self.gc = GcSchedule()
        """The collector's schedule: due collections run before the loop waits, not inside a burst of samples."""

    # ---- signals: the handler only names the signal; the wake-up fd makes select return

    def _on_signal(self, signum, _frame) -> None:
        self.signal_name = self.signal_name or signal.Signals(signum).name
        self._stop_all = True

    def _install_signals(self):
        r, w = socket.socketpair()
        r.setblocking(False)
        w.setblocking(False)
        self._signal_r, self._signal_w = r, w
        self._sel.register(r, selectors.EVENT_READ, _SIGNAL)
        old_fd = signal.set_wakeup_fd(w.fileno(), warn_on_full_buffer=False)
        old = {s: signal.signal(s, self._on_signal) for s in _SIGNALS}
        return old_fd, old

    def _restore_signals(self, saved) -> None:
        old_fd, old = saved
        for s, h in old.items():
            signal.signal(s, h)
        signal.set_wakeup_fd(old_fd)
        self._sel.unregister(self._signal_r)
        self._signal_r.close()
        self._signal_w.close()

    # ---- loop

    def run(self) -> None:
        """Start every agent and serve them until all are done (a signal stops them via their lifecycles)."""
        self._stop_all = False
        saved = self._install_signals()
        self._sel.register(self.inbox.fileno(), selectors.EVENT_READ, _INBOX)
        try:
            now = time.monotonic()
            self._alive = list(self.agents)
            for a in self.agents:
                a.start(now)
                self._track(a)
                self._acted[a.id] = a  # its first heartbeat goes with the first turn
            self.gc.start()
            self._loop()
        finally:
            self.gc.stop()
            self._sel.unregister(self.inbox.fileno())
            self._restore_signals(saved)
            for a in self.agents:  # an exception escaped: leave nothing open
                if not a.done:
                    a.abort("host loop ended early")
                self._untrack(a)
            self._sel.close()

    def _loop(self) -> None:
        sel, gcs = self._sel, self.gc

        def readable() -> bool:  # asked by the collector's schedule only when a collection is due
            return bool(sel.select(0))

        alive = self._alive
        stopped = False
        while alive:
            if self._stop_all and not stopped:
                stopped = True
                for a in list(alive):
                    a.request_stop(self.signal_name)
                    self._settle(a, time.monotonic())
                    a.flush()
                continue
            deadline = min(min(a.deadline for a in alive), self._next_watch)
            timeout = max(0.0, deadline - time.monotonic()) if deadline < math.inf else None
            if gcs.before_sleep(timeout, readable) is not None and timeout is not None:
                timeout = max(0.0, deadline - time.monotonic())  # the collection took some of the wait
            events = sel.select(timeout)
            self.iterations += 1
            now = time.monotonic()
            acted = self._acted
            for key, _ in events:
                a = key.data  # the agent whose socket is readable, or the inbox / signal tag
                if a is _INBOX:
                    self.inbox.dispatch()
                elif a is _SIGNAL:
                    self._drain_signal()
                else:
                    if not a.done:
                        a.on_readable(now)
                        if a.done:
                            self._track(a)
                        acted[a.id] = a
                self._notify(now)
            now = time.monotonic()
            if now >= self._next_watch:
                self._watch_zenoh(now)
            for a in [a for a in alive if a.deadline <= now]:
                if not a.done:
                    a.on_timer(now)
                    acted[a.id] = a
                    self._settle(a, now)
            # one burst per turn (the vehicle side wakes once, not per datagram), from the agents
            # that did something this turn, in id order
            for i in sorted(acted):
                a = acted[i]
                a.flush()
                if a.done:
                    self._track(a)
            acted.clear()

    def _watch_zenoh(self, now: float) -> None:
        """``zenoh_link_lost`` / ``zenoh_link_back`` of every agent on a session that lost / regained
        its last router and peer (only after the session was connected once)."""
        self._next_watch = now + ZENOH_WATCH_S
        sessions: dict[int, tuple[object, list[Agent]]] = {}  # id(Zenoh session) -> (session, its agents)
        for a in self._alive:
            if a.bus is not None and a.bus.session is not None:
                sessions.setdefault(id(a.bus.session), (a.bus.session, []))[1].append(a)
        for key, (session, agents) in sessions.items():
            links = session_links(session)
            if links is None:
                continue
            routers, peers = links
            up = routers + peers > 0
            was = self._zenoh_links.get(key)
            if was is None:
                if up:
                    self._zenoh_links[key] = (True, now)
                    for a in agents:
                        a.log.event("zenoh_link_up", routers=routers, peers=peers)
                continue
            if up == was[0]:
                continue
            self._zenoh_links[key] = (up, now)
            for a in agents:
                if up:
                    a.log.event("zenoh_link_back", routers=routers, peers=peers, lost_for_s=round(now - was[1], 2))
                else:
                    a.log.warning("zenoh_link_lost", cause="no Zenoh router or peer connected")

    def _settle(self, a: Agent, now: float) -> None:
        if a.done:
            self._track(a)
        self._notify(now)

    def _notify(self, now: float) -> None:
        """Give every bus that took something in to its agent.

        A hosted agent's publish reaches its hosted neighbours' callbacks in this thread (Zenoh
        delivers within a session at once); those posts wake nobody and are dispatched here.
        """
        inbox = self.inbox
        touched = inbox.touched
        while True:
            if inbox.queued:  # also what an agent's answer below published again
                inbox.dispatch(clear=False)
            if not touched:
                return
            bus = touched.pop(0)
            bus.changed = False
            a = self._by_id.get(bus.agent_id)
            if a is not None and a.bus is bus and not a.done:
                a.on_bus(now)
                if a.done:
                    self._track(a)
                self._acted[a.id] = a

    def _drain_signal(self) -> None:
        try:
            while self._signal_r.recv(512):
                pass
        except (BlockingIOError, InterruptedError):
            pass

    def _track(self, a: Agent) -> None:
        """Keep the selector in step with the agent's socket (registered while it is open).

        An agent's descriptor changes only in :meth:`Agent.start` and when it finishes
        (:meth:`Agent.fileno`): the loop calls this after the start and once an agent is done."""
        if a.done and a in self._alive:
            self._alive.remove(a)
        fd = a.fileno()
        old = self._registered.get(a.id)
        if fd == old:
            return
        self._untrack(a)
        if fd is not None:
            self._sel.register(fd, selectors.EVENT_READ, a)
            self._registered[a.id] = fd

    def _untrack(self, a: Agent) -> None:
        old = self._registered.pop(a.id, None)
        if old is not None:
            try:
                self._sel.unregister(old)
            except (KeyError, ValueError, OSError):
                pass  # already gone with its socket
