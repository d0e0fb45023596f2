"""Vehicle parameters, named and defaulted as PX4's wherever PX4 has one.

A PX4 user's parameter means the same here: units are PX4's (degrees where PX4 uses degrees,
fractions where PX4 uses fractions). Parameters prefixed SIM_ are this emulator's own.
Every parameter listed here drives behaviour; none is decorative.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

from .errors import SimError

INT32 = "INT32"
FLOAT = "FLOAT"


@dataclass(frozen=True)
class ParamSpec:
    name: str
    default: float
    kind: str  # INT32 or FLOAT
    minimum: float
    maximum: float
    description: str


_SPECS: list[ParamSpec] = [
    # Multicopter position control (mc_pos_control)
    ParamSpec("MPC_XY_VEL_MAX", 12.0, FLOAT, 0.0, 20.0, "Maximum horizontal velocity [m/s]"),
    ParamSpec("MPC_XY_CRUISE", 5.0, FLOAT, 0.0, 20.0, "Default horizontal speed in auto modes [m/s]"),
    ParamSpec("MPC_ACC_HOR_MAX", 5.0, FLOAT, 0.5, 15.0, "Maximum horizontal acceleration [m/s^2]"),
    ParamSpec("MPC_ACC_HOR", 3.0, FLOAT, 0.5, 15.0, "Horizontal acceleration in auto modes [m/s^2]"),
    ParamSpec("MPC_ACC_UP_MAX", 4.0, FLOAT, 0.5, 15.0, "Maximum upward acceleration [m/s^2]"),
    ParamSpec("MPC_ACC_DOWN_MAX", 3.0, FLOAT, 0.5, 15.0, "Maximum downward acceleration [m/s^2]"),
    ParamSpec("MPC_JERK_MAX", 8.0, FLOAT, 0.5, 500.0, "Maximum jerk of the smoothed setpoint [m/s^3]"),
    ParamSpec("MPC_JERK_AUTO", 4.0, FLOAT, 1.0, 80.0, "Auto-mode jerk limit; geofence braking prediction [m/s^3]"),
    ParamSpec("MPC_Z_VEL_MAX_UP", 3.0, FLOAT, 0.5, 8.0, "Maximum ascent velocity [m/s]"),
    ParamSpec("MPC_Z_VEL_MAX_DN", 1.5, FLOAT, 0.5, 4.0, "Maximum descent velocity [m/s]"),
    ParamSpec("MPC_TILTMAX_AIR", 45.0, FLOAT, 20.0, 89.0, "Maximum tilt angle in air [deg]"),
    ParamSpec("MPC_THR_HOVER", 0.5, FLOAT, 0.1, 0.8, "Hover thrust (fraction of full thrust)"),
    ParamSpec("MPC_XY_P", 0.95, FLOAT, 0.0, 2.0, "Horizontal position gain [1/s]"),
    ParamSpec("MPC_Z_P", 1.0, FLOAT, 0.1, 1.5, "Vertical position gain [1/s]"),
    ParamSpec("MPC_XY_VEL_P_ACC", 1.8, FLOAT, 1.2, 5.0, "Horizontal velocity P gain [1/s]"),
    ParamSpec("MPC_XY_VEL_I_ACC", 0.4, FLOAT, 0.0, 60.0, "Horizontal velocity I gain [1/s^2]"),
    ParamSpec("MPC_Z_VEL_P_ACC", 4.0, FLOAT, 2.0, 15.0, "Vertical velocity P gain [1/s]"),
    ParamSpec("MPC_Z_VEL_I_ACC", 2.0, FLOAT, 0.2, 3.0, "Vertical velocity I gain [1/s^2]"),
    ParamSpec("MPC_TKO_SPEED", 1.5, FLOAT, 1.0, 5.0, "Takeoff climb rate [m/s]"),
    ParamSpec("MPC_TKO_RAMP_T", 3.0, FLOAT, 0.0, 5.0, "Takeoff ramp time: climb limit from -g/MPC_Z_VEL_P_ACC up [s]"),
    ParamSpec("MPC_Z_V_AUTO_UP", 3.0, FLOAT, 0.5, 8.0, "Auto-mode ascent velocity [m/s]"),
    ParamSpec("COM_SPOOLUP_TIME", 1.0, FLOAT, 0.0, 5.0, "Motor spool-up time after arming before a takeoff [s]"),
    ParamSpec("MPC_LAND_SPEED", 0.7, FLOAT, 0.6, 4.0, "Landing descend rate [m/s]"),
    ParamSpec("MPC_LAND_ALT1", 10.0, FLOAT, 0.0, 122.0, "Altitude to start slowing down for landing [m]"),
    ParamSpec("MPC_LAND_ALT2", 5.0, FLOAT, 0.0, 122.0, "Altitude below which land speed applies [m]"),
    ParamSpec("MPC_YAWRAUTO_MAX", 45.0, FLOAT, 0.0, 360.0, "Maximum yaw rate in auto modes [deg/s]"),
    # Multicopter attitude / rate control
    ParamSpec("MC_ROLL_P", 6.5, FLOAT, 0.0, 12.0, "Roll attitude gain [1/s]"),
    ParamSpec("MC_PITCH_P", 6.5, FLOAT, 0.0, 12.0, "Pitch attitude gain [1/s]"),
    ParamSpec("MC_YAW_P", 2.8, FLOAT, 0.0, 5.0, "Yaw attitude gain [1/s]"),
    ParamSpec("MC_ROLLRATE_MAX", 220.0, FLOAT, 0.0, 1800.0, "Maximum roll rate [deg/s]"),
    ParamSpec("MC_PITCHRATE_MAX", 220.0, FLOAT, 0.0, 1800.0, "Maximum pitch rate [deg/s]"),
    ParamSpec("MC_YAWRATE_MAX", 200.0, FLOAT, 0.0, 1800.0, "Maximum yaw rate [deg/s]"),
    # Navigator / mission
    ParamSpec("MIS_TAKEOFF_ALT", 2.5, FLOAT, 0.0, 200.0, "Takeoff altitude above home [m]"),
    ParamSpec("NAV_ACC_RAD", 10.0, FLOAT, 0.05, 200.0, "Default horizontal acceptance radius [m]"),
    ParamSpec("NAV_MC_ALT_RAD", 0.8, FLOAT, 0.05, 200.0, "Altitude acceptance radius [m]"),
    ParamSpec("MIS_DIST_1WP", 10000.0, FLOAT, -1.0, 100000.0,
              "First waypoint farther than this from home: a warning, not a rejection; <=0 off [m]"),
    ParamSpec("MIS_TKO_LAND_REQ", 0, INT32, 0, 5,
              "Mission must have: 0 nothing, 1 takeoff, 2 landing, 3 both, 4 both or neither, "
              "5 as 4 on the ground, landing in air"),
    # Geofence (navigator/geofence_params.c)
    ParamSpec("GF_ACTION", 2, INT32, 0, 5,
              "Geofence breach action: 0 none, 1 warning, 2 hold, 3 return, 4 terminate, 5 land"),
    ParamSpec("GF_MAX_HOR_DIST", 0.0, FLOAT, 0.0, 10000.0, "Max horizontal distance from home, 0 off [m]"),
    ParamSpec("GF_MAX_VER_DIST", 0.0, FLOAT, 0.0, 10000.0, "Max altitude above home, 0 off [m]"),
    ParamSpec("GF_PREDICT", 0, INT32, 0, 1, "Trigger on the predicted braking point instead of the position"),
    # Return mode
    ParamSpec("RTL_RETURN_ALT", 60.0, FLOAT, 0.0, 150.0, "Return altitude above home [m]"),
    ParamSpec("RTL_DESCEND_ALT", 30.0, FLOAT, 2.0, 100.0, "Loiter altitude above home before landing [m]"),
    ParamSpec("RTL_LAND_DELAY", 0.0, FLOAT, -1.0, 300.0, "Hover time at descend altitude, -1 forever [s]"),
    # Commander: arming, failsafes
    ParamSpec("COM_DISARM_LAND", 2.0, FLOAT, -1.0, 20.0, "Auto-disarm delay after landing, <0 off [s]"),
    ParamSpec("COM_DISARM_PRFLT", 10.0, FLOAT, -1.0, 20.0, "Auto-disarm if no takeoff after arming [s]"),
    ParamSpec("COM_OF_LOSS_T", 1.0, FLOAT, 0.0, 60.0, "Offboard setpoint loss timeout [s]"),
    ParamSpec("COM_OBL_RC_ACT", 0, INT32, 0, 7,
              "Offboard loss action: 0 position, 1 altitude, 2 manual, 3 return, 4 land, 5 hold, "
              "6 terminate, 7 disarm"),
    ParamSpec("NAV_DLL_ACT", 0, INT32, 0, 6,
              "GCS link loss action: 0 disabled, 1 hold, 2 return, 3 land, 5 terminate, 6 disarm"),
    ParamSpec("COM_DL_LOSS_T", 10, INT32, 5, 300, "GCS heartbeat loss timeout [s]"),
    ParamSpec("COM_LOW_BAT_ACT", 3, INT32, 0, 3,
              "Low battery action: 0 warning, 2 land at emergency, 3 return at critical then land at "
              "emergency (PX4 ships 0; unattended cluster vehicles default to 3)"),
    ParamSpec("BAT_LOW_THR", 0.15, FLOAT, 0.12, 0.5, "Low battery threshold (remaining fraction)"),
    ParamSpec("BAT_CRIT_THR", 0.07, FLOAT, 0.05, 0.5, "Critical battery threshold"),
    ParamSpec("BAT_EMERGEN_THR", 0.05, FLOAT, 0.03, 0.5, "Emergency battery threshold"),
    ParamSpec("BAT1_CAPACITY", 5000.0, FLOAT, -1.0, 100000.0, "Battery capacity [mAh]"),
    ParamSpec("BAT1_N_CELLS", 4, INT32, 1, 14, "Number of cells"),
    ParamSpec("BAT1_V_CHARGED", 4.05, FLOAT, 3.0, 4.5, "Cell voltage when full [V]"),
    ParamSpec("BAT1_V_EMPTY", 3.6, FLOAT, 2.5, 4.0, "Cell voltage when empty [V]"),
    # Identity
    ParamSpec("MAV_SYS_ID", 1, INT32, 1, 250, "MAVLink system id (read only here)"),
    ParamSpec("MAV_TYPE", 2, INT32, 0, 30, "MAV_TYPE reported in HEARTBEAT (2 quadrotor)"),
    ParamSpec("SYS_AUTOSTART", 4001, INT32, 0, 9999999, "Airframe (4001 generic quadcopter)"),
    # Emulator-only
    ParamSpec("SIM_HOVER_AMPS", 18.0, FLOAT, 0.0, 200.0, "Battery current at hover thrust [A]"),
    ParamSpec("SIM_EST_NOISE", 0.0, FLOAT, 0.0, 10.0,
              "Estimator noise on position/velocity telemetry, times PX4 SIH's hover level; 0 off"),
    ParamSpec("SIM_DIST_F", 0.0, FLOAT, 0.0, 10.0, "Disturbance amplitude F of F*sin(t) per axis [m/s^2]"),
]

SPECS: dict[str, ParamSpec] = {p.name: p for p in _SPECS}
READ_ONLY = frozenset({"MAV_SYS_ID"})


class ParamStore:
    """One vehicle's parameters. `version` changes on every set, so consumers can cache."""

    def __init__(self, overrides: dict[str, float] | None = None):
        self._values: dict[str, float] = {p.name: float(p.default) for p in _SPECS}
        self.version = 0
        for name, value in (overrides or {}).items():
            self.set(name, value, allow_read_only=True)

    def __getitem__(self, name: str) -> float:
        return self._values[name]

    def __contains__(self, name: str) -> bool:
        return name in self._values

    def __iter__(self) -> Iterator[str]:
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def names(self) -> list[str]:
        return list(self._values)

    def index_of(self, name: str) -> int:
        return list(self._values).index(name)

    def set(self, name: str, value: float, allow_read_only: bool = False) -> float:
        """Set a parameter, clamped to its range; returns the value stored."""
        spec = SPECS.get(name)
        if spec is None:
            raise SimError(f"unknown parameter {name!r}")
        if name in READ_ONLY and not allow_read_only:
            raise SimError(f"parameter {name} is read only")
        value = float(value)
        if not math.isfinite(value):  # NaN, or an infinity that clamping would turn into the maximum
            raise SimError(f"parameter {name}: {value} is not a value")
        value = min(max(value, spec.minimum), spec.maximum)
        if spec.kind == INT32:
            value = float(int(round(value)))
        self._values[name] = value
        self.version += 1
        return value
