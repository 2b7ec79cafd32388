"""Unit tests of the soak figures' pure parts (tools/soak.py): bounded memory series, growth fit, loss accounting."""

import os

import pytest

from loadshare.tools.soak import MemorySampler, growth_kb_per_h, report_lines, soak_summary


def test_memory_series_stays_bounded_and_keeps_its_span():
    m = MemorySampler(period_s=1.0, max_samples=8)
    pid = os.getpid()
    for k in range(200):
        m.poll({"me": pid, "gone": 2**22 + 7}, now=float(k))  # a pid that does not exist is skipped
    s = m.series["me"]
    assert "gone" not in m.series
    assert len(s) < 8 and s[0][0] == 0.0 and s[-1][0] > 150  # few points, the whole span
    assert m.period_s == 32.0  # the period doubled with every decimation (5 of them in 200 s)
    assert all(b[0] > a[0] for a, b in zip(s, s[1:], strict=False))


def test_growth_is_the_slope_after_the_warm_up():
    warm = [(float(t), 50_000 + 100 * t) for t in range(0, 20)]  # start-up: +100 kB/s
    flat = [(float(t), 52_000) for t in range(20, 200)]
    g = growth_kb_per_h(warm + flat)
    assert abs(g["growth_kb_per_h"]) < 1.0 and g["rss_kb_first"] == 52_000
    leak = [(float(t), 52_000 + 0.5 * t) for t in range(0, 400)]  # 0.5 kB/s = 1800 kB/h
    assert growth_kb_per_h(leak)["growth_kb_per_h"] == pytest.approx(1800.0, rel=1e-6)
    assert growth_kb_per_h([(0.0, 1)])["growth_kb_per_h"] is None


def _summary(agent, received, sent_while_alive, **extra):
    return {"event": "summary", "agent": agent, "link_tx_setpoints": extra.pop("tx", 0),
            "link_tx_setpoints_streamed": extra.pop("streamed", 0),
            "bus_edges": {"received_from": received, "sent_while_alive": sent_while_alive}, **extra}


def test_losses_are_counted_per_vehicle_and_per_agent_and_faults_explain_theirs():
    agents = [
        _summary(0, {"1": 95}, {"1": 120}, tx=500),
        _summary(1, {"0": 100}, {"0": 100}, tx=300, bus_fault_dropped=5),
        _summary(1, {"0": 20}, {"0": 20}, tx=199),  # agent 1 restarted: both processes count
    ]
    vehicles = {"0": {"setpoints_received": 500}, "1": {"setpoints_received": 497, "fault_cut_rx": 2}}
    s = soak_summary(MemorySampler(), 0.0, 1001, {"steps": 1000}, vehicles, agents)
    assert s["truth"] == {"rows": 1001, "steps_due": 1001, "missing": 0}
    assert s["setpoints"]["0"]["lost"] == 0
    assert s["setpoints"]["1"] == {"sent": 499, "received": 497, "lost": 2, "streamed": {"sent": 0, "received": 0},
                                   "fault_cut_datagrams": 2}
    # agent 0 got 95 of the 100 + 20 agent 1 sent while it was visible; agent 1 lost nothing
    assert s["neighbours"]["0"]["lost"] == 25 and s["neighbours"]["0"]["unexplained"] == 25
    assert s["neighbours"]["1"] == {"sent_to_it": 120, "received": 120, "lost": 0, "explained": 5, "unexplained": 0,
                                    "per_neighbour": {"0": {"sent": 120, "received": 120}}}
    text = "\n".join(report_lines(s))
    assert "truth.csv rows 1001 of 1001" in text and "| 0 | 120 | 95 | 25 | 0 | 25 |" in text


def test_answers_are_judged_apart_from_the_stream_setpoints_the_plant_may_close_on():
    # vehicle 0: 1000 answers all in, 30 stream setpoints of which the last one came as the plant closed;
    # vehicle 1: the same stream, but one answer of 1000 lost
    agents = [_summary(0, {}, {}, tx=1030, streamed=30), _summary(1, {}, {}, tx=1030, streamed=30)]
    vehicles = {"0": {"setpoints_received": 1029, "setpoints_streamed_received": 29},
                "1": {"setpoints_received": 1028, "setpoints_streamed_received": 29}}
    s = soak_summary(MemorySampler(), 0.0, 1001, {"steps": 1000}, vehicles, agents)["setpoints"]
    assert s["0"] == {"sent": 1000, "received": 1000, "lost": 0, "streamed": {"sent": 30, "received": 29},
                      "fault_cut_datagrams": 0}
    assert s["1"]["lost"] == 1 and s["1"]["streamed"] == {"sent": 30, "received": 29}


def test_the_warm_up_counts_from_the_start_gate_not_the_first_sample():
    # 10 s of flat memory before the gate, then the agents allocate for 4 s after it, then flat
    before = [(float(t), 100_000) for t in range(-10, 0)]
    start_up = [(float(t), 100_000 + 200 * t) for t in range(0, 5)]
    after = [(float(t), 100_800) for t in range(5, 30)]
    samples = before + start_up + after
    # counted from the first sample, the warm-up (max(5 s, 20 % of 39 s) = 7.8 s) ends before the gate
    assert growth_kb_per_h(samples)["rss_kb_first"] == 100_000
    # counted from the gate, it ends at 6 s, after the start-up allocations
    g = growth_kb_per_h(samples, start=0.0)
    assert g["rss_kb_first"] == 100_800 and g["rss_kb_last"] == 100_800 and abs(g["growth_kb_per_h"]) < 1.0
