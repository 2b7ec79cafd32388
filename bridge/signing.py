"""MAVLink 2 signing with one secret key per swarm (or per vehicle), via pymavlink's own signing.

Key files hold the 32-byte secret as 32 raw bytes, 64 hexadecimal digits, or base64 text
(whitespace around text is ignored). ``[security] mavlink_key_file`` names it; ``{i}`` in the
name is replaced by the vehicle id (one key per vehicle), a relative path is relative to the
scenario file's folder. See docs/faults.md.

pymavlink does the signing and checking (``MAVLink.signing``: SHA-256 signature, 48-bit
timestamp in 10 µs since 2015-01-01, per-stream (link id, system, component) timestamps that must
increase, a new stream is accepted only if at most 60 s behind our own timestamp). This module
only loads keys, shares one :class:`pymavlink.dialects.v20.common.MAVLinkSigning` state between
the encoder and all parsers of one vehicle link (so a replay from another address meets the
same stream timestamps), and counts rejections.

One guard on top of pymavlink: its ``check_signature`` stores a stream's new timestamp *before*
it compares the signature, so one forged frame with a far-future timestamp would lock out the
real sender. :func:`attach` wraps it to restore the stream timestamp when the signature is wrong.
"""

from __future__ import annotations

import base64
import binascii
import time
from pathlib import Path

from loadshare.bridge.mav import mavutil

__all__ = ["SigningKeyError", "load_key", "key_path", "key_for", "new_state", "attach", "Rejections", "EPOCH_OFFSET_S", "sign_connection"]

_mavlink = mavutil.mavlink
EPOCH_OFFSET_S = 1420070400  # MAVLink signing epoch 2015-01-01 [s UNIX]
_MISSING = object()


class SigningKeyError(ValueError):
    """A key file is missing or malformed (one-line message)."""


def load_key(path: str | Path) -> bytes:
    """Read a 32-byte signing key: 32 raw bytes, 64 hex digits or base64 text."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise SigningKeyError(f"cannot read MAVLink key file {p}: {exc.strerror}") from None
    if len(data) == 32:
        return data
    text = data.strip()
    if len(text) == 64:
        try:
            return binascii.unhexlify(text)
        except binascii.Error:
            pass
    try:
        raw = base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError):
        raw = b""
    if len(raw) == 32:
        return raw
    raise SigningKeyError(f"MAVLink key file {p}: expected 32 raw bytes, 64 hex digits or base64 of 32 bytes "
                    f"(got {len(data)} bytes)")


def key_path(sc, i: int) -> Path | None:
    """Key file of vehicle ``i`` from ``sc.security`` (None = no signing)."""
    name = sc.security.mavlink_key_file
    if not name:
        return None
    p = Path(name.replace("{i}", str(i)))
    if not p.is_absolute() and sc.source:
        p = Path(sc.source).resolve().parent / p
    return p


def key_for(sc, i: int) -> bytes | None:
    """Signing key of vehicle ``i`` (None = signing off). Raises :class:`SigningKeyError`."""
    p = key_path(sc, i)
    return None if p is None else load_key(p)


def _now_stamp() -> int:
    """Signing timestamp of now [10 µs since 2015-01-01]."""
    return int((max(time.time(), EPOCH_OFFSET_S) - EPOCH_OFFSET_S) * 100_000)


def new_state(key: bytes, link_id: int = 0, allow_unsigned=None):
    """A pymavlink MAVLinkSigning state: sign outgoing, reject unsigned unless ``allow_unsigned(mav, msg_id)``."""
    st = _mavlink.MAVLinkSigning()
    st.secret_key = bytes(key)
    st.sign_outgoing = True
    st.link_id = int(link_id) & 0xFF
    st.timestamp = _now_stamp()
    st.allow_unsigned_callback = allow_unsigned if allow_unsigned is not None else (lambda _mav, _msg_id: False)
    return st


def attach(mav, state) -> None:
    """Use ``state`` for this pymavlink ``MAVLink`` object (encoder or parser), with the forged-timestamp guard."""
    mav.signing = state
    original = mav.check_signature

    def check_signature(msgbuf, src_system, src_component):
        stream = (msgbuf[-13], src_system, src_component)
        before = state.stream_timestamps.get(stream, _MISSING)
        ok = original(msgbuf, src_system, src_component)
        if not ok:
            if before is _MISSING:
                state.stream_timestamps.pop(stream, None)
            else:
                state.stream_timestamps[stream] = before
        return ok

    mav.check_signature = check_signature


class Rejections:
    """Counts rejections of a signing state between calls of :meth:`take`."""

    def __init__(self, state):
        self.state = state
        self._bad = state.badsig_count
        self._rej = state.reject_count

    def take(self) -> tuple[int, int]:
        """(unsigned rejected, bad or replayed signature) since the last call."""
        st = self.state
        bad = st.badsig_count - self._bad
        rej = st.reject_count - self._rej
        self._bad, self._rej = st.badsig_count, st.reject_count
        return max(0, rej - bad), bad


def sign_connection(conn, key: bytes) -> Rejections:
    """Sign a pymavlink ``mavutil`` connection's traffic and reject unsigned frames (agents).

    Uses ``mavfile.setup_signing`` (link id auto, timestamp = now) plus the forged-timestamp
    guard of :func:`attach`; returns a rejection counter.
    """
    conn.setup_signing(bytes(key), sign_outgoing=True, allow_unsigned_callback=lambda _mav, _msg_id: False)
    attach(conn.mav, conn.mav.signing)
    return Rejections(conn.mav.signing)
