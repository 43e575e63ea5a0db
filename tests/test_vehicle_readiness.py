"""What a vehicle still lacks to fly, from its reports (vehicles/readiness.py), stage by stage
as ArduCopter SITL goes through them (../shared/MAVLINK.md) and for PX4."""

from __future__ import annotations

import dataclasses

from gcs_formation.vehicles.readiness import (
    EKF_CONST_POS_MODE,
    EKF_NEEDED,
    SENSOR_PREARM_CHECK,
    ReadinessFacts,
    is_prearm_text,
    missing,
)

READY = ReadinessFacts(
    gps_fix_type=6,
    lat_deg=-35.363261,
    lon_deg=149.16523,
    home=True,
    ekf_flags=EKF_NEEDED | 0x4 | 0x8 | 0x20 | 0x100,
    sensors_present=SENSOR_PREARM_CHECK | 0x20,
    sensors_health=SENSOR_PREARM_CHECK | 0x20,
)


def with_(**kw) -> ReadinessFacts:
    return dataclasses.replace(READY, **kw)


def test_a_vehicle_with_every_report_good_is_ready_in_both_flavours():
    assert missing(READY, "ardupilot") == []
    assert missing(READY, "px4") == []


def test_arducopter_before_its_gps_locks_lacks_everything_and_says_so():
    boot = ReadinessFacts(1, 0.0, 0.0, False, 0x0A5, SENSOR_PREARM_CHECK, 0)
    got = missing(boot, "ardupilot")
    assert [x.split(" (")[0] for x in got] == [
        "GPS fix",
        "position",
        "home",
        "EKF position estimate",
        "pre-arm checks",
    ]
    assert "fix type 1" in got[0] and "lat 0, lon 0" in got[1]
    assert "lack VELOCITY_HORIZ, POS_HORIZ_ABS, PRED_POS_HORIZ_ABS, not CONST_POS_MODE" in got[3]


def test_each_single_lack_is_reported_alone():
    assert missing(with_(gps_fix_type=2), "ardupilot") == ["GPS fix (fix type 2)"]
    assert missing(with_(gps_fix_type=None), "px4") == ["GPS fix (no GPS_RAW_INT yet)"]
    assert missing(with_(lat_deg=None, lon_deg=None), "px4") == ["position (no GLOBAL_POSITION_INT yet)"]
    assert missing(with_(lat_deg=float("nan")), "px4")[0].startswith("position (")
    assert missing(with_(home=False), "ardupilot") == ["home (no HOME_POSITION yet)"]
    assert missing(with_(sensors_health=0x20), "px4") == ["pre-arm checks (SYS_STATUS not healthy)"]
    assert missing(with_(sensors_present=None), "px4") == ["pre-arm checks (no SYS_STATUS yet)"]


def test_the_ekf_gates_only_ardupilot_and_constant_position_mode_is_not_ready():
    # "EKF3 IMU0 origin set" (~20 s): pre-arm healthy, but no absolute position yet
    early = with_(ekf_flags=0x1 | 0x2 | 0x4 | 0x20 | EKF_CONST_POS_MODE)
    (lack,) = missing(early, "ardupilot")
    assert lack.startswith("EKF position estimate (EKF_STATUS_REPORT flags 0x0a7")
    assert "lack POS_HORIZ_ABS, PRED_POS_HORIZ_ABS, not CONST_POS_MODE" in lack
    assert missing(with_(ekf_flags=READY.ekf_flags | EKF_CONST_POS_MODE), "ardupilot") != []
    assert missing(with_(ekf_flags=None), "px4") == []  # PX4 sends no EKF_STATUS_REPORT
    assert missing(with_(ekf_flags=None), "ardupilot") == ["EKF position estimate (no EKF_STATUS_REPORT yet)"]


def test_a_sys_status_without_the_prearm_bit_present_does_not_block():
    assert missing(with_(sensors_present=0x20, sensors_health=0x20), "ardupilot") == []


def test_prearm_texts_in_the_autopilots_own_words():
    assert is_prearm_text("PreArm: Need Position Estimate")
    assert is_prearm_text("Preflight Fail: No valid position estimate")
    assert not is_prearm_text("EKF3 IMU0 is using GPS")


def test_an_estimate_that_puts_a_grounded_vehicle_up_high_or_moving_is_not_steady():
    # PX4 SIH once passed its pre-arm checks with its altitude estimates 1.4-2.0 m up
    (lack,) = missing(with_(height_above_home_m=1.995, speed_m_s=0.1), "px4")
    assert lack == "a steady position estimate (on the ground at +2.00 m from home, 0.10 m/s)"
    assert missing(with_(height_above_home_m=0.1, speed_m_s=0.8), "px4")[0].startswith("a steady")
    # not asked of ArduPilot (its EKF flags gate arming; a real barometer may drift that much)
    assert missing(with_(height_above_home_m=0.9, speed_m_s=0.1), "ardupilot") == []
    assert missing(with_(height_above_home_m=-0.45, speed_m_s=0.3), "px4") == []
