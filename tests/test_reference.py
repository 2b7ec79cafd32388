"""The in-process reference run of Sec. IV: behaviours, metrics and outputs."""

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from loadshare.bridge.records import TruthRecorder, load_truth
from loadshare.bridge.scenario import load_scenario
from loadshare.tools.metrics import FIDELITY_KEYS, METRIC_KEYS, deviation, fidelity, settle_time, summarize
from loadshare.tools.reference import run_reference
from loadshare.tools.report import write_report


@pytest.fixture(scope="module")
def nominal_run(scenario_dir):
    sc = load_scenario(scenario_dir / "paper-nominal.toml")
    return sc, run_reference(sc)


def test_nominal_converges_and_finds_true_com(nominal_run):
    sc, tr = nominal_run
    m = summarize(tr, sc)
    assert m["converged"] is True
    assert m["centroid_to_com_final_m"] < 1e-3
    assert m["attitude_settle_s"] is not None and m["attitude_settle_s"] < sc.duration_s
    assert m["formation_error_final_m"] < 1e-3
    # the initial offset r̃_com = (−1.5, 0.5) gives torque (0.5, 1.5)·nF: ω_y is the big one
    assert m["max_abs_omega_y"] > 2 * np.abs(tr.omega[:, 0]).max()
    assert m["max_abs_omega_z"] == 0.0  # no torque about z (Sec. III-A)


def test_failure_scenario_does_not_converge(scenario_dir):
    sc = load_scenario(scenario_dir / "paper-failure.toml")
    tr = run_reference(sc)
    m = summarize(tr, sc)
    assert m["converged"] is False and m["attitude_settle_s"] is None
    theta = 2 * np.arccos(np.clip(np.abs(tr.q[:, 0]), 0, 1))
    # it oscillates and keeps oscillating: ω_y changes sign again and again and the
    # attitude error is still large in the last quarter of the run
    assert np.sum(np.diff(np.sign(tr.omega[:, 1])) != 0) >= 6
    assert theta[3 * len(theta) // 4 :].max() > 0.3


def test_seeded_runs_are_identical(scenario_dir):
    sc = dataclasses.replace(load_scenario(scenario_dir / "paper-nominal.toml"), duration_s=2.0)
    a, b = run_reference(sc), run_reference(sc)
    np.testing.assert_array_equal(a.rows(), b.rows())
    c = run_reference(dataclasses.replace(sc, seed=2))
    assert np.abs(c.r - a.r).max() > 1e-3


def test_settle_time_semantics():
    t = np.arange(5.0)
    assert settle_time(t, np.array([False, True, False, True, True])) == 3.0
    assert settle_time(t, np.array([True] * 5)) == 0.0
    assert settle_time(t, np.array([True, True, True, True, False])) is None


def test_deviation_is_zero_against_itself_and_sees_a_shift(nominal_run):
    _, tr = nominal_run
    d = deviation(tr, tr)
    assert d["max_abs_dq"] == 0.0 and d["max_abs_dr_m"] == 0.0
    shifted = dataclasses.replace(tr, r=tr.r + 1e-3)
    assert deviation(shifted, tr)["max_abs_dr_m"] == pytest.approx(1e-3)
    flipped = dataclasses.replace(tr, q=-tr.q)
    assert deviation(flipped, tr)["max_abs_dq"] == 0.0  # q and −q are one attitude


def test_reference_cli_writes_the_contract(tmp_path, scenario_dir):
    out = tmp_path / "ref"
    proc = subprocess.run(
        [sys.executable, "-m", "loadshare.tools.cli", "reference", str(scenario_dir / "paper-nominal.toml"), "--out", str(out), "--duration", "6"],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    for k in METRIC_KEYS + ("scenario", "n", "duration_s", "parameters"):
        assert k in summary, k
    assert summary["n"] == 8 and summary["duration_s"] == pytest.approx(6.0)
    assert summary["parameters"]["kp"] == 10.0
    tr = load_truth(out / "truth.csv")
    assert len(tr.t) == 601 and tr.n == 8
    for name in ("states.png", "trajectories.png", "report.md", "scenario.toml"):
        assert (out / name).stat().st_size > 0
    assert (out / "states.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # summary/plot re-render from the directory
    s = subprocess.run([sys.executable, "-m", "loadshare.tools.cli", "summary", str(out)], capture_output=True, text=True)
    assert s.returncode == 0 and "attitude_settle_s" in s.stdout
    p = subprocess.run([sys.executable, "-m", "loadshare.tools.cli", "plot", str(out)], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr


def test_truth_file_round_trip_and_torn_row(tmp_path, nominal_run):
    sc, tr = nominal_run
    path = tmp_path / "truth.csv"
    with TruthRecorder(path, sc.n) as rec:
        for k in range(10):
            rec.write(tr.t[k], tr.q[k], tr.omega[k], tr.r[k], tr.v[k])
    with open(path, "a") as f:
        f.write("0.5,1.0,0.2")  # a torn last line, as a kill leaves it
    back = load_truth(path)
    np.testing.assert_array_equal(back.rows(), tr.rows()[:10])


def test_truth_rows_reach_the_file_only_when_flushed_and_a_row_without_newline_is_torn(tmp_path, nominal_run):
    """The plant writes truth rows out on its own flushes (after its tlogs), never by itself."""
    sc, tr = nominal_run
    path = tmp_path / "truth.csv"
    rec = TruthRecorder(path, sc.n, flush_every=None)
    try:
        for k in range(5):
            rec.write(tr.t[k], tr.q[k], tr.omega[k], tr.r[k], tr.v[k])
        assert len(load_truth(path).t) == 0, "rows must wait for flush()"
        rec.flush()
        np.testing.assert_array_equal(load_truth(path).rows(), tr.rows()[:5])
    finally:
        rec.close()
    # a last row cut inside its last number has every comma, but no newline
    text = path.read_text()
    path.write_text(text + text.splitlines()[-1][:-3])
    np.testing.assert_array_equal(load_truth(path).rows(), tr.rows()[:5])


def test_fidelity_bounds_a_run_against_the_reference_and_the_report_flags_it(tmp_path, nominal_run):
    sc, ref = nominal_run
    ref_m = summarize(ref, sc)
    same = fidelity(ref_m, ref_m, ref, ref, sc)
    assert same["within_bounds"] and not same["problems"] and set(FIDELITY_KEYS) <= set(same["checks"])
    # a steady attitude offset at the end (a small constant rotation about y over the last 5 s)
    q = ref.q.copy()
    tail = ref.t >= ref.t[-1] - 5.0
    q[tail] = np.array([np.cos(5e-5 / 2), 0.0, np.sin(5e-5 / 2), 0.0])
    offset = dataclasses.replace(ref, q=q)
    f = fidelity(summarize(offset, sc), ref_m, offset, ref, sc)
    assert not f["within_bounds"] and not f["checks"]["final_attitude_error_rad"]["ok"]
    assert f["checks"]["final_attitude_error_rad"]["run"] == pytest.approx(5e-5, rel=1e-3)
    # a settle time 20 % late, and a trajectory off by more than 0.02 in q
    late = dict(ref_m, attitude_settle_s=ref_m["attitude_settle_s"] * 1.2)
    f = fidelity(late, ref_m, ref, ref, sc)
    assert f["problems"] == [f"attitude_settle_s = {late['attitude_settle_s']:.4g} is not within 10% of the "
                             f"reference's {ref_m['attitude_settle_s']:.4g}"]
    tilted = dataclasses.replace(ref, q=ref.q + np.array([0.0, 0.03, 0.0, 0.0]))
    assert not fidelity(ref_m, ref_m, tilted, ref, sc)["checks"]["max_abs_dq"]["ok"]
    summary = {"scenario": sc.name, "mode": "realtime", "realtime_fidelity": f}
    text = write_report(tmp_path, summary, ref_m).read_text()
    assert "**Warning: this real-time run deviates from the in-process reference" in text and "attitude_settle_s" in text
    summary["realtime_fidelity"] = same
    assert "matches the in-process reference within real time's bounds" in write_report(tmp_path, summary, ref_m).read_text()
