"""Drive current loop, motor ripple and the gear between motor and arm, per joint. No ROS.

The ideal actuator of ``delta_sim.actuator`` (current = set-point, rigid gear, no ripple)
is the default; this module adds the effects of ``config/robot.yaml`` that make the
actuator hardware-like (docs/plant.md, "Actuation effects"):

* ``motor.current_loop_bandwidth_hz`` (f_c): the drive's current loop as a first-order
  lag, ``tau_e di/dt = i_ref - i`` with ``tau_e = 1 / (2 pi f_c)``, integrated exactly
  over each step (the current's mean over the step drives the motor, the end value is the
  state). ``i_ref`` is the drive's set-point ``tau_cmd / (N K_t)`` within the current and
  supply limits at the motor's speed (back-EMF).
* ``motor.torque_ripple`` (r) and ``motor.ripple_periods_per_rev`` (p): the motor torque
  ``K_t i (1 + r sin(p theta_m))`` with ``theta_m = N phi`` the motor shaft angle.
* ``gear.stiffness`` (k, joint side), ``gear.damping`` (c), ``gear.backlash_deg`` (2 b):
  a two-mass model. The motor side (angle ``phi`` = motor angle / N, inertia
  ``J_r = N^2 (J_m + J_g)``) is driven by ``eta N tau_m`` and held by the gear torque
  ``tau_s = k dz(phi - q) + c (phi_dot - q_dot)`` (in contact only), with the dead zone
  ``dz(d) = d - b sign(d)`` for ``|d| > b`` and 0 inside the play; ``tau_s`` drives the
  arm (PyBullet). A contact pushes, never pulls. The motor side is integrated by
  semi-implicit Euler on ``n`` micro-steps per physics step (``n`` from the fast
  motor-side mode ``sqrt(k / J_r)``, so that ``omega h_micro <= MOTOR_OMEGA_H``), with the
  arm held at its state at the start of the physics step; the arm gets the mean ``tau_s``.

Everything is plain Python floats: three joints at up to tens of micro-steps per
millisecond would cost more in NumPy call overhead than in arithmetic.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from delta_common.robot_config import RobotConfig, RobotConfigError
from delta_sim.actuator import ActuatorParams

#: Largest ``omega h`` of the motor-side mode per micro-step (semi-implicit Euler).
MOTOR_OMEGA_H = 0.1
#: Largest ``c h / J_r`` of the gear damping per micro-step.
MOTOR_DAMPING_H = 0.25


class Drivetrain:
    """Current loop, ripple and gear of three identical joints (module docstring)."""

    def __init__(self, cfg: RobotConfig, physics_step: float) -> None:
        p = ActuatorParams.from_config(cfg)
        self.params = p
        motor, gear = cfg.motor, cfg.gear
        self.bandwidth_hz = motor.current_loop_bandwidth_hz
        self.ripple = motor.torque_ripple
        self.ripple_periods = float(motor.ripple_periods_per_rev)
        self.stiffness = gear.stiffness
        self.damping = gear.damping
        self.half_play = math.radians(gear.backlash_deg) / 2.0
        self.compliant = gear.stiffness is not None
        self.motor_inertia = p.reflected_inertia  # J_r at the joint, kg m^2
        micro = 1
        if self.compliant:
            if self.motor_inertia <= 0.0:
                raise RobotConfigError("gear.stiffness", "a two-mass gear needs a motor-side "
                                       "inertia: motor.rotor_inertia + gear.gear_inertia > 0")
            omega = math.sqrt(gear.stiffness / self.motor_inertia)
            micro = max(micro, math.ceil(omega * physics_step / MOTOR_OMEGA_H))
            micro = max(micro, math.ceil(gear.damping * physics_step
                                         / (self.motor_inertia * MOTOR_DAMPING_H)))
        self.micro_steps = micro
        self.h = physics_step / micro
        if self.bandwidth_hz is not None:
            tau_e = 1.0 / (2.0 * math.pi * self.bandwidth_hz)
            self.decay = math.exp(-self.h / tau_e)
            self.mean_weight = tau_e / self.h * (1.0 - self.decay)  # mean of e^{-t/tau}
        self.ideal = (self.bandwidth_hz is None and self.ripple == 0.0 and not self.compliant)
        self._amps = 1.0 / (p.ratio * p.torque_constant)
        self._emf = p.torque_constant * p.ratio
        self._out = p.efficiency * p.ratio * p.torque_constant  # joint N m per motor A
        self.current = [0.0, 0.0, 0.0]
        self.phi = [0.0, 0.0, 0.0]
        self.omega = [0.0, 0.0, 0.0]

    def reset(self, q0: Sequence[float]) -> None:
        """At rest at joint angles ``q0``: no current, the motor centred in the play."""
        self.current = [0.0, 0.0, 0.0]
        self.phi = [float(q) for q in q0]
        self.omega = [0.0, 0.0, 0.0]

    def motor_angles(self, q_arm: Sequence[float]) -> list[float]:
        """Motor-side angles (motor angle / N, rad): ``phi``, or the arm's for a rigid gear."""
        return list(self.phi) if self.compliant else [float(q) for q in q_arm]

    def _bounds(self, speed: float) -> tuple[float, float]:
        p = self.params
        emf = self._emf * speed
        supply_hi = (p.supply_voltage - emf) / p.resistance
        supply_lo = (-p.supply_voltage - emf) / p.resistance
        hi = min(p.peak_current, supply_hi)
        lo = max(-p.peak_current, supply_lo)
        if lo > hi:
            return supply_lo, supply_hi
        return lo, hi

    def step(self, tau_cmd: Sequence[float], q: Sequence[float], qd: Sequence[float]
             ) -> tuple[list[float], list[float]]:
        """Advance one physics step under the held command; ``(current, tau_arm)``.

        ``q``, ``qd`` are the arm's angles and speeds at the start of the step. Returns the
        mean motor current (A) and the mean torque the gear applies to the arm (N m) over
        the step.
        """
        ripple, periods, ratio = self.ripple, self.ripple_periods, self.params.ratio
        lagged = self.bandwidth_hz is not None
        h, n = self.h, self.micro_steps
        current_out, torque_out = [], []
        for j in range(3):
            i_now = self.current[j]
            phi, omega = self.phi[j], self.omega[j]
            q_j, qd_j = q[j], qd[j]
            i_sum = tau_sum = 0.0
            for _ in range(n):
                lo, hi = self._bounds(omega if self.compliant else qd_j)
                i_ref = min(max(self._amps * tau_cmd[j], lo), hi)
                if lagged:
                    i_mean = i_ref + (i_now - i_ref) * self.mean_weight
                    i_now = i_ref + (i_now - i_ref) * self.decay
                else:
                    i_mean = i_now = i_ref
                drive = self._out * i_mean
                if ripple:
                    angle = ratio * (phi if self.compliant else q_j)
                    drive *= 1.0 + ripple * math.sin(periods * angle)
                if self.compliant:
                    spring = self._gear_torque(phi - q_j, omega - qd_j)
                    omega += h * (drive - spring) / self.motor_inertia
                    phi += h * omega
                    tau_sum += spring
                else:
                    tau_sum += drive
                i_sum += i_mean
            self.current[j], self.phi[j], self.omega[j] = i_now, phi, omega
            current_out.append(i_sum / n)
            torque_out.append(tau_sum / n)
        return current_out, torque_out

    def _gear_torque(self, deflection: float, rate: float) -> float:
        """Torque the gear transmits at ``deflection = phi - q`` and its rate (N m)."""
        b = self.half_play
        if b == 0.0:
            return self.stiffness * deflection + self.damping * rate
        if deflection > b:
            return max(0.0, self.stiffness * (deflection - b) + self.damping * rate)
        if deflection < -b:
            return min(0.0, self.stiffness * (deflection + b) + self.damping * rate)
        return 0.0
