"""UDP/TCP port layout of a swarm, shared by the plant, the agents and ``loadshare run``.

PX4 multi-vehicle SITL layout, extended so that any n up to 250 has no collision:

* vehicle i sends its offboard link to ``host:offboard_port(i)`` — 14540+i — from
  its own local port ``local_port(i)`` — 14580+i; an agent listens with
  ``udpin:<host>:<offboard_port(i)>`` (127.0.0.1 by default; MAVSDK ``udpin://127.0.0.1:14540``);
* every vehicle streams to the GCS port (14550) as well.

PX4 sends every instance ≥ 10 to 14549; we keep one port per vehicle instead.
Ports that would collide are skipped: the offboard sequence skips the GCS port
(so vehicle 10 uses 14551, not 14550), and the local sequence skips every
offboard port and the GCS port (for n ≥ 40 the local ports move past the
offboard range). For n ≤ 10 the layout is exactly PX4's.
"""

from __future__ import annotations

from functools import lru_cache

from loadshare.bridge.scenario import NetworkConfig, Scenario

__all__ = ["PortLayout", "layout"]


class PortLayout:
    """Ports of all n vehicles and agents of one network configuration."""

    def __init__(self, net: NetworkConfig, n: int):
        self.host = net.host
        self.n = n
        self.gcs_port = net.gcs_port
        taken = {net.gcs_port} if net.gcs_port else set()
        self.offboard = self._sequence(net.offboard_base_port, net.port_stride, n, taken)
        taken |= set(self.offboard)
        self.local = self._sequence(net.local_base_port, net.port_stride, n, taken)
        self.zenoh = [net.zenoh_base_port + i for i in range(n)]
        top = max(self.offboard + self.local + self.zenoh)
        if top > 65535:
            raise ValueError(f"port layout for n = {n} exceeds 65535 (highest {top})")

    @staticmethod
    def _sequence(base: int, stride: int, n: int, taken: set[int]) -> list[int]:
        out, p = [], base
        while len(out) < n:
            if p not in taken:
                out.append(p)
            p += stride
        return out

    def offboard_port(self, i: int) -> int:
        """Port an agent for vehicle i listens on (the vehicle sends there)."""
        return self.offboard[i]

    def local_port(self, i: int) -> int:
        """Port vehicle i sends from and receives on."""
        return self.local[i]

    def zenoh_port(self, i: int) -> int:
        """TCP port agent i's Zenoh peer listens on."""
        return self.zenoh[i]

    def agent_url(self, i: int) -> str:
        """Default pymavlink connection string of agent i (PX4-style offboard link)."""
        return f"udpin:{self.host}:{self.offboard[i]}"

    def zenoh_endpoint(self, i: int) -> str:
        """Zenoh endpoint of agent i's peer."""
        return f"tcp/{self.host}:{self.zenoh[i]}"


@lru_cache(maxsize=32)
def _cached(net: NetworkConfig, n: int) -> PortLayout:
    return PortLayout(net, n)


def layout(sc: Scenario) -> PortLayout:
    """Port layout of a scenario."""
    return _cached(sc.network, sc.n)
