"""Lockstep ping-pong over DDS between two rclpy processes: which executor / loop to use.

The "simulator" publishes ``sensor_msgs/JointState`` stamped t_k (positions, velocities,
efforts of three joints), the "controller" answers with a ``JointState`` carrying efforts
stamped t_k, the simulator waits for that answer and goes on to step k+1: the lockstep
contract of ARCHITECTURE.md, minus the physics and the control law. QoS: reliable,
keep-last 10. Each process is its own OS process and process group
(:mod:`delta_common.processes`), both in one leased ROS domain (40..49 by default).

Transport variants (both sides use the same one):

* ``spin_once``      SingleThreadedExecutor, subscription callbacks, ``spin_once`` loop
* ``spin``           callbacks only; the simulator's answer callback publishes the next step;
                     ``Executor.spin_until_future_complete`` (what ``rclpy.spin`` does)
* ``events``         the same callbacks on ``rclpy.experimental.EventsExecutor``, always
                     spun with a finite timeout (``spin_once(timeout_sec=0.5)`` loop)
* ``events_spin``    EventsExecutor, controller in ``executor.spin()`` (no timeout): in rclpy
                     7.1.6 it runs no callback at all and ignores SIGINT/SIGTERM
* ``waitset``        no executor: one rclpy wait set (subscription + signal guard condition),
                     ``take_message`` directly, preallocated messages reused every step
                     (:class:`delta_common.fast_loop.FastLoop`)
* ``waitset_new``    as ``waitset`` but a new message object (list fields) every step
* ``raw_serialize``  as ``waitset`` with ``raw=True`` subscriptions: ``deserialize_message``
                     on take, ``serialize_message`` + raw publish on send
* ``raw_cdr``        as ``waitset`` with raw subscriptions, but the CDR bytes read and written
                     in place at fixed offsets (the nodes' codecs,
                     :class:`delta_common.cdr.FixedLayout`)

For each variant it prints steps per second, round-trip p50/p99/max (simulator publish to
matching answer taken), CPU microseconds per step of each process, how the controller
stopped on SIGINT and whether an idle controller stops on SIGTERM. A second table gives
in-process message costs (construction, reuse, array.array vs list, serialization).

    .venv/bin/python -m delta_bench.transport                   # all variants, 5000 steps
    .venv/bin/python -m delta_bench.transport --steps 20000 --variants waitset raw_cdr
    .venv/bin/python -m delta_bench.transport --json out.json
"""

from __future__ import annotations

import argparse
import array
import json
import os
import signal
import sys
import tempfile
import time
import timeit
from pathlib import Path
from typing import Any

import numpy as np

from delta_bench.suite import cpu_model
from delta_common.processes import lease_domain_id, start_process
from delta_common.timebase import join_stamp, split_stamp, step_stamp_ns
from delta_common.topic_names import JOINT_NAMES

VARIANTS = (
    "spin_once",
    "spin",
    "events",
    "events_spin",
    "waitset",
    "waitset_new",
    "raw_serialize",
    "raw_cdr",
)
EXECUTOR_VARIANTS = ("spin_once", "spin", "events", "events_spin")
STATE_TOPIC = "bench/joint_states"
COMMAND_TOPIC = "bench/effort_command"
NAMES = list(JOINT_NAMES)
DISCOVERY_TIMEOUT_S = 20.0
STEP_TIMEOUT_S = 2.0


class BenchError(RuntimeError):
    """A benchmark role failed (no discovery, a stalled step, a wrong stamp)."""


# ======================================================================================
# roles (run in child processes)
# ======================================================================================
def _ros_setup(name: str) -> tuple[Any, Any]:
    import rclpy

    from delta_common.qos import data_qos

    rclpy.init(args=None)
    node = rclpy.create_node(name, start_parameter_services=False)
    return node, data_qos()


def _fill_state(msg: Any, k: int) -> None:
    sec, nanosec = split_stamp(step_stamp_ns(k))
    stamp = msg.header.stamp
    stamp.sec = sec
    stamp.nanosec = nanosec
    x = k * 1e-3
    msg.position[0] = x
    msg.position[1] = -x
    msg.position[2] = 2.0 * x
    msg.velocity[0] = 1.0
    msg.velocity[1] = -1.0
    msg.velocity[2] = 2.0
    msg.effort[0] = 0.1
    msg.effort[1] = 0.2
    msg.effort[2] = 0.3


def _preallocated_state(*, position: bool = True, velocity: bool = True) -> Any:
    """A JointState with ``array.array`` fields at their final length, filled in place."""
    from sensor_msgs.msg import JointState

    msg = JointState()
    msg.name = list(NAMES)
    zeros = array.array("d", bytes(8 * len(NAMES)))
    msg.position = array.array("d", zeros) if position else array.array("d")
    msg.velocity = array.array("d", zeros) if velocity else array.array("d")
    msg.effort = array.array("d", zeros)
    return msg


def _new_state(k: int) -> Any:
    from sensor_msgs.msg import JointState

    msg = JointState()
    sec, nanosec = split_stamp(step_stamp_ns(k))
    msg.header.stamp.sec = sec
    msg.header.stamp.nanosec = nanosec
    msg.name = list(NAMES)
    x = k * 1e-3
    msg.position = [x, -x, 2.0 * x]
    msg.velocity = [1.0, -1.0, 2.0]
    msg.effort = [0.1, 0.2, 0.3]
    return msg


def _stamp_ns(msg: Any) -> int:
    stamp = msg.header.stamp
    return join_stamp(stamp.sec, stamp.nanosec)


class _Stats:
    """Round-trip times of the measured steps (preallocated), CPU and wall time."""

    def __init__(self, steps: int, warmup: int) -> None:
        self.steps = steps
        self.warmup = warmup
        self.rtt_ns = np.zeros(steps, dtype=np.int64)
        self.t_start = 0.0
        self.cpu_start = 0.0
        self.t_end = 0.0
        self.cpu_end = 0.0
        self.sent_ns = 0

    def mark_start(self) -> None:
        self.t_start = time.perf_counter()
        self.cpu_start = time.process_time()

    def mark_end(self) -> None:
        self.t_end = time.perf_counter()
        self.cpu_end = time.process_time()

    def result(self, variant: str) -> dict[str, Any]:
        wall = self.t_end - self.t_start
        rtt_us = self.rtt_ns / 1e3
        return {
            "variant": variant,
            "steps": self.steps,
            "wall_s": wall,
            "steps_per_s": self.steps / wall,
            "rtt_p50_us": float(np.percentile(rtt_us, 50)),
            "rtt_p99_us": float(np.percentile(rtt_us, 99)),
            "rtt_max_us": float(rtt_us.max()),
            "sim_cpu_us_per_step": (self.cpu_end - self.cpu_start) / self.steps * 1e6,
        }


def _wait_discovery(node: Any, pub: Any, sub: Any) -> None:
    deadline = time.monotonic() + DISCOVERY_TIMEOUT_S
    while pub.get_subscription_count() < 1 or sub.get_publisher_count() < 1:
        if time.monotonic() > deadline:
            raise BenchError("no discovery within the timeout")
        time.sleep(0.02)
    time.sleep(0.3)  # let the other side match its own endpoints too


def run_simulator(variant: str, steps: int, warmup: int, result_path: str) -> None:
    """The simulator role: lockstep steps, measure round trips, write JSON."""
    from sensor_msgs.msg import JointState

    node, qos = _ros_setup("bench_simulator")
    stats = _Stats(steps, warmup)
    total = warmup + steps
    pub = node.create_publisher(JointState, STATE_TOPIC, qos)

    if variant in EXECUTOR_VARIANTS:
        result = _simulate_with_executor(variant, node, pub, qos, stats, total)
    else:
        result = _simulate_with_fast_loop(variant, node, pub, qos, stats, total)
    Path(result_path).write_text(json.dumps(result))
    node.destroy_node()
    import rclpy

    rclpy.try_shutdown()


def _simulate_with_executor(
    variant: str, node: Any, pub: Any, qos: Any, stats: _Stats, total: int
) -> dict[str, Any]:
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.task import Future
    from sensor_msgs.msg import JointState

    state = _new_state(0)
    progress = {"k": 0, "error": ""}
    done = Future()

    def send(k: int) -> None:
        _fill_state(state, k)
        stats.sent_ns = time.perf_counter_ns()
        pub.publish(state)

    def on_command(msg: Any) -> None:
        now = time.perf_counter_ns()
        k = progress["k"]
        if _stamp_ns(msg) != step_stamp_ns(k):
            progress["error"] = f"answer stamped {_stamp_ns(msg)} at step {k}"
            done.set_result(False)
            return
        i = k - stats.warmup
        if i >= 0:
            stats.rtt_ns[i] = now - stats.sent_ns
        if k + 1 == stats.warmup:
            stats.mark_start()
        k += 1
        progress["k"] = k
        if k == total:
            stats.mark_end()
            if variant != "spin_once":
                done.set_result(True)
            return
        if variant != "spin_once":
            send(k)

    sub = node.create_subscription(JointState, COMMAND_TOPIC, on_command, qos)
    _wait_discovery(node, pub, sub)
    if variant.startswith("events"):
        from rclpy.experimental import EventsExecutor

        executor = EventsExecutor()
    else:
        executor = SingleThreadedExecutor()
    executor.add_node(node)
    if stats.warmup == 0:
        stats.mark_start()
    if variant == "spin_once":
        last_progress = time.monotonic()
        while progress["k"] < total and not progress["error"]:
            k = progress["k"]
            send(k)
            while progress["k"] == k and not progress["error"]:
                executor.spin_once(timeout_sec=0.5)
                if time.monotonic() - last_progress > STEP_TIMEOUT_S:
                    raise BenchError(f"{variant}: no answer to step {k}")
            last_progress = time.monotonic()
    elif variant == "spin":
        # What rclpy.spin does (no timeout: a timed spin adds a timer per wait); a
        # watchdog thread ends a stalled run.
        _start_stall_watchdog(progress, f"{variant}: stalled")
        send(0)
        executor.spin_until_future_complete(done)
    else:  # EventsExecutor: only finite timeouts work (see events_spin)
        send(0)
        while not done.done():
            before = progress["k"]
            executor.spin_until_future_complete(done, timeout_sec=STEP_TIMEOUT_S)
            if not done.done() and progress["k"] == before:
                raise BenchError(f"{variant}: stalled at step {before} of {total}")
    if progress["error"]:
        raise BenchError(progress["error"])
    executor.shutdown()
    return stats.result(variant)


def _start_stall_watchdog(progress: dict[str, Any], message: str) -> None:
    import threading

    def watch() -> None:
        last = -1
        while True:
            time.sleep(STEP_TIMEOUT_S)
            k = progress["k"]
            if k == last:
                print(f"BenchError: {message} at step {k}", file=sys.stderr, flush=True)
                os._exit(3)
            last = k

    threading.Thread(target=watch, daemon=True).start()


def _simulate_with_fast_loop(
    variant: str, node: Any, pub: Any, qos: Any, stats: _Stats, total: int
) -> dict[str, Any]:
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import JointState

    from delta_common.cdr import stamp_ns
    from delta_common.fast_loop import FastLoop
    from delta_common.messages import joint_states_codec

    raw = variant.startswith("raw")
    sub = node.create_subscription(JointState, COMMAND_TOPIC, _no_callback, qos, raw=raw)
    _wait_discovery(node, pub, sub)
    loop = FastLoop(node, [sub])
    state = _preallocated_state()
    template = joint_states_codec().layout
    if stats.warmup == 0:
        stats.mark_start()
    for k in range(total):
        # -- send step k -------------------------------------------------------------
        if variant == "waitset":
            _fill_state(state, k)
            t0 = time.perf_counter_ns()
            pub.publish(state)
        elif variant == "waitset_new":
            msg = _new_state(k)
            t0 = time.perf_counter_ns()
            pub.publish(msg)
        elif variant == "raw_serialize":
            _fill_state(state, k)
            t0 = time.perf_counter_ns()
            pub.publish(serialize_message(state))
        else:  # raw_cdr
            x = k * 1e-3
            data = template.pack((x, -x, 2.0 * x, 1.0, -1.0, 2.0, 0.1, 0.2, 0.3),
                                 step_stamp_ns(k))
            t0 = time.perf_counter_ns()
            pub.publish(data)
        # -- wait for the answer -----------------------------------------------------
        got = None
        deadline = time.monotonic() + STEP_TIMEOUT_S
        while got is None:
            if not loop.wait(0.5) and time.monotonic() > deadline:
                raise BenchError(f"{variant}: no answer to step {k}")
            got = loop.take(sub)
        now = time.perf_counter_ns()
        if variant == "raw_serialize":
            stamp = _stamp_ns(deserialize_message(got, JointState))
        elif variant == "raw_cdr":
            stamp = stamp_ns(got)
        else:
            stamp = _stamp_ns(got)
        if stamp != step_stamp_ns(k):
            raise BenchError(f"{variant}: answer stamped {stamp} at step {k}")
        i = k - stats.warmup
        if i >= 0:
            stats.rtt_ns[i] = now - t0
        if k + 1 == stats.warmup:
            stats.mark_start()
    stats.mark_end()
    loop.close()
    return stats.result(variant)


def _no_callback(_msg: Any) -> None:
    """Subscriptions taken directly by the fast loop never call back."""


def run_controller(variant: str, total: int, warmup: int, result_path: str) -> None:
    """The controller role: answer every state with an effort of the same stamp."""
    from sensor_msgs.msg import JointState

    from delta_common.stop import STOP, StopRequested

    STOP.install()
    node, qos = _ros_setup("bench_controller")
    pub = node.create_publisher(JointState, COMMAND_TOPIC, qos)
    cpu = {"start": 0.0, "n": 0}

    def account() -> None:
        n = cpu["n"] + 1
        cpu["n"] = n
        if n == warmup:
            cpu["start"] = time.process_time()
        elif n == total:
            used = time.process_time() - cpu["start"]
            per_step = used / max(1, total - warmup) * 1e6
            Path(result_path).write_text(json.dumps({"ctl_cpu_us_per_step": per_step}))

    try:
        if variant in EXECUTOR_VARIANTS:
            _control_with_executor(variant, node, pub, qos, account)
        else:
            _control_with_fast_loop(variant, node, pub, qos, account)
    except (KeyboardInterrupt, StopRequested):
        pass
    finally:
        node.destroy_node()
        import rclpy

        rclpy.try_shutdown()
    print("controller: clean exit", flush=True)


def _control_with_executor(variant: str, node: Any, pub: Any, qos: Any, account: Any) -> None:
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from sensor_msgs.msg import JointState

    command = _preallocated_state(position=False, velocity=False)

    def on_state(msg: Any) -> None:
        command.header.stamp = msg.header.stamp
        p = msg.position
        command.effort[0:3] = array.array("d", (-p[0], -p[1], -p[2]))
        pub.publish(command)
        account()

    node.create_subscription(JointState, STATE_TOPIC, on_state, qos)
    if variant.startswith("events"):
        from rclpy.experimental import EventsExecutor

        executor = EventsExecutor()
    else:
        executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        if variant in ("spin_once", "events"):
            while True:
                executor.spin_once(timeout_sec=0.5)
        else:  # spin, events_spin: rclpy.spin(node, executor)
            executor.spin()
    except ExternalShutdownException:
        pass


def _control_with_fast_loop(variant: str, node: Any, pub: Any, qos: Any, account: Any) -> None:
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import JointState

    from delta_common.cdr import stamp_ns
    from delta_common.fast_loop import FastLoop
    from delta_common.messages import effort_command_codec, joint_states_codec

    raw = variant.startswith("raw")
    sub = node.create_subscription(JointState, STATE_TOPIC, _no_callback, qos, raw=raw)
    loop = FastLoop(node, [sub])
    command = _preallocated_state(position=False, velocity=False)
    state_cdr = joint_states_codec().layout
    answer = effort_command_codec().layout
    while True:
        loop.wait(1.0)  # raises StopRequested on SIGINT/SIGTERM
        msg = loop.take(sub)
        if msg is None:
            continue
        if variant == "waitset":
            command.header.stamp = msg.header.stamp
            p = msg.position
            command.effort[0:3] = array.array("d", (-p[0], -p[1], -p[2]))
            pub.publish(command)
        elif variant == "waitset_new":
            out = JointState()
            out.header.stamp = msg.header.stamp
            out.name = list(NAMES)
            p = msg.position
            out.effort = [-p[0], -p[1], -p[2]]
            pub.publish(out)
        elif variant == "raw_serialize":
            state = deserialize_message(msg, JointState)
            command.header.stamp = state.header.stamp
            p = state.position
            command.effort[0:3] = array.array("d", (-p[0], -p[1], -p[2]))
            pub.publish(serialize_message(command))
        else:  # raw_cdr
            p0, p1, p2 = state_cdr.unpack(msg)[:3]
            pub.publish(answer.pack((-p0, -p1, -p2), stamp_ns(msg)))
        account()


# ======================================================================================
# in-process message costs
# ======================================================================================
def message_costs(number: int = 20000) -> list[tuple[str, float]]:
    """Microseconds per operation of message construction, filling and conversion."""
    import rclpy
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import JointState

    from delta_common.cdr import stamp_ns
    from delta_common.messages import joint_states_codec

    rclpy.init(args=None)
    node = rclpy.create_node("bench_costs", start_parameter_services=False)
    from delta_common.qos import data_qos

    pub = node.create_publisher(JointState, "bench/costs_no_subscriber", data_qos())
    msg = _preallocated_state()
    _fill_state(msg, 7)
    raw = serialize_message(msg)
    cdr = joint_states_codec().layout
    values_list = [0.1, 0.2, 0.3]
    values_array = array.array("d", values_list)
    values_np = np.array(values_list)
    env = {
        "JointState": JointState,
        "_new_state": _new_state,
        "_fill_state": _fill_state,
        "msg": msg,
        "stamp_ns": stamp_ns,
        "pub": pub,
        "raw": raw,
        "cdr": cdr,
        "serialize_message": serialize_message,
        "deserialize_message": deserialize_message,
        "values_list": values_list,
        "values_array": values_array,
        "values_np": values_np,
        "array": array,
        "np": np,
    }
    cases = [
        ("JointState() empty", "JointState()"),
        ("new JointState, list fields, 3 joints", "_new_state(7)"),
        ("reuse: fill stamp + 9 values in place", "_fill_state(msg, 7)"),
        ("field = list of 3", "msg.position = values_list"),
        ("field = array.array('d') of 3", "msg.position = values_array"),
        ("field[0:3] = array.array (in place)", "msg.position[0:3] = values_array"),
        ("array.array('d', numpy 3)", "array.array('d', values_np)"),
        ("field[0:3] = array.array(numpy) (in place)",
         "msg.position[0:3] = array.array('d', values_np)"),
        ("numpy view of a taken field", "np.frombuffer(msg.position, dtype=np.float64)"),
        ("serialize_message", "serialize_message(msg)"),
        ("deserialize_message", "deserialize_message(raw, JointState)"),
        ("FixedLayout.pack: stamp + 9 values -> bytes",
         "cdr.pack((1.0, 2.0, 3.0, 1.0, 2.0, 3.0, 1.0, 2.0, 3.0), 7)"),
        ("FixedLayout: matches + stamp + unpack", "cdr.matches(raw); stamp_ns(raw); "
         "cdr.unpack(raw)"),
        ("publish(msg), no subscriber", "pub.publish(msg)"),
        ("publish(bytes), no subscriber", "pub.publish(raw)"),
    ]
    out = []
    for label, stmt in cases:
        seconds = min(timeit.repeat(stmt, globals=env, number=number, repeat=3))
        out.append((label, seconds / number * 1e6))
    node.destroy_node()
    rclpy.try_shutdown()
    return out


# ======================================================================================
# orchestration (parent process)
# ======================================================================================
def _role_argv(role: str, variant: str, steps: int, warmup: int, result: Path) -> list[str]:
    return [
        sys.executable, "-m", "delta_bench.transport", "--role", role, "--variant", variant,
        "--steps", str(steps), "--warmup", str(warmup), "--result", str(result),
    ]


def _sigterm_check(variant: str, domain_id: int, log_dir: Path) -> str:
    """Does an idle controller of this variant exit on SIGTERM alone (within 3 s)?"""
    result = log_dir / f"{variant}_term.json"
    proc = start_process(
        f"{variant}_sigterm_check", _role_argv("controller", variant, 10, 1, result),
        domain_id=domain_id, log_dir=log_dir,
    )
    try:
        time.sleep(2.0)  # imported, initialised and idle in its loop
        proc.send_signal(signal.SIGTERM)
        t0 = time.monotonic()
        rc = proc.wait(3.0)
        if rc is None:
            return "no (needs SIGKILL)"
        return f"yes rc={rc} {time.monotonic() - t0:.2f}s"
    finally:
        proc.stop(sigint_grace_s=0.5, sigterm_grace_s=0.5)


def run_variant(
    variant: str, steps: int, warmup: int, log_dir: Path, *, check_sigterm: bool
) -> dict[str, Any]:
    """Run one variant in a leased domain; the merged results of both roles."""
    sim_result = log_dir / f"{variant}_sim.json"
    ctl_result = log_dir / f"{variant}_ctl.json"
    row: dict[str, Any] = {"variant": variant}
    with lease_domain_id(range(40, 50)) as domain_id:
        ctl = start_process(
            f"{variant}_controller", _role_argv("controller", variant, steps, warmup, ctl_result),
            domain_id=domain_id, log_dir=log_dir,
        )
        sim = start_process(
            f"{variant}_simulator", _role_argv("simulator", variant, steps, warmup, sim_result),
            domain_id=domain_id, log_dir=log_dir,
        )
        try:
            budget = 60.0 + (steps + warmup) * 0.01
            rc = sim.wait(budget)
            if rc is None:
                row["error"] = f"simulator did not finish within {budget:.0f} s"
            elif rc != 0 or not sim_result.exists():
                tail = sim.read_log().strip().splitlines()[-1:] or ["no output"]
                row["error"] = f"simulator rc={rc}: {tail[0][:100]}"
            else:
                row.update(json.loads(sim_result.read_text()))
        finally:
            sim.stop(sigint_grace_s=2.0, sigterm_grace_s=1.0)
            t0 = time.monotonic()
            stop = ctl.stop(sigint_grace_s=3.0, sigterm_grace_s=2.0)
            row["ctl_stop"] = (
                f"{stop.signal_used} rc={stop.returncode} {time.monotonic() - t0:.2f}s"
            )
        if ctl_result.exists():
            row.update(json.loads(ctl_result.read_text()))
        if check_sigterm:
            row["sigterm_idle"] = _sigterm_check(variant, domain_id, log_dir)
    return row


NUMERIC_KEYS = (
    "steps_per_s", "rtt_p50_us", "rtt_p99_us", "rtt_max_us", "sim_cpu_us_per_step",
    "ctl_cpu_us_per_step", "wall_s",
)


def _median_row(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Median of each figure over the successful runs of one variant."""
    good = [r for r in rows if "error" not in r]
    if not good:
        return rows[0]
    out = dict(rows[0] if "error" not in rows[0] else good[0])
    for key in NUMERIC_KEYS:
        values = [r[key] for r in good if key in r]
        if values:
            out[key] = float(np.median(values))
    out["runs"] = len(good)
    if len(good) > 1:
        out["steps_per_s_range"] = (min(r["steps_per_s"] for r in good),
                                    max(r["steps_per_s"] for r in good))
    return out


def _range(row: dict[str, Any]) -> str:
    lo_hi = row.get("steps_per_s_range")
    return f"{lo_hi[0]:.0f}-{lo_hi[1]:.0f}" if lo_hi else "-"


def _format_rows(rows: list[dict[str, Any]]) -> str:
    head = (
        f"{'variant':14s} {'steps/s':>8s} {'min-max':>11s} {'rtt p50':>8s} {'rtt p99':>8s}"
        f" {'rtt max':>8s} {'sim cpu':>8s} {'ctl cpu':>8s}  {'controller on SIGINT':24s}"
        f" {'idle on SIGTERM':s}"
    )
    lines = [head, f"{'':14s} {'':>8s} {'':>11s} {'µs':>8s} {'µs':>8s} {'µs':>8s} {'µs/step':>8s}"
             f" {'µs/step':>8s}", "-" * len(head)]
    for r in rows:
        if "error" in r:
            lines.append(
                f"{r['variant']:14s} FAILED: {r['error']}  | stop: {r.get('ctl_stop', '?')}"
                f" | SIGTERM: {r.get('sigterm_idle', '-')}"
            )
            continue
        lines.append(
            f"{r['variant']:14s} {r['steps_per_s']:8.0f} {_range(r):>11s} {r['rtt_p50_us']:8.0f}"
            f" {r['rtt_p99_us']:8.0f} {r['rtt_max_us']:8.0f} {r['sim_cpu_us_per_step']:8.0f}"
            f" {r.get('ctl_cpu_us_per_step', float('nan')):8.0f}  {r.get('ctl_stop', '?'):24s}"
            f" {r.get('sigterm_idle', '-')}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Command line: run the roles, or orchestrate all variants and print the tables."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    parser.add_argument("--steps", type=int, default=5000, help="measured steps per variant")
    parser.add_argument("--warmup", type=int, default=500, help="steps before measuring")
    parser.add_argument("--repeat", type=int, default=3,
                        help="runs per variant, interleaved; the table shows medians")
    parser.add_argument("--no-sigterm-check", action="store_true")
    parser.add_argument("--no-costs", action="store_true", help="skip the message-cost table")
    parser.add_argument("--json", type=Path, help="also write all figures to this JSON file")
    parser.add_argument("--role", choices=("simulator", "controller"), help=argparse.SUPPRESS)
    parser.add_argument("--variant", choices=VARIANTS, help=argparse.SUPPRESS)
    parser.add_argument("--result", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.role == "simulator":
        run_simulator(args.variant, args.steps, args.warmup, args.result)
        return 0
    if args.role == "controller":
        run_controller(args.variant, args.steps + args.warmup, args.warmup, args.result)
        return 0

    rmw = os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp (default)")
    print(f"lockstep ping-pong, {args.steps} steps (+{args.warmup} warm-up) x {args.repeat}"
          " runs (median shown), reliable keep-last"
          f" 10, {os.cpu_count()} cores, {cpu_model()}, rclpy {_version('ros-jazzy-rclpy')},"
          f" RMW {rmw}, load avg {os.getloadavg()[0]:.2f}", flush=True)
    runs: dict[str, list[dict[str, Any]]] = {v: [] for v in args.variants}
    with tempfile.TemporaryDirectory(prefix="bench_transport_") as tmp:
        for rep in range(args.repeat):
            for variant in args.variants:
                if rep > 0 and "error" in runs[variant][0]:
                    continue  # a variant that failed once (events_spin) is not retried
                row = run_variant(
                    variant, args.steps, args.warmup, Path(tmp),
                    check_sigterm=rep == 0 and not args.no_sigterm_check,
                )
                runs[variant].append(row)
                print(f"  run {rep + 1}/{args.repeat} {variant}: done", file=sys.stderr,
                      flush=True)
    rows = [_median_row(runs[v]) for v in args.variants]
    print()
    print(_format_rows(rows))
    costs: list[tuple[str, float]] = []
    if not args.no_costs:
        costs = message_costs()
        print()
        print(f"{'in-process message cost':48s} {'µs/op':>8s}")
        print("-" * 57)
        for label, us in costs:
            print(f"{label:48s} {us:8.2f}")
    if args.json:
        args.json.write_text(json.dumps({
            "date": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "cores": os.cpu_count(),
            "load_avg_1min": os.getloadavg()[0],
            "steps": args.steps,
            "repeat": args.repeat,
            "rows": rows,
            "runs": runs,
            "message_costs_us": dict(costs),
        }, indent=2))
    return 0


def _version(dist: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return "?"


if __name__ == "__main__":
    sys.exit(main())
