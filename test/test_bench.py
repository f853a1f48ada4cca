"""``delta_bench`` (issue 7): the JSON it writes and the ROS-free figure computations."""

from __future__ import annotations

import json
import math

import pytest

from delta_bench.suite import (
    BenchError,
    Mark,
    cpu_between,
    linearity,
    main,
    other_cores,
    platform_floor,
    realtime_figures,
    recorder_counts,
    repeated_runs,
)


def test_controller_section_writes_finite_figures_and_machine_info(tmp_path, capsys) -> None:
    out = tmp_path / "bench.json"
    code = main(["--only", "controller", "--repeats", "1", "--controller-steps", "200",
                 "--json", str(out)])
    assert code == 0
    figures = json.loads(out.read_text())
    for key in ("date", "cpu", "cores", "versions", "load_average_at_start", "command"):
        assert key in figures, key
    assert figures["cores"] >= 1
    for package in ("rclpy", "pybullet", "numpy", "rosbags"):
        assert figures["versions"][package] != "not installed", package
    controller = figures["controller"]
    for law in ("tdcfos", "tdcios", "tdc"):
        for memory in (100, 1000, 10000):
            us = controller[f"{law}_{memory}"]["us_per_step"]
            assert math.isfinite(us) and us > 0, (law, memory, us)
        assert isinstance(controller[f"{law}_linearity"]["no_faster_than_linear"], bool)
    assert "grows no faster than linearly" in capsys.readouterr().out


def test_repeated_runs_counts_failures_and_goes_on(capsys) -> None:
    def run_once(name: str, repeat: int) -> dict:
        if (name, repeat) == ("b", 0):
            raise BenchError("x" * 10 + "the end")
        return {"name": name, "repeat": repeat}

    runs: dict = {}
    failures: dict = {}
    done = list(repeated_runs("main job", 2, ["a", "b"], run_once, runs, failures,
                              error_tail=7))
    assert [(r, n) for r, n, _ in done] == [(0, "a"), (1, "a"), (1, "b")]  # round by round
    assert runs == {"a": [{"name": "a", "repeat": 0}, {"name": "a", "repeat": 1}],
                    "b": [{"name": "b", "repeat": 1}]}
    assert failures == {"b": ["x" * 10 + "the end"]}
    assert capsys.readouterr().out == "main job b run 1: FAILED: the end\n"


def test_linearity_verdicts() -> None:
    linear = linearity({100: 10.0, 1000: 19.0, 10000: 109.0})  # 0.01 µs per sample
    assert linear["increment_ratio"] == pytest.approx(10.0)
    assert linear["no_faster_than_linear"]
    quadratic = linearity({100: 10.0, 1000: 11.0, 10000: 110.0})  # increments 1 and 99
    assert not quadratic["no_faster_than_linear"]
    flat = linearity({100: 10.0, 1000: 10.1, 10000: 12.0})  # overhead-dominated: by cost
    assert flat["no_faster_than_linear"]
    with pytest.raises(BenchError):
        linearity({100: 1.0, 1000: 2.0})


def test_realtime_figures_from_source_and_reception_stamps() -> None:
    period = 1_000_000
    base = 1_700_000_000_000_000_000
    # States published every 1 ms except one 300 µs late; the command of stamp k arrives
    # 400 µs after the state's publish, except stamp 5 (1.2 ms) and stamp 7 (never).
    states = [(k * period, base + k * period + (300_000 if k == 3 else 0), 0)
              for k in range(10)]
    states = [(s, src, src + 50_000) for s, src, _ in states]
    commands = [(s, src + 300_000, src + (1_200_000 if s == 5 * period else 400_000))
                for s, src, _ in states if s != 7 * period]
    fig = realtime_figures(states, commands, period)
    assert fig["states"] == 10 and fig["commands"] == 9
    assert fig["states_without_command"] == 1
    assert fig["jitter_us"]["max"] == pytest.approx(300.0)
    assert fig["jitter_us"]["p50"] == pytest.approx(0.0)
    assert fig["latency_us"]["p50"] == pytest.approx(400.0)
    assert fig["latency_us"]["max"] == pytest.approx(1200.0)
    assert fig["latency_over_period"] == 1
    assert fig["state_transit_to_listener_us"]["max"] == pytest.approx(50.0)


def test_cpu_between_marks_a_vanished_process_as_nan() -> None:
    a = Mark(1000, 1.0, {"sim": 1.0, "ctl": 2.0})
    b = Mark(2000, 2.0, {"sim": 1.5, "ctl": None})
    got = cpu_between(a, b)
    assert got["sim"] == pytest.approx(0.5) and math.isnan(got["ctl"])


def test_other_cores_counts_the_cpu_of_every_other_process() -> None:
    # pids 1, 2 benchmarked; 3 another process (+2 s), 4 started in between (1 s so far).
    a = Mark(0, 10.0, {"sim": 1.0, "ctl": 1.0}, {1: 1.0, 2: 1.0, 3: 5.0}, (1, 2))
    b = Mark(0, 12.0, {"sim": 2.0, "ctl": 1.5}, {1: 2.0, 2: 1.5, 3: 7.0, 4: 1.0}, (1, 2))
    assert other_cores(a, b) == pytest.approx(1.5)


def test_recorder_counts_from_the_closing_log_line() -> None:
    log = ("[INFO] [1.0] [delta_recorder]: recording into /tmp/b (mcap)\n"
           "delta_recorder: closed /tmp/b on signal 2: 7 messages (/clock=3, "
           "/joint_states=4); largest burst taken at once: 2\n")
    assert recorder_counts(log) == {"/clock": 3, "/joint_states": 4}
    assert recorder_counts("no closing line") == {}


@pytest.mark.nodes
def test_platform_floor_probe_measures_every_tick_of_a_bare_1khz_loop() -> None:
    fig = platform_floor(0.3, 0)  # normal scheduling: runs anywhere
    assert fig["cycles"] == 300 and fig["fifo"] is False
    late = fig["late_us"]
    assert 0 <= late["p50"] <= late["p99"] <= late["p99.9"] <= late["max"]
    assert 0 <= fig["late_over_700us_per_10000"] <= fig["late_over_300us_per_10000"] <= 1e4
    assert math.isnan(fig["steal_ms"]) or fig["steal_ms"] >= 0


def test_compose_argvs_gives_each_parameter_to_its_node_in_one_process() -> None:
    from delta_bench.suite import COMPOSED_PROCESS, compose_argvs
    from delta_experiment.graph import START_ORDER, node_argv

    argvs = {"simulator": node_argv("delta_sim.node", "steps:=5", "realtime_priority:=50"),
             "controller": node_argv("delta_control.node", "law:=tdcfos"),
             "recorder": node_argv("delta_bag.recorder_node", "bag_path:=/tmp/b")}
    merged, order = compose_argvs(argvs, ("simulator", "controller", "trajectory"),
                                  START_ORDER)
    assert set(merged) == {COMPOSED_PROCESS, "recorder"}
    assert merged["recorder"] == argvs["recorder"]
    graph = merged[COMPOSED_PROCESS]
    assert graph[1:5] == ["-m", "delta_common.compose", "simulator", "controller"]
    assert graph[5:] == ["--ros-args", "-p", "delta_simulator:steps:=5",
                         "-p", "delta_simulator:realtime_priority:=50",
                         "-p", "delta_controller:law:=tdcfos"]
    assert order[0] == COMPOSED_PROCESS and "recorder" in order
    assert "simulator" not in order and "controller" not in order
    assert compose_argvs(argvs, (), START_ORDER) == (argvs, START_ORDER)
