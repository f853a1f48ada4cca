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

Velocity and acceleration inverse kinematics (:func:`inverse_with_derivatives`) are solved
arm by arm from the differentiated loop-closure constraints, which is the same as
``q_dot = J^-1 p_dot`` and ``q_ddot = J^-1 (p_ddot - J_dot q_dot)`` with the analytic
``J_dot`` of :func:`jacobian_derivative`. :class:`PointInverseKinematics` is the same
computation for one point in plain ``math`` (no NumPy call): cheap enough for a 1 kHz
loop and bit-deterministic.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from delta_common.robot_config import (
    GeometryConfig,
    RobotConfig,
    RobotConfigError,
    as_robot_config,
)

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
        if len(self.arm_angles) != 3 or not all(np.isfinite(a) for a in self.arm_angles):
            raise ValueError("geometry.arm_angles must hold three finite angles")
        if abs(self._turn()) < 1e-6:
            raise ValueError("geometry.arm_angles must be three distinct directions")
        if not np.isfinite(self.task_frame_z):
            raise ValueError(f"geometry.task_frame_z must be finite, got {self.task_frame_z}")

    @classmethod
    def from_config(cls, robot: RobotConfig | GeometryConfig | Mapping[str, Any]
                    ) -> DeltaGeometry:
        """Build from the robot description (a :class:`RobotConfig`, its ``geometry``
        section, or a mapping shaped like ``config/robot.yaml``, parsed on entry).

        Raises :class:`delta_common.robot_config.RobotConfigError` naming a bad key.
        """
        geo = robot if isinstance(robot, GeometryConfig) else as_robot_config(robot).geometry
        angles = np.radians(np.asarray(geo.arm_angles_deg, dtype=float))
        try:
            return cls(
                base_radius=geo.base_radius,
                plate_radius=geo.plate_radius,
                upper_arm=geo.upper_arm,
                forearm=geo.forearm,
                arm_angles=tuple(float(a) for a in np.atleast_1d(angles)),
                task_frame_z=geo.task_frame_z,
            )
        except ValueError as exc:
            raise RobotConfigError("geometry.arm_angles_deg", str(exc)) from None

    @property
    def assembly_sign(self) -> float:
        """+1 when the arms are numbered counter-clockwise seen from above, else -1.

        The working assembly mode (plate below its elbows) has
        ``assembly_sign * det(J_x) < 0`` with ``J_x`` the rows ``s_i = P_i - E_i``.
        """
        return 1.0 if self._turn() > 0.0 else -1.0

    def _turn(self) -> float:
        """z of ``(u_2 - u_1) x (u_3 - u_1)`` for the arms' radial unit vectors."""
        (x1, y1), (x2, y2), (x3, y3) = ((math.cos(a), math.sin(a)) for a in self.arm_angles)
        return (x2 - x1) * (y3 - y1) - (y2 - y1) * (x3 - x1)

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


def _check_points(xyz: ArrayLike, what: str = "positions") -> FloatArray:
    try:
        p = np.asarray(xyz, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be numbers of shape (..., 3)") from None
    if p.shape[-1:] != (3,):
        raise ValueError(f"expected {what} of shape (..., 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{what} must be finite")
    return p


def _check_joints(q: ArrayLike, what: str = "joint angles") -> FloatArray:
    return _check_points(q, what)


def _first(mask: NDArray[np.bool_]) -> tuple[int, ...]:
    """Index of the first True entry of ``mask`` (for error messages)."""
    return tuple(int(i) for i in np.argwhere(mask)[0])


def _arm_coordinates(
    geometry: DeltaGeometry, p_base: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Plate position seen from each shoulder, in the arm's (radial, tangential, z) axes.

    ``x_i = p.u_i + r - R``, ``y_i = p.v_i``, ``z_i = p_z``; each of shape (..., 3).
    """
    g = geometry
    x = p_base @ g.radial.T + (g.plate_radius - g.base_radius)
    y = p_base @ g.tangential.T
    z = np.broadcast_to(p_base[..., 2:3], x.shape)
    return x, y, z


def _solve_arm_angles(
    geometry: DeltaGeometry, p_base: FloatArray
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Solve ``A cos q + B sin q = C`` per arm (elbow-out branch), see :func:`inverse`.

    Returns ``(q, ok)``: ``ok[..., i]`` tells whether arm ``i`` reaches the point (where it
    does not, ``q`` holds a finite placeholder). Never raises, never returns NaN.
    """
    g = geometry
    x, y, z = _arm_coordinates(g, p_base)
    a = -2.0 * g.upper_arm * x
    b = 2.0 * g.upper_arm * z
    c = g.forearm**2 - g.upper_arm**2 - x**2 - y**2 - z**2
    rho = np.hypot(a, b)
    ratio = np.divide(c, rho, out=np.full_like(c, np.inf), where=rho > 0.0)
    ok = np.abs(ratio) <= 1.0
    q = np.arctan2(b, a) + np.arccos(np.where(ok, ratio, 1.0))  # in [-pi, 2 pi]
    return np.where(q > np.pi, q - 2.0 * np.pi, q), ok


def _working_mode(geometry: DeltaGeometry, s: FloatArray) -> NDArray[np.bool_]:
    """True where the forearm rows ``s`` are in the working assembly mode (see ``inverse``)."""
    return geometry.assembly_sign * np.linalg.det(s) <= 0.0


def _inverse_checked(geometry: DeltaGeometry, xyz: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``(p_base, q)`` for task-frame ``xyz``; raises :class:`UnreachablePointError`."""
    p = geometry.task_to_base(xyz)
    q, ok = _solve_arm_angles(geometry, p)
    if not np.all(ok):
        bad = _first(~ok)
        raise UnreachablePointError(
            f"point {xyz[bad[:-1]].tolist()} is outside the workspace "
            f"(arm {bad[-1] + 1} cannot reach it)"
        )
    s, _ = _forearms_and_products(geometry, p, q)
    mode = _working_mode(geometry, s)
    if not np.all(mode):
        raise UnreachablePointError(
            f"point {xyz[_first(~mode)].tolist()} is outside the workspace (only the other "
            "assembly mode, plate above its elbows' plane, reaches it)"
        )
    return p, q


def reachable(geometry: DeltaGeometry, xyz: ArrayLike) -> NDArray[np.bool_]:
    """Mask of the task-frame points that :func:`inverse` accepts, shape (...)."""
    p = geometry.task_to_base(_check_points(xyz))
    q, ok = _solve_arm_angles(geometry, p)
    s, _ = _forearms_and_products(geometry, p, q)
    return np.all(ok, axis=-1) & _working_mode(geometry, s)


def inverse(geometry: DeltaGeometry, xyz: ArrayLike) -> FloatArray:
    """Joint angles (rad) that put the plate centre at task-frame ``xyz`` (m).

    Each arm closes ``|p + r u_i - E_i(q_i)| = L_b`` (Table 1 lengths), which reduces to
    ``A cos q + B sin q = C`` with ``A = -2 L_a x``, ``B = 2 L_a z``,
    ``C = L_b^2 - L_a^2 - x^2 - y^2 - z^2`` in the arm's axes; the elbow-out branch
    ``q = atan2(B, A) + acos(C / sqrt(A^2 + B^2))`` is returned, in (-pi, pi].

    Only the working assembly mode is accepted: the plate below the plane of the sphere
    centres ``C_i = E_i - r u_i`` (normal ``(C_2 - C_1) x (C_3 - C_1)``), the mode of the
    robot at rest, which it cannot leave without crossing a parallel singularity; this is
    the mode :func:`forward` returns, so ``forward(inverse(p)) == p``.
    Raises :class:`UnreachablePointError` outside the workspace.
    """
    xyz = _check_points(xyz)
    return _inverse_checked(geometry, xyz)[1]


def forward(geometry: DeltaGeometry, q: ArrayLike) -> FloatArray:
    """Task-frame plate position (m) for joint angles ``q`` (rad).

    The plate centre lies on the three spheres of radius ``L_b`` centred at
    ``C_i = E_i - r u_i``; of their two intersections, mirror images about the centres'
    plane, the one of the working assembly mode is returned (below the plane, with the
    plane's normal ``(C_2 - C_1) x (C_3 - C_1)`` oriented by ``assembly_sign``).
    Raises :class:`UnreachablePointError` when the spheres do not meet and
    :class:`SingularConfigurationError` when their centres are collinear.
    """
    q = _check_joints(q)
    g = geometry
    centres = g.elbows(q) - g.plate_radius * g.radial  # (..., 3, 3)
    c1, c2, c3 = centres[..., 0, :], centres[..., 1, :], centres[..., 2, :]
    ex_raw = c2 - c1
    t = c3 - c1
    d = np.linalg.norm(ex_raw, axis=-1, keepdims=True)
    # Collinear centres: the cross product vanishes relative to the triangle's size.
    area = np.linalg.norm(np.cross(ex_raw, t), axis=-1, keepdims=True)
    degenerate = ~(area > 1e-12 * g.forearm**2)
    if np.any(degenerate):
        raise SingularConfigurationError(
            f"sphere centres are collinear at q={q[_first(degenerate)[:-1]].tolist()}"
        )
    ex = ex_raw / d
    i = np.sum(ex * t, axis=-1, keepdims=True)
    ey_raw = t - i * ex
    ey = ey_raw / np.linalg.norm(ey_raw, axis=-1, keepdims=True)
    ez = np.cross(ex, ey)
    j = np.sum(ey * t, axis=-1, keepdims=True)
    lb = g.forearm
    px = d / 2.0
    py = (i**2 + j**2 - 2.0 * i * px) / (2.0 * j)
    pz2 = lb**2 - px**2 - py**2
    if np.any(pz2 < 0.0):
        raise UnreachablePointError(
            f"joint angles {q[_first(pz2 < 0.0)[:-1]].tolist()} do not close the loops"
        )
    pz = np.sqrt(pz2)
    cand1 = c1 + px * ex + py * ey + pz * ez
    cand2 = c1 + px * ex + py * ey - pz * ez
    # ez is along (C2 - C1) x (C3 - C1): the working mode is on its negative side.
    p = cand2 if geometry.assembly_sign > 0 else cand1
    return geometry.base_to_task(p)


def _upper_arm_derivatives(
    geometry: DeltaGeometry, q: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """``b_i = dE_i/dq_i`` and ``c_i = d^2E_i/dq_i^2`` (base frame), each (..., 3, 3)."""
    g = geometry
    qe = q[..., :, None]
    ez = np.array([0.0, 0.0, 1.0])
    b = g.upper_arm * (-np.sin(qe) * g.radial - np.cos(qe) * ez)
    c = g.upper_arm * (-np.cos(qe) * g.radial + np.sin(qe) * ez)
    return b, c


def _constraint_terms(geometry: DeltaGeometry, q: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Rows ``s_i = P_i - E_i`` (forearm vectors) and the scalars ``s_i . dE_i/dq_i``."""
    g = geometry
    p = g.task_to_base(forward(g, q))
    return _forearms_and_products(g, p, q)


def _forearms_and_products(
    geometry: DeltaGeometry, p_base: FloatArray, q: FloatArray
) -> tuple[FloatArray, FloatArray]:
    g = geometry
    attach = p_base[..., None, :] + g.plate_radius * g.radial
    s = attach - g.elbows(q)  # (..., 3, 3)
    b, _ = _upper_arm_derivatives(g, q)
    return s, np.sum(s * b, axis=-1)


def _measures(
    geometry: DeltaGeometry, s: FloatArray, sb: FloatArray
) -> tuple[FloatArray, FloatArray]:
    serial = np.min(np.abs(sb), axis=-1) / (geometry.upper_arm * geometry.forearm)
    parallel = np.abs(np.linalg.det(s)) / geometry.forearm**3
    return serial, parallel


def _raise_if_singular(serial: FloatArray, parallel: FloatArray, *, check_parallel: bool) -> None:
    if np.any(serial < SERIAL_SINGULARITY_TOL):
        raise SingularConfigurationError(
            f"serial singularity (measure {np.min(serial):.2e} < {SERIAL_SINGULARITY_TOL:g}): "
            "an upper arm and its forearm are aligned"
        )
    if check_parallel and np.any(parallel < PARALLEL_SINGULARITY_TOL):
        raise SingularConfigurationError(
            f"parallel singularity (measure {np.min(parallel):.2e} < "
            f"{PARALLEL_SINGULARITY_TOL:g}): the forearms are nearly coplanar"
        )


def conditioning(geometry: DeltaGeometry, q: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Distances from the two singularity types, both dimensionless in [0, 1].

    Returns ``(serial, parallel)``: ``serial`` is ``min_i |s_i . b_i| / (L_a L_b)`` (0 when an
    upper arm and its forearm are aligned), ``parallel`` is ``|det J_x| / L_b^3`` (0 when the
    forearms become coplanar).
    """
    q = _check_joints(q)
    return _measures(geometry, *_constraint_terms(geometry, q))


def jacobian(geometry: DeltaGeometry, q: ArrayLike) -> FloatArray:
    """``J = dp/dq`` (m/rad), shape (..., 3, 3): ``J_x p_dot = J_q q_dot``, ``J = J_x^-1 J_q``.

    ``J_x`` has rows ``s_i = P_i - E_i`` and ``J_q = diag(s_i . dE_i/dq_i)`` (the time
    derivative of the closure ``|s_i|^2 = L_b^2``).
    Raises :class:`SingularConfigurationError` near either singularity type.
    """
    q = _check_joints(q)
    s, sb = _constraint_terms(geometry, q)
    _raise_if_singular(*_measures(geometry, s, sb), check_parallel=True)
    return np.linalg.solve(s, sb[..., :, None] * np.eye(3))


def inverse_jacobian(geometry: DeltaGeometry, q: ArrayLike) -> FloatArray:
    """``dq/dp`` (rad/m) = ``J_q^-1 J_x``, shape (..., 3, 3).

    Raises :class:`SingularConfigurationError` near either singularity type (at a parallel
    singularity this matrix exists but is rank-deficient: the plate is not controlled).
    """
    q = _check_joints(q)
    s, sb = _constraint_terms(geometry, q)
    _raise_if_singular(*_measures(geometry, s, sb), check_parallel=True)
    return s / sb[..., :, None]


def jacobian_derivative(geometry: DeltaGeometry, q: ArrayLike, qd: ArrayLike) -> FloatArray:
    """Analytic ``J_dot = dJ/dt`` (m/rad/s) along the joint velocity ``qd``, shape (..., 3, 3).

    From ``J_x J = J_q``: ``J_dot = J_x^-1 (J_q_dot - J_x_dot J)`` with rows of ``J_x_dot``
    ``s_i_dot = p_dot - b_i q_dot_i`` (``p_dot = J q_dot``) and
    ``J_q_dot = diag(s_i_dot . b_i + s_i . c_i q_dot_i)``, ``c_i = d^2 E_i / dq_i^2``.
    """
    q = _check_joints(q)
    qd = _check_joints(qd, "joint velocities")
    g = geometry
    s, sb = _constraint_terms(g, q)
    _raise_if_singular(*_measures(g, s, sb), check_parallel=True)
    jq = sb[..., :, None] * np.eye(3)
    jac = np.linalg.solve(s, jq)
    b, c = _upper_arm_derivatives(g, q)
    p_dot = np.einsum("...ij,...j->...i", jac, qd)
    s_dot = p_dot[..., None, :] - b * qd[..., :, None]
    jq_dot = (np.sum(s_dot * b, axis=-1) + np.sum(s * c, axis=-1) * qd)[..., :, None] * np.eye(3)
    return np.linalg.solve(s, jq_dot - s_dot @ jac)


def inverse_with_derivatives(
    geometry: DeltaGeometry, xyz: ArrayLike, xyz_dot: ArrayLike, xyz_ddot: ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Joint position, velocity and acceleration for a Cartesian ``(p, p_dot, p_ddot)``.

    Per arm, differentiating ``|s_i|^2 = L_b^2`` (``s_i = P_i - E_i``) once and twice:

    * ``q_dot_i = s_i . p_dot / (s_i . b_i)``  (= ``J^-1 p_dot``)
    * ``q_ddot_i = (s_i . p_ddot + |s_i_dot|^2 - (s_i . c_i) q_dot_i^2) / (s_i . b_i)``
      with ``s_i_dot = p_dot - b_i q_dot_i``  (= ``J^-1 (p_ddot - J_dot q_dot)``)

    where ``b_i``, ``c_i`` are the first and second derivatives of the elbow ``E_i`` with
    respect to ``q_i``. All arrays (..., 3). Raises :class:`UnreachablePointError` or
    :class:`SingularConfigurationError` (either type), never returns NaN.
    """
    xyz = _check_points(xyz)
    vel = _check_points(xyz_dot, "velocities")
    acc = _check_points(xyz_ddot, "accelerations")
    g = geometry
    p = g.task_to_base(xyz)
    p, q = _inverse_checked(g, xyz)
    s, sb = _forearms_and_products(g, p, q)
    _raise_if_singular(*_measures(g, s, sb), check_parallel=True)
    b, c = _upper_arm_derivatives(g, q)
    qd = np.einsum("...ij,...j->...i", s, vel) / sb
    s_dot = vel[..., None, :] - b * qd[..., :, None]
    qdd = (
        np.einsum("...ij,...j->...i", s, acc)
        + np.sum(s_dot * s_dot, axis=-1)
        - np.sum(s * c, axis=-1) * qd**2
    ) / sb
    return q, qd, qdd


class PointInverseKinematics:
    """:func:`inverse_with_derivatives` for one point, in plain ``math`` (no NumPy call).

    Built once per geometry; :meth:`solve` then costs a few microseconds, allocates only
    small tuples, and gives the same floats for the same inputs on every call. It agrees
    with the vectorised function to rounding (about 1e-15 rad).
    """

    __slots__ = (
        "_arms", "_c0", "_la", "_lb", "_mode", "_offset", "_parallel_min", "_serial_min", "_z0",
    )

    def __init__(self, geometry: DeltaGeometry) -> None:
        self._arms = tuple((math.cos(a), math.sin(a)) for a in geometry.arm_angles)
        self._la = float(geometry.upper_arm)
        self._lb = float(geometry.forearm)
        self._offset = float(geometry.plate_radius - geometry.base_radius)
        self._z0 = float(geometry.task_frame_z)
        self._c0 = self._lb**2 - self._la**2
        self._serial_min = SERIAL_SINGULARITY_TOL * self._la * self._lb
        self._parallel_min = PARALLEL_SINGULARITY_TOL * self._lb**3
        self._mode = geometry.assembly_sign

    def solve(
        self, p: tuple[float, float, float], v: tuple[float, float, float],
        a: tuple[float, float, float],
    ) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
        """``(q, q_dot, q_ddot)`` as 3-tuples of floats for task-frame ``p``, ``v``, ``a``."""
        la = self._la
        px, py = p[0], p[1]
        z = p[2] + self._z0
        vx, vy, vz = v
        ax, ay, az = a
        q_out = []
        qd_out = []
        qdd_out = []
        rows = []
        for cu, su in self._arms:
            x = px * cu + py * su + self._offset
            y = py * cu - px * su
            big_a = -2.0 * la * x
            big_b = 2.0 * la * z
            rho = math.hypot(big_a, big_b)
            big_c = self._c0 - x * x - y * y - z * z
            if not (rho > 0.0 and abs(big_c) <= rho):
                raise UnreachablePointError(
                    f"point {list(p)} is outside the workspace (or not finite)"
                )
            q = math.atan2(big_b, big_a) + math.acos(big_c / rho)
            if q > math.pi:
                q -= 2.0 * math.pi
            cq = math.cos(q)
            sq = math.sin(q)
            # forearm s = P - E in the arm's (radial, tangential, z) axes
            sx = x - la * cq
            sz = z + la * sq
            sb = -la * (x * sq + z * cq)  # s . b
            if abs(sb) < self._serial_min:
                raise SingularConfigurationError(
                    f"serial singularity at point {list(p)}: an upper arm and its forearm "
                    "are aligned"
                )
            vr = vx * cu + vy * su
            vt = vy * cu - vx * su
            qd = (sx * vr + y * vt + sz * vz) / sb
            dsx = vr + la * sq * qd
            dsz = vz + la * cq * qd
            sc = la * (sz * sq - sx * cq)  # s . c
            ar = ax * cu + ay * su
            at = ay * cu - ax * su
            qdd = (sx * ar + y * at + sz * az + dsx * dsx + vt * vt + dsz * dsz
                   - sc * qd * qd) / sb
            q_out.append(q)
            qd_out.append(qd)
            qdd_out.append(qdd)
            rows.append((sx * cu - y * su, sx * su + y * cu, sz))
        (a1, a2, a3), (b1, b2, b3), (c1, c2, c3) = rows
        det = a1 * (b2 * c3 - b3 * c2) - a2 * (b1 * c3 - b3 * c1) + a3 * (b1 * c2 - b2 * c1)
        if self._mode * det > 0.0:
            raise UnreachablePointError(
                f"point {list(p)} is outside the workspace (only the other assembly mode, "
                "plate above its elbows' plane, reaches it)"
            )
        if abs(det) < self._parallel_min:
            raise SingularConfigurationError(
                f"parallel singularity at point {list(p)}: the forearms are nearly coplanar"
            )
        return tuple(q_out), tuple(qd_out), tuple(qdd_out)
