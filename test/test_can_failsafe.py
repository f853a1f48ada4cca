"""Issue 17 in one process: SYNC sources, fail-safes, the checked stop, bus and drive faults,
limits, soft start, hold and bring-up, against the simulated drives on python-can's
``virtual`` bus. Stepped where the point is logic (deterministic), on the wall clock where
the point is timing (loose bounds); the multi-process tests are test_can_failsafe_nodes.py.
"""

from __future__ import annotations

import struct
import threading
import time
import uuid
from collections.abc import Iterator

import can
import numpy as np
import pytest
from can_helpers import (
    FrameRecorder,
    RecordingVirtualBus,
    assert_configure_refused,
    wait_for,
)

from delta_can.bridge import BridgeState
from delta_can.bringup import run_bringup
from delta_can.cia import (
    CAN_ERR_BUSOFF,
    CAN_ERR_CRTL,
    CAN_ERR_CRTL_RX_PASSIVE,
    EMCY_HEARTBEAT,
    OD_POSITION_ACTUAL,
    OD_STATUSWORD,
    SYNC_COB_ID,
    cia402_state,
)
from delta_can.drive_model import OPERATION_ENABLED, QUICK_STOP_ACTIVE, IndependentJointPlant
from delta_can.loop import CanLoop
from delta_can.units import DriveUnits
from delta_common.config import load_robot

ROBOT = load_robot()
#: How late a Python thread of the simulated drives may run on a loaded 2-core machine (s).
LATE_S = 0.5


def states(loop: CanLoop) -> list[str]:
    return [d.machine.state for d in loop.drives.drives]


@pytest.fixture
def running() -> Iterator[CanLoop]:
    chain = CanLoop(ROBOT)
    try:
        chain.run_until_running()
        yield chain
    finally:
        chain.close()


# -- drive-side fail-safes ----------------------------------------------------------------
def test_drives_stop_when_the_bridge_heartbeat_stops() -> None:
    """The bridge dies without a word (its cycle stops): each drive, consumer of the bridge's
    heartbeat (0x1016), sends EMCY 0x8130 after the consumer time and quick-stops (0x6007)."""
    consumer_s = 0.5  # long enough that a loaded machine does not stall the bridge that long
    with CanLoop(ROBOT, consumer_heartbeat_time=consumer_s, heartbeat_period=0.01,
                 stall_timeout=1.0) as chain:
        recorder = FrameRecorder(chain.channel)
        try:
            bridge = chain.bridge
            bridge.start_realtime()
            assert bridge.wait_for_state(BridgeState.RUNNING, 5.0), bridge.status()
            assert wait_for(lambda: len(recorder.of(0x77F)) > 5)
            assert states(chain) == [OPERATION_ENABLED] * 3, (states(chain), bridge.trip)
            bridge.stop_realtime()  # as SIGKILL would: no quick stop, no more heartbeats
            assert wait_for(lambda: all(recorder.of(0x80 + n) for n in (1, 2, 3)), 3.0)
            last_heartbeat = recorder.of(0x77F)[-1][1].timestamp
            for node_id in (1, 2, 3):
                emcy = recorder.of(0x80 + node_id)[0][1]
                assert int.from_bytes(emcy.data[:2], "little") == EMCY_HEARTBEAT
                delay = emcy.timestamp - last_heartbeat
                # Not before the consumer time; after it by the consumer's check (1 ms) and
                # the scheduling of a Python thread on a loaded machine (generous).
                assert consumer_s < delay < consumer_s + LATE_S, (node_id, delay)
            assert wait_for(lambda: states(chain) == [QUICK_STOP_ACTIVE] * 3, 1.0), \
                states(chain)
            assert [d.applied_torque for d in chain.drives.drives] == [0, 0, 0]
        finally:
            recorder.close()


def test_heartbeat_event_reaction_follows_0x6007(running: CanLoop) -> None:
    """The drive side of a heartbeat event, per abort connection option code (CiA 402):
    always EMCY 0x8130; 0 nothing more, 1 fault, 2 disable voltage, 3 quick stop."""
    running.step([0.1, 0.1, 0.1])
    drives = running.drives
    drives.drive(1).node.sdo[0x6007].raw = 0
    drives.drive(1).heartbeat_lost(127, 1.0)
    assert wait_for(lambda: running.bridge.status().drives[0].emcy_count == 1)
    assert running.bridge.status().drives[0].last_emcy.startswith("0x8130")
    assert drives.drive(1).machine.state == OPERATION_ENABLED  # 0: no action
    assert drives.drive(1).applied_torque != 0
    for node_id, option in ((1, 1), (2, 2), (3, 3)):
        drives.drive(node_id).node.sdo[0x6007].raw = option
        drives.drive(node_id).heartbeat_lost(127, 1.0)
    assert wait_for(lambda: [d.emcy_count for d in running.bridge.status().drives] == [2, 1, 1])
    assert states(running) == ["FAULT", "SWITCH ON DISABLED", QUICK_STOP_ACTIVE]
    assert [d.applied_torque for d in drives.drives] == [0, 0, 0]


# -- SYNC sources -------------------------------------------------------------------------
def test_kernel_sync_source_hands_sync_to_send_periodic() -> None:
    """sync_source kernel: one send_periodic of the SYNC frame (on socketcan the kernel's
    broadcast manager; here a recording VirtualBus, python-can's timer thread sends), the
    bridge has no thread of its own and runs its cycle on each SYNC it receives."""
    channel = f"delta_can_{uuid.uuid4().hex[:10]}"
    bus = RecordingVirtualBus(channel, receive_own_messages=True)
    # Loose watchdogs: this test is about who sends SYNC, not about the timing.
    chain = CanLoop(ROBOT, channel=channel, bus=bus, sync_source="kernel", stall_timeout=1.0,
                    command_watchdog=1.0, tpdo_timeout=1.0)
    try:
        bridge = chain.bridge
        bridge.add_feedback_callback(lambda fb: bridge.set_command(np.zeros(3)))
        bridge.start_realtime()
        assert bridge.wait_for_state(BridgeState.RUNNING, 5.0), bridge.status()
        assert bridge._thread is None  # no bridge SYNC thread
        (call,) = bus.periodic_calls
        (msg,) = call["messages"]
        assert (msg.arbitration_id, msg.dlc, msg.is_extended_id) == (SYNC_COB_ID, 0, False)
        assert call["period"] == pytest.approx(0.001) and call["duration"] is None
        assert call["modifier_callback"] is None  # socketcan would fall back to a thread
        before, cycles0 = chain.drives.sync_count, bridge.status().cycles
        # SYNCs reach the drives, and every one the bridge receives runs a cycle (each
        # receive thread at its own pace on a loaded machine: no ratio asserted).
        assert wait_for(lambda: chain.drives.sync_count - before > 50
                        and bridge.status().cycles - cycles0 > 50, 10.0)
        assert bridge.status().feedback_count > 20
        bridge.stop_realtime()  # the periodic task stops: so do the cycles
        time.sleep(0.3)
        stopped = bridge.status().cycles
        time.sleep(0.2)
        assert bridge.status().cycles == stopped
    finally:
        chain.close()
    assert bus.periodic_stops == 1
    assert states(chain) == [QUICK_STOP_ACTIVE] * 3


def test_drive_sync_source_the_producer_runs_the_cycle() -> None:
    """sync_source drive: node 2 produces SYNC (0x1005 bit 30); the bridge follows it."""
    chain = CanLoop(ROBOT, sync_source="drive", sync_producer_node=2, stall_timeout=1.0)
    try:
        bridge = chain.bridge
        bridge.start_realtime()
        assert bridge.wait_for_state(BridgeState.RUNNING, 5.0), bridge.status()
        assert chain.drives.sync_producer_node == 2
        assert chain.drives.drive(2).node.sdo[0x1005].raw == 0x4000_0080
        c0 = bridge.status().cycles
        time.sleep(0.3)
        assert bridge.status().cycles - c0 > 20
    finally:
        chain.close()
    assert chain.drives.sync_producer_node is None  # 0x1005 written back at the stop
    assert chain.drives.drive(2).node.sdo[0x1005].raw == 0x80


# -- wall-clock stall ---------------------------------------------------------------------
def test_a_stall_trips_whatever_the_cycle_count_says(running: CanLoop) -> None:
    bridge = running.bridge
    running.step([0.1, 0.1, 0.1])
    now = bridge._last_cycle_ns
    gap = bridge.config.stall_timeout_ns + 1_000_000
    bridge.step(now_ns=now + gap)  # the next cycle, but stall_timeout + 1 ms later
    trip = bridge.trip
    assert trip is not None and trip.kind == "stall", trip
    assert bridge.status().cycles - 1 == trip.cycle  # one cycle, not a cycle-count timeout


def test_supervisor_trips_a_hung_cycle_thread() -> None:
    # A long command watchdog: a loaded machine must not trip it before the stall.
    with CanLoop(ROBOT, stall_timeout=0.05, command_watchdog=1.0, tpdo_timeout=1.0) as chain:
        bridge = chain.bridge
        real_step = bridge.step
        seen: dict[str, object] = {}
        hang = threading.Event()

        def step(*args, **kwargs):
            if hang.is_set():
                hang.clear()
                time.sleep(0.3)  # the cycle thread hangs: no SYNC, no RPDO from it
                seen["states"] = states(chain)
                seen["trip"] = bridge.trip
            return real_step(*args, **kwargs)

        bridge.step = step  # type: ignore[method-assign]
        bridge.add_feedback_callback(lambda fb: bridge.set_command([0.05, 0.05, 0.05]))
        bridge.start_realtime()
        assert bridge.wait_for_state(BridgeState.RUNNING, 5.0), bridge.status()
        time.sleep(0.1)
        hang.set()
        assert wait_for(lambda: "states" in seen, 2.0)
        trip = seen["trip"]
        assert trip is not None and trip.kind == "stall" and "no bridge cycle" in trip.message
        # The supervisor's quick stop reached the drives while the cycle thread still hung.
        assert seen["states"] == [QUICK_STOP_ACTIVE] * 3


# -- the checked stop ---------------------------------------------------------------------
def test_trip_quick_stop_is_confirmed_by_the_statuswords(running: CanLoop) -> None:
    running.step([0.1, 0.1, 0.1])
    for _ in range(12):
        running.step()
    assert running.bridge.trip is not None and running.bridge.trip.kind == "command_watchdog"
    outcome = running.bridge.stop_outcome
    assert outcome is not None and outcome.confirmed and outcome.how == "TPDO"
    assert set(outcome.states.values()) == {QUICK_STOP_ACTIVE}


def test_a_drive_that_ignores_quick_stop_is_reported(running: CanLoop) -> None:
    stubborn = running.drives.drive(2).machine
    stubborn.apply_controlword = lambda cw: stubborn.state  # type: ignore[method-assign]
    running.step([0.1, 0.1, 0.1])
    steps = round(running.config.stop_confirm_timeout / running.config.sync_period) + 20
    for _ in range(steps):
        running.step()
    assert wait_for(lambda: running.bridge.stop_outcome is not None
                    and running.bridge.stop_outcome.how == "SDO", 3.0)
    outcome = running.bridge.stop_outcome
    assert not outcome.confirmed and outcome.states[2] == OPERATION_ENABLED, outcome
    assert outcome.states[1] == outcome.states[3] == QUICK_STOP_ACTIVE


def test_close_quick_stops_and_reads_every_statusword_back() -> None:
    chain = CanLoop(ROBOT)
    chain.run_until_running()
    chain.step([0.2, 0.2, 0.2])
    outcome = chain.bridge.close()
    assert outcome is not None and outcome.confirmed and outcome.how == "SDO", outcome
    assert set(outcome.states.values()) == {QUICK_STOP_ACTIVE}
    assert {d.node.nmt.state for d in chain.drives.drives} == {"PRE-OPERATIONAL"}
    chain.drives.close()


def test_no_command_can_follow_the_quick_stop_of_a_trip(running: CanLoop) -> None:
    """A command racing a trip: the check and the send share the stop's lock, so the
    drives always see the quick stop last (else QUICK STOP ACTIVE + enable -> enabled)."""
    bridge = running.bridge
    running.step([0.1, 0.1, 0.1])
    real_send = bridge._send_rpdos
    racing: dict[str, threading.Thread] = {}

    def trip_now() -> None:
        bridge._bus_off_pending = "test: a trip while a command is being sent"
        bridge.step()

    def send(outputs, skip_repeats=False):
        if threading.current_thread() is threading.main_thread() and "t" not in racing:
            racing["t"] = threading.Thread(target=trip_now)
            racing["t"].start()
            # The trip runs to its end here, unless it must wait for this send (the fix);
            # long enough for a loaded machine to finish an unblocked cycle.
            racing["t"].join(2.0)
        return real_send(outputs, skip_repeats)

    bridge._send_rpdos = send  # type: ignore[method-assign]
    bridge.set_command([0.3, 0.3, 0.3])
    racing["t"].join(5.0)
    bridge._send_rpdos = real_send  # type: ignore[method-assign]
    assert bridge.state is BridgeState.TRIPPED
    assert wait_for(lambda: states(running) == [QUICK_STOP_ACTIVE] * 3, 1.0), states(running)
    assert [d.applied_torque for d in running.drives.drives] == [0, 0, 0]


# -- bus and drive faults ---------------------------------------------------------------------
def test_bus_off_trips_and_flushes_the_tx_queue() -> None:
    channel = f"delta_can_{uuid.uuid4().hex[:10]}"
    bus = RecordingVirtualBus(channel)
    with CanLoop(ROBOT, channel=channel, bus=bus) as chain:
        chain.run_until_running()
        chain.step([0.1, 0.1, 0.1])
        other = can.Bus(interface="virtual", channel=channel)
        try:
            passive = bytes([0, CAN_ERR_CRTL_RX_PASSIVE, 0, 0, 0, 0, 0, 0])
            other.send(can.Message(arbitration_id=CAN_ERR_CRTL, data=passive,
                                   is_error_frame=True, is_extended_id=False))
            assert wait_for(lambda: chain.bridge.status().error_passive == 1)
            chain.step([0.1, 0.1, 0.1])
            assert chain.bridge.state is BridgeState.RUNNING  # error passive: counted only
            other.send(can.Message(arbitration_id=CAN_ERR_BUSOFF, data=bytes(8),
                                   is_error_frame=True, is_extended_id=False))
            assert wait_for(lambda: chain.bridge.status().bus_off_events == 1)
        finally:
            other.shutdown()
        chain.step([0.1, 0.1, 0.1])
        trip = chain.bridge.trip
        assert trip is not None and trip.kind == "bus_off", trip
        assert bus.flushes == 1 and chain.bridge.status().tx_flushes == 1
        assert chain.bridge.status().error_frames == 2
        chain.step()
        assert states(chain) == [QUICK_STOP_ACTIVE] * 3
        assert chain.bridge.reset()[0]
        assert bus.flushes == 2  # again before the first frames after the recovery
        chain.run_until_running()


def test_fault_reads_the_error_code_0x603f(running: CanLoop) -> None:
    running.drives.inject_fault(2, 0x2310)
    running.step()
    running.step()
    assert running.bridge.trip is not None and running.bridge.trip.kind == "drive_fault"
    assert wait_for(lambda: running.bridge.status().drives[1].error_code == 0x2310, 3.0)
    drive = running.bridge.status().drives[1]
    assert drive.error_text == "continuous over current (device output side)"
    assert running.bridge.status().drives[0].error_code == 0


@pytest.mark.parametrize(("field", "value"), [("vendor_id", 0x1234), ("product_code", 0x999)])
def test_identity_mismatch_refuses_to_start(field: str, value: int) -> None:
    assert_configure_refused(ROBOT, ROBOT, "0x1018", **{field: value})


@pytest.mark.slow  # waits on the drive's boot-up and the bridge's reset on the wall clock, ~5 s
def test_a_rebooted_drive_trips_and_is_reconfigured_by_reset() -> None:
    # A consumer heartbeat too (60 s: a stepped test sends heartbeats only while stepping).
    with CanLoop(ROBOT, consumer_heartbeat_time=60.0) as running:
        running.run_until_running()
        _reboot_and_reset(running)


def _reboot_and_reset(running: CanLoop) -> None:
    running.step([0.1, 0.1, 0.1])
    running.drives.reboot(2)
    assert wait_for(lambda: not running.bridge.status().drives[1].configured)
    running.step()
    trip = running.bridge.trip
    assert trip is not None and trip.kind == "drive_reboot" and trip.node_id == 2, trip
    # The drive's own object dictionary (read locally: a second SDO client on the bus would
    # also receive the bridge's SDO responses).
    od = running.drives.drive(2).node.sdo

    def tpdo1_mapping() -> list[int]:
        return [od[0x1A00][i].raw >> 16 for i in range(1, od[0x1A00][0].raw + 1)]

    # Factory state after the reboot: the EDS mapping, no consumer heartbeat, no mode.
    assert tpdo1_mapping() == [OD_STATUSWORD]
    assert od[0x1016][1].raw == 0 and od[0x6060].raw == 0
    accepted, message = running.bridge.reset()
    assert accepted and "reconfigured node(s) 2" in message, message
    assert tpdo1_mapping() == [OD_STATUSWORD, OD_POSITION_ACTUAL, 0x6061]
    assert od[0x1800][1].raw == 0x182 and od[0x1800][2].raw == 1
    assert od[0x1016][1].raw == (127 << 16) | 60_000  # the heartbeat consumer
    assert od[0x6060].raw == 10
    assert od[0x6072].raw == running.units.max_torque_permille
    running.run_until_running()
    running.step([0.1, 0.1, 0.1])
    running.step([0.1, 0.1, 0.1])
    assert all(d.applied_torque != 0 for d in running.drives.drives)
    assert running.bridge.status().drives[1].configured


# -- limits -------------------------------------------------------------------------------
def test_i2t_folds_the_clamp_back_to_the_continuous_torque() -> None:
    with CanLoop(ROBOT, i2t_limit_permille=1000, i2t_time_constant=0.05) as chain:
        chain.run_until_running()
        tau = chain.units.permille_to_command_torque([3000, -3000, 500])
        applied = []
        for _ in range(120):
            chain.step(tau)
            applied.append([d.applied_torque for d in chain.drives.drives])
        applied = np.array(applied)
        assert list(applied[1]) == [3000, -3000, 500]  # the peak first (cold motor)
        # z = 3000^2 (1 - exp(-t / 50 ms)) reaches 1000^2 after 5.9 ms
        assert list(applied[-1]) == [1000, -1000, 500]
        assert 4 <= np.argmax(applied[:, 0] == 1000) <= 9
        assert chain.bridge.status().i2t_limited > 50
        for _ in range(200):
            chain.step(np.zeros(3))
        chain.step(tau)
        chain.step(tau)
        assert chain.drives.drives[0].applied_torque == 3000  # cooled down


def test_joint_limit_trips() -> None:
    tight = {**ROBOT, "joint_limits": {**ROBOT["joint_limits"], "upper": 1.2}}
    plant = IndependentJointPlant.from_robot_config(ROBOT)  # the arm's own range: 0.6..1.9
    with CanLoop(tight, plant=plant, joint_limit_margin=0.02) as chain:
        chain.run_until_running()
        for _ in range(400):
            chain.step([0.3, 0.3, 0.3])  # push the arms down (gravity helps)
            if chain.bridge.state is BridgeState.TRIPPED:
                break
        trip = chain.bridge.trip
        assert trip is not None and trip.kind == "joint_limit", trip
        assert "outside [0.6, 1.2] + 0.02 rad" in trip.message


def test_velocity_limit_trips() -> None:
    with CanLoop(ROBOT, velocity_limit=2.0) as chain:
        chain.run_until_running()
        for _ in range(300):
            chain.step([-1.0, 0.0, 0.0])  # lift joint 1 fast
            if chain.bridge.state is BridgeState.TRIPPED:
                break
        trip = chain.bridge.trip
        assert trip is not None and trip.kind == "velocity_limit" and trip.node_id == 1, trip


# -- soft start and hold ------------------------------------------------------------------
def test_soft_start_moves_to_the_trajectory_start_before_running() -> None:
    with CanLoop(ROBOT, q0=[1.6, 1.5, 1.7], soft_start=True, soft_start_speed=1.0) as chain:
        bridge = chain.bridge
        goal = bridge.soft_start_goal()
        ramp_s = 2 * np.max(np.abs(chain.drives.q0 - goal)) / 1.0  # cycloid, 1 rad/s peak
        seen_soft = 0
        for _ in range(3000):
            feedback = chain.step()
            if bridge.state is BridgeState.SOFT_START:
                seen_soft += 1
                assert not feedback.publish  # not published during the soft start
            if bridge.state is BridgeState.RUNNING:
                break
        assert bridge.state is BridgeState.RUNNING and feedback.publish
        assert seen_soft >= ramp_s * 1000
        np.testing.assert_allclose(feedback.position, goal, atol=bridge.config.soft_start_tolerance)
        assert bridge.status().commands_clamped == 0
        limit = bridge.units.max_torque_permille
        assert max(abs(d.applied_torque) for d in chain.drives.drives) < limit
        # The pose is held (PD) until the first command.
        for _ in range(300):
            feedback = chain.step()
        np.testing.assert_allclose(feedback.position, goal, atol=0.01)


def _rpdo_cycles(recorder: FrameRecorder, cycles: int) -> list[dict[int, list[tuple[int, int]]]]:
    """Per SYNC cycle, what every drive received by RPDO1 since the previous SYNC (the
    cycle's own RPDO and any command sent on arrival): node ID -> [(controlword, target
    torque per mille)], from the frames on the bus in their order."""
    assert wait_for(lambda: len(recorder.of(SYNC_COB_ID)) >= cycles), "SYNCs missing"
    out: list[dict[int, list[tuple[int, int]]]] = [{1: [], 2: [], 3: []}]
    for msg in recorder.messages():
        if msg.arbitration_id == SYNC_COB_ID:
            out.append({1: [], 2: [], 3: []})
        elif 0x201 <= msg.arbitration_id <= 0x203:
            cw, torque = struct.unpack_from("<Hh", msg.data)
            out[-1][msg.arbitration_id - 0x200].append((cw, torque))
    return out[:cycles]


def test_enable_and_soft_start_pace_the_torque_in() -> None:
    """What the drives receive (RPDO1 frames on the bus) from the first cycle to the
    first command, with a controller command of 90 % of the peak torque offered in every
    cycle meanwhile:

    * enabling: one CiA 402 controlword a cycle (0x0000 while no statusword has come, then
      shutdown 0x0006, switch on 0x0007, enable operation 0x000F, once more in the cycle
      that reads OPERATION ENABLED back: the state advances after the cycle's RPDOs), target
      torque 0 throughout;
    * soft start, from the next cycle: the PD follows
      the cycloid from the measured pose, so its first torque is ~0 and the torque changes
      by at most ``2 * hold_stiffness * soft_start_speed * sync_period`` a cycle (the PD's
      answer to its reference and the arm each moving at the ramp's top speed for one
      period; no step when the drives switch on, nor later), and no joint is faster than
      the ramp's ``soft_start_speed``;
    * the command is ignored (counted) until RUNNING: not one RPDO carries it (an accepted
      command is sent on arrival, rpdo_transmission_type 255, and would make a second
      frame in its cycle); the first one offered once RUNNING reaches the drives at once.
    """
    speed = 1.0
    with CanLoop(ROBOT, q0=[1.6, 1.5, 1.7], soft_start=True, soft_start_speed=speed) as chain:
        recorder = FrameRecorder(chain.channel)
        try:
            bridge, units = chain.bridge, chain.units
            command = 0.9 * units.max_joint_torque * np.array([1.0, -1.0, 1.0])
            command_permille = units.joint_torque_to_permille(command)[0]
            planned: list[BridgeState] = []  # the state each cycle's RPDOs were planned in
            top_speed = 0.0
            while bridge.state is not BridgeState.RUNNING and len(planned) < 3000:
                assert not bridge.set_command(command), bridge.state
                planned.append(bridge.state)
                feedback = chain.step()
                if bridge.state is BridgeState.SOFT_START:
                    top_speed = max(top_speed, float(np.max(np.abs(feedback.velocity))))
            assert bridge.state is BridgeState.RUNNING, bridge.state
            for _ in range(5):  # holding the goal, no command yet
                planned.append(bridge.state)
                chain.step()
            assert bridge.set_command(command)
            planned.append(bridge.state)
            chain.step()
            cycles = _rpdo_cycles(recorder, len(planned))
        finally:
            recorder.close()
        assert bridge.counters["commands_ignored"] == len(planned) - 6
        before_command = cycles[:-1]
        for k, cycle in enumerate(before_command):
            assert all(len(cycle[n]) == 1 for n in (1, 2, 3)), (k, planned[k], cycle)
        torque = np.array([[cycle[n][0][1] for n in (1, 2, 3)] for cycle in before_command])
        controlword = np.array([[cycle[n][0][0] for n in (1, 2, 3)]
                                for cycle in before_command])
        # The first cycle finds the bridge CONFIGURED and begins enabling before it plans.
        enabling = [s in (BridgeState.CONFIGURED, BridgeState.ENABLING) for s in planned[:-1]]
        soft = [s is BridgeState.SOFT_START for s in planned[:-1]]
        first_soft = soft.index(True)
        assert enabling[:first_soft] == [True] * first_soft
        for n in range(3):
            assert controlword[:first_soft, n].tolist() == [0x0000, 0x0006, 0x0007, 0x000F,
                                                            0x000F]
        assert np.all(torque[:first_soft] == 0)
        assert np.all(controlword[first_soft:] == 0x000F)
        assert sum(soft) >= 2 * np.max(np.abs(chain.q0 - bridge.soft_start_goal())) / speed \
            / bridge.config.sync_period  # the ramp's duration, cycle by cycle
        slew = units.joint_torque_to_permille(np.full(3, 2 * bridge.config.hold_stiffness *
                                                      speed * bridge.config.sync_period))[0]
        assert np.all(np.abs(torque[first_soft]) <= slew), torque[first_soft]
        steps = np.abs(np.diff(torque, axis=0))
        assert np.all(steps <= slew), (int(np.argmax(steps.max(axis=1))), steps.max(axis=0),
                                       slew)
        assert top_speed <= 1.05 * speed, top_speed
        assert np.all(np.abs(torque) < np.abs(command_permille))
        # Sent on arrival; the cycle does not send the same values again.
        assert cycles[-1] == {n: [(0x000F, int(command_permille[n - 1]))] for n in (1, 2, 3)}


def test_hold_keeps_the_pose_after_a_watchdog_trip() -> None:
    poses = {}
    for reaction in ("hold", "quick_stop"):
        with CanLoop(ROBOT, stop_reaction=reaction) as chain:
            chain.run_until_running()
            chain.step([0.0, 0.0, 0.0])
            for _ in range(20):
                chain.step()
            assert chain.bridge.trip is not None
            assert chain.bridge.trip.kind == "command_watchdog"
            start = chain.bridge.latest_feedback.position
            for _ in range(500):
                feedback = chain.step()
            poses[reaction] = np.abs(feedback.position - start).max()
            if reaction == "hold":
                assert chain.bridge.holding
                assert states(chain) == [OPERATION_ENABLED] * 3
                chain.drives.inject_fault(3)  # a fault while holding: quick stop
                chain.step()
                chain.step()
                assert not chain.bridge.holding and chain.bridge.trip.kind == "drive_fault"
                assert states(chain)[:2] == [QUICK_STOP_ACTIVE] * 2
    assert poses["hold"] < 0.01 < 0.1 < poses["quick_stop"], poses  # the arms fall


# -- bring-up -----------------------------------------------------------------------------
@pytest.mark.slow  # a bring-up on the wall clock, ~3 s
def test_bringup_finds_direction_scale_and_offset() -> None:
    """Drives whose joint 2 counts backwards and whose encoders count from elsewhere: the
    bring-up, run with the bridge's defaults (direction +1, offset 0), tells the values.
    The independent-joint arms stop hard at robot.yaml's joint_limits, as it assumes."""
    drive_units = DriveUnits.from_robot_config(ROBOT, direction=[1, -1, 1],
                                               position_offset=[0.0, 0.3, -0.2])
    with CanLoop(ROBOT, q0=[1.5, 1.6, 1.4], drive_units=drive_units, bringup=True) as chain:
        chain.run_until_running()
        results = run_bringup(chain.bridge, lambda: chain.step(), torque=0.6, speed=2.5,
                              timeout_s=3.0)
        assert chain.bridge.state is BridgeState.RUNNING, chain.bridge.trip
    assert [r.direction for r in results] == [1.0, -1.0, 1.0]
    assert all(r.polarity_ok for r in results)
    np.testing.assert_allclose([r.position_offset for r in results], [0.0, 0.3, -0.2],
                               atol=2e-3)
    for r in results:
        assert r.counts_per_rad == pytest.approx(r.expected_counts_per_rad, rel=0.02), r
        assert not r.notes, r.notes


def test_effort_is_the_torque_actual_scaled_by_the_drive_rated_torque(running: CanLoop) -> None:
    assert running.units.rated_torque == pytest.approx(0.029)  # 0x6076 = 29 mN*m
    running.step([0.2, 0.2, 0.2])
    feedback = running.step([0.2, 0.2, 0.2])
    raw = [link.torque_actual for link in running.bridge.links]
    assert raw == [d.applied_torque for d in running.drives.drives]
    np.testing.assert_allclose(feedback.effort, running.units.permille_to_drive_torque(raw))
    assert cia402_state(running.bridge.links[0].statusword) == OPERATION_ENABLED
