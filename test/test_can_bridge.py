"""The bridge core against the simulated drives on an in-process python-can virtual bus.

Every test steps the bridge cycle by cycle (delta_can.loop.CanLoop), so nothing depends on
the machine's timing except the one SYNC-rate test, which counts frames with loose bounds.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import can
import canopen
import numpy as np
import pytest
from can_helpers import assert_configure_refused, wait_for

from delta_can.bridge import (
    BridgeState,
    CommandError,
    default_eds_path,
)
from delta_can.cia import (
    EMCY_OVERCURRENT,
    OD_CONTROLWORD,
    OD_MODE_DISPLAY,
    OD_POSITION_ACTUAL,
    OD_STATUSWORD,
    OD_TARGET_TORQUE,
    OD_TORQUE_ACTUAL,
    OD_VELOCITY_ACTUAL,
    TPDO_LAYOUTS,
    bus_load,
)
from delta_can.loop import CanLoop
from delta_common.config import load_robot

ROBOT = load_robot()


@pytest.fixture
def loop() -> Iterator[CanLoop]:
    chain = CanLoop(ROBOT)
    try:
        yield chain
    finally:
        chain.close()


@pytest.fixture
def running(loop: CanLoop) -> CanLoop:
    loop.run_until_running()
    return loop


@pytest.mark.parametrize("rpdo_type", [255, 1])
def test_pdo_mapping_as_configured_read_back_by_sdo(rpdo_type: int) -> None:
    """An independent CANopen master reads the drives' PDO objects back over SDO."""
    loop = CanLoop(ROBOT, rpdo_transmission_type=rpdo_type, consumer_heartbeat_time=0.1)
    # SYNC + 3 x (RPDO1 + TPDO1 + TPDO2), worst-case stuffing: 1060 bit per 1 ms; plus the
    # bridge's heartbeat every 10 ms (65 bit).
    assert bus_load(TPDO_LAYOUTS["full"]) == pytest.approx(1.06)
    assert loop.bridge.estimated_bus_load() == pytest.approx(1.06 + 0.0065)
    bus = can.Bus(interface="virtual", channel=loop.channel)
    network = canopen.Network(bus)
    network.NOTIFIER_CYCLE = 0.05
    try:
        network.connect()
        for node_id in (1, 2, 3):
            node = network.add_node(canopen.RemoteNode(node_id, str(default_eds_path())))
            node.tpdo.read()
            node.rpdo.read()
            rpdo1 = node.rpdo[1]
            assert rpdo1.enabled and rpdo1.cob_id == 0x200 + node_id
            assert rpdo1.trans_type == rpdo_type
            assert [(v.index, v.length) for v in rpdo1] == [(OD_CONTROLWORD, 16),
                                                           (OD_TARGET_TORQUE, 16)]
            tpdo1, tpdo2 = node.tpdo[1], node.tpdo[2]
            assert (tpdo1.cob_id, tpdo2.cob_id) == (0x180 + node_id, 0x280 + node_id)
            assert tpdo1.trans_type == tpdo2.trans_type == 1
            assert [(v.index, v.length) for v in tpdo1] == [
                (OD_STATUSWORD, 16), (OD_POSITION_ACTUAL, 32), (OD_MODE_DISPLAY, 8)]
            assert [(v.index, v.length) for v in tpdo2] == [
                (OD_VELOCITY_ACTUAL, 32), (OD_TORQUE_ACTUAL, 16)]
            for number in (2, 3, 4):
                assert not node.rpdo[number].enabled
            for number in (3, 4):
                assert not node.tpdo[number].enabled
            assert node.sdo[0x6061].raw == 10  # cyclic synchronous torque
            assert node.sdo[0x6072].raw == loop.units.max_torque_permille
            assert node.sdo[0x1006].raw == 1000  # us
            # Fail-safes: consume the bridge's heartbeat (node 127, 100 ms), quick stop.
            assert node.sdo[0x1016][1].raw == (127 << 16) | 100  # ms
            assert node.sdo[0x6007].raw == 3
            assert node.sdo[0x6076].raw == 29  # mN*m: the bridge scales with it
        assert {d.node.nmt.state for d in loop.drives.drives} == {"OPERATIONAL"}
        loop.run_until_running()
    finally:
        network.disconnect()
        loop.close()
    # The EDS factory mapping was different: the bridge really wrote it.
    od = canopen.import_od(str(default_eds_path()), 1)
    assert od[0x1A00][0].default == 1 and od[0x1801][1].default & (1 << 31)
    assert od[0x1016][1].default == 0 and od[0x6007].default == 1


def test_state_machine_goes_to_operation_enabled(loop: CanLoop) -> None:
    seen: list[str] = []
    for _ in range(20):
        feedback = loop.step()
        assert feedback is not None
        state = loop.bridge.status().drives[0].state
        if not seen or seen[-1] != state:
            seen.append(state)
        if loop.bridge.state is BridgeState.RUNNING:
            break
    assert loop.bridge.state is BridgeState.RUNNING
    assert seen == ["SWITCH ON DISABLED", "READY TO SWITCH ON", "SWITCHED ON",
                    "OPERATION ENABLED"]
    assert set(loop.drives.states().values()) == {"OPERATION ENABLED"}
    assert loop.bridge.status().incomplete_cycles == 0


def test_feedback_in_joint_units(running: CanLoop) -> None:
    feedback = running.step()
    assert feedback is not None
    # Zero torque until the first command: the arms have sagged a little under gravity.
    np.testing.assert_allclose(feedback.position, running.q0, atol=2e-3)
    sample = running.drives.joint_sample()  # the plant one step after this SYNC
    assert np.all(np.abs(feedback.position - sample.q) < 1e-3)
    assert feedback.stamp_ns == running.k * 1_000_000


def test_torque_command_reaches_the_drives_and_clamps(running: CanLoop) -> None:
    tau = np.array([0.2, -0.1, 0.05])
    running.step(tau)
    feedback = running.step(tau)  # applied at the SYNC after the command
    assert feedback is not None
    expected = running.units.joint_torque_to_permille(tau)[0]
    applied = [d.applied_torque for d in running.drives.drives]
    np.testing.assert_array_equal(applied, expected)
    # effort = the drive torque before the gear's losses, the simulator's convention
    np.testing.assert_allclose(feedback.effort, tau,
                               atol=running.units.command_torque_per_permille)
    huge = np.array([50.0, -50.0, 0.0])
    running.step(huge)
    running.step(huge)
    limit = running.units.max_torque_permille
    assert [d.applied_torque for d in running.drives.drives] == [limit, -limit, 0]
    assert running.bridge.status().commands_clamped == 2


def test_non_finite_commands_are_rejected_and_counted(running: CanLoop) -> None:
    running.step([0.1, 0.1, 0.1])
    assert running.bridge.set_command([math.nan, 0.0, 0.0]) is False
    assert running.bridge.set_command([0.0, math.inf, 0.0]) is False
    running.step()
    running.step()
    status = running.bridge.status()
    assert status.commands_rejected == 2
    expected = running.units.joint_torque_to_permille([0.1, 0.1, 0.1])[0]
    assert [d.applied_torque for d in running.drives.drives] == expected.tolist()
    with pytest.raises(CommandError):
        running.bridge.set_command([0.0, 0.0])


def assert_stopped(loop: CanLoop, faulted: int | None = None) -> None:
    for drive in loop.drives.drives:
        assert drive.applied_torque == 0
        expected = "FAULT" if drive.node_id == faulted else "QUICK STOP ACTIVE"
        assert drive.machine.state == expected


def reset_and_run(loop: CanLoop) -> None:
    assert loop.bridge.request_reset()
    for _ in range(20):
        loop.step()
        if loop.bridge.state is BridgeState.RUNNING:
            break
    assert loop.bridge.state is BridgeState.RUNNING
    assert loop.bridge.trip is None and loop.bridge.last_trip is not None
    assert set(loop.drives.states().values()) == {"OPERATION ENABLED"}


def test_statusword_fault_bit_trips_and_reset_recovers(running: CanLoop) -> None:
    running.step([0.1, 0.1, 0.1])
    running.drives.inject_fault(2, EMCY_OVERCURRENT, send_emcy=False)
    for _ in range(3):
        running.step([0.1, 0.1, 0.1])
    trip = running.bridge.trip
    assert running.bridge.state is BridgeState.TRIPPED
    assert trip is not None and trip.kind == "drive_fault" and trip.node_id == 2
    assert "statusword" in trip.message
    assert_stopped(running, faulted=2)
    # Commands are ignored while tripped; nothing moves until the reset.
    assert running.bridge.set_command([0.1, 0.1, 0.1]) is False
    running.step()
    assert_stopped(running, faulted=2)
    reset_and_run(running)
    running.step([0.05, 0.05, 0.05])
    running.step([0.05, 0.05, 0.05])
    assert all(d.applied_torque != 0 for d in running.drives.drives)


def test_emcy_trips(running: CanLoop) -> None:
    running.step([0.1, 0.1, 0.1])
    running.drives.send_emcy(3, 0x4210)  # temperature warning, drive stays enabled
    assert wait_for(lambda: running.bridge.status().drives[2].emcy_count == 1)
    running.step([0.1, 0.1, 0.1])
    running.step([0.1, 0.1, 0.1])
    trip = running.bridge.trip
    assert trip is not None and trip.kind == "emcy" and trip.node_id == 3
    assert "0x4210" in trip.message
    assert_stopped(running)
    assert running.bridge.status().drives[2].emcy_count == 1
    reset_and_run(running)


def test_fault_with_emcy_trips_once(running: CanLoop) -> None:
    running.drives.inject_fault(1, EMCY_OVERCURRENT, send_emcy=True)
    assert wait_for(lambda: running.bridge.status().drives[0].emcy_count == 1)
    for _ in range(3):
        running.step()
    status = running.bridge.status()
    assert status.state is BridgeState.TRIPPED and status.trips == 1
    assert status.trip is not None and status.trip.kind in ("emcy", "drive_fault")
    reset_and_run(running)


def test_missing_tpdo_trips_after_the_timeout(running: CanLoop) -> None:
    timeout_cycles = running.config.tpdo_timeout_ns // running.config.sync_period_ns
    running.drives.mute(1)
    bridge = running.bridge

    def others_answered() -> bool:
        return all(link.last_tpdo_cycle == bridge.cycle for link in bridge.links[1:])

    for _ in range(timeout_cycles - 1):
        running.step(wait=False)
        assert wait_for(others_answered)
        assert bridge.state is BridgeState.RUNNING
    for _ in range(3):
        running.step(wait=False)
        assert wait_for(others_answered)
    trip = running.bridge.trip
    assert trip is not None and trip.kind == "tpdo_timeout" and trip.node_id == 1
    assert_stopped(running)
    running.drives.mute(1, False)
    reset_and_run(running)


def test_command_watchdog_trips_and_needs_reset(running: CanLoop) -> None:
    # Not armed before the first command: no trip, zero torque.
    for _ in range(10):
        running.step()
    assert running.bridge.state is BridgeState.RUNNING
    running.step([0.1, 0.1, 0.1])
    watchdog_cycles = running.config.command_watchdog_ns // running.config.sync_period_ns
    for _ in range(watchdog_cycles - 1):
        running.step()
    assert running.bridge.state is BridgeState.RUNNING
    running.step()
    running.step()
    trip = running.bridge.trip
    assert trip is not None and trip.kind == "command_watchdog"
    assert running.bridge.status().watchdog_trips == 1
    assert_stopped(running)
    reset_and_run(running)
    for _ in range(10):  # re-armed only by the next command
        running.step()
    assert running.bridge.state is BridgeState.RUNNING


def test_wrong_drive_settings_refuse_to_start() -> None:
    wrong = {**ROBOT, "encoder": {**ROBOT["encoder"], "counts_per_rev": 2048}}
    assert_configure_refused(wrong, ROBOT, "encoder")


def test_sync_rate_in_realtime_mode(loop: CanLoop) -> None:
    """SYNC frames counted by the drives over a window: about 1 kHz (loose bounds)."""
    loop.bridge.add_feedback_callback(lambda fb: loop.bridge.set_command(np.zeros(3)))
    loop.bridge.start_realtime()
    assert loop.bridge.wait_for_state(BridgeState.RUNNING, 2.0)
    before = loop.drives.sync_count
    t0 = time.monotonic()
    time.sleep(0.5)
    count = loop.drives.sync_count - before
    elapsed = time.monotonic() - t0
    loop.bridge.stop_realtime()
    expected = elapsed * 1000.0
    # Never faster than 1 kHz; the lower bound is loose for a busy 2-core machine.
    assert 0.3 * expected < count < 1.05 * expected + 5


@pytest.mark.parametrize(("rpdo_type", "delay"), [(255, 0), (1, 1)])
def test_command_acts_within_the_cycle_or_one_cycle_later(rpdo_type: int, delay: int) -> None:
    """Asynchronous RPDO: the command answering SYNC k acts over cycle k; synchronous: k+1."""
    with CanLoop(ROBOT, rpdo_transmission_type=rpdo_type) as chain:
        chain.run_until_running()
        chain.step(np.zeros(3))
        before = chain.drives.joint_sample().qd.copy()
        chain.step(np.zeros(3))
        free = chain.drives.joint_sample().qd - before  # one cycle under gravity only
        push = np.full(3, -1.0)
        start = chain.drives.joint_sample().qd.copy()
        chain.step(push)  # sent after the sample of this cycle's SYNC
        first = chain.drives.joint_sample().qd - start
        if delay == 0:
            assert np.all(first < free - 1e-3)  # the push already acted
        else:
            np.testing.assert_allclose(first, free, atol=2e-4)  # not yet
            start = chain.drives.joint_sample().qd.copy()
            chain.step(push)
            assert np.all(chain.drives.joint_sample().qd - start < free - 1e-3)


def test_compact_layout_one_tpdo_and_velocity_from_positions() -> None:
    with CanLoop(ROBOT, pdo_layout="compact") as chain:
        mapping = chain.bridge.pdo_mapping()[2]
        assert mapping["TPDO1"] == [(OD_STATUSWORD, 16), (OD_POSITION_ACTUAL, 32),
                                    (OD_TORQUE_ACTUAL, 16)]
        assert "TPDO2" not in mapping
        assert chain.bridge.estimated_bus_load() < 0.8
        chain.run_until_running()
        for _ in range(30):  # push: about 1 rad/s after 30 ms
            feedback = chain.step(np.full(3, 0.5))
        assert feedback is not None
        true_qd = chain.drives.joint_sample().qd  # one step after the sample
        resolution = chain.units.rad_per_count / 1e-3  # one count per period
        assert np.all(np.abs(feedback.velocity - true_qd) < 3 * resolution)
        assert np.all(np.abs(feedback.velocity) > 5 * resolution)
