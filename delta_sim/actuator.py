"""Drive, motor, gear, joint friction and encoder models of the plant. No ROS.

The controller does not know any of this (it is what a model-free controller must cope
with); every number comes from ``config/robot.yaml`` (``motor``, ``gear``, ``friction``,
``encoder``), all tagged ``[assumption]`` there.

Signal path of one joint (vectorised over the three joints)::

    tau_cmd --drive--> i_cmd = tau_cmd / (N K_t)            (nominal conversion)
            --current limit--> |i| <= i_peak
            --voltage limit--> R i + K_e N qd  in [-V_s, V_s]  (available torque falls
                                                                with speed: back-EMF)
            --motor--> tau_m = K_t i     (drive torque N tau_m: what 0x6077 reports)
            --gear--> tau_out = eta N tau_m                  (efficiency, both directions)
    joint:  tau_joint = tau_out - (F_c tanh(qd / v_s) + b qd)  (Coulomb + viscous)

With ``friction.static`` (F_s) and ``friction.stribeck_velocity`` (v_st) set, the Coulomb
term becomes the Stribeck curve ``(F_c + (F_s - F_c) exp(-(qd / v_st)^2)) tanh(qd / v_s)``:
breakaway at F_s, falling to F_c once moving.

The *drive torque* is the motor torque in joint units before the gear's losses, ``N K_t i``:
what a CiA 402 drive reports as "torque actual value" (0x6077), scaled by the ratio, and
what the simulator publishes as ``/joint_states`` effort. For the ideal actuator it is
reported as the command clipped to the drive's envelope (:meth:`ActuatorModel.drive_torque`):
exactly ``tau_cmd`` while the current limit is not reached, so a controller that feeds it
back (docs/control.md) sees its own command bit for bit when nothing saturates.

The rotor and gear inertia reflected through the gear, ``N^2 (J_m + J_g)``, is part of
the upper-arm link inertia in the PyBullet model (``delta_sim.model``) for a rigid gear.
This is the ideal actuator; the current loop, torque ripple and the compliant gear with
backlash are in ``delta_sim.drivetrain``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from delta_common.robot_config import RobotConfig, RobotConfigError, as_robot_config

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ActuatorParams:
    """Drive, motor, gear and friction constants (SI, joint side unless noted)."""

    torque_constant: float     # K_t, N m / A (= back-EMF constant K_e in V s / rad)
    resistance: float          # R, ohm
    supply_voltage: float      # V_s, V
    peak_current: float        # drive current limit, A
    rotor_inertia: float       # J_m, kg m^2, motor side
    ratio: float               # N
    efficiency: float          # eta, 0 < eta <= 1
    gear_inertia: float        # J_g, kg m^2, motor side
    coulomb: float             # F_c, N m
    viscous: float             # b, N m s / rad
    smoothing_velocity: float  # v_s, rad/s
    static: float | None = None             # F_s, N m (None: Coulomb only)
    stribeck_velocity: float | None = None  # v_st, rad/s

    @classmethod
    def from_config(cls, robot: RobotConfig | Mapping[str, Any]) -> ActuatorParams:
        """From the robot description (a :class:`RobotConfig` or a YAML-shaped mapping)."""
        cfg = as_robot_config(robot)
        motor, gear, fric = cfg.motor, cfg.gear, cfg.friction
        return cls(
            torque_constant=motor.torque_constant,
            resistance=motor.resistance,
            supply_voltage=motor.supply_voltage,
            peak_current=motor.peak_current,
            rotor_inertia=motor.rotor_inertia,
            ratio=gear.ratio,
            efficiency=gear.efficiency,
            gear_inertia=gear.gear_inertia,
            coulomb=fric.coulomb,
            viscous=fric.viscous,
            smoothing_velocity=fric.smoothing_velocity,
            static=fric.static,
            stribeck_velocity=fric.stribeck_velocity,
        )

    @property
    def reflected_inertia(self) -> float:
        """``N^2 (J_m + J_g)``: rotor and gear inertia seen at the joint (kg m^2)."""
        return self.ratio**2 * (self.rotor_inertia + self.gear_inertia)

    @property
    def torque_per_amp(self) -> float:
        """Joint torque per ampere of motor current, ``eta N K_t`` (N m / A)."""
        return self.efficiency * self.ratio * self.torque_constant


class ActuatorModel:
    """Three identical drive + motor + gear + friction channels."""

    def __init__(self, params: ActuatorParams) -> None:
        self.params = params
        p = params
        self._amps_per_cmd = 1.0 / (p.ratio * p.torque_constant)  # what the drive assumes
        self._emf_per_joint_speed = p.torque_constant * p.ratio   # V per joint rad/s
        self._out_per_amp = p.torque_per_amp
        self.drive_per_amp = p.torque_constant * p.ratio
        """Drive torque per ampere of motor current, ``N K_t`` (N m / A, before the gear)."""

    @classmethod
    def from_config(cls, robot: RobotConfig | Mapping[str, Any]) -> ActuatorModel:
        return cls(ActuatorParams.from_config(robot))

    def current_bounds(self, qd: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Reachable motor current (A) at joint speed ``qd``: drive limit and ``V_s``.

        The supply allows ``[(-V_s - e)/R, (V_s - e)/R]`` with back-EMF ``e = K_e N qd``;
        the drive allows ``[-i_peak, i_peak]``. Beyond the no-load speed the two do not
        overlap and the supply wins (the drive can only pick the voltage that brakes most
        gently), so the bounds are then the supply's.
        """
        p = self.params
        emf = self._emf_per_joint_speed * np.asarray(qd, dtype=float)
        supply_hi = (p.supply_voltage - emf) / p.resistance
        supply_lo = (-p.supply_voltage - emf) / p.resistance
        upper = np.minimum(p.peak_current, supply_hi)
        lower = np.maximum(-p.peak_current, supply_lo)
        disjoint = lower > upper
        return np.where(disjoint, supply_lo, lower), np.where(disjoint, supply_hi, upper)

    def motor_current(self, tau_cmd: ArrayLike, qd: ArrayLike) -> FloatArray:
        """Motor current (A) the drive achieves for the commanded joint torque."""
        lower, upper = self.current_bounds(qd)
        i_cmd = self._amps_per_cmd * np.asarray(tau_cmd, dtype=float)
        return np.minimum(np.maximum(i_cmd, lower), upper)

    def output_torque(self, tau_cmd: ArrayLike, qd: ArrayLike) -> FloatArray:
        """Joint torque at the gear output (N m), before joint friction."""
        return self._out_per_amp * self.motor_current(tau_cmd, qd)

    def drive_torque(self, tau_cmd: ArrayLike, qd: ArrayLike) -> FloatArray:
        """Drive torque (N m, joint units, before the gear's losses) for the command.

        ``tau_cmd`` itself where the drive reaches the commanded current, else the limit it
        was clipped to times ``N K_t`` (the same decision as :meth:`motor_current`).
        """
        lower, upper = self.current_bounds(qd)
        tau = np.asarray(tau_cmd, dtype=float)
        i_cmd = self._amps_per_cmd * tau
        clipped = np.minimum(np.maximum(i_cmd, lower), upper)
        return np.where(clipped == i_cmd, tau, self.drive_per_amp * clipped)

    def torque_envelope(self, qd: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Least and greatest gear-output torque (N m) available at joint speed ``qd``."""
        lower, upper = self.current_bounds(qd)
        return self._out_per_amp * lower, self._out_per_amp * upper

    def joint_torques(self, tau_cmd: Sequence[float], qd: Sequence[float]
                      ) -> tuple[list[float], list[float], list[float], list[float]]:
        """``(current, tau_out, tau_friction, tau_drive)`` per joint, the per-step fast path.

        The same arithmetic as :meth:`motor_current`, :meth:`output_torque`,
        :meth:`friction_torque` (Coulomb) and :meth:`drive_torque`, on Python floats (NumPy
        costs microseconds per call on 3-vectors, and the plant steps at 1 kHz).
        """
        p = self.params
        v_s, r, i_pk = p.supply_voltage, p.resistance, p.peak_current
        amps, emf_k, out_k = self._amps_per_cmd, self._emf_per_joint_speed, self._out_per_amp
        fc, b, vel = p.coulomb, p.viscous, p.smoothing_velocity
        drive_k = self.drive_per_amp
        current, out, fric, drive = [], [], [], []
        for tau_i, qd_i in zip(tau_cmd, qd, strict=True):
            emf = emf_k * qd_i
            supply_hi = (v_s - emf) / r
            supply_lo = (-v_s - emf) / r
            hi = min(i_pk, supply_hi)
            lo = max(-i_pk, supply_lo)
            if lo > hi:
                lo, hi = supply_lo, supply_hi
            demand = amps * tau_i
            amp = min(max(demand, lo), hi)
            current.append(amp)
            out.append(out_k * amp)
            fric.append(-(fc * math.tanh(qd_i / vel) + b * qd_i))
            drive.append(tau_i if amp == demand else drive_k * amp)
        return current, out, fric, drive

    @property
    def breakaway_torque(self) -> float:
        """F_s with a Stribeck curve, else F_c (N m): the largest dry-friction torque."""
        p = self.params
        return p.coulomb if p.static is None else p.static

    def friction_list(self, qd: Sequence[float]) -> list[float]:
        """Joint friction torque per joint (N m) on Python floats, Stribeck included."""
        p = self.params
        fc, b, vel = p.coulomb, p.viscous, p.smoothing_velocity
        if p.static is None or p.stribeck_velocity is None:
            return [-(fc * math.tanh(v / vel) + b * v) for v in qd]
        rise, v_st = p.static - fc, p.stribeck_velocity
        return [-((fc + rise * math.exp(-(v / v_st) ** 2)) * math.tanh(v / vel) + b * v)
                for v in qd]

    def friction_torque(self, qd: ArrayLike) -> FloatArray:
        """Joint friction torque (N m), acting against ``qd``: ``-(F_c tanh(qd/v_s) + b qd)``,
        with the Stribeck curve in place of ``F_c`` when it is configured."""
        p = self.params
        qd = np.asarray(qd, dtype=float)
        dry = p.coulomb
        if p.static is not None and p.stribeck_velocity is not None:
            dry = p.coulomb + (p.static - p.coulomb) * np.exp(-(qd / p.stribeck_velocity) ** 2)
        return -(dry * np.tanh(qd / p.smoothing_velocity) + p.viscous * qd)


class IncrementalEncoder:
    """Incremental encoders on the three motor shafts, counting from the homed pose.

    The count is ``round(N (q - q_home) * cpr / 2 pi + noise)``, the measured joint angle
    ``q_home + count * 2 pi / (cpr N)``: resolution ``2 pi / (cpr N)`` at the joint.
    ``noise_std_counts`` adds Gaussian noise (in counts, before rounding) from a seeded
    generator, so a run is repeatable bit for bit.
    """

    def __init__(self, counts_per_rev: int, ratio: float, noise_std_counts: float = 0.0,
                 seed: int = 0) -> None:
        if int(counts_per_rev) != counts_per_rev or counts_per_rev <= 0:
            raise RobotConfigError("encoder.counts_per_rev",
                                   f"must be a positive integer, got {counts_per_rev}")
        if not (math.isfinite(noise_std_counts) and noise_std_counts >= 0.0):
            raise RobotConfigError("encoder.noise_std_counts",
                                   f"must be >= 0, got {noise_std_counts}")
        self.counts_per_rev = int(counts_per_rev)
        self.ratio = float(ratio)
        self.noise_std_counts = float(noise_std_counts)
        self.resolution = 2.0 * math.pi / (self.counts_per_rev * self.ratio)  # rad, joint
        self._seed = seed
        self._rng = np.random.default_rng(seed)
        self._home = np.zeros(3)

    @classmethod
    def from_config(cls, robot: RobotConfig | Mapping[str, Any], seed: int = 0
                    ) -> IncrementalEncoder:
        """From the robot description (a :class:`RobotConfig` or a YAML-shaped mapping)."""
        cfg = as_robot_config(robot)
        return cls(cfg.encoder.counts_per_rev, cfg.gear.ratio, cfg.encoder.noise_std_counts,
                   seed)

    def home(self, q_home: ArrayLike) -> None:
        """Zero the counters at the (known) joint angles ``q_home``; restart the noise."""
        self._home = np.array(q_home, dtype=float)
        self._rng = np.random.default_rng(self._seed)

    def counts(self, q_true: ArrayLike) -> NDArray[np.int64]:
        """Counter values for the true joint angles."""
        raw = (np.asarray(q_true, dtype=float) - self._home) / self.resolution
        if self.noise_std_counts > 0.0:
            raw = raw + self._rng.normal(0.0, self.noise_std_counts, size=raw.shape)
        return np.rint(raw).astype(np.int64)

    def measure(self, q_true: ArrayLike) -> FloatArray:
        """Measured (quantised) joint angles (rad)."""
        return self._home + self.counts(q_true) * self.resolution
