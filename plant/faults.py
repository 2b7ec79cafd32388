"""Faults of the plant's vehicle links (``[faults] link_*``): loss, latency, jitter and cuts. No I/O.

Everything is in simulation time and decided per (vehicle, control step) with the
deterministic draw :func:`loadshare.bridge.faults.uniform`, so lockstep runs stay repeatable:

* **loss** (``link_loss_pct``): the setpoint answering step k is dropped at the plant's endpoint
  (counter ``fault_setpoint_dropped``); the vehicle keeps its previous setpoint, as an autopilot
  that missed a packet does. In lockstep the plant knows the drop, so it does not wait for it.
* **latency / jitter** (``link_latency_s``, ``link_jitter_s``): the setpoint answering step k
  takes effect at step k + d, d = round((latency + U·jitter) / Ts) with U a deterministic
  uniform draw in [0, 1); deliveries stay in order. The whole loop delay is put on the uplink
  (telemetry is sent at once), so the agent still answers every step and lockstep does not stall.
  The setpoint is converted with the payload attitude of the delivery step (its "receipt").
* **cut** (``link_cut_s`` = [t1, t2)): while t1 ≤ t < t2 nothing is sent to or accepted from the
  vehicle's link (counters ``fault_cut_tx`` / ``fault_cut_rx``); the plant does not wait for it,
  and the dialect's setpoint-loss failsafe runs in sim time as with a real radio outage.

Lockstep only: times are sim time since the start gate; ``--realtime`` applies the cuts only
(on its sim clock, which counts from plant start).

:func:`link_faults` gives the server its fault object: :class:`LinkFaults` when a link fault is
configured, else None (one fact, one mechanism: the server asks ``faults is not None`` once per step
or answer and calls into the object only then).
"""

from __future__ import annotations

from collections import defaultdict

from loadshare.bridge.faults import uniform

__all__ = ["LinkFaults", "link_faults", "DROPPED", "DELAYED"]

DROPPED = "dropped"
""":meth:`LinkFaults.hold`: the setpoint is lost (counter ``fault_setpoint_dropped``)."""
DELAYED = "delayed"
""":meth:`LinkFaults.hold`: the setpoint is queued for a later step (:meth:`LinkFaults.due`)."""


class LinkFaults:
    """The link faults of a scenario.

    Parameters
    ----------
    sc : Scenario
        ``sc.faults`` selects the faults, ``sc.control_period_s`` is Ts.
    """

    def __init__(self, sc):
        f = sc.faults
        self.f = f
        self.ts = sc.control_period_s
        self.vehicles = frozenset(f.link_vehicles) if f.link_vehicles else frozenset(range(sc.n))
        self.loss = f.link_loss_pct / 100.0
        self.cut_s = tuple(f.link_cut_s)
        self._queue: dict[int, list[tuple[int, object]]] = defaultdict(list)  # step -> [(i, msg)]
        self._last_step: dict[int, int] = {}
        self._cut: set[int] = set()  # vehicles whose link is cut now (as :meth:`cut_changes` last said)

    @property
    def active(self) -> bool:
        """True when a link fault is configured."""
        return self.loss > 0 or self.f.link_latency_s > 0 or self.f.link_jitter_s > 0 or self.cut_s[1] > self.cut_s[0]

    def cut(self, i: int, t: float) -> bool:
        """True when vehicle ``i``'s link is cut at sim time ``t`` [s]."""
        a, b = self.cut_s
        return i in self.vehicles and a <= t + 1e-9 < b

    def dropped(self, i: int, stamp_ms: int) -> bool:
        """True when the setpoint of vehicle ``i`` answering ``stamp_ms`` is lost."""
        return i in self.vehicles and self.loss > 0 and uniform(self.f.seed, 11, i, stamp_ms) < self.loss

    def delay_steps(self, i: int, stamp_ms: int) -> int:
        """Control steps between the answer to ``stamp_ms`` and its effect (before ordering)."""
        if i not in self.vehicles:
            return 0
        d = self.f.link_latency_s
        if self.f.link_jitter_s > 0:
            d += self.f.link_jitter_s * uniform(self.f.seed, 13, i, stamp_ms)
        return int(round(d / self.ts))

    def delays(self) -> bool:
        """True when setpoints are queued (latency or jitter configured)."""
        return self.f.link_latency_s > 0 or self.f.link_jitter_s > 0

    def queue(self, i: int, step: int, stamp_ms: int, msg) -> None:
        """Queue vehicle ``i``'s setpoint answering ``step`` for its delivery step (in order)."""
        at = max(step + self.delay_steps(i, stamp_ms), self._last_step.get(i, 0))
        self._last_step[i] = at
        self._queue[at].append((i, msg))

    def due(self, step: int) -> list[tuple[int, object]]:
        """Setpoints to deliver at ``step`` (in arrival order)."""
        return self._queue.pop(step, [])

    def hold(self, i: int, step: int, stamp_ms: int, msg) -> str | None:
        """What the link does to vehicle ``i``'s setpoint answering experiment step ``step`` (stamp
        ``stamp_ms``): :data:`DROPPED`, :data:`DELAYED` (queued: :meth:`due` hands it over later) or
        None (it goes on now)."""
        if self.dropped(i, stamp_ms):
            return DROPPED
        if self.delays():
            self.queue(i, step, stamp_ms, msg)
            return DELAYED
        return None

    def cut_changes(self, t: float, n: int) -> list[tuple[int, bool]]:
        """(vehicle, cut) for each of the ``n`` vehicles whose link was cut or restored since the last call,
        at sim time ``t`` [s]."""
        changes = []
        for i in range(n):
            cut = self.cut(i, t)
            if cut != (i in self._cut):
                (self._cut.add if cut else self._cut.discard)(i)
                changes.append((i, cut))
        return changes


def link_faults(sc) -> LinkFaults | None:
    """The fault object of scenario ``sc``'s vehicle links (None when no link fault is configured)."""
    faults = LinkFaults(sc)
    return faults if faults.active else None
