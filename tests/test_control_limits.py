"""The limit-aware law (control.law = 'limit_aware'): matched gains, prioritized saturation, workspace,
counters, and the paper's law recovered exactly when nothing binds. Pure: no processes, no sockets."""

import dataclasses

import numpy as np
import pytest

from loadshare.agents.control import (
    FORMATION_MIN_DAMPING,
    MATCHED_G1,
    MATCHED_G2,
    AgentController,
    ControllerParams,
    LimitCounters,
    Observation,
    Saturation,
    VehicleLimits,
    attitude_error_angle,
    design_loop_gain,
    edge_laplacian_eigenvalues,
    edge_laplacian_min,
    effective_response_time,
    formation_gate,
    lag_compensated,
    matched_formation_gain,
    matched_gains,
    prioritized_saturation,
    scheduled_response_time,
)
from loadshare.bridge.formation import Formation
from loadshare.bridge.frames import quat_rotmat
from loadshare.bridge.scenario import ScenarioError, load_scenario, parse_scenario
from loadshare.tools import analysis
from loadshare.tools.reference import run_reference
from loadshare.tools.repro import _replace
from tests.test_control import assert_same_eigenvalues

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


@pytest.fixture
def nominal(scenario_dir):
    return load_scenario(scenario_dir / "paper-nominal.toml")


def _limited(sc, **control):
    return _replace(sc, control={"law": "limit_aware", **control})


# ------------------------------------------------------------------ the paper's law recovered


def test_limit_aware_without_limits_is_the_paper_law_bit_for_bit(nominal):
    sc = _replace(nominal, duration_s=3.0)
    a, b = run_reference(sc), run_reference(_limited(sc))
    assert np.array_equal(a.q, b.q) and np.array_equal(a.r, b.r) and np.array_equal(a.omega, b.omega)


def test_limit_aware_with_caps_that_never_bind_is_the_paper_law_bit_for_bit(nominal):
    sc = _replace(nominal, duration_s=3.0)
    lim = _limited(sc, speed_cap_horizontal_mps=500.0, speed_cap_up_mps=500.0, speed_cap_down_mps=500.0,
                   workspace_radius_m=900.0)
    a, b = run_reference(sc), run_reference(lim)
    assert np.array_equal(a.q, b.q) and np.array_equal(a.r, b.r)


def test_saturation_leaves_a_command_inside_every_limit_unchanged():
    lim = VehicleLimits(10.0, 2.5, 1.5, 100.0)
    att, form = np.array([1.0, -2.0, 0.0]), np.array([0.5, 0.25, 0.0])
    u, sat = prioritized_saturation(att, form, lim, IDENTITY)
    assert np.array_equal(u, att + form) and sat == Saturation(1.0, 1.0, False, False)


# ------------------------------------------------------------------ priorities and directions


def test_formation_is_cut_first_and_keeps_its_direction():
    lim = VehicleLimits(horizontal_mps=10.0)
    att, form = np.array([8.0, 0.0, 0.0]), np.array([0.0, 12.0, 0.0])
    u, sat = prioritized_saturation(att, form, lim, IDENTITY)
    assert sat.attitude_scale == 1.0 and 0.0 < sat.formation_scale < 1.0 and sat.speed and not sat.workspace
    assert np.linalg.norm(u[:2]) == pytest.approx(10.0 * (1 - lim.margin), rel=1e-12)
    np.testing.assert_allclose(u, att + sat.formation_scale * form, rtol=0, atol=1e-15)
    assert sat.formation_scale == pytest.approx(6.0 / 12.0 * (1 - 1e-6), rel=1e-5)


def test_attitude_alone_above_the_cap_drops_the_formation_and_keeps_its_direction():
    lim = VehicleLimits(horizontal_mps=10.0)
    att, form = np.array([30.0, -40.0, 0.0]), np.array([1.0, 1.0, 0.0])
    u, sat = prioritized_saturation(att, form, lim, IDENTITY)
    assert sat.formation_scale == 0.0 and sat.attitude_scale == pytest.approx(0.2 * (1 - 1e-6))
    np.testing.assert_allclose(u / np.linalg.norm(u), att / np.linalg.norm(att), rtol=0, atol=1e-15)
    assert np.linalg.norm(u) <= 10.0


def test_climb_and_descent_caps_act_in_the_world_frame_of_a_tilted_payload():
    tilt = np.array([np.cos(0.25), 0.0, np.sin(0.25), 0.0])  # 0.5 rad pitch: body x has a vertical part
    lim = VehicleLimits(horizontal_mps=10.0, up_mps=2.5, down_mps=1.5)
    rot = quat_rotmat(tilt)
    for sign in (1.0, -1.0):
        att = np.array([sign * 8.0, 0.0, 0.0])
        u, sat = prioritized_saturation(att, np.zeros(3), lim, tilt)
        w = rot @ u
        assert sat.speed and sat.attitude_scale < 1.0
        assert -1.5 <= w[2] <= 2.5 and np.linalg.norm(w[:2]) <= 10.0
        assert max(w[2] / 2.5, -w[2] / 1.5) == pytest.approx(1.0 - lim.margin, rel=1e-9)


@pytest.mark.parametrize("seed", range(5))
def test_random_commands_never_leave_the_caps(seed):
    rng = np.random.default_rng(seed)
    lim = VehicleLimits(10.0, 2.5, 1.5, 100.0)
    for _ in range(200):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        att = np.r_[rng.normal(scale=20.0, size=2), 0.0]
        form = np.r_[rng.normal(scale=20.0, size=2), 0.0]
        u, sat = prioritized_saturation(att, form, lim, q)
        w = quat_rotmat(q) @ u
        assert np.linalg.norm(w[:2]) <= 10.0 and -1.5 <= w[2] <= 2.5
        assert 0.0 <= sat.attitude_scale <= 1.0 and 0.0 <= sat.formation_scale <= 1.0
        assert sat.formation_scale == 0.0 or sat.attitude_scale == 1.0


def test_workspace_stops_outward_motion_at_the_reach_and_lets_inward_motion_pass():
    lim = VehicleLimits(workspace_radius_m=2.0, workspace_gain_per_s=0.25)
    out = np.array([1.0, 0.0, 0.0])
    u, sat = prioritized_saturation(np.zeros(3), out, lim, IDENTITY, grasp_offset=np.array([2.0, 0.0, 0.0]))
    assert sat.workspace and np.array_equal(u, np.zeros(3))
    u, sat = prioritized_saturation(np.zeros(3), -out, lim, IDENTITY, grasp_offset=np.array([2.0, 0.0, 0.0]))
    assert not sat.limited and np.array_equal(u, -out)
    # 1 m inside the reach: outward speed k_w (R − d) = 0.25 m/s
    u, sat = prioritized_saturation(np.zeros(3), out, lim, IDENTITY, grasp_offset=np.array([1.0, 0.0, 0.0]))
    assert sat.workspace and u[0] == pytest.approx(0.25)


def test_workspace_in_a_closed_loop_run_keeps_every_grasp_within_reach(nominal):
    sc = _limited(_replace(nominal, duration_s=4.0), workspace_radius_m=4.0)
    tr = run_reference(sc)
    reach = np.linalg.norm(tr.r - tr.r[0][None], axis=2).max()
    free = np.linalg.norm((run_reference(_replace(nominal, duration_s=4.0)).r - tr.r[0][None]), axis=2).max()
    assert free > 4.0, "the limit must bind for this test to mean something"
    # the outward speed is bounded exactly; sliding along the reach at up to 30 m/s for one 10 ms period
    # adds (|u| T)² / (2 R) ≈ 1 mm per sample: the grasp stays within 1 cm of the reach
    assert reach <= 4.0 + 0.01


# ------------------------------------------------------------------ gains matched to the response


def test_matched_gains_place_the_documented_normalized_poles():
    a, tau = 1.92, 1.3
    kp, kd, kq = matched_gains(a, tau)
    sigma = tau * analysis.lagged_attitude_loop_eigenvalues(a, kp, kd, kq, tau)
    g0 = MATCHED_G1**2 / (4 * MATCHED_G2)
    assert_same_eigenvalues(sigma, np.roots([1.0, 1.0, MATCHED_G2, MATCHED_G1, g0]))
    assert max(sigma.real) == pytest.approx(-0.0840, abs=5e-4)
    damping = [-s.real / abs(s) for s in sigma if abs(s.imag) > 1e-9]
    assert min(damping) >= 0.5 - 1e-3
    # robust to a loop gain 0.1 … 5 times the design (saturation scales ū down)
    for kappa in (0.1, 0.3, 1.0, 2.0, 5.0):
        assert analysis.lagged_attitude_loop_stable(kappa * a, kp, kd, kq, tau)


def test_paper_gains_lose_stability_above_the_routh_bound_and_matched_gains_keep_it(nominal):
    a = design_loop_gain(nominal)
    c = nominal.control
    tau_max = analysis.max_stable_response_time(a, c.kp, c.kd, c.kq)
    assert 0.3 < tau_max < 0.5
    assert analysis.lagged_attitude_loop_stable(a, c.kp, c.kd, c.kq, 0.9 * tau_max)
    assert not analysis.lagged_attitude_loop_stable(a, c.kp, c.kd, c.kq, 1.1 * tau_max)
    assert not analysis.lagged_rate_loop_stable(a, c.kp, c.kd, 1.0)  # k_d = 5 < τ k_p = 10
    assert analysis.lagged_attitude_loop_stable(a, *matched_gains(a, 1.0), 1.0)


@pytest.mark.parametrize("law", ["paper", "limit_aware"])
def test_numerical_linearization_with_the_velocity_lag_matches_the_quartic(nominal, law):
    ctrl = {"law": law} | ({"response_time_s": 1.0} if law == "limit_aware" else {})
    sc = _replace(nominal, plant={"velocity_lag_s": 1.0}, control=ctrl)
    kp, kd, kq, _ = AgentController(ControllerParams.from_scenario(sc, 0)).law_gains
    quartic = analysis.lagged_attitude_loop_eigenvalues(design_loop_gain(sc), kp, kd, kq, 1.0)
    lin = analysis.linearized_lagged_attitude_loop(sc)
    assert_same_eigenvalues(lin, np.concatenate([quartic, quartic]), rtol=1e-5)
    assert (max(lin.real) < 0) == (law == "limit_aware")


def test_matched_formation_gain_damps_the_slowest_mode_and_keeps_the_fastest_damped(nominal):
    lam = edge_laplacian_min(Formation.from_scenario(nominal).edges, nominal.n)
    assert lam == pytest.approx(2 - 2 * np.cos(np.pi / nominal.n))
    k = matched_formation_gain(5.0, 1.0, lam)
    assert k == pytest.approx(1.0 / (4 * lam))
    assert np.roots([1.0, 1.0, k * lam]) == pytest.approx([-0.5, -0.5], abs=1e-6)
    assert matched_formation_gain(5.0, 0.0, lam) == 5.0 and matched_formation_gain(0.1, 1.0, lam) == 0.1
    lam_max = float(edge_laplacian_eigenvalues(Formation.from_scenario(nominal).edges, nominal.n)[-1])
    k = matched_formation_gain(5.0, 1.0, lam, lam_max)
    poles = np.roots([1.0, 1.0, k * lam_max])
    assert min(-poles.real / abs(poles)) == pytest.approx(FORMATION_MIN_DAMPING)
    assert AgentController(ControllerParams.from_scenario(_limited(nominal, response_time_s=1.0), 0)).k_form == pytest.approx(k)


def test_controller_uses_matched_gains_and_keeps_the_role_scaling(scenario_dir):
    lf = load_scenario(scenario_dir / "paper-leader-follower.toml")
    sc = _limited(lf, response_time_s=1.0)
    leader, follower = AgentController(ControllerParams.from_scenario(sc, 0)), AgentController(ControllerParams.from_scenario(sc, 1))
    kp, kd, kq = matched_gains(design_loop_gain(sc), 1.0)
    assert leader.kp == pytest.approx(kp * sc.n) and leader.kd == pytest.approx(kd * sc.n) and leader.kq == kq
    assert follower.kp == 0.0 and not follower.runs_attitude


# ------------------------------------------------------------------ counters and scenario keys


def test_limit_counters_count_samples_episodes_and_the_longest_run():
    c = LimitCounters()
    speed = Saturation(1.0, 0.5, True, False)
    ws = Saturation(0.5, 0.0, False, True)
    for s in (None, speed, speed, None, speed, ws, ws, ws, None):
        c.add(s)
    f = c.as_fields(0.01)
    assert f["limit_samples"] == 9 and f["limit_speed_samples"] == 3 and f["limit_speed_episodes"] == 2
    assert f["limit_speed_longest_s"] == 0.02 and f["limit_workspace_longest_s"] == 0.03
    assert f["limit_workspace_episodes"] == 1 and f["limit_attitude_cut_samples"] == 3


def _doc(**control):
    return {"scenario": {"name": "x"}, "control": control}


def test_limit_keys_need_the_limit_aware_law():
    with pytest.raises(ScenarioError, match=r"control.speed_cap_horizontal_mps = 10.0 needs control.law = 'limit_aware'"):
        parse_scenario(_doc(speed_cap_horizontal_mps=10.0))
    with pytest.raises(ScenarioError, match=r"control.law = 'fast' is out of range"):
        parse_scenario(_doc(law="fast"))
    with pytest.raises(ScenarioError, match=r"control.workspace_radius_m = -1.0 is out of range"):
        parse_scenario(_doc(law="limit_aware", workspace_radius_m=-1.0))
    sc = parse_scenario(_doc(law="limit_aware", speed_cap_horizontal_mps=10, response_time_s=1.0))
    lim = VehicleLimits.from_scenario(sc)
    assert lim.horizontal_mps == 10.0 and lim.workspace_gain_per_s == 0.25
    assert dataclasses.replace(lim, margin=0.0).up_mps == 0.0


# ------------------------------------------------------------------ lag compensation and formation gate


def test_lag_compensation_makes_a_first_order_response_act_as_tau_over_k():
    """v̇ = (u − v)/τ with u = v + K (u_d − v): a step of u_d reaches 63 % after τ/K (exact first order)."""
    tau, k, dt = 1.0, 3.0, 1e-4
    lim = VehicleLimits(velocity_feedback_gain=k)
    u_d, v = np.array([1.0, 0.0, 0.0]), np.zeros(3)
    t = 0.0
    while v[0] < 1.0 - np.exp(-1.0):
        u, cut = lag_compensated(u_d, v, lim, IDENTITY)
        assert not cut
        v = v + dt * (u - v) / tau
        t += dt
    assert t == pytest.approx(tau / k, abs=2e-4)
    assert effective_response_time(tau, k) == tau / k and effective_response_time(tau, 0.0) == tau


def test_lag_compensation_off_or_unity_returns_the_command():
    u_d, v = np.array([0.3, -0.2, 0.0]), np.array([1.0, 1.0, 0.0])
    for k in (0.0, 1.0):
        u, cut = lag_compensated(u_d, v, VehicleLimits(velocity_feedback_gain=k), IDENTITY)
        assert u is u_d and not cut


def test_lag_compensation_keeps_every_cap_and_the_overdrive_direction():
    rng = np.random.default_rng(7)
    lim = VehicleLimits(horizontal_mps=10.0, up_mps=2.5, down_mps=1.5, velocity_feedback_gain=3.0)
    for _ in range(300):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        u_d, _ = prioritized_saturation(rng.normal(scale=8, size=3), rng.normal(scale=3, size=3), lim, q)
        v = rng.normal(scale=4, size=3)
        u, cut = lag_compensated(u_d, v, lim, q)
        w = quat_rotmat(q) @ u
        assert np.hypot(w[0], w[1]) <= 10.0 and w[2] <= 2.5 and -w[2] <= 1.5  # world z up: climb ≤ 2.5
        over = u - u_d
        if np.linalg.norm(over) > 1e-12:  # along (u_d − v), never beyond K − 1 times it
            d = u_d - v
            assert np.linalg.norm(np.cross(over, d)) <= 1e-9 * np.linalg.norm(d) ** 2 and over @ d > 0
            assert np.linalg.norm(over) <= 2.0 * np.linalg.norm(d) + 1e-12
        if not cut:
            assert np.allclose(u, v + 3.0 * (u_d - v))


def test_formation_gate_weights_the_formation_by_what_the_attitude_term_asks():
    assert formation_gate(np.zeros(3), 0.5) == 1.0
    assert formation_gate(np.array([0.3, 0.4, 0.0]), 1.0) == pytest.approx(0.5)
    assert formation_gate(np.array([0.0, 2.0, 0.0]), 0.5) == 0.0


def test_controller_with_lag_compensation_matches_rate_gains_to_tau_over_k_and_formation_to_tau(nominal):
    sc = _limited(nominal, response_time_s=1.0, velocity_feedback_gain=3.0)
    c = AgentController(ControllerParams.from_scenario(sc, 0))
    kp, kd, kq = matched_gains(design_loop_gain(sc), 1.0 / 3.0)
    assert c.law_gains[:3] == pytest.approx((kp, kd, kq))
    assert c.k_form == AgentController(ControllerParams.from_scenario(_limited(nominal, response_time_s=1.0), 0)).k_form
    # the command is v + K (u_d − v): with the agent's own velocity it differs, without it (None) it is u_d
    obs = dict(t=0.0, q=IDENTITY, omega=np.array([0.0, 0.1, 0.0]), rel={})
    u_d = AgentController(ControllerParams.from_scenario(sc, 0)).step(Observation(**obs))
    v = np.array([0.05, 0.0, 0.0])
    u = AgentController(ControllerParams.from_scenario(sc, 0)).step(Observation(**obs, velocity=v))
    assert u == pytest.approx(v + 3.0 * (u_d - v))


def test_new_limit_keys_need_the_limit_aware_law_and_a_valid_range():
    with pytest.raises(ScenarioError, match=r"control.velocity_feedback_gain = 3.0 needs control.law = 'limit_aware'"):
        parse_scenario(_doc(velocity_feedback_gain=3.0))
    with pytest.raises(ScenarioError, match=r"control.velocity_feedback_gain = 0.5 is out of range"):
        parse_scenario(_doc(law="limit_aware", velocity_feedback_gain=0.5))
    with pytest.raises(ScenarioError, match=r"control.formation_gate_mps = 0.5 needs control.law = 'limit_aware'"):
        parse_scenario(_doc(formation_gate_mps=0.5))
    lim = VehicleLimits.from_scenario(parse_scenario(_doc(law="limit_aware", velocity_feedback_gain=3.0,
                                                          formation_gate_mps=0.5)))
    assert lim.velocity_feedback_gain == 3.0 and lim.formation_gate_mps == 0.5


def test_numerical_linearization_with_lag_compensation_is_the_quartic_at_tau_over_k(nominal):
    sc = _replace(nominal, plant={"velocity_lag_s": 1.0},
                  control={"law": "limit_aware", "response_time_s": 1.0, "velocity_feedback_gain": 3.0})
    kp, kd, kq, _ = AgentController(ControllerParams.from_scenario(sc, 0)).law_gains
    quartic = analysis.lagged_attitude_loop_eigenvalues(design_loop_gain(sc), kp, kd, kq, 1.0 / 3.0)
    assert_same_eigenvalues(analysis.linearized_lagged_attitude_loop(sc), np.concatenate([quartic, quartic]), rtol=1e-5)
    # the pole sum is −K/τ, no longer −1/τ
    assert quartic.sum().real == pytest.approx(-3.0)


def test_min_peak_swing_bounds_what_any_controller_can_do():
    b, x0 = 8 * 9.81 / 50.0, float(np.hypot(1.5, 0.5))
    # ArduCopter's envelope (WPNAV_ACCEL 2.5 m/s², PSC_JERK_XY 5 m/s³): the paper's payload must turn past π
    assert analysis.min_peak_swing(b, x0, 2.66, 5.4, 10.0, dt=0.05) > np.pi
    # a 40 × heavier payload: a few hundredths of a radian
    assert analysis.min_peak_swing(b / 40.0, x0, 2.66, 5.4, 10.0, dt=0.05) < 0.1
    # more acceleration can only help, an instant response helps most
    px4 = analysis.min_peak_swing(b, x0, 6.76, 26.0, 10.0, dt=0.05)
    assert analysis.min_peak_swing(b, x0, 9.81, 1e4, 10.0, dt=0.05) < px4 < np.pi
    assert analysis.min_peak_swing(b, x0, 0.5, 1.0, 1.0, horizon_s=2.0, dt=0.05) is None  # cannot stop in 2 s


def test_leader_only_bound_is_the_all_am_bound_with_one_ams_authority():
    """Only the leader moves: θ̈ = (b/n) x_L, the all-AM problem with the envelope divided by n."""
    n, b, x0 = 8, 8 * 9.81 / 50.0, float(np.hypot(1.5, 0.5))
    acc, jerk = 6.76, 26.0  # PX4's envelope (tools/beyond.py response_envelope)
    lo = analysis.min_peak_swing_leader_follower(b, x0, n, acc, jerk, 10.0, horizon_s=20.0, dt=0.1)
    assert lo == pytest.approx(analysis.min_peak_swing(b, x0, acc / n, jerk / n, 10.0 / n, horizon_s=20.0, dt=0.1),
                               rel=1e-6)
    everyone = analysis.min_peak_swing(b, x0, acc, jerk, 10.0, horizon_s=20.0, dt=0.1)
    assert lo > 2 * np.pi > np.pi > everyone  # the leader alone: more than a full turn; all AMs: less than a half
    assert analysis.min_peak_swing_leader_follower(b / 40.0, x0, n, acc, jerk, 10.0, horizon_s=20.0, dt=0.1) < 0.3


def test_followers_running_the_formation_law_pass_part_of_the_leaders_motion_on(scenario_dir):
    n, b, x0, acc, jerk = 8, 8 * 9.81 / 50.0, float(np.hypot(1.5, 0.5)), 6.76, 26.0
    form = Formation.from_scenario(load_scenario(scenario_dir / "paper-leader-follower.toml"))
    d = np.zeros((n, len(form.edges)))
    for k, (tail, head) in enumerate(form.edges):
        d[tail, k], d[head, k] = -1.0, 1.0
    lap = d @ d.T

    def bound(k_form, tau_f=0.0, horizon_s=20.0, dt=0.1):
        return analysis.min_peak_swing_leader_follower(b, x0, n, acc, jerk, 10.0, lap, k_form, tau_f,
                                                       horizon_s=horizon_s, dt=dt)

    alone = analysis.min_peak_swing_leader_follower(b, x0, n, acc, jerk, 10.0, lap, 0.0, horizon_s=20.0, dt=0.1)
    everyone = analysis.min_peak_swing(b, x0, acc, jerk, 10.0, horizon_s=20.0, dt=0.1)
    table_i = bound(5.0)
    assert everyone < bound(20.0) < table_i < alone  # stiffer followers help, never beyond all AMs moving
    assert table_i > np.pi  # Table I's followers, even flying their command at once: the payload turns over
    assert table_i < bound(5.0, tau_f=1.0 / 3.0)  # a lagging follower passes less on
    assert bound(0.5) is None  # slowest formation mode k λ_min = 0.08 /s: not at rest within 20 s
    assert bound(0.5, horizon_s=80.0, dt=0.2) is not None  # (the coarser step: a 400-step program, not 800)


def test_lag_compensation_keeps_the_workspace():
    lim = VehicleLimits(workspace_radius_m=1.0, workspace_gain_per_s=0.5, velocity_feedback_gain=4.0)
    e = np.array([0.9, 0.0, 0.0])  # 0.1 m from the reach: outward speed allowed 0.05 m/s
    u_d, _ = prioritized_saturation(np.array([0.04, 0.0, 0.0]), np.zeros(3), lim, IDENTITY, e)
    u, cut = lag_compensated(u_d, np.zeros(3), lim, IDENTITY, e)
    assert cut and u[0] == pytest.approx(0.05) and u[0] > u_d[0]
    u, cut = lag_compensated(np.array([-0.2, 0.0, 0.0]), np.zeros(3), lim, IDENTITY, e)  # inward: not cut
    assert not cut and u == pytest.approx([-0.8, 0.0, 0.0])


def test_beyond_quick_prints_the_leader_follower_bounds(capsys):
    """`python -m loadshare.tools.beyond --quick` prints the leader-follower bound table of the docs."""
    from loadshare.tools import beyond  # noqa: PLC0415 - the CLI module, only here

    assert beyond.main(["--quick"]) == 0
    rows = {}
    for line in capsys.readouterr().out.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) == 6 and cells[0] in ("px4", "ardupilot"):
            rows[cells[0], float(cells[1])] = [float(c) for c in cells[2:]]
    assert set(rows) == {(d, j) for d in ("px4", "ardupilot") for j in (50.0, 2000.0)}, rows
    for (d, j), (everyone, alone, table_i, lagged) in rows.items():
        assert everyone < table_i < lagged < alone, (d, j)
        if j == 50.0:  # the paper's payload: past π for every leader-only variant, on both stacks
            assert min(alone, table_i, lagged) > np.pi, (d, j)
        else:
            assert alone < 1.0, (d, j)


# ------------------------------------------------------------------ gain schedule on the attitude error


def test_scheduled_response_time_goes_from_the_small_signal_to_the_large_signal_time():
    assert scheduled_response_time(0.0, 1.3, 0.8, 0.2) == 0.8
    assert scheduled_response_time(0.1, 1.3, 0.8, 0.2) == pytest.approx(1.05)
    assert scheduled_response_time(0.2, 1.3, 0.8, 0.2) == pytest.approx(1.3)
    assert scheduled_response_time(2.5, 1.3, 0.8, 0.2) == pytest.approx(1.3)
    tilt = np.array([np.cos(0.15), np.sin(0.15), 0.0, 0.0])  # 0.3 rad about x
    assert attitude_error_angle(tilt, IDENTITY) == pytest.approx(0.3)
    assert attitude_error_angle(-tilt, IDENTITY) == pytest.approx(0.3)  # q and −q are one attitude
    assert attitude_error_angle(IDENTITY, IDENTITY) == 0.0


def test_controller_with_a_gain_schedule_matches_its_gains_to_the_attitude_error(scenario_dir):
    lf = load_scenario(scenario_dir / "paper-leader-follower.toml")
    sc = _limited(lf, response_time_s=1.3, response_time_small_s=0.8, response_schedule_rad=0.2)
    a = design_loop_gain(sc)
    leader, follower = (AgentController(ControllerParams.from_scenario(sc, i)) for i in (0, 1))
    fixed = AgentController(ControllerParams.from_scenario(_limited(lf, response_time_s=1.3), 0))
    assert leader.law_gains == fixed.law_gains and leader.k_form == fixed.k_form  # the formation keeps τ
    omega = np.array([0.0, 0.05, 0.0])
    for theta, tau in ((0.0, 0.8), (0.1, 1.05), (0.6, 1.3)):
        q = np.array([np.cos(theta / 2), 0.0, np.sin(theta / 2), 0.0])
        leader.step(Observation(t=0.0, q=q, omega=omega, rel={}))
        kp, kd, kq = matched_gains(a, tau)
        assert (leader.kp, leader.kd, leader.kq) == pytest.approx((kp * sc.n, kd * sc.n, kq)), theta
    # far from upright it commands exactly what the fixed design at τ commands
    q = np.array([np.cos(0.3), 0.0, np.sin(0.3), 0.0])
    obs = Observation(t=0.0, q=q, omega=omega, rel={})
    fresh = AgentController(ControllerParams.from_scenario(sc, 0))
    assert fresh.step(obs) == pytest.approx(fixed.step(obs))
    follower.step(obs)
    assert follower.kp == 0.0 and not follower.runs_attitude


def test_gain_schedule_keys_need_each_other_and_the_limit_aware_law():
    with pytest.raises(ScenarioError, match=r"control.response_time_small_s = 0.8 needs control.law = 'limit_aware'"):
        parse_scenario(_doc(response_time_small_s=0.8, response_schedule_rad=0.2))
    with pytest.raises(ScenarioError, match=r"control.response_time_small_s = 0.8 needs control.response_schedule_rad > 0"):
        parse_scenario(_doc(law="limit_aware", response_time_s=1.3, response_time_small_s=0.8))
    with pytest.raises(ScenarioError, match=r"control.response_schedule_rad = 0.2 needs control.response_time_small_s > 0"):
        parse_scenario(_doc(law="limit_aware", response_time_s=1.3, response_schedule_rad=0.2))
    with pytest.raises(ScenarioError, match=r"control.response_time_small_s = 0.8 needs control.response_time_s > 0"):
        parse_scenario(_doc(law="limit_aware", response_time_small_s=0.8, response_schedule_rad=0.2))
    with pytest.raises(ScenarioError, match=r"control.response_schedule_rad = -0.1 is out of range"):
        parse_scenario(_doc(law="limit_aware", response_time_s=1.3, response_time_small_s=0.8,
                            response_schedule_rad=-0.1))
    off = ControllerParams.from_scenario(parse_scenario(_doc(law="limit_aware", response_time_s=1.3)), 0)
    assert off.schedule is None


def test_numerical_linearization_with_a_gain_schedule_is_the_quartic_at_the_small_signal_time(nominal):
    sc = _replace(nominal, plant={"velocity_lag_s": 0.8},
                  control={"law": "limit_aware", "response_time_s": 1.3, "response_time_small_s": 0.8,
                           "response_schedule_rad": 0.2})
    quartic = analysis.lagged_attitude_loop_eigenvalues(design_loop_gain(sc), *matched_gains(design_loop_gain(sc), 0.8),
                                                        0.8)
    assert_same_eigenvalues(analysis.linearized_lagged_attitude_loop(sc), np.concatenate([quartic, quartic]), rtol=1e-5)
    # the matched normalized poles at τ₀: the slowest decays at 0.084/τ₀, not 0.084/τ
    assert max(quartic.real) == pytest.approx(-0.0840 / 0.8, rel=2e-2)
