"""Injected faults on the Zenoh neighbour bus (per edge, on the receiving side) and the shared draw.

Every random decision is a pure function of (seed, the edge or vehicle, the message's stamp),
:func:`uniform`, so a lockstep run with faults is as repeatable as one without: what is lost
does not depend on timing or on how many messages went before.

:class:`FaultyNeighbourBus` is a :class:`loadshare.bridge.neighbours.NeighbourBus` that passes
each received neighbour message through the edge's faults before it takes it in
(``[faults] zenoh_*``, docs/faults.md):

* loss: a message is dropped with probability ``zenoh_loss_pct`` (counter ``fault_dropped``);
* partition: messages stamped in [t1, t2) are dropped (``fault_partitioned``);
* latency: a message stamped s becomes visible to the receiver at s + latency (sim time): it
  is held and handed to the bus when the receiver asks about a stamp ≥ s + latency. The
  receiver therefore waits for, and uses, the neighbour's message of ``stamp − latency``.

Only the receiver's view changes; the publisher and the wire are untouched. In lockstep the
receiver does not wait for a message it knows it will drop (the decision is computable
before the message arrives), so loss does not cost wall time.
"""

from __future__ import annotations

import hashlib
import struct

from loadshare.bridge.neighbours import DecodeError, NeighbourBus, decode_state, pick_stamp

__all__ = ["uniform", "EdgeFaults", "FaultyNeighbourBus"]


def uniform(seed: int, *keys: int) -> float:
    """A deterministic draw in [0, 1) from ``seed`` and integer ``keys`` (BLAKE2b of the values)."""
    h = hashlib.blake2b(struct.pack(f"<{1 + len(keys)}q", seed, *keys), digest_size=8).digest()
    return int.from_bytes(h, "little") / 2.0**64


class EdgeFaults:
    """The ``zenoh_*`` faults of the edges into one receiving agent.

    Parameters
    ----------
    faults : FaultsConfig
        ``sc.faults``.
    receiver : int
        The receiving agent's id.
    """

    def __init__(self, faults, receiver: int):
        self.f = faults
        self.receiver = int(receiver)
        sel = {frozenset(e) for e in faults.zenoh_edges}
        self._all = not sel
        self._sel = sel
        self.loss = faults.zenoh_loss_pct / 100.0
        self.latency_ms = int(round(faults.zenoh_latency_s * 1000))
        t1, t2 = faults.zenoh_partition_s
        self.partition_ms = (int(round(t1 * 1000)), int(round(t2 * 1000)))

    @property
    def active(self) -> bool:
        """True when any zenoh fault is configured."""
        return self.loss > 0 or self.latency_ms > 0 or self.partition_ms[1] > self.partition_ms[0]

    def applies(self, sender: int) -> bool:
        """True when the edge sender → receiver has the faults."""
        return self._all or frozenset((sender, self.receiver)) in self._sel

    def verdict(self, sender: int, stamp_ms: int) -> str | None:
        """'fault_partitioned', 'fault_dropped' or None (delivered) for the message stamped ``stamp_ms``."""
        if not self.applies(sender):
            return None
        a, b = self.partition_ms
        if a <= stamp_ms < b:
            return "fault_partitioned"
        if self.loss > 0 and uniform(self.f.seed, 7, sender, self.receiver, stamp_ms) < self.loss:
            return "fault_dropped"
        return None

    def delay_ms(self, sender: int) -> int:
        """Latency of the edge sender → receiver [ms of sim time]."""
        return self.latency_ms if self.applies(sender) else 0


class FaultyNeighbourBus(NeighbourBus):
    """A neighbour bus with the receiver-side edge faults of ``faults`` (see the module notes).

    Parameters are those of :class:`NeighbourBus` plus ``faults`` (``sc.faults``). With the
    'wall' clock only loss and partition apply (latency needs the shared sim clock). The
    faults act where the bus takes a received message in (:meth:`_on_state`, the consumer's
    thread), so what the receiver sees is decided by the message's stamp alone.
    """

    def __init__(self, *args, faults, **kwargs):
        super().__init__(*args, **kwargs)
        self.edge_faults = EdgeFaults(faults, self.agent_id)
        self._held: list[tuple[int, int, bytes, float]] = []  # (visible_at_ms, sender, payload, receipt time)
        self._delay = {j: (self.edge_faults.delay_ms(j) if self.clock == "sim" else 0) for j in self.neighbours}
        for name in ("fault_dropped", "fault_partitioned", "fault_delayed"):
            self._counters[name] = 0

    def _on_state(self, key_id: int, payload: bytes, t: float) -> None:
        try:
            stamp = decode_state(payload, t).time_boot_ms
        except DecodeError:
            super()._on_state(key_id, payload, t)  # the bus counts it
            return
        reason = self.edge_faults.verdict(key_id, stamp)
        if reason is not None:
            self._counters[reason] += 1
            return
        delay = self._delay.get(key_id, 0)
        if delay:
            self._held.append((stamp + delay, key_id, payload, t))
            self._counters["fault_delayed"] += 1
            return
        super()._on_state(key_id, payload, t)

    # The queries of a wait first hand over what is visible at the asked stamp and then answer with the
    # edge's latency: the plain bus has no held messages and no latency, so it has no such step at all.

    def _release(self, time_boot_ms: int) -> None:
        """Hand every held message visible at ``time_boot_ms`` to the bus, in arrival order."""
        self._sync()
        if not self._held:
            return
        due = [h for h in self._held if h[0] <= time_boot_ms]
        if due:
            self._held = [h for h in self._held if h[0] > time_boot_ms]
            for _, key_id, payload, t in due:
                super()._on_state(key_id, payload, t)

    def _target(self, j: int, time_boot_ms: int) -> int | None:
        """The neighbour's message of ``stamp − latency``; None when the fault drops it."""
        target = time_boot_ms - self._delay[j]
        if target < 0 or self.edge_faults.verdict(j, target) is not None:
            return None
        return target

    def pending(self, time_boot_ms: int, *, skip_stale: bool = True) -> dict[int, int]:
        """:meth:`NeighbourBus.pending` with each neighbour's target ``stamp − latency``; a message the
        faults drop is not waited for."""
        self._release(time_boot_ms)
        hist = self._history
        out: dict[int, int] = {}
        for j in super().pending(time_boot_ms, skip_stale=skip_stale):  # not at the stamp yet, not stale
            target = self._target(j, time_boot_ms)
            if target is None or (hist[j] and hist[j][-1].time_boot_ms >= target):
                continue
            out[j] = target
        return out

    def still_pending(self, pending: dict[int, int], time_boot_ms: int) -> dict[int, int]:
        self._release(time_boot_ms)
        return super().still_pending(pending, time_boot_ms)

    def pick(self, time_boot_ms: int) -> dict:
        self._release(time_boot_ms)
        delay = self._delay
        return {j: pick_stamp(h, time_boot_ms - delay[j]) for j, h in self._history.items() if h}

    def answered(self, time_boot_ms: int) -> list[int]:
        return [j for j, st in self.pick(time_boot_ms).items() if st.time_boot_ms >= time_boot_ms]

    def fresh(self, now_ms: int) -> dict:
        self._release(now_ms)
        return super().fresh(now_ms)
