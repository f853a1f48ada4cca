"""Issue 17, items 2 and 3, between processes: SIGKILL and SIGTERM of ``delta_can_bridge``.

``delta_virtual_drives`` runs in its own process on udp_multicast (a private port), the
bridge node in another, with config/can_bridge.yaml's defaults. The test process is an
independent CANopen master on the same bus: it records every frame (heartbeats, EMCY,
TPDOs) and reads each drive's statusword by SDO once the bridge is gone.

* SIGKILL: nothing stops the drives but their own fail-safe: every drive sends EMCY 0x8130
  after the consumer heartbeat time (0x1016) and leaves OPERATION ENABLED (0x6007 = quick
  stop), with no torque.
* SIGTERM: the bridge quick-stops, reads every statusword back by SDO and says so; the
  independent master then reads QUICK STOP ACTIVE or SWITCH ON DISABLED on every drive.
"""

from __future__ import annotations

import random
import signal
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import canopen
import pytest
from can.interfaces.udp_multicast import UdpMulticastBus
from can_helpers import FrameRecorder
from graph_helpers import node_argv

from delta_can.cia import EMCY_HEARTBEAT, STOPPED_STATES, cia402_state
from delta_can.config import BridgeConfig
from delta_can.virtual_drives import default_eds_path
from delta_common.processes import ProcessSet, lease_domain_id

pytestmark = pytest.mark.nodes

GROUP = UdpMulticastBus.DEFAULT_GROUP_IPv6
#: The shipped consumer heartbeat time (config/can_bridge.yaml, 1 s for this shared VM).
CONSUMER_S = BridgeConfig.load().consumer_heartbeat_time
#: udp_multicast between processes stalls for up to ~1.5 s on this VM under load
#: (docs/can_bridge.md): the TPDO and stall watchdogs are opened up, so that only the kill
#: or the stop ends a run.
LOOSE = ("tpdo_timeout:=1.5", "stall_timeout:=0.9", "command_watchdog:=5.0",
         "soft_start:=false", "diagnostics_period:=0.5")
#: How much later than the consumer time a drive process may react on a loaded machine.
LATE_S = 0.5


def wait_for(predicate, timeout_s: float, what: str, log=lambda: "") -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}\n{log()}"
        time.sleep(0.01)


class Bus:
    """The drives process, the independent master's frame recorder, and bridge starts."""

    def __init__(self, procs: ProcessSet, port: int) -> None:
        self.procs = procs
        self.port = port
        self.recorder = FrameRecorder(GROUP, interface="udp_multicast", port=port)
        self.starts = 0

    def statuswords(self, since: float) -> dict[int, str]:
        out = {}
        for node_id in (1, 2, 3):
            frames = self.recorder.of(0x180 + node_id, since)
            if frames:
                out[node_id] = cia402_state(int.from_bytes(frames[-1][1].data[:2], "little"))
        return out

    def start_bridge(self) -> tuple[object, float]:
        self.starts += 1
        started = time.time()
        bridge = self.procs.start(f"bridge{self.starts}", node_argv(
            "delta_can.bridge_node", f"bus_options:=[port={self.port}]", *LOOSE))
        wait_for(lambda: self.statuswords(started) == {n: "OPERATION ENABLED" for n in (1, 2, 3)}
                 and bridge.running(), 60.0, "the drives in OPERATION ENABLED",
                 lambda: bridge.read_log()[-3000:])
        return bridge, started

    def read_states_by_sdo(self) -> tuple[dict[int, str], dict[int, int]]:
        """Each drive's CiA 402 state (0x6041) and torque actual (0x6077), by SDO."""
        network = canopen.Network()
        network.NOTIFIER_CYCLE = 0.05
        network.connect(interface="udp_multicast", channel=GROUP, port=self.port)
        try:
            states, torques = {}, {}
            for node_id in (1, 2, 3):
                node = network.add_node(canopen.RemoteNode(node_id, str(default_eds_path())))
                node.sdo.RESPONSE_TIMEOUT = 2.0
                states[node_id] = cia402_state(int(node.sdo[0x6041].raw))
                torques[node_id] = int(node.sdo[0x6077].raw)
            return states, torques
        finally:
            network.disconnect()


@pytest.fixture(scope="module")
def bus(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Bus]:
    port = random.randint(45000, 45999)  # own udp_multicast port: no crosstalk
    logs: Path = tmp_path_factory.mktemp("can_failsafe_logs")
    with lease_domain_id(range(60, 70)) as domain, ProcessSet(domain, logs) as procs:
        procs.start("drives", [sys.executable, "-m", "delta_can.virtual_drives",
                               "--bus-option", f"port={port}"])
        shared = Bus(procs, port)
        try:
            yield shared
        finally:
            shared.recorder.close()
            procs.stop_all()


def test_sigkill_of_the_bridge_stops_every_drive_within_the_consumer_time(bus: Bus) -> None:
    bridge, started = bus.start_bridge()
    wait_for(lambda: len(bus.recorder.of(0x77F, started)) > 10, 10.0, "the bridge heartbeat")
    killed = time.time()
    bridge.send_signal(signal.SIGKILL)
    assert bridge.wait(10) == -signal.SIGKILL
    wait_for(lambda: all(bus.recorder.of(0x80 + n, killed) for n in (1, 2, 3)),
             CONSUMER_S + 5.0, "EMCY of every drive")
    last_heartbeat = bus.recorder.of(0x77F, started)[-1][0]
    delays = {}
    for node_id in (1, 2, 3):
        t_emcy, emcy = bus.recorder.of(0x80 + node_id, killed)[0]
        assert int.from_bytes(emcy.data[:2], "little") == EMCY_HEARTBEAT, emcy
        delays[node_id] = t_emcy - last_heartbeat
    print(f"EMCY 0x8130 after the last heartbeat: {delays} s (consumer {CONSUMER_S} s)")
    assert all(CONSUMER_S - 0.05 < d < CONSUMER_S + LATE_S for d in delays.values()), delays
    states, torques = bus.read_states_by_sdo()
    assert states == {n: "QUICK STOP ACTIVE" for n in (1, 2, 3)}, states
    assert torques == {1: 0, 2: 0, 3: 0}, torques  # 0x6077 torque actual


def test_sigterm_quick_stops_and_reads_every_statusword_back(bus: Bus) -> None:
    bridge, _ = bus.start_bridge()
    time.sleep(0.5)
    bridge.send_signal(signal.SIGTERM)
    assert bridge.wait(20) == 0, bridge.read_log()[-3000:]
    log = bridge.read_log()
    # The quick stop itself worked (the cycle's statuswords), then the SDO read-back.
    assert "stop confirmed by TPDO" in log and "stop on exit confirmed by SDO" in log, \
        log[-3000:]
    states, torques = bus.read_states_by_sdo()
    assert all(s in STOPPED_STATES for s in states.values()), states
    assert torques == {1: 0, 2: 0, 3: 0}, torques
