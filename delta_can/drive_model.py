"""What a simulated CiA 402 torque drive does, without CAN and without ROS.

Two pieces, both plain Python + NumPy:

* :class:`Cia402StateMachine`: the drive side of the CiA 402 device control state machine
  (CiA 402-2, "state machine"): controlword (0x6040) commands in, statusword (0x6041) out,
  fault and quick stop handling. The bridge side uses canopen's ``State402`` tables; the
  statusword values produced here match them.
* :class:`IndependentJointPlant`: the motor + gear + upper-arm model behind three drives,
  one decoupled joint each, a stand-in for the PyBullet plant (``delta_sim.plant``) when the
  CAN chain is tested alone:

      J * qdd = tau_joint + G * cos(q) - tau_c * tanh(qd / v_s) - b * qd

  with J the joint-side inertia (arm + elbow + share of forearm and plate, plus the motor's
  rotor and gear inertia reflected through ratio^2), G the gravity moment of the same
  masses at the horizontal (q is the upper-arm angle below the horizontal, so gravity
  increases q), and the Coulomb/viscous friction of ``robot.yaml``. Semi-implicit Euler at
  the SYNC period; the joint stops hard at the joint limits.

The torque applied by a drive is ``min(|target|, 0x6072 max torque)`` per mille of the rated
motor torque, times ratio and efficiency at the joint
(:meth:`delta_can.units.DriveUnits.permille_to_output_torque`); the drive's current loop is
taken as ideal at 1 kHz (electrical time constant ~0.1 ms, robot.yaml) and back-EMF is
ignored here (the PyBullet plant's actuator model has it).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from delta_common.config import ConfigError
from delta_common.robot_config import RobotConfig, as_robot_config

FloatArray = NDArray[np.float64]

# Statusword bits (CiA 402-2, object 0x6041).
SW_READY_TO_SWITCH_ON = 0x0001
SW_SWITCHED_ON = 0x0002
SW_OPERATION_ENABLED = 0x0004
SW_FAULT = 0x0008
SW_VOLTAGE_ENABLED = 0x0010
SW_QUICK_STOP = 0x0020  # 1 = NOT in quick stop
SW_SWITCH_ON_DISABLED = 0x0040
SW_WARNING = 0x0080
SW_REMOTE = 0x0200
SW_TARGET_REACHED = 0x0400

# Controlword bits (CiA 402-2, object 0x6040).
CW_SWITCH_ON = 0x0001
CW_ENABLE_VOLTAGE = 0x0002
CW_QUICK_STOP = 0x0004  # 0 = quick stop requested
CW_ENABLE_OPERATION = 0x0008
CW_FAULT_RESET = 0x0080

#: Mode of operation 0x6060: cyclic synchronous torque.
MODE_CYCLIC_SYNCHRONOUS_TORQUE = 10

# State names: identical to canopen.profiles.p402.State402.SW_MASK keys.
NOT_READY_TO_SWITCH_ON = "NOT READY TO SWITCH ON"
SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
READY_TO_SWITCH_ON = "READY TO SWITCH ON"
SWITCHED_ON = "SWITCHED ON"
OPERATION_ENABLED = "OPERATION ENABLED"
QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
FAULT = "FAULT"

_STATUS_BITS = {
    NOT_READY_TO_SWITCH_ON: 0x0000,
    SWITCH_ON_DISABLED: SW_SWITCH_ON_DISABLED,
    READY_TO_SWITCH_ON: SW_QUICK_STOP | SW_READY_TO_SWITCH_ON,
    SWITCHED_ON: SW_QUICK_STOP | SW_SWITCHED_ON | SW_READY_TO_SWITCH_ON,
    OPERATION_ENABLED: SW_QUICK_STOP | SW_OPERATION_ENABLED | SW_SWITCHED_ON
    | SW_READY_TO_SWITCH_ON,
    QUICK_STOP_ACTIVE: SW_OPERATION_ENABLED | SW_SWITCHED_ON | SW_READY_TO_SWITCH_ON,
    FAULT_REACTION_ACTIVE: SW_FAULT | SW_OPERATION_ENABLED | SW_SWITCHED_ON
    | SW_READY_TO_SWITCH_ON,
    FAULT: SW_FAULT,
}


class DriveModelError(ValueError):
    """A drive-model input is out of range (a bad state, a non-finite value)."""


class Cia402StateMachine:
    """Drive side of the CiA 402 state machine.

    :meth:`apply_controlword` performs the transitions the controlword commands (numbers
    are the standard's transition numbers); :meth:`raise_fault` enters FAULT (transition 13
    then 14 at once); a rising edge of the fault-reset bit in FAULT clears it (15). The
    device powers up in NOT READY TO SWITCH ON and moves to SWITCH ON DISABLED on its own
    (transitions 0 and 1) at the first :meth:`apply_controlword`.
    """

    def __init__(self) -> None:
        self.state = NOT_READY_TO_SWITCH_ON
        self.fault_code = 0  # 0x603F error code
        self._last_controlword = 0

    @property
    def statusword(self) -> int:
        """0x6041: state bits, voltage enabled (except in the two disabled states), remote."""
        word = _STATUS_BITS[self.state] | SW_REMOTE
        if self.state not in (NOT_READY_TO_SWITCH_ON, SWITCH_ON_DISABLED, FAULT):
            word |= SW_VOLTAGE_ENABLED
        return word

    @property
    def torque_enabled(self) -> bool:
        """Only OPERATION ENABLED applies the target torque (quick stop applies zero)."""
        return self.state == OPERATION_ENABLED

    def raise_fault(self, code: int) -> None:
        """A drive error (over-current, following error, ...): FAULT, torque off."""
        if not 0 < int(code) <= 0xFFFF:
            raise DriveModelError(f"fault code must be in 0x0001..0xFFFF, got {code}")
        self.fault_code = int(code)
        self.state = FAULT

    def apply_controlword(self, controlword: int) -> str:
        """Apply one controlword; return the new state name."""
        cw = int(controlword) & 0xFFFF
        rising_reset = bool(cw & CW_FAULT_RESET) and not self._last_controlword & CW_FAULT_RESET
        self._last_controlword = cw
        state = self.state
        if state == NOT_READY_TO_SWITCH_ON:
            state = SWITCH_ON_DISABLED  # transition 1, automatic
        if state == FAULT_REACTION_ACTIVE:
            state = FAULT  # transition 14, automatic
        if state == FAULT:
            if rising_reset:
                self.fault_code = 0
                state = SWITCH_ON_DISABLED  # transition 15
            self.state = state
            return state
        enable_voltage = bool(cw & CW_ENABLE_VOLTAGE)
        quick_stop_cmd = enable_voltage and not cw & CW_QUICK_STOP
        low3 = cw & (CW_SWITCH_ON | CW_ENABLE_VOLTAGE | CW_QUICK_STOP)
        shutdown_cmd = low3 == (CW_ENABLE_VOLTAGE | CW_QUICK_STOP)  # xxxx x110
        switch_on_cmd = low3 == 0x7
        enable_cmd = switch_on_cmd and bool(cw & CW_ENABLE_OPERATION)
        if not enable_voltage:
            # Disable voltage: transitions 7, 9, 10, 12.
            if state != SWITCH_ON_DISABLED:
                state = SWITCH_ON_DISABLED
        elif state == SWITCH_ON_DISABLED:
            if shutdown_cmd:
                state = READY_TO_SWITCH_ON  # 2
        elif state == READY_TO_SWITCH_ON:
            if quick_stop_cmd:
                state = SWITCH_ON_DISABLED  # 7
            elif enable_cmd:
                state = OPERATION_ENABLED  # 3 + 4 (allowed by the standard)
            elif switch_on_cmd:
                state = SWITCHED_ON  # 3
        elif state == SWITCHED_ON:
            if quick_stop_cmd:
                state = SWITCH_ON_DISABLED  # 10
            elif shutdown_cmd:
                state = READY_TO_SWITCH_ON  # 6
            elif enable_cmd:
                state = OPERATION_ENABLED  # 4
        elif state == OPERATION_ENABLED:
            if quick_stop_cmd:
                state = QUICK_STOP_ACTIVE  # 11
            elif shutdown_cmd:
                state = READY_TO_SWITCH_ON  # 8
            elif switch_on_cmd and not cw & CW_ENABLE_OPERATION:
                state = SWITCHED_ON  # 5
        elif state == QUICK_STOP_ACTIVE and enable_cmd:
            # Quick stop option code 6 (0x605A): stay in QUICK STOP ACTIVE until told.
            state = OPERATION_ENABLED  # 16
        self.state = state
        return state


@dataclass(frozen=True)
class JointSample:
    """The state the drives report at a SYNC: true joint angle and velocity, applied torque."""

    q: FloatArray
    qd: FloatArray
    tau_applied: FloatArray


@dataclass(frozen=True)
class IndependentJointParams:
    """Numbers of :class:`IndependentJointPlant`, all from ``robot.yaml`` by default."""

    inertia: float  # kg*m^2, joint side, including reflected motor + gear inertia
    gravity_moment: float  # N*m at the horizontal
    coulomb: float  # N*m
    viscous: float  # N*m*s/rad
    smoothing_velocity: float  # rad/s
    lower_limit: float  # rad
    upper_limit: float  # rad

    @classmethod
    def from_robot_config(cls, robot: RobotConfig | Mapping[str, Any]
                          ) -> IndependentJointParams:
        """Lumped single-joint numbers of one Delta arm (a decoupled approximation).

        Inertia: upper arm as a rod about its end (m L^2 / 3), the elbow, half the
        forearm pair and a third of the plate at the arm's tip (m L^2), plus
        ratio^2 (rotor + gear inertia). About 0.011 kg m^2 with the shipped config.
        """
        cfg = as_robot_config(robot)
        arm = cfg.geometry.upper_arm
        m_arm = cfg.masses.upper_arm
        m_tip = cfg.masses.elbow + 0.5 * cfg.masses.forearm + cfg.masses.plate / 3.0
        reflected = cfg.gear.ratio**2 * (cfg.motor.rotor_inertia + cfg.gear.gear_inertia)
        g = cfg.gravity
        return cls(
            inertia=m_arm * arm**2 / 3.0 + m_tip * arm**2 + reflected,
            gravity_moment=g * (m_arm * arm / 2.0 + m_tip * arm),
            coulomb=cfg.friction.coulomb,
            viscous=cfg.friction.viscous,
            smoothing_velocity=cfg.friction.smoothing_velocity,
            lower_limit=cfg.joint_limits.lower,
            upper_limit=cfg.joint_limits.upper,
        )


class IndependentJointPlant:
    """Three decoupled joints (module docstring); ``reset(q0)`` then ``step(tau, h)``."""

    def __init__(self, params: IndependentJointParams) -> None:
        if not params.inertia > 0.0 or not params.smoothing_velocity > 0.0:
            raise ConfigError("joint inertia and smoothing velocity must be > 0")
        self.params = params
        self.q = np.zeros(3)
        self.qd = np.zeros(3)
        self.tau_applied = np.zeros(3)

    @classmethod
    def from_robot_config(cls, robot: RobotConfig | Mapping[str, Any]
                          ) -> IndependentJointPlant:
        return cls(IndependentJointParams.from_robot_config(robot))

    def reset(self, q0: ArrayLike) -> JointSample:
        q0 = np.asarray(q0, dtype=float)
        if q0.shape != (3,) or not np.all(np.isfinite(q0)):
            raise DriveModelError(f"q0 must be 3 finite angles, got {q0!r}")
        self.q = np.clip(q0, self.params.lower_limit, self.params.upper_limit)
        self.qd = np.zeros(3)
        self.tau_applied = np.zeros(3)
        return self.sample()

    def sample(self) -> JointSample:
        return JointSample(self.q.copy(), self.qd.copy(), self.tau_applied.copy())

    def step(self, tau_joint: ArrayLike, h: float) -> JointSample:
        """Advance by ``h`` seconds under joint torques ``tau_joint`` (held constant)."""
        tau = np.asarray(tau_joint, dtype=float)
        if tau.shape != (3,) or not np.all(np.isfinite(tau)):
            raise DriveModelError(f"tau_joint must be 3 finite torques, got {tau!r}")
        if not (math.isfinite(h) and h > 0.0):
            raise DriveModelError(f"step h must be > 0, got {h}")
        p = self.params
        friction = p.coulomb * np.tanh(self.qd / p.smoothing_velocity) + p.viscous * self.qd
        qdd = (tau + p.gravity_moment * np.cos(self.q) - friction) / p.inertia
        self.qd = self.qd + h * qdd
        self.q = self.q + h * self.qd
        low, high = self.q < p.lower_limit, self.q > p.upper_limit
        self.q = np.clip(self.q, p.lower_limit, p.upper_limit)
        self.qd = np.where((low & (self.qd < 0)) | (high & (self.qd > 0)), 0.0, self.qd)
        self.tau_applied = tau.copy()
        return self.sample()


class PyBulletPlantAdapter:
    """``delta_sim.plant.DeltaPlant`` behind the :class:`IndependentJointPlant` interface.

    The PyBullet plant steps itself at its own fixed step (1 ms); ``h`` is checked
    against it. Imported lazily: the CAN chain does not need PyBullet unless asked.
    It runs its own drive model (efficiency, current and back-EMF limits), so it takes the
    *commanded* joint torque (``takes_command_torque``: ratio * motor torque), not the
    gear output torque.
    """

    takes_command_torque = True

    def __init__(self, robot: RobotConfig | Mapping[str, Any]) -> None:
        robot = as_robot_config(robot)
        try:
            from delta_sim.plant import DeltaPlant
        except ImportError as exc:  # pragma: no cover - depends on the sibling package
            raise ConfigError(f"--plant pybullet needs delta_sim.plant: {exc}") from None
        self._plant = DeltaPlant(robot)
        self._q = np.zeros(3)
        self._qd = np.zeros(3)
        self._tau = np.zeros(3)
        self._period = robot.sampling_period

    def _take(self, measured: Any) -> JointSample:
        q_true = getattr(measured, "q_true", None)
        self._q = np.asarray(q_true if q_true is not None else measured.q, dtype=float)
        self._qd = np.asarray(measured.qd_true, dtype=float)
        applied = getattr(measured, "tau_applied", None)
        if applied is not None:
            self._tau = np.asarray(applied, dtype=float)
        return self.sample()

    def reset(self, q0: ArrayLike) -> JointSample:
        self._tau = np.zeros(3)
        return self._take(self._plant.reset(np.asarray(q0, dtype=float)))

    def sample(self) -> JointSample:
        return JointSample(self._q.copy(), self._qd.copy(), self._tau.copy())

    def step(self, tau_joint: ArrayLike, h: float) -> JointSample:
        if abs(h - self._period) > 1e-9:
            raise DriveModelError(
                f"the PyBullet plant steps {self._period} s, the SYNC period is {h} s"
            )
        self._tau = np.asarray(tau_joint, dtype=float).copy()
        return self._take(self._plant.step(self._tau))
