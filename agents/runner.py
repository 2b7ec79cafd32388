"""``loadshare agent``: the decentralized controllers of one or several AMs over MAVLink and Zenoh.

One process hosts one agent by default (what real autopilots use) or several (``--id`` repeated,
``--ids FIRST-LAST``): each hosted agent has its own MAVLink link (socket, system id, lifecycle,
command sender) and its own neighbour-bus identity (publisher, subscribers, liveliness token,
received history), runs exactly the code of a lone agent (:mod:`loadshare.agents.agent`) and
learns its neighbours' states only from the bus. One event loop serves them all
(:mod:`loadshare.agents.host`). By default the hosted agents' buses share one Zenoh session
(``--zenoh-sessions per-host``: local delivery needs no network, measured ≈ 50× less CPU than
one session per agent, docs/agents.md); ``per-agent`` opens one session per agent as separate
processes would. See docs/agents.md.
"""

from __future__ import annotations

import argparse
import math
import re
import signal
from pathlib import Path

import zenoh

from loadshare.agents.agent import Agent, AgentOptions
from loadshare.agents.faults import agent_fault_options
from loadshare.agents.host import Host
from loadshare.agents.logs import EventLog
from loadshare.bridge.affinity import parse_cpus, pin
from loadshare.bridge.errors import UserError
from loadshare.bridge.events import EventWriter, NullEvents
from loadshare.bridge.neighbours import Inbox
from loadshare.bridge.ports import layout
from loadshare.bridge.scenario import Scenario, add_override_arguments, scenario_from_args
from loadshare.bridge.zenoh_config import add_zenoh_arguments, config_from_args

__all__ = ["add_arguments", "run", "parse_ids"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``loadshare agent``."""
    parser.add_argument("--id", type=int, action="append", default=[], metavar="N",
                        help="AM id, 0-based (vehicle system id = id + 1); repeat to host several agents")
    parser.add_argument("--ids", action="append", default=[], metavar="FIRST-LAST",
                        help="host the agents FIRST..LAST (inclusive), e.g. --ids 0-7")
    parser.add_argument("--scenario", required=True, metavar="FILE", help="scenario TOML file")
    parser.add_argument("--mavlink", metavar="URL", action="append", default=[],
                        help="pymavlink connection string, one per hosted agent in id order "
                             "(default: udpin on each vehicle's offboard port)")
    add_zenoh_arguments(parser)
    parser.add_argument("--zenoh-sessions", choices=("per-host", "per-agent"), default="per-host",
                        help="one Zenoh session shared by the hosted agents (default) or one per agent")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", dest="lockstep", action="store_true", default=True,
                      help="the plant in lockstep: wait (bounded) for every neighbour's message of each sample (default)")
    mode.add_argument("--realtime", dest="lockstep", action="store_false",
                      help="vehicles with their own clocks (real autopilots): use the freshest neighbour states")
    parser.add_argument("--connect-timeout", type=float, default=None, metavar="S",
                        help="give up when the vehicle's first HEARTBEAT has not come within S seconds "
                             "(default: wait as long as it takes, with a progress line every 5 s)")
    parser.add_argument("--heartbeat-timeout", type=float, default=10.0, metavar="S",
                        help="after connecting: give up when the vehicle sends no HEARTBEAT for S seconds (default 10)")
    parser.add_argument("--realtime-wait", type=float, default=0.0, metavar="F",
                        help="real time: wait at most F control periods for the neighbours' same-step messages "
                             "(default 0: the freshest states at once; > 0 only helps with the real-time plant)")
    parser.add_argument("--cpus", default=None, metavar="LIST",
                        help="run this process on these CPU cores only, e.g. 1 (Linux; see loadshare run --pin-cpus)")
    parser.add_argument("--events", type=Path, default=None, metavar="FILE",
                        help="append the agents' structured events to FILE (JSON lines, each with 'agent')")
    parser.add_argument("--stats-dir", type=Path, default=None, metavar="DIR",
                        help="write agent{id}_stats.json (publish / neighbour receipt wall times) there at exit")
    parser.add_argument("--stop-setpoints-at", type=float, default=None, metavar="T",
                        help="fault injection: send no setpoints from sim time T [s] on (docs/faults.md)")
    add_override_arguments(parser)


def parse_ids(ids: list[int], ranges: list[str], sc: Scenario) -> list[int]:
    """The hosted ids from ``--id`` and ``--ids FIRST-LAST`` (sorted, distinct, within 0..n−1).

    Raises
    ------
    UserError
        No id, a malformed range, a repeated id or one out of range (one line).
    """
    out = list(ids)
    for r in ranges:
        m = re.fullmatch(r"\s*(\d+)\s*-\s*(\d+)\s*", r)
        if m is None or int(m.group(1)) > int(m.group(2)):
            raise UserError(f"--ids {r!r} must be FIRST-LAST with FIRST <= LAST, e.g. 0-7")
        out.extend(range(int(m.group(1)), int(m.group(2)) + 1))
    if not out:
        raise UserError("give the agent id(s): --id N (repeatable) or --ids FIRST-LAST")
    dup = sorted({i for i in out if out.count(i) > 1})
    if dup:
        raise UserError(f"agent id(s) {dup} given more than once")
    for i in out:
        if not 0 <= i < sc.n:
            raise UserError(f"--id {i} is out of range for scenario {sc.name!r} (allowed: 0..{sc.n - 1})")
    return sorted(out)


def _positive(name: str, value: float | None, allow_none: bool = False) -> None:
    if value is None and allow_none:
        return
    if value is None or not (math.isfinite(value) and value > 0):
        raise UserError(f"{name} {value} must be > 0")


def _options(sc: Scenario, ids: list[int], args) -> dict[int, AgentOptions]:
    """Per hosted agent: its options (URL, neighbour mode, timeouts, faults, stats file)."""
    if args.mavlink and len(args.mavlink) != len(ids):
        raise UserError(f"--mavlink given {len(args.mavlink)} times for {len(ids)} agent(s): give one per id, in id order")
    urls = dict(zip(ids, args.mavlink, strict=True)) if args.mavlink else {i: layout(sc).agent_url(i) for i in ids}
    out = {}
    for i in ids:
        key, stop_at = agent_fault_options(sc, i, args.stop_setpoints_at)
        out[i] = AgentOptions(
            url=urls[i], lockstep=args.lockstep, realtime_wait=args.realtime_wait,
            heartbeat_timeout_s=args.heartbeat_timeout, connect_timeout_s=args.connect_timeout,
            mavlink_key=key, stop_setpoints_at_s=stop_at,
            stats_path=None if args.stats_dir is None else args.stats_dir / f"agent{i}_stats.json",
        )
    return out


def run(args: argparse.Namespace) -> int:
    """Run the hosted agents until each scenario ends or a signal arrives; 0 when every one stopped cleanly."""
    cpus = parse_cpus(args.cpus) if args.cpus is not None else None
    sc = scenario_from_args(args.scenario, args)
    ids = parse_ids(args.id, args.ids, sc)
    _positive("--heartbeat-timeout", args.heartbeat_timeout)
    _positive("--connect-timeout", args.connect_timeout, allow_none=True)
    if not 0.0 <= args.realtime_wait <= 1.0:
        raise UserError(f"--realtime-wait {args.realtime_wait} must be within 0..1 control periods")
    options = _options(sc, ids, args)
    shared = args.zenoh_sessions == "per-host"
    configs = {"host": config_from_args(sc, ids, args)} if shared else {i: config_from_args(sc, i, args) for i in ids}
    events = EventWriter(args.events, "agents" if len(ids) > 1 else f"agent{ids[0]}") if args.events else NullEvents()
    inbox = Inbox()
    session = None
    logs = [EventLog(i, events=events) for i in ids]
    try:
        if shared:
            try:
                session = zenoh.open(configs["host"])
            except zenoh.ZError as exc:
                raise UserError(f"cannot open the Zenoh neighbour bus: {exc}") from None
        agents = [Agent(sc, i, options[i], log=lg, inbox=inbox, zenoh_session=session,
                        zenoh_config=None if shared else configs[i]) for i, lg in zip(ids, logs, strict=True)]
        if cpus is not None:
            pin(cpus)  # the loop's thread, after the shared session started its own threads: those stay free
        Host(agents, inbox).run()
    finally:
        # the agents are done (or failed): a stop signal now asks for what is happening, and must not cut the
        # closing of the session and the records short (tools/cli.console covers the interpreter's wind-down)
        stops = {s: signal.signal(s, signal.SIG_IGN) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            if session is not None:
                session.close()
            inbox.close()
            for lg in logs:
                lg.close()
            events.close()
        finally:
            for s, h in stops.items():
                signal.signal(s, h)
    failed = [a for a in agents if a.exit_code]
    if not failed:
        return 0
    if len(failed) == 1 and len(agents) == 1:
        raise UserError(failed[0].error or f"agent {failed[0].id} failed")
    raise UserError("; ".join(f"agent {a.id}: {a.error or 'failed'}" for a in failed))
