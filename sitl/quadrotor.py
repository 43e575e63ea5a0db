"""The paper's quadrotor (eq. 40, SPEC §5) with ground contact and actuator limits.

Frame: the paper's world frame, ENU, z up, origin at the vehicle's home (the
ground is the plane z = 0). State, in this order (eq. 41 as corrected, E20):

    s = [x, xdot, y, ydot, z, zdot, phi, phidot, theta, thetadot, psi, psidot]
        (m, m/s, m, m/s, m, m/s, rad, rad/s, rad, rad/s, rad, rad/s)

Input ``w = [u, tau_phi, tau_theta, tau_psi]``: thrust ``u`` in N and the three
angular accelerations ``tau~`` in rad/s^2 (eq. 39/40: ``phi'' = tau~_phi``...).

Model (eq. 40)::

    m x'' = -u sin(theta)
    m y'' =  u cos(theta) sin(phi)
    m z'' =  u cos(theta) cos(phi) - m g

so positive theta accelerates toward -x and positive phi toward +y; yaw does not
enter the translation. ``phi, theta, psi`` use the PAPER's signs, which are
opposite to a standard airframe (SPEC §5, E19); :func:`attitude_ned_frd` gives the
attitude as a MAVLink ATTITUDE message wants it.

Integrator (fixed step, input held over each sub-step of at most
``QuadrotorParams.physics_dt_s``): the angles are double integrators under a
held ``tau~``, so they are integrated exactly; the translational accelerations
depend on the angles only, so positions and velocities are integrated with
Simpson's rule over that exact angle trajectory (thrust direction at the start,
middle and end of the sub-step). This is fourth order like classical RK4 and,
measured on the vectors' sequences, 3-6 times more accurate than RK4 at the
same step, at about half its cost.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields

from sitl.frames import attitude_enu_flu_to_ned_frd, euler_rates_to_body_frd, wrap_pi

STATE_SIZE = 12

_sin, _cos, _PI = math.sin, math.cos, math.pi


@dataclass(frozen=True)
class QuadrotorParams:
    """Airframe constants and the limits a real airframe and its autopilot have.

    The plant itself enforces only the actuator limits (thrust range, angular
    accelerations). The others (tilt, body rates, speeds, accelerations) are
    the onboard controller's limits (:mod:`sitl.tracking`). Any limit may be
    ``math.inf`` to switch it off; :meth:`unlimited` switches all of them off,
    for the exact formulas of the test vectors. Defaults fly the paper's
    Section V mission (figure-eight of amplitude 4 m, up to ~3 m/s) with margin.
    """

    mass_kg: float = 1.0
    g_m_s2: float = 9.81
    thrust_to_weight: float = 2.0  # max thrust = thrust_to_weight * m g
    min_thrust_n: float = 0.0  # rotors cannot pull
    max_ang_acc_rad_s2: float = 100.0  # |tau~_phi|, |tau~_theta| (actuator)
    max_yaw_acc_rad_s2: float = 20.0  # |tau~_psi| (actuator; yaw torque is rotor drag)
    max_tilt_rad: float = math.radians(35.0)  # angle between thrust axis and vertical
    max_rate_rad_s: float = math.radians(220.0)  # |phidot|, |thetadot| commanded
    max_yaw_rate_rad_s: float = math.radians(120.0)  # |psidot| commanded
    max_speed_xy_m_s: float = 12.0  # horizontal speed commanded
    max_climb_m_s: float = 3.0
    max_descent_m_s: float = 2.0
    max_accel_xy_m_s2: float = 5.0  # horizontal acceleration commanded (<= g tan(max_tilt))
    max_accel_up_m_s2: float = 5.0  # vertical acceleration commanded, upward
    max_accel_down_m_s2: float = 5.0  # vertical acceleration commanded, downward (< g)
    physics_dt_s: float = 0.01  # longest integrator sub-step
    landed_clear_m: float = 0.05  # `landed` clears once this high after lift-off
    rest_thrust_ratio: float = 0.9  # in contact with vertical thrust below this * m g: comes to rest

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or math.isnan(v) or v < 0.0:
                raise ValueError(f"QuadrotorParams.{f.name}: must be a number >= 0, got {v!r}")
        for name in ("mass_kg", "g_m_s2", "physics_dt_s", "max_tilt_rad"):
            v = getattr(self, name)
            if not 0.0 < v < math.inf:
                raise ValueError(f"QuadrotorParams.{name}: must be finite and > 0, got {v!r}")
        if self.max_tilt_rad >= math.pi / 2:
            raise ValueError(f"QuadrotorParams.max_tilt_rad: must be < pi/2, got {self.max_tilt_rad!r}")
        if not 0.0 < self.rest_thrust_ratio <= 1.0:
            raise ValueError(
                f"QuadrotorParams.rest_thrust_ratio: must be in (0, 1], got {self.rest_thrust_ratio!r}"
            )
        if self.thrust_to_weight <= 1.0:
            raise ValueError(f"QuadrotorParams.thrust_to_weight: must be > 1, got {self.thrust_to_weight!r}")
        if self.max_accel_down_m_s2 > self.g_m_s2 and self.max_accel_down_m_s2 != math.inf:
            raise ValueError(
                f"QuadrotorParams.max_accel_down_m_s2: must be <= g, got {self.max_accel_down_m_s2!r}"
            )

    @property
    def weight_n(self) -> float:
        """m g in N."""
        return self.mass_kg * self.g_m_s2

    @property
    def max_thrust_n(self) -> float:
        """Largest thrust in N (``thrust_to_weight * m g``)."""
        return self.thrust_to_weight * self.mass_kg * self.g_m_s2

    @classmethod
    def unlimited(cls, mass_kg: float = 1.0, g_m_s2: float = 9.81) -> QuadrotorParams:
        """Every limit off (thrust of either sign, any torque): the bare eq. 40, for test vectors."""
        inf = math.inf
        return cls(
            mass_kg=mass_kg,
            g_m_s2=g_m_s2,
            thrust_to_weight=inf,
            min_thrust_n=0.0,
            max_ang_acc_rad_s2=inf,
            max_yaw_acc_rad_s2=inf,
            max_tilt_rad=math.radians(89.999),
            max_rate_rad_s=inf,
            max_yaw_rate_rad_s=inf,
            max_speed_xy_m_s=inf,
            max_climb_m_s=inf,
            max_descent_m_s=inf,
            max_accel_xy_m_s2=inf,
            max_accel_up_m_s2=inf,
            max_accel_down_m_s2=inf,
        )

    @property
    def is_unlimited(self) -> bool:
        """True for :meth:`unlimited` params: the plant then also accepts negative thrust."""
        return self.thrust_to_weight == math.inf


def derivative(s: Sequence[float], w: Sequence[float], params: QuadrotorParams) -> list[float]:
    """``sdot = f(s, w)`` of eq. 40 (no limits, no ground). Units as the module docstring."""
    _, xd, _, yd, _, zd, phi, phid, th, thd, _, psid = s
    u, tp, tt, ts = w
    um = u / params.mass_kg
    ct = math.cos(th)
    return [
        xd,
        -um * math.sin(th),
        yd,
        um * ct * math.sin(phi),
        zd,
        um * ct * math.cos(phi) - params.g_m_s2,
        phid,
        tp,
        thd,
        tt,
        psid,
        ts,
    ]


def _as_state(values: Sequence[float], what: str) -> list[float]:
    s = [float(v) for v in values]
    if len(s) != STATE_SIZE:
        raise ValueError(f"{what}: expected {STATE_SIZE} values [x, xdot, ..., psidot], got {len(s)}")
    for i, v in enumerate(s):
        if not math.isfinite(v):
            raise ValueError(f"{what}[{i}]: must be finite, got {v!r}")
    return s


class Quadrotor:
    """One vehicle: eq. 40 integrated (see the module docstring), ground contact at z = 0, actuator limits.

    Ground contact: the vehicle never goes below z = 0. When it reaches the
    ground (z = 0, descending) with a vertical thrust below
    ``params.rest_thrust_ratio`` of its weight, or is in contact and its thrust
    drops below that, it comes to rest: velocities and rates are zeroed, it is
    levelled (phi = theta = 0; x, y and psi kept), and :attr:`landed` and
    :attr:`on_ground` are set. Resting, it stays put until the thrust exceeds
    its weight (lift-off). With more vertical thrust than that (flying at
    ground level, e.g. a formation whose final altitude is the ground) it skims:
    the vertical velocity is zeroed so it does not sink, the horizontal motion
    and attitude are free, and it is not ``landed``. The first contact records
    :attr:`last_touchdown_speed_m_s`. ``landed`` stays set after lift-off until
    the vehicle is ``params.landed_clear_m`` above the ground, so it does not
    flicker while the vehicle leaves the ground.
    """

    __slots__ = (
        "_contact",
        "_cp",
        "_ct",
        "_hk",
        "_k",
        "_landed",
        "_on_ground",
        "_s",
        "_sp",
        "_st",
        "last_accel_enu",
        "last_touchdown_speed_m_s",
        "last_w",
        "params",
    )

    def __init__(self, params: QuadrotorParams | None = None, state0: Sequence[float] | None = None) -> None:
        """``state0``: 12 values as the module docstring (default: at rest at home, z = 0)."""
        self.params = params if params is not None else QuadrotorParams()
        self.last_touchdown_speed_m_s = 0.0
        self.last_w: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
        self.last_accel_enu: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._k: tuple = (None,)  # _constants() of params
        self._hk: tuple = (math.nan,)  # _step_coefficients() of the last sub-step length
        self.set_state([0.0] * STATE_SIZE if state0 is None else state0)

    def set_state(self, state: Sequence[float]) -> None:
        """Replace the state (12 finite values, z >= 0). z = 0 with zdot <= 0 means on the ground."""
        s = _as_state(state, "Quadrotor state")
        if s[4] < 0.0:
            raise ValueError(f"Quadrotor state[4] (z, ENU up, m): must be >= 0 (ground), got {s[4]!r}")
        s[10] = wrap_pi(s[10])
        self._s = s
        self._on_ground = False
        self._landed = False
        self._contact = False
        if s[4] == 0.0 and s[5] <= 0.0:
            self._touch_down()
            self.last_touchdown_speed_m_s = 0.0
        self._cache_trig()

    def _cache_trig(self) -> None:
        s = self._s
        self._sp, self._cp = math.sin(s[6]), math.cos(s[6])
        self._st, self._ct = math.sin(s[8]), math.cos(s[8])

    def _touch_down(self) -> None:
        """Come to rest on the ground."""
        s = self._s
        if not self._contact:
            self.last_touchdown_speed_m_s = math.sqrt(s[1] * s[1] + s[3] * s[3] + s[5] * s[5])
        self._s = [s[0], 0.0, s[2], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, s[10], 0.0]
        self._sp, self._cp, self._st, self._ct = 0.0, 1.0, 0.0, 1.0
        self._on_ground = True
        self._contact = True
        self._landed = True

    def _constants(self) -> tuple:
        """Per-step constants of ``params`` (recomputed when ``params`` is replaced), each
        computed by the expression the integrator used inline."""
        p = self.params
        lim = not p.is_unlimited
        self._k = k = (
            p,
            lim,
            p.min_thrust_n,
            p.max_thrust_n,
            p.max_ang_acc_rad_s2,
            p.max_yaw_acc_rad_s2,
            p.physics_dt_s,
            p.mass_kg,
            p.g_m_s2,
            p.mass_kg * p.g_m_s2,
            p.rest_thrust_ratio * p.g_m_s2,
            p.landed_clear_m,
        )
        return k

    def step(self, w: Sequence[float], dt_s: float) -> None:
        """Advance by ``dt_s`` seconds with input ``w = [u (N), tau_phi, tau_theta, tau_psi (rad/s^2)]`` held.

        Thrust is clamped to ``[min_thrust_n, max_thrust_n]`` and the angular
        accelerations to their limits (actuator saturation). Non-finite input
        raises ValueError (the caller must never pass it; the state is kept).
        """
        u, tp, tt, ts = w
        # x - x is 0.0 for a finite x and NaN otherwise: math.isfinite of all four, without calls.
        if (u - u) + (tp - tp) + (tt - tt) + (ts - ts) != 0.0:
            raise ValueError(f"Quadrotor.step: input w must be finite, got {tuple(w)!r}")
        if not dt_s > 0.0:
            raise ValueError(f"Quadrotor.step: dt_s must be > 0, got {dt_s!r}")
        k = self._k
        if k[0] is not self.params:
            k = self._constants()
        _, lim, lo, hi, a, ay, pdt, mass, g, mg, rest_g, clear = k
        if lim:
            # min(max(v, lo), hi), as the builtins pick, inlined (every vehicle, every To).
            u = lo if lo > u else u
            u = hi if hi < u else u
            tp = -a if -a > tp else tp
            tp = a if a < tp else tp
            tt = -a if -a > tt else tt
            tt = a if a < tt else tt
            ts = -ay if -ay > ts else ts
            ts = ay if ay < ts else ts
        self.last_w = (u, tp, tt, ts)
        if dt_s <= pdt:
            n, h = 1, dt_s
        else:
            n = math.ceil(dt_s / pdt - 1e-9)
            h = dt_s / n
        c = self._hk
        if c[0] != h:
            c = self._step_coefficients(h)
        _, hh, q, q1, h6, hq = c  # hq = h^2 / 6
        um = u / mass
        for _ in range(n):
            # One sub-step of length h.
            if self._on_ground:
                if u <= mg:
                    self.last_accel_enu = (0.0, 0.0, 0.0)
                    continue  # resting: the ground carries the rest of the weight
                self._on_ground = False  # lift-off
            x, xd, y, yd, z, zd, ph, phd, th, thd, ps, psd = self._s
            # Exact angles under a held tau~; Simpson's rule needs the thrust direction at
            # t0 (cached from the previous sub-step), t0 + h/2 and t0 + h.
            ph_m = ph + hh * phd + q * tp
            th_m = th + hh * thd + q * tt
            ph_1 = ph + h * phd + q1 * tp
            th_1 = th + h * thd + q1 * tt
            ps_1 = ps + h * psd + q1 * ts
            sp0, cp0, st0, ct0 = self._sp, self._cp, self._st, self._ct
            spm, cpm, stm, ctm = _sin(ph_m), _cos(ph_m), _sin(th_m), _cos(th_m)
            sp1, cp1, st1, ct1 = _sin(ph_1), _cos(ph_1), _sin(th_1), _cos(th_1)
            ax0, ay0, az0 = -um * st0, um * ct0 * sp0, um * ct0 * cp0 - g
            axm, aym, azm = -um * stm, um * ctm * spm, um * ctm * cpm - g
            ax1, ay1, az1 = -um * st1, um * ct1 * sp1, um * ct1 * cp1 - g
            x += h * xd + hq * (ax0 + 2.0 * axm)
            y += h * yd + hq * (ay0 + 2.0 * aym)
            z += h * zd + hq * (az0 + 2.0 * azm)
            xd += h6 * (ax0 + 4.0 * axm + ax1)
            yd += h6 * (ay0 + 4.0 * aym + ay1)
            zd += h6 * (az0 + 4.0 * azm + az1)
            if ps_1 > _PI or ps_1 <= -_PI:
                ps_1 = wrap_pi(ps_1)
            self._s = [x, xd, y, yd, z, zd, ph_1, phd + h * tp, th_1, thd + h * tt, ps_1, psd + h * ts]
            self._sp, self._cp, self._st, self._ct = sp1, cp1, st1, ct1
            self.last_accel_enu = (ax1, ay1, az1)
            if z <= 0.0 and (z < 0.0 or zd <= 0.0):
                if um * ct1 * cp1 < rest_g:
                    self._touch_down()
                    continue
                if not self._contact:
                    self.last_touchdown_speed_m_s = math.sqrt(xd * xd + yd * yd + zd * zd)
                    self._contact = True
                s = self._s
                s[4] = s[5] = 0.0  # skimming: the ground stops the descent only
                self.last_accel_enu = (ax1, ay1, 0.0)
            else:
                self._contact = False
                if self._landed and z >= clear:
                    self._landed = False

    def _step_coefficients(self, h: float) -> tuple[float, float, float, float, float, float]:
        """(h, h/2, h^2/8, h^2/2, h/6, h^2/6) as a sub-step computes them, kept for the last h."""
        hh = 0.5 * h
        h6 = h / 6.0
        self._hk = c = (h, hh, 0.125 * h * h, 0.5 * h * h, h6, h * h6)
        return c

    # --- read-outs ---------------------------------------------------------------------------
    @property
    def state(self) -> tuple[float, ...]:
        """The 12-value state (copy), order and units as the module docstring; ENU, paper's angles."""
        return tuple(self._s)

    @property
    def landed(self) -> bool:
        """Set at touchdown; cleared once ``landed_clear_m`` above ground after lift-off."""
        return self._landed

    @property
    def on_ground(self) -> bool:
        """Resting on the ground (z = 0, level, no velocity)."""
        return self._on_ground

    @property
    def in_contact(self) -> bool:
        """Touching the ground: resting, or skimming it at z = 0 with thrust near its weight."""
        return self._contact

    @property
    def position_enu(self) -> tuple[float, float, float]:
        """(x east, y north, z up) in m, relative to home."""
        s = self._s
        return (s[0], s[2], s[4])

    @property
    def velocity_enu(self) -> tuple[float, float, float]:
        """(east, north, up) in m/s."""
        s = self._s
        return (s[1], s[3], s[5])

    @property
    def attitude(self) -> tuple[float, float, float]:
        """(phi, theta, psi) in rad, the PAPER's sign convention (see :func:`attitude_ned_frd`)."""
        s = self._s
        return (s[6], s[8], s[10])

    @property
    def angle_rates(self) -> tuple[float, float, float]:
        """(phidot, thetadot, psidot) in rad/s, paper's convention."""
        s = self._s
        return (s[7], s[9], s[11])


# --- attitude in standard conventions (SPEC §5, E19) -----------------------------------------


def attitude_enu_flu(phi_rad: float, theta_rad: float, psi_rad: float) -> tuple[float, float, float]:
    """Standard z-up ZYX Euler angles (roll, pitch, yaw) in rad, body axes FLU, of the paper's attitude.

    The paper's thrust axis is ``d = [-s(theta), c(theta) s(phi), c(theta) c(phi)]`` and
    its heading is ``psi`` (from east, counter-clockwise). The standard airframe
    with the same thrust axis and heading has ``Rz(yaw) Ry(pitch) Rx(roll) e3 = d`` with
    ``yaw = psi``; with ``d' = Rz(-psi) d``: ``pitch = atan2(d'1, d'3)``,
    ``roll = atan2(-d'2, sqrt(d'1^2 + d'3^2))`` (SPEC §5). To first order at psi = 0,
    ``roll ~ -phi``, ``pitch ~ -theta``. Positive roll (FLU) tilts the thrust toward
    body right (-y body), positive pitch toward body front.
    """
    st, ct = math.sin(theta_rad), math.cos(theta_rad)
    dx, dy, dz = -st, ct * math.sin(phi_rad), ct * math.cos(phi_rad)
    cs, ss = math.cos(psi_rad), math.sin(psi_rad)
    d1 = cs * dx + ss * dy
    d2 = -ss * dx + cs * dy
    return (math.atan2(-d2, math.hypot(d1, dz)), math.atan2(d1, dz), wrap_pi(psi_rad))


def _ned_frd(phi_rad: float, theta_rad: float, psi_rad: float) -> tuple[float, float, float]:
    return attitude_enu_flu_to_ned_frd(*attitude_enu_flu(phi_rad, theta_rad, psi_rad))


def attitude_ned_frd(state: Sequence[float]) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in rad for a MAVLink ATTITUDE message: NED world, FRD body, ZYX.

    ``roll`` > 0: right side down, the vehicle accelerates to its right;
    ``pitch`` > 0: nose up, it accelerates backwards; ``yaw``: heading from north,
    clockwise, in (-pi, pi]. :func:`attitude_enu_flu` converted by
    :func:`sitl.frames.attitude_enu_flu_to_ned_frd` (the one place frames change).
    """
    return _ned_frd(state[6], state[8], state[10])


def body_rates_frd(state: Sequence[float]) -> tuple[float, float, float]:
    """(rollspeed, pitchspeed, yawspeed) in rad/s about the FRD body axes, for MAVLink ATTITUDE.

    The Euler-angle rates of :func:`attitude_ned_frd` (central difference along
    the paper's angle rates, step 1e-6 s, accuracy ~1e-9 rad/s) mapped to body
    rates with the ZYX kinematics (:func:`sitl.frames.euler_rates_to_body_frd`).
    """
    return attitude_and_rates_ned_frd(state)[1]


def attitude_and_rates_ned_frd(
    state: Sequence[float],
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """(:func:`attitude_ned_frd`, :func:`body_rates_frd`) of ``state``, the attitude computed once."""
    h = 1e-6
    ph, phd, th, thd, ps, psd = state[6], state[7], state[8], state[9], state[10], state[11]
    r0, p0, y0 = _ned_frd(ph - h * phd, th - h * thd, ps - h * psd)
    r1, p1, y1 = _ned_frd(ph + h * phd, th + h * thd, ps + h * psd)
    att = _ned_frd(ph, th, ps)
    k = 0.5 / h
    rates = euler_rates_to_body_frd(
        att[0], att[1], wrap_pi(r1 - r0) * k, wrap_pi(p1 - p0) * k, wrap_pi(y1 - y0) * k
    )
    return att, rates
