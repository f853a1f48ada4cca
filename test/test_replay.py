"""Replay: checks before publishing (broken bags, bad options), and a replay recorded by
the recorder gives the same messages back, with the recorded timing, /clock and --loop."""

from __future__ import annotations

import signal
import sys
import time

import numpy as np
import pytest
from support.synthetic import make_run, write_run_bag

from delta_bag import topics as graph
from delta_bag.bagio import open_bag
from delta_bag.replay import main as replay_main
from delta_common.cdr import decode_columns
from delta_common.processes import ProcessSet

PY = sys.executable
RECORDED = [graph.JOINT_STATES, graph.REFERENCE, graph.EFFORT_COMMAND, graph.CONTROLLER_STATE,
            graph.PLATFORM_POSE, graph.REFERENCE_POSE, graph.CLOCK]


def test_at_least_50_broken_inputs_rejected_before_publishing(broken, capsys):
    cases = [c for c in broken if c.replay_rejects]
    assert len(cases) >= 50
    for case in cases:
        argv = [str(case.path)]
        if case.replay_topics:
            argv += ["--topics", *case.replay_topics]
        code = replay_main(argv)
        captured = capsys.readouterr()
        lines = captured.err.strip().splitlines()
        assert code == 2, case.name
        assert len(lines) == 1 and lines[0].startswith("delta_replay: error: "), case.name
        assert "Traceback" not in captured.err, case.name


@pytest.mark.parametrize("options", [["--rate", "0"], ["--rate", "-2"], ["--clock", "0"],
                                     ["--delay", "-1"], ["--start-offset", "99"],
                                     ["--rate", "fast"], ["--bogus"]])
def test_bad_options_are_one_line_errors(tmp_path, capsys, options):
    bag = write_run_bag(tmp_path / "bag", make_run(0.2))
    assert replay_main([str(bag), *options]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("delta_replay: error: ")


# -- over DDS -------------------------------------------------------------------------------------
def recorder(bag, topics):
    quoted = ",".join(f"'{t}'" for t in topics)
    return [PY, "-m", "delta_bag.recorder_node", "--ros-args", "-p", f"bag_path:={bag}",
            "-p", f"topics:=[{quoted}]"]


@pytest.mark.nodes
def test_recorded_replay_gives_the_same_messages_with_recorded_timing(tmp_path, bag_domain,
                                                                     dds_env):
    source = write_run_bag(tmp_path / "scenario1_tdcfos", make_run(1.0, seed=9),
                           reference_lead=2)
    copy = tmp_path / "copy"
    with ProcessSet(bag_domain, tmp_path / "logs", extra_env=dds_env) as procs:
        rec = procs.start("recorder", recorder(copy, RECORDED))
        play = procs.start("replay", [PY, "-m", "delta_bag.replay", str(source), "--rate", "2",
                                      "--clock", "200", "--exclude", graph.DIAGNOSTICS,
                                      "--wait-for-subscribers", "30"])
        assert play.wait(60) == 0, play.read_log()
        rec.send_signal(signal.SIGINT)
        assert rec.wait(15) == 0, rec.read_log()
    with open_bag(source) as a, open_bag(copy) as b:
        for topic in RECORDED[:-1]:
            original = a.read_raw([topic])[topic]
            replayed = b.read_raw([topic])[topic]
            assert replayed.data == original.data, topic  # same bytes, same order
            span = (replayed.timestamps[-1] - replayed.timestamps[0]) / 1e9
            assert 0.3 < span < 0.8, (topic, span)  # 1 s of bag at rate 2
        clock = b.read_raw([graph.CLOCK])[graph.CLOCK]
        cols = decode_columns(clock.block, graph.CLOCK_TYPE, b.typestore,
                              ["clock.sec", "clock.nanosec"])
        t = cols.numeric["clock.sec"] * 10**9 + cols.numeric["clock.nanosec"]
        assert len(t) > 50 and np.all(np.diff(t) > 0)  # /clock from the bag time
        last = max(a.read_raw([t_])[t_].timestamps[-1] for t_ in RECORDED[:-1])
        assert t[-1] == last  # the final tick is the bag time of the last message


@pytest.mark.nodes
def test_loop_and_topic_selection_until_sigint(tmp_path, bag_domain, dds_env):
    source = write_run_bag(tmp_path / "short", make_run(0.2, seed=10))
    copy = tmp_path / "copy"
    with ProcessSet(bag_domain, tmp_path / "logs", extra_env=dds_env) as procs:
        rec = procs.start("recorder", recorder(copy, [graph.JOINT_STATES, graph.REFERENCE]))
        play = procs.start("replay", [PY, "-m", "delta_bag.replay", str(source), "--loop",
                                      "--rate", "4", "--topics", graph.JOINT_STATES,
                                      "--wait-for-subscribers", "30"])
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and "published" not in play.read_log():
            if copy.exists() and (copy / "copy.mcap").stat().st_size > 150_000:
                break
            time.sleep(0.1)
        play.send_signal(signal.SIGINT)
        assert play.wait(10) == 0, play.read_log()
        rec.send_signal(signal.SIGINT)
        assert rec.wait(15) == 0, rec.read_log()
    with open_bag(source) as a, open_bag(copy) as b:
        original = a.read_raw([graph.JOINT_STATES])[graph.JOINT_STATES].data
        assert graph.REFERENCE not in b.topics or b.topics[graph.REFERENCE].count == 0
        replayed = b.read_raw([graph.JOINT_STATES])[graph.JOINT_STATES].data
    assert len(replayed) >= 2 * len(original)  # looped at least twice
    for start in range(0, len(replayed) - len(original) + 1, len(original)):
        assert replayed[start:start + len(original)] == original
