"""What an autopilot's parameters must say for it to fuse hippoloc's positions, per route
(VISION_POSITION_ESTIMATE or GPS_INPUT), and the stock values the test vehicle starts from.

ArduSub: FACTS.md (measured on ArduSub master of 2025-07 in simulation): vision needs VISO_TYPE 1
(after a reboot) and EK3_SRC1_POSXY 6, with GPS1_TYPE 0, EK3_SRC1_POSZ 1 (baro: the depth
sensor), EK3_SRC1_YAW 1 (compass); GPS_INPUT needs GPS1_TYPE 14 (the old name GPS_TYPE is
silently ignored; after a reboot), EK3_SRC1_VELXY 0 when no velocity is sent, and
EK3_POSNE_M_NSE below its 0.5 m default, which otherwise floors the position noise.
PX4 (v1.14 and later parameter names, from its documentation; not measured here): vision needs
EKF2_EV_CTRL with its horizontal and vertical position bits (3), EKF2_HGT_REF 3 (vision: the z
hippoloc sends is the depth sensor's), EKF2_GPS_CTRL 0. PX4 has no GPS_INPUT route here.
"""

from __future__ import annotations

from dataclasses import dataclass

ROUTES = ("vision", "gps")


@dataclass(frozen=True)
class Requirement:
    name: str
    value: float
    why: str
    reboot: bool = False          # takes effect only after a reboot
    essential: bool = True        # without it no position is fused at all


REQUIREMENTS = {
    ("ardupilot", "vision"): (
        Requirement("VISO_TYPE", 1, "take VISION_POSITION_ESTIMATE (MAVLink visual odometry)", reboot=True),
        Requirement("EK3_SRC1_POSXY", 6, "horizontal position from external navigation"),
        Requirement("EK3_SRC1_VELXY", 0, "no velocity source (none is sent)", essential=False),
        Requirement("EK3_SRC1_POSZ", 1, "depth from the pressure sensor (baro)", essential=False),
        Requirement("EK3_SRC1_YAW", 1, "yaw from the compass", essential=False),
        Requirement("GPS1_TYPE", 0, "no GPS under water", reboot=True, essential=False),
    ),
    ("ardupilot", "gps"): (
        Requirement("GPS1_TYPE", 14, "take GPS_INPUT (MAVLink GPS)", reboot=True),
        Requirement("EK3_SRC1_POSXY", 3, "horizontal position from the GPS"),
        Requirement("EK3_SRC1_VELXY", 0, "no GPS velocity (none is sent)", essential=False),
        Requirement("EK3_SRC1_POSZ", 1, "depth from the pressure sensor (baro)", essential=False),
        Requirement("EK3_POSNE_M_NSE", 0.1, "the 0.5 m default floors the position noise; "
                    "hippoloc's is centimetres", essential=False),
    ),
    ("px4", "vision"): (
        Requirement("EKF2_EV_CTRL", 3, "fuse external vision horizontal and vertical position"),
        Requirement("EKF2_HGT_REF", 3, "height from vision (the z sent is the depth sensor's)", essential=False),
        Requirement("EKF2_GPS_CTRL", 0, "no GPS under water", essential=False),
    ),
}

STOCK = {
    "ardupilot": {"VISO_TYPE": 0, "EK3_SRC1_POSXY": 3, "EK3_SRC1_VELXY": 3, "EK3_SRC1_POSZ": 1,
                  "EK3_SRC1_YAW": 1, "GPS1_TYPE": 1, "EK3_POSNE_M_NSE": 0.5},
    "px4": {"EKF2_EV_CTRL": 0, "EKF2_HGT_REF": 1, "EKF2_GPS_CTRL": 7},
}


# With the constant-velocity model's velocity (VISION_SPEED_ESTIMATE, or vn/ve in GPS_INPUT):
# ArduSub fuses it only with EK3_SRC1_VELXY 6 (external navigation) or 3 (GPS); FACTS.md
# measured 0.081 m median instead of 0.32 m by GPS_INPUT with it.
VELOCITY_SOURCE = {"vision": 6, "gps": 3}


def requirements(autopilot: str, route: str, velocity: bool = False) -> tuple[Requirement, ...]:
    """The parameters ``route`` needs on ``autopilot`` ('ardupilot' or 'px4'); ``velocity``:
    the velocity hippoloc sends is to be fused too (ArduPilot's EK3_SRC1_VELXY)."""
    key = (autopilot, route)
    if key not in REQUIREMENTS:
        if autopilot == "px4" and route == "gps":
            raise ValueError("PX4 takes hippoloc's positions by vision only (--route vision)")
        raise ValueError(f"no parameter set for autopilot {autopilot!r} and route {route!r}")
    reqs = REQUIREMENTS[key]
    if velocity and autopilot == "ardupilot":
        reqs = tuple(Requirement("EK3_SRC1_VELXY", VELOCITY_SOURCE[route],
                                 "velocity from hippoloc's constant-velocity model", essential=False)
                     if r.name == "EK3_SRC1_VELXY" else r for r in reqs)
    elif velocity:
        raise ValueError("--velocity is for ArduSub (PX4's EKF2_EV_CTRL velocity bit is not "
                         "set up here)")
    return reqs


def needs_reboot(autopilot: str, name: str) -> bool:
    return any(r.name == name and r.reboot for (ap, _), reqs in REQUIREMENTS.items() if ap == autopilot
               for r in reqs)


TEST_VEHICLE_PARAM = "HL_TEST_VEHICLE"


def sim_params(autopilot: str, profile: str) -> dict:
    """The test vehicle's parameters: 'stock' (the firmware defaults) or 'configured' (set up
    for vision positions)."""
    params = {k: float(v) for k, v in STOCK[autopilot].items()}
    # only the test vehicle has it: how `localize --source` tells a rehearsal from a vehicle
    # that would fly the recording's positions (hippoloc/localization/live.py)
    params[TEST_VEHICLE_PARAM] = 1.0
    if profile == "configured":
        params.update({r.name: float(r.value) for r in REQUIREMENTS[(autopilot, "vision")]})
    elif profile != "stock":
        raise ValueError("params_profile must be 'stock' or 'configured'")
    return params
