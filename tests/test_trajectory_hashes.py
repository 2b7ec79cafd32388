"""Behaviour unchanged: every scenario's trajectory is byte-identical to the recorded one.

``tests/data/trajectory_hashes.json`` holds the sha256 of ``truth.csv`` of

* a 3 s lockstep ``loadshare run SCENARIO --lockstep --duration 3 --no-reference --dialect D`` of every
  scenario in ``scenarios/`` with its own dialect, and also with the other one where the dialect shapes
  the trajectory (``plant.vehicle_response = 'autopilot'``: the dialect's motion model flies the setpoints) and
  the scenario sets no motion parameter only its own dialect has (``[plant.autopilot_params]``);
* the in-process reference of every scenario over 3 s (``run_reference``, what ``loadshare reference
  SCENARIO --duration 3`` writes).

The values were recorded on main at c937c47 (their first 16 hex digits are the lines of the team's
baseline, ``/work/baseline/main.txt``, checked); a refactor must reproduce every one. A run that
main itself does not reproduce is left out (:data:`NOT_REPRODUCIBLE`; free-formation/ardupilot was, until its
ground start was made repeatable, and is recorded since). The runs use a private block
of ports (``isolated_scenario``), which does not enter the trajectory. The ground-start scenario's entries are
checked on the first run of the ground-start repeatability test's pair (the same command; tests/conftest.py
``ground_start_runs``), so the suite flies it once.

After an *intended* change of a trajectory, regenerate the file and say why in the commit::

    LOADSHARE_WRITE_HASHES=1 .venv/bin/python -m pytest -q tests/test_trajectory_hashes.py

(each test then writes its own value instead of comparing; run the whole file, serially).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import pytest
from plant_helpers import GROUND_START_STEM, HASH_DURATION_S, SCENARIOS, isolated_scenario, lockstep_run

from loadshare.bridge.autopilots import names as autopilot_names
from loadshare.bridge.scenario import apply_overrides, load_scenario
from loadshare.plant.motion import param_names
from loadshare.tools.reference import run_reference

HASHES = Path(__file__).parent / "data" / "trajectory_hashes.json"
DURATION_S = HASH_DURATION_S
WRITE = os.environ.get("LOADSHARE_WRITE_HASHES") == "1"

#: Runs whose 3 s trajectory is not reproducible on main itself, with why (not recorded). None left: the
#: free-formation ground starts (ArduCopter's takeoff, PX4's climb) are stepped in simulated time and end in
#: a state that does not depend on the wall clock (docs/plant.md, "what the gate guarantees").
NOT_REPRODUCIBLE: dict[tuple[str, str], str] = {}


def _scenario_files() -> list[Path]:
    return sorted(SCENARIOS.glob("*.toml"))


def _runs() -> list[tuple[str, str]]:
    """(scenario stem, dialect) of every recorded lockstep run: its own dialect, and the other one where the dialect
    shapes the motion, unless the scenario sets motion parameters only its own dialect has ([plant.autopilot_params])."""
    out = []
    for path in _scenario_files():
        sc = load_scenario(path)
        own, shaped = sc.network.dialect, sc.plant.vehicle_response == "autopilot"
        params = {name for name, _ in sc.plant.autopilot_params}
        out += [(path.stem, d) for d in autopilot_names()
                if (d == own or (shaped and params <= set(param_names(d)))) and (path.stem, d) not in NOT_REPRODUCIBLE]
    return out


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _check(kind: str, key: str, got: str) -> None:
    """Compare with the recorded value (or record it with LOADSHARE_WRITE_HASHES=1)."""
    table = json.loads(HASHES.read_text()) if HASHES.exists() else {}
    if WRITE:
        table.setdefault(kind, {})[key] = got
        HASHES.write_text(json.dumps(table, indent=2, sort_keys=True) + "\n")
        return
    want = table.get(kind, {}).get(key)
    assert want is not None, f"no recorded {kind} hash for {key!r} in {HASHES.name} (regenerate: see the module docstring)"
    assert got == want, f"{kind} {key}: truth.csv changed: expected sha256 {want[:16]}…, got {got[:16]}…"


def test_every_scenario_is_recorded():
    """The table covers exactly the scenarios and runs there are (a new scenario needs its hashes)."""
    table = json.loads(HASHES.read_text())
    assert sorted(table["run"]) == sorted(f"{s} {d}" for s, d in _runs())
    assert sorted(table["reference"]) == sorted(p.stem for p in _scenario_files())


@pytest.mark.parametrize("stem", [p.stem for p in _scenario_files()])
def test_reference_trajectory_is_byte_identical(stem, tmp_path):
    sc = apply_overrides(load_scenario(SCENARIOS / f"{stem}.toml"), duration_s=DURATION_S)
    run_reference(sc, truth_path=tmp_path / "truth.csv")
    _check("reference", stem, _sha256(tmp_path / "truth.csv"))


def _own_runs() -> list[tuple[str, str]]:
    """The runs this module flies itself: all but the ground-start scenario's, whose runs the repeatability test
    flies anyway (tests/conftest.py ``ground_start_runs``)."""
    return [(s, d) for s, d in _runs() if s != GROUND_START_STEM]


@pytest.mark.integration
@pytest.mark.parametrize(("stem", "dialect"), _own_runs(), ids=[f"{s}-{d}" for s, d in _own_runs()])
def test_lockstep_trajectory_is_byte_identical(stem, dialect, tmp_path):
    sc = isolated_scenario(SCENARIOS / f"{stem}.toml", tmp_path)
    out = tmp_path / "out"
    proc = lockstep_run(sc, dialect, out, DURATION_S)
    assert proc.returncode == 0, proc.stderr[-3000:]
    _check("run", f"{stem} {dialect}", _sha256(out / "truth.csv"))


@pytest.mark.integration
@pytest.mark.parametrize("ground_start_runs", [d for s, d in _runs() if s == GROUND_START_STEM], indirect=True)
def test_lockstep_trajectory_from_the_ground_is_byte_identical(ground_start_runs):
    """The same for the ground-start scenario, on the first run of the repeatability test's pair (the same command)."""
    proc, out = ground_start_runs.runs[0], ground_start_runs.outs[0]
    assert proc.returncode == 0, proc.stderr[-3000:]
    _check("run", f"{GROUND_START_STEM} {ground_start_runs.dialect}", _sha256(out / "truth.csv"))
