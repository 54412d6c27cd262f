"""Flight modes of ArduSub and PX4 by name, as MAV_CMD_DO_SET_MODE wants them and as their
HEARTBEAT.custom_mode reports them.

Names are the autopilots' own (``GUIDED``, ``POSHOLD``, ``OFFBOARD``, ``AUTO.LOITER`` ...);
four generic names map to what each autopilot does for them:

    setpoints  the mode that follows SET_POSITION_TARGET / SET_ATTITUDE_TARGET
               (ArduSub GUIDED, PX4 OFFBOARD)
    hold       stay where you are (ArduSub POSHOLD, PX4 AUTO.LOITER)
    manual     pilot input only (ArduSub MANUAL, PX4 MANUAL)
    surface    come up (ArduSub SURFACE; PX4 has none: hippoloc sends a setpoint at the
               surface instead)
"""

from __future__ import annotations

from ..errors import HippolocError

# ArduSub's mode numbers (ArduSub/mode.h)
ARDUSUB = {"STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "CIRCLE": 7,
           "SURFACE": 9, "POSHOLD": 16, "MANUAL": 19}
# PX4's custom mode: main mode in bits 16-23, sub mode in bits 24-31 (px4_custom_mode.h)
PX4_MAIN = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6, "STABILIZED": 7}
PX4_AUTO_SUB = {"READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6}

GENERIC = {"ardupilot": {"setpoints": "GUIDED", "hold": "POSHOLD", "manual": "MANUAL", "surface": "SURFACE"},
           "px4": {"setpoints": "OFFBOARD", "hold": "AUTO.LOITER", "manual": "MANUAL"}}


def resolve(autopilot: str, name: str) -> str:
    """The autopilot's own name for ``name`` (generic or its own), or one clear error."""
    table = GENERIC.get(autopilot, {})
    own = table.get(name.lower(), name.upper())
    try:
        mode_number(autopilot, own)
    except KeyError:
        known = sorted(set(table) | set(ARDUSUB if autopilot == "ardupilot" else _px4_names()))
        raise HippolocError(f"{autopilot} has no mode {name!r} (known: {', '.join(known)})") from None
    return own


def _px4_names() -> list[str]:
    return [m for m in PX4_MAIN if m != "AUTO"] + [f"AUTO.{s}" for s in PX4_AUTO_SUB]


def mode_number(autopilot: str, own: str) -> tuple[int, int, int]:
    """(param2, param3) of MAV_CMD_DO_SET_MODE and the HEARTBEAT custom_mode for a mode;
    KeyError for an unknown one."""
    if autopilot == "px4":
        main, _, sub = own.partition(".")
        m = PX4_MAIN[main]
        s = PX4_AUTO_SUB[sub] if main == "AUTO" else 0
        if main == "AUTO" and not sub:
            raise KeyError(own)
        return m, s, (m << 16) | (s << 24)
    n = ARDUSUB[own]
    return n, 0, n


def mode_name(autopilot: str, custom_mode: int) -> str:
    """The name of a HEARTBEAT custom_mode ("?" when unknown)."""
    if autopilot == "px4":
        m, s = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        main = next((k for k, v in PX4_MAIN.items() if v == m), "?")
        if main == "AUTO":
            return "AUTO." + next((k for k, v in PX4_AUTO_SUB.items() if v == s), "?")
        return main
    return next((k for k, v in ARDUSUB.items() if v == custom_mode), "?")
