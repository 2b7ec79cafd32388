"""bridge/gc_schedule.py: which generation is due (CPython's rule) and when a real-time loop collects it.

Unit tests with fake ``gc`` counts, a fake collector and fake time; one test on the real collector.
"""

from __future__ import annotations

import gc

import pytest

from loadshare.bridge.gc_schedule import FORCE_FACTOR, QUIET_S, GcSchedule, due_generation

T = (700, 10, 10)


@pytest.mark.parametrize(("counts", "expected"), [
    ((0, 0, 0), None),
    ((700, 9, 9), None),  # not above the threshold yet (CPython collects at count > threshold)
    ((701, 0, 0), 0),
    ((701, 10, 0), 0),  # gen 1's count must exceed its threshold too
    ((701, 11, 0), 1),
    ((701, 11, 11), 2),  # the oldest generation whose count exceeds its threshold
    ((701, 3, 11), 2),
])
def test_due_generation_is_cpythons_rule(counts, expected):
    assert due_generation(counts, T) == expected


def test_due_generation_threshold_zero_disables():
    assert due_generation((10**6, 50, 50), (0, 10, 10)) is None


class FakeGc:
    """gc.get_count / gc.collect / freeze / enable / disable as CPython keeps the counts, and a fake clock."""

    def __init__(self, counts=(0, 0, 0), collect_s=0.0003):
        self.counts = list(counts)
        self.calls: list = []
        self.t = 0.0
        self.collect_s = collect_s

    def get_count(self):
        return tuple(self.counts)

    def collect(self, gen):
        self.calls.append(("collect", gen))
        self.t += self.collect_s
        for g in range(gen + 1):
            self.counts[g] = 0
        if gen < 2:
            self.counts[gen + 1] += 1
        return 0

    def clock(self):
        return self.t

    def schedule(self, **kw) -> GcSchedule:
        s = GcSchedule(thresholds=T, counts=self.get_count, collect=self.collect, clock=self.clock,
                       freeze=lambda: self.calls.append("freeze"),
                       unfreeze=lambda: self.calls.append("unfreeze"), enable=lambda: self.calls.append("enable"),
                       disable=lambda: self.calls.append("disable"), **kw)
        counts = list(self.counts)
        s.start()  # (collects everything: the test's counts start after it)
        self.counts = counts
        self.calls.clear()
        return s


def test_start_collects_freezes_and_disables_then_stop_enables():
    f = FakeGc()
    s = GcSchedule(thresholds=T, counts=f.get_count, collect=f.collect, clock=f.clock,
                   freeze=lambda: f.calls.append("freeze"), unfreeze=lambda: f.calls.append("unfreeze"),
                   enable=lambda: f.calls.append("enable"),
                   disable=lambda: f.calls.append("disable"))
    assert s.before_sleep(1.0, lambda: False) is None  # not started: CPython's collector still runs
    s.start()
    assert f.calls == [("collect", 2), "freeze", "disable"]
    s.stop()
    s.stop()
    assert f.calls[-2:] == ["unfreeze", "enable"] and f.calls.count("enable") == 1


def test_nothing_due_nothing_collected_and_readiness_not_asked():
    f = FakeGc(counts=(500, 0, 0))
    s = f.schedule()

    def readable():
        raise AssertionError("asked although nothing is due")

    assert s.before_sleep(None, readable) is None
    assert f.calls == []


def test_due_collection_runs_before_a_quiet_wait():
    f = FakeGc(counts=(701, 0, 0))
    s = f.schedule()
    assert s.before_sleep(0.015, lambda: False) == 0
    assert f.calls == [("collect", 0)] and s.collections == [1, 0, 0] and s.forced == 0
    assert s.total_s == pytest.approx(0.0003) and s.max_s == pytest.approx(0.0003)
    f.counts[0] = 701
    assert s.before_sleep(None, lambda: False) == 0  # no bound on the wait: quiet too


@pytest.mark.parametrize(("sleep_s", "readable"), [
    (QUIET_S / 2, False),  # the next work is too close: inside a burst
    (0.015, True),  # input is already waiting: serve it first
    (0.0, False),
])
def test_due_collection_waits_inside_a_burst(sleep_s, readable):
    f = FakeGc(counts=(701 + 2000, 0, 0))
    s = f.schedule()
    assert s.before_sleep(sleep_s, lambda: readable) is None
    assert f.calls == [] and s.collections == [0, 0, 0]


def test_a_loop_that_never_idles_still_collects_at_the_force_factor():
    f = FakeGc(counts=(0, 0, 0))
    s = f.schedule()
    collected = []
    for _ in range(3 * FORCE_FACTOR * 700 // 100):  # 100 containers more per busy loop turn
        f.counts[0] += 100
        gen = s.before_sleep(0.0, lambda: True)
        if gen is not None:
            collected.append(f.counts[0])
    assert s.forced == len(collected) >= 2
    assert f.get_count()[0] <= FORCE_FACTOR * 700  # bounded
    assert s.collections[0] == s.forced


def test_generations_follow_cpythons_cadence_between_bursts():
    """Gen 1 is due once it has seen more than ten young collections (the twelfth), gen 2 once it has seen more
    than ten of gen 1: the same cadence as CPython's automatic collector."""
    f = FakeGc()
    s = f.schedule()
    gens = []
    for _ in range(133):
        f.counts[0] = 701  # one step's allocations
        assert s.before_sleep(0.002, lambda: False) is not None  # the quiet bound itself counts as quiet
        gens.append(f.calls[-1][1])
    assert gens[:12] == [0] * 11 + [1]
    assert gens.count(2) == 1 and gens[132] == 2 and gens.count(1) == 11
    assert s.collections == [gens.count(0), gens.count(1), 1]


def test_rejects_bad_parameters():
    with pytest.raises(ValueError):
        GcSchedule(quiet_s=-1.0)
    with pytest.raises(ValueError):
        GcSchedule(force_factor=0.5)


def test_real_collector_is_taken_over_and_given_back():
    """On CPython's own collector: automatic collection off while the schedule runs, a due one collected."""
    s = GcSchedule(quiet_s=0.0)
    try:
        s.start()
        assert not gc.isenabled() and gc.get_freeze_count() > 0
        junk = []
        for _ in range(2 * gc.get_threshold()[0]):
            a: list = []
            a.append(a)  # a cycle: only the cyclic collector frees it
            junk.append(a)
        junk.clear()
        assert gc.get_count()[0] > gc.get_threshold()[0]  # counted although disabled
        assert s.before_sleep(1.0, lambda: False) is not None
        assert gc.get_count()[0] < gc.get_threshold()[0]
    finally:
        s.stop()
    assert gc.isenabled() and gc.get_freeze_count() == 0
