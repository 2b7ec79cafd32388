"""Unit tests of the benchmark's own pure functions (no benchmark is run here)."""

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from loadshare.agents.control import design_loop_gain
from loadshare.bridge.formation import Formation
from loadshare.bridge.frames import quat_rotmat
from loadshare.bridge.scenario import load_scenario
from loadshare.plant.stats import LogHistogram, LoopStats, percentiles
from loadshare.tools.bench import (
    FULL,
    QUICK,
    VERDICTS,
    _lockstep_row,
    bracketed_floor,
    largest_holding,
    lateness_summary,
    layout_label,
    machine_busy_ticks,
    markdown_table,
    neighbour_latencies_ms,
    parse_proc_stat,
    parse_proc_status,
    plan_rows,
    reference_floor,
    row_scenario_text,
    scenario_text_with_rate,
    timer_lateness_ms,
    verdicts,
)
from loadshare.tools.reference import run_reference

ROOT = Path(__file__).resolve().parents[1]


def test_percentiles_of_known_values_and_empty():
    p = percentiles(range(1, 101))
    assert p["p50"] == pytest.approx(50.5)
    assert p["p99"] == pytest.approx(99.01)
    assert p["max"] == 100 and p["count"] == 100
    assert percentiles([]) == {"p50": None, "p99": None, "max": None, "count": 0}


def test_log_histogram_percentiles_within_one_bin_of_numpy_and_fixed_size():
    rng = np.random.default_rng(3)
    x = np.concatenate([rng.lognormal(np.log(2e-3), 0.4, 50_000), rng.uniform(5e-3, 3e-2, 500), [0.0, 250.0]])
    h = LogHistogram()
    size = len(h.counts)
    for v in x:
        h.add(float(v))
    assert len(h.counts) == size  # fixed memory: the same counters after 50 502 values
    for q in (50, 90, 99, 99.9):
        assert h.percentile(q) == pytest.approx(np.percentile(x, q), rel=0.025), q
    s = h.summary((50.0, 99.0), scale=1e3)
    assert s["count"] == x.size and s["max"] == pytest.approx(250e3) and s["mean"] == pytest.approx(x.mean() * 1e3)
    assert h.percentile(0) == 0.0 and h.percentile(100) == 250.0  # under/overflow bins stay within [min, max]
    assert LogHistogram().summary() == {"p50": None, "p99": None, "max": None, "mean": None, "count": 0}


def test_proc_stat_with_spaces_and_parentheses_in_the_name():
    fields = ["S"] + [str(k) for k in range(4, 14)] + ["1234", "56"] + ["0"] * 30
    text = "4242 (python (my bench)) " + " ".join(fields)
    assert parse_proc_stat(text) == (1234, 56)


def test_proc_status_rss_and_missing():
    assert parse_proc_status("Name:\tpython\nVmPeak:\t 900 kB\nVmRSS:\t   61234 kB\nThreads:\t9\n") == 61234
    assert parse_proc_status("Name:\tzombie\n") == 0


def test_machine_busy_ticks_leave_idle_and_iowait_out():
    assert machine_busy_ticks("cpu  100 5 50 1000 20 3 2 0 0 0\ncpu0 1 2 3 4\n") == 160


def test_neighbour_latency_joins_publish_and_receipt_by_stamp():
    stats = {
        0: {"publish": [[10, 1.000], [20, 2.000]], "receive": {"1": [[10, 1.0105], [20, 2.0004]]}},
        1: {"publish": [[10, 1.010], [20, 2.000]], "receive": {"0": [[10, 1.0003], [30, 9.0]]}},
    }
    got = sorted(round(x, 3) for x in neighbour_latencies_ms(stats))
    assert got == [0.3, 0.4, 0.5]  # stamp 30 was never published by 0: not counted


def test_largest_holding_per_rate_and_layout():
    rows = [{"n": 8, "rate_hz": 50.0, "holds": True}, {"n": 16, "rate_hz": 50.0, "holds": True},
            {"n": 32, "rate_hz": 50.0, "holds": False}, {"n": 8, "rate_hz": 100.0, "holds": False},
            {"n": 64, "rate_hz": 50.0, "holds": True, "layout": "per-agent"}]
    assert largest_holding(rows, 50.0) == 64
    assert largest_holding(rows, 50.0, "hosted") == 16  # rows without a layout are hosted
    assert largest_holding(rows, 50.0, "per-agent") == 64
    assert largest_holding(rows, 100.0) is None


def test_full_bench_measures_the_key_rows_in_both_layouts_and_n_128_in_lockstep():
    rows = plan_rows(FULL, "key")
    assert (8, "hosted") in rows["lockstep"] and (8, "per-agent") in rows["lockstep"]
    assert (128, "hosted") in rows["lockstep"]
    for key in ((100.0, 8), (50.0, 64)):
        assert {lay for r, n, lay in rows["realtime"] if (r, n) == key} == {"hosted", "per-agent"}
    assert sum(lay == "per-agent" for _, _, lay in rows["realtime"]) == 2
    assert sum(lay == "per-agent" for _, lay in rows["lockstep"]) == 1


def test_quick_bench_is_small_and_has_the_n8_lockstep_row():
    rows = plan_rows(QUICK, "hosted")
    assert rows == {"lockstep": [(8, "hosted")], "realtime": [(100.0, 8, "hosted")]}
    # 10 simulated seconds: at ≈ 9× real time still ≈ 1 s of stepping, four samples of the 0.25 s CPU sampler
    assert QUICK["lockstep_s"] <= 10 and QUICK["window_s"] <= 5
    both = plan_rows(QUICK, "both")
    assert both["lockstep"] == [(8, "hosted"), (8, "per-agent")]


def test_verdict_rows_are_exactly_the_rows_the_issue_22_rules_read():
    rows = plan_rows(VERDICTS, "hosted")
    assert rows == {"lockstep": [(8, "hosted"), (32, "hosted"), (128, "hosted")],
                    "realtime": [(100.0, 8, "hosted"), (50.0, 64, "hosted")]}
    assert VERDICTS["window_s"] == 60.0


def test_verdicts_and_quick_or_n_are_refused_with_one_line(tmp_path):
    for extra in (["--quick"], ["--n", "8"], ["--rate", "50"]):
        r = subprocess.run([sys.executable, "-m", "loadshare.tools.cli", "bench", "--verdicts", *extra,
                            "--out", str(tmp_path / "b")], capture_output=True, text=True, timeout=60)
        assert r.returncode != 0
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and "--verdicts" in lines[0], r.stderr


def test_bad_agent_hosts_or_repeat_is_refused_with_one_line(tmp_path):
    for extra, word in ((["--agent-hosts", "0"], "--agent-hosts"), (["--repeat", "0"], "--repeat")):
        r = subprocess.run([sys.executable, "-m", "loadshare.tools.cli", "bench", *extra, "--out", str(tmp_path / "b")],
                           capture_output=True, text=True, timeout=60)
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert r.returncode != 0 and len(lines) == 1 and word in lines[0], r.stderr


def test_rate_and_n_select_one_real_time_row(tmp_path):
    """``--n 64 --rate 50 --layout hosted``: exactly the verdicts' n = 64 row (what --verdicts runs for it)."""
    cfg = dict(FULL, lockstep_n=[64], realtime_n=[64], rates_hz=[50.0])
    assert plan_rows(cfg, "hosted")["realtime"] == [(50.0, 64, "hosted")]
    assert (50.0, 64, "hosted") in plan_rows(VERDICTS, "hosted")["realtime"]
    r = subprocess.run([sys.executable, "-m", "loadshare.tools.cli", "bench", "--rate", "0", "--out", str(tmp_path / "b")],
                       capture_output=True, text=True, timeout=60)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode != 0 and len(lines) == 1 and "--rate" in lines[0], r.stderr


def test_layout_label():
    assert layout_label({"layout": "hosted", "agents_per_host": [8]}) == "hosted 1×8"
    assert layout_label({"layout": "per-agent", "agents_per_host": [1] * 8}) == "per-agent 8×1"
    assert layout_label({"layout": "hosted", "agents_per_host": [3, 3, 2]}) == "hosted 3 (3/3/2)"
    pinned = {"plant": [0], "agent_hosts": [[1]]}
    assert layout_label({"layout": "hosted", "agents_per_host": [8], "cpu_pinning": pinned}) == "hosted 1×8 pinned"
    assert layout_label({"layout": "hosted", "agents_per_host": [8], "cpu_pinning": None}) == "hosted 1×8"
    assert layout_label({"layout": "hosted"}) == "hosted"


def test_rate_override_keeps_the_scenario_valid(tmp_path):
    src = (ROOT / "scenarios" / "paper-nominal.toml").read_text()
    p = tmp_path / "s.toml"
    p.write_text(scenario_text_with_rate(src, 50.0))
    sc = load_scenario(p)
    assert sc.control.rate_hz == 50.0
    assert sc.control.kp == load_scenario(ROOT / "scenarios" / "paper-nominal.toml").control.kp
    assert "rate_hz = 50.0" in scenario_text_with_rate("[scenario]\nname = 'x'\n", 50.0)


def _row_scenario(tmp_path, n: int, rate: float, scale: bool = True):
    src = (ROOT / "scenarios" / "paper-nominal.toml").read_text()
    text, keys = row_scenario_text(src, rate, n, scale=scale)
    p = tmp_path / f"row-{n}-{rate:g}-{scale}.toml"
    p.write_text(text)
    return load_scenario(p).with_n(n), keys, text


def test_a_real_time_row_scaled_to_n_keeps_the_attitude_loop_and_the_payload_size(tmp_path):
    """n = 64: a k_p and a k_d (a = F²/j, F = m g / n) and the polygon's circumradius as at the file's n = 8;
    every other number of the file as it is; n = 8 and --unscaled: the file with the row's rate only."""
    base = load_scenario(ROOT / "scenarios" / "paper-nominal.toml")
    sc, keys, _ = _row_scenario(tmp_path, 64, 50.0)
    assert sc.n == 64 and sc.control.rate_hz == 50.0
    assert set(keys) == {"control.kp", "control.kd", "formation.z_ref_m"}
    assert design_loop_gain(sc) * sc.control.kp == pytest.approx(design_loop_gain(base) * base.control.kp, rel=1e-12)
    assert design_loop_gain(sc) * sc.control.kd == pytest.approx(design_loop_gain(base) * base.control.kd, rel=1e-12)
    radius = [np.linalg.norm(Formation.from_scenario(s).reference_positions()[0] - s.formation.com_estimate_m)
              for s in (sc, base)]
    assert radius[0] == pytest.approx(radius[1], rel=1e-12)
    assert (sc.payload, sc.control.kq, sc.control.k_form, sc.formation.com_estimate_m, sc.seed) == \
           (base.payload, base.control.kq, base.control.k_form, base.formation.com_estimate_m, base.seed)
    src = (ROOT / "scenarios" / "paper-nominal.toml").read_text()
    for n, scale in ((8, True), (64, False)):
        _, keys, text = _row_scenario(tmp_path, n, 50.0, scale)
        assert keys == {} and text == scenario_text_with_rate(src, 50.0)


def test_the_n64_row_scaled_to_n_flies_where_the_file_at_n64_falls_over(tmp_path):
    """In-process reference, 20 s at 50 Hz: scaled, the payload settles as at n = 8 and every AM stays
    above 9 m; the file's numbers at n = 64 (what the row flew before) tilt the payload over and put AMs
    below the ground (the plant's AMs land and their agents leave)."""

    def flight(sc):
        tr = run_reference(dataclasses.replace(sc, duration_s=20.0))
        err = 2.0 * np.arccos(np.clip(np.abs(tr.q @ np.asarray(sc.control.q_d)), 0.0, 1.0))
        up = np.stack([quat_rotmat(q)[2] for q in tr.q])  # world z (up) of body x, y, z per sample
        heights = -sc.payload.position_ned_m[2] + np.einsum("tj,tnj->tn", up, tr.r)
        return float(err.max()), float(err[-1]), float(heights.min())

    peak, end, low = flight(_row_scenario(tmp_path, 64, 50.0)[0])
    assert peak < 0.1 and end < 1e-4 and low > 9.0, (peak, end, low)
    peak, end, low = flight(_row_scenario(tmp_path, 64, 50.0, scale=False)[0])
    assert peak > 1.0 and low < 0.0, (peak, end, low)


def test_loop_stats_latency_and_missed_deadline():
    s = LoopStats(2)
    s.on_attitude(0, 0, active=True, now=0.5)
    s.on_attitude(0, 5, active=True, now=0.6)  # missed before the gate: not counted
    s.on_setpoint(0, 5, now=0.601)  # before the gate: no latency recorded
    s.mark("gate_open")
    s.on_attitude(0, 10, active=True, now=1.000)  # a step's attitudes go out to every vehicle first
    s.on_attitude(1, 10, active=True, now=1.000)
    s.on_attitude(0, 10, active=True, now=1.005)  # repeat of the same stamp keeps the first send time
    s.on_setpoint(0, 10, now=1.002)
    s.on_setpoint(0, 10, now=1.003)  # duplicate answer: counted once
    s.on_setpoint(1, 2**32 - 1, now=1.005)  # vehicle 1's client still confirms its mode (lifecycle stream)
    s.on_attitude(1, 20, active=True, now=1.010)  # 10 unanswered, but the swarm's loop does not run yet
    assert s.missed == [0, 0] and not s.looping
    s.on_setpoint(1, 10, now=1.011)  # too late: not a latency of stamp 20
    s.on_setpoint(1, 20, now=1.012)  # every active client answers samples: deadlines count from here
    assert s.looping and "loop" in s.marks
    s.on_attitude(1, 30, active=True, now=1.020)
    s.on_attitude(1, 40, active=True, now=1.030)  # vehicle 1 never answered 30
    s.on_setpoint(1, 30, now=1.031)  # too late: not a latency of stamp 40
    s.on_attitude(0, 20, active=False, now=1.010)
    s.on_attitude(0, 30, active=False, now=1.020)  # inactive: no deadline
    assert s.latency_s.count == 2 and s.latency_s.max == pytest.approx(0.002)
    assert s.latency_s.percentile(50) == pytest.approx(0.002, rel=0.025)
    assert s.missed == [0, 1]
    s.on_setpoint(0, 2**32 - 1, now=1.04)  # a client that was in the loop left it: the window ends
    s.on_attitude(1, 50, active=True, now=1.05)
    s.on_attitude(1, 60, active=True, now=1.06)
    assert s.missed == [0, 1] and "leaving" in s.marks
    assert s.deadlines == [0, 2] and s.startup_missed == [0, 0]
    summary = s.summary(0.01, 6)
    assert summary["missed_per_vehicle"] == [0, 1] and summary["deadlines_per_vehicle"] == [0, 2]
    assert summary["loop_after_gate_s"] >= 0 and summary["deadline_window_s"] >= 0


def test_loop_stats_count_start_up_deadlines_apart_per_vehicle():
    """Start-up: a vehicle answers samples (controls) while another does not yet; steady: all do."""
    s = LoopStats(2)
    s.on_attitude(0, 0, active=True, now=0.00)
    s.on_attitude(0, 10, active=True, now=0.01)  # vehicle 0 has not answered yet: no deadline of it
    s.on_setpoint(0, 10, now=0.012)  # vehicle 0 controls (before the gate)
    s.on_attitude(0, 20, active=True, now=0.02)  # 10 answered in time: a start-up deadline met
    s.on_attitude(0, 30, active=True, now=0.03)  # 20 unanswered: a start-up miss
    s.on_attitude(1, 30, active=True, now=0.03)
    assert s.startup_missed == [1, 0] and s.startup_deadlines == [2, 0]
    s.mark("gate_open")
    s.on_setpoint(0, 30, now=0.031)
    s.on_setpoint(1, 30, now=0.032)  # every vehicle controls: the steady state begins
    assert s.looping
    s.on_attitude(0, 40, active=True, now=0.04)
    s.on_attitude(1, 40, active=True, now=0.04)
    s.on_attitude(0, 50, active=True, now=0.05)  # 40 unanswered: a steady-state miss
    s.on_attitude(1, 50, active=True, now=0.05)  # (the loop mark's stamp counts as met)
    assert s.missed == [1, 1] and s.deadlines == [2, 2] and s.startup_missed == [1, 0]
    s.mark("end")
    s.on_attitude(0, 60, active=True, now=0.06)
    out = s.summary(0.01, 5)
    assert out["startup_missed_per_vehicle"] == [1, 0] and out["startup_deadlines_per_vehicle"] == [2, 0]
    assert out["missed_per_vehicle"] == [1, 1] and out["missed_deadlines"] == 2


def test_loop_stats_a_client_that_never_answers_keeps_the_window_from_starting():
    s = LoopStats(2)
    s.mark("gate_open")
    for k in range(5):
        s.on_attitude(0, 10 * k, active=True, now=1.0 + 0.01 * k)
        s.on_attitude(1, 10 * k, active=True, now=1.0 + 0.01 * k)  # vehicle 1 is silent
        s.on_setpoint(0, 10 * k, now=1.001 + 0.01 * k)
    assert not s.looping and "deadline_window_s" not in s.summary(0.01, 5)


def test_markdown_table_has_every_row():
    bench = {"machine": {"cpu": "X", "cores": 2}, "floor": {"udp_rtt_us": {"p50": 20.0, "p99": 50.0}, "reference": {"8": {"realtime_factor": 19.0}}},
             "lockstep": [{"n": 8, "realtime_factor": 5.0, "ratio_to_floor": 0.26, "floor_realtime_factor": 19.0,
                           "layout": "hosted", "agents_per_host": [8], "startup_s": 4.25, "total_rss_mb": 310.0},
                          {"n": 8, "realtime_factor": 1.4, "layout": "per-agent", "agents_per_host": [1] * 8}],
             "realtime": [{"n": 8, "rate_hz": 100.0, "latency_p99_ms": 1.5, "missed_deadlines": 0, "holds": True,
                           "layout": "hosted", "agents_per_host": [8]}],
             "largest_realtime_n": {"100": 8}, "largest_realtime_n_per_agent": {"100": None}}
    md = markdown_table(bench)
    assert "| 8 | hosted 1×8 | 5.00 | 0.260 | 19.00 |" in md and "| 4.2 | 310 |" in md
    assert "| 8 | per-agent 8×1 | 1.40 |" in md
    assert "| 8 | 100 | hosted 1×8 |" in md and "Largest n holding real time at 100 Hz: 8." in md
    assert "Largest n holding real time at 100 Hz, one process per agent: –." in md


def test_bench_help():
    r = subprocess.run([sys.executable, "-m", "loadshare.tools.cli", "bench", "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "--quick" in r.stdout


def test_lateness_summary_counts_the_wakeups_later_than_each_threshold():
    w = lateness_summary([0.1, 0.2, 2.5, 6.0, 11.0])
    assert w["over_ms"] == {"2": 3, "5": 2, "10": 1}
    assert w["max"] == 11.0 and w["min"] == 0.1 and w["p50"] == 2.5 and w["count"] == 5


def test_timer_floor_wakes_once_per_period_never_before_its_mark():
    w = timer_lateness_ms(0.2, period_s=0.02)
    assert 5 <= w["count"] <= 10  # one wake-up per 20 ms mark in 0.2 s (fewer after a stall)
    assert w["min"] >= 0.0  # time.sleep never returns before the mark it slept to
    text = markdown_table({"floor": {"udp_rtt_us": {}, "reference": {}, "timer_lateness_ms": w, "timer_s": 0.2}})
    assert "machine stalls" in text and f"> 10 ms: {w['over_ms']['10']}" in text


def test_lockstep_row_cpu_per_step_of_all_processes_and_of_the_plant():
    res = {"exit_code": 0, "plant_stats": {"realtime_factor": 4.0, "steps": 1000, "stepping_wall_s": 2.5},
           "summary": {"realtime_factor": 3.5, "agent_hosts": 1, "agents_per_host": [8]},
           "usage": {"plant": {"cpu_s": 1.0, "wall_s": 2.0, "rss_mb": 80.0},
                     "agents0": {"cpu_s": 1.5, "wall_s": 2.0, "rss_mb": 90.0},
                     "machine": {"cpu_s": 3.0, "wall_s": 2.0, "cpu_pct": 150.0}}}
    row = _lockstep_row(8, "hosted", res, {"realtime_factor": 80.0})
    # CPU rates 0.5 + 0.75 per wall second over 2.5 s of stepping for 1000 steps
    assert row["cpu_ms_per_step"] == pytest.approx(1e3 * 1.25 * 2.5 / 1000)
    assert row["plant_cpu_ms_per_step"] == pytest.approx(1e3 * 0.5 * 2.5 / 1000)
    assert row["ratio_to_floor"] == pytest.approx(0.05) and row["other_cpu_pct"] == pytest.approx(25.0)


def test_lockstep_row_without_a_cpu_window_has_no_cpu_figures():
    """A process sampled fewer than twice while the swarm stepped (a row shorter than the sampler's
    period) gives no CPU per step, not 0.00 ms (which made "around the operations" negative and "holds")."""
    res = {"exit_code": 0, "plant_stats": {"realtime_factor": 9.0, "steps": 300, "stepping_wall_s": 0.3},
           "summary": {"realtime_factor": 6.0, "agent_hosts": 1, "agents_per_host": [8]},
           "usage": {"plant": {"cpu_s": 0.0, "wall_s": 0.0, "rss_mb": 80.0},
                     "agents0": {"cpu_s": 0.0, "wall_s": 0.0, "rss_mb": 90.0}}}
    row = _lockstep_row(8, "hosted", res, {"realtime_factor": 120.0})
    assert "cpu_ms_per_step" not in row and "plant_cpu_ms_per_step" not in row
    assert row["ratio_to_floor"] == pytest.approx(0.075)


def _verdict_bench(missed: int, stalls_ms: list[float], ratio_rtf: float = 2.0) -> dict:
    """A bench of the key rows: floor 10×, lockstep n = 8 at ``ratio_rtf``, n = 8 at 100 Hz with ``missed``."""
    lock = [{"n": 8, "layout": "hosted", "realtime_factor": ratio_rtf, "floor_realtime_factor": 10.0,
             "ratio_to_floor": ratio_rtf / 10.0, "cpu_ms_per_step_per_am": 0.40},
            {"n": 128, "layout": "hosted", "realtime_factor": 0.2, "floor_realtime_factor": 1.0,
             "ratio_to_floor": 0.2, "cpu_ms_per_step_per_am": 0.44}]
    rt = [{"n": 8, "rate_hz": 100.0, "layout": "hosted", "window_s": 5.0, "deadline_window_s": 4.0, "exit_code": 0,
           "latency_p50_ms": 2.0, "latency_p99_ms": 4.0, "missed_deadlines": missed, "overruns": 0}]
    return {"lockstep": lock, "realtime": rt,
            "micro": {"n": 8, "control_period_s": 0.01, "costs_us": {},
                      "budget_ms": {"plant_ms": 1.0, "agents_ms": 1.0, "total_ms": 2.0, "mavlink_ms": 0.5},
                      "measured": {"cpu_ms_per_step": 4.0}},
            "floor": {"timer_s": 5.0, "timer_lateness_ms": lateness_summary([0.1] * 490 + stalls_ms)}}


def _by_rule(v: list[dict], start: str) -> dict:
    return next(x for x in v if x["rule"].startswith(start))


def test_verdicts_apply_the_issue_rules_to_the_measured_rows():
    # no stall longer than the slack (10 − 2 = 8 ms): 3 misses are ours
    v = verdicts(_verdict_bench(3, [1.5, 7.9]))
    assert _by_rule(v, "lockstep n = 8: sim/wall")["holds"] is True  # 0.2 ≥ 0.15
    assert _by_rule(v, "lockstep n = 8: CPU around")["measured"] == pytest.approx(1.0)
    assert _by_rule(v, "lockstep n = 8: CPU around")["holds"] is True
    rt8 = _by_rule(v, "real time n = 8 at 100 Hz: every")
    assert rt8["measured"] == 3 and rt8["floor"] == 0 and rt8["holds"] is False
    assert _by_rule(v, "real time n = 8 at 100 Hz: p99")["holds"] is True  # 4 < 5 ms
    assert _by_rule(v, "real time n = 64")["holds"] is None  # not measured
    assert _by_rule(v, "lockstep: CPU per step per AM")["measured"] == pytest.approx(1.1)
    assert _by_rule(v, "lockstep: CPU per step per AM")["holds"] is True
    # one stall of 9 ms in the probe's 5 s, scaled to the 4 s window → ceil(0.8) = 1 step × 8 vehicles explained
    v = verdicts(_verdict_bench(8, [9.0]))
    assert _by_rule(v, "real time n = 8 at 100 Hz: every")["floor"] == 8
    assert _by_rule(v, "real time n = 8 at 100 Hz: every")["holds"] is True
    v = verdicts(_verdict_bench(9, [9.0], ratio_rtf=1.0))
    assert _by_rule(v, "real time n = 8 at 100 Hz: every")["holds"] is False
    assert _by_rule(v, "lockstep n = 8: sim/wall")["holds"] is False  # 0.1 < 0.15
    table = markdown_table({**_verdict_bench(9, [9.0]), "machine": {}})
    assert "**does not hold**" in table and "**holds**" in table and "**not measured**" in table


def test_floor_repeats_the_reference_run_until_its_wall_time_is_spent():
    one = reference_floor(str(ROOT / "scenarios" / "paper-nominal.toml"), 3, 0.2, min_wall_s=0.0)
    assert one["runs"] == 1 and one["duration_s"] == pytest.approx(0.2, abs=0.011)
    many = reference_floor(str(ROOT / "scenarios" / "paper-nominal.toml"), 3, 0.2, min_wall_s=5 * one["wall_s"])
    assert many["runs"] > 1 and many["wall_s"] >= 5 * one["wall_s"]
    assert many["realtime_factor"] == pytest.approx(many["runs"] * many["duration_s"] / many["wall_s"])


def test_bracketed_floor_is_both_runs_total_with_their_spread():
    before = {"duration_s": 10.0, "runs": 5, "wall_s": 1.0, "realtime_factor": 50.0}
    after = {"duration_s": 10.0, "runs": 10, "wall_s": 1.0, "realtime_factor": 100.0}
    b = bracketed_floor(before, after)
    assert b["realtime_factor"] == pytest.approx(75.0) and b["spread"] == pytest.approx(2.0)
    assert (b["before"], b["after"]) == (50.0, 100.0)


@pytest.mark.parametrize(("rtf", "before", "after", "holds"), [
    (16.0, 100.0, 80.0, True),    # ≥ 0.15 even against the faster floor
    (10.0, 100.0, 70.0, False),   # < 0.15 even against the slower floor (0.143)
    (14.0, 100.0, 90.0, False),   # between, the floors agree within 1.2: against both runs' 94.7, 0.148
    (14.5, 100.0, 92.0, True),    # the same, against 95.8: 0.151
    (15.5, 110.0, 55.0, None),    # between and the floor moved ×2 during the row: no verdict
])
def test_lockstep_ratio_verdict_reads_the_floor_on_both_sides_of_the_row(rtf, before, after, holds):
    floor = 2.0 / (1.0 / before + 1.0 / after)  # equal sim time on each side: the harmonic mean
    bench = _verdict_bench(0, [])
    bench["lockstep"][0].update(realtime_factor=rtf, floor_realtime_factor=floor, ratio_to_floor=rtf / floor,
                                floor_before=before, floor_after=after)
    rule = _by_rule(verdicts(bench), "lockstep n = 8: sim/wall")
    assert rule["holds"] is holds, rule
    assert f"{before:.2f} before the row, {after:.2f} after" in rule["how"]
    assert ("run it again" in rule["how"]) is (holds is None)


@pytest.mark.parametrize(("cpu", "before", "after", "holds"), [
    (2.0, 0.9, 1.0, True),     # (2.0 − 0.9) ÷ 0.9 = 1.22 ≤ 1.5 even at the side that reads worst
    (3.0, 1.0, 1.1, False),    # (3.0 − 1.1) ÷ 1.1 = 1.73 > 1.5 even at the best
    (2.4, 0.95, 1.0, True),    # between (1.53 / 1.40), the sides within 1.2: at their mean 0.975, 1.46
    (2.3, 0.6, 1.4, None),     # between, and the operations' time moved ×2.3: no verdict
])
def test_glue_verdict_reads_the_operations_timed_on_both_sides_of_the_row(cpu, before, after, holds):
    bench = _verdict_bench(0, [])
    mean = 0.5 * (before + after)
    bench["micro"].update(budget_ms={"plant_ms": mean / 2, "agents_ms": mean / 2, "total_ms": mean, "mavlink_ms": 0.1},
                          measured={"cpu_ms_per_step": cpu}, sides_ms={"before": before, "after": after})
    rule = _by_rule(verdicts(bench), "lockstep n = 8: CPU around")
    assert rule["measured"] == pytest.approx((cpu - mean) / mean)
    assert rule["holds"] is holds, rule
    assert f"operations {before:.2f} ms before the row, {after:.2f} after" in rule["how"]
    assert ("run it again" in rule["how"]) is (holds is None)
    assert "timed just before / just after the lockstep row" in markdown_table({**bench, "machine": {}})
