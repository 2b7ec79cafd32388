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
"""

from __future__ import annotations

import os
from collections.abc import Sequence

from loadshare.bridge.errors import UserError

__all__ = ["parse_cpus", "format_cpus", "pin", "available_cpus", "plan_pinning"]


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
