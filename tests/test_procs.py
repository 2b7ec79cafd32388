"""The one builder of the children's command lines (tools/procs.py): every argv it builds is one the
real ``loadshare plant`` / ``agent`` / ``run`` parsers read back to the options given, and the bench's
role of a process is read from the same command lines."""

from __future__ import annotations

import argparse
import importlib
from pathlib import Path

import pytest

from loadshare.tools.cli import COMMANDS
from loadshare.tools.procs import (
    CLI,
    AgentHostOptions,
    Overrides,
    PlantOptions,
    RunOptions,
    agent_command,
    events_path,
    plant_command,
    role_of,
    run_command,
)


def _parse(argv: list[str]) -> argparse.Namespace:
    """``argv`` as the subcommand's own parser reads it (the CLI prefix checked and dropped)."""
    assert tuple(argv[:len(CLI)]) == CLI
    name, rest = argv[len(CLI)], argv[len(CLI) + 1:]
    p = argparse.ArgumentParser()
    importlib.import_module(COMMANDS[name][0]).add_arguments(p)
    return p.parse_args(rest)


OV = Overrides(n=5, duration_s=2.5, faults=("link_loss_pct=10", "zenoh_loss_pct=5"), mavlink_key=Path("k.hex"))


def test_plant_command_reads_back(tmp_path):
    ev = events_path(tmp_path, "plant")
    a = _parse(plant_command(PlantOptions("s.toml", "lockstep", tmp_path, ev, OV, speed=0.5, dialect="ardupilot",
                                          cpus=(0, 2), extra=("--linger", "1"))))
    assert (a.scenario, a.lockstep, a.out, a.events, a.speed, a.dialect, a.cpus, a.linger) == \
        ("s.toml", True, tmp_path, ev, 0.5, "ardupilot", "0,2", 1.0)
    assert (a.n, a.duration, a.fault, a.mavlink_key) == (5, 2.5, list(OV.faults), str(Path("k.hex").resolve()))
    b = _parse(plant_command(PlantOptions("s.toml", "realtime")))
    assert not b.lockstep and b.out is None and b.events is None and b.n is None and b.dialect is None


def test_agent_command_reads_back_and_extra_arguments_win(tmp_path):
    ev = events_path(tmp_path, "agents3")
    argv = agent_command(AgentHostOptions((0, 4), "s.toml", "realtime", ev, OV, realtime_wait=0.8,
                                          extra=("--realtime-wait=0.5",), cpus=(1,)))
    a = _parse(argv)
    assert (a.id, a.scenario, a.lockstep, a.events, a.cpus, a.n) == ([0, 4], "s.toml", False, ev, "1", 5)
    assert a.realtime_wait == 0.5  # ``loadshare run --agent-arg`` overrides what run sets
    assert role_of(argv) == "agents3"
    assert role_of(agent_command(AgentHostOptions((0,), "s.toml"))) == "agents?"


def test_run_command_reads_back(tmp_path):
    a = _parse(run_command(RunOptions("s.toml", tmp_path, "lockstep", Overrides(n=8, duration_s=3.0), reference=False,
                                      agent_hosts=8, startup_timeout_s=400, agent_args=("--stats-dir=x",),
                                      extra=("--pin-cpus",))))
    assert (a.scenario, Path(a.out), a.lockstep, a.n, a.duration, a.quiet, a.no_reference) == \
        ("s.toml", tmp_path, True, 8, 3.0, True, True)
    assert (a.agent_hosts, a.startup_timeout, a.agent_arg, a.pin_cpus) == (8, 400.0, ["--stats-dir=x"], True)
    assert _parse(run_command(RunOptions("s.toml", tmp_path, plots=False))).no_plots is True
    assert _parse(run_command(RunOptions("s.toml", tmp_path))).no_plots is False


def test_roles_and_bad_clock(tmp_path):
    assert role_of(plant_command(PlantOptions("s.toml", events=events_path(tmp_path, "plant")))) == "plant"
    assert role_of(run_command(RunOptions("s.toml", tmp_path))) is None
    assert role_of(["python", "other.py", "plant"]) is None
    with pytest.raises(ValueError, match="clock 'fast'"):
        plant_command(PlantOptions("s.toml", "fast"))
