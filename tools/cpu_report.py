"""``pytest --cpu-report=FILE``: the CPU each test costs, its own and its processes', and how many processes it starts.

Per test (setup, call and teardown together, so a module fixture's run is charged to the test that builds it),
one JSON line is appended to FILE (under a file lock: every xdist worker writes to the same file):

``cpu_s``
    CPU (user + sys) of the worker process (every thread: in-process runs, probes, Zenoh) plus that of its
    children that were waited for (``resource.getrusage(RUSAGE_CHILDREN)`` delta: ``loadshare run`` waits for
    its plant and agents, so grandchildren count too).
``self_s``, ``children_s``
    The two parts.
``wall_s``
    Wall time of the test.
``starts``
    Processes of the worker's tree first seen during the test, by their command (``loadshare run``,
    ``loadshare plant``, ``loadshare agent`` …): the tree is walked down from the worker every :data:`SAMPLE_S`
    (``/proc/PID/task/TID/children``, about 0.1-0.3 ms a walk), so a process that lived shorter than that may be
    missed.

At the end the controlling process prints the top :data:`TOP` tests by CPU and the totals. Write the option with
``=``: pytest reads a separate ``FILE`` word as a path to collect from before the plugin's options are known (it
then takes the common ancestor of that path and the tests as its root, and misses pyproject.toml's settings).
"""

from __future__ import annotations

import fcntl
import json
import os
import resource
import threading
import time
import uuid
from collections import Counter
from pathlib import Path

import pytest

from loadshare.tools.procs import command_line

SAMPLE_S = 0.1
"""Period of the /proc sampler [s, wall]."""
TOP = 30
"""Tests listed in the terminal summary."""
SESSION_ENV = "LOADSHARE_CPU_REPORT_SESSION"
"""Environment variable carrying the session's id from the controlling process to its xdist workers."""


def _cpu(who: int) -> float:
    r = resource.getrusage(who)
    return r.ru_utime + r.ru_stime


def _command(pid: int) -> str | None:
    """A short name of a process: ``loadshare <sub-command>``, ``python -m <module>``, ``python <script>`` or the
    executable's name."""
    words = command_line(pid)
    if not words:
        return None
    if Path(words[0]).name == "loadshare":
        return "loadshare " + words[1] if len(words) > 1 else "loadshare"
    if "-m" in words[:-1]:
        module = words[words.index("-m") + 1]
        rest = words[words.index("-m") + 2:]
        if module == "loadshare.tools.cli" and rest:
            return "loadshare " + rest[0]
        return "python -m " + module
    if Path(words[0]).name.startswith("python") and len(words) > 1:
        return "python " + Path(words[1]).name
    return Path(words[0]).name


class _Sampler:
    """A thread that notes every descendant of this process it sees, with the command it runs."""

    def __init__(self) -> None:
        self.root = os.getpid()
        self.known: set[tuple[int, str]] = set()  # (pid, start time) of every process seen
        self.new: list[str] = []  # commands of those first seen since the last take()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="cpu-report-sampler", daemon=True)
        self._thread.start()

    def _scan(self) -> None:
        """Walk the tree down from this process (``/proc/PID/task/TID/children`` of every thread), noting new pids."""
        frontier = [self.root]
        while frontier:
            pid = frontier.pop()
            try:
                tids = os.listdir(f"/proc/{pid}/task")
            except OSError:
                continue
            for tid in tids:
                try:
                    kids = Path(f"/proc/{pid}/task/{tid}/children").read_text().split()
                except OSError:
                    continue
                for kid in kids:
                    frontier.append(int(kid))
                    try:
                        stat = Path(f"/proc/{kid}/stat").read_text()
                    except OSError:
                        continue
                    key = (int(kid), stat[stat.rfind(")") + 2:].split()[19])  # pid, start time (pids are reused)
                    if key not in self.known:
                        self.known.add(key)
                        self.new.append(_command(int(kid)) or "?")

    def _loop(self) -> None:
        while not self._stop.wait(SAMPLE_S):
            with self._lock:
                self._scan()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(1.0)

    def take(self) -> Counter:
        """The processes seen since the last call, counted by command."""
        with self._lock:
            self._scan()
            got, self.new = Counter(self.new), []
        return got


class CpuReport:
    """The pytest plugin object (registered by loadshare.tools.pytest_plugin when ``--cpu-report FILE`` is given).

    FILE is appended to, never emptied: every line carries its session (:data:`SESSION_ENV`, drawn by the controlling
    process, or a run without xdist, and inherited by its workers), and the summary reads its own session's lines.
    A pytest run inside a test (the plugin's own tests) that inherits the option (``PYTEST_ADDOPTS``) draws its own
    session and leaves the outer one's lines alone.
    """

    def __init__(self, path: Path, config):
        self.path = path
        self.controller = not hasattr(config, "workerinput")
        if self.controller:
            os.environ[SESSION_ENV] = uuid.uuid4().hex  # before xdist starts the workers, which inherit it
        self.session = os.environ.get(SESSION_ENV, "")
        self.sampler: _Sampler | None = None
        self.worker = os.environ.get("PYTEST_XDIST_WORKER", "main") if not self.controller else "main"

    def _append(self, record: dict) -> None:
        with open(self.path, "a") as f:
            fcntl.flock(f, fcntl.LOCK_EX)
            f.write(json.dumps(record) + "\n")

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(self, item, nextitem):
        if self.sampler is None:
            self.sampler = _Sampler()
            self.sampler.take()  # the processes alive before the first test are not its starts
        wall, own, kids = time.monotonic(), _cpu(resource.RUSAGE_SELF), _cpu(resource.RUSAGE_CHILDREN)
        yield
        own_s = _cpu(resource.RUSAGE_SELF) - own
        kids_s = _cpu(resource.RUSAGE_CHILDREN) - kids
        self._append({"session": self.session, "nodeid": item.nodeid, "worker": self.worker, "cpu_s": round(own_s + kids_s, 3),
                      "self_s": round(own_s, 3), "children_s": round(kids_s, 3),
                      "wall_s": round(time.monotonic() - wall, 3), "starts": dict(self.sampler.take())})

    def pytest_unconfigure(self, config):
        if self.sampler is not None:
            self.sampler.stop()

    def pytest_terminal_summary(self, terminalreporter):
        if self.controller:
            for line in summary(self.path, session=self.session):
                terminalreporter.write_line(line)


def summary(path: Path, top: int = TOP, session: str | None = None) -> list[str]:
    """The lines of the terminal summary: the top ``top`` tests by CPU, the totals (of ``session`` only, if given)."""
    try:
        rows = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
        rows = [r for r in rows if session is None or r.get("session") == session]
    except OSError as e:
        return [f"cpu report: cannot read {path}: {e}"]
    if not rows:
        return [f"cpu report: no test recorded in {path}"]
    rows.sort(key=lambda r: -r["cpu_s"])
    total = sum(r["cpu_s"] for r in rows)
    starts = Counter()
    for r in rows:
        starts.update(r["starts"])
    lines = [f"cpu report ({path}): {len(rows)} tests, {total:.1f} s of CPU "
             f"(workers {sum(r['self_s'] for r in rows):.1f} s, their processes "
             f"{sum(r['children_s'] for r in rows):.1f} s); processes started: "
             + ", ".join(f"{k} {v}" for k, v in starts.most_common()),
             f"{'cpu s':>8} {'self':>7} {'procs':>7} {'wall s':>7}  starts  test"]
    for r in rows[:top]:
        n = sum(r["starts"].values())
        lines.append(f"{r['cpu_s']:8.1f} {r['self_s']:7.1f} {r['children_s']:7.1f} {r['wall_s']:7.1f}  {n:6d}  "
                     f"{r['nodeid']}")
    return lines
