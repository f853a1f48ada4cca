"""Synthetic bags of the full graph with known ground truth, for tests and benchmarks.

:func:`make_run` builds the signals of one run (reference, joint positions with a chosen
tracking error, torques with a chosen chattering, plate paths); :func:`write_run_bag`
writes them as a rosbag2 bag exactly as the recorder would (every topic of
ARCHITECTURE.md at 1 kHz, ``/diagnostics`` at 10 Hz, bag time = stamp). Messages are
encoded by :func:`delta_common.cdr.encode_columns`: one message serialized by ``rosbags``,
its byte layout found by :func:`delta_common.cdr.layout_of`, then the numeric fields of all
messages written as columns, so a 60 s bag (420 000 messages) takes seconds, not minutes.

Knobs for tests: ``reference_lead`` (the reference arrives that many steps before the
state it belongs to), ``drop_states_every`` (missing joint-state samples, so pairing by
arrival index would be wrong), ``joint_names`` (another robot). No rclpy import here.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer

from delta_bag import topics as graph
from delta_bag.recorder import BAG_VERSION
from delta_common.cdr import encode_columns, jazzy_typestore
from delta_common.timebase import DEFAULT_PERIOD_NS, NS_PER_S


@dataclass
class SyntheticRun:
    """Ground truth of one synthetic run (step k at ``stamps_ns[k]``)."""

    stamps_ns: np.ndarray
    q_d: np.ndarray
    q: np.ndarray
    tau: np.ndarray
    plate_d: np.ndarray
    plate: np.ndarray

    @property
    def n(self) -> int:
        """Number of steps."""
        return int(self.stamps_ns.size)


def make_run(
    duration_s: float = 2.0,
    *,
    error_scale: float = 1.0,
    chatter: float = 0.0,
    seed: int = 0,
    period_ns: int = DEFAULT_PERIOD_NS,
    start_step: int = 0,
) -> SyntheticRun:
    """Signals of a run: a smooth reference, an error of RMS ~ 0.007*error_scale rad,
    a torque with a ``chatter`` N·m square wave at 250 Hz on top of a smooth part."""
    rng = np.random.default_rng(seed)
    n = round(duration_s * NS_PER_S / period_ns)
    k = np.arange(start_step, start_step + n, dtype=np.int64)
    stamps = k * period_ns
    t = stamps / NS_PER_S
    phase = np.array([0.0, 2.1, 4.2])
    q_d = 1.1 + 0.3 * np.sin(2 * np.pi * 0.5 * t[:, None] + phase)
    error = error_scale * (
        0.01 * np.sin(2 * np.pi * 2.0 * t[:, None] + phase)
        + 0.001 * rng.standard_normal((n, 3))
    )
    q = q_d - error
    square = np.where(np.sin(2 * np.pi * 250.0 * t) >= 0.0, 1.0, -1.0)
    tau = 0.2 * np.cos(2 * np.pi * 0.5 * t[:, None] + phase) + chatter * square[:, None]
    plate_d = np.stack(
        [0.03 + 0.05 * np.sin(2 * np.pi * 0.25 * t), 0.05 * np.cos(2 * np.pi * 0.25 * t),
         -0.44 + 0.02 * np.sin(2 * np.pi * 0.5 * t)], axis=1)
    plate = plate_d + 0.05 * error
    return SyntheticRun(stamps, q_d, q, tau, plate_d, plate)


def _stamp_columns(prefix: str, stamps_ns: np.ndarray) -> dict[str, np.ndarray]:
    sec, nanosec = np.divmod(stamps_ns, NS_PER_S)
    return {f"{prefix}sec": sec.astype(np.int32), f"{prefix}nanosec": nanosec.astype(np.uint32)}


def run_messages(
    run: SyntheticRun,
    *,
    joint_names: Sequence[str] = graph.JOINT_NAMES,
    reference_lead: int = 2,
    drop_states_every: int = 0,
    diagnostics_every: int = 100,
    typestore: Any | None = None,
) -> dict[str, tuple[str, np.ndarray, list[bytes]]]:
    """topic -> (msgtype, bag timestamps, CDR messages) of the whole graph for ``run``."""
    ts = typestore if typestore is not None else jazzy_typestore()
    T = ts.types
    n, j = run.n, len(joint_names)
    names = list(joint_names)
    stamps = run.stamps_ns

    def header() -> Any:
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=0, nanosec=0),
                                        frame_id="")

    def encode(msgtype: str, template: Any, columns: dict[str, np.ndarray]) -> list[bytes]:
        count = len(next(iter(columns.values())))
        return encode_columns(msgtype, template, columns, count, ts)

    def vec(values: np.ndarray) -> np.ndarray:
        return np.resize(values, (values.shape[0], j)) if j != 3 else values

    out: dict[str, tuple[str, np.ndarray, list[bytes]]] = {}
    keep = np.ones(n, dtype=bool)
    if drop_states_every > 0:
        keep[drop_states_every // 2::drop_states_every] = False
    js_template = T[graph.JOINT_STATE_TYPE](header=header(), name=names, position=np.zeros(j),
                                            velocity=np.zeros(j), effort=np.zeros(j))
    period = int(stamps[1] - stamps[0]) if n > 1 else DEFAULT_PERIOD_NS
    velocity = np.gradient(run.q, axis=0) * (NS_PER_S / period) if n > 1 else 0 * run.q
    cols = {**_stamp_columns("header.stamp.", stamps), "position": vec(run.q),
            "velocity": vec(velocity), "effort": vec(run.tau)}
    msgs = encode(graph.JOINT_STATE_TYPE, js_template, cols)
    out[graph.JOINT_STATES] = (graph.JOINT_STATE_TYPE, stamps[keep],
                               [m for m, k in zip(msgs, keep, strict=True) if k])
    cmd_template = T[graph.JOINT_STATE_TYPE](header=header(), name=names, position=np.zeros(0),
                                             velocity=np.zeros(0), effort=np.zeros(j))
    cols = {**_stamp_columns("header.stamp.", stamps), "effort": vec(run.tau)}
    out[graph.EFFORT_COMMAND] = (graph.JOINT_STATE_TYPE, stamps + 200_000,
                                 encode(graph.JOINT_STATE_TYPE, cmd_template, cols))
    point = T["trajectory_msgs/msg/JointTrajectoryPoint"](
        positions=np.zeros(j), velocities=np.zeros(j), accelerations=np.zeros(j),
        effort=np.zeros(0), time_from_start=T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0))
    ref_template = T[graph.TRAJECTORY_TYPE](header=header(), joint_names=names, points=[point])
    qd_dot = np.gradient(run.q_d, axis=0) * (NS_PER_S / period) if n > 1 else 0 * run.q_d
    cols = {**_stamp_columns("header.stamp.", stamps), "points[0].positions": vec(run.q_d),
            "points[0].velocities": vec(qd_dot),
            "points[0].accelerations": vec(np.zeros_like(qd_dot))}
    out[graph.REFERENCE] = (graph.TRAJECTORY_TYPE,
                            np.maximum(stamps - reference_lead * period, 0),
                            encode(graph.TRAJECTORY_TYPE, ref_template, cols))
    state_template = T[graph.FLOAT64_ARRAY_TYPE](
        layout=T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0), data=np.zeros(9))
    s = run.q_d - run.q
    state = np.concatenate([s, 0.1 * s, run.tau], axis=1)
    out[graph.CONTROLLER_STATE] = (graph.FLOAT64_ARRAY_TYPE, stamps + 200_000,
                                   encode(graph.FLOAT64_ARRAY_TYPE, state_template,
                                          {"data": state}))
    pose_template = T[graph.POINT_STAMPED_TYPE](
        header=header(), point=T["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0))
    for topic, path in ((graph.PLATFORM_POSE, run.plate), (graph.REFERENCE_POSE, run.plate_d)):
        cols = {**_stamp_columns("header.stamp.", stamps), "point.x": path[:, 0],
                "point.y": path[:, 1], "point.z": path[:, 2]}
        out[topic] = (graph.POINT_STAMPED_TYPE, stamps.copy(),
                      encode(graph.POINT_STAMPED_TYPE, pose_template, cols))
    clock_template = T[graph.CLOCK_TYPE](clock=T["builtin_interfaces/msg/Time"](sec=0, nanosec=0))
    out[graph.CLOCK] = (graph.CLOCK_TYPE, stamps.copy(),
                        encode(graph.CLOCK_TYPE, clock_template, _stamp_columns("clock.", stamps)))
    if diagnostics_every > 0:
        status = T["diagnostic_msgs/msg/DiagnosticStatus"](
            level=0, name="delta_controller", message="ok", hardware_id="",
            values=[T["diagnostic_msgs/msg/KeyValue"](key="loop_rate_hz", value="1000.0")])
        diag_template = T[graph.DIAGNOSTIC_ARRAY_TYPE](header=header(), status=[status])
        picked = stamps[::diagnostics_every]
        out[graph.DIAGNOSTICS] = (graph.DIAGNOSTIC_ARRAY_TYPE, picked,
                                  encode(graph.DIAGNOSTIC_ARRAY_TYPE, diag_template,
                                         _stamp_columns("header.stamp.", picked)))
    return out


def write_bag(
    path: str | os.PathLike[str],
    messages: Mapping[str, tuple[str, np.ndarray, Sequence[bytes]]],
    *,
    storage: str = "mcap",
    custom_data: Mapping[str, str] | None = None,
    typestore: Any | None = None,
    msgdefs: Mapping[str, tuple[str, str]] | None = None,
) -> Path:
    """Write ``topic -> (msgtype, timestamps, data)`` as a bag, messages in time order.

    ``msgdefs`` (topic -> (definition, RIHS01 hash)) overrides the typestore's definition
    of a topic's type (to build bags whose types are not Jazzy's).
    """
    path = Path(path)
    ts = typestore if typestore is not None else jazzy_typestore()
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    writer = Writer(path, version=BAG_VERSION, storage_plugin=plugin)
    for key, value in (custom_data or {}).items():
        writer.set_custom_data(key, value)
    topics = list(messages)
    times = np.concatenate([np.zeros(0, np.int64)]
                           + [np.asarray(messages[t][1], dtype=np.int64) for t in topics])
    which = np.concatenate([np.zeros(0, np.int64)]
                           + [np.full(len(messages[t][2]), i) for i, t in enumerate(topics)])
    index = np.concatenate([np.zeros(0, np.int64)]
                           + [np.arange(len(messages[t][2])) for t in topics])
    order = np.lexsort((which, times))
    with writer:
        conns = []
        for topic in topics:
            msgtype = messages[topic][0]
            if msgdefs and topic in msgdefs:
                msgdef, digest = msgdefs[topic]
                conns.append(writer.add_connection(topic, msgtype, msgdef=msgdef, rihs01=digest))
            else:
                conns.append(writer.add_connection(topic, msgtype, typestore=ts))
        datas = [messages[t][2] for t in topics]
        for i in order:
            w = which[i]
            writer.write(conns[w], int(times[i]), datas[w][index[i]])
    return path


def write_run_bag(
    path: str | os.PathLike[str],
    run: SyntheticRun,
    *,
    scenario: str | None = "scenario1",
    law: str | None = "tdcfos",
    storage: str = "mcap",
    topics: Iterable[str] | None = None,
    **kwargs: Any,
) -> Path:
    """Write ``run`` as a bag of the graph (all topics unless ``topics``), with the
    recorder's ``custom_data`` (robot, scenario, law)."""
    messages = run_messages(run, **kwargs)
    if topics is not None:
        wanted = set(topics)
        messages = {t: v for t, v in messages.items() if t in wanted}
    custom = {graph.META_ROBOT: graph.ROBOT_ID}
    if scenario:
        custom[graph.META_SCENARIO] = scenario
    if law:
        custom[graph.META_LAW] = law
    return write_bag(path, messages, storage=storage, custom_data=custom)
