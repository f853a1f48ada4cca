"""Delta kinematics (delta_traj.kinematics): IK/FK, Jacobians, errors, the paper's path."""

from __future__ import annotations

import math

import numpy as np
import pytest

from delta_common.config import ConfigError, load_robot, load_scenarios
from delta_traj import kinematics as kin
from delta_traj.trajectory import PickAndPlaceTrajectory, path_conditioning, scenario_names

#: Margin kept from both singularity types along the paper's path (measures in [0, 1]).
PATH_SINGULARITY_MARGIN = 0.3
#: Radius (m) of the tube around the path where FK(IK(p)) = p is checked.
TUBE_RADIUS = 0.02


@pytest.fixture(scope="module")
def robot() -> dict:
    return load_robot()


@pytest.fixture(scope="module")
def geometry(robot: dict) -> kin.DeltaGeometry:
    return kin.DeltaGeometry.from_config(robot)


@pytest.fixture(scope="module")
def path_samples() -> np.ndarray:
    """The paper's path (scenario 1), every 5 ms."""
    traj = PickAndPlaceTrajectory.from_config(load_scenarios(), "scenario1")
    return traj.cartesian(np.arange(0.0, traj.duration, 5e-3))[0]


@pytest.fixture(scope="module")
def path_box(path_samples) -> tuple[np.ndarray, np.ndarray]:
    """Bounding box of the paper's path (waypoints and arcs)."""
    return path_samples.min(axis=0), path_samples.max(axis=0)


@pytest.fixture(scope="module")
def path_tube(path_samples) -> np.ndarray:
    """A ball of grid offsets (4 mm pitch, radius TUBE_RADIUS) around every path sample."""
    offsets = grid(np.full(3, -TUBE_RADIUS), np.full(3, TUBE_RADIUS), (11, 11, 11))
    offsets = offsets[np.linalg.norm(offsets, axis=1) <= TUBE_RADIUS + 1e-12]
    return (path_samples[::2, None, :] + offsets[None, :, :]).reshape(-1, 3)


def grid(lo: np.ndarray, hi: np.ndarray, n: tuple[int, int, int]) -> np.ndarray:
    axes = [np.linspace(lo[i], hi[i], n[i]) for i in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def random_path_points(path_box, n: int, seed: int = 1) -> np.ndarray:
    lo, hi = path_box
    return np.random.default_rng(seed).uniform(lo, hi, size=(n, 3))


# ----------------------------------------------------------------------- IK / FK


def test_fk_of_ik_is_identity_around_the_path(geometry, path_tube):
    points = path_tube
    assert len(points) > 5000
    assert kin.reachable(geometry, points).all(), "2 cm around the path is all reachable"
    q = kin.inverse(geometry, points)
    assert np.all(np.isfinite(q))
    np.testing.assert_allclose(kin.forward(geometry, q), points, rtol=0, atol=1e-9)


def test_fk_of_ik_is_identity_over_the_wider_workspace(geometry):
    points = grid(np.array([-0.15, -0.15, -0.12]), np.array([0.15, 0.15, 0.10]), (25, 25, 12))
    ok = kin.reachable(geometry, points)
    assert 0.3 < ok.mean() < 1.0, "the grid must cross the workspace boundary"
    q = kin.inverse(geometry, points[ok])
    np.testing.assert_allclose(kin.forward(geometry, q), points[ok], rtol=0, atol=1e-9)
    for point in points[~ok][::50]:
        with pytest.raises(kin.UnreachablePointError):
            kin.inverse(geometry, point)


def test_ik_of_fk_is_identity(geometry, path_box):
    q = kin.inverse(geometry, random_path_points(path_box, 200))
    q2 = kin.inverse(geometry, kin.forward(geometry, q))
    np.testing.assert_allclose(q2, q, rtol=0, atol=1e-9)


def test_ik_is_elbow_out_and_symmetric(geometry):
    """On the axis the three arms are equal; the elbows are outside the shoulders."""
    q = kin.inverse(geometry, [0.0, 0.0, 0.0])
    np.testing.assert_allclose(q, q[0], atol=1e-12)
    elbows = geometry.elbows(q)
    assert np.all(np.linalg.norm(elbows[:, :2], axis=1) > geometry.base_radius)


def test_vectorised_shapes(geometry, path_box):
    points = random_path_points(path_box, 24).reshape(2, 3, 4, 3)
    q = kin.inverse(geometry, points)
    assert q.shape == (2, 3, 4, 3)
    assert kin.forward(geometry, q).shape == (2, 3, 4, 3)
    assert kin.jacobian(geometry, q).shape == (2, 3, 4, 3, 3)
    serial, parallel = kin.conditioning(geometry, q)
    assert serial.shape == parallel.shape == (2, 3, 4)
    np.testing.assert_array_equal(kin.inverse(geometry, points[1, 2, 3]), q[1, 2, 3])


# ----------------------------------------------------------------------- Jacobians


def test_jacobian_matches_central_differences(geometry, path_box):
    q = kin.inverse(geometry, random_path_points(path_box, 50))
    jac = kin.jacobian(geometry, q)
    h = 1e-6
    for j in range(3):
        dq = np.zeros(3)
        dq[j] = h
        fd = (kin.forward(geometry, q + dq) - kin.forward(geometry, q - dq)) / (2 * h)
        np.testing.assert_allclose(jac[..., j], fd, rtol=0, atol=1e-8)


def test_inverse_jacobian_is_the_inverse(geometry, path_box):
    q = kin.inverse(geometry, random_path_points(path_box, 50))
    prod = kin.inverse_jacobian(geometry, q) @ kin.jacobian(geometry, q)
    np.testing.assert_allclose(prod, np.broadcast_to(np.eye(3), prod.shape), atol=1e-12)


def test_jacobian_derivative_matches_central_differences(geometry, path_box):
    rng = np.random.default_rng(3)
    q = kin.inverse(geometry, random_path_points(path_box, 50))
    qd = rng.normal(scale=2.0, size=q.shape)
    jdot = kin.jacobian_derivative(geometry, q, qd)
    h = 1e-6
    fd = (kin.jacobian(geometry, q + h * qd) - kin.jacobian(geometry, q - h * qd)) / (2 * h)
    np.testing.assert_allclose(jdot, fd, rtol=0, atol=1e-6 * np.abs(jdot).max())


def random_motion(geometry, path_box, n: int, seed: int) -> tuple[np.ndarray, ...]:
    """``n`` random path points with random velocities and accelerations (``seed`` for
    the latter), and their joint positions, velocities and accelerations."""
    rng = np.random.default_rng(seed)
    p = random_path_points(path_box, n)
    v = rng.normal(size=p.shape)
    a = rng.normal(scale=10.0, size=p.shape)
    return (p, v, a, *kin.inverse_with_derivatives(geometry, p, v, a))


def test_velocity_and_acceleration_ik_equal_the_jacobian_formulas(geometry, path_box):
    p, v, a, q, qd, qdd = random_motion(geometry, path_box, 100, seed=4)
    np.testing.assert_array_equal(q, kin.inverse(geometry, p))
    jac = kin.jacobian(geometry, q)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", jac, qd), v, atol=1e-12)
    jdot = kin.jacobian_derivative(geometry, q, qd)
    rhs = (a - np.einsum("nij,nj->ni", jdot, qd))[..., None]
    np.testing.assert_allclose(np.linalg.solve(jac, rhs)[..., 0], qdd,
                               atol=1e-10 * np.abs(qdd).max())


def test_velocity_and_acceleration_ik_match_finite_differences_along_a_curve(geometry):
    """p(t) = p0 + v0 t + a0 t^2 / 2: q(t) by position IK only, differentiated numerically."""
    p0, v0, a0 = np.array([0.05, -0.02, 0.01]), np.array([0.4, -0.7, 0.3]), np.array([3.0, 5, -8])
    t = np.array([-2e-4, -1e-4, 0.0, 1e-4, 2e-4])
    q = kin.inverse(geometry, p0 + v0 * t[:, None] + 0.5 * a0 * t[:, None] ** 2)
    h = 1e-4
    qd_fd = (q[3] - q[1]) / (2 * h)
    qdd_fd = (q[3] - 2 * q[2] + q[1]) / h**2
    _, qd, qdd = kin.inverse_with_derivatives(geometry, p0, v0, a0)
    np.testing.assert_allclose(qd, qd_fd, rtol=1e-6)
    np.testing.assert_allclose(qdd, qdd_fd, rtol=1e-4)


def test_point_kernel_agrees_with_vectorised_and_is_deterministic(geometry, path_box):
    p, v, a, q, qd, qdd = random_motion(geometry, path_box, 200, seed=5)
    point = kin.PointInverseKinematics(geometry)
    for n in range(len(p)):
        args = (tuple(p[n]), tuple(v[n]), tuple(a[n]))
        first = point.solve(*args)
        assert point.solve(*args) == first  # same inputs, same floats
        np.testing.assert_allclose(first[0], q[n], rtol=0, atol=1e-14)
        np.testing.assert_allclose(first[1], qd[n], rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(first[2], qdd[n], rtol=1e-12, atol=1e-12)


# ----------------------------------------------------------------------- errors


@pytest.mark.parametrize("point", [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 0.0, -0.5],
                                   [0.3, 0.3, 0.0]])
def test_unreachable_point_raises_named_error(geometry, point):
    with pytest.raises(kin.UnreachablePointError, match="outside the workspace"):
        kin.inverse(geometry, point)
    batch = np.array([[0.03, 0.05, 0.0], point])
    with pytest.raises(kin.UnreachablePointError):
        kin.inverse(geometry, batch)
    with pytest.raises(kin.UnreachablePointError):
        kin.inverse_with_derivatives(geometry, batch, np.zeros(3), np.zeros(3))
    with pytest.raises(kin.UnreachablePointError):
        kin.PointInverseKinematics(geometry).solve(tuple(point), (0, 0, 0), (0, 0, 0))
    assert not kin.reachable(geometry, batch)[1]


def test_forward_of_joint_angles_that_do_not_close_raises(geometry):
    # ... and no floating-point warning on the way
    with np.errstate(all="raise"), pytest.raises(kin.UnreachablePointError, match="do not close"):
            kin.forward(geometry, [0.0, 0.0, 0.0])  # elbows too far apart for the forearms


def _serial_singular_point(geometry: kin.DeltaGeometry, elbow_angle: float) -> np.ndarray:
    """Plate centre on the axis with every forearm at ``elbow_angle`` from its upper arm."""
    g = geometry
    reach = math.sqrt(g.upper_arm**2 + g.forearm**2 + 2 * g.upper_arm * g.forearm
                      * math.cos(elbow_angle))
    radial = g.base_radius - g.plate_radius
    return np.array([0.0, 0.0, -math.sqrt(reach**2 - radial**2) - g.task_frame_z])


def test_serial_singularity_raises_named_error(geometry):
    point = _serial_singular_point(geometry, 2e-4)  # arms nearly stretched
    q = kin.inverse(geometry, point)  # still reachable
    serial, _ = kin.conditioning(geometry, q)
    assert serial < kin.SERIAL_SINGULARITY_TOL
    for call in (lambda: kin.jacobian(geometry, q), lambda: kin.inverse_jacobian(geometry, q),
                 lambda: kin.jacobian_derivative(geometry, q, np.ones(3)),
                 lambda: kin.inverse_with_derivatives(geometry, point, np.ones(3), np.ones(3)),
                 lambda: kin.PointInverseKinematics(geometry).solve(tuple(point), (0, 0, 0),
                                                                     (0, 0, 0))):
        with pytest.raises(kin.SingularConfigurationError, match="serial"):
            call()
    # fully stretched (and beyond): outside the workspace, never NaN
    with pytest.raises(kin.UnreachablePointError):
        kin.inverse(geometry, point - [0.0, 0.0, 1e-6])


def test_parallel_singularity_raises_named_error(geometry):
    """Equal joint angles with the forearms horizontal: the plate's two assembly modes meet."""
    g = geometry
    q_flat = math.acos((g.forearm - g.base_radius + g.plate_radius) / g.upper_arm)
    q = np.full(3, q_flat + 1e-8)
    point = kin.forward(geometry, q)
    _, parallel = kin.conditioning(geometry, q)
    assert parallel < kin.PARALLEL_SINGULARITY_TOL
    for call in (lambda: kin.jacobian(geometry, q), lambda: kin.inverse_jacobian(geometry, q),
                 lambda: kin.inverse_with_derivatives(geometry, point, np.ones(3), np.ones(3)),
                 lambda: kin.PointInverseKinematics(geometry).solve(tuple(point), (0, 0, 0),
                                                                     (0, 0, 0))):
        with pytest.raises(kin.SingularConfigurationError, match="parallel"):
            call()


@pytest.mark.parametrize("bad", [[0.0, 0.0], np.zeros((4, 2)), [0.0, np.nan, 0.0],
                                 [np.inf, 0.0, 0.0], "abc", [[0.0, 0.0, 0.0], [1.0]]])
def test_bad_input_raises_value_error(geometry, bad):
    for call in (kin.inverse, kin.forward, kin.jacobian, kin.inverse_jacobian,
                 kin.conditioning, kin.reachable):
        with pytest.raises(ValueError) as info:
            call(geometry, bad)
        assert not isinstance(info.value, kin.KinematicsError)
    with pytest.raises(ValueError):
        kin.inverse_with_derivatives(geometry, [0.03, 0.05, 0.0], bad, np.zeros(3))
    with pytest.raises(ValueError):
        kin.jacobian_derivative(geometry, [1.1, 1.1, 1.1], bad)


def test_geometry_from_config_errors(robot):
    broken = {**robot, "geometry": {k: v for k, v in robot["geometry"].items()
                                    if k != "forearm"}}
    with pytest.raises(ConfigError, match=r"geometry\.forearm: missing"):
        kin.DeltaGeometry.from_config(broken)
    negative = {**robot, "geometry": {**robot["geometry"], "base_radius": -0.1}}
    with pytest.raises(ConfigError, match=r"geometry\.base_radius: must be > 0"):
        kin.DeltaGeometry.from_config(negative)
    same = {**robot, "geometry": {**robot["geometry"], "arm_angles_deg": [0.0, 0.0, 0.0]}}
    with pytest.raises(ConfigError, match=r"geometry\.arm_angles_deg"):
        kin.DeltaGeometry.from_config(same)


# ----------------------------------------------------------------------- the paper's path


@pytest.mark.parametrize("scenario", scenario_names(load_scenarios()))
def test_paper_path_is_reachable_away_from_singularities(geometry, robot, scenario):
    traj = PickAndPlaceTrajectory.from_config(load_scenarios(), scenario)
    worst = path_conditioning(geometry, traj, step=2e-4)
    print(f"\n{scenario}: min serial measure {worst.min_serial:.4f}, "
          f"min parallel measure {worst.min_parallel:.4f}, q in [{worst.q_min.min():.4f}, "
          f"{worst.q_max.max():.4f}] rad")
    assert worst.min_serial > PATH_SINGULARITY_MARGIN
    assert worst.min_parallel > PATH_SINGULARITY_MARGIN
    limits = robot["joint_limits"]
    assert np.all(worst.q_min > limits["lower"]) and np.all(worst.q_max < limits["upper"])
