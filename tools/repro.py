"""Tables of docs/paper-reproduction.md: ``python -m loadshare.tools.repro [--quick]``.

Every number in that document comes from this script (in-process reference runs
and the linearizations of :mod:`loadshare.tools.analysis`), so it can be checked.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

from loadshare.bridge.scenario import Scenario, load_scenario
from loadshare.tools import analysis
from loadshare.tools.metrics import summarize
from loadshare.tools.reference import run_reference
from loadshare.tools.report import format_value as _fmt

ROOT = Path(__file__).resolve().parent.parent
KEYS = ("max_abs_omega_y", "omega_track_10pct_s", "attitude_settle_s", "formation_settle_s", "centroid_to_com_final_m", "max_am_speed_mps", "converged")


def _row(label: str, sc: Scenario) -> str:
    m = summarize(run_reference(sc), sc)
    return "| " + label + " | " + " | ".join(_fmt(m[k]) for k in KEYS) + " |"


def _header(first: str) -> str:
    return "| " + first + " | " + " | ".join(KEYS) + " |\n|" + "---|" * (len(KEYS) + 1)


def _replace(sc: Scenario, **sections) -> Scenario:
    kw = {}
    for name, changes in sections.items():
        if name in ("duration_s", "seed", "roles"):
            kw[name] = changes
        else:
            kw[name] = dataclasses.replace(getattr(sc, name), **changes)
    return dataclasses.replace(sc, **kw)


def main(argv: list[str] | None = None) -> int:
    """Print the tables."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="only the three paper scenarios and the eigenvalues")
    args = ap.parse_args(argv)
    sc_dir = ROOT / "scenarios"
    nom = load_scenario(sc_dir / "paper-nominal.toml")
    lf = load_scenario(sc_dir / "paper-leader-follower.toml")
    fail = load_scenario(sc_dir / "paper-failure.toml")
    out = ["## Paper scenarios (reference runs)", "", _header("scenario")]
    for sc in (nom, lf, fail):
        out.append(_row(sc.name, sc))
    out += ["", "## Eigenvalues (x/y axes, one copy per axis)", ""]
    out.append("| case | a [1/s² per (m/s)/(rad/s)] | rate loop (eq. 9) | rate + attitude loop | stable |")
    out.append("|---|---|---|---|---|")
    for sc in (nom, fail):
        for alloc in ("split", "full"):
            s2 = _replace(sc, control={"rate_allocation": alloc})
            a = analysis.loop_gain(s2)
            rate = np.unique(np.round(analysis.linearized_rate_loop(s2), 4))
            att = np.unique(np.round(analysis.linearized_attitude_loop(s2), 4))
            stable = bool(att.real.max() < 0)
            out.append(f"| {sc.name}, {alloc} | {a:.3g} | {', '.join(f'{x:.4g}' for x in rate)} | {', '.join(f'{x:.4g}' for x in att)} | {'yes' if stable else 'no'} |")
    c = nom.control
    j = nom.payload.inertia_kgm2[0]
    out.append("")
    out.append(f"Paper eq. 10 with Table I and our F = {nom.force_n:.4g} N, j = {j:g} kg m², n = {nom.n}: "
               + ", ".join(f"{x:.4g}" for x in analysis.eq10_paper(nom.force_n, c.kp, c.kd, j, nom.n)))
    lam = 2 - 2 * np.cos(np.pi * np.arange(1, nom.n) / nom.n)
    out.append(f"Edge Laplacian of the path graph (n = {nom.n}): eigenvalues {', '.join(f'{x:.4g}' for x in lam)}; "
               f"formation error modes decay at k_form·λ = {nom.control.k_form * lam.min():.3g} … {nom.control.k_form * lam.max():.3g} 1/s")
    if args.quick:
        print("\n".join(out))
        return 0
    out += ["", "## Open choices: what each one changes (nominal scenario, one change at a time)", "", _header("variant")]
    variants = [
        ("as shipped (J = 50, q0 = identity, 100 Hz, per-agent r)", nom),
        ("J = 25 kg m²", _replace(nom, payload={"inertia_kgm2": (25.0, 25.0, 50.0)})),
        ("J = 100 kg m²", _replace(nom, payload={"inertia_kgm2": (100.0, 100.0, 200.0)})),
        ("J = 200 kg m²", _replace(nom, payload={"inertia_kgm2": (200.0, 200.0, 400.0)})),
        ("m = 16 kg (F doubled)", _replace(nom, payload={"mass_kg": 16.0})),
        ("q0 = 0.2 rad roll, −0.1 rad pitch", _replace(nom, payload={"initial_attitude": (0.99376, 0.09933, -0.04983, 0.00498)})),
        ("one shared radius r (eq. 22 read literally)", _replace(nom, formation={"radius_draw": "shared"})),
        ("seed 2", _replace(nom, seed=2)),
        ("seed 3", _replace(nom, seed=3)),
        ("control at 1000 Hz", _replace(nom, control={"rate_hz": 1000.0})),
        ("control at 50 Hz", _replace(nom, control={"rate_hz": 50.0})),
        ("control at 20 Hz", _replace(nom, control={"rate_hz": 20.0})),
        ("ω̇ low-pass 5 Hz", _replace(nom, control={"omega_dot_cutoff_hz": 5.0})),
        ("u_i = ū ('full', eq. 10's loop)", _replace(nom, control={"rate_allocation": "full"})),
        ("with gyroscopic term ω×Jω", _replace(nom, payload={"gyroscopic": True})),
        ("AM velocity lag τ = 0.05 s", _replace(nom, plant={"velocity_lag_s": 0.05})),
        ("speed limit 10 m/s", _replace(nom, control={"max_speed_mps": 10.0})),
    ]
    for label, sc in variants:
        out.append(_row(label, sc))
    out += ["", "## Failure scenario variants", "", _header("variant")]
    out.append(_row("as shipped (kp = 1, kd = 0.1, split)", fail))
    out.append(_row("'full' allocation (eq. 10's loop)", _replace(fail, control={"rate_allocation": "full"})))
    out.append(_row("J = 10 kg m² (a = 9.6 > 4.76)", _replace(fail, payload={"inertia_kgm2": (10.0, 10.0, 20.0)})))
    print("\n".join(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
