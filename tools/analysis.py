"""Closed-loop eigenvalues: numerical linearization of the implemented laws vs analytic forms.

The linearizations use the real code (``plant.dynamics.state_derivative`` and the
laws of ``agents.control``) in continuous time with the true ω̇ (what the paper's
analysis assumes), around the equilibrium ω = 0, AMs on the reference polygon
centred at the true COM, q = q_d = identity. Only the x/y axes are kept: about z
there is no torque (the paper removes it too).

Analytic forms, with a = F²/j for u_i = ū/n ('split', the paper's text) or
a = n F²/j for u_i = ū ('full'):

* rate loop (eq. 9), per axis: λ² + a k_d λ + a k_p = 0,
  λ = (−a k_d ± √(a² k_d² − 4 a k_p)) / 2. The paper's eq. 10 is this with
  a = n F²/j, i.e. the 'full' allocation.
* rate + attitude loop (eqs. 7 + 20), per axis, with θ-small:
  s³ + a k_d s² + a (k_p + k_d k_q / 2) s + a k_p k_q / 2 = 0,
  stable iff k_d (k_p + k_d k_q / 2) a > k_p k_q / 2 (Routh–Hurwitz).
* with a first-order velocity response of time constant τ (v̇_i = (u_i − v_i)/τ, beyond the paper):
  rate loop τ s³ + s² + a k_d s + a k_p, stable iff k_d > τ k_p; rate + attitude loop
  τ s⁴ + s³ + a k_d s² + a (k_p + k_d k_q/2) s + a k_p k_q/2, stable iff every coefficient is
  positive, a₃a₂ > a₄a₁ and a₃a₂a₁ > a₄a₁² + a₃²a₀ (Routh–Hurwitz for a quartic). With the
  limit-aware law's lag compensation u = v + K (u_d − v) the response acts as τ/K: the same quartic
  with τ/K (the numerical linearization feeds the AMs' velocity back and checks it).
* :func:`min_peak_swing`: the smallest attitude excursion any controller can have when the AM centroid
  can only accelerate so fast (a linear program over the acceleration history).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import expm
from scipy.optimize import linprog

from loadshare.agents.control import ControllerParams, VehicleLimits, attitude_law, lag_compensated, rate_law
from loadshare.bridge.formation import Formation
from loadshare.bridge.scenario import Scenario
from loadshare.plant.dynamics import PlantParams, state_derivative

__all__ = [
    "loop_gain",
    "eq10_paper",
    "rate_loop_eigenvalues",
    "attitude_loop_eigenvalues",
    "attitude_loop_stable",
    "numerical_jacobian",
    "linearized_rate_loop",
    "linearized_attitude_loop",
    "lagged_rate_loop_stable",
    "lagged_attitude_loop_coefficients",
    "lagged_attitude_loop_eigenvalues",
    "lagged_attitude_loop_stable",
    "max_stable_response_time",
    "linearized_lagged_attitude_loop",
    "min_peak_swing",
    "min_peak_swing_leader_follower",
]


def loop_gain(sc: Scenario, axis: int = 0) -> float:
    """a = F²/j_axis ('split') or n F²/j_axis ('full') [1/(s² · (m/s per rad/s))]."""
    j = sc.payload.inertia_kgm2[axis]
    a = sc.force_n**2 / j
    return a * sc.n if sc.control.rate_allocation == "full" else a


def eq10_paper(force_n: float, kp: float, kd: float, j: float, n: int) -> np.ndarray:
    """The paper's eq. 10 verbatim: (−F² k_d n ± √(F⁴ k_d² n² − 4 F² j k_p n)) / (2 j)."""
    disc = complex(force_n**4 * kd**2 * n**2 - 4 * force_n**2 * j * kp * n)
    root = np.sqrt(disc)
    return np.array([(-force_n**2 * kd * n + root) / (2 * j), (-force_n**2 * kd * n - root) / (2 * j)])


def rate_loop_eigenvalues(a: float, kp: float, kd: float) -> np.ndarray:
    """Roots of λ² + a k_d λ + a k_p (one axis of eq. 9)."""
    return np.roots([1.0, a * kd, a * kp]).astype(complex)


def attitude_loop_eigenvalues(a: float, kp: float, kd: float, kq: float) -> np.ndarray:
    """Roots of s³ + a k_d s² + a (k_p + k_d k_q/2) s + a k_p k_q/2 (one axis, eqs. 7 + 20)."""
    return np.roots([1.0, a * kd, a * (kp + kd * kq / 2.0), a * kp * kq / 2.0]).astype(complex)


def attitude_loop_stable(a: float, kp: float, kd: float, kq: float) -> bool:
    """Routh–Hurwitz condition of the cubic above: a k_d (k_p + k_d k_q/2) a > a k_p k_q/2."""
    return a * kd * (kp + kd * kq / 2.0) > kp * kq / 2.0


def numerical_jacobian(f, x0: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """Central-difference Jacobian of f at x0."""
    x0 = np.asarray(x0, dtype=float)
    f0 = np.asarray(f(x0))
    jac = np.empty((f0.size, x0.size))
    for k in range(x0.size):
        d = np.zeros_like(x0)
        d[k] = eps
        jac[:, k] = (np.asarray(f(x0 + d)) - np.asarray(f(x0 - d))) / (2 * eps)
    return jac


def _closed_loop(sc: Scenario, with_attitude: bool):
    """f(x) for x = (q_x, q_y, ω_x, ω_y, c_x, c_y) (attitude) or (ω_x, ω_y, c_x, c_y) (rate only)."""
    params = PlantParams.from_scenario(sc)
    ref = np.zeros((sc.n, 3))
    rr = Formation.from_scenario(sc).reference_positions()
    ref[:, :2] = rr - rr.mean(axis=0)  # polygon centred at the true COM
    c = sc.control
    alloc = 1.0 if c.rate_allocation == "full" else 1.0 / sc.n
    q_d = np.array([1.0, 0.0, 0.0, 0.0])

    def f(x: np.ndarray) -> np.ndarray:
        if with_attitude:
            qx, qy, wx, wy, cx, cy = x
        else:
            qx = qy = 0.0
            wx, wy, cx, cy = x
        q = np.array([1.0, qx, qy, 0.0])
        q = q / np.linalg.norm(q)
        omega = np.array([wx, wy, 0.0])
        r = ref + np.array([cx, cy, 0.0])
        omega_dot = state_derivative(params, q, omega, r, r * 0, np.zeros_like(r))[1]
        if with_attitude:
            omega_d, omega_d_dot = attitude_law(q, omega, q_d, c.kq)
        else:
            omega_d = omega_d_dot = np.zeros(3)
        ubar = rate_law(sc.force_n, c.kp, c.kd, omega_d, omega, omega_d_dot, omega_dot)
        u = np.tile(alloc * ubar, (sc.n, 1))  # every AM applies the same stabilizing term
        q_dot, w_dot, r_dot, _ = state_derivative(params, q, omega, r, r * 0, u)
        c_dot = r_dot.mean(axis=0)
        core = [w_dot[0], w_dot[1], c_dot[0], c_dot[1]]
        return np.array(([q_dot[1], q_dot[2]] if with_attitude else []) + core)

    return f


def linearized_rate_loop(sc: Scenario) -> np.ndarray:
    """Eigenvalues of the numerically linearized rate loop (x/y axes, 4 states)."""
    return np.linalg.eigvals(numerical_jacobian(_closed_loop(sc, False), np.zeros(4)))


def linearized_attitude_loop(sc: Scenario) -> np.ndarray:
    """Eigenvalues of the numerically linearized rate + attitude loop (x/y axes, 6 states)."""
    return np.linalg.eigvals(numerical_jacobian(_closed_loop(sc, True), np.zeros(6)))


# ------------------------------------------------------------------ with the AMs' velocity response


def lagged_rate_loop_stable(a: float, kp: float, kd: float, tau: float) -> bool:
    """Routh–Hurwitz of τ s³ + s² + a k_d s + a k_p (rate loop, first-order velocity response): k_d > τ k_p."""
    return a > 0 and kp > 0 and kd > tau * kp


def lagged_attitude_loop_coefficients(a: float, kp: float, kd: float, kq: float, tau: float) -> np.ndarray:
    """[a₄, a₃, a₂, a₁, a₀] of τ s⁴ + s³ + a k_d s² + a (k_p + k_d k_q/2) s + a k_p k_q/2."""
    return np.array([tau, 1.0, a * kd, a * (kp + kd * kq / 2.0), a * kp * kq / 2.0])


def lagged_attitude_loop_eigenvalues(a: float, kp: float, kd: float, kq: float, tau: float) -> np.ndarray:
    """Roots of the quartic above (the cubic of :func:`attitude_loop_eigenvalues` when τ = 0)."""
    c = lagged_attitude_loop_coefficients(a, kp, kd, kq, tau)
    return np.roots(c if tau > 0 else c[1:]).astype(complex)


def lagged_attitude_loop_stable(a: float, kp: float, kd: float, kq: float, tau: float) -> bool:
    """Routh–Hurwitz of the quartic: a_k > 0, a₃a₂ > a₄a₁, a₃a₂a₁ > a₄a₁² + a₃²a₀ (τ = 0: the cubic's)."""
    if tau <= 0:
        return attitude_loop_stable(a, kp, kd, kq)
    a4, a3, a2, a1, a0 = lagged_attitude_loop_coefficients(a, kp, kd, kq, tau)
    return bool(min(a4, a3, a2, a1, a0) > 0 and a3 * a2 > a4 * a1 and a3 * a2 * a1 > a4 * a1 * a1 + a3 * a3 * a0)


def max_stable_response_time(a: float, kp: float, kd: float, kq: float) -> float:
    """Largest τ [s] for which the quartic stays stable (its Routh conditions solved for τ).

    a₃a₂ > a₄a₁ gives τ < a k_d / (a (k_p + k_d k_q/2)); a₃a₂a₁ > a₄a₁² + a₀ gives
    τ < (a₂a₁ − a₀)/a₁². The bound is the smaller (0 if the cubic itself is unstable).
    """
    if not attitude_loop_stable(a, kp, kd, kq):
        return 0.0
    a2, a1, a0 = a * kd, a * (kp + kd * kq / 2.0), a * kp * kq / 2.0
    return float(min(a2 / a1, (a2 * a1 - a0) / (a1 * a1)))


def linearized_lagged_attitude_loop(sc: Scenario) -> np.ndarray:
    """Eigenvalues of the numerically linearized rate + attitude loop with the plant's first-order
    velocity response τ = ``plant.velocity_lag_s`` > 0 and the scenario's controller gains (the
    limit-aware law's matched gains, at θ = 0 of its gain schedule, and lag compensation when it has them): states
    (q_x, q_y, ω_x, ω_y, c_x, c_y, v_x, v_y)."""
    params = PlantParams.from_scenario(sc)
    if params.velocity_lag_s <= 0:
        raise ValueError("linearized_lagged_attitude_loop needs plant.velocity_lag_s > 0")
    p = ControllerParams.from_scenario(sc, 0)
    # with a gain schedule the gains at the equilibrium (θ = 0): the schedule's change of gain multiplies terms
    # that vanish there, so it does not enter the linearization
    kp, kd, kq = p.schedule.gains(0.0) if p.schedule is not None else p.law_gains[:3]
    comp = VehicleLimits(velocity_feedback_gain=sc.control.velocity_feedback_gain if sc.control.law == "limit_aware"
                         else 0.0)
    ref = np.zeros((sc.n, 3))
    rr = Formation.from_scenario(sc).reference_positions()
    ref[:, :2] = rr - rr.mean(axis=0)
    alloc = 1.0 if sc.control.rate_allocation == "full" else 1.0 / sc.n
    q_d = np.array([1.0, 0.0, 0.0, 0.0])

    def f(x: np.ndarray) -> np.ndarray:
        qx, qy, wx, wy, cx, cy, vx, vy = x
        q = np.array([1.0, qx, qy, 0.0])
        q = q / np.linalg.norm(q)
        omega = np.array([wx, wy, 0.0])
        r = ref + np.array([cx, cy, 0.0])
        v = np.tile(np.array([vx, vy, 0.0]), (sc.n, 1))
        omega_dot = state_derivative(params, q, omega, r, v, np.zeros_like(r))[1]
        omega_d, omega_d_dot = attitude_law(q, omega, q_d, kq)
        ubar = rate_law(sc.force_n, kp, kd, omega_d, omega, omega_d_dot, omega_dot)
        u = np.tile(lag_compensated(alloc * ubar, v[0], comp, q)[0], (sc.n, 1))
        q_dot, w_dot, r_dot, v_dot = state_derivative(params, q, omega, r, v, u)
        c_dot, vbar_dot = r_dot.mean(axis=0), v_dot.mean(axis=0)
        return np.array([q_dot[1], q_dot[2], w_dot[0], w_dot[1], c_dot[0], c_dot[1], vbar_dot[0], vbar_dot[1]])

    return np.linalg.eigvals(numerical_jacobian(f, np.zeros(8)))


def min_peak_swing(b: float, offset_m: float, accel_mps2: float, jerk_mps3: float, speed_mps: float,
                   horizon_s: float = 10.0, dt: float = 0.02) -> float | None:
    """Smallest peak attitude excursion max_t |θ(t)| [rad] with which any controller can bring the payload
    to rest upright, when the AM centroid can accelerate at most ``accel_mps2``, change its acceleration
    at most ``jerk_mps3`` and fly at most ``speed_mps``; None if no such motion exists within the horizon.

    One axis, small-angle body dynamics of eq. 3 with the AMs' common motion as input: the centroid offset
    x from the true COM (x(0) = ``offset_m``, at rest) turns the payload at θ̈ = b x, b = n F / j
    [rad/s² per m]; the centroid's acceleration a (piecewise constant over ``dt``) is the decision. The
    linear program minimizes p subject to |θ_k| ≤ p, |ẋ_k| ≤ speed, |a_k| ≤ accel, |a_k − a_{k−1}| ≤
    jerk·dt (a_{−1} = 0: the vehicles start from rest) and x = ẋ = θ̇ = θ = 0 at the horizon. It is a
    relaxation of the real problem (no vertical speed caps, no tilt-dependent mapping of body motion
    into the world, exact acceleration envelope), so its value is a lower bound.
    """
    n = int(round(horizon_s / dt))
    a_c = np.array([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [b, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    b_c = np.array([0.0, 1.0, 0.0, 0.0])
    m = expm(np.block([[a_c, b_c[:, None]], [np.zeros((1, 5))]]) * dt)  # exact zero-order-hold step
    a_d, b_d = m[:4, :4], m[:4, 4]
    # state (x, ẋ, θ̇, θ) at step k = free response + Σ_j G[k, :, j] a_j
    free = np.empty((n + 1, 4))
    g = np.zeros((n + 1, 4, n))
    free[0] = (offset_m, 0.0, 0.0, 0.0)
    for k in range(n):
        free[k + 1] = a_d @ free[k]
        g[k + 1] = a_d @ g[k]
        g[k + 1, :, k] = b_d
    pad = np.zeros((n, 1))
    rows = [np.hstack([g[1:, 3], -np.ones((n, 1))]), np.hstack([-g[1:, 3], -np.ones((n, 1))]),
            np.hstack([g[1:, 1], pad]), np.hstack([-g[1:, 1], pad])]
    rhs = [-free[1:, 3], free[1:, 3], speed_mps - free[1:, 1], speed_mps + free[1:, 1]]
    diff = np.eye(n) - np.eye(n, k=-1)
    rows += [np.hstack([diff, pad]), np.hstack([-diff, pad])]
    rhs += [np.full(n, jerk_mps3 * dt)] * 2
    cost = np.zeros(n + 1)
    cost[-1] = 1.0
    res = linprog(cost, A_ub=np.vstack(rows), b_ub=np.concatenate(rhs), A_eq=np.hstack([g[n], np.zeros((4, 1))]),
                  b_eq=-free[n], bounds=[(-accel_mps2, accel_mps2)] * n + [(0.0, None)], method="highs")
    return float(res.x[-1]) if res.status == 0 else None


def min_peak_swing_leader_follower(b: float, offset_m: float, n: int, accel_mps2: float, jerk_mps3: float,
                                   speed_mps: float, laplacian: np.ndarray | None = None, k_form: float = 0.0,
                                   tau_f: float = 0.0, leader: int = 0, horizon_s: float = 20.0,
                                   dt: float = 0.05) -> float | None:
    """:func:`min_peak_swing` when only the ``leader`` moves to stabilize (the paper's leader-follower variant):
    smallest peak attitude excursion max_t |θ(t)| [rad] with which any leader motion brings the payload to rest
    upright, the followers running the formation law (eqs. 14–15) and no attitude term; None if none exists.

    Eq. 3 with F_i = [0, 0, F] (plant/dynamics.py: torque F [Σ y_i, −Σ x_i, 0]) makes the torque about one
    horizontal axis F Σ_i x_i, i.e. θ̈ = (b / n) Σ_i x_i with b = n F / j (one axis, body frame, the AMs'
    offsets x_i from the true COM along it, Σ x_i(0) / n = ``offset_m``, all at rest). One AM's displacement
    d turns the payload at (b / n) d: 1/n of the torque authority of all AMs moving together. Decision: the
    leader's acceleration (piecewise constant over ``dt``) within ``accel_mps2``, ``jerk_mps3`` and
    ``speed_mps``. Followers: their formation command u_f = −k_form (L δx)_f (``laplacian`` L = D Dᵀ of the
    formation graph, δx the offsets' change since t = 0; the formation law of agents/control.py along one
    axis), flown through a first-order response v̇_f = (u_f − v_f)/``tau_f`` (``tau_f`` = 0: the vehicle flies
    its command), each within the same speed and acceleration envelope (follower jerk is not constrained).
    ``laplacian`` None or ``k_form`` = 0: the followers stay where they are (only the leader moves). At the
    horizon the payload is at rest upright, the AMs at rest, the centroid at the true COM and (k_form > 0)
    the formation at its reference. The same relaxations as :func:`min_peak_swing` (small-angle body
    dynamics, no vertical caps, the envelope applied to the body-frame motion), so for this class of
    followers the value is a lower bound; a leader-follower law that saturates its followers is outside it.
    """
    m = n - 1
    fol = [i for i in range(n) if i != leader]
    moving = laplacian is not None and k_form > 0.0
    lag = moving and tau_f > 0.0
    # state: θ, θ̇, x_L, v_L, x_f (m), [v_f (m)], c (constant offset·n, for the affine torque term)
    ix_f = 4
    iv_f = 4 + m if lag else None
    ic = 4 + (2 * m if lag else m)
    ns = ic + 1
    a_c = np.zeros((ns, ns))
    b_c = np.zeros(ns)
    a_c[0, 1] = 1.0
    a_c[1, 2] = b / n
    a_c[1, ix_f:ix_f + m] = b / n
    a_c[1, ic] = b / n
    a_c[2, 3] = 1.0
    b_c[3] = 1.0
    # follower command as a row over the state: −k (L x)_f, x = (x_L, x_f)
    u_rows = np.zeros((m, ns))
    if moving:
        lap = np.asarray(laplacian, dtype=float)
        for r, f in enumerate(fol):
            u_rows[r, 2] = -k_form * lap[f, leader]
            for c, g in enumerate(fol):
                u_rows[r, ix_f + c] = -k_form * lap[f, g]
    if lag:
        for r in range(m):
            a_c[ix_f + r, iv_f + r] = 1.0
            a_c[iv_f + r] = u_rows[r] / tau_f
            a_c[iv_f + r, iv_f + r] -= 1.0 / tau_f
        v_rows = np.zeros((m, ns))
        v_rows[np.arange(m), iv_f + np.arange(m)] = 1.0
        acc_rows = a_c[iv_f:iv_f + m]
    else:
        a_c[ix_f:ix_f + m] = u_rows
        v_rows = u_rows
        # a_f = d/dt u_f = −k L (v_L, v_f): v_L is a state, v_f = u_rows · state
        acc_rows = np.zeros((m, ns))
        if moving:
            for r, f in enumerate(fol):
                acc_rows[r, 3] = -k_form * lap[f, leader]
                for c, g in enumerate(fol):
                    acc_rows[r] -= k_form * lap[f, g] * v_rows[c]
    steps = int(round(horizon_s / dt))
    mexp = expm(np.block([[a_c, b_c[:, None]], [np.zeros((1, ns + 1))]]) * dt)  # exact zero-order-hold step
    a_d, b_d = mexp[:ns, :ns], mexp[:ns, ns]
    e = np.eye(ns)
    out = np.vstack([e[0], e[3], v_rows, acc_rows]) if moving else np.vstack([e[0], e[3]])
    s0 = np.zeros(ns)
    s0[ic] = n * offset_m
    free = np.empty((steps + 1, ns))
    free[0] = s0
    markov = np.empty((steps, ns))  # A_d^k B_d
    markov[0] = b_d
    for k in range(steps):
        free[k + 1] = a_d @ free[k]
        if k + 1 < steps:
            markov[k + 1] = a_d @ markov[k]
    # state at step k (1..steps) = free[k] + Σ_{j<k} markov[k−1−j] a_j
    idx = np.arange(steps)[:, None] - np.arange(steps)[None, :]
    mask = idx >= 0
    toe = np.where(mask[..., None], markov[np.clip(idx, 0, None)], 0.0)  # (steps, steps, ns)
    y_free = free[1:] @ out.T  # (steps, p)
    y_g = np.einsum("kjs,ps->pkj", toe, out)  # (p, steps, steps)
    pad = np.zeros((steps, 1))
    rows = [np.hstack([y_g[0], -np.ones((steps, 1))]), np.hstack([-y_g[0], -np.ones((steps, 1))])]
    rhs = [-y_free[:, 0], y_free[:, 0]]
    limits = [speed_mps] + ([speed_mps] * m + [accel_mps2] * m if moving else [])
    for p, lim in enumerate(limits, start=1):
        rows += [np.hstack([y_g[p], pad]), np.hstack([-y_g[p], pad])]
        rhs += [lim - y_free[:, p], lim + y_free[:, p]]
    diff = np.eye(steps) - np.eye(steps, k=-1)
    rows += [np.hstack([diff, pad]), np.hstack([-diff, pad])]
    rhs += [np.full(steps, jerk_mps3 * dt)] * 2
    # terminal: θ = θ̇ = 0, AMs at rest, centroid at the COM, formation at its reference
    term = [e[0], e[1], e[3], e[ic] + e[2] + e[ix_f:ix_f + m].sum(axis=0)]
    if moving:
        term += list(v_rows) + [e[ix_f + r] - e[2] for r in range(m)]
    term = np.array(term)
    cost = np.zeros(steps + 1)
    cost[-1] = 1.0
    a_eq = np.hstack([term @ toe[-1].T, np.zeros((len(term), 1))])
    res = linprog(cost, A_ub=np.vstack(rows), b_ub=np.concatenate(rhs), A_eq=a_eq, b_eq=-(term @ free[-1]),
                  bounds=[(-accel_mps2, accel_mps2)] * steps + [(0.0, None)], method="highs")
    return float(res.x[-1]) if res.status == 0 else None
