"""``loadshare run``'s soak figures: memory of every process over time, and what was lost.

A long run (``loadshare run … --realtime --duration 3600``) must keep every process's resident
memory flat and lose nothing that no injected fault explains. :class:`MemorySampler` reads
``VmRSS`` of each process from ``/proc/<pid>/status`` from outside (what ``ps`` shows), at most
``max_samples`` per process: when the series is full every other sample is dropped and the
period doubles, so an hour or a day keeps the same few hundred points. :func:`soak_summary`
builds the ``soak`` key of ``summary.json`` and :func:`report_lines` its section of
``report.md``:

* ``memory`` — per process: samples ``[[wall s since the start gate, kB], …]``, ``rss_kb_first`` /
  ``rss_kb_last`` after the warm-up (the first ``WARMUP_FRACTION`` of the span sampled after the
  start gate, at least ``WARMUP_MIN_S``), ``growth_kb_per_h`` (least-squares slope over the samples after the warm-up);
* ``truth`` — rows of ``truth.csv`` against the steps the plant was due (``plant_stats.json``
  ``steps`` + 1: the initial state is row 0);
* ``setpoints`` — per vehicle: the answers (SET_POSITION_TARGET_LOCAL_NED stamped with a sample's
  time_boot_ms) sent by its agents (``link_tx_setpoints`` less ``link_tx_setpoints_streamed``, a
  restarted agent's included) against those that reached the plant (the plant's ``setpoints_received``
  less ``setpoints_streamed_received``): ``lost``; the stream setpoints (``NOT_A_SAMPLE_MS``) sent and
  received apart (``streamed``: one sent as the plant closes is never read, see :func:`_setpoints`); and
  the datagrams a configured link cut dropped;
* ``neighbours`` — per agent: messages its graph neighbours published while its liveliness token
  was visible to them (``bus_edges.sent_while_alive``) against what its bus accepted from them
  (``received_from``), and how many of the difference the injected Zenoh faults and the bus's
  own checks account for (``explained``); ``unexplained`` is the rest.

Deadline misses against the machine-stall probe are reported by the deadline section of the run
summary (not here).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from loadshare.tools.bench import parse_proc_status

__all__ = ["MemorySampler", "soak_summary", "report_lines", "growth_kb_per_h", "WARMUP_FRACTION", "WARMUP_MIN_S"]

WARMUP_FRACTION = 0.2
"""Share of the sampled span [1] left out of the growth fit (imports, first allocations, caches)."""
WARMUP_MIN_S = 5.0
"""... and at least this much of it [s wall]."""


class MemorySampler:
    """Resident memory of named processes over time, a bounded series each.

    Parameters
    ----------
    period_s : float
        First sampling period [s wall]; doubles whenever a series is full.
    max_samples : int
        Most samples kept per process (even, ≥ 4).
    """

    def __init__(self, period_s: float = 1.0, max_samples: int = 512):
        if max_samples < 4 or max_samples % 2:
            raise ValueError("max_samples must be even and >= 4")
        self.period_s = float(period_s)
        self.max_samples = int(max_samples)
        self._data: dict[str, np.ndarray] = {}
        """name -> (max_samples, 2) array of (time.monotonic(), VmRSS kB), allocated once."""
        self._len: dict[str, int] = {}
        self._next = 0.0

    @property
    def series(self) -> dict[str, list[tuple[float, int]]]:
        """name -> [(time.monotonic(), VmRSS kB)], oldest first."""
        return {name: [(float(t), int(kb)) for t, kb in a[:self._len[name]]] for name, a in self._data.items()}

    def poll(self, procs: dict[str, int], now: float | None = None) -> None:
        """Sample every process ``name -> pid`` that is due (a process that ended is skipped)."""
        now = time.monotonic() if now is None else now
        if now < self._next:
            return
        self._next = now + self.period_s
        for name, pid in procs.items():
            try:
                kb = parse_proc_status(Path(f"/proc/{pid}/status").read_text())
            except OSError:
                continue
            if kb <= 0:  # a zombie has no VmRSS
                continue
            a = self._data.get(name)
            if a is None:
                a = self._data[name] = np.zeros((self.max_samples, 2))
                self._len[name] = 0
            a[self._len[name]] = (now, kb)
            self._len[name] += 1
        if any(k == self.max_samples for k in self._len.values()):
            # every series keeps its first and every other sample (same span, half the points), once per poll
            for name, a in self._data.items():
                k = self._len[name]
                half = a[:k:2].copy()
                a[:len(half)] = half
                self._len[name] = len(half)
            self.period_s *= 2.0


def growth_kb_per_h(samples: list[tuple[float, int]], start: float | None = None) -> dict[str, Any]:
    """Growth of one series after the warm-up: slope [kB/h] of a least-squares line, first and last [kB].

    The warm-up counts from ``start`` (the start gate, same clock as the samples) when given and
    later than the first sample: the agents allocate their control state when the gate opens, so
    a warm-up that began before the gate could end while they still did.
    """
    if len(samples) < 3:
        return {"growth_kb_per_h": None, "rss_kb_first": None, "rss_kb_last": None, "fit_span_s": 0.0}
    t = np.array([s[0] for s in samples], dtype=float)
    kb = np.array([s[1] for s in samples], dtype=float)
    begin = t[0] if start is None else max(t[0], start)
    warm = begin + max(WARMUP_MIN_S, WARMUP_FRACTION * (t[-1] - begin))
    keep = t >= warm
    if keep.sum() < 3:
        return {"growth_kb_per_h": None, "rss_kb_first": int(kb[-1]), "rss_kb_last": int(kb[-1]), "fit_span_s": 0.0}
    slope = np.polyfit(t[keep], kb[keep], 1)[0]  # kB per s
    return {"growth_kb_per_h": float(slope * 3600.0), "rss_kb_first": int(kb[keep][0]), "rss_kb_last": int(kb[-1]),
            "rss_kb_max": int(kb.max()), "fit_span_s": float(t[keep][-1] - t[keep][0])}


def _memory(sampler: MemorySampler, t0: float) -> dict[str, Any]:
    out = {}
    for name, s in sampler.series.items():
        out[name] = {**growth_kb_per_h(s, start=t0), "samples": [[round(t - t0, 2), kb] for t, kb in s]}
    return out


def _setpoints(vehicles: dict[str, dict[str, int]], agents: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """Per vehicle: the answers (setpoints stamped with a sample's time_boot_ms) sent against received, which
    must match, and the stream setpoints (``NOT_A_SAMPLE_MS``: lifecycle streams, keepalives) apart.

    A stream setpoint has no end the plant knows of: PX4's agent streams zero velocity until it sees its
    end-state mode, the plant closes as the last vehicle leaves OFFBOARD, so one sent in that window is never
    read (the plant's own end, not a loss). No answer can be in flight then: the agents answer no sample
    after the experiment's last step and the plant lingers until every vehicle left, so a lost answer is lost.
    """
    def total(v: str, key: str) -> int:
        return sum(int(s.get(key, 0)) for s in agents.get(v, []))

    out = {}
    for v, counters in sorted(vehicles.items(), key=lambda kv: int(kv[0])):
        streamed = total(v, "link_tx_setpoints_streamed")
        got_streamed = int(counters.get("setpoints_streamed_received", 0))
        sent = total(v, "link_tx_setpoints") - streamed
        got = int(counters.get("setpoints_received", 0)) - got_streamed
        out[v] = {"sent": sent, "received": got, "lost": sent - got,
                  "streamed": {"sent": streamed, "received": got_streamed},
                  "fault_cut_datagrams": int(counters.get("fault_cut_rx", 0))}
    return out


_BUS_DROPS = ("bus_fault_dropped", "bus_fault_partitioned", "bus_dropped_malformed", "bus_dropped_bad_schema_version",
              "bus_dropped_unknown_id", "bus_dropped_not_neighbour", "bus_dropped_id_mismatch", "bus_dropped_duplicate",
              "bus_dropped_out_of_order")


def _neighbours(agents: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """Per agent i: Σ_j sent_while_alive_j[i] against Σ_j received_from_i[j] (every process of an agent summed)."""
    def edges(i: str, key: str) -> dict[str, int]:
        tot: dict[str, int] = {}
        for s in agents.get(i, []):
            for j, n in ((s.get("bus_edges") or {}).get(key) or {}).items():
                tot[j] = tot.get(j, 0) + int(n)
        return tot

    out = {}
    for i in sorted(agents, key=int):
        received = edges(i, "received_from")
        if not received:
            continue
        sent = {j: edges(j, "sent_while_alive").get(i, 0) for j in received}
        lost = sum(sent.values()) - sum(received.values())
        explained = sum(int(s.get(k, 0)) for s in agents[i] for k in _BUS_DROPS)
        out[i] = {"sent_to_it": sum(sent.values()), "received": sum(received.values()), "lost": lost,
                  "explained": explained, "unexplained": max(0, lost - explained),
                  "per_neighbour": {j: {"sent": sent[j], "received": received[j]} for j in sorted(received, key=int)}}
    return out


def soak_summary(sampler: MemorySampler, t0: float, truth_rows: int | None, plant_stats: dict[str, Any] | None,
                 vehicles: dict[str, dict[str, int]], agent_summaries: list[dict[str, Any]]) -> dict[str, Any]:
    """The ``soak`` key of summary.json (see the module notes).

    Parameters
    ----------
    sampler : MemorySampler
        The run's memory series.
    t0 : float
        ``time.monotonic()`` the sample times are counted from (the start gate).
    truth_rows : int or None
        Data rows of truth.csv.
    plant_stats : dict or None
        ``plant_stats.json``.
    vehicles : dict
        summary.json ``vehicles`` (the plant's counters per vehicle).
    agent_summaries : list of dict
        Every agent ``summary`` event of the run (a restarted agent has several).
    """
    by_agent: dict[str, list[dict[str, Any]]] = {}
    for e in agent_summaries:
        if "agent" in e:
            by_agent.setdefault(str(e["agent"]), []).append(e)
    steps = None if plant_stats is None else plant_stats.get("steps")
    due = None if steps is None else int(steps) + 1
    return {
        "memory": _memory(sampler, t0),
        "truth": {"rows": truth_rows, "steps_due": due,
                  "missing": None if truth_rows is None or due is None else due - truth_rows},
        "setpoints": _setpoints(vehicles, by_agent),
        "neighbours": _neighbours(by_agent),
        "deadlines": "see the deadline section",
    }


def report_lines(soak: dict[str, Any]) -> list[str]:
    """The soak section of report.md."""
    lines = ["", "## Soak: memory and losses", "",
             "| process | RSS after warm-up [MB] | RSS last [MB] | growth [kB/h] | fit span [s] |", "|---|---|---|---|---|"]
    for name, m in soak["memory"].items():
        def mb(x):
            return "–" if x is None else f"{x / 1024:.1f}"
        g = m.get("growth_kb_per_h")
        lines.append(f"| {name} | {mb(m.get('rss_kb_first'))} | {mb(m.get('rss_kb_last'))} | "
                     f"{'–' if g is None else f'{g:.0f}'} | {m.get('fit_span_s', 0):.0f} |")
    tr = soak["truth"]
    lines += ["", f"truth.csv rows {tr['rows']} of {tr['steps_due']} due (missing {tr['missing']})."]
    sp = soak["setpoints"]
    if sp:
        sent = sum(v["sent"] for v in sp.values())
        got = sum(v["received"] for v in sp.values())
        cut = sum(v["fault_cut_datagrams"] for v in sp.values())
        streamed = sum(v["streamed"]["sent"] for v in sp.values())
        streamed_got = sum(v["streamed"]["received"] for v in sp.values())
        lines.append(f"Answer setpoints sent {sent}, received by the plant {got} (lost {sent - got}; datagrams dropped "
                     f"by a configured link cut {cut}); stream setpoints (lifecycle, keepalives) sent {streamed}, "
                     f"received {streamed_got} (the plant closes while the last ones stream).")
    nb = soak["neighbours"]
    if nb:
        lines += ["", "| agent | neighbour msgs sent to it | received | lost | explained by faults/checks | unexplained |",
                  "|---|---|---|---|---|---|"]
        for i, r in nb.items():
            lines.append(f"| {i} | {r['sent_to_it']} | {r['received']} | {r['lost']} | {r['explained']} | {r['unexplained']} |")
    lines += ["", "Deadline misses against the machine-stall probe: see the deadline section."]
    return lines
