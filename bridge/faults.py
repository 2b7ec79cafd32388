"""Injected faults on the Zenoh neighbour bus (per edge, on the receiving side) and the shared draw.

Every random decision is a pure function of (seed, the edge or vehicle, the message's stamp),
:func:`uniform`, so a lockstep run with faults is as repeatable as one without: what is lost
does not depend on timing or on how many messages went before.

:class:`FaultyNeighbourBus` is a :class:`loadshare.bridge.neighbours.NeighbourBus` whose
subscriber callbacks pass each neighbour message through the edge's faults first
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
import threading
import time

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


class _Held:
    """A held sample: the bytes of a Zenoh payload with the accessor the callback uses."""

    __slots__ = ("payload",)

    class _Bytes:
        __slots__ = ("b",)

        def __init__(self, b: bytes):
            self.b = b

        def to_bytes(self) -> bytes:
            return self.b

    def __init__(self, b: bytes):
        self.payload = self._Bytes(b)


class FaultyNeighbourBus(NeighbourBus):
    """A neighbour bus with the receiver-side edge faults of ``faults`` (see the module notes).

    Parameters are those of :class:`NeighbourBus` plus ``faults`` (``sc.faults``). With the
    'wall' clock only loss and partition apply (latency needs the shared sim clock).
    """

    def __init__(self, *args, faults, **kwargs):
        super().__init__(*args, **kwargs)
        self.edge_faults = EdgeFaults(faults, self.agent_id)
        self._held: list[tuple[int, int, object]] = []  # (visible_at_ms, sender, sample)
        self._held_lock = threading.Lock()
        self._inner: dict[int, object] = {}
        for name in ("fault_dropped", "fault_partitioned", "fault_delayed"):
            self._counters[name] = 0

    def _make_callback(self, key_id: int):
        inner = super()._make_callback(key_id)
        self._inner[key_id] = inner
        ef = self.edge_faults
        counters, cond = self._counters, self._cond
        delay = ef.delay_ms(key_id) if self.clock == "sim" else 0

        def on_sample(sample) -> None:
            data = sample.payload.to_bytes()
            try:
                st = decode_state(data, time.monotonic())
            except DecodeError:
                inner(_Held(data))  # the bus counts it
                return
            reason = ef.verdict(key_id, st.time_boot_ms)
            if reason is not None:
                with cond:
                    counters[reason] += 1
                return
            if delay:
                with self._held_lock:
                    self._held.append((st.time_boot_ms + delay, key_id, _Held(data)))
                with cond:
                    counters["fault_delayed"] += 1
                return
            inner(sample)

        return on_sample

    def _release(self, now_ms: int) -> None:
        """Hand every held message visible at ``now_ms`` to the bus, in arrival order."""
        with self._held_lock:
            due = [h for h in self._held if h[0] <= now_ms]
            if due:
                self._held = [h for h in self._held if h[0] > now_ms]
        for _, key_id, sample in due:
            self._inner[key_id](sample)

    def wait_for(self, time_boot_ms: int, timeout_s: float, *, skip_stale: bool = True):
        """As :meth:`NeighbourBus.wait_for`, for the messages visible at ``time_boot_ms``.

        Waits (bounded) for each neighbour's message stamped ``time_boot_ms − latency`` unless the
        fault drops it; returns what is visible.
        """
        ef = self.edge_faults
        deadline = time.monotonic() + timeout_s
        need = {}
        for j in self.neighbours:
            target = time_boot_ms - ef.delay_ms(j) if self.clock == "sim" else time_boot_ms
            if target < 0 or ef.verdict(j, target) is not None:
                continue
            need[j] = target
        while True:
            self._release(time_boot_ms)
            with self._cond:
                hist = self._history
                missing = []
                for j, target in need.items():
                    h = hist[j]
                    if h and h[-1].time_boot_ms >= target:
                        continue
                    if (skip_stale and h and self.clock == "sim"
                            and time_boot_ms - h[-1].time_boot_ms > self._staleness_ms):
                        continue
                    missing.append(j)
            if not missing:
                break
            if time.monotonic() >= deadline or self._session is None:
                with self._cond:
                    self._counters["wait_timeouts"] += 1
                break
            time.sleep(0.0002)
        out = {}
        with self._cond:
            for j, h in self._history.items():
                if h:
                    out[j] = pick_stamp(h, need.get(j, time_boot_ms - ef.delay_ms(j)))
        return out

    def fresh(self, now_ms: int):
        """As :meth:`NeighbourBus.fresh`, after releasing the messages visible at ``now_ms``."""
        self._release(now_ms)
        return super().fresh(now_ms)
