"""Zenoh neighbour bus: each agent publishes its state and receives its graph neighbours'.

Key expressions
---------------
``loadshare/<swarm>/agent/<id>/state``
    State of agent ``<id>`` (0-based), published by that agent only. An agent declares
    one publisher on its own key and **one subscriber per graph neighbour key** (no
    wildcard), so Zenoh does not even forward non-neighbour states to it.
``loadshare/<swarm>/agent/<id>/alive``
    Liveliness token declared by agent ``<id>`` after its subscribers are declared;
    :meth:`NeighbourBus.ready` says when the neighbours' tokens are visible.

Wire format (schema version 1, fixed 64 bytes, little-endian, ``struct`` ``<4sBBHII3d3d``)
-------------------------------------------------------------------------------------
======  ====  ==========  =========================================================
offset  size  type        field
======  ====  ==========  =========================================================
0       4     bytes       magic ``b"LSNB"``
4       1     u8          schema version = 1
5       1     u8          flags: bit 0 = velocity valid; other bits 0
6       2     u16         agent id (must equal the id in the key)
8       4     u32         seq, strictly increasing per publisher
12      4     u32         time_boot_ms [ms of simulation time] (as MAVLink)
16      24    3 × f64     position [m, world NED]
40      24    3 × f64     velocity [m/s, world NED] (zeros when flag bit 0 is clear)
======  ====  ==========  =========================================================

Decoding checks magic, version, exact length, finite floats and reserved flag bits.
Received messages that fail a check are dropped and counted, never raised; see
:attr:`NeighbourBus.counters` for the counter names and the order of the checks.

Threading: the Zenoh subscriber callbacks run on Zenoh's own threads (``indirect=False``:
no extra Python callback thread per subscriber). They only append the raw payload to an
:class:`Inbox` and wake its consumer through one file descriptor (an ``eventfd``, written at
most once until drained). Decoding, checks and every bus state change happen in the thread
that drains the inbox: the event loop of ``loadshare agent`` (one inbox for all the agents
of a host process, :mod:`loadshare.agents.host`), or a caller that waits on
:meth:`Inbox.wait` itself (the tests' blocking helpers, ``tests/blocking.py``; a bus without a
given inbox has its own). No lock is taken on the hot path.
"""

from __future__ import annotations

import collections
import logging
import math
import os
import select
import struct
import time
from array import array
from collections.abc import Iterable
from threading import get_ident
from typing import NamedTuple

import numpy as np
import zenoh

__all__ = [
    "session_links",
    "stamp_time_rows",
    "MAGIC",
    "SCHEMA_VERSION",
    "MESSAGE_SIZE",
    "NeighbourState",
    "DecodeError",
    "encode_state",
    "decode_state",
    "state_key",
    "alive_key",
    "NeighbourBus",
    "Inbox",
    "COUNTER_NAMES",
    "pick_stamp",
]

MAGIC = b"LSNB"
SCHEMA_VERSION = 1
FLAG_VELOCITY = 0x01
_STRUCT = struct.Struct("<4sBBHII3d3d")
MESSAGE_SIZE = _STRUCT.size  # 64
_U32 = 0xFFFFFFFF
_HISTORY = 16  # recent messages kept per neighbour for pick's exact-stamp lookup

COUNTER_NAMES = (
    "published",
    "received",
    "dropped_malformed",
    "dropped_bad_schema_version",
    "dropped_unknown_id",
    "dropped_not_neighbour",
    "dropped_id_mismatch",
    "dropped_duplicate",
    "dropped_out_of_order",
    "stale_edges",
    "recovered_edges",
    "wait_timeouts",
    "wait_skipped_gone",
)


class NeighbourState(NamedTuple):
    """One received neighbour state (immutable; a NamedTuple is built in less than half the time of a
    frozen dataclass, and every received message builds one).

    Attributes
    ----------
    agent_id : int
        Sender id (0-based).
    seq : int
        Sender's message sequence number.
    time_boot_ms : int
        Stamp [ms of simulation time].
    position_ned_m : np.ndarray
        Position (3,) [m, world NED].
    receive_wall_time : float
        ``time.monotonic()`` at receipt [s] (system-wide clock: comparable between
        processes on one host).
    velocity_ned_mps : np.ndarray or None
        Velocity (3,) [m/s, world NED], if the sender sent one.
    """

    agent_id: int
    seq: int
    time_boot_ms: int
    position_ned_m: np.ndarray
    receive_wall_time: float
    velocity_ned_mps: np.ndarray | None = None


class DecodeError(ValueError):
    """A payload that is not a valid schema-1 message; ``reason`` is a counter name."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


def _check_swarm(swarm: str) -> str:
    if not swarm or any(c in swarm for c in "/*$?#") or swarm != swarm.strip():
        raise ValueError(f"invalid swarm name for a Zenoh key: {swarm!r}")
    return swarm


def state_key(swarm: str, agent_id: int) -> str:
    """Key expression of agent ``agent_id``'s state: ``loadshare/<swarm>/agent/<id>/state``."""
    return f"loadshare/{_check_swarm(swarm)}/agent/{int(agent_id)}/state"


def alive_key(swarm: str, agent_id: int) -> str:
    """Liveliness key of agent ``agent_id``: ``loadshare/<swarm>/agent/<id>/alive``."""
    return f"loadshare/{_check_swarm(swarm)}/agent/{int(agent_id)}/alive"


def encode_state(
    agent_id: int,
    seq: int,
    time_boot_ms: int,
    position_ned_m,
    velocity_ned_mps=None,
) -> bytes:
    """Encode one state message (schema 1, 64 bytes; layout in the module docstring).

    Parameters
    ----------
    agent_id : int
        Sender id, 0..65535.
    seq : int
        Sequence number, 0..2**32-1.
    time_boot_ms : int
        Stamp [ms of simulation time], 0..2**32-1.
    position_ned_m : array_like
        Position (3,) [m, world NED], finite.
    velocity_ned_mps : array_like, optional
        Velocity (3,) [m/s, world NED], finite.

    Raises
    ------
    ValueError
        Out-of-range integers, wrong shapes or non-finite values.
    """
    if not 0 <= agent_id <= 0xFFFF:
        raise ValueError(f"agent id {agent_id} out of range 0..65535")
    if not 0 <= seq <= _U32 or not 0 <= time_boot_ms <= _U32:
        raise ValueError(f"seq {seq} / time_boot_ms {time_boot_ms} out of u32 range")
    px, py, pz = np.asarray(position_ned_m, dtype=float).reshape(3).tolist()
    flags = 0
    vx = vy = vz = 0.0
    if velocity_ned_mps is not None:
        vx, vy, vz = np.asarray(velocity_ned_mps, dtype=float).reshape(3).tolist()
        flags |= FLAG_VELOCITY
    isfinite = math.isfinite
    if not (isfinite(px) and isfinite(py) and isfinite(pz) and isfinite(vx) and isfinite(vy) and isfinite(vz)):
        raise ValueError("position/velocity must be finite")
    return _STRUCT.pack(MAGIC, SCHEMA_VERSION, flags, agent_id, seq, time_boot_ms, px, py, pz, vx, vy, vz)


def decode_state(payload: bytes, receive_wall_time: float = 0.0) -> NeighbourState:
    """Decode and validate one message.

    Parameters
    ----------
    payload : bytes
        Raw message.
    receive_wall_time : float
        Stored in the result [s].

    Raises
    ------
    DecodeError
        ``reason`` 'dropped_malformed' (short/long, bad magic, reserved flags, non-finite
        floats) or 'dropped_bad_schema_version'.
    """
    n = len(payload)
    if n < 6 or payload[:4] != MAGIC:
        raise DecodeError("dropped_malformed", f"bad magic or too short ({n} bytes)")
    if payload[4] != SCHEMA_VERSION:
        raise DecodeError("dropped_bad_schema_version", f"schema version {payload[4]}, expected {SCHEMA_VERSION}")
    if n != MESSAGE_SIZE:
        raise DecodeError("dropped_malformed", f"length {n}, expected {MESSAGE_SIZE}")
    _, _, flags, aid, seq, stamp, px, py, pz, vx, vy, vz = _STRUCT.unpack(payload)
    if flags & ~FLAG_VELOCITY:
        raise DecodeError("dropped_malformed", f"reserved flag bits set (0x{flags:02x})")
    if not (math.isfinite(px) and math.isfinite(py) and math.isfinite(pz)
            and math.isfinite(vx) and math.isfinite(vy) and math.isfinite(vz)):
        raise DecodeError("dropped_malformed", "non-finite position/velocity")
    vel = np.array((vx, vy, vz)) if flags & FLAG_VELOCITY else None
    return NeighbourState(aid, seq, stamp, np.array((px, py, pz)), receive_wall_time, vel)


def pick_stamp(history, time_boot_ms: int) -> "NeighbourState":
    """The message of ``history`` (oldest first, non-empty) with exactly that stamp, else the latest."""
    for st in reversed(history):
        if st.time_boot_ms == time_boot_ms:
            return st
    return history[-1]


class Inbox:
    """Hands work from Zenoh's threads to one consumer thread, waking it through one descriptor.

    :meth:`post` (any thread) appends ``(handler, a, b, c)`` and writes the descriptor only if
    it is not signalled already; :meth:`dispatch` (the consumer) clears it and runs every queued
    ``handler(a, b, c)`` in arrival order. Use :meth:`fileno` in a selector (Linux: an
    ``eventfd``; elsewhere a pipe). A post from the consumer thread itself (Zenoh delivers a
    publish to the subscribers of the same session at once, in the publisher's thread) only
    queues: the consumer checks :attr:`queued` after its own work, no descriptor round trip.
    The consumer is the thread that constructs the inbox.

    Attributes
    ----------
    touched : list
        Buses whose state changed in a dispatch and were not yet taken by the consumer (each at
        most once until it clears its ``changed`` flag).
    wakeups : int
        Descriptor writes so far (≤ the number of posts).
    """

    def __init__(self):
        self._consumer = get_ident()
        self._event = hasattr(os, "eventfd")
        if self._event:
            self._rfd = self._wfd = os.eventfd(0, os.EFD_NONBLOCK | os.EFD_CLOEXEC)
        else:  # pragma: no cover - non-Linux fallback
            self._rfd, self._wfd = os.pipe()
            os.set_blocking(self._rfd, False)
            os.set_blocking(self._wfd, False)
        self._q: collections.deque = collections.deque()
        self._signalled = False
        self._closed = False
        self.touched: list = []
        self.wakeups = 0

    def fileno(self) -> int:
        """The descriptor that becomes readable when work is queued."""
        return self._rfd

    @property
    def signalled(self) -> bool:
        """True when a post wrote (or is writing) the descriptor and no dispatch read it yet."""
        return self._signalled

    @property
    def queued(self) -> bool:
        """True when work waits for :meth:`dispatch`."""
        return bool(self._q)

    def post(self, handler, a, b, c) -> None:
        """Queue ``handler(a, b, c)`` for the consumer (called from Zenoh's threads or the consumer's)."""
        self._q.append((handler, a, b, c))
        if not self._signalled and not self._closed and get_ident() != self._consumer:
            self._signalled = True
            self.wakeups += 1
            try:
                if self._event:
                    os.eventfd_write(self._wfd, 1)
                else:  # pragma: no cover
                    os.write(self._wfd, b"\0")
            except OSError:
                pass  # closed under a late callback: nothing waits any more

    def dispatch(self, clear: bool = True) -> int:
        """Clear the descriptor, then run the queued work (consumer thread); returns how many ran.

        ``clear=False`` (the consumer after its own work, the descriptor not readable as far as it
        knows) leaves the descriptor and its flag alone: a foreign post's write is then read by the
        dispatch its wake-up causes.
        """
        if clear:
            try:
                os.read(self._rfd, 8 if self._event else 4096)
            except (BlockingIOError, OSError):
                pass
            # cleared after the read: a post between the read and here writes again (spurious
            # wake-up at worst); cleared before the read, a post in between would be lost
            self._signalled = False
        q = self._q
        n = 0
        while q:
            handler, a, b, c = q.popleft()
            handler(a, b, c)
            n += 1
        return n

    def wait(self, timeout_s: float) -> bool:
        """Block up to ``timeout_s`` until work is queued; True if it is."""
        if self._q:
            return True
        try:
            ready, _, _ = select.select([self._rfd], [], [], max(0.0, timeout_s))
        except (OSError, ValueError):
            return False
        return bool(ready)

    def close(self) -> None:
        """Close the descriptor (idempotent); later posts are queued but wake nobody."""
        if self._closed:
            return
        self._closed = True
        os.close(self._rfd)
        if self._wfd != self._rfd:
            os.close(self._wfd)


def stamp_time_rows(record: array) -> list[list]:
    """``[[time_boot_ms, wall time], …]`` of a flat benchmark record of pairs (:attr:`NeighbourBus.receipts`,
    the agents' publish times), as ``agent{i}_stats.json`` stores them."""
    return [[int(record[k]), record[k + 1]] for k in range(0, len(record) - 1, 2)]


def session_links(session: zenoh.Session) -> tuple[int, int] | None:
    """(routers, peers) a Zenoh session is connected to now; None when Zenoh cannot tell (closed)."""
    try:
        info = session.info
        return len(info.routers_zid()), len(info.peers_zid())
    except zenoh.ZError:
        return None


class NeighbourBus:
    """Publish this agent's state and receive its graph neighbours' over Zenoh.

    Parameters
    ----------
    swarm : str
        Key prefix component (``sc.swarm``).
    agent_id : int
        This agent's id (0-based).
    neighbours : iterable of int
        Graph neighbour ids; one subscriber is declared per neighbour key.
    known_ids : iterable of int
        All ids of the swarm (``range(sc.n)``); others are counted as unknown.
    config : zenoh.Config, optional
        Configuration of a session of this bus's own (``loadshare.bridge.zenoh_config``).
    session : zenoh.Session, optional
        An open session to declare this bus's publisher, subscribers and token on instead
        (shared by the agents of one host process; not closed by the bus). Give exactly one
        of ``config`` and ``session``.
    inbox : Inbox, optional
        Where the subscriber callbacks queue received messages (one per host process);
        default: one of this bus's own.
    staleness_s : float
        A neighbour whose latest stamp is older than this [s of sim time] is not fresh.
    clock : {'sim', 'wall'}
        'sim': age = ``now_ms - msg.time_boot_ms``; 'wall': age = time since receipt
        (``time.monotonic()``), ``now_ms`` ignored.
    logger : logging.Logger, optional
        Default: this module's logger.
    record_receipts : bool
        Keep ``time_boot_ms, receive_wall_time`` of every accepted message per neighbour in
        :attr:`receipts` (benchmarks): a flat ``array('d')`` of pairs per neighbour, no object per
        message for Python's collector to walk (:func:`stamp_time_rows` gives the rows).

    Notes
    -----
    Use as a context manager (or call :meth:`open` / :meth:`close`). Counters
    (:attr:`counters`), checked in this order for each received message:
    ``dropped_malformed`` / ``dropped_bad_schema_version`` (decode), ``dropped_unknown_id``
    (payload id not in ``known_ids``), ``dropped_not_neighbour`` (known id that is not a
    neighbour), ``dropped_id_mismatch`` (payload id ≠ id in the key), ``dropped_duplicate``
    (seq equal to the last accepted), ``dropped_out_of_order`` (seq lower), else
    ``received``. ``stale_edges`` / ``recovered_edges`` count edge transitions seen by
    :meth:`fresh`, ``wait_timeouts`` the waits for a stamp that timed out, ``wait_skipped_gone`` the
    neighbours a real-time wait did not wait for because their liveliness token had gone (:meth:`pending`).
    A publisher that restarts must continue its seq (use the control step index).

    Event-driven use (no blocking): after :meth:`open`, the owner of the inbox calls
    :meth:`Inbox.dispatch` when its descriptor is readable; a bus whose state changed sets
    :attr:`changed` and appears in ``inbox.touched``. :meth:`pending` / :meth:`still_pending`
    / :meth:`pick` are the parts of a wait for a stamp (a blocking one for tests: ``tests/blocking.py``).
    """

    def __init__(
        self,
        swarm: str,
        agent_id: int,
        neighbours: Iterable[int],
        known_ids: Iterable[int],
        *,
        config: zenoh.Config | None = None,
        session: zenoh.Session | None = None,
        inbox: Inbox | None = None,
        staleness_s: float,
        clock: str = "sim",
        logger: logging.Logger | None = None,
        record_receipts: bool = False,
    ):
        if clock not in ("sim", "wall"):
            raise ValueError(f"clock must be 'sim' or 'wall', got {clock!r}")
        if not staleness_s > 0:
            raise ValueError(f"staleness_s must be > 0, got {staleness_s}")
        if (config is None) == (session is None):
            raise ValueError("give exactly one of config (own session) and session (shared)")
        self.swarm = _check_swarm(swarm)
        self.agent_id = int(agent_id)
        self.neighbours = tuple(sorted({int(j) for j in neighbours}))
        self.known_ids = frozenset(int(j) for j in known_ids)
        if self.agent_id in self.neighbours:
            raise ValueError(f"agent {agent_id} cannot be its own neighbour")
        if not self.known_ids.issuperset(self.neighbours):
            raise ValueError(f"neighbours {sorted(set(self.neighbours) - self.known_ids)} are not known ids")
        self.staleness_s = float(staleness_s)
        self._staleness_ms = self.staleness_s * 1000.0
        self.clock = clock
        self.log = logger or logging.getLogger(__name__)
        self._config = config
        self._shared_session = session
        self._own_inbox = inbox is None
        self.inbox = Inbox() if inbox is None else inbox
        self._queue = self.inbox._q  # the inbox's queue (its deque, never replaced): asked before a sync
        self._neighbour_set = frozenset(self.neighbours)
        self._counters = dict.fromkeys(COUNTER_NAMES, 0)
        self._last_seq: dict[int, int] = {}
        self._history: dict[int, collections.deque] = {j: collections.deque(maxlen=_HISTORY) for j in self.neighbours}
        self._edge_fresh: dict[int, bool | None] = dict.fromkeys(self.neighbours)
        self._alive: set[int] = set()
        self._gone: set[int] = set()  # neighbours whose token was visible and went away (not back yet)
        self.alive_changes: list[tuple[int, bool, float]] = []
        """Liveliness transitions (neighbour, visible, ``time.monotonic()``) not yet taken by the consumer
        (:meth:`take_alive_changes`); only changes are queued, so it stays as short as the changes."""
        self._sent_to: dict[int, int] = dict.fromkeys(self.neighbours, 0)
        self._received_from: dict[int, int] = dict.fromkeys(self.neighbours, 0)
        self._session: zenoh.Session | None = None
        self._publisher = None
        self._entities: list = []
        self.changed = False
        """Set when a message or a liveliness change was accepted; the consumer clears it."""
        self.receipts: dict[int, array] | None = {j: array("d") for j in self.neighbours} if record_receipts else None

    # ------------------------------------------------------------------ lifecycle

    def open(self) -> NeighbourBus:
        """Open the session (or use the shared one), declare the publisher, subscribers and token."""
        if self._session is not None:
            return self
        self._session = zenoh.open(self._config) if self._config is not None else self._shared_session
        try:
            self._publisher = self._session.declare_publisher(
                state_key(self.swarm, self.agent_id),
                congestion_control=zenoh.CongestionControl.BLOCK,
                express=True,
                reliability=zenoh.Reliability.RELIABLE,
            )
            for j in self.neighbours:
                self._entities.append(self._session.declare_subscriber(
                    state_key(self.swarm, j), zenoh.handlers.Callback(self._make_callback(j), indirect=False)))
                self._entities.append(self._session.liveliness().declare_subscriber(
                    alive_key(self.swarm, j),
                    zenoh.handlers.Callback(self._make_alive_callback(j), indirect=False), history=True))
            self._entities.append(self._session.liveliness().declare_token(alive_key(self.swarm, self.agent_id)))
        except Exception:
            self.close()
            raise
        return self

    def close(self) -> None:
        """Undeclare everything and close the own session and inbox (idempotent)."""
        session, self._session = self._session, None
        if session is None:
            return
        for ent in reversed(self._entities):
            try:
                ent.undeclare()
            except zenoh.ZError as exc:
                self.log.debug("undeclare failed: %s", exc)
        self._entities.clear()
        if self._publisher is not None:
            try:
                self._publisher.undeclare()
            except zenoh.ZError as exc:
                self.log.debug("undeclare publisher failed: %s", exc)
            self._publisher = None
        if self._config is not None:
            session.close()
        if self._own_inbox:
            self.inbox.close()

    def __enter__(self) -> NeighbourBus:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def session(self) -> zenoh.Session | None:
        """The underlying Zenoh session (None when closed)."""
        return self._session

    # ------------------------------------------------------------------ receiving

    def _make_callback(self, key_id: int):
        post = self.inbox.post
        handler = self._on_state
        monotonic = time.monotonic

        def on_sample(sample: zenoh.Sample) -> None:  # Zenoh's thread: queue the bytes, nothing else
            post(handler, key_id, sample.payload.to_bytes(), monotonic())

        return on_sample

    def _make_alive_callback(self, j: int):
        post = self.inbox.post
        handler = self._on_alive

        def on_alive(sample: zenoh.Sample) -> None:  # Zenoh's thread
            post(handler, j, sample.kind == zenoh.SampleKind.PUT, None)

        return on_alive

    def _touch(self) -> None:
        if not self.changed:
            self.changed = True
            self.inbox.touched.append(self)

    def _on_state(self, key_id: int, payload: bytes, t: float) -> None:
        """Decode, check and store one received message (consumer thread)."""
        counters = self._counters
        try:
            st = decode_state(payload, t)
        except DecodeError as exc:
            counters[exc.reason] += 1
            return
        aid = st.agent_id
        if aid not in self.known_ids:
            reason = "dropped_unknown_id"
        elif aid not in self._neighbour_set:
            reason = "dropped_not_neighbour"
        elif aid != key_id:
            reason = "dropped_id_mismatch"
        else:
            prev = self._last_seq.get(aid)
            if prev is not None and st.seq <= prev:
                reason = "dropped_duplicate" if st.seq == prev else "dropped_out_of_order"
            else:
                reason = None
        if reason is not None:
            counters[reason] += 1
            return
        self._last_seq[aid] = st.seq
        self._history[aid].append(st)
        counters["received"] += 1
        self._received_from[aid] += 1
        if self.receipts is not None:
            self.receipts[aid].extend((st.time_boot_ms, t))
        self._touch()

    def _on_alive(self, j: int, put: bool, _unused) -> None:
        if put == (j in self._alive):
            return
        if put:
            self._alive.add(j)
            self._gone.discard(j)
        else:
            self._alive.discard(j)
            self._gone.add(j)
        self.alive_changes.append((j, put, time.monotonic()))
        del self.alive_changes[:-len(self.neighbours) * 4]  # a consumer that never takes them keeps the latest only
        self._touch()

    def take_alive_changes(self) -> list[tuple[int, bool, float]]:
        """Liveliness transitions since the last call: (neighbour, visible now, ``time.monotonic()`` of the change)."""
        self._sync()
        out, self.alive_changes = self.alive_changes, []
        return out

    def _sync(self) -> None:
        """Apply what the callbacks queued so far (any bus of the inbox)."""
        inbox = self.inbox
        if inbox._q:  # (Inbox.queued without the property call: asked by every query of a sample)
            inbox.dispatch(clear=inbox.signalled)  # own posts only: no descriptor to read

    # ------------------------------------------------------------------ API

    def publish(self, seq: int, time_boot_ms: int, position_ned_m: np.ndarray, extra: dict | None = None) -> None:
        """Publish this agent's state.

        Parameters
        ----------
        seq : int
            Strictly increasing per agent (the control step index is a good choice).
        time_boot_ms : int
            Stamp [ms of simulation time].
        position_ned_m : np.ndarray
            Position (3,) [m, world NED].
        extra : dict, optional
            ``{"velocity_ned_mps": (3,) [m/s, world NED]}``; other keys are an error.

        Raises
        ------
        ValueError
            Bad values or unknown extra keys. RuntimeError when the bus is not open.
        """
        vel = None
        if extra:
            unknown = set(extra) - {"velocity_ned_mps"}
            if unknown:
                raise ValueError(f"unknown extra fields {sorted(unknown)}; schema 1 carries velocity_ned_mps only")
            vel = extra.get("velocity_ned_mps")
        payload = encode_state(self.agent_id, seq, time_boot_ms, position_ned_m, vel)
        if self._publisher is None:
            raise RuntimeError("NeighbourBus is not open")
        self._publisher.put(payload)
        self._counters["published"] += 1
        sent = self._sent_to
        for j in self._alive:  # a neighbour whose token is visible has its subscriber declared
            sent[j] += 1

    def ready(self) -> bool:
        """True when every neighbour's liveliness token is visible (its subscribers exist)."""
        self._sync()
        return self._alive.issuperset(self.neighbours)

    def missing(self) -> list[int]:
        """Neighbours whose liveliness token is not visible."""
        self._sync()
        return [j for j in self.neighbours if j not in self._alive]

    def pending(self, time_boot_ms: int, *, skip_stale: bool = True) -> dict[int, int]:
        """Start of a wait for stamp ``time_boot_ms``: the neighbours still to be heard from.

        A neighbour counts as arrived once a message with a stamp ≥ ``time_boot_ms`` was
        accepted (delivery is in order). With ``skip_stale``, neighbours already stale
        (heard from before but older than the staleness bound: by stamp on the sim clock, by
        receipt on the wall clock) are not waited for. On the wall clock (real time) a neighbour
        whose liveliness token was visible and has gone (its agent ended, disarmed and left, or
        crashed; or the Zenoh path to it broke) is not waited for either, whatever ``skip_stale``:
        nothing from it is coming, and waiting the whole bound every sample would make this
        agent late at every step (counted: ``wait_skipped_gone``, one per neighbour and sample).
        The sim clock (lockstep) keeps waiting: there a restarted neighbour answers the same
        stamp, and what a run does must not depend on when a token's loss arrives.
        Returns id → least stamp that answers (for :meth:`still_pending`).
        """
        if self._queue:  # the sample's queries: nothing queued in the usual case
            self._sync()
        out: dict[int, int] = {}
        sim = self.clock == "sim"
        gone = self._gone if not sim else ()
        now_wall = None
        for j, hist in self._history.items():
            if j in gone:
                self._counters["wait_skipped_gone"] += 1
                continue
            if hist:
                last = hist[-1]
                if last.time_boot_ms >= time_boot_ms:
                    continue
                if skip_stale:
                    if now_wall is None:
                        now_wall = 0.0 if sim else time.monotonic()
                    if self._age_ms(last, time_boot_ms, now_wall) > self._staleness_ms:
                        continue
            out[j] = time_boot_ms
        return out

    def still_pending(self, pending: dict[int, int], time_boot_ms: int) -> dict[int, int]:
        """The part of a :meth:`pending` result that has not arrived yet (on the wall clock: nor gone meanwhile,
        see :meth:`pending`)."""
        if self._queue:  # the sample's queries: nothing queued in the usual case
            self._sync()
        hist = self._history
        left = {j: s for j, s in pending.items() if not (hist[j] and hist[j][-1].time_boot_ms >= s)}
        if left and self._gone and self.clock != "sim":
            for j in self._gone.intersection(left):
                del left[j]
                self._counters["wait_skipped_gone"] += 1
        return left

    def count_wait_timeout(self) -> None:
        """Count one wait for a stamp that ended at its deadline (counter ``wait_timeouts``)."""
        self._counters["wait_timeouts"] += 1

    def answered(self, time_boot_ms: int) -> list[int]:
        """The neighbours whose message that answers ``time_boot_ms`` (:meth:`pick`'s) is stamped ≥ it: on
        this bus, those whose latest message is (pick's exact stamp, if present, is no later than the latest)."""
        if self._queue:  # the sample's queries: nothing queued in the usual case
            self._sync()
        return [j for j, h in self._history.items() if h and h[-1].time_boot_ms >= time_boot_ms]

    def pick(self, time_boot_ms: int) -> dict[int, NeighbourState]:
        """id → state for every neighbour heard from: the message with exactly the stamp that
        answers ``time_boot_ms`` if it is among the recent ones, else the latest."""
        self._sync()
        return {j: pick_stamp(h, time_boot_ms) for j, h in self._history.items() if h}

    def latest(self) -> dict[int, NeighbourState]:
        """Latest accepted state of every neighbour heard from."""
        self._sync()
        return {j: h[-1] for j, h in self._history.items() if h}

    def _age_ms(self, st: NeighbourState, now_ms: int, now_wall: float) -> float:
        """Age [ms] of message ``st``, the staleness rule's measure: by stamp on the sim clock (against ``now_ms``),
        by receipt on the wall clock (against ``now_wall`` [s, ``time.monotonic()``])."""
        if self.clock == "sim":
            return now_ms - st.time_boot_ms
        return (now_wall - st.receive_wall_time) * 1000.0

    def fresh(self, now_ms: int) -> dict[int, NeighbourState]:
        """Neighbours whose latest message is not older than the staleness bound.

        Sim clock: fresh iff ``now_ms - msg.time_boot_ms <= staleness_s * 1000``. Logs one
        warning when an edge goes stale (also when a neighbour was never heard from once
        ``now_ms`` exceeds the bound) and one info line when it recovers.
        """
        if self._queue:  # the sample's queries: nothing queued in the usual case
            self._sync()
        now_wall = time.monotonic() if self.clock == "wall" else 0.0  # (ages by receipt only with the wall clock)
        out: dict[int, NeighbourState] = {}
        for j, hist in self._history.items():
            st = hist[-1] if hist else None
            if st is None:
                ok, age = False, None
            else:
                age = self._age_ms(st, now_ms, now_wall)
                ok = age <= self._staleness_ms
            if ok:
                out[j] = st
            prev = self._edge_fresh[j]
            if ok:
                if prev is False:
                    self._counters["recovered_edges"] += 1
                    self.log.info("agent %d: neighbour %d fresh again (age %.0f ms, stamp %d ms)",
                                  self.agent_id, j, age, st.time_boot_ms)
                self._edge_fresh[j] = True
            elif st is not None or now_ms > self._staleness_ms:  # grace until the bound at start
                if prev is not False:
                    self._counters["stale_edges"] += 1
                    if st is None:
                        self.log.warning("agent %d: neighbour %d never heard from by t = %d ms; dropping its edge",
                                         self.agent_id, j, now_ms)
                    else:
                        self.log.warning("agent %d: neighbour %d stale (age %.0f ms > %.0f ms); dropping its edge",
                                         self.agent_id, j, age, self._staleness_ms)
                self._edge_fresh[j] = False
        return out

    @property
    def edges(self) -> dict[str, dict[str, int]]:
        """Per-neighbour message counts (fixed size): ``sent_while_alive`` — this bus's publishes
        while neighbour j's liveliness token was visible (j's subscriber on this key exists, so j
        should receive them); ``received_from`` — j's messages this bus accepted. The sender's
        ``sent_while_alive[i]`` against the receiver's ``received_from[j]`` is what the edge j → i
        lost (``loadshare run``'s ``soak`` summary)."""
        return {"sent_while_alive": {str(j): n for j, n in self._sent_to.items()},
                "received_from": {str(j): n for j, n in self._received_from.items()}}

    @property
    def counters(self) -> dict[str, int]:
        """Snapshot of the counters (names in the class notes)."""
        return dict(self._counters)
