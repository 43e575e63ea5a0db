"""Reference shaping between a MAVLink target and the onboard tracking controller.

A real autopilot does not hand a raw target to its attitude loops: ArduCopter's position
controller (and PX4's trajectory generator) turns a position or velocity target into a smooth
kinematic reference under speed, acceleration and jerk limits. The paper's tracking controller
(SPEC §5) is dead-beat: a jump in its desired velocity asks for ``dv/To`` of acceleration in one
sample, so its references must be C1 or better. This module produces those references.

Per axis group (horizontal xy, vertical z), ENU, m, m/s, m/s^2:

* velocity target ``v_t`` with optional acceleration feed-forward ``a_t``:
  ``a_des = a_t + (v_t - v_r) / tau``, clipped to the acceleration limit, then ``a_r`` moves
  toward ``a_des`` no faster than the jerk limit; ``v_r`` (clipped to the speed limits) and
  ``p_r`` integrate. ``tau`` is ArduCopter's velocity time constant ``WPNAV_ACCEL / PSC_JERK_XY``
  (0.5 s by default): the lag a velocity-only target shows. An acceleration feed-forward that
  matches the target's derivative leaves nothing to correct, as measured on ArduCopter
  (MAVLINK.md).
* position target ``p_t`` (+ ``v_t``, ``a_t`` feed-forward): a square-root controller on
  ``p_t - p_r`` gives the velocity target, so a long move decelerates within the acceleration
  limit instead of overshooting.

Everything is forward-Euler at the controller period, scalar math (3-vectors as lists).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sitl.frames import wrap_pi

BRAKE_FRACTION = 0.5


@dataclass
class ShaperLimits:
    """Limits of the reference (all positive): m/s, m/s^2, m/s^3, s, 1/s, rad/s, rad/s^2."""

    speed_xy_m_s: float = 10.0
    speed_up_m_s: float = 2.5
    speed_down_m_s: float = 1.5
    accel_xy_m_s2: float = 2.5
    accel_z_m_s2: float = 2.5
    jerk_xy_m_s3: float = 5.0
    jerk_z_m_s3: float = 5.0
    kp_xy_1_s: float = 1.0
    kp_z_1_s: float = 1.0
    yaw_rate_rad_s: float = math.radians(90.0)
    yaw_accel_rad_s2: float = math.radians(180.0)

    @property
    def tau_xy_s(self) -> float:
        """Velocity time constant, horizontal: accel / jerk (ArduCopter's shaping), s."""
        return max(self.accel_xy_m_s2 / self.jerk_xy_m_s3, 0.02)

    @property
    def tau_z_s(self) -> float:
        """Velocity time constant, vertical, s."""
        return max(self.accel_z_m_s2 / self.jerk_z_m_s3, 0.02)


def sqrt_controller(error: float, kp: float, accel: float) -> float:
    """Velocity (m/s) that closes a position error (m): linear near zero, sqrt(2 a d) far away.

    ArduPilot's ``sqrt_controller``: the linear part ``kp e`` joins the constant-deceleration
    curve where their slopes match, at ``|e| = accel / kp^2``.
    """
    if kp <= 0.0:
        return math.copysign(math.sqrt(2.0 * accel * abs(error)), error)
    linear_dist = accel / (kp * kp)
    if abs(error) <= linear_dist:
        return kp * error
    return math.copysign(math.sqrt(2.0 * accel * (abs(error) - linear_dist / 2.0)), error)


def _clip_norm2(x: float, y: float, limit: float) -> tuple[float, float]:
    n = math.hypot(x, y)
    if n > limit > 0.0:
        s = limit / n
        return x * s, y * s
    return x, y


class ReferenceShaper:
    """Smooth kinematic reference (ENU position, velocity, acceleration, yaw) for the controller."""

    def __init__(self, limits: ShaperLimits) -> None:
        self.limits = limits
        self.p = [0.0, 0.0, 0.0]
        self.v = [0.0, 0.0, 0.0]
        self.a = [0.0, 0.0, 0.0]
        self.yaw = 0.0
        self.yaw_rate = 0.0

    def reset(self, pos_enu, vel_enu, yaw_enu_rad: float) -> None:
        """Start the reference at the vehicle's measured state, zero acceleration."""
        self.p = [float(pos_enu[0]), float(pos_enu[1]), float(pos_enu[2])]
        self.v = [float(vel_enu[0]), float(vel_enu[1]), float(vel_enu[2])]
        self.a = [0.0, 0.0, 0.0]
        self.yaw = float(yaw_enu_rad)
        self.yaw_rate = 0.0

    def reset_position(self, pos_enu) -> None:
        """Move the position reference to the vehicle (velocity, acceleration kept: stays C1)."""
        self.p = [float(pos_enu[0]), float(pos_enu[1]), float(pos_enu[2])]

    def speed(self) -> float:
        """Norm of the reference velocity, m/s."""
        return math.sqrt(self.v[0] ** 2 + self.v[1] ** 2 + self.v[2] ** 2)

    def step(
        self,
        dt_s: float,
        pos_xy: tuple[float, float] | None,
        vel_xy: tuple[float, float],
        acc_xy: tuple[float, float],
        pos_z: float | None,
        vel_z: float,
        acc_z: float,
        speed_up_m_s: float | None = None,
    ) -> None:
        """Advance one period; position targets None mean velocity tracking on that axis group.

        ``speed_up_m_s`` lowers the climb-speed limit for this step (take-off climbs slower).
        """
        lim = self.limits
        # The square-root braking curves use part of the acceleration limit: the rest is margin
        # for the velocity lag (tau), so a position target is reached without overshoot.
        brake_xy, brake_z = BRAKE_FRACTION * lim.accel_xy_m_s2, BRAKE_FRACTION * lim.accel_z_m_s2
        up = lim.speed_up_m_s if speed_up_m_s is None else min(speed_up_m_s, lim.speed_up_m_s)
        # Horizontal velocity target (position loop first if asked).
        vx, vy = vel_xy
        if pos_xy is not None:
            ex, ey = pos_xy[0] - self.p[0], pos_xy[1] - self.p[1]
            d = math.hypot(ex, ey)
            if d > 1e-9:
                s = sqrt_controller(d, lim.kp_xy_1_s, brake_xy) / d
                vx, vy = vx + s * ex, vy + s * ey
        vx, vy = _clip_norm2(vx, vy, lim.speed_xy_m_s)
        tau = lim.tau_xy_s
        ax = acc_xy[0] + (vx - self.v[0]) / tau
        ay = acc_xy[1] + (vy - self.v[1]) / tau
        ax, ay = _clip_norm2(ax, ay, lim.accel_xy_m_s2)
        dax, day = _clip_norm2(ax - self.a[0], ay - self.a[1], lim.jerk_xy_m_s3 * dt_s)
        self.a[0] += dax
        self.a[1] += day
        # Vertical.
        vz = vel_z
        if pos_z is not None:
            vz += sqrt_controller(pos_z - self.p[2], lim.kp_z_1_s, brake_z)
        vz = min(max(vz, -lim.speed_down_m_s), up)
        az = acc_z + (vz - self.v[2]) / lim.tau_z_s
        az = min(max(az, -lim.accel_z_m_s2), lim.accel_z_m_s2)
        jz = lim.jerk_z_m_s3 * dt_s
        self.a[2] += min(max(az - self.a[2], -jz), jz)
        # Integrate; the speed clip keeps the reference within what the airframe may fly.
        nvx, nvy = self.v[0] + self.a[0] * dt_s, self.v[1] + self.a[1] * dt_s
        nvx, nvy = _clip_norm2(nvx, nvy, lim.speed_xy_m_s)
        nvz = min(max(self.v[2] + self.a[2] * dt_s, -lim.speed_down_m_s), max(up, self.v[2]))
        self.p[0] += 0.5 * (self.v[0] + nvx) * dt_s
        self.p[1] += 0.5 * (self.v[1] + nvy) * dt_s
        self.p[2] += 0.5 * (self.v[2] + nvz) * dt_s
        self.v = [nvx, nvy, nvz]

    def step_yaw(self, dt_s: float, yaw_target_enu_rad: float | None, yaw_rate_target_rad_s: float) -> None:
        """Advance the yaw reference toward a heading (or at a rate), rate and accel limited."""
        lim = self.limits
        rate = yaw_rate_target_rad_s
        if yaw_target_enu_rad is not None:
            err = wrap_pi(yaw_target_enu_rad - self.yaw)
            rate = sqrt_controller(err, 2.0, lim.yaw_accel_rad_s2)
        rate = min(max(rate, -lim.yaw_rate_rad_s), lim.yaw_rate_rad_s)
        step = lim.yaw_accel_rad_s2 * dt_s
        self.yaw_rate += min(max(rate - self.yaw_rate, -step), step)
        self.yaw = wrap_pi(self.yaw + self.yaw_rate * dt_s)
