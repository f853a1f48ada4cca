"""Node infrastructure: parameters, diagnostics, messages, processes, the loop and its stop.

In-process rclpy tests use their own context in a leased ROS domain (40..49, localhost
only); tests that start node processes run them in their own process groups through
delta_common.processes and always stop them.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from graph_helpers import process_alive

from delta_common.processes import (
    NodeProcess,
    ProcessError,
    ProcessSet,
    domain_has_participants,
    lease_domain_id,
    ros_environment,
    rtps_unicast_port,
    start_process,
)
from delta_common.ros_params import (
    ParameterValidationError,
    ParamKind,
    ParamSpec,
    ParamSpecError,
    check_params_files,
    parameter_table,
)

REPO = Path(__file__).resolve().parent.parent
TEST_DOMAINS = range(40, 50)

SPECS = (
    ParamSpec("law", "tdcfos", "control law", choices=("tdcfos", "tdcios", "tdc")),
    ParamSpec("lambda_order", 0.1, "fractional order", range=(0.0, 1.0)),
    ParamSpec("k_d", [1800.474, 1800.474, 1800.474], "gain per joint", length=3,
              range=(0.0, 1e6)),
    ParamSpec("gl_memory", 1000, "GL memory", range=(1, 100_000), read_only=True),
    ParamSpec("enabled", True, "switch"),
)


# ======================================================================================
# fixtures
# ======================================================================================
@pytest.fixture(scope="module")
def domain_id():
    with lease_domain_id(TEST_DOMAINS) as leased:
        yield leased


@pytest.fixture(scope="module")
def ros_context(domain_id):
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id,
               signal_handler_options=SignalHandlerOptions.NO)
    yield context
    rclpy.try_shutdown(context=context)


@pytest.fixture
def make_node(ros_context):
    import rclpy

    nodes = []
    counter = {"n": 0}

    def factory(*cli: str, name: str | None = None):
        counter["n"] += 1
        node = rclpy.create_node(
            name or f"infra_test_{os.getpid()}_{counter['n']}",
            context=ros_context,
            cli_args=["--ros-args", *cli] if cli else None,
            start_parameter_services=False,
        )
        nodes.append(node)
        return node

    yield factory
    for node in nodes:
        node.destroy_node()


def _python_child(code: str) -> list[str]:
    return [sys.executable, "-c", textwrap.dedent(code)]


def _child_env() -> dict[str, str]:
    return {"PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}


def _wait_for_output(proc: NodeProcess, text: str, timeout_s: float = 20.0) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        log = proc.read_log()
        if text in log:
            return log
        if not proc.running():
            break
        time.sleep(0.05)
    raise AssertionError(f"'{text}' not in output of {proc.name}:\n{proc.read_log()}")


# ======================================================================================
# parameters: specs (no ROS)
# ======================================================================================
def test_spec_infers_kinds_and_coerces_int_to_float():
    assert SPECS[1].param_kind is ParamKind.FLOAT
    assert SPECS[2].param_kind is ParamKind.FLOAT_ARRAY
    assert SPECS[3].param_kind is ParamKind.INT
    assert SPECS[1].validate(1) == 1.0 and isinstance(SPECS[1].validate(1), float)
    assert SPECS[2].validate([1, 2, 3]) == [1.0, 2.0, 3.0]


@pytest.mark.parametrize(
    ("spec_index", "value", "expected"),
    [
        (0, "foo", "'law': value 'foo' is not one of: tdcfos, tdcios, tdc"),
        (1, 1.5, "'lambda_order': value 1.5 is outside [0.0, 1.0]"),
        (1, float("nan"), "'lambda_order': value nan is not finite"),
        (1, "abc", "'lambda_order': value 'abc' has type str, expected double"),
        (2, [1.0, 2.0], "'k_d': has 2 values, expected 3"),
        (2, [1.0, -2.0, 3.0], "'k_d': element [1] -2.0 is outside"),
        (3, True, "'gl_memory': value True has type bool, expected integer"),
        (3, 0, "'gl_memory': value 0 is outside [1, 100000]"),
    ],
)
def test_spec_rejects_bad_values_with_one_line_naming_the_parameter(spec_index, value, expected):
    with pytest.raises(ParameterValidationError) as info:
        SPECS[spec_index].validate(value)
    message = str(info.value)
    assert expected in message
    assert "\n" not in message
    assert info.value.parameter == SPECS[spec_index].name


def test_inconsistent_specs_are_programming_errors():
    with pytest.raises(ParamSpecError):
        ParamSpec("x", 5.0, "out of its own range", range=(0.0, 1.0))
    with pytest.raises(ParamSpecError):
        ParamSpec("x", [], "empty default without kind")
    with pytest.raises(ParamSpecError):
        ParamSpec("x", 1.0, "choices on a float", choices=("a",))
    assert ParamSpec("x", [], "typed", kind=ParamKind.STR_ARRAY).validate(["a"]) == ["a"]


def test_parameter_table_lists_every_row():
    table = parameter_table(SPECS)
    for spec in SPECS:
        assert f"`{spec.name}`" in table
    assert "one of: tdcfos, tdcios, tdc" in table and "(read-only)" in table


def test_params_file_checks_give_one_line(tmp_path):
    with pytest.raises(ParameterValidationError, match="params file not found"):
        check_params_files(["prog", "--ros-args", "--params-file", str(tmp_path / "no.yaml")])
    bad = tmp_path / "bad.yaml"
    bad.write_text("node:\n  ros__parameters:\n    a: [1, 2\n")
    with pytest.raises(ParameterValidationError, match="malformed YAML at line") as info:
        check_params_files(["prog", "--ros-args", "--params-file", str(bad)])
    assert "\n" not in str(info.value)
    flat = tmp_path / "flat.yaml"
    flat.write_text("a: 1\n")
    with pytest.raises(ParameterValidationError, match="ros__parameters"):
        check_params_files(["prog", "--ros-args", "--params-file", str(flat)])
    check_params_files(["prog", "--params-file", str(bad)])  # not a ROS argument: ignored


# ======================================================================================
# parameters: declared on a node (in-process rclpy)
# ======================================================================================
def test_declare_defaults_and_descriptors(make_node):
    from rcl_interfaces.msg import ParameterType

    from delta_common.ros_params import declare_parameters

    node = make_node()
    values = declare_parameters(node, SPECS)
    assert values.law == "tdcfos" and values["gl_memory"] == 1000
    assert values.k_d == [1800.474] * 3
    desc = node.describe_parameter("lambda_order")
    assert desc.type == ParameterType.PARAMETER_DOUBLE
    assert desc.floating_point_range[0].from_value == 0.0
    assert desc.floating_point_range[0].to_value == 1.0
    assert node.describe_parameter("gl_memory").read_only
    assert node.describe_parameter("gl_memory").integer_range[0].to_value == 100_000
    assert "one of: tdcfos, tdcios, tdc" in node.describe_parameter("law").additional_constraints


def test_declare_takes_overrides_and_coerces(make_node):
    from delta_common.ros_params import declare_parameters

    node = make_node("-p", "law:=tdcios", "-p", "lambda_order:=1", "-p", "k_d:=[1, 2, 3]")
    values = declare_parameters(node, SPECS)
    assert values.law == "tdcios"
    assert values.lambda_order == 1.0 and isinstance(values.lambda_order, float)
    assert values.k_d == [1.0, 2.0, 3.0]
    assert node.get_parameter("lambda_order").value == 1.0


def test_declare_reads_params_file(make_node, tmp_path):
    from delta_common.ros_params import declare_parameters

    path = tmp_path / "params.yaml"
    path.write_text("infra_file_node:\n  ros__parameters:\n    law: tdc\n    gl_memory: 50\n")
    node = make_node("--params-file", str(path), name="infra_file_node")
    values = declare_parameters(node, SPECS)
    assert (values.law, values.gl_memory) == ("tdc", 50)


@pytest.mark.parametrize(
    ("override", "expected"),
    [
        ("law:=foo", "parameter 'law': value 'foo' is not one of"),
        ("lambda_order:=2.5", "parameter 'lambda_order': value 2.5 is outside"),
        ("gl_memory:=abc", "parameter 'gl_memory': value 'abc' has type str"),
        ("lamda_order:=0.2", "unknown parameter 'lamda_order'"),
    ],
)
def test_declare_rejects_bad_overrides(make_node, override, expected):
    from delta_common.ros_params import declare_parameters

    node = make_node("-p", override)
    with pytest.raises(ParameterValidationError) as info:
        declare_parameters(node, SPECS)
    assert expected in str(info.value)
    assert "\n" not in str(info.value)


def test_runtime_changes_are_validated(make_node):
    from rclpy.parameter import Parameter

    from delta_common.ros_params import declare_parameters

    node = make_node()
    declare_parameters(node, SPECS)
    ok, out_of_range, bad_element, read_only = node.set_parameters([
        Parameter("lambda_order", value=0.5),
        Parameter("lambda_order", value=3.0),  # rclpy's own range check (descriptor)
        Parameter("k_d", value=[1.0, -5.0, 1.0]),  # per-element range: the spec's check
        Parameter("gl_memory", value=10),
    ])
    assert ok.successful
    assert not out_of_range.successful and "lambda_order" in out_of_range.reason
    assert not bad_element.successful and "element [1] -5.0 is outside" in bad_element.reason
    assert not read_only.successful
    assert node.get_parameter("lambda_order").value == 0.5
    assert list(node.get_parameter("k_d").value) == [1800.474] * 3


# ======================================================================================
# messages
# ======================================================================================
def test_validators_give_reasons():
    from sensor_msgs.msg import JointState
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    from delta_common.messages import (
        JOINT_NAMES,
        effort_command_problem,
        joint_state_problem,
        trajectory_problem,
    )

    names = list(JOINT_NAMES)
    state = JointState(name=["joint_2", "joint_1", "joint_3"], position=[0.0] * 3,
                       velocity=[0.0] * 3)
    assert "not ['joint_1', 'joint_2', 'joint_3'] in order" in joint_state_problem(state)
    state = JointState(name=names, position=[0.0] * 3, velocity=[0.0, math.nan, 0.0])
    assert joint_state_problem(state) == "velocity[1] is not finite (nan)"
    assert joint_state_problem(JointState(name=names, position=[0.0] * 3,
                                          velocity=[0.0] * 3)) is None
    assert effort_command_problem(JointState(name=names, effort=[0.0] * 3)) is None
    assert "effort has 0 values" in effort_command_problem(JointState(name=names))
    point = JointTrajectoryPoint(positions=[0.1, 0.2, 0.3], velocities=[0.0] * 3,
                                 accelerations=[0.0] * 3)
    ref = JointTrajectory(joint_names=names, points=[point])
    assert trajectory_problem(ref) is None
    ref.points = []
    assert trajectory_problem(ref) == "trajectory has 0 points, expected 1"


# ======================================================================================
# diagnostics
# ======================================================================================
def test_diagnostics_report_content(make_node):
    from delta_common.diagnostics import (
        LEVEL_OK,
        LEVEL_WARN,
        REJECTED,
        WATCHDOG_TRIPS,
        LoopDiagnostics,
        status_values,
    )

    node = make_node()
    t = {"now": 0}
    diag = LoopDiagnostics(node, nominal_period_s=1e-3, publish_period_s=100.0,
                           clock_ns=lambda: t["now"])
    # 1001 ticks: 1000 periods, 990 of 1.000 ms and 10 of 1.500 ms, in 1.005 s
    for k in range(1001):
        if k:
            t["now"] += 1_500_000 if k % 100 == 0 else 1_000_000
        diag.tick(t["now"])
        diag.latency_ns(200_000 + (k % 2) * 100_000)
    diag.count(REJECTED, 2)
    report = diag.build(t["now"])
    values = status_values(report)
    status = report.status[0]
    assert status.name == f"{node.get_name()}: loop" and status.level == LEVEL_OK
    assert float(values["loop rate [Hz]"]) == pytest.approx(1001 / 1.005, rel=1e-3)
    assert float(values["period p50 [us]"]) == pytest.approx(1000.0)
    assert float(values["period max [us]"]) == pytest.approx(1500.0)
    assert float(values["jitter p50 [us]"]) == pytest.approx(0.0)
    assert float(values["jitter max [us]"]) == pytest.approx(500.0)
    assert float(values["latency max [us]"]) == pytest.approx(300.0)
    assert values[REJECTED] == "2" and values[WATCHDOG_TRIPS] == "0"
    assert values["steps"] == "1001"
    # next window: a watchdog trip and a low rate make it WARN
    diag.min_rate_hz = 900.0
    diag.count(WATCHDOG_TRIPS)
    t["now"] += 1_000_000_000
    diag.tick(t["now"])
    report = diag.build(t["now"])
    assert report.status[0].level == LEVEL_WARN
    assert "1 watchdog trips" in report.status[0].message
    assert "below 900 Hz" in report.status[0].message


def test_diagnostics_published_once_per_period_and_fast_loop_takes_it(make_node):
    from diagnostic_msgs.msg import DiagnosticArray

    from delta_common import qos
    from delta_common.diagnostics import LoopDiagnostics, status_values
    from delta_common.discovery import wait_for_matched
    from delta_common.fast_loop import FastLoop

    publisher_node = make_node()
    listener = make_node()
    loop = FastLoop(listener, housekeeping_period_s=None)
    sub = loop.create_subscription(DiagnosticArray, qos.DIAGNOSTICS, qos.diagnostics_qos())
    t = {"now": 0}
    diag = LoopDiagnostics(publisher_node, publish_period_s=1.0, clock_ns=lambda: t["now"])
    wait_for_matched([diag.publisher], [sub], timeout_s=10.0, settle_s=0.1)
    for _ in range(2500):  # 2.5 s of 1 kHz ticks on the fake clock: two reports
        t["now"] += 1_000_000
        diag.tick(t["now"])
    assert diag.published == 2
    got = [loop.wait_for_message(sub, 5.0), loop.wait_for_message(sub, 5.0)]
    assert loop.take(sub) is None
    mine = [m for m in got if m.status[0].hardware_id == publisher_node.get_name()]
    assert len(mine) == 2
    assert float(status_values(mine[0])["loop rate [Hz]"]) == pytest.approx(1000.0, rel=1e-3)
    loop.close()


# ======================================================================================
# processes (ROS-free)
# ======================================================================================
@pytest.mark.nodes
def test_process_environment_and_log_capture(tmp_path, domain_id):
    env = ros_environment(domain_id)
    assert env["ROS_DOMAIN_ID"] == str(domain_id)
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    code = """
        import os, signal, sys, time
        print("domain", os.environ["ROS_DOMAIN_ID"], os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"])
        print("group leader", os.getpgrp() == os.getpid(), flush=True)
        signal.signal(signal.SIGINT, lambda *a: sys.exit(0))
        time.sleep(60)
    """
    with start_process("child", _python_child(code), domain_id=domain_id,
                       log_dir=tmp_path) as proc:
        log = _wait_for_output(proc, "group leader")
        result = proc.stop()
    assert f"domain {domain_id} LOCALHOST" in log and "group leader True" in log
    assert result.signal_used == "SIGINT" and result.returncode == 0 and result.clean
    assert (tmp_path / "child.log").read_text().startswith("domain")


@pytest.mark.nodes
def test_stubborn_process_group_is_killed(tmp_path, domain_id):
    code = """
        import signal, subprocess, sys, time
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        child = subprocess.Popen([sys.executable, "-c",
            "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN);"
            " signal.signal(signal.SIGINT, signal.SIG_IGN); time.sleep(60)"])
        print("grandchild", child.pid, flush=True)
        time.sleep(60)
    """
    procs = ProcessSet(domain_id, tmp_path, sigint_grace_s=0.3, sigterm_grace_s=0.3)
    with procs:
        proc = procs.start("stubborn", _python_child(code))
        log = _wait_for_output(proc, "grandchild")
        grandchild = int(log.split("grandchild")[1].split()[0])
    result = proc.stop_result
    assert result is not None and result.signal_used == "SIGKILL"
    assert result.returncode == -signal.SIGKILL
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and process_alive(grandchild):
        time.sleep(0.05)
    assert not process_alive(grandchild)


@pytest.mark.nodes
def test_stop_all_together_signals_every_process_once_before_waiting(tmp_path, domain_id):
    # Each child ends a while after its SIGINT, as a node does; a second SIGINT kills it
    # (the default action, as delta_common.stop), so a repeated signal shows as -SIGINT.
    # "c" (stopped first) ends soonest: "a" and "b" are still ending when their turn comes.
    code = """
        import signal, sys, time
        def first(signum, frame):
            print("got", time.monotonic(), flush=True)
            signal.signal(signal.SIGINT, signal.SIG_DFL)
            time.sleep(float(sys.argv[1]))
            print("exit", time.monotonic(), flush=True)
            sys.exit(0)
        signal.signal(signal.SIGINT, first)
        print("ready", flush=True)
        while True:
            time.sleep(1)
    """
    with ProcessSet(domain_id, tmp_path) as procs:
        for name, ends_after_s in (("a", "1.0"), ("b", "1.0"), ("c", "0.2")):
            procs.start(name, [*_python_child(code), ends_after_s])
        for name in ("a", "b", "c"):
            _wait_for_output(procs[name], "ready")
        results = procs.stop_all(together=True)
    assert all(r.clean and r.signal_used == "SIGINT" for r in results.values()), results
    logs = {name: procs[name].read_log().split() for name in ("a", "b", "c")}
    got = [float(words[words.index("got") + 1]) for words in logs.values()]
    exited = [float(words[words.index("exit") + 1]) for words in logs.values()]
    assert max(got) < min(exited), (got, exited)  # all signalled before any had ended


@pytest.mark.nodes
def test_start_errors_and_set_rules(tmp_path, domain_id):
    with pytest.raises(ProcessError, match="cannot start"):
        start_process("missing", ["/nonexistent/program"], domain_id=domain_id)
    with pytest.raises(ProcessError, match="domain ID"):
        start_process("bad", ["true"], domain_id=300)
    with ProcessSet(domain_id, tmp_path) as procs:
        procs.start("a", ["true"])
        with pytest.raises(ProcessError, match="already"):
            procs.start("a", ["true"])
        assert procs["a"].wait(5.0) == 0
    assert procs["a"].stop_result.signal_used == "none"


def test_domain_leases_are_exclusive_and_skip_busy_domains():
    with lease_domain_id(TEST_DOMAINS) as first, lease_domain_id(TEST_DOMAINS) as second:
        assert first != second
    # A bound RTPS unicast port looks like a live participant: that domain is skipped.
    with lease_domain_id(TEST_DOMAINS) as free:
        pass
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("0.0.0.0", rtps_unicast_port(free, 0)))
        assert domain_has_participants(free)
        with lease_domain_id(TEST_DOMAINS) as other:
            assert other != free


# ======================================================================================
# node processes: one-line parameter errors, clean stop, a lockstep pair
# ======================================================================================
CHILD_NODE = """
    import sys
    from delta_common.ros_params import ParamSpec, declare_parameters
    from delta_common.fast_loop import FastLoop
    from delta_common.node_main import run_node

    SPECS = (ParamSpec("law", "tdcfos", "law", choices=("tdcfos", "tdcios", "tdc")),
             ParamSpec("gain", 1.0, "gain", range=(0.0, 10.0)))

    def body(session):
        node = session.create_node("infra_child")
        values = declare_parameters(node, SPECS)
        loop = FastLoop(node)
        print("ready", values.law, values.gain, flush=True)
        while True:
            loop.wait(1.0)

    sys.exit(run_node("infra_child", body))
"""


@pytest.mark.nodes
def test_bad_parameters_stop_the_node_with_one_line(tmp_path, domain_id):
    bad_yaml = tmp_path / "bad.yaml"
    bad_yaml.write_text("infra_child:\n  ros__parameters:\n    gain: [1,\n")
    cases = {
        "enum": (["--ros-args", "-p", "law:=foo"], "parameter 'law'"),
        "range": (["--ros-args", "-p", "gain:=11.0"], "parameter 'gain'"),
        "missing": (["--ros-args", "--params-file", str(tmp_path / "none.yaml")],
                    "params file not found"),
        "malformed": (["--ros-args", "--params-file", str(bad_yaml)], "malformed YAML"),
        "rcl": (["--ros-args", "-p", "gain:=[1,"], "parameter override rule"),
    }
    procs = {
        name: subprocess.Popen(
            [*_python_child(CHILD_NODE), *args], env={**ros_environment(domain_id),
                                                      **_child_env()},
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
        )
        for name, (args, _) in cases.items()
    }
    try:
        for name, proc in procs.items():
            out, err = proc.communicate(timeout=30)
            lines = err.strip().splitlines()
            assert proc.returncode == 2, (name, out, err)
            assert len(lines) == 1, (name, err)
            assert lines[0].startswith("infra_child: ") and cases[name][1] in lines[0], lines
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()


@pytest.mark.nodes
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_node_stops_cleanly_on_signal(tmp_path, domain_id, signum):
    with start_process(f"node_{signum}", [*_python_child(CHILD_NODE), "--ros-args", "-p",
                                          "law:=tdc"], domain_id=domain_id, log_dir=tmp_path,
                       extra_env=_child_env()) as proc:
        _wait_for_output(proc, "ready tdc 1.0")
        time.sleep(0.3)  # inside loop.wait
        proc.send_signal(signum)
        rc = proc.wait(10.0)
        log = proc.read_log()
    assert rc == 0, log
    assert "Traceback" not in log


LOCKSTEP_PAIR = """
    import sys
    from sensor_msgs.msg import JointState
    from delta_common import qos
    from delta_common.diagnostics import LoopDiagnostics
    from delta_common.messages import (JOINT_NAMES, effort_command_problem, header_stamp_ns,
                                       joint_state_problem, set_stamp)
    from delta_common.discovery import wait_for_matched
    from delta_common.fast_loop import FastLoop
    from delta_common.node_main import run_node
    from delta_common.timebase import step_stamp_ns

    ROLE, STEPS = sys.argv[1], int(sys.argv[2])

    def simulator(session):
        node = session.create_node("infra_sim")
        loop = FastLoop(node)
        pub = node.create_publisher(JointState, qos.JOINT_STATES, qos.data_qos())
        sub = loop.create_subscription(JointState, qos.EFFORT_COMMAND, qos.data_qos())
        wait_for_matched([pub], [sub], timeout_s=20.0)
        state = JointState(name=list(JOINT_NAMES), position=[0.0] * 3, velocity=[0.0] * 3)
        for k in range(STEPS):
            set_stamp(state.header.stamp, step_stamp_ns(k))
            state.position[0] = k * 1e-3
            pub.publish(state)
            msg = loop.wait_for_message(sub, 5.0)
            assert effort_command_problem(msg) is None
            assert header_stamp_ns(msg) == step_stamp_ns(k), (k, header_stamp_ns(msg))
            assert msg.effort[0] == -k * 1e-3
        print("lockstep ok", STEPS, flush=True)

    def controller(session):
        node = session.create_node("infra_ctl")
        loop = FastLoop(node)
        sub = loop.create_subscription(JointState, qos.JOINT_STATES, qos.data_qos())
        pub = node.create_publisher(JointState, qos.EFFORT_COMMAND, qos.data_qos())
        command = JointState(name=list(JOINT_NAMES), effort=[0.0] * 3)
        diag = LoopDiagnostics(node)
        print("controller up", flush=True)
        while True:
            loop.wait(1.0)
            msg = loop.take(sub)
            if msg is None:
                continue
            if joint_state_problem(msg):
                diag.count("rejected messages")
                continue
            command.header.stamp = msg.header.stamp
            command.effort[0] = -msg.position[0]
            pub.publish(command)
            diag.tick()

    sys.exit(run_node("infra_" + ROLE, simulator if ROLE == "sim" else controller))
"""


@pytest.mark.nodes
def test_lockstep_pair_over_dds_answers_every_step_once(tmp_path, domain_id):
    with ProcessSet(domain_id, tmp_path, extra_env=_child_env()) as procs:
        ctl = procs.start("ctl", [*_python_child(LOCKSTEP_PAIR), "ctl", "0"])
        sim = procs.start("sim", [*_python_child(LOCKSTEP_PAIR), "sim", "300"])
        rc = sim.wait(60.0)
        assert rc == 0, sim.read_log() + ctl.read_log()
        assert "lockstep ok 300" in sim.read_log()
    result = ctl.stop_result
    assert result is not None and result.clean, (result, ctl.read_log())


# ======================================================================================
# the loop in-process: pairing, stamps, housekeeping
# ======================================================================================
def test_wait_for_stamp_skips_other_stamps_and_times_out(make_node):
    from sensor_msgs.msg import JointState

    from delta_common import qos
    from delta_common.cdr import stamp_ns
    from delta_common.discovery import wait_for_matched
    from delta_common.fast_loop import FastLoop
    from delta_common.messages import JOINT_NAMES, joint_states_codec, set_stamp
    from delta_common.timebase import step_stamp_ns

    node = make_node()
    loop = FastLoop(node, housekeeping_period_s=None)
    topic = f"/infra_test/stamps_{os.getpid()}"
    pub = node.create_publisher(JointState, topic, qos.data_qos())
    sub = loop.create_subscription(JointState, topic, qos.data_qos())
    raw_sub = loop.create_subscription(JointState, topic, qos.data_qos(), raw=True)
    wait_for_matched([pub], [sub, raw_sub], timeout_s=10.0, settle_s=0.1)
    msg = JointState(name=list(JOINT_NAMES), position=[0.0] * 3, velocity=[0.0] * 3,
                     effort=[0.0] * 3)
    for k in (3, 4, 5):
        set_stamp(msg.header.stamp, step_stamp_ns(k))
        pub.publish(msg)
    others = []
    msg = loop.wait_for_stamp(sub, step_stamp_ns(4), 5.0, on_other=lambda m, s: others.append(s))
    assert msg.header.stamp.nanosec == 4_000_000 and others == [3_000_000]
    raw = loop.wait_for_stamp(raw_sub, step_stamp_ns(5), 5.0, stamp_of=stamp_ns)
    assert isinstance(raw, bytes) and joint_states_codec().layout.matches(raw)
    with pytest.raises(TimeoutError, match="stamped 9000000 ns"):
        loop.wait_for_stamp(sub, step_stamp_ns(9), 0.2)
    loop.remove_subscription(raw_sub)
    assert loop.subscriptions == [sub]
    loop.close()


def test_housekeeping_serves_other_entities_but_not_the_fast_subscriptions(make_node):
    from std_msgs.msg import String

    from delta_common import qos
    from delta_common.discovery import wait_for_matched
    from delta_common.fast_loop import FastLoop

    node = make_node()
    topic = f"/infra_test/house_{os.getpid()}"
    ticks, callbacks = [], []
    node.create_timer(0.01, lambda: ticks.append(1))
    slow = node.create_subscription(String, topic, lambda m: callbacks.append(m.data), 10)
    loop = FastLoop(node, housekeeping_period_s=0.02)
    fast = loop.create_subscription(String, topic, qos.data_qos())
    pub = node.create_publisher(String, topic, qos.data_qos())
    wait_for_matched([pub], [fast, slow], timeout_s=10.0, settle_s=0.1)
    for i in range(3):
        pub.publish(String(data=str(i)))
    deadline = time.monotonic() + 5.0
    while (len(callbacks) < 3 or not ticks) and time.monotonic() < deadline:
        loop.wait(0.02)
    assert callbacks == ["0", "1", "2"] and ticks
    assert [loop.take(fast).data for _ in range(3)] == ["0", "1", "2"]  # not stolen
    loop.close()


@pytest.mark.nodes
def test_lockstep_pair_stops_cleanly_mid_run(tmp_path, domain_id):
    with ProcessSet(domain_id, tmp_path, extra_env=_child_env()) as procs:
        ctl = procs.start("ctl", [*_python_child(LOCKSTEP_PAIR), "ctl", "0"])
        sim = procs.start("sim", [*_python_child(LOCKSTEP_PAIR), "sim", "10000000"])
        _wait_for_output(ctl, "controller up")
        time.sleep(2.5)  # discovery done, stepping
        assert sim.running(), sim.read_log()
        sim.send_signal(signal.SIGTERM)
        ctl.send_signal(signal.SIGINT)
        codes = (sim.wait(10.0), ctl.wait(10.0))
        logs = sim.read_log() + ctl.read_log()
    assert codes == (0, 0), logs
    assert "Traceback" not in logs


# ======================================================================================
# the Fast DDS profile nodes load by default
# ======================================================================================
def test_default_fastdds_profile_unless_the_variable_says_otherwise(monkeypatch, tmp_path):
    from delta_common.config import (
        FASTDDS_PROFILE_ENV,
        config_path,
        use_default_fastdds_profile,
    )

    monkeypatch.delenv(FASTDDS_PROFILE_ENV, raising=False)
    project = str(config_path("fastdds_profile.xml"))
    assert use_default_fastdds_profile() == project == os.environ[FASTDDS_PROFILE_ENV]
    own = tmp_path / "own.xml"
    monkeypatch.setenv(FASTDDS_PROFILE_ENV, str(own))
    assert use_default_fastdds_profile() == str(own) == os.environ[FASTDDS_PROFILE_ENV]
    monkeypatch.setenv(FASTDDS_PROFILE_ENV, "")  # set but empty: Fast DDS's own defaults
    assert use_default_fastdds_profile() == "" == os.environ[FASTDDS_PROFILE_ENV]


# A node process (init_ros) with a reliable writer, a plain rclpy reader in another
# process: the time until the reader acknowledged each sample. The profile's 50 ms
# heartbeat bounds it; with Fast DDS's default of 3 s the simulator waited 1.9-2.7 s at
# every episode's end.
ACK_READER = """
    import rclpy
    from std_msgs.msg import Int32
    from delta_common.qos import data_qos
    rclpy.init()
    node = rclpy.create_node("ack_reader")
    sub = node.create_subscription(Int32, "/ack_probe", lambda m: None, data_qos(10))
    print("reader up", flush=True)
    rclpy.spin(node)
"""
ACK_WRITER = """
    import os, statistics, time
    import rclpy
    from rclpy.duration import Duration
    from std_msgs.msg import Int32
    from delta_common.node_main import init_ros
    from delta_common.qos import data_qos
    context = init_ros(["probe"])
    print("profile", os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE"), flush=True)
    writer = rclpy.create_node("ack_writer", context=context)
    pub = writer.create_publisher(Int32, "/ack_probe", data_qos(10))
    deadline = time.monotonic() + 30
    while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.5)
    waits = []
    for i in range(7):
        pub.publish(Int32(data=i))
        begun = time.monotonic()
        acked = pub.wait_for_all_acked(Duration(seconds=5))
        waits.append(time.monotonic() - begun if acked else 5.0)
        time.sleep(0.13)  # another phase of the heartbeat each time
    print(f"median ack wait {statistics.median(waits):.3f} s", flush=True)
"""


@pytest.mark.nodes
def test_a_node_started_by_hand_loads_the_profile_and_gets_acknowledged_at_once(
        tmp_path, domain_id, monkeypatch):
    from delta_common.config import FASTDDS_PROFILE_ENV, config_path

    monkeypatch.delenv(FASTDDS_PROFILE_ENV, raising=False)  # as in a user's shell
    with ProcessSet(domain_id, tmp_path, extra_env=_child_env()) as procs:
        reader = procs.start("ack_reader", _python_child(ACK_READER))
        _wait_for_output(reader, "reader up", timeout_s=30.0)
        writer = procs.start("ack_writer", _python_child(ACK_WRITER))
        log = _wait_for_output(writer, "median ack wait", timeout_s=90.0)
    assert f"profile {config_path('fastdds_profile.xml')}" in log, log
    assert "XMLPARSER" not in log and "Error" not in log, log
    median = float(log.split("median ack wait ")[1].split()[0])
    assert median < 0.5, f"readers acknowledged after {median} s (heartbeat period?)\n{log}"
