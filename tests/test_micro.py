"""loadshare.tools.micro: the operations of one step, timed alone (no figure is asserted)."""

from __future__ import annotations

import math

import pytest

from loadshare.bridge.scenario import load_scenario
from loadshare.tools import micro
from loadshare.tools.bench import markdown_table, micro_part

SCENARIO = "scenarios/paper-nominal.toml"


def test_time_call_us_calls_the_function_once_per_call_of_every_round():
    calls = []
    t = micro.time_call_us(lambda: calls.append(1), number=10, rounds=3)
    assert len(calls) == 1 + 4 * 10  # one warm-up call, a warm-up round, three timed rounds
    assert t >= 0.0 and math.isfinite(t)


def test_step_budget_counts_step_operations_once_and_am_operations_n_times():
    costs = dict.fromkeys(micro.OPERATIONS, 1.0)  # 1 µs each
    b = micro.step_budget(costs, 8)
    # plant: views + dynamics once, encode + parse + apply per AM, one datagram per AM
    assert b["plant_ms"] == pytest.approx((2 + 8 * 3 + 8) / 1e3)
    # agents: parse, frames, control, bus, encode per AM, one datagram per AM
    assert b["agents_ms"] == pytest.approx((8 * 5 + 8) / 1e3)
    assert b["total_ms"] == pytest.approx(b["plant_ms"] + b["agents_ms"])
    assert b["mavlink_ms"] == pytest.approx(8 * 4 / 1e3)  # the four pymavlink encodes and parses


def test_measure_times_every_operation_on_real_objects():
    sc = load_scenario(SCENARIO).with_n(3)
    costs = micro.measure(sc, number=20)
    assert set(costs) == set(micro.OPERATIONS)
    assert all(c > 0 and math.isfinite(c) for c in costs.values()), costs


def test_bench_micro_part_sets_the_sum_beside_the_measured_lockstep_row():
    rows = [{"n": 8, "layout": "hosted", "agents_per_host": [8], "cpu_ms_per_step": 2.5, "plant_cpu_ms_per_step": 1.2},
            {"n": 8, "layout": "per-agent", "agents_per_host": [1] * 8, "cpu_ms_per_step": 9.0}]
    part = micro_part(SCENARIO, rows, number=20)
    assert part["n"] == 8 and part["measured"] == {"cpu_ms_per_step": 2.5, "layout": "hosted 1×8",
                                                   "plant_cpu_ms_per_step": 1.2}
    assert part["budget_ms"] == micro.step_budget(part["costs_us"], 8)
    text = markdown_table({"micro": part})
    assert all(what in text for _, _, what in micro.OPERATIONS.values())
    around = 2.5 - part["budget_ms"]["total_ms"]
    assert f"| around the operations (event loops, wake-ups, records, lifecycle) | {around:.3f} |" in text
    b = part["budget_ms"]
    assert f"| … of it in the plant: measured 1.200 − operations {b['plant_ms']:.3f} | {1.2 - b['plant_ms']:.3f} |" in text
    assert f"| … in the agent hosts: measured 1.300 − operations {b['agents_ms']:.3f} | {1.3 - b['agents_ms']:.3f} |" in text
    assert micro_part(SCENARIO, rows[1:], number=20)["measured"] is None  # no hosted row: nothing beside it
