"""Link-loss failsafes as ArduCopter and PX4 run them: when they trigger, what they say, what they do.

One failsafe object per vehicle (``make_failsafes``). The autopilot (sitl.autopilot) hands it
every HEARTBEAT it receives and calls ``update`` once per navigation tick, armed or not; the
failsafe acts only through ``FailsafeHost``, so the decisions here can be read against the
autopilots' sources line by line. All times are simulated seconds (``host.t_s``).

* ArduCopter (``ArduCopterGcsFailsafe``): ArduCopter/events.cpp ``failsafe_gcs_check`` (run
  from Copter::three_hz_loop) and ``failsafe_gcs_on_event`` / ``failsafe_gcs_off_event``. The
  link is "seen" when a HEARTBEAT from system MAV_GCS_SYSID arrives
  (GCS_MAVLINK::handle_heartbeat). Off by default (FS_GCS_ENABLE 0).
* PX4 (``Px4LinkFailsafes``): Commander's GCS connection tracking (Commander.cpp, the
  telemetry_status loop), the failsafe framework's GCS-connection-loss check with NAV_DLL_ACT
  and its Hold delay COM_FAIL_ACT_T (commander/failsafe/failsafe.cpp ``checkStateAndMode``,
  framework.cpp ``getSelectedAction`` / ``notifyUser``), and the offboard-loss mode fallback
  with COM_OF_LOSS_T / COM_OBL_RC_ACT (failsafe.cpp ``checkModeFallback``). The link is
  "seen" while a HEARTBEAT of MAV_TYPE_GCS, from any system, is younger than the receiver's
  2.5 s (mavlink_receiver.cpp). GCS loss off by default (NAV_DLL_ACT 0); the offboard loss
  always acts, as on PX4.

What each does, the deviations and the measured timing: docs/notes-failsafes.md.
"""

from __future__ import annotations

import math
from typing import Protocol

from sitl.params import ParamTable

MAV_SEVERITY_CRITICAL = 2
MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_INFO = 6

MAV_TYPE_GCS = 6

# ArduCopter mode numbers the failsafes pick or test.
AC_AUTO = 3
AC_GUIDED = 4
AC_RTL = 6
AC_LAND = 9
AC_BRAKE = 17
# Mode::is_autopilot() true (ArduCopter/mode.h): AUTO, GUIDED, CIRCLE, LAND, RTL, AVOID_ADSB,
# GUIDED_NOGPS, SMART_RTL, FOLLOW, ZIGZAG, AUTOROTATE. The rest are pilot-controlled.
AC_AUTOPILOT_MODES = frozenset({3, 4, 6, 7, 9, 19, 20, 21, 23, 24, 26})

# FS_GCS_ENABLE (ArduCopter/defines.h)
FS_GCS_DISABLED = 0
FS_GCS_ENABLED_ALWAYS_RTL = 1
FS_GCS_ENABLED_CONTINUE_MISSION = 2  # removed in 4.0; acts as RTL
FS_GCS_ENABLED_ALWAYS_SMARTRTL_OR_RTL = 3
FS_GCS_ENABLED_ALWAYS_SMARTRTL_OR_LAND = 4
FS_GCS_ENABLED_ALWAYS_LAND = 5
FS_GCS_ENABLED_AUTO_RTL_OR_RTL = 6
FS_GCS_ENABLED_BRAKE_OR_LAND = 7

# FS_OPTIONS bits (Copter::FailsafeOption, ArduCopter/Copter.h); default 16.
FS_OPT_GCS_CONTINUE_IF_AUTO = 1 << 1
FS_OPT_CONTINUE_IF_LANDING = 1 << 3
FS_OPT_GCS_CONTINUE_IF_PILOT_CONTROL = 1 << 4

AC_CHECK_PERIOD_S = 1.0 / 3.0  # Copter::three_hz_loop
LAND_WITH_DELAY_S = 4.0  # LAND_WITH_DELAY_MS (ArduCopter/config.h): a failsafe LAND hovers first

# PX4 failsafe actions (FailsafeBase::Action), by the emulator's names.
HOLD = "hold"
RTL = "rtl"
LAND = "land"
DISARM = "disarm"
TERMINATE = "terminate"
_ACTION_WORDS = {HOLD: "Hold", RTL: "Return", LAND: "Land", DISARM: "Disarm", TERMINATE: "Terminate"}

# NAV_DLL_ACT (commander_params.c; Failsafe::fromNavDllOrRclActParam): 0 disabled, 4 undefined.
NAV_DLL_ACTIONS = {1: HOLD, 2: RTL, 3: LAND, 5: TERMINATE, 6: DISARM}
# COM_OBL_RC_ACT (commander_params.c; Failsafe::fromOffboardLossActParam). 0-2 fall back to a
# manual mode (Position, Altitude, Stabilized); the emulator has no RC and holds instead.
COM_OBL_ACTIONS = {0: HOLD, 1: HOLD, 2: HOLD, 3: RTL, 4: LAND, 5: HOLD, 6: TERMINATE, 7: DISARM}
# COM_DLL_EXCEPT bits (Failsafe::LinkLossExceptionBits)
DLL_EXCEPT_AUTO_MODES = 1 << 1
DLL_EXCEPT_OFFBOARD = 1 << 2

PX4_HEARTBEAT_TIMEOUT_S = 2.5  # telemetry_status_s::HEARTBEAT_TIMEOUT_US
PX4_MIN_DELAY_S = 0.1  # COM_FAIL_ACT_T at or below this: no Hold delay (FailsafeBase::checkFailsafe)


class FailsafeHost(Protocol):
    """What a failsafe reads from and does to its vehicle (sitl.autopilot.Autopilot)."""

    t_s: float
    armed: bool
    mode: int
    params: ParamTable

    def statustext(self, text: str, severity: int = MAV_SEVERITY_INFO) -> None: ...

    def on_ground(self) -> bool:
        """Armed and landed (ArduCopter's ap.land_complete)."""
        ...

    def is_landing(self) -> bool:
        """In a landing descent (ArduCopter's Mode::is_landing: LAND, RTL's final stage)."""
        ...

    def offboard_signal_age_s(self) -> float | None:
        """Seconds since the last setpoint while in OFFBOARD, None when not in OFFBOARD."""
        ...

    def failsafe_mode(self, mode: int) -> None:
        """Enter ``mode`` for a failsafe (already in it: nothing restarts)."""
        ...

    def failsafe_land_with_pause(self, pause_s: float) -> None:
        """LAND, hovering ``pause_s`` after entering LAND before the descent starts."""
        ...

    def failsafe_disarm(self) -> None:
        """Motors off now, wherever the vehicle is."""
        ...


class LinkFailsafe:
    """Base: what the autopilot asks of a flavour's failsafes."""

    def heartbeat(self, t_s: float, src_sysid: int, mav_type: int, params: ParamTable) -> None:
        """A HEARTBEAT from a client arrived at ``t_s``."""

    def update(self, host: FailsafeHost) -> None:
        """Once per navigation tick, armed or not."""

    def user_mode_change(self) -> None:
        """A client asked for a mode (or a command that picks one)."""

    def active(self, host: FailsafeHost) -> bool:
        """A failsafe is in force now (HEARTBEAT system_status MAV_STATE_CRITICAL)."""
        return False

    def prearm_failures(self, params: ParamTable) -> list[str]:
        """Arming checks this failsafe fails now, in the flavour's words."""
        return []


class ArduCopterGcsFailsafe(LinkFailsafe):
    """ArduCopter's ground-station failsafe (FS_GCS_ENABLE, FS_GCS_TIMEOUT, FS_OPTIONS, MAV_GCS_SYSID).

    Like ArduCopter it latches ``failsafe.gcs`` whenever FS_GCS_ENABLE is set and the GCS has
    been silent for FS_GCS_TIMEOUT, armed or not (disarmed it only says "GCS Failsafe" and
    then refuses to arm: "GCS failsafe on"), and acts once per loss, on the edge.
    """

    def __init__(self) -> None:
        self.last_seen_s: float | None = None  # GCS::sysid_mygcs_last_seen_time_ms (None = never)
        self.latched = False  # Copter::failsafe.gcs
        self._next_check_s = 0.0

    def heartbeat(self, t_s: float, src_sysid: int, mav_type: int, params: ParamTable) -> None:
        # GCS_MAVLINK::handle_heartbeat: any HEARTBEAT from MAV_GCS_SYSID, whatever its type.
        if src_sysid == int(params["MAV_GCS_SYSID"]) & 0xFF:
            self.last_seen_s = t_s

    def update(self, host: FailsafeHost) -> None:
        if host.t_s + 1e-9 < self._next_check_s:
            return
        self._next_check_s = (math.floor(host.t_s / AC_CHECK_PERIOD_S + 1e-6) + 1) * AC_CHECK_PERIOD_S
        p = host.params
        if p["FS_GCS_ENABLE"] == FS_GCS_DISABLED or self.last_seen_s is None:
            return  # disabled (a latched failsafe stays latched), or no GCS ever seen
        since_s = host.t_s - self.last_seen_s
        timeout_s = max(p["FS_GCS_TIMEOUT"], 0.0)
        if since_s < timeout_s and self.latched:
            self.latched = False
            host.statustext("GCS Failsafe Cleared", MAV_SEVERITY_WARNING)  # the mode stays
        elif since_s > timeout_s and not self.latched:
            self.latched = True
            self._on_event(host)

    def _on_event(self, host: FailsafeHost) -> None:
        """Copter::failsafe_gcs_on_event: pick the action, or a reason not to act, and say it."""
        p = host.params
        setting = int(p["FS_GCS_ENABLE"])
        action = {
            FS_GCS_DISABLED: None,
            FS_GCS_ENABLED_ALWAYS_RTL: "rtl",
            FS_GCS_ENABLED_CONTINUE_MISSION: "rtl",
            FS_GCS_ENABLED_ALWAYS_SMARTRTL_OR_RTL: "smartrtl",
            FS_GCS_ENABLED_ALWAYS_SMARTRTL_OR_LAND: "smartrtl_land",
            FS_GCS_ENABLED_ALWAYS_LAND: "land",
            FS_GCS_ENABLED_AUTO_RTL_OR_RTL: "auto_do_land_start",
            FS_GCS_ENABLED_BRAKE_OR_LAND: "brake_land",
        }.get(setting, "rtl")  # an invalid value falls back to RTL
        options = int(p["FS_OPTIONS"])

        def announce(what: str | None = None) -> None:  # Copter::announce_failsafe
            host.statustext(
                "GCS Failsafe" if what is None else f"GCS Failsafe - {what}", MAV_SEVERITY_WARNING
            )

        if not host.armed:
            action = None
            announce()
        elif host.on_ground():  # Copter::should_disarm_on_failsafe: landed
            host.failsafe_disarm()
            action = None
            announce("Disarming")
        elif host.is_landing() and options & FS_OPT_CONTINUE_IF_LANDING:
            announce("Continuing Landing")
            action = "land"
        elif host.mode == AC_AUTO and options & FS_OPT_GCS_CONTINUE_IF_AUTO:
            announce("Continuing Auto Mode")
            action = None
        elif options & FS_OPT_GCS_CONTINUE_IF_PILOT_CONTROL and host.mode not in AC_AUTOPILOT_MODES:
            announce("Continuing Pilot Control")
            action = None
        else:
            announce()
        self._do_action(host, action)

    @staticmethod
    def _do_action(host: FailsafeHost, action: str | None) -> None:
        """Copter::do_failsafe_action. The emulator has no SmartRTL path and no mission, so those
        actions take ArduCopter's own fallbacks, with its texts (events.cpp)."""
        warn = MAV_SEVERITY_WARNING
        if action is None:
            return
        if action == "land":
            host.failsafe_land_with_pause(LAND_WITH_DELAY_S)
        elif action == "rtl":
            host.failsafe_mode(AC_RTL)
        elif action == "smartrtl":
            host.statustext("SmartRTL Unavailable, Trying RTL Mode", warn)
            host.failsafe_mode(AC_RTL)
        elif action == "smartrtl_land":
            host.statustext("SmartRTL Unavailable, Using Land Mode", warn)
            host.failsafe_land_with_pause(LAND_WITH_DELAY_S)
        elif action == "auto_do_land_start":
            # ModeAuto::return_path_or_jump_to_landing_sequence_auto_RTL with no mission
            host.statustext("Mode change to AUTO RTL failed: No return path or landing sequence found", warn)
            host.statustext("Trying RTL Mode", warn)
            host.failsafe_mode(AC_RTL)
        elif action == "brake_land":
            host.failsafe_mode(AC_BRAKE)

    def active(self, host: FailsafeHost) -> bool:
        # GCS_MAVLINK_Copter::vehicle_system_status: CRITICAL while any failsafe is set, armed or not.
        return self.latched

    def prearm_failures(self, params: ParamTable) -> list[str]:
        return ["GCS failsafe on"] if self.latched else []  # AP_Arming_Copter::gcs_failsafe_check


class Px4LinkFailsafes(LinkFailsafe):
    """PX4's GCS connection loss (NAV_DLL_ACT, COM_DL_LOSS_T, COM_DLL_EXCEPT, COM_FAIL_ACT_T)
    and offboard loss (COM_OF_LOSS_T, COM_OBL_RC_ACT).

    Each acts once per loss, on the edge; the mode it picked counts as a failsafe until a client
    changes mode or the vehicle disarms (ClearCondition::OnModeChangeOrDisarm). RTL and Land
    from a GCS loss first hold for COM_FAIL_ACT_T (a client's mode change cancels them).
    """

    def __init__(self, hold_mode: int, rtl_mode: int, land_mode: int, offboard_mode: int) -> None:
        self.modes = {HOLD: hold_mode, RTL: rtl_mode, LAND: land_mode}
        self.offboard_mode = offboard_mode
        self.last_gcs_heartbeat_s: float | None = None  # MavlinkReceiver::_heartbeat_type_gcs
        self.gcs_lost = True  # vehicle_status.gcs_connection_lost: true from boot
        self._link_seen_s: float | None = None  # Commander::_datalink_last_heartbeat_gcs
        self._dll_acted = False
        self._pending: tuple[str, float] | None = None  # (action, simulated s due) after the Hold
        self._action: str | None = None  # the failsafe action in force (FailsafeBase::_selected_action)
        self._action_mode: int | None = None  # the mode it chose

    def heartbeat(self, t_s: float, src_sysid: int, mav_type: int, params: ParamTable) -> None:
        if mav_type == MAV_TYPE_GCS:  # any system id: PX4 has no "my GCS" parameter
            self.last_gcs_heartbeat_s = t_s

    def user_mode_change(self) -> None:
        self._pending = None
        self._action = self._action_mode = None

    def active(self, host: FailsafeHost) -> bool:
        return host.armed and self._action_mode is not None and host.mode == self._action_mode

    def prearm_failures(self, params: ParamTable) -> list[str]:
        # rcAndDataLinkCheck.cpp: with NAV_DLL_ACT set, no arming without a GCS connection.
        return (
            ["Preflight Fail: No connection to the GCS"]
            if params["NAV_DLL_ACT"] > 0 and self.gcs_lost
            else []
        )

    def update(self, host: FailsafeHost) -> None:
        self._track_link(host)
        if not host.armed:
            self._pending = None  # arming or disarming removes every OnModeChangeOrDisarm action
            self._action = self._action_mode = None
            self._dll_acted = False
            return
        if self._action_mode is not None and host.mode != self._action_mode:
            self._action = self._action_mode = None  # the vehicle moved on: nothing in force
            self._pending = None
        self._offboard_loss(host)
        if not host.armed:
            return  # the offboard loss disarmed it (COM_OBL_RC_ACT 6, 7)
        self._gcs_loss(host)
        if self._pending is not None and host.t_s >= self._pending[1]:
            action, _ = self._pending
            self._pending = None
            host.statustext("Failsafe activated", MAV_SEVERITY_CRITICAL)
            self._execute(host, action)

    def _track_link(self, host: FailsafeHost) -> None:
        """Commander.cpp: the GCS link is up while the receiver's GCS heartbeat flag is set (a
        HEARTBEAT of type GCS in the last 2.5 s), lost COM_DL_LOSS_T after that flag last was."""
        t = host.t_s
        hb = self.last_gcs_heartbeat_s
        if hb is not None and t <= hb + PX4_HEARTBEAT_TIMEOUT_S:
            if self.gcs_lost:
                self.gcs_lost = False
                if self._link_seen_s is not None:  # not on the first connection
                    host.statustext("GCS connection regained", MAV_SEVERITY_INFO)
            self._link_seen_s = t
        elif (
            not self.gcs_lost
            and self._link_seen_s is not None
            and t - self._link_seen_s > host.params["COM_DL_LOSS_T"]
        ):
            self.gcs_lost = True
            host.statustext("Connection to ground station lost", MAV_SEVERITY_INFO)

    def _gcs_loss(self, host: FailsafeHost) -> None:
        """Failsafe::checkStateAndMode, GCS connection loss with NAV_DLL_ACT."""
        if not self.gcs_lost:
            self._dll_acted = False  # the condition cleared: the next loss acts again
            return
        p = host.params
        if self._dll_acted or p["NAV_DLL_ACT"] == 0:
            return
        mode = host.mode
        auto_modes = {self.modes[HOLD], self.modes[RTL], self.modes[LAND]}
        except_bits = int(p["COM_DLL_EXCEPT"])
        if (
            mode == self.modes[LAND]  # dll_loss_ignored_land
            or (except_bits & DLL_EXCEPT_AUTO_MODES and mode in auto_modes)
            or (except_bits & DLL_EXCEPT_OFFBOARD and mode == self.offboard_mode)
        ):
            return
        action = NAV_DLL_ACTIONS.get(int(p["NAV_DLL_ACT"]))
        self._dll_acted = True
        if action is not None:
            self._trigger(host, action, delayable=True)

    def _offboard_loss(self, host: FailsafeHost) -> None:
        """Failsafe::checkModeFallback: OFFBOARD without a setpoint for COM_OF_LOSS_T."""
        age = host.offboard_signal_age_s()
        if age is None or age <= host.params["COM_OF_LOSS_T"]:
            return
        action = COM_OBL_ACTIONS.get(int(host.params["COM_OBL_RC_ACT"]), HOLD)
        # PX4 says this as an event ("Failsafe activated: switching to {action}" with the health
        # message "No offboard signal"), which the emulator cannot send: it renders it as text.
        host.statustext(
            f"Failsafe: no offboard signal, switching to {_ACTION_WORDS[action]}", MAV_SEVERITY_WARNING
        )
        self._trigger(host, action, delayable=False)  # a mode fallback is never delayed

    def _trigger(self, host: FailsafeHost, action: str, delayable: bool) -> None:
        """FailsafeBase::getSelectedAction and notifyUser for a new action: the text first, then
        the mode (PX4 notifies before the navigation state follows)."""
        mode = host.mode
        if action == RTL and mode in (self.modes[RTL], self.modes[LAND]):
            return  # "If already landing / in RTL, do not go into RTL": a warning, no text
        if action == self._action and mode == self._action_mode:
            return  # no worse than the action in force: nothing to notify
        delay_s = host.params["COM_FAIL_ACT_T"]
        already_beyond_hold = self._action in (RTL, LAND)  # clearDelayIfNeeded
        if delayable and action in (RTL, LAND) and delay_s > PX4_MIN_DELAY_S and not already_beyond_hold:
            if self._action != HOLD:  # notifyUser only when the action gets worse than before
                text = f"Failsafe activated: entering Hold for {int(delay_s + 0.5)} seconds"
                host.statustext(text, MAV_SEVERITY_CRITICAL)
            self._execute(host, HOLD)
            self._pending = (action, host.t_s + delay_s)
            return
        self._pending = None
        host.statustext("Failsafe activated", MAV_SEVERITY_CRITICAL)
        self._execute(host, action)

    def _execute(self, host: FailsafeHost, action: str) -> None:
        if action in (DISARM, TERMINATE):
            host.failsafe_disarm()
            self._action = self._action_mode = None
            return
        mode = self.modes[action]
        host.failsafe_mode(mode)
        self._action, self._action_mode = action, mode


def make_failsafes(flavour) -> LinkFailsafe:
    """The link-loss failsafes of ``flavour`` (a sitl.flavours.Flavour)."""
    if flavour.name == "ardupilot":
        return ArduCopterGcsFailsafe()
    if flavour.name == "px4":
        return Px4LinkFailsafes(flavour.hold_mode, flavour.rtl_mode, flavour.land_mode, flavour.guided_mode)
    return LinkFailsafe()
