"""What differs between the emulated ArduCopter and PX4: mode numbers, parameters, replies.

The autopilot (sitl.autopilot) runs one set of behaviours (hold, guided/offboard, take-off,
land, brake, return); a flavour maps its ``custom_mode`` numbers onto them and names the
parameters, limits, timeouts and refusal codes its real autopilot has.

* ``ardupilot``: ArduCopter mode numbers (STABILIZE 0, ALT_HOLD 2, GUIDED 4, LOITER 5, RTL 6,
  LAND 9, POSHOLD 16, BRAKE 17); take-off only from GUIDED/LOITER/ALT_HOLD/POSHOLD with
  NAV_TAKEOFF param7 = altitude above home; a velocity target expires GUID_TIMEOUT (default 3 s) after
  the last one; refusals answer MAV_RESULT_FAILED with "Arm: ..." STATUSTEXTs (the failing
  pre-arm checks, sitl.readiness), as ArduCopter does. GCS failsafe: FS_GCS_ENABLE (off),
  FS_GCS_TIMEOUT, FS_OPTIONS, MAV_GCS_SYSID (sitl.failsafes).
* ``px4``: ``custom_mode = (main << 16) | (sub << 24)``; NAV_TAKEOFF param7 is AMSL (NaN: use
  MIS_TAKEOFF_ALT above home), flown in AUTO.TAKEOFF then AUTO.LOITER; OFFBOARD only while
  setpoints stream, left as COM_OBL_RC_ACT says (default: AUTO.LOITER) when they stop for
  COM_OF_LOSS_T; GCS connection loss: NAV_DLL_ACT (off), COM_DL_LOSS_T, COM_FAIL_ACT_T,
  COM_DLL_EXCEPT (sitl.failsafes); integer parameters bytewise; refusals answer
  TEMPORARILY_REJECTED. ``response``: "paper" (default) or "sih"
  (sitl.px4_response: PX4 SIH's offboard velocity response, with its parameters).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

from sitl.params import PARAM_INT8, PARAM_INT16, PARAM_INT32, PARAM_REAL32, ParamSpec, ParamTable
from sitl.px4_response import RESPONSES, SIH_SPECS, VEL_P_ACC
from sitl.readiness import PX4_NOT_READY
from sitl.shaper import ShaperLimits

MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12

MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4

# MAV_PROTOCOL_CAPABILITY bits
_CAP_PARAM_FLOAT = 2
_CAP_MISSION_INT = 4
_CAP_COMMAND_INT = 8
_CAP_PARAM_ENCODE_BYTEWISE = 16
_CAP_FTP = 32
_CAP_SET_POSITION_TARGET_LOCAL_NED = 128
_CAP_SET_POSITION_TARGET_GLOBAL_INT = 256
_CAP_MAVLINK2 = 8192
_CAP_PARAM_ENCODE_C_CAST = 131072

# Behaviours (what the autopilot does in a mode).
HOLD = "hold"  # brake, then hold position and altitude
GUIDED = "guided"  # follow SET_POSITION_TARGET_* (ArduCopter GUIDED)
OFFBOARD = "offboard"  # follow SET_POSITION_TARGET_* while they stream (PX4 OFFBOARD)
TAKEOFF = "takeoff"  # climb to the take-off altitude, then the flavour's after-take-off mode
LAND = "land"  # descend at the land speed, disarm on the ground
RTL = "rtl"  # climb, fly home, land


@dataclass(frozen=True)
class ModeInfo:
    """A flight mode: its name as clients show it, behaviour, whether arming is allowed in it."""

    name: str
    behaviour: str
    armable: bool = True
    can_takeoff: bool = False
    requires_gps: bool = False  # ArduCopter: its pre-arm checks need a position estimate


class Flavour:
    """Base: everything the autopilot asks of a flavour. Subclasses fill in the numbers."""

    name: str = ""
    autopilot_type: int = 0
    modes: ClassVar[dict[int, ModeInfo]] = {}
    initial_mode: int
    guided_mode: int
    hold_mode: int
    land_mode: int
    rtl_mode: int
    takeoff_mode: int | None  # mode entered by NAV_TAKEOFF (None: stay in the current mode)
    after_takeoff_mode: int | None  # mode entered when the take-off altitude is reached
    refused: int  # MAV_RESULT for "not now" refusals (not ready, wrong state)
    bytewise_params: bool = False
    capabilities: int = 0
    flight_sw_version: int = 0

    def param_specs(self, sysid: int) -> list[ParamSpec]:
        raise NotImplementedError

    def custom_mode_from_command(self, param2: float, param3: float) -> int | None:
        """custom_mode a DO_SET_MODE asks for (param2 / param3), or None if malformed."""
        raise NotImplementedError

    def mode_info(self, custom_mode: int) -> ModeInfo | None:
        return self.modes.get(custom_mode)

    def mode_name(self, custom_mode: int) -> str:
        info = self.modes.get(custom_mode)
        return info.name if info is not None else f"mode {custom_mode}"

    def shaper_limits(
        self, p: ParamTable, airframe_speed_xy: float, airframe_accel_xy: float
    ) -> ShaperLimits:
        raise NotImplementedError

    def takeoff_alt_rel_m(self, alt_param: float, home_alt_m: float, p: ParamTable) -> float | None:
        """Take-off altitude above home (m) from NAV_TAKEOFF's altitude field; None if invalid."""
        raise NotImplementedError

    def takeoff_speed_m_s(self, p: ParamTable) -> float:
        raise NotImplementedError

    def land_speed_m_s(self, p: ParamTable) -> float:
        raise NotImplementedError

    def rtl_alt_m(self, p: ParamTable) -> float:
        raise NotImplementedError

    def disarm_delay_s(self, p: ParamTable, landed_after_flight: bool, in_land_mode: bool) -> float:
        """How long an armed vehicle idles on the ground before it disarms itself, s."""
        raise NotImplementedError

    def offboard_loss_s(self, p: ParamTable) -> float | None:
        """Setpoint silence after which OFFBOARD is left (and the freshness needed to enter), s."""
        return None

    def guided_timeout_s(self, p: ParamTable) -> float | None:
        """How long a guided velocity/acceleration target is flown without a new one, s (None: forever)."""
        return None

    # STATUSTEXT wording (ArduPilot's not-ready reasons come from sitl.readiness)
    text_not_ready: str = ""
    text_mode_not_armable: str = ""
    text_takeoff_disarmed: str = ""
    text_disarm_in_air: str = ""


class ArduPilotFlavour(Flavour):
    """ArduCopter 4.6-era behaviour (MAVLINK.md, 'Real ArduCopter SITL')."""

    name = "ardupilot"
    autopilot_type = MAV_AUTOPILOT_ARDUPILOTMEGA
    modes: ClassVar[dict[int, ModeInfo]] = {
        0: ModeInfo("STABILIZE", HOLD),
        2: ModeInfo("ALT_HOLD", HOLD, can_takeoff=True),
        4: ModeInfo("GUIDED", GUIDED, can_takeoff=True, requires_gps=True),
        5: ModeInfo("LOITER", HOLD, can_takeoff=True, requires_gps=True),
        6: ModeInfo("RTL", RTL, armable=False, requires_gps=True),
        9: ModeInfo("LAND", LAND, armable=False),
        16: ModeInfo("POSHOLD", HOLD, can_takeoff=True, requires_gps=True),
        17: ModeInfo("BRAKE", HOLD, armable=False, requires_gps=True),
    }
    initial_mode = 0
    guided_mode = 4
    hold_mode = 5
    land_mode = 9
    rtl_mode = 6
    takeoff_mode = None
    after_takeoff_mode = None
    refused = MAV_RESULT_FAILED
    bytewise_params = False
    capabilities = (
        _CAP_PARAM_FLOAT
        | _CAP_MISSION_INT
        | _CAP_COMMAND_INT
        | _CAP_FTP
        | _CAP_SET_POSITION_TARGET_LOCAL_NED
        | _CAP_SET_POSITION_TARGET_GLOBAL_INT
        | _CAP_MAVLINK2
        | _CAP_PARAM_ENCODE_C_CAST
    )
    flight_sw_version = (4 << 24) | (6 << 16) | (0 << 8) | 255  # 4.6.0 official
    text_mode_not_armable = "Arm: Mode not armable"
    text_takeoff_disarmed = "Takeoff: vehicle not armed"
    text_disarm_in_air = "Disarm: vehicle is flying"

    def param_specs(self, sysid: int) -> list[ParamSpec]:
        return [
            ParamSpec(
                "MAV_SYSID", sysid, 1, 255, PARAM_INT8, "this vehicle's system id (read-only here)", True
            ),
            ParamSpec("WPNAV_SPEED", 1000.0, 20.0, 2000.0, PARAM_REAL32, "horizontal speed limit, cm/s"),
            ParamSpec("WPNAV_SPEED_UP", 250.0, 10.0, 1000.0, PARAM_REAL32, "climb speed limit, cm/s"),
            ParamSpec("WPNAV_SPEED_DN", 150.0, 10.0, 500.0, PARAM_REAL32, "descent speed limit, cm/s"),
            ParamSpec("WPNAV_ACCEL", 250.0, 50.0, 500.0, PARAM_REAL32, "horizontal acceleration, cm/s^2"),
            ParamSpec("WPNAV_ACCEL_Z", 100.0, 50.0, 500.0, PARAM_REAL32, "vertical acceleration, cm/s^2"),
            ParamSpec("PSC_JERK_XY", 5.0, 1.0, 50.0, PARAM_REAL32, "horizontal jerk, m/s^3"),
            ParamSpec("PSC_JERK_Z", 5.0, 1.0, 50.0, PARAM_REAL32, "vertical jerk, m/s^3"),
            ParamSpec("PSC_POSXY_P", 1.0, 0.1, 5.0, PARAM_REAL32, "horizontal position gain, 1/s"),
            ParamSpec("PSC_POSZ_P", 1.0, 0.1, 5.0, PARAM_REAL32, "vertical position gain, 1/s"),
            ParamSpec("PILOT_TKOFF_ALT", 250.0, 0.0, 1000.0, PARAM_REAL32, "take-off altitude when NaN, cm"),
            ParamSpec("PILOT_SPEED_UP", 150.0, 50.0, 500.0, PARAM_REAL32, "take-off climb speed, cm/s"),
            ParamSpec("LAND_SPEED", 50.0, 30.0, 200.0, PARAM_REAL32, "final descent speed, cm/s"),
            ParamSpec("RTL_ALT", 1500.0, 200.0, 8000.0, PARAM_REAL32, "return altitude, cm"),
            ParamSpec("DISARM_DELAY", 10.0, 0.0, 127.0, PARAM_INT8, "auto-disarm on the ground, s"),
            ParamSpec("ARMING_CHECK", 1.0, 0.0, 1.0, PARAM_INT8, "0: arm without waiting for readiness"),
            ParamSpec("ATC_SLEW_YAW", 6000.0, 500.0, 18000.0, PARAM_REAL32, "yaw rate limit, cdeg/s"),
            # ModeGuided::get_timeout_ms (Parameters.cpp GUID_TIMEOUT, range 0.1-5)
            ParamSpec("GUID_TIMEOUT", 3.0, 0.1, 5.0, PARAM_REAL32, "guided velocity/accel target timeout, s"),
            # Ground-station failsafe (ArduCopter/events.cpp; sitl.failsafes). Off by default.
            ParamSpec(
                "FS_GCS_ENABLE",
                0.0,
                0.0,
                7.0,
                PARAM_INT8,
                "GCS failsafe: 0 off, 1 RTL, 3 SmartRTL/RTL, 4 SmartRTL/Land, 5 Land, 6 AutoRTL/RTL, 7 Brake",
            ),
            ParamSpec("FS_GCS_TIMEOUT", 5.0, 2.0, 120.0, PARAM_REAL32, "GCS failsafe timeout, s"),
            ParamSpec(
                "FS_OPTIONS",
                16.0,
                0.0,
                63.0,
                PARAM_INT32,
                "failsafe options bitmask (16: continue in pilot modes)",
            ),
            # GCS.cpp MAV_GCS_SYSID (before 4.7: SYSID_MYGCS): whose HEARTBEATs keep the failsafe off
            ParamSpec("MAV_GCS_SYSID", 255.0, 1.0, 255.0, PARAM_INT16, "the ground station's system id"),
        ]

    def custom_mode_from_command(self, param2: float, param3: float) -> int | None:
        if not math.isfinite(param2) or not 0 <= param2 < 256 or param2 != int(param2):
            return None
        return int(param2)

    def shaper_limits(
        self, p: ParamTable, airframe_speed_xy: float, airframe_accel_xy: float
    ) -> ShaperLimits:
        return ShaperLimits(
            speed_xy_m_s=min(p["WPNAV_SPEED"] / 100.0, airframe_speed_xy),
            speed_up_m_s=p["WPNAV_SPEED_UP"] / 100.0,
            speed_down_m_s=p["WPNAV_SPEED_DN"] / 100.0,
            accel_xy_m_s2=min(p["WPNAV_ACCEL"] / 100.0, airframe_accel_xy),
            accel_z_m_s2=p["WPNAV_ACCEL_Z"] / 100.0,
            jerk_xy_m_s3=p["PSC_JERK_XY"],
            jerk_z_m_s3=p["PSC_JERK_Z"],
            kp_xy_1_s=p["PSC_POSXY_P"],
            kp_z_1_s=p["PSC_POSZ_P"],
            yaw_rate_rad_s=math.radians(p["ATC_SLEW_YAW"] / 100.0),
        )

    def takeoff_alt_rel_m(self, alt_param: float, home_alt_m: float, p: ParamTable) -> float | None:
        if math.isnan(alt_param):
            alt = p["PILOT_TKOFF_ALT"] / 100.0
            return alt if alt > 0.0 else 1.0
        if not math.isfinite(alt_param) or not 0.0 < alt_param <= 1000.0:
            return None
        return alt_param

    def takeoff_speed_m_s(self, p: ParamTable) -> float:
        return p["PILOT_SPEED_UP"] / 100.0

    def land_speed_m_s(self, p: ParamTable) -> float:
        return p["LAND_SPEED"] / 100.0

    def rtl_alt_m(self, p: ParamTable) -> float:
        return p["RTL_ALT"] / 100.0

    def guided_timeout_s(self, p: ParamTable) -> float | None:
        return max(p["GUID_TIMEOUT"], 0.1)  # ModeGuided::get_timeout_ms: MAX(GUID_TIMEOUT, 0.1)

    def disarm_delay_s(self, p: ParamTable, landed_after_flight: bool, in_land_mode: bool) -> float:
        # ArduCopter disarms at once when LAND touches down (after its 1 s land detector), and
        # DISARM_DELAY seconds after arming or landing otherwise (0 disables).
        if in_land_mode and landed_after_flight:
            return 1.0
        d = p["DISARM_DELAY"]
        return d if d > 0 else math.inf


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's custom_mode: main mode in byte 2, sub mode in byte 3."""
    return (main << 16) | (sub << 24)


class PX4Flavour(Flavour):
    """PX4 1.15-era multicopter behaviour (MAVLINK.md, PX4 flavour)."""

    name = "px4"
    autopilot_type = MAV_AUTOPILOT_PX4
    modes: ClassVar[dict[int, ModeInfo]] = {
        px4_custom_mode(1): ModeInfo("MANUAL", HOLD),
        px4_custom_mode(2): ModeInfo("ALTCTL", HOLD),
        px4_custom_mode(3): ModeInfo("POSCTL", HOLD),
        px4_custom_mode(4, 1): ModeInfo("AUTO.READY", HOLD),
        px4_custom_mode(4, 2): ModeInfo("AUTO.TAKEOFF", TAKEOFF),
        px4_custom_mode(4, 3): ModeInfo("AUTO.LOITER", HOLD),
        px4_custom_mode(4, 5): ModeInfo("AUTO.RTL", RTL, armable=False),
        px4_custom_mode(4, 6): ModeInfo("AUTO.LAND", LAND, armable=False),
        px4_custom_mode(6): ModeInfo("OFFBOARD", OFFBOARD),
        px4_custom_mode(7): ModeInfo("STABILIZED", HOLD),
    }
    initial_mode = px4_custom_mode(4, 3)
    guided_mode = px4_custom_mode(6)
    hold_mode = px4_custom_mode(4, 3)
    land_mode = px4_custom_mode(4, 6)
    rtl_mode = px4_custom_mode(4, 5)
    takeoff_mode = px4_custom_mode(4, 2)
    after_takeoff_mode = px4_custom_mode(4, 3)
    refused = MAV_RESULT_TEMPORARILY_REJECTED
    bytewise_params = True
    capabilities = (
        _CAP_PARAM_FLOAT
        | _CAP_MISSION_INT
        | _CAP_COMMAND_INT
        | _CAP_PARAM_ENCODE_BYTEWISE
        | _CAP_FTP
        | _CAP_SET_POSITION_TARGET_LOCAL_NED
        | _CAP_SET_POSITION_TARGET_GLOBAL_INT
        | _CAP_MAVLINK2
    )
    flight_sw_version = (1 << 24) | (15 << 16) | (0 << 8) | 255  # 1.15.0 release
    text_not_ready = PX4_NOT_READY
    text_mode_not_armable = "Arming denied: not possible in this flight mode"
    text_takeoff_disarmed = "Takeoff denied: disarmed"
    text_disarm_in_air = "Disarming denied: not landed"

    def __init__(self, response: str = "paper") -> None:
        if response not in RESPONSES:
            raise ValueError(f"unknown PX4 response {response!r}; choose one of {', '.join(RESPONSES)}")
        self.response = response

    def param_specs(self, sysid: int) -> list[ParamSpec]:
        # MPC_XY_VEL_P_ACC always (a station may PARAM_SET it); it acts with response "sih" only.
        sih = list(SIH_SPECS) if self.response == "sih" else []
        return [*self._specs(sysid), VEL_P_ACC, *sih]

    def _specs(self, sysid: int) -> list[ParamSpec]:
        return [
            ParamSpec(
                "MAV_SYS_ID", sysid, 1, 255, PARAM_INT32, "this vehicle's system id (read-only here)", True
            ),
            ParamSpec("MIS_TAKEOFF_ALT", 2.5, 0.0, 100.0, PARAM_REAL32, "take-off altitude above home, m"),
            ParamSpec("COM_OF_LOSS_T", 1.0, 0.0, 60.0, PARAM_REAL32, "offboard setpoint loss timeout, s"),
            # Link-loss failsafes (commander_params.c; sitl.failsafes). GCS loss off by default.
            ParamSpec(
                "COM_OBL_RC_ACT",
                0.0,
                0.0,
                7.0,
                PARAM_INT32,
                "offboard loss: 0-2 manual fallback (here Hold), 3 Return, 4 Land, 5 Hold, 6 Term, 7 Disarm",
            ),
            ParamSpec(
                "NAV_DLL_ACT",
                0.0,
                0.0,
                6.0,
                PARAM_INT32,
                "GCS loss: 0 off, 1 Hold, 2 Return, 3 Land, 5 Terminate, 6 Disarm",
            ),
            ParamSpec("COM_DL_LOSS_T", 10.0, 5.0, 300.0, PARAM_INT32, "GCS connection loss timeout, s"),
            ParamSpec(
                "COM_DLL_EXCEPT", 0.0, 0.0, 31.0, PARAM_INT32, "GCS loss ignored in: 2 auto modes, 4 offboard"
            ),
            ParamSpec("COM_FAIL_ACT_T", 5.0, 0.0, 25.0, PARAM_REAL32, "Hold before a failsafe RTL/Land, s"),
            ParamSpec("COM_DISARM_LAND", 2.0, -1.0, 20.0, PARAM_REAL32, "auto-disarm after landing, s"),
            ParamSpec("COM_DISARM_PRFLT", 10.0, -1.0, 20.0, PARAM_REAL32, "auto-disarm if no take-off, s"),
            ParamSpec("MPC_XY_VEL_MAX", 12.0, 0.0, 20.0, PARAM_REAL32, "horizontal speed limit, m/s"),
            ParamSpec("MPC_Z_VEL_MAX_UP", 3.0, 0.5, 8.0, PARAM_REAL32, "climb speed limit, m/s"),
            ParamSpec("MPC_Z_VEL_MAX_DN", 1.5, 0.5, 4.0, PARAM_REAL32, "descent speed limit, m/s"),
            ParamSpec("MPC_ACC_HOR", 3.0, 2.0, 15.0, PARAM_REAL32, "horizontal acceleration, m/s^2"),
            ParamSpec("MPC_ACC_UP_MAX", 4.0, 2.0, 15.0, PARAM_REAL32, "upward acceleration, m/s^2"),
            ParamSpec("MPC_JERK_MAX", 8.0, 0.5, 500.0, PARAM_REAL32, "jerk limit, m/s^3"),
            ParamSpec("MPC_XY_P", 0.95, 0.0, 2.0, PARAM_REAL32, "horizontal position gain, 1/s"),
            ParamSpec("MPC_Z_P", 1.0, 0.0, 1.5, PARAM_REAL32, "vertical position gain, 1/s"),
            ParamSpec("MPC_TKO_SPEED", 1.5, 1.0, 5.0, PARAM_REAL32, "take-off climb speed, m/s"),
            ParamSpec("MPC_LAND_SPEED", 0.7, 0.6, 2.0, PARAM_REAL32, "landing descent speed, m/s"),
            ParamSpec("MPC_YAWRAUTO_MAX", 45.0, 5.0, 360.0, PARAM_REAL32, "yaw rate limit, deg/s"),
            ParamSpec("RTL_RETURN_ALT", 30.0, 0.0, 150.0, PARAM_REAL32, "return altitude, m"),
        ]

    def custom_mode_from_command(self, param2: float, param3: float) -> int | None:
        for v in (param2, param3):
            if not math.isfinite(v) or not 0 <= v < 256 or v != int(v):
                return None
        return px4_custom_mode(int(param2), int(param3))

    def mode_info(self, custom_mode: int) -> ModeInfo | None:
        info = self.modes.get(custom_mode)
        if info is None and (custom_mode >> 16) & 0xFF != 4:
            # Main modes other than AUTO have no sub mode; clients send 0 or leave junk there.
            info = self.modes.get(custom_mode & 0x00FF0000)
        return info

    def shaper_limits(
        self, p: ParamTable, airframe_speed_xy: float, airframe_accel_xy: float
    ) -> ShaperLimits:
        return ShaperLimits(
            speed_xy_m_s=min(p["MPC_XY_VEL_MAX"], airframe_speed_xy),
            speed_up_m_s=p["MPC_Z_VEL_MAX_UP"],
            speed_down_m_s=p["MPC_Z_VEL_MAX_DN"],
            accel_xy_m_s2=min(p["MPC_ACC_HOR"], airframe_accel_xy),
            accel_z_m_s2=p["MPC_ACC_UP_MAX"],
            jerk_xy_m_s3=p["MPC_JERK_MAX"],
            jerk_z_m_s3=p["MPC_JERK_MAX"],
            kp_xy_1_s=p["MPC_XY_P"],
            kp_z_1_s=p["MPC_Z_P"],
            yaw_rate_rad_s=math.radians(p["MPC_YAWRAUTO_MAX"]),
        )

    def takeoff_alt_rel_m(self, alt_param: float, home_alt_m: float, p: ParamTable) -> float | None:
        if math.isnan(alt_param):
            alt = p["MIS_TAKEOFF_ALT"]
        elif not math.isfinite(alt_param):
            return None
        else:
            alt = alt_param - home_alt_m  # PX4: NAV_TAKEOFF param7 is AMSL
        if not 0.0 < alt <= 1000.0:
            return None
        return alt

    def takeoff_speed_m_s(self, p: ParamTable) -> float:
        return p["MPC_TKO_SPEED"]

    def land_speed_m_s(self, p: ParamTable) -> float:
        return p["MPC_LAND_SPEED"]

    def rtl_alt_m(self, p: ParamTable) -> float:
        return p["RTL_RETURN_ALT"]

    def disarm_delay_s(self, p: ParamTable, landed_after_flight: bool, in_land_mode: bool) -> float:
        d = p["COM_DISARM_LAND"] if landed_after_flight else p["COM_DISARM_PRFLT"]
        return d if d > 0 else math.inf

    def offboard_loss_s(self, p: ParamTable) -> float | None:
        return p["COM_OF_LOSS_T"]


FLAVOURS: dict[str, type[Flavour]] = {"ardupilot": ArduPilotFlavour, "px4": PX4Flavour}


def make_flavour(name: str, px4_response: str = "paper") -> Flavour:
    """The flavour called ``name`` ('ardupilot' or 'px4'; ``px4_response`` for px4 only)."""
    if name == "px4":
        return PX4Flavour(px4_response)
    if px4_response != "paper":
        raise ValueError(f"--px4-response {px4_response} needs --flavour px4, not {name}")
    try:
        return FLAVOURS[name]()
    except KeyError:
        raise ValueError(f"unknown flavour {name!r}; choose one of {sorted(FLAVOURS)}") from None
