"""The machine's own stalls: how late a lone process that sleeps to every 10 ms mark wakes up.

A stall longer than a control period misses a deadline whatever the swarm does, so real-time
figures are read next to this probe. Two uses, one home:

* ``loadshare bench`` times the probe alone (:func:`timer_lateness_ms`: nothing else of the
  bench runs meanwhile, the floor under any real-time row);
* ``loadshare run --realtime`` runs it as a process of its own beside the swarm
  (``python -m loadshare.tools.stalls FILE``, stopped with SIGTERM), which streams every
  wake-up (monotonic time [s], lateness [ms]) to ``FILE`` (float64 pairs, flushed every second, so
  its memory stays flat over a run of any length); the run then summarizes the
  wake-ups of the same windows as its deadlines (:func:`window_summary`).
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from array import array
from pathlib import Path
from typing import Any

import numpy as np

from loadshare.plant.stats import percentiles

__all__ = ["TIMER_PERIOD_S", "LATE_MS", "STALL_KEEP_MS", "lateness_summary", "lateness_text", "timer_lateness_ms", "FLUSH_ROWS", "probe", "read_wakeups",
           "window_summary", "main"]

TIMER_PERIOD_S = 0.01
"""Period of the probe [s]: the 100 Hz control period of the paper scenarios."""
LATE_MS = (2.0, 5.0, 10.0)
"""Lateness thresholds [ms] counted by :func:`lateness_summary`."""
STALL_KEEP_MS = 1.0
"""Wake-ups later than this [ms] are kept one by one (``stalls_ms``): the rules count those later than a row's slack."""


def lateness_summary(late_ms) -> dict[str, Any]:
    """min / p50 / p99 / p99.9 / max of wake-up lateness [ms], the counts later than each of :data:`LATE_MS`,
    ``count`` and ``stalls_ms``, every lateness above :data:`STALL_KEEP_MS` (sorted)."""
    out: dict[str, Any] = percentiles(late_ms, (50.0, 99.0, 99.9))
    out["min"] = min(late_ms) if len(late_ms) else None
    out["over_ms"] = {f"{t:g}": sum(1 for x in late_ms if x > t) for t in LATE_MS}
    out["count"] = len(late_ms)
    out["stalls_ms"] = sorted(round(float(x), 3) for x in late_ms if x > STALL_KEEP_MS)
    return out


def _fmt(v: Any, nd: int = 2) -> str:
    return "–" if v is None else f"{v:.{nd}f}"


def lateness_text(w: dict[str, Any]) -> str:
    """``p50 / p99 / p99.9 / max (> 2 ms: c, …)`` of a :func:`lateness_summary`, as ``loadshare bench`` prints it."""
    over = ", ".join(f"> {t} ms: {c}" for t, c in w["over_ms"].items())
    return (f"{_fmt(w.get('p50'), 3)} / {_fmt(w.get('p99'), 3)} / {_fmt(w.get('p99.9'), 3)} / {_fmt(w.get('max'))} "
            f"({over})")


def _wakeups(until, period_s: float, on_wake) -> None:
    """Sleep to every ``period_s`` mark while ``until()`` is false; ``on_wake(now, late_ms)`` at each."""
    mark = time.monotonic() + period_s
    while not until(mark):
        time.sleep(max(0.0, mark - time.monotonic()))
        now = time.monotonic()
        on_wake(now, 1e3 * (now - mark))
        mark += period_s
        if now > mark:  # overslept a whole period: the next mark from now (one count per stall)
            mark = now + period_s


def timer_lateness_ms(duration_s: float, period_s: float = TIMER_PERIOD_S) -> dict[str, Any]:
    """How late this process wakes from ``time.sleep`` to each ``period_s`` mark over ``duration_s``.

    Nothing else of the bench runs meanwhile: the figures are the machine's own scheduling stalls
    (a virtual machine's vCPU descheduled, other tenants), the floor under any real-time row.
    """
    late: list[float] = []
    t_end = time.monotonic() + duration_s
    _wakeups(lambda mark: mark >= t_end, period_s, lambda now, ms: late.append(ms))
    return lateness_summary(late)


FLUSH_ROWS = 100
"""The probe writes its wake-ups to its file every this many rows (1 s at 10 ms): its memory stays
bounded over a run of any length, and a killed probe loses at most this many rows."""


def probe(path: Path, period_s: float = TIMER_PERIOD_S) -> None:
    """Record every wake-up to ``path`` until SIGTERM/SIGINT.

    The file is a flat sequence of float64 pairs (monotonic time [s], lateness [ms]) in the
    machine's byte order, appended every :data:`FLUSH_ROWS` rows and at the end (read it with
    :func:`read_wakeups`).
    """
    stop = []
    rec = array("d")

    def _stop(signum, frame):
        stop.append(signum)

    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, _stop)

    with open(path, "wb") as f:

        def _wake(now: float, ms: float) -> None:
            rec.append(now)
            rec.append(ms)
            if len(rec) >= 2 * FLUSH_ROWS:
                rec.tofile(f)
                f.flush()
                del rec[:]

        _wakeups(lambda mark: bool(stop), period_s, _wake)
        rec.tofile(f)


def read_wakeups(path: Path) -> np.ndarray | None:
    """The rows (monotonic time [s], lateness [ms]) a :func:`probe` wrote to ``path``, shape (k, 2);
    a torn last row is dropped. ``None`` when the file is missing or unreadable."""
    try:
        flat = np.fromfile(path, dtype=np.float64)
    except (OSError, ValueError):
        return None
    return flat[: len(flat) // 2 * 2].reshape(-1, 2)


def window_summary(path: Path, start: float | None, end: float | None) -> dict[str, Any] | None:
    """:func:`lateness_summary` of the wake-ups recorded in ``path`` within [start, end) [s, monotonic].

    ``None`` bounds are open; ``None`` is returned when the file is missing or unreadable.
    """
    rows = read_wakeups(path)
    if rows is None:
        return None
    t = rows[:, 0]
    keep = np.ones(len(t), dtype=bool)
    if start is not None:
        keep &= t >= start
    if end is not None:
        keep &= t < end
    out = lateness_summary(rows[keep, 1].tolist())
    out["wall_s"] = float(t[keep][-1] - t[keep][0]) if keep.sum() > 1 else 0.0
    return out


def main(argv: list[str] | None = None) -> int:
    """``python -m loadshare.tools.stalls FILE [--period S]``: the probe beside a run (stop it with SIGTERM)."""
    p = argparse.ArgumentParser(prog="loadshare.tools.stalls", description=__doc__.splitlines()[0])
    p.add_argument("file", type=Path, help="where the wake-ups go (float64 pairs)")
    p.add_argument("--period", type=float, default=TIMER_PERIOD_S, help="probe period [s] (default 0.01)")
    args = p.parse_args(argv)
    if not args.period > 0:
        print("loadshare.tools.stalls: error: --period must be > 0", file=sys.stderr)
        return 2
    probe(args.file, args.period)
    return 0


if __name__ == "__main__":
    sys.exit(main())
