"""Scenario files: one TOML file holds every value a run needs.

The file is read into frozen, typed dataclasses; this module parses and validates it and
nothing more (the formation geometry is ``bridge/formation.py``). Every key is a field declared
with :func:`entry`, its rule next to it (``between``, ``one_of``, …). Unknown keys, wrong types
and values out of range raise :class:`ScenarioError` with one line that names the key
(``section.key``) and what is allowed, e.g.::

    scenario error: control.kp = -1.0 is out of range (allowed: > 0)

Units are in the key names (``_s``, ``_m``, ``_kg``, ``_hz``, …) and in the
field docstrings below. Frames: the paper's body frame B (FLU, centred at the
true COM) unless a name says otherwise.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from loadshare.bridge import autopilots
from loadshare.bridge.errors import UserError
from loadshare.bridge.formation import GRAPHS, RADIUS_DRAWS, graph_edges

__all__ = [
    "ScenarioError",
    "Scenario",
    "PayloadConfig",
    "FormationConfig",
    "ControlConfig",
    "PlantConfig",
    "NetworkConfig",
    "AgentConfig",
    "FaultsConfig",
    "SecurityConfig",
    "load_scenario",
    "parse_scenario",
    "apply_overrides",
    "add_override_arguments",
    "scenario_from_args",
    "apply_fault_overrides",
    "ROLES",
    "HOME_LAT_DEG",
    "HOME_LON_DEG",
    "HOME_ALT_M",
    "PLANT_STARTS",
    "CONTROL_LAWS",
    "BOOT_PROFILES",
    "VEHICLE_RESPONSES",
    "RATE_ALLOCATIONS",
    "OMEGA_DOT_ESTIMATORS",
    "POSITION_SOURCES",
    "ATTITUDE_SOURCES",
    "END_STATES",
    "MAX_N",
    "Rule",
    "entry",
    "positive",
    "at_least",
    "between",
    "one_of",
    "each",
    "interval",
    "vehicle_ids",
    "agent_or_none",
    "SEED",
]

ROLES = ("nominal", "leader", "follower")

#: The one home of every simulated vehicle and the default shared reference of the agents:
#: PX4 SITL's default home (Zurich), also what ArduPilot SITL is started with (``--home``).
HOME_LAT_DEG = 47.397742
"""Home latitude [deg, WGS84]; the plant's local NED origin."""
HOME_LON_DEG = 8.545594
"""Home longitude [deg, WGS84]."""
HOME_ALT_M = 488.0
"""Home altitude [m, AMSL]; the ground of the plant (NED z = 0)."""

#: ``control.law``: the paper's laws as published, or the limit-aware extension.
CONTROL_LAWS = ("paper", "limit_aware")

#: ``control.speed_caps_from``: where the limit-aware law's speed caps come from.
SPEED_CAP_SOURCES = ("scenario", "autopilot")

#: ``plant.start``: where the vehicles are when the plant starts.
PLANT_STARTS = ("air", "ground")
#: ``plant.boot``: how long the simulated autopilots take from power-on to armable.
BOOT_PROFILES = ("short", "measured")
#: ``plant.vehicle_response``: how a vehicle flies its velocity setpoint ('ideal': from the next
#: step at any magnitude, the paper; 'autopilot': the motion model of its dialect, plant/motion.py).
VEHICLE_RESPONSES = ("ideal", "autopilot")
#: ``control.rate_allocation``: u_i = ū/n (paper text, eq. 7) or u_i = ū (what eq. 10 assumes).
RATE_ALLOCATIONS = ("split", "full")
#: ``control.omega_dot_estimator``: how ω̇ is estimated from sampled ω.
OMEGA_DOT_ESTIMATORS = ("backward_difference",)
#: ``agent.position_source``: LOCAL_POSITION_NED, or GLOBAL_POSITION_INT about a shared reference.
POSITION_SOURCES = ("local", "global")
#: ``agent.attitude_source``: ATTITUDE_QUATERNION, or the scenario's fixed attitude.
ATTITUDE_SOURCES = ("telemetry", "scenario")
#: ``agent.end_state``: hover in the dialect's hold mode, or land.
END_STATES = ("hold", "land")


class ScenarioError(UserError, ValueError):
    """A scenario value is missing, unknown, of the wrong type or out of range."""


# --------------------------------------------------------------------------- rules
#
# Every key is a field of a section dataclass below, declared with :func:`entry`: its default (whose type
# the file's value must have), what it allows (a :class:`Rule` made by one of the helpers), and for the
# shapes a default's type does not tell (a list of ids, of edges, a NAME = number table) its own coercion.

MAX_N = 250
"""Largest swarm a scenario may describe (``formation.n``); ids of vehicles and agents are below it."""


def _num(x: float) -> str:
    """A bound as the messages write it: 86400, 0.5, 1e5, 1e-5."""
    if 1e-3 <= abs(x) < 1e5 or x == 0:
        return str(int(x)) if float(x).is_integer() else repr(float(x))
    short = f"{x:.0e}".replace("e+0", "e").replace("e-0", "e-").replace("e+", "e")
    return short if float(short) == x else repr(x)


def _words(values: tuple[str, ...]) -> str:
    """'a', 'a' or 'b', 'a', 'b' or 'c'."""
    quoted = [repr(v) for v in values]
    return quoted[0] if len(quoted) == 1 else f"{', '.join(quoted[:-1])} or {quoted[-1]}"


@dataclass(frozen=True)
class Rule:
    """What one key allows: a test of its (already typed) value and the words that say what is allowed."""

    test: Callable[[Any], bool]
    """True if the value is allowed."""
    allowed: Callable[[Any], str]
    """The allowed values in words, given the failing value (made then: a registry read then counts)."""

    def check(self, key: str, value: Any) -> None:
        """Raise the one-line :class:`ScenarioError` naming ``key`` unless ``value`` is allowed."""
        if not self.test(value):
            raise _err(key, value, self.allowed(value))


def _bounds(lo: float, lo_open: bool, hi: float | None, note: str | None) -> Rule:
    text = f"{'>' if lo_open else '>='} {_num(lo)}" + ("" if hi is None else f" and <= {_num(hi)}")
    text += f" ({note})" if note else ""
    if lo_open:
        return Rule(lambda v: v > lo and (hi is None or v <= hi), lambda _v: text)
    return Rule(lambda v: v >= lo and (hi is None or v <= hi), lambda _v: text)


def positive(upto: float | None = None) -> Rule:
    """> 0 (and <= ``upto``)."""
    return _bounds(0, True, upto, None)


def at_least(lo: float, upto: float | None = None, note: str | None = None) -> Rule:
    """>= ``lo`` (and <= ``upto``); ``note`` says what a special value means, e.g. '0 = none'."""
    return _bounds(lo, False, upto, note)


def between(lo: float, hi: float) -> Rule:
    """``lo``..``hi``, both included."""
    return Rule(lambda v: lo <= v <= hi, lambda _v: f"{_num(lo)}..{_num(hi)}")


def one_of(values: tuple[str, ...] | Callable[[], tuple[str, ...]]) -> Rule:
    """One of ``values``: a tuple, or a callable read at each check (a registry: what is registered then)."""
    get = values if callable(values) else (lambda: values)
    return Rule(lambda v: v in get(), lambda _v: _words(get()))


def each(rule: Rule) -> Rule:
    """Every element of a fixed-length array passes ``rule`` ('3 values > 0 and <= 1e6')."""
    return Rule(lambda v: all(rule.test(x) for x in v), lambda v: f"{len(v)} values {rule.allowed(v)}")


def interval() -> Rule:
    """[t1, t2] with 0 <= t1 <= t2 (a time window [s]; equal values = empty)."""
    return Rule(lambda v: 0 <= v[0] <= v[1], lambda _v: "[t1, t2] with 0 <= t1 <= t2")


def vehicle_ids() -> Rule:
    """A list of vehicle ids (checked against formation.n once the whole file is read)."""
    return Rule(lambda v: all(0 <= x < MAX_N for x in v), lambda _v: "vehicle ids 0..n-1")


def agent_or_none() -> Rule:
    """An agent id, or -1 for none (checked against formation.n once the whole file is read)."""
    return Rule(lambda v: -1 <= v < MAX_N, lambda _v: "-1 (none) or an agent id")


SEED = Rule(lambda v: 0 <= v < 2**63, lambda _v: ">= 0 and < 2**63")
"""A seed of numpy's generators (a non-negative 64-bit integer)."""


def _int_list(key: str, value: Any) -> tuple[int, ...]:
    if not isinstance(value, (list, tuple)):
        raise ScenarioError(f"scenario error: {key} = {value!r} must be an array")
    if not all(isinstance(x, int) and not isinstance(x, bool) for x in value):
        raise ScenarioError(f"scenario error: {key} = {value!r} must be a list of integers")
    return tuple(int(x) for x in value)


def _edge_list(key: str, value: Any) -> tuple[tuple[int, int], ...]:
    if not isinstance(value, (list, tuple)):
        raise ScenarioError(f"scenario error: {key} = {value!r} must be an array")
    out = []
    for e in value:
        if not isinstance(e, (list, tuple)) or len(e) != 2 or not all(
            isinstance(x, int) and not isinstance(x, bool) for x in e
        ):
            raise ScenarioError(f"scenario error: {key} = {value!r} must be [[tail, head], ...]")
        out.append((int(e[0]), int(e[1])))
    return tuple(out)


def _number_table(key: str, value: Any) -> tuple[tuple[str, float], ...]:
    """``NAME = number`` pairs in file order (firmware parameter names: A-Z, 0-9, _, up to 16)."""
    if not isinstance(value, dict):
        raise ScenarioError(f"scenario error: {key} = {value!r} must be a table of NAME = number")
    out = []
    for name, x in value.items():
        if not (0 < len(name) <= 16 and all(c.isascii() and (c.isupper() or c.isdigit() or c == "_") for c in name)):
            raise ScenarioError(f"scenario error: {key}.{name} is not a parameter name (allowed: A-Z, 0-9, _, up to 16)")
        out.append((name, _coerce(f"{key}.{name}", x, 0.0)))
    return tuple(out)


_META = "loadshare.scenario"


@dataclass(frozen=True)
class _Key:
    rule: Rule | None
    coerce: Callable[[str, Any], Any] | None
    limit_aware_only: bool


def entry(default: Any, rule: Rule | None = None, *, coerce: Callable[[str, Any], Any] | None = None,
          limit_aware_only: bool = False) -> Any:
    """A scenario key: its default, what it allows, and (for a shape its default's type does not tell)
    its coercion ``coerce(key, raw) -> value``. ``limit_aware_only``: the key needs control.law =
    'limit_aware' unless it keeps its default (the paper's law knows no limits)."""
    return field(default=default, metadata={_META: _Key(rule, coerce, limit_aware_only)})


def _key_of(f: dataclasses.Field) -> _Key:
    return f.metadata.get(_META) or _Key(None, None, False)


# --------------------------------------------------------------------------- sections


@dataclass(frozen=True)
class PayloadConfig:
    """The carried object (paper Sec. II)."""

    mass_kg: float = entry(8.0, positive(upto=1e5))
    """Object mass m_obj [kg]; F = m_obj g / n per AM (paper leaves it open)."""
    g_mps2: float = entry(9.81, positive(upto=100))
    """Gravitational acceleration g [m/s²]."""
    inertia_kgm2: tuple[float, float, float] = entry((96.2, 96.2, 192.4), each(positive(upto=1e6)))
    """Diagonal of the inertia tensor J about the true COM, body axes [kg m²]."""
    initial_attitude: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    """q_IB(0) = [w, x, y, z], body FLU → world NWU (normalized on load)."""
    initial_omega_radps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """ω(0) [rad/s, body FLU] (Table I: 0)."""
    gyroscopic: bool = False
    """Add −J⁻¹(ω × Jω) to eq. 3 (the paper omits it)."""
    position_ned_m: tuple[float, float, float] = (0.0, 0.0, -10.0)
    """Payload COM [m, world NED]; fixed (the paper models attitude only)."""
    present: bool = True
    """False: no payload (free-flying AMs; attitude frozen at initial_attitude)."""


@dataclass(frozen=True)
class FormationConfig:
    """AM count, initial placement (paper eq. 22) and the formation (eqs. 12–15)."""

    n: int = entry(8, at_least(3, upto=MAX_N))
    """Number of AMs (paper: n ≥ 3)."""
    z_ref_m: float = entry(4.0, positive(upto=1000))
    """Side length of the reference regular polygon [m] (Table I 'z_ref')."""
    com_estimate_m: tuple[float, float] = (-1.5, 0.5)
    """Estimate of the COM, r̃_com [m, body xy] (Table I)."""
    radius_min_m: float = entry(0.5, positive())
    """Lower bound of the initial radius draw r ~ U(min, max) [m] (eq. 22)."""
    radius_max_m: float = entry(1.5, positive())
    """Upper bound of the initial radius draw [m]."""
    radius_draw: str = entry("per_agent", one_of(RADIUS_DRAWS))
    """'per_agent': one r per AM; 'shared': one r for all (eq. 22 is ambiguous)."""
    height_m: float = 0.0
    """Body z of every AM [m]; has no effect on torque (F is along z)."""
    graph: str = entry("path", one_of(GRAPHS))
    """Communication graph: 'path' (paper Fig. 3: i — i+1) or 'edges' (see ``edges``)."""
    edges: tuple[tuple[int, int], ...] = entry((), coerce=_edge_list)
    """With graph = 'edges': (tail, head) pairs, 0-based; must form a spanning tree."""


@dataclass(frozen=True)
class ControlConfig:
    """Gains (Table I) and the discrete-time realisation of the controllers."""

    kp: float = entry(10.0, positive())
    """Attitude-rate proportional gain k_p [eq. 7]."""
    kd: float = entry(5.0, at_least(0))
    """Attitude-rate derivative gain k_d [eq. 7]."""
    kq: float = entry(1.0, positive())
    """Attitude gain k_q [eq. 20]."""
    k_form: float = entry(5.0, at_least(0))
    """Formation gain k_form [eq. 14]."""
    q_d: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    """Desired attitude q_d = [w, x, y, z] (Table I)."""
    rate_hz: float = entry(100.0, at_least(1, upto=1000))
    """Control rate [Hz]; commands are held (zero-order hold) between samples."""
    omega_dot_estimator: str = entry("backward_difference", one_of(OMEGA_DOT_ESTIMATORS))
    """How ω̇ is estimated from sampled ω: 'backward_difference'."""
    omega_dot_cutoff_hz: float = entry(0.0, at_least(0))
    """First-order low-pass on the ω̇ estimate [Hz]; 0 = off."""
    rate_allocation: str = entry("split", one_of(RATE_ALLOCATIONS))
    """'split': u_i = ū/n (paper text, eq. 7); 'full': u_i = ū (what eq. 10 assumes)."""
    staleness_s: float = entry(0.5, positive())
    """A neighbour older than this [s of sim time] drops its edge term."""
    max_speed_mps: float = entry(100.0, positive(upto=1000))
    """Saturation of each AM's commanded speed |u_i| [m/s]. The paper has none; the
    default lies above every speed the paper scenarios reach (≈ 33 m/s at t = 0)."""
    law: str = entry("paper", one_of(CONTROL_LAWS))
    """'paper': eqs. 7, 12–15, 20 exactly (saturated to ``max_speed_mps``); 'limit_aware': the same
    laws with gains matched to ``response_time_s``, a prioritized direction-preserving saturation to
    the speed caps and the workspace below (attitude before formation; docs/paper-reproduction.md,
    "Beyond the paper")."""
    speed_cap_horizontal_mps: float = entry(0.0, at_least(0, upto=1000, note="0 = none"), limit_aware_only=True)
    """limit_aware: cap on the horizontal (world) speed of each setpoint [m/s]; 0 = none. The autopilot's
    own cap: PX4 MPC_XY_VEL_MAX, ArduCopter WPNAV_SPEED (cm/s there)."""
    speed_cap_up_mps: float = entry(0.0, at_least(0, upto=1000, note="0 = none"), limit_aware_only=True)
    """limit_aware: cap on the climb rate of each setpoint [m/s]; 0 = none (PX4 MPC_Z_VEL_MAX_UP,
    ArduCopter WPNAV_SPEED_UP)."""
    speed_cap_down_mps: float = entry(0.0, at_least(0, upto=1000, note="0 = none"), limit_aware_only=True)
    """limit_aware: cap on the descent rate of each setpoint [m/s]; 0 = none (PX4 MPC_Z_VEL_MAX_DN,
    ArduCopter WPNAV_SPEED_DN)."""
    speed_caps_from: str = entry("scenario", one_of(SPEED_CAP_SOURCES), limit_aware_only=True)
    """limit_aware: where the three speed caps come from: 'scenario' (the ``speed_cap_*`` keys above) or
    'autopilot' (each agent reads its vehicle's cap parameters with PARAM_REQUEST_READ after connecting,
    before it flies: PX4 MPC_XY_VEL_MAX / MPC_Z_VEL_MAX_UP / _DN, ArduCopter WPNAV_SPEED / _UP / _DN in
    cm/s; the ``speed_cap_*`` keys must then stay unset). docs/paper-reproduction.md, "Beyond the paper"."""
    response_time_s: float = entry(0.0, at_least(0, upto=10, note="0 = ideal"), limit_aware_only=True)
    """limit_aware: time constant τ of the vehicle's velocity response the gains are matched to [s]
    (first-order fit: time to 63 % of a step); 0 = ideal (the paper's gains)."""
    formation_gate_mps: float = entry(0.0, at_least(0, upto=1000, note="0 = off"), limit_aware_only=True)
    """limit_aware: U_g [m/s]: the formation term is weighted by max(0, 1 − |att|/U_g) when the attitude
    term asks |att| (attitude before formation while the payload is far from upright); 0 = off."""
    velocity_feedback_gain: float = entry(0.0, Rule(lambda v: v == 0 or 1 <= v <= 50, lambda _v: "0 (off) or >= 1 and <= 50"),
                                          limit_aware_only=True)
    """limit_aware: K ≥ 1 of the lag compensation u = v + K (u_d − v), v the AM's own flown velocity
    (LOCAL_POSITION_NED, relative to the payload): a first-order response τ then acts as τ/K, and the
    gains are matched to τ/K; 0 = off (the command is u_d)."""
    response_time_small_s: float = entry(0.0, at_least(0, upto=10, note="0 = off"), limit_aware_only=True)
    """limit_aware: τ₀ [s]: the rate and attitude gains are matched to τ(θ) = τ₀ + (τ − τ₀) min(1, θ/θ_s) at
    attitude error θ (τ = ``response_time_s``, θ_s = ``response_schedule_rad``): the small-signal response
    time near upright, the large-signal one far from it (a jerk- and acceleration-limited velocity loop
    answers small steps faster); 0 = off (the gains are matched to τ)."""
    response_schedule_rad: float = entry(0.0, at_least(0, upto=3.2, note="0 = off"), limit_aware_only=True)
    """limit_aware: θ_s [rad] of the gain schedule above (the attitude error from which on τ applies)."""
    workspace_radius_m: float = entry(0.0, at_least(0, upto=1000, note="0 = unlimited"), limit_aware_only=True)
    """limit_aware: reach of each manipulator [m]: the AM's grasp point stays within this distance of
    its home point on the payload (its start position r_i(0), body frame); 0 = unlimited."""


@dataclass(frozen=True)
class PlantConfig:
    """Numerical integration and AM actuation."""

    dt_s: float = entry(0.001, at_least(1e-5, upto=0.1))
    """RK4 step [s]."""
    velocity_lag_s: float = entry(0.0, at_least(0, upto=10))
    """First-order lag τ between commanded and actual AM velocity [s]; 0 = paper."""
    start: str = entry("air", one_of(PLANT_STARTS))
    """'air': every AM starts in the air at its scenario position (landed_state IN_AIR, as the
    paper); 'ground': on the ground (height 0) below it, ON_GROUND, so a client must arm and take
    off as on a real autopilot (needs payload.present = false)."""
    boot: str = entry("short", one_of(BOOT_PROFILES))
    """Boot profile of the simulated autopilots (docs/plant.md): 'short' (armable ≈ 1–1.5 s after
    start, tests stay fast) or 'measured' (the recorded ArduCopter 4.7 / PX4 1.16 SITL timelines:
    ArduCopter armable in GUIDED ≈ 39 s after its first HEARTBEAT, PX4 ≈ 4 s)."""
    boot_ready_s: float = entry(0.0, at_least(0, upto=600, note="0 = the profile's own"))
    """Time from power-on to armable in OFFBOARD/GUIDED [s]; the profile's boot timeline is
    stretched to it. 0 = the profile's own time."""
    vehicle_response: str = entry("ideal", one_of(VEHICLE_RESPONSES))
    """How a vehicle flies its velocity setpoint: 'ideal' (the setpoint is its velocity from the
    next step, at any magnitude: the paper) or 'autopilot' (the velocity loop, limits and airframe
    of the real stack it imitates, ``plant/motion.py``, docs/plant.md)."""
    autopilot_params: tuple[tuple[str, float], ...] = entry((), coerce=_number_table)
    """Table ``[plant.autopilot_params]`` NAME = value: the motion model's firmware parameters
    set at power-on (e.g. ``MPC_XY_VEL_MAX = 8.0``, ``WPNAV_ACCEL = 150.0``; firmware units);
    names and ranges are the dialect's (checked when the plant starts). Unset: firmware defaults."""


@dataclass(frozen=True)
class NetworkConfig:
    """Addresses of the MAVLink links and the Zenoh neighbour bus."""

    host: str = "127.0.0.1"
    """Address the plant binds and sends to (loopback unless told otherwise)."""
    offboard_base_port: int = entry(14540, between(1, 65535))
    """Vehicle i sends its offboard link to host:(offboard_base_port + i·stride)."""
    local_base_port: int = entry(14580, between(1, 65535))
    """Vehicle i sends from local port local_base_port + i·stride (PX4: 14580+i)."""
    port_stride: int = entry(1, between(1, 100))
    """Port distance between consecutive vehicles."""
    gcs_port: int = entry(14550, between(0, 65535))
    """Every vehicle also streams to host:gcs_port (QGroundControl, MAVProxy); 0 = off."""
    zenoh_base_port: int = entry(7447, between(1, 65535))
    """Agent i listens for Zenoh peers on tcp/host:(zenoh_base_port + i)."""
    swarm: str = ""
    """Zenoh key prefix loadshare/<swarm>/…; default: the scenario name."""
    dialect: str = entry(autopilots.PX4, one_of(lambda: autopilots.names()))
    """Autopilot the plant imitates: a name of bridge/autopilots.names() (built in: 'px4', 'ardupilot'), read at each check."""


@dataclass(frozen=True)
class AgentConfig:
    """How an agent drives its vehicle (``loadshare agent``; matters for real autopilots)."""

    position_source: str = entry("local", one_of(POSITION_SOURCES))
    """'local': LOCAL_POSITION_NED (plant, or autopilots sharing one origin); 'global':
    GLOBAL_POSITION_INT converted to NED about the reference point below (real multi-vehicle SITL)."""
    reference_lat_deg: float = entry(HOME_LAT_DEG, between(-90, 90))
    """Shared reference latitude [deg] for position_source = 'global' (default: the plant's home,
    PX4 SITL's default home)."""
    reference_lon_deg: float = entry(HOME_LON_DEG, between(-180, 180))
    """Shared reference longitude [deg]."""
    reference_alt_m: float = entry(HOME_ALT_M, between(-1000, 10000))
    """Shared reference altitude [m, AMSL]."""
    takeoff_alt_m: float = entry(5.0, between(0.5, 500))
    """Takeoff / climb altitude [m above the start] when the vehicle reports itself landed."""
    attitude_source: str = entry("telemetry", one_of(ATTITUDE_SOURCES))
    """'telemetry': q, ω from ATTITUDE_QUATERNION (carried payload); 'scenario': q = payload.initial_attitude,
    ω = 0 (free-flying vehicles whose own tilt and heading must not rotate the formation)."""
    arm_timeout_s: float = entry(120.0, positive(upto=3600))
    """Give up arming after this long [s of wall time] (real ArduPilot refuses for ~45 s after boot)."""
    lockstep_wait_s: float = entry(2.0, positive(upto=60))
    """Lockstep: wall-clock bound of the wait for the neighbours' messages of one sample [s]."""
    end_state: str = entry("hold", one_of(END_STATES))
    """Where the agent leaves its vehicle at the end: 'hold' (hover in the dialect's hold mode:
    PX4 AUTO.LOITER, ArduCopter LOITER) or 'land' (PX4 AUTO.LAND, ArduCopter LAND)."""


@dataclass(frozen=True)
class FaultsConfig:
    """Injected faults (docs/faults.md); every default is "no fault". Times are sim time [s]."""

    seed: int = entry(1, SEED)
    """Seed of every loss/jitter draw (decisions are keyed by (seed, vehicle or edge, stamp))."""
    link_vehicles: tuple[int, ...] = entry((), vehicle_ids(), coerce=_int_list)
    """Vehicle ids whose MAVLink link gets the link_* faults (empty = all)."""
    link_loss_pct: float = entry(0.0, between(0, 100))
    """Setpoints dropped at the plant's endpoint [% of control steps]."""
    link_latency_s: float = entry(0.0, between(0, 10))
    """Delay of each setpoint until it takes effect [s of sim time, rounded to control steps]."""
    link_jitter_s: float = entry(0.0, between(0, 10))
    """Extra uniform random delay 0..jitter [s of sim time], delivery kept in order."""
    link_cut_s: tuple[float, float] = entry((0.0, 0.0), interval())
    """[t1, t2): nothing passes the link in either direction (equal values = no cut)."""
    zenoh_edges: tuple[tuple[int, int], ...] = entry((), coerce=_edge_list)
    """Graph edges [[a, b], ...] (both directions) that get the zenoh_* faults (empty = all)."""
    zenoh_loss_pct: float = entry(0.0, between(0, 100))
    """Neighbour messages dropped at the receiver [%]."""
    zenoh_latency_s: float = entry(0.0, between(0, 10))
    """Neighbour messages become visible this much later [s of sim time]."""
    zenoh_partition_s: tuple[float, float] = entry((0.0, 0.0), interval())
    """[t1, t2): messages stamped in this window are dropped on the selected edges."""
    kill_agent: int = entry(-1, agent_or_none())
    """Agent that ``loadshare run`` kills with SIGKILL at ``kill_at_s`` (-1 = none)."""
    kill_at_s: float = entry(0.0, at_least(0))
    """Sim time of the kill [s]."""
    restart_at_s: float = -1.0
    """Sim time at which the killed agent is started again [s] (< 0 = never)."""
    stop_setpoints_agent: int = entry(-1, agent_or_none())
    """Agent that stops sending setpoints at ``stop_setpoints_at_s`` (-1 = none)."""
    stop_setpoints_at_s: float = entry(0.0, at_least(0))
    """Sim time from which that agent sends no setpoints [s]."""

    @property
    def any(self) -> bool:
        """True when some fault is configured."""
        return self != FaultsConfig(seed=self.seed)


@dataclass(frozen=True)
class SecurityConfig:
    """MAVLink 2 signing (docs/faults.md)."""

    mavlink_key_file: str = ""
    """Secret key file (32 raw bytes, or 64 hex digits, or base64 text); '' = no signing.
    ``{i}`` in the name is replaced by the vehicle id (one key per vehicle). A relative
    path is relative to the scenario file's folder."""


# --------------------------------------------------------------------------- scenario


@dataclass(frozen=True)
class Scenario:
    """A complete, validated scenario."""

    name: str
    description: str = entry("")
    """Free text."""
    duration_s: float = entry(30.0, positive(upto=86400))
    """Simulated duration [s]."""
    seed: int = entry(1, SEED)
    """Seed of the initial radius draw (eq. 22)."""
    payload: PayloadConfig = field(default_factory=PayloadConfig)
    formation: FormationConfig = field(default_factory=FormationConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    roles: tuple[str, ...] = ()
    """Role of each AM: 'nominal', 'leader' or 'follower' (length n)."""
    plant: PlantConfig = field(default_factory=PlantConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    faults: FaultsConfig = field(default_factory=FaultsConfig)
    security: SecurityConfig = field(default_factory=SecurityConfig)
    paper: dict[str, Any] = field(default_factory=dict)
    """The paper's reported figures for this scenario (for reports only)."""
    source: str = ""
    """Path of the file this came from ('' if built in code)."""

    # ---- derived quantities (pure functions of the fields) ----

    @property
    def n(self) -> int:
        """Number of AMs."""
        return self.formation.n

    @property
    def force_n(self) -> float:
        """Per-AM force F = m_obj g / n [N], along body +z."""
        return self.payload.mass_kg * self.payload.g_mps2 / self.n

    @property
    def control_period_s(self) -> float:
        """Control period [s]."""
        return 1.0 / self.control.rate_hz

    @property
    def substeps(self) -> int:
        """RK4 steps per control period."""
        return int(round(self.control_period_s / self.plant.dt_s))

    @property
    def steps(self) -> int:
        """Control steps in the whole run."""
        return int(round(self.duration_s * self.control.rate_hz))

    @property
    def swarm(self) -> str:
        """Zenoh key prefix component for this swarm."""
        return self.network.swarm or self.name

    def leaders(self) -> list[int]:
        """Ids of the AMs that run the attitude controllers ('nominal' or 'leader')."""
        return [i for i, role in enumerate(self.roles) if role != "follower"]

    def with_n(self, n: int) -> "Scenario":
        """The same scenario with n AMs: the formation, roles and graph scaled to n.

        Roles: with a leader-follower scenario the leader ids that still exist are
        kept (at least AM 0 leads); otherwise all keep the scenario's role.
        """
        if n < 3:
            raise ScenarioError(f"scenario error: formation.n = {n} is out of range (allowed: >= 3)")
        if self.formation.graph != "path":
            raise ScenarioError("scenario error: --n needs formation.graph = 'path'")
        kinds = set(self.roles)
        if kinds == {"nominal"} or kinds == {"follower"}:
            roles = (self.roles[0],) * n
        else:
            leaders = [i for i in self.leaders() if i < n] or [0]
            roles = tuple("leader" if i in leaders else "follower" for i in range(n))
        return dataclasses.replace(
            self, formation=dataclasses.replace(self.formation, n=n), roles=roles
        )


# --------------------------------------------------------------------------- parsing


#: The file's section tables, from the Scenario's fields whose default is a section dataclass.
_SECTIONS: dict[str, type] = {
    f.name: f.default_factory
    for f in dataclasses.fields(Scenario)
    if f.default_factory is not dataclasses.MISSING and dataclasses.is_dataclass(f.default_factory)
}
#: The keys of the [scenario] table besides ``name``: the Scenario's own fields declared with :func:`entry`.
_HEAD = tuple(f for f in dataclasses.fields(Scenario) if _META in f.metadata)


def _err(key: str, value: Any, allowed: str) -> ScenarioError:
    return ScenarioError(f"scenario error: {key} = {value!r} is out of range (allowed: {allowed})")


def _coerce(key: str, value: Any, default: Any) -> Any:
    """Check ``value`` against the type of ``default`` and convert it."""
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ScenarioError(f"scenario error: {key} = {value!r} must be true or false")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"scenario error: {key} = {value!r} must be an integer")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ScenarioError(f"scenario error: {key} = {value!r} must be a number")
        if not math.isfinite(value):
            raise ScenarioError(f"scenario error: {key} = {value!r} must be finite")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ScenarioError(f"scenario error: {key} = {value!r} must be a string")
        return value
    if isinstance(default, tuple):
        if not isinstance(value, (list, tuple)):
            raise ScenarioError(f"scenario error: {key} = {value!r} must be an array")
        if len(value) != len(default):
            raise ScenarioError(
                f"scenario error: {key} = {value!r} must have {len(default)} elements"
            )
        return tuple(_coerce(f"{key}[{i}]", v, d) for i, (v, d) in enumerate(zip(value, default, strict=False)))
    raise AssertionError(f"no coercion for {key}")  # pragma: no cover - schema bug


def _value(key: str, f: dataclasses.Field, raw: Any) -> Any:
    """The typed, checked value of one key (field ``f``) from the file's ``raw`` value."""
    spec = _key_of(f)
    value = spec.coerce(key, raw) if spec.coerce else _coerce(key, raw, f.default)
    if spec.rule is not None:
        spec.rule.check(key, value)
    return value


def _section(name: str, cls: type, table: Any) -> Any:
    if not isinstance(table, dict):
        raise ScenarioError(f"scenario error: [{name}] must be a table")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    values = {}
    for key, raw in table.items():
        full = f"{name}.{key}"
        if key not in fields:
            raise ScenarioError(
                f"scenario error: unknown key {full} (known: {', '.join(sorted(fields))})"
            )
        values[key] = _value(full, fields[key], raw)
    return cls(**values)


def parse_scenario(doc: dict[str, Any], source: str = "") -> Scenario:
    """Validate a parsed TOML document and build a :class:`Scenario`.

    Raises
    ------
    ScenarioError
        With one line naming the offending key and the allowed values.
    """
    doc = dict(doc)
    head = doc.pop("scenario", None)
    if not isinstance(head, dict) or "name" not in head:
        raise ScenarioError("scenario error: missing [scenario] table with a 'name'")
    head = dict(head)
    name = head.pop("name")
    if not isinstance(name, str) or not name or not all(c.isalnum() or c in "-_" for c in name):
        raise ScenarioError(
            f"scenario error: scenario.name = {name!r} is out of range (allowed: letters, digits, '-', '_')"
        )
    kwargs: dict[str, Any] = {"name": name, "source": source}
    for f in _HEAD:
        if f.name in head:
            kwargs[f.name] = _value(f"scenario.{f.name}", f, head.pop(f.name))
    if head:
        raise ScenarioError(
            f"scenario error: unknown key scenario.{sorted(head)[0]} "
            f"(known: name, {', '.join(f.name for f in _HEAD)})"
        )
    for sec, cls in _SECTIONS.items():
        kwargs[sec] = _section(sec, cls, doc.pop(sec, {}))
    roles_raw = doc.pop("roles", {"default": "nominal"})
    paper = doc.pop("paper", {})
    if doc:
        raise ScenarioError(
            f"scenario error: unknown table [{sorted(doc)[0]}] "
            f"(known: scenario, {', '.join(_SECTIONS)}, roles, paper)"
        )
    if not isinstance(paper, dict):
        raise ScenarioError("scenario error: [paper] must be a table")
    kwargs["paper"] = paper
    n = kwargs["formation"].n
    kwargs["roles"] = _parse_roles(roles_raw, n)
    sc = Scenario(**kwargs)
    _check_cross(sc)
    return sc


def _parse_roles(raw: Any, n: int) -> tuple[str, ...]:
    """``[roles]`` with ``default = 'nominal'|'leader'|'follower'`` and optional ``leaders = [ids]``."""
    if not isinstance(raw, dict):
        raise ScenarioError("scenario error: [roles] must be a table")
    raw = dict(raw)
    default = raw.pop("default", "nominal")
    one_of(ROLES).check("roles.default", default)
    leaders = raw.pop("leaders", [])
    if raw:
        raise ScenarioError(f"scenario error: unknown key roles.{sorted(raw)[0]} (known: default, leaders)")
    if not isinstance(leaders, list) or not all(
        isinstance(i, int) and not isinstance(i, bool) for i in leaders
    ):
        raise ScenarioError(f"scenario error: roles.leaders = {leaders!r} must be a list of AM ids")
    for i in leaders:
        if not 0 <= i < n:
            raise _err("roles.leaders", leaders, f"ids 0..{n - 1}")
    if len(set(leaders)) != len(leaders):
        raise ScenarioError(f"scenario error: roles.leaders = {leaders!r} has duplicates")
    if leaders and default == "nominal":
        raise ScenarioError(
            "scenario error: roles.leaders needs roles.default = 'follower' (leaders and nominal AMs cannot mix)"
        )
    return tuple("leader" if i in leaders else default for i in range(n))


def _check_cross(sc: Scenario) -> None:
    """Checks that involve several keys."""
    f = sc.formation
    if f.radius_max_m < f.radius_min_m:
        raise ScenarioError(
            f"scenario error: formation.radius_max_m = {f.radius_max_m!r} is out of range "
            f"(allowed: >= formation.radius_min_m = {f.radius_min_m!r})"
        )
    if abs(sc.control_period_s * 1000 - round(sc.control_period_s * 1000)) > 1e-9:
        raise ScenarioError(
            f"scenario error: control.rate_hz = {sc.control.rate_hz!r} is out of range "
            "(allowed: a period that is a whole number of milliseconds, e.g. 20, 50, 100, 250, 500, 1000)"
        )
    ratio = sc.control_period_s / sc.plant.dt_s
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ScenarioError(
            f"scenario error: plant.dt_s = {sc.plant.dt_s!r} is out of range "
            f"(allowed: 1/control.rate_hz = {sc.control_period_s!r} divided by a whole number)"
        )
    q = np.asarray(sc.payload.initial_attitude)
    if np.linalg.norm(q) < 1e-6:
        raise _err("payload.initial_attitude", list(q), "a non-zero quaternion [w, x, y, z]")
    if np.linalg.norm(sc.control.q_d) < 1e-6:
        raise _err("control.q_d", list(sc.control.q_d), "a non-zero quaternion [w, x, y, z]")
    if f.graph == "edges":
        _check_tree(f.edges, f.n)
    if sc.payload.present and not sc.leaders():
        raise ScenarioError(
            "scenario error: roles: with a payload at least one AM must be 'nominal' or 'leader'"
        )
    if sc.plant.start == "ground" and sc.payload.present:
        raise ScenarioError(
            "scenario error: plant.start = 'ground' is out of range (allowed: 'air' while payload.present = true; "
            "'ground' needs payload.present = false)"
        )
    _check_limits(sc.control)
    if sc.plant.vehicle_response == "autopilot" and sc.plant.velocity_lag_s > 0:
        raise ScenarioError(
            f"scenario error: plant.velocity_lag_s = {sc.plant.velocity_lag_s!r} is out of range "
            "(allowed: 0 with plant.vehicle_response = 'autopilot', whose motion model has the stack's own lag)"
        )
    _check_faults(sc)
    top = sc.network.offboard_base_port + (f.n - 1) * sc.network.port_stride
    if top > 65535:
        raise _err("network.offboard_base_port", sc.network.offboard_base_port, f"ports up to 65535 for n = {f.n}")


def _check_limits(c: ControlConfig) -> None:
    """The limit keys (``entry(..., limit_aware_only=True)``) mean something to the limit-aware law only:
    set with the paper's law they are an error. Caps read from the autopilot have one home: the vehicle."""
    if c.law != "paper":
        if (c.response_time_small_s > 0.0) != (c.response_schedule_rad > 0.0):
            key, other = (("response_time_small_s", "response_schedule_rad") if c.response_time_small_s > 0.0
                          else ("response_schedule_rad", "response_time_small_s"))
            raise ScenarioError(f"scenario error: control.{key} = {getattr(c, key)!r} needs control.{other} > 0 "
                                "(the gain schedule has both)")
        if c.response_time_small_s > 0.0 and c.response_time_s <= 0.0:
            raise ScenarioError(f"scenario error: control.response_time_small_s = {c.response_time_small_s!r} needs "
                                "control.response_time_s > 0 (the schedule goes from one matched design to the other)")
        if c.speed_caps_from == "autopilot":
            for key in ("speed_cap_horizontal_mps", "speed_cap_up_mps", "speed_cap_down_mps"):
                if getattr(c, key) != 0.0:
                    raise ScenarioError(
                        f"scenario error: control.{key} = {getattr(c, key)!r} conflicts with control.speed_caps_from = "
                        "'autopilot' (the caps are the vehicle's parameters; leave the key unset)"
                    )
        return
    for f in dataclasses.fields(c):
        if _key_of(f).limit_aware_only and getattr(c, f.name) != f.default:
            raise ScenarioError(
                f"scenario error: control.{f.name} = {getattr(c, f.name)!r} needs control.law = 'limit_aware' "
                "(the paper's law knows no limits)"
            )


def _check_faults(sc: Scenario) -> None:
    """Fault options that depend on n and the graph."""
    fa, n = sc.faults, sc.formation.n
    for i in fa.link_vehicles:
        if not 0 <= i < n:
            raise _err("faults.link_vehicles", list(fa.link_vehicles), f"vehicle ids 0..{n - 1}")
    f = sc.formation
    edges = {frozenset(e) for e in graph_edges(f.graph, f.n, f.edges)}
    for e in fa.zenoh_edges:
        if frozenset(e) not in edges:
            raise _err("faults.zenoh_edges", [list(x) for x in fa.zenoh_edges], "edges of the communication graph")
    for key in ("kill_agent", "stop_setpoints_agent"):
        if getattr(fa, key) >= n:
            raise _err(f"faults.{key}", getattr(fa, key), f"-1 (none) or 0..{n - 1}")
    if fa.kill_agent >= 0 and 0 <= fa.restart_at_s <= fa.kill_at_s:
        raise _err("faults.restart_at_s", fa.restart_at_s, f"> faults.kill_at_s = {fa.kill_at_s!r}, or < 0 (never)")


def _check_tree(edges: tuple[tuple[int, int], ...], n: int) -> None:
    if len(edges) != n - 1:
        raise _err("formation.edges", [list(e) for e in edges], f"{n - 1} edges (a spanning tree of n = {n})")
    parent = list(range(n))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for t, h in edges:
        if not (0 <= t < n and 0 <= h < n) or t == h:
            raise _err("formation.edges", [t, h], f"distinct ids 0..{n - 1}")
        a, b = find(t), find(h)
        if a == b:
            raise _err("formation.edges", [list(e) for e in edges], "a spanning tree (this has a cycle)")
        parent[a] = b


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file.

    Raises
    ------
    ScenarioError
        If the file is missing, is not TOML, or any value is invalid.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(f"scenario error: cannot read {p}: {exc.strerror}") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"scenario error: {p} is not valid TOML: {exc}") from None
    return parse_scenario(doc, source=str(p))


def apply_overrides(sc: Scenario, n: int | None = None, duration_s: float | None = None) -> Scenario:
    """The scenario with the command-line overrides ``--n`` and ``--duration`` applied.

    Raises
    ------
    ScenarioError
        If a value is out of range (one line, naming the option).
    """
    if n is not None:
        sc = sc.with_n(n)
    if duration_s is not None:
        if not (math.isfinite(duration_s) and 0 < duration_s <= 86400):
            raise ScenarioError(f"scenario error: --duration {duration_s!r} is out of range (allowed: > 0 and <= 86400)")
        sc = dataclasses.replace(sc, duration_s=float(duration_s))
    return sc


def apply_fault_overrides(sc: Scenario, items: list[str] | None = None, mavlink_key: str | None = None) -> Scenario:
    """The scenario with ``--fault KEY=VALUE`` (a ``[faults]`` key, VALUE a TOML literal) and
    ``--mavlink-key FILE`` applied, validated exactly like the file.

    Raises
    ------
    ScenarioError
        One line naming the option or key.
    """
    if items:
        table = dataclasses.asdict(sc.faults)
        for item in items:
            key, sep, raw = item.partition("=")
            key = key.strip()
            if not sep or not key:
                raise ScenarioError(f"scenario error: --fault {item!r} must be KEY=VALUE (a [faults] key)")
            if key not in table:
                raise ScenarioError(f"scenario error: --fault {key}: unknown key faults.{key} "
                                    f"(known: {', '.join(sorted(table))})")
            try:
                value = tomllib.loads(f"v = {raw.strip()}")["v"]
            except tomllib.TOMLDecodeError:
                raise ScenarioError(f"scenario error: --fault {key}={raw!r}: value is not a number, list or string") from None
            table[key] = value
        faults = _section("faults", FaultsConfig, table)
        sc = dataclasses.replace(sc, faults=faults)
    _check_faults(sc)  # also after --n
    if mavlink_key is not None:
        sc = dataclasses.replace(sc, security=dataclasses.replace(sc.security, mavlink_key_file=str(Path(mavlink_key).resolve())))
    return sc


def add_override_arguments(parser: Any) -> None:
    """Add ``--n N``, ``--duration S``, ``--fault KEY=VALUE`` and ``--mavlink-key FILE`` to a parser
    (plant, agent, run, reference)."""
    parser.add_argument("--n", type=int, default=None, help="number of AMs (formation and roles scaled to n)")
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="simulated duration [s] (default: the scenario's)")
    parser.add_argument("--fault", action="append", default=None, metavar="KEY=VALUE",
                        help="set a [faults] key (repeatable), e.g. --fault zenoh_loss_pct=10 (docs/faults.md)")
    parser.add_argument("--mavlink-key", default=None, metavar="FILE",
                        help="MAVLink 2 signing key file (as [security] mavlink_key_file)")


def scenario_from_args(path: str | Path, args: Any) -> Scenario:
    """Load a scenario file and apply ``args.n`` / ``args.duration`` / ``args.fault`` / ``args.mavlink_key``."""
    sc = apply_overrides(load_scenario(path), getattr(args, "n", None), getattr(args, "duration", None))
    return apply_fault_overrides(sc, getattr(args, "fault", None), getattr(args, "mavlink_key", None))
