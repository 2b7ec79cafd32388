"""Cheap always-on loop-timing counters of the plant (no I/O but in :meth:`LoopStats.write`).

For every vehicle the plant notes the wall time at which it sent the ATTITUDE_QUATERNION
of a control step and the wall time at which the setpoint stamped with that step arrived:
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
"""

from __future__ import annotations

import json
import resource
import time
from array import array
from pathlib import Path

import numpy as np

from loadshare.bridge.mav import NOT_A_SAMPLE_MS

__all__ = ["LoopStats", "percentiles"]


def percentiles(values, qs=(50.0, 99.0)) -> dict[str, float | None]:
    """``{"p50": …, "p99": …, "max": …, "count": n}`` of ``values`` (None when empty)."""
    a = np.asarray(values, dtype=float)
    out: dict[str, float | None] = {f"p{q:g}": (float(np.percentile(a, q)) if a.size else None) for q in qs}
    out["max"] = float(a.max()) if a.size else None
    out["count"] = int(a.size)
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
        self.latency_s = array("d")
        """Telemetry-to-setpoint latencies [s wall] of active vehicles."""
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
                self.latency_s.append((time.monotonic() if now is None else now) - self.sent_wall[i])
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
        lat = percentiles(np.asarray(self.latency_s) * 1e3, (50.0, 90.0, 99.0))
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

    def write(self, path: Path, ts: float, steps_done: int) -> None:
        """Write :meth:`summary` as JSON to ``path``."""
        Path(path).write_text(json.dumps(self.summary(ts, steps_done), indent=2) + "\n")
