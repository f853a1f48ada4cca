"""The simulated Delta robot: PyBullet multibody + actuators + encoders + disturbances.

Plain Python, no rclpy; the simulator node and the headless experiment both drive it::

    plant = DeltaPlant(robot_cfg, gui=False, seed=0, disturbances=None)
    state = plant.reset(q0)           # at rest at q0, t = step_time(0)
    state = plant.step(tau_cmd)       # one 1 ms step, t = step_time(k)
    plant.plate_position()            # true plate position, task frame

The controller sees ``state.q`` (quantised encoder angles); everything else in
:class:`MeasuredState` is ground truth for analysis. ``docs/plant.md`` documents the
model, the solver settings and the actuator model.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import dataclasses
import math
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pybullet as pb
from numpy.typing import ArrayLike, NDArray

from delta_common.robot_config import (
    DisturbancesConfig,
    RobotConfig,
    as_robot_config,
    load_robot_config,
)
from delta_common.timebase import step_time
from delta_sim.actuator import ActuatorModel, IncrementalEncoder
from delta_sim.drivetrain import Drivetrain
from delta_sim.model import (
    MassModel,
    ModelHandles,
    UrdfFile,
    closed_pose,
    gravity_torque,
    inertia_report,
    joint_space_inertia,
    load_model,
)
from delta_traj.kinematics import DeltaGeometry, KinematicsError, forward

FloatArray = NDArray[np.float64]

#: PyBullet step of 1 ms expressed in integer nanoseconds (delta_common.timebase).
_NS_PER_S = 1_000_000_000
#: Largest ``h sqrt(k / M)`` of the arm's mode on a compliant gear per physics step.
ARM_OMEGA_H = 0.5


class PlantError(RuntimeError):
    """Base class of the plant's errors."""


class InvalidTorqueError(PlantError, ValueError):
    """The commanded torque is not three finite numbers."""


class InvalidPoseError(PlantError, ValueError):
    """``reset`` was given joint angles that are malformed, outside limits or unreachable."""


class PlantNotResetError(PlantError):
    """``step`` (or a query) was called before ``reset``."""


class FrictionStiffnessError(PlantError, ValueError):
    """The Coulomb friction smoothing is too sharp for the explicit 1 ms step."""


class GearStiffnessError(PlantError, ValueError):
    """The gear's arm-side mode is too fast for the physics step: more substeps needed."""


class PlantDivergedError(PlantError):
    """The physics state became non-finite; the run cannot go on."""


@dataclass(frozen=True, slots=True)
class MeasuredState:
    """What the plant reports after a reset or a step.

    ``q`` is what a controller may use (encoder angles, measured on the motor side: motor
    angle / N, ``encoder.delay_steps`` old); the rest is ground truth. ``q_true`` is the
    arm's angle, ``q_motor`` the motor-side angle / N (equal to ``q_true`` for a rigid
    gear). ``tau_applied`` is the joint torque the actuators delivered to the arm (gear
    output, after drive limits, current loop, ripple and efficiency; the gear torque of a
    compliant gear), the mean over the step that ended at ``t``; ``tau_friction`` the joint
    friction torque of that step; ``current`` the drive's actual motor current (A, mean
    over the step, after the current loop). ``tau_drive`` is the drive torque of that step
    in joint units, before the gear's losses, what a drive reports as 0x6077 and the
    simulator publishes as ``/joint_states`` effort (a controller may use it, the TDE's
    ``τ_{t-L}``): for the ideal actuator the command (after the command delay) clipped to
    the drive's envelope, so bit for bit the command where it was not clipped
    (``ActuatorModel.drive_torque``); with the current loop ``N K_t`` times the mean
    current. ``fault`` is empty unless a limit was violated at ``t``.
    """

    t: float
    q: FloatArray
    q_true: FloatArray
    qd_true: FloatArray
    tau_applied: FloatArray
    plate: FloatArray
    fault: str = ""
    k: int = 0
    tau_friction: FloatArray = field(default_factory=lambda: np.zeros(3))
    current: FloatArray = field(default_factory=lambda: np.zeros(3))
    q_motor: FloatArray = field(default_factory=lambda: np.zeros(3))
    tau_drive: FloatArray = field(default_factory=lambda: np.zeros(3))


# --------------------------------------------------------------------------------------
# Disturbances
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Disturbances:
    """Payload on the plate and external force on the plate (task-frame axes).

    ``force(t)`` is ``vector`` (step) or ``vector * sin(2 pi f (t - start))`` (sine) for
    ``start_time <= t < end_time``, else zero. The payload adds ``payload_mass`` to the
    plate from ``payload_time`` on.
    """

    payload_mass: float = 0.0
    payload_time: float = 0.0
    force_kind: str = "none"
    force_start: float = 0.0
    force_end: float = math.inf
    force_vector: tuple[float, float, float] = (0.0, 0.0, 0.0)
    force_frequency: float = 0.0

    @classmethod
    def from_config(cls, config: DisturbancesConfig) -> Disturbances:
        """From the ``disturbances`` section (merged with a run's override, see
        :meth:`DisturbancesConfig.merged`)."""
        force = config.force
        vector = force.vector
        return cls(
            payload_mass=config.payload_mass,
            payload_time=config.payload_time,
            force_kind=force.kind,
            force_start=force.start_time,
            force_end=math.inf if force.end_time is None else force.end_time,
            force_vector=(vector[0], vector[1], vector[2]),
            force_frequency=force.frequency,
        )

    def force(self, t: float) -> tuple[float, float, float] | None:
        """External force (N) on the plate during the step that starts at ``t``."""
        if self.force_kind == "none" or not (self.force_start <= t < self.force_end):
            return None
        if self.force_kind == "step":
            return self.force_vector
        s = math.sin(2.0 * math.pi * self.force_frequency * (t - self.force_start))
        return (self.force_vector[0] * s, self.force_vector[1] * s, self.force_vector[2] * s)


# --------------------------------------------------------------------------------------
# The plant
# --------------------------------------------------------------------------------------

class DeltaPlant:
    """The PyBullet Delta robot behind its actuators and encoders (see module docstring).

    ``robot_cfg`` is a :class:`RobotConfig` or a mapping shaped like ``config/robot.yaml``
    (parsed on entry; the shipped file when ``None``); ``seed`` seeds the encoder noise;
    ``disturbances`` overrides the config's ``disturbances`` section (same keys). Same
    seed and inputs give bit-identical results: every :meth:`reset` rebuilds the PyBullet
    world from scratch.
    """

    def __init__(self, robot_cfg: RobotConfig | Mapping[str, Any] | None = None,
                 gui: bool = False, seed: int = 0,
                 disturbances: DisturbancesConfig | Mapping[str, Any] | None = None) -> None:
        self.config = cfg = as_robot_config(robot_cfg)
        self.geometry = DeltaGeometry.from_config(cfg)
        self.masses = MassModel.from_config(cfg)
        self.actuator = ActuatorModel.from_config(cfg)
        self.encoder = IncrementalEncoder.from_config(cfg, seed=seed)
        self.disturbances = Disturbances.from_config(cfg.disturbances.merged(disturbances))
        self.seed = seed
        self.period_ns = cfg.period_ns
        self.period = self.period_ns / _NS_PER_S
        self.q_lower = cfg.joint_limits.lower
        self.q_upper = cfg.joint_limits.upper
        self.max_velocity = cfg.joint_limits.max_velocity
        self.closure_tolerance = cfg.simulation.closure_fault_tolerance
        self.substeps = cfg.simulation.substeps
        self.physics_step = self.period / self.substeps
        self.drivetrain = Drivetrain(cfg, self.physics_step)
        # A compliant gear carries the reflected rotor inertia on its motor side, not in
        # the arm link (delta_sim.drivetrain).
        self.arm_masses = (dataclasses.replace(self.masses, reflected_inertia=0.0)
                           if self.drivetrain.compliant else self.masses)
        self.command_delay = cfg.actuation.command_delay_steps
        self.encoder_delay = cfg.encoder.delay_steps
        self._ideal_physics = (self.substeps == 1 and self.drivetrain.ideal
                               and self.actuator.params.static is None)
        self._pending: collections.deque[list[float]] = collections.deque()
        self._readings: collections.deque[FloatArray] = collections.deque()
        self._gui = gui
        if gui and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            # PyBullet's GUI client calls exit() when it finds no X server: refuse first.
            raise PlantError("gui=True needs a display (DISPLAY is not set); use gui=False")
        self._client = pb.connect(pb.GUI if gui else pb.DIRECT)
        if self._client < 0:
            raise PlantError("cannot connect to a PyBullet physics server")
        self._urdf = UrdfFile(self.geometry, self.arm_masses)
        self._handles: ModelHandles | None = None
        self._k = 0
        self._state: MeasuredState | None = None
        self._fault = ""
        self._diverged = False
        self._qd = [0.0, 0.0, 0.0]
        self._payload_on = False
        # Geometry as plain floats for the per-step closure check.
        g = self.geometry
        self._shoulder_xy = [(g.base_radius * math.cos(a), g.base_radius * math.sin(a))
                             for a in g.arm_angles]
        self._radial = [(math.cos(a), math.sin(a)) for a in g.arm_angles]

    # ---- lifecycle -----------------------------------------------------------------

    def close(self) -> None:
        """Disconnect from PyBullet and remove the generated URDF."""
        if self._client >= 0:
            with contextlib.suppress(pb.error):
                pb.disconnect(physicsClientId=self._client)
            self._client = -1
        self._urdf.close()

    def __enter__(self) -> DeltaPlant:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):  # interpreter shutdown
            self.close()

    @property
    def urdf_text(self) -> str:
        """The generated URDF (for inspection or export)."""
        return self._urdf.text

    def _build_world(self) -> ModelHandles:
        c = self._client
        sim = self.config.simulation
        pb.resetSimulation(physicsClientId=c)
        pb.setPhysicsEngineParameter(
            fixedTimeStep=self.physics_step, numSubSteps=0,
            numSolverIterations=sim.solver_iterations,
            solverResidualThreshold=sim.solver_residual_threshold,
            erp=sim.erp, physicsClientId=c)
        pb.setGravity(0.0, 0.0, -self.config.gravity, physicsClientId=c)
        if self._gui:
            pb.configureDebugVisualizer(pb.COV_ENABLE_GUI, 0, physicsClientId=c)
        handles = load_model(pb, c, self._urdf, self.geometry, sim)
        self._joints6 = list(handles.shoulders) + list(handles.sliders)
        self._shoulders = list(handles.shoulders)
        return handles

    def reset(self, q0: ArrayLike) -> MeasuredState:
        """Rebuild the world with the robot at rest at joint angles ``q0`` (rad).

        The plate and the universal joints are placed by the kinematics so the loops are
        closed exactly; the encoders are homed at ``q0``. Raises :class:`InvalidPoseError`
        for malformed, out-of-limit or unreachable ``q0``.
        """
        try:
            q0 = np.array(q0, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            raise InvalidPoseError(f"q0 must be three numbers, got {q0!r}") from None
        if q0.shape != (3,) or not np.all(np.isfinite(q0)):
            raise InvalidPoseError(f"q0 must be three finite numbers, got {q0!r}")
        if np.any(q0 < self.q_lower) or np.any(q0 > self.q_upper):
            raise InvalidPoseError(f"q0 {q0} outside the joint limits "
                                   f"[{self.q_lower}, {self.q_upper}] rad")
        try:
            pose = closed_pose(self.geometry, q0)
        except KinematicsError as exc:
            raise InvalidPoseError(f"q0 {q0}: {exc}") from None
        if self._client < 0:
            raise PlantError("the plant is closed")
        self._check_friction_stiffness(q0)
        self._check_gear_stiffness(q0)
        h = self._handles = self._build_world()
        c, body = self._client, h.body
        values = np.concatenate([pose.q, pose.elbow_a, pose.elbow_b, pose.plate])
        for joint, value in zip(h.all_joints, values, strict=True):
            pb.resetJointState(body, joint, float(value), 0.0, physicsClientId=c)
        self._payload_on = False
        self._update_payload(0.0)
        self.encoder.home(q0)
        self.drivetrain.reset(q0.tolist())
        self._pending = collections.deque([0.0, 0.0, 0.0] for _ in range(self.command_delay))
        self._readings = collections.deque()
        self._k = 0
        self._fault = ""
        self._diverged = False
        zeros = [0.0, 0.0, 0.0]
        self._state = self._read_state(zeros, zeros, zeros, zeros)
        return self._state

    def clear_pending_commands(self) -> None:
        """Drop the commands waiting in the delay line (a drive disabled at once): zero
        torque from the next step on."""
        for pending in self._pending:
            pending[:] = [0.0, 0.0, 0.0]

    def _check_friction_stiffness(self, q0: FloatArray) -> None:
        """Refuse a Coulomb smoothing so sharp that explicit stepping would chatter.

        Friction is applied from the velocity at the start of each step; near rest its
        slope is ``F_c / v_s``, and semi-implicit Euler stays stable while
        ``h F_c / (v_s lambda_min(M)) < 2``.
        """
        p = self.actuator.params
        lam = float(np.linalg.eigvalsh(joint_space_inertia(self.geometry, self.arm_masses,
                                                           q0))[0])
        slope = self.actuator.breakaway_torque / p.smoothing_velocity + p.viscous
        ratio = self.physics_step * slope / lam
        if ratio >= 1.9:
            raise FrictionStiffnessError(
                f"friction.smoothing_velocity {p.smoothing_velocity} rad/s is too sharp for "
                f"a {self.physics_step * 1e3:g} ms physics step (h*slope/M = {ratio:.2f}, "
                "must be < 1.9)")

    def _check_gear_stiffness(self, q0: FloatArray) -> None:
        """Refuse a gear so stiff that the arm's mode on it is not resolved by the physics
        step: ``h sqrt(k / lambda_min(M_arm)) <= ARM_OMEGA_H`` (the arm is stepped
        explicitly against the gear torque of the step's start)."""
        k = self.config.gear.stiffness
        if k is None:
            return
        lam = float(np.linalg.eigvalsh(joint_space_inertia(self.geometry, self.arm_masses,
                                                           q0))[0])
        omega_h = self.physics_step * math.sqrt(k / lam)
        if omega_h > ARM_OMEGA_H:
            needed = math.ceil(self.substeps * omega_h / ARM_OMEGA_H)
            raise GearStiffnessError(
                f"gear.stiffness {k:g} N m/rad: the arm mode sqrt(k/M) = "
                f"{math.sqrt(k / lam):.0f} rad/s needs simulation.substeps >= {needed} "
                f"(h*omega = {omega_h:.2f} > {ARM_OMEGA_H})")

    # ---- stepping ------------------------------------------------------------------

    def _update_payload(self, t: float) -> None:
        d = self.disturbances
        if self._payload_on or d.payload_mass <= 0.0 or t < d.payload_time:
            return
        assert self._handles is not None
        pb.changeDynamics(self._handles.body, self._handles.plate,
                          mass=self.masses.plate + d.payload_mass, physicsClientId=self._client)
        self._payload_on = True

    def step(self, tau_cmd: ArrayLike) -> MeasuredState:
        """Apply the commanded joint torques (N m) for one step; return the new state.

        The command passes the drive/motor/gear model (limits, back-EMF, efficiency);
        joint friction acts on top. Raises :class:`InvalidTorqueError` unless ``tau_cmd``
        is three finite numbers.
        """
        try:
            tau = np.asarray(tau_cmd, dtype=float)
        except (TypeError, ValueError):
            raise InvalidTorqueError(f"torque command must be three numbers, "
                                     f"got {tau_cmd!r}") from None
        if tau.shape != (3,):
            raise InvalidTorqueError(f"torque command must have 3 elements, got shape "
                                     f"{tau.shape}")
        tau_list = tau.tolist()
        if not all(map(math.isfinite, tau_list)):
            raise InvalidTorqueError(f"torque command must be finite, got {tau}")
        if self._handles is None:
            raise PlantNotResetError("call reset(q0) before step()")
        if self._diverged:
            raise PlantDivergedError(f"the plant diverged earlier ({self._fault}); reset it")
        h, c = self._handles, self._client
        t_k = step_time(self._k, self.period_ns)
        if self._pending:
            self._pending.append(tau_list)
            tau_list = self._pending.popleft()
        self._update_payload(t_k)
        if self._ideal_physics:
            current, tau_out, tau_fric, tau_drive = self.actuator.joint_torques(tau_list,
                                                                                self._qd)
            pb.setJointMotorControlArray(
                h.body, self._shoulders, pb.TORQUE_CONTROL,
                forces=[tau_out[0] + tau_fric[0], tau_out[1] + tau_fric[1],
                        tau_out[2] + tau_fric[2]],
                physicsClientId=c)
            force = self.disturbances.force(t_k)
            if force is not None:
                # The plate frame never rotates (prismatic joints), so link frame = task frame.
                pb.applyExternalForce(h.body, h.plate, force, (0.0, 0.0, 0.0), pb.LINK_FRAME,
                                      physicsClientId=c)
            pb.stepSimulation(physicsClientId=c)
        else:
            current, tau_out, tau_fric, tau_drive = self._substeps(tau_list, t_k)
        self._k += 1
        self._state = self._read_state(tau_out, tau_fric, current, tau_drive)
        return self._state

    def _substeps(self, tau_cmd: list[float], t_k: float
                  ) -> tuple[list[float], list[float], list[float], list[float]]:
        """``simulation.substeps`` physics steps with the command held; the step's means of
        current, arm torque and friction torque, and the drive torque (the command itself
        where no substep clipped it, as in the single step; else ``N K_t`` x mean current)."""
        h, c = self._handles, self._client
        assert h is not None
        m = self.substeps
        q = self._q_arm
        qd = self._qd
        sums = [[0.0] * 3 for _ in range(3)]
        unclipped = [True, True, True]
        for j in range(m):
            current, tau_out, tau_fric, drive = self._actuate(tau_cmd, q, qd)
            for i in range(3):
                unclipped[i] = unclipped[i] and drive[i] == tau_cmd[i]
            pb.setJointMotorControlArray(
                h.body, self._shoulders, pb.TORQUE_CONTROL,
                forces=[tau_out[0] + tau_fric[0], tau_out[1] + tau_fric[1],
                        tau_out[2] + tau_fric[2]],
                physicsClientId=c)
            force = self.disturbances.force(t_k + j * self.physics_step)
            if force is not None:
                pb.applyExternalForce(h.body, h.plate, force, (0.0, 0.0, 0.0), pb.LINK_FRAME,
                                      physicsClientId=c)
            pb.stepSimulation(physicsClientId=c)
            for total, part in zip(sums, (current, tau_out, tau_fric), strict=True):
                total[0] += part[0]
                total[1] += part[1]
                total[2] += part[2]
            if j + 1 < m:
                js = pb.getJointStates(h.body, self._shoulders, physicsClientId=c)
                q = [js[0][0], js[1][0], js[2][0]]
                qd = [js[0][1], js[1][1], js[2][1]]
        if m == 1:
            means = sums
        else:
            means = [[v / m for v in sums[0]], [v / m for v in sums[1]], [v / m for v in sums[2]]]
        per_amp = self.actuator.drive_per_amp
        tau_drive = [tau_cmd[i] if unclipped[i] else per_amp * means[0][i] for i in range(3)]
        return means[0], means[1], means[2], tau_drive

    def _actuate(self, tau_cmd: list[float], q: list[float], qd: list[float]
                 ) -> tuple[list[float], list[float], list[float], list[float]]:
        """``(current, tau_arm, tau_friction, tau_drive)`` of one physics step (the drive
        torque: the command where the ideal drive did not clip it, else ``N K_t i``)."""
        if self.drivetrain.ideal:
            current, tau_out, _, drive = self.actuator.joint_torques(tau_cmd, qd)
        else:
            current, tau_out = self.drivetrain.step(tau_cmd, q, qd)
            per_amp = self.actuator.drive_per_amp
            drive = [per_amp * i for i in current]
        return current, tau_out, self.actuator.friction_list(qd), drive

    def _read_state(self, tau_out: list[float], tau_fric: list[float],
                    current: list[float], tau_drive: list[float]) -> MeasuredState:
        assert self._handles is not None
        js = pb.getJointStates(self._handles.body, self._joints6, physicsClientId=self._client)
        self._q_arm = q = [js[0][0], js[1][0], js[2][0]]
        self._qd = qd = [js[0][1], js[1][1], js[2][1]]
        plate = [js[3][0], js[4][0], js[5][0]]
        fault = self._check(q, qd, plate)
        t = step_time(self._k, self.period_ns)
        if fault and not self._fault:
            self._fault = f"t={t:.3f} s: {fault}"
        q_true = np.array(q)
        q_motor = np.array(self.drivetrain.phi) if self.drivetrain.compliant else q_true
        q_meas = q_motor if self._diverged else self.encoder.measure(q_motor)
        if self.encoder_delay:
            self._readings.append(q_meas)
            q_meas = (self._readings.popleft() if len(self._readings) > self.encoder_delay
                      else self._readings[0])
        return MeasuredState(t=t, q=q_meas, q_true=q_true, qd_true=np.array(qd),
                             tau_applied=np.array(tau_out), plate=np.array(plate),
                             fault=fault, k=self._k, tau_friction=np.array(tau_fric),
                             current=np.array(current), q_motor=q_motor,
                             tau_drive=np.array(tau_drive))

    def _check(self, q: list[float], qd: list[float], plate: list[float]) -> str:
        """Empty string, or a one-line description of the first violated limit."""
        if not all(map(math.isfinite, q + qd + plate)):
            self._diverged = True
            return "non-finite physics state"
        for i in range(3):
            if q[i] < self.q_lower:
                return (f"joint {i + 1} angle {q[i]:.4f} rad below its lower limit "
                        f"{self.q_lower} rad")
            if q[i] > self.q_upper:
                return (f"joint {i + 1} angle {q[i]:.4f} rad above its upper limit "
                        f"{self.q_upper} rad")
            if abs(qd[i]) > self.max_velocity:
                return (f"joint {i + 1} speed {qd[i]:.2f} rad/s beyond the limit "
                        f"{self.max_velocity} rad/s")
        err = self._closure_errors(q, plate)
        worst = max(range(3), key=lambda i: abs(err[i]))
        if abs(err[worst]) > self.closure_tolerance:
            return (f"loop {worst + 1} closure error {err[worst] * 1e3:.3f} mm beyond "
                    f"{self.closure_tolerance * 1e3:.3f} mm (constraint solver failing)")
        return ""

    def _closure_errors(self, q: list[float], plate: list[float]) -> list[float]:
        """``|P_i - E_i| - L_b`` (m) from joint angles and plate position (pure floats)."""
        g = self.geometry
        la, rp, lb = g.upper_arm, g.plate_radius, g.forearm
        px, py, pz = plate[0], plate[1], plate[2] + g.task_frame_z
        out = []
        for i in range(3):
            (sx, sy), (ux, uy) = self._shoulder_xy[i], self._radial[i]
            cq = math.cos(q[i])
            dx = px + rp * ux - (sx + la * cq * ux)
            dy = py + rp * uy - (sy + la * cq * uy)
            dz = pz + la * math.sin(q[i])
            out.append(math.sqrt(dx * dx + dy * dy + dz * dz) - lb)
        return out

    # ---- queries -------------------------------------------------------------------

    def _require(self) -> tuple[ModelHandles, MeasuredState]:
        if self._handles is None or self._state is None:
            raise PlantNotResetError("call reset(q0) first")
        return self._handles, self._state

    @property
    def state(self) -> MeasuredState:
        """The last state returned by :meth:`reset` or :meth:`step`."""
        return self._require()[1]

    @property
    def fault(self) -> str:
        """The first fault since the last reset (with its time), or an empty string."""
        return self._fault

    @property
    def time(self) -> float:
        """Plant time ``step_time(k)`` (s)."""
        return step_time(self._k, self.period_ns)

    def plate_position(self) -> FloatArray:
        """True plate position (m), task frame."""
        return self._require()[1].plate.copy()

    def plate_tilt(self) -> float:
        """Angle (rad) between the plate's normal and the base z axis, from PyBullet."""
        h, _ = self._require()
        orn = pb.getLinkState(h.body, h.plate, computeForwardKinematics=1,
                              physicsClientId=self._client)[5]
        rot = pb.getMatrixFromQuaternion(orn)
        return math.acos(max(-1.0, min(1.0, rot[8])))

    def closure_errors(self) -> FloatArray:
        """Distance (m) between each forearm tip and its plate attachment, from PyBullet.

        Independent of the kinematics module: it reads both link poses from PyBullet.
        """
        h, _ = self._require()
        c, g = self._client, self.geometry
        out = np.empty(3)
        plate = pb.getLinkState(h.body, h.plate, computeForwardKinematics=1,
                                physicsClientId=c)
        for i in range(3):
            rod = pb.getLinkState(h.body, h.forearms[i], computeForwardKinematics=1,
                                  physicsClientId=c)
            rot = np.array(pb.getMatrixFromQuaternion(rod[5])).reshape(3, 3)
            tip = np.array(rod[4]) + rot @ np.array([0.0, 0.0, -g.forearm])
            attach = np.array(plate[4]) + g.plate_radius * g.radial[i]
            out[i] = np.linalg.norm(tip - attach)
        return out

    def joint_inertia(self, q: ArrayLike | None = None) -> FloatArray:
        """Joint-space inertia ``M(q)`` (kg m^2) of this plant's mass model (with payload)."""
        q = self._require()[1].q_true if q is None else np.asarray(q, dtype=float)
        payload = self.disturbances.payload_mass if self._payload_on else 0.0
        return joint_space_inertia(self.geometry, self.masses, q, payload)


# --------------------------------------------------------------------------------------
# Fidelity and cost reports (python -m delta_sim.plant)
# --------------------------------------------------------------------------------------

@dataclass
class FidelityRun:
    """Closure fidelity of the plant along a joint path (see :func:`track_path`)."""

    error_mm: FloatArray      # |plate(PyBullet) - forward(q(PyBullet))| per step, mm
    tilt_deg: float           # largest plate tilt, sampled every ``sample_every`` steps
    closure_max: float        # m, largest forearm-tip-to-plate gap from PyBullet link poses
    tracking_max: float       # rad, largest |q_true - q_d|
    faults: list[str]
    step_us: float            # wall time per step of plant + harness

    @property
    def rms_mm(self) -> float:
        return float(np.sqrt(np.mean(self.error_mm**2)))

    @property
    def max_mm(self) -> float:
        return float(np.max(self.error_mm))


def track_path(robot_cfg: RobotConfig | Mapping[str, Any], q_d: FloatArray, qd_d: FloatArray,
               qdd_d: FloatArray, sample_every: int = 100) -> FidelityRun:
    """Drive the plant along ``q_d`` (one row per step) and measure loop-closure fidelity.

    The harness is a PD law on the encoder angles plus the model's feed-forward
    ``M(q_d) qdd_d + g(q_d)`` (``delta_sim.model``): a test driver for the plant, not one
    of the paper's controllers. The plant's plate is compared with ``forward(q)`` of the
    kinematics at PyBullet's own joint angles.
    """
    robot = as_robot_config(robot_cfg)
    geometry = DeltaGeometry.from_config(robot)
    masses = MassModel.from_config(robot)
    n = len(q_d)
    feed = (np.einsum("nij,nj->ni", joint_space_inertia(geometry, masses, q_d), qdd_d)
            + gravity_torque(geometry, masses, q_d, robot.gravity))
    q, plate = np.empty((n, 3)), np.empty((n, 3))
    faults: list[str] = []
    tilts, closures = [], []
    with DeltaPlant(robot) as plant:
        state = plant.reset(q_d[0])
        started = time.perf_counter()
        for k in range(n):
            q[k], plate[k] = state.q_true, state.plate
            if k % sample_every == 0:
                tilts.append(plant.plate_tilt())
                closures.append(float(np.max(plant.closure_errors())))
            tau = feed[k] + 60.0 * (q_d[k] - state.q) + 1.0 * (qd_d[k] - state.qd_true)
            state = plant.step(tau)
            if state.fault:
                faults.append(state.fault)
        wall = time.perf_counter() - started
    err = np.linalg.norm(forward(geometry, q) - plate, axis=1) * 1e3
    return FidelityRun(err, math.degrees(max(tilts)), max(closures),
                       float(np.max(np.abs(q - q_d))), faults, wall / n * 1e6)


def scenario_reference(robot_cfg: RobotConfig | Mapping[str, Any], scenario: str,
                       extra_s: float = 0.1) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``(q_d, qd_d, qdd_d)`` of a scenario of ``scenarios.yaml``, one row per step."""
    from delta_common.config import load_scenarios
    from delta_traj.trajectory import JointReference, PickAndPlaceTrajectory

    robot = as_robot_config(robot_cfg)
    geometry = DeltaGeometry.from_config(robot)
    trajectory = PickAndPlaceTrajectory.from_config(load_scenarios(), scenario)
    period_ns = robot.period_ns
    n = round((trajectory.duration + extra_s) * _NS_PER_S / period_ns) + 1
    t = np.array([step_time(k, period_ns) for k in range(n)])
    return JointReference(geometry, trajectory).sample(t)


def benchmark(steps: int = 5000, repeats: int = 3) -> dict[str, float]:
    """Wall time of ``plant.step`` (microseconds) under a light PD law."""
    plant = DeltaPlant()
    q0 = np.full(3, 1.2)
    best = math.inf
    for _ in range(repeats):
        state = plant.reset(q0)
        started = time.perf_counter()
        for k in range(steps):
            q_ref = q0 + 0.1 * math.sin(2.0 * math.pi * k / 1000.0)
            tau = 3.0 * (q_ref - state.q) - 0.05 * state.qd_true - 0.4
            state = plant.step(tau)
        best = min(best, (time.perf_counter() - started) / steps)
    plant.close()
    return {"step_us": best * 1e6, "real_time_factor": plant.period / best}


def main(argv: list[str] | None = None) -> int:
    """``python -m delta_sim.plant [--report]``: step cost; with --report also fidelity
    along scenarios 1 and 2 and the joint-side inertia against Table 2's M_bar."""
    parser = argparse.ArgumentParser(description="DeltaPlant step cost, fidelity, inertia")
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--report", action="store_true",
                        help="also fidelity along scenarios 1, 2 and the inertia report")
    parser.add_argument("--m-bar", type=float, default=0.001, help="[paper Table 2]")
    args = parser.parse_args(argv)
    result = benchmark(args.steps, args.repeats)
    print(f"DeltaPlant.step: {result['step_us']:.1f} us per step (best of {args.repeats} x "
          f"{args.steps}), {result['real_time_factor']:.1f}x real time for the plant alone")
    if not args.report:
        return 0
    robot = load_robot_config()
    geometry = DeltaGeometry.from_config(robot)
    masses = MassModel.from_config(robot)
    samples = []
    for scenario in ("scenario1", "scenario2"):
        q_d, qd_d, qdd_d = scenario_reference(robot, scenario)
        samples.append(q_d)
        run = track_path(robot, q_d, qd_d, qdd_d)
        print(f"{scenario}: plate vs forward(q): RMS {run.rms_mm:.4f} mm, max "
              f"{run.max_mm:.4f} mm; tilt max {run.tilt_deg:.2e} deg; closure gap max "
              f"{run.closure_max * 1e3:.4f} mm; tracking max {run.tracking_max:.4f} rad; "
              f"faults {len(run.faults)}; {run.step_us:.0f} us/step with the harness")
        peak = (np.einsum("nij,nj->ni", joint_space_inertia(geometry, masses, q_d), qdd_d)
                + gravity_torque(geometry, masses, q_d, robot.gravity))
        envelope = ActuatorModel.from_config(robot).torque_envelope(np.zeros(3))[1][0]
        print(f"  peak rigid-body torque |M qdd + g| per joint: "
              f"{np.array2string(np.abs(peak).max(axis=0), precision=3)} N m "
              f"(actuator limit {envelope:.4f} N m at rest)")
    report = inertia_report(geometry, masses, np.concatenate(samples), args.m_bar)
    print("joint-side inertia over both paths:")
    for line in report.lines():
        print("  " + line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
