"""``delta_trajectory``: the paper's pick-and-place references on ``/reference`` (thin shell).

Follows the plant's time: each ``/joint_states`` sample stamped t_k makes it publish the
reference point for t_k + ``lookahead`` steps (and, at the first sample, every point from
t_k on), as ``trajectory_msgs/JointTrajectory`` with one point (positions, velocities,
accelerations; header.stamp = the time the point is for), plus the desired plate position
on ``/reference_pose``. Publishing ahead keeps the trajectory off the lockstep critical path
(simulator -> controller -> simulator): the controller pairs state and reference by stamp.

Trajectory time is ``stamp - origin`` with ``origin`` the first stamp seen (0 in lockstep),
converted only through delta_common.timebase, so every point equals the headless run's.
Only the stamp of ``/joint_states`` is read (raw subscription, no deserialisation).

Episodes: ``~/reset`` (``std_srvs/srv/Trigger``) ends the episode (the points for the
states still waiting are published and delivered), forgets the origin (the next state
starts the path again, plant time may start from 0) and takes the ``scenario`` parameter as
it is then; a ``scenario`` set while the node runs waits for that reset.
"""

from __future__ import annotations

import sys
import time

from geometry_msgs.msg import PointStamped
from rclpy.duration import Duration
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from delta_common import qos
from delta_common.cdr import peek_stamp_ns
from delta_common.config import load_scenarios
from delta_common.diagnostics import LoopDiagnostics, RejectionLog
from delta_common.discovery import RECORDERS_PARAM, startup_timeout_param, wait_for_subscribers
from delta_common.fast_loop import FastLoop, freeze_heap
from delta_common.messages import pose_layout, reference_codec
from delta_common.node_main import RosSession, run_node, setup_node
from delta_common.realtime import REALTIME_PRIORITY_PARAM
from delta_common.robot_config import load_robot_config
from delta_common.ros_params import (
    ParameterValidationError,
    ParamSpec,
    load_config,
)
from delta_common.timebase import stamp_to_seconds
from delta_traj.kinematics import DeltaGeometry
from delta_traj.trajectory import JointReference, PickAndPlaceTrajectory, scenario_names

NODE_NAME = "delta_trajectory"
#: A state stamped further ahead of the next reference to publish than this, plus twice
#: the wall time since the last state accepted, is rejected: plant time cannot run that far
#: ahead (a realtime plant follows the wall clock, a lockstep one waits for the
#: references), so it is a rogue or corrupt stamp, and following it would mean publishing
#: every point up to it. A genuine stall of this node (states dropped from its queue)
#: gives a jump that its own stall time covers.
MAX_STAMP_JUMP_NS = 1_000_000_000
#: States taken per wake-up before the loop waits again (a flood cannot hold the loop).
MAX_TAKES_PER_WAKE = 64

TRAJECTORY_PARAMS = (
    REALTIME_PRIORITY_PARAM,
    ParamSpec("scenario", "scenario1", "scenario of scenarios.yaml to play (a change takes "
              "effect at the next ~/reset)", choices=("scenario1", "scenario2")),
    ParamSpec("robot_config", "", "robot YAML (empty: config/robot.yaml)", read_only=True),
    ParamSpec("scenarios_config", "", "scenarios YAML (empty: config/scenarios.yaml)",
              read_only=True),
    ParamSpec("lookahead", 20, "publish the point this many steps ahead of the plant",
              range=(0, 100), read_only=True),
    RECORDERS_PARAM,
    startup_timeout_param("a /reference reader"),
    qos.QOS_DEPTH_PARAM,
)



class TrajectoryNode:
    """Publishes reference points ahead of the plant's time."""

    def __init__(self, session: RosSession) -> None:
        self.node, self.log, self.p = setup_node(session, NODE_NAME, TRAJECTORY_PARAMS)
        robot_cfg = load_config(load_robot_config, "robot_config", self.p.robot_config)
        scenarios_cfg = load_config(load_scenarios, "scenarios_config", self.p.scenarios_config)
        if self.p.scenario not in scenario_names(scenarios_cfg):
            raise ParameterValidationError(f"parameter 'scenario': '{self.p.scenario}' is not "
                                           "a scenario of the scenarios file", "scenario")
        self.period_ns = robot_cfg.period_ns
        self.scenarios_cfg = scenarios_cfg
        self.geometry = DeltaGeometry.from_config(robot_cfg)
        self.scenario = self.p.scenario
        self.trajectory = PickAndPlaceTrajectory.from_config(scenarios_cfg, self.scenario)
        self.reference = JointReference(self.geometry, self.trajectory)
        depth = self.p.qos_depth
        # Room for the first burst (lookahead + 1 points) without dropping any.
        ref_depth = max(depth, self.p.lookahead + 2)
        self.ref_pub = self.node.create_publisher(JointTrajectory, qos.REFERENCE,
                                                  qos.data_qos(ref_depth))
        self.pose_pub = self.node.create_publisher(PointStamped, qos.REFERENCE_POSE,
                                                   qos.data_qos(ref_depth))
        self.loop = FastLoop(self.node)
        session.on_close(self.loop.close)
        self.state_sub = self.loop.create_subscription(JointState, qos.JOINT_STATES,
                                                       qos.data_qos(depth), raw=True)
        self.ref_layout = reference_codec().layout
        self.pose_layout = pose_layout()
        self.diag = LoopDiagnostics(self.node)
        self.rejections = RejectionLog(self.log, self.diag)
        self.diag.set_value("scenario", self.p.scenario)
        self.diag.set_value("duration [s]", f"{self.trajectory.duration:.4f}")
        self.origin_ns: int | None = None
        self.next_ns: int | None = None  # next reference stamp to publish
        self.taken_wall_ns = time.monotonic_ns()  # when the last state was accepted
        self.reset_service = self.loop.create_service(Trigger, "~/reset", self._on_reset)

    def _on_reset(self, _request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        """End the episode: the points for the states still waiting, delivered (the recorder
        has them); the next state starts the path of the ``scenario`` parameter again."""
        self.take_states()
        for pub in (self.ref_pub, self.pose_pub):
            pub.wait_for_all_acked(Duration(seconds=2))
        scenario = self.node.get_parameter("scenario").value
        if scenario not in scenario_names(self.scenarios_cfg):
            response.success = False
            response.message = f"'{scenario}' is not a scenario of the scenarios file"
            return response
        if scenario != self.scenario:
            self.scenario = scenario
            self.trajectory = PickAndPlaceTrajectory.from_config(self.scenarios_cfg, scenario)
            self.reference = JointReference(self.geometry, self.trajectory)
            self.diag.set_value("scenario", scenario)
            self.diag.set_value("duration [s]", f"{self.trajectory.duration:.4f}")
        self.origin_ns = None
        self.next_ns = None
        response.success = True
        response.message = f"reset; {scenario} from the next state"
        return response

    def publish_point(self, stamp_ns: int) -> None:
        t = stamp_to_seconds(stamp_ns - self.origin_ns)
        q, qd, qdd = self.reference.sample_tuple(t)
        self.ref_pub.publish(self.ref_layout.pack((*q, *qd, *qdd), stamp_ns))
        self.pose_pub.publish(self.pose_layout.pack(self.trajectory.state_tuple(t)[0],
                                                    stamp_ns))

    def wait_for_reader(self) -> None:
        """Before the first point: a /reference reader must be matched (volatile QoS would
        drop the first points otherwise)."""
        extra = self.p.recorders
        wait_for_subscribers([(self.ref_pub, 1 + extra), (self.pose_pub, extra)],
                             timeout_s=self.p.startup_timeout)

    def on_state(self, stamp_ns: int) -> None:
        if self.origin_ns is None:
            self.wait_for_reader()
            self.origin_ns = stamp_ns
            self.next_ns = stamp_ns
            self.log.info(f"{self.scenario}: trajectory of {self.trajectory.duration:.3f} s "
                          f"starts at plant time {stamp_ns} ns")
        elif stamp_ns < self.origin_ns:
            self.rejections.reject(qos.JOINT_STATES, "stamp before the origin",
                                   f"{stamp_ns} ns")
            return
        elif stamp_ns > self.next_ns + MAX_STAMP_JUMP_NS + \
                2 * (time.monotonic_ns() - self.taken_wall_ns):
            # A rogue or corrupt stamp: following it would publish every point up to it.
            self.rejections.reject(qos.JOINT_STATES, "stamp too far ahead of the next "
                                   "reference", f"{stamp_ns} ns, next {self.next_ns} ns")
            return
        self.taken_wall_ns = time.monotonic_ns()
        horizon = stamp_ns + self.p.lookahead * self.period_ns
        while self.next_ns <= horizon:
            self.publish_point(self.next_ns)
            self.next_ns += self.period_ns
        self.diag.tick()

    def take_states(self) -> None:
        # A bounded batch per wake-up: a flood cannot hold the loop (issue 13).
        for _ in range(MAX_TAKES_PER_WAKE):
            raw = self.loop.take(self.state_sub)
            if raw is None:
                break
            stamp = peek_stamp_ns(raw)
            if stamp is None:
                self.rejections.reject(qos.JOINT_STATES, "no stamp in the bytes")
                continue
            self.on_state(stamp)

    def run(self) -> int:
        """The loop; a stop signal ends it (StopRequested, exit 0 through run_node)."""
        freeze_heap()
        while True:
            if self.loop.wait(1.0):
                self.take_states()


def main(argv: list[str] | None = None) -> int:
    """Console script ``delta_trajectory``."""
    return run_node(NODE_NAME, TrajectoryNode, argv)


if __name__ == "__main__":
    sys.exit(main())
