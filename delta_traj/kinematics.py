"""Kinematics of the parallel Delta robot: inverse, forward, Jacobian. No ROS.

Frames and conventions
----------------------
* Base frame: origin at the centre of the base plane, z up. Arm ``i`` lies in the vertical
  plane of azimuth ``phi_i``; its shoulder axis is at radius ``base_radius``.
* Task frame: the base frame shifted by ``task_frame_z`` along z. The paper's path points
  (section 4) are given in this frame, so the public functions take and return task-frame
  positions (metres).
* Joint angle ``q_i`` (rad): upper arm angle below the horizontal, positive downward.
* The plate keeps its orientation (parallelogram forearms), so its attachment point of
  arm ``i`` is ``p + plate_radius * u_i`` with ``u_i`` the arm's radial unit vector.

Each function is vectorised over leading axes: ``xyz`` of shape ``(..., 3)`` gives ``q`` of
shape ``(..., 3)``. Unreachable points and singular configurations raise named
exceptions; NaN is never returned.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

#: Relative measures below which a configuration counts as singular (see ``conditioning``).
SERIAL_SINGULARITY_TOL = 1e-3
PARALLEL_SINGULARITY_TOL = 1e-3


class KinematicsError(ValueError):
    """Base class of the kinematics errors."""


class UnreachablePointError(KinematicsError):
    """A Cartesian point lies outside the workspace."""


class SingularConfigurationError(KinematicsError):
    """A configuration is (numerically) singular: the Jacobian is not defined there."""


@dataclass(frozen=True)
class DeltaGeometry:
    """Dimensions of the Delta robot (metres, radians)."""

    base_radius: float
    plate_radius: float
    upper_arm: float
    forearm: float
    arm_angles: tuple[float, float, float] = (0.0, 2.0 * np.pi / 3.0, 4.0 * np.pi / 3.0)
    task_frame_z: float = 0.0

    def __post_init__(self) -> None:
        for name in ("base_radius", "plate_radius", "upper_arm", "forearm"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0.0):
                raise ValueError(f"geometry.{name} must be a positive number, got {value}")
        if len(self.arm_angles) != 3:
            raise ValueError("geometry.arm_angles must hold three angles")

    @classmethod
    def from_config(cls, robot: dict[str, Any]) -> DeltaGeometry:
        """Build from the ``geometry`` section of ``config/robot.yaml``."""
        geo = robot["geometry"] if "geometry" in robot else robot
        return cls(
            base_radius=float(geo["base_radius"]),
            plate_radius=float(geo["plate_radius"]),
            upper_arm=float(geo["upper_arm"]),
            forearm=float(geo["forearm"]),
            arm_angles=tuple(np.radians(np.asarray(geo["arm_angles_deg"], dtype=float))),
            task_frame_z=float(geo.get("task_frame_z", 0.0)),
        )

    @property
    def radial(self) -> FloatArray:
        """Radial unit vectors ``u_i`` of the three arms, shape (3, 3)."""
        a = np.asarray(self.arm_angles)
        return np.stack([np.cos(a), np.sin(a), np.zeros(3)], axis=1)

    @property
    def tangential(self) -> FloatArray:
        """Tangential unit vectors ``v_i`` (u_i rotated +90 deg about z), shape (3, 3)."""
        a = np.asarray(self.arm_angles)
        return np.stack([-np.sin(a), np.cos(a), np.zeros(3)], axis=1)

    def task_to_base(self, xyz: ArrayLike) -> FloatArray:
        """Task-frame position to base-frame position."""
        p = np.array(xyz, dtype=float)
        p[..., 2] += self.task_frame_z
        return p

    def base_to_task(self, xyz: ArrayLike) -> FloatArray:
        """Base-frame position to task-frame position."""
        p = np.array(xyz, dtype=float)
        p[..., 2] -= self.task_frame_z
        return p

    def shoulders(self) -> FloatArray:
        """Shoulder joint positions (base frame), shape (3, 3)."""
        return self.base_radius * self.radial

    def elbows(self, q: ArrayLike) -> FloatArray:
        """Elbow positions (base frame) for joint angles ``q``, shape (..., 3, 3)."""
        q = np.asarray(q, dtype=float)[..., :, None]
        u = self.radial
        ez = np.array([0.0, 0.0, 1.0])
        return self.shoulders() + self.upper_arm * (np.cos(q) * u - np.sin(q) * ez)


def _check_points(xyz: ArrayLike) -> FloatArray:
    p = np.asarray(xyz, dtype=float)
    if p.shape[-1:] != (3,):
        raise ValueError(f"expected positions of shape (..., 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("positions must be finite")
    return p


def _check_joints(q: ArrayLike) -> FloatArray:
    q = np.asarray(q, dtype=float)
    if q.shape[-1:] != (3,):
        raise ValueError(f"expected joint angles of shape (..., 3), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError("joint angles must be finite")
    return q


def inverse(geometry: DeltaGeometry, xyz: ArrayLike) -> FloatArray:
    """Joint angles (rad) that put the plate centre at task-frame ``xyz`` (m).

    Each arm closes ``|p + r u_i - E_i(q_i)| = L_b``, which reduces to
    ``A cos q + B sin q = C``; the elbow-out branch is returned.
    Raises :class:`UnreachablePointError` outside the workspace.
    """
    p = geometry.task_to_base(_check_points(xyz))
    g = geometry
    x = p @ g.radial.T + g.plate_radius - g.base_radius  # (..., 3) radial offset
    y = p @ g.tangential.T  # tangential offset
    z = p[..., 2:3] * np.ones(3)
    a = -2.0 * g.upper_arm * x
    b = 2.0 * g.upper_arm * z
    c = g.forearm**2 - g.upper_arm**2 - x**2 - y**2 - z**2
    rho = np.hypot(a, b)
    ratio = np.divide(c, rho, out=np.full_like(c, np.inf), where=rho > 0)
    if np.any(np.abs(ratio) > 1.0):
        bad = np.argwhere(np.abs(ratio) > 1.0)[0]
        raise UnreachablePointError(
            f"point {np.asarray(xyz)[tuple(bad[:-1])]} is outside the workspace "
            f"(arm {int(bad[-1]) + 1} cannot reach it)"
        )
    q = np.arctan2(b, a) + np.arccos(ratio)
    return (q + np.pi) % (2.0 * np.pi) - np.pi


def forward(geometry: DeltaGeometry, q: ArrayLike) -> FloatArray:
    """Task-frame plate position (m) for joint angles ``q`` (rad).

    The plate centre lies on the three spheres of radius ``L_b`` centred at
    ``E_i - r u_i``; the lower of the two intersections is the Delta's configuration.
    Raises :class:`UnreachablePointError` when the spheres do not meet and
    :class:`SingularConfigurationError` when their centres are collinear.
    """
    q = _check_joints(q)
    g = geometry
    centres = g.elbows(q) - g.plate_radius * g.radial  # (..., 3, 3)
    c1, c2, c3 = centres[..., 0, :], centres[..., 1, :], centres[..., 2, :]
    ex_raw = c2 - c1
    d = np.linalg.norm(ex_raw, axis=-1, keepdims=True)
    ex = ex_raw / d
    t = c3 - c1
    i = np.sum(ex * t, axis=-1, keepdims=True)
    ey_raw = t - i * ex
    ey_norm = np.linalg.norm(ey_raw, axis=-1, keepdims=True)
    if np.any(ey_norm < 1e-9) or np.any(d < 1e-9):
        raise SingularConfigurationError(f"sphere centres are collinear at q={q}")
    ey = ey_raw / ey_norm
    ez = np.cross(ex, ey)
    j = np.sum(ey * t, axis=-1, keepdims=True)
    lb = g.forearm
    px = d / 2.0
    py = (i**2 + j**2 - 2.0 * i * px) / (2.0 * j)
    pz2 = lb**2 - px**2 - py**2
    if np.any(pz2 < 0.0):
        raise UnreachablePointError(f"joint angles {q} do not close the loops")
    pz = np.sqrt(pz2)
    cand1 = c1 + px * ex + py * ey + pz * ez
    cand2 = c1 + px * ex + py * ey - pz * ez
    p = np.where(cand1[..., 2:3] < cand2[..., 2:3], cand1, cand2)
    return geometry.base_to_task(p)


def _constraint_terms(geometry: DeltaGeometry, q: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Rows ``s_i = P_i - E_i`` and the scalars ``s_i . dE_i/dq_i``."""
    g = geometry
    p = g.task_to_base(forward(g, q))
    attach = p[..., None, :] + g.plate_radius * g.radial
    s = attach - g.elbows(q)  # (..., 3, 3)
    qe = q[..., :, None]
    ez = np.array([0.0, 0.0, 1.0])
    de_dq = g.upper_arm * (-np.sin(qe) * g.radial - np.cos(qe) * ez)
    return s, np.sum(s * de_dq, axis=-1)


def conditioning(geometry: DeltaGeometry, q: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Distances from the two singularity types, both dimensionless in [0, 1].

    Returns ``(serial, parallel)``: ``serial`` is ``min_i |s_i . b_i| / (L_a L_b)`` (0 when an
    upper arm and its forearm are aligned), ``parallel`` is ``|det J_x| / L_b^3`` (0 when the
    forearms become coplanar).
    """
    q = _check_joints(q)
    s, sb = _constraint_terms(geometry, q)
    serial = np.min(np.abs(sb), axis=-1) / (geometry.upper_arm * geometry.forearm)
    parallel = np.abs(np.linalg.det(s)) / geometry.forearm**3
    return serial, parallel


def jacobian(geometry: DeltaGeometry, q: ArrayLike) -> FloatArray:
    """``J = dp/dq`` (m/rad), shape (..., 3, 3): ``J_x p_dot = J_q q_dot``, ``J = J_x^-1 J_q``.

    ``J_x`` has rows ``s_i = P_i - E_i`` and ``J_q = diag(s_i . dE_i/dq_i)``.
    Raises :class:`SingularConfigurationError` near either singularity type.
    """
    q = _check_joints(q)
    s, sb = _constraint_terms(geometry, q)
    serial = np.min(np.abs(sb), axis=-1) / (geometry.upper_arm * geometry.forearm)
    parallel = np.abs(np.linalg.det(s)) / geometry.forearm**3
    if np.any(serial < SERIAL_SINGULARITY_TOL) or np.any(parallel < PARALLEL_SINGULARITY_TOL):
        raise SingularConfigurationError(
            f"singular configuration (serial {np.min(serial):.2e}, parallel "
            f"{np.min(parallel):.2e})"
        )
    jq = sb[..., :, None] * np.eye(3)
    return np.linalg.solve(s, jq)


def inverse_jacobian(geometry: DeltaGeometry, q: ArrayLike) -> FloatArray:
    """``dq/dp`` (rad/m) = ``J_q^-1 J_x``, shape (..., 3, 3)."""
    q = _check_joints(q)
    s, sb = _constraint_terms(geometry, q)
    serial = np.min(np.abs(sb), axis=-1) / (geometry.upper_arm * geometry.forearm)
    if np.any(serial < SERIAL_SINGULARITY_TOL):
        raise SingularConfigurationError(f"serial singularity (measure {np.min(serial):.2e})")
    return s / sb[..., :, None]
