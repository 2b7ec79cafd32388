"""The command lines of loadshare's processes, built in one place (and read back in one place).

``loadshare run`` (tools/run.py), the pytest plugin (tools/pytest_plugin.py) and the bench
(tools/bench.py) start plants, agent hosts and whole runs as child processes. Their argv lists
come from here, from typed options: :func:`plant_command` (:class:`PlantOptions`),
:func:`agent_command` (:class:`AgentHostOptions`), :func:`run_command` (:class:`RunOptions`); the
scenario overrides that plant and agents both take are one :class:`Overrides`. :func:`role_of`
is the inverse the bench needs (which process of a run a command line is).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from loadshare.bridge.affinity import format_cpus

__all__ = ["CLI", "descendants", "command_line", "Overrides", "PlantOptions", "AgentHostOptions", "RunOptions", "plant_command", "agent_command",
           "run_command", "events_path", "role_of", "PLANT", "AGENT", "RUN", "CLOCKS"]

CLI = (sys.executable, "-m", "loadshare.tools.cli")
"""``loadshare`` as this interpreter runs it (the children use the same Python and installation)."""
PLANT, AGENT, RUN = "plant", "agent", "run"
"""The subcommands of the child processes."""
CLOCKS = ("realtime", "lockstep", "default")
"""Clock choices of a child: ``--realtime``, ``--lockstep`` or no option (the command's default)."""


def _clock_argv(clock: str) -> list[str]:
    if clock not in CLOCKS:
        raise ValueError(f"clock {clock!r} is not one of {CLOCKS}")
    return [] if clock == "default" else [f"--{clock}"]


def _number(x: float) -> str:
    """A float option as Python spells it (exact: repr round-trips)."""
    return repr(float(x))


@dataclass(frozen=True)
class Overrides:
    """Scenario overrides on the command line, the same for the plant and every agent host."""

    n: int | None = None
    """``--n``: swarm size (None: the scenario's)."""
    duration_s: float | None = None
    """``--duration`` [s of sim time] (None: the scenario's)."""
    faults: tuple[str, ...] = ()
    """``--fault KEY=VALUE`` items, in order."""
    mavlink_key: Path | None = None
    """``--mavlink-key`` file (made absolute)."""

    def argv(self) -> list[str]:
        out: list[str] = []
        if self.n is not None:
            out += ["--n", str(int(self.n))]
        if self.duration_s is not None:
            out += ["--duration", _number(self.duration_s)]
        for item in self.faults:
            out += ["--fault", item]
        if self.mavlink_key is not None:
            out += ["--mavlink-key", str(Path(self.mavlink_key).resolve())]
        return out


@dataclass(frozen=True)
class PlantOptions:
    """``loadshare plant`` options (docs/plant.md)."""

    scenario: Path | str
    clock: str = "default"
    """One of :data:`CLOCKS`."""
    out: Path | None = None
    """``--out``: records directory."""
    events: Path | None = None
    """``--events``: JSON-lines events file."""
    overrides: Overrides = Overrides()
    speed: float | None = None
    """``--speed`` real-time factor."""
    dialect: str | None = None
    """``--dialect`` (None: the scenario's)."""
    cpus: Sequence[int] | None = None
    """``--cpus``: cores to pin the plant to."""
    extra: tuple[str, ...] = ()
    """Further options, as given (last)."""


def plant_command(o: PlantOptions) -> list[str]:
    """argv of ``loadshare plant`` with options ``o``."""
    argv = [*CLI, PLANT, str(o.scenario), *_clock_argv(o.clock)]
    if o.out is not None:
        argv += ["--out", str(o.out)]
    if o.events is not None:
        argv += ["--events", str(o.events)]
    argv += o.overrides.argv()
    if o.speed is not None:
        argv += ["--speed", _number(o.speed)]
    if o.dialect:
        argv += ["--dialect", o.dialect]
    if o.cpus is not None:
        argv += ["--cpus", format_cpus(o.cpus)]
    return argv + list(o.extra)


@dataclass(frozen=True)
class AgentHostOptions:
    """``loadshare agent`` options of one agent host process (docs/agents.md)."""

    ids: Sequence[int]
    """Agents hosted (``--id`` each)."""
    scenario: Path | str
    clock: str = "default"
    """One of :data:`CLOCKS`."""
    events: Path | None = None
    """``--events``: JSON-lines events file (its stem names the host for :func:`role_of`)."""
    overrides: Overrides = Overrides()
    realtime_wait: float | None = None
    """``--realtime-wait`` [control periods] (None: the agent's default)."""
    extra: tuple[str, ...] = ()
    """Further options (``loadshare run --agent-arg``), after the others: they override them."""
    cpus: Sequence[int] | None = None
    """``--cpus``: cores to pin the host to."""


def agent_command(o: AgentHostOptions) -> list[str]:
    """argv of ``loadshare agent`` with options ``o``."""
    argv = [*CLI, AGENT, *(x for i in o.ids for x in ("--id", str(int(i)))), "--scenario", str(o.scenario),
            *_clock_argv(o.clock)]
    if o.events is not None:
        argv += ["--events", str(o.events)]
    argv += o.overrides.argv()
    if o.realtime_wait is not None:
        argv.append(f"--realtime-wait={o.realtime_wait:g}")
    argv += list(o.extra)
    if o.cpus is not None:
        argv += ["--cpus", format_cpus(o.cpus)]
    return argv


@dataclass(frozen=True)
class RunOptions:
    """``loadshare run`` options a tool sets (docs/running.md); the rest as ``extra``."""

    scenario: Path | str
    out: Path
    clock: str = "default"
    """One of :data:`CLOCKS`."""
    overrides: Overrides = Overrides()
    quiet: bool = True
    """``--quiet``: no progress lines."""
    reference: bool = True
    """False: ``--no-reference`` (no in-process reference run, no comparison)."""
    plots: bool = True
    """False: ``--no-plots`` (no figures)."""
    agent_hosts: int | None = None
    """``--agent-hosts``: agent host processes (None: ``run`` plans them)."""
    startup_timeout_s: float | None = None
    """``--startup-timeout`` [s wall]."""
    agent_args: tuple[str, ...] = ()
    """``--agent-arg`` items, in order."""
    extra: tuple[str, ...] = ()
    """Further ``run`` options, last."""


def run_command(o: RunOptions) -> list[str]:
    """argv of ``loadshare run`` with options ``o``."""
    argv = [*CLI, RUN, str(o.scenario), *o.overrides.argv()]
    if o.quiet:
        argv.append("--quiet")
    if not o.reference:
        argv.append("--no-reference")
    if not o.plots:
        argv.append("--no-plots")
    argv += ["--out", str(o.out), *_clock_argv(o.clock)]
    if o.startup_timeout_s is not None:
        argv += ["--startup-timeout", f"{o.startup_timeout_s:g}"]
    if o.agent_hosts is not None:
        argv += ["--agent-hosts", str(int(o.agent_hosts))]
    argv += [f"--agent-arg={a}" for a in o.agent_args]
    return argv + list(o.extra)


def events_path(out: Path, name: str) -> Path:
    """The events file of child ``name`` (``plant``, ``agents0`` …) in run directory ``out``."""
    return Path(out) / f"{name}.events.jsonl"


def role_of(argv: Sequence[str]) -> str | None:
    """Which process of a run a command line built here is: ``plant``, an agent host's name (the
    stem of its ``--events`` file, :func:`events_path`: ``agents0`` …), ``agents?`` (an agent host
    without events) or None (anything else)."""
    argv = list(argv)
    at = argv.index(CLI[-1]) + 1 if CLI[-1] in argv else len(argv)
    sub = argv[at] if at < len(argv) else None
    if sub == PLANT:
        return PLANT
    if sub == AGENT:
        if "--events" in argv[:-1]:
            return Path(argv[argv.index("--events") + 1]).name.split(".")[0]
        return "agents?"
    return None


def descendants(root: int) -> list[int]:
    """Every live descendant of process ``root`` (Linux /proc), nearest generation first."""
    parents: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                parents[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue  # gone meanwhile
    out, frontier = [], {root}
    while frontier:
        nxt = {p for p, pp in parents.items() if pp in frontier}
        out += sorted(nxt)
        frontier = nxt
    return out


def command_line(pid: int) -> list[str] | None:
    """The arguments process ``pid`` runs (Linux /proc), None if it is gone."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return None
    return [a.decode(errors="replace") for a in argv if a]
