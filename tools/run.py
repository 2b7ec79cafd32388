"""``loadshare run SCENARIO``: plant, n agents and their Zenoh sessions, recorded and reported.

The run starts ``loadshare plant`` and the agents as real subprocesses: K agent host
processes (``loadshare agent --id a --id b …``; every agent keeps its own MAVLink link and
Zenoh identity), K chosen for the machine (:func:`default_agent_hosts`) or set with
``--agent-hosts K`` (K = n: one process per agent). An agent that a fault kills and restarts
runs in a process of its own. The run waits until every vehicle is armed in offboard/guided
(the plant's start gate), follows the run, stops everything it started (and only that),
then writes into ``--out DIR``:

* ``summary.json`` — the reference run's metric keys plus ``mode``, ``wall_s``,
  ``realtime_factor``, ``startup_s``, ``vehicles`` (per-vehicle setpoint counts and losses),
  ``agents`` (each agent's summary counters), ``limits`` (per AM: time at the speed caps and the
  workspace limit, flown and commanded; tools/limits.py), ``agent_hosts`` / ``agents_per_host`` /
  ``agent_host_ids`` / ``cpu_pinning`` (the layout that ran), ``deviation_from_reference`` and
  ``reference_metrics`` (the in-process reference of the same scenario, computed in the
  same invocation), ``interrupted``; ``deadlines`` (missed deadlines per vehicle, start-up —
  some but not every agent controls — and steady state, from the plant's ``plant_stats.json``)
  and, in real time, ``stall_probe`` (the machine's own stalls in the same windows: a lone
  process beside the swarm, :mod:`loadshare.tools.stalls`, recorded to ``stall_probe.f64``)
  and ``realtime_fidelity`` (:func:`loadshare.tools.metrics.fidelity`: the metrics within
  real time's bounds of the reference's, flagged in report.md when not);
* ``truth.csv`` (the plant's ground truth), ``vehicle{i}.tlog`` (one per vehicle
  link), ``plant.log`` and ``agents{k}.log`` (human-readable logs), ``plant.events.jsonl``
  and ``agents{k}.events.jsonl`` (the processes' structured events, which is all this
  module reads of them);
* ``states.png``, ``trajectories.png`` and ``report.md``.

A process that fails makes the run exit with status 1 and a message naming the
process and its last log lines. Ctrl-C (SIGINT) or SIGTERM stops the swarm in
order (agents first, so they leave offboard while the plant still answers), and
the summary is still written, marked ``"interrupted": true``; the exit status is 130.
"""

from __future__ import annotations

import argparse
import ctypes
import dataclasses
import json
import math
import os
import shlex
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

from loadshare.bridge import autopilots
from loadshare.bridge.affinity import available_cpus, plan_pinning
from loadshare.bridge.errors import UserError
from loadshare.bridge.events import EventReader
from loadshare.bridge.ports import layout
from loadshare.bridge.records import Trajectory, load_truth
from loadshare.bridge.scenario import Scenario, add_override_arguments, scenario_from_args
from loadshare.bridge.signing import SigningKeyError, key_for
from loadshare.tools.faults import FaultDirector
from loadshare.tools.limits import limit_usage
from loadshare.tools.metrics import attitude_errors, deviation, edge_errors, fidelity, summarize
from loadshare.tools.plots import render_all
from loadshare.tools.procs import AgentHostOptions, Overrides, PlantOptions, agent_command, events_path, plant_command
from loadshare.tools.reference import run_reference
from loadshare.tools.reference_cli import write_summary
from loadshare.tools.report import metrics_table, save_scenario, write_report
from loadshare.tools.soak import MemorySampler, report_lines, soak_summary
from loadshare.tools.stalls import TIMER_PERIOD_S, window_summary

__all__ = ["add_arguments", "run", "Swarm", "default_agent_hosts", "plan_agent_hosts", "vehicle_counters",
           "deadline_figures", "REALTIME_WAIT_PERIODS"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``loadshare run``."""
    p.add_argument("scenario", help="scenario TOML file")
    p.add_argument("--out", help="output directory (default runs/<scenario>-<timestamp>)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", dest="lockstep", action="store_true", default=True,
                      help="simulated time advances when every agent has answered (default)")
    mode.add_argument("--realtime", dest="lockstep", action="store_false", help="simulated time follows the wall clock")
    add_override_arguments(p)
    p.add_argument("--speed", type=float, default=1.0, help="real-time pace factor X (real time only), default 1")
    p.add_argument("--dialect", choices=autopilots.names(), help="autopilot the plant imitates (default: scenario)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.add_argument("--startup-timeout", type=float, default=90.0, metavar="S",
                   help="wall-clock bound for all vehicles to become active (default 90)")
    p.add_argument("--stall-timeout", type=float, default=60.0, metavar="S",
                   help="fail when simulated time does not advance for S wall seconds (default 60)")
    p.add_argument("--no-reference", action="store_true", help="skip the in-process reference comparison")
    p.add_argument("--no-plots", action="store_true",
                   help="skip the figures (states.png, trajectories.png; matplotlib is then not loaded)")
    p.add_argument("--agent-hosts", type=int, default=None, metavar="K",
                   help="agent host processes (default: one per CPU core in real time, one per core but one in "
                        "lockstep or with --pin-cpus; at most n; K = n: one process per agent)")
    p.add_argument("--pin-cpus", action="store_true",
                   help="pin the plant to the first core and each agent host's loop to one of the others (Linux; real "
                        "time: lower median latency, the processes no longer wait for each other's core)")
    p.add_argument("--agent-arg", action="append", default=[], metavar="ARG",
                   help="extra argument for every agent process (repeatable; e.g. --agent-arg=--realtime-wait=0: "
                        f"the freshest neighbour states at once instead of a same-stamp wait of {REALTIME_WAIT_PERIODS:g} "
                        "periods in real time)")


KEPT_EVENTS = frozenset({"lifecycle_failed", "summary", "counters", "mode"})
"""The events the run keeps after reading them (what its summary and failure messages read back through
:meth:`Swarm.plant_events` / :meth:`Swarm.agent_events`); the rest it acts on as they come and lets go,
so its memory stays flat over a run of any length (a real-time soak writes thousands of
``neighbours_missing`` / ``neighbours_back`` pairs an hour)."""
END_WAIT_S = 60.0
"""Once the plant ended, how long [s wall] the run waits for the agent processes and the plant to exit by
themselves before it stops them (SIGTERM, then SIGKILL): a failure guard, not a pace. They end within a second
or two of the plant on an idle machine; 15 s ran out in a test suite at two workers per core beside other work,
and the agent it then stopped with SIGTERM, done and its summary written, died of it and made the run fail
(a stop signal after an agent's loop ended no longer changes its status: agents/runner.py, tools/cli.console)."""
REALTIME_WAIT_PERIODS = 0.5
"""Real time: bound of the agents' same-stamp neighbour wait [control periods] (``loadshare agent
--realtime-wait``). Every vehicle of our plant shares one clock, so the neighbours' messages of a
sample's stamp do come; an agent that took the freshest ones at once (``--realtime-wait 0``) sees a
neighbour processed after it one period old, and that lag alone keeps the paper's payload at a
steady attitude offset (5e-5 rad at 60 s, loaded 2-core machine; an in-process loop with the
same lag gives 5.4e-5 rad; docs/operations.md). With the wait a real-time paper run ends at the
reference's attitude (1.1e-7 rad after 30 s, max |Δq| 1.2e-6)."""


def default_agent_hosts(n: int, cpus: int | None, realtime: bool = False, pinned: bool = False) -> int:
    """Agent host processes for ``n`` agents on a machine with ``cpus`` cores (at least 1, at most n).

    Lockstep (and ``--pin-cpus``): one per core but one. The plant steps every vehicle and waits
    for all of them, the agents wait for the plant: the two take turns, and a second host only
    adds cross-process bus traffic (2-core machine, n = 8: 4.5–4.95× real time with one host,
    3.8–4.1× with two). Pinning gives the plant a core of its own.

    Real time: one per core. The plant sleeps most of each period and the hosts serve their
    agents side by side (2-core machine, 30 s runs, n = 8 at 100 Hz: median latency 2.7 → 1.75
    ms, p99 4.9 → 3.4 ms, misses 3–19 → 0–1; n = 64 at 50 Hz: misses 3 937 → 528; three hosts
    are worse again; docs/benchmarks.md). Beside other work (fifth session, other processes 120–175 % of
    the two cores, 60 s, three A/B pairs each) one host did better at n = 8 (40–1 562 misses against
    929–9 056, pinned or not) and worse at n = 64 unpinned in two pairs of three; no layout removed the
    contention at n = 64, so the default stays (docs/benchmarks.md, "Issue 22, fifth session").
    """
    per_core = (cpus or 1) if realtime and not pinned else (cpus or 1) - 1
    return max(1, min(n, per_core))


def plan_agent_hosts(n: int, hosts: int | None, cpus: int | None, isolated: Sequence[int] = (),
                     realtime: bool = False, pinned: bool = False) -> list[tuple[int, ...]]:
    """The agent ids of each agent host process, ordered by their first id.

    Parameters
    ----------
    n : int
        Number of agents (ids 0 … n-1).
    hosts : int or None
        Host processes for the agents that share processes (None: :func:`default_agent_hosts`);
        more than there are such agents means one process each.
    cpus : int or None
        Cores of the machine (``os.cpu_count()``).
    isolated : sequence of int
        Agents that run alone in their own process (a fault kills and restarts them).
    realtime, pinned : bool
        The run's mode and ``--pin-cpus`` (they choose the default, :func:`default_agent_hosts`).

    Returns
    -------
    list of tuple of int
        Contiguous, balanced groups of the shared agents (sizes differ by at most one) and
        one group per isolated agent.
    """
    alone = sorted({i for i in isolated if 0 <= i < n})
    shared = [i for i in range(n) if i not in alone]
    groups: list[tuple[int, ...]] = [(i,) for i in alone]
    if shared:
        k = default_agent_hosts(len(shared), cpus, realtime, pinned) if hosts is None else max(1, min(hosts, len(shared)))
        size, extra = divmod(len(shared), k)
        at = 0
        for j in range(k):
            m = size + (1 if j < extra else 0)
            groups.append(tuple(shared[at:at + m]))
            at += m
    return sorted(groups, key=lambda g: g[0])


def _check_ports_free(sc: Scenario) -> None:
    """Refuse to start when a port of the layout is taken (before anything starts)."""
    lay = layout(sc)
    udp = [(lay.local_port(i), "plant vehicle") for i in range(sc.n)]
    udp += [(lay.offboard_port(i), "agent MAVLink") for i in range(sc.n)]
    for port, what in udp:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind((sc.network.host if what == "plant vehicle" else "0.0.0.0", port))
        except OSError:
            raise UserError(f"UDP port {port} ({what}) is in use: is another swarm running?") from None
        finally:
            s.close()
    for i in range(sc.n):
        port = lay.zenoh_port(i)
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        # as Zenoh's listener does: connections of a previous run in TIME_WAIT do not block it
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((sc.network.host, port))
        except OSError:
            raise UserError(f"TCP port {port} (agent {i} Zenoh) is in use: is another swarm running?") from None
        finally:
            s.close()


def _die_with_parent() -> None:  # pragma: no cover - runs in the child before exec
    """Linux: the child gets SIGTERM if ``loadshare run`` dies (no orphans even on SIGKILL)."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


@dataclasses.dataclass
class Child:
    """One started process, its log and its structured events."""

    name: str
    proc: subprocess.Popen
    log_path: Path
    log: IO[str]
    events: EventReader
    """Its ``--events`` file, read incrementally."""
    agents: tuple[int, ...] = ()
    """Agent ids it hosts (empty for the plant)."""

    def label(self) -> str:
        """``agents0 (agents 0-3)`` for messages."""
        if not self.agents:
            return self.name
        a = self.agents
        contiguous = len(a) >= 4 and a[-1] - a[0] == len(a) - 1
        ids = f"{a[0]}–{a[-1]}" if contiguous else ", ".join(map(str, a))
        return f"{self.name} (agent{'s' if len(self.agents) > 1 else ''} {ids})"

    def tail(self, lines: int = 8) -> str:
        """The last lines of its log."""
        try:
            text = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join("    " + t for t in text[-lines:])


class Progress:
    """One refreshed line on a terminal, plain periodic lines otherwise."""

    def __init__(self, quiet: bool, stream: IO[str] = sys.stderr, period_s: float = 2.0):
        self.quiet = quiet
        self.stream = stream
        self.tty = stream.isatty()
        self.period = 0.2 if self.tty else period_s
        self._last = 0.0

    def show(self, text: str, force: bool = False) -> None:
        """Show a status line (rate-limited)."""
        if self.quiet:
            return
        now = time.monotonic()
        if not force and now - self._last < self.period:
            return
        self._last = now
        if self.tty:
            self.stream.write("\r\033[K" + text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def done(self) -> None:
        """End the refreshed line."""
        if self.tty and not self.quiet:
            self.stream.write("\n")
            self.stream.flush()


class TruthTail:
    """Follows a growing truth.csv and decodes its last complete row."""

    def __init__(self, path: Path, sc: Scenario):
        self.path, self.sc = path, sc
        self._f: IO[str] | None = None
        self._buf = ""
        self.last: np.ndarray | None = None
        self.rows = 0

    def poll(self) -> None:
        """Read what was appended since the last call."""
        if self._f is None:
            if not self.path.exists():
                return
            self._f = open(self.path, encoding="ascii", errors="replace")
            self._f.readline()  # header
        chunk = self._f.read()
        if not chunk:
            return
        self._buf += chunk
        *lines, self._buf = self._buf.split("\n")
        for line in lines[-1:]:
            try:
                self.last = np.array([float(x) for x in line.split(",")])
            except ValueError:
                continue
        self.rows += len(lines)

    def status(self) -> tuple[float, float, float] | None:
        """(sim time [s], attitude error [rad], max edge error [m]) of the last row."""
        if self.last is None:
            return None

        tr = Trajectory.from_rows(self.last[None, :], self.sc.n)
        theta = float(attitude_errors(tr, self.sc)[0])
        emax = float(np.linalg.norm(edge_errors(tr, self.sc), axis=2).max())
        return float(self.last[0]), theta, emax

    def close(self) -> None:
        """Close the file."""
        if self._f:
            self._f.close()


class Swarm:
    """The processes of one run: the plant and the agent host processes, with their events.

    Parameters
    ----------
    sc : Scenario
        The effective scenario (overrides applied).
    scenario_file : str
        The scenario file the processes load (with the same overrides on their command line).
    out : path
        Run directory.
    args : argparse.Namespace
        ``loadshare run`` options.
    """

    def __init__(self, sc: Scenario, scenario_file: str, out: Path, args: argparse.Namespace):
        self.sc, self.file, self.out, self.args = sc, scenario_file, out, args
        self.plant: Child | None = None
        self.agents: list[Child] = []
        """Agent host processes that count (a killed one is taken out by the fault director)."""
        self.retired: list[Child] = []
        """Agent host processes killed by a fault (their events still count)."""
        self.hosts = plan_agent_hosts(sc.n, args.agent_hosts, os.cpu_count(),
                                      isolated=[sc.faults.kill_agent] if sc.faults.kill_agent >= 0 else [],
                                      realtime=not args.lockstep, pinned=args.pin_cpus)
        """Agent ids of each agent host process k (``agents{k}``)."""
        self.pinning = plan_pinning(len(self.hosts), available_cpus()) if args.pin_cpus else None
        """(plant cores, cores of each agent host) with ``--pin-cpus``, else None."""
        self._host_cpus = {} if self.pinning is None else dict(zip(self.hosts, self.pinning[1], strict=True))
        """Agent ids of a host → its cores (a restarted host keeps the cores of its group)."""
        self.gate_wall: float | None = None
        """``time.monotonic()`` of the plant's start gate (None before)."""
        self.gate_unix: float | None = None
        """Unix time of the plant's start gate (its event's ``wall_unix_s``)."""
        self.active: set[int] = set()
        """Vehicles the plant reports active (before the gate)."""
        self.agent_failures: list[str] = []
        """One line per agent that exited with an error (from its ``exit`` / ``lifecycle_failed`` events)."""
        self.director = FaultDirector(self)
        """Kill/restart faults (tools/faults.py)."""
        self.probe: subprocess.Popen | None = None
        """Real time: the machine-stall probe beside the swarm (tools/stalls.py), recording to :attr:`probe_path`."""
        self.probe_path = out / "stall_probe.f64"
        self.memory = MemorySampler()
        """Resident memory of every process over time (tools/soak.py, summary.json ``soak``)."""

    def _overrides(self) -> Overrides:
        a = self.args
        key = getattr(a, "mavlink_key", None)
        return Overrides(n=a.n, duration_s=a.duration, faults=tuple(getattr(a, "fault", None) or ()),
                         mavlink_key=Path(key) if key else None)

    def _clock(self) -> str:
        return "lockstep" if self.args.lockstep else "realtime"

    def agent_argv(self, ids: Sequence[int], events: Path) -> list[str]:
        """Command line of an agent host process for agents ``ids`` writing its events to ``events``."""
        return agent_command(AgentHostOptions(
            tuple(ids), self.file, self._clock(), events, self._overrides(),
            realtime_wait=None if self.args.lockstep else REALTIME_WAIT_PERIODS,  # --agent-arg overrides it
            extra=tuple(self.args.agent_arg), cpus=self._host_cpus.get(tuple(ids))))

    def spawn_agents(self, name: str, ids: Sequence[int]) -> Child:
        """Start an agent host process ``name`` for agents ``ids`` (log ``name.log``, events ``name.events.jsonl``)."""
        events = events_path(self.out, name)
        return self._spawn(name, self.agent_argv(ids, events), events, tuple(ids))

    def _spawn(self, name: str, argv: list[str], events: Path, agents: tuple[int, ...] = ()) -> Child:
        log_path = self.out / f"{name}.log"
        log = open(log_path, "w", encoding="utf-8", buffering=1)
        # processes append to their events file: one left in a reused --out by an earlier run would
        # be read as this run's (its gate, its agents' exit codes)
        events.write_text("", encoding="utf-8")
        log.write("# " + shlex.join(argv) + "\n")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        proc = subprocess.Popen(
            argv, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, env=env,
            start_new_session=True, preexec_fn=_die_with_parent,
        )
        return Child(name, proc, log_path, log, EventReader(events, keep=KEPT_EVENTS), agents)

    def start(self) -> None:
        """Start the plant, then every agent host process (real time: the stall probe first)."""
        if not self.args.lockstep:
            self.probe_path.unlink(missing_ok=True)  # one of an earlier run in a reused --out is not this run's
            self.probe = subprocess.Popen([sys.executable, "-m", "loadshare.tools.stalls", str(self.probe_path)],
                                          stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                          start_new_session=True, preexec_fn=_die_with_parent)
        events = events_path(self.out, "plant")
        plant_argv = plant_command(PlantOptions(
            self.file, self._clock(), self.out, events, self._overrides(),
            speed=None if self.args.lockstep else self.args.speed, dialect=self.args.dialect or None,
            cpus=self.pinning[0] if self.pinning is not None else None))
        self.plant = self._spawn("plant", plant_argv, events)
        for k, ids in enumerate(self.hosts):
            self.agents.append(self.spawn_agents(f"agents{k}", ids))

    def host_of(self, agent: int) -> Child:
        """The running process that hosts ``agent``."""
        return next(c for c in self.agents if agent in c.agents)

    @property
    def children(self) -> list[Child]:
        """Every started process that counts (the plant and the agent hosts not killed by a fault)."""
        return ([self.plant] if self.plant else []) + self.agents

    def poll_events(self) -> None:
        """Read what every process appended to its events and act on it (gate, activity, agent failures)."""
        if self.plant is not None:
            for e in self.plant.events.poll():
                kind = e["event"]
                if kind == "gate_open" and self.gate_unix is None:
                    self.gate_unix = float(e["wall_unix_s"])
                    self.gate_wall = time.monotonic() - max(0.0, time.time() - self.gate_unix)
                elif kind == "vehicle_active":
                    self.active.add(int(e["vehicle"]))
                elif kind == "vehicle_inactive":
                    self.active.discard(int(e["vehicle"]))
        for c in self.agents:
            for e in c.events.poll():
                if e["event"] == "exit" and e.get("code") not in (0, None):
                    reasons = [f["reason"] for f in c.events.named("lifecycle_failed") if f.get("agent") == e.get("agent")]
                    reasons = reasons or ([e["error"]] if e.get("error") else [])  # failed before flying
                    self.agent_failures.append(f"agent {e.get('agent')} in {c.name} exited with code {e.get('code')}"
                                               + (f": {reasons[-1]}" if reasons else ""))

    def plant_events(self, name: str) -> list[dict[str, Any]]:
        """The plant's events named ``name`` read so far."""
        return self.plant.events.named(name) if self.plant else []

    def agent_events(self, name: str) -> list[dict[str, Any]]:
        """Every agent event named ``name`` read so far (killed and restarted processes included)."""
        return [e for c in self.retired + self.agents for e in c.events.named(name)]

    def stop(self, grace_s: float = 8.0) -> None:
        """Stop agents (SIGTERM), then the plant, then SIGKILL whatever is left; read the last events."""
        for group in (self.agents, [self.plant] if self.plant else []):
            for c in group:
                if c.proc.poll() is None:
                    try:
                        c.proc.send_signal(signal.SIGTERM)
                    except ProcessLookupError:
                        pass
            deadline = time.monotonic() + grace_s
            for c in group:
                try:
                    c.proc.wait(max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    c.proc.kill()
                    c.proc.wait()
        if self.probe is not None and self.probe.poll() is None:
            self.probe.send_signal(signal.SIGTERM)  # it writes its record and exits
            try:
                self.probe.wait(grace_s)
            except subprocess.TimeoutExpired:
                self.probe.kill()
                self.probe.wait()
        for c in self.children + self.retired:
            c.log.close()
            c.events.poll()
            c.events.close()

    def wait_end(self, timeout_s: float) -> None:
        """Wait for every process to end by itself (bounded)."""
        deadline = time.monotonic() + timeout_s
        for c in self.agents + ([self.plant] if self.plant else []):
            try:
                c.proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                return

    def layout(self) -> dict[str, Any]:
        """``agent_hosts``, ``agents_per_host``, ``cpu_pinning``, ``agent_host_ids`` of summary.json: the layout that ran."""
        return {"agent_hosts": len(self.hosts), "agents_per_host": [len(g) for g in self.hosts],
                "cpu_pinning": None if self.pinning is None else {"plant": list(self.pinning[0]),
                                                                  "agent_hosts": [list(c) for c in self.pinning[1]]},
                "agent_host_ids": [list(g) for g in self.hosts]}


class _Interrupted(Exception):
    pass


def vehicle_counters(events: list[dict[str, Any]]) -> dict[str, dict[str, int]]:
    """``vehicles`` of summary.json: vehicle index (str) -> counters, from the plant's ``counters`` events."""
    return {str(e["vehicle"]): dict(e.get("counters") or {}) for e in events if "vehicle" in e}


def _agent_summaries(events: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """``agents`` of summary.json: agent id (str) -> its last ``summary`` event's fields."""
    skip = {"event", "source", "wall_unix_s", "agent"}
    return {str(e["agent"]): {k: v for k, v in e.items() if k not in skip} for e in events if "agent" in e}


def run(args: argparse.Namespace) -> int:
    """Run a scenario through real processes and report it."""
    sc = scenario_from_args(args.scenario, args)
    if args.dialect:
        sc = dataclasses.replace(sc, network=dataclasses.replace(sc.network, dialect=args.dialect))
    if not (math.isfinite(args.speed) and 0 < args.speed <= 1000):
        raise UserError(f"--speed {args.speed} is out of range (allowed: > 0 and <= 1000)")
    for name in ("startup_timeout", "stall_timeout"):
        if not getattr(args, name) > 0:
            raise UserError(f"--{name.replace('_', '-')} must be > 0")
    if args.agent_hosts is not None and args.agent_hosts < 1:
        raise UserError(f"--agent-hosts {args.agent_hosts} must be >= 1")
    try:
        for i in range(sc.n):
            key_for(sc, i)
    except SigningKeyError as exc:
        raise UserError(str(exc)) from None
    _check_ports_free(sc)
    out = Path(args.out or f"runs/{sc.name}-{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    save_scenario(out, sc)
    swarm = Swarm(sc, args.scenario, out, args)
    progress = Progress(args.quiet)
    interrupted = False
    failure: str | None = None

    def on_signal(signum, frame):
        raise _Interrupted()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    tail = TruthTail(out / "truth.csv", sc)
    t_start, t_start_unix = time.monotonic(), time.time()
    try:
        try:
            swarm.start()
            failure = _follow(swarm, tail, progress, args, t_start)
            if failure is None:
                swarm.wait_end(END_WAIT_S)
        except _Interrupted:
            interrupted = True
            progress.show("interrupted: stopping the swarm", force=True)
        finally:
            for s in (signal.SIGINT, signal.SIGTERM):
                signal.signal(s, signal.SIG_IGN)
            swarm.stop()
            progress.done()
            tail.close()
        wall = time.monotonic() - (swarm.gate_wall or t_start)
        if failure is None and not interrupted:
            bad = [c for c in swarm.children if c.proc.returncode not in (0,)]
            if bad:
                c = bad[0]
                failure = f"{c.label()} exited with status {c.proc.returncode}; last log lines:\n{c.tail()}"
        startup = swarm.gate_unix - t_start_unix if swarm.gate_unix is not None else None
        try:
            summary = _report(sc, out, swarm, args, wall, startup, interrupted, failure)
        except OSError as exc:  # e.g. the output directory was removed while the run went on
            why = f"; run failed: {failure.splitlines()[0]}" if failure else ""
            raise UserError(f"cannot write the run's records into {out}: {exc.strerror or exc}{why}") from None
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    if not args.quiet:
        if summary is not None:
            print(metrics_table(summary, summary.get("reference_metrics")))
            dev = summary.get("deviation_from_reference")
            if dev:
                print("deviation from reference: " + ", ".join(f"{k} = {v:.3g}" for k, v in dev.items() if k != "samples_compared"))
        print(f"wrote {out}")
    if failure:
        print(f"loadshare: error: run failed: {failure}", file=sys.stderr)
        return 1
    if interrupted:
        print("loadshare: run interrupted; records are in " + str(out), file=sys.stderr)
        return 130
    return 0


def _failed_process(swarm: Swarm) -> str | None:
    """A failure message for a process that exited with an error, or for an agent that did."""
    for c in swarm.children:
        code = c.proc.poll()
        if code is not None and code != 0:
            c.events.poll()
            swarm.poll_events()
            why = "".join(f"\n  {x}" for x in swarm.agent_failures)
            return f"{c.label()} exited with status {code}{why}; last log lines:\n{c.tail()}"
    if swarm.agent_failures:
        return swarm.agent_failures[0]
    return None


def _follow(swarm: Swarm, tail: TruthTail, progress: Progress, args: argparse.Namespace, t_start: float) -> str | None:
    """Watch the run until the plant ends; returns a failure message or None."""
    sc = swarm.sc
    last_t, last_advance = -1.0, time.monotonic()
    while True:
        time.sleep(0.05)
        now = time.monotonic()
        swarm.poll_events()
        failed = _failed_process(swarm)
        if failed:
            return failed
        if swarm.gate_wall is None:
            last_advance = now
            if now - t_start > args.startup_timeout:
                return (f"not every vehicle became active within {args.startup_timeout:g} s "
                        f"({len(swarm.active)} of {sc.n} did; plant log: {swarm.plant.log_path if swarm.plant else '?'}); "
                        "plant log tail:\n" + (swarm.plant.tail() if swarm.plant else ""))
            progress.show(f"[{now - t_start:5.1f} s] waiting for {sc.n} vehicles to become active ({len(swarm.active)} active) …")
        tail.poll()
        _sample_memory(swarm, now)
        st = tail.status()
        swarm.director.poll(None if st is None or swarm.gate_wall is None else st[0])
        if st is not None and swarm.gate_wall is not None:
            t, theta, emax = st
            if t > last_t:
                last_t, last_advance = t, now
            rtf = t / max(1e-9, now - swarm.gate_wall)
            progress.show(f"t = {t:6.2f}/{sc.duration_s:g} s  rtf {rtf:5.1f}x  attitude err {theta:.4f} rad  max formation err {emax:.4f} m")
        if swarm.plant is not None and swarm.plant.proc.poll() == 0:
            return None
        if swarm.gate_wall is not None and now - last_advance > args.stall_timeout:
            return f"simulated time stopped at t = {last_t:.3f} s for {args.stall_timeout:g} s; plant log tail:\n" + (swarm.plant.tail() if swarm.plant else "")


def deadline_figures(plant_stats: Path, probe: Path | None) -> dict[str, Any]:
    """``deadlines`` and ``stall_probe`` of summary.json from the plant's ``plant_stats.json`` and the probe's record.

    ``deadlines``: per window (``startup``: some but not every vehicle's client answers samples;
    ``steady``: every one does, until the end) the missed deadlines and the deadlines per vehicle,
    their sums and the missed fraction. ``stall_probe`` (real time): the machine-stall probe's
    wake-up lateness [ms] in the same windows (start-up: from the run's start to the plant's
    ``loop`` mark; steady: from it to the end of the deadline window). Empty when the plant left
    no stats.
    """
    try:
        ps = json.loads(plant_stats.read_text())
    except (OSError, ValueError):
        return {}
    out: dict[str, Any] = {}

    def window(missed: list[int], deadlines: list[int]) -> dict[str, Any]:
        m, d = int(sum(missed)), int(sum(deadlines))
        return {"missed": m, "deadlines": d, "missed_fraction": m / d if d else None,
                "missed_per_vehicle": list(missed), "deadlines_per_vehicle": list(deadlines)}

    if "startup_missed_per_vehicle" in ps:
        out["deadlines"] = {
            "control_period_s": ps.get("control_period_s"),
            "startup": window(ps["startup_missed_per_vehicle"], ps["startup_deadlines_per_vehicle"]),
            "steady": window(ps["missed_per_vehicle"], ps["deadlines_per_vehicle"]),
        }
    if probe is not None:
        marks = ps.get("marks_monotonic_s") or {}
        loop = marks.get("loop")
        last = marks.get("leaving", marks.get("end"))
        startup = window_summary(probe, None, loop)
        steady = window_summary(probe, loop, last) if loop is not None else None
        if startup is not None:
            out["stall_probe"] = {"period_s": TIMER_PERIOD_S, "startup": startup, "steady": steady}
    return out


def _report(sc: Scenario, out: Path, swarm: Swarm, args: argparse.Namespace, wall: float, startup_s: float | None,
            interrupted: bool, failure: str | None) -> dict[str, Any] | None:
    """Summary, figures and report from whatever the run left."""

    try:
        tr = load_truth(out / "truth.csv")
    except (OSError, ValueError):
        tr = None
    mode = "lockstep" if args.lockstep else "realtime"
    if tr is None or len(tr.t) < 2:
        (out / "summary.json").write_text(json.dumps({
            "scenario": sc.name, "n": sc.n, "mode": mode, "interrupted": interrupted, "failure": failure,
            "samples": 0 if tr is None else len(tr.t), "startup_s": startup_s, **swarm.layout(),
        }, indent=2) + "\n")
        return None
    extra: dict[str, Any] = {
        "mode": mode,
        "wall_s": wall,
        "realtime_factor": float(tr.t[-1]) / wall if wall > 0 else None,
        "startup_s": startup_s,
        "interrupted": interrupted,
        "failure": failure,
        "overrides": {k: v for k, v in (("n", args.n), ("duration_s", args.duration)) if v is not None},
        "vehicles": vehicle_counters(swarm.plant_events("counters")),
        "agents": _agent_summaries(swarm.agent_events("summary")),
        **swarm.layout(),
        "exit_codes": {c.name: c.proc.returncode for c in swarm.children},
    }
    extra["limits"] = limit_usage(tr, sc, extra["agents"])
    if swarm.director.active:
        extra["faults"] = swarm.director.summary(tr, sc, swarm.plant_events("mode"))
    extra.update(deadline_figures(out / "plant_stats.json", swarm.probe_path if swarm.probe is not None else None))
    ref_metrics = None
    if not args.no_reference:
        ref = run_reference(sc)
        extra["deviation_from_reference"] = deviation(tr, ref)
        ref_metrics = summarize(ref, sc)
        extra["reference_metrics"] = ref_metrics
        if not args.lockstep:
            extra["realtime_fidelity"] = fidelity(summarize(tr, sc), ref_metrics, tr, ref, sc)
    extra["soak"] = _soak(swarm, out, len(tr.t), extra["vehicles"], t0=swarm.gate_wall)
    summary = write_summary(out, sc, tr, extra)
    if not args.no_plots:
        render_all(tr, sc, out)
    write_report(out, summary, ref_metrics, figures=not args.no_plots)
    with open(out / "report.md", "a", encoding="utf-8") as f:
        f.write("\n".join(report_lines(extra["soak"])) + "\n")
    return summary


def _sample_memory(swarm: Swarm, now: float) -> None:
    """Sample the resident memory of this process, of every running child and of the stall probe (tools/soak.py)."""
    procs = {"run": os.getpid()}
    procs.update({c.name: c.proc.pid for c in swarm.children if c.proc.poll() is None})
    if swarm.probe is not None and swarm.probe.poll() is None:
        procs["stall_probe"] = swarm.probe.pid
    swarm.memory.poll(procs, now)


def _soak(swarm: Swarm, out: Path, truth_rows: int, vehicles: dict, t0: float | None) -> dict[str, Any]:
    """summary.json ``soak``: memory over time, truth rows, setpoints and neighbour messages sent vs received."""
    try:
        stats = json.loads((out / "plant_stats.json").read_text())
    except (OSError, ValueError):
        stats = None
    t0 = t0 if t0 is not None else min((s[0][0] for s in swarm.memory.series.values() if s), default=0.0)
    return soak_summary(swarm.memory, t0, truth_rows, stats, vehicles, swarm.agent_events("summary"))
