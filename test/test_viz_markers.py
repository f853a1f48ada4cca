"""The marker geometry (delta_viz.markers): plain NumPy, from the forward kinematics of q."""

from __future__ import annotations

import numpy as np
import pytest

from delta_common.config import load_scenarios
from delta_common.robot_config import load_robot_config
from delta_traj.kinematics import inverse
from delta_traj.trajectory import JointReference, PickAndPlaceTrajectory
from delta_viz.markers import (
    MAX_STAMP_JUMP_NS,
    DeltaMarkers,
    FrameClock,
    MarkerKind,
    SceneStyle,
    planned_path,
    robot_pose,
    thin_polyline,
)

MS = 1_000_000


@pytest.fixture(scope="module")
def style() -> SceneStyle:
    return SceneStyle.from_config(load_robot_config())


@pytest.fixture(scope="module")
def trajectory() -> PickAndPlaceTrajectory:
    return PickAndPlaceTrajectory.from_config(load_scenarios(), "scenario1")


def _reference(style: SceneStyle, trajectory: PickAndPlaceTrajectory, steps: int) -> np.ndarray:
    ref = JointReference(style.geometry, trajectory, check_step=None)
    return ref.sample(np.arange(steps) * 1e-3)[0]


def test_plate_is_the_forward_kinematics_of_the_angles(style, trajectory) -> None:
    g = style.geometry
    points = trajectory.cartesian(np.linspace(0.0, trajectory.duration, 40))[0]
    q = inverse(g, points)
    pose = robot_pose(style, q)  # vectorised over the 40 samples
    assert np.abs(pose.plate - g.task_to_base(points)).max() < 1e-12
    assert np.abs(g.base_to_task(pose.plate) - points).max() < 1e-12
    one = robot_pose(style, q[7])
    assert np.allclose(one.rods, pose.rods[7]) and np.allclose(one.plate, pose.plate[7])


def test_links_have_the_robot_lengths(style, trajectory) -> None:
    g = style.geometry
    q = inverse(g, trajectory.cartesian(1.234)[0])
    pose = robot_pose(style, q)
    assert np.allclose(np.linalg.norm(pose.elbows - pose.shoulders, axis=1), g.upper_arm)
    rods = pose.rods  # (arm, rod, end, xyz)
    assert np.allclose(np.linalg.norm(rods[:, :, 1] - rods[:, :, 0], axis=-1), g.forearm)
    # The two rods of an arm are parallel, parallelogram_width apart along the shoulder axis.
    gap = rods[:, 1] - rods[:, 0]
    for i in range(3):
        assert np.allclose(gap[i], style.parallelogram_width * g.tangential[i])
    assert np.allclose(np.linalg.norm(pose.attachments - pose.plate, axis=1), g.plate_radius)


def test_base_triangle_sides_carry_the_shoulder_axes(style) -> None:
    g = style.geometry
    tri = style.base_triangle
    for i in range(3):
        a, b = tri[i - 1], tri[i]  # side i joins vertices i-1 and i
        shoulder = g.shoulders()[i]
        side = (b - a) / np.linalg.norm(b - a)
        assert abs(abs(side @ g.tangential[i]) - 1.0) < 1e-12
        assert np.linalg.norm(np.cross(side, shoulder - a)) < 1e-12
    assert np.allclose(np.linalg.norm(tri, axis=1), 2.0 * g.base_radius)


def test_bad_angles_are_refused(style) -> None:
    with pytest.raises(ValueError):
        robot_pose(style, [0.1, np.nan, 0.2])
    with pytest.raises(ValueError):
        robot_pose(style, [0.1, 0.2])


@pytest.mark.parametrize(("rate", "per_second"), [(30.0, 30), (25.0, 25), (7.0, 7)])
def test_frame_clock_gives_the_rate_in_plant_time(rate, per_second) -> None:
    clock = FrameClock(rate)
    due = [k * MS for k in range(3000) if clock.due(k * MS)]
    assert len(due) == 3 * per_second
    intervals = np.diff(due) / MS
    assert abs(intervals.mean() - 1000.0 / rate) < 1.0
    assert intervals.max() - intervals.min() <= 1.0
    assert not clock.due(10 * MS)  # an older stamp is never due


def _run(scene: DeltaMarkers, q_d: np.ndarray, q: np.ndarray) -> list:
    frames = []
    for k in range(len(q)):
        scene.add_reference(k * MS, q_d[k])
        scene.add_state(k * MS, q[k], now_ns=k * MS)
        frames += scene.release(now_ns=k * MS)
    return frames


def test_frames_rmse_trail_and_text(style, trajectory) -> None:
    steps = 2000
    q_d = _reference(style, trajectory, steps)
    rng = np.random.default_rng(3)
    error = rng.normal(0.0, 2e-4, (steps, 3))
    q = q_d - error
    scene = DeltaMarkers(style, rate_hz=30.0, trail_duration_s=0.5, law="tdcfos",
                         scenario="scenario1", desired_path=planned_path(style.geometry,
                                                                         trajectory))
    frames = _run(scene, q_d, q)
    assert len(frames) == 60  # 2 s at 30 Hz of plant time
    last = frames[-1]
    k = last.stamp_ns // MS
    expected_rmse = np.sqrt(np.mean(error[:k + 1] ** 2, axis=0))
    assert np.allclose(last.rmse, expected_rmse, rtol=1e-12)
    assert np.allclose(last.error, error[k], atol=1e-15)
    by_ns = {(m.ns, m.id): m for m in last.markers}
    plate = by_ns[("plate", 0)]
    assert plate.kind is MarkerKind.CYLINDER
    assert np.allclose(plate.position, robot_pose(style, q[k]).plate, atol=1e-12)
    trail = by_ns[("trail", 0)]
    assert len(trail.points) == 26  # 0.5 s at 50 Hz, then the plate now
    assert np.all(np.diff(trail.colors[:, 3]) > 0)  # fades from old to new
    assert np.allclose(trail.points[-1], plate.position)
    text = by_ns[("info", 0)].text
    assert "TDCFOS scenario1" in text
    assert "  ".join(f"{1e3 * v:.3f}" for v in expected_rmse) in text
    assert {key[0] for key in by_ns} == {"upper_arms", "forearms", "joints", "plate",
                                         "trail", "info"}
    # The fixed markers: in the first frame and once per second of plant time.
    with_fixed = [f.stamp_ns // MS for f in frames
                  if {m.ns for m in f.markers} >= {"base", "desired_path"}]
    assert with_fixed == [0, 1000]


def test_states_wait_for_late_references_but_not_forever(style, trajectory) -> None:
    q_d = _reference(style, trajectory, 200)
    scene = DeltaMarkers(style, hold_s=0.2)
    scene.add_state(0, q_d[0] - 1e-4, now_ns=0)
    assert scene.release(now_ns=MS) == []  # its reference is not there yet
    scene.add_reference(0, q_d[0])
    (frame,) = scene.release(now_ns=2 * MS)
    assert np.allclose(frame.error, 1e-4)
    # No reference stream at all: frames come after hold_s, without an error.
    for k in range(1, 100):
        scene.add_state(k * MS, q_d[k], now_ns=k * MS)
    assert scene.release(now_ns=150 * MS) == []
    frames = scene.release(now_ns=400 * MS)
    assert [f.stamp_ns for f in frames] == [34 * MS, 67 * MS]
    assert all(f.error is None for f in frames)
    # A reference newer than a waiting state means that state's will never come.
    scene.add_state(100 * MS, q_d[100], now_ns=401 * MS)
    scene.add_reference(101 * MS, q_d[101])
    assert [f.stamp_ns for f in scene.release(now_ns=402 * MS)] == [100 * MS]


def test_bad_states_are_rejected_and_the_stream_goes_on(style, trajectory) -> None:
    q_d = _reference(style, trajectory, 400)
    scene = DeltaMarkers(style, hold_s=0.0)
    scene.add_state(0, q_d[0], now_ns=0)
    with pytest.raises(ValueError, match="finite"):
        scene.add_state(MS, [np.nan, 1.0, 1.0], now_ns=MS)
    with pytest.raises(ValueError, match="not newer"):
        scene.add_state(0, q_d[0], now_ns=MS)
    with pytest.raises(ValueError, match="too far ahead"):
        scene.add_state(2 * MAX_STAMP_JUMP_NS, q_d[0], now_ns=MS)
    # Angles whose loops do not close: skipped and counted, later frames still come.
    scene.add_state(34 * MS, [0.0, 3.0, 0.0], now_ns=2 * MS)
    frames = scene.release(now_ns=3 * MS)
    assert [f.stamp_ns for f in frames] == [0]
    assert scene.rejected == 1 and "34000000" in scene.last_rejection
    for k in range(35, 400):
        scene.add_state(k * MS, q_d[k], now_ns=k * MS)
    assert [f.stamp_ns // MS for f in scene.release(now_ns=400 * MS)] == \
        [35, 67, 100, 134, 167, 200, 234, 267, 300, 334, 367]


def test_planned_path_is_the_trajectory_thinned(style, trajectory) -> None:
    path = planned_path(style.geometry, trajectory, min_step=0.002)
    g = style.geometry
    assert np.allclose(path[0], g.task_to_base(trajectory.start_point))
    assert np.allclose(path[-1], g.task_to_base(trajectory.end_point))
    steps = np.linalg.norm(np.diff(path[:-1], axis=0), axis=1)
    assert steps.min() >= 0.002 and 50 < len(path) < 1000
    line = np.array([[0, 0, 0], [0.001, 0, 0], [0.0025, 0, 0], [0.003, 0, 0]], float)
    assert np.allclose(thin_polyline(line, 0.002), line[[0, 2, 3]])


def test_marker_messages_carry_the_specs(style, trajectory) -> None:
    from visualization_msgs.msg import Marker

    from delta_viz.node import MarkerArrayBuilder, to_marker

    for kind in MarkerKind:
        assert int(kind) == getattr(Marker, kind.name)
    q_d = _reference(style, trajectory, 100)
    scene = DeltaMarkers(style, desired_path=planned_path(style.geometry, trajectory))
    frames = _run(scene, q_d, q_d)
    builder = MarkerArrayBuilder()
    frames = [f for f in frames if f.markers[0].ns == "base"] + frames[-1:]
    first = builder.build(frames[0], scene.fixed_markers)
    array = builder.build(frames[-1], scene.fixed_markers)
    assert len(array.markers) == len(frames[-1].markers)
    for spec, marker in zip(frames[-1].markers, array.markers, strict=True):
        assert (marker.ns, marker.id, marker.type) == (spec.ns, spec.id, int(spec.kind))
        assert marker.header.frame_id == "base" and marker.action == Marker.ADD
        assert marker.header.stamp.nanosec == frames[-1].stamp_ns  # restamped, also fixed
        got = np.array([[p.x, p.y, p.z] for p in marker.points]).reshape(-1, 3)
        assert np.array_equal(got, spec.points.reshape(-1, 3))
        assert marker.pose.orientation.w == 1.0
    (spec,) = [m for m in frames[-1].markers if (m.ns, m.id) == ("plate", 0)]
    plate = to_marker(spec, frames[-1].stamp_ns)
    assert plate.ns == "plate" and plate.type == Marker.CYLINDER
    assert (plate.pose.position.x, plate.pose.position.y, plate.pose.position.z) == \
        spec.position
    again = builder.build(frames[0], scene.fixed_markers)
    assert first.markers[0] is again.markers[0]  # the fixed base is converted once


def test_scenario_reference_is_what_the_trajectory_node_publishes(style, trajectory) -> None:
    """reference_source:=scenario: q_d of each stamp from the scenario, origin = the first
    stamp asked for, as delta_trajectory computes it (JointReference.sample_tuple of the
    stamp since its first state), so the RMSE is the same as with /reference."""
    from delta_common.timebase import stamp_to_seconds
    from delta_viz.markers import ScenarioReference

    joint_reference = JointReference(style.geometry, trajectory, check_step=None)
    of = ScenarioReference(joint_reference, MS)
    origin = 5 * MS
    # On the 1 ms grid (the table), off it, past the end (the path's last point, held).
    for stamp in (5 * MS, 6 * MS, 500 * MS, 700 * MS + 123, 2760 * MS, 2761 * MS, 9000 * MS):
        expected = joint_reference.sample_tuple(stamp_to_seconds(stamp - origin))[0]
        assert of(stamp) == expected, stamp
    q_d = _reference(style, trajectory, 300)
    error = 1e-4 * np.ones((300, 3))
    scene = DeltaMarkers(style, reference_of=ScenarioReference(joint_reference, MS))
    frames = []
    for k in range(300):  # no reference added: nothing waits for one
        scene.add_state(k * MS, q_d[k] - error[k], now_ns=0)
        frames += scene.release(now_ns=0)
    assert len(frames) == 9 and np.allclose(frames[-1].rmse, 1e-4, rtol=1e-6)
