"""The airframe the autopilot flies: eq. 40 physics (sitl.quadrotor) + SPEC §5 tracking controller
(sitl.tracking). The autopilot talks to this one adapter only.

ENU, z up, origin at the vehicle's home; m, m/s, rad. ``step(setpoint, dt_s)``: ``setpoint``
None means motors off (disarmed, or armed and idling on the ground); otherwise the tracking
controller turns it into the input ``w`` of eq. 40, one sample per control period To.
"""

from __future__ import annotations

import dataclasses
import math

from sitl.quadrotor import (
    Quadrotor,
    QuadrotorParams,
    attitude_and_rates_ned_frd,
    attitude_ned_frd,
    body_rates_frd,
)
from sitl.tracking import Setpoint, TrackingController, TrackingGains

__all__ = ["CONTROL_PERIOD_S", "Setpoint", "VehicleModel"]

CONTROL_PERIOD_S = TrackingGains().period_s  # To of the paper's tracking controller (SPEC §5)

# Tracking gains exposed as parameters: name -> TrackingGains field (per-sample contraction in (0, 1)).
GAIN_PARAMS = {
    "TRK_K_POS": "k_pos",
    "TRK_K_VEL": "k_vel",
    "TRK_K_ATT": "k_att",
    "TRK_K_RATE": "k_rate",
    "TRK_K_YAW": "k_yaw",
    "TRK_K_YAWRATE": "k_yawrate",
}


class VehicleModel:
    """One airframe: eq. 40 physics with ground contact, and its onboard tracking controller."""

    def __init__(
        self,
        params: QuadrotorParams | None = None,
        gains: TrackingGains | None = None,
        yaw0_enu_rad: float = math.pi / 2,
    ) -> None:
        """``yaw0_enu_rad``: initial heading, ENU (pi/2 = facing north, as a vehicle set down)."""
        self.params = params if params is not None else QuadrotorParams()
        self.gains = gains if gains is not None else TrackingGains()
        s0 = [0.0] * 12
        s0[10] = yaw0_enu_rad
        self.quad = Quadrotor(self.params, s0)
        self.controller = TrackingController(self.params, self.gains)
        self._engaged = False
        self.rejected_setpoints = 0
        self._fleet = None  # sitl.fleet.VectorFleet stepping this vehicle with others, if any
        self._slot = -1

    def step(self, setpoint: Setpoint | None, dt_s: float, fresh: bool = True) -> None:
        """Advance dt_s seconds (one control period); ``setpoint`` None = motors off.

        ``fresh``: the setpoint is new since the last step (else the controller keeps following
        the one it has, extrapolated along its velocity and acceleration).
        A vehicle in a ``sitl.fleet.VectorFleet`` is stepped by its fleet, not here.
        """
        if self._fleet is not None:
            raise RuntimeError("this vehicle is stepped by its VectorFleet (detach it first)")
        q = self.quad
        if setpoint is None:
            self._engaged = False
            q.step((0.0, 0.0, 0.0, 0.0), dt_s)
            return
        state = q._s  # read only, by the controller (not kept): no copy
        if not self._engaged:
            self.controller.reset(state)
            self._engaged = True
            fresh = True
        if fresh and not self.controller.set_setpoint(setpoint):
            self.rejected_setpoints += 1  # the previous setpoint stays; never integrate junk
        q.step(self.controller.update(state), dt_s)

    def set_param(self, field: str, value: float) -> None:
        """Change one QuadrotorParams or TrackingGains field (SI units, as those classes).

        ValueError if the airframe or the gains would be invalid (nothing changes then).
        """
        if field in {f.name for f in dataclasses.fields(TrackingGains)}:
            self.gains = dataclasses.replace(self.gains, **{field: value})
            self.controller.gains = self.gains
        else:
            self.params = dataclasses.replace(self.params, **{field: value})
            self.quad.params = self.params
            self.controller.params = self.params
        self.controller.reset()
        if self._fleet is not None:
            self._fleet.params_changed(self._slot)

    @property
    def state(self) -> list[float]:
        """The 12-value state itself (sitl.quadrotor's order; not a copy: read it, do not keep it)."""
        return self.quad._s

    @property
    def position_enu(self) -> tuple[float, float, float]:
        """m from home, ENU."""
        return self.quad.position_enu

    @property
    def velocity_enu(self) -> tuple[float, float, float]:
        """m/s, ENU."""
        return self.quad.velocity_enu

    @property
    def yaw_enu_rad(self) -> float:
        """Heading psi, from east, counter-clockwise, rad."""
        return self.quad.attitude[2]

    @property
    def landed(self) -> bool:
        """On the ground (set at touchdown, cleared a few cm after lift-off)."""
        return self.quad.landed

    def attitude_ned_frd(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) rad as MAVLink ATTITUDE wants them."""
        return attitude_ned_frd(self.quad.state)

    def body_rates_frd(self) -> tuple[float, float, float]:
        """(rollspeed, pitchspeed, yawspeed) rad/s, FRD body axes."""
        return body_rates_frd(self.quad.state)

    def attitude_and_rates_ned_frd(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """(attitude_ned_frd(), body_rates_frd()) with the attitude computed once."""
        return attitude_and_rates_ned_frd(self.quad.state)
