"""Torque limits and the bridge's own position loop (NumPy only, no CAN, no ROS).

* :class:`I2tLimiter`: the rms (thermal) limit on top of the peak clamp. The filtered
  square of each drive's torque, ``z += (tau^2 - z) * h / T`` (first-order, time constant
  ``T`` = the winding's thermal time constant), is compared with the continuous limit
  squared; above it the clamp folds back to the continuous torque until ``z`` has dropped
  below 90 % of that square (hysteresis). With the shipped numbers (peak 6.5x rated,
  T = 12 s) a full-peak torque lasts 0.28 s from cold; scenario 1 (rms 1.4-1.65x rated
  over 3 s) never reaches it.
* :class:`PoseHold`: joint-space PID, ``tau = K_p e + K_d (qd_ref - qd) + K_i int(e)``,
  the integral clamped so that it cannot ask more than ``torque_limit`` (anti-windup).
  Holds a pose after a trip (``stop_reaction: hold``), follows the soft start ramp, and
  drives the bring-up.
* :class:`SoftStartRamp`: a cycloidal rest-to-rest move from the measured pose to the
  goal, its duration set by the largest joint speed.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
#: The I2t clamp releases below this fraction of the limit squared.
I2T_RELEASE = 0.9


class I2tLimiter:
    """Per-drive rms limit of the torque (module docstring); per mille of rated torque."""

    def __init__(self, limit_permille: int, time_constant_s: float, period_s: float,
                 joints: int = 3) -> None:
        if limit_permille < 0 or not (time_constant_s > 0 and period_s > 0):
            raise ValueError("I2t limit must be >= 0 and its time constant and period > 0")
        self.limit = float(limit_permille)
        self.alpha = min(1.0, float(period_s) / float(time_constant_s))
        self.z = np.zeros(joints)
        self.folded = np.zeros(joints, dtype=bool)
        self.fold_count = 0

    @property
    def enabled(self) -> bool:
        return self.limit > 0

    def update(self, permille: ArrayLike) -> None:
        """One period at the torques ``permille`` (what was sent to the drives)."""
        if not self.enabled:
            return
        p = np.asarray(permille, dtype=float)
        self.z += (p * p - self.z) * self.alpha
        limit2 = self.limit * self.limit
        newly = (self.z > limit2) & ~self.folded
        self.fold_count += int(np.count_nonzero(newly))
        self.folded = np.where(self.folded, self.z > I2T_RELEASE * limit2, self.z > limit2)

    def clamp(self, permille: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
        """The torques with the folded-back drives limited to the continuous torque."""
        if not self.enabled or not self.folded.any():
            return permille, np.zeros(permille.shape, dtype=bool)
        limit = int(self.limit)
        clipped = np.where(self.folded, np.clip(permille, -limit, limit), permille)
        return clipped.astype(np.int64), self.folded & (np.abs(permille) > limit)

    def rms_fraction(self) -> FloatArray:
        """sqrt(z) / limit per drive (1.0 = at the limit); zeros when off."""
        if not self.enabled:
            return np.zeros_like(self.z)
        return np.sqrt(self.z) / self.limit


class PoseHold:
    """Joint-space PID towards a reference pose (module docstring)."""

    def __init__(self, stiffness: float, damping: float, integral: float, period_s: float,
                 torque_limit: float) -> None:
        self.kp = float(stiffness)
        self.kd = float(damping)
        self.ki = float(integral)
        self.h = float(period_s)
        self.torque_limit = float(torque_limit)
        self.integral = np.zeros(3)

    def reset(self) -> None:
        self.integral = np.zeros(3)

    def torque(self, q: ArrayLike, qd: ArrayLike, q_ref: ArrayLike,
               qd_ref: ArrayLike = 0.0) -> FloatArray:
        """The joint torque (N*m) of this period."""
        e = np.asarray(q_ref, dtype=float) - np.asarray(q, dtype=float)
        if self.ki > 0:
            self.integral = self.integral + e * self.h
            bound = self.torque_limit / self.ki
            self.integral = np.clip(self.integral, -bound, bound)
        tau = self.kp * e + self.kd * (np.asarray(qd_ref, dtype=float) - np.asarray(qd, float))
        tau = tau + self.ki * self.integral
        return np.clip(tau, -self.torque_limit, self.torque_limit)


class SoftStartRamp:
    """Cycloidal move ``q0 -> goal``; the fastest joint peaks at ``speed`` rad/s."""

    #: Shortest ramp (s): even a move of nothing settles the PD this long.
    MIN_DURATION_S = 0.2

    def __init__(self, q0: ArrayLike, goal: ArrayLike, speed: float) -> None:
        self.q0 = np.asarray(q0, dtype=float).copy()
        self.goal = np.asarray(goal, dtype=float).copy()
        if self.q0.shape != (3,) or self.goal.shape != (3,) or not (
                np.all(np.isfinite(self.q0)) and np.all(np.isfinite(self.goal))):
            raise ValueError(f"soft start needs 3 finite angles: {self.q0} -> {self.goal}")
        distance = float(np.max(np.abs(self.goal - self.q0)))
        # cycloid s(u) = u - sin(2 pi u) / (2 pi): peak speed 2 * distance / duration
        self.duration = max(self.MIN_DURATION_S, 2.0 * distance / float(speed))

    def sample(self, t: float) -> tuple[FloatArray, FloatArray]:
        """(q_ref, qd_ref) at ``t`` seconds after the start (the goal after the end)."""
        u = min(max(t / self.duration, 0.0), 1.0)
        s = u - math.sin(2 * math.pi * u) / (2 * math.pi)
        ds = (1 - math.cos(2 * math.pi * u)) / self.duration if u < 1.0 else 0.0
        delta = self.goal - self.q0
        return self.q0 + s * delta, ds * delta
