"""Figures in the style of the paper (Figs. 4–8), rendered from a trajectory.

* :func:`plot_states` — Fig. 4 / 7 / 8: quaternion; ω with ω_d (dashed); the n−1
  edge errors ‖z_ref,k − z_k‖.
* :func:`plot_trajectories` — Fig. 5 / 6: AM paths in the body xy plane, start and
  end marked, leaders and followers distinguished, true COM and its estimate marked.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from loadshare.bridge.formation import Formation
from loadshare.bridge.records import Trajectory
from loadshare.bridge.scenario import Scenario
from loadshare.tools.metrics import desired_rates, edge_errors

__all__ = ["pyplot", "plot_states", "plot_trajectories", "render_all"]


def pyplot():
    """matplotlib.pyplot on the Agg backend, imported at the first figure (≈ 0.6 s of CPU that a process which
    renders none, e.g. ``loadshare run --no-plots``, does not pay)."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    return plt


def plot_states(tr: Trajectory, sc: Scenario, path: str | Path, title: str = "") -> Path:
    """Fig. 4-style state evolution; writes a PNG and returns its path."""
    omega_d = desired_rates(tr, sc)
    err = np.linalg.norm(edge_errors(tr, sc), axis=2)
    plt = pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
    ax = axes[0]
    for k, name in enumerate(("q_x", "q_y", "q_z"), start=1):
        ax.plot(tr.t, tr.q[:, k], color=f"C{k}", label=f"${name}$")
    ax.set_ylabel("$q_x, q_y, q_z$ [-]")
    right = ax.twinx()  # q_w stays near 1: its own scale keeps the others readable
    right.plot(tr.t, tr.q[:, 0], color="C0", label="$q_w$ (right axis)")
    right.set_ylabel("$q_w$ [-]", color="C0")
    lines = ax.get_legend_handles_labels()
    more = right.get_legend_handles_labels()
    ax.legend(lines[0] + more[0], lines[1] + more[1], loc="right", ncol=2, fontsize=8)
    ax.set_title(title or f"{sc.name}: state evolution in $F_B$")
    ax = axes[1]
    for k, (name, colour) in enumerate(zip("xyz", ("C0", "C1", "C2"), strict=False)):
        ax.plot(tr.t, tr.omega[:, k], color=colour, label=rf"$\omega_{name}$")
        ax.plot(tr.t, omega_d[:, k], color=colour, ls="--", label=rf"$\omega_{{d,{name}}}$")
    ax.set_ylabel(r"$_B\omega$ [rad/s]")
    ax.legend(loc="right", ncol=3, fontsize=8)
    ax = axes[2]
    edges = Formation.from_scenario(sc).edges
    for k in range(err.shape[1]):
        t_, h_ = edges[k]
        ax.plot(tr.t, err[:, k], label=f"$e_{{{t_}{h_}}}$")
    ax.set_ylabel(r"$\|z_{ref,k} - z_k\|$ [m]")
    ax.set_xlabel("time [s]")
    ax.legend(loc="right", ncol=2, fontsize=7)
    for a in axes:
        a.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_trajectories(tr: Trajectory, sc: Scenario, path: str | Path, title: str = "") -> Path:
    """Fig. 5/6-style AM paths in the body xy plane; writes a PNG and returns its path."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 7))
    leaders = set(i for i, r in enumerate(sc.roles) if r == "leader")
    for i in range(tr.n):
        lead = i in leaders
        colour = "C3" if lead else "C0"
        ax.plot(tr.r[:, i, 0], tr.r[:, i, 1], color=colour, lw=1.2, alpha=0.9)
        ax.plot(*tr.r[0, i, :2], marker="o", mfc="none", color=colour, ms=7)
        ax.plot(*tr.r[-1, i, :2], marker="s" if lead else "o", color=colour, ms=7)
        ax.annotate(str(i), tr.r[-1, i, :2], textcoords="offset points", xytext=(5, 5), fontsize=8)
    ax.plot(0, 0, marker="x", color="k", ms=12, mew=2, label="true COM")
    ax.plot(*sc.formation.com_estimate_m, marker="+", color="C2", ms=14, mew=2, label=r"estimate $\tilde r_{com}$")
    c = tr.r[-1, :, :2].mean(axis=0)
    ax.plot(*c, marker=".", color="C1", ms=10, label="final AM centroid")
    handles = [
        plt.Line2D([], [], color="C3" if leaders else "C0", marker="o", mfc="none", ls="none", label="leader start" if leaders else "start"),
        plt.Line2D([], [], color="C3" if leaders else "C0", marker="s" if leaders else "o", ls="none", label="leader end" if leaders else "end"),
    ]
    if leaders:
        handles += [
            plt.Line2D([], [], color="C0", marker="o", mfc="none", ls="none", label="follower start"),
            plt.Line2D([], [], color="C0", marker="o", ls="none", label="follower end"),
        ]
    ax.legend(handles=handles + ax.get_legend_handles_labels()[0], loc="upper right", fontsize=8)
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.set_xlabel(r"$_B x$ [m]")
    ax.set_ylabel(r"$_B y$ [m]")
    ax.set_title(title or f"{sc.name}: AM trajectories in $F_B$ (n = {tr.n})")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def render_all(tr: Trajectory, sc: Scenario, out: str | Path) -> list[Path]:
    """Both figures into ``out`` as ``states.png`` and ``trajectories.png``."""
    out = Path(out)
    return [plot_states(tr, sc, out / "states.png"), plot_trajectories(tr, sc, out / "trajectories.png")]
