"""``delta_compose``: nodes in one process keep their names, parameters, services and
/diagnostics, seen from outside the process (issue 16)."""

from __future__ import annotations

import sys
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from graph_helpers import STATE_TOPICS, TopicListener
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.serialization import deserialize_message

from delta_common.processes import ProcessSet, lease_domain_id
from delta_experiment.headless import run_episode
from delta_experiment.variants import variant

pytestmark = pytest.mark.nodes
STEPS = 250
COMPOSE = [sys.executable, "-m", "delta_common.compose"]


def _call(node, srv_type, name, request, timeout=30.0):
    client = node.create_client(srv_type, name)
    assert client.wait_for_service(timeout_sec=timeout), name
    future = client.call_async(request)
    deadline = time.monotonic() + timeout
    while not future.done():
        assert time.monotonic() < deadline, f"{name}: no answer"
        time.sleep(0.01)
    return future.result()


def _get(node, target: str, name: str):
    response = _call(node, GetParameters, f"/{target}/get_parameters",
                     GetParameters.Request(names=[name]))
    value = response.values[0]
    return {ParameterType.PARAMETER_STRING: value.string_value,
            ParameterType.PARAMETER_INTEGER: value.integer_value,
            ParameterType.PARAMETER_DOUBLE: value.double_value}[value.type]


@pytest.fixture(scope="module")
def composed(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("compose")
    params = tmp / "graph.yaml"
    params.write_text(
        "delta_controller:\n  ros__parameters:\n    law: tdcios\n"
        "    edot_source: reference_velocity\n"
        "delta_simulator:\n  ros__parameters:\n    expected_subscribers: 3\n"
        "    lockstep_timeout: 30.0\n    after_steps: wait_for_reset\n")
    with lease_domain_id(range(50, 60)) as domain:
        listener = TopicListener(domain, [*STATE_TOPICS, ("/diagnostics", DiagnosticArray)])
        try:
            with ProcessSet(domain, tmp / "logs") as procs:
                # A bare -p goes to the nodes that have the parameter (the trajectory),
                # node:param to one node.
                graph = procs.start("graph", [
                    *COMPOSE, "simulator", "controller", "trajectory", "--ros-args",
                    "--params-file", str(params), "-p", "scenario:=scenario2",
                    "-p", f"delta_simulator:steps:={STEPS}"])
                deadline = time.monotonic() + 240
                while "lockstep: done" not in graph.read_log():
                    assert graph.running(), graph.read_log()[-3000:]
                    assert time.monotonic() < deadline, graph.read_log()[-3000:]
                    time.sleep(0.2)
                time.sleep(1.5)  # a /diagnostics report of every node after the run
                seen = {"names": sorted(listener.node.get_node_names()),
                        "law": _get(listener.node, "delta_controller", "law"),
                        "scenario": _get(listener.node, "delta_trajectory", "scenario"),
                        "steps": _get(listener.node, "delta_simulator", "steps")}
                bad = _call(listener.node, SetParameters, "/delta_controller/set_parameters",
                            SetParameters.Request(parameters=[Parameter(
                                name="lambda_order", value=ParameterValue(
                                    type=ParameterType.PARAMETER_DOUBLE,
                                    double_value=1.5))]))
                seen["refused"] = bad.results[0]
                good = _call(listener.node, SetParameters, "/delta_controller/set_parameters",
                             SetParameters.Request(parameters=[Parameter(
                                 name="law", value=ParameterValue(
                                     type=ParameterType.PARAMETER_STRING,
                                     string_value="tdcfos"))]))
                seen["switched"] = good.results[0]
                seen["law_after"] = _get(listener.node, "delta_controller", "law")
                result = graph.stop()
                seen["stop"] = result
                seen["log"] = graph.read_log()
        finally:
            listener.close()
    return listener, seen


def test_one_process_keeps_each_nodes_name_parameters_and_diagnostics(composed) -> None:
    listener, seen = composed
    assert {"delta_simulator", "delta_controller", "delta_trajectory"} <= set(seen["names"])
    assert (seen["law"], seen["scenario"], seen["steps"]) == ("tdcios", "scenario2", STEPS)
    reports = {status.name for raw in listener.raw["/diagnostics"]
               for status in deserialize_message(raw, DiagnosticArray).status}
    assert {"delta_simulator: loop", "delta_controller: loop",
            "delta_trajectory: loop"} <= reports
    # Parameter services of the composed controller validate as the node alone does.
    assert not seen["refused"].successful and "lambda_order" in seen["refused"].reason
    assert seen["switched"].successful and seen["law_after"] == "tdcfos"
    assert seen["stop"].clean, (seen["stop"], seen["log"][-2000:])


def test_composed_lockstep_equals_headless(composed) -> None:
    listener, _seen = composed
    record = run_episode("tdcios", "scenario2", params=variant("tdcios_rv").params(),
                         max_steps=STEPS)
    messages = listener.messages
    states, commands = messages["/joint_states"], messages["/effort_command"]
    # The composed loop outruns this Python listener, whose samples the writers' history
    # (keep last 100) may drop: compare every step it did get, and it got most.
    steps = [k for k in range(STEPS) if k * 1_000_000 in states and k * 1_000_000 in commands]
    assert len(steps) >= 0.9 * STEPS, len(steps)
    q = np.array([states[k * 1_000_000].position for k in steps])
    tau = np.array([commands[k * 1_000_000].effort for k in steps])
    assert np.abs(q - record.q[steps]).max() < 1e-9
    assert np.abs(tau - record.tau[steps]).max() < 1e-9


@pytest.mark.parametrize(("args", "message"), [
    (["controller", "trajectory", "--ros-args", "-p", "delta_controller:lambda_order:=1.5"],
     "delta_controller: parameter 'lambda_order'"),
    (["controller", "trajectory", "--ros-args", "-p", "no_such_parameter:=1"],
     "parameter 'no_such_parameter' is not a parameter of any node of this process"),
    (["controller", "controller"], "node 'controller' given twice"),
])
def test_bad_arguments_stop_the_process_with_one_line(tmp_path, args, message) -> None:
    with lease_domain_id(range(50, 60)) as domain, ProcessSet(domain, tmp_path) as procs:
        proc = procs.start("graph", [*COMPOSE, *args])
        assert proc.wait(timeout=120) == 2
        assert message in proc.read_log(), proc.read_log()[-2000:]
