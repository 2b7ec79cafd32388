"""The paper's three control laws, per agent. No I/O.

All vectors are in the paper's body frame B (FLU, centred at the true COM) unless
stated otherwise; quaternions are q_IB = [w, x, y, z] (body → world NWU).

* :func:`attitude_law` — eq. 20, ω_d = k_q sgn(q_e,w) q_e,xyz with q_e = q⁻¹ ⊗ q_d, and its
  analytic time derivative ω̇_d (feed-forward for eq. 7).
* :func:`rate_law` — eq. 7, ū = [F]× (k_p (ω_d − ω) + k_d (ω̇_d − ω̇)).
* :func:`formation_law` — eqs. 12–15 evaluated from one agent's incident edges only.
* :class:`OmegaDotEstimator` — ω̇ from sampled ω (the controller never reads ω̇ from the plant).
* :class:`AgentController` — one AM's controller: role, gains, estimator; ``step`` → u_i.

The laws are written on scalars (3-vectors as Python floats): one control sample costs a few
µs instead of ≈ 30 µs of small NumPy calls. Every expression keeps the operations and their
order of the NumPy form it replaced (IEEE double either way), so the results are bit-identical;
the one BLAS call whose summation order could differ (the norm in the saturation) is still
made whenever its result can change the outcome.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from loadshare.bridge.scenario import Scenario

__all__ = [
    "attitude_law",
    "rate_law",
    "formation_law",
    "IncidentEdge",
    "incident_edges",
    "OmegaDotEstimator",
    "Observation",
    "AgentController",
    "rate_gain_scale",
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


def incident_edges(sc: Scenario, agent: int) -> list[IncidentEdge]:
    """The edges of the scenario's graph that touch ``agent``, in column order of D."""
    out = []
    z_ref = sc.z_ref()
    for k, (tail, head) in enumerate(sc.edges()):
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


def rate_gain_scale(sc: Scenario, agent: int) -> float:
    """Factor on (k_p, k_d) for ``agent`` so that Σ_i u_i,stab equals the nominal ū.

    nominal: 1 (each applies ū/n); leader: n / (number of leaders); follower: 0.
    """
    role = sc.roles[agent]
    if role == "follower":
        return 0.0
    if role == "nominal":
        return 1.0
    return sc.n / len(sc.leaders())


class AgentController:
    """The decentralized controller of one AM (paper Fig. 2).

    Parameters
    ----------
    sc : Scenario
        Gains, graph, roles, F.
    agent : int
        This AM's id (0-based).

    Notes
    -----
    ``u_i = s_i ū(k_p, k_d) / n + u_i,form`` with the role scale ``s_i`` of
    :func:`rate_gain_scale`; with ``control.rate_allocation = 'full'`` the
    division by n is dropped (what the paper's eq. 10 assumes). The result is
    saturated to ``control.max_speed_mps``.
    """

    def __init__(self, sc: Scenario, agent: int):
        if not 0 <= agent < sc.n:
            raise ValueError(f"agent id {agent} out of range 0..{sc.n - 1}")
        c = sc.control
        self.agent = agent
        self.role = sc.roles[agent]
        self.edges = incident_edges(sc, agent)
        self.neighbours = sorted({e.neighbour for e in self.edges})
        self.k_form = c.k_form
        self.kq = c.kq
        self.q_d = np.asarray(c.q_d, dtype=float) / np.linalg.norm(c.q_d)
        scale = rate_gain_scale(sc, agent) if sc.payload.present else 0.0
        per_agent = 1.0 if c.rate_allocation == "full" else 1.0 / sc.n
        self.kp = c.kp * scale
        self.kd = c.kd * scale
        self.alloc = per_agent
        self.force_n = sc.force_n
        self.max_speed = c.max_speed_mps
        self.estimator = OmegaDotEstimator(c.omega_dot_cutoff_hz)
        self._q_d = tuple(self.q_d.tolist())
        self._max_speed_sq = self.max_speed * self.max_speed * (1.0 - 1e-9)
        self._last_omega_d = (0.0, 0.0, 0.0)
        self._last_omega_dot = (0.0, 0.0, 0.0)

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
