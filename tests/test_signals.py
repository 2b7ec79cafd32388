"""Nothing lost: SIGTERM mid-run, a signal during startup (before the start gate), and a plant killed
with SIGKILL; records flushed and readable, no process left behind."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from plant_helpers import SCENARIOS, isolated_scenario
from test_run import _leftover_processes

from loadshare.bridge.events import read_events
from loadshare.bridge.mav import mavutil
from loadshare.bridge.records import load_truth

pytestmark = pytest.mark.integration
CLI = [sys.executable, "-m", "loadshare.tools.cli"]
N = 3


def _start(tmp_path: Path, duration: float = 60.0) -> tuple[subprocess.Popen, Path]:
    sc = isolated_scenario(SCENARIOS / "paper-nominal.toml", tmp_path)
    out = tmp_path / "out"
    proc = subprocess.Popen(CLI + ["run", str(sc), "--out", str(out), "--quiet", "--n", str(N), "--duration", str(duration)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return proc, out


def _wait(cond, proc, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return
        if proc.poll() is not None:
            pytest.fail(f"run ended early: {proc.communicate()[1][-2000:]}")
        time.sleep(0.05)
    proc.kill()
    pytest.fail("condition not reached")


def _rows(out: Path) -> int:
    try:
        return len((out / "truth.csv").read_text().splitlines())
    except OSError:
        return 0


def _tlog_stamps(path: Path) -> list[int]:
    """time_boot_ms of every ATTITUDE_QUATERNION in a tlog (reads to the end; raises on a broken file)."""
    mlog = mavutil.mavlink_connection(str(path))
    out = []
    while (m := mlog.recv_match(type="ATTITUDE_QUATERNION")) is not None:
        out.append(int(m.time_boot_ms))
    return out


def test_sigterm_mid_run_flushes_everything(tmp_path):
    proc, out = _start(tmp_path)
    _wait(lambda: _rows(out) > 100, proc)
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["interrupted"] is True
    tr = load_truth(out / "truth.csv")
    assert 0.9 < tr.t[-1] < 60.0
    for i in range(N):
        stamps = _tlog_stamps(out / f"vehicle{i}.tlog")
        assert max(stamps) >= round(tr.t[-1] * 1000)  # the tlog holds every step the truth holds
    time.sleep(0.5)
    assert _leftover_processes(out) == []


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_during_startup_stops_cleanly(tmp_path, sig):
    proc, out = _start(tmp_path)
    # the plant and agents exist, the start gate is not open yet
    _wait(lambda: (out / "plant.log").exists() and (out / "agents0.log").exists(), proc)
    time.sleep(0.3)
    assert not any(e["event"] == "gate_open" for e in read_events(out / "plant.events.jsonl"))
    proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["interrupted"] is True and s["samples"] == 0
    assert (out / "plant.log").read_text().strip()
    time.sleep(0.5)
    assert _leftover_processes(out) == []


def test_plant_sigkill_leaves_every_record_readable(tmp_path):
    proc, out = _start(tmp_path)
    _wait(lambda: _rows(out) > 100, proc)  # header + 100 rows on disk (the plant flushes every 0.1 s)
    plant = [p for p in os.listdir("/proc") if p.isdigit() and _is_plant(int(p), out)]
    assert len(plant) == 1
    os.kill(int(plant[0]), signal.SIGKILL)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 1
    assert "run failed: plant exited with status -9" in stderr
    tr = load_truth(out / "truth.csv")  # every complete row readable
    assert len(tr.t) >= 100  # at least what was on disk before the kill
    for i in range(N):
        stamps = _tlog_stamps(out / f"vehicle{i}.tlog")  # read to the end without an error
        assert max(stamps) >= round(tr.t[-1] * 1000) - 10, (i, max(stamps), tr.t[-1])
    time.sleep(0.5)
    assert _leftover_processes(out) == []


def _is_plant(pid: int, out: Path) -> bool:
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return False
    return b"plant" in cmd and str(out).encode() in cmd


def test_a_stop_signal_after_the_command_returned_leaves_its_exit_status_alone(tmp_path):
    """A supervisor's SIGTERM (or a Ctrl-C) that reaches a process winding down after its command returned
    (records closed, last events written) asks for what is already happening: the status stays the command's.
    The signal is sent from an exit hook of the process itself, i.e. inside that window, deterministically."""
    sc = isolated_scenario(SCENARIOS / "paper-nominal.toml", tmp_path)
    hook = ("import atexit, os, signal, sys, time\n"
            "from loadshare.tools import cli\n"
            "def late(): os.kill(os.getpid(), signal.SIGTERM); os.kill(os.getpid(), signal.SIGINT); time.sleep(0.2)\n"
            "atexit.register(late)\n"
            "sys.argv = ['loadshare', *sys.argv[1:]]\n"
            "cli.console()\n")
    argv = [sys.executable, "-c", hook, "reference", str(sc), "--duration", "0.2", "--no-plots", "--out", str(tmp_path / "o")]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, (proc.returncode, proc.stderr[-2000:])
    assert (tmp_path / "o" / "truth.csv").exists()
    # and the status is still the command's own when that is an error
    bad = subprocess.run([*argv[:3], "reference", str(tmp_path / "missing.toml"), "--no-plots"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and bad.stderr.strip().startswith("loadshare: error:"), (bad.returncode, bad.stderr)
