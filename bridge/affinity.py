"""CPU pinning of a process's loop (``--cpus``, Linux).

On a small machine the scheduler wakes a process on the core of the process that woke it
(wake-affine): the agent host woken by the plant's telemetry waits until the plant blocks,
though the other core is idle. Pinning the plant and the agent hosts to different cores
lets them work at the same time (docs/benchmarks.md: real time n = 8 at 100 Hz, median
telemetry-to-setpoint latency ≈ 2.3 ms unpinned, ≈ 1.1-1.3 ms pinned; a pinned process
cannot dodge other work on its core, so single stalls can be longer). ``loadshare run
--pin-cpus`` plans it (:func:`plan_pinning`); ``loadshare plant`` pins itself first thing
(it starts no threads), ``loadshare agent`` pins its loop's thread once its shared Zenoh
session is open, so Zenoh's own threads stay free to run on any core (:func:`pin` pins the
calling thread and the threads it starts later).

In lockstep the plant and the agent hosts also run under ``SCHED_BATCH`` (:func:`batch_scheduling`):
a UDP datagram wakes its receiver as a synchronous wake-up, which the scheduler places on the sender's
core, and under the default policy the woken process preempts the sender there. A lockstep step is a
chain of such bursts (the plant's n samples, the host's n setpoints), so each datagram of a burst
cost a switch to the receiver and back (the agent host's 8 setpoint sends: ≈ 42 µs each instead of
≈ 4 µs, docs/benchmarks.md, issue 22 fifth session). A ``SCHED_BATCH`` process woken by a datagram
does not preempt the running one (it runs at the next tick or where a core is free), so a burst
completes and its receiver takes it in one pass. Lockstep has no deadline, only throughput: the
policy made for it. Real time keeps the default policy (a wake-up there is a deadline).
"""

from __future__ import annotations

import os
from collections.abc import Sequence

from loadshare.bridge.errors import UserError

__all__ = ["parse_cpus", "format_cpus", "pin", "available_cpus", "plan_pinning", "batch_scheduling"]


def available_cpus() -> list[int]:
    """The cores this process may run on, ascending (all of ``os.cpu_count()`` off Linux)."""
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


def parse_cpus(text: str) -> tuple[int, ...]:
    """``"1"`` or ``"0,2"`` → (1,) / (0, 2); a one-line :class:`UserError` names what is wrong."""
    try:
        cpus = tuple(sorted({int(x) for x in str(text).split(",") if x.strip() != ""}))
    except ValueError:
        raise UserError(f"--cpus {text!r}: expected core numbers like 0 or 0,2") from None
    if not cpus:
        raise UserError(f"--cpus {text!r}: expected core numbers like 0 or 0,2")
    allowed = available_cpus()
    bad = [c for c in cpus if c not in allowed]
    if bad:
        raise UserError(f"--cpus {text!r}: core(s) {bad} not available here (available: {allowed})")
    return cpus


def format_cpus(cpus: Sequence[int]) -> str:
    """The ``--cpus`` text of ``cpus`` (inverse of :func:`parse_cpus`): (0, 2) → ``"0,2"``."""
    return ",".join(map(str, cpus))


def pin(cpus: Sequence[int]) -> None:
    """Run this process (the calling thread and the threads it starts later) on ``cpus`` only."""
    if not hasattr(os, "sched_setaffinity"):
        raise UserError("--cpus needs Linux (os.sched_setaffinity)")
    try:
        os.sched_setaffinity(0, set(cpus))
    except OSError as exc:
        raise UserError(f"--cpus {format_cpus(cpus)}: {exc.strerror}") from None


def plan_pinning(hosts: int, cpus: Sequence[int]) -> tuple[tuple[int, ...], list[tuple[int, ...]]]:
    """Cores of the plant and of each of ``hosts`` agent host processes.

    The plant gets the first core; the agent hosts share the others, one core each in turn.

    Raises
    ------
    UserError
        Fewer than two cores: nothing to separate.
    """
    cpus = sorted(cpus)
    if len(cpus) < 2:
        raise UserError(f"--pin-cpus needs at least 2 cores (available: {cpus})")
    rest = cpus[1:]
    return (cpus[0],), [(rest[k % len(rest)],) for k in range(hosts)]


def batch_scheduling() -> bool:
    """Run this process (the calling thread and the threads it starts later) under ``SCHED_BATCH`` (Linux).

    For lockstep loops (module docstring): its wake-ups by a datagram no longer preempt the process that
    sent it. Call it before starting threads that should inherit it. Returns True when the policy is set,
    False where the platform has none (the process then keeps its policy: this changes speed only, never
    results).
    """
    if not (hasattr(os, "sched_setscheduler") and hasattr(os, "SCHED_BATCH")):
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    except OSError:
        return False
    return True
