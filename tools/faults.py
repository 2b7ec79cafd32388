"""``loadshare run`` fault glue: agent kill/restart, recovery figures; and the loss/latency sweep tool.

* :class:`FaultDirector` kills agent ``faults.kill_agent`` (alone in its process) with SIGKILL
  when the plant's truth reaches ``faults.kill_at_s`` and starts it again at
  ``faults.restart_at_s`` (sim time seen in truth.csv). The restarted agent rediscovers its
  vehicle, runs its lifecycle (offboard/guided) and rejoins; it ends with the others at the gate + the
  scenario's duration (the plant's ``LS_RELEASE`` before every HEARTBEAT gives it the gate). Its return is read from the plant's ``mode`` events.
* :func:`recovery_time`: sim seconds from a time until the max formation error and the attitude
  error are below thresholds for good.
* ``python -m loadshare.tools.faults sweep SCENARIO ...``: ``loadshare run`` over a grid of Zenoh
  loss and latency values; prints a Markdown table (and writes a plot with ``--plot``).
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from loadshare.tools.metrics import attitude_errors, edge_errors
from loadshare.tools.procs import Overrides, RunOptions, run_command

__all__ = ["FaultDirector", "recovery_time", "FORMATION_THRESHOLD_M", "ATTITUDE_THRESHOLD_RAD", "main"]

FORMATION_THRESHOLD_M = 0.01
"""Recovery threshold of the max edge (formation) error [m]."""
ATTITUDE_THRESHOLD_RAD = 0.01
"""Recovery threshold of the attitude error angle [rad]."""


def recovery_time(tr, sc, t_from: float, formation_m: float = FORMATION_THRESHOLD_M,
                  attitude_rad: float = ATTITUDE_THRESHOLD_RAD) -> float | None:
    """Sim seconds from ``t_from`` until both errors stay below the thresholds to the end (None: never)."""
    theta = attitude_errors(tr, sc)
    emax = np.linalg.norm(edge_errors(tr, sc), axis=2).max(axis=1)
    ok = (theta <= attitude_rad) & (emax <= formation_m)
    after = tr.t >= t_from - 1e-9
    idx = np.nonzero(after)[0]
    if idx.size == 0 or not ok[-1]:
        return None
    bad = idx[~ok[idx]]
    first_ok = idx[0] if bad.size == 0 else bad[-1] + 1
    return float(tr.t[first_ok] - t_from)


def _outage_errors(tr, sc, t_kill: float, t_back: float) -> dict[str, float]:
    """Largest formation / attitude errors between the kill and the return, and after the return."""
    theta = attitude_errors(tr, sc)
    emax = np.linalg.norm(edge_errors(tr, sc), axis=2).max(axis=1)
    out = {}
    for name, sel in (("outage", (tr.t >= t_kill) & (tr.t < t_back)), ("after_rejoin", tr.t >= t_back)):
        if sel.any():
            out[f"max_formation_error_{name}_m"] = float(emax[sel].max())
            out[f"max_attitude_error_{name}_rad"] = float(theta[sel].max())
    return out


class FaultDirector:
    """Kill / restart of one agent during ``loadshare run`` (see the module notes).

    The agent runs alone in its agent host process (``loadshare run`` keeps it out of the
    shared hosts), so the kill takes nothing else down; the restart starts the same
    process again as ``<name>-restart`` with its own log and events file.

    Parameters
    ----------
    swarm : loadshare.tools.run.Swarm
        The running swarm (its ``host_of``, ``spawn_agents``, ``agents`` and ``retired`` are used).
    """

    def __init__(self, swarm):
        self.swarm = swarm
        self.f = swarm.sc.faults
        self.killed = None
        """The agent host process that was killed (None before)."""
        self.restarted = None
        """The process started in its place (None before)."""
        self.events: dict[str, float] = {}

    @property
    def active(self) -> bool:
        return self.f.kill_agent >= 0

    def poll(self, t: float | None) -> None:
        """Act on the latest sim time ``t`` [s] of the truth."""
        if not self.active or t is None:
            return
        sw = self.swarm
        if self.killed is None and t >= self.f.kill_at_s:
            child = sw.host_of(self.f.kill_agent)
            if child.proc.poll() is None:
                child.proc.send_signal(signal.SIGKILL)
                child.proc.wait()
            self.killed = child
            sw.agents.remove(child)  # its exit status -9 is the fault, not a failure
            sw.retired.append(child)
            self.events["killed_at_s"] = t
        elif self.killed is not None and self.restarted is None and 0 <= self.f.restart_at_s <= t:
            self.restarted = sw.spawn_agents(f"{self.killed.name}-restart", self.killed.agents)
            sw.agents.append(self.restarted)
            self.events["restarted_at_s"] = t

    def summary(self, tr, sc, mode_events: list[dict[str, Any]]) -> dict[str, Any]:
        """``faults`` entry of summary.json: kill/restart times, rejoin, recovery time.

        ``mode_events`` are the plant's ``mode`` events ({vehicle, t, mode}).
        """
        out: dict[str, Any] = {"agent": self.f.kill_agent, **self.events}
        t0 = self.events.get("restarted_at_s")
        back = [float(e["t"]) for e in mode_events
                if t0 is not None and e.get("vehicle") == self.f.kill_agent and e.get("mode") in ("OFFBOARD", "GUIDED")
                and float(e.get("t", -1.0)) >= t0 - 1e-9]
        if back:
            # sim time keeps running while the new process starts (the plant stops waiting for a
            # silent vehicle), so recovery is counted from the vehicle's return to offboard/guided
            out["rejoined_at_s"] = min(back)
            if tr is not None:
                out.update(_outage_errors(tr, sc, self.events.get("killed_at_s", 0.0), min(back)))
                out["recovery_s"] = recovery_time(tr, sc, min(back))
                out["recovery_thresholds"] = {"formation_m": FORMATION_THRESHOLD_M, "attitude_rad": ATTITUDE_THRESHOLD_RAD}
        return out


# ---------------------------------------------------------------------- sweep


def _sweep(args: argparse.Namespace) -> int:
    rows = []
    out_root = Path(args.out)
    out_root.mkdir(parents=True, exist_ok=True)
    for loss in args.loss:
        for lat in args.latency_ms:
            out = out_root / f"loss{loss:g}-lat{lat:g}"
            t0 = time.monotonic()
            faults = (f"zenoh_loss_pct={loss}", f"zenoh_latency_s={lat / 1000.0}")
            argv = run_command(RunOptions(args.scenario, out, overrides=Overrides(
                n=args.n or None, duration_s=args.duration, faults=faults)))
            proc = subprocess.run(argv, capture_output=True, text=True)
            wall = time.monotonic() - t0
            try:
                s = json.loads((out / "summary.json").read_text())
            except (OSError, ValueError):
                s = {}
            rows.append({"loss_pct": loss, "latency_ms": lat, "exit": proc.returncode, "wall_s": round(wall, 1),
                         "converged": s.get("converged"), "attitude_settle_s": s.get("attitude_settle_s"),
                         "formation_error_final_m": s.get("formation_error_final_m"),
                         "centroid_to_com_final_m": s.get("centroid_to_com_final_m")})
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    (out_root / "sweep.json").write_text(json.dumps(rows, indent=2) + "\n")
    lines = ["| loss % | latency ms | converged | attitude settle s | final formation err m | centroid err m |",
             "|---|---|---|---|---|---|"]

    def fmt(v):
        return "–" if v is None else (f"{v:.3g}" if isinstance(v, float) else str(v))

    for r in rows:
        lines.append(f"| {r['loss_pct']:g} | {r['latency_ms']:g} | {fmt(r['converged'])} | {fmt(r['attitude_settle_s'])} "
                     f"| {fmt(r['formation_error_final_m'])} | {fmt(r['centroid_to_com_final_m'])} |")
    print("\n".join(lines))
    if args.plot:
        from loadshare.tools.plots import pyplot  # noqa: PLC0415 - matplotlib only for the figure

        fig, ax = pyplot().subplots(figsize=(6, 4))
        for lat in args.latency_ms:
            pts = [(r["loss_pct"], r["formation_error_final_m"]) for r in rows
                   if r["latency_ms"] == lat and r["formation_error_final_m"] is not None]
            if pts:
                ax.semilogy(*zip(*pts, strict=False), marker="o", label=f"{lat:g} ms")
        ax.set_xlabel("Zenoh loss [%]")
        ax.set_ylabel("final max formation error [m]")
        ax.legend(title="latency")
        ax.grid(True, which="both", alpha=0.3)
        fig.tight_layout()
        fig.savefig(args.plot, dpi=100)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m loadshare.tools.faults sweep SCENARIO --loss 0 10 ... --latency-ms 0 20 ...``."""
    p = argparse.ArgumentParser(prog="python -m loadshare.tools.faults")
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("sweep", help="loadshare run over a grid of Zenoh loss and latency")
    s.add_argument("scenario")
    s.add_argument("--loss", type=float, nargs="+", default=[0, 10, 30, 50, 70, 90])
    s.add_argument("--latency-ms", type=float, nargs="+", default=[0, 20, 100])
    s.add_argument("--duration", type=float, default=10.0)
    s.add_argument("--n", type=int, default=None)
    s.add_argument("--out", default="runs/sweep")
    s.add_argument("--plot", default=None, metavar="PNG")
    args = p.parse_args(argv)
    return _sweep(args)


if __name__ == "__main__":
    sys.exit(main())
