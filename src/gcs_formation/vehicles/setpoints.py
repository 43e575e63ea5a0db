"""SET_POSITION_TARGET_LOCAL_NED as data: type masks, one setpoint, and PX4's offboard climb.

Frames: the vehicle's own LOCAL_NED (x north, y east, z down, m; origin its EKF origin), as the
autopilot reads MAV_FRAME_LOCAL_NED. Times are the vehicle's clock (``Vehicle.vehicle_time_s``,
simulated seconds when an emulator runs sped up). Pure: nothing here sends or awaits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from gcs_formation.frames import swap_enu_ned

Vec3 = tuple[float, float, float]
ZERO3: Vec3 = (0.0, 0.0, 0.0)

# type_mask bits (POSITION_TARGET_TYPEMASK): a set bit means "ignore this field".
IGNORE_POS = 0b111
IGNORE_VEL = 0b111 << 3
IGNORE_ACC = 0b111 << 6
IGNORE_YAW = 1024
IGNORE_YAW_RATE = 2048
MASK_VELOCITY = IGNORE_POS | IGNORE_ACC | IGNORE_YAW | IGNORE_YAW_RATE  # 3527
MASK_VELOCITY_ACCEL = IGNORE_POS | IGNORE_YAW | IGNORE_YAW_RATE  # 3079
MASK_POSITION_VELOCITY = IGNORE_ACC | IGNORE_YAW | IGNORE_YAW_RATE  # 3520
MASK_POSITION = IGNORE_VEL | IGNORE_ACC | IGNORE_YAW | IGNORE_YAW_RATE  # 3576
MASK_POSITION_VELOCITY_ACCEL = IGNORE_YAW | IGNORE_YAW_RATE  # 3072: a trajectory point


@dataclass(frozen=True, slots=True)
class Setpoint:
    """One SET_POSITION_TARGET_LOCAL_NED's contents: which fields count, m, m/s, m/s^2 NED."""

    type_mask: int
    position_ned_m: Vec3 = ZERO3
    velocity_ned_mps: Vec3 = ZERO3
    accel_ned_mps2: Vec3 = ZERO3


ZERO_VELOCITY = Setpoint(MASK_VELOCITY)


@dataclass(frozen=True)
class OffboardClimb:
    """A vertical climb by ``up_m`` from ``start_ned_m`` starting at vehicle time ``t0_s``.

    For ``duration_s`` the vehicle is sent trajectory points (position + velocity + acceleration,
    type_mask 3072, straight above the start) along a quintic "smoothstep"
    ``up(s) = up_m (10 s^3 - 15 s^4 + 6 s^5)``, s = (t - t0) / T: speed and acceleration start
    and end at zero, the peak speed is ``peak_speed_m_s`` (T = 1.875 up_m / peak), the peak
    acceleration 5.77 up_m / T^2 (1.85 m/s^2 for 2 m at 1.5 m/s). Then a position target (3576)
    at ``start + up`` holds it there. The autopilot gets a feasible reference with its own
    derivatives, so nothing is left for its shaping to overshoot: on the bundled PX4 emulator
    the climb peaks 1 mm above 2 m, where one position step of the whole climb peaked 8.5 cm
    above, and velocity + acceleration alone (no position) lagged 13 cm at the end.

    ``lead_s``: each target is the profile at t + lead, half the send period, so that a target
    held for one period is the profile's average over it.
    """

    start_ned_m: Vec3
    up_m: float
    t0_s: float
    peak_speed_m_s: float = 1.5  # PX4's own take-off speed, MPC_TKO_SPEED's default
    lead_s: float = 0.05

    @property
    def duration_s(self) -> float:
        return 1.875 * max(self.up_m, 0.0) / self.peak_speed_m_s

    @property
    def target_ned_m(self) -> Vec3:
        n, e, d = self.start_ned_m
        return (n, e, d + swap_enu_ned(0.0, 0.0, self.up_m)[2])

    def profile(self, t_s: float) -> tuple[float, float, float]:
        """(height climbed m, climb speed m/s, climb acceleration m/s^2) at vehicle time ``t_s``."""
        T = self.duration_s
        if T <= 0.0:
            return (self.up_m, 0.0, 0.0)
        s = min(max((t_s - self.t0_s) / T, 0.0), 1.0)
        h = self.up_m
        return (
            h * s**3 * (10.0 - 15.0 * s + 6.0 * s * s),
            h / T * 30.0 * s * s * (1.0 - s) ** 2,
            h / T**2 * 60.0 * s * (1.0 - s) * (1.0 - 2.0 * s),
        )

    def done(self, t_s: float) -> bool:
        return t_s - self.t0_s >= self.duration_s

    def setpoint(self, t_s: float) -> Setpoint:
        """What to send at vehicle time ``t_s``: the profile's point, then the position hold once
        it is over."""
        t = t_s + self.lead_s
        if self.done(t) or not math.isfinite(t):
            return Setpoint(MASK_POSITION, position_ned_m=self.target_ned_m)
        h, v_up, a_up = self.profile(t)
        n, e, d = self.start_ned_m
        up = swap_enu_ned(0.0, 0.0, h)  # ENU "up" vectors in the vehicle's NED (z down)
        return Setpoint(
            MASK_POSITION_VELOCITY_ACCEL,
            (n, e, d + up[2]),
            swap_enu_ned(0.0, 0.0, v_up),
            swap_enu_ned(0.0, 0.0, a_up),
        )
