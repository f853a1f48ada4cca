"""A catalogue of broken bags, generated on the fly, for the fault tests (issue 8, item 7).

:func:`make_broken_inputs` writes, under a folder, one input per way a bag can be broken:
missing or empty paths, random bytes, truncated and damaged MCAP files, broken
``metadata.yaml`` files, sqlite3 files that are not bags, wrong message types and
definitions, missing topics, bags of another robot, non-finite values. Each case says
whether ``delta_replay`` must reject it too (replay does not care about a foreign robot
or a missing ``/reference``, only about bags it cannot read or republish faithfully).
No rclpy import here.
"""

from __future__ import annotations

import shutil
import sqlite3
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from delta_bag import topics as graph
from delta_common.cdr import encode_columns
from support.synthetic import make_run, run_messages, write_bag, write_run_bag


@dataclass(frozen=True)
class BrokenInput:
    """One broken input: its path and whether replay must reject it as well."""

    name: str
    path: Path
    replay_rejects: bool = True
    replay_topics: tuple[str, ...] = ()
    analyze_rejects: bool = True


def _good(path: Path, **kwargs: object) -> Path:
    return write_run_bag(path, make_run(0.2, seed=3), **kwargs)  # type: ignore[arg-type]


def _yaml_edit(bag: Path, edit: Callable[[dict], object]) -> None:
    meta_path = bag / "metadata.yaml"
    data = yaml.safe_load(meta_path.read_text())
    result = edit(data)
    with meta_path.open("w") as stream:
        if result is None:
            yaml.safe_dump(data, stream, sort_keys=False)
        else:
            stream.write(str(result))


def _mcap(bag: Path) -> Path:
    return next(bag.glob("*.mcap"))


def make_broken_inputs(root: str | Path) -> list[BrokenInput]:
    """Write every broken input under ``root`` (created); the list of them."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(2024)
    cases: list[BrokenInput] = []

    def add(name: str, path: Path, replay: bool = True, topics: tuple[str, ...] = (),
            analyze: bool = True) -> None:
        cases.append(BrokenInput(name, path, replay, topics, analyze))

    good = _good(root / "good_template")
    data = _mcap(good).read_bytes()

    # -- paths that are not bags -------------------------------------------------------
    add("missing path", root / "does_not_exist")
    (root / "empty_folder").mkdir()
    add("empty folder", root / "empty_folder")
    (root / "notes.txt").write_text("not a bag\n")
    add("text file", root / "notes.txt")
    (root / "random_noext").write_bytes(rng.bytes(4096))
    add("random bytes, no suffix", root / "random_noext")
    for size in (0, 1, 8, 64, 5000):
        path = root / f"random_{size}.mcap"
        path.write_bytes(rng.bytes(size))
        add(f"random .mcap file of {size} bytes", path)
    for size in (0, 3000):
        path = root / f"random_{size}.db3"
        path.write_bytes(rng.bytes(size))
        add(f"random .db3 file of {size} bytes", path)
    for size in (100, 20000):
        folder = root / f"random_bag_{size}"
        shutil.copytree(good, folder)
        _mcap(folder).rename(folder / f"{folder.name}.mcap")
        (folder / f"{folder.name}.mcap").write_bytes(rng.bytes(size))
        _yaml_edit(folder, lambda d, n=folder.name: d["rosbag2_bagfile_information"].update(
            relative_file_paths=[f"{n}.mcap"]))
        add(f"bag folder whose .mcap is {size} random bytes", folder)

    # -- metadata ---------------------------------------------------------------------
    def variant(name: str) -> Path:
        folder = root / name
        shutil.copytree(good, folder)
        return folder

    folder = variant("metadata_only")
    _mcap(folder).unlink()
    add("metadata.yaml without its storage file", folder)
    folder = variant("no_metadata")
    (folder / "metadata.yaml").unlink()
    add("storage file without metadata.yaml (unclosed)", folder)
    bad_yaml = {
        "metadata empty": lambda d: "",
        "metadata not YAML": lambda d: "{{{: [",
        "metadata a list": lambda d: "- 1\n- 2\n",
        "metadata without bagfile information": lambda d: "other: 1\n",
        "metadata version 99": lambda d: d["rosbag2_bagfile_information"].update(version=99),
        "metadata unknown storage": lambda d: d["rosbag2_bagfile_information"].update(
            storage_identifier="rosbag1"),
        "metadata without topics": lambda d: d["rosbag2_bagfile_information"].pop(
            "topics_with_message_count") and None,
        "metadata wrong file name": lambda d: d["rosbag2_bagfile_information"].update(
            relative_file_paths=["other.mcap"]),
        "metadata ros1 serialization": lambda d: [
            t["topic_metadata"].update(serialization_format="ros1")
            for t in d["rosbag2_bagfile_information"]["topics_with_message_count"]] and None,
        "metadata bad compression": lambda d: d["rosbag2_bagfile_information"].update(
            compression_mode="file", compression_format="lzma"),
        "metadata duration not a number": lambda d: d["rosbag2_bagfile_information"].update(
            duration={"nanoseconds": "long"}),
        "metadata topics not a list": lambda d: d["rosbag2_bagfile_information"].update(
            topics_with_message_count=5),
    }
    for i, (name, edit) in enumerate(bad_yaml.items()):
        folder = variant(f"meta_{i}")
        _yaml_edit(folder, edit)
        add(name, folder)

    # -- truncated and damaged MCAP ----------------------------------------------------
    size = len(data)
    for cut in (0, 8, 9, 30, size // 10, size // 4, size // 2, 3 * size // 4, 9 * size // 10,
                size - 100, size - 37, size - 8, size - 1):
        folder = variant(f"truncated_{cut}")
        _mcap(folder).write_bytes(data[:cut])
        add(f"MCAP truncated to {cut} of {size} bytes", folder)
    footer = size - 37
    damage = {
        "start magic": (0, 8),
        "header record": (8, 30),
        "first chunk header": (40, 60),
        "footer": (footer, footer + 29),
        "end magic": (size - 8, size),
        "summary offset": (footer + 9, footer + 17),
    }
    for name, (lo, hi) in damage.items():
        folder = variant(f"damaged_{name.replace(' ', '_')}")
        changed = bytearray(data)
        changed[lo:hi] = bytes(b ^ 0xFF for b in changed[lo:hi])
        _mcap(folder).write_bytes(bytes(changed))
        add(f"MCAP with damaged {name}", folder)

    # -- sqlite3 files that are not (complete) bags ------------------------------------
    sq = _good(root / "sqlite_template", storage="sqlite3")
    db = next(sq.glob("*.db3"))
    folder = variant_sql = root / "sqlite_truncated"
    shutil.copytree(sq, variant_sql)
    (folder / db.name).write_bytes(db.read_bytes()[:1000])
    add("sqlite3 bag truncated", folder)
    folder = root / "sqlite_no_messages_table"
    shutil.copytree(sq, folder)
    with sqlite3.connect(folder / db.name) as conn:
        conn.execute("DROP TABLE messages")
    add("sqlite3 bag without messages table", folder)
    folder = root / "sqlite_garbage_rows"
    shutil.copytree(sq, folder)
    with sqlite3.connect(folder / db.name) as conn:
        conn.execute("UPDATE messages SET data = randomblob(50)")
    add("sqlite3 bag with garbage message data", folder)
    shutil.rmtree(sq)

    # -- wrong types, definitions and payloads ------------------------------------------
    run = make_run(0.2, seed=4)
    base = run_messages(run)

    def bag_with(name: str, replace: dict, replay: bool = True, analyze: bool = True,
                 **kwargs: object) -> None:
        messages = dict(base)
        for topic, value in replace.items():
            if value is None:
                messages.pop(topic, None)
            else:
                messages[topic] = value
        path = write_bag(root / name, messages, custom_data={graph.META_ROBOT: graph.ROBOT_ID},
                         **kwargs)  # type: ignore[arg-type]
        add(name.replace("_", " "), path, replay, analyze=analyze)

    ts = _typestore()
    js_type, js_t, js_data = base[graph.JOINT_STATES]
    strings = [bytes(ts.serialize_cdr(ts.types["std_msgs/msg/String"](data="x"),
                                      "std_msgs/msg/String"))] * len(js_data)
    bag_with("joint_states_declared_string", {graph.JOINT_STATES: (
        "std_msgs/msg/String", js_t, strings)}, replay=False)
    ref_type, ref_t, ref_data = base[graph.REFERENCE]
    bag_with("reference_declared_joint_state", {graph.REFERENCE: (
        js_type, ref_t, js_data[:len(ref_t)])}, replay=False)
    pose_data = base[graph.PLATFORM_POSE][2]
    bag_with("joint_states_with_pose_payloads", {graph.JOINT_STATES: (
        js_type, js_t, pose_data[:len(js_t)])})
    bag_with("joint_states_random_payloads", {graph.JOINT_STATES: (
        js_type, js_t, [b"\x00\x01\x00\x00" + rng.bytes(len(m) - 4) for m in js_data])})
    bag_with("joint_states_truncated_payloads", {graph.JOINT_STATES: (
        js_type, js_t, [m[:-5] for m in js_data])})
    bag_with("joint_states_empty_payloads", {graph.JOINT_STATES: (
        js_type, js_t, [b""] * len(js_t))})
    bag_with("reference_garbage_big_endian", {graph.REFERENCE: (
        ref_type, ref_t, [b"\x00\x00\x00\x00" + rng.bytes(40) for _ in ref_data])})
    altered = ts.generate_msgdef(js_type, ros_version=2)[0].replace(
        "float64[] effort", "float32[] effort")
    bag_with("joint_states_other_definition", {}, msgdefs={graph.JOINT_STATES: (
        altered, "RIHS01_" + "ab" * 32)})
    bag_with("unknown_type_without_definition", {"/mystery": (
        "mystery_msgs/msg/Thing", js_t[:5], js_data[:5])},
        msgdefs={"/mystery": ("", "RIHS01_" + "cd" * 32)}, analyze=False)

    # -- missing topics and empty bags ----------------------------------------------------
    bag_with("no_joint_states", {graph.JOINT_STATES: None}, replay=False)
    bag_with("no_reference", {graph.REFERENCE: None}, replay=False)
    bag_with("joint_states_without_messages", {graph.JOINT_STATES: (js_type, js_t[:0], [])},
             replay=False)
    path = write_bag(root / "empty_closed_bag", {})
    add("closed bag without any topic", path)
    path = write_bag(root / "topics_but_no_messages", {
        t: (v[0], v[1][:0], []) for t, v in base.items()})
    add("closed bag with topics but no message", path)
    add("replay of a topic the bag lacks", good, replay=True,
        topics=("/not_in_this_bag",), analyze=False)

    # -- another robot, bad values ----------------------------------------------------------
    for name, names in (("six_joint_robot", [f"joint_{i}" for i in range(1, 7)]),
                        ("other_joint_names", ["shoulder", "elbow", "wrist"]),
                        ("two_joint_robot", ["joint_1", "joint_2"])):
        path = write_bag(root / name, run_messages(run, joint_names=names))
        add(name.replace("_", " "), path, replay=False)
    path = write_run_bag(root / "foreign_robot_metadata", run)
    _yaml_edit(path, lambda d: d["rosbag2_bagfile_information"]["custom_data"].update(
        {graph.META_ROBOT: "ur5e"}))
    add("bag recorded on robot ur5e", path, replay=False)
    bad = make_run(0.2, seed=5)
    bad.q[50, 1] = np.nan
    write_run_bag(root / "nan_position", bad)
    add("NaN joint position", root / "nan_position", replay=False)
    bad = make_run(0.2, seed=6)
    bad.q_d[10, 0] = np.inf
    write_run_bag(root / "inf_reference", bad)
    add("infinite reference position", root / "inf_reference", replay=False)
    shifted = run_messages(run)
    moved = make_run(0.2, seed=4)
    moved.stamps_ns = moved.stamps_ns + 500_000
    shifted[graph.REFERENCE] = run_messages(moved)[graph.REFERENCE]
    path = write_bag(root / "no_common_stamps", shifted)
    add("no state has a reference of the same stamp", path, replay=False)
    point_less = dict(base)
    empty_traj = ts.types[graph.TRAJECTORY_TYPE](
        header=ts.types["std_msgs/msg/Header"](
            stamp=ts.types["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id=""),
        joint_names=list(graph.JOINT_NAMES), points=[])
    point_less[graph.REFERENCE] = (graph.TRAJECTORY_TYPE, ref_t, encode_columns(
        graph.TRAJECTORY_TYPE, empty_traj, {}, len(ref_t), ts))
    path = write_bag(root / "reference_without_points", point_less)
    add("reference messages without a point", path, replay=False)
    return cases


def _typestore() -> object:
    from delta_common.cdr import jazzy_typestore

    return jazzy_typestore()
