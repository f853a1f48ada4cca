"""Issue 8, item 9: the graph on two "hosts", two network namespaces joined by a veth pair.

The simulator (the robot PC) runs in one namespace, the controller and the trajectory (the
workstation) in the other; each namespace has only its loopback and its end of a private
/30 link (10.200.0.1 and 10.200.0.2, inside namespaces this test makes and deletes).
Discovery is what a user sets for two hosts: ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``
plus ``ROS_STATIC_PEERS=<the other host>``, so DDS finds the peer over that link only.
Scenario 1 runs 1500 lockstep steps; the states (taken by a listener process next to the
simulator) equal the headless run's, and the veth counters show the traffic crossed the
link. Needs root (``ip netns``); skipped, with the reason, where that is not permitted.
"""

from __future__ import annotations

import json
import os
import subprocess
import textwrap
from pathlib import Path

import numpy as np
import pytest
from graph_helpers import PY

from delta_common.processes import ProcessSet, lease_domain_id
from delta_experiment.headless import run_episode

pytestmark = pytest.mark.nodes

STEPS = 1500
SIM_ADDR, CTL_ADDR = "10.200.0.1", "10.200.0.2"
TEST_DIR = Path(__file__).resolve().parent


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check,
                          timeout=30)


def netns_unavailable() -> str | None:
    """Why network namespaces cannot be used here, or None."""
    probe = f"dtf_probe{os.getpid()}"
    try:
        made = _ip("netns", "add", probe, check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"'ip netns' cannot run: {exc}"
    if made.returncode != 0:
        return f"'ip netns add' is not permitted: {made.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return None


@pytest.fixture(scope="module")
def namespaces():
    reason = netns_unavailable()
    if reason:
        pytest.skip(reason)
    tag = str(os.getpid())
    sim_ns, ctl_ns = f"dtf_sim{tag}", f"dtf_ctl{tag}"
    sim_if, ctl_if = f"dtfs{tag}"[:15], f"dtfc{tag}"[:15]
    try:
        _ip("netns", "add", sim_ns)
        _ip("netns", "add", ctl_ns)
        _ip("link", "add", sim_if, "type", "veth", "peer", "name", ctl_if)
        for ns, dev, addr in ((sim_ns, sim_if, SIM_ADDR), (ctl_ns, ctl_if, CTL_ADDR)):
            _ip("link", "set", dev, "netns", ns)
            _ip("-n", ns, "addr", "add", f"{addr}/30", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        yield {"sim": sim_ns, "ctl": ctl_ns, "sim_if": sim_if}
    finally:
        _ip("link", "del", sim_if, check=False)  # still here only if setup failed early
        for ns in (sim_ns, ctl_ns):  # deleting a namespace deletes its end of the veth
            _ip("netns", "del", ns, check=False)
        left = [ns for ns in (sim_ns, ctl_ns) if ns in _ip("netns", "list").stdout.split()]
        if left:
            raise RuntimeError(f"network namespaces not deleted: {left}")


LISTENER = textwrap.dedent("""
    import json, sys, time
    sys.path.insert(0, {test_dir!r})
    from graph_helpers import STATE_TOPICS, TopicListener
    domain, steps, out = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
    listener = TopicListener(domain, STATE_TOPICS)
    deadline = time.monotonic() + 300
    while listener.counts["/joint_states"] < steps + 1 and time.monotonic() < deadline:
        time.sleep(0.1)
    listener.close()
    states = listener.messages["/joint_states"]
    with open(out, "w") as stream:
        json.dump({{str(s): [list(m.position), list(m.effort)] for s, m in states.items()}},
                  stream)
""")


def _packets(ns: str, dev: str) -> int:
    stats = json.loads(_ip("-n", ns, "-s", "-j", "link", "show", dev).stdout)[0]["stats64"]
    return int(stats["rx"]["packets"]) + int(stats["tx"]["packets"])


@pytest.fixture(scope="module")
def two_host_run(namespaces, tmp_path_factory):
    logs = tmp_path_factory.mktemp("faults_two_hosts")
    listener_py = logs / "listener.py"
    listener_py.write_text(LISTENER.format(test_dir=str(TEST_DIR)))
    out = logs / "states.json"
    # What a user sets on each host: discovery on localhost plus the other host only.
    sim_env = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_STATIC_PEERS": CTL_ADDR}
    ctl_env = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_STATIC_PEERS": SIM_ADDR}

    def in_ns(ns: str, *argv: str) -> list[str]:
        return ["ip", "netns", "exec", ns, *argv]

    def node(module: str, *params: str) -> list[str]:
        argv = [PY, "-m", module, "--ros-args"]
        for p in params:
            argv += ["-p", p]
        return argv

    packets_before = _packets(namespaces["sim"], namespaces["sim_if"])
    with lease_domain_id(range(90, 95)) as domain, ProcessSet(domain, logs) as procs:
        procs.start("listener", in_ns(namespaces["sim"], PY, str(listener_py), str(domain),
                                      str(STEPS), str(out)), extra_env=sim_env)
        procs.start("controller", in_ns(namespaces["ctl"], *node("delta_control.node",
                                                                  "law:=tdcfos")),
                    extra_env=ctl_env)
        procs.start("trajectory", in_ns(namespaces["ctl"], *node("delta_traj.node",
                                                                  "scenario:=scenario1")),
                    extra_env=ctl_env)
        procs.start("simulator", in_ns(namespaces["sim"], *node(
            "delta_sim.node", f"steps:={STEPS}", "expected_subscribers:=3",
            "lockstep_timeout:=30.0", "startup_timeout:=120.0")), extra_env=sim_env)
        code = procs["simulator"].wait(timeout=300)
        assert code == 0, procs["simulator"].read_log()[-3000:]
        assert procs["listener"].wait(timeout=60) == 0, procs["listener"].read_log()[-3000:]
        alive = {name: procs[name].running() for name in ("controller", "trajectory")}
        results = procs.stop_all()
    packets = _packets(namespaces["sim"], namespaces["sim_if"]) - packets_before
    states = {int(s): v for s, v in json.loads(out.read_text()).items()}
    return {"states": states, "alive": alive, "results": results, "packets": packets}


def test_two_hosts_equal_one_host(two_host_run) -> None:
    states = two_host_run["states"]
    assert sorted(states) == [k * 1_000_000 for k in range(STEPS + 1)]
    record = run_episode("tdcfos", "scenario1", max_steps=STEPS)
    q = np.array([states[k * 1_000_000][0] for k in range(STEPS)])
    tau_drive = np.array([states[k * 1_000_000][1] for k in range(STEPS)])  # effort
    assert np.abs(q - record.q).max() < 1e-9
    assert np.abs(tau_drive - record.tau_drive).max() < 1e-9
    assert np.ptp(record.q, axis=0).max() > 0.05  # the robot moved


def test_traffic_crossed_the_link(two_host_run) -> None:
    # Every step: a state to each of two readers and a command back, over the veth.
    print(f"veth packets during the run: {two_host_run['packets']}")
    assert two_host_run["packets"] > 3 * STEPS, two_host_run["packets"]
    assert all(two_host_run["alive"].values()), two_host_run["alive"]
    assert all(r.clean for r in two_host_run["results"].values()), two_host_run["results"]
