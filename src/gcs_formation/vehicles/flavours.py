"""Autopilot flavours behind one interface: ArduPilot (GUIDED) and PX4 (OFFBOARD).

A flavour knows its mode numbers and names, how parameters are encoded, and the command
sequences for "accept velocity setpoints", take-off, hold and land. The sequences call the
vehicle's acknowledged commands through ``interface.FlavourVehicle``, the part of ``Vehicle``
they use (``vehicle`` imports this module, never the other way round); see
``../shared/MAVLINK.md`` for what real autopilots and clients do. Chosen from
``HEARTBEAT.autopilot``: 3 ARDUPILOTMEGA, 12 PX4.

The launch is the same three calls for every flavour (``Vehicle.start_offboard``, ``arm``,
``takeoff``); what each does differs:

* ArduPilot: GUIDED -> arm -> NAV_TAKEOFF (param7 above home; ArduCopter's own climb, with no
  setpoint sent: a velocity target would interrupt it).
* PX4 (the classic offboard launch): zero-velocity setpoints streaming -> OFFBOARD (seen in the
  HEARTBEAT) -> arm -> climb in OFFBOARD: trajectory points along a smooth vertical profile,
  then a position hold at the take-off altitude above the vehicle's own x, y (streamed by the
  keep-alive; PX4 never enters AUTO.TAKEOFF).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from typing import ClassVar

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_formation.mavlink.errors import CommandDenied, VehicleError
from gcs_formation.vehicles.interface import FlavourVehicle
from gcs_formation.vehicles.setpoints import OffboardClimb

_CUSTOM = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED

# ArduCopter mode numbers (ArduCopter/mode.h).
COPTER_MODES: dict[str, int] = {
    "STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6,
    "CIRCLE": 7, "LAND": 9, "DRIFT": 11, "SPORT": 13, "FLIP": 14, "AUTOTUNE": 15, "POSHOLD": 16,
    "BRAKE": 17, "THROW": 18, "AVOID_ADSB": 19, "GUIDED_NOGPS": 20, "SMART_RTL": 21,
    "FLOWHOLD": 22, "FOLLOW": 23, "ZIGZAG": 24, "SYSTEMID": 25, "AUTOROTATE": 26, "AUTO_RTL": 27,
}  # fmt: skip

# PX4 (main, sub) modes; custom_mode = (main << 16) | (sub << 24) (px4_custom_mode.h).
PX4_MODES: dict[str, tuple[int, int]] = {
    "MANUAL": (1, 0), "ALTCTL": (2, 0), "POSCTL": (3, 0), "AUTO.READY": (4, 1),
    "AUTO.TAKEOFF": (4, 2), "AUTO.LOITER": (4, 3), "AUTO.MISSION": (4, 4), "AUTO.RTL": (4, 5),
    "AUTO.LAND": (4, 6), "AUTO.FOLLOW_TARGET": (4, 8), "AUTO.PRECLAND": (4, 9), "ACRO": (5, 0),
    "OFFBOARD": (6, 0), "STABILIZED": (7, 0),
}  # fmt: skip

# PX4 SIH's simulated sensors, armed (sih.cpp, sensor_gps_sim): accelerometer noise 0.5 / 1.7 /
# 1.4 m/s^2 (x / y / z), gyro 0.14 / 0.07 / 0.03 rad/s, GPS 0.2 m white, reported as eph 0.9 m.
# EKF2 assumes 0.35 m/s^2 and 0.015 rad/s: it trusts that IMU four to nine times too much and
# the GPS too little, and its estimate wandered 0.2-0.9 m off SIH's truth. Set to the noise
# (the documented maxima 1.0 and 0.1) the true formation's errors roughly halved
# (docs/notes-px4.md, flights px21-).
SIH_ESTIMATOR_PARAMS: dict[str, float] = {"EKF2_ACC_NOISE": 1.0, "EKF2_GYR_NOISE": 0.1}


@dataclass(frozen=True)
class SimulatorCompensation:
    """For a simulated vehicle: ``drag_1_s``, (m/s^2) per (m/s), that its velocity controller
    leaves out (the station sends ``acc + drag * v``); ``params`` set for the flight and
    restored after."""

    drag_1_s: float = 0.0
    params: dict[str, float] = field(default_factory=dict)


_INT_PARAM_TYPES = {
    mavlink2.MAV_PARAM_TYPE_UINT8: "<B", mavlink2.MAV_PARAM_TYPE_INT8: "<b",
    mavlink2.MAV_PARAM_TYPE_UINT16: "<H", mavlink2.MAV_PARAM_TYPE_INT16: "<h",
    mavlink2.MAV_PARAM_TYPE_UINT32: "<I", mavlink2.MAV_PARAM_TYPE_INT32: "<i",
}  # fmt: skip


class Flavour:
    """What differs between autopilots. Subclasses fill the tables and the sequences."""

    name = "other"
    autopilot = mavlink2.MAV_AUTOPILOT_GENERIC
    offboard_mode: str | None = None  # the mode in which it follows SET_POSITION_TARGET_*
    # The modes its own offboard-loss failsafe leaves it in when setpoints stop (a link loss): the
    # station puts such a vehicle back into offboard_mode when its link is back. Any other mode
    # then is a pilot's or another failsafe's, and a takeover.
    offboard_loss_modes: tuple[str, ...] = ()
    # End of the mission: False, settle then the autopilot's LAND; True, descend to touchdown under
    # formation control (the station's setpoints) and let the autopilot's land detector disarm.
    lands_under_control = False

    def mode_name(self, custom_mode: int) -> str:
        return f"MODE({custom_mode})"

    def mode_params(self, mode: str) -> tuple[float, float, float]:
        """DO_SET_MODE param1-3 for ``mode``; raises ValueError for a name this flavour lacks."""
        raise ValueError(f"{self.name}: no mode table")

    # Parameters: ArduPilot sends every value as a float; PX4 packs integers bitwise into the float.
    def decode_param(self, value: float, param_type: int) -> float:
        return float(value)

    def encode_param(self, value: float, param_type: int) -> float:
        return float(value)

    async def start_offboard(self, v: FlavourVehicle) -> None:
        """Before arming: put the vehicle in ``offboard_mode`` (acknowledged; the caller waits
        for the HEARTBEAT to show it)."""
        raise NotImplementedError(f"{self.name}: no offboard sequence")

    async def takeoff(self, v: FlavourVehicle, altitude_m: float) -> None:
        """Armed, on the ground, in ``offboard_mode``: start the climb to ``altitude_m`` above
        home (does not wait for it). Whatever the keep-alive repeats meanwhile is set here."""
        raise NotImplementedError(f"{self.name}: no take-off sequence")

    async def hold(self, v: FlavourVehicle) -> None:
        raise NotImplementedError(f"{self.name}: no hold sequence")

    async def simulator_compensation(self, v: FlavourVehicle) -> SimulatorCompensation:
        """What a simulated vehicle's own controller and estimator leave out of its simulator:
        a drag the station feeds forward and estimator parameters for the flight. None of it
        for a real vehicle, nor unless the autopilot says it runs that simulator."""
        return SimulatorCompensation()

    land_mode = "LAND"

    def failsafe_params(self, gcs_loss_s: float | None, setpoint_loss_s: float | None) -> dict[str, float]:
        """Parameters for the flight: land after ``gcs_loss_s`` without the station's HEARTBEAT,
        brake after ``setpoint_loss_s`` without a setpoint (None: leave that one alone)."""
        return {}

    def landing(self, v: FlavourVehicle) -> bool:
        """The vehicle's own state says it lands (or has): its land mode, LANDING, or down."""
        state = v.landed_state.value
        return v.mode == self.land_mode or state == "LANDING" or (state == "ON_GROUND" and not v.armed)

    async def land(self, v: FlavourVehicle) -> None:
        await v.command_long(
            mavlink2.MAV_CMD_NAV_LAND,
            0,
            0,
            0,
            math.nan,
            math.nan,
            math.nan,
            math.nan,
            done=lambda: self.landing(v),
        )


class ArduPilotFlavour(Flavour):
    """ArduCopter: GUIDED accepts setpoints, NAV_TAKEOFF param7 = altitude above home, BRAKE holds."""

    name = "ardupilot"
    autopilot = mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA
    offboard_mode = "GUIDED"
    _names: ClassVar[dict[int, str]] = {n: k for k, n in COPTER_MODES.items()}

    def mode_name(self, custom_mode: int) -> str:
        return self._names.get(custom_mode, f"MODE({custom_mode})")

    def mode_params(self, mode: str) -> tuple[float, float, float]:
        if mode not in COPTER_MODES:
            raise ValueError(f"unknown ArduCopter mode {mode!r}; known: {', '.join(COPTER_MODES)}")
        return float(_CUSTOM), float(COPTER_MODES[mode]), 0.0

    async def start_offboard(self, v: FlavourVehicle) -> None:
        await v.set_mode("GUIDED")

    async def takeoff(self, v: FlavourVehicle, altitude_m: float) -> None:
        # No setpoint during the climb: ArduCopter's GUIDED take-off gives way to any velocity
        # target (the first version stalled on the ground that way). Takes off only in GUIDED
        # (an idempotent mode change costs one ack).
        v.stop_setpoint_keepalive()
        await v.set_mode("GUIDED")
        g0 = v.global_position.value
        h0 = g0.relative_alt_m if g0 is not None else 0.0

        def climbing() -> bool:
            # A retry of a take-off whose ack was lost is refused ("Takeoff: already flying",
            # Mode::do_user_takeoff): the first one worked if it is armed and off the ground.
            g = v.global_position.value
            up = g is not None and g.relative_alt_m > h0 + min(0.5, 0.25 * altitude_m)
            return v.armed and (v.landed_state.value in ("TAKEOFF", "IN_AIR") or up)

        await v.command_long(mavlink2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, altitude_m, done=climbing)

    async def hold(self, v: FlavourVehicle) -> None:
        await v.set_mode("BRAKE")

    def failsafe_params(self, gcs_loss_s: float | None, setpoint_loss_s: float | None) -> dict[str, float]:
        # Copter::failsafe_gcs_check (events.cpp): armed, a HEARTBEAT from SYSID_MYGCS seen once,
        # none for FS_GCS_TIMEOUT (2-120 s) -> FS_GCS_ENABLE's action, 5 = LAND. ModeGuided zeroes
        # its velocity and acceleration targets GUID_TIMEOUT (0.1-5 s) after the last one.
        p: dict[str, float] = {}
        if gcs_loss_s is not None:
            p |= {"FS_GCS_ENABLE": 5, "FS_GCS_TIMEOUT": min(max(gcs_loss_s, 2.0), 120.0)}
        if setpoint_loss_s is not None:
            p["GUID_TIMEOUT"] = min(max(setpoint_loss_s, 0.1), 5.0)
        return p

    async def land(self, v: FlavourVehicle) -> None:
        try:
            await super().land(v)
        except CommandDenied as e:
            if e.result != "UNSUPPORTED":
                raise
            await v.set_mode("LAND")


class PX4Flavour(Flavour):
    """PX4: OFFBOARD needs setpoints already streaming; arms in it and climbs in it on setpoints;
    hold = AUTO.LOITER."""

    name = "px4"
    autopilot = mavlink2.MAV_AUTOPILOT_PX4
    offboard_mode = "OFFBOARD"
    # COM_OF_LOSS_T after the last setpoint, COM_OBL_RC_ACT's default without RC: Hold
    offboard_loss_modes = ("AUTO.LOITER",)
    land_mode = "AUTO.LAND"
    # AUTO.LAND holds PX4's estimated position with MPC_XY_P on a velocity estimate that is off
    # by up to 0.5 m/s (SIH): it lands bias / MPC_XY_P (0.3-0.5 m) off; the station's own loop,
    # integral included, keeps the formation to touchdown (docs/notes-px4.md). PX4 disarms on its
    # own after landing (COM_DISARM_LAND) in any mode.
    lands_under_control = True
    prime_count = 5  # zero-velocity setpoints before DO_SET_MODE OFFBOARD (keep-alive rate)
    _names: ClassVar[dict[int, str]] = {(m << 16) | (s << 24): n for n, (m, s) in PX4_MODES.items()}

    def mode_name(self, custom_mode: int) -> str:
        name = self._names.get(custom_mode)
        if name is None:
            # Tolerate set bits below the main mode (some firmware leaves them non-zero).
            name = self._names.get(custom_mode & 0xFFFF0000, f"MODE({custom_mode})")
        return name

    def mode_params(self, mode: str) -> tuple[float, float, float]:
        if mode not in PX4_MODES:
            raise ValueError(f"unknown PX4 mode {mode!r}; known: {', '.join(PX4_MODES)}")
        main, sub = PX4_MODES[mode]
        return float(_CUSTOM), float(main), float(sub)

    def decode_param(self, value: float, param_type: int) -> float:
        fmt = _INT_PARAM_TYPES.get(param_type)
        if fmt is None:
            return float(value)
        raw = struct.pack("<f", value)
        return float(struct.unpack(fmt, raw[: struct.calcsize(fmt)])[0])

    def encode_param(self, value: float, param_type: int) -> float:
        fmt = _INT_PARAM_TYPES.get(param_type)
        if fmt is None:
            return float(value)
        raw = struct.pack(fmt, int(value)).ljust(4, b"\0")
        return struct.unpack("<f", raw)[0]

    async def start_offboard(self, v: FlavourVehicle) -> None:
        # PX4 refuses OFFBOARD unless setpoints arrived in the last ~0.5-1 s: stream first, and
        # keep streaming (the keep-alive) or it leaves OFFBOARD after COM_OF_LOSS_T.
        await v.prime_setpoints(self.prime_count)
        try:
            await v.set_mode("OFFBOARD")
        except CommandDenied as e:
            raise CommandDenied(
                f"{e} (PX4 enters OFFBOARD only while setpoints arrive: {self.prime_count} "
                "zero-velocity setpoints were sent first and are still streaming; are they reaching it?)",
                command=e.command,
                result=e.result,
                reason=e.reason,
            ) from None

    async def takeoff(self, v: FlavourVehicle, altitude_m: float) -> None:
        # The offboard take-off: PX4 lifts off in OFFBOARD (never AUTO.TAKEOFF) on an upward
        # setpoint. A smooth trajectory straight up, then a position hold at the altitude
        # above where it stood (setpoints.OffboardClimb: no overshoot, x, y kept), streamed by
        # the keep-alive until the station's own setpoints, so it holds there while it waits.
        if not v.armed:  # no NAV_TAKEOFF for PX4 to refuse: say it here
            raise VehicleError(f"{v}: cannot take off while disarmed (arm it in OFFBOARD first)")
        here, height_m = await v.here_ned()
        climb = OffboardClimb(
            here, altitude_m - height_m, v.vehicle_time_s(), lead_s=0.5 / v.setpoint_keepalive_hz
        )
        v.stream_setpoints(climb.setpoint)

    async def hold(self, v: FlavourVehicle) -> None:
        await v.set_mode("AUTO.LOITER")

    def failsafe_params(self, gcs_loss_s: float | None, setpoint_loss_s: float | None) -> dict[str, float]:
        # commander_params.c: NAV_DLL_ACT 3 = Land after COM_DL_LOSS_T (an integer, 5-300 s) without
        # a GCS HEARTBEAT; COM_OBL_RC_ACT 5 = Hold after COM_OF_LOSS_T (0-60 s) without offboard
        # setpoints. PX4 leaves OFFBOARD for Hold there, which the station undoes when the link is
        # back; at 1 s (PX4's default) 30 % loss trips it with odds 0.3^20 per window at 20 Hz,
        # so it is never set shorter than that.
        p: dict[str, float] = {}
        if gcs_loss_s is not None:
            p |= {"NAV_DLL_ACT": 3, "COM_DL_LOSS_T": float(min(max(round(gcs_loss_s), 5), 300))}
        if setpoint_loss_s is not None:
            p |= {"COM_OBL_RC_ACT": 5, "COM_OF_LOSS_T": min(max(setpoint_loss_s, 1.0), 60.0)}
        return p

    async def simulator_compensation(self, v: FlavourVehicle) -> SimulatorCompensation:
        # Only a vehicle that runs SIH gets anything: SYS_HITL 2 (SIH on hardware) or a SITL SIH
        # airframe (SYS_AUTOSTART 10040-10049, e.g. sihsim_quadx); the SIH_* parameters exist
        # wherever the module is built in, so they alone say nothing.
        try:
            autostart = await v.get_param("SYS_AUTOSTART", tries=2)
            hitl = await v.get_param("SYS_HITL", tries=2)
            if not (hitl == 2 or 10040 <= autostart <= 10049):
                return SimulatorCompensation()
            kdv = await v.get_param("SIH_KDV", tries=2)
            mass = await v.get_param("SIH_MASS")
        except VehicleError:
            return SimulatorCompensation()
        # SIH's drag force -SIH_KDV v (sih.cpp) is not in PX4's velocity controller,
        # acc_sp = acc_ff + PID(v_sp - v) (PositionControl.cpp): 1 m/s^2 per m/s by default,
        # twice what the figure-eight asks. Fed forward it tracks at amplitude 1.02 instead of
        # 0.67 (docs/notes-px4.md).
        drag = kdv / mass if mass > 0 and math.isfinite(kdv / mass) and kdv > 0 else 0.0
        return SimulatorCompensation(drag, dict(SIH_ESTIMATOR_PARAMS))


GENERIC = Flavour()
ARDUPILOT = ArduPilotFlavour()
PX4 = PX4Flavour()


def flavour_for(autopilot: int) -> Flavour:
    """The flavour for ``HEARTBEAT.autopilot`` (MAV_AUTOPILOT); generic for anything else."""
    if autopilot == mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return ARDUPILOT
    if autopilot == mavlink2.MAV_AUTOPILOT_PX4:
        return PX4
    return GENERIC
