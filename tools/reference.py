"""The in-process reference run: plant and n controllers in one loop, no sockets.

The loop is the contract every other run reproduces (the lockstep MAVLink/Zenoh
run must match it to float32 precision): at each control sample t_k = k·Ts

1. every agent observes the truth (q, ω, and r_j − r_i of its graph neighbours);
2. each computes u_i (:class:`~loadshare.agents.control.AgentController`);
3. the plant integrates ``substeps`` RK4 steps with u held (zero-order hold): with
   ``plant.vehicle_response = 'autopilot'`` each AM flies what its dialect's motion model makes
   of the setpoint v_NED = C_FLIP R(q) u_i (plant/motion.py), exactly as the plant's vehicles do.

The sample at t_k is recorded before u_k is applied.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from loadshare.agents.control import AgentController, ControllerParams, Observation
from loadshare.agents.lifecycle import lifecycle_class
from loadshare.bridge.formation import Formation
from loadshare.bridge.frames import C_FLIP, rotate, rotate_inverse
from loadshare.bridge.mav import mavlink
from loadshare.bridge.records import Trajectory, TruthRecorder
from loadshare.bridge.scenario import Scenario
from loadshare.plant.dynamics import Plant
from loadshare.plant.motion import make_motion, scenario_params

__all__ = ["run_reference", "observations", "plant_speed_caps"]


def observations(controllers: list[AgentController], t: float, q: np.ndarray, omega: np.ndarray, r: np.ndarray,
                 r0: np.ndarray | None = None, v: np.ndarray | None = None) -> list[Observation]:
    """The exact (noise-free, float64) observation of every agent at one sample.

    ``r0``: the start positions (home points of the grasps); given, each observation carries its
    grasp offset r_i − r_i(0) for the limit-aware law's workspace; ``v`` (the AMs' flown velocities ṙ_i
    [m/s, body]), given, its own velocity for the lag compensation.
    """
    return [
        Observation(t=t, q=q, omega=omega, rel={j: r[j] - r[c.agent] for j in c.neighbours},
                    grasp_offset=None if r0 is None else r[c.agent] - r0[c.agent],
                    velocity=None if v is None else v[c.agent])
        for c in controllers
    ]


def plant_speed_caps(sc: Scenario) -> tuple[float, float, float]:
    """The speed caps [m/s] (horizontal, up, down) an agent reads from a plant vehicle of ``sc``
    (``control.speed_caps_from = 'autopilot'``): its lifecycle's cap parameters, valued as the plant's
    motion model holds them (firmware defaults and ``[plant.autopilot_params]``).

    Raises
    ------
    ValueError
        The dialect's vehicle has no such parameter, or its value is no speed cap (as the agent would fail).
    """
    spec = lifecycle_class(sc.network.dialect).speed_cap_params
    if spec is None:
        raise ValueError(f"no speed-cap parameters are known for autopilot {sc.network.dialect!r}")
    held = make_motion(sc.network.dialect, scenario_params(sc)).params
    return spec.caps({n: (float(getattr(held, n)), mavlink.MAV_PARAM_TYPE_REAL32)
                      for n in spec.names if hasattr(held, n)})


def run_reference(sc: Scenario, truth_path: str | Path | None = None, controllers: list | None = None) -> Trajectory:
    """Run the closed loop of a scenario in-process.

    Parameters
    ----------
    sc : Scenario
        The scenario.
    truth_path : path, optional
        If given, the truth CSV is written there as the run goes.
    controllers : list, optional
        One controller per AM to run instead of the scenario's (analysis of other laws, e.g.
        tools/beyond.py ``BestEffortAM``): each has ``agent``, ``neighbours`` and ``step(Observation)``
        → u_i [m/s, body]. Default: :class:`AgentController` of the scenario's parameters.

    Returns
    -------
    Trajectory
        steps + 1 samples at the control rate (t = 0 … duration).
    """
    formation = Formation.from_scenario(sc)
    plant = Plant.from_scenario(sc, formation=formation)
    params = [ControllerParams.from_scenario(sc, i, formation) for i in range(sc.n)]
    if sc.control.law == "limit_aware" and sc.control.speed_caps_from == "autopilot":
        caps = plant_speed_caps(sc)
        params = [p.with_speed_caps(*caps) for p in params]
    if controllers is None:
        controllers = [AgentController(p) for p in params]
    elif len(controllers) != sc.n:
        raise ValueError(f"controllers: {len(controllers)} given, the scenario has {sc.n} AMs")
    motions = None
    if sc.plant.vehicle_response == "autopilot":
        over = scenario_params(sc)
        motions = [make_motion(sc.network.dialect, over) for _ in range(sc.n)]
        for m in motions:  # as the plant's vehicles: powered on disarmed, then flown in the air
            m.disarmed()
            m.in_air = True
    steps, sub = sc.steps, sc.substeps
    T = steps + 1
    ts = np.empty(T)
    qs = np.empty((T, 4))
    ws = np.empty((T, 3))
    rs = np.empty((T, sc.n, 3))
    vs = np.empty((T, sc.n, 3))
    rec = TruthRecorder(truth_path, sc.n, flush_every=200) if truth_path else None
    try:
        u = np.zeros((sc.n, 3))
        r0 = plant.state.r.copy() if sc.control.workspace_radius_m > 0.0 else None
        feed_v = sc.control.velocity_feedback_gain > 0.0
        for k in range(T):
            s = plant.state
            t = k * sc.control_period_s
            ts[k], qs[k], ws[k], rs[k], vs[k] = t, s.q, s.omega, s.r, s.v
            if rec:
                rec.write(t, s.q, s.omega, s.r, s.v)
            if k == steps:
                break
            for i, obs in enumerate(observations(controllers, t, s.q, s.omega, s.r, r0, s.v if feed_v else None)):
                u[i] = controllers[i].step(obs)
            if motions is None:
                plant.advance(u, sub)
            else:
                q = s.q.copy()
                mean = np.array([rotate_inverse(q, C_FLIP @ m.step(C_FLIP @ rotate(q, ui), sc.control_period_s))
                                 for m, ui in zip(motions, u, strict=True)])
                end = np.array([rotate_inverse(q, C_FLIP @ m.state.vel) for m in motions])
                plant.advance(mean, sub, v_end=end)
    finally:
        if rec:
            rec.close()
    return Trajectory(ts, qs, ws, rs, vs)
