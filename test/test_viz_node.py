"""delta_visualizer over the real graph: the bag holds the robot (issue 18's acceptance).

A short lockstep episode (simulator, controller, trajectory, visualiser, recorder with its
default topics) is recorded; the bag is opened with the independent ``mcap`` +
``mcap_ros2`` readers (what Foxglove uses), not with the project's own bag code.
"""

from __future__ import annotations

import glob
import random
import sys
import time
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from graph_helpers import TopicListener, node_argv

from delta_common.processes import ProcessSet, lease_domain_id
from delta_common.robot_config import load_robot_config
from delta_sim.model import build_urdf
from delta_traj.kinematics import DeltaGeometry
from delta_viz.markers import SceneStyle, robot_pose

STEPS = 1000
RATE_HZ = 30.0
MS = 1_000_000
pytestmark = [pytest.mark.nodes, pytest.mark.slow]  # a module fixture of > 20 s


def _ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> dict[str, list[Any]]:
    """The decoded messages of the episode's bag, by topic (mcap_ros2)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out = tmp_path_factory.mktemp("viz_graph")
    with lease_domain_id(range(80, 90)) as domain, ProcessSet(domain, out / "logs") as procs:
        # The visualiser first, and the recorder only once the URDF went out: the
        # recorder gets it only through a transient-local reader (as in the runner, which
        # starts the visualiser a second before the recorder). It subscribes only once the
        # other three readers of /joint_states exist (as in the runner): DDS serves them
        # first.
        viz = procs.start("visualizer", node_argv("delta_viz.node", "law:=tdcfos",
                                                  "scenario:=scenario1", "recorders:=1",
                                                  "after_readers:=3"))
        deadline = time.monotonic() + 60
        while "published the URDF" not in viz.read_log():
            assert viz.running() and time.monotonic() < deadline, viz.read_log()
            time.sleep(0.1)
        procs.start("recorder", node_argv("delta_bag.recorder_node",
                                          f"bag_path:={out / 'bag'}"))
        procs.start("controller", node_argv("delta_control.node", "law:=tdcfos",
                                            "recorders:=1"))
        procs.start("trajectory", node_argv("delta_traj.node", "scenario:=scenario1",
                                            "recorders:=1"))
        procs.start("simulator", node_argv("delta_sim.node", f"steps:={STEPS}",
                                           "expected_subscribers:=4", "recorders:=1",
                                           "lockstep_timeout:=30.0"))
        assert procs["simulator"].wait(timeout=240) == 0, procs["simulator"].read_log()[-3000:]
        time.sleep(2.0)  # the visualiser and the recorder catch up (they are not waited for)
        for name in ("visualizer", "recorder"):
            assert procs[name].running(), procs[name].read_log()[-3000:]
            assert procs[name].stop().clean, procs[name].read_log()[-3000:]
        procs.stop_all()
    messages: dict[str, list[Any]] = {}
    (path,) = glob.glob(str(out / "bag" / "*.mcap"))
    with open(path, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for _schema, channel, _message, decoded in reader.iter_decoded_messages():
            messages.setdefault(channel.topic, []).append(decoded)
    return messages


def test_markers_at_the_configured_rate_in_frame_base(bag) -> None:
    arrays = bag["/robot_markers"]
    stamps = np.array([_ns(a.markers[0].header.stamp) for a in arrays])
    # One array per 1/30 s of plant time, every one of them in the bag.
    assert len(arrays) == int(STEPS / 1000 * RATE_HZ) + 1
    rate = (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1e9)
    assert abs(rate - RATE_HZ) <= 0.1 * RATE_HZ, rate
    for array in arrays:
        assert {m.header.frame_id for m in array.markers} == {"base"}
        assert len({_ns(m.header.stamp) for m in array.markers}) == 1
    moving = {"upper_arms", "forearms", "joints", "plate", "trail", "info"}
    assert {m.ns for m in arrays[-2].markers} == moving
    assert {m.ns for a in arrays for m in a.markers} == moving | {"base", "desired_path"}
    # The fixed markers (base triangle, desired path): first array, then once a second.
    fixed = [i for i, a in enumerate(arrays) if {"base", "desired_path"} <= {m.ns for m in
                                                                            a.markers}]
    assert fixed == [0, len(arrays) - 1]  # at 0 s and 1 s of plant time
    text = next(m.text for m in arrays[-1].markers if m.ns == "info")
    assert "TDCFOS scenario1" in text and "RMSE [mrad]" in text


def test_plate_marker_within_1_mm_of_platform_pose(bag) -> None:
    geometry = DeltaGeometry.from_config(load_robot_config())
    poses = {_ns(p.header.stamp): np.array([p.point.x, p.point.y, p.point.z])
             for p in bag["/platform_pose"]}
    worst = 0.0
    checked = 0
    for array in bag["/robot_markers"]:
        (plate,) = [m for m in array.markers if m.ns == "plate" and m.id == 0]
        p = plate.pose.position
        in_task = geometry.base_to_task([p.x, p.y, p.z])
        truth = poses[_ns(plate.header.stamp)]  # the plant's own plate, same stamp
        worst = max(worst, float(np.linalg.norm(in_task - truth)))
        checked += 1
    assert checked == len(bag["/robot_markers"]) > 20
    assert worst < 1e-3, f"plate marker {worst * 1e3:.3f} mm from /platform_pose"
    # The robot moved: the check is not on a plate at rest.
    path = np.array(list(poses.values()))
    assert np.ptp(path, axis=0).max() > 0.01


def test_one_robot_description_the_plant_urdf_with_three_arms(bag) -> None:
    (description,) = bag["/robot_description"]
    assert description.data == build_urdf(load_robot_config())  # what delta_sim's plant loads
    root = ET.fromstring(description.data)
    links = {link.get("name") for link in root.iter("link")}
    joints = {joint.get("name"): joint.get("type") for joint in root.iter("joint")}
    for n in (1, 2, 3):
        assert {f"upper_arm_{n}", f"forearm_{n}"} <= links
        assert joints[f"shoulder_{n}"] == "revolute"
    assert not {"upper_arm_4", "shoulder_4"} & (links | set(joints))


def test_tracking_error_is_the_running_rmse_of_the_bag(bag) -> None:
    q = {_ns(m.header.stamp): np.array(m.position) for m in bag["/joint_states"]}
    q_d = {_ns(m.header.stamp): np.array(m.points[0].positions) for m in bag["/reference"]}
    rows = bag["/tracking_error"]
    assert len(rows) == len(bag["/robot_markers"])
    for row in (rows[5], rows[-1]):
        stamp = round(row.data[0] * 1e9)
        paired = [s for s in sorted(q) if s <= stamp and s in q_d]
        assert len(paired) == stamp // MS + 1  # every state of the run so far
        errors = np.array([q_d[s] - q[s] for s in paired])
        assert np.allclose(row.data[1:4], q_d[stamp] - q[stamp], atol=1e-15)
        assert np.allclose(row.data[4:7], np.sqrt(np.mean(errors**2, axis=0)), rtol=1e-9)


def test_bad_parameter_is_one_line_and_exit_2(tmp_path) -> None:
    with lease_domain_id(range(80, 90)) as domain, ProcessSet(domain, tmp_path) as procs:
        proc = procs.start("visualizer", node_argv("delta_viz.node", "marker_rate:=500.0"))
        assert proc.wait(timeout=60) == 2
        log = proc.read_log()
    assert "parameter 'marker_rate': value 500.0 is outside [1.0, 200.0] Hz" in log


@pytest.fixture
def bridge_graph(tmp_path) -> Iterator[tuple[TopicListener, ProcessSet]]:
    from sensor_msgs.msg import JointState
    from visualization_msgs.msg import MarkerArray

    port = random.randint(44000, 44799)  # own udp_multicast port: no crosstalk
    with lease_domain_id(range(80, 90)) as domain:
        listener = TopicListener(domain, [("/joint_states", JointState),
                                          ("/robot_markers", MarkerArray)])
        try:
            with ProcessSet(domain, tmp_path / "logs") as procs:
                procs.start("drives", [sys.executable, "-m", "delta_can.virtual_drives",
                                       "--bus-option", f"port={port}"])
                procs.start("visualizer", node_argv("delta_viz.node", "trail_duration:=0.5"))
                procs.start("bridge", node_argv(
                    "delta_can.bridge_node", f"bus_options:=[port={port}]",
                    "command_watchdog:=10.0", "tpdo_timeout:=2.0"))
                yield listener, procs
        finally:
            listener.close()


def test_markers_over_the_can_bridge(bridge_graph) -> None:
    """Same markers over the CAN bridge (realtime, plant time = SYNC slots): the plate is the
    forward kinematics of the /joint_states sample of the same stamp."""
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState
    from visualization_msgs.msg import MarkerArray

    listener, procs = bridge_graph
    deadline = time.monotonic() + 200.0  # the bridge took 90 s to enable at load 15
    # Markers can come before this listener has matched the bridge's /joint_states writer
    # (the visualiser matched it first): wait for both, then pair from the first state.
    while ((listener.counts["/robot_markers"] < 45 or listener.counts["/joint_states"] < 2000)
           and time.monotonic() < deadline):
        for proc in procs.exited():
            pytest.fail(f"{proc.name} exited: {proc.read_log()[-2000:]}")
        time.sleep(0.2)
    arrays = [deserialize_message(r, MarkerArray) for r in listener.raw["/robot_markers"]]
    states = {_ns(s.header.stamp): s for s in
              (deserialize_message(r, JointState) for r in listener.raw["/joint_states"])}
    assert len(arrays) >= 45, procs["visualizer"].read_log()[-2000:]
    style = SceneStyle.from_config(load_robot_config())
    seen = sorted(states)
    intervals = []
    assert seen, listener.counts
    for array in arrays[5:]:
        (plate,) = [m for m in array.markers if m.ns == "plate" and m.id == 0]
        stamp = _ns(plate.header.stamp)
        if stamp < seen[0]:
            continue  # the listener joined later than the visualiser
        expected = robot_pose(style, states[stamp].position).plate
        p = plate.pose.position
        assert np.allclose([p.x, p.y, p.z], expected, atol=1e-12)
        # Plant time is the bridge's SYNC slots (1 ms; an overrun of a loaded machine skips
        # slots, and a sample that arrives after a newer one is rejected as stale): one
        # array per 1/30 s interval of the stamps.
        intervals.append(stamp * 30 // 1_000_000_000)
    assert len(intervals) > 20
    assert np.all(np.diff(intervals) >= 1)  # one array per interval, in order
