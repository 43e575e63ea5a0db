"""PX4 SIH's offboard velocity response (``--px4-response sih``), as docs/notes-px4.md measured it.

PX4 SITL's SIH quadrotor has a strong linear drag, ``F = -SIH_KDV v`` (SIH_KDV 1.0 N/(m/s),
SIH_MASS 1.0 kg: ``k = KDV / MASS`` = 1 m/s^2 per m/s), and PX4's velocity controller does
not model it (PositionControl.cpp)::

    acc_sp = acc_ff + MPC_XY_VEL_P_ACC (v_sp - v) + MPC_XY_VEL_I_ACC int(v_sp - v) - MPC_XY_VEL_D_ACC dv/dt

(defaults 1.8, 0.4, 0.2; dv/dt low-passed at MPC_VELD_LP 5 Hz). The thrust follows acc_sp
with SIH's motor time constant (SIH_T_TAU 0.05 s) and the airframe accelerates by
``acc - k v``. A 2 m/s circle at 0.5 rad/s is then flown at ~0.67 of its amplitude ~0.3 s
late on velocity + acceleration setpoints, ~0.72 and ~0.8 s on velocity only, and at ~1.0,
~0.1 s late when the station feeds the drag forward (acceleration + k v) with
MPC_XY_VEL_P_ACC 4.

How the emulator uses it: the horizontal part of a velocity(-only) OFFBOARD setpoint goes
through this model first, and the paper's tracking controller (unchanged) is given the
model's velocity and acceleration as its setpoint, so the airframe moves as the SIH vehicle
would (plus the tracking controller's own small lag). Position setpoints, take-off, hold and
land keep the emulator's own shaping. The default, ``--px4-response paper``, does none of
this: the paper's dynamics and tracking controller alone.
"""

from __future__ import annotations

import math

from sitl.params import PARAM_REAL32, ParamSpec

RESPONSES = ("paper", "sih")
SUBSTEP_S = 0.01  # integration step of the model, s
MOTOR_TAU_S = 0.05  # SIH_T_TAU
VELD_LP_HZ = 5.0  # MPC_VELD_LP: low-pass of the D term's derivative

# PX4's parameters for the velocity loop (multicopter_position_control_gain_params.c) and SIH's
# airframe (sih_params.c): name, default, min, max, meaning. All floats, as in PX4.
VEL_P_ACC = ParamSpec("MPC_XY_VEL_P_ACC", 1.8, 1.2, 5.0, PARAM_REAL32, "horizontal velocity P gain, 1/s")
SIH_SPECS = (
    ParamSpec("MPC_XY_VEL_I_ACC", 0.4, 0.0, 60.0, PARAM_REAL32, "horizontal velocity I gain, 1/s^2"),
    ParamSpec("MPC_XY_VEL_D_ACC", 0.2, 0.1, 2.0, PARAM_REAL32, "horizontal velocity D gain"),
    ParamSpec("SIH_MASS", 1.0, 0.1, 50.0, PARAM_REAL32, "SIH vehicle mass, kg"),
    ParamSpec("SIH_KDV", 1.0, 0.0, 20.0, PARAM_REAL32, "SIH linear drag, N/(m/s)"),
)


class SihVelocityResponse:
    """PX4's horizontal velocity PID against SIH's drag, ENU x/y, for one vehicle."""

    def __init__(self) -> None:
        self.v = [0.0, 0.0]  # modelled velocity, m/s
        self.acc = [0.0, 0.0]  # thrust acceleration (after the motor lag), m/s^2
        self.vdot = [0.0, 0.0]  # low-passed dv/dt (the D term's input)
        self.integral = [0.0, 0.0]
        self.t_s = -math.inf  # simulated time of the last step

    def reset(self, vel_xy: tuple[float, float], k_drag: float) -> None:
        """Start from the vehicle's velocity, in steady flight (thrust balancing the drag)."""
        self.v = [float(vel_xy[0]), float(vel_xy[1])]
        self.acc = [k_drag * self.v[0], k_drag * self.v[1]]
        self.vdot = [0.0, 0.0]
        self.integral = [0.0, 0.0]

    def step(
        self,
        t_s: float,
        dt_s: float,
        vel_sp: tuple[float, float],
        acc_ff: tuple[float, float],
        vehicle_vel_xy: tuple[float, float],
        params,
    ) -> tuple[tuple[float, float], tuple[float, float]]:
        """Advance to ``t_s`` (``dt_s`` after the last step); returns (velocity, acceleration).

        A gap of more than 1.5 steps since the last call (a new OFFBOARD velocity phase)
        restarts the model at ``vehicle_vel_xy``. ``params`` maps PX4 names to values.
        """
        kp, ki, kd = params["MPC_XY_VEL_P_ACC"], params["MPC_XY_VEL_I_ACC"], params["MPC_XY_VEL_D_ACC"]
        k = params["SIH_KDV"] / params["SIH_MASS"]
        if not t_s - self.t_s <= 1.5 * dt_s:
            self.reset(vehicle_vel_xy, k)
        self.t_s = t_s
        n = max(1, round(dt_s / SUBSTEP_S))
        h = dt_s / n
        alpha = h * 2.0 * math.pi * VELD_LP_HZ
        alpha /= 1.0 + alpha
        lag = h / (MOTOR_TAU_S + h)
        dv = [0.0, 0.0]
        for _ in range(n):
            for i in (0, 1):
                e = vel_sp[i] - self.v[i]
                self.integral[i] += ki * e * h
                acc_sp = acc_ff[i] + kp * e + self.integral[i] - kd * self.vdot[i]
                self.acc[i] += (acc_sp - self.acc[i]) * lag
                dv[i] = self.acc[i] - k * self.v[i]
                self.v[i] += dv[i] * h
                self.vdot[i] += (dv[i] - self.vdot[i]) * alpha
        return (self.v[0], self.v[1]), (dv[0], dv[1])
