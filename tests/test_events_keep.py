"""EventReader's ``keep``: a long-lived follower keeps only the events it reads back (bounded memory)."""

from __future__ import annotations

import json

import pytest

from loadshare.bridge.events import EventReader
from loadshare.tools.run import KEPT_EVENTS


def _append(path, *events):
    with open(path, "a", encoding="utf-8") as f:
        for e in events:
            f.write(json.dumps(e) + "\n")


def test_poll_returns_every_event_but_keeps_only_the_named_ones(tmp_path):
    path = tmp_path / "x.events.jsonl"
    r = EventReader(path, keep={"summary"})
    _append(path, {"event": "neighbours_missing", "agent": 1}, {"event": "summary", "agent": 1},
            {"event": "neighbours_back", "agent": 1})
    assert [e["event"] for e in r.poll()] == ["neighbours_missing", "summary", "neighbours_back"]
    for _ in range(1000):
        _append(path, {"event": "neighbours_missing", "agent": 1}, {"event": "neighbours_back", "agent": 1})
        r.poll()
    assert r.events == [{"event": "summary", "agent": 1}] and r.named("summary") == r.events
    with pytest.raises(ValueError, match="keeps only"):
        r.named("neighbours_missing")  # asking for what it lets go is a mistake, not an empty answer
    full = EventReader(path)
    full.poll()
    assert len(full.events) == 2003


def test_the_run_keeps_what_its_summary_reads_back():
    assert {"summary", "counters", "mode", "lifecycle_failed"} <= KEPT_EVENTS
    assert "neighbours_missing" not in KEPT_EVENTS and "neighbours_back" not in KEPT_EVENTS
