"""A long lockstep run keeps every process's memory flat and loses nothing (``loadshare run``'s ``soak`` figures).

Three simulated minutes of paper-nominal with n = 8 (lockstep runs faster than real time): the
resident memory of the plant and of the agent host, sampled from /proc by ``loadshare run``,
may not grow by more than :data:`GROWTH_BOUND_KB` over the second half of the run (:func:`_late_growth_kb`). The plant that kept every
latency sample (8 bytes per vehicle-step, 800 a simulated second) grew by ≈ 520 kB in two simulated
minutes of this run once its heap's slack was used up (measured on the 2-core machine, loaded);
the histogram keeps it at 0 kB. Every step is a truth row, every answer setpoint reaches the plant, every
neighbour message its subscriber. (The stream setpoints are counted apart and not judged: one the PX4 agent
streams as the plant closes is never read, tools/soak.py ``_setpoints``; before they were apart, one of 18 022
was "lost" so in one of four fresh-clone suites at two workers per core. Checked: the plant dropping one answer
datagram of vehicle 3 before counting it fails this test.)
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from plant_helpers import SCENARIOS, isolated_scenario

pytestmark = pytest.mark.integration

N = 8
DURATION_S = 180.0
GROWTH_BOUND_KB = 512
"""Largest growth [kB] of a process's resident memory over the second half of the run (pages are 4 kB).

The leak this guards against (every latency sample kept in a list) grows 2 272 kB there; a one-off step of an
agent host under load was 324 kB (a full suite beside six other jobs, load ≈ 17) and 320 kB (the suite with two
workers per core), where an unloaded run grows 8 kB: 512 kB keeps a factor 4 to the leak and above the steps."""


def _late_growth_kb(samples: list[list[float]]) -> float:
    """Growth [kB] over the second half of the run after the gate (samples ``[[wall s since the gate, kB], …]``).

    A leak grows all the time, so it shows in the second half too: with the plant keeping every latency
    sample again in a Python list (re-introduced by hand for the check), the plant grew 3 912 kB after
    the warm-up and 2 272 kB of it in the second half. A one-off step under load should not count: in a
    full suite run beside six other jobs (load ≈ 17) an agent host grew 324 kB after the warm-up (when,
    the cut-off failure message did not show), where an unloaded run of the same code grew 8 kB.
    """
    after = [(t, kb) for t, kb in samples if t >= 0.0]
    mid = after[0][0] + 0.5 * (after[-1][0] - after[0][0])
    late = [kb for t, kb in after if t >= mid]
    return late[-1] - late[0]


def test_three_simulated_minutes_keep_memory_flat_and_lose_nothing(tmp_path):
    sc = isolated_scenario(SCENARIOS / "paper-nominal.toml", tmp_path, n=N)
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "loadshare.tools.cli", "run", str(sc), "--out", str(out), "--quiet",
                           "--no-reference", "--no-plots", "--n", str(N), "--duration", str(DURATION_S)],
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    soak = s["soak"]
    mem = soak["memory"]
    hosts = [name for name in mem if name.startswith("agents")]
    assert "plant" in mem and hosts and "run" in mem
    for name in ["plant", *hosts]:
        m = mem[name]
        assert m["fit_span_s"] >= 10.0, (name, m["fit_span_s"])  # enough samples after the warm-up to tell
        growth = _late_growth_kb(m["samples"])
        assert growth <= GROWTH_BOUND_KB, (name, growth, m["samples"])
    assert soak["truth"]["missing"] == 0 and soak["truth"]["rows"] == round(DURATION_S * 100) + 1
    assert len(soak["setpoints"]) == N
    for v, c in soak["setpoints"].items():
        assert c["sent"] >= DURATION_S * 100 and c["lost"] == 0, (v, c)  # every step answered, every answer in
    assert len(soak["neighbours"]) == N
    for i, c in soak["neighbours"].items():
        assert c["received"] >= DURATION_S * 100 and c["unexplained"] == 0, (i, c)
    report = (out / "report.md").read_text()
    assert "## Soak: memory and losses" in report and "see the deadline section" in report
