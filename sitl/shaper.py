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
        p, v, a = self.p, self.v, self.a
        # The square-root braking curves use part of the acceleration limit: the rest is margin for
        # the velocity lag (tau), so a position target is reached without overshoot. (Helpers and
        # min/max inlined: this runs for every vehicle at 25 Hz; the arithmetic is theirs.)
        acc_xy_max, acc_z_max = lim.accel_xy_m_s2, lim.accel_z_m_s2
        up = lim.speed_up_m_s if speed_up_m_s is None else min(speed_up_m_s, lim.speed_up_m_s)
        down = -lim.speed_down_m_s
        smax = lim.speed_xy_m_s
        # Horizontal velocity target (position loop first if asked).
        vx, vy = vel_xy
        if pos_xy is not None:
            ex, ey = pos_xy[0] - p[0], pos_xy[1] - p[1]
            d = math.hypot(ex, ey)
            if d > 1e-9:
                sc = sqrt_controller(d, lim.kp_xy_1_s, BRAKE_FRACTION * acc_xy_max) / d
                vx, vy = vx + sc * ex, vy + sc * ey
        n = math.hypot(vx, vy)
        if n > smax > 0.0:  # _clip_norm2
            sc = smax / n
            vx, vy = vx * sc, vy * sc
        tau = lim.accel_xy_m_s2 / lim.jerk_xy_m_s3  # lim.tau_xy_s, inlined
        tau = 0.02 if tau < 0.02 else tau  # max(tau, 0.02), as the builtin picks
        ax = acc_xy[0] + (vx - v[0]) / tau
        ay = acc_xy[1] + (vy - v[1]) / tau
        n = math.hypot(ax, ay)
        if n > acc_xy_max > 0.0:
            sc = acc_xy_max / n
            ax, ay = ax * sc, ay * sc
        dax, day = ax - a[0], ay - a[1]
        jmax = lim.jerk_xy_m_s3 * dt_s
        n = math.hypot(dax, day)
        if n > jmax > 0.0:
            sc = jmax / n
            dax, day = dax * sc, day * sc
        a[0] += dax
        a[1] += day
        # Vertical.
        vz = vel_z
        if pos_z is not None:
            vz += sqrt_controller(pos_z - p[2], lim.kp_z_1_s, BRAKE_FRACTION * acc_z_max)
        vz = down if down > vz else vz  # min(max(vz, down), up), as the builtins pick
        vz = up if up < vz else vz
        tau = lim.accel_z_m_s2 / lim.jerk_z_m_s3  # lim.tau_z_s, inlined
        az = acc_z + (vz - v[2]) / (0.02 if tau < 0.02 else tau)
        az = -acc_z_max if -acc_z_max > az else az
        az = acc_z_max if acc_z_max < az else az
        jz = lim.jerk_z_m_s3 * dt_s
        daz = az - a[2]
        daz = -jz if -jz > daz else daz
        a[2] += jz if jz < daz else daz
        # Integrate; the speed clip keeps the reference within what the airframe may fly.
        v0, v1, v2 = v
        nvx, nvy = v0 + a[0] * dt_s, v1 + a[1] * dt_s
        n = math.hypot(nvx, nvy)
        if n > smax > 0.0:
            sc = smax / n
            nvx, nvy = nvx * sc, nvy * sc
        nvz = v2 + a[2] * dt_s
        nvz = down if down > nvz else nvz
        top = v2 if v2 > up else up  # max(up, v2)
        nvz = top if top < nvz else nvz
        p[0] += 0.5 * (v0 + nvx) * dt_s
        p[1] += 0.5 * (v1 + nvy) * dt_s
        p[2] += 0.5 * (v2 + nvz) * dt_s
        self.v = [nvx, nvy, nvz]

    def step_yaw(self, dt_s: float, yaw_target_enu_rad: float | None, yaw_rate_target_rad_s: float) -> None:
        """Advance the yaw reference toward a heading (or at a rate), rate and accel limited."""
        lim = self.limits
        rate = yaw_rate_target_rad_s
        if yaw_target_enu_rad is not None:
            err = wrap_pi(yaw_target_enu_rad - self.yaw)
            rate = sqrt_controller(err, 2.0, lim.yaw_accel_rad_s2)
        rmax = lim.yaw_rate_rad_s
        rate = -rmax if -rmax > rate else rate  # min(max(rate, -rmax), rmax), as the builtins pick
        rate = rmax if rmax < rate else rate
        step = lim.yaw_accel_rad_s2 * dt_s
        d = rate - self.yaw_rate
        d = -step if -step > d else d
        self.yaw_rate += step if step < d else d
        self.yaw = wrap_pi(self.yaw + self.yaw_rate * dt_s)
