"""``loadshare bench``: how fast the loop closes and how far the swarm scales, against the floor.

One invocation measures, on the machine it runs on:

1. **floor** — the in-process reference run (:func:`loadshare.tools.reference.run_reference`)
   of the scenario for every n (sim/wall ratio), a raw UDP loopback round trip between
   two Python processes (p50/p99) and the machine's own stalls: how late a lone process that
   sleeps to every 10 ms mark wakes up (:func:`loadshare.tools.stalls.timer_lateness_ms`; a
   stall longer than a period misses a deadline whatever the swarm does);
2. **lockstep** — ``loadshare run --lockstep`` for every n: sim/wall ratio of the stepping
   phase (the plant's ``plant_stats.json``; the run's own ``realtime_factor`` includes the
   stop) and its ratio to the in-process floor of the same n, measured just before and just
   after the row (:func:`bracketed_floor`: this machine's speed moves by ×2 within a minute),
   CPU per control step;
3. **realtime** — ``loadshare run --realtime`` at each control rate for every n (the scenario scaled
   to that n the paper's way, :func:`scaled_to_n`, so that the row measures a swarm that flies): the plant's
   telemetry-to-setpoint latency (p50/p99/max) and missed deadlines, the Zenoh neighbour
   message latency (agents' ``--stats-dir`` records: publish → subscriber receipt), CPU and
   RSS of the plant and the agents (``/proc/<pid>/stat`` and ``status`` while running);
4. the largest n that holds real time at each rate (p99 below one control period, no
   missed deadline, no overrun);
5. **micro** — the cost of every operation of one lockstep step, timed alone in this process
   (:mod:`loadshare.tools.micro`: pymavlink encode and parse, the plant's setpoint handling and
   dynamics, the control law, the neighbour bus, a datagram), their sum for the key lockstep
   n beside that row's measured CPU per step (timed right after that row): what the step spends around
   its operations.

Every row runs in one of two agent layouts: ``hosted`` (``loadshare run``'s own choice of
agent host processes for this machine) or ``per-agent`` (``--agent-hosts n``: one process
per agent, the layout of real autopilots); the key rows (:data:`KEY_ROWS`) run in both, side
by side. Each row records its layout (``layout``, ``agent_hosts``, ``agents_per_host``), the
time from ``loadshare run`` starting to the swarm up (``startup_s``: the plant's
``gate_open`` event) and the peak resident memory of all its processes (``total_rss_mb``).
Progress is read from the plant's JSON-lines events, never from its log.

Everything goes into ``--out DIR``: ``bench.json``, ``bench.md`` and one run directory per
measurement. Benchmarks are not tests: nothing here asserts a figure.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import re
import socket
import subprocess
import sys
import threading
import time
import tomllib
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from loadshare.agents.control import design_loop_gain
from loadshare.bridge.errors import UserError
from loadshare.bridge.events import EventReader, read_events
from loadshare.bridge.scenario import Scenario, load_scenario, parse_scenario
from loadshare.plant.stats import percentiles
from loadshare.tools import micro
from loadshare.tools.procs import Overrides, RunOptions, command_line, descendants, events_path, role_of, run_command
from loadshare.tools.reference import run_reference
from loadshare.tools.scenario_text import with_keys
from loadshare.tools.stalls import TIMER_PERIOD_S, lateness_summary, lateness_text, timer_lateness_ms

__all__ = [
    "add_arguments", "run", "parse_proc_stat", "parse_proc_status", "neighbour_latencies_ms",
    "largest_holding", "markdown_table", "scenario_text_with_rate", "plan_rows", "layout_label", "micro_part",
    "scaled_to_n", "row_scenario_text", "scenario_lines",
    "lateness_summary", "timer_lateness_ms", "verdicts", "TARGETS",
]

HOSTED, PER_AGENT, HOSTS = "hosted", "per-agent", "hosts="
"""Agent layouts of a row: ``loadshare run``'s own host count, ``--agent-hosts n``, or ``hosts=K`` (the bench's
``--agent-hosts K``: a layout to compare, never read by the verdicts)."""

FULL = {"lockstep_n": [3, 8, 16, 32, 64, 128], "lockstep_s": 10.0, "realtime_n": [3, 8, 16, 32, 64],
        "rates_hz": [50.0, 100.0], "window_s": 60.0, "udp_pings": 5000,
        "timer_s": 60.0}
QUICK = {"lockstep_n": [8], "lockstep_s": 10.0, "realtime_n": [8], "rates_hz": [100.0],
         "window_s": 5.0, "udp_pings": 1000, "timer_s": 5.0}

KEY_ROWS = {"lockstep": [8], "realtime": [(100.0, 8), (50.0, 64)]}
"""Rows measured in both layouts by default: lockstep n = 8, real time n = 8 at 100 Hz and n = 64 at 50 Hz."""

VERDICTS = {"lockstep_n": [8, 32, 128], "lockstep_s": 10.0, "realtime_rows": KEY_ROWS["realtime"],
            "realtime_n": sorted({n for _, n in KEY_ROWS["realtime"]}),
            "rates_hz": sorted({r for r, _ in KEY_ROWS["realtime"]}), "window_s": 60.0, "udp_pings": 5000,
            "timer_s": 60.0}
"""``--verdicts``: exactly the rows the issue-22 rules read, hosted layout (about 6 minutes): lockstep
n = 8, 32, 128 for 10 s, real time n = 8 at 100 Hz and n = 64 at 50 Hz over 60 s windows."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``loadshare bench``."""
    p.add_argument("--quick", action="store_true",
                   help="reduced set, about 30 s: lockstep n = 8 (10 s) and real time n = 8 at 100 Hz (5 s window), hosted layout")
    p.add_argument("--verdicts", action="store_true",
                   help="only the rows the issue-22 rules read, hosted layout, about 6 minutes: lockstep n = 8, 32, 128 "
                        "(10 s), real time n = 8 at 100 Hz and n = 64 at 50 Hz (60 s windows)")
    p.add_argument("--out", type=Path, default=None, help="output directory (default runs/bench-<timestamp>)")
    p.add_argument("--scenario", default="scenarios/paper-nominal.toml",
                   help="scenario (default paper-nominal); a real-time row at another n than the file's flies it scaled to "
                        "that n (the same attitude loop and payload size: tools/bench.py scaled_to_n; --unscaled: as it is)")
    p.add_argument("--n", type=int, action="append", default=None, metavar="N",
                   help="swarm size to measure (repeatable; default lockstep 3 8 16 32 64 128, real time 3 8 16 32 64; --quick 8)")
    p.add_argument("--rate", type=float, action="append", default=None, metavar="HZ",
                   help="control rate of the real-time rows (repeatable; default 50 and 100, --quick 100); e.g. "
                        "--skip lockstep --skip micro --n 64 --rate 50 --layout hosted: the verdicts' n = 64 row alone")
    p.add_argument("--window", type=float, default=None, metavar="S",
                   help="real-time window in simulated seconds (default 60, --quick 5)")
    p.add_argument("--agent-arg", action="append", default=[], metavar="ARG",
                   help="extra argument for every agent of the real-time runs (e.g. --agent-arg=--realtime-wait=0)")
    p.add_argument("--pin-cpus", action="store_true",
                   help="every run with loadshare run --pin-cpus (plant and agent hosts on separate cores; rows say 'pinned')")
    p.add_argument("--agent-hosts", type=int, action="append", default=None, metavar="K",
                   help="real-time rows with loadshare run --agent-hosts K instead of the layout's own (repeatable: "
                        "each row once per K, alternating; rows say 'hosts=K' and no verdict reads them)")
    p.add_argument("--repeat", type=int, default=1, metavar="R",
                   help="run the real-time rows R times (each repeat runs every row and layout once: A/B alternate)")
    p.add_argument("--unscaled", action="store_true",
                   help="real-time rows fly the scenario with n AMs as it is (Scenario.with_n) instead of scaled to n "
                        "the paper's way (tools/bench.py scaled_to_n: the same attitude loop and payload size)")
    p.add_argument("--skip", action="append", default=[], choices=("floor", "lockstep", "realtime", "micro"),
                   help="leave a part out (repeatable)")
    p.add_argument("--layout", choices=("key", HOSTED, PER_AGENT, "both"), default=None,
                   help="agent layouts: key = hosted everywhere and one process per agent next to it in the key rows "
                        "(default; --quick: hosted); hosted / per-agent = only that one; both = both in every row")


def plan_rows(cfg: dict, layout: str) -> dict[str, list]:
    """The measurements of a bench: ``{"lockstep": [(n, layout)…], "realtime": [(rate, n, layout)…]}``.

    Parameters
    ----------
    cfg : dict
        :data:`FULL` or :data:`QUICK` with ``--n`` applied.
    layout : str
        'key' (hosted, plus per-agent in :data:`KEY_ROWS`), 'hosted', 'per-agent' or 'both'.
    """

    def layouts(key: bool) -> list[str]:
        return {"key": [HOSTED, PER_AGENT] if key else [HOSTED], HOSTED: [HOSTED], PER_AGENT: [PER_AGENT],
                "both": [HOSTED, PER_AGENT]}[layout]

    lock = [(n, lay) for n in cfg["lockstep_n"] for lay in layouts(n in KEY_ROWS["lockstep"])]
    pairs = cfg.get("realtime_rows") or [(rate, n) for rate in cfg["rates_hz"] for n in cfg["realtime_n"]]
    real = [(rate, n, lay) for rate, n in pairs for lay in layouts((rate, n) in KEY_ROWS["realtime"])]
    return {"lockstep": lock, "realtime": real}


def layout_label(row: dict) -> str:
    """``hosted 1×8``, ``per-agent 8×1``, ``hosted 3 (3/3/2)``: layout, processes × agents each."""
    per = row.get("agents_per_host") or []
    if not per:
        return row.get("layout") or "–"
    shape = f"{len(per)}×{per[0]}" if len(set(per)) == 1 else f"{len(per)} ({'/'.join(map(str, per))})"
    return f"{row.get('layout', '?')} {shape}" + (" pinned" if row.get("cpu_pinning") else "")


# ---------------------------------------------------------------------- pure helpers


def parse_proc_stat(text: str) -> tuple[int, int]:
    """(utime, stime) [clock ticks] from the text of ``/proc/<pid>/stat``.

    The command name (field 2) may contain spaces and parentheses, so the fields are
    counted after its last ``)``.
    """
    rest = text.rsplit(")", 1)[1].split()
    return int(rest[11]), int(rest[12])


def machine_busy_ticks(proc_stat: str) -> int:
    """Busy clock ticks of all CPUs (everything but idle and iowait) from the text of ``/proc/stat``."""
    f = [int(x) for x in proc_stat.splitlines()[0].split()[1:]]
    return sum(f) - f[3] - (f[4] if len(f) > 4 else 0)


def parse_proc_status(text: str) -> int:
    """Resident set size [kB] (``VmRSS``) from the text of ``/proc/<pid>/status`` (0 if absent)."""
    m = re.search(r"^VmRSS:\s+(\d+)\s+kB", text, re.MULTILINE)
    return int(m.group(1)) if m else 0


def neighbour_latencies_ms(stats: dict[int, dict]) -> list[float]:
    """One-way neighbour-bus latencies [ms]: receipt at i of j's stamp k minus j's publish of k.

    ``stats[i]`` is agent i's ``--stats-dir`` record: ``{"publish": [[stamp, t], …],
    "receive": {"j": [[stamp, t], …]}}`` with t = ``time.monotonic()`` (one clock per host).
    """
    published = {i: {int(k): t for k, t in s.get("publish", [])} for i, s in stats.items()}
    out: list[float] = []
    for s in stats.values():
        for j, rows in s.get("receive", {}).items():
            pub = published.get(int(j))
            if not pub:
                continue
            for k, t in rows:
                t0 = pub.get(int(k))
                if t0 is not None:
                    out.append(1e3 * (t - t0))
    return out


def largest_holding(rows: list[dict], rate_hz: float, layout: str | None = None) -> int | None:
    """Largest n whose real-time row at ``rate_hz`` (of ``layout``, if given) holds (``row["holds"]``); None if none does."""
    ok = [r["n"] for r in rows if r["rate_hz"] == rate_hz and r.get("holds")
          and (layout is None or r.get("layout", HOSTED) == layout)]
    return max(ok) if ok else None


def scenario_text_with_rate(text: str, rate_hz: float) -> str:
    """The scenario TOML ``text`` with ``[control] rate_hz`` set to ``rate_hz``."""
    return with_keys(text, "control", {"rate_hz": repr(float(rate_hz))})


def scaled_to_n(sc: Scenario, n: int) -> dict[str, float]:
    """The paper's design of ``sc`` carried to n AMs: the keys a real-time row at n changes, key → value.

    ``Scenario.with_n`` keeps every number of the file, so the paper-nominal swarm scaled to n = 64 is
    another system: F = m g / n falls with n, the rate loop's gain a = F²/j (``design_loop_gain``) with
    it (n = 64: 64× below n = 8), the payload falls over and the AMs hit the ground (in the in-process
    reference too; docs/benchmarks.md, "Issue 22, fifth session"). Two keys keep the design:

    * ``control.kp``, ``control.kd`` × a(n₀) / a(n): the same a k_p and a k_d, so the same closed attitude
      loop as the file's n₀ (eqs. 6, 7; the paper's own rule in Sec. IV-B, where the leader's gains are
      multiplied by n "to obtain the same closed loop attitude system response"). Only for the paper's law
      with a payload (the limit-aware law with τ > 0 matches its gains to a itself).
    * ``formation.z_ref_m`` × sin(π/n) / sin(π/n₀): the polygon keeps its circumradius, i.e. the same
      payload carried by more AMs (the file's side at n = 64 would make an 80 m wide formation whose
      far AMs touch the ground at a 0.25 rad tilt).

    Empty when n is the file's n (the row flies the file as it is).
    """
    n0 = sc.n
    if n == n0:
        return {}
    out = {"formation.z_ref_m": sc.formation.z_ref_m * math.sin(math.pi / n) / math.sin(math.pi / n0)}
    matched = sc.control.law == "limit_aware" and sc.control.response_time_s > 0
    if sc.payload.present and not matched:
        gain = design_loop_gain(sc) / design_loop_gain(sc.with_n(n))
        out["control.kp"] = sc.control.kp * gain
        out["control.kd"] = sc.control.kd * gain
    return out


def row_scenario_text(text: str, rate_hz: float, n: int, scale: bool = True) -> tuple[str, dict[str, float]]:
    """The scenario TOML of a real-time row: ``text`` at ``rate_hz`` with n AMs, scaled to n by
    :func:`scaled_to_n` (unless ``scale`` is False: ``Scenario.with_n`` at run time, as before); also the
    keys changed (for the row's record)."""
    out = scenario_text_with_rate(text, rate_hz)
    if not scale:
        return out, {}
    keys = scaled_to_n(parse_scenario(tomllib.loads(out)), n)
    tables: dict[str, dict[str, str]] = {}
    for key, value in keys.items():
        table, name = key.split(".")
        tables.setdefault(table, {})[name] = repr(float(value))
    if keys:
        tables.setdefault("formation", {})["n"] = str(int(n))
    for table, values in tables.items():
        out = with_keys(out, table, values)
    return out, keys


def _fmt(v: Any, nd: int = 2) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "**no**"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


TARGETS = {"lockstep_ratio": 0.15, "around_per_operation": 1.5, "p99_share_of_period": 0.5, "flat_per_am": 1.25}
"""Issue 22's targets: lockstep n = 8 at ≥ 0.15 of the in-process floor; the CPU around a step's operations
≤ 1.5× the operations; real-time p99 below half the period (n = 8 at 100 Hz); the CPU per step per AM at the
largest lockstep n ≤ 1.25× that at n = 8 ("flat"; the issue names no figure, this is the bench's)."""


def _floor_sides(r: dict) -> str:
    """`` (before 52.0, after 97.2)``: a floor's runs either side of its lockstep row (empty without them)."""
    b, a = r.get("floor_before", r.get("before")), r.get("floor_after", r.get("after"))
    return "" if b is None or a is None else f" (before {_fmt(b)}, after {_fmt(a)})"


def _row(rows: list[dict], n: int, rate: float | None = None, layout: str = HOSTED) -> dict | None:
    return next((r for r in rows if r["n"] == n and r.get("layout", HOSTED) == layout
                 and (rate is None or r.get("rate_hz") == rate)), None)


def explained_misses(row: dict, stalls: dict | None, timer_s: float | None) -> int | None:
    """Missed deadlines of a real-time row that the machine's stalls explain (None without a stall probe).

    A stall longer than the step's slack (the period less the row's p50 latency) can make every vehicle
    of that step miss: the probe's wake-ups later than the slack, scaled from its own duration to the
    row's deadline window, times n, bound what the machine explains; any miss beyond is ours.
    """
    if not stalls or not timer_s or row.get("latency_p50_ms") is None:
        return None
    slack = 1e3 / row["rate_hz"] - row["latency_p50_ms"]
    over = sum(1 for x in stalls.get("stalls_ms", []) if x > slack)
    window = row.get("deadline_window_s") or row.get("window_s") or 0.0
    return int(np.ceil(over * window / timer_s)) * row["n"]


def _keys_text(keys: dict[str, float]) -> str:
    """``control.kp = 640, …``: the keys :func:`scaled_to_n` changed."""
    return ", ".join(f"{k} = {v:.4g}" for k, v in keys.items())


def _flown(row: dict) -> str:
    """``; scaled to n: control.kp = 640, …`` for a row whose scenario was scaled to its n (else empty)."""
    keys = row.get("scaled_keys")
    return "; scenario scaled to n: " + _keys_text(keys) if keys else ""


def _read_between(measured: float, worst: float, best: float, spread: float, ok) -> bool | None:
    """A rule read from a figure measured against a floor on both sides of its row: holds when it holds at the
    side that reads worst, fails when it fails even at the best, and between them is read at ``measured`` (both
    sides' total) when the sides agree within :data:`FLOOR_SPREAD_LIMIT`; None (no verdict) when they do not."""
    if ok(worst):
        return True
    if not ok(best):
        return False
    return ok(measured) if spread <= FLOOR_SPREAD_LIMIT else None


_AGAIN = "; the floor moved ×{:.2f} across the target during the row: run it again"


def _ratio_verdict(row: dict | None, target: float) -> dict[str, Any]:
    """``holds`` and ``how`` of the lockstep ratio rule, read against the in-process floor measured just before and
    just after the row (:func:`_read_between`; a row without both sides: against its one floor)."""
    ratio = row.get("ratio_to_floor") if row else None
    if ratio is None:
        return {"holds": None, "how": ""}
    how = f"{row['realtime_factor']:.2f} ÷ {row['floor_realtime_factor']:.2f}"
    before, after = row.get("floor_before"), row.get("floor_after")
    if before is None or after is None:
        return {"holds": ratio >= target, "how": how}
    lo, hi = sorted((before, after))
    how += f" (floor {before:.2f} before the row, {after:.2f} after)"
    rtf = row["realtime_factor"]
    holds = _read_between(ratio, rtf / hi, rtf / lo, hi / lo, lambda x: x >= target)
    return {"holds": holds, "how": how + ("" if holds is not None else _AGAIN.format(hi / lo))}


def _around_verdict(mic: dict, target: float) -> dict[str, Any]:
    """``measured``, ``floor``, ``holds`` and ``how`` of the glue rule: the CPU around the operations per the
    operations' own time, the operations timed just before and just after the lockstep row (the micro part's
    ``sides_ms``; read as :func:`_ratio_verdict`), or once (older benches)."""
    m, b = mic.get("measured"), mic.get("budget_ms")
    if not (m and b and b.get("total_ms")):
        return {"measured": None, "floor": b.get("total_ms") if b else None, "holds": None, "how": ""}
    cpu, ops = m["cpu_ms_per_step"], b["total_ms"]
    around = (cpu - ops) / ops
    out = {"measured": around, "floor": ops, "how": f"({cpu:.2f} − {ops:.2f}) ÷ {ops:.2f} ms"}
    sides = mic.get("sides_ms")
    if not sides:
        return {**out, "holds": around <= target}
    lo, hi = sorted((sides["before"], sides["after"]))
    out["how"] += f" (operations {sides['before']:.2f} ms before the row, {sides['after']:.2f} after)"
    holds = _read_between(around, (cpu - lo) / lo, (cpu - hi) / hi, hi / lo, lambda x: x <= target)
    return {**out, "holds": holds, "how": out["how"] + ("" if holds is not None else _AGAIN.format(hi / lo))}


def verdicts(bench: dict) -> list[dict[str, Any]]:
    """Issue 22's rules, one row each: what was measured, its floor or target, ``holds`` (True / False,
    None when the bench did not measure it) and how the verdict was reached."""
    out: list[dict[str, Any]] = []
    lock, rt, mic = bench.get("lockstep", []), bench.get("realtime", []), bench.get("micro") or {}
    fl = bench.get("floor", {})
    stalls, timer_s = fl.get("timer_lateness_ms"), fl.get("timer_s")

    r8 = _row(lock, 8)
    ratio = r8.get("ratio_to_floor") if r8 else None
    out.append({"rule": "lockstep n = 8: sim/wall ÷ in-process floor ≥ 0.15",
                "measured": ratio, "floor": r8.get("floor_realtime_factor") if r8 else None,
                **_ratio_verdict(r8, TARGETS["lockstep_ratio"])})
    out.append({"rule": "lockstep n = 8: CPU around the operations ≤ 1.5× the operations",
                **_around_verdict(mic, TARGETS["around_per_operation"])})
    for rate, n in KEY_ROWS["realtime"]:
        r = _row(rt, n, rate)
        if r is None:
            out.append({"rule": f"real time n = {n} at {rate:g} Hz: every missed deadline explained by the stall probe",
                        "measured": None, "floor": None, "holds": None, "how": "not measured"})
            continue
        expl = explained_misses(r, stalls, timer_s)
        missed = r.get("missed_deadlines")
        ours = None if (missed is None or expl is None) else max(0, missed - expl)
        window = r.get("window_s")
        looped = r.get("deadline_window_s") is not None and window is not None and r["deadline_window_s"] >= 0.8 * window
        ok = None if ours is None else (ours == 0 and looped and r.get("exit_code") == 0 and not r.get("overruns"))
        out.append({"rule": f"real time n = {n} at {rate:g} Hz: every missed deadline explained by the stall probe",
                    "measured": missed, "floor": expl, "holds": ok,
                    "how": (f"{missed} missed of {r.get('deadlines') or '–'} deadlines in {_fmt(r.get('deadline_window_s'), 1)} s, "
                            f"≤ {expl} explained by the probe's "
                            f"stalls > slack; ours {ours}; window {_fmt(window, 0)} s (the target: 60 s)"
                            + ("" if looped else "; the loop ran < 80 % of the window")
                            + _flown(r))})
        if n == 8:
            p99, half = r.get("latency_p99_ms"), TARGETS["p99_share_of_period"] * 1e3 / rate
            out.append({"rule": f"real time n = 8 at {rate:g} Hz: p99 latency < half the period ({half:g} ms)",
                        "measured": p99, "floor": half, "holds": None if p99 is None else p99 < half, "how": ""})
    per = {r["n"]: r.get("cpu_ms_per_step_per_am") for r in lock if r.get("layout", HOSTED) == HOSTED
           and r.get("cpu_ms_per_step_per_am") is not None and r["n"] >= 8}
    big = max(per) if per else None
    flat = per[big] / per[8] if (big and big > 8 and 8 in per) else None
    out.append({"rule": "lockstep: CPU per step per AM flat from n = 8 to 128 (largest n ≤ 1.25× n = 8)",
                "measured": flat, "floor": per.get(8),
                "holds": None if flat is None else flat <= TARGETS["flat_per_am"],
                "how": "" if flat is None else f"n = {big}: {per[big]:.3f} ÷ n = 8: {per[8]:.3f} ms"
                       + ("" if big == 128 else " (the target: n = 128)")})
    return out


def scenario_lines(bench: dict) -> list[str]:
    """What the real-time rows flew: per (rate, n) the row's scenario file and the keys scaled to n."""
    seen: dict[tuple, str] = {}
    for r in bench.get("realtime", []):
        key = (r["rate_hz"], r["n"])
        if key in seen or "scenario_file" not in r:
            continue
        keys = r.get("scaled_keys") or {}
        how = (", scaled to n the paper's way (the same attitude loop and payload size, tools/bench.py scaled_to_n): "
               + _keys_text(keys)) if keys else " as it is"
        seen[key] = f"Real time n = {r['n']} at {r['rate_hz']:g} Hz flies {bench.get('scenario', '?')}{how} ({r['scenario_file']})."
    return [*seen.values(), ""] if seen else []


def markdown_table(bench: dict) -> str:
    """The benchmark as markdown (machine, floor, lockstep and real-time tables)."""
    m = bench.get("machine", {})
    lines = [f"Machine: {m.get('cpu', '?')}, {m.get('cores', '?')} cores, {m.get('mem_gb', '?')} GB, "
             f"{m.get('platform', '?')}, Python {m.get('python', '?')}; load average at start "
             f"{m.get('loadavg_start', '?')}, at end {m.get('loadavg_end', '?')}.", ""]
    fl = bench.get("floor", {})
    if fl:
        u = fl.get("udp_rtt_us", {})
        lines += ["| floor | value |", "|---|---|",
                  f"| UDP loopback round trip, two processes, p50 / p99 [µs] | {_fmt(u.get('p50'), 0)} / {_fmt(u.get('p99'), 0)} |"]
        w = fl.get("timer_lateness_ms")
        if w:
            lines.append(f"| machine stalls: a lone process waking every {1e3 * TIMER_PERIOD_S:g} ms for {_fmt(fl.get('timer_s'), 0)} s, "
                         f"lateness p50 / p99 / p99.9 / max [ms] (wake-ups later than …) | {lateness_text(w)} |")
        for n, r in sorted(fl.get("reference", {}).items(), key=lambda kv: int(kv[0])):
            lines.append(f"| in-process reference n = {n}: sim/wall{_floor_sides(r)} | {_fmt(r.get('realtime_factor'))} |")
        lines.append("")
    if bench.get("lockstep"):
        lines += ["| n | layout (processes × agents) | lockstep sim/wall | ratio to floor | floor sim/wall | "
                  "CPU per step [ms, all processes] | CPU per step per AM [ms] | run realtime_factor | swarm up [s] | "
                  "total RSS [MB] | other load [% CPU] |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in bench["lockstep"]:
            lines.append(f"| {r['n']} | {layout_label(r)} | {_fmt(r.get('realtime_factor'))} | {_fmt(r.get('ratio_to_floor'), 3)} | "
                         f"{_fmt(r.get('floor_realtime_factor'))}{_floor_sides(r)} | {_fmt(r.get('cpu_ms_per_step'))} | "
                         f"{_fmt(r.get('cpu_ms_per_step_per_am'), 3)} | {_fmt(r.get('run_realtime_factor'))} | "
                         f"{_fmt(r.get('startup_s'), 1)} | {_fmt(r.get('total_rss_mb'), 0)} | {_fmt(r.get('other_cpu_pct'), 0)} |")
        lines.append("")
    if bench.get("realtime"):
        lines += ["| n | rate [Hz] | layout (processes × agents) | window [s] | latency p50 / p99 / max [ms] | missed deadlines | "
                  "overruns | Zenoh p50 / p99 [ms] | plant CPU [%] / RSS [MB] | agent process CPU mean / max [%] / RSS [MB] | "
                  "swarm up [s] | total RSS [MB] | other load [% CPU] | holds |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in bench["realtime"]:
            lines.append(
                f"| {r['n']} | {r['rate_hz']:g} | {layout_label(r)} | {_fmt(r.get('window_s'), 0)} | {_fmt(r.get('latency_p50_ms'))} / "
                f"{_fmt(r.get('latency_p99_ms'))} / {_fmt(r.get('latency_max_ms'))} | {_fmt(r.get('missed_deadlines'))} | "
                f"{_fmt(r.get('overruns'))} | {_fmt(r.get('neighbour_latency_p50_ms'))} / {_fmt(r.get('neighbour_latency_p99_ms'))} | "
                f"{_fmt(r.get('plant_cpu_pct'), 0)} / {_fmt(r.get('plant_rss_mb'), 0)} | {_fmt(r.get('agent_cpu_pct_mean'), 0)} / "
                f"{_fmt(r.get('agent_cpu_pct_max'), 0)} / {_fmt(r.get('agent_rss_mb_mean'), 0)} | {_fmt(r.get('startup_s'), 1)} | "
                f"{_fmt(r.get('total_rss_mb'), 0)} | {_fmt(r.get('other_cpu_pct'), 0)} | {_fmt(r.get('holds'))} |")
        lines.append("")
        lines += scenario_lines(bench)
        for key, what in (("largest_realtime_n", ""), ("largest_realtime_n_per_agent", ", one process per agent")):
            for rate, n in sorted(bench.get(key, {}).items()):
                lines.append(f"Largest n holding real time at {rate} Hz{what}: {_fmt(n)}.")
        lines.append("")
    if bench.get("micro"):
        lines += micro.markdown_table(bench["micro"])
    v = bench.get("verdicts") or verdicts(bench)
    if v:
        lines += ["| rule (issue 22) | measured | floor / target | verdict | how |", "|---|---|---|---|---|"]
        for x in v:
            verdict = "not measured" if x["holds"] is None else ("holds" if x["holds"] else "does not hold")
            lines.append(f"| {x['rule']} | {_fmt(x['measured'], 3)} | {_fmt(x['floor'], 3)} | **{verdict}** | {x['how']} |")
        lines.append("")
    return "\n".join(lines)


# ---------------------------------------------------------------------- machine and /proc


def _loadavg() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "?"


def machine() -> dict[str, Any]:
    """Description of this machine and the software versions that matter."""
    cpu = "?"
    try:
        m = re.search(r"^model name\s*:\s*(.+)$", Path("/proc/cpuinfo").read_text(), re.MULTILINE)
        cpu = m.group(1).strip() if m else platform.processor() or "?"
    except OSError:
        pass
    mem = None
    try:
        m = re.search(r"^MemTotal:\s+(\d+)", Path("/proc/meminfo").read_text(), re.MULTILINE)
        mem = round(int(m.group(1)) / 2**20, 1) if m else None
    except OSError:
        pass
    versions = {}
    for pkg in ("numpy", "scipy", "pymavlink", "eclipse-zenoh", "fastcrc"):
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            versions[pkg] = None
    return {"host": platform.node(), "platform": platform.platform(), "cpu": cpu, "cores": os.cpu_count(),
            "mem_gb": mem, "python": platform.python_version(), "versions": versions, "loadavg_start": _loadavg()}


def _role(pid: int) -> str | None:
    argv = command_line(pid)
    if argv is None:
        return None
    role = role_of(argv)
    return f"{role}:{pid}" if role == "agents?" else role


class ProcSampler:
    """Samples CPU time and RSS of the plant and agent hosts below ``root`` from /proc every ``period_s``.

    CPU is counted from the first sample taken after ``started()`` returns True (the gate);
    resident memory from the start (the peak of the sum over all processes: ``total_rss_kb``).
    """

    def __init__(self, root: int, started, period_s: float = 0.25):
        self.root, self.started, self.period = root, started, period_s
        self.first: dict[int, tuple[float, int]] = {}
        self.last: dict[int, tuple[float, int]] = {}
        self.rss_kb: dict[int, int] = {}
        self.total_rss_kb = 0
        """Peak over the samples of the summed RSS of the plant and every agent host [kB]."""
        self.roles: dict[int, str] = {}
        self.machine_busy: list[tuple[float, int]] = []
        """(time, busy ticks of all CPUs from /proc/stat) at the first and the latest sample."""
        self._stop = threading.Event()
        self._tick = os.sysconf("SC_CLK_TCK")
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def __enter__(self) -> ProcSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(5)

    def _loop(self) -> None:
        while not self._stop.wait(self.period):
            counting = self.started()
            now = time.monotonic()
            if counting:
                try:
                    busy = (now, machine_busy_ticks(Path("/proc/stat").read_text()))
                    self.machine_busy = [self.machine_busy[0] if self.machine_busy else busy, busy]
                except (OSError, ValueError):
                    pass
            total = 0
            for pid in descendants(self.root):
                role = self.roles.get(pid) or _role(pid)
                if role is None:
                    continue
                self.roles[pid] = role
                try:
                    ut, st = parse_proc_stat(Path(f"/proc/{pid}/stat").read_text())
                    rss = parse_proc_status(Path(f"/proc/{pid}/status").read_text())
                except (OSError, IndexError, ValueError):
                    continue
                total += rss
                self.rss_kb[pid] = max(self.rss_kb.get(pid, 0), rss)
                if counting:
                    self.first.setdefault(pid, (now, ut + st))
                    self.last[pid] = (now, ut + st)
            self.total_rss_kb = max(self.total_rss_kb, total)

    def usage(self) -> dict[str, dict[str, float]]:
        """role -> {"cpu_pct", "cpu_s", "rss_mb"} over the sampled window."""
        out = {}
        if len(self.machine_busy) == 2 and self.machine_busy[1][0] > self.machine_busy[0][0]:
            (t0, b0), (t1, b1) = self.machine_busy
            out["machine"] = {"cpu_s": (b1 - b0) / self._tick, "wall_s": t1 - t0,
                              "cpu_pct": 100.0 * (b1 - b0) / self._tick / (t1 - t0), "rss_mb": 0.0}
        for pid, role in self.roles.items():
            if pid not in self.first or pid not in self.last:
                continue
            (t0, c0), (t1, c1) = self.first[pid], self.last[pid]
            cpu_s = (c1 - c0) / self._tick
            if role in out:  # one role, several processes (a process that starts children of its own)
                role = f"{role}:{pid}"
            out[role] = {"cpu_s": cpu_s, "cpu_pct": 100.0 * cpu_s / (t1 - t0) if t1 > t0 else None,
                         "rss_mb": self.rss_kb.get(pid, 0) / 1024.0, "wall_s": t1 - t0}
        return out


class _SteppingWindow:
    """True between the plant's ``gate_open`` and ``end`` events (its events file, read incrementally)."""

    def __init__(self, events: Path):
        self.reader = EventReader(events)
        self.gate_unix: float | None = None
        self.ended = False

    def __call__(self) -> bool:
        for e in self.reader.poll():
            if e["event"] == "gate_open" and self.gate_unix is None:
                self.gate_unix = float(e["wall_unix_s"])
            elif e["event"] == "end":
                self.ended = True
        return self.gate_unix is not None and not self.ended


# ---------------------------------------------------------------------- measurements

_ECHO = r"""
import socket, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind(("127.0.0.1", 0))
print(s.getsockname()[1], flush=True)
while True:
    data, addr = s.recvfrom(2048)
    if data == b"q":
        break
    s.sendto(data, addr)
"""


def udp_rtt_us(pings: int) -> dict[str, float | None]:
    """Round trip [µs] of a 60-byte datagram to an echo process on 127.0.0.1 (blocking sockets)."""
    child = subprocess.Popen([sys.executable, "-c", _ECHO], stdout=subprocess.PIPE, text=True)
    try:
        port = int(child.stdout.readline())
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.settimeout(2.0)
        s.bind(("127.0.0.1", 0))
        buf = b"x" * 60
        rtt = []
        for k in range(pings + 50):
            t0 = time.perf_counter()
            s.sendto(buf, ("127.0.0.1", port))
            s.recvfrom(2048)
            if k >= 50:  # warm-up
                rtt.append(1e6 * (time.perf_counter() - t0))
        s.sendto(b"q", ("127.0.0.1", port))
        s.close()
        return percentiles(rtt)
    finally:
        try:
            child.wait(5)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()


FLOOR_MIN_WALL_S = 1.0
"""The in-process floor repeats the reference run until it has stepped this long [s wall]: one 10 s run of
n = 8 takes 0.1–0.2 s here, short enough for one scheduling hiccup or a cold cache to move it by tens of %."""


def reference_floor(scenario: str, n: int, duration_s: float, min_wall_s: float = FLOOR_MIN_WALL_S) -> dict[str, float]:
    """Wall time and sim/wall ratio of the in-process reference run of ``scenario`` with n AMs, run again
    until ``min_wall_s`` of wall time is spent (``runs``: how many; the ratio is their total sim ÷ total wall)."""

    sc = load_scenario(scenario).with_n(n)
    sc = dataclasses.replace(sc, duration_s=duration_s)
    sim = wall = 0.0
    runs = 0
    while runs == 0 or wall < min_wall_s:
        t0 = time.perf_counter()
        tr = run_reference(sc)
        wall += time.perf_counter() - t0
        sim += float(tr.t[-1])
        runs += 1
    return {"duration_s": sim / runs, "wall_s": wall, "runs": runs, "realtime_factor": sim / wall}


FLOOR_SPREAD_LIMIT = 1.2
"""Above this ratio between the floor measured just before and just after a lockstep row, the machine's speed
changed during the row (a shared host's other tenants, frequency steps: seen here 52× and 97× a minute apart)."""


def bracketed_floor(before: dict[str, float], after: dict[str, float]) -> dict[str, Any]:
    """The in-process floor of a lockstep row from the runs just before and just after it: total sim ÷ total
    wall of both (``realtime_factor``), each side's ratio and their spread (the larger ÷ the smaller)."""
    lo, hi = sorted((before["realtime_factor"], after["realtime_factor"]))
    return {"realtime_factor": (before["duration_s"] * before["runs"] + after["duration_s"] * after["runs"])
            / (before["wall_s"] + after["wall_s"]),
            "before": before["realtime_factor"], "after": after["realtime_factor"], "spread": hi / lo}


def _swarm(scenario: str, out: Path, n: int, duration_s: float, lockstep: bool, layout: str, log,
           agent_args: list[str] = (), run_args: list[str] = (), agent_hosts: int | None = None) -> dict[str, Any]:
    """One ``loadshare run`` in a subprocess, sampled from /proc; its records and usage (``agent_hosts``:
    ``--agent-hosts`` of the run, None: the layout's)."""
    out.mkdir(parents=True, exist_ok=True)
    argv = run_command(RunOptions(
        scenario, out, "lockstep" if lockstep else "realtime", Overrides(n=n, duration_s=duration_s), quiet=True,
        reference=False, agent_hosts=agent_hosts or (n if layout == PER_AGENT else None), startup_timeout_s=400,
        agent_args=(f"--stats-dir={out}", *agent_args), extra=tuple(run_args)))
    log(f"  {'lockstep' if lockstep else 'realtime'} n={n} {layout} {duration_s:g} s -> {out}")
    window = _SteppingWindow(events_path(out, "plant"))
    load_start = _loadavg()
    t0, t0_unix = time.monotonic(), time.time()
    with open(out / "run.log", "w") as rlog:
        proc = subprocess.Popen(argv, stdout=rlog, stderr=subprocess.STDOUT)
        with ProcSampler(proc.pid, window) as sampler:
            try:
                code = proc.wait(timeout=1800)
            except subprocess.TimeoutExpired:
                proc.terminate()
                code = proc.wait(30)
    window()
    window.reader.close()
    res: dict[str, Any] = {"exit_code": code, "wall_total_s": time.monotonic() - t0, "usage": sampler.usage(),
                           "loadavg": [load_start, _loadavg()],
                           "total_rss_mb": sampler.total_rss_kb / 1024.0 if sampler.total_rss_kb else None,
                           "startup_s": window.gate_unix - t0_unix if window.gate_unix is not None else None}
    for name in ("plant_stats", "summary"):
        try:
            res[name] = json.loads((out / f"{name}.json").read_text())
        except (OSError, json.JSONDecodeError):
            res[name] = None
    agents = {}
    for i in range(n):
        try:
            agents[i] = json.loads((out / f"agent{i}_stats.json").read_text())
        except (OSError, json.JSONDecodeError):
            pass
    res["agent_stats"] = agents
    events = events_path(out, "plant")
    res["overruns"] = sum(e["event"] == "overrun" for e in read_events(events)) if events.exists() else None
    if code != 0:
        log(f"    run exited {code}: see {out / 'run.log'}")
    return res


def _layout_fields(n: int, layout: str, res: dict) -> dict[str, Any]:
    """Layout, start-up time and memory of a row (every row has them)."""
    s = res.get("summary") or {}
    usage = res.get("usage") or {}
    agents = [u for r, u in usage.items() if r not in ("plant", "machine")]
    return {"layout": layout, "agent_hosts": s.get("agent_hosts"), "agents_per_host": s.get("agents_per_host"),
            "cpu_pinning": s.get("cpu_pinning"),
            "startup_s": res.get("startup_s"), "total_rss_mb": res.get("total_rss_mb"),
            "agent_rss_mb_per_agent": sum(a["rss_mb"] for a in agents) / n if agents else None}


def _cpu_rate(u: dict) -> float:
    """CPU seconds per wall second of one process's usage over the sampled window (0 without a window)."""
    return u["cpu_s"] / u["wall_s"] if u.get("wall_s") else 0.0


def _ours_cpu_rate(usage: dict) -> float:
    """CPU seconds per wall second of the plant and the agent hosts over the sampled window."""
    return sum(_cpu_rate(u) for r, u in usage.items() if r != "machine")


def _lockstep_row(n: int, layout: str, res: dict, floor: dict | None) -> dict[str, Any]:
    ps = res.get("plant_stats") or {}
    rtf = ps.get("realtime_factor")
    row = {"n": n, "exit_code": res["exit_code"], "realtime_factor": rtf,
           "run_realtime_factor": (res.get("summary") or {}).get("realtime_factor"),
           "floor_realtime_factor": floor["realtime_factor"] if floor else None,
           "floor_before": floor.get("before") if floor else None, "floor_after": floor.get("after") if floor else None,
           **_layout_fields(n, layout, res)}
    row["ratio_to_floor"] = rtf / floor["realtime_factor"] if (rtf and floor) else None
    usage = res.get("usage") or {}
    steps = ps.get("steps")
    wall = ps.get("stepping_wall_s")
    # a process sampled fewer than twice while the swarm stepped has no CPU window: not measured (a
    # lockstep row shorter than the sampling period once gave "0.00 ms per step" and a false verdict)
    windowed = bool(usage) and all(u.get("wall_s") for r, u in usage.items() if r != "machine")
    if windowed and steps and wall:
        # CPU rate over the sampled window × stepping wall time / steps
        cpu_rate = _ours_cpu_rate(usage)
        row["cpu_ms_per_step"] = 1e3 * cpu_rate * wall / steps
        row["cpu_ms_per_step_per_am"] = row["cpu_ms_per_step"] / n
        if "plant" in usage:
            row["plant_cpu_ms_per_step"] = 1e3 * _cpu_rate(usage["plant"]) * wall / steps
        if "machine" in usage:
            row["other_cpu_pct"] = usage["machine"]["cpu_pct"] - 100.0 * cpu_rate
    return row


def _steady_probe(summary: dict) -> dict[str, Any] | None:
    """p99 / max [ms] and the wake-ups later than 2 / 5 / 10 ms of the run's own stall probe (beside the swarm)
    in its steady window (``summary.json`` ``stall_probe``), None without one."""
    st = (summary.get("stall_probe") or {}).get("steady")
    return None if not st else {k: st.get(k) for k in ("p99", "max", "count", "over_ms")}


def _realtime_row(n: int, rate: float, window: float, layout: str, res: dict) -> dict[str, Any]:
    ps = res.get("plant_stats") or {}
    lat = ps.get("latency_ms") or {}
    nb = percentiles(neighbour_latencies_ms(res.get("agent_stats") or {}))
    usage = res.get("usage") or {}
    agents = [u for r, u in usage.items() if r not in ("plant", "machine")]
    plant = usage.get("plant", {})
    row = {
        "n": n, "rate_hz": rate, "window_s": window, "exit_code": res["exit_code"],
        "latency_p50_ms": lat.get("p50"), "latency_p99_ms": lat.get("p99"), "latency_max_ms": lat.get("max"),
        "samples": lat.get("count"), "missed_deadlines": ps.get("missed_deadlines"), "overruns": res.get("overruns"),
        "loop_after_gate_s": ps.get("loop_after_gate_s"), "deadline_window_s": ps.get("deadline_window_s"),
        "deadlines": sum(ps["deadlines_per_vehicle"]) if ps.get("deadlines_per_vehicle") is not None else None,
        "plant_gc": ps.get("gc"), "loadavg": res.get("loadavg"),
        "run_stall_probe": _steady_probe(res.get("summary") or {}),
        "neighbour_latency_p50_ms": nb["p50"], "neighbour_latency_p99_ms": nb["p99"],
        "neighbour_latency_max_ms": nb["max"],
        "plant_cpu_pct": plant.get("cpu_pct"), "plant_rss_mb": plant.get("rss_mb"),
        "agent_cpu_pct_mean": float(np.mean([a["cpu_pct"] for a in agents if a["cpu_pct"] is not None])) if agents else None,
        "agent_cpu_pct_max": max((a["cpu_pct"] for a in agents if a["cpu_pct"] is not None), default=None),
        "agent_rss_mb_mean": float(np.mean([a["rss_mb"] for a in agents])) if agents else None,
        **_layout_fields(n, layout, res),
    }
    period_ms = 1e3 / rate
    row["machine_cpu_pct"] = usage.get("machine", {}).get("cpu_pct")
    ours = _ours_cpu_rate(usage)
    row["other_cpu_pct"] = row["machine_cpu_pct"] - 100.0 * ours if row["machine_cpu_pct"] is not None else None
    # deadlines count while the swarm's loop runs (plant/stats.py): it must have run for most of the window
    looped = row["deadline_window_s"] is not None and row["deadline_window_s"] >= 0.8 * window
    row["holds"] = bool(res["exit_code"] == 0 and row["latency_p99_ms"] is not None and row["latency_p99_ms"] < period_ms
                        and row["missed_deadlines"] == 0 and not row["overruns"] and looped)
    return row


MICRO_NUMBER = 2000
"""Calls per round of every operation the micro part times (tools/micro.py ``time_call_us``)."""


def micro_costs(scenario: str, number: int = MICRO_NUMBER) -> dict[str, float]:
    """The micro part's operation costs [µs per call] for the key lockstep n (tools/micro.py ``measure``)."""
    return micro.measure(load_scenario(scenario).with_n(KEY_ROWS["lockstep"][0]), number)


def micro_part(scenario: str, lockstep_rows: list[dict], number: int = MICRO_NUMBER,
               before: dict[str, float] | None = None) -> dict[str, Any]:
    """``bench["micro"]``: operation costs [µs] for the key lockstep n, their step budget [ms] and,
    when the bench ran that lockstep row (hosted), its measured CPU per step beside it. ``before``: the
    costs timed just before that row; the costs are then the mean of both sides, and ``sides_ms`` keeps
    each side's step total (the glue rule reads both, as the ratio rule reads the floor's)."""
    n = KEY_ROWS["lockstep"][0]
    sc = load_scenario(scenario).with_n(n)
    after = micro_costs(scenario, number)
    costs = after if before is None else {k: 0.5 * (before[k] + after[k]) for k in after if k in before}
    row = next((r for r in lockstep_rows if r["n"] == n and r.get("layout") == HOSTED
                and r.get("cpu_ms_per_step") is not None), None)
    out = {"n": n, "control_period_s": sc.control_period_s, "costs_us": costs, "budget_ms": micro.step_budget(costs, n),
           "measured": None if row is None else {"cpu_ms_per_step": row["cpu_ms_per_step"], "layout": layout_label(row),
                                                 "plant_cpu_ms_per_step": row.get("plant_cpu_ms_per_step")}}
    if before is not None:
        out["sides_ms"] = {"before": micro.step_budget(before, n)["total_ms"], "after": micro.step_budget(after, n)["total_ms"]}
    return out


def _save(out: Path, bench: dict) -> None:
    """Write bench.json and bench.md (after every measurement: an interrupted bench keeps what it has)."""
    (out / "bench.json").write_text(json.dumps(bench, indent=2) + "\n")
    (out / "bench.md").write_text(markdown_table(bench))


def run(args: argparse.Namespace) -> int:
    """Run ``loadshare bench``."""
    if args.quick and args.verdicts:
        raise UserError("--quick and --verdicts are two row sets: choose one")
    cfg = dict(QUICK if args.quick else VERDICTS if args.verdicts else FULL)
    if (args.n or args.rate) and args.verdicts:
        raise UserError(f"--verdicts measures fixed rows: {'--n' if args.n else '--rate'} does not apply")
    if args.n:
        if any(n < 1 for n in args.n):
            raise UserError("--n must be >= 1")
        cfg["lockstep_n"] = cfg["realtime_n"] = sorted(set(args.n))
    if args.rate:
        if not all(0 < r < float("inf") for r in args.rate):
            raise UserError("--rate must be > 0 Hz")
        cfg["rates_hz"] = sorted(set(args.rate))
    if args.agent_hosts and any(k < 1 for k in args.agent_hosts):
        raise UserError("--agent-hosts must be >= 1")
    if args.repeat < 1:
        raise UserError(f"--repeat {args.repeat} must be >= 1")
    if args.window is not None:
        if not args.window > 0:
            raise UserError(f"--window {args.window} must be > 0")
        cfg["window_s"] = args.window
    try:
        src = Path(args.scenario).read_text()
    except OSError as exc:
        raise UserError(f"cannot read scenario {args.scenario}: {exc.strerror}") from None
    load_scenario(args.scenario)  # validates (ScenarioError: one line)
    layout = args.layout or (HOSTED if args.quick or args.verdicts else "key")
    rows = plan_rows(cfg, layout)
    run_args = ["--pin-cpus"] if args.pin_cpus else []
    out = args.out or Path(f"runs/bench-{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    bench: dict[str, Any] = {"machine": machine(), "command": "loadshare bench " + " ".join(sys.argv[2:]),
                             "scenario": args.scenario, "config": {**cfg, "layout": layout, "rows": rows}}
    t_start = time.monotonic()
    if "floor" not in args.skip:
        log("floor: UDP round trip, machine stalls (with the real-time part); the in-process reference runs beside each lockstep row")
        bench["floor"] = {"udp_rtt_us": udp_rtt_us(cfg["udp_pings"]), "reference": {}}
        if "realtime" not in args.skip:
            bench["floor"]["timer_lateness_ms"] = timer_lateness_ms(cfg["timer_s"])
            bench["floor"]["timer_s"] = cfg["timer_s"]
    if "lockstep" not in args.skip:
        log("lockstep (each row between two in-process floor runs of its n)")
        bench["lockstep"] = []
        for n, layout in rows["lockstep"]:
            floor = "floor" not in args.skip
            key = "micro" not in args.skip and "micro" not in bench and (n, layout) == (KEY_ROWS["lockstep"][0], HOSTED)
            if key:  # the operations the row is compared with, timed on both sides of it (as its floor is)
                log("micro: the operations of one step, timed alone (before the row)")
                micro_before = micro_costs(args.scenario)
            before = reference_floor(args.scenario, n, cfg["lockstep_s"]) if floor else None
            res = _swarm(args.scenario, out / f"lockstep-n{n}-{layout}", n, cfg["lockstep_s"], True, layout, log,
                         run_args=run_args)
            bracket = bracketed_floor(before, reference_floor(args.scenario, n, cfg["lockstep_s"])) if floor else None
            if floor:
                bench["floor"]["reference"].setdefault(str(n), bracket)  # the first row's of this n
            bench["lockstep"].append(_lockstep_row(n, layout, res, bracket))
            _save(out, bench)
            if key:  # and right after it, before the machine's speed moves on (the floor's did ×1.8 within a minute)
                log("micro: the operations of one step, timed alone (after the row)")
                bench["micro"] = micro_part(args.scenario, bench["lockstep"], before=micro_before)
                _save(out, bench)
    if "micro" not in args.skip and "micro" not in bench:
        log("micro: the operations of one step, timed alone")
        bench["micro"] = micro_part(args.scenario, bench.get("lockstep", []))
        _save(out, bench)
    if "realtime" not in args.skip:
        log("real time")
        bench["realtime"] = []
        scenarios: dict[tuple[float, int], tuple[Path, dict]] = {}
        for repeat in range(args.repeat):
            for rate, n, layout in rows["realtime"]:
                if (rate, n) not in scenarios:
                    path = out / f"scenario-{rate:g}hz-n{n}.toml"
                    text, keys = row_scenario_text(src, rate, n, scale=not args.unscaled)
                    path.write_text(text)
                    if load_scenario(path).control.rate_hz != rate:
                        raise UserError(f"could not set control.rate_hz = {rate:g} in {args.scenario}")
                    scenarios[rate, n] = path, keys
                path, keys = scenarios[rate, n]
                for hosts in args.agent_hosts or [None]:
                    lay = layout if hosts is None else f"{HOSTS}{hosts}"
                    run_dir = out / (f"realtime-{rate:g}hz-n{n}-{lay}" + (f"-{repeat + 1}" if args.repeat > 1 else ""))
                    res = _swarm(str(path), run_dir, n, cfg["window_s"], False, lay, log, args.agent_arg, run_args,
                                 agent_hosts=hosts)
                    row = _realtime_row(n, rate, cfg["window_s"], lay, res)
                    row.update(scenario_file=str(path), scaled_keys=keys, repeat=repeat + 1)
                    bench["realtime"].append(row)
                    _save(out, bench)
        rates = sorted({r for r, _, _ in rows["realtime"]})
        bench["largest_realtime_n"] = {f"{r:g}": largest_holding(bench["realtime"], r, HOSTED) for r in rates}
        if any(lay == PER_AGENT for _, _, lay in rows["realtime"]):
            bench["largest_realtime_n_per_agent"] = {f"{r:g}": largest_holding(bench["realtime"], r, PER_AGENT)
                                                     for r in rates}
    bench["machine"]["loadavg_end"] = _loadavg()
    bench["bench_wall_s"] = time.monotonic() - t_start
    bench["verdicts"] = verdicts(bench)
    _save(out, bench)
    table = markdown_table(bench)
    print(table)
    print(f"wrote {out / 'bench.json'} and {out / 'bench.md'}")
    return 0
