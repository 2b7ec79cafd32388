"""``loadshare`` command line.

Each subcommand lives in the module that owns it; that module provides
``add_arguments(parser)`` and ``run(args) -> int``. Errors that a user can fix
(:class:`UserError`, :class:`~loadshare.bridge.scenario.ScenarioError`) end the
program with one line on stderr and exit status 2.

Autopilots beyond the built-in ones come in as modules named in ``$LOADSHARE_AUTOPILOTS``
(comma-separated, importable from ``sys.path``), imported before any command runs: each
registers its record in ``bridge/autopilots.py`` and, in whichever process needs them, its
plant dialect and agent lifecycle (docs/architecture.md, "a third autopilot"). Child processes
(``run`` starting plant and agents) inherit the variable, so every program sees the same set.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys

from loadshare.bridge.errors import UserError
from loadshare.bridge.scenario import ScenarioError

__all__ = ["main", "COMMANDS", "AUTOPILOTS_ENV", "load_autopilot_modules"]

AUTOPILOTS_ENV = "LOADSHARE_AUTOPILOTS"
"""Environment variable naming the modules of further autopilots (comma-separated)."""


#: subcommand -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "reference": ("loadshare.tools.reference_cli", "run a scenario in-process (no sockets) and report it"),
    "plant": ("loadshare.plant.server", "serve every AM of a scenario as a MAVLink vehicle on UDP"),
    "agent": ("loadshare.agents.runner", "run one AM's decentralized controller over MAVLink and Zenoh"),
    "run": ("loadshare.tools.run", "bring up plant, agents and Zenoh; record and report a scenario"),
    "plot": ("loadshare.tools.report", "re-render the plots of a finished run"),
    "summary": ("loadshare.tools.report", "print the metrics table of a finished run"),
    "bench": ("loadshare.tools.bench", "measure loop speed and scaling"),
    "response": ("loadshare.tools.response", "fly one vehicle through a velocity-setpoint programme and plot it"),
}


def _load(name: str):
    module = importlib.import_module(COMMANDS[name][0])
    return module


def load_autopilot_modules(environ=os.environ) -> list[str]:
    """Import every module named in ``environ[AUTOPILOTS_ENV]`` (they register their autopilots); their names.

    Raises
    ------
    UserError
        A module that cannot be imported or whose registration is refused (one line naming it).
    """
    modules = [m.strip() for m in environ.get(AUTOPILOTS_ENV, "").split(",") if m.strip()]
    for m in modules:
        try:
            importlib.import_module(m)
        except (ImportError, ValueError) as exc:
            raise UserError(f"{AUTOPILOTS_ENV}: autopilot module {m!r}: {exc}") from None
    return modules


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``loadshare`` console script."""
    argv = sys.argv[1:] if argv is None else argv
    try:
        load_autopilot_modules()
    except UserError as exc:
        print(f"loadshare: error: {exc}", file=sys.stderr)
        return 2
    parser = argparse.ArgumentParser(prog="loadshare", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    # Only the chosen command's module is imported (fast start, independent parts).
    chosen = next((a for a in argv if not a.startswith("-")), None)
    for name, (_, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        if name == chosen:
            try:
                mod = _load(name)
            except ModuleNotFoundError as exc:
                print(f"loadshare: error: command '{name}' is not available ({exc.name})", file=sys.stderr)
                return 2
            if hasattr(mod, f"add_{name}_arguments"):  # a module serving several commands
                adder, runner = getattr(mod, f"add_{name}_arguments"), getattr(mod, f"run_{name}")
            else:
                adder, runner = mod.add_arguments, mod.run
            adder(p)
            p.set_defaults(_run=runner)
    args = parser.parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except (UserError, ScenarioError) as exc:
        print(f"loadshare: error: {str(exc).removeprefix('loadshare: error: ')}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("loadshare: interrupted", file=sys.stderr)
        return 130


def console() -> None:
    """The ``loadshare`` console script and ``python -m loadshare.tools.cli``: :func:`main`, then exit with its status.

    Once the command has returned, its records are closed and its last events written; what is left is the
    interpreter winding down (an agent host's exit_group came 0.21 s after its exit event, measured with strace).
    A SIGINT or SIGTERM in that window asks for what is already happening, so it no longer turns a clean
    exit into a death by signal (a supervisor stopping an agent that had just ended saw status −15)."""
    code = main()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_IGN)
    sys.exit(code)


if __name__ == "__main__":
    console()
