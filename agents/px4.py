"""PX4's offboard sequence (measured on PX4 1.16 SITL with SIH; spec §7, §9). No I/O.

``prestream`` (zero-velocity
setpoints for ``prestream_s``: OFFBOARD is refused without a live stream, so the stream runs
in every phase until control starts) → ``arm`` (COMMAND 400; PX4 answers TEMPORARILY_REJECTED,
"Resolve system health failures first", for ~4–5 s after start: retried with back-off) →
``offboard`` (DO_SET_MODE(1|128, 6, 0) until the HEARTBEAT shows custom_mode 393216; an
armed PX4 reports ACTIVE, so the STANDBY rule for mode requests holds by itself) →
``climb`` if landed (vz = −climb speed until airborne; PX4 disarms 10 s after arming without a
takeoff, COM_DISARM_PRFLT, and a disarmed HEARTBEAT sends the machine back to ``arm``) →
``active``. End: AUTO.LOITER ('hold') or AUTO.LAND ('land').
"""

from __future__ import annotations

from loadshare.agents.lifecycle import Lifecycle, Status
from loadshare.bridge.autopilots import PX4, Px4Mode
from loadshare.bridge.mav import mavlink

__all__ = ["Px4Lifecycle", "LIFECYCLE"]


class Px4Lifecycle(Lifecycle):
    """PX4: prestream → arm → OFFBOARD → [climb] → active.

    Parameters
    ----------
    prestream_s : float
        Zero setpoints streamed before the first arm attempt [s].
    **options
        As :class:`loadshare.agents.lifecycle.Lifecycle`.
    """

    dialect = PX4
    control_name = "offboard"
    control_mode = Px4Mode.OFFBOARD
    end_modes = {"hold": Px4Mode.HOLD, "land": Px4Mode.LAND}
    control_phases = ("climb", "active")
    prepare_stream = "zero"
    phase_streams = {"climb": "climb"}
    stop_stream = "zero"  # keeps OFFBOARD alive while the end-state mode is refused

    def __init__(self, *, prestream_s: float = 1.0, **options):
        super().__init__(**options)
        self.prestream_s = prestream_s
        self._prestreamed = False

    def next_phase(self, st: Status) -> str:
        if not self._prestreamed:
            return "prestream"
        if not self._armed_seen:
            return "arm"
        if not self._mode_held:
            return "offboard"
        return "climb" if st.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND else "active"

    def _p_prestream(self, st: Status, log: list) -> None:
        if st.now - self._t_phase >= self.prestream_s:
            self._prestreamed = True
            self._advance(st, log)

    def _p_offboard(self, st: Status, log: list):
        return self._control_mode_phase(st, log)

    def _p_climb(self, st: Status, log: list) -> None:
        self._wait_airborne(st, log)


LIFECYCLE = Px4Lifecycle
