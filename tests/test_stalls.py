"""The machine-stall probe beside a run (tools/stalls.py): a real process, its file, its windows."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import numpy as np

from loadshare.tools.stalls import FLUSH_ROWS, TIMER_PERIOD_S, read_wakeups, window_summary


def _start(path):
    return subprocess.Popen([sys.executable, "-m", "loadshare.tools.stalls", str(path)])


def _wait_rows(path, rows: int, timeout_s: float = 30.0) -> np.ndarray:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = read_wakeups(path)
        if got is not None and len(got) >= rows:
            return got
        time.sleep(0.05)
    raise AssertionError(f"expected >= {rows} wake-ups in {path} within {timeout_s} s, got "
                         f"{0 if got is None else len(got)}")


def test_the_probe_streams_its_wakeups_so_a_killed_probe_keeps_them(tmp_path):
    path = tmp_path / "probe.f64"
    proc = _start(path)
    try:
        rows = _wait_rows(path, 2 * FLUSH_ROWS)  # on disk while it runs: nothing kept in memory
    finally:
        proc.kill()
        proc.wait()
    after = read_wakeups(path)
    assert len(after) >= len(rows) and len(after) % FLUSH_ROWS == 0  # SIGKILL loses only the unflushed rows
    t = after[:, 0]
    assert np.all(np.diff(t) > 0) and np.all(after[:, 1] >= 0.0)
    assert np.median(np.diff(t)) >= 0.9 * TIMER_PERIOD_S


def test_sigterm_writes_the_rest_and_windows_summarize_by_monotonic_time(tmp_path):
    path = tmp_path / "probe.f64"
    proc = _start(path)
    _wait_rows(path, FLUSH_ROWS)
    time.sleep(0.5 * FLUSH_ROWS * TIMER_PERIOD_S)  # half a flush period: rows the file does not hold yet
    t_term = time.monotonic()  # CLOCK_MONOTONIC is the machine's: the probe's times are comparable
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(10) == 0
    rows = read_wakeups(path)
    # the tail after the last flush is written at the end: the last wake-up is the one before SIGTERM,
    # not the last flush (up to FLUSH_ROWS periods earlier)
    assert rows[-1, 0] >= t_term - 0.2 * FLUSH_ROWS * TIMER_PERIOD_S, (rows[-1, 0], t_term)
    t = rows[:, 0]
    mid = float(t[len(t) // 2])
    first, second = window_summary(path, None, mid), window_summary(path, mid, None)
    assert first["count"] + second["count"] == len(rows) and first["count"] == len(t) // 2
    assert window_summary(tmp_path / "missing.f64", None, None) is None


def test_a_torn_last_row_is_dropped(tmp_path):
    path = tmp_path / "probe.f64"
    np.array([1.0, 0.5, 2.0, 0.25, 3.0], dtype=np.float64).tofile(path)
    assert read_wakeups(path).tolist() == [[1.0, 0.5], [2.0, 0.25]]
