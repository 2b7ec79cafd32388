"""Integration tests of the Zenoh neighbour bus: real Zenoh sessions on loopback (fixed 274xx
ports, multicast and gossip scouting off), separate processes where the name says so.

Dynamics-free: sim time is driven only through the stamps passed to the bus; wall-clock
timeouts are failure guards only. The inbox (one wake-up descriptor for the subscriber
callbacks) and buses sharing one session (the agents of one host process) are tested too.
"""

from __future__ import annotations

import gc
import json
import logging
import select
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from blocking import wait_event, wait_for, wait_ready

from loadshare.bridge.neighbours import Inbox, NeighbourBus, encode_state, stamp_time_rows, state_key
from loadshare.bridge.zenoh_config import session_config
from loadshare.tools.pytest_plugin import free_port_block

pytestmark = pytest.mark.integration

HERE = Path(__file__).resolve().parent
HELPER = str(HERE / "neighbour_helper.py")
GUARD_S = 60.0


def _ep(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def _spawn(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, HELPER, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def _collect(procs: list[subprocess.Popen]) -> list[dict]:
    out = []
    try:
        for p in procs:
            stdout, stderr = p.communicate(timeout=GUARD_S)
            assert p.returncode == 0, stderr[-2000:]
            out.append(json.loads(stdout.strip().splitlines()[-1]))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    return out


def _zero_drops(c: dict) -> bool:
    return all(v == 0 for k, v in c.items() if k.startswith("dropped_")) and c["wait_timeouts"] == 0


def test_path_graph_three_processes_deliver_every_stamp_in_order():
    steps, base = 200, free_port_block(3, tcp=True)
    procs = [
        _spawn("lockstep", "--id", "0", "--neighbours", "1", "--steps", str(steps), "--base-port", str(base)),
        _spawn("lockstep", "--id", "1", "--neighbours", "0,2", "--steps", str(steps), "--base-port", str(base)),
        _spawn("lockstep", "--id", "2", "--neighbours", "1", "--steps", str(steps), "--base-port", str(base)),
    ]
    res = _collect(procs)
    for r, degree in zip(res, (1, 2, 1), strict=False):
        assert r["ready"], r
        assert r["n_errors"] == 0, r["errors"]
        # every message (steps + the closing one) of every neighbour, none dropped
        assert r["counters"]["received"] == (steps + 1) * degree, r["counters"]
        assert r["counters"]["published"] == steps + 1
        assert _zero_drops(r["counters"]), r["counters"]
    # gossip off: the path stays a path (Zenoh's default gossip would link 0 and 2 directly)
    assert [r["links"] for r in res] == [1, 2, 1]


def test_router_two_client_processes_meet(tmp_path):
    port = free_port_block(1, tcp=True)
    events = tmp_path / "router.events.jsonl"
    router = subprocess.Popen([sys.executable, "-m", "loadshare.tools.zenoh_router", "--listen", _ep(port),
                               "--events", str(events)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        assert wait_event(events, "listening", 30, router)["listen"] == [_ep(port)]
        steps = 100
        procs = [
            _spawn("lockstep", "--id", "0", "--neighbours", "1", "--n", "2", "--steps", str(steps),
                   "--connect", _ep(port), "--swarm", "routed"),
            _spawn("lockstep", "--id", "1", "--neighbours", "0", "--n", "2", "--steps", str(steps),
                   "--connect", _ep(port), "--swarm", "routed"),
        ]
        res = _collect(procs)
        for r in res:
            assert r["ready"] and r["n_errors"] == 0, r
            assert r["counters"]["received"] == steps + 1, r["counters"]
            assert _zero_drops(r["counters"]), r["counters"]
            assert r["links"] == 1  # the router only
    finally:
        router.terminate()
        try:
            assert router.wait(timeout=10) == 0
        finally:
            if router.poll() is None:
                router.kill()


def _pair(base: int, staleness_s: float = 0.5):
    a = NeighbourBus("stale", 0, [1], [0, 1], staleness_s=staleness_s,
                     config=session_config(listen=[_ep(base)], connect=[_ep(base + 1)]))
    b = NeighbourBus("stale", 1, [0], [0, 1], staleness_s=staleness_s,
                     config=session_config(listen=[_ep(base + 1)], connect=[_ep(base)]))
    return a, b


def test_stale_neighbour_drops_out_and_recovers(caplog):
    a, b = _pair(free_port_block(2, tcp=True))
    with a, b:
        assert wait_ready(a, 20) and wait_ready(b, 20)
        caplog.set_level(logging.INFO, logger="loadshare.bridge.neighbours")
        for k in range(101):  # b publishes stamps 0..1000 ms, then goes silent
            b.publish(k, 10 * k, np.array([1.0, 2.0, float(k)]))
            got = wait_for(a, 10 * k, 10.0)
            assert got[1].time_boot_ms == 10 * k
            assert set(a.fresh(10 * k)) == {1}
        assert set(a.fresh(1500)) == {1}  # age 500 ms == bound: still fresh
        t0 = time.monotonic()
        assert wait_for(a, 1510, 10.0)[1].time_boot_ms == 1000  # already stale: not waited for
        assert time.monotonic() - t0 < 5.0
        for now in range(1510, 2001, 10):
            assert a.fresh(now) == {}
        warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
        assert len(warnings) == 1 and "neighbour 1 stale" in warnings[0].getMessage()
        assert a.counters["stale_edges"] == 1

        b.publish(101, 2010, np.array([1.0, 2.0, 101.0]))  # resumes
        assert wait_for(a, 2010, 10.0, skip_stale=False)[1].seq == 101
        assert set(a.fresh(2010)) == {1}
        assert set(a.fresh(2020)) == {1}
        infos = [r for r in caplog.records if r.levelno == logging.INFO and "fresh again" in r.getMessage()]
        assert len(infos) == 1
        c = a.counters
        assert (c["stale_edges"], c["recovered_edges"], c["received"]) == (1, 1, 102)


def test_never_heard_neighbour_warns_once_after_the_bound(caplog):
    a, _ = _pair(free_port_block(2, tcp=True))
    with a:  # neighbour 1 never starts
        caplog.set_level(logging.WARNING, logger="loadshare.bridge.neighbours")
        assert a.fresh(0) == {} and a.fresh(500) == {}
        assert not caplog.records
        assert a.fresh(510) == {} and a.fresh(520) == {}
        assert len(caplog.records) == 1 and "never heard" in caplog.records[0].getMessage()
        assert wait_for(a, 0, 0.2) == {}
        assert a.counters["wait_timeouts"] == 1


def test_malformed_payloads_are_dropped_and_counted():
    port = free_port_block(1, tcp=True)
    bus = NeighbourBus("raw", 1, [0, 2], range(4), staleness_s=0.5, record_receipts=True,
                       config=session_config(listen=[_ep(port)], connect=[]))
    raw_cfg = session_config(listen=[], connect=[_ep(port)])
    with bus, zenoh.open(raw_cfg) as raw:
        pub = raw.declare_publisher(state_key("raw", 0), express=True,
                                    congestion_control=zenoh.CongestionControl.BLOCK)
        pub2 = raw.declare_publisher(state_key("raw", 2), express=True,
                                     congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + 20
        while not (pub.matching_status and pub2.matching_status):
            assert time.monotonic() < deadline, "bus subscriber never matched"
            time.sleep(0.01)
        good = encode_state(0, 5, 50, [1.0, 2.0, 3.0])
        wrong_version = bytearray(good)
        wrong_version[4] = 2
        nan = bytearray(good)
        nan[16:24] = np.array([np.nan]).tobytes()
        pub.put(good)                                      # accepted
        pub.put(b"\x00garbage")                            # malformed
        pub.put(bytes(nan))                                # malformed
        pub.put(good[:40])                                 # malformed (short)
        pub.put(bytes(wrong_version))                      # bad version
        pub.put(good)                                      # duplicate seq 5
        pub.put(encode_state(0, 3, 30, [0.0, 0.0, 0.0]))   # out of order
        pub.put(encode_state(9, 6, 60, [0.0, 0.0, 0.0]))   # unknown id
        pub.put(encode_state(3, 6, 60, [0.0, 0.0, 0.0]))   # known id, not a neighbour
        pub.put(encode_state(2, 6, 60, [0.0, 0.0, 0.0]))   # neighbour 2's id on neighbour 0's key
        raw.put(state_key("raw", 3), encode_state(3, 1, 60, [9.0, 9.0, 9.0]))  # non-neighbour key
        pub.put(encode_state(0, 6, 60, [4.0, 5.0, 6.0]))   # accepted: the bus keeps delivering
        pub2.put(encode_state(2, 0, 60, [7.0, 8.0, 9.0]))  # neighbour 2: accepted
        got = wait_for(bus, 60, 20.0)
        assert got[0].seq == 6 and got[0].position_ned_m.tolist() == [4.0, 5.0, 6.0]
        assert got[2].position_ned_m.tolist() == [7.0, 8.0, 9.0]
        assert set(got) == {0, 2}
        c = bus.counters
        assert c["wait_timeouts"] == 0
        assert c["received"] == 3
        assert c["dropped_malformed"] == 3
        assert c["dropped_bad_schema_version"] == 1
        assert c["dropped_duplicate"] == 1
        assert c["dropped_out_of_order"] == 1
        assert c["dropped_unknown_id"] == 1
        assert c["dropped_not_neighbour"] == 1
        assert c["dropped_id_mismatch"] == 1
        assert set(bus.latest()) == {0, 2}
        # the benchmark record keeps the accepted messages only, in one flat array per neighbour: the collector
        # walks one object per neighbour (its referents: its type), none per message
        rows = {j: stamp_time_rows(r) for j, r in bus.receipts.items()}
        assert [s for s, _ in rows[0]] == [50, 60] and [s for s, _ in rows[2]] == [60]
        assert all(isinstance(s, int) and t > 0 for r in rows.values() for s, t in r)
        assert all(isinstance(x, type) for r in bus.receipts.values() for x in gc.get_referents(r))


def test_inbox_wakes_its_consumer_once_until_drained():
    inbox = Inbox()
    ran = []
    try:
        def producer():  # Zenoh's thread
            for k in range(3):
                inbox.post(lambda a, b, c: ran.append((a, b, c)), k, "x", None)
        t = threading.Thread(target=producer)
        t.start()
        t.join()
        assert inbox.wakeups == 1  # one descriptor write for three posts
        assert select.select([inbox], [], [], 0)[0], "the descriptor must be readable"
        assert inbox.dispatch() == 3 and ran == [(0, "x", None), (1, "x", None), (2, "x", None)]
        assert not select.select([inbox], [], [], 0)[0] and not inbox.queued
        # a post from another thread wakes a waiting consumer
        threading.Timer(0.05, inbox.post, args=(lambda a, b, c: ran.append(a), "late", None, None)).start()
        assert inbox.wait(5.0) and inbox.dispatch() == 1 and ran[-1] == "late"
        assert inbox.wakeups == 2
    finally:
        inbox.close()


def test_inbox_posts_of_the_consumer_thread_queue_without_a_wakeup():
    """A hosted agent's publish reaches its hosted neighbours in its own thread: no descriptor round trip."""
    inbox = Inbox()
    ran = []
    try:
        inbox.post(lambda a, b, c: ran.append(a), "own", None, None)
        assert inbox.queued and inbox.wakeups == 0 and not inbox.signalled
        assert not select.select([inbox], [], [], 0)[0], "an own post must not make the descriptor readable"
        assert inbox.dispatch(clear=False) == 1 and ran == ["own"]
        # a foreign post still wakes the consumer, also while own posts are queued
        inbox.post(lambda a, b, c: ran.append(a), "own2", None, None)
        t = threading.Thread(target=inbox.post, args=(lambda a, b, c: ran.append(a), "foreign", None, None))
        t.start()
        t.join()
        assert inbox.wakeups == 1 and select.select([inbox], [], [], 0)[0]
        assert inbox.dispatch(clear=False) == 2 and ran[-2:] == ["own2", "foreign"]
        assert select.select([inbox], [], [], 0)[0], "clear=False leaves the foreign write for the wake-up's dispatch"
        assert inbox.dispatch() == 0
        assert not select.select([inbox], [], [], 0)[0] and not inbox.signalled
    finally:
        inbox.close()


def test_buses_sharing_one_session_each_receive_their_own_neighbours_only():
    """Three agents of one process (path 0-1-2) on one session: one inbox, no network in between."""
    port = free_port_block(1, tcp=True)
    session = zenoh.open(session_config(listen=[_ep(port)], connect=[]))
    inbox = Inbox()
    buses = [NeighbourBus("host", i, nb, range(3), session=session, inbox=inbox, staleness_s=0.5)
             for i, nb in ((0, [1]), (1, [0, 2]), (2, [1]))]
    try:
        for b in buses:
            b.open()
        deadline = time.monotonic() + 10
        while not all(b.ready() for b in buses):  # local liveliness tokens
            assert time.monotonic() < deadline, [b.missing() for b in buses]
            inbox.wait(0.1)
        inbox.dispatch()
        inbox.touched.clear()
        for b in buses:
            b.changed = False
        assert buses[0].pending(10) == {1: 10} and buses[1].pending(10) == {0: 10, 2: 10}
        buses[2].publish(1, 10, np.array([2.0, 0.0, 0.0]))
        # delivered to bus 1's subscriber only (0 does not subscribe to 2's key), queued, not decoded yet
        assert inbox.queued and buses[1].counters["received"] == 0
        inbox.dispatch()
        assert inbox.touched == [buses[1]] and buses[1].changed and not buses[0].changed
        assert buses[1].still_pending({0: 10, 2: 10}, 10) == {0: 10}
        buses[0].publish(1, 10, np.array([0.0, 0.0, 0.0]))
        assert buses[1].still_pending({0: 10}, 10) == {}  # still_pending applies what was queued
        got = buses[1].pick(10)
        assert {j: st.position_ned_m.tolist() for j, st in got.items()} == {0: [0, 0, 0], 2: [2, 0, 0]}
        assert buses[0].latest() == {} and buses[2].latest() == {}  # 1 has not published
        assert [b.counters["received"] for b in buses] == [0, 2, 0]
        assert all(v == 0 for b in buses for k, v in b.counters.items() if k.startswith("dropped_"))
        # the blocking helper works on the shared inbox too
        buses[1].publish(1, 10, np.array([1.0, 0.0, 0.0]))
        assert wait_for(buses[0], 10, 5.0)[1].seq == 1 and wait_for(buses[2], 10, 5.0)[1].seq == 1
    finally:
        for b in buses:
            b.close()
        session.close()
        inbox.close()


def _until(bus: NeighbourBus, what, timeout_s: float) -> None:
    """Drain ``bus``'s inbox until ``what()`` holds (failure guard ``timeout_s``)."""
    deadline = time.monotonic() + timeout_s
    while not what():
        assert time.monotonic() < deadline, f"gave up after {timeout_s:g} s; missing {bus.missing()}"
        bus.inbox.wait(0.05)


@pytest.mark.parametrize("clock", ["wall", "sim"])
def test_a_wait_does_not_wait_for_a_neighbour_whose_liveliness_token_is_gone_in_real_time(clock):
    """Path 0 - 1 - 2, three sessions on loopback: agent 2 ends (its bus closes, its token goes). Real time
    (bus clock 'wall'): agent 1 no longer waits for it, neither in a wait under way nor in the next ones,
    and counts it; its token back, 2 is waited for again. Lockstep (clock 'sim') keeps waiting for it."""
    base = free_port_block(3, tcp=True)
    b0 = NeighbourBus("gone", 0, [1], range(3), staleness_s=0.5,
                      config=session_config(listen=[_ep(base)], connect=[]))
    b1 = NeighbourBus("gone", 1, [0, 2], range(3), staleness_s=0.5, clock=clock,
                      config=session_config(listen=[_ep(base + 1)], connect=[_ep(base), _ep(base + 2)]))

    def agent2() -> NeighbourBus:
        return NeighbourBus("gone", 2, [1], range(3), staleness_s=0.5,
                            config=session_config(listen=[_ep(base + 2)], connect=[]))

    b2 = agent2()
    with b0, b1:
        b2.open()
        try:
            assert wait_ready(b1, 20), b1.missing()
            b0.publish(0, 0, np.zeros(3))
            b2.publish(0, 0, np.zeros(3))
            assert set(wait_for(b1, 0, 10.0)) == {0, 2}
            left = b1.pending(20)
            assert left == {0: 20, 2: 20}, "both alive: both waited for"
            b0.publish(1, 20, np.zeros(3))
            _until(b1, lambda: b1.still_pending(left, 20) != {0: 20, 2: 20}, 10.0)
            b2.close()  # agent 2 ends in the middle of the wait for stamp 20
            _until(b1, lambda: b1.missing() == [2], 20.0)
            if clock == "sim":
                assert b1.still_pending(left, 20) == {2: 20}, "lockstep waits for the stamp"
                assert b1.pending(40) == {0: 40, 2: 40}
                assert b1.counters["wait_skipped_gone"] == 0
                return
            assert b1.still_pending(left, 20) == {}, "a wait under way ends when the token goes"
            assert b1.counters["wait_skipped_gone"] == 1
            t0 = time.monotonic()
            b0.publish(2, 40, np.zeros(3))
            got = wait_for(b1, 40, 10.0)
            assert time.monotonic() - t0 < 5.0 and got[0].time_boot_ms == 40 and got[2].time_boot_ms == 0
            c = b1.counters
            assert (c["wait_skipped_gone"], c["wait_timeouts"]) == (2, 0), c
            b2 = agent2().open()  # agent 2 back (a restarted agent): waited for again
            _until(b1, b1.ready, 20.0)
            assert b1.pending(60, skip_stale=False) == {0: 60, 2: 60}  # (its last message is stale by now)
            assert b1.counters["wait_skipped_gone"] == 2
        finally:
            b2.close()
