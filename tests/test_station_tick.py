"""One tick as data (pure): what the station sends for given positions and mission time."""

from __future__ import annotations

import dataclasses
import io
import math
from pathlib import Path

import numpy as np
import pytest
from test_fly_helpers import PAPER

from gcs_formation.errors import UserError
from gcs_formation.formation import NullSpaceController, direct, inverse, wrap_angle
from gcs_formation.mission import load_mission
from gcs_formation.station.flight import FLIGHT_SPEED_CAP_M_S, check_rate, flight_speed_limit
from gcs_formation.station.tick import FormationTick

MISSION = load_mission(PAPER)


def on_reference(t: float, offset=(0.0, 0.0, 0.0)) -> np.ndarray:
    """The positions of the (floored) reference formation at t, shifted by ``offset`` (m)."""
    q = np.array(MISSION.reference(t, min_altitude_m=MISSION.min_altitude_m).q_d)
    return inverse(q) + np.tile(offset, 3)


def test_without_lookahead_the_command_is_eq21_saturated_plus_the_centroid_acceleration():
    tick = FormationTick(MISSION, max_speed_m_s=3.0)
    x = on_reference(7.3, (0.2, -0.1, 0.05))
    out = tick.compute(7.3, x)
    ref = MISSION.reference(7.3, min_altitude_m=1.0)
    ctrl = NullSpaceController(MISSION.lambda1, MISSION.lambda2, 3.0).step(x, ref.q_d, ref.qdot_d)
    assert np.allclose(out.command.velocity_enu.reshape(9), ctrl.xdot_d)
    assert (
        np.allclose(out.command.accel_enu, ref.qddot_d[0:3]) and np.linalg.norm(out.command.accel_enu) > 0.1
    )
    assert np.allclose(out.q, ctrl.q) and np.allclose(out.error, ctrl.error)
    assert np.allclose(out.reference.q_d, ref.q_d)


def test_a_saturated_command_scales_the_acceleration_feedforward_with_the_velocity():
    tick = FormationTick(MISSION, max_speed_m_s=0.5)  # the figure-eight needs up to 2.2 m/s
    x = on_reference(7.3)
    out = tick.compute(7.3, x)
    ref = MISSION.reference(7.3, min_altitude_m=1.0)
    free = NullSpaceController(MISSION.lambda1, MISSION.lambda2).step(x, ref.q_d, ref.qdot_d)
    k = 0.5 / max(np.linalg.norm(free.xdot_d.reshape(3, 3), axis=1))
    assert out.command.control.saturated and out.command.control.speed_scale == pytest.approx(k)
    assert np.allclose(out.command.accel_enu, k * np.array(ref.qddot_d[0:3]))


def test_the_acceleration_feedforward_is_capped_at_the_missions_limit():
    capped = dataclasses.replace(MISSION, flight_max_accel_m_s2=0.2)
    a = FormationTick(capped, max_speed_m_s=3.0).compute(7.3, on_reference(7.3)).command.accel_enu
    ref = MISSION.reference(7.3, min_altitude_m=1.0)
    assert np.linalg.norm(ref.qddot_d[0:3]) > 0.2
    assert np.linalg.norm(a) == pytest.approx(0.2) and np.allclose(
        a / 0.2, ref.qddot_d[0:3] / np.linalg.norm(ref.qddot_d[0:3])
    )


def test_on_the_reference_every_vehicle_moves_with_the_centroid_in_phase_a():
    tick = FormationTick(MISSION, max_speed_m_s=3.0)
    out = tick.compute(2.0, on_reference(2.0))
    ref = MISSION.reference(2.0)
    for v in out.command.velocity_enu:
        assert np.allclose(v, ref.qdot_d[0:3], atol=1e-9)
    assert np.allclose(out.error, 0.0, atol=1e-9)


def test_the_lookahead_takes_the_reference_ahead_and_logs_the_present():
    tick = FormationTick(MISSION, max_speed_m_s=3.0)
    h = 0.1
    x_now = on_reference(4.95, (0.1, 0.0, 0.0))
    x_pred = on_reference(5.05, (0.1, 0.0, 0.0))
    out = tick.compute(4.95, x_now, x_pred, h)
    assert out.command.reference.phase_name == "B" and out.reference.phase_name == "A"
    assert out.command.reference.t_s == pytest.approx(5.05)
    ref_now = MISSION.reference(4.95, min_altitude_m=1.0)
    e = ref_now.q_d - direct(x_now)
    e[6:9] = wrap_angle(e[6:9])
    assert np.allclose(out.error, e) and np.allclose(out.q, direct(x_now))
    assert out.error[0] == pytest.approx(-0.1)


def test_the_lead_adds_lead_times_acceleration_and_the_clamp_caps_every_vehicle():
    plain = FormationTick(MISSION, max_speed_m_s=10.0).command(7.3, on_reference(7.3))
    lead = FormationTick(MISSION, lead_s=0.1, max_speed_m_s=10.0).command(7.3, on_reference(7.3))
    assert np.allclose(lead.velocity_enu, plain.velocity_enu + 0.1 * plain.accel_enu)
    far = FormationTick(MISSION, lead_s=0.1, max_speed_m_s=3.0).command(0.0, on_reference(0.0, (5.0, 0, 0)))
    speeds = np.linalg.norm(far.velocity_enu, axis=1)
    assert np.all(speeds <= 3.0 + 1e-9) and speeds.max() == pytest.approx(3.0)
    assert far.control.saturated


def test_phase_c_is_floored_at_min_altitude_with_no_feedforward():
    tick = FormationTick(MISSION, max_speed_m_s=3.0)
    ref = tick.reference(19.0)
    assert ref.q_d[2] == MISSION.min_altitude_m == 1.0
    cmd = tick.command(19.0, on_reference(19.0))
    assert np.allclose(cmd.accel_enu, 0.0) and np.allclose(cmd.velocity_enu, 0.0, atol=1e-9)
    v0, a0 = tick.hold()
    assert np.array_equal(v0, np.zeros((3, 3))) and np.array_equal(a0, np.zeros(3))
    assert FormationTick(MISSION, accel_feedforward=False).command(7.3, on_reference(7.3)).accel_enu is None


def _with_speeds(tmp_path, limits: str | None, flight: str | None):
    """paper.toml with its [limits] / [flight] max_speed_m_s replaced (None: removed)."""
    text = PAPER.read_text(encoding="utf-8")
    for old, new in (("max_speed_m_s = 10.0", limits), ("max_speed_m_s = 3.0", flight)):
        assert text.count(old) == 1
        text = text.replace(old, f"max_speed_m_s = {new}" if new is not None else "")
    path = tmp_path / "speeds.toml"
    path.write_text(text, encoding="utf-8")
    return load_mission(path)


def test_flight_speed_limit_comes_from_the_mission_flight_table_capped_by_limits(tmp_path):
    assert (MISSION.max_speed_m_s, MISSION.flight_max_speed_m_s) == (10.0, 3.0)  # paper.toml
    assert flight_speed_limit(MISSION) == (3.0, "mission [flight] max_speed_m_s")
    faster = _with_speeds(tmp_path, "10.0", "4.5")
    assert flight_speed_limit(faster) == (4.5, "mission [flight] max_speed_m_s")
    capped = _with_speeds(tmp_path, "2.0", "4.5")  # [limits] below [flight]: the smaller
    assert flight_speed_limit(capped) == (2.0, "mission [limits] max_speed_m_s")
    uncapped = _with_speeds(tmp_path, None, "12")
    assert flight_speed_limit(uncapped) == (12.0, "mission [flight] max_speed_m_s")


def test_without_a_flight_speed_the_station_default_3_m_s_stays_the_fallback(tmp_path):
    plain = _with_speeds(tmp_path, "10.0", None)
    assert plain.flight_max_speed_m_s is None
    assert FLIGHT_SPEED_CAP_M_S == 3.0
    assert flight_speed_limit(plain) == (3.0, "the station's default")
    slow = _with_speeds(tmp_path, "1.5", None)
    assert flight_speed_limit(slow) == (1.5, "mission [limits] max_speed_m_s")
    assert flight_speed_limit(_with_speeds(tmp_path, None, None)) == (3.0, "the station's default")


@pytest.mark.parametrize("override", [1.0, 3.5, 20.0])
def test_max_speed_on_the_command_line_overrides_both(tmp_path, override):
    assert flight_speed_limit(MISSION, override) == (override, "--max-speed")
    assert flight_speed_limit(_with_speeds(tmp_path, "2.0", "4.5"), override) == (override, "--max-speed")


def test_fly_options_resolve_to_the_flight_speed_limit():
    from types import SimpleNamespace

    from gcs_formation.mavlink import parse_connection_string
    from gcs_formation.station.flight import Station, config_from_args
    from gcs_formation.station.status import StatusLine

    def limit(max_speed):
        args = SimpleNamespace(rate=20.0, max_speed=max_speed, connect_timeout=None)
        eps = [parse_connection_string(f"udpin:127.0.0.1:{p}") for p in (1, 2, 3)]
        station = Station(MISSION, eps, Path("unused"), config_from_args(args), StatusLine(io.StringIO()))
        # Built, not run: nothing is opened or written until Station.run().
        return station.speed_limit_m_s, station.tick.max_speed_m_s, station.report.speed_limit_source

    assert limit(None) == (3.0, 3.0, "mission [flight] max_speed_m_s")
    assert limit(7.0) == (7.0, 7.0, "--max-speed")


@pytest.mark.parametrize("rate", [0.0, -5.0, math.nan, math.inf, 2.5, 250.0])
def test_check_rate_refuses_what_cannot_fly(rate):
    with pytest.raises(UserError):
        check_rate(MISSION, rate)
    check_rate(MISSION, 20.0)
    check_rate(MISSION, 2.6)
    with pytest.raises(ValueError):
        FormationTick(MISSION, lead_s=-0.1)
