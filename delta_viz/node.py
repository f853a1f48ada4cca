"""``delta_visualizer``: the robot as 3D markers and its URDF, for Foxglove and RViz (thin shell).

Publishes

* ``/robot_markers`` (``visualization_msgs/MarkerArray``, frame ``base``): base triangle,
  upper arms, forearm parallelograms, plate (namespace ``plate``), desired path, fading
  trail and a text with the law, the scenario and the running RMSE, one array per
  ``1 / marker_rate`` seconds of plant time (the geometry: :mod:`delta_viz.markers`);
* ``/robot_description`` (``std_msgs/String``, transient local, once): the URDF the plant
  is built from (:func:`delta_sim.model.build_urdf` of the same ``robot.yaml``), as
  ``robot_state_publisher`` offers it;
* ``/tracking_error`` (``std_msgs/Float64MultiArray``) with each marker array:
  ``[stamp_s, e_1, e_2, e_3, rmse_1, rmse_2, rmse_3]`` (rad), ``e = q_d - q`` at that
  sample and the running RMSE over every state paired with its reference so far (for
  the Foxglove layout's error plot; no topic of the loop carries the error).

from ``/joint_states`` (measured angles: the simulator or the CAN bridge alike) and
``/reference`` (paired by stamp; with ``reference_source:=scenario`` the reference is
computed from the scenario instead, as delta_trajectory does, and ``/reference`` is not
read: one delivery per step fewer for the trajectory node). This node is off the 1 kHz
critical path: nothing waits for it, it never wakes per message (it sleeps
``poll_period``, then takes every waiting message at once, like the recorder), and its
subscriptions keep ``queue_depth`` samples, so a starved visualiser loses nothing and
falls behind instead (docs/visualization.md).
Bad messages (other layouts with wrong names or non-finite values, angles whose loops do
not close) are counted as rejected on ``/diagnostics`` and skipped.

Episodes: ``~/reset`` (``std_srvs/srv/Trigger``) first draws every sample still waiting
(the frames of the episode that ended), then starts a new scene with the ``scenario`` and
``law`` parameters as they are then (set them first).
"""

from __future__ import annotations

import sys
import time
from typing import Any

from geometry_msgs.msg import Point
from rclpy.duration import Duration
from sensor_msgs.msg import JointState
from std_msgs.msg import ColorRGBA, Float64MultiArray, String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import Marker, MarkerArray

from delta_common import qos
from delta_common.config import load_scenarios
from delta_common.cooperative import pause
from delta_common.diagnostics import REJECTED, LoopDiagnostics
from delta_common.discovery import (
    DiscoveryTimeoutError,
    startup_timeout_param,
    wait_for_subscribers,
)
from delta_common.fast_loop import FastLoop, freeze_heap
from delta_common.messages import joint_states_codec, reference_codec, set_stamp
from delta_common.node_main import RosSession, run_node, setup_node
from delta_common.realtime import REALTIME_PRIORITY_PARAM
from delta_common.robot_config import load_robot_config
from delta_common.ros_params import (
    ParameterValidationError,
    ParamSpec,
    load_config,
)
from delta_common.stop import STOP, StopRequested
from delta_common.timebase import stamp_to_seconds
from delta_sim.model import build_urdf
from delta_traj.trajectory import (
    JointReference,
    PickAndPlaceTrajectory,
    TrajectoryError,
    scenario_names,
)
from delta_viz.markers import (
    DeltaMarkers,
    MarkerFrame,
    MarkerSpec,
    ScenarioReference,
    SceneStyle,
    planned_path,
)

NODE_NAME = "delta_visualizer"
FRAME_ID = "base"
FRAMES = "marker frames"
EXIT_STARTUP_TIMEOUT = 3

VISUALIZER_PARAMS = (
    REALTIME_PRIORITY_PARAM,
    ParamSpec("marker_rate", 30.0, "marker arrays per second of plant time (sample stamps)",
              range=(1.0, 200.0), unit="Hz", read_only=True),
    ParamSpec("trail_duration", 1.0, "seconds of plate path in the fading trail (0: none)",
              range=(0.0, 60.0), unit="s", read_only=True),
    ParamSpec("scenario", "scenario1", "scenario whose planned path is drawn and named "
              "('' = none; a change takes effect at ~/reset)",
              choices=("", "scenario1", "scenario2")),
    ParamSpec("law", "", "control law named in the text marker (e.g. tdcfos; a change takes "
              "effect at ~/reset)"),
    ParamSpec("reference_source", "topic", "where q_d of the error and RMSE comes from: "
              "'topic' = /reference (any trajectory source, one more reader of it), "
              "'scenario' = computed from the scenario as delta_trajectory does (no "
              "/reference reader: what delta_experiment uses)",
              choices=("topic", "scenario"), read_only=True),
    ParamSpec("robot_config", "", "robot YAML the plant is built from (empty: "
              "config/robot.yaml)", read_only=True),
    ParamSpec("scenarios_config", "", "scenarios YAML (empty: config/scenarios.yaml)",
              read_only=True),
    ParamSpec("poll_period", 0.01, "seconds between two takes of every waiting message",
              range=(0.001, 0.5), unit="s", read_only=True),
    ParamSpec("queue_depth", 10000, "history depth of the /joint_states and /reference "
              "subscriptions (how far this node may fall behind without a loss)",
              range=(1, 100_000), read_only=True),
    ParamSpec("recorders", 0, "extra readers (recorders) /robot_markers and /tracking_error "
              "must have before their first message", range=(0, 10), read_only=True),
    ParamSpec("after_readers", 0, "subscribe only once /joint_states has this many other "
              "readers: DDS serves a writer's readers in matching order, so the runner "
              "(3: controller, trajectory, recorder) keeps this one last",
              range=(0, 10), read_only=True),
    startup_timeout_param("those readers", 60.0),
)



def _color(rgba: Any) -> ColorRGBA:
    return ColorRGBA(r=float(rgba[0]), g=float(rgba[1]), b=float(rgba[2]), a=float(rgba[3]))


def to_marker(spec: MarkerSpec, stamp_ns: int, frame_id: str = FRAME_ID) -> Marker:
    """The ``visualization_msgs/Marker`` of one :class:`MarkerSpec` (action ADD, identity
    orientation, no lifetime: each array replaces the previous one, id by id)."""
    marker = Marker()
    marker.header.frame_id = frame_id
    set_stamp(marker.header.stamp, stamp_ns)
    marker.ns = spec.ns
    marker.id = spec.id
    marker.type = int(spec.kind)
    marker.action = Marker.ADD
    marker.pose.position.x, marker.pose.position.y, marker.pose.position.z = spec.position
    marker.pose.orientation.w = 1.0
    marker.scale.x, marker.scale.y, marker.scale.z = (float(v) for v in spec.scale)
    marker.color = _color(spec.color)
    if len(spec.points):
        marker.points = [Point(x=x, y=y, z=z) for x, y, z in spec.points.tolist()]
    if spec.colors is not None:
        marker.colors = [_color(c) for c in spec.colors.tolist()]
    marker.text = spec.text
    return marker


class MarkerArrayBuilder:
    """:class:`MarkerFrame` -> ``MarkerArray``; the fixed markers (base, desired path) are
    converted once and only restamped."""

    def __init__(self, frame_id: str = FRAME_ID) -> None:
        self.frame_id = frame_id
        self._fixed: dict[int, Marker] = {}

    def build(self, frame: MarkerFrame, fixed: list[MarkerSpec]) -> MarkerArray:
        fixed_ids = {id(spec) for spec in fixed}
        array = MarkerArray()
        for spec in frame.markers:
            if id(spec) in fixed_ids:
                marker = self._fixed.get(id(spec))
                if marker is None:
                    marker = self._fixed[id(spec)] = to_marker(spec, 0, self.frame_id)
                set_stamp(marker.header.stamp, frame.stamp_ns)
            else:
                marker = to_marker(spec, frame.stamp_ns, self.frame_id)
            array.markers.append(marker)
        return array


class VisualizerNode:
    """Parameters, publishers, and the polling loop."""

    def __init__(self, session: RosSession) -> None:
        self.node, self.log, self.p = setup_node(session, NODE_NAME, VISUALIZER_PARAMS)
        self.robot_cfg = load_config(load_robot_config, "robot_config", self.p.robot_config)
        self.style = SceneStyle.from_config(self.robot_cfg)
        self.scene = self.make_scene(self.p.scenario, self.p.law)
        self.urdf = build_urdf(self.robot_cfg)
        self.arrays = MarkerArrayBuilder()
        self.markers_pub = self.node.create_publisher(MarkerArray, qos.ROBOT_MARKERS,
                                                      qos.default_qos())
        self.error_pub = self.node.create_publisher(Float64MultiArray, qos.TRACKING_ERROR,
                                                    qos.default_qos())
        self.description_pub = self.node.create_publisher(String, qos.ROBOT_DESCRIPTION,
                                                          qos.latched_qos())
        self.loop = FastLoop(self.node, housekeeping_period_s=0.5)
        session.on_close(self.loop.close)
        self.state_sub: Any = None
        self.ref_sub: Any = None
        self.state_codec = joint_states_codec()
        self.ref_codec = reference_codec()
        self.diag = LoopDiagnostics(self.node, counters=(REJECTED, FRAMES),
                                    warn_counters=(REJECTED,))
        self.diag.set_value("marker rate [Hz]", self.p.marker_rate)
        self.readers_ready = self.p.recorders == 0
        self.reset_service = self.loop.create_service(Trigger, "~/reset", self._on_reset)

    def make_scene(self, scenario: str, law: str) -> DeltaMarkers:
        """The scene of ``scenario`` ('' = no planned path) naming ``law``."""
        path = None
        reference_of = None
        if self.p.reference_source == "scenario" and not scenario:
            raise ParameterValidationError("parameter 'reference_source': 'scenario' needs a "
                                           "scenario (parameter 'scenario')",
                                           "reference_source")
        if scenario:
            scenarios_cfg = load_config(load_scenarios, "scenarios_config",
                                        self.p.scenarios_config)
            if scenario not in scenario_names(scenarios_cfg):
                raise ParameterValidationError(f"parameter 'scenario': '{scenario}' is "
                                               "not a scenario of the scenarios file",
                                               "scenario")
            try:
                trajectory = PickAndPlaceTrajectory.from_config(scenarios_cfg, scenario)
            except TrajectoryError as exc:
                raise ParameterValidationError(f"parameter 'scenario': {exc}",
                                               "scenario") from None
            path = planned_path(self.style.geometry, trajectory)
            if self.p.reference_source == "scenario":
                reference_of = ScenarioReference(
                    JointReference(self.style.geometry, trajectory, check_step=None),
                    self.robot_cfg.period_ns)
        return DeltaMarkers(self.style, rate_hz=self.p.marker_rate,
                            trail_duration_s=self.p.trail_duration, desired_path=path,
                            law=law, scenario=scenario, reference_of=reference_of)

    def _on_reset(self, _request: Trigger.Request, response: Trigger.Response) -> Any:
        """Draw what is waiting, then a new scene (see the module doc)."""
        if self.state_sub is not None:
            self.take_all()
        for pub in (self.markers_pub, self.error_pub):  # the recorder has the last frames
            pub.wait_for_all_acked(Duration(seconds=2))
        scenario = self.node.get_parameter("scenario").value
        law = self.node.get_parameter("law").value
        try:
            self.scene = self.make_scene(scenario, law)
        except ParameterValidationError as exc:
            response.success = False
            response.message = str(exc)
            return response
        response.success = True
        response.message = f"new scene: {scenario or 'no path'}, {law or 'no law'}"
        return response

    # -- decoding ---------------------------------------------------------------------------
    def _reject(self, topic: str, reason: str) -> None:
        self.diag.count(REJECTED)
        self.log.warning(f"rejected {topic}: {reason}", throttle_duration_sec=1.0)

    def state_of(self, raw: bytes) -> tuple[int, tuple[float, ...]] | None:
        """``(stamp_ns, q)`` of a serialized ``/joint_states`` (None: rejected)."""
        stamp, values, reason = self.state_codec.decode(raw)
        if reason is not None or values is None:
            self._reject(qos.JOINT_STATES, reason or "no positions")
            return None
        return stamp, values[:3]  # positions (the codec adds the efforts when present)

    def reference_of(self, raw: bytes) -> tuple[int, tuple[float, ...]] | None:
        """``(stamp_ns, q_d)`` of a serialized ``/reference`` (None: rejected)."""
        stamp, values, reason = self.ref_codec.decode(raw)
        if reason is not None or values is None:
            self._reject(qos.REFERENCE, reason or "no point")
            return None
        return stamp, values[:3]

    # -- output -----------------------------------------------------------------------------
    def publish_description(self) -> None:
        self.description_pub.publish(String(data=self.urdf))
        self.log.info(f"{qos.ROBOT_DESCRIPTION}: published the URDF ({len(self.urdf)} "
                      "characters)")

    def publish(self, frame: MarkerFrame) -> None:
        if not self.readers_ready:
            extra = self.p.recorders
            wait_for_subscribers([(self.markers_pub, extra), (self.error_pub, extra)],
                                 timeout_s=self.p.startup_timeout)
            self.readers_ready = True
        self.markers_pub.publish(self.arrays.build(frame, self.scene.fixed_markers))
        if frame.error is not None and frame.rmse is not None:
            msg = Float64MultiArray()
            msg.data = [stamp_to_seconds(frame.stamp_ns), *frame.error.tolist(),
                        *frame.rmse.tolist()]
            self.error_pub.publish(msg)
        self.diag.count(FRAMES)
        self.diag.tick()

    # -- the loop ---------------------------------------------------------------------------
    def take_all(self) -> None:
        """Every waiting reference, then every waiting state; publish the frames now due."""
        take = self.loop.take
        scene = self.scene
        while self.ref_sub is not None and (raw := take(self.ref_sub)) is not None:
            ref = self.reference_of(raw)
            if ref is None:
                continue
            try:
                scene.add_reference(*ref)
            except ValueError as exc:  # non-finite angles
                self._reject(qos.REFERENCE, str(exc))
        now = time.monotonic_ns()
        while (raw := take(self.state_sub)) is not None:
            state = self.state_of(raw)
            if state is None:
                continue
            try:
                scene.add_state(state[0], state[1], now)
            except ValueError as exc:  # non-finite, stale or far-future stamp
                self._reject(qos.JOINT_STATES, str(exc))
        rejected = scene.rejected
        for frame in scene.release(time.monotonic_ns()):
            self.publish(frame)
        if scene.rejected > rejected:  # angles whose loops do not close
            self.diag.count(REJECTED, scene.rejected - rejected)
            self.log.warning(f"rejected {qos.JOINT_STATES}: {scene.last_rejection}",
                             throttle_duration_sec=1.0)

    def subscribe(self) -> None:
        """The readers, once ``after_readers`` others read ``/joint_states`` (see there)."""
        node, wanted = self.node, self.p.after_readers
        deadline = time.monotonic() + self.p.startup_timeout
        while node.count_subscribers(qos.JOINT_STATES) < wanted:
            STOP.check()
            if time.monotonic() > deadline:
                raise DiscoveryTimeoutError(
                    f"only {node.count_subscribers(qos.JOINT_STATES)} of {wanted} other "
                    f"{qos.JOINT_STATES} readers appeared within {self.p.startup_timeout} s")
            pause(0.02)
        depth = self.p.queue_depth
        self.state_sub = self.loop.create_subscription(JointState, qos.JOINT_STATES,
                                                       qos.data_qos(depth), raw=True)
        if self.scene.reference_of is None:
            self.ref_sub = self.loop.create_subscription(JointTrajectory, qos.REFERENCE,
                                                         qos.data_qos(depth), raw=True)

    def run(self) -> int:
        self.publish_description()
        try:
            self.subscribe()
        except DiscoveryTimeoutError as exc:
            self.log.error(f"start-up: {exc}")
            print(f"{NODE_NAME}: {exc}", file=sys.stderr, flush=True)
            return EXIT_STARTUP_TIMEOUT
        freeze_heap()
        poll = self.p.poll_period
        try:
            while True:
                if not self.loop.wait(1.0):  # idle: no traffic, no polling
                    self.take_all()  # states held for a reference that did not come
                    continue
                pause(poll)  # then take everything that came meanwhile at once
                self.loop.wait(0.0)  # raises StopRequested after a stop signal
                self.take_all()
        except StopRequested:
            return 0


def main(argv: list[str] | None = None) -> int:
    """Console script ``delta_visualizer``."""
    return run_node(NODE_NAME, VisualizerNode, argv)


if __name__ == "__main__":
    sys.exit(main())
