"""The paper's three control laws, per agent. No I/O.

All vectors are in the paper's body frame B (FLU, centred at the true COM) unless
stated otherwise; quaternions are q_IB = [w, x, y, z] (body → world NWU).

* :func:`attitude_law` — eq. 20, ω_d = k_q sgn(q_e,w) q_e,xyz with q_e = q⁻¹ ⊗ q_d, and its
  analytic time derivative ω̇_d (feed-forward for eq. 7).
* :func:`rate_law` — eq. 7, ū = [F]× (k_p (ω_d − ω) + k_d (ω̇_d − ω̇)).
* :func:`formation_law` — eqs. 12–15 evaluated from one agent's incident edges only.
* :class:`OmegaDotEstimator` — ω̇ from sampled ω (the controller never reads ω̇ from the plant).
* :class:`ControllerParams` — what one AM's controller needs (gains, role scale, incident edges, limits),
  built once from the scenario (:meth:`ControllerParams.from_scenario`); the laws never read the scenario.
* :class:`AgentController` — one AM's controller from its :class:`ControllerParams`; ``step`` → u_i.
* Beyond the paper (``control.law = 'limit_aware'``): :func:`matched_gains` and
  :func:`matched_formation_gain` (gains for a velocity response of time constant τ),
  :class:`VehicleLimits` (speed caps, workspace) and :func:`prioritized_saturation` (the
  command that fits the limits, attitude terms first, direction kept), :class:`LimitCounters`.

The laws are written on scalars (3-vectors as Python floats): one control sample costs a few
µs instead of ≈ 30 µs of small NumPy calls. Every expression keeps the operations and their
order of the NumPy form it replaced (IEEE double either way), so the results are bit-identical;
the one BLAS call whose summation order could differ (the norm in the saturation) is still
made whenever its result can change the outcome.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from loadshare.bridge.formation import Formation
from loadshare.bridge.frames import quat_rotmat
from loadshare.bridge.scenario import Scenario

__all__ = [
    "attitude_law",
    "rate_law",
    "formation_law",
    "IncidentEdge",
    "incident_edges",
    "OmegaDotEstimator",
    "Observation",
    "ControllerParams",
    "AgentController",
    "rate_gain_scale",
    "MATCHED_G2",
    "MATCHED_G1",
    "matched_gains",
    "edge_laplacian_min",
    "edge_laplacian_eigenvalues",
    "FORMATION_MIN_DAMPING",
    "matched_formation_gain",
    "VehicleLimits",
    "Saturation",
    "prioritized_saturation",
    "LimitCounters",
    "effective_response_time",
    "formation_gate",
    "lag_compensated",
    "design_loop_gain",
]


def _attitude_terms(qw, qx, qy, qz, wx, wy, wz, dw, dx, dy, dz, kq):
    """Scalar core of :func:`attitude_law`: (ω_d, ω̇_d) as two 3-tuples of floats.

    q_e = q* ⊗ q_d and q̇_e = (0, ω) ⊗ q_e in the Hamilton product's order of terms
    (``bridge.frames.quat_multiply``).
    """
    px, py, pz = -qx, -qy, -qz  # q* = [w, -x, -y, -z]
    ew = qw * dw - px * dx - py * dy - pz * dz
    ex = qw * dx + px * dw + py * dz - pz * dy
    ey = qw * dy - px * dz + py * dw + pz * dx
    ez = qw * dz + px * dy - py * dx + pz * dw
    s = kq * (1.0 if ew >= 0.0 else -1.0)
    hx = 0.0 * ex + wx * ew + wy * ez - wz * ey
    hy = 0.0 * ey - wx * ez + wy * ew + wz * ex
    hz = 0.0 * ez + wx * ey - wy * ex + wz * ew
    return (s * ex, s * ey, s * ez), (s * (-0.5 * hx), s * (-0.5 * hy), s * (-0.5 * hz))


def attitude_law(
    q: np.ndarray, omega: np.ndarray, q_d: np.ndarray, kq: float
) -> tuple[np.ndarray, np.ndarray]:
    """Desired body rate (eq. 20) and its time derivative.

    Parameters
    ----------
    q : array_like, shape (4,)
        Current attitude q_IB [w, x, y, z].
    omega : array_like, shape (3,)
        Current body rate ω [rad/s, body]; used for ω̇_d only.
    q_d : array_like, shape (4,)
        Desired attitude (constant).
    kq : float
        Attitude gain k_q [1/s].

    Returns
    -------
    omega_d : numpy.ndarray, shape (3,)
        ω_d = k_q sgn(q_e,w) q_e,xyz [rad/s, body], sgn(0) = +1 (eq. 21). Invariant
        under q → −q (no unwinding).
    omega_d_dot : numpy.ndarray, shape (3,)
        dω_d/dt [rad/s², body] with q̇_e = −½ (0, ω) ⊗ q_e (q_d constant).
    """
    od, odd = _attitude_terms(*_floats(q, 4), *_floats(omega, 3), *_floats(q_d, 4), float(kq))
    return np.array(od), np.array(odd)


def _floats(v, n: int) -> list[float]:
    """The n components of a vector as Python floats."""
    if type(v) is np.ndarray and v.dtype == np.float64 and v.shape == (n,):
        return v.tolist()
    return np.asarray(v, dtype=float).reshape(n).tolist()


def _rate_terms(force_n, kp, kd, od, w, odd, wd):
    """Scalar core of :func:`rate_law` (3-tuples of floats in, (u_x, u_y, u_z) out)."""
    ax = kp * (od[0] - w[0]) + kd * (odd[0] - wd[0])
    ay = kp * (od[1] - w[1]) + kd * (odd[1] - wd[1])
    return force_n * -ay, force_n * ax, force_n * 0.0


def rate_law(
    force_n: float,
    kp: float,
    kd: float,
    omega_d: np.ndarray,
    omega: np.ndarray,
    omega_d_dot: np.ndarray,
    omega_dot: np.ndarray,
) -> np.ndarray:
    """ū of eq. 7 [m/s, body]: ``[F]× (k_p (ω_d − ω) + k_d (ω̇_d − ω̇))`` with F = [0, 0, F].

    ``[F]× a = F [−a_y, a_x, 0]``: the result has no z component.
    """
    return np.array(_rate_terms(float(force_n), float(kp), float(kd), _floats(omega_d, 3), _floats(omega, 3),
                                _floats(omega_d_dot, 3), _floats(omega_dot, 3)))


@dataclass(frozen=True)
class IncidentEdge:
    """One edge of the graph seen from one of its ends.

    ``sign`` is this agent's entry in the incidence matrix D (eq. 12): −1 at the
    edge's tail, +1 at its head; the edge's relative state is
    z_k = r_head − r_tail and its reference ``z_ref`` [m, body xy].
    """

    neighbour: int
    sign: int
    z_ref: np.ndarray

    @property
    def z_ref_xy(self) -> tuple[float, float]:
        """``z_ref`` [m, body xy] as two floats."""
        return float(self.z_ref[0]), float(self.z_ref[1])


def incident_edges(formation: Formation, agent: int) -> list[IncidentEdge]:
    """The edges of the formation's graph that touch ``agent``, in column order of D."""
    out = []
    z_ref = formation.z_ref()
    for k, (tail, head) in enumerate(formation.edges):
        if agent == tail:
            out.append(IncidentEdge(head, -1, z_ref[k]))
        elif agent == head:
            out.append(IncidentEdge(tail, +1, z_ref[k]))
    return out


def _formation_terms(k_form: float, edges, rel: dict) -> tuple[float, float, float]:
    """Scalar core of :func:`formation_law`: (u_x, u_y, u_z) floats."""
    ux = uy = 0.0
    for e in edges:
        d = rel.get(e.neighbour)
        if d is None:
            continue
        # z_k = r_head − r_tail; seen from the tail (sign −1) that is +d, from the head −d.
        s = e.sign
        ms = float(-s)
        zx, zy = e.z_ref_xy
        ux += s * (zx - ms * float(d[0]))
        uy += s * (zy - ms * float(d[1]))
    return k_form * ux, k_form * uy, k_form * 0.0


def formation_law(
    k_form: float, edges: list[IncidentEdge], rel: dict[int, np.ndarray]
) -> np.ndarray:
    """u_i,form of eqs. 14–15 [m/s, body] from this agent's incident edges.

    Row i of ``k_form (D ⊗ I₂)(z_ref − z)``: ``k_form Σ_k D_ik (z_ref,k − z_k)``.

    Parameters
    ----------
    k_form : float
        Formation gain [1/s].
    edges : list of IncidentEdge
        This agent's incident edges.
    rel : dict
        Neighbour id → r_j − r_i [m, body, xy or xyz] for the neighbours that are
        fresh. An edge whose neighbour is missing contributes nothing (dropped).

    Returns
    -------
    numpy.ndarray, shape (3,)
        [u_x, u_y, 0].
    """
    return np.array(_formation_terms(float(k_form), edges, rel))


class OmegaDotEstimator:
    """ω̇ from sampled ω: backward difference, optionally low-pass filtered.

    ``ω̇_k = (ω_k − ω_{k−1}) / (t_k − t_{k−1})``, the first sample gives 0 (Table I:
    ω̇(0) = 0). With a cutoff f_c > 0 the difference passes a first-order low-pass
    (discretized exactly for the actual sample spacing). The plain difference
    estimates ω̇ at t_k − Ts/2: half a control period of delay.
    """

    def __init__(self, cutoff_hz: float = 0.0):
        self.cutoff_hz = float(cutoff_hz)
        self._t: float | None = None
        self._omega = (0.0, 0.0, 0.0)
        self._est = (0.0, 0.0, 0.0)

    def reset(self) -> None:
        """Forget the history (next sample gives 0)."""
        self._t = None
        self._est = (0.0, 0.0, 0.0)

    def update(self, t: float, omega: np.ndarray) -> np.ndarray:
        """Feed a sample ω(t) [rad/s] at time t [s]; returns the estimate [rad/s²]."""
        return np.array(self.update3(t, *_floats(omega, 3)))

    def update3(self, t: float, wx: float, wy: float, wz: float) -> tuple[float, float, float]:
        """:meth:`update` on floats; returns the estimate as a 3-tuple [rad/s²]."""
        if self._t is None or t <= self._t:
            if self._t is None:
                self._est = (0.0, 0.0, 0.0)
            self._t, self._omega = t, (wx, wy, wz)
            return self._est
        dt = t - self._t
        ox, oy, oz = self._omega
        raw = ((wx - ox) / dt, (wy - oy) / dt, (wz - oz) / dt)
        if self.cutoff_hz > 0.0:
            alpha = 1.0 - math.exp(-2.0 * math.pi * self.cutoff_hz * dt)
            ex, ey, ez = self._est
            self._est = (ex + alpha * (raw[0] - ex), ey + alpha * (raw[1] - ey), ez + alpha * (raw[2] - ez))
        else:
            self._est = raw
        self._t, self._omega = t, (wx, wy, wz)
        return self._est


@dataclass
class Observation:
    """What one agent knows at a control sample."""

    t: float
    """Sample time [s] (time_boot_ms of the telemetry it came from)."""
    q: np.ndarray
    """Own attitude q_IB [w, x, y, z] (= the payload's: AMs are parallel to it)."""
    omega: np.ndarray
    """Own body rate ω [rad/s, body]."""
    rel: dict[int, np.ndarray] = field(default_factory=dict)
    """Fresh neighbours: id → r_j − r_i [m, body]."""
    grasp_offset: np.ndarray | None = None
    """r_i − r_i(0) [m, body]: how far the grasp point moved from its home point on the payload (what a
    manipulator's joint state gives); None = unknown. Used by the limit-aware law's workspace only."""
    velocity: np.ndarray | None = None
    """ṙ_i [m/s, body]: the AM's own flown velocity relative to the payload (its LOCAL_POSITION_NED
    velocity in the body frame less the payload's rotation at the grasp, ω × r_i; on a real AM the
    manipulator's joint rates); None = unknown. Used by the limit-aware law's lag compensation only."""


def rate_gain_scale(roles: tuple[str, ...], agent: int) -> float:
    """Factor on (k_p, k_d) for ``agent`` so that Σ_i u_i,stab equals the nominal ū (``roles``: every AM's).

    nominal: 1 (each applies ū/n); leader: n / (number of leaders); follower: 0.
    """
    role = roles[agent]
    if role == "follower":
        return 0.0
    if role == "nominal":
        return 1.0
    return len(roles) / sum(1 for r in roles if r != "follower")


# --------------------------------------------------------------------------- beyond the paper
#
# The limit-aware law (control.law = 'limit_aware'). Per axis (x or y) and with the AMs' velocity
# following their command through a first-order response of time constant τ (v̇ = (u − v)/τ), the
# closed rate + attitude loop of eqs. 7 + 20 linearized at the equilibrium is
#
#     τ s⁴ + s³ + a k_d s² + a (k_p + k_d k_q/2) s + a k_p k_q/2 = 0,      a = F²/j ('split')
#
# (τ = 0 gives the paper's cubic). With σ = τ s it becomes σ⁴ + σ³ + g₂ σ² + g₁ σ + g₀ with
# g₂ = a k_d τ, g₁ = a (k_p + k_d k_q/2) τ², g₀ = a k_p k_q τ³/2: one design in σ serves every (a, τ).
# The sum of the four poles is −1/τ whatever the gains (the σ³ coefficient is fixed), so no gain makes
# the loop decay faster than 1/(4τ). The design below (docs/paper-reproduction.md, "Beyond the paper")
# maximizes the slowest decay subject to a damping ratio ≥ 0.5 and stability for every loop-gain scale
# κ ∈ [0.1, 5] (a saturation that scales ū by κ, or an a mistaken by that factor), with the attitude
# gain at the double root k_q = g₁/(g₂ τ) of the last two coefficients (that choice is the optimum).

MATCHED_G2 = 0.72
"""Normalized σ² coefficient g₂ = a k_d τ of the matched rate + attitude loop (design above)."""
MATCHED_G1 = 0.16
"""Normalized σ coefficient g₁ = a (k_p + k_d k_q/2) τ² (g₀ = g₁²/(4 g₂))."""


def matched_gains(a: float, tau: float) -> tuple[float, float, float]:
    """(k_p, k_d, k_q) of the rate and attitude laws for loop gain ``a`` [1/s² per (m/s)/(rad/s)] and
    response time constant ``tau`` [s] > 0: k_d = g₂/(a τ), k_q = g₁/(g₂ τ), k_p = g₁/(2 a τ²).

    The normalized closed loop is then σ⁴ + σ³ + g₂ σ² + g₁ σ + g₁²/(4 g₂): poles
    σ = −0.350 ± 0.606j, −0.217, −0.0840 (s = σ/τ).
    """
    if not (a > 0.0 and tau > 0.0):
        raise ValueError(f"matched gains need a > 0 and tau > 0, got a = {a!r}, tau = {tau!r}")
    return MATCHED_G1 / (2.0 * a * tau * tau), MATCHED_G2 / (a * tau), MATCHED_G1 / (MATCHED_G2 * tau)


FORMATION_MIN_DAMPING = 0.3
"""Damping ratio the fastest formation mode keeps under the matched formation gain (see below)."""


def edge_laplacian_eigenvalues(edges: list[tuple[int, int]], n: int) -> np.ndarray:
    """Eigenvalues of the edge Laplacian L_e = Dᵀ D of a spanning tree, ascending (the formation modes)."""
    d = np.zeros((n, len(edges)))
    for k, (tail, head) in enumerate(edges):
        d[tail, k], d[head, k] = -1.0, 1.0
    return np.linalg.eigvalsh(d.T @ d)


def edge_laplacian_min(edges: list[tuple[int, int]], n: int) -> float:
    """Smallest eigenvalue of the edge Laplacian (the slowest formation mode)."""
    return float(edge_laplacian_eigenvalues(edges, n)[0])


def matched_formation_gain(k_form: float, tau: float, lam_min: float, lam_max: float | None = None) -> float:
    """k_form for a velocity response τ [s]: min(k_form, 1/(4 τ λ_min), 1/(4 ζ² τ λ_max)), ζ = 0.3.

    Each formation error mode obeys τ s² + s + k_form λ = 0 (λ an eigenvalue of L_e): its decay rate
    is at most 1/(2τ), reached from k_form λ = 1/(4τ) on (critical damping); a larger gain only adds
    oscillation and speed demand. The fastest mode (λ_max) must keep some damping, ζ = 1/(2√(τ k λ)) ≥
    :data:`FORMATION_MIN_DAMPING`: a real velocity loop lags more than a first-order one at that mode's
    frequency (motor, attitude and estimator lags), and with PX4's response the paper's path graph
    (λ_max = 3.85) oscillated with growing amplitude at k_form = 1/(4τλ_min) = 1.64 and converged at 0.8.
    """
    if tau <= 0.0:
        return k_form
    k = min(k_form, 1.0 / (4.0 * tau * lam_min))
    if lam_max is not None:
        k = min(k, 1.0 / (4.0 * FORMATION_MIN_DAMPING**2 * tau * lam_max))
    return k


@dataclass(frozen=True)
class VehicleLimits:
    """What the limit-aware law knows about one AM's limits (0 = that limit is absent).

    Caps apply to the setpoint in the world frame (what the autopilot caps): the horizontal speed
    (norm of the horizontal part, direction kept, as PX4 and ArduCopter cap it), the climb and the
    descent rate. ``margin`` shrinks every cap so a setpoint rounded to float32 on the wire stays
    below it.
    """

    horizontal_mps: float = 0.0
    """Horizontal speed cap [m/s]."""
    up_mps: float = 0.0
    """Climb-rate cap [m/s]."""
    down_mps: float = 0.0
    """Descent-rate cap [m/s]."""
    norm_mps: float = 0.0
    """Cap on the whole speed |u| [m/s] (``control.max_speed_mps``)."""
    response_time_s: float = 0.0
    """Time constant τ of the velocity response [s]."""
    workspace_radius_m: float = 0.0
    """Reach of the manipulator around the home point [m]."""
    workspace_gain_per_s: float = 0.0
    """k_w [1/s]: outward speed allowed at distance d from the home point: k_w (R − d)."""
    formation_gate_mps: float = 0.0
    """U_g [m/s] of :func:`formation_gate`; 0 = the formation term is never gated."""
    velocity_feedback_gain: float = 0.0
    """K of the lag compensation u = v + K (u_d − v) (:func:`lag_compensated`); 0 = off."""
    margin: float = 1e-6
    """Relative margin under every cap (float32 rounding is 6e-8)."""

    @classmethod
    def from_scenario(cls, sc: Scenario) -> "VehicleLimits":
        """The limits of a scenario's ``[control]`` keys (the same for every AM).

        The workspace gain is k_w = 1/(4 max(τ, T_s)): the approach to the boundary,
        τ d̈ + ḋ = k_w (R − d), is critically damped (no overshoot of the reach) for a first-order
        response; for the ideal response one control period reaches it.
        """
        c = sc.control
        tau = c.response_time_s
        return cls(c.speed_cap_horizontal_mps, c.speed_cap_up_mps, c.speed_cap_down_mps, c.max_speed_mps,
                   tau, c.workspace_radius_m, 1.0 / (4.0 * max(tau, sc.control_period_s)),
                   c.formation_gate_mps, c.velocity_feedback_gain)


@dataclass(frozen=True)
class Saturation:
    """Outcome of :func:`prioritized_saturation` for one sample."""

    attitude_scale: float
    """α ∈ [0, 1]: factor kept of the attitude (stabilizing) term."""
    formation_scale: float
    """β ∈ [0, 1]: factor kept of the formation term (0 whenever α < 1)."""
    speed: bool
    """A speed cap decided the scale."""
    workspace: bool
    """The workspace decided the scale."""

    @property
    def limited(self) -> bool:
        """Something was cut."""
        return self.speed or self.workspace


def _segment_max(a: np.ndarray, d: np.ndarray, lim: VehicleLimits, rot: np.ndarray) -> float:
    """Largest t ∈ [0, 1] with a + t d inside every speed cap (a itself inside).

    ``a``, ``d`` are body vectors; ``rot`` is R(q_IB) (body → world NWU, z up).
    """
    t = 1.0
    wa, wd = rot @ a, rot @ d
    shrink = 1.0 - lim.margin

    def quad(pa: np.ndarray, pd: np.ndarray, cap: float) -> float:
        # largest t with |pa + t pd|² ≤ cap², given |pa| ≤ cap
        qa = float(pd @ pd)
        if qa == 0.0:
            return 1.0
        qb = float(pa @ pd)
        qc = float(pa @ pa) - cap * cap
        return (-qb + math.sqrt(max(qb * qb - qa * qc, 0.0))) / qa

    def lin(ga: float, gd: float, bound: float) -> float:
        # largest t with ga + t gd ≤ bound, given ga ≤ bound
        return (bound - ga) / gd if gd > 0.0 else 1.0

    cands = []
    if lim.horizontal_mps > 0.0:
        cands.append(quad(wa[:2], wd[:2], lim.horizontal_mps * shrink))
    if lim.up_mps > 0.0:
        cands.append(lin(wa[2], wd[2], lim.up_mps * shrink))
    if lim.down_mps > 0.0:
        cands.append(lin(-wa[2], -wd[2], lim.down_mps * shrink))
    if lim.norm_mps > 0.0:
        cands.append(quad(a, d, lim.norm_mps * shrink))
    for value in cands:
        t = min(t, max(0.0, value))
    return t


def _workspace_halfspace(lim: VehicleLimits, grasp_offset: np.ndarray | None) -> tuple[np.ndarray | None, float]:
    """(e/|e|, max(0, k_w (R − |e|))) of the workspace half-space for the grasp offset e; (None, 0) when the
    reach is unlimited, unknown or the grasp is at home."""
    if lim.workspace_radius_m > 0.0 and grasp_offset is not None:
        e = np.asarray(grasp_offset, dtype=float)
        dist = float(np.linalg.norm(e))
        if dist > 1e-12:
            return e / dist, max(0.0, lim.workspace_gain_per_s * (lim.workspace_radius_m - dist))
    return None, 0.0


def prioritized_saturation(att: np.ndarray, form: np.ndarray, lim: VehicleLimits, q: np.ndarray,
                           grasp_offset: np.ndarray | None = None) -> tuple[np.ndarray, Saturation]:
    """The command that fits the limits: α·att + β·form [m/s, body], attitude first, then the workspace.

    ``att`` is the stabilizing term s_i ū/n, ``form`` the formation term u_i,form (body FLU), ``q``
    the attitude q_IB (the caps are in the world frame). The feasible set — horizontal, climb and
    descent caps, the norm cap and the workspace half-space {u : e·u/|e| ≤ max(0, k_w (R − |e|))}
    for the grasp offset e — is convex and holds u = 0:

    * if att fits the caps, α = 1 and β is the largest value in [0, 1] that keeps att + β·form inside;
    * otherwise β = 0 and α is the largest value that keeps α·att inside;
    * then the workspace, a hard (physical) limit: the outward part of the command beyond
      k_w (R − |e|) is removed, the rest kept (the grasp slides along its reach instead of stopping,
      so the AM keeps contributing to the torque tangentially), and the caps are applied once more
      (scaling keeps the workspace half-space, which holds 0).

    Each term keeps its direction (the torque direction the attitude law asks for, the formation
    correction's direction): the prioritized, direction-preserving saturation of control allocation
    (Johansen & Fossen, "Control allocation — a survey", Automatica 49, 2013, §2.2.4, and the
    desaturation that PX4's control allocator gives roll/pitch over yaw). With no limit reached,
    att + form comes back unchanged.
    """
    rot = quat_rotmat(q)
    ws_normal, ws_bound = _workspace_halfspace(lim, grasp_offset)
    zero = np.zeros(3)
    alpha = _segment_max(zero, att, lim, rot)
    if alpha < 1.0:
        u, sat = alpha * att, Saturation(alpha, 0.0, True, False)
    else:
        beta = _segment_max(att, form, lim, rot)
        if beta >= 1.0:
            u, sat = att + form, Saturation(1.0, 1.0, False, False)
        else:
            u, sat = att + beta * form, Saturation(1.0, beta, True, False)
    if ws_normal is None:
        return u, sat
    excess = float(ws_normal @ u) - ws_bound
    if not excess > 0.0:
        return u, sat
    # the reach is a hard limit: remove the outward part beyond k_w (R − d) (the grasp slides along its
    # reach), keep the rest; the projection can move a world component, so the caps are applied again
    u = u - excess * ws_normal
    k = _segment_max(zero, u, lim, rot)
    if k < 1.0:
        u = k * u
    return u, Saturation(sat.attitude_scale, sat.formation_scale, sat.speed or k < 1.0, True)


def formation_gate(att: np.ndarray, gate_mps: float) -> float:
    """Weight w = max(0, 1 − |att|/U_g) ∈ [0, 1] of the formation term when the attitude term asks |att| [m/s].

    While the attitude law asks for much (the payload far from upright, turning, or accelerating) every AM
    flies its attitude term only, and all of them the same command: their sum is then exactly what the
    attitude law asks. Formation corrections, which differ from AM to AM, sum to zero only while nothing
    nonlinear acts on them; at the autopilots' tilt and speed limits they do not, and the torque they then
    leave tilts the rotation axis: a yaw error the vertical AM forces cannot remove (no yaw torque).
    """
    a = float(np.linalg.norm(att))
    return max(0.0, 1.0 - a / gate_mps)


def effective_response_time(tau: float, k_v: float) -> float:
    """τ/K: the time constant a first-order response τ [s] shows behind the lag compensation of gain K
    (:func:`lag_compensated`; K = 0 is off: τ)."""
    return tau / k_v if k_v > 0.0 else tau


def lag_compensated(u_d: np.ndarray, v: np.ndarray, lim: VehicleLimits, q: np.ndarray,
                    grasp_offset: np.ndarray | None = None) -> tuple[np.ndarray, bool]:
    """The setpoint u = v + K (u_d − v) [m/s, body] that makes a first-order response τ track u_d with τ/K,
    scaled back toward u_d to stay inside the caps and the workspace half-space; (u, cut).

    With v̇ = (u − v)/τ the flown velocity obeys v̇ = K (u_d − v)/τ: feeding the measured velocity back
    moves the response's pole from −1/τ to −K/τ (the sum of the closed loop's poles is no longer fixed at
    −1/τ). The command overdrives the step by (K − 1)(u_d − v); what the autopilot then does with it is
    limited by its own acceleration and tilt limits (PX4 MPC_TILTMAX_AIR, ArduCopter WPNAV_ACCEL / ANGLE_MAX),
    not by τ. ``u_d`` lies inside the caps (:func:`prioritized_saturation`), so the largest t ∈ [0, 1] with
    u_d + t (K − 1)(u_d − v) inside them exists and keeps the overdrive's direction.
    """
    k = lim.velocity_feedback_gain
    if not k > 1.0:
        return u_d, False
    d = (k - 1.0) * (u_d - np.asarray(v, dtype=float))
    t = _segment_max(u_d, d, lim, quat_rotmat(q))
    normal, bound = _workspace_halfspace(lim, grasp_offset)
    if normal is not None:
        nd = float(normal @ d)
        if nd > 0.0:
            t = min(t, max(0.0, (bound - float(normal @ u_d)) / nd))
    return u_d + t * d, t < 1.0


def attitude_error_angle(q: np.ndarray, q_d: np.ndarray) -> float:
    """θ = 2 acos|⟨q_d, q⟩| [rad] ∈ [0, π]: the angle of the rotation q_e = q_d⁻¹ ⊗ q (unit quaternions; the
    metric of the attitude settle, which counts q and −q, upright and the 2π-equivalent upright, as one)."""
    return 2.0 * math.acos(min(1.0, abs(float(np.dot(q_d, q)))))


def scheduled_response_time(theta: float, tau: float, tau_small: float, theta_s: float) -> float:
    """τ(θ) = τ₀ + (τ − τ₀) min(1, θ/θ_s) [s]: the response time the rate and attitude gains are matched to
    at attitude error θ [rad] (``control.response_time_small_s`` τ₀, ``control.response_schedule_rad`` θ_s).

    A jerk- and acceleration-limited velocity loop (ArduCopter GUIDED: WPNAV_ACCEL, PSC_JERK_XY) answers a
    small step faster than a large one (plant motion model: 63 % after 0.64 s for 0.5 m/s, 0.87 s for 2 m/s,
    1.57 s for 5 m/s): its response time grows with the amplitude, and the command's amplitude grows with the
    attitude error. So the gains are those matched to the slow τ while the error is large (a leader's command,
    n times a nominal AM's, sits in the acceleration limit) and to the small-signal τ₀ near upright, where the
    loop's slowest pole (−0.084/τ) sets how long the last part of the convergence takes. Linearized at the
    equilibrium (θ = 0) the loop is the matched quartic at τ₀; every frozen θ gives a matched, stable design.
    """
    return tau_small + (tau - tau_small) * min(1.0, theta / theta_s)


@dataclass(frozen=True)
class GainSchedule:
    """The rate and attitude gains as functions of the attitude error (:func:`scheduled_response_time`)."""

    loop_gain: float
    """a the gains are matched for (:func:`design_loop_gain`)."""
    tau_s: float
    """τ: the response time at θ ≥ θ_s [s] (``control.response_time_s``)."""
    tau_small_s: float
    """τ₀: the response time at θ = 0 [s] (``control.response_time_small_s``)."""
    theta_s_rad: float
    """θ_s [rad] (``control.response_schedule_rad``)."""
    velocity_feedback_gain: float = 0.0
    """K of the lag compensation (0 = off): the gains are matched to τ(θ)/K."""

    def gains(self, theta: float) -> tuple[float, float, float]:
        """(k_p, k_d, k_q) at attitude error ``theta`` [rad] (before the role's scaling)."""
        tau = scheduled_response_time(theta, self.tau_s, self.tau_small_s, self.theta_s_rad)
        return matched_gains(self.loop_gain, effective_response_time(tau, self.velocity_feedback_gain))


class LimitCounters:
    """How often and how long one AM's commands were cut, per limit kind (samples of the control rate)."""

    KINDS = ("speed", "workspace")

    def __init__(self):
        self.samples = 0
        self.at = {k: 0 for k in self.KINDS}
        self.longest = {k: 0 for k in self.KINDS}
        self.episodes = {k: 0 for k in self.KINDS}
        self.attitude_cut = 0
        self._run = {k: 0 for k in self.KINDS}

    def add(self, sat: Saturation | None) -> None:
        """Count one sample (None: nothing was checked, counts as free)."""
        self.samples += 1
        flags = {"speed": bool(sat and sat.speed), "workspace": bool(sat and sat.workspace)}
        if sat is not None and sat.attitude_scale < 1.0:
            self.attitude_cut += 1
        for k, on in flags.items():
            if on:
                if self._run[k] == 0:
                    self.episodes[k] += 1
                self._run[k] += 1
                self.at[k] += 1
                self.longest[k] = max(self.longest[k], self._run[k])
            else:
                self._run[k] = 0

    def as_fields(self, period_s: float) -> dict:
        """Flat event fields: ``limit_<kind>_samples``, ``_episodes``, ``_longest_s`` and the attitude cuts."""
        out: dict = {"limit_samples": self.samples, "limit_attitude_cut_samples": self.attitude_cut}
        for k in self.KINDS:
            out[f"limit_{k}_samples"] = self.at[k]
            out[f"limit_{k}_episodes"] = self.episodes[k]
            out[f"limit_{k}_longest_s"] = round(self.longest[k] * period_s, 6)
        return out


@dataclass(frozen=True)
class ControllerParams:
    """Everything one AM's controller needs, built once from the scenario (:meth:`from_scenario`).

    Gains as in ``[control]`` (Table I), or the matched gains of the limit-aware law; the laws read these
    values only, never the scenario.
    """

    agent: int
    """This AM's id (0-based)."""
    edges: tuple[IncidentEdge, ...]
    """This AM's incident edges with their z_ref (eqs. 12–13), in column order of D."""
    force_n: float
    """Per-AM force F [N] along body +z (eq. 7's [F]×)."""
    law_gains: tuple[float, float, float, float]
    """(k_p, k_d, k_q, k_form) of the law before the role's scaling (Table I, or the matched gains)."""
    rate_scale: float
    """s_i on (k_p, k_d): :func:`rate_gain_scale` of the role; 0 without a payload."""
    alloc: float
    """Share of ū each AM applies: 1/n ('split') or 1 ('full')."""
    q_d: tuple[float, float, float, float]
    """Desired attitude q_d [w, x, y, z], unit norm."""
    max_speed_mps: float
    """Saturation of |u_i| [m/s]."""
    omega_dot_cutoff_hz: float
    """Low-pass cutoff of the ω̇ estimate [Hz]; 0 = off."""
    limits: VehicleLimits | None
    """The limit-aware law's limits; None: the paper's law."""
    schedule: GainSchedule | None = None
    """The limit-aware law's gain schedule on the attitude error; None: fixed gains (``law_gains``)."""

    @classmethod
    def from_scenario(cls, sc: Scenario, agent: int, formation: Formation | None = None) -> "ControllerParams":
        """The parameters of ``agent``'s controller in scenario ``sc`` (``formation``: its geometry, if built)."""
        if not 0 <= agent < sc.n:
            raise ValueError(f"agent id {agent} out of range 0..{sc.n - 1}")
        formation = formation if formation is not None else Formation.from_scenario(sc)
        c = sc.control
        limit_aware = c.law == "limit_aware"
        kp, kd, kq, k_form = c.kp, c.kd, c.kq, c.k_form
        if limit_aware and c.response_time_s > 0.0:
            # the rate and attitude gains see the compensated response τ/K; the formation gain keeps τ: its
            # fast modes lie where a real velocity loop is not first-order (attitude and motor lags), and the
            # PX4 model's formation oscillated when k_form followed τ/K (docs, "Lag compensation")
            kp, kd, kq = matched_gains(design_loop_gain(sc),
                                       effective_response_time(c.response_time_s, c.velocity_feedback_gain))
            lam = edge_laplacian_eigenvalues(list(formation.edges), sc.n)
            k_form = matched_formation_gain(c.k_form, c.response_time_s, float(lam[0]), float(lam[-1]))
        schedule = None
        if limit_aware and c.response_time_small_s > 0.0:
            schedule = GainSchedule(design_loop_gain(sc), c.response_time_s, c.response_time_small_s,
                                    c.response_schedule_rad, c.velocity_feedback_gain)
        q_d = np.asarray(c.q_d, dtype=float) / np.linalg.norm(c.q_d)
        return cls(
            agent=agent,
            edges=tuple(incident_edges(formation, agent)),
            force_n=sc.force_n,
            law_gains=(kp, kd, kq, k_form),
            rate_scale=rate_gain_scale(sc.roles, agent) if sc.payload.present else 0.0,
            alloc=1.0 if c.rate_allocation == "full" else 1.0 / sc.n,
            q_d=tuple(q_d.tolist()),
            max_speed_mps=c.max_speed_mps,
            omega_dot_cutoff_hz=c.omega_dot_cutoff_hz,
            limits=VehicleLimits.from_scenario(sc) if limit_aware else None,
            schedule=schedule,
        )

    def with_speed_caps(self, horizontal_mps: float, up_mps: float, down_mps: float) -> "ControllerParams":
        """The same parameters with the limit-aware law's three speed caps [m/s] replaced (caps read from the
        autopilot, ``control.speed_caps_from = 'autopilot'``); ValueError for the paper's law."""
        if self.limits is None:
            raise ValueError("the paper's law has no speed caps to set")
        return replace(self, limits=replace(self.limits, horizontal_mps=horizontal_mps, up_mps=up_mps,
                                            down_mps=down_mps))


class AgentController:
    """The decentralized controller of one AM (paper Fig. 2).

    Parameters
    ----------
    params : ControllerParams
        Gains, incident edges, role scale, F, limits (:meth:`ControllerParams.from_scenario`).

    Notes
    -----
    ``u_i = s_i ū(k_p, k_d) / n + u_i,form`` with the role scale ``s_i`` of
    :func:`rate_gain_scale`; with ``control.rate_allocation = 'full'`` the
    division by n is dropped (what the paper's eq. 10 assumes). The result is
    saturated to ``control.max_speed_mps``.

    With ``control.law = 'limit_aware'`` the same laws run with k_p, k_d, k_q from
    :func:`matched_gains` and k_form from :func:`matched_formation_gain` when
    ``control.response_time_s`` τ > 0 (the paper's gains when τ = 0), and the sum passes
    :func:`prioritized_saturation` instead of the plain norm saturation. With τ = 0 and no
    limit reached the command equals the paper law's bit for bit.
    """

    def __init__(self, params: ControllerParams):
        self.params = params
        self.agent = params.agent
        self.edges = list(params.edges)
        self.neighbours = sorted({e.neighbour for e in self.edges})
        self.limits = params.limits
        self.limit_aware = params.limits is not None
        self.counters = LimitCounters()
        self.last_saturation: Saturation | None = None
        kp, kd, kq, k_form = params.law_gains
        self.law_gains = params.law_gains
        """(k_p, k_d, k_q, k_form) of the law before the role's scaling (Table I, or the matched gains)."""
        self.k_form = k_form
        self.kq = kq
        self.q_d = np.array(params.q_d)
        self.kp = kp * params.rate_scale
        self.kd = kd * params.rate_scale
        self.alloc = params.alloc
        self.force_n = params.force_n
        self.max_speed = params.max_speed_mps
        self.estimator = OmegaDotEstimator(params.omega_dot_cutoff_hz)
        self._q_d = params.q_d
        self._max_speed_sq = self.max_speed * self.max_speed * (1.0 - 1e-9)
        self._last_omega_d = (0.0, 0.0, 0.0)
        self._last_omega_dot = (0.0, 0.0, 0.0)
        self.schedule = params.schedule

    @property
    def runs_attitude(self) -> bool:
        """True if this AM runs the attitude and rate controllers."""
        return self.kp > 0.0

    @property
    def last_omega_d(self) -> np.ndarray:
        """ω_d of the last sample [rad/s, body] (zeros before the first, and without attitude control)."""
        return np.array(self._last_omega_d)

    @property
    def last_omega_dot(self) -> np.ndarray:
        """ω̇ estimate of the last sample [rad/s², body]."""
        return np.array(self._last_omega_dot)

    def step(self, obs: Observation) -> np.ndarray:
        """Command u_i [m/s, body FLU, shape (3,)] for one sample."""
        if self.limit_aware:
            return self._step_limited(obs)
        w = _floats(obs.omega, 3)
        omega_dot = self.estimator.update3(obs.t, *w)
        self._last_omega_dot = omega_dot
        ux, uy, uz = _formation_terms(self.k_form, self.edges, obs.rel)
        if self.runs_attitude:
            omega_d, omega_d_dot = _attitude_terms(*_floats(obs.q, 4), *w, *self._q_d, self.kq)
            self._last_omega_d = omega_d
            rx, ry, rz = _rate_terms(self.force_n, self.kp, self.kd, omega_d, w, omega_d_dot, omega_dot)
            a = self.alloc
            ux, uy, uz = ux + a * rx, uy + a * ry, uz + a * rz
        u = np.array((ux, uy, uz))
        # saturation: the exact norm (as before, one BLAS dot) only when it can matter
        if not ux * ux + uy * uy + uz * uz < self._max_speed_sq:
            speed = float(np.linalg.norm(u))
            if speed > self.max_speed:
                u = u * (self.max_speed / speed)
        return u

    def _step_limited(self, obs: Observation) -> np.ndarray:
        """The limit-aware command: the same terms as :meth:`step`, then :func:`prioritized_saturation`."""
        w = _floats(obs.omega, 3)
        omega_dot = self.estimator.update3(obs.t, *w)
        self._last_omega_dot = omega_dot
        form = np.array(_formation_terms(self.k_form, self.edges, obs.rel))
        att = np.zeros(3)
        if self.runs_attitude:
            if self.schedule is not None:
                kp, kd, self.kq = self.schedule.gains(attitude_error_angle(obs.q, self.q_d))
                self.kp, self.kd = kp * self.params.rate_scale, kd * self.params.rate_scale
            omega_d, omega_d_dot = _attitude_terms(*_floats(obs.q, 4), *w, *self._q_d, self.kq)
            self._last_omega_d = omega_d
            rx, ry, rz = _rate_terms(self.force_n, self.kp, self.kd, omega_d, w, omega_d_dot, omega_dot)
            a = self.alloc
            att = np.array((a * rx, a * ry, a * rz))
        if self.limits.formation_gate_mps > 0.0:
            form = formation_gate(att, self.limits.formation_gate_mps) * form
        u, sat = prioritized_saturation(att, form, self.limits, obs.q, obs.grasp_offset)
        if obs.velocity is not None and self.limits.velocity_feedback_gain > 1.0:
            u, cut = lag_compensated(u, obs.velocity, self.limits, obs.q, obs.grasp_offset)
            if cut and not sat.speed:  # the overdrive met a cap (or the reach): count it as a limit sample
                sat = Saturation(sat.attitude_scale, sat.formation_scale, True, sat.workspace)
        self.last_saturation = sat
        self.counters.add(sat)
        return u


def design_loop_gain(sc: Scenario) -> float:
    """a the matched gains are designed for: F²/j ('split') or n F²/j ('full'), j the mean of j_x, j_y
    [1/s² per (m/s)/(rad/s)] (the loop's Σ u_i does not depend on the roles)."""
    j = 0.5 * (sc.payload.inertia_kgm2[0] + sc.payload.inertia_kgm2[1])
    a = sc.force_n ** 2 / j
    return a * sc.n if sc.control.rate_allocation == "full" else a
