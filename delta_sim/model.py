"""The PyBullet model of the Delta robot, generated from ``config/robot.yaml``. No ROS.

Structure (one Featherstone multibody, fixed base; see ``docs/plant.md``)
-------------------------------------------------------------------------
* ``upper_arm_i`` on the revolute ``shoulder_i`` joint (torque controlled). Its joint frame
  is the shoulder at ``base_radius * u_i`` turned by the arm azimuth ``phi_i`` about z, so
  the joint axis is the tangential vector ``v_i`` and the PyBullet joint angle *is* the
  kinematics' ``q_i`` (upper-arm angle below the horizontal, positive downward).
* ``forearm_i``: one rod hanging from the elbow on two revolute joints, ``elbow_a_i``
  (axis ``v_i``) and ``elbow_b_i`` (axis ``u_i`` at zero angles), i.e. a universal joint.
  Because the plate keeps its orientation, the two rods of a real parallelogram move as
  one rod does (the offset between them is the constant ``w v_i``), so this rod has the
  parallelogram's kinetic energy exactly (up to the negligible spin about its own axis).
* ``plate`` at the end of three prismatic joints ``plate_x/y/z`` (near-massless slider
  links). Prismatic joints lock the plate's orientation exactly, as the parallelograms
  do, and their positions are the plate's task-frame coordinates, because the chain
  starts at the task-frame origin (``task_frame_z`` below the base).
* Three ``JOINT_POINT2POINT`` constraints close each forearm tip onto the plate. PyBullet
  wants the pivots relative to each link's centre of mass (inertial frame).

Also here: the analytic joint-space inertia ``M(q)`` of the same mass model, used for the
report of the TDE stability condition ``0 < M_bar < 2 M`` (READING-NOTES.md).
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from delta_common.robot_config import RobotConfig, SimulationConfig, as_robot_config
from delta_traj.kinematics import DeltaGeometry, forward

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class MassModel:
    """Masses and inertias of the links (SI), from ``masses``, ``gear``, ``motor``, ``links``.

    ``reflected_inertia`` is ``N^2 (J_rotor + J_gear)``: the motor and gear rotate ``N``
    times faster than the joint, so they add this much inertia about the shoulder axis.
    """

    plate: float
    upper_arm: float
    forearm: float
    elbow: float
    reflected_inertia: float
    upper_arm_tube_radius: float
    forearm_rod_radius: float
    plate_disc_radius: float
    massless_link_mass: float

    @classmethod
    def from_config(cls, robot: RobotConfig | Mapping[str, Any]) -> MassModel:
        """From the robot description (a :class:`RobotConfig` or a YAML-shaped mapping)."""
        cfg = as_robot_config(robot)
        masses, links = cfg.masses, cfg.links
        return cls(
            plate=masses.plate,
            upper_arm=masses.upper_arm,
            forearm=masses.forearm,
            elbow=masses.elbow,
            reflected_inertia=cfg.gear.ratio**2 * (cfg.motor.rotor_inertia
                                                   + cfg.gear.gear_inertia),
            upper_arm_tube_radius=links.upper_arm_tube_radius,
            forearm_rod_radius=links.forearm_rod_radius,
            plate_disc_radius=links.plate_disc_radius,
            massless_link_mass=cfg.simulation.massless_link_mass,
        )

    def upper_arm_about_shoulder(self, upper_arm_length: float) -> float:
        """Inertia of upper arm + elbow + reflected rotor about the shoulder axis (kg m^2)."""
        return (self.upper_arm * upper_arm_length**2 / 3.0 + self.elbow * upper_arm_length**2
                + self.reflected_inertia)


# --------------------------------------------------------------------------------------
# URDF generation
# --------------------------------------------------------------------------------------

def _f(x: float) -> str:
    return repr(float(x))


def _inertial(mass: float, com: tuple[float, float, float],
              diag: tuple[float, float, float]) -> str:
    ixx, iyy, izz = (max(v, 1e-12) for v in diag)
    return (f'<inertial><origin xyz="{_f(com[0])} {_f(com[1])} {_f(com[2])}" rpy="0 0 0"/>'
            f'<mass value="{_f(mass)}"/>'
            f'<inertia ixx="{_f(ixx)}" ixy="0" ixz="0" iyy="{_f(iyy)}" iyz="0" izz="{_f(izz)}"/>'
            f'</inertial>')


def _material_name(rgba: str) -> str:
    """A material name that is the same in every process (``hash`` of a str is salted per
    process, which made the URDF text differ from one run to the next)."""
    return "rgba_" + rgba.replace(".", "p").replace(" ", "_")


def _cylinder_visual(length: float, radius: float, xyz: tuple[float, float, float],
                     rpy: tuple[float, float, float], rgba: str) -> str:
    return (f'<visual><origin xyz="{_f(xyz[0])} {_f(xyz[1])} {_f(xyz[2])}" '
            f'rpy="{_f(rpy[0])} {_f(rpy[1])} {_f(rpy[2])}"/>'
            f'<geometry><cylinder length="{_f(length)}" radius="{_f(radius)}"/></geometry>'
            f'<material name="{_material_name(rgba)}"><color rgba="{rgba}"/></material>'
            f'</visual>')


def _joint(name: str, kind: str, parent: str, child: str, xyz: tuple[float, float, float],
           rpy: tuple[float, float, float], axis: tuple[float, float, float]) -> str:
    return (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/>'
            f'<child link="{child}"/>'
            f'<origin xyz="{_f(xyz[0])} {_f(xyz[1])} {_f(xyz[2])}" '
            f'rpy="{_f(rpy[0])} {_f(rpy[1])} {_f(rpy[2])}"/>'
            f'<axis xyz="{_f(axis[0])} {_f(axis[1])} {_f(axis[2])}"/>'
            f'<limit lower="-1e3" upper="1e3" effort="1e6" velocity="1e6"/>'
            f'<dynamics damping="0" friction="0"/></joint>')


def build_urdf(robot: RobotConfig | Mapping[str, Any]) -> str:
    """URDF text of the Delta robot for ``robot`` (a :class:`RobotConfig` or a mapping
    shaped like ``config/robot.yaml``).

    Every length and mass comes from the config; nothing is copied by hand. Joint limits
    are left wide open on purpose: the plant reports limit violations itself
    (:class:`delta_sim.plant.DeltaPlant`), PyBullet must not clamp silently.
    """
    cfg = as_robot_config(robot)
    return urdf_text(DeltaGeometry.from_config(cfg), MassModel.from_config(cfg))


def urdf_text(geo: DeltaGeometry, mm: MassModel) -> str:
    """URDF text of the Delta robot with these dimensions and masses (see build_urdf)."""
    la, lb = geo.upper_arm, geo.forearm
    tiny = mm.massless_link_mass
    tiny_i = tiny * 1e-4  # kg m^2: a 1 cm gyration radius on a near-massless link

    # Upper arm: a uniform tube (shoulder to elbow) plus the elbow as a point mass at L_a.
    m_arm = mm.upper_arm + mm.elbow
    x_c = (mm.upper_arm * la / 2.0 + mm.elbow * la) / m_arm
    i_transverse = (mm.upper_arm * (la**2 / 12.0 + (la / 2.0 - x_c) ** 2)
                    + mm.elbow * (la - x_c) ** 2)
    i_axial = mm.upper_arm * mm.upper_arm_tube_radius**2  # thin-walled tube
    # Reflected rotor + gear inertia about the shoulder axis (y). Added as a disc would be
    # (J about its axis, J/2 about the others) so that the tensor stays physical (PyBullet
    # zeroes tensors that break the triangle inequality); only the y term ever acts.
    j_r = mm.reflected_inertia
    # Rod (both parallelogram rods lumped): transverse m L^2/12; its spin is near nil.
    i_rod_t = mm.forearm * lb**2 / 12.0
    i_rod_a = 0.5 * mm.forearm * mm.forearm_rod_radius**2
    # Plate: a uniform disc (its orientation is locked, so this only matters for looks).
    rp = mm.plate_disc_radius
    i_disc = (mm.plate * rp**2 / 4.0, mm.plate * rp**2 / 4.0, mm.plate * rp**2 / 2.0)

    parts = ['<?xml version="1.0"?>', '<robot name="delta">']
    grey, orange, blue, green = "0.3 0.3 0.3 1", "0.8 0.3 0.1 1", "0.2 0.4 0.8 1", "0.1 0.7 0.2 1"
    base_visual = _cylinder_visual(0.01, geo.base_radius * 1.2, (0, 0, 0.005), (0, 0, 0), grey)
    parts.append(f'<link name="base">{_inertial(1.0, (0, 0, 0), (1e-3, 1e-3, 1e-3))}'
                 f'{base_visual}</link>')
    for i, phi in enumerate(geo.arm_angles):
        n = i + 1
        sx, sy = geo.base_radius * math.cos(phi), geo.base_radius * math.sin(phi)
        # Shoulder joint frame: x = u_i (radial), y = v_i (tangential, the joint axis).
        # A positive rotation about y takes x towards -z: the arm goes down as q grows.
        parts.append(_joint(f"shoulder_{n}", "revolute", "base", f"upper_arm_{n}",
                            (sx, sy, 0.0), (0.0, 0.0, phi), (0.0, 1.0, 0.0)))
        arm_inertia = (i_axial + j_r / 2, i_transverse + j_r, i_transverse + j_r / 2)
        arm_visual = _cylinder_visual(la, mm.upper_arm_tube_radius, (la / 2, 0, 0),
                                      (0, math.pi / 2, 0), orange)
        parts.append(f'<link name="upper_arm_{n}">'
                     f'{_inertial(m_arm, (x_c, 0, 0), arm_inertia)}{arm_visual}</link>')
        parts.append(_joint(f"elbow_a_{n}", "revolute", f"upper_arm_{n}", f"elbow_{n}",
                            (la, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0)))
        parts.append(f'<link name="elbow_{n}">'
                     f'{_inertial(tiny, (0, 0, 0), (tiny_i, tiny_i, tiny_i))}</link>')
        parts.append(_joint(f"elbow_b_{n}", "revolute", f"elbow_{n}", f"forearm_{n}",
                            (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0)))
        # Forearm rod hangs along its link's -z axis; centre of mass at L_b / 2.
        rod_visual = _cylinder_visual(lb, mm.forearm_rod_radius, (0, 0, -lb / 2), (0, 0, 0),
                                      blue)
        parts.append(f'<link name="forearm_{n}">'
                     f'{_inertial(mm.forearm, (0, 0, -lb / 2), (i_rod_t, i_rod_t, i_rod_a))}'
                     f'{rod_visual}</link>')
    # The plate on three prismatic joints from the task-frame origin.
    parts.append(_joint("plate_x", "prismatic", "base", "slider_x",
                        (0.0, 0.0, geo.task_frame_z), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0)))
    parts.append(f'<link name="slider_x">{_inertial(tiny, (0, 0, 0), (tiny_i,) * 3)}</link>')
    parts.append(_joint("plate_y", "prismatic", "slider_x", "slider_y",
                        (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0)))
    parts.append(f'<link name="slider_y">{_inertial(tiny, (0, 0, 0), (tiny_i,) * 3)}</link>')
    parts.append(_joint("plate_z", "prismatic", "slider_y", "plate",
                        (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)))
    plate_visual = _cylinder_visual(0.006, geo.plate_radius * 1.2, (0, 0, 0), (0, 0, 0), green)
    parts.append(f'<link name="plate">{_inertial(mm.plate, (0, 0, 0), i_disc)}{plate_visual}'
                 '</link>')
    parts.append("</robot>")
    return "\n".join(parts)


# --------------------------------------------------------------------------------------
# Closed-loop pose of every joint
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ClosedPose:
    """Positions of every joint of the tree for actuated angles ``q`` (loops closed)."""

    q: FloatArray            # shoulder angles (rad)
    elbow_a: FloatArray      # rad, about v_i, relative to the upper arm
    elbow_b: FloatArray      # rad, about the rotated u_i
    plate: FloatArray        # task-frame plate position (m) = prismatic joint positions


def closed_pose(geometry: DeltaGeometry, q: ArrayLike) -> ClosedPose:
    """Universal-joint angles and plate position that close the three loops at ``q``.

    The rod direction ``d_i = (P_i - E_i) / L_b`` in the arm's frame (``u_i, v_i, z``) is
    ``R_y(q_i + a_i) R_x(b_i) (-z) = (-cos b sin g, sin b, -cos b cos g)`` with
    ``g = q_i + a_i``; so ``b_i = asin(d.v)``, ``g = atan2(-d.u, -d.z)``.
    """
    q = np.asarray(q, dtype=float)
    p_task = forward(geometry, q)
    p = geometry.task_to_base(p_task)
    attach = p + geometry.plate_radius * geometry.radial
    d = (attach - geometry.elbows(q)) / geometry.forearm
    du = np.sum(d * geometry.radial, axis=1)
    dv = np.sum(d * geometry.tangential, axis=1)
    dz = d[:, 2]
    elbow_b = np.arcsin(np.clip(dv, -1.0, 1.0))
    gamma = np.arctan2(-du, -dz)
    elbow_a = (gamma - q + np.pi) % (2.0 * np.pi) - np.pi
    return ClosedPose(q=q.copy(), elbow_a=elbow_a, elbow_b=elbow_b, plate=p_task)


# --------------------------------------------------------------------------------------
# Loading into a PyBullet client
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ModelHandles:
    """PyBullet ids of one loaded Delta model."""

    body: int
    shoulders: tuple[int, int, int]
    elbow_a: tuple[int, int, int]
    elbow_b: tuple[int, int, int]
    forearms: tuple[int, int, int]   # link index of each forearm rod (= its elbow_b joint)
    sliders: tuple[int, int, int]    # plate_x, plate_y, plate_z joints
    plate: int                       # link index of the plate (= plate_z joint)
    constraints: tuple[int, int, int]

    @property
    def all_joints(self) -> tuple[int, ...]:
        return self.shoulders + self.elbow_a + self.elbow_b + self.sliders


class UrdfFile:
    """The generated URDF written to a private temporary file (removed by :meth:`close`)."""

    def __init__(self, geometry: DeltaGeometry, masses: MassModel) -> None:
        self.text = urdf_text(geometry, masses)
        fd, name = tempfile.mkstemp(prefix="delta_", suffix=".urdf")
        with os.fdopen(fd, "w", encoding="utf-8") as stream:
            stream.write(self.text)
        self.path = Path(name)

    def close(self) -> None:
        self.path.unlink(missing_ok=True)


def load_model(pb: Any, client: int, urdf: UrdfFile, geo: DeltaGeometry,
               sim: SimulationConfig) -> ModelHandles:
    """Load the multibody and create the three loop-closure constraints.

    ``pb`` is the ``pybullet`` module, ``client`` a physics client id. Link damping is set
    to zero and PyBullet's default velocity motors are switched off (force 0), so the
    only joint torques are those the plant applies.
    """
    body = pb.loadURDF(str(urdf.path), useFixedBase=True,
                       flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=client)
    by_name: dict[str, int] = {}
    for j in range(pb.getNumJoints(body, physicsClientId=client)):
        info = pb.getJointInfo(body, j, physicsClientId=client)
        by_name[info[1].decode()] = j

    def idx(prefix: str) -> tuple[int, int, int]:
        return tuple(by_name[f"{prefix}_{n}"] for n in (1, 2, 3))  # type: ignore[return-value]

    shoulders, elbow_a, elbow_b = idx("shoulder"), idx("elbow_a"), idx("elbow_b")
    sliders = (by_name["plate_x"], by_name["plate_y"], by_name["plate_z"])
    plate = by_name["plate_z"]
    max_joint_velocity = sim.max_joint_velocity
    for link in range(-1, pb.getNumJoints(body, physicsClientId=client)):
        pb.changeDynamics(body, link, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0,
                          maxJointVelocity=max_joint_velocity, physicsClientId=client)
    joints = list(shoulders + elbow_a + elbow_b + sliders)
    pb.setJointMotorControlArray(body, joints, pb.VELOCITY_CONTROL,
                                 targetVelocities=[0.0] * len(joints),
                                 forces=[0.0] * len(joints), physicsClientId=client)
    max_force = sim.constraint_max_force
    constraints = []
    for i, forearm in enumerate(elbow_b):
        attach = geo.plate_radius * geo.radial[i]
        cid = pb.createConstraint(
            body, forearm, body, plate, pb.JOINT_POINT2POINT, [0.0, 0.0, 0.0],
            parentFramePosition=[0.0, 0.0, -geo.forearm / 2.0],  # tip, from the rod's COM
            childFramePosition=[float(attach[0]), float(attach[1]), 0.0],  # plate COM = origin
            physicsClientId=client)
        pb.changeConstraint(cid, maxForce=max_force, physicsClientId=client)
        constraints.append(cid)
    return ModelHandles(body=body, shoulders=shoulders, elbow_a=elbow_a, elbow_b=elbow_b,
                        forearms=elbow_b, sliders=sliders, plate=plate,
                        constraints=tuple(constraints))  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------
# Joint-space inertia of the same mass model
# --------------------------------------------------------------------------------------

def joint_space_inertia(geometry: DeltaGeometry, masses: MassModel, q: ArrayLike,
                        payload: float = 0.0) -> FloatArray:
    """Joint-space inertia ``M(q)`` (kg m^2), shape (..., 3, 3), of the model above.

    Kinetic energy: upper arms (with elbow and reflected rotor) about their shoulders;
    the plate (and payload) translating with ``p_dot = J q_dot``; each forearm rod a thin
    uniform rod whose ends move with ``E_dot_i = e_i q_dot_i`` and ``p_dot``, whose energy
    is exactly ``(m/6)(|a|^2 + a.b + |b|^2)``. Hence
    ``M = diag(I_s + m_f L_a^2 / 3) + (m_p + m_f) J^T J + (m_f/3) sum_i sym(eps_i e_i^T J)``.
    The near-massless links of the PyBullet model and the rod spin are left out.
    """
    from delta_traj.kinematics import jacobian

    q = np.asarray(q, dtype=float)
    jac = jacobian(geometry, q)  # (..., 3, 3)
    la = geometry.upper_arm
    qe = q[..., :, None]
    ez = np.array([0.0, 0.0, 1.0])
    e = la * (-np.sin(qe) * geometry.radial - np.cos(qe) * ez)  # dE_i/dq_i, (..., 3, 3)
    diag = masses.upper_arm_about_shoulder(la) + masses.forearm * la**2 / 3.0
    translating = masses.plate + payload + masses.forearm
    m = diag * np.eye(3) + translating * np.swapaxes(jac, -1, -2) @ jac
    cross = e @ jac  # row i = e_i^T J, i.e. sum_i eps_i e_i^T J
    m = m + (masses.forearm / 3.0) * 0.5 * (cross + np.swapaxes(cross, -1, -2))
    return m


@dataclass(frozen=True)
class InertiaReport:
    """Joint-side inertia over a set of configurations and the TDE condition on ``M_bar``."""

    diag_min: float
    diag_max: float
    eig_min: float
    eig_max: float
    m_bar: float
    tde_norm_max: float   # max over q of ||I - M^-1 M_bar||_2 (must be < 1)

    @property
    def condition_met(self) -> bool:
        """``0 < M_bar < 2 lambda_min(M)`` everywhere, i.e. ``||I - M^-1 M_bar|| < 1``."""
        return 0.0 < self.m_bar < 2.0 * self.eig_min and self.tde_norm_max < 1.0

    def lines(self) -> list[str]:
        return [
            f"diagonal of M(q): {self.diag_min:.5f} .. {self.diag_max:.5f} kg m^2",
            f"eigenvalues of M(q): {self.eig_min:.5f} .. {self.eig_max:.5f} kg m^2",
            f"M_bar = {self.m_bar:g}: 2*lambda_min = {2 * self.eig_min:.5f}, "
            f"max ||I - M^-1 M_bar||_2 = {self.tde_norm_max:.4f} -> "
            f"condition 0 < M_bar < 2M {'met' if self.condition_met else 'NOT met'}",
        ]


def inertia_report(geometry: DeltaGeometry, masses: MassModel, q_samples: ArrayLike,
                   m_bar: float, payload: float = 0.0) -> InertiaReport:
    """Range of ``M(q)`` over ``q_samples`` (shape (n, 3)) and the TDE norm for ``M_bar I``."""
    m = joint_space_inertia(geometry, masses, np.asarray(q_samples, dtype=float), payload)
    eig = np.linalg.eigvalsh(m)
    diag = np.diagonal(m, axis1=-2, axis2=-1)
    e_mat = np.eye(3) - m_bar * np.linalg.inv(m)
    norms = np.linalg.norm(e_mat, ord=2, axis=(-2, -1))
    return InertiaReport(float(diag.min()), float(diag.max()), float(eig.min()),
                         float(eig.max()), float(m_bar), float(norms.max()))


def gravity_torque(geometry: DeltaGeometry, masses: MassModel, q: ArrayLike,
                   gravity: float = 9.81, payload: float = 0.0) -> FloatArray:
    """Joint torques (N m) that hold the robot still at ``q``: ``dV/dq`` of the same model.

    ``V = g [sum_i -(m_a/2 + m_e + m_f/2) L_a sin q_i + (m_p + 3 m_f / 2) z_p]``: upper arm
    centre at ``L_a/2``, elbow at ``L_a``, each forearm's centre midway between elbow and
    plate. ``q`` grows downward, so holding the arms up takes negative torques.
    """
    from delta_traj.kinematics import jacobian

    q = np.asarray(q, dtype=float)
    la = geometry.upper_arm
    arm = -(masses.upper_arm / 2.0 + masses.elbow + masses.forearm / 2.0) * la * np.cos(q)
    plate = (masses.plate + payload + 1.5 * masses.forearm) * jacobian(geometry, q)[..., 2, :]
    return gravity * (arm + plate)
