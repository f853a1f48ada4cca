"""``delta_experiment`` over the graph: processes, bags, analysis, tables (issue 4/5)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from graph_helpers import children_of, process_alive
from rosbags.highlevel import AnyReader

from delta_bag.analysis import load_run
from delta_common.realtime import fifo_permitted
from delta_experiment.cli import main
from delta_experiment.graph import node_priorities
from delta_viz.animation import count_frames, frame_times

pytestmark = [pytest.mark.nodes, pytest.mark.slow]
STEPS = 400


def test_graph_experiment_records_bags_and_prints_tables(tmp_path, capsys) -> None:
    code = main(["--scenarios", "scenario1", "--laws", "tdcfos", "tdcios",
                 "--max-steps", str(STEPS), "--out", str(tmp_path)])
    printed = capsys.readouterr().out
    assert code == 0, printed[-3000:]
    assert "Scenario 1 (Table 3)" in printed and "TDCIOS (paper, as rad)" in printed
    assert "step 400/400" in printed  # progress lines from the simulator
    run_dir = next(tmp_path.iterdir())
    payload = json.loads((run_dir / "results.json").read_text())
    fos = payload["results"]["scenario1"]["tdcfos"]
    ios = payload["results"]["scenario1"]["tdcios"]
    assert all(0 < v < 0.01 for v in fos["rmse"] + ios["rmse"])
    for law in ("tdcfos", "tdcios"):
        bag = run_dir / "bags" / f"scenario1_{law}"
        with AnyReader([bag]) as reader:
            counts = {c.topic: c.msgcount for c in reader.connections}
        # Every step's state (plus the final one) and every answer are in the bag.
        assert counts["/joint_states"] == STEPS + 1
        assert counts["/effort_command"] >= STEPS
        assert counts["/reference"] >= STEPS
    assert (run_dir / "analysis" / "tracking_error_scenario1.png").stat().st_size > 10_000
    # One animation per scenario (its first law's bag) next to the figures, one frame per
    # 1/15 s of the bag's paired samples; and the bags show the robot.
    (animation,) = (run_dir / "analysis").glob("animation_scenario1_*")
    assert animation.stem == "animation_scenario1_tdcfos"
    series = load_run(run_dir / "bags" / "scenario1_tdcfos")
    duration = (series.stamps_ns[-1] - series.stamps_ns[0]) / 1e9
    assert count_frames(animation) == len(frame_times(duration, 15.0, 1.0)) >= STEPS // 70
    with AnyReader([run_dir / "bags" / "scenario1_tdcfos"]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert counts["/robot_description"] == 1 and counts["/robot_markers"] >= 10
    # The runner's visualiser computes q_d from the scenario (reference_source:=scenario):
    # its running RMSE is that of the bag's /joint_states against /reference.
    with AnyReader([run_dir / "bags" / "scenario1_tdcfos"]) as reader:
        rows = [reader.deserialize(raw, c.msgtype).data for c, _, raw in
                reader.messages([c for c in reader.connections
                                 if c.topic == "/tracking_error"])]
    last = rows[-1]
    upto = series.stamps_ns <= round(last[0] * 1e9)
    rmse = np.sqrt(np.mean(series.error[upto] ** 2, axis=0))
    assert np.allclose(last[4:7], rmse, rtol=1e-9), (last[4:7], rmse)
    # --realtime-priority auto: every node under SCHED_FIFO where the kernel permits it
    # (each logs its policy), else normal scheduling, said once by the runner.
    logs = run_dir / "logs"  # one log per node: the graph is started once for every run
    if fifo_permitted():
        for node, priority in node_priorities(50, "lockstep").items():
            log = (logs / f"{node}.log").read_text()
            assert f"real-time scheduling: SCHED_FIFO {priority} on" in log, (node, log)
    else:
        assert "normal scheduling (SCHED_FIFO off or not permitted here)" in printed


def test_bad_realtime_priority_is_refused_before_any_node_starts(tmp_path, capsys) -> None:
    assert main(["--realtime-priority", "fast", "--max-steps", "10",
                 "--out", str(tmp_path)]) == 2
    assert "--realtime-priority: 'auto', 'off' or an integer" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())  # no run folder either


def test_sigterm_ends_the_job_and_every_node_it_started(tmp_path) -> None:
    """``kill <runner>`` in the middle of an episode: the runner stops every node it started
    (none outlives it), the bag being written is closed (it reads back), exit status 130
    and one line that says so. Before, SIGTERM ended the runner alone and left the nodes
    running."""
    log = tmp_path / "runner.log"
    with open(log, "w") as out:
        runner = subprocess.Popen(
            [sys.executable, "-m", "delta_experiment.cli", "--scenarios", "scenario1",
             "--laws", "tdcfos", "tdcios", "--seeds", "0", "--out", str(tmp_path / "runs")],
            stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    nodes: list[int] = []
    try:
        deadline = time.monotonic() + 120
        while "starting" not in log.read_text() or " step " not in log.read_text():
            assert runner.poll() is None, log.read_text()[-3000:]
            assert time.monotonic() < deadline, log.read_text()[-3000:]
            time.sleep(0.05)
        nodes = children_of(runner.pid)
        assert len(nodes) >= 4, nodes  # simulator, controller, trajectory, recorder, ...
        runner.send_signal(signal.SIGTERM)
        code = runner.wait(90)
        printed = log.read_text()
        assert code == 130, printed[-3000:]
        assert "stopped by SIGTERM" in printed, printed[-3000:]
        assert not [pid for pid in nodes if process_alive(pid)], printed[-3000:]
        (bag,) = (tmp_path / "runs").glob("*/bags/scenario1_tdcfos")
        with AnyReader([bag]) as reader:
            counts = {c.topic: c.msgcount for c in reader.connections}
        assert counts["/joint_states"] > 0, counts
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(runner.pid, signal.SIGKILL)
        for pid in nodes:  # each node leads its own process group
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(pid, signal.SIGKILL)
