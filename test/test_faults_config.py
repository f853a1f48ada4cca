"""Issue 8, item 6: bad configuration stops each node at start-up with one line.

Every case starts a real node process (simulator, controller or trajectory) with one bad
setting: unknown law, λ outside (0, 1), negative gains, a missing or malformed params
file, a bad value inside a params file, an unknown scenario, a bad mode, a missing or
malformed robot/scenarios YAML. Each must exit with status 2 and write exactly one line
on stderr, ``<node>: <reason>``, naming the parameter (or the file). The cases run in
parallel, in one leased ROS domain (a node creates its DDS participant before it reads
its parameters).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import pytest
import yaml
from faults_helpers import run_cli
from graph_helpers import PY

from delta_common.config import load_robot
from delta_common.processes import lease_domain_id

pytestmark = pytest.mark.nodes

MODULES = {"delta_simulator": "delta_sim.node", "delta_controller": "delta_control.node",
           "delta_trajectory": "delta_traj.node"}


def _files(folder):
    malformed = folder / "malformed.yaml"
    malformed.write_text("delta_controller:\n  ros__parameters:\n    law: [tdcfos\n")
    bad_lambda = folder / "bad_lambda.yaml"
    bad_lambda.write_text("delta_controller:\n  ros__parameters:\n    lambda_order: 1.2\n")
    no_scenario = folder / "scenarios_without_scenario1.yaml"
    no_scenario.write_text("path: {}\nscenarios:\n  scenario2:\n    peak_acceleration: 15.0\n")
    robot = load_robot()
    robot["gear"]["ratio"] = -12.0
    bad_robot = folder / "robot_negative_ratio.yaml"
    bad_robot.write_text(yaml.safe_dump(robot))
    return {"missing": str(folder / "does_not_exist.yaml"), "malformed": str(malformed),
            "bad_lambda": str(bad_lambda),
            "no_scenario": str(no_scenario), "bad_robot": str(bad_robot)}


# (case id, node, ROS arguments after --ros-args, fragment the stderr line must contain)
def _cases(f):
    controller = [
        ("unknown law", ["-p", "law:=pid"], "parameter 'law'"),
        ("lambda 0", ["-p", "lambda_order:=0.0"], "parameter 'lambda_order'"),
        ("lambda 1.5", ["-p", "lambda_order:=1.5"], "parameter 'lambda_order'"),
        ("negative k_d", ["-p", "k_d:=[-1.0,1800.0,1800.0]"], "parameter 'k_d'"),
        ("negative m_bar", ["-p", "m_bar:=[0.001,0.001,-0.001]"], "parameter 'm_bar'"),
        ("bad mode", ["-p", "mode:=fast"], "parameter 'mode'"),
        ("missing params file", ["--params-file", f["missing"]], "params file not found"),
        ("malformed params file", ["--params-file", f["malformed"]], "malformed YAML"),
        ("bad value in params file", ["--params-file", f["bad_lambda"]],
         "parameter 'lambda_order'"),
    ]
    # Both nodes that read the robot and params files.
    files = [
        ("missing params file", ["--params-file", f["missing"]], "params file not found"),
        ("malformed params file", ["--params-file", f["malformed"]], "malformed YAML"),
        ("missing robot config", ["-p", f"robot_config:={f['missing']}"],
         "parameter 'robot_config'"),
        ("bad value in robot config", ["-p", f"robot_config:={f['bad_robot']}"],
         "gear.ratio: must be > 0"),
    ]
    simulator = [
        ("bad mode", ["-p", "mode:=fast"], "parameter 'mode'"),
        ("negative watchdog", ["-p", "watchdog_timeout:=-0.005"], "parameter 'watchdog_timeout'"),
        *files,
        ("malformed scenarios config", ["-p", f"scenarios_config:={f['malformed']}"],
         "parameter 'scenarios_config'"),
    ]
    trajectory = [
        ("unknown scenario", ["-p", "scenario:=scenario9"], "parameter 'scenario'"),
        ("scenario not in its file", ["-p", f"scenarios_config:={f['no_scenario']}"],
         "parameter 'scenario'"),
        ("mode is not its parameter", ["-p", "mode:=realtime"], "unknown parameter 'mode'"),
        *files,
    ]
    return [(f"{node}: {name}", node, args, fragment)
            for node, rows in (("delta_controller", controller), ("delta_simulator", simulator),
                               ("delta_trajectory", trajectory))
            for name, args, fragment in rows]


CASE_IDS = [case[0] for case in _cases({k: "" for k in (
    "missing", "malformed", "bad_lambda", "no_scenario", "bad_robot")})]


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory):
    files = _files(tmp_path_factory.mktemp("faults_config"))
    cases = _cases(files)
    with lease_domain_id(range(80, 85)) as domain, ThreadPoolExecutor(6) as pool:
        futures = {case_id: pool.submit(run_cli, [PY, "-m", MODULES[node], "--ros-args", *args],
                                        domain, 60.0)
                   for case_id, node, args, _ in cases}
        results = {case_id: future.result() for case_id, future in futures.items()}
    return {case_id: (node, fragment, results[case_id]) for case_id, node, _, fragment in cases}


@pytest.mark.parametrize("case_id", CASE_IDS)
def test_bad_configuration_gives_one_line(outcomes, case_id) -> None:
    node, fragment, (code, out, err) = outcomes[case_id]
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2, (code, err[-2000:])
    assert "Traceback" not in err + out
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"{node}: ") and fragment in lines[0], lines[0]
