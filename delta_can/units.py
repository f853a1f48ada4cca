"""Drive units <-> joint units for the CiA 402 bridge (ROS-free, NumPy only).

The drive side speaks CiA 402 units:

* position actual value (0x6064): encoder counts of the **motor shaft**,
  ``encoder.counts_per_rev`` counts per motor turn;
* velocity actual value (0x606C): velocity units, here motor counts per second times
  ``velocity_units_per_count_s`` (1.0 when the drive reports counts/s; drives that report
  rpm or 0.1 rpm need another factor, see docs/can_bridge.md);
* target torque (0x6071) and torque actual value (0x6077): **per mille of the motor's rated
  torque** (0x6076, ``motor.rated_torque``), i.e. motor torque.

The joint side (ROS topics, controller) speaks radians, rad/s and N*m at the upper-arm
joint, behind the ``gear.ratio`` : 1 reduction (the paper's section 4, 12:1):

    q_joint   = offset + direction * 2*pi * counts / (counts_per_rev * ratio)
    qd_joint  = direction * 2*pi * (v / velocity_units_per_count_s) / (counts_per_rev * ratio)

Torque has two directions that differ by the gearbox efficiency eta (``gear.efficiency``):

* command (effort_command -> 0x6071):
  ``permille = 1000 * direction * tau_cmd / (ratio * eta_c * rated_torque)`` with
  ``eta_c = eta`` when ``compensate_efficiency`` is set, else 1 (default). The default is
  the simulator's nominal drive conversion (``delta_sim.actuator``: motor torque demand =
  tau_cmd / ratio), so one command gives the same joint torque on both plants;
* reported torque (0x6077 -> joint_states effort): the drive torque at the joint before
  the gear's losses, ``tau_drive = direction * ratio * rated_torque * permille / 1000``
  (what the simulator publishes as effort and the controller's TDE takes as the torque
  applied, issue 13); the gear output ``eta * tau_drive`` is
  :meth:`DriveUnits.permille_to_output_torque`.

The constant-efficiency gear (the same in both directions) is the simulator's model too.

No rclpy import here.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from delta_common.config import ConfigError
from delta_common.robot_config import RobotConfig, as_robot_config

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: CiA 402 target torque / torque actual are INTEGER16.
INT16_MAX = 32767
#: CiA 402 position actual value / velocity actual value are INTEGER32.
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1
#: Joints of the Delta robot.
JOINT_COUNT = 3


class UnitConversionError(ValueError):
    """A value cannot be converted (non-finite, wrong shape, or out of the drive's range)."""


def peak_torque_permille(robot: RobotConfig | Mapping[str, Any], rated_torque: float) -> int:
    """The drive's peak torque, ``peak_current * torque_constant``, per mille of ``rated_torque``.

    6527 with the shipped robot.yaml (8 A * 0.0235 N*m/A = 0.188 N*m against 0.0288 N*m).
    """
    motor = as_robot_config(robot).motor
    peak = motor.peak_current * motor.torque_constant
    return min(INT16_MAX, math.floor(1000.0 * peak / float(rated_torque)))


def _joint_vector(name: str, value: ArrayLike, count: int = JOINT_COUNT) -> FloatArray:
    array = np.asarray(value, dtype=float)
    if array.shape == ():
        array = np.full(count, float(array))
    if array.shape != (count,):
        raise UnitConversionError(f"{name} needs {count} values, got shape {array.shape}")
    return array


@dataclass(frozen=True)
class DriveUnits:
    """Unit conversion of three identical drives (motor + gear + encoder per joint).

    Build it from the robot config with :meth:`from_robot_config`; every number comes
    from ``config/robot.yaml`` unless overridden by a bridge parameter.
    """

    counts_per_rev: int
    gear_ratio: float
    rated_torque: float  # N*m, motor side (0x6076)
    gear_efficiency: float = 1.0
    compensate_efficiency: bool = False
    max_torque_permille: int = 1000  # 0x6072, the clamp of every command
    velocity_units_per_count_s: float = 1.0
    position_offset: FloatArray = field(default_factory=lambda: np.zeros(JOINT_COUNT))
    direction: FloatArray = field(default_factory=lambda: np.ones(JOINT_COUNT))

    def __post_init__(self) -> None:
        if int(self.counts_per_rev) <= 0:
            raise ConfigError(f"encoder counts_per_rev must be > 0, got {self.counts_per_rev}")
        for name in ("gear_ratio", "rated_torque", "velocity_units_per_count_s"):
            value = float(getattr(self, name))
            if not math.isfinite(value) or value <= 0.0:
                raise ConfigError(f"{name} must be finite and > 0, got {value}")
        if not 0.0 < float(self.gear_efficiency) <= 1.0:
            raise ConfigError(f"gear_efficiency must be in (0, 1], got {self.gear_efficiency}")
        if not 0 < int(self.max_torque_permille) <= INT16_MAX:
            raise ConfigError(
                f"max_torque_permille must be in 1..{INT16_MAX}, got {self.max_torque_permille}"
            )
        offset = _joint_vector("position_offset", self.position_offset)
        direction = _joint_vector("direction", self.direction)
        if not np.all(np.isfinite(offset)):
            raise ConfigError("position_offset must be finite")
        if not np.all(np.isin(direction, (-1.0, 1.0))):
            raise ConfigError(f"direction entries must be +1 or -1, got {direction.tolist()}")
        object.__setattr__(self, "position_offset", offset)
        object.__setattr__(self, "direction", direction)

    @classmethod
    def from_robot_config(
        cls,
        robot: RobotConfig | Mapping[str, Any],
        *,
        compensate_efficiency: bool = False,
        max_torque_permille: int | None = None,
        velocity_units_per_count_s: float = 1.0,
        position_offset: ArrayLike = 0.0,
        direction: ArrayLike = 1.0,
    ) -> DriveUnits:
        """Units from the robot description (a :class:`RobotConfig` or a mapping shaped like
        ``robot.yaml``); ``max_torque_permille`` defaults to the peak-current torque.

        The default clamp is the torque the drive's current limit allows,
        :func:`peak_torque_permille` (6527 per mille, 6.5x rated, with the shipped config),
        the "rated maximum" a CiA 402 drive holds in 0x6072. That is a peak, not a
        continuous torque: the bridge's I2t limit (``i2t_limit_permille``) keeps the rms.
        """
        cfg = as_robot_config(robot)
        rated = cfg.motor.rated_torque
        if max_torque_permille is None:
            max_torque_permille = peak_torque_permille(cfg, rated)
        return cls(
            counts_per_rev=cfg.encoder.counts_per_rev,
            gear_ratio=cfg.gear.ratio,
            rated_torque=rated,
            gear_efficiency=cfg.gear.efficiency,
            compensate_efficiency=bool(compensate_efficiency),
            max_torque_permille=int(max_torque_permille),
            velocity_units_per_count_s=float(velocity_units_per_count_s),
            position_offset=_joint_vector("position_offset", position_offset),
            direction=_joint_vector("direction", direction),
        )

    # ----------------------------------------------------------------- scales
    @property
    def rad_per_count(self) -> float:
        """Joint radians per motor-shaft encoder count."""
        return 2.0 * math.pi / (self.counts_per_rev * self.gear_ratio)

    @property
    def command_torque_per_permille(self) -> float:
        """Commanded joint N*m per per-mille of rated motor torque (the command path)."""
        eta = self.gear_efficiency if self.compensate_efficiency else 1.0
        return self.gear_ratio * eta * self.rated_torque / 1000.0

    @property
    def output_torque_per_permille(self) -> float:
        """Joint N*m at the gear output per per-mille of motor torque (the applied torque)."""
        return self.gear_ratio * self.gear_efficiency * self.rated_torque / 1000.0

    @property
    def max_joint_torque(self) -> float:
        """The clamp, as a commanded joint N*m (same for the three joints)."""
        return self.max_torque_permille * self.command_torque_per_permille

    # --------------------------------------------------------------- position
    def counts_to_joint(self, counts: ArrayLike) -> FloatArray:
        """0x6064 position actual (motor counts) -> joint angles in rad."""
        c = _joint_vector("counts", counts)
        return self.position_offset + self.direction * c * self.rad_per_count

    def joint_to_counts(self, q: ArrayLike) -> IntArray:
        """Joint angles in rad -> motor counts (rounded), as a drive would report them."""
        q = _joint_vector("q", q)
        if not np.all(np.isfinite(q)):
            raise UnitConversionError("joint angles must be finite")
        counts = np.rint(self.direction * (q - self.position_offset) / self.rad_per_count)
        if np.any(counts < INT32_MIN) or np.any(counts > INT32_MAX):
            raise UnitConversionError("joint angle beyond the INTEGER32 count range")
        return counts.astype(np.int64)

    # --------------------------------------------------------------- velocity
    def velocity_to_joint(self, velocity_units: ArrayLike) -> FloatArray:
        """0x606C velocity actual (velocity units) -> joint velocity in rad/s."""
        v = _joint_vector("velocity", velocity_units)
        return self.direction * v / self.velocity_units_per_count_s * self.rad_per_count

    def joint_to_velocity(self, qd: ArrayLike) -> IntArray:
        """Joint velocity in rad/s -> velocity units (rounded), as a drive would report them."""
        qd = _joint_vector("qd", qd)
        if not np.all(np.isfinite(qd)):
            raise UnitConversionError("joint velocities must be finite")
        v = np.rint(self.direction * qd / self.rad_per_count * self.velocity_units_per_count_s)
        if np.any(v < INT32_MIN) or np.any(v > INT32_MAX):
            raise UnitConversionError("joint velocity beyond the INTEGER32 range")
        return v.astype(np.int64)

    # ----------------------------------------------------------------- torque
    def joint_torque_to_permille(self, tau: ArrayLike) -> tuple[IntArray, NDArray[np.bool_]]:
        """Joint torque (N*m) -> target torque 0x6071 (per mille), clamped to the maximum.

        Returns ``(permille, clamped)`` where ``clamped[i]`` says joint i hit the clamp.
        Raises :class:`UnitConversionError` on a non-finite entry (the bridge rejects and
        counts such commands before they get here).
        """
        tau = _joint_vector("tau", tau)
        if not np.all(np.isfinite(tau)):
            raise UnitConversionError("torque command must be finite")
        raw = self.direction * tau / self.command_torque_per_permille
        limit = float(self.max_torque_permille)
        clamped = np.abs(raw) > limit
        permille = np.rint(np.clip(raw, -limit, limit)).astype(np.int64)
        return permille, clamped

    def permille_to_command_torque(self, permille: ArrayLike) -> FloatArray:
        """Inverse of the command path: the joint torque command a target torque stands for."""
        p = _joint_vector("permille", permille)
        return self.direction * p * self.command_torque_per_permille

    def permille_to_output_torque(self, permille: ArrayLike) -> FloatArray:
        """Torque actual 0x6077 (per mille of motor torque) -> joint N*m at the gear output."""
        p = _joint_vector("permille", permille)
        return self.direction * p * self.output_torque_per_permille

    def permille_to_drive_torque(self, permille: ArrayLike) -> FloatArray:
        """Torque actual 0x6077 (per mille of motor torque) -> the drive torque at the joint
        before the gear's losses, ``ratio * motor torque`` N*m: the effort on /joint_states.

        It is also the joint torque command of ``delta_sim``'s actuator: ``DeltaPlant.step
        (tau_cmd)`` runs its own drive model (demand tau_cmd / ratio on the motor,
        efficiency, current and voltage limits), so a simulated drive backed by it hands
        over this value.
        """
        p = _joint_vector("permille", permille)
        return self.direction * p * self.gear_ratio * self.rated_torque / 1000.0

    def describe(self) -> dict[str, float]:
        """The derived scales, for logs and /diagnostics."""
        return {
            "rad_per_count": self.rad_per_count,
            "command_torque_per_permille": self.command_torque_per_permille,
            "output_torque_per_permille": self.output_torque_per_permille,
            "max_torque_permille": float(self.max_torque_permille),
            "max_joint_torque": self.max_joint_torque,
        }
