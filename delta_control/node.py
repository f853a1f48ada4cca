"""``delta_controller``: TDCFOS / TDCIOS / TDC on the graph's topics (a thin shell).

Takes ``/joint_states`` (measured positions) and ``/reference`` (one point q_d, q̇_d, q̈_d),
pairs them BY STAMP (never by arrival order), runs one step of the law of
:mod:`delta_control.laws` (eqs. 26-28, 29 corrected, 8 corrected) and publishes
``/effort_command`` stamped with the state it answers, plus ``/controller/state``.

``/controller/state`` is ``std_msgs/Float64MultiArray`` (no custom messages) with layout
``[stamp_s, s_1, s_2, s_3, n_hat_1, n_hat_2, n_hat_3, u_1, u_2, u_3]``: ``stamp_s`` the
answered state's stamp in seconds, then :data:`delta_control.laws.DIAGNOSTIC_NAMES`
(sliding surface s, TDE estimate N̂ of eq. 5, auxiliary input u). The layout's dimension
labels say the same.

Parameters default to ``config/controller.yaml`` (the one source of truth) and are declared
with types, ranges and descriptions; ``--params-file config/controller.yaml`` works.

Every state enters the law in stamp order with its effort (the drive torque of the period
that ended at its stamp, the TDE's ``τ_{t-L}``, docs/control.md). In both timing modes a
state waits for the reference of its stamp. In ``lockstep`` every state is answered; in
``realtime`` a backlog (the node was late) is taken in stamp order and only its newest
state is answered, the older ones are observed (:meth:`ControlLaw.observe`: the law's
memory follows them, no command is sent). A state older than the last one taken is
stale (counted). Intake is bounded: at most :data:`MAX_TAKES_PER_WAKE` messages per topic
per wake-up (decoded in place, a few µs each), rejections are counted on ``/diagnostics``
and logged at most once a second: a flood on ``/joint_states`` or ``/reference`` cannot
stall the loop.

Switching at run time (a graph that stays up across episodes): the law and its gains
(:data:`delta_control.laws.ControllerParams.RUN_TIME_FIELDS`: ``law``, ``k_d``, ``k_p``,
``m_bar``, ``lambda_order``, ``gl_memory``, ``tdc_k_d``, ``tdc_k_p``, ``edot_source``,
``tde_torque``, ``tde_carry``) may be set while the node runs (``ros2 param set``, or all at
once with ``SetParametersAtomically``); a combination the law refuses is refused with its
reason. The new law starts fresh at the next state (its histories from that state, as at
start-up). ``~/reset`` (``std_srvs/srv/Trigger``) ends the episode: it answers the states
still waiting (with the episode's law), waits until every answer is delivered, then forgets
the stamps taken (plant time may start from 0 again) and the law's history. To switch the
law between episodes: ``~/reset``, then set the parameters.
"""

from __future__ import annotations

import sys
import time

from rclpy.duration import Duration
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from delta_common import qos
from delta_common.diagnostics import REJECTED, LoopDiagnostics, RejectionLog
from delta_common.discovery import (
    RECORDERS_PARAM,
    startup_timeout_param,
    wait_for_matched,
    wait_for_subscribers,
)
from delta_common.fast_loop import FastLoop, freeze_heap
from delta_common.messages import (
    effort_command_codec,
    float_array_layout,
    joint_states_codec,
    reference_codec,
)
from delta_common.node_main import RosSession, run_node, setup_node
from delta_common.realtime import REALTIME_PRIORITY_PARAM
from delta_common.ros_params import ParameterValidationError, ParamSpec
from delta_common.timebase import stamp_to_seconds
from delta_control.laws import (
    DIAGNOSTIC_NAMES,
    EDOT_SOURCES,
    LAW_NAMES,
    TORQUE_SOURCES,
    ControllerInputError,
    ControllerParameterError,
    ControllerParams,
    make_law,
)

NODE_NAME = "delta_controller"
STALE = "stale messages"
LAW_ERRORS = "law errors"
OBSERVED = "observed states"
#: Messages taken per topic per wake-up before the node answers what it has (issue 13).
MAX_TAKES_PER_WAKE = 64
#: States kept waiting for their reference; beyond this the oldest are dropped (a gap the
#: law fills on the time grid).
MAX_BACKLOG = 200
STATE_LAYOUT = ("stamp_s", *DIAGNOSTIC_NAMES)
#: A state stamped further ahead of the newest reference (or answer) is rejected: it could
#: never be paired, and would wait in memory for ever.
MAX_STAMP_AHEAD_NS = 1_000_000_000


#: The decoders of this process's inputs (decoding is read-only).
_JOINT_STATES = joint_states_codec()
_REFERENCE = reference_codec()


def _open_unit_interval(value: float) -> str | None:
    return None if 0.0 < value < 1.0 else f"must lie in (0, 1), got {value}"


def controller_param_specs(defaults: ControllerParams | None = None) -> tuple[ParamSpec, ...]:
    """The node's parameter table, defaults from config/controller.yaml."""
    d = (defaults or ControllerParams()).to_ros_parameters()
    positive = (1e-12, 1e9)
    return (
        REALTIME_PRIORITY_PARAM,
        ParamSpec("law", d["law"], "control law", choices=tuple(LAW_NAMES)),
        ParamSpec("k_d", d["k_d"], "surface gain k_d per joint [paper Table 2]", length=3,
                  range=positive, unit="1/s"),
        ParamSpec("k_p", d["k_p"], "switching gain k_p per joint [paper Table 2]", length=3,
                  range=positive, unit="rad/s^2"),
        ParamSpec("m_bar", d["m_bar"], "constant inertia estimate M̄ per joint [paper Table 2]",
                  length=3, range=positive, unit="kg*m^2"),
        ParamSpec("lambda_order", d["lambda_order"], "fractional order λ of TDCFOS (eq. 26)",
                  range=(0.0, 1.0), check=_open_unit_interval),
        ParamSpec("gl_memory", d["gl_memory"], "Grünwald-Letnikov short memory N (eq. 24)",
                  range=(1, 1_000_000), unit="samples"),
        ParamSpec("sampling_period", d["sampling_period"], "sampling period h = L",
                  range=(1e-5, 1.0), unit="s", read_only=True),
        ParamSpec("tdc_k_d", d["tdc_k_d"], "TDC baseline derivative gain (eq. 8)", length=3,
                  range=positive, unit="1/s"),
        ParamSpec("tdc_k_p", d["tdc_k_p"], "TDC baseline proportional gain (eq. 8)",
                  length=3, range=positive, unit="1/s^2"),
        ParamSpec("edot_source", d["edot_source"], "how TDCIOS and TDC form the error rate "
                  "(eq. 7): sampled_error = backward difference of the sampled e (GL order 1, "
                  "the lambda -> 0 limit of TDCFOS); reference_velocity = analytic qd_d minus "
                  "backward-difference qd (eq. 7 literally)", choices=EDOT_SOURCES),
        ParamSpec("tde_torque", d["tde_torque"], "what the TDE (eq. 5) takes as tau_{t-L}: "
                  "applied = the torque applied in the last period (the state's effort, else "
                  "the last command sent, zero past command_timeout) plus the undelivered "
                  "torque carried up to tde_carry*torque_limit, commands clipped to "
                  "torque_limit; commanded = the law's own last torque (eq. 5 literally)",
                  choices=TORQUE_SOURCES),
        ParamSpec("torque_limit", d["torque_limit"], "drive torque limit per joint (default "
                  "robot.yaml's peak_current*torque_constant*ratio): commands are clipped to "
                  "it (tde_torque applied)", length=3, range=positive, unit="N*m",
                  read_only=True),
        ParamSpec("command_timeout", d["command_timeout"], "the plant's command watchdog: "
                  "a state without effort in a period that starts this long after the last "
                  "command sent is taken as zero torque", range=(1e-4, 10.0), unit="s",
                  read_only=True),
        ParamSpec("tde_carry", d["tde_carry"], "bound of the undelivered torque carried "
                  "into tau_{t-L}, in torque_limits (0: the applied torque alone)",
                  range=(0.0, 1e6)),
        ParamSpec("mode", "lockstep", "timing mode", choices=("lockstep", "realtime"),
                  read_only=True),
        RECORDERS_PARAM,
        startup_timeout_param("a /reference publisher"),
        qos.QOS_DEPTH_PARAM,
    )


class ControllerNode:
    """Pairs states and references by stamp and answers each state once."""

    def __init__(self, session: RosSession) -> None:
        self.node, self.log, self.p = setup_node(session, NODE_NAME, controller_param_specs())
        try:
            params = ControllerParams(**{k: self.p[k] for k in ControllerParams.FIELD_NAMES})
            self.law = make_law(self.p.law, params)
        except ControllerParameterError as exc:
            raise ParameterValidationError(str(exc)) from None
        depth = self.p.qos_depth
        # The command publisher is created once references flow (see run()): a lockstep
        # simulator does not start before it sees it, so step 0 never waits for a
        # reference that was published before this node had matched the trajectory.
        self.cmd_pub = None
        self.state_pub = None
        self.loop = FastLoop(self.node, housekeeping_period_s=0.25 if self.p.mode == "lockstep"
                             else None)
        session.on_close(self.loop.close)
        # Raw subscriptions, serialized publishing in place (delta_common.cdr).
        self.joint_sub = self.loop.create_subscription(JointState, qos.JOINT_STATES,
                                                       qos.data_qos(depth), raw=True)
        # References arrive ahead of the states: room for the trajectory's lookahead burst.
        self.ref_sub = self.loop.create_subscription(JointTrajectory, qos.REFERENCE,
                                                     qos.data_qos(max(depth, 100)), raw=True)
        self.cmd_layout = effort_command_codec().layout
        self.ctl_layout = float_array_layout(STATE_LAYOUT)
        self.diag = LoopDiagnostics(self.node, counters=(REJECTED, STALE, LAW_ERRORS, OBSERVED),
                                    warn_counters=(REJECTED, LAW_ERRORS))
        self.diag.set_value("law", self.p.law)
        self.diag.set_value("mode", self.p.mode)
        self.rejections = RejectionLog(self.log, self.diag)
        self.references: dict[int, tuple[float, ...]] = {}
        # stamp -> (positions and, if the sample has them, efforts; time taken)
        self.states: dict[int, tuple[tuple[float, ...], int]] = {}
        self.last_answered_ns = -1  # the newest stamp the law has taken (answered or observed)
        self.newest_reference_ns = -1
        self.armed = False
        self.realtime = self.p.mode == "realtime"
        self._next_law: object | None = None
        self.node.add_on_set_parameters_callback(self._check_law_change)
        self.node.add_post_set_parameters_callback(self._apply_law_change)
        self.reset_service = self.loop.create_service(Trigger, "~/reset", self._on_reset)

    # -- run-time changes -------------------------------------------------------------------
    def _check_law_change(self, parameters: list) -> object:
        """Refuse a law/gain combination the law refuses; keep the new law ready."""
        from rcl_interfaces.msg import SetParametersResult

        changed = {p.name: p.value for p in parameters
                   if p.name in ControllerParams.RUN_TIME_FIELDS}
        if not changed:
            return SetParametersResult(successful=True)
        values = {k: self.node.get_parameter(k).value for k in ControllerParams.FIELD_NAMES}
        values.update(changed)
        values = {k: v if isinstance(v, str | int | float) else list(v)
                  for k, v in values.items()}
        try:
            self._next_law = make_law(values["law"], ControllerParams(**values))
        except (ControllerParameterError, ParameterValidationError, ValueError) as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _apply_law_change(self, parameters: list) -> None:
        if self._next_law is None or not any(p.name in ControllerParams.RUN_TIME_FIELDS
                                             for p in parameters):
            return
        self.law, self._next_law = self._next_law, None
        self.armed = False  # the new law starts from the next state
        law = self.node.get_parameter("law").value
        self.diag.set_value("law", law)
        self.log.info(f"law {law} set: " + ", ".join(
            f"{p.name}={p.value}" for p in parameters
            if p.name in ControllerParams.RUN_TIME_FIELDS))

    def _on_reset(self, _request: Trigger.Request, response: Trigger.Response) -> object:
        """End the episode: answer what is waiting (the final state), wait until the answers
        are delivered (the recorder has them), then forget it (see the module doc)."""
        if self.cmd_pub is not None:
            self.take_references()
            self.take_states()
            self.answer_ready()
            for pub in (self.cmd_pub, self.state_pub):
                pub.wait_for_all_acked(Duration(seconds=2))
        self.states.clear()
        self.references.clear()
        self.last_answered_ns = -1
        self.newest_reference_ns = -1
        self.armed = False
        response.success = True
        response.message = f"reset; law {self.node.get_parameter('law').value}"
        return response

    # -- intake -----------------------------------------------------------------------------
    def take_references(self) -> None:
        for _ in range(MAX_TAKES_PER_WAKE):
            raw = self.loop.take(self.ref_sub)
            if raw is None:
                return
            stamp, values, reason = _REFERENCE.decode(raw)
            if reason:
                self.rejections.reject(qos.REFERENCE, reason)
                continue
            if stamp <= self.last_answered_ns:
                self.rejections.reject(qos.REFERENCE, "stale stamp", stamp, counter=STALE)
                continue
            self.newest_reference_ns = max(self.newest_reference_ns, stamp)
            self.references[stamp] = values
            if len(self.references) > 1000:  # a reference nobody asks for: drop the oldest
                del self.references[min(self.references)]

    def _state_stamp_problem(self, stamp: int) -> tuple[str, str] | None:
        """Why a state stamped ``stamp`` cannot be taken (reason, counter), O(1)."""
        if stamp <= self.last_answered_ns or stamp in self.states:
            return "stale stamp (already taken)", STALE
        basis = max(self.last_answered_ns, self.newest_reference_ns)
        if basis >= 0 and stamp > basis + MAX_STAMP_AHEAD_NS:  # rogue or corrupt stamp
            return (f"stamp more than {MAX_STAMP_AHEAD_NS / 1e9:g} s ahead of the "
                    "references", REJECTED)
        return None

    def take_states(self) -> None:
        for _ in range(MAX_TAKES_PER_WAKE):
            raw = self.loop.take(self.joint_sub)
            if raw is None:
                return
            # Content first (the graph's layout is read in place, a few µs; a count that
            # does not depend on which of two same-stamped messages came first), then the
            # stamp.
            stamp, values, reason = _JOINT_STATES.decode(raw)
            if reason:
                self.rejections.reject(qos.JOINT_STATES, reason)
                continue
            problem = self._state_stamp_problem(stamp)
            if problem is not None:
                self.rejections.reject(qos.JOINT_STATES, problem[0], stamp, counter=problem[1])
                continue
            self.states[stamp] = (values, time.perf_counter_ns())
            if len(self.states) > MAX_BACKLOG:
                oldest = min(self.states)
                del self.states[oldest]
                self.rejections.reject(qos.JOINT_STATES, "backlog full, oldest dropped",
                                       oldest, counter=STALE)

    # -- answer -----------------------------------------------------------------------------
    def answer_ready(self) -> None:
        """Lockstep: answer every state in stamp order while its reference is here.
        Realtime: of the states whose reference is here, answer the newest and observe
        the older ones in stamp order (a state older than it without its reference is
        dropped: a gap the law fills)."""
        stamps = sorted(self.states)
        if not self.realtime:
            for stamp in stamps:
                ref = self.references.pop(stamp, None)
                if ref is None:
                    return  # wait for the reference of this stamp (it is published ahead)
                values, taken_ns = self.states.pop(stamp)
                self.answer(stamp, values, ref, taken_ns)
            return
        newest = next((s for s in reversed(stamps) if s in self.references), None)
        if newest is None:
            return
        for stamp in stamps:
            if stamp > newest:
                break
            values, taken_ns = self.states.pop(stamp)
            ref = self.references.pop(stamp, None)
            if stamp == newest:
                self.answer(stamp, values, ref, taken_ns)
            elif ref is not None:
                self.answer(stamp, values, ref, taken_ns, send=False)
            else:
                self.diag.count(STALE)

    def answer(self, stamp: int, values: tuple[float, ...], ref: tuple[float, ...],
               taken_ns: int, send: bool = True) -> None:
        """One law step for the state stamped ``stamp``; latency = take to publish.
        ``send=False``: the state is only observed (an older state of a realtime backlog)."""
        q = values[0:3]
        effort = values[3:6] if len(values) == 6 else None
        if not self.armed:
            self.law.reset(q)
            self.armed = True
        try:
            if send:
                tau = self.law.step(q, ref[0:3], ref[3:6], ref[6:9], tau_applied=effort,
                                    stamp_ns=stamp)
            else:
                self.law.observe(q, ref[0:3], ref[3:6], ref[6:9], tau_applied=effort,
                                 stamp_ns=stamp)
        except ControllerInputError as exc:
            self.diag.count(LAW_ERRORS)
            self.log.error(f"law step failed at {stamp} ns: {exc}", throttle_duration_sec=1.0)
            return
        self.last_answered_ns = stamp
        for old in [s for s in self.references if s <= stamp]:
            del self.references[old]
        if not send:
            self.diag.count(OBSERVED)
            return
        self.cmd_pub.publish(self.cmd_layout.pack(tau.tolist(), stamp))
        self.state_pub.publish(self.ctl_layout.pack(
            [stamp_to_seconds(stamp), *self.law.diagnostics.tolist()]))
        self.diag.latency_ns(time.perf_counter_ns() - taken_ns)
        self.diag.tick()

    def open_outputs(self) -> None:
        """Wait for a /reference publisher, then create the output publishers."""
        wait_for_matched([], [self.ref_sub], timeout_s=self.p.startup_timeout, settle_s=0.2)
        depth = self.p.qos_depth
        self.cmd_pub = self.node.create_publisher(JointState, qos.EFFORT_COMMAND,
                                                  qos.data_qos(depth))
        self.state_pub = self.node.create_publisher(Float64MultiArray, qos.CONTROLLER_STATE,
                                                    qos.data_qos(depth))
        extra = self.p.recorders
        wait_for_subscribers([(self.cmd_pub, 1 + extra), (self.state_pub, extra)],
                             timeout_s=self.p.startup_timeout)

    def run(self) -> int:
        """The loop; a stop signal ends it (StopRequested, exit 0 through run_node)."""
        self.open_outputs()
        freeze_heap()
        # Wake for states only: references come ahead and are taken with the next
        # state, so a /reference arriving while this node waits does not wake it (one
        # wake-up fewer per step, docs/benchmarks.md). Only while a state waits for its
        # reference does the reference wake it.
        states_only = [self.joint_sub]
        both = [self.joint_sub, self.ref_sub]
        while True:
            if not self.loop.wait(1.0, both if self.states else states_only):
                continue
            self.take_references()
            self.take_states()
            if self.states:
                self.answer_ready()


def main(argv: list[str] | None = None) -> int:
    """Console script ``delta_controller``."""
    return run_node(NODE_NAME, ControllerNode, argv)


if __name__ == "__main__":
    sys.exit(main())
