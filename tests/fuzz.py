"""Hostile MAVLink frames and Zenoh payloads for robustness tests (docs/faults.md). No sockets.

Frames are made by pymavlink: every message type of the dialect is packed with random field
values (NaN, ±inf, huge and random numbers, random strings), then a share of them is mutated
byte-wise (bit flips → bad CRC, truncation, extension → wrong length, unknown message ids,
MAVLink 1 prefix, a SIGNED flag without a signature) or replaced by random bytes.

What the generator does *not* send are well-formed, correctly stamped commands and setpoints
addressed to the right vehicle: without signing those are legitimate traffic (any MAVLink peer
may command a vehicle), which is what MAVLink 2 signing is for. So every message with a
``target_system`` gets a target outside 0..n, and setpoints carry a random non-zero stamp
(in lockstep one with another stamp than the step's is dropped; stamp 0 would answer the gate).
"""

from __future__ import annotations

import random
import struct

from loadshare.bridge.mav import mavutil
from loadshare.bridge.neighbours import encode_state

__all__ = ["FrameFuzzer", "garbage_states"]

_mavlink = mavutil.mavlink
_INT_RANGES = {
    "int8_t": (-128, 127), "uint8_t": (0, 255), "int16_t": (-32768, 32767), "uint16_t": (0, 65535),
    "int32_t": (-2**31, 2**31 - 1), "uint32_t": (0, 2**32 - 1), "int64_t": (-2**63, 2**63 - 1),
    "uint64_t": (0, 2**64 - 1), "uint8_t_mavlink_version": (0, 255),
}
_FLOATS = (float("nan"), float("inf"), float("-inf"), 3.4e38, -3.4e38, 1e30, 0.0, -0.0, 1e-45)


class FrameFuzzer:
    """Random and mutated MAVLink 2 frames.

    Parameters
    ----------
    seed : int
    n_vehicles : int
        Targets 0..n_vehicles (0 = broadcast) are avoided for targeted messages.
    pool : int
        Number of packed base frames to mutate from.
    """

    def __init__(self, seed: int, n_vehicles: int, pool: int = 3000):
        self.rng = random.Random(seed)
        self.n = n_vehicles
        self.base: list[bytes] = []
        ids = sorted(_mavlink.mavlink_map)
        while len(self.base) < pool:
            b = self._pack(self.rng.choice(ids))
            if b is not None:
                self.base.append(b)

    def _value(self, ftype: str, length: int):
        r = self.rng
        if ftype == "char":
            return bytes(r.randrange(256) for _ in range(r.randrange(length + 1)))
        if length:
            return [self._value(ftype, 0) for _ in range(length)]
        if ftype in ("float", "double"):
            return r.choice(_FLOATS) if r.random() < 0.5 else r.uniform(-1e6, 1e6)
        lo, hi = _INT_RANGES[ftype]
        return r.choice((lo, hi, 0, r.randint(lo, hi)))

    def _pack(self, msg_id: int) -> bytes | None:
        cls = _mavlink.mavlink_map[msg_id]
        values = {}
        for name, ftype, alen in zip(cls.fieldnames, cls.fieldtypes, cls.array_lengths, strict=False):
            values[name] = self._value(ftype, alen)
        if "target_system" in values:
            values["target_system"] = self.rng.randint(self.n + 1, 255)  # never ours, never broadcast
        if "time_boot_ms" in values and msg_id == _mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
            values["time_boot_ms"] = self.rng.randint(1, 2**32 - 1)
        try:
            msg = cls(**values)
            mav = _mavlink.MAVLink(None, srcSystem=self.rng.randint(0, 255), srcComponent=self.rng.randint(0, 255))
            return bytes(msg.pack(mav))
        except Exception:  # noqa: BLE001 - some random values do not pack (struct ranges); skip them
            return None

    def frame(self) -> bytes:
        """One hostile datagram."""
        r = self.rng
        b = bytearray(r.choice(self.base))
        kind = r.random()
        if kind < 0.15:
            return bytes(b)  # valid frame, hostile values / wrong target
        if kind < 0.40:
            for _ in range(r.randint(1, 4)):  # bit flips: bad CRC (or bad header)
                i = r.randrange(len(b))
                b[i] ^= 1 << r.randrange(8)
        elif kind < 0.55:
            b = b[: r.randrange(1, len(b))]  # truncated
        elif kind < 0.65:
            b += bytes(r.randrange(256) for _ in range(r.randint(1, 40)))  # too long / trailing junk
        elif kind < 0.72 and len(b) > 10 and b[0] == 0xFD:
            b[7:10] = r.randint(60000, 2**24 - 1).to_bytes(3, "little")  # unknown message id
        elif kind < 0.78 and len(b) > 3:
            b[1] = r.randrange(256)  # wrong payload length field
        elif kind < 0.84 and len(b) > 3:
            b[2] |= 0x01  # SIGNED flag, no signature
        elif kind < 0.90:
            b[0] = 0xFE  # MAVLink 1 prefix on a v2 body
        else:
            b = bytearray(r.randrange(256) for _ in range(r.randint(1, 300)))  # random bytes
        return bytes(b)


def garbage_states(rng: random.Random, agent_id: int) -> bytes:
    """A payload that the neighbour bus must drop (bad magic, version, length, flags or non-finite)."""
    good = bytearray(encode_state(agent_id, rng.randint(0, 2**32 - 1), rng.randint(0, 2**32 - 1), (1.0, 2.0, 3.0)))
    k = rng.randrange(6)
    if k == 0:
        good[0] ^= 0xFF  # magic
    elif k == 1:
        good[4] = 99  # schema version
    elif k == 2:
        good = good[: rng.randrange(0, len(good))]  # short
    elif k == 3:
        good[5] |= 0x80  # reserved flag
    elif k == 4:
        good[16:24] = struct.pack("<d", float("nan"))  # non-finite position
    else:
        good += bytes(rng.randint(1, 30))  # long
    return bytes(good)
