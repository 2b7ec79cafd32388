"""Per-operation costs of one control step, measured in this process (``loadshare bench``'s micro part).

The networked loop costs far more CPU per step than the in-process reference (docs/benchmarks.md).
This part takes the hot path apart: every operation that a lockstep step performs once per step
or once per AM, timed alone on real objects (pymavlink encoders and parsers, the plant's
:class:`~loadshare.plant.vehicle.Vehicle` and dynamics, the agent's controller, a
:class:`~loadshare.bridge.neighbours.NeighbourBus` on a Zenoh session, UDP sockets on
127.0.0.1). Each figure is the median over rounds of the mean time of one call [µs]; nothing
waits, so the sum of a step's operations is the CPU a step needs without its event loops,
wake-ups and records. ``loadshare bench`` sets it beside the CPU per step measured in the
lockstep rows of the same invocation: the difference is what the processes spend around these
operations.

Nothing here asserts a figure (benchmarks are not tests).
"""

from __future__ import annotations

import dataclasses
import socket
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh

from loadshare.agents.control import AgentController, ControllerParams, Observation
from loadshare.bridge.frames import C_FLIP, frd_to_paper_body, mavlink_quat_to_paper, ned_to_paper_world, quat_rotmat
from loadshare.bridge.mav import VELOCITY_TYPE_MASK, mavlink, new_parser, parse_datagram
from loadshare.bridge.neighbours import Inbox, NeighbourBus
from loadshare.bridge.scenario import Scenario
from loadshare.bridge.telemetry_table import SAMPLE_MESSAGES
from loadshare.bridge.zenoh_config import session_config
from loadshare.plant import telemetry
from loadshare.plant.dynamics import Plant
from loadshare.plant.vehicle import Vehicle

__all__ = ["OPERATIONS", "time_call_us", "measure", "step_budget", "markdown_table"]

OPERATIONS: dict[str, tuple[str, str, str]] = {
    "plant_views": ("plant", "step", "telemetry quantities of all AMs (telemetry.am_views)"),
    "plant_dynamics": ("plant", "step", "dynamics of one control period (Plant.advance, all substeps)"),
    "plant_encode_sample": ("plant", "AM", "encode ATTITUDE_QUATERNION + LOCAL_POSITION_NED (telemetry.build, pymavlink send)"),
    "plant_parse_setpoint": ("plant", "AM", "parse a SET_POSITION_TARGET_LOCAL_NED datagram (parse_datagram)"),
    "plant_apply_setpoint": ("plant", "AM", "apply the setpoint (Vehicle.handle: checks, frame conversion)"),
    "udp_datagram": ("both", "AM", "one datagram sendto + recvfrom on 127.0.0.1, no wake-up (each side: one per AM)"),
    "agent_parse_sample": ("agent", "AM", "parse the sample datagram, two frames (parse_datagram)"),
    "agent_frames": ("agent", "AM", "sample frames: q, ω, R(q), neighbour edges, v_NED = C R u"),
    "agent_control": ("agent", "AM", "control law (AgentController.step)"),
    "agent_bus": ("agent", "AM", "publish own state, delivered to 2 hosted neighbours (Zenoh put, callbacks, Inbox)"),
    "agent_encode_setpoint": ("agent", "AM", "encode SET_POSITION_TARGET_LOCAL_NED (pymavlink send)"),
}
"""key → (process: 'plant', 'agent' or 'both', per 'step' or per 'AM', what is timed)."""


def time_call_us(fn: Callable[[], Any], number: int, rounds: int = 7) -> float:
    """Median over ``rounds`` of the mean wall time of one ``fn()`` call [µs] (after one warm-up round)."""
    fn()
    means = []
    for r in range(rounds + 1):
        t0 = time.perf_counter_ns()
        for _ in range(number):
            fn()
        if r:  # round 0 warms caches and lazy imports
            means.append((time.perf_counter_ns() - t0) / 1e3 / number)
    return statistics.median(means)


class _Sink:
    """pymavlink's encoder file: keeps the last frames written."""

    def __init__(self):
        self.frames: list[bytes] = []

    def write(self, buf: bytes) -> None:
        self.frames.append(buf)

    def take(self) -> bytes:
        out, self.frames = b"".join(self.frames), []
        return out


def measure(sc: Scenario, number: int = 2000) -> dict[str, float]:
    """Cost [µs] of every :data:`OPERATIONS` entry for scenario ``sc`` (its n, gains, graph and plant).

    Opens one Zenoh peer session that listens and connects nowhere (scouting off) and two UDP
    sockets on 127.0.0.1; closes them before returning.
    """
    n = sc.n
    out: dict[str, float] = {}
    plant = Plant.from_scenario(sc, held=False, on_ground=False)
    s = plant.state
    payload_ned = np.asarray(sc.payload.position_ned_m, dtype=float)
    out["plant_views"] = time_call_us(lambda: telemetry.am_views(s.q, s.omega, s.r, s.v, payload_ned, 0), number)
    u = np.zeros((n, 3))
    out["plant_dynamics"] = time_call_us(lambda: plant.advance(u, sc.substeps), max(1, number // 10))
    views = telemetry.am_views(s.q, s.omega, s.r, s.v, payload_ned, 0)

    sink = _Sink()
    plant_mav = mavlink.MAVLink(sink, srcSystem=1, srcComponent=1)
    veh = Vehicle(0, "px4", plant_mav, sc.control.max_speed_mps)
    build = telemetry.build

    def send_sample() -> bytes:  # what the plant's publish encodes for one vehicle
        for mid in SAMPLE_MESSAGES:  # the telemetry table's sample (bridge/telemetry_table.py)
            plant_mav.send(build(plant_mav, mid, veh, views, 0, 0))
        return sink.take()

    def send_step() -> None:  # one step's samples of all n vehicles on this step's views (fresh: what every
        # vehicle shares, the payload's attitude messages and the position rows, is built once per step, as in the plant)
        fresh = dataclasses.replace(views, shared={})
        for i in range(n):
            for mid in SAMPLE_MESSAGES:
                plant_mav.send(build(plant_mav, mid, veh, fresh, i, 0))
        sink.take()

    out["plant_encode_sample"] = time_call_us(send_step, max(1, number // n)) / n
    sample_datagram = send_sample()

    agent_mav = mavlink.MAVLink(sink, srcSystem=1, srcComponent=mavlink.MAV_COMP_ID_ONBOARD_COMPUTER)

    def send_setpoint() -> bytes:  # the arguments of MavlinkLink.send_velocity
        agent_mav.set_position_target_local_ned_send(
            0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, VELOCITY_TYPE_MASK, 0.0, 0.0, 0.0, 0.1, -0.2, 0.05,
            0.0, 0.0, 0.0, 0.0, 0.0)
        return sink.take()

    out["agent_encode_setpoint"] = time_call_us(send_setpoint, number)
    setpoint_datagram = send_setpoint()

    plant_parser = new_parser(1, 1)
    out["plant_parse_setpoint"] = time_call_us(lambda: parse_datagram(plant_parser, setpoint_datagram), number)
    setpoint = parse_datagram(new_parser(1, 1), setpoint_datagram).messages[0]
    q = s.q.copy()
    out["plant_apply_setpoint"] = time_call_us(lambda: veh.handle(setpoint, 1.0, 1.0, q), number)
    if not veh.have_setpoint or veh.counters["setpoint_rejected"] or not np.any(veh.u_cmd):
        raise RuntimeError(f"micro: the plant did not take the setpoint ({dict(veh.counters)})")
    agent_parser = new_parser(1, mavlink.MAV_COMP_ID_ONBOARD_COMPUTER)
    out["agent_parse_sample"] = time_call_us(lambda: parse_datagram(agent_parser, sample_datagram), number)

    sample = sorted(parse_datagram(new_parser(1, 1), sample_datagram).messages, key=lambda m: m.get_type())
    if [m.get_type() for m in sample] != ["ATTITUDE_QUATERNION", "LOCAL_POSITION_NED"]:
        raise RuntimeError(f"micro: the sample datagram held {[m.get_type() for m in sample]}")
    att, local = sample
    neighbour_ned = [np.array([local.x + 4.0, local.y, local.z]), np.array([local.x, local.y + 4.0, local.z])]
    ctrl = AgentController(ControllerParams.from_scenario(sc, min(1, n - 1)))
    u_body = np.array([0.1, 0.0, 0.0])

    def frames() -> tuple:  # what the agent's link and sample do with the two messages
        q_frd = np.array([att.q1, att.q2, att.q3, att.q4])
        rates = np.array([att.rollspeed, att.pitchspeed, att.yawspeed])
        pos = np.array([local.x, local.y, local.z])
        np.array([local.vx, local.vy, local.vz])
        qp = mavlink_quat_to_paper(q_frd)
        omega = frd_to_paper_body(rates)
        R = quat_rotmat(qp)
        p_i = ned_to_paper_world(pos)
        rel = {j: (ned_to_paper_world(p_j) - p_i) @ R for j, p_j in zip(ctrl.neighbours, neighbour_ned, strict=False)}
        C_FLIP @ (R @ u_body)
        return qp, omega, rel

    out["agent_frames"] = time_call_us(frames, number)
    qp, omega, rel = frames()
    k = [0]

    def control() -> None:
        k[0] += 1
        ctrl.step(Observation(t=k[0] * 0.01, q=qp, omega=omega, rel=rel))

    out["agent_control"] = time_call_us(control, number)
    out["agent_bus"] = _bus_us(sc, number)
    out["udp_datagram"] = _udp_us(sample_datagram, number)
    return out


def _bus_us(sc: Scenario, number: int) -> float:
    """Agent 1 publishes; agents 0 and 2 (its path neighbours) share its session and inbox."""
    conf = session_config(listen=[], connect=[], mode="peer")
    with zenoh.open(conf) as session:
        inbox = Inbox()
        ids = range(3)
        buses = [NeighbourBus(sc.swarm or "micro", i, [j for j in (i - 1, i + 1) if j in ids], ids, session=session, inbox=inbox,
                              staleness_s=1.0) for i in ids]
        for b in buses:
            b.open()
        try:
            pos = np.array([1.0, 2.0, -10.0])
            seq = [0]

            def publish() -> None:
                seq[0] += 1
                buses[1].publish(seq[0], seq[0] * 10, pos)
                inbox.dispatch(clear=False)

            return time_call_us(publish, number)
        finally:
            for b in buses:
                b.close()
            inbox.close()


def _udp_us(data: bytes, number: int) -> float:
    a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        a.bind(("127.0.0.1", 0))
        b.bind(("127.0.0.1", 0))
        addr = b.getsockname()

        def once() -> None:
            a.sendto(data, addr)
            b.recvfrom(65535)

        return time_call_us(once, number)
    finally:
        a.close()
        b.close()


def step_budget(costs: dict[str, float], n: int) -> dict[str, float]:
    """CPU [ms] of one control step of ``n`` AMs by process: the sum of its operations.

    ``plant_ms`` and ``agents_ms`` (each side sends and receives one datagram per AM) and
    ``total_ms``; ``mavlink_ms`` is the pymavlink share of the total (encode and parse on both sides).
    """
    per: dict[str, float] = {"plant": 0.0, "agent": 0.0}
    for key, (proc, unit, _) in OPERATIONS.items():
        c = costs.get(key)
        if c is None:
            continue
        for side in per if proc == "both" else (proc,):
            per[side] += (n if unit == "AM" else 1) * c
    mav = n * sum(costs.get(k, 0.0) for k in ("plant_encode_sample", "plant_parse_setpoint", "agent_parse_sample",
                                               "agent_encode_setpoint"))
    return {"plant_ms": per["plant"] / 1e3, "agents_ms": per["agent"] / 1e3,
            "total_ms": (per["plant"] + per["agent"]) / 1e3, "mavlink_ms": mav / 1e3}


def markdown_table(micro: dict) -> list[str]:
    """Lines of the micro part's tables (``bench["micro"]``: ``n``, ``costs_us``, ``budget_ms``, ``measured``;
    ``measured["plant_cpu_ms_per_step"]``, when known, splits what goes around the operations by process)."""
    costs, n = micro.get("costs_us", {}), micro.get("n")
    lines = ["| operation [µs per call] | process | per | µs |", "|---|---|---|---|"]
    for key, (proc, unit, what) in OPERATIONS.items():
        if key in costs:
            lines.append(f"| {what} | {proc} | {unit} | {costs[key]:.1f} |")
    b = micro.get("budget_ms", {})
    if b:
        lines += ["", f"| one lockstep step, n = {n} [ms CPU] | value |", "|---|---|",
                  f"| plant: sum of its operations | {b['plant_ms']:.3f} |",
                  f"| agents: sum of their operations | {b['agents_ms']:.3f} |",
                  f"| both (pymavlink encode + parse of it) | {b['total_ms']:.3f} ({b['mavlink_ms']:.3f}) |"]
        sides = micro.get("sides_ms")
        if sides:  # the costs above are the mean of the operations timed on both sides of the lockstep row
            lines.append(f"| … timed just before / just after the lockstep row | {sides['before']:.3f} / {sides['after']:.3f} |")
        m = micro.get("measured")
        if m:
            lines += [f"| measured in the lockstep row (all processes) | {m['cpu_ms_per_step']:.3f} |",
                      f"| around the operations (event loops, wake-ups, records, lifecycle) | "
                      f"{m['cpu_ms_per_step'] - b['total_ms']:.3f} |"]
            plant = m.get("plant_cpu_ms_per_step")
            if plant is not None:
                agents = m["cpu_ms_per_step"] - plant
                lines += [f"| … of it in the plant: measured {plant:.3f} − operations {b['plant_ms']:.3f} | "
                          f"{plant - b['plant_ms']:.3f} |",
                          f"| … in the agent hosts: measured {agents:.3f} − operations {b['agents_ms']:.3f} | "
                          f"{agents - b['agents_ms']:.3f} |"]
            lines.append(f"| 20× real time allows (one {1e3 * micro['control_period_s']:.0f} ms period / 20, wall) | "
                         f"{1e3 * micro['control_period_s'] / 20:.3f} |")
    lines.append("")
    return lines
