"""The Foxglove layout and the RViz config name topics and fields that exist."""

from __future__ import annotations

import json
import re
from pathlib import Path

import yaml

from delta_bag import topics as graph
from delta_common.config import load_scenarios
from delta_common.robot_config import load_robot_config
from delta_traj.trajectory import PickAndPlaceTrajectory, path_start_joints
from delta_viz.markers import DeltaMarkers, SceneStyle, planned_path

CONFIG = Path(__file__).resolve().parents[1] / "config"
#: Fields the plots read, by topic, and how many values each holds (documented layouts:
#: /controller/state = [stamp_s, s[3], n_hat[3], u[3]], /tracking_error = [stamp_s, e[3],
#: rmse[3]], /effort_command.effort[3]).
ARRAYS = {("/controller/state", "data"): 10, ("/tracking_error", "data"): 7,
          ("/effort_command", "effort"): 3}


def _panel_ids(node: object) -> list[str]:
    if isinstance(node, str):
        return [node]
    assert isinstance(node, dict)
    return _panel_ids(node["first"]) + _panel_ids(node["second"])


def test_foxglove_layout_panels_topics_and_paths() -> None:
    layout = json.loads((CONFIG / "foxglove" / "delta.json").read_text())
    panels = layout["configById"]
    assert sorted(_panel_ids(layout["layout"])) == sorted(panels)
    kinds = {pid.split("!")[0] for pid in panels}
    assert {"3D", "Plot", "DiagnosticSummary"} <= kinds
    three_d = panels["3D!delta"]
    assert three_d["followTf"] == "base" and three_d["topics"]["/robot_markers"]["visible"]
    assert panels["DiagnosticSummary!diagnostics"]["topicToRender"] == graph.DIAGNOSTICS
    plotted = set()
    for pid, config in panels.items():
        if not pid.startswith("Plot!"):
            continue
        for path in config["paths"]:
            match = re.fullmatch(r"(/[a-z_/]+)\.([a-z_]+)\[(\d+)\]", path["value"])
            assert match, path["value"]
            topic, field, index = match.group(1), match.group(2), int(match.group(3))
            assert topic in graph.RECORDED_TOPICS, topic
            assert index < ARRAYS[(topic, field)], path["value"]
            plotted.add((topic, field))
    assert plotted == set(ARRAYS)  # errors, torques and sliding surfaces


def _published_namespaces() -> set[str]:
    """The namespaces of a marker frame as delta_visualizer publishes it."""
    style = SceneStyle.from_config(load_robot_config())
    scenarios = load_scenarios()
    path = planned_path(style.geometry, PickAndPlaceTrajectory.from_config(scenarios,
                                                                           "scenario1"))
    scene = DeltaMarkers(style, desired_path=path)
    q = path_start_joints(style.geometry, scenarios)
    frames = []
    for k in range(40):
        scene.add_state(k * 1_000_000, q, now_ns=0)
        frames += scene.release(now_ns=10**9)
    return {m.ns for f in frames for m in f.markers}


def test_rviz_config_shows_the_markers_in_frame_base() -> None:
    config = yaml.safe_load((CONFIG / "rviz" / "delta.rviz").read_text())
    manager = config["Visualization Manager"]
    assert manager["Global Options"]["Fixed Frame"] == "base"
    displays = {d["Class"]: d for d in manager["Displays"]}
    markers = displays["rviz_default_plugins/MarkerArray"]
    assert markers["Topic"]["Value"] == graph.ROBOT_MARKERS
    assert set(markers["Namespaces"]) == _published_namespaces()
    model = displays["rviz_default_plugins/RobotModel"]
    assert model["Description Topic"]["Value"] == graph.ROBOT_DESCRIPTION
    assert model["Description Topic"]["Durability Policy"] == "Transient Local"


def test_recorder_reads_the_urdf_transient_local_before_its_publisher_is_known() -> None:
    """A URDF published once before the recorder's reader matched reaches it only through a
    transient-local reader; the recorder must not wait to see the publisher to pick one."""
    from rclpy.qos import DurabilityPolicy

    from delta_bag.ros_glue import subscription_qos
    from delta_common.qos import LATCHED_TOPICS, latched_qos

    assert graph.ROBOT_DESCRIPTION in LATCHED_TOPICS
    assert subscription_qos([], 10, latched=True).durability == \
        DurabilityPolicy.TRANSIENT_LOCAL
    assert subscription_qos([], 10).durability == DurabilityPolicy.VOLATILE
    assert subscription_qos([latched_qos()], 10, latched=True).durability == \
        DurabilityPolicy.TRANSIENT_LOCAL
    # A volatile publisher on the topic: a volatile reader (a transient-local one would
    # not match it).
    volatile = latched_qos()
    volatile.durability = DurabilityPolicy.VOLATILE
    assert subscription_qos([volatile], 10, latched=True).durability == \
        DurabilityPolicy.VOLATILE
