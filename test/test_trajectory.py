"""The pick-and-place trajectory and its joint reference (delta_traj.trajectory)."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from delta_common.config import ConfigError, load_robot, load_scenarios
from delta_common.timebase import step_time
from delta_traj import trajectory as tj
from delta_traj.kinematics import (
    DeltaGeometry,
    UnreachablePointError,
    inverse,
    inverse_with_derivatives,
)

SCENARIO_LIMITS = {"scenario1": 10.0, "scenario2": 15.0}  # m/s^2, paper section 4.1


@pytest.fixture(scope="module")
def cfg() -> dict:
    return load_scenarios()


@pytest.fixture(scope="module")
def geometry() -> DeltaGeometry:
    return DeltaGeometry.from_config(load_robot())


@pytest.fixture(scope="module", params=list(SCENARIO_LIMITS))
def traj(request, cfg) -> tj.PickAndPlaceTrajectory:
    return tj.PickAndPlaceTrajectory.from_config(cfg, request.param)


def with_path(cfg: dict, scenario: str = "scenario1", **overrides) -> dict:
    out = copy.deepcopy(cfg)
    out["scenarios"][scenario].update(overrides)
    return out


def point(cfg: dict, name: str) -> np.ndarray:
    return np.array(cfg["path"][f"point_{name}"], dtype=float)


# ----------------------------------------------------------------------- configuration


def test_scenario_names_and_unknown_scenario(cfg):
    assert tj.scenario_names(cfg) == ["scenario1", "scenario2"]
    with pytest.raises(tj.UnknownScenarioError, match=r"'scenario3'.*scenario1, scenario2"):
        tj.PickAndPlaceTrajectory.from_config(cfg, "scenario3")
    assert issubclass(tj.UnknownScenarioError, ConfigError)


def test_path_follows_the_paper_sequence(cfg, traj):
    names = cfg["path"]["sequence"]
    assert names == ["a", "b", "a", "c", "a"]
    expected = [point(cfg, n) for n in names]
    assert len(traj.moves) == 4
    for move, a, b in zip(traj.moves, expected[:-1], expected[1:], strict=True):
        np.testing.assert_array_equal(move.start, a)
        np.testing.assert_array_equal(move.end, b)
        p, v, acc = traj.cartesian(move.t_end)  # t_end rounds to tau = 1 - ulp or 1
        np.testing.assert_allclose(p, b, atol=1e-15)
        np.testing.assert_allclose(v, 0.0, atol=1e-14)
        np.testing.assert_allclose(acc, 0.0, atol=1e-12)
    # timeline: initial rest, moves separated by dwell, final rest
    path = cfg["path"]
    assert traj.moves[0].t_start == path["initial_rest"]
    for m0, m1 in zip(traj.moves[:-1], traj.moves[1:], strict=True):
        assert m1.t_start == pytest.approx(m0.t_end + path["dwell"], abs=1e-12)
    assert traj.duration == pytest.approx(traj.moves[-1].t_end + path["final_rest"], abs=1e-12)


def test_durations_scale_with_the_square_root_of_the_acceleration(cfg):
    t1 = tj.PickAndPlaceTrajectory.from_config(cfg, "scenario1")
    t2 = tj.PickAndPlaceTrajectory.from_config(cfg, "scenario2")
    for m1, m2 in zip(t1.moves, t2.moves, strict=True):
        assert m2.duration / m1.duration == pytest.approx(math.sqrt(10.0 / 15.0), rel=1e-9)


def test_cycles_dwell_and_custom_waypoints(cfg):
    base = tj.PickAndPlaceTrajectory.from_config(cfg, "scenario1")
    twice = tj.PickAndPlaceTrajectory.from_config(with_path(cfg, cycles=2), "scenario1")
    assert len(twice.moves) == 8
    assert [m.duration for m in twice.moves] == [m.duration for m in base.moves] * 2
    assert twice.duration == pytest.approx(
        2 * base.duration - base.initial_rest - base.final_rest + base.dwell, abs=1e-12)
    custom = with_path(cfg, dwell=0.0, initial_rest=0.0, final_rest=0.5,
                       waypoints={"d": [0.0, 0.0, 0.0]}, sequence=["a", "d", "b"])
    t3 = tj.PickAndPlaceTrajectory.from_config(custom, "scenario1")
    assert len(t3.moves) == 2 and t3.moves[1].t_start == t3.moves[0].t_end
    np.testing.assert_array_equal(t3.cartesian(t3.moves[0].t_end)[0], [0.0, 0.0, 0.0])
    assert t3.duration == pytest.approx(t3.moves[-1].t_end + 0.5)


@pytest.mark.parametrize("override, match", [
    ({"dwell": -0.1}, "dwell"),
    ({"cycles": 0}, "cycles"),
    ({"cycles": 1.5}, "cycles"),
    ({"cycles": "two"}, "cycles"),
    ({"time_law": "trapezoid"}, "time_law"),
    ({"sequence": ["a", "z"]}, "unknown waypoints"),
    ({"sequence": ["a"]}, "sequence"),
    ({"sequence": ["a", "b"], "cycles": 2}, "ends where it starts"),
    ({"sequence": ["a", "a"], "transit_height": 0.0}, "no motion"),
    ({"peak_acceleration": 0.0}, "peak_acceleration"),
    ({"peak_acceleration": float("nan")}, "peak_acceleration"),
    ({"transit_height": -0.01}, "transit_height"),
    ({"waypoints": {"a": [0.0, 0.0]}}, "waypoints.a"),
])
def test_bad_configuration_raises_a_named_error(cfg, override, match):
    with pytest.raises(tj.TrajectoryConfigError, match=match):
        tj.PickAndPlaceTrajectory.from_config(with_path(cfg, **override), "scenario1")


def test_missing_peak_acceleration(cfg):
    broken = copy.deepcopy(cfg)
    broken["scenarios"]["scenario1"] = {}
    with pytest.raises(tj.TrajectoryConfigError, match="peak_acceleration"):
        tj.PickAndPlaceTrajectory.from_config(broken, "scenario1")


# ----------------------------------------------------------------------- shape of the path


def test_transit_arc_is_the_semi_ellipse_through_the_two_points(cfg, traj):
    h = cfg["path"]["transit_height"]
    for move in traj.moves:
        a, b = np.array(move.start), np.array(move.end)
        t = np.linspace(move.t_start, move.t_end, 801)
        p = traj.cartesian(t)[0]
        chord = b - a
        horizontal = chord[:2] / np.linalg.norm(chord[:2])
        # in the vertical plane through a and b
        cross = (p[:, :2] - a[:2]) @ np.array([-horizontal[1], horizontal[0]])
        np.testing.assert_allclose(cross, 0.0, atol=1e-15)
        # progress along the chord u in [0, 1] and height above the chord
        u = (p[:, :2] - a[:2]) @ horizontal / np.linalg.norm(chord[:2])
        above = p[:, 2] - (a[2] + chord[2] * u)
        assert above.min() >= -1e-15
        np.testing.assert_allclose(((2 * u - 1) ** 2 + (above / h) ** 2), 1.0, atol=1e-12)
        # the arc's top above the chord is the transit height, at mid course
        mid = traj.cartesian(move.t_start + 0.5 * move.duration)[0]
        np.testing.assert_allclose(mid, 0.5 * (a + b) + [0.0, 0.0, h], atol=1e-14)


def test_holds_at_the_ends_and_starts_and_ends_at_rest(cfg, traj):
    first, last = point(cfg, "a"), point(cfg, "a")
    for t in (-5.0, 0.0, traj.moves[0].t_start):
        p, v, a = traj.cartesian(t)
        np.testing.assert_array_equal(p, first)
        np.testing.assert_array_equal(v, 0.0)
        np.testing.assert_array_equal(a, 0.0)
    for t in (traj.moves[-1].t_end + 1e-12, traj.duration + 1e-12, traj.duration + 10.0):
        p, v, a = traj.cartesian(t)
        np.testing.assert_allclose(p, last, atol=1e-15)
        np.testing.assert_array_equal(v, 0.0)
        np.testing.assert_array_equal(a, 0.0)


# ----------------------------------------------------------------------- time law


def test_peak_acceleration_equals_the_scenario_limit(traj):
    limit = SCENARIO_LIMITS[traj.name]
    t = np.arange(0.0, traj.duration, 2e-5)
    acc = np.linalg.norm(traj.cartesian(t)[2], axis=-1)
    print(f"\n{traj.name}: duration {traj.duration:.4f} s, moves "
          f"{[round(m.duration, 4) for m in traj.moves]} s, sampled peak {acc.max():.6f} m/s^2")
    assert abs(acc.max() - limit) <= 0.01 * limit
    for move in traj.moves:  # every move reaches the limit, none exceeds it
        inside = (t >= move.t_start) & (t <= move.t_end)
        assert abs(acc[inside].max() - limit) <= 0.01 * limit
        assert move.peak_acceleration == pytest.approx(limit, rel=1e-9)
    assert acc.max() <= limit * (1 + 1e-9)


@pytest.mark.parametrize("law", list(tj.TIME_LAWS))
def test_time_laws_are_rest_to_rest(law):
    f = tj.TIME_LAWS[law]
    s0, s1, s2 = f(0.0, math)
    e0, e1, e2 = f(1.0, math)
    assert (s0, s1, s2) == (0.0, 0.0, 0.0)
    assert e0 == pytest.approx(1.0, abs=1e-15)
    assert abs(e1) < 1e-14 and abs(e2) < 1e-12
    tau = np.linspace(0.01, 0.99, 99)
    h = 1e-6
    _, ds, dds = f(tau, np)
    np.testing.assert_allclose((f(tau + h, np)[0] - f(tau - h, np)[0]) / (2 * h), ds, atol=1e-8)
    np.testing.assert_allclose((f(tau + h, np)[1] - f(tau - h, np)[1]) / (2 * h), dds, atol=1e-7)
    assert np.all(ds >= 0.0)


@pytest.mark.parametrize("law", list(tj.TIME_LAWS))
def test_every_time_law_meets_the_peak_acceleration(cfg, law):
    traj = tj.PickAndPlaceTrajectory.from_config(with_path(cfg, time_law=law), "scenario2")
    t = np.arange(0.0, traj.duration, 5e-5)
    peak = np.linalg.norm(traj.cartesian(t)[2], axis=-1).max()
    assert abs(peak - 15.0) <= 0.01 * 15.0


def test_velocity_and_acceleration_are_continuous_and_jerk_bounded(traj):
    """Derivatives agree with finite differences, and the finite-difference jerk does not
    grow when the step shrinks (it would, as 1/dt, at a jump of the acceleration)."""
    jerks = []
    for dt in (1e-4, 1e-5):
        t = np.arange(0.0, traj.duration + 0.05, dt)
        p, v, a = traj.cartesian(t)
        v_fd = (p[2:] - p[:-2]) / (2 * dt)
        a_fd = (v[2:] - v[:-2]) / (2 * dt)
        scale_v, scale_a = np.abs(v).max(), np.abs(a).max()
        assert np.abs(v_fd - v[1:-1]).max() < 1e-3 * scale_v
        assert np.abs(a_fd - a[1:-1]).max() < 2e-3 * scale_a
        assert np.abs(np.diff(v, axis=0)).max() < 2 * scale_a * dt  # no velocity jump
        jerks.append(np.abs(np.diff(a, axis=0)).max() / dt)
    assert jerks[1] < 1.2 * jerks[0]
    assert np.isfinite(jerks[1])


def test_cartesian_shapes_and_bad_times(traj):
    p, v, a = traj.cartesian(0.5)
    assert p.shape == v.shape == a.shape == (3,)
    times = np.linspace(0.0, traj.duration, 12).reshape(3, 4)
    p, v, a = traj.cartesian(times)
    assert p.shape == v.shape == a.shape == (3, 4, 3)
    np.testing.assert_array_equal(p[1, 2], traj.cartesian(float(times[1, 2]))[0])
    for bad in (float("nan"), float("inf")):
        with pytest.raises(tj.TrajectoryError, match="finite"):
            traj.cartesian(bad)
    with pytest.raises(tj.TrajectoryError):
        traj.cartesian([0.1, float("nan")])
    with pytest.raises(tj.TrajectoryError):
        traj.cartesian("soon")


# ----------------------------------------------------------------------- joint reference


def test_joint_reference_matches_kinematics(geometry, traj):
    ref = tj.JointReference(geometry, traj)
    t = np.linspace(-0.1, traj.duration + 0.1, 301)
    q, qd, qdd = ref.sample(t)
    p, v, a = traj.cartesian(t)
    q2, qd2, qdd2 = inverse_with_derivatives(geometry, p, v, a)
    np.testing.assert_allclose(q, q2, atol=1e-14)
    np.testing.assert_allclose(qd, qd2, atol=1e-12)
    np.testing.assert_allclose(qdd, qdd2, atol=1e-10)
    np.testing.assert_allclose(ref.sample(0.0)[0], inverse(geometry, traj.start_point),
                               atol=1e-15)
    assert ref.conditioning is not None and ref.conditioning.min_serial > 0.3


@pytest.mark.parametrize("period, tolerance", [(1e-3, 2e-3), (2e-4, 4e-4)])
def test_joint_rates_agree_with_finite_differences(geometry, traj, period, tolerance):
    ref = tj.sample_reference(geometry, traj, period)
    q, qd, qdd = ref["q"], ref["qd"], ref["qdd"]
    h = period
    qd_fd = (q[2:] - q[:-2]) / (2 * h)
    qdd_fd = (qd[2:] - qd[:-2]) / (2 * h)
    qdd_fd2 = (q[2:] - 2 * q[1:-1] + q[:-2]) / h**2
    assert np.abs(qd_fd - qd[1:-1]).max() < tolerance * np.abs(qd).max()
    assert np.abs(qdd_fd - qdd[1:-1]).max() < tolerance * np.abs(qdd).max()
    assert np.abs(qdd_fd2 - qdd[1:-1]).max() < tolerance * np.abs(qdd).max()


def test_sample_reference_uses_the_timebase_and_matches_scalar_sampling(geometry, traj):
    ref = tj.JointReference(geometry, traj)
    out = tj.sample_reference(geometry, traj, 1e-3)
    assert set(out) == {"t", "p", "v", "a", "q", "qd", "qdd"}
    n = len(out["t"])
    assert all(out[k].shape == (n, 3) for k in ("p", "v", "a", "q", "qd", "qdd"))
    assert [out["t"][k] for k in (0, 1, 7, n - 1)] == [step_time(k) for k in (0, 1, 7, n - 1)]
    assert out["t"][-1] >= traj.duration > out["t"][-2]
    for k in range(0, n, 97):  # bit-identical to the 1 kHz scalar path of the node
        q, qd, qdd = ref.sample(step_time(k))
        assert np.array_equal(q, out["q"][k]) and np.array_equal(qd, out["qd"][k])
        assert np.array_equal(qdd, out["qdd"][k])
        assert ref.sample(step_time(k))[2].tobytes() == qdd.tobytes()
        assert tuple(qdd) == ref.sample_tuple(step_time(k))[2]
    q_arr = ref.sample(out["t"][::97])[0]
    np.testing.assert_array_equal(q_arr, out["q"][::97])
    short = tj.sample_reference(geometry, traj, 2.5e-3, t_end=0.5)
    np.testing.assert_array_equal(short["t"], [step_time(k, 2_500_000) for k in range(201)])
    for bad in (0.0, -1e-3, float("nan"), 1e-12):
        with pytest.raises(ValueError, match="period"):
            tj.sample_reference(geometry, traj, bad)


def test_joint_reference_shapes_and_bad_times(geometry, cfg):
    traj = tj.PickAndPlaceTrajectory.from_config(cfg, "scenario1")
    ref = tj.JointReference(geometry, traj, check_step=None)
    q, qd, qdd = ref.sample(0.3)
    assert q.shape == qd.shape == qdd.shape == (3,)
    q, qd, qdd = ref.sample(np.full((2, 5), 0.3))
    assert q.shape == qd.shape == qdd.shape == (2, 5, 3)
    with pytest.raises(tj.TrajectoryError):
        ref.sample(float("nan"))


def test_unreachable_path_fails_at_construction(geometry, cfg):
    far = with_path(cfg, waypoints={"far": [0.3, 0.3, 0.0]}, sequence=["a", "far", "a"])
    traj = tj.PickAndPlaceTrajectory.from_config(far, "scenario1")
    with pytest.raises(UnreachablePointError):
        tj.JointReference(geometry, traj)
