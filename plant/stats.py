"""Cheap always-on loop-timing counters of the plant (no I/O but in :meth:`LoopStats.write`).

For every vehicle the plant notes the wall time at which it sent the ATTITUDE_QUATERNION
of a control step and the wall time at which the setpoint stamped with that step arrived (the
server's: the wake-up of the receive pass that read it, one clock reading for all its datagrams):
the difference is the telemetry-to-setpoint latency seen at the plant. A step whose
setpoint had not arrived when the next step's attitude went out is a missed deadline
(only counted while the vehicle is active, i.e. armed in OFFBOARD/GUIDED, and once the swarm's
loop runs: from the ``loop`` mark, the first moment after the gate at which every active
vehicle's client has answered a sample — before it, a client still confirming its mode streams
lifecycle setpoints, which answer no sample and are no deadline; a client that never answers
keeps the window from starting, so its run does not hold). Those are the *steady-state*
deadlines (``missed_deadlines``, ``missed_per_vehicle``, ``deadlines_per_vehicle``).

The *start-up* deadlines are counted apart, per vehicle (``startup_missed_per_vehicle``,
``startup_deadlines_per_vehicle``): from the vehicle's first answer to a sample while it is
active (its client controls it) until the ``loop`` mark — the time in which some but not every
agent controls, before and just after the start gate. At exit the plant writes the summary to
``plant_stats.json`` in its ``--out`` directory.

The state is bounded whatever the run's length: latencies go into a fixed-size histogram
(:class:`LogHistogram`, 2.3 % wide bins from 1 µs to 100 s, exact count, sum and max), so a run of
hours keeps the same few kilobytes as a run of seconds; the percentiles it reports are exact to
within one bin.
"""

from __future__ import annotations

import json
import math
import resource
import time
from array import array
from pathlib import Path

import numpy as np

from loadshare.bridge.mav import NOT_A_SAMPLE_MS

__all__ = ["LoopStats", "LogHistogram", "percentiles"]


def percentiles(values, qs=(50.0, 99.0)) -> dict[str, float | None]:
    """``{"p50": …, "p99": …, "max": …, "count": n}`` of ``values`` (None when empty)."""
    a = np.asarray(values, dtype=float)
    out: dict[str, float | None] = {f"p{q:g}": (float(np.percentile(a, q)) if a.size else None) for q in qs}
    out["max"] = float(a.max()) if a.size else None
    out["count"] = int(a.size)
    return out


class LogHistogram:
    """Streaming summary of positive values: logarithmic bins of fixed count, exact count, sum, min and max.

    Memory is fixed (``decades * bins_per_decade + 2`` counters) however many values are added;
    :meth:`percentile` interpolates inside the bin that holds the quantile, so it is within
    one bin width (``10 ** (1 / bins_per_decade)`` − 1 relative, 2.3 % by default) of the exact
    value, and never outside the observed ``[min, max]``.

    Parameters
    ----------
    low : float
        Lower edge of the first bin (values below, zero included, fall in an underflow bin).
    decades : int
        Bins cover ``low`` … ``low · 10**decades``; larger values fall in an overflow bin.
    bins_per_decade : int
        Resolution.
    """

    def __init__(self, low: float = 1e-6, decades: int = 8, bins_per_decade: int = 100):
        if not (low > 0 and decades > 0 and bins_per_decade > 0):
            raise ValueError("low, decades and bins_per_decade must be > 0")
        self.low = float(low)
        self.per_decade = int(bins_per_decade)
        self.nbins = int(decades) * self.per_decade
        self._log_low = math.log10(self.low)
        self.counts = array("q", bytes(8 * (self.nbins + 2)))
        """counts[0]: below ``low``; counts[1 + b]: bin b; counts[-1]: above the last edge."""
        self.count = 0
        self.total = 0.0
        self.min = math.inf
        self.max = -math.inf

    def add(self, x: float) -> None:
        """Count one value."""
        self.count += 1
        self.total += x
        if x < self.min:
            self.min = x
        if x > self.max:
            self.max = x
        if x < self.low:
            self.counts[0] += 1
            return
        b = int((math.log10(x) - self._log_low) * self.per_decade)
        self.counts[1 + b if b < self.nbins else self.nbins + 1] += 1

    def _edge(self, b: int) -> float:
        return 10.0 ** (self._log_low + b / self.per_decade)

    def percentile(self, q: float) -> float | None:
        """The ``q``-th percentile (0 … 100), None when empty."""
        if self.count == 0:
            return None
        if q <= 0 or q >= 100:
            return float(self.min if q <= 0 else self.max)
        rank = q / 100.0 * (self.count - 1)  # as numpy's default (linear) on the sorted values
        seen = 0
        for slot, c in enumerate(self.counts):
            if c and seen + c > rank:
                if slot == 0:
                    lo, hi = self.min, min(self.low, self.max)
                elif slot == self.nbins + 1:
                    lo, hi = max(self._edge(self.nbins), self.min), self.max
                else:
                    lo, hi = max(self._edge(slot - 1), self.min), min(self._edge(slot), self.max)
                frac = (rank - seen + 0.5) / c
                return float(min(max(lo + (hi - lo) * frac, self.min), self.max))
            seen += c
        return float(self.max)

    def summary(self, qs=(50.0, 99.0), scale: float = 1.0) -> dict[str, float | None]:
        """``{"p50": …, "max": …, "mean": …, "count": n}`` as :func:`percentiles`, values times ``scale``."""
        out: dict[str, float | None] = {}
        for q in qs:
            v = self.percentile(q)
            out[f"p{q:g}"] = None if v is None else v * scale
        out["max"] = self.max * scale if self.count else None
        out["mean"] = self.total / self.count * scale if self.count else None
        out["count"] = self.count
        return out


def _cpu_s() -> float:
    """CPU time [s] of this process so far (user + system)."""
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


class LoopStats:
    """Per-vehicle attitude-sent / setpoint-received bookkeeping.

    Parameters
    ----------
    n : int
        Number of vehicles.
    """

    def __init__(self, n: int):
        self.sent_stamp = [-1] * n
        self.sent_wall = [0.0] * n
        self.pending = [False] * n
        self.latency_s = LogHistogram()
        """Telemetry-to-setpoint latencies [s wall] of active vehicles (fixed-size histogram)."""
        self.missed = [0] * n
        """Steady-state missed deadlines per vehicle (from the ``loop`` mark)."""
        self.deadlines = [0] * n
        """Steady-state deadlines per vehicle (samples sent to it while active in the window)."""
        self.startup_missed = [0] * n
        """Start-up missed deadlines per vehicle (it answers samples, not every vehicle does yet)."""
        self.startup_deadlines = [0] * n
        """Start-up deadlines per vehicle."""
        self.answering = [False] * n
        """Vehicle answered a sample while active (its client controls it), at any time."""
        self.ended = False
        """The ``end`` or ``leaving`` mark passed: no deadline counts any more."""
        self.in_loop = [False] * n
        """Vehicle answered a sample inside the measured window."""
        self.active = [False] * n
        """Vehicle was active when its last attitude went out."""
        self.looping = False
        """Every active vehicle's client answers samples (the ``loop`` mark): deadlines count."""
        self.late = 0
        """Setpoints that arrived after the next attitude had gone out (counted in ``missed`` already)."""
        self.marks: dict[str, float] = {}
        self.cpu_marks: dict[str, float] = {}
        """Process CPU time [s, user + system] at each mark."""
        self.counting = False
        """Latencies and deadlines count only between the ``gate_open`` and ``end`` marks."""

    def on_attitude(self, i: int, stamp_ms: int, active: bool, now: float | None = None) -> None:
        """Vehicle ``i`` sent the ATTITUDE_QUATERNION stamped ``stamp_ms`` [ms]."""
        if stamp_ms == self.sent_stamp[i] and self.pending[i]:
            return  # a repeat (lockstep gate: stamp 0 is sent every tick) keeps the first send time
        if active and self.active[i] and not self.ended:  # the previous sample's deadline is due now
            if self.counting and self.looping:
                self.deadlines[i] += 1
                self.missed[i] += self.pending[i]
            elif self.answering[i] and not self.looping:
                self.startup_deadlines[i] += 1
                self.startup_missed[i] += self.pending[i]
        self.active[i] = active
        self.sent_stamp[i] = stamp_ms
        self.sent_wall[i] = time.monotonic() if now is None else now
        self.pending[i] = active

    def on_setpoint(self, i: int, stamp_ms: int, now: float | None = None) -> None:
        """Vehicle ``i`` received a setpoint stamped ``stamp_ms`` [ms]."""
        if stamp_ms == NOT_A_SAMPLE_MS and self.counting and self.in_loop[i]:
            # a client that answered samples in the window went back to its lifecycle stream
            # (stamp NOT_A_SAMPLE_MS): the swarm is leaving, the measured window ends here
            self.mark("leaving")
        if self.pending[i] and stamp_ms == self.sent_stamp[i]:
            self.pending[i] = False
            self.answering[i] = True
            if self.counting:
                self.latency_s.add((time.monotonic() if now is None else now) - self.sent_wall[i])
                if not self.in_loop[i]:
                    self.in_loop[i] = True
                    if not self.looping and all(a or not act for a, act in zip(self.in_loop, self.active, strict=True)):
                        self.looping = True
                        self.mark("loop")

    def mark(self, name: str) -> None:
        """Remember the wall time [s, monotonic] of an event (``gate_open``, ``loop``, ``end``, ``leaving``)."""
        self.marks[name] = time.monotonic()
        self.cpu_marks[name] = _cpu_s()
        if name == "gate_open":
            self.counting = True
        elif name in ("end", "leaving"):
            self.counting = False
            self.ended = True

    def summary(self, ts: float, steps_done: int) -> dict:
        """JSON-ready summary; latencies in ms."""
        lat = self.latency_s.summary((50.0, 90.0, 99.0), scale=1e3)
        ru = resource.getrusage(resource.RUSAGE_SELF)
        out = {
            "latency_ms": lat,
            "missed_deadlines": int(sum(self.missed)),
            "missed_per_vehicle": list(self.missed),
            "deadlines_per_vehicle": list(self.deadlines),
            "startup_missed_per_vehicle": list(self.startup_missed),
            "startup_deadlines_per_vehicle": list(self.startup_deadlines),
            "control_period_s": ts,
            "steps": steps_done,
            "cpu_user_s": ru.ru_utime,
            "cpu_system_s": ru.ru_stime,
            "max_rss_kb": ru.ru_maxrss,
            "marks_monotonic_s": dict(self.marks),
        }
        last = self.marks.get("leaving", self.marks.get("end"))
        last = time.monotonic() if last is None else last  # end of the measured window
        if "gate_open" in self.marks:
            out["measured_wall_s"] = last - self.marks["gate_open"]
        if "loop" in self.marks:
            out["loop_after_gate_s"] = self.marks["loop"] - self.marks["gate_open"]
            out["deadline_window_s"] = last - self.marks["loop"]
        if "gate_open" in self.marks and "end" in self.marks:
            wall = self.marks["end"] - self.marks["gate_open"]
            out["stepping_wall_s"] = wall
            out["realtime_factor"] = steps_done * ts / wall if wall > 0 else None
            cpu = self.cpu_marks["end"] - self.cpu_marks["gate_open"]
            out["stepping_cpu_s"] = cpu
            out["cpu_per_step_ms"] = 1e3 * cpu / steps_done if steps_done > 0 else None
        return out

    def write(self, path: Path, ts: float, steps_done: int, extra: dict | None = None) -> None:
        """Write :meth:`summary` (and the keys of ``extra``, e.g. the server's ``gc`` counts) as JSON to ``path``."""
        Path(path).write_text(json.dumps({**self.summary(ts, steps_done), **(extra or {})}, indent=2) + "\n")
