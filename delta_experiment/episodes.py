"""The runner's own ROS node: it drives a graph that stays up from episode to episode. Uses rclpy.

The experiment (``delta_experiment``, :mod:`delta_experiment.graph`) starts the nodes once
and runs every (scenario, law) through them. Between two episodes this node, as any ROS
tool would (``ros2 param set``, ``ros2 service call``):

1. ends the episode: ``/delta_controller/reset`` (answers the states still waiting with the
   episode's law), ``/delta_trajectory/reset`` and ``/delta_visualizer/reset`` (their last
   outputs), each returning once its outputs are delivered;
2. sets the next episode's parameters: the law and gains on the controller (one
   ``SetParametersAtomically``), the scenario on the trajectory and the visualiser, the bag
   path and its metadata on the recorder, ``steps`` on the simulator;
3. ``/delta_recorder/next_bag`` closes the episode's bag and opens the next;
4. ``/delta_simulator/reset`` starts the next episode (a fresh plant, stamps from 0).

The simulator says on ``/diagnostics`` when an episode is over (``episode``, ``episode
state``), published at once; :meth:`GraphClient.wait_episode` waits for it.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

#: Seconds a service or parameter call may take (each is served within a millisecond by an
#: idle node; a loaded machine may take longer).
CALL_TIMEOUT_S = 30.0
SIMULATOR = "delta_simulator"


class GraphClientError(RuntimeError):
    """A call to a node of the graph failed or timed out; the message names it."""


@contextlib.contextmanager
def _environment(values: Mapping[str, str]) -> Iterator[None]:
    saved = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def _parameter_value(value: Any) -> Any:
    """A ``rcl_interfaces/ParameterValue`` for a Python value."""
    from rclpy.parameter import Parameter

    if isinstance(value, list | tuple):
        value = [float(v) for v in value] if any(isinstance(v, float) for v in value) \
            else list(value)
    return Parameter("x", value=value).get_parameter_value()


def _thread_ids() -> set[int]:
    try:
        return {int(t) for t in os.listdir("/proc/self/task")}
    except OSError:
        return set()


class GraphClient:
    """An rclpy node (``delta_experiment``) in the graph's domain: parameter sets, service
    calls, and the simulator's episode reports. Its executor spins in a thread.

    ``priority`` (> 0): SCHED_FIFO for this node's threads only (the Fast DDS threads and
    its executor thread), not for the runner's own work. On a busy machine a starved
    receive thread is taken for dead by Fast DDS's shared-memory port watchdog (a waiting
    listener must show a sign of life between two checks, ``healthy_check_timeout_ms``
    of config/fastdds_profile.xml apart at the least) and nothing is delivered to it any
    more: a diagnostics report or a service answer lost, and the runner waited in vain
    (seen twice at load 10 before this; with that timeout at 10 ms, also with it).
    """

    def __init__(self, domain_id: int, env: Mapping[str, str] | None = None,
                 priority: int = 0) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        from delta_common.qos import DIAGNOSTICS, data_qos

        self._rclpy = rclpy
        threads_before = _thread_ids()
        self.context = rclpy.Context()
        # The same discovery range and Fast DDS profile as the nodes (read at init).
        with _environment({"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", **(env or {})}):
            rclpy.init(context=self.context, domain_id=domain_id,
                       signal_handler_options=SignalHandlerOptions.NO)
            self.node = rclpy.create_node("delta_experiment", context=self.context)
        self._lock = threading.Lock()
        self._episodes: dict[str, tuple[int, str]] = {}
        self._clients: dict[tuple[str, str], Any] = {}
        self._diagnostics = self.node.create_subscription(
            DiagnosticArray, DIAGNOSTICS, self._on_diagnostics, data_qos(100))
        self._executor = SingleThreadedExecutor(context=self.context)
        self._executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name="graph_client", daemon=True)
        self._thread.start()
        if priority > 0:
            param = os.sched_param(priority)
            for tid in _thread_ids() - threads_before:
                with contextlib.suppress(OSError):  # ended meanwhile, or not permitted
                    os.sched_setscheduler(tid, os.SCHED_FIFO, param)

    def _spin(self) -> None:
        while not self._stop.is_set() and self.context.ok():
            with contextlib.suppress(Exception):
                self._executor.spin_once(timeout_sec=0.05)

    def _on_diagnostics(self, msg: Any) -> None:
        for status in msg.status:
            node, _, what = status.name.partition(": ")
            if what != "loop":
                continue
            values = {kv.key: kv.value for kv in status.values}
            if "episode" in values:
                with self._lock:
                    self._episodes[node] = (int(values["episode"]),
                                            values.get("episode state", ""))

    # -- calls ------------------------------------------------------------------------------
    def _client(self, node: str, service: str, srv_type: Any) -> Any:
        key = (node, service)
        client = self._clients.get(key)
        if client is None:
            client = self.node.create_client(srv_type, f"/{node}/{service}")
            self._clients[key] = client
        return client

    def _call(self, node: str, service: str, srv_type: Any, request: Any,
              timeout_s: float = CALL_TIMEOUT_S) -> Any:
        client = self._client(node, service, srv_type)
        if not client.wait_for_service(timeout_sec=timeout_s):
            raise GraphClientError(f"/{node}/{service}: no such service within {timeout_s} s")
        future = client.call_async(request)
        done = threading.Event()
        future.add_done_callback(lambda _f: done.set())
        if not done.wait(timeout_s):
            client.remove_pending_request(future)
            raise GraphClientError(f"/{node}/{service}: no answer within {timeout_s} s")
        return future.result()

    def trigger(self, node: str, service: str = "reset") -> str:
        """Call ``/<node>/<service>`` (``std_srvs/srv/Trigger``); its message, or
        :class:`GraphClientError` if it says it failed."""
        from std_srvs.srv import Trigger

        response = self._call(node, service, Trigger, Trigger.Request())
        if not response.success:
            raise GraphClientError(f"/{node}/{service}: {response.message}")
        return str(response.message)

    def set_parameters(self, node: str, values: Mapping[str, Any]) -> None:
        """Set ``values`` on ``node`` all at once (``SetParametersAtomically``);
        :class:`GraphClientError` with the node's reason if it refuses."""
        from rcl_interfaces.msg import Parameter as ParameterMsg
        from rcl_interfaces.srv import SetParametersAtomically

        request = SetParametersAtomically.Request()
        request.parameters = [ParameterMsg(name=name, value=_parameter_value(value))
                              for name, value in values.items()]
        response = self._call(node, "set_parameters_atomically", SetParametersAtomically,
                              request)
        if not response.result.successful:
            raise GraphClientError(f"/{node}: parameters {sorted(values)} refused: "
                                   f"{response.result.reason}")

    def call_all(self, calls: Sequence[tuple[str, str]]) -> list[str]:
        """Trigger several ``(node, service)`` at once; their messages, in order."""
        from std_srvs.srv import Trigger

        futures = []
        for node, service in calls:
            client = self._client(node, service, Trigger)
            if not client.wait_for_service(timeout_sec=CALL_TIMEOUT_S):
                raise GraphClientError(f"/{node}/{service}: no such service")
            futures.append(client.call_async(Trigger.Request()))
        deadline = time.monotonic() + CALL_TIMEOUT_S
        messages = []
        for (node, service), future in zip(calls, futures, strict=True):
            while not future.done():
                if time.monotonic() > deadline:
                    raise GraphClientError(f"/{node}/{service}: no answer within "
                                           f"{CALL_TIMEOUT_S} s")
                time.sleep(0.001)
            response = future.result()
            if not response.success:
                raise GraphClientError(f"/{node}/{service}: {response.message}")
            messages.append(str(response.message))
        return messages

    # -- episodes ---------------------------------------------------------------------------
    def episode_state(self, node: str = SIMULATOR) -> tuple[int, str]:
        """``(episode, state)`` of the last report of ``node`` ((0, '') before any)."""
        with self._lock:
            return self._episodes.get(node, (0, ""))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        with contextlib.suppress(Exception):
            self._executor.shutdown(timeout_sec=1)
        with contextlib.suppress(Exception):
            self.node.destroy_node()
        self._rclpy.try_shutdown(context=self.context)

    def __enter__(self) -> GraphClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
