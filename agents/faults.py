"""Agent-side fault and security options (docs/faults.md): signing key, withheld setpoints, bus faults."""

from __future__ import annotations

import math

from loadshare.bridge.errors import UserError
from loadshare.bridge.faults import EdgeFaults, FaultyNeighbourBus
from loadshare.bridge.signing import SigningKeyError, key_for

__all__ = ["agent_fault_options", "bus_class"]


def agent_fault_options(sc, agent_id: int, stop_setpoints_at: float | None) -> tuple[bytes | None, float | None]:
    """(signing key or None, sim time [s] from which no setpoints are sent or None).

    ``--stop-setpoints-at`` wins over ``[faults] stop_setpoints_agent / stop_setpoints_at_s``.
    Raises :class:`UserError` (one line) for a bad key file or value.
    """
    try:
        key = key_for(sc, agent_id)
    except SigningKeyError as exc:
        raise UserError(str(exc)) from None
    stop = stop_setpoints_at
    if stop is not None:
        if not (math.isfinite(stop) and stop >= 0):
            raise UserError(f"--stop-setpoints-at {stop} must be >= 0")
    elif sc.faults.stop_setpoints_agent == agent_id:
        stop = sc.faults.stop_setpoints_at_s
    return key, stop


def bus_class(sc, agent_id: int, default_cls):
    """(class, extra kwargs) of the neighbour bus: the faulty bus when ``[faults] zenoh_*`` apply."""
    if EdgeFaults(sc.faults, agent_id).active:
        return FaultyNeighbourBus, {"faults": sc.faults}
    return default_cls, {}
