"""Reports of finished runs: ``loadshare summary DIR``, ``loadshare plot DIR``, ``report.md``.

A run directory holds ``scenario.toml`` (a copy of the scenario file),
``summary.json`` (metrics, with ``overrides`` applied on top of the file) and
``truth.csv``; everything here is re-derived from those.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
from pathlib import Path
from typing import Any

from loadshare.bridge.errors import UserError
from loadshare.bridge.records import load_truth
from loadshare.bridge.scenario import Scenario, load_scenario
from loadshare.tools.limits import limits_table
from loadshare.tools.metrics import METRIC_KEYS
from loadshare.tools.plots import render_all
from loadshare.tools.stalls import TIMER_PERIOD_S, lateness_text

__all__ = [
    "metrics_table",
    "format_value",
    "save_scenario",
    "load_run_scenario",
    "write_report",
    "deadlines_table",
    "add_plot_arguments",
    "run_plot",
    "add_summary_arguments",
    "run_summary",
]

_UNITS = {
    "max_abs_omega_y": "rad/s", "omega_track_10pct_s": "s", "attitude_settle_s": "s",
    "formation_settle_s": "s", "formation_error_final_m": "m", "centroid_to_com_final_m": "m",
    "max_abs_omega_z": "rad/s", "max_am_speed_mps": "m/s", "converged": "",
}


def format_value(v: Any) -> str:
    """A metric value for a table: 4 significant digits, None → 'never', bools → yes/no."""
    if v is None:
        return "never"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def metrics_table(summary: dict[str, Any], reference: dict[str, Any] | None = None, markdown: bool = False) -> str:
    """The metrics of a summary as a table, next to the paper's and (optionally) the reference's."""
    paper = summary.get("paper", {}) or {}
    cols = ["metric", "unit", "this run"] + (["reference"] if reference else []) + ["paper"]
    rows = []
    for k in METRIC_KEYS:
        row = [k, _UNITS[k], format_value(summary.get(k))]
        if reference:
            row.append(format_value(reference.get(k)))
        row.append(format_value(paper[k]) if k in paper else "–")
        rows.append(row)
    if markdown:
        lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        return "\n".join(lines)
    widths = [max(len(str(x)) for x in col) for col in zip(cols, *rows, strict=False)]
    fmt = "  ".join(f"{{:<{w}}}" for w in widths)
    head = f"{summary.get('scenario', '?')} (n = {summary.get('n', '?')}, {summary.get('mode', '?')}, {format_value(summary.get('duration_s'))} s)"
    return "\n".join([head, fmt.format(*cols)] + [fmt.format(*r) for r in rows])


def save_scenario(out: Path, sc: Scenario) -> None:
    """Copy the scenario file into a run directory (as ``scenario.toml``)."""
    if sc.source:
        shutil.copyfile(sc.source, out / "scenario.toml")


def load_run_scenario(run_dir: Path) -> tuple[Scenario, dict[str, Any]]:
    """The effective scenario and the summary of a finished run directory."""
    summary_path = run_dir / "summary.json"
    if not summary_path.is_file() or not (run_dir / "scenario.toml").is_file():
        raise UserError(f"{run_dir} is not a run directory (needs summary.json and scenario.toml)")
    try:
        summary = json.loads(summary_path.read_text())
    except json.JSONDecodeError as exc:
        raise UserError(f"{summary_path} is not valid JSON: {exc}") from None
    sc = load_scenario(run_dir / "scenario.toml")
    ov = summary.get("overrides", {}) or {}
    if "n" in ov:
        sc = sc.with_n(int(ov["n"]))
    if "duration_s" in ov:
        sc = dataclasses.replace(sc, duration_s=float(ov["duration_s"]))
    return sc, summary


def write_report(run_dir: Path, summary: dict[str, Any], reference: dict[str, Any] | None = None,
                 figures: bool = True) -> Path:
    """``report.md``: the metrics next to the paper's and the reference's, with the figures (``figures``: they were
    rendered, ``states.png`` and ``trajectories.png`` beside it)."""
    lines = [f"# {summary.get('scenario')} — {summary.get('mode')} run", ""]
    lines.append(metrics_table(summary, reference, markdown=True))
    lines.append("")
    fid = summary.get("realtime_fidelity")
    if fid:
        if fid.get("within_bounds"):
            lines += ["Real time matches the in-process reference within real time's bounds "
                      f"(metrics within {fid['bounds']['relative']:.0%}, max |Δq| ≤ {fid['bounds']['max_abs_dq']:g}, "
                      "no steady attitude offset).", ""]
        else:
            lines += ["**Warning: this real-time run deviates from the in-process reference beyond real time's "
                      "bounds** — read its metrics with the deadlines and machine stalls below:", ""]
            lines += [f"- {p}" for p in fid.get("problems", [])]
            lines.append("")
    dev = summary.get("deviation_from_reference")
    if dev:
        lines += ["## Deviation from the in-process reference", ""]
        lines += [f"- {k}: {format_value(v)}" for k, v in dev.items()]
        lines.append("")
    lines += deadlines_table(summary)
    extra = {k: summary[k] for k in ("mode", "wall_s", "realtime_factor", "startup_s", "agent_hosts", "agents_per_host",
                                     "interrupted") if k in summary}
    if extra:
        lines += ["## Run", ""] + [f"- {k}: {format_value(v)}" for k, v in extra.items()] + [""]
    if summary.get("limits"):
        lines += limits_table(summary["limits"])
    if figures:
        lines += ["## Figures", "", "![state evolution](states.png)", "", "![AM trajectories](trajectories.png)", ""]
    path = run_dir / "report.md"
    path.write_text("\n".join(lines))
    return path


def deadlines_table(summary: dict[str, Any]) -> list[str]:
    """report.md lines: missed deadlines per window and vehicle next to the machine-stall probe of the run."""
    dl = summary.get("deadlines")
    if not dl:
        return []
    probe = summary.get("stall_probe") or {}
    period = probe.get("period_s", TIMER_PERIOD_S)
    lines = ["## Deadlines and machine stalls", "",
             "A deadline: a vehicle's setpoint answering a sample must arrive before the next sample goes out. "
             "Start-up: some but not every vehicle's client controls; steady state: every one does, to the end. "
             f"Machine stalls: a lone process beside the swarm waking every {1e3 * period:g} ms "
             "(as `loadshare bench` probes them).", "",
             "| window | missed / deadlines | missed fraction | missed per vehicle | stall probe: lateness p50 / p99 / "
             "p99.9 / max [ms] (wake-ups later than …) | probe wall [s] |",
             "|---|---|---|---|---|---|"]
    for key, name in (("startup", "start-up"), ("steady", "steady state")):
        w = dl.get(key) or {}
        frac = w.get("missed_fraction")
        p = probe.get(key)
        lines.append(f"| {name} | {w.get('missed', '–')} / {w.get('deadlines', '–')} | "
                     f"{'–' if frac is None else f'{frac:.2%}'} | {w.get('missed_per_vehicle', '–')} | "
                     f"{lateness_text(p) if p else '–'} | {format_value(p.get('wall_s')) if p else '–'} |")
    lines.append("")
    return lines


def add_plot_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``loadshare plot``."""
    p.add_argument("run_dir", help="directory of a finished run")


def run_plot(args: argparse.Namespace) -> int:
    """Re-render the figures of a run from its truth.csv."""

    run_dir = Path(args.run_dir)
    sc, _ = load_run_scenario(run_dir)
    try:
        tr = load_truth(run_dir / "truth.csv")
    except (OSError, ValueError) as exc:
        raise UserError(f"cannot read {run_dir / 'truth.csv'}: {exc}") from None
    if len(tr.t) < 2:
        raise UserError(f"{run_dir / 'truth.csv'} has fewer than two samples")
    for p in render_all(tr, sc, run_dir):
        print(f"wrote {p}")
    return 0


def add_summary_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``loadshare summary``."""
    p.add_argument("run_dir", help="directory of a finished run")


def run_summary(args: argparse.Namespace) -> int:
    """Print the metrics table of a run."""
    _, summary = load_run_scenario(Path(args.run_dir))
    print(metrics_table(summary, summary.get("reference_metrics")))
    return 0
