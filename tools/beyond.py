"""Tables and figures of docs/paper-reproduction.md, "Beyond the paper":
``python -m loadshare.tools.beyond [--quick] [--figures DIR]``.

The paper scenarios flown with each vehicle response (ideal = the paper's; the plant's PX4 and
ArduCopter motion models, plant/motion.py) under the unchanged (paper) law and under the
limit-aware law (agents/control.py) with the stack's caps, all in-process reference runs (the
model the lockstep runs reproduce), plus the closed-loop analysis with a first-order response.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
from pathlib import Path

import numpy as np

from loadshare.agents.control import (
    AgentController,
    ControllerParams,
    Observation,
    design_loop_gain,
    effective_response_time,
    formation_law,
    incident_edges,
    matched_formation_gain,
    matched_gains,
)
from loadshare.bridge import autopilots
from loadshare.bridge.formation import Formation
from loadshare.bridge.frames import quat_rotmat
from loadshare.bridge.scenario import Scenario, load_scenario
from loadshare.plant.motion import make_motion
from loadshare.tools import analysis
from loadshare.tools.metrics import attitude_errors, edge_errors, summarize
from loadshare.tools.reference import run_reference
from loadshare.tools.report import format_value as _fmt
from loadshare.tools.repro import KEYS, _replace

ROOT = Path(__file__).resolve().parent.parent
RESPONSES = ("ideal", *autopilots.names())
#: the caps the limit-aware law is given (the stacks' defaults: ArduCopter WPNAV_SPEED 10 m/s,
#: WPNAV_SPEED_UP 2.5, WPNAV_SPEED_DN 1.5; PX4 flies at most 9.8 m/s horizontally in SIH, MPC_Z_VEL_MAX_DN 1.5)
CAPS = {"speed_cap_horizontal_mps": 10.0, "speed_cap_up_mps": 2.5, "speed_cap_down_mps": 1.5}
TAU_S = 1.0
"""Response time constant the limit-aware gains are matched to [s] (time to 63 % of a 2 m/s step:
PX4 SIH 1.05 s, ArduCopter 0.88 s, /work/shared/real-autopilots recordings)."""


def variant(sc: Scenario, response: str, law: str, **payload) -> Scenario:
    """``sc`` flown with ``response`` ('ideal', 'px4', 'ardupilot') under ``law`` ('paper', 'limit_aware')."""
    kw: dict = {}
    if response != "ideal":
        kw["plant"] = {"vehicle_response": "autopilot"}
        kw["network"] = {"dialect": response}
    if law == "limit_aware":
        kw["control"] = {"law": "limit_aware", "response_time_s": TAU_S, **CAPS}
    if payload:
        kw["payload"] = payload
    return _replace(sc, **kw)


def best_case_swing(dialect: str, sc: Scenario, cap_mps: float = 10.0, dt: float = 0.01) -> tuple[float, float]:
    """(time [s], payload rotation [rad]) until the AM centroid reaches the true COM when every AM flies
    ``cap_mps`` straight at it from t = 0 through the dialect's motion model (a controller that knew the
    COM): a lower bound on the attitude excursion any controller has with that response."""
    model = make_motion(dialect, dict(sc.plant.autopilot_params))
    c = Formation.from_scenario(sc).initial_positions()[:, :2].mean(axis=0)
    dist0 = float(np.linalg.norm(c))
    dirn = -c / dist0
    b = sc.n * sc.force_n / sc.payload.inertia_kgm2[0]
    gone = w = th = t = 0.0
    while gone < dist0 and t < 30.0:
        v = model.step(np.array([cap_mps * dirn[0], cap_mps * dirn[1], 0.0]), dt)
        gone += float(np.hypot(v[0], v[1])) * dt
        w += b * max(dist0 - gone, 0.0) * dt
        th += w * dt
        t += dt
    return t, th


def response_envelope(dialect: str, sc: Scenario, cap_mps: float = 10.0, dt: float = 0.004,
                      window_s: float = 0.04) -> tuple[float, float]:
    """(largest acceleration [m/s²], largest jerk [m/s³]) of the dialect's motion model answering the largest
    setpoint step the caps allow (0 → ``cap_mps``, from rest): the acceleration envelope of that response.
    The jerk is the largest change of acceleration over ``window_s`` (the model's internal steps are finer
    than its attitude and motor lags, so a one-step difference would measure the integration, not the vehicle).
    """
    model = make_motion(dialect, dict(sc.plant.autopilot_params))
    v = [0.0]
    for _ in range(int(round(3.0 / dt))):
        model.step(np.array([cap_mps, 0.0, 0.0]), dt)
        v.append(float(model.state.vel[0]))
    acc = np.diff(v) / dt
    w = int(round(window_s / dt))
    return float(acc.max()), float(((acc[w:] - acc[:-w]) / window_s).max())


def step_reach(dialect: str, sc: Scenario, t_s: float = 1.0, cap_mps: float = 10.0, dt: float = 0.01) -> float:
    """Distance [m] the dialect's motion model covers in ``t_s`` from rest answering the largest setpoint step the
    caps allow (0 → ``cap_mps``): how far one AM can have moved after ``t_s``."""
    model = make_motion(dialect, dict(sc.plant.autopilot_params))
    x = 0.0
    for _ in range(int(round(t_s / dt))):
        x += float(model.step(np.array([cap_mps, 0.0, 0.0]), dt)[0]) * dt  # step() gives the mean over dt
    return x


def followers_formation_push(sc: Scenario) -> tuple[float, float]:
    """(|Σ_f u_f| / k_form [m], angle [deg] between Σ_f u_f and the direction from the true COM to the AMs' centroid)
    at t = 0: the followers' formation commands (eqs. 14–15) summed. They equal minus the leader's (1ᵀ D = 0), so
    while the leader flies its attitude term instead of its formation term, this is how the followers together move
    the centroid, per unit of formation gain."""
    form = Formation.from_scenario(sc)
    r0 = form.initial_positions()
    total = np.zeros(3)
    for i in range(sc.n):
        if i in sc.leaders():
            continue
        edges = incident_edges(form, i)
        total += formation_law(1.0, edges, {e.neighbour: r0[e.neighbour] - r0[i] for e in edges})
    away = r0[:, :2].mean(axis=0)
    cos = float(total[:2] @ away) / (float(np.linalg.norm(total[:2])) * float(np.linalg.norm(away)))
    return float(np.linalg.norm(total[:2])), float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


STEP_AMPLITUDES_MPS = (0.5, 1.0, 2.0, 5.0, 10.0)
"""Velocity steps [m/s] of :func:`step_response_time` in the docs' table (a nominal AM's commands to a leader's)."""


def step_response_time(dialect: str, amp_mps: float, dt: float = 0.01, horizon_s: float = 15.0) -> float:
    """Time [s] the dialect's motion model takes to reach 63 % of a velocity step 0 → ``amp_mps`` from rest (the
    first-order fit's τ at that amplitude; a jerk- and acceleration-limited loop answers large steps slower)."""
    model = make_motion(dialect, {})
    for k in range(1, int(round(horizon_s / dt)) + 1):
        model.step(np.array([amp_mps, 0.0, 0.0]), dt)
        if model.state.vel[0] >= 0.632 * amp_mps:
            return k * dt
    raise ValueError(f"{dialect}: no 63 % of a {amp_mps} m/s step within {horizon_s} s")


def turnover_record(tr, sc: Scenario) -> dict:
    """What a run that turns the payload over did: the first time θ reaches π/2 (``t_half_s``; None: never), |ω|
    [rad/s] and the AMs' centroid offset from the COM |c| [m, body xy] then (the torque arm still to remove), the
    smallest |c| after it, how many turns the payload made (∫|ω| dt / 2π), |ω| at the end, and the largest flown
    world-frame acceleration of any AM, horizontal and vertical [m/s²] (from the recorded velocities)."""
    theta = attitude_errors(tr, sc)
    w = np.linalg.norm(tr.omega, axis=1)
    c = np.linalg.norm(tr.r[:, :, :2].mean(axis=1), axis=1)
    dt = float(tr.t[1] - tr.t[0])
    v_world = np.einsum("tij,tnj->tni", np.array([quat_rotmat(q) for q in tr.q]), tr.v)
    acc = np.diff(v_world, axis=0) / dt
    half = np.flatnonzero(theta >= 0.5 * np.pi)
    k = int(half[0]) if half.size else None
    return {"t_half_s": None if k is None else float(tr.t[k]),
            "omega_half_radps": None if k is None else float(w[k]),
            "offset_half_m": None if k is None else float(c[k]),
            "offset_min_after_m": None if k is None else float(c[k:].min()),
            "turns": float(np.sum(w[:-1]) * dt / (2.0 * np.pi)),
            "omega_end_radps": float(w[-1]),
            "acc_horizontal_max_mps2": float(np.linalg.norm(acc[:, :, :2], axis=2).max()),
            "acc_vertical_max_mps2": float(np.abs(acc[:, :, 2]).max())}


TURNOVER_KEYS = ("t_half_s", "omega_half_radps", "offset_half_m", "offset_min_after_m", "turns", "omega_end_radps",
                 "acc_horizontal_max_mps2", "acc_vertical_max_mps2")


def rotating_setpoint_speed(dialect: str, omega_radps: float, sc: Scenario | None = None) -> float:
    """Largest speed [m/s] of a velocity setpoint that turns at ``omega_radps`` in a vertical plane (what keeps an AM's
    velocity fixed in the frame of a payload turning about a horizontal axis) that ArduCopter GUIDED's shaping passes
    unchanged: its horizontal and vertical components, of that amplitude, need V ω of acceleration and V ω² of jerk,
    within WPNAV_ACCEL / PSC_JERK_XY and WPNAV_ACCEL_Z / PSC_JERK_Z (the vertical overspeed gain acts only above
    WPNAV_SPEED_UP / _DN)."""
    p = make_motion(dialect, dict(sc.plant.autopilot_params) if sc is not None else None).params
    w = float(omega_radps)
    return min(p.WPNAV_ACCEL * 0.01 / w, p.PSC_JERK_XY / w ** 2, p.WPNAV_ACCEL_Z * 0.01 / w, p.PSC_JERK_Z / w ** 2)


def turnover_table(lag: Scenario) -> list[str]:
    """Markdown lines: :func:`turnover_record` of ``lag`` (beyond-nominal-px4-j50) as shipped (PX4) and of its keys on the
    ArduCopter response, with and without the lag compensation, with the gains matched to τ = 0.5 s and 2 s, and with
    GUIDED's shaping limits raised to the top of their parameter ranges (a vehicle tuned for it, not the default),
    and beyond-nominal-ardupilot-j50 (that vehicle with its own K and gate)."""
    out = ["## ArduCopter, j = 50: the turnover (beyond-nominal-px4-j50's keys on the ArduCopter response; "
           "no variant converges)", "",
           "| variant | " + " | ".join(TURNOVER_KEYS) + " | converged |", "|" + "---|" * (len(TURNOVER_KEYS) + 2)]
    ap = _replace(lag, network={"dialect": "ardupilot"})
    no_k = {"velocity_feedback_gain": 0.0}
    for label, sc in (("px4, K = 3 (the shipped run, for comparison)", lag),
                      ("ardupilot, K = 3", ap),
                      ("ardupilot, K = 0", _replace(ap, control=no_k)),
                      ("ardupilot, K = 0, τ = 0.5 s", _replace(ap, control={**no_k, "response_time_s": 0.5})),
                      ("ardupilot, K = 0, τ = 2 s", _replace(ap, control={**no_k, "response_time_s": 2.0})),
                      ("ardupilot, K = 3, shaping at the top of its ranges", _replace(ap, plant={"autopilot_params": {
                          "WPNAV_ACCEL": 500.0, "PSC_JERK_XY": 20.0, "WPNAV_ACCEL_Z": 500.0, "PSC_JERK_Z": 50.0}})),
                      ("beyond-nominal-ardupilot-j50 (the same shaping, K = 2.5, U_g = 2 m/s)",
                       load_scenario(ROOT / "scenarios" / "beyond-nominal-ardupilot-j50.toml"))):
        tr = run_reference(sc)
        rec = turnover_record(tr, sc)
        out.append(f"| {label} | " + " | ".join(_fmt(rec[k]) for k in TURNOVER_KEYS)
                   + f" | {_fmt(summarize(tr, sc)['converged'])} |")
    return out


LF_HORIZON_S = 40.0
"""Horizon of the leader-follower bounds [s]: the longest j = 50 scenario's duration (beyond-nominal-px4-j50)."""
LF_DT_S = 0.1
"""Their step [s] (400 decisions; at 0.05 s the PX4 j = 50 leader-only value is 9.06 rad instead of 8.85:
the peak is constrained only at the steps and the acceleration held over each: the value depends on the step by
a few per cent, which the docs' conclusions do not depend on)."""


def _laplacian(sc: Scenario) -> np.ndarray:
    """Node Laplacian D Dᵀ of the scenario's formation graph."""
    form = Formation.from_scenario(sc)
    d = np.zeros((sc.n, len(form.edges)))
    for k, (tail, head) in enumerate(form.edges):
        d[tail, k], d[head, k] = -1.0, 1.0
    return d @ d.T


def _stiff_follower_gain(sc: Scenario) -> float:
    """The stiffest formation gain the limit-aware law's damping rule allows for a response τ/K = 1/3 s
    (lag compensation K = 3 at τ = 1 s): min(5, 1/(4 τ λ_min), 1/(4 · 0.3² τ λ_max))."""
    lam = np.linalg.eigvalsh(_laplacian(sc))[1:]
    return matched_formation_gain(5.0, TAU_S / 3.0, float(lam[0]), float(lam[-1]))


@functools.cache
def _min_peak_swing(b: float, offset_m: float, accel_mps2: float, jerk_mps3: float, speed_mps: float) -> float | None:
    """analysis.min_peak_swing (a pure function of its numbers) once per set of them: the best-case list and the
    leader-follower table's first column ask the same linear programs (paper-nominal and paper-leader-follower share
    n, F and the formation), 0.6 s of CPU each."""
    return analysis.min_peak_swing(b, offset_m, accel_mps2, jerk_mps3, speed_mps)


def leader_follower_bounds(dialect: str, sc: Scenario, j: float) -> tuple:
    """(all AMs, leader only, followers k_form = 5 ideal, followers stiffest gain at τ/K = 1/3 s): the smallest
    peak swing [rad] any motion of that kind allows with the dialect's envelope (None: none within the horizon)."""
    acc, jerk = response_envelope(dialect, sc)
    x0 = float(np.linalg.norm(Formation.from_scenario(sc).initial_positions()[:, :2].mean(axis=0)))
    b = sc.n * sc.force_n / j
    lap, leader = _laplacian(sc), sc.leaders()[0]
    kw = {"leader": leader, "horizon_s": LF_HORIZON_S, "dt": LF_DT_S}
    lf = analysis.min_peak_swing_leader_follower
    return (_min_peak_swing(b, x0, acc, jerk, 10.0),
            lf(b, x0, sc.n, acc, jerk, 10.0, **kw),
            lf(b, x0, sc.n, acc, jerk, 10.0, lap, 5.0, 0.0, **kw),
            lf(b, x0, sc.n, acc, jerk, 10.0, lap, _stiff_follower_gain(sc), TAU_S / 3.0, **kw))


class BestEffortAM:
    """An AM that knows where the true COM is and flies, at every sample, the setpoint inside the caps that moves
    it fastest toward it: the world velocity v maximizing (Rᵀ v)·d, d the unit body-frame direction from the AMs'
    centroid to the true COM at t = 0 (the torque of eq. 3 is F [Σ y_i, −Σ x_i, 0]: moving along d is what
    removes it), under the horizontal cap (|v_h| = cap along d's horizontal part) and the climb / descent cap
    (v_z at the one d's vertical part points to). An analysis device, not a law: it sees the truth, ignores its
    neighbours and never stops. Run as the leader (the others keep the scenario's law), it is the most a leader
    can do toward the COM at each instant; run on every AM, the most the nominal variant's AMs can.
    """

    def __init__(self, sc: Scenario, agent: int):
        self.agent = agent
        self.neighbours: list[int] = []
        c = Formation.from_scenario(sc).initial_positions()[:, :2].mean(axis=0)
        self.direction = np.array([-c[0], -c[1], 0.0]) / float(np.linalg.norm(c))
        ctl = sc.control
        self.caps = (ctl.speed_cap_horizontal_mps, ctl.speed_cap_up_mps, ctl.speed_cap_down_mps)
        if not all(cap > 0.0 for cap in self.caps):
            raise ValueError(f"BestEffortAM needs the three speed caps, got {self.caps}")

    def step(self, obs: Observation) -> np.ndarray:
        """The body-frame setpoint [m/s] for one sample."""
        rot = quat_rotmat(obs.q)
        g = rot @ self.direction
        horizontal, up, down = self.caps
        v = np.zeros(3)
        hn = float(np.hypot(g[0], g[1]))
        if hn > 1e-12:
            v[:2] = horizontal * g[:2] / hn
        v[2] = up if g[2] > 0.0 else -down
        return rot.T @ v


SPIN_RATE_LIMIT_RADPS = 10.0
"""|ω| [rad/s] past which a run counts as spun away (no AM can then keep a body-frame velocity: see the docs)."""


def spin_record(tr, sc: Scenario) -> dict:
    """What decides a leader-follower recovery, from a run: |ω| at 1 s and 2 s [rad/s]; the first time |ω| passes
    :data:`SPIN_RATE_LIMIT_RADPS` [s] (None: never); the AM centroid's offset from the true COM along its initial
    direction, at 0 s and its least value before that time [m]; the first time that offset reaches 0 (the torque
    of eq. 3 changes sign: the spin can only start to slow from then on) [s] (None: never before the spin-away)
    and |ω| then [rad/s]."""
    w = np.linalg.norm(tr.omega, axis=1)
    c = tr.r[:, :, :2].mean(axis=1)
    along = c @ (c[0] / float(np.linalg.norm(c[0])))
    over = np.flatnonzero(w > SPIN_RATE_LIMIT_RADPS)
    end = int(over[0]) if over.size else len(w)
    crossed = np.flatnonzero(along[:end] <= 0.0)

    def at(t: float) -> float:
        return float(w[min(int(round(t / sc.control_period_s)), len(w) - 1)])

    return {"omega_1s": at(1.0), "omega_2s": at(2.0), "spin_away_s": float(tr.t[end]) if over.size else None,
            "offset_0_m": float(along[0]), "offset_min_m": float(along[:end].min()),
            "com_reached_s": float(tr.t[crossed[0]]) if crossed.size else None,
            "omega_at_com_radps": float(w[crossed[0]]) if crossed.size else None}


LF_J50_S = 8.0
"""Duration of the leader-follower j = 50 spin runs [s] (every one of them has spun away by then)."""


def lf_j50(lf: Scenario, response: str = "px4", **control) -> Scenario:
    """paper-leader-follower with the paper's payload, ``response``'s vehicles, the limit-aware law (τ = 1 s, caps),
    :data:`LF_J50_S` s, with ``control`` keys changed."""
    sc = _replace(variant(lf, response, "limit_aware", inertia_kgm2=(50.0, 50.0, 100.0)), duration_s=LF_J50_S)
    return _replace(sc, control=control) if control else sc


def best_effort_controllers(sc: Scenario, leader_only: bool, follower_k_form: float | None = None) -> list:
    """Controllers for :func:`run_reference`: :class:`BestEffortAM` on the leader (``leader_only``) or on every AM;
    the others the scenario's law, their formation gain replaced by ``follower_k_form`` when given."""
    form = Formation.from_scenario(sc)
    out = []
    for i in range(sc.n):
        if not leader_only or i in sc.leaders():
            out.append(BestEffortAM(sc, i))
            continue
        p = ControllerParams.from_scenario(sc, i, form)
        if follower_k_form is not None:
            p = dataclasses.replace(p, law_gains=(*p.law_gains[:3], follower_k_form))
        out.append(AgentController(p))
    return out


SPIN_KEYS = ("omega_1s", "omega_2s", "spin_away_s", "offset_0_m", "offset_min_m", "com_reached_s", "omega_at_com_radps")


def _spin_row(label: str, sc: Scenario, controllers: list | None = None) -> str:
    rec = spin_record(run_reference(sc, controllers=controllers), sc)
    return "| " + label + " | " + " | ".join(_fmt(rec[k]) for k in SPIN_KEYS) + " |"


def leader_follower_j50_rows(lf: Scenario) -> list[str]:
    """The table of docs "Leader-follower: what only the leader can do", j = 50: the law's variants and the
    best-effort leader (PX4; ArduCopter's best effort last), and every AM at its best effort for comparison."""
    out = ["| run (paper-leader-follower, j = 50, " + f"{LF_J50_S:g} s) | " + " | ".join(SPIN_KEYS) + " |",
           "|" + "---|" * (len(SPIN_KEYS) + 1)]
    for k_v in (0.0, 3.0, 6.0):
        for gate in (0.0, 0.5):
            out.append(_spin_row(f"px4 / limit_aware K = {k_v:g}, U_g = {gate:g}",
                                 lf_j50(lf, velocity_feedback_gain=k_v, formation_gate_mps=gate)))
    sc = lf_j50(lf, velocity_feedback_gain=3.0)
    follower = next(i for i in range(sc.n) if i not in sc.leaders())
    law_k = ControllerParams.from_scenario(sc, follower).law_gains[3]
    for k_form in (None, 5.0, 20.0):
        label = f"{law_k:.3g} (the law's)" if k_form is None else f"{k_form:g}"
        out.append(_spin_row(f"px4 / best-effort leader, followers: limit_aware K = 3, k_form = {label}", sc,
                             best_effort_controllers(sc, True, k_form)))
    ardu = lf_j50(lf, "ardupilot")
    out.append(_spin_row("ardupilot / limit_aware K = 0, U_g = 0", ardu))
    ardu_k = ControllerParams.from_scenario(ardu, follower).law_gains[3]
    out.append(_spin_row(f"ardupilot / best-effort leader, followers: limit_aware K = 0, k_form = {ardu_k:.3g}", ardu,
                         best_effort_controllers(ardu, True)))
    out.append(_spin_row("px4 / every AM at its best effort (for comparison)", sc, best_effort_controllers(sc, False)))
    return out


def _row(label: str, sc: Scenario, runs: dict) -> str:
    tr = run_reference(sc)
    runs[label] = (sc, tr)
    m = summarize(tr, sc)
    return "| " + label + " | " + " | ".join(_fmt(m[k]) for k in KEYS) + " |"


def _header(first: str) -> str:
    return "| " + first + " | " + " | ".join(KEYS) + " |\n|" + "---|" * (len(KEYS) + 1)


def figure(runs: dict, labels: list[str], path: Path, title: str) -> None:
    """Fig. 4-style panels: ω_y, attitude error θ, largest formation error, per run."""
    import matplotlib  # noqa: PLC0415 - plotting only when figures are asked for

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    for label in labels:
        sc, tr = runs[label]
        ax[0].plot(tr.t, tr.omega[:, 1], label=label)
        ax[1].semilogy(tr.t, np.maximum(attitude_errors(tr, sc), 1e-6), label=label)
        ax[2].semilogy(tr.t, np.maximum(np.linalg.norm(edge_errors(tr, sc), axis=2).max(axis=1), 1e-6), label=label)
    ax[0].set(xlabel="t [s]", ylabel="ω_y [rad/s]", title="body rate ω_y")
    ax[0].set_ylim(-1.0, 1.0)
    ax[1].axhline(0.01, color="k", lw=0.8, ls=":")
    ax[1].set(xlabel="t [s]", ylabel="θ [rad]", title="attitude error (0.01 rad dotted)")
    ax[2].set(xlabel="t [s]", ylabel="max_k |z_ref,k − z_k| [m]", title="largest formation error")
    ax[0].legend(fontsize=7)
    fig.suptitle(title + " (in-process reference runs; simulated time, so the loaded machine does not matter)")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    """Print the tables (and write the figures)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="only the analysis, no runs")
    ap.add_argument("--figures", default=None, metavar="DIR", help="write beyond-*.png there")
    args = ap.parse_args(argv)
    sc_dir = ROOT / "scenarios"
    nom = load_scenario(sc_dir / "paper-nominal.toml")
    lf = load_scenario(sc_dir / "paper-leader-follower.toml")
    fail = load_scenario(sc_dir / "paper-failure.toml")
    out = ["## Closed loop with a first-order velocity response τ", ""]
    out.append("| scenario, law | a | k_p, k_d, k_q | largest stable τ [s] | poles at τ = 1 s | stable at τ = 1 s |")
    out.append("|---|---|---|---|---|---|")
    for sc in (nom, fail):
        a = design_loop_gain(sc)
        c = sc.control
        for law, (kp, kd, kq) in (("paper", (c.kp, c.kd, c.kq)), ("limit_aware", matched_gains(a, TAU_S))):
            poles = np.sort_complex(analysis.lagged_attitude_loop_eigenvalues(a, kp, kd, kq, TAU_S))
            stable = analysis.lagged_attitude_loop_stable(a, kp, kd, kq, TAU_S)
            out.append(f"| {sc.name}, {law} | {a:.3g} | {kp:.3g}, {kd:.3g}, {kq:.3g} "
                       f"| {analysis.max_stable_response_time(a, kp, kd, kq):.3g} "
                       f"| {', '.join(f'{p:.3g}' for p in poles)} | {'yes' if stable else 'no'} |")
    out += ["", "Best case (every AM flies 10 m/s straight at the true COM from t = 0):"]
    for d in autopilots.names():
        for j in (50.0, 2000.0):
            t, th = best_case_swing(d, _replace(nom, payload={"inertia_kgm2": (j, j, 2 * j)}))
            out.append(f"- {d}, j = {j:g} kg m²: centroid at the COM after {t:.2f} s, payload turned {th:.3g} rad by then")
    out += ["", "Best case with the acceleration limits (tools/analysis.py min_peak_swing over each model's envelope):"]
    x0 = float(np.linalg.norm(Formation.from_scenario(nom).initial_positions()[:, :2].mean(axis=0)))
    for d in ("px4", "ardupilot"):
        acc, jerk = response_envelope(d, nom)
        for j in (50.0, 2000.0):
            peak = _min_peak_swing(nom.n * nom.force_n / j, x0, acc, jerk, 10.0)
            out.append(f"- {d} (≤ {acc:.3g} m/s², ≤ {jerk:.3g} m/s³), j = {j:g} kg m²: the payload turns at least "
                       f"{_fmt(peak)} rad")
    out += ["", "Leader-follower: only the leader stabilizes (tools/analysis.py min_peak_swing_leader_follower, "
            f"{LF_HORIZON_S:g} s horizon, dt = {LF_DT_S:g} s):", "",
            "| response | j [kg m²] | all AMs move | leader only, followers hold | followers: k_form = 5, ideal response "
            f"| followers: k_form = {_stiff_follower_gain(lf):.3g}, τ_f = 1/3 s |", "|---|---|---|---|---|---|"]
    for d in ("px4", "ardupilot"):
        for j in (50.0, 2000.0):
            out.append(f"| {d} | {j:g} | " + " | ".join(_fmt(v) for v in leader_follower_bounds(d, lf, j)) + " |")
    out += ["", "One AM from rest, answering the largest step (0 → 10 m/s), has moved after 1 s: "
            + ", ".join(f"{d} {step_reach(d, nom):.3g} m" for d in ("px4", "ardupilot"))]
    push, angle = followers_formation_push(lf)
    out.append(f"Leader-follower at t = 0: the followers' formation commands sum to k_form · {push:.3g} m, "
               f"{angle:.2g}° from the direction away from the true COM")
    lag = load_scenario(sc_dir / "beyond-nominal-px4-j50.toml")
    c = lag.control
    tau = effective_response_time(c.response_time_s, c.velocity_feedback_gain)
    gains = matched_gains(design_loop_gain(lag), tau)
    poles = np.sort_complex(analysis.lagged_attitude_loop_eigenvalues(design_loop_gain(lag), *gains, tau))
    out += ["", f"Lag compensation K = {c.velocity_feedback_gain:g} (beyond-nominal-px4-j50): τ/K = {tau:.3g} s, "
            f"k_p, k_d, k_q = {', '.join(f'{g:.3g}' for g in gains)}, poles {', '.join(f'{p:.3g}' for p in poles)}"]
    out += ["", "Velocity step response, time to 63 % [s] (plant motion models, from rest):", "",
            "| step | px4 | ardupilot |", "|---|---|---|"]
    for amp in STEP_AMPLITUDES_MPS:
        out.append(f"| 0 → {amp:g} m/s | " + " | ".join(f"{step_response_time(d, amp):.2f}" for d in ("px4", "ardupilot"))
                   + " |")
    sched = load_scenario(sc_dir / "beyond-leader-follower-ardupilot.toml")
    c = sched.control
    a = design_loop_gain(sched)
    for label, tau in (("θ = 0", c.response_time_small_s), (f"θ ≥ {c.response_schedule_rad:g} rad", c.response_time_s)):
        poles = np.sort_complex(analysis.lagged_attitude_loop_eigenvalues(a, *matched_gains(a, tau), tau))
        out.append(f"- gain schedule (beyond-leader-follower-ardupilot), {label}: gains matched to τ = {tau:g} s, "
                   f"poles {', '.join(f'{p:.3g}' for p in poles)}")
    out += ["", "ArduCopter GUIDED: largest speed of a setpoint turning at ω in a vertical plane within its shaping "
            "(rotating_setpoint_speed): " + ", ".join(f"ω = {w:g} rad/s: {rotating_setpoint_speed('ardupilot', w):.2g} m/s"
                                                       for w in (1.0, 2.0, 2.5, 3.0, 5.0))]
    if args.quick:
        print("\n".join(out))
        return 0
    runs: dict = {}
    out += ["", "## Paper scenarios, each response, unchanged law vs limit-aware law (τ = 1 s, caps 10 / 2.5 / 1.5 m/s)",
            "", _header("scenario / response / law")]
    for sc in (nom, lf, fail):
        for resp in RESPONSES:
            for law in ("paper", "limit_aware"):
                out.append(_row(f"{sc.name} / {resp} / {law}", variant(sc, resp, law), runs))
    heavy = {"inertia_kgm2": (2000.0, 2000.0, 4000.0)}
    out += ["", "## Heavier payload (j = 2000 kg m², 80 s)", "", _header("scenario / response / law")]
    for sc in (nom, lf):
        sc80 = _replace(sc, duration_s=80.0)
        for resp in RESPONSES:
            for law in ("paper", "limit_aware"):
                out.append(_row(f"{sc.name} heavy / {resp} / {law}", variant(sc80, resp, law, **heavy), runs))
    out += ["", "## Lag compensation (the beyond scenarios with velocity_feedback_gain and formation_gate_mps)", "",
            _header("scenario / response / law")]
    for name in ("beyond-nominal-px4-j50", "beyond-nominal-ardupilot-j50"):
        sc = load_scenario(sc_dir / f"{name}.toml")
        d = sc.network.dialect
        out.append(_row(f"{name} / {d} / limit_aware K = {sc.control.velocity_feedback_gain:g}", sc, runs))
        for change, label in (({"velocity_feedback_gain": 0.0}, "without lag compensation"),
                              ({"formation_gate_mps": 0.0}, "without formation gate")):
            out.append(_row(f"{name} / {d} / {label}", _replace(sc, control=change), runs))
        if sc.plant.autopilot_params:
            out.append(_row(f"{name} / {d} / default shaping (no autopilot_params)",
                            _replace(sc, plant={"autopilot_params": ()}), runs))
    for sc in (nom, lf):
        sc80 = _replace(sc, duration_s=80.0)
        for k in (2.0, 3.0):
            lagged = _replace(variant(sc80, "px4", "limit_aware", **heavy), control={"velocity_feedback_gain": k})
            out.append(_row(f"{sc.name} heavy / px4 / limit_aware K = {k:g}", lagged, runs))
    out += ["", "## Leader-follower with the paper's payload (j = 50): the spin (|ω| [rad/s], offsets [m], times [s])",
            ""] + leader_follower_j50_rows(lf)
    out += ["", "## Gain schedule on the attitude error (beyond-leader-follower-ardupilot)", "",
            _header("scenario / response / law")]
    c = sched.control
    out.append(_row(f"beyond-leader-follower-ardupilot / ardupilot / limit_aware τ(θ) = {c.response_time_small_s:g}"
                    f"–{c.response_time_s:g} s", sched, runs))
    for tau in (c.response_time_small_s, c.response_time_s):
        fixed = _replace(sched, control={"response_time_s": tau, "response_time_small_s": 0.0, "response_schedule_rad": 0.0})
        out.append(_row(f"beyond-leader-follower-ardupilot / ardupilot / fixed τ = {tau:g} s", fixed, runs))
    out += ["", *turnover_table(lag)]
    print("\n".join(out))
    if args.figures:
        fig_dir = Path(args.figures)
        fig_dir.mkdir(parents=True, exist_ok=True)
        for sc in (nom, lf):
            labels = [f"{sc.name} / {r} / {law}" for law in ("paper", "limit_aware") for r in RESPONSES]
            figure(runs, labels, fig_dir / f"beyond-{sc.name}.png", f"{sc.name}: j = 50 kg m²")
            labels = [f"{sc.name} heavy / {r} / {law}" for law in ("paper", "limit_aware") for r in RESPONSES]
            figure(runs, labels, fig_dir / f"beyond-{sc.name}-heavy.png", f"{sc.name}: j = 2000 kg m²")
        labels = [k for k in runs if k.startswith("beyond-nominal-px4-j50")]
        figure(runs, labels, fig_dir / "beyond-nominal-px4-j50.png", "beyond-nominal-px4-j50: j = 50 kg m², PX4")
        labels = [k for k in runs if k.startswith("beyond-leader-follower-ardupilot")]
        figure(runs, labels, fig_dir / "beyond-leader-follower-ardupilot.png",
               "beyond-leader-follower-ardupilot: j = 2000 kg m², ArduCopter, gain schedule")
        labels = [k for k in runs if k.startswith("beyond-nominal-ardupilot-j50")]
        figure(runs, labels, fig_dir / "beyond-nominal-ardupilot-j50.png",
               "beyond-nominal-ardupilot-j50: j = 50 kg m², ArduCopter, raised shaping")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
