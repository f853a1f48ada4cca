"""Offline analysis: CDR column decoding, MCAP index reading, stamp pairing, tables,
figures, and one-line errors on broken bags (issue 8, item 7)."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import numpy as np
import pytest
from support.synthetic import make_run, run_messages, write_run_bag

from delta_bag import topics as graph
from delta_bag.analysis import analyse, load_run, markdown_report, split_label
from delta_bag.analyze import main as analyze_main
from delta_bag.bagio import open_bag
from delta_common.cdr import MessageBlock, check_messages, decode_columns, jazzy_typestore
from delta_control.metrics import reduction_percent, tracking_metrics

TS = jazzy_typestore()
T = TS.types


def _stamp(sec: int, ns: int):
    return T["builtin_interfaces/msg/Time"](sec=sec, nanosec=ns)


def _header(frame: str, k: int):
    return T["std_msgs/msg/Header"](stamp=_stamp(k, 7 * k), frame_id=frame)


# -- column decoder --------------------------------------------------------------------------
def test_column_decoder_matches_rosbags_on_mixed_layouts():
    rng = np.random.default_rng(1)
    msgs = []
    for k in range(300):
        nj = [3, 3, 3, 6, 0][k % 5]
        names = [("j" * (1 + (k % 3))) + str(i) for i in range(nj)]
        msgs.append(T[graph.JOINT_STATE_TYPE](
            header=_header("base" * (k % 2), k), name=names,
            position=rng.standard_normal(nj), velocity=rng.standard_normal(nj if k % 4 else 0),
            effort=rng.standard_normal(nj)))
    raws = [bytes(TS.serialize_cdr(m, graph.JOINT_STATE_TYPE)) for m in msgs]
    three = [i for i, m in enumerate(msgs) if len(m.name) == 3 and len(m.velocity) == 3]
    cols = decode_columns([raws[i] for i in three], graph.JOINT_STATE_TYPE, TS,
                          ["header.stamp.sec", "header.stamp.nanosec", "position", "velocity"],
                          ["name[1]", "header.frame_id"])
    assert cols.layouts > 1  # several byte layouts were in play
    for row, i in enumerate(three):
        m = msgs[i]
        assert cols.numeric["header.stamp.sec"][row] == m.header.stamp.sec
        assert cols.numeric["header.stamp.nanosec"][row] == m.header.stamp.nanosec
        assert np.array_equal(cols.numeric["position"][row], m.position)
        assert np.array_equal(cols.numeric["velocity"][row], m.velocity)
        assert cols.strings["name[1]"][row] == m.name[1]
        assert cols.strings["header.frame_id"][row] == m.header.frame_id
    with pytest.raises(ValueError, match="changes length"):
        decode_columns(raws, graph.JOINT_STATE_TYPE, TS, ["position"])
    assert check_messages(raws, graph.JOINT_STATE_TYPE, TS) >= 5


@pytest.mark.parametrize("topic", [graph.REFERENCE, graph.CONTROLLER_STATE, graph.PLATFORM_POSE,
                                   graph.CLOCK, graph.DIAGNOSTICS, graph.EFFORT_COMMAND])
def test_column_decoder_matches_rosbags_on_every_graph_type(topic):
    msgtype, _, raws = run_messages(make_run(0.05, seed=2))[topic]
    paths = {
        graph.REFERENCE: ["points[0].positions", "points[0].velocities", "header.stamp.sec"],
        graph.CONTROLLER_STATE: ["data", "layout.data_offset"],
        graph.PLATFORM_POSE: ["point.x", "point.z", "header.stamp.nanosec"],
        graph.CLOCK: ["clock.sec", "clock.nanosec"],
        graph.DIAGNOSTICS: ["header.stamp.sec", "status[0].level"],
        graph.EFFORT_COMMAND: ["effort", "position"],
    }[topic]
    cols = decode_columns(MessageBlock.from_list(raws), msgtype, TS, paths)
    for row, raw in enumerate(raws):
        msg = TS.deserialize_cdr(raw, msgtype)
        for path in paths:
            obj = msg
            for part in path.split("."):
                name, _, idx = part.partition("[")
                obj = getattr(obj, name)
                if idx:
                    obj = obj[int(idx[:-1])]
            assert np.array_equal(np.asarray(cols.numeric[path][row]), np.asarray(obj)), path


def test_indexed_mcap_reading_equals_rosbags_reading(tmp_path):
    for storage in ("mcap", "sqlite3"):
        bag = write_run_bag(tmp_path / storage, make_run(0.5, seed=3), storage=storage,
                            reference_lead=5)
        with open_bag(bag) as b:
            fast = b.read_raw([graph.JOINT_STATES, graph.REFERENCE, graph.DIAGNOSTICS])
            slow: dict[str, list] = {}
            for topic, t, data in b.iter_raw([graph.JOINT_STATES, graph.REFERENCE,
                                              graph.DIAGNOSTICS]):
                slow.setdefault(topic, []).append((t, data))
        for topic, raw in fast.items():
            assert [t for t, _ in slow[topic]] == raw.timestamps.tolist()
            assert [d for _, d in slow[topic]] == raw.data


# -- pairing and metrics -----------------------------------------------------------------------
def test_pairs_by_stamp_not_arrival_order(tmp_path):
    run = make_run(3.0, seed=4)
    bag = write_run_bag(tmp_path / "scenario1_tdcfos", run, reference_lead=3,
                        drop_states_every=97)
    series = load_run(bag)
    keep = np.ones(run.n, dtype=bool)
    keep[97 // 2::97] = False
    truth = tracking_metrics(run.q_d[keep], run.q[keep])
    got = tracking_metrics(series.q_d, series.q)
    assert series.stamps_ns.size == keep.sum()
    assert series.unpaired_references == run.n - keep.sum()
    np.testing.assert_allclose(got.rmse, truth.rmse, rtol=0, atol=0)
    np.testing.assert_allclose(got.mae, truth.mae, rtol=0, atol=0)
    # Pairing by arrival order would be wrong after the first dropped state.
    wrong = tracking_metrics(run.q_d[: keep.sum()], run.q[keep])
    assert not np.allclose(wrong.rmse, truth.rmse, rtol=1e-3)


def test_tables_reductions_and_chattering(tmp_path):
    base = write_run_bag(tmp_path / "b1", make_run(2.0, error_scale=2.0, chatter=0.01, seed=5),
                         scenario="scenario2", law="tdcios")
    cand = write_run_bag(tmp_path / "b2", make_run(2.0, error_scale=1.0, chatter=0.05, seed=6),
                         scenario="scenario2", law="tdcfos")
    (table,) = analyse([base, cand])
    assert table.scenario == "scenario2" and table.baseline.label == "tdcios"
    b, c = table.baseline.metrics, table.runs[1].metrics
    red = table.reductions["tdcfos"]
    np.testing.assert_allclose(red["rmse"], reduction_percent(b.rmse, c.rmse))
    assert red["rmse_norm"] == pytest.approx(reduction_percent(b.rmse_norm, c.rmse_norm))
    assert red["mae_max"] == pytest.approx(reduction_percent(b.mae_max, c.mae_max))
    assert 40 < red["rmse_norm"] < 60  # error halved
    assert c.rmse_norm == pytest.approx(np.linalg.norm(c.rmse))
    # 250 Hz square wave of 0.05 N*m: 500 steps of 0.1 per s, plus the smooth part ~0.4
    np.testing.assert_allclose(table.runs[1].chattering, 50.4, rtol=0.02)
    (flipped,) = analyse([base, cand], baseline_law="tdcfos")
    assert flipped.baseline.label == "tdcfos" and flipped.reductions["tdcios"]["rmse_norm"] < 0
    text = markdown_report([table])
    assert "| 1 |" in text and "RMSE reduction tdcfos (%)" in text and "‖RMSE‖₂" in text


def test_labels_from_name_metadata_and_overrides(tmp_path):
    assert split_label("scenario1_tdcfos") == ("scenario1", "tdcfos")
    assert split_label("scenario_1/tdc_ios") == ("scenario_1", "tdc_ios")
    assert split_label("tdcfos") == ("", "tdcfos")
    named = write_run_bag(tmp_path / "scenario2_tdcios", make_run(0.3), scenario=None, law=None)
    assert (load_run(named).scenario, load_run(named).law) == ("scenario2", "tdcios")
    meta = write_run_bag(tmp_path / "anything", make_run(0.3), scenario="s9", law="tdc")
    assert (load_run(meta).scenario, load_run(meta).law) == ("s9", "tdc")
    over = load_run(meta, label="scenario1_mine")
    assert (over.scenario, over.law) == ("scenario1", "mine")


def test_cli_prints_markdown_writes_csv_json_and_figures(tmp_path, capsys):
    a = write_run_bag(tmp_path / "scenario1_tdcios", make_run(1.0, error_scale=2, seed=7),
                      scenario=None, law=None)
    b = write_run_bag(tmp_path / "scenario1_tdcfos", make_run(1.0, seed=8), scenario=None,
                      law=None)
    out = tmp_path / "out"
    assert analyze_main([str(a), str(b), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "## scenario1 (baseline: tdcios)" in printed
    assert "| RMSE tdcios (rad) | RMSE tdcfos (rad) |" in printed.replace("joint ", "")
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    assert [r["joint"] for r in rows] == ["1", "2", "3", "all"] * 2
    assert rows[4]["rmse_reduction_pct"] != "" and rows[0]["rmse_reduction_pct"] == ""
    report = json.loads((out / "metrics.json").read_text())
    run = report["scenarios"][0]["runs"][1]
    assert run["law"] == "tdcfos" and len(run["rmse"]) == 3 and run["reduction"]["rmse_norm"] > 0
    for name in ("tracking_error", "control_torque", "plate_path", "chattering"):
        png = out / f"{name}_scenario1.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


# -- broken inputs ------------------------------------------------------------------------------
def test_at_least_50_broken_inputs_each_one_line_and_status_2(broken, capsys):
    cases = [c for c in broken if c.analyze_rejects]
    assert len(cases) >= 50
    for case in cases:
        code = analyze_main([str(case.path), "--no-figures"])
        captured = capsys.readouterr()
        lines = captured.err.strip().splitlines()
        assert code == 2, (case.name, captured.out[:200])
        assert len(lines) == 1 and lines[0].startswith("delta_analyze: error: "), case.name
        assert "Traceback" not in captured.err and captured.out == "", case.name


#: The cases run through the console script, each by its exact name (all must exist), with
#: what its one line must say.
CONSOLE_CASES = {
    "random .mcap file of 5000 bytes": "",
    "MCAP truncated to 30 of": "",
    "six joint robot": "a bag of another robot?",
}
#: Bags of another robot (joint names, count, or the recorder's robot id) and the reason.
FOREIGN_ROBOT_CASES = {
    "six joint robot": "names joints (joint_1, joint_2, joint_3, joint_4, joint_5, joint_6)",
    "other joint names": "names joints (shoulder, elbow, wrist)",
    "two joint robot": "names joints (joint_1, joint_2), this robot has",
    "bag recorded on robot ur5e": "was recorded on robot 'ur5e', not delta_tdcfos",
}


def _case(broken, prefix: str):
    found = [c for c in broken if c.name == prefix or c.name.startswith(prefix + " ")]
    assert len(found) == 1, (prefix, [c.name for c in broken])
    return found[0]


@pytest.mark.nodes
def test_console_script_never_prints_a_traceback(broken):
    for prefix, reason in CONSOLE_CASES.items():
        case = _case(broken, prefix)
        result = subprocess.run([sys.executable, "-m", "delta_bag.analyze", str(case.path)],
                                capture_output=True, text=True, timeout=60, check=False)
        lines = result.stderr.strip().splitlines()
        assert result.returncode == 2, (case.name, result.stderr)
        assert len(lines) == 1 and "Traceback" not in result.stderr, (case.name, lines)
        assert reason in lines[0], (case.name, lines[0])


def test_bags_of_another_robot_are_refused_as_such(broken, capsys):
    for prefix, reason in FOREIGN_ROBOT_CASES.items():
        case = _case(broken, prefix)
        assert analyze_main([str(case.path), "--no-figures"]) == 2, case.name
        err = capsys.readouterr().err.strip()
        assert reason in err, (case.name, err)


def test_compare_prints_paper_readings_reductions_and_the_split(tmp_path, capsys):
    bags = [write_run_bag(tmp_path / f"scenario1_{law}", make_run(1.0, error_scale=scale,
                                                                  seed=seed),
                          scenario="scenario1", law=law)
            for law, scale, seed in (("tdcfos", 1.0, 1), ("tdcios", 1.3, 2),
                                     ("tdcios_rv", 3.0, 3))]
    assert analyze_main([*map(str, bags), "--compare"]) == 0
    printed = capsys.readouterr().out
    assert "TDCIOS (q̇_d−q̇) (bags)" in printed
    assert "TDCFOS (paper, as rad)" in printed and "TDCIOS (paper, as deg → rad)" in printed
    assert "| RMSE (rad) | 1 |" in printed and "0.0143" in printed  # the paper's joint 1
    assert "0.0002496" in printed  # 0.0143 degrees in rad
    runs = {t.scenario: {r.label: r.metrics for r in t.runs} for t in analyse(bags)}["scenario1"]
    for baseline in ("tdcios", "tdcios_rv"):
        expected = reduction_percent(runs[baseline].rmse_norm, runs["tdcfos"].rmse_norm)
        title = "TDCIOS" if baseline == "tdcios" else "TDCIOS (q̇_d−q̇)"
        assert f"Reduction TDCFOS vs {title} (bags): RMSE norm {expected:.1f}%" in printed
    split = next(line for line in printed.splitlines() if line.startswith("Split of"))
    b, i, c = (runs[law].rmse_norm for law in ("tdcios_rv", "tdcios", "tdcfos"))
    assert f"RMSE norm {(1 - c / b) * 100:.1f} % = {(b - i) / b * 100:.1f} points ė estimator"\
        f" + {(i - c) / b * 100:.1f} points fractional order" in split
