"""Python's cyclic garbage collector taken over by a real-time loop: it runs between steps, not inside a burst.

A real-time process of the swarm (the plant, an agent host) works in bursts: one step's samples go out, the
setpoints come back, then nothing until the next step. CPython's automatic collector runs whenever the
allocations of containers exceed the frees by ``gc.get_threshold()[0]`` (700), inside a burst as often as
between two, and a generation-2 collection walks every tracked object: on an agent host of 32 agents it
took 22–111 ms in a 20 s real-time run at n = 64 (more than a 50 Hz period, so every hosted agent after it
missed its deadline; docs/benchmarks.md, "Issue 22, fourth session").

:class:`GcSchedule` keeps CPython's own rule of *which* generation is due (:func:`due_generation`: the
counts and thresholds of ``gc.get_count()`` / ``gc.get_threshold()``) and changes *when* it runs: the loop
calls :meth:`GcSchedule.before_sleep` before it waits for input, and a due collection runs only if the
wait ahead is at least :data:`QUIET_S` long and nothing is readable yet. A loop that never idles (more
input than it can serve) still collects once the youngest generation's count exceeds
:data:`FORCE_FACTOR` × its threshold, so garbage stays bounded. :meth:`GcSchedule.start` first freezes the
start-up heap (``gc.freeze()``: modules, scenario, sockets, the agents live as long as the process), so
the collections walk only what the loop allocated since.

The decisions are pure functions of the counts, the wait ahead and the readiness (tested with fake counts
and fake time, ``tests/test_gc_schedule.py``); the ``gc`` module is only called through the injected
callables.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable, Sequence

__all__ = ["QUIET_S", "FORCE_FACTOR", "due_generation", "GcSchedule"]

QUIET_S = 0.002
"""A due collection runs before a wait of at least this many wall seconds [s]. A young collection of a
frozen heap takes 0.1–0.4 ms on the 2-core machine (measured with ``gc.callbacks``); 2 ms keeps it out of
the gaps between two datagrams of one burst (the plant sends 64 samples in about 2.6 ms)."""
FORCE_FACTOR = 10
"""A loop that never waits long enough collects anyway once the youngest generation's count exceeds this
many times its threshold (7 000 containers with CPython's default of 700)."""


def due_generation(counts: Sequence[int], thresholds: Sequence[int]) -> int | None:
    """The generation CPython's automatic collector would collect at these counts (None: none is due).

    As ``gc``'s own rule: a collection is due once the youngest generation's count exceeds its threshold;
    it collects the oldest generation whose count exceeds its threshold (a generation's count is the number
    of collections of the next younger one since it was last collected). A threshold of 0 disables.
    """
    c0, t0 = counts[0], thresholds[0]
    if t0 <= 0 or c0 <= t0:
        return None
    for g in (2, 1):
        if 0 < thresholds[g] < counts[g]:
            return g
    return 0


class GcSchedule:
    """Runs the due collections of one loop between its bursts (see the module docstring).

    Parameters
    ----------
    quiet_s : float
        Shortest wait ahead [s] before which a due collection runs.
    force_factor : float
        A due collection runs anyway once the youngest count exceeds this many times its threshold.
    thresholds : sequence of 3 int, optional
        CPython's thresholds to apply (default ``gc.get_threshold()`` at construction).
    counts, collect, freeze, unfreeze, enable, disable, clock : callables
        The ``gc`` functions and a monotonic clock [s] (injected: unit tests pass fakes).

    Attributes
    ----------
    collections : list of int
        Collections run per generation.
    forced : int
        Collections run inside a burst because the loop did not idle (:data:`FORCE_FACTOR`).
    total_s, max_s : float
        Wall time spent collecting [s], in total and the longest one.
    """

    def __init__(self, *, quiet_s: float = QUIET_S, force_factor: float = FORCE_FACTOR,
                 thresholds: Sequence[int] | None = None,
                 counts: Callable[[], Sequence[int]] = gc.get_count, collect: Callable[[int], int] = gc.collect,
                 freeze: Callable[[], None] = gc.freeze, unfreeze: Callable[[], None] = gc.unfreeze,
                 enable: Callable[[], None] = gc.enable,
                 disable: Callable[[], None] = gc.disable, clock: Callable[[], float] = time.perf_counter):
        if not quiet_s >= 0 or not force_factor >= 1:
            raise ValueError(f"need quiet_s >= 0 and force_factor >= 1, got {quiet_s!r}, {force_factor!r}")
        self.quiet_s = float(quiet_s)
        self.force_factor = float(force_factor)
        self.thresholds = tuple(gc.get_threshold() if thresholds is None else thresholds)
        self._counts, self._collect, self._freeze, self._unfreeze = counts, collect, freeze, unfreeze
        self._enable, self._disable, self._clock = enable, disable, clock
        self.collections = [0, 0, 0]
        self.forced = 0
        self.total_s = 0.0
        self.max_s = 0.0
        self.running = False

    def start(self) -> None:
        """Collect the start-up's garbage, freeze what is left (it lives as long as the process), and turn
        the automatic collector off: from now on the loop's :meth:`before_sleep` collects."""
        self._collect(2)
        self._freeze()
        self._disable()
        self.running = True

    def stop(self) -> None:
        """Give the collector back to CPython: the frozen heap unfrozen, automatic collection on again (a
        process that goes on, e.g. a test that ran a host loop in its own process, collects as before)."""
        if self.running:
            self._unfreeze()
            self._enable()
            self.running = False

    def before_sleep(self, sleep_s: float | None, readable: Callable[[], bool]) -> int | None:
        """The loop is about to wait up to ``sleep_s`` [s] (None: no bound) for input: collect if due now.

        ``readable()`` says whether input is already waiting (asked only when a collection is due and the
        wait is long enough). Returns the generation collected, or None.
        """
        if not self.running:
            return None
        counts = self._counts()
        gen = due_generation(counts, self.thresholds)
        if gen is None:
            return None
        quiet = (sleep_s is None or sleep_s >= self.quiet_s) and not readable()
        if not quiet:
            if counts[0] <= self.force_factor * self.thresholds[0]:
                return None  # inside a burst: later, when the loop idles
            self.forced += 1
        t0 = self._clock()
        self._collect(gen)
        dt = self._clock() - t0
        self.collections[gen] += 1
        self.total_s += dt
        self.max_s = max(self.max_s, dt)
        return gen

    def summary(self) -> dict:
        """JSON-ready counts and times [ms]."""
        return {"collections": list(self.collections), "forced": self.forced,
                "total_ms": 1e3 * self.total_s, "max_ms": 1e3 * self.max_s}
